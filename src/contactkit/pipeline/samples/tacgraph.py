"""Samples of kind ``tacgraph`` (thesis 6.3.2, 6.5.2): one per labelled poke episode, every frame, with the
meshes, the visual cloud and the label trajectory. Fields: :mod:`contactkit.datasets.tacgraph`."""

from __future__ import annotations

from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.catalog import SAMPLE_BUILDERS
from contactkit.datasets.tacgraph import DEFAULT_TASKS
from contactkit.datasets.tactile_common import ENVIRONMENT_CODES, code
from contactkit.errors import EpisodeError
from contactkit.pipeline.samples.tactile_common import SIDES, open_tactile

__all__ = ["build_samples"]


def _visual_cloud(group) -> tuple[np.ndarray, int]:
    """The first scene-camera cloud (W), NaNs dropped on ingest, and its stamp; (0, 3) and -1 without one."""
    if "camera_scene_points" not in group or not group["camera_scene_points/t"].shape[0]:
        return np.zeros((0, 3), np.float32), -1
    c = group["camera_scene_points"]
    off = np.asarray(c["offsets"][:2], np.int64)
    return np.asarray(c["points"][int(off[0]):int(off[1])], np.float32), int(c["t"][0])


@SAMPLE_BUILDERS.register("tacgraph")
def build_samples(group, labels, config: Mapping[str, Any]) -> Iterator[dict]:
    ep = open_tactile(group, labels, config, DEFAULT_TASKS)
    if not ep.wanted:
        return
    grasp = ep.label("grasp")
    if not (grasp >= 0).any():
        raise EpisodeError(f"{ep.eid}: a tacgraph episode needs a grasp; the gripper never holds the object")
    first = int(np.flatnonzero(grasp >= 0)[0])
    o_r = ep.label("o_r")[first]
    points, t_cloud = _visual_cloud(group)
    cal = [ep.calibration(s) for s in SIDES]
    t = ep.label("t")
    env = ep.meta["environment"]
    yield {
        "t_ns": t.astype(np.int64), "g": ep.label("g").astype(np.float64),
        "width": ep.label("width").astype(np.float32),
        "X_PG": np.stack([ep.X_PG(k) for k in range(len(t))]),
        "gel_size_m": np.stack([c[0] for c in cal]), "image_axes_G": np.stack([c[1] for c in cal]),
        "images_left": ep.frames("left"), "images_right": ep.frames("right"),
        "reference_left": ep.frame("left", 0), "reference_right": ep.frame("right", 0),
        "visual_points": points, "visual_t_ns": np.int64(t_cloud),
        "object": np.int64(ep.object_code), "environment": np.int64(code(ENVIRONMENT_CODES, env.get("name"))),
        "object_vertices": np.asarray(group["mesh_object/vertices"][:], np.float64),
        "object_faces": np.asarray(group["mesh_object/faces"][:], np.int32),
        "environment_vertices": np.asarray(group["mesh_environment/vertices"][:], np.float64),
        "environment_faces": np.asarray(group["mesh_environment/faces"][:], np.int32),
        "X_WN": np.asarray(env["X_WN"], np.float64),
        "grasped": ep.label("grasped").astype(bool), "contact": ep.label("contact").astype(bool),
        "wrench": ep.label("w").astype(np.float32), "contact_point": ep.label("c").astype(np.float64),
        "contact_force": ep.label("f").astype(np.float32), "o_r": o_r.astype(np.float64),
        "X_WO_fixture": np.asarray(ep.meta["object"]["X_WO"], np.float64),
    }
