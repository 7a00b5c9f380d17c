"""Export a ``shear`` dataset to LeRobot's dataset format (thesis 7.4.3: what VLA fine-tuning reads).

``contactkit datasets export-lerobot SHARDS_DIR OUT_DIR [--format v2.1|v3.0]``.
One LeRobot episode per raw episode, frames in step order:

- ``observation.images.scene`` / ``observation.images.wrist``: the
  annotated views as MP4 videos (OpenCV ``mp4v``, which LeRobot decodes
  with PyAV or torchcodec); ``--tactile-views`` adds the raw GelSight frames
  as ``observation.images.tactile_left`` / ``…tactile_right`` (the "tactile
  as extra views" baseline, 7.4.4);
- ``observation.state``: joint angles (rad) + gripper width (m), float32;
- ``action``: delta joint angles to the next step + gripper close (0/1);
- ``timestamp`` (``frame_index / fps``, as LeRobot checks), ``frame_index``,
  ``episode_index``, ``index``, ``task_index``; the task is the episode's
  language instruction.

Format **v3.0** (the default; what LeRobot >= 0.4 reads, and lerobot 0.4.4, the
newest release for Python 3.11, reads nothing older) packs episodes into
shared files: ``data/chunk-000/file-000.parquet``,
``videos/<video key>/chunk-000/file-000.mp4`` (episodes back to back, each
with its ``from_timestamp``/``to_timestamp``), ``meta/episodes/chunk-000/file-000.parquet``,
``meta/tasks.parquet`` and ``meta/stats.json``. Format **v2.1**
(``--format v2.1``; what lerobot <= 0.3.3 and the openpi fine-tuning code
read): ``meta/info.json``, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``,
``meta/episodes_stats.jsonl``, ``data/chunk-000/episode_000000.parquet``
per episode and ``videos/chunk-000/<video key>/episode_000000.mp4`` per
episode and camera.

``meta/info.json`` also carries a ``contactkit`` section: the source
manifest's sha256 and its ``shear`` section (per-task p95, α, clip), so the
annotation scale travels with the data. Parquet is written with pyarrow;
lerobot itself is not imported (it cannot share this environment):
``scripts/verify_lerobot.sh`` loads an export back with lerobot.
"""

from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from contactkit.datasets.shards import decode_member, manifest_hash, read_manifest
from contactkit.errors import ContactkitError

__all__ = ["export_lerobot", "iter_episodes", "FORMATS", "DEFAULT_FORMAT"]

FORMATS = ("v2.1", "v3.0")
DEFAULT_FORMAT = "v3.0"
CHUNK_SIZE = 1000
VIDEO_CODEC_FOURCC = "mp4v"
VIDEO_CODEC_NAME = "mpeg4"  # FFmpeg's name of what mp4v writes (LeRobot's info field)


def iter_episodes(dataset_dir: Path, splits: list[str] | None = None) -> Iterator[tuple[str, str, list[dict]]]:
    """(split, episode id, samples in step order) of a shard dataset, one episode in memory at a time."""
    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir)
    for split, info in manifest["splits"].items():
        if splits is not None and split not in splits:
            continue
        current, samples, key, fields = None, [], None, {}

        for shard in info["shards"]:
            with tarfile.open(dataset_dir / "shards" / split / shard["name"]) as tar:
                for member in tar:
                    k, field, enc = member.name.split(".")
                    if k != key:
                        if fields:
                            samples.append(fields)
                        key, fields = k, {}
                        ep = k.rsplit("__", 1)[0]
                        if ep != current:
                            if current is not None and samples:
                                yield split, current, samples
                            current, samples = ep, []
                    fields[field] = decode_member(enc, tar.extractfile(member).read())
        if fields:
            samples.append(fields)
        if current is not None and samples:
            yield split, current, samples


def _stats(x: np.ndarray) -> dict[str, list]:
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
            "std": x.std(0).tolist(), "count": [int(len(x))]}


