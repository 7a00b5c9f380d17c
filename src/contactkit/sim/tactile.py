"""The simulated tactile grasp-and-poke lab of thesis chapter VI (docs/tactile.md).

``contactkit sim tactile --out RAW --episodes N --task depth|displace|poke|all --objects train|test|all
--seed S`` runs the job ``tactile_generate`` (stage ``generate_tactile`` in
:mod:`contactkit.sim.fem_stages`), which calls :func:`write_tactile_episode` once per episode. Each
episode is a ``kind: robot`` raw episode (docs/raw-format.md): GelSight frames of both fingers, the
robot and gripper streams, the environment F/T, one scene cloud, the object and environment meshes
and their poses, and the ground truth in ``truth/``.

The physics (docs/tactile.md, "Physics"): an elastic grasp (a 6x6 linear compliance about the grasp
centre P, randomised per grasp), a single sticking point contact with the environment solved
quasi-statically, and the gel indentation taken as the geometric penetration of the object into each
gel plane (open3d's ray caster). The tactile image is that depth, smoothed, shaded by three coloured
lights, over the marker texture of :mod:`contactkit.sim.gelsight_render` warped by δ's in-plane motion.
Same (seed, index), same episode.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from contactkit.config import from_mapping
from contactkit.errors import ContactkitError, EpisodeError, require
from contactkit.geometry.transforms import (
    axis_angle_to_matrix,
    make_pose,
    matrix_to_axis_angle,
    pose_inverse,
    transform_points,
    transform_vectors,
    transform_wrench,
)

__all__ = [
    "TactileConfig",
    "TASKS",
    "OBJECT_SETS",
    "OBJECTS",
    "ENVIRONMENT",
    "X_EP",
    "X_WN",
    "X_WA",
    "ENV_BIAS",
    "build_object",
    "build_environment",
    "tactile_episode_id",
    "episode_plan",
    "object_names",
    "write_tactile_episode",
    "generate_tactile",
    "gel_poses_P",
    "gel_pixel_points_G",
    "penetration_depth",
    "solve_sticking_contact",
]

TASKS = ("depth", "displace", "poke")
#: object name -> set (train: thesis line 1051; test: Table 6.1's held-out objects)
OBJECT_SETS = {"cylinder": "train", "rectangle": "train", "quarter_cylinder": "train",
               "slanted_rectangle": "test", "wrench": "test", "screwdriver": "test"}
OBJECTS = tuple(OBJECT_SETS)
ENVIRONMENT = "step_plate"
T0_NS = 1_700_000_000_000_000_000
DT_NS = 100_000_000  # quasi-static dwells 0.1 s apart
FINGERTIP_Z_E = 0.105
#: The grasp frame P in E: the midpoint of the two gel centres, E's axes (any opening).
X_EP = make_pose(None, [0.0, 0.0, FINGERTIP_Z_E])
X_WN = make_pose(None, [0.50, 0.05, 0.02])   # the plate's top-face centre
X_WA = make_pose(None, [0.50, 0.05, 0.0])    # the environment F/T under it
ENV_BIAS = np.array([0.3, -0.2, 1.5, 0.01, -0.02, 0.005])
OPEN_WIDTH = 0.085
RAY_BACK = 0.005  # rays start this far behind the gel plane
CONTACT_THRESHOLD = 1e-5
MU = 0.8


@dataclasses.dataclass(frozen=True)
class TactileConfig:
    """Settings of a tactile generation (docs/tactile.md)."""

    task: str = "all"
    """depth | displace | poke | all (episode i gets TASKS[i % 3])."""
    objects: str = "all"
    """train | test | all, or a comma list of object names (``cylinder,wrench``): the set episode i draws
    its object from (uniformly; a single name gives that object in every episode)."""
    image_size: tuple[int, int] = (320, 240)
    """(W, H) of the tactile frames, px."""
    camera_size: tuple[int, int] = (160, 120)
    """(W, H) of the scene depth camera's organised cloud, px."""
    grasps: int = 4
    """depth: grasps per episode."""
    deltas: int = 6
    """displace: end-effector deltas per episode."""
    frames_per_poke: int = 2
    """poke: frames in contact per poke (growing depth)."""
    poke_depth_m: float = 0.0025
    """poke: how far past the first touch the gripper moves, m."""
    squeeze_m: tuple[float, float] = (0.0004, 0.0012)
    """Penetration of the deeper gel at a grasp, drawn uniformly, m."""
    compliance_jitter: float = 0.2
    """Each grasp stiffness is scaled by U(1 - j, 1 + j) (thesis 6.2's elastic grasp: ±20 %)."""
    smooth_sigma_m: float = 0.0003
    """Gaussian smoothing of the penetration for the image (the elastomer), m."""
    noise_std: float = 2.0
    """Tactile sensor noise, grey levels."""

    @classmethod
    def from_mapping(cls, cfg) -> "TactileConfig":
        out = from_mapping(cls, cfg, what="tactile config", tuples=True)
        out.validate()
        return out

    def validate(self) -> None:
        """ContactkitError (one line) for a setting the simulator cannot run."""
        if self.task not in (*TASKS, "all"):
            raise ContactkitError(f"tactile config task {self.task!r}: expected one of {', '.join(TASKS)} or all")
        object_names(self.objects)  # one line naming the known sets and objects
        for key in ("image_size", "camera_size"):
            v = getattr(self, key)
            if len(v) != 2 or not all(isinstance(x, int) and not isinstance(x, bool) for x in v) \
                    or not (16 <= v[0] <= 1280 and 12 <= v[1] <= 960):
                raise ContactkitError(f"tactile config {key} must be [W, H] integers in [16, 1280] x [12, 960], got {v!r}")
        for key in ("grasps", "deltas", "frames_per_poke"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 100:
                raise ContactkitError(f"tactile config {key} must be an integer in [1, 100], got {v!r}")
        if not 0.0 < self.poke_depth_m <= 0.01:
            raise ContactkitError(f"tactile config poke_depth_m must lie in (0, 0.01] m, got {self.poke_depth_m!r}")
        lo, hi = (tuple(self.squeeze_m) + (None, None))[:2]
        if lo is None or hi is None or not 0.0 < lo <= hi <= 0.003:
            raise ContactkitError(f"tactile config squeeze_m must be [lo, hi] with 0 < lo <= hi <= 0.003 m, "
                                  f"got {self.squeeze_m!r}")
        if not 0.0 <= self.compliance_jitter < 1.0:
            raise ContactkitError(f"tactile config compliance_jitter must lie in [0, 1), got {self.compliance_jitter!r}")
        if not 0.0 <= self.smooth_sigma_m <= 0.002 or not 0.0 <= self.noise_std <= 50:
            raise ContactkitError("tactile config smooth_sigma_m must lie in [0, 0.002] m and noise_std in [0, 50]")


# ----------------------------------------------------------------------------- meshes


def _ear_clip(poly: np.ndarray) -> np.ndarray:
    """Triangles (T, 3) of a simple counter-clockwise polygon (n, 2), by ear clipping."""
    idx = list(range(len(poly)))
    tris = []

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    while len(idx) > 3:
        for k in range(len(idx)):
            i, j, m = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = poly[i], poly[j], poly[m]
            if cross(a, b, c) <= 1e-15:
                continue  # reflex or flat corner
            inside = False
            for n in idx:
                if n in (i, j, m):
                    continue
                p = poly[n]
                if cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0:
                    inside = True
                    break
            if not inside:
                tris.append((i, j, m))
                idx.pop(k)
                break
        else:
            raise ContactkitError("ear clipping failed: the polygon is not simple and counter-clockwise")
    tris.append(tuple(idx))
    return np.asarray(tris, np.int64)


def _prism(poly: np.ndarray, half: float, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A closed prism: the CCW polygon (n, 2) in the (a, b) plane extruded over c ∈ [-half, half].

    axes: (3, 3) columns = the O-frame directions of a, b, c (a right-handed frame). Returns vertices
    (2n, 3) and outward-wound faces.
    """
    poly = np.asarray(poly, np.float64)
    n = len(poly)
    if np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]) <= 0:
        poly = poly[::-1]
    abc = np.concatenate([np.c_[poly, np.full(n, -half)], np.c_[poly, np.full(n, half)]])
    cap = _ear_clip(poly)
    faces = [cap[:, ::-1], cap + n]
    i = np.arange(n)
    j = (i + 1) % n
    faces += [np.c_[i, j, j + n], np.c_[i, j + n, i + n]]
    return abc @ np.asarray(axes, np.float64).T, np.concatenate(faces)


_XZ = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]).T  # a = x, b = z, c = -y


def _centred(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(v, np.float64)
    return v - (v.min(axis=0) + v.max(axis=0)) / 2, np.asarray(f, np.int64)


def build_object(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) m in O and outward faces (F, 3) of one of :data:`OBJECTS` (sizes: docs/tactile.md)."""
    import trimesh

    if name == "cylinder":
        m = trimesh.creation.cylinder(radius=0.015, height=0.08, sections=48)
        return _centred(m.vertices, m.faces)
    if name == "rectangle":
        m = trimesh.creation.box([0.03, 0.02, 0.08])
        return _centred(m.vertices, m.faces)
    if name == "quarter_cylinder":
        r = 0.032
        a = np.linspace(0, np.pi / 2, 17)
        poly = np.r_[[[0.0, 0.0]], np.c_[r * np.cos(a), r * np.sin(a)]]
        return _centred(*_prism(poly, 0.04, np.eye(3)))
    if name == "slanted_rectangle":
        drop = 0.03 * np.tan(np.radians(30))
        poly = np.array([[-0.015, -0.04], [0.015, -0.04 + drop], [0.015, 0.04], [-0.015, 0.04]])
        return _centred(*_prism(poly, 0.01, _XZ))
    if name == "wrench":
        # Handle 14 wide from z = -0.02 to the top; a 36-wide head at the bottom with a 13 mm open jaw.
        poly = np.array([[-0.007, 0.06], [-0.007, -0.02], [-0.018, -0.03], [-0.018, -0.06], [-0.0065, -0.06],
                         [-0.0065, -0.042], [0.0065, -0.042], [0.0065, -0.06], [0.018, -0.06], [0.018, -0.03],
                         [0.007, -0.02], [0.007, 0.06]])
        return _centred(*_prism(poly, 0.004, _XZ))
    if name == "screwdriver":
        prof = np.array([[0.0, -0.06], [0.001, -0.06], [0.003, -0.057], [0.003, 0.0], [0.011, 0.0],
                         [0.013, 0.004], [0.013, 0.056], [0.011, 0.06], [0.0, 0.06]])
        m = trimesh.creation.revolve(prof, sections=32)
        return _centred(m.vertices, m.faces)
    raise ContactkitError(f"object {name!r}: expected one of {', '.join(OBJECTS)}")


def build_environment() -> tuple[np.ndarray, np.ndarray]:
    """The step plate in N (origin at the plate's top-face centre, z up): 240 x 160 x 10 mm, a 30 mm step."""
    poly = np.array([[-0.12, -0.01], [0.12, -0.01], [0.12, 0.03], [0.04, 0.03], [0.04, 0.0], [-0.12, 0.0]])
    return _prism(poly, 0.08, _XZ)


#: object -> (grasp height range along z_O (m), roll range about z_O (rad)); docs/tactile.md's table
_GRASP = {"cylinder": ((0.005, 0.025), np.pi), "rectangle": ((0.005, 0.025), 0.35),
          "quarter_cylinder": ((0.005, 0.025), 0.2), "slanted_rectangle": ((0.005, 0.025), 0.35),
          "wrench": ((0.01, 0.04), 0.2), "screwdriver": ((0.02, 0.04), np.pi)}


# ----------------------------------------------------------------------------- sensors and geometry


def _calibration(cfg: TactileConfig) -> dict:
    from contactkit.sim.gelsight import scene_calibration

    cal = scene_calibration(tuple(cfg.camera_size))
    del cal["cameras"]["wrist"]  # the thesis lab has one external camera (6.4.1)
    for side in ("left", "right"):
        cal["gelsight"][side]["image_size"] = list(cfg.image_size)
    cal["ft"] = {"X_EF": np.eye(4).tolist(), "bias": [0.0] * 6}
    cal["ft_env"] = {"X_WA": X_WA.tolist(), "bias": ENV_BIAS.tolist()}
    return cal


def gel_poses_P(cal: dict, width: float) -> dict[str, np.ndarray]:
    """X_PG of both gels at opening ``width`` (docs/raw-format.md: ``p_EG(w) = p_EG(0) + w/2 axis_E``)."""
    out = {}
    for side in ("left", "right"):
        g = cal["gelsight"][side]
        X_EG = np.array(g["X_EG"], np.float64)
        X_EG[:3, 3] += width / 2 * np.asarray(g["axis_E"], np.float64)
        out[side] = pose_inverse(X_EP) @ X_EG
    return out


def gel_pixel_points_G(gcal: dict) -> np.ndarray:
    """(H, W, 3) the pixel centres on the gel surface in G (docs/raw-format.md's pixel formula)."""
    W, H = gcal["image_size"]
    gw, gh = gcal["gel_size_m"]
    u_G, v_G = (np.asarray(a, np.float64) for a in gcal["image_axes_G"])
    su = ((np.arange(W) + 0.5) / W - 0.5) * gw
    sv = ((np.arange(H) + 0.5) / H - 0.5) * gh
    return su[None, :, None] * u_G + sv[:, None, None] * v_G


class _Caster:
    """open3d ray casting against one closed mesh in its frame."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        o3d = require("open3d", "sim")
        self.o3d = o3d
        self.vertices, self.faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                                 o3d.core.Tensor(np.asarray(faces, np.uint32)))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) hit distance (inf: miss) and (N, 3) unit normals of the hit triangles."""
        rays = np.concatenate([origins.reshape(-1, 3), dirs.reshape(-1, 3)], axis=1).astype(np.float32)
        out = self.scene.cast_rays(self.o3d.core.Tensor(np.ascontiguousarray(rays)))
        return out["t_hit"].numpy().astype(np.float64), out["primitive_normals"].numpy().astype(np.float64)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        q = self.o3d.core.Tensor(np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3)))
        return self.scene.compute_signed_distance(q, nsamples=3).numpy().astype(np.float64)


