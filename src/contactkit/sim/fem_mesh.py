"""Meshes of the FEM press scene (thesis 4.4.3.1): the sponge's tet mesh, the
terrains, and the legacy-VTK files they travel in.

Drake meshes a deformable body only from a tetrahedral VTK file (a ``Box``
cannot be meshed, see ``shared/LIBRARIES.md``), and no VTK writer ships in
our environment, so this module writes the legacy ASCII VTK format itself
(``# vtk DataFile Version 3.0``; ``UNSTRUCTURED_GRID`` with tetrahedra for
volumes, ``POLYDATA`` with polygons for surfaces). The ``fem/`` folder of a
``kind: fem_press`` raw episode (docs/ndcf.md) holds these files; their reader,
``read_vtk``, is the pipeline's (:mod:`contactkit.pipeline.sources.vtk`,
re-exported here).

Geometry:

- :func:`cube_tet_mesh`: an axis-aligned cube split into a regular grid of
  hexahedra, six tetrahedra each (Kuhn split, consistent across faces, so
  the mesh is conforming); :func:`boundary_triangles` (from
  :mod:`contactkit.geometry.tetmesh`) is its outer surface with outward winding.
- :func:`terrain_heightfield` / :func:`heightfield_solid`: the three terrains
  of Fig. 4.4 (box, random curves, random ridges) as height functions on a
  square patch and as closed triangle solids (top = the heightfield) that
  Drake can collide with.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.geometry.tetmesh import boundary_triangles  # used by the NDCF labeler too
from contactkit.pipeline.sources.vtk import VtkMesh, read_vtk  # the reader: the pipeline ingests these files

__all__ = [
    "cube_tet_mesh",
    "boundary_triangles",
    "write_vtk_tets",
    "write_vtk_polydata",
    "read_vtk",
    "VtkMesh",
    "Terrain",
    "sample_terrain",
    "heightfield_solid",
    "TERRAINS",
]

TERRAINS = ("box", "curves", "ridges")

# The six tetrahedra of the Kuhn split of a unit cube whose corners are
# numbered by bits (x + 2y + 4z): every tet contains the 0-7 diagonal, so the
# split of a shared face matches in both neighbours.
_KUHN = np.array([
    [0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7],
])


def cube_tet_mesh(size: float, n: int, center=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A cube of side ``size`` (m) as a conforming tet mesh.

    n: grid cells per edge ((n+1)^3 vertices, 6 n^3 tets).
    Returns ``vertices`` (V, 3) float64 m and ``tets`` (T, 4) int64, every tet
    positively oriented (positive signed volume).
    """
    g = np.linspace(-size / 2, size / 2, n + 1)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1) + np.asarray(center, np.float64)

    def vid(i, j, k):
        return (k * (n + 1) + j) * (n + 1) + i

    tets = []
    for k in range(n):
        for j in range(n):
            for i in range(n):
                corner = [vid(i + (b & 1), j + ((b >> 1) & 1), k + ((b >> 2) & 1)) for b in range(8)]
                tets.extend([[corner[c] for c in t] for t in _KUHN])
    tets = np.asarray(tets, np.int64)
    vol = _signed_volumes(vertices, tets)
    flip = vol < 0
    tets[flip] = tets[flip][:, [0, 2, 1, 3]]
    return vertices, tets


