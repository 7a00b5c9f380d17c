"""Point-cloud operations shared by labelers, augmentations and shard writers.

Chapter III clips every cloud to a box around the end effector and feeds a
fixed number of points to PointNet (3.3.1); its labeler clusters points near
the table and takes the two furthest points of a cluster as the contact line
(3.3.3); its augmentation hides points behind inserted ellipsoids with hidden
point removal (3.4.4, Katz et al. 2007). Those building blocks live here.

All functions take ``(N, 3)`` arrays in metres in one frame (the caller's),
are numpy/scipy only and deterministic: randomness comes from an explicit
``numpy.random.Generator`` or seed.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, cKDTree
from scipy.spatial import QhullError

from contactkit.errors import ContactkitError

__all__ = [
    "in_box",
    "clip_to_box",
    "voxel_downsample",
    "resample",
    "hidden_point_removal",
    "furthest_pair",
    "radius_clusters",
    "lowest_clustered",
]


def _check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ContactkitError(f"{name} must have shape (N, 3), got {points.shape}")
    return points


def in_box(points: np.ndarray, X_WB: np.ndarray, extents) -> np.ndarray:
    """Mask of points inside an oriented box.

    points: (N, 3) metres in W. X_WB: (4, 4) pose of the box centre B in W
    (the box axes are B's axes). extents: (3,) full side lengths along B's
    x, y, z, metres. Points on a face count as inside. Returns (N,) bool.
    """
    points = _check_points(points)
    X_WB = np.asarray(X_WB, dtype=np.float64)
    half = 0.5 * np.asarray(extents, dtype=np.float64)
    if X_WB.shape != (4, 4) or half.shape != (3,) or np.any(half < 0):
        raise ContactkitError("in_box needs a (4, 4) X_WB and three non-negative extents")
    # p_B = R_WB^T (p_W - p_WB), written as a row-vector product.
    p_B = (points.astype(np.float64, copy=False) - X_WB[:3, 3]) @ X_WB[:3, :3]
    return np.all(np.abs(p_B) <= half, axis=1)


def clip_to_box(points: np.ndarray, X_WB: np.ndarray, extents) -> np.ndarray:
    """The points inside an oriented box (see :func:`in_box`), (M, 3), dtype kept."""
    points = _check_points(points)
    return points[in_box(points, X_WB, extents)]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel: the mean of the points in it.

    points: (N, 3) metres. voxel: edge length, metres, > 0. The grid is
    anchored at the origin of the points' frame (not at the cloud's minimum),
    so a point's voxel does not depend on the rest of the cloud. Output rows
    are sorted by voxel index (x, then y, then z): (M, 3), points' float dtype.
    """
    points = _check_points(points)
    if not voxel > 0:
        raise ContactkitError(f"voxel size must be > 0, got {voxel}")
    if len(points) == 0:
        return points.copy()
    keys = np.floor(points.astype(np.float64) / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3), dtype=np.float64)
    np.add.at(sums, inverse.reshape(-1), points.astype(np.float64))
    out_dtype = points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64
    return (sums / counts[:, None]).astype(out_dtype)


def resample(points: np.ndarray, n: int, rng: np.random.Generator | int = 0) -> np.ndarray:
    """Exactly ``n`` points from a cloud, as PointNet's fixed input size needs.

    points: (N, 3), N >= 1. With N >= n, a uniform subset without
    replacement; with N < n, every point once plus ``n - N`` repeats drawn
    with replacement (repeats do not change a max-pooled PointNet feature).
    Rows keep their original order (indices sorted), so the result depends
    only on the input and ``rng`` (a Generator or an int seed). Returns (n, 3).
    """
    points = _check_points(points)
    if n < 1:
        raise ContactkitError(f"resample size must be >= 1, got {n}")
    if len(points) == 0:
        raise ContactkitError("cannot resample an empty point cloud")
    rng = np.random.default_rng(rng)
    N = len(points)
    if N >= n:
        idx = np.sort(rng.choice(N, size=n, replace=False))
    else:
        idx = np.sort(np.concatenate([np.arange(N), rng.choice(N, size=n - N, replace=True)]))
    return points[idx]


