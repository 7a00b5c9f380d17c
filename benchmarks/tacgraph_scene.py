"""Synthetic TacGraph scenes (noiseless): a grasped box or cylinder poking a plate with a step.

Used by ``bench_tacgraph`` and the TacGraph tests; it is not the simulated tactile lab
(that one renders tactile images). Everything is known exactly: the rest pose X_GO,
per poke the gripper pose, the in-hand displacement, the contact point and force (W)
and the grasp wrench they make (G, Eq. 6.9). Frames as in docs/tacgraph.md: the fingers
close along G's y, G's z points from the wrist to the fingertips (down in W at rest).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from contactkit.geometry.grid_sdf import GridSDF
from contactkit.geometry.sdf import sample_surface
from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose
from contactkit.models.tacgraph import predicted_wrench

STEP_X = 0.03  # the step's wall, m (floor top z = 0 for x < STEP_X, step top z = STEP_TOP beyond)
STEP_TOP = 0.015
GEL_HALF = 0.012  # half side of the square gel window, m
GEL_DEPTH = 3e-4  # how deep the gel presses: a surface point within this of the gel plane is seen


def object_mesh(name: str) -> trimesh.Trimesh:
    if name == "box":
        return trimesh.creation.box(extents=(0.04, 0.03, 0.06))
    if name == "cylinder":
        return trimesh.creation.cylinder(radius=0.015, height=0.06, sections=48)
    raise ValueError(f"unknown object {name!r} (box, cylinder)")


def environment_mesh() -> trimesh.Trimesh:
    """A 0.2 m plate (top at z = 0) with a step of 15 mm for x > 30 mm, as one watertight prism."""
    prof = np.array([[-0.1, -0.02], [0.1, -0.02], [0.1, STEP_TOP], [STEP_X, STEP_TOP], [STEP_X, 0.0], [-0.1, 0.0]])
    tri = np.array([[0, 1, 4], [1, 2, 3], [1, 3, 4], [0, 4, 5]])
    m = trimesh.creation.extrude_triangulation(prof, tri, 0.2)
    v = np.asarray(m.vertices)[:, [0, 2, 1]] - [0, 0.1, 0]  # profile (x, z), extruded along y
    m = trimesh.Trimesh(v, np.asarray(m.faces)[:, ::-1], process=True)  # the axis swap mirrors: re-wind
    assert m.is_watertight and m.volume > 0
    return m


@dataclass
class Poke:
    g: np.ndarray        # X_WG
    delta: np.ndarray    # in-hand displacement (G)
    wrench: np.ndarray   # [f, τ] in G about G's origin (Eq. 6.9)
    contact: np.ndarray  # c (W)
    force: np.ndarray    # f (W), on the object


@dataclass
class Scene:
    name: str
    object_sdf: GridSDF
    env_sdf: GridSDF
    object_points: np.ndarray   # (N_P, 3) in O, h2's points
    model_points: np.ndarray    # (1000, 3) in O, for ADD
    X_GO: np.ndarray            # the true rest pose
    tactile: np.ndarray         # (N_T, 3) in G
    pokes: list = field(default_factory=list)


def grids(name: str, object_spacing: float = 1e-3, env_spacing: float = 2e-3) -> tuple[GridSDF, GridSDF]:
    mo, me = object_mesh(name), environment_mesh()
    obj = GridSDF.from_mesh(mo.vertices, mo.faces, spacing=object_spacing, padding=0.006, source=name)
    env = GridSDF.from_mesh(me.vertices, me.faces, spacing=env_spacing, source="plate_with_step",
                            lo=(-0.07, -0.06, -0.012), hi=(0.09, 0.06, 0.05))
    return obj, env


def tactile_points(mesh: trimesh.Trimesh, X_GO: np.ndarray, n: int, rng) -> np.ndarray:
    """Surface points under the two gel windows (|y_G| at the finger planes), in G."""
    P, _ = sample_surface(mesh.vertices, mesh.faces, 60_000, rng)
    Q = P @ X_GO[:3, :3].T + X_GO[:3, 3]
    wy = np.abs(Q[:, 1]).max()
    keep = (np.abs(Q[:, 1]) > wy - GEL_DEPTH) & (np.abs(Q[:, 0]) < GEL_HALF) & (np.abs(Q[:, 2]) < GEL_HALF)
    Q = Q[keep]
    return Q[rng.choice(len(Q), n, replace=len(Q) < n)]


# (gripper tilt axis-angle, about W's y so that the closing axis stays level; surface; where on it;
# force on the object in W)
POKES = [((0.0, 0.25, 0.0), "floor", (-0.02, 0.0), (0.3, -0.2, 3.0)),
         ((0.0, 0.4, 0.0), "wall", (0.0, 0.008), (-3.0, 0.3, 0.4)),
         ((0.0, -0.3, 0.0), "floor", (-0.04, 0.0), (-0.2, 0.25, 2.5)),
         ((0.0, 0.485, 0.0), "top", (0.06, 0.0), (0.25, 0.1, 3.5)),
         ((0.0, -1.15, 0.0), "wall", (-0.01, 0.007), (-2.5, -0.2, 0.3))]


def _summary(x: np.ndarray, height: np.ndarray) -> np.ndarray:
    """The summary contact point: the mean of the extreme points (an edge's midpoint for a line contact)."""
    return x[height >= height.max() - 1e-7].mean(0)


def _poke(dense: np.ndarray, X_GO: np.ndarray, tilt, surface: str, where, force) -> Poke:
    """Move the gripper (orientation from tilt) until the object's extreme point touches the surface."""
    R_WG = axis_angle_to_matrix(np.array(tilt)) @ axis_angle_to_matrix(np.array([np.pi, 0.0, 0.0]))
    # In-hand displacement: a turn about the closing axis and a slide (the gel's compliance).
    delta = make_pose(axis_angle_to_matrix(np.array([0.0, -0.015, 0.0])), np.array([3e-4, 0.0, -5e-4]))
    X_WO = make_pose(R_WG, np.zeros(3)) @ delta @ X_GO
    x = dense @ X_WO[:3, :3].T + X_WO[:3, 3]
    if surface == "wall":  # the object's +x extreme meets the step's wall; its lowest point stays above the floor
        e, low = _summary(x, x[:, 0]), x[:, 2].min()
        z = max(where[1], e[2] - low + 1e-3)
        if z > STEP_TOP - 1e-3:
            raise ValueError(f"poke {tilt}: the object cannot touch the wall without touching the floor ({z})")
        target = np.array([STEP_X, where[0], z])
    else:
        e = _summary(x, -x[:, 2])
        target = np.array([where[0], 0.0, 0.0 if surface == "floor" else STEP_TOP])
    g = make_pose(R_WG, target - e)
    f = np.asarray(force, np.float64)
    return Poke(g, delta, predicted_wrench(g, target, f), target, f)


def make_scene(name: str = "box", n_tactile: int = 300, n_object: int = 500, seed: int = 0,
               sdfs: tuple[GridSDF, GridSDF] | None = None, n_pokes: int = 5) -> Scene:
    """A grasp with a known rest pose and up to five pokes (floor, the step's wall, the step's top)."""
    rng = np.random.default_rng(seed)
    mesh = object_mesh(name)
    obj_sdf, env_sdf = sdfs or grids(name)
    X_GO = make_pose(axis_angle_to_matrix(np.array([0.0, 0.5, 0.0])), np.array([0.004, 0.0, 0.010]))
    tactile = tactile_points(mesh, X_GO, n_tactile, rng)
    P_obj, _ = sample_surface(mesh.vertices, mesh.faces, n_object, rng)
    model, _ = sample_surface(mesh.vertices, mesh.faces, 1000, rng)
    # Candidate contact points: the mesh vertices plus dense surface samples (the extreme one touches).
    dense = np.vstack([mesh.vertices, sample_surface(mesh.vertices, mesh.faces, 20_000, rng)[0]])
    pokes = [_poke(dense, X_GO, *spec) for spec in POKES[:n_pokes]]
    return Scene(name, obj_sdf, env_sdf, P_obj, model, X_GO, tactile, pokes)


def symmetries(name: str) -> list[np.ndarray]:
    """The object's proper symmetries (4x4 in O): a box's four half-turns, a cylinder's turns about z and flips."""
    half = [axis_angle_to_matrix(np.array(a) * np.pi) for a in ((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1))]
    if name == "box":
        return [make_pose(R) for R in half]
    turns = [axis_angle_to_matrix(np.array([0.0, 0.0, a])) for a in np.linspace(0, 2 * np.pi, 360, endpoint=False)]
    return [make_pose(T @ F) for T in turns for F in half[:2]]


def add_mm(model: np.ndarray, X_true: np.ndarray, X_est: np.ndarray, syms: list | None = None) -> float:
    """ADD (mean distance of the model points under the two poses), mm; the least over the object's
    symmetries where given (a half-turned box is the same box)."""
    a = model @ X_true[:3, :3].T + X_true[:3, 3]
    best = np.inf
    for S in syms or [np.eye(4)]:
        X = X_est @ S
        b = model @ X[:3, :3].T + X[:3, 3]
        best = min(best, float(np.linalg.norm(a - b, axis=1).mean() * 1e3))
    return best
