"""Dataset kind ``ndcf``: one sample per trial of Neural Deforming Contact Fields (thesis 4.3.2, 4.4.3.1).

A trial is a press (a ``kind: fem_press`` episode with its ``ndcf`` labels,
docs/ndcf.md), possibly rotated about the tool's z axis: the sponge is a
cube, so a rotation by a multiple of 90° maps its nominal geometry onto
itself and gives a new, equally valid press (4.4.3.1's augmentation). With
``mirror`` (ours, not in the thesis) each rotated copy also comes mirrored
in E's y-z plane (x -> -x): the cube, its isotropic material and the FEM
are symmetric under that reflection too, so the mirrored press is as valid
(points and forces reflect; torques, axial vectors, reflect with the
opposite sign; triangles reverse their order to stay outward). Each copy is
its own sample (``step`` = copy index, the ``rotation`` field: copy k is
rotation k mod ``rotations``, mirrored when k >= ``rotations``; copy 0 is
the press itself) and so its own trial code; ``pack_ndcf`` lists the trials
with their indices in the manifest. Presses whose contact area is under
``min_contact_area`` (1e-5 m², 4.4.3.1) yield no samples (pruned).

Kind version 2 added the ``mirrored`` field (version 1 datasets have only
unmirrored copies and read the same way).

Everything is in E (rotated E for copies), metres; SDF negative inside.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from contactkit.config import from_mapping as _from_mapping
from contactkit.datasets.kinds import DatasetKind, Field, register_kind
from contactkit.errors import ContactkitError

KIND_NAME = "ndcf"
TERRAIN_CODES = {"box": 0, "curves": 1, "ridges": 2}


@dataclasses.dataclass(frozen=True)
class NdcfDataConfig:
    """How ``ndcf`` samples are cut from a labeled press (the ``samples`` stage config)."""

    rotations: int = 1
    """Copies per press rotated by k·360°/rotations about E's z (1, 2 or 4: the cube's symmetries)."""
    mirror: bool = False
    """Also a mirrored (x -> -x in E) version of every rotated copy: twice the trials (see module doc)."""
    min_contact_area: float = 1e-5
    """Presses with less contact area (m², Drake's contact surfaces) are pruned (4.4.3.1)."""
    label: str = "ndcf"
    """Label group in labels.zarr."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "NdcfDataConfig":
        out = _from_mapping(cls, cfg, what="ndcf", ignore_unknown=True)
        if out.rotations not in (1, 2, 4):
            raise ContactkitError(f"ndcf: rotations must be 1, 2 or 4 (the cube's z symmetries), got {out.rotations}")
        if not isinstance(out.mirror, bool):
            raise ContactkitError(f"ndcf: mirror must be true or false, got {out.mirror!r}")
        return out


def make_kind() -> DatasetKind:
    N = S = K = P = V = F = None  # sizes are set by the label config; the manifest records it
    fields = (
        Field("query_points", "float32", (N, 3), "m", "E", "off-surface query points q"),
        Field("query_sdf", "float32", (N,), "m", "", "SDF s* of the deformed sponge at q, negative inside"),
        Field("surface_points", "float32", (S, 3), "m", "E", "points on the deformed surface (SDF 0)"),
        Field("surface_normals", "float32", (S, 3), "", "E", "outward unit normals n* at the surface points"),
        Field("surface_contact", "bool", (S,), "", "", "contact label c* the models train on (ndcf_label's contact: "
              "band or drake)"),
        Field("surface_contact_band", "bool", (S,), "", "", "band label: within contact_threshold of the terrain"),
        Field("surface_contact_drake", "bool", (S,), "", "", "Drake label: within drake_tolerance of Drake's "
              "contact surfaces"),
        Field("surface_uniform", "bool", (S,), "", "", "the area-uniform surface samples (false: the positives "
              "contact=drake adds); the true patch of evaluation is drawn from these"),
        Field("nominal_points", "float32", (K, 3), "m", "E", "samples around the nominal (undeformed) sponge"),
        Field("nominal_sdf", "float32", (K,), "m", "", "nominal SDF at nominal_points, negative inside"),
        Field("nominal_normals", "float32", (K, 3), "", "E", "nominal SDF gradient (outward normal on the surface)"),
        Field("nominal_surface", "bool", (K,), "", "", "nominal_points that lie on the nominal surface"),
        Field("partial_points", "float32", (P, 3), "m", "E", "partial cloud from the virtual depth cameras"),
        Field("partial_camera", "int8", (P,), "", "", "index of the camera that saw each partial point"),
        Field("wrench", "float32", (6,), "N, N*m", "E", "wrist wrench [f, tau] the terrain exerts on the sponge"),
        Field("mesh_vertices", "float32", (V, 3), "m", "E", "deformed surface mesh vertices (ground truth)"),
        Field("mesh_triangles", "int32", (F, 3), "", "", "deformed surface mesh triangles, outward"),
        Field("X_WE", "float64", (4, 4), "m", "W", "pose of the copy's E in the world (a reflection, det -1, "
              "for a mirrored copy)"),
        Field("rotation", "int64", (), "", "", "copy k: rotation k mod rotations (k*360/rotations deg about z_E), "
              "mirrored when k >= rotations; 0 is the press itself"),
        Field("rotation_angle", "float32", (), "rad", "", "angle of the copy's rotation"),
        Field("mirrored", "bool", (), "", "", "the copy is mirrored in E's y-z plane (after its rotation)"),
        Field("terrain", "int64", (), "", "", "terrain: 0 box, 1 curves, 2 ridges"),
        Field("contact_area", "float32", (), "m^2", "", "total contact area Drake reports"),
    )
    return DatasetKind(KIND_NAME, 3, fields, doc="NDCF trials: SDF/contact supervision, partial clouds and wrench per press (thesis 4.4.3.1).")


KIND = register_kind(make_kind())
