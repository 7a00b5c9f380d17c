"""The planner's fused rollout (PlanningRollout) against the model's own unroll, and MPPI with and without it."""

import dataclasses

import numpy as np
import pytest
import torch

from contactkit.errors import SchemaError
from contactkit.geometry.so3_torch import exp_so3
from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel
from contactkit.models.contact_dynamics.planning import PlanningRollout, _rotation
from contactkit.models.mppi import MPPIConfig, MPPIController

SIGMA = torch.tensor([0.004] * 3 + [0.03] * 3)
STATS = {
    "wrench": {"mean": [0.0, 0.0, 5.0, 0.0, 0.0, 0.0], "std": [2.0, 2.0, 5.0, 0.2, 0.2, 0.1]},
    "line": {"mean": [0.0, 0.0, -0.15], "std": [0.03, 0.03, 0.01]},
    "action": {"mean": [0.001] * 6, "std": [0.004] * 3 + [0.03] * 3},
    "delta_a": {"mean": [0.0005] * 6, "std": [0.001] * 3 + [0.01] * 3},
    "points": {"mean": [0.03, -0.02, 0.26], "std": [0.1, 0.1, 0.04]},
}
TABLE = dict(table_height=True, table_state=True, normalize_points=True)


def small_cfg(**kw) -> ContactDynamicsConfig:
    base = dict(latent=16, wrench_embed=8, action_embed=8, pointnet_widths=(8, 16), pointnet_head=(),
                wrench_hidden=(8,), dynamics_hidden=(24, 12), offset_hidden=(8, 8), contact_hidden=(8,),
                line_hidden=(8, 8), wrench_head_hidden=(8,))
    base.update(kw)
    return ContactDynamicsConfig(**base)


# Every branch of the fused rollout: f's last layer folded or not (residual, one layer, wider than the
# latent), no offset head, no wrench input, the carried plane with and without keypoints (learned, the
# lowest points, each height read), heads without hidden layers.
CONFIGS = {
    "full": small_cfg(),
    "no_offset": small_cfg(variant="no_offset"),
    "vision_only": small_cfg(variant="vision_only"),
    "residual": small_cfg(dynamics_residual=True),
    "one_layer_f": small_cfg(dynamics_hidden=(), line_hidden=(), contact_hidden=()),
    "wide_f": small_cfg(dynamics_hidden=(64,)),
    "table_state": small_cfg(**TABLE),
    "keypoints_learned": small_cfg(**TABLE, tool_keypoints=4, keypoints_from="learned", keypoint_encoder="own"),
    "keypoints_each_residual": small_cfg(**TABLE, tool_keypoints=3, head_heights="each", dynamics_residual=True),
    "keypoints_no_offset": small_cfg(**TABLE, tool_keypoints=3, variant="no_offset"),
}


def _model(cfg: ContactDynamicsConfig, seed: int = 0) -> ContactDynamicsModel:
    torch.manual_seed(seed)
    model = ContactDynamicsModel(cfg)
    model.set_normalization(STATS)
    return model.eval()


def _observation(seed: int = 0, n: int = 48):
    rng = np.random.default_rng(seed)
    tool = np.stack([0.05 * rng.uniform(-1, 1, n), 0.03 * rng.uniform(-1, 1, n),
                     -0.15 + 0.01 * rng.uniform(size=n)], -1)
    table = np.stack([0.1 * rng.uniform(-1, 1, n), 0.1 * rng.uniform(-1, 1, n), np.full(n, -0.16)], -1)
    points = np.concatenate([tool, table]).astype(np.float32)
    wrench = (np.array([0.3, -0.2, 6.0, 0.01, -0.02, 0.0]) + 0.2 * rng.standard_normal((4, 6))).astype(np.float32)
    X_WE = np.diag([1.0, -1.0, -1.0, 1.0])
    X_WE[:3, 3] = [0.5, 0.1, 0.15]
    return points, wrench, X_WE


