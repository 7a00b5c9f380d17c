"""GelSight-Mini-like marker images deformed by a known displacement field.

The image model behind ``contactkit sim gelsight`` (thesis chapter VII,
7.3.1.1: the shear stage measures marker motion with optical flow, and this
module provides frames whose true motion is known exactly).

A frame is the gel's printed texture — a grid of dark Gaussian markers on a
lightly speckled elastomer — moved by a displacement field ``d`` and seen
through the sensor's fixed illumination (an LED colour gradient and
vignetting that do not move with the gel), with per-frame brightness
flicker and Gaussian sensor noise. The field is analytic (:class:`FieldParams`):

- translation ``t`` (px) of the whole gel surface;
- rotation ``theta`` (rad) about the contact centre ``c``;
- a Gaussian shear blob of vector ``s`` (px) and width ``sigma_s`` at ``c``
  (the drag of a grasped load, largest where the object presses);
- a radial local indentation of amplitude ``a`` (px) and radius ``r_i``
  centred at ``c_i`` (markers pushed outwards around a bump).

``d(p)`` maps a marker at rest position ``p`` (pixel coordinates ``(u, v)``:
column right, row down, pixel centres at integers) to ``p + d(p)``. Rendering
needs the inverse (what rest position lands on pixel ``q``), found by a
fixed-point iteration that converges because ``|grad d| < 1`` in the ranges
this sampler draws. The flow of frame ``t`` against a base frame ``r`` at
base pixel ``q`` is then exactly ``d_t(p) - d_r(p)`` with ``p = d_r^-1(q)``:
:func:`relative_displacement` is the ground truth the shear tests compare to.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

import numpy as np

__all__ = [
    "FieldParams",
    "GelTexture",
    "make_texture",
    "displacement",
    "inverse_rest_positions",
    "relative_displacement",
    "render_frame",
    "pixel_grid",
    "pool_mean",
]

#: GelSight Mini frame size used by the simulator: (width, height) px.
FRAME_SIZE = (320, 240)


@dataclasses.dataclass(frozen=True)
class FieldParams:
    """Parameters of one frame's displacement field (pixels, radians).

    ``c``/``c_i`` are pixel coordinates (u, v). A field with every amplitude
    zero is the undeformed gel.
    """

    t: tuple[float, float] = (0.0, 0.0)
    theta: float = 0.0
    c: tuple[float, float] = (159.5, 119.5)
    s: tuple[float, float] = (0.0, 0.0)
    sigma_s: float = 60.0
    a: float = 0.0
    c_i: tuple[float, float] = (159.5, 119.5)
    r_i: float = 25.0

    def as_array(self) -> np.ndarray:
        """(12,) float64 ``[t_u, t_v, theta, c_u, c_v, s_u, s_v, sigma_s, a, ci_u, ci_v, r_i]``."""
        return np.array([*self.t, self.theta, *self.c, *self.s, self.sigma_s, self.a, *self.c_i, self.r_i],
                        dtype=np.float64)

    @classmethod
    def from_array(cls, v: Iterable[float]) -> "FieldParams":
        v = [float(x) for x in v]
        if len(v) != 12:
            raise ValueError(f"FieldParams needs 12 numbers, got {len(v)}")
        return cls(t=(v[0], v[1]), theta=v[2], c=(v[3], v[4]), s=(v[5], v[6]), sigma_s=v[7],
                   a=v[8], c_i=(v[9], v[10]), r_i=v[11])



def _is_identity(params: FieldParams) -> bool:
    return params.t == (0.0, 0.0) and params.theta == 0.0 and params.s == (0.0, 0.0) and params.a == 0.0


def displacement(params: FieldParams, p: np.ndarray) -> np.ndarray:
    """``d(p)``: displacement (..., 2) float64 px of markers at rest positions ``p`` (..., 2) px (u, v)."""
    p = np.asarray(p, dtype=np.float64)
    if _is_identity(params):
        return np.zeros_like(p)
    q = p - np.asarray(params.c)
    ct, st = np.cos(params.theta), np.sin(params.theta)
    r2 = q[..., 0] ** 2 + q[..., 1] ** 2
    g = np.exp(r2 * (-0.5 / params.sigma_s ** 2))
    out = np.empty_like(p)
    out[..., 0] = params.t[0] + (ct - 1.0) * q[..., 0] - st * q[..., 1] + g * params.s[0]
    out[..., 1] = params.t[1] + st * q[..., 0] + (ct - 1.0) * q[..., 1] + g * params.s[1]
    if params.a != 0.0:
        qi = p - np.asarray(params.c_i)
        gi = np.exp((qi[..., 0] ** 2 + qi[..., 1] ** 2) * (-0.5 / params.r_i ** 2)) * (params.a / params.r_i)
        out += gi[..., None] * qi
    return out


def inverse_rest_positions(params: FieldParams, q: np.ndarray, tol_px: float = 1e-5,
                           max_iterations: int = 30) -> np.ndarray:
    """Rest positions ``p`` (..., 2) with ``p + d(p) = q``, by fixed-point iteration ``p <- q - d(p)``.

    The iteration contracts when ``|grad d| < 1`` (the sampler keeps it
    below 0.2), so it stops after a few steps once no point moves by more
    than ``tol_px``.
    """
    q = np.asarray(q, dtype=np.float64)
    if _is_identity(params):
        return q.copy()
    p = q - displacement(params, q)
    for _ in range(max_iterations):
        p_next = q - displacement(params, p)
        step = np.abs(p_next - p).max()
        p = p_next
        if step < tol_px:
            break
    return p


def relative_displacement(base: FieldParams, cur: FieldParams, q: np.ndarray,
                          p_base: np.ndarray | None = None) -> np.ndarray:
    """True optical flow base -> current at base-image pixels ``q`` (..., 2): ``d_cur(p) - d_base(p)``.

    ``p = d_base^-1(q)`` are the rest positions seen at ``q`` in the base
    frame; pass them as ``p_base`` when several frames share one base.
    """
    p = inverse_rest_positions(base, q) if p_base is None else p_base
    return displacement(cur, p) - displacement(base, p)


def pixel_grid(width: int, height: int) -> np.ndarray:
    """(H, W, 2) float64 pixel-centre coordinates (u, v)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([u, v], axis=-1)