def _grid_points(X_AG: np.ndarray, pix_G: np.ndarray, z: float = 0.0) -> np.ndarray:
    """(H*W, 3) the gel pixel points ``pix_G`` (+ z along z_G) in A. The grid is affine in (u, v), so this
    is two outer sums rather than a product per point."""
    H, W = pix_G.shape[:2]
    o = X_AG[:3, :3] @ pix_G[0, 0] + X_AG[:3, 3] + z * X_AG[:3, 2]
    du = X_AG[:3, :3] @ (pix_G[0, 1] - pix_G[0, 0]) if W > 1 else np.zeros(3)
    dv = X_AG[:3, :3] @ (pix_G[1, 0] - pix_G[0, 0]) if H > 1 else np.zeros(3)
    pts = o + np.arange(W)[None, :, None] * du + np.arange(H)[:, None, None] * dv
    return pts.reshape(-1, 3)


def penetration_depth(caster: _Caster, X_PO: np.ndarray, X_PG: np.ndarray, pix_G: np.ndarray) -> np.ndarray:
    """(H, W) float64 m: how far the object (pose X_PO in P) lies behind the gel plane (X_PG), per pixel.

    A ray from ``RAY_BACK`` behind each pixel along z_G meets the object's surface at z_G = t - RAY_BACK;
    the penetration is ``max(0, -z_G)``, 0 where the ray misses. In images of ``SLAB_MIN_PIXELS``
    or more, rays are cast only at the pixels where a triangle reaches into that slab behind the
    gel (:func:`_slab_pixels`); every other ray's first hit lies in front of the gel plane or
    nowhere, so its penetration is 0 anyway.
    """
    H, W = pix_G.shape[:2]
    X_OG = pose_inverse(X_PO) @ X_PG
    if H * W < SLAB_MIN_PIXELS:  # a small image: casting every ray costs less than finding the pixels
        origins = _grid_points(X_OG, pix_G, -RAY_BACK)
        t, _ = caster.cast(origins, np.broadcast_to(X_OG[:3, 2], origins.shape))
        return np.where(np.isfinite(t), np.maximum(0.0, RAY_BACK - t), 0.0).reshape(H, W)
    depth = np.zeros((H, W))
    rows, cols = _slab_pixels(caster, X_PO, X_PG, pix_G)
    if not len(rows):
        return depth
    o = X_OG[:3, :3] @ pix_G[0, 0] + X_OG[:3, 3] - RAY_BACK * X_OG[:3, 2]  # as _grid_points, at those pixels
    du = X_OG[:3, :3] @ (pix_G[0, 1] - pix_G[0, 0]) if W > 1 else np.zeros(3)
    dv = X_OG[:3, :3] @ (pix_G[1, 0] - pix_G[0, 0]) if H > 1 else np.zeros(3)
    origins = (o[:, None] + du[:, None] * cols + dv[:, None] * rows).T
    t, _ = caster.cast(origins, np.broadcast_to(X_OG[:3, 2], origins.shape))
    depth[rows, cols] = np.where(np.isfinite(t), np.maximum(0.0, RAY_BACK - t), 0.0)
    return depth