def hidden_point_removal(
    points: np.ndarray, viewpoint: np.ndarray, radius: float | None = None, radius_factor: float = 100.0
) -> np.ndarray:
    """Indices of the points visible from a viewpoint (Katz, Tal, Basri 2007).

    Spherical flipping: each point p (relative to the viewpoint) is mirrored
    to ``p + 2 (R - |p|) p / |p|``; the points whose images are vertices of
    the convex hull of the images plus the viewpoint are the visible ones.
    This is the operator of open3d's ``hidden_point_removal``, written with
    scipy so it needs no open3d and returns sorted indices.

    points: (N, 3) metres. viewpoint: (3,) camera position, same frame.
    radius: the flipping radius R, metres; must exceed the furthest point's
    distance. Larger R keeps more points (fewer false occlusions on smooth
    surfaces, weaker occlusion of small gaps). Default:
    ``radius_factor * max |p - viewpoint|``. Returns (M,) int64, sorted.
    """
    points = _check_points(points)
    C = np.asarray(viewpoint, dtype=np.float64).reshape(3)
    if len(points) < 4:
        return np.arange(len(points), dtype=np.int64)
    p = points.astype(np.float64) - C
    r = np.linalg.norm(p, axis=1)
    # A point at the viewpoint has no direction; it cannot be hidden.
    at_eye = r < 1e-12
    r_safe = np.where(at_eye, 1.0, r)
    R = float(radius) if radius is not None else radius_factor * float(r.max())
    if R <= r.max():
        raise ContactkitError(f"HPR radius {R:g} m must exceed the furthest point's distance {r.max():g} m")
    flipped = p + (2.0 * (R - r_safe) / r_safe)[:, None] * p
    flipped[at_eye] = 0.0
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError:
        # Degenerate (e.g. all points coplanar with the viewpoint): nothing
        # can occlude anything.
        return np.arange(len(points), dtype=np.int64)
    vis = hull.vertices[hull.vertices < len(points)]
    vis = np.union1d(vis, np.flatnonzero(at_eye))
    return np.sort(vis).astype(np.int64)


def furthest_pair(points: np.ndarray) -> tuple[int, int]:
    """Indices (i, j), i < j, of the two points furthest apart (the diameter).

    points: (N, 3), N >= 2. Exact: brute force on small clouds, otherwise
    brute force over the convex-hull vertices (the diameter's ends are hull
    vertices). Ties go to the lowest indices, so the result is deterministic.
    """
    points = _check_points(points)
    n = len(points)
    if n < 2:
        raise ContactkitError(f"furthest pair needs at least 2 points, got {n}")
    p = points.astype(np.float64)
    cand = np.arange(n)
    if n > 1500:
        try:
            # Joggling ("QJ") keeps qhull from failing on flat or collinear
            # clusters; vertices are still indices of the input points.
            cand = np.sort(ConvexHull(p, qhull_options="QJ").vertices)
        except QhullError:
            cand = np.arange(n)
    q = p[cand]
    best, bi, bj = -1.0, 0, 1
    # Row blocks keep the pairwise matrix at (block, M) floats.
    for s in range(0, len(q), 1024):
        d2 = np.sum((q[s:s + 1024, None, :] - q[None, :, :]) ** 2, axis=-1)
        k = int(np.argmax(d2))
        r, c = divmod(k, len(q))
        if d2[r, c] > best:
            best, bi, bj = float(d2[r, c]), cand[s + r], cand[c]
    i, j = sorted((int(bi), int(bj)))
    return i, j


def radius_clusters(points: np.ndarray, radius: float) -> np.ndarray:
    """Connected components of the "closer than radius" graph (single linkage).

    Deterministic (no seeds, no order dependence beyond labels): two points
    are in one cluster when a chain of points, each within ``radius`` of the
    next, joins them. Labels are renumbered by cluster size, largest first
    (ties: the cluster holding the lower point index first).

    points: (N, 3) metres. radius: metres, > 0. Returns (N,) int64 labels.
    """
    points = _check_points(points)
    if not radius > 0:
        raise ContactkitError(f"cluster radius must be > 0, got {radius}")
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points.astype(np.float64)).query_pairs(radius, output_type="ndarray")
    raw = _components(n, pairs)
    sizes = np.bincount(raw)
    first = np.full(len(sizes), n, dtype=np.int64)
    np.minimum.at(first, raw, np.arange(n))
    order = np.lexsort((first, -sizes))  # primary: size desc; then first index
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[raw].astype(np.int64)


