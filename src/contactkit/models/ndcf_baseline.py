"""Point-cloud encoder-decoder baseline of NDCF (thesis 4.5.1): networks and loss.

An explicit counterpart of NDCF: from a partial point cloud P̃ and the wrist
wrench w it predicts the deformed sponge surface P and the contact patch C
directly as point clouds, ``P, C = f(P̃, w)``. The architecture follows the
point-cloud autoencoder the thesis adopts ([127]): a PointNet encoder with a
max-pool to a global feature and fully-connected decoders that output a fixed
number of points each.

- Encoder (:class:`~contactkit.models.pointnet.PointNetEncoder`, no batch
  norm): shared per-point MLP ``3 -> encoder_widths`` with ReLU, max-pool over
  the points, a head to the ``bottleneck`` feature (256).
- Wrench MLP: ``6 -> wrench_hidden -> wrench_embed`` on the wrench
  standardised by per-channel mean/std buffers (forces are O(1) N, torques
  O(1e-3) N·m; :meth:`NdcfBaselineModel.set_wrench_normalization` loads them
  from the dataset's ``stats.json``, and the state dict carries them).
- Conditioning: the wrench embedding is concatenated to the bottleneck
  feature, ``z = [z_P̃, z_w]`` (``bottleneck + wrench_embed`` values), and both
  decoders read z.
- Decoders: two fully-connected MLPs ``z -> decoder_hidden -> 3·n`` with
  ReLU, one for the deformed geometry (``n_surface_out`` points), one for the
  contact patch (``n_patch_out`` points).

Output parametrisation (``template=True``, the default; not in the thesis):
each decoder predicts per-point *offsets* (in units of ``scale``) added to a
fixed template: for the surface, ``n_surface_out`` points sampled area-
uniformly (fixed seed) on the nominal ``template_size`` cube centred at
``center``; for the patch, points on a regular grid of the cube's contact
face (the face at ``center.z + size/2``, the one that meets the terrain). The
last decoder layers start near zero, so an untrained model outputs the
nominal cube and its bottom face, and training only has to learn the
deformation (millimetres); this converges much faster than decoding absolute
positions from scratch. With ``template=False`` the decoders output absolute
normalised coordinates (``center + scale·x``). The templates are buffers, so a
checkpoint holds the ones it was trained with.

Coordinates enter the encoder normalised, ``(p - center) / scale``, as in
:class:`contactkit.models.ndcf.NdcfConfig`; everything outside is in frame E,
metres. Loss (:func:`baseline_loss`) is 4.5.1's
``ξ1·CD(P, P*) + ξ2·CD(C, C*) + ξ3·CD_uni(C, P)`` with ξ1 = ξ2 = ξ3 = 1e4 and
Chamfer distances in m², computed by nearest-neighbour indices found without
autograd and gradients through the gathered pairs (:func:`nearest_sq_torch`:
the values and gradients of ``contactkit.models.ndcf.chamfer_torch``, about 3x
faster on CPU at 2048 points). Plain PyTorch: no Lightning here (DESIGN.md).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError
from contactkit.models.pointnet import PointNetEncoder, mlp

__all__ = ["NdcfBaselineConfig", "NdcfBaselineModel", "baseline_loss", "chamfer_sym_torch", "chamfer_uni_torch",
           "nearest_sq_torch",
           "cube_surface_template", "cube_face_template"]

# Wrench standardisation before the wrench MLP until dataset statistics are
# loaded: forces in N, torques in N·m (about 1e-3 in the FEM presses).
_DEFAULT_WRENCH_STD = (1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3)


@dataclasses.dataclass(frozen=True)
class NdcfBaselineConfig:
    """Sizes, output parametrisation and loss weights of the 4.5.1 baseline.

    Defaults: the thesis's loss weights (ξ1 = ξ2 = ξ3 = 1e4) and benchmark
    protocol (1024 partial points); layer sizes are those of a PointNet
    autoencoder (the thesis does not list them).
    """

    n_partial: int = 1024
    """Points of the partial cloud P̃ fed to the encoder (training and :func:`predict`)."""
    encoder_widths: tuple[int, ...] = (64, 128, 256)
    """Per-point MLP widths of the PointNet encoder, max-pooled after the last."""
    encoder_head: tuple[int, ...] = ()
    """Hidden widths of the MLP after the max-pool (empty: one linear layer to the bottleneck)."""
    bottleneck: int = 256
    """Size of the partial-cloud feature z_P̃."""
    wrench_hidden: tuple[int, ...] = (64,)
    """Hidden widths of the wrench MLP."""
    wrench_embed: int = 64
    """Size of the wrench embedding z_w concatenated to the bottleneck."""
    decoder_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of both fully-connected point decoders."""
    n_surface_out: int = 2048
    """Points of the predicted deformed surface P."""
    n_patch_out: int = 256
    """Points of the predicted contact patch C."""
    template: bool = True
    """Decode offsets added to a nominal-cube template (True) or absolute normalised coordinates (False)."""
    template_size: float = 0.046
    """Edge (m) of the nominal cube of the templates."""
    center: tuple[float, float, float] = (0.0, 0.0, 0.023)
    """Centre (m, E) of the sponge: subtracted from input points, centre of the templates."""
    scale: float = 0.03
    """Length (m) input points are divided by and decoder outputs multiplied by."""
    xi1: float = 1e4
    """ξ1: weight of CD(P, P*) (m²)."""
    xi2: float = 1e4
    """ξ2: weight of CD(C, C*) (m²)."""
    xi3: float = 1e4
    """ξ3: weight of CD_uni(C, P) (m²), the patch lying on the predicted surface."""
    n_surface_target: int = 2048
    """Ground-truth surface points P* drawn per trial and step (training)."""
    n_patch_target: int = 256
    """Ground-truth contact points C* drawn per trial and step, with replacement (training)."""
    camera_augment: bool = True
    """Train on a random non-empty subset of the cameras per trial and step (4.5.1's augmentation)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "NdcfBaselineConfig":
        """From a config mapping (lists become tuples); unknown keys raise ContactkitError."""
        out = _from_mapping(cls, cfg, what="ndcf_baseline model config", tuples=True)
        out.validate()
        return out

    def validate(self) -> None:
        """Raise ContactkitError on sizes or lengths that cannot build a model."""
        counts = {"n_partial": self.n_partial, "bottleneck": self.bottleneck, "wrench_embed": self.wrench_embed,
                  "n_surface_out": self.n_surface_out, "n_patch_out": self.n_patch_out,
                  "n_surface_target": self.n_surface_target, "n_patch_target": self.n_patch_target}
        bad = sorted(k for k, v in counts.items() if int(v) < 1)
        if bad:
            raise ContactkitError(f"ndcf_baseline model config: {bad} must be >= 1")
        if not self.encoder_widths:
            raise ContactkitError("ndcf_baseline model config: encoder_widths must name at least one layer")
        if self.scale <= 0 or self.template_size <= 0:
            raise ContactkitError("ndcf_baseline model config: scale > 0 and template_size > 0 (m) are required")
        if len(self.center) != 3:
            raise ContactkitError(f"ndcf_baseline model config: center must be 3 values (m), got {list(self.center)}")
        if min(self.xi1, self.xi2, self.xi3) < 0:
            raise ContactkitError("ndcf_baseline model config: loss weights xi1, xi2, xi3 must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for tuples) for checkpoints and ``config.json``; inverse of :meth:`from_mapping`."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def cube_surface_template(n: int, size: float = 0.046, center: Sequence[float] = (0.0, 0.0, 0.023),
                          seed: int = 0) -> np.ndarray:
    """``n`` points area-uniformly on the surface of an axis-aligned cube (edge ``size`` m), float32 (n, 3) m.

    Deterministic for a given ``seed``: each point picks one of the six faces
    uniformly, then a uniform position on it.
    """
    rng = np.random.default_rng(seed)
    face = rng.integers(0, 6, size=n)
    uv = (rng.random((n, 2)) - 0.5) * size
    axis, side = face // 2, np.where(face % 2 == 0, -0.5, 0.5) * size
    pts = np.zeros((n, 3))
    for a in range(3):
        m = axis == a
        others = [i for i in range(3) if i != a]
        pts[m, a] = side[m]
        pts[m, others[0]] = uv[m, 0]
        pts[m, others[1]] = uv[m, 1]
    return (pts + np.asarray(center, np.float64)).astype(np.float32)


def cube_face_template(n: int, size: float = 0.046, center: Sequence[float] = (0.0, 0.0, 0.023)) -> np.ndarray:
    """``n`` points on a regular grid of the cube's contact face (z = center.z + size/2), float32 (n, 3) m.

    The grid is the smallest square one with at least ``n`` cells; its first
    ``n`` cell centres, taken in a stride that spreads them over the face.
    """
    k = max(1, math.ceil(math.sqrt(n)))
    g = (np.arange(k) + 0.5) / k - 0.5
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2) * size
    idx = np.round(np.linspace(0, len(xy) - 1, n)).astype(int)
    pts = np.zeros((n, 3))
    pts[:, :2] = xy[idx]
    pts[:, 2] = size / 2
    return (pts + np.asarray(center, np.float64)).astype(np.float32)


class _PointDecoder(nn.Module):
    """Fully-connected decoder: code (B, C) -> (B, n, 3) in normalised units (offsets or coordinates)."""

    def __init__(self, code_dim: int, hidden: Sequence[int], n_points: int, small_init: bool):
        super().__init__()
        self.n_points = n_points
        self.net = mlp(code_dim, hidden, 3 * n_points)
        if small_init:  # start at the template: offsets of ~1e-3 · scale
            last = self.net[-1]
            with torch.no_grad():
                last.weight.mul_(0.01)
                last.bias.zero_()

    def forward(self, code: torch.Tensor) -> torch.Tensor:
        return self.net(code).view(code.shape[0], self.n_points, 3)


class NdcfBaselineModel(nn.Module):
    """``P, C = f(P̃, w)``: PointNet encoder + wrench MLP, two fully-connected point decoders (4.5.1).

    See the module docstring for the architecture and the template-offset output.
    """

    def __init__(self, cfg: NdcfBaselineConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or NdcfBaselineConfig()
        cfg.validate()
        self.encoder = PointNetEncoder(cfg.bottleneck, widths=cfg.encoder_widths, head=cfg.encoder_head)
        self.wrench_mlp = mlp(6, cfg.wrench_hidden, cfg.wrench_embed)
        code = cfg.bottleneck + cfg.wrench_embed
        self.surface_decoder = _PointDecoder(code, cfg.decoder_hidden, cfg.n_surface_out, cfg.template)
        self.patch_decoder = _PointDecoder(code, cfg.decoder_hidden, cfg.n_patch_out, cfg.template)
        self.register_buffer("center", torch.tensor(cfg.center, dtype=torch.float32))
        self.register_buffer("wrench_mean", torch.zeros(6))
        self.register_buffer("wrench_std", torch.tensor(_DEFAULT_WRENCH_STD))
        if cfg.template:
            surf = cube_surface_template(cfg.n_surface_out, cfg.template_size, cfg.center)
            patch = cube_face_template(cfg.n_patch_out, cfg.template_size, cfg.center)
        else:
            surf = np.broadcast_to(np.asarray(cfg.center, np.float32), (cfg.n_surface_out, 3)).copy()
            patch = np.broadcast_to(np.asarray(cfg.center, np.float32), (cfg.n_patch_out, 3)).copy()
        self.register_buffer("surface_template", torch.as_tensor(surf))
        self.register_buffer("patch_template", torch.as_tensor(patch))

    def set_wrench_normalization(self, mean: Sequence[float], std: Sequence[float]) -> None:
        """Per-channel wrench mean and std (N, N·m; 6 each) used to standardise the wrench input.

        A std of 0 (a constant channel) is stored as 1.
        """
        mean_t = torch.as_tensor(np.asarray(mean, np.float32).reshape(-1))
        std_t = torch.as_tensor(np.asarray(std, np.float32).reshape(-1))
        if mean_t.numel() != 6 or std_t.numel() != 6:
            raise ContactkitError(f"ndcf_baseline: wrench mean/std need 6 values, got {mean_t.numel()}/{std_t.numel()}")
        if not (torch.isfinite(mean_t).all() and torch.isfinite(std_t).all()):
            raise ContactkitError("ndcf_baseline: wrench mean/std must be finite")
        std_t = torch.where(std_t > 0, std_t, torch.ones_like(std_t))
        self.wrench_mean.copy_(mean_t)
        self.wrench_std.copy_(std_t)

    def encode(self, partial: torch.Tensor, wrench: torch.Tensor) -> torch.Tensor:
        """The conditioned bottleneck z = [z_P̃, z_w] (B, bottleneck + wrench_embed).

        partial: (B, N, 3) m in E (N >= 1, any N); wrench: (B, 6) [N, N·m] in E.
        """
        if partial.ndim != 3 or partial.shape[-1] != 3 or partial.shape[1] == 0:
            raise ContactkitError(f"ndcf_baseline: partial must be (B, N>=1, 3), got {tuple(partial.shape)}")
        if wrench.shape != (partial.shape[0], 6):
            raise ContactkitError(f"ndcf_baseline: wrench must be ({partial.shape[0]}, 6), got {tuple(wrench.shape)}")
        z_p = self.encoder((partial - self.center) / self.cfg.scale)
        z_w = self.wrench_mlp((wrench - self.wrench_mean) / self.wrench_std)
        return torch.cat([z_p, z_w], dim=-1)

    def forward(self, partial: torch.Tensor, wrench: torch.Tensor) -> dict[str, torch.Tensor]:
        """Predicted clouds from the partial cloud (B, N, 3) m and the wrench (B, 6) N, N·m, both in E.

        Returns ``surface`` (B, n_surface_out, 3) and ``patch`` (B, n_patch_out, 3), m in E.
        """
        z = self.encode(partial, wrench)
        s = self.cfg.scale
        return {"surface": self.surface_template + s * self.surface_decoder(z),
                "patch": self.patch_template + s * self.patch_decoder(z)}


@torch.no_grad()
def _sq_dist_matrix(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, N, M) squared distances without autograd: one batched matmul on coordinates centred on b's
    mean (so float32 resolves ~1e-4 mm² at the sponge's scale)."""
    c = b.mean(dim=1, keepdim=True)
    ac, bc = a - c, b - c
    d = torch.baddbmm(bc.pow(2).sum(-1).unsqueeze(1), ac, bc.transpose(1, 2), alpha=-2.0)
    return d.add_(ac.pow(2).sum(-1, keepdim=True))


