"""The 4.5.1 point-cloud baseline (``ndcf_baseline``) on synthetic box trials: no Drake, CPU, small widths."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from contactkit.errors import ContactkitError
from contactkit.models.ndcf import chamfer_torch
from contactkit.models.ndcf_baseline import (NdcfBaselineConfig, NdcfBaselineModel, baseline_loss, chamfer_sym_torch,
                                             chamfer_uni_torch, cube_face_template, cube_surface_template)
from contactkit.train import ndcf_baseline as nb

SMALL = dict(n_partial=128, encoder_widths=(16, 32, 64), bottleneck=64, wrench_hidden=(16,), wrench_embed=16,
             decoder_hidden=(64,), n_surface_out=256, n_patch_out=32, n_surface_target=256, n_patch_target=32)
CUBE_LO, CUBE_HI = np.array([-0.023, -0.023, 0.0]), np.array([0.023, 0.023, 0.046])


def box_surface(lo, hi, n, rng):
    """n points area-uniformly on the box [lo, hi] (m)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    ext = hi - lo
    areas = np.array([ext[1] * ext[2], ext[0] * ext[2], ext[0] * ext[1]]).repeat(2)
    face = rng.choice(6, n, p=areas / areas.sum())
    pts = lo + rng.random((n, 3)) * ext
    axis = face // 2
    pts[np.arange(n), axis] = np.where(face % 2 == 0, lo[axis], hi[axis])
    return pts


