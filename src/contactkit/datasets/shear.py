"""Dataset kind ``shear``: tactile-annotated multi-view steps for VLA fine-tuning (thesis chapter VII).

A *step* is one frame of the reference camera (``reference``, default the
``scene`` slot), as the thesis' demonstrations record observations at
about 10 Hz (7.4.2). At a step's time ``t``:

- ``image_scene`` / ``image_wrist``: the frames of the cameras mapped to the
  two view slots (``cameras: {scene: <camera>, wrist: <camera>}``), nearest
  within ``image_tolerance_ms``, with both sensors' shear drawn in
  (:mod:`contactkit.pipeline.annotate`; ``annotate: false`` keeps them raw
  for the no-tactile baseline);
- ``tactile_left`` / ``tactile_right``: the latest GelSight frame at or before
  ``t`` (within ``tactile_tolerance_ms``), raw: the "tactile as extra views"
  baseline (7.4.4) and the pictures use them;
- ``shear_left`` / ``shear_right``: those frames' pooled shear, px
  (``labels.zarr/<ep>/shear_<side>``, written by the ``shear`` stage);
- ``joint_position`` (rad) and ``gripper_width`` (m) interpolated at ``t``,
  ``X_WE`` (slerp), ``grasped`` (the latest ``/gripper/grasped`` state);
- ``action``: ``[q(t_next) - q(t), close]``: delta joint angles to the next
  step and the binary gripper command, taken as the grasp state at the next
  step (7.4.3's 8-dim action for a 7-joint arm). The last step has no next
  step and yields no sample.

The annotation scale needs the task's 95th-percentile shear ``p95_px``; the
``annotate`` stage passes it from the ``shear_p95`` reduce (docs/shear.md).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.datasets.kinds import DatasetKind, Field, register_kind
from contactkit.errors import ContactkitError

__all__ = ["KIND_NAME", "SIDES", "VIEW_SLOTS", "ShearDataConfig", "SHEAR_KIND"]

KIND_NAME = "shear"
SIDES = ("left", "right")
VIEW_SLOTS = ("scene", "wrist")


@dataclasses.dataclass(frozen=True)
class ShearDataConfig:
    """How samples of ``shear`` are cut from an episode."""

    cameras: Mapping[str, str] = dataclasses.field(default_factory=lambda: {"scene": "scene", "wrist": "wrist"})
    """View slot (scene, wrist) -> camera name in the episode's calibration."""
    reference: str = "scene"
    """Slot whose frames are the steps."""
    image_tolerance_ms: float = 50.0
    """Largest gap between a step and the other view's frame."""
    tactile_tolerance_ms: float = 80.0
    """Largest age of the latest tactile frame at a step."""
    p95_px: float | None = None
    """The task's 95th-percentile shear magnitude, px (set by the annotate stage)."""
    annotate: bool = True
    """Draw the shear into the views (False: raw views, the no-tactile baseline)."""
    draw: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """AnnotateConfig overrides (arrow_length_m, clip_factor, thickness, tip_length, colormap)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "ShearDataConfig":
        out = _from_mapping(cls, cfg, what="shear", ignore_unknown=True)
        if set(out.cameras) != set(VIEW_SLOTS):
            raise ContactkitError(f"shear: cameras must map exactly the slots {VIEW_SLOTS}, got {dict(out.cameras)}")
        if out.reference not in VIEW_SLOTS:
            raise ContactkitError(f"shear: reference must be one of {VIEW_SLOTS}, got {out.reference!r}")
        return out


def cell_edges(n: int, cells: int) -> np.ndarray:
    """The shear field's pooling grid: (cells + 1,) int64 edges ``round(linspace(0, n, cells + 1))`` of a pooling axis."""
    if cells > n:
        raise ContactkitError(f"cannot pool {n} pixels into {cells} cells")
    return np.round(np.linspace(0, n, cells + 1)).astype(np.int64)


def make_kind() -> DatasetKind:
    img = dict(dtype="uint8", shape=(None, None, 3), encoding="jpg")
    return DatasetKind(
        name=KIND_NAME,
        version=1,
        fields=(
            Field("t_ns", "int64", (), units="ns", doc="step time: the reference camera's frame stamp"),
            Field("image_scene", **img, doc="fixed camera view with both sensors' shear drawn in (RGB)"),
            Field("image_wrist", **img, doc="wrist camera view with both sensors' shear drawn in (RGB)"),
            Field("tactile_left", **img, doc="latest left GelSight frame at t_ns, raw (RGB)"),
            Field("tactile_right", **img, doc="latest right GelSight frame at t_ns, raw (RGB)"),
            Field("shear_left", "float32", (None, None, 2), units="px", frame="gelsight_left image",
                  doc="pooled shear (H_S, W_S, [u, v]) of tactile_left against its base frame"),
            Field("shear_right", "float32", (None, None, 2), units="px", frame="gelsight_right image",
                  doc="pooled shear (H_S, W_S, [u, v]) of tactile_right against its base frame"),
            Field("joint_position", "float32", (None,), units="rad", doc="arm joint angles at t_ns"),
            Field("gripper_width", "float32", (), units="m", doc="gripper opening at t_ns"),
            Field("grasped", "bool", (), doc="grasp state at t_ns (latest /gripper/grasped)"),
            Field("X_WE", "float64", (4, 4), units="m", frame="W", doc="end-effector pose at t_ns"),
            Field("action", "float32", (None,), units="rad, 1",
                  doc="[joint angle change to the next step (J), gripper close command 0/1]"),
        ),
        group_key="episode_id",
        doc="TaVLA (thesis ch. VII): shear-annotated scene and wrist views, joint state, actions.",
    )


SHEAR_KIND = register_kind(make_kind())