def _signed_volumes(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    a, b, c, d = (vertices[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


# --------------------------------------------------------------------------- VTK


def _fmt(a: np.ndarray) -> str:
    return "\n".join(" ".join(repr(float(v)) for v in row) for row in np.atleast_2d(a))


def write_vtk_tets(path: Path, vertices: np.ndarray, tets: np.ndarray, title: str = "contactkit tet mesh") -> Path:
    """Legacy ASCII VTK UNSTRUCTURED_GRID of tetrahedra (VTK cell type 10), readable by Drake."""
    vertices = np.asarray(vertices, np.float64)
    tets = np.asarray(tets, np.int64)
    lines = ["# vtk DataFile Version 3.0", title[:250], "ASCII", "DATASET UNSTRUCTURED_GRID",
             f"POINTS {len(vertices)} double", _fmt(vertices),
             f"CELLS {len(tets)} {5 * len(tets)}",
             "\n".join("4 " + " ".join(str(int(i)) for i in t) for t in tets),
             f"CELL_TYPES {len(tets)}", "\n".join(["10"] * len(tets)), ""]
    path = Path(path)
    path.write_text("\n".join(lines))
    return path


def write_vtk_polydata(path: Path, vertices: np.ndarray, polygons, cell_data: dict | None = None,
                       title: str = "contactkit surface") -> Path:
    """Legacy ASCII VTK POLYDATA; ``polygons`` a (F, k) array or a list of index lists.

    cell_data: name -> (F,) or (F, 3) float arrays written as SCALARS / VECTORS.
    """
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    polys = [list(map(int, p)) for p in polygons]
    size = sum(len(p) + 1 for p in polys)
    lines = ["# vtk DataFile Version 3.0", title[:250], "ASCII", "DATASET POLYDATA",
             f"POINTS {len(vertices)} double", _fmt(vertices) if len(vertices) else "",
             f"POLYGONS {len(polys)} {size}",
             "\n".join(f"{len(p)} " + " ".join(map(str, p)) for p in polys)]
    if cell_data:
        lines.append(f"CELL_DATA {len(polys)}")
        for name, arr in cell_data.items():
            arr = np.asarray(arr, np.float64)
            if arr.ndim == 2 and arr.shape[1] == 3:
                lines += [f"VECTORS {name} double", _fmt(arr)]
            else:
                lines += [f"SCALARS {name} double 1", "LOOKUP_TABLE default",
                          "\n".join(repr(float(v)) for v in arr.ravel())]
    lines.append("")
    Path(path).write_text("\n".join(lines))
    return Path(path)


# --------------------------------------------------------------------------- terrains


@dataclass(frozen=True)
class Terrain:
    """A terrain of Fig. 4.4 as a height function over a square patch in W.

    kind: box | curves | ridges; half_extent: half side of the patch (m);
    base: z of the solid's bottom (m); params: what drew it (JSON-safe).
    """

    kind: str
    half_extent: float
    base: float
    params: dict

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """z (m, world) of the terrain's top at (x, y); outside the patch it falls to ``base``."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        p = self.params
        if self.kind == "box":
            # A box whose top (z = 0) ends at an edge the sponge can hang over.
            inside = (np.abs(x - p["cx"]) <= p["hx"]) & (np.abs(y - p["cy"]) <= p["hy"])
            return np.where(inside, 0.0, self.base)
        if self.kind == "curves":
            z = np.zeros_like(x)
            for a, kx, ky, ph in zip(p["amp"], p["kx"], p["ky"], p["phase"]):
                z = z + a * np.sin(kx * x + ky * y + ph)
            return z
        if self.kind == "ridges":
            z = np.full_like(x, -p["depth"])
            for c, ang, w, h in zip(p["offset"], p["angle"], p["width"], p["height"]):
                d = np.abs(np.cos(ang) * x + np.sin(ang) * y - c)
                z = np.maximum(z, -p["depth"] + h * np.clip(1.0 - d / w, 0.0, None))
            return z
        raise EpisodeError(f"unknown terrain kind {self.kind!r} (known: {', '.join(TERRAINS)})")


def sample_terrain(kind: str, rng: np.random.Generator, half_extent: float = 0.06) -> Terrain:
    """A random terrain of ``kind`` (4.4.3.1): its top lies near z = 0 under the sponge."""
    base = -0.03
    if kind == "box":
        # Offset the box so that about a third of the presses land near an edge.
        params = {"cx": float(rng.uniform(-0.03, 0.03)), "cy": float(rng.uniform(-0.03, 0.03)),
                  "hx": 0.04, "hy": 0.04}
    elif kind == "curves":
        k = 3
        params = {"amp": rng.uniform(0.001, 0.004, k).tolist(),
                  "kx": rng.uniform(-120, 120, k).tolist(), "ky": rng.uniform(-120, 120, k).tolist(),
                  "phase": rng.uniform(0, 2 * np.pi, k).tolist()}
    elif kind == "ridges":
        k = int(rng.integers(1, 4))
        params = {"depth": 0.006, "offset": rng.uniform(-0.02, 0.02, k).tolist(),
                  "angle": rng.uniform(0, np.pi, k).tolist(), "width": rng.uniform(0.004, 0.01, k).tolist(),
                  "height": rng.uniform(0.003, 0.006, k).tolist()}
    else:
        raise EpisodeError(f"unknown terrain kind {kind!r} (known: {', '.join(TERRAINS)})")
    return Terrain(kind, half_extent, base, params)


def heightfield_solid(terrain: Terrain, n: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """The terrain as a closed, outward-wound triangle solid: top = heightfield on an
    (n+1)^2 grid, flat bottom at ``base``, four side walls. Returns (V, 3) float64, (F, 3) int64.

    The box terrain is a plain box (its top is flat; a sampled heightfield
    would bevel the edge the sponge should hang over).
    """
    h = terrain.half_extent
    if terrain.kind == "box":
        p = terrain.params
        lo = np.array([p["cx"] - p["hx"], p["cy"] - p["hy"], terrain.base])
        hi = np.array([p["cx"] + p["hx"], p["cy"] + p["hy"], 0.0])
        corners = np.array([[lo[0] if b & 1 == 0 else hi[0], lo[1] if b & 2 == 0 else hi[1],
                             lo[2] if b & 4 == 0 else hi[2]] for b in range(8)])
        quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
        tris = [[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads]
        return corners, np.asarray(tris, np.int64)
    g = np.linspace(-h, h, n + 1)
    X, Y = np.meshgrid(g, g, indexing="xy")
    Z = terrain.height(X, Y)
    top = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    bottom = np.stack([X.ravel(), Y.ravel(), np.full(X.size, terrain.base)], 1)
    V = np.concatenate([top, bottom])
    nb = len(top)

    def idx(i, j):  # i along x, j along y
        return j * (n + 1) + i

    tris = []
    for j in range(n):
        for i in range(n):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            tris += [[a, b, c], [a, c, d]]  # top, +z normal
            tris += [[nb + a, nb + c, nb + b], [nb + a, nb + d, nb + c]]  # bottom, -z
    ring = ([idx(i, 0) for i in range(n)] + [idx(n, j) for j in range(n)]
            + [idx(i, n) for i in range(n, 0, -1)] + [idx(0, j) for j in range(n, 0, -1)])
    for k in range(len(ring)):
        a, b = ring[k], ring[(k + 1) % len(ring)]
        tris += [[a, nb + a, nb + b], [a, nb + b, b]]
    return V, np.asarray(tris, np.int64)


def heightfield_prisms(terrain: Terrain, lo_xy, hi_xy, cell: float = 0.0025) -> list[np.ndarray]:
    """The terrain under the rectangle ``[lo_xy, hi_xy]`` (m, W) as convex triangular prisms.

    Drake's deformable contact collides with the *convex hull* of a rigid
    ``Mesh`` (checked with drake 1.51: a curved terrain acts as its hull), so
    a non-convex terrain has to be given as convex pieces. Each heightfield
    triangle of a ``cell``-spaced grid becomes a prism from its three top
    corners down to ``base``. Returns a list of (6, 3) float64 vertex arrays.
    """
    lo_xy, hi_xy = np.asarray(lo_xy, np.float64), np.asarray(hi_xy, np.float64)
    nx = max(1, int(np.ceil((hi_xy[0] - lo_xy[0]) / cell)))
    ny = max(1, int(np.ceil((hi_xy[1] - lo_xy[1]) / cell)))
    gx = np.linspace(lo_xy[0], lo_xy[0] + nx * cell, nx + 1)
    gy = np.linspace(lo_xy[1], lo_xy[1] + ny * cell, ny + 1)
    X, Y = np.meshgrid(gx, gy, indexing="xy")
    Z = terrain.height(X, Y)
    out = []
    for j in range(ny):
        for i in range(nx):
            c = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
            for tri in ((c[0], c[1], c[2]), (c[0], c[2], c[3])):
                top = np.array([[X[b, a], Y[b, a], Z[b, a]] for a, b in tri])
                bottom = top.copy()
                bottom[:, 2] = terrain.base
                out.append(np.concatenate([top, bottom]))
    return out


def prism_obj(vertices: np.ndarray) -> str:
    """OBJ text of a triangular prism given as 3 top + 3 bottom vertices (for Drake's ``Convex``)."""
    faces = [(1, 2, 3), (4, 6, 5), (1, 4, 5), (1, 5, 2), (2, 5, 6), (2, 6, 3), (3, 6, 4), (3, 4, 1)]
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in vertices]
    lines += [f"f {a} {b} {c}" for a, b, c in faces]
    return "\n".join(lines) + "\n"
