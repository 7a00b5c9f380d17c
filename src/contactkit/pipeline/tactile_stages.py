"""Pipeline stage of thesis chapter VI (TacGraph): the labels of a tactile grasp-and-poke episode, made from
the recorded streams as the thesis lab made them (6.4.2; contract: docs/tactile.md, "Labels").

- ``tactile_label`` (map, after ingest) writes ``labels.zarr/<ep>/tactile`` (:func:`label_tactile`): per
  ``ee_pose`` stamp the grasp frame g_t = X_WE · X_EP (P from the GelSight calibration), the grasp state,
  the fixture pose and the rest pose o_r = g_0⁻¹ X_WO, δ_t = g_t⁻¹ g_0 for fixture-held objects, the
  grasp-frame wrench from ``/ft_env/wrench``, the contact flag, the contact point by thesis Eq. 6.12 over a
  candidate grid on the environment surface (:func:`candidate_grid`, :func:`eq612_contact`) and the
  depth of each gel rendered from the fixture mesh at its pose (:func:`render_depth`).

Nothing here reads ``truth/``: the tests compare these labels with it. Job config:
``configs/pipeline/tacgraph.yaml``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError, EpisodeError, require
from contactkit.geometry.transforms import matrix_to_axis_angle, pose_inverse, transform_points, transform_wrench
from contactkit.pipeline.sources.meta import to_plain
from contactkit.pipeline.stages import EpisodeLabelStage, register_stage

__all__ = ["TactileLabelConfig", "LABEL", "SIDES", "grasp_frame_E", "gel_poses_E", "gel_pixel_points",
           "render_depth", "candidate_grid", "eq612_contact", "label_tactile", "TactileLabelStage"]

LABEL = "tactile"
SIDES = ("left", "right")


@dataclasses.dataclass(frozen=True)
class TactileLabelConfig:
    """How a tactile episode is labelled (the ``tactile_label.params`` section; docs/tactile.md, "Labels")."""

    candidate_spacing_m: float = 0.001
    """Spacing of the Eq. 6.12 candidate grid on the environment surface (m)."""
    candidate_min_normal_z: float = -0.5
    """Faces of the environment whose outward normal's z_N is below this get no candidates (the underside)."""
    contact_force_n: float = 0.05
    """A frame is in extrinsic contact when the environment F/T's force exceeds this (N)."""
    contact_threshold_m: float = 1e-5
    """A tactile pixel is in contact when its depth exceeds this (m)."""
    ray_back_m: float = 0.005
    """Depth rays start this far behind the gel plane (m): the deepest penetration measured."""
    stamp_tolerance_ms: float = 1.0
    """A GelSight frame or environment wrench must lie this close to its ee_pose stamp (ms)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "TactileLabelConfig":
        out = _from_mapping(cls, cfg, what="tactile_label params")
        if not 1e-5 <= out.candidate_spacing_m <= 0.02:
            raise ContactkitError("tactile_label params: candidate_spacing_m must lie in [1e-5, 0.02] m, "
                                  f"got {out.candidate_spacing_m!r}")
        if not -1.0 <= out.candidate_min_normal_z <= 1.0:
            raise ContactkitError("tactile_label params: candidate_min_normal_z must lie in [-1, 1]")
        if not (out.contact_force_n > 0 and out.contact_threshold_m > 0 and 0 < out.ray_back_m <= 0.05
                and out.stamp_tolerance_ms >= 0):
            raise ContactkitError("tactile_label params: contact_force_n > 0, contact_threshold_m > 0, "
                                  "0 < ray_back_m <= 0.05 and stamp_tolerance_ms >= 0")
        return out


# --------------------------------------------------------------------------- geometry of the gripper


def gel_poses_E(gelsight: Mapping[str, Any], width: float) -> dict[str, np.ndarray]:
    """X_EG of both gels at opening ``width``: ``p_EG(w) = p_EG(0) + w/2 axis_E`` (docs/raw-format.md)."""
    out = {}
    for side in SIDES:
        g = gelsight[side]
        X = np.array(g["X_EG"], np.float64)
        X[:3, 3] += width / 2 * np.asarray(g["axis_E"], np.float64)
        out[side] = X
    return out


def grasp_frame_E(gelsight: Mapping[str, Any], width: float) -> np.ndarray:
    """X_EP: the midpoint of the two gel centres at opening ``width``, E's axes."""
    gels = gel_poses_E(gelsight, width)
    X = np.eye(4)
    X[:3, 3] = (gels["left"][:3, 3] + gels["right"][:3, 3]) / 2
    return X


