"""The compliant-spatula contact scene of thesis chapter III (``contactkit sim spatula``).

Stands in for the lab of 3.4.1: a compliant spatula rigidly mounted on a
Franka-like end effector under Cartesian impedance control, an F/T sensor
between flange and tool, a RealSense scene camera and a Photoneo scanner
looking at a table. A random action policy with a contact-seeking heuristic
moves the tool; every action is a 6-vector ``a_t = [translation m,
axis-angle rad]`` in the end-effector frame of the command,
``X_WE_cmd(t+1) = X_WE_cmd(t) · T(a_t)``; the impedance offset makes the
realised pose differ from the command, which is what the action offset Δa of
3.3.1 learns.

- :class:`SpatulaScene`: ``reset()`` / ``step(action)`` for closed-loop runs
  (MPPI); physics only unless sensors are asked for (about 1–3 ms a step).
- :class:`ContactSeekingPolicy`: the data-collection policy of 3.4.1.
- :func:`generate_spatula_episodes`: raw episodes in the contract of
  ``docs/raw-format.md`` (F/T at 500 Hz, poses at 100 Hz, one camera cloud
  and one scan per step) with ground truth in ``truth/``.

Physics: :mod:`contactkit.sim.spatula_physics`; sensors:
:mod:`contactkit.sim.spatula_sensors`; the scene is described, with its
measured non-rigidity, in ``docs/sim-spatula.md``.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from contactkit.errors import ContactkitError
from contactkit.geometry.transforms import (
    axis_angle_to_matrix,
    interpolate_poses,
    make_pose,
    matrix_to_axis_angle,
    pose_inverse,
    transform_points,
)
from contactkit.sim.progress import EpisodeProgress
from contactkit.sim.spatula_physics import (
    ALL_TOOLS,
    HOLDOUT_TOOLS,
    OUTSIDE_TOOLS,
    THESIS_TOOLS,
    TOOLS,
    TRAINING_TOOLS,
    ContactState,
    SceneParams,
    ToolSpec,
    action_transform,
    outside_range,
    solve_equilibrium,
)
from contactkit.sim.spatula_sensors import (
    DepthCamera,
    Scanner,
    default_scanner,
    default_scene_camera,
    scene_triangles,
)

__all__ = [
    "TOOLS",
    "ALL_TOOLS",
    "OUTSIDE_TOOLS",
    "THESIS_TOOLS",
    "outside_range",
    "TRAINING_TOOLS",
    "HOLDOUT_TOOLS",
    "ToolSpec",
    "SceneParams",
    "Observation",
    "SpatulaScene",
    "ContactSeekingPolicy",
    "EpisodeTiming",
    "generate_spatula_episodes",
    "write_spatula_episode",
    "episode_tools",
    "nonrigidity_figures",
    "main",
]

# Flange pointing straight down: z_E = -z_W, x_E = x_W.
R_WE_NOMINAL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Observation:
    """The scene after a reset or a step (the state at rest, after the motion).

    step: number of actions taken since reset.
    X_WE_cmd, X_WE: (4, 4) commanded and realised flange poses in W, m.
    offset: (6,) ξ with X_WE = X_WE_cmd · T(ξ) (m, rad; ξ = K⁻¹ w_E).
    wrench_E, wrench_F: (6,) true contact wrench on the tool in E / F (N, N·m; no bias, no noise).
    force_W: (3,) total contact force on the tool in W, N.
    contact: whether any of the blade touches the table.
    line_W, line_E: (2, 3) contact-segment endpoints in W / realised E, m; None out of contact.
    deflection: tip deflection δ along the blade normal, m; twist: tip twist, rad.
    path: states at the intermediate commands of the last step (empty unless asked).

    ``camera_points()`` and ``scan_points()`` render the sensors lazily.
    """

    step: int
    X_WE_cmd: np.ndarray
    X_WE: np.ndarray
    offset: np.ndarray
    wrench_E: np.ndarray
    wrench_F: np.ndarray
    force_W: np.ndarray
    contact: bool
    line_W: np.ndarray | None
    line_E: np.ndarray | None
    deflection: float
    twist: float
    state: ContactState = field(repr=False)
    path: tuple[ContactState, ...] = field(default=(), repr=False)
    _scene: "SpatulaScene | None" = field(default=None, repr=False, compare=False)
    _sensor_key: tuple[int, ...] = field(default=(), repr=False, compare=False)

    @property
    def pose_error(self) -> float:
        """Commanded-vs-realised flange position error, m."""
        return float(np.linalg.norm(self.X_WE[:3, 3] - self.X_WE_cmd[:3, 3]))

    def camera_points(self) -> np.ndarray:
        """(H·W, 3) float32 noisy organised cloud of the scene camera, m, its frame C; NaN = none."""
        scene = self._require_scene()
        rng = np.random.default_rng(self._sensor_key + (1,))
        return scene.camera.render(scene_triangles(scene.tool, self.state), rng)

    def scan_points(self) -> np.ndarray:
        """(window², 3) float32 noisy scan window around the blade tip, m, scanner frame S; NaN = none."""
        scene = self._require_scene()
        rng = np.random.default_rng(self._sensor_key + (2,))
        tip_W = self.state.X_WM @ np.array([scene.tool.length, 0.0, 0.0, 1.0])
        return scene.scanner.render(scene_triangles(scene.tool, self.state), tip_W[:3], rng)

    def _require_scene(self) -> "SpatulaScene":
        if self._scene is None:
            raise ContactkitError("this Observation was built without its scene; sensors need SpatulaScene")
        return self._scene


class SpatulaScene:
    """Quasi-static compliant-spatula scene with ``reset()`` / ``step(action)``.

    tool: a ToolSpec or a name in TOOLS. seed: drives the random start pose
    and the sensor noise (deterministic per seed). params: controller and
    table constants. camera, scanner: the fixed sensors (defaults: a 96x72
    RealSense-like camera and a PhoXi-like scanner).
    """

    def __init__(
        self,
        tool: ToolSpec | str,
        seed: int = 0,
        params: SceneParams | None = None,
        camera: DepthCamera | None = None,
        scanner: Scanner | None = None,
        workspace: tuple[tuple[float, float], ...] = ((0.40, 0.62), (-0.12, 0.12)),
    ) -> None:
        if isinstance(tool, str):
            if tool not in ALL_TOOLS:
                raise ContactkitError(f"unknown tool {tool!r}; known: {', '.join(ALL_TOOLS)}")
            tool = ALL_TOOLS[tool]
        self.tool = tool
        self.seed = int(seed)
        self.params = params or SceneParams()
        self.camera = camera or default_scene_camera()
        self.scanner = scanner or default_scanner()
        self.workspace = workspace
        self._rng = np.random.default_rng(self.seed)
        self._resets = 0
        self._obs: Observation | None = None

    # -- geometry helpers --------------------------------------------------------------

    def tip_center_E(self) -> np.ndarray:
        """(3,) undeformed tip-edge centre (lower corner line) in E, m."""
        return transform_points(self.tool.X_EM, np.array([self.tool.length, 0.0, -self.tool.thickness / 2]))

    def rigid_edge_W(self, X_WE: np.ndarray) -> np.ndarray:
        """(2, 3) undeformed tip-edge end points in W for a flange pose X_WE, m."""
        t = self.tool
        ends_M = np.array([[t.length, -t.width / 2, -t.thickness / 2], [t.length, t.width / 2, -t.thickness / 2]])
        return transform_points(X_WE @ t.X_EM, ends_M)

    def pose_above_table(self, xy: Sequence[float], clearance: float, tilt=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Commanded X_WE with the rigid tip edge's lowest point ``clearance`` m above the table.

        xy: flange position (2,) m in W; tilt: (3,) axis-angle rad in W applied to the nominal
        downward orientation.
        """
        R = axis_angle_to_matrix(np.asarray(tilt, np.float64)) @ R_WE_NOMINAL
        X = make_pose(R, np.array([xy[0], xy[1], 0.0]))
        z_low = self.rigid_edge_W(X)[:, 2].min()
        X[2, 3] = clearance - z_low
        return X

    # -- closed-loop interface -----------------------------------------------------------

    @property
    def observation(self) -> Observation:
        if self._obs is None:
            raise ContactkitError("call SpatulaScene.reset() before step()")
        return self._obs

    def reset(self, X_WE_cmd0: np.ndarray | None = None) -> Observation:
        """Start an episode at X_WE_cmd0 (4, 4), or at a random pose 5–30 mm above the table."""
        self._resets += 1
        if X_WE_cmd0 is None:
            (x0, x1), (y0, y1) = self.workspace
            xy = [self._rng.uniform(x0 + 0.03, x1 - 0.03), self._rng.uniform(y0 + 0.03, y1 - 0.03)]
            tilt = np.array([self._rng.normal(0, 0.06), self._rng.normal(0, 0.06), self._rng.uniform(-0.3, 0.3)])
            X_WE_cmd0 = self.pose_above_table(xy, self._rng.uniform(0.005, 0.03), tilt)
        X_WE_cmd0 = np.asarray(X_WE_cmd0, dtype=np.float64)
        if X_WE_cmd0.shape != (4, 4) or not np.all(np.isfinite(X_WE_cmd0)):
            raise ContactkitError("reset: X_WE_cmd0 must be a finite 4x4 pose")
        state = solve_equilibrium(self.tool, self.params, X_WE_cmd0)
        self._obs = self._observe(state, 0, ())
        return self._obs

    def step(self, action: np.ndarray, substeps: int = 0) -> Observation:
        """Apply one action (6,) [m, rad] in the command's E frame; returns the state at rest.

        substeps: also solve the states at the intermediate commands
        X_WE_cmd · T(s·a), s = 1/n … 1 (for sensor streams between steps); 0 = none.
        """
        prev = self.observation
        X_cmd = prev.X_WE_cmd @ action_transform(action)
        friction_dir = self._friction_direction(prev, X_cmd)
        path: list[ContactState] = []
        guess = prev.state
        a = np.asarray(action, dtype=np.float64)
        for j in range(1, substeps):
            guess = solve_equilibrium(self.tool, self.params, prev.X_WE_cmd @ action_transform(a * j / substeps),
                                      friction_dir, guess)
            path.append(guess)
        state = solve_equilibrium(self.tool, self.params, X_cmd, friction_dir, guess)
        if substeps:
            path.append(state)
        self._obs = self._observe(state, prev.step + 1, tuple(path))
        return self._obs

    def _friction_direction(self, prev: Observation, X_cmd: np.ndarray) -> np.ndarray:
        # Sliding friction opposes the tip's horizontal motion over the step.
        # The commanded motion stands in for the realised one: consecutive
        # offsets are alike, whereas realised-vs-commanded differs by the whole
        # offset (centimetres) and would swamp small moves.
        tip_E = self.tip_center_E()
        before = transform_points(prev.X_WE_cmd, tip_E)
        after = transform_points(X_cmd, tip_E)
        d = (after - before) * np.array([1.0, 1.0, 0.0])
        n = np.linalg.norm(d)
        return -d / n if n > 1e-5 else np.zeros(3)

    def _observe(self, state: ContactState, step: int, path: tuple) -> Observation:
        line_M = state.line_M(self.tool)
        line_W = None if line_M is None else transform_points(state.X_WM, line_M)
        line_E = None if line_W is None else transform_points(pose_inverse(state.X_WE), line_W)
        return Observation(
            step=step,
            X_WE_cmd=state.X_WE_cmd,
            X_WE=state.X_WE,
            offset=state.offset,
            wrench_E=state.wrench_E,
            wrench_F=state.wrench_F,
            force_W=state.force_W,
            contact=state.contact,
            line_W=line_W,
            line_E=line_E,
            deflection=state.deflection,
            twist=state.twist,
            state=state,
            path=path,
            _scene=self,
            _sensor_key=(self.seed, self._resets, step),
        )


