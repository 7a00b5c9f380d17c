"""Chapter III contact-feature dynamics: variants, pose propagation, Eq. 3.2 loss, rigid baseline."""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from contactkit.errors import ContactkitError, SchemaError
from contactkit.geometry.so3_torch import action_to_pose, transform_points
from contactkit.models.contact_dynamics import (
    VARIANTS,
    ContactDynamicsConfig,
    ContactDynamicsModel,
    RigidBaseline,
    RigidBaselineConfig,
    centre_of_pressure,
    contact_dynamics_loss,
    dominant_plane,
    line_distance,
    line_error_world,
    line_to_world,
    move_plane,
    propagate_poses,
    realised_action_offset,
)

B, T, P = 3, 3, 64


def small_cfg(**kw) -> ContactDynamicsConfig:
    """An 8/16-wide model: same structure as the thesis sizes, fast to run."""
    base = dict(
        latent=16, wrench_embed=8, action_embed=8, pointnet_widths=(8, 16), pointnet_head=(),
        wrench_hidden=(8,), dynamics_hidden=(16,), offset_hidden=(8,), contact_hidden=(8,),
        line_hidden=(8,), wrench_head_hidden=(8,),
    )
    base.update(kw)
    return ContactDynamicsConfig(**base)


def random_poses(n: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    X = np.tile(np.eye(4), (n, 1, 1))
    X[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    X[:, :3, 3] = rng.normal(size=(n, 3))
    return torch.from_numpy(X)


def make_batch(seed: int = 0, b: int = B, t: int = T, p: int = P) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "points": torch.randn(b, t + 1, p, 3, generator=g) * 0.1,
        "wrench_hist": torch.randn(b, t + 1, 4, 6, generator=g),
        "action": torch.randn(b, t, 6, generator=g) * 0.01,
        "delta_a": torch.randn(b, t, 6, generator=g) * 0.002,
        "contact": torch.tensor([[1, 1, 0, 1], [0, 1, 1, 1], [1, 0, 0, 0]], dtype=torch.bool)[:b, : t + 1],
        "line": torch.randn(b, t + 1, 2, 3, generator=g) * 0.05,
        "wrench": torch.randn(b, t + 1, 6, generator=g),
    }


# --------------------------------------------------------------------------- config


def test_config_defaults_follow_appendix_a1():
    cfg = ContactDynamicsConfig()
    assert (cfg.latent, cfg.wrench_embed, cfg.action_embed, cfg.n_wrench_hist, cfg.horizon) == (128, 64, 64, 4, 3)
    assert (cfg.alpha, cfg.beta, cfg.gamma, cfg.rho) == (100.0, 0.1, 0.1, 0.1)
    model = ContactDynamicsModel(cfg)
    assert model.dynamics_mlp[0].in_features == 192  # [z (128), z^a (64)]
    assert [m.out_features for m in model.dynamics_mlp if isinstance(m, torch.nn.Linear)] == [256, 128, 128]
    assert [m.out_features for m in model.offset_mlp if isinstance(m, torch.nn.Linear)] == [128, 64, 6]
    assert [m.out_features for m in model.wrench_mlp if isinstance(m, torch.nn.Linear)] == [64, 64, 64]


@pytest.mark.parametrize(
    "kw",
    [dict(variant="rigid"), dict(wrench_embed=128), dict(alpha=-1.0), dict(latent=0), dict(line_order="x"),
     dict(line_robust=-0.1), dict(loss_space="raw"), dict(dynamics_hidden=(256, 0)), dict(pointnet_widths=())],
)
def test_config_rejects_bad_values(kw):
    with pytest.raises(SchemaError):
        ContactDynamicsConfig(**kw)


def test_config_dict_round_trip():
    cfg = small_cfg(variant="no_offset", alpha=3.0)
    d = cfg.to_dict()
    assert isinstance(d["pointnet_widths"], list)
    assert ContactDynamicsConfig.from_dict(d) == cfg
    with pytest.raises(SchemaError):
        ContactDynamicsConfig.from_dict({**d, "colour": 1})


# --------------------------------------------------------------------------- model


@pytest.mark.parametrize("variant", VARIANTS)
def test_rollout_shapes(variant):
    model = ContactDynamicsModel(ContactDynamicsConfig(variant=variant))
    X_WE0 = random_poses(B, 0)
    out = model.rollout(torch.randn(B, P, 3) * 0.1, torch.randn(B, 4, 6), torch.randn(B, T, 6) * 0.01, X_WE0)
    shapes = {k: tuple(v.shape) for k, v in out.items()}
    assert shapes == {
        "z": (B, T + 1, 128), "contact_logit": (B, T + 1), "contact_prob": (B, T + 1), "line": (B, T + 1, 2, 3),
        "wrench": (B, T + 1, 6), "delta_a": (B, T, 6), "X_WE": (B, T + 1, 4, 4), "line_W": (B, T + 1, 2, 3),
    }
    assert out["X_WE"].dtype == torch.float64
    assert torch.equal(out["X_WE"][:, 0], X_WE0)
    assert torch.allclose(out["contact_prob"], torch.sigmoid(out["contact_logit"]))
    assert all(torch.isfinite(v).all() for v in out.values())


def test_no_offset_predicts_zero_offsets_and_propagates_commands():
    model = ContactDynamicsModel(small_cfg(variant="no_offset"))
    assert model.offset_mlp is None
    assert not any("offset" in name for name, _ in model.named_parameters())
    actions = torch.randn(B, T, 6) * 0.05
    X_WE0 = random_poses(B, 1)
    out = model.rollout(torch.randn(B, P, 3), torch.randn(B, 4, 6), actions, X_WE0)
    assert torch.equal(out["delta_a"], torch.zeros(B, T, 6))
    assert torch.allclose(out["X_WE"], propagate_poses(X_WE0, actions))


def test_full_model_offsets_move_the_frames():
    model = ContactDynamicsModel(small_cfg())
    actions = torch.randn(B, T, 6) * 0.05
    out = model.rollout(torch.randn(B, P, 3), torch.randn(B, 4, 6), actions, random_poses(B, 2))
    assert out["delta_a"].abs().sum() > 0
    in_E0 = model.rollout(torch.randn(B, P, 3), torch.randn(B, 4, 6), actions)  # no X_WE0: poses in E_0
    assert torch.equal(in_E0["X_WE"][:, 0], torch.eye(4, dtype=torch.float64).expand(B, 4, 4))
    assert not torch.allclose(out["X_WE"][:, 1:], propagate_poses(out["X_WE"][:, 0], actions)[:, 1:])


def test_vision_only_has_no_wrench_parameters_and_ignores_wrench():
    model = ContactDynamicsModel(small_cfg(variant="vision_only"))
    assert model.wrench_mlp is None
    assert not any("wrench_mlp" in name for name, _ in model.named_parameters())
    points = torch.randn(B, P, 3)
    z = model.encode(points, torch.randn(B, 4, 6))
    assert z.shape == (B, 16)
    assert torch.equal(z, model.encode(points, torch.randn(B, 4, 6) * 100))
    assert torch.equal(z, model.encode(points, None))
    full = ContactDynamicsModel(small_cfg())
    assert not torch.allclose(full.encode(points, torch.randn(B, 4, 6)), full.encode(points, torch.randn(B, 4, 6)))
    with pytest.raises(SchemaError):
        full.encode(points, None)


def test_encoder_is_point_order_invariant():
    model = ContactDynamicsModel(small_cfg())
    points, wrench = torch.randn(B, P, 3), torch.randn(B, 4, 6)
    perm = torch.randperm(P)
    assert torch.allclose(model.encode(points, wrench), model.encode(points[:, perm], wrench), atol=1e-6)


def test_batched_rollout_equals_per_sample_loop():
    torch.manual_seed(0)
    model = ContactDynamicsModel(ContactDynamicsConfig()).eval()
    points, wrench, actions = torch.randn(5, 512, 3) * 0.1, torch.randn(5, 4, 6), torch.randn(5, T, 6) * 0.01
    X_WE0 = random_poses(5, 3)
    batched = model.rollout(points, wrench, actions, X_WE0)
    for i in range(5):
        single = model.rollout(points[i : i + 1], wrench[i : i + 1], actions[i : i + 1], X_WE0[i : i + 1])
        for key, value in single.items():
            torch.testing.assert_close(batched[key][i : i + 1], value, atol=1e-5, rtol=1e-5, msg=key)


def test_normalization_gives_si_outputs_and_is_saved():
    model = ContactDynamicsModel(small_cfg())
    stats = {
        "wrench_hist": {"mean": [1.0] * 6, "std": [2.0] * 6, "q50": [0] * 6},
        "line": {"mean": [0.1, 0.2, -0.3], "std": [0.01, 0.02, 0.0]},
        "action": {"mean": [0.0] * 6, "std": [0.01] * 6},
        "delta_a": {"mean": [0.0] * 6, "std": [0.001] * 6},
    }
    with pytest.raises(SchemaError, match="wrench"):
        model.set_normalization(stats)
    model.set_normalization(stats, names={"wrench": "wrench_hist"})
    assert torch.equal(model.line_std, torch.tensor([0.01, 0.02, 1.0]))  # a zero std becomes 1
    # Zero the last layer of the line head: the SI output is then exactly the mean.
    torch.nn.init.zeros_(model.line_head[-1].weight)
    torch.nn.init.zeros_(model.line_head[-1].bias)
    _, line, _ = model.decode(torch.randn(4, 16))
    assert torch.allclose(line, torch.tensor([0.1, 0.2, -0.3]).expand(4, 2, 3))
    # Wrench input: a history at the mean with std 2 is the normalised zero input.
    z_mean = model.encode(torch.ones(1, P, 3), torch.ones(1, 4, 6))
    plain = ContactDynamicsModel(small_cfg())
    plain.load_state_dict(model.state_dict())  # buffers travel with the weights
    assert torch.equal(plain.wrench_std, torch.full((6,), 2.0))
    assert torch.allclose(plain.encode(torch.ones(1, P, 3), torch.ones(1, 4, 6)), z_mean)
    # A whole stats.json document works too.
    doc = {"schema_version": 1, "kind": "contact_dynamics", "fields": {**stats, "wrench": stats["wrench_hist"]}}
    plain.set_normalization(doc)
    assert torch.equal(plain.wrench_mean, torch.ones(6))
    with pytest.raises(SchemaError, match="empty"):
        plain.set_normalization({**doc["fields"], "action": {"mean": [None] * 6, "std": [None] * 6}})
    with pytest.raises(SchemaError, match="channels"):
        model.set_normalization({**stats, "action": {"mean": [0.0] * 3, "std": [1.0] * 3}}, {"wrench": "wrench_hist"})


# --------------------------------------------------------------------------- geometry helpers


def test_propagate_poses_matches_numpy_scipy_loop():
    rng = np.random.default_rng(5)
    X0 = random_poses(4, 5)
    actions = rng.normal(size=(4, 5, 6)) * [0.02, 0.02, 0.02, 0.3, 0.3, 0.3]
    offsets = rng.normal(size=(4, 5, 6)) * [0.005, 0.005, 0.005, 0.05, 0.05, 0.05]
    out = propagate_poses(X0, torch.from_numpy(actions), torch.from_numpy(offsets)).numpy()

    def T_np(a):
        X = np.eye(4)
        X[:3, :3] = Rotation.from_rotvec(a[3:]).as_matrix()
        X[:3, 3] = a[:3]
        return X

    for b in range(4):
        X = X0[b].numpy()
        np.testing.assert_allclose(out[b, 0], X)
        for t in range(5):
            X = X @ T_np(actions[b, t]) @ T_np(offsets[b, t])
            np.testing.assert_allclose(out[b, t + 1], X, atol=1e-12)


def test_realised_action_offset_inverts_propagation():
    X_t = random_poses(6, 6)
    a = torch.randn(6, 6, dtype=torch.float64) * 0.1
    delta = torch.randn(6, 6, dtype=torch.float64) * 0.01
    X_next = X_t @ action_to_pose(a) @ action_to_pose(delta)
    assert torch.allclose(realised_action_offset(X_t, X_next, a), delta, atol=1e-10)


def test_line_distance_uses_better_endpoint_order():
    a = torch.tensor([[0.0, 0, 0], [0.1, 0, 0]])
    assert float(line_distance(a, a.flip(0))) == 0.0
    shifted = a + torch.tensor([0.0, 0.003, 0.004])
    assert abs(float(line_distance(a, shifted.flip(0))) - 0.005) < 1e-7


def test_line_error_world_sees_a_wrong_frame():
    """The same E-frame line in a frame 1 cm off is 1 cm off in W: the No Offset failure mode."""
    line_E = torch.tensor([[[-0.05, 0.0, -0.1], [0.05, 0.0, -0.1]]], dtype=torch.float64)
    X_true = random_poses(1, 7)
    X_pred = X_true @ action_to_pose(torch.tensor([[0.0, 0.01, 0.0, 0, 0, 0]], dtype=torch.float64))
    assert float(line_error_world(line_E, X_true, line_E, X_true)) == 0.0
    assert abs(float(line_error_world(line_E, X_pred, line_E, X_true)) - 0.01) < 1e-12
    assert line_to_world(X_true, line_E).shape == (1, 2, 3)


# --------------------------------------------------------------------------- loss


@pytest.mark.parametrize("variant", VARIANTS)
def test_loss_terms_finite_and_differentiable(variant):
    model = ContactDynamicsModel(small_cfg(variant=variant))
    terms = contact_dynamics_loss(model, make_batch())
    assert set(terms) == {"contact", "line", "wrench", "offset", "latent", "loss"}
    assert all(torch.isfinite(v) and v.ndim == 0 for v in terms.values())
    assert all(float(terms[k].detach()) > 0 for k in ("contact", "line", "wrench", "offset", "latent"))
    terms["loss"].backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    cfg = model.cfg
    expected = terms["contact"] + cfg.alpha * terms["line"] + cfg.beta * terms["wrench"] + cfg.gamma * terms["latent"]
    if variant != "no_offset":
        expected = expected + cfg.rho * terms["offset"]
    assert torch.allclose(terms["loss"], expected)


@torch.no_grad()
def test_each_loss_term_responds_to_its_target():
    torch.manual_seed(0)
    model = ContactDynamicsModel(small_cfg())
    batch = make_batch()
    base = {k: float(v) for k, v in contact_dynamics_loss(model, batch).items()}

    def changed(field, value):
        terms = contact_dynamics_loss(model, {**batch, field: value})
        return {k: not np.isclose(float(v), base[k], rtol=1e-6, atol=0) for k, v in terms.items()}

    line = batch["line"].clone()
    line[0, 0] += 0.02  # sample 0, t=0 is in contact
    assert changed("line", line) == dict(contact=False, line=True, wrench=False, offset=False, latent=False, loss=True)
    line = batch["line"].clone()
    line[0, 2] += 0.02  # sample 0, t=2 is not in contact: masked
    assert not any(changed("line", line).values())
    assert changed("wrench", batch["wrench"] + 1)["wrench"]
    assert changed("delta_a", batch["delta_a"] + 0.01)["offset"]
    assert changed("contact", ~batch["contact"])["contact"]
    points = batch["points"].clone()
    points[:, 2] += 0.05  # an observation at t=2 only feeds the latent-consistency target
    only_latent = dict(contact=False, line=False, wrench=False, offset=False, latent=True, loss=True)
    assert changed("points", points) == only_latent


@torch.no_grad()
def test_line_term_zero_without_contact():
    model = ContactDynamicsModel(small_cfg())
    batch = make_batch()
    batch["contact"] = torch.zeros_like(batch["contact"])
    assert float(contact_dynamics_loss(model, batch)["line"]) == 0.0


@torch.no_grad()
def test_line_order_min_vs_canonical():
    batch = make_batch()
    swapped = {**batch, "line": batch["line"].flip(-2)}
    for order, same in (("min", True), ("canonical", False)):
        torch.manual_seed(1)
        model = ContactDynamicsModel(small_cfg(line_order=order))
        a = float(contact_dynamics_loss(model, batch)["line"])
        b = float(contact_dynamics_loss(model, swapped)["line"])
        assert np.isclose(a, b) == same, order


def test_robust_line_loss_is_the_mse_for_small_errors_and_picks_the_likelier_of_two_lines():
    from contactkit.models.contact_dynamics import _line_mse

    g = torch.Generator().manual_seed(0)
    target = torch.randn(64, 2, 3, generator=g)
    near = target + 1e-3 * torch.randn(64, 2, 3, generator=g)
    mse, rob = _line_mse(near, target, "min"), _line_mse(near, target, "min", robust=0.5)
    torch.testing.assert_close(rob, mse, rtol=1e-4, atol=0.0)
    far = target + torch.tensor([0.0, 20.0, 0.0])  # both endpoints 20 away: 2δ·e per endpoint, not e²
    torch.testing.assert_close(_line_mse(far, target, "canonical", robust=0.5),
                               torch.full((64,), 2 * (2 * 0.25 * (np.sqrt(1 + 400 / 0.25) - 1)) / 6))
    # One prediction fitted to labels that are one line 60 % of the time and another, 3 away, 40 %:
    # the MSE lands between them, the robust loss on the likelier line.
    a = torch.zeros(2, 3)
    a[1, 0] = 1.0
    b = a + torch.tensor([0.0, 3.0, 0.0])
    labels = torch.stack([a] * 6 + [b] * 4)
    fitted = {}
    for robust in (0.0, 0.1):
        pred = torch.zeros(2, 3, requires_grad=True)
        opt = torch.optim.Adam([pred], lr=0.02)
        for _ in range(1500):
            opt.zero_grad()
            _line_mse(pred.expand(10, 2, 3), labels, "canonical", robust).mean().backward()
            opt.step()
        fitted[robust] = float(pred.detach()[:, 1].mean())
    assert abs(fitted[0.0] - 1.2) < 0.05  # the mean: 0.4 · 3
    assert abs(fitted[0.1]) < 0.3         # near the likelier line


@torch.no_grad()
def test_no_offset_total_ignores_offset_labels():
    model = ContactDynamicsModel(small_cfg(variant="no_offset"))
    batch = make_batch()
    a = contact_dynamics_loss(model, batch)
    b = contact_dynamics_loss(model, {**batch, "delta_a": batch["delta_a"] * 10})
    assert torch.allclose(a["loss"], b["loss"]) and not torch.allclose(a["offset"], b["offset"])


@pytest.mark.parametrize("stop_grad", [False, True])
def test_latent_consistency_gradient_to_target(stop_grad):
    model = ContactDynamicsModel(small_cfg(latent_stop_grad=stop_grad))
    batch = make_batch()
    batch["points"].requires_grad_()
    contact_dynamics_loss(model, batch)["latent"].backward()
    target_grad = batch["points"].grad[:, 1:].abs().sum()
    assert (float(target_grad) == 0.0) == stop_grad
    assert float(batch["points"].grad[:, 0].abs().sum()) > 0  # z_0 always gets the gradient


@torch.no_grad()
def test_normalized_loss_space_rescales_regression_terms():
    model = ContactDynamicsModel(small_cfg(loss_space="normalized"))
    si = ContactDynamicsModel(small_cfg())
    si.load_state_dict(model.state_dict())
    stats = {k: {"mean": [0.0] * n, "std": [s] * n} for k, n, s in
             (("wrench", 6, 2.0), ("line", 3, 0.1), ("action", 6, 1.0), ("delta_a", 6, 1.0))}
    model.set_normalization(stats)
    si.set_normalization(stats)
    batch = make_batch()
    a, b = contact_dynamics_loss(model, batch), contact_dynamics_loss(si, batch)
    assert torch.allclose(a["line"], b["line"] / 0.01, rtol=1e-4)
    assert torch.allclose(a["wrench"], b["wrench"] / 4.0, rtol=1e-4)
    assert torch.allclose(a["contact"], b["contact"])


def test_loss_rejects_missing_fields():
    model = ContactDynamicsModel(small_cfg())
    batch = make_batch()
    del batch["delta_a"]
    with pytest.raises(SchemaError, match="delta_a"):
        contact_dynamics_loss(model, batch)


def test_a_few_adam_steps_reduce_the_loss():
    torch.manual_seed(0)
    model = ContactDynamicsModel(small_cfg())
    batch = make_batch()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        loss = contact_dynamics_loss(model, batch)["loss"]
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(contact_dynamics_loss(model, batch)["loss"].detach()) < 0.5 * first


# --------------------------------------------------------------------------- rigid baseline


def blade_E(n_x: int = 21, n_z: int = 6) -> torch.Tensor:
    """A flat 10 cm wide spatula blade hanging below E: x in [-5, 5] cm, z in [-10, -5] cm, y = 0."""
    x, z = torch.meshgrid(
        torch.linspace(-0.05, 0.05, n_x, dtype=torch.float64),
        torch.linspace(-0.10, -0.05, n_z, dtype=torch.float64),
        indexing="ij",
    )
    return torch.stack([x.flatten(), torch.zeros_like(x.flatten()), z.flatten()], -1)


def pose(z: float, tilt_y: float = 0.0) -> torch.Tensor:
    X = torch.eye(4, dtype=torch.float64)
    X[:3, :3] = torch.from_numpy(Rotation.from_rotvec([0, tilt_y, 0]).as_matrix())
    X[2, 3] = z
    return X


def test_rigid_baseline_contact_and_line_by_hand():
    rigid = RigidBaseline(blade_E())
    # E at 10.5 cm: the blade's edge is 5 mm above the table. Step 1 goes 1 cm down.
    actions = torch.tensor([[[0, 0, -0.01, 0, 0, 0], [0.02, 0, 0, 0, 0, 0]]], dtype=torch.float64)
    out = rigid.predict(pose(0.105)[None], actions)
    assert out["contact_prob"].tolist() == [[0.0, 1.0, 1.0]]
    line_W = out["line_W"][0]
    expected_1 = torch.tensor([[-0.05, 0, -0.005], [0.05, 0, -0.005]], dtype=torch.float64)
    assert float(line_distance(line_W[1], expected_1)) < 1e-12
    assert float(line_distance(line_W[2], expected_1 + torch.tensor([0.02, 0, 0], dtype=torch.float64))) < 1e-12
    # Out of contact the line is where contact would start: the lowest edge.
    assert float(line_distance(line_W[0], expected_1 + torch.tensor([0, 0, 0.01], dtype=torch.float64))) < 1e-12
    # Lines in E_t are the blade's edge, wherever the frame went.
    edge_E = torch.tensor([[-0.05, 0, -0.1], [0.05, 0, -0.1]], dtype=torch.float64)
    assert float(line_distance(out["line"][0, 1], edge_E)) < 1e-12
    assert "wrench" not in out


def test_rigid_baseline_tilted_blade_touches_with_one_corner():
    rigid = RigidBaseline(blade_E(n_x=101), RigidBaselineConfig(max_points=1000))
    # Tilted by 0.2 rad about y the +x corner of the edge is the lowest point, at
    # z_E - 0.1 cos(tilt) - 0.05 sin(tilt): put it 4 mm into the table.
    tilt = 0.2
    z = 0.1 * np.cos(tilt) + 0.05 * np.sin(tilt) - 0.004
    out = rigid.predict(pose(z, tilt)[None], torch.zeros(1, 1, 6, dtype=torch.float64))
    assert out["contact_prob"][0, 0] == 1.0
    assert float(out["line_W"][0, 0, :, 0].max()) == pytest.approx(0.05 * np.cos(tilt) - 0.1 * np.sin(tilt))
    length = float((out["line_W"][0, 0, 0] - out["line_W"][0, 0, 1]).norm())
    # Points within 4 mm of the tipped corner: 4 mm / sin(0.2) of blade along x (1 mm grid).
    assert abs(length - 0.004 / np.sin(tilt)) < 0.0015


def test_rigid_baseline_planning_interface():
    rigid = RigidBaseline(blade_E())
    state = rigid.encode(torch.randn(2, P, 3), None)
    assert state.shape == (2, 0)
    with pytest.raises(ContactkitError, match="X_WE0"):
        rigid.unroll(state, torch.zeros(2, T, 6), None)
    out = rigid.unroll(state, torch.zeros(2, T, 6), torch.stack([pose(0.09), pose(0.2)]))
    assert out["contact_prob"].tolist() == [[1.0] * (T + 1), [0.0] * (T + 1)]
    with pytest.raises(SchemaError):
        RigidBaseline(torch.zeros(5, 2))


def test_dataclass_fields_have_docs():
    """Each config field carries a one-line doc (the attribute docstring under it in the source)."""
    import inspect

    from contactkit.models import contact_dynamics

    source = inspect.getsource(contact_dynamics.ContactDynamicsConfig)
    for f in dataclasses.fields(ContactDynamicsConfig):
        after = source.split(f"    {f.name}:", 1)[1].splitlines()[1].strip()
        assert after.startswith('"""'), f.name


def test_broadcast_state_and_no_wrench_unroll_match_the_plain_unroll():
    """MPPI's fast path (one state expanded to K samples, wrench head skipped)
    gives the same lines and contacts as decoding every sample."""
    torch.manual_seed(0)
    m = ContactDynamicsModel().eval()
    z = torch.randn(1, m.cfg.latent)
    a = torch.randn(64, 3, 6) * 0.01
    with torch.no_grad():
        fast = m.unroll(z.expand(64, -1), a, wrench=False)
        full = m.unroll(z.repeat(64, 1), a)
    assert "wrench" not in fast and "wrench" in full
    for k in ("contact_logit", "line", "delta_a", "z"):
        torch.testing.assert_close(fast[k], full[k])


def test_residual_dynamics_adds_the_mlp_output_to_z():
    torch.manual_seed(0)
    plain = ContactDynamicsModel(small_cfg())
    residual = ContactDynamicsModel(small_cfg(dynamics_residual=True))
    residual.load_state_dict(plain.state_dict())  # same parameters: only the output differs
    z, a = torch.randn(B, 16), torch.randn(B, 6) * 0.01
    z_plain, d_plain = plain.step(z, a)
    z_res, d_res = residual.step(z, a)
    torch.testing.assert_close(z_res, z + z_plain)
    torch.testing.assert_close(d_res, d_plain)
    assert not torch.allclose(z_res, z_plain)


def test_normalize_points_standardises_the_cloud_before_the_pointnet():
    stats = {
        "wrench": {"mean": [0.0] * 6, "std": [1.0] * 6},
        "line": {"mean": [0.0] * 3, "std": [1.0] * 3},
        "action": {"mean": [0.0] * 6, "std": [1.0] * 6},
        "delta_a": {"mean": [0.0] * 6, "std": [1.0] * 6},
        "points": {"mean": [0.0, 0.0, 0.3], "std": [0.1, 0.1, 0.05]},
    }
    torch.manual_seed(0)
    model = ContactDynamicsModel(small_cfg(normalize_points=True))
    model.set_normalization(stats)
    points, wrench = torch.randn(2, P, 3) * 0.1 + torch.tensor([0.0, 0.0, 0.3]), torch.randn(2, 4, 6)
    expected = model.pointnet((points - torch.tensor([0.0, 0.0, 0.3])) / torch.tensor([0.1, 0.1, 0.05]))
    torch.testing.assert_close(model.encode(points, wrench)[:, : expected.shape[1]], expected)
    with pytest.raises(SchemaError, match="points"):
        ContactDynamicsModel(small_cfg(normalize_points=True)).set_normalization(
            {k: v for k, v in stats.items() if k != "points"})
    # Without the option there is no points buffer, so older checkpoints load unchanged.
    plain = ContactDynamicsModel(small_cfg())
    assert "points_mean" not in plain.state_dict()
    plain.set_normalization({k: v for k, v in stats.items() if k != "points"})


def test_dominant_plane_finds_the_table_under_a_tool_and_ignores_point_order():
    from contactkit.models.contact_dynamics import dominant_plane

    g = torch.Generator().manual_seed(0)
    # A tilted table 0.28 m from the origin (85 % of points, 2 mm noise) and a blade above it.
    normal = torch.tensor([0.1, -0.2, -1.0])
    normal = normal / normal.norm()
    u = torch.linalg.svd(normal[None])[2][1:]  # two in-plane axes
    table = (torch.rand(220, 2, generator=g) - 0.5) @ u * 0.35 - 0.28 * normal
    table = table + normal * torch.randn(220, 1, generator=g) * 0.002
    blade = torch.rand(40, 3, generator=g) * torch.tensor([0.05, 0.04, 0.2]) + torch.tensor([0.0, 0.0, 0.05])
    cloud = torch.cat([table, blade])[None]
    n, d = dominant_plane(cloud)
    assert float(n[0] @ normal) > 0.9999  # table point + 0.28 * normal is the origin: n points to it
    assert abs(float(d[0]) - 0.28) < 0.001
    n2, d2 = dominant_plane(cloud[:, torch.randperm(cloud.shape[1], generator=g)])
    torch.testing.assert_close((n2, d2), (n, d), atol=1e-5, rtol=0)
    # Degenerate clouds stay finite.
    n0, d0 = dominant_plane(torch.zeros(2, 1, 3))
    assert torch.isfinite(n0).all() and torch.isfinite(d0).all()


def test_table_height_model_encodes_and_stays_order_invariant():
    model = ContactDynamicsModel(small_cfg(table_height=True))
    assert model.pointnet.in_dim == 4 and model.pointnet.global_dim == 4
    points, wrench = torch.randn(B, P, 3) * 0.1, torch.randn(B, 4, 6)
    perm = torch.randperm(P)
    torch.testing.assert_close(model.encode(points, wrench), model.encode(points[:, perm], wrench),
                               atol=1e-5, rtol=1e-5)
    terms = contact_dynamics_loss(model, make_batch())
    terms["loss"].backward()
    assert model.pointnet.point_mlp[0].weight.grad[:, 3].abs().sum() > 0  # the height channel is used


def test_offset_detach_keeps_the_offset_loss_out_of_the_shared_representation():
    torch.manual_seed(0)
    for detach in (False, True):
        model = ContactDynamicsModel(small_cfg(offset_detach=detach))
        batch = make_batch()
        terms = contact_dynamics_loss(model, batch)
        terms["offset"].backward()
        action_grad = model.action_mlp[0].weight.grad
        encoder_grad = model.pointnet.point_mlp[0].weight.grad
        offset_grad = model.offset_mlp[0].weight.grad
        assert offset_grad is not None and offset_grad.abs().sum() > 0  # the head itself still learns
        if detach:
            assert action_grad is None or action_grad.abs().sum() == 0
            assert encoder_grad is None or encoder_grad.abs().sum() == 0
        else:
            assert action_grad.abs().sum() > 0 and encoder_grad.abs().sum() > 0


def test_move_plane_keeps_every_point_at_its_height():
    # A point's height above the table must not depend on the frame it is written in: heights under
    # the moved plane in E_{t+1} equal those under the old plane in E_t, for the composed T(a)·T(Δa).
    g = torch.Generator().manual_seed(3)
    n = torch.nn.functional.normalize(torch.randn(5, 3, generator=g, dtype=torch.float64), dim=-1)
    d = torch.rand(5, 1, generator=g, dtype=torch.float64) * 3.0  # offset / 0.1 m
    a = torch.randn(5, 6, generator=g, dtype=torch.float64) * torch.tensor([0.02] * 3 + [0.3] * 3)
    da = torch.randn(5, 6, generator=g, dtype=torch.float64) * torch.tensor([0.005] * 3 + [0.05] * 3)
    moved = move_plane(torch.cat([n, d], -1), a, da)
    p_next = torch.randn(5, 20, 3, generator=g, dtype=torch.float64) * 0.1  # points in E_{t+1}
    p_t = transform_points(action_to_pose(a) @ action_to_pose(da), p_next)  # the same points in E_t
    h_t = (p_t * n[:, None]).sum(-1) + d * 0.1
    h_next = (p_next * moved[:, None, :3]).sum(-1) + moved[:, 3:] * 0.1
    torch.testing.assert_close(h_next, h_t, atol=1e-12, rtol=0)
    torch.testing.assert_close(moved[:, :3].norm(dim=-1), torch.ones(5, dtype=torch.float64))


def test_table_state_carries_the_fitted_plane_through_the_kinematics():
    with pytest.raises(SchemaError, match="table_height"):
        small_cfg(table_state=True)
    torch.manual_seed(0)
    model = ContactDynamicsModel(small_cfg(table_height=True, table_state=True))
    assert model.cfg.state_dim == model.cfg.latent + 4
    g = torch.Generator().manual_seed(1)
    table = torch.cat([(torch.rand(B, 200, 2, generator=g) - 0.5) * 0.3, 0.25 + torch.zeros(B, 200, 1)], dim=-1)
    blade = torch.rand(B, 40, 3, generator=g) * torch.tensor([0.05, 0.04, 0.1]) + torch.tensor([0.0, 0.0, 0.15])
    points, wrench = torch.cat([table, blade], dim=1), torch.randn(B, 4, 6, generator=g)
    z = model.encode(points, wrench)
    assert z.shape == (B, model.cfg.state_dim)
    # the table z = 0.25 m with E's origin above it: normal -z, offset 0.25 m = 2.5 dm
    torch.testing.assert_close(z[:, -4:], torch.tensor([[0.0, 0.0, -1.0, 2.5]]).expand(B, 4), atol=2e-3, rtol=0)
    a = torch.randn(B, 6, generator=g) * 0.01
    z_next, delta = model.step(z, a)
    torch.testing.assert_close(z_next[:, -4:], move_plane(z[:, -4:], a, delta))
    out = model.unroll(z, torch.randn(B, T, 6, generator=g) * 0.01)
    assert out["z"].shape == (B, T + 1, model.cfg.state_dim)
    terms = contact_dynamics_loss(model, make_batch())
    terms["loss"].backward()
    # the heads read the carried plane
    assert model.contact_head[0].weight.grad[:, -4:].abs().sum() > 0


def test_tool_keypoints_give_the_heads_the_rigid_clearance():
    with pytest.raises(SchemaError, match="table_state"):
        small_cfg(table_height=True, tool_keypoints=4)
    torch.manual_seed(0)
    model = ContactDynamicsModel(small_cfg(variant="no_offset", table_height=True, table_state=True,
                                           tool_keypoints=4))
    assert model.cfg.state_dim == model.cfg.latent + 4 + 12
    g = torch.Generator().manual_seed(2)
    table = torch.cat([(torch.rand(B, 200, 2, generator=g) - 0.5) * 0.3, 0.25 + torch.zeros(B, 200, 1)], dim=-1)
    blade = torch.rand(B, 40, 3, generator=g) * torch.tensor([0.05, 0.04, 0.1]) + torch.tensor([0.0, 0.0, 0.13])
    points = torch.cat([table, blade], dim=1)
    z = model.encode(points, torch.randn(B, 4, 6, generator=g))
    lowest = (0.25 - blade[..., 2]).sort(dim=1).values[:, :4]  # the blade's 4 lowest points, heights in m
    torch.testing.assert_close(model.clearance(z).sort(dim=1).values, lowest, atol=3e-4, rtol=0)
    # moving E 5 mm toward the table (along -n, here +z of E) lowers every clearance by 5 mm
    a = torch.tensor([[0.0, 0.0, 0.005, 0.0, 0.0, 0.0]]).expand(B, 6)
    z_next, _ = model.step(z, a)
    torch.testing.assert_close(model.clearance(z_next), model.clearance(z) - 0.005, atol=1e-6, rtol=0)
    terms = contact_dynamics_loss(model, make_batch())
    terms["loss"].backward()
    assert model.contact_head[0].weight.grad[:, -2:].abs().sum() > 0  # the clearance features are read


def test_learned_keypoints_are_trained_through_the_clearance_and_fixed_to_the_flange():
    with pytest.raises(SchemaError, match="keypoints_from"):
        small_cfg(table_height=True, table_state=True, tool_keypoints=2, keypoints_from="highest")
    torch.manual_seed(0)
    # no_offset: a step moves the plane by the command alone, so the check below is exact
    model = ContactDynamicsModel(small_cfg(variant="no_offset", table_height=True, table_state=True,
                                           tool_keypoints=2, keypoints_from="learned"))
    assert model.keypoint_mlp is not None and model.cfg.state_dim == model.cfg.latent + 4 + 6
    batch = make_batch()
    z = model.encode(batch["points"][:, 0], batch["wrench_hist"][:, 0])
    # the keypoints are a function of the cloud (not a constant) ...
    z_other = model.encode(batch["points"][:, 0] * 1.1, batch["wrench_hist"][:, 0])
    assert not torch.allclose(z[:, -6:], z_other[:, -6:])
    # ... and travel unchanged in E, while the plane moves
    z_next, _ = model.step(z, batch["action"][:, 0])
    torch.testing.assert_close(z_next[:, -6:], z[:, -6:])
    a = torch.tensor([[0.0, 0.0, 0.005, 0.0, 0.0, 0.0]]).expand(z.shape[0], 6)
    lowered = model.step(z, a)[0]
    change = model.clearance(lowered) - model.clearance(z)  # a translation shifts every keypoint alike
    normal = z[:, model.cfg.latent:model.cfg.latent + 3]
    torch.testing.assert_close(change, (normal[:, 2:3] * 0.005).expand(-1, 2), atol=1e-6, rtol=0)
    # the contact loss reaches the keypoint MLP through the clearance features
    model.zero_grad()
    out = model.unroll(z, batch["action"])
    torch.nn.functional.binary_cross_entropy_with_logits(out["contact_logit"], batch["contact"].float()).backward()
    assert model.keypoint_mlp[-1].weight.grad.abs().sum() > 0


def _optimise_term(model, batch, term: str, steps: int, lr: float) -> torch.Tensor:
    """Adam on one loss term alone for ``steps`` steps; the term's value afterwards."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        contact_dynamics_loss(model, batch)[term].backward()
        opt.step()
    return contact_dynamics_loss(model, batch)[term]


def test_clearance_hinge_pushes_the_lowest_keypoint_to_the_side_the_label_says():
    with pytest.raises(SchemaError, match="clearance_weight"):
        small_cfg(clearance_weight=1.0)
    torch.manual_seed(0)
    # no_offset: the untrained offset head of a full model would move the plane by metres
    cfg = small_cfg(variant="no_offset", table_height=True, table_state=True, tool_keypoints=2,
                    keypoints_from="learned")
    model = ContactDynamicsModel(cfg)
    batch = make_batch()
    off = contact_dynamics_loss(model, batch)
    assert off["clearance"] > 0  # reported even with weight 0, and left out of the loss
    model_w = ContactDynamicsModel(dataclasses.replace(cfg, clearance_weight=2.0))
    model_w.load_state_dict(model.state_dict())
    on = contact_dynamics_loss(model_w, batch)
    torch.testing.assert_close(on["loss"], off["loss"] + 2.0 * off["clearance"])
    # by hand: relu((margin - sign * lowest height) / 1 cm), batch mean, summed over steps
    out = model.unroll(model.encode(batch["points"][:, 0], batch["wrench_hist"][:, 0]), batch["action"])
    lowest = model.clearance(out["z"]).amin(-1)
    sign = 1.0 - 2.0 * batch["contact"].float()
    expected = torch.relu((0.001 - sign * lowest) / 0.01).mean(0).sum()
    torch.testing.assert_close(off["clearance"], expected)
    # a few steps on the hinge alone move the lowest keypoints to the labelled side
    assert _optimise_term(model_w, batch, "clearance", steps=60, lr=1e-3) < 0.5 * on["clearance"]


def test_scan_clearance_term_regresses_the_lowest_keypoint_on_free_steps_only():
    with pytest.raises(SchemaError, match="clearance_label_weight"):
        small_cfg(clearance_label_weight=1.0)
    torch.manual_seed(0)
    cfg = small_cfg(variant="no_offset", table_height=True, table_state=True, tool_keypoints=2,
                    keypoints_from="learned", clearance_label_weight=1.0)
    model = ContactDynamicsModel(cfg)
    batch = make_batch()
    with pytest.raises(SchemaError, match="'clearance'"):
        contact_dynamics_loss(model, batch)
    # free steps of make_batch: (0, 2), (2, 1), (2, 2), (2, 3); one of them unmeasured
    label = torch.full((B, T + 1), 0.004)
    label[2, 3] = float("nan")
    label[0, 0] = 0.5  # a contact step: ignored whatever it says
    batch["clearance"] = label
    terms = contact_dynamics_loss(model, batch)
    # by hand: Huber (beta 0.2) in cm, mean over the known free steps per column, summed over the columns
    z_enc = model.encode(batch["points"].flatten(0, 1), batch["wrench_hist"].flatten(0, 1)).unflatten(0, (B, T + 1))
    out = model.unroll(z_enc[:, 0], batch["action"])
    heights = torch.cat([model.clearance(out["z"]).amin(-1), model.clearance(z_enc[:, 1:]).amin(-1)], 1)
    target = torch.cat([label, label[:, 1:]], 1)
    known = torch.cat([~batch["contact"], ~batch["contact"][:, 1:]], 1) & torch.isfinite(target)
    err = torch.nn.functional.smooth_l1_loss(heights.clamp(max=0.03) / 0.01,
                                             target.nan_to_num(0).clamp(max=0.03) / 0.01, reduction="none", beta=0.2)
    expected = ((err * known).sum(0) / known.sum(0).clamp(min=1)).sum()
    torch.testing.assert_close(terms["clearance_label"], expected)
    assert torch.isfinite(terms["loss"])
    # optimising it brings the lowest keypoint of the free steps to the 4 mm label
    assert _optimise_term(model, batch, "clearance_label", steps=150, lr=3e-3) < 0.2 * terms["clearance_label"]


@pytest.mark.parametrize("encoder", ["shared", "detached", "own"])
def test_keypoint_encoder_decides_what_the_scan_clearance_term_trains(encoder):
    with pytest.raises(SchemaError, match="keypoint_encoder"):
        small_cfg(keypoint_encoder="mine")
    torch.manual_seed(0)
    cfg = small_cfg(variant="no_offset", table_height=True, table_state=True, tool_keypoints=2,
                    keypoints_from="learned", clearance_label_weight=1.0, keypoint_encoder=encoder)
    model = ContactDynamicsModel(cfg)
    assert (model.keypoint_pointnet is not None) == (encoder == "own")
    batch = make_batch()
    batch["clearance"] = torch.full((B, T + 1), 0.004)
    contact_dynamics_loss(model, batch)["clearance_label"].backward()

    def grad(module):
        return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)

    assert grad(model.keypoint_mlp) > 0
    assert (grad(model.pointnet) > 0) == (encoder == "shared")
    if encoder == "own":
        assert grad(model.keypoint_pointnet) > 0


@pytest.mark.parametrize("heights", ["summary", "each"])
def test_head_heights_decide_which_keypoint_heights_every_head_reads(heights):
    with pytest.raises(SchemaError, match="head_heights"):
        small_cfg(head_heights="all")
    torch.manual_seed(0)
    K = 3
    model = ContactDynamicsModel(small_cfg(variant="no_offset", table_height=True, table_state=True, tool_keypoints=K,
                                           keypoints_from="learned", head_heights=heights))
    batch = make_batch()
    z = model.encode(batch["points"][:, 0], batch["wrench_hist"][:, 0])
    seen = {}
    hooks = [getattr(model, f"{name}_head").register_forward_hook(
        lambda mod, args, out, name=name: seen.__setitem__(name, args[0])) for name in ("contact", "line", "wrench")]
    model.decode(z)
    for h in hooks:
        h.remove()
    h = model.clearance(z) / 0.01  # cm
    expected = [z, h.amin(-1, keepdim=True), h.mean(-1, keepdim=True)] + ([h] if heights == "each" else [])
    for name, x in seen.items():
        torch.testing.assert_close(x, torch.cat(expected, -1), msg=name)


def test_centre_of_pressure_finds_where_a_force_meets_the_table():
    g = torch.Generator().manual_seed(3)
    # a tilted table 0.25 m below E, and forces applied at points on it
    n = torch.nn.functional.normalize(torch.tensor([[0.1, -0.05, -1.0]]), dim=-1).expand(4, 3)
    plane = torch.cat([n, torch.full((4, 1), 0.25 / 0.1)], -1)
    points = torch.randn(4, 2, 3, generator=g) * 0.04
    points = points - n[:, None] * ((points * n[:, None]).sum(-1, keepdim=True) + 0.25)  # onto the plane
    # forces mostly along the normal (into the tool), with friction; the last one tangential, the third tiny
    force = -n[:, None] * torch.tensor([[8.0], [3.0], [0.05], [0.0]]).view(4, 1, 1) + torch.randn(4, 2, 3, generator=g)
    force[3] = torch.tensor([2.0, 1.0, 0.0]) - n[3] * (n[3] @ torch.tensor([2.0, 1.0, 0.0]))
    moment = torch.linalg.cross(points, force)
    out = centre_of_pressure(torch.cat([force, moment], -1), plane)
    nF = (force * n[:, None]).sum(-1)
    gate = nF ** 2 / (nF ** 2 + 1.0)
    torch.testing.assert_close(out[..., 3], gate)
    # where the normal force is well over 1 N, the centre of pressure is the point of application
    strong = nF.abs() > 1.0
    assert strong[:2].all() and not strong[3].any()
    torch.testing.assert_close(out[..., :3][strong] / gate[strong][:, None] * 0.1, points[strong], atol=1e-5, rtol=0)
    # a force along the table says nothing, and nothing is ever NaN or far away
    assert out[3].abs().max() < 1e-6 and torch.isfinite(out).all() and out[..., :3].abs().max() <= 5.0
    # the same wrench read against a plane 1 cm lower moves the point along the force's line of action
    lower = plane.clone()
    lower[:, 3] += 0.1
    moved = centre_of_pressure(torch.cat([force, moment], -1), lower)[0, 0, :3] / gate[0, 0] * 0.1
    along = moved - points[0, 0]
    torch.testing.assert_close(torch.linalg.cross(along, force[0, 0]), torch.zeros(3), atol=1e-6, rtol=0)
    torch.testing.assert_close((along * n[0]).sum(), torch.tensor(-0.01), atol=1e-6, rtol=0)


def test_wrench_cop_feeds_the_wrench_mlp_the_centre_of_pressure():
    with pytest.raises(SchemaError, match="wrench_cop"):
        small_cfg(wrench_cop=True)
    torch.manual_seed(0)
    cfg = small_cfg(table_height=True, wrench_cop=True)
    model = ContactDynamicsModel(cfg)
    assert model.wrench_mlp[0].in_features == cfg.n_wrench_hist * 10
    batch = make_batch()
    seen = {}
    model.wrench_mlp.register_forward_hook(lambda mod, args, out: seen.__setitem__("x", args[0]))
    z = model.encode(batch["points"][:, 0], batch["wrench_hist"][:, 0])
    assert z.shape == (B, cfg.state_dim) and torch.isfinite(z).all()
    normal, offset = dominant_plane(batch["points"][:, 0])
    cop = centre_of_pressure(batch["wrench_hist"][:, 0], torch.cat([normal, offset[:, None] / 0.1], -1))
    expected = torch.cat([model.normalize("wrench", batch["wrench_hist"][:, 0]), cop], -1).flatten(-2)
    torch.testing.assert_close(seen["x"], expected)
    # the loss trains through it
    contact_dynamics_loss(model, batch)["loss"].backward()
    assert model.wrench_mlp[0].weight.grad[:, 6:10].abs().sum() > 0


def test_world_line_term_reaches_the_offsets_and_ignores_where_the_world_is():
    """world_line_weight: a line MSE after the model's own pose propagation, in E_0."""
    torch.manual_seed(0)
    model = ContactDynamicsModel(small_cfg(world_line_weight=1.0))
    batch = make_batch()
    batch["X_WE"] = random_poses(B * (T + 1), 0).reshape(B, T + 1, 4, 4)
    terms = contact_dynamics_loss(model, batch)
    assert terms["line_world"] > 0
    terms["line_world"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.offset_mlp.parameters())
    model.zero_grad()
    contact_dynamics_loss(model, batch)["line"].backward()  # the E-frame line term does not move the offsets
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.offset_mlp.parameters())
    # the same scene anywhere in the world: the term is taken in E_0
    moved = dict(batch, X_WE=random_poses(1, 7)[0] @ batch["X_WE"])
    assert contact_dynamics_loss(model, moved)["line_world"].item() == pytest.approx(terms["line_world"].item(),
                                                                                     rel=1e-5)
    del batch["X_WE"]
    with pytest.raises(SchemaError, match="world_line_weight"):
        contact_dynamics_loss(model, batch)


