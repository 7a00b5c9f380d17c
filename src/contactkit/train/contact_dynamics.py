"""Training and evaluation of the ``contact_dynamics`` family (thesis ch. III).

The network is :class:`contactkit.models.contact_dynamics.ContactDynamicsModel`;
this module wraps it in a LightningModule (loss Eq. 3.2), registers the family
and implements its evaluation: per horizon step, balanced binary contact
accuracy, contact-line error in mm measured in the world after the model's
*own* propagated ``X_WE`` (so a variant without action offsets pays for the
poses it gets wrong), and force / torque errors; as JSON and a plot like
Fig. 3.3.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from contactkit.models.contact_dynamics import (ContactDynamicsConfig, ContactDynamicsModel,
                                                contact_dynamics_loss, encoder_inputs, line_distance,
                                                line_to_world, propagate_poses)
from contactkit.errors import ContactkitError
from contactkit.train.lit import LossTermsModule
from contactkit.train.registry import Family, register_family

FAMILY = "contact_dynamics"
VERSION = "1"


def model_config_from(cfg: Mapping[str, Any]) -> ContactDynamicsConfig:
    """The typed model config from the ``model`` section of a training config."""
    names = {f.name for f in dataclasses.fields(ContactDynamicsConfig)}
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in dict(cfg).items() if k in names}
    return ContactDynamicsConfig(**kwargs)


class ContactDynamicsModule(LossTermsModule):
    """Eq. 3.2 on windows of the ``contact_dynamics`` dataset kind."""

    def __init__(self, model_cfg: ContactDynamicsConfig, stats: Mapping[str, Any] | None,
                 lr: float = 1e-3, weight_decay: float = 0.0, schedule: str = "none", optimizer: str = "adam"):
        super().__init__(lr, weight_decay, schedule, optimizer)
        self.model = ContactDynamicsModel(model_cfg)
        if stats:
            # stats.json keeps per-field statistics under "fields"
            self.model.set_normalization(stats.get("fields", stats))

    def model_config_dict(self) -> dict:
        return self.model.cfg.to_dict()

    def loss_terms(self, batch):
        return contact_dynamics_loss(self.model, batch)

    def batch_size(self, batch) -> int:
        return batch["points"].shape[0]


def contact_line_stats(data_dir, split: str = "train") -> dict[str, list[float]]:
    """Per-coordinate mean/std of contact-line endpoints over in-contact steps only, by a pass over the
    split (``data_dir``: a dataset directory or its handle).

    ``stats.json`` averages the line over every step, and out of contact the
    line is stored as zeros, so its mean and std mix two populations; the
    line head is normalised with the in-contact statistics instead. Datasets packed since ``stats.json``
    has a ``masked`` section carry these numbers (:func:`in_contact_line_stats`), computed at pack time
    the same way; this pass is for datasets packed before.
    """
    from contactkit.datasets.loader import ShardDataset

    total, sq, n = np.zeros(3), np.zeros(3), 0
    for s in ShardDataset(data_dir, split, fields=["line", "contact"], rank=0, world_size=1):
        pts = s["line"][s["contact"]].reshape(-1, 3).astype(np.float64)
        total += pts.sum(0)
        sq += (pts ** 2).sum(0)
        n += len(pts)
    if n < 2:
        return {}
    mean = total / n
    std = np.sqrt(np.maximum(sq / n - mean ** 2, 0.0))
    return {"mean": mean.tolist(), "std": std.tolist()}


def in_contact_line_stats(data) -> dict[str, list[float]]:
    """The in-contact line mean/std of a dataset handle: its ``stats.json``'s (``masked.line``, written at
    pack time), else one pass over the train split (a dataset packed before), said in one log line."""
    packed = (data.stats.get("masked") or {}).get("line")
    if packed is not None and packed.get("mask") == "contact":
        return {"mean": packed["mean"], "std": packed["std"]} if packed.get("mean") is not None else {}
    print(f"[contactkit] data={data.path}: stats.json has no in-contact line statistics (packed before they "
          "were); computing them from the train split (re-pack the dataset to skip this pass)")
    return contact_line_stats(data)


def build(cfg: Mapping[str, Any], data) -> ContactDynamicsModule:
    """The LightningModule of a training config on ``data``, the fit's dataset handle
    (:func:`contactkit.datasets.handle.open_dataset`): its stats normalise the model."""
    optim = dict(cfg.get("optim") or {})
    stats = data.stats
    fields = dict(stats.get("fields", stats))
    line = in_contact_line_stats(data)
    if line:
        fields["line"] = {**fields.get("line", {}), **line}
    return ContactDynamicsModule(model_config_from(cfg["model"]), fields,
                                 lr=float(optim.get("lr", 1e-3)),
                                 weight_decay=float(optim.get("weight_decay", 0.0)),
                                 schedule=str(optim.get("schedule", "none")),
                                 optimizer=str(optim.get("optimizer") or "adam"))


def load_model(model_cfg: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor],
               stats: Mapping[str, Any]) -> ContactDynamicsModel:
    model = ContactDynamicsModel(ContactDynamicsConfig.from_dict(model_cfg))
    model.load_state_dict(state_dict)
    return model.eval()


# --------------------------------------------------------------------------- evaluation


def balanced_accuracy(pred: np.ndarray, true: np.ndarray) -> float:
    """Mean of the true-positive and true-negative rates (a class absent counts as 1)."""
    pred, true = np.asarray(pred, bool), np.asarray(true, bool)
    rates = []
    for cls in (True, False):
        m = true == cls
        rates.append(float((pred[m] == cls).mean()) if m.any() else 1.0)
    return float(np.mean(rates))


@torch.no_grad()
def predict_split(model, data_dir: Path, split: str, batch_size: int = 64,
                  episodes: set[str] | None = None) -> dict[str, np.ndarray]:
    """Run ``model`` (learned, or anything with the rollout interface) over a split.

    episodes: only windows of these episode ids (None: all).

    Returns per-window arrays: predicted/true contact (N,T+1), world-frame line
    error (N,T+1) metres, force / torque error (N,T+1), true contact; for a model
    with tool keypoints and shards with the scan clearance, ``clearance_err``
    (N,T+1) metres, the lowest keypoint's height over the carried plane minus the
    labelled clearance (NaN where the label says contact or has none).
    """
    from contactkit.datasets.loader import ShardDataset

    # The whole split in this process, even inside a DDP job (rank 0 evaluates).
    ds = ShardDataset(data_dir, split, shuffle=False, rank=0, world_size=1)
    out: dict[str, list] = {k: [] for k in ("contact_pred", "contact_true", "line_err", "force_err",
                                            "torque_err", "line_err_E")}
    batch: list[dict] = []

    def flush():
        if not batch:
            return
        keys = ("points", "wrench_hist", "action", "contact", "line", "line_W", "wrench", "X_WE",
                "prev_wrench", "prev_action")
        b = {k: torch.as_tensor(np.stack([s[k] for s in batch])) for k in keys if k in batch[0]}
        # encode + unroll: the planning interface, which the rigid baseline has too
        if isinstance(model, ContactDynamicsModel):
            if model.cfg.prev_step and model.cfg.uses_wrench and "prev_wrench" not in b:
                raise ContactkitError(f"{data_dir}: the model reads the previous step (prev_step), and these "
                                      "shards have no prev_wrench field (kind version < 3); rebuild the samples")
            state = model.encode(b["points"][:, 0], **encoder_inputs(model.cfg, b, 0))
        else:
            state = model.encode(b["points"][:, 0], b["wrench_hist"][:, 0])
        pred = model.unroll(state, b["action"], b["X_WE"][:, 0])
        X_pred = pred.get("X_WE")
        if X_pred is None:
            X_pred = propagate_poses(b["X_WE"][:, 0], b["action"], None)
        line_W_pred = line_to_world(X_pred, pred["line"].to(X_pred.dtype))
        out["line_err"].append(line_distance(line_W_pred, b["line_W"].to(X_pred.dtype)).numpy())
        out["line_err_E"].append(line_distance(pred["line"], b["line"]).numpy())
        out["contact_pred"].append((pred["contact_prob"] > 0.5).numpy())
        out["contact_true"].append(b["contact"].numpy().astype(bool))
        if getattr(getattr(model, "cfg", None), "tool_keypoints", 0) and "clearance" in batch[0]:
            label = np.stack([s["clearance"] for s in batch]).astype(np.float64)
            err = model.clearance(pred["z"]).amin(-1).double().numpy() - label
            out.setdefault("clearance_err", []).append(np.where(b["contact"].numpy(), np.nan, err))
        if "wrench" in pred:
            d = (pred["wrench"] - b["wrench"]).numpy()
            out["force_err"].append(np.linalg.norm(d[..., :3], axis=-1))
            out["torque_err"].append(np.linalg.norm(d[..., 3:], axis=-1))
        batch.clear()

    for s in ds:
        if episodes is not None and s["__key__"].split("__")[0] not in episodes:
            continue
        batch.append(s)
        if len(batch) == batch_size:
            flush()
    flush()
    if not out["contact_true"]:
        raise ContactkitError(f"{data_dir}: split {split!r} holds no windows to evaluate")
    return {k: np.concatenate(v) for k, v in out.items() if v}


def metrics_from_predictions(p: dict[str, np.ndarray]) -> dict[str, Any]:
    """Per horizon step: balanced accuracy, line error (mm, W, in-contact windows), F/T errors."""
    T1 = p["contact_true"].shape[1]
    steps = []
    for t in range(T1):
        c = p["contact_true"][:, t]
        row = {"step": t,
               "balanced_accuracy": balanced_accuracy(p["contact_pred"][:, t], c),
               "accuracy": float((p["contact_pred"][:, t] == c).mean()),
               "contact_rate": float(c.mean()),
               "line_error_mm": float(p["line_err"][c, t].mean() * 1e3) if c.any() else None,
               "line_error_E_mm": float(p["line_err_E"][c, t].mean() * 1e3) if c.any() else None}
        if t > 0:
            # Transitions are what a dynamics model is for: accuracy on the windows whose
            # contact at t differs from t = 0, split into making and breaking contact.
            c0 = p["contact_true"][:, 0]
            right = p["contact_pred"][:, t] == c
            for name, m in (("make", ~c0 & c), ("break", c0 & ~c)):
                row[f"{name}_windows"] = int(m.sum())
                row[f"{name}_accuracy"] = float(right[m].mean()) if m.any() else None
        if "clearance_err" in p:
            e = p["clearance_err"][:, t]
            e = e[np.isfinite(e)]
            # out of contact: the keypoints' gap to the table against the scan's (median, and its spread)
            row["clearance_bias_mm"] = float(np.median(e) * 1e3) if len(e) else None
            row["clearance_mad_mm"] = float(np.median(np.abs(e - np.median(e))) * 1e3) if len(e) else None
        if "force_err" in p:
            row["force_error_N"] = float(p["force_err"][:, t].mean())
            row["torque_error_Nm"] = float(p["torque_err"][:, t].mean())
        steps.append(row)
    return {"windows": int(p["contact_true"].shape[0]), "per_step": steps}


def plot_metrics(results: dict[str, dict], path: Path) -> Path:
    """Fig. 3.3-style plot: one panel per metric, one line per model, x = horizon step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("balanced_accuracy", "balanced contact accuracy"), ("line_error_mm", "line error (mm, W)"),
              ("force_error_N", "force error (N)"), ("torque_error_Nm", "torque error (N·m)")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.2))
    for ax, (key, title) in zip(axes, panels):
        for name, m in results.items():
            xs = [r["step"] for r in m["per_step"] if r.get(key) is not None]
            ys = [r[key] for r in m["per_step"] if r.get(key) is not None]
            if xs:
                ax.plot(xs, ys, marker="o", label=name)
        ax.set_title(title)
        ax.set_xlabel("horizon step")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def evaluate(model, data_dir: Path, out_dir: Path, opts: Mapping[str, Any]) -> dict:
    split = opts.get("split", "test")
    preds = predict_split(model, data_dir, split)
    metrics = metrics_from_predictions(preds)
    variant = getattr(getattr(model, "cfg", None), "variant", "model")
    plot_metrics({variant: metrics}, Path(out_dir) / "contact_dynamics.png")
    metrics["variant"] = variant
    metrics["plots"] = ["contact_dynamics.png"]
    return metrics


TRAIN_FAMILY = register_family(Family(name=FAMILY, version=VERSION, build=build,
                                      evaluate=evaluate, load_model=load_model,
                                      doc="Contact-feature dynamics (thesis ch. III) with MPPI contact servoing."))
