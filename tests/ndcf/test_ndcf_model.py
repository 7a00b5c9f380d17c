"""NDCF networks, losses, latent inference and meshing (thesis 4.3–4.4), on small widths."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from contactkit.geometry.sdf import box_sdf
from contactkit.models.ndcf import (HyperMLP, NdcfConfig, NdcfModel, chamfer_torch, contact_patch, extract_mesh,
                                    infer_latent, pretrain_loss, sdf_gradient, train_loss,
                                    wrench_line_offset)

SMALL = dict(object_hidden=(64, 64), deform_hidden=(16,), contact_hidden=(16, 16), hyper_hidden=(16,))


def test_thesis_defaults():
    c = NdcfConfig()
    assert (c.latent_dim, c.wrench_hidden, c.object_hidden, c.deform_hidden, c.contact_hidden) == \
        (16, 16, (256, 256), (256,), (256, 256))
    assert (c.xi, c.alpha, c.beta, c.omega, c.gamma, c.zeta) == (0.01, 1e-3, 1.0, 0.01, 0.1, 1e-6)
    assert (c.eta, c.infer_lr, c.infer_steps, c.contact_threshold) == (1e-3, 2e-3, 100, 0.2)
    with pytest.raises(Exception, match="unknown keys"):
        NdcfConfig.from_mapping({"latent": 3})


@pytest.mark.parametrize("per_tensor", [False, True])
def test_hypernetwork_batched_matches_per_trial_loop(per_tensor):
    torch.manual_seed(0)
    h = HyperMLP(8, [3, 5, 4, 2], hyper_hidden=(7,), per_tensor=per_tensor)
    x, code = torch.randn(3, 11, 3), torch.randn(3, 8)
    y, params = h(x, code)
    assert params.shape == (3, h.n_params) and h.n_params == 5 * 3 + 5 + 4 * 5 + 4 + 2 * 4 + 2
    if per_tensor:  # one hypernetwork per weight and bias tensor, each predicting its own slice
        assert h.hyper is None and [m[-1].out_features for m in h.hypers] == [15, 5, 20, 4, 8, 2]
        torch.testing.assert_close(params[:, 15:20], h.hypers[1](code))
    for b in range(3):
        p, k, z = params[b], 0, x[b]
        for j, (o, i) in enumerate(h.shapes):
            W = p[k:k + o * i].view(o, i)
            k += o * i
            z = F.linear(z, W, p[k:k + o])
            k += o
            if j < len(h.shapes) - 1:
                z = F.softplus(z, beta=100)
        torch.testing.assert_close(y[b], z)


def test_fields_compose_nominal_sdf_and_deformation():
    torch.manual_seed(1)
    m = NdcfModel(NdcfConfig(**SMALL), n_trials=4)
    q, phi, w = torch.randn(2, 50, 3) * 0.02, m.codes.weight[:2], torch.randn(2, 6)
    out = m(q, phi, w)
    assert out["sdf"].shape == (2, 50) and out["delta"].shape == (2, 50, 3) and out["contact_logit"].shape == (2, 50)
    torch.testing.assert_close(out["sdf"], m.nominal_sdf(q + out["delta"]))
    # The SDF gradient is the autograd one: check against central differences.
    qd = q.double().requires_grad_(True)
    md = m.double()
    g = sdf_gradient(md(qd, phi.double(), w.double())["sdf"], qd)
    e = 1e-6
    for axis in range(3):
        dq = torch.zeros_like(qd)
        dq[..., axis] = e
        fd = (md(qd + dq, phi.double(), w.double())["sdf"] - md(qd - dq, phi.double(), w.double())["sdf"]) / (2 * e)
        torch.testing.assert_close(g[..., axis], fd.detach(), atol=1e-6, rtol=1e-5)


def _box_batch(n=2048, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = np.array([-0.023, -0.023, 0.0]), np.array([0.023, 0.023, 0.046])
    pts = rng.uniform(lo - 0.01, hi + 0.01, size=(n, 3))
    on = n // 2
    face = rng.integers(0, 6, on)
    surf = rng.uniform(lo, hi, size=(on, 3))
    axis = face // 2
    surf[np.arange(on), axis] = np.where(face % 2 == 0, lo[axis], hi[axis])
    pts[:on] = surf
    sdf, nrm = box_sdf(pts, lo, hi)
    sdf[:on] = 0.0
    mask = np.zeros(n, bool)
    mask[:on] = True
    t = lambda a, dt=torch.float32: torch.as_tensor(a, dtype=dt)[None]  # noqa: E731
    return t(pts), t(sdf), t(nrm), t(mask, torch.bool)


@pytest.fixture(scope="module")
def pretrained():
    torch.manual_seed(0)
    m = NdcfModel(NdcfConfig(**SMALL), n_trials=2)
    opt = torch.optim.Adam(m.object.parameters(), lr=3e-3)
    first = None
    for it in range(300):
        batch = _box_batch(seed=it)
        out = pretrain_loss(m, *batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        first = first if first is not None else float(out["sdf_l1"])
    return m, first, float(out["sdf_l1"])


def test_pretraining_fits_the_nominal_box(pretrained):
    m, first, last = pretrained
    assert last < 0.25 * first and last < 1.5e-3  # mean |SDF error| under 1.5 mm
    v, f = extract_mesh(m, m.codes.weight[0].detach() * 0, torch.zeros(6), [-0.04, -0.04, -0.02], [0.04, 0.04, 0.07],
                        resolution=40)
    # The mesh of a field whose D is ~0 is the pretrained box: volume close, winding outward.
    import trimesh

    vol = trimesh.Trimesh(v, f, process=False).volume
    assert vol == pytest.approx(0.046 ** 3, rel=0.2)


@pytest.mark.parametrize("code_scale", [0.0, 3.0])
def test_coarse_to_fine_mesh_equals_full_grid(pretrained, code_scale):
    m, _, _ = pretrained
    g = torch.Generator().manual_seed(3)
    # code_scale 3: a code far from the trained ones, so the untrained D bends the box
    phi, w = torch.randn(m.cfg.latent_dim, generator=g) * code_scale, torch.tensor([0.0, 0.0, -4.0, 0.0, 0.0, 0.0])
    lo, hi = [-0.04, -0.04, -0.02], [0.04, 0.04, 0.07]
    v1, f1 = extract_mesh(m, phi, w, lo, hi, resolution=49, coarse=4)
    v2, f2 = extract_mesh(m, phi, w, lo, hi, resolution=49, coarse=1)
    assert len(f2) > 100
    np.testing.assert_allclose(v1, v2, atol=1e-7)
    np.testing.assert_array_equal(f1, f2)


def test_chunked_field_evaluation_matches_one_call(pretrained):
    from contactkit.models.ndcf import _eval_sdf

    m, _, _ = pretrained
    phi, w = m.codes.weight[0].detach(), torch.zeros(6)
    pts = np.random.default_rng(0).uniform(-0.04, 0.06, (1000, 3))
    whole = _eval_sdf(m, pts, phi, w, chunk=10_000)
    np.testing.assert_allclose(_eval_sdf(m, pts, phi, w, chunk=37), whole, atol=1e-7)
    assert _eval_sdf(m, pts[:0], phi, w).shape == (0,)


def test_train_loss_terms_and_gradients(pretrained):
    m, _, _ = pretrained
    pts, sdf, nrm, mask = _box_batch(512, seed=5)
    batch = {"query_points": pts.repeat(2, 1, 1), "query_sdf": sdf.repeat(2, 1),
             "surface_points": pts[:, :256].repeat(2, 1, 1), "surface_normals": nrm[:, :256].repeat(2, 1, 1),
             "surface_contact": (pts[:, :256, 2] > 0.04).repeat(2, 1),
             "nominal_points": pts.repeat(2, 1, 1), "nominal_surface": mask.repeat(2, 1),
             "wrench": torch.randn(2, 6)}
    m.zero_grad(set_to_none=True)
    for p in m.object.parameters():
        p.requires_grad_(False)  # O frozen after pretraining (4.3.2)
    phi = m.codes(torch.tensor([0, 1]))
    out = train_loss(m, batch, phi)
    assert all(torch.isfinite(v) for v in out.values())
    out["loss"].backward()
    assert m.codes.weight.grad is not None and m.codes.weight.grad.abs().sum() > 0
    assert m.deform.hyper[0].weight.grad.abs().sum() > 0 and m.contact.hyper[0].weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in m.object.parameters())
    # Chamfer against an independent computation.
    a, b = torch.randn(2, 30, 3), torch.randn(2, 20, 3)
    ref = np.mean([((a[i, :, None] - b[i, None]) ** 2).sum(-1).min(1).values.mean()
                   + ((a[i, :, None] - b[i, None]) ** 2).sum(-1).min(0).values.mean() for i in range(2)])
    assert float(chamfer_torch(a, b)) == pytest.approx(float(ref), rel=1e-5)
    for p in m.object.parameters():
        p.requires_grad_(True)


def test_latent_inference_recovers_a_code_batched(pretrained):
    import copy

    m, _, _ = pretrained
    m = copy.deepcopy(m)
    with torch.no_grad():  # an untrained D barely depends on the code: make it, so codes differ in shape
        m.deform.hyper[-1].weight.mul_(30.0)
    torch.manual_seed(3)
    # Teacher codes φ*: points on their zero level sets are the "partial clouds".
    target = torch.randn(2, m.cfg.latent_dim) * 0.5
    w = torch.randn(2, 6)
    clouds = []
    for b in range(2):
        v, f = extract_mesh(m, target[b], w[b], [-0.05, -0.05, -0.03], [0.05, 0.05, 0.08], resolution=32)
        clouds.append(torch.as_tensor(v[np.random.default_rng(b).choice(len(v), 400)], dtype=torch.float32))
    partial = torch.stack(clouds)
    mask = torch.ones(2, 400, dtype=torch.bool)
    mask[1, 300:] = False
    before = m(partial, torch.zeros(2, m.cfg.latent_dim), w)["sdf"].abs().mean(1)
    phi = infer_latent(m, partial, w, mask=mask, steps=100, lr=2e-2, generator=torch.Generator().manual_seed(0))
    after = m(partial, phi, w)["sdf"].abs().mean(1)
    assert phi.shape == (2, m.cfg.latent_dim)
    assert torch.all(after < 0.7 * before), (before, after)
    # Batched inference equals per-trial inference (same start, independent gradients).
    one = infer_latent(m, partial[:1], w[:1], mask=mask[:1], steps=5, lr=2e-2, generator=torch.Generator().manual_seed(0))
    two = infer_latent(m, partial, w, mask=mask, steps=5, lr=2e-2, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(one[0], two[0], atol=1e-6, rtol=1e-5)
    assert all(p.requires_grad for p in m.parameters())


def test_contact_patch_keeps_points_over_threshold(pretrained):
    m, _, _ = pretrained
    phi, w = m.codes.weight[0].detach(), torch.zeros(6)
    v, f = extract_mesh(m, phi, w, [-0.04, -0.04, -0.02], [0.04, 0.04, 0.07], resolution=24)
    patch, prob = contact_patch(m, phi, w, v, f, n_samples=2000, eps=0.2)
    assert prob.shape == (2000,)
    assert len(patch) == int((prob > 0.2).sum())
    patch_all, _ = contact_patch(m, phi, w, v, f, n_samples=2000, eps=-1.0)
    assert len(patch_all) == 2000


def _random_batch(B: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"query_points": torch.randn(B, 40, 3, generator=g) * 0.02,
            "query_sdf": torch.randn(B, 40, generator=g) * 0.01,
            "surface_points": torch.randn(B, 30, 3, generator=g) * 0.02,
            "surface_normals": F.normalize(torch.randn(B, 30, 3, generator=g), dim=-1),
            "surface_contact": torch.rand(B, 30, generator=g) > 0.5,
            "nominal_points": torch.randn(B, 20, 3, generator=g) * 0.02,
            "nominal_surface": torch.ones(B, 20, dtype=torch.bool), "wrench": torch.randn(B, 6, generator=g)}


def test_contact_detach_keeps_the_contact_loss_off_the_codes():
    import dataclasses

    torch.manual_seed(4)
    base = NdcfModel(NdcfConfig(**SMALL), n_trials=3)
    batch, idx = _random_batch(), torch.tensor([0, 2])

    def code_grad(**cfg):
        m = NdcfModel(dataclasses.replace(base.cfg, **cfg), n_trials=3)
        m.load_state_dict(base.state_dict())
        phi = m.codes(idx)
        (g,) = torch.autograd.grad(train_loss(m, batch, phi)["loss"], phi)
        return g, m

    g_thesis, _ = code_grad()
    g_detach, m = code_grad(contact_detach=True)
    g_no_contact, _ = code_grad(gamma=0.0)
    # Detached, the codes' gradient is the loss's without the contact term; the thesis's differs from it.
    torch.testing.assert_close(g_detach, g_no_contact)
    assert (g_thesis - g_no_contact).abs().max() > 1e-3 * g_no_contact.abs().max()
    # T itself still learns from the contact term.
    m.zero_grad(set_to_none=True)
    train_loss(m, batch, m.codes(idx))["loss"].backward()
    assert m.contact.hyper[0].weight.grad.abs().sum() > 0


def test_contact_inputs_geometry_reads_the_predicted_geometry_without_shaping_it():
    torch.manual_seed(5)
    m = NdcfModel(NdcfConfig(**SMALL, contact_inputs="geometry"), n_trials=2)
    assert m.contact.sizes[0] == 7 and NdcfModel(NdcfConfig(**SMALL)).contact.sizes[0] == 3
    q, phi, w = torch.randn(2, 25, 3) * 0.02, m.codes.weight.detach(), torch.randn(2, 6)
    out = m(q, phi, w)
    torch.testing.assert_close(m.contact_logit(q, phi, w), out["contact_logit"])
    # The features are the point, D's displacement and O at the point.
    x = m.normalise(q)
    feats = m.contact_features(x, code=torch.cat([phi, m.encode_wrench(w)], -1))
    torch.testing.assert_close(feats[..., :3], x)
    torch.testing.assert_close(feats[..., 3:6] / 10.0, out["delta"] / m.cfg.scale)
    torch.testing.assert_close(feats[..., 6] / 10.0, m.object(x))
    # T's loss does not reach D or O through them ...
    m.zero_grad(set_to_none=True)
    out["contact_logit"].sum().backward()
    assert m.deform.hyper[0].weight.grad is None and all(p.grad is None for p in m.object.parameters())
    assert m.contact.hyper[0].weight.grad.abs().sum() > 0
    # ... but T's output follows the geometry: another deformation, another contact field.
    with torch.no_grad():
        m.deform.hyper[-1].bias.add_(0.05)
    assert (m.contact_logit(q, phi, w) - out["contact_logit"].detach()).abs().max() > 1e-4
    with pytest.raises(Exception, match="contact_inputs"):
        NdcfConfig.from_mapping({"contact_inputs": "wrench"})


def test_wrench_line_offset_is_the_distance_from_a_point_forces_line_of_action():
    torch.manual_seed(8)
    r = torch.tensor([[0.01, -0.005, 0.046], [-0.02, 0.015, 0.04]])  # where a single force acts (m, E)
    f = torch.tensor([[0.3, -0.2, -1.5], [0.0, 0.4, -0.8]])
    wrench = torch.cat([f, torch.cross(r, f, dim=-1)], -1)  # τ about E's origin
    u = f / f.norm(dim=-1, keepdim=True)
    n = torch.cross(u, torch.tensor([[1.0, 0, 0], [1.0, 0, 0]]), dim=-1)
    n = 0.007 * n / n.norm(dim=-1, keepdim=True)  # 7 mm off the line, perpendicular to it
    q = torch.stack([r, r + 0.02 * u, r + n, r + n - 0.01 * u], dim=1)  # (2, 4, 3)
    p = wrench_line_offset(q, wrench)
    torch.testing.assert_close(p[:, :2], torch.zeros(2, 2, 3), atol=1e-7, rtol=0)  # on the line: no offset
    torch.testing.assert_close(p[:, 2], n, atol=1e-7, rtol=0)
    torch.testing.assert_close(p[:, 3], n, atol=1e-7, rtol=0)  # moving along the force does not change it
    # No force, no line: zero offsets rather than NaN.
    assert torch.equal(wrench_line_offset(q, torch.zeros(2, 6)), torch.zeros_like(q))


def _wrench_line_model(contact_inputs: str, seed: int):
    """A small model reading the wrench line, 25 points near the sponge, the trial codes and two wrenches."""
    torch.manual_seed(seed)
    m = NdcfModel(NdcfConfig(**SMALL, contact_inputs=contact_inputs), n_trials=2)
    q, phi = torch.randn(2, 25, 3) * 0.02 + m.center, m.codes.weight.detach()
    w = torch.tensor([[0.2, 0.1, -1.2, 0.01, -0.02, 0.001], [0.0, -0.3, -0.9, -0.005, 0.0, 0.0]])
    return m, q, phi, w


def test_contact_inputs_wrench_line_reads_the_offset_from_the_line_of_action():
    m, q, phi, w = _wrench_line_model("wrench_line", seed=9)
    assert m.contact.sizes[0] == 7
    out = m(q, phi, w)
    torch.testing.assert_close(m.contact_logit(q, phi, w), out["contact_logit"])
    x = m.normalise(q)
    feats = m.contact_features(x, wrench=w)
    p = wrench_line_offset(q, w)
    torch.testing.assert_close(feats[..., :3], x)
    torch.testing.assert_close(feats[..., 3:6], p / m.cfg.scale, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(feats[..., 6], p.norm(dim=-1) / m.cfg.scale, atol=1e-6, rtol=1e-5)
    # The same force acting along another line (another torque) moves T's field.
    w2 = w.clone()
    w2[:, 3:] += torch.cross(torch.tensor([[0.005, 0.0, 0.0]] * 2), w[:, :3], dim=-1)  # the line moved 5 mm in x
    out2 = m(q, phi, w2)
    assert (out2["contact_logit"] - out["contact_logit"]).abs().max() > 1e-4
    with pytest.raises(Exception, match="needs the wrench"):
        m.contact_features(x)


def test_contact_inputs_wrench_line_indent_adds_the_nominal_sdf():
    from contactkit.models.ndcf import GEOMETRY_GAIN

    m, q, phi, w = _wrench_line_model("wrench_line_indent", seed=10)
    assert m.contact.sizes[0] == 8
    x = m.normalise(q)
    feats = m.contact_features(x, wrench=w)
    torch.testing.assert_close(feats[..., 3:6], wrench_line_offset(q, w) / m.cfg.scale, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(feats[..., 7], GEOMETRY_GAIN * m.nominal_sdf(q) / m.cfg.scale, atol=1e-5, rtol=1e-4)
    # T's loss does not reach O through the indentation input.
    out = m(q, phi, w)
    out["contact_logit"].sum().backward()
    assert all(p.grad is None or p.grad.abs().max() == 0 for p in m.object.parameters())
    torch.testing.assert_close(m.contact_logit(q, phi, w), out["contact_logit"])


def test_contact_from_the_wrench_alone_and_code_dropout():
    import dataclasses

    torch.manual_seed(6)
    base = NdcfModel(NdcfConfig(**SMALL), n_trials=3)
    batch, idx = _random_batch(seed=1), torch.tensor([1, 2])

    def variant(**cfg):
        m = NdcfModel(dataclasses.replace(base.cfg, **cfg), n_trials=3)
        m.load_state_dict(base.state_dict())
        return m

    wrench_only = variant(contact_reads_code=False)
    q, w = torch.randn(2, 20, 3) * 0.02, torch.randn(2, 6)
    # T no longer depends on φ (the SDF still does) ...
    a, b = wrench_only(q, torch.randn(2, 16), w), wrench_only(q, torch.randn(2, 16), w)
    torch.testing.assert_close(a["contact_logit"], b["contact_logit"])
    assert (a["sdf"] - b["sdf"]).abs().max() > 0
    torch.testing.assert_close(wrench_only.contact_logit(q, torch.randn(2, 16), w), a["contact_logit"])
    # ... and equals the thesis model's T at φ = 0.
    torch.testing.assert_close(base.contact_logit(q, torch.zeros(2, 16), w), a["contact_logit"])
    # Dropout 1: every trial's T reads φ = 0 in training, the same loss as T without the code.
    phi = base.codes(idx)
    torch.testing.assert_close(train_loss(variant(contact_code_dropout=1.0), batch, phi)["contact_bce"],
                               train_loss(wrench_only, batch, phi)["contact_bce"])
    assert not torch.allclose(train_loss(base, batch, phi)["contact_bce"],
                              train_loss(wrench_only, batch, phi)["contact_bce"])
    with pytest.raises(Exception, match="contact_code_dropout"):
        NdcfConfig.from_mapping({"contact_code_dropout": 1.5})


def test_contact_cloud_t_reads_the_partial_clouds_code():
    torch.manual_seed(11)
    m = NdcfModel(NdcfConfig(**SMALL, contact_cloud=True), n_trials=3)
    assert m.contact.hyper[0].in_features == 3 * m.cfg.latent_dim
    batch, idx = _random_batch(seed=2), torch.tensor([0, 2])
    g = torch.Generator().manual_seed(3)
    cloud = torch.randn(2, 64, 3, generator=g) * 0.02 + m.center
    q, phi, w = batch["surface_points"], m.codes(idx).detach(), batch["wrench"]
    c = m.encode_cloud(cloud)
    assert c.shape == (2, m.cfg.latent_dim)
    out = m(q, phi, w, cloud_code=c)
    torch.testing.assert_close(m.contact_logit(q, phi, w, c), out["contact_logit"])
    # Another cloud moves T's field and leaves the geometry as it was.
    out2 = m(q, phi, w, cloud_code=m.encode_cloud(cloud.flip(0)))
    assert (out2["contact_logit"] - out["contact_logit"]).abs().max() > 1e-6  # the hypernetwork starts small
    torch.testing.assert_close(out2["sdf"], out["sdf"])
    # The encoder is point-order invariant, and trained by the contact loss through T.
    torch.testing.assert_close(m.encode_cloud(cloud[:, torch.randperm(64)]), c)
    loss = train_loss(m, {**batch, "partial_points": cloud}, m.codes(idx))
    loss["loss"].backward()
    assert m.cloud_encoder.point_mlp[0].weight.grad.abs().sum() > 0
    with pytest.raises(Exception, match="contact_cloud"):
        m.contact_logit(q, phi, w)
    with pytest.raises(Exception, match="contact_cloud=true"):
        NdcfModel(NdcfConfig(**SMALL), n_trials=1).encode_cloud(cloud)


def test_inference_restarts_keep_the_lowest_objective_and_one_start_is_unchanged(pretrained):
    from contactkit.errors import ContactkitError
    from contactkit.train.ndcf import InferenceConfig, infer_code

    m, _, _ = pretrained
    torch.manual_seed(4)
    partial, w = torch.rand(1, 200, 3) * 0.04 + torch.tensor([-0.02, -0.02, 0.0]), torch.randn(1, 6)
    one = InferenceConfig(steps=5, lr=2e-2)
    got = infer_code(m, partial, w, one, generator=torch.Generator().manual_seed(7))
    ref = infer_latent(m, partial, w, steps=5, lr=2e-2, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(got, ref, atol=0, rtol=0)  # one start: exactly Eq. 4.6 as before
    # R starts: the kept code is the one of the lowest objective among the R optimised starts
    three = InferenceConfig(steps=5, lr=2e-2, restarts=3)
    best = infer_code(m, partial, w, three, generator=torch.Generator().manual_seed(7))
    starts = infer_latent(m, partial.expand(3, -1, -1), w.expand(3, -1), steps=5, lr=2e-2,
                          generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        obj = m.sdf(partial.expand(3, -1, -1), starts, w.expand(3, -1)).abs().mean(1) + m.cfg.eta * starts.pow(2).sum(-1)
    torch.testing.assert_close(best[0], starts[int(torch.argmin(obj))])
    # the eval section's keys reach the config; bad values are one-line errors
    cfg = InferenceConfig.from_mapping({"lr": 0.03, "restarts": 4, "cameras": [0, 3, 5], "limit": 9})
    assert (cfg.lr, cfg.restarts, cfg.cameras) == (0.03, 4, (0, 3, 5))
    for bad, msg in (({"restarts": 0}, "restarts must be >= 1"), ({"lr": -1.0}, "lr must be > 0")):
        with pytest.raises(ContactkitError, match=msg):
            InferenceConfig.from_mapping(bad)


def test_the_camera_subset_reaches_ndcfs_partial_cloud(pretrained):
    from contactkit.errors import ContactkitError
    from contactkit.train.ndcf import InferenceConfig, predict

    m, _, _ = pretrained
    trial = {"__key__": "t0", "partial_points": np.random.default_rng(0).random((300, 3)).astype(np.float32) * 0.04,
             "partial_camera": (np.arange(300) % 8).astype(np.int8), "wrench": np.zeros(6, np.float32)}
    with pytest.raises(ContactkitError, match=r"no partial points from cameras \(9,\)"):
        predict(m, trial, InferenceConfig(steps=1, cameras=(9,)))


def _probe_trial(m):
    """A trial whose truth is the pretrained model's own mesh at train code 0 (contact: its bottom layer)."""
    from contactkit.geometry.sdf import sample_surface

    phi, w = m.codes.weight[0].detach(), torch.zeros(6)
    v, f = extract_mesh(m, phi, w, [-0.04, -0.04, -0.02], [0.04, 0.04, 0.07], resolution=24)
    surf, _ = sample_surface(v, f, 3000, np.random.default_rng(0))
    contact = surf[:, 2] < surf[:, 2].min() + 0.003
    return {"__key__": "probe", "trial": 0, "terrain": 0, "mesh_vertices": v, "mesh_triangles": f,
            "surface_points": surf, "surface_contact": contact, "surface_contact_band": contact,
            "surface_contact_drake": contact & (surf[:, 0] > 0), "partial_points": v.astype(np.float32),
            "partial_camera": (np.arange(len(v)) % 8).astype(np.int8), "wrench": np.zeros(6, np.float32)}


