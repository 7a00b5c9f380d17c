"""Synthetic raw robot episodes with ground truth, for tests, demos and CI.

Stands in for a lab recording of a tool pressed onto a table and slid along
it (the contact-servoing set-up of thesis chapter III, kept kinematic: a
spring-and-Coulomb contact at the tool tip, no FEM). Each episode is written
by :class:`~contactkit.sim.raw_writer.RawEpisodeWriter` exactly as the raw
contract (docs/raw-format.md) says, with realistic rates and the awkward
parts of real data on purpose: a non-zero F/T bias, a non-identity ``X_EF``,
scans in millimetres with ~5 % NaN returns seen from a tilted scanner
(non-identity ``X_WS``), camera clouds with NaN dropouts from a fixed and a
wrist camera, per-sensor clock offsets, and GelSight marker videos.

``truth/`` holds what generated it (SI, world frame, robot clock), so tests
can check ingest end to end: ``wrench.npz`` (``t``, ``w_F`` noise- and
bias-free, ``w_F_measured`` with noise but without bias), ``poses.npz``
(``t``, ``X_WE``, ``t_cmd``, ``X_WE_cmd``), ``scans.npz`` (``t``,
``points_W``, ``offsets``, ``dropped``), ``camera_<name>.npz`` (``t``,
``points_W``, ``offsets``, ``dropped``), ``gelsight_<side>.npz`` (``t``,
``shift_px``, ``press``: re-render with :func:`render_gelsight`) and
``meta.json`` (calibration, offsets, rates).

Same seed, same bytes (the writers stamp no wall-clock time except what
OpenCV's MP4 muxer may add).
"""

from __future__ import annotations

import heapq
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from contactkit.geometry.transforms import (
    axis_angle_to_matrix,
    make_pose,
    pose_inverse,
    transform_points,
    transform_vectors,
    transform_wrench,
)
from contactkit.sim.raw_writer import RawEpisodeWriter

__all__ = ["synth_raw", "render_gelsight", "RATES_HZ", "GELSIGHT_SIZE", "T0_NS"]

#: sample rates of the synthetic sensors, Hz
RATES_HZ = {"ft": 500, "robot": 100, "gripper": 10, "camera": 10, "scanner": 1, "gelsight": 25}
#: GelSight frame size (width, height), pixels
GELSIGHT_SIZE = (320, 240)
#: robot-clock time of episode 0's first sample (a fixed epoch: no wall clock)
T0_NS = 1_700_000_000_000_000_000
CAMERA_SIZE = (64, 48)  # small images keep CI logs small
CLOUD_POINTS = 2000
TOOL_TIP_E = np.array([0.0, 0.0, 0.10])  # tool tip in E, metres
CONTACT_STIFFNESS = 2000.0  # N/m
FRICTION = 0.3
FT_NOISE_N = 0.02
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
OFFSETS_NS = {"ft": 0, "robot": 0, "gripper": 0, "scanner": 3_000_000, "gelsight": -1_500_000,
              "camera_scene": 0, "camera_wrist": 1_000_000}


def _rot(axis_angle) -> np.ndarray:
    return axis_angle_to_matrix(np.asarray(axis_angle, dtype=np.float64))


def render_gelsight(shift_px: np.ndarray, press: float, size: tuple[int, int] = GELSIGHT_SIZE) -> np.ndarray:
    """A synthetic GelSight marker frame, (H, W, 3) uint8 RGB.

    shift_px: (2,) marker displacement (x, y) in pixels (shear); press in
    [0, 1]: brightness of the central contact blob (normal load).
    """
    import cv2

    w, h = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - w / 2) / (w / 4)) ** 2 + ((yy - h / 2) / (h / 4)) ** 2
    blob = float(press) * 120.0 * np.exp(-r2)
    img = np.empty((h, w, 3), dtype=np.float32)
    img[..., 0] = 60 + blob
    img[..., 1] = 90 + 0.6 * blob
    img[..., 2] = 140 + 0.3 * blob
    img = np.clip(img, 0, 255).astype(np.uint8)
    sx, sy = float(shift_px[0]), float(shift_px[1])
    # Markers move most at the centre of contact: displacement falls off with radius.
    for y in range(12, h, 24):
        for x in range(12, w, 24):
            fall = np.exp(-(((x - w / 2) / (w / 3)) ** 2 + ((y - h / 2) / (h / 3)) ** 2))
            cv2.circle(img, (int(round(x + sx * fall)), int(round(y + sy * fall))), 4, (20, 20, 20), -1, cv2.LINE_AA)
    return img


