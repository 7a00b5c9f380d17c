"""FEM presses of a sponge into terrain with Drake (thesis 4.4.3.1): the raw source of NDCF.

Stands in for the Isaac Gym data collection of 4.4.3.1: a 46 mm cube sponge
(E = 1.1e4 Pa, ν = 0.1, 30 kg/m³) fixed to a wrist, pressed 3–10 mm past
first contact into a box, a random curved surface or a random ridge terrain,
with a random wrist orientation (±0.3 rad about each axis) and a random
offset so that contacts happen near edges too. One press is one raw episode
(``kind: fem_press``, docs/ndcf.md): ``episode.yaml`` plus a ``fem/`` folder
with the nominal and deformed tet meshes, the terrain, Drake's contact
surfaces with their forces, and the wrist wrench.

Simulation (pydrake ``DeformableModel``, SAP; traps in shared/LIBRARIES.md):

- the wrist is a rigid body on a chain of six actuated joints (x, y, z
  prismatic, then z, y, x revolute: ``X_WE = p · Rz·Ry·Rx``), each driven by
  the plant's *implicit* PD (an explicit PD force diverges at useful gains);
- the sponge's mount face (E's z = 0 plane) is welded to the wrist with
  ``AddFixedConstraint``; the terrain is a rigid ``Box`` or a closed triangle
  ``Mesh`` (a ``HalfSpace`` is ignored by deformable contact);
- the wrist descends straight down (−z of W) from 2 mm above the first
  contact, computed from the geometry, to ``depth`` below it and holds there
  until the sponge is at rest.

Frame E: centre of the mount face, +z pointing into the sponge; the sponge
occupies ``[-s/2, s/2]² × [0, s]`` in E. The wrist wrench is computed from
the actuation, not from the contact forces: at rest the generalised forces
balance, ``τ_PD + τ_g + J_Eᵀ F_mount = 0`` (J_E the spatial velocity Jacobian
of E, ``F_mount`` the spatial force the sponge exerts on the wrist at Eo), and
the tool's own weight is removed as an F/T bias would be. The Done-when test
checks it against the total contact force Drake reports.

Generation runs through the pipeline runner (job ``fem_generate``, stage
``generate``: one press per unit), so a long generation resumes after a
crash and scales out on Ray; :func:`generate_presses` runs it (``contactkit sim press``).
"""

from __future__ import annotations

import hashlib
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.sources.meta import to_plain
from contactkit.sim.fem_common import add_pd_chain, add_welded_sponge, run_isolated
from contactkit.sim.fem_mesh import (
    TERRAINS,
    Terrain,
    cube_tet_mesh,
    heightfield_prisms,
    heightfield_solid,
    prism_obj,
    sample_terrain,
    write_vtk_polydata,
    write_vtk_tets,
)

__all__ = [
    "PressConfig",
    "PressSpec",
    "PressResult",
    "sample_press",
    "first_contact_gap",
    "simulate_press",
    "simulate_press_isolated",
    "check_press_result",
    "write_press_episode",
    "press_episode_id",
    "run_press",
    "terrain_of",
    "generate_presses",
    "GRAVITY",
]

GRAVITY = 9.81
_JOINTS = ("px", "py", "pz", "rz", "ry", "rx")


