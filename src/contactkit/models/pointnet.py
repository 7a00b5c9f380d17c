"""PointNet-style point-cloud encoder (Qi et al. 2017; thesis ref. [93]).

A shared per-point MLP lifts each point to a feature, a max-pool over points
makes the result independent of point order and count, and a small MLP head
maps the pooled feature to the embedding size. Used by the chapter III
contact-feature dynamics encoder (thesis A.1) and reusable by other families.

No batch normalisation: the original PointNet has it, but here a sample's
embedding must not depend on the rest of the batch, so that one observation
encoded on the robot equals the same observation inside an MPPI batch of 512
and train and eval modes compute the same function.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from contactkit.errors import SchemaError


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, final_activation: bool = False) -> nn.Sequential:
    """Linear layers ``in_dim -> hidden... -> out_dim`` with ReLU between them."""
    layers: list[nn.Module] = []
    dims = [in_dim, *hidden, out_dim]
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(d_in, d_out))
        if i < len(dims) - 2 or final_activation:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class _LinearMaxPool(torch.autograd.Function):
    """``(x W^T + b).max(dim=1).values`` for x (B, P, D): the gradient flows only through each (cloud,
    channel)'s argmax point, so the backward gathers B x C rows instead of multiplying B x P x C ones."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        vals, idx = torch.nn.functional.linear(x, weight, bias).max(dim=1)  # (B, C)
        ctx.save_for_backward(x, weight, idx)
        return vals

    @staticmethod
    def backward(ctx, g):
        x, weight, idx = ctx.saved_tensors
        B, _, D = x.shape
        at = idx.unsqueeze(-1).expand(B, idx.shape[1], D)  # (B, C, D): the argmax point of each channel
        gx = gw = gb = None
        if ctx.needs_input_grad[0]:
            gx = torch.zeros_like(x).scatter_add_(1, at, (g.unsqueeze(-1) * weight.unsqueeze(0)).to(x.dtype))
        if ctx.needs_input_grad[1]:
            gw = torch.einsum("bc,bcd->cd", g, torch.gather(x, 1, at).to(g.dtype)).to(weight.dtype)
        if ctx.needs_input_grad[2]:
            gb = g.sum(0).to(weight.dtype)
        return gx, gw, gb


def _autocast_on() -> bool:
    """Any autocast region (mixed precision, CUDA or CPU) is active: the fused pool then steps aside, so autocast
    casts the plain ops as it casts every other layer."""
    try:
        return any(torch.is_autocast_enabled(d) for d in ("cuda", "cpu"))
    except TypeError:  # an older torch: no device argument
        return torch.is_autocast_enabled()


def linear_max_pool(x: torch.Tensor, linear: nn.Linear) -> torch.Tensor:
    """Max over dim 1 of ``linear(x)`` for x (B, P, D) -> (B, C); when training, with the cheap backward of
    :class:`_LinearMaxPool` (equal values; the same gradient but where two points tie exactly)."""
    if torch.is_grad_enabled() and not torch.jit.is_tracing() and not torch.onnx.is_in_onnx_export() \
            and not _autocast_on():
        return _LinearMaxPool.apply(x, linear.weight, linear.bias)
    return linear(x).max(dim=1).values


class PointNetEncoder(nn.Module):
    """points (B, P, 3) -> global feature (B, out_dim).

    Args:
        out_dim: size of the returned embedding.
        widths: per-point MLP widths, e.g. (64, 128, 256) for 3->64->128->256,
            each followed by ReLU, then max-pooled over the P points.
        head: hidden widths of the MLP applied after pooling (may be empty:
            one linear layer).
        in_dim: per-point input channels (3 for xyz).
        global_dim: size of an optional per-cloud feature concatenated to the
            pooled feature before the head (0: none).
    """

    def __init__(
        self,
        out_dim: int,
        widths: Sequence[int] = (64, 128, 256),
        head: Sequence[int] = (128,),
        in_dim: int = 3,
        global_dim: int = 0,
    ):
        super().__init__()
        if not widths:
            raise SchemaError("PointNetEncoder: widths must name at least one per-point layer")
        self.in_dim, self.global_dim = in_dim, global_dim
        self.point_mlp = mlp(in_dim, widths[:-1], widths[-1], final_activation=True)
        self.head = mlp(widths[-1] + global_dim, head, out_dim)

    def forward(self, points: torch.Tensor, global_feature: torch.Tensor | None = None) -> torch.Tensor:
        """points: (B, P, in_dim), P >= 1; global_feature (B, global_dim) when global_dim > 0 -> (B, out_dim)."""
        if points.ndim != 3 or points.shape[-1] != self.in_dim or points.shape[1] == 0:
            raise SchemaError(
                f"PointNetEncoder: points must be (B, P>=1, {self.in_dim}), got {tuple(points.shape)}"
            )
        # The max over points of ReLU(h) is the ReLU of the max of h: pool the last layer's pre-activation
        # (linear_max_pool: the backward touches only the argmax points; amax's built an equality mask over
        # every point and channel and took most of a training step), then ReLU the pooled (B, C).
        last = self.point_mlp[-2]  # mlp(...) ends Linear, ReLU
        pooled = torch.relu(linear_max_pool(self.point_mlp[:-2](points), last))  # (B, widths[-1])
        if self.global_dim:
            if global_feature is None or global_feature.shape != (points.shape[0], self.global_dim):
                got = None if global_feature is None else tuple(global_feature.shape)
                raise SchemaError(f"PointNetEncoder: global_feature must be (B, {self.global_dim}), got {got}")
            pooled = torch.cat([pooled, global_feature], dim=-1)
        return self.head(pooled)
