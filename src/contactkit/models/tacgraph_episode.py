"""TacGraph's inputs from one recorded poke episode (a ``tacgraph`` sample, docs/tactile.md) and the three
tactile models: what ``contactkit estimate tacgraph`` and the results page (docs/results/tacgraph.md) share.

The models are runners with a ``run(output_set, inputs) -> dict`` method (the serve runtime's onnxruntime
runners: no torch). Frames: the first grasp's first frame is t = 0 (the tactile cloud from ``tactile_depth``
on both sensors; the visual cloud in G, ``g_v⁻¹ P^V`` with g_v the gripper pose at the cloud's own frame, where
the object still sits at its rest pose); every later frame of that grasp is one step (δ_t from
``tactile_displacement``, w_t and b_t from ``tactile_wrench``). The grid SDFs come from the sample's meshes
(open3d, offline) at the spacings below, or from a folder where an earlier run saved them.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactkit.errors import ContactkitError

OBJECT_SPACING_M = 1e-3
"""The object's grid SDF spacing."""
ENV_SPACING_M = 2e-3
"""The environment's grid SDF spacing."""
OBJECT_POINTS = 500
"""h2's points on the object surface (P^obj), sampled with seed 0."""
BATCH = 64  # the tactile families' largest predict batch


def grid_sdf(vertices, faces, spacing: float, sdf_dir: Path | None, what: str):
    """A grid SDF of a mesh: loaded from ``sdf_dir`` when a run saved the same mesh there, else built (open3d)
    and saved there."""
    from contactkit.geometry.grid_sdf import GridSDF

    h = hashlib.sha256(np.ascontiguousarray(vertices, "<f8").tobytes())
    h.update(np.ascontiguousarray(faces, "<i8").tobytes())
    h.update(repr(spacing).encode())
    path = None if sdf_dir is None else Path(sdf_dir) / f"{what}-{h.hexdigest()[:16]}.npz"
    if path is not None and path.is_file():
        return GridSDF.load(path)
    grid = GridSDF.from_mesh(vertices, faces, spacing=spacing, padding=0.01, source=f"{what} sha256 {h.hexdigest()}")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        grid.save(path)
    return grid


@dataclass
class EpisodeInputs:
    """What the estimator is given for one episode (every array in G = the dataset's P, or W)."""

    episode: str
    t0: int
    """The frame of t = 0 (the first grasped frame)."""
    frames: np.ndarray
    """The frames of steps 1..n."""
    tactile: np.ndarray
    """P^T (N_T, 3) in G at t = 0, both sensors."""
    visual: np.ndarray
    """P^V (N_V, 3) in G, from its own frame (before any contact: the object at its rest pose; N_V may be 0)."""
    g: np.ndarray
    """(n, 4, 4) X_WG of the steps."""
    deltas: np.ndarray
    """(n, 4, 4) δ_t of the displacement model."""
    wrenches: np.ndarray
    """(n, 6) w_t of the wrench model."""
    contact: np.ndarray
    """(n,) b_t of the wrench model."""
    tactile_raw: int = 0
    """How many points the depth model gave on both sensors (before ``max_tactile_points``)."""


