"""Closed-loop contact servoing in the spatula scene (thesis 3.4.4, Fig. 3.6).

A goal contact trajectory is made feasible by construction: a scripted run
of the scene (press the tool onto the table, then slide it, level for
"straight" or rolled onto a corner for "tilted") records the realised contact
lines, which become the goals. The controller then starts from a pose above
the first goal and servos along them with MPPI over a planning model (the
learned contact-dynamics model or the rigid-body baseline). Realised contact
is the scene's ground-truth contact line after each step; the score is the
IoU of goal and realised swept areas on the table.

Observations are made exactly as the ``contact_dynamics`` dataset makes them
(cloud moved into E, clipped to ``box_E``, resampled; F/T samples moved to E),
so a model trained on the pipeline's shards sees what it was trained on.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from contactkit.datasets.contact_dynamics import ContactDynamicsDataConfig
from contactkit.datasets.splits import hash_unit


@dataclasses.dataclass(frozen=True)
class ServoConfig:
    """Closed-loop evaluation settings."""

    goal_steps: int = 10
    """Goal lines per trajectory (one per scripted action after first contact)."""
    slide: float = 0.04
    """Length of the scripted slide, m."""
    press: float = 0.008
    """How far below first contact the scripted run commands the tool, m."""
    tilt: float = 0.12
    """Roll of the tool about its blade axis for "tilted" goals, rad."""
    max_steps: int = 30
    """Controller steps before a run is cut off."""
    epsilon: float = 0.006
    """Advance to the next goal when the planned line is this close, m."""
    n_samples: int = 512
    """MPPI samples."""
    horizon: int = 3
    """MPPI horizon."""
    iou_resolution: float = 1e-3
    """Grid size of the swept-area raster, m."""


# --------------------------------------------------------------------------- goals


def goal_rng(seed: int, run: int, kind: str, tool: str) -> np.random.Generator:
    """The generator of one closed-loop goal trajectory: the same on every machine and process
    (the tool name enters through :func:`~contactkit.datasets.splits.hash_unit`; Python's ``hash()``
    of a string changes with each process)."""
    return np.random.default_rng([seed, run, len(kind), int(hash_unit(tool) * 2**31)])


def scripted_goals(scene, kind: str, rng: np.random.Generator, cfg: ServoConfig):
    """(start command X_WE_cmd, goal lines (L, 2, 3) in W) from a scripted run.

    kind: "straight" (level blade) or "tilted" (rolled onto a corner).
    """
    from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose

    (x0, x1), (y0, y1) = scene.workspace
    xy = [rng.uniform(x0 + 0.04, x0 + 0.08), rng.uniform(y0 + 0.06, y1 - 0.06)]
    roll = 0.0 if kind == "straight" else cfg.tilt * rng.choice([-1.0, 1.0])
    # Roll about the blade's long axis, expressed in W from the nominal pose.
    X_nom = scene.pose_above_table(xy, 0.01)
    blade_axis_W = X_nom[:3, :3] @ scene.tool.X_EM[:3, 0]
    tilt = blade_axis_W / np.linalg.norm(blade_axis_W) * roll + np.array([0.0, 0.0, rng.uniform(-0.2, 0.2)])
    X_start = scene.pose_above_table(xy, 0.01, tilt)
    obs = scene.reset(X_start)
    # Press down until contact, then a further cfg.press.
    down = np.zeros(6)
    down[:3] = obs.X_WE_cmd[:3, :3].T @ np.array([0.0, 0.0, -0.002])
    for _ in range(20):
        if obs.contact:
            break
        obs = scene.step(down)
    steps = int(round(cfg.press / 0.002))
    for _ in range(steps):
        obs = scene.step(down)
    direction = rng.uniform(-0.6, 0.6)
    move_W = np.array([np.cos(direction), np.sin(direction), 0.0]) * cfg.slide / cfg.goal_steps
    goals = []
    for _ in range(cfg.goal_steps):
        a = np.zeros(6)
        a[:3] = obs.X_WE_cmd[:3, :3].T @ move_W
        obs = scene.step(a)
        if obs.contact and obs.line_W is not None:
            goals.append(obs.line_W)
    # Start the controller 1 cm above where the scripted run started.
    X_begin = X_start.copy()
    X_begin[2, 3] += 0.005
    return X_begin, np.asarray(goals)


# --------------------------------------------------------------------------- observations


def observe(scene, obs, data_cfg: ContactDynamicsDataConfig, rng: np.random.Generator):
    """(points (P,3) float32 in E, wrench_hist (H,6) float32 in E) as the dataset makes them."""
    from contactkit.geometry.pointcloud import in_box, resample
    from contactkit.geometry.transforms import make_pose, pose_inverse, transform_points, transform_wrench

    cal = scene.camera.calibration()
    X_WC = np.asarray(cal["X_WC"], np.float64)
    pts_C = obs.camera_points()
    pts_C = pts_C[np.all(np.isfinite(pts_C), axis=1)]
    pts_E = transform_points(pose_inverse(obs.X_WE) @ X_WC, pts_C.astype(np.float64))
    box = make_pose(None, np.asarray(data_cfg.box_center_E, np.float64))
    pts_E = pts_E[in_box(pts_E, box, data_cfg.box_extents)]
    if len(pts_E) == 0:
        pts_E = np.zeros((1, 3))
    points = resample(pts_E, data_cfg.n_points, rng).astype(np.float32)
    # Settled F/T samples: the true wrench plus sensor noise (bias already removed).
    from contactkit.sim.spatula import FT_NOISE

    w_F = obs.wrench_F[None] + rng.standard_normal((data_cfg.n_wrench_hist, 6)) * FT_NOISE
    hist = transform_wrench(scene.params.X_EF, w_F).astype(np.float32)
    return points, hist


# --------------------------------------------------------------------------- runs


def rigid_baseline_for(scene):
    """The rigid-body baseline (3.4.2) with the scene tool's undeformed surface in E."""
    import torch

    from contactkit.geometry.transforms import transform_points
    from contactkit.models.contact_dynamics import RigidBaseline
    from contactkit.sim.spatula_physics import blade_points_M

    t = scene.tool
    # The tip edge is the lowest part of the blade in every reachable pose
    # (docs/sim-spatula.md), so the last centimetre of the blade's underside is
    # all the baseline needs to find contact; fewer points keep MPPI fast.
    x, y, z = np.meshgrid(np.linspace(t.length - 0.01, t.length, 3), np.linspace(-t.width / 2, t.width / 2, 32),
                          [-t.thickness / 2], indexing="ij")
    pts_M = blade_points_M(t, 0.0, 0.0, x, y, z).reshape(-1, 3)
    return RigidBaseline(torch.as_tensor(transform_points(t.X_EM, pts_M)))


