"""The chapter III family end to end on tiny data: scene → pipeline → shards →
fit → checkpoint → eval, every config preset, DDP on 2 CPU processes, and the
quarantine of bad scans in the job."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest
import torch

from contactkit.cli import main as cli
from contactkit.errors import ContactkitError
from contactkit.pipeline import jobs
from contactkit.pipeline.samples.contact_dynamics import build_samples
from contactkit.sim.spatula import generate_spatula_episodes
from contactkit.train.fit import CONFIG_DIR, compose, evaluate, fit

from cd_data import TINY  # noqa: E402 - the shared tiny sizes; the dataset fixture is in conftest.py


def test_shards_hold_windows_in_the_kind_schema(dataset):
    from contactkit.datasets.loader import ShardDataset

    man = json.loads((dataset / "manifest.json").read_text())
    assert man["kind"] == "contact_dynamics"
    assert man["splits"]["test_unseen"]["samples"] > 0  # spatula_d held out by tool
    s = next(iter(ShardDataset(dataset, "test_unseen")))
    assert s["points"].shape == (4, 64, 3) and s["action"].shape == (3, 6)
    # the offsets close the pose propagation of 3.3.1 exactly on the data
    from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose

    T = lambda a: make_pose(axis_angle_to_matrix(a[3:].astype(np.float64)), a[:3].astype(np.float64))  # noqa: E731
    X = s["X_WE"]
    for t in range(3):
        np.testing.assert_allclose(X[t] @ T(s["action"][t]) @ T(s["delta_a"][t]), X[t + 1], atol=2e-5)
    # canonical endpoint order: ascending y in E_t
    c = s["contact"]
    assert np.all(s["line"][c][:, 0, 1] <= s["line"][c][:, 1, 1])
    # the scan-labelled clearance: about zero in contact, the tool's gap out of it
    gaps = np.stack([w["clearance"] for w in ShardDataset(dataset, "train")])
    cs = np.stack([w["contact"] for w in ShardDataset(dataset, "train")])
    assert gaps.shape == cs.shape and np.isfinite(gaps).mean() > 0.9
    assert np.nanmedian(np.abs(gaps[cs])) < 2e-3 and np.nanmedian(gaps[~cs]) > 2e-3


def test_shards_hold_the_step_before_each_step(dataset):
    from contactkit.datasets.loader import ShardDataset

    windows = sorted(ShardDataset(dataset, "train", shuffle=False), key=lambda w: (w["__key__"].split("__")[0],
                                                                                   int(w["step"])))
    assert windows
    for w in windows:
        # inside a window, step t's previous step is the window's step t-1
        np.testing.assert_array_equal(w["prev_action"][1:], w["action"])
        np.testing.assert_array_equal(w["prev_wrench"][1:], w["wrench"][:-1])
        if int(w["step"]) == 0:  # an episode's first command: the robot held still before it
            np.testing.assert_array_equal(w["prev_action"][0], np.zeros(6, np.float32))
            np.testing.assert_array_equal(w["prev_wrench"][0], w["wrench"][0])
    # a window's first step sees the command before it, as the window one step earlier holds it
    by_key = {(w["__key__"].split("__")[0], int(w["step"])): w for w in windows}
    pairs = [(by_key[(ep, s - 1)], w) for (ep, s), w in by_key.items() if (ep, s - 1) in by_key]
    assert pairs
    for before, w in pairs:
        np.testing.assert_array_equal(w["prev_action"][0], before["action"][0])
        np.testing.assert_array_equal(w["prev_wrench"][0], before["wrench"][0])
    assert np.abs(np.stack([w["prev_action"][0] for _, w in pairs])).max() > 0


def test_window_stride_keeps_every_other_window_unchanged(dataset):
    import zarr

    out = dataset.parent.parent
    ep = sorted(p.name for p in (out / "episodes.zarr").iterdir() if p.is_dir())[0]
    group = zarr.open_group(out / "episodes.zarr" / ep, mode="r")
    labels = zarr.open_group(out / "labels.zarr" / ep, mode="r")
    every = {int(w["step"]): w for w in build_samples(group, labels, {"n_points": 64})}
    second = {int(w["step"]): w for w in build_samples(group, labels, {"n_points": 64, "window_stride": 2})}
    assert len(every) >= 4
    assert sorted(second) == [s for s in sorted(every) if s % 2 == 0]  # the same windows, every other start
    for s, w in second.items():
        for name in ("points", "action", "delta_a", "line", "wrench_hist", "prev_action"):
            np.testing.assert_array_equal(w[name], every[s][name], err_msg=f"{name} at step {s}")
    with pytest.raises(ContactkitError, match="window_stride"):
        list(build_samples(group, labels, {"n_points": 64, "window_stride": 0}))


def test_fit_checkpoint_and_eval(dataset, tmp_path):
    cfg = compose("train", [f"data={dataset}", f"run_dir={tmp_path / 'run'}", "eval_split=test_unseen", *TINY])
    res = fit(cfg)
    ckpt = torch.load(res["checkpoint"], weights_only=True)  # no pickled code
    from contactkit.datasets.shards import manifest_hash

    assert ckpt["family"] == "contact_dynamics" and ckpt["data"]["manifest_hash"] == manifest_hash(dataset)
    assert ckpt["config"]["model"]["variant"] == "full" and "wrench" in ckpt["stats"]["fields"]
    # normalisation came from the dataset's stats, not the identity
    assert not torch.allclose(ckpt["state_dict"]["wrench_std"], torch.ones(6))
    assert (tmp_path / "run" / "csv" / "metrics.csv").is_file()
    m = json.loads((tmp_path / "run" / "eval" / "metrics.json").read_text())
    assert [r["step"] for r in m["per_step"]] == [0, 1, 2, 3]
    assert all(0.0 <= r["balanced_accuracy"] <= 1.0 for r in m["per_step"])
    assert (tmp_path / "run" / "eval" / "contact_dynamics.png").stat().st_size > 1000
    # the CLI verb writes the same file elsewhere
    assert cli(["train", "eval", f"ckpt={res['checkpoint']}", f"data={dataset}", "split=test_unseen",
                f"out={tmp_path / 'eval2'}"]) == 0
    m2 = json.loads((tmp_path / "eval2" / "metrics.json").read_text())
    assert m2["per_step"] == m["per_step"]


def test_a_model_reading_the_step_before_fits_and_evaluates(dataset, tmp_path):
    from contactkit.train.checkpoint import load_model
    from contactkit.train.contact_dynamics import predict_split

    cfg = compose("train", [f"data={dataset}", f"run_dir={tmp_path / 'run'}", "eval_split=test_unseen", *TINY,
                            "model.prev_step=true"])
    res = fit(cfg)
    model, _ = load_model(res["checkpoint"])
    assert model.cfg.prev_step and model.wrench_mlp[0].in_features == 4 * 6 + 12
    m = json.loads((tmp_path / "run" / "eval" / "metrics.json").read_text())
    assert [r["step"] for r in m["per_step"]] == [0, 1, 2, 3]
    # shards without the fields (written before kind version 3) are refused with a clear message
    old = tmp_path / "old"
    shutil.copytree(dataset, old)
    for tar in old.rglob("*.tar"):
        with tarfile.open(tar) as src:
            members = [(m, src.extractfile(m).read()) for m in src.getmembers() if "prev_" not in m.name]
        with tarfile.open(tar, "w") as dst:
            for member, data in members:
                dst.addfile(member, io.BytesIO(data))
    with pytest.raises(ContactkitError, match="prev_wrench"):
        predict_split(model, old, "test_unseen")


def test_no_offset_loses_in_world_frame(dataset):
    """Measured in W after its own propagation, a model whose offsets are zero
    cannot place E_t: with perfect E-frame lines its world error is the offset."""
    from contactkit.train.contact_dynamics import metrics_from_predictions, predict_split

    class Oracle(torch.nn.Module):
        """Returns the true labels; ``offsets`` toggles the true Δa."""

        def __init__(self, ds, offsets):
            super().__init__()
            from contactkit.datasets.loader import ShardDataset

            # predict_split reads the split in order and encodes each window once,
            # so a running index identifies the window.
            self.samples = dict(enumerate(ShardDataset(ds, "test_unseen")))
            self.offsets, self.i = offsets, 0

        def encode(self, points, wrench_hist):
            n = points.shape[0]
            idx = torch.arange(self.i, self.i + n)
            self.i += n
            return idx[:, None].float()

        def unroll(self, state, actions, X_WE0):
            from contactkit.models.contact_dynamics import propagate_poses

            ss = [self.samples[int(i)] for i in state[:, 0]]
            line = torch.as_tensor(np.stack([s["line"] for s in ss]))
            contact = torch.as_tensor(np.stack([s["contact"] for s in ss])).float()
            wrench = torch.as_tensor(np.stack([s["wrench"] for s in ss]))
            da = torch.as_tensor(np.stack([s["delta_a"] for s in ss])) if self.offsets else None
            return {"line": line, "contact_prob": contact, "wrench": wrench,
                    "X_WE": propagate_poses(X_WE0, actions, da)}

    with_off = metrics_from_predictions(predict_split(Oracle(dataset, True), dataset, "test_unseen"))
    without = metrics_from_predictions(predict_split(Oracle(dataset, False), dataset, "test_unseen"))
    assert with_off["per_step"][3]["line_error_mm"] < 1e-2
    assert without["per_step"][3]["line_error_mm"] > 1.0
    assert with_off["per_step"][0]["balanced_accuracy"] == 1.0


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (CONFIG_DIR / "experiment").glob("cd_*.yaml")))
def test_every_experiment_preset_trains_one_step(experiment, dataset, tmp_path):
    cfg = compose("train", [f"data={dataset}", f"experiment={experiment}", f"run_dir={tmp_path}",
                            *TINY, "+trainer.limit_train_batches=1", "+trainer.limit_val_batches=1",
                            "eval_after_fit=false"])
    res = fit(cfg)
    assert Path(res["checkpoint"]).is_file()


def test_weight_average_is_validated_selected_and_saved(dataset, tmp_path):
    """optim.ema_decay: the saved weights are the moving average, not the last step's; constants stay exact."""
    run = tmp_path / "ema"
    cfg = compose("train", [f"data={dataset}", f"run_dir={run}", *TINY, "trainer.max_epochs=2",
                            "optim.ema_decay=0.5", "optim.optimizer=adamw", "optim.weight_decay=0.01",
                            "eval_after_fit=false"])
    res = fit(cfg)
    last = torch.load(run / "lightning" / "last.ckpt", map_location="cpu", weights_only=False)
    average, current = last["state_dict"], last["current_model_state"]
    moved = [k for k in average if not torch.equal(average[k], current[k])]
    assert moved and all(k.endswith((".weight", ".bias")) for k in moved)  # parameters only
    assert torch.equal(average["model.wrench_std"], current["model.wrench_std"])
    best = torch.load(next((run / "lightning").glob("best-*.ckpt")), map_location="cpu", weights_only=False)
    saved = torch.load(res["checkpoint"], weights_only=True)["state_dict"]
    assert all(torch.equal(saved[k], best["state_dict"]["model." + k]) for k in saved)
    with pytest.raises(ContactkitError, match="optim.ema_decay"):
        fit(compose("train", [f"data={dataset}", f"run_dir={tmp_path / 'bad'}", *TINY, "optim.ema_decay=1.5"]))
    with pytest.raises(ContactkitError, match="optim.ema_decay"):
        fit(compose("train", [f"data={dataset}", f"run_dir={tmp_path / 'bad'}", *TINY, "optim.ema_decay=slow"]))


