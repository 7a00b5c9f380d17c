"""Signed distances, surface sampling and inside tests (NDCF labels, thesis 4.4.3.1).

Convention everywhere: SDF **negative inside**, metres. Triangle meshes go
through open3d's ``RaycastingScene`` (sign by ray parity with an odd number
of rays voting, so the mesh must be watertight; see shared/LIBRARIES.md);
trimesh's signed distance has the opposite sign and is ~100x slower, so it
is not used. :func:`points_in_tets` decides inside/outside from the volume
mesh instead of the surface: it is the independent check of the SDF sign.
"""

from __future__ import annotations

import numpy as np

from contactkit.errors import ContactkitError, require

__all__ = ["box_sdf", "MeshSDF", "sample_surface", "points_in_tets", "triangle_normals"]


def box_sdf(points: np.ndarray, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Exact SDF and its gradient for the axis-aligned box ``[lo, hi]``.

    points: (N, 3) m. Returns ``sdf`` (N,) float64 m (negative inside) and
    ``normals`` (N, 3) unit gradient of the SDF (outward normal on the surface).
    """
    p = np.asarray(points, np.float64)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c, h = (lo + hi) / 2, (hi - lo) / 2
    q = np.abs(p - c) - h
    sign = np.where(p - c >= 0, 1.0, -1.0)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    sdf = outside + inside
    grad = np.where(q > 0, q, 0.0) * sign
    out_mask = outside > 0
    normals = np.zeros_like(p)
    normals[out_mask] = grad[out_mask] / outside[out_mask, None]
    # Inside (or on the surface): the gradient is the normal of the nearest face.
    axis = np.argmax(q, axis=1)
    idx = np.flatnonzero(~out_mask)
    normals[idx, axis[idx]] = sign[idx, axis[idx]]
    return sdf, normals


def triangle_normals(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (F, 3) and areas (F,) of triangles (right-hand winding), m²."""
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    norm = np.linalg.norm(n, axis=1)
    return n / np.maximum(norm, 1e-300)[:, None], norm / 2


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int,
                   rng: np.random.Generator | int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniformly by area on a triangle mesh, with their face normals.

    Returns points (n, 3) float64 and normals (n, 3) float64 (outward for an
    outward-wound mesh).
    """
    rng = np.random.default_rng(rng)
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64)
    normals, areas = triangle_normals(v, t)
    if len(t) == 0 or areas.sum() <= 0:
        raise ContactkitError("sample_surface: the mesh has no area")
    face = rng.choice(len(t), size=n, p=areas / areas.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = v[t[face, 0]], v[t[face, 1]], v[t[face, 2]]
    pts = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
    return pts, normals[face]


class MeshSDF:
    """Signed distance, occupancy and closest points of a watertight triangle mesh (open3d).

    vertices: (V, 3) m; triangles: (F, 3) int, wound outwards.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, nsamples: int = 3):
        o3d = require("open3d", "ndcf")

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                                 o3d.core.Tensor(np.asarray(triangles, np.uint32)))
        self.nsamples = nsamples  # odd: the parity vote removes sign artifacts at edges

    def _q(self, points: np.ndarray):
        return self._o3d.core.Tensor(np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3)))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) float64 m, negative inside."""
        if len(points) == 0:
            return np.zeros(0)
        return self.scene.compute_signed_distance(self._q(points), nsamples=self.nsamples).numpy().astype(np.float64)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) unsigned distance to the surface, m."""
        if len(points) == 0:
            return np.zeros(0)
        return self.scene.compute_distance(self._q(points)).numpy().astype(np.float64)

    def closest_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The closest point on the mesh (N, 3) float64 and its triangle index (N,) int64 of each point."""
        if len(points) == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int64)
        ans = self.scene.compute_closest_points(self._q(points))
        return ans["points"].numpy().astype(np.float64), ans["primitive_ids"].numpy().astype(np.int64)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool, by ray parity."""
        if len(points) == 0:
            return np.zeros(0, bool)
        return self.scene.compute_occupancy(self._q(points), nsamples=self.nsamples).numpy() > 0.5


def points_in_tets(points: np.ndarray, vertices: np.ndarray, tets: np.ndarray,
                   chunk: int = 4096, tol: float = 1e-12) -> np.ndarray:
    """(N,) bool: whether each point lies in some tetrahedron of a volume mesh.

    Barycentric test against every tet whose bounding box holds the point;
    independent of any surface ray casting, so tests use it to check SDF signs.
    """
    p = np.asarray(points, np.float64)
    v = np.asarray(vertices, np.float64)
    t = np.asarray(tets, np.int64)
    a = v[t[:, 0]]
    M = np.stack([v[t[:, 1]] - a, v[t[:, 2]] - a, v[t[:, 3]] - a], axis=2)  # (T, 3, 3) columns = edges
    Minv = np.linalg.inv(M)
    lo, hi = v[t].min(axis=1), v[t].max(axis=1)
    out = np.zeros(len(p), bool)
    for s in range(0, len(p), chunk):
        q = p[s:s + chunk]
        box = np.all((q[:, None] >= lo[None] - tol) & (q[:, None] <= hi[None] + tol), axis=2)  # (n, T)
        qi, ti = np.nonzero(box)
        lam = np.einsum("kij,kj->ki", Minv[ti], q[qi] - a[ti])
        ok = np.all(lam >= -1e-9, axis=1) & (lam.sum(axis=1) <= 1 + 1e-9)
        hit = np.zeros(len(q), bool)
        hit[qi[ok]] = True
        out[s:s + chunk] = hit
    return out