@dataclass
class ContactSeekingPolicy:
    """Random actions with a contact-encouraging heuristic (thesis 3.4.1).

    Out of contact it mostly moves down (with lateral and tilt noise); in
    contact it scrapes (a persistent lateral direction), tilts about the tip,
    holds the edge level or rolled (per episode, so that full-width and
    corner contacts both occur) and servoes the normal force into
    [force_low, force_high] N; now and then it lifts off so that the data
    hold contact changes. It keeps the flange in the scene's workspace, the
    tilt from the nominal orientation under ``max_tilt`` rad and the
    commanded tip no deeper than ``max_depth`` m below the table.
    """

    rng: np.random.Generator
    force_low: float = 6.0
    force_high: float = 18.0
    lift_probability: float = 0.2
    max_tilt: float = 0.35
    max_depth: float = 0.035
    corner_probability: float = 0.5
    _scrape: np.ndarray = field(default_factory=lambda: np.zeros(2), repr=False)
    _roll_target: float | None = field(default=None, repr=False)

    def __call__(self, scene: SpatulaScene, obs: Observation) -> np.ndarray:
        rng = self.rng
        X = obs.X_WE_cmd
        tip_W = transform_points(X, scene.tip_center_E())
        if self._roll_target is None:
            # Half the episodes hold the edge level (full-width contacts), the
            # others roll it so that only a corner touches (the "tilting"
            # contacts of 3.4.4). The target is the edge's slope (rise per metre).
            tilted = rng.random() < self.corner_probability
            self._roll_target = float(rng.choice([-1, 1]) * rng.uniform(0.04, 0.15)) if tilted else 0.0
        # Rotation axes attached to the blade: about the (horizontal) edge
        # direction the blade angle changes; about the horizontal axis across
        # it the edge rolls; about z_W it yaws.
        edge = (X @ scene.tool.X_EM)[:3, 1]
        along = edge * np.array([1.0, 1.0, 0.0])
        along /= np.linalg.norm(along)
        across = np.cross(along, [0.0, 0.0, 1.0])  # rotating about it raises the edge's +y end
        roll_fix = 0.4 * (self._roll_target - edge[2]) / max(np.linalg.norm(edge[:2]), 0.5)
        if not obs.contact:
            dp = np.array([rng.normal(0, 0.004), rng.normal(0, 0.004), -rng.uniform(0.002, 0.008)])
            sigma = (0.02, 0.004, 0.02)  # pitch, roll, yaw noise, rad
        else:
            if rng.random() < 0.25 or not np.any(self._scrape):
                ang = rng.uniform(0, 2 * math.pi)
                self._scrape = np.array([math.cos(ang), math.sin(ang)]) * rng.uniform(0.003, 0.012)
            fz = obs.force_W[2]
            if rng.random() < self.lift_probability:
                dz = rng.uniform(0.015, 0.03)
            elif fz < self.force_low:
                dz = -rng.uniform(0.002, 0.008)
            elif fz > self.force_high:
                dz = rng.uniform(0.003, 0.008)
            else:
                dz = rng.normal(-0.001, 0.003)
            dp = np.array([self._scrape[0] + rng.normal(0, 0.002), self._scrape[1] + rng.normal(0, 0.002), dz])
            sigma = (0.035, 0.006, 0.05)
        n = rng.normal(0.0, 1.0, 3) * np.asarray(sigma)
        w = n[0] * along + (roll_fix + n[1]) * across + n[2] * np.array([0.0, 0.0, 1.0])
        dp, w = self._keep_inside(scene, X, dp, w, tip_W)
        # Rotate about the tip (as one tilts a spatula on the table), not the flange.
        R_new = axis_angle_to_matrix(w) @ X[:3, :3]
        p_new = X[:3, 3] + dp + (axis_angle_to_matrix(w) - np.eye(3)) @ (X[:3, 3] - tip_W)
        X_new = make_pose(R_new, p_new)
        X_rel = pose_inverse(X) @ X_new
        return np.concatenate([X_rel[:3, 3], matrix_to_axis_angle(X_rel[:3, :3])])

    def _keep_inside(self, scene, X, dp, w, tip_W):
        (x0, x1), (y0, y1) = scene.workspace
        p = X[:3, 3] + dp
        for i, (lo, hi) in enumerate(((x0, x1), (y0, y1))):
            if p[i] < lo:
                dp[i] += (lo - p[i]) + 0.005
                self._scrape[i] = abs(self._scrape[i])
            elif p[i] > hi:
                dp[i] -= (p[i] - hi) + 0.005
                self._scrape[i] = -abs(self._scrape[i])
        # Pull the tilt back towards nominal when it would leave the cone.
        tilt = matrix_to_axis_angle(axis_angle_to_matrix(w) @ X[:3, :3] @ R_WE_NOMINAL.T)
        yaw = tilt[2]
        tilt_xy = np.linalg.norm(tilt[:2])
        if tilt_xy > self.max_tilt or abs(yaw) > 0.6:
            w = -0.3 * tilt
        # Bound the commanded depth of the rigid tip edge.
        X_new = make_pose(axis_angle_to_matrix(w) @ X[:3, :3], X[:3, 3] + dp)
        low = scene.rigid_edge_W(X_new)[:, 2].min()
        if low < -self.max_depth:
            dp[2] += -self.max_depth - low
        if low > 0.06:  # wandered too high: come down
            dp[2] -= 0.01
        return dp, w


