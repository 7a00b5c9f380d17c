"""The kinematic peg insertion of thesis 6.5.3 (Table 6.4): an open-loop insertion from an estimated rest pose.

The thesis grasps an object, estimates its rest pose ``o_r* = X_GO`` (tactile only), then moves the gripper
so that the object *as estimated* sits in a fixture built for it with 3 mm clearance, and releases it 5 mm
above the fixture's floor (or on a 5 N stop). Ours is kinematic, with no contact physics:

- **The fixture** (frame F: the hole's axis z_F, its top face at z_F = 0, its floor at z_F = −depth) has a
  hole whose cross-section is the object's footprint — the convex hull, in O's x–y plane, of the object's
  surface within ``depth`` of its lowest point along z_O — grown by **half the clearance per side**:
  ``clearance_total_m`` (3 mm) is the total clearance, hole width minus object width.
- **The command**: the gripper goes where the estimated object would stand upright in the hole, its
  lowest point ``release_height_m`` (5 mm) above the floor: ``X_FG = X_FO_cmd · o_r*⁻¹``. The true object
  is then at ``X_FO_cmd · o_r*⁻¹ · o_r``.
- **The descent**: the true object moves down along −z_F until its own lowest point is 5 mm above the floor
  (the walls are vertical, so an error along the descent changes nothing but where the stop happens).
- **Success**: no surface point of the true object penetrates the fixture (walls or top) by more than
  ``max_penetration_m`` (0.5 mm, our stand-in for the 5 N stop). A point below the top and outside the
  hole lies in the wall; its penetration is the smaller of its distance out of the hole (horizontal) and its
  depth below the top. The walls only grow deeper along the descent, so the final pose decides.

numpy and scipy only (``ConvexHull``). The object's mesh is in O (z_O the long axis, docs/tactile.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contactkit.config import from_mapping
from contactkit.errors import ContactkitError
from contactkit.geometry.sdf import sample_surface

__all__ = ["InsertionConfig", "InsertionResult", "Fixture"]


@dataclass(frozen=True)
class InsertionConfig:
    """The fixture and the success rule (thesis 6.5.3; ours where the thesis is silent)."""

    clearance_total_m: float = 0.003
    """Hole width minus object width (3 mm, 6.5.3), i.e. half of it on each side."""
    depth_m: float = 0.02
    """Depth of the hole (ours)."""
    release_height_m: float = 0.005
    """The object's lowest point ends this far above the floor (6.5.3: released 5 mm above it)."""
    max_penetration_m: float = 0.0005
    """A success penetrates the fixture by at most this (our kinematic stand-in for the 5 N stop)."""
    surface_points: int = 4000
    """Surface samples of the object (besides its vertices) checked against the walls."""

    @classmethod
    def from_mapping(cls, cfg):
        return from_mapping(cls, cfg, what="insertion config")

    def validate(self) -> None:
        if not (0.0 < self.clearance_total_m < 0.05 and 0.0 < self.depth_m < 0.5
                and 0.0 <= self.release_height_m < self.depth_m and 0.0 <= self.max_penetration_m < 0.01
                and 1 <= self.surface_points <= 1_000_000):
            raise ContactkitError(f"insertion config out of range: {self}")


@dataclass
class InsertionResult:
    """One insertion: whether it succeeded, the deepest penetration (m) and the pose error it came from."""

    success: bool
    penetration_m: float
    lateral_error_m: float
    """Horizontal offset of the true object's footprint centre from the hole's axis, m."""
    tilt_deg: float
    """Angle between the true object's z_O and the hole's axis, degrees."""

    def as_json(self) -> dict:
        return {"success": bool(self.success), "penetration_mm": 1e3 * self.penetration_m,
                "lateral_error_mm": 1e3 * self.lateral_error_m, "tilt_deg": self.tilt_deg}


