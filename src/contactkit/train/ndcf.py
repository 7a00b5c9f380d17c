"""Training and evaluation of the ``ndcf`` family (thesis ch. IV, 4.3–4.4).

Three stages, one family (``model.stage``):

- ``stage=pretrain``: the nominal SDF O alone on the nominal samples of the
  dataset (L1 + ξ·normal loss, 4.3.2 (1)); the checkpoint holds the whole
  model (untrained D, T, E, codes) so ``stage=train`` can start from it.
- ``stage=train``: O loaded from ``model.pretrained`` and frozen; E, H_D,
  H_T and the trial codes trained end to end with every term and weight of
  4.3.2 / 4.4.1–4.4.2 (:func:`contactkit.models.ndcf.train_loss`).
- ``stage=contact`` (ours, not in the thesis): a ``stage=train`` model loaded
  whole, everything frozen but the contact hypernetwork H_T, which is trained
  on codes inferred from each train trial's partial cloud as evaluation
  infers them (Eq. 4.6), instead of the auto-decoded codes it saw in
  ``stage=train`` (docs/ndcf.md). The geometry is unchanged.

Each step draws, per trial of the batch, ``n_query`` off-surface query
points, ``n_surface`` surface points and ``n_nominal`` nominal-surface points
afresh from the trial's labels (:class:`contactkit.train.ndcf_data.NdcfDataModule`),
so an epoch is one pass over the train trials with new points each time.

Evaluation (:func:`evaluate`, via :mod:`contactkit.train.ndcf_eval`): per
held-out trial, infer the code from the partial cloud and the wrench
(Eq. 4.6), mesh the SDF by marching cubes and sample the contact patch
(Eq. 4.2); Table 4.1 / 4.2 metrics and pictures.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Mapping

import lightning as L
import numpy as np
import torch
from torch.nn import functional as F

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError
from contactkit.models.ndcf import (NdcfConfig, NdcfModel, contact_patch, extract_mesh, infer_latent,
                                    pretrain_loss, train_loss)
from contactkit.train.ndcf_data import NdcfDataModule, partial_cloud, pick_indices, trial_keys
from contactkit.train.registry import Family, register_family

FAMILY = "ndcf"
VERSION = "1"
STAGES = ("pretrain", "train", "contact")

# Keys of the ``model`` config section that are not NdcfConfig fields.
_RUN_KEYS = ("family", "stage", "pretrained", "n_query", "n_surface", "n_nominal", "code_lr", "normalize_wrench",
             "trained", "contact_codes", "contact_partial", "contact_band", "contact_lr", "n_cloud",
             "contact_positive_share")


def pick_surface(rng: np.random.Generator, contact: np.ndarray, n: int, positive_share: float = 0.0) -> np.ndarray:
    """``n`` indices of a trial's surface points: uniform (``positive_share`` 0, exactly :func:`pick_indices`),
    else ``round(share * n)`` of its contact points and the rest of the others (a trial without both kinds:
    uniform)."""
    contact = np.asarray(contact, bool)
    pos, neg = np.flatnonzero(contact), np.flatnonzero(~contact)
    if positive_share <= 0 or not len(pos) or not len(neg):
        return pick_indices(rng, len(contact), n)
    k = min(n, max(1, int(round(positive_share * n))))
    return np.concatenate([pos[pick_indices(rng, len(pos), k)], neg[pick_indices(rng, len(neg), n - k)]])


@dataclasses.dataclass(frozen=True)
class NdcfRunConfig:
    """How one ``ndcf`` fit runs (the non-architecture keys of the ``model`` section)."""

    stage: str = "train"
    """pretrain | train | contact."""
    pretrained: str | None = None
    """stage=train: checkpoint of a stage=pretrain run; its O is loaded and frozen."""
    n_query: int = 4000
    """Off-surface query points per trial per step."""
    n_surface: int = 2000
    """Surface points (SDF 0, normals, contact labels) per trial per step."""
    contact_positive_share: float = 0.0
    """Ours (issue 33, H2): the share of a trial's ``n_surface`` points drawn from its contact points (with
    replacement when it has fewer), the rest from the others, for a trial with both; 0: uniform over the
    surface (the thesis; about 2-3 % contact)."""
    n_nominal: int = 2000
    """Nominal samples per trial per step (pretraining), or nominal surface points (Chamfer target P*)."""
    code_lr: float | None = None
    """Learning rate of the trial codes (default: optim.lr)."""
    n_cloud: int = 1024
    """stage=train with ``contact_cloud``: partial points (all cameras, resampled per step) T's encoder
    reads per trial; evaluation's n_partial."""
    trained: str | None = None
    """stage=contact: checkpoint of a stage=train run, loaded whole."""
    contact_codes: int = 1
    """stage=contact: codes inferred per train trial, each from another resample of its partial cloud."""
    contact_partial: int = 1024
    """stage=contact: partial points each code is inferred from (evaluation's n_partial)."""
    contact_band: float = 0.0
    """stage=contact: r (m); > 0 adds the contact BCE on query points within r of the surface, labelled by
    their distance to the true contact (< r); 0: surface points only."""
    contact_lr: float | None = None
    """stage=contact: learning rate of H_T (default: optim.lr)."""

    @classmethod
    def from_model_section(cls, section: Mapping[str, Any]) -> "NdcfRunConfig":
        out = _from_mapping(cls, section, what="model", ignore_unknown=True)
        if out.stage not in STAGES:
            raise ContactkitError(f"model.stage must be one of {', '.join(STAGES)}, got {out.stage!r}")
        if min(out.n_query, out.n_surface, out.n_nominal, out.n_cloud) < 1:
            raise ContactkitError("model.n_query, n_surface, n_nominal and n_cloud must be >= 1")
        if not 0.0 <= out.contact_positive_share < 1.0:
            raise ContactkitError(f"model.contact_positive_share must be in [0, 1), got {out.contact_positive_share}")
        if out.contact_codes < 1 or out.contact_partial < 1 or not out.contact_band >= 0:
            raise ContactkitError("model.contact_codes and contact_partial must be >= 1 and contact_band >= 0 (m)")
        return out