# -- raw episodes ---------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeTiming:
    """Clock of a generated episode (int64 ns)."""

    step_period_ns: int = 200_000_000  # one action every 0.2 s
    move_ns: int = 120_000_000  # the command moves for 0.12 s, then holds
    substeps: int = 6  # equilibria solved during a move (every 20 ms)
    wrench_period_ns: int = 2_000_000  # F/T at 500 Hz
    pose_period_ns: int = 10_000_000  # ee_pose at 100 Hz
    start_ns: int = 1_700_000_000 * 1_000_000_000  # episode i starts at start_ns + i·100 s

    def __post_init__(self) -> None:
        if not 0 < self.move_ns < self.step_period_ns or self.substeps < 1:
            raise ContactkitError("EpisodeTiming: need 0 < move_ns < step_period_ns and substeps >= 1")


# ATI Gamma-like F/T noise (N, N·m) and the spread of its per-episode bias.
FT_NOISE = np.array([0.03, 0.03, 0.05, 0.0015, 0.0015, 0.001])
FT_BIAS_SPREAD = np.array([1.0, 1.0, 2.0, 0.05, 0.05, 0.02])


def _episode_meta(scene: SpatulaScene, bias: np.ndarray) -> dict:
    return {
        "kind": "robot",
        "task": "spatula_contact",
        "tool": scene.tool.name,
        "language": "",
        "calibration": {
            "cameras": {scene.camera.name: scene.camera.calibration()},
            "scanner": scene.scanner.calibration(),
            "ft": {"X_EF": np.asarray(scene.params.X_EF).tolist(), "bias": [float(b) for b in bias]},
            "time_offset_ns": {"ft": 0, "robot": 0, "scanner": 0, f"camera_{scene.camera.name}": 0},
        },
    }


