"""The planner's rollout of a :class:`ContactDynamicsModel`: K action sequences from one state, fused.

MPPI (:class:`contactkit.models.mppi.MPPIController`) unrolls K = 512 sampled
action sequences of horizon T from the *one* state the observation encodes and
reads only what Eq. 3.3 scores: the contact likelihood and the contact line in
W at t = 1..T. :meth:`ContactDynamicsModel.unroll` computes the same numbers
for any batch (every state its own, the wrench head, the states and offsets
returned), so for this case it does work that the planner can skip or share.
:class:`PlanningRollout` computes exactly what ``unroll(z0.expand(K, -1),
actions, X_WE0.expand(K, 4, 4))`` gives for ``contact_prob`` and ``line_W``
(equal to float rounding), with the same layers, by:

- sharing what is the same for every sample: at t = 0 the state part of the
  first layer of f and of the offset MLP (one row instead of K), the decode at
  t = 0, and with ``tool_keypoints`` the carried keypoints' share of every
  first layer at every step (they stay as they are in E);
- fusing layers that read the same input into one matrix product: the first
  layers of f and of the offset MLP (both read z^q), and the first layers of
  the contact and line heads;
- folding the normalisations into the weights (action in, offset and line out),
  and embedding the actions of every step in one product;
- folding f's last layer (linear) into the layers that read the latent (the
  next step's first layers and the heads'), so the latent itself is never
  formed, where that saves products (not with ``dynamics_residual``);
- decoding t = 1..T in one batch after the loop, skipping the wrench head, and
  propagating the poses as rotation matrices and translations in float64 (as
  :func:`~contactkit.models.contact_dynamics.geometry.propagate_poses`), written
  out elementwise over a component-major layout instead of batched 4x4 products.

Per sample that is about 0.8 of ``unroll``'s multiply-adds at the A.1 sizes
(about 400k instead of 495k for K x H = 512 x 3, the wrench head not counted)
and a fraction of its small tensor operations.

The weights are copied when the object is built (:meth:`ContactDynamicsModel.planning_rollout`
builds one): build a new one after they change (:class:`~contactkit.models.mppi.MPPIController`
does so by itself). It runs without autograd and is meant for eval-mode planning only.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import nn

from contactkit.errors import SchemaError
from contactkit.models.contact_dynamics.features import _HEIGHT_SCALE, _OFFSET_SCALE, _PLANE_DIM

if TYPE_CHECKING:  # pragma: no cover
    from contactkit.models.contact_dynamics.model import ContactDynamicsModel

_Layer = tuple[torch.Tensor, torch.Tensor, bool]  # weight transposed (in, out) contiguous, bias (out,), ReLU after


def _layers(seq: nn.Sequential) -> list[_Layer]:
    """The (W^T, b, relu) of each Linear of an :func:`~contactkit.models.pointnet.mlp`, in order."""
    mods = list(seq)
    out: list[_Layer] = []
    for i, m in enumerate(mods):
        if isinstance(m, nn.Linear):
            relu = i + 1 < len(mods) and isinstance(mods[i + 1], nn.ReLU)
            out.append((m.weight.detach().t().contiguous(), m.bias.detach().clone(), relu))
        elif not isinstance(m, nn.ReLU):
            raise SchemaError(f"PlanningRollout: unexpected layer {type(m).__name__} in an MLP")
    return out


def _run(layers: list[_Layer], h: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Apply Linear(+ReLU) layers to (N, in) -> (N, out); ``out`` receives the last layer's result."""
    for i, (w_t, b, relu) in enumerate(layers):
        h = torch.addmm(b, h, w_t, out=out) if out is not None and i == len(layers) - 1 else torch.addmm(b, h, w_t)
        if relu:
            h.clamp_min_(0.0)
    return h


def _fold_out(layer: _Layer, std: torch.Tensor, mean: torch.Tensor) -> _Layer:
    """A last Linear followed by ``x * std + mean`` as one Linear."""
    w_t, b, relu = layer
    return w_t * std, b * std + mean, relu


