"""The rigid-body baseline of thesis 3.4.2, behind the same planning interface as the learned model."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from contactkit.errors import ContactkitError, SchemaError
from contactkit.geometry.so3_torch import invert_pose, transform_points
from contactkit.models.contact_dynamics.geometry import propagate_poses


@dataclass
class RigidBaselineConfig:
    """Knowledge the rigid-body baseline assumes (thesis 3.4.2) and how it reads contact off it."""

    table_point_W: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """A point on the table plane in W, metres."""
    table_normal_W: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Table normal in W pointing into free space (normalised on use)."""
    penetration_tol: float = 0.0
    """A tool point is in the table when its height above the plane is below this, metres."""
    free_band: float = 0.002
    """Out of contact, the line is read from points within this height of the lowest one, metres."""
    max_points: int = 256
    """The tool cloud is subsampled (fixed stride) to at most this many points."""
    chunk: int = 256
    """Poses per chunk in the furthest-pair search (bounds memory at chunk x N x N)."""

    def __post_init__(self) -> None:
        if len(self.table_point_W) != 3 or len(self.table_normal_W) != 3:
            raise SchemaError("RigidBaselineConfig: table_point_W and table_normal_W need 3 values each")
        if sum(v * v for v in self.table_normal_W) <= 0:
            raise SchemaError("RigidBaselineConfig.table_normal_W: must be non-zero")
        if self.free_band < 0 or self.max_points < 2 or self.chunk < 1:
            raise SchemaError("RigidBaselineConfig: need free_band >= 0, max_points >= 2, chunk >= 1")


class RigidBaseline(nn.Module):
    """The tool treated as rigid, commands executed exactly (thesis 3.4.2).

    Given the undeformed tool cloud in E and the table plane in W, poses are
    propagated with the commanded actions only, the cloud is moved rigidly with
    them, ``c_b = 1`` when any point penetrates the table, and the contact line
    is the furthest pair of the penetrating points. Out of contact (the thesis
    leaves the line undefined there) the line is the furthest pair of the
    points within ``free_band`` of the lowest point, i.e. where contact would
    start, which gives the planner a distance to reduce. No wrench is
    predicted (no ``wrench`` key). It ignores the observation: it has the tool
    model instead, so ``encode`` returns an empty state and it needs X_WE0.

    tool_points_E: (N, 3) metres, the undeformed tool surface in E.
    """

    def __init__(self, tool_points_E: torch.Tensor, cfg: RigidBaselineConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or RigidBaselineConfig()
        tool = torch.as_tensor(tool_points_E, dtype=torch.float64)
        if tool.ndim != 2 or tool.shape[1] != 3 or tool.shape[0] < 2 or not torch.isfinite(tool).all():
            raise SchemaError(f"RigidBaseline: tool_points_E must be finite (N>=2, 3), got {tuple(tool.shape)}")
        stride = -(-tool.shape[0] // cfg.max_points)
        normal = torch.tensor(cfg.table_normal_W, dtype=torch.float64)
        self.register_buffer("tool_points_E", tool[::stride].contiguous())
        self.register_buffer("table_point_W", torch.tensor(cfg.table_point_W, dtype=torch.float64))
        self.register_buffer("table_normal_W", normal / normal.norm())

    def encode(self, points: torch.Tensor, wrench_hist: torch.Tensor | None = None) -> torch.Tensor:
        """Planning-interface encode: the baseline ignores observations; returns (B, 0)."""
        return points.new_zeros(points.shape[0], 0)

    def unroll(
        self, state: torch.Tensor, actions: torch.Tensor, X_WE0: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Planning-interface unroll; ``state`` is unused. See :meth:`predict`."""
        if X_WE0 is None:
            raise ContactkitError("RigidBaseline needs X_WE0: it finds contact against the table in W")
        return self.predict(X_WE0, actions)

    def predict(self, X_WE0: torch.Tensor, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """Rigid contact features along commanded actions.

        X_WE0: (B, 4, 4); actions: (B, T, 6). Returns ``X_WE`` (B,T+1,4,4)
        commanded poses, ``contact_prob`` (B,T+1) in {0, 1}, ``line_W`` and
        ``line`` (in each E_t) (B,T+1,2,3) metres, float64 on X_WE0's device.
        """
        X_WE = propagate_poses(X_WE0.to(torch.float64), actions.to(torch.float64))
        B, T1 = X_WE.shape[:2]
        flat = X_WE.flatten(0, 1)
        lines_W, contact = [], []
        for X in flat.split(self.cfg.chunk):
            p_W = transform_points(X, self.tool_points_E)  # (C, N, 3)
            height = (p_W - self.table_point_W) @ self.table_normal_W  # (C, N)
            in_table = height < self.cfg.penetration_tol
            touching = in_table.any(-1)
            near_lowest = height <= height.amin(-1, keepdim=True) + self.cfg.free_band
            chosen = torch.where(touching[:, None], in_table, near_lowest)
            lines_W.append(_furthest_pair(p_W, chosen))
            contact.append(touching)
        line_W = torch.cat(lines_W).unflatten(0, (B, T1))
        return {
            "X_WE": X_WE,
            "contact_prob": torch.cat(contact).unflatten(0, (B, T1)).to(torch.float64),
            "line_W": line_W,
            "line": transform_points(invert_pose(X_WE), line_W),
        }


def _furthest_pair(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The two furthest masked points per row: (C, N, 3), (C, N) bool -> (C, 2, 3).

    Every row must have at least one masked point (a single point gives a
    degenerate line at that point).
    """
    d = torch.cdist(points, points)
    pair = mask[:, :, None] & mask[:, None, :]
    d = torch.where(pair, d, torch.full_like(d, -1.0))
    N = points.shape[1]
    best = d.flatten(1).argmax(-1)
    i, j = best // N, best % N
    rows = torch.arange(points.shape[0], device=points.device)
    return torch.stack([points[rows, i], points[rows, j]], dim=1)