@dataclass(frozen=True)
class PressConfig:
    """Settings of a press generation (the ``generate`` stage config)."""

    sponge_size: float = 0.046
    """Side of the cube sponge, m (4.4.3.1)."""
    cells: int = 5
    """Tet-grid cells per sponge edge: (cells+1)^3 vertices (5: 216, ~0.1 s per 10 ms step)."""
    youngs_modulus: float = 1.1e4
    """E, Pa (system-identified in Fig. 4.5)."""
    poissons_ratio: float = 0.1
    """ν (a porous sponge barely bulges)."""
    mass_density: float = 30.0
    """kg/m³."""
    stiffness_damping: float = 0.02
    """Rayleigh stiffness damping, s: lets the sponge come to rest quickly."""
    friction: float = 0.5
    """Coulomb friction between sponge and terrain."""
    time_step: float = 0.01
    """Drake discrete step, s."""
    approach: float = 0.002
    """Start this far (m) above the first contact."""
    depth_range: tuple[float, float] = (0.003, 0.010)
    """Press depth past first contact, m (uniform)."""
    angle_range: float = 0.3
    """Wrist orientation offset, rad, uniform per axis about the nominal E (z down)."""
    offset_range: float = 0.02
    """Wrist x/y offset, m, uniform: lets contacts happen near terrain edges."""
    speed: float = 0.05
    """Wrist descent speed, m/s."""
    hold: float = 0.15
    """Time held at depth before the state is recorded, s."""
    rest_speed: float = 5e-3
    """A press whose fastest vertex moves faster than this at the end (m/s) did not settle: quarantined."""
    wrist_mass: float = 0.5
    """Mass of the wrist body, kg (its weight is removed from the actuation)."""
    gains_translation: tuple[float, float] = (2e4, 300.0)
    """Implicit PD gains (N/m, N·s/m) of the prismatic wrist joints."""
    gains_rotation: tuple[float, float] = (200.0, 5.0)
    """Implicit PD gains (N·m/rad, N·m·s/rad) of the revolute wrist joints."""
    terrain_grid: int = 48
    """Cells per side of the curves/ridges heightfield mesh written to fem/terrain.vtk."""
    terrain_cell: float = 0.0025
    """Grid spacing (m) of the convex prisms Drake collides with (curves/ridges)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "PressConfig":
        out = _from_mapping(cls, cfg, what="press config", tuples=True)
        out.validate()
        return out

    def validate(self) -> None:
        """Raise ContactkitError for settings Drake would reject.

        Drake checks material parameters with a C++ assertion that aborts the
        process, so they are checked here first.
        """
        problems = []
        if not self.youngs_modulus > 0:
            problems.append(f"youngs_modulus must be > 0 Pa, got {self.youngs_modulus}")
        if not -1.0 < self.poissons_ratio < 0.5:
            problems.append(f"poissons_ratio must lie in (-1, 0.5), got {self.poissons_ratio}")
        if not self.mass_density > 0:
            problems.append(f"mass_density must be > 0 kg/m^3, got {self.mass_density}")
        if self.cells < 1 or not self.sponge_size > 0 or not self.time_step > 0:
            problems.append("cells >= 1, sponge_size > 0 and time_step > 0 are required")
        if not 0 <= self.depth_range[0] <= self.depth_range[1]:
            problems.append(f"depth_range must be 0 <= lo <= hi, got {self.depth_range}")
        if problems:
            raise ContactkitError("press config: " + "; ".join(problems))


@dataclass(frozen=True)
class PressSpec:
    """One press: where the wrist goes and into what (all drawn by :func:`sample_press`).

    X_WE0: (4, 4) float64 wrist pose at the start (m, W); depth: press depth past
    first contact (m); gap: wrist travel from the start to first contact (m).
    """

    episode_id: str
    terrain: Terrain
    X_WE0: np.ndarray
    depth: float
    gap: float
    seed: int
    index: int


@dataclass
class PressResult:
    """What a press leaves at rest (all in W unless named otherwise).

    vertices_W: (V, 3) deformed sponge vertices, m; vertex_speed: (V,) m/s;
    X_WE: (4, 4) realised wrist pose; w_E: (6,) wrench [f, τ] the terrain exerts
    on the sponge, in E about Eo, from the actuation (N, N·m);
    contacts: per contact surface ``{"vertices" (M, 3), "polygons" [[i…]],
    "F_Ac_W" (6,) [f, τ] on the sponge at the centroid C, "p_WC" (3,), "area"}``.
    """

    vertices_W: np.ndarray
    vertex_speed: np.ndarray
    X_WE: np.ndarray
    w_E: np.ndarray
    contacts: list[dict]
    t_rest: float
    wall_s: float
    steps: int
    wrist_tracking_error: float


def press_episode_id(index: int) -> str:
    return f"press_{index:05d}"


def _rng(seed: int, index: int) -> np.random.Generator:
    digest = hashlib.sha256(f"fem_press:{seed}:{index}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


def _rpy_of(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) with R = Rz(yaw)·Ry(pitch)·Rx(roll) (the revolute chain's order)."""
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def sponge_lower_envelope(X_WE: np.ndarray, size: float, xy: np.ndarray) -> np.ndarray:
    """z (m, W) where an upward vertical ray at each (x, y) enters the sponge; +inf where it misses.

    xy: (N, 2) m in W. The sponge is the convex box ``[-s/2, s/2]² × [0, s]`` in E
    (slab test in E).
    """
    R, p = X_WE[:3, :3], X_WE[:3, 3]
    lo, hi = np.array([-size / 2, -size / 2, 0.0]), np.array([size / 2, size / 2, size])
    z0 = p[2] - 2 * size
    o_W = np.column_stack([xy, np.full(len(xy), z0)])
    o_E = (o_W - p) @ R  # R^T (o - p)
    d_E = R[2, :]  # R^T e_z
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o_E) / d_E
        t2 = (hi - o_E) / d_E
    tmin = np.where(np.abs(d_E) < 1e-12, np.where((o_E >= lo) & (o_E <= hi), -np.inf, np.inf), np.minimum(t1, t2))
    tmax = np.where(np.abs(d_E) < 1e-12, np.where((o_E >= lo) & (o_E <= hi), np.inf, -np.inf), np.maximum(t1, t2))
    t_in, t_out = tmin.max(axis=1), tmax.min(axis=1)
    return np.where(t_in <= t_out, z0 + t_in, np.inf)


