"""Training and evaluation of the ``ndcf_baseline`` family: the point-cloud encoder-decoder of thesis 4.5.1.

The network is :class:`contactkit.models.ndcf_baseline.NdcfBaselineModel`
(``P, C = f(P̃, w)``); this module wraps it in a LightningModule (loss
:func:`~contactkit.models.ndcf_baseline.baseline_loss`, Adam), registers the
family and implements prediction and evaluation.

Batches (:meth:`NdcfBaselineModule.make_batch`, called by
:class:`contactkit.train.ndcf_data.NdcfDataModule` once per step) are drawn
afresh from the in-memory train trials, per trial:

- the partial cloud P̃ of a random non-empty subset of the 8 cameras (4.5.1's
  camera augmentation, so the encoder is not tied to one camera layout; all
  cameras when the subset saw nothing), resampled to ``n_partial`` points;
- P*: ``n_surface_target`` of the trial's ``surface_points``, without
  replacement where it has enough;
- C*: ``n_patch_target`` of its contact points (``surface_points[surface_contact]``),
  with replacement; a trial without contact points (pruned from the packed
  datasets, so only a guard) uses its surface points nearest the terrain:
  those of highest z in E (E's z points into the terrain, so these are the
  lowest in the world).

Prediction (:func:`predict`) runs the network on one trial's partial cloud
(all cameras by default, the benchmark protocol) and turns the predicted
surface cloud into a watertight mesh by Poisson surface reconstruction
(open3d; :func:`mesh_from_points`), the "meshing algorithm" 4.5.1 applies
before the volumetric IoU. Everything is in frame E, metres.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import lightning as L
import numpy as np
import torch

from contactkit.errors import ContactkitError, require
from contactkit.models.ndcf_baseline import NdcfBaselineConfig, NdcfBaselineModel, baseline_loss
from contactkit.train.ndcf_data import NdcfDataModule, partial_cloud, pick_indices
from contactkit.train.registry import Family, register_family

__all__ = ["NdcfBaselineModule", "build", "load_model", "make_datamodule", "predict", "mesh_from_points",
           "evaluate", "camera_subset", "N_CAMERAS"]

FAMILY = "ndcf_baseline"
VERSION = "1"
N_CAMERAS = 8
"""Virtual depth cameras of the ndcf labels (``partial_camera`` in 0..7, docs/ndcf.md)."""

# Keys of the ``model`` config section that are not NdcfBaselineConfig fields.
_NON_CONFIG_KEYS = ("family", "stage", "variant")

# Trial fields the family reads (the data module loads only these).
TRAIN_FIELDS = ("partial_points", "partial_camera", "wrench", "surface_points", "surface_contact")


def model_config_from(section: Mapping[str, Any]) -> NdcfBaselineConfig:
    """The typed model config from the ``model`` section of a training config (run keys dropped)."""
    return NdcfBaselineConfig.from_mapping({k: v for k, v in dict(section).items() if k not in _NON_CONFIG_KEYS})


def camera_subset(rng: np.random.Generator, n_cameras: int = N_CAMERAS) -> np.ndarray:
    """A random non-empty subset of ``range(n_cameras)``, sorted: its size uniform in 1..n, then the members."""
    k = int(rng.integers(1, n_cameras + 1))
    return np.sort(rng.choice(n_cameras, k, replace=False))


def patch_points(trial: Mapping[str, Any], n_fallback: int = 64) -> np.ndarray:
    """The trial's true contact points (m, E), or, without any, its ``n_fallback`` surface points of highest z.

    E's z points into the terrain, so the highest-z surface points are the
    ones nearest to it: a stand-in for a patch too small to be sampled.
    """
    pts = np.asarray(trial["surface_points"], np.float32)
    contact = np.asarray(trial["surface_contact"], bool)
    if contact.any():
        return pts[contact]
    if len(pts) == 0:
        raise ContactkitError(f"{trial.get('__key__', '?')}: no surface points")
    order = np.argsort(pts[:, 2])[::-1]
    return pts[order[:min(n_fallback, len(pts))]]


class NdcfBaselineModule(L.LightningModule):
    """4.5.1's loss on batches of ``ndcf`` trials; ``.model`` is the plain :class:`NdcfBaselineModel`."""

    def __init__(self, model_cfg: NdcfBaselineConfig | None = None, lr: float = 1e-4,
                 stats: Mapping[str, Any] | None = None):
        super().__init__()
        self.model = NdcfBaselineModel(model_cfg or NdcfBaselineConfig())
        self.lr = float(lr)
        wrench = (dict(stats.get("fields", stats)) if stats else {}).get("wrench")
        if wrench and "mean" in wrench and "std" in wrench:
            self.model.set_wrench_normalization(wrench["mean"], wrench["std"])

    def model_config_dict(self) -> dict:
        return self.model.cfg.to_dict()

    def make_batch(self, trials: Sequence[Mapping[str, Any]], rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """One training batch from numpy trials (see the module docstring).

        Returns ``partial`` (B, n_partial, 3) float32 m, ``wrench`` (B, 6)
        float32 N, N·m, ``surface`` (B, n_surface_target, 3) float32 m,
        ``patch`` (B, n_patch_target, 3) float32 m; all in E.
        """
        cfg = self.model.cfg
        out: dict[str, list] = {"partial": [], "wrench": [], "surface": [], "patch": []}
        for t in trials:
            cams = None
            if cfg.camera_augment:
                cams = camera_subset(rng)
                if not np.isin(np.asarray(t["partial_camera"]), cams).any():
                    cams = None  # this subset saw nothing: all cameras
            out["partial"].append(partial_cloud(t, cfg.n_partial, cameras=cams, rng=rng))
            out["wrench"].append(np.asarray(t["wrench"], np.float32))
            surf = np.asarray(t["surface_points"], np.float32)
            if len(surf) == 0:
                raise ContactkitError(f"{t.get('__key__', '?')}: no surface points")
            out["surface"].append(surf[pick_indices(rng, len(surf), cfg.n_surface_target)])
            patch = patch_points(t)
            out["patch"].append(patch[rng.choice(len(patch), cfg.n_patch_target, replace=True)])
        return {k: torch.as_tensor(np.stack(v).astype(np.float32)) for k, v in out.items()}

    def training_step(self, batch, batch_idx):
        pred = self.model(batch["partial"], batch["wrench"])
        terms = baseline_loss(pred, batch["surface"], batch["patch"], self.model.cfg)
        bs = batch["partial"].shape[0]
        for k, v in terms.items():
            self.log(f"train/{k}", v, batch_size=bs, prog_bar=(k in ("loss", "cd_surface_mm2")),
                     on_step=False, on_epoch=True)
        return terms["loss"]

    def configure_optimizers(self):
        return torch.optim.Adam(self.model.parameters(), lr=self.lr)


def build(cfg: Mapping[str, Any], data) -> NdcfBaselineModule:
    """The LightningModule of a training config: ``cfg['model']`` (NdcfBaselineConfig fields and
    ``family``/``stage``), Adam lr ``cfg['optim']['lr']`` (default 1e-4, the thesis's); the wrench
    normalisation from the stats of ``data`` (the fit's dataset handle: ``stats.json``) when they have
    the ``wrench`` field."""
    lr = float((cfg.get("optim") or {}).get("lr", 1e-4))
    return NdcfBaselineModule(model_config_from(cfg.get("model") or {}), lr=lr, stats=data.stats)


def load_model(model_cfg: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor],
               stats: Mapping[str, Any] | None = None) -> NdcfBaselineModel:
    """Rebuild the trained network from a checkpoint's model config and state dict, in eval mode.

    The state dict carries the wrench normalisation and the templates, so ``stats`` is not needed.
    """
    model = NdcfBaselineModel(model_config_from(model_cfg))
    try:
        model.load_state_dict(dict(state_dict))
    except RuntimeError as exc:
        raise ContactkitError(f"ndcf_baseline checkpoint does not match its model config: "
                              f"{str(exc).splitlines()[0]}") from exc
    return model.eval()