def run_servo(model, scene, X_begin: np.ndarray, goals: np.ndarray, cfg: ServoConfig,
              data_cfg: ContactDynamicsDataConfig, seed: int) -> dict[str, Any]:
    """One closed-loop run; returns realised lines, contact flags and the IoU."""
    from contactkit.geometry.transforms import (axis_angle_to_matrix, make_pose, matrix_to_axis_angle,
                                                pose_inverse)
    from contactkit.models.mppi import (ContactTrajectoryFollower, MPPIConfig, MPPIController,
                                        swept_area_iou)

    rng = np.random.default_rng(seed)
    controller = MPPIController(model, MPPIConfig(n_samples=cfg.n_samples, horizon=cfg.horizon, seed=seed))
    follower = ContactTrajectoryFollower(controller, goals, epsilon=cfg.epsilon)
    obs = scene.reset(X_begin)
    lines, contact = [], []
    prev: dict[str, np.ndarray] = {}  # the step before (none at the start: the robot held still)
    for _ in range(cfg.max_steps):
        points, hist = observe(scene, obs, data_cfg, rng)
        a = follower.command(points, hist, obs.X_WE, **prev)
        prev = {"prev_wrench": hist[-1], "prev_action": np.asarray(a, np.float32)}
        # The model's action moves the *realised* pose (X_WE·T(a) is the
        # command); the scene composes actions on its last command.
        X_cmd = obs.X_WE @ make_pose(axis_angle_to_matrix(a[3:]), a[:3])
        rel = pose_inverse(obs.X_WE_cmd) @ X_cmd
        obs = scene.step(np.concatenate([rel[:3, 3], matrix_to_axis_angle(rel[:3, :3])]))
        contact.append(bool(obs.contact))
        lines.append(obs.line_W if obs.line_W is not None else np.zeros((2, 3)))
        if follower.done:
            break
    lines_a = np.asarray(lines)
    iou = swept_area_iou(goals, lines_a, np.asarray(contact), resolution=cfg.iou_resolution)
    return {"iou": float(iou), "steps": len(lines), "goals_reached": int(follower.index),
            "goals": int(len(goals)), "contact_fraction": float(np.mean(contact)) if contact else 0.0,
            "realised_lines": lines_a, "realised_contact": np.asarray(contact)}


