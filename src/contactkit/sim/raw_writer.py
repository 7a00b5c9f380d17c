"""Writer of raw episodes in the pipeline's input contract (docs/raw-format.md).

Simulators (and test fixtures) describe what a lab would record — F/T
wrenches, robot poses, joint states, camera clouds and images, Photoneo
scans, GelSight videos — and :class:`RawEpisodeWriter` puts it on disk the
way the lab's recorders would: a ROS 2 MCAP log written with the official
``mcap_ros2`` writer (or a rosbag2 directory of split MCAP files), PLY scans
written with ``plyfile`` in the scanner's units, MP4 + CSV GelSight videos
written with OpenCV, object and environment meshes as binary PLY written with
``trimesh``, and ``episode.yaml``.

Everything streams to disk; nothing holds a whole log in memory. The writer
writes what it is given (NaN wrenches, decreasing stamps): it is also how the
tests produce bad episodes for ingest to reject.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from contactkit.errors import ContactkitError
from contactkit.geometry.transforms import matrix_to_quat
from contactkit.pipeline.sources.meta import DEFAULT_TOPICS, EPISODE_ID_RE, SCHEMA_VERSION, to_plain
from contactkit.sim.ros2_msgs import POINTFIELD_FLOAT32, msgdef

__all__ = ["RawEpisodeWriter", "DEFAULT_TOPICS", "SCHEMA_VERSION", "to_plain"]

_SCAN_SCALE = {"mm": 1000.0, "m": 1.0}  # metres -> file units


def _yaml_dumper():
    import yaml

    class Dumper(yaml.SafeDumper):
        pass

    def represent_list(dumper, data):
        # Numbers (matrix rows, bias vectors) on one line; nested lists stay block style,
        # so a 4x4 pose reads as four rows.
        flow = all(isinstance(v, (int, float, bool, str)) or v is None for v in data)
        return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)

    Dumper.add_representer(list, represent_list)
    return Dumper


def _header(t_ns: int, frame_id: str) -> dict:
    t_ns = int(t_ns)
    return {"stamp": {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}, "frame_id": frame_id}


def _pose_msg(X: np.ndarray) -> dict:
    X = np.asarray(X, dtype=np.float64)
    if X.shape != (4, 4):
        raise ContactkitError(f"pose must be a 4x4 matrix, got shape {X.shape}")
    q = matrix_to_quat(X[:3, :3])
    p = X[:3, 3]
    return {
        "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


class RawEpisodeWriter:
    """Writes one raw episode directory ``<root>/<episode_id>/`` (context manager).

    meta: the ``episode.yaml`` content except ``schema_version`` and
    ``episode_id`` (kind, task, tool, language, calibration, topics...);
    numpy arrays are accepted and written as nested lists.

    Keyword-only extras (not in the basic contract of the shared API):
    ``log_format="mcap"`` writes ``log.mcap``; ``"rosbag2"`` writes a
    ``log/`` directory with ``metadata.yaml`` and ``log_<i>.mcap`` splits,
    a new split whenever the current one passes ``split_bytes``.
    """

    def __init__(
        self,
        root: Path,
        episode_id: str,
        meta: dict,
        *,
        log_format: str = "mcap",
        split_bytes: int = 64 * 1024 * 1024,
    ) -> None:
        from mcap_ros2.writer import Writer  # noqa: F401  (fail early if missing)

        if not EPISODE_ID_RE.match(episode_id):
            raise ContactkitError(f"episode id {episode_id!r} must match [A-Za-z0-9_-]+")
        if log_format not in ("mcap", "rosbag2"):
            raise ContactkitError(f"log_format must be 'mcap' or 'rosbag2', got {log_format!r}")
        self.dir = Path(root) / episode_id
        if self.dir.exists() and any(self.dir.iterdir()):
            raise ContactkitError(f"{self.dir} already exists and is not empty; pick a fresh root")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.episode_id = episode_id
        self.meta = to_plain(dict(meta))
        self.topics = {**DEFAULT_TOPICS, **self.meta.get("topics", {})}
        self._log_format = log_format
        self._split_bytes = int(split_bytes)
        self._splits: list[dict] = []  # rosbag2: per split file stats
        self._topic_types: dict[str, str] = {}
        self._topic_counts: dict[str, int] = {}
        self._file = None
        self._writer = None
        self._schemas: dict[str, Any] = {}
        self._closed = False
        self._open_log()

    # -- MCAP plumbing -------------------------------------------------------------

    def _open_log(self) -> None:
        from mcap_ros2.writer import Writer

        if self._log_format == "mcap":
            path = self.dir / "log.mcap"
        else:
            (self.dir / "log").mkdir(exist_ok=True)
            path = self.dir / "log" / f"log_{len(self._splits)}.mcap"
            self._splits.append({"path": path.name, "t0": None, "t1": None, "count": 0})
        self._file = open(path, "wb")
        # Splits are cut on the file size, which grows a chunk at a time: keep
        # chunks well under the split size so splits come out near it.
        chunk = 1 << 20 if self._log_format == "mcap" else max(1024, min(1 << 20, self._split_bytes // 4))
        self._writer = Writer(self._file, chunk_size=chunk)
        self._schemas = {}

    def _close_log(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._file.close()
            self._writer = None
            self._file = None

    def _write(self, topic: str, datatype: str, msg: dict, t_ns: int) -> None:
        if self._closed:
            raise ContactkitError(f"{self.dir}: writer is closed")
        if (
            self._log_format == "rosbag2"
            and self._splits[-1]["count"] > 0
            and self._file.tell() >= self._split_bytes
        ):
            self._close_log()
            self._open_log()
        schema = self._schemas.get(datatype)
        if schema is None:
            schema = self._writer.register_msgdef(datatype, msgdef(datatype))
            self._schemas[datatype] = schema
        t_ns = int(t_ns)
        # log time = the stamp: deterministic files, and what a recorder on a
        # synchronised clock would log.
        self._writer.write_message(topic, schema, msg, log_time=t_ns, publish_time=t_ns)
        self._topic_types[topic] = datatype
        self._topic_counts[topic] = self._topic_counts.get(topic, 0) + 1
        if self._log_format == "rosbag2":
            s = self._splits[-1]
            s["count"] += 1
            s["t0"] = t_ns if s["t0"] is None else min(s["t0"], t_ns)
            s["t1"] = t_ns if s["t1"] is None else max(s["t1"], t_ns)

    # -- robot streams -------------------------------------------------------------

    def wrench(self, t_ns: int, w_F) -> None:
        """/ft/wrench: (6,) [fx, fy, fz, tx, ty, tz] N, N·m in F, raw (bias NOT removed)."""
        w = [float(v) for v in np.asarray(w_F, dtype=np.float64).reshape(6)]
        msg = {
            "header": _header(t_ns, "F"),
            "wrench": {
                "force": {"x": w[0], "y": w[1], "z": w[2]},
                "torque": {"x": w[3], "y": w[4], "z": w[5]},
            },
        }
        self._write(self.topics["wrench"], "geometry_msgs/msg/WrenchStamped", msg, t_ns)

    def ft_env_wrench(self, t_ns: int, w_A) -> None:
        """/ft_env/wrench: (6,) [fx, fy, fz, tx, ty, tz] N, N·m the outside exerts on the body on the
        environment F/T sensor, in its frame A about A's origin, raw (``calibration.ft_env.bias`` NOT removed)."""
        w = [float(v) for v in np.asarray(w_A, dtype=np.float64).reshape(6)]
        msg = {
            "header": _header(t_ns, "A"),
            "wrench": {
                "force": {"x": w[0], "y": w[1], "z": w[2]},
                "torque": {"x": w[3], "y": w[4], "z": w[5]},
            },
        }
        self._write(self.topics["ft_env_wrench"], "geometry_msgs/msg/WrenchStamped", msg, t_ns)

    def ee_pose(self, t_ns: int, X_WE) -> None:
        """/robot/ee_pose: measured X_WE (4x4, metres) as PoseStamped in W."""
        msg = {"header": _header(t_ns, "W"), "pose": _pose_msg(X_WE)}
        self._write(self.topics["ee_pose"], "geometry_msgs/msg/PoseStamped", msg, t_ns)

    def ee_command(self, t_ns: int, X_WE) -> None:
        """/robot/ee_command: commanded X_WE (4x4, metres) as PoseStamped in W."""
        msg = {"header": _header(t_ns, "W"), "pose": _pose_msg(X_WE)}
        self._write(self.topics["ee_command"], "geometry_msgs/msg/PoseStamped", msg, t_ns)

    def joint_states(self, t_ns, names, position, velocity=None, effort=None) -> None:
        """/robot/joint_states: names (J,), position (J,) rad, velocity rad/s, effort N·m."""
        msg = {
            "header": _header(t_ns, ""),
            "name": [str(n) for n in names],
            "position": [float(v) for v in position],
            "velocity": [] if velocity is None else [float(v) for v in velocity],
            "effort": [] if effort is None else [float(v) for v in effort],
        }
        self._write(self.topics["joint_states"], "sensor_msgs/msg/JointState", msg, t_ns)

    def grasped(self, t_ns, value: bool) -> None:
        """/gripper/grasped std_msgs/msg/Bool (no header: the log time is the stamp)."""
        self._write(self.topics["grasped"], "std_msgs/msg/Bool", {"data": bool(value)}, t_ns)

    def gripper_width(self, t_ns, width_m: float) -> None:
        """/gripper/width std_msgs/msg/Float64, metres (no header)."""
        self._write(self.topics["gripper_width"], "std_msgs/msg/Float64", {"data": float(width_m)}, t_ns)

    # -- cameras ---------------------------------------------------------------------

    def camera_points(self, name, t_ns, points_C) -> None:
        """/camera/<name>/points PointCloud2 (float32 x, y, z).

        points_C: (N, 3) float32 metres in the camera's optical frame, or an
        organised (H, W, 3) cloud; NaN marks missing returns.
        """
        p = np.asarray(points_C, dtype=np.float32)
        if p.ndim == 2:
            p = p[None]
        if p.ndim != 3 or p.shape[-1] != 3:
            raise ContactkitError(f"camera {name}: points must be (N, 3) or (H, W, 3), got {p.shape}")
        h, w = p.shape[:2]
        msg = {
            "header": _header(t_ns, name),
            "height": h,
            "width": w,
            "fields": [
                {"name": c, "offset": 4 * i, "datatype": POINTFIELD_FLOAT32, "count": 1}
                for i, c in enumerate("xyz")
            ],
            "is_bigendian": False,
            "point_step": 12,
            "row_step": 12 * w,
            "data": np.ascontiguousarray(p, dtype="<f4").tobytes(),
            "is_dense": bool(np.all(np.isfinite(p))),
        }
        self._write(f"/camera/{name}/points", "sensor_msgs/msg/PointCloud2", msg, t_ns)

    def _image(self, topic: str, frame: str, t_ns: int, rgb, compressed: bool) -> None:
        img = np.asarray(rgb)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ContactkitError(f"{topic}: image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
        if compressed:
            import cv2

            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95])
            if not ok:
                raise ContactkitError(f"{topic}: JPEG encoding failed")
            # image_transport's format string for a JPEG of an rgb8 image.
            msg = {"header": _header(t_ns, frame), "format": "rgb8; jpeg compressed bgr8", "data": buf.tobytes()}
            self._write(topic + "/compressed", "sensor_msgs/msg/CompressedImage", msg, t_ns)
        else:
            h, w = img.shape[:2]
            msg = {
                "header": _header(t_ns, frame),
                "height": h,
                "width": w,
                "encoding": "rgb8",
                "is_bigendian": 0,
                "step": 3 * w,
                "data": np.ascontiguousarray(img).tobytes(),
            }
            self._write(topic, "sensor_msgs/msg/Image", msg, t_ns)

    def camera_image(self, name, t_ns, rgb, compressed=False) -> None:
        """/camera/<name>/image (rgb8) or /camera/<name>/image/compressed (jpeg).

        rgb: (H, W, 3) uint8 RGB.
        """
        self._image(f"/camera/{name}/image", name, t_ns, rgb, compressed)

    def camera_depth(self, name, t_ns, depth_m) -> None:
        """/camera/<name>/depth Image 32FC1: depth_m (H, W) float32 metres (NaN = none)."""
        d = np.asarray(depth_m, dtype="<f4")
        if d.ndim != 2:
            raise ContactkitError(f"camera {name}: depth must be (H, W), got {d.shape}")
        h, w = d.shape
        msg = {
            "header": _header(t_ns, name),
            "height": h,
            "width": w,
            "encoding": "32FC1",
            "is_bigendian": 0,
            "step": 4 * w,
            "data": np.ascontiguousarray(d).tobytes(),
        }
        self._write(f"/camera/{name}/depth", "sensor_msgs/msg/Image", msg, t_ns)

    def gelsight_image(self, side, t_ns, rgb) -> None:
        """/gelsight/<side>/image Image rgb8: rgb (H, W, 3) uint8."""
        self._image(f"/gelsight/{side}/image", f"gelsight_{side}", t_ns, rgb, False)

    # -- files beside the log ----------------------------------------------------------

    def scan(self, t_ns, points_S, normals=None, colors=None, binary=True) -> Path:
        """scans/<t_ns>.ply in ``calibration.scanner.units`` (default mm).

        points_S: (N, 3) or organised (H, W, 3) metres in the scanner frame S,
        NaN for missing returns; normals: same shape, unit vectors; colors:
        same shape uint8 RGB. Returns the file's path.
        """
        from plyfile import PlyData, PlyElement

        units = self.meta.get("calibration", {}).get("scanner", {}).get("units", "mm")
        if units not in _SCAN_SCALE:
            raise ContactkitError(f"scanner units must be 'mm' or 'm', got {units!r}")
        p = np.asarray(points_S, dtype=np.float64).reshape(-1, 3) * _SCAN_SCALE[units]
        fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
        cols = [p[:, 0], p[:, 1], p[:, 2]]
        if normals is not None:
            n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
            fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
            cols += [n[:, 0], n[:, 1], n[:, 2]]
        if colors is not None:
            c = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
            fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
            cols += [c[:, 0], c[:, 1], c[:, 2]]
        vertex = np.empty(len(p), dtype=fields)
        for (name, _), col in zip(fields, cols):
            vertex[name] = col
        (self.dir / "scans").mkdir(exist_ok=True)
        path = self.dir / "scans" / f"{int(t_ns)}.ply"
        PlyData([PlyElement.describe(vertex, "vertex")], text=not binary).write(str(path))
        return path

    def gelsight_video(self, side, frames, t_ns) -> None:
        """gelsight/<side>.mp4 (mp4v) + gelsight/<side>.csv (``frame,t_ns``).

        frames: (N, H, W, 3) uint8 RGB array or an iterable of (H, W, 3)
        frames (streamed, never collected); t_ns: (N,) int64 stamps.
        """
        import cv2

        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        # The container only stores a nominal rate (the CSV has the real stamps);
        # MPEG-4 refuses time bases finer than 1/65535 s.
        fps = 1e9 / float(np.median(np.diff(t))) if len(t) > 1 else 25.0
        fps = float(np.clip(fps, 1.0, 1000.0))
        out = self.dir / "gelsight"
        out.mkdir(exist_ok=True)
        video = None
        n = 0
        try:
            for frame in frames:
                frame = np.asarray(frame)
                if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
                    raise ContactkitError(f"gelsight {side}: frames must be (H, W, 3) uint8, got {frame.shape}")
                if video is None:
                    h, w = frame.shape[:2]
                    video = cv2.VideoWriter(str(out / f"{side}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
                    if not video.isOpened():
                        raise ContactkitError(f"gelsight {side}: OpenCV cannot open an mp4v writer")
                video.write(np.ascontiguousarray(frame[..., ::-1]))
                n += 1
        finally:
            if video is not None:
                video.release()
        if n != len(t):
            raise ContactkitError(f"gelsight {side}: {n} frames but {len(t)} stamps")
        with open(out / f"{side}.csv", "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(["frame", "t_ns"])
            wr.writerows([i, int(ti)] for i, ti in enumerate(t))

    def mesh(self, name: str, vertices, faces) -> str:
        """meshes/<name>.ply: a closed triangle mesh (vertices (V, 3) m, faces (F, 3) wound outwards) as
        binary PLY written by trimesh. Returns its path relative to the episode (``meshes/<name>.ply``),
        what ``episode.yaml``'s ``object.mesh`` / ``environment.mesh`` name."""
        import trimesh

        if not EPISODE_ID_RE.match(name):
            raise ContactkitError(f"mesh name {name!r} must match [A-Za-z0-9_-]+")
        (self.dir / "meshes").mkdir(exist_ok=True)
        m = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
        (self.dir / "meshes" / f"{name}.ply").write_bytes(m.export(file_type="ply", encoding="binary"))
        return f"meshes/{name}.ply"

    def truth(self, name: str, **arrays) -> None:
        """truth/<name>.npz: simulator ground truth (ignored by ingest)."""
        (self.dir / "truth").mkdir(exist_ok=True)
        np.savez_compressed(self.dir / "truth" / f"{name}.npz", **{k: np.asarray(v) for k, v in arrays.items()})

    def truth_json(self, name: str, obj) -> None:
        """truth/<name>.json: simulator ground truth as JSON (ignored by ingest)."""
        (self.dir / "truth").mkdir(exist_ok=True)
        (self.dir / "truth" / f"{name}.json").write_text(json.dumps(to_plain(obj), indent=1, sort_keys=True))

    # -- finishing -------------------------------------------------------------------------

    def _write_rosbag2_metadata(self) -> None:
        import yaml

        t0 = min((s["t0"] for s in self._splits if s["t0"] is not None), default=0)
        t1 = max((s["t1"] for s in self._splits if s["t1"] is not None), default=0)
        info = {
            "version": 5,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": t1 - t0},
            "starting_time": {"nanoseconds_since_epoch": t0},
            "message_count": sum(self._topic_counts.values()),
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": topic,
                        "type": self._topic_types[topic],
                        "serialization_format": "cdr",
                        "offered_qos_profiles": "",
                    },
                    "message_count": count,
                }
                for topic, count in sorted(self._topic_counts.items())
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [s["path"] for s in self._splits],
            "files": [
                {
                    "path": s["path"],
                    "starting_time": {"nanoseconds_since_epoch": s["t0"] or 0},
                    "duration": {"nanoseconds": (s["t1"] or 0) - (s["t0"] or 0)},
                    "message_count": s["count"],
                }
                for s in self._splits
            ],
        }
        with open(self.dir / "log" / "metadata.yaml", "w") as f:
            yaml.safe_dump({"rosbag2_bagfile_information": info}, f, sort_keys=False)

    def close(self) -> Path:
        """Finish the MCAP, write episode.yaml; returns the episode directory."""
        import yaml

        if self._closed:
            return self.dir
        self._close_log()
        if self._log_format == "rosbag2":
            self._write_rosbag2_metadata()
        doc = {"schema_version": SCHEMA_VERSION, "episode_id": self.episode_id, **self.meta}
        with open(self.dir / "episode.yaml", "w") as f:
            yaml.dump(doc, f, Dumper=_yaml_dumper(), sort_keys=False)
        self._closed = True
        return self.dir

    def __enter__(self) -> "RawEpisodeWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            # Leave no episode.yaml behind: a half-written episode must not look valid.
            self._close_log()
            self._closed = True

