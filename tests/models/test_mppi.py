"""MPPI contact servoing (Eq. 3.3) on a toy linear model, the learned model and the rigid baseline; swept-area IoU."""

import time

import numpy as np
import pytest
import torch

from contactkit.errors import ContactkitError, SchemaError
from contactkit.geometry.so3_torch import action_to_pose
from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel, RigidBaseline
from contactkit.models.mppi import ContactTrajectoryFollower, MPPIConfig, MPPIController, swept_area_iou

LINE0 = np.array([[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0]])


class ToyLineModel:
    """A known linear contact model with the planning interface.

    The observation "points" are the two endpoints of the current contact line
    in W; an action translates the line by its first three components (the
    rotation part does nothing). Contact likelihood falls off linearly with
    the line's mean height above z = 0, reaching 0 at 1 cm.
    """

    def encode(self, points, wrench_hist):
        return points.reshape(points.shape[0], 6).double()

    def unroll(self, state, actions, X_WE0):
        steps = torch.cumsum(actions[..., :3].double(), dim=1)
        offsets = torch.cat([torch.zeros_like(steps[:, :1]), steps], dim=1)
        line_W = state.reshape(-1, 1, 2, 3) + offsets[:, :, None, :]
        height = line_W[..., 2].mean(-1)
        return {"line_W": line_W, "contact_prob": (1.0 - height / 0.01).clamp(0.0, 1.0)}


def line_error(a, b):
    return min(np.linalg.norm(a - b, axis=1).mean(), np.linalg.norm(a - b[::-1], axis=1).mean())


def test_mppi_drives_toy_model_to_goal():
    controller = MPPIController(ToyLineModel(), MPPIConfig(seed=0))
    goal = LINE0 + [0.03, -0.02, 0.0]
    line, errors, costs = LINE0.copy(), [], []
    for _ in range(25):
        plan = controller.plan(line, None, goal)
        line = line + plan.action[:3]  # the toy world executes the translation exactly
        errors.append(line_error(line, goal))
        costs.append(plan.cost)
    assert errors[-1] < 0.002, errors
    assert errors[-1] < 0.2 * line_error(LINE0, goal)
    assert costs[-1] < costs[0]
    # Actions stay inside the bounds even when the goal is far.
    assert np.all(np.abs(plan.actions[:, :3]) <= 0.02 + 1e-9)


def test_action_bounds_hold_for_a_far_goal():
    cfg = MPPIConfig(seed=1, action_low=(-0.005,) * 3 + (-0.1,) * 3, action_high=(0.005,) * 3 + (0.1,) * 3)
    controller = MPPIController(ToyLineModel(), cfg)
    plan = controller.plan(LINE0, None, LINE0 + [1.0, 0, 0])
    assert np.all(plan.actions[:, :3] <= 0.005 + 1e-9) and np.all(plan.actions[:, :3] >= -0.005 - 1e-9)
    assert plan.action[0] > 0.004  # pushes against the bound towards the goal


def test_cost_is_eq_3_3():
    controller = MPPIController(ToyLineModel(), MPPIConfig(horizon=2))
    line_W = torch.tensor(np.stack([LINE0] * 3), dtype=torch.float64)[None].repeat(2, 1, 1, 1)
    line_W[1, 1:] += torch.tensor([0.0, 0.003, 0.004], dtype=torch.float64)  # 5 mm off at t = 1, 2
    out = {"line_W": line_W, "contact_prob": torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.2, 0.5]])}
    goals = torch.tensor(np.stack([LINE0, LINE0[::-1].copy()]))  # order of the goal endpoints is irrelevant
    cost = controller.cost(out, goals)
    # Sample 1: 2 x 5 mm, plus phi (0.45 - 0.2) at t=1; 0.5 >= psi at t=2 is not penalised.
    np.testing.assert_allclose(cost.numpy(), [0.0, 0.010 + 0.05 * 0.25], atol=1e-7)


def test_contact_penalty_keeps_contact():
    """A goal 2 cm above the table: without the penalty MPPI lifts off; with a big phi it stays in contact."""
    goal = LINE0 + [0.0, 0.0, 0.02]
    heights = {}
    for phi in (0.0, 1.0):
        controller = MPPIController(ToyLineModel(), MPPIConfig(seed=2, contact_weight=phi))
        line = LINE0.copy()
        for _ in range(15):
            line = line + controller.command(line, None, goal)[:3]
        heights[phi] = line[:, 2].mean()
    assert heights[0.0] > 0.015
    assert heights[1.0] < 0.01 * (1 - 0.45) + 1e-3  # at most where the likelihood reaches psi


def test_warm_start_shifts_the_mean():
    controller = MPPIController(ToyLineModel(), MPPIConfig(seed=3))
    plan = controller.plan(LINE0, None, LINE0 + [0.03, 0, 0])
    np.testing.assert_allclose(controller.mean[:-1].double().numpy(), plan.actions[1:], atol=1e-7)
    assert np.all(controller.mean[-1].numpy() == 0)
    controller.reset()
    assert float(controller.mean.abs().sum()) == 0.0