def first_contact_gap(X_WE: np.ndarray, size: float, terrain: Terrain, spacing: float = 2.5e-4) -> float:
    """How far (m) the sponge at ``X_WE`` can move straight down before touching the terrain.

    Exact at the sample points of a ``spacing`` grid under the sponge's
    footprint (the terrain is a height function, the sponge convex), so it is
    within about slope × spacing of the true gap.
    """
    corners = np.array([[x, y, z] for x in (-size / 2, size / 2) for y in (-size / 2, size / 2) for z in (0, size)])
    c_W = corners @ X_WE[:3, :3].T + X_WE[:3, 3]
    gx = np.arange(c_W[:, 0].min(), c_W[:, 0].max() + spacing, spacing)
    gy = np.arange(c_W[:, 1].min(), c_W[:, 1].max() + spacing, spacing)
    X, Y = np.meshgrid(gx, gy)
    xy = np.column_stack([X.ravel(), Y.ravel()])
    env = sponge_lower_envelope(X_WE, size, xy)
    hit = np.isfinite(env)
    if not hit.any():
        raise EpisodeError("first_contact_gap: the sponge has no footprint (degenerate pose)")
    return float(np.min(env[hit] - terrain.height(xy[hit, 0], xy[hit, 1])))


def sample_press(cfg: PressConfig, terrain_kind: str, seed: int, index: int) -> PressSpec:
    """Draw press ``index`` of generation ``seed`` (deterministic in both)."""
    if terrain_kind not in TERRAINS:
        raise ContactkitError(f"terrain {terrain_kind!r} unknown; known: {', '.join(TERRAINS)}")
    rng = _rng(seed, index)
    terrain = sample_terrain(terrain_kind, rng)
    a = rng.uniform(-cfg.angle_range, cfg.angle_range, 3)
    # Nominal E: +z pointing down into the terrain (Rx(π)), then the random offset.
    R_WE = _rot(0, math.pi) @ _rot(0, a[0]) @ _rot(1, a[1]) @ _rot(2, a[2])
    xy = rng.uniform(-cfg.offset_range, cfg.offset_range, 2)
    X = np.eye(4)
    X[:3, :3] = R_WE
    X[:3, 3] = [xy[0], xy[1], 0.0]
    # Lift the wrist so the sponge sits `approach` above the terrain.
    X[2, 3] = cfg.approach - first_contact_gap(X, cfg.sponge_size, terrain)
    gap = first_contact_gap(X, cfg.sponge_size, terrain)
    depth = float(rng.uniform(*cfg.depth_range))
    return PressSpec(press_episode_id(index), terrain, X, depth, gap, seed, index)


