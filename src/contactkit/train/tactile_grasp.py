"""Training and evaluation of the ``tactile_displacement`` and ``tactile_wrench`` families (thesis 6.3.1).

Both are :class:`contactkit.models.tactile.TactileGraspCNN` on the ``tactile_grasp`` kind (both sensors'
images, references and grasp-start frames), with ``model.target`` ``delta`` (δ_t, trained on the samples that have it) or
``wrench`` (w_t, every sample); loss :func:`~contactkit.models.tactile.grasp_loss`.

**The contact flag** (wrench only): ``b_t = ‖w_t‖_Σ > ε`` on the predicted wrench, with Σ = diag(s²) and ε
chosen on the validation split at the end of every validation epoch (so the kept checkpoint holds the ones
chosen with its weights): s is the per-component std of the predicted wrench over the val frames without
contact (the model's noise when nothing touches; floored at 1 % of the label std), or the label std where
val has fewer than two such frames; ε is the threshold on ``‖w‖_Σ`` that classifies the val frames' contact
labels best (the midpoint between neighbouring sorted norms). Without a val split they stay at s = the label
std, ε = 1 (``flag_chosen`` false in the metrics).

Evaluation on a split (docs/tactile.md, "Tactile models"), overall and per object: per component group
(δ: ``rot`` rad, ``trans`` m; w: ``force`` N, ``torque`` N·m) the RMS error over the group's components, the
split's label std (RMS over the components of each component's std) and their ratio, beside the same for the
train-mean prediction (the trivial baseline, from stats.json); the mean |error| per component; and, for the
wrench, the contact flag's accuracy against the labels (with Σ, ε).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from contactkit.datasets.tactile_common import OBJECT_CODES
from contactkit.errors import ContactkitError
from contactkit.models.tactile import (GRASP_INPUTS, TARGETS, TactileGraspCNN, TactileGraspConfig, grasp_inputs,
                                      grasp_loss)
from contactkit.train.lit import LossTermsModule
from contactkit.train.registry import Family, register_family
from contactkit.train.tactile_depth import _settings, batches, optim_args

VERSION = "1"
EVAL_DEFAULTS = {"batch_size": 64}
GROUPS = {"delta": (("rot", slice(0, 3), "rad"), ("trans", slice(3, 6), "m")),
          "wrench": (("force", slice(0, 3), "N"), ("torque", slice(3, 6), "N*m"))}
IMAGES = GRASP_INPUTS  # what a model with start=true reads (grasp_inputs(cfg) in general)


def model_config_from(cfg: Mapping[str, Any], family: str) -> TactileGraspConfig:
    out = TactileGraspConfig.from_mapping({k: v for k, v in dict(cfg).items() if k != "family"})
    if TARGETS[out.target] != family:
        raise ContactkitError(f"model.target={out.target} is family {TARGETS[out.target]}, not {family} "
                              f"(use model={TARGETS[out.target]})")
    return out


def choose_contact_flag(w_pred: np.ndarray, contact: np.ndarray, label_std: np.ndarray) -> tuple[np.ndarray, float]:
    """(s (6,), ε) of ``b = ‖w / s‖ > ε`` from predicted wrenches (N, 6) and contact labels (N,) (see the
    module docstring)."""
    free = w_pred[~contact]
    floor = 0.01 * np.maximum(label_std, 1e-12)
    s = np.maximum(free.std(0), floor) if len(free) >= 2 else np.maximum(label_std, floor)
    norm = np.linalg.norm(w_pred / s, axis=-1)
    if contact.all():
        return s, float(0.5 * norm.min())
    if not contact.any():
        return s, float(2.0 * norm.max() + 1.0)
    cand = np.sort(norm)
    cand = np.concatenate([[cand[0] - 1.0], (cand[1:] + cand[:-1]) / 2, [cand[-1] + 1.0]])
    acc = [(np.mean((norm > e) == contact), -abs(e)) for e in cand]
    return s, float(cand[int(max(range(len(cand)), key=lambda i: acc[i]))])


class TactileGraspModule(LossTermsModule):
    """:func:`~contactkit.models.tactile.grasp_loss` on the ``tactile_grasp`` kind; chooses the contact flag
    on val (wrench)."""

    def __init__(self, model_cfg: TactileGraspConfig, stats: Mapping[str, Any] | None, lr: float = 1e-3,
                 weight_decay: float = 0.0, schedule: str = "none", optimizer: str = "adam"):
        super().__init__(lr, weight_decay, schedule, optimizer)
        self.model = TactileGraspCNN(model_cfg)
        if stats:
            self.model.set_normalization(stats)
        self._val: list[tuple[np.ndarray, np.ndarray]] = []

    def model_config_dict(self) -> dict:
        return self.model.cfg.to_dict()

    def loss_terms(self, batch):
        return grasp_loss(self.model, batch)

    def batch_size(self, batch) -> int:
        return batch["image_left"].shape[0]

    def validation_step(self, batch, batch_idx):
        super().validation_step(batch, batch_idx)
        if self.model.cfg.target == "wrench":
            with torch.no_grad():
                w = self.model(*(batch[k] for k in grasp_inputs(self.model.cfg)))
            self._val.append((w.cpu().numpy(), batch["contact"].bool().cpu().numpy()))

    def on_validation_epoch_end(self) -> None:
        if self.model.cfg.target == "wrench" and self._val and not self.trainer.sanity_checking:
            w = np.concatenate([v[0] for v in self._val])
            c = np.concatenate([v[1] for v in self._val])
            s, eps = choose_contact_flag(w, c, self.model.target_std.cpu().numpy())
            self.model.set_contact_flag(torch.as_tensor(s, device=self.device), eps)
        self._val = []


def _builder(family: str):
    def build(cfg: Mapping[str, Any], data) -> TactileGraspModule:
        return TactileGraspModule(model_config_from(cfg["model"], family), data.stats.get("fields", data.stats),
                                  **optim_args(cfg))

    return build


def load_model(model_cfg: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor],
               stats: Mapping[str, Any]) -> TactileGraspCNN:
    model = TactileGraspCNN(TactileGraspConfig.from_mapping(model_cfg))
    model.load_state_dict(state_dict)
    return model.eval()


# --------------------------------------------------------------------------- evaluation


def _group_block(pred: np.ndarray, label: np.ndarray, train_mean: np.ndarray, target: str) -> dict[str, Any]:
    out: dict[str, Any] = {"samples": int(len(label))}
    if not len(label):
        return out
    err = pred - label
    for name, sl, unit in GROUPS[target]:
        rmse = float(np.sqrt((err[:, sl] ** 2).mean()))
        std = float(np.sqrt(label[:, sl].var(0).mean()))
        base = float(np.sqrt(((train_mean[sl] - label[:, sl]) ** 2).mean()))
        out[name] = {"unit": unit, "rmse": rmse, "label_std": std, "ratio_to_std": rmse / std if std > 0 else None,
                     "baseline_rmse": base, "ratio_to_baseline": rmse / base if base > 0 else None,
                     "mae_per_component": np.abs(err[:, sl]).mean(0).tolist()}
    return out


@torch.no_grad()
def evaluate(model: TactileGraspCNN, data, out_dir: Path, opts: Mapping[str, Any]) -> dict:
    """The family's evaluation (see the module docstring)."""
    target = model.cfg.target
    settings = _settings(opts, EVAL_DEFAULTS, TARGETS[target])
    split = opts.get("split", "test")
    model = model.eval()
    preds, labels, has, contact, flags, objects = [], [], [], [], [], []
    for b in batches(data, split, int(settings["batch_size"])):
        w = model(*(b[k] for k in grasp_inputs(model.cfg)))
        preds.append(w.numpy())
        labels.append(b[target].numpy())
        has.append(b["has_delta"].numpy() if target == "delta" else np.ones(len(w), bool))
        contact.append(b["contact"].numpy())
        flags.append(model.contact(w).numpy())
        objects.append(b["object"].numpy())
    if not preds:
        raise ContactkitError(f"{getattr(data, 'path', data)}: split {split!r} holds no samples to evaluate")
    pred, label, keep = np.concatenate(preds), np.concatenate(labels), np.concatenate(has)
    keep &= np.isfinite(label).all(-1)
    contact, flag, obj = np.concatenate(contact), np.concatenate(flags), np.concatenate(objects)
    stats = getattr(data, "stats", None) or {}
    entry = (stats.get("fields") or stats).get(target) or {}
    train_mean = np.asarray(entry.get("mean") or model.target_mean.numpy(), np.float64)

    def block(sel: np.ndarray) -> dict[str, Any]:
        out = _group_block(pred[sel & keep], label[sel & keep], train_mean, target)
        if target == "wrench":
            out["contact_flag_accuracy"] = float((flag[sel] == contact[sel]).mean()) if sel.any() else None
            out["contact_frames"] = int(contact[sel].sum())
        return out

    metrics = block(np.ones(len(pred), bool))
    metrics["groups"] = {f"object={n}": block(obj == c) for n, c in OBJECT_CODES.items() if (obj == c).any()}
    metrics["target"] = target
    if target == "wrench":
        metrics["contact_flag"] = {"scale": model.flag_scale.tolist(), "eps": float(model.flag_eps),
                                   "chosen_on_val": bool(model.flag_chosen)}
    metrics["eval"] = {k: settings[k] for k in EVAL_DEFAULTS}
    if keep.any():
        plot_errors(pred[keep], label[keep], target, Path(out_dir) / f"{TARGETS[target]}.png")
        metrics["plots"] = [f"{TARGETS[target]}.png"]
    return metrics


