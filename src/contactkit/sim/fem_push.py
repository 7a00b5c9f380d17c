"""Drake FEM pushes and pivots of a rigid block by a sponge (thesis 5.4.1): the raw source of chapter V.

A 46 mm cube sponge (E = 1.1e4 Pa, ν = 0.1, 30 kg/m³) is welded to a planar wrist (x and z prismatic,
then a y revolute joint, each on the plant's implicit PD) and pushes or pivots a prism block, 9 cm deep,
that rests on a table. The block moves in the world x–z plane on a ``PlanarJoint`` (or, as an option, is a
free body). Its shape, size, mass and table friction are drawn from Table 5.1. One run is one raw
episode (``kind: fem_push``, docs/deformable-rigid.md): ``episode.yaml`` plus ``fem/`` with the sponge's
nominal tet mesh, the block's surface and ``steps.npz`` (wrist, block, sponge vertices, commanded actions,
tool and table contact forces, one row per step at rest).

Scene:

- gravity −z of W; the table top is z = 0 (a rigid ``Box``: a ``HalfSpace`` is ignored by deformable
  contact);
- the block's geometry for the tool is a ``Convex`` from an in-memory OBJ; its table contact is a small
  sphere at each of its vertices, so that each vertex's force is one point contact; the block's convex
  hull does not collide with the table. Drake combines friction as 2μ₁μ₂/(μ₁+μ₂): the table and the
  spheres get the same μ^e, the sponge and the block's hull the same ``tool_friction``;
- frame E is the wrist body: the sponge occupies ``[-s/2, s/2]² × [0, s]`` in E, and the wrist's nominal
  pose points E's +z along W's +x (towards the block), so ``X_WE = Trans(x, 0, z) · Ry(q)``, q = π/2
  nominal;
- frame B is the block's: its polygon lies in B's x–z plane (bottom edge on z = 0, centred on x = 0),
  extruded over y ∈ [−depth/2, depth/2].

Policy: the wrist starts ``approach`` behind the block's near side, at a height drawn so that first contact
falls anywhere along the near side, moves in until ``press`` past first contact and settles (step 0). Push:
each action translates the wrist ``step_size`` along +x. Pivot: each action moves the wrist along an arc
about the block's far bottom vertex (the pivot) at wrist distance d (the distance after the press, minus a
drawn extra press), turning it with the arc. Every action gets Gaussian noise in x, z and the angle. Each
action is executed at ``speed`` and then held for ``settle`` seconds, so that every recorded step is near
rest (quasi-static). An episode ends after ``max_actions`` actions, when the tool loses contact, when the
block leaves the table or (pivot) when the block's centre of mass reaches the pivot vertex (beyond, it
would topple). A block that topples anyway, a diverged state or a Drake failure is an EpisodeError; the
isolated variant forks like the press, so a Drake abort costs that episode alone.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import shutil
import tempfile
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.ingest_fem_push import STEPS
from contactkit.pipeline.sources.meta import to_plain
from contactkit.sim.fem_common import add_pd_chain, add_welded_sponge, run_isolated
from contactkit.sim.fem_mesh import cube_tet_mesh, write_vtk_polydata, write_vtk_tets

__all__ = [
    "PushConfig",
    "PushSpec",
    "PushResult",
    "SHAPES",
    "PRIMITIVES",
    "block_polygon",
    "sample_push",
    "simulate_push",
    "simulate_push_isolated",
    "write_push_episode",
    "generate_push_episode",
    "generate_push_episode_isolated",
    "push_episode_id",
    "PushSession",
    "observe_row",
    "wrist_pose",
    "prism",
    "pivot_frame",
    "arc_command",
    "end_reason",
]

GRAVITY = 9.81
SHAPES = ("rectangle", "triangle", "pentagon")
PRIMITIVES = ("push", "pivot")


@dataclass(frozen=True)
class PushConfig:
    """Settings of a push/pivot generation (thesis 5.4.1, Table 5.1)."""

    primitive: str = "both"
    """push, pivot, or both (even indices push, odd ones pivot)."""
    shapes: tuple[str, ...] = SHAPES
    """Block shapes to draw from (uniformly): rectangle, triangle, pentagon."""
    width_range: tuple[float, float] = (0.05, 0.1)
    """Rectangle and triangle base width w, m (Table 5.1)."""
    height_range: tuple[float, float] = (0.08, 0.15)
    """Rectangle and triangle height h, m (Table 5.1)."""
    side_range: tuple[float, float] = (0.05, 0.1)
    """Pentagon side l, m (Table 5.1)."""
    mass_range: tuple[float, float] = (0.3, 0.43)
    """Block mass m, kg (Table 5.1)."""
    friction_range: tuple[float, float] = (0.2, 0.8)
    """Block–table friction μ^e is Beta(a, b) scaled to this range (Table 5.1)."""
    friction_beta: tuple[float, float] = (2.0, 5.0)
    """(a, b) of the Beta distribution of μ^e (Table 5.1)."""
    depth: float = 0.09
    """Block extrusion along y, m (all shapes 9 cm)."""
    planar: bool = True
    """Block on a PlanarJoint in the W x–z plane; False: a free body (it drifts out of plane, ~1 mm)."""
    sponge_size: float = 0.046
    """Side of the cube sponge, m (a 46 mm cube as the real tool)."""
    cells: int = 3
    """Tet-grid cells per sponge edge: (cells+1)^3 vertices (3: 64)."""
    youngs_modulus: float = 1.1e4
    """E of the sponge, Pa (5.4.1)."""
    poissons_ratio: float = 0.1
    """ν of the sponge (5.4.1); Drake aborts on ν >= 0.5."""
    mass_density: float = 30.0
    """Sponge density, kg/m³ (5.4.1)."""
    stiffness_damping: float = 0.02
    """Rayleigh stiffness damping of the sponge, s: lets it come to rest after each action."""
    tool_friction: float = 1.0
    """Sponge–block friction (given to both geometries, so Drake's combination is this value)."""
    sphere_radius: float = 0.001
    """Radius of the contact spheres at the block's vertices, m."""
    table_half_extent: float = 0.3
    """Half side of the square table top, m: a block whose centre of mass goes past it left the table."""
    time_step: float = 0.01
    """Drake discrete step, s (SAP)."""
    approach: float = 0.002
    """The wrist starts this far (m) from first contact."""
    clearance: float = 0.004
    """Lowest sponge edge above the table at the start, m (the sponge should not drag on the table)."""
    press_range: tuple[float, float] = (0.002, 0.005)
    """Press past first contact before step 0, m (uniform)."""
    step_size: float = 0.004
    """Push: wrist translation along +x per action, m."""
    arc_step: float = 0.04
    """Pivot: arc angle per action about the pivot vertex, rad."""
    d_press_range: tuple[float, float] = (0.0, 0.003)
    """Pivot: d is the wrist–pivot distance after the press minus this (m, uniform): an extra press."""
    noise: tuple[float, float] = (3e-4, 0.005)
    """Action noise σ: (translation m, per axis x and z; rotation rad about y)."""
    max_actions: int = 40
    """Actions per episode at most (5.4.2)."""
    speed: float = 0.01
    """Wrist speed during an action, m/s (slow: near quasi-static)."""
    turn_speed: float = 0.2
    """Wrist turning speed during an action, rad/s."""
    settle: float = 0.3
    """Hold after each action (and after the press) before the step is recorded, s."""
    block_settle: float = 0.1
    """Time the block rests on the table before the wrist moves, s."""
    rest_speed: float = 0.005
    """A recorded step is at rest when the block and every sponge vertex move slower than this, m/s."""
    contact_force_min: float = 0.01
    """Tool contact is lost when the tool force on the block is below this, N."""
    topple_rate: float = 2.0
    """Block angular speed at a recorded step above which it toppled, rad/s."""
    max_tilt: float = 1.2
    """Block tilt (rad, about y) above which it toppled."""
    tip_margin: float = 0.002
    """Pivot: stop when the centre of mass is within this of the pivot vertex in x, m."""
    wrist_mass: float = 0.5
    """Mass of the wrist body, kg (its weight and the sponge's are fed forward on the z joint)."""
    gains_translation: tuple[float, float] = (2e4, 300.0)
    """Implicit PD gains (N/m, N·s/m) of the x and z wrist joints."""
    gains_rotation: tuple[float, float] = (200.0, 5.0)
    """Implicit PD gains (N·m/rad, N·m·s/rad) of the y wrist joint."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "PushConfig":
        out = _from_mapping(cls, cfg, what="push config", tuples=True)
        out.validate()
        return out

    def validate(self) -> None:
        """Raise ContactkitError (one line) for settings Drake would abort on or the policy cannot run.

        Drake checks material parameters with C++ assertions that abort the process, so they are checked
        here, before Drake starts.
        """
        p = []

        def rng(name, lo_min=0.0, strict=True):
            lo, hi = getattr(self, name)
            ok = (lo > lo_min if strict else lo >= lo_min) and lo <= hi and math.isfinite(hi)
            if not ok:
                p.append(f"{name} must be {lo_min:g} {'<' if strict else '<='} lo <= hi, got {getattr(self, name)}")

        if self.primitive not in (*PRIMITIVES, "both"):
            p.append(f"primitive must be push, pivot or both, got {self.primitive!r}")
        bad = [s for s in self.shapes if s not in SHAPES]
        if bad or not self.shapes:
            p.append(f"shapes must be a non-empty subset of {list(SHAPES)}, got {list(self.shapes)}")
        if not self.youngs_modulus > 0:
            p.append(f"youngs_modulus must be > 0 Pa, got {self.youngs_modulus}")
        if not -1.0 < self.poissons_ratio < 0.5:
            p.append(f"poissons_ratio must lie in (-1, 0.5), got {self.poissons_ratio}")
        if not self.mass_density > 0:
            p.append(f"mass_density must be > 0 kg/m^3, got {self.mass_density}")
        for name in ("width_range", "height_range", "side_range", "mass_range", "friction_range",
                     "friction_beta"):
            rng(name)
        for name in ("press_range", "d_press_range"):
            rng(name, strict=False)
        for name in ("depth", "sponge_size", "time_step", "tool_friction", "sphere_radius", "speed",
                     "turn_speed", "step_size", "arc_step", "wrist_mass", "table_half_extent", "rest_speed",
                     "max_tilt", "topple_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                p.append(f"{name} must be > 0, got {v}")
        for name in ("approach", "clearance", "settle", "block_settle", "contact_force_min", "tip_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                p.append(f"{name} must be >= 0, got {v}")
        if self.cells < 1 or self.max_actions < 1:
            p.append(f"cells and max_actions must be >= 1, got {self.cells} and {self.max_actions}")
        if len(self.noise) != 2 or not all(math.isfinite(x) and x >= 0 for x in self.noise):
            p.append(f"noise must be (translation m, rotation rad) >= 0, got {self.noise}")
        for name in ("gains_translation", "gains_rotation"):
            kp, kd = getattr(self, name)
            if not (kp > 0 and kd >= 0):
                p.append(f"{name} must be (kp > 0, kd >= 0), got {getattr(self, name)}")
        if self.height_range[0] <= self.sponge_size / 2 + self.clearance:
            p.append(f"height_range {self.height_range} leaves no room for the sponge (size {self.sponge_size} m "
                     f"above clearance {self.clearance} m)")
        if p:
            raise ContactkitError("push config: " + "; ".join(p))


@dataclass(frozen=True)
class PushSpec:
    """One episode as drawn by :func:`sample_push` (all lengths m; poses in W).

    polygon_B: (n, 2) block polygon in B's (x, z), counter-clockwise seen from −y; com_B: (3,);
    X_WB0: block pose at the start; X_WE0: wrist pose at the start; gap: wrist travel to first contact;
    pivot_vertex: index into polygon_B (pivot only, else -1); d_press: extra press of the pivot (m).
    """

    episode_id: str
    primitive: str
    shape: str
    params: dict
    polygon_B: np.ndarray
    mass: float
    com_B: np.ndarray
    friction: float
    X_WB0: np.ndarray
    X_WE0: np.ndarray
    gap: float
    press: float
    pivot_vertex: int
    d_press: float
    seed: int
    index: int


@dataclass
class PushResult:
    """The recorded steps (k = 0..N, each at the end of a settle) of one episode; see docs/deformable-rigid.md."""

    steps: dict
    end_reason: str
    d: float
    wall_s: float
    sim_steps: int


def push_episode_id(index: int) -> str:
    return f"push_{index:05d}"


def _rng(seed: int, index: int) -> np.random.Generator:
    digest = hashlib.sha256(f"fem_push:{seed}:{index}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _Ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _pose(x: float, z: float, q: float) -> np.ndarray:
    """X_WE = Trans(x, 0, z) · Ry(q) (the wrist chain's pose)."""
    X = np.eye(4)
    X[:3, :3] = _Ry(q)
    X[:3, 3] = [x, 0.0, z]
    return X


def wrist_pose(q) -> np.ndarray:
    """X_WE (4, 4) of the wrist command q = (x, z, angle): Trans(x, 0, z) · Ry(angle)."""
    return _pose(float(q[0]), float(q[1]), float(q[2]))


def block_polygon(shape: str, params: Mapping[str, float]) -> np.ndarray:
    """(n, 2) polygon (x, z) of a block shape in B, counter-clockwise seen from −y, bottom edge on z = 0."""
    if shape == "rectangle":
        w, h = params["w"], params["h"]
        return np.array([[-w / 2, 0.0], [w / 2, 0.0], [w / 2, h], [-w / 2, h]])
    if shape == "triangle":
        w, h = params["w"], params["h"]
        return np.array([[-w / 2, 0.0], [w / 2, 0.0], [0.0, h]])
    if shape == "pentagon":
        r = params["l"] / (2 * math.sin(math.pi / 5))
        ang = -math.pi / 2 - math.pi / 5 + 2 * math.pi / 5 * np.arange(5)
        P = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
        return P - [0.0, P[:, 1].min()]
    raise ContactkitError(f"block shape {shape!r} unknown; known: {', '.join(SHAPES)}")


def _polygon_moments(P: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Area, centroid (2,) and central second moments [∫x², ∫z², ∫xz] of a polygon in (x, z)."""
    A, c, J = 0.0, np.zeros(2), np.zeros(3)
    a = P[0]
    for b, e in zip(P[1:-1], P[2:]):
        t = 0.5 * ((b[0] - a[0]) * (e[1] - a[1]) - (e[0] - a[0]) * (b[1] - a[1]))
        tri = np.array([a, b, e])
        A += t
        c += t * tri.mean(axis=0)
        sx, sz = tri[:, 0].sum(), tri[:, 1].sum()
        J += t / 12 * np.array([(tri[:, 0] ** 2).sum() + sx * sx, (tri[:, 1] ** 2).sum() + sz * sz,
                                (tri[:, 0] * tri[:, 1]).sum() + sx * sz])
    c /= A
    J -= A * np.array([c[0] ** 2, c[1] ** 2, c[0] * c[1]])
    return A, c, J


def _prism(P: np.ndarray, depth: float) -> tuple[np.ndarray, list[list[int]]]:
    """Vertices (2n, 3) in B (vertex i at y = −depth/2, i + n at +depth/2) and outward faces of the prism."""
    n = len(P)
    V = np.concatenate([np.column_stack([P[:, 0], np.full(n, -depth / 2), P[:, 1]]),
                        np.column_stack([P[:, 0], np.full(n, depth / 2), P[:, 1]])])
    # Counter-clockwise in (x, z) seen from −y: the y = −d/2 cap's outward normal is −y.
    faces = [list(range(n)), list(range(2 * n - 1, n - 1, -1))]
    faces += [[i, n + i, n + (i + 1) % n, (i + 1) % n] for i in range(n)]
    return V, faces


def prism(polygon_B: np.ndarray, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """The block's vertices (2n, 3) in B (the order of object.vtk) and their triangles (fan of each face,
    as the ingester triangulates object.vtk)."""
    V, faces = _prism(np.asarray(polygon_B, np.float64), depth)
    return V, np.asarray([[f[0], f[i], f[i + 1]] for f in faces for i in range(1, len(f) - 1)], np.int64)


def _obj(V: np.ndarray, faces) -> str:
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in V]
    lines += ["f " + " ".join(str(i + 1) for i in f) for f in faces]
    return "\n".join(lines) + "\n"


def _min_x_in_band(P_W: np.ndarray, z_lo: float, z_hi: float, spacing: float = 2.5e-4) -> float:
    """Smallest x of the polygon's boundary (sampled every ``spacing``) with z in [z_lo, z_hi]; +inf if none."""
    best = math.inf
    for a, b in zip(P_W, np.roll(P_W, -1, axis=0)):
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / spacing)) + 1)
        pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        m = (pts[:, 1] >= z_lo) & (pts[:, 1] <= z_hi)
        if m.any():
            best = min(best, float(pts[m, 0].min()))
    return best


