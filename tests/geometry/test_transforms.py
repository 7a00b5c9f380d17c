"""contactkit.geometry.transforms against scipy's Rotation/Slerp and hand-derived cases."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from contactkit.geometry.transforms import (
    axis_angle_to_matrix,
    interpolate_poses,
    is_rigid_transform,
    make_pose,
    matrix_to_axis_angle,
    matrix_to_quat,
    pose_from_pos_quat,
    pose_inverse,
    pose_to_pos_quat,
    quat_slerp,
    quat_to_matrix,
    transform_points,
    transform_vectors,
    transform_wrench,
)

RNG = np.random.default_rng(0)
ROTS = Rotation.random(200, random_state=1)


def _special_rotations() -> np.ndarray:
    # Identity, tiny, and half-turn rotations: where naive formulas break.
    vecs = [
        [0, 0, 0],
        [1e-9, 0, 0],
        [0, 1e-7, 2e-7],
        [np.pi, 0, 0],
        [0, np.pi, 0],
        [0, 0, np.pi],
        np.pi * np.array([1, 1, 0]) / np.sqrt(2),
        (np.pi - 1e-6) * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]),
    ]
    return np.array(vecs, dtype=np.float64)


def test_quat_to_matrix_matches_scipy():
    q = ROTS.as_quat()  # scipy is (x, y, z, w) too
    np.testing.assert_allclose(quat_to_matrix(q), ROTS.as_matrix(), atol=1e-12)
    # unnormalised input is normalised
    np.testing.assert_allclose(quat_to_matrix(3.0 * q[0]), ROTS[0].as_matrix(), atol=1e-12)


def test_matrix_to_quat_matches_scipy_canonical():
    R = np.concatenate([ROTS.as_matrix(), Rotation.from_rotvec(_special_rotations()).as_matrix()])
    q = matrix_to_quat(R)
    ref = Rotation.from_matrix(R).as_quat()
    ref[ref[:, 3] < 0] *= -1
    assert np.all(q[:, 3] >= 0)
    # at w == 0 both signs are valid: compare the rotations there
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-10)
    ok = np.abs(ref[:, 3]) > 1e-6
    np.testing.assert_allclose(q[ok], ref[ok], atol=1e-10)
    assert matrix_to_quat(R[:200].reshape(20, 10, 3, 3)).shape == (20, 10, 4)


def test_axis_angle_round_trip_and_scipy():
    v = np.concatenate([ROTS.as_rotvec(), _special_rotations()])
    R = axis_angle_to_matrix(v)
    np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    back = matrix_to_axis_angle(R)
    np.testing.assert_allclose(axis_angle_to_matrix(back), R, atol=1e-9)
    # angle in [0, pi]; away from pi the vector itself is unique
    assert np.all(np.linalg.norm(back, axis=1) <= np.pi + 1e-9)
    away = np.linalg.norm(v, axis=1) < np.pi - 1e-3
    np.testing.assert_allclose(back[away], v[away], atol=1e-9)


def test_pose_inverse_and_compose():
    X = make_pose(ROTS.as_matrix()[:10], RNG.normal(size=(10, 3)))
    Xi = pose_inverse(X)
    np.testing.assert_allclose(X @ Xi, np.broadcast_to(np.eye(4), X.shape), atol=1e-12)
    np.testing.assert_allclose(Xi, np.linalg.inv(X), atol=1e-12)
    assert all(is_rigid_transform(x) for x in X)
    assert not is_rigid_transform(np.diag([2.0, 1, 1, 1]))
    assert not is_rigid_transform(np.diag([-1.0, 1, 1, 1]))  # reflection


def test_pos_quat_round_trip():
    p, q = RNG.normal(size=(5, 3)), ROTS.as_quat()[:5]
    X = pose_from_pos_quat(p, q)
    p2, q2 = pose_to_pos_quat(X)
    np.testing.assert_allclose(p2, p)
    np.testing.assert_allclose(quat_to_matrix(q2), quat_to_matrix(q), atol=1e-12)


def test_transform_points_single_and_batched():
    X_AB = make_pose(ROTS[0].as_matrix(), [1.0, 2.0, 3.0])
    p_B = RNG.normal(size=(50, 3)).astype(np.float32)
    p_A = transform_points(X_AB, p_B)
    assert p_A.dtype == np.float32
    ref = ROTS[0].apply(p_B.astype(np.float64)) + [1, 2, 3]
    np.testing.assert_allclose(p_A, ref, atol=1e-5)
    # one pose per point, against a per-point loop
    Xs = make_pose(ROTS.as_matrix()[:50], RNG.normal(size=(50, 3)))
    batched = transform_points(Xs, p_B.astype(np.float64))
    loop = np.stack([Xs[i, :3, :3] @ p_B[i] + Xs[i, :3, 3] for i in range(50)])
    np.testing.assert_allclose(batched, loop, atol=1e-12)
    # vectors ignore translation
    np.testing.assert_allclose(transform_vectors(X_AB, [[1.0, 0, 0]])[0], ROTS[0].as_matrix()[:, 0])


def test_transform_wrench_hand_case():
    # A pure force of 10 N along x in B, B sitting 1 m along y of A with the
    # same axes: about A's origin it makes a torque r x f = (0,1,0) x (10,0,0) = (0,0,-10).
    X_AB = make_pose(None, [0.0, 1.0, 0.0])
    w_A = transform_wrench(X_AB, np.array([10.0, 0, 0, 0, 0, 0]))
    np.testing.assert_allclose(w_A, [10, 0, 0, 0, 0, -10])
    # rotation only: both parts rotate
    Rz = make_pose(axis_angle_to_matrix([0, 0, np.pi / 2]))
    np.testing.assert_allclose(transform_wrench(Rz, [1.0, 0, 0, 0, 1.0, 0]), [0, 1, 0, -1, 0, 0], atol=1e-12)


def test_transform_wrench_preserves_power_and_round_trips():
    # The power f·v + τ·ω of a wrench on a rigid-body twist is frame-independent.
    X_AB = make_pose(ROTS[3].as_matrix(), [0.3, -0.2, 0.5])
    w_B = RNG.normal(size=6)
    w_A = transform_wrench(X_AB, w_B)
    omega_B, v_B = RNG.normal(size=3), RNG.normal(size=3)  # twist of a body, at B's origin
    R, p = X_AB[:3, :3], X_AB[:3, 3]
    omega_A = R @ omega_B
    v_A = R @ v_B + np.cross(p, omega_A)  # material point at A's origin: v_B + ω × (−p)
    assert np.isclose(w_B[:3] @ v_B + w_B[3:] @ omega_B, w_A[:3] @ v_A + w_A[3:] @ omega_A)
    np.testing.assert_allclose(transform_wrench(pose_inverse(X_AB), w_A), w_B, atol=1e-12)
    # batched
    ws = RNG.normal(size=(7, 6))
    np.testing.assert_allclose(transform_wrench(X_AB, ws)[2], transform_wrench(X_AB, ws[2]))


def test_slerp_matches_scipy():
    key = Rotation.from_quat(ROTS.as_quat()[:2])
    s = np.linspace(0, 1, 11)
    ref = Slerp([0, 1], key)(s).as_matrix()
    q = quat_slerp(np.broadcast_to(key.as_quat()[0], (11, 4)), np.broadcast_to(key.as_quat()[1], (11, 4)), s)
    np.testing.assert_allclose(quat_to_matrix(q), ref, atol=1e-10)
    # shortest arc even when the second quaternion has the other sign
    q_neg = quat_slerp(key.as_quat()[0], -key.as_quat()[1], 0.5)
    np.testing.assert_allclose(quat_to_matrix(q_neg), ref[5], atol=1e-10)


def test_interpolate_poses_against_scipy_and_hand_values():
    t_src = np.array([0, 1_000_000_000, 3_000_000_000], dtype=np.int64) + 1_700_000_000_000_000_000
    R = ROTS.as_matrix()[:3]
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0]], dtype=np.float64)
    X = make_pose(R, p)
    t_q = t_src[0] + np.array([-5, 0, 500_000_000, 1_000_000_000, 2_500_000_000, 4_000_000_000], dtype=np.int64)
    out = interpolate_poses(t_src, X, t_q)
    # positions: hand-computed
    np.testing.assert_allclose(out[:, :3, 3], [[0, 0, 0], [0, 0, 0], [0.5, 0, 0], [1, 0, 0], [1, 1.5, 0], [1, 2, 0]], atol=1e-12)
    # rotations: scipy Slerp on seconds (inside the range)
    sl = Slerp((t_src - t_src[0]) / 1e9, Rotation.from_matrix(R))
    inside = slice(1, 5)
    np.testing.assert_allclose(out[inside, :3, :3], sl((t_q[inside] - t_src[0]) / 1e9).as_matrix(), atol=1e-9)
    # clamped outside
    np.testing.assert_allclose(out[0], X[0], atol=1e-12)
    np.testing.assert_allclose(out[-1], X[-1], atol=1e-12)
    # single source pose
    np.testing.assert_allclose(interpolate_poses(t_src[:1], X[:1], t_q), np.broadcast_to(X[0], (6, 4, 4)))


def test_half_turn_about_z_halfway_is_quarter_turn():
    X0 = make_pose()
    X1 = make_pose(axis_angle_to_matrix([0, 0, np.pi / 2]))
    mid = interpolate_poses(np.array([0, 10]), np.stack([X0, X1]), np.array([5]))[0]
    np.testing.assert_allclose(matrix_to_axis_angle(mid[:3, :3]), [0, 0, np.pi / 4], atol=1e-12)


@pytest.mark.parametrize("bad", [np.eye(3), np.full((4, 4), np.nan)])
def test_is_rigid_transform_rejects(bad):
    assert not is_rigid_transform(bad)