def test_cached_samples_train_the_same_weights(dataset, tmp_path):
    """cache_samples: the same batches as reading the shards each epoch, so the same weights; here with
    resample_points too, whose random subsets come from the seeded generator."""
    common = [f"data={dataset}", *TINY, "trainer.max_epochs=2", "eval_after_fit=false", "model.n_points=32",
              "model.resample_points=true"]
    saved = {}
    for cache in (False, True):
        res = fit(compose("train", [*common, f"run_dir={tmp_path / str(cache)}", f"cache_samples={cache}"]))
        saved[cache] = torch.load(res["checkpoint"], weights_only=True)["state_dict"]
    assert saved[True].keys() == saved[False].keys()
    assert all(torch.equal(saved[True][k], saved[False][k]) for k in saved[True])
    for bad, match in (("cache_samples=yes", "cache_samples"), ("num_workers=1", "num_workers=0")):
        with pytest.raises(ContactkitError, match=match):
            fit(compose("train", [*common, f"run_dir={tmp_path / 'bad'}", "cache_samples=true", bad]))
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("trainer", ["cpu", "gpu", "ddp"])
def test_trainer_presets_compose(trainer, dataset):
    cfg = compose("train", [f"data={dataset}", f"trainer={trainer}"])
    assert cfg["trainer"]["name"] == trainer and cfg["model"]["family"] == "contact_dynamics"


