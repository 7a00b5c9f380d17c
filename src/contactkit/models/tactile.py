"""The object-agnostic tactile models of TacGraph (thesis 6.3.1): three small CNNs on GelSight images.

- :class:`TactileDepthUNet` (family ``tactile_depth``): one sensor's image and its reference image (frame 0,
  no contact) -> the depth image D (H, W), m along −z_G; thresholding and de-projecting D with the sensor
  calibration (:func:`deproject`) gives the tactile cloud P^T.
- :class:`TactileGraspCNN` with ``target="delta"`` (family ``tactile_displacement``): both sensors' images and
  references -> δ_t as ``[ω, v]`` (axis-angle rad, translation m) in the grasp frame P.
- :class:`TactileGraspCNN` with ``target="wrench"`` (family ``tactile_wrench``): the same input -> the grasp
  wrench w_t ``[f, τ]`` (N, N·m) in P, and the contact flag ``b_t = ‖w_t‖_Σ > ε`` (Σ diagonal, ``flag_scale``
  its square root, and ε ``flag_eps``: buffers chosen on the validation split by the training side, so the
  checkpoint and the export carry them).

The thesis gives no sizes; ours are in docs/tactile.md, "Tactile models". Inputs are uint8 RGB images
(B, H, W, 3) of the size the model was built for (``image_size``, [W, H]); the network reads each sensor as
six channels, the image and its difference from the reference, both scaled by 1/255. Outputs are SI;
normalisation (the dataset's label mean and std, ``set_normalization``) lives inside the module. No batch
norm: predictions do not depend on the batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import SchemaError
from contactkit.models.tactile_inputs import GRASP_INPUTS, grasp_inputs

__all__ = ["TactileDepthConfig", "TactileDepthUNet", "TactileGraspConfig", "TactileGraspCNN", "TARGETS",
           "sensor_channels", "depth_loss", "grasp_loss", "deproject", "pixel_points_G", "GRASP_INPUTS",
           "grasp_inputs"]

TARGETS = {"delta": "tactile_displacement", "wrench": "tactile_wrench"}
"""TactileGraspCNN.target -> the family it serves."""
DEPTH_UNIT = 1e-3
"""The depth network's output unit (mm): depths of 0–1.5 mm are O(1) numbers to it."""


def _positive_ints(owner: str, name: str, value: Any, allow_empty: bool = False) -> tuple[int, ...]:
    if isinstance(value, (int, str)) or not all(isinstance(w, int) and not isinstance(w, bool) and w > 0
                                                for w in value):
        raise SchemaError(f"{owner}.{name}: need a sequence of positive ints, got {value!r}")
    value = tuple(value)
    if not value and not allow_empty:
        raise SchemaError(f"{owner}.{name}: need at least one entry")
    return value


def _size(owner: str, name: str, value: Any) -> tuple[int, int]:
    size = _positive_ints(owner, name, value)
    if len(size) != 2:
        raise SchemaError(f"{owner}.{name}: need [width, height] in pixels, got {list(value)!r}")
    return size


def _weight(owner: str, name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise SchemaError(f"{owner}.{name}: need a number >= 0, got {value!r}")


# --------------------------------------------------------------------------- configs


@dataclass
class TactileDepthConfig:
    """The depth U-Net (ours: the thesis gives no sizes; docs/tactile.md, "Tactile models")."""

    image_size: tuple[int, ...] = (160, 120)
    """[W, H] of the tactile images it reads (the data's ``image_size``); the predicted depth has this size."""
    net_size: tuple[int, ...] = (80, 64)
    """[W, H] the U-Net runs at: the input is resized to it (bilinear) and the depth resized back. Both must
    be divisible by 2^(levels − 1)."""
    channels: tuple[int, ...] = (8, 16, 32, 64)
    """Channels per U-Net level (two 3x3 convolutions each, a 2x2 max-pool between levels)."""
    contact_weight: float = 4.0
    """Loss: mean |error| over all pixels + this weight x the mean |error| over the label's contact pixels
    (both in mm), so the small contact patch is not drowned by the empty gel."""
    free_frame_share: float = 0.25
    """Training only: this share of each batch (at least one frame) is added again as a frame without
    contact, the reference as the image and zero depth, since the data's frames are all grasped ones and a
    sensor with nothing touching must give an empty cloud (0 turns it off)."""
    cloud_threshold_m: float = 5e-5
    """A predicted depth over this is a contact pixel (de-projected into P^T); the labels' own contact
    threshold is 1e-5 m, on exact depths."""

    def __post_init__(self) -> None:
        owner = "TactileDepthConfig"
        self.image_size = _size(owner, "image_size", self.image_size)
        self.net_size = _size(owner, "net_size", self.net_size)
        self.channels = _positive_ints(owner, "channels", self.channels)
        step = 2 ** (len(self.channels) - 1)
        if any(s % step for s in self.net_size):
            raise SchemaError(f"TactileDepthConfig.net_size: {list(self.net_size)} must be divisible by {step} "
                              f"({len(self.channels)} levels)")
        _weight(owner, "contact_weight", self.contact_weight)
        _weight(owner, "cloud_threshold_m", self.cloud_threshold_m)
        _weight(owner, "free_frame_share", self.free_frame_share)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any] | None, ignore_unknown: bool = False) -> "TactileDepthConfig":
        return _from_mapping(cls, d, what="TactileDepthConfig", error=SchemaError, tuples=True,
                             ignore_unknown=ignore_unknown)


