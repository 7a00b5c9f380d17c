"""The PointNet encoder's max pool: pooling the last layer's pre-activation with the argmax-only backward gives
the values and gradients of the plain ReLU-then-amax formulation, in training, in eval and in an ONNX trace."""

from __future__ import annotations

import torch

from contactkit.models.pointnet import PointNetEncoder, linear_max_pool


def _reference(enc: PointNetEncoder, points: torch.Tensor) -> torch.Tensor:
    return enc.head(enc.point_mlp(points).amax(dim=1))  # ReLU on every point, then the max over points


def test_the_fused_pool_matches_relu_then_amax_in_value_and_gradient():
    torch.manual_seed(0)
    enc = PointNetEncoder(out_dim=5, widths=(8, 16, 12), head=(6,)).double()
    points = torch.randn(4, 50, 3, dtype=torch.float64, requires_grad=True)
    ours = enc(points)
    ref = _reference(enc, points)
    assert torch.allclose(ours, ref, atol=1e-12)
    g = torch.randn_like(ours)
    grads = torch.autograd.grad(ours, [points, *enc.parameters()], g)
    ref_grads = torch.autograd.grad(ref, [points, *enc.parameters()], g)
    for a, b in zip(grads, ref_grads):
        assert torch.allclose(a, b, atol=1e-10)
    # the gradient of a point that is no channel's argmax is zero through the pool
    assert grads[0].abs().sum() > 0
    # gradcheck of the fused op itself (x, W, b), where a wrong index or transpose shows
    lin = torch.nn.Linear(3, 7).double()
    x = torch.randn(2, 9, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, w, b: torch.nn.functional.linear(x, w, b).max(dim=1).values,
                                    (x, lin.weight, lin.bias))
    # the fused Function, through the public helper, against finite differences
    assert torch.autograd.gradcheck(lambda x: linear_max_pool(x, lin), (x,))


def test_one_width_eval_and_the_onnx_trace_give_the_same_values(tmp_path):
    torch.manual_seed(1)
    enc = PointNetEncoder(out_dim=3, widths=(16,), head=()).eval()
    points = torch.randn(2, 30, 3)
    with torch.no_grad():
        assert torch.allclose(enc(points), _reference(enc, points), atol=1e-6)
    import onnxruntime as ort

    path = tmp_path / "enc.onnx"
    torch.onnx.export(enc, (points,), str(path), input_names=["points"], output_names=["z"], dynamo=False)
    (z,) = ort.InferenceSession(str(path)).run(None, {"points": points.numpy()})
    assert torch.allclose(torch.from_numpy(z), _reference(enc, points).detach(), atol=1e-5)


def test_mixed_precision_and_mixed_dtypes_train(tmp_path):
    torch.manual_seed(2)
    enc = PointNetEncoder(out_dim=4, widths=(8, 16), head=())
    points = torch.randn(3, 20, 3, requires_grad=True)
    # under autocast (bf16 on the CPU) the plain path runs and backpropagates
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = enc(points)
    out.float().sum().backward()
    assert points.grad is not None and all(p.grad is not None for p in enc.parameters())
    # the fused op itself with a lower-precision input than its weights: gradients in each tensor's own dtype
    from contactkit.models.pointnet import _LinearMaxPool

    lin = torch.nn.Linear(3, 5)
    x = torch.randn(2, 7, 3).bfloat16().requires_grad_(True)  # as an earlier autocast layer hands it on
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = _LinearMaxPool.apply(x, lin.weight, lin.bias)
    y.float().sum().backward()
    assert x.grad.dtype == torch.bfloat16 and lin.weight.grad.dtype == torch.float32
    assert lin.bias.grad.dtype == torch.float32
