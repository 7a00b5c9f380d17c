"""Photoneo scans: PLY files in the scanner frame, mm or m (docs/raw-format.md).

PhoXi exports organised clouds: one vertex per pixel, NaN where the sensor
saw nothing. :func:`read_scan` converts to metres, drops non-finite points
(counting them) and applies the sanity checks that catch a wrong ``units``
setting: a scan must keep points, and its bounding-box diagonal must lie in
0.01–10 m.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.pipeline.sources.limits import DEFAULT_BUDGET, ReadBudget, episode_rel, open_episode_file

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


_PLY_TYPES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
              "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_PLY_HEADER_MAX = 1 << 16


def check_ply_header(f, label: str, budget: ReadBudget) -> None:
    """Check the element counts a PLY header declares against the bytes after it and the budget.

    f: the open binary file, at its start (left at its start). Each element
    needs at least (binary) its properties' sizes, list properties their count
    field, or (ASCII) two characters per property per row; a header that
    declares more than the body can hold, or more than ``max_points``
    vertices, is refused before plyfile allocates the declared rows.
    """
    head = f.read(_PLY_HEADER_MAX)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        f.seek(0)
        return  # not a PLY (or a header too long): plyfile reports it
    nl = head.find(b"\n", end)
    body_start = (nl + 1) if nl >= 0 else len(head)
    size = os.fstat(f.fileno()).st_size
    body = size - body_start
    fmt = "ascii"
    elements: list[list] = []  # [name, count, min bytes per row]
    for raw in head[:end].decode("ascii", "replace").splitlines():
        words = raw.split()
        if not words:
            continue
        if words[0] == "format" and len(words) > 1:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            try:
                count = int(words[2])
            except ValueError:
                raise EpisodeError(f"{label}: unreadable or truncated PLY (element {words[1]} count {words[2]!r})") from None
            if count < 0:
                raise EpisodeError(f"{label}: unreadable or truncated PLY (element {words[1]} count {count})")
            elements.append([words[1], count, 0])
        elif words[0] == "property" and elements and len(words) >= 3:
            if fmt == "ascii":
                elements[-1][2] += 2  # one character and a separator
            elif words[1] == "list" and len(words) >= 5:
                elements[-1][2] += _PLY_TYPES.get(words[2], 1)  # the list's length field
            else:
                elements[-1][2] += _PLY_TYPES.get(words[1], 1)
    need = 0
    for name, count, row in elements:
        if name == "vertex" and count > budget.max_points:
            raise EpisodeError(f"{label}: PLY declares {count} vertices, over the read budget's "
                               f"{budget.max_points} (max_points)")
        need += count * max(row, 1)
    if need > body:
        counts = ", ".join(f"element {n} {c}" for n, c, _ in elements)
        raise EpisodeError(f"{label}: unreadable or truncated PLY (its header declares {counts}, needing at least "
                           f"{need} bytes, but {max(body, 0)} follow it)")
    f.seek(0)


def read_ply_elements(path: Path, label: str, budget: ReadBudget, root: Path | None, elements: tuple[str, ...],
                      missing: str) -> list[np.ndarray]:
    """The data of PLY ``elements`` (the first one a ``vertex`` element with x, y, z), read under the budget:
    a regular file inside ``root``, its header checked against the bytes present first. EpisodeError
    ``label: missing`` when an element is absent, one line for unreadable bytes or a vertex without x, y, z."""
    from plyfile import PlyData

    with open_episode_file(root, episode_rel(path, root), label=label, max_bytes=budget.max_file_bytes) as f:
        check_ply_header(f, label, budget)
        try:
            ply = PlyData.read(f)
            data = [ply[name].data for name in elements]
        except KeyError as exc:
            raise EpisodeError(f"{label}: {missing}") from exc
        except Exception as exc:  # plyfile raises PlyParseError, ValueError, EOFError... on bad bytes
            why = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
            raise EpisodeError(f"{label}: unreadable or truncated PLY ({why})") from exc
    names = data[0].dtype.names or ()
    if not all(c in names for c in "xyz"):
        raise EpisodeError(f"{label}: PLY vertex lacks x, y, z (has {list(names)})")
    return data


def read_scan(path: Path, units: str, label: str | None = None, budget: ReadBudget | None = None,
              root: Path | None = None) -> Scan:
    """Read one PLY scan. ``units`` is ``calibration.scanner.units`` (mm | m).

    label: how the file is named in error messages (default: its name).
    budget: the read budget (default: the defaults); root: the episode
    directory the file must lie in (None: a file of its own, e.g. from the
    command line; it must still be a regular file).
    Raises EpisodeError for a FIFO/device or a symlink leaving ``root``, a
    file over ``max_file_mb``, a header declaring more vertices than the file
    holds or than ``max_points``, an unreadable or truncated file, missing
    x/y/z, unknown units, an empty scan after dropping NaNs, or a
    bounding-box diagonal outside BBOX_DIAGONAL_RANGE_M.
    """
    label = label or Path(path).name
    budget = budget or DEFAULT_BUDGET
    if units not in UNIT_SCALE:
        raise EpisodeError(f"{label}: scanner units {units!r} are not mm or m")
    (vertex,) = read_ply_elements(path, label, budget, root, ("vertex",), "PLY has no vertex element")
    names = vertex.dtype.names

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
