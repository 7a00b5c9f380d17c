"""Tactile shear fields: dense flow against a base frame, base resets, mean pooling (thesis 7.3.1.1).

The shear field of a GelSight frame is the dense optical flow of the markers
from a base frame ``I_r`` to the current frame ``I_t`` (Eq. 7.5), in
full-resolution pixels (u right, v down, the flow at each *base* pixel).
The base is reset whenever the grasp state changes (grasped -> released or
back), so the field shows the deformation caused by external forces after
the grasp, not the grasp itself. Each field is mean-pooled to an
``H_S x W_S`` grid (rows x cols, default 13 x 18; cell edges at
``round(linspace(0, H, H_S + 1))``, likewise for columns) before it is drawn.

Two flow methods: ``farneback`` (the thesis's, OpenCV's
``calcOpticalFlowFarneback`` with the lab's parameters ``(0.5, 3, 15, 3, 5,
1.2, 0)``, about 75 frames/s/core at 320x240) and ``dis`` (OpenCV's DIS,
``PRESET_FAST``, about ten times faster; its pooled error is reported
beside Farneback's in docs/results/shear.md).

:func:`shear_episode` is the body of the pipeline's ``shear`` stage; it
writes ``labels.zarr/<episode>/shear_<side>`` (docs/data-layout.md).
Frames stream one at a time: an episode of any length runs in bounded memory.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.datasets.shear import cell_edges
from contactkit.errors import ContactkitError, EpisodeError

__all__ = [
    "ShearConfig",
    "FLOW_METHODS",
    "cell_edges",
    "pool_grid",
    "grasp_state_at",
    "base_indices",
    "FlowEngine",
    "compute_shear",
    "iter_shear",
    "to_gray",
    "ShearResult",
    "shear_episode",
    "parse_grid",
    "LABELER_VERSION",
]

FLOW_METHODS = ("farneback", "dis")
LABELER_VERSION = 1


@dataclasses.dataclass(frozen=True)
class ShearConfig:
    """How shear fields are computed (the ``shear`` stage's ``params``)."""

    grid: tuple[int, int] = (13, 18)
    """(H_S, W_S): pooled rows x columns."""
    method: str = "farneback"
    """Flow method: ``farneback`` (thesis) or ``dis`` (fast)."""
    farneback: tuple[float, int, int, int, int, float, int] = (0.5, 3, 15, 3, 5, 1.2, 0)
    """pyr_scale, levels, winsize, iterations, poly_n, poly_sigma, flags."""
    dis_preset: str = "fast"
    """DIS preset: ``ultrafast``, ``fast`` or ``medium``."""
    reset_on_grasp_change: bool = True
    """Reset the base frame when the grasp state changes (7.3.1.1); False: frame 0 is the only base."""

    def __post_init__(self) -> None:
        grid = tuple(int(g) for g in self.grid)
        if len(grid) != 2 or min(grid) < 1:
            raise ContactkitError(f"shear grid must be two positive ints (rows, cols), got {self.grid!r}")
        object.__setattr__(self, "grid", grid)
        object.__setattr__(self, "farneback", tuple(self.farneback))
        if self.method not in FLOW_METHODS:
            raise ContactkitError(f"shear method {self.method!r} unknown; use one of {', '.join(FLOW_METHODS)}")
        if self.dis_preset not in ("ultrafast", "fast", "medium"):
            raise ContactkitError(f"dis_preset {self.dis_preset!r} unknown; use ultrafast, fast or medium")
        if len(self.farneback) != 7:
            raise ContactkitError("farneback needs 7 parameters: pyr_scale, levels, winsize, iterations, "
                                  "poly_n, poly_sigma, flags")

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "ShearConfig":
        """Build from a config dict; unknown keys are errors (they are usually typos)."""
        return _from_mapping(cls, cfg, what="shear config",
                             convert={"grid": lambda g: parse_grid(g) if isinstance(g, str) else g})

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


def parse_grid(text: str) -> tuple[int, int]:
    """``"13x18"`` -> ``(13, 18)`` (rows x cols)."""
    try:
        rows, cols = (int(x) for x in str(text).lower().split("x"))
    except ValueError:
        raise ContactkitError(f"grid {text!r}: expected ROWSxCOLS, e.g. 13x18") from None
    if rows < 1 or cols < 1:
        raise ContactkitError(f"grid {text!r}: rows and cols must be >= 1")
    return rows, cols


# ----------------------------------------------------------------------------- pooling


def pool_grid(flow: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Mean of ``flow`` (H, W, C) over each cell of a (H_S, W_S) grid: (H_S, W_S, C) float32.

    Two ``np.add.reduceat`` passes (rows, then columns): one sweep over the
    image, about 0.5 ms at 320x240 — small beside the fast flow's ~1 ms.
    """
    H, W, C = flow.shape
    re, ce = cell_edges(H, grid[0]), cell_edges(W, grid[1])
    s = np.add.reduceat(np.add.reduceat(flow, re[:-1], axis=0), ce[:-1], axis=1)
    area = np.diff(re)[:, None, None] * np.diff(ce)[None, :, None]
    return (s / area).astype(np.float32)


# ----------------------------------------------------------------------------- base resets


def grasp_state_at(t_frames: np.ndarray, t_grasp: np.ndarray | None, grasped: np.ndarray | None) -> np.ndarray:
    """(N,) bool grasp state at each frame time: the latest ``grasped`` sample at or before it.

    Frames before the first sample take the first sample's state (the state
    is unknown there, and a reset on the first message would be spurious).
    No grasp stream at all: every frame is released.
    """
    t_frames = np.asarray(t_frames, dtype=np.int64)
    if t_grasp is None or grasped is None or len(t_grasp) == 0:
        return np.zeros(len(t_frames), dtype=bool)
    t_grasp = np.asarray(t_grasp, dtype=np.int64)
    grasped = np.asarray(grasped, dtype=bool)
    idx = np.searchsorted(t_grasp, t_frames, side="right") - 1
    return grasped[np.maximum(idx, 0)]


def base_indices(states: np.ndarray, reset: bool = True) -> np.ndarray:
    """(N,) int64: each frame's base frame, the latest frame at which the state changed (frame 0 first)."""
    states = np.asarray(states, dtype=bool)
    if len(states) == 0:
        return np.zeros(0, dtype=np.int64)
    if not reset:
        return np.zeros(len(states), dtype=np.int64)
    change = np.r_[True, states[1:] != states[:-1]]
    return np.maximum.accumulate(np.where(change, np.arange(len(states)), 0)).astype(np.int64)


# ----------------------------------------------------------------------------- flow


class FlowEngine:
    """Dense flow ``base -> frame`` (H, W, 2) float32 px of grey uint8 images, by the configured method."""

    def __init__(self, config: ShearConfig):
        import cv2

        self.config = config
        self._cv2 = cv2
        if config.method == "dis":
            preset = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                      "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}[config.dis_preset]
            self._dis = cv2.DISOpticalFlow_create(preset)

    def __call__(self, base: np.ndarray, frame: np.ndarray) -> np.ndarray:
        if self.config.method == "farneback":
            p = self.config.farneback
            return self._cv2.calcOpticalFlowFarneback(base, frame, None, float(p[0]), int(p[1]), int(p[2]),
                                                      int(p[3]), int(p[4]), float(p[5]), int(p[6]))
        return self._dis.calc(base, frame, None)


def to_gray(frame: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey of an (H, W, 3) RGB or (H, W) frame."""
    import cv2

    frame = np.asarray(frame)
    if frame.ndim == 2:
        return np.ascontiguousarray(frame, dtype=np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(frame, dtype=np.uint8), cv2.COLOR_RGB2GRAY)


@dataclasses.dataclass
class ShearResult:
    """Shear fields of one sensor's frames.

    ``shear``: (N, H_S, W_S, 2) float32 px (u, v), base -> frame;
    ``magnitude``: (N, H_S, W_S) float32 px; ``base_index``: (N,) int64;
    ``grasped``: (N,) bool grasp state at each frame; ``frame_size``: (H, W).
    """

    shear: np.ndarray
    magnitude: np.ndarray
    base_index: np.ndarray
    grasped: np.ndarray
    frame_size: tuple[int, int]


def iter_shear(frames: Iterable[np.ndarray], states: np.ndarray, config: ShearConfig,
               label: str = "frames") -> Iterator[np.ndarray]:
    """Pooled shear (H_S, W_S, 2) float32 of each frame, streaming; the base resets where ``states`` change.

    ``frames``: (H, W, 3) uint8 RGB or (H, W) grey, one per entry of ``states``.
    """
    engine = FlowEngine(config)
    bases = base_indices(states, config.reset_on_grasp_change)
    base = None
    shape = None
    n = 0
    for k, frame in enumerate(frames):
        if k >= len(bases):
            raise EpisodeError(f"{label}: more frames than frame times ({len(bases)})")
        g = to_gray(frame)
        if shape is None:
            shape = g.shape
            if g.shape[0] < config.grid[0] or g.shape[1] < config.grid[1]:
                raise EpisodeError(f"{label}: {g.shape[1]}x{g.shape[0]} frames are smaller than the "
                                   f"{config.grid[0]}x{config.grid[1]} grid")
        elif g.shape != shape:
            raise EpisodeError(f"{label}: frame {k} is {g.shape[1]}x{g.shape[0]}, earlier frames {shape[1]}x{shape[0]}")
        if bases[k] == k:
            base = g
            yield np.zeros((*config.grid, 2), np.float32)
        else:
            yield pool_grid(engine(base, g), config.grid)
        n += 1
    if n != len(bases):
        raise EpisodeError(f"{label}: {n} frames but {len(bases)} frame times")


def compute_shear(frames: Iterable[np.ndarray], t_frames: np.ndarray, t_grasp: np.ndarray | None,
                  grasped: np.ndarray | None, config: ShearConfig | None = None,
                  label: str = "frames") -> ShearResult:
    """Shear fields of a tactile frame sequence (all in memory: N x H_S x W_S x 2 floats).

    Args:
        frames: (H, W, 3) uint8 RGB frames (an iterable, consumed once).
        t_frames: (N,) int64 ns frame times.
        t_grasp, grasped: the ``grasped`` stream ((M,) int64 ns, (M,) bool), or None.
        config: flow method, grid, reset rule.
    """
    config = config or ShearConfig()
    states = grasp_state_at(t_frames, t_grasp, grasped)
    sizes: list[tuple[int, int]] = []

    def note_size(it):
        for f in it:
            if not sizes:
                sizes.append(tuple(np.asarray(f).shape[:2]))
            yield f

    fields = list(iter_shear(note_size(frames), states, config, label))
    shear = np.stack(fields) if fields else np.zeros((0, *config.grid, 2), np.float32)
    return ShearResult(shear=shear, magnitude=np.linalg.norm(shear, axis=-1).astype(np.float32),
                       base_index=base_indices(states, config.reset_on_grasp_change), grasped=states,
                       frame_size=sizes[0] if sizes else (0, 0))


# ----------------------------------------------------------------------------- the stage body


def _read_stream(group: Any, name: str, label: str) -> tuple[np.ndarray, Any]:
    if name not in group:
        raise EpisodeError(f"{label}: stream {name!r} is missing from the episode store")
    g = group[name]
    if "t" not in g or "data" not in g:
        raise EpisodeError(f"{label}: stream {name!r} lacks its 't' or 'data' array")
    return np.asarray(g["t"][...], dtype=np.int64), g["data"]


def shear_episode(episode_group: Any, dest: Path, side: str, config: Mapping[str, Any] | ShearConfig | None) -> dict:
    """Write ``shear_<side>`` of one episode of ``episodes.zarr`` as a zarr group at ``dest``.

    Reads ``gelsight_<side>`` (frames) and, when present, ``grasped``.
    Writes ``t`` (N,) int64 ns (the frame times), ``data`` (N, H_S, W_S, 2)
    float32 px, ``magnitude`` (N, H_S, W_S) float32 px, ``base_index`` (N,)
    int64, ``grasped`` (N,) bool; attributes ``units``, ``frame``,
    ``labeler`` (name, version, config), ``frame_size`` [H, W], ``grid``.

    Raises:
        EpisodeError: the tactile stream is missing, empty or malformed.
    """
    import zarr

    cfg = config if isinstance(config, ShearConfig) else ShearConfig.from_mapping(config)
    stream = f"gelsight_{side}"
    label = f"episode store {stream}"
    t, data = _read_stream(episode_group, stream, label)
    if len(t) == 0:
        raise EpisodeError(f"{label}: no frames")
    if data.shape[0] != len(t) or len(data.shape) != 4 or data.shape[3] != 3:
        raise EpisodeError(f"{label}: data {data.shape} does not match {len(t)} stamps of (H, W, 3) frames")
    if np.any(np.diff(t) <= 0):
        raise EpisodeError(f"{label}: frame times are not strictly increasing")
    if "grasped" in episode_group:
        tg, gd = _read_stream(episode_group, "grasped", "episode store grasped")
        grasped = np.asarray(gd[...], dtype=bool)
    else:
        tg, grasped = None, None
    states = grasp_state_at(t, tg, grasped)
    bases = base_indices(states, cfg.reset_on_grasp_change)
    H_S, W_S = cfg.grid
    root = zarr.open_group(Path(dest), mode="w", zarr_format=3)
    root.attrs.update({
        "units": "px", "frame": f"gelsight_{side} image (u right, v down)",
        "labeler": {"name": "shear", "version": LABELER_VERSION, "config": cfg.to_dict()},
        "frame_size": [int(data.shape[1]), int(data.shape[2])], "grid": [H_S, W_S],
        "doc": "mean-pooled optical flow base -> frame; base reset when the grasp state changes",
    })
    root.create_array("t", data=t)
    out = root.create_array("data", shape=(len(t), H_S, W_S, 2), dtype="float32", chunks=(256, H_S, W_S, 2))
    mag = root.create_array("magnitude", shape=(len(t), H_S, W_S), dtype="float32", chunks=(256, H_S, W_S))
    root.create_array("base_index", data=bases)
    root.create_array("grasped", data=states)
    buf: list[np.ndarray] = []
    start = 0

    def flush():
        nonlocal start, buf
        if buf:
            block = np.stack(buf)
            out[start:start + len(block)] = block
            mag[start:start + len(block)] = np.linalg.norm(block, axis=-1)
            start += len(block)
            buf = []

    # frame by frame, read a chunk at a time (image streams hold several frames a chunk)
    step = max(1, int(data.chunks[0]))
    frames = (frame for lo in range(0, len(t), step) for frame in data[lo:min(lo + step, len(t))])
    for s in iter_shear(frames, states, cfg, label):
        buf.append(s)
        if len(buf) == 256:
            flush()
    flush()
    return {"frames": int(len(t)), "resets": int(len(np.unique(bases))), "method": cfg.method}