SLAB_MARGIN = 1e-6  # m: triangles this close to the slab count as in it (float32 ray hits)
SLAB_MIN_PIXELS = 40_000  # images at least this large cast rays only at the slab's pixels


def _slab_pixels(caster: _Caster, X_PO: np.ndarray, X_PG: np.ndarray, pix_G: np.ndarray):
    """(rows, cols) of the pixels whose rays can hit the object within ``RAY_BACK`` behind the gel plane.

    In the gel's pixel coordinates (column, row, distance along z_G past the plane), a ray meets
    the surface at t - RAY_BACK in [-RAY_BACK, 0] only on the part of a triangle inside that slab:
    the pixels are the union of the (column, row) bounding boxes, 1 px wider, of the triangles
    clipped to the slab.
    """
    H, W = pix_G.shape[:2]
    none = (np.zeros(0, np.intp), np.zeros(0, np.intp))
    o = pix_G[0, 0]
    du = pix_G[0, 1] - o if W > 1 else np.zeros(3)
    dv = pix_G[1, 0] - o if H > 1 else np.zeros(3)
    A = np.stack([du, dv, [0.0, 0.0, 1.0]], axis=1)  # (column, row, along z_G) -> G, about pixel (0, 0)
    if abs(np.linalg.det(A)) < 1e-30:
        return tuple(np.indices((H, W)).reshape(2, -1))
    X_GO = pose_inverse(X_PG) @ X_PO
    crs = (caster.vertices @ X_GO[:3, :3].T + (X_GO[:3, 3] - o)) @ np.linalg.inv(A).T
    tri = crs[caster.faces]  # (F, 3 corners, 3)
    z_lo, z_hi = -RAY_BACK - SLAB_MARGIN, SLAB_MARGIN
    z = tri[:, :, 2]
    tri = tri[(z.min(axis=1) <= z_hi) & (z.max(axis=1) >= z_lo)]
    if not len(tri):
        return none
    # Each triangle clipped to the slab: its corners inside it and its edges' crossings of the slab's
    # faces (NaN where a candidate does not exist), then the bounding box per triangle.
    z = tri[:, :, 2]
    cand = [np.where(((z >= z_lo) & (z <= z_hi))[:, :, None], tri[:, :, :2], np.nan)]
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a, b = tri[:, i], tri[:, j]
        for h in (z_lo, z_hi):
            cross = (a[:, 2] - h) * (b[:, 2] - h) < 0
            lam = np.where(cross, (h - a[:, 2]) / np.where(cross, b[:, 2] - a[:, 2], 1.0), np.nan)
            cand.append((a[:, :2] + lam[:, None] * (b[:, :2] - a[:, :2]))[:, None])
    cand = np.concatenate(cand, axis=1)  # (F', 9, 2)
    lo = np.floor(np.nanmin(cand, axis=1)).astype(np.intp) - 1
    hi = np.ceil(np.nanmax(cand, axis=1)).astype(np.intp) + 2
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [W, H])
    box = (lo < hi).all(axis=1)
    (c0, r0), (c1, r1) = lo[box].T, hi[box].T
    # The union of the boxes: +1/-1 at their corners, summed along both axes, is > 0 inside one.
    cover = np.zeros((H + 1, W + 1), np.int32)
    for rows, cols, sign in ((r0, c0, 1), (r0, c1, -1), (r1, c0, -1), (r1, c1, 1)):
        np.add.at(cover, (rows, cols), sign)
    return np.nonzero(cover.cumsum(axis=0).cumsum(axis=1)[:H, :W] > 0)