@pytest.mark.slow  # 17-21 s: two Lightning processes; make test-slow runs it
def test_ddp_two_cpu_processes_with_gloo(dataset, tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "contactkit.cli", "train", "fit", f"data={dataset}", f"run_dir={tmp_path / 'ddp'}",
           "trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2", *TINY]  # gloo: Lightning's CPU default
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    ckpt = torch.load(tmp_path / "ddp" / "checkpoint.pt", weights_only=True)
    assert ckpt["train"]["steps"] >= 1
    assert "world_size=2" in run.stderr or "distributed_backend=gloo" in run.stderr


@pytest.mark.slow  # long; make test-slow runs it (the default suite's time budget)
def test_a_crash_after_a_fit_still_prints_faulthandlers_traceback(dataset, tmp_path):
    # Lightning's teardown would put SIGSEGV back to SIG_DFL: a crash later in the process printed nothing.
    # faulthandler is enabled at run time, as pytest does: Python then records SIG_DFL for SIGSEGV.
    code = ("import ctypes, faulthandler, sys\n"
            "faulthandler.enable()\n"
            "from contactkit.train.fit import compose, fit\n"
            "fit(compose('train', sys.argv[1:]))\n"
            "def crash_after_fit():\n"
            "    ctypes.string_at(0)\n"
            "crash_after_fit()\n")
    cmd = [sys.executable, "-c", code, f"data={dataset}", f"run_dir={tmp_path / 'run'}",
           "eval_after_fit=false", *TINY]
    run = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert (tmp_path / "run" / "checkpoint.pt").is_file(), run.stderr[-3000:]
    assert run.returncode != 0 and "Fatal Python error: Segmentation fault" in run.stderr, run.stderr[-3000:]
    assert "crash_after_fit" in run.stderr