class _FusedFirst:
    """The first layers of several MLPs that read the same input, as one product.

    ``W_t`` (in, sum of outs) and ``b``; ``splits`` the output widths in order
    and ``relus`` whether each is followed by a ReLU; ``rests`` the remaining
    layers of each MLP.
    """

    def __init__(self, mlps: list[nn.Sequential], out_folds: list[tuple[torch.Tensor, torch.Tensor] | None]):
        per = [_layers(m) for m in mlps]
        for i, fold in enumerate(out_folds):
            if fold is not None:
                per[i][-1] = _fold_out(per[i][-1], *fold)
        self.W_t = torch.cat([p[0][0] for p in per], dim=1)
        self.b = torch.cat([p[0][1] for p in per])
        self.splits = [p[0][0].shape[1] for p in per]
        self.relus = [p[0][2] for p in per]
        self.rests = [p[1:] for p in per]

    def parts(self, h: torch.Tensor) -> list[torch.Tensor]:
        """Pre-activations (N, sum of outs) of the fused layer -> each MLP's first hidden layer (views of h)."""
        parts = torch.split(h, self.splits, dim=1)
        for part, relu in zip(parts, self.relus):
            if relu:
                part.clamp_min_(0.0)  # a view of the fresh product h
        return list(parts)


# Batched 3x3 algebra, component-major: a stack of N rotations is (3, 3, N...) and of vectors (3, N...),
# so every elementwise product and sum runs over the long contiguous batch axis. (Matrix products
# of 3x3 blocks and reductions over a last axis of 3 cost far more per sample on a CPU.)

_SKEW_INDEX = torch.tensor([[0, 2, 1], [2, 0, 0], [1, 0, 0]])
_SKEW_SIGN = torch.tensor([[0.0, -1.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 1.0, 0.0]])


