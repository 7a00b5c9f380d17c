"""Tactile scene source: a parallel-jaw grasp with GelSight fingertips (thesis chapter VII).

``contactkit sim gelsight --out DIR --episodes N --seed S`` writes raw
episodes (docs/raw-format.md) of the TaVLA data set-up (7.4.1): a gripper
with a GelSight-Mini-like sensor on each finger picks up a bottle, carries
it, sets it down on the table (an extrinsic contact), lets go, grasps it
again and lifts it. Each episode holds

- ``gelsight/{left,right}.mp4`` + ``.csv``: 320x240 marker frames at 25 Hz
  (:mod:`contactkit.sim.gelsight_render`), deformed by a known field: grasp
  indentation and settling when the fingers close, gravity shear of the
  held bottle (pointing down in the world, so mirrored between the two
  sensors' images), extra shear and a rotation while the bottle presses on
  the table; zero while released;
- ``log.mcap``: ``/gripper/grasped`` (grasp/release events), ``/gripper/width``,
  ``/robot/ee_pose``, ``/robot/joint_states`` (7 joints), ``/ft/wrench``, and
  RGB images of a fixed ``scene`` camera and a ``wrist`` camera at 10 Hz;
- ``episode.yaml``: the calibration — both cameras (intrinsics, distortion,
  ``X_WC`` or ``parent: E`` + ``X_EC``) and both sensors (``X_EG`` at zero
  opening, opening axis, gel size, image axes; docs/raw-format.md,
  "GelSight sensor calibration") — and the language instruction;
- ``truth/``: ``gelsight_<side>.npz`` (``t``, ``params`` (N, 12) of the
  displacement field per frame, ``grasped`` (N,) bool the grasp state at
  each frame, ``base_index`` (N,) the base frame of the reset rule,
  ``shear`` (N, 13, 18, 2) float32 px: the true pooled flow of each frame
  against its base frame), ``texture_<side>.npz`` and ``scene.json``.

Joint angles are a smooth stand-in driven by the end-effector path, not a
Panda's inverse kinematics: nothing downstream relies on forward kinematics.
Same seed, same episode content.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from contactkit.errors import ContactkitError
from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose, pose_inverse
from contactkit.sim.gelsight_render import (
    FieldParams,
    inverse_rest_positions,
    make_texture,
    pixel_grid,
    pool_mean,
    relative_displacement,
    render_frame,
)
from contactkit.sim.progress import EpisodeProgress

__all__ = [
    "GelsightSceneConfig",
    "generate_gelsight_episodes",
    "scene_calibration",
    "look_at",
    "base_indices_from_states",
    "GEL_SIZE_M",
    "JOINTS",
]

T0_NS = 1_700_000_000_000_000_000
JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
#: GelSight Mini sensing area (width along image u, height along image v), metres.
GEL_SIZE_M = (0.0186, 0.0143)
FINGERTIP_Z_E = 0.105  # gel centre along E's approach axis, metres
TASK = "medicine"
LANGUAGE = "put the medicine bottle in the orange container if it is full, in the blue one if it is empty"


@dataclasses.dataclass(frozen=True)
class GelsightSceneConfig:
    """What one generated episode looks like."""

    duration_s: float = 3.2
    """Episode length; the grasp/release timeline stretches with it."""
    camera_size: tuple[int, int] = (320, 240)
    """(width, height) of both RGB cameras, px."""
    camera_hz: float = 10.0
    """RGB camera rate (the data's step rate, as the thesis' 10 Hz demos)."""
    gelsight_hz: float = 25.0
    """Tactile frame rate (GelSight Mini)."""
    robot_hz: float = 50.0
    """ee_pose, joint_states, gripper width and F/T rate."""
    noise_std: float = 2.0
    """Tactile sensor noise, grey levels (of 255)."""
    max_shear_px: float = 4.5
    """Gravity shear of the full bottle at the contact centre, px."""
    regrasp: bool = True
    """Release and grasp again mid-episode (tests the base resets)."""


# ----------------------------------------------------------------------------- geometry


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """X_PC of an OpenCV camera (z forward, x right, y down) at ``eye`` looking at ``target`` (frame P)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ContactkitError("look_at: the up vector is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye)


def _R_EG(side: str) -> np.ndarray:
    # The gel faces the other finger: z_G (out of the gel) is -y_E on the left
    # finger (which sits at +y_E) and +y_E on the right one; x_G = x_E.
    x = np.array([1.0, 0, 0])
    z = np.array([0, -1.0, 0]) if side == "left" else np.array([0, 1.0, 0])
    return np.stack([x, np.cross(z, x), z], axis=1)


def scene_calibration(camera_size: tuple[int, int] = (320, 240)) -> dict:
    """The ``calibration`` section of every generated episode (plain lists)."""
    w, h = camera_size
    f = 1.3 * w
    K = [[f, 0.0, w / 2 - 0.5 + 3.0], [0.0, f, h / 2 - 0.5 - 2.0], [0.0, 0.0, 1.0]]
    X_WC = look_at([0.78, -0.22, 0.36], [0.5, 0.06, 0.12], [0, 0, 1])
    # Wrist camera beside the flange, looking down past the fingers at an angle
    # that shows the right gel's face.
    X_EC = look_at([0.07, 0.035, 0.0], [0.0, 0.0, FINGERTIP_Z_E + 0.03], [1.0, 0.0, 0.0])
    K_wrist = [[0.8 * w, 0.0, w / 2 - 0.5], [0.0, 0.8 * w, h / 2 - 0.5], [0.0, 0.0, 1.0]]
    gelsight = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        gelsight[side] = {
            "X_EG": make_pose(_R_EG(side), [0.0, 0.0, FINGERTIP_Z_E]).tolist(),
            "axis_E": [0.0, sign, 0.0],
            "gel_size_m": list(GEL_SIZE_M),
            # Image u (column) and v (row) axes in G. Both images have v along
            # +z_E (down the fingers) and u along x_E on the left, -x_E on the
            # right: the two sensors' images are mirrored.
            "image_axes_G": [[sign, 0.0, 0.0], [0.0, sign, 0.0]],
            "image_size": [320, 240],
        }
    return {
        "cameras": {
            "scene": {"K": K, "D": [-0.06, 0.02, 0.0005, -0.0005, 0.0], "width": w, "height": h,
                      "X_WC": X_WC.tolist()},
            "wrist": {"K": K_wrist, "D": [0.0] * 5, "width": w, "height": h, "parent": "E", "X_EC": X_EC.tolist()},
        },
        "ft": {"bias": [0.0] * 6},
        "gelsight": gelsight,
    }


# ----------------------------------------------------------------------------- timeline


def _smooth(x: np.ndarray | float) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


@dataclasses.dataclass
class _Timeline:
    """Key times (s) of one episode, scaled from the nominal 3.2 s timeline."""

    scale: float
    regrasp: bool

    def __post_init__(self):
        s = self.scale
        self.close0, self.grasp1, self.lift, self.lower, self.touch = 0.45 * s, 0.65 * s, 0.75 * s, 1.35 * s, 1.65 * s
        self.release, self.open1 = 1.85 * s, 2.0 * s
        self.close2, self.grasp2, self.lift2 = 2.2 * s, 2.45 * s, 2.55 * s
        if not self.regrasp:
            self.close2 = self.grasp2 = self.lift2 = np.inf

    def grasped(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        return ((t >= self.grasp1) & (t < self.release)) | (t >= self.grasp2)

    def width(self, t: np.ndarray, obj_w: float) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        open_w, squeeze = 0.075, obj_w - 0.002
        w = open_w + (squeeze - open_w) * _smooth((t - self.close0) / (self.grasp1 - self.close0))
        w = np.where(t >= self.release, squeeze + (0.06 - squeeze) * _smooth((t - self.release) / (self.open1 - self.release)), w)
        w2 = 0.06 + (squeeze - 0.06) * _smooth((t - self.close2) / (self.grasp2 - self.close2))
        return np.where(t >= self.close2, w2, w)

    def ee_position(self, t: np.ndarray, p_obj: np.ndarray) -> np.ndarray:
        """(N, 3) p_WE: descend, lift and carry, set down, (regrasp) lift."""
        t = np.asarray(t, dtype=np.float64)
        z_grasp = p_obj[2] + FINGERTIP_Z_E
        z = 0.30 + (z_grasp - 0.30) * _smooth(t / self.close0)
        up = _smooth((t - self.lift) / (self.lower - self.lift - 0.1 * self.scale))
        down = _smooth((t - self.lower) / (self.touch - self.lower))
        z = z + 0.08 * up * (1 - down) - 0.002 * down  # presses 2 mm into the table
        y = p_obj[1] + 0.10 * up
        if np.isfinite(self.lift2):
            z = z + 0.08 * _smooth((t - self.lift2) / (self.duration_end() - self.lift2))
        x = np.full_like(t, p_obj[0])
        return np.stack([x, y, z], axis=1)

    def duration_end(self) -> float:
        return 3.2 * self.scale

    def load(self, t: np.ndarray) -> np.ndarray:
        """Fraction of the bottle's weight carried by the gels (0..1)."""
        t = np.asarray(t, dtype=np.float64)
        first = _smooth((t - self.lift) / (0.25 * self.scale)) * (t < self.release)
        second = _smooth((t - self.lift2) / (0.25 * self.scale)) * (t >= self.grasp2)
        on_table = _smooth((t - (self.touch - 0.1 * self.scale)) / (0.1 * self.scale)) * (t < self.release)
        return np.clip(first * (1 - 0.7 * on_table) + second, 0.0, 1.0)

    def table_push(self, t: np.ndarray) -> np.ndarray:
        """0..1: how hard the held bottle is pressed onto the table (extrinsic contact)."""
        t = np.asarray(t, dtype=np.float64)
        return _smooth((t - (self.touch - 0.1 * self.scale)) / (0.1 * self.scale)) * (t < self.release)

    def squeeze(self, t: np.ndarray) -> np.ndarray:
        """0..1: grasp indentation of the gels (ramps in as the fingers close, settles after)."""
        t = np.asarray(t, dtype=np.float64)
        a = _smooth((t - (self.grasp1 - 0.08 * self.scale)) / (0.2 * self.scale)) * (t < self.release)
        b = _smooth((t - (self.grasp2 - 0.08 * self.scale)) / (0.2 * self.scale)) * (t >= self.grasp2 - 0.08 * self.scale)
        return np.maximum(a, b)


def base_indices_from_states(states: np.ndarray) -> np.ndarray:
    """(N,) index of each frame's base frame: the latest frame where the grasp state changed (or 0)."""
    states = np.asarray(states, dtype=bool)
    change = np.r_[True, states[1:] != states[:-1]]
    idx = np.where(change, np.arange(len(states)), 0)
    return np.maximum.accumulate(idx)


# ----------------------------------------------------------------------------- camera images


def _project(K, D, X_CW, p_W):
    import cv2

    p_C = p_W @ X_CW[:3, :3].T + X_CW[:3, 3]
    # Behind the camera, or so far off-axis that the distortion polynomial folds back.
    if np.any(p_C[:, 2] < 0.02) or np.any(np.abs(p_C[:, :2] / p_C[:, 2:]) > 1.0):
        return None, None
    uv, _ = cv2.projectPoints(p_C.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, np.float64),
                              np.asarray(D, np.float64))
    return uv.reshape(-1, 2), p_C[:, 2].mean()


def _box_faces(center, half, R=np.eye(3)):
    c = np.asarray(center)
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    v = c + (s * half) @ R.T
    faces = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [v[list(f)] for f in faces]


def _render_camera(cam: dict, X_WC: np.ndarray, polys: list[tuple[np.ndarray, tuple[int, int, int]]],
                   rng: np.random.Generator) -> np.ndarray:
    """Flat-shaded painter's-algorithm rendering of 3D polygons, (H, W, 3) uint8 RGB."""
    import cv2

    w, h = cam["width"], cam["height"]
    img = np.empty((h, w, 3), np.float32)
    img[:] = np.linspace(200, 150, h, dtype=np.float32)[:, None, None] * np.array([0.9, 0.95, 1.0], np.float32)
    X_CW = pose_inverse(X_WC)
    drawn = []
    for pts, colour in polys:
        uv, depth = _project(cam["K"], cam["D"], X_CW, pts)
        if uv is not None:
            drawn.append((depth, uv, colour))
    for _, uv, colour in sorted(drawn, key=lambda d: -d[0]):
        cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], colour, lineType=cv2.LINE_AA, shift=4)
    img += rng.normal(0.0, 1.5, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def _scene_polys(X_WE: np.ndarray, width: float, p_obj: np.ndarray, obj_half: np.ndarray) -> list:
    polys = []
    # Table with a few coloured tiles (texture for the eye and the policy).
    # (in small tiles: the distortion model folds back far outside the image)
    for x in np.arange(0.2, 0.9, 0.05):
        for y in np.arange(-0.4, 0.5, 0.05):
            shade = 110 + 12 * ((round(x / 0.05) + round(y / 0.05)) % 2)
            polys.append((np.array([[x, y, 0], [x + .05, y, 0], [x + .05, y + .05, 0], [x, y + .05, 0]]),
                          (shade, int(shade * 0.85), int(shade * 0.7))))
    for i, (x, y, col) in enumerate([(0.35, -0.2, (230, 120, 40)), (0.35, 0.25, (40, 90, 220)),
                                     (0.7, 0.0, (90, 160, 90))]):
        polys.append((np.array([[x - .06, y - .06, 1e-4], [x + .06, y - .06, 1e-4], [x + .06, y + .06, 1e-4],
                                [x - .06, y + .06, 1e-4]]), col))
    for f in _box_faces(p_obj, obj_half):
        polys.append((f, (235, 235, 225)))
    R, p = X_WE[:3, :3], X_WE[:3, 3]
    for sign in (1.0, -1.0):
        c_E = np.array([0.0, sign * (width / 2 + 0.006), FINGERTIP_Z_E - 0.01])
        for f in _box_faces(p + R @ c_E, np.array([0.011, 0.005, 0.03]), R):
            polys.append((f, (60, 60, 70)))
    return polys


# ----------------------------------------------------------------------------- tactile fields


def _field(side: str, tl: _Timeline, t: float, R_WG: np.ndarray, img_axes_G: np.ndarray,
           contact_c: np.ndarray, mass_frac: float, cfg: GelsightSceneConfig) -> FieldParams:
    """The displacement field of one sensor at time t (s)."""
    # Gravity drags the gel surface down in W; in image pixels that is the
    # world-down direction expressed along the image's u and v axes.
    down_G = R_WG.T @ np.array([0.0, 0.0, -1.0])
    d_img = img_axes_G @ down_G
    n = np.linalg.norm(d_img)
    d_img = d_img / n if n > 1e-9 else np.zeros(2)
    load = float(tl.load(np.array([t]))[0]) * mass_frac
    push = float(tl.table_push(np.array([t]))[0])
    sq = float(tl.squeeze(np.array([t]))[0])
    sgn = 1.0 if side == "left" else -1.0
    s = cfg.max_shear_px * load * d_img - 1.5 * push * d_img
    return FieldParams(
        t=tuple(0.35 * s + sq * np.array([0.4 * sgn, 0.3])),
        theta=0.02 * push * sgn,
        c=tuple(contact_c),
        s=tuple(s),
        sigma_s=60.0,
        a=1.4 * sq,
        c_i=tuple(contact_c),
        r_i=28.0,
    )


def _write_episode(root: Path, index: int, rng: np.random.Generator, cfg: GelsightSceneConfig,
                   grid: tuple[int, int] = (13, 18)) -> Path:
    from contactkit.sim.raw_writer import RawEpisodeWriter

    tl = _Timeline(cfg.duration_s / 3.2, cfg.regrasp)
    cal = scene_calibration(cfg.camera_size)
    full = bool(rng.integers(0, 2))
    mass = 0.422 if full else 0.038
    mass_frac = 1.0 if full else 0.25  # shear grows with the carried weight
    obj_half = np.array([0.02, 0.02, 0.045])
    p_obj0 = np.array([0.5 + rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05), obj_half[2]])
    t0 = T0_NS + index * 100_000_000_000
    meta = {"kind": "robot", "task": TASK, "tool": "gelsight_mini", "language": LANGUAGE,
            "calibration": cal}
    eid = f"gs_{index:06d}"
    R_WE = axis_angle_to_matrix([np.pi, 0.0, 0.0])  # gripper pointing down

    def X_WE_at(ts: np.ndarray) -> np.ndarray:
        p = tl.ee_position(ts, p_obj0)
        return np.stack([make_pose(R_WE, pi) for pi in p])

    def obj_pos(ts: float) -> np.ndarray:
        # The bottle rides with the fingers from the first lift to the release,
        # stays where it was set down, and rides again after the second lift.
        if tl.lift <= ts < tl.release or ts >= tl.lift2:
            return X_WE_at(np.array([ts]))[0][:3, 3] - np.array([0, 0, FINGERTIP_Z_E])
        if tl.release <= ts < tl.lift2:
            return X_WE_at(np.array([tl.release]))[0][:3, 3] - np.array([0, 0, FINGERTIP_Z_E])
        return p_obj0

    w = RawEpisodeWriter(root, eid, meta)
    try:
        n_robot = int(cfg.duration_s * cfg.robot_hz)
        tr = np.arange(n_robot) / cfg.robot_hz
        X = X_WE_at(tr)
        width = tl.width(tr, 2 * obj_half[1])
        grasped = tl.grasped(tr)
        q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8])
        A = np.array([[0.2, 1.1, 0.1, -1.4, 0.0, 0.8, 0.0], [1.5, 0.1, 0.3, 0.0, -0.2, 0.0, 0.6]])
        q = q0 + (X[:, 2, 3:4] - X[0, 2, 3]) * A[0] + (X[:, 1, 3:4] - X[0, 1, 3]) * A[1]
        qd = np.gradient(q, tr, axis=0)
        for k in range(n_robot):
            t = t0 + int(round(tr[k] * 1e9))
            w.ee_pose(t, X[k])
            w.joint_states(t, JOINTS, q[k], qd[k], np.zeros(7))
            w.gripper_width(t, float(width[k]))
            fz = -9.81 * mass * float(tl.load(tr[k:k + 1])[0])
            w.wrench(t, [0.0, 0.0, fz, 0.0, 0.0, 0.0])
        # The initial state, then grasp/release events only (a gripper driver
        # publishes on change).
        events = np.r_[0, np.flatnonzero(grasped[1:] != grasped[:-1]) + 1]
        for k in events:
            w.grasped(t0 + int(round(tr[k] * 1e9)), bool(grasped[k]))
        # RGB cameras
        n_cam = int(cfg.duration_s * cfg.camera_hz)
        tc = np.arange(n_cam) / cfg.camera_hz
        Xc = X_WE_at(tc)
        wc = tl.width(tc, 2 * obj_half[1])
        X_EC = np.asarray(cal["cameras"]["wrist"]["X_EC"])
        for k in range(n_cam):
            polys = _scene_polys(Xc[k], float(wc[k]), obj_pos(float(tc[k])), obj_half)
            t = t0 + int(round(tc[k] * 1e9))
            for name in ("scene", "wrist"):
                cam = cal["cameras"][name]
                X_WC = np.asarray(cam["X_WC"]) if "X_WC" in cam else Xc[k] @ X_EC
                w.camera_image(name, t, _render_camera(cam, X_WC, polys, rng), compressed=True)
        # GelSight videos + truth
        n_gs = int(cfg.duration_s * cfg.gelsight_hz)
        tg = np.arange(n_gs) / cfg.gelsight_hz
        tg_ns = t0 + np.round(tg * 1e9).astype(np.int64)
        # The grasp state a frame sees is the latest /gripper/grasped event at or before it.
        ev_t, ev_v = tr[events], grasped[events]
        g_state = ev_v[np.maximum(np.searchsorted(ev_t, tg, side="right") - 1, 0)]
        base = base_indices_from_states(g_state)
        Xg = X_WE_at(tg)
        q_pix = pixel_grid(320, 240)
        for side in ("left", "right"):
            tex_rng = np.random.default_rng(rng.integers(1 << 63))
            tex = make_texture(tex_rng)
            contact_c = np.array([160.0, 120.0]) + rng.uniform(-25, 25, size=2)
            gcal = cal["gelsight"][side]
            axes = np.asarray(gcal["image_axes_G"], dtype=np.float64)
            R_EG = np.asarray(gcal["X_EG"])[:3, :3]
            params = [_field(side, tl, float(tg[k]), Xg[k][:3, :3] @ R_EG, axes, contact_c, mass_frac, cfg)
                      for k in range(n_gs)]
            frames = (render_frame(tex, p, tex_rng, noise_std=cfg.noise_std) for p in params)
            w.gelsight_video(side, frames, tg_ns)
            shear = np.zeros((n_gs, *grid, 2), np.float32)
            rest = {}  # base index -> rest positions seen in the base frame
            for k in range(n_gs):
                r = int(base[k])
                if r == k:
                    continue  # a base frame's flow against itself is zero
                if r not in rest:
                    rest[r] = inverse_rest_positions(params[r], q_pix)
                shear[k] = pool_mean(relative_displacement(params[r], params[k], q_pix, rest[r]), grid)
            w.truth(f"gelsight_{side}", t=tg_ns, params=np.stack([p.as_array() for p in params]),
                    grasped=g_state, base_index=base, shear=shear, grid=np.array(grid))
        w.truth_json("scene", {"mass_kg": mass, "full": full, "p_obj0_W": p_obj0, "obj_half_m": obj_half,
                               "timeline_s": {k: v for k, v in dataclasses.asdict(tl).items()},
                               "key_times_s": {k: getattr(tl, k) for k in ("grasp1", "release", "grasp2", "touch")
                                               if np.isfinite(getattr(tl, k))},
                               "codec": "mp4v", "gelsight_hz": cfg.gelsight_hz, "camera_hz": cfg.camera_hz})
    except BaseException:
        w.__exit__(RuntimeError, None, None)
        raise
    return w.close()


def generate_gelsight_episodes(out: Path, episodes: int = 4, seed: int = 0,
                               config: GelsightSceneConfig | None = None, progress: bool = False) -> list[Path]:
    """Write ``episodes`` raw tactile episodes ``gs_000000 …`` under ``out``; returns their directories.

    ``progress``: a line per episode on stderr (:class:`contactkit.sim.progress.EpisodeProgress`).
    """
    if episodes < 1:
        raise ContactkitError(f"--episodes must be >= 1, got {episodes}")
    cfg = config or GelsightSceneConfig()
    if cfg.duration_s < 1.0:
        raise ContactkitError(f"duration_s must be >= 1 s for the grasp timeline, got {cfg.duration_s}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rngs = np.random.default_rng(seed).spawn(episodes)
    shown = EpisodeProgress("sim gelsight", episodes) if progress else None
    paths = []
    for i in range(episodes):
        paths.append(_write_episode(out, i, rngs[i], cfg))
        if shown is not None:
            shown.update()
    return paths


if __name__ == "__main__":  # pragma: no cover
    import sys

    print(json.dumps([str(p) for p in generate_gelsight_episodes(Path(sys.argv[1]), 1)]))