class _Episode:
    """The analytic scene of one episode: trajectory, contact, sensors."""

    def __init__(self, index: int, rng: np.random.Generator, duration_s: float) -> None:
        self.rng = rng
        self.t0 = T0_NS + index * 60_000_000_000
        self.duration_ns = int(round(duration_s * 1e9))
        self.yaw = float(rng.uniform(-0.5, 0.5))
        self.p_start = np.array([0.45 + rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05), 0.13])
        self.depth = float(rng.uniform(0.003, 0.008))  # deepest tool-tip penetration, m
        self.slide = np.array([rng.uniform(0.04, 0.08), rng.uniform(-0.02, 0.02)])  # m over the episode
        self.X_EF = make_pose(_rot([0, 0, np.pi / 6 + rng.uniform(-0.1, 0.1)]), [0.0, 0.0, 0.035])
        self.bias = np.concatenate([rng.uniform(-2, 2, 3), rng.uniform(-0.2, 0.2, 3)])
        self.X_WS = make_pose(_rot([np.pi, 0, 0]) @ _rot([0.15, -0.1, 0.4]), [0.5, 0.05, 1.1])
        self.X_WC_scene = make_pose(_rot([-2.2, 0, 0]) @ _rot([0, 0, 0.2]), [0.5, -0.8, 0.6])
        self.X_EC_wrist = make_pose(_rot([0, 0, np.pi / 2]) @ _rot([-0.3, 0, 0]), [0.06, 0.0, 0.02])
        self.box_center = np.array([0.55, 0.12])  # a 5 x 5 x 3 cm box on the table

    # -- kinematics (robot clock) --------------------------------------------------------

    def s(self, t_ns):
        return np.clip((np.asarray(t_ns, dtype=np.int64) - self.t0) / self.duration_ns, 0.0, 1.0)

    def X_WE(self, t_ns) -> np.ndarray:
        """(N, 4, 4) end-effector poses at robot-clock times."""
        s = np.atleast_1d(self.s(t_ns))
        # Descend in the first 40 %, hold depth while sliding, lift in the last 15 %.
        down = 0.5 - 0.5 * np.cos(np.pi * np.clip(s / 0.4, 0, 1))
        up = 0.5 - 0.5 * np.cos(np.pi * np.clip((s - 0.85) / 0.15, 0, 1))
        tip_z = 0.03 - (0.03 + self.depth) * down + (0.03 + self.depth) * up
        slide = np.clip((s - 0.3) / 0.55, 0, 1)
        p = np.empty((len(s), 3))
        p[:, :2] = self.p_start[:2] + slide[:, None] * self.slide
        p[:, 2] = tip_z + TOOL_TIP_E[2]  # E's z points down: tip is 10 cm below E
        R = _rot([np.pi, 0, 0]) @ _rot([0, 0, self.yaw])
        tilt = 0.05 * np.sin(2 * np.pi * s)  # a small wobble so rotations are exercised
        Rs = R @ axis_angle_to_matrix(np.stack([tilt, 0.5 * tilt, np.zeros_like(s)], axis=1))
        return make_pose(Rs, p)

    def wrench_F(self, t_ns) -> np.ndarray:
        """(N, 6) true wrench on the tool in F about F's origin (no bias, no noise)."""
        X_WE = self.X_WE(t_ns)
        p_tip = transform_points(X_WE, np.broadcast_to(TOOL_TIP_E, (len(X_WE), 3)))
        pen = np.maximum(0.0, -p_tip[:, 2])
        fn = CONTACT_STIFFNESS * pen
        # Coulomb friction opposes the slide direction.
        d = np.append(self.slide, 0.0)
        d = d / np.linalg.norm(d)
        f_W = np.zeros((len(X_WE), 3))
        f_W[:, 2] = fn
        f_W -= FRICTION * fn[:, None] * d
        w_T = np.concatenate([f_W, np.zeros_like(f_W)], axis=1)  # T: at the tip, axes of W
        X_WT = make_pose(None, p_tip)
        X_FT = pose_inverse(X_WE @ self.X_EF) @ X_WT
        return transform_wrench(X_FT, w_T)

    # -- scene geometry (world) ---------------------------------------------------------

    def surface(self, xy: np.ndarray) -> np.ndarray:
        """Points (N, 3) on the table or the box top at world xy (N, 2)."""
        inside = np.all(np.abs(xy - self.box_center) < 0.025, axis=1)
        z = np.where(inside, 0.03, 0.0)
        return np.concatenate([xy, z[:, None]], axis=1)

    def scan_W(self) -> np.ndarray:
        """An organised 60 x 80 grid of world points under the scanner (no NaN)."""
        gx, gy = np.meshgrid(np.linspace(0.3, 0.7, 80), np.linspace(-0.15, 0.15, 60))
        xy = np.stack([gx.ravel(), gy.ravel()], axis=1) + self.rng.normal(0, 2e-4, (4800, 2))
        return self.surface(xy).reshape(60, 80, 3)

    def cloud_W(self, center_xy: np.ndarray) -> np.ndarray:
        xy = center_xy + self.rng.uniform(-0.12, 0.12, (CLOUD_POINTS, 2))
        return self.surface(xy)

    def gelsight(self, t_ns, side: str):
        w = self.wrench_F(t_ns)
        sign = 1.0 if side == "left" else -1.0
        shift = sign * 0.8 * w[:, :2]  # px per N of shear
        press = np.clip(np.abs(w[:, 2]) / 20.0, 0, 1)
        return shift, press


