"""Sync: resampling functions against hand-computed values, and sync_episode on a real ingest."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from helpers_raw import T0, basic_meta, pose_at, wrench_at

from contactkit.errors import EpisodeError
from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose, matrix_to_axis_angle
from contactkit.pipeline.ingest import ingest_episode
from contactkit.pipeline.sync import nearest_index, resample_linear, resample_poses, sync_episode
from contactkit.sim.raw_writer import RawEpisodeWriter


def test_resample_linear_hand_values():
    t_src = T0 + np.array([0, 10, 30], dtype=np.int64)
    x = np.array([[0.0, 1.0], [10.0, 1.0], [30.0, -1.0]])
    t_ref = T0 + np.array([-5, 0, 5, 10, 20, 30, 99], dtype=np.int64)
    out = resample_linear(t_src, x, t_ref)
    np.testing.assert_allclose(out[:, 0], [0, 0, 5, 10, 20, 30, 30])  # clamped at the ends
    np.testing.assert_allclose(out[:, 1], [1, 1, 1, 1, 0, -1, -1])
    # ns precision survives a 1.7e18 epoch: one ns of a 3 ns step is a third
    out = resample_linear(T0 + np.array([0, 3]), np.array([0.0, 3.0]), T0 + np.array([1]))
    assert out[0] == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="strictly increasing"):
        resample_linear(np.array([0, 0]), np.zeros(2), np.array([0]))


def test_nearest_index_with_tolerance():
    t_src = np.array([100, 200, 300], dtype=np.int64)
    t_ref = np.array([0, 90, 149, 150, 151, 260, 300, 311, 400], dtype=np.int64)
    idx = nearest_index(t_src, t_ref, tol_ns=10)
    np.testing.assert_array_equal(idx, [-1, 0, -1, -1, -1, -1, 2, -1, -1])
    idx = nearest_index(t_src, t_ref, tol_ns=60)
    # 150 is a tie between 100 and 200: the earlier sample wins
    np.testing.assert_array_equal(idx, [-1, 0, 0, 0, 1, 2, 2, 2, -1])
    np.testing.assert_array_equal(nearest_index(np.array([], np.int64), t_ref, 5), np.full(9, -1))


def test_resample_poses_slerp_midpoint():
    X0 = make_pose(None, [0.0, 0.0, 0.0])
    X1 = make_pose(axis_angle_to_matrix([0.0, 0.0, np.pi / 2]), [1.0, 2.0, 0.0])
    out = resample_poses(np.array([0, 100]), np.stack([X0, X1]), np.array([25, 50]))
    np.testing.assert_allclose(out[:, :3, 3], [[0.25, 0.5, 0], [0.5, 1.0, 0]])
    np.testing.assert_allclose(matrix_to_axis_angle(out[:, :3, :3]), [[0, 0, np.pi / 8], [0, 0, np.pi / 4]], atol=1e-12)


@pytest.fixture()
def store(tmp_path):
    """An ingested episode: wrench at 1 kHz-ish, poses at 100 Hz, a wrist cloud at 10 Hz, grasped."""
    w = RawEpisodeWriter(tmp_path / "raw", "ep_000000", basic_meta())
    for k in range(50):
        w.wrench(T0 + k * 2_000_000, wrench_at(k) + np.asarray(basic_meta()["calibration"]["ft"]["bias"]))
    for k in range(11):
        w.ee_pose(T0 + k * 10_000_000, pose_at(k))
    for k in range(3):
        w.camera_points("scene", T0 + k * 40_000_000, np.full((5, 3), float(k)))
        w.grasped(T0 + k * 40_000_000, k == 1)
    ep = w.close()
    ingest_episode(ep, tmp_path / "episodes.zarr" / "ep_000000", {})
    return tmp_path / "episodes.zarr" / "ep_000000"


def test_sync_episode_onto_pose_clock(store, tmp_path):
    summary = sync_episode(store, tmp_path / "sync", "ee_pose", ["wrench", "ee_pose", "camera_scene_points", "grasped"], 5_000_000)
    g = zarr.open_group(tmp_path / "sync", mode="r")
    t_ref = T0 + np.arange(11) * 10_000_000
    assert summary["samples"] == 11 and g.attrs["reference"] == "ee_pose"
    for name in ("wrench", "ee_pose", "camera_scene_points", "grasped"):
        np.testing.assert_array_equal(g[f"{name}/t"][:], t_ref)

    # wrench (2 ms steps up to 98 ms): pose stamps 0..90 ms land on samples k = 5 j;
    # 100 ms is past the end but 2 ms from the last sample: valid, clamped.
    w = g["wrench/data"][:]
    np.testing.assert_allclose(w[:10], np.stack([wrench_at(5 * j) for j in range(10)]), atol=1e-12)
    assert g["wrench/valid"][:].all()
    np.testing.assert_allclose(w[10], wrench_at(49), atol=1e-12)
    assert g["wrench"].attrs["method"] == "linear" and g["wrench"].attrs["frame"] == "F"

    np.testing.assert_allclose(g["ee_pose/data"][:], np.stack([pose_at(k) for k in range(11)]), atol=1e-12)

    # cloud at 0, 40, 80 ms: within 5 ms only at pose stamps 0, 40, 80
    idx = g["camera_scene_points/index"][:]
    np.testing.assert_array_equal(idx, [0, -1, -1, -1, 1, -1, -1, -1, 2, -1, -1])
    np.testing.assert_array_equal(g["camera_scene_points/valid"][:], idx >= 0)
    assert "data" not in g["camera_scene_points"].array_keys()  # bulky: index only
    np.testing.assert_array_equal(g["grasped/data"][:], [False] * 4 + [True] + [False] * 6)
    assert summary["streams"]["camera_scene_points"] == {"method": "nearest", "valid": 3}


def test_sync_interpolates_between_samples(store, tmp_path):
    # onto the 2 ms wrench clock: wrench sample 1 (2 ms) is 1/5 of the way from pose 0 to pose 1
    sync_episode(store, tmp_path / "s", "wrench", ["ee_pose"], 3_000_000)
    g = zarr.open_group(tmp_path / "s", mode="r")
    X = g["ee_pose/data"][:]
    p0, p1 = pose_at(0)[:3, 3], pose_at(1)[:3, 3]
    np.testing.assert_allclose(X[1, :3, 3], 0.8 * p0 + 0.2 * p1, atol=1e-12)
    # rotation: a fifth of the relative rotation, by slerp
    R_rel = pose_at(0)[:3, :3].T @ pose_at(1)[:3, :3]
    expect = pose_at(0)[:3, :3] @ axis_angle_to_matrix(0.2 * matrix_to_axis_angle(R_rel))
    np.testing.assert_allclose(X[1, :3, :3], expect, atol=1e-12)
    # stamps 4 and 6 ms are 4 ms from the nearest pose: beyond the 3 ms tolerance
    np.testing.assert_array_equal(g["ee_pose/valid"][:6], [True, True, False, False, True, True])


def test_sync_errors(store, tmp_path):
    with pytest.raises(EpisodeError, match="reference stream 'scans'"):
        sync_episode(store, tmp_path / "a", "scans", ["wrench"], 1)
    with pytest.raises(EpisodeError, match=r"streams \['gelsight_left'\] are not in the episode"):
        sync_episode(store, tmp_path / "b", "ee_pose", ["gelsight_left"], 1)