def test_the_h1_probes_score_the_patch_at_the_inferred_zero_and_another_code(pretrained):
    from contactkit.train.ndcf import InferenceConfig, predict
    from contactkit.train.ndcf_eval import score_trial
    from contactkit.results.ndcf_probe import code_probe, eq46_gradients, train_code_recovery

    m, _, _ = pretrained
    trial = _probe_trial(m)
    icfg = InferenceConfig(n_partial=200, steps=3, resolution=16, patch_samples=500, eps=-1.0)
    probe = code_probe(m, trial, icfg, other_code=m.codes.weight[1].detach().numpy())
    assert set(probe["at"]) == {"inferred", "zero", "other_train_code"} and probe["phi_norm"] > 0
    # the patch at the inferred code is the evaluation's own (same inputs, seed and code)
    evaluated = score_trial(predict(m, trial, icfg, rng=0), trial, rng=0)
    assert probe["at"]["inferred"]["patch_cd_mm2"] == pytest.approx(evaluated["patch_cd_mm2"], rel=1e-9)
    assert {"patch_cd_band_mm2", "patch_cd_drake_mm2"} <= set(probe["at"]["zero"])
    # the gradients of Eq. 4.6 in φ: the prior's is 2ηφ, the data term's matches central differences
    partial = torch.as_tensor(trial["partial_points"][:200])[None]
    w = torch.zeros(1, 6)
    phi = torch.randn(1, m.cfg.latent_dim, generator=torch.Generator().manual_seed(1)) * 0.3
    g_data, g_prior = eq46_gradients(m, partial, w, phi, eta=1e-3)
    assert g_prior == pytest.approx(float((2e-3 * phi).norm()), rel=1e-6)
    with torch.enable_grad():
        p = phi.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(m.sdf(partial, p, w).abs().mean(), p)
    d = g / g.norm()
    h = 1e-3
    with torch.no_grad():
        fd = (m.sdf(partial, phi + h * d, w).abs().mean() - m.sdf(partial, phi - h * d, w).abs().mean()) / (2 * h)
    assert float(fd) == pytest.approx(g_data, rel=1e-2) and all(q.requires_grad for q in m.parameters())
    # a train trial: the learned code is the model's row, scored like any code
    rec = train_code_recovery(m, trial, icfg)
    assert -1.0 <= rec["cosine"] <= 1.0 and rec["learned_norm"] == pytest.approx(float(m.codes.weight[0].detach().norm()))
    at_learned = score_trial(predict(m, trial, icfg, rng=0, code=m.codes.weight[0].detach()), trial, rng=0)
    assert rec["at"]["learned"]["patch_cd_mm2"] == pytest.approx(at_learned["patch_cd_mm2"], rel=1e-9)


