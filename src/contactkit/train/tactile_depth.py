"""Training and evaluation of the ``tactile_depth`` family (thesis 6.3.1): the depth U-Net.

The network is :class:`contactkit.models.tactile.TactileDepthUNet`; this module wraps it in a
LightningModule (loss :func:`~contactkit.models.tactile.depth_loss`: L1 in mm on all pixels plus a weight on
the contact pixels) and evaluates it on a split of the ``tactile_depth`` kind (docs/tactile.md, "Tactile
models"):

- ``mae_contact_mm``: the mean |depth error| over the label's contact pixels, beside ``baseline_mae_contact_mm``,
  the same for the train-mean depth map (the per-pixel mean of the train split's labels) and their ratio;
- ``mae_all_mm`` over every pixel;
- ``mask_iou``: the contact mask of the prediction (depth > ``model.cloud_threshold_m``) against the label's,
  pooled over the split (intersection over union of all pixels), and ``mask_iou_per_frame`` (mean);
- ``cloud_points``: mean points per frame in the de-projected tactile cloud, and ``cloud_error_mm``: the mean
  distance of each predicted point to the label's cloud point at the same pixel (pixels in both masks);

overall and per object; ``metrics.json`` (:func:`contactkit.train.fit.evaluate`) and one PNG (a frame's
image, label and prediction).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import torch

from contactkit.datasets.tactile_common import OBJECT_CODES
from contactkit.errors import ContactkitError
from contactkit.models.tactile import DEPTH_UNIT, TactileDepthConfig, TactileDepthUNet, deproject, depth_loss
from contactkit.train.lit import LossTermsModule
from contactkit.train.registry import Family, register_family

FAMILY = "tactile_depth"
VERSION = "1"

EVAL_DEFAULTS = {"batch_size": 32}


def model_config_from(cfg: Mapping[str, Any]) -> TactileDepthConfig:
    return TactileDepthConfig.from_mapping({k: v for k, v in dict(cfg).items() if k != "family"})


class TactileDepthModule(LossTermsModule):
    """:func:`~contactkit.models.tactile.depth_loss` on samples of the ``tactile_depth`` kind."""

    def __init__(self, model_cfg: TactileDepthConfig, lr: float = 1e-3, weight_decay: float = 0.0,
                 schedule: str = "none", optimizer: str = "adam"):
        super().__init__(lr, weight_decay, schedule, optimizer)
        self.model = TactileDepthUNet(model_cfg)

    def model_config_dict(self) -> dict:
        return self.model.cfg.to_dict()

    def loss_terms(self, batch):
        return depth_loss(self.model, batch)

    def batch_size(self, batch) -> int:
        return batch["image"].shape[0]


def optim_args(cfg: Mapping[str, Any]) -> dict[str, Any]:
    optim = dict(cfg.get("optim") or {})
    return {"lr": float(optim.get("lr", 1e-3)), "weight_decay": float(optim.get("weight_decay", 0.0)),
            "schedule": str(optim.get("schedule", "none")), "optimizer": str(optim.get("optimizer") or "adam")}


def build(cfg: Mapping[str, Any], data) -> TactileDepthModule:
    return TactileDepthModule(model_config_from(cfg["model"]), **optim_args(cfg))


def load_model(model_cfg: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor],
               stats: Mapping[str, Any]) -> TactileDepthUNet:
    model = TactileDepthUNet(TactileDepthConfig.from_mapping(model_cfg))
    model.load_state_dict(state_dict)
    return model.eval()


# --------------------------------------------------------------------------- evaluation


def batches(data, split: str, batch_size: int, fields=None) -> Iterator[dict[str, torch.Tensor]]:
    """The split's samples in order, as batches of tensors (``__key__`` dropped)."""
    from contactkit.datasets.loader import ShardDataset

    pending: list[dict] = []
    for s in ShardDataset(data, split, shuffle=False, rank=0, world_size=1, fields=fields):
        pending.append(s)
        if len(pending) == batch_size:
            yield {k: torch.as_tensor(np.stack([p[k] for p in pending])) for k in pending[0] if not k.startswith("__")}
            pending = []
    if pending:
        yield {k: torch.as_tensor(np.stack([p[k] for p in pending])) for k in pending[0] if not k.startswith("__")}


def train_mean_depth(data, batch_size: int = 64) -> np.ndarray:
    """The per-pixel mean depth map (H, W) of the train split's labels, m (the trivial baseline)."""
    total, n = None, 0
    for b in batches(data, "train", batch_size, fields=["depth"]):
        d = b["depth"].double().sum(0)
        total = d if total is None else total + d
        n += len(b["depth"])
    if not n:
        raise ContactkitError(f"{getattr(data, 'path', data)}: the train split is empty (no baseline depth map)")
    return (total / n).numpy()


def _settings(opts: Mapping[str, Any], defaults: Mapping[str, Any], family: str) -> dict[str, Any]:
    ckpt_eval = dict(((opts.get("checkpoint") or {}).get("config") or {}).get("eval") or {})
    settings = {**defaults, **ckpt_eval, **dict(opts.get("eval_overrides") or {})}
    unknown = sorted(set(settings) - set(defaults))
    if unknown:
        raise ContactkitError(f"eval.{unknown[0]}: not a {family} eval setting; known: {', '.join(defaults)}")
    return settings


