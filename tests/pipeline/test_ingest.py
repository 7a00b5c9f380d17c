"""Ingest: raw episodes written by the official writers -> the zarr episode store.

End to end against the synthetic episodes' ground truth (truth/), plus one
test per rejection rule of docs/raw-format.md ("What ingest rejects").
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import zarr
from helpers_raw import T0, basic_episode, basic_meta, edit_yaml, pose_at, wrench_at, write_basic

import contactkit
from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.ingest import DEFAULT_CONFIG, ingest_episode, ingesters, raw_inputs
from contactkit.sim.raw_writer import RawEpisodeWriter
from contactkit.sim.synth_raw import render_gelsight, synth_raw


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    (ep,) = synth_raw(root / "raw", episodes=1, seed=3, duration_s=2.0)
    summary = ingest_episode(ep, root / "out" / ep.name, {})
    return ep, root / "out" / ep.name, summary


def _truth(ep: Path, name: str):
    return np.load(ep / "truth" / f"{name}.npz")


def test_summary_and_provenance(synth):
    ep, dest, summary = synth
    assert summary["episode_id"] == ep.name and summary["kind"] == "robot"
    assert summary["streams"]["wrench"] == 1001 and summary["streams"]["ee_pose"] == 200
    assert summary["streams"]["scans"] == 2 and summary["streams"]["gelsight_left"] == 50
    assert summary["bytes_read"] == sum(p.stat().st_size for p in raw_inputs(ep))
    g = zarr.open_group(dest, mode="r")
    attrs = g.attrs.asdict()
    assert attrs["schema_version"] == 1
    assert attrs["episode"]["episode_id"] == ep.name
    assert attrs["episode"]["calibration"]["scanner"]["units"] == "mm"
    prov = attrs["provenance"]
    assert prov["contactkit"] == contactkit.__version__ and prov["config"] == DEFAULT_CONFIG
    names = sorted(prov["inputs"])
    assert "episode.yaml" in names and "log.mcap" in names and "gelsight/left.mp4" in names
    assert not any(n.startswith("truth/") for n in names)
    assert prov["inputs"]["log.mcap"] == hashlib.sha256((ep / "log.mcap").read_bytes()).hexdigest()
    for stream in summary["streams"]:
        assert {"units", "frame", "source"} <= set(g[stream].attrs.asdict()), stream
    assert "robot" in ingesters()


def test_wrench_bias_removed_in_F(synth):
    ep, dest, _ = synth
    g = zarr.open_group(dest, mode="r")["wrench"]
    tr = _truth(ep, "wrench")
    np.testing.assert_array_equal(g["t"][:], tr["t"])
    np.testing.assert_allclose(g["data"][:], tr["w_F_measured"], atol=1e-9)
    np.testing.assert_allclose(g["data"][:], tr["w_F"], atol=0.15)  # noise 0.02 N
    assert g.attrs["frame"] == "F" and g["data"].dtype == np.float64
    # the contact really loads the sensor (so the check above means something)
    assert np.abs(tr["w_F"]).max() > 5.0


def test_poses_and_joint_states(synth):
    ep, dest, _ = synth
    g = zarr.open_group(dest, mode="r")
    tr = _truth(ep, "poses")
    np.testing.assert_array_equal(g["ee_pose/t"][:], tr["t"])
    np.testing.assert_allclose(g["ee_pose/data"][:], tr["X_WE"], atol=1e-12)
    np.testing.assert_allclose(g["ee_command/data"][:], tr["X_WE_cmd"], atol=1e-12)
    js = _truth(ep, "joint_states")
    assert g["joint_states"].attrs["names"][0] == "panda_joint1"
    for k in ("position", "velocity", "effort"):
        np.testing.assert_allclose(g[f"joint_states/{k}"][:], js[k])
    assert g["grasped/data"].dtype == np.bool_ and bool(g["grasped/data"][0])
    assert g["gripper_width"].attrs["units"] == "m"


def test_scans_mm_to_world_with_nan_counts(synth):
    ep, dest, summary = synth
    g = zarr.open_group(dest, mode="r")["scans"]
    tr = _truth(ep, "scans")
    np.testing.assert_array_equal(g["t"][:], tr["t"])  # scanner clock offset applied
    np.testing.assert_array_equal(g["offsets"][:], tr["offsets"])
    np.testing.assert_allclose(g["points"][:], tr["points_W"], atol=1e-5)
    assert g.attrs["dropped_nonfinite"] == int(tr["dropped"].sum()) == summary["dropped_nonfinite"]["scans"]
    assert 0.03 < tr["dropped"].sum() / (4800 * len(tr["t"])) < 0.07
    # normals were (0, 0, 1) in W, written in S: back in W now
    np.testing.assert_allclose(g["normals"][:100], np.tile([0, 0, 1.0], (100, 1)), atol=1e-6)
    assert g["colors"].dtype == np.uint8


@pytest.mark.parametrize("cam, atol", [("scene", 1e-5), ("wrist", 1e-3)])
def test_camera_clouds_in_world(synth, cam, atol):
    """Fixed camera via X_WC; wrist camera via X_WE(t) interpolated at the cloud stamp."""
    ep, dest, _ = synth
    g = zarr.open_group(dest, mode="r")[f"camera_{cam}_points"]
    tr = _truth(ep, f"camera_{cam}")
    np.testing.assert_array_equal(g["t"][:], tr["t"])
    np.testing.assert_array_equal(g["offsets"][:], tr["offsets"])
    np.testing.assert_allclose(g["points"][:], tr["points_W"], atol=atol)
    assert g.attrs["dropped_nonfinite"] == int(tr["dropped"].sum()) > 0
    assert g.attrs["frame"] == "W"


def test_camera_images(synth):
    ep, dest, _ = synth
    g = zarr.open_group(dest, mode="r")
    scene = g["camera_scene_image/data"]
    assert scene.shape == (20, 48, 64, 3) and scene.chunks == (8, 48, 64, 3)  # image_chunk: 8 frames
    assert [type(c).__name__ for c in scene.compressors] == ["BloscCodec"] and scene.compressors[0].cname.value == "lz4"
    # raw rgb8: the moving square sits at column k = frame index
    assert scene[5][16:24, 5:13].min() == 255
    wrist = g["camera_wrist_image/data"]  # JPEG: approximately the same picture
    assert wrist.shape == (20, 48, 64, 3)
    assert abs(float(wrist[5][..., 2].mean()) - 200) < 10
    depth = g["camera_scene_depth/data"]
    assert depth.dtype == np.float32 and np.isnan(depth[0][0, 0]) and depth[0][-1, -1] == pytest.approx(0.9)


def _arrays(group, prefix: str = "") -> dict[str, np.ndarray]:
    """Every array of a zarr group, by path, read whole."""
    out = {}
    for name, item in group.members():
        if isinstance(item, zarr.Array):
            out[prefix + name] = item[...]
        else:
            out.update(_arrays(item, f"{prefix}{name}/"))
    return out


def test_chunking_codec_and_cloud_holding_change_no_value(synth, tmp_path):
    """Frames per chunk, the image codec and the memory budget (which decides whether a wrist cloud waits
    for its pose in memory or is stored in the camera frame and moved in place after the pass) change
    stored bytes only: every array reads the same values."""
    ep, dest, _ = synth
    ref = _arrays(zarr.open_group(dest, mode="r"))
    configs = [{"image_chunk": 1, "image_codec": "zstd"}, {"image_chunk": 3, "image_codec": "none"},
               {"image_batch_mb": 0.01}]  # 10 kB: every waiting cloud is deferred, every flush partial
    for i, cfg in enumerate(configs):
        got_group = zarr.open_group(tmp_path / f"o{i}", mode="r") if ingest_episode(ep, tmp_path / f"o{i}", cfg) else None
        got = _arrays(got_group)
        assert sorted(got) == sorted(ref), cfg
        for name, value in ref.items():
            np.testing.assert_array_equal(got[name], value, err_msg=f"{cfg}: {name}")
        if "image_chunk" in cfg:
            assert got_group["gelsight_left/data"].chunks[0] == cfg["image_chunk"]
    with pytest.raises(ContactkitError, match="image_codec must be one of lz4, zstd, none"):
        ingest_episode(ep, tmp_path / "bad", {"image_codec": "gzip"})


def test_gelsight_frames_match_truth(synth):
    ep, dest, _ = synth
    for side in ("left", "right"):
        g = zarr.open_group(dest, mode="r")[f"gelsight_{side}"]
        tr = _truth(ep, f"gelsight_{side}")
        np.testing.assert_array_equal(g["t"][:], tr["t"])  # gelsight clock offset applied
        data = g["data"]
        assert data.shape == (50, 240, 320, 3) and data.chunks == (8, 240, 320, 3)
        errs = []
        for i in (0, 20, 35, 49):
            ref = render_gelsight(tr["shift_px"][i], tr["press"][i]).astype(np.float32)
            errs.append(np.abs(data[i].astype(np.float32) - ref).mean())
        assert max(errs) < 6, errs  # codec loss only
        # and a frame is closer to its own truth than to another time's
        far = render_gelsight(tr["shift_px"][0], tr["press"][0]).astype(np.float32)
        assert np.abs(data[35].astype(np.float32) - far).mean() > errs[2]


def test_small_batches_give_the_same_store(synth, tmp_path):
    """Many flushes (a 0.05 MiB budget) produce the same arrays as one big batch."""
    ep, dest, _ = synth
    ingest_episode(ep, tmp_path / "small", {"image_batch_mb": 0.05})
    a, b = zarr.open_group(dest, mode="r"), zarr.open_group(tmp_path / "small", mode="r")
    for stream in ("wrench", "camera_wrist_points", "gelsight_left", "camera_scene_image", "joint_states"):
        for key in a[stream].array_keys():
            np.testing.assert_array_equal(a[stream][key][:], b[stream][key][:], err_msg=f"{stream}/{key}")


def test_rosbag2_split_ingests_like_single_file(tmp_path):
    for fmt, split in (("mcap", 0), ("rosbag2", 3000)):
        w = RawEpisodeWriter(tmp_path / fmt, "ep_000007", basic_meta(), log_format=fmt, split_bytes=split or 1)
        write_basic(w, 60)
        for k in range(6):
            w.camera_points("wrist", T0 + k * 100_000_000, np.full((30, 3), 0.1 * k))
        w.close()
        ingest_episode(tmp_path / fmt / "ep_000007", tmp_path / f"out_{fmt}", {})
    assert len(list((tmp_path / "rosbag2" / "ep_000007" / "log").glob("*.mcap"))) > 1
    a, b = zarr.open_group(tmp_path / "out_mcap", mode="r"), zarr.open_group(tmp_path / "out_rosbag2", mode="r")
    for stream in ("wrench", "ee_pose", "camera_wrist_points"):
        for key in a[stream].array_keys():
            np.testing.assert_array_equal(a[stream][key][:], b[stream][key][:])
    assert b["wrench"].attrs["source"] == "log/:/ft/wrench"
    np.testing.assert_allclose(b["wrench/data"][3], wrench_at(3), atol=1e-12)
    np.testing.assert_allclose(b["ee_pose/data"][3], pose_at(3), atol=1e-12)


def test_time_offsets_and_topic_overrides(tmp_path):
    meta = basic_meta(topics={"wrench": "/netft/data"})
    meta["calibration"]["time_offset_ns"] = {"ft": 500, "robot": -100}
    w = RawEpisodeWriter(tmp_path, "ep_000000", meta)
    write_basic(w, 5)
    ep = w.close()
    ingest_episode(ep, tmp_path / "o", {})
    g = zarr.open_group(tmp_path / "o", mode="r")
    np.testing.assert_array_equal(g["wrench/t"][:], T0 + 500 + np.arange(5) * 10_000_000)
    np.testing.assert_array_equal(g["ee_pose/t"][:], T0 - 100 + np.arange(5) * 10_000_000)
    np.testing.assert_allclose(g["wrench/data"][:], np.stack([wrench_at(k) for k in range(5)]))
    assert g["wrench"].attrs["source"] == "log.mcap:/netft/data"


# -- rejections ---------------------------------------------------------------------------------


def _expect(ep: Path, dest: Path, match: str):
    with pytest.raises(EpisodeError, match=match) as info:
        ingest_episode(ep, dest, {})
    assert "\n" not in str(info.value)
    assert not dest.exists()  # nothing half-written is left behind
    return info


def test_rejects_missing_required_streams(tmp_path):
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta())
    for k in range(5):
        w.wrench(T0 + k, wrench_at(k))
    ep = w.close()
    _expect(ep, tmp_path / "o", r"required stream ee_pose \(topic /robot/ee_pose\) is missing")


@pytest.mark.parametrize("stream", ["wrench", "ee_pose"])
def test_rejects_non_finite(tmp_path, stream):
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta())
    write_basic(w, 10)
    if stream == "wrench":
        w.wrench(T0 + 10 * 10_000_000, np.full(6, np.nan))
    else:
        X = pose_at(10)
        X[1, 3] = np.inf  # a non-finite position (a NaN rotation cannot even be encoded)
        w.ee_pose(T0 + 10 * 10_000_000, X)
    ep = w.close()
    _expect(ep, tmp_path / "o", f"non-finite {'wrench' if stream == 'wrench' else 'pose'} at t=")


@pytest.mark.parametrize("stream", ["wrench", "ee_pose"])
def test_rejects_non_monotonic(tmp_path, stream):
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta())
    write_basic(w, 10)
    getattr(w, stream)(T0 + 5, wrench_at(0) if stream == "wrench" else pose_at(0))
    ep = w.close()
    _expect(ep, tmp_path / "o", "timestamps are not strictly increasing")


def test_rejects_truncated_mcap(tmp_path):
    ep = basic_episode(tmp_path, n=300)
    data = (ep / "log.mcap").read_bytes()
    (ep / "log.mcap").write_bytes(data[: len(data) * 2 // 3])
    _expect(ep, tmp_path / "o", "log.mcap: unreadable or truncated MCAP")


def test_rejects_corrupt_chunk_with_intact_footer(tmp_path):
    ep = basic_episode(tmp_path, n=300)
    data = bytearray((ep / "log.mcap").read_bytes())
    mid = len(data) // 3
    data[mid : mid + 64] = bytes(64)  # zero a run inside the compressed chunk data
    (ep / "log.mcap").write_bytes(bytes(data))
    _expect(ep, tmp_path / "o", "log.mcap: unreadable or truncated MCAP")


def test_rejects_invalid_yaml(tmp_path):
    ep = basic_episode(tmp_path)
    edit_yaml(ep, lambda d: d["calibration"]["ft"].update(bias="heavy"))
    _expect(ep, tmp_path / "o", "episode.yaml: calibration.ft.bias")
    edit_yaml(ep, lambda d: d.update(kind="laser_show", calibration={}))
    _expect(ep, tmp_path / "o", "kind 'laser_show' has no ingester")


def _scan_episode(tmp_path: Path, points, units="mm", **kw) -> Path:
    meta = basic_meta()
    meta["calibration"]["scanner"]["units"] = units
    w = RawEpisodeWriter(tmp_path, "ep_000000", meta)
    write_basic(w, 5)
    w.scan(T0, points, **kw)
    return w.close()


def test_rejects_bad_scans(tmp_path):
    rng = np.random.default_rng(0)
    ep = _scan_episode(tmp_path / "a", np.full((100, 3), np.nan))
    _expect(ep, tmp_path / "o", "scans/1700000000000000000.ply: scan is empty after dropping 100")

    ep = _scan_episode(tmp_path / "b", rng.uniform(0, 0.5, (100, 3)))
    edit_yaml(ep, lambda d: d["calibration"]["scanner"].update(units="cm"))
    _expect(ep, tmp_path / "o", "units must be mm or m")

    # points written in mm while the yaml says m: the diagonal gives it away
    ep = _scan_episode(tmp_path / "c", rng.uniform(0, 0.5, (100, 3)))
    edit_yaml(ep, lambda d: d["calibration"]["scanner"].update(units="m"))
    _expect(ep, tmp_path / "o", "bounding-box diagonal .* outside 0.01-10 m")

    ep = _scan_episode(tmp_path / "d", rng.uniform(0, 0.5, (100, 3)), binary=False)
    p = next((ep / "scans").glob("*.ply"))
    p.write_bytes(p.read_bytes()[:-400])
    _expect(ep, tmp_path / "o", "scans/1700000000000000000.ply: unreadable or truncated PLY")


def _gelsight_episode(tmp_path: Path, n: int = 10) -> Path:
    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta())
    write_basic(w, 5)
    frames = np.random.default_rng(0).integers(0, 255, (n, 48, 64, 3), dtype=np.uint8)
    w.gelsight_video("left", frames, T0 + np.arange(n) * 40_000_000)
    return w.close()


def test_rejects_gelsight_csv_length_mismatch(tmp_path):
    ep = _gelsight_episode(tmp_path / "a")
    csv_path = ep / "gelsight" / "left.csv"
    csv_path.write_text("\n".join(csv_path.read_text().splitlines()[:-2]) + "\n")
    _expect(ep, tmp_path / "o", "gelsight/left.csv has 8 rows but gelsight/left.mp4 has more frames")
    ep = _gelsight_episode(tmp_path / "b")
    with open(ep / "gelsight" / "left.csv", "a") as f:
        f.write(f"10,{T0 + 10 * 40_000_000}\n")
    _expect(ep, tmp_path / "o", "gelsight/left.csv has 11 rows but gelsight/left.mp4 has 10 frames")


def test_rejects_truncated_video(tmp_path):
    ep = _gelsight_episode(tmp_path, n=30)
    video = ep / "gelsight" / "left.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    _expect(ep, tmp_path / "o", "gelsight/left.mp4")


def test_rejects_camera_without_calibration_and_wrist_outside_poses(tmp_path):
    w = RawEpisodeWriter(tmp_path / "a", "ep_000000", basic_meta())
    write_basic(w, 5)
    w.camera_points("top", T0, np.zeros((4, 3)))
    _expect(w.close(), tmp_path / "o", "/camera/top/points has no calibration.cameras.top")

    w = RawEpisodeWriter(tmp_path / "b", "ep_000000", basic_meta())
    write_basic(w, 5)  # poses cover T0 .. T0 + 40 ms
    w.camera_points("wrist", T0 + 1_000_000_000, np.zeros((4, 3)))
    _expect(w.close(), tmp_path / "o", "outside the ee_pose time range")


def test_config_and_dest_errors(tmp_path):
    ep = basic_episode(tmp_path)
    with pytest.raises(ContactkitError, match="unknown keys"):
        ingest_episode(ep, tmp_path / "o", {"image_chunks": 2})
    (tmp_path / "exists").mkdir()
    with pytest.raises(ContactkitError, match="already exists"):
        ingest_episode(ep, tmp_path / "exists", {})


def test_raw_inputs_lists_contract_files_only(tmp_path):
    ep = _gelsight_episode(tmp_path)
    (ep / "notes.txt").write_text("ignored")
    (ep / "truth").mkdir()
    (ep / "truth" / "x.npz").write_bytes(b"")
    names = [p.relative_to(ep).as_posix() for p in raw_inputs(ep)]
    assert names == ["episode.yaml", "gelsight/left.csv", "gelsight/left.mp4", "log.mcap"]


@pytest.mark.slow
def test_streaming_memory_is_bounded(tmp_path):
    """A ~300 MB log of images and clouds ingests with peak RSS far below its size."""
    import subprocess
    import sys
    import textwrap

    w = RawEpisodeWriter(tmp_path, "ep_000000", basic_meta())
    write_basic(w, 50)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)  # incompressible
    cloud = rng.normal(size=(100_000, 3)).astype(np.float32)
    for k in range(160):
        w.camera_image("scene", T0 + k * 1000, np.roll(img, k, axis=1))
        w.camera_points("scene", T0 + k * 1000, cloud + k)
    ep = w.close()
    assert (ep / "log.mcap").stat().st_size > 250e6
    code = textwrap.dedent(f"""
        import resource
        from pathlib import Path
        from contactkit.pipeline.ingest import ingest_episode
        s = ingest_episode(Path({str(ep)!r}), Path({str(tmp_path / "out")!r}), {{"image_batch_mb": 32}})
        assert s["streams"]["camera_scene_image"] == 160
        # VmHWM, not ru_maxrss: Linux carries the parent's peak across fork + exec
        print(next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")) // 1024)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    peak_mb = int(out.stdout.strip().splitlines()[-1])
    assert peak_mb < 300, peak_mb
