"""The training loss of the contact-dynamics model (thesis Eq. 3.2)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F

from contactkit.errors import SchemaError
from contactkit.geometry.so3_torch import invert_pose
from contactkit.models.contact_dynamics.features import _HEIGHT_SCALE
from contactkit.models.contact_dynamics.geometry import line_to_world, propagate_poses
from contactkit.models.contact_dynamics.model import ContactDynamicsModel, encoder_inputs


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