def model_config_from(section: Mapping[str, Any]) -> NdcfConfig:
    return NdcfConfig.from_mapping({k: v for k, v in dict(section).items() if k not in _RUN_KEYS})


class NdcfModule(L.LightningModule):
    """NDCF pretraining (O), end-to-end training (E, H_D, H_T, codes; O frozen) or H_T on inferred codes.

    pretrained_state: stage=train, the pretrain checkpoint's weights (O is taken);
    stage=contact, the stage=train checkpoint's weights (all are taken).
    """

    def __init__(self, model_cfg: NdcfConfig, run: NdcfRunConfig, n_trials: int, lr: float = 1e-4,
                 pretrained_state: Mapping[str, torch.Tensor] | None = None):
        super().__init__()
        self.model = NdcfModel(model_cfg, n_trials=n_trials)
        self.run, self.lr, self.n_trials = run, float(lr), int(n_trials)
        if run.stage == "contact":
            if pretrained_state is None:
                raise ContactkitError("stage=contact needs model.trained=<checkpoint of a stage=train run>")
            self.model.load_state_dict(dict(pretrained_state))
            self.model.requires_grad_(False)
            self.model.contact.requires_grad_(True)
            # The codes T trains on, inferred once at the start of fitting (Lightning's checkpoints keep
            # them, so a resumed run does not infer them again); not part of the model's weights.
            self.register_buffer("contact_codes", torch.zeros(n_trials, run.contact_codes, model_cfg.latent_dim))
            self.register_buffer("contact_codes_ready", torch.zeros((), dtype=torch.bool))
        elif run.stage == "train":
            if pretrained_state is None:
                raise ContactkitError("stage=train needs model.pretrained=<checkpoint of a stage=pretrain run>")
            obj = {k[len("object."):]: v for k, v in pretrained_state.items() if k.startswith("object.")}
            if not obj:
                raise ContactkitError("model.pretrained: the checkpoint has no nominal SDF (object.*) weights")
            self.model.object.load_state_dict(obj)
            self.model.object.requires_grad_(False)

    def model_config_dict(self) -> dict:
        d = dataclasses.asdict(self.model.cfg)
        return {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()},
                "n_trials": self.n_trials, "stage": self.run.stage}

    # -- data: drawn per step from the in-memory trials (NdcfDataModule)
    def make_batch(self, trials: list[dict], rng: np.random.Generator) -> dict[str, torch.Tensor]:
        r = self.run
        if r.stage == "pretrain":
            idx = [pick_indices(rng, len(t["nominal_points"]), r.n_nominal) for t in trials]
            return {"nominal_points": torch.as_tensor(np.stack([t["nominal_points"][i] for t, i in zip(trials, idx)])),
                    "nominal_sdf": torch.as_tensor(np.stack([t["nominal_sdf"][i] for t, i in zip(trials, idx)])),
                    "nominal_normals": torch.as_tensor(np.stack([t["nominal_normals"][i] for t, i in zip(trials, idx)])),
                    "nominal_surface": torch.as_tensor(np.stack([t["nominal_surface"][i] for t, i in zip(trials, idx)]))}
        if r.stage == "contact":
            return self._contact_batch(trials, rng)
        out: dict[str, list] = {k: [] for k in ("query_points", "query_sdf", "surface_points", "surface_normals",
                                                "surface_contact", "nominal_points", "nominal_surface", "wrench")}
        for t in trials:
            iq = pick_indices(rng, len(t["query_points"]), r.n_query)
            js = pick_surface(rng, t["surface_contact"], r.n_surface, r.contact_positive_share)
            on = np.flatnonzero(t["nominal_surface"])
            kn = on[pick_indices(rng, len(on), r.n_nominal)]
            out["query_points"].append(t["query_points"][iq])
            out["query_sdf"].append(t["query_sdf"][iq])
            out["surface_points"].append(t["surface_points"][js])
            out["surface_normals"].append(t["surface_normals"][js])
            out["surface_contact"].append(t["surface_contact"][js])
            out["nominal_points"].append(t["nominal_points"][kn])
            out["nominal_surface"].append(np.ones(len(kn), bool))
            out["wrench"].append(t["wrench"])
            if self.model.cfg.contact_cloud:
                out.setdefault("partial_points", []).append(partial_cloud(t, r.n_cloud, rng=rng))
        return {k: torch.as_tensor(np.stack(v)) for k, v in out.items()}

    def _contact_batch(self, trials: list[dict], rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """stage=contact: surface points with their labels, band points (contact_band > 0), a code pick."""
        r = self.run
        pts, lab = [], []
        for t in trials:
            js = pick_surface(rng, t["surface_contact"], r.n_surface, r.contact_positive_share)
            p, c = [t["surface_points"][js]], [t["surface_contact"][js]]
            if r.contact_band > 0:
                bp, bc = band_labels(t, r.contact_band)
                if len(bp) == 0:  # nothing near the surface: surface points stand in
                    bp, bc = t["surface_points"], t["surface_contact"]
                jb = pick_indices(rng, len(bp), r.n_query)
                p.append(bp[jb])
                c.append(bc[jb])
            pts.append(np.concatenate(p))
            lab.append(np.concatenate(c))
        return {"points": torch.as_tensor(np.stack(pts)), "contact": torch.as_tensor(np.stack(lab)),
                "wrench": torch.as_tensor(np.stack([t["wrench"] for t in trials])),
                "code_pick": torch.as_tensor(rng.integers(r.contact_codes, size=len(trials)), dtype=torch.int64)}

    def on_train_start(self) -> None:
        # Here, not in on_fit_start: Lightning's Timer has started, so trainer.max_time covers the inference.
        if self.run.stage != "contact" or bool(self.contact_codes_ready):
            return
        trials = self.trainer.datamodule.trials
        t0 = time.perf_counter()
        print(f"[contactkit] ndcf stage=contact: inferring {self.run.contact_codes} code(s) for each of "
              f"{len(trials)} train trials (Eq. 4.6, {self.run.contact_partial} partial points)", flush=True)
        codes = infer_trial_codes(self.model, trials, self.run.contact_codes, self.run.contact_partial)
        self.contact_codes.copy_(codes)
        self.contact_codes_ready.fill_(True)
        print(f"[contactkit] ndcf stage=contact: codes inferred in {time.perf_counter() - t0:.0f} s", flush=True)

    def training_step(self, batch, batch_idx):
        if self.run.stage == "contact":
            terms = contact_loss(self.model, batch, self.contact_codes[batch["trial"], batch["code_pick"]])
        elif self.run.stage == "pretrain":
            terms = pretrain_loss(self.model, batch["nominal_points"], batch["nominal_sdf"],
                                  batch["nominal_normals"], batch["nominal_surface"])
        else:
            phi = self.model.codes(batch["trial"])
            terms = train_loss(self.model, batch, phi)
        bs = len(batch["trial"])
        for k, v in terms.items():
            self.log(f"train/{k}", v, batch_size=bs, prog_bar=(k in ("loss", "sdf_l1", "contact_bce")), on_step=False,
                     on_epoch=True)
        return terms["loss"]

    def configure_optimizers(self):
        if self.run.stage == "pretrain":
            # A fixed number of epochs: cosine decay to lr/100 settles O's surface to a fraction of a mm.
            opt = torch.optim.Adam(self.model.object.parameters(), lr=self.lr)
            epochs = int(getattr(self.trainer, "max_epochs", 0) or 0) if self._trainer is not None else 0
            if epochs <= 0 or epochs > 10_000:
                return opt
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs, eta_min=self.lr / 100)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}
        if self.run.stage == "contact":
            return torch.optim.Adam(self.model.contact.parameters(), lr=self.run.contact_lr or self.lr)
        nets = [p for n, p in self.model.named_parameters() if p.requires_grad and not n.startswith("codes.")]
        return torch.optim.Adam([{"params": nets, "lr": self.lr},
                                 {"params": self.model.codes.parameters(), "lr": self.run.code_lr or self.lr}])


