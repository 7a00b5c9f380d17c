"""Dataset kind ``deformable_rigid``: windows of a sponge pushing or pivoting a rigid block (thesis ch. V, 5.3.1).

A sample is a window of ``horizon + 1`` consecutive recorded steps k..k+T of one ``kind: fem_push`` episode,
every one of them with the tool in contact (5.4.2 keeps only transitions in contact), cut from the ``dr``
labels (docs/deformable-rigid.md, "Labels"). Windows start every ``window_stride`` steps, as
``contact_dynamics`` cuts them. Every spatial quantity of step k is in E_k, the wrist frame at that step.

Sizes that vary between episodes are padded to fixed ones, so samples stack:

- the block's vertices (``object_vertices``: [x, y, z, table contact] per vertex, the vertex encoder's
  |V|×4 input) are padded to ``max_vertices`` by repeating the episode's first vertex, with its flag: a
  repeated point leaves a max-pooled PointNet feature unchanged. ``n_vertices`` says how many are real.
- the table's contacts (one candidate per block vertex) are padded the same way to ``max_vertices``; an
  absent contact — a vertex Drake reports inactive, or padding — has NaN point and force
  (``nan_missing``) and ``env_active`` false.
- the tool's partial cloud is resampled to ``n_points`` (repeats when fewer: again unchanged under max-pooling).

``delta_q[i]`` is the block's motion from step k+i to k+i+1: the translation of B's origin and the world
rotation increment ``R_WB(k+i+1)·R_WB(k+i)ᵀ`` as an axis-angle vector, both in the axes of E_{k+i}.
``action[i]`` is the command of that transition in E_{k+i}: ``X_WE(k+i)·T(action) = X_WE_cmd(k+i+1)``
(T(a) = [Rodrigues(a[3:]) | a[:3]], chapter III's convention).

Splits: by episode (``split.by: episode_id``); ``split.holdout_by: shape`` holds out a block shape
(``holdout: {test_unseen: [pentagon]}``): the ingester copies ``object.shape`` to the episode's ``shape``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from contactkit.config import from_mapping as _from_mapping
from contactkit.datasets.kinds import DatasetKind, Field, register_kind
from contactkit.errors import ContactkitError

KIND_NAME = "deformable_rigid"
SHAPE_CODES = {"rectangle": 0, "triangle": 1, "pentagon": 2}
TASK_CODES = {"push": 0, "pivot": 1}


@dataclasses.dataclass(frozen=True)
class DeformableRigidDataConfig:
    """How ``deformable_rigid`` samples are cut from a labelled push (the ``samples`` stage config)."""

    horizon: int = 4
    """T: transitions per window (windows hold T+1 steps; 5.4.2: an action horizon of 4)."""
    n_points: int = 512
    """P: points of the tool's partial cloud per step after resampling."""
    max_vertices: int = 16
    """|V| padded to this (a pentagonal prism has 10 vertices); an episode with more is refused."""
    window_stride: int = 1
    """Steps between the first steps of consecutive windows."""
    min_points: int = 16
    """A step whose partial cloud has fewer points ends the windows through it (the tool is out of view)."""
    label: str = "dr"
    """Label group in labels.zarr."""
    seed: int = 0
    """Seed of the resampling (mixed with episode id and step)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "DeformableRigidDataConfig":
        out = _from_mapping(cls, cfg, what="deformable_rigid", ignore_unknown=True)
        if min(out.horizon, out.n_points, out.max_vertices, out.window_stride, out.min_points) < 1:
            raise ContactkitError("deformable_rigid: horizon, n_points, max_vertices, window_stride and "
                                  "min_points must be >= 1")
        return out


def make_kind() -> DatasetKind:
    # Horizon, cloud size and vertex padding are set by the samples config; the manifest records it.
    T1 = T = P = V = None
    fields = (
        Field("step", "int64", (), "", "", "index of the window's first step in the episode"),
        Field("t_ns", "int64", (T1,), "ns", "", "simulated times of the window's steps"),
        Field("tool_points", "float32", (T1, P, 3), "m", "E_k", "segmented partial cloud of the tool, resampled"),
        Field("object_vertices", "float32", (T1, V, 4), "m, -", "E_k",
              "block vertices posed at the step and their table-contact flag (1/0), padded by repeating vertex 0"),
        Field("n_vertices", "int64", (), "", "", "real rows of object_vertices / env_* (the rest repeat or are NaN)"),
        Field("gravity", "float32", (T1, 3), "N", "E_k", "gravity on the block, m·g"),
        Field("mass", "float32", (), "kg", "", "block mass m^e"),
        Field("friction", "float32", (), "", "", "block-table friction mu^e"),
        Field("action", "float32", (T, 6), "m, rad", "E_k", "command k -> k+1: X_WE(k)·T(action) = X_WE_cmd(k+1)"),
        Field("delta_q", "float32", (T, 6), "m, rad", "E_k",
              "block motion k -> k+1: translation of B's origin, world rotation increment (axis-angle)"),
        Field("tool_point", "float32", (T1, 3), "m", "E_k", "tool contact point p_tool: the contact-mesh centroid"),
        Field("tool_cop", "float32", (T1, 3), "m", "E_k", "centre of pressure on the touched face's plane",
              nan_missing=True),
        Field("tool_force", "float32", (T1, 3), "N", "E_k", "force f_tool the tool exerts on the block"),
        Field("tool_torque", "float32", (T1, 3), "N*m", "E_k", "its moment about tool_point"),
        Field("env_points", "float32", (T1, V, 3), "m", "E_k", "table contact points (NaN: absent or padding)",
              nan_missing=True),
        Field("env_forces", "float32", (T1, V, 3), "N", "E_k", "table forces on the block (NaN: absent or padding)",
              nan_missing=True),
        Field("env_active", "bool", (T1, V), "", "", "the table contact is present (Drake's active vertices)"),
        Field("at_rest", "bool", (T1,), "", "", "block and sponge at rest: the quasi-static balance holds"),
        Field("X_WE", "float64", (T1, 4, 4), "m", "W", "wrist poses"),
        Field("X_WB", "float64", (T1, 4, 4), "m", "W", "block poses"),
        Field("shape", "int64", (), "", "", "block shape: 0 rectangle, 1 triangle, 2 pentagon (-1 other)"),
        Field("task", "int64", (), "", "", "0 push, 1 pivot (-1 other)"),
    )
    return DatasetKind(KIND_NAME, 1, fields, group_key="episode_id",
                       doc="Windows of T+1 in-contact steps of a sponge moving a rigid block (thesis 5.3.1).")


KIND = register_kind(make_kind())