def test_subsample_points_random_subset_and_strided_eval():
    from contactkit.models.contact_dynamics import subsample_points

    pts = torch.arange(2 * 10 * 3, dtype=torch.float32).reshape(2, 10, 3)  # every row distinct
    torch.manual_seed(0)
    a = subsample_points(pts, 4, random=True)
    b = subsample_points(pts, 4, random=True)
    assert a.shape == (2, 4, 3)
    for cloud, sub in zip(pts, a):
        rows = {tuple(r.tolist()) for r in cloud}
        picked = [tuple(r.tolist()) for r in sub]
        assert len(set(picked)) == 4 and set(picked) <= rows  # without replacement, from the cloud
    assert not torch.equal(a, b)  # a fresh draw per call
    torch.testing.assert_close(subsample_points(pts, 5, random=False), pts[:, ::2])
    assert subsample_points(pts, 10, random=True) is pts and subsample_points(pts, 12, random=False) is pts


def test_resample_points_encodes_n_points_fresh_in_training_strided_in_eval():
    torch.manual_seed(0)
    cfg = small_cfg(n_points=32, table_height=True, resample_points=True)
    model = ContactDynamicsModel(cfg)
    plain = ContactDynamicsModel(dataclasses.replace(cfg, resample_points=False))
    plain.load_state_dict(model.state_dict())
    points, wrench = torch.randn(B, 64, 3) * 0.1, torch.randn(B, 4, 6)
    model.eval()
    plain.eval()
    # eval: the strided half of the cloud, the same every call
    torch.testing.assert_close(model.encode(points, wrench), plain.encode(points[:, ::2], wrench))
    assert not torch.allclose(model.encode(points, wrench), plain.encode(points, wrench))
    # a cloud of n_points passes as it is
    torch.testing.assert_close(model.encode(points[:, :32], wrench), plain.encode(points[:, :32], wrench))
    # training: each call draws its own subset, and the loss still reaches the PointNet
    model.train()
    assert not torch.allclose(model.encode(points, wrench), model.encode(points, wrench))
    terms = contact_dynamics_loss(model, make_batch(p=64))
    terms["loss"].backward()
    assert model.pointnet.point_mlp[0].weight.grad.abs().sum() > 0