def _hull(xy: np.ndarray) -> np.ndarray:
    """The convex hull's vertices, counter-clockwise (K, 2)."""
    from scipy.spatial import ConvexHull

    return xy[ConvexHull(xy).vertices]


def polygon_distance(poly: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Signed distance of points ``xy`` (N, 2) to the convex polygon ``poly`` (K, 2, counter-clockwise):
    positive outside (the distance to the boundary), negative inside."""
    a, b = poly, np.roll(poly, -1, axis=0)
    e = b - a  # (K, 2)
    rel = xy[:, None, :] - a[None]  # (N, K, 2)
    s = np.clip((rel * e).sum(-1) / (e * e).sum(-1), 0.0, 1.0)
    d = np.linalg.norm(rel - s[..., None] * e, axis=-1).min(axis=1)
    outside = (e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0] < 0).any(axis=1)  # right of an edge
    return np.where(outside, d, -d)


class Fixture:
    """The insertion fixture of one object mesh (vertices in O, faces), see the module doc."""

    def __init__(self, vertices, faces, config: InsertionConfig | None = None):
        self.cfg = config or InsertionConfig()
        self.cfg.validate()
        v = np.asarray(vertices, np.float64)
        f = np.asarray(faces, np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4 or not np.all(np.isfinite(v)):
            raise ContactkitError(f"insertion: the object's vertices must be finite (N >= 4, 3), got {v.shape}")
        samples, _ = sample_surface(v, f, self.cfg.surface_points, 0)
        self.points_O = np.vstack([v, samples])
        self.z_min = float(self.points_O[:, 2].min())
        low = self.points_O[self.points_O[:, 2] <= self.z_min + self.cfg.depth_m]
        self.footprint = _hull(low[:, :2])
        self.centre_xy = low[:, :2].mean(0)
        # the commanded pose of the estimated object in F: upright, lowest point at the release height
        self.X_FO_cmd = np.eye(4)
        self.X_FO_cmd[2, 3] = -self.cfg.depth_m + self.cfg.release_height_m - self.z_min

    def penetration(self, X_FO: np.ndarray) -> float:
        """The deepest penetration (m, ≥ 0) of the object at pose ``X_FO`` into the fixture."""
        x = self.points_O @ X_FO[:3, :3].T + X_FO[:3, 3]
        below = x[:, 2] < 0.0
        if not below.any():
            return 0.0
        xb = x[below]
        out = polygon_distance(self.footprint, xb[:, :2]) - self.cfg.clearance_total_m / 2
        pen = np.minimum(out, -xb[:, 2])
        return float(max(0.0, pen.max()))

    def insert(self, rest_estimate, rest_true) -> InsertionResult:
        """Insert open loop from the estimated rest pose ``o_r* = X_GO`` when the object truly sits at
        ``rest_true`` in the gripper; both 4x4 in the gripper frame G."""
        X_hat, X = (np.asarray(a, np.float64) for a in (rest_estimate, rest_true))
        for name, a in (("rest_estimate", X_hat), ("rest_true", X)):
            if a.shape != (4, 4) or not np.all(np.isfinite(a)):
                raise ContactkitError(f"insertion: {name} must be a finite 4x4 pose, got shape {a.shape}")
        X_FO = self.X_FO_cmd @ np.linalg.inv(X_hat) @ X
        x = self.points_O @ X_FO[:3, :3].T + X_FO[:3, 3]
        X_FO = X_FO.copy()
        X_FO[2, 3] += -self.cfg.depth_m + self.cfg.release_height_m - x[:, 2].min()  # the descent
        pen = self.penetration(X_FO)
        c = X_FO[:3, :3] @ np.array([*self.centre_xy, self.z_min]) + X_FO[:3, 3]
        cos = float(np.clip(X_FO[2, 2], -1.0, 1.0))
        return InsertionResult(pen <= self.cfg.max_penetration_m, pen,
                               float(np.linalg.norm(c[:2] - self.centre_xy)), float(np.degrees(np.arccos(cos))))
