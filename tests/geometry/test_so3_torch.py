"""contactkit.geometry.so3_torch against scipy's Rotation, plus gradients at the edges."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from contactkit.geometry.so3_torch import (
    action_to_pose,
    exp_so3,
    hat,
    invert_pose,
    log_so3,
    pose_to_action,
    transform_points,
    vee,
)


def _rotvecs(n: int, seed: int = 0) -> np.ndarray:
    """Random axis-angle vectors with angles spread over [0, pi), plus edge cases."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-9, 1e-5, 1e-3, 0.5, np.pi - 1e-3, np.pi - 1e-6], rng.uniform(0, np.pi, n - 7)])
    return axes * angles[:, None]


def test_hat_vee_cross():
    w, x = torch.randn(5, 3, dtype=torch.float64), torch.randn(5, 3, dtype=torch.float64)
    assert torch.allclose((hat(w) @ x[..., None]).squeeze(-1), torch.linalg.cross(w, x))
    assert torch.allclose(vee(hat(w)), w)


def test_exp_matches_scipy():
    w = _rotvecs(200)
    R = exp_so3(torch.from_numpy(w))
    np.testing.assert_allclose(R.numpy(), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)


def test_exp_float32_and_batch_shape():
    w = torch.randn(2, 3, 4, 3)
    R = exp_so3(w)
    assert R.shape == (2, 3, 4, 3, 3) and R.dtype == torch.float32
    eye = torch.eye(3).expand_as(R)
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=1e-5)


def test_log_matches_scipy_and_round_trips():
    w = _rotvecs(200, seed=1)
    R = Rotation.from_rotvec(w).as_matrix()
    w_back = log_so3(torch.from_numpy(R)).numpy()
    np.testing.assert_allclose(w_back, w, atol=1e-8)
    np.testing.assert_allclose(w_back, Rotation.from_matrix(R).as_rotvec(), atol=1e-8)


def test_log_at_exactly_pi_gives_a_valid_rotvec():
    R = Rotation.from_rotvec([[np.pi, 0, 0], [0, 0, np.pi], [np.pi / np.sqrt(2), np.pi / np.sqrt(2), 0]]).as_matrix()
    w = log_so3(torch.from_numpy(R))
    np.testing.assert_allclose(np.linalg.norm(w.numpy(), axis=1), np.pi, atol=1e-9)
    np.testing.assert_allclose(exp_so3(w).numpy(), R, atol=1e-9)


def test_gradients_finite_at_zero_rotation():
    for scale in (0.0, 1e-9, 1e-4):
        w = (torch.ones(3, dtype=torch.float64) * scale).requires_grad_()
        exp_so3(w).sum().backward()
        assert torch.isfinite(w.grad).all()
        w2 = (torch.ones(3, dtype=torch.float64) * scale).requires_grad_()
        (log_so3(exp_so3(w2)) ** 2).sum().backward()
        assert torch.isfinite(w2.grad).all()
        # d/dw |log(exp(w))|^2 = 2 w: the round trip is the identity to first order.
        assert torch.allclose(w2.grad, 2 * w2.detach(), atol=1e-8)


@pytest.mark.parametrize("scale", [1e-4, 0.3, 2.0])
def test_gradcheck(scale):
    w = (torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64) * scale).requires_grad_()
    assert torch.autograd.gradcheck(exp_so3, (w,))
    assert torch.autograd.gradcheck(lambda v: log_so3(exp_so3(v)), (w,))


def test_action_pose_round_trip_and_inverse():
    rng = np.random.default_rng(3)
    a = torch.from_numpy(np.concatenate([rng.normal(size=(50, 3)), _rotvecs(50, seed=4)], axis=1))
    X = action_to_pose(a)
    np.testing.assert_allclose(X[:, :3, 3].numpy(), a[:, :3].numpy())
    np.testing.assert_allclose(X[:, 3].numpy(), np.tile([0, 0, 0, 1.0], (50, 1)))
    assert torch.allclose(pose_to_action(X), a, atol=1e-8)
    eye = torch.eye(4, dtype=torch.float64).expand_as(X)
    assert torch.allclose(X @ invert_pose(X), eye, atol=1e-12)
    np.testing.assert_allclose(invert_pose(X).numpy(), np.linalg.inv(X.numpy()), atol=1e-12)


def test_transform_points_matches_homogeneous_product():
    X = action_to_pose(torch.randn(7, 6, dtype=torch.float64))
    p = torch.randn(7, 11, 3, dtype=torch.float32)
    ph = torch.cat([p.double(), torch.ones(7, 11, 1, dtype=torch.float64)], -1)
    expected = (ph @ X.transpose(-1, -2))[..., :3]
    out = transform_points(X, p)
    assert out.dtype == torch.float64
    assert torch.allclose(out, expected, atol=1e-12)
