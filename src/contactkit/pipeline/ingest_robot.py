"""Ingest of ``kind: robot`` raw episodes: the MCAP log, Photoneo scans and GelSight videos.

The robot ingester of :mod:`contactkit.pipeline.ingest` (registered there as a lazy entry, imported
on the first robot episode). It writes the episode group of docs/data-layout.md: SI units, F/T bias
removed, wrench in F, camera clouds and scans moved to world, non-finite points dropped and counted,
images one frame per chunk.

It streams: MCAP messages are decoded one at a time and appended to zarr
arrays in bounded batches (``image_batch_mb`` over all streams together), so a
log of any size ingests in bounded memory. The exception is ``ee_pose``,
held in memory (128 bytes a sample) because wrist-camera clouds need
``X_WE`` at their stamps wherever they sit in the log.
"""

from __future__ import annotations

import os
import re
from typing import Any, Callable

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.geometry.transforms import (
    make_pose,
    quat_to_matrix,
    interpolate_poses,
    transform_points,
    transform_vectors,
)
from contactkit.pipeline.ingest import IngestContext, register_ingester
from contactkit.pipeline.sources.gelsight import iter_video_frames, read_frame_times
from contactkit.pipeline.sources.mcap_log import (
    LogMessage,
    McapLog,
    depth_from_msg,
    points_from_msg,
    pose_from_msg,
    rgb_from_compressed_msg,
    rgb_from_image_msg,
    stamp_ns,
    wrench_from_msg,
)
from contactkit.pipeline.sources.limits import check_dir
from contactkit.pipeline.sources.meta import meta_pose, time_offset_ns
from contactkit.pipeline.sources.mesh import read_mesh
from contactkit.pipeline.sources.ply import read_scan

__all__ = ["ingest_robot"]

_POINTS_CHUNK = 1 << 16  # rows per chunk of ragged point arrays (768 KiB of float32 xyz)
_T_CHUNK = 1 << 16


# ---------------------------------------------------------------------------
# Bounded-memory writers of stream groups


