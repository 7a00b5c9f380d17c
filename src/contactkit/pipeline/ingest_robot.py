"""Ingest of ``kind: robot`` raw episodes: the MCAP log, Photoneo scans and GelSight videos.

The robot ingester of :mod:`contactkit.pipeline.ingest` (registered there as a lazy entry, imported
on the first robot episode). It writes the episode group of docs/data-layout.md: SI units, F/T bias
removed, wrench in F, camera clouds and scans moved to world, non-finite points dropped and counted,
images chunked by time (``image_chunk`` frames a chunk, codec ``image_codec``).

It streams, in one pass over the log: MCAP messages are decoded one at a time and appended to zarr
arrays in bounded batches (``image_batch_mb`` over all streams together), whole chunks at a time, so a
log of any size ingests in bounded memory. ``ee_pose`` is also kept in memory (128 bytes a sample):
a wrist-camera cloud needs ``X_WE`` at its stamp, so it waits (counted in the batch budget) until the
first pose after it has been read; clouds the budget cannot hold are stored in the camera frame and
moved to world after the pass, in place (docs/data-layout.md, "One pass over the log").
"""

from __future__ import annotations

import bisect
import os
import re
from collections import deque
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
from contactkit.pipeline.ingest import IMAGE_CODECS, IngestContext, register_ingester
from contactkit.pipeline.sources.gelsight import iter_video_frames, read_frame_times
from contactkit.pipeline.sources.mcap_log import (
    LogMessage,
    McapLog,
    depth_from_msg,
    points_from_msg,
    rgb_from_compressed_msg,
    rgb_from_image_msg,
    stamp_ns,
)
from contactkit.pipeline.sources.limits import check_dir
from contactkit.pipeline.sources.meta import meta_pose, time_offset_ns
from contactkit.pipeline.sources.mesh import read_mesh
from contactkit.pipeline.sources.ply import read_scan

__all__ = ["ingest_robot"]

_POINTS_CHUNK = 1 << 16  # rows per chunk of ragged point arrays (768 KiB of float32 xyz)
_T_CHUNK = 1 << 16
#: every array is written without comparing each chunk to the fill value first (zarr's
#: ``write_empty_chunks=False`` scans every chunk it writes): a chunk of fill values is stored like any other
_ARRAY_CONFIG = {"write_empty_chunks": True}


def image_compressors(codec: str, dtype) -> Any:
    """The ``compressors`` of an image array for ingest config ``image_codec`` (docs/data-layout.md)."""
    from zarr.codecs import BloscCodec, ZstdCodec

    if codec == "none":
        return None
    if codec == "zstd":
        return [ZstdCodec(level=0)]  # zarr's default: level 3
    # Blosc LZ4; the byte shuffle helps multi-byte samples (depth) and is a no-op for uint8
    return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle" if np.dtype(dtype).itemsize > 1 else "noshuffle")]


# ---------------------------------------------------------------------------
# Bounded-memory writers of stream groups


class _Writer:
    """One thread that runs the store's appends in the order they were submitted, beside the decoding.

    zarr's synchronous calls hand every operation to its event-loop thread and wait; here the decoding
    goes on while a batch is compressed and written. At most ``cap`` bytes of submitted batches wait or
    are being written: :meth:`submit` blocks until there is room. An exception in a write is raised again
    by the next :meth:`submit` or :meth:`wait` (and later writes are skipped).
    """

    def __init__(self, cap: int) -> None:
        import queue
        import threading

        self.cap = cap
        self.inflight = 0  # bytes submitted and not yet written
        self._room = threading.Condition()
        self._q: Any = queue.Queue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="contactkit-ingest-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            fn, nbytes = self._q.get()
            try:
                if fn is None:
                    return
                if self._error is None:
                    fn()
            except BaseException as exc:  # noqa: BLE001 - raised again in the ingesting thread
                self._error = exc
            finally:
                with self._room:
                    self.inflight -= nbytes
                    self._room.notify_all()
                self._q.task_done()

    def _check(self) -> None:
        if self._error is not None:
            raise self._error

    def submit(self, fn: Callable[[], None], nbytes: int = 0) -> None:
        """Queue ``fn`` (a write of ``nbytes`` held until it is done), once the bytes in flight leave room."""
        self._check()
        with self._room:
            while self.inflight and self.inflight + nbytes > self.cap and self._error is None:
                self._room.wait()
            self.inflight += nbytes
        self._check()
        self._q.put((fn, nbytes))

    def wait(self) -> None:
        """Until every submitted write is done."""
        self._q.join()
        self._check()

    def close(self, discard: bool = False) -> None:
        """Stop the thread once the writes submitted are done (``discard``: skip those not started)."""
        if discard and self._error is None:
            self._error = EpisodeError("ingest stopped")
        self._q.put((None, 0))
        self._thread.join()


