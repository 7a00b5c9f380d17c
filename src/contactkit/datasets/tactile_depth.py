"""Dataset kind ``tactile_depth``: one GelSight frame with its rendered depth (thesis 6.3.1, 6.4.2.1).

The input of the object-agnostic depth model: a sensor's tactile image and its reference image (the
sensor's frame 0, open gripper, no contact) -> the depth image D (H, W), m, the gel's indentation along −z_G.
One sample per (grasped frame whose object pose is known from its fixture, sensor) of the episodes of the
builder's ``tasks`` (default ``[depth]``: random grasps of fixtures). The depth label is the fixture mesh
rendered at its pose (the ``tactile_label`` stage's ``depth_<side>``); ``mask`` is its contact threshold.
To de-project (P^T): pixel (u, v) lies at ``((u + 0.5)/W − 0.5) gel_w u_G + ((v + 0.5)/H − 0.5) gel_h v_G``
in G, the point touched at depth d is that minus ``d z_G``, and ``X_PG`` takes it to the grasp frame P.
Fields, units and frames: docs/tactile.md, "Dataset kinds".
"""

from __future__ import annotations

from contactkit.datasets.kinds import DatasetKind, Field, register_kind

KIND_NAME = "tactile_depth"
DEFAULT_TASKS = ("depth",)


def make_kind() -> DatasetKind:
    H = W = None  # the tactile image size is the episode's (calibration image_size)
    fields = (
        Field("image", "uint8", (H, W, 3), "", "", "the tactile frame (RGB)", encoding="png"),
        Field("reference", "uint8", (H, W, 3), "", "", "the sensor's reference frame (frame 0: no contact)",
              encoding="png"),
        Field("depth", "float32", (H, W), "m", "G", "penetration of the object into the gel, along -z_G (>= 0)"),
        Field("mask", "bool", (H, W), "", "", "contact pixels: depth > the labels' contact_threshold_m"),
        Field("X_PG", "float64", (4, 4), "m", "P", "the gel's pose in the grasp frame at this frame's opening"),
        Field("gel_size_m", "float32", (2,), "m", "G", "imaged gel width and height along the image's u, v"),
        Field("image_axes_G", "float32", (2, 3), "", "G", "unit vectors of the image's u (right) and v (down) in G"),
        Field("side", "int64", (), "", "", "0 left, 1 right"),
        Field("object", "int64", (), "", "", "object code (datasets.tactile_common.OBJECT_CODES; -1 other)"),
        Field("task", "int64", (), "", "", "0 depth, 1 displace, 2 poke"),
        Field("grasp", "int64", (), "", "", "which grasp of the episode"),
        Field("t_ns", "int64", (), "ns", "", "the frame's stamp"),
    )
    return DatasetKind(KIND_NAME, 1, fields, group_key="episode_id",
                       doc="One GelSight frame + reference -> its rendered depth (thesis 6.3.1, 6.4.2.1).")


KIND = register_kind(make_kind())
