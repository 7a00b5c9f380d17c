"""Pipeline stage of chapter V (a deformable tool on a rigid block): the per-step labels of a push.

- ``dr_label`` (map, after ingest) writes ``labels.zarr/<ep>/dr`` (:func:`label_push`): for every recorded
  step k, everything in E_k (the wrist frame at that step), SI units — the tool's segmented partial cloud
  from virtual depth cameras (the ray caster of :mod:`contactkit.pipeline.ndcf_stages`, block and table
  occluding); the block's vertices posed in E_k with a table-contact flag from pose and geometry; gravity
  on the block; the block's motion Δq_k to the next step; the tool's contact point (contact-mesh centroid),
  centre of pressure and force; the table's contact points and forces (docs/deformable-rigid.md, "Labels").

Job config: ``configs/pipeline/deformable_rigid.yaml``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.sources.meta import to_plain
from contactkit.pipeline.stages import EpisodeLabelStage, register_stage

__all__ = ["DrLabelConfig", "label_push", "camera_poses_W", "face_planes", "block_vertex_set", "tool_cloud", "DrLabelStage", "LABEL", "GRAVITY"]

LABEL = "dr"
GRAVITY = 9.81

_STREAMS = ("ee_pose", "object_pose", "fem_nominal", "fem_deformed", "object_mesh", "tool_contact", "env_contact")


@dataclasses.dataclass(frozen=True)
class DrLabelConfig:
    """How a push is labelled (the ``dr_label.params`` section)."""

    table_margin: float = 2.5e-4
    """A block vertex touches the table when its height above the table top is at most the episode's
    ``object.contact_sphere_radius`` plus this (m)."""
    camera_dirs_W: tuple[tuple[float, ...], ...] = ((0.0, -1.0, 0.6), (-0.8, -1.0, 0.4))
    """Directions (W, normalised here) from the sponge's centre to each virtual camera: 1 or 2 cameras that
    follow the sponge (a scene scanner aimed at the tool), both on the −y side of the plane of motion."""
    camera_distance: float = 0.3
    """Distance (m) of each camera from the sponge's centre."""
    camera_size: tuple[int, int] = (96, 72)
    """Depth image width, height (px)."""
    camera_fov_deg: float = 30.0
    """Horizontal field of view (deg)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "DrLabelConfig":
        out = _from_mapping(cls, cfg, what="dr_label params", tuples=True)
        dirs = np.asarray(out.camera_dirs_W, np.float64)
        if dirs.ndim != 2 or dirs.shape[1] != 3 or not 1 <= len(dirs) <= 8 or not np.all(np.isfinite(dirs)) \
                or np.any(np.linalg.norm(dirs, axis=1) < 1e-9):
            raise ContactkitError("dr_label params: camera_dirs_W must list 1 to 8 non-zero 3-vectors")
        if np.any(np.linalg.norm(dirs[:, :2], axis=1) < 1e-6 * np.linalg.norm(dirs, axis=1)):
            raise ContactkitError("dr_label params: a camera straight above or below the sponge has no 'up'")
        if not out.table_margin >= 0 or not out.camera_distance > 0 or not 0 < out.camera_fov_deg < 180:
            raise ContactkitError("dr_label params: table_margin >= 0, camera_distance > 0, 0 < camera_fov_deg < 180")
        if len(out.camera_size) != 2 or min(out.camera_size) < 1:
            raise ContactkitError("dr_label params: camera_size is [width, height] in pixels, both >= 1")
        return out


def camera_poses_W(cfg: DrLabelConfig, centre_W: np.ndarray) -> np.ndarray:
    """(C, 4, 4) ``X_WC`` of the cameras aimed at ``centre_W`` (optical frame: z forward, x right, y down;
    image "down" along −z_W)."""
    out = []
    for d in np.asarray(cfg.camera_dirs_W, np.float64):
        d = d / np.linalg.norm(d)
        p = centre_W + cfg.camera_distance * d
        z = -d
        y = np.array([0.0, 0.0, -1.0]) - z * (-z[2])
        y /= np.linalg.norm(y)
        X = np.eye(4)
        X[:3, :3] = np.column_stack([np.cross(y, z), y, z])
        X[:3, 3] = p
        out.append(X)
    return np.stack(out)


def face_planes(vertices_B: np.ndarray, offsets: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals (F, 3) and offsets (F,) of a convex polytope's faces: ``n·x = d`` on face i,
    ``max_i(n_i·x − d_i)`` the signed distance (exact inside and off the middle of a face)."""
    centre = vertices_B.mean(axis=0)
    normals, ds = [], []
    for a, b in zip(offsets[:-1], offsets[1:]):
        P = vertices_B[flat[a:b]]
        n = np.cross(P[1] - P[0], P[2] - P[0])
        for i in range(2, len(P) - 1):  # Newell-like: the largest corner cross product
            m = np.cross(P[i] - P[0], P[i + 1] - P[0])
            n = m if np.linalg.norm(m) > np.linalg.norm(n) else n
        n = n / np.linalg.norm(n)
        d = float(n @ P.mean(axis=0))
        if n @ centre > d:  # inward: flip
            n, d = -n, -d
        normals.append(n)
        ds.append(d)
    return np.asarray(normals), np.asarray(ds)