def test_follower_walks_the_goal_trajectory():
    goals = np.stack([LINE0 + [0.01 * k, 0.0, 0.0] for k in range(1, 6)])
    follower = ContactTrajectoryFollower(MPPIController(ToyLineModel(), MPPIConfig(seed=4)), goals, epsilon=0.004)
    line, indices = LINE0.copy(), []
    for _ in range(15):
        if follower.done:
            break
        line = line + follower.command(line, None, np.eye(4))[:3]
        indices.append(follower.index)
    assert follower.done, indices
    assert indices == sorted(indices)
    assert len(indices) <= 8  # one goal per step once on the way
    assert line_error(line, goals[-1]) < 0.006
    assert np.all(follower.command(line, None, np.eye(4)) == 0)


def test_bad_inputs_raise():
    controller = MPPIController(ToyLineModel())
    with pytest.raises(ContactkitError, match="non-finite"):
        controller.plan(LINE0, None, np.full((2, 3), np.nan))
    with pytest.raises(SchemaError):
        controller.plan(LINE0, None, np.zeros((3, 3)))
    with pytest.raises(SchemaError):
        MPPIConfig(noise_sigma=(0.1,) * 5)
    with pytest.raises(SchemaError):
        ContactTrajectoryFollower(controller, np.zeros((0, 2, 3)))


def test_rigid_baseline_servos_a_blade_in_world():
    """Swap in the rigid baseline: moving E by the commanded actions drags the contact line to the goal."""
    x = torch.linspace(-0.05, 0.05, 11, dtype=torch.float64)
    blade = torch.stack([x, torch.zeros_like(x), torch.full_like(x, -0.1)], -1)  # the blade's edge, in E
    rigid = RigidBaseline(blade)
    X_WE = np.eye(4)
    X_WE[2, 3] = 0.098  # 2 mm into the table
    goal = np.array([[-0.05, 0.0, -0.002], [0.05, 0.0, -0.002]]) + [0.02, 0.01, 0.0]
    cfg = MPPIConfig(seed=5, action_low=(-0.01,) * 3 + (-0.05,) * 3, action_high=(0.01,) * 3 + (0.05,) * 3,
                     noise_sigma=(0.004,) * 3 + (0.01,) * 3)
    controller = MPPIController(rigid, cfg)
    for _ in range(12):
        a = controller.command(np.zeros((1, 3)), None, goal, X_WE)
        X_WE = X_WE @ action_to_pose(torch.from_numpy(a)).numpy()
    edge_W = (X_WE[:3, :3] @ blade.numpy().T).T + X_WE[:3, 3]
    realised = np.array([edge_W[0], edge_W[-1]])
    assert line_error(realised, goal) < 0.004


def test_mppi_timing_learned_model_k512_h3_p512(capsys):
    torch.manual_seed(0)
    model = ContactDynamicsModel(ContactDynamicsConfig())
    controller = MPPIController(model, MPPIConfig(seed=6))
    points, wrench = np.random.default_rng(0).normal(size=(512, 3)) * 0.1, np.zeros((4, 6))
    goal = LINE0 - [0, 0, 0.1]
    controller.command(points, wrench, goal, np.eye(4))  # warm-up
    n = 5
    start = time.perf_counter()
    for _ in range(n):
        action = controller.command(points, wrench, goal, np.eye(4))
    ms = (time.perf_counter() - start) / n * 1e3
    assert action.shape == (6,) and np.all(np.isfinite(action))
    with capsys.disabled():
        print(f"\n[timing] MPPI command, full model, K=512 H=3 P=512, CPU x{torch.get_num_threads()}: {ms:.1f} ms")


@pytest.mark.gpu
def test_mppi_on_cuda_matches_cpu_rollouts():
    torch.manual_seed(0)
    model = ContactDynamicsModel(ContactDynamicsConfig()).eval()
    points, wrench, actions = torch.randn(8, 512, 3) * 0.1, torch.randn(8, 4, 6), torch.randn(8, 3, 6) * 0.01
    cpu = model.rollout(points, wrench, actions)
    gpu = model.cuda().rollout(points.cuda(), wrench.cuda(), actions.cuda())
    for key in ("line_W", "contact_prob", "X_WE"):
        torch.testing.assert_close(gpu[key].cpu(), cpu[key], atol=1e-4, rtol=1e-4, msg=key)
    controller = MPPIController(model, MPPIConfig(seed=7))
    assert controller.device.type == "cuda"
    action = controller.command(points[0].numpy(), wrench[0].numpy(), LINE0 - [0, 0, 0.1], np.eye(4))
    assert action.shape == (6,) and np.all(np.isfinite(action))


# --------------------------------------------------------------------------- swept-area IoU (3.4.4)


def sweep(x0, x1, y0=0.0, y1=0.1, n=2):
    """Lines parallel to y from y0 to y1, translated from x0 to x1 in n steps: sweeps [x0, x1] x [y0, y1]."""
    return np.array([[[x, y0, 0.0], [x, y1, 0.0]] for x in np.linspace(x0, x1, n)])


