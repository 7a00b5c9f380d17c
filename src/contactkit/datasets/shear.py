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
from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.datasets.kinds import DatasetKind, Field, register_kind
from contactkit.errors import ContactkitError, EpisodeError

__all__ = ["KIND_NAME", "SIDES", "VIEW_SLOTS", "ShearDataConfig", "build_shear_samples", "SHEAR_KIND"]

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


def _stream(group: Any, name: str) -> Any:
    if name not in group:
        raise EpisodeError(f"episode store: stream {name!r} is missing (needed by dataset kind shear)")
    g = group[name]
    if "t" not in g:
        raise EpisodeError(f"episode store: stream {name!r} has no 't' array")
    return g


def _nearest(t_src: np.ndarray, t: int, tol: int) -> int:
    i = int(np.searchsorted(t_src, t))
    best = -1
    for j in (i - 1, i):
        if 0 <= j < len(t_src) and abs(int(t_src[j]) - t) <= tol and (best < 0 or abs(int(t_src[j]) - t) < abs(int(t_src[best]) - t)):
            best = j
    return best


def _latest(t_src: np.ndarray, t: int, tol: int) -> int:
    j = int(np.searchsorted(t_src, t, side="right")) - 1
    return j if j >= 0 and t - int(t_src[j]) <= tol else -1


def _interp(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    # Relative times in int64 first: float64 cannot hold epoch ns to better than ~256 ns.
    x = (t - t_src[0]).astype(np.float64)
    xs = (t_src - t_src[0]).astype(np.float64)
    values = values.reshape(len(t_src), -1)
    return np.stack([np.interp(x, xs, values[:, i]) for i in range(values.shape[1])], axis=1)


def build_shear_samples(group: Any, labels: Any, config: Mapping[str, Any]) -> Iterator[dict]:
    """Samples of ``shear`` from one episode (its ``episodes.zarr`` and ``labels.zarr`` groups).

    Raises:
        EpisodeError: a needed stream or label is missing, or no step lies
            inside the span of the robot streams.
        ContactkitError: ``p95_px`` is not set while ``annotate`` is on.
    """
    from contactkit.geometry.transforms import interpolate_poses
    from contactkit.pipeline.annotate import AnnotateConfig, CameraModel, SensorCalibration, annotate_view
    from contactkit.pipeline.shear import grasp_state_at

    cfg = ShearDataConfig.from_mapping(config)
    if cfg.annotate and cfg.p95_px is None:
        raise ContactkitError("shear: p95_px is not set; run the annotate stage after shear_p95 (docs/shear.md)")
    draw = AnnotateConfig.from_mapping(cfg.draw)
    meta = dict(group.attrs.get("episode", {}))
    if labels is None:
        raise EpisodeError("labels.zarr: this episode has no labels; run the shear stage first")
    cams = {slot: CameraModel.from_meta(meta, cfg.cameras[slot]) for slot in VIEW_SLOTS}
    views = {slot: _stream(group, f"camera_{cfg.cameras[slot]}_image") for slot in VIEW_SLOTS}
    view_t = {slot: np.asarray(views[slot]["t"][...], np.int64) for slot in VIEW_SLOTS}
    tact = {side: _stream(group, f"gelsight_{side}") for side in SIDES}
    tact_t = {side: np.asarray(tact[side]["t"][...], np.int64) for side in SIDES}
    shear = {}
    for side in SIDES:
        name = f"shear_{side}"
        if name not in labels:
            raise EpisodeError(f"labels.zarr: label {name!r} is missing; run the shear stage for side {side}")
        t_l = np.asarray(labels[name]["t"][...], np.int64)
        if not np.array_equal(t_l, tact_t[side]):
            raise EpisodeError(f"labels.zarr: {name} times differ from gelsight_{side}; re-run the shear stage")
        shear[side] = np.asarray(labels[name]["data"][...], np.float32)
    sensors = {side: SensorCalibration.from_meta(meta, side) for side in SIDES}
    joints = _stream(group, "joint_states")
    t_j = np.asarray(joints["t"][...], np.int64)
    q = np.asarray(joints["position"][...], np.float64)
    pose = _stream(group, "ee_pose")
    t_p = np.asarray(pose["t"][...], np.int64)
    X_WE_all = np.asarray(pose["data"][...], np.float64)
    gw = _stream(group, "gripper_width")
    t_w = np.asarray(gw["t"][...], np.int64)
    width = np.asarray(gw["data"][...], np.float64)
    if "grasped" in group:
        t_g = np.asarray(group["grasped"]["t"][...], np.int64)
        g_v = np.asarray(group["grasped"]["data"][...], bool)
    else:
        t_g, g_v = None, None

    t_ref = view_t[cfg.reference]
    lo = max(t_j[0], t_p[0], t_w[0])
    hi = min(t_j[-1], t_p[-1], t_w[-1])
    steps = t_ref[(t_ref >= lo) & (t_ref <= hi)]
    if len(steps) < 2:
        raise EpisodeError("shear: fewer than two camera frames lie inside the joint, pose and gripper streams")
    q_s = _interp(t_j, q, steps)
    w_s = _interp(t_w, width, steps)[:, 0]
    X_s = interpolate_poses(t_p, X_WE_all, steps)
    g_s = grasp_state_at(steps, t_g, g_v)
    tol_img = int(cfg.image_tolerance_ms * 1e6)
    tol_tac = int(cfg.tactile_tolerance_ms * 1e6)
    for k in range(len(steps) - 1):
        t = int(steps[k])
        idx = {slot: _nearest(view_t[slot], t, tol_img) for slot in VIEW_SLOTS}
        tidx = {side: _latest(tact_t[side], t, tol_tac) for side in SIDES}
        if min(idx.values()) < 0 or min(tidx.values()) < 0:
            continue  # a view or a sensor has nothing close enough: not a complete observation
        shears = {side: shear[side][tidx[side]] for side in SIDES}
        sample: dict[str, Any] = {"t_ns": np.int64(t)}
        for slot in VIEW_SLOTS:
            img = np.asarray(views[slot]["data"][idx[slot]], np.uint8)
            if cfg.annotate:
                img = annotate_view(img, cams[slot], X_s[k], float(w_s[k]), shears, sensors, cfg.p95_px, draw)
            sample[f"image_{slot}"] = np.ascontiguousarray(img)
        for side in SIDES:
            sample[f"tactile_{side}"] = np.asarray(tact[side]["data"][tidx[side]], np.uint8)
            sample[f"shear_{side}"] = np.ascontiguousarray(shears[side], np.float32)
        sample["joint_position"] = q_s[k].astype(np.float32)
        sample["gripper_width"] = np.float32(w_s[k])
        sample["grasped"] = np.bool_(g_s[k])
        sample["X_WE"] = np.ascontiguousarray(X_s[k], np.float64)
        sample["action"] = np.r_[q_s[k + 1] - q_s[k], float(g_s[k + 1])].astype(np.float32)
        yield sample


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
        build=build_shear_samples,
        doc="TaVLA (thesis ch. VII): shear-annotated scene and wrist views, joint state, actions.",
    )


SHEAR_KIND = register_kind(make_kind())