def _rotvec(R: np.ndarray) -> np.ndarray:
    from contactkit.geometry.transforms import matrix_to_axis_angle

    return matrix_to_axis_angle(R)


def block_vertex_set(cfg: DrLabelConfig, X_WE: np.ndarray, X_WB: np.ndarray, V_B: np.ndarray, table_top: float,
                     sphere_radius: float, mass: float):
    """The block's vertex set at S steps (the vertex encoder's input) and gravity, from pose and geometry.

    X_WE, X_WB (S, 4, 4) wrist and block poses in W; V_B (K, 3) the block's vertices in B. Returns the
    vertices in W and in E_k (S, K, 3), their height above the table (S, K), the table-contact flag (S, K:
    height <= ``sphere_radius`` + ``cfg.table_margin``) and m·g in E_k (S, 3).
    """
    from contactkit.geometry.transforms import pose_inverse

    X_EW = pose_inverse(X_WE)
    R_EW = X_EW[:, :3, :3]
    V_W = np.einsum("sij,kj->ski", X_WB[:, :3, :3], V_B) + X_WB[:, None, :3, 3]
    V_E = np.einsum("sij,skj->ski", R_EW, V_W) + X_EW[:, None, :3, 3]
    height = V_W[..., 2] - table_top
    table_contact = height <= sphere_radius + cfg.table_margin
    g_W = np.array([0.0, 0.0, -mass * GRAVITY])
    gravity_E = np.einsum("sij,j->si", R_EW, g_W)
    return V_W, V_E, height, table_contact, gravity_E


def tool_cloud(cfg: DrLabelConfig, X_EW: np.ndarray, sponge_W: np.ndarray, sponge_tri: np.ndarray,
               block_W: np.ndarray, block_tri: np.ndarray, table_top: float, table_half: float):
    """The tool's segmented partial cloud at one step: the virtual cameras (:func:`camera_poses_W`, aimed at
    the sponge's centre) ray-cast against the deformed sponge, the block and the table occluding.

    X_EW (4, 4) the inverse wrist pose; sponge_W (V, 3) deformed sponge vertices and sponge_tri its boundary
    triangles; block_W (K, 3) the block's vertices in W and block_tri its triangles. Returns the points
    (P, 3) float32 in E, each one's camera (P,) int8 and the camera poses X_EC (C, 4, 4).
    """
    from contactkit.geometry.transforms import transform_points
    from contactkit.pipeline.ndcf_stages import _render_partial

    top, half = table_top, table_half
    table_v = np.array([[-half, -half, top], [half, -half, top], [half, half, top], [-half, half, top]])
    table_f = np.array([[0, 1, 2], [0, 2, 3]])
    occ_f = np.concatenate([block_tri, table_f + len(block_W)])
    X_WC = camera_poses_W(cfg, sponge_W.mean(axis=0))
    X_EC = np.einsum("ij,cjk->cik", X_EW, X_WC)
    occ_E = transform_points(X_EW, np.concatenate([block_W, table_v]))
    p, c = _render_partial(cfg, X_EC, transform_points(X_EW, sponge_W), sponge_tri, occ_E, occ_f)
    return p, c, X_EC


