"""Samples of kind ``deformable_rigid`` (thesis ch. V, 5.3.1): windows of T+1 in-contact steps cut from one
push and its ``dr`` labels. Fields, padding and frames: :mod:`contactkit.datasets.deformable_rigid`."""

from __future__ import annotations

import hashlib
from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.catalog import SAMPLE_BUILDERS
from contactkit.datasets.deformable_rigid import SHAPE_CODES, TASK_CODES, DeformableRigidDataConfig
from contactkit.errors import EpisodeError

__all__ = ["build_samples"]


def _rng(seed: int, episode: str, step: int) -> np.random.Generator:
    digest = hashlib.sha256(f"deformable_rigid:{seed}:{episode}:{step}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def pad_rows(a: np.ndarray, n: int, fill) -> np.ndarray:
    """Pad axis 1 of ``a`` to ``n`` rows: with row 0 (fill None) or with ``fill``."""
    extra = n - a.shape[1]
    if extra <= 0:
        return a
    rows = np.repeat(a[:, :1], extra, axis=1) if fill is None else np.full((a.shape[0], extra) + a.shape[2:], fill, a.dtype)
    return np.concatenate([a, rows], axis=1)


@SAMPLE_BUILDERS.register("deformable_rigid")
def build_samples(group, labels, config: Mapping[str, Any]) -> Iterator[dict]:
    """The windows of one push (see :mod:`contactkit.datasets.deformable_rigid`)."""
    from contactkit.geometry.pointcloud import resample
    from contactkit.geometry.transforms import matrix_to_axis_angle, pose_inverse

    cfg = DeformableRigidDataConfig.from_mapping(config)
    meta = dict(group.attrs.get("episode", {}))
    eid = str(meta.get("episode_id", "?"))
    if labels is None or cfg.label not in labels:
        raise EpisodeError(f"{eid}: no {cfg.label!r} label (run the dr_label stage first)")
    for name in ("ee_pose", "ee_command", "object_pose"):
        if name not in group:
            raise EpisodeError(f"{eid}: deformable_rigid needs stream {name!r}, which the episode lacks")
    lab = labels[cfg.label]
    t = np.asarray(lab["t"][:], np.int64)
    S = len(t)
    V = lab["object_vertices"].shape[1]
    if V > cfg.max_vertices:
        raise EpisodeError(f"{eid}: the block has {V} vertices, over max_vertices={cfg.max_vertices}")
    X_WE = np.asarray(group["ee_pose/data"][:], np.float64)
    X_cmd = np.asarray(group["ee_command/data"][:], np.float64)
    X_WB = np.asarray(group["object_pose/data"][:], np.float64)
    action = np.zeros((S, 6))
    if S > 1:
        rel = pose_inverse(X_WE[:-1]) @ X_cmd[1:]
        action[:-1] = np.concatenate([rel[:, :3, 3], matrix_to_axis_angle(rel[:, :3, :3])], axis=1)

    contact = np.asarray(lab["tool_contact"][:], bool)
    off = np.asarray(lab["partial_offsets"][:], np.int64)
    contact &= np.diff(off) >= cfg.min_points
    flags = np.asarray(lab["table_contact"][:], np.float64)
    verts = np.concatenate([np.asarray(lab["object_vertices"][:], np.float64), flags[..., None]], axis=-1)
    verts = pad_rows(verts, cfg.max_vertices, None).astype(np.float32)
    active = np.asarray(lab["env_active"][:], bool)
    env_p = np.where(active[..., None], np.asarray(lab["env_points"][:], np.float64), np.nan)
    env_f = np.where(active[..., None], np.asarray(lab["env_forces"][:], np.float64), np.nan)
    env_p = pad_rows(env_p, cfg.max_vertices, np.nan).astype(np.float32)
    env_f = pad_rows(env_f, cfg.max_vertices, np.nan).astype(np.float32)
    active = pad_rows(active, cfg.max_vertices, False)
    per_step = {
        "gravity": np.asarray(lab["gravity"][:], np.float32),
        "tool_point": np.asarray(lab["data"][:], np.float32),
        "tool_cop": np.asarray(lab["tool_cop"][:], np.float32),
        "tool_force": np.asarray(lab["tool_force"][:], np.float32),
        "tool_torque": np.asarray(lab["tool_torque"][:], np.float32),
        "at_rest": np.asarray(lab["at_rest"][:], bool),
    }
    delta_q = np.asarray(lab["delta_q"][:], np.float64)
    pts_all = lab["partial_points"]
    shape = SHAPE_CODES.get(str(lab.attrs.get("shape", "")), -1)
    task = TASK_CODES.get(str(lab.attrs.get("task", "")), -1)
    mass, friction = float(lab.attrs["mass"]), float(lab.attrs["friction"])

    clouds: dict[int, np.ndarray] = {}

    def cloud(k: int) -> np.ndarray:
        if k not in clouds:
            p = np.asarray(pts_all[int(off[k]):int(off[k + 1])], np.float64)
            clouds[k] = resample(p, cfg.n_points, _rng(cfg.seed, eid, k)).astype(np.float32)
        return clouds[k]

    T = cfg.horizon
    for s in range(0, S - T, cfg.window_stride):
        steps = np.arange(s, s + T + 1)
        if not contact[steps].all():
            continue
        tr = steps[:-1]
        sample = {
            "step": np.int64(s),
            "t_ns": t[steps],
            "tool_points": np.stack([cloud(int(k)) for k in steps]),
            "object_vertices": verts[steps],
            "n_vertices": np.int64(V),
            "mass": np.float32(mass),
            "friction": np.float32(friction),
            "action": action[tr].astype(np.float32),
            "delta_q": delta_q[tr].astype(np.float32),
            "env_points": env_p[steps],
            "env_forces": env_f[steps],
            "env_active": active[steps],
            "X_WE": X_WE[steps],
            "X_WB": X_WB[steps],
            "shape": np.int64(shape),
            "task": np.int64(task),
        }
        sample.update({k: v[steps] for k, v in per_step.items()})
        yield sample
        for k in range(s, s + cfg.window_stride):
            clouds.pop(k, None)
