"""One episode of a shard dataset in the rerun viewer (``contactkit datasets view``).

Each dataset kind has one function here that maps its schema onto rerun
entities (:data:`VIEWERS`, filled by :func:`viewer`): a new kind adds one
function. Every temporal entity is logged on one timeline, ``step`` (the
sample's step in its episode; for ``contact_dynamics`` the window's first
command), and nothing else: rerun's own ``log_time`` / ``log_tick`` are off.

What each kind shows (docs/viewing.md):

- ``ft_pose``: ``world/ee`` (Transform3D), ``world/trajectory``, ``wrench/{fx..tz}``.
- ``contact_dynamics``: ``world/ee`` (X_WE at the window's first step) with
  ``world/ee/cloud`` (the clipped cloud, in E_t), ``world/window`` (the
  window's poses), ``world/contact_line/label`` (line_W), ``contact/label``,
  ``wrench/*``, ``clearance``; with a checkpoint also
  ``world/contact_line/predicted`` (decoded at the window's first step),
  ``world/contact_line/predicted_horizon`` (unrolled over the window's
  actions) and ``contact/predicted`` (probability).
- ``ndcf``: in the tool frame ``E``: ``E/mesh`` (the deformed mesh, vertices
  coloured by contact), ``E/surface`` (surface points coloured by contact),
  ``E/partial_cloud`` (coloured by camera), ``wrench/*``, ``contact_area``.
- ``shear``: ``world/ee``, ``world/trajectory``, ``cameras/{scene,wrist}``
  (Image), ``tactile/{left,right}`` (Image) with ``tactile/<side>/shear``
  (Arrows2D from the pooling cell centres), ``joints/q<i>``,
  ``gripper/{width,grasped}``.

Reading a dataset needs only numpy (tar members are decoded directly);
rerun-sdk comes with the ``viz`` extra, torch only for ``--ckpt``.
"""

from __future__ import annotations

import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from contactkit.datasets.shards import decode_member, read_manifest, read_manifest_entry
from contactkit.errors import ContactkitError, require
from contactkit.registry import Table

__all__ = ["VIEWERS", "Episode", "viewer", "list_episodes", "read_episode", "view_episode", "TIMELINE",
           "PREDICTION_KINDS"]

#: The one timeline every temporal entity is logged on.
TIMELINE = "step"
WRENCH_NAMES = ("fx", "fy", "fz", "tx", "ty", "tz")
#: Kinds whose viewer draws a checkpoint's predictions (``--ckpt``).
PREDICTION_KINDS = ("contact_dynamics",)

CONTACT_RGB = (230, 60, 40)
FREE_RGB = (150, 150, 150)
LABEL_RGB = (40, 200, 60)
PRED_RGB = (255, 150, 0)
CAMERA_PALETTE = np.array([(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                           (140, 86, 75), (227, 119, 194), (127, 127, 127)], np.uint8)


@dataclass
class Episode:
    """The samples of one episode of a dataset, in step order."""

    dataset_dir: Path
    manifest: dict
    split: str
    episode_id: str
    steps: list[int] = field(default_factory=list)
    samples: list[dict[str, np.ndarray]] = field(default_factory=list)

    @property
    def kind(self) -> str:
        return str(self.manifest.get("kind"))


#: ``fn(rec, episode, predictions | None)`` per kind: log the episode into the recording stream.
ViewFn = Callable[[Any, Episode, Any], None]
VIEWERS: Table[ViewFn] = Table("viewer", "dataset kind")
viewer = VIEWERS.register  # @viewer("kind") registers the schema -> entities mapping of a dataset kind


# --------------------------------------------------------------------------- reading


def _split_names(manifest: dict, split: str | None, dataset_dir: Path) -> list[str]:
    splits = list(manifest["splits"])
    if split is None:
        return splits
    if split not in manifest["splits"]:
        raise ContactkitError(f"{dataset_dir}: no split {split!r}; splits: {', '.join(splits)}")
    return [split]


def _members(dataset_dir: Path, split: str, shard: str):
    path = dataset_dir / "shards" / split / shard
    try:
        tar = tarfile.open(path, "r:")
    except (OSError, tarfile.TarError) as exc:
        raise ContactkitError(f"{path}: cannot open shard ({exc})") from exc
    return path, tar


def list_episodes(dataset_dir: Path, split: str | None = None) -> dict[str, list[str]]:
    """``{split: [episode ids in shard order]}`` of a dataset (only ``split`` when given)."""
    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir)
    out: dict[str, list[str]] = {}
    for name in _split_names(manifest, split, dataset_dir):
        seen: list[str] = []
        for shard in manifest["splits"][name]["shards"]:
            _, tar = _members(dataset_dir, name, shard["name"])
            with tar:
                for member in tar:
                    episode = member.name.split(".", 1)[0].rsplit("__", 1)[0]
                    if not seen or seen[-1] != episode:
                        seen.append(episode)
        out[name] = list(dict.fromkeys(seen))
    return out


