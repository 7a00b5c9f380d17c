"""Point-cloud operations and the robust plane fit, against independent references:
open3d (oriented-box crop, hidden point removal), scipy pdist (furthest
pair), connected components by brute force, and per-voxel loops."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import pdist, squareform

from contactkit.errors import ContactkitError
from contactkit.geometry.planes import fit_plane_lstsq, fit_plane_ransac, orient_plane, plane_basis, signed_distance
from contactkit.geometry.pointcloud import (
    clip_to_box,
    furthest_pair,
    hidden_point_removal,
    in_box,
    lowest_clustered,
    radius_clusters,
    resample,
    voxel_downsample,
)
from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose


def test_in_box_matches_open3d_oriented_box():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, size=(20000, 3))
    R = axis_angle_to_matrix(np.array([0.3, -0.5, 0.9]))
    X_WB = make_pose(R, [0.1, -0.2, 0.05])
    ext = np.array([0.8, 0.4, 0.6])
    obb = o3d.geometry.OrientedBoundingBox(X_WB[:3, 3], R, ext)
    ref = np.zeros(len(pts), bool)
    ref[obb.get_point_indices_within_bounding_box(o3d.utility.Vector3dVector(pts))] = True
    mask = in_box(pts, X_WB, ext)
    assert 300 < mask.sum() < 19000  # 2.4 % of the cube by volume
    np.testing.assert_array_equal(mask, ref)
    np.testing.assert_array_equal(clip_to_box(pts, X_WB, ext), pts[mask])


def test_voxel_downsample_means_per_voxel():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 0.05, size=(3000, 3)).astype(np.float32)
    out = voxel_downsample(pts, 0.01)
    keys = np.floor(pts / 0.01).astype(int)
    ref = {}
    for k, p in zip(map(tuple, keys), pts.astype(np.float64)):
        ref.setdefault(k, []).append(p)
    assert out.dtype == np.float32 and len(out) == len(ref)
    expect = np.array([np.mean(ref[k], axis=0) for k in sorted(ref)])
    np.testing.assert_allclose(out, expect, atol=1e-6)


def test_resample_exact_size_deterministic():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(100, 3))
    a, b = resample(pts, 64, 7), resample(pts, 64, 7)
    np.testing.assert_array_equal(a, b)
    assert len(a) == 64 and len(np.unique(a, axis=0)) == 64  # no repeats when N >= n
    up = resample(pts, 250, np.random.default_rng(3))
    assert up.shape == (250, 3)
    assert len(np.unique(up, axis=0)) == 100  # every point kept, rest repeats
    with pytest.raises(ContactkitError):
        resample(np.zeros((0, 3)), 10)


def test_hidden_point_removal_matches_open3d():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(4)
    g = np.linspace(-0.2, 0.2, 120)
    X, Y = np.meshgrid(g, g)
    plane = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    u = rng.normal(size=(2000, 3))
    sphere = 0.03 * u / np.linalg.norm(u, axis=1, keepdims=True) + [0, 0, 0.1]
    pts = np.vstack([plane, sphere])
    view = np.array([0.02, 0.0, 1.0])
    R = 100 * np.linalg.norm(pts - view, axis=1).max()
    ours = hidden_point_removal(pts, view, radius=R)
    _, ref = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).hidden_point_removal(view, R)
    np.testing.assert_array_equal(ours, np.sort(np.asarray(ref)))
    # The sphere's far side is hidden, its near side visible.
    vis_sphere = ours[ours >= len(plane)] - len(plane)
    assert np.all(sphere[vis_sphere, 2] > 0.1 - 0.03 * 0.5)


def test_furthest_pair_matches_brute_force_small_and_large():
    rng = np.random.default_rng(5)
    # 4000 points take the convex-hull path; the others brute force.
    for n in (7, 500, 4000):
        pts = rng.normal(size=(n, 3)) * [0.05, 0.01, 0.001]  # a flat, elongated cluster
        i, j = furthest_pair(pts)
        assert i < j
        assert np.linalg.norm(pts[i] - pts[j]) == pytest.approx(pdist(pts).max())
    collinear = np.c_[np.linspace(0, 1, 3000), np.zeros(3000), np.zeros(3000)]
    assert furthest_pair(collinear) == (0, 2999)


def test_radius_clusters_match_brute_force_components():
    rng = np.random.default_rng(6)
    pts = np.vstack([rng.normal(0, 0.002, (50, 3)), rng.normal(0.1, 0.002, (80, 3)), rng.uniform(-1, 1, (20, 3))])
    labels = radius_clusters(pts, 0.006)
    # Reference: flood fill over the brute-force adjacency matrix.
    adj = squareform(pdist(pts)) < 0.006
    ref = -np.ones(len(pts), int)
    c = 0
    for s in range(len(pts)):
        if ref[s] >= 0:
            continue
        stack = [s]
        ref[s] = c
        while stack:
            k = stack.pop()
            for m in np.flatnonzero(adj[k] & (ref < 0)):
                ref[m] = c
                stack.append(m)
        c += 1
    # Same partition, and ours is ranked by size: 0 is the 80-point blob.
    assert len(np.unique(labels)) == c
    for lab in np.unique(labels):
        assert len(np.unique(ref[labels == lab])) == 1
    assert (labels == 0).sum() == 80 and (labels == 1).sum() == 50
    np.testing.assert_array_equal(labels, radius_clusters(pts, 0.006))


def _brute_force_components(pts: np.ndarray, radius: float) -> np.ndarray:
    """Component id per point by flood fill over the brute-force adjacency (distance <= radius)."""
    adj = squareform(pdist(pts)) <= radius
    ref = -np.ones(len(pts), int)
    for s in range(len(pts)):
        if ref[s] >= 0:
            continue
        ref[s], stack = s, [s]
        while stack:
            k = stack.pop()
            for m in np.flatnonzero(adj[k] & (ref < 0)):
                ref[m] = s
                stack.append(m)
    return ref


def test_radius_clusters_on_chains_and_many_small_clusters():
    # Long chains (many union rounds), pairs, singletons: the partition is the flood fill's.
    rng = np.random.default_rng(8)
    chain = np.c_[np.linspace(0, 0.5, 250), np.zeros(250), np.zeros(250)]  # 2 mm steps
    pts = np.vstack([chain[rng.permutation(250)], rng.uniform(-1, 1, (300, 3)),
                     np.repeat(rng.uniform(2, 3, (40, 3)), 2, axis=0) + rng.normal(0, 1e-4, (80, 3))])
    labels = radius_clusters(pts, 0.003)
    ref = _brute_force_components(pts, 0.003)
    assert len(np.unique(labels)) == len(np.unique(ref))
    assert all(len(np.unique(ref[labels == lab])) == 1 for lab in np.unique(labels))
    assert (labels == 0).sum() == 250


@pytest.mark.parametrize("min_size,k", [(20, 3), (5, 1), (1, 4), (60, 3)])
def test_lowest_clustered_matches_clustering_everything(min_size, k):
    # Blobs of 3-80 points (some just under min_size), stray points and a sheet;
    # values that interleave the clusters, with ties.
    rng = np.random.default_rng(min_size)
    parts = [rng.normal(c, 0.0015, (m, 3)) for c, m in zip(rng.uniform(-0.2, 0.2, (12, 3)),
                                                            [3, 4, 19, 20, 21, 80, 5, 2, 30, 18, 50, 6])]
    parts.append(rng.uniform(-0.3, 0.3, (200, 3)))
    x, y = np.meshgrid(np.arange(0, 0.05, 0.001), np.arange(0, 0.01, 0.001))
    parts.append(np.c_[x.ravel(), y.ravel(), np.full(x.size, 0.4)])
    pts = np.vstack(parts)
    values = np.round(rng.uniform(0, 1, len(pts)), 2)
    labels = radius_clusters(pts, 0.003)
    big = np.flatnonzero(np.bincount(labels)[labels] >= min_size)
    expect = np.sort(values[big])[:k]
    got = lowest_clustered(pts, values, 0.003, min_size, k)
    np.testing.assert_array_equal(values[got], expect)
    assert np.all(np.bincount(labels)[labels[got]] >= min_size)
    assert len(set(got.tolist())) == len(got)


def test_lowest_clustered_none_qualify_and_bad_input():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, (50, 3))  # all far apart at 1 mm
    assert lowest_clustered(pts, pts[:, 2], 0.001, 2, 3).shape == (0,)
    assert lowest_clustered(pts[:3], pts[:3, 2], 0.001, 5, 3).shape == (0,)
    with pytest.raises(ContactkitError, match="one value per point"):
        lowest_clustered(pts, pts[:10, 2], 0.001, 2, 3)
    with pytest.raises(ContactkitError, match="radius > 0"):
        lowest_clustered(pts, pts[:, 2], 0.0, 2, 3)


# --------------------------------------------------------------------------- planes


def test_ransac_plane_finds_the_dominant_plane_despite_outliers():
    rng = np.random.default_rng(7)
    R = axis_angle_to_matrix(np.array([0.4, 0.2, 0.0]))
    uv = rng.uniform(-0.3, 0.3, size=(30000, 2))
    table = np.c_[uv, rng.normal(0, 0.0004, len(uv))] @ R.T + [0.1, 0.2, 0.7]
    clutter = rng.uniform(-0.3, 0.3, size=(8000, 3)) @ R.T + [0.1, 0.2, 0.85]
    pts = np.vstack([table, clutter])
    fit = fit_plane_ransac(pts, threshold=0.001, seed=3)
    n_true = R[:, 2]
    assert abs(abs(fit.plane[:3] @ n_true) - 1) < 1e-5
    plane = orient_plane(fit.plane, [0.1, 0.2, 2.0])
    assert abs(signed_distance(plane, [[0.1, 0.2, 0.7]])[0]) < 5e-5
    assert fit.inliers[:30000].mean() > 0.95 and fit.inliers[30000:].mean() < 0.05
    assert 0.0002 < fit.rms < 0.0006
    again = fit_plane_ransac(pts, threshold=0.001, seed=3)
    np.testing.assert_array_equal(fit.plane, again.plane)


def test_plane_helpers():
    pts = np.array([[0, 0, 1.0], [1, 0, 1], [0, 1, 1], [1, 1, 1]])
    plane = orient_plane(fit_plane_lstsq(pts), [0, 0, 5])
    np.testing.assert_allclose(plane, [0, 0, 1, -1], atol=1e-12)
    B = plane_basis(plane)
    np.testing.assert_allclose(B.T @ B, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(B[:, 2], plane[:3])
    assert np.linalg.det(B) == pytest.approx(1.0)
    with pytest.raises(ContactkitError, match="collinear"):
        fit_plane_ransac(np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)])
    with pytest.raises(ContactkitError, match="at least 3"):
        fit_plane_ransac(np.full((5, 3), np.nan))


def test_a_fit_flushes_denormals_only_while_it_runs():
    """fit and evaluate run in denormals_flushed: left on after a fit, scipy's cKDTree segfaulted on the chain above
    in the same process (the flag is per thread; this process kept it after the fit)."""
    torch = pytest.importorskip("torch")
    from contactkit.train.fit import denormals_flushed

    tiny = np.float32(1e-40)
    with denormals_flushed():
        assert float(torch.tensor(tiny) * 1.0) == 0.0  # flushed inside
    assert float(torch.tensor(tiny) * 1.0) > 0.0  # and not after
    with pytest.raises(RuntimeError, match="boom"):
        with denormals_flushed():
            raise RuntimeError("boom")
    assert float(torch.tensor(tiny) * 1.0) > 0.0