class _Budget:
    """Bytes buffered over all sinks; past the limit every sink flushes."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.used = 0
        self.sinks: list[Any] = []

    def add(self, nbytes: int) -> None:
        self.used += nbytes
        if self.used > self.limit:
            for sink in self.sinks:
                sink.flush()
            self.used = 0


class _Sink:
    """One stream group: ``t`` plus fixed-shape arrays, appended in batches.

    arrays: name -> (dtype, item shape or None if taken from the first item,
    chunk rows or None for about 1 MiB chunks). Rejects stamps that do not
    strictly increase and items whose shape changes.
    """

    def __init__(
        self, group, name: str, arrays: dict, attrs: dict, budget: _Budget, label: str,
        empty_shapes: dict[str, tuple] | None = None,
    ) -> None:
        self.g = group.create_group(name)
        self.g.attrs.update(attrs)
        self.name, self.label, self.budget = name, label, budget
        self.spec = arrays
        # item shapes to use when a stream ends without any item to take them from
        self.empty_shapes = empty_shapes or {}
        self.shapes: dict[str, tuple | None] = {k: v[1] for k, v in arrays.items()}
        self.arrays: dict[str, Any] = {}
        self.t: list[int] = []
        self.buf: dict[str, list] = {k: [] for k in arrays}
        self.last_t: int | None = None
        self.count = 0
        budget.sinks.append(self)

    def add(self, t_ns: int, **items: np.ndarray) -> None:
        if self.last_t is not None and t_ns <= self.last_t:
            raise EpisodeError(
                f"{self.label}: timestamps are not strictly increasing ({self.last_t} then {t_ns} ns)"
            )
        self.last_t = t_ns
        nbytes = 8
        for k, v in items.items():
            v = np.asarray(v, dtype=self.spec[k][0])
            if self.shapes[k] is None:
                self.shapes[k] = v.shape
            elif v.shape != self.shapes[k]:
                raise EpisodeError(f"{self.label}: {k} shape changed from {self.shapes[k]} to {v.shape} at t={t_ns} ns")
            self.buf[k].append(v)
            nbytes += v.nbytes
        self.t.append(t_ns)
        self.count += 1
        self.budget.add(nbytes)

    def _array(self, name: str, dtype, item_shape: tuple, chunk_rows: int | None):
        if name not in self.arrays:
            item_bytes = max(1, int(np.prod(item_shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
            rows = chunk_rows or max(1, (1 << 20) // item_bytes)
            self.arrays[name] = self.g.create_array(
                name, shape=(0, *item_shape), chunks=(rows, *item_shape), dtype=dtype
            )
        return self.arrays[name]

    def flush(self, final: bool = False) -> None:
        # Arrays are created on the first flush with data (item shapes come from the
        # first item), or empty at the end for a stream without messages.
        if not self.t and not (final and not self.arrays):
            return
        self._array("t", np.int64, (), _T_CHUNK).append(np.asarray(self.t, dtype=np.int64), axis=0)
        for k, (dtype, _, rows) in self.spec.items():
            shape = self.shapes[k] if self.shapes[k] is not None else self.empty_shapes.get(k, ())
            arr = self._array(k, dtype, shape, rows)
            if self.buf[k]:
                arr.append(np.stack(self.buf[k]), axis=0)
            self.buf[k] = []
        self.t = []

    def finish(self) -> int:
        self.flush(final=True)
        return self.count


class _RaggedSink:
    """A ragged cloud stream: ``t`` [K], ``points`` [M,3], ``offsets`` [K+1],
    optional ``normals`` / ``colors``; counts dropped non-finite points."""

    def __init__(self, group, name: str, attrs: dict, budget: _Budget, label: str) -> None:
        self.g = group.create_group(name)
        self.g.attrs.update(attrs)
        self.name, self.label, self.budget = name, label, budget
        self.arrays: dict[str, Any] = {}
        self.t: list[int] = []
        self.offsets = [0]  # K+1 ints: small, kept whole
        self.buf: dict[str, list] = {"points": [], "normals": [], "colors": []}
        self.has: dict[str, bool] | None = None
        self.last_t: int | None = None
        self.dropped = 0
        budget.sinks.append(self)

    def add(self, t_ns: int, points: np.ndarray, normals=None, colors=None, dropped: int = 0) -> None:
        if self.last_t is not None and t_ns <= self.last_t:
            raise EpisodeError(
                f"{self.label}: timestamps are not strictly increasing ({self.last_t} then {t_ns} ns)"
            )
        self.last_t = t_ns
        has = {"normals": normals is not None, "colors": colors is not None}
        if self.has is None:
            self.has = has
        elif has != self.has:
            raise EpisodeError(f"{self.label}: cloud at t={t_ns} ns has different fields (normals/colors) than the first")
        self.t.append(t_ns)
        self.offsets.append(self.offsets[-1] + len(points))
        self.buf["points"].append(np.asarray(points, dtype=np.float32))
        if normals is not None:
            self.buf["normals"].append(np.asarray(normals, dtype=np.float32))
        if colors is not None:
            self.buf["colors"].append(np.asarray(colors, dtype=np.uint8))
        self.dropped += int(dropped)
        self.budget.add(8 + sum(a[-1].nbytes for a in self.buf.values() if a))

    def _array(self, name: str, dtype, item_shape: tuple, rows: int):
        if name not in self.arrays:
            self.arrays[name] = self.g.create_array(name, shape=(0, *item_shape), chunks=(rows, *item_shape), dtype=dtype)
        return self.arrays[name]

    def flush(self, final: bool = False) -> None:
        if not self.t and not (final and not self.arrays):
            return
        self._array("t", np.int64, (), _T_CHUNK).append(np.asarray(self.t, dtype=np.int64), axis=0)
        dtypes = {"points": np.float32, "normals": np.float32, "colors": np.uint8}
        for k, dtype in dtypes.items():
            if k != "points" and not (self.has or {}).get(k):
                continue
            arr = self._array(k, dtype, (3,), _POINTS_CHUNK)
            if self.buf[k]:
                arr.append(np.concatenate(self.buf[k], axis=0), axis=0)
            self.buf[k] = []
        self.t = []

    def finish(self) -> int:
        self.flush(final=True)
        off = np.asarray(self.offsets, dtype=np.int64)
        self.g.create_array("offsets", shape=off.shape, chunks=(max(1, min(len(off), _T_CHUNK)),), dtype=np.int64)[:] = off
        self.g.attrs["dropped_nonfinite"] = int(self.dropped)
        return len(self.offsets) - 1


# ---------------------------------------------------------------------------
# kind: robot

_STREAM_TYPES = {
    "wrench": "geometry_msgs/msg/WrenchStamped",
    "ee_pose": "geometry_msgs/msg/PoseStamped",
    "ee_command": "geometry_msgs/msg/PoseStamped",
    "joint_states": "sensor_msgs/msg/JointState",
    "grasped": "std_msgs/msg/Bool",
    "gripper_width": "std_msgs/msg/Float64",
    "ft_env_wrench": "geometry_msgs/msg/WrenchStamped",
}
_CAMERA_TOPIC = re.compile(r"^/camera/([A-Za-z0-9_]+)/(points|image|image/compressed|depth)$")
_GELSIGHT_TOPIC = re.compile(r"^/gelsight/(left|right)/(image|image/compressed)$")
_IMAGE_TYPES = {
    "image": "sensor_msgs/msg/Image",
    "image/compressed": "sensor_msgs/msg/CompressedImage",
    "depth": "sensor_msgs/msg/Image",
    "points": "sensor_msgs/msg/PointCloud2",
}


def _pose_matrix(v: np.ndarray, label: str, t_ns: int) -> np.ndarray:
    if not np.all(np.isfinite(v)):
        raise EpisodeError(f"{label}: non-finite pose at t={t_ns} ns")
    n = np.linalg.norm(v[3:])
    if n < 1e-6:
        raise EpisodeError(f"{label}: zero quaternion at t={t_ns} ns")
    return make_pose(quat_to_matrix(v[3:] / n), v[:3])


def _decoded(decode, msg, budget, label: str, t_ns: int) -> np.ndarray:
    """``decode(msg, budget)``; a message the decoder refuses (ValueError) is an EpisodeError at ``t_ns``."""
    try:
        return decode(msg, budget)
    except ValueError as exc:
        raise EpisodeError(f"{label}: {exc} at t={t_ns} ns") from exc


class _RobotIngest:
    """The ``robot`` ingester: MCAP streams, Photoneo scans, GelSight videos."""

    def __init__(self, ctx: IngestContext) -> None:
        self.ctx = ctx
        self.meta = ctx.meta
        self.cal = ctx.meta["calibration"]
        self.budget = _Budget(int(ctx.config["image_batch_mb"] * (1 << 20)))
        self.log = McapLog(ctx.raw_dir, ctx.budget)
        self.sinks: dict[str, Any] = {}  # store group -> sink, for streams from the log
        self.handlers: dict[str, Callable[[LogMessage], None]] = {}  # topic -> handler
        self.image_sources: dict[str, str] = {}  # store group -> topic, to refuse two sources
        self.cameras: dict[str, dict[str, str]] = {}  # camera -> {points|image|image/compressed|depth: topic}
        self.pose_t = np.zeros(0, dtype=np.int64)  # ee_pose, kept for wrist cameras
        self.pose_X = np.zeros((0, 4, 4))

    # -- planning ------------------------------------------------------------------

    def plan(self) -> None:
        channels = self.log.channels()
        topics = self.meta["topics"]
        L = self.log.label
        for key in ("wrench", "ee_pose"):
            if topics[key] not in channels:
                raise EpisodeError(f"{L}: required stream {key} (topic {topics[key]}) is missing")
        for key, dtype in _STREAM_TYPES.items():
            topic = topics[key]
            if topic in channels and channels[topic] != dtype:
                raise EpisodeError(f"{L}: {topic} has type {channels[topic]}, expected {dtype}")

        for topic, dtype in sorted(channels.items()):
            m = _CAMERA_TOPIC.match(topic)
            g = _GELSIGHT_TOPIC.match(topic)
            if m:
                name, what = m.groups()
                if name not in self.cal["cameras"]:
                    raise EpisodeError(f"{L}: {topic} has no calibration.cameras.{name} entry in episode.yaml")
                kind = what
            elif g:
                kind = g.group(2)
            else:
                continue
            if dtype != _IMAGE_TYPES[kind]:
                raise EpisodeError(f"{L}: {topic} has type {dtype}, expected {_IMAGE_TYPES[kind]}")
            if m:
                group = f"camera_{name}_{'image' if kind.startswith('image') else kind}"
            else:
                group = f"gelsight_{g.group(1)}"
            if group in self.image_sources:
                raise EpisodeError(f"{L}: {self.image_sources[group]} and {topic} both feed {group}; keep one")
            self.image_sources[group] = topic
            if m:
                self.cameras.setdefault(name, {})[kind] = topic
        for side in ("left", "right"):
            if f"gelsight_{side}" in self.image_sources and (self.ctx.raw_dir / "gelsight" / f"{side}.mp4").exists():
                raise EpisodeError(
                    f"gelsight/{side}.mp4 and topic {self.image_sources[f'gelsight_{side}']} both feed gelsight_{side}; keep one"
                )

    def _src(self, topic: str) -> str:
        return f"{self.log.label}:{topic}"

    # -- pass 1: ee_pose (kept in memory for wrist cameras) ----------------------------------

    def read_poses(self) -> None:
        topic = self.meta["topics"]["ee_pose"]
        label = f"{self.log.label}: {topic}"
        off = time_offset_ns(self.meta, "robot")
        sink = _Sink(
            self.ctx.group, "ee_pose", {"data": (np.float64, (4, 4), None)},
            {"units": "m", "frame": "W", "source": self._src(topic), "interpolation": "slerp",
             "doc": "X_WE: pose of the end effector E in world W"},
            self.budget, label,
        )
        ts, Xs = [], []
        for m in self.log.iter_messages({topic}):
            t = stamp_ns(m.msg) + off
            X = _pose_matrix(pose_from_msg(m.msg), label, t)
            sink.add(t, data=X)
            ts.append(t)
            Xs.append(X)
        if not ts:
            raise EpisodeError(f"{label}: required stream ee_pose has no messages")
        self.ctx.counts["ee_pose"] = sink.finish()
        self.pose_t = np.asarray(ts, dtype=np.int64)
        self.pose_X = np.stack(Xs)

    def X_WE_at(self, t_ns: int, label: str) -> np.ndarray:
        tol = int(self.ctx.config["pose_tolerance_ms"] * 1e6)
        if t_ns < self.pose_t[0] - tol or t_ns > self.pose_t[-1] + tol:
            raise EpisodeError(
                f"{label}: cloud at t={t_ns} ns is outside the ee_pose time range "
                f"[{self.pose_t[0]}, {self.pose_t[-1]}] ns by more than {tol} ns"
            )
        return interpolate_poses(self.pose_t, self.pose_X, np.array([t_ns]))[0]

    # -- pass 2 handlers -----------------------------------------------------------------

    def setup_handlers(self) -> None:
        topics = self.meta["topics"]
        channels = self.log.channels()
        G, B, L = self.ctx.group, self.budget, self.log.label

        t = topics["wrench"]
        bias = np.asarray(self.cal["ft"]["bias"], dtype=np.float64)
        off_ft = time_offset_ns(self.meta, "ft")
        sink = _Sink(G, "wrench", {"data": (np.float64, (6,), None)},
                     {"units": "N, N·m", "frame": "F", "source": self._src(t), "interpolation": "linear",
                      "bias_removed": bias.tolist(),
                      "doc": "[fx, fy, fz, tx, ty, tz] the environment exerts on the tool, in F about F's origin"},
                     B, f"{L}: {t}")

        def on_wrench(m, sink=sink, label=f"{L}: {t}"):
            ts = stamp_ns(m.msg) + off_ft
            w = wrench_from_msg(m.msg)
            if not np.all(np.isfinite(w)):
                raise EpisodeError(f"{label}: non-finite wrench at t={ts} ns")
            sink.add(ts, data=w - bias)

        self._add("wrench", t, sink, on_wrench)

        t = topics["ft_env_wrench"]
        if t in channels:
            fe = self.cal.get("ft_env")
            if fe is None:
                raise EpisodeError(f"{L}: {t} has no calibration.ft_env entry in episode.yaml")
            bias_env = np.asarray(fe["bias"], dtype=np.float64)
            off_env = time_offset_ns(self.meta, "ft_env")
            sink = _Sink(G, "ft_env_wrench", {"data": (np.float64, (6,), None)},
                         {"units": "N, N·m", "frame": "A", "source": self._src(t), "interpolation": "linear",
                          "bias_removed": bias_env.tolist(),
                          "doc": "[fx, fy, fz, tx, ty, tz] the outside exerts on the body mounted on the "
                                 "environment F/T sensor, in A about A's origin"},
                         B, f"{L}: {t}")

            def on_env_wrench(m, sink=sink, label=f"{L}: {t}"):
                ts = stamp_ns(m.msg) + off_env
                w = wrench_from_msg(m.msg)
                if not np.all(np.isfinite(w)):
                    raise EpisodeError(f"{label}: non-finite wrench at t={ts} ns")
                sink.add(ts, data=w - bias_env)

            self._add("ft_env_wrench", t, sink, on_env_wrench)

        off_robot = time_offset_ns(self.meta, "robot")
        t = topics["ee_command"]
        if t in channels:
            sink = _Sink(G, "ee_command", {"data": (np.float64, (4, 4), None)},
                         {"units": "m", "frame": "W", "source": self._src(t), "interpolation": "slerp",
                          "doc": "commanded X_WE"}, B, f"{L}: {t}")

            def on_command(m, sink=sink, label=f"{L}: {t}"):
                ts = stamp_ns(m.msg) + off_robot
                sink.add(ts, data=_pose_matrix(pose_from_msg(m.msg), label, ts))

            self._add("ee_command", t, sink, on_command)

        t = topics["joint_states"]
        if t in channels:
            self._joint_states(t, off_robot)

        off_grip = time_offset_ns(self.meta, "gripper")
        t = topics["grasped"]
        if t in channels:
            sink = _Sink(G, "grasped", {"data": (np.bool_, (), None)},
                         {"units": "", "frame": "", "source": self._src(t), "interpolation": "nearest"}, B, f"{L}: {t}")
            self._add("grasped", t, sink, lambda m, s=sink: s.add(m.log_time_ns + off_grip, data=bool(m.msg.data)))
        t = topics["gripper_width"]
        if t in channels:
            sink = _Sink(G, "gripper_width", {"data": (np.float64, (), None)},
                         {"units": "m", "frame": "", "source": self._src(t), "interpolation": "linear"}, B, f"{L}: {t}")
            self._add("gripper_width", t, sink, lambda m, s=sink: s.add(m.log_time_ns + off_grip, data=float(m.msg.data)))

        for name, kinds in sorted(self.cameras.items()):
            off = time_offset_ns(self.meta, f"camera_{name}")
            for kind, topic in sorted(kinds.items()):
                if kind == "points":
                    self._camera_points(name, topic, off)
                elif kind == "depth":
                    self._images(f"camera_{name}_depth", topic, off, depth_from_msg, np.float32,
                                 {"units": "m", "frame": f"camera_{name}"})
                else:
                    dec = rgb_from_compressed_msg if kind == "image/compressed" else rgb_from_image_msg
                    self._images(f"camera_{name}_image", topic, off, dec, np.uint8, {"units": "", "frame": f"camera_{name}"})
        off_gs = time_offset_ns(self.meta, "gelsight")
        for group, topic in sorted(self.image_sources.items()):
            if group.startswith("gelsight_"):
                dec = rgb_from_compressed_msg if topic.endswith("/compressed") else rgb_from_image_msg
                self._images(group, topic, off_gs, dec, np.uint8, {"units": "", "frame": group})

    def _add(self, group: str, topic: str, sink, fn) -> None:
        self.sinks[group] = sink
        self.handlers[topic] = fn

    def _joint_states(self, topic: str, off: int) -> None:
        label = f"{self.log.label}: {topic}"
        sink = _Sink(self.ctx.group, "joint_states",
                     {k: (np.float64, None, None) for k in ("position", "velocity", "effort")},
                     {"units": "rad, rad/s, N·m", "frame": "", "source": self._src(topic), "interpolation": "linear"},
                     self.budget, label, empty_shapes={k: (0,) for k in ("position", "velocity", "effort")})
        state: dict[str, Any] = {}

        def on_joints(m):
            ts = stamp_ns(m.msg) + off
            names = list(m.msg.name)
            if "names" not in state:
                state["names"] = names
                sink.g.attrs["names"] = names
            elif names != state["names"]:
                raise EpisodeError(f"{label}: joint names changed at t={ts} ns")
            J = len(names)
            arrays = {}
            for k in ("position", "velocity", "effort"):
                v = np.asarray(getattr(m.msg, k), dtype=np.float64)
                if v.size == 0:
                    v = np.full(J, np.nan)  # not reported by this robot
                elif v.shape != (J,):
                    raise EpisodeError(f"{label}: {k} has {v.size} values for {J} joints at t={ts} ns")
                arrays[k] = v
            sink.add(ts, **arrays)

        self._add("joint_states", topic, sink, on_joints)

    def _camera_points(self, name: str, topic: str, off: int) -> None:
        label = f"{self.log.label}: {topic}"
        cam = self.cal["cameras"][name]
        sink = _RaggedSink(self.ctx.group, f"camera_{name}_points",
                           {"units": "m", "frame": "W", "source": self._src(topic), "interpolation": "nearest"},
                           self.budget, label)
        X_WC = meta_pose(self.meta, "calibration", "cameras", name, "X_WC")
        X_EC = meta_pose(self.meta, "calibration", "cameras", name, "X_EC")

        def on_points(m):
            ts = stamp_ns(m.msg) + off
            p_C = _decoded(points_from_msg, m.msg, self.ctx.budget, label, ts)
            keep = np.all(np.isfinite(p_C), axis=1)
            X = X_WC if X_WC is not None else self.X_WE_at(ts, label) @ X_EC
            sink.add(ts, transform_points(X, p_C[keep]), dropped=int((~keep).sum()))

        self._add(f"camera_{name}_points", topic, sink, on_points)

    def _images(self, group: str, topic: str, off: int, decode, dtype, attrs: dict) -> None:
        label = f"{self.log.label}: {topic}"
        chunk = self.ctx.config["image_chunk"]
        empty = (0, 0) if dtype == np.float32 else (0, 0, 3)  # depth (H, W) or RGB (H, W, 3)
        sink = _Sink(self.ctx.group, group, {"data": (dtype, None, chunk)},
                     {**attrs, "source": self._src(topic), "interpolation": "nearest"}, self.budget, label,
                     empty_shapes={"data": empty})

        def on_image(m):
            ts = stamp_ns(m.msg) + off
            sink.add(ts, data=_decoded(decode, m.msg, self.ctx.budget, label, ts))

        self._add(group, topic, sink, on_image)

    def stream_log(self) -> None:
        for m in self.log.iter_messages(set(self.handlers)):
            self.handlers[m.topic](m)

    # -- files beside the log --------------------------------------------------------------

    def scans(self) -> None:
        if not os.path.lexists(self.ctx.raw_dir / "scans"):
            return
        check_dir(self.ctx.raw_dir / "scans", self.ctx.raw_dir, "scans/")
        files = sorted((self.ctx.raw_dir / "scans").glob("*.ply"))
        if not files:
            return
        stamped = []
        for p in files:
            if not re.fullmatch(r"\d+", p.stem):
                raise EpisodeError(f"scans/{p.name}: file name must be the capture time in ns (<t_ns>.ply)")
            stamped.append((int(p.stem), p))
        stamped.sort()
        X_WS = meta_pose(self.meta, "calibration", "scanner", "X_WS")
        if X_WS is None:
            raise EpisodeError("episode.yaml: scans/ present but calibration.scanner.X_WS is missing")
        units = self.cal["scanner"]["units"]
        off = time_offset_ns(self.meta, "scanner")
        sink = _RaggedSink(self.ctx.group, "scans",
                           {"units": "m", "frame": "W", "source": "scans/", "interpolation": "nearest",
                            "units_on_disk": units}, self.budget, "scans/")
        for t, p in stamped:
            scan = read_scan(p, units, label=f"scans/{p.name}", budget=self.ctx.budget, root=self.ctx.raw_dir)
            normals = None if scan.normals is None else transform_vectors(X_WS, scan.normals)
            sink.add(t + off, transform_points(X_WS, scan.points), normals, scan.colors, scan.dropped)
        self.ctx.counts["scans"] = sink.finish()
        self.ctx.dropped["scans"] = sink.dropped

    def gelsight_videos(self) -> None:
        folder = self.ctx.raw_dir / "gelsight"
        if not os.path.lexists(folder):
            return
        check_dir(folder, self.ctx.raw_dir, "gelsight/")
        videos = sorted(folder.glob("*.mp4"))
        off = time_offset_ns(self.meta, "gelsight")
        chunk = self.ctx.config["image_chunk"]
        for video in videos:
            side = video.stem
            if side not in ("left", "right"):
                raise EpisodeError(f"gelsight/{video.name}: side must be left or right")
            csv_path = folder / f"{side}.csv"
            if not os.path.lexists(csv_path):
                raise EpisodeError(f"gelsight/{video.name}: frame times gelsight/{side}.csv are missing")
            t = read_frame_times(csv_path, label=f"gelsight/{side}.csv", budget=self.ctx.budget,
                                 root=self.ctx.raw_dir) + off
            label = f"gelsight/{video.name}"
            sink = _Sink(self.ctx.group, f"gelsight_{side}", {"data": (np.uint8, None, chunk)},
                         {"units": "", "frame": f"gelsight_{side}", "source": label, "interpolation": "nearest"},
                         self.budget, f"gelsight/{side}.csv", empty_shapes={"data": (0, 0, 3)})
            n = 0
            for frame in iter_video_frames(video, label=label, budget=self.ctx.budget, root=self.ctx.raw_dir):
                if n >= len(t):
                    raise EpisodeError(f"gelsight/{side}.csv has {len(t)} rows but {label} has more frames")
                sink.add(int(t[n]), data=frame)
                n += 1
            if n != len(t):
                raise EpisodeError(f"gelsight/{side}.csv has {len(t)} rows but {label} has {n} frames")
            self.ctx.counts[f"gelsight_{side}"] = sink.finish()

    def meshes(self) -> None:
        """The object and environment meshes episode.yaml names, read and checked closed, as store groups
        ``mesh_object`` / ``mesh_environment`` (docs/raw-format.md, "Meshes")."""
        for key, pose_key in (("object", "X_WO"), ("environment", "X_WN")):
            body = self.meta.get(key)
            if body is None:
                continue
            rel = body["mesh"]
            if not os.path.lexists(self.ctx.raw_dir / rel):
                raise EpisodeError(f"{rel}: missing (episode.yaml's {key}.mesh names it)")
            mesh = read_mesh(self.ctx.raw_dir / rel, label=rel, budget=self.ctx.budget, root=self.ctx.raw_dir)
            g = self.ctx.group.create_group(f"mesh_{key}")
            g.create_array("vertices", shape=mesh.vertices.shape, dtype=np.float64)[:] = mesh.vertices
            g.create_array("faces", shape=mesh.faces.shape, dtype=np.int32)[:] = mesh.faces
            frame = "O" if key == "object" else "N"
            g.attrs.update({"name": body["name"], "file": rel, "frame": frame, "units": "m", pose_key: body[pose_key],
                            "doc": f"closed triangle mesh of the {key} in its frame {frame}"})
            self.ctx.counts[f"mesh_{key}"] = int(len(mesh.faces))

    def run(self) -> None:
        self.plan()
        self.meshes()
        self.read_poses()
        self.setup_handlers()
        self.stream_log()
        for group, sink in self.sinks.items():
            self.ctx.counts[group] = sink.finish()
            if isinstance(sink, _RaggedSink):
                self.ctx.dropped[group] = sink.dropped
        if self.ctx.counts.get("wrench", 0) == 0:
            raise EpisodeError(f"{self.log.label}: required stream wrench ({self.meta['topics']['wrench']}) has no messages")
        self.scans()
        self.gelsight_videos()


@register_ingester("robot")
def ingest_robot(ctx: IngestContext) -> None:
    """Ingest a ``kind: robot`` episode (docs/raw-format.md)."""
    _RobotIngest(ctx).run()

