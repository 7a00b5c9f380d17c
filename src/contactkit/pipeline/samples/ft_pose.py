"""Samples of kind ``ft_pose`` (schema: :mod:`contactkit.datasets.kinds_builtin`): the realised pose and
the F/T wrench at each commanded step of a robot episode."""

from __future__ import annotations

from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.catalog import SAMPLE_BUILDERS
from contactkit.errors import EpisodeError

__all__ = ["build_ft_pose"]


def _stream(group: Any, name: str, required: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """``(t, data)`` of an episode stream group, or None when optional and absent."""
    if name not in group:
        if required:
            raise EpisodeError(f"episode store: required stream {name!r} is missing")
        return None
    g = group[name]
    if "t" not in g or "data" not in g:
        raise EpisodeError(f"episode store: stream {name!r} lacks its 't' or 'data' array")
    t = np.asarray(g["t"][...], dtype=np.int64)
    data = np.asarray(g["data"][...], dtype=np.float64)
    if data.shape[0] != t.shape[0]:
        raise EpisodeError(f"episode store: stream {name!r} has {t.shape[0]} stamps but {data.shape[0]} rows")
    if t.shape[0] and np.any(np.diff(t) <= 0):
        raise EpisodeError(f"episode store: stream {name!r} timestamps are not strictly increasing")
    return t, data


@SAMPLE_BUILDERS.register("ft_pose")
def build_ft_pose(episode_group: Any, labels_group: Any, config: Mapping[str, Any]) -> Iterator[dict]:
    """Samples of ``ft_pose`` from one episode of ``episodes.zarr``.

    One sample per ``ee_command`` message, or per ``pose_stride``-th
    (config, default 10) ``ee_pose`` message when the episode has no commands.
    ``X_WE`` is ``ee_pose`` interpolated at the sample time (linear position,
    slerp rotation) and ``wrench`` the ``wrench`` stream interpolated linearly.
    Sample times outside the span covered by both ``ee_pose`` and ``wrench``
    are skipped: no extrapolation.

    Args:
        episode_group: the episode's zarr group (streams ``wrench``,
            ``ee_pose``, optional ``ee_command``; docs/data-layout.md).
        labels_group: unused (this kind needs no labels).
        config: ``{"pose_stride": int}`` (optional).

    Raises:
        EpisodeError: a required stream is missing or malformed, or no sample
            time lies inside the pose and wrench span.
    """
    from contactkit.geometry.transforms import interpolate_poses

    del labels_group
    t_pose, X_WE = _stream(episode_group, "ee_pose", required=True)
    t_wrench, wrench = _stream(episode_group, "wrench", required=True)
    if X_WE.shape[1:] != (4, 4) or wrench.shape[1:] != (6,):
        raise EpisodeError(f"episode store: ee_pose data {X_WE.shape} / wrench data {wrench.shape} have wrong shapes")
    if len(t_pose) == 0 or len(t_wrench) == 0:
        raise EpisodeError("episode store: ee_pose or wrench stream is empty")
    command = _stream(episode_group, "ee_command", required=False)
    if command is not None and len(command[0]) > 0:
        t_samples = command[0]
    else:
        stride = int(config.get("pose_stride", 10)) if config else 10
        if stride < 1:
            raise EpisodeError(f"ft_pose: pose_stride must be >= 1, got {stride}")
        t_samples = t_pose[::stride]
    lo, hi = max(t_pose[0], t_wrench[0]), min(t_pose[-1], t_wrench[-1])
    t_samples = t_samples[(t_samples >= lo) & (t_samples <= hi)]
    if len(t_samples) == 0:
        raise EpisodeError("ft_pose: no sample time lies inside the span of both ee_pose and wrench")

    X_WE_s = interpolate_poses(t_pose, X_WE, t_samples)
    # Times relative to the first wrench stamp in int64 first: float64 cannot
    # hold epoch nanoseconds to better than ~256 ns.
    tq = (t_samples - t_wrench[0]).astype(np.float64)
    tw = (t_wrench - t_wrench[0]).astype(np.float64)
    wrench_s = np.stack([np.interp(tq, tw, wrench[:, i]) for i in range(6)], axis=1)
    for k in range(len(t_samples)):
        yield {
            "t_ns": np.int64(t_samples[k]),
            "X_WE": np.ascontiguousarray(X_WE_s[k], dtype=np.float64),
            "wrench": wrench_s[k].astype(np.float32),
        }