def test_the_h1_summary_gives_paired_intervals_per_label():
    from contactkit.results.ndcf_probe import summarise_probes

    held = [{"phi_norm": n, "grad_data": 1.0, "grad_prior": g,
             "at": {"inferred": {"patch_cd_mm2": 10.0 + k, "patch_cd_drake_mm2": 5.0},
                    "zero": {"patch_cd_mm2": 12.0 + k, "patch_cd_drake_mm2": 5.0},
                    "other_train_code": {"patch_cd_mm2": None, "patch_cd_drake_mm2": 6.0}}}
            for k, (n, g) in enumerate(((0.1, 2.0), (0.2, 4.0), (0.3, 8.0)))]
    train = [{"cosine": c, "phi_norm": 0.1, "learned_norm": 0.6,
              "at": {"inferred": {"patch_cd_mm2": 9.0}, "learned": {"patch_cd_mm2": 7.0}}} for c in (0.1, 0.5, 0.9)]
    s = summarise_probes(held, train)
    assert s["phi_norm_median"] == pytest.approx(0.2) and s["grad_ratio_median"] == pytest.approx(0.25)
    d = s["inferred_minus_zero"]["patch_cd_mm2"]
    assert (d["mean"], d["low"], d["high"], d["n"]) == (pytest.approx(-2.0), pytest.approx(-2.0), pytest.approx(-2.0), 3)
    assert s["inferred_minus_zero"]["patch_cd_drake_mm2"]["mean"] == pytest.approx(0.0)
    assert s["inferred_minus_other_code"]["patch_cd_mm2"] is None  # no pair has both
    assert s["inferred_minus_other_code"]["patch_cd_drake_mm2"]["mean"] == pytest.approx(-1.0)
    assert s["train_cosine_median"] == pytest.approx(0.5)
    assert s["train_inferred_minus_learned"]["patch_cd_mm2"]["mean"] == pytest.approx(2.0)