def plot_errors(pred: np.ndarray, label: np.ndarray, target: str, path: Path) -> Path:
    """Predicted against labelled value, one panel per component."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = {"delta": ("ωx", "ωy", "ωz", "vx", "vy", "vz"), "wrench": ("fx", "fy", "fz", "τx", "τy", "τz")}[target]
    fig, axes = plt.subplots(1, 6, figsize=(14, 2.6))
    for i, ax in enumerate(axes):
        ax.scatter(label[:, i], pred[:, i], s=4)
        lo, hi = float(min(label[:, i].min(), pred[:, i].min())), float(max(label[:, i].max(), pred[:, i].max()))
        ax.plot([lo, hi], [lo, hi], lw=0.8, color="k")
        ax.set_title(names[i], fontsize=9)
        ax.set_xlabel("label", fontsize=8)
    axes[0].set_ylabel("predicted", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


DISPLACEMENT_FAMILY = register_family(Family(
    name="tactile_displacement", version=VERSION, build=_builder("tactile_displacement"), evaluate=evaluate,
    load_model=load_model, doc="Both tactile images + references -> in-hand displacement δ_t (thesis 6.3.1)."))
WRENCH_FAMILY = register_family(Family(
    name="tactile_wrench", version=VERSION, build=_builder("tactile_wrench"), evaluate=evaluate,
    load_model=load_model, doc="Both tactile images + references -> grasp wrench w_t, contact flag b_t (6.3.1)."))
