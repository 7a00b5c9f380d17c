"""The chapter V family (docs/deformable-rigid.md, "Model family deformable_rigid") on the tiny job's shards:
a fit of the dr_cpu preset with tiny widths through the CLI, its checkpoint and eval; the env=mlp variant;
the Rigid baseline on a block carried rigidly by the wrist; the CQP on the true pose and tool contact
against the simulator's table forces."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from contactkit.cli import main as cli

TINY = ["model.pointnet_widths=[8,16]", "model.pointnet_head=[8]", "model.latent=16", "model.tool_embed=8",
        "model.vertex_embed=8", "model.action_embed=8", "model.fuse_hidden=[16]", "model.dynamics_hidden=[16]",
        "model.motion_hidden=[16]", "model.tool_hidden=[16]", "model.env_hidden=[16]", "batch_size=2",
        "logger=csv", "trainer.enable_progress_bar=false", "eval_split=test_unseen"]


@pytest.fixture(scope="module")
def shards(dr_job):
    return dr_job[1] / "datasets" / "deformable_rigid"


def _fit(shards, run_dir, *extra):
    assert cli(["train", "fit", "model=deformable_rigid", f"data={shards}", "trainer=cpu", "experiment=dr_cpu",
                f"run_dir={run_dir}", *TINY, *extra]) == 0
    return run_dir / "checkpoint.pt"


def _batch(shards, split):
    from contactkit.datasets.loader import ShardDataset
    from contactkit.train.deformable_rigid import _to_batch

    return _to_batch(list(ShardDataset(shards, split, shuffle=False)))


def _finite_rows(block, keys):
    rows = [*block["per_step"], block["mean_steps_1_3"]]
    return all(isinstance(r[k], float) and math.isfinite(r[k]) for r in rows for k in keys)


@pytest.fixture(scope="module")
def cqp_run(shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("dr_fit") / "run"
    return _fit(shards, run, "trainer.max_epochs=3", "optim.lr=3e-3"), run


def test_fit_loss_decreases_and_the_checkpoint_reloads_to_the_same_predictions(cqp_run, shards):
    from contactkit.models.deformable_rigid import DeformableRigidConfig, DeformableRigidModel
    from contactkit.train.checkpoint import load_model

    ckpt_path, run = cqp_run
    ckpt = torch.load(ckpt_path, weights_only=True)
    assert ckpt["family"] == "deformable_rigid" and ckpt["data"]["kind"] == "deformable_rigid"
    assert ckpt["model_config"]["env"] == "cqp" and ckpt["model_config"]["pointnet_widths"] == [8, 16]
    assert not any(k.startswith("env_head") for k in ckpt["state_dict"])
    # normalised by the dataset's stats: the tool force's std is the shards', not 1
    assert not torch.allclose(ckpt["state_dict"]["tool_force_std"], torch.ones(3))
    rows = list(csv.DictReader((run / "csv" / "metrics.csv").open()))
    losses = [float(r["train/loss"]) for r in rows if r.get("train/loss")]
    assert len(losses) == 3 and all(math.isfinite(v) for v in losses) and losses[-1] < losses[0]
    # the saved weights are Lightning's best ones, reloaded unchanged
    model, _ = load_model(ckpt_path)
    best = next((run / "lightning").glob("best-*.ckpt"))
    state = torch.load(best, map_location="cpu", weights_only=True)["state_dict"]
    fresh = DeformableRigidModel(DeformableRigidConfig.from_mapping(ckpt["model_config"]))
    fresh.load_state_dict({k[len("model."):]: v for k, v in state.items()})
    b = _batch(shards, "train")
    with torch.no_grad():
        a, c = model(b), fresh.eval()(b)
    for k in ("delta_q", "tool_point", "tool_force"):
        assert torch.equal(a[k], c[k]) and torch.isfinite(a[k]).all()


def test_eval_writes_every_metric_per_step_shape_and_primitive(cqp_run, shards, tmp_path):
    from contactkit.train.deformable_rigid import METRIC_KEYS

    ckpt_path, run = cqp_run
    m = json.loads((run / "eval" / "metrics.json").read_text())
    assert m["family"] == "deformable_rigid" and m["split"] == "test_unseen" and m["env"] == "cqp"
    assert [r["step"] for r in m["per_step"]] == [1, 2, 3, 4] and m["windows"] >= 1
    for row in [*m["per_step"], m["mean_steps_1_3"]]:
        assert set(METRIC_KEYS) <= set(row)
    learned = [k for k in METRIC_KEYS if not k.startswith("mlp_")]
    assert _finite_rows(m, learned)
    assert all(r[k] is None for r in m["per_step"] for k in METRIC_KEYS if k.startswith("mlp_"))  # no head
    # the held-out split is the triangle's push: its groups have data, the others say None
    g = m["groups"]
    assert set(g) == {"shape=rectangle", "shape=triangle", "shape=pentagon", "task=push", "task=pivot"}
    assert g["shape=triangle"]["windows"] == m["windows"] == g["task=push"]["windows"]
    assert _finite_rows(g["shape=triangle"], learned)
    assert g["shape=rectangle"]["windows"] == 0 and g["shape=rectangle"]["per_step"][0]["tool_force_error_N"] is None
    # the Rigid baseline moves the block with the wrist: nothing learned, so its error is the data's own
    assert m["mean_steps_1_3"]["rigid_block_position_error_mm"] > 0
    assert (run / "eval" / "deformable_rigid.png").stat().st_size > 1000
    # the CLI verb on the same checkpoint writes the same numbers elsewhere
    assert cli(["train", "eval", f"ckpt={ckpt_path}", f"data={shards}", "split=test_unseen",
                f"out={tmp_path / 'eval'}", "eval.contact_threshold=0.00125"]) == 0
    m2 = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert m2["per_step"] == m["per_step"] and m2["groups"] == m["groups"]
    assert cli(["train", "eval", f"ckpt={ckpt_path}", f"data={shards}", "split=test_unseen",
                f"out={tmp_path / 'bad'}", "eval.threshold=1"]) == 2


def test_the_mlp_force_head_trains_and_is_evaluated(shards, tmp_path):
    from contactkit.train.deformable_rigid import METRIC_KEYS

    ckpt_path = _fit(shards, tmp_path / "run", "trainer.max_epochs=1", "model.env=mlp")
    ckpt = torch.load(ckpt_path, weights_only=True)
    assert ckpt["model_config"]["env"] == "mlp" and any(k.startswith("env_head") for k in ckpt["state_dict"])
    rows = list(csv.DictReader((tmp_path / "run" / "csv" / "metrics.csv").open()))
    assert all(math.isfinite(float(r["train/env_force"])) for r in rows if r.get("train/env_force"))
    m = json.loads((tmp_path / "run" / "eval" / "metrics.json").read_text())
    assert m["env"] == "mlp" and _finite_rows(m, METRIC_KEYS)


def test_the_rigid_baseline_moves_the_block_exactly_with_the_wrist():
    from contactkit.geometry.so3_torch import action_to_pose
    from contactkit.models.deformable_rigid import RigidBaseline, compose_block_poses

    g = torch.Generator().manual_seed(0)
    B, T = 3, 4
    X_WE0 = action_to_pose(torch.cat([torch.rand(B, 3, generator=g), torch.rand(B, 3, generator=g) - 0.5], -1)
                           .double())
    X_WB0 = action_to_pose(torch.cat([torch.rand(B, 3, generator=g), torch.rand(B, 3, generator=g) - 0.5], -1)
                           .double())
    actions = torch.cat([0.01 * torch.randn(B, T, 3, generator=g), 0.05 * torch.randn(B, T, 3, generator=g)],
                        -1).double()
    # the synthetic rigid case: the block fixed in the wrist frame, the wrist following its commands
    X_WE = [X_WE0]
    for t in range(T):
        X_WE.append(X_WE[-1] @ action_to_pose(actions[:, t]))
    X_WE = torch.stack(X_WE, 1)
    X_WB = X_WE @ (torch.linalg.inv(X_WE0) @ X_WB0)[:, None]
    out = RigidBaseline().predict(X_WE0, X_WB0, actions)
    assert torch.allclose(out["X_WB"], X_WB, atol=1e-12) and torch.allclose(out["X_WE"], X_WE, atol=1e-12)
    # its motion in each step's wrist frame turns by exactly the commanded rotation
    assert torch.allclose(out["delta_q"][..., 3:], actions[..., 3:], atol=1e-9)
    # and its Δq compose back into its poses (the labels' convention)
    assert torch.allclose(compose_block_poses(X_WB0, out["X_WE"], out["delta_q"]), X_WB, atol=1e-9)


def test_labels_compose_and_the_cqp_on_true_inputs_gives_the_simulators_table_forces(shards):
    from contactkit.models.cqp import ContactQP, CqpConfig
    from contactkit.models.deformable_rigid import compose_block_poses
    from contactkit.train.deformable_rigid import _force_errors, block_geometry, cqp_table_forces

    for split in ("train", "test_unseen"):
        b = _batch(shards, split)
        X_WE, X_WB = b["X_WE"].double(), b["X_WB"].double()
        # the Δq labels, composed in the realised wrist frames, give back the block's poses
        assert torch.allclose(compose_block_poses(X_WB[:, 0], X_WE, b["delta_q"]), X_WB, atol=2e-5)
        f, active, solved = cqp_table_forces(ContactQP(CqpConfig(contact_threshold=1.25e-3)), X_WB, X_WE,
                                             b["tool_point"], b["tool_force"], b)
        real = block_geometry(b)[0]
        f_true = (b["env_forces"].double().nan_to_num(0.0) @ X_WE[..., :3, :3].transpose(-1, -2)).numpy()
        act_true = b["env_active"].numpy() & real[:, None]
        rest = b["at_rest"].numpy()
        assert solved.all() and np.array_equal(active, act_true)
        vertex, net = _force_errors(f, active, f_true, act_true)
        # Drake's forces balance to a few mN at rest; the QP's minimum-norm split matches them
        assert np.nanmax(vertex[rest]) < 0.1 and np.max(net[rest]) < 0.05, (vertex[rest], net[rest])
