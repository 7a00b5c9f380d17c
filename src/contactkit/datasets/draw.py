"""Drawing on images for the shear pictures: coloured segments and arrows, and the pooling grid's pixel
centres. Shared by the pipeline's annotation of camera views (:mod:`contactkit.pipeline.annotate`) and the
dataset pictures (:mod:`contactkit.datasets.viz`); cv2 is imported when a drawing runs."""

from __future__ import annotations

import numpy as np

from contactkit.datasets.shear import cell_edges
from contactkit.errors import ContactkitError

__all__ = ["grid_pixel_centres", "magnitude_colours", "draw_segments", "draw_tactile_arrows"]


def grid_pixel_centres(image_size: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """(H_S, W_S, 2) float64 (u, v) centres of the pooling cells, pixel-centre coordinates."""
    W, H = image_size
    re, ce = cell_edges(H, grid[0]), cell_edges(W, grid[1])
    vc = (re[:-1] + re[1:] - 1) / 2.0
    uc = (ce[:-1] + ce[1:] - 1) / 2.0
    U, V = np.meshgrid(uc, vc)
    return np.stack([U, V], axis=-1)


def magnitude_colours(mag: np.ndarray, vmax: float, colormap: str) -> np.ndarray:
    """(N, 3) uint8 RGB colours for magnitudes (0 .. vmax spans the map)."""
    import cv2

    name = f"COLORMAP_{colormap.upper()}"
    if not hasattr(cv2, name):
        raise ContactkitError(f"unknown colormap {colormap!r} (cv2 has no {name})")
    level = np.clip(np.round(255.0 * mag / max(vmax, 1e-12)), 0, 255).astype(np.uint8).reshape(-1, 1)
    bgr = cv2.applyColorMap(level, getattr(cv2, name)).reshape(-1, 3)
    return bgr[:, ::-1]


def draw_segments(image: np.ndarray, uv0: np.ndarray, uv1: np.ndarray, colours: np.ndarray,
                  thickness: int = 2, tip_length: float = 0.0) -> np.ndarray:
    """Draw lines uv0 -> uv1 ((N, 2) float px) in place on an (H, W, 3) uint8 RGB image; returns it.

    cv2 takes integer points only: they are passed in 1/16 px fixed point
    (``shift=4``) so sub-pixel positions are kept. Segments with a
    non-finite or far-off-image end are skipped (cv2 would overflow).
    """
    import cv2

    lim = 4.0 * max(image.shape[:2])
    for a, b, c in zip(uv0, uv1, colours):
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))) or np.abs(np.r_[a, b]).max() > lim:
            continue
        p0 = tuple(int(v) for v in np.round(a * 16))
        p1 = tuple(int(v) for v in np.round(b * 16))
        col = tuple(int(v) for v in c)
        if tip_length > 0:
            cv2.arrowedLine(image, p0, p1, col, thickness, cv2.LINE_AA, 4, tip_length)
        else:
            cv2.line(image, p0, p1, col, thickness, cv2.LINE_AA, 4)
    return image


def draw_tactile_arrows(frame: np.ndarray, shear_px: np.ndarray, gain: float = 3.0,
                        vmax_px: float | None = None, thickness: int = 1, colormap: str = "turbo") -> np.ndarray:
    """The raw tactile frame (H, W, 3) with its pooled shear drawn as arrows from the cell centres.

    ``gain`` lengthens the arrows (a 1 px shear draws ``gain`` px); colour
    grades magnitude up to ``vmax_px`` (default the field's maximum).
    """
    frame = np.array(frame, dtype=np.uint8, copy=True)
    if frame.ndim == 2:
        frame = np.repeat(frame[..., None], 3, axis=2)
    shear_px = np.asarray(shear_px, dtype=np.float64)
    c = grid_pixel_centres((frame.shape[1], frame.shape[0]), shear_px.shape[:2]).reshape(-1, 2)
    s = shear_px.reshape(-1, 2)
    mag = np.linalg.norm(s, axis=1)
    vmax = vmax_px if vmax_px else max(float(mag.max(initial=0.0)), 1e-6)
    return draw_segments(frame, c, c + gain * s, magnitude_colours(mag, vmax, colormap), thickness, tip_length=0.3)