def _reach_xy(spec: PressSpec, size: float, margin: float = 0.008) -> tuple[np.ndarray, np.ndarray]:
    """x/y rectangle (m, W) the sponge can touch during the press: its footprint plus a bulge margin."""
    corners = np.array([[x, y, z] for x in (-size / 2, size / 2) for y in (-size / 2, size / 2) for z in (0, size)])
    c_W = corners @ spec.X_WE0[:3, :3].T + spec.X_WE0[:3, 3]
    return c_W[:, :2].min(axis=0) - margin, c_W[:, :2].max(axis=0) + margin


def simulate_press(cfg: PressConfig, spec: PressSpec, workdir: Path) -> PressResult:
    """Run one press in Drake and return its state at rest.

    workdir: where the sponge VTK and terrain OBJ that Drake reads are written.
    Raises EpisodeError when Drake fails (bad material, solver failure) or the
    result diverges (see :func:`check_press_result`).
    """
    import time

    from pydrake.common import MemoryFile
    from pydrake.geometry import AddContactMaterial, Box, Convex, InMemoryMesh, ProximityProperties
    from pydrake.math import RigidTransform
    from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
    from pydrake.multibody.tree import JacobianWrtVariable
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    t_wall = time.perf_counter()
    workdir = Path(workdir)
    s = cfg.sponge_size
    v_E, tets = cube_tet_mesh(s, cfg.cells, center=(0.0, 0.0, s / 2))
    sponge_vtk = write_vtk_tets(workdir / "sponge_nominal.vtk", v_E, tets)

    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=cfg.time_step,
                                                      discrete_contact_approximation="sap"), builder)
    friction = CoulombFriction(cfg.friction, cfg.friction)
    tprops = ProximityProperties()
    AddContactMaterial(friction=friction, properties=tprops)
    terrain = spec.terrain
    if terrain.kind == "box":
        p = terrain.params
        plant.RegisterCollisionGeometry(
            plant.world_body(), RigidTransform([p["cx"], p["cy"], terrain.base / 2]),
            Box(2 * p["hx"], 2 * p["hy"], -terrain.base), "terrain", tprops)
    else:
        # Convex pieces under the sponge's reach: Drake would collide with a Mesh's convex hull.
        lo_xy, hi_xy = _reach_xy(spec, s)
        for k, prism in enumerate(heightfield_prisms(terrain, lo_xy, hi_xy, cfg.terrain_cell)):
            shape = Convex(InMemoryMesh(mesh_file=MemoryFile(prism_obj(prism), ".obj", f"terrain_{k}.obj")))
            plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(), shape, f"terrain_{k}", tprops)

    # x, y, z prismatic, then z, y, x revolute: X_WE = p · Rz·Ry·Rx.
    joints = [(name, "prismatic", np.eye(3)[i], cfg.gains_translation) for i, name in enumerate(_JOINTS[:3])]
    joints += [(name, "revolute", np.eye(3)[{"rz": 2, "ry": 1, "rx": 0}[name]], cfg.gains_rotation)
               for name in _JOINTS[3:]]
    wrist = add_pd_chain(plant, joints, cfg.wrist_mass)
    dm = plant.mutable_deformable_model()
    try:
        body_id = add_welded_sponge(plant, sponge_vtk, spec.X_WE0, wrist, youngs_modulus=cfg.youngs_modulus,
                                    poissons_ratio=cfg.poissons_ratio, mass_density=cfg.mass_density,
                                    stiffness_damping=cfg.stiffness_damping, friction=friction,
                                    size=s, cells=cfg.cells)
        plant.Finalize()
        diagram = builder.Build()
        sim = Simulator(diagram)
        ctx = sim.get_mutable_context()
        pc = plant.GetMyMutableContextFromRoot(ctx)
        roll, pitch, yaw = _rpy_of(spec.X_WE0[:3, :3])
        q0 = np.r_[spec.X_WE0[:3, 3], yaw, pitch, roll]
        plant.SetPositions(pc, q0)
        desired = plant.get_desired_state_input_port(wrist.model_instance())
        travel = spec.gap + spec.depth
        t_move = travel / cfg.speed
        n_steps = int(math.ceil((t_move + cfg.hold) / cfg.time_step))
        for k in range(1, n_steps + 1):
            t = k * cfg.time_step
            q_d = q0.copy()
            q_d[2] -= travel * min(1.0, t / t_move)
            v_d = np.zeros(6)
            v_d[2] = -cfg.speed if t < t_move else 0.0
            desired.FixValue(pc, np.r_[q_d, v_d])
            sim.AdvanceTo(t)
        q = plant.GetPositions(pc)
        X_WE = plant.EvalBodyPoseInWorld(pc, wrist).GetAsMatrix4()
        verts = np.asarray(dm.GetPositions(pc, body_id)).T.copy()
        speed = np.linalg.norm(np.asarray(dm.GetVelocities(pc, body_id)).T, axis=1)
        tau_act = plant.get_net_actuation_output_port().Eval(pc)
        tau_g = plant.CalcGravityGeneralizedForces(pc)
        J = plant.CalcJacobianSpatialVelocity(pc, JacobianWrtVariable.kV, wrist.body_frame(), np.zeros(3),
                                              plant.world_frame(), plant.world_frame())
        results = plant.get_contact_results_output_port().Eval(pc)
        sponge_gid = dm.GetGeometryId(body_id)
    except RuntimeError as exc:
        raise EpisodeError(f"{spec.episode_id}: Drake simulation failed: {str(exc).splitlines()[0]}") from exc

    # At rest τ_act + τ_g + Jᵀ F_mount = 0 (the chain has exactly six dofs, so J is square).
    F_mount = np.linalg.solve(J.T, -(tau_act + tau_g))  # [τ; f] at Eo in W, on the wrist from the sponge
    f_W, tau_W = F_mount[3:], F_mount[:3]
    # Remove the tool's weight as an F/T bias would: the sponge's weight acts at its centroid.
    m_tool = cfg.mass_density * s ** 3
    g_W = np.array([0.0, 0.0, -m_tool * GRAVITY])
    p_WEo = X_WE[:3, 3]
    p_Wcom = verts.mean(axis=0)
    f_W = f_W - g_W
    tau_W = tau_W - np.cross(p_Wcom - p_WEo, g_W)
    R_EW = X_WE[:3, :3].T
    w_E = np.r_[R_EW @ f_W, R_EW @ tau_W]

    contacts = []
    for i in range(results.num_deformable_contacts()):
        info = results.deformable_contact_info(i)
        mesh = info.contact_mesh()
        Fc = info.F_Ac_W()
        # F_Ac_W acts on body A; report it as the force on the sponge.
        sign = 1.0 if info.id_A() == sponge_gid else -1.0
        polys = [[int(mesh.element(e).vertex(j)) for j in range(mesh.element(e).num_vertices())]
                 for e in range(mesh.num_elements())]
        contacts.append({
            "vertices": np.array([mesh.vertex(j) for j in range(mesh.num_vertices())], np.float64).reshape(-1, 3),
            "polygons": polys,
            "F_Ac_W": sign * np.r_[Fc.translational(), Fc.rotational()],
            "p_WC": np.asarray(mesh.centroid(), np.float64) if mesh.num_elements() else np.zeros(3),
            "area": float(mesh.total_area()) if mesh.num_elements() else 0.0,
        })
    q_err = float(abs(q[2] - (q0[2] - travel)))
    res = PressResult(verts, speed, X_WE, w_E, contacts, n_steps * cfg.time_step,
                      time.perf_counter() - t_wall, n_steps, q_err)
    check_press_result(cfg, spec, res)
    return res


