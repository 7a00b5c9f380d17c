"""Smoke test of the contact-QP benchmark: the contract of `benchmarks.run`, and right answers.

Not a timed test: times are only checked to be positive and finite. Its quick mode on 20 steps with a
narrow model (the serving rows' sizes do not change what is checked here).
"""

from __future__ import annotations

import importlib
import math

import pytest

bench = importlib.import_module("benchmarks.bench_cqp")

NARROW = {"pointnet_widths": [8, 16], "pointnet_head": [8], "latent": 16, "tool_embed": 8, "vertex_embed": 8,
          "action_embed": 8, "fuse_hidden": [16], "dynamics_hidden": [16], "motion_hidden": [16],
          "tool_hidden": [16]}


def test_quick_run_keeps_the_contract(tmp_path, monkeypatch):
    pytest.importorskip("open3d")  # the controller step's virtual cameras
    from benchmarks.run import check_result

    monkeypatch.setattr(bench, "make_inputs", lambda n, seed=bench.SEED, f=bench.make_inputs: f(20, seed))
    monkeypatch.setattr(bench, "MODEL_CONFIG", NARROW)
    monkeypatch.setattr(bench, "N_POINTS", 64)
    result = check_result("cqp", bench.run(True, tmp_path))
    assert bench.NAME == "cqp" and bench.TITLE
    rows = {r["path"]: r for r in result["table"]}
    qp_rows = [bench.OURS, bench.BUILT, bench.OSQP, bench.CVXPY, bench.BATCH, bench.LOOP]
    assert [r["path"] for r in result["table"]] == [bench.OURS, bench.BUILT, bench.OSQP, bench.CVXPY, bench.EXACT,
                                                   bench.BATCH, bench.LOOP, *list(rows)[7:]]
    assert len(rows) == 9 and "rollout" in list(rows)[7] and "16 candidates" in list(rows)[8]
    assert all(math.isfinite(r["us/call"]) and r["us/call"] > 0 for r in result["table"])
    # Every QP row (osqp and cvxpy included: both come with the dev extra) solves every step to the reference.
    for name in qp_rows:
        assert rows[name]["solved"] == 20, name
        assert rows[name]["max |err| vs exact (N)"] <= 1e-5, name
    assert result["figures"]["max_err_N"] <= 1e-5
    # The rollout's QP solved at all 5 steps (the model's predictions keep the block on the table) and the
    # controller step found a candidate the QP solved.
    assert rows[list(rows)[7]]["solved"] == 5 and rows[list(rows)[8]]["solved"] == 1
    figs = result["figures"]
    for key in ("ours_vs_cvxpy", "batch_speedup", "rollout_ms", "controller_step_ms", "osqp_us_per_solve"):
        assert math.isfinite(figs[key]) and figs[key] > 0, key


def test_the_dpp_problem_is_independent_of_the_steps_matrices_and_matches_ours():
    """cvxpy's problem is written from the step's contacts and physics, not from its P, A and G: it agrees with
    Clarabel's answer on steps with one and two contacts."""
    pytest.importorskip("cvxpy")
    import numpy as np

    from contactkit.models.cqp import ContactQP

    steps = bench.make_steps(12, seed=3)
    assert {s.n_contacts for s in steps} >= {1, 2}
    cv, ours = bench.CvxpyQP(), ContactQP()
    for s in steps:
        status, x = cv.solve(s)
        sol = ours.solve(s)
        assert status == sol.status
        assert np.abs(x - np.concatenate([sol.f_W_tool_hat, sol.f_W_contacts.ravel()])).max() <= 1e-5