def _gap(caster: _Caster, X_PO: np.ndarray, X_PG: np.ndarray, pix_G: np.ndarray) -> float:
    """The smallest distance from the gel plane to the object along z_G (negative: penetration); inf: unseen."""
    X_OG = pose_inverse(X_PO) @ X_PG
    origins = transform_points(X_OG, pix_G.reshape(-1, 3)[::7] - [0.0, 0.0, 0.05])
    t, _ = caster.cast(origins, np.broadcast_to(X_OG[:3, 2], origins.shape))
    return float(np.min(t) - 0.05) if np.isfinite(t).any() else np.inf


def _twist_to_pose(xi: np.ndarray) -> np.ndarray:
    """[v (3), ω (3)] -> make_pose(exp(ω), v)."""
    return make_pose(axis_angle_to_matrix(xi[3:]), xi[:3])


def _delta6(delta_T: np.ndarray) -> np.ndarray:
    """δ as [ω, v]: axis-angle (rad) then translation (m) (docs/tactile.md)."""
    return np.r_[matrix_to_axis_angle(delta_T[:3, :3]), delta_T[:3, 3]]


def _nominal_stiffness() -> np.ndarray:
    """Stiffnesses [k_x, k_y, k_z (N/m), k_rx, k_ry, k_rz (N·m/rad)] of the grasp in P (docs/tactile.md)."""
    return np.array([2000.0, 8000.0, 2000.0, 5.0, 2.0, 5.0])


