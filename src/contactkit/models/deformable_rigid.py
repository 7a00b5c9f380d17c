"""Learned block motion and tool contact for a deformable tool pushing a rigid block (thesis 5.3.1).

The encoder E reads, at step t and in the wrist frame E_t, the tool's segmented partial cloud (a
PointNet), the block's vertices posed at the tracked pose with their table-contact flags (a second
PointNet on the |V|x4 set, so one encoder serves blocks of any vertex count), the block's mass m^e and
friction mu^e and gravity m^e g in E_t; an MLP fuses them into the latent l_t. The latent dynamics
D rolls it forward with the commanded actions, ``l_{t+1} = D(l_t, a_t)`` (Eq. 5.1); the motion head M
gives the block's motion ``Δq`` (translation + axis-angle rotation, Eq. 5.2) and the tool head T the
summary contact point and force ``(p_tool, f_tool)`` (Eq. 5.3).

Indexing (the thesis writes ``Δq_t = M(l_t)`` and leaves open which latent holds the motion t -> t+1):
the motion of transition i -> i+1 is decoded from ``l_{i+1}``, the latent after action ``a_i``, since
``l_i`` has not seen that action; the tool contact of step i from ``l_i`` (step 0 from the encoding).

Variants (``env``): ``cqp`` (the method) recovers the table forces with the relaxed contact QP
(:mod:`contactkit.models.cqp`) from the predicted pose and tool contact, at evaluation; ``mlp`` (the
baseline of 5.5.1.3) adds a head on l_t that predicts a force at every candidate vertex, trained with
the rest; the predicted motion then says which candidates touch the table. :class:`RigidBaseline`
(5.5.1.2) moves the block rigidly with the commanded wrist and learns nothing.

Poses (docs/deformable-rigid.md, "Labels"): ``Δq_i = [R_EW(i)(p_WB(i+1) - p_WB(i)),
R_EW(i) rotvec(R_WB(i+1) R_WB(i)^T)]``, composed back by :func:`compose_block_poses`. Inputs and outputs
of every public method are SI; normalisation by the dataset's statistics happens inside the module
(buffers set by :meth:`DeformableRigidModel.set_normalization`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import SchemaError
from contactkit.geometry.so3_torch import exp_so3, invert_pose, log_so3
from contactkit.models.contact_dynamics.geometry import propagate_poses
from contactkit.models.pointnet import PointNetEncoder, mlp

ENVS = ("cqp", "mlp")

#: Normalised quantities: name -> channels (stats.json field of the same name).
NORM_KEYS = {"tool_points": 3, "object_vertices": 3, "gravity": 3, "mass": 1, "friction": 1, "action": 6,
             "delta_q": 6, "tool_point": 3, "tool_force": 3, "env_forces": 3}

#: Keys of a training batch (the ``deformable_rigid`` dataset kind; T the horizon, V the padded vertices).
BATCH_FIELDS: dict[str, str] = {
    "tool_points": "(B, T+1, P, 3) m, tool partial cloud in E_t",
    "object_vertices": "(B, T+1, V, 4) [m, m, m, flag] block vertices in E_t and their table contact",
    "n_vertices": "(B,) real rows of object_vertices",
    "mass": "(B,) kg", "friction": "(B,)", "gravity": "(B, T+1, 3) N, m·g in E_t",
    "action": "(B, T, 6) [m, rad] command t -> t+1 in E_t",
    "delta_q": "(B, T, 6) [m, rad] block motion t -> t+1 in E_t",
    "tool_point": "(B, T+1, 3) m", "tool_force": "(B, T+1, 3) N",
    "env_forces": "(B, T+1, V, 3) N table force per vertex, NaN where absent (env=mlp only)",
}


@dataclass
class DeformableRigidConfig:
    """Architecture, loss weights and variant of the chapter V model (5.3.1; sizes: chapter III's A.1)."""

    env: str = "cqp"
    """cqp: table forces from the relaxed contact QP at evaluation (the method) | mlp: a head predicting a
    force at every candidate vertex, trained jointly (the 5.5.1.3 baseline)."""
    latent: int = 128
    """Size of the latent l_t (A.1's z)."""
    tool_embed: int = 64
    """Embedding of the tool cloud's PointNet."""
    vertex_embed: int = 64
    """Embedding of the vertex set's PointNet (|V|x4 input)."""
    action_embed: int = 64
    """Action embedding read by D (one linear layer + ReLU from the 6-vector)."""
    pointnet_widths: tuple[int, ...] = (64, 128, 256)
    """Per-point MLP widths of both PointNets before max-pooling."""
    pointnet_head: tuple[int, ...] = (128,)
    """Hidden widths after pooling, to each PointNet's embedding."""
    fuse_hidden: tuple[int, ...] = (128,)
    """Hidden widths of E's fusing MLP ([tool, vertices, m, mu, g] -> ... -> latent)."""
    dynamics_hidden: tuple[int, ...] = (256, 128)
    """Hidden widths of D ([l_t, action embedding] -> ... -> latent)."""
    motion_hidden: tuple[int, ...] = (128, 64)
    """Hidden widths of the motion head M (latent -> ... -> 6)."""
    tool_hidden: tuple[int, ...] = (128, 64)
    """Hidden widths of the tool head T (latent -> ... -> 6 = p_tool, f_tool)."""
    env_hidden: tuple[int, ...] = (128, 64)
    """Hidden widths of the env=mlp force head (latent -> ... -> max_vertices x 3)."""
    max_vertices: int = 16
    """Candidate vertices of the env=mlp head: the dataset's padded |V| (``samples.max_vertices``)."""
    horizon: int = 4
    """Training rollout horizon T (5.4.2: 4)."""
    alpha: float = 1.0
    """Eq. 5.4 weight of the tool contact point term."""
    beta: float = 1.0
    """Eq. 5.4 weight of the tool force term."""
    gamma: float = 0.1
    """Eq. 5.5 weight of the latent consistency term ‖l*_i - l_i‖²."""
    zeta: float = 1e-3
    """Eq. 5.5 weight of the latent scale term ‖l_i‖₂."""
    env_weight: float = 1.0
    """Weight of the env=mlp head's per-vertex force term (the thesis gives none)."""
    loss_space: str = "normalized"
    """Squared errors on dataset-normalised values | si (metres, N, rad: Δq terms in m² vanish beside N²)."""
    latent_stop_grad: bool = False
    """Detach the encoded targets l*_i in the latent term (the thesis, like chapter III, does not)."""

    def __post_init__(self) -> None:
        for name in ("pointnet_widths", "pointnet_head", "fuse_hidden", "dynamics_hidden", "motion_hidden",
                     "tool_hidden", "env_hidden"):
            value = getattr(self, name)
            if isinstance(value, (int, str)) or not all(isinstance(w, int) and w > 0 for w in value):
                raise SchemaError(f"DeformableRigidConfig.{name}: need a sequence of positive ints, got {value!r}")
            setattr(self, name, tuple(value))
        if not self.pointnet_widths:
            raise SchemaError("DeformableRigidConfig.pointnet_widths: need at least one per-point layer")
        if self.env not in ENVS:
            raise SchemaError(f"DeformableRigidConfig.env: {self.env!r} is not one of {ENVS}")
        for name in ("latent", "tool_embed", "vertex_embed", "action_embed", "max_vertices", "horizon"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise SchemaError(f"DeformableRigidConfig.{name}: need a positive int, got {value!r}")
        for name in ("alpha", "beta", "gamma", "zeta", "env_weight"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0):
                raise SchemaError(f"DeformableRigidConfig.{name}: need a weight >= 0, got {value!r}")
        if self.loss_space not in ("normalized", "si"):
            raise SchemaError(f"DeformableRigidConfig.loss_space: {self.loss_space!r} is not normalized | si")

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for tuples) for checkpoints and ``config.json``."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any] | None, ignore_unknown: bool = False) -> "DeformableRigidConfig":
        """From a plain mapping (lists for tuples); unknown keys raise SchemaError unless ``ignore_unknown``."""
        return _from_mapping(cls, d, what="DeformableRigidConfig", error=SchemaError, tuples=True,
                             ignore_unknown=ignore_unknown)


class DeformableRigidModel(nn.Module):
    """E, D, M, T (and the env=mlp head) of thesis 5.3.1. No batch norm: a batch equals a loop."""

    def __init__(self, cfg: DeformableRigidConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or DeformableRigidConfig()
        self.tool_pointnet = PointNetEncoder(cfg.tool_embed, cfg.pointnet_widths, cfg.pointnet_head, in_dim=3)
        self.vertex_pointnet = PointNetEncoder(cfg.vertex_embed, cfg.pointnet_widths, cfg.pointnet_head, in_dim=4)
        self.fuse = mlp(cfg.tool_embed + cfg.vertex_embed + 5, cfg.fuse_hidden, cfg.latent)
        self.action_mlp = mlp(6, (), cfg.action_embed, final_activation=True)
        self.dynamics = mlp(cfg.latent + cfg.action_embed, cfg.dynamics_hidden, cfg.latent)
        self.motion_head = mlp(cfg.latent, cfg.motion_hidden, 6)
        self.tool_head = mlp(cfg.latent, cfg.tool_hidden, 6)
        self.env_head = mlp(cfg.latent, cfg.env_hidden, 3 * cfg.max_vertices) if cfg.env == "mlp" else None
        for key, n in NORM_KEYS.items():
            self.register_buffer(f"{key}_mean", torch.zeros(n))
            self.register_buffer(f"{key}_std", torch.ones(n))

    # -- normalisation -------------------------------------------------------

    def set_normalization(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Per-channel mean/std from ``stats.json``'s ``fields`` (or the whole document).

        ``object_vertices`` uses its xyz channels (the contact flag stays 0/1). Each group of three
        channels (a translation, a rotation) gets a std of at least 1 % of its largest one: a planar
        dataset's out-of-plane channels have a std of ~1e-18, and dividing by it would blow up noise.
        A group that is zero throughout keeps std 1.
        """
        if isinstance(stats.get("fields"), Mapping):
            stats = stats["fields"]
        for key, n in NORM_KEYS.items():
            if key not in stats:
                raise SchemaError(f"DeformableRigidModel.set_normalization: no stats for {key!r}")
            entry = stats[key]
            if any(v is None for v in (*entry["mean"], *entry["std"])):
                raise SchemaError(f"set_normalization: stats of {key!r} are empty (was the train split empty?)")
            mean = torch.as_tensor(entry["mean"], dtype=torch.float64).reshape(-1)[:n]
            std = torch.as_tensor(entry["std"], dtype=torch.float64).reshape(-1)[:n]
            if mean.numel() != n or not (torch.isfinite(mean).all() and torch.isfinite(std).all()):
                raise SchemaError(f"set_normalization: {key!r} needs {n} finite channels of mean/std")
            for g in range(0, n, 3):
                block = std[g:g + 3]
                top = float(block.max())
                std[g:g + 3] = block.clamp(min=0.01 * top) if top > 0 else torch.ones_like(block)
            getattr(self, f"{key}_mean").copy_(mean.float())
            getattr(self, f"{key}_std").copy_(std.float())

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """SI -> normalised (last axis = the key's channels)."""
        return (x - getattr(self, f"{key}_mean")) / getattr(self, f"{key}_std")

    def denormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """Normalised -> SI; inverse of :meth:`normalize`."""
        return x * getattr(self, f"{key}_std") + getattr(self, f"{key}_mean")

    # -- E, D, M, T -----------------------------------------------------------

    def encode(self, tool_points: torch.Tensor, object_vertices: torch.Tensor, mass: torch.Tensor,
               friction: torch.Tensor, gravity: torch.Tensor) -> torch.Tensor:
        """l = E(P_tool, V̂, m, mu, g).

        tool_points (B, P, 3) m and object_vertices (B, V, 4) [m, flag], both in E_t (padding rows repeat a
        real vertex); mass (B,) kg; friction (B,); gravity (B, 3) N in E_t. Returns (B, latent).
        """
        if object_vertices.ndim != 3 or object_vertices.shape[-1] != 4:
            raise SchemaError(f"encode: object_vertices must be (B, V, 4), got {tuple(object_vertices.shape)}")
        pts = self.normalize("tool_points", tool_points.float())
        verts = torch.cat([self.normalize("object_vertices", object_vertices[..., :3].float()),
                           object_vertices[..., 3:].float()], dim=-1)
        extra = torch.cat([self.normalize("mass", mass.float().reshape(-1, 1)),
                           self.normalize("friction", friction.float().reshape(-1, 1)),
                           self.normalize("gravity", gravity.float())], dim=-1)
        return self.fuse(torch.cat([self.tool_pointnet(pts), self.vertex_pointnet(verts), extra], dim=-1))

    def step(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Eq. 5.1: l_{t+1} = D(l_t, a_t); latent (B, L), action (B, 6) [m, rad] in E_t."""
        za = self.action_mlp(self.normalize("action", action.float()))
        return self.dynamics(torch.cat([latent, za], dim=-1))

    def motion(self, latent: torch.Tensor) -> torch.Tensor:
        """Eq. 5.2: Δq (…, 6) [m, rad] of the transition into the latent's step, in the frame before it."""
        return self.denormalize("delta_q", self.motion_head(latent))

    def tool(self, latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 5.3: (p_tool (…, 3) m, f_tool (…, 3) N) in the latent's E_t."""
        out = self.tool_head(latent)
        return self.denormalize("tool_point", out[..., :3]), self.denormalize("tool_force", out[..., 3:])

    def env_forces(self, latent: torch.Tensor) -> torch.Tensor:
        """env=mlp: a table force (…, max_vertices, 3) N at every candidate vertex, in E_t."""
        if self.env_head is None:
            raise SchemaError("env_forces: the model has no force head (model.env=cqp; the CQP gives them)")
        out = self.env_head(latent).unflatten(-1, (self.cfg.max_vertices, 3))
        return self.denormalize("env_forces", out)

    def rollout(self, latent0: torch.Tensor, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """Unroll D over ``actions`` (B, T, 6) from l_0 (B, L).

        Returns ``latent`` (B, T+1, L), ``delta_q`` (B, T, 6) (transition i -> i+1, from l_{i+1}),
        ``tool_point`` / ``tool_force`` (B, T+1, 3) and, with env=mlp, ``env_forces`` (B, T+1, V, 3).
        """
        latents = [latent0]
        for i in range(actions.shape[1]):
            latents.append(self.step(latents[-1], actions[:, i]))
        lat = torch.stack(latents, dim=1)
        p, f = self.tool(lat)
        out = {"latent": lat, "delta_q": self.motion(lat[:, 1:]), "tool_point": p, "tool_force": f}
        if self.env_head is not None:
            out["env_forces"] = self.env_forces(lat)
        return out

    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Encode step 0 of a batch (:data:`BATCH_FIELDS`) and roll out its actions."""
        l0 = self.encode(batch["tool_points"][:, 0], batch["object_vertices"][:, 0], batch["mass"],
                         batch["friction"], batch["gravity"][:, 0])
        return self.rollout(l0, batch["action"])


def deformable_rigid_loss(model: DeformableRigidModel, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Eq. 5.4 + Eq. 5.5 over one batch (fields: :data:`BATCH_FIELDS`).

    L = sum_i ‖Δq*_i - Δq_i‖² + α‖p*_i - p_i‖² + β‖f*_i - f_i‖²  +  sum_i γ‖l*_i - l_i‖² + ζ‖l_i‖₂

    Conventions (the thesis leaves these open): squared norms over a quantity's components, averaged over
    the batch and summed over the steps; Δq over the T transitions, the tool terms over steps 0..T
    (step 0 decoded from the encoding); the latent term over steps 1..T with l*_i = E(observation i), as
    a mean over the latent's components (chapter III's convention, so γ does not scale with its size),
    gradients through both sides unless ``latent_stop_grad``; the scale term on l_0..l_T. With
    ``loss_space=normalized`` every regression is compared on dataset-normalised values. env=mlp adds
    ``env_weight`` times the per-vertex force term: squared error at every real vertex (zero force where
    the vertex is off the table), padding rows excluded, averaged over the real vertices.

    Returns unweighted ``motion``, ``tool_point``, ``tool_force``, ``latent``, ``latent_norm`` (and
    ``env_force``) and the weighted total ``loss``.
    """
    cfg = model.cfg
    missing = [k for k in ("tool_points", "object_vertices", "mass", "friction", "gravity", "action", "delta_q",
                           "tool_point", "tool_force") if k not in batch]
    if cfg.env == "mlp":
        missing += [k for k in ("env_forces", "n_vertices") if k not in batch]
    if missing:
        raise SchemaError(f"deformable_rigid_loss: batch lacks {missing}")
    B, T1 = batch["tool_points"].shape[:2]
    if batch["action"].shape[:2] != (B, T1 - 1):
        raise SchemaError(f"deformable_rigid_loss: action must be (B={B}, T={T1 - 1}, 6), "
                          f"got {tuple(batch['action'].shape)}")
    flat = lambda k: batch[k].flatten(0, 1)  # noqa: E731
    rep = lambda k: batch[k].float()[:, None].expand(B, T1).reshape(-1)  # noqa: E731
    l_enc = model.encode(flat("tool_points"), flat("object_vertices"), rep("mass"), rep("friction"),
                         flat("gravity")).unflatten(0, (B, T1))
    out = model.rollout(l_enc[:, 0], batch["action"].float())

    def sq(key: str, pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
        true = true.to(pred.dtype)
        if cfg.loss_space == "normalized":
            pred, true = model.normalize(key, pred), model.normalize(key, true)
        return ((pred - true) ** 2).sum(-1)

    terms = {
        "motion": sq("delta_q", out["delta_q"], batch["delta_q"]).mean(0).sum(),
        "tool_point": sq("tool_point", out["tool_point"], batch["tool_point"]).mean(0).sum(),
        "tool_force": sq("tool_force", out["tool_force"], batch["tool_force"]).mean(0).sum(),
    }
    target = l_enc[:, 1:].detach() if cfg.latent_stop_grad else l_enc[:, 1:]
    terms["latent"] = ((out["latent"][:, 1:] - target) ** 2).mean(-1).mean(0).sum()
    terms["latent_norm"] = out["latent"].norm(dim=-1).mean(0).sum()
    loss = (terms["motion"] + cfg.alpha * terms["tool_point"] + cfg.beta * terms["tool_force"]
            + cfg.gamma * terms["latent"] + cfg.zeta * terms["latent_norm"])
    if cfg.env == "mlp":
        V = batch["env_forces"].shape[2]
        if V != cfg.max_vertices:
            raise SchemaError(f"deformable_rigid_loss: the data pads to {V} vertices, model.max_vertices is "
                              f"{cfg.max_vertices}")
        real = (torch.arange(V, device=batch["n_vertices"].device)[None] < batch["n_vertices"][:, None])
        real = real[:, None].expand(B, T1, V).to(out["env_forces"].dtype)
        err = sq("env_forces", out["env_forces"], batch["env_forces"].nan_to_num(0.0))  # (B, T1, V)
        terms["env_force"] = ((err * real).sum(-1) / real.sum(-1).clamp(min=1.0)).mean(0).sum()
        loss = loss + cfg.env_weight * terms["env_force"]
    terms["loss"] = loss
    return terms


# --------------------------------------------------------------------------- poses


def compose_block_poses(X_WB0: torch.Tensor, X_WE: torch.Tensor, delta_q: torch.Tensor) -> torch.Tensor:
    """Block poses from motions: X_WB0 (B, 4, 4), wrist poses X_WE (B, ≥T, 4, 4) of steps 0..T-1 (the frames
    the Δq are in), delta_q (B, T, 6) -> X_WB (B, T+1, 4, 4), float64.

    ``p_WB(i+1) = p_WB(i) + R_WE(i) Δp_i``, ``R_WB(i+1) = R_WE(i) exp(ω_i) R_EW(i) R_WB(i)``.
    """
    X = [X_WB0.double()]
    dq = delta_q.double()
    for i in range(dq.shape[1]):
        R_WE = X_WE[:, i, :3, :3].double()
        nxt = torch.zeros_like(X[-1])
        nxt[:, :3, :3] = R_WE @ exp_so3(dq[:, i, 3:]) @ R_WE.transpose(-1, -2) @ X[-1][:, :3, :3]
        nxt[:, :3, 3] = X[-1][:, :3, 3] + (R_WE @ dq[:, i, :3, None]).squeeze(-1)
        nxt[:, 3, 3] = 1.0
        X.append(nxt)
    return torch.stack(X, dim=1)


def delta_q_from_poses(X_WE: torch.Tensor, X_WB: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`compose_block_poses`: X_WE (B, ≥T, 4, 4), X_WB (B, T+1, 4, 4) -> Δq (B, T, 6)."""
    T = X_WB.shape[1] - 1
    R_EW = X_WE[:, :T, :3, :3].double().transpose(-1, -2)
    X_WB = X_WB.double()
    dp = (R_EW @ (X_WB[:, 1:, :3, 3] - X_WB[:, :-1, :3, 3])[..., None]).squeeze(-1)
    w = log_so3(X_WB[:, 1:, :3, :3] @ X_WB[:, :-1, :3, :3].transpose(-1, -2))
    return torch.cat([dp, (R_EW @ w[..., None]).squeeze(-1)], dim=-1)


def commanded_wrist_poses(X_WE0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Wrist poses the commands lead to: X_WE0 (B, 4, 4), actions (B, T, 6) -> (B, T+1, 4, 4) float64.

    ``X_WE(i+1) = X_WE(i) T(a_i)``: what a predictor knows of the future wrist (the sponge's compliance,
    not the wrist's, is what the model learns).
    """
    return propagate_poses(X_WE0.double(), actions.double(), None)


class RigidBaseline(nn.Module):
    """The block moves rigidly with the tool (thesis 5.5.1.2): no training, no collisions.

    The wrist follows its commands and the block keeps its pose in the wrist frame:
    ``X_WB(i) = X_WE(i) X_WE(0)^-1 X_WB(0)``.
    """

    def predict(self, X_WE0: torch.Tensor, X_WB0: torch.Tensor, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """X_WE0, X_WB0 (B, 4, 4), actions (B, T, 6) -> ``X_WE``, ``X_WB`` (B, T+1, 4, 4), ``delta_q`` (B, T, 6)."""
        X_WE = commanded_wrist_poses(X_WE0, actions)
        X_EB = invert_pose(X_WE0.double()) @ X_WB0.double()
        X_WB = X_WE @ X_EB[:, None]
        return {"X_WE": X_WE, "X_WB": X_WB, "delta_q": delta_q_from_poses(X_WE, X_WB)}
