"""Dataset kind ``contact_dynamics`` (thesis chapter III, 3.3.1 and 3.4.1).

A *step* is one ``/robot/ee_command`` message, issued at time ``tau_t``. At
that moment the robot is at its realised pose ``X_WE(t)`` (``ee_pose``
interpolated at ``tau_t``); the observation is what the sensors saw then:

- ``points``: the newest depth cloud (``camera_<camera>_points``) within
  ``cloud_tolerance_ms`` of ``tau_t``, moved into E_t, clipped to the box
  ``box_E`` around the end effector and resampled to ``n_points``;
- ``wrench_hist``: the last ``n_wrench_hist`` F/T samples strictly before
  ``tau_t``, moved from F to E_t by ``X_EF`` (``wrench`` is the newest of them:
  the contact-state wrench ``c_w``);
- ``contact`` / ``line``: the contact-line label (``labels.zarr/<ep>/contact_line``)
  of the scan nearest ``tau_t`` (within ``label_tolerance_ms``), the line moved
  into E_t with its endpoints in canonical order (ascending y in E_t);
- ``clearance``: that label's height of the lowest tool point above the table
  (NaN where the label has none, e.g. labels written before the labeler measured it);
- ``prev_wrench`` / ``prev_action``: the step before each step, what the robot
  knows of its last motion: the newest F/T sample before the previous command
  (in E_{t-1}) and the previous commanded motion ``a_{t-1}``. Where there is no
  valid previous step (an episode's first command) the robot held still: the
  step's own wrench and a zero action.

The commanded motion of step t, in E_t: ``a_t = log(X_WE(t)^-1 · X_cmd(t))``
with ``T(a) = [Rodrigues(a[3:]) | a[:3]]``, so ``X_WE(t)·T(a_t)`` is the
command. The realised offset ``Δa_{t+1} = log(T(a_t)^-1 · X_WE(t)^-1 · X_WE(t+1))``
closes the pose propagation of 3.3.1 exactly on the data. A sample is a window
of ``horizon + 1`` consecutive valid steps; its ``step`` field is the window's first
(the sample key numbers an episode's samples, which is not the same thing once
windows are skipped or strided).
Windows start every ``window_stride`` steps of the episode (1: every step, so
neighbouring windows share T of their T+1 steps).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from contactkit.config import from_mapping as _from_mapping
from contactkit.datasets.kinds import DatasetKind, Field, register_kind
from contactkit.errors import ContactkitError

KIND_NAME = "contact_dynamics"


@dataclasses.dataclass(frozen=True)
class ContactDynamicsDataConfig:
    """How samples of ``contact_dynamics`` are cut from an episode."""

    horizon: int = 3
    """T: actions per window (windows hold T+1 observations)."""
    n_points: int = 512
    """P: points per cloud after clipping and resampling."""
    n_wrench_hist: int = 4
    """H: F/T samples before each command in ``wrench_hist``."""
    camera: str = "scene"
    """Name of the depth camera whose ``/camera/<name>/points`` cloud is the input."""
    box_center_E: tuple[float, float, float] = (0.0, 0.0, 0.2)
    """Centre of the clipping box in E, metres (thesis: a 0.5 m^3 box around E)."""
    box_extents: tuple[float, float, float] = (0.35, 0.35, 0.3)
    """Full side lengths of the clipping box along E's axes, metres."""
    cloud_tolerance_ms: float = 60.0
    """Largest gap between a command and the cloud used for it."""
    label_tolerance_ms: float = 60.0
    """Largest gap between a command and the scan whose label it takes."""
    label: str = "contact_line"
    """Label group in labels.zarr holding t, data (line in W), contact."""
    window_stride: int = 1
    """Steps between the first steps of consecutive windows (1: a window at every step)."""
    min_points: int = 32
    """A step whose clipped cloud has fewer points is invalid (occluded or off-view)."""
    occlusion: bool = False
    """Occlusion augmentation (3.4.4): random ellipsoids + hidden point removal."""
    occlusion_copies: int = 1
    """With occlusion, windows per original window (copy 0 is the unaugmented one)."""
    seed: int = 0
    """Seed of resampling and augmentation (mixed with episode id and step)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "ContactDynamicsDataConfig":
        out = _from_mapping(cls, cfg, what="contact_dynamics", tuples=True, ignore_unknown=True)
        if out.horizon < 1 or out.n_points < 1 or out.n_wrench_hist < 1 or out.window_stride < 1:
            raise ContactkitError("contact_dynamics: horizon, n_points, n_wrench_hist and window_stride must be >= 1")
        return out


def make_kind() -> DatasetKind:
    # Horizon, cloud size and history length are set by the shard config
    # (ContactDynamicsDataConfig), so those axes are free in the schema; the
    # manifest records the config that fixed them.
    T1 = horizon = n_points = n_hist = None
    fields = (
        Field("step", "int64", (), "", "", "index of the window's first command in the episode"),
        Field("t_ns", "int64", (T1,), "ns", "", "command times tau_t"),
        Field("points", "float32", (T1, n_points, 3), "m", "E_t", "tool/scene cloud in E_t, clipped to box_E"),
        Field("wrench_hist", "float32", (T1, n_hist, 6), "N, N*m", "E_t",
              "last H F/T samples before each command, about E_t's origin"),
        Field("action", "float32", (horizon, 6), "m, rad", "E_t",
              "commanded motion a_t = [translation, axis-angle]; X_WE(t)·T(a_t) is the command"),
        Field("delta_a", "float32", (horizon, 6), "m, rad", "E_t",
              "realised offset: X_WE(t+1) = X_WE(t)·T(a_t)·T(delta_a_t)"),
        Field("contact", "bool", (T1,), "", "", "binary contact c_b"),
        Field("line", "float32", (T1, 2, 3), "m", "E_t",
              "contact line c_l, endpoints by ascending y in E_t (zeros without contact)"),
        Field("line_W", "float32", (T1, 2, 3), "m", "W", "the same line in the world (zeros without contact)"),
        Field("wrench", "float32", (T1, 6), "N, N*m", "E_t", "contact-state wrench c_w (newest of wrench_hist)"),
        Field("clearance", "float32", (T1,), "m", "table normal",
              "scan label: height of the lowest tool point above the table (NaN when unknown)", nan_missing=True),
        Field("X_WE", "float64", (T1, 4, 4), "m", "W", "realised end-effector poses at tau_t"),
        Field("prev_wrench", "float32", (T1, 6), "N, N*m", "E_{t-1}",
              "newest F/T sample before the previous command (the step's own wrench at an episode's start)"),
        Field("prev_action", "float32", (T1, 6), "m, rad", "E_{t-1}",
              "the previous commanded motion a_{t-1} (zeros at an episode's start: the robot held still)"),
    )
    return DatasetKind(KIND_NAME, 3, fields, group_key="tool", doc="Windows of T+1 commands for contact-feature dynamics (thesis 3.3.1).")


KIND = register_kind(make_kind())
