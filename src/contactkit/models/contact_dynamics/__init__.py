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

Contents (one module each; everything is importable from this package as before):

- :mod:`.config`: :class:`ContactDynamicsConfig` (variants ``full``, ``no_offset`` and
  ``vision_only``, 3.4.3), :data:`VARIANTS` and :data:`BATCH_FIELDS`.
- :mod:`.model`: :class:`ContactDynamicsModel`, the learned family, and :func:`encoder_inputs`.
- :mod:`.losses`: :func:`contact_dynamics_loss`: Eq. 3.2.
- :mod:`.rigid`: :class:`RigidBaseline` (and :class:`RigidBaselineConfig`), the rigid-body baseline of
  3.4.2 behind the same ``encode`` / ``unroll`` planning interface the MPPI controller uses.
- :mod:`.geometry`: :func:`propagate_poses`, :func:`line_to_world`, :func:`line_distance`,
  :func:`line_error_world`, :func:`realised_action_offset`.
- :mod:`.features`: the encoder's input features: :func:`dominant_plane`, :func:`move_plane`,
  :func:`centre_of_pressure`, :func:`subsample_points`.
- :mod:`.planning`: :class:`~.planning.PlanningRollout`, the planner's fused rollout of K action
  sequences from one state (what :meth:`ContactDynamicsModel.planning_rollout` returns and MPPI
  scores its samples with): ``unroll``'s ``contact_prob`` and ``line_W``, to float rounding, for less.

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
- optionally ``planning_rollout() -> callable`` with ``start(state (1,...), X_WE0 (1,4,4))``
  returning ``f(actions (K,T,6)) -> {contact_prob, line_W}``: the same two entries as ``unroll``
  of the state broadcast to K, computed the cheaper way (the learned model has one).
"""

from __future__ import annotations

from contactkit.models.contact_dynamics.config import BATCH_FIELDS, VARIANTS, ContactDynamicsConfig
from contactkit.models.contact_dynamics.features import centre_of_pressure, dominant_plane, move_plane, subsample_points
from contactkit.models.contact_dynamics.geometry import (
    line_distance,
    line_error_world,
    line_to_world,
    propagate_poses,
    realised_action_offset,
)
from contactkit.models.contact_dynamics.losses import contact_dynamics_loss
from contactkit.models.contact_dynamics.model import ContactDynamicsModel, encoder_inputs
from contactkit.models.contact_dynamics.rigid import RigidBaseline, RigidBaselineConfig

# The private helpers and constants, reachable here as they were before the module became a package.
from contactkit.models.contact_dynamics.features import (  # noqa: F401
    _CLEARANCE_DIM,
    _COP_DIM,
    _COP_FORCE,
    _COP_REACH,
    _HEIGHT_SCALE,
    _OFFSET_SCALE,
    _PLANE_DIM,
    _PLANE_SCALES,
    _POWER_STEPS,
    _TOOL_BAND,
)
from contactkit.models.contact_dynamics.losses import _line_mse  # noqa: F401
from contactkit.models.contact_dynamics.model import _NORM_KEYS  # noqa: F401
from contactkit.models.contact_dynamics.rigid import _furthest_pair  # noqa: F401

__all__ = [
    "BATCH_FIELDS",
    "VARIANTS",
    "ContactDynamicsConfig",
    "ContactDynamicsModel",
    "RigidBaseline",
    "RigidBaselineConfig",
    "centre_of_pressure",
    "contact_dynamics_loss",
    "dominant_plane",
    "encoder_inputs",
    "line_distance",
    "line_error_world",
    "line_to_world",
    "move_plane",
    "propagate_poses",
    "realised_action_offset",
    "subsample_points",
]