def sample_push(cfg: PushConfig, seed: int, index: int) -> PushSpec:
    """Draw episode ``index`` of generation ``seed`` (deterministic in both)."""
    rng = _rng(seed, index)
    primitive = cfg.primitive if cfg.primitive != "both" else PRIMITIVES[index % 2]
    shape = cfg.shapes[int(rng.integers(len(cfg.shapes)))]
    if shape == "pentagon":
        params = {"l": float(rng.uniform(*cfg.side_range))}
    else:
        params = {"w": float(rng.uniform(*cfg.width_range)), "h": float(rng.uniform(*cfg.height_range))}
    P = block_polygon(shape, params)
    mass = float(rng.uniform(*cfg.mass_range))
    lo, hi = cfg.friction_range
    mu = float(lo + (hi - lo) * rng.beta(*cfg.friction_beta))
    _, c, _ = _polygon_moments(P)
    com_B = np.array([c[0], 0.0, c[1]])
    X_WB0 = np.eye(4)
    X_WB0[2, 3] = cfg.sphere_radius  # the vertex spheres rest on the table
    P_W = P + [0.0, cfg.sphere_radius]
    s = cfg.sponge_size
    # The sponge's centre height: anywhere from `clearance` above the table to the block's top.
    z_lo = s / 2 + cfg.clearance
    z_hi = max(z_lo, P_W[:, 1].max() - 0.005)
    zc = float(rng.uniform(z_lo, z_hi))
    x_contact = _min_x_in_band(P_W, zc - s / 2, zc + s / 2)
    if not math.isfinite(x_contact):
        raise EpisodeError(f"{push_episode_id(index)}: the sponge band misses the block (degenerate sample)")
    X_WE0 = _pose(x_contact - s - cfg.approach, zc, math.pi / 2)
    press = float(rng.uniform(*cfg.press_range))
    pivot_vertex, d_press = -1, 0.0
    if primitive == "pivot":
        bottom = np.flatnonzero(P[:, 1] <= 1e-9)
        pivot_vertex = int(bottom[np.argmax(P[bottom, 0])])
        d_press = float(rng.uniform(*cfg.d_press_range))
    return PushSpec(push_episode_id(index), primitive, shape, params, P, mass, com_B, mu, X_WB0, X_WE0,
                    cfg.approach, press, pivot_vertex, d_press, seed, index)


