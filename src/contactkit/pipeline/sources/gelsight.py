"""GelSight videos: ``gelsight/<side>.mp4`` with ``gelsight/<side>.csv`` frame times.

The video carries the frames, the CSV (``frame,t_ns``) their capture times on
the GelSight clock (docs/raw-format.md). Frames are decoded one at a time
with OpenCV's FFmpeg backend, so a long video never sits in memory; the
reader counts what it decodes and compares it with the container's frame
count, which is how a truncated file shows.
"""

from __future__ import annotations

from array import array
from pathlib import Path
from typing import Iterator

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.pipeline.sources.limits import (DEFAULT_BUDGET, ReadBudget, check_regular, episode_rel,
                                               open_episode_file)

__all__ = ["read_frame_times", "iter_video_frames"]


_MAX_ROW_CHARS = 256  # a row is two int64s: anything longer is not a frame-times row


def read_frame_times(path: Path, label: str | None = None, budget: ReadBudget | None = None,
                     root: Path | None = None) -> np.ndarray:
    """The CSV's ``t_ns`` column, (N,) int64, checking frames are numbered 0..N-1.

    Streams the file row by row into an int64 buffer: memory is 8 bytes per
    row (plus the buffer's growth), whatever the file holds. More than the
    budget's ``max_csv_rows`` rows, a row longer than 256 characters, a FIFO
    or a symlink leaving ``root`` (the episode directory, when given) is an
    EpisodeError.
    """
    label = label or Path(path).name
    budget = budget or DEFAULT_BUDGET
    cap = budget.max_csv_rows
    out = array("q")
    try:
        with open_episode_file(root, episode_rel(path, root), "r", label=label, max_bytes=budget.max_file_bytes) as f:
            header = f.readline(_MAX_ROW_CHARS)
            if [c.strip() for c in header.strip().split(",")] != ["frame", "t_ns"]:
                raise EpisodeError(f"{label}: header must be 'frame,t_ns'")
            i = 0
            while True:
                line = f.readline(_MAX_ROW_CHARS)
                if not line:
                    break
                if len(line) == _MAX_ROW_CHARS and not line.endswith("\n"):
                    raise EpisodeError(f"{label}: row {i + 2} is longer than {_MAX_ROW_CHARS} characters")
                text = line.strip()
                if not text:
                    continue
                if i >= cap:
                    raise EpisodeError(f"{label}: more than {cap} rows, over the read budget (max_csv_rows)")
                try:
                    frame, t_ns = (int(c) for c in text.split(","))
                except ValueError as exc:
                    raise EpisodeError(f"{label}: row {i + 2} is not two integers: {text[:80]!r}") from exc
                if frame != i:
                    raise EpisodeError(f"{label}: row {i + 2} has frame {frame}, expected {i}")
                try:
                    out.append(t_ns)
                except OverflowError as exc:
                    raise EpisodeError(f"{label}: row {i + 2} has t_ns {t_ns}, outside int64") from exc
                i += 1
    except UnicodeDecodeError as exc:
        raise EpisodeError(f"{label}: unreadable ({exc.__class__.__name__})") from exc
    except OSError as exc:
        raise EpisodeError(f"{label}: unreadable ({exc.__class__.__name__})") from exc
    return np.frombuffer(out, dtype=np.int64).copy() if len(out) else np.zeros(0, np.int64)


def iter_video_frames(path: Path, label: str | None = None, budget: ReadBudget | None = None,
                      root: Path | None = None) -> Iterator[np.ndarray]:
    """Decoded frames of an MP4 as (H, W, 3) uint8 RGB, one at a time.

    Raises EpisodeError when the file is not a regular file (inside ``root``,
    the episode directory, when given), does not open, declares frames over
    ``max_image_pixels`` or more frames than ``max_csv_rows``, or when fewer
    frames decode than the container declares (a truncated or damaged file).
    """
    import cv2

    label = label or Path(path).name
    budget = budget or DEFAULT_BUDGET
    real = check_regular(path, root, label, budget.max_file_bytes)
    cap = cv2.VideoCapture(str(real))
    try:
        if not cap.isOpened():
            raise EpisodeError(f"{label}: video does not open (truncated, empty or unknown codec)")
        declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if w * h > budget.max_image_pixels:
            raise EpisodeError(f"{label}: frames of {w}x{h} pixels are over the read budget's "
                               f"{budget.max_image_pixels} (max_image_pixels)")
        if declared > budget.max_csv_rows:
            raise EpisodeError(f"{label}: declares {declared} frames, over the read budget's "
                               f"{budget.max_csv_rows} (max_csv_rows)")
        n = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            n += 1
            if n > budget.max_csv_rows:
                raise EpisodeError(f"{label}: more than {budget.max_csv_rows} frames (max_csv_rows)")
            yield np.ascontiguousarray(bgr[..., ::-1])
        if declared > 0 and n < declared:
            raise EpisodeError(f"{label}: only {n} of {declared} frames decode (truncated or damaged video)")
        if n == 0:
            raise EpisodeError(f"{label}: no frame decodes")
    finally:
        cap.release()
