"""Streaming reader of a raw episode's ROS 2 log, plus message decoders.

The log is ``log.mcap`` or a rosbag2 directory ``log/`` (``metadata.yaml``
and its storage files, read in the order it lists them) with the ``mcap`` or
the ``sqlite3`` storage plugin; see docs/raw-format.md. Reading has two
layers:

- the storage layer yields each message's topic, log time, type name and
  raw CDR bytes (:class:`RawMessage`): ``mcap`` streams MCAP files chunk by
  chunk, every record's length checked against the bytes left and the read
  budget; ``sqlite3`` reads ``.db3`` files through ``rosbags``, read-only, one
  row at a time, no blob over the budget;
- one decoder for both (:func:`decode_cdr`): CDR through the ``rosbags``
  typestore (ROS 2 Humble definitions; the message types contactkit reads
  are the same in every ROS 2 release since), so the two storages give the
  same messages and the same checks downstream.

A log of any size is read in bounded memory. Every failure (truncated or
corrupt file, bad chunk, undecodable message) becomes an EpisodeError naming
the file.

The ``*_from_msg`` helpers turn decoded messages into SI numpy arrays.
"""

from __future__ import annotations

import functools
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.pipeline.sources.limits import (
    DEFAULT_BUDGET,
    _size,
    ReadBudget,
    check_dir,
    check_regular,
    load_yaml,
    open_episode_file,
    read_episode_bytes,
)

__all__ = [
    "McapLog",
    "LogMessage",
    "RawMessage",
    "decode_cdr",
    "stamp_ns",
    "wrench_from_msg",
    "pose_from_msg",
    "points_from_msg",
    "rgb_from_image_msg",
    "rgb_from_compressed_msg",
    "depth_from_msg",
]


@dataclass(frozen=True)
class RawMessage:
    """One message as the storage holds it: topic, type name, log time (ns), CDR bytes."""

    topic: str
    datatype: str
    log_time_ns: int
    data: bytes | memoryview  # CDR, with its 4-byte encapsulation header
    file: str  # path relative to the episode dir, for error messages


@dataclass(frozen=True)
class LogMessage:
    """One decoded message: topic, schema name, log time (ns), decoded ROS message."""

    topic: str
    datatype: str
    log_time_ns: int
    msg: Any
    file: str  # path relative to the episode dir, for error messages


class McapLog:
    """A raw episode's log: ``log.mcap`` or a rosbag2 ``log/`` directory (mcap or sqlite3 storage).

    raw_dir: the episode directory. Construction checks that the files exist
    (and reads ``metadata.yaml``); :meth:`channels` reads each file's topics,
    which also detects truncation (an MCAP's footer is missing, a ``.db3`` is
    not a database).
    """

    def __init__(self, raw_dir: Path, budget: ReadBudget | None = None) -> None:
        self.raw_dir = Path(raw_dir)
        self.budget = budget or DEFAULT_BUDGET
        single = self.raw_dir / "log.mcap"
        bag = self.raw_dir / "log"
        has_single, has_bag = os.path.lexists(single), os.path.lexists(bag)
        if has_single and has_bag:
            raise EpisodeError("both log.mcap and log/ exist: keep one log per episode")
        if has_single:
            check_regular(single, self.raw_dir, "log.mcap")
            self.label = "log.mcap"
            self.storage = "mcap"
            self.files = [single]
        elif has_bag:
            check_dir(bag, self.raw_dir, "log/")
            self.label = "log/"
            self.storage, self.files = _rosbag2_files(self.raw_dir, bag, self.budget)
        else:
            raise EpisodeError("no log.mcap or log/ (rosbag2 directory) in the episode")
        self._store = (_McapStorage if self.storage == "mcap" else _Sqlite3Storage)(self.raw_dir, self.budget)
        self._channels: dict[str, str] | None = None

    def rel(self, path: Path) -> str:
        return path.relative_to(self.raw_dir).as_posix()

    def channels(self) -> dict[str, str]:
        """topic -> schema name (e.g. ``geometry_msgs/msg/WrenchStamped``) over all files."""
        if self._channels is not None:
            return self._channels
        out: dict[str, str] = {}
        for path in self.files:
            for topic, name in self._store.topics(self.rel(path)):
                if topic in out and out[topic] != name:
                    raise EpisodeError(f"{self.label}: topic {topic} has two types ({out[topic]} and {name})")
                out[topic] = name
        self._channels = out
        return out

    def iter_raw(self, topics: set[str] | None = None) -> Iterator[RawMessage]:
        """Undecoded messages of ``topics`` (all when None), file by file in the listed order.

        Within a file, MCAP gives write order and sqlite3 log-time order (as
        ``ros2 bag play`` does); either way each topic's messages come in the
        order the recorder wrote them, and the caller checks stamps increase.
        """
        for path in self.files:
            yield from self._store.messages(self.rel(path), topics)

    def iter_messages(self, topics: set[str] | None = None) -> Iterator[LogMessage]:
        """Decoded messages of ``topics`` (all when None), in the order of :meth:`iter_raw`."""
        for raw in self.iter_raw(topics):
            yield LogMessage(raw.topic, raw.datatype, raw.log_time_ns, decode_cdr(raw), raw.file)


