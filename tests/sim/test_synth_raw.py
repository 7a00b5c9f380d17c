"""synth_raw: episodes in the raw contract, with the promised rates, units and determinism."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest
from plyfile import PlyData

from contactkit.geometry.transforms import is_rigid_transform
from contactkit.pipeline.sources import McapLog, load_episode_meta, read_frame_times
from contactkit.sim.synth_raw import GELSIGHT_SIZE, synth_raw


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    return synth_raw(root, episodes=2, seed=11, duration_s=1.0)


def test_layout_and_meta(two):
    assert [p.name for p in two] == ["ep_000000", "ep_000001"]
    for ep in two:
        meta = load_episode_meta(ep)  # validates against the contract
        cal = meta["calibration"]
        assert meta["kind"] == "robot" and cal["scanner"]["units"] == "mm"
        assert not np.allclose(cal["scanner"]["X_WS"], np.eye(4)) and is_rigid_transform(np.array(cal["scanner"]["X_WS"]))
        assert not np.allclose(cal["ft"]["X_EF"], np.eye(4))
        assert np.abs(cal["ft"]["bias"]).max() > 0.01
        assert cal["cameras"]["wrist"]["parent"] == "E" and "X_WC" in cal["cameras"]["scene"]
        assert {"scans", "gelsight", "truth"} <= {p.name for p in ep.iterdir()}
        assert json.loads((ep / "truth" / "meta.json").read_text())["rates_hz"]["ft"] == 500


def test_rates_and_topics(two):
    log = McapLog(two[0])
    counts = Counter(m.topic for m in log.iter_messages())
    assert counts["/ft/wrench"] == 501
    assert counts["/robot/ee_pose"] == counts["/robot/ee_command"] == counts["/robot/joint_states"] == 100
    assert counts["/camera/scene/points"] == counts["/camera/wrist/points"] == 10
    assert counts["/camera/scene/image"] == counts["/camera/wrist/image/compressed"] == 10
    assert counts["/camera/scene/depth"] == 10 and counts["/gripper/grasped"] == 10
    # log is interleaved in time, as a recorder writes it
    times = [m.log_time_ns for m in log.iter_messages()]
    assert times == sorted(times)


def test_scans_in_mm_with_nan(two):
    plys = sorted((two[0] / "scans").glob("*.ply"))
    assert len(plys) == 1
    v = PlyData.read(str(plys[0]))["vertex"].data
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1)
    nan = ~np.all(np.isfinite(xyz), axis=1)
    assert len(xyz) == 4800 and 0.03 < nan.mean() < 0.07
    # millimetres: the scanner is ~1 m away
    assert 800 < np.abs(xyz[~nan, 2]).mean() < 1300
    assert {"nx", "red"} <= set(v.dtype.names)


def test_gelsight_video_rate_and_size(two):
    import cv2

    t = read_frame_times(two[0] / "gelsight" / "left.csv")
    assert len(t) == 25 and np.all(np.diff(t) == 40_000_000)
    cap = cv2.VideoCapture(str(two[0] / "gelsight" / "left.mp4"))
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == GELSIGHT_SIZE
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 25
    cap.release()


def test_deterministic_given_seed(two, tmp_path):
    again = synth_raw(tmp_path / "a", episodes=2, seed=11, duration_s=1.0)
    other = synth_raw(tmp_path / "b", episodes=1, seed=12, duration_s=1.0)
    for name in ("log.mcap", "episode.yaml", "gelsight/left.csv", "truth/wrench.npz"):
        assert (again[1] / name).read_bytes() == (two[1] / name).read_bytes(), name
    for a, b in zip(sorted((again[0] / "scans").iterdir()), sorted((two[0] / "scans").iterdir())):
        assert a.read_bytes() == b.read_bytes()
    assert (other[0] / "log.mcap").read_bytes() != (two[0] / "log.mcap").read_bytes()
    # episodes of one run differ from each other too
    assert (two[0] / "log.mcap").read_bytes() != (two[1] / "log.mcap").read_bytes()


def test_switches(tmp_path):
    (ep,) = synth_raw(tmp_path, episodes=1, seed=0, duration_s=0.5, gelsight=False, cameras=False)
    assert not (ep / "gelsight").exists()
    assert not any(t.startswith("/camera") for t in McapLog(ep).channels())
    assert load_episode_meta(ep)["calibration"]["cameras"] == {}