def make_datamodule(cfg: Mapping[str, Any], module: NdcfBaselineModule, data):
    """The train-split data module: batches of ``batch_size`` trials made by ``module.make_batch``."""
    return NdcfDataModule(data, batch_size=int(cfg.get("batch_size", 8)), make_batch=module.make_batch,
                          seed=int(cfg.get("seed", 0)), fields=list(TRAIN_FIELDS))


# --------------------------------------------------------------------------- prediction


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def mesh_from_points(points: np.ndarray, depth: int = 6, knn: int = 20,
                     pad: float = 0.1) -> tuple[np.ndarray, np.ndarray] | None:
    """A watertight, outward mesh through a closed surface cloud (m), or None when none was found.

    Poisson surface reconstruction (open3d): normals from the ``knn`` nearest
    neighbours, oriented away from the cloud's centroid (right for the
    near-convex sponge); the result is cropped to the cloud's bounding box
    padded by ``pad`` of its extent, reduced to its largest connected
    component and kept if watertight. Tries (depth, scale) = (depth, 1.5),
    (depth - 1, 1.5), (depth, 2.0), (depth + 1, 1.5) in turn (scale: the
    reconstruction cube over the cloud's box; open3d's default 1.1 leaves
    holes where the surface meets that cube). Returns vertices (V, 3) float64
    and faces (F, 3) int64 wound outwards.
    """
    o3d = require("open3d", "ndcf")

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) < max(knn, 10):
        return None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=knn))
    normals = np.asarray(pc.normals)
    flip = np.einsum("ij,ij->i", normals, pts - pts.mean(0)) < 0
    normals[flip] *= -1
    pc.normals = o3d.utility.Vector3dVector(normals)
    lo, hi = pts.min(0), pts.max(0)
    margin = pad * (hi - lo).max() + 1e-4
    box = o3d.geometry.AxisAlignedBoundingBox(lo - margin, hi + margin)
    for d, scale in ((depth, 1.5), (depth - 1, 1.5), (depth, 2.0), (depth + 1, 1.5)):
        if d < 2:
            continue
        mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=d, scale=scale)
        mesh = mesh.crop(box)
        if len(mesh.triangles) == 0:
            continue
        labels, counts, _ = mesh.cluster_connected_triangles()
        labels, counts = np.asarray(labels), np.asarray(counts)
        if len(counts) > 1:
            mesh.remove_triangles_by_mask(labels != int(np.argmax(counts)))
        mesh.remove_unreferenced_vertices()
        if not mesh.is_watertight():
            continue
        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.triangles, np.int64)
        if _signed_volume(v, f) < 0:
            f = f[:, ::-1].copy()
        return v, f
    return None