def write_spatula_episode(
    out: Path,
    episode_id: str,
    tool: ToolSpec | str,
    seed: int,
    steps: int = 40,
    timing: EpisodeTiming | None = None,
    start_ns: int | None = None,
    scans: bool = True,
    params: SceneParams | None = None,
) -> Path:
    """Simulate one episode with the contact-seeking policy and write it as a raw episode.

    Writes ``<out>/<episode_id>/``: episode.yaml, log.mcap (/ft/wrench at
    500 Hz with bias and noise, /robot/ee_pose at 100 Hz, /robot/ee_command
    once per action at the time it is issued, /camera/scene/points once per step), scans/<t_ns>.ply (mm) once
    per step unless ``scans`` is False, and truth/{contact.npz, tool.json,
    scene.json}. Returns the episode directory.
    """
    from contactkit.sim.raw_writer import RawEpisodeWriter

    if steps < 1:
        raise ContactkitError(f"steps must be >= 1, got {steps}")
    timing = timing or EpisodeTiming()
    t0 = timing.start_ns if start_ns is None else int(start_ns)
    scene = SpatulaScene(tool, seed=seed, params=params)
    rng = np.random.default_rng([seed, 7])
    policy = ContactSeekingPolicy(rng=np.random.default_rng([seed, 11]))
    bias = rng.normal(0.0, 1.0, 6) * FT_BIAS_SPREAD
    hold0 = timing.step_period_ns - timing.move_ns
    tau = [t0 + hold0 + k * timing.step_period_ns for k in range(steps + 1)]  # observation times

    truth: dict[str, list] = {k: [] for k in (
        "contact", "line_W", "line_E", "force_W", "wrench_E", "wrench_F", "deflection", "twist",
        "X_WE", "X_WE_cmd", "offset", "load", "pose_error")}
    actions = []
    next_wrench = t0
    next_pose = t0

    with RawEpisodeWriter(out, episode_id, _episode_meta(scene, bias)) as writer:

        def record(obs: Observation) -> None:
            nan_line = np.full((2, 3), np.nan)
            truth["contact"].append(obs.contact)
            truth["line_W"].append(nan_line if obs.line_W is None else obs.line_W)
            truth["line_E"].append(nan_line if obs.line_E is None else obs.line_E)
            for key in ("force_W", "wrench_E", "wrench_F", "deflection", "twist", "X_WE", "X_WE_cmd", "offset"):
                truth[key].append(getattr(obs, key))
            truth["load"].append(obs.state.load)
            truth["pose_error"].append(obs.pose_error)

        def sensors(obs: Observation, t_ns: int) -> None:
            writer.camera_points(scene.camera.name, t_ns, obs.camera_points())
            if scans:
                writer.scan(t_ns, obs.scan_points())

        def streams(keys: list[tuple[int, ContactState]], until_ns: int) -> None:
            # Emit the 500 Hz wrench and 100 Hz pose samples up to until_ns by
            # interpolating between the solved equilibria (keys: (t_ns, state)).
            nonlocal next_wrench, next_pose
            t_k = np.array([k[0] for k in keys], dtype=np.int64)
            w_k = np.stack([k[1].wrench_F for k in keys])
            t_w = np.arange(next_wrench, until_ns + 1, timing.wrench_period_ns, dtype=np.int64)
            if len(t_w):
                s = (t_w - t_k[0]).astype(np.float64)
                w = np.stack([np.interp(s, (t_k - t_k[0]).astype(np.float64), w_k[:, i]) for i in range(6)], axis=1)
                w = w + bias + rng.standard_normal(w.shape) * FT_NOISE
                for ti, wi in zip(t_w, w):
                    writer.wrench(int(ti), wi)
                next_wrench = int(t_w[-1]) + timing.wrench_period_ns
            t_p = np.arange(next_pose, until_ns + 1, timing.pose_period_ns, dtype=np.int64)
            if len(t_p):
                X_real = interpolate_poses(t_k, np.stack([k[1].X_WE for k in keys]), t_p)
                for ti, Xr in zip(t_p, X_real):
                    writer.ee_pose(int(ti), Xr)
                next_pose = int(t_p[-1]) + timing.pose_period_ns

        obs = scene.reset()
        streams([(t0, obs.state), (tau[0], obs.state)], tau[0])
        record(obs)
        sensors(obs, tau[0])
        for k in range(steps):
            a = policy(scene, obs)
            prev = obs
            obs = scene.step(a, substeps=timing.substeps)
            # One /robot/ee_command per action, stamped when it is issued: the
            # target the impedance controller tracks during this step.
            writer.ee_command(int(tau[k]), obs.X_WE_cmd)
            dt = timing.move_ns // timing.substeps
            keys = [(tau[k], prev.state)] + [(tau[k] + (j + 1) * dt, s) for j, s in enumerate(obs.path)]
            keys.append((tau[k + 1], obs.state))
            streams(keys, tau[k + 1])
            actions.append(a)
            record(obs)
            sensors(obs, tau[k + 1])

        arrays = {k: np.asarray(v) for k, v in truth.items()}
        writer.truth(
            "contact",
            t=np.asarray(tau, dtype=np.int64),
            actions=np.asarray(actions),
            action_t=np.asarray(tau[:-1], dtype=np.int64),
            **arrays,
        )
        writer.truth_json("tool", {**scene.tool.to_dict(), "holdout": scene.tool.name not in TRAINING_TOOLS})
        writer.truth_json("scene", {
            "seed": seed,
            "params": scene.params.to_dict(),
            "timing": timing.__dict__,
            "ft_bias": bias,
            "ft_noise_std": FT_NOISE,
            "camera": {"name": scene.camera.name, "sigma0": scene.camera.sigma0,
                       "sigma_quadratic": scene.camera.sigma_quadratic, "dropout": scene.camera.dropout},
            "scanner": {"window": scene.scanner.window, "sigma": scene.scanner.sigma,
                        "dropout": scene.scanner.dropout, "K": scene.scanner.K,
                        "width": scene.scanner.width, "height": scene.scanner.height},
            "truth_doc": "contact.npz: per observation time t (K+1): contact, line_W/line_E (2,3) m "
                         "(NaN out of contact), force_W N, wrench_E/wrench_F N,N·m (no bias/noise), "
                         "deflection m, twist rad, X_WE/X_WE_cmd 4x4, offset (6,), load (Q0 N, Q1 N·m), "
                         "pose_error m; actions (K,6) applied at action_t.",
        })
    return out / episode_id