def _noise_rng(spec: PushSpec) -> np.random.Generator:
    return _rng(spec.seed + 1_000_003, spec.index)


def _rotvec(R: np.ndarray) -> np.ndarray:
    c = max(-1.0, min(1.0, (np.trace(R) - 1) / 2))
    a = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if a < 1e-12:
        return 0.5 * w
    return a / (2 * math.sin(a)) * w


def _action(X0: np.ndarray, X1: np.ndarray) -> np.ndarray:
    """a with X1 = X0 · T(a), T(a) = [Rodrigues(a[3:]) | a[:3]] (chapter III's convention), in E of X0."""
    v = X0[:3, :3].T @ (X1[:3, 3] - X0[:3, 3])
    return np.r_[v, _rotvec(X0[:3, :3].T @ X1[:3, :3])]


@dataclass
class _Scene:
    """A built episode scene: ``advance(q_from, q_to, hold)`` moves the wrist's command (x, z, angle) from
    q_from to q_to at ``speed``/``turn_speed`` and holds it ``hold`` s; ``record(q_cmd)`` is the step's row
    (the fields of steps.npz but ``action_E``); ``q0`` the wrist's start; ``clock['k']`` the steps taken."""

    advance: Any
    record: Any
    q0: np.ndarray
    clock: dict


