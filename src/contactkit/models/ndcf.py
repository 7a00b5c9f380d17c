"""Neural Deforming Contact Fields (thesis chapter IV, 4.3–4.4): networks, losses, inference, meshing.

Fields of a query point ``q`` (E frame, metres) given a trial code φ and a
wrench w (4.3.1):

    s = O(q + D(q | H_D(φ, ψ)))      signed distance, negative inside
    c = σ(T(q | H_T(φ, ψ)))          contact probability
    ψ = E(w)

- O (:class:`ObjectSDF`): the nominal SDF, an MLP with 2 hidden layers of 256.
- E (:class:`WrenchEncoder`): MLP with one hidden layer of 16, ψ ∈ R^L, L = 16.
- D, T: MLPs whose weights a hypernetwork predicts from (φ, ψ)
  (:class:`HyperMLP`): D has one hidden layer of 256 (3 → 3), T two of 256 (3 → 1).
- φ: one code per trial, auto-decoded (:class:`NdcfModel.codes`, an
  ``nn.Embedding`` initialised from N(0, 0.1²), 4.4.2).

Losses (:func:`pretrain_loss`, :func:`train_loss`) are those of 4.3.2 and
4.4.1 with the weights of 4.4.2 (:class:`NdcfConfig`). Inference
(:func:`infer_latent`) is Eq. 4.6, batched over interactions; meshing
(:func:`extract_mesh`) is marching cubes on a coarse-to-fine grid; the
contact patch (:func:`contact_patch`) samples the mesh surface and keeps the
points with contact probability over ε (Eq. 4.2).

Coordinates enter the networks normalised (``(q - center) / scale``) so the
MLPs see O(1) inputs; SDF values and deformations stay in metres outside.
Plain PyTorch: no Lightning here (DESIGN.md).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError
from contactkit.models.pointnet import PointNetEncoder

__all__ = ["NdcfConfig", "MLP", "ObjectSDF", "WrenchEncoder", "HyperMLP", "NdcfModel", "pretrain_loss",
           "train_loss", "chamfer_torch", "wrench_line_offset", "infer_latent", "extract_mesh", "contact_patch",
           "sdf_gradient"]


# What T can read at a query point -> its number of input features (NdcfConfig.contact_inputs):
# point: x; geometry: x, dx, O; wrench_line: x, p, |p|; wrench_line_indent: x, p, |p|, O.
CONTACT_INPUTS = {"point": 3, "geometry": 7, "wrench_line": 7, "wrench_line_indent": 8}
# contact_inputs=geometry (and O in wrench_line_indent): D's displacement and O's value enter T in units of
# scale / GEOMETRY_GAIN (3 mm), so they are O(1) like the normalised point.
GEOMETRY_GAIN = 10.0
# contact_inputs=wrench_line: below this force (N) the line of action is undefined and T reads zero offsets.
LINE_MIN_FORCE = 1e-3


@dataclasses.dataclass(frozen=True)
class NdcfConfig:
    """Sizes and loss weights of NDCF; defaults are the thesis's (4.4.1, 4.4.2, 4.5.3)."""

    latent_dim: int = 16
    """L: size of the trial code φ and of the wrench code ψ."""
    wrench_hidden: int = 16
    """E's hidden layer."""
    object_hidden: tuple[int, ...] = (256, 256)
    """O's hidden layers."""
    deform_hidden: tuple[int, ...] = (256,)
    """Hidden layers of the predicted deformation MLP D."""
    contact_hidden: tuple[int, ...] = (256, 256)
    """Hidden layers of the predicted contact MLP T."""
    hyper_hidden: tuple[int, ...] = (64,)
    """Hidden layers of the hypernetworks H_D, H_T (not given in the thesis)."""
    hyper_per_tensor: bool = False
    """Ours (issue 33, H5): one hypernetwork (``hyper_hidden`` wide) per weight and bias tensor of D and T, as the
    authors' code; False: one hypernetwork predicts all of a network's parameters (the thesis text)."""
    center: tuple[float, float, float] = (0.0, 0.0, 0.023)
    """Centre (m, E) subtracted from query points before the networks: the sponge's centre."""
    scale: float = 0.03
    """Length (m) query points are divided by before the networks."""
    xi: float = 0.01
    """ξ: weight of the normal loss (pretraining and training)."""
    alpha: float = 1e-3
    """α: weight of the embedding loss ‖φ‖²."""
    beta: float = 1.0
    """β: weight of the deformation loss mean ‖D‖²."""
    omega: float = 0.01
    """ω: weight of the Chamfer loss between the undeformed surface points and the nominal surface."""
    gamma: float = 0.1
    """γ: weight of the contact BCE on surface points."""
    zeta: float = 1e-6
    """ζ: weight of the hypernetwork output regulariser."""
    code_init_std: float = 0.1
    """Std of the initial trial codes (training and inference)."""
    eta: float = 1e-3
    """η: latent regulariser of inference (Eq. 4.6; 1e-3 sim, 0.1 real)."""
    infer_lr: float = 2e-3
    """Adam learning rate of inference."""
    infer_steps: int = 100
    """Adam steps of inference."""
    contact_threshold: float = 0.2
    """ε: contact probability threshold of the patch (Eq. 4.2)."""
    contact_inputs: str = "point"
    """What T reads at a query point: ``point`` (the thesis: the point alone) or ``geometry`` (ours): the
    point and the predicted geometry there, D's displacement and the nominal SDF O at the point (how far
    the deformed surface is pushed into the nominal one), both detached (T reads the geometry, it does
    not shape it); or ``wrench_line`` (ours): the point and its offset from the measured wrench's line of
    action (:func:`wrench_line_offset`), the line a single force equivalent to the contact acts along, which
    passes near the centre of pressure; or ``wrench_line_indent`` (ours): those and the nominal SDF O at the
    point, detached (negative where the deformed surface is pushed into the undeformed sponge: a press
    indents the sponge where it touches)."""
    contact_reads_code: bool = True
    """False (ours): T's hypernetwork reads the wrench code ψ alone (φ's half of its input is zero), in
    training and inference: T is then a function of the point and the wrench, and φ only shapes the
    geometry."""
    contact_code_dropout: float = 0.0
    """Training (ours): the probability, per trial of a batch, that T reads φ = 0 instead of the trial's
    code, so T(q | 0, ψ), what a code inferred near 0 gives, is trained too."""
    contact_cloud: bool = False
    """T's hypernetwork also reads a PointNet encoding c of the partial cloud (ours; the thesis's T reads
    (φ, ψ)): T(q | φ, ψ, c). The cloud is what latent inference fits φ to, but φ is found by the geometry
    terms alone, and the encoder C gives T the observation directly, as the 4.5.1 baseline's encoder has
    it. C trains by T's terms only (contact BCE, ζ); evaluation encodes the same partial cloud the code is inferred
    from (:meth:`NdcfModel.encode_cloud`)."""
    contact_detach: bool = False
    """Training: the contact BCE does not shape the trial codes φ (ours; the thesis trains φ with every
    term). Inference finds φ from the geometry alone (Eq. 4.6), so T then learns contact from codes made
    the same way."""
    wrench_mean: tuple[float, ...] | None = None
    """Per-channel wrench mean (N, N·m) subtracted before E; None: the raw wrench enters E."""
    wrench_std: tuple[float, ...] | None = None
    """Per-channel wrench std E's input is divided by (torques are ~100x smaller than forces)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "NdcfConfig":
        out = _from_mapping(cls, cfg, what="ndcf model config", tuples=True)
        if out.latent_dim < 1 or out.scale <= 0:
            raise ContactkitError("ndcf model config: latent_dim >= 1 and scale > 0 are required")
        if not 0.0 <= out.contact_code_dropout <= 1.0:
            raise ContactkitError("ndcf model config: contact_code_dropout must be in [0, 1]")
        if out.contact_inputs not in CONTACT_INPUTS:
            raise ContactkitError(f"ndcf model config: contact_inputs must be one of {', '.join(CONTACT_INPUTS)}, "
                                  f"got {out.contact_inputs!r}")
        return out


class MLP(nn.Sequential):
    """Linear layers with Softplus(β=100) between them (smooth, so SDF gradients are well defined)."""

    def __init__(self, sizes: Sequence[int]):
        layers: list[nn.Module] = []
        for i in range(len(sizes) - 1):
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:
                layers.append(nn.Softplus(beta=100))
        super().__init__(*layers)


class ObjectSDF(nn.Module):
    """O: nominal SDF. ``forward(x)``: x (..., 3) normalised coordinates -> (...,) SDF in units of ``scale``."""

    def __init__(self, hidden: Sequence[int] = (256, 256)):
        super().__init__()
        self.net = MLP([3, *hidden, 1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


class WrenchEncoder(nn.Module):
    """E: wrench (B, 6) [N, N·m] in E -> ψ (B, L)."""

    def __init__(self, latent_dim: int = 16, hidden: int = 16):
        super().__init__()
        self.net = MLP([6, hidden, latent_dim])

    def forward(self, wrench: torch.Tensor) -> torch.Tensor:
        return self.net(wrench)


class HyperMLP(nn.Module):
    """An MLP ``sizes[0] -> … -> sizes[-1]`` whose weights a hypernetwork predicts from a code.

    ``forward(x, code)``: x (B, N, sizes[0]), code (B, C) -> (B, N, sizes[-1])
    and the flat predicted parameters (B, P) (for the ζ regulariser, 4.4.1).
    """

    def __init__(self, code_dim: int, sizes: Sequence[int], hyper_hidden: Sequence[int] = (64,),
                 per_tensor: bool = False):
        super().__init__()
        self.sizes = list(sizes)
        self.shapes = [(self.sizes[i + 1], self.sizes[i]) for i in range(len(self.sizes) - 1)]
        self.n_params = sum(o * i + o for o, i in self.shapes)
        # per_tensor: one hypernetwork per weight and per bias tensor, in the flat order of the parameters
        sizes_out = [n for o, i in self.shapes for n in (o * i, o)]
        self.hyper = None if per_tensor else MLP([code_dim, *hyper_hidden, self.n_params])
        self.hypers = nn.ModuleList([MLP([code_dim, *hyper_hidden, n]) for n in sizes_out]) if per_tensor else None
        # Start near a small random MLP (as nn.Linear's init would give) so the
        # first steps see a usable field: the hypernetwork's output bias holds
        # such an MLP and its weights start small.
        chunks = []
        for o, i in self.shapes:
            bound = 1 / math.sqrt(i)
            chunks += [torch.empty(o * i).uniform_(-bound, bound), torch.zeros(o)]
        with torch.no_grad():
            for net, init in (zip(self.hypers, chunks) if per_tensor else ((self.hyper, torch.cat(chunks)),)):
                net[-1].weight.mul_(0.01)
                net[-1].bias.copy_(init)

    def forward(self, x: torch.Tensor, code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        params = self.hyper(code) if self.hypers is None else torch.cat([h(code) for h in self.hypers], dim=1)
        h, k = x, 0
        for j, (o, i) in enumerate(self.shapes):
            W = params[:, k:k + o * i].view(-1, o, i)
            k += o * i
            b = params[:, k:k + o]
            k += o
            h = torch.baddbmm(b.unsqueeze(1), h, W.transpose(1, 2))
            if j < len(self.shapes) - 1:
                h = F.softplus(h, beta=100)
        return h, params


class NdcfModel(nn.Module):
    """NDCF: O, E, hypernetwork D and T, and the auto-decoded trial codes.

    n_trials: rows of the trial-code embedding (the train split's trials);
    0 for a model that only infers codes.
    """

    def __init__(self, cfg: NdcfConfig | None = None, n_trials: int = 0):
        super().__init__()
        self.cfg = cfg = cfg or NdcfConfig()
        L = cfg.latent_dim
        self.object = ObjectSDF(cfg.object_hidden)
        self.wrench_encoder = WrenchEncoder(L, cfg.wrench_hidden)
        self.deform = HyperMLP(2 * L, [3, *cfg.deform_hidden, 3], cfg.hyper_hidden, cfg.hyper_per_tensor)
        self.contact = HyperMLP((3 if cfg.contact_cloud else 2) * L,
                                [CONTACT_INPUTS[cfg.contact_inputs], *cfg.contact_hidden, 1], cfg.hyper_hidden,
                                cfg.hyper_per_tensor)
        # contact_cloud: C, the partial cloud's encoder for T (the 4.5.1 baseline's per-point widths).
        self.cloud_encoder = PointNetEncoder(L, widths=(64, 128, 256), head=(128,)) if cfg.contact_cloud else None
        self.codes = nn.Embedding(max(n_trials, 1), L)
        nn.init.normal_(self.codes.weight, std=cfg.code_init_std)
        self.register_buffer("center", torch.tensor(cfg.center, dtype=torch.float32))
        # From the config (not the state dict), so checkpoints without normalisation load unchanged.
        mean = torch.tensor(cfg.wrench_mean if cfg.wrench_mean is not None else [0.0] * 6, dtype=torch.float32)
        std = torch.tensor(cfg.wrench_std if cfg.wrench_std is not None else [1.0] * 6, dtype=torch.float32)
        if mean.shape != (6,) or std.shape != (6,) or not bool((std > 0).all()):
            raise ContactkitError("ndcf model config: wrench_mean and wrench_std need 6 values, std > 0")
        self.register_buffer("wrench_mean", mean, persistent=False)
        self.register_buffer("wrench_std", std, persistent=False)

    def encode_wrench(self, wrench: torch.Tensor) -> torch.Tensor:
        """ψ = E(w) for wrenches (B, 6) N, N·m in E (standardised first when the config says so)."""
        return self.wrench_encoder((wrench - self.wrench_mean) / self.wrench_std)

    def encode_cloud(self, partial: torch.Tensor) -> torch.Tensor:
        """c = C(P̃) (B, L) for partial clouds (B, P, 3) m in E (``contact_cloud``): what T reads of them."""
        if self.cloud_encoder is None:
            raise ContactkitError("ndcf: encode_cloud needs a model with contact_cloud=true")
        return self.cloud_encoder(self.normalise(partial))

    # -- coordinates
    def normalise(self, q: torch.Tensor) -> torch.Tensor:
        return (q - self.center) / self.cfg.scale

    def nominal_sdf(self, q: torch.Tensor) -> torch.Tensor:
        """O at points q (..., 3) m in E -> SDF (...,) m."""
        return self.object(self.normalise(q)) * self.cfg.scale

    def forward(self, q: torch.Tensor, phi: torch.Tensor, wrench: torch.Tensor,
                cloud_code: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Fields at q (B, N, 3) m in E for codes φ (B, L) and wrenches (B, 6) N, N·m in E (and, for a
        ``contact_cloud`` model, the partial clouds' codes c (B, L) of :meth:`encode_cloud`).

        Returns ``sdf`` (B, N) m, ``delta`` (B, N, 3) m (D: from the deformed to the
        nominal geometry), ``contact_logit`` (B, N), ``hyper_D`` / ``hyper_T``
        (B, P) predicted weights.
        """
        psi = self.encode_wrench(wrench)
        code = torch.cat([phi, psi], dim=-1)
        x = self.normalise(q)
        dx, hD = self.deform(x, code)
        delta = dx * self.cfg.scale
        sdf = self.object(x + dx) * self.cfg.scale
        logit, hT = self.contact(self.contact_features(x, dx, wrench=wrench), self.contact_code(code, cloud_code))
        return {"sdf": sdf, "delta": delta, "contact_logit": logit.squeeze(-1), "hyper_D": hD, "hyper_T": hT}

    def sdf(self, q: torch.Tensor, phi: torch.Tensor, wrench: torch.Tensor) -> torch.Tensor:
        """The SDF alone (B, N) m at q (B, N, 3): :meth:`forward` without the contact network T.

        What latent inference (Eq. 4.6) and meshing need; about half the cost of the full forward.
        """
        code = torch.cat([phi, self.encode_wrench(wrench)], dim=-1)
        x = self.normalise(q)
        dx, _ = self.deform(x, code)
        return self.object(x + dx) * self.cfg.scale

    def contact_features(self, x: torch.Tensor, dx: torch.Tensor | None = None,
                         code: torch.Tensor | None = None, wrench: torch.Tensor | None = None) -> torch.Tensor:
        """T's input at normalised points x (B, N, 3): x itself (``contact_inputs=point``); x with D's
        displacement dx (computed from ``code`` when not given) and O(x), detached (``geometry``); x with
        its offset p from the line of action of ``wrench`` (B, 6) and |p|, in units of scale (``wrench_line``);
        or those and O(x), detached (``wrench_line_indent``)."""
        if self.cfg.contact_inputs == "point":
            return x
        if self.cfg.contact_inputs.startswith("wrench_line"):
            if wrench is None:
                raise ContactkitError(f"ndcf: contact_inputs={self.cfg.contact_inputs} needs the wrench")
            p = wrench_line_offset(x * self.cfg.scale + self.center, wrench) / self.cfg.scale
            feats = [x, p, p.norm(dim=-1, keepdim=True)]
            if self.cfg.contact_inputs == "wrench_line_indent":
                feats.append(GEOMETRY_GAIN * self.object(x).unsqueeze(-1).detach())
            return torch.cat(feats, dim=-1)
        if dx is None:
            dx, _ = self.deform(x, code)
        nominal = self.object(x).unsqueeze(-1)
        return torch.cat([x, GEOMETRY_GAIN * dx.detach(), GEOMETRY_GAIN * nominal.detach()], dim=-1)

    def contact_logit(self, q: torch.Tensor, phi: torch.Tensor, wrench: torch.Tensor,
                      cloud_code: torch.Tensor | None = None) -> torch.Tensor:
        """The contact logit alone (B, N) at q (B, N, 3): T (with D and O when T reads the geometry)."""
        code = torch.cat([phi, self.encode_wrench(wrench)], dim=-1)
        x = self.normalise(q)
        logit, _ = self.contact(self.contact_features(x, code=code, wrench=wrench),
                                self.contact_code(code, cloud_code))
        return logit.squeeze(-1)

    def contact_code(self, code: torch.Tensor, cloud_code: torch.Tensor | None = None) -> torch.Tensor:
        """What T's hypernetwork reads of a code (φ, ψ) (B, 2L): all of it, or (0, ψ) when
        ``contact_reads_code`` is off; with ``contact_cloud``, followed by the cloud's code c (B, L)."""
        if not self.cfg.contact_reads_code:
            L = self.cfg.latent_dim
            code = torch.cat([torch.zeros_like(code[:, :L]), code[:, L:]], dim=-1)
        if self.cfg.contact_cloud:
            if cloud_code is None:
                raise ContactkitError("ndcf: this model's T reads the partial cloud (contact_cloud=true); "
                                      "pass cloud_code=model.encode_cloud(partial)")
            code = torch.cat([code, cloud_code], dim=-1)
        return code


def wrench_line_offset(q: torch.Tensor, wrench: torch.Tensor) -> torch.Tensor:
    """Offset (B, N, 3) m of points q (B, N, 3) m from the line of action of wrenches (B, 6) [f, τ] in E.

    τ is about E's origin; the line is {r : r × f = τ}, through r0 = f × τ / |f|² along f. For a contact
    whose forces are all parallel it passes through their centre of pressure. The offset is the part of
    q − r0 perpendicular to f; zero where |f| < ``LINE_MIN_FORCE`` (no line).
    """
    f, tau = wrench[:, None, :3], wrench[:, None, 3:]
    f2 = f.pow(2).sum(-1, keepdim=True)
    ok = f2 > LINE_MIN_FORCE ** 2
    f2 = torch.where(ok, f2, torch.ones_like(f2))
    u = f / f2.sqrt()
    v = q - torch.cross(f, tau, dim=-1) / f2
    return torch.where(ok, v - (v * u).sum(-1, keepdim=True) * u, torch.zeros_like(v))


def sdf_gradient(sdf: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """∂sdf/∂q (same shape as q), keeping the graph so losses on it train the networks."""
    (g,) = torch.autograd.grad(sdf.sum(), q, create_graph=True)
    return g


def pretrain_loss(model: NdcfModel, points: torch.Tensor, sdf: torch.Tensor, normals: torch.Tensor,
                  surface: torch.Tensor) -> dict[str, torch.Tensor]:
    """Pretraining of O (4.3.2, 1): L1 on SDF + ξ·(1 − ⟨∇O, n*⟩) on surface points.

    points (B, K, 3) m, sdf (B, K) m, normals (B, K, 3), surface (B, K) bool.
    """
    q = points.detach().requires_grad_(True)
    pred = model.nominal_sdf(q)
    l1 = (pred - sdf).abs().mean()
    g = sdf_gradient(pred, q)
    cos = F.cosine_similarity(g, normals, dim=-1)
    normal = (1 - cos)[surface].mean() if surface.any() else pred.new_zeros(())
    loss = l1 + model.cfg.xi * normal
    return {"loss": loss, "sdf_l1": l1.detach(), "normal": normal.detach()}


def chamfer_torch(a: torch.Tensor, b: torch.Tensor, mask_a: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 4.3 per batch element, mean over the batch: a (B, N, 3), b (B, M, 3); mask_a (B, N) bool."""
    d = torch.cdist(a, b).pow(2)  # (B, N, M)
    if mask_a is None:
        return (d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)).mean()
    big = torch.finfo(d.dtype).max / 4
    ab = (d.min(dim=2).values * mask_a).sum(1) / mask_a.sum(1).clamp(min=1)
    ba = d.masked_fill(~mask_a.unsqueeze(2), big).min(dim=1).values.mean(dim=1)
    return (ab + ba).mean()


def train_loss(model: NdcfModel, batch: Mapping[str, torch.Tensor], phi: torch.Tensor) -> dict[str, torch.Tensor]:
    """L_train of 4.3.2 + L_hyper of 4.4.1 for a batch of trials.

    batch: ``query_points`` (B, N, 3), ``query_sdf`` (B, N), ``surface_points``
    (B, S, 3), ``surface_normals`` (B, S, 3), ``surface_contact`` (B, S) bool,
    ``nominal_points`` (B, K, 3) with ``nominal_surface`` (B, K) (the nominal
    surface cloud P*), ``wrench`` (B, 6); ``partial_points`` (B, P, 3) for a
    ``contact_cloud`` model. phi: (B, L) trial codes.
    """
    cfg = model.cfg
    qo = batch["query_points"]
    qs = batch["surface_points"].detach().requires_grad_(True)
    N, S = qo.shape[1], qs.shape[1]
    # Two passes: the off-surface queries need the SDF and D only; the surface points also need T
    # (the contact BCE is on surface points only) and the input gradient (normal loss), whose
    # double-backward graph is then built over S points instead of N + S.
    psi = model.encode_wrench(batch["wrench"])
    code = torch.cat([phi, psi], dim=-1)
    xo, xs = model.normalise(qo), model.normalise(qs)
    dxo, hD = model.deform(xo, code)
    dxs, _ = model.deform(xs, code)
    sdf_o = model.object(xo + dxo) * cfg.scale
    sdf_s = model.object(xs + dxs) * cfg.scale
    phi_T = phi.detach() if cfg.contact_detach else phi
    if cfg.contact_code_dropout > 0:
        keep = torch.rand(phi.shape[0], 1, device=phi.device) >= cfg.contact_code_dropout
        phi_T = phi_T * keep
    cloud_code = model.encode_cloud(batch["partial_points"]) if cfg.contact_cloud else None
    code_T = model.contact_code(torch.cat([phi_T, psi], dim=-1), cloud_code)
    logit_s, hT = model.contact(model.contact_features(xs, dxs, wrench=batch["wrench"]), code_T)
    logit_s = logit_s.squeeze(-1)
    delta_s = dxs * cfg.scale
    l_sdf = ((sdf_o - batch["query_sdf"]).abs().sum(1) + sdf_s.abs().sum(1)).mean() / (N + S)
    g = sdf_gradient(sdf_s, qs)
    l_normal = (1 - F.cosine_similarity(g, batch["surface_normals"], dim=-1)).mean()
    l_embed = phi.pow(2).sum(dim=-1).mean()
    l_deform = (dxo.pow(2).sum(dim=-1).sum(1) + dxs.pow(2).sum(dim=-1).sum(1)).mean() / (N + S) * cfg.scale ** 2
    undeformed = qs + delta_s  # P: surface points moved back to the nominal geometry
    nominal = batch["nominal_points"]
    mask = batch["nominal_surface"]
    l_chamfer = chamfer_torch(nominal, undeformed, mask_a=mask)
    l_contact = F.binary_cross_entropy_with_logits(logit_s, batch["surface_contact"].float())
    l_hyper = hD.pow(2).mean() + hT.pow(2).mean()
    loss = (l_sdf + cfg.xi * l_normal + cfg.alpha * l_embed + cfg.beta * l_deform
            + cfg.omega * l_chamfer + cfg.gamma * l_contact + cfg.zeta * l_hyper)
    # Chamfer and deformation are in m²; logged in mm² so they read like Table 4.1.
    return {"loss": loss, "sdf_l1": l_sdf.detach(), "normal": l_normal.detach(), "embedding": l_embed.detach(),
            "deform_mm2": l_deform.detach() * 1e6, "chamfer_mm2": l_chamfer.detach() * 1e6,
            "contact_bce": l_contact.detach(), "hyper": l_hyper.detach(), "sdf_o_l1": (sdf_o - batch["query_sdf"]).abs().mean().detach()}


def infer_latent(model: NdcfModel, partial: torch.Tensor, wrench: torch.Tensor, mask: torch.Tensor | None = None,
                 steps: int | None = None, lr: float | None = None, eta: float | None = None,
                 generator: torch.Generator | None = None, init: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 4.6, batched: the codes φ (B, L) that put the partial points on the zero level set.

    partial: (B, P, 3) m in E (pad ragged clouds and pass ``mask`` (B, P) bool);
    wrench: (B, 6). Minimises mean |s| over the points + η‖φ‖² with Adam
    (Eq. 4.6 writes O(·); its intent, points *on* the surface, needs |O(·)|).
    Network weights are not changed. The codes start from ``init`` (B, L) when given, else from
    N(0, code_init_std²) drawn with ``generator``; each trial's code is optimised independently of the
    others' (Adam is per element), so a batch gives each trial's own result.
    """
    cfg = model.cfg
    steps = cfg.infer_steps if steps is None else steps
    lr = cfg.infer_lr if lr is None else lr
    eta = cfg.eta if eta is None else eta
    B = partial.shape[0]
    if init is not None:
        phi = init.detach().clone().to(partial.device)
    else:
        phi = torch.randn(B, cfg.latent_dim, generator=generator, device=partial.device) * cfg.code_init_std
    phi.requires_grad_(True)
    opt = torch.optim.Adam([phi], lr=lr)
    w = mask.float() if mask is not None else torch.ones(partial.shape[:2], device=partial.device)
    req = [p.requires_grad for p in model.parameters()]
    for p in model.parameters():
        p.requires_grad_(False)
    try:
        for _ in range(steps):
            opt.zero_grad(set_to_none=True)
            sdf = model.sdf(partial, phi, wrench)
            per = (sdf.abs() * w).sum(1) / w.sum(1).clamp(min=1)
            loss = (per + eta * phi.pow(2).sum(-1)).sum()  # sum: each trial's code has its own gradient
            loss.backward()
            opt.step()
    finally:
        for p, r in zip(model.parameters(), req):
            p.requires_grad_(r)
    return phi.detach()


# Points per network call when evaluating a field without gradients. The activations of a chunk
# (chunk x 256 floats per layer, 4 MB here) stay in cache; on this 2-core machine 4096 points per
# call evaluate about 1.8x faster than 65536 (benchmarks/bench_ndcf.py), with identical values.
EVAL_CHUNK = 4096


@torch.no_grad()
def _eval_field(fn, pts: np.ndarray, chunk: int = EVAL_CHUNK) -> np.ndarray:
    """``fn(q (1, n, 3) float32 tensor) -> (1, n)`` over ``pts`` (N, 3) in chunks; float32 (N,)."""
    out = []
    for s in range(0, len(pts), chunk):
        q = torch.as_tensor(pts[s:s + chunk], dtype=torch.float32).unsqueeze(0)
        out.append(fn(q)[0].numpy())
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def _eval_sdf(model: NdcfModel, pts: np.ndarray, phi: torch.Tensor, wrench: torch.Tensor,
              chunk: int = EVAL_CHUNK) -> np.ndarray:
    return _eval_field(lambda q: model.sdf(q, phi[None], wrench[None]), pts, chunk)


def _level_sizes(resolution: int, coarse: int) -> list[int]:
    """Grid sizes from fine to coarse: ``resolution``, then halved until ``coarse`` times sparser."""
    sizes = [resolution]
    while coarse > 1:
        nxt = (sizes[-1] - 1) // 2 + 1
        if nxt < max(4.0, resolution / coarse):
            break
        sizes.append(nxt)
    return sizes


def _cells_to_fix(vol: np.ndarray, exact: np.ndarray) -> np.ndarray:
    """Grid points that are corners of a sign-changing cell with at least one non-exact corner, not yet exact."""
    neg = vol < 0
    corners = [(slice(a, vol.shape[0] - 1 + a), slice(b, vol.shape[1] - 1 + b), slice(c, vol.shape[2] - 1 + c))
               for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    any_neg = np.zeros(tuple(d - 1 for d in vol.shape), bool)
    all_neg = np.ones_like(any_neg)
    all_exact = np.ones_like(any_neg)
    for sl in corners:
        any_neg |= neg[sl]
        all_neg &= neg[sl]
        all_exact &= exact[sl]
    bad = any_neg & ~all_neg & ~all_exact
    out = np.zeros(vol.shape, bool)
    for sl in corners:
        out[sl] |= bad
    return out & ~exact


def extract_mesh(model: NdcfModel, phi: torch.Tensor, wrench: torch.Tensor, lo, hi, resolution: int = 64,
                 coarse: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Zero level set of one trial's SDF by marching cubes on a ``resolution``³ grid over [lo, hi] (m, E).

    Coarse to fine: the SDF is evaluated on a grid ``coarse`` times sparser,
    then the grid is doubled level by level (16³ → 32³ → 64³ for the
    defaults); at each level the values are interpolated (trilinear) from the
    level below and the SDF is evaluated exactly where the interpolated value
    is within ``e`` of zero, where its sign may be wrong (e the interpolation
    error allowance: ``h_prev/2`` at the first refinement, then 3/4 of the
    largest error the previous level measured between its interpolated and
    exact values), then at every corner of a cell whose corners change sign
    but are not all exact yet, until none is left. Marching cubes thus places
    every vertex from exact values, and an interpolated value keeps its sign
    wherever it is more than the allowance from zero, so the mesh is the
    dense grid's at a fraction of the evaluations. ``coarse=1`` evaluates the
    dense grid.
    phi: (L,), wrench: (6,). Returns vertices (V, 3) float64 m and faces (F, 3) int64,
    outward (empty arrays when the field has no zero crossing).
    """
    from skimage.measure import marching_cubes

    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    sizes = _level_sizes(resolution, coarse)

    def grid(n):
        axes = [np.linspace(lo[i], hi[i], n) for i in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    n = sizes[-1]
    vol = _eval_sdf(model, grid(n), phi, wrench).reshape(n, n, n)
    err = None  # largest interpolation error seen at the last level, m
    for n_fine in reversed(sizes[:-1]):
        h_prev = float(((hi - lo) / (n - 1)).max())
        step = (hi - lo) / (n_fine - 1)
        up = F.interpolate(torch.as_tensor(vol)[None, None], size=(n_fine,) * 3, mode="trilinear",
                           align_corners=True)[0, 0].numpy()
        # Interpolation error allowance: h_prev/2 a priori; once a level has measured its error, the
        # next (half the spacing) gets 3/4 of it (the error shrinks at least linearly with h).
        allow = 0.5 * h_prev if err is None else min(0.5 * h_prev, 0.75 * err)
        # Exact values where the interpolated sign may be wrong (|s| < allowance) ...
        band = np.abs(up) < allow
        exact_mask = band.copy()
        idx = np.argwhere(band)
        guess = up[band]
        up[band] = exact = _eval_sdf(model, lo + idx * step, phi, wrench)
        err = float(np.abs(exact - guess).max()) if len(exact) else 0.0
        # ... then at every corner of a cell whose corners change sign and are not all exact yet
        # (what marching cubes interpolates the vertices from), until there is none left.
        for _ in range(8):
            fix = _cells_to_fix(up, exact_mask)
            if not fix.any():
                break
            idx = np.argwhere(fix)
            up[fix] = _eval_sdf(model, lo + idx * step, phi, wrench)
            exact_mask |= fix
        vol, n = up, n_fine
    step = (hi - lo) / (resolution - 1)
    if not (vol.min() < 0 < vol.max()):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=tuple(step))
    # With the grid indexed (x, y, z), skimage's faces already wind right-handed
    # outwards (towards increasing SDF): the test checks the mesh volume is positive.
    return verts + lo, faces.astype(np.int64)


@torch.no_grad()
def contact_patch(model: NdcfModel, phi: torch.Tensor, wrench: torch.Tensor, vertices: np.ndarray,
                  faces: np.ndarray, n_samples: int = 20_000, eps: float | None = None,
                  rng: np.random.Generator | int = 0, return_samples: bool = False,
                  cloud_code: torch.Tensor | None = None) -> tuple[np.ndarray, ...]:
    """Eq. 4.2: points sampled on the predicted surface whose contact probability exceeds ε.

    cloud_code: (L,) the partial cloud's code, for a ``contact_cloud`` model.

    Returns the patch (M, 3) float64 m in E and the probabilities of all
    ``n_samples`` surface samples (n,); with ``return_samples`` also the samples (n, 3).
    """
    from contactkit.geometry.sdf import sample_surface

    eps = model.cfg.contact_threshold if eps is None else eps
    if len(faces) == 0:
        return (np.zeros((0, 3)), np.zeros(0)) + ((np.zeros((0, 3)),) if return_samples else ())
    pts, _ = sample_surface(vertices, faces, n_samples, rng)
    cc = None if cloud_code is None else cloud_code[None]
    prob = _eval_field(lambda q: torch.sigmoid(model.contact_logit(q, phi[None], wrench[None], cc)), pts)
    return (pts[prob > eps], prob) + ((pts,) if return_samples else ())
