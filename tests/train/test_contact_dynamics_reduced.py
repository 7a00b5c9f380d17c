"""A reduced version of the docs/results/contact_dynamics.md run, with looser
bars (slow: about 10 minutes on 2 cores; `make test-slow`)."""

from __future__ import annotations

from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


def test_reduced_cpu_preset_learns_contact_dynamics(tmp_path):
    from contactkit.pipeline import jobs
    from contactkit.sim.spatula import generate_spatula_episodes
    from contactkit.train.checkpoint import load_model
    from contactkit.train.contact_dynamics import metrics_from_predictions, predict_split
    from contactkit.train.fit import compose, fit

    raw = tmp_path / "raw"
    generate_spatula_episodes(raw, episodes=48, seed=3, steps=30, tools=["spatula_a", "spatula_b", "spatula_c"])
    rep = jobs.run("contact_dynamics", [f"raw={raw}", f"out={tmp_path / 'out'}", "samples.n_points=512"])
    assert rep.exit_code(False) == 0
    data = tmp_path / "out" / "datasets" / "contact_dynamics"
    results = {}
    for variant in ("full", "no_offset"):
        cfg = compose("train", [f"data={data}", "experiment=cd_cpu", f"model.variant={variant}",
                                "trainer.max_epochs=10", f"run_dir={tmp_path / variant}", "logger=csv",
                                "trainer.enable_progress_bar=false", "eval_after_fit=false"])
        model, _ = load_model(Path(fit(cfg)["checkpoint"]))
        results[variant] = metrics_from_predictions(predict_split(model, data, "test"))["per_step"]
    full, no_off = results["full"], results["no_offset"]
    # looser than the 95 % / 5 mm: a tenth of the data, fewer epochs
    print({v: [(round(r["balanced_accuracy"], 3), round(r["line_error_mm"], 1)) for r in rs]
           for v, rs in results.items()})
    assert full[0]["balanced_accuracy"] >= 0.85
    assert min(r["balanced_accuracy"] for r in full) >= 0.7
    assert full[0]["line_error_mm"] < 20.0
    assert max(r["line_error_mm"] for r in full) < 35.0
    # propagating without offsets loses in the world frame further out
    assert full[-1]["line_error_mm"] < no_off[-1]["line_error_mm"]
