"""Dataset kind ``tacgraph``: one poke episode per sample, everything the TacGraph estimator (thesis 6.3.2-6.5.2)
takes and the labels it is scored against.

Inputs (6.2): the gripper poses g_t, both sensors' tactile frames (and reference frames, frame 0), the
optional visual cloud P^V (the scene camera's segmented cloud, in W), the known meshes M_o and M_e (with
their ids) and the environment's pose. Labels (the ``tactile_label`` stage's, per frame): the grasp state,
the contact flag, the grasp wrench (P), the contact point by Eq. 6.12 and the contact force (W), and the
rest pose o_r from the stand fixture (6.5.2.1). Frames are the episode's, all of them (T); the gels' poses
``X_PG`` and the calibration de-project a predicted depth to P^T (see :mod:`contactkit.datasets.tactile_depth`).
Fields, units and frames: docs/tactile.md, "Dataset kinds".
"""

from __future__ import annotations

from contactkit.datasets.kinds import DatasetKind, Field, register_kind

KIND_NAME = "tacgraph"
DEFAULT_TASKS = ("poke",)


def make_kind() -> DatasetKind:
    T = H = W = V = Vo = Fo = Ve = Fe = None
    fields = (
        Field("t_ns", "int64", (T,), "ns", "", "frame stamps"),
        Field("g", "float64", (T, 4, 4), "m", "W", "gripper (grasp frame) poses X_WP"),
        Field("width", "float32", (T,), "m", "", "gripper opening"),
        Field("X_PG", "float64", (T, 2, 4, 4), "m", "P", "the gels' poses (left, right) at each frame's opening"),
        Field("gel_size_m", "float32", (2, 2), "m", "G", "per side: imaged gel width and height"),
        Field("image_axes_G", "float32", (2, 2, 3), "", "G", "per side: the image's u and v axes in G"),
        Field("images_left", "uint8", (T, H, W, 3), "", "", "left tactile frames"),
        Field("images_right", "uint8", (T, H, W, 3), "", "", "right tactile frames"),
        Field("reference_left", "uint8", (H, W, 3), "", "", "left reference frame (frame 0)", encoding="png"),
        Field("reference_right", "uint8", (H, W, 3), "", "", "right reference frame (frame 0)", encoding="png"),
        Field("visual_points", "float32", (V, 3), "m", "W", "the scene camera's segmented object cloud P^V (may be empty)"),
        Field("visual_t_ns", "int64", (), "ns", "", "its stamp (-1: no cloud)"),
        Field("object", "int64", (), "", "", "object mesh id (datasets.tactile_common.OBJECT_CODES; -1 other)"),
        Field("environment", "int64", (), "", "", "environment mesh id (ENVIRONMENT_CODES; -1 other)"),
        Field("object_vertices", "float64", (Vo, 3), "m", "O", "M_o's vertices"),
        Field("object_faces", "int32", (Fo, 3), "", "", "M_o's triangles (closed, wound outwards)"),
        Field("environment_vertices", "float64", (Ve, 3), "m", "N", "M_e's vertices"),
        Field("environment_faces", "int32", (Fe, 3), "", "", "M_e's triangles (closed, wound outwards)"),
        Field("X_WN", "float64", (4, 4), "m", "W", "the environment's pose"),
        Field("grasped", "bool", (T,), "", "", "the gripper holds the object"),
        Field("contact", "bool", (T,), "", "", "label: extrinsic contact (environment F/T force over threshold)"),
        Field("wrench", "float32", (T, 6), "N, N*m", "P", "label: grasp wrench [f, tau] on the object"),
        Field("contact_point", "float64", (T, 3), "m", "W", "label: contact point c_t by Eq. 6.12 (NaN: none)",
              nan_missing=True),
        Field("contact_force", "float32", (T, 3), "N", "W", "label: the environment's force on the object (0: none)"),
        Field("o_r", "float64", (4, 4), "m", "P", "label: the rest pose X_PO from the stand fixture"),
        Field("X_WO_fixture", "float64", (4, 4), "m", "W", "the object's pose in its stand"),
    )
    return DatasetKind(KIND_NAME, 1, fields, group_key="episode_id",
                       doc="One poke episode: the TacGraph estimator's inputs and labels (thesis 6.3.2, 6.5.2).")


KIND = register_kind(make_kind())