def _reference_and_fused(model, K: int, T: int, seed: int = 0, zero_first: bool = True):
    points, wrench, X_WE = _observation(seed)
    with torch.no_grad():
        z0 = model.encode(torch.from_numpy(points)[None], torch.from_numpy(wrench)[None])
    gen = torch.Generator().manual_seed(seed)
    actions = torch.randn(K, T, 6, generator=gen) * SIGMA * 2
    if zero_first:
        actions[0] = 0.0  # MPPI's noise-free mean sample from a zero start: zero rotations
    X = torch.as_tensor(X_WE)[None]
    with torch.no_grad():
        ref = model.unroll(z0.expand(K, -1), actions, X.expand(K, 4, 4))
    return ref, model.planning_rollout()(z0, actions, X)


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("K,T", [(1, 1), (7, 3), (5, 4)])
def test_fused_rollout_equals_unroll(name, K, T):
    ref, fused = _reference_and_fused(_model(CONFIGS[name]), K, T)
    assert fused["line_W"].shape == (K, T + 1, 2, 3) and fused["line_W"].dtype == torch.float64
    assert fused["contact_prob"].shape == (K, T + 1)
    torch.testing.assert_close(fused["line_W"], ref["line_W"], atol=2e-7, rtol=1e-6)
    torch.testing.assert_close(fused["contact_prob"], ref["contact_prob"], atol=2e-7, rtol=1e-6)
    # the check has teeth: samples and steps really differ
    assert K == 1 or ref["line_W"][:, 1:].std(0).max() > 1e-4
    assert (ref["line_W"][:, -1] - ref["line_W"][:, 0]).abs().max() > 1e-4


def test_fold_is_taken_where_it_saves_products():
    assert PlanningRollout(_model(CONFIGS["full"])).fold
    assert not PlanningRollout(_model(CONFIGS["residual"])).fold  # the latent itself is needed
    assert not PlanningRollout(_model(CONFIGS["one_layer_f"])).fold  # nothing to fold
    assert not PlanningRollout(_model(CONFIGS["wide_f"])).fold  # 64 wide into a 16 latent: folding costs more
    assert PlanningRollout(_model(ContactDynamicsConfig())).fold  # thesis A.1 sizes


def test_rotation_matches_exp_so3_at_every_angle():
    gen = torch.Generator().manual_seed(0)
    for scale in (0.0, 1e-9, 1e-4, 0.03, 1.0, 3.0):
        w = torch.randn(40, 3, generator=gen, dtype=torch.float64) * scale
        w[:3] = 0.0
        ours = _rotation(w.t())  # component-major: (3, N) -> (3, 3, N)
        torch.testing.assert_close(ours.permute(2, 0, 1), exp_so3(w), atol=1e-14, rtol=0)


def test_bad_shapes_raise():
    model = _model(CONFIGS["full"])
    rollout = model.planning_rollout()
    z0, X = torch.zeros(1, model.cfg.state_dim), torch.eye(4, dtype=torch.float64)[None]
    with pytest.raises(SchemaError, match="z0"):
        rollout(torch.zeros(2, model.cfg.state_dim), torch.zeros(2, 3, 6), X.expand(2, 4, 4))
    with pytest.raises(SchemaError, match="actions"):
        rollout(z0, torch.zeros(4, 3, 5), X)
    with pytest.raises(SchemaError, match="actions"):
        rollout(z0, torch.zeros(4, 0, 6), X)


def _plans(model, fused: bool, n_steps: int = 3, **kw):
    points, wrench, X_WE = _observation(3)
    with torch.no_grad():
        z0 = model.encode(torch.from_numpy(points)[None], torch.from_numpy(wrench)[None])
        goals = model.unroll(z0, torch.full((1, 3, 6), 0.003), torch.as_tensor(X_WE)[None])["line_W"][0, 1:]
    controller = MPPIController(model, MPPIConfig(seed=11, n_samples=64, fused_rollout=fused, **kw))
    return [controller.plan(points, wrench, goals.numpy(), X_WE) for _ in range(n_steps)]


