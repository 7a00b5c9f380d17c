"""Legacy ASCII VTK meshes (``# vtk DataFile Version 3.0``): the reader of a ``kind: fem_press`` episode's
``fem/`` files (docs/ndcf.md).

``UNSTRUCTURED_GRID`` with tetrahedra for volumes, ``POLYDATA`` with polygons for
surfaces, as :mod:`contactkit.sim.fem_mesh` writes them. Every count is checked
against the read budget and against the values present before anything is allocated.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.pipeline.sources.limits import DEFAULT_BUDGET, episode_rel, open_episode_file

__all__ = ["VtkMesh", "read_vtk"]


@dataclass
class VtkMesh:
    """A mesh read from a legacy VTK file.

    points: (V, 3) float64; cells: (C, k) int64 (k = 4 for tets, 3 for
    triangles, ragged polygons as a list when k varies); cell_type: "tet" or
    "polygon"; cell_data / point_data: named arrays.
    """

    points: np.ndarray
    cells: np.ndarray | list
    cell_type: str
    point_data: dict
    cell_data: dict


def read_vtk(path: Path, budget=None, root: Path | None = None, label: str | None = None) -> VtkMesh:
    """Read a legacy ASCII VTK file written by :func:`contactkit.sim.fem_mesh.write_vtk_tets` /
    :func:`contactkit.sim.fem_mesh.write_vtk_polydata`.

    budget: a :class:`~contactkit.pipeline.sources.limits.ReadBudget` (default:
    the defaults): the file's size (``max_file_mb``), its point and cell
    counts (``max_cells``) and each cell's size (``max_cell_size``) are
    checked, every declared count against the values actually present,
    before anything is allocated. root: the episode directory the file must
    lie in (symlinks leaving it, FIFOs and devices are refused).
    label: the file's name in errors (default ``fem/<name>``).
    Raises EpisodeError naming the file when it is truncated, over the budget
    or not this format.
    """
    budget = budget or DEFAULT_BUDGET
    path = Path(path)
    name = path.name
    label = label or f"fem/{name}"
    try:
        with open_episode_file(root, episode_rel(path, root), "r", label=label, max_bytes=budget.max_file_bytes) as f:
            tokens = f.read().split("\n")
    except UnicodeDecodeError as exc:
        raise EpisodeError(f"{label}: unreadable ({exc})") from exc
    except OSError as exc:
        raise EpisodeError(f"{label}: unreadable ({exc})") from exc
    if len(tokens) < 4 or not tokens[0].startswith("# vtk DataFile") or tokens[2].strip() != "ASCII":
        raise EpisodeError(f"{label}: not a legacy ASCII VTK file")
    words = " ".join(tokens[3:]).split()
    del tokens
    pos = 0

    def take(k: int) -> list[str]:
        nonlocal pos
        if k < 0 or pos + k > len(words):
            raise EpisodeError(f"{label}: truncated VTK file")
        out = words[pos:pos + k]
        pos += k
        return out

    def count(word: str, what: str) -> int:
        n = int(word)
        if n < 0:
            raise EpisodeError(f"{label}: negative {what} count {n}")
        if n > budget.max_cells:
            raise EpisodeError(f"{label}: {n} {what} are over the read budget's {budget.max_cells} (max_cells)")
        return n

    try:
        kw = take(2)
        if kw[0] != "DATASET" or kw[1] not in ("UNSTRUCTURED_GRID", "POLYDATA"):
            raise EpisodeError(f"{label}: unsupported VTK dataset {' '.join(kw)}")
        dataset = kw[1]
        points = cells = None
        cell_type = "tet" if dataset == "UNSTRUCTURED_GRID" else "polygon"
        point_data: dict = {}
        cell_data: dict = {}
        section = None
        while pos < len(words):
            key = take(1)[0]
            if key == "POINTS":
                n_word, _ = take(2)
                n = count(n_word, "points")
                points = np.asarray(take(3 * n), np.float64).reshape(-1, 3)
            elif key in ("CELLS", "POLYGONS"):
                n_word, size_word = take(2)
                n = count(n_word, "cells")
                size = int(size_word)
                if size < 0 or size > len(words) - pos:
                    raise EpisodeError(f"{label}: {key} declares {size} values but {len(words) - pos} follow (truncated)")
                if n > size:
                    raise EpisodeError(f"{label}: {key} declares {n} cells in {size} values (each cell needs one)")
                flat = np.asarray(take(size), np.int64)
                polys, i = [], 0
                for c in range(n):
                    k = int(flat[i]) if i < size else -1
                    if k < 1 or k > budget.max_cell_size:
                        raise EpisodeError(f"{label}: cell {c} has {k} vertices (1 to {budget.max_cell_size} allowed, "
                                           f"max_cell_size)")
                    if i + 1 + k > size:
                        raise EpisodeError(f"{label}: cell {c} runs past the {size} values {key} declares (truncated)")
                    polys.append(flat[i + 1:i + 1 + k])
                    i += k + 1
                if i != size:
                    raise EpisodeError(f"{label}: {key} declares {size} values but its {n} cells use {i}")
                sizes = {len(p) for p in polys}
                cells = np.stack(polys) if len(sizes) == 1 else [p for p in polys]
                if n == 0:
                    cells = np.zeros((0, 3), np.int64)
            elif key == "CELL_TYPES":
                n = count(take(1)[0], "cell types")
                types = set(take(n))
                if types - {"10"}:
                    raise EpisodeError(f"{label}: only tetrahedra (VTK type 10) are supported, got {sorted(types)}")
            elif key in ("CELL_DATA", "POINT_DATA"):
                count(take(1)[0], "data values")
                section = cell_data if key == "CELL_DATA" else point_data
            elif key in ("SCALARS", "VECTORS"):
                owner = cells if section is cell_data else points
                if section is None or owner is None:
                    raise EpisodeError(f"{label}: {key} outside a CELL_DATA / POINT_DATA section")
                if key == "SCALARS":
                    arr_name, _, _ = take(3)
                    if pos < len(words) and words[pos] == "LOOKUP_TABLE":
                        take(2)
                    section[arr_name] = np.asarray(take(len(owner)), np.float64)
                else:
                    arr_name, _ = take(2)
                    section[arr_name] = np.asarray(take(3 * len(owner)), np.float64).reshape(-1, 3)
            else:
                raise EpisodeError(f"{label}: unexpected VTK keyword {key[:40]!r}")
    except ValueError as exc:
        raise EpisodeError(f"{label}: malformed number in VTK file ({str(exc)[:120]})") from exc
    if points is None or cells is None:
        raise EpisodeError(f"{label}: VTK file has no POINTS or cells")
    if not np.all(np.isfinite(points)):
        raise EpisodeError(f"{label}: non-finite vertex positions")
    if len(cells) and isinstance(cells, np.ndarray) and (cells.min() < 0 or cells.max() >= len(points)):
        raise EpisodeError(f"{label}: cell indices out of range")
    if len(cells) and isinstance(cells, list) and any(len(p) and (p.min() < 0 or p.max() >= len(points)) for p in cells):
        raise EpisodeError(f"{label}: cell indices out of range")
    return VtkMesh(points, cells, cell_type, point_data, cell_data)