def band_labels(trial: dict, band: float) -> tuple[np.ndarray, np.ndarray]:
    """Query points within ``band`` (m) of the deformed surface and whether each lies within ``band`` of a
    contact surface point: (M, 3) float32, (M,) bool. Cached in the trial dict."""
    key = ("_band", float(band))
    if key not in trial:
        from scipy.spatial import cKDTree

        near = np.abs(trial["query_sdf"]) < band
        pts = np.asarray(trial["query_points"][near], np.float32)
        contact = np.asarray(trial["surface_points"])[np.asarray(trial["surface_contact"], bool)]
        if len(contact) and len(pts):
            dist, _ = cKDTree(contact).query(pts, distance_upper_bound=band)
            lab = np.isfinite(dist)
        else:
            lab = np.zeros(len(pts), bool)
        trial[key] = (pts, lab)
    return trial[key]


def infer_trial_codes(model: NdcfModel, trials: list[dict], per_trial: int = 1, n_partial: int = 1024,
                      batch: int = 32) -> torch.Tensor:
    """Codes (len(trials), per_trial, L) inferred by Eq. 4.6 from each trial's partial cloud (all cameras).

    Code k of a trial is what evaluation (:func:`predict`) infers for it with seed ``trial + k * 100003``
    (k = 0: evaluation's own seed, the trial's index): the same resample of its cloud and the same
    initial code; batched over trials.
    """
    out = torch.zeros(len(trials), per_trial, model.cfg.latent_dim)
    jobs = [(i, k) for k in range(per_trial) for i in range(len(trials))]
    done, last = 0, time.perf_counter()
    for s in range(0, len(jobs), batch):
        chunk = jobs[s:s + batch]
        seeds = [int(trials[i]["trial"]) + k * 100003 for i, k in chunk]
        partial = torch.as_tensor(np.stack([partial_cloud(trials[i], n_partial, rng=sd)
                                            for (i, _), sd in zip(chunk, seeds)]))
        wrench = torch.as_tensor(np.stack([np.asarray(trials[i]["wrench"], np.float32) for i, _ in chunk]))
        init = torch.cat([torch.randn(1, model.cfg.latent_dim, generator=torch.Generator().manual_seed(sd))
                          for sd in seeds]) * model.cfg.code_init_std
        phi = infer_latent(model, partial, wrench, init=init)
        for (i, k), code in zip(chunk, phi):
            out[i, k] = code
        done += len(chunk)
        if time.perf_counter() - last > 30 or done == len(jobs):
            print(f"[contactkit] ndcf stage=contact: {done}/{len(jobs)} codes", flush=True)
            last = time.perf_counter()
    return out