def box_mesh(lo, hi):
    """The box [lo, hi] as 8 vertices and 12 outward triangles."""
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def box_trial(lo, hi, seed=0, n_surface=3000, n_partial=1600, cameras=range(8), key="t"):
    """A synthetic ndcf trial: a box (m, E) pressed on its z = hi face, a partial cloud from 8 azimuth sectors."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    surf = box_surface(lo, hi, n_surface, rng)
    contact = (surf[:, 2] > hi[2] - 1e-9) & (np.abs(surf[:, 0]) < 0.015) & (np.abs(surf[:, 1]) < 0.015)
    part = box_surface(lo, hi, n_partial, rng)
    part = part[part[:, 2] < hi[2] - 1e-9]  # the terrain hides the pressed face
    sector = np.floor((np.arctan2(part[:, 1], part[:, 0]) + np.pi) / (2 * np.pi) * 8).astype(int) % 8
    keep = np.isin(sector, list(cameras))
    v, f = box_mesh(lo, hi)
    return {"__key__": key, "trial": seed, "terrain": 0, "rotation": 0,
            "surface_points": surf.astype(np.float32), "surface_contact": contact,
            "surface_normals": np.zeros_like(surf, np.float32),
            "partial_points": part[keep].astype(np.float32), "partial_camera": sector[keep].astype(np.int8),
            "wrench": rng.normal(size=6).astype(np.float32) * np.array([0.3, 0.3, 1.3, 1e-3, 1e-3, 1e-3], np.float32),
            "mesh_vertices": v.astype(np.float32), "mesh_triangles": f.astype(np.int32)}


def template_model(**over) -> NdcfBaselineModel:
    """A model whose decoders output exactly the templates (the nominal cube and its contact face)."""
    model = NdcfBaselineModel(NdcfBaselineConfig(**over))
    with torch.no_grad():
        for dec in (model.surface_decoder, model.patch_decoder):
            dec.net[-1].weight.zero_()
            dec.net[-1].bias.zero_()
    return model.eval()


def cams_of(points, trial):
    """Camera ids of the points of a batch (they are copies of the trial's partial points)."""
    lut = {p.tobytes(): int(c) for p, c in zip(trial["partial_points"], trial["partial_camera"])}
    return {lut[p.tobytes()] for p in np.asarray(points, np.float32)}


def test_config_defaults_and_mapping():
    c = NdcfBaselineConfig()
    assert (c.xi1, c.xi2, c.xi3) == (1e4, 1e4, 1e4)
    assert (c.n_partial, c.encoder_widths, c.bottleneck, c.n_surface_out, c.n_patch_out) == \
        (1024, (64, 128, 256), 256, 2048, 256)
    assert c.center == (0.0, 0.0, 0.023) and c.scale == 0.03
    with pytest.raises(ContactkitError, match="unknown keys"):
        NdcfBaselineConfig.from_mapping({"n_points": 3})
    with pytest.raises(ContactkitError, match="n_patch_out"):
        NdcfBaselineConfig.from_mapping({"n_patch_out": 0})
    d = NdcfBaselineConfig(**SMALL).to_dict()
    assert d["encoder_widths"] == [16, 32, 64]
    assert NdcfBaselineConfig.from_mapping(d) == NdcfBaselineConfig(**SMALL)


def test_forward_shapes_templates_and_order_invariance():
    torch.manual_seed(0)
    model = NdcfBaselineModel(NdcfBaselineConfig(**SMALL))
    partial = torch.rand(3, 100, 3) * 0.046 - torch.tensor([0.023, 0.023, 0.0])
    wrench = torch.randn(3, 6) * torch.tensor([0.3, 0.3, 1.3, 1e-3, 1e-3, 1e-3])  # N, N·m as in the presses
    out = model(partial, wrench)
    assert out["surface"].shape == (3, 256, 3) and out["patch"].shape == (3, 32, 3)
    # Untrained, the offsets are small: the output is the nominal cube (within 1 mm) ...
    assert (out["surface"] - model.surface_template).abs().max() < 1e-3
    surf = cube_surface_template(256)
    half = np.abs(surf - np.array([0, 0, 0.023])).max(1)
    np.testing.assert_allclose(half, 0.023, atol=1e-6)  # every template point on the cube's surface
    np.testing.assert_allclose(cube_face_template(32)[:, 2], 0.046, atol=1e-7)  # the face meeting the terrain
    # ... and a PointNet with max-pool does not care about point order; the wrench matters.
    perm = torch.randperm(100)
    torch.testing.assert_close(model(partial[:, perm], wrench)["surface"], out["surface"])
    assert not torch.allclose(model(partial, wrench * 2)["surface"], out["surface"])
    with pytest.raises(ContactkitError, match="wrench"):
        model(partial, torch.randn(3, 5))


def test_loss_by_hand():
    P = torch.tensor([[[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]]])
    Ps = torch.tensor([[[0.0, 0.0, 0.0]]])
    C = Cs = torch.tensor([[[0.0, 0.0, 2e-3]]])
    t = baseline_loss({"surface": P, "patch": C}, Ps, Cs)
    # CD(P, P*) = (0 + 1 mm²)/2 + 0; CD(C, C*) = 0; CD_uni(C, P) = (2 mm)² from C to its nearest in P.
    assert t["cd_surface_mm2"].item() == pytest.approx(0.5, rel=1e-4)
    assert t["cd_patch_mm2"].item() == pytest.approx(0.0, abs=1e-6)
    assert t["cd_uni_mm2"].item() == pytest.approx(4.0, rel=1e-4)
    assert t["loss"].item() == pytest.approx(1e4 * 4.5e-6, rel=1e-4)


def test_fast_chamfer_matches_cdist_values_and_gradients():
    g = torch.Generator().manual_seed(0)
    a = (torch.rand(2, 300, 3, generator=g, dtype=torch.float64) * 0.046).requires_grad_(True)
    b = (torch.rand(2, 200, 3, generator=g, dtype=torch.float64) * 0.046).requires_grad_(True)
    fast, ref = chamfer_sym_torch(a, b), chamfer_torch(a, b)
    torch.testing.assert_close(fast, ref)
    torch.testing.assert_close(torch.autograd.grad(fast, [a, b]), torch.autograd.grad(ref, [a, b]))
    uni = torch.cdist(a, b).pow(2).min(dim=2).values.mean()
    torch.testing.assert_close(chamfer_uni_torch(a, b), uni)


def test_make_batch_shapes_and_camera_augmentation():
    module = nb.NdcfBaselineModule(NdcfBaselineConfig(**SMALL), lr=1e-3)
    trial = box_trial(CUBE_LO, CUBE_HI, seed=1)
    rng = np.random.default_rng(0)
    b = module.make_batch([trial, box_trial(CUBE_LO, CUBE_HI, seed=2)], rng)
    assert {k: tuple(v.shape) for k, v in b.items()} == \
        {"partial": (2, 128, 3), "wrench": (2, 6), "surface": (2, 256, 3), "patch": (2, 32, 3)}
    assert all(v.dtype == torch.float32 for v in b.values())
    contact = {p.tobytes() for p in trial["surface_points"][trial["surface_contact"]]}
    assert all(p.tobytes() in contact for p in b["patch"][0].numpy())  # C*: only true contact points
    seen = [cams_of(module.make_batch([trial], rng)["partial"][0], trial) for _ in range(30)]
    assert all(len(s) >= 1 for s in seen) and min(len(s) for s in seen) < 8 and len({frozenset(s) for s in seen}) > 5
    # Without augmentation every camera contributes (128 of ~1200 points from 8 sectors).
    plain = nb.NdcfBaselineModule(dataclasses.replace(NdcfBaselineConfig(**SMALL), camera_augment=False))
    assert all(len(cams_of(plain.make_batch([trial], rng)["partial"][0], trial)) == 8 for _ in range(5))
    # A trial seen by camera 3 only: subsets without it fall back to all cameras.
    only3 = box_trial(CUBE_LO, CUBE_HI, seed=3, cameras=[3])
    assert all(cams_of(module.make_batch([only3], rng)["partial"][0], only3) == {3} for _ in range(10))
    # No contact label: C* falls back to the surface points nearest the terrain (highest z in E).
    none = {**trial, "surface_contact": np.zeros(len(trial["surface_points"]), bool)}
    assert module.make_batch([none], rng)["patch"][0, :, 2].min() > 0.046 - 1e-6


def test_training_reduces_loss():
    torch.manual_seed(0)
    model = NdcfBaselineModel(NdcfBaselineConfig(**SMALL))
    module = nb.NdcfBaselineModule(model.cfg)
    module.model = model
    trials = [box_trial([-0.025, -0.025, 0.0], [0.025, 0.025, 0.040], seed=4),
              box_trial([-0.024, -0.022, 0.0], [0.022, 0.024, 0.036], seed=5)]
    batch = module.make_batch(trials, np.random.default_rng(0))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(100):
        opt.zero_grad()
        loss = baseline_loss(model(batch["partial"], batch["wrench"]), batch["surface"], batch["patch"],
                             model.cfg)["loss"]
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], (losses[0], losses[-1])