def evaluate_closed_loop(models: dict[str, Any], tools: Sequence[str], kinds: Sequence[str] = ("straight", "tilted"),
                         runs: int = 3, seed: int = 0, cfg: ServoConfig | None = None,
                         data_cfg: ContactDynamicsDataConfig | None = None,
                         out_dir: Path | None = None) -> dict[str, Any]:
    """IoU per (model, tool, trajectory kind) over ``runs`` goal trajectories each.

    models: name -> planning model, or the string "rigid" for the baseline
    (built per tool). The same goals are given to every model.
    """
    from contactkit.sim.spatula import SpatulaScene

    cfg = cfg or ServoConfig()
    data_cfg = data_cfg or ContactDynamicsDataConfig()
    rows = []
    examples: dict[str, Any] = {}
    for tool in tools:
        for kind in kinds:
            for r in range(runs):
                rng = goal_rng(seed, r, kind, tool)
                scene = SpatulaScene(tool, seed=seed * 1000 + r)
                X_begin, goals = scripted_goals(scene, kind, rng, cfg)
                if len(goals) < 2:
                    continue
                for name, model in models.items():
                    m = rigid_baseline_for(scene) if isinstance(model, str) and model == "rigid" else model
                    res = run_servo(m, SpatulaScene(tool, seed=seed * 1000 + r), X_begin, goals, cfg,
                                    data_cfg, seed=seed * 100 + r)
                    rows.append({"model": name, "tool": tool, "trajectory": kind, "run": r,
                                 **{k: v for k, v in res.items() if not isinstance(v, np.ndarray)}})
                    if r == 0:
                        examples[f"{name}/{tool}/{kind}"] = (goals, res["realised_lines"], res["realised_contact"])
    summary: dict[str, Any] = {}
    for row in rows:
        key = (row["model"], row["tool"], row["trajectory"])
        summary.setdefault(key, []).append(row["iou"])
    table = [{"model": m, "tool": t, "trajectory": k, "mean_iou": float(np.mean(v)),
              "std_iou": float(np.std(v)), "runs": len(v)} for (m, t, k), v in sorted(summary.items())]
    result = {"table": table, "runs": rows}
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "closed_loop.json").write_text(json.dumps(result, indent=1))
        plot_closed_loop(table, out_dir / "closed_loop_iou.png")
        plot_examples(examples, out_dir / "closed_loop_examples.png")
    return result


def plot_closed_loop(table: list[dict], path: Path) -> Path:
    """Fig. 3.6-style bars: mean IoU per trajectory kind, one group per tool, one bar per model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tools = sorted({r["tool"] for r in table})
    models = sorted({r["model"] for r in table})
    kinds = sorted({r["trajectory"] for r in table})
    fig, axes = plt.subplots(1, len(tools), figsize=(4.5 * len(tools), 3.4), squeeze=False)
    width = 0.8 / max(len(models), 1)
    for ax, tool in zip(axes[0], tools):
        for i, m in enumerate(models):
            vals = [next((r["mean_iou"] for r in table if (r["tool"], r["model"], r["trajectory"]) == (tool, m, k)), 0)
                    for k in kinds]
            errs = [next((r["std_iou"] for r in table if (r["tool"], r["model"], r["trajectory"]) == (tool, m, k)), 0)
                    for k in kinds]
            ax.bar(np.arange(len(kinds)) + i * width, vals, width, yerr=errs, label=m, capsize=3)
        ax.set_xticks(np.arange(len(kinds)) + width * (len(models) - 1) / 2, kinds)
        ax.set_ylim(0, 1)
        ax.set_title(tool)
        ax.set_ylabel("swept-area IoU")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_examples(examples: dict[str, tuple], path: Path) -> Path:
    """Goal (red) and realised (blue) contact lines seen from above, one panel per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(examples)
    if n == 0:
        return path
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax, (name, (goals, lines, contact)) in zip(axes.flat, examples.items()):
        for g in goals:
            ax.plot(g[:, 0] * 1e3, g[:, 1] * 1e3, color="tab:red", lw=1.5)
        for ln, c in zip(lines, contact):
            if c:
                ax.plot(ln[:, 0] * 1e3, ln[:, 1] * 1e3, color="tab:blue", lw=1, alpha=0.8)
        ax.set_title(name, fontsize=8)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