def test_bad_scans_are_quarantined_in_the_job(tmp_path):
    raw = tmp_path / "raw"
    eps = generate_spatula_episodes(raw, episodes=3, seed=5, steps=6, tools=["spatula_a"])
    scans = sorted((eps[1] / "scans").glob("*.ply"))
    scans[2].write_bytes(scans[2].read_bytes()[:300])  # corrupt: truncated binary PLY
    from plyfile import PlyData, PlyElement

    empty = PlyElement.describe(np.zeros(0, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")]), "vertex")
    PlyData([empty]).write(str(sorted((eps[2] / "scans").glob("*.ply"))[1]))
    rep = jobs.run("contact_dynamics", [f"raw={raw}", f"out={tmp_path / 'out'}", "samples.n_points=64"])
    errors = {e["episode"]: e for e in rep.errors}
    assert set(errors) == {eps[1].name, eps[2].name}
    assert ".ply" in errors[eps[1].name]["reason"]
    assert "empty" in errors[eps[2].name]["reason"].lower()
    # the good episode went all the way to shards
    man = json.loads((tmp_path / "out" / "datasets" / "contact_dynamics" / "manifest.json").read_text())
    assert sum(s["episodes"] for s in man["splits"].values()) == 1


class _RunsCode:
    """Unpickled with weights_only=False, this creates the file it names: a checkpoint that runs code."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_resume_never_runs_code_from_a_checkpoint(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    marker = tmp_path / "code-ran"
    (run / "lightning").mkdir(parents=True)
    torch.save({"state_dict": _RunsCode(marker), "epoch": 0}, run / "lightning" / "last.ckpt")
    assert cli(["train", "fit", f"data={dataset}", f"run_dir={run}", "resume=last", *TINY]) == 2
    err = capsys.readouterr().err.strip()
    assert "without running code" in err and len(err.splitlines()) == 1
    assert not marker.exists()
    assert not (run / "checkpoint.pt").exists()  # refused before training


def test_resume_last_continues_the_run(dataset, tmp_path):
    run = tmp_path / "run"
    fit(compose("train", [f"data={dataset}", f"run_dir={run}", "eval_after_fit=false", *TINY]))
    first = torch.load(run / "checkpoint.pt", weights_only=True)["train"]["epochs"]
    over = [x for x in TINY if not x.startswith("trainer.max_epochs")]
    assert cli(["train", "fit", f"data={dataset}", f"run_dir={run}", "resume=last", "eval_after_fit=false",
                "trainer.max_epochs=2", *over]) == 0
    assert torch.load(run / "checkpoint.pt", weights_only=True)["train"]["epochs"] > first