def _batched(runner, inputs: dict, n: int) -> dict:
    outs = [runner.run("rollout", {k: v[i:i + BATCH] for k, v in inputs.items()}) for i in range(0, n, BATCH)]
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def episode_inputs(sample: dict, episode: str, depth, disp, wrench,
                   max_tactile_points: int | None = None) -> EpisodeInputs:
    """Run the three tactile models on a ``tacgraph`` sample (a dict of its fields).

    ``max_tactile_points``: keep at most this many points of P^T, half from each sensor (a seeded uniform
    subsample of each sensor's cloud; a sensor with fewer keeps all of its own); None keeps every point. At
    160×120 a grasp's patch de-projects to about 10 000 points a sensor, and ICP and h1 cost grow with them."""
    s = sample
    grasped = np.asarray(s["grasped"], bool)
    if not grasped.any():
        raise ContactkitError(f"{episode}: the gripper never holds the object")
    t0 = int(np.flatnonzero(grasped)[0])
    end = t0 + (int(np.flatnonzero(~grasped[t0:])[0]) if (~grasped[t0:]).any() else len(grasped) - t0)
    frames = np.arange(t0 + 1, end)
    g = np.asarray(s["g"], np.float64)
    clouds, n_raw = [], 0
    for k, side in enumerate(("left", "right")):
        out = depth.run("rollout", {"image": s[f"images_{side}"][t0:t0 + 1], "reference": s[f"reference_{side}"][None],
                                    "X_PG": s["X_PG"][t0:t0 + 1, k], "gel_size_m": s["gel_size_m"][None, k],
                                    "image_axes_G": s["image_axes_G"][None, k]})
        cloud = np.asarray(out["points"], np.float64).reshape(-1, 3)
        n_raw += len(cloud)
        if max_tactile_points is not None and len(cloud) > max_tactile_points // 2:
            keep = np.random.default_rng(k).choice(len(cloud), max_tactile_points // 2, replace=False)
            cloud = cloud[np.sort(keep)]
        clouds.append(cloud)
    visual = np.zeros((0, 3))
    if len(s["visual_points"]):
        # P^V is recorded in W at its own frame (the poke episodes': just before the first poke, after the
        # lift): into P with the gripper pose of that frame, where the object still sits at its rest pose
        t_v = int(s["visual_t_ns"])
        hit = np.flatnonzero(np.asarray(s["t_ns"], np.int64) == t_v)
        if not len(hit):
            raise ContactkitError(f"{episode}: the visual cloud's stamp {t_v} ns is none of the episode's frames")
        k_v = int(hit[0])
        if not grasped[k_v]:
            raise ContactkitError(f"{episode}: the visual cloud was taken while the gripper did not hold the object")
        Gv = np.linalg.inv(g[k_v])
        visual = np.asarray(s["visual_points"], np.float64) @ Gv[:3, :3].T + Gv[:3, 3]
    n = len(frames)
    images = {"image_left": s["images_left"][frames], "image_right": s["images_right"][frames],
              "reference_left": np.repeat(s["reference_left"][None], n, 0),
              "reference_right": np.repeat(s["reference_right"][None], n, 0),
              # the grasp-start frames (t0: g_0 of δ_t); a model that does not read them ignores them
              "start_left": np.repeat(s["images_left"][t0][None], n, 0),
              "start_right": np.repeat(s["images_right"][t0][None], n, 0)}
    deltas = _batched(disp, images, n)["delta_T"] if n else np.zeros((0, 4, 4))
    w_out = _batched(wrench, images, n) if n else {"wrench": np.zeros((0, 6)), "contact": np.zeros(0, bool)}
    return EpisodeInputs(episode, t0, frames, np.vstack(clouds), visual, g[frames],
                         np.asarray(deltas, np.float64), np.asarray(w_out["wrench"], np.float64),
                         np.asarray(w_out["contact"], bool), n_raw)


def episode_geometry(sample: dict, sdf_dir: Path | None = None):
    """(object grid SDF in O, environment grid SDF in W, P^obj (OBJECT_POINTS, 3) in O) of a sample."""
    from contactkit.geometry.sdf import sample_surface

    s = sample
    obj_v, obj_f = np.asarray(s["object_vertices"], np.float64), np.asarray(s["object_faces"], np.int64)
    X_WN = np.asarray(s["X_WN"], np.float64)
    env_v = np.asarray(s["environment_vertices"], np.float64) @ X_WN[:3, :3].T + X_WN[:3, 3]
    object_sdf = grid_sdf(obj_v, obj_f, OBJECT_SPACING_M, sdf_dir, "object")
    env_sdf = grid_sdf(env_v, np.asarray(s["environment_faces"], np.int64), ENV_SPACING_M, sdf_dir, "environment")
    points, _ = sample_surface(obj_v, obj_f, OBJECT_POINTS, 0)
    return object_sdf, env_sdf, points
