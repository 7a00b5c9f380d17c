"""The built-in ``ft_pose`` kind: build from a zarr episode group, stage, pack, load."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from contactkit.datasets.kinds import get_kind
from contactkit.datasets.loader import ShardDataset
from contactkit.datasets.shards import pack_shards, stage_episode_samples
from contactkit.errors import EpisodeError
from contactkit.pipeline.samples.ft_pose import build_ft_pose

T0 = 1_700_000_000_000_000_000  # epoch ns: checks that interpolation keeps ns precision


def pose_at(t_ns):
    """Rotation about z at 0.5 rad/s and a translation linear in time (exact under slerp + lerp)."""
    s = (np.asarray(t_ns) - T0) / 1e9
    X = np.zeros(s.shape + (4, 4))
    c, si = np.cos(0.5 * s), np.sin(0.5 * s)
    X[..., 0, 0], X[..., 0, 1], X[..., 1, 0], X[..., 1, 1] = c, -si, si, c
    X[..., 2, 2] = X[..., 3, 3] = 1.0
    X[..., 0, 3], X[..., 1, 3], X[..., 2, 3] = 0.1 * s, -0.2 * s, 0.3
    return X


def wrench_at(t_ns):
    s = (np.asarray(t_ns) - T0) / 1e9
    return np.stack([s, 2 * s, -s, 0.1 * s, 0 * s, 5 + s], axis=-1)


def write_episode(path, commands=True, wrench=True):
    g = zarr.open_group(path, mode="w")
    t_pose = T0 + np.arange(0, 2_000_000_000, 10_000_000, dtype=np.int64)  # 100 Hz, 2 s
    streams = {"ee_pose": (t_pose, pose_at(t_pose))}
    if wrench:
        t_w = T0 + 5_000_000 + np.arange(0, 1_900_000_000, 1_000_000, dtype=np.int64)  # 1 kHz, inside
        streams["wrench"] = (t_w, wrench_at(t_w))
    if commands:
        t_c = T0 + np.array([0, 7_000_000, 333_333_333, 1_000_000_001, 1_950_000_000], dtype=np.int64)
        streams["ee_command"] = (t_c, pose_at(t_c))
    for name, (t, data) in streams.items():
        s = g.create_group(name)
        s.create_array("t", data=t)
        s.create_array("data", data=data)
    return g


def test_one_sample_per_command_inside_the_streams(tmp_path):

    g = write_episode(tmp_path / "ep.zarr")
    samples = list(build_ft_pose(g, None, {}))
    # Commands at 0 and 1.95 s lie outside the wrench span [5 ms, 1.904 s]: skipped.
    want_t = T0 + np.array([7_000_000, 333_333_333, 1_000_000_001], dtype=np.int64)
    assert [int(s["t_ns"]) for s in samples] == want_t.tolist()
    for s, t in zip(samples, want_t):
        np.testing.assert_allclose(s["X_WE"], pose_at(t), atol=1e-12)
        np.testing.assert_allclose(s["wrench"], wrench_at(t).astype(np.float32), rtol=1e-6, atol=1e-6)
        assert s["X_WE"].dtype == np.float64 and s["wrench"].dtype == np.float32 and s["t_ns"].dtype == np.int64


def test_strided_poses_without_commands(tmp_path):

    g = write_episode(tmp_path / "ep.zarr", commands=False)
    samples = list(build_ft_pose(g, None, {"pose_stride": 10}))
    t = [int(s["t_ns"]) - T0 for s in samples]
    # Every 10th pose stamp (100 ms), minus those outside the wrench span.
    assert t == list(range(100_000_000, 1_900_000_001, 100_000_000))
    np.testing.assert_allclose(samples[3]["X_WE"], pose_at(T0 + t[3]), atol=1e-12)


def test_missing_wrench_is_an_episode_error(tmp_path):
    g = write_episode(tmp_path / "ep.zarr", wrench=False)
    with pytest.raises(EpisodeError, match="'wrench' is missing"):
        list(build_ft_pose(g, None, {}))


def test_end_to_end_build_stage_pack_load(tmp_path):
    kind = get_kind("ft_pose")
    staged = []
    for e in range(3):
        g = write_episode(tmp_path / f"ep{e}.zarr")
        staged.append(tmp_path / "st" / f"ep{e}")
        n = stage_episode_samples(kind, f"ep{e}", f"ep{e}", build_ft_pose(g, None, {}), staged[-1])
        assert n == 3
    pack_shards(kind, staged, tmp_path / "out", split_cfg={"fractions": {"train": 1.0}})
    loaded = list(ShardDataset(tmp_path / "out", "train"))
    assert [s["__key__"] for s in loaded] == [f"ep{e}__{k:06d}" for e in range(3) for k in range(3)]
    np.testing.assert_allclose(loaded[4]["X_WE"], pose_at(T0 + 333_333_333), atol=1e-12)
    assert loaded[0]["t_ns"].shape == () and loaded[0]["wrench"].shape == (6,)
