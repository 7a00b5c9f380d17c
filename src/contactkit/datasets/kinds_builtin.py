"""Built-in dataset kinds that ship with the platform (registered on first lookup).

``ft_pose`` (version 1) is the platform demo kind: the realised end-effector
pose and the F/T wrench at each commanded step. It exercises the whole
ingest → samples → pack → train path on robot episodes before any thesis
family has a kind of its own, and stays as the smallest end-to-end example.
"""

from __future__ import annotations

from contactkit.datasets.kinds import DatasetKind, Field, register_kind

__all__ = ["FT_POSE"]


FT_POSE = register_kind(
    DatasetKind(
        name="ft_pose",
        version=1,
        fields=(
            Field("t_ns", "int64", (), units="ns", doc="sample time (ee_command stamp or strided ee_pose stamp)"),
            Field("X_WE", "float64", (4, 4), units="m", frame="W", doc="realised end-effector pose at t_ns"),
            Field("wrench", "float32", (6,), units="N, N*m", frame="F",
                  doc="[fx, fy, fz, tx, ty, tz] the environment exerts on the tool, bias removed, at t_ns"),
        ),
        group_key="episode_id",
        doc="Platform demo: realised pose and F/T wrench at each commanded step.",
    )
)
