"""Shear annotation of camera images: fingertip grids projected into every view (thesis 7.3.1.2).

For each GelSight sensor, an ``H_S x W_S`` grid of 3D points ``P_s`` lies
on the gel surface (the centres of the pooling cells, placed on the gel by
the sensor's calibrated size and image axes), at the fingertip pose
``X_WG = X_WE · X_EG(width)``. End points ``P_e = P_s + α·S̄`` (Eq. 7.6)
displace each point by its pooled shear vector, in the sensor plane, scaled
by α metres per pixel. Both are projected into each calibrated camera
(``u = K·dist(X_CW·X_WG·p)``, Eq. 7.7: intrinsics, OpenCV distortion and
extrinsics, the camera fixed in W or riding on E) and joined by lines whose
colour grades with the shear magnitude. Left and right sensors go into every
view.

α follows 7.4.3: the task's 95th-percentile shear magnitude ``p95`` (train
split) draws as ``arrow_length_m`` (5 mm by default), so ``α =
arrow_length_m / p95``, and vectors longer than ``clip_factor · p95`` (2x)
are clipped to it.

Sensor calibration (``calibration.gelsight.<side>`` in episode.yaml,
docs/raw-format.md): ``X_EG`` at zero gripper opening, ``axis_E`` the unit
direction this finger moves in E as the gripper opens (by half the opening),
``gel_size_m`` [width along image u, height along image v], ``image_axes_G``
[[u axis], [v axis]] unit vectors in G (the two sensors are mirrored), and
``image_size`` [W, H] of the tactile frames.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.datasets.draw import draw_segments, draw_tactile_arrows, grid_pixel_centres, magnitude_colours
from contactkit.errors import ContactkitError, EpisodeError

__all__ = [
    "AnnotateConfig",
    "SensorCalibration",
    "CameraModel",
    "grid_pixel_centres",
    "shear_segments_W",
    "project_points",
    "draw_segments",
    "annotate_view",
    "annotate_views",
    "draw_tactile_arrows",
    "scale_for",
]


@dataclasses.dataclass(frozen=True)
class AnnotateConfig:
    """How shear arrows are scaled and drawn."""

    arrow_length_m: float = 0.005
    """Length in metres (on the gel plane) of an arrow for the task's 95th-percentile shear."""
    clip_factor: float = 2.0
    """Vectors longer than clip_factor x p95 are shortened to it (7.4.3)."""
    thickness: int = 2
    """Line width, px."""
    tip_length: float = 0.0
    """Arrow head as a fraction of the line length; 0 draws plain lines (as the thesis)."""
    colormap: str = "turbo"
    """OpenCV colormap for magnitude 0 .. clip_factor x p95 (turbo, jet, viridis, ...)."""

    def __post_init__(self) -> None:
        if not self.arrow_length_m > 0 or not self.clip_factor > 0:
            raise ContactkitError("annotate: arrow_length_m and clip_factor must be > 0")
        if self.thickness < 1:
            raise ContactkitError("annotate: thickness must be >= 1 px")

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "AnnotateConfig":
        return _from_mapping(cls, cfg, what="annotate config")


def scale_for(p95_px: float, config: AnnotateConfig) -> float:
    """α, metres per shear pixel: the p95 shear draws ``arrow_length_m`` long."""
    if not np.isfinite(p95_px) or p95_px <= 0:
        raise ContactkitError(f"annotate: the 95th-percentile shear must be > 0 px, got {p95_px}")
    return config.arrow_length_m / float(p95_px)


# ----------------------------------------------------------------------------- calibration