def solve_sticking_contact(g: np.ndarray, o_r: np.ndarray, C: np.ndarray, c_O: np.ndarray, c_W: np.ndarray,
                           tol: float = 1e-12, iterations: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The quasi-static sticking point contact: the force f (W) at ``c_W`` that moves the object point
    ``c_O`` onto ``c_W``.

    g: X_WP; o_r: X_PO at rest; C: the 6x6 compliance ([v; ω] = C [f; τ], in P). Solves
    ``g δ(C w(f)) o_r c_O = c_W`` with ``w(f) = [f_P; c_P × f_P]`` by Newton (a finite-difference
    Jacobian). Returns f (3, W), w (6, P) and δ (4x4). Raises EpisodeError when it does not converge.
    """
    c_P = transform_points(pose_inverse(g), c_W)
    R_PW = g[:3, :3].T

    def wrench(f_W):
        f_P = R_PW @ f_W
        return np.r_[f_P, np.cross(c_P, f_P)]

    def residual(f_W):
        delta = _twist_to_pose(C @ wrench(f_W))
        return transform_points(g @ delta @ o_r, c_O) - c_W

    f = np.zeros(3)
    r = residual(f)
    for _ in range(iterations):
        if np.linalg.norm(r) < tol:
            break
        h = 1e-4
        J = np.stack([(residual(f + h * e) - residual(f - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
        f = f - np.linalg.solve(J, r)
        r = residual(f)
    if np.linalg.norm(r) >= 1e-10:
        raise EpisodeError(f"sticking contact did not converge (residual {np.linalg.norm(r):.3g} m)")
    w = wrench(f)
    return f, w, _twist_to_pose(C @ w)


# ----------------------------------------------------------------------------- rendering


_LIGHT_AZ = np.radians([90.0, 210.0, 330.0])
_LIGHT_EL = np.radians(30.0)
_LIGHTS = np.stack([np.cos(_LIGHT_EL) * np.cos(_LIGHT_AZ), np.cos(_LIGHT_EL) * np.sin(_LIGHT_AZ),
                    np.full(3, np.sin(_LIGHT_EL))], axis=1)  # (3 lights = R, G, B, 3) in (u, v, out)


def _render(texture, depth: np.ndarray, disp_px: np.ndarray, px_m: tuple[float, float], sigma_px: float,
            rng: np.random.Generator, noise_std: float) -> np.ndarray:
    """One (H, W, 3) uint8 tactile frame: smoothed depth -> normals -> 3-light shading over warped markers."""
    import cv2

    H, W = depth.shape
    d = depth.astype(np.float32)
    if sigma_px > 0:
        d = cv2.GaussianBlur(d, (0, 0), sigma_px)
    gu = np.gradient(d, axis=1) / px_m[0]
    gv = np.gradient(d, axis=0) / px_m[1]
    # n = (gu, gv, 1) / ‖·‖ (the gel surface is pushed in by d); n·l - n0·l per light, on (H, W)
    # planes in float32 (a per-pixel (3,)-vector layout costs numpy several times more).
    inv = gu * gu
    inv += gv * gv
    inv += 1.0
    np.sqrt(inv, out=inv)
    np.divide(1.0, inv, out=inv)
    light = texture.light
    k = texture.k
    u, v = _pixel_axes(W, H)
    mx = ((u - disp_px[..., 0] + 0.5) * k - 0.5).astype(np.float32)
    my = ((v - disp_px[..., 1] + 0.5) * k - 0.5).astype(np.float32)
    albedo = cv2.remap(texture.albedo, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    gain = 1.0 + 0.01 * rng.standard_normal()
    albedo *= np.float32(255.0 * gain)
    img = np.empty((H, W, 3), np.float32)
    for c, (lx, ly, lz) in enumerate(_LIGHTS.astype(np.float32)):
        ch = gu * lx
        ch += gv * ly
        ch += lz
        ch *= inv
        ch -= lz
        ch *= np.float32(1.2)
        ch += light[..., c]
        ch *= albedo
        img[..., c] = ch
    noise = rng.standard_normal(img.shape)
    noise *= noise_std
    img += noise
    np.round(img, out=img)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)


@functools.lru_cache(maxsize=4)
def _pixel_axes(W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """The (H, W) float32 column and row indices (read-only, shared between frames)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    u.flags.writeable = v.flags.writeable = False
    return u, v


# ----------------------------------------------------------------------------- episode plan


def tactile_episode_id(index: int) -> str:
    return f"tac_{index:05d}"


def _rng(seed: int, index: int) -> np.random.Generator:
    digest = hashlib.sha256(f"tactile:{seed}:{index}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def object_names(objects: str) -> list[str]:
    """The objects of an ``objects`` setting, in the order episodes draw from: a set (``train``, ``test``,
    ``all``: its objects in :data:`OBJECTS` order) or a comma list of names (in the order given, no
    repeats). ContactkitError (one line) for anything else."""
    if not isinstance(objects, str) or not objects:
        raise ContactkitError(f"tactile config objects {objects!r}: expected train, test, all or a comma list of "
                              f"object names ({', '.join(OBJECTS)})")
    if objects in ("train", "test", "all"):
        return [n for n in OBJECTS if objects in ("all", OBJECT_SETS[n])]
    names = [n.strip() for n in objects.split(",")]
    unknown = [n for n in names if n not in OBJECT_SETS]
    if unknown:
        raise ContactkitError(f"tactile config objects {objects!r}: unknown object {unknown[0]!r} (expected train, "
                              f"test, all or a comma list of {', '.join(OBJECTS)})")
    if len(set(names)) != len(names):
        raise ContactkitError(f"tactile config objects {objects!r}: an object is named twice")
    return names


def episode_plan(cfg: TactileConfig, seed: int, index: int) -> tuple[str, str]:
    """(task, object) of episode ``index``: the task cycles with ``task: all``, the object is drawn from the set."""
    task = TASKS[index % 3] if cfg.task == "all" else cfg.task
    names = object_names(cfg.objects)
    obj = names[int(_rng(seed, index).integers(len(names)))]
    return task, obj


@dataclasses.dataclass
class _Frame:
    phase: int
    X_WE: np.ndarray
    width: float
    grasped: bool
    X_WO: np.ndarray
    delta_T: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    w: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))
    contact: bool = False
    c: np.ndarray = dataclasses.field(default_factory=lambda: np.full(3, np.nan))
    f: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    poke: int = -1
    grasp: int = -1
    cloud: bool = False


@dataclasses.dataclass
class _Grasp:
    o_r: np.ndarray  # X_PO at rest
    C: np.ndarray
    width: float
    squeeze: float
    g0: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))  # X_WP at the grasp


class _Lab:
    """One episode's scene: meshes, casters, calibration, and the grasp sampler."""

    def __init__(self, cfg: TactileConfig, obj: str, rng: np.random.Generator):
        self.cfg, self.obj, self.rng = cfg, obj, rng
        self.v_O, self.f_O = build_object(obj)
        self.v_N, self.f_N = build_environment()
        self.obj_caster = _Caster(self.v_O, self.f_O)
        self.env_caster = _Caster(self.v_N, self.f_N)
        self.cal = _calibration(cfg)
        self.pix_G = {s: gel_pixel_points_G(self.cal["gelsight"][s]) for s in ("left", "right")}

    def compliance(self) -> np.ndarray:
        j = self.cfg.compliance_jitter
        k = _nominal_stiffness() * self.rng.uniform(1 - j, 1 + j, 6)
        return np.diag(1.0 / k)

    def sample_grasp(self) -> _Grasp:
        """A random grasp in O: height, roll, in-plane twist and tilt; centred between the gels and
        closed to the squeeze depth."""
        (z_lo, z_hi), roll = _GRASP[self.obj]
        for _ in range(20):
            z = self.rng.uniform(z_lo, z_hi)
            R = axis_angle_to_matrix([0, 0, self.rng.uniform(-roll, roll)]) @ np.diag([-1.0, 1.0, -1.0]) \
                @ axis_angle_to_matrix([0, self.rng.uniform(-0.26, 0.26), 0]) \
                @ axis_angle_to_matrix([self.rng.uniform(-0.05, 0.05), 0, 0])
            X_OP = make_pose(R, [0.0, 0.0, z])
            gels = gel_poses_P(self.cal, OPEN_WIDTH)
            ok = True
            for _ in range(2):  # centre the object between the gels along y_P
                o_r = pose_inverse(X_OP)
                s = {side: _gap(self.obj_caster, o_r, gels[side], self.pix_G[side]) for side in gels}
                if not all(np.isfinite(v) for v in s.values()):
                    ok = False
                    break
                shift = (s["right"] - s["left"]) / 2  # +y_P moves the left gel away from the object
                X_OP = X_OP @ make_pose(None, [0.0, shift, 0.0])
            if not ok:
                continue
            o_r = pose_inverse(X_OP)
            s = min(_gap(self.obj_caster, o_r, gels[side], self.pix_G[side]) for side in gels)
            squeeze = self.rng.uniform(*self.cfg.squeeze_m)
            width = OPEN_WIDTH - 2 * (s + squeeze)
            if width > 0.002:
                return _Grasp(o_r=o_r, C=self.compliance(), width=float(width), squeeze=float(squeeze))
        raise EpisodeError(f"{self.obj}: no grasp found where both gels see the object")

    def depths(self, X_PO: np.ndarray, width: float) -> dict[str, np.ndarray]:
        gels = gel_poses_P(self.cal, width)
        return {s: penetration_depth(self.obj_caster, X_PO, gels[s], self.pix_G[s]) for s in gels}