def test_positive_sampling_draws_the_asked_share_and_zero_is_the_uniform_draw():
    from contactkit.errors import ContactkitError
    from contactkit.train.ndcf import NdcfRunConfig, pick_surface
    from contactkit.train.ndcf_data import pick_indices

    contact = np.zeros(1000, bool)
    contact[:26] = True  # 2.6 % contact, as the band label's
    js = pick_surface(np.random.default_rng(0), contact, 500, 0.3)
    assert len(js) == 500 and contact[js].sum() == 150
    # 0: the same indices as the uniform draw, from the same generator state
    assert np.array_equal(pick_surface(np.random.default_rng(1), contact, 500, 0.0),
                          pick_indices(np.random.default_rng(1), 1000, 500))
    # a trial without contact is drawn uniformly whatever the share
    assert pick_surface(np.random.default_rng(2), np.zeros(100, bool), 50, 0.5).size == 50
    with pytest.raises(ContactkitError, match="contact_positive_share must be in"):
        NdcfRunConfig.from_model_section({"contact_positive_share": 1.0})


def test_per_tensor_hypernetworks_from_the_config_train():
    cfg = NdcfConfig.from_mapping({**SMALL, "hyper_per_tensor": True, "hyper_hidden": [8]})
    m = NdcfModel(cfg, n_trials=2)
    assert len(m.deform.hypers) == 2 * 2 and len(m.contact.hypers) == 2 * 3 and m.deform.hyper is None
    out = train_loss(m, _random_batch(), m.codes.weight)
    out["loss"].backward()
    assert all(h[0].weight.grad.abs().sum() > 0 for h in m.contact.hypers)
    assert NdcfModel(NdcfConfig(**SMALL)).deform.hypers is None  # the thesis's one hypernetwork by default
