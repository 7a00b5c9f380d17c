"""Run directories that never overwrite each other, and what ``resume=`` may read.

Layout (``docs/training.md``)::

    runs/<family>/<preset>/                 the preset's base (experiment_name, else the model variant;
                                            ``_<stage>`` for families trained in stages)
        2026-12-21_11-52-03/                one fit (``_<n>`` added when two start in the same second)
        2026-12-21_12-10-44/
        latest -> 2026-12-21_12-10-44       the newest fit, updated atomically
        multirun/2026-12-21_13-00-00/<n>/   one run per job of a ``-m`` sweep, sweep.json beside them

``run_dir=DIR`` names the directory instead (resuming into it, or a script's fixed place).
"""

from __future__ import annotations

import os
import pickle
import time
from pathlib import Path
from typing import Any

from contactkit.errors import ContactkitError

STAMP = "%Y-%m-%d_%H-%M-%S"
LATEST = "latest"


def run_base(cfg: dict, stage: str | None = None) -> Path:
    """``runs/<family>/<experiment_name or variant>``, with ``_<stage>`` for families trained in stages."""
    fam = cfg["model"]["family"]
    exp = str(cfg.get("experiment_name") or cfg["model"].get("variant") or "default")
    stage = stage or cfg["model"].get("stage")
    return Path("runs") / fam / (f"{exp}_{stage}" if stage else exp)


def latest_run(base: Path) -> Path:
    """The newest run under ``base`` (its ``latest`` link); ``base`` itself for a run made before run
    directories were unique (``base/checkpoint.pt``)."""
    link = Path(base) / LATEST
    return link.resolve() if link.exists() else Path(base)


def claim_run_dir(base: Path) -> Path:
    """Create a new, empty ``base/<date>_<time>[_<n>]`` and point ``base/latest`` at it."""
    base = Path(base)
    base.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime(STAMP)
    for n in range(1000):
        path = base / (stamp if n == 0 else f"{stamp}_{n}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        tmp = base / f".{LATEST}.{os.getpid()}"
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(path.name)
        os.replace(tmp, base / LATEST)
        return path
    raise ContactkitError(f"{base}: more than 1000 runs started in one second")


def resume_setting(cfg: dict) -> Any:
    """``resume=``, or Lightning's name for it, ``ckpt_path=``; both given and different is an error."""
    resume, ckpt_path = cfg.get("resume"), cfg.get("ckpt_path")
    if resume not in (None, "") and ckpt_path not in (None, "") and str(resume) != str(ckpt_path):
        raise ContactkitError(f"resume={resume} and ckpt_path={ckpt_path}: give one (ckpt_path is resume's alias)")
    return resume if resume not in (None, "") else ckpt_path


def resolve_run(cfg: dict) -> tuple[Path, str | None, bool]:
    """``(run_dir, resume checkpoint or None, whether run_dir is to be claimed new)``, checked before
    anything is read or written.

    With ``run_dir=`` that directory; else a resumed fit continues the run it resumes (``resume=last``:
    the preset's ``latest`` run; ``resume=PATH``: the run holding PATH, under the preset's base) and a
    fresh fit gets a new directory (:func:`claim_run_dir`).
    """
    value = resume_setting(cfg)
    if cfg.get("run_dir"):
        run_dir = Path(cfg["run_dir"]).expanduser()
        return run_dir, resume_checkpoint(value, run_dir), False
    base = run_base(cfg)
    if value in (None, ""):
        return base, None, True
    if str(value) == "last":
        if not (base / LATEST).exists():
            raise ContactkitError(f"resume=last: {base} has no earlier run ({base / LATEST} is missing); "
                                  "pass run_dir= of the run to resume")
        run_dir = latest_run(base)
    else:
        path = Path(str(value)).expanduser().resolve()
        run_dir = path.parent.parent if path.parent.name in ("lightning", "snapshots") else path.parent
        if "://" not in str(value) and not run_dir.is_relative_to(base.resolve()):
            raise ContactkitError(f"resume={value}: not a run of this preset (under {base}); pass run_dir= "
                                  "of the run it belongs to")
    return run_dir, resume_checkpoint(value, run_dir), False


def resume_checkpoint(value: Any, run_dir: Path) -> str | None:
    """The Lightning checkpoint a fit resumes from: None, or a regular file under ``run_dir``.

    ``resume`` is ``last`` (``run_dir/lightning/last.ckpt``) or a path inside the run directory. A URL or
    a file elsewhere is refused: Lightning would fetch a URL itself, and a checkpoint from elsewhere is
    not ours to trust. The file is read here with ``weights_only=True`` (no pickled code runs), and
    Lightning reads it the same way.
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
    import torch

    try:  # read once here, so a refused file is a one-line error rather than Lightning's traceback
        torch.load(real, map_location="cpu", weights_only=True, mmap=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as exc:
        reason = " ".join(str(exc).split())[:200]
        raise ContactkitError(f"resume={text}: not a checkpoint that loads without running code "
                              f"(weights_only): {reason}") from exc
    return str(real)


def appending_csv_logger(run_dir: Path):
    """Lightning's CSVLogger into ``run_dir/csv``, keeping the rows of earlier fits of the same run.

    Lightning's writer deletes an existing ``metrics.csv`` when it starts; a resumed fit appends to it
    instead (the columns are the union of both fits').
    """
    from lightning.fabric.loggers.logger import rank_zero_experiment
    from lightning.pytorch.loggers import CSVLogger
    from lightning.pytorch.loggers.csv_logs import ExperimentWriter

    class _AppendingWriter(ExperimentWriter):
        def _check_log_dir_exists(self) -> None:
            import csv

            if self._fs.isfile(self.metrics_file_path):
                with self._fs.open(self.metrics_file_path, "r", newline="") as f:
                    header = next(csv.reader(f), [])
                self.metrics_keys = sorted(set(header))

    class _AppendingCSVLogger(CSVLogger):
        @property
        @rank_zero_experiment
        def experiment(self):
            if self._experiment is None:
                self._fs.makedirs(self.root_dir, exist_ok=True)
                self._experiment = _AppendingWriter(log_dir=self.log_dir)
            return self._experiment

    return _AppendingCSVLogger(save_dir=str(run_dir), name="csv", version="")