@dataclass
class TactileGraspConfig:
    """The displacement / wrench CNN (ours; docs/tactile.md, "Tactile models")."""

    target: str = "wrench"
    """delta (family tactile_displacement: δ_t, 6) | wrench (family tactile_wrench: w_t, 6, and b_t)."""
    image_size: tuple[int, ...] = (160, 120)
    """[W, H] of the tactile images it reads (the data's ``image_size``)."""
    channels: tuple[int, ...] = (16, 32, 64, 64)
    """Channels of the stride-2 3x3 convolutions (each followed by a stride-1 one), then a global mean."""
    hidden: tuple[int, ...] = (64,)
    """Hidden widths of the head after the pooled features."""
    start: bool = True
    """Also read each sensor's grasp-start frame (``start_left``/``start_right``: the first grasped frame, g_0 of
    δ_t = g_t⁻¹ g_0), as the channels image − start: where the imprint and the markers moved since the grasp
    began. False: image and reference only (the first version's inputs, which cannot tell a displaced object
    from one grasped off-centre)."""

    def __post_init__(self) -> None:
        owner = "TactileGraspConfig"
        if not isinstance(self.start, bool):
            raise SchemaError(f"{owner}.start: {self.start!r} is not true or false")
        if self.target not in TARGETS:
            raise SchemaError(f"{owner}.target: {self.target!r} is not one of {', '.join(TARGETS)}")
        self.image_size = _size(owner, "image_size", self.image_size)
        self.channels = _positive_ints(owner, "channels", self.channels)
        self.hidden = _positive_ints(owner, "hidden", self.hidden, allow_empty=True)

    to_dict = TactileDepthConfig.to_dict

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any] | None, ignore_unknown: bool = False) -> "TactileGraspConfig":
        return _from_mapping(cls, d, what="TactileGraspConfig", error=SchemaError, tuples=True,
                             ignore_unknown=ignore_unknown)


# --------------------------------------------------------------------------- inputs


def sensor_channels(image: torch.Tensor, reference: torch.Tensor, start: torch.Tensor | None = None) -> torch.Tensor:
    """(B, H, W, 3) uint8 image and reference -> (B, 6, H, W) float32: image/255 and (image − reference)/255;
    with a grasp-start frame, (B, 9, H, W): also (image − start)/255."""
    x = image.float().permute(0, 3, 1, 2) / 255.0
    r = reference.float().permute(0, 3, 1, 2) / 255.0
    if start is None:
        return torch.cat([x, x - r], 1)
    return torch.cat([x, x - r, x - start.float().permute(0, 3, 1, 2) / 255.0], 1)


def _check_images(size: tuple[int, int], **images: torch.Tensor) -> None:
    W, H = size
    for name, x in images.items():
        if x.dim() != 4 or tuple(x.shape[1:]) != (H, W, 3):
            raise SchemaError(f"{name}: shape {list(x.shape)}, but the model reads (B, {H}, {W}, 3) "
                              f"(model.image_size=[{W},{H}]; set it to the data's [width,height])")


def _block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1), nn.ReLU(inplace=True),
                         nn.Conv2d(c_out, c_out, 3, padding=1), nn.ReLU(inplace=True))


# --------------------------------------------------------------------------- depth