@torch.no_grad()
def predict(model: NdcfBaselineModel, trial: Mapping[str, Any], n_partial: int | None = None,
            cameras: Sequence[int] | None = None, rng: np.random.Generator | int = 0,
            mesh_depth: int = 6) -> dict[str, Any]:
    """One trial: predicted surface and patch clouds from its partial cloud and wrench, and a mesh.

    n_partial: points the partial cloud is resampled to (default the model's
    ``n_partial``, 1024: the benchmark protocol); cameras: the camera subset
    (default all 8). Returns ``surface_points`` (n_surface_out, 3) float64 m,
    ``patch`` (n_patch_out, 3) float64 m, ``mesh`` (vertices (V, 3) float64,
    faces (F, 3) int64; watertight, outward) or None when meshing failed,
    ``infer_s`` (s, the forward pass) and ``mesh_s`` (s, meshing); all in E.
    """
    cfg = model.cfg
    n = cfg.n_partial if n_partial is None else int(n_partial)
    partial = torch.as_tensor(partial_cloud(trial, n, cameras=cameras, rng=rng))[None]
    wrench = torch.as_tensor(np.asarray(trial["wrench"], np.float32).reshape(1, 6))
    was_training = model.training
    model.eval()
    t0 = time.perf_counter()
    out = model(partial, wrench)
    t1 = time.perf_counter()
    model.train(was_training)
    surface = out["surface"][0].double().numpy()
    patch = out["patch"][0].double().numpy()
    mesh = mesh_from_points(surface, depth=mesh_depth)
    t2 = time.perf_counter()
    return {"surface_points": surface, "patch": patch, "mesh": mesh, "infer_s": t1 - t0, "mesh_s": t2 - t1}


def evaluate(model: NdcfBaselineModel, data_dir: Path, out_dir: Path, opts: Mapping[str, Any]) -> dict:
    """Table 4.1 / 4.2 metrics on ``opts['split']`` via :func:`contactkit.train.ndcf_eval.evaluate_family`.

    The checkpoint config's ``eval`` section may set ``limit``, ``all_rotations``, ``mesh_depth``,
    ``cameras`` (the camera subset of the partial cloud) and ``patch_voxel_truth``, and ``opts['eval_overrides']`` (``contactkit train eval … eval.KEY=VALUE``)
    overrides it, as for NDCF; each trial's partial cloud is drawn with its trial index as seed.
    """
    from contactkit.train.ndcf_eval import evaluate_family

    ckpt = opts.get("checkpoint") or {}
    ecfg = {**dict((ckpt.get("config") or {}).get("eval") or {}), **dict(opts.get("eval_overrides") or {})}
    picks = {k: ecfg[k] for k in ("limit", "all_rotations", "patch_voxel_truth") if k in ecfg}
    depth = int(ecfg.get("mesh_depth", 6))
    cameras = [int(c) for c in ecfg.get("cameras") or ()] or None  # the camera subset at test (issue 33, H6)
    return evaluate_family(lambda m, t: predict(m, t, cameras=cameras, rng=int(t.get("trial", 0)), mesh_depth=depth),
                           model, data_dir, out_dir, {**dict(opts), **picks}, label="baseline")


TRAIN_FAMILY = register_family(Family(name=FAMILY, version=VERSION, build=build, evaluate=evaluate,
                                      load_model=load_model, make_datamodule=make_datamodule, monitor="last",
                                      doc="Point-cloud encoder-decoder baseline of NDCF (thesis 4.5.1): the deformed "
                                          "surface and the contact patch as point clouds from a partial cloud and the "
                                          "wrench."))
