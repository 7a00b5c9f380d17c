"""Robust plane fitting: RANSAC on a subsample, then a least-squares refit.

Used to find the table in a scan before labelling contact lines (thesis
3.3.3): the table dominates a tabletop scan, so the plane with the most
inliers is the table. Everything here is numpy-only and deterministic for a
given seed.

Speed (a scan has a few hundred thousand points): rows are selected with
``np.compress`` / ``np.take`` and column means taken as a matrix product,
several times faster on (N, 3) arrays than ``points[mask]`` and
``points.mean(axis=0)`` (numpy 2.x), with the same values.

A plane is a (4,) float64 array ``[nx, ny, nz, d]`` with a unit normal ``n``
and ``n · p + d = 0`` for points ``p`` on it; the signed distance of a point
is ``n · p + d`` (metres, positive on the side the normal points to).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contactkit.errors import ContactkitError

__all__ = [
    "PlaneFit",
    "fit_plane_lstsq",
    "fit_plane_ransac",
    "signed_distance",
    "orient_plane",
    "project_to_plane",
    "plane_basis",
]


@dataclass(frozen=True)
class PlaneFit:
    """Result of :func:`fit_plane_ransac`.

    plane: (4,) float64 ``[n, d]``, unit normal.
    inliers: (N,) bool, points within the threshold of the refit plane.
    rms: float, metres, RMS distance of the inliers to the plane.
    """

    plane: np.ndarray
    inliers: np.ndarray
    rms: float


def signed_distance(plane: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distance of points to a plane.

    plane: (4,) ``[n, d]`` with unit n. points: (N, 3) metres, same frame.
    Returns (N,) float64 metres, positive on the normal's side.
    """
    plane = np.asarray(plane, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ plane[:3] + plane[3]


def project_to_plane(plane: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Orthogonal projection of points (N, 3) onto the plane; returns (N, 3) float64."""
    points = np.asarray(points, dtype=np.float64)
    return points - signed_distance(plane, points)[:, None] * np.asarray(plane, np.float64)[:3]


def plane_basis(plane: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose columns are (u, v, n): two in-plane axes and the normal.

    u is chosen deterministically (the world axis least aligned with n,
    orthogonalised), so the same plane always gives the same basis.
    """
    n = np.asarray(plane, dtype=np.float64)[:3]
    seed_axis = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = seed_axis - (seed_axis @ n) * n
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return np.stack([u, v, n], axis=1)


def orient_plane(plane: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Flip the plane's sign so that the point ``toward`` (3,) has positive distance."""
    plane = np.asarray(plane, dtype=np.float64)
    if signed_distance(plane, np.asarray(toward, np.float64)[None])[0] < 0:
        return -plane
    return plane.copy()


def fit_plane_lstsq(points: np.ndarray) -> np.ndarray:
    """Total-least-squares plane through points (N >= 3, (N, 3) metres).

    The normal is the direction of least variance (smallest singular vector
    of the centred points). Its sign is arbitrary; see :func:`orient_plane`.
    Returns (4,) float64.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise ContactkitError(f"plane fit needs (N>=3, 3) points, got shape {points.shape}")
    c = np.ones(len(points)) @ points / len(points)
    q = points - c
    # Eigenvectors of the 3x3 scatter matrix equal the singular vectors of the
    # centred (N, 3) points, without an SVD of a scan-sized array.
    scatter = q.T @ q
    _, vecs = np.linalg.eigh(scatter)
    n = vecs[:, 0]
    n /= np.linalg.norm(n)
    return np.concatenate([n, [-n @ c]])


def fit_plane_ransac(
    points: np.ndarray,
    threshold: float = 1.0e-3,
    iterations: int = 200,
    seed: int = 0,
    max_samples: int = 20000,
    refine_steps: int = 2,
) -> PlaneFit:
    """Dominant plane of a point cloud: RANSAC, then least-squares refits.

    points: (N, 3) metres. threshold: inlier distance, metres (about 2-3x
    the sensor noise). iterations: RANSAC hypotheses. seed: the only source
    of randomness, so equal inputs give equal planes. max_samples: RANSAC
    scores hypotheses on at most this many points (a deterministic random
    subset) — the table holds most of a scan, so a subset finds it as well
    as the whole cloud at a fraction of the cost. Scoring is preemptive:
    every hypothesis on 1000 random points of that subset, the best tenth
    of the hypotheses on all of it. refine_steps: least-squares refits on
    the inliers of the whole cloud (each refit re-selects inliers).

    Raises ContactkitError on fewer than 3 finite points or a degenerate
    cloud (all points collinear).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ContactkitError(f"plane fit needs (N, 3) points, got shape {points.shape}")
    # A whole-cloud check first: a cloud without NaN rows (the usual case) is not copied.
    finite = None if np.isfinite(points).all() else np.all(np.isfinite(points), axis=1)
    pts = points if finite is None else np.compress(finite, points, axis=0)
    if len(pts) < 3:
        raise ContactkitError(f"plane fit needs at least 3 finite points, got {len(pts)}")
    rng = np.random.default_rng(seed)
    sub = pts if len(pts) <= max_samples else np.take(pts, rng.choice(len(pts), max_samples, replace=False), axis=0)

    # All hypotheses at once: (iterations, 3) triples of sample indices, drawn
    # in one call; a triple that repeats an index spans no plane and drops out
    # with the collinear ones below.
    tri = rng.integers(0, len(sub), size=(iterations, 3))
    a, b, c = (np.take(sub, tri[:, k], axis=0) for k in range(3))
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    if not np.any(ok):
        raise ContactkitError("plane fit failed: the points are collinear")
    normals = normals[ok] / norms[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, a[ok])
    # Preemptive scoring (see the docstring): a fraction of the work of
    # scoring every hypothesis on every sample point, and as good, since the
    # table's hypotheses lead on any random subset. In float32 about the
    # sample's centre: a millimetre threshold on a metre-sized cloud loses
    # nothing, at half the memory traffic of float64.
    centre = np.ones(len(sub)) @ sub / len(sub)
    p32 = (sub - centre).astype(np.float32)
    n32 = normals.astype(np.float32)
    o32 = (offsets + normals @ centre).astype(np.float32)
    m = min(len(sub), _PRESCORE)
    pre_pts = p32 if m == len(sub) else np.take(p32, rng.choice(len(sub), m, replace=False), axis=0)
    counts = _inlier_counts(pre_pts, n32, o32, threshold)
    # The best tenth (stable: ties keep the lower index, so the result is deterministic).
    pre = np.sort(np.argsort(-counts, kind="stable")[:max(1, len(normals) // 10)])
    counts = _inlier_counts(p32, n32[pre], o32[pre], threshold)
    best = int(pre[int(np.argmax(counts))])
    plane = np.concatenate([normals[best], [offsets[best]]])

    inl_finite = np.abs(signed_distance(plane, pts)) < threshold
    for _ in range(max(refine_steps, 0)):
        if inl_finite.sum() < 3:
            break
        refit = fit_plane_lstsq(np.compress(inl_finite, pts, axis=0))
        # Keep the RANSAC hypothesis' orientation so refits never flip sign.
        if refit[:3] @ plane[:3] < 0:
            refit = -refit
        plane = refit
        inl_finite = np.abs(signed_distance(plane, pts)) < threshold
    if finite is None:
        inliers = inl_finite
    else:
        inliers = np.zeros(len(points), dtype=bool)
        inliers[np.flatnonzero(finite)[inl_finite]] = True
    d_in = signed_distance(plane, pts)[inl_finite]
    rms = float(np.sqrt(np.mean(d_in**2))) if len(d_in) else float("nan")
    return PlaneFit(plane=plane, inliers=inliers, rms=rms)


_PRESCORE = 1000
"""fit_plane_ransac first scores every hypothesis on this many random points of its sample."""


def _inlier_counts(p32: np.ndarray, n32: np.ndarray, o32: np.ndarray, threshold: float) -> np.ndarray:
    """(H,) points within ``threshold`` of each of H planes: points ``p32`` (N, 3), unit normals ``n32``
    (H, 3), offsets ``o32`` (H,), all float32 in one frame. In blocks of 64 planes, so memory stays at
    (64, N) floats."""
    counts = np.empty(len(n32), dtype=np.int64)
    pT = np.ascontiguousarray(p32.T)
    for s in range(0, len(n32), 64):
        dist = np.abs(n32[s:s + 64] @ pT + o32[s:s + 64, None])
        counts[s:s + 64] = np.count_nonzero(dist < threshold, axis=1)
    return counts