class TactileDepthUNet(nn.Module):
    """Image + reference of one sensor -> depth (B, H, W) in m (:meth:`forward`, clamped at 0)."""

    def __init__(self, cfg: TactileDepthConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or TactileDepthConfig()
        ch = cfg.channels
        self.down = nn.ModuleList([_block(6 if i == 0 else ch[i - 1], c) for i, c in enumerate(ch)])
        self.up = nn.ModuleList([nn.ConvTranspose2d(ch[i], ch[i - 1], 2, stride=2) for i in range(len(ch) - 1, 0, -1)])
        self.fuse = nn.ModuleList([_block(2 * ch[i - 1], ch[i - 1]) for i in range(len(ch) - 1, 0, -1)])
        self.head = nn.Conv2d(ch[0], 1, 1)

    def raw(self, image: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """The unclamped depth in mm, (B, H, W) at ``image_size`` (what the loss reads)."""
        W, H = self.cfg.image_size
        w, h = self.cfg.net_size
        x = sensor_channels(image, reference)
        if (h, w) != (H, W):
            x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
        skips = []
        for i, block in enumerate(self.down):
            if i:
                x = F.max_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        for up, fuse, skip in zip(self.up, self.fuse, reversed(skips[:-1])):
            x = fuse(torch.cat([up(x), skip], 1))
        d = self.head(x)
        if (h, w) != (H, W):
            d = F.interpolate(d, size=(H, W), mode="bilinear", align_corners=False)
        return d[:, 0]

    def forward(self, image: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 x2 -> depth (B, H, W) float32, m, >= 0."""
        return self.raw(image, reference).clamp(min=0.0) * DEPTH_UNIT


def depth_loss(model: TactileDepthUNet, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """L1 in mm over all pixels + ``contact_weight`` x L1 over the label's contact pixels (see the config);
    in training, with ``free_frame_share`` of the batch added again as frames without contact."""
    _check_images(model.cfg.image_size, image=batch["image"], reference=batch["reference"])
    image, reference, depth, mask = batch["image"], batch["reference"], batch["depth"].float(), batch["mask"].bool()
    if model.training and model.cfg.free_frame_share > 0:
        k = max(1, round(model.cfg.free_frame_share * len(image)))
        image = torch.cat([image, reference[:k]])
        reference = torch.cat([reference, reference[:k]])
        depth = torch.cat([depth, torch.zeros_like(depth[:k])])
        mask = torch.cat([mask, torch.zeros_like(mask[:k])])
    err = (model.raw(image, reference) - depth / DEPTH_UNIT).abs()
    l1_all = err.mean()
    l1_contact = (err * mask).sum() / mask.sum().clamp(min=1)
    return {"loss": l1_all + model.cfg.contact_weight * l1_contact, "l1_all_mm": l1_all,
            "l1_contact_mm": l1_contact}


def pixel_points_G(H: int, W: int, gel_size_m: torch.Tensor, image_axes_G: torch.Tensor) -> torch.Tensor:
    """(B, H, W, 3) the pixel centres on the gel in G (docs/raw-format.md's pixel formula); gel_size_m
    (B, 2) [width, height] m, image_axes_G (B, 2, 3) u (right) and v (down) in G."""
    u = ((torch.arange(W, dtype=torch.float64) + 0.5) / W - 0.5)
    v = ((torch.arange(H, dtype=torch.float64) + 0.5) / H - 0.5)
    gs, ax = gel_size_m.double(), image_axes_G.double()
    du = (gs[:, 0, None] * ax[:, 0])[:, None, None, :] * u[None, None, :, None]
    dv = (gs[:, 1, None] * ax[:, 1])[:, None, None, :] * v[None, :, None, None]
    return du + dv


def deproject(depth: torch.Tensor, X_PG: torch.Tensor, gel_size_m: torch.Tensor, image_axes_G: torch.Tensor,
              threshold: float) -> list[torch.Tensor]:
    """The tactile cloud P^T of each sample: contact pixels (depth > ``threshold``) de-projected to the
    touched point ``pixel − d z_G`` and moved into P by ``X_PG``. Returns B float64 (N_b, 3) tensors (N_b = 0
    without contact). The serving side does the same in numpy (:mod:`contactkit.serve.family_tactile`)."""
    B, H, W = depth.shape
    p = pixel_points_G(H, W, gel_size_m, image_axes_G).clone()
    p[..., 2] -= depth.double()
    X = X_PG.double()
    p_P = p @ X[:, None, :3, :3].transpose(-1, -2) + X[:, None, None, :3, 3]
    return [p_P[b][depth[b] > threshold] for b in range(B)]


# --------------------------------------------------------------------------- displacement and wrench


class TactileGraspCNN(nn.Module):
    """Both sensors' images and references -> δ_t or w_t (B, 6), SI (:meth:`forward`); for the wrench,
    also ``‖w‖_Σ`` and the contact flag (:meth:`contact`)."""

    def __init__(self, cfg: TactileGraspConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or TactileGraspConfig()
        layers, c_in = [], 18 if cfg.start else 12
        for c in cfg.channels:
            layers.append(_block(c_in, c, stride=2))
            c_in = c
        self.features = nn.Sequential(*layers)
        head, c_in = [], cfg.channels[-1]
        for h in cfg.hidden:
            head += [nn.Linear(c_in, h), nn.ReLU(inplace=True)]
            c_in = h
        head.append(nn.Linear(c_in, 6))
        self.head = nn.Sequential(*head)
        self.register_buffer("target_mean", torch.zeros(6))
        self.register_buffer("target_std", torch.ones(6))
        # b_t = ‖w / flag_scale‖ > flag_eps (wrench only; chosen on val, docs/tactile.md)
        self.register_buffer("flag_scale", torch.ones(6))
        self.register_buffer("flag_eps", torch.tensor(1.0))
        self.register_buffer("flag_chosen", torch.tensor(False))

    def set_normalization(self, stats: Mapping[str, Any]) -> None:
        """The label's per-channel mean/std from ``stats.json`` (``delta`` or ``wrench``); each group of three
        (rotation, translation / force, torque) gets a std of at least 1 % of its largest; the flag's scale
        starts at that std."""
        if isinstance(stats.get("fields"), Mapping):
            stats = stats["fields"]
        key = self.cfg.target
        entry = stats.get(key)
        if not isinstance(entry, Mapping) or any(v is None for v in (*entry["mean"], *entry["std"])):
            raise SchemaError(f"TactileGraspCNN.set_normalization: no stats for {key!r} (was the train split empty?)")
        mean = torch.as_tensor(entry["mean"], dtype=torch.float64).reshape(-1)
        std = torch.as_tensor(entry["std"], dtype=torch.float64).reshape(-1)
        if mean.numel() != 6 or not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
            raise SchemaError(f"set_normalization: {key!r} needs 6 finite channels of mean/std")
        for g in (0, 3):
            top = float(std[g:g + 3].max())
            std[g:g + 3] = std[g:g + 3].clamp(min=0.01 * top) if top > 0 else 1.0
        self.target_mean.copy_(mean.float())
        self.target_std.copy_(std.float())
        self.flag_scale.copy_(std.float())

    def normalized(self, image_left, image_right, reference_left, reference_right, start_left=None,
                   start_right=None) -> torch.Tensor:
        """The head's output (B, 6), in units of the label std about its mean (what the loss reads)."""
        if self.cfg.start and (start_left is None or start_right is None):
            raise SchemaError("TactileGraspCNN: this model reads the grasp-start frames start_left and start_right "
                              "(model.start=true)")
        if not self.cfg.start:
            start_left = start_right = None
        x = torch.cat([sensor_channels(image_left, reference_left, start_left),
                       sensor_channels(image_right, reference_right, start_right)], 1)
        return self.head(self.features(x).mean(dim=(2, 3)))

    def forward(self, image_left, image_right, reference_left, reference_right, start_left=None,
                start_right=None) -> torch.Tensor:
        """(B, H, W, 3) uint8 x4 (x6 with ``cfg.start``) -> (B, 6) float32: ``[ω, v]`` (rad, m) or ``[f, τ]``
        (N, N·m), in P."""
        return self.normalized(image_left, image_right, reference_left, reference_right, start_left,
                               start_right) * self.target_std + self.target_mean

    def wrench_norm(self, w: torch.Tensor) -> torch.Tensor:
        """‖w‖_Σ = ‖w / flag_scale‖ (B,) for Σ = diag(flag_scale²)."""
        return (w / self.flag_scale).norm(dim=-1)

    def contact(self, w: torch.Tensor) -> torch.Tensor:
        """b_t = ‖w‖_Σ > ε (B,) bool."""
        return self.wrench_norm(w) > self.flag_eps

    @torch.no_grad()
    def set_contact_flag(self, scale: torch.Tensor, eps: float) -> None:
        self.flag_scale.copy_(scale.float())
        self.flag_eps.fill_(float(eps))
        self.flag_chosen.fill_(True)


def grasp_loss(model: TactileGraspCNN, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Mean squared error of the normalised target; for δ only over the samples that have it (``has_delta``)."""
    size = model.cfg.image_size
    names = grasp_inputs(model.cfg)
    missing = [k for k in names if k not in batch]
    if missing:
        raise SchemaError(f"the batch lacks {', '.join(missing)}: a model with start={model.cfg.start} reads "
                          f"{', '.join(names)} (tactile_grasp data of version 2 holds the grasp-start frames)")
    images = {k: batch[k] for k in names}
    _check_images(size, **images)
    pred = model.normalized(**images)
    target = batch[model.cfg.target].float()
    keep = batch["has_delta"].bool() if model.cfg.target == "delta" else torch.ones(len(pred), dtype=torch.bool)
    keep = keep & torch.isfinite(target).all(-1)
    z = (torch.nan_to_num(target) - model.target_mean) / model.target_std
    sq = ((pred - z) ** 2).mean(-1) * keep
    n = keep.sum().clamp(min=1)
    terms = {"loss": sq.sum() / n, "samples": keep.sum().float()}
    for name, sl in (("rot" if model.cfg.target == "delta" else "force", slice(0, 3)),
                     ("trans" if model.cfg.target == "delta" else "torque", slice(3, 6))):
        terms[f"mse_{name}"] = (((pred - z)[:, sl] ** 2).mean(-1) * keep).sum() / n
    return terms