def _cm(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A permuted view copied to contiguous memory in ``dtype`` (``.to`` alone keeps the permuted strides)."""
    return torch.empty(x.shape, dtype=dtype, device=x.device).copy_(x)


def _rotation(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues R = cos(t) I + sin(t)/t [w]x + (1 - cos t)/t^2 w w^T: w (3, N...) rad -> R (3, 3, N...).

    The function :func:`~contactkit.geometry.so3_torch.exp_so3` computes, with ``[w]x^2 = w w^T - t^2 I``
    substituted (no matrix product) and the coefficients written with sinc, which is exact at t = 0:
    sin(t)/t = sinc(t/pi) and (1 - cos t)/t^2 = sinc(t/(2 pi))^2 / 2 (no small-angle branch needed).
    """
    theta = (w * w).sum(0).sqrt_()
    a = torch.sinc(theta / math.pi)
    b = torch.sinc(theta / (2.0 * math.pi)).square_().mul_(0.5)
    index, sign = _skew_constants(w.device, w.dtype, w.ndim - 1)
    R = (b * w)[:, None] * w[None]
    R += (a * w)[index] * sign
    R.diagonal(dim1=0, dim2=1).add_(torch.cos(theta)[..., None])
    return R


_SKEW_CACHE: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _skew_constants(device: torch.device, dtype: torch.dtype, batch_dims: int) -> tuple[torch.Tensor, torch.Tensor]:
    """_SKEW_INDEX on ``device`` and _SKEW_SIGN shaped (3, 3, 1...) for ``batch_dims`` batch axes."""
    key = (device, dtype, batch_dims)
    if key not in _SKEW_CACHE:
        _SKEW_CACHE[key] = (_SKEW_INDEX.to(device),
                            _SKEW_SIGN.to(device, dtype).view((3, 3) + (1,) * batch_dims))
    return _SKEW_CACHE[key]


def _matmul3(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """A @ B for stacks of 3x3 matrices (3, 3, N...), broadcastable."""
    return (A[:, :, None] * B[None]).sum(1)


def _apply3(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """A @ v for stacks of 3x3 matrices (3, 3, N...) and vectors (3, N...)."""
    return (A * v[None]).sum(1)


def _apply3_t(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """A^T @ v, shapes as :func:`_apply3`."""
    return (A * v[:, None]).sum(0)


class PlanningRollout:
    """``contact_prob`` and ``line_W`` of K rollouts from one state; see the module docstring.

    model: a :class:`ContactDynamicsModel` (its weights are copied in fused form now).

    Inside, each step's latent is carried as the *input of f's last layer* when that is cheaper
    (f's last layer is linear, so it folds into the layers that read the latent: the next step's
    first layers and the heads' first layers); with ``dynamics_residual`` or a one-layer f the
    latent itself is carried. The carried plane (``table_state``) enters every first layer through
    its own small product, the constant keypoints through a bias.
    """

    def __init__(self, model: ContactDynamicsModel):
        cfg = self.cfg = model.cfg
        self.model = model
        f64 = torch.float64
        with torch.no_grad():
            S, L = cfg.state_dim, cfg.latent
            P = _PLANE_DIM if cfg.table_state else 0
            rows = {"lat": slice(0, L), "plane": slice(L, L + P), "kp": slice(L + P, S)}
            # Action embedding with the action normalisation folded in: W ((a - m) / s) + b.
            (wa_t, ba, relu_a), = _layers(model.action_mlp)
            mean_a, std_a = model.action_mean, model.action_std
            self.Wa_t = (wa_t / std_a[:, None]).contiguous()
            self.ba = ba - (mean_a / std_a) @ wa_t
            self.relu_a = relu_a
            # f and the offset MLP read z^q = [z, z^a]: one fused first layer.
            mlps, folds = [model.dynamics_mlp], [None]
            if model.offset_mlp is not None:
                mlps.append(model.offset_mlp)
                folds.append((model.delta_a_std, model.delta_a_mean))
            self.step1 = _FusedFirst(mlps, folds)
            self.dyn_rest = self.step1.rests[0]
            self.off_rest = self.step1.rests[1] if len(mlps) > 1 else None
            # The heads read [z, clearance features]: one fused first layer for contact and line.
            line_std, line_mean = model.line_std.repeat(2), model.line_mean.repeat(2)
            self.heads1 = _FusedFirst([model.contact_head, model.line_head], [None, (line_std, line_mean)])
            W1, Wh = self.step1.W_t, self.heads1.W_t
            # Fold f's last layer when f has one after the fused first and folding saves products.
            width = self.dyn_rest[-1][0].shape[0] if self.dyn_rest else 0
            self.fold = bool(self.dyn_rest) and not cfg.dynamics_residual and (
                width * (W1.shape[1] + Wh.shape[1]) < width * L + L * (W1.shape[1] + Wh.shape[1]))
            if self.fold:
                w_last, b_last, _ = self.dyn_rest[-1]
                self.dyn_rest = self.dyn_rest[:-1]
                carry = lambda W: (w_last.to(f64) @ W[rows["lat"]].to(f64)).to(W.dtype)  # noqa: E731
                self.W1_carry, self.Wh_carry = carry(W1), carry(Wh)
                self.b1_carry, self.bh_carry = b_last @ W1[rows["lat"]], b_last @ Wh[rows["lat"]]
            else:
                self.W1_carry, self.Wh_carry = W1[rows["lat"]].contiguous(), Wh[rows["lat"]].contiguous()
                self.b1_carry = self.bh_carry = None
            self.W1_lat = W1[rows["lat"]].contiguous()  # t = 0 reads the encoded latent itself
            self.W1_act = W1[S:].contiguous()
            self.W1_plane = W1[rows["plane"]].contiguous() if P else None
            self.W1_kp = W1[rows["kp"]].contiguous()
            # heads: [plane, clearance features] beside the carried latent, keypoints as a bias
            self.Wh_small = torch.cat([Wh[rows["plane"]], Wh[S:]]).contiguous() if P else None
            self.Wh_kp = Wh[rows["kp"]].contiguous()
            self.carry_dim = self.W1_carry.shape[0]

    def _bias(self, b: torch.Tensor, kp: torch.Tensor, W_kp: torch.Tensor, carry: torch.Tensor | None):
        """A first layer's bias with the constant keypoints' share and the folded layer's bias: (N,)."""
        if kp.shape[1]:
            b = torch.addmm(b, kp, W_kp)[0]
        return b if carry is None else b + carry

    def _heads(self, carried: torch.Tensor, planes: torch.Tensor | None, bias: torch.Tensor,
               keypoints: torch.Tensor | None):
        """Contact likelihood (N,) and line (N, 2, 3) in E_t from the carried rows (N, carry_dim)."""
        pre = torch.addmm(bias, carried, self.Wh_carry)
        if planes is not None:
            extra = [planes]
            if keypoints is not None:
                # heights of the constant keypoints above each row's plane, in cm (the model's clearance)
                h = (planes[:, :3] @ keypoints.t() + planes[:, 3:]) * (_OFFSET_SCALE / _HEIGHT_SCALE)
                extra += [h.amin(-1, keepdim=True), h.mean(-1, keepdim=True)]
                if self.cfg.head_heights == "each":
                    extra.append(h)
            pre.addmm_(torch.cat(extra, dim=-1), self.Wh_small)
        h_contact, h_line = self.heads1.parts(pre)
        logit = _run(self.heads1.rests[0], h_contact) if self.heads1.rests[0] else h_contact
        line = _run(self.heads1.rests[1], h_line) if self.heads1.rests[1] else h_line
        return torch.sigmoid(logit.squeeze(-1)), line.reshape(-1, 2, 3)

    def __call__(self, z0: torch.Tensor, actions: torch.Tensor, X_WE0: torch.Tensor) -> dict[str, torch.Tensor]:
        """z0 (1, state_dim), actions (K, T, 6), X_WE0 (1, 4, 4) (float64 recommended) ->
        ``contact_prob`` (K, T+1) and ``line_W`` (K, T+1, 2, 3) in X_WE0's dtype, as :meth:`unroll` gives them."""
        return self.start(z0, X_WE0)(actions)

    @torch.no_grad()
    def start(self, z0: torch.Tensor, X_WE0: torch.Tensor) -> _FromState:
        """What every rollout from z0 (1, state_dim) at X_WE0 (1, 4, 4) shares; call the result with actions
        (K, T, 6) as :meth:`__call__` (MPPI: once per iteration, same observation)."""
        cfg = self.cfg
        if z0.shape != (1, cfg.state_dim) or X_WE0.shape != (1, 4, 4):
            raise SchemaError(f"PlanningRollout: need z0 (1, {cfg.state_dim}) and X_WE0 (1, 4, 4), got "
                              f"{tuple(z0.shape)}, {tuple(X_WE0.shape)}")
        return _FromState(self, z0, X_WE0)


class _FromState:
    """:meth:`PlanningRollout.start`: the rollouts of one state, its shared parts computed once."""

    @torch.no_grad()
    def __init__(self, r: PlanningRollout, z0: torch.Tensor, X_WE0: torch.Tensor):
        self.r, self.z0, self.X_WE0 = r, z0, X_WE0
        cfg, L, dt = r.cfg, r.cfg.latent, X_WE0.dtype
        self.plane0 = z0[:, L:L + _PLANE_DIM] if cfg.table_state else None
        kp = z0[:, L + (_PLANE_DIM if cfg.table_state else 0):]
        self.keypoints = kp.view(-1, 3) if cfg.tool_keypoints else None
        self.b1 = r._bias(r.step1.b, kp, r.W1_kp, r.b1_carry)
        self.bh = r._bias(r.heads1.b, kp, r.Wh_kp, r.bh_carry)
        # t = 0: every sample starts from z0, so its state part is one row (the folded bias taken back).
        first = z0[:, :L] @ r.W1_lat
        if self.plane0 is not None:
            first = first + self.plane0 @ r.W1_plane
        self.first = first[0] if r.b1_carry is None else first[0] - r.b1_carry
        logit0, line0, _ = r.model._heads(z0, wrench=False)
        self.prob0 = torch.sigmoid(logit0)
        self.line_W0 = line0.to(dt) @ X_WE0[:, :3, :3].transpose(-1, -2) + X_WE0[:, None, :3, 3]
        self.R0, self.p0 = X_WE0[0, :3, :3, None], X_WE0[0, :3, 3, None]  # (3, 3, 1), (3, 1)

    @torch.no_grad()
    def __call__(self, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        """actions (K, T, 6) [m, rad] -> ``contact_prob`` (K, T+1), ``line_W`` (K, T+1, 2, 3)."""
        r, cfg = self.r, self.r.cfg
        if actions.ndim != 3 or actions.shape[-1] != 6 or actions.shape[1] < 1:
            raise SchemaError(f"PlanningRollout: actions must be (K, T>=1, 6), got {tuple(actions.shape)}")
        K, T = actions.shape[:2]
        L, dt, dev = cfg.latent, self.X_WE0.dtype, self.z0.device
        actions = actions.to(self.z0.dtype)

        # The action part of the fused first layer, every step at once (step-major rows).
        e = torch.addmm(r.ba, actions.transpose(0, 1).reshape(T * K, 6), r.Wa_t)
        if r.relu_a:
            e.clamp_min_(0.0)
        pre_all = torch.addmm(self.b1, e, r.W1_act).view(T, K, -1)
        pre_all[0] += self.first

        # Component-major (see _rotation): rows [v (3), w (3)] of every step and sample, (6, T, K).
        a_cm = _cm(actions.permute(2, 1, 0), dt)
        t_a = a_cm[:3]  # (3, T, K)
        # the commands' rotations (3, 3, T, K): needed in the loop only to move the plane
        R_a = _rotation(a_cm[3:]) if cfg.table_state else None
        carried = torch.empty(T, K, r.carry_dim, dtype=self.z0.dtype, device=dev)
        planes = torch.empty(T, K, _PLANE_DIM, dtype=self.z0.dtype, device=dev) if cfg.table_state else None
        deltas = []
        lat, plane = self.z0[:, :L], self.plane0
        for t in range(T):
            pre = pre_all[t]
            if t > 0:
                pre.addmm_(carried[t - 1], r.W1_carry)
                if plane is not None:
                    pre.addmm_(plane, r.W1_plane)
            hidden = r.step1.parts(pre)
            if cfg.dynamics_residual:
                torch.add(lat, _run(r.dyn_rest, hidden[0]) if r.dyn_rest else hidden[0], out=carried[t])
                lat = carried[t]
            elif r.dyn_rest:
                _run(r.dyn_rest, hidden[0], out=carried[t])
            else:
                carried[t] = hidden[0]
            delta = None
            if r.off_rest is not None:
                delta = _run(r.off_rest, hidden[1]) if r.off_rest else hidden[1]
                deltas.append(delta)
            if planes is not None:
                # move_plane: with T(a) T(Δa) = [R | t], n' = R^T n and offset' = offset + n . t / 0.1 m
                n = _cm(plane[:, :3].t(), dt)  # (3, K)
                n_next = _apply3_t(R_a[:, :, t], n)
                t_step = t_a[:, t]
                if delta is not None:
                    d = _cm(delta.t(), dt)  # (6, K)
                    n_next = _apply3_t(_rotation(d[3:]), n_next)
                    t_step = t_step + _apply3(R_a[:, :, t], d[:3])
                planes[t, :, :3] = n_next.t()
                planes[t, :, 3:] = plane[:, 3:] + ((n * t_step).sum(0) / _OFFSET_SCALE)[:, None]
                plane = planes[t]

        # Decode t = 1..T at once (t = 0 is shared).
        prob, line = r._heads(carried.view(T * K, -1), None if planes is None else planes.view(T * K, -1),
                              self.bh, self.keypoints)

        # Poses: X(t+1) = X(t) T(a_t) T(Δa_{t+1}), as rotation R and translation p, component-major.
        if deltas:
            d = _cm(torch.stack(deltas).permute(2, 0, 1), dt)  # (6, T, K)
            if R_a is None:  # the commands' and the offsets' rotations in one go
                R_both = _rotation(torch.cat([a_cm[3:], d[3:]], dim=1))
                R_a, R_d = R_both[:, :, :T], R_both[:, :, T:]
            else:
                R_d = _rotation(d[3:])
            R_step = _matmul3(R_a, R_d)
            p_step = t_a + _apply3(R_a, d[:3])
        else:
            R_step, p_step = (R_a if R_a is not None else _rotation(a_cm[3:])), t_a
        R, p = self.R0, self.p0
        Rs, ps = [], []
        for t in range(T):
            p = p + _apply3(R, p_step[:, t])
            R = _matmul3(R, R_step[:, :, t])
            Rs.append(R)
            ps.append(p)
        # endpoints (3, 2, T, K) in E_t -> in W
        line = _cm(line.view(T, K, 2, 3).permute(3, 2, 0, 1), dt)
        q = (torch.stack(Rs, dim=2)[:, :, None] * line[None]).sum(1) + torch.stack(ps, dim=1)[:, None]
        line_W = torch.empty(K, T + 1, 2, 3, dtype=dt, device=dev)
        line_W[:, 0] = self.line_W0
        line_W[:, 1:] = q.permute(3, 2, 1, 0)
        contact_prob = torch.empty(K, T + 1, dtype=prob.dtype, device=dev)
        contact_prob[:, 0] = self.prob0
        contact_prob[:, 1:] = prob.view(T, K).t()
        return {"contact_prob": contact_prob, "line_W": line_W}