def test_lightning_step_logs_train_loss(tmp_path):
    import lightning as L

    from contactkit.train.ndcf_data import _EpochBatches

    module = nb.NdcfBaselineModule(NdcfBaselineConfig(**SMALL), lr=1e-3)
    trials = [box_trial(CUBE_LO, CUBE_HI, seed=s) for s in (6, 7)]
    batches = _EpochBatches(trials, 1, module.make_batch, seed=0, epoch=0)  # what NdcfDataModule serves
    trainer = L.Trainer(max_epochs=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(tmp_path))
    trainer.fit(module, train_dataloaders=batches)
    assert {"train/loss", "train/cd_surface_mm2", "train/cd_patch_mm2", "train/cd_uni_mm2"} <= \
        set(trainer.callback_metrics)


def test_predict_meshes_a_watertight_cube():
    from contactkit.geometry.metrics import mesh_inside_fn, volumetric_iou

    model = template_model(n_partial=256, n_surface_out=2048, n_patch_out=64)
    trial = box_trial(CUBE_LO, CUBE_HI, seed=8)
    pred = nb.predict(model, trial, rng=0)
    assert pred["surface_points"].shape == (2048, 3) and pred["surface_points"].dtype == np.float64
    assert pred["patch"].shape == (64, 3) and pred["patch"].dtype == np.float64
    assert pred["infer_s"] >= 0 and pred["mesh_s"] >= 0
    assert pred["mesh"] is not None
    v, f = pred["mesh"]
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    assert (np.unique(edges, axis=0, return_counts=True)[1] == 2).all()  # closed: every edge has two faces
    volume = nb._signed_volume(v, f)
    assert volume == pytest.approx(0.046 ** 3, rel=0.1)  # > 0: wound outwards
    inside_box = lambda p: ((p >= CUBE_LO) & (p <= CUBE_HI)).all(1)  # noqa: E731
    iou = volumetric_iou(mesh_inside_fn(v, f), inside_box, CUBE_LO - 0.004, CUBE_HI + 0.004, n=20_000)
    assert iou > 0.8
    assert nb.mesh_from_points(np.zeros((5, 3))) is None


