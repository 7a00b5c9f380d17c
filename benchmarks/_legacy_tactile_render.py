"""The tactile frame renderer as it was before the speed-up (issue 30), kept as the benchmark's baseline.

A frozen copy of ``penetration_depth`` (one ray per pixel), ``_marker_shift`` and ``_render``
from ``contactkit.sim.tactile`` at the revision before the renderer was made faster, so that
``bench_tactile`` times today's frame beside it in one run and reports how far the two differ.
Not part of the product: nothing in ``contactkit`` imports it. What did not change (the ray
caster, the lab, the lights, the texture) comes from the product.
"""

from __future__ import annotations

import numpy as np

from contactkit.geometry.transforms import pose_inverse
from contactkit.sim.tactile import _LIGHTS, CONTACT_THRESHOLD, RAY_BACK

__all__ = ["penetration_depth", "marker_shift", "render"]


def _grid_points(X_AG: np.ndarray, pix_G: np.ndarray, z: float = 0.0) -> np.ndarray:
    """(H*W, 3) the gel pixel points ``pix_G`` (+ z along z_G) in A. The grid is affine in (u, v), so this
    is two outer sums rather than a product per point."""
    H, W = pix_G.shape[:2]
    o = X_AG[:3, :3] @ pix_G[0, 0] + X_AG[:3, 3] + z * X_AG[:3, 2]
    du = X_AG[:3, :3] @ (pix_G[0, 1] - pix_G[0, 0]) if W > 1 else np.zeros(3)
    dv = X_AG[:3, :3] @ (pix_G[1, 0] - pix_G[0, 0]) if H > 1 else np.zeros(3)
    pts = o + np.arange(W)[None, :, None] * du + np.arange(H)[:, None, None] * dv
    return pts.reshape(-1, 3)


def penetration_depth(caster, X_PO: np.ndarray, X_PG: np.ndarray, pix_G: np.ndarray) -> np.ndarray:
    """(H, W) float64 m: how far the object (pose X_PO in P) lies behind the gel plane (X_PG), per pixel.

    A ray from ``RAY_BACK`` behind each pixel along z_G meets the object's surface at z_G = t - RAY_BACK;
    the penetration is ``max(0, -z_G)``, 0 where the ray misses.
    """
    H, W = pix_G.shape[:2]
    X_OG = pose_inverse(X_PO) @ X_PG
    origins = _grid_points(X_OG, pix_G, -RAY_BACK)
    dirs = np.broadcast_to(X_OG[:3, 2], origins.shape)
    t, _ = caster.cast(origins, dirs)
    depth = np.where(np.isfinite(t), np.maximum(0.0, RAY_BACK - t), 0.0)
    return depth.reshape(H, W)


def marker_shift(lab, side: str, X_PG: np.ndarray, motion: np.ndarray, depth: np.ndarray,
                  px_m: tuple[float, float]) -> np.ndarray:
    """(H, W, 2) px: the markers' shift, the in-plane part of δ's motion of the gel points in contact."""
    import cv2

    H, W = depth.shape
    if np.allclose(motion, np.eye(4)) or not (depth > CONTACT_THRESHOLD).any():
        return np.zeros((H, W, 2), np.float32)
    # m(x) = motion(x) - x is affine in x, and x affine in the pixel: the grid of m is two outer sums.
    X_move = motion.copy()
    X_move[:3, :3] -= np.eye(3)
    m_P = _grid_points(X_move @ X_PG, lab.pix_G[side])
    axes = np.asarray(lab.cal["gelsight"][side]["image_axes_G"], np.float64) @ X_PG[:3, :3].T  # (2, 3) in P
    shift = (m_P @ axes.T) / np.asarray(px_m)
    mask = (depth > CONTACT_THRESHOLD).astype(np.float32)
    weight = np.clip(2.0 * cv2.GaussianBlur(mask, (0, 0), 0.001 / px_m[0]), 0.0, 1.0)
    return (shift.reshape(H, W, 2) * weight[..., None]).astype(np.float32)


def render(texture, depth: np.ndarray, disp_px: np.ndarray, px_m: tuple[float, float], sigma_px: float,
            rng: np.random.Generator, noise_std: float) -> np.ndarray:
    """One (H, W, 3) uint8 tactile frame: smoothed depth -> normals -> 3-light shading over warped markers."""
    import cv2

    H, W = depth.shape
    d = depth.astype(np.float32)
    if sigma_px > 0:
        d = cv2.GaussianBlur(d, (0, 0), sigma_px)
    gu = np.gradient(d, axis=1) / px_m[0]
    gv = np.gradient(d, axis=0) / px_m[1]
    n = np.stack([gu, gv, np.ones_like(d)], axis=-1)  # the gel surface is pushed in by d
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    shade = np.einsum("hwk,ck->hwc", n, _LIGHTS.astype(np.float32)) - _LIGHTS[:, 2].astype(np.float32)  # n·l - n0·l
    k = texture.k
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    mx = ((u - disp_px[..., 0] + 0.5) * k - 0.5).astype(np.float32)
    my = ((v - disp_px[..., 1] + 0.5) * k - 0.5).astype(np.float32)
    albedo = cv2.remap(texture.albedo, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    gain = 1.0 + 0.01 * rng.standard_normal()
    img = 255.0 * gain * albedo[..., None] * (texture.light + 1.2 * shade)
    img += noise_std * rng.standard_normal(img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