def _open_scene(cfg: PushConfig, spec: PushSpec, workdir: Path) -> "_Scene":
    """Build the Drake scene of one episode (block at X_WB0, wrist at X_WE0, nothing simulated yet)."""
    from pydrake.common import MemoryFile
    from pydrake.geometry import (AddContactMaterial, Box, CollisionFilterDeclaration, Convex, GeometrySet,
                                  InMemoryMesh, ProximityProperties, Sphere)
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
    from pydrake.multibody.tree import FixedOffsetFrame, PlanarJoint, RotationalInertia, SpatialInertia
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    s = cfg.sponge_size
    v_E, tets = cube_tet_mesh(s, cfg.cells, center=(0.0, 0.0, s / 2))
    sponge_vtk = write_vtk_tets(Path(workdir) / "sponge_nominal.vtk", v_E, tets)

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=cfg.time_step,
                                                                discrete_contact_approximation="sap"), builder)

    def props(mu: float) -> ProximityProperties:
        pp = ProximityProperties()
        AddContactMaterial(friction=CoulombFriction(mu, mu), properties=pp)
        return pp

    L = cfg.table_half_extent
    table_id = plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform([0.0, 0.0, -0.025]),
                                               Box(2 * L, 2 * L, 0.05), "table", props(spec.friction))

    # The block: polygon prism, mass at the polygon's centroid.
    P = spec.polygon_B
    A, c, J = _polygon_moments(P)
    rho_d = spec.mass / A  # mass per unit area of the polygon
    m, dep = spec.mass, cfg.depth
    I = RotationalInertia(rho_d * J[1] + m * dep ** 2 / 12, rho_d * (J[0] + J[1]), rho_d * J[0] + m * dep ** 2 / 12,
                          0.0, -rho_d * J[2], 0.0)
    block = plant.AddRigidBody("block", SpatialInertia.MakeFromCentralInertia(m, spec.com_B, I))
    V_B, faces = _prism(P, dep)
    hull = Convex(InMemoryMesh(mesh_file=MemoryFile(_obj(V_B, faces), ".obj", "block.obj")))
    hull_id = plant.RegisterCollisionGeometry(block, RigidTransform(), hull, "block_hull", props(cfg.tool_friction))
    sphere_ids = [plant.RegisterCollisionGeometry(block, RigidTransform(v), Sphere(cfg.sphere_radius), f"vertex_{k}",
                                                  props(spec.friction)) for k, v in enumerate(V_B)]
    sphere_index = {gid: k for k, gid in enumerate(sphere_ids)}
    planar = None
    if cfg.planar:
        # PlanarJoint moves in its frames' x–y plane: rotate both so that it is W's x–z plane.
        R = RigidTransform(RollPitchYaw(math.pi / 2, 0.0, 0.0), np.zeros(3))
        F = plant.AddFrame(FixedOffsetFrame("block_plane_W", plant.world_frame(), R))
        M = plant.AddFrame(FixedOffsetFrame("block_plane_B", block.body_frame(), R))
        planar = plant.AddJoint(PlanarJoint("block_planar", F, M, np.zeros(3)))

    joints = [("px", "prismatic", [1.0, 0.0, 0.0], cfg.gains_translation),
              ("pz", "prismatic", [0.0, 0.0, 1.0], cfg.gains_translation),
              ("ry", "revolute", [0.0, 1.0, 0.0], cfg.gains_rotation)]
    wrist = add_pd_chain(plant, joints, cfg.wrist_mass)
    body_id = add_welded_sponge(plant, sponge_vtk, spec.X_WE0, wrist, youngs_modulus=cfg.youngs_modulus,
                                poissons_ratio=cfg.poissons_ratio, mass_density=cfg.mass_density,
                                stiffness_damping=cfg.stiffness_damping,
                                friction=CoulombFriction(cfg.tool_friction, cfg.tool_friction),
                                size=s, cells=cfg.cells)
    dm = plant.mutable_deformable_model()
    plant.Finalize()
    sponge_gid = dm.GetGeometryId(body_id)
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(GeometrySet(hull_id), GeometrySet(table_id)))
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeBetween(GeometrySet(sphere_ids), GeometrySet(sponge_gid)))
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    pc = plant.GetMyMutableContextFromRoot(ctx)
    if planar is not None:
        planar.set_translation(pc, spec.X_WB0[[0, 2], 3])
        planar.set_rotation(pc, 0.0)
    else:
        plant.SetFreeBodyPose(pc, block, RigidTransform(spec.X_WB0))
    q0 = np.array([spec.X_WE0[0, 3], spec.X_WE0[2, 3], math.pi / 2])
    wi = wrist.model_instance()
    plant.GetJointByName("px").set_translation(pc, q0[0])
    plant.GetJointByName("pz").set_translation(pc, q0[1])
    plant.GetJointByName("ry").set_angle(pc, q0[2])
    desired = plant.get_desired_state_input_port(wi)
    # Feed the wrist's, links' and sponge's weight forward on the z joint.
    m_chain = cfg.wrist_mass + 2 * 0.01 + cfg.mass_density * s ** 3
    plant.get_actuation_input_port(wi).FixValue(pc, np.array([0.0, m_chain * GRAVITY, 0.0]))
    desired.FixValue(pc, np.r_[q0, np.zeros(3)])
    dt = cfg.time_step
    clock = {"k": 0}

    def advance(q_from: np.ndarray, q_to: np.ndarray, hold: float) -> None:
        dq = q_to - q_from
        T = max(abs(dq[0]) / cfg.speed + abs(dq[1]) / cfg.speed, abs(dq[2]) / cfg.turn_speed)
        n_move = int(math.ceil(T / dt)) if T > 0 else 0
        vel = dq / (n_move * dt) if n_move else np.zeros(3)
        for j in range(1, n_move + int(math.ceil(hold / dt)) + 1):
            if j <= n_move:
                desired.FixValue(pc, np.r_[q_from + dq * (j / n_move), vel])
            else:
                desired.FixValue(pc, np.r_[q_to, np.zeros(3)])
            clock["k"] += 1
            sim.AdvanceTo(clock["k"] * dt)


    def record(q_cmd: np.ndarray) -> dict:
        results = plant.get_contact_results_output_port().Eval(pc)
        X_WB = plant.EvalBodyPoseInWorld(pc, block).GetAsMatrix4()
        V_Bd = plant.EvalBodySpatialVelocityInWorld(pc, block)
        X_WE = plant.EvalBodyPoseInWorld(pc, wrist).GetAsMatrix4()
        verts = np.asarray(dm.GetPositions(pc, body_id)).T.copy()
        vspeed = np.linalg.norm(np.asarray(dm.GetVelocities(pc, body_id)).T, axis=1)
        K = len(V_B)
        f_env, p_env = np.zeros((K, 3)), np.zeros((K, 3))
        p_env[:] = V_B @ X_WB[:3, :3].T + X_WB[:3, 3]
        active = np.zeros(K, bool)
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            pair = info.point_pair()
            for gid, sign in ((pair.id_A, -1.0), (pair.id_B, 1.0)):
                if gid in sphere_index:
                    k = sphere_index[gid]
                    # contact_force() acts on body B: flip it when the block is A.
                    f_env[k] += sign * np.asarray(info.contact_force())
                    p_env[k] = np.asarray(info.contact_point())
                    active[k] = True
        surf = []
        for i in range(results.num_deformable_contacts()):
            info = results.deformable_contact_info(i)
            ids = (info.id_A(), info.id_B())
            if hull_id not in ids:
                continue
            mesh = info.contact_mesh()
            if not mesh.num_elements():
                continue
            Fc = info.F_Ac_W()
            # F_Ac_W acts on geometry A at the contact mesh's centroid: report it on the block.
            sign = 1.0 if info.id_A() == hull_id else -1.0
            surf.append((sign * np.asarray(Fc.translational()), sign * np.asarray(Fc.rotational()),
                         np.asarray(mesh.centroid(), np.float64), float(mesh.total_area())))
        area = sum(a for *_, a in surf)
        if surf and area > 0:
            p_WC = sum(p * a for _, _, p, a in surf) / area
            f_tool = sum(f for f, *_ in surf)
            tau_tool = sum(t + np.cross(p - p_WC, f) for f, t, p, _ in surf)
        else:
            p_WC, f_tool, tau_tool, area = np.zeros(3), np.zeros(3), np.zeros(3), 0.0
        g = np.array([0.0, 0.0, -spec.mass * GRAVITY])
        p_com = X_WB[:3, :3] @ spec.com_B + X_WB[:3, 3]
        net = f_tool + f_env.sum(axis=0) + g
        moment = tau_tool + np.cross(p_WC - p_com, f_tool) + np.cross(p_env - p_com, f_env).sum(axis=0)
        # A PlanarJoint carries the out-of-plane force (y) and moments (x, z): leave them out.
        if planar is not None:
            net, moment = net[[0, 2]], moment[[1]]
        w_lin = np.asarray(V_Bd.translational()) + np.cross(np.asarray(V_Bd.rotational()),
                                                            p_com - X_WB[:3, 3])
        block_speed = float(np.linalg.norm(w_lin))
        block_rate = float(np.linalg.norm(V_Bd.rotational()))
        sponge_max = float(vspeed.max()) if len(vspeed) else 0.0
        return {
            "t_ns": int(round(clock["k"] * dt * 1e9)), "X_WE": X_WE, "X_WE_cmd": _pose(*q_cmd), "X_WB": X_WB,
            "sponge_vertices_W": verts, "F_Bc_W": np.r_[f_tool, tau_tool], "p_WC": p_WC, "area": area,
            "tool_contact": bool(area > 0 and np.linalg.norm(f_tool) >= cfg.contact_force_min),
            "f_env_W": f_env, "p_env_W": p_env, "env_active": active,
            "balance_residual_N": float(np.linalg.norm(net)),
            "balance_residual_Nm": float(np.linalg.norm(moment)),
            "block_speed": block_speed, "block_rate": block_rate, "sponge_speed_max": sponge_max,
            "at_rest": bool(block_speed < cfg.rest_speed and sponge_max < cfg.rest_speed),
        }

    return _Scene(advance=advance, record=record, q0=q0, clock=clock)