def simulate_press_isolated(cfg: PressConfig, spec: PressSpec, workdir: Path,
                            timeout_s: float | None = None) -> PressResult:
    """:func:`simulate_press` in a forked child process.

    Drake reports some failures by aborting the process (C++ assertions);
    running each press in its own process turns a crash or a hang into an
    EpisodeError for that press instead of killing the whole generation
    (:func:`contactkit.sim.fem_common.run_isolated`).
    """
    return run_isolated(lambda: simulate_press(cfg, spec, workdir), spec.episode_id, timeout_s)


def check_press_result(cfg: PressConfig, spec: PressSpec, res: PressResult) -> None:
    """Raise EpisodeError when a press diverged or did not come to rest.

    Diverged: non-finite state, or a vertex further than a sponge size from
    where the wrist carries it. Not at rest: the fastest vertex is faster
    than ``rest_speed`` (the wrench balance needs a static state).
    """
    eid = spec.episode_id
    if not (np.all(np.isfinite(res.vertices_W)) and np.all(np.isfinite(res.w_E)) and np.all(np.isfinite(res.X_WE))):
        raise EpisodeError(f"{eid}: simulation diverged (non-finite state)")
    s = cfg.sponge_size
    centre_E = np.array([0.0, 0.0, s / 2])
    centre_W = res.X_WE[:3, :3] @ centre_E + res.X_WE[:3, 3]
    far = float(np.max(np.linalg.norm(res.vertices_W - centre_W, axis=1)))
    if far > 1.5 * s:
        raise EpisodeError(f"{eid}: simulation diverged (a vertex is {far * 1e3:.1f} mm from the sponge centre)")
    vmax = float(np.max(res.vertex_speed)) if len(res.vertex_speed) else 0.0
    if not vmax <= cfg.rest_speed:
        raise EpisodeError(f"{eid}: sponge not at rest after the hold (vertex speed {vmax:.3g} m/s > "
                           f"rest_speed {cfg.rest_speed:g}); raise hold or damping")