# ---------------------------------------------------------------------------
# Decoding: one path for every storage


@functools.cache
def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def decode_cdr(raw: RawMessage) -> Any:
    """The ROS message in ``raw.data`` (CDR) decoded as ``raw.datatype``.

    Raises EpisodeError (naming the file and topic) for a type contactkit
    does not know and for bytes that do not decode as the type: the decoder
    checks every sequence length against the bytes left before reading it.
    Arrays of numbers (``uint8[] data`` of clouds and images) are numpy views
    of ``raw.data``, not copies.
    """
    where = f"{raw.file}: {raw.topic}"
    store = _typestore()
    if raw.datatype not in store.types:
        raise EpisodeError(f"{where}: type {raw.datatype!r} is not a ROS 2 message type contactkit decodes")
    try:
        return store.deserialize_cdr(raw.data, raw.datatype)
    except Exception as exc:  # SerdeError mostly; generated decoders may raise others for forged bytes
        raise EpisodeError(f"{where}: a {raw.datatype} message (log time {raw.log_time_ns} ns) does not decode "
                           f"({_why(exc)})") from exc


# ---------------------------------------------------------------------------
# Storage: MCAP


class _McapStorage:
    """MCAP files: topics from each file's summary, messages streamed chunk by chunk."""

    def __init__(self, raw_dir: Path, budget: ReadBudget) -> None:
        self.raw_dir, self.budget = raw_dir, budget

    def topics(self, rel: str) -> list[tuple[str, str]]:
        from mcap.reader import make_reader

        try:
            with open_episode_file(self.raw_dir, rel) as f:
                bounded = _Bounded(f, rel, self.budget.max_record_bytes, seekable=True)
                summary = make_reader(bounded).get_summary()
        except EpisodeError:
            raise
        except Exception as exc:  # the mcap library raises many types for bad bytes
            raise EpisodeError(f"{rel}: unreadable or truncated MCAP ({_why(exc)})") from exc
        if summary is None:
            # A valid MCAP may omit the summary; a ros2 bag never does, and
            # without it we cannot know the topics before streaming.
            raise EpisodeError(f"{rel}: MCAP has no summary section (truncated or not closed)")
        out = []
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            out.append((ch.topic, schema.name if schema is not None else ""))
        return out

    def messages(self, rel: str, topics: set[str] | None) -> Iterator[RawMessage]:
        from mcap.reader import make_reader

        try:
            with open_episode_file(self.raw_dir, rel, buffering=0) as raw:
                # A forward-only stream makes make_reader return its NonSeekingReader,
                # which decodes chunk by chunk. The SeekingReader (mcap 1.6) queues
                # every chunk's messages before yielding the first when
                # log_time_order=False, and by time otherwise: neither is bounded.
                # _Bounded checks each record's declared length against the bytes
                # left in the file and the budget before the library reads it.
                stream = _Bounded(io.BufferedReader(_ForwardOnly(raw), buffer_size=1 << 20), rel,
                                  self.budget.max_record_bytes, seekable=False, size=os.fstat(raw.fileno()).st_size)
                reader = make_reader(stream, validate_crcs=True)
                it = reader.iter_messages(topics=None if topics is None else sorted(topics), log_time_order=False)
                for schema, channel, message in it:
                    if channel.message_encoding != "cdr":
                        raise EpisodeError(f"{rel}: {channel.topic} has message encoding "
                                           f"{channel.message_encoding!r}, not cdr")
                    yield RawMessage(channel.topic, schema.name if schema else "", message.log_time,
                                     memoryview(message.data), rel)
        except EpisodeError:
            raise
        except Exception as exc:
            raise EpisodeError(f"{rel}: unreadable or truncated MCAP ({_why(exc)})") from exc


