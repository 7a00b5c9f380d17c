"""Samples of kind ``shear`` (thesis ch. VII): one sample per GelSight frame of a grasp, with the views
and the grasp state. Fields and settings: :mod:`contactkit.datasets.shear`."""

from __future__ import annotations

from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.catalog import SAMPLE_BUILDERS
from contactkit.datasets.shear import SIDES, VIEW_SLOTS, ShearDataConfig
from contactkit.errors import ContactkitError, EpisodeError

__all__ = ["build_shear_samples"]


class _Frames:
    """Frames of an image stream's ``data``, read a chunk at a time and the last chunk kept: the
    builder reads frames at increasing stamps, so each chunk (several frames) is decoded once."""

    def __init__(self, data: Any) -> None:
        self.data, self.step = data, max(1, int(data.chunks[0]))
        self.lo, self.block = -1, None

    def __getitem__(self, k: int) -> np.ndarray:
        lo = int(k) // self.step * self.step
        if lo != self.lo:
            self.lo, self.block = lo, self.data[lo:lo + self.step]
        return self.block[int(k) - lo]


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


@SAMPLE_BUILDERS.register("shear")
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
    view_frames = {slot: _Frames(views[slot]["data"]) for slot in VIEW_SLOTS}
    tact_frames = {side: _Frames(tact[side]["data"]) for side in SIDES}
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
            img = np.array(view_frames[slot][idx[slot]], np.uint8)  # a copy: annotating draws on it
            if cfg.annotate:
                img = annotate_view(img, cams[slot], X_s[k], float(w_s[k]), shears, sensors, cfg.p95_px, draw)
            sample[f"image_{slot}"] = np.ascontiguousarray(img)
        for side in SIDES:
            sample[f"tactile_{side}"] = np.array(tact_frames[side][tidx[side]], np.uint8)
            sample[f"shear_{side}"] = np.ascontiguousarray(shears[side], np.float32)
        sample["joint_position"] = q_s[k].astype(np.float32)
        sample["gripper_width"] = np.float32(w_s[k])
        sample["grasped"] = np.bool_(g_s[k])
        sample["X_WE"] = np.ascontiguousarray(X_s[k], np.float64)
        sample["action"] = np.r_[q_s[k + 1] - q_s[k], float(g_s[k + 1])].astype(np.float32)
        yield sample