def _gathered_sq(a: torch.Tensor, b: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, N): |a_i - b_idx(i)|², differentiable in a and b."""
    return (a - torch.gather(b, 1, idx.unsqueeze(-1).expand(-1, -1, 3))).pow(2).sum(-1)


def nearest_sq_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, N): squared distance of each point of a (B, N, 3) to its nearest point of b (B, M, 3).

    The same values and gradients as ``cdist(a, b).pow(2).min(2)`` (the gradient
    of a min flows to its argmin), but the distance matrix is built without
    autograd and the gradient goes through the N gathered pairs only: several
    times faster than ``cdist``'s backward on CPU.
    """
    return _gathered_sq(a, b, _sq_dist_matrix(a, b).argmin(dim=2))


def chamfer_sym_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Eq. 4.3 (symmetric squared Chamfer), mean over the batch; equals
    :func:`contactkit.models.ndcf.chamfer_torch` without a mask. a (B, N, 3), b (B, M, 3).

    One distance matrix serves both directions (see :func:`nearest_sq_torch`)."""
    d = _sq_dist_matrix(a, b)
    ab = _gathered_sq(a, b, d.argmin(dim=2))
    ba = _gathered_sq(b, a, d.argmin(dim=1))
    return (ab.mean(dim=1) + ba.mean(dim=1)).mean()


def chamfer_uni_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """One-directional squared Chamfer of 4.5.1, mean over the batch: mean over a of min over b |a-b|².

    a (B, N, 3), b (B, M, 3), in any length unit; the result is in that unit squared.
    """
    return nearest_sq_torch(a, b).mean(dim=1).mean()


def baseline_loss(model_out: Mapping[str, torch.Tensor], surface_target: torch.Tensor, patch_target: torch.Tensor,
                  cfg: NdcfBaselineConfig | None = None) -> dict[str, torch.Tensor]:
    """L_baseline = ξ1·CD(P, P*) + ξ2·CD(C, C*) + ξ3·CD_uni(C, P) (4.5.1), Chamfers in m².

    model_out: :meth:`NdcfBaselineModel.forward`'s dict (``surface`` P (B, N, 3),
    ``patch`` C (B, K, 3), m); surface_target P* (B, M, 3), patch_target C*
    (B, K', 3), m in E. cfg gives ξ1..ξ3 (default: the thesis's 1e4).
    Returns ``loss`` and the three Chamfers, detached, in mm²
    (``cd_surface_mm2``, ``cd_patch_mm2``, ``cd_uni_mm2``).
    """
    cfg = cfg or NdcfBaselineConfig()
    P, C = model_out["surface"], model_out["patch"]
    if surface_target.ndim != 3 or patch_target.ndim != 3 or surface_target.shape[0] != P.shape[0] \
            or patch_target.shape[0] != C.shape[0]:
        raise ContactkitError(f"ndcf_baseline loss: targets must be (B, M, 3) with B = {P.shape[0]}, got "
                              f"{tuple(surface_target.shape)} and {tuple(patch_target.shape)}")
    cd_surface = chamfer_sym_torch(P, surface_target)
    cd_patch = chamfer_sym_torch(C, patch_target)
    cd_uni = chamfer_uni_torch(C, P)
    loss = cfg.xi1 * cd_surface + cfg.xi2 * cd_patch + cfg.xi3 * cd_uni
    return {"loss": loss, "cd_surface_mm2": cd_surface.detach() * 1e6, "cd_patch_mm2": cd_patch.detach() * 1e6,
            "cd_uni_mm2": cd_uni.detach() * 1e6}
