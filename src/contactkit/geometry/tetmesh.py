"""Tetrahedral meshes: the outer surface of a tet mesh (the FEM sponge's, thesis 4.4.3.1)."""

from __future__ import annotations

import numpy as np

__all__ = ["boundary_triangles"]


def boundary_triangles(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """The outer surface of a tet mesh: (F, 3) int64 triangles wound outwards.

    A face is on the boundary when exactly one tet has it. Works for the
    deformed mesh too (connectivity does not change), as long as no tet
    inverts.
    """
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    tri = faces[counts[inv.ravel()] == 1]
    # Each face above is wound with the tet's 4th vertex on its negative side
    # for a positive tet; check and fix orientation against the opposite vertex.
    opp = np.concatenate([tets[:, 0], tets[:, 1], tets[:, 2], tets[:, 3]])[counts[inv.ravel()] == 1]
    n = np.cross(vertices[tri[:, 1]] - vertices[tri[:, 0]], vertices[tri[:, 2]] - vertices[tri[:, 0]])
    inward = np.einsum("ij,ij->i", n, vertices[opp] - vertices[tri[:, 0]]) > 0
    tri[inward] = tri[inward][:, [0, 2, 1]]
    return tri.astype(np.int64)
