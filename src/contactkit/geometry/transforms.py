"""Rigid-body transforms: rotations, 4x4 poses, points, wrenches, pose interpolation.

The SE(3) toolbox every other part uses (raw readers, sync, labelers, the
chapter III pose propagation ``X_WE(t+1) = X_WE(t) · T(a_t) · T(Δa)``).

Conventions (see docs/raw-format.md):

- Quaternions are in ROS order ``(x, y, z, w)``, unit norm. ``matrix_to_quat``
  returns the representative with ``w >= 0``.
- Poses are 4x4 float64 homogeneous transforms in monogram notation: ``X_AB``
  is the pose of frame B in frame A, so ``p_A = X_AB · p_B``.
- Axis-angle vectors are ``angle * unit_axis`` in radians (Rodrigues).
- Wrenches are ``[fx, fy, fz, tx, ty, tz]`` (N, N·m), expressed in a frame and
  taken about that frame's origin.

All functions are numpy-only and batched over leading axes where natural.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "quat_to_matrix",
    "matrix_to_quat",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "make_pose",
    "pose_inverse",
    "pose_from_pos_quat",
    "pose_to_pos_quat",
    "transform_points",
    "transform_vectors",
    "transform_wrench",
    "quat_slerp",
    "interpolate_poses",
    "is_rigid_transform",
]

_EPS = 1e-12


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices from quaternions.

    q: (..., 4) quaternions (x, y, z, w); normalised here, so any non-zero
    scale is accepted. Returns (..., 3, 3) float64.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3), dtype=np.float64)
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) with w >= 0 from rotation matrices.

    R: (..., 3, 3) rotation matrices (a 4x4 pose's upper-left block works
    too if sliced). Returns (..., 4) float64, unit norm.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    n = m.shape[0]
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Shepperd's method: pick the largest of (w, x, y, z) squared as the pivot
    # so the division below is well conditioned for every rotation.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    pivot = np.argmax(cand, axis=1)
    q = np.empty((n, 4), dtype=np.float64)

    i = pivot == 0
    s = np.sqrt(np.maximum(1.0 + tr[i], _EPS)) * 2  # s = 4w
    q[i, 3] = 0.25 * s
    q[i, 0] = (m[i, 2, 1] - m[i, 1, 2]) / s
    q[i, 1] = (m[i, 0, 2] - m[i, 2, 0]) / s
    q[i, 2] = (m[i, 1, 0] - m[i, 0, 1]) / s

    i = pivot == 1
    s = np.sqrt(np.maximum(1.0 + m[i, 0, 0] - m[i, 1, 1] - m[i, 2, 2], _EPS)) * 2
    q[i, 3] = (m[i, 2, 1] - m[i, 1, 2]) / s
    q[i, 0] = 0.25 * s
    q[i, 1] = (m[i, 0, 1] + m[i, 1, 0]) / s
    q[i, 2] = (m[i, 0, 2] + m[i, 2, 0]) / s

    i = pivot == 2
    s = np.sqrt(np.maximum(1.0 + m[i, 1, 1] - m[i, 0, 0] - m[i, 2, 2], _EPS)) * 2
    q[i, 3] = (m[i, 0, 2] - m[i, 2, 0]) / s
    q[i, 0] = (m[i, 0, 1] + m[i, 1, 0]) / s
    q[i, 1] = 0.25 * s
    q[i, 2] = (m[i, 1, 2] + m[i, 2, 1]) / s

    i = pivot == 3
    s = np.sqrt(np.maximum(1.0 + m[i, 2, 2] - m[i, 0, 0] - m[i, 1, 1], _EPS)) * 2
    q[i, 3] = (m[i, 1, 0] - m[i, 0, 1]) / s
    q[i, 0] = (m[i, 0, 2] + m[i, 2, 0]) / s
    q[i, 1] = (m[i, 1, 2] + m[i, 2, 1]) / s
    q[i, 2] = 0.25 * s

    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(R.shape[:-2] + (4,))


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrices from axis-angle vectors (Rodrigues' formula).

    v: (..., 3) rotation vectors, angle = |v| radians. Returns (..., 3, 3).
    """
    v = np.asarray(v, dtype=np.float64)
    theta = np.linalg.norm(v, axis=-1)
    K = np.zeros(v.shape[:-1] + (3, 3), dtype=np.float64)
    K[..., 0, 1], K[..., 0, 2] = -v[..., 2], v[..., 1]
    K[..., 1, 0], K[..., 1, 2] = v[..., 2], -v[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -v[..., 1], v[..., 0]
    # R = I + a K + b K² with K built from the unnormalised vector; the series
    # forms keep small angles (the usual case for action offsets) accurate.
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (angle in [0, pi]) from rotation matrices.

    R: (..., 3, 3). Returns (..., 3) float64. Goes through the quaternion,
    which stays well conditioned near angle 0 and angle pi alike.
    """
    q = matrix_to_quat(R)
    xyz = q[..., :3]
    s = np.linalg.norm(xyz, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    small = s < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return xyz * scale[..., None]


def make_pose(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """4x4 pose(s) from rotation (..., 3, 3) and translation (..., 3) metres.

    Either may be omitted (identity rotation / zero translation).
    """
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    p = np.zeros(3) if p is None else np.asarray(p, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    X = np.zeros(batch + (4, 4), dtype=np.float64)
    X[..., :3, :3] = R
    X[..., :3, 3] = p
    X[..., 3, 3] = 1.0
    return X


def pose_inverse(X_AB: np.ndarray) -> np.ndarray:
    """X_BA from X_AB, (..., 4, 4), using the rigid-transform structure."""
    X_AB = np.asarray(X_AB, dtype=np.float64)
    R_BA = np.swapaxes(X_AB[..., :3, :3], -1, -2)
    p_BA = -(R_BA @ X_AB[..., :3, 3, None])[..., 0]
    return make_pose(R_BA, p_BA)


def pose_from_pos_quat(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """4x4 pose(s) from position (..., 3) m and quaternion (..., 4) (x, y, z, w)."""
    return make_pose(quat_to_matrix(q), p)


def pose_to_pos_quat(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position (..., 3) m, quaternion (..., 4) x,y,z,w with w >= 0) of 4x4 pose(s)."""
    X = np.asarray(X, dtype=np.float64)
    return X[..., :3, 3].copy(), matrix_to_quat(X[..., :3, :3])


def transform_points(X_AB: np.ndarray, p_B: np.ndarray) -> np.ndarray:
    """Points expressed in A from points in B: p_A = R_AB p_B + p_AB.

    X_AB: (4, 4) or (..., 4, 4) broadcast against p_B's leading axes.
    p_B: (..., 3). Returns (..., 3) in p_B's float dtype (float32 clouds stay
    float32; the arithmetic is float64).
    """
    p_B = np.asarray(p_B)
    out_dtype = p_B.dtype if np.issubdtype(p_B.dtype, np.floating) else np.float64
    X_AB = np.asarray(X_AB, dtype=np.float64)
    R, t = X_AB[..., :3, :3], X_AB[..., :3, 3]
    p = p_B.astype(np.float64, copy=False)
    if X_AB.ndim == 2:
        out = p @ R.T + t
    else:
        out = (R @ p[..., None])[..., 0] + t
    return out.astype(out_dtype, copy=False)


def transform_vectors(X_AB: np.ndarray, v_B: np.ndarray) -> np.ndarray:
    """Free vectors (normals, directions) in A from B: v_A = R_AB v_B."""
    v_B = np.asarray(v_B)
    out_dtype = v_B.dtype if np.issubdtype(v_B.dtype, np.floating) else np.float64
    R = np.asarray(X_AB, dtype=np.float64)[..., :3, :3]
    v = v_B.astype(np.float64, copy=False)
    out = v @ R.T if R.ndim == 2 else (R @ v[..., None])[..., 0]
    return out.astype(out_dtype, copy=False)


def transform_wrench(X_AB: np.ndarray, w_B: np.ndarray) -> np.ndarray:
    """The same physical wrench re-expressed in A about A's origin.

    w_B: (..., 6) [f, τ] expressed in B about B's origin (N, N·m).
    X_AB: (..., 4, 4). Returns (..., 6): f_A = R_AB f_B and
    τ_A = R_AB τ_B + p_AB × f_A (the adjoint transpose of X_BA).
    """
    X_AB = np.asarray(X_AB, dtype=np.float64)
    w_B = np.asarray(w_B, dtype=np.float64)
    R, p = X_AB[..., :3, :3], X_AB[..., :3, 3]
    f_A = (R @ w_B[..., :3, None])[..., 0]
    tau_A = (R @ w_B[..., 3:, None])[..., 0] + np.cross(p, f_A)
    return np.concatenate([f_A, tau_A], axis=-1)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc.

    q0, q1: (..., 4) unit quaternions (x, y, z, w); s: (...) in [0, 1].
    Returns (..., 4) unit quaternions.
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    # q and -q are the same rotation: flip to take the shorter arc.
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    omega = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_omega = np.sin(omega)
    near = sin_omega < 1e-9  # nearly equal: lerp is exact to first order
    safe = np.where(near, 1.0, sin_omega)
    w0 = np.where(near, 1.0 - s, np.sin((1.0 - s) * omega) / safe)
    w1 = np.where(near, s, np.sin(s * omega) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate_poses(t_src: np.ndarray, X_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Poses at query times: linear in position, slerp in rotation.

    t_src: (N,) int64 ns (or float s), strictly increasing, N >= 1.
    X_src: (N, 4, 4) poses at t_src. t_query: (Q,) same time unit.
    Returns (Q, 4, 4). Queries outside [t_src[0], t_src[-1]] are clamped to
    the end poses (no extrapolation): callers decide how far is too far.
    """
    t_src = np.asarray(t_src)
    t_query = np.asarray(t_query)
    X_src = np.asarray(X_src, dtype=np.float64)
    if X_src.shape[0] == 1:
        return np.broadcast_to(X_src[0], (t_query.shape[0], 4, 4)).copy()
    i1 = np.clip(np.searchsorted(t_src, t_query, side="right"), 1, len(t_src) - 1)
    i0 = i1 - 1
    # Differences first, in int64 when stamps are ns, so large epochs keep precision.
    span = (t_src[i1] - t_src[i0]).astype(np.float64)
    s = np.clip((t_query - t_src[i0]).astype(np.float64) / span, 0.0, 1.0)
    p0, p1 = X_src[i0, :3, 3], X_src[i1, :3, 3]
    q_all = matrix_to_quat(X_src[:, :3, :3])
    q = quat_slerp(q_all[i0], q_all[i1], s)
    return make_pose(quat_to_matrix(q), p0 + s[:, None] * (p1 - p0))


def is_rigid_transform(X: np.ndarray, atol: float = 1e-6) -> bool:
    """True if X is (4, 4), finite, with an orthonormal right-handed rotation
    block and last row [0, 0, 0, 1]."""
    X = np.asarray(X, dtype=np.float64)
    if X.shape != (4, 4) or not np.all(np.isfinite(X)):
        return False
    R = X[:3, :3]
    return bool(
        np.allclose(X[3], [0, 0, 0, 1], atol=atol)
        and np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol * 10
    )