def _fixture_pose(lab: _Lab, at_N: Sequence[float], rng: np.random.Generator) -> np.ndarray:
    """X_WO of the object standing upright in a fixture on the plate, 5 mm above its top, random yaw."""
    R = axis_angle_to_matrix([0, 0, rng.uniform(-np.pi, np.pi)])
    z0 = -(lab.v_O @ R.T)[:, 2].min() + 0.005
    return X_WN @ make_pose(R, [at_N[0], at_N[1], z0])


def _frames_depth(lab: _Lab, rng) -> tuple[list[_Frame], list[_Grasp], np.ndarray, str]:
    X_WO = _fixture_pose(lab, (-0.06, 0.0), rng)
    home = X_WO @ make_pose(np.diag([-1.0, 1.0, -1.0]), [0, 0, 0.15]) @ pose_inverse(X_EP)
    frames = [_Frame(0, home, OPEN_WIDTH, False, X_WO)]
    grasps = []
    for i in range(lab.cfg.grasps):
        gr = lab.sample_grasp()
        gr.g0 = X_WO @ pose_inverse(gr.o_r)
        grasps.append(gr)
        X_WE = gr.g0 @ pose_inverse(X_EP)
        frames.append(_Frame(1, X_WE, gr.width, True, X_WO, grasp=i, cloud=(i == 0)))
        frames.append(_Frame(4, X_WE, OPEN_WIDTH, False, X_WO, grasp=i))
    return frames, grasps, X_WO, "plate"


def _fixture_wrench(gr: _Grasp, delta_T: np.ndarray) -> np.ndarray:
    """The wrench (P) the fixture exerts on an object displaced in hand by δ: C⁻¹ [v; ω]."""
    xi = np.r_[delta_T[:3, 3], matrix_to_axis_angle(delta_T[:3, :3])]
    return np.linalg.solve(gr.C, xi)


def _frames_displace(lab: _Lab, rng) -> tuple[list[_Frame], list[_Grasp], np.ndarray, str]:
    X_WO = _fixture_pose(lab, (-0.06, 0.0), rng)
    home = X_WO @ make_pose(np.diag([-1.0, 1.0, -1.0]), [0, 0, 0.15]) @ pose_inverse(X_EP)
    gr = lab.sample_grasp()
    gr.g0 = X_WO @ pose_inverse(gr.o_r)
    frames = [_Frame(0, home, OPEN_WIDTH, False, X_WO),
              _Frame(1, gr.g0 @ pose_inverse(X_EP), gr.width, True, X_WO, grasp=0, cloud=True)]
    lim = np.array([0.002, 0.0003, 0.002, 0.026, 0.052, 0.026])  # [v (m); ω (rad)] about P, in P
    for _ in range(lab.cfg.deltas):
        xi = rng.uniform(-lim, lim)
        g = gr.g0 @ _twist_to_pose(xi)
        delta_T = pose_inverse(g) @ gr.g0  # the object stays in the fixture (6.4.2.2)
        frames.append(_Frame(1, g @ pose_inverse(X_EP), gr.width, True, X_WO, delta_T=delta_T,
                             w=_fixture_wrench(gr, delta_T), grasp=0))
    return frames, [gr], X_WO, "plate"


#: The three fixed pokes, in N: (target on the environment, approach direction)
POKES = (
    ((-0.06, -0.03, 0.0), (0.0, 0.0, -1.0)),
    ((-0.02, 0.03, 0.0), (np.sin(np.radians(30)), 0.0, -np.cos(np.radians(30)))),
    ((0.08, 0.0, 0.03), (-np.sin(np.radians(25)), 0.0, -np.cos(np.radians(25)))),
)


