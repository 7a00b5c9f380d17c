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
import hashlib
from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.datasets.kinds import DatasetKind, Field, register_kind
from contactkit.errors import ContactkitError, EpisodeError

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
    return DatasetKind(KIND_NAME, 3, fields, group_key="tool", build=build_samples,
                       doc="Windows of T+1 commands for contact-feature dynamics (thesis 3.3.1).")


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


KIND = register_kind(make_kind())
