"""GelSight videos: ``gelsight/<side>.mp4`` with ``gelsight/<side>.csv`` frame times.

The video carries the frames, the CSV (``frame,t_ns``) their capture times on
the GelSight clock (docs/raw-format.md). Frames are decoded one at a time
with OpenCV's FFmpeg backend, so a long video never sits in memory; the
reader counts what it decodes and compares it with the container's frame
count, which is how a truncated file shows.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Iterator

import numpy as np

from contactkit.errors import EpisodeError

__all__ = ["read_frame_times", "iter_video_frames"]


def read_frame_times(path: Path, label: str | None = None) -> np.ndarray:
    """The CSV's ``t_ns`` column, (N,) int64, checking frames are numbered 0..N-1."""
    label = label or Path(path).name
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise EpisodeError(f"{label}: unreadable ({exc.__class__.__name__})") from exc
    if not rows or [c.strip() for c in rows[0]] != ["frame", "t_ns"]:
        raise EpisodeError(f"{label}: header must be 'frame,t_ns'")
    t = np.empty(len(rows) - 1, dtype=np.int64)
    for i, row in enumerate(rows[1:]):
        try:
            frame, t_ns = (int(c) for c in row)
        except ValueError as exc:
            raise EpisodeError(f"{label}: row {i + 2} is not two integers: {row!r}") from exc
        if frame != i:
            raise EpisodeError(f"{label}: row {i + 2} has frame {frame}, expected {i}")
        t[i] = t_ns
    return t


def iter_video_frames(path: Path, label: str | None = None) -> Iterator[np.ndarray]:
    """Decoded frames of an MP4 as (H, W, 3) uint8 RGB, one at a time.

    Raises EpisodeError when the file does not open, or when fewer frames
    decode than the container declares (a truncated or damaged file).
    """
    import cv2

    label = label or Path(path).name
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise EpisodeError(f"{label}: video does not open (truncated, empty or unknown codec)")
        declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        n = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            n += 1
            yield np.ascontiguousarray(bgr[..., ::-1])
        if declared > 0 and n < declared:
            raise EpisodeError(f"{label}: only {n} of {declared} frames decode (truncated or damaged video)")
        if n == 0:
            raise EpisodeError(f"{label}: no frame decodes")
    finally:
        cap.release()
