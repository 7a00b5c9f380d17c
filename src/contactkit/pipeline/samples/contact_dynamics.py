"""Samples of kind ``contact_dynamics`` (thesis ch. III, 3.3.1 and 3.4.1): windows of T+1 commands cut
from one episode and its contact-line labels. What each field holds, and the frames, are in the schema's
module, :mod:`contactkit.datasets.contact_dynamics`; the settings are its ``ContactDynamicsDataConfig``."""

from __future__ import annotations

import hashlib
from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.catalog import SAMPLE_BUILDERS
from contactkit.datasets.contact_dynamics import ContactDynamicsDataConfig
from contactkit.errors import EpisodeError

__all__ = ["build_samples"]


def _se3_log(X: np.ndarray) -> np.ndarray:
    from contactkit.geometry.transforms import matrix_to_axis_angle

    return np.concatenate([X[..., :3, 3], matrix_to_axis_angle(X[..., :3, :3])], axis=-1)


def _se3_exp(a: np.ndarray) -> np.ndarray:
    from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose

    return make_pose(axis_angle_to_matrix(a[..., 3:]), a[..., :3])


def _nearest(t_src: np.ndarray, t: int, tol_ns: int) -> int:
    """Index of the stamp nearest t within tol_ns, else -1."""
    if len(t_src) == 0:
        return -1
    i = int(np.searchsorted(t_src, t))
    best, gap = -1, tol_ns + 1
    for j in (i - 1, i):
        if 0 <= j < len(t_src) and abs(int(t_src[j]) - t) < gap:
            best, gap = j, abs(int(t_src[j]) - t)
    return best if gap <= tol_ns else -1


def _canonical(line_E: np.ndarray) -> np.ndarray:
    return line_E[::-1].copy() if line_E[0, 1] > line_E[1, 1] else line_E


