"""The typed config of the chapter III contact-dynamics model, and the batch fields it trains on."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import SchemaError
from contactkit.models.contact_dynamics.features import _PLANE_DIM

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
