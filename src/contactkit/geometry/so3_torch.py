"""Batched SO(3) / SE(3) helpers in torch for learned models and their planners.

Chapter III (thesis 3.3.1) writes actions and action offsets as 6-vectors
``a = [v, w]``: a translation ``v`` (metres) and an axis-angle rotation ``w``
(radians), and composes poses with ``T(a)``, the 4x4 transform with rotation
``exp(w^)`` and translation ``v``. Note that ``T`` is *not* the SE(3)
exponential (which would translate by ``V(w) v``): the translation part is the
translation of the relative pose itself, which is how a commanded end-effector
delta is written down by the robot and how offsets are labelled.

Everything here is differentiable, works on any leading batch shape, keeps the
input dtype and device, and is safe at small angles (Taylor branches selected
with ``torch.where`` from inputs that are finite in both branches, so gradients
stay finite at exactly zero rotation) and near pi (log from the symmetric part).
numpy/scipy are not used so the robot PC's ``serve`` install can run it.
"""

from __future__ import annotations

import torch

# Below this squared angle (rad^2) the Taylor series replace sin(t)/t and
# (1 - cos t)/t^2; their truncation error there is < 1e-14, under float64 eps.
_SMALL_ANGLE_SQ = 1e-6
# cos(angle) below this uses the near-pi branch of log (angle > ~2.69 rad),
# where dividing by sin(angle) would lose precision.
_NEAR_PI_COS = -0.9


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix of ``w``.

    w: (..., 3) -> (..., 3, 3) with ``hat(w) @ x == cross(w, x)``.
    """
    wx, wy, wz = w.unbind(-1)
    zero = torch.zeros_like(wx)
    rows = (
        torch.stack([zero, -wz, wy], dim=-1),
        torch.stack([wz, zero, -wx], dim=-1),
        torch.stack([-wy, wx, zero], dim=-1),
    )
    return torch.stack(rows, dim=-2)


def vee(M: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat` on the skew part: (..., 3, 3) -> (..., 3)."""
    return torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]],
        dim=-1,
    ) * 0.5


def exp_so3(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of the axis-angle vector ``w`` (Rodrigues).

    w: (..., 3) radians -> R: (..., 3, 3). Finite value and gradient at w = 0.
    """
    theta_sq = (w * w).sum(-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    # In the small branch feed 1.0 to sqrt/sin so neither branch produces NaN
    # gradients that torch.where would multiply by zero (0 * NaN = NaN).
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    a = torch.where(small, 1.0 - theta_sq / 6.0 + theta_sq**2 / 120.0, torch.sin(theta) / theta)
    b = torch.where(
        small, 0.5 - theta_sq / 24.0 + theta_sq**2 / 720.0, (1.0 - torch.cos(theta)) / (theta * theta)
    )
    K = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def log_so3(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vector of a rotation matrix, angle in [0, pi].

    R: (..., 3, 3) proper rotation -> w: (..., 3) radians. Finite value and
    gradient at R = I; at exactly pi the axis sign is arbitrary (either is right).
    """
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) * 0.5).clamp(-1.0, 1.0)
    s = vee(R)  # = sin(angle) * axis
    sin_sq = (s * s).sum(-1)
    small = (sin_sq < _SMALL_ANGLE_SQ) & (cos > 0)
    near_pi = cos < _NEAR_PI_COS

    # General branch: w = s * angle / sin(angle).
    sin = torch.sqrt(torch.where(small, torch.ones_like(sin_sq), sin_sq).clamp_min(1e-30))
    angle = torch.atan2(sin, cos)
    w_general = s * (angle / sin)[..., None]
    # Small branch: angle / sin(angle) = 1 + angle^2 / 6 + O(angle^4), angle^2 ~ sin^2.
    w_small = s * (1.0 + sin_sq / 6.0)[..., None]
    # Near pi: (R + R^T)/2 - cos I = (1 - cos) n n^T; read n off its largest column.
    cos_pi = torch.where(near_pi, cos, -torch.ones_like(cos))
    B = 0.5 * (R + R.transpose(-1, -2)) - cos_pi[..., None, None] * eye
    diag = B.diagonal(dim1=-2, dim2=-1)
    k = diag.argmax(-1, keepdim=True)
    col = torch.gather(B, -1, k[..., None, :].expand(*B.shape[:-1], 1)).squeeze(-1)
    b_kk = torch.gather(diag, -1, k).squeeze(-1)
    n = col / torch.sqrt((b_kk * (1.0 - cos_pi)).clamp_min(1e-30))[..., None]
    # The symmetric part cannot tell n from -n; the skew part s = sin * n can.
    sign = torch.where((n * s).sum(-1) < 0, -torch.ones_like(cos), torch.ones_like(cos))
    w_pi = n * (sign * angle)[..., None]

    w = torch.where(small[..., None], w_small, w_general)
    return torch.where(near_pi[..., None], w_pi, w)


def action_to_pose(a: torch.Tensor) -> torch.Tensor:
    """``T(a)``: 6-vector [translation (m), axis-angle (rad)] -> 4x4 transform.

    a: (..., 6) -> (..., 4, 4), same dtype and device.
    """
    X = torch.zeros(*a.shape[:-1], 4, 4, dtype=a.dtype, device=a.device)
    X[..., :3, :3] = exp_so3(a[..., 3:])
    X[..., :3, 3] = a[..., :3]
    X[..., 3, 3] = 1.0
    return X


def pose_to_action(X: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`action_to_pose`: (..., 4, 4) -> (..., 6) [m, rad]."""
    return torch.cat([X[..., :3, 3], log_so3(X[..., :3, :3])], dim=-1)


def invert_pose(X_AB: torch.Tensor) -> torch.Tensor:
    """Rigid inverse ``X_BA`` of ``X_AB``: (..., 4, 4) -> (..., 4, 4)."""
    R_BA = X_AB[..., :3, :3].transpose(-1, -2)
    X_BA = torch.zeros_like(X_AB)
    X_BA[..., :3, :3] = R_BA
    X_BA[..., :3, 3] = -(R_BA @ X_AB[..., :3, 3, None]).squeeze(-1)
    X_BA[..., 3, 3] = 1.0
    return X_BA


def transform_points(X_AB: torch.Tensor, p_B: torch.Tensor) -> torch.Tensor:
    """Points in B expressed in A: ``p_A = X_AB p_B``.

    X_AB: (..., 4, 4); p_B: (..., N, 3) with broadcastable leading dims ->
    (..., N, 3) in the dtype of ``X_AB``.
    """
    p_B = p_B.to(X_AB.dtype)
    return p_B @ X_AB[..., :3, :3].transpose(-1, -2) + X_AB[..., None, :3, 3]