def test_iou_identical_disjoint_and_half():
    goal = sweep(0.0, 0.1, n=5)
    assert swept_area_iou(goal, goal) == 1.0
    assert swept_area_iou(goal, sweep(0.2, 0.3)) == 0.0
    # Realised sweeps only the lower half of the goal square: IoU = 0.5 / 1.
    assert swept_area_iou(goal, sweep(0.0, 0.1, y1=0.05)) == pytest.approx(0.5, abs=0.02)
    # Shifted by half a width: intersection 0.5, union 1.5.
    assert swept_area_iou(goal, sweep(0.05, 0.15)) == pytest.approx(1 / 3, abs=0.02)
    # Endpoint order of the realised lines does not matter.
    assert swept_area_iou(goal, sweep(0.0, 0.1, n=3)[:, ::-1]) == pytest.approx(1.0, abs=0.02)


def test_iou_counts_only_pairs_in_contact():
    goal = sweep(0.0, 0.1)
    realised = sweep(0.0, 0.1, n=3)  # x = 0, 0.05, 0.1
    assert swept_area_iou(goal, realised, [True, True, False]) == pytest.approx(0.5, abs=0.02)
    assert swept_area_iou(goal, realised, [True, False, True]) == 0.0


def test_iou_pivoting_line_sweeps_two_wedges():
    """A 10 cm line turning 60 deg about its centre sweeps two triangles of r^2 sin(60)/2 each (r = 5 cm)."""
    r, angle = 0.05, np.pi / 3
    d0, d1 = np.array([1.0, 0.0, 0.0]), np.array([np.cos(angle), np.sin(angle), 0.0])
    pivot = np.array([[-r * d0, r * d0], [-r * d1, r * d1]])
    square = np.array([[[-0.1, -0.1, 0], [0.1, -0.1, 0]], [[-0.1, 0.1, 0], [0.1, 0.1, 0]]])  # 0.04 m^2
    iou = swept_area_iou(square, pivot, resolution=2e-4)
    assert iou == pytest.approx(r * r * np.sin(angle) / 0.04, rel=0.03)


def test_iou_table_frame_and_errors():
    goal = sweep(0.0, 0.1)
    X_WT = np.eye(4)
    X_WT[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # table plane is W's xz
    to_W = lambda lines: lines @ X_WT[:3, :3].T  # noqa: E731
    assert swept_area_iou(to_W(goal), to_W(sweep(0.0, 0.1, y1=0.05)), X_WT=X_WT) == pytest.approx(0.5, abs=0.02)
    with pytest.raises(ContactkitError, match="no area"):
        swept_area_iou(goal[:1], goal)
    with pytest.raises(SchemaError):
        swept_area_iou(goal, goal, [True])


def test_the_step_before_reaches_a_model_that_reads_it():
    torch.manual_seed(0)
    cfg = ContactDynamicsConfig(prev_step=True, latent=16, wrench_embed=8, action_embed=8, pointnet_widths=(8,),
                                pointnet_head=(), wrench_hidden=(8,), dynamics_hidden=(16,), offset_hidden=(8,),
                                contact_hidden=(8,), line_hidden=(8,), wrench_head_hidden=(8,))
    model = ContactDynamicsModel(cfg)
    seen = []
    model.wrench_mlp.register_forward_hook(lambda mod, args, out: seen.append(args[0][0, -12:].clone()))
    rng = np.random.default_rng(0)
    points, hist = rng.normal(size=(64, 3)) * 0.05, rng.normal(size=(4, 6))
    prev_w, prev_a = rng.normal(size=6), rng.normal(size=6) * 0.01
    controller = MPPIController(model, MPPIConfig(seed=0, n_samples=8, n_iterations=1))
    follower = ContactTrajectoryFollower(controller, LINE0[None], epsilon=1e-9)
    follower.command(points, hist, np.eye(4), prev_wrench=prev_w, prev_action=prev_a)
    expected = torch.cat([model.normalize("wrench", torch.as_tensor(prev_w, dtype=torch.float32)),
                          model.normalize("action", torch.as_tensor(prev_a, dtype=torch.float32))])
    torch.testing.assert_close(seen[-1], expected)
    controller.plan(points, hist, LINE0)  # without them: held still
    held = torch.cat([model.normalize("wrench", torch.as_tensor(hist[-1], dtype=torch.float32)),
                      model.normalize("action", torch.zeros(6))])
    torch.testing.assert_close(seen[-1], held)
    with pytest.raises(ContactkitError, match="prev_action"):
        controller.plan(points, hist, LINE0, prev_action=np.full(6, np.nan))
    # a model without the option (the rigid baseline here too) is not handed them
    plain = MPPIController(ContactDynamicsModel(ContactDynamicsConfig(
        latent=16, wrench_embed=8, action_embed=8, pointnet_widths=(8,), pointnet_head=(), wrench_hidden=(8,))),
        MPPIConfig(seed=0, n_samples=8, n_iterations=1))
    assert np.isfinite(plain.plan(points, hist, LINE0, prev_wrench=prev_w, prev_action=prev_a).action).all()
