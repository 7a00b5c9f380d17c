"""``contactkit train fit`` and ``contactkit train eval``: thin Hydra entry
points over plain :func:`fit` and :func:`evaluate` functions that tests call.

Run directory (``run_dir``; by default a new ``runs/<family>/<preset>/<date>_<time>`` per fit with a
``latest`` link beside it, see :mod:`contactkit.train.runs`)::

    checkpoint.pt        the contactkit checkpoint (contactkit.checkpoint)
    config.yaml          the resolved config
    csv/                 CSV logs (always; a resumed fit appends to metrics.csv), hparams.yaml
    wandb/               Weights & Biases run (WANDB_MODE, else online when wandb has credentials)
    lightning/           Lightning checkpoints for resuming (resume=last or resume=PATH under run_dir)
    eval/metrics.json    written by eval (and by fit with eval_after_fit=true)
    eval/*.png           plots
    snapshots/           weights every ``snapshot_minutes`` of training (optional; all kept)
    selected/            written by ``contactkit train select`` (contactkit.train.select)
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from contactkit.config import flat_keys, group_overrides, hydra_compose
from contactkit.errors import ContactkitError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


GROUPS = ("model", "trainer", "logger", "experiment")  # config groups of train.yaml


def config_presets(groups: tuple[str, ...] = GROUPS) -> dict[str, list[tuple[str, str]]]:
    """``{group: [(preset, its first comment line)]}`` from ``configs/<group>/*.yaml``."""
    out = {}
    for group in groups:
        rows = []
        for path in sorted((CONFIG_DIR / group).glob("*.yaml")):
            first = next((ln.lstrip("# ").strip() for ln in path.read_text().splitlines()
                          if ln.startswith("#") and not ln.lstrip("# ").startswith("@package")), "")
            # the first sentence ("thesis ch. III" and "Eq. 3.2" do not end one)
            first = re.split(r"(?<!\bch)(?<!\bEq)(?<!\bFig)(?<!\be\.g)(?<!\bi\.e)\. ", first)[0].rstrip(".")
            rows.append((path.stem, first))
        out[group] = rows
    return out


def _check_group_choices(overrides: list[str], groups: tuple[str, ...]) -> None:
    """``group=preset`` names a preset that exists (Hydra drops an unknown optional ``experiment=``)."""
    import difflib

    for ov in overrides:
        key, sep, value = ov.partition("=")
        key = key.lstrip("+~")
        if not sep or key not in groups or value in ("", "null"):
            continue
        names = [name for name, _ in config_presets((key,))[key]]
        if value not in names:
            near = difflib.get_close_matches(value, names, n=1)
            hint = f" (did you mean {key}={near[0]}?)" if near else ""
            raise ContactkitError(f"{key}={value}: no such preset{hint}; {key} presets: {', '.join(names)} "
                                  f"(contactkit train presets lists them)")


def _check_override_types(overrides: list[str], base: dict, cfg: dict) -> None:
    """A value override of a number or a bool gives a number or a bool (Hydra passes ``abc`` through)."""
    before, after = flat_keys(base), flat_keys(cfg)
    for ov in overrides:
        key, sep, value = ov.partition("=")
        if not sep or key.startswith(("+", "~")) or key not in before or key not in after:
            continue
        old, new = before[key], after[key]
        if old is None or new is None:
            continue
        want = bool if isinstance(old, bool) else (int, float) if isinstance(old, (int, float)) else None
        if want is not None and (not isinstance(new, want) or (want is not bool and isinstance(new, bool))):
            kind = "true | false" if want is bool else "a number"
            raise ContactkitError(f"{key}={value}: expected {kind} (the default is {old!r})")


def compose(config_name: str, overrides: list[str] | None = None, *, hydra: bool = False,
            groups: tuple[str, ...] | None = None) -> dict:
    """Resolve a Hydra config from ``configs/`` into a plain dict (:func:`contactkit.config.hydra_compose`).

    Unknown presets (``experiment=cd_tiny``) are errors naming the presets; an override of a missing key
    keeps Hydra's message and names the nearest key; a number or bool given a word is a one-line error.
    ``hydra=True`` keeps Hydra's own ``hydra:`` section (``--cfg hydra``).
    """
    overrides = [str(o) for o in (overrides or [])]
    _check_group_choices(overrides, GROUPS if groups is None else groups)
    cfg = hydra_compose(CONFIG_DIR, config_name, overrides, hydra=hydra)
    try:  # the config before the value overrides, for their types
        base = hydra_compose(CONFIG_DIR, config_name, group_overrides(CONFIG_DIR, overrides), resolve=False)
    except ContactkitError:
        return cfg
    _check_override_types(overrides, base, cfg)
    return cfg


def wandb_credentials(env: Mapping[str, str] | None = None) -> bool:
    """Whether wandb would find credentials: ``WANDB_API_KEY``, an identity token file, or the netrc entry
    that ``wandb login`` writes for ``WANDB_BASE_URL``'s host (default api.wandb.ai)."""
    import netrc
    from urllib.parse import urlparse

    env = os.environ if env is None else env
    if env.get("WANDB_API_KEY") or env.get("WANDB_IDENTITY_TOKEN_FILE"):
        return True
    host = urlparse(env.get("WANDB_BASE_URL") or "https://api.wandb.ai").hostname or "api.wandb.ai"
    home = Path(env.get("HOME") or Path.home())
    for path in [env.get("NETRC"), home / ".netrc", home / "_netrc"]:
        if path and Path(path).is_file():
            try:
                if netrc.netrc(str(path)).authenticators(host):
                    return True
            except (netrc.NetrcParseError, OSError):
                continue
    return False


def wandb_mode(lcfg: Mapping[str, Any], env: Mapping[str, str] | None = None) -> str:
    """The W&B mode of a run: ``logger.wandb_mode`` if set, else wandb's own ``WANDB_MODE``, else online
    when wandb has credentials (:func:`wandb_credentials`) and offline otherwise (sync later with
    ``wandb sync``)."""
    env = os.environ if env is None else env
    if lcfg.get("wandb_mode"):
        return str(lcfg["wandb_mode"])
    if env.get("WANDB_MODE"):
        return str(env["WANDB_MODE"])
    return "online" if wandb_credentials(env) else "offline"


def _loggers(cfg: dict, run_dir: Path):
    from contactkit.train.runs import appending_csv_logger

    loggers = [appending_csv_logger(run_dir)]
    lcfg = cfg.get("logger") or {}
    if lcfg.get("wandb", True):
        try:
            from lightning.pytorch.loggers import WandbLogger

            mode = wandb_mode(lcfg)
            if mode != "disabled":
                loggers.append(WandbLogger(project=lcfg.get("project", "contactkit"),
                                           save_dir=str(run_dir), offline=(mode == "offline"),
                                           name=cfg.get("experiment_name") or None))
        except ImportError:
            pass
    return loggers


def default_run_dir(cfg: dict, stage: str | None = None) -> Path:
    """The newest run of a preset (``runs/<family>/<preset>/latest``; see :mod:`contactkit.train.runs`)."""
    from contactkit.train.runs import latest_run, run_base

    return latest_run(run_base(cfg, stage))


def _hparams(cfg: dict, run_dir: Path) -> dict:
    """The resolved config as hyperparameters, with the run directory."""
    return {**cfg, "run_dir": str(run_dir)}


def _check_accelerator(cfg: dict, tcfg: dict) -> None:
    """The trainer preset's accelerator, refused in one line when this machine has none of it."""
    acc = str(tcfg.get("accelerator", "auto"))
    if acc in ("gpu", "cuda"):
        import torch

        if not torch.cuda.is_available():
            name = (cfg.get("trainer") or {}).get("name") or acc
            raise ContactkitError(f"trainer={name} needs a CUDA GPU and this machine has none "
                                  "(torch.cuda.is_available() is False); use trainer=cpu")


def _ema_decay(cfg: dict) -> float | None:
    """``optim.ema_decay`` as a float in (0, 1), or None when off."""
    ema = (cfg.get("optim") or {}).get("ema_decay")
    if ema is None:
        return None
    try:
        decay = float(ema)
    except (TypeError, ValueError):
        decay = float("nan")
    if not 0.0 < decay < 1.0:
        raise ContactkitError(f"optim.ema_decay: {ema!r} is not a number in (0, 1)")
    return decay


def _cache_samples(cfg: dict) -> bool:
    """``cache_samples`` as a bool; it needs ``num_workers=0`` (workers would drop it every epoch)."""
    cache = cfg.get("cache_samples", False)
    if not isinstance(cache, bool):
        raise ContactkitError(f"cache_samples: {cache!r} is not true | false")
    if cache and int(cfg.get("num_workers", 0)) > 0:
        raise ContactkitError("cache_samples=true needs num_workers=0: DataLoader workers restart each epoch "
                              "and would drop the cache")
    return cache


@contextlib.contextmanager
def denormals_flushed() -> Iterator[None]:
    """Flush denormal floats to zero (CPU) inside the block, and stop when it ends.

    Softplus(β=100) layers (NDCF) and sigmoids give gradients and activations of
    1e-40 and less; x86 matrix multiplies on such denormal numbers run about 100x
    slower (an NDCF pretraining step: 1.6 s instead of 0.17 s on one core), while
    flushing them changes no value above 1.2e-38. Training and evaluation run in it.

    The flag is the thread's floating-point state, which threads started meanwhile inherit; left on
    after a fit it broke other code of the same process (scipy's cKDTree segfaulted on collinear
    points), so it is switched off again, even when the block raises.
    """
    import torch

    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


@functools.cache
def _libc():
    import ctypes

    return ctypes.CDLL(None)


@contextlib.contextmanager
def keep_fatal_signal_handlers() -> Iterator[None]:
    """Put back the C-level handlers of faulthandler's signals once the block is done.

    Lightning's teardown restores every signal's handler as Python records it. For SIGSEGV and the other
    fatal signals Python records SIG_DFL even when :mod:`faulthandler` has installed its own handler, so
    after ``trainer.fit`` a crash of the process would print no traceback. The handlers are saved as the C
    library's ``struct sigaction``, an opaque buffer here, and put back unchanged. Only where faulthandler
    is on, on Linux and macOS.
    """
    import faulthandler
    import signal

    if not faulthandler.is_enabled() or not sys.platform.startswith(("linux", "darwin")):
        yield
        return
    import ctypes

    libc = _libc()
    saved = {}
    for signum in (signal.SIGSEGV, signal.SIGFPE, signal.SIGABRT, signal.SIGBUS, signal.SIGILL):
        buf = ctypes.create_string_buffer(512)  # larger than any libc's struct sigaction
        if libc.sigaction(int(signum), None, buf) == 0:
            saved[int(signum)] = buf
    try:
        yield
    finally:
        for signum, buf in saved.items():
            libc.sigaction(signum, buf, None)


def fit(cfg: dict) -> dict[str, Any]:
    """Train the family ``cfg['model']['family']`` on ``cfg['data']``.

    The dataset is opened once (:func:`contactkit.datasets.handle.open_dataset`); the family's ``build``
    and ``make_datamodule``, the data module and the evaluation after the fit get that handle.
    Returns ``{"run_dir", "checkpoint", "metrics"}``; writes the run directory
    described in the module docstring (only rank 0 writes in DDP).
    """
    with denormals_flushed():
        return _fit(cfg)


def _fit(cfg: dict) -> dict[str, Any]:
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from omegaconf import OmegaConf

    from contactkit.checkpoint import save_checkpoint
    from contactkit.datasets.handle import open_dataset
    from contactkit.train.datamodule import ShardDataModule
    from contactkit.train.registry import get_family

    from contactkit.train.runs import claim_run_dir, resolve_run

    family = get_family(cfg["model"]["family"])
    run_dir, resume, claim = resolve_run(cfg)  # before the data is read or anything written
    tcfg = dict(cfg.get("trainer") or {})
    tcfg.pop("name", None)
    _check_accelerator(cfg, tcfg)
    data = open_dataset(cfg["data"])
    data_dir, manifest, stats, mhash = data.path, data.manifest, data.stats, data.manifest_hash
    if manifest.get("kind") != family.kind:
        from contactkit.catalog import job_hint_for_kind

        raise ContactkitError(f"model={family.name} trains on dataset kind {family.kind!r}, "
                              f"but data={data_dir} holds {manifest.get('kind')!r}; "
                              f"{job_hint_for_kind(family.kind)}")
    ema_decay = _ema_decay(cfg)  # checked before anything is written
    cache = _cache_samples(cfg)
    run_dir = claim_run_dir(run_dir) if claim else run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    print(f"[contactkit] run directory: {run_dir}" + (f" (resuming {resume})" if resume else ""))
    L.seed_everything(int(cfg.get("seed", 0)), workers=True, verbose=False)

    module = family.build(cfg, data)
    if family.make_datamodule is not None:
        dm = family.make_datamodule(cfg, module, data)
    else:
        dm = ShardDataModule(data, batch_size=int(cfg.get("batch_size", 32)),
                             num_workers=int(cfg.get("num_workers", 0)),
                             seed=int(cfg.get("seed", 0)), cache=cache)
    # Select on validation loss; a dataset without a val split falls back to train loss.
    has_val = manifest.get("splits", {}).get("val", {}).get("samples", 0) > 0
    # A family that validates nothing (monitor "last", e.g. auto-decoded codes of train trials only)
    # keeps its last weights: a "best train loss" would favour a short final epoch cut by max_time.
    monitor = family.monitor or ("val/loss" if has_val else "train/loss")
    if not has_val and monitor == "train/loss":
        print(f"[contactkit] warning: data={data_dir} has an empty val split: the best checkpoint is chosen "
              "on train loss (give the job more episodes or a larger samples.split val fraction)")
    if monitor == "last":
        ckpt_cb = ModelCheckpoint(dirpath=str(run_dir / "lightning"), monitor=None, save_last=True,
                                  save_top_k=0)
    else:
        ckpt_cb = ModelCheckpoint(dirpath=str(run_dir / "lightning"), monitor=monitor,
                                  mode="min", save_last=True, save_top_k=1,
                                  filename="best-{epoch}")
    callbacks = [ckpt_cb]
    if cfg.get("snapshot_minutes"):
        # Weights every N minutes of training, all kept (run_dir/snapshots/), for selecting a
        # training length on a validation metric the family computes outside the loop (ndcf).
        from datetime import timedelta

        callbacks.append(_snapshot_checkpoint(dirpath=str(run_dir / "snapshots"), monitor=None, save_top_k=-1,
                                              train_time_interval=timedelta(minutes=float(cfg["snapshot_minutes"])),
                                              filename="snap-{epoch}-{step}", save_weights_only=True))
    if ema_decay is not None:
        # An exponential moving average of the weights: Lightning validates it, the checkpoints hold it
        # (so the selection above picks among averaged weights) and it replaces the weights at the end.
        # use_buffers=False: our families' buffers are constants (normalisation stats, tool geometry), which
        # averaging would only round; no family has running statistics (batch norm) to average.
        from lightning.pytorch.callbacks import EMAWeightAveraging

        callbacks.append(EMAWeightAveraging(decay=ema_decay, use_buffers=False))
    if tcfg.get("enable_progress_bar", True) and not sys.stdout.isatty():
        from contactkit.train.progress import LineProgress

        callbacks.append(LineProgress())  # a log file gets one line per interval, not a carriage-return flood
    loggers = _loggers(cfg, run_dir)
    trainer = L.Trainer(default_root_dir=str(run_dir), logger=loggers,
                        callbacks=callbacks, enable_model_summary=False, **tcfg)
    for lg in loggers:  # the resolved config as every logger's hyperparameters (W&B's config, hparams.yaml)
        lg.log_hyperparams(_hparams(cfg, run_dir))
    t0 = time.perf_counter()
    with keep_fatal_signal_handlers():
        trainer.fit(module, datamodule=dm, ckpt_path=resume, weights_only=True)
    seconds = time.perf_counter() - t0

    result: dict[str, Any] = {"run_dir": str(run_dir), "checkpoint": None, "metrics": None}
    if not trainer.is_global_zero:
        return result
    # Keep the best validation weights, not merely the last epoch's (monitor "last": the last ones).
    best = ckpt_cb.best_model_path if monitor != "last" else None
    if best and Path(best).is_file():
        import torch

        state = torch.load(best, map_location="cpu", weights_only=True)["state_dict"]
        module.load_state_dict(state)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
    ckpt = save_checkpoint(
        run_dir / "checkpoint.pt", family=family.name, family_version=family.version,
        state_dict=module.model.state_dict(), model_config=module.model_config_dict(),
        config=cfg, data={"kind": manifest["kind"], "manifest_hash": mhash, "dir": str(data_dir)},
        stats=stats,
        train={"epochs": int(trainer.current_epoch), "steps": int(trainer.global_step),
               "seconds": seconds, "train_seconds_total": _train_seconds_total(trainer, seconds),
               "best_val": (float(ckpt_cb.best_model_score)
                            if monitor != "last" and ckpt_cb.best_model_score is not None else None)})
    result["checkpoint"] = str(ckpt)
    split = cfg.get("eval_split", "test")
    if cfg.get("eval_after_fit", True):
        if manifest.get("splits", {}).get(split, {}).get("samples", 0) > 0:
            result["metrics"] = evaluate(ckpt, data, split=split)
        else:
            print(f"[contactkit] no eval after fit: split {split!r} is empty (eval_split=… picks another)")
    return result


def _snapshot_checkpoint(**kwargs):
    """A ModelCheckpoint (``kwargs``) that also writes ``snap-….json`` beside each snapshot: the step it was
    taken at and the training seconds until then (``train_seconds_total``, counted as the run's checkpoint
    counts them). ``contactkit train select`` reports that as the snapshot's training time; a share of the
    run's steps is not that when a stage works before its first step (stage=contact infers its codes first)."""
    from lightning.pytorch.callbacks import ModelCheckpoint

    class Snapshots(ModelCheckpoint):
        def on_train_start(self, trainer, pl_module) -> None:
            super().on_train_start(trainer, pl_module)
            self._clock0 = time.perf_counter()

        def _save_checkpoint(self, trainer, filepath: str) -> None:
            super()._save_checkpoint(trainer, filepath)
            if trainer.is_global_zero:
                own = time.perf_counter() - getattr(self, "_clock0", time.perf_counter())
                Path(filepath).with_suffix(".json").write_text(json.dumps(
                    {"step": int(trainer.global_step), "epoch": int(trainer.current_epoch),
                     "train_seconds_total": _train_seconds_total(trainer, own)}))

    return Snapshots(**kwargs)


def _train_seconds_total(trainer, seconds: float) -> float:
    """Training-loop seconds over every run of a resumed fit (Lightning's Timer keeps them with
    ``max_time``); this process's fit time otherwise."""
    from lightning.pytorch.callbacks import Timer

    for cb in trainer.callbacks:
        if isinstance(cb, Timer):
            return float(cb.time_elapsed("train"))
    return float(seconds)


def evaluate(ckpt_path: Path, data_dir, split: str = "test", out_dir: Path | None = None,
             eval_overrides: dict | None = None) -> dict:
    """Evaluate a checkpoint on one split; writes ``eval/metrics.json`` and plots.

    ``data_dir``: a dataset directory or a :class:`~contactkit.datasets.handle.DatasetHandle` (a fit passes
    the one it trained from; the family's evaluation reads its shards through it).

    ``eval_overrides``: family evaluation settings over the checkpoint config's ``eval`` section
    (``contactkit train eval … eval.KEY=VALUE``).
    """
    with denormals_flushed():
        return _evaluate(ckpt_path, data_dir, split, out_dir, eval_overrides)


def _evaluate(ckpt_path: Path, data_dir, split: str, out_dir: Path | None, eval_overrides: dict | None) -> dict:
    from contactkit.train.checkpoint import load_model
    from contactkit.train.registry import get_family

    ckpt_path = Path(ckpt_path)
    model, ckpt = load_model(ckpt_path)
    from contactkit.datasets.handle import open_dataset

    data = open_dataset(data_dir)
    manifest, mhash = data.manifest, data.manifest_hash
    if manifest.get("kind") != ckpt["data"]["kind"]:
        raise ContactkitError(f"checkpoint trained on kind {ckpt['data']['kind']!r}, data holds {manifest.get('kind')!r}")
    splits = manifest.get("splits", {})
    held = ", ".join(f"{n} ({s.get('samples', 0)} samples)" for n, s in splits.items() if s.get("samples", 0) > 0)
    if split not in splits:
        raise ContactkitError(f"data={data_dir} has no split {split!r}; non-empty splits: {held or 'none'}")
    if splits[split].get("samples", 0) == 0:
        raise ContactkitError(f"data={data_dir}: split {split!r} holds no samples; non-empty splits: "
                              f"{held or 'none'} (split=… picks one)")
    out_dir = Path(out_dir) if out_dir else ckpt_path.parent / "eval"
    out_dir.mkdir(parents=True, exist_ok=True)
    family = get_family(ckpt["family"])
    metrics = family.evaluate(model, data, out_dir, {"split": split, "checkpoint": ckpt,
                                                              "eval_overrides": dict(eval_overrides or {})})
    metrics = {"family": ckpt["family"], "split": split, "checkpoint": str(ckpt_path),
               "data_manifest_hash": mhash,
               "trained_on_manifest_hash": ckpt["data"]["manifest_hash"], **metrics}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics


# --------------------------------------------------------------------------- CLI


def print_config(cfg: dict, mode: str, stream=None) -> None:
    """``--cfg job|hydra|all``: the resolved config as YAML (job: without Hydra's section)."""
    from omegaconf import OmegaConf

    hydra_part = cfg.get("hydra")
    job = {k: v for k, v in cfg.items() if k != "hydra"}
    shown = {"job": job, "hydra": {"hydra": hydra_part}, "all": cfg}[mode]
    print(OmegaConf.to_yaml(OmegaConf.create(shown)), end="", file=stream or sys.stdout)


def print_presets(stream=None) -> None:
    """``contactkit train presets`` / ``train fit --info``: config groups and their presets."""
    out = stream or sys.stdout
    for group, rows in config_presets().items():
        print(f"{group}:", file=out)
        width = max((len(n) for n, _ in rows), default=0)
        for name, about in rows:
            print(f"  {name:<{width}}  {about}".rstrip(), file=out)


def fit_main(overrides: list[str], cfg_mode: str | None = None, multirun: bool = False,
             info: bool = False) -> int:
    """``contactkit train fit``: one fit, ``--cfg`` (print, run nothing), ``--info`` or a ``-m`` sweep."""
    if info:
        print_presets()
        return 0
    if multirun:
        from contactkit.train.sweep import sweep_main

        return sweep_main(overrides, cfg_mode=cfg_mode)
    cfg = compose("train", overrides, hydra=cfg_mode in ("hydra", "all"))
    if cfg_mode:
        print_config(cfg, cfg_mode)
        return 0
    res = fit(cfg)
    if res["checkpoint"]:
        print(f"checkpoint: {res['checkpoint']}")
        if res["metrics"]:
            print(f"metrics: {Path(res['checkpoint']).parent / 'eval' / 'metrics.json'}")
            print_metrics(res["metrics"])
    return 0


def print_metrics(metrics: Mapping[str, Any], stream=None, scalars: bool = True) -> None:
    """The metrics of an evaluation as a console table: its scalars (unless ``scalars=False``, where they
    were printed already), then each list of per-row records."""
    out = stream or sys.stdout
    shown = {k: v for k, v in metrics.items() if scalars and isinstance(v, (int, float)) and not isinstance(v, bool)}
    for k, v in sorted(shown.items()):
        print(f"  {k:<28} {v:.6g}" if isinstance(v, float) else f"  {k:<28} {v}", file=out)
    for key, rows in sorted(metrics.items()):
        if not (isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows)):
            continue
        cols = [c for c in rows[0] if isinstance(rows[0][c], (int, float, str)) and not isinstance(rows[0][c], bool)]
        if not cols:
            continue
        cells = [[f"{r.get(c):.4g}" if isinstance(r.get(c), float) else str(r.get(c, "")) for c in cols]
                 for r in rows]
        widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
        print(f"{key}:", file=out)
        print("  " + "  ".join(c.rjust(w) for c, w in zip(cols, widths)), file=out)
        for row in cells:
            print("  " + "  ".join(v.rjust(w) for v, w in zip(row, widths)), file=out)


def eval_main(overrides: list[str], cfg_mode: str | None = None) -> int:
    from omegaconf import OmegaConf

    try:
        cfg = OmegaConf.to_container(OmegaConf.from_dotlist(list(overrides)))
    except Exception as exc:  # noqa: BLE001 - omegaconf's grammar errors have several types
        raise ContactkitError(f"bad override: {' '.join(str(exc).split())}") from exc
    if "ckpt" not in cfg or "data" not in cfg:
        raise ContactkitError("usage: contactkit train eval ckpt=FILE data=DIR [split=test] [out=DIR] "
                              "[eval.KEY=VALUE …]")
    cfg.setdefault("split", "test")
    if cfg_mode:
        print_config(cfg, "job" if cfg_mode == "hydra" else cfg_mode)
        return 0
    metrics = evaluate(Path(cfg["ckpt"]), Path(cfg["data"]), split=cfg["split"],
                       out_dir=cfg.get("out"), eval_overrides=cfg.get("eval"))
    print(json.dumps({k: v for k, v in metrics.items() if not isinstance(v, (dict, list))}, indent=1))
    print_metrics(metrics, scalars=False)  # the scalars are in the JSON above: the per-row tables only
    return 0
