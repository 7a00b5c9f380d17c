"""Object and environment meshes: closed triangle meshes in ``meshes/<name>.ply`` (docs/raw-format.md, "Meshes").

The estimator of thesis chapter VI takes signed distances to these meshes (Eq. 6.5, 6.7), and a signed
distance takes its sign from the mesh being closed. :func:`read_mesh` reads one under the read budget and
refuses a mesh that is not closed (:func:`closed_mesh_problem`) with a one-line reason, so an episode with a
bad mesh is quarantined at ingest rather than giving wrong labels later.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.pipeline.sources.limits import DEFAULT_BUDGET, ReadBudget
from contactkit.pipeline.sources.ply import read_ply_elements

__all__ = ["Mesh", "read_mesh", "closed_mesh_problem"]


@dataclass
class Mesh:
    """A closed triangle mesh in its body's frame: vertices (V, 3) float64 m, faces (F, 3) int32 (wound outwards)."""

    vertices: np.ndarray
    faces: np.ndarray


def closed_mesh_problem(vertices: np.ndarray, faces: np.ndarray) -> str | None:
    """Why ``faces`` over ``vertices`` is not a closed, outward-wound mesh, or None when it is.

    Closed: every directed edge (a, b) of a triangle appears exactly once and its reverse (b, a) exactly
    once (each edge shared by two triangles that traverse it in opposite directions: watertight and
    consistently wound), and the enclosed volume (divergence theorem) is positive (wound outwards).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) < 4:
        return f"needs at least 4 triangles, has {len(f) if f.ndim == 2 else 0}"
    if np.any(f[:, 0] == f[:, 1]) or np.any(f[:, 1] == f[:, 2]) or np.any(f[:, 0] == f[:, 2]):
        return "has a degenerate triangle (a repeated vertex index)"
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = len(v)
    key = edges[:, 0] * n + edges[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    if np.any(counts > 1):
        return "is not closed (an edge is traversed twice in the same direction: inconsistent winding or non-manifold)"
    reverse = edges[:, 1] * n + edges[:, 0]
    if not np.all(np.isin(reverse, uniq, assume_unique=False)):
        return "is not closed (an edge belongs to one triangle only: a hole)"
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)
    if not volume > 0:
        return f"encloses a volume of {volume:.3g} m³ (wound inwards or flat); its triangles must be wound outwards"
    return None


def read_mesh(path: Path, label: str | None = None, budget: ReadBudget | None = None,
              root: Path | None = None) -> Mesh:
    """Read one mesh PLY (binary or ASCII): a ``vertex`` element with x, y, z and a ``face`` element of triangles.

    root: the episode directory the file must lie in (None: a file of its own; still a regular file).
    Raises EpisodeError for a FIFO/device or a link leaving ``root``, a file over ``max_file_mb``, a header
    declaring more than the bytes present, more than ``max_points`` vertices or ``max_cells`` faces, an
    unreadable file, a face that is not a triangle, an index out of range, a non-finite vertex, or a mesh
    that is not closed.
    """
    label = label or Path(path).name
    budget = budget or DEFAULT_BUDGET
    vertex, face = read_ply_elements(path, label, budget, root, ("vertex", "face"),
                                     "PLY mesh needs a vertex and a face element")
    if len(face) > budget.max_cells:
        raise EpisodeError(f"{label}: {len(face)} faces, over the read budget's {budget.max_cells} (max_cells)")
    fnames = face.dtype.names or ()
    prop = "vertex_indices" if "vertex_indices" in fnames else ("vertex_index" if "vertex_index" in fnames else None)
    if prop is None:
        raise EpisodeError(f"{label}: PLY face lacks vertex_indices (has {list(fnames)})")
    col = face[prop]
    if col.dtype == object:  # a variable-length list per face
        if any(len(x) != 3 for x in col):
            raise EpisodeError(f"{label}: every face must be a triangle")
        faces = np.asarray([np.asarray(x, np.int64) for x in col], np.int64).reshape(-1, 3)
    else:
        faces = np.asarray(col, np.int64).reshape(len(face), -1)
        if faces.shape[1] != 3:
            raise EpisodeError(f"{label}: every face must be a triangle")
    vertices = np.stack([vertex[c] for c in "xyz"], axis=1).astype(np.float64)
    if not np.all(np.isfinite(vertices)):
        raise EpisodeError(f"{label}: a vertex is not finite")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise EpisodeError(f"{label}: a face index lies outside the {len(vertices)} vertices")
    problem = closed_mesh_problem(vertices, faces)
    if problem:
        raise EpisodeError(f"{label}: mesh {problem}")
    return Mesh(vertices, faces.astype(np.int32))