def write_press_episode(root: Path, cfg: PressConfig, spec: PressSpec, res: PressResult) -> Path:
    """Write the raw episode ``<root>/<episode_id>/`` (docs/ndcf.md): episode.yaml + fem/."""
    import json

    import yaml

    d = Path(root) / spec.episode_id
    if d.exists() and any(d.iterdir()):
        raise ContactkitError(f"{d} already exists and is not empty")
    fem = d / "fem"
    fem.mkdir(parents=True, exist_ok=True)
    s = cfg.sponge_size
    v_E, tets = cube_tet_mesh(s, cfg.cells, center=(0.0, 0.0, s / 2))
    write_vtk_tets(fem / "sponge_nominal.vtk", v_E, tets, "sponge nominal tet mesh, m, frame E")
    write_vtk_tets(fem / "sponge_deformed.vtk", res.vertices_W, tets, "sponge deformed tet mesh at rest, m, frame W")
    V, F = heightfield_solid(spec.terrain, cfg.terrain_grid)
    write_vtk_polydata(fem / "terrain.vtk", V, F, title="terrain solid, m, frame W")
    verts, polys, sid = [], [], []
    for i, c in enumerate(res.contacts):
        base = sum(len(v) for v in verts)
        verts.append(c["vertices"])
        polys += [[base + j for j in p] for p in c["polygons"]]
        sid += [i] * len(c["polygons"])
    write_vtk_polydata(fem / "contact_surfaces.vtk",
                       np.concatenate(verts) if verts else np.zeros((0, 3)), polys,
                       cell_data={"surface": np.asarray(sid, np.float64)} if polys else None,
                       title="Drake contact surfaces at rest, m, frame W")
    contact_doc = {
        "frame": "W", "units": {"F_Ac_W": "N, N*m", "p_WC": "m", "area": "m^2"},
        "surfaces": [{"F_Ac_W": c["F_Ac_W"], "p_WC": c["p_WC"], "area": c["area"],
                      "polygons": len(c["polygons"])} for c in res.contacts],
        "total_force_W": np.sum([c["F_Ac_W"][:3] for c in res.contacts], axis=0) if res.contacts else [0.0] * 3,
    }
    (fem / "contact.json").write_text(json.dumps(to_plain(contact_doc), indent=1))
    wrench_doc = {"frame": "E", "units": "N, N*m", "order": "fx fy fz tx ty tz",
                  "about": "Eo (centre of the mount face)", "from": "wrist actuation minus wrist and tool weight",
                  "t_ns": int(round(res.t_rest * 1e9)), "w_E": res.w_E, "X_WE": res.X_WE}
    (fem / "wrench.json").write_text(json.dumps(to_plain(wrench_doc), indent=1))
    meta = {
        "schema_version": 1, "episode_id": spec.episode_id, "kind": "fem_press", "task": "press",
        "tool": "sponge_46mm", "language": "",
        # The wrench is reported in E: the "F/T sensor" of a press sits at E.
        "calibration": {"ft": {"X_EF": np.eye(4)}},
        "simulator": {"name": "drake", "version": _drake_version(), "time_step": cfg.time_step,
                      "contact_approximation": "sap", "steps": res.steps, "t_rest": res.t_rest,
                      "wall_s": round(res.wall_s, 3), "rest_speed_max": float(np.max(res.vertex_speed))},
        "material": {"youngs_modulus": cfg.youngs_modulus, "poissons_ratio": cfg.poissons_ratio,
                     "mass_density": cfg.mass_density, "stiffness_damping": cfg.stiffness_damping,
                     "friction": cfg.friction},
        "sponge": {"shape": "cube", "size": s, "cells": cfg.cells, "frame": "E",
                   "extent_E": [[-s / 2, -s / 2, 0.0], [s / 2, s / 2, s]]},
        "press": {"seed": spec.seed, "index": spec.index, "X_WE0": spec.X_WE0, "X_WE": res.X_WE,
                  "depth": spec.depth, "gap": spec.gap, "direction_W": [0.0, 0.0, -1.0],
                  "tracking_error": res.wrist_tracking_error},
        "terrain": {"kind": spec.terrain.kind, "half_extent": spec.terrain.half_extent,
                    "base": spec.terrain.base, "params": spec.terrain.params},
    }
    from contactkit.sim.raw_writer import _yaml_dumper

    with open(d / "episode.yaml", "w") as f:
        yaml.dump(to_plain(meta), f, Dumper=_yaml_dumper(), sort_keys=False)
    return d


