"""Geometry metrics of NDCF evaluation (thesis 4.5.2): Chamfer distance and volumetric IoU.

- :func:`chamfer_distance` is Eq. 4.3: mean squared nearest-neighbour
  distance both ways (m² in, m² out); :func:`chamfer_mm2` is what Table 4.1
  reports: both clouds downsampled to the same number of points (10 000 for
  geometry, 300 for patches), optionally by voxel downsampling first so that
  a cloud that bunches up is sampled by volume (4.5.2), in mm².
- :func:`volumetric_iou` estimates ``|A ∩ B| / |A ∪ B|`` from uniform
  samples in a box around both shapes (100 000 in 4.5.2); shapes are given
  as inside-test callables so meshes, SDF networks and tet meshes all fit.

Nearest neighbours come from open3d's KD-tree; the tests check both
metrics against an independent computation (scipy's cKDTree, exact boxes).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from contactkit.errors import ContactkitError, require

__all__ = ["nearest_sq_dist", "chamfer_distance", "chamfer_terms_mm2", "chamfer_mm2", "downsample", "volumetric_iou",
           "mesh_inside_fn"]


def nearest_sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a),) squared distance of each point of ``a`` to its nearest point of ``b``, m²."""
    o3d = require("open3d", "ndcf")

    a = np.asarray(a, np.float64).reshape(-1, 3)
    b = np.asarray(b, np.float64).reshape(-1, 3)
    if len(b) == 0:
        raise ContactkitError("nearest_sq_dist: the reference cloud is empty")
    pa, pb = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    pa.points = o3d.utility.Vector3dVector(a)
    pb.points = o3d.utility.Vector3dVector(b)
    return np.asarray(pa.compute_point_cloud_distance(pb), np.float64) ** 2


def chamfer_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Eq. 4.3: ``mean_p min_q |p-q|² + mean_q min_p |p-q|²`` (units of the inputs, squared)."""
    if len(p) == 0 or len(q) == 0:
        raise ContactkitError("chamfer_distance: both clouds need at least one point")
    return float(nearest_sq_dist(p, q).mean() + nearest_sq_dist(q, p).mean())


def downsample(points: np.ndarray, n: int, voxel: float | None = None,
               rng: np.random.Generator | int = 0) -> np.ndarray:
    """At most ``n`` points of ``points`` (m): a random subset, after voxel downsampling
    (one centroid per ``voxel``-sized cell, m) when ``voxel`` is given."""
    from contactkit.geometry.pointcloud import voxel_downsample

    rng = np.random.default_rng(rng)
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if voxel is not None and len(pts):
        pts = voxel_downsample(pts, voxel).astype(np.float64)
    if len(pts) > n:
        pts = pts[rng.choice(len(pts), n, replace=False)]
    return pts


_SAME = object()


def chamfer_terms_mm2(pred: np.ndarray, true: np.ndarray, n: int = 10_000, voxel: float | None = None,
                      rng: np.random.Generator | int = 0, true_voxel=_SAME) -> tuple[float, float]:
    """The two directions of :func:`chamfer_mm2`, (pred -> true, true -> pred) in mm²: how far predicted
    points lie from the truth (spurious), and how far true points lie from the prediction (missed).
    ``true_voxel``: the truth's voxel size when it differs from the prediction's (None: not voxelised)."""
    rng = np.random.default_rng(rng)
    a, b = downsample(pred, n, voxel, rng), downsample(true, n, voxel if true_voxel is _SAME else true_voxel, rng)
    if len(a) == 0 or len(b) == 0:
        raise ContactkitError("chamfer_terms_mm2: both clouds need at least one point")
    return float(nearest_sq_dist(a, b).mean() * 1e6), float(nearest_sq_dist(b, a).mean() * 1e6)


def chamfer_mm2(pred: np.ndarray, true: np.ndarray, n: int = 10_000, voxel: float | None = None,
                rng: np.random.Generator | int = 0, true_voxel=_SAME) -> float:
    """Table 4.1's Chamfer distance: both clouds (m) downsampled to ``n`` points, in mm² (``true_voxel``: see
    :func:`chamfer_terms_mm2`)."""
    return sum(chamfer_terms_mm2(pred, true, n, voxel, rng, true_voxel))


def volumetric_iou(inside_a: Callable[[np.ndarray], np.ndarray], inside_b: Callable[[np.ndarray], np.ndarray],
                   lo, hi, n: int = 100_000, rng: np.random.Generator | int = 0) -> float:
    """``|A ∩ B| / |A ∪ B|`` from ``n`` uniform samples in the box ``[lo, hi]`` (m).

    inside_a / inside_b: (N, 3) points -> (N,) bool. The box must hold both shapes.
    Returns 1.0 when both are empty in the box (nothing to disagree on).
    """
    rng = np.random.default_rng(rng)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    pts = lo + rng.random((n, 3)) * (hi - lo)
    a = np.asarray(inside_a(pts), bool)
    b = np.asarray(inside_b(pts), bool)
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else float(np.count_nonzero(a & b) / union)


def mesh_inside_fn(vertices: np.ndarray, triangles: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Inside test of a watertight triangle mesh (ray parity, open3d) for :func:`volumetric_iou`."""
    from contactkit.geometry.sdf import MeshSDF

    return MeshSDF(vertices, triangles).inside