def gel_pixel_points(gcal: Mapping[str, Any]) -> np.ndarray:
    """(H, W, 3) the tactile pixel centres on the gel surface in G (docs/raw-format.md's pixel formula)."""
    W, H = (int(v) for v in gcal["image_size"])
    gw, gh = (float(v) for v in gcal["gel_size_m"])
    u_G, v_G = (np.asarray(a, np.float64) for a in gcal["image_axes_G"])
    su = ((np.arange(W) + 0.5) / W - 0.5) * gw
    sv = ((np.arange(H) + 0.5) / H - 0.5) * gh
    return su[None, :, None] * u_G + sv[:, None, None] * v_G


class _Caster:
    """open3d's ray caster on one closed mesh, in the mesh's frame."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.o3d = require("open3d", "ndcf")
        self.scene = self.o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(self.o3d.core.Tensor(np.asarray(vertices, np.float32)),
                                 self.o3d.core.Tensor(np.asarray(faces, np.uint32)))

    def t_hit(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        rays = np.concatenate([origins.reshape(-1, 3), dirs.reshape(-1, 3)], axis=1).astype(np.float32)
        out = self.scene.cast_rays(self.o3d.core.Tensor(np.ascontiguousarray(rays)))
        return out["t_hit"].numpy().astype(np.float64)


def render_depth(caster: _Caster, X_WO: np.ndarray, X_WG: np.ndarray, pix_G: np.ndarray, ray_back: float) -> np.ndarray:
    """(H, W) float32 m: how far the object (mesh at X_WO) lies behind the gel plane (X_WG), per pixel.

    A ray from ``ray_back`` behind each pixel along z_G meets the object's surface at ``t``; the depth is
    ``max(0, ray_back - t)``, 0 where the ray misses.
    """
    H, W = pix_G.shape[:2]
    X_OG = pose_inverse(X_WO) @ X_WG
    origins = transform_points(X_OG, pix_G.reshape(-1, 3) - ray_back * np.array([0.0, 0.0, 1.0]))
    t = caster.t_hit(origins, np.broadcast_to(X_OG[:3, 2], origins.shape))
    return np.where(np.isfinite(t), np.maximum(0.0, ray_back - t), 0.0).reshape(H, W).astype(np.float32)


# --------------------------------------------------------------------------- Eq. 6.12


def candidate_grid(vertices: np.ndarray, faces: np.ndarray, spacing: float, min_normal_z: float = -0.5) -> np.ndarray:
    """(L, 3) candidate contact points on a mesh's surface, in its frame (docs/tactile.md, "The candidate grid").

    Each triangle whose outward normal's z is at least ``min_normal_z`` gets the points of a square lattice
    of ``spacing`` in its plane that lie inside it (axes: x projected onto the plane, or y when the plane is
    normal to x; origin: the frame's origin projected; so coplanar triangles share one lattice) and points
    every ``spacing`` along its edges; duplicates are removed.
    """
    V = np.asarray(vertices, np.float64)
    out = []
    for tri in np.asarray(faces, np.int64):
        a, b, c = V[tri]
        n = np.cross(b - a, c - a)
        area2 = float(np.linalg.norm(n))
        if area2 < 1e-18:
            continue
        n /= area2
        if n[2] < min_normal_z:
            continue
        ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = ref - (ref @ n) * n
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        o = (a @ n) * n
        P2 = np.array([[(p - o) @ u, (p - o) @ v] for p in (a, b, c)])
        lo, hi = np.floor(P2.min(0) / spacing), np.ceil(P2.max(0) / spacing)
        i, j = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
        q = np.stack([i.ravel(), j.ravel()], axis=1) * spacing
        # barycentric coordinates of the lattice points in the triangle (2-D)
        T = np.column_stack([P2[1] - P2[0], P2[2] - P2[0]])
        lam = np.linalg.solve(T, (q - P2[0]).T).T
        inside = (lam[:, 0] >= -1e-9) & (lam[:, 1] >= -1e-9) & (lam.sum(1) <= 1 + 1e-9)
        out.append(o + q[inside, :1] * u + q[inside, 1:] * v)
        for p, r in ((a, b), (b, c), (c, a)):
            k = max(1, int(np.ceil(np.linalg.norm(r - p) / spacing)))
            s = np.linspace(0.0, 1.0, k + 1)[:, None]
            out.append(p + s * (r - p))
    if not out:
        return np.zeros((0, 3))
    pts = np.concatenate(out)
    _, keep = np.unique(np.round(pts, 9), axis=0, return_index=True)
    return pts[np.sort(keep)]


_GRIDS: dict[str, np.ndarray] = {}


def _cached_grid(vertices: np.ndarray, faces: np.ndarray, spacing: float, min_normal_z: float) -> np.ndarray:
    """:func:`candidate_grid`, kept per mesh and settings for the worker's next episode (the lab's environment
    is usually the same mesh every episode)."""
    import hashlib

    key = hashlib.sha256(np.ascontiguousarray(vertices, np.float64).tobytes()
                         + np.ascontiguousarray(faces, np.int64).tobytes()
                         + np.array([spacing, min_normal_z]).tobytes()).hexdigest()
    if key not in _GRIDS:
        if len(_GRIDS) >= 8:
            _GRIDS.clear()
        _GRIDS[key] = candidate_grid(vertices, faces, spacing, min_normal_z)
    return _GRIDS[key]


def eq612_contact(w_A: np.ndarray, candidates_A: np.ndarray) -> tuple[np.ndarray, float]:
    """Thesis Eq. 6.12: the candidate ``C_l`` minimising ``‖τ − C_l × f‖`` for the sensor wrench ``[f, τ]``
    (both in A about A's origin). Returns the point (3,) in A and the minimum (N·m)."""
    f, tau = np.asarray(w_A[:3], np.float64), np.asarray(w_A[3:], np.float64)
    r = np.linalg.norm(tau - np.cross(candidates_A, f), axis=1)
    i = int(np.argmin(r))
    return candidates_A[i], float(r[i])


# --------------------------------------------------------------------------- the label


def _at_stamps(t_src: np.ndarray, t: np.ndarray, tol_ns: int, what: str, eid: str) -> np.ndarray:
    """Index into ``t_src`` of the sample nearest each stamp of ``t``; EpisodeError when one is farther than tol."""
    if len(t_src) == 0:
        raise EpisodeError(f"{eid}: {what} has no samples")
    j = np.searchsorted(t_src, t)
    lo, hi = np.clip(j - 1, 0, len(t_src) - 1), np.clip(j, 0, len(t_src) - 1)
    i = np.where(np.abs(t_src[lo] - t) <= np.abs(t_src[hi] - t), lo, hi)
    gap = np.abs(t_src[i] - t)
    if gap.max() > tol_ns:
        k = int(np.argmax(gap))
        raise EpisodeError(f"{eid}: {what} has no sample within {tol_ns / 1e6:g} ms of ee_pose frame {k} "
                           f"(nearest {gap[k] / 1e6:.3g} ms away)")
    return i


def _check_gelsight(group, meta: dict, t: np.ndarray, tol_ns: int, eid: str) -> None:
    """GelSight frames must match the ee_pose stream: the same count, stamps within tol, the calibrated size."""
    cal = meta.get("calibration", {}).get("gelsight") or {}
    for side in SIDES:
        name = f"gelsight_{side}"
        if side not in cal:
            raise EpisodeError(f"{eid}: episode.yaml has no calibration.gelsight.{side}")
        if name not in group:
            raise EpisodeError(f"{eid}: no {name} stream (the GelSight {side} frames)")
        ts = np.asarray(group[f"{name}/t"][:], np.int64)
        if len(ts) != len(t):
            raise EpisodeError(f"{eid}: {name} has {len(ts)} frames but ee_pose has {len(t)}: the GelSight frames "
                               "do not match the stream")
        gap = np.abs(ts - t)
        if gap.max() > tol_ns:
            k = int(np.argmax(gap))
            raise EpisodeError(f"{eid}: {name} frame {k} is {gap[k] / 1e6:.3g} ms from its ee_pose stamp "
                               f"(tolerance {tol_ns / 1e6:g} ms): the GelSight frames do not match the stream")
        W, H = (int(v) for v in cal[side].get("image_size", (320, 240)))
        shape = tuple(group[f"{name}/data"].shape[1:3])
        if shape != (H, W):
            raise EpisodeError(f"{eid}: {name} frames are {shape[1]}x{shape[0]} but calibration.gelsight.{side}."
                               f"image_size is {W}x{H}")


def label_tactile(group, dest: Path, config: Mapping[str, Any] | None = None) -> dict:
    """Write the ``tactile`` label group of one ingested tactile episode at ``dest`` (docs/tactile.md, "Labels").

    Raises EpisodeError (one line) for an episode without the object or environment (or their meshes), the
    environment F/T, or GelSight frames that match the ee_pose stream and the calibration.
    """
    import zarr

    cfg = TactileLabelConfig.from_mapping(config)
    meta = dict(group.attrs.get("episode", {}))
    eid = str(meta.get("episode_id", "?"))
    for key in ("object", "environment"):
        if not meta.get(key):
            raise EpisodeError(f"{eid}: episode.yaml has no {key} (tactile labels need the {key} and its mesh)")
        if f"mesh_{key}" not in group:
            raise EpisodeError(f"{eid}: the {key} mesh is missing from the store (mesh_{key})")
    for name in ("ee_pose", "gripper_width", "ft_env_wrench"):
        if name not in group:
            raise EpisodeError(f"{eid}: tactile labels need stream {name!r}, which the episode lacks")
    cal = meta.get("calibration", {})
    if not cal.get("ft_env"):
        raise EpisodeError(f"{eid}: episode.yaml has no calibration.ft_env (the environment F/T's pose)")
    tol = int(round(cfg.stamp_tolerance_ms * 1e6))
    t = np.asarray(group["ee_pose/t"][:], np.int64)
    N = len(t)
    if N == 0:
        raise EpisodeError(f"{eid}: ee_pose has no samples")
    _check_gelsight(group, meta, t, tol, eid)
    gcal = cal["gelsight"]

    X_WE = np.asarray(group["ee_pose/data"][:], np.float64)
    width = np.interp(t, np.asarray(group["gripper_width/t"][:], np.int64),
                      np.asarray(group["gripper_width/data"][:], np.float64))
    if "grasped" in group and group["grasped/t"].shape[0]:
        te, ev = np.asarray(group["grasped/t"][:], np.int64), np.asarray(group["grasped/data"][:], bool)
        k = np.searchsorted(te, t, side="right") - 1
        grasped = np.where(k >= 0, ev[np.maximum(k, 0)], False)
    else:
        grasped = np.zeros(N, bool)
    X_EP = np.stack([grasp_frame_E(gcal, float(w)) for w in width])
    g = X_WE @ X_EP
    grasp = np.full(N, -1, np.int64)
    starts = np.flatnonzero(grasped & ~np.r_[False, grasped[:-1]])
    for n, s in enumerate(starts):
        e = s
        while e < N and grasped[e]:
            grasp[e] = n
            e += 1
    first = np.array([starts[grasp[k]] if grasp[k] >= 0 else -1 for k in range(N)], np.int64)
    g0 = np.where(grasp[:, None, None] >= 0, g[np.maximum(first, 0)], np.nan)

    obj, env = meta["object"], meta["environment"]
    X_WO = np.asarray(obj["X_WO"], np.float64)
    X_WN = np.asarray(env["X_WN"], np.float64)
    fixture = str(obj.get("fixture", "plate"))
    if fixture == "plate":
        held = np.ones(N, bool)
    else:  # a stand: known until the gripper takes the object out of it
        held = np.ones(N, bool)
        if len(starts):
            held[starts[0] + 1:] = False
    o = np.where(held[:, None, None], X_WO, np.nan)
    o_r = np.where(grasp[:, None, None] >= 0, pose_inverse(np.where(np.isnan(g0), np.eye(4), g0)) @ X_WO, np.nan)
    fixture_grasp = grasped & (fixture == "plate")
    delta_T = np.full((N, 4, 4), np.nan)
    delta = np.full((N, 6), np.nan)
    if fixture_grasp.any():
        k = np.flatnonzero(fixture_grasp)
        delta_T[k] = pose_inverse(g[k]) @ g0[k]
        delta[k] = np.concatenate([matrix_to_axis_angle(delta_T[k, :3, :3]), delta_T[k, :3, 3]], axis=1)

    # The environment F/T: the wrench the object exerts on the environment, in A; on the object, in P.
    X_WA = np.asarray(cal["ft_env"]["X_WA"], np.float64)
    iw = _at_stamps(np.asarray(group["ft_env_wrench/t"][:], np.int64), t, tol, "ft_env_wrench", eid)
    w_A = np.asarray(group["ft_env_wrench/data"][:], np.float64)[iw]
    w = -transform_wrench(pose_inverse(g) @ X_WA, w_A)
    contact = np.linalg.norm(w_A[:, :3], axis=1) > cfg.contact_force_n
    f = np.where(contact[:, None], -(w_A[:, :3] @ X_WA[:3, :3].T), 0.0)

    # Eq. 6.12 over the candidate grid, for an object in the hand.
    V_N = np.asarray(group["mesh_environment/vertices"][:], np.float64)
    F_N = np.asarray(group["mesh_environment/faces"][:], np.int64)
    C_N = _cached_grid(V_N, F_N, cfg.candidate_spacing_m, cfg.candidate_min_normal_z)
    C_A = transform_points(pose_inverse(X_WA) @ X_WN, C_N)
    c = np.full((N, 3), np.nan)
    c_res = np.full(N, np.nan)
    for k in np.flatnonzero(contact & grasped & (fixture != "plate")):
        p_A, c_res[k] = eq612_contact(w_A[k], C_A)
        c[k] = transform_points(X_WA, p_A)

    # Depth of each gel, rendered from the fixture mesh at its pose.
    caster = _Caster(np.asarray(group["mesh_object/vertices"][:], np.float64),
                     np.asarray(group["mesh_object/faces"][:], np.int64))
    out = zarr.open_group(dest, mode="w-", zarr_format=3)

    def arr(name: str, value: np.ndarray, chunks=None) -> None:
        value = np.ascontiguousarray(value)
        out.create_array(name, shape=value.shape, dtype=value.dtype,
                         chunks=chunks or (value.shape if value.size else None))[...] = value

    contact_px = 0
    for side in SIDES:
        pix = gel_pixel_points(gcal[side])
        H, W = pix.shape[:2]
        depth = np.full((N, H, W), np.nan, np.float32)
        for k in np.flatnonzero(held):
            X_WG = X_WE[k] @ gel_poses_E(gcal, float(width[k]))[side]
            depth[k] = render_depth(caster, X_WO, X_WG, pix, cfg.ray_back_m)
        contact_px += int(np.sum(np.nan_to_num(depth) > cfg.contact_threshold_m))
        arr(f"depth_{side}", depth, chunks=(1, H, W))

    arr("t", t)
    arr("data", w)
    arr("g", g)
    arr("width", width)
    arr("grasped", grasped)
    arr("grasp", grasp)
    arr("held", held)
    arr("o", o)
    arr("o_r", o_r)
    arr("delta", delta)
    arr("delta_T", delta_T)
    arr("w", w)
    arr("contact", contact)
    arr("c", c)
    arr("c_residual", c_res)
    arr("f", f)
    out.attrs.update({
        "units": "m, N, N*m, rad", "frame": "P (wrench, δ), W (poses, c, f), G (depth)",
        "labeler": {"name": "tactile_label", "version": 1, "config": to_plain(dataclasses.asdict(cfg))},
        "task": str(meta.get("task", "")), "object": str(obj.get("name", "")), "fixture": fixture,
        "environment": str(env.get("name", "")), "candidates": int(len(C_N)),
        "candidate_spacing_m": cfg.candidate_spacing_m, "contact_threshold_m": cfg.contact_threshold_m,
    })
    return {"frames": N, "grasps": int(len(starts)), "contacts": int(contact.sum()),
            "eq612": int(np.isfinite(c[:, 0]).sum()), "candidates": int(len(C_N)), "contact_pixels": contact_px}


@register_stage
class TactileLabelStage(EpisodeLabelStage):
    """Ingested tactile episode -> ``labels.zarr/<ep>/tactile`` (map). Config: ``after`` (ingest), ``params``."""

    name = "tactile_label"
    label = LABEL
    params = TactileLabelConfig

    def label_episode(self, group, dest: Path) -> dict:
        return label_tactile(group, dest, self.config.get("params"))