def contact_loss(model: NdcfModel, batch: Mapping[str, torch.Tensor], phi: torch.Tensor) -> dict[str, torch.Tensor]:
    """stage=contact: γ·BCE of T at ``points`` (B, N, 3) against ``contact`` (B, N) + ζ·H_T's outputs².

    phi: the trials' inferred codes (B, L).
    """
    code = torch.cat([phi, model.encode_wrench(batch["wrench"])], dim=-1)
    x = model.normalise(batch["points"])
    with torch.no_grad():  # the geometry T may read is frozen here
        feats = model.contact_features(x, code=code, wrench=batch["wrench"])
    logit, hT = model.contact(feats, model.contact_code(code))
    bce = F.binary_cross_entropy_with_logits(logit.squeeze(-1), batch["contact"].float())
    hyper = hT.pow(2).mean()
    return {"loss": model.cfg.gamma * bce + model.cfg.zeta * hyper, "contact_bce": bce.detach(),
            "hyper": hyper.detach()}


def build(cfg: Mapping[str, Any], data) -> NdcfModule:
    """The LightningModule of a training config on ``data``, the fit's dataset handle."""
    from contactkit.checkpoint import load_checkpoint

    section = dict(cfg["model"])
    run = NdcfRunConfig.from_model_section(section)
    n_trials = len(trial_keys(data.manifest, "train"))
    if n_trials == 0:
        raise ContactkitError(f"data={data.path}: the train split has no trials")
    pretrained = None
    if run.stage == "train":
        from contactkit.train.fit import default_run_dir

        path = Path(run.pretrained).expanduser() if run.pretrained else default_run_dir(cfg, "pretrain") / "checkpoint.pt"
        if not path.is_file():
            raise ContactkitError(f"stage=train needs the O of a stage=pretrain run: {path} does not exist "
                                  "(run stage=pretrain first, or set model.pretrained=CHECKPOINT)")
        ck = load_checkpoint(path)
        if ck["family"] != FAMILY:
            raise ContactkitError(f"model.pretrained={path} is a {ck['family']!r} checkpoint, not ndcf")
        pretrained = ck["state_dict"]
    lr = float((cfg.get("optim") or {}).get("lr", 1e-4))
    if run.stage == "contact":
        mcfg, state = _trained_model_config(cfg, run, n_trials)
        return NdcfModule(mcfg, run, n_trials, lr=lr, pretrained_state=state)
    mcfg = model_config_from(section)
    if section.get("normalize_wrench"):
        # E's input standardised per channel with the dataset's statistics (kept in the model config).
        w = dict(data.stats.get("fields", data.stats)).get("wrench") or {}
        if "mean" not in w or "std" not in w:
            raise ContactkitError(f"model.normalize_wrench: data={data.path} has no wrench statistics in stats.json")
        mcfg = dataclasses.replace(mcfg, wrench_mean=tuple(float(x) for x in w["mean"]),
                                   wrench_std=tuple(max(float(x), 1e-6) for x in w["std"]))
    return NdcfModule(mcfg, run, n_trials, lr=lr, pretrained_state=pretrained)


