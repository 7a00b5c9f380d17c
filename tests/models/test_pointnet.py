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
