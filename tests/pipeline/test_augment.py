"""Occlusion augmentation (thesis 3.4.4): ellipsoids hide what lies behind them.

The reference is an analytic ray test: a cloud point is occluded when the
segment from the viewpoint to it crosses an ellipsoid. HPR is approximate
near silhouettes, so the checks use a margin: points behind a slightly
*shrunk* ellipsoid must go, points clear of a slightly *grown* one must stay.
"""

from __future__ import annotations

import numpy as np
import pytest

from contactkit.errors import ContactkitError
from contactkit.pipeline.augment import (
    Ellipsoid,
    OcclusionConfig,
    apply_occluders,
    augment_cloud,
    ellipsoid_surface_points,
    occlude,
    sample_ellipsoids,
)

VIEW = np.array([0.05, -0.02, 0.8])


def _table_and_box(rng: np.random.Generator) -> np.ndarray:
    """A noisy 0.3 m table at 2 mm spacing with a 6 cm box on it, z up, metres."""
    g = np.arange(-0.15, 0.15, 0.002)
    X, Y = np.meshgrid(g, g, indexing="ij")
    table = np.stack([X.ravel(), Y.ravel(), rng.normal(0, 4e-4, X.size)], axis=1)
    on_box = (np.abs(table[:, 0] - 0.05) < 0.03) & (np.abs(table[:, 1]) < 0.03)
    table[on_box, 2] += 0.06
    return table


def _occluded(points: np.ndarray, ell: Ellipsoid, view: np.ndarray, grow: float) -> np.ndarray:
    """(N,) bool: the segment view -> point crosses the ellipsoid with radii + grow."""
    inv = 1.0 / (ell.radii + grow)
    o = ((view - ell.center) @ ell.R) * inv
    d = ((points - view) @ ell.R) * inv
    a = np.sum(d * d, axis=1)
    b = 2 * d @ o
    c = o @ o - 1.0
    disc = b * b - 4 * a * c
    hit = disc >= 0
    sq = np.sqrt(np.where(hit, disc, 0.0))
    t0 = (-b - sq) / (2 * a)
    return hit & (t0 > 0) & (t0 < 1)


@pytest.mark.parametrize("visibility", ["hpr", "exact"])
def test_points_behind_an_ellipsoid_are_removed_and_the_rest_stay(visibility):
    rng = np.random.default_rng(0)
    pts = _table_and_box(rng)
    R = np.array([[np.cos(0.6), -np.sin(0.6), 0], [np.sin(0.6), np.cos(0.6), 0], [0, 0, 1]])
    ell = Ellipsoid(center=np.array([0.0, 0.0, 0.25]), R=R, radii=np.array([0.04, 0.02, 0.03]))
    res = apply_occluders(pts, [ell], VIEW, rng, visibility=visibility)

    behind = _occluded(pts, ell, VIEW, grow=-0.002)
    clear = ~_occluded(pts, ell, VIEW, grow=+0.003)
    assert behind.sum() > 500  # the test scene really has a shadow
    assert not res.kept[behind].any(), "a point behind the ellipsoid survived"
    assert res.kept[clear].mean() > 0.995, "points in plain view were removed"
    # Inserted points are the camera-facing side of the ellipsoid only.
    ins = res.points[len(res.points) - res.n_inserted:]
    assert res.n_inserted > 100
    normal_out = ((ins - ell.center) @ R) / ell.radii**2 @ R.T
    assert np.all(np.sum(normal_out * (VIEW - ins), axis=1) > 0)
    np.testing.assert_allclose(np.linalg.norm(((ins - ell.center) @ R) / ell.radii, axis=1), 1.0, atol=1e-9)
    assert np.all(np.isfinite(res.points))
    np.testing.assert_array_equal(res.points[: res.kept.sum()], pts[res.kept])


