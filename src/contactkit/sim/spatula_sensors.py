"""Simulated vision sensors of the spatula scene (thesis chapter III, 3.3.3 and 3.4.1).

Two fixed sensors look at the table and the deformed tool:

- a low-resolution RealSense-D435-like depth camera ("scene"): an organised
  cloud of a few thousand points in its optical frame C, depth noise growing
  with the square of the depth, random and grazing-angle dropouts as NaN
  (the model's point-cloud input v_0);
- a Photoneo-PhoXi-like structured-light scanner: a high-resolution window
  (~20k points) of its organised cloud around the blade tip, sub-millimetre
  noise, NaN dropouts, in its frame S (the source of the contact-line labels
  of 3.3.3). The window follows the tool so that files stay small; a real
  PhoXi export holds the whole field of view and the labeler clips it.

Both ray-cast the same triangle scene with open3d's ``RaycastingScene``: the
table rectangle (z = 0), the deformed blade (both faces and the rim, from
:func:`contactkit.sim.spatula_physics.blade_points_M`), the handle and the
F/T sensor as boxes. Camera frames are optical: z forward, x right, y down.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from contactkit.errors import ContactkitError, require
from contactkit.geometry.transforms import make_pose, pose_inverse
from contactkit.sim.spatula_physics import ContactState, ToolSpec, blade_points_M

__all__ = [
    "look_at",
    "DepthCamera",
    "Scanner",
    "scene_triangles",
    "cast_rays",
    "default_scene_camera",
    "default_scanner",
]


def look_at(eye_W, target_W) -> np.ndarray:
    """X_WC of an optical frame at eye_W looking at target_W (z forward, y down in the image).

    eye_W, target_W: (3,) m in W. W's z must not be parallel to the view direction.
    """
    eye = np.asarray(eye_W, dtype=np.float64)
    z = np.asarray(target_W, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        raise ContactkitError("look_at: view direction is vertical; tilt the sensor a little")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye)


def _intrinsics(width: int, height: int, f_px: float) -> np.ndarray:
    return np.array([[f_px, 0.0, (width - 1) / 2.0], [0.0, f_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _pixel_rays(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 3) unit ray directions in C through pixels (u, v) of a pinhole K."""
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=np.float64)], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@dataclass(frozen=True)
class DepthCamera:
    """A fixed depth camera with RealSense-like noise (D435 at 0.5–1.5 m)."""

    name: str
    width: int
    height: int
    K: np.ndarray  # (3, 3) pinhole intrinsics, pixels
    X_WC: np.ndarray  # (4, 4) optical frame in W
    sigma0: float = 0.0005  # depth noise floor, m
    sigma_quadratic: float = 0.0035  # σ_z = sigma0 + sigma_quadratic·z², 1/m (stereo RMS error)
    dropout: float = 0.03  # fraction of random missing returns
    grazing_cos: float = 0.15  # no return where |cos(incidence)| is below this

    def calibration(self) -> dict:
        """The ``calibration.cameras.<name>`` entry of episode.yaml."""
        return {"K": self.K.tolist(), "D": [0.0] * 5, "width": self.width, "height": self.height,
                "X_WC": np.asarray(self.X_WC).tolist()}

    def render(self, triangles, rng: np.random.Generator) -> np.ndarray:
        """Organised noisy cloud (height·width, 3) float32, metres, frame C; NaN = no return.

        triangles: (V_W, F) from :func:`scene_triangles`.
        """
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        d_C = _pixel_rays(self.K, u.ravel().astype(np.float64), v.ravel().astype(np.float64))
        t, cos_inc = _cast_in_frame(triangles, self.X_WC, d_C)
        missed = ~np.isfinite(t)
        t = np.where(missed, 1.0, t)
        z = t * d_C[:, 2]
        sigma = self.sigma0 + self.sigma_quadratic * z * z
        z_noisy = z + sigma * rng.standard_normal(z.shape)
        lost = (rng.random(z.shape) < self.dropout) | (np.abs(cos_inc) < self.grazing_cos) | missed
        p = d_C * (t * z_noisy / z)[:, None]
        p[lost] = np.nan
        return p.astype(np.float32)


