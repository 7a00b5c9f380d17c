"""Input features of the contact-dynamics encoder: the table plane, centres of pressure, subsampling.

The plane is fitted to each cloud (:func:`dominant_plane`), carried as ``[n, offset / 0.1 m]`` and moved
between end-effector frames (:func:`move_plane`); :func:`centre_of_pressure` intersects a wrench's line of
action with it. The constants here are shared by the model and the loss.
"""

from __future__ import annotations

import torch

from contactkit.geometry.so3_torch import exp_so3

_HEIGHT_SCALE = 0.01  # m: per-point heights enter the PointNet in centimetres
_OFFSET_SCALE = 0.1   # m: the plane's distance from E in decimetres
_PLANE_SCALES = (0.05, 0.02, 0.01, 0.005, 0.003, 0.003)  # m: IRLS residual scales, coarse to fine
_POWER_STEPS = 40  # power iterations in the first pass (half that in the warm-started later ones)
_PLANE_DIM = 4  # the plane as a feature: unit normal (3) and offset / _OFFSET_SCALE (1)
_TOOL_BAND = 0.002  # m: a point this far above the plane counts as the tool's (tool_keypoints)
_CLEARANCE_DIM = 2  # the heads' clearance features: lowest and mean keypoint height (tool_keypoints)


_COP_DIM = 4  # wrench_cop: the centre of pressure (3, in units of _OFFSET_SCALE) and the normal-force share
_COP_FORCE = 1.0  # N: normal force at which the centre of pressure counts half (it is noise near zero force)
_COP_REACH = 0.5  # m: centres of pressure are clipped to this distance from E in each coordinate


def centre_of_pressure(wrench: torch.Tensor, plane: torch.Tensor) -> torch.Tensor:
    """Where each wrench's line of action meets the plane, gated by its normal force.

    wrench: (B, H, 6) force (N) and moment about E's origin (N·m) in E; plane: (B, 4) as ``encode``
    carries it (unit normal, offset / _OFFSET_SCALE; height of x is n·x + offset). The line of action
    of (F, M) is {F×M / |F|² + s F}; it crosses the plane at c = p0 - F (n·p0 + offset) / (n·F).
    Returns (B, H, 4): g·c / _OFFSET_SCALE and g = (n·F)² / ((n·F)² + (1 N)²), so a wrench with
    little force into the plane says little; c is clipped to ±0.5 m per coordinate.
    """
    F, M = wrench[..., :3], wrench[..., 3:]
    n = plane[:, None, :3].to(F.dtype)
    offset = plane[:, None, 3:].to(F.dtype) * _OFFSET_SCALE
    # F x M written out, so the ONNX export needs no cross-product operator
    FxM = torch.stack([F[..., 1] * M[..., 2] - F[..., 2] * M[..., 1],
                       F[..., 2] * M[..., 0] - F[..., 0] * M[..., 2],
                       F[..., 0] * M[..., 1] - F[..., 1] * M[..., 0]], dim=-1)
    p0 = FxM / ((F * F).sum(-1, keepdim=True) + 1e-6)
    nF = (n * F).sum(-1, keepdim=True)
    safe = torch.where(nF < 0, -1.0, 1.0) * nF.abs().clamp(min=_COP_FORCE)
    c = (p0 - F * ((n * p0).sum(-1, keepdim=True) + offset) / safe).clamp(-_COP_REACH, _COP_REACH)
    g = nF * nF / (nF * nF + _COP_FORCE ** 2)
    return torch.cat([g * c / _OFFSET_SCALE, g], dim=-1)


def move_plane(plane: torch.Tensor, a: torch.Tensor, delta_a: torch.Tensor) -> torch.Tensor:
    """The plane feature of E_t expressed in E_{t+1} = E_t · T(a_t) · T(Δa_{t+1}).

    plane: (..., 4) ``[n, offset / 0.1 m]`` as :meth:`ContactDynamicsModel.encode` makes it (a point p of
    E_t is ``height = p · n + offset`` above the plane); a, delta_a: (..., 6) [m, rad]. With
    ``X = T(a) T(Δa) = [R | t]`` a point p' of E_{t+1} is ``R p' + t`` in E_t, so
    ``n' = Rᵀ n`` and ``offset' = offset + n · t``. Rotations only (no 4x4 assembly), so it exports.
    """
    n, d = plane[..., :3], plane[..., 3:]
    R_a, R_d = exp_so3(a[..., 3:]), exp_so3(delta_a[..., 3:])
    t = a[..., :3] + (R_a @ delta_a[..., :3, None])[..., 0]
    n_next = (R_d.transpose(-1, -2) @ (R_a.transpose(-1, -2) @ n[..., None]))[..., 0]
    d_next = d + (n * t).sum(-1, keepdim=True) / _OFFSET_SCALE
    return torch.cat([n_next, d_next], dim=-1)


@torch.no_grad()
def dominant_plane(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The dominant plane of each cloud (the table under the tool), by iteratively reweighted PCA.

    points: (B, P, 3) metres. Returns the unit normal (B, 3), oriented so the
    frame origin lies on its positive side, and the origin's distance to the
    plane (B,) (>= 0), so a point's height above the plane is
    ``(p · n) + offset``. Each pass fits a weighted plane (smallest principal
    axis) and reweights points by a Cauchy function of their residual, with the
    residual scale shrinking from 5 cm to 3 mm: the tool's points, a minority
    off the plane, lose their weight. Deterministic and independent of point
    order; a degenerate cloud gives some unit normal or zeros, never NaN.
    """
    p = points
    w = torch.ones_like(p[..., 0])
    # Start from E's z axis (the table faces the tool); each pass warm-starts from the last normal.
    normal = torch.zeros_like(p[:, 0]) + torch.tensor([0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)
    eye = torch.eye(3, dtype=p.dtype, device=p.device)
    for i, scale in enumerate(_PLANE_SCALES):
        wn = w / (w.sum(1, keepdim=True) + 1e-12)
        centroid = (wn[..., None] * p).sum(1)
        q = p - centroid[:, None]
        cov = (q * wn[..., None]).transpose(1, 2) @ q
        # Smallest principal axis by power iteration on trace·I - cov (plain matmuls, so the model
        # exports to ONNX, which has no eigensolver); it matches torch.linalg.eigh to ~1e-7.
        shifted = (cov * eye).sum((-2, -1))[:, None, None] * eye - cov
        for _ in range(_POWER_STEPS if i == 0 else _POWER_STEPS // 2):
            normal = (shifted @ normal[..., None])[..., 0]
            normal = normal / (normal.norm(dim=-1, keepdim=True) + 1e-30)
        r = (q * normal[:, None]).sum(-1)
        w = 1.0 / (1.0 + (r / scale) ** 2)
    offset = -(centroid * normal).sum(-1)  # signed distance of the origin
    sign = 1.0 - 2.0 * (offset < 0).to(p.dtype)
    return normal * sign[:, None], offset * sign


def subsample_points(points: torch.Tensor, n: int, random: bool) -> torch.Tensor:
    """``n`` of each cloud's P points: (B, P, 3) -> (B, min(n, P), 3).

    random: a uniform subset without replacement per cloud, drawn from torch's generator; otherwise
    every (P/n)-th point (the shards' clouds are already a uniform draw, so a stride is one too).
    """
    B, P = points.shape[:2]
    if P <= n:
        return points
    if random:
        idx = torch.rand(B, P, device=points.device).argsort(dim=1)[:, :n]
        return torch.gather(points, 1, idx[..., None].expand(-1, -1, points.shape[-1]))
    idx = torch.arange(n, device=points.device) * P // n
    return points[:, idx]
