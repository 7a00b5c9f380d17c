"""Samples of kind ``ndcf`` (thesis ch. IV): one labelled FEM press, in copies rotated about the sponge's
axis (and mirrored). Fields and settings: :mod:`contactkit.datasets.ndcf`."""

from __future__ import annotations

import math
from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.catalog import SAMPLE_BUILDERS
from contactkit.datasets.ndcf import TERRAIN_CODES, NdcfDataConfig
from contactkit.errors import EpisodeError

__all__ = ["build_samples"]


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@SAMPLE_BUILDERS.register("ndcf")
def build_samples(group, labels, config: Mapping[str, Any]) -> Iterator[dict]:
    """The trials of one press: ``rotations`` copies (twice that with ``mirror``), none when pruned (module doc)."""
    cfg = NdcfDataConfig.from_mapping(config)
    meta = dict(group.attrs.get("episode", {}))
    eid = str(meta.get("episode_id", "?"))
    if labels is None or cfg.label not in labels:
        raise EpisodeError(f"{eid}: no {cfg.label!r} label (run the ndcf_label stage first)")
    lab = labels[cfg.label]
    area = float(lab.attrs.get("contact_area_m2", 0.0))
    if area < cfg.min_contact_area:
        return
    X_WE = np.asarray(group["ee_pose/data"][0], np.float64)
    w = np.asarray(group["wrench/data"][0], np.float64)
    base = {k: lab[k][:] for k in ("query_points", "query_sdf", "surface_points", "surface_normals",
                                   "surface_contact", "surface_contact_band", "surface_contact_drake",
                                   "surface_uniform",
                                   "nominal_points", "nominal_sdf", "nominal_normals",
                                   "nominal_surface", "partial_points", "partial_camera",
                                   "mesh_vertices", "mesh_triangles")}
    terrain = TERRAIN_CODES.get(str(lab.attrs.get("terrain", "")), -1)
    copies = [(k, False) for k in range(cfg.rotations)]
    if cfg.mirror:
        copies += [(k, True) for k in range(cfg.rotations)]
    for copy, (k, mirrored) in enumerate(copies):
        a = 2 * math.pi * k / cfg.rotations
        # Copy k is the press seen from E' = E·Rz(a): a vector v_E reads v_E' = Rz(a)ᵀ v_E; a mirrored
        # copy then flips x. Points, normals and forces map by R; torques by det(R)·R.
        R = _rz(a).T
        if mirrored:
            R = np.diag([-1.0, 1.0, 1.0]) @ R
        s = dict(base)
        for name in ("query_points", "surface_points", "surface_normals", "nominal_points",
                     "nominal_normals", "partial_points", "mesh_vertices"):
            s[name] = (base[name].astype(np.float64) @ R.T).astype(np.float32)
        if mirrored:
            s["mesh_triangles"] = np.ascontiguousarray(base["mesh_triangles"][:, ::-1])
        s["wrench"] = np.r_[R @ w[:3], np.linalg.det(R) * (R @ w[3:])].astype(np.float32)
        X = X_WE.copy()
        X[:3, :3] = X_WE[:3, :3] @ R.T  # maps the copy's coordinates to W (det -1 when mirrored)
        s["X_WE"] = X
        s["rotation"] = np.asarray(copy, np.int64)
        s["rotation_angle"] = np.asarray(a, np.float32)
        s["mirrored"] = np.asarray(mirrored, bool)
        s["terrain"] = np.asarray(terrain, np.int64)
        s["contact_area"] = np.asarray(area, np.float32)
        yield s
