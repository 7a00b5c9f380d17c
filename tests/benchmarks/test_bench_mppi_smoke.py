"""Smoke test of the MPPI control-rate benchmark: the pytorch_mppi peer optimises our Eq. 3.3, and the result keeps the benchmark contract.

Not a timed test: rates are only checked to be positive and finite.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from contactkit.errors import ContactkitError
from contactkit.models.contact_dynamics import ContactDynamicsConfig
from contactkit.models.mppi import MPPIConfig, MPPIController

# `benchmarks/` sits at the repo root, outside the installed package.
_REPO = Path(__file__).resolve().parents[2]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))
bench = importlib.import_module("benchmarks.bench_mppi")

# A narrow model keeps these checks fast; the benchmark itself uses the A.1 sizes.
SMALL = ContactDynamicsConfig(
    latent=32, wrench_embed=8, action_embed=8, pointnet_widths=(16, 32), pointnet_head=(32,),
    wrench_hidden=(16,), dynamics_hidden=(32,), offset_hidden=(16,), contact_hidden=(8,),
    line_hidden=(16,), wrench_head_hidden=(8,),
)


def test_module_exposes_the_benchmark_interface():
    assert isinstance(bench.NAME, str) and bench.NAME == "mppi"
    assert isinstance(bench.TITLE, str) and bench.TITLE
    assert callable(bench.run)


@pytest.mark.parametrize("variant", ["full", "no_offset"])
def test_pytorch_mppi_rollout_cost_equals_our_eq_3_3(variant):
    """The peer's dynamics + running cost sum to what our controller scores, sample by sample."""
    model = bench.build_model(seed=3, cfg=dataclasses.replace(SMALL, variant=variant))
    problem = bench.make_problem(model, n_steps=1, seed=3, n_points=64)
    mppi_cfg = MPPIConfig(n_samples=64, seed=0)
    driver = bench.PytorchMPPIDriver(model, mppi_cfg)
    gen = torch.Generator().manual_seed(1)
    actions = (torch.randn(64, 3, 6, generator=gen) * torch.tensor(mppi_cfg.noise_sigma)).float()
    theirs = driver.rollout_cost(problem.clouds[0], problem.wrench_hists[0], problem.X_WE, actions, problem.goals_W)

    with torch.no_grad():
        z0 = model.encode(torch.from_numpy(problem.clouds[:1]), torch.from_numpy(problem.wrench_hists[:1]))
        out = model.unroll(z0.expand(64, -1), actions, torch.as_tensor(problem.X_WE).expand(64, 4, 4))
        ours = MPPIController(model, mppi_cfg).cost(out, torch.as_tensor(problem.goals_W))
    # float32 poses on their side, float64 on ours: agree to well under a millimetre.
    np.testing.assert_allclose(theirs.double().numpy(), ours.numpy(), atol=2e-6, rtol=1e-4)
    assert ours.std() > 1e-4  # the samples really score differently, so the check has teeth
    # The shared scorer used for the sanity figures is the same function.
    one = bench.plan_cost(model, mppi_cfg, problem.clouds[0], problem.wrench_hists[0], problem.X_WE,
                          actions[0].numpy(), problem.goals_W)
    assert one == pytest.approx(float(ours[0]), abs=1e-6)


def test_goals_are_reachable_and_both_controllers_head_for_them():
    model = bench.build_model(seed=0, cfg=SMALL)
    problem = bench.make_problem(model, n_steps=1, seed=5, n_points=128)
    cfg = MPPIConfig(seed=0)
    args = (problem.clouds[0], problem.wrench_hists[0], problem.X_WE)
    ref = bench.plan_cost(model, cfg, *args, problem.reference_actions, problem.goals_W)
    zero = bench.plan_cost(model, cfg, *args, np.zeros((3, 6)), problem.goals_W)
    assert zero > ref + 0.005  # the goal is a real move away

    torch.manual_seed(0)
    driver = bench.PytorchMPPIDriver(model, cfg)
    ours = MPPIController(model, cfg)
    for _ in range(4):
        action = driver.command(problem.clouds[0], problem.wrench_hists[0], problem.goals_W, problem.X_WE)
        plan = ours.plan(problem.clouds[0], problem.wrench_hists[0], problem.goals_W, problem.X_WE)
    assert action.shape == (6,) and np.all(np.abs(action) <= np.array(cfg.action_high) + 1e-6)
    theirs_cost = bench.plan_cost(model, cfg, *args, driver.actions, problem.goals_W)
    ours_cost = bench.plan_cost(model, cfg, *args, plan.actions, problem.goals_W)
    assert ours_cost == pytest.approx(plan.cost, abs=1e-6)
    assert theirs_cost < 0.6 * zero and ours_cost < 0.6 * zero
    with pytest.raises(ContactkitError, match="goals must be"):
        driver.command(problem.clouds[0], problem.wrench_hists[0], problem.goals_W[0], problem.X_WE)


def test_run_sized_keeps_the_result_contract(tmp_path):
    threads_before = torch.get_num_threads()
    result = bench.run_sized(n_warmup=1, n_timed=2, n_problems=1, threads_list=(1,), workdir=tmp_path)
    assert torch.get_num_threads() == threads_before  # restored for whoever runs next
    assert set(result) == {"table", "notes", "figures"}
    for label in ("A.1", bench.PRESET):  # the A.1 sizes and the documented run's architecture
        controllers = [row["controller"] for row in result["table"] if row["model"] == label]
        assert len(controllers) == 5 and any(c.startswith("pytorch_mppi") for c in controllers)
        assert "encode only" in controllers
    for row in result["table"]:
        assert row["torch threads"] == 1 and row["rate Hz"] > 0
    figures = result["figures"]
    p = bench.PRESET
    for key in ("hz_ours_default_t1", "hz_ours_n1_t1", "hz_pytorch_mppi_t1", "hz_encode_t1",
                "speedup_ours_n1_vs_pytorch_mppi_t1", f"hz_{p}_ours_default_t1", f"hz_{p}_encode_t1",
                f"speedup_{p}_ours_n1_vs_pytorch_mppi_t1", "cold_cost_pytorch_mppi", "cold_cost_ours_n1",
                "cold_cost_zero", "cold_cost_reference", "hz_ours_n1_generic_t1", "cold_ms_ours_n1",
                "speedup_ours_n1_fused_vs_generic_t1", f"speedup_{p}_ours_n1_fused_vs_generic_t1"):
        assert math.isfinite(figures[key]) and figures[key] >= 0, key
    assert figures["cold_cost_ours_default"] < figures["cold_cost_zero"]
    assert "pytorch_mppi" in result["notes"] and "untrained" in result["notes"]
    raw = json.loads((tmp_path / "mppi_timings.json").read_text())
    assert len(raw["timed"]["threads=1"]["encode only"]["seconds"]) == 2
    assert len(raw["timed"][f"{p}_threads=1"]["encode only"]["seconds"]) == 2
    assert bench.preset_config().tool_keypoints > 0  # the preset's own options, not the A.1 defaults
