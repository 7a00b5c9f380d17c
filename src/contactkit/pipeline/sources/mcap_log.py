"""Streaming reader of a raw episode's ROS 2 log, plus message decoders.

The log is ``log.mcap`` or a rosbag2 directory ``log/`` (``metadata.yaml``
and split ``*.mcap`` files, read in the order it lists them); see
docs/raw-format.md. Messages are decoded with ``mcap`` and
``mcap-ros2-support`` one at a time in file order, so a log of any size is
read in bounded memory. Every failure (truncated file, bad chunk, undecodable
message) becomes an EpisodeError naming the file.

The ``*_from_msg`` helpers turn decoded messages into SI numpy arrays.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.pipeline.sources.limits import (
    DEFAULT_BUDGET,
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
    "stamp_ns",
    "wrench_from_msg",
    "pose_from_msg",
    "points_from_msg",
    "rgb_from_image_msg",
    "rgb_from_compressed_msg",
    "depth_from_msg",
]


@dataclass(frozen=True)
class LogMessage:
    """One decoded message: topic, schema name, log time (ns), decoded ROS message."""

    topic: str
    datatype: str
    log_time_ns: int
    msg: Any
    file: str  # path relative to the episode dir, for error messages


class McapLog:
    """A raw episode's log: ``log.mcap`` or a rosbag2 ``log/`` directory.

    raw_dir: the episode directory. Construction checks that the files exist
    (and reads ``metadata.yaml``); :meth:`channels` reads each file's summary,
    which also detects truncation (the footer is missing).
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
            self.files = [single]
        elif has_bag:
            check_dir(bag, self.raw_dir, "log/")
            self.label = "log/"
            self.files = _rosbag2_files(self.raw_dir, bag, self.budget)
        else:
            raise EpisodeError("no log.mcap or log/ (rosbag2 directory) in the episode")
        self._channels: dict[str, str] | None = None

    def rel(self, path: Path) -> str:
        return path.relative_to(self.raw_dir).as_posix()

    def channels(self) -> dict[str, str]:
        """topic -> schema name (e.g. ``geometry_msgs/msg/WrenchStamped``) over all files."""
        if self._channels is not None:
            return self._channels
        from mcap.reader import make_reader

        out: dict[str, str] = {}
        for path in self.files:
            try:
                with open_episode_file(self.raw_dir, self.rel(path)) as f:
                    bounded = _Bounded(f, self.rel(path), self.budget.max_record_bytes, seekable=True)
                    summary = make_reader(bounded).get_summary()
            except EpisodeError:
                raise
            except Exception as exc:  # the mcap library raises many types for bad bytes
                raise EpisodeError(f"{self.rel(path)}: unreadable or truncated MCAP ({_why(exc)})") from exc
            if summary is None:
                # A valid MCAP may omit the summary; a ros2 bag never does, and
                # without it we cannot know the topics before streaming.
                raise EpisodeError(f"{self.rel(path)}: MCAP has no summary section (truncated or not closed)")
            for ch in summary.channels.values():
                schema = summary.schemas.get(ch.schema_id)
                name = schema.name if schema is not None else ""
                if ch.topic in out and out[ch.topic] != name:
                    raise EpisodeError(
                        f"{self.label}: topic {ch.topic} has two types ({out[ch.topic]} and {name})"
                    )
                out[ch.topic] = name
        self._channels = out
        return out

    def iter_messages(self, topics: set[str] | None = None) -> Iterator[LogMessage]:
        """Decoded messages of ``topics`` (all when None), in file order.

        File order is write order, so each topic's messages come in the order
        the recorder wrote them; the caller checks stamps are increasing.
        """
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        for path in self.files:
            rel = self.rel(path)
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
                    reader = make_reader(stream, validate_crcs=True, decoder_factories=[DecoderFactory()])
                    it = reader.iter_decoded_messages(
                        topics=None if topics is None else sorted(topics), log_time_order=False
                    )
                    for schema, channel, message, decoded in it:
                        yield LogMessage(channel.topic, schema.name if schema else "", message.log_time, decoded, rel)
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


def _why(exc: Exception) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}"[:200] if text else type(exc).__name__


def _rosbag2_files(raw_dir: Path, bag: Path, budget: ReadBudget) -> list[Path]:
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
    if storage != "mcap":
        raise EpisodeError(f"log/metadata.yaml: storage_identifier is {storage!r}; only mcap is supported")
    if info.get("compression_format"):
        raise EpisodeError("log/metadata.yaml: file-level bag compression is not supported; use MCAP chunk compression")
    if not names:
        raise EpisodeError("log/metadata.yaml: lists no files")
    files = []
    for name in names:
        # rosbag2 writes paths relative to the bag directory (older versions
        # prefixed the bag's own name); accept both.
        if not isinstance(name, str):
            raise EpisodeError(f"log/metadata.yaml lists {name!r}, which is not a file name")
        p = bag / name
        if not os.path.lexists(p):
            p = bag / Path(name).name
        if not os.path.lexists(p):
            raise EpisodeError(f"log/metadata.yaml lists {name}, which is missing")
        check_regular(p, raw_dir, f"log/{name}")
        files.append(p)
    return files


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
