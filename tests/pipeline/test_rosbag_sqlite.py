"""rosbag2 with sqlite3 storage (ROS 2 Humble's default) ingests like the MCAP path.

One set of messages is written twice with rosbags' own rosbag2 writer, once
per storage plugin (mcap, sqlite3), CDR-encoded by rosbags' typestore; both
episodes go through the real CLI and must give the same episode store. The
hostile-input checks of the MCAP path hold for ``.db3`` files too.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
import zarr
from helpers_raw import BIAS, T0, basic_meta, pose_at, wrench_at

from contactkit.errors import EpisodeError
from contactkit.geometry.transforms import matrix_to_quat
from contactkit.pipeline.ingest import ingest_episode
from contactkit.pipeline.sources import McapLog
from contactkit.sim.raw_writer import to_plain

N = 12  # wrench / pose samples, 10 ms apart
DT = 10_000_000
H, W = 6, 8  # image size


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _messages(ts, cloud_height: int | None = None) -> list[tuple[str, str, int, object]]:
    """(topic, type, log time, message) of every stream an episode can hold, in time order.

    cloud_height: a lying ``height`` for the scene clouds (their data stays 2 x 3 points).
    """
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Vector3, Point, Quaternion = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]

    def header(t: int, frame: str):
        return Header(stamp=Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000), frame_id=frame)

    def pose(t: int, X):
        q, p = matrix_to_quat(X[:3, :3]), X[:3, 3]
        return T["geometry_msgs/msg/PoseStamped"](
            header=header(t, "W"),
            pose=T["geometry_msgs/msg/Pose"](position=Point(x=p[0], y=p[1], z=p[2]),
                                             orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))

    def cloud(t: int, pts: np.ndarray, frame: str, height: int | None = None):
        h, w = pts.shape[:2]
        fields = [T["sensor_msgs/msg/PointField"](name=c, offset=4 * i, datatype=7, count=1) for i, c in enumerate("xyz")]
        return T["sensor_msgs/msg/PointCloud2"](
            header=header(t, frame), height=height or h, width=w, fields=fields, is_bigendian=False,
            point_step=12, row_step=12 * w, data=np.frombuffer(pts.astype("<f4").tobytes(), np.uint8),
            is_dense=False)

    def image(t: int, arr: np.ndarray, encoding: str, frame: str):
        h, w = arr.shape[:2]
        return T["sensor_msgs/msg/Image"](header=header(t, frame), height=h, width=w, encoding=encoding,
                                          is_bigendian=0, step=arr.nbytes // h,
                                          data=np.frombuffer(np.ascontiguousarray(arr).tobytes(), np.uint8))

    import cv2

    rng = np.random.default_rng(7)
    out = []
    for k in range(N):
        t = T0 + k * DT
        w = wrench_at(k) + BIAS
        out.append(("/ft/wrench", "geometry_msgs/msg/WrenchStamped", t, T["geometry_msgs/msg/WrenchStamped"](
            header=header(t, "F"),
            wrench=T["geometry_msgs/msg/Wrench"](force=Vector3(x=w[0], y=w[1], z=w[2]),
                                                 torque=Vector3(x=w[3], y=w[4], z=w[5])))))
        out.append(("/robot/ee_pose", "geometry_msgs/msg/PoseStamped", t, pose(t, pose_at(k))))
    for k in range(4):
        t = T0 + k * 3 * DT + 1_000
        out.append(("/robot/ee_command", "geometry_msgs/msg/PoseStamped", t, pose(t, pose_at(k + 1))))
        out.append(("/robot/joint_states", "sensor_msgs/msg/JointState", t, T["sensor_msgs/msg/JointState"](
            header=header(t, ""), name=["j1", "j2", "j3"], position=np.array([0.1 * k, -0.2, 0.3 + k]),
            velocity=np.array([], dtype=np.float64), effort=np.array([1.0, 2.0, 3.0 * k]))))
        out.append(("/gripper/grasped", "std_msgs/msg/Bool", t + 7, T["std_msgs/msg/Bool"](data=k % 2 == 1)))
        out.append(("/gripper/width", "std_msgs/msg/Float64", t + 9, T["std_msgs/msg/Float64"](data=0.04 - 0.005 * k)))
    for k in range(3):
        t = T0 + (3 * k + 1) * DT + 5_000
        pts = rng.normal(size=(2, 3, 3)).astype(np.float32)
        pts[0, 1] = np.nan  # a missing return: dropped and counted on ingest
        out.append(("/camera/scene/points", "sensor_msgs/msg/PointCloud2", t, cloud(t, pts, "scene", cloud_height)))
        out.append(("/camera/wrist/points", "sensor_msgs/msg/PointCloud2", t + 1,
                    cloud(t + 1, rng.normal(size=(1, 5, 3)).astype(np.float32), "wrist")))
        rgb = rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8)
        out.append(("/camera/scene/image", "sensor_msgs/msg/Image", t + 2, image(t + 2, rgb, "rgb8", "scene")))
        ok, jpg = cv2.imencode(".jpg", rgb[..., ::-1])
        assert ok
        out.append(("/camera/wrist/image/compressed", "sensor_msgs/msg/CompressedImage", t + 3,
                    T["sensor_msgs/msg/CompressedImage"](header=header(t + 3, "wrist"), format="jpeg",
                                                         data=np.frombuffer(jpg.tobytes(), np.uint8))))
        depth = rng.integers(0, 3000, size=(H, W), dtype=np.uint16)
        depth[0, 0] = 0  # no return: NaN in the store
        out.append(("/camera/scene/depth", "sensor_msgs/msg/Image", t + 4,
                    image(t + 4, depth.astype("<u2"), "16UC1", "scene")))
        out.append(("/gelsight/left/image", "sensor_msgs/msg/Image", t + 6,
                    image(t + 6, rgb[..., ::-1], "bgr8", "gelsight_left")))
    return sorted(out, key=lambda m: m[2])


def _episode(root: Path, episode_id: str, storage: str, messages=None, raw: dict | None = None) -> Path:
    """A raw episode whose log is a rosbag2 directory ``log/`` written by rosbags with ``storage``.

    raw: topic -> CDR bytes to write instead of every message of that topic.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _typestore()
    ep = Path(root) / episode_id
    ep.mkdir(parents=True)
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    with Writer(ep / "log", version=9, storage_plugin=plugin) as bag:
        conns: dict[str, object] = {}
        for topic, msgtype, t, msg in messages if messages is not None else _messages(ts):
            if topic not in conns:
                conns[topic] = bag.add_connection(topic, msgtype, typestore=ts)
            data = (raw or {}).get(topic)
            bag.write(conns[topic], t, data if data is not None else ts.serialize_cdr(msg, msgtype))
    doc = {"schema_version": 1, "episode_id": episode_id, **to_plain(basic_meta())}
    (ep / "episode.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return ep


def _arrays(group, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for name, arr in group.arrays():
        out[prefix + name] = arr[...]
    for name, sub in group.groups():
        out.update(_arrays(sub, f"{prefix}{name}/"))
    return out


def _attrs(group, prefix: str = "") -> dict[str, dict]:
    """Attributes of ``group`` and its subgroups, without what differs by design (provenance, the id)."""
    attrs = {k: v for k, v in group.attrs.items() if k != "provenance"}
    if "episode" in attrs:
        attrs["episode"] = {**attrs["episode"], "episode_id": None}
    out = {prefix: attrs}
    for name, sub in group.groups():
        out.update(_attrs(sub, f"{prefix}{name}/"))
    return out


def _run_ingest(raw: Path, out: Path, *extra: str) -> dict[str, dict]:
    from contactkit.cli import main

    main(["pipeline", "run", "ingest", f"raw={raw}", f"out={out}", "workers=0", *extra])
    errors = out / "errors.jsonl"
    lines = errors.read_text().splitlines() if errors.exists() else []
    return {json.loads(line)["episode"]: json.loads(line) for line in lines}


def test_sqlite3_and_mcap_bags_give_the_same_store_and_a_corrupt_db3_is_quarantined(tmp_path, capsys):
    raw, out = tmp_path / "raw", tmp_path / "out"
    ep_m = _episode(raw, "ep_mcap", "mcap")
    ep_s = _episode(raw, "ep_sqlite", "sqlite3")
    bad = _episode(raw, "ep_corrupt", "sqlite3")
    assert sorted(p.name for p in (ep_m / "log").iterdir()) == ["log.mcap", "metadata.yaml"]
    assert sorted(p.name for p in (ep_s / "log").iterdir()) == ["log.db3", "metadata.yaml"]
    db3 = bad / "log" / "log.db3"
    data = bytearray(db3.read_bytes())
    data[100:] = bytes(len(data) - 100)  # keep the 100-byte sqlite header, zero every page
    db3.write_bytes(bytes(data))
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (ep_s / "log").iterdir()}

    errors = _run_ingest(raw, out)

    assert set(errors) == {"ep_corrupt"}
    reason = errors["ep_corrupt"]["reason"]
    assert "\n" not in reason and reason.startswith("log/log.db3: unreadable or corrupt sqlite3 bag ("), reason
    assert str(tmp_path) not in reason  # the reason names the file inside the episode, not this machine's path
    # read-only: the bag is untouched and sqlite left no journal, WAL or lock file beside it
    assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (ep_s / "log").iterdir()} == before

    store = zarr.open_group(out / "episodes.zarr", mode="r")
    assert sorted(store.group_keys()) == ["ep_mcap", "ep_sqlite"]
    a_m, a_s = _arrays(store["ep_mcap"]), _arrays(store["ep_sqlite"])
    groups = {k.split("/")[0] for k in a_m}
    assert groups == {"wrench", "ee_pose", "ee_command", "joint_states", "grasped", "gripper_width",
                      "camera_scene_points", "camera_wrist_points", "camera_scene_image", "camera_wrist_image",
                      "camera_scene_depth", "gelsight_left"}
    assert sorted(a_m) == sorted(a_s)
    for key in a_m:
        assert a_m[key].dtype == a_s[key].dtype and a_m[key].shape == a_s[key].shape, key
        np.testing.assert_array_equal(a_m[key], a_s[key], err_msg=key)
    assert _attrs(store["ep_mcap"]) == _attrs(store["ep_sqlite"])
    # ... and they hold what was written: values, stamps, the per-sensor rules of docs/raw-format.md
    s = a_s
    assert s["wrench/t"].tolist() == [T0 + k * DT for k in range(N)]
    np.testing.assert_allclose(s["wrench/data"], np.stack([wrench_at(k) for k in range(N)]), atol=1e-12)
    np.testing.assert_allclose(s["ee_pose/data"][5], pose_at(5), atol=1e-12)
    assert s["grasped/t"].tolist() == [T0 + k * 3 * DT + 1_007 for k in range(4)]  # Bool: the log time
    assert s["grasped/data"].tolist() == [False, True, False, True]
    np.testing.assert_allclose(s["gripper_width/data"], [0.04, 0.035, 0.03, 0.025])
    assert np.isnan(s["joint_states/velocity"]).all() and s["joint_states/effort"][2].tolist() == [1.0, 2.0, 6.0]
    assert s["camera_scene_points/offsets"].tolist() == [0, 5, 10, 15]  # one NaN point of six dropped per cloud
    assert store["ep_sqlite/camera_scene_points"].attrs["dropped_nonfinite"] == 3
    assert s["camera_scene_image/data"].shape == (3, H, W, 3) and s["camera_wrist_image/data"].shape == (3, H, W, 3)
    np.testing.assert_array_equal(s["gelsight_left/data"], s["camera_scene_image/data"])  # bgr8 of the same RGB
    assert np.isnan(s["camera_scene_depth/data"][:, 0, 0]).all() and np.nanmax(s["camera_scene_depth/data"]) < 3.0
    assert "1 quarantined" in capsys.readouterr().out



