"""Force tracking in closed loop (thesis 5.5.3, Fig. 5.8): a pivot that regulates the table's force on the block.

The scene is the simulator of the chapter's data (:class:`contactkit.sim.fem_push.PushSession`, real Drake):
the wrist presses into the block, then pivots it about its bottom vertex furthest from the wrist, following an
arc at wrist–pivot distance d (the data's pivot policy, without action noise). Two controllers run from the
same start on every trial:

- **greedy** (the method): each step samples candidate distances ``d + d_offsets`` (within
  ``[d0 - max_press, d0 + max_release]``), predicts one step for every candidate at once (the model's
  encoder on the current observation, one latent step per candidate action, the motion and tool heads, then
  the relaxed contact QP on the predicted block pose and tool contact) and executes the candidate whose
  predicted net table force magnitude ‖Σ f_k‖ is closest to ν = m g + ``extra_force`` (1.5 N);
- **fixed** (the baseline): d held at its initial value d0.

The observation each step is made from the simulator's current state as the labels and samples are made
(:func:`contactkit.sim.fem_push.observe_row`: dr_stages' ``tool_cloud`` and ``block_vertex_set``
with the checkpoint's dataset settings, the cloud resampled to ``n_points``, the vertex set padded to
``max_vertices``). The score is the true error |‖Σ f_env‖ − ν| at each recorded step, from Drake's contact
forces on the block (step 0: after the press, the same for both). A trial stops early where the scripted
episode would (tool contact lost, block off the table, tipping point) or on an EpisodeError; its later steps
are NaN.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError, EpisodeError

__all__ = ["ForceTrackingConfig", "ObservationSettings", "observation_settings", "observe", "predict_candidates",
           "select_candidate", "predicted_table_force", "greedy_step", "run_trial", "run_force_tracking", "plot_errors",
           "CONTROLLERS"]

CONTROLLERS = ("greedy", "fixed")
GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class ForceTrackingConfig:
    """Settings of the force-tracking trials (5.5.3; the thesis gives ν and the controller, not the rest)."""

    steps: int = 15
    """Controller steps per trial (arc steps after the press)."""
    extra_force: float = 1.5
    """ν = m g + this, N (5.5.3: 1.5 N)."""
    d_offsets: tuple[float, ...] = (-0.003, -0.002, -0.001, 0.0, 0.001, 0.002, 0.003)
    """Candidate changes of d per step, m (smaller d presses harder)."""
    max_press: float = 0.012
    """d never goes below d0 minus this, m."""
    max_release: float = 0.006
    """d never goes above d0 plus this, m."""
    contact_threshold: float = 1.25e-3
    """CQP: a vertex this close to the table is in contact (the family's evaluation default), m."""
    seed: int = 0
    """Generation seed of the trials' blocks and starts (trial i is episode i of this seed)."""
    push: Mapping[str, Any] = dataclasses.field(default_factory=lambda: {"shapes": ["rectangle"]})
    """PushConfig overrides of the scene (primitive is pivot and the action noise zero, always)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "ForceTrackingConfig":
        out = _from_mapping(cls, cfg, what="force tracking config", tuples=True)
        out.validate()
        return out

    def validate(self) -> None:
        if self.steps < 1 or not self.d_offsets or not all(math.isfinite(x) for x in self.d_offsets):
            raise ContactkitError("force tracking: steps >= 1 and finite, non-empty d_offsets")
        if not (self.max_press >= 0 and self.max_release >= 0 and self.contact_threshold > 0):
            raise ContactkitError("force tracking: max_press, max_release >= 0 and contact_threshold > 0")

    def push_config(self):
        from contactkit.sim.fem_push import PushConfig

        return PushConfig.from_mapping({**dict(self.push), "primitive": "pivot", "noise": (0.0, 0.0)})


@dataclasses.dataclass(frozen=True)
class ObservationSettings:
    """How the observation is made: the dataset's ``dr_label`` params and samples settings."""

    label: Mapping[str, Any]
    """The dr_label params (camera directions, distance, size, field of view, table margin)."""
    n_points: int
    max_vertices: int
    seed: int
    source: str


def observation_settings(ckpt: Mapping[str, Any]) -> ObservationSettings:
    """The observation settings of the data a checkpoint trained on (its manifest's provenance); the
    defaults of dr_label and the samples stage when that manifest is not found."""
    from contactkit.datasets.deformable_rigid import DeformableRigidDataConfig

    man_path = Path(str((ckpt.get("data") or {}).get("dir", ""))) / "manifest.json"
    conf, source = {}, "defaults (the training data's manifest was not found)"
    if man_path.is_file():
        conf = json.loads(man_path.read_text()).get("provenance", {}).get("config", {}) or {}
        source = "the training data's manifest"
    label = dict((conf.get("dr_label") or {}).get("params") or {})
    samples = dict(conf.get("samples") or {})
    data = DeformableRigidDataConfig.from_mapping({k: v for k, v in samples.items()
                                                    if k in {f.name for f in dataclasses.fields(DeformableRigidDataConfig)}})
    return ObservationSettings(label, data.n_points, data.max_vertices, data.seed, source)


class _Block:
    """The trial's block (what the contact QP needs)."""

    def __init__(self, push_cfg, spec):
        from contactkit.sim.fem_push import prism

        self.V_B, _ = prism(spec.polygon_B, push_cfg.depth)
        self.mass, self.friction = float(spec.mass), float(spec.friction)
        self.com_xz = np.asarray(spec.com_B, np.float64)[[0, 2]]


def observe(obs: ObservationSettings, push_cfg, spec, row: Mapping[str, np.ndarray], step: int) -> dict[str, torch.Tensor]:
    """The model's input at a simulator step ``row`` (a PushSession row), batch of one: ``tool_points``
    (1, n_points, 3), ``object_vertices`` (1, max_vertices, 4), ``mass``, ``friction`` (1,), ``gravity`` (1, 3),
    all in the realised wrist frame E_k, as the samples are made (:func:`contactkit.sim.fem_push.observe_row`)."""
    from contactkit.sim.fem_push import observe_row

    o = observe_row(push_cfg, spec, row, obs.label, obs.n_points, obs.max_vertices,
                    np.random.default_rng([obs.seed, step]))
    return {"tool_points": torch.as_tensor(o["tool_points"])[None],
            "object_vertices": torch.as_tensor(o["object_vertices"])[None],
            "mass": torch.tensor([spec.mass], dtype=torch.float32),
            "friction": torch.tensor([spec.friction], dtype=torch.float32),
            "gravity": torch.as_tensor(o["gravity"])[None]}


@torch.no_grad()
def predict_candidates(model, batch: Mapping[str, torch.Tensor], X_WE: np.ndarray, X_WB: np.ndarray,
                       actions: np.ndarray) -> dict[str, torch.Tensor]:
    """One-step predictions for C candidate actions from one observation (encoded once).

    actions (C, 6) in the realised wrist frame E_k (``X_WE``). Returns ``X_WE`` (C, 4, 4) the commanded next
    wrist, ``X_WB`` (C, 4, 4) the predicted next block pose (W), ``tool_point`` / ``tool_force`` (C, 3) in
    the next E.
    """
    from contactkit.models.deformable_rigid import commanded_wrist_poses, compose_block_poses

    a = torch.as_tensor(np.asarray(actions, np.float64))
    C = a.shape[0]
    l0 = model.encode(batch["tool_points"], batch["object_vertices"], batch["mass"], batch["friction"],
                      batch["gravity"])
    l1 = model.step(l0.expand(C, -1), a.float())
    p1, f1 = model.tool(l1)
    X_WE0 = torch.as_tensor(X_WE, dtype=torch.float64)[None].expand(C, 4, 4)
    X_WE_all = commanded_wrist_poses(X_WE0, a[:, None])
    X_WB_all = compose_block_poses(torch.as_tensor(X_WB, dtype=torch.float64)[None].expand(C, 4, 4), X_WE_all,
                                   model.motion(l1)[:, None])
    return {"X_WE": X_WE_all[:, 1], "X_WB": X_WB_all[:, 1], "tool_point": p1.double(), "tool_force": f1.double()}


def predicted_table_force(qp, block: _Block, X_WB: np.ndarray, X_WE: np.ndarray, tool_point_E: np.ndarray,
                          tool_force_E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Net table force (C, 2) in W's (x, z) from the relaxed contact QP on C predicted steps, NaN where the QP
    did not solve, and the QP's status (C,). X_WB, X_WE (C, 4, 4); tool point (m) and force (N) (C, 3) in E."""
    from contactkit.models.cqp import CqpStatus

    X_WB, X_WE = np.asarray(X_WB, np.float64), np.asarray(X_WE, np.float64)
    q_WB = np.stack([X_WB[:, 0, 3], X_WB[:, 2, 3], np.arctan2(X_WB[:, 0, 2], X_WB[:, 0, 0])], -1)
    p_W = np.einsum("cij,cj->ci", X_WE[:, :3, :3], np.asarray(tool_point_E, np.float64)) + X_WE[:, :3, 3]
    f_W = np.einsum("cij,cj->ci", X_WE[:, :3, :3], np.asarray(tool_force_E, np.float64))
    C = len(q_WB)
    sol = qp.solve_batch(q_WB, block.V_B[:, [0, 2]], np.broadcast_to(block.com_xz, (C, 2)), np.full(C, block.mass),
                         np.full(C, block.friction), p_W[:, [0, 2]], f_W[:, [0, 2]])
    net = np.asarray(sol.f_W_contacts, np.float64).sum(axis=-2)
    solved = np.asarray(sol.status) == int(CqpStatus.SOLVED)
    return np.where(solved[:, None], net, np.nan), np.asarray(sol.status)


def select_candidate(force_magnitude: np.ndarray, target: float, fallback: int) -> int:
    """The greedy choice: the index whose predicted force magnitude is closest to ``target`` (the first of
    ties); ``fallback`` when no prediction is finite."""
    err = np.abs(np.asarray(force_magnitude, np.float64) - target)
    err = np.where(np.isfinite(err), err, np.inf)
    return int(np.argmin(err)) if np.isfinite(err).any() else int(fallback)


def true_net_force(row: Mapping[str, np.ndarray]) -> float:
    """‖Σ_k f_env,k‖ of a simulator row (Drake's table forces on the block), N."""
    return float(np.linalg.norm(np.asarray(row["f_env_W"], np.float64).sum(axis=0)))


def greedy_step(model, obs: ObservationSettings, cfg: ForceTrackingConfig, push_cfg, spec, block: _Block, qp,
                row: Mapping[str, np.ndarray], pivot: np.ndarray, u0: np.ndarray, d: float, d0: float, phi: float,
                nu: float, step: int) -> tuple[float, float]:
    """One decision of the greedy controller at simulator row ``row``: the candidates ``d + d_offsets``
    (clipped to ``[d0 - max_press, d0 + max_release]``) for the arc angle ``phi`` about ``pivot``, one
    observation (``step`` seeds its resampling), one batched model prediction and QP over the candidates.
    Returns (the chosen d, its predicted net table force magnitude; NaN when no candidate solved and d
    is held)."""
    from contactkit.geometry.transforms import matrix_to_axis_angle, pose_inverse
    from contactkit.sim.fem_push import arc_command, wrist_pose

    offsets = np.asarray(cfg.d_offsets, np.float64)
    hold = int(np.argmin(np.abs(offsets)))
    ds = np.clip(d + offsets, d0 - cfg.max_press, d0 + cfg.max_release)
    # The samples' action of every candidate at once: X_WE(k) T(a) = X_WE_cmd(k+1).
    rel = pose_inverse(np.asarray(row["X_WE"], np.float64)) @ np.stack(
        [wrist_pose(arc_command(pivot, u0, float(di), phi)) for di in ds])
    acts = np.concatenate([rel[:, :3, 3], matrix_to_axis_angle(rel[:, :3, :3])], axis=-1)
    batch = observe(obs, push_cfg, spec, row, step)
    pred = predict_candidates(model, batch, row["X_WE"], row["X_WB"], acts)
    net, _ = predicted_table_force(qp, block, pred["X_WB"].numpy(), pred["X_WE"].numpy(),
                                   pred["tool_point"].numpy(), pred["tool_force"].numpy())
    mag = np.linalg.norm(net, axis=-1)
    i = select_candidate(mag, nu, hold)
    return float(ds[i]), float(mag[i])


def run_trial(model, obs: ObservationSettings, cfg: ForceTrackingConfig, trial: int, controller: str,
              workdir: Path, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """One trial of one controller (``greedy`` | ``fixed``): per recorded step 0..steps the true net table
    force, its error to ν, d and (greedy) the chosen candidate's predicted force; NaN after an early end."""
    from contactkit.models.cqp import ContactQP, CqpConfig
    from contactkit.sim.fem_push import PushSession, arc_command, end_reason, pivot_frame, sample_push

    if controller not in CONTROLLERS:
        raise ContactkitError(f"force tracking: controller {controller!r} is not one of {', '.join(CONTROLLERS)}")
    push_cfg = cfg.push_config()
    spec = sample_push(push_cfg, cfg.seed, trial)
    block = _Block(push_cfg, spec)
    nu = spec.mass * GRAVITY + cfg.extra_force
    qp = ContactQP(CqpConfig(contact_threshold=cfg.contact_threshold))
    n = cfg.steps + 1
    out = {"trial": trial, "controller": controller, "episode": spec.episode_id, "shape": spec.shape,
           "mass": spec.mass, "friction": spec.friction, "nu_N": nu, "force_N": [math.nan] * n,
           "error_N": [math.nan] * n, "d_m": [math.nan] * n, "predicted_force_N": [math.nan] * n,
           "end_reason": "steps"}
    try:
        sess = PushSession(push_cfg, spec, workdir)
        row = sess.press()
        pivot, reach, u0 = pivot_frame(spec, row["X_WB"], sess.q_cmd)
        d0 = d = reach - spec.d_press
        out["d0_m"] = d0
        for k in range(n):
            if k:
                phi = k * push_cfg.arc_step
                if controller == "greedy":
                    d, out["predicted_force_N"][k] = greedy_step(model, obs, cfg, push_cfg, spec, block, qp, row,
                                                                 pivot, u0, d, d0, phi, nu, k - 1)
                row = sess.move(arc_command(pivot, u0, d, phi))
            out["force_N"][k] = true_net_force(row)
            out["error_N"][k] = abs(out["force_N"][k] - nu)
            out["d_m"][k] = d
            if log:
                log(f"trial {trial} {controller} step {k}: |F_env| {out['force_N'][k]:.3f} N, nu {nu:.3f} N, "
                    f"d {d * 1e3:.2f} mm")
            if k:
                reason = end_reason(push_cfg, spec, row)
                if reason is not None:
                    out["end_reason"] = reason
                    break
    except EpisodeError as exc:
        out["end_reason"] = f"error: {exc}"
    return out


def _load(checkpoint):
    from contactkit.train.checkpoint import load_model

    model, ckpt = load_model(Path(checkpoint))
    if ckpt.get("family") != "deformable_rigid":
        raise ContactkitError(f"{checkpoint}: force tracking needs a deformable_rigid checkpoint, got family "
                              f"{ckpt.get('family')!r}")
    if getattr(model.cfg, "env", "cqp") != "cqp":
        raise ContactkitError(f"{checkpoint}: force tracking uses the CQP variant (model.env=cqp), got "
                              f"{model.cfg.env!r}")
    return model, ckpt


def run_force_tracking(checkpoint: Path | str, trials: int = 10, out: Path | str | None = None,
                       cfg: ForceTrackingConfig | Mapping[str, Any] | None = None,
                       log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """``trials`` trials of both controllers on ``checkpoint`` (a deformable_rigid, env=cqp run).

    Returns ``{"nu": ..., "trials": [per-trial rows], "per_step": {controller: {"mean", "std", "n"}},
    "error_N": {controller: (trials, steps+1) lists}, ...}``: per step the true |‖F_env‖ − ν|. With ``out``,
    writes ``force_tracking.json`` and ``force_tracking.png`` there.
    """
    if not isinstance(cfg, ForceTrackingConfig):
        cfg = ForceTrackingConfig.from_mapping(cfg)
    if trials < 1:
        raise ContactkitError(f"force tracking: trials must be >= 1, got {trials}")
    model, ckpt = _load(checkpoint)
    obs = observation_settings(ckpt)
    rows = []
    with tempfile.TemporaryDirectory(prefix="ck-force-") as work:
        for t in range(trials):
            for c in CONTROLLERS:
                rows.append(run_trial(model, obs, cfg, t, c, Path(work), log))
    errors = {c: [r["error_N"] for r in rows if r["controller"] == c] for c in CONTROLLERS}
    per_step = {}
    for c, e in errors.items():
        a = np.asarray(e, np.float64)
        fin = np.isfinite(a)
        cnt = fin.sum(0)
        mean = np.where(cnt > 0, np.nansum(a, 0) / np.maximum(cnt, 1), np.nan)
        var = np.where(cnt > 0, np.nansum((a - mean) ** 2 * fin, 0) / np.maximum(cnt, 1), np.nan)
        per_step[c] = {"mean": _list(mean), "std": _list(np.sqrt(var)), "n": cnt.tolist()}
    result = {"checkpoint": Path(checkpoint).name, "trials": trials, "steps": cfg.steps,
              "extra_force_N": cfg.extra_force, "config": _plain(dataclasses.asdict(cfg)),
              "observation": {"source": obs.source, "n_points": obs.n_points, "max_vertices": obs.max_vertices,
                              "label_params": _plain(obs.label)},
              "error_N": {c: [_list(np.asarray(e, np.float64)) for e in v] for c, v in errors.items()},
              "per_step": per_step, "runs": [_plain(r) for r in rows]}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        plot_errors(result, out / "force_tracking.png")
        result["plots"] = ["force_tracking.png"]
        (out / "force_tracking.json").write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
    return result


def _list(a: np.ndarray) -> list:
    """JSON-safe list: NaN becomes None."""
    return [float(x) if math.isfinite(x) else None for x in np.asarray(a, np.float64).ravel()]


def _plain(x):
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def plot_errors(result: Mapping[str, Any], path: Path) -> Path:
    """Fig. 5.8: |‖F_env‖ − ν| by step, the mean over the trials of each controller with ± one standard
    deviation shaded and every trial as a thin line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 3.4))
    labels = {"greedy": "greedy (model + CQP)", "fixed": "fixed d (baseline)"}
    for c, color in zip(CONTROLLERS, ("tab:blue", "tab:orange")):
        for e in result["error_N"][c]:
            y = np.array([np.nan if v is None else v for v in e])
            ax.plot(np.arange(len(y)), y, color=color, alpha=0.25, lw=0.8)
        m = np.array([np.nan if v is None else v for v in result["per_step"][c]["mean"]])
        s = np.array([np.nan if v is None else v for v in result["per_step"][c]["std"]])
        x = np.arange(len(m))
        ax.plot(x, m, color=color, marker="o", ms=3, label=labels[c])
        ax.fill_between(x, m - s, m + s, color=color, alpha=0.15)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trajectory step")
    ax.set_ylabel("| ‖F_env‖ − ν | (N)")
    ax.set_title(f"force tracking, {result['trials']} trial(s)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