def _missing(dataset_dir: Path, episode_id: str, split: str | None, episodes: dict[str, list[str]]) -> ContactkitError:
    ids = [e for ids in episodes.values() for e in ids]
    where = f"split {split!r}" if split is not None else "any split"
    if not ids:
        return ContactkitError(f"{dataset_dir}: no episode {episode_id!r} in {where}: it holds no samples")
    shown = ", ".join(ids[:12]) + (f", ... ({len(ids)} in all)" if len(ids) > 12 else "")
    return ContactkitError(f"{dataset_dir}: no episode {episode_id!r} in {where}; episodes: {shown}")


def read_episode(dataset_dir: Path, episode_id: str, split: str | None = None) -> Episode:
    """Every sample of ``episode_id`` (from ``split``, or the split that holds it).

    Raises ContactkitError naming the available episodes when there is none.
    """
    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir)
    episodes: dict[str, list[str]] = {}
    for name in _split_names(manifest, split, dataset_dir):
        ep = Episode(dataset_dir, manifest, name, episode_id)
        seen: list[str] = []
        current: dict[str, np.ndarray] | None = None
        current_key = None
        done = False
        for shard in manifest["splits"][name]["shards"]:
            path, tar = _members(dataset_dir, name, shard["name"])
            with tar:
                for member in tar:
                    parts = member.name.split(".")
                    if len(parts) != 3:
                        raise ContactkitError(f"{path}: unexpected member {member.name!r}")
                    key, fname, enc = parts
                    episode, _, step = key.rpartition("__")
                    if not seen or seen[-1] != episode:
                        seen.append(episode)
                    if episode != episode_id:
                        if ep.samples:  # samples are in (episode id, step) order: this one is over
                            done = True
                            break
                        continue
                    if key != current_key:
                        current, current_key = {}, key
                        ep.steps.append(int(step))
                        ep.samples.append(current)
                    current[fname] = decode_member(enc, tar.extractfile(member).read())
            if done:
                break
        if ep.samples:
            return ep
        episodes[name] = list(dict.fromkeys(seen))
    raise _missing(dataset_dir, episode_id, split, episodes)


# --------------------------------------------------------------------------- helpers


def _rr():
    return require("rerun", "viz")


def _pose(rec, path: str, X: np.ndarray) -> None:
    rr = _rr()
    X = np.asarray(X, np.float64)
    rec.log(path, rr.Transform3D(translation=X[:3, 3], mat3x3=X[:3, :3]))


def _wrench_series(rec) -> None:
    rr = _rr()
    for name in WRENCH_NAMES:
        unit = "N" if name[0] == "f" else "N*m"
        rec.log(f"wrench/{name}", rr.SeriesLines(names=f"{name} [{unit}]"), static=True)