def _trained_model_config(cfg: Mapping[str, Any], run: NdcfRunConfig,
                          n_trials: int) -> tuple[NdcfConfig, Mapping[str, torch.Tensor]]:
    """stage=contact: the model config and weights of the stage=train checkpoint it starts from."""
    from contactkit.checkpoint import load_checkpoint
    from contactkit.train.fit import default_run_dir

    path = Path(run.trained).expanduser() if run.trained else default_run_dir(cfg, "train") / "checkpoint.pt"
    if not path.is_file():
        raise ContactkitError(f"stage=contact needs a stage=train model: {path} does not exist "
                              "(run stage=train first, or set model.trained=CHECKPOINT)")
    ck = load_checkpoint(path)
    mc = dict(ck.get("model_config") or {})
    if ck["family"] != FAMILY or mc.get("stage") != "train":
        raise ContactkitError(f"model.trained={path} is not an ndcf stage=train checkpoint "
                              f"(family {ck['family']!r}, stage {mc.get('stage')!r})")
    mcfg, trained_on = _checkpoint_model_config(mc)
    if mcfg.contact_cloud:
        raise ContactkitError(f"model.trained={path}: stage=contact does not train a T that reads the partial "
                              "cloud (model.contact_cloud=true); its T already trains on the observation")
    if trained_on != n_trials:
        raise ContactkitError(f"model.trained={path} was trained on {trained_on} train trials; "
                              f"data={cfg['data']} has {n_trials}: stage=contact needs the same dataset")
    return mcfg, ck["state_dict"]


def _checkpoint_model_config(model_cfg: Mapping[str, Any]) -> tuple[NdcfConfig, int]:
    """A checkpoint's ``model_config`` as the NdcfConfig and the number of trial codes it holds."""
    cfg = dict(model_cfg)
    n_trials = int(cfg.pop("n_trials", 0))
    cfg.pop("stage", None)
    return NdcfConfig.from_mapping(cfg), n_trials


def load_model(model_cfg: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor],
               stats: Mapping[str, Any]) -> NdcfModel:
    mcfg, n_trials = _checkpoint_model_config(model_cfg)
    model = NdcfModel(mcfg, n_trials=n_trials)
    model.load_state_dict(dict(state_dict))
    return model.eval()


def make_datamodule(cfg: Mapping[str, Any], module: NdcfModule, data):
    fields = {"pretrain": ["nominal_points", "nominal_sdf", "nominal_normals", "nominal_surface"],
              "train": ["query_points", "query_sdf", "surface_points", "surface_normals", "surface_contact",
                        "nominal_points", "nominal_surface", "wrench",
                        *(["partial_points"] if module.model.cfg.contact_cloud else [])],
              "contact": ["query_points", "query_sdf", "surface_points", "surface_contact", "partial_points",
                          "partial_camera", "wrench"]}[module.run.stage]
    return NdcfDataModule(data, batch_size=int(cfg.get("batch_size", 8)), make_batch=module.make_batch,
                          seed=int(cfg.get("seed", 0)), fields=fields)


# --------------------------------------------------------------------------- inference