class _ForwardOnly(io.RawIOBase):
    """A read-only, non-seekable view of a binary file."""

    def __init__(self, f) -> None:
        self._f = f

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, b) -> int:
        return self._f.readinto(b)


class _Bounded:
    """A binary stream whose ``read(n)`` refuses an ``n`` beyond the bytes left or the record budget.

    The mcap library reads a record by its declared length; this is where a
    length that lies (a truncated file, or a forged record) is caught, before
    a buffer of that length is allocated.
    """

    def __init__(self, f, label: str, max_record: int, seekable: bool, size: int | None = None) -> None:
        self._f, self._label, self._max, self._seekable = f, label, max_record, seekable
        self._size = size if size is not None else os.fstat(f.fileno()).st_size
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return self._seekable

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        if not self._seekable:
            raise io.UnsupportedOperation("seek")
        self._pos = self._f.seek(offset, whence)
        return self._pos

    def read(self, n: int | None = -1) -> bytes:
        left = max(0, self._size - self._pos)
        if n is None or n < 0:
            n = left
        if n > left:
            raise EpisodeError(f"{self._label}: unreadable or truncated MCAP (a record declares {n} bytes, "
                               f"{left} are left in the file)")
        if n > self._max:
            raise EpisodeError(f"{self._label}: an MCAP record of {n / (1 << 20):.0f} MiB is over the read "
                               f"budget's {self._max / (1 << 20):.0f} MiB (max_record_mb)")
        data = self._f.read(n)
        self._pos += len(data)
        return data


# ---------------------------------------------------------------------------
# Storage: sqlite3 (ROS 2 Humble's default)

#: characters rosbags would pass on as part of the sqlite URI it builds from the path
_URI_CHARS = ("?", "#", "%")


