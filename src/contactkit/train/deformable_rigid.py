"""Training and evaluation of the ``deformable_rigid`` family (thesis ch. V, 5.3 and 5.5.1).

The network is :class:`contactkit.models.deformable_rigid.DeformableRigidModel`; this module wraps it in a
LightningModule (loss Eq. 5.4 + 5.5), registers the family and implements its evaluation on windows of the
``deformable_rigid`` dataset kind. Per horizon step 1..T and as the mean over steps 1-3 (Fig. 5.4, 5.5):

- tool contact point error (mm) and tool force error (N), in each step's wrist frame;
- block position (mm) and rotation (deg) error in W of the poses composed from the predicted motions, with
  the Rigid baseline's (5.5.1.2) beside them;
- table force error (N) of the relaxed contact QP (:mod:`contactkit.models.cqp`, from the predicted pose,
  tool point and force) and, for ``model.env=mlp``, of the force head (at the candidates the predicted
  pose puts on the table): the mean per-vertex error over the union of the true and the predicted active
  vertices, and the error of the net table force;
- the floor: the same QP on Drake's own pose, tool force and active vertices, with p_tool the contact-mesh
  centroid or the centre of pressure (nothing learned: what the quasi-static assumption costs on the data);

over the whole split, per block shape and per primitive (push, pivot); ``metrics.json`` (written by
:func:`contactkit.train.fit.evaluate`) and one PNG of the errors by step.

Future wrist poses are the commanded ones (``X_WE(i+1) = X_WE(i) T(a_i)``, what a predictor knows); the
predicted tool contact and table forces are moved into W with them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from contactkit.datasets.deformable_rigid import SHAPE_CODES, TASK_CODES
from contactkit.errors import ContactkitError
from contactkit.geometry.so3_torch import log_so3
from contactkit.models.cqp import ContactQP, CqpConfig, CqpStatus
from contactkit.models.deformable_rigid import (DeformableRigidConfig, DeformableRigidModel, RigidBaseline,
                                                commanded_wrist_poses, compose_block_poses,
                                                deformable_rigid_loss)
from contactkit.train.lit import LossTermsModule
from contactkit.train.registry import Family, register_family

FAMILY = "deformable_rigid"
VERSION = "1"

#: Evaluation settings (``contactkit train eval … eval.KEY=VALUE``) and their defaults.
EVAL_DEFAULTS = {
    "contact_threshold": 1.25e-3,  # m: a vertex this close to the table is in contact (labels: sphere + margin)
    "batch_size": 64,
    "mean_steps": 3,               # the "mean over the horizon" averages steps 1..mean_steps (5.5.1.1: three)
}

#: Per-step metric keys, in the order the table prints them.
METRIC_KEYS = ("tool_point_error_mm", "tool_force_error_N", "block_position_error_mm",
               "block_rotation_error_deg", "rigid_block_position_error_mm", "rigid_block_rotation_error_deg",
               "cqp_table_force_error_N", "cqp_table_net_force_error_N", "cqp_solved_share",
               "mlp_table_force_error_N", "mlp_table_net_force_error_N",
               "floor_cqp_table_force_error_N", "floor_cqp_table_net_force_error_N", "floor_cqp_solved_share",
               "floor_cqp_cop_table_force_error_N", "floor_cqp_cop_table_net_force_error_N",
               "floor_cqp_cop_solved_share")


def model_config_from(cfg: Mapping[str, Any]) -> DeformableRigidConfig:
    """The typed model config from the ``model`` section of a training config (``family`` aside)."""
    return DeformableRigidConfig.from_mapping({k: v for k, v in dict(cfg).items() if k != "family"})


class DeformableRigidModule(LossTermsModule):
    """Eq. 5.4 + 5.5 on windows of the ``deformable_rigid`` dataset kind."""

    def __init__(self, model_cfg: DeformableRigidConfig, stats: Mapping[str, Any] | None, lr: float = 1e-3,
                 weight_decay: float = 0.0, schedule: str = "none", optimizer: str = "adam"):
        super().__init__(lr, weight_decay, schedule, optimizer)
        self.model = DeformableRigidModel(model_cfg)
        if stats:
            self.model.set_normalization(stats)

    def model_config_dict(self) -> dict:
        return self.model.cfg.to_dict()

    def loss_terms(self, batch):
        T = batch["action"].shape[1]
        if T != self.model.cfg.horizon:
            raise ContactkitError(f"model.horizon={self.model.cfg.horizon}, but the data's windows hold T={T} "
                                  "transitions (the samples stage's horizon); set model.horizon to match")
        return deformable_rigid_loss(self.model, batch)

    def batch_size(self, batch) -> int:
        return batch["action"].shape[0]


def build(cfg: Mapping[str, Any], data) -> DeformableRigidModule:
    """The LightningModule of a training config on ``data``, the fit's dataset handle (its stats.json
    normalises the model)."""
    optim = dict(cfg.get("optim") or {})
    return DeformableRigidModule(model_config_from(cfg["model"]), data.stats.get("fields", data.stats),
                                 lr=float(optim.get("lr", 1e-3)),
                                 weight_decay=float(optim.get("weight_decay", 0.0)),
                                 schedule=str(optim.get("schedule", "none")),
                                 optimizer=str(optim.get("optimizer") or "adam"))


def load_model(model_cfg: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor],
               stats: Mapping[str, Any]) -> DeformableRigidModel:
    model = DeformableRigidModel(DeformableRigidConfig.from_mapping(model_cfg))
    model.load_state_dict(state_dict)
    return model.eval()


# --------------------------------------------------------------------------- evaluation


def _rotation_deg(R_a: torch.Tensor, R_b: torch.Tensor) -> np.ndarray:
    """Angle of R_a R_bᵀ in degrees: (..., 3, 3) x2 -> (...)."""
    return np.degrees(log_so3(R_a @ R_b.transpose(-1, -2)).norm(dim=-1).numpy())


def _polygon_centroid(xz: np.ndarray) -> np.ndarray:
    """Area centroid of a simple polygon (n, 2), either orientation (the block's centre of mass, 5.4.1)."""
    x, z = xz[:, 0], xz[:, 1]
    xn, zn = np.roll(x, -1), np.roll(z, -1)
    cross = x * zn - xn * z
    area = cross.sum() / 2.0
    if abs(area) < 1e-12:
        return xz.mean(0)
    return np.array([((x + xn) * cross).sum(), ((z + zn) * cross).sum()]) / (6.0 * area)


def _force_errors(f_pred: np.ndarray, act_pred: np.ndarray, f_true: np.ndarray, act_true: np.ndarray):
    """Per step: mean ‖Δf‖ over the union of active vertices, and ‖Σf_pred − Σf_true‖.

    f_*: S + (V, 3) N in W (anything at inactive vertices is ignored), act_*: S + (V,) bool. Returns two S
    arrays; a step with no active vertex on either side gives NaN for the first and the net error of two
    zero sums (0) for the second.
    """
    fp = np.where(act_pred[..., None], f_pred, 0.0)
    ft = np.where(act_true[..., None], f_true, 0.0)
    union = act_pred | act_true
    per = np.linalg.norm(fp - ft, axis=-1)
    n = union.sum(-1)
    vertex = np.where(n > 0, (per * union).sum(-1) / np.maximum(n, 1), np.nan)
    net = np.linalg.norm(fp.sum(-2) - ft.sum(-2), axis=-1)
    return vertex, net


def block_geometry(b: Mapping[str, torch.Tensor]):
    """The block of each window in B, from its step 0: ``real`` (N, V) bool (rows that are not padding),
    planar vertices ``vxz_B`` (N, V, 2) = (x_B, z_B), centre of mass ``com_B`` (N, 2) and 3-D vertices
    ``v_B`` (N, V, 3), all m."""
    X_WE0, X_WB0 = b["X_WE"][:, 0].double(), b["X_WB"][:, 0].double()
    n_vert = b["n_vertices"].numpy()
    V = b["object_vertices"].shape[2]
    real = np.arange(V)[None] < n_vert[:, None]
    v_W = b["object_vertices"][:, 0, :, :3].double() @ X_WE0[:, :3, :3].transpose(-1, -2) + X_WE0[:, None, :3, 3]
    v_B = ((v_W - X_WB0[:, None, :3, 3]) @ X_WB0[:, :3, :3]).numpy()
    vxz_B = v_B[..., [0, 2]]
    # the prism's first n/2 vertices are its polygon at y = -depth/2 (docs/deformable-rigid.md)
    com_B = np.stack([_polygon_centroid(vxz_B[i, : max(int(n) // 2, 1)]) for i, n in enumerate(n_vert)])
    return real, vxz_B, com_B, v_B


def cqp_table_forces(qp: ContactQP, X_WB: torch.Tensor, X_WE: torch.Tensor, tool_point_E: torch.Tensor,
                     tool_force_E: torch.Tensor, b: Mapping[str, torch.Tensor], candidates: np.ndarray | None = None):
    """Table forces of the relaxed contact QP at every step of a batch of windows.

    X_WB, X_WE: (N, T+1, 4, 4) block and wrist poses (predicted, or true for a check); tool_point_E (m),
    tool_force_E (N): (N, T+1, 3) in each step's E; ``b`` the batch (block geometry, mass, friction).
    Returns forces (N, T+1, V, 3) in W (0 off the table, NaN unless solved), active (N, T+1, V) bool
    and solved (N, T+1) bool. ``candidates`` (N, T+1, V) bool: the vertices that may touch the table
    (default: every real one; the floor below passes Drake's own active vertices).
    """
    B, T1 = X_WB.shape[:2]
    real, vxz_B, com_B, _ = block_geometry(b)
    X_WB, X_WE = X_WB.double(), X_WE.double()
    R = X_WB[..., :3, :3]
    q_WB = torch.stack([X_WB[..., 0, 3], X_WB[..., 2, 3], torch.atan2(R[..., 0, 2], R[..., 0, 0])], -1).numpy()
    p_tool = (X_WE[..., :3, :3] @ tool_point_E.double()[..., None]).squeeze(-1) + X_WE[..., :3, 3]
    f_tool = (X_WE[..., :3, :3] @ tool_force_E.double()[..., None]).squeeze(-1)
    rep = lambda a: np.broadcast_to(a[:, None], (B, T1) + a.shape[1:])  # noqa: E731
    sol = qp.solve_batch(q_WB, rep(vxz_B), rep(com_B), rep(b["mass"].double().numpy()),
                         rep(b["friction"].double().numpy()), p_tool[..., [0, 2]].numpy(),
                         f_tool[..., [0, 2]].numpy(), vertex_mask=rep(real) if candidates is None else candidates)
    f = np.zeros(sol.f_W_contacts.shape[:-1] + (3,))
    f[..., 0], f[..., 2] = sol.f_W_contacts[..., 0], sol.f_W_contacts[..., 1]
    return f, sol.active, sol.status == int(CqpStatus.SOLVED)


def _to_batch(samples: list[dict]) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.stack([s[k] for s in samples])) for k in samples[0] if not k.startswith("__")}


@torch.no_grad()
def predict_split(model: DeformableRigidModel, data, split: str, opts: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Run ``model``, the Rigid baseline and the CQP over a split; per-window (N, T+1) error arrays
    (step 0 included, NaN where undefined) plus ``shape`` and ``task`` (N,)."""
    from contactkit.datasets.loader import ShardDataset

    threshold = float(opts["contact_threshold"])
    qp = ContactQP(CqpConfig(contact_threshold=threshold))
    rigid = RigidBaseline()
    ds = ShardDataset(data, split, shuffle=False, rank=0, world_size=1)
    out: dict[str, list] = {}
    pending: list[dict] = []

    def put(name, value):
        out.setdefault(name, []).append(np.asarray(value))

    def flush():
        if not pending:
            return
        b = _to_batch(pending)
        pending.clear()
        B, T1 = b["X_WE"].shape[:2]
        pred = model(b)
        X_WE_true, X_WB_true = b["X_WE"].double(), b["X_WB"].double()
        X_WE = commanded_wrist_poses(X_WE_true[:, 0], b["action"])
        X_WB = compose_block_poses(X_WB_true[:, 0], X_WE, pred["delta_q"])
        base = rigid.predict(X_WE_true[:, 0], X_WB_true[:, 0], b["action"])
        put("tool_point_error_mm", 1e3 * (pred["tool_point"] - b["tool_point"]).norm(dim=-1).numpy())
        put("tool_force_error_N", (pred["tool_force"] - b["tool_force"]).norm(dim=-1).numpy())
        put("block_position_error_mm", 1e3 * (X_WB[..., :3, 3] - X_WB_true[..., :3, 3]).norm(dim=-1).numpy())
        put("block_rotation_error_deg", _rotation_deg(X_WB[..., :3, :3], X_WB_true[..., :3, :3]))
        put("rigid_block_position_error_mm",
            1e3 * (base["X_WB"][..., :3, 3] - X_WB_true[..., :3, 3]).norm(dim=-1).numpy())
        put("rigid_block_rotation_error_deg", _rotation_deg(base["X_WB"][..., :3, :3], X_WB_true[..., :3, :3]))

        real, vxz_B, com_B, v_B = block_geometry(b)
        # true table forces, E_i -> W with the realised wrist
        f_true = (b["env_forces"].double().nan_to_num(0.0) @ X_WE_true[..., :3, :3].transpose(-1, -2)).numpy()
        act_true = b["env_active"].numpy() & real[:, None]
        f_cqp, act_cqp, solved = cqp_table_forces(qp, X_WB, X_WE, pred["tool_point"], pred["tool_force"], b)
        vert, net = _force_errors(np.nan_to_num(f_cqp), act_cqp, f_true, act_true)
        put("cqp_table_force_error_N", np.where(solved, vert, np.nan))
        put("cqp_table_net_force_error_N", np.where(solved, net, np.nan))
        put("cqp_solved_share", solved.astype(np.float64))
        if "env_forces" in pred:
            # the head's candidates that the predicted pose puts on the table
            R = X_WB[..., :3, :3]
            v_W_pred = (torch.as_tensor(v_B)[:, None] @ R.transpose(-1, -2) + X_WB[..., None, :3, 3]).numpy()
            act_pred = (v_W_pred[..., 2] - qp.config.table_z <= threshold) & real[:, None]
            f_mlp = (pred["env_forces"].double() @ X_WE[..., :3, :3].transpose(-1, -2)).numpy()
            vert, net = _force_errors(f_mlp, act_pred, f_true, act_true)
            put("mlp_table_force_error_N", vert)
            put("mlp_table_net_force_error_N", net)
        # The floor (5.3.2's quasi-static assumption against Drake's data): the QP on Drake's true pose, true
        # tool force and true active vertices, with p_tool the contact-mesh centroid (what the model learns,
        # as the thesis) or the centre of pressure. Nothing learned enters; a step whose centre of pressure is
        # undefined is left out of the second.
        for name, point in (("floor_cqp", b["tool_point"].double()), ("floor_cqp_cop", b["tool_cop"].double())):
            known = torch.isfinite(point).all(-1).numpy()
            f_fl, act_fl, ok = cqp_table_forces(qp, X_WB_true, X_WE_true, point.nan_to_num(0.0), b["tool_force"],
                                                b, candidates=act_true)
            ok &= known
            vert, net = _force_errors(np.nan_to_num(f_fl), act_fl, f_true, act_true)
            put(f"{name}_table_force_error_N", np.where(ok, vert, np.nan))
            put(f"{name}_table_net_force_error_N", np.where(ok, net, np.nan))
            put(f"{name}_solved_share", ok.astype(np.float64))
        put("shape", b["shape"].numpy())
        put("task", b["task"].numpy())

    for s in ds:
        pending.append(s)
        if len(pending) == int(opts["batch_size"]):
            flush()
    flush()
    if not out:
        raise ContactkitError(f"{getattr(data, 'path', data)}: split {split!r} holds no windows to evaluate")
    return {k: np.concatenate(v) for k, v in out.items()}


def _mean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else None


def metrics_from_predictions(p: Mapping[str, np.ndarray], mean_steps: int = 3) -> dict[str, Any]:
    """Per step 1..T and the mean over steps 1..mean_steps of every :data:`METRIC_KEYS` entry (None: no data
    or not predicted by this model); the same per shape and per primitive under ``groups``."""

    def block(mask: np.ndarray) -> dict[str, Any]:
        T1 = p["tool_point_error_mm"].shape[1]
        rows = []
        for t in range(1, T1):
            rows.append({"step": t, **{k: (_mean(p[k][mask, t]) if k in p else None) for k in METRIC_KEYS}})
        last = min(mean_steps, T1 - 1) + 1
        mean = {k: (_mean(p[k][mask, 1:last]) if k in p else None) for k in METRIC_KEYS}
        return {"windows": int(mask.sum()), "per_step": rows, f"mean_steps_1_{last - 1}": mean}

    n = len(p["shape"])
    result = block(np.ones(n, bool))
    groups = {}
    for name, code in SHAPE_CODES.items():
        groups[f"shape={name}"] = block(p["shape"] == code)
    for name, code in TASK_CODES.items():
        groups[f"task={name}"] = block(p["task"] == code)
    result["groups"] = groups
    return result


def plot_metrics(metrics: Mapping[str, Any], path: Path) -> Path:
    """One figure of the errors by horizon step: tool point, tool force, block position and rotation (with the
    Rigid baseline), table force (CQP and, when predicted, the MLP head)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("tool contact point (mm)", [("tool_point_error_mm", "model")]),
              ("tool force (N)", [("tool_force_error_N", "model")]),
              ("block position (mm)", [("block_position_error_mm", "model"), ("rigid_block_position_error_mm", "rigid")]),
              ("block rotation (deg)", [("block_rotation_error_deg", "model"), ("rigid_block_rotation_error_deg", "rigid")]),
              ("table force per vertex (N)", [("cqp_table_force_error_N", "CQP"), ("mlp_table_force_error_N", "MLP")])]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.2))
    for ax, (title, lines) in zip(axes, panels):
        for key, label in lines:
            xs = [r["step"] for r in metrics["per_step"] if r.get(key) is not None]
            ys = [r[key] for r in metrics["per_step"] if r.get(key) is not None]
            if xs:
                ax.plot(xs, ys, marker="o", label=label)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("horizon step")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def evaluate(model, data, out_dir: Path, opts: Mapping[str, Any]) -> dict:
    """The family's evaluation (see the module docstring); ``opts['eval_overrides']`` over
    :data:`EVAL_DEFAULTS` (and the checkpoint config's ``eval`` section)."""
    ckpt_eval = dict(((opts.get("checkpoint") or {}).get("config") or {}).get("eval") or {})
    settings = {**EVAL_DEFAULTS, **ckpt_eval, **dict(opts.get("eval_overrides") or {})}
    unknown = sorted(set(settings) - set(EVAL_DEFAULTS))
    if unknown:
        raise ContactkitError(f"eval.{unknown[0]}: not a deformable_rigid eval setting; known: "
                              f"{', '.join(EVAL_DEFAULTS)}")
    split = opts.get("split", "test")
    preds = predict_split(model, data, split, settings)
    metrics = metrics_from_predictions(preds, int(settings["mean_steps"]))
    plot_metrics(metrics, Path(out_dir) / "deformable_rigid.png")
    metrics["env"] = model.cfg.env
    metrics["eval"] = {k: settings[k] for k in EVAL_DEFAULTS}
    metrics["plots"] = ["deformable_rigid.png"]
    return metrics


TRAIN_FAMILY = register_family(Family(
    name=FAMILY, version=VERSION, build=build, evaluate=evaluate, load_model=load_model,
    doc="Deformable tool on a rigid block (thesis ch. V): learned motion and tool contact, relaxed CQP."))
