"""Pose propagation and contact-line geometry of the contact-dynamics models (Eq. 3.1, 3.3.1).

Frames and units as in :mod:`contactkit.models.contact_dynamics`: poses X_WE (4x4), actions
[translation m, axis-angle rad] in the frame E_t, lines (2 endpoints x 3) in metres.
"""

from __future__ import annotations

import torch

from contactkit.errors import SchemaError
from contactkit.geometry.so3_torch import action_to_pose, invert_pose, pose_to_action, transform_points


def propagate_poses(
    X_WE0: torch.Tensor, actions: torch.Tensor, delta_a: torch.Tensor | None = None
) -> torch.Tensor:
    """End-effector poses along a rollout: X_WE(t+1) = X_WE(t) · T(a_t) · T(Δa_{t+1}).

    X_WE0: (B, 4, 4) pose at t = 0 (float64 recommended; the result keeps its dtype).
    actions: (B, T, 6) commanded [m, rad] in E_t. delta_a: (B, T, 6) predicted
    offsets, ``delta_a[:, t]`` = Δa_{t+1}; None means no offset.
    Returns (B, T+1, 4, 4) with ``[:, 0] == X_WE0``.
    """
    if X_WE0.shape[-2:] != (4, 4) or actions.ndim != 3 or actions.shape[-1] != 6:
        raise SchemaError(
            f"propagate_poses: need X_WE0 (B,4,4) and actions (B,T,6), got {tuple(X_WE0.shape)}, "
            f"{tuple(actions.shape)}"
        )
    step = action_to_pose(actions.to(X_WE0.dtype))
    if delta_a is not None:
        step = step @ action_to_pose(delta_a.to(X_WE0.dtype))
    poses = [X_WE0]
    for t in range(actions.shape[1]):
        poses.append(poses[-1] @ step[:, t])
    return torch.stack(poses, dim=1)


def line_to_world(X_WE: torch.Tensor, line_E: torch.Tensor) -> torch.Tensor:
    """Contact line in E expressed in W: (..., 4, 4), (..., 2, 3) -> (..., 2, 3) in X_WE's dtype."""
    return transform_points(X_WE, line_E)


def line_distance(line_a: torch.Tensor, line_b: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean endpoint distance of two lines, under the better endpoint order.

    line_a, line_b: (..., 2, 3) metres, same frame, broadcastable -> (...) metres.
    This is the d of Eq. 3.1 / 3.3 made independent of how endpoints are listed.
    """
    same = (line_a - line_b).norm(dim=-1).mean(-1)
    swapped = (line_a - line_b.flip(-2)).norm(dim=-1).mean(-1)
    return torch.minimum(same, swapped)


def line_error_world(
    line_E_pred: torch.Tensor, X_WE_pred: torch.Tensor, line_E_true: torch.Tensor, X_WE_true: torch.Tensor
) -> torch.Tensor:
    """Line error in W after pose propagation (the 3.4.3 line metric), metres.

    Each line is taken to W through its own poses: the prediction through the
    model's propagated X_WE, the label through the realised one. Shapes
    (..., 2, 3) and (..., 4, 4) -> (...).
    """
    return line_distance(line_to_world(X_WE_pred, line_E_pred), line_to_world(X_WE_true, line_E_true))


def realised_action_offset(X_WE_t: torch.Tensor, X_WE_next: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Label Δa_{t+1} with X_WE(t+1) = X_WE(t) · T(a_t) · T(Δa_{t+1}).

    X_WE_t, X_WE_next: (..., 4, 4) realised poses; action: (..., 6) commanded.
    Returns (..., 6) [m, rad] in the commanded frame, dtype of the poses.
    """
    X_EcEn = invert_pose(X_WE_t @ action_to_pose(action.to(X_WE_t.dtype))) @ X_WE_next
    return pose_to_action(X_EcEn)