def test_prev_step_feeds_the_wrench_mlp_the_step_before_and_fills_in_held_still():
    torch.manual_seed(0)
    cfg = small_cfg(prev_step=True)
    model = ContactDynamicsModel(cfg)
    assert model.wrench_mlp[0].in_features == cfg.n_wrench_hist * 6 + 12
    batch = make_batch()
    g = torch.Generator().manual_seed(5)
    batch["prev_wrench"] = torch.randn(B, T + 1, 6, generator=g)
    batch["prev_action"] = torch.randn(B, T + 1, 6, generator=g) * 0.01
    seen = {}
    model.wrench_mlp.register_forward_hook(lambda mod, args, out: seen.__setitem__("x", args[0]))
    pts, wh = batch["points"][:, 0], batch["wrench_hist"][:, 0]
    z = model.encode(pts, wh, batch["prev_wrench"][:, 0], batch["prev_action"][:, 0])
    expected = torch.cat([model.normalize("wrench", wh).flatten(-2), model.normalize("wrench", batch["prev_wrench"][:, 0]),
                          model.normalize("action", batch["prev_action"][:, 0])], -1)
    torch.testing.assert_close(seen["x"], expected)
    # the step before changes the state; without it the robot held still: its newest wrench, no motion
    held = model.encode(pts, wh, wh[:, -1], torch.zeros(B, 6))
    assert not torch.allclose(z, held)
    torch.testing.assert_close(model.encode(pts, wh), held)
    with pytest.raises(SchemaError, match="prev_action"):
        model.encode(pts, wh, None, torch.zeros(B, 5))
    # the loss encodes every step with its own step before, and trains the new inputs
    terms = contact_dynamics_loss(model, batch)
    terms["loss"].backward()
    assert model.wrench_mlp[0].weight.grad[:, -12:].abs().sum() > 0
    del batch["prev_action"]
    with pytest.raises(SchemaError, match="prev_action"):
        contact_dynamics_loss(model, batch)
    # vision_only reads no wrench input, so it has nothing to read the step before with
    vo = ContactDynamicsModel(small_cfg(prev_step=True, variant="vision_only"))
    assert vo.wrench_mlp is None and contact_dynamics_loss(vo, make_batch())["loss"].isfinite()


def test_encoder_inputs_pick_one_step_or_flatten_every_step():
    from contactkit.models.contact_dynamics import encoder_inputs

    batch = make_batch()
    batch["prev_wrench"] = torch.randn(B, T + 1, 6)
    batch["prev_action"] = torch.randn(B, T + 1, 6)
    one = encoder_inputs(small_cfg(prev_step=True), batch, 2)
    assert set(one) == {"wrench_hist", "prev_wrench", "prev_action"}
    torch.testing.assert_close(one["prev_action"], batch["prev_action"][:, 2])
    every = encoder_inputs(small_cfg(prev_step=True), batch)
    torch.testing.assert_close(every["wrench_hist"], batch["wrench_hist"].flatten(0, 1))
    assert set(encoder_inputs(small_cfg(), batch, 0)) == {"wrench_hist"}
    assert encoder_inputs(small_cfg(variant="vision_only"), batch, 0) == {}