def _image_stats(frames: list[np.ndarray]) -> dict[str, list]:
    # LeRobot keeps per-channel image stats as (3, 1, 1) in [0, 1].
    x = np.stack([f.reshape(-1, 3) for f in frames]).reshape(-1, 3).astype(np.float64) / 255.0
    return {k: [[[v]] for v in getattr(x, k)(0).tolist()] for k in ("min", "max", "mean", "std")} | \
        {"count": [len(frames)]}


def _write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*VIDEO_CODEC_FOURCC), float(fps), (w, h))
    if not writer.isOpened():
        raise ContactkitError(f"{path}: OpenCV cannot open an {VIDEO_CODEC_FOURCC} writer")
    try:
        for f in frames:
            if f.shape[:2] != (h, w):
                raise ContactkitError(f"{path}: frames change size within an episode ({f.shape[:2]} vs {(h, w)})")
            writer.write(np.ascontiguousarray(f[..., ::-1]))
    finally:
        writer.release()


def _table(columns: dict[str, Any]):
    import pyarrow as pa

    arrays = {}
    for name, values in columns.items():
        v = np.asarray(values)
        if v.ndim == 2:
            arrays[name] = pa.array(list(v), type=pa.list_(pa.from_numpy_dtype(v.dtype)))
        else:
            arrays[name] = pa.array(v)
    return pa.table(arrays)