def _components(n: int, pairs: np.ndarray) -> np.ndarray:
    """(n,) component ids (0 .. C-1, in order of each component's lowest index) of a graph on n nodes
    with (E, 2) edges ``pairs``.

    Union by minimum label with pointer jumping, vectorised over the edges: each round hooks the larger
    of an edge's two roots onto the smaller and compresses every path; edges whose ends already share a
    root drop out. A few rounds for a scan's clusters, and several times faster than building a sparse
    matrix for scipy's ``connected_components`` at the sizes the labeler clusters (1k-4k points).
    """
    parent = np.arange(n)
    i, j = (pairs[:, 0], pairs[:, 1]) if len(pairs) else (np.zeros(0, np.int64),) * 2
    while len(i):
        pi, pj = parent[i], parent[j]
        live = pi != pj
        if not live.any():
            break
        i, j, pi, pj = i[live], j[live], pi[live], pj[live]
        np.minimum.at(parent, np.maximum(pi, pj), np.minimum(pi, pj))
        while True:  # every node straight to its root
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    return np.unique(parent, return_inverse=True)[1].reshape(-1)


def lowest_clustered(points: np.ndarray, values: np.ndarray, radius: float, min_size: int, k: int) -> np.ndarray:
    """Indices of the ``k`` points with the smallest ``values`` among those whose :func:`radius_clusters`
    cluster has at least ``min_size`` points, ascending by value (fewer when fewer qualify).

    The same as clustering every point and sorting the qualifying ones, without building the whole
    graph: points are visited from the lowest value up, and a point with at least ``min_size`` points
    within ``radius`` (itself included) is in a big enough cluster, one with none is alone; only the
    rare point in between has its cluster grown (breadth first, stopping at ``min_size``). A point's
    cluster is decided once for all its members.

    points: (N, 3) metres; values: (N,) the order (e.g. heights); radius: metres, > 0;
    min_size >= 1; k >= 1. Returns (<= k,) int64.
    """
    points = _check_points(points)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(values) != len(points):
        raise ContactkitError(f"lowest_clustered needs one value per point, got {len(values)} for {len(points)}")
    if not radius > 0 or min_size < 1 or k < 1:
        raise ContactkitError("lowest_clustered needs radius > 0, min_size >= 1 and k >= 1")
    n = len(points)
    if n < min_size:
        return np.zeros(0, dtype=np.int64)
    pts = points.astype(np.float64, copy=False)
    tree = cKDTree(pts)
    order = np.argsort(values, kind="stable")
    state = np.zeros(n, dtype=np.int8)  # 0 unknown, 1 in a big enough cluster, -1 not
    found: list[int] = []
    for start in range(0, n, 64):
        batch = order[start:start + 64]
        counts = tree.query_ball_point(np.take(pts, batch, axis=0), radius, return_length=True)
        for idx, count in zip(batch.tolist(), counts.tolist()):
            if state[idx] == 0:
                if count >= min_size:
                    state[idx] = 1
                elif count == 1:
                    state[idx] = -1
                else:
                    members, big = _grow_cluster(tree, pts, idx, radius, min_size)
                    state[members] = 1 if big else -1
            if state[idx] == 1:
                found.append(idx)
                if len(found) == k:
                    return np.array(found, dtype=np.int64)
    return np.array(found, dtype=np.int64)


def _grow_cluster(tree: cKDTree, pts: np.ndarray, seed: int, radius: float, min_size: int) -> tuple[np.ndarray, bool]:
    """Breadth-first growth of ``seed``'s radius cluster until it has ``min_size`` points or is complete:
    (the points reached, whether the cluster has at least ``min_size`` points)."""
    seen = {seed}
    frontier = [seed]
    while frontier and len(seen) < min_size:
        nxt = []
        for nb in tree.query_ball_point(np.take(pts, frontier, axis=0), radius):
            for m in nb:
                if m not in seen:
                    seen.add(m)
                    nxt.append(m)
        frontier = nxt
    return np.fromiter(seen, dtype=np.int64, count=len(seen)), len(seen) >= min_size
