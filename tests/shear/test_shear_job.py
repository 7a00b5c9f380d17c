"""The shear job end to end: quarantine, labels, p95, shards, LeRobot export schema, pictures, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from contactkit.cli import main as cli_main
from contactkit.datasets.kinds import get_kind
from contactkit.datasets.loader import ShardDataset
from contactkit.datasets.shards import read_manifest
from contactkit.pipeline import jobs
from shear_helpers import copy_episode, drop_csv_row, make_raw, truncate_video


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    raw = tmp_path_factory.mktemp("raw")
    good = make_raw(raw, episodes=2, seed=1)
    truncate_video(copy_episode(good[0], raw, "bad_truncated"), "left")
    drop_csv_row(copy_episode(good[1], raw, "bad_csv"), "right")
    out = tmp_path_factory.mktemp("out")
    report = jobs.run("shear", [f"raw={raw}", f"out={out}", "workers=0",
                                "annotate.split.fractions.train=1.0", "annotate.split.fractions.val=0.0",
                                "annotate.split.fractions.test=0.0"])
    return raw, out, report


def test_bad_videos_are_quarantined_with_one_line_reasons(run):
    raw, out, report = run
    errors = {e["episode"]: e for e in map(json.loads, (out / "errors.jsonl").read_text().splitlines())}
    assert set(errors) == {"bad_truncated", "bad_csv"}
    assert all(e["stage"] == "ingest" and "\n" not in e["reason"] for e in errors.values())
    assert "gelsight/left.mp4" in errors["bad_truncated"]["reason"]
    assert "gelsight/right.csv has" in errors["bad_csv"]["reason"]
    assert report.exit_code(strict=False) == 0 and report.exit_code(strict=True) == 1


def test_shear_labels_and_p95(run):
    _, out, _ = run
    lab = zarr.open_group(out / "labels.zarr" / "gs_000000" / "shear_right", mode="r")
    data, mag = lab["data"][...], lab["magnitude"][...]
    assert data.shape[1:] == (13, 18, 2) and data.dtype == np.float32
    np.testing.assert_allclose(mag, np.linalg.norm(data, axis=-1), rtol=1e-5)
    assert lab.attrs["labeler"]["config"]["method"] == "farneback"
    p95 = json.loads((out / "shear_p95.json").read_text())
    mags = np.concatenate([zarr.open_group(out / "labels.zarr" / ep / f"shear_{s}", mode="r")["magnitude"][...].ravel()
                           for ep in ("gs_000000", "gs_000001") for s in ("left", "right")])
    task = p95["tasks"]["medicine"]
    assert task["from"] == "train" and task["episodes"] == 2
    assert abs(task["p95_px"] - np.percentile(mags, 95)) < 2e-3


def test_shards_manifest_and_loader(run):
    _, out, _ = run
    ds_dir = out / "datasets" / "shear"
    manifest = read_manifest(ds_dir)
    assert manifest["kind"] == "shear" and manifest["splits"]["train"]["episodes"] == 2
    sec = manifest["shear"]
    p95 = json.loads((out / "shear_p95.json").read_text())["tasks"]["medicine"]["p95_px"]
    assert sec["p95_px"]["medicine"] == p95
    assert sec["alpha_m_per_px"]["medicine"] == pytest.approx(0.005 / p95)
    assert sec["episodes"]["gs_000000"]["language"].startswith("put the medicine bottle")
    kind = get_kind("shear")
    sample = next(iter(ShardDataset(ds_dir, "train")))
    assert set(kind.field_names) <= set(sample)
    assert tuple(np.asarray(sample["image_scene"]).shape) == (240, 320, 3)
    assert tuple(np.asarray(sample["shear_left"]).shape) == (13, 18, 2)
    assert np.asarray(sample["action"]).shape == (8,)


def test_export_lerobot_v21_schema(run, tmp_path):
    import cv2
    import pyarrow.parquet as pq

    _, out, _ = run
    dest = tmp_path / "lr"
    assert cli_main(["datasets", "export-lerobot", str(out / "datasets" / "shear"), str(dest),
                     "--format", "v2.1"]) == 0
    info = json.loads((dest / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["total_episodes"] == 2 and info["fps"] == 10
    assert info["contactkit"]["shear"]["p95_px"]["medicine"] > 0
    feats = info["features"]
    assert feats["observation.images.scene"]["dtype"] == "video"
    assert feats["observation.state"]["shape"] == [8] and feats["action"]["shape"] == [8]
    episodes = [json.loads(x) for x in (dest / "meta" / "episodes.jsonl").read_text().splitlines()]
    tasks = [json.loads(x) for x in (dest / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert [e["episode_index"] for e in episodes] == [0, 1]
    assert tasks == [{"task_index": 0, "task": episodes[0]["tasks"][0]}]
    stats = [json.loads(x) for x in (dest / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
    assert np.asarray(stats[0]["stats"]["observation.images.wrist"]["mean"]).shape == (3, 1, 1)
    total = 0
    for e in episodes:
        table = pq.read_table(dest / info["data_path"].format(episode_chunk=0, episode_index=e["episode_index"]))
        assert set(table.column_names) == {k for k, f in feats.items() if f["dtype"] != "video"}
        assert table.num_rows == e["length"]
        ts = table.column("timestamp").to_numpy()
        np.testing.assert_allclose(ts, np.arange(e["length"]) / info["fps"], atol=1e-6)
        np.testing.assert_array_equal(table.column("index").to_numpy(), np.arange(total, total + e["length"]))
        total += e["length"]
        for key in ("observation.images.scene", "observation.images.wrist"):
            path = dest / info["video_path"].format(episode_chunk=0, video_key=key, episode_index=e["episode_index"])
            cap = cv2.VideoCapture(str(path))
            n = 0
            while cap.read()[0]:
                n += 1
            assert n == e["length"]
    assert total == info["total_frames"]


def test_export_lerobot_v30_schema(run, tmp_path):
    import pyarrow.parquet as pq

    _, out, _ = run
    dest = tmp_path / "lr3"
    assert cli_main(["datasets", "export-lerobot", str(out / "datasets" / "shear"), str(dest),
                     "--format", "v3.0", "--tactile-views"]) == 0
    info = json.loads((dest / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert "observation.images.tactile_left" in info["features"]
    data = pq.read_table(dest / "data" / "chunk-000" / "file-000.parquet")
    assert data.num_rows == info["total_frames"]
    eps = pq.read_table(dest / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["dataset_to_index"] - e["dataset_from_index"] for e in eps] == [e["length"] for e in eps]
    assert eps[1]["videos/observation.images.scene/from_timestamp"] == pytest.approx(eps[0]["length"] / info["fps"])
    tasks = pq.read_table(dest / "meta" / "tasks.parquet")
    assert tasks.column("task_index").to_pylist() == [0]
    assert set(json.loads((dest / "meta" / "stats.json").read_text())) >= {"observation.state", "action"}
    # a non-empty destination is refused with a one-line error
    assert cli_main(["datasets", "export-lerobot", str(out / "datasets" / "shear"), str(dest)]) == 2


def test_export_lerobot_defaults_to_v30(run, tmp_path, capsys):
    _, out, _ = run
    dest = tmp_path / "lr_default"
    assert cli_main(["datasets", "export-lerobot", str(out / "datasets" / "shear"), str(dest)]) == 0
    info = json.loads((dest / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (dest / "data" / "chunk-000" / "file-000.parquet").is_file()
    assert not (dest / "meta" / "episodes.jsonl").exists()  # the v2.1 per-episode index is not written
    assert "wrote LeRobot v3.0 dataset" in capsys.readouterr().out


def test_viz_writes_a_picture(run, tmp_path):
    import cv2

    _, out, _ = run
    png = tmp_path / "step.png"
    assert cli_main(["datasets", "viz", str(out / "datasets" / "shear"), "--episode", "gs_000001",
                     "--step", "8", "--out", str(png)]) == 0
    img = cv2.imread(str(png))
    assert img.shape == (480, 640, 3) and img.std() > 10
    assert cli_main(["datasets", "viz", str(out / "datasets" / "shear"), "--episode", "nope",
                     "--out", str(png)]) == 2


def test_label_shear_cli(run, tmp_path, capsys):
    raw, _, _ = run
    video = raw / "gs_000000" / "gelsight" / "left.mp4"
    grasp = tmp_path / "grasp.csv"
    truth = np.load(raw / "gs_000000" / "truth" / "gelsight_left.npz")
    change = np.r_[0, np.flatnonzero(truth["grasped"][1:] != truth["grasped"][:-1]) + 1]
    grasp.write_text("t_ns,grasped\n" + "".join(f"{truth['t'][k]},{int(truth['grasped'][k])}\n" for k in change))
    out = tmp_path / "s.npz"
    assert cli_main(["label", "shear", str(video), "--grasped", str(grasp), "--grid", "6x8",
                     "--method", "dis", "--out", str(out)]) == 0
    res = np.load(out)
    assert res["shear"].shape == (len(truth["t"]), 6, 8, 2)
    np.testing.assert_array_equal(res["t_ns"], truth["t"])
    np.testing.assert_array_equal(res["base_index"], truth["base_index"])
    # bad inputs: exit 2 with one line on stderr
    capsys.readouterr()
    assert cli_main(["label", "shear", str(raw / "bad_truncated" / "gelsight" / "left.mp4")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("contactkit: error:") and "\n" not in err
    assert cli_main(["label", "shear", str(raw / "bad_csv" / "gelsight" / "right.mp4")]) == 2
    assert "frame times" in capsys.readouterr().err