def label_push(group, dest: Path, config: Mapping[str, Any] | None = None) -> dict:
    """Write the ``dr`` label group of one ingested push at ``dest`` (docs/deformable-rigid.md, "Labels").

    group: the push's ``episodes.zarr`` group (kind fem_push). Raises EpisodeError when a stream is missing
    or the cameras see no sponge at a step.
    """
    import zarr

    from contactkit.geometry.tetmesh import boundary_triangles
    from contactkit.geometry.transforms import pose_inverse, transform_points

    cfg = DrLabelConfig.from_mapping(config)
    meta = dict(group.attrs.get("episode", {}))
    eid = str(meta.get("episode_id", "?"))
    if meta.get("kind") != "fem_push":
        raise EpisodeError(f"{eid}: dr labels need a kind fem_push episode, got {meta.get('kind')!r}")
    for name in _STREAMS:
        if name not in group:
            raise EpisodeError(f"{eid}: fem_push episode lacks stream {name!r}")
    t = np.asarray(group["ee_pose/t"][:], np.int64)
    X_WE = np.asarray(group["ee_pose/data"][:], np.float64)
    X_EW = pose_inverse(X_WE)
    R_EW = X_EW[:, :3, :3]
    X_WB = np.asarray(group["object_pose/data"][:], np.float64)
    S = len(t)
    om = group["object_mesh"]
    props = dict(om.attrs)
    V_B = np.asarray(om["vertices"][:], np.float64)
    tris_B = np.asarray(om["triangles"][:], np.int64)
    flat, offsets = np.asarray(om["polygon_vertices"][:], np.int64), np.asarray(om["polygon_offsets"][:], np.int64)
    top, half = float(props["table_top_z"]), float(props["table_half_extent"])
    mass, radius = float(props["mass"]), float(props["contact_sphere_radius"])

    # Block vertices posed in W and E_k, their height above the table and the table-contact flag; gravity.
    V_W, V_E, height, table_contact, gravity_E = block_vertex_set(cfg, X_WE, X_WB, V_B, top, radius, mass)

    # Block motion k -> k+1: the origin's translation and the world rotation increment, in E_k's axes.
    delta_q = np.full((S, 6), np.nan)
    if S > 1:
        dp_W = X_WB[1:, :3, 3] - X_WB[:-1, :3, 3]
        dR_W = X_WB[1:, :3, :3] @ np.swapaxes(X_WB[:-1, :3, :3], 1, 2)
        delta_q[:-1, :3] = np.einsum("sij,sj->si", R_EW[:-1], dp_W)
        delta_q[:-1, 3:] = np.einsum("sij,sj->si", R_EW[:-1], _rotvec(dR_W))

    # The tool's contact: centroid, centre of pressure on the touched face's plane, force and moment.
    tc = group["tool_contact"]
    in_contact = np.asarray(tc["data"][:], bool)
    F_W = np.asarray(tc["F_Bc_W"][:], np.float64)
    p_WC = np.asarray(tc["p_WC"][:], np.float64)
    normals_B, d_B = face_planes(V_B, offsets, flat)
    p_BC = np.einsum("sji,sj->si", X_WB[:, :3, :3], p_WC - X_WB[:, :3, 3])
    dist_faces = p_BC @ normals_B.T - d_B
    surface_distance = np.where(in_contact, dist_faces.max(axis=1), np.nan)
    face = np.abs(dist_faces).argmin(axis=1)
    n_W = np.einsum("sij,sj->si", X_WB[:, :3, :3], normals_B[face])
    nf = np.einsum("si,si->s", n_W, F_W[:, :3])
    ok = in_contact & (nf < -1e-9)
    r = np.cross(n_W, F_W[:, 3:]) / np.where(ok, nf, 1.0)[:, None]
    cop_W = p_WC + r
    tool_point = np.where(in_contact[:, None], transform_points(X_EW, p_WC), np.nan)
    tool_cop = np.where(ok[:, None], transform_points(X_EW, cop_W), np.nan)
    tool_normal = np.where(in_contact[:, None], np.einsum("sij,sj->si", R_EW, n_W), np.nan)
    tool_force = np.einsum("sij,sj->si", R_EW, F_W[:, :3])
    tool_torque = np.einsum("sij,sj->si", R_EW, F_W[:, 3:])

    # The table's contacts (Drake's), in E_k.
    ec = group["env_contact"]
    env_active = np.asarray(ec["active"][:], bool)
    env_forces = np.einsum("sij,skj->ski", R_EW, np.asarray(ec["f_W"][:], np.float64))
    env_points = np.einsum("sij,skj->ski", R_EW, np.asarray(ec["p_W"][:], np.float64)) + X_EW[:, None, :3, 3]

    # The tool's partial cloud: cameras following the sponge, the block and the table occluding.
    tets = np.asarray(group["fem_deformed/tets"][:], np.int64)
    sponge_tri = boundary_triangles(np.asarray(group["fem_nominal/vertices"][:], np.float64), tets)
    sponge_W = group["fem_deformed/vertices"]
    pts, cams, counts, X_EC_all = [], [], [], []
    for k in range(S):
        p, c, X_EC = tool_cloud(cfg, X_EW[k], np.asarray(sponge_W[k], np.float64), sponge_tri, V_W[k], tris_B,
                                top, half)
        if not len(p):
            raise EpisodeError(f"{eid}: step {k}: the virtual cameras see none of the sponge")
        pts.append(p)
        cams.append(c)
        counts.append(len(p))
        X_EC_all.append(X_EC)
    p_off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    out = zarr.open_group(dest, mode="w-", zarr_format=3)

    def arr(name: str, value: np.ndarray) -> None:
        value = np.ascontiguousarray(value)
        out.create_array(name, shape=value.shape, dtype=value.dtype,
                         chunks=value.shape if value.size else None)[...] = value

    arr("t", t)
    arr("data", tool_point)
    arr("tool_cop", tool_cop)
    arr("tool_normal", tool_normal)
    arr("tool_force", tool_force)
    arr("tool_torque", tool_torque)
    arr("tool_contact", in_contact)
    arr("tool_surface_distance", surface_distance)
    arr("partial_points", np.concatenate(pts))
    arr("partial_camera", np.concatenate(cams))
    arr("partial_offsets", p_off)
    arr("X_EC", np.stack(X_EC_all))
    arr("object_vertices", V_E)
    arr("table_contact", table_contact)
    arr("vertex_height", height)
    arr("gravity", gravity_E)
    arr("delta_q", delta_q)
    arr("env_points", env_points)
    arr("env_forces", env_forces)
    arr("env_active", env_active)
    arr("at_rest", np.asarray(group["sim_state/at_rest"][:], bool) if "sim_state" in group else np.ones(S, bool))
    agree = float(np.mean(np.all(table_contact == env_active, axis=1)))
    out.attrs.update({
        "units": "m, N, N*m, rad", "frame": "E_k",
        "labeler": {"name": "dr_label", "version": 1, "config": to_plain(dataclasses.asdict(cfg))},
        "shape": str(props.get("shape", "")), "mass": mass, "friction": float(props["friction"]),
        "task": str(meta.get("task", "")), "table_contact_agreement": agree,
        "camera_size": list(cfg.camera_size), "camera_fov_deg": cfg.camera_fov_deg,
    })
    return {"steps": S, "partial": int(p_off[-1]), "in_contact": int(in_contact.sum()),
            "table_contact_agreement": agree}


@register_stage
class DrLabelStage(EpisodeLabelStage):
    """Ingested push -> ``labels.zarr/<ep>/dr`` (map). Config: ``after`` (ingest), ``params``."""

    name = "dr_label"
    label = LABEL
    params = DrLabelConfig

    def label_episode(self, group, dest: Path) -> dict:
        return label_push(group, dest, self.config.get("params"))