@pytest.mark.parametrize("visibility", ["hpr", "exact"])
def test_random_occluders_agree_with_the_ray_test(visibility):
    rng = np.random.default_rng(1)
    pts = _table_and_box(rng)
    cfg = OcclusionConfig(n_ellipsoids=(3, 3))
    ells = sample_ellipsoids(pts, rng, VIEW, cfg)
    assert len(ells) == 3
    res = apply_occluders(pts, ells, VIEW, rng, visibility=visibility)
    behind = np.any([_occluded(pts, e, VIEW, -0.002) for e in ells], axis=0)
    clear = ~np.any([_occluded(pts, e, VIEW, 0.003) for e in ells], axis=0)
    assert behind.any()
    assert res.kept[behind].mean() < 0.01
    assert res.kept[clear].mean() > 0.99
    for e in ells:  # each sits between the camera and the cloud, within its radii range
        assert np.all((e.radii >= cfg.radii[0]) & (e.radii <= cfg.radii[1]))
        assert np.linalg.norm(VIEW - e.center) < np.max(np.linalg.norm(VIEW - pts, axis=1))


def test_occlude_is_deterministic_and_finite():
    rng_pts = np.random.default_rng(2)
    pts = _table_and_box(rng_pts).astype(np.float32)
    a = occlude(pts, np.random.default_rng(5), viewpoint=VIEW)
    b = occlude(pts, np.random.default_rng(5), viewpoint=VIEW)
    c = occlude(pts, np.random.default_rng(6), viewpoint=VIEW)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    assert a.dtype == np.float32 and a.ndim == 2 and a.shape[1] == 3
    assert np.all(np.isfinite(a))


def test_without_occluders_nothing_is_removed_even_on_a_noisy_cloud():
    # HPR alone calls some noisy points hidden; with no ellipsoid in the way
    # none of them may be dropped.
    rng = np.random.default_rng(3)
    pts = _table_and_box(rng)
    far = Ellipsoid(center=np.array([1.0, 1.0, 1.5]), R=np.eye(3), radii=np.array([0.01, 0.01, 0.01]))
    res = apply_occluders(pts, [far], VIEW, rng, hpr_radius_factor=100.0)
    assert res.kept.all()


def test_surface_points_are_uniform_by_area():
    rng = np.random.default_rng(4)
    ell = Ellipsoid(center=np.zeros(3), R=np.eye(3), radii=np.array([0.08, 0.01, 0.01]))
    pts = ellipsoid_surface_points(ell, spacing=0.001, rng=rng)
    # A needle-like spheroid: its tips (|x| > 7/8 a) hold 5.6 % of the area
    # (numerical integral below); uniform directions would put 12.5 % there.
    x = np.linspace(-0.08, 0.08, 200001)
    y = 0.01 * np.sqrt(np.clip(1 - (x / 0.08) ** 2, 0, None))
    dA = y * np.sqrt(1 + np.gradient(y, x) ** 2)
    true_fraction = dA[np.abs(x) > 0.07].sum() / dA.sum()
    assert np.mean(np.abs(pts[:, 0]) > 0.07) == pytest.approx(true_fraction, abs=0.005)
    assert len(pts) == pytest.approx(ell.area() / 0.001**2, rel=0.01)


def test_augment_cloud_probability_and_config():
    pts = _table_and_box(np.random.default_rng(5))
    never = OcclusionConfig(probability=0.0)
    assert augment_cloud(pts, np.random.default_rng(0), VIEW, never) is not None
    np.testing.assert_array_equal(augment_cloud(pts, np.random.default_rng(0), VIEW, never), pts)
    cfg = OcclusionConfig.from_dict({"n_ellipsoids": [2, 2], "radii": [0.02, 0.03]})
    assert cfg.n_ellipsoids == (2, 2)
    out = augment_cloud(pts, np.random.default_rng(0), VIEW, cfg)
    assert not np.array_equal(out, pts)
    with pytest.raises(ContactkitError, match="unknown key"):
        OcclusionConfig.from_dict({"radius": 1})
    with pytest.raises(ContactkitError, match="radii"):
        OcclusionConfig(radii=(0.05, 0.01))


def test_bad_inputs_raise_contactkit_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ContactkitError, match="non-empty"):
        occlude(np.zeros((0, 3)), rng, viewpoint=VIEW)
    with pytest.raises(ContactkitError, match="viewpoint"):
        occlude(np.zeros((10, 3)), rng, viewpoint=[0, 0])
    with pytest.raises(ContactkitError, match="finite"):
        occlude(np.full((10, 3), np.nan), rng, viewpoint=VIEW)