def _frames_poke(lab: _Lab, rng) -> tuple[list[_Frame], list[_Grasp], np.ndarray, str]:
    R = axis_angle_to_matrix([0, 0, rng.uniform(-np.pi, np.pi)])
    X_WO = make_pose(R, [0.36, -0.12, 0.10])  # the stand, off the plate
    home = X_WO @ make_pose(np.diag([-1.0, 1.0, -1.0]), [0, 0, 0.15]) @ pose_inverse(X_EP)
    gr = lab.sample_grasp()
    gr.g0 = X_WO @ pose_inverse(gr.o_r)
    frames = [_Frame(0, home, OPEN_WIDTH, False, X_WO),
              _Frame(1, gr.g0 @ pose_inverse(X_EP), gr.width, True, X_WO, grasp=0)]
    lift = make_pose(None, [0, 0, 0.10]) @ gr.g0
    frames.append(_Frame(1, lift @ pose_inverse(X_EP), gr.width, True, lift @ gr.o_r, grasp=0))
    R_WP = lift[:3, :3]
    for k, (target_N, d_N) in enumerate(POKES):
        d = X_WN[:3, :3] @ np.asarray(d_N) / np.linalg.norm(d_N)
        target = transform_points(X_WN, np.asarray(target_N))
        # Start 15 mm before the target with the object's leading vertex on the approach line.
        v_P = transform_points(gr.o_r, lab.v_O)
        lead = v_P[np.argmax(v_P @ (R_WP.T @ d))]
        g_start = make_pose(R_WP, target - 0.015 * d - R_WP @ lead)
        v_W = transform_points(g_start @ gr.o_r, lab.v_O)
        t, normals = lab.env_caster.cast(transform_points(pose_inverse(X_WN), v_W),
                                         np.broadcast_to(X_WN[:3, :3].T @ d, v_W.shape))
        if not np.isfinite(t).any():
            raise EpisodeError(f"poke {k} of {lab.obj} misses the environment")
        i = int(np.argmin(t))
        s = float(t[i])
        c_W = v_W[i] + s * d
        n_W = X_WN[:3, :3] @ normals[i]
        n_W = n_W if n_W @ d < 0 else -n_W  # the face's normal points back at the object
        g_touch = make_pose(R_WP, g_start[:3, 3] + s * d)
        frames.append(_Frame(2, make_pose(R_WP, g_touch[:3, 3] - 0.002 * d) @ pose_inverse(X_EP), gr.width, True,
                             make_pose(R_WP, g_touch[:3, 3] - 0.002 * d) @ gr.o_r, grasp=0, poke=k,
                             cloud=(k == 0)))  # the stand and the lift are out of the scene camera's view
        depth = lab.cfg.poke_depth_m
        for attempt in range(4):
            try:
                poke_frames = []
                for j in range(1, lab.cfg.frames_per_poke + 1):
                    g = make_pose(R_WP, g_touch[:3, 3] + depth * j / lab.cfg.frames_per_poke * d)
                    f, w, delta_T = solve_sticking_contact(g, gr.o_r, gr.C, lab.v_O[i], c_W)
                    fn = float(f @ n_W)
                    ft = np.linalg.norm(f - fn * n_W)
                    if fn <= 0 or ft > MU * fn:
                        raise EpisodeError(f"poke {k}: the sticking force leaves the friction cone "
                                           f"(normal {fn:.3g} N, tangential {ft:.3g} N)")
                    X_WO_t = g @ delta_T @ gr.o_r
                    sdf = lab.env_caster.signed_distance(transform_points(pose_inverse(X_WN) @ X_WO_t, lab.v_O))
                    if sdf.min() < -2e-4:
                        raise EpisodeError(f"poke {k}: another object point lies {-sdf.min() * 1e3:.2f} mm inside "
                                           "the environment (not a single point contact)")
                    poke_frames.append(_Frame(3, g @ pose_inverse(X_EP), gr.width, True, X_WO_t, delta_T=delta_T,
                                              w=w, contact=True, c=c_W, f=f, grasp=0, poke=k))
                frames += poke_frames
                break
            except EpisodeError:
                if attempt == 3:
                    raise
                depth /= 2
    return frames, [gr], X_WO, "stand"


_TASK_FRAMES: dict[str, Callable] = {"depth": _frames_depth, "displace": _frames_displace, "poke": _frames_poke}


# ----------------------------------------------------------------------------- writing


def _scene_cloud(lab: _Lab, X_WO: np.ndarray, rng) -> np.ndarray:
    """(H, W, 3) float32 organised cloud of the object (segmented) in the scene camera's frame; NaN = none."""
    import cv2

    cam = lab.cal["cameras"]["scene"]
    W, H = cam["width"], cam["height"]
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    uv = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(uv, np.asarray(cam["K"]), np.asarray(cam["D"])).reshape(-1, 2)
    dirs_C = np.c_[xy, np.ones(len(xy))]
    dirs_C /= np.linalg.norm(dirs_C, axis=1, keepdims=True)
    X_OC = pose_inverse(X_WO) @ np.asarray(cam["X_WC"])
    t, _ = lab.obj_caster.cast(np.broadcast_to(X_OC[:3, 3], dirs_C.shape), transform_vectors(X_OC, dirs_C))
    t = t + rng.normal(0.0, 0.0005, t.shape)
    pts = np.where(np.isfinite(t)[:, None], dirs_C * t[:, None], np.nan)
    return pts.reshape(H, W, 3).astype(np.float32)