@pytest.mark.parametrize("name", ["full", "keypoints_learned"])
def test_mppi_plans_the_same_with_and_without_the_fused_rollout(name):
    """Same seed, same noise: the fused rollout changes only float rounding, so the plans agree."""
    model = _model(CONFIGS[name])
    for n_iterations in (1, 3):
        fused, generic = (_plans(model, flag, n_iterations=n_iterations) for flag in (True, False))
        for a, b in zip(fused, generic):
            np.testing.assert_allclose(a.actions, b.actions, atol=1e-6)
            np.testing.assert_allclose(a.line_W, b.line_W, atol=1e-6)
            np.testing.assert_allclose(a.contact_prob, b.contact_prob, atol=1e-6)
            assert a.cost == pytest.approx(b.cost, abs=1e-6)
        assert np.abs(fused[0].actions).max() > 1e-4  # it planned a move


def test_fused_rollout_follows_weight_changes():
    """An in-place weight update (what an optimiser step or load_state_dict does) reaches the next plan."""
    model = _model(CONFIGS["full"])
    points, wrench, X_WE = _observation(4)
    goal = np.array([[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0]])
    cfg = MPPIConfig(seed=1, n_samples=16, n_iterations=1)
    controller = MPPIController(model, cfg)
    before = controller.plan(points, wrench, goal, X_WE)
    with torch.no_grad():
        model.line_head[-1].bias.add_(0.5)
    # the same start again (zero mean, same noise), without reset(), which would drop the cache anyway
    controller.mean = torch.zeros_like(controller.mean)
    controller.generator.manual_seed(1)
    after = controller.plan(points, wrench, goal, X_WE)
    reference = MPPIController(model, dataclasses.replace(cfg, fused_rollout=False)).plan(points, wrench, goal, X_WE)
    np.testing.assert_allclose(after.line_W, reference.line_W, atol=1e-6)
    assert np.abs(after.line_W - before.line_W).max() > 1e-3


def test_a_model_without_the_fused_rollout_uses_unroll():
    model = _model(CONFIGS["full"])
    fused, generic = (MPPIController(model, MPPIConfig(fused_rollout=flag))._fused_rollout() for flag in (True, False))
    assert isinstance(fused, PlanningRollout) and generic is None
    assert dataclasses.replace(MPPIConfig(), fused_rollout=False).fused_rollout is False


def test_command_is_plan_without_the_report():
    model = _model(CONFIGS["full"])
    points, wrench, X_WE = _observation(5)
    goal = np.array([[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0]])
    planner, commander = (MPPIController(model, MPPIConfig(seed=2, n_samples=32)) for _ in range(2))
    for _ in range(3):
        plan = planner.plan(points, wrench, goal, X_WE)
        action = commander.command(points, wrench, goal, X_WE)
        np.testing.assert_array_equal(action, plan.action)
        np.testing.assert_array_equal(commander.last_actions, plan.actions)
        np.testing.assert_array_equal(planner.last_actions, plan.actions)
    assert np.abs(action).max() > 1e-4


def test_the_robot_side_predictor_plans_with_the_fused_rollout():
    from contactkit.serve.family_contact_dynamics_torch import ContactDynamicsPredictor

    model = _model(CONFIGS["keypoints_learned"])
    predictor = ContactDynamicsPredictor(model, {})
    points, wrench, X_WE = _observation(6)
    goal = np.array([[-0.05, 0.0, -0.16], [0.05, 0.0, -0.16]])
    fused = MPPIController(predictor, MPPIConfig(seed=3, n_samples=32))
    generic = MPPIController(predictor, MPPIConfig(seed=3, n_samples=32, fused_rollout=False))
    assert isinstance(fused._fused_rollout(), PlanningRollout)
    np.testing.assert_allclose(fused.command(points, wrench, goal, X_WE), generic.command(points, wrench, goal, X_WE),
                               atol=1e-6)