def _finishes(fn, timeout: float = 60.0):
    from tests.security.hostile_raw import finishes

    return finishes(fn, timeout)


def _refused(fn, match: str) -> str:
    box = _finishes(fn)
    err = box.get("error")
    assert isinstance(err, EpisodeError), f"expected EpisodeError, got {box!r}"
    assert "\n" not in str(err) and match in str(err), str(err)
    return str(err)


def _basic(ts) -> list:
    """The required streams only (wrench and ee_pose)."""
    return [m for m in _messages(ts) if m[0] in ("/ft/wrench", "/robot/ee_pose")]


def _relist(ep: Path, name: str) -> None:
    """Make log/metadata.yaml list ``name`` as its one storage file."""
    meta = ep / "log" / "metadata.yaml"
    meta.write_text(meta.read_text().replace("- log.db3", f"- {name}").replace("path: log.db3", f"path: {name}"))


def _sqlite_all(ep: Path) -> None:
    log = McapLog(ep)
    log.channels()
    list(log.iter_messages())


def _truncate(ep: Path) -> None:
    db3 = ep / "log" / "log.db3"
    db3.write_bytes(db3.read_bytes()[: db3.stat().st_size // 3])


def _garbage(ep: Path) -> None:
    (ep / "log" / "log.db3").write_bytes(b"not a database" * 100)


def _fifo(ep: Path) -> None:
    (ep / "log" / "log.db3").unlink()
    os.mkfifo(ep / "log" / "log.db3")


def _outside(ep: Path) -> None:
    (ep.parent / "elsewhere.db3").write_bytes((ep / "log" / "log.db3").read_bytes())
    _relist(ep, "../../elsewhere.db3")


def _uri_chars(ep: Path) -> None:
    os.rename(ep / "log" / "log.db3", ep / "log" / "log%2F..%2F..%2Fx.db3")
    _relist(ep, "log%2F..%2F..%2Fx.db3")


def _wal(ep: Path) -> None:
    (ep / "log" / "log.db3-wal").write_bytes(b"\x37\x7f\x06\x82" + bytes(28))


@pytest.mark.parametrize("spoil, match", [
    (_truncate, "log/log.db3: unreadable or corrupt sqlite3 bag ("),
    (_garbage, "log/log.db3: unreadable or corrupt sqlite3 bag ("),
    (_fifo, "log/log.db3: is a FIFO, not a regular file"),
    (_outside, "a symlink leads outside the episode directory"),
    (_uri_chars, "which sqlite would read as part of a URI"),
    (_wal, "log/log.db3-wal: the bag was not closed"),
])
def test_hostile_db3_is_a_one_line_episode_error(tmp_path, spoil, match):
    ep = _episode(tmp_path, "ep_000000", "sqlite3", messages=_basic(_typestore()))
    _sqlite_all(ep)  # it reads before it is spoiled
    spoil(ep)
    _refused(lambda: _sqlite_all(ep), match)


def test_db3_messages_meet_the_mcap_paths_checks(tmp_path):
    ts = _typestore()
    # a PointCloud2 whose height lies: refused by the same header check as in MCAP logs
    lying = [m for m in _messages(ts, cloud_height=1 << 30) if m[0] in ("/ft/wrench", "/robot/ee_pose",
                                                                         "/camera/scene/points")]
    ep = _episode(tmp_path / "a", "ep_000000", "sqlite3", messages=lying)
    _refused(lambda: ingest_episode(ep, tmp_path / "o1", {}),
             "log/: /camera/scene/points: PointCloud2 declares 1073741824x3 points, over the read budget's")
    # a row over max_record_mb (5 kB of gripper width): sqlite refuses the blob before allocating it
    budget = {"budget": {"max_record_mb": 2 / 1024}}
    big = [m for m in _messages(ts) if m[0] in ("/ft/wrench", "/robot/ee_pose", "/gripper/width")]
    ep = _episode(tmp_path / "b", "ep_000000", "sqlite3", messages=big, raw={"/gripper/width": bytes(5_000)})
    _refused(lambda: ingest_episode(ep, tmp_path / "o2", budget),
             "log/log.db3: a row is over the read budget's 2.0 KiB (max_record_mb)")
    ep = _episode(tmp_path / "b2", "ep_000000", "sqlite3", messages=_basic(ts))
    assert ingest_episode(ep, tmp_path / "o3", budget)["streams"] == {"wrench": N, "ee_pose": N}
    # CDR bytes that do not decode as the topic's type
    ep = _episode(tmp_path / "c", "ep_000000", "sqlite3", messages=_basic(ts),
                  raw={"/ft/wrench": b"\x00\x01\x00\x00\x01\x02"})
    _refused(lambda: ingest_episode(ep, tmp_path / "o4", {}),
             "log/log.db3: /ft/wrench: a geometry_msgs/msg/WrenchStamped message (log time "
             f"{T0} ns) does not decode (")

def test_corruption_met_while_streaming_is_an_episode_error(tmp_path):
    # four 200 kB messages live in overflow pages, which opening the bag and listing its topics never reads
    ep = _episode(tmp_path, "ep_000000", "sqlite3", raw={"/gripper/width": b"\x00\x01\x00\x00" + bytes(200_000)})
    db3 = ep / "log" / "log.db3"
    data = bytearray(db3.read_bytes())
    data[-150_000:-100_000] = bytes(50_000)
    db3.write_bytes(bytes(data))
    log = McapLog(ep)
    assert len(log.channels()) == 12 and len(list(log.iter_messages({"/ft/wrench"}))) == N
    _refused(lambda: list(log.iter_raw()), "log/log.db3: unreadable or corrupt sqlite3 bag (CorruptError: ")
