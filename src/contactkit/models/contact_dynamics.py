"""Contact-feature dynamics models of thesis chapter III (3.3.1, 3.4.2, A.1).

The contact feature of a deforming tool pressed on a table is a binary contact
``c_b``, a contact line ``c_l`` (2 endpoints x 3, metres) and the end-effector
wrench ``c_w`` (6, N and N·m). A model encodes the current observation
(tool point cloud and the last four wrenches, both in the *current*
end-effector frame E) into a latent ``z``, unrolls commanded actions in latent
space, and decodes the contact feature at every step in that step's own
end-effector frame E_t. It also predicts the action offset ``Δa_{t+1}``
between commanded and realised motion, so the frames can be propagated:

    X_WE(t+1) = X_WE(t) · T(a_t) · T(Δa_{t+1})            (3.3.1)

with ``T`` from :mod:`contactkit.geometry.so3_torch` (a = [translation m,
axis-angle rad], in the frame E_t). A line predicted at step t is therefore
only as good in the world as the propagated pose it is expressed in: the
"No Offset" ablation predicts lines in E_t fine but places E_t wrongly, which
is what measuring line error in W (:func:`line_error_world`) exposes.

Contents:

- :class:`ContactDynamicsConfig`, :class:`ContactDynamicsModel`: the learned
  family, variants ``full``, ``no_offset`` and ``vision_only`` (3.4.3).
- :func:`contact_dynamics_loss`: Eq. 3.2.
- :class:`RigidBaseline`: the rigid-body baseline of 3.4.2 behind the same
  ``encode`` / ``unroll`` planning interface the MPPI controller uses.
- helpers: :func:`propagate_poses`, :func:`line_to_world`,
  :func:`line_distance`, :func:`line_error_world`,
  :func:`realised_action_offset`.

Units: inputs and outputs of every public method are SI (metres, N, N·m,
radians). Normalisation by dataset statistics happens inside the module
(buffers set by :meth:`ContactDynamicsModel.set_normalization`), so an exported
module takes SI inputs. ``decode`` returns the contact as a *logit*; use
:meth:`ContactDynamicsModel.contact_prob` or ``torch.sigmoid`` for the
likelihood the thesis thresholds (psi = 0.45 in MPPI).

Planning interface (what :class:`contactkit.models.mppi.MPPIController`
needs; both the learned model and the rigid baseline implement it):

- ``encode(points (B,P,3), wrench_hist (B,H,6)) -> state (B, ...)`` (models with
  ``prev_step`` also take ``prev_wrench`` and ``prev_action``, each (B,6))
- ``unroll(state, actions (B,T,6), X_WE0 (B,4,4) | None) -> dict`` with at
  least ``contact_prob`` (B,T+1), ``line_W`` (B,T+1,2,3) and ``X_WE``
  (B,T+1,4,4) when ``X_WE0`` is given.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError, SchemaError
from contactkit.geometry.so3_torch import action_to_pose, exp_so3, invert_pose, pose_to_action, transform_points
from contactkit.models.pointnet import PointNetEncoder, mlp

VARIANTS = ("full", "no_offset", "vision_only")

# Keys of a training batch for :func:`contact_dynamics_loss`; T is the rollout
# horizon, so there are T+1 observations and T actions per example.
BATCH_FIELDS: dict[str, str] = {
    "points": "(B, T+1, P, 3) float32 m, tool cloud in E_t (clipped box around E)",
    "wrench_hist": "(B, T+1, H, 6) float32 N, N·m in E_t, last H wrenches after the previous action",
    "action": "(B, T, 6) float32 commanded a_t = [m, rad] in E_t (X_WE(t) · T(a_t) is the command)",
    "delta_a": "(B, T, 6) float32 realised offset Δa_{t+1}, see realised_action_offset",
    "contact": "(B, T+1) bool/float c_b",
    "line": "(B, T+1, 2, 3) float32 m contact line in E_t (endpoints in canonical order by y)",
    "wrench": "(B, T+1, 6) float32 N, N·m in E_t, the contact-state wrench c_w",
    "X_WE": "(B, T+1, 4, 4) float64 realised poses (optional; metrics only)",
    "clearance": "(B, T+1) float32 m scan-labelled tool clearance, NaN unknown (needed by clearance_label_weight)",
    "prev_wrench": "(B, T+1, 6) float32 N, N·m: newest wrench before the previous command (needed by prev_step)",
    "prev_action": "(B, T+1, 6) float32 previous commanded motion a_{t-1} in E_{t-1} (needed by prev_step)",
}


@dataclass
class ContactDynamicsConfig:
    """Architecture, loss weights and variant of the chapter III model (defaults: thesis A.1, 3.4.3)."""

    variant: str = "full"
    """full | no_offset (no Δa head, frames propagate by commands only) | vision_only (no wrench input MLP)."""
    n_points: int = 512
    """Points per input cloud the data is resampled to (the encoder itself accepts any P >= 1)."""
    resample_points: bool = False
    """Encode ``n_points`` of a cloud that holds more (shards written with a larger ``samples.n_points``).
    In training mode each batch draws a fresh random subset of every cloud: a PointNet that sees the same
    points of a window every epoch can learn them by heart. In eval mode (validation, eval, planning) the
    subset is evenly strided, so results do not depend on a draw. Clouds of at most ``n_points`` pass as
    they are. False: every point of the cloud is encoded (A.1 does not say)."""
    n_wrench_hist: int = 4
    """Number H of past wrenches in the tactile input h_0 (H x 6)."""
    prev_step: bool = False
    """The wrench MLP also reads the step before: the newest wrench before the previous command and the
    previous commanded motion a_{t-1} (batch fields ``prev_wrench``, ``prev_action``). How the wrench
    changed under a known motion tells how stiff the tool in contact is, which the history's H samples,
    all taken at one resting pose, do not; the wrench after the next action, and so the offset Δa,
    depends on it. Ignored by vision_only (no wrench input). Not in A.1."""
    latent: int = 128
    """Size of the latent state z."""
    wrench_embed: int = 64
    """Part of z from the wrench MLP in full/no_offset; the PointNet gives the other latent - wrench_embed."""
    action_embed: int = 64
    """Size of the action embedding z^a (one linear layer + ReLU from the 6-vector action)."""
    pointnet_widths: tuple[int, ...] = (64, 128, 256)
    """Per-point MLP widths of the PointNet before max-pooling (3 -> 64 -> 128 -> 256)."""
    pointnet_head: tuple[int, ...] = (128,)
    """Hidden widths of the MLP after pooling, to the PointNet embedding size."""
    wrench_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the wrench MLP (H*6 -> 64 -> 64 -> wrench_embed)."""
    dynamics_hidden: tuple[int, ...] = (256, 128)
    """Hidden widths of the latent dynamics MLP ([z, z^a] -> 256 -> 128 -> latent)."""
    offset_hidden: tuple[int, ...] = (128, 64)
    """Hidden widths of the action-offset MLP ([z, z^a] -> 128 -> 64 -> 6)."""
    contact_hidden: tuple[int, ...] = (64,)
    """Hidden widths of the binary-contact head (latent -> 64 -> 1 logit)."""
    line_hidden: tuple[int, ...] = (128, 64)
    """Hidden widths of the contact-line head (latent -> 128 -> 64 -> 6 = 2 x 3)."""
    wrench_head_hidden: tuple[int, ...] = (128, 64)
    """Hidden widths of the wrench head (latent -> 128 -> 64 -> 6)."""
    horizon: int = 3
    """Training rollout horizon T (transitions per example)."""
    alpha: float = 100.0
    """Eq. 3.2 weight of the contact-masked line MSE."""
    beta: float = 0.1
    """Eq. 3.2 weight of the wrench MSE."""
    gamma: float = 0.1
    """Eq. 3.2 weight of the latent-consistency MSE."""
    rho: float = 0.1
    """Eq. 3.2 weight of the action-offset MSE."""
    line_order: str = "min"
    """Line loss endpoint matching: min (better of both endpoint orders) | canonical (as labelled)."""
    line_robust: float = 0.0
    """δ of a pseudo-Huber loss on each endpoint's distance, in the line loss's space (normalised
    units with ``loss_space=normalized``). 0: the MSE of Eq. 3.2. Below δ the loss equals the MSE,
    beyond it grows linearly. Where the label could be either of two lines (a corner or the whole edge),
    that pulls the prediction to the likelier one instead of between them."""
    world_line_weight: float = 0.0
    """Weight of a line MSE after the model's own pose propagation (the eval's world-frame line error,
    taken in E_0), at the in-contact steps t >= 1; needs the batch field ``X_WE``. Its gradient reaches
    the offset head through the propagated poses, weighting each offset error by how far it moves the
    line. 0: off (the thesis has no such term)."""
    loss_space: str = "si"
    """Regression MSEs in si units (metres, N; what the thesis weights balance) | normalized (by the stats)."""
    latent_stop_grad: bool = False
    """Detach the encoded target in the latent-consistency term (the thesis does not: gradient flows to both)."""
    normalize_points: bool = False
    """Standardise cloud coordinates per axis by the dataset's ``points`` stats before the PointNet
    (A.1 does not say; raw metres leave the first layer to resolve millimetre gaps in a ~0.3 m box)."""
    table_height: bool = False
    """Give the PointNet each point's height above the cloud's dominant plane (the table, fitted robustly
    in :meth:`~ContactDynamicsModel.encode`, see :func:`dominant_plane`) as a 4th channel, and the plane
    itself beside the pooled feature (not in A.1: a max-pool resolves a millimetre tip-table gap badly)."""
    wrench_cop: bool = False
    """With table_height (full / no_offset): the wrench MLP also reads, for each wrench of the history, the
    point where its line of action meets the cloud's table plane (the centre of pressure a force plate
    measures, in E, decimetres) and how much of the force is normal to the plane (0..1). One extrinsic
    contact puts the point on it, a line of contact at its middle: what tells a level edge from one corner.
    Recovering it from (F, M) takes a division an MLP finds hard to learn (not in A.1)."""
    offset_detach: bool = False
    """The Δa head reads z^q without passing gradients back into z and the action embedding, so the
    offset loss does not shape the representation the contact head reads (A.1 shares z^q; sharing
    it cost future-step contact accuracy here, see docs/results/contact_dynamics_exploration.md)."""
    dynamics_residual: bool = False
    """f predicts the change of z, z_{t+1} = z_t + MLP(z^q), instead of z_{t+1} itself (A.1: the latter).
    Same layers and sizes; only the output is added to z_t."""
    table_state: bool = False
    """Carry the table plane in the state beside the learned latent: the state is
    ``[z (latent), n (3), offset / 0.1 m (1)]``, the plane fitted at encode time in E_0 and moved into
    each E_{t+1} by the kinematics of the step, ``T(a_t) · T(Δa_{t+1})`` (the predicted offset, not
    differentiated through), instead of being learned by f. Every head and f read the whole state; the
    latent-consistency term compares the learned part. Needs ``table_height`` (not in A.1: the MLP f
    moves a millimetre-precise tip-table gap poorly, which is what future-step contact depends on)."""
    tool_keypoints: int = 0
    """With table_state: also carry K tool keypoints found at encode time (see ``keypoints_from``; in E,
    so fixed to the flange), and give every head their heights above the carried plane (the lowest and
    the mean, in cm): the clearance a rigid tool would have, read from the observation rather than from
    a tool model. Deflection is left to the learned latent. 0: off."""
    keypoints_from: str = "lowest"
    """Where the K tool keypoints come from: lowest (the K lowest cloud points over 2 mm above the plane; with the
    scene camera's noise these are mostly noisy table points) | learned (an MLP on the PointNet embedding
    predicts K points in E, trained end to end through the heads' clearance features: the network says
    where the rigid tool's lowest points are, and the kinematics carry them)."""
    keypoint_hidden: tuple[int, ...] = (128,)
    """Hidden widths of the keypoint MLP (keypoints_from = learned): PointNet embedding -> ... -> 3K."""
    keypoint_encoder: str = "shared"
    """What the keypoint MLP reads (keypoints_from = learned): shared (the PointNet embedding of z, the
    keypoint terms shaping it too) | detached (the same embedding, no gradient back into the PointNet) |
    own (a second PointNet of the same widths, so the keypoint terms leave the latent's encoder alone)."""
    head_heights: str = "summary"
    """Which keypoint heights the heads read beside the state (with tool_keypoints): summary (the lowest and the
    mean) | each (those two and every keypoint's own height, so a head can tell a level edge from a tilted one
    touching at a corner: which part of the edge is near the table is what the contact line is)."""
    clearance_weight: float = 0.0
    """Weight of the clearance hinge term (with tool_keypoints): at every step of the rollout the lowest
    keypoint's height above the carried plane must be below ``-clearance_margin`` when the label says
    contact and above ``+clearance_margin`` when it does not, which is what a rigid tool's lowest points
    do (a blade in contact is bent up, so its rigid shape would reach into the table). Hinge in cm.
    0: off (not in A.1)."""
    clearance_margin: float = 0.001
    """Margin of that hinge, metres."""
    clearance_label_weight: float = 0.0
    """Weight of the scan-clearance term (with tool_keypoints; the batch needs a ``clearance`` field, the
    labeler's height of the lowest tool point above the table): at every step where the label says no
    contact and the clearance is known, the lowest keypoint's height above the plane is regressed onto
    it (Huber in cm, both clipped at ``clearance_clip``), for the rollout's carried plane at t = 0..T and
    for the plane fitted when encoding each observation at t = 1..T. The hinge only bounds that height;
    this says what it is, so the keypoints measure the gap a hovering tool leaves. 0: off (not in A.1)."""
    clearance_clip: float = 0.03
    """Clearances above this (metres) count as this in that term: how high a tool hovers far from
    contact does not matter for what happens next."""

    def __post_init__(self) -> None:
        for name in ("pointnet_widths", "pointnet_head", "wrench_hidden", "dynamics_hidden",
                     "offset_hidden", "contact_hidden", "line_hidden", "wrench_head_hidden", "keypoint_hidden"):
            value = getattr(self, name)
            if isinstance(value, int) or not all(isinstance(w, int) and w > 0 for w in value):
                raise SchemaError(f"ContactDynamicsConfig.{name}: need a sequence of positive ints, got {value!r}")
            setattr(self, name, tuple(value))
        if not self.pointnet_widths:
            raise SchemaError("ContactDynamicsConfig.pointnet_widths: need at least one per-point layer")
        if self.variant not in VARIANTS:
            raise SchemaError(f"ContactDynamicsConfig.variant: {self.variant!r} is not one of {VARIANTS}")
        for name in ("n_points", "n_wrench_hist", "latent", "wrench_embed", "action_embed", "horizon"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise SchemaError(f"ContactDynamicsConfig.{name}: need a positive int, got {value!r}")
        if self.variant != "vision_only" and self.wrench_embed >= self.latent:
            raise SchemaError(
                f"ContactDynamicsConfig: wrench_embed ({self.wrench_embed}) must be < latent ({self.latent}) "
                "so the PointNet keeps part of z"
            )
        for name in ("alpha", "beta", "gamma", "rho", "clearance_weight", "clearance_margin",
                     "clearance_label_weight", "clearance_clip", "world_line_weight", "line_robust"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0):
                raise SchemaError(f"ContactDynamicsConfig.{name}: need a weight >= 0, got {value!r}")
        if self.line_order not in ("min", "canonical"):
            raise SchemaError(f"ContactDynamicsConfig.line_order: {self.line_order!r} is not min | canonical")
        if self.loss_space not in ("si", "normalized"):
            raise SchemaError(f"ContactDynamicsConfig.loss_space: {self.loss_space!r} is not si | normalized")
        if self.table_state and not self.table_height:
            raise SchemaError("ContactDynamicsConfig.table_state needs table_height=true (the plane it carries)")
        if not isinstance(self.tool_keypoints, int) or self.tool_keypoints < 0:
            raise SchemaError(f"ContactDynamicsConfig.tool_keypoints: need an int >= 0, got {self.tool_keypoints!r}")
        if self.tool_keypoints and not self.table_state:
            raise SchemaError("ContactDynamicsConfig.tool_keypoints needs table_state=true (heights need the plane)")
        for name in ("clearance_weight", "clearance_label_weight"):
            if getattr(self, name) and not self.tool_keypoints:
                raise SchemaError(f"ContactDynamicsConfig.{name} needs tool_keypoints > 0 (the clearance it shapes)")
        if self.keypoint_encoder not in ("shared", "detached", "own"):
            raise SchemaError(f"ContactDynamicsConfig.keypoint_encoder: {self.keypoint_encoder!r} is not "
                              "shared | detached | own")
        if self.wrench_cop and not self.table_height:
            raise SchemaError("ContactDynamicsConfig.wrench_cop needs table_height=true (the plane it intersects)")
        if self.head_heights not in ("summary", "each"):
            raise SchemaError(f"ContactDynamicsConfig.head_heights: {self.head_heights!r} is not summary | each")
        if self.keypoints_from not in ("lowest", "learned"):
            raise SchemaError(f"ContactDynamicsConfig.keypoints_from: {self.keypoints_from!r} is not lowest | learned")

    @property
    def has_offset(self) -> bool:
        """Whether the model predicts Δa (every variant but no_offset)."""
        return self.variant != "no_offset"

    @property
    def state_dim(self) -> int:
        """Size of the state ``encode`` returns and ``step`` / ``decode`` take:
        ``[z (latent), plane (4, with table_state), keypoints (3K, with tool_keypoints = K)]``."""
        return self.latent + (_PLANE_DIM if self.table_state else 0) + 3 * self.tool_keypoints

    @property
    def uses_wrench(self) -> bool:
        """Whether the encoder reads the wrench history (every variant but vision_only)."""
        return self.variant != "vision_only"

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (lists for tuples) for checkpoints and ``config.json``."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ContactDynamicsConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise SchemaError."""
        return _from_mapping(cls, d, what="ContactDynamicsConfig", error=SchemaError, tuples=True)


# --------------------------------------------------------------------------- geometry helpers


def propagate_poses(
    X_WE0: torch.Tensor, actions: torch.Tensor, delta_a: torch.Tensor | None = None
) -> torch.Tensor:
    """End-effector poses along a rollout: X_WE(t+1) = X_WE(t) · T(a_t) · T(Δa_{t+1}).

    X_WE0: (B, 4, 4) pose at t = 0 (float64 recommended; the result keeps its dtype).
    actions: (B, T, 6) commanded [m, rad] in E_t. delta_a: (B, T, 6) predicted
    offsets, ``delta_a[:, t]`` = Δa_{t+1}; None means no offset.
    Returns (B, T+1, 4, 4) with ``[:, 0] == X_WE0``.
    """
    if X_WE0.shape[-2:] != (4, 4) or actions.ndim != 3 or actions.shape[-1] != 6:
        raise SchemaError(
            f"propagate_poses: need X_WE0 (B,4,4) and actions (B,T,6), got {tuple(X_WE0.shape)}, "
            f"{tuple(actions.shape)}"
        )
    step = action_to_pose(actions.to(X_WE0.dtype))
    if delta_a is not None:
        step = step @ action_to_pose(delta_a.to(X_WE0.dtype))
    poses = [X_WE0]
    for t in range(actions.shape[1]):
        poses.append(poses[-1] @ step[:, t])
    return torch.stack(poses, dim=1)


def line_to_world(X_WE: torch.Tensor, line_E: torch.Tensor) -> torch.Tensor:
    """Contact line in E expressed in W: (..., 4, 4), (..., 2, 3) -> (..., 2, 3) in X_WE's dtype."""
    return transform_points(X_WE, line_E)


def line_distance(line_a: torch.Tensor, line_b: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean endpoint distance of two lines, under the better endpoint order.

    line_a, line_b: (..., 2, 3) metres, same frame, broadcastable -> (...) metres.
    This is the d of Eq. 3.1 / 3.3 made independent of how endpoints are listed.
    """
    same = (line_a - line_b).norm(dim=-1).mean(-1)
    swapped = (line_a - line_b.flip(-2)).norm(dim=-1).mean(-1)
    return torch.minimum(same, swapped)


def line_error_world(
    line_E_pred: torch.Tensor, X_WE_pred: torch.Tensor, line_E_true: torch.Tensor, X_WE_true: torch.Tensor
) -> torch.Tensor:
    """Line error in W after pose propagation (the 3.4.3 line metric), metres.

    Each line is taken to W through its own poses: the prediction through the
    model's propagated X_WE, the label through the realised one. Shapes
    (..., 2, 3) and (..., 4, 4) -> (...).
    """
    return line_distance(line_to_world(X_WE_pred, line_E_pred), line_to_world(X_WE_true, line_E_true))


def realised_action_offset(X_WE_t: torch.Tensor, X_WE_next: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Label Δa_{t+1} with X_WE(t+1) = X_WE(t) · T(a_t) · T(Δa_{t+1}).

    X_WE_t, X_WE_next: (..., 4, 4) realised poses; action: (..., 6) commanded.
    Returns (..., 6) [m, rad] in the commanded frame, dtype of the poses.
    """
    X_EcEn = invert_pose(X_WE_t @ action_to_pose(action.to(X_WE_t.dtype))) @ X_WE_next
    return pose_to_action(X_EcEn)


# --------------------------------------------------------------------------- table plane feature

_HEIGHT_SCALE = 0.01  # m: per-point heights enter the PointNet in centimetres
_OFFSET_SCALE = 0.1   # m: the plane's distance from E in decimetres
_PLANE_SCALES = (0.05, 0.02, 0.01, 0.005, 0.003, 0.003)  # m: IRLS residual scales, coarse to fine
_POWER_STEPS = 40  # power iterations in the first pass (half that in the warm-started later ones)
_PLANE_DIM = 4  # the plane as a feature: unit normal (3) and offset / _OFFSET_SCALE (1)
_TOOL_BAND = 0.002  # m: a point this far above the plane counts as the tool's (tool_keypoints)
_CLEARANCE_DIM = 2  # the heads' clearance features: lowest and mean keypoint height (tool_keypoints)


_COP_DIM = 4  # wrench_cop: the centre of pressure (3, in units of _OFFSET_SCALE) and the normal-force share
_COP_FORCE = 1.0  # N: normal force at which the centre of pressure counts half (it is noise near zero force)
_COP_REACH = 0.5  # m: centres of pressure are clipped to this distance from E in each coordinate


def centre_of_pressure(wrench: torch.Tensor, plane: torch.Tensor) -> torch.Tensor:
    """Where each wrench's line of action meets the plane, gated by its normal force.

    wrench: (B, H, 6) force (N) and moment about E's origin (N·m) in E; plane: (B, 4) as ``encode``
    carries it (unit normal, offset / _OFFSET_SCALE; height of x is n·x + offset). The line of action
    of (F, M) is {F×M / |F|² + s F}; it crosses the plane at c = p0 - F (n·p0 + offset) / (n·F).
    Returns (B, H, 4): g·c / _OFFSET_SCALE and g = (n·F)² / ((n·F)² + (1 N)²), so a wrench with
    little force into the plane says little; c is clipped to ±0.5 m per coordinate.
    """
    F, M = wrench[..., :3], wrench[..., 3:]
    n = plane[:, None, :3].to(F.dtype)
    offset = plane[:, None, 3:].to(F.dtype) * _OFFSET_SCALE
    # F x M written out, so the ONNX export needs no cross-product operator
    FxM = torch.stack([F[..., 1] * M[..., 2] - F[..., 2] * M[..., 1],
                       F[..., 2] * M[..., 0] - F[..., 0] * M[..., 2],
                       F[..., 0] * M[..., 1] - F[..., 1] * M[..., 0]], dim=-1)
    p0 = FxM / ((F * F).sum(-1, keepdim=True) + 1e-6)
    nF = (n * F).sum(-1, keepdim=True)
    safe = torch.where(nF < 0, -1.0, 1.0) * nF.abs().clamp(min=_COP_FORCE)
    c = (p0 - F * ((n * p0).sum(-1, keepdim=True) + offset) / safe).clamp(-_COP_REACH, _COP_REACH)
    g = nF * nF / (nF * nF + _COP_FORCE ** 2)
    return torch.cat([g * c / _OFFSET_SCALE, g], dim=-1)


def move_plane(plane: torch.Tensor, a: torch.Tensor, delta_a: torch.Tensor) -> torch.Tensor:
    """The plane feature of E_t expressed in E_{t+1} = E_t · T(a_t) · T(Δa_{t+1}).

    plane: (..., 4) ``[n, offset / 0.1 m]`` as :meth:`ContactDynamicsModel.encode` makes it (a point p of
    E_t is ``height = p · n + offset`` above the plane); a, delta_a: (..., 6) [m, rad]. With
    ``X = T(a) T(Δa) = [R | t]`` a point p' of E_{t+1} is ``R p' + t`` in E_t, so
    ``n' = Rᵀ n`` and ``offset' = offset + n · t``. Rotations only (no 4x4 assembly), so it exports.
    """
    n, d = plane[..., :3], plane[..., 3:]
    R_a, R_d = exp_so3(a[..., 3:]), exp_so3(delta_a[..., 3:])
    t = a[..., :3] + (R_a @ delta_a[..., :3, None])[..., 0]
    n_next = (R_d.transpose(-1, -2) @ (R_a.transpose(-1, -2) @ n[..., None]))[..., 0]
    d_next = d + (n * t).sum(-1, keepdim=True) / _OFFSET_SCALE
    return torch.cat([n_next, d_next], dim=-1)


@torch.no_grad()
def dominant_plane(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The dominant plane of each cloud (the table under the tool), by iteratively reweighted PCA.

    points: (B, P, 3) metres. Returns the unit normal (B, 3), oriented so the
    frame origin lies on its positive side, and the origin's distance to the
    plane (B,) (>= 0), so a point's height above the plane is
    ``(p · n) + offset``. Each pass fits a weighted plane (smallest principal
    axis) and reweights points by a Cauchy function of their residual, with the
    residual scale shrinking from 5 cm to 3 mm: the tool's points, a minority
    off the plane, lose their weight. Deterministic and independent of point
    order; a degenerate cloud gives some unit normal or zeros, never NaN.
    """
    p = points
    w = torch.ones_like(p[..., 0])
    # Start from E's z axis (the table faces the tool); each pass warm-starts from the last normal.
    normal = torch.zeros_like(p[:, 0]) + torch.tensor([0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)
    eye = torch.eye(3, dtype=p.dtype, device=p.device)
    for i, scale in enumerate(_PLANE_SCALES):
        wn = w / (w.sum(1, keepdim=True) + 1e-12)
        centroid = (wn[..., None] * p).sum(1)
        q = p - centroid[:, None]
        cov = (q * wn[..., None]).transpose(1, 2) @ q
        # Smallest principal axis by power iteration on trace·I - cov (plain matmuls, so the model
        # exports to ONNX, which has no eigensolver); it matches torch.linalg.eigh to ~1e-7.
        shifted = (cov * eye).sum((-2, -1))[:, None, None] * eye - cov
        for _ in range(_POWER_STEPS if i == 0 else _POWER_STEPS // 2):
            normal = (shifted @ normal[..., None])[..., 0]
            normal = normal / (normal.norm(dim=-1, keepdim=True) + 1e-30)
        r = (q * normal[:, None]).sum(-1)
        w = 1.0 / (1.0 + (r / scale) ** 2)
    offset = -(centroid * normal).sum(-1)  # signed distance of the origin
    sign = 1.0 - 2.0 * (offset < 0).to(p.dtype)
    return normal * sign[:, None], offset * sign


def subsample_points(points: torch.Tensor, n: int, random: bool) -> torch.Tensor:
    """``n`` of each cloud's P points: (B, P, 3) -> (B, min(n, P), 3).

    random: a uniform subset without replacement per cloud, drawn from torch's generator; otherwise
    every (P/n)-th point (the shards' clouds are already a uniform draw, so a stride is one too).
    """
    B, P = points.shape[:2]
    if P <= n:
        return points
    if random:
        idx = torch.rand(B, P, device=points.device).argsort(dim=1)[:, :n]
        return torch.gather(points, 1, idx[..., None].expand(-1, -1, points.shape[-1]))
    idx = torch.arange(n, device=points.device) * P // n
    return points[:, idx]


# --------------------------------------------------------------------------- learned model

_NORM_KEYS = {"wrench": 6, "line": 3, "action": 6, "delta_a": 6}


class ContactDynamicsModel(nn.Module):
    """Encoder e, latent dynamics f and decoder d of thesis Fig. 3.2 / A.1.

    All methods take and return SI quantities; ``B`` may be any batch size
    and samples never interact (no batch norm), so a batch equals a loop.
    """

    def __init__(self, cfg: ContactDynamicsConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ContactDynamicsConfig()
        vision_dim = cfg.latent - cfg.wrench_embed if cfg.uses_wrench else cfg.latent
        self.pointnet = PointNetEncoder(vision_dim, cfg.pointnet_widths, cfg.pointnet_head,
                                        in_dim=4 if cfg.table_height else 3,
                                        global_dim=4 if cfg.table_height else 0)
        self.wrench_mlp = (
            mlp(cfg.n_wrench_hist * (6 + (_COP_DIM if cfg.wrench_cop else 0)) + (12 if cfg.prev_step else 0),
                cfg.wrench_hidden, cfg.wrench_embed)
            if cfg.uses_wrench else None
        )
        self.action_mlp = mlp(6, (), cfg.action_embed, final_activation=True)
        zq = cfg.state_dim + cfg.action_embed
        self.dynamics_mlp = mlp(zq, cfg.dynamics_hidden, cfg.latent)
        self.offset_mlp = mlp(zq, cfg.offset_hidden, 6) if cfg.has_offset else None
        head_in = cfg.state_dim + (_CLEARANCE_DIM if cfg.tool_keypoints else 0)
        if cfg.tool_keypoints and cfg.head_heights == "each":
            head_in += cfg.tool_keypoints
        learned = bool(cfg.tool_keypoints) and cfg.keypoints_from == "learned"
        self.keypoint_mlp = (
            mlp(vision_dim + _PLANE_DIM, cfg.keypoint_hidden, 3 * cfg.tool_keypoints) if learned else None
        )
        self.keypoint_pointnet = (
            PointNetEncoder(vision_dim, cfg.pointnet_widths, cfg.pointnet_head, in_dim=4, global_dim=4)
            if learned and cfg.keypoint_encoder == "own" else None
        )
        self.contact_head = mlp(head_in, cfg.contact_hidden, 1)
        self.line_head = mlp(head_in, cfg.line_hidden, 6)
        self.wrench_head = mlp(head_in, cfg.wrench_head_hidden, 6)
        for key, n in self._norm_keys().items():
            self.register_buffer(f"{key}_mean", torch.zeros(n))
            self.register_buffer(f"{key}_std", torch.ones(n))

    def _norm_keys(self) -> dict[str, int]:
        # "points" only when enabled, so checkpoints of models without it load unchanged
        return {**_NORM_KEYS, "points": 3} if self.cfg.normalize_points else dict(_NORM_KEYS)

    # -- normalisation -------------------------------------------------------

    def set_normalization(
        self, stats: Mapping[str, Mapping[str, Sequence[float]]], names: Mapping[str, str] | None = None
    ) -> None:
        """Load per-channel mean/std from a ``stats.json``-style mapping.

        stats: {field: {"mean": [...], "std": [...], ...}} (extra keys ignored),
        or a whole ``stats.json`` document (its ``fields`` entry is used).
        names: our key -> field name in ``stats``, for the keys ``wrench`` (6,
        used for the wrench history input and the wrench head), ``line`` (3,
        shared by both endpoints so the endpoint order stays symmetric),
        ``action`` (6) and ``delta_a`` (6), all required, and ``points`` (3) when
        ``cfg.normalize_points``.
        A std of 0 (a constant field) is stored as 1.
        """
        names = dict(names or {})
        if isinstance(stats.get("fields"), Mapping) and "mean" not in stats["fields"]:
            stats = stats["fields"]
        for key, n in self._norm_keys().items():
            field_name = names.get(key, key)
            if field_name not in stats:
                raise SchemaError(
                    f"set_normalization: no stats for {key!r} (looked for field {field_name!r}); "
                    f"pass names={{'{key}': '<field>'}}"
                )
            entry = stats[field_name]
            if any(v is None for v in (*entry["mean"], *entry["std"])):
                raise SchemaError(f"set_normalization: stats of {field_name!r} are empty (was the train split empty?)")
            mean = torch.as_tensor(entry["mean"], dtype=torch.float32).reshape(-1)
            std = torch.as_tensor(entry["std"], dtype=torch.float32).reshape(-1)
            if mean.numel() != n or std.numel() != n:
                raise SchemaError(
                    f"set_normalization: {field_name!r} needs {n} channels of mean/std, got "
                    f"{mean.numel()}/{std.numel()}"
                )
            if not (torch.isfinite(mean).all() and torch.isfinite(std).all() and (std >= 0).all()):
                raise SchemaError(f"set_normalization: {field_name!r} has non-finite or negative stats")
            std = torch.where(std > 0, std, torch.ones_like(std))
            getattr(self, f"{key}_mean").copy_(mean)
            getattr(self, f"{key}_std").copy_(std)

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """SI -> normalised for ``key`` in wrench | line | action | delta_a | points (last axis = channels)."""
        return (x - getattr(self, f"{key}_mean")) / getattr(self, f"{key}_std")

    def denormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """Normalised -> SI; inverse of :meth:`normalize`."""
        return x * getattr(self, f"{key}_std") + getattr(self, f"{key}_mean")

    # -- e, f, d ---------------------------------------------------------------

    def encode(
        self, points: torch.Tensor, wrench_hist: torch.Tensor | None = None,
        prev_wrench: torch.Tensor | None = None, prev_action: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """z_0 = e(v_0, h_0).

        points: (B, P, 3) metres in the current E frame (clipped around E).
        wrench_hist: (B, H, 6) N, N·m in E, H = cfg.n_wrench_hist, oldest first;
        ignored (may be None) by the vision_only variant.
        prev_wrench, prev_action: (B, 6) each, read with ``cfg.prev_step`` (ignored otherwise): the newest
        wrench before the previous command and that command's motion a_{t-1} in E_{t-1}. None means the
        robot held still: the newest wrench of ``wrench_hist`` and a zero motion.
        Returns the state z: (B, cfg.state_dim), the latent (+ the table plane with table_state).
        """
        z_v, plane, keypoints = self._encode_points(points)
        parts = [z_v]
        if self.wrench_mlp is not None:
            H = self.cfg.n_wrench_hist
            if wrench_hist is None or wrench_hist.shape[-2:] != (H, 6) or wrench_hist.shape[0] != points.shape[0]:
                got = None if wrench_hist is None else tuple(wrench_hist.shape)
                raise SchemaError(f"encode: wrench_hist must be (B={points.shape[0]}, {H}, 6), got {got}")
            w = self.normalize("wrench", wrench_hist)
            if self.cfg.wrench_cop:
                w = torch.cat([w, centre_of_pressure(wrench_hist, plane).to(w.dtype)], dim=-1)
            w = w.flatten(-2)
            if self.cfg.prev_step:
                w = torch.cat([w, self._prev_features(wrench_hist, prev_wrench, prev_action)], dim=-1)
            parts.append(self.wrench_mlp(w))
        if self.cfg.table_state:
            parts.append(plane)
        if self.cfg.tool_keypoints:
            parts.append(keypoints.flatten(-2))
        return torch.cat(parts, dim=-1)

    def _prev_features(self, wrench_hist: torch.Tensor, prev_wrench: torch.Tensor | None,
                       prev_action: torch.Tensor | None) -> torch.Tensor:
        """Normalised [prev_wrench, prev_action] (B, 12); None fills in "held still"."""
        B = wrench_hist.shape[0]
        if prev_wrench is None:
            prev_wrench = wrench_hist[:, -1]
        if prev_action is None:
            prev_action = wrench_hist.new_zeros(B, 6)
        for name, value in (("prev_wrench", prev_wrench), ("prev_action", prev_action)):
            if tuple(value.shape) != (B, 6):
                raise SchemaError(f"encode: {name} must be (B={B}, 6), got {tuple(value.shape)}")
        return torch.cat([self.normalize("wrench", prev_wrench.to(wrench_hist.dtype)),
                          self.normalize("action", prev_action.to(wrench_hist.dtype))], dim=-1)

    def _encode_points(self, points: torch.Tensor):
        """PointNet embedding (B, vision part of latent), the plane feature (B, 4) or None, and the
        tool keypoints (B, K, 3) in units of _OFFSET_SCALE or None."""
        if self.cfg.resample_points:
            points = subsample_points(points, self.cfg.n_points, random=self.training)
        xyz = self.normalize("points", points) if self.cfg.normalize_points else points
        if not self.cfg.table_height:
            return self.pointnet(xyz), None, None
        normal, offset = dominant_plane(points)
        height = (points * normal[:, None, :]).sum(-1) + offset[:, None]  # p · n + offset
        per_point = torch.cat([xyz, (height / _HEIGHT_SCALE)[..., None]], dim=-1)
        plane = torch.cat([normal, (offset / _OFFSET_SCALE)[:, None]], dim=-1)
        z_v = self.pointnet(per_point, plane)
        keypoints = None
        if self.keypoint_mlp is not None:
            # offsets from the cloud's mean position (the points stats), in units of _OFFSET_SCALE
            base = (self.points_mean if self.cfg.normalize_points else points.mean(1)) / _OFFSET_SCALE
            if self.keypoint_pointnet is not None:
                z_k = self.keypoint_pointnet(per_point, plane)
            else:
                z_k = z_v.detach() if self.cfg.keypoint_encoder == "detached" else z_v
            keypoints = base[..., None, :] + self.keypoint_mlp(torch.cat([z_k, plane], -1)).unflatten(
                -1, (self.cfg.tool_keypoints, 3))
        elif self.cfg.tool_keypoints:
            K = min(self.cfg.tool_keypoints, points.shape[1])
            # lowest points above the band first; table points rank after every tool point
            rank = torch.where(height > _TOOL_BAND, height, height + 1.0)
            idx = torch.topk(-rank, K, dim=1).indices
            keypoints = torch.gather(points, 1, idx[..., None].expand(-1, -1, 3)) / _OFFSET_SCALE
            if K < self.cfg.tool_keypoints:  # tiny clouds: repeat the last point
                keypoints = torch.cat(
                    [keypoints, keypoints[:, -1:].expand(-1, self.cfg.tool_keypoints - K, -1)], dim=1)
        return z_v, plane, keypoints

    def step(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z_{t+1}, Δa_{t+1} = f(z_t, a_t).

        z: (B, state_dim); a: (B, 6) commanded [m, rad] in E_t.
        Returns z_next (B, state_dim) and delta_a (B, 6) [m, rad] (zeros for no_offset).
        """
        cfg = self.cfg
        if a.shape[-1] != 6 or a.shape[:-1] != z.shape[:-1] or z.shape[-1] != cfg.state_dim:
            raise SchemaError(
                f"step: need z (B, {cfg.state_dim}) and a (B, 6), got {tuple(z.shape)}, {tuple(a.shape)}"
            )
        zq = torch.cat([z, self.action_mlp(self.normalize("action", a))], dim=-1)
        z_next = self.dynamics_mlp(zq)
        if cfg.dynamics_residual:
            z_next = z[..., : cfg.latent] + z_next
        if self.offset_mlp is None:
            delta = torch.zeros_like(a)
        else:
            delta = self.denormalize("delta_a", self.offset_mlp(zq.detach() if cfg.offset_detach else zq))
        if cfg.table_state:
            _, plane, keypoints = self._split_state(z)
            # the keypoints are fixed to the flange: they stay as they are in E
            z_next = torch.cat([z_next, move_plane(plane, a, delta.detach()), keypoints], dim=-1)
        return z_next, delta

    def _split_state(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The parts of a state (see ``cfg.state_dim``): latent, plane, flattened keypoints (empty when off)."""
        L = self.cfg.latent
        return z[..., :L], z[..., L:L + _PLANE_DIM], z[..., L + _PLANE_DIM:]

    def decode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """c_b, c_l, c_w = d(z).

        z: (..., state_dim). Returns contact_logit (...) (a logit, not a
        probability: see :meth:`contact_prob`), line (..., 2, 3) metres in the
        E frame of z's step, wrench (..., 6) N, N·m in that frame.
        """
        return self._heads(z, wrench=True)

    @staticmethod
    def contact_prob(contact_logit: torch.Tensor) -> torch.Tensor:
        """Likelihood of c_b = 1 from a :meth:`decode` logit (the thesis' sigmoid output)."""
        return torch.sigmoid(contact_logit)

    # -- rollouts --------------------------------------------------------------

    def clearance(self, z: torch.Tensor) -> torch.Tensor:
        """Heights of the carried tool keypoints above the carried plane (tool_keypoints): (..., K) metres."""
        K = self.cfg.tool_keypoints
        if not K:
            raise ContactkitError("clearance: the model carries no tool keypoints (cfg.tool_keypoints = 0)")
        _, plane, keypoints = self._split_state(z)
        keypoints = keypoints.unflatten(-1, (K, 3))
        return ((keypoints * plane[..., None, :3]).sum(-1) + plane[..., 3:]) * _OFFSET_SCALE

    def _heads(self, z: torch.Tensor, wrench: bool):
        if self.cfg.tool_keypoints:
            h = self.clearance(z) / _HEIGHT_SCALE
            parts = [z, h.amin(-1, keepdim=True), h.mean(-1, keepdim=True)]
            if self.cfg.head_heights == "each":
                parts.append(h)
            z = torch.cat(parts, dim=-1)
        logit = self.contact_head(z).squeeze(-1)
        line = self.denormalize("line", self.line_head(z).unflatten(-1, (2, 3)))
        w = self.denormalize("wrench", self.wrench_head(z)) if wrench else None
        return logit, line, w

    def unroll(
        self, z0: torch.Tensor, actions: torch.Tensor, X_WE0: torch.Tensor | None = None,
        wrench: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Unroll f from z0 over actions and decode every step (t = 0..T).

        z0: (B, latent); actions: (B, T, 6); X_WE0: optional (B, 4, 4).
        wrench: decode the wrench head too (planners that do not use it pass
        False; ``wrench`` is then absent from the result).
        Returns ``z`` (B,T+1,state_dim), ``contact_logit`` and ``contact_prob``
        (B,T+1), ``line`` (B,T+1,2,3) m in each step's own E_t, ``wrench``
        (B,T+1,6), ``delta_a`` (B,T,6) with ``delta_a[:, t]`` = Δa_{t+1}; with
        X_WE0 also ``X_WE`` (B,T+1,4,4) propagated poses and ``line_W``
        (B,T+1,2,3) in X_WE0's dtype.
        """
        if actions.ndim != 3 or actions.shape[-1] != 6 or actions.shape[0] != z0.shape[0]:
            raise SchemaError(f"unroll: actions must be (B={z0.shape[0]}, T, 6), got {tuple(actions.shape)}")
        zs, deltas = [z0], []
        for t in range(actions.shape[1]):
            z_next, delta = self.step(zs[-1], actions[:, t])
            zs.append(z_next)
            deltas.append(delta)
        z = torch.stack(zs, dim=1)
        delta_a = torch.stack(deltas, dim=1) if deltas else actions.new_zeros(actions.shape)
        if z0.shape[0] > 1 and z0.stride(0) == 0:
            # One state broadcast to many samples (MPPI): decode t = 0 once.
            first = self._heads(z0[:1], wrench)
            rest = self._heads(z[:, 1:], wrench)
            B = z0.shape[0]
            heads = [None if r is None else torch.cat([f.unsqueeze(1).expand(B, 1, *f.shape[1:]), r], dim=1)
                     for f, r in zip(first, rest)]
        else:
            heads = self._heads(z, wrench)
        logit, line, w = heads
        out = {
            "z": z,
            "contact_logit": logit,
            "contact_prob": self.contact_prob(logit),
            "line": line,
            "delta_a": delta_a,
        }
        if w is not None:
            out["wrench"] = w
        if X_WE0 is not None:
            X_WE = propagate_poses(X_WE0, actions, delta_a if self.cfg.has_offset else None)
            out["X_WE"] = X_WE
            out["line_W"] = line_to_world(X_WE, line)
        return out

    def rollout(
        self,
        points: torch.Tensor,
        wrench_hist: torch.Tensor | None,
        actions: torch.Tensor,
        X_WE0: torch.Tensor | None = None,
        prev_wrench: torch.Tensor | None = None,
        prev_action: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """``unroll(encode(points, wrench_hist, prev_wrench, prev_action), actions, X_WE0)``; shapes as there.

        Without X_WE0 the poses are propagated from the identity (float64), so
        ``X_WE`` is then the pose of each E_t in E_0 and ``line_W`` is in E_0.
        """
        if X_WE0 is None:
            X_WE0 = torch.eye(4, dtype=torch.float64, device=points.device).expand(points.shape[0], 4, 4)
        return self.unroll(self.encode(points, wrench_hist, prev_wrench, prev_action), actions, X_WE0)

    forward = rollout


def encoder_inputs(cfg: ContactDynamicsConfig, batch: Mapping[str, torch.Tensor],
                   step: int | None = None) -> dict[str, torch.Tensor | None]:
    """The keyword arguments of ``encode`` besides the points, from a batch of windows (BATCH_FIELDS).

    step: the window's step to take (fields (B, T+1, ...) -> (B, ...)); None takes every step,
    flattened into the batch axis ((B*(T+1), ...), in the order of ``points.flatten(0, 1)``).
    """
    def pick(key: str) -> torch.Tensor | None:
        value = batch.get(key)
        if value is None:
            return None
        return value[:, step] if step is not None else value.flatten(0, 1)

    if not cfg.uses_wrench:
        return {}
    out = {"wrench_hist": pick("wrench_hist")}
    if cfg.prev_step:
        out.update(prev_wrench=pick("prev_wrench"), prev_action=pick("prev_action"))
    return out


# --------------------------------------------------------------------------- loss (Eq. 3.2)


def _line_mse(pred: torch.Tensor, target: torch.Tensor, order: str, robust: float = 0.0) -> torch.Tensor:
    """Per-sample MSE over the 6 line coordinates: (..., 2, 3) -> (...).

    With ``robust`` = δ > 0 each endpoint's squared distance e² becomes the pseudo-Huber
    2δ²(√(1 + e²/δ²) − 1): the same as e² for e ≪ δ, 2δ·e for e ≫ δ.
    """

    def one(t: torch.Tensor) -> torch.Tensor:
        sq = ((pred - t) ** 2).sum(-1)  # (..., 2) squared endpoint distances
        if robust > 0:
            sq = 2 * sq / (torch.sqrt(1 + sq / robust**2) + 1)  # = 2δ²(√(1+e²/δ²) − 1), no cancellation
        return sq.sum(-1) / 6.0

    loss = one(target)
    if order == "canonical":
        return loss
    return torch.minimum(loss, one(target.flip(-2)))


def contact_dynamics_loss(
    model: ContactDynamicsModel, batch: Mapping[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Eq. 3.2 over one batch of rollouts (fields: :data:`BATCH_FIELDS`).

    L = sum_{t=0..T} [BCE(c_b) + alpha·c_b·MSE(line) + beta·MSE(wrench)]
      + sum_{t=1..T} [rho·MSE(Δa) + gamma·MSE(z_t, e(v_t, h_t))]

    Conventions (the thesis leaves these open):

    - Each term is averaged over the batch and summed over t, as written.
      The line MSE of a non-contact sample is multiplied by c_b = 0, so the
      line term is a batch mean that counts non-contact samples as zeros.
    - Lines compare the prediction in the model's E_t frame with the label in
      the realised E_t frame (both "the current end-effector frame"); placing
      E_t is the offset term's job, and :func:`line_error_world` measures the
      two together. Endpoint order: ``cfg.line_order`` (default min over the
      two orders, so a label's canonical-by-y order never flips the target
      discontinuously when a line turns through the y axis).
    - ``cfg.line_robust`` > 0 puts a pseudo-Huber on each endpoint's distance
      in the line term (and ``line_world``): the MSE for small errors, linear
      for large ones (:func:`_line_mse`).
    - ``cfg.loss_space`` "si": line/wrench/Δa MSEs in metres, N and N·m, rad
      (the alpha = 100, beta = 0.1 of 3.4.3 balance those scales);
      "normalized": both sides normalised by the model's stats first.
    - Latent consistency compares z_t from ``step`` with ``encode`` of the
      true observation at t, gradients through both unless
      ``cfg.latent_stop_grad``.
    - No Offset has no Δa parameters: its ``offset`` term is reported (the
      offset it cannot explain) but left out of ``loss``.
    - With tool keypoints, ``clearance`` is the hinge of ``cfg.clearance_weight``
      (reported, and in ``loss`` only with a weight > 0); with
      ``cfg.clearance_label_weight`` > 0, ``clearance_label`` is the Huber term on the
      scan-labelled clearance (mean over the free steps with a label, summed over t).

    Returns unweighted ``contact``, ``line``, ``wrench``, ``offset``,
    ``latent`` (scalars; ``clearance`` with tool keypoints) and the weighted total ``loss``.
    """
    cfg = model.cfg
    missing = [k for k in ("points", "action", "delta_a", "contact", "line", "wrench") if k not in batch]
    if cfg.uses_wrench and "wrench_hist" not in batch:
        missing.append("wrench_hist")
    if cfg.uses_wrench and cfg.prev_step:
        missing += [k for k in ("prev_wrench", "prev_action") if k not in batch]
    if missing:
        raise SchemaError(f"contact_dynamics_loss: batch lacks {missing}")
    points, actions = batch["points"], batch["action"]
    B, T1 = points.shape[:2]
    if actions.shape[:2] != (B, T1 - 1):
        raise SchemaError(
            f"contact_dynamics_loss: action must be (B={B}, T={T1 - 1}, 6), got {tuple(actions.shape)}"
        )

    # Encode all T+1 observations at once: z_0 starts the rollout, the rest are
    # the latent-consistency targets.
    z_enc = model.encode(points.flatten(0, 1), **encoder_inputs(cfg, batch)).unflatten(0, (B, T1))
    out = model.unroll(z_enc[:, 0], actions)

    contact = batch["contact"].to(out["contact_logit"].dtype)
    line_t, wrench_t, delta_t = batch["line"], batch["wrench"], batch["delta_a"]
    line_p, wrench_p, delta_p = out["line"], out["wrench"], out["delta_a"]
    if cfg.loss_space == "normalized":
        line_p, line_t = model.normalize("line", line_p), model.normalize("line", line_t)
        wrench_p, wrench_t = model.normalize("wrench", wrench_p), model.normalize("wrench", wrench_t)
        delta_p, delta_t = model.normalize("delta_a", delta_p), model.normalize("delta_a", delta_t)

    bce = F.binary_cross_entropy_with_logits(out["contact_logit"], contact, reduction="none")
    terms = {
        "contact": bce.mean(0).sum(),
        "line": (contact * _line_mse(line_p, line_t, cfg.line_order, cfg.line_robust)).mean(0).sum(),
        "wrench": ((wrench_p - wrench_t) ** 2).mean(-1).mean(0).sum(),
        "offset": ((delta_p - delta_t) ** 2).mean(-1).mean(0).sum(),
    }
    target = z_enc[:, 1:].detach() if cfg.latent_stop_grad else z_enc[:, 1:]
    L = cfg.latent  # the learned part of the state (the table plane of table_state is kinematics)
    terms["latent"] = ((out["z"][:, 1:, :L] - target[..., :L]) ** 2).mean(-1).mean(0).sum()
    loss = terms["contact"] + cfg.alpha * terms["line"] + cfg.beta * terms["wrench"] + cfg.gamma * terms["latent"]
    if cfg.has_offset:
        loss = loss + cfg.rho * terms["offset"]
    if cfg.tool_keypoints:
        # the rigid-clearance hinge: lowest keypoint below the table in contact, above it out of it
        lowest = model.clearance(out["z"]).amin(-1)
        sign = 1.0 - 2.0 * contact
        terms["clearance"] = F.relu((cfg.clearance_margin - sign * lowest) / _HEIGHT_SCALE).mean(0).sum()
        loss = loss + cfg.clearance_weight * terms["clearance"]
    if cfg.clearance_label_weight:
        if "clearance" not in batch:
            raise SchemaError("contact_dynamics_loss: clearance_label_weight needs the batch field 'clearance' "
                              "(contact_dynamics shards of kind version 2, labelled by contact_line v2)")
        # the rollout (carried plane, t = 0..T) and each encoded observation (fitted plane, t = 1..T)
        heights = torch.cat([lowest, model.clearance(z_enc[:, 1:]).amin(-1)], dim=1)
        label = batch["clearance"].to(lowest.dtype)
        label, free = torch.cat([label, label[:, 1:]], 1), torch.cat([contact, contact[:, 1:]], 1) < 0.5
        known = (torch.isfinite(label) & free).to(lowest.dtype)
        err = F.smooth_l1_loss(heights.clamp(max=cfg.clearance_clip) / _HEIGHT_SCALE,
                               label.nan_to_num(0.0).clamp(max=cfg.clearance_clip) / _HEIGHT_SCALE,
                               reduction="none", beta=0.2)
        terms["clearance_label"] = ((err * known).sum(0) / known.sum(0).clamp(min=1.0)).sum()
        loss = loss + cfg.clearance_label_weight * terms["clearance_label"]
    if cfg.world_line_weight:
        if "X_WE" not in batch:
            raise SchemaError("contact_dynamics_loss: world_line_weight needs the batch field 'X_WE'")
        # Both lines in E_0: the label through the realised poses, the prediction through the model's own.
        X = batch["X_WE"].to(torch.float64)
        X_0t = invert_pose(X[:, :1]) @ X
        eye = torch.eye(4, dtype=torch.float64, device=X.device).expand(B, 4, 4)
        X_0t_pred = propagate_poses(eye, actions, out["delta_a"] if cfg.has_offset else None)
        lines = [line_to_world(X_0t_pred, out["line"].double()).to(line_p.dtype),
                 line_to_world(X_0t, batch["line"].double()).to(line_p.dtype)]
        if cfg.loss_space == "normalized":
            lines = [model.normalize("line", x) for x in lines]
        mse = _line_mse(lines[0][:, 1:], lines[1][:, 1:], cfg.line_order, cfg.line_robust)
        terms["line_world"] = (contact[:, 1:] * mse).mean(0).sum()
        loss = loss + cfg.world_line_weight * terms["line_world"]
    terms["loss"] = loss
    return terms


# --------------------------------------------------------------------------- rigid baseline (3.4.2)


@dataclass
class RigidBaselineConfig:
    """Knowledge the rigid-body baseline assumes (thesis 3.4.2) and how it reads contact off it."""

    table_point_W: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """A point on the table plane in W, metres."""
    table_normal_W: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Table normal in W pointing into free space (normalised on use)."""
    penetration_tol: float = 0.0
    """A tool point is in the table when its height above the plane is below this, metres."""
    free_band: float = 0.002
    """Out of contact, the line is read from points within this height of the lowest one, metres."""
    max_points: int = 256
    """The tool cloud is subsampled (fixed stride) to at most this many points."""
    chunk: int = 256
    """Poses per chunk in the furthest-pair search (bounds memory at chunk x N x N)."""

    def __post_init__(self) -> None:
        if len(self.table_point_W) != 3 or len(self.table_normal_W) != 3:
            raise SchemaError("RigidBaselineConfig: table_point_W and table_normal_W need 3 values each")
        if sum(v * v for v in self.table_normal_W) <= 0:
            raise SchemaError("RigidBaselineConfig.table_normal_W: must be non-zero")
        if self.free_band < 0 or self.max_points < 2 or self.chunk < 1:
            raise SchemaError("RigidBaselineConfig: need free_band >= 0, max_points >= 2, chunk >= 1")


class RigidBaseline(nn.Module):
    """The tool treated as rigid, commands executed exactly (thesis 3.4.2).

    Given the undeformed tool cloud in E and the table plane in W, poses are
    propagated with the commanded actions only, the cloud is moved rigidly with
    them, ``c_b = 1`` when any point penetrates the table, and the contact line
    is the furthest pair of the penetrating points. Out of contact (the thesis
    leaves the line undefined there) the line is the furthest pair of the
    points within ``free_band`` of the lowest point, i.e. where contact would
    start, which gives the planner a distance to reduce. No wrench is
    predicted (no ``wrench`` key). It ignores the observation: it has the tool
    model instead, so ``encode`` returns an empty state and it needs X_WE0.

    tool_points_E: (N, 3) metres, the undeformed tool surface in E.
    """

    def __init__(self, tool_points_E: torch.Tensor, cfg: RigidBaselineConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or RigidBaselineConfig()
        tool = torch.as_tensor(tool_points_E, dtype=torch.float64)
        if tool.ndim != 2 or tool.shape[1] != 3 or tool.shape[0] < 2 or not torch.isfinite(tool).all():
            raise SchemaError(f"RigidBaseline: tool_points_E must be finite (N>=2, 3), got {tuple(tool.shape)}")
        stride = -(-tool.shape[0] // cfg.max_points)
        normal = torch.tensor(cfg.table_normal_W, dtype=torch.float64)
        self.register_buffer("tool_points_E", tool[::stride].contiguous())
        self.register_buffer("table_point_W", torch.tensor(cfg.table_point_W, dtype=torch.float64))
        self.register_buffer("table_normal_W", normal / normal.norm())

    def encode(self, points: torch.Tensor, wrench_hist: torch.Tensor | None = None) -> torch.Tensor:
        """Planning-interface encode: the baseline ignores observations; returns (B, 0)."""
        return points.new_zeros(points.shape[0], 0)

    def unroll(
        self, state: torch.Tensor, actions: torch.Tensor, X_WE0: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Planning-interface unroll; ``state`` is unused. See :meth:`predict`."""
        if X_WE0 is None:
            raise ContactkitError("RigidBaseline needs X_WE0: it finds contact against the table in W")
        return self.predict(X_WE0, actions)

    def predict(self, X_WE0: torch.Tensor, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """Rigid contact features along commanded actions.

        X_WE0: (B, 4, 4); actions: (B, T, 6). Returns ``X_WE`` (B,T+1,4,4)
        commanded poses, ``contact_prob`` (B,T+1) in {0, 1}, ``line_W`` and
        ``line`` (in each E_t) (B,T+1,2,3) metres, float64 on X_WE0's device.
        """
        X_WE = propagate_poses(X_WE0.to(torch.float64), actions.to(torch.float64))
        B, T1 = X_WE.shape[:2]
        flat = X_WE.flatten(0, 1)
        lines_W, contact = [], []
        for X in flat.split(self.cfg.chunk):
            p_W = transform_points(X, self.tool_points_E)  # (C, N, 3)
            height = (p_W - self.table_point_W) @ self.table_normal_W  # (C, N)
            in_table = height < self.cfg.penetration_tol
            touching = in_table.any(-1)
            near_lowest = height <= height.amin(-1, keepdim=True) + self.cfg.free_band
            chosen = torch.where(touching[:, None], in_table, near_lowest)
            lines_W.append(_furthest_pair(p_W, chosen))
            contact.append(touching)
        line_W = torch.cat(lines_W).unflatten(0, (B, T1))
        return {
            "X_WE": X_WE,
            "contact_prob": torch.cat(contact).unflatten(0, (B, T1)).to(torch.float64),
            "line_W": line_W,
            "line": transform_points(invert_pose(X_WE), line_W),
        }


def _furthest_pair(points: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The two furthest masked points per row: (C, N, 3), (C, N) bool -> (C, 2, 3).

    Every row must have at least one masked point (a single point gives a
    degenerate line at that point).
    """
    d = torch.cdist(points, points)
    pair = mask[:, :, None] & mask[:, None, :]
    d = torch.where(pair, d, torch.full_like(d, -1.0))
    N = points.shape[1]
    best = d.flatten(1).argmax(-1)
    i, j = best // N, best % N
    rows = torch.arange(points.shape[0], device=points.device)
    return torch.stack([points[rows, i], points[rows, j]], dim=1)