def write_tactile_episode(root: Path, cfg: TactileConfig, seed: int, index: int) -> tuple[Path, dict]:
    """Simulate episode ``index`` of generation ``seed`` and write it as ``<root>/<tac_id>/``.

    Returns the episode directory and a record (task, object, frames, pokes). Raises EpisodeError when
    the episode cannot be simulated (no grasp, a poke outside the friction cone, ...).
    """
    from contactkit.sim.gelsight_render import make_texture
    from contactkit.sim.raw_writer import RawEpisodeWriter

    task, obj = episode_plan(cfg, seed, index)
    rng = _rng(seed, index)
    rng.integers(6)  # the object draw of episode_plan
    lab = _Lab(cfg, obj, rng)
    frames, grasps, X_WO0, fixture = _TASK_FRAMES[task](lab, rng)
    W, H = cfg.image_size
    gcal = lab.cal["gelsight"]
    px_m = (gcal["left"]["gel_size_m"][0] / W, gcal["left"]["gel_size_m"][1] / H)
    textures = {s: make_texture(rng, W, H, marker_spacing_px=20.0 * W / 320, marker_sigma_px=2.2 * W / 320)
                for s in ("left", "right")}
    eid = tactile_episode_id(index)
    meta = {"kind": "robot", "task": task, "tool": obj, "language": "", "calibration": lab.cal,
            "object": {"name": obj, "mesh": "meshes/object.ply", "X_WO": X_WO0, "fixture": fixture},
            "environment": {"name": ENVIRONMENT, "mesh": "meshes/environment.ply", "X_WN": X_WN}}
    n = len(frames)
    depth = {s: np.zeros((n, H, W), np.float32) for s in ("left", "right")}
    t_ns = T0_NS + index * 10_000_000_000 + np.arange(n, dtype=np.int64) * DT_NS
    w = RawEpisodeWriter(root, eid, meta)
    try:
        w.mesh("object", lab.v_O, lab.f_O)
        w.mesh("environment", lab.v_N, lab.f_N)
        X_AW = pose_inverse(X_WA)
        ref_delta: dict[int, np.ndarray] = {}
        last_grasped = None
        for k, fr in enumerate(frames):
            t = int(t_ns[k])
            g = fr.X_WE @ X_EP
            w.ee_pose(t, fr.X_WE)
            w.gripper_width(t, fr.width)
            if fr.grasped != last_grasped:
                w.grasped(t, fr.grasped)
                last_grasped = fr.grasped
            w.ft_env_wrench(t, transform_wrench(X_AW @ g, -fr.w) + ENV_BIAS)
            w.wrench(t, transform_wrench(X_EP, fr.w) + rng.normal(0, [0.05] * 3 + [0.005] * 3))
            X_PO = pose_inverse(g) @ fr.X_WO
            if fr.grasped:
                dep = lab.depths(X_PO, fr.width)
                ref = ref_delta.setdefault(fr.grasp, fr.delta_T)
                motion = fr.delta_T @ pose_inverse(ref)
            else:
                dep = {s: np.zeros((H, W)) for s in ("left", "right")}
                motion = np.eye(4)
            gels = gel_poses_P(lab.cal, fr.width)
            for side in ("left", "right"):
                depth[side][k] = dep[side]
                disp = _marker_shift(lab, side, gels[side], motion, dep[side], px_m)
                w.gelsight_image(side, t, _render(textures[side], dep[side], disp, px_m,
                                                  cfg.smooth_sigma_m / px_m[0], rng, cfg.noise_std))
            if fr.cloud:
                w.camera_points("scene", t, _scene_cloud(lab, fr.X_WO, rng))
        stack = lambda name: np.stack([getattr(fr, name) for fr in frames])  # noqa: E731
        g_all = np.stack([fr.X_WE @ X_EP for fr in frames])
        w.truth("frames", t=t_ns, phase=np.array([fr.phase for fr in frames], np.int8),
                width=stack("width"), grasped=stack("grasped"), g=g_all, o=stack("X_WO"),
                delta=np.stack([_delta6(fr.delta_T) for fr in frames]), delta_T=stack("delta_T"), w=stack("w"),
                contact=stack("contact"), c=stack("c"), f=stack("f"),
                poke=np.array([fr.poke for fr in frames], np.int8), grasp=np.array([fr.grasp for fr in frames], np.int8))
        w.truth("depth", left=depth["left"], right=depth["right"])
        w.truth_json("grasp", {
            "object": obj, "set": OBJECT_SETS[obj], "task": task, "seed": seed, "index": index,
            "extent_m": lab.v_O.max(axis=0) - lab.v_O.min(axis=0),
            "grasps": [{"C": gr.C, "o_r": gr.o_r, "g_0": gr.g0, "width_m": gr.width, "squeeze_m": gr.squeeze}
                       for gr in grasps],
            "compliance_order": "[v; ω] = C [f; τ], in P", "delta_order": "[ω, v]",
            "image": {"size": list(cfg.image_size), "smooth_sigma_m": cfg.smooth_sigma_m,
                      "contact_threshold_m": CONTACT_THRESHOLD, "lights_azimuth_deg": [90, 210, 330],
                      "lights_elevation_deg": 30},
        })
    except BaseException:
        w.__exit__(RuntimeError, None, None)
        raise
    ep = w.close()
    return ep, {"task": task, "object": obj, "frames": n,
                "contacts": int(sum(fr.contact for fr in frames))}


def _marker_shift(lab: _Lab, side: str, X_PG: np.ndarray, motion: np.ndarray, depth: np.ndarray,
                  px_m: tuple[float, float]) -> np.ndarray:
    """(H, W, 2) px: the markers' shift, the in-plane part of δ's motion of the gel points in contact."""
    import cv2

    H, W = depth.shape
    if np.allclose(motion, np.eye(4)) or not (depth > CONTACT_THRESHOLD).any():
        return np.zeros((H, W, 2), np.float32)
    # m(x) = motion(x) - x is affine in x, and x affine in the pixel: so is its in-plane part, in px,
    # a constant plus a step per column and per row.
    X_move = motion.copy()
    X_move[:3, :3] -= np.eye(3)
    X_AG = X_move @ X_PG
    pix = lab.pix_G[side]
    o = X_AG[:3, :3] @ pix[0, 0] + X_AG[:3, 3]
    du = X_AG[:3, :3] @ (pix[0, 1] - pix[0, 0]) if W > 1 else np.zeros(3)
    dv = X_AG[:3, :3] @ (pix[1, 0] - pix[0, 0]) if H > 1 else np.zeros(3)
    axes = np.asarray(lab.cal["gelsight"][side]["image_axes_G"], np.float64) @ X_PG[:3, :3].T  # (2, 3) in P
    scale = 1.0 / np.asarray(px_m)
    mask = (depth > CONTACT_THRESHOLD).astype(np.float32)
    weight = cv2.GaussianBlur(mask, (0, 0), 0.001 / px_m[0])
    weight *= 2.0
    np.clip(weight, 0.0, 1.0, out=weight)
    out = np.empty((H, W, 2), np.float32)
    cols, rows = np.arange(W), np.arange(H)
    for a in range(2):
        s0, su, sv = (axes[a] @ o) * scale[a], (axes[a] @ du) * scale[a], (axes[a] @ dv) * scale[a]
        plane = (s0 + su * cols)[None, :] + (sv * rows)[:, None]
        plane *= weight
        out[..., a] = plane
    return out


def generate_tactile(out: Path | str, episodes: int = 3, task: str = "all", objects: str = "all", seed: int = 0,
                     executor: str = "local", workers: int | None = None, overrides: Sequence[str] = ()):
    """Run the ``tactile_generate`` pipeline job (``contactkit sim tactile``): ``episodes`` episodes into
    ``out``, one per unit (a killed run resumes; a failed episode is quarantined in ``out/errors.jsonl``).
    Returns the job's report."""
    if task not in (*TASKS, "all"):
        raise ContactkitError(f"task {task!r}: expected one of {', '.join(TASKS)} or all")
    object_names(objects)
    job_overrides = [f"out={out}", f"generate_tactile.episodes={episodes}", f"generate_tactile.seed={seed}",
                     f"generate_tactile.tactile.task={task}", f"generate_tactile.tactile.objects='{objects}'",
                     f"executor={executor}", *overrides]
    if workers is not None:
        job_overrides.append(f"workers={workers}")
    from contactkit.pipeline import jobs

    return jobs.run("tactile_generate", job_overrides)