def _rng(seed: int, episode: str, step: int, copy: int = 0) -> np.random.Generator:
    digest = hashlib.sha256(f"{seed}:{episode}:{step}:{copy}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


@SAMPLE_BUILDERS.register("contact_dynamics")
def build_samples(group, labels, config: Mapping[str, Any]) -> Iterator[dict]:
    """Windows of ``contact_dynamics`` samples from one episode (see module doc).

    group: the episode's ``episodes.zarr`` group; labels: its ``labels.zarr``
    group (must hold ``cfg.label``). Raises EpisodeError on missing streams.
    """
    from contactkit.geometry.pointcloud import in_box, resample
    from contactkit.geometry.transforms import (interpolate_poses, make_pose, pose_inverse,
                                                transform_points, transform_wrench)

    cfg = ContactDynamicsDataConfig.from_mapping(config)
    meta = dict(group.attrs.get("episode", {}))
    episode = str(meta.get("episode_id", group.basename if hasattr(group, "basename") else "?"))
    cloud_name = f"camera_{cfg.camera}_points"
    for name in ("ee_command", "ee_pose", "wrench", cloud_name):
        if name not in group:
            raise EpisodeError(f"{episode}: contact_dynamics needs stream {name!r}, which the episode lacks")
    if labels is None or cfg.label not in labels:
        raise EpisodeError(f"{episode}: no {cfg.label!r} label (run the label stage first)")

    X_EF = np.asarray(meta.get("calibration", {}).get("ft", {}).get("X_EF", np.eye(4)), np.float64)
    cmd_t = group["ee_command/t"][:]
    cmd_X = group["ee_command/data"][:]
    pose_t, pose_X = group["ee_pose/t"][:], group["ee_pose/data"][:]
    w_t, w_F = group["wrench/t"][:], group["wrench/data"][:]
    cg = group[cloud_name]
    c_t, c_off = cg["t"][:], cg["offsets"][:]
    c_pts = cg["points"]
    lab = labels[cfg.label]
    l_t, l_line, l_contact = lab["t"][:], lab["data"][:], lab["contact"][:]
    l_clear = lab["clearance"][:] if "clearance" in lab else np.full(len(l_t), np.nan)

    n = len(cmd_t)
    X_WE = interpolate_poses(pose_t, pose_X, cmd_t)  # realised pose at each command
    # Commands before the first pose sample or after the last are not trustworthy.
    valid = (cmd_t >= pose_t[0]) & (cmd_t <= pose_t[-1])
    X_EW = pose_inverse(X_WE)
    action = _se3_log(X_EW @ cmd_X)

    H = cfg.n_wrench_hist
    hist = np.zeros((n, H, 6), np.float32)
    pose_ok = valid.copy()
    for k in range(n):
        j = int(np.searchsorted(w_t, cmd_t[k], side="left"))  # samples strictly before tau_k
        if j < H:
            valid[k] = False
            continue
        # F/T frame → E_t; X_EF is fixed, so E_t only matters through the frame E.
        hist[k] = transform_wrench(X_EF, w_F[j - H:j]).astype(np.float32)
    # The step before each step; an episode's first command (or one after a gap) held still.
    has_prev = np.zeros(n, bool)
    has_prev[1:] = valid[:-1] & pose_ok[:-1] & pose_ok[1:]
    prev_wrench = hist[:, -1].copy()
    prev_wrench[1:][has_prev[1:]] = hist[:-1, -1][has_prev[1:]]
    prev_action = np.zeros((n, 6), np.float32)
    prev_action[1:][has_prev[1:]] = action[:-1][has_prev[1:]]

    tol_c = int(cfg.cloud_tolerance_ms * 1e6)
    tol_l = int(cfg.label_tolerance_ms * 1e6)
    box = make_pose(None, np.asarray(cfg.box_center_E, np.float64))
    cloud_idx = np.array([_nearest(c_t, int(t), tol_c) for t in cmd_t])
    label_idx = np.array([_nearest(l_t, int(t), tol_l) for t in cmd_t])
    valid &= (cloud_idx >= 0) & (label_idx >= 0)

    contact = np.zeros(n, bool)
    line_E = np.zeros((n, 2, 3), np.float32)
    line_W = np.zeros((n, 2, 3), np.float32)
    clearance = np.full(n, np.nan, np.float32)
    for k in np.flatnonzero(valid):
        li = label_idx[k]
        clearance[k] = l_clear[li]
        if bool(l_contact[li]) and np.all(np.isfinite(l_line[li])):
            contact[k] = True
            le = _canonical(transform_points(X_EW[k], l_line[li].astype(np.float64)))
            line_E[k] = le
            line_W[k] = transform_points(X_WE[k], le)

    viewpoint = _camera_position(meta, cfg.camera)
    clouds: dict[tuple[int, int], np.ndarray] = {}

    def cloud(k: int, copy: int) -> np.ndarray | None:
        if (k, copy) in clouds:
            return clouds[(k, copy)]
        ci = cloud_idx[k]
        pts_W = np.asarray(c_pts[int(c_off[ci]):int(c_off[ci + 1])], np.float64)
        rng = _rng(cfg.seed, episode, k, copy)
        if copy > 0 and viewpoint is not None and len(pts_W):
            from contactkit.pipeline.augment import occlude

            pts_W = occlude(pts_W, rng, viewpoint=viewpoint)
        pts_E = transform_points(X_EW[k], pts_W)
        pts_E = pts_E[in_box(pts_E, box, cfg.box_extents)]
        out = None if len(pts_E) < cfg.min_points else resample(pts_E, cfg.n_points, rng).astype(np.float32)
        clouds[(k, copy)] = out
        return out

    T = cfg.horizon
    copies = cfg.occlusion_copies + 1 if cfg.occlusion else 1
    stride = cfg.window_stride
    for s in range(0, n - T, stride):
        steps = np.arange(s, s + T + 1)
        if not valid[steps].all():
            continue
        for copy in range(copies):
            pts = [cloud(int(k), copy) for k in steps]
            if any(p is None for p in pts):
                break
            delta = _se3_log(_se3_exp_inv(action[steps[:-1]]) @ X_EW[steps[:-1]] @ X_WE[steps[1:]])
            yield {
                "step": np.int64(s),
                "t_ns": cmd_t[steps].astype(np.int64),
                "points": np.stack(pts),
                "wrench_hist": hist[steps],
                "action": action[steps[:-1]].astype(np.float32),
                "delta_a": delta.astype(np.float32),
                "contact": contact[steps],
                "line": line_E[steps],
                "line_W": line_W[steps],
                "wrench": hist[steps, -1],
                "clearance": clearance[steps],
                "X_WE": X_WE[steps],
                "prev_wrench": prev_wrench[steps],
                "prev_action": prev_action[steps],
            }
        # Drop the cloud cache of the steps that leave the window.
        for k in range(s, s + stride):
            for c in range(copies):
                clouds.pop((k, c), None)


def _se3_exp_inv(a: np.ndarray) -> np.ndarray:
    from contactkit.geometry.transforms import pose_inverse

    return pose_inverse(_se3_exp(a))


def _camera_position(meta: Mapping[str, Any], camera: str) -> np.ndarray | None:
    cam = (meta.get("calibration", {}).get("cameras", {}) or {}).get(camera)
    if not cam or "X_WC" not in cam:
        return None  # wrist cameras: occlusion needs a fixed viewpoint, skip it
    return np.asarray(cam["X_WC"], np.float64)[:3, 3]