def pivot_frame(spec: PushSpec, X_WB: np.ndarray, q_cmd: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """The pivot of a pivot episode at block pose ``X_WB``: its (x, z) in W, the distance of the wrist
    command ``q_cmd`` (x, z, angle) from it and the unit direction (x, z) from the pivot to the wrist."""
    P = spec.polygon_B
    pv = X_WB[:3, :3] @ np.array([P[spec.pivot_vertex, 0], 0.0, P[spec.pivot_vertex, 1]]) + X_WB[:3, 3]
    pivot = pv[[0, 2]]
    r0 = q_cmd[:2] - pivot
    return pivot, float(np.linalg.norm(r0)), r0 / np.linalg.norm(r0)


def arc_command(pivot: np.ndarray, u0: np.ndarray, d: float, phi: float) -> np.ndarray:
    """The wrist command (x, z, angle) at arc angle ``phi`` about ``pivot``, at distance ``d`` along ``u0``
    turned by ``phi`` (the pivot policy's arc; ``phi = 0`` is the nominal pose after the press)."""
    # Arc about the pivot (W's y axis through it): a positive angle about +y lifts the near side.
    cph, sph = math.cos(phi), math.sin(phi)
    # Ry(phi) acting on (x, z): x' = x cos + z sin, z' = −x sin + z cos.
    r = d * np.array([u0[0] * cph + u0[1] * sph, -u0[0] * sph + u0[1] * cph])
    return np.r_[pivot + r, math.pi / 2 + phi]


def end_reason(cfg: PushConfig, spec: PushSpec, row: dict) -> str | None:
    """Why an episode ends after the recorded step ``row`` (contact_lost, left_table, tipping_point), or None."""
    P = spec.polygon_B
    com_x = (row["X_WB"][:3, :3] @ spec.com_B + row["X_WB"][:3, 3])[0]
    if not row["tool_contact"]:
        return "contact_lost"
    if abs(com_x) > cfg.table_half_extent:
        return "left_table"
    if spec.primitive == "pivot":
        pv = row["X_WB"][:3, :3] @ np.array([P[spec.pivot_vertex, 0], 0.0, P[spec.pivot_vertex, 1]])
        if com_x >= pv[0] + row["X_WB"][0, 3] - cfg.tip_margin:
            return "tipping_point"
    return None


class PushSession:
    """One episode's Drake scene driven a step at a time (closed loop): the scene, press and step of
    :func:`simulate_push`, with the wrist commands chosen by the caller.

    ``press()`` lets the block settle, presses the wrist ``spec.gap + spec.press`` along +x and returns
    step 0's row; ``move(q_next)`` moves the wrist command (x, z, angle in W) from the last one to
    ``q_next`` at ``speed``/``turn_speed``, holds ``settle`` and returns the step's row. A row holds the
    fields of steps.npz but ``action_E``, as :func:`simulate_push` records them (tool force ``F_Bc_W``, the
    table's vertex forces ``f_env_W``, ...). Drake failures, divergence and toppling raise EpisodeError;
    :func:`end_reason` says when the scripted episode would stop. Rows are kept in ``rows``.
    """

    def __init__(self, cfg: PushConfig, spec: PushSpec, workdir: Path):
        self.cfg, self.spec = cfg, spec
        self.rows: list[dict] = []
        self.q_cmd: np.ndarray | None = None
        self._scene = self._drake(lambda: _open_scene(cfg, spec, workdir))

    def _drake(self, fn):
        try:
            return fn()
        except RuntimeError as exc:
            raise EpisodeError(f"{self.spec.episode_id}: Drake simulation failed: {str(exc).splitlines()[0]}") \
                from exc

    def press(self) -> dict:
        if self.rows:
            raise ContactkitError(f"{self.spec.episode_id}: press() once, before any move()")
        sc, cfg, spec = self._scene, self.cfg, self.spec
        q_cmd = sc.q0 + [spec.gap + spec.press, 0.0, 0.0]
        self._drake(lambda: (sc.advance(sc.q0, sc.q0, cfg.block_settle), sc.advance(sc.q0, q_cmd, cfg.settle)))
        return self._keep(q_cmd)

    def move(self, q_next) -> dict:
        if not self.rows:
            raise ContactkitError(f"{self.spec.episode_id}: press() before move()")
        q_next = np.asarray(q_next, np.float64).reshape(3)
        if not np.all(np.isfinite(q_next)):
            raise ContactkitError(f"{self.spec.episode_id}: wrist command must be finite, got {q_next}")
        self._drake(lambda: self._scene.advance(self.q_cmd, q_next, self.cfg.settle))
        return self._keep(q_next)

    def _keep(self, q_cmd: np.ndarray) -> dict:
        row = self._drake(lambda: self._scene.record(q_cmd))
        self.q_cmd = q_cmd
        self.rows.append(row)
        _check(self.cfg, self.spec, row, len(self.rows) - 1)
        return row

    @property
    def sim_steps(self) -> int:
        return int(self._scene.clock["k"])


@functools.lru_cache(maxsize=8)
def _sponge_surface(size: float, cells: int) -> np.ndarray:
    """The sponge mesh's boundary triangles (indices into its vertices); the same every step, so kept."""
    from contactkit.geometry.tetmesh import boundary_triangles

    v_E, tets = cube_tet_mesh(size, cells, center=(0.0, 0.0, size / 2))
    tri = boundary_triangles(np.asarray(v_E, np.float64), np.asarray(tets, np.int64))
    tri.setflags(write=False)
    return tri


def observe_row(cfg: PushConfig, spec: PushSpec, row: Mapping[str, Any], label_params: Mapping[str, Any] | None,
                n_points: int, max_vertices: int, rng: np.random.Generator) -> dict:
    """The chapter V model's observation of one recorded step ``row`` (a :class:`PushSession` row), made as
    the ``dr_label`` stage and the ``deformable_rigid`` samples make it: the virtual cameras' cloud of the
    sponge (block and table occluding) in the realised wrist frame, resampled to ``n_points``; the block's
    vertices in that frame with their table-contact flags, padded to ``max_vertices`` by repeating vertex 0;
    m·g in that frame. ``label_params``: the dr_label params. Returns float32 ``tool_points`` (n_points, 3),
    ``object_vertices`` (max_vertices, 4) and ``gravity`` (3,). EpisodeError when no camera sees the sponge.
    """
    from contactkit.geometry.pointcloud import resample
    from contactkit.geometry.transforms import pose_inverse
    from contactkit.pipeline.dr_stages import DrLabelConfig, block_vertex_set, tool_cloud
    from contactkit.pipeline.samples.deformable_rigid import pad_rows

    lab = DrLabelConfig.from_mapping(label_params)
    V_B, tris_B = prism(spec.polygon_B, cfg.depth)
    sponge_tri = _sponge_surface(float(cfg.sponge_size), int(cfg.cells))
    X_WE, X_WB = np.asarray(row["X_WE"], np.float64), np.asarray(row["X_WB"], np.float64)
    V_W, V_E, _, flags, g_E = block_vertex_set(lab, X_WE[None], X_WB[None], V_B, 0.0, cfg.sphere_radius, spec.mass)
    pts, _, _ = tool_cloud(lab, pose_inverse(X_WE), np.asarray(row["sponge_vertices_W"], np.float64), sponge_tri,
                           V_W[0], tris_B, 0.0, cfg.table_half_extent)
    if not len(pts):
        raise EpisodeError(f"{spec.episode_id}: the virtual cameras see none of the sponge")
    verts = pad_rows(np.concatenate([V_E, flags[..., None].astype(np.float64)], axis=-1), max_vertices, None)
    return {"tool_points": resample(np.asarray(pts, np.float64), n_points, rng).astype(np.float32),
            "object_vertices": verts[0].astype(np.float32), "gravity": g_E[0].astype(np.float32)}


def simulate_push(cfg: PushConfig, spec: PushSpec, workdir: Path) -> PushResult:
    """Run one push or pivot in Drake; returns the recorded steps.

    workdir: where the sponge VTK that Drake reads is written. Raises EpisodeError when Drake fails, the
    state diverges or the block topples.
    """
    t_wall = time.perf_counter()
    eid = spec.episode_id
    rows: list[dict] = []
    try:
        scene = _open_scene(cfg, spec, workdir)
        advance, record, q0, clock = scene.advance, scene.record, scene.q0, scene.clock
        # The block settles on its spheres, then the wrist moves in to `press` past first contact.
        advance(q0, q0, cfg.block_settle)
        q_cmd = q0 + [spec.gap + spec.press, 0.0, 0.0]
        advance(q0, q_cmd, cfg.settle)
        rows.append(record(q_cmd))
        _check(cfg, spec, rows[-1], 0)
        if not rows[-1]["tool_contact"]:
            raise EpisodeError(f"{eid}: no tool contact after the press (tool force "
                               f"{np.linalg.norm(rows[-1]['F_Bc_W'][:3]):.3g} N)")
        nrng = _noise_rng(spec)
        sig_t, sig_r = cfg.noise
        d = 0.0
        if spec.primitive == "pivot":
            pivot, reach, u0 = pivot_frame(spec, rows[0]["X_WB"], q_cmd)
            d = reach - spec.d_press
            phi = 0.0
        end = "max_actions"
        for k in range(1, cfg.max_actions + 1):
            if spec.primitive == "push":
                nominal = q_cmd + [cfg.step_size, 0.0, 0.0]
            else:
                # Arc about the pivot (W's y axis through it): a positive angle about +y lifts the near side.
                phi += cfg.arc_step
                nominal = arc_command(pivot, u0, d, phi)
            q_next = nominal + nrng.normal(0.0, 1.0, 3) * [sig_t, sig_t, sig_r]
            advance(q_cmd, q_next, cfg.settle)
            q_cmd = q_next
            rows.append(record(q_cmd))
            row = rows[-1]
            _check(cfg, spec, row, k)
            reason = end_reason(cfg, spec, row)
            if reason is not None:
                end = reason
                break
    except RuntimeError as exc:
        raise EpisodeError(f"{eid}: Drake simulation failed: {str(exc).splitlines()[0]}") from exc

    steps = {key: np.asarray([r[key] for r in rows]) for key in rows[0]}
    steps["t_ns"] = steps["t_ns"].astype(np.int64)
    X = steps["X_WE_cmd"]
    steps["action_E"] = np.array([_action(X[i], X[i + 1]) for i in range(len(X) - 1)]).reshape(-1, 6)
    return PushResult(steps, end, d, time.perf_counter() - t_wall, clock["k"])


def _check(cfg: PushConfig, spec: PushSpec, row: dict, k: int) -> None:
    """Raise EpisodeError when the state at step k diverged or the block toppled."""
    eid = spec.episode_id
    for key in ("X_WB", "X_WE", "sponge_vertices_W", "F_Bc_W", "f_env_W"):
        if not np.all(np.isfinite(row[key])):
            raise EpisodeError(f"{eid}: simulation diverged at step {k} (non-finite {key})")
    s = cfg.sponge_size
    centre = row["X_WE"][:3, :3] @ np.array([0.0, 0.0, s / 2]) + row["X_WE"][:3, 3]
    far = float(np.max(np.linalg.norm(row["sponge_vertices_W"] - centre, axis=1)))
    if far > 1.5 * s:
        raise EpisodeError(f"{eid}: simulation diverged at step {k} (a sponge vertex is {far * 1e3:.1f} mm "
                           f"from the sponge centre)")
    R = row["X_WB"][:3, :3]
    tilt = math.atan2(R[0, 2], R[0, 0])  # about +y
    if abs(tilt) > cfg.max_tilt or row["block_rate"] > cfg.topple_rate or row["X_WB"][2, 3] < -0.01:
        raise EpisodeError(f"{eid}: block toppled at step {k} (tilt {math.degrees(tilt):.1f} deg, max_tilt "
                           f"{math.degrees(cfg.max_tilt):.1f}; turning {row['block_rate']:.2f} rad/s, topple_rate "
                           f"{cfg.topple_rate:g})")


def simulate_push_isolated(cfg: PushConfig, spec: PushSpec, workdir: Path,
                           timeout_s: float | None = None) -> PushResult:
    """:func:`simulate_push` in a forked child process: a Drake abort or hang is that episode's EpisodeError."""
    return run_isolated(lambda: simulate_push(cfg, spec, workdir), spec.episode_id, timeout_s)


#: steps.npz: name -> (dtype, shape with N+1 steps "S", N actions "N", V sponge vertices, K object
#: vertices). The reader's table is the contract (the ingester checks every member against it).
STEP_FIELDS = STEPS


def write_push_episode(root: Path, cfg: PushConfig, spec: PushSpec, res: PushResult) -> Path:
    """Write ``<root>/<episode_id>/`` (docs/deformable-rigid.md) atomically: a temporary folder, then a rename."""
    import yaml

    from contactkit.sim.fem_press import _drake_version
    from contactkit.sim.raw_writer import _yaml_dumper

    root = Path(root)
    d = root / spec.episode_id
    if d.exists() and any(d.iterdir()):
        raise ContactkitError(f"{d} already exists and is not empty")
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".tmp-{spec.episode_id}-{uuid.uuid4().hex[:8]}"
    try:
        fem = tmp / "fem"
        fem.mkdir(parents=True)
        s = cfg.sponge_size
        v_E, tets = cube_tet_mesh(s, cfg.cells, center=(0.0, 0.0, s / 2))
        write_vtk_tets(fem / "sponge_nominal.vtk", v_E, tets, "sponge nominal tet mesh, m, frame E")
        V_B, faces = _prism(spec.polygon_B, cfg.depth)
        write_vtk_polydata(fem / "object.vtk", V_B, faces, title="block surface, m, frame B")
        np.savez(fem / "steps.npz", **{k: np.asarray(res.steps[k], dtype=STEP_FIELDS[k][0]) for k in STEP_FIELDS})
        n_act = len(res.steps["action_E"])
        meta = {
            "schema_version": 1, "episode_id": spec.episode_id, "kind": "fem_push", "task": spec.primitive,
            "tool": "sponge_46mm", "language": "",
            "simulator": {"name": "drake", "version": _drake_version(), "time_step": cfg.time_step,
                          "contact_approximation": "sap", "sim_steps": res.sim_steps, "actions": n_act,
                          "end_reason": res.end_reason, "wall_s": round(res.wall_s, 3),
                          "block_joint": "planar" if cfg.planar else "free"},
            "material": {"youngs_modulus": cfg.youngs_modulus, "poissons_ratio": cfg.poissons_ratio,
                         "mass_density": cfg.mass_density, "stiffness_damping": cfg.stiffness_damping,
                         "tool_friction": cfg.tool_friction},
            "sponge": {"shape": "cube", "size": s, "cells": cfg.cells, "frame": "E",
                       "extent_E": [[-s / 2, -s / 2, 0.0], [s / 2, s / 2, s]]},
            "object": {"shape": spec.shape, "params": spec.params, "depth": cfg.depth, "mass": spec.mass,
                       "com_B": spec.com_B, "friction": spec.friction, "polygon_B": spec.polygon_B,
                       "contact_sphere_radius": cfg.sphere_radius, "X_WB0": spec.X_WB0},
            "table": {"top_z": 0.0, "half_extent": cfg.table_half_extent, "friction": spec.friction,
                      "normal_W": [0.0, 0.0, 1.0]},
            "policy": {"primitive": spec.primitive, "seed": spec.seed, "index": spec.index,
                       "pivot_vertex": spec.pivot_vertex if spec.pivot_vertex >= 0 else None,
                       "d": res.d if spec.primitive == "pivot" else None,
                       "noise": {"translation": cfg.noise[0], "rotation": cfg.noise[1]},
                       "X_WE0": spec.X_WE0, "gap": spec.gap, "press": spec.press, "speed": cfg.speed,
                       "settle": cfg.settle, "step_size": cfg.step_size, "arc_step": cfg.arc_step,
                       "max_actions": cfg.max_actions},
        }
        with open(tmp / "episode.yaml", "w") as f:
            yaml.dump(to_plain(meta), f, Dumper=_yaml_dumper(), sort_keys=False)
        if d.exists():
            d.rmdir()  # empty (checked above)
        os.rename(tmp, d)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return d


def generate_push_episode(out_dir: Path, index: int, seed: int, cfg: PushConfig | Mapping | None = None) -> Path:
    """Sample, simulate (in this process) and write episode ``index`` of generation ``seed``."""
    return _generate(out_dir, index, seed, cfg, isolated=False)


def generate_push_episode_isolated(out_dir: Path, index: int, seed: int, cfg: PushConfig | Mapping | None = None,
                                   timeout_s: float | None = None) -> Path:
    """:func:`generate_push_episode` with the simulation in a forked child (a Drake abort → EpisodeError)."""
    return _generate(out_dir, index, seed, cfg, isolated=True, timeout_s=timeout_s)


def _generate(out_dir, index, seed, cfg, isolated, timeout_s=None) -> Path:
    if not isinstance(cfg, PushConfig):
        cfg = PushConfig.from_mapping(cfg)
    cfg.validate()
    spec = sample_push(cfg, seed, index)
    with tempfile.TemporaryDirectory(prefix="ck-push-") as work:
        if isolated:
            res = simulate_push_isolated(cfg, spec, Path(work), timeout_s)
        else:
            res = simulate_push(cfg, spec, Path(work))
    return write_push_episode(Path(out_dir), cfg, spec, res)


def generate_pushes(out: Path | str, episodes: int = 3, shape: str = "all", primitive: str = "all", seed: int = 0,
                    executor: str = "local", workers: int | None = None, overrides: Sequence[str] = ()):
    """Run the ``fem_push_generate`` pipeline job: ``episodes`` pushes/pivots into ``out``
    (``contactkit sim push``). ``shape``: rectangle | triangle | pentagon | all; ``primitive``: push |
    pivot | all (alternating). One episode per unit, so a killed run resumes and ``executor="ray"``
    scales out; a failed or toppled episode is quarantined in ``out/errors.jsonl`` while the others
    complete. Returns the job's report.
    """
    if shape != "all" and shape not in SHAPES:
        raise ContactkitError(f"shape {shape!r}: expected one of {', '.join(SHAPES)} or all")
    if primitive != "all" and primitive not in PRIMITIVES:
        raise ContactkitError(f"primitive {primitive!r}: expected one of {', '.join(PRIMITIVES)} or all")
    shapes = list(SHAPES) if shape == "all" else [shape]
    job_overrides = [f"out={out}", f"generate_push.episodes={episodes}", f"generate_push.seed={seed}",
                     f"generate_push.push.shapes=[{','.join(shapes)}]",
                     f"generate_push.push.primitive={'both' if primitive == 'all' else primitive}",
                     f"executor={executor}", *overrides]
    if workers is not None:
        job_overrides.append(f"workers={workers}")
    from contactkit.pipeline import jobs

    return jobs.run("fem_push_generate", job_overrides)