class _Budget:
    """Bytes held over all holders and sinks: at most ``limit``, half buffered, half being written.

    Past half the limit every holder (clouds waiting for a pose), then every sink, flushes to the
    writer (which holds at most the other half). A sink flushes whole chunks and keeps the rest (less
    than a chunk); if what is kept is still over a quarter of the limit, everything goes out. Image and
    cloud sinks also flush on their own each time they hold :data:`_EAGER_BYTES` of whole chunks, so
    writing keeps pace with decoding."""

    def __init__(self, limit: int, writer: _Writer) -> None:
        self.limit = limit
        self.writer = writer
        self.used = 0
        self.holders: list[Any] = []
        self.sinks: list[Any] = []
        self._flushing = False

    def add(self, nbytes: int) -> None:
        self.used += nbytes
        if self.used > self.limit // 2 and not self._flushing:
            self._flushing = True  # a holder's flush adds to a sink: no second flush from inside this one
            try:
                self._flush()
            finally:
                self._flushing = False

    def _flush(self) -> None:
        for holder in self.holders:
            holder.flush()
        for sink in self.sinks:
            sink.flush()
        self.used = sum(sink.buffered for sink in self.sinks)
        if self.used > self.limit // 4:
            for sink in self.sinks:
                sink.flush(whole=True)
            self.used = 0


#: bytes of whole chunks at which an image or cloud sink hands them to the writer without waiting for the budget
_EAGER_BYTES = 16 << 20


def _submit(sink, batch: list) -> None:
    """Hand ``batch`` [(array name, dtype, item shape, chunk rows, rows to append or None)] of ``sink`` to
    the writer: each array is created on its first batch, then appended to."""

    def write() -> None:
        for k, dtype, shape, rows, data in batch:
            arr = sink._array(k, dtype, shape, rows)
            if data is not None:
                arr.append(data, axis=0)

    sink.budget.writer.submit(write, sum(b[-1].nbytes for b in batch if b[-1] is not None))


def _create_group(parent, name: str, attrs: dict):
    return parent.create_group(name, attributes=attrs)


