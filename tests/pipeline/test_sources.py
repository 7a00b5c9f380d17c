"""Raw readers (contactkit.pipeline.sources) against files from the official writers."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from helpers_raw import BIAS, T0, X_WS, basic_episode, basic_meta, edit_yaml, pose_at, wrench_at, write_basic

from contactkit.errors import EpisodeError
from contactkit.pipeline.sources import McapLog, iter_video_frames, load_episode_meta, read_frame_times, read_scan
from contactkit.pipeline.sources.mcap_log import points_from_msg, pose_from_msg, stamp_ns, wrench_from_msg
from contactkit.sim.raw_writer import RawEpisodeWriter
from contactkit.sim.ros2_msgs import MSGDEFS

# -- episode.yaml -------------------------------------------------------------------------


def test_meta_defaults_filled(tmp_path):
    meta = basic_meta()
    del meta["calibration"]["cameras"]["scene"]
    ep = basic_episode(tmp_path, meta=meta)
    m = load_episode_meta(ep)
    assert m["schema_version"] == 1 and m["episode_id"] == "ep_000000" and m["kind"] == "robot"
    assert m["language"] == ""
    assert m["topics"]["wrench"] == "/ft/wrench" and m["topics"]["gripper_width"] == "/gripper/width"
    assert m["calibration"]["cameras"]["wrist"]["D"] == [0.0] * 5
    assert m["calibration"]["time_offset_ns"]["ft"] == 0
    assert m["calibration"]["time_offset_ns"]["camera_wrist"] == 0
    np.testing.assert_allclose(m["calibration"]["ft"]["bias"], BIAS)
    np.testing.assert_allclose(m["calibration"]["scanner"]["X_WS"], X_WS)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d.update(schema_version=2), "schema_version"),
        (lambda d: d.update(episode_id="other"), "does not match its directory"),
        (lambda d: d.pop("kind"), "kind is required"),
        (lambda d: d["calibration"]["scanner"].update(units="cm"), "units must be mm or m"),
        (lambda d: d["calibration"]["ft"].update(bias=[1, 2, 3]), "calibration.ft.bias"),
        (lambda d: d["calibration"]["ft"].update(X_EF=np.diag([2.0, 1, 1, 1]).tolist()), "X_EF is not a rigid"),
        (lambda d: d["calibration"]["cameras"]["wrist"].pop("X_EC"), "cameras.wrist needs X_WC"),
        (lambda d: d["calibration"]["cameras"]["scene"].pop("K"), "cameras.scene.K is required"),
        (lambda d: d["calibration"].update(time_offset_ns={"lidar": 5}), "time_offset_ns.lidar"),
        (lambda d: d.update(topics={"wrenches": "/x"}), r"topics \(stream keys\): unknown keys"),
        (lambda d: d.update(topics={"wrench": "ft"}), "topics.wrench"),
    ],
)
def test_meta_rejects(tmp_path, edit, match):
    ep = basic_episode(tmp_path)
    edit_yaml(ep, edit)
    with pytest.raises(EpisodeError, match=match):
        load_episode_meta(ep)


def test_meta_invalid_yaml_and_missing(tmp_path):
    ep = basic_episode(tmp_path)
    (ep / "episode.yaml").write_text("kind: [robot\n")
    with pytest.raises(EpisodeError, match="not valid YAML"):
        load_episode_meta(ep)
    (ep / "episode.yaml").unlink()
    with pytest.raises(EpisodeError, match="episode.yaml is missing"):
        load_episode_meta(ep)


# -- MCAP -----------------------------------------------------------------------------------


def test_mcap_round_trip_values_and_stamps(tmp_path):
    ep = basic_episode(tmp_path, n=30)
    log = McapLog(ep)
    assert log.channels() == {"/ft/wrench": "geometry_msgs/msg/WrenchStamped", "/robot/ee_pose": "geometry_msgs/msg/PoseStamped"}
    wrenches = [(stamp_ns(m.msg), wrench_from_msg(m.msg)) for m in log.iter_messages({"/ft/wrench"})]
    assert [t for t, _ in wrenches] == [T0 + k * 10_000_000 for k in range(30)]
    np.testing.assert_allclose(np.stack([w for _, w in wrenches]), np.stack([wrench_at(k) + BIAS for k in range(30)]))
    poses = [pose_from_msg(m.msg) for m in log.iter_messages({"/robot/ee_pose"})]
    np.testing.assert_allclose(poses[7][:3], pose_at(7)[:3, 3])


def test_rosbag2_split_directory_reads_in_order(tmp_path):
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta(), log_format="rosbag2", split_bytes=2_000)
    rng = np.random.default_rng(0)
    for k in range(40):
        w.wrench(T0 + k, wrench_at(k))
        w.camera_points("scene", T0 + k, rng.normal(size=(50, 3)))  # 600 B each: forces splits
    ep = w.close()
    info = yaml.safe_load((ep / "log" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    files = info["relative_file_paths"]
    assert len(files) >= 3 and not (ep / "log.mcap").exists()
    assert sum(f["message_count"] for f in info["files"]) == 80
    log = McapLog(ep)
    assert log.label == "log/" and [p.name for p in log.files] == files
    seen = [stamp_ns(m.msg) for m in log.iter_messages({"/ft/wrench"})]
    assert seen == [T0 + k for k in range(40)]
    assert {m.file for m in log.iter_messages()} == {f"log/{f}" for f in files}


def test_rosbag2_missing_split_and_no_log(tmp_path):
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta(), log_format="rosbag2", split_bytes=500)
    write_basic(w, 30)
    ep = w.close()
    (ep / "log" / "log_1.mcap").unlink()
    with pytest.raises(EpisodeError, match="lists log_1.mcap, which is missing"):
        McapLog(ep)
    ep2 = basic_episode(tmp_path / "b")
    (ep2 / "log.mcap").unlink()
    with pytest.raises(EpisodeError, match="no log.mcap"):
        McapLog(ep2)


@pytest.mark.parametrize("keep", [0.5, 0.99])
def test_truncated_mcap_is_an_episode_error(tmp_path, keep):
    ep = basic_episode(tmp_path, n=200)
    data = (ep / "log.mcap").read_bytes()
    (ep / "log.mcap").write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(EpisodeError, match="log.mcap: unreadable or truncated MCAP"):
        log = McapLog(ep)
        log.channels()
        list(log.iter_messages())


def test_pointcloud2_with_padding_and_float64(tmp_path):
    """A cloud written straight with mcap_ros2 (not our writer): padded points and rows, float64 x."""
    from mcap_ros2.writer import Writer

    h, w = 3, 4
    pts = np.arange(h * w * 3, dtype=np.float64).reshape(h, w, 3)
    point_step, row_step = 32, 32 * w + 8
    buf = bytearray(row_step * h)
    for r in range(h):
        for c in range(w):
            o = r * row_step + c * point_step
            buf[o : o + 8] = np.float64(pts[r, c, 0]).tobytes()
            buf[o + 8 : o + 12] = np.float32(pts[r, c, 1]).tobytes()
            buf[o + 12 : o + 16] = np.float32(pts[r, c, 2]).tobytes()
    path = tmp_path / "log.mcap"
    with open(path, "wb") as f:
        wr = Writer(f)
        schema = wr.register_msgdef("sensor_msgs/msg/PointCloud2", MSGDEFS["sensor_msgs/msg/PointCloud2"])
        msg = {
            "header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "c"},
            "height": h, "width": w,
            "fields": [{"name": "x", "offset": 0, "datatype": 8, "count": 1},
                       {"name": "y", "offset": 8, "datatype": 7, "count": 1},
                       {"name": "z", "offset": 12, "datatype": 7, "count": 1}],
            "is_bigendian": False, "point_step": point_step, "row_step": row_step,
            "data": bytes(buf), "is_dense": True,
        }
        wr.write_message("/camera/x/points", schema, msg, log_time=5)
        wr.finish()
    (m,) = list(McapLog(tmp_path).iter_messages())
    assert stamp_ns(m.msg) == 1_000_000_002
    np.testing.assert_allclose(points_from_msg(m.msg), pts.reshape(-1, 3))


# -- PLY -------------------------------------------------------------------------------------


@pytest.mark.parametrize("binary", [True, False])
def test_ply_mm_to_metres_with_nan_drop(tmp_path, binary):
    rng = np.random.default_rng(1)
    p_S = rng.uniform(-0.2, 0.2, (30, 40, 3)) + [0, 0, 1.0]
    nan = rng.random((30, 40)) < 0.05
    p_S[nan] = np.nan
    colors = rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta())
    path = w.scan(T0, p_S, colors=colors, binary=binary)
    w.close()
    raw = path.read_bytes()
    assert (b"binary_little_endian" in raw) == binary and (b"format ascii" in raw) == (not binary)
    scan = read_scan(path, "mm")
    assert scan.dropped == int(nan.sum()) and scan.total == 1200
    np.testing.assert_allclose(scan.points, p_S[~nan], atol=2e-6)  # float32 mm on disk
    np.testing.assert_array_equal(scan.colors, colors[~nan])
    assert scan.normals is None


def test_ply_bad_files(tmp_path):
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta())
    p = w.scan(T0, np.random.default_rng(0).uniform(0, 0.5, (500, 3)))
    all_nan = w.scan(T0 + 1, np.full((10, 3), np.nan))
    w.close()
    with pytest.raises(EpisodeError, match="empty after dropping 10"):
        read_scan(all_nan, "mm")
    with pytest.raises(EpisodeError, match="bounding-box diagonal .* outside"):
        read_scan(p, "m")  # mm values read as metres: ~700 m across
    with pytest.raises(EpisodeError, match="units 'cm' are not mm or m"):
        read_scan(p, "cm")
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(EpisodeError, match="unreadable or truncated PLY"):
        read_scan(p, "mm")
    p.write_bytes(b"this is not a ply file\n")
    with pytest.raises(EpisodeError, match="unreadable or truncated PLY"):
        read_scan(p, "mm")


# -- GelSight ------------------------------------------------------------------------------------


def test_gelsight_video_and_csv(tmp_path):
    frames = np.zeros((12, 48, 64, 3), dtype=np.uint8)
    for i in range(12):
        frames[i, :, :, 0] = 20 * i  # red ramp over time
        frames[i, 10:20, 5 * i : 5 * i + 10] = 255
    t = T0 + np.arange(12, dtype=np.int64) * 40_000_000
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta())
    w.gelsight_video("left", frames, t)
    ep = w.close()
    np.testing.assert_array_equal(read_frame_times(ep / "gelsight" / "left.csv"), t)
    decoded = np.stack(list(iter_video_frames(ep / "gelsight" / "left.mp4")))
    assert decoded.shape == frames.shape
    # lossy codec: close on average, and the red ramp survives in order
    assert np.abs(decoded.astype(float) - frames).mean() < 6
    assert np.all(np.diff(decoded[:, 30:, 40:, 0].mean(axis=(1, 2))) > 10)


def test_gelsight_truncated_and_bad_csv(tmp_path):
    frames = np.random.default_rng(0).integers(0, 255, (20, 48, 64, 3), dtype=np.uint8)
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta())
    w.gelsight_video("left", frames, T0 + np.arange(20))
    ep = w.close()
    video = ep / "gelsight" / "left.mp4"
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 2])
    with pytest.raises(EpisodeError, match="left.mp4"):
        list(iter_video_frames(video))
    csv_path = ep / "gelsight" / "left.csv"
    csv_path.write_text("frame,t_ns\n0,5\n2,6\n")
    with pytest.raises(EpisodeError, match="row 3 has frame 2, expected 1"):
        read_frame_times(csv_path)
    csv_path.write_text("idx,time\n0,5\n")
    with pytest.raises(EpisodeError, match="header must be"):
        read_frame_times(csv_path)

