"""Occlusion augmentation for point-cloud inputs (thesis 3.4.4, Appendix A.2.2).

"Full Model + Aug" trains on clouds with random ellipsoids inserted and the
points they would hide removed by hidden point removal (HPR, Katz et al.
2007), so the model sees occluders it will meet on the robot (an object to
scrape, obstacles, the arm). The shard stage applies :func:`augment_cloud`
per sample when its ``occlusion`` option is set; :func:`occlude` is the
operation itself.

What is removed: an original point goes if HPR finds it hidden with the
ellipsoids present *and* visible without them. A cloud from a depth sensor
at the viewpoint was all visible to begin with; HPR's own misses on noisy
surfaces (it calls a few points in small dents hidden even with no occluder)
therefore never remove points by themselves: for those few, an exact
segment-ellipsoid test decides. Of each ellipsoid, the part
HPR finds visible is kept (the side facing the camera), as a sensor would
see it.

All points and the viewpoint are in one frame, metres (chapter III: the end
effector frame E, viewpoint the camera position ``p_EC``). Deterministic for
a given ``numpy.random.Generator`` state.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError
from contactkit.geometry.pointcloud import hidden_point_removal

__all__ = [
    "Ellipsoid",
    "OcclusionConfig",
    "Occlusion",
    "sample_ellipsoids",
    "ellipsoid_surface_points",
    "apply_occluders",
    "occludes",
    "occlude",
    "augment_cloud",
]


@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid ``{c + R diag(radii) u : |u| = 1}``.

    center: (3,) m; R: (3, 3) rotation of its axes; radii: (3,) semi-axes, m.
    """

    center: np.ndarray
    R: np.ndarray
    radii: np.ndarray

    def area(self) -> float:
        """Surface area, m² (Knud Thomsen's formula, within ~1 %)."""
        a, b, c = self.radii
        p = 1.6075
        return float(4 * np.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p))


@dataclass(frozen=True)
class OcclusionConfig:
    """Occlusion augmentation parameters (the shard stage's ``occlusion`` option)."""

    probability: float = 1.0
    """Fraction of samples augmented; the rest pass through unchanged."""
    n_ellipsoids: tuple[int, int] = (1, 3)
    """Inclusive range of the number of ellipsoids per sample."""
    radii: tuple[float, float] = (0.01, 0.04)
    """Range of each semi-axis, m (drawn independently per axis)."""
    standoff: tuple[float, float] = (0.0, 0.05)
    """Gap between an ellipsoid and the cloud point it sits in front of, m."""
    spacing: float | None = None
    """Surface sample spacing on the ellipsoids, m; None: the cloud's median neighbour spacing."""
    max_points_per_ellipsoid: int = 20000
    """Cap on one ellipsoid's surface samples (a big ellipsoid near a dense cloud)."""
    hpr_radius_factor: float = 1.0e4
    """HPR flipping radius over the furthest point's distance: larger keeps more points on smooth surfaces."""
    visibility: str = "hpr"
    """"hpr": hidden point removal decides what is hidden (thesis); "exact": a segment-ellipsoid test."""

    def __post_init__(self) -> None:
        def bad(msg: str) -> ContactkitError:
            return ContactkitError(f"occlusion config: {msg}")

        if not 0.0 <= self.probability <= 1.0:
            raise bad(f"probability must be in [0, 1], got {self.probability}")
        lo, hi = self.n_ellipsoids
        if not 0 <= lo <= hi:
            raise bad(f"n_ellipsoids must be a range 0 <= lo <= hi, got {self.n_ellipsoids}")
        if not 0 < self.radii[0] <= self.radii[1]:
            raise bad(f"radii must be a range 0 < lo <= hi in m, got {self.radii}")
        if not 0 <= self.standoff[0] <= self.standoff[1]:
            raise bad(f"standoff must be a range 0 <= lo <= hi in m, got {self.standoff}")
        if self.spacing is not None and not self.spacing > 0:
            raise bad(f"spacing must be > 0 m or null, got {self.spacing}")
        if self.visibility not in ("hpr", "exact"):
            raise bad(f"visibility must be 'hpr' or 'exact', got {self.visibility!r}")
        if self.hpr_radius_factor <= 1:
            raise bad(f"hpr_radius_factor must be > 1, got {self.hpr_radius_factor}")

    @classmethod
    def from_dict(cls, cfg: Mapping[str, Any] | None) -> OcclusionConfig:
        """Build from a plain or OmegaConf mapping; unknown keys are an error."""
        return _from_mapping(cls, cfg, what="occlusion config",
                             convert=dict.fromkeys(("n_ellipsoids", "radii", "standoff"), tuple))


