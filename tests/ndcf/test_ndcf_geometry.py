"""SDF, surface sampling, inside tests and the NDCF metrics against independent references."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from contactkit.errors import EpisodeError
from contactkit.geometry.metrics import chamfer_distance, chamfer_mm2, downsample, mesh_inside_fn, volumetric_iou
from contactkit.geometry.sdf import MeshSDF, box_sdf, points_in_tets, sample_surface
from contactkit.sim.fem_mesh import (TERRAINS, boundary_triangles, cube_tet_mesh, heightfield_prisms,
                                     heightfield_solid, read_vtk, sample_terrain, write_vtk_polydata,
                                     write_vtk_tets)


def _ref_chamfer(p, q):
    return cKDTree(q).query(p)[0].__pow__(2).mean() + cKDTree(p).query(q)[0].__pow__(2).mean()


def test_chamfer_matches_scipy_kdtree():
    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(3000, 3)) * 0.01, rng.normal(size=(2000, 3)) * 0.01 + 0.002
    assert chamfer_distance(p, q) == pytest.approx(_ref_chamfer(p, q), rel=1e-9)
    # mm² and downsampling: same subsets as the reference would draw.
    mm2 = chamfer_mm2(p, q, n=500, rng=3)
    r = np.random.default_rng(3)
    ps, qs = downsample(p, 500, rng=r), downsample(q, 500, rng=r)
    assert mm2 == pytest.approx(_ref_chamfer(ps, qs) * 1e6, rel=1e-9)
    assert chamfer_distance(p, p) == 0.0


def test_voxel_downsampled_patch_chamfer():
    rng = np.random.default_rng(1)
    # A patch whose points bunch up in one corner: voxel downsampling spreads the sample.
    dense = rng.random((5000, 3)) * [0.002, 0.002, 0]
    sparse = rng.random((300, 3)) * [0.02, 0.02, 0]
    cloud = np.concatenate([dense, sparse])
    v = downsample(cloud, 300, voxel=0.002, rng=0)
    assert len(v) <= 300
    assert np.mean(np.all(v[:, :2] < 0.002, axis=1)) < 0.1  # the bunch is one voxel or so
    assert chamfer_mm2(cloud, cloud, n=300, voxel=0.002) == pytest.approx(0.0, abs=1e-12)


def test_volumetric_iou_of_boxes_is_exact_ratio():
    a_lo, a_hi = np.zeros(3), np.ones(3)
    b_lo, b_hi = np.array([0.5, 0.0, 0.0]), np.array([1.5, 1.0, 1.0])
    inside = lambda lo, hi: (lambda p: np.all((p >= lo) & (p <= hi), axis=1))  # noqa: E731
    iou = volumetric_iou(inside(a_lo, a_hi), inside(b_lo, b_hi), [-0.1] * 3, [1.6, 1.1, 1.1], n=100_000)
    assert iou == pytest.approx(0.5 / 1.5, abs=0.01)
    # The mesh path (ray parity) agrees with the tet-volume path on a cube.
    v, t = cube_tet_mesh(1.0, 3, center=(0.5, 0.5, 0.5))
    f = boundary_triangles(v, t)
    iou_mesh = volumetric_iou(mesh_inside_fn(v, f), lambda p: points_in_tets(p, v, t), [-0.1] * 3, [1.1] * 3, n=20_000)
    assert iou_mesh > 0.995


def test_box_sdf_and_mesh_sdf_agree_sign_negative_inside():
    v, t = cube_tet_mesh(0.046, 4, center=(0, 0, 0.023))
    f = boundary_triangles(v, t)
    rng = np.random.default_rng(2)
    q = rng.uniform(-0.04, 0.07, size=(4000, 3))
    exact, normals = box_sdf(q, [-0.023, -0.023, 0], [0.023, 0.023, 0.046])
    got = MeshSDF(v, f).signed_distance(q)
    np.testing.assert_allclose(got, exact, atol=1e-6)
    assert (exact < 0).sum() > 100
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    # The gradient is the SDF's: a small step along it changes the SDF by the step.
    step = 1e-5
    out = exact > 1e-3
    e2, _ = box_sdf(q[out] + step * normals[out], [-0.023, -0.023, 0], [0.023, 0.023, 0.046])
    np.testing.assert_allclose(e2 - exact[out], step, atol=1e-9)


def test_tet_mesh_surface_is_closed_and_sampled_uniformly():
    import trimesh

    v, t = cube_tet_mesh(0.046, 5)
    assert len(v) == 216
    f = boundary_triangles(v, t)
    m = trimesh.Trimesh(v, f, process=False)
    assert m.is_watertight and m.volume == pytest.approx(0.046 ** 3)
    pts, n = sample_surface(v, f, 6000, rng=0)
    # Uniform by area: each of the 6 faces gets about a sixth of the points.
    counts = np.bincount(np.argmax(np.abs(n), axis=1) * 2 + (n.sum(axis=1) > 0), minlength=6)
    assert counts.min() > 850
    assert np.abs(MeshSDF(v, f).signed_distance(pts)).max() < 1e-6


@pytest.mark.parametrize("kind", TERRAINS)
def test_terrain_solids_and_prisms(kind):
    import trimesh

    terrain = sample_terrain(kind, np.random.default_rng(4))
    V, F = heightfield_solid(terrain, 24)
    m = trimesh.Trimesh(V, F, process=False)
    assert m.is_watertight and m.volume > 0
    if kind != "box":
        prisms = heightfield_prisms(terrain, [-0.01, -0.01], [0.01, 0.01], cell=0.005)
        assert len(prisms) == 2 * 4 * 4
        top = np.concatenate([p[:3] for p in prisms])
        np.testing.assert_allclose(top[:, 2], terrain.height(top[:, 0], top[:, 1]))


def test_vtk_roundtrip_and_rejections(tmp_path):
    v, t = cube_tet_mesh(0.046, 2)
    write_vtk_tets(tmp_path / "a.vtk", v, t)
    m = read_vtk(tmp_path / "a.vtk")
    np.testing.assert_array_equal(m.cells, t)
    np.testing.assert_allclose(m.points, v)
    write_vtk_polydata(tmp_path / "s.vtk", v[:4], [[0, 1, 2], [0, 2, 3, 1]], cell_data={"surface": [0, 1]})
    s = read_vtk(tmp_path / "s.vtk")
    assert [list(p) for p in s.cells] == [[0, 1, 2], [0, 2, 3, 1]]
    np.testing.assert_array_equal(s.cell_data["surface"], [0, 1])
    text = (tmp_path / "a.vtk").read_text()
    (tmp_path / "cut.vtk").write_text(text[: len(text) // 2])
    with pytest.raises(EpisodeError, match="truncated|malformed"):
        read_vtk(tmp_path / "cut.vtk")
    (tmp_path / "nan.vtk").write_text(text.replace(repr(float(v[0, 0])), "nan", 1))
    with pytest.raises(EpisodeError, match="non-finite"):
        read_vtk(tmp_path / "nan.vtk")


def test_a_patch_is_scored_against_each_stored_label():
    from contactkit.train.ndcf_eval import score_trial, summarise

    rng = np.random.default_rng(2)
    v, t = cube_tet_mesh(0.046, 3, center=(0, 0, 0.023))
    f = boundary_triangles(v, t)
    surf, _ = sample_surface(v, f, 3000, rng)
    band = surf[:, 2] < 0.003                       # a thick bottom layer
    drake = band & (np.abs(surf[:, 0]) < 0.01)      # a strip inside it
    trial = {"mesh_vertices": v, "mesh_triangles": f, "surface_points": surf, "surface_contact": band,
             "surface_contact_band": band, "surface_contact_drake": drake, "terrain": 0}
    pred = {"mesh": (v, f), "patch": surf[drake]}   # predicts exactly the Drake patch
    row = score_trial(pred, trial)
    assert row["patch_cd_drake_mm2"] == pytest.approx(0.0, abs=1e-9)
    assert row["patch_cd_band_mm2"] == pytest.approx(row["patch_cd_mm2"]) and row["patch_cd_band_mm2"] > 1.0
    s = summarise([row, row])["all"]
    assert s["patch_cd_drake_mm2"]["n"] == 2 and s["patch_cd_band_mm2"]["mean"] == pytest.approx(row["patch_cd_band_mm2"])
    # a trial of an older kind (one label) is scored against that one only
    old = {k: v for k, v in trial.items() if not k.startswith("surface_contact_")}
    assert "patch_cd_drake_mm2" not in score_trial(pred, old) and "patch_cd_drake_mm2" not in summarise([score_trial(pred, old)])["all"]


def test_the_authors_patch_protocol_voxelises_the_prediction_only():
    from contactkit.geometry.metrics import chamfer_mm2, downsample
    from contactkit.train.ndcf_eval import patch_chamfer

    rng = np.random.default_rng(5)
    true = rng.random((2000, 3)) * [0.02, 0.02, 0.0]
    pred = true[:1500] + rng.normal(0, 2e-4, (1500, 3))
    trial = {"surface_points": true, "surface_contact": np.ones(len(true), bool)}
    ours = patch_chamfer(pred, trial, rng=1)
    assert ours == pytest.approx(chamfer_mm2(pred, true, n=300, voxel=0.001, rng=1))  # both voxelised, as before
    theirs = patch_chamfer(pred, trial, rng=1, voxel_truth=False)
    r = np.random.default_rng(1)
    a, b = downsample(pred, 300, 0.001, r), downsample(true, 300, None, r)
    ref = (cKDTree(b).query(a)[0] ** 2).mean() * 1e6 + (cKDTree(a).query(b)[0] ** 2).mean() * 1e6
    assert theirs == pytest.approx(ref, rel=1e-9) and theirs != pytest.approx(ours)


def test_the_true_patch_leaves_out_the_added_positives():
    from contactkit.train.ndcf_eval import patch_chamfer

    rng = np.random.default_rng(6)
    uniform = rng.random((800, 3)) * [0.02, 0.02, 0.0]
    positives = np.tile([[0.001, 0.001, 0.0]], (400, 1))  # a dense cluster where the added positives lie
    trial = {"surface_points": np.concatenate([uniform, positives]),
             "surface_contact": np.ones(1200, bool), "surface_uniform": np.r_[np.ones(800, bool), np.zeros(400, bool)]}
    only_uniform = {"surface_points": uniform, "surface_contact": np.ones(800, bool)}
    pred = uniform[:500]
    assert patch_chamfer(pred, trial, rng=3, voxel_truth=False) == pytest.approx(
        patch_chamfer(pred, only_uniform, rng=3, voxel_truth=False))
