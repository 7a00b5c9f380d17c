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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from contactkit.errors import EpisodeError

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

    def __init__(self, raw_dir: Path) -> None:
        self.raw_dir = Path(raw_dir)
        single = self.raw_dir / "log.mcap"
        bag = self.raw_dir / "log"
        if single.is_file() and bag.is_dir():
            raise EpisodeError("both log.mcap and log/ exist: keep one log per episode")
        if single.is_file():
            self.label = "log.mcap"
            self.files = [single]
        elif bag.is_dir():
            self.label = "log/"
            self.files = _rosbag2_files(bag)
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
                with open(path, "rb") as f:
                    summary = make_reader(f).get_summary()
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
                with open(path, "rb", buffering=0) as raw:
                    # A forward-only stream makes make_reader return its NonSeekingReader,
                    # which decodes chunk by chunk. The SeekingReader (mcap 1.6) queues
                    # every chunk's messages before yielding the first when
                    # log_time_order=False, and by time otherwise: neither is bounded.
                    stream = io.BufferedReader(_ForwardOnly(raw), buffer_size=1 << 20)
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


def _why(exc: Exception) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}"[:200] if text else type(exc).__name__


def _rosbag2_files(bag: Path) -> list[Path]:
    import yaml

    meta_path = bag / "metadata.yaml"
    if not meta_path.is_file():
        raise EpisodeError("log/: rosbag2 directory without metadata.yaml")
    try:
        info = yaml.safe_load(meta_path.read_text())["rosbag2_bagfile_information"]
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
        p = bag / name
        if not p.is_file():
            p = bag / Path(name).name
        if not p.is_file():
            raise EpisodeError(f"log/metadata.yaml lists {name}, which is missing")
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


def points_from_msg(msg: Any) -> np.ndarray:
    """PointCloud2 -> (H*W, 3) float32 x, y, z (NaN kept; organised clouds flattened).

    Raises ValueError when x, y, z are missing or the buffer is short.
    """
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
        offsets.append(f.offset)
    h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if h * w == 0:
        return np.zeros((0, 3), dtype=np.float32)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    buf = memoryview(msg.data)
    if len(buf) < (h - 1) * row + w * step:
        raise ValueError(f"PointCloud2 data has {len(buf)} bytes, needs {(h - 1) * row + w * step}")
    # Strided view: handles row padding (row_step > width * point_step) without a copy.
    view = np.ndarray(shape=(h, w), dtype=dt, buffer=buf, strides=(row, step))
    out = np.empty((h * w, 3), dtype=np.float32)
    for i, c in enumerate("xyz"):
        out[:, i] = view[c].reshape(-1)
    return out


def _image_array(msg: Any, channels: int, itemsize: int, dtype: str) -> np.ndarray:
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = memoryview(msg.data)
    if step < w * channels * itemsize or len(buf) < h * step:
        raise ValueError(f"Image data has {len(buf)} bytes for {h}x{w} with step {step}")
    shape = (h, w, channels) if channels > 1 else (h, w)
    strides = (step, channels * itemsize, itemsize) if channels > 1 else (step, itemsize)
    return np.ndarray(shape=shape, dtype=dtype, buffer=buf, strides=strides).copy()


def rgb_from_image_msg(msg: Any) -> np.ndarray:
    """Image (rgb8, bgr8, rgba8, bgra8, mono8) -> (H, W, 3) uint8 RGB."""
    enc = msg.encoding
    if enc in ("rgb8", "bgr8"):
        img = _image_array(msg, 3, 1, "u1")
        return img if enc == "rgb8" else np.ascontiguousarray(img[..., ::-1])
    if enc in ("rgba8", "bgra8"):
        img = _image_array(msg, 4, 1, "u1")[..., :3]
        return np.ascontiguousarray(img if enc == "rgba8" else img[..., ::-1])
    if enc == "mono8":
        img = _image_array(msg, 1, 1, "u1")
        return np.repeat(img[..., None], 3, axis=2)
    raise ValueError(f"image encoding {enc!r} is not one of rgb8, bgr8, rgba8, bgra8, mono8")


def rgb_from_compressed_msg(msg: Any) -> np.ndarray:
    """CompressedImage (jpeg or png) -> (H, W, 3) uint8 RGB."""
    import cv2

    img = cv2.imdecode(np.frombuffer(memoryview(msg.data), dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"CompressedImage ({msg.format!r}) does not decode")
    return np.ascontiguousarray(img[..., ::-1])


def depth_from_msg(msg: Any) -> np.ndarray:
    """Depth Image -> (H, W) float32 metres: ``32FC1`` is metres, ``16UC1`` millimetres (0 = none -> NaN)."""
    endian = ">" if msg.is_bigendian else "<"
    if msg.encoding == "32FC1":
        return _image_array(msg, 1, 4, endian + "f4").astype(np.float32)
    if msg.encoding == "16UC1":
        mm = _image_array(msg, 1, 2, endian + "u2")
        out = mm.astype(np.float32) / 1000.0
        out[mm == 0] = np.nan
        return out
    raise ValueError(f"depth encoding {msg.encoding!r} is not 32FC1 (m) or 16UC1 (mm)")
