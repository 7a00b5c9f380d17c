"""Pipeline stages of NDCF (thesis chapter IV): FEM press generation, labeling, packing.

- ``generate`` (map, one unit per press): simulates press ``i`` of a
  generation and writes its raw episode ``<out>/<press_id>/``
  (:mod:`contactkit.sim.fem_press`). Job ``fem_generate``; a killed run
  resumes, ``executor=ray`` scales out, a failed or diverged press is
  quarantined with its reason.
- ``ndcf_label`` (map, after ingest) writes ``labels.zarr/<ep>/ndcf``
  (:func:`label_press`, 4.4.3.1): everything in E, metres, SDF negative
  inside — 40k off-surface query points (uniform in the padded box plus
  near-surface samples) with SDF; 20k surface points with normals and contact
  labels (in contact when within ``contact_threshold`` of the terrain); the
  contact patch; nominal-geometry SDF samples for pretraining O; partial
  clouds from 8 virtual depth cameras around the wrist (ray casting), each
  point tagged with its camera.
- ``pack_ndcf`` (reduce) packs the ``ndcf`` kind like ``pack`` and adds an
  ``ndcf`` section to ``manifest.json``: the trials (one per sample: press and
  rotation copy) with their index, which the trial-code embedding uses.

Job configs: ``configs/pipeline/fem_generate.yaml``, ``configs/pipeline/ndcf.yaml``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError, EpisodeError, require
from contactkit.pipeline.runner import RunContext, Stage, Unit
from contactkit.pipeline.stages import PackStage, ensure_group, register_stage, upstream_units

__all__ = ["NdcfLabelConfig", "label_press", "camera_poses", "GenerateStage", "NdcfLabelStage",
           "NdcfPackStage", "LABEL"]

LABEL = "ndcf"


@dataclasses.dataclass(frozen=True)
class NdcfLabelConfig:
    """How a press is labeled (the ``ndcf_label.params`` section)."""

    n_query: int = 40_000
    """Off-surface query points with SDF (4.4.3.1: 40k)."""
    uniform_fraction: float = 0.5
    """Share of the query points drawn uniformly in the padded box; the rest near the surface."""
    near_sigmas: tuple[float, ...] = (0.001, 0.004)
    """Std (m) of the Gaussian offsets of near-surface query points, split evenly."""
    pad: float = 0.01
    """Padding (m) of the box around the deformed sponge for uniform samples."""
    n_surface: int = 20_000
    """Surface points with normals and contact labels (4.4.3.1: 20k)."""
    contact_threshold: float = 5e-4
    """A surface point within this signed distance (m) of the terrain is in contact."""
    n_nominal: int = 20_000
    """Nominal-geometry SDF samples for pretraining O (half of them on the surface)."""
    cameras: int = 8
    """Virtual depth cameras evenly around the wrist (4.4.3.1: 8)."""
    camera_radius: float = 0.12
    """Distance (m) of the cameras from E's z axis."""
    camera_z: float = 0.0
    """Height of the cameras along E's z (m; 0 = the mount face, the sponge spans 0..size)."""
    camera_size: tuple[int, int] = (64, 48)
    """Depth image width, height (px)."""
    camera_fov_deg: float = 45.0
    """Horizontal field of view (deg)."""
    seed: int = 0
    """Seed of the samplers (mixed with the episode id)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "NdcfLabelConfig":
        out = _from_mapping(cls, cfg, what="ndcf_label params", tuples=True)
        if min(out.n_query, out.n_surface, out.n_nominal, out.cameras) < 1:
            raise ContactkitError("ndcf_label params: n_query, n_surface, n_nominal and cameras must be >= 1")
        return out


def _rng(seed: int, episode: str) -> np.random.Generator:
    digest = hashlib.sha256(f"ndcf_label:{seed}:{episode}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def camera_poses(cfg: NdcfLabelConfig, size: float) -> np.ndarray:
    """(C, 4, 4) float64 ``X_EC`` of the virtual cameras: evenly around E's z axis,
    optical frame (z forward, x right, y down) looking at the sponge centre."""
    target = np.array([0.0, 0.0, size / 2])
    out = []
    for k in range(cfg.cameras):
        a = 2 * math.pi * k / cfg.cameras
        p = np.array([cfg.camera_radius * math.cos(a), cfg.camera_radius * math.sin(a), cfg.camera_z])
        z = target - p
        z /= np.linalg.norm(z)
        # Image "down" roughly along +z_E (towards the terrain) keeps images upright.
        y = np.array([0.0, 0.0, 1.0]) - z * z[2]
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        X = np.eye(4)
        X[:3, :3] = np.column_stack([x, y, z])
        X[:3, 3] = p
        out.append(X)
    return np.stack(out)


def _render_partial(cfg: NdcfLabelConfig, X_EC: np.ndarray, sponge_v, sponge_f, terrain_v, terrain_f):
    """Ray-cast each camera against sponge + terrain; keep the rays that hit the sponge first.

    Returns points (P, 3) float32 in E and camera (P,) int8.
    """
    o3d = require("open3d", "ndcf")

    scene = o3d.t.geometry.RaycastingScene()
    sid = scene.add_triangles(o3d.core.Tensor(sponge_v.astype(np.float32)), o3d.core.Tensor(sponge_f.astype(np.uint32)))
    scene.add_triangles(o3d.core.Tensor(terrain_v.astype(np.float32)), o3d.core.Tensor(terrain_f.astype(np.uint32)))
    W, H = cfg.camera_size
    f = (W / 2) / math.tan(math.radians(cfg.camera_fov_deg) / 2)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d_C = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones_like(u)], -1).reshape(-1, 3)
    d_C /= np.linalg.norm(d_C, axis=1, keepdims=True)
    pts, cams = [], []
    for c, X in enumerate(X_EC):
        d_E = d_C @ X[:3, :3].T
        o_E = np.broadcast_to(X[:3, 3], d_E.shape)
        rays = o3d.core.Tensor(np.concatenate([o_E, d_E], 1).astype(np.float32))
        hit = scene.cast_rays(rays)
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy()
        ok = np.isfinite(t) & (gid == sid)
        pts.append((o_E[ok] + d_E[ok] * t[ok, None]).astype(np.float32))
        cams.append(np.full(int(ok.sum()), c, np.int8))
    return np.concatenate(pts), np.concatenate(cams)


def label_press(group, dest: Path, config: Mapping[str, Any] | None = None) -> dict:
    """Write the ``ndcf`` label group of one ingested press at ``dest`` (docs/ndcf.md).

    group: the press's ``episodes.zarr`` group (kind fem_press). Raises
    EpisodeError when the press lacks its FEM streams or the deformed surface
    is not a closed mesh.
    """
    import zarr

    from contactkit.geometry.sdf import MeshSDF, box_sdf, sample_surface, triangle_normals
    from contactkit.geometry.transforms import pose_inverse, transform_points
    from contactkit.geometry.tetmesh import boundary_triangles

    cfg = NdcfLabelConfig.from_mapping(config)
    meta = dict(group.attrs.get("episode", {}))
    eid = str(meta.get("episode_id", "?"))
    if meta.get("kind") != "fem_press":
        raise EpisodeError(f"{eid}: ndcf labels need a kind fem_press episode, got {meta.get('kind')!r}")
    for name in ("fem_nominal", "fem_deformed", "terrain", "ee_pose", "wrench", "contact"):
        if name not in group:
            raise EpisodeError(f"{eid}: fem_press episode lacks stream {name!r}")
    rng = _rng(cfg.seed, eid)
    X_WE = np.asarray(group["ee_pose/data"][0], np.float64)
    X_EW = pose_inverse(X_WE)
    tets = np.asarray(group["fem_deformed/tets"][:], np.int64)
    v_def_E = transform_points(X_EW, np.asarray(group["fem_deformed/vertices"][0], np.float64))
    v_nom_E = np.asarray(group["fem_nominal/vertices"][:], np.float64)
    tri = boundary_triangles(v_nom_E, tets)  # wound on the nominal mesh; valid while no tet inverts
    terrain_E = transform_points(X_EW, np.asarray(group["terrain/vertices"][:], np.float64))
    terrain_f = np.asarray(group["terrain/triangles"][:], np.int64)
    size = float(meta.get("sponge", {}).get("size", v_nom_E[:, 0].max() - v_nom_E[:, 0].min()))
    lo_nom, hi_nom = v_nom_E.min(axis=0), v_nom_E.max(axis=0)

    sponge = MeshSDF(v_def_E, tri)
    terrain = MeshSDF(terrain_E, terrain_f)

    # Surface points with normals and contact labels.
    s_pts, s_nrm = sample_surface(v_def_E, tri, cfg.n_surface, rng)
    s_contact = terrain.signed_distance(s_pts) <= cfg.contact_threshold

    # Off-surface query points: uniform in the padded box + Gaussian around the surface.
    n_uni = int(round(cfg.n_query * cfg.uniform_fraction))
    lo, hi = v_def_E.min(axis=0) - cfg.pad, v_def_E.max(axis=0) + cfg.pad
    q_uni = lo + rng.random((n_uni, 3)) * (hi - lo)
    n_near = cfg.n_query - n_uni
    base, _ = sample_surface(v_def_E, tri, n_near, rng)
    sig = np.asarray(cfg.near_sigmas, np.float64)[np.arange(n_near) % len(cfg.near_sigmas)]
    q_near = base + rng.normal(size=(n_near, 3)) * sig[:, None]
    q = np.concatenate([q_uni, q_near])
    q_sdf = sponge.signed_distance(q)

    # Nominal geometry (pretraining of O): exact box SDF, half on the surface.
    n_on = cfg.n_nominal // 2
    nominal_tri = boundary_triangles(v_nom_E, tets)
    n_on_pts, _ = sample_surface(v_nom_E, nominal_tri, n_on, rng)
    n_off = lo_nom - cfg.pad + rng.random((cfg.n_nominal - n_on, 3)) * (hi_nom - lo_nom + 2 * cfg.pad)
    nom_pts = np.concatenate([n_on_pts, n_off])
    nom_sdf, nom_nrm = box_sdf(nom_pts, lo_nom, hi_nom)
    nom_sdf[:n_on] = 0.0  # on the surface by construction (float noise aside)
    nom_surface = np.zeros(len(nom_pts), bool)
    nom_surface[:n_on] = True

    X_EC = camera_poses(cfg, size)
    p_pts, p_cam = _render_partial(cfg, X_EC, v_def_E, tri, terrain_E, terrain_f)

    area_drake = float(np.sum(group["contact/area"][:]))
    patch = s_pts[s_contact].astype(np.float32)
    # Contact area of the labels: the surface share of the sampled points in contact.
    _, tri_area = triangle_normals(v_def_E, tri)
    area_label = float(tri_area.sum() * s_contact.mean())

    out = zarr.open_group(dest, mode="w-", zarr_format=3)
    t_ns = int(group["ee_pose/t"][0])

    def arr(name: str, value: np.ndarray) -> None:
        value = np.ascontiguousarray(value)
        out.create_array(name, shape=value.shape, dtype=value.dtype,
                         chunks=value.shape if value.size else None)[...] = value

    arr("t", np.asarray([t_ns], np.int64))
    arr("data", patch)
    arr("query_points", q.astype(np.float32))
    arr("query_sdf", q_sdf.astype(np.float32))
    arr("surface_points", s_pts.astype(np.float32))
    arr("surface_normals", s_nrm.astype(np.float32))
    arr("surface_contact", s_contact)
    arr("nominal_points", nom_pts.astype(np.float32))
    arr("nominal_sdf", nom_sdf.astype(np.float32))
    arr("nominal_normals", nom_nrm.astype(np.float32))
    arr("nominal_surface", nom_surface)
    arr("partial_points", p_pts)
    arr("partial_camera", p_cam)
    arr("X_EC", X_EC)
    arr("mesh_vertices", v_def_E.astype(np.float32))
    arr("mesh_triangles", tri.astype(np.int32))
    out.attrs.update({
        "units": "m", "frame": "E",
        "labeler": {"name": "ndcf_label", "version": 1, "config": _plain(dataclasses.asdict(cfg))},
        "contact_area_m2": area_drake, "contact_area_label_m2": area_label,
        "terrain": str(meta.get("terrain", {}).get("kind", "")),
        "camera_size": list(cfg.camera_size), "camera_fov_deg": cfg.camera_fov_deg,
    })
    return {"query": int(len(q)), "surface": int(len(s_pts)), "patch": int(len(patch)),
            "partial": int(len(p_pts)), "contact_area_m2": area_drake}


def _plain(x):
    from contactkit.pipeline.sources.meta import to_plain

    return to_plain(x)


# --------------------------------------------------------------------------- stages


@register_stage
class GenerateStage(Stage):
    """Simulate press ``i`` and write its raw episode ``<out>/<press_id>`` (map, no upstream).

    Config: ``episodes`` (N), ``terrain`` (box|curves|ridges|all), ``seed``,
    ``start`` (first press index, default 0), ``press`` (:class:`PressConfig`
    fields) and ``per_press`` (``{index: {PressConfig field: value}}``, to
    redo single presses with other settings).
    """

    name = "generate"
    version = "1"
    kind = "map"

    #: Keys that say which presses to run, not how: kept out of ``config`` (which
    #: the runner hashes into every unit's key), so extending a generation, or
    #: redoing one press with ``per_press``, leaves the other presses committed.
    PLAN_KEYS = ("episodes", "start", "per_press", "timeout_s")

    def __init__(self, config: dict | None = None):
        config = dict(config or {})
        self.plan = {k: config.pop(k) for k in self.PLAN_KEYS if k in config}
        super().__init__(config)

    def _press_cfg(self, index: int, per_press: bool = True):
        from contactkit.sim.fem_press import PressConfig

        over = {}
        if per_press:
            table = self.plan.get("per_press") or {}
            over = dict(table.get(index) or table.get(str(index)) or {})
        return PressConfig.from_mapping({**dict(self.config.get("press") or {}), **over})

    def units(self, ctx: RunContext) -> list[Unit]:
        from contactkit.sim.fem_press import press_episode_id, terrain_of

        n = int(self.plan.get("episodes", 0))
        if n < 1:
            raise ContactkitError("generate: episodes must be >= 1")
        start = int(self.plan.get("start", 0))
        seed = int(self.config.get("seed", 0))
        terrain = str(self.config.get("terrain", "all"))
        units = []
        self._press_cfg(start, per_press=False)  # a bad shared config fails the job early
        table = self.plan.get("per_press") or {}
        for i in range(start, start + n):
            over = table.get(i) or table.get(str(i)) or {}
            units.append(Unit(id=press_episode_id(i),
                              inputs=(("press", json.dumps([seed, i, terrain_of(terrain, i),
                                                            dict(self.config.get("press") or {}), dict(over)],
                                                           sort_keys=True, default=str)),),
                              payload={"index": i, "seed": seed, "terrain": terrain_of(terrain, i)}))
        return units

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.out / unit.id

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        import shutil
        import tempfile

        from contactkit.sim.fem_press import sample_press, simulate_press_isolated, write_press_episode

        i = unit.payload["index"]
        try:
            cfg = self._press_cfg(i)
        except ContactkitError as exc:
            # A per-press override Drake would reject: this press fails, the others go on.
            raise EpisodeError(f"{unit.id}: {exc}") from exc
        spec = sample_press(cfg, unit.payload["terrain"], unit.payload["seed"], i)
        timeout = self.plan.get("timeout_s")
        with tempfile.TemporaryDirectory(prefix="ck-press-") as work:
            res = simulate_press_isolated(cfg, spec, Path(work), None if timeout is None else float(timeout))
            # The runner renames tmp into place: write the episode under a
            # scratch root, then move its folder to tmp.
            ep = write_press_episode(Path(work) / "root", cfg, spec, res)
            shutil.move(str(ep), str(tmp))
        return {"terrain": spec.terrain.kind, "depth": spec.depth, "wall_s": round(res.wall_s, 3),
                "contact_area_m2": float(sum(c["area"] for c in res.contacts))}


@register_stage
class NdcfLabelStage(Stage):
    """Ingested press -> ``labels.zarr/<ep>/ndcf`` (map). Config: ``after`` (ingest), ``params``."""

    name = "ndcf_label"
    version = "1"
    kind = "map"

    def units(self, ctx: RunContext) -> list[Unit]:
        NdcfLabelConfig.from_mapping(self.config.get("params"))
        ensure_group(ctx.out / "labels.zarr", {"schema_version": 1})
        up = self.config.get("after", "ingest")
        return [Unit(id=uid, inputs=((up, key),)) for uid, key in upstream_units(ctx, up)]

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.out / "labels.zarr" / unit.id / LABEL

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        import zarr

        group = zarr.open_group(ctx.out / "episodes.zarr" / unit.id, mode="r")
        ensure_group(ctx.out / "labels.zarr" / unit.id)
        return label_press(group, tmp, self.config.get("params"))


@register_stage
class NdcfPackStage(PackStage):
    """Staged ``ndcf`` samples -> ``<out>/datasets/ndcf`` with an ``ndcf`` manifest section (reduce).

    The section lists, per split, the trials in sample order: ``{"key",
    "episode", "rotation", "terrain"}``; a trial's index is its position in
    its split's list (the trial-code embedding rows of the train split).
    """

    name = "pack_ndcf"
    version = "1"
    kind = "reduce"

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        from contactkit.datasets.loader import ShardDataset
        from contactkit.datasets.shards import _dump_json

        info = super().execute(ctx, unit, tmp)
        path = tmp / "manifest.json"
        manifest = json.loads(path.read_text())
        trials: dict[str, list] = {}
        for split in manifest["splits"]:
            rows = []
            for s in ShardDataset(tmp, split, fields=["rotation", "terrain"]):
                key = s["__key__"]
                rows.append({"key": key, "episode": key.split("__")[0], "rotation": int(s["rotation"]),
                             "terrain": int(s["terrain"])})
            trials[split] = rows
        pruned = {}
        for uid, _ in unit.inputs:
            rec = ctx.commit_path(self.config.get("after", "samples"), uid)
            if rec.exists():
                n = json.loads(rec.read_text()).get("info", {}).get("samples")
                if n == 0:
                    pruned[uid] = "contact area below min_contact_area (4.4.3.1)"
        manifest["ndcf"] = {"trials": trials, "pruned": dict(sorted(pruned.items())),
                            "terrains": ["box", "curves", "ridges"]}
        path.write_bytes(_dump_json(manifest))
        return info