@dataclass(frozen=True)
class Occlusion:
    """Result of :func:`occlude`.

    points: (M, 3) the kept original points (original order) followed by the
        visible ellipsoid points.
    kept: (N,) bool, which original points survive.
    n_inserted: number of ellipsoid points in ``points`` (its last rows).
    ellipsoids: the occluders used.
    """

    points: np.ndarray
    kept: np.ndarray
    n_inserted: int
    ellipsoids: list[Ellipsoid]


def _check(points: np.ndarray, viewpoint) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ContactkitError(f"occlusion needs (N, 3) points, got {points.shape}")
    if len(points) == 0:
        raise ContactkitError("occlusion needs a non-empty point cloud")
    if not np.all(np.isfinite(points)):
        raise ContactkitError("occlusion needs finite points (drop NaNs first)")
    V = np.asarray(viewpoint, dtype=np.float64)
    if V.shape != (3,) or not np.all(np.isfinite(V)):
        raise ContactkitError(f"viewpoint must be a finite (3,) position, got {V.shape}")
    return points, V


def median_spacing(points: np.ndarray, max_queries: int = 4000) -> float:
    """Median nearest-neighbour distance of a cloud, m (queried for an even stride of its points)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 1e-3
    stride = max(1, len(pts) // max_queries)
    d, _ = cKDTree(pts).query(pts[::stride], k=2)
    return float(np.median(d[:, 1]))


def occludes(ell: Ellipsoid, viewpoint, points: np.ndarray) -> np.ndarray:
    """(N,) bool: the segment from the viewpoint to each point crosses the ellipsoid.

    Exact: in the ellipsoid's unit-sphere coordinates the segment is a
    straight line, and the test is a quadratic's root in (0, 1).
    """
    V = np.asarray(viewpoint, dtype=np.float64)
    inv = 1.0 / np.asarray(ell.radii, dtype=np.float64)
    o = ((V - ell.center) @ ell.R) * inv
    d = ((np.asarray(points, dtype=np.float64) - V) @ ell.R) * inv
    a = np.einsum("ij,ij->i", d, d)
    b = 2.0 * d @ o
    c = o @ o - 1.0
    disc = b * b - 4.0 * a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    a = np.where(a > 0, a, 1.0)
    t0, t1 = (-b - sq) / (2 * a), (-b + sq) / (2 * a)
    # A crossing: the sphere's entry or exit lies strictly between eye and point.
    return (disc >= 0) & (((t0 > 0) & (t0 < 1)) | ((t1 > 0) & (t1 < 1)))


def sample_ellipsoids(
    points: np.ndarray, rng: np.random.Generator, viewpoint, cfg: OcclusionConfig | None = None
) -> list[Ellipsoid]:
    """Random occluders between the camera and the cloud.

    Each ellipsoid sits in front of a random cloud point p, on the ray from p
    to the viewpoint, ``max(radii) + standoff`` away from p (so it does not
    swallow p), with random semi-axes in ``cfg.radii`` and a uniformly random
    orientation. The cloud here is usually already clipped to the box around
    the end effector, so the occluders land near the tool.
    """
    cfg = cfg or OcclusionConfig()
    points, V = _check(points, viewpoint)
    n = int(rng.integers(cfg.n_ellipsoids[0], cfg.n_ellipsoids[1] + 1))
    out = []
    for _ in range(n):
        p = np.asarray(points[rng.integers(len(points))], dtype=np.float64)
        radii = rng.uniform(cfg.radii[0], cfg.radii[1], size=3)
        R = Rotation.random(random_state=rng).as_matrix()
        to_eye = V - p
        dist = float(np.linalg.norm(to_eye))
        if dist < 1e-9:
            continue
        gap = radii.max() + rng.uniform(cfg.standoff[0], cfg.standoff[1])
        # Never past the camera: an occluder behind the viewpoint hides nothing.
        gap = min(gap, 0.9 * dist)
        out.append(Ellipsoid(center=p + to_eye / dist * gap, R=R, radii=radii))
    return out


def ellipsoid_surface_points(ell: Ellipsoid, spacing: float, rng: np.random.Generator, max_points: int = 20000) -> np.ndarray:
    """Points spread uniformly by area over an ellipsoid's surface, ~``spacing`` apart.

    Directions uniform on the sphere are mapped onto the ellipsoid and
    thinned by rejection with the map's area stretch, so elongated
    ellipsoids are not denser at their tips. Returns (K, 3) float64, m.
    """
    n = int(np.clip(ell.area() / spacing**2, 16, max_points))
    r = np.asarray(ell.radii, dtype=np.float64)
    chunks, have = [], 0
    while have < n:
        u = rng.normal(size=(2 * n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        # Area stretch of u -> diag(r) u, relative to its maximum.
        accept = rng.random(2 * n) < np.linalg.norm(u / r, axis=1) * r.min()
        chunks.append(u[accept])
        have += int(accept.sum())
    u = np.concatenate(chunks)[:n]
    return ell.center + (u * r) @ ell.R.T


def apply_occluders(
    points: np.ndarray,
    ellipsoids: list[Ellipsoid],
    viewpoint,
    rng: np.random.Generator,
    spacing: float | None = None,
    hpr_radius_factor: float = 1.0e4,
    max_points_per_ellipsoid: int = 20000,
    visibility: str = "hpr",
) -> Occlusion:
    """Insert the ellipsoids' surfaces and remove what they hide from the viewpoint.

    points: (N, 3) finite, m. viewpoint: (3,) camera position, same frame.
    spacing: ellipsoid surface sampling, m (default: the cloud's median
    neighbour spacing, so occluders look as dense as the scene).
    visibility: "hpr" (thesis): hidden point removal on the union decides
    which original points are hidden (see the module docstring); "exact":
    the segment-ellipsoid test alone, which also resolves shadows closer
    than HPR's depth resolution (about ``R * (spacing / distance)**2 / 4``
    for flipping radius R: ~3 cm for the default factor at 0.8 m and 2 mm
    spacing). Either way an inserted point is kept only if it faces the
    camera and no other ellipsoid hides it ("hpr": and HPR calls it visible).
    """
    points, V = _check(points, viewpoint)
    if visibility not in ("hpr", "exact"):
        raise ContactkitError(f"visibility must be 'hpr' or 'exact', got {visibility!r}")
    if not ellipsoids:
        return Occlusion(points=points.copy(), kept=np.ones(len(points), bool), n_inserted=0, ellipsoids=[])
    spacing = spacing if spacing is not None else median_spacing(points)
    surfs = [ellipsoid_surface_points(e, spacing, rng, max_points_per_ellipsoid) for e in ellipsoids]
    # Inserted points a camera could see: on the camera-facing side (outward
    # normal R diag(1/r^2) R^T (x - c) toward the eye), not behind another occluder.
    shown_masks = []
    for i, (e, x) in enumerate(zip(ellipsoids, surfs)):
        normal = (((x - e.center) @ e.R) / e.radii**2) @ e.R.T
        ok = np.einsum("ij,ij->i", normal, V - x) > 0
        for j, other in enumerate(ellipsoids):
            if j != i:
                ok &= ~occludes(other, V, x)
        shown_masks.append(ok)
    surf, surf_ok = np.concatenate(surfs), np.concatenate(shown_masks)

    if visibility == "exact":
        blocked = np.any([occludes(e, V, points) for e in ellipsoids], axis=0)
        kept = ~blocked
    else:
        # One flipping radius for both HPR runs, so "visible" means the same in each.
        both = np.concatenate([points.astype(np.float64), surf])
        radius = hpr_radius_factor * float(np.linalg.norm(both - V, axis=1).max())
        vis_both = np.zeros(len(both), dtype=bool)
        vis_both[hidden_point_removal(both, V, radius=radius)] = True
        vis_alone = np.zeros(len(points), dtype=bool)
        vis_alone[hidden_point_removal(points, V, radius=radius)] = True
        # HPR cannot judge the points it hides with no occluder present (its
        # misses in small dents of a noisy surface); the exact test does.
        unsure = np.flatnonzero(~vis_alone)
        blocked = np.zeros(len(points), dtype=bool)
        if len(unsure):
            blocked[unsure] = np.any([occludes(e, V, points[unsure]) for e in ellipsoids], axis=0)
        kept = vis_both[: len(points)] | (~vis_alone & ~blocked)
        surf_ok &= vis_both[len(points):]
    shown = surf[surf_ok]
    out = np.concatenate([points[kept], shown.astype(points.dtype, copy=False)])
    return Occlusion(points=out, kept=kept, n_inserted=len(shown), ellipsoids=list(ellipsoids))


def occlude(
    points: np.ndarray,
    rng: np.random.Generator,
    *,
    viewpoint,
    n_ellipsoids: tuple[int, int] = (1, 3),
    radii: tuple[float, float] = (0.01, 0.04),
    standoff: tuple[float, float] = (0.0, 0.05),
    spacing: float | None = None,
    hpr_radius_factor: float = 1.0e4,
    visibility: str = "hpr",
) -> np.ndarray:
    """Occlusion augmentation of one cloud (thesis 3.4.4): (N, 3) -> (M, 3).

    points: (N, 3) finite, m. rng: the only randomness. viewpoint: (3,)
    camera position in the points' frame. n_ellipsoids: inclusive range of
    the number of occluders; radii: range of their semi-axes, m; standoff:
    their gap in front of the cloud, m; spacing: their surface sampling, m
    (None: match the cloud); hpr_radius_factor: see
    :func:`contactkit.geometry.pointcloud.hidden_point_removal`;
    visibility: "hpr" (thesis) or "exact" (see :func:`apply_occluders`).
    Returns the kept original points followed by the visible occluder
    points, in the input's float dtype. See :func:`apply_occluders` for the
    details (:class:`Occlusion` with masks).
    """
    cfg = OcclusionConfig(n_ellipsoids=n_ellipsoids, radii=radii, standoff=standoff, spacing=spacing,
                          hpr_radius_factor=hpr_radius_factor, visibility=visibility)
    return augment_cloud(points, rng, viewpoint, cfg)


def augment_cloud(points: np.ndarray, rng: np.random.Generator, viewpoint, cfg: OcclusionConfig) -> np.ndarray:
    """The shard stage's hook: with probability ``cfg.probability`` occlude, else pass through.

    Give each sample its own Generator (seeded from the job seed, episode and
    step) so that shards come out the same whatever order samples run in.
    """
    # probability 1 draws no coin, so occlude() and augment_cloud() agree.
    if cfg.probability < 1.0 and rng.random() >= cfg.probability:
        return np.asarray(points)
    ells = sample_ellipsoids(points, rng, viewpoint, cfg)
    return apply_occluders(points, ells, viewpoint, rng, cfg.spacing, cfg.hpr_radius_factor,
                           cfg.max_points_per_ellipsoid, cfg.visibility).points