@torch.no_grad()
def evaluate(model: TactileDepthUNet, data, out_dir: Path, opts: Mapping[str, Any]) -> dict:
    """The family's evaluation (see the module docstring)."""
    settings = _settings(opts, EVAL_DEFAULTS, FAMILY)
    split = opts.get("split", "test")
    model = model.eval()
    threshold = float(model.cfg.cloud_threshold_m)
    base = torch.as_tensor(train_mean_depth(data, int(settings["batch_size"])))
    acc: dict[str, list] = {k: [] for k in ("err", "base_err", "n_contact", "abs_all", "inter", "union",
                                            "cloud_points", "cloud_err", "object")}
    example = None
    for b in batches(data, split, int(settings["batch_size"])):
        pred = model(b["image"], b["reference"]).double()
        label, mask = b["depth"].double(), b["mask"].bool()
        if base.shape != label.shape[1:]:
            raise ContactkitError(f"split {split!r} holds depth maps of {list(label.shape[1:])}, train "
                                  f"{list(base.shape)}")
        err, base_err = (pred - label).abs(), (base[None] - label).abs()
        pmask = pred > threshold
        acc["err"].append((err * mask).sum((1, 2)).numpy())
        acc["base_err"].append((base_err * mask).sum((1, 2)).numpy())
        acc["n_contact"].append(mask.sum((1, 2)).numpy())
        acc["abs_all"].append(err.mean((1, 2)).numpy())
        acc["inter"].append((pmask & mask).sum((1, 2)).numpy())
        acc["union"].append((pmask | mask).sum((1, 2)).numpy())
        clouds = deproject(pred, b["X_PG"], b["gel_size_m"], b["image_axes_G"], threshold)
        truth = deproject(label, b["X_PG"], b["gel_size_m"], b["image_axes_G"], -1.0)  # every pixel
        acc["cloud_points"].append(np.array([len(c) for c in clouds]))
        for i, c in enumerate(clouds):
            both = (pmask[i] & mask[i])[pmask[i]]
            t = truth[i].reshape(label.shape[1], label.shape[2], 3)[pmask[i]]
            acc["cloud_err"].append(float((c[both] - t[both]).norm(dim=-1).mean()) if both.any() else np.nan)
        acc["object"].append(b["object"].numpy())
        if example is None and mask.any():
            i = int(mask.sum((1, 2)).argmax())
            example = (b["image"][i].numpy(), label[i].numpy(), pred[i].numpy())
    if not acc["object"]:
        raise ContactkitError(f"{getattr(data, 'path', data)}: split {split!r} holds no samples to evaluate")
    a = {k: np.concatenate(v) if k != "cloud_err" else np.asarray(v) for k, v in acc.items()}

    def block(sel: np.ndarray) -> dict[str, Any]:
        n = a["n_contact"][sel].sum()
        mae = float(a["err"][sel].sum() / n / DEPTH_UNIT) if n else None
        base_mae = float(a["base_err"][sel].sum() / n / DEPTH_UNIT) if n else None
        union = a["union"][sel]
        per_frame = a["inter"][sel][union > 0] / union[union > 0]
        cloud_err = a["cloud_err"][sel]
        cloud_err = cloud_err[np.isfinite(cloud_err)]
        return {"frames": int(sel.sum()), "contact_pixels": int(n),
                "mae_contact_mm": mae, "baseline_mae_contact_mm": base_mae,
                "mae_contact_ratio": (mae / base_mae) if mae is not None and base_mae else None,
                "mae_all_mm": float(a["abs_all"][sel].mean() / DEPTH_UNIT),
                "mask_iou": float(a["inter"][sel].sum() / union.sum()) if union.sum() else None,
                "mask_iou_per_frame": float(per_frame.mean()) if len(per_frame) else None,
                "cloud_points": float(a["cloud_points"][sel].mean()),
                "cloud_error_mm": float(cloud_err.mean() * 1e3) if len(cloud_err) else None}

    metrics = block(np.ones(len(a["object"]), bool))
    metrics["groups"] = {f"object={name}": block(a["object"] == c) for name, c in OBJECT_CODES.items()
                         if (a["object"] == c).any()}
    metrics["cloud_threshold_m"] = threshold
    metrics["eval"] = {k: settings[k] for k in EVAL_DEFAULTS}
    if example is not None:
        plot_example(*example, Path(out_dir) / "tactile_depth.png")
        metrics["plots"] = ["tactile_depth.png"]
    return metrics


def plot_example(image: np.ndarray, label: np.ndarray, pred: np.ndarray, path: Path) -> Path:
    """The frame with the most contact pixels: its image, the label depth and the predicted depth (mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    top = max(float(label.max()), float(pred.max()), 1e-6) * 1e3
    fig, axes = plt.subplots(1, 3, figsize=(9, 2.8))
    axes[0].imshow(image)
    axes[0].set_title("tactile image", fontsize=9)
    for ax, d, title in ((axes[1], label, "label depth (mm)"), (axes[2], pred, "predicted depth (mm)")):
        im = ax.imshow(d * 1e3, vmin=0, vmax=top, cmap="viridis")
        ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=axes[1:].tolist(), shrink=0.8)
    for ax in axes:
        ax.axis("off")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


TRAIN_FAMILY = register_family(Family(
    name=FAMILY, version=VERSION, build=build, evaluate=evaluate, load_model=load_model,
    doc="Tactile image + reference -> depth, the tactile cloud P^T (thesis 6.3.1)."))
