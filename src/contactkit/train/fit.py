"""``contactkit train fit`` and ``contactkit train eval``: thin Hydra entry
points over plain :func:`fit` and :func:`evaluate` functions that tests call.

Run directory (``run_dir``, default ``runs/<family>/<experiment>``)::

    checkpoint.pt        the contactkit checkpoint (contactkit.train.checkpoint)
    config.yaml          the resolved config
    csv/                 CSV logs (always)
    wandb/               Weights & Biases run (offline unless WANDB_API_KEY is set)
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
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from contactkit.errors import ContactkitError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def compose(config_name: str, overrides: list[str] | None = None) -> dict:
    """Resolve a Hydra config from ``configs/`` into a plain dict."""
    from hydra import compose as hcompose
    from hydra import initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3", job_name=config_name):
            cfg = hcompose(config_name=config_name, overrides=list(overrides or []))
        return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    except MissingMandatoryValue as exc:
        key = getattr(exc, "full_key", None) or "a value"
        raise ContactkitError(f"{key}=… is required") from exc
    except (HydraException, OmegaConfBaseException) as exc:
        raise ContactkitError(f"bad override: {str(exc).splitlines()[0]}") from exc


def read_dataset(data_dir: Path) -> tuple[dict, dict, str]:
    """(manifest, stats, manifest hash) of a shard dataset directory."""
    from contactkit.datasets.shards import manifest_hash, read_manifest
    from contactkit.datasets.stats import load_stats

    data_dir = Path(data_dir)
    return read_manifest(data_dir), load_stats(data_dir), manifest_hash(data_dir)


def _loggers(cfg: dict, run_dir: Path):
    from lightning.pytorch.loggers import CSVLogger

    loggers = [CSVLogger(save_dir=str(run_dir), name="csv", version="")]
    lcfg = cfg.get("logger") or {}
    if lcfg.get("wandb", True):
        try:
            from lightning.pytorch.loggers import WandbLogger

            # Offline unless a key is configured: runs sync later with `wandb sync`.
            mode = lcfg.get("wandb_mode") or ("online" if os.environ.get("WANDB_API_KEY") else "offline")
            loggers.append(WandbLogger(project=lcfg.get("project", "contactkit"),
                                       save_dir=str(run_dir), offline=(mode == "offline"),
                                       name=cfg.get("experiment_name") or None))
        except ImportError:
            pass
    return loggers


def default_run_dir(cfg: dict, stage: str | None = None) -> Path:
    """``runs/<family>/<experiment_name or variant>``, with ``_<stage>`` for families trained in stages."""
    fam = cfg["model"]["family"]
    exp = str(cfg.get("experiment_name") or cfg["model"].get("variant") or "default")
    stage = stage or cfg["model"].get("stage")
    return Path("runs") / fam / (f"{exp}_{stage}" if stage else exp)


def resume_checkpoint(value: Any, run_dir: Path) -> str | None:
    """The Lightning checkpoint a fit resumes from: None, or a regular file under ``run_dir``.

    ``resume`` is ``last`` (``run_dir/lightning/last.ckpt``) or a path inside the run directory. A URL or
    a file elsewhere is refused: Lightning would fetch a URL itself, and a checkpoint from elsewhere is
    not ours to trust. The file is then read with ``weights_only=True`` (no pickled code runs).
    """
    if value is None or value == "":
        return None
    text = str(value)
    run_dir = Path(run_dir)
    if "://" in text or text.startswith(("http:", "https:")):
        raise ContactkitError(f"resume={text}: only a local checkpoint under run_dir (or resume=last) is "
                              "accepted, never a URL; download and check it yourself")
    if text == "last":
        path = run_dir / "lightning" / "last.ckpt"
        if not path.exists() and not path.is_symlink():
            raise ContactkitError(f"resume=last: {path} does not exist; pass run_dir= of the run to resume")
    else:
        path = Path(text).expanduser()
    real, root = path.resolve(), run_dir.resolve()
    if not real.is_relative_to(root):
        raise ContactkitError(f"resume={text}: not under run_dir={run_dir}; resume only a checkpoint of this "
                              "run (resume=last, or pass the run's run_dir=)")
    if not real.is_file():
        raise ContactkitError(f"resume={text}: no such checkpoint file")
    import pickle

    import torch

    try:  # read once here, so a refused file is a one-line error rather than Lightning's traceback
        torch.load(real, map_location="cpu", weights_only=True, mmap=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as exc:
        reason = " ".join(str(exc).split())[:200]
        raise ContactkitError(f"resume={text}: not a checkpoint that loads without running code "
                              f"(weights_only): {reason}") from exc
    return str(real)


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


def flush_denormals() -> None:
    """Flush denormal floats to zero in this process (CPU).

    Softplus(β=100) layers (NDCF) and sigmoids give gradients and activations of
    1e-40 and less; x86 matrix multiplies on such denormal numbers run about 100x
    slower (an NDCF pretraining step: 1.6 s instead of 0.17 s on one core), while
    flushing them changes no value above 1.2e-38. Training and evaluation call it.
    """
    import torch

    torch.set_flush_denormal(True)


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

    Returns ``{"run_dir", "checkpoint", "metrics"}``; writes the run directory
    described in the module docstring (only rank 0 writes in DDP).
    """
    flush_denormals()
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from omegaconf import OmegaConf

    from contactkit.train.checkpoint import save_checkpoint
    from contactkit.train.datamodule import ShardDataModule
    from contactkit.train.registry import get_family

    family = get_family(cfg["model"]["family"])
    run_dir = Path(cfg.get("run_dir") or default_run_dir(cfg))
    resume = resume_checkpoint(cfg.get("resume"), run_dir)  # before the data is read or anything written
    data_dir = Path(cfg["data"]).expanduser()
    manifest, stats, mhash = read_dataset(data_dir)
    if manifest.get("kind") != family.kind:
        raise ContactkitError(f"model={family.name} trains on dataset kind {family.kind!r}, "
                              f"but data={data_dir} holds {manifest.get('kind')!r}")
    ema_decay = _ema_decay(cfg)  # checked before anything is written
    cache = _cache_samples(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    L.seed_everything(int(cfg.get("seed", 0)), workers=True, verbose=False)

    module = family.build(cfg, stats)
    if family.make_datamodule is not None:
        dm = family.make_datamodule(cfg, module)
    else:
        dm = ShardDataModule(str(data_dir), batch_size=int(cfg.get("batch_size", 32)),
                             num_workers=int(cfg.get("num_workers", 0)),
                             seed=int(cfg.get("seed", 0)), cache=cache)
    tcfg = dict(cfg.get("trainer") or {})
    tcfg.pop("name", None)
    # Select on validation loss; a dataset without a val split falls back to train loss.
    has_val = manifest.get("splits", {}).get("val", {}).get("samples", 0) > 0
    # A family that validates nothing (monitor "last", e.g. auto-decoded codes of train trials only)
    # keeps its last weights: a "best train loss" would favour a short final epoch cut by max_time.
    monitor = family.monitor or ("val/loss" if has_val else "train/loss")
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
    trainer = L.Trainer(default_root_dir=str(run_dir), logger=_loggers(cfg, run_dir),
                        callbacks=callbacks, enable_model_summary=False, **tcfg)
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
            result["metrics"] = evaluate(ckpt, data_dir, split=split)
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


def evaluate(ckpt_path: Path, data_dir: Path, split: str = "test", out_dir: Path | None = None,
             eval_overrides: dict | None = None) -> dict:
    """Evaluate a checkpoint on one split; writes ``eval/metrics.json`` and plots.

    ``eval_overrides``: family evaluation settings over the checkpoint config's ``eval`` section
    (``contactkit train eval … eval.KEY=VALUE``).
    """
    flush_denormals()
    from contactkit.train.checkpoint import load_model
    from contactkit.train.registry import get_family

    ckpt_path = Path(ckpt_path)
    model, ckpt = load_model(ckpt_path)
    manifest, _, mhash = read_dataset(Path(data_dir))
    if manifest.get("kind") != ckpt["data"]["kind"]:
        raise ContactkitError(f"checkpoint trained on kind {ckpt['data']['kind']!r}, data holds {manifest.get('kind')!r}")
    if split not in manifest.get("splits", {}):
        raise ContactkitError(f"data={data_dir} has no split {split!r}; splits: {', '.join(manifest.get('splits', {}))}")
    out_dir = Path(out_dir) if out_dir else ckpt_path.parent / "eval"
    out_dir.mkdir(parents=True, exist_ok=True)
    family = get_family(ckpt["family"])
    metrics = family.evaluate(model, Path(data_dir), out_dir, {"split": split, "checkpoint": ckpt,
                                                              "eval_overrides": dict(eval_overrides or {})})
    metrics = {"family": ckpt["family"], "split": split, "checkpoint": str(ckpt_path),
               "data_manifest_hash": mhash,
               "trained_on_manifest_hash": ckpt["data"]["manifest_hash"], **metrics}
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True))
    return metrics


# --------------------------------------------------------------------------- CLI


def fit_main(overrides: list[str]) -> int:
    cfg = compose("train", overrides)
    res = fit(cfg)
    if res["checkpoint"]:
        print(f"checkpoint: {res['checkpoint']}")
        if res["metrics"]:
            print(f"metrics: {Path(res['checkpoint']).parent / 'eval' / 'metrics.json'}")
    return 0


def eval_main(overrides: list[str]) -> int:
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.from_dotlist(list(overrides)))
    if "ckpt" not in cfg or "data" not in cfg:
        raise ContactkitError("usage: contactkit train eval ckpt=FILE data=DIR [split=test] [out=DIR] "
                              "[eval.KEY=VALUE …]")
    metrics = evaluate(Path(cfg["ckpt"]), Path(cfg["data"]), split=cfg.get("split", "test"),
                       out_dir=cfg.get("out"), eval_overrides=cfg.get("eval"))
    print(json.dumps({k: v for k, v in metrics.items() if not isinstance(v, (dict, list))}, indent=1))
    return 0