@dataclasses.dataclass(frozen=True)
class InferenceConfig:
    """The inference protocol of evaluation and the benchmark (4.5.3; defaults: the thesis's)."""

    n_partial: int = 1024
    """Partial points the code is inferred from (all 8 cameras, resampled)."""
    steps: int | None = None
    """Latent optimisation steps (default: the model's infer_steps, 100)."""
    eta: float | None = None
    """η of Eq. 4.6, the latent regulariser (default: the model's eta, 1e-3)."""
    lr: float | None = None
    """Adam learning rate of Eq. 4.6 (default: the model's infer_lr, 2e-3 as the thesis text; the authors'
    code defaults to 3e-2: issue 33, H4)."""
    restarts: int = 1
    """Codes inferred from this many random starts at once; the one with the lowest Eq. 4.6 objective is
    kept (1: a single start, as the thesis)."""
    cameras: tuple[int, ...] = ()
    """The virtual cameras the partial cloud is drawn from (empty: all 8; the authors test on 3: H6)."""
    resolution: int = 64
    """Marching-cubes grid (64³-equivalent, coarse to fine)."""
    coarse: int = 4
    """Coarse-to-fine factor of the meshing grid (1: dense)."""
    patch_samples: int = 20_000
    """Surface samples the contact patch is drawn from (Eq. 4.2)."""
    pad: float = 0.006
    """Margin (m) of the meshing box around the nominal sponge's box."""
    eps: float | None = None
    """ε of the contact patch (Eq. 4.2; default: the model's contact_threshold, 0.2)."""
    select_eps: tuple[float, ...] = ()
    """Candidates for ε: when given, evaluation picks the one with the lowest mean patch Chamfer on the
    ``val`` split first (4.5.3 selects its inference settings on validation presses), then uses it."""
    select_eta: tuple[float, ...] = ()
    """Candidates for η, searched on the same split as a grid with ``select_steps`` and ``select_eps``
    (4.4.2: "a small validation set to select the choice of η, ε and the number of gradient descent
    iterations"); empty: ``eta`` alone."""
    select_steps: tuple[int, ...] = ()
    """Candidates for the number of latent steps (with ``select_eta``); empty: ``steps`` alone."""
    select_split: str = "val"
    """The split the settings are selected on."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None) -> "InferenceConfig":
        out = _from_mapping(cls, cfg, what="inference", ignore_unknown=True,
                            convert={"select_eps": _tuple_of(float), "select_eta": _tuple_of(float),
                                     "select_steps": _tuple_of(int), "cameras": _tuple_of(int)})
        if out.restarts < 1:
            raise ContactkitError(f"inference: restarts must be >= 1, got {out.restarts}")
        if out.lr is not None and not out.lr > 0:
            raise ContactkitError(f"inference: lr must be > 0, got {out.lr}")
        return out


def _tuple_of(kind: type) -> Any:
    return lambda v: tuple(kind(e) for e in v or ())


def mesh_box(model: NdcfModel, pad: float) -> tuple[np.ndarray, np.ndarray]:
    """Meshing bounds (m, E): the sponge's nominal box (centre ± 0.023 m) padded."""
    c = np.asarray(model.cfg.center, np.float64)
    half = 0.023 + pad
    return c - half, c + half


def infer_code(model: NdcfModel, partial: torch.Tensor, wrench: torch.Tensor, icfg: InferenceConfig,
               generator: torch.Generator | None = None) -> torch.Tensor:
    """Eq. 4.6 for one trial (partial (1, P, 3), wrench (1, 6)) with ``icfg``'s steps, η and lr: the code (1, L).
    With ``restarts`` R > 1 the R starts are optimised as one batch and the code of the lowest objective
    (mean |SDF| over the points + η‖φ‖²) is kept; R = 1 is exactly one start."""
    R = icfg.restarts
    phi = infer_latent(model, partial.expand(R, -1, -1), wrench.expand(R, -1), steps=icfg.steps, eta=icfg.eta,
                       lr=icfg.lr, generator=generator)
    if R == 1:
        return phi
    eta = model.cfg.eta if icfg.eta is None else icfg.eta
    with torch.no_grad():
        objective = model.sdf(partial.expand(R, -1, -1), phi, wrench.expand(R, -1)).abs().mean(1) \
            + eta * phi.pow(2).sum(-1)
    return phi[int(torch.argmin(objective))][None]