def _drake_version() -> str:
    try:
        from importlib.metadata import version

        return version("drake")
    except Exception:  # noqa: BLE001 - version is informational
        return "unknown"


def run_press(root: Path, cfg: PressConfig, terrain_kind: str, seed: int, index: int) -> Path:
    """Sample, simulate and write press ``index``; returns the episode directory."""
    spec = sample_press(cfg, terrain_kind, seed, index)
    with tempfile.TemporaryDirectory(prefix="ck-press-") as work:
        res = simulate_press_isolated(cfg, spec, Path(work))
    return write_press_episode(root, cfg, spec, res)


def terrain_of(terrain: str, index: int) -> str:
    """The terrain of press ``index``: ``all`` cycles box, curves, ridges."""
    if terrain == "all":
        return TERRAINS[index % len(TERRAINS)]
    if terrain not in TERRAINS:
        raise ContactkitError(f"--terrain must be one of {', '.join(TERRAINS)} or all, got {terrain!r}")
    return terrain


# --------------------------------------------------------------------------- generation


def generate_presses(out: Path | str, episodes: int = 3, terrain: str = "all", seed: int = 0,
                     executor: str = "local", workers: int | None = None, overrides: Sequence[str] = ()):
    """Run the ``fem_generate`` pipeline job: ``episodes`` presses into ``out`` (``contactkit sim press``).

    One press per unit, so a killed run resumes and ``executor="ray"`` scales out; a press whose
    simulation fails or diverges is quarantined in ``out/errors.jsonl`` while the others complete.
    Returns the job's report.
    """
    job_overrides = [f"out={out}", f"generate.episodes={episodes}", f"generate.terrain={terrain}",
                     f"generate.seed={seed}", f"executor={executor}", *overrides]
    if workers is not None:
        job_overrides.append(f"workers={workers}")
    from contactkit.pipeline import jobs

    return jobs.run("fem_generate", job_overrides)