class _Sqlite3Storage:
    """rosbag2 ``.db3`` files, read through ``rosbags``.

    ``rosbags`` opens each file read-only (``file:<path>?immutable=1`` with
    ``SQLITE_OPEN_READONLY``: no journal, no locks, nothing written) and
    streams rows of the ``messages`` table one at a time in log-time order.
    The file is opened by the path :func:`check_regular` resolved inside the
    episode; the connection's blob length limit is the read budget's
    ``max_record_mb``, so sqlite refuses a larger message before allocating it.
    """

    def __init__(self, raw_dir: Path, budget: ReadBudget) -> None:
        self.raw_dir, self.budget = raw_dir, budget

    def _open(self, rel: str):
        from rosbags.rosbag2 import Reader

        real = check_regular(self.raw_dir / rel, self.raw_dir, rel)
        if any(c in str(real) for c in _URI_CHARS):
            raise EpisodeError(f"{rel}: its path contains ?, # or %, which sqlite would read as part of a URI; "
                               f"rename the directories or the file")
        wal = Path(f"{real}-wal")
        if os.path.lexists(wal) and (not wal.is_file() or wal.stat().st_size > 0):
            raise EpisodeError(f"{rel}-wal: the bag was not closed (its sqlite write-ahead log holds messages "
                               f"a read-only reader does not see); checkpoint it first (open the .db3 once "
                               f"with sqlite3)")
        try:
            reader = Reader(real)
            reader.open()
        except Exception as exc:
            raise EpisodeError(f"{rel}: unreadable or corrupt sqlite3 bag ({_why(exc, real, rel)})") from exc
        try:
            import apsw

            reader.storage.dbconn.limit(apsw.SQLITE_LIMIT_LENGTH, max(1, self.budget.max_record_bytes))
        except BaseException:
            reader.close()
            raise
        return reader, real

    def topics(self, rel: str) -> list[tuple[str, str]]:
        reader, _ = self._open(rel)
        try:
            return [(c.topic, c.msgtype) for c in reader.connections]
        finally:
            reader.close()

    def messages(self, rel: str, topics: set[str] | None) -> Iterator[RawMessage]:
        import apsw

        reader, real = self._open(rel)
        try:
            conns = [c for c in reader.connections if topics is None or c.topic in topics]
            for c in conns:
                fmt = c.ext.serialization_format
                if fmt != "cdr":
                    raise EpisodeError(f"{rel}: {c.topic} has serialization format {fmt!r}, not cdr")
            if not conns:  # rosbags reads every topic when given none
                return
            try:
                for conn, t_ns, data in reader.messages(conns):
                    yield RawMessage(conn.topic, conn.msgtype, int(t_ns), memoryview(data), rel)
            except apsw.TooBigError as exc:
                raise EpisodeError(f"{rel}: a row is over the read budget's "
                                   f"{_size(self.budget.max_record_bytes)} (max_record_mb)") from exc
            except Exception as exc:
                raise EpisodeError(f"{rel}: unreadable or corrupt sqlite3 bag ({_why(exc, real, rel)})") from exc
        finally:
            reader.close()


