"""Shared fixtures of the tactile model tests: one small simulated lab (32x24 tactile images; six episodes of
the train objects, two of each task, and three of the held-out ones) through the tacgraph job, and one tiny
fit of each family through the CLI (docs/tactile.md, "Tactile models")."""

from __future__ import annotations

from pathlib import Path

import pytest

from contactkit.cli import main

SMALL = ["generate_tactile.tactile.image_size=[32,24]", "+generate_tactile.tactile.camera_size=[40,30]",
         "+generate_tactile.tactile.grasps=2", "+generate_tactile.tactile.deltas=3",
         "+generate_tactile.tactile.frames_per_poke=2"]
COMMON = ["logger=csv", "trainer.enable_progress_bar=false", "eval_split=test_unseen", "model.image_size=[32,24]"]
TINY = {
    "tactile_depth": ["model.net_size=[16,16]", "model.channels=[4,8]", "batch_size=4", "trainer.max_epochs=80",
                      "optim.lr=1e-2"],
    "tactile_displacement": ["model.channels=[4,8]", "model.hidden=[8]", "batch_size=8", "trainer.max_epochs=4"],
    "tactile_wrench": ["model.channels=[4,8]", "model.hidden=[8]", "batch_size=8", "trainer.max_epochs=4"],
}
DATA = {"tactile_depth": "tactile_depth", "tactile_displacement": "tactile_grasp", "tactile_wrench": "tactile_grasp"}


@pytest.fixture(scope="session")
def tactile_data(tmp_path_factory) -> Path:
    """OUT of the tacgraph job over the small lab (splits train / val / test_unseen)."""
    pytest.importorskip("open3d")
    from contactkit.pipeline import jobs

    root = tmp_path_factory.mktemp("tactile_models")
    raw, out = root / "raw", root / "out"
    for args in (["--episodes", "6", "--objects", "train"], ["--episodes", "3", "--objects", "test",
                                                             "generate_tactile.start=6"]):
        assert main(["sim", "tactile", "--out", str(raw), "--task", "all", "--seed", "1", "--workers", "0",
                     *args, *SMALL]) == 0
    jobs.run("tacgraph", [f"raw={raw}", f"out={out}", "workers=0", "samples.split.fractions.train=0.6",
                          "samples.split.fractions.val=0.4", "samples.split.fractions.test=0.0"])
    return out


@pytest.fixture(scope="session")
def tactile_runs(tactile_data, tmp_path_factory) -> dict[str, Path]:
    """{family: its run directory}: one tiny fit of each family's CPU preset (eval on test_unseen after it)."""
    root = tmp_path_factory.mktemp("tactile_runs")
    runs = {}
    for family, tiny in TINY.items():
        run = root / family
        assert main(["train", "fit", f"model={family}", f"data={tactile_data / 'datasets' / DATA[family]}",
                     f"experiment={family}_cpu", f"run_dir={run}", *COMMON, *tiny]) == 0
        runs[family] = run
    return runs


@pytest.fixture(scope="session")
def exported(tactile_runs, tmp_path_factory) -> dict[str, Path]:
    """{family: its exported model directory} (``contactkit serve export`` of each tiny fit)."""
    root = tmp_path_factory.mktemp("tactile_export")
    out = {}
    for family in TINY:
        assert main(["serve", "export", str(tactile_runs[family] / "checkpoint.pt"), str(root / family)]) == 0
        out[family] = root / family
    return out