def _features(views: dict[str, tuple[int, int]], n_state: int, fps: int, v3: bool) -> dict:
    feats: dict[str, Any] = {}
    for key, (h, w) in views.items():
        info = {"video.height": h, "video.width": w, "video.codec": VIDEO_CODEC_NAME, "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}
        feats[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"], "info": info}
        if v3:
            feats[key]["fps"] = fps
    J = n_state - 1
    feats["observation.state"] = {"dtype": "float32", "shape": [n_state],
                                  "names": [f"joint_{i}" for i in range(J)] + ["gripper_width"]}
    feats["action"] = {"dtype": "float32", "shape": [n_state],
                       "names": [f"delta_joint_{i}" for i in range(J)] + ["gripper_close"]}
    for name, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                     ("index", "int64"), ("task_index", "int64")):
        feats[name] = {"dtype": dt, "shape": [1], "names": None}
    if v3:
        for f in feats.values():
            if f["dtype"] != "video":
                f["fps"] = fps
    return feats


def export_lerobot(dataset_dir: Path, out_dir: Path, format: str = DEFAULT_FORMAT, fps: int | None = None,
                   tactile_views: bool = False, robot_type: str = "panda_gelsight",
                   splits: list[str] | None = None, overwrite: bool = False) -> dict:
    """Write a ``shear`` shard dataset as a LeRobot dataset; returns ``meta/info.json``'s content.

    Args:
        dataset_dir: a ``datasets/shear`` directory (manifest.json + shards/).
        out_dir: the LeRobot dataset root; must be empty or absent (or ``overwrite``).
        format: ``v3.0`` (shared files, the default) or ``v2.1`` (per-episode files).
        fps: frames per second; default the median step interval of the first episode, rounded.
        tactile_views: also export the raw GelSight frames as video features.
        splits: the shard splits to export (default all; LeRobot's ``splits``
            then gives each its episode range, they are exported split by split).
    """
    if format not in FORMATS:
        raise ContactkitError(f"--format {format!r}: use one of {', '.join(FORMATS)}")
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    manifest = read_manifest(dataset_dir)
    if manifest.get("kind") != "shear":
        raise ContactkitError(f"{dataset_dir}: dataset kind is {manifest.get('kind')!r}; export-lerobot needs kind shear")
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise ContactkitError(f"{out_dir}: not empty; choose a fresh OUT_DIR (or pass --overwrite)")
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    import pyarrow.parquet as pq

    sec = manifest.get("shear") or {}
    ep_meta = sec.get("episodes") or {}
    v3 = format == "v3.0"
    slots = {"observation.images.scene": "image_scene", "observation.images.wrist": "image_wrist"}
    if tactile_views:
        slots |= {"observation.images.tactile_left": "tactile_left",
                  "observation.images.tactile_right": "tactile_right"}
    tasks: dict[str, int] = {}
    episodes_rows, stats_rows, split_ranges = [], [], {}
    views: dict[str, tuple[int, int]] = {}
    n_state = None
    index = 0
    v3_data, v3_video_frames = [], {k: [] for k in slots}
    for split, ep_id, samples in iter_episodes(dataset_dir, splits):
        e = len(episodes_rows)
        if fps is None:
            dt = np.diff([int(s["t_ns"]) for s in samples])
            fps = int(round(1e9 / float(np.median(dt)))) if len(dt) else 10
            if fps < 1:
                raise ContactkitError(f"{ep_id}: step interval too long for an integer fps; pass --fps")
        language = ep_meta.get(ep_id, {}).get("language") or ep_meta.get(ep_id, {}).get("task") or ep_id
        task_index = tasks.setdefault(language, len(tasks))
        n = len(samples)
        state = np.stack([np.r_[s["joint_position"], s["gripper_width"]] for s in samples]).astype(np.float32)
        action = np.stack([s["action"] for s in samples]).astype(np.float32)
        if n_state is None:
            n_state = state.shape[1]
        elif state.shape[1] != n_state or action.shape[1] != n_state:
            raise ContactkitError(f"{ep_id}: state/action sizes differ from the first episode's ({n_state})")
        cols = {
            "observation.state": state, "action": action,
            "timestamp": (np.arange(n) / fps).astype(np.float32),
            "frame_index": np.arange(n, dtype=np.int64),
            "episode_index": np.full(n, e, np.int64),
            "index": np.arange(index, index + n, dtype=np.int64),
            "task_index": np.full(n, task_index, np.int64),
        }
        st = {k: _stats(v) for k, v in cols.items()}
        for key, field in slots.items():
            frames = [s[field] for s in samples]
            views.setdefault(key, frames[0].shape[:2])
            st[key] = _image_stats(frames)
            if v3:
                v3_video_frames[key].append(frames)
            else:
                chunk = e // CHUNK_SIZE
                _write_video(out_dir / f"videos/chunk-{chunk:03d}/{key}/episode_{e:06d}.mp4", frames, fps)
        row = {"episode_index": e, "tasks": [language], "length": n, "episode_id": ep_id, "split": split}
        if v3:
            v3_data.append(cols)
        else:
            path = out_dir / f"data/chunk-{e // CHUNK_SIZE:03d}/episode_{e:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(_table(cols), path)
        episodes_rows.append(row)
        stats_rows.append({"episode_index": e, "stats": st})
        lo, _ = split_ranges.get(split, (e, e))
        split_ranges[split] = (lo, e + 1)
        index += n
    if not episodes_rows:
        raise ContactkitError(f"{dataset_dir}: no samples to export")

    info = {
        "codebase_version": format, "robot_type": robot_type,
        "total_episodes": len(episodes_rows), "total_frames": index, "total_tasks": len(tasks),
        "total_videos": len(episodes_rows) * len(slots) if not v3 else len(slots),
        "total_chunks": (len(episodes_rows) - 1) // CHUNK_SIZE + 1, "chunks_size": CHUNK_SIZE, "fps": fps,
        "splits": {s: f"{a}:{b}" for s, (a, b) in split_ranges.items()},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": _features(views, n_state, fps, v3),
        "contactkit": {"source_manifest_sha256": manifest_hash(dataset_dir), "kind": "shear",
                       "shear": {k: v for k, v in sec.items() if k != "episodes"}},
    }
    meta = out_dir / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    if v3:
        _write_v3(out_dir, info, v3_data, v3_video_frames, episodes_rows, stats_rows, tasks, fps)
    else:
        (meta / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                  for t, i in tasks.items()))
        (meta / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in episodes_rows))
        (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(r) + "\n" for r in stats_rows))
    (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    return info


def _aggregate(stats_rows: list[dict]) -> dict:
    """Dataset-wide stats from per-episode ones (count-weighted mean, pooled variance)."""
    out = {}
    for key in stats_rows[0]["stats"]:
        per = [r["stats"][key] for r in stats_rows]
        c = np.array([p["count"][0] for p in per], np.float64)
        mean = np.array([p["mean"] for p in per], np.float64)
        var = np.array([p["std"] for p in per], np.float64) ** 2
        shape = (-1,) + (1,) * (mean.ndim - 1)
        w = c.reshape(shape) / c.sum()
        m = (w * mean).sum(0)
        v = (w * (var + (mean - m) ** 2)).sum(0)
        out[key] = {"min": np.min([p["min"] for p in per], 0).tolist(), "max": np.max([p["max"] for p in per], 0).tolist(),
                    "mean": m.tolist(), "std": np.sqrt(v).tolist(), "count": [int(c.sum())]}
    return out


def _write_v3(out_dir: Path, info: dict, data: list[dict], video_frames: dict[str, list], episodes_rows: list[dict],
              stats_rows: list[dict], tasks: dict[str, int], fps: int) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    info["data_files_size_in_mb"] = 100
    info["video_files_size_in_mb"] = 500
    info.pop("total_chunks", None)
    info.pop("total_videos", None)
    merged = {k: np.concatenate([d[k] for d in data]) for k in data[0]}
    path = out_dir / "data/chunk-000/file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(_table(merged), path)
    for key, per_episode in video_frames.items():
        _write_video(out_dir / f"videos/{key}/chunk-000/file-000.mp4", [f for ep in per_episode for f in ep], fps)
    rows: dict[str, list] = {"episode_index": [], "tasks": [], "length": [], "data/chunk_index": [],
                             "data/file_index": [], "dataset_from_index": [], "dataset_to_index": []}
    start = 0
    frame0 = 0
    for r in episodes_rows:
        rows["episode_index"].append(r["episode_index"])
        rows["tasks"].append(r["tasks"])
        rows["length"].append(r["length"])
        rows["data/chunk_index"].append(0)
        rows["data/file_index"].append(0)
        rows["dataset_from_index"].append(start)
        rows["dataset_to_index"].append(start + r["length"])
        for key in video_frames:
            rows.setdefault(f"videos/{key}/chunk_index", []).append(0)
            rows.setdefault(f"videos/{key}/file_index", []).append(0)
            rows.setdefault(f"videos/{key}/from_timestamp", []).append(frame0 / fps)
            rows.setdefault(f"videos/{key}/to_timestamp", []).append((frame0 + r["length"]) / fps)
        rows.setdefault("meta/episodes/chunk_index", []).append(0)
        rows.setdefault("meta/episodes/file_index", []).append(0)
        start += r["length"]
        frame0 += r["length"]
    for srow in stats_rows:
        for feat, st in srow["stats"].items():
            for name, value in st.items():
                rows.setdefault(f"stats/{feat}/{name}", []).append(np.asarray(value, np.float64).ravel().tolist()
                                                                  if name != "count" else value)
    path = out_dir / "meta/episodes/chunk-000/file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(rows), path)
    # tasks.parquet: pandas reads "task" back as the index (LeRobot looks tasks up by string).
    names = sorted(tasks, key=tasks.get)
    table = pa.table({"task_index": pa.array([tasks[t] for t in names], pa.int64()), "task": pa.array(names)})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(table, out_dir / "meta/tasks.parquet")
    (out_dir / "meta/stats.json").write_text(json.dumps(_aggregate(stats_rows), indent=4) + "\n")