def _wrench(rec, w: np.ndarray) -> None:
    rr = _rr()
    for name, v in zip(WRENCH_NAMES, np.asarray(w, np.float64).reshape(6)):
        rec.log(f"wrench/{name}", rr.Scalars(float(v)))


def _scalar(rec, path: str, value) -> None:
    rec.log(path, _rr().Scalars(float(value)))


def _world(rec) -> None:
    rr = _rr()
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


def _trajectory(rec, X: np.ndarray) -> None:
    rr = _rr()
    rec.log("world/trajectory", rr.LineStrips3D([np.asarray(X)[:, :3, 3]], colors=[(120, 160, 255)]), static=True)
    rec.log("world/ee", rr.TransformAxes3D(0.05), static=True)


def _lines(rec, path: str, lines: np.ndarray, rgb, radius: float = 0.002) -> None:
    """Line strips (K, 2, 3); K may be 0 (the entity then draws nothing at this step)."""
    rr = _rr()
    lines = np.asarray(lines, np.float64).reshape(-1, 2, 3)
    rec.log(path, rr.LineStrips3D(list(lines), colors=[rgb] * len(lines), radii=[radius] * len(lines)))


def _contact_colors(contact: np.ndarray) -> np.ndarray:
    return np.where(np.asarray(contact, bool)[:, None], np.array(CONTACT_RGB, np.uint8),
                    np.array(FREE_RGB, np.uint8)).astype(np.uint8)


def _magnitude_colors(mag: np.ndarray, vmax: float) -> np.ndarray:
    """Blue (0) → red (vmax and more)."""
    a = np.clip(np.asarray(mag, np.float64) / max(vmax, 1e-9), 0.0, 1.0)[..., None]
    blue, red = np.array([40, 90, 255.0]), np.array([255, 40, 40.0])
    return ((1 - a) * blue + a * red).astype(np.uint8)


# --------------------------------------------------------------------------- kinds


@viewer("ft_pose")
def view_ft_pose(rec, ep: Episode, predictions=None) -> None:
    """Realised pose and F/T wrench at each sample."""
    _world(rec)
    _wrench_series(rec)
    _trajectory(rec, np.stack([s["X_WE"] for s in ep.samples]))
    for step, s in zip(ep.steps, ep.samples):
        rec.set_time(TIMELINE, sequence=step)
        _pose(rec, "world/ee", s["X_WE"])
        _wrench(rec, s["wrench"])


@viewer("contact_dynamics")
def view_contact_dynamics(rec, ep: Episode, predictions=None) -> None:
    """Each window's first step: cloud in E_t, label line, wrench; the window's poses; predictions."""
    rr = _rr()
    _world(rec)
    _wrench_series(rec)
    _trajectory(rec, np.stack([s["X_WE"][0] for s in ep.samples]))
    for k, s in enumerate(ep.samples):
        rec.set_time(TIMELINE, sequence=int(s["step"]))
        X = s["X_WE"]
        _pose(rec, "world/ee", X[0])
        pts = np.asarray(s["points"][0], np.float32)
        rec.log("world/ee/cloud", rr.Points3D(pts, colors=[(90, 140, 200)] * len(pts), radii=0.002))
        rec.log("world/window", rr.LineStrips3D([X[:, :3, 3]], colors=[(200, 200, 80)]))
        contact = bool(s["contact"][0])
        _lines(rec, "world/contact_line/label", s["line_W"][0][None] if contact else np.zeros((0, 2, 3)), LABEL_RGB)
        _scalar(rec, "contact/label", contact)
        _wrench(rec, s["wrench"][0])
        clearance = float(s["clearance"][0]) if "clearance" in s else float("nan")
        if np.isfinite(clearance):
            _scalar(rec, "clearance", clearance)
        if predictions is not None:
            line_W, prob = predictions["line_W"][k], predictions["contact_prob"][k]
            rgb = PRED_RGB if prob[0] > 0.5 else FREE_RGB
            _lines(rec, "world/contact_line/predicted", line_W[0][None], rgb)
            _lines(rec, "world/contact_line/predicted_horizon", line_W[1:][prob[1:] > 0.5], PRED_RGB, 0.001)
            _scalar(rec, "contact/predicted", prob[0])