def _vec(value: Any, n: int, where: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise EpisodeError(f"episode.yaml: {where} must be {n} numbers") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise EpisodeError(f"episode.yaml: {where} must be {n} finite numbers, got {value!r}")
    return v


@dataclasses.dataclass(frozen=True)
class SensorCalibration:
    """One GelSight sensor's placement and gel geometry (SI, see the module docstring)."""

    side: str
    X_EG0: np.ndarray
    axis_E: np.ndarray
    gel_size_m: np.ndarray
    axes_G: np.ndarray  # (2, 3): image u and v directions in G
    image_size: tuple[int, int]  # (W, H) px

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any], side: str) -> "SensorCalibration":
        """From an episode's parsed ``episode.yaml`` (the store's ``episode`` attribute)."""
        where = f"calibration.gelsight.{side}"
        g = ((meta.get("calibration") or {}).get("gelsight") or {}).get(side)
        if g is None:
            raise EpisodeError(f"episode.yaml: {where} is missing (needed to place the shear grid)")
        missing = [k for k in ("X_EG", "axis_E", "gel_size_m", "image_axes_G") if k not in g]
        if missing:
            raise EpisodeError(f"episode.yaml: {where} lacks {', '.join(missing)} (docs/raw-format.md, "
                               "GelSight sensor calibration)")
        X = np.asarray(g["X_EG"], dtype=np.float64)
        axis = _vec(g["axis_E"], 3, f"{where}.axis_E")
        size = _vec(g["gel_size_m"], 2, f"{where}.gel_size_m")
        try:
            axes = np.asarray(g["image_axes_G"], dtype=np.float64)
        except (TypeError, ValueError):
            axes = np.zeros(0)
        if axes.shape != (2, 3) or not np.all(np.isfinite(axes)):
            raise EpisodeError(f"episode.yaml: {where}.image_axes_G must be two 3-vectors [[u], [v]]")
        if abs(np.linalg.norm(axis) - 1) > 1e-3 or np.any(np.abs(np.linalg.norm(axes, axis=1) - 1) > 1e-3):
            raise EpisodeError(f"episode.yaml: {where}.axis_E and image_axes_G must be unit vectors")
        if abs(axes[0] @ axes[1]) > 1e-3 or abs(axes[0, 2]) > 1e-3 or abs(axes[1, 2]) > 1e-3:
            raise EpisodeError(f"episode.yaml: {where}.image_axes_G must be orthogonal and in the gel plane (z_G = 0)")
        if np.any(size <= 0):
            raise EpisodeError(f"episode.yaml: {where}.gel_size_m must be positive")
        img = g.get("image_size", [320, 240])
        return cls(side=side, X_EG0=X, axis_E=axis, gel_size_m=size, axes_G=axes,
                   image_size=(int(img[0]), int(img[1])))

    def X_EG(self, width_m: float) -> np.ndarray:
        """Pose of the sensor G in E at gripper opening ``width_m`` (each finger moves half of it)."""
        X = self.X_EG0.copy()
        X[:3, 3] += 0.5 * float(width_m) * self.axis_E
        return X


def shear_segments_W(sensor: SensorCalibration, shear_px: np.ndarray, X_WE: np.ndarray, width_m: float,
                     alpha_m_per_px: float, clip_px: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start and end points of one sensor's arrows in W.

    Args:
        shear_px: (H_S, W_S, 2) pooled shear, px (u, v) of the tactile image.
        X_WE: (4, 4) end-effector pose; width_m: gripper opening, m.
        alpha_m_per_px: α of Eq. 7.6; clip_px: longest drawn vector, px (None: no clip).

    Returns:
        p_start_W (N, 3), p_end_W (N, 3) float64 metres, magnitude (N,) px after clipping; N = H_S·W_S.
    """
    shear_px = np.asarray(shear_px, dtype=np.float64)
    grid = shear_px.shape[:2]
    W, H = sensor.image_size
    c = grid_pixel_centres(sensor.image_size, grid).reshape(-1, 2)
    # Pixel centre (u, v) sits at ((u + 0.5) / W - 0.5) gel widths from the gel centre.
    x = ((c[:, 0] + 0.5) / W - 0.5) * sensor.gel_size_m[0]
    y = ((c[:, 1] + 0.5) / H - 0.5) * sensor.gel_size_m[1]
    p_G = x[:, None] * sensor.axes_G[0] + y[:, None] * sensor.axes_G[1]
    s = shear_px.reshape(-1, 2)
    mag = np.linalg.norm(s, axis=1)
    if clip_px is not None:
        k = np.minimum(1.0, clip_px / np.maximum(mag, 1e-12))
        s = s * k[:, None]
        mag = mag * k
    e_G = p_G + alpha_m_per_px * (s[:, :1] * sensor.axes_G[0] + s[:, 1:] * sensor.axes_G[1])
    X_WG = np.asarray(X_WE, dtype=np.float64) @ sensor.X_EG(width_m)
    R, t = X_WG[:3, :3], X_WG[:3, 3]
    return p_G @ R.T + t, e_G @ R.T + t, mag


# ----------------------------------------------------------------------------- cameras


@dataclasses.dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: K (3, 3), D (OpenCV order), image size, and where it sits."""

    name: str
    K: np.ndarray
    D: np.ndarray
    width: int
    height: int
    X_WC: np.ndarray | None = None  # fixed camera
    X_EC: np.ndarray | None = None  # camera riding on the end effector

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any], name: str) -> "CameraModel":
        cams = (meta.get("calibration") or {}).get("cameras") or {}
        if name not in cams:
            raise EpisodeError(f"episode.yaml: calibration.cameras.{name} is missing; cameras: {sorted(cams)}")
        c = cams[name]
        return cls(name=name, K=np.asarray(c["K"], np.float64), D=np.asarray(c.get("D", [0.0] * 5), np.float64),
                   width=int(c["width"]), height=int(c["height"]),
                   X_WC=None if "X_WC" not in c else np.asarray(c["X_WC"], np.float64),
                   X_EC=None if "X_EC" not in c else np.asarray(c["X_EC"], np.float64))

    def X_WC_at(self, X_WE: np.ndarray) -> np.ndarray:
        """Camera pose in W: fixed, or ``X_WE · X_EC`` for a wrist camera."""
        if self.X_WC is not None:
            return self.X_WC
        return np.asarray(X_WE, dtype=np.float64) @ self.X_EC


