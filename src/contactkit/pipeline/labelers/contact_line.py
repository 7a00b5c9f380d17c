"""Contact-line labels from high-resolution scans (thesis 3.3.3).

The chapter III model is supervised with a binary contact flag ``c_b`` and a
contact line ``c_l`` (two 3D endpoints) per step. They come from Photoneo
scans of the interaction: fit the table plane, keep the points in a thin
band just above it and inside a box around the end effector, cluster them
to drop noise, and take the largest cluster's extent as the line. The flag
comes from "a line was found" and/or the F/T force magnitude.

Two things go beyond the thesis' one-sentence recipe, both for label
accuracy (docs/labelers.md has the numbers):

- The endpoints are put on the table plane (the contact lies on the table;
  band points sit 1.5-4 mm above it).
- ``refine="edge"`` (default) snaps the line to the cluster's outer, lowest
  boundary. A tilted blade's band points form a strip several millimetres
  wide *behind* the contact edge; the two furthest points of that strip are
  its diagonal corners, up to a strip width away from the edge. ``"none"``
  keeps the thesis' two furthest points.

- ``refine_with_wrench`` (off by default) lets the F/T decide what a scan
  cannot: an edge whose far end hovers under a millimetre lies in the band
  as a whole, but the wrench's centre of pressure on the table plane shows
  where the load is. Where it lies nearer one end than a partial contact's
  load would put it, the line is cut to the contact that load implies
  (:func:`_wrench_cut`).

Endpoints are stored in a canonical order (ascending y in the end-effector
frame E, or in W without a pose) so that equal contacts give equal labels;
:func:`line_error` compares lines in either order anyway.

Speed (docs/labelers.md, "Speed"): the plane is fitted on a sample of the
scan, the whole cloud is touched once (its heights), and everything after
works on the few percent of points above the band's lower end. Rows are
selected with ``np.compress`` / ``np.take``, several times faster than
``points[mask]`` on (N, 3) arrays in numpy 2.x.

Also here: the pipeline stage function that labels every scan of one
episode store group and writes ``labels.zarr/<episode>/contact_line``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from contactkit.catalog import LABELERS
from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError, EpisodeError
from contactkit.geometry.planes import fit_plane_ransac, orient_plane, plane_basis, signed_distance
from contactkit.geometry.pointcloud import furthest_pair, in_box, lowest_clustered, radius_clusters
from contactkit.geometry.transforms import (interpolate_poses, is_rigid_transform, make_pose, pose_inverse,
                                            transform_points, transform_wrench)

__all__ = [
    "LABELER_NAME",
    "LABELER_VERSION",
    "ContactLineConfig",
    "ContactLineLabel",
    "label_contact_line",
    "line_error",
    "label_episode_contact_lines",
    "tool_clearance",
]

LABELER_NAME = "contact_line"
# 4: the sampled plane fit and the faster clustering / hinge fit (docs/labelers.md, "Speed"): lines move
# by micrometres, so labels of version 3 are not reused for version 4 results.
LABELER_VERSION = "4"

_CONTACT_FROM = ("line", "ft", "both", "either")
_REFINE = ("edge", "none")


@dataclass(frozen=True)
class ContactLineConfig:
    """Parameters of the contact-line labeler (SI units: metres, newtons, seconds)."""

    band_min: float | None = None
    """Lowest height above the table kept, m; None: band_min_sigmas x the table's measured noise (so the table drops out)."""
    band_min_sigmas: float = 3.5
    """With band_min None: the band starts this many noise σ above the plane (σ from the table inliers' MAD)."""
    band_min_floor: float = 0.3e-3
    """With band_min None: never start the band lower than this, m."""
    band_max: float = 4.0e-3
    """Highest height kept, m: under the lowest point of a tool hovering 5 mm up, with 2σ of noise to spare."""
    box_size: tuple[float, float, float] = (0.5, 0.5, 0.5)
    """Full side lengths of the clip box along its x, y, z axes, m (thesis: a 0.5 m box around E)."""
    box_center_E: tuple[float, float, float] = (0.0, 0.0, 0.2)
    """Box centre in the end-effector frame E, m (20 cm out along the flange's z, toward the tool tip)."""
    cluster_radius: float = 3.0e-3
    """Single-linkage radius, m: points closer than this join one cluster (> 2x the scan spacing)."""
    min_cluster_points: int = 20
    """Clusters with fewer points are noise; no line is found when none is this big."""
    force_threshold: float = 2.0
    """|f| above which F/T says "contact", N (bias-removed force, any frame: its norm is frame-free)."""
    contact_from: str = "line"
    """Binary contact from: "line" (a line was found), "ft" (force), "both" (and) or "either" (or)."""
    refine: str = "edge"
    """"edge": snap the line to the cluster's lowest outer boundary; "none": the two furthest points."""
    edge_bin: float = 2.0e-3
    """Bin width along the line for the "edge" boundary, m."""
    edge_depth: float = 1.5e-3
    """Points within this distance behind the edge give the edge's height per bin, m."""
    lift_tol: float = 1.0e-3
    """An edge stretch this much higher than the edge's flat part has lifted off the table, m."""
    min_edge_slope: float = 0.05
    """Below this height-per-metre slope across the cluster there is no "outer" side: keep the furthest pair."""
    project_to_table: bool = True
    """Put the endpoints on the table plane (the contact lies on it)."""
    refine_with_wrench: bool = False
    """Cut the line to the contact the wrench's centre of pressure implies (needs the wrench; see
    :func:`_wrench_cut`). Off: the scan alone decides, as in the thesis."""
    cop_fraction: float = 1.0 / 3.0
    """Where a partial contact's centre of pressure lies, as a fraction of its length from its loaded end:
    1/3 when pressure grows linearly with how far the edge presses in (an elastic table or penalty contact,
    a triangular load); 1/2 for a uniform load."""
    cop_tol: float = 3.0e-3
    """The centre of pressure must lie this far nearer an end than a full-length contact allows before the line
    is cut, m (the F/T's noise moves it by a few millimetres)."""
    cop_max_offset: float = 1.0e-2
    """A centre of pressure further than this from the scan's line (across it, or past its ends) is a load the
    line does not explain (another contact, a bad wrench): the line is kept, m."""
    plane_threshold: float = 1.0e-3
    """RANSAC inlier distance for the table plane, m (~2σ of the scan noise)."""
    plane_iterations: int = 200
    """RANSAC hypotheses for the table plane."""
    seed: int = 0
    """Seed of the plane fit's RANSAC (the only randomness)."""
    table_plane: tuple[float, float, float, float] | None = None
    """Known table plane [nx, ny, nz, d] in W, normal up; skips the fit."""
    wrench_window_s: float = 0.05
    """Stage only: the wrench label is the mean of the samples within ±this of the scan time, s."""
    max_time_gap_s: float = 0.1
    """Stage only: a scan with no pose (or needed wrench) sample within this time is bad data, s."""

    def __post_init__(self) -> None:
        def bad(msg: str) -> ContactkitError:
            return ContactkitError(f"contact_line config: {msg}")

        if self.band_min is not None and not 0 <= self.band_min < self.band_max:
            raise bad(f"need 0 <= band_min < band_max, got {self.band_min} and {self.band_max}")
        if not 0 <= self.band_min_floor < self.band_max or not self.band_min_sigmas > 0:
            raise bad("need band_min_sigmas > 0 and 0 <= band_min_floor < band_max")
        if len(self.box_size) != 3 or any(not s > 0 for s in self.box_size):
            raise bad(f"box_size must be three positive lengths, got {self.box_size}")
        if len(self.box_center_E) != 3:
            raise bad(f"box_center_E must have three entries, got {self.box_center_E}")
        if not 0 < self.cop_fraction <= 0.5:
            raise bad(f"cop_fraction must be in (0, 0.5], got {self.cop_fraction}")
        for name in ("cluster_radius", "edge_bin", "edge_depth", "lift_tol", "plane_threshold", "wrench_window_s",
                     "max_time_gap_s", "cop_tol", "cop_max_offset"):
            if not getattr(self, name) > 0:
                raise bad(f"{name} must be > 0, got {getattr(self, name)}")
        if self.min_cluster_points < 2:
            raise bad(f"min_cluster_points must be >= 2, got {self.min_cluster_points}")
        if self.contact_from not in _CONTACT_FROM:
            raise bad(f"contact_from must be one of {', '.join(_CONTACT_FROM)}, got {self.contact_from!r}")
        if self.refine not in _REFINE:
            raise bad(f"refine must be one of {', '.join(_REFINE)}, got {self.refine!r}")
        if self.table_plane is not None:
            p = np.asarray(self.table_plane, dtype=np.float64)
            if p.shape != (4,) or not np.all(np.isfinite(p)) or abs(np.linalg.norm(p[:3]) - 1) > 1e-6:
                raise bad("table_plane must be [nx, ny, nz, d] with a unit normal")

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None) -> ContactLineConfig:
        """Build from a plain or OmegaConf mapping; unknown keys are an error."""
        return _from_mapping(cls, cfg, what="contact_line config",
                             convert=dict.fromkeys(("box_size", "box_center_E", "table_plane"), _float_tuple))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples as lists), as stored in the label attrs."""
        out = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def _float_tuple(v: Any) -> tuple[float, ...] | None:
    return None if v is None else tuple(float(x) for x in v)


@dataclass(frozen=True)
class ContactLineLabel:
    """One scan's contact label.

    contact: the binary contact flag c_b.
    line_W: (2, 3) float64 endpoints in W, metres, canonical order; None when
        no line was found (independent of ``contact``: with ``contact_from``
        "ft" a contact may have no line, and the other way round).
    line_E: (2, 3) the same endpoints in E; None without a line or without X_WE.
    n_points: points in the cluster the line came from (0 without a line).
    plane: (4,) the table plane [n, d] in W, normal pointing up (away from the table).
    clearance: height above the table of the lowest tool point the scan shows, m (the gap a hovering tool
        leaves; about the band's lower end in contact); NaN when no cluster of ``min_cluster_points`` lies
        in the clip box above the band's lower end. See :func:`tool_clearance`.
    """

    contact: bool
    line_W: np.ndarray | None
    line_E: np.ndarray | None
    n_points: int
    plane: np.ndarray = field(repr=False)
    clearance: float = float("nan")


# --------------------------------------------------------------------------- geometry


def line_error(pred: np.ndarray, true: np.ndarray) -> float | np.ndarray:
    """Mean endpoint distance between two lines, the better of both orders, metres.

    pred, true: (2, 3) or batched (..., 2, 3). The thesis' line metric
    (3.2: "the average Euclidean distance between the line endpoints"),
    made order-free because a line's two ends carry no identity. Returns a
    float for (2, 3) inputs, else (...,) float64.
    """
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    if p.shape[-2:] != (2, 3) or t.shape[-2:] != (2, 3):
        raise ContactkitError(f"lines must be (..., 2, 3), got {p.shape} and {t.shape}")
    same = 0.5 * np.linalg.norm(p - t, axis=-1).sum(axis=-1)
    swap = 0.5 * np.linalg.norm(p - t[..., ::-1, :], axis=-1).sum(axis=-1)
    err = np.minimum(same, swap)
    return float(err) if err.ndim == 0 else err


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
        P, h = np.take(P, low, axis=0), h[low]
    # The third-lowest point of the big enough clusters (or their highest, when they hold fewer),
    # found without clustering all of them (lowest_clustered).
    lowest = lowest_clustered(P, h, cfg.cluster_radius, cfg.min_cluster_points, 3)
    return float(h[lowest[-1]]) if len(lowest) else float("nan")


_PLANE_SAMPLES = 20000
"""The table plane is fitted on a seeded sample of this many scan points."""


def _table_plane(
    points_W: np.ndarray, X_WE: np.ndarray | None, cfg: ContactLineConfig
) -> tuple[np.ndarray, float, np.ndarray]:
    """The table plane in W with its normal pointing up (toward the tool), the scan's noise σ (m), and the
    height above that plane of every scan point, (N,) m.

    The plane (RANSAC and its least-squares refits) comes from a seeded sample of ``_PLANE_SAMPLES``
    points: the table holds most of a scan, and 20k of its points fix its offset to a few micrometres,
    so the whole cloud is touched only for the heights. σ is the robust spread (1.4826 x MAD) of the
    heights within ``plane_threshold`` of the plane, over the whole scan: the table's own scatter.
    """
    n = len(points_W)
    if n > _PLANE_SAMPLES:
        pick = np.random.default_rng((cfg.seed, 1)).choice(n, _PLANE_SAMPLES, replace=False)
        sample = np.take(points_W, pick, axis=0)
    else:
        sample = points_W
    if cfg.table_plane is not None:
        plane = np.asarray(cfg.table_plane, dtype=np.float64)
        h = signed_distance(plane, points_W)
    else:
        fit = fit_plane_ransac(sample, threshold=cfg.plane_threshold, iterations=cfg.plane_iterations,
                               seed=cfg.seed, max_samples=_PLANE_SAMPLES)
        plane = fit.plane
        if X_WE is not None:
            # The end effector is always above the table it touches.
            plane = orient_plane(plane, X_WE[:3, 3])
        h = signed_distance(plane, points_W)
        if X_WE is None:
            # No pose: a scanner sees the table from above, so what is not
            # table (objects, the tool, the arm) lies on the up side.
            far = 3 * cfg.plane_threshold
            if np.count_nonzero(h < -far) > np.count_nonzero(h > far):
                plane = -plane
                np.negative(h, out=h)
    # σ from every table point, not the sample: the band starts at 3.5σ, and
    # the edge's knots can jump with a band start a few micrometres off.
    near = h[np.abs(h) < cfg.plane_threshold]
    sigma = 1.4826 * float(np.median(np.abs(near - np.median(near)))) if len(near) else cfg.plane_threshold
    return plane, sigma, h


def _edge_line(
    C: np.ndarray, hC: np.ndarray, Q: np.ndarray, hQ: np.ndarray, plane: np.ndarray, band_min: float,
    cfg: ContactLineConfig,
) -> np.ndarray | None:
    """The contact edge of a cluster, (2, 3) on the table plane, or None to fall back.

    C: (K, 3) cluster points in W, hC: (K,) their heights above the plane;
    Q: (M, 3) the scan points in the clip box above the band's lower end (no
    lower point can be the edge), hQ: (M,) their heights; band_min: the band's
    lower end in use, m.

    Within the cluster, heights rise from the contact edge toward the tool
    (the blade leaves the table there), so the edge is the boundary on the
    low side: per bin along the cluster's main axis, the outermost point; a
    line through those (outlier bins rejected) is the edge, cut where the
    contact ends along it (:func:`_lift_off_ends`).
    """
    B = plane_basis(plane)
    o = np.ones(len(C)) @ C / len(C)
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


def _bin_medians(bins: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The median of ``x`` in each occupied bin, bins ascending: (B,) float64, as ``np.median`` per bin.

    bins: (M,) int bin of each value, x: (M,) values. One sort for all bins (values ordered within their
    bin); a bin's median is its middle value, or the mean of its two middle values.
    """
    order = np.lexsort((x, bins))
    xs, bs = x[order], bins[order]
    starts = np.flatnonzero(np.r_[True, bs[1:] != bs[:-1]])
    counts = np.diff(np.r_[starts, len(bs)])
    return (xs[starts + (counts - 1) // 2] + xs[starts + counts // 2]) / 2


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
    hb, sb = _bin_medians(bins, h), _bin_medians(bins, s)
    n = len(sb)
    if n < 4:
        return s0, s1
    # All knot pairs (i < j): columns [1, max(0, s - s_j), max(0, s_i - s)].
    # The normal equations come from per-knot sums (O(n^2) in all, not
    # O(n) per pair): the two hinge columns never overlap (one is non-zero
    # only above s_j, the other only below s_i < s_j), so their product sums
    # to zero.
    i, j = np.triu_indices(n, k=1)  # the flat part spans at least two bins
    up = np.maximum(0.0, sb[None, :] - sb[:, None])  # up[j, m] = max(0, s_m - s_j)
    down = np.maximum(0.0, sb[:, None] - sb[None, :])  # down[i, m] = max(0, s_i - s_m)
    su, sd = up.sum(axis=1), down.sum(axis=1)
    AtA = np.zeros((len(i), 3, 3))
    AtA[:, 0, 0] = n
    AtA[:, 0, 1] = AtA[:, 1, 0] = su[j]
    AtA[:, 0, 2] = AtA[:, 2, 0] = sd[i]
    AtA[:, 1, 1] = (up * up).sum(axis=1)[j]
    AtA[:, 2, 2] = (down * down).sum(axis=1)[i]
    AtA += 1e-12 * np.eye(3)
    Atb = np.stack([np.full(len(i), hb.sum()), (up @ hb)[j], (down @ hb)[i]], axis=1)
    coef = np.linalg.solve(AtA, Atb[..., None])[..., 0]
    fit = coef[:, :1] + coef[:, 1:2] * up[j] + coef[:, 2:3] * down[i]  # (pairs, n)
    sse = np.sum((fit - hb) ** 2, axis=1)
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


def _wrench_cut(line_W: np.ndarray, plane: np.ndarray, wrench_W: np.ndarray, cfg: ContactLineConfig) -> np.ndarray:
    """The part of a scan's line that the wrench says carries the load, (2, 3) in W.

    line_W: (2, 3) endpoints on the table plane; plane: [n, d] in W; wrench_W: (6,) force and moment
    about W's origin. The wrench's line of action ``{F×M/|F|² + sF}`` meets the plane at the centre of
    pressure c. A contact spanning the whole line puts c at least ``cop_fraction`` of its length from
    either end (a triangular load gives exactly that, a level edge's even load the middle); c nearer an
    end than that, by more than ``cop_tol``, means only that end's stretch touches, of length
    ``distance(c, end) / cop_fraction``. The line is returned unchanged when the normal force is under
    ``force_threshold`` or c lies more than ``cop_max_offset`` off the line.
    """
    F, M = wrench_W[:3], wrench_W[3:]
    n, d = plane[:3], float(plane[3])
    nF = float(n @ F)
    if abs(nF) < cfg.force_threshold:
        return line_W
    p0 = np.cross(F, M) / float(F @ F)
    c = p0 - F * (float(n @ p0) + d) / nF
    a, b = line_W
    L = float(np.linalg.norm(b - a))
    if L <= 2 * cfg.cop_tol:
        return line_W
    u = (b - a) / L
    s = float((c - a) @ u)
    if np.linalg.norm(c - a - s * u) > cfg.cop_max_offset or not -cfg.cop_max_offset <= s <= L + cfg.cop_max_offset:
        return line_W
    near = min(s, L - s)
    if near >= cfg.cop_fraction * L - cfg.cop_tol:
        return line_W
    length = max(near, 0.0) / cfg.cop_fraction
    return np.stack([a, a + length * u]) if s <= L - s else np.stack([b - length * u, b])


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
    if not np.isfinite(points_W).all():  # a whole-array check first: a clean scan is not copied
        points_W = np.compress(np.all(np.isfinite(points_W), axis=1), points_W, axis=0)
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

    plane, sigma, h = _table_plane(points_W, X_WE, cfg)
    band_min = cfg.band_min
    if band_min is None:
        band_min = min(max(cfg.band_min_sigmas * sigma, cfg.band_min_floor), 0.5 * cfg.band_max)
    # Everything below is about points above the band's lower end (a few
    # percent of a scan: the tool, the clutter): select them once.
    up = np.flatnonzero(h >= band_min)
    P_up, h_up = np.take(points_W, up, axis=0), h[up]

    if X_WE is not None:
        X_WB = X_WE @ make_pose(p=np.asarray(cfg.box_center_E, dtype=np.float64))
    else:
        above = np.compress(h_up > band_min, P_up, axis=0)
        centre = np.median(above, axis=0) if len(above) else points_W.mean(axis=0)
        X_WB = make_pose(plane_basis(plane), centre)
    boxed = in_box(P_up, X_WB, cfg.box_size)
    Q, hQ = np.compress(boxed, P_up, axis=0), h_up[boxed]  # in the box, above the band's lower end
    clearance = tool_clearance(Q, hQ, cfg)
    cand = hQ <= cfg.band_max
    P, hP = np.compress(cand, Q, axis=0), hQ[cand]

    line_W = None
    n_points = 0
    if len(P) >= cfg.min_cluster_points:
        labels = radius_clusters(P, cfg.cluster_radius)
        members = labels == 0  # labels are ranked by size: 0 is the largest
        if members.sum() >= cfg.min_cluster_points:
            C, hC = np.compress(members, P, axis=0), hP[members]
            n_points = int(len(C))
            line_W = _edge_line(C, hC, Q, hQ, plane, band_min, cfg) if cfg.refine == "edge" else None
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


# --------------------------------------------------------------------------- stage


def _stream(group, name: str, episode: str):
    try:
        return group[name]
    except KeyError:
        raise EpisodeError(f"{episode}: stream {name!r} is missing from the episode store") from None


def _nearest(t_src: np.ndarray, t: int) -> int:
    i = int(np.searchsorted(t_src, t))
    if i == 0:
        return 0
    if i == len(t_src):
        return len(t_src) - 1
    return i if t_src[i] - t < t - t_src[i - 1] else i - 1


@LABELERS.register("contact_line")
def label_episode_contact_lines(episode_group, dest: Path, cfg: Mapping[str, Any] | None) -> dict:
    """Label every scan of one episode; write a fresh zarr v3 group at ``dest``.

    episode_group: the episode's zarr group in ``episodes.zarr`` with
        ``scans`` (``t`` [K] int64 ns, ``points`` float32 [M, 3] m in W,
        ``offsets`` int64 [K+1]), ``ee_pose`` (``t``, ``data`` [N, 4, 4]) and,
        when ``contact_from`` or ``refine_with_wrench`` needs it, ``wrench`` (``t``, ``data`` [N, 6], F).
    dest: path of the group to create (must not exist); the runner renames it
        to ``<out>/labels.zarr/<episode_id>/contact_line``.
    cfg: the stage's config section, keys of :class:`ContactLineConfig`.

    Writes ``t`` int64 [K], ``data`` float64 [K, 2, 3] (line in W, NaN when
    none), ``contact`` bool [K], ``line_E`` float64 [K, 2, 3] (NaN when none),
    ``n_points`` int64 [K], ``clearance`` float64 [K] (m, NaN when no tool was seen); attrs ``units``,
    ``frame``, ``labeler``. The pose
    at each scan is interpolated (linear + slerp); the wrench is the mean of
    the samples within ``wrench_window_s``. Returns a summary dict.

    Raises EpisodeError (the runner quarantines the episode) for a missing
    stream, no scans, an empty or malformed scan, or a scan with no pose or
    wrench within ``max_time_gap_s``.
    """
    import zarr

    config = ContactLineConfig.from_dict(cfg)
    episode = Path(str(episode_group.path or episode_group.name)).name or "episode"
    scans = _stream(episode_group, "scans", episode)
    try:
        t_scan = np.asarray(scans["t"][:], dtype=np.int64)
        offsets = np.asarray(scans["offsets"][:], dtype=np.int64)
        points = scans["points"]
    except KeyError as exc:
        raise EpisodeError(f"{episode}: scans group lacks array {exc.args[0]!r}") from None
    K = len(t_scan)
    if K == 0:
        raise EpisodeError(f"{episode}: scans stream holds no scans")
    if offsets.shape != (K + 1,) or offsets[0] != 0 or np.any(np.diff(offsets) < 0) or offsets[-1] != points.shape[0]:
        raise EpisodeError(f"{episode}: scans/offsets is not a valid [K+1] index into scans/points")

    pose = _stream(episode_group, "ee_pose", episode)
    t_pose = np.asarray(pose["t"][:], dtype=np.int64)
    X_pose = np.asarray(pose["data"][:], dtype=np.float64)
    if len(t_pose) == 0:
        raise EpisodeError(f"{episode}: ee_pose stream is empty")
    gap_ns = int(config.max_time_gap_s * 1e9)
    X_WE_all = interpolate_poses(t_pose, X_pose, t_scan)

    wrench_t = wrench_d = None
    X_EF = None
    if config.refine_with_wrench:
        meta = dict(episode_group.attrs.get("episode", {}))
        try:
            X_EF = np.asarray(meta.get("calibration", {}).get("ft", {}).get("X_EF", np.eye(4)), np.float64)
        except (TypeError, ValueError):
            raise EpisodeError(f"{episode}: calibration.ft.X_EF is not a 4x4 pose") from None
    if config.contact_from != "line" or config.refine_with_wrench:
        wrench = _stream(episode_group, "wrench", episode)
        wrench_t = np.asarray(wrench["t"][:], dtype=np.int64)
        wrench_d = np.asarray(wrench["data"][:], dtype=np.float64)
        if len(wrench_t) == 0:
            raise EpisodeError(f"{episode}: wrench stream is empty")
    win_ns = int(config.wrench_window_s * 1e9)

    data = np.full((K, 2, 3), np.nan)
    line_E = np.full((K, 2, 3), np.nan)
    contact = np.zeros(K, dtype=bool)
    n_points = np.zeros(K, dtype=np.int64)
    clearance = np.full(K, np.nan)
    for k in range(K):
        t = int(t_scan[k])
        if abs(int(t_pose[_nearest(t_pose, t)]) - t) > gap_ns:
            raise EpisodeError(f"{episode}: scan at t={t} ns has no ee_pose within {config.max_time_gap_s} s")
        w = None
        if wrench_t is not None:
            lo = np.searchsorted(wrench_t, t - win_ns, side="left")
            hi = np.searchsorted(wrench_t, t + win_ns, side="right")
            if hi > lo:
                w = wrench_d[lo:hi].mean(axis=0)
            else:
                j = _nearest(wrench_t, t)
                if abs(int(wrench_t[j]) - t) > gap_ns:
                    raise EpisodeError(f"{episode}: scan at t={t} ns has no wrench within {config.max_time_gap_s} s")
                w = wrench_d[j]
        pts = np.asarray(points[offsets[k]:offsets[k + 1]], dtype=np.float64)
        if not np.isfinite(pts).all():  # a clean scan is not copied
            pts = np.compress(np.all(np.isfinite(pts), axis=1), pts, axis=0)
        if len(pts) < 3:
            raise EpisodeError(f"{episode}: scan {k} at t={t} ns is empty ({len(pts)} finite points)")
        try:
            lab = label_contact_line(pts, X_WE_all[k], w, config, X_EF=X_EF)
        except ContactkitError as exc:
            raise EpisodeError(f"{episode}: scan {k} at t={t} ns: {exc}") from None
        contact[k] = lab.contact
        n_points[k] = lab.n_points
        clearance[k] = lab.clearance
        if lab.line_W is not None:
            data[k] = lab.line_W
            line_E[k] = lab.line_E

    dest = Path(dest)
    out = zarr.open_group(str(dest), mode="w-", zarr_format=3)
    labeler = {"name": LABELER_NAME, "version": LABELER_VERSION, "config": config.to_dict()}
    out.attrs.update({"units": "m", "frame": "W", "labeler": labeler, "schema_version": 1})
    out.create_array("t", data=t_scan, attributes={"units": "ns"})
    out.create_array("data", data=data, attributes={"units": "m", "frame": "W", "doc": "contact line endpoints, NaN when none"})
    out.create_array("contact", data=contact, attributes={"doc": "binary contact c_b"})
    out.create_array("line_E", data=line_E, attributes={"units": "m", "frame": "E", "doc": "endpoints in E at the scan"})
    out.create_array("n_points", data=n_points, attributes={"doc": "points in the line's cluster"})
    out.create_array("clearance", data=clearance, attributes={
        "units": "m", "doc": "height above the table of the lowest tool point in the clip box, NaN when none"})
    return {
        "scans": K,
        "contact": int(contact.sum()),
        "lines": int(np.isfinite(data[:, 0, 0]).sum()),
        "mean_cluster_points": float(n_points[n_points > 0].mean()) if np.any(n_points > 0) else 0.0,
    }

