"""Photoneo scans: PLY files in the scanner frame, mm or m (docs/raw-format.md).

PhoXi exports organised clouds: one vertex per pixel, NaN where the sensor
saw nothing. :func:`read_scan` converts to metres, drops non-finite points
(counting them) and applies the sanity checks that catch a wrong ``units``
setting: a scan must keep points, and its bounding-box diagonal must lie in
0.01–10 m.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactkit.errors import EpisodeError

__all__ = ["Scan", "read_scan", "UNIT_SCALE", "BBOX_DIAGONAL_RANGE_M"]

#: file units -> metres per unit.
UNIT_SCALE = {"mm": 1e-3, "m": 1.0}
#: accepted bounding-box diagonal of a scan after conversion, metres.
BBOX_DIAGONAL_RANGE_M = (0.01, 10.0)


@dataclass
class Scan:
    """One scan in the scanner frame S, metres, non-finite points removed.

    points: (N, 3) float32 m; normals: (N, 3) float32 or None;
    colors: (N, 3) uint8 RGB or None; dropped: how many non-finite points
    were removed; total: vertices in the file.
    """

    points: np.ndarray
    normals: np.ndarray | None
    colors: np.ndarray | None
    dropped: int
    total: int


def read_scan(path: Path, units: str, label: str | None = None) -> Scan:
    """Read one PLY scan. ``units`` is ``calibration.scanner.units`` (mm | m).

    label: how the file is named in error messages (default: its name).
    Raises EpisodeError for an unreadable or truncated file, missing x/y/z,
    unknown units, an empty scan after dropping NaNs, or a bounding-box
    diagonal outside BBOX_DIAGONAL_RANGE_M.
    """
    from plyfile import PlyData

    label = label or Path(path).name
    if units not in UNIT_SCALE:
        raise EpisodeError(f"{label}: scanner units {units!r} are not mm or m")
    try:
        ply = PlyData.read(str(path))
        vertex = ply["vertex"].data
    except KeyError as exc:
        raise EpisodeError(f"{label}: PLY has no vertex element") from exc
    except Exception as exc:  # plyfile raises PlyParseError, ValueError, EOFError... on bad bytes
        why = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise EpisodeError(f"{label}: unreadable or truncated PLY ({why})") from exc
    names = vertex.dtype.names or ()
    if not all(c in names for c in "xyz"):
        raise EpisodeError(f"{label}: PLY vertex lacks x, y, z (has {list(names)})")

    xyz = np.stack([vertex[c] for c in "xyz"], axis=1).astype(np.float64) * UNIT_SCALE[units]
    keep = np.all(np.isfinite(xyz), axis=1)
    total = len(xyz)
    dropped = int(total - keep.sum())
    if not keep.any():
        raise EpisodeError(f"{label}: scan is empty after dropping {dropped} non-finite points")
    xyz = xyz[keep]
    diag = float(np.linalg.norm(xyz.max(axis=0) - xyz.min(axis=0)))
    lo, hi = BBOX_DIAGONAL_RANGE_M
    if not lo <= diag <= hi:
        raise EpisodeError(
            f"{label}: bounding-box diagonal {diag:.4g} m is outside {lo:g}-{hi:g} m; "
            f"are calibration.scanner.units ({units}) right?"
        )
    normals = colors = None
    if all(c in names for c in ("nx", "ny", "nz")):
        normals = np.stack([vertex[c] for c in ("nx", "ny", "nz")], axis=1).astype(np.float32)[keep]
    if all(c in names for c in ("red", "green", "blue")):
        colors = np.stack([vertex[c] for c in ("red", "green", "blue")], axis=1).astype(np.uint8)[keep]
    return Scan(xyz.astype(np.float32), normals, colors, dropped, total)