def episode_tools(raw: str | Path) -> dict[str, str]:
    """Episode id -> tool name for the generated episodes under ``raw`` (from each ``truth/tool.json``);
    episodes without that sidecar (not from this generator) are left out."""
    tools = {}
    for ep in sorted(Path(raw).iterdir()):
        path = ep / "truth" / "tool.json"
        if path.is_file():
            tools[ep.name] = json.loads(path.read_text())["name"]
    return tools


def generate_spatula_episodes(
    out: Path,
    episodes: int,
    seed: int,
    tools: Sequence[str] | None = None,
    steps: int = 40,
    scans: bool = True,
    progress: bool = False,
    skip_existing: bool = False,
) -> list[Path]:
    """Write ``episodes`` raw spatula episodes under ``out``; returns their directories.

    ``skip_existing``: keep an episode whose ``episode.yaml`` is written (the writer writes it last) and
    write a half-written one (no ``episode.yaml``: a killed run's) again, so that a killed generation
    resumes to the same episodes.

    Tools cycle through ``tools`` (default: every tool in TOOLS, the
    hold-out ``spatula_d`` included, so the unseen split has data); episode
    ``i`` is ``spatula_s<seed>_<i:05d>`` with its own seed derived from
    (seed, i), so any episode can be regenerated alone. ``progress``: a line per
    episode on stderr (:class:`contactkit.sim.progress.EpisodeProgress`).
    """
    out = Path(out)
    names = list(tools) if tools else list(TOOLS)
    unknown = [n for n in names if n not in ALL_TOOLS]
    if unknown:
        raise ContactkitError(f"unknown tools {unknown}; known: {', '.join(ALL_TOOLS)}")
    if episodes < 1:
        raise ContactkitError(f"episodes must be >= 1, got {episodes}")
    timing = EpisodeTiming()
    paths = []
    shown = EpisodeProgress("sim spatula", episodes) if progress else None
    for i in range(episodes):
        eid = f"spatula_s{seed}_{i:05d}"
        if skip_existing and (out / eid / "episode.yaml").is_file():
            paths.append(out / eid)
        else:
            if skip_existing and (out / eid).is_dir():
                import shutil

                shutil.rmtree(out / eid)
            ep_seed = int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
            paths.append(write_spatula_episode(
                out, eid, names[i % len(names)], ep_seed, steps=steps, timing=timing,
                start_ns=timing.start_ns + i * 100_000_000_000, scans=scans,
            ))
        if shown is not None:
            shown.update()
    return paths


