"""The learned contact-dynamics network (thesis Fig. 3.2 / A.1): encoder e, latent dynamics f, decoder d."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from contactkit.errors import ContactkitError, SchemaError
from contactkit.models.contact_dynamics.config import ContactDynamicsConfig
from contactkit.models.contact_dynamics.features import (
    _CLEARANCE_DIM,
    _COP_DIM,
    _HEIGHT_SCALE,
    _OFFSET_SCALE,
    _PLANE_DIM,
    _TOOL_BAND,
    centre_of_pressure,
    dominant_plane,
    move_plane,
    subsample_points,
)
from contactkit.models.contact_dynamics.geometry import line_to_world, propagate_poses
from contactkit.models.contact_dynamics.planning import PlanningRollout
from contactkit.models.pointnet import PointNetEncoder, mlp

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

    def planning_rollout(self) -> PlanningRollout:
        """The planner's fused rollout over the current weights (:class:`~.planning.PlanningRollout`):
        ``contact_prob`` and ``line_W`` of K action sequences from one state, as :meth:`unroll` gives them.
        The weights are copied when it is built: build a new one after they change."""
        return PlanningRollout(self)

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
