"""Dataset kind ``tactile_grasp``: both GelSight frames of a grasped step with the in-hand displacement and
the grasp wrench (thesis 6.3.1, 6.4.2.2-6.4.2.3).

The input of the displacement and wrench models: both sensors' images, reference images (frame 0) and
grasp-start images (the first grasped frame of the sample's grasp: δ_t = g_t⁻¹ g_0 is the object's motion in
hand since that frame, and only beside it does a frame show where the imprint moved; version 2).
One sample per grasped frame of the builder's ``tasks`` (default all three). Labels (the ``tactile_label``
stage's): ``delta`` = δ_t as ``[ω, v]`` (axis-angle rad, translation m) in the grasp frame P, known where the
object is held by a fixture on the environment (δ_t = g_t⁻¹ g_0) and NaN elsewhere (``has_delta`` false: a
poked object's δ is not measured); ``wrench`` = ``[f, τ]`` on the object, in P about P's origin, from the
environment F/T (N, N·m); ``contact`` = the environment F/T's force over its threshold (the contact flag
b_t's label). Fields, units and frames: docs/tactile.md, "Dataset kinds".
"""

from __future__ import annotations

from contactkit.datasets.kinds import DatasetKind, Field, register_kind

KIND_NAME = "tactile_grasp"
DEFAULT_TASKS = ("depth", "displace", "poke")


def make_kind() -> DatasetKind:
    H = W = None
    fields = (
        Field("image_left", "uint8", (H, W, 3), "", "", "left tactile frame", encoding="png"),
        Field("image_right", "uint8", (H, W, 3), "", "", "right tactile frame", encoding="png"),
        Field("reference_left", "uint8", (H, W, 3), "", "", "left reference frame (frame 0)", encoding="png"),
        Field("reference_right", "uint8", (H, W, 3), "", "", "right reference frame (frame 0)", encoding="png"),
        Field("start_left", "uint8", (H, W, 3), "", "", "left frame at the grasp's first grasped frame (g_0)",
              encoding="png"),
        Field("start_right", "uint8", (H, W, 3), "", "", "right frame at the grasp's first grasped frame (g_0)",
              encoding="png"),
        Field("delta", "float32", (6,), "rad, m", "P", "in-hand displacement [axis-angle, translation]; NaN: unknown",
              nan_missing=True),
        Field("has_delta", "bool", (), "", "", "delta is labelled (the object is fixture-held)"),
        Field("wrench", "float32", (6,), "N, N*m", "P", "grasp wrench [f, tau] on the object, about P's origin"),
        Field("contact", "bool", (), "", "", "extrinsic contact: the environment F/T's force over threshold"),
        Field("object", "int64", (), "", "", "object code (datasets.tactile_common.OBJECT_CODES; -1 other)"),
        Field("task", "int64", (), "", "", "0 depth, 1 displace, 2 poke"),
        Field("grasp", "int64", (), "", "", "which grasp of the episode"),
        Field("t_ns", "int64", (), "ns", "", "the frame's stamp"),
    )
    return DatasetKind(KIND_NAME, 2, fields, group_key="episode_id",
                       doc="Both GelSight frames + references + grasp-start frames -> in-hand displacement and grasp "
                           "wrench (thesis 6.3.1).")


KIND = register_kind(make_kind())