def nonrigidity_figures(episodes: int = 8, steps: int = 40, seed: int = 0, tools: Sequence[str] | None = None) -> dict:
    """Median tip deflection and commanded-vs-realised pose error over in-contact steps.

    Runs the data-collection policy without sensors (fast). Returns a dict
    with ``median_deflection_mm``, ``median_pose_error_mm``,
    ``contact_fraction`` and ``in_contact_steps`` (also per tool under ``tools``).
    """
    names = list(tools) if tools else list(TOOLS)
    per_tool: dict[str, dict[str, list]] = {n: {"d": [], "e": [], "c": []} for n in names}
    for i in range(episodes):
        name = names[i % len(names)]
        scene = SpatulaScene(name, seed=int(np.random.SeedSequence([seed, i]).generate_state(1)[0]))
        policy = ContactSeekingPolicy(rng=np.random.default_rng([seed, i, 11]))
        obs = scene.reset()
        for _ in range(steps):
            obs = scene.step(policy(scene, obs))
            per_tool[name]["c"].append(obs.contact)
            if obs.contact:
                per_tool[name]["d"].append(obs.deflection)
                per_tool[name]["e"].append(obs.pose_error)

    def summary(d, e, c):
        return {
            "median_deflection_mm": float(np.median(d) * 1e3) if d else 0.0,
            "median_pose_error_mm": float(np.median(e) * 1e3) if e else 0.0,
            "contact_fraction": float(np.mean(c)) if c else 0.0,
            "in_contact_steps": len(d),
        }

    all_d = [x for v in per_tool.values() for x in v["d"]]
    all_e = [x for v in per_tool.values() for x in v["e"]]
    all_c = [x for v in per_tool.values() for x in v["c"]]
    result = summary(all_d, all_e, all_c)
    result["tools"] = {n: summary(v["d"], v["e"], v["c"]) for n, v in per_tool.items()}
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """``contactkit sim spatula --out DIR --episodes N --seed S [--steps T] [--tools a,b] [--no-scans]``."""
    parser = argparse.ArgumentParser(
        prog="contactkit sim spatula",
        description="Write raw episodes of the compliant-spatula contact scene (thesis chapter III).",
    )
    parser.add_argument("--out", type=Path, help="directory to write <episode_id>/ folders into (required unless --figures)")
    parser.add_argument("--episodes", type=int, default=4, help="number of episodes")
    parser.add_argument("--seed", type=int, default=0, help="base seed; episode i uses (seed, i)")
    parser.add_argument("--steps", type=int, default=40, help="actions per episode")
    parser.add_argument("--tools", type=str, default="", help=f"comma-separated tools (default all: {','.join(TOOLS)})")
    parser.add_argument("--no-scans", action="store_true", help="skip the Photoneo PLY scans (smaller, faster)")
    parser.add_argument("--figures", action="store_true", help="print the non-rigidity figures and exit")
    args = parser.parse_args(argv)
    tools = [t for t in args.tools.split(",") if t] or None
    if args.figures:
        fig = nonrigidity_figures(episodes=args.episodes, steps=args.steps, seed=args.seed, tools=tools)
        import json

        print(json.dumps(fig, indent=1))
        return 0
    if args.out is None:
        parser.error("--out is required")
    paths = generate_spatula_episodes(args.out, args.episodes, args.seed, tools=tools, steps=args.steps,
                                      scans=not args.no_scans, progress=True)
    print("\n".join(map(str, paths)))  # stdout: the episode directories; the progress went to stderr
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
