"""Annotation geometry (thesis 7.3.1.2, Eqs. 7.6-7.7) against independent computations."""

from __future__ import annotations

import numpy as np
import pytest

from contactkit.errors import ContactkitError, EpisodeError
from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose
from contactkit.pipeline.annotate import (
    AnnotateConfig,
    CameraModel,
    SensorCalibration,
    annotate_view,
    grid_pixel_centres,
    project_points,
    scale_for,
    shear_segments_W,
)
from contactkit.sim.gelsight import scene_calibration

META = {"calibration": scene_calibration((320, 240))}
# The gripper pointing down over the table, slightly turned, as in the generated scenes.
X_WE = make_pose(axis_angle_to_matrix([np.pi, 0.0, 0.0]) @ axis_angle_to_matrix([0.0, 0.0, 0.2]), [0.5, 0.03, 0.16])


def pinhole(K, D, X_WC, p_W):
    """Independent projection: world -> camera by hand, Brown-Conrady distortion by hand."""
    R, t = X_WC[:3, :3], X_WC[:3, 3]
    p_C = (p_W - t) @ R
    x, y = p_C[:, 0] / p_C[:, 2], p_C[:, 1] / p_C[:, 2]
    k1, k2, p1, p2, k3 = (list(D) + [0.0] * 5)[:5]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)


@pytest.mark.parametrize("name", ["scene", "wrist"])
def test_projection_matches_an_independent_pinhole(name):
    """Done-when: projection within 0.5 px of a hand-written pinhole, fixed (distorted) and wrist camera."""
    cam = CameraModel.from_meta(META, name)
    assert (cam.X_WC is not None) == (name == "scene")
    rng = np.random.default_rng(1)
    sensor = SensorCalibration.from_meta(META, "left")
    shear = rng.normal(0, 3, size=(13, 18, 2))
    p0, p1, _ = shear_segments_W(sensor, shear, X_WE, 0.04, scale_for(3.0, AnnotateConfig()), None)
    X_WC = cam.X_WC_at(X_WE)
    if name == "wrist":
        np.testing.assert_allclose(X_WC, X_WE @ cam.X_EC)
    for p in (p0, p1):
        uv, front = project_points(cam, X_WC, p)
        assert front.all()
        ref = pinhole(cam.K, cam.D, X_WC, p)
        assert np.abs(uv - ref).max() < 0.5
        # and the sensor is actually in view, so the check means something
        inside = (ref[:, 0] > 0) & (ref[:, 0] < cam.width) & (ref[:, 1] > 0) & (ref[:, 1] < cam.height)
        assert inside.mean() > 0.9


def test_grid_on_the_gel_and_arrow_scale():
    cfg = AnnotateConfig()
    p95 = 2.5
    alpha = scale_for(p95, cfg)
    for side in ("left", "right"):
        s = SensorCalibration.from_meta(META, side)
        width = 0.05
        X_WG = X_WE @ s.X_EG(width)
        shear = np.zeros((13, 18, 2))
        shear[6, 9] = [p95, 0.0]  # the p95 shear, along image u
        shear[0, 0] = [0.0, 10 * p95]  # a spurious one, clipped at 2 x p95
        p0, p1, mag = shear_segments_W(s, shear, X_WE, width, alpha, cfg.clip_factor * p95)
        # start points lie on the gel plane (z_G = 0), inside the gel
        p_G = (p0 - X_WG[:3, 3]) @ X_WG[:3, :3]
        np.testing.assert_allclose(p_G[:, 2], 0.0, atol=1e-12)
        assert np.abs(p_G[:, 0]).max() < s.gel_size_m[0] / 2 and np.abs(p_G[:, 1]).max() < s.gel_size_m[1] / 2
        lengths = np.linalg.norm(p1 - p0, axis=1).reshape(13, 18)
        assert lengths[6, 9] == pytest.approx(cfg.arrow_length_m)
        assert lengths[0, 0] == pytest.approx(cfg.clip_factor * cfg.arrow_length_m)
        assert mag.reshape(13, 18)[0, 0] == pytest.approx(2 * p95)
        # image u is x_E on the left sensor and -x_E on the right (mirrored); v is +z_E on both
        d_E = X_WE[:3, :3].T @ (p1 - p0).reshape(13, 18, 3)[6, 9]
        np.testing.assert_allclose(d_E / np.linalg.norm(d_E), [1 if side == "left" else -1, 0, 0], atol=1e-9)
    # the fingers sit width apart along y_E
    gl = SensorCalibration.from_meta(META, "left").X_EG(0.05)
    gr = SensorCalibration.from_meta(META, "right").X_EG(0.05)
    assert np.linalg.norm(gl[:3, 3] - gr[:3, 3]) == pytest.approx(0.05)


def test_cell_centres_follow_the_pooling_edges():
    c = grid_pixel_centres((320, 240), (13, 18))
    assert c.shape == (13, 18, 2)
    edges = np.round(np.linspace(0, 320, 19)).astype(int)
    np.testing.assert_allclose(c[0, :, 0], (edges[:-1] + edges[1:] - 1) / 2)


def test_annotate_view_draws_where_the_sensor_projects():
    cam = CameraModel.from_meta(META, "scene")
    sensors = {s: SensorCalibration.from_meta(META, s) for s in ("left", "right")}
    img = np.full((240, 320, 3), 128, np.uint8)
    shear = {s: np.tile([2.0, 1.0], (13, 18, 1)) for s in sensors}
    out = annotate_view(img, cam, X_WE, 0.04, shear, sensors, p95_px=2.0)
    assert (img == 128).all()  # the input is not modified
    changed = np.any(out != 128, axis=2)
    assert changed.sum() > 20
    p0, _, _ = shear_segments_W(sensors["left"], shear["left"], X_WE, 0.04, 1e-3, None)
    u, v = pinhole(cam.K, cam.D, cam.X_WC, p0).mean(axis=0)
    ys, xs = np.nonzero(changed)
    assert np.min(np.hypot(xs - u, ys - v)) < 3.0
    with pytest.raises(EpisodeError):
        annotate_view(img[:100], cam, X_WE, 0.04, shear, sensors, p95_px=2.0)
    with pytest.raises(ContactkitError):
        scale_for(0.0, AnnotateConfig())


def test_missing_sensor_calibration_is_an_episode_error():
    meta = {"calibration": {"gelsight": {"left": {"X_EG": np.eye(4).tolist()}}}}
    with pytest.raises(EpisodeError, match="axis_E"):
        SensorCalibration.from_meta(meta, "left")
    with pytest.raises(EpisodeError, match="missing"):
        SensorCalibration.from_meta(meta, "right")