def trial_inputs(trial: Mapping[str, Any], icfg: InferenceConfig, rng: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """The partial cloud (1, n_partial, 3) of ``icfg``'s cameras (drawn with seed ``rng``) and the wrench (1, 6)
    a trial's code is inferred from."""
    partial = torch.as_tensor(partial_cloud(trial, icfg.n_partial, cameras=icfg.cameras or None, rng=rng))[None]
    return partial, torch.as_tensor(np.asarray(trial["wrench"], np.float32))[None]


def predict(model: NdcfModel, trial: Mapping[str, Any], icfg: InferenceConfig | None = None,
            rng: int = 0, code: torch.Tensor | None = None) -> dict[str, Any]:
    """One held-out trial: code by Eq. 4.6 from the partial cloud and wrench, mesh, contact patch.

    ``code`` (L,): mesh and patch at this code instead of the inferred one (the diagnosis of issue 33, H1).
    Returns ``mesh`` (vertices (V,3) m, faces (F,3)), ``patch`` (M,3) m, ``phi``,
    ``infer_s`` (latent optimisation) and ``mesh_s`` (marching cubes + patch
    sampling), all in E.
    """
    icfg = icfg or InferenceConfig()
    partial, wrench = trial_inputs(trial, icfg, rng)
    t0 = time.perf_counter()
    if code is None:
        phi = infer_code(model, partial, wrench, icfg, generator=torch.Generator().manual_seed(rng))
    else:
        phi = torch.as_tensor(code, dtype=torch.float32).reshape(1, -1)
    t1 = time.perf_counter()
    lo, hi = mesh_box(model, icfg.pad)
    verts, faces = extract_mesh(model, phi[0], wrench[0], lo, hi, resolution=icfg.resolution, coarse=icfg.coarse)
    with torch.no_grad():  # T reads the same partial cloud the code was inferred from
        cloud_code = model.encode_cloud(partial)[0] if model.cfg.contact_cloud else None
    patch, prob, samples = contact_patch(model, phi[0], wrench[0], verts, faces, n_samples=icfg.patch_samples,
                                         eps=icfg.eps, rng=rng, return_samples=True, cloud_code=cloud_code)
    t2 = time.perf_counter()
    return {"mesh": (verts, faces) if len(faces) else None, "patch": patch, "phi": phi[0].numpy(),
            "surface_samples": samples, "surface_prob": prob, "infer_s": t1 - t0, "mesh_s": t2 - t1}


def evaluate(model, data_dir: Path, out_dir: Path, opts: Mapping[str, Any]) -> dict:
    from contactkit.train.ndcf_eval import evaluate_family, patch_chamfer

    ckpt = opts.get("checkpoint") or {}
    if (ckpt.get("model_config") or {}).get("stage") == "pretrain":
        return evaluate_nominal(model, data_dir, opts.get("split", "test"))
    ecfg = {**dict((ckpt.get("config") or {}).get("eval") or {}), **dict(opts.get("eval_overrides") or {})}
    icfg = InferenceConfig.from_mapping(ecfg)
    torch.set_grad_enabled(True)  # inference optimises the code
    picks = {k: ecfg[k] for k in ("limit", "all_rotations", "patch_voxel_truth") if k in ecfg}
    selection = None
    # Evaluating the split ε is selected on: the selection's predictions are the evaluation's
    # (same trials, same seeds; only the patch threshold differs), so they are not computed twice.
    reuse: dict[str, dict] | None = {} if opts.get("split", "test") == icfg.select_split else None
    if icfg.select_eps or icfg.select_eta or icfg.select_steps:
        selection = select_eps(model, data_dir, icfg, limit=ecfg.get("limit"), predictions=reuse)
        icfg = dataclasses.replace(icfg, eps=selection["eps"], eta=selection["eta"], steps=selection["steps"])
    at_default: list[float] = []  # with a selected ε, the patch Chamfer at the model's own ε too (transparency)

    def _predict(m, t):
        out = (reuse or {}).pop(t["__key__"], None)
        if out is not None:
            out = {**out, "patch": out["surface_samples"][out["surface_prob"] > icfg.eps]}
        else:
            out = predict(m, t, icfg, rng=int(t["trial"]))
        if selection is not None:
            cd = patch_chamfer(out["surface_samples"][out["surface_prob"] > m.cfg.contact_threshold], t,
                               rng=len(at_default))
            if cd is not None:
                at_default.append(cd)
        return out

    metrics = evaluate_family(_predict, model, data_dir, out_dir,
                              {**dict(opts), **picks, "inference": dataclasses.asdict(icfg)}, label="NDCF")
    if selection is not None:
        selection[f"test_patch_cd_mm2_at_{model.cfg.contact_threshold}"] = (
            float(np.mean(at_default)) if at_default else None)
        metrics["eps_selection"] = selection
    return metrics


def select_eps(model: NdcfModel, data_dir: Path, icfg: InferenceConfig, limit: int | None = None,
               predictions: dict[str, dict] | None = None) -> dict:
    """The inference settings with the lowest mean contact-patch Chamfer on the val presses (4.4.2).

    A grid: every η of ``icfg.select_eta`` (or ``icfg.eta``) × every step count of ``icfg.select_steps``
    (or ``icfg.steps``), each inferring and meshing every press once, × every ε of ``icfg.select_eps``
    (or ``icfg.eps``), which only re-thresholds the patch. predictions: when given, each press's
    :func:`predict` output at the chosen η and steps is stored in it by trial key.
    """
    import itertools

    from contactkit.train.ndcf_data import load_split
    from contactkit.train.ndcf_eval import patch_chamfer

    trials = [t for t in load_split(data_dir, icfg.select_split) if int(t.get("rotation", 0)) == 0][: limit or None]
    if not trials:
        raise ContactkitError(f"data={data_dir}: selecting inference settings (eval.select_eps, select_eta, "
                              f"select_steps) needs presses in split {icfg.select_split!r}; it is empty")
    etas = icfg.select_eta or (model.cfg.eta if icfg.eta is None else icfg.eta,)
    steps_ = icfg.select_steps or (model.cfg.infer_steps if icfg.steps is None else icfg.steps,)
    epss = icfg.select_eps or (model.cfg.contact_threshold if icfg.eps is None else icfg.eps,)
    grid: list[dict] = []
    kept_score, kept = float("inf"), {}  # the predictions of the best η and steps so far, and its score
    for eta, steps in itertools.product(etas, steps_):
        run = dataclasses.replace(icfg, eta=float(eta), steps=int(steps))
        scores: dict[float, list[float]] = {e: [] for e in epss}
        preds = {}
        for i, t in enumerate(trials):
            pred = predict(model, t, run, rng=int(t["trial"]))
            if predictions is not None:
                preds[t["__key__"]] = pred
            for e in epss:
                cd = patch_chamfer(pred["surface_samples"][pred["surface_prob"] > e], t, rng=i)
                if cd is not None:
                    scores[e].append(cd)
        # A candidate that leaves presses without a patch is judged on the presses it covers, as the
        # metric is; one that covers none cannot win.
        for e, v in scores.items():
            grid.append({"eta": float(eta), "steps": int(steps), "eps": float(e),
                         "val_patch_cd_mm2": float(np.mean(v)) if v else float("inf"),
                         "without_patch": len(trials) - len(v)})
        score = min(g["val_patch_cd_mm2"] for g in grid[-len(epss):])
        if score < kept_score:  # strictly: ties keep the first, as the min over the grid below does
            kept_score, kept = score, preds
        if len(etas) * len(steps_) > 1:
            print(f"[contactkit] eval NDCF: eta {eta:g}, {steps} steps: mean val patch CD by eps: "
                  + ", ".join(f"{g['eps']}: {g['val_patch_cd_mm2']:.2f}" for g in grid[-len(epss):]), flush=True)
    best = min(grid, key=lambda g: g["val_patch_cd_mm2"])
    if predictions is not None:
        predictions.update(kept)
    at = [g for g in grid if g["eta"] == best["eta"] and g["steps"] == best["steps"]]
    by_eps = ", ".join(f"{g['eps']}: {g['val_patch_cd_mm2']:.2f}" for g in at)
    print(f"[contactkit] eval NDCF: inference settings selected on {len(trials)} {icfg.select_split} presses: "
          f"eps {best['eps']}, eta {best['eta']:g}, {best['steps']} steps (mean patch CD by eps there: {by_eps})",
          flush=True)
    return {"eps": best["eps"], "eta": best["eta"], "steps": best["steps"], "val_presses": len(trials),
            "val_patch_cd_mm2": {str(g["eps"]): g["val_patch_cd_mm2"] for g in at},
            "val_without_patch": {str(g["eps"]): g["without_patch"] for g in at},
            **({"grid": grid} if len(etas) * len(steps_) > 1 else {})}


def evaluate_nominal(model: NdcfModel, data_dir: Path, split: str) -> dict:
    """A pretrain checkpoint: O's error on the nominal samples of one trial of the split (mm)."""
    from contactkit.train.ndcf_data import load_split

    trials = load_split(data_dir, split, ["nominal_points", "nominal_sdf", "nominal_surface"], limit=1)
    if not trials:
        raise ContactkitError(f"data={data_dir}: split {split} has no trials")
    t = trials[0]
    with torch.no_grad():
        pred = model.nominal_sdf(torch.as_tensor(t["nominal_points"])).numpy()
    err = np.abs(pred - t["nominal_sdf"]) * 1e3
    return {"stage": "pretrain", "nominal_sdf_mae_mm": float(err.mean()),
            "nominal_surface_mae_mm": float(err[t["nominal_surface"]].mean())}


TRAIN_FAMILY = register_family(Family(name=FAMILY, version=VERSION, build=build, evaluate=evaluate,
                                      load_model=load_model, make_datamodule=make_datamodule, monitor="last",
                                      doc="Neural Deforming Contact Fields (thesis ch. IV): implicit deformed "
                                          "geometry and contact patch from a partial cloud and the wrench."))
