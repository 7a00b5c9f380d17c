"""Force tracking in closed loop (thesis 5.5.3, docs/deformable-rigid.md "Force tracking"): the step-at-a-time
simulator reproduces the scripted episode; the greedy choice on a known prediction (the real contact QP on a
block resting on the table, tool forces given); the results script's quick mode end to end on a tiny checkpoint
fitted on the job fixture's shards (real Drake, the smallest sponge, 2 steps)."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest

from contactkit.cli import main as cli

TINY = ["model.pointnet_widths=[8,16]", "model.pointnet_head=[8]", "model.latent=16", "model.tool_embed=8",
        "model.vertex_embed=8", "model.action_embed=8", "model.fuse_hidden=[16]", "model.dynamics_hidden=[16]",
        "model.motion_hidden=[16]", "model.tool_hidden=[16]", "batch_size=2", "logger=csv",
        "trainer.enable_progress_bar=false", "trainer.max_epochs=1", "eval_after_fit=false"]


@pytest.fixture(scope="module")
def tiny_checkpoint(dr_job, tmp_path_factory):
    shards = dr_job[1] / "datasets" / "deformable_rigid"
    run = tmp_path_factory.mktemp("ft_fit") / "run"
    assert cli(["train", "fit", "model=deformable_rigid", f"data={shards}", "trainer=cpu", "experiment=dr_cpu",
                f"run_dir={run}", *TINY]) == 0
    return run / "checkpoint.pt"


def test_the_session_records_what_simulate_push_records():
    pytest.importorskip("pydrake")
    from contactkit.sim.fem_push import PushConfig, PushSession, sample_push, simulate_push

    cfg = PushConfig.from_mapping({"cells": 1, "shapes": ["rectangle"], "primitive": "push", "max_actions": 2})
    spec = sample_push(cfg, 7, 0)
    with tempfile.TemporaryDirectory() as w:
        ref = simulate_push(cfg, spec, Path(w))
    with tempfile.TemporaryDirectory() as w:
        sess = PushSession(cfg, spec, Path(w))
        sess.press()
        for q in ref.steps["X_WE_cmd"][1:]:
            sess.move([q[0, 3], q[2, 3], math.atan2(q[0, 2], q[0, 0])])
    assert len(sess.rows) == len(ref.steps["t_ns"]) == 3
    for key in ("X_WB", "X_WE", "f_env_W", "F_Bc_W", "sponge_vertices_W"):
        got = np.stack([r[key] for r in sess.rows])
        np.testing.assert_allclose(got, ref.steps[key], atol=1e-9, err_msg=key)


def test_greedy_picks_the_candidate_whose_predicted_table_force_is_closest_to_nu():
    from contactkit.models.cqp import ContactQP, CqpConfig
    from contactkit.sim.fem_push import PushConfig, sample_push
    from contactkit.train.force_tracking import GRAVITY, _Block, predicted_table_force, select_candidate

    cfg = PushConfig.from_mapping({"cells": 1, "shapes": ["rectangle"], "primitive": "pivot",
                                   "friction_range": [0.79, 0.8]})
    spec = sample_push(cfg, 3, 1)
    block = _Block(cfg, spec)
    nu = spec.mass * GRAVITY + 1.5
    # the block at rest on its spheres, wrist frame = W; the tool pushes the near face at mid-height with 1 N
    # along +x and a downward part fz: at balance the table carries -(m g + f), |Σ f_env| = |(1, m g - fz)|
    fz = np.array([0.0, -0.4, -0.8, -1.2, -1.6, -2.0])
    C = len(fz)
    X_WB = np.broadcast_to(spec.X_WB0, (C, 4, 4))
    X_WE = np.broadcast_to(np.eye(4), (C, 4, 4))
    x_near = spec.polygon_B[:, 0].min()
    p_tool = np.tile([x_near, 0.0, 0.5 * spec.polygon_B[:, 1].max()], (C, 1))
    f_tool = np.stack([np.ones(C), np.zeros(C), fz], -1)
    net, status = predicted_table_force(ContactQP(CqpConfig()), block, X_WB, X_WE, p_tool, f_tool)
    expected = np.hypot(1.0, spec.mass * GRAVITY - fz)
    np.testing.assert_allclose(np.linalg.norm(net, axis=-1), expected, atol=0.01)
    best = int(np.argmin(np.abs(expected - nu)))
    assert 0 < best < C - 1  # an interior choice: neither the softest nor the hardest press
    assert select_candidate(np.linalg.norm(net, axis=-1), nu, fallback=0) == best
    # an unsolved candidate (NaN) is never chosen; with none solved, the fallback (hold d)
    mags = np.linalg.norm(net, axis=-1)
    mags[best] = np.nan
    assert select_candidate(mags, nu, fallback=0) != best
    assert select_candidate(np.full(C, np.nan), nu, fallback=3) == 3


def test_quick_mode_runs_both_controllers_in_drake_and_writes_json_and_png(tiny_checkpoint, tmp_path):
    pytest.importorskip("pydrake")
    pytest.importorskip("open3d")
    from contactkit.results.deformable_rigid_force_tracking import main

    assert main(["--checkpoint", str(tiny_checkpoint), "--quick", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "force_tracking.json").read_text())
    assert res["trials"] == 1 and res["steps"] == 2 and res["config"]["push"]["cells"] == 1
    assert res["observation"]["source"] == "the training data's manifest" and res["observation"]["n_points"] == 128
    for c in ("greedy", "fixed"):
        (errs,) = res["error_N"][c]
        assert len(errs) == 3 and all(isinstance(e, float) and math.isfinite(e) and e >= 0 for e in errs), errs
    runs = {r["controller"]: r for r in res["runs"]}
    g, f = runs["greedy"], runs["fixed"]
    # the same start; the baseline holds d0; the greedy d moves by candidate offsets only
    assert g["error_N"][0] == pytest.approx(f["error_N"][0]) and g["d0_m"] == pytest.approx(f["d0_m"])
    assert all(d == pytest.approx(f["d0_m"]) for d in f["d_m"])
    offs = np.diff([g["d0_m"], *g["d_m"][1:]])
    assert all(min(abs(o - c) for c in res["config"]["d_offsets"]) < 1e-9 for o in offs)
    assert all(math.isfinite(p) for p in g["predicted_force_N"][1:]) and g["nu_N"] > 0
    # the error is |‖F_env‖ − ν| of Drake's table forces
    assert all(abs(abs(F - g["nu_N"]) - e) < 1e-9 for F, e in zip(g["force_N"], g["error_N"]))
    assert (tmp_path / "force_tracking.png").stat().st_size > 1000


@pytest.mark.slow
def test_full_ten_trials(tiny_checkpoint, tmp_path):
    """The full command's shape (10 trials, 15 steps, the default sponge) on the tiny checkpoint: a run of the
    loop at size, not a result (a trained dr_cpu checkpoint is what docs/deformable-rigid.md's command takes)."""
    from contactkit.results.deformable_rigid_force_tracking import main

    assert main(["--checkpoint", str(tiny_checkpoint), "--trials", "10", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "force_tracking.json").read_text())
    assert len(res["error_N"]["greedy"]) == len(res["error_N"]["fixed"]) == 10
    assert all(m is not None for c in ("greedy", "fixed") for m in res["per_step"][c]["mean"][:2])