class _Sink:
    """One stream group: ``t`` plus fixed-shape arrays, appended in batches.

    arrays: name -> (dtype, item shape or None if taken from the first item,
    chunk rows or None for about 1 MiB chunks). Rejects stamps that do not
    strictly increase and items whose shape changes. ``compressors``: name ->
    zarr ``compressors`` (default: zarr's). A flush before the end writes whole
    chunks of the arrays with fixed chunk rows and keeps the rest, so no chunk
    is written twice. Writes go through the budget's writer, in order.

    ``rows``: items come through :meth:`add_row` as numbers or tuples of numbers (fixed item shapes),
    made into arrays a batch at a time; ``post(t, arrays)`` then checks and converts each batch (it may
    raise EpisodeError naming a stamp).
    """

    def __init__(
        self, group, name: str, arrays: dict, attrs: dict, budget: _Budget, label: str,
        empty_shapes: dict[str, tuple] | None = None, compressors: dict[str, Any] | None = None,
        rows: bool = False, post: Callable[[np.ndarray, dict], dict] | None = None,
    ) -> None:
        self.g = _create_group(group, name, attrs)
        self.rows, self.post = rows, post
        # bytes a row holds as Python numbers (about 32 a number, 56 a tuple) and its stamp
        self.row_bytes = 8 + sum(56 + 32 * int(np.prod(v[1] or (), dtype=np.int64)) for v in arrays.values()) \
            if rows else 0
        self.name, self.label, self.budget = name, label, budget
        self.spec = arrays
        # item shapes to use when a stream ends without any item to take them from
        self.empty_shapes = empty_shapes or {}
        self.compressors = compressors or {}
        # flushes before the end write a multiple of this many rows (the largest fixed chunk)
        self.align = max([1, *(v[2] for v in arrays.values() if v[2])])
        self.buffered = 0  # bytes held in buf
        self.shapes: dict[str, tuple | None] = {k: v[1] for k, v in arrays.items()}
        self.arrays: dict[str, Any] = {}  # touched by the writer only (read after it is waited for)
        self.created = False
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
        self.buffered += nbytes
        if self.align > 1 and self.buffered >= _EAGER_BYTES and len(self.t) >= self.align:
            self.budget.used -= self.buffered - nbytes  # this sink's share, recounted after the flush
            self.flush()
            self.budget.used += self.buffered - nbytes
        self.budget.add(nbytes)

    def add_row(self, t_ns: int, **items) -> None:
        """:meth:`add` for a ``rows`` sink: each item a number or a tuple of numbers of the item shape."""
        if self.last_t is not None and t_ns <= self.last_t:
            raise EpisodeError(
                f"{self.label}: timestamps are not strictly increasing ({self.last_t} then {t_ns} ns)"
            )
        self.last_t = t_ns
        for k, v in items.items():
            self.buf[k].append(v)
        self.t.append(t_ns)
        self.count += 1
        self.buffered += self.row_bytes
        self.budget.add(self.row_bytes)

    def _array(self, name: str, dtype, item_shape: tuple, chunk_rows: int | None):
        if name not in self.arrays:
            item_bytes = max(1, int(np.prod(item_shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
            rows = chunk_rows or max(1, (1 << 20) // item_bytes)
            self.arrays[name] = self.g.create_array(
                name, shape=(0, *item_shape), chunks=(rows, *item_shape), dtype=dtype,
                compressors=self.compressors.get(name, "auto"), config=_ARRAY_CONFIG,
            )
        return self.arrays[name]

    def flush(self, final: bool = False, whole: bool = False) -> None:
        # Arrays are created on the first flush with data (item shapes come from the
        # first item), or empty at the end (final) for a stream without messages.
        # Before the end only whole chunks are written, unless ``whole``.
        n = len(self.t) if final or whole else len(self.t) // self.align * self.align
        if not n and not (final and not self.created):
            return
        self.created = True
        t = np.asarray(self.t[:n], dtype=np.int64)
        data: dict[str, np.ndarray | None] = {}
        for k, (dtype, _, _) in self.spec.items():
            if not n:
                data[k] = None
            elif self.rows:  # (n, row length) or (n,); ``post`` makes items of the array's shape
                data[k] = np.asarray(self.buf[k][:n], dtype=dtype)
            else:
                data[k] = np.stack(self.buf[k][:n])
        if n and self.post is not None:
            data = self.post(t, data)
        batch = [("t", np.int64, (), _T_CHUNK, t)]
        for k, (dtype, _, rows) in self.spec.items():
            shape = self.shapes[k] if self.shapes[k] is not None else self.empty_shapes.get(k, ())
            batch.append((k, dtype, shape, rows, data[k]))
            del self.buf[k][:n]
        del self.t[:n]
        if self.rows:
            self.buffered = self.row_bytes * len(self.t)
        else:
            self.buffered = sum(v.nbytes for b in self.buf.values() for v in b) + 8 * len(self.t)
        _submit(self, batch)

    def finish(self) -> int:
        self.flush(final=True)
        return self.count


class _RaggedSink:
    """A ragged cloud stream: ``t`` [K], ``points`` [M,3], ``offsets`` [K+1],
    optional ``normals`` / ``colors``; counts dropped non-finite points. Writes go through the budget's
    writer, in order."""

    def __init__(self, group, name: str, attrs: dict, budget: _Budget, label: str) -> None:
        self.g = _create_group(group, name, attrs)
        self.name, self.label, self.budget = name, label, budget
        self.arrays: dict[str, Any] = {}  # touched by the writer only (read after it is waited for)
        self.created = False
        self.t: list[int] = []
        self.offsets = [0]  # K+1 ints: small, kept whole
        self.buf: dict[str, list] = {"points": [], "normals": [], "colors": []}
        self.has: dict[str, bool] | None = None
        self.last_t: int | None = None
        self.dropped = 0
        self.buffered = 0  # bytes held in buf (a flush writes them all)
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
        nbytes = 8 + sum(a[-1].nbytes for a in self.buf.values() if a)
        self.buffered += nbytes
        if self.buffered >= _EAGER_BYTES + 12 * _POINTS_CHUNK:
            self.budget.used -= self.buffered - nbytes  # this sink's share, recounted after the flush
            self.flush()
            self.budget.used += self.buffered - nbytes
        self.budget.add(nbytes)

    def _array(self, name: str, dtype, item_shape: tuple, rows: int):
        if name not in self.arrays:
            self.arrays[name] = self.g.create_array(name, shape=(0, *item_shape), chunks=(rows, *item_shape),
                                                    dtype=dtype, config=_ARRAY_CONFIG)
        return self.arrays[name]

    def flush(self, final: bool = False, whole: bool = False) -> None:
        # Every stamp goes out; point rows go out in whole chunks before the end (unless ``whole``), the
        # rest (less than a chunk) kept as one array.
        rows = sum(len(a) for a in self.buf["points"])
        n = rows if final or whole else rows // _POINTS_CHUNK * _POINTS_CHUNK
        if not self.t and not n and not (final and not self.created):
            return
        self.created = True
        batch = [("t", np.int64, (), _T_CHUNK, np.asarray(self.t, dtype=np.int64))]
        dtypes = {"points": np.float32, "normals": np.float32, "colors": np.uint8}
        for k, dtype in dtypes.items():
            if k != "points" and not (self.has or {}).get(k):
                continue
            data = np.concatenate(self.buf[k], axis=0) if self.buf[k] else None
            self.buf[k] = [] if data is None or n == rows else [data[n:]]
            batch.append((k, dtype, (3,), _POINTS_CHUNK, None if data is None else data[:n]))
        self.t = []
        self.buffered = sum(a.nbytes for b in self.buf.values() for a in b)
        _submit(self, batch)

    def finish(self) -> int:
        self.flush(final=True)
        off = np.asarray(self.offsets, dtype=np.int64)
        dropped = int(self.dropped)

        def write():
            self.g.create_array("offsets", shape=off.shape, chunks=(max(1, min(len(off), _T_CHUNK)),),
                                dtype=np.int64, config=_ARRAY_CONFIG)[:] = off
            self.g.attrs["dropped_nonfinite"] = dropped

        self.budget.writer.submit(write, off.nbytes)
        return len(self.offsets) - 1


# ---------------------------------------------------------------------------
# Wrist clouds: moved to world once the poses around their stamps are known


class _Poses:
    """``ee_pose`` as read so far: stamps and X_WE (128 bytes a sample), in stamp order."""

    def __init__(self, tolerance_ns: int) -> None:
        self.t: list[int] = []
        self.v: list[tuple] = []  # [x, y, z, qx, qy, qz, qw] as read; made into X_WE when needed
        self.tol = tolerance_ns
        self.complete = False  # the log has been read: no pose will come
        self.label = "ee_pose"

    def add(self, t_ns: int, v: tuple) -> None:
        self.t.append(t_ns)
        self.v.append(v)

    def _X(self, rows: slice) -> np.ndarray:
        return _pose_matrices(np.asarray(self.t[rows], dtype=np.int64), np.asarray(self.v[rows], dtype=np.float64),
                              self.label)

    def known_at(self, t_ns: int) -> bool:
        """Whether X_WE at ``t_ns`` is final: a later pose has been read (or none will come)."""
        return self.complete or (len(self.t) >= 2 and self.t[-1] > t_ns)

    def at(self, ts: list[int], label: str) -> np.ndarray:
        """X_WE (len(ts), 4, 4) at increasing stamps ``ts`` (each :meth:`known_at`): the poses around each
        interpolated, as ``interpolate_poses`` over the whole stream gives them; clamped to the end poses
        within ``pose_tolerance_ms``, an EpisodeError beyond."""
        t = self.t
        for t_ns in (ts[0], ts[-1]):
            if t_ns < t[0] - self.tol or (self.complete and t_ns > t[-1] + self.tol):
                raise EpisodeError(
                    f"{label}: cloud at t={t_ns} ns is outside the ee_pose time range "
                    f"[{t[0]}, {t[-1]}] ns by more than {self.tol} ns"
                )
        if len(t) == 1:
            return np.repeat(self._X(slice(0, 1)), len(ts), axis=0)
        # only the poses from the one before the first stamp to the one after the last
        lo = min(max(bisect.bisect_right(t, ts[0]), 1), len(t) - 1) - 1
        hi = min(max(bisect.bisect_right(t, ts[-1]), 1), len(t) - 1) + 1
        return interpolate_poses(np.asarray(t[lo:hi], dtype=np.int64), self._X(slice(lo, hi)),
                                 np.asarray(ts, dtype=np.int64))


def _pose_post(label: str) -> Callable[[np.ndarray, dict], dict]:
    """A ``post`` for a pose sink: rows of [x, y, z, qx, qy, qz, qw] to X (4, 4)."""
    return lambda t, data: {"data": _pose_matrices(t, data["data"].reshape(len(t), 7), label)}


class _WristClouds:
    """Clouds of a camera on the end effector (``X_EC``), in stamp order, waiting for ``X_WE``.

    :meth:`add` holds a cloud (camera frame, finite points) until its pose is known, then moves it to world
    into ``sink``. A budget flush stores every waiting cloud in the camera frame as it is and notes it;
    :meth:`finish` moves those to world in place, in blocks of the stored points, once all poses are read.
    """

    def __init__(self, sink: _RaggedSink, poses: _Poses, X_EC: np.ndarray, budget: _Budget, label: str) -> None:
        self.sink, self.poses, self.X_EC, self.budget, self.label = sink, poses, X_EC, budget, label
        self.waiting: deque[tuple[int, np.ndarray, int]] = deque()  # (t, p_C, dropped)
        self.deferred: list[tuple[int, int]] = []  # (cloud index in the sink, t) stored in the camera frame
        budget.holders.append(self)

    #: clouds whose pose is known are moved this many at a time (one pose interpolation for them all)
    BATCH = 8

    def add(self, t_ns: int, p_C: np.ndarray, dropped: int) -> None:
        last = self.waiting[-1][0] if self.waiting else self.sink.last_t
        if last is not None and t_ns <= last:
            raise EpisodeError(f"{self.label}: timestamps are not strictly increasing ({last} then {t_ns} ns)")
        self.waiting.append((t_ns, p_C, dropped))
        self.budget.add(p_C.nbytes)

    def release(self, batch: int = 1) -> None:
        """Move to world and store the waiting clouds whose pose is known (in order), once at least
        ``batch`` of them are."""
        poses, waiting = self.poses, self.waiting
        if len(waiting) < batch or not poses.known_at(waiting[min(batch, len(waiting)) - 1][0]):
            return
        n = 0
        while n < len(waiting) and poses.known_at(waiting[n][0]):
            n += 1
        ready = [waiting.popleft() for _ in range(n)]
        Xs = poses.at([t for t, _, _ in ready], self.label)
        for (t, p_C, dropped), X in zip(ready, Xs):
            self.sink.add(t, transform_points(X @ self.X_EC, p_C), dropped=dropped)

    def flush(self) -> None:
        """Budget: move the clouds whose pose is known; store the others in the camera frame, to be moved
        in :meth:`finish`."""
        self.release()
        while self.waiting:
            t, p_C, dropped = self.waiting.popleft()
            self.deferred.append((len(self.sink.offsets) - 1, t))
            self.sink.add(t, p_C, dropped=dropped)

    def finish(self) -> None:
        """After the last pose: the rest of the waiting clouds, then the deferred ones, in place."""
        self.release()
        if not self.deferred:
            return
        self.sink.flush(final=True)
        self.budget.writer.wait()
        points = self.sink.arrays["points"]
        off = self.sink.offsets
        block: list[tuple[int, int]] = []
        for k, t in self.deferred:
            block.append((k, t))
            if off[k + 1] - off[block[0][0]] >= 4 * _POINTS_CHUNK:  # a few chunks of rows at a time
                self._move(points, off, block)
                block = []
        if block:
            self._move(points, off, block)

    def _move(self, points, off: list[int], block: list[tuple[int, int]]) -> None:
        for run in _contiguous(block):
            lo, hi = off[run[0][0]], off[run[-1][0] + 1]
            p = points[lo:hi]
            for k, t in run:
                a, b = off[k] - lo, off[k + 1] - lo
                p[a:b] = transform_points(self.poses.at([t], self.label)[0] @ self.X_EC, p[a:b])
            points[lo:hi] = p


def _contiguous(block: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
    """``block`` (cloud index, t) split into runs of consecutive cloud indices."""
    runs: list[list[tuple[int, int]]] = []
    for item in block:
        if runs and runs[-1][-1][0] + 1 == item[0]:
            runs[-1].append(item)
        else:
            runs.append([item])
    return runs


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


def _pose_matrices(t: np.ndarray, v: np.ndarray, label: str) -> np.ndarray:
    """(n, 4, 4) poses from (n, 7) [x, y, z, qx, qy, qz, qw] rows stamped ``t``, each row as
    one message at a time would make it; EpisodeError at the first non-finite pose or zero quaternion."""
    finite = np.isfinite(v).all(axis=1)
    if not finite.all():
        raise EpisodeError(f"{label}: non-finite pose at t={int(t[np.argmin(finite)])} ns")
    norms = np.array([np.linalg.norm(q) for q in v[:, 3:]])  # one row at a time, as _pose_matrix
    zero = norms < 1e-6
    if zero.any():
        raise EpisodeError(f"{label}: zero quaternion at t={int(t[np.argmax(zero)])} ns")
    return make_pose(quat_to_matrix(v[:, 3:] / norms[:, None]), v[:, :3])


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
        self.log = McapLog(ctx.raw_dir, ctx.budget)
        limit = int(ctx.config["image_batch_mb"] * (1 << 20))
        self.writer = _Writer(limit // 2)
        self.budget = _Budget(limit, self.writer)
        self.sinks: dict[str, Any] = {}  # store group -> sink, for streams from the log
        self.handlers: dict[str, Callable[[LogMessage], None]] = {}  # topic -> handler
        self.image_sources: dict[str, str] = {}  # store group -> topic, to refuse two sources
        self.cameras: dict[str, dict[str, str]] = {}  # camera -> {points|image|image/compressed|depth: topic}
        self.poses = _Poses(int(ctx.config["pose_tolerance_ms"] * 1e6))  # ee_pose, kept for wrist cameras
        self.wrist: list[_WristClouds] = []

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

    # -- handlers: one per topic, called in one pass over the log ------------------------

    def _ee_pose(self) -> None:
        """ee_pose: stored, and kept for wrist cameras (each pose may release the clouds waiting for it)."""
        topic = self.meta["topics"]["ee_pose"]
        label = f"{self.log.label}: {topic}"
        off = time_offset_ns(self.meta, "robot")
        sink = _Sink(
            self.ctx.group, "ee_pose", {"data": (np.float64, (4, 4), None)},
            {"units": "m", "frame": "W", "source": self._src(topic), "interpolation": "slerp",
             "doc": "X_WE: pose of the end effector E in world W"},
            self.budget, label, rows=True, post=_pose_post(label),
        )
        poses, wrist = self.poses, self.wrist
        poses.label = label

        def on_pose(m):
            t = stamp_ns(m.msg) + off
            p, q = m.msg.pose.position, m.msg.pose.orientation
            v = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
            sink.add_row(t, data=v)  # checks that stamps increase
            poses.add(t, v)
            for clouds in wrist:
                clouds.release(_WristClouds.BATCH)

        self._add("ee_pose", topic, sink, on_pose)

    # -- pass 2 handlers -----------------------------------------------------------------

    def setup_handlers(self) -> None:
        topics = self.meta["topics"]
        channels = self.log.channels()
        G, B, L = self.ctx.group, self.budget, self.log.label
        self._ee_pose()

        t = topics["wrench"]
        bias = np.asarray(self.cal["ft"]["bias"], dtype=np.float64)
        off_ft = time_offset_ns(self.meta, "ft")
        label = f"{L}: {t}"

        sink = _Sink(G, "wrench", {"data": (np.float64, (6,), None)},
                     {"units": "N, N·m", "frame": "F", "source": self._src(t), "interpolation": "linear",
                      "bias_removed": bias.tolist(),
                      "doc": "[fx, fy, fz, tx, ty, tz] the environment exerts on the tool, in F about F's origin"},
                     B, label, rows=True, post=_unbiased(bias, label))

        def on_wrench(m, sink=sink):
            f, tq = m.msg.wrench.force, m.msg.wrench.torque
            sink.add_row(stamp_ns(m.msg) + off_ft, data=(f.x, f.y, f.z, tq.x, tq.y, tq.z))

        self._add("wrench", t, sink, on_wrench)

        t = topics["ft_env_wrench"]
        if t in channels:
            fe = self.cal.get("ft_env")
            if fe is None:
                raise EpisodeError(f"{L}: {t} has no calibration.ft_env entry in episode.yaml")
            bias_env = np.asarray(fe["bias"], dtype=np.float64)
            off_env = time_offset_ns(self.meta, "ft_env")
            env_label = f"{L}: {t}"
            sink = _Sink(G, "ft_env_wrench", {"data": (np.float64, (6,), None)},
                         {"units": "N, N·m", "frame": "A", "source": self._src(t), "interpolation": "linear",
                          "bias_removed": bias_env.tolist(),
                          "doc": "[fx, fy, fz, tx, ty, tz] the outside exerts on the body mounted on the "
                                 "environment F/T sensor, in A about A's origin"},
                         B, env_label, rows=True, post=_unbiased(bias_env, env_label))

            def on_env_wrench(m, sink=sink):
                f, tq = m.msg.wrench.force, m.msg.wrench.torque
                sink.add_row(stamp_ns(m.msg) + off_env, data=(f.x, f.y, f.z, tq.x, tq.y, tq.z))

            self._add("ft_env_wrench", t, sink, on_env_wrench)

        off_robot = time_offset_ns(self.meta, "robot")
        t = topics["ee_command"]
        if t in channels:
            sink = _Sink(G, "ee_command", {"data": (np.float64, (4, 4), None)},
                         {"units": "m", "frame": "W", "source": self._src(t), "interpolation": "slerp",
                          "doc": "commanded X_WE"}, B, f"{L}: {t}", rows=True, post=_pose_post(f"{L}: {t}"))

            def on_command(m, sink=sink):
                p, q = m.msg.pose.position, m.msg.pose.orientation
                sink.add_row(stamp_ns(m.msg) + off_robot, data=(p.x, p.y, p.z, q.x, q.y, q.z, q.w))

            self._add("ee_command", t, sink, on_command)

        t = topics["joint_states"]
        if t in channels:
            self._joint_states(t, off_robot)

        off_grip = time_offset_ns(self.meta, "gripper")
        t = topics["grasped"]
        if t in channels:
            sink = _Sink(G, "grasped", {"data": (np.bool_, (), None)},
                         {"units": "", "frame": "", "source": self._src(t), "interpolation": "nearest"}, B, f"{L}: {t}",
                         rows=True)
            self._add("grasped", t, sink, lambda m, s=sink: s.add_row(m.log_time_ns + off_grip, data=bool(m.msg.data)))
        t = topics["gripper_width"]
        if t in channels:
            sink = _Sink(G, "gripper_width", {"data": (np.float64, (), None)},
                         {"units": "m", "frame": "", "source": self._src(t), "interpolation": "linear"}, B, f"{L}: {t}",
                         rows=True)
            self._add("gripper_width", t, sink,
                      lambda m, s=sink: s.add_row(m.log_time_ns + off_grip, data=float(m.msg.data)))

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
                self.writer.submit(lambda: sink.g.attrs.update({"names": names}))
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
        # A camera on the end effector: its clouds wait for X_WE at their stamps.
        wrist = _WristClouds(sink, self.poses, X_EC, self.budget, label) if X_WC is None else None
        if wrist is not None:
            self.wrist.append(wrist)

        def on_points(m):
            ts = stamp_ns(m.msg) + off
            p_C = _decoded(points_from_msg, m.msg, self.ctx.budget, label, ts)
            keep = np.all(np.isfinite(p_C), axis=1)
            dropped = int(p_C.shape[0] - np.count_nonzero(keep))
            p_C = p_C[keep] if dropped else p_C
            if wrist is not None:
                wrist.add(ts, p_C, dropped)
            else:
                sink.add(ts, transform_points(X_WC, p_C), dropped=dropped)

        self._add(f"camera_{name}_points", topic, sink, on_points)

    def _images(self, group: str, topic: str, off: int, decode, dtype, attrs: dict) -> None:
        label = f"{self.log.label}: {topic}"
        chunk = self.ctx.config["image_chunk"]
        empty = (0, 0) if dtype == np.float32 else (0, 0, 3)  # depth (H, W) or RGB (H, W, 3)
        sink = _Sink(self.ctx.group, group, {"data": (dtype, None, chunk)},
                     {**attrs, "source": self._src(topic), "interpolation": "nearest"}, self.budget, label,
                     empty_shapes={"data": empty},
                     compressors={"data": image_compressors(self.ctx.config["image_codec"], dtype)})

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
                         self.budget, f"gelsight/{side}.csv", empty_shapes={"data": (0, 0, 3)},
                         compressors={"data": image_compressors(self.ctx.config["image_codec"], np.uint8)})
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
        try:
            self._run()
            self.writer.wait()
        except BaseException:
            self.writer.close(discard=True)  # nothing writes into the group once this returns
            raise
        self.writer.close()

    def _run(self) -> None:
        self.plan()
        self.meshes()  # before the streams: nothing else writes into the group yet
        self.setup_handlers()
        self.stream_log()
        if not self.poses.t:
            topic = self.meta["topics"]["ee_pose"]
            raise EpisodeError(f"{self.log.label}: {topic}: required stream ee_pose has no messages")
        self.poses.complete = True
        for clouds in self.wrist:
            clouds.finish()
        for group, sink in self.sinks.items():
            self.ctx.counts[group] = sink.finish()
            if isinstance(sink, _RaggedSink):
                self.ctx.dropped[group] = sink.dropped
        if self.ctx.counts.get("wrench", 0) == 0:
            raise EpisodeError(f"{self.log.label}: required stream wrench ({self.meta['topics']['wrench']}) has no messages")
        self.scans()
        self.gelsight_videos()


def _unbiased(bias: np.ndarray, label: str):
    """A row sink's ``post`` for a wrench stream: refuse a non-finite row (naming its stamp), remove the bias."""

    def post(ts: np.ndarray, data: dict) -> dict:
        w = data["data"]
        finite = np.isfinite(w).all(axis=1)
        if not finite.all():
            raise EpisodeError(f"{label}: non-finite wrench at t={int(ts[np.argmin(finite)])} ns")
        return {"data": w - bias}

    return post


@register_ingester("robot")
def ingest_robot(ctx: IngestContext) -> None:
    """Ingest a ``kind: robot`` episode (docs/raw-format.md)."""
    _RobotIngest(ctx).run()


def warm_up() -> None:
    """Import the readers and writers an episode needs, build the ROS 2 type store with the decoders of
    the message types a robot log holds, and write one tiny array with each codec into memory (zarr
    loads its codecs on first use): about a second, paid once in the driver before the local executor
    forks its children, which inherit it all instead of paying it per episode."""
    import mcap.reader  # noqa: F401
    import zarr
    import zarr.codecs  # noqa: F401
    from zarr.storage import MemoryStore

    from contactkit.pipeline.sources.mcap_log import _typestore

    store = _typestore()
    for msgtype in {*_STREAM_TYPES.values(), *_IMAGE_TYPES.values(), "sensor_msgs/msg/CompressedImage"}:
        store.get_msgdef(msgtype)  # generates its CDR decoder
    group = zarr.open_group(MemoryStore(), mode="w", zarr_format=3, attributes={"warm": True})
    for i, codec in enumerate(IMAGE_CODECS):
        for dtype in (np.uint8, np.float32):
            arr = group.create_array(f"a{i}{np.dtype(dtype).char}", shape=(0, 2), chunks=(2, 2), dtype=dtype,
                                     compressors=image_compressors(codec, dtype), config=_ARRAY_CONFIG)
            arr.append(np.zeros((2, 2), dtype=dtype), axis=0)
    group.create_array("t", shape=(2,), chunks=(2,), dtype=np.int64, config=_ARRAY_CONFIG)[:] = 0
    _keep_freed_memory()


def _keep_freed_memory() -> None:
    """With glibc: buffers up to 16 MiB (decompressed chunks, frames, batches) come from the heap and up to
    32 MiB freed stays there, instead of each large buffer being a fresh mmap the kernel zeroes and faults
    in. A forked child inherits the setting; without it, a child ingesting its one episode paid that on
    every buffer (its parent's malloc had adapted, the child's start had not): about 0.5 s an episode of
    the ingest benchmark. Elsewhere, nothing."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or os.uname().sysname != "Linux":
        return
    try:
        libc = ctypes.CDLL(name)
        libc.mallopt(-3, 16 << 20)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 32 << 20)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):  # not glibc
        return