@dataclass(frozen=True)
class Scanner:
    """A fixed PhoXi-like scanner: organised cloud, a window of it around the tool."""

    width: int
    height: int
    K: np.ndarray  # (3, 3) intrinsics of the full (decimated) sensor, pixels
    X_WS: np.ndarray  # (4, 4) scanner frame in W
    window: int = 150  # side of the square pixel window exported around the tool
    sigma: float = 0.00015  # noise along the ray, m (PhoXi M: ~0.1–0.2 mm)
    dropout: float = 0.01
    grazing_cos: float = 0.08

    def calibration(self) -> dict:
        """The ``calibration.scanner`` entry of episode.yaml (files in mm)."""
        return {"X_WS": np.asarray(self.X_WS).tolist(), "units": "mm"}

    def render(self, triangles, center_W: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Organised window (window², 3) float32, metres, frame S, centred on center_W; NaN = none."""
        c_S = pose_inverse(self.X_WS) @ np.append(np.asarray(center_W, np.float64), 1.0)
        if c_S[2] <= 0:
            raise ContactkitError("scanner: the tool is behind the scanner; check X_WS")
        uc = self.K[0, 0] * c_S[0] / c_S[2] + self.K[0, 2]
        vc = self.K[1, 1] * c_S[1] / c_S[2] + self.K[1, 2]
        half = self.window // 2
        u0 = int(np.clip(round(uc) - half, 0, self.width - self.window))
        v0 = int(np.clip(round(vc) - half, 0, self.height - self.window))
        v, u = np.mgrid[v0 : v0 + self.window, u0 : u0 + self.window]
        d_S = _pixel_rays(self.K, u.ravel().astype(np.float64), v.ravel().astype(np.float64))
        t, cos_inc = _cast_in_frame(triangles, self.X_WS, d_S)
        missed = ~np.isfinite(t)
        t = np.where(missed, 1.0, t)
        t_noisy = t + self.sigma * rng.standard_normal(t.shape)
        lost = (rng.random(t.shape) < self.dropout) | (np.abs(cos_inc) < self.grazing_cos) | missed
        p = d_S * t_noisy[:, None]
        p[lost] = np.nan
        return p.astype(np.float32)


def default_scene_camera() -> DepthCamera:
    """The fixed scene camera: 96x72 (about 7k rays), ~0.9 m from the workspace, oblique."""
    return DepthCamera(
        name="scene",
        width=96,
        height=72,
        K=_intrinsics(96, 72, 90.0),
        X_WC=look_at([1.05, 0.40, 0.55], [0.52, 0.0, 0.04]),
    )


def default_scanner() -> Scanner:
    """The fixed scanner above and in front of the workspace (about 1 m away)."""
    return Scanner(
        width=1032,
        height=772,
        K=_intrinsics(1032, 772, 1100.0),
        X_WS=look_at([0.80, 0.02, 0.95], [0.54, 0.0, 0.0]),
    )


# -- triangle scene -------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _blade_topology(nx: int, ny: int) -> np.ndarray:
    """Triangles of a blade with nx·ny vertices per face (top face first, then bottom)."""
    idx = np.arange(nx * ny).reshape(nx, ny)
    off = nx * ny

    def quads(a, b, c, d):  # a-b-c-d counter-clockwise
        return np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)

    top = quads(idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel())
    bottom = top[:, ::-1] + off
    # Rim: walk the boundary of the grid and join top and bottom.
    ring = np.concatenate([idx[:, 0], idx[-1, 1:], idx[-2::-1, -1], idx[0, -2:0:-1]])
    nxt = np.roll(ring, -1)
    rim = quads(ring, nxt, nxt + off, ring + off)
    return np.concatenate([top, bottom, rim]).astype(np.uint32)


def _box(X_WB: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    V = (s * half) @ X_WB[:3, :3].T + X_WB[:3, 3]
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.uint32)
    return V, F


def blade_surface_W(tool: ToolSpec, state: ContactState, nx: int = 17, ny: int = 7) -> np.ndarray:
    """(2·nx·ny, 3) vertices of the deformed blade in W, top face then bottom face."""
    x = np.linspace(0.0, tool.length, nx)[:, None]
    y = np.linspace(-tool.width / 2, tool.width / 2, ny)[None, :]
    faces = [blade_points_M(tool, state.deflection, state.twist, x, y, s * tool.thickness / 2) for s in (1, -1)]
    p_M = np.concatenate([f.reshape(-1, 3) for f in faces])
    return p_M @ state.X_WM[:3, :3].T + state.X_WM[:3, 3]


def scene_triangles(tool: ToolSpec, state: ContactState, table_size=(1.2, 1.2), table_center=(0.6, 0.0)):
    """Triangle soup of the scene for ray casting: (V (N, 3) float32 m in W, F (M, 3) uint32)."""
    nx, ny = 17, 7
    parts_V = [blade_surface_W(tool, state, nx, ny)]
    parts_F = [_blade_topology(nx, ny)]
    hx, hy = table_size[0] / 2, table_size[1] / 2
    cx, cy = table_center
    parts_V.append(np.array([[cx - hx, cy - hy, 0], [cx + hx, cy - hy, 0], [cx + hx, cy + hy, 0], [cx - hx, cy + hy, 0]]))
    parts_F.append(np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32))
    X_WE = state.X_WE
    ox, oy = tool.mount_offset
    ft_len = 0.035
    handle_len = tool.handle_length - ft_len
    for center_E, half in (
        (np.array([0.0, 0.0, ft_len / 2]), np.array([0.035, 0.035, ft_len / 2])),  # F/T sensor
        (np.array([ox, oy, ft_len + handle_len / 2]), np.array([0.01, 0.01, handle_len / 2])),  # handle
    ):
        V, F = _box(X_WE @ make_pose(None, center_E), half)
        parts_V.append(V)
        parts_F.append(F)
    offsets = np.cumsum([0] + [len(v) for v in parts_V[:-1]])
    V = np.concatenate(parts_V).astype(np.float32)
    F = np.concatenate([f + o for f, o in zip(parts_F, offsets)]).astype(np.uint32)
    return V, F


def cast_rays(triangles, origins_W: np.ndarray, dirs_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray cast with open3d: (t_hit (N,) m or inf, unit normals (N, 3) in W, NaN where missed)."""
    o3d = require("open3d", "sim")
    V, F = triangles
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(V, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(F, np.uint32)))
    rays = np.concatenate([np.broadcast_to(origins_W, dirs_W.shape), dirs_W], axis=1).astype(np.float32)
    out = scene.cast_rays(o3d.core.Tensor(rays))
    t = out["t_hit"].numpy().astype(np.float64)
    n = out["primitive_normals"].numpy().astype(np.float64)
    n[~np.isfinite(t)] = np.nan
    return t, n


def _cast_in_frame(triangles, X_WC: np.ndarray, d_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cast rays given in a sensor frame; returns (t (N,) m, cos of incidence (N,))."""
    d_W = d_C @ X_WC[:3, :3].T
    t, n_W = cast_rays(triangles, X_WC[:3, 3], d_W)
    cos_inc = np.einsum("ij,ij->i", n_W, d_W)
    cos_inc[~np.isfinite(t)] = 0.0
    return t, cos_inc