def _why(exc: Exception, path: Path | None = None, rel: str | None = None) -> str:
    """One line: the exception's type and first line (``path`` written as ``rel``), at most 200 characters."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if path is not None and rel is not None:
        text = text.replace(str(path), rel)
    return f"{type(exc).__name__}: {text}"[:200] if text else type(exc).__name__


def _rosbag2_files(raw_dir: Path, bag: Path, budget: ReadBudget) -> tuple[str, list[Path]]:
    """(storage plugin, storage files in the listed order) of the rosbag2 directory ``bag``."""
    meta_path = bag / "metadata.yaml"
    if not os.path.lexists(meta_path):
        raise EpisodeError("log/: rosbag2 directory without metadata.yaml")
    data = read_episode_bytes(raw_dir, "log/metadata.yaml", int(budget.max_yaml_kb * 1024), "log/metadata.yaml",
                              "max_yaml_kb")
    doc = load_yaml(data, "log/metadata.yaml", budget)
    try:
        info = doc["rosbag2_bagfile_information"]
        storage = info.get("storage_identifier", "mcap")
        names = info.get("relative_file_paths") or [f["path"] for f in info.get("files", [])]
    except Exception as exc:
        raise EpisodeError(f"log/metadata.yaml: not a rosbag2 metadata file ({_why(exc)})") from exc
    if storage not in ("mcap", "sqlite3"):
        raise EpisodeError(f"log/metadata.yaml: storage_identifier is {storage!r}; only mcap and sqlite3 are "
                           f"supported")
    if info.get("compression_format"):
        raise EpisodeError("log/metadata.yaml: rosbag2 compression (of files or messages) is not supported; "
                           "use MCAP chunk compression")
    if not names:
        raise EpisodeError("log/metadata.yaml: lists no files")
    files = []
    for name in names:
        # rosbag2 writes paths relative to the bag directory (older versions
        # prefixed the bag's own name); accept both.
        if not isinstance(name, str):
            raise EpisodeError(f"log/metadata.yaml lists {name!r}, which is not a file name")
        if storage == "sqlite3" and not name.endswith(".db3"):
            raise EpisodeError(f"log/metadata.yaml lists {name}; sqlite3 storage files end in .db3")
        p = bag / name
        if not os.path.lexists(p):
            p = bag / Path(name).name
        if not os.path.lexists(p):
            raise EpisodeError(f"log/metadata.yaml lists {name}, which is missing")
        check_regular(p, raw_dir, f"log/{name}")
        files.append(p)
    return storage, files


# ---------------------------------------------------------------------------
# Message decoders (decoded ROS 2 message -> numpy, SI)


def stamp_ns(msg: Any) -> int:
    """``header.stamp`` as int nanoseconds."""
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def wrench_from_msg(msg: Any) -> np.ndarray:
    """WrenchStamped -> (6,) float64 [fx, fy, fz, tx, ty, tz]."""
    f, t = msg.wrench.force, msg.wrench.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z], dtype=np.float64)


def pose_from_msg(msg: Any) -> np.ndarray:
    """PoseStamped -> (7,) float64 [x, y, z, qx, qy, qz, qw] (unnormalised)."""
    p, q = msg.pose.position, msg.pose.orientation
    return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)


_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def points_from_msg(msg: Any, budget: ReadBudget | None = None) -> np.ndarray:
    """PointCloud2 -> (H*W, 3) float32 x, y, z (NaN kept; organised clouds flattened).

    Raises ValueError when x, y, z are missing, when the declared layout does
    not fit (``point_step`` must hold x, y, z, ``row_step >= width *
    point_step``, the data must hold every declared row) or declares more
    than the budget's ``max_points``: all checked before anything is allocated.
    """
    budget = budget or DEFAULT_BUDGET
    fields = {f.name: f for f in msg.fields}
    if not all(c in fields for c in "xyz"):
        raise ValueError(f"PointCloud2 lacks x, y, z fields (has {sorted(fields)})")
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for c in "xyz":
        f = fields[c]
        if f.datatype not in (7, 8):
            raise ValueError(f"PointCloud2 field {c} has datatype {f.datatype}; need FLOAT32 or FLOAT64")
        names.append(c)
        formats.append(endian + _PF_DTYPES[f.datatype])
        offsets.append(int(f.offset))
    h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if h * w == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if h * w > budget.max_points:
        raise ValueError(f"PointCloud2 declares {h}x{w} points, over the read budget's {budget.max_points} (max_points)")
    need_step = max(o + np.dtype(fm).itemsize for o, fm in zip(offsets, formats))
    if min(offsets) < 0 or step < need_step:
        raise ValueError(f"PointCloud2 point_step {step} does not hold its x, y, z fields ({need_step} bytes)")
    if h > 1 and row < w * step:
        raise ValueError(f"PointCloud2 row_step {row} is less than width {w} x point_step {step}")
    buf = memoryview(msg.data)
    need = (h - 1) * row + w * step
    if len(buf) < need:
        raise ValueError(f"PointCloud2 declares {h}x{w} points needing {need} bytes but its data has {len(buf)}")
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    # Strided view: handles row padding (row_step > width * point_step) without a copy.
    view = np.ndarray(shape=(h, w), dtype=dt, buffer=buf, strides=(row, step))
    out = np.empty((h * w, 3), dtype=np.float32)
    for i, c in enumerate("xyz"):
        out[:, i] = view[c].reshape(-1)
    return out


def _image_array(msg: Any, channels: int, itemsize: int, dtype: str, budget: ReadBudget | None = None) -> np.ndarray:
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    max_px = (budget or DEFAULT_BUDGET).max_image_pixels
    if h * w > max_px:
        raise ValueError(f"Image declares {h}x{w} pixels, over the read budget's {max_px} (max_image_pixels)")
    buf = memoryview(msg.data)
    if step < w * channels * itemsize or len(buf) < h * step:
        raise ValueError(f"Image data has {len(buf)} bytes for {h}x{w} with step {step}")
    shape = (h, w, channels) if channels > 1 else (h, w)
    strides = (step, channels * itemsize, itemsize) if channels > 1 else (step, itemsize)
    return np.ndarray(shape=shape, dtype=dtype, buffer=buf, strides=strides).copy()


def rgb_from_image_msg(msg: Any, budget: ReadBudget | None = None) -> np.ndarray:
    """Image (rgb8, bgr8, rgba8, bgra8, mono8) -> (H, W, 3) uint8 RGB."""
    enc = msg.encoding
    if enc in ("rgb8", "bgr8"):
        img = _image_array(msg, 3, 1, "u1", budget)
        return img if enc == "rgb8" else np.ascontiguousarray(img[..., ::-1])
    if enc in ("rgba8", "bgra8"):
        img = _image_array(msg, 4, 1, "u1", budget)[..., :3]
        return np.ascontiguousarray(img if enc == "rgba8" else img[..., ::-1])
    if enc == "mono8":
        img = _image_array(msg, 1, 1, "u1", budget)
        return np.repeat(img[..., None], 3, axis=2)
    raise ValueError(f"image encoding {enc!r} is not one of rgb8, bgr8, rgba8, bgra8, mono8")


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def compressed_size(data: bytes) -> tuple[int, int]:
    """(width, height) a PNG or JPEG declares in its header, without decoding it.

    Raises ValueError for anything else, or a header that ends early.
    """
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ValueError("CompressedImage PNG has no IHDR header")
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] == b"\xff\xd8":
        i, n = 2, len(data)
        while i + 4 <= n:
            if data[i] != 0xFF:
                raise ValueError("CompressedImage JPEG has a malformed marker segment")
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
                i += 2
                continue
            length = int.from_bytes(data[i + 2:i + 4], "big")
            if marker in _JPEG_SOF:
                if i + 9 > n:
                    break
                return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
            if marker in (0xD9, 0xDA) or length < 2:  # end of image / start of scan before any frame header
                break
            i += 2 + length
        raise ValueError("CompressedImage JPEG has no frame header (SOF)")
    raise ValueError("CompressedImage is neither PNG nor JPEG")


def rgb_from_compressed_msg(msg: Any, budget: ReadBudget | None = None) -> np.ndarray:
    """CompressedImage (jpeg or png) -> (H, W, 3) uint8 RGB.

    The size the header declares is checked against ``max_image_pixels``
    before OpenCV decodes (and allocates) anything.
    """
    import cv2

    data = bytes(msg.data)
    w, h = compressed_size(data)
    max_px = (budget or DEFAULT_BUDGET).max_image_pixels
    if w * h > max_px:
        raise ValueError(f"CompressedImage declares {w}x{h} pixels, over the read budget's {max_px} (max_image_pixels)")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"CompressedImage ({msg.format!r}) does not decode")
    return np.ascontiguousarray(img[..., ::-1])


def depth_from_msg(msg: Any, budget: ReadBudget | None = None) -> np.ndarray:
    """Depth Image -> (H, W) float32 metres: ``32FC1`` is metres, ``16UC1`` millimetres (0 = none -> NaN)."""
    endian = ">" if msg.is_bigendian else "<"
    if msg.encoding == "32FC1":
        return _image_array(msg, 1, 4, endian + "f4", budget).astype(np.float32)
    if msg.encoding == "16UC1":
        mm = _image_array(msg, 1, 2, endian + "u2", budget)
        out = mm.astype(np.float32) / 1000.0
        out[mm == 0] = np.nan
        return out
    raise ValueError(f"depth encoding {msg.encoding!r} is not 32FC1 (m) or 16UC1 (mm)")