def _times(t0: int, duration_ns: int, hz: float, phase_ns: int = 0) -> np.ndarray:
    step = int(round(1e9 / hz))
    return np.arange(t0 + phase_ns, t0 + duration_ns + 1, step, dtype=np.int64)


def _image(t_ns: int, t0: int, size: tuple[int, int], tint: int) -> np.ndarray:
    w, h = size
    img = np.zeros((h, w, 3), dtype=np.uint8)
    img[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    img[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
    img[..., 2] = tint
    k = int((t_ns - t0) // 100_000_000) % (w - 8)  # a square that moves one pixel per frame
    img[h // 3 : h // 3 + 8, k : k + 8] = 255
    return img


def synth_raw(
    out: Path,
    episodes: int,
    seed: int,
    duration_s: float = 3.0,
    gelsight: bool = True,
    cameras: bool = True,
) -> list[Path]:
    """Write ``episodes`` synthetic raw robot episodes ``out/ep_000000 …``.

    out: root directory (created); episodes: how many; seed: all randomness;
    duration_s: length of each episode, seconds; gelsight: write left/right
    GelSight videos; cameras: write the scene and wrist cameras. Returns the
    episode directories. Deterministic given ``seed``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return [_write_episode(out, i, np.random.default_rng([seed, i]), duration_s, gelsight, cameras)
            for i in range(episodes)]


def _write_episode(out: Path, index: int, rng, duration_s: float, gelsight: bool, cameras: bool) -> Path:
    ep = _Episode(index, rng, duration_s)
    t0, dur = ep.t0, ep.duration_ns
    K = [[50.0, 0.0, CAMERA_SIZE[0] / 2], [0.0, 50.0, CAMERA_SIZE[1] / 2], [0.0, 0.0, 1.0]]
    cal = {
        "scanner": {"X_WS": ep.X_WS, "units": "mm"},
        "ft": {"X_EF": ep.X_EF, "bias": ep.bias},
        "time_offset_ns": dict(OFFSETS_NS),
    }
    if cameras:
        cal["cameras"] = {
            "scene": {"K": K, "D": [0.0] * 5, "width": CAMERA_SIZE[0], "height": CAMERA_SIZE[1], "X_WC": ep.X_WC_scene},
            "wrist": {"K": K, "D": [0.0] * 5, "width": CAMERA_SIZE[0], "height": CAMERA_SIZE[1],
                      "parent": "E", "X_EC": ep.X_EC_wrist},
        }
    else:
        cal["time_offset_ns"] = {k: v for k, v in OFFSETS_NS.items() if not k.startswith("camera_")}
    if gelsight:
        cal["gelsight"] = {"left": {}, "right": {}}
    meta = {
        "kind": "robot",
        "task": "press_and_slide",
        "tool": f"spatula_{'abcd'[index % 4]}",
        "language": "press the spatula onto the table and slide it forward",
        "calibration": cal,
    }
    w = RawEpisodeWriter(out, f"ep_{index:06d}", meta)

    # Robot-clock sample times per sensor; raw stamps are these minus the sensor's offset.
    t_ft = _times(t0, dur, RATES_HZ["ft"])
    t_pose = _times(t0, dur, RATES_HZ["robot"], 1_000_000)
    t_grip = _times(t0, dur, RATES_HZ["gripper"], 3_000_000)
    t_cam = _times(t0, dur, RATES_HZ["camera"], 5_000_000)
    t_scan = _times(t0, dur, RATES_HZ["scanner"], 500_000_000)
    t_gs = _times(t0, dur, RATES_HZ["gelsight"], 2_000_000)

    w_true = ep.wrench_F(t_ft)
    w_meas = w_true + rng.normal(0.0, FT_NOISE_N, w_true.shape)
    X_pose = ep.X_WE(t_pose)
    X_cmd = ep.X_WE(t_pose + 20_000_000)  # the command leads the measured pose by 20 ms
    q0 = rng.uniform(-1, 1, 7)
    s = (t_pose - t0) / 1e9
    q = q0 + 0.1 * np.sin(2 * np.pi * 0.5 * s[:, None] + np.arange(7))
    qd = 0.1 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * s[:, None] + np.arange(7))
    tau = 5.0 * np.sin(s[:, None] + np.arange(7))

    events: list[Iterator[tuple[int, int, Callable[[], None]]]] = []

    def stream(order: int, times, fn):
        # (raw stamp, tie-break, writer call) per sample; heapq.merge interleaves all
        # streams lazily by stamp, as a recorder would log them.
        return ((int(t), order, (lambda i=i: fn(i))) for i, t in enumerate(times))

    off = OFFSETS_NS
    events.append(stream(0, t_ft - off["ft"], lambda i: w.wrench(int(t_ft[i] - off["ft"]), w_meas[i] + ep.bias)))
    events.append(stream(1, t_pose, lambda i: w.ee_pose(int(t_pose[i]), X_pose[i])))
    events.append(stream(2, t_pose, lambda i: w.ee_command(int(t_pose[i]), X_cmd[i])))
    events.append(stream(3, t_pose, lambda i: w.joint_states(int(t_pose[i]), JOINTS, q[i], qd[i], tau[i])))
    events.append(stream(4, t_grip, lambda i: w.grasped(int(t_grip[i]), True)))
    events.append(stream(5, t_grip, lambda i: w.gripper_width(int(t_grip[i]), 0.04 - 0.001 * i / len(t_grip))))

    cam_truth: dict[str, dict[str, list]] = {}
    if cameras:
        for order, name in ((6, "scene"), (7, "wrist")):
            o = off[f"camera_{name}"]
            cam_truth[name] = {"points_W": [], "offsets": [0], "dropped": []}

            def cam(i, name=name, o=o):
                t = int(t_cam[i])  # robot clock
                if name == "scene":
                    X_WC = ep.X_WC_scene
                    center = ep.p_start[:2] + 0.5 * ep.slide
                else:
                    X_WC = ep.X_WE(t)[0] @ ep.X_EC_wrist
                    center = X_WC[:2, 3]
                p_W = ep.cloud_W(center)
                nan = ep.rng.random(len(p_W)) < 0.03
                p_C = transform_points(pose_inverse(X_WC), p_W).astype(np.float32)
                p_C[nan] = np.nan
                tr = cam_truth[name]
                tr["points_W"].append(p_W[~nan].astype(np.float32))
                tr["offsets"].append(tr["offsets"][-1] + int((~nan).sum()))
                tr["dropped"].append(int(nan.sum()))
                w.camera_points(name, t - o, p_C)
                img = _image(t, t0, CAMERA_SIZE, 40 if name == "scene" else 200)
                w.camera_image(name, t - o, img, compressed=(name == "wrist"))
                if name == "scene":
                    depth = np.full(CAMERA_SIZE[::-1], 0.9, dtype=np.float32)
                    depth[: CAMERA_SIZE[1] // 4] = np.nan
                    w.camera_depth(name, t - o, depth)

            events.append(stream(order, t_cam - o, cam))

    for _, _, fn in heapq.merge(*events, key=lambda e: (e[0], e[1])):
        fn()

    # Scans: organised clouds in the scanner frame, ~5 % NaN, in mm on disk.
    scan_pts, scan_off, scan_drop = [], [0], []
    for t in t_scan:
        p_W = ep.scan_W()
        nan = ep.rng.random(p_W.shape[:2]) < 0.05
        p_S = transform_points(pose_inverse(ep.X_WS), p_W)
        p_S[nan] = np.nan
        n_S = np.broadcast_to(transform_vectors(pose_inverse(ep.X_WS), np.array([0.0, 0.0, 1.0])), p_S.shape)
        shade = (80 + 100 * (p_W[..., 2] > 0.01)).astype(np.uint8)
        colors = np.repeat(shade[..., None], 3, axis=2)
        w.scan(int(t - off["scanner"]), p_S, normals=n_S, colors=colors, binary=True)
        scan_pts.append(p_W[~nan].astype(np.float32))
        scan_off.append(scan_off[-1] + int((~nan).sum()))
        scan_drop.append(int(nan.sum()))

    if gelsight:
        for side in ("left", "right"):
            shift, press = ep.gelsight(t_gs, side)
            frames = (render_gelsight(shift[i], press[i]) for i in range(len(t_gs)))
            w.gelsight_video(side, frames, t_gs - off["gelsight"])
            w.truth(f"gelsight_{side}", t=t_gs, shift_px=shift, press=press)

    w.truth("wrench", t=t_ft, w_F=w_true, w_F_measured=w_meas)
    w.truth("poses", t=t_pose, X_WE=X_pose, t_cmd=t_pose, X_WE_cmd=X_cmd)
    w.truth("joint_states", t=t_pose, position=q, velocity=qd, effort=tau)
    w.truth("scans", t=t_scan, points_W=np.concatenate(scan_pts), offsets=np.asarray(scan_off), dropped=np.asarray(scan_drop))
    for name, tr in cam_truth.items():
        w.truth(f"camera_{name}", t=t_cam, points_W=np.concatenate(tr["points_W"]),
                offsets=np.asarray(tr["offsets"]), dropped=np.asarray(tr["dropped"]))
    w.truth_json("meta", {
        "rates_hz": RATES_HZ, "time_offset_ns": cal["time_offset_ns"], "X_EF": ep.X_EF, "bias": ep.bias,
        "X_WS": ep.X_WS, "X_WC_scene": ep.X_WC_scene, "X_EC_wrist": ep.X_EC_wrist, "tool_tip_E": TOOL_TIP_E,
        "contact_stiffness": CONTACT_STIFFNESS, "friction": FRICTION, "ft_noise_n": FT_NOISE_N,
    })
    return w.close()
