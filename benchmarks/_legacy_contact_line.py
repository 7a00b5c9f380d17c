"""The contact-line labeler as it was before the speed-up (issue 34), kept as the benchmark's baseline.

A frozen copy of ``label_contact_line`` and the helpers it ran (``fit_plane_ransac``,
``radius_clusters``, the edge refinement) at the revision before the labeler was made faster, so that
``bench_labeler`` times today's code beside it in one run and reports how far their labels differ.
Not part of the product: nothing in ``contactkit`` imports it. Helpers that did not change
(the config, transforms, ``in_box``, ``furthest_pair``, ``_wrench_cut``) come from the product.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from contactkit.errors import ContactkitError
from contactkit.geometry.planes import orient_plane, plane_basis, signed_distance
from contactkit.geometry.pointcloud import _check_points, furthest_pair, in_box
from contactkit.geometry.transforms import is_rigid_transform, make_pose, pose_inverse, transform_points, transform_wrench
from contactkit.pipeline.labelers.contact_line import ContactLineConfig, ContactLineLabel, _wrench_cut

__all__ = ["label_contact_line"]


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


def fit_plane_lstsq(points: np.ndarray) -> np.ndarray:
    """Total-least-squares plane through points (N >= 3, (N, 3) metres).

    The normal is the direction of least variance (smallest singular vector
    of the centred points). Its sign is arbitrary; see :func:`orient_plane`.
    Returns (4,) float64.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise ContactkitError(f"plane fit needs (N>=3, 3) points, got shape {points.shape}")
    c = points.mean(axis=0)
    # Eigenvectors of the 3x3 scatter matrix equal the singular vectors of the
    # centred (N, 3) points, without an SVD of a scan-sized array.
    scatter = (points - c).T @ (points - c)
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
    as the whole cloud at a fraction of the cost. refine_steps: least-squares
    refits on the inliers of the whole cloud (each refit re-selects inliers).

    Raises ContactkitError on fewer than 3 finite points or a degenerate
    cloud (all points collinear).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ContactkitError(f"plane fit needs (N, 3) points, got shape {points.shape}")
    finite = np.all(np.isfinite(points), axis=1)
    pts = points[finite]
    if len(pts) < 3:
        raise ContactkitError(f"plane fit needs at least 3 finite points, got {len(pts)}")
    rng = np.random.default_rng(seed)
    sub = pts if len(pts) <= max_samples else pts[rng.choice(len(pts), max_samples, replace=False)]

    # All hypotheses at once: (iterations, 3) triples of sample indices.
    tri = np.stack([rng.choice(len(sub), 3, replace=False) for _ in range(iterations)])
    a, b, c = sub[tri[:, 0]], sub[tri[:, 1]], sub[tri[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    if not np.any(ok):
        raise ContactkitError("plane fit failed: the points are collinear")
    normals = normals[ok] / norms[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, a[ok])
    best, best_count = 0, -1
    # Score in chunks to bound memory at (chunk, max_samples) floats.
    for start in range(0, len(normals), 32):
        dist = np.abs(sub @ normals[start:start + 32].T + offsets[start:start + 32])
        counts = (dist < threshold).sum(axis=0)
        i = int(np.argmax(counts))
        if counts[i] > best_count:
            best, best_count = start + i, int(counts[i])
    plane = np.concatenate([normals[best], [offsets[best]]])

    inl_finite = np.abs(signed_distance(plane, pts)) < threshold
    for _ in range(max(refine_steps, 0)):
        if inl_finite.sum() < 3:
            break
        refit = fit_plane_lstsq(pts[inl_finite])
        # Keep the RANSAC hypothesis' orientation so refits never flip sign.
        if refit[:3] @ plane[:3] < 0:
            refit = -refit
        plane = refit
        inl_finite = np.abs(signed_distance(plane, pts)) < threshold
    inliers = np.zeros(len(points), dtype=bool)
    inliers[np.flatnonzero(finite)[inl_finite]] = True
    d_in = signed_distance(plane, pts[inl_finite])
    rms = float(np.sqrt(np.mean(d_in**2))) if len(d_in) else float("nan")
    return PlaneFit(plane=plane, inliers=inliers, rms=rms)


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
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, raw = connected_components(graph, directed=False)
    sizes = np.bincount(raw)
    first = np.full(len(sizes), n, dtype=np.int64)
    np.minimum.at(first, raw, np.arange(n))
    order = np.lexsort((first, -sizes))  # primary: size desc; then first index
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[raw].astype(np.int64)


_CLEARANCE_CANDIDATES = 4000
"""tool_clearance clusters at most this many of the lowest points over the band (the tool's lower end)."""


def tool_clearance(P: np.ndarray, h: np.ndarray, cfg: ContactLineConfig) -> float:
    """Height above the table of the lowest tool point, m, or NaN when no tool is seen.

    P: (N, 3) scan points in the clip box above the band's lower end, h: (N,) their heights. The lowest
    points are clustered (``cluster_radius``); clusters under ``min_cluster_points`` are noise (stray
    table points over the band), and of the points in the others the third lowest is the clearance, so
    one noisy point does not set it. It is measured on the scanned surface: for a blade seen from above,
    the top of its edge, a blade thickness over its lowest point.
    """
    if len(P) < cfg.min_cluster_points:
        return float("nan")
    if len(P) > _CLEARANCE_CANDIDATES:
        low = np.argpartition(h, _CLEARANCE_CANDIDATES - 1)[:_CLEARANCE_CANDIDATES]
        P, h = P[low], h[low]
    labels = radius_clusters(P, cfg.cluster_radius)
    sizes = np.bincount(labels)
    keep = sizes[labels] >= cfg.min_cluster_points
    if not keep.any():
        return float("nan")
    hk = np.sort(h[keep])
    return float(hk[min(2, len(hk) - 1)])


def _table_plane(
    points_W: np.ndarray, X_WE: np.ndarray | None, cfg: ContactLineConfig
) -> tuple[np.ndarray, float]:
    """The table plane in W with its normal pointing up (toward the tool), and the scan's noise σ, m.

    σ is the robust spread (1.4826 x MAD) of the distances of the points
    within ``plane_threshold`` of the plane: the table's own scatter.
    """
    if cfg.table_plane is not None:
        plane = np.asarray(cfg.table_plane, dtype=np.float64)
        d = signed_distance(plane, points_W)
        near = d[np.abs(d) < cfg.plane_threshold]
    else:
        fit = fit_plane_ransac(points_W, threshold=cfg.plane_threshold, iterations=cfg.plane_iterations, seed=cfg.seed)
        plane = fit.plane
        near = signed_distance(plane, points_W[fit.inliers])
        if X_WE is not None:
            # The end effector is always above the table it touches.
            plane = orient_plane(plane, X_WE[:3, 3])
        else:
            # No pose: a scanner sees the table from above, so what is not
            # table (objects, the tool, the arm) lies on the up side.
            d = signed_distance(plane, points_W[~fit.inliers])
            far = d[np.abs(d) > 3 * cfg.plane_threshold]
            if np.sum(far < 0) > np.sum(far > 0):
                plane = -plane
    sigma = 1.4826 * float(np.median(np.abs(near - np.median(near)))) if len(near) else cfg.plane_threshold
    return plane, sigma


def _edge_line(
    C: np.ndarray, hC: np.ndarray, Q: np.ndarray, hQ: np.ndarray, plane: np.ndarray, band_min: float,
    cfg: ContactLineConfig,
) -> np.ndarray | None:
    """The contact edge of a cluster, (2, 3) on the table plane, or None to fall back.

    C: (K, 3) cluster points in W, hC: (K,) their heights above the plane;
    Q: (M, 3) every scan point in the clip box, hQ: (M,) their heights;
    band_min: the band's lower end in use, m.

    Within the cluster, heights rise from the contact edge toward the tool
    (the blade leaves the table there), so the edge is the boundary on the
    low side: per bin along the cluster's main axis, the outermost point; a
    line through those (outlier bins rejected) is the edge, cut where the
    contact ends along it (:func:`_lift_off_ends`).
    """
    B = plane_basis(plane)
    o = C.mean(axis=0)
    xy = (C - o) @ B[:, :2]
    # Main axis of the cluster in the table plane (PCA); the furthest pair's
    # direction would be skewed by the strip's width.
    _, V = np.linalg.eigh(np.cov(xy.T))
    e = V[:, 1]
    n2 = np.array([-e[1], e[0]])
    s, r = xy @ e, xy @ n2
    slope = np.linalg.lstsq(np.stack([np.ones_like(r), r], axis=1), hC, rcond=None)[0][1]
    if abs(slope) < cfg.min_edge_slope:
        return None
    out = -np.sign(slope)  # the outer side is where the cluster is lowest
    ro = out * r
    bins = np.floor((s - s.min()) / cfg.edge_bin).astype(np.int64)
    order = np.lexsort((-ro, bins))  # per bin, outermost first
    first = order[np.r_[True, bins[order][1:] != bins[order][:-1]]]
    sb, rb = s[first], ro[first]
    if len(sb) < 2:
        return None
    keep = np.ones(len(sb), dtype=bool)
    for _ in range(3):
        c1, c0 = np.polyfit(sb[keep], rb[keep], 1)
        res = rb - (c0 + c1 * sb)
        mad = np.median(np.abs(res[keep] - np.median(res[keep])))
        # Stray table points clustered onto the strip stick out by up to a
        # cluster radius; a scan's lateral noise is well under a millimetre.
        new = np.abs(res) <= max(3.0 * 1.4826 * mad, 0.5e-3)
        if new.sum() < 2 or np.array_equal(new, keep):
            break
        keep = new

    # Every in-box point just behind the edge, in the edge's coordinates.
    xyQ = (Q - o) @ B[:, :2]
    sQ = xyQ @ e
    dQ = out * (xyQ @ n2) - (c0 + c1 * sQ)  # <= 0 behind the edge
    s_lo, s_hi = _lift_off_ends(sQ, dQ, hQ, float(sb[keep].min()), float(sb[keep].max()),
                                (band_min, cfg.band_max + cfg.lift_tol), cfg)
    ends_s = np.array([s_lo, s_hi])
    ends_r = out * (c0 + c1 * ends_s)
    ends = o + (ends_s[:, None] * e + ends_r[:, None] * n2) @ B[:, :2].T
    # o is not on the plane: drop the height so the ends lie on it.
    return ends - signed_distance(plane, ends)[:, None] * plane[:3]


def _lift_off_ends(
    s: np.ndarray, depth: np.ndarray, h: np.ndarray, s0: float, s1: float, h_lim: tuple[float, float],
    cfg: ContactLineConfig,
) -> tuple[float, float]:
    """Where along the edge the contact ends: (s_lo, s_hi) within [s0, s1], metres.

    s: (M,) coordinate along the edge; depth: (M,) signed distance from the
    edge (<= 0 behind it); h: (M,) heights; [s0, s1]: the cluster's extent;
    h_lim: (lo, hi) heights outside which a point is not the edge, m: the
    table below, the handle seen over the edge above.

    A tool rolled about its length touches with part of its edge (a corner
    contact); beyond the contact the edge rises off the table but stays in
    the band for a while (40 mm at a 5 degree roll), so the cluster runs
    past the contact. The edge's height profile (per bin, the median height
    of *all* scan points within ``edge_depth`` behind the edge, so the band
    does not clip it) is flat along the contact and rises linearly past it.
    A hinge ``h0 + k_hi max(0, s - s_hi) + k_lo max(0, s_lo - s)`` with
    k >= 0 is fitted by least squares over all knot pairs on the bin
    centres; a side is cut at its knot only when the edge stands more than
    ``lift_tol`` above h0 at the cluster's end over at least two bins, so
    noise on a flat profile never shortens a full-width contact.
    """
    w = cfg.edge_bin
    sel = (depth >= -cfg.edge_depth) & (depth <= 0.5e-3) & (s >= s0) & (s <= s1) & (h >= h_lim[0]) & (h <= h_lim[1])
    s, h = s[sel], h[sel]
    if len(s) == 0:
        return s0, s1
    bins = np.floor((s - s0) / w).astype(np.int64)
    order = np.argsort(bins, kind="stable")
    s, h, bins = s[order], h[order], bins[order]
    _, starts = np.unique(bins, return_index=True)
    hb = np.array([np.median(x) for x in np.split(h, starts[1:])])
    sb = np.array([np.median(x) for x in np.split(s, starts[1:])])
    n = len(sb)
    if n < 4:
        return s0, s1
    # All knot pairs (i <= j): columns [1, max(0, s - s_j), max(0, s_i - s)].
    i, j = np.triu_indices(n, k=1)  # the flat part spans at least two bins
    A = np.stack([
        np.ones((len(i), n)),
        np.maximum(0.0, sb[None, :] - sb[j, None]),
        np.maximum(0.0, sb[i, None] - sb[None, :]),
    ], axis=-1)  # (pairs, n, 3)
    AtA = np.einsum("pnk,pnl->pkl", A, A) + 1e-12 * np.eye(3)
    Atb = np.einsum("pnk,n->pk", A, hb)
    coef = np.linalg.solve(AtA, Atb[..., None])[..., 0]
    sse = np.sum((np.einsum("pnk,pk->pn", A, coef) - hb) ** 2, axis=1)
    sse[(coef[:, 1] < 0) | (coef[:, 2] < 0)] = np.inf
    best = int(np.argmin(sse))
    h0, k_hi, k_lo = coef[best]
    lo_knot, hi_knot = sb[i[best]], sb[j[best]]
    ends = [s0, s1]
    if k_lo * (lo_knot - sb[0]) > cfg.lift_tol and i[best] >= 2:
        ends[0] = float(lo_knot)
    if k_hi * (sb[-1] - hi_knot) > cfg.lift_tol and (n - 1 - j[best]) >= 2:
        ends[1] = float(hi_knot)
    return ends[0], ends[1]


def label_contact_line(
    points_W: np.ndarray,
    X_WE: np.ndarray | None = None,
    wrench_F: np.ndarray | None = None,
    cfg: ContactLineConfig | None = None,
    X_EF: np.ndarray | None = None,
) -> ContactLineLabel:
    """Label one scan with binary contact and a contact line (thesis 3.3.3).

    points_W: (N, 3) float metres, world frame (the whole scan: the table
        plane is fitted on it); non-finite rows are ignored.
    X_WE: (4, 4) end-effector pose in W. It places the clip box
        (``cfg.box_center_E``, ``cfg.box_size``) and orders the endpoints by
        y in E. Without it the box is centred on the median of the points
        above the table, axes along the table, and endpoints order by y in W.
    wrench_F: (6,) bias-removed wrench [f, τ] (N, N·m) in the F/T frame F, the
        tool's weight removed. The flag uses its force norm; ``refine_with_wrench``
        its line of action. Needed when ``cfg.contact_from`` is not "line" or with
        ``refine_with_wrench``.
    cfg: :class:`ContactLineConfig` (defaults when None).
    X_EF: (4, 4) the F/T frame in E (identity when None); with ``refine_with_wrench``
        (which needs X_WE then) the wrench is moved to W by ``X_WE @ X_EF``.

    Raises ContactkitError for malformed inputs (wrong shapes, a non-rigid
    pose, fewer than 3 finite points, a missing wrench the config needs).
    """
    cfg = cfg or ContactLineConfig()
    points_W = np.asarray(points_W, dtype=np.float64)
    if points_W.ndim != 2 or points_W.shape[1] != 3:
        raise ContactkitError(f"scan points must be (N, 3), got {points_W.shape}")
    points_W = points_W[np.all(np.isfinite(points_W), axis=1)]
    if len(points_W) < 3:
        raise ContactkitError(f"scan has {len(points_W)} finite points; need at least 3 to find the table")
    if X_WE is not None:
        X_WE = np.asarray(X_WE, dtype=np.float64)
        if not is_rigid_transform(X_WE, atol=1e-5):
            raise ContactkitError("X_WE must be a finite 4x4 rigid transform")
    force = None
    if cfg.refine_with_wrench and X_WE is None:
        raise ContactkitError("refine_with_wrench needs the end-effector pose X_WE (to put the wrench in W)")
    if cfg.contact_from != "line" or cfg.refine_with_wrench:
        if wrench_F is None:
            need = f"contact_from={cfg.contact_from!r}" if cfg.contact_from != "line" else "refine_with_wrench"
            raise ContactkitError(f"{need} needs a wrench; got none")
        wrench_F = np.asarray(wrench_F, dtype=np.float64).reshape(-1)
        if wrench_F.shape != (6,) or not np.all(np.isfinite(wrench_F)):
            raise ContactkitError("wrench must be 6 finite numbers [fx, fy, fz, tx, ty, tz]")
        force = float(np.linalg.norm(wrench_F[:3]))
    wrench_W = None
    if cfg.refine_with_wrench:
        X_EF = np.eye(4) if X_EF is None else np.asarray(X_EF, dtype=np.float64)
        if not is_rigid_transform(X_EF, atol=1e-5):
            raise ContactkitError("X_EF must be a finite 4x4 rigid transform")
        wrench_W = transform_wrench(X_WE @ X_EF, wrench_F)

    plane, sigma = _table_plane(points_W, X_WE, cfg)
    h = signed_distance(plane, points_W)
    band_min = cfg.band_min
    if band_min is None:
        band_min = min(max(cfg.band_min_sigmas * sigma, cfg.band_min_floor), 0.5 * cfg.band_max)

    if X_WE is not None:
        X_WB = X_WE @ make_pose(p=np.asarray(cfg.box_center_E, dtype=np.float64))
    else:
        above = points_W[h > band_min]
        centre = np.median(above, axis=0) if len(above) else points_W.mean(axis=0)
        X_WB = make_pose(plane_basis(plane), centre)
    boxed = in_box(points_W, X_WB, cfg.box_size)
    over = boxed & (h >= band_min)
    clearance = tool_clearance(points_W[over], h[over], cfg)
    cand = over & (h <= cfg.band_max)
    P, hP = points_W[cand], h[cand]

    line_W = None
    n_points = 0
    if len(P) >= cfg.min_cluster_points:
        labels = radius_clusters(P, cfg.cluster_radius)
        members = labels == 0  # labels are ranked by size: 0 is the largest
        if members.sum() >= cfg.min_cluster_points:
            C, hC = P[members], hP[members]
            n_points = int(len(C))
            line_W = _edge_line(C, hC, points_W[boxed], h[boxed], plane, band_min, cfg) if cfg.refine == "edge" else None
            if line_W is None:
                i, j = furthest_pair(C)
                line_W = C[[i, j]]
                if cfg.project_to_table:
                    line_W = line_W - signed_distance(plane, line_W)[:, None] * plane[:3]
            if wrench_W is not None:
                line_W = _wrench_cut(line_W, plane, wrench_W, cfg)

    line_E = None
    if line_W is not None:
        if X_WE is not None:
            line_E = transform_points(pose_inverse(X_WE), line_W)
            key = line_E[:, 1]
        else:
            key = line_W[:, 1]
        if key[1] < key[0]:
            line_W = line_W[::-1].copy()
            line_E = None if line_E is None else line_E[::-1].copy()

    found = line_W is not None
    if cfg.contact_from == "line":
        contact = found
    else:
        ft = force > cfg.force_threshold
        contact = {"ft": ft, "both": found and ft, "either": found or ft}[cfg.contact_from]
    return ContactLineLabel(contact=bool(contact), line_W=line_W, line_E=line_E, n_points=n_points, plane=plane,
                            clearance=clearance)