def pool_mean(field: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Mean of (H, W, C) over the cells of an (H_S, W_S) grid: (H_S, W_S, C) float64.

    Cell edges at ``round(linspace(0, H, H_S + 1))`` and likewise for
    columns — the same cells as the shear stage's pooling (an independent,
    loop-based implementation kept here so tests compare two codes).
    """
    H, W = field.shape[:2]
    hs, ws = grid
    re = np.round(np.linspace(0, H, hs + 1)).astype(int)
    ce = np.round(np.linspace(0, W, ws + 1)).astype(int)
    out = np.empty((hs, ws, field.shape[2]), dtype=np.float64)
    for i in range(hs):
        for j in range(ws):
            out[i, j] = field[re[i]:re[i + 1], ce[j]:ce[j + 1]].reshape(-1, field.shape[2]).mean(axis=0)
    return out


@dataclasses.dataclass(frozen=True)
class GelTexture:
    """The gel's printed pattern at rest, supersampled, plus the fixed illumination.

    ``albedo``: (H*k, W*k) float32 in [0, 1] sampled at pixel coordinates
    ``(i + 0.5) / k - 0.5``; ``light``: (H, W, 3) float32 RGB illumination.
    """

    albedo: np.ndarray
    light: np.ndarray
    k: int
    marker_spacing_px: float


def make_texture(rng: np.random.Generator, width: int = 320, height: int = 240,
                 marker_spacing_px: float = 20.0, marker_sigma_px: float = 2.2,
                 speckle: float = 0.06, k: int = 2) -> GelTexture:
    """Marker grid + speckle at rest and a GelSight-like LED illumination.

    The marker grid is slightly rotated and offset at random (a printed grid
    is never aligned with the pixels); ``speckle`` is the contrast of a fine
    random texture (pigment in the elastomer) that gives flow something to
    hold on to between markers.
    """
    import cv2

    Hk, Wk = height * k, width * k
    u = (np.arange(Wk, dtype=np.float64) + 0.5) / k - 0.5
    v = (np.arange(Hk, dtype=np.float64) + 0.5) / k - 0.5
    U, V = np.meshgrid(u, v)
    ang = rng.uniform(-0.05, 0.05)
    off = rng.uniform(0, marker_spacing_px, size=2)
    a = np.cos(ang) * (U - off[0]) + np.sin(ang) * (V - off[1])
    b = -np.sin(ang) * (U - off[0]) + np.cos(ang) * (V - off[1])
    da = (a / marker_spacing_px - np.round(a / marker_spacing_px)) * marker_spacing_px
    db = (b / marker_spacing_px - np.round(b / marker_spacing_px)) * marker_spacing_px
    markers = np.exp(-(da ** 2 + db ** 2) / (2.0 * marker_sigma_px ** 2))
    noise = rng.standard_normal((Hk, Wk)).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), 1.2 * k)
    noise /= noise.std() + 1e-9
    albedo = np.clip(0.92 - 0.75 * markers + speckle * noise, 0.0, 1.0).astype(np.float32)
    # Fixed LED illumination: colour gradients from the four sides + vignetting.
    uu, vv = np.meshgrid(np.linspace(-1, 1, width), np.linspace(-1, 1, height))
    vignette = 1.0 - 0.25 * (uu ** 2 + vv ** 2)
    light = np.stack([0.55 + 0.20 * uu, 0.60 + 0.15 * vv, 0.60 - 0.18 * uu], axis=-1) * vignette[..., None]
    return GelTexture(albedo=albedo, light=light.astype(np.float32), k=k, marker_spacing_px=marker_spacing_px)


def render_frame(texture: GelTexture, params: FieldParams, rng: np.random.Generator,
                 noise_std: float = 2.0, flicker: float = 0.01) -> np.ndarray:
    """One (H, W, 3) uint8 RGB frame of the gel deformed by ``params``.

    Each pixel ``q`` shows the albedo at its rest position ``d^-1(q)``
    (bilinear in the supersampled texture), times the fixed illumination,
    times a per-frame gain ``1 + N(0, flicker)``, plus ``N(0, noise_std)``
    grey levels of sensor noise.
    """
    import cv2

    H, W = texture.light.shape[:2]
    q = pixel_grid(W, H)
    p = inverse_rest_positions(params, q)
    k = texture.k
    # pixel coordinate x sits at supersampled index (x + 0.5) * k - 0.5
    mx = ((p[..., 0] + 0.5) * k - 0.5).astype(np.float32)
    my = ((p[..., 1] + 0.5) * k - 0.5).astype(np.float32)
    albedo = cv2.remap(texture.albedo, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    gain = 1.0 + flicker * rng.standard_normal()
    img = 255.0 * gain * albedo[..., None] * texture.light
    img += noise_std * rng.standard_normal(img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