def project_points(camera: CameraModel, X_WC: np.ndarray, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) float64 of world points (N, 3) and a (N,) mask of points in front of the camera.

    OpenCV's model: ``X_CW`` moves points into the optical frame, then the
    distortion ``D`` and the intrinsics ``K`` (``cv2.projectPoints``).
    """
    import cv2

    p_W = np.asarray(p_W, dtype=np.float64).reshape(-1, 3)
    R_WC, p_WC = X_WC[:3, :3], X_WC[:3, 3]
    p_C = (p_W - p_WC) @ R_WC  # R_CW = R_WC^T
    front = p_C[:, 2] > 1e-6
    if len(p_C) == 0:
        return np.zeros((0, 2)), front
    uv, _ = cv2.projectPoints(p_C.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K, camera.D)
    return uv.reshape(-1, 2), front


def annotate_view(image: np.ndarray, camera: CameraModel, X_WE: np.ndarray, width_m: float,
                  shears: Mapping[str, np.ndarray], sensors: Mapping[str, SensorCalibration],
                  p95_px: float, config: AnnotateConfig | None = None) -> np.ndarray:
    """One camera's image with both sensors' shear drawn in (a new (H, W, 3) uint8 RGB array).

    Args:
        image: (H, W, 3) uint8 RGB from ``camera``.
        X_WE: (4, 4) end-effector pose at the image's time; width_m: gripper opening, m.
        shears: side -> (H_S, W_S, 2) pooled shear, px.
        sensors: side -> its calibration.
        p95_px: the task's 95th-percentile shear magnitude, px.
    """
    config = config or AnnotateConfig()
    image = np.array(image, dtype=np.uint8, copy=True)
    if image.shape[:2] != (camera.height, camera.width):
        raise EpisodeError(f"camera {camera.name}: image is {image.shape[1]}x{image.shape[0]}, calibration says "
                           f"{camera.width}x{camera.height}")
    alpha = scale_for(p95_px, config)
    clip = config.clip_factor * p95_px
    X_WC = camera.X_WC_at(X_WE)
    for side in sorted(shears):
        p0, p1, mag = shear_segments_W(sensors[side], shears[side], X_WE, width_m, alpha, clip)
        uv0, f0 = project_points(camera, X_WC, p0)
        uv1, f1 = project_points(camera, X_WC, p1)
        ok = f0 & f1
        draw_segments(image, uv0[ok], uv1[ok], magnitude_colours(mag[ok], clip, config.colormap),
                      config.thickness, config.tip_length)
    return image


def annotate_views(images: Mapping[str, np.ndarray], meta: Mapping[str, Any], X_WE: np.ndarray, width_m: float,
                   shears: Mapping[str, np.ndarray], p95_px: float,
                   config: AnnotateConfig | None = None) -> dict[str, np.ndarray]:
    """Annotate every camera in ``images`` (name -> image) from an episode's calibration ``meta``."""
    sensors = {side: SensorCalibration.from_meta(meta, side) for side in shears}
    return {name: annotate_view(img, CameraModel.from_meta(meta, name), X_WE, width_m, shears, sensors,
                                p95_px, config)
            for name, img in images.items()}