def _mesh_contact_colors(vertices: np.ndarray, surface: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """Each mesh vertex coloured by the contact label of its nearest surface point."""
    if len(surface) == 0 or len(vertices) == 0:
        return np.tile(np.array(FREE_RGB, np.uint8), (len(vertices), 1))
    try:
        from scipy.spatial import cKDTree
    except ImportError:  # pragma: no cover - scipy comes with the pipeline extra
        return np.tile(np.array(FREE_RGB, np.uint8), (len(vertices), 1))
    _, idx = cKDTree(surface).query(vertices)
    return _contact_colors(np.asarray(contact, bool)[idx])


@viewer("ndcf")
def view_ndcf(rec, ep: Episode, predictions=None) -> None:
    """Each copy of the press in E: deformed mesh and contact patch, partial cloud, wrench."""
    rr = _rr()
    rec.log("E", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("E", rr.TransformAxes3D(0.02), static=True)
    _wrench_series(rec)
    for step, s in zip(ep.steps, ep.samples):
        rec.set_time(TIMELINE, sequence=step)
        verts, tris = np.asarray(s["mesh_vertices"], np.float32), np.asarray(s["mesh_triangles"], np.uint32)
        surface, contact = np.asarray(s["surface_points"], np.float32), np.asarray(s["surface_contact"], bool)
        rec.log("E/mesh", rr.Mesh3D(vertex_positions=verts, triangle_indices=tris,
                                    vertex_colors=_mesh_contact_colors(verts, surface, contact)))
        rec.log("E/surface", rr.Points3D(surface, colors=_contact_colors(contact), radii=0.0006))
        partial = np.asarray(s["partial_points"], np.float32)
        cams = np.asarray(s["partial_camera"], np.int64) % len(CAMERA_PALETTE)
        rec.log("E/partial_cloud", rr.Points3D(partial, colors=CAMERA_PALETTE[cams], radii=0.0006))
        _wrench(rec, s["wrench"])
        _scalar(rec, "contact_area", s["contact_area"])


@viewer("deformable_rigid")
def view_deformable_rigid(rec, ep: Episode, predictions=None) -> None:
    """Each window's first step in the world: the tool's cloud, the block's vertices (on the table in red),
    the tool's contact point and force, the table's contact forces (1 N drawn 1 cm)."""
    rr = _rr()
    _world(rec)
    _trajectory(rec, np.stack([s["X_WE"][0] for s in ep.samples]))
    for step, s in zip(ep.steps, ep.samples):
        rec.set_time(TIMELINE, sequence=step)
        X = np.asarray(s["X_WE"][0], np.float64)
        _pose(rec, "world/ee", X)
        R, p = X[:3, :3], X[:3, 3]
        n = int(s["n_vertices"])
        rec.log("world/tool_cloud", rr.Points3D(np.asarray(s["tool_points"][0], np.float64) @ R.T + p,
                                                colors=[(31, 119, 180)], radii=0.0005))
        v = np.asarray(s["object_vertices"][0, :n], np.float64)
        rec.log("world/block_vertices", rr.Points3D(v[:, :3] @ R.T + p, radii=0.002,
                                                    colors=_contact_colors(v[:, 3] > 0.5)))
        pt = np.asarray(s["tool_point"][0], np.float64) @ R.T + p
        rec.log("world/tool_force", rr.Arrows3D(origins=[pt], vectors=[0.01 * (np.asarray(s["tool_force"][0]) @ R.T)],
                                                colors=[(148, 103, 189)]))
        act = np.asarray(s["env_active"][0, :n], bool)
        pe = np.asarray(s["env_points"][0, :n][act], np.float64) @ R.T + p
        fe = 0.01 * (np.asarray(s["env_forces"][0, :n][act], np.float64) @ R.T)
        rec.log("world/table_forces", rr.Arrows3D(origins=pe, vectors=fe, colors=[(44, 160, 44)] * len(pe)))
        _scalar(rec, "tool_force_N", np.linalg.norm(s["tool_force"][0]))


@viewer("tactile_depth")
def view_tactile_depth(rec, ep: Episode, predictions=None) -> None:
    """Each sample's tactile frame, reference frame, depth label (a depth image, m) and contact mask."""
    rr = _rr()
    for step, s in zip(ep.steps, ep.samples):
        rec.set_time(TIMELINE, sequence=step)
        rec.log("tactile/image", rr.Image(s["image"]))
        rec.log("tactile/reference", rr.Image(s["reference"]))
        rec.log("tactile/depth", rr.DepthImage(np.asarray(s["depth"], np.float32), meter=1.0))
        rec.log("tactile/mask", rr.Image(np.asarray(s["mask"], np.uint8) * 255))
        _scalar(rec, "depth_max_mm", 1e3 * float(np.max(s["depth"])))
        _scalar(rec, "side", int(s["side"]))


@viewer("tactile_grasp")
def view_tactile_grasp(rec, ep: Episode, predictions=None) -> None:
    """Both sensors' frames and references, the δ label (where known) and the grasp wrench label."""
    rr = _rr()
    _wrench_series(rec)
    for step, s in zip(ep.steps, ep.samples):
        rec.set_time(TIMELINE, sequence=step)
        for key in ("image_left", "image_right", "reference_left", "reference_right"):
            rec.log(f"tactile/{key}", rr.Image(s[key]))
        _wrench(rec, s["wrench"])
        if bool(s["has_delta"]):
            for name, v in zip(("wx", "wy", "wz", "vx", "vy", "vz"), np.asarray(s["delta"], np.float64)):
                _scalar(rec, f"delta/{name}", v)
        _scalar(rec, "contact", bool(s["contact"]))


@viewer("tacgraph")
def view_tacgraph(rec, ep: Episode, predictions=None) -> None:
    """Each poke episode frame by frame (the timeline is the frame): the meshes (environment posed, static),
    the grasp frame, both tactile frames, the visual cloud, the Eq. 6.12 contact point and force (1 N drawn
    1 cm) and the grasp wrench."""
    rr = _rr()
    _world(rec)
    _wrench_series(rec)
    for s in ep.samples:
        X_WN = np.asarray(s["X_WN"], np.float64)
        env = np.asarray(s["environment_vertices"], np.float64) @ X_WN[:3, :3].T + X_WN[:3, 3]
        rec.log("world/environment", rr.Mesh3D(vertex_positions=env, triangle_indices=np.asarray(s["environment_faces"]),
                                               vertex_colors=[(170, 170, 170)] * len(env)), static=True)
        _trajectory(rec, np.asarray(s["g"], np.float64))
        if len(s["visual_points"]):
            rec.log("world/visual_cloud", rr.Points3D(np.asarray(s["visual_points"], np.float64),
                                                      colors=[(120, 120, 120)], radii=0.0005), static=True)
        for k in range(len(s["t_ns"])):
            rec.set_time(TIMELINE, sequence=k)
            _pose(rec, "world/ee", s["g"][k])
            rec.log("tactile/left", rr.Image(s["images_left"][k]))
            rec.log("tactile/right", rr.Image(s["images_right"][k]))
            _wrench(rec, s["wrench"][k])
            _scalar(rec, "contact", bool(s["contact"][k]))
            c = np.asarray(s["contact_point"][k], np.float64)
            if bool(s["contact"][k]) and np.isfinite(c).all():
                rec.log("world/contact", rr.Arrows3D(origins=[c], vectors=[0.01 * np.asarray(s["contact_force"][k])],
                                                     colors=[CONTACT_RGB]))
            else:
                rec.log("world/contact", rr.Clear(recursive=False))


@viewer("shear")
def view_shear(rec, ep: Episode, predictions=None) -> None:
    """Annotated camera views, GelSight frames with their shear arrows, joint state and gripper."""
    rr = _rr()
    sec = ep.manifest.get("shear") or {}
    task = (sec.get("episodes") or {}).get(ep.episode_id, {}).get("task")
    p95 = (sec.get("p95_px") or {}).get(task)
    if p95 is None:
        mags = [np.linalg.norm(s[k], axis=-1).ravel() for s in ep.samples for k in s if k.startswith("shear_")]
        p95 = float(np.percentile(np.concatenate(mags), 95)) if mags else 1.0
    p95 = max(float(p95), 1e-3)
    vmax = float(sec.get("clip_factor", 2.0)) * p95
    _world(rec)
    _trajectory(rec, np.stack([s["X_WE"] for s in ep.samples]))
    for step, s in zip(ep.steps, ep.samples):
        rec.set_time(TIMELINE, sequence=step)
        _pose(rec, "world/ee", s["X_WE"])
        for name in sorted(k for k in s if k.startswith("image_")):
            rec.log(f"cameras/{name.removeprefix('image_')}", rr.Image(s[name]))
        for side in ("left", "right"):
            frame, shear = s.get(f"tactile_{side}"), s.get(f"shear_{side}")
            if frame is None:
                continue
            rec.log(f"tactile/{side}", rr.Image(frame))
            if shear is None:
                continue
            hs, ws = shear.shape[:2]
            h, w = frame.shape[:2]
            jj, ii = np.meshgrid((np.arange(ws) + 0.5) * w / ws, (np.arange(hs) + 0.5) * h / hs)
            origins = np.stack([jj, ii], axis=-1).reshape(-1, 2)
            # a p95 shear draws as long as half a pooling cell (as in datasets viz)
            gain = 0.5 * w / ws / p95
            vec = np.asarray(shear, np.float64).reshape(-1, 2)
            rec.log(f"tactile/{side}/shear", rr.Arrows2D(origins=origins, vectors=vec * gain,
                                                          colors=_magnitude_colors(np.linalg.norm(vec, axis=1), vmax)))
        for i, q in enumerate(np.asarray(s["joint_position"]).reshape(-1)):
            _scalar(rec, f"joints/q{i}", q)
        _scalar(rec, "gripper/width", s["gripper_width"])
        _scalar(rec, "gripper/grasped", bool(s["grasped"]))


# --------------------------------------------------------------------------- entry point


def view_episode(dataset_dir: Path, episode_id: str, *, split: str | None = None, out: Path | None = None,
                 predict: Callable[[Episode], dict[str, np.ndarray]] | None = None) -> Episode:
    """Log one episode into a rerun recording: saved to ``out`` (.rrd), else shown in a spawned viewer.

    ``predict(episode)`` gives a model's predictions to draw beside the labels (``--ckpt``: the command
    line passes :func:`contactkit.train.view_predictions.contact_dynamics_predictions`); this module
    reads shards only and imports no model."""
    dataset_dir = Path(dataset_dir)
    manifest, fn = read_manifest_entry(dataset_dir, VIEWERS)
    kind = manifest.get("kind")
    if predict is not None and kind not in PREDICTION_KINDS:
        raise ContactkitError(f"--ckpt: predictions are drawn for {', '.join(PREDICTION_KINDS)} datasets only, "
                              f"this one is {kind}")
    rr = _rr()
    ep = read_episode(dataset_dir, episode_id, split)
    predictions = predict(ep) if predict is not None else None
    rec = rr.RecordingStream("contactkit", recording_id=f"{kind}-{episode_id}")
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        rec.save(out)
    else:
        rec.spawn()
    try:
        fn(rec, ep, predictions)
    finally:
        rec.flush()
        rec.disconnect()
    return ep