def test_build_load_model_and_registration():
    from contactkit.datasets.handle import DatasetHandle
    from contactkit.train.registry import Family, get_family

    stats = {"fields": {"wrench": {"mean": [0, 0, -1.5, 0, 0, -2e-4], "std": [0.3, 0.3, 1.3, 7e-4, 7e-4, 0.0]}}}
    cfg = {"model": {"family": "ndcf_baseline", "stage": "train", **SMALL}, "optim": {"lr": 3e-4}, "data": "unused"}
    module = nb.build(cfg, DatasetHandle(Path("unused"), Path("unused"), {}, stats, ""))
    assert module.lr == 3e-4 and module.model.wrench_std[-1].item() == 1.0  # a zero std is stored as 1
    with pytest.raises(ContactkitError, match="unknown keys"):
        nb.build({"model": {"family": "ndcf_baseline", "latent": 3}}, DatasetHandle(Path("u"), Path("u"), {}, {}, ""))
    model = nb.load_model(module.model_config_dict(), module.model.state_dict(), stats)
    assert not model.training
    x, w = torch.rand(2, 50, 3) * 0.04, torch.randn(2, 6)
    module.model.eval()
    torch.testing.assert_close(model(x, w)["surface"], module.model(x, w)["surface"])
    fam = get_family("ndcf_baseline")
    assert fam.kind == "ndcf" and fam.build is nb.build and fam.load_model is nb.load_model
    if "monitor" in {f.name for f in dataclasses.fields(Family)}:
        assert fam.monitor == "last" and fam.make_datamodule is nb.make_datamodule


def test_evaluate_through_evaluate_family(tmp_path, monkeypatch):
    ndcf_eval = pytest.importorskip("contactkit.train.ndcf_eval")
    from contactkit.train import ndcf_data

    trials = [box_trial(CUBE_LO, CUBE_HI, seed=9, key="cube")]
    monkeypatch.setattr(ndcf_data, "load_split", lambda data_dir, split, *a, **k: trials)
    assert ndcf_eval.evaluate_family  # the wiring below calls it
    metrics = nb.evaluate(template_model(n_partial=256, n_surface_out=2048, n_patch_out=64), tmp_path / "data",
                          tmp_path / "eval", {"split": "test"})
    assert metrics["label"] == "baseline" and metrics["trials"] == 1
    assert metrics["iou"] > 0.8 and metrics["geometry_cd_mm2"] < 1.0 and metrics["patch_cd_mm2"] is not None
    assert (tmp_path / "eval" / "trials.json").is_file()
    # `contactkit train eval … eval.all_rotations=true`: the overrides reach the baseline as they reach NDCF.
    trials.append(box_trial(CUBE_LO, CUBE_HI, seed=10, key="cube_r1"))
    trials[-1]["rotation"] = 1
    model = template_model(n_partial=256, n_surface_out=512, n_patch_out=64)
    assert nb.evaluate(model, tmp_path / "data", tmp_path / "e1", {"split": "test"})["trials"] == 1
    assert nb.evaluate(model, tmp_path / "data", tmp_path / "e2",
                       {"split": "test", "eval_overrides": {"all_rotations": True}})["trials"] == 2
    # eval.cameras (the partial cloud's camera subset, issue 33 H6) and eval.patch_voxel_truth (H7) reach it too
    from contactkit.errors import ContactkitError

    with pytest.raises(ContactkitError, match=r"no partial points from cameras \[99\]"):
        nb.evaluate(model, tmp_path / "data", tmp_path / "e3", {"split": "test", "eval_overrides": {"cameras": [99]}})
    both = nb.evaluate(model, tmp_path / "data", tmp_path / "e4", {"split": "test"})["patch_cd_mm2"]
    pred_only = nb.evaluate(model, tmp_path / "data", tmp_path / "e5",
                            {"split": "test", "eval_overrides": {"patch_voxel_truth": False}})["patch_cd_mm2"]
    assert both is not None and pred_only is not None and pred_only != both
