"""The runner: the one place that owns execution of pipeline stages.

A job is an ordered list of stages. A stage is a *map* (one unit per episode)
or a *reduce* (a single unit, ``_all``, over every episode that the stage it
follows committed). The runner

* computes each unit's key (sha256 of stage name + version, the stage config
  and the keys or file hashes of its inputs) and skips units whose commit
  record carries the same key and whose outputs exist;
* runs the rest on an executor: ``local`` (a process pool, or inline with
  ``workers=0``) or ``ray`` (one Ray task per unit) — stages never know which;
* commits each unit atomically: the stage writes under ``.contactkit/tmp``,
  the runner renames the result into place, then writes the commit record
  (also by rename). A run killed at any moment leaves no half output and no
  second copy (see docs/data-layout.md, "Run state");
* quarantines a unit whose input is bad (:class:`contactkit.errors.EpisodeError`)
  or whose stage crashed, with a one-line reason, and goes on with the others.
  Bad input stays bad: a later run keeps such a unit quarantined without running
  it again while its key is unchanged (``retry_quarantined=true`` runs it
  anyway); a crash, or an EpisodeError raised with ``retry=True`` or from an
  OSError or MemoryError, is tried again;
* shows progress: a bar on a terminal, plain log lines otherwise.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import logging
import os
import shutil
import sys
import time
import traceback
import uuid
from pathlib import Path
from typing import Any, Iterable

from contactkit.errors import ContactkitError, EpisodeError

log = logging.getLogger("contactkit.pipeline")

STATE_DIR = ".contactkit"
REDUCE_UNIT = "_all"


# --------------------------------------------------------------------------- units


@dataclasses.dataclass(frozen=True)
class Unit:
    """One piece of work: an episode for a map stage, ``_all`` for a reduce.

    ``inputs`` names what the unit depends on (file sha256s or upstream commit
    keys); together with the stage config it defines the unit's key.
    """

    id: str
    inputs: tuple[tuple[str, str], ...] = ()
    payload: Any = None


@dataclasses.dataclass
class RunContext:
    """What every stage sees: the output root, the raw root and the job config."""

    out: Path
    raw: Path | None
    config: dict

    @property
    def state(self) -> Path:
        return self.out / STATE_DIR

    def commit_path(self, stage: str, unit: str) -> Path:
        return self.state / "commits" / stage / f"{unit}.json"

    def error_path(self, stage: str, unit: str) -> Path:
        return self.state / "errors" / stage / f"{unit}.json"

    def committed_units(self, stage: str) -> dict[str, dict]:
        """Commit records of ``stage`` whose outputs still exist, by unit id."""
        folder = self.state / "commits" / stage
        records: dict[str, dict] = {}
        if not folder.is_dir():
            return records
        for path in sorted(folder.glob("*.json")):
            try:
                rec = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if all((self.out / o).exists() for o in rec.get("outputs", [])):
                records[rec["unit"]] = rec
        return records


class Stage:
    """Base class of pipeline stages.

    Subclasses set ``name``, ``version`` and ``kind`` and implement
    :meth:`units`, :meth:`dest` and :meth:`execute`. Instances are pickled to
    worker processes and Ray tasks, so keep them plain (config dicts only).
    """

    name: str = ""
    version: str = "1"
    kind: str = "map"  # "map" | "reduce"

    def __init__(self, config: dict | None = None):
        self.config = dict(config or {})

    # -- called in the driver
    def units(self, ctx: RunContext) -> list[Unit]:
        raise NotImplementedError

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        """Final location of the unit's output (a file or directory under ``ctx.out``)."""
        raise NotImplementedError

    # -- called in a worker
    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        """Write the unit's output at ``tmp`` (which does not exist yet) and return a summary."""
        raise NotImplementedError

    def describe(self) -> str:
        return f"{self.name} ({self.kind})"


def unit_key(stage: Stage, unit: Unit) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"stage": stage.name, "version": stage.version,
                         "config": stage.config, "unit": unit.id,
                         "inputs": list(unit.inputs)},
                        sort_keys=True, default=str).encode())
    return h.hexdigest()


def sha256_file(path: Path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


# --------------------------------------------------------------------------- commit protocol


def _atomic_write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True, default=str))
    os.replace(tmp, path)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


def is_committed(ctx: RunContext, stage: Stage, unit: Unit, key: str) -> bool:
    path = ctx.commit_path(stage.name, unit.id)
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return rec.get("key") == key and all((ctx.out / o).exists() for o in rec.get("outputs", []))


def _may_pass(exc: BaseException) -> bool:
    """Whether running the unit again could succeed with the same key: a crash of the stage's code, an
    EpisodeError raised with ``retry=True``, or one raised from an OSError or MemoryError (a read error on a
    worker, a full disk) may; bad input does not."""
    if not isinstance(exc, EpisodeError):
        return True
    return bool(getattr(exc, "retry", False)) or isinstance(exc.__cause__, (OSError, MemoryError))


def kept_quarantined(ctx: RunContext, stage: Stage, unit: Unit, key: str) -> bool:
    """True when the unit's last attempt failed on bad input with this same key: running it again
    would fail the same way, so it stays quarantined (``retry_quarantined`` in the job config runs it)."""
    if ctx.config.get("retry_quarantined"):
        return False
    try:
        rec = json.loads(ctx.error_path(stage.name, unit.id).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return rec.get("key") == key and rec.get("retry") is False


def run_unit(stage: Stage, ctx: RunContext, unit: Unit, key: str) -> dict:
    """Run one unit and commit it; never raises for bad input (returns a failure record).

    This is the function executors ship to workers.
    """
    t0 = time.perf_counter()
    dest = stage.dest(ctx, unit)
    rel = str(dest.relative_to(ctx.out))
    tmp_root = ctx.state / "tmp"
    tmp_root.mkdir(parents=True, exist_ok=True)
    tmp = tmp_root / f"{stage.name}-{unit.id}-{uuid.uuid4().hex[:12]}{dest.suffix}"
    err_path = ctx.error_path(stage.name, unit.id)
    try:
        info = stage.execute(ctx, unit, tmp) or {}
        if not tmp.exists():
            raise ContactkitError(f"stage {stage.name} wrote no output for {unit.id}")
        # A stale output without a matching record (a run killed between the
        # rename and the record, or an older key) is replaced, never kept twice.
        commit = ctx.commit_path(stage.name, unit.id)
        if commit.exists():
            commit.unlink()
        # The failure record goes before the output arrives: a run killed between the two renames must not
        # leave an uncommitted output beside a record that keeps the unit quarantined.
        if err_path.exists():
            err_path.unlink()
        dest.parent.mkdir(parents=True, exist_ok=True)
        if dest.exists() or dest.is_symlink():
            trash = tmp_root / f"trash-{uuid.uuid4().hex}"
            os.rename(dest, trash)
            _remove(trash)
        os.rename(tmp, dest)
        _atomic_write_json(commit, {"stage": stage.name, "version": stage.version,
                                    "unit": unit.id, "key": key, "outputs": [rel],
                                    "inputs": dict(unit.inputs), "info": info})
        return {"unit": unit.id, "ok": True, "info": info,
                "seconds": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001 - quarantine, then go on
        _remove(tmp)
        # An older output of this unit no longer reflects its inputs: retract it.
        stale = ctx.commit_path(stage.name, unit.id)
        if stale.exists():
            stale.unlink()
            _remove(dest)
        if isinstance(exc, EpisodeError):
            reason = str(exc)
        else:
            reason = f"{type(exc).__name__} in stage {stage.name}: {exc}".replace("\n", " ")
        reason = " ".join(reason.split())[:500]
        record = {"episode": unit.id, "stage": stage.name, "reason": reason,
                  "error": type(exc).__name__, "key": key, "retry": _may_pass(exc)}
        if not isinstance(exc, EpisodeError):
            record["traceback"] = traceback.format_exc(limit=8)
        _atomic_write_json(err_path, record)
        return {"unit": unit.id, "ok": False, "reason": reason,
                "seconds": time.perf_counter() - t0}


# --------------------------------------------------------------------------- executors


class LocalExecutor:
    """A process pool (``workers >= 1``) or inline execution (``workers == 0``)."""

    name = "local"

    def __init__(self, workers: int | None = None):
        self.workers = workers

    def map(self, stage: Stage, ctx: RunContext, todo: list[tuple[Unit, str]]) -> Iterable[dict]:
        workers = self.workers
        if workers is None:
            workers = min(os.cpu_count() or 1, len(todo))
        if workers <= 1 or len(todo) <= 1 or stage.kind == "reduce":
            for unit, key in todo:
                yield run_unit(stage, ctx, unit, key)
            return
        import concurrent.futures as cf
        import multiprocessing as mp

        # fork: workers inherit the imported modules, so start-up is cheap; the
        # runner itself holds no threads or GPU state that forking would break.
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork")) as pool:
            futures = [pool.submit(run_unit, stage, ctx, unit, key) for unit, key in todo]
            for fut in cf.as_completed(futures):
                yield fut.result()

    def close(self) -> None:
        pass


class RayExecutor:
    """One Ray task per unit on the cluster at ``address`` (``auto``, ``HOST:PORT``,
    or ``local`` to start an embedded one). The output directory must be on a
    filesystem every node sees (see docs/ray.md)."""

    name = "ray"

    def __init__(self, address: str = "auto", num_cpus_per_task: float = 1, max_retries: int = 2):
        from contactkit.errors import require

        self.ray = require("ray", "distributed")
        self.address = address
        self.num_cpus_per_task = num_cpus_per_task
        self.max_retries = max_retries
        self._started = False
        if not self.ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            # "local" must start an embedded Ray: with no address, ray.init joins
            # whatever cluster was started last on this machine.
            kwargs["address"] = "local" if address in (None, "", "local") else address
            try:
                self.ray.init(**kwargs)
            except ConnectionError as exc:
                raise ContactkitError(
                    f"cannot reach a Ray cluster at ray.address={address}: {exc} "
                    "(start one with 'ray start --head' or pass ray.address=local)") from exc
            self._started = True
        self._remote = self.ray.remote(run_unit)

    def map(self, stage: Stage, ctx: RunContext, todo: list[tuple[Unit, str]]) -> Iterable[dict]:
        ray = self.ray
        # Units are idempotent under the commit protocol, so retrying a task
        # whose worker died is safe.
        opts = self._remote.options(num_cpus=self.num_cpus_per_task, max_retries=self.max_retries)
        pending = [opts.remote(stage, ctx, unit, key) for unit, key in todo]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)

    def close(self) -> None:
        if self._started:
            self.ray.shutdown()


def make_executor(config: dict):
    name = config.get("executor", "local")
    if name == "local":
        return LocalExecutor(config.get("workers"))
    if name == "ray":
        rcfg = config.get("ray") or {}
        return RayExecutor(address=str(rcfg.get("address", "auto")),
                           num_cpus_per_task=rcfg.get("num_cpus_per_task", 1),
                           max_retries=rcfg.get("max_retries", 2))
    raise ContactkitError(f"unknown executor={name!r}: use executor=local or executor=ray")


# --------------------------------------------------------------------------- progress


class Progress:
    """Episodes done / total, rate and ETA: a tqdm bar on a terminal, log lines otherwise."""

    def __init__(self, stage: str, total: int, skipped: int, stream=None):
        self.stage, self.total, self.done, self.failed = stage, total, 0, 0
        self.t0 = time.perf_counter()
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = 0.0
        self.bar = None
        if skipped:
            self._line(f"{stage}: {skipped} already committed, skipped")
        if self.tty and total:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, desc=stage, unit="ep", file=self.stream)
            except ImportError:
                self.bar = None

    def _line(self, text: str) -> None:
        print(f"[contactkit] {text}", file=self.stream, flush=True)

    def update(self, ok: bool) -> None:
        self.done += 1
        self.failed += 0 if ok else 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(failed=self.failed)
            return
        now = time.perf_counter()
        if now - self._last >= 5.0 or self.done == self.total:
            self._last = now
            el = now - self.t0
            rate = self.done / el if el > 0 else 0.0
            eta = (self.total - self.done) / rate if rate > 0 else float("nan")
            self._line(f"{self.stage}: {self.done}/{self.total} episodes, "
                       f"{rate:.2f}/s, ETA {eta:.0f}s, {self.failed} failed")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------- the job


@dataclasses.dataclass
class StageReport:
    stage: str
    total: int
    skipped: int
    succeeded: int
    failed: int
    """Units quarantined after this run: new failures plus ``kept``."""
    seconds: float
    kept: int = 0
    """Units left quarantined without running again (bad input, same key as the failed attempt)."""


@dataclasses.dataclass
class JobReport:
    stages: list[StageReport]
    errors: list[dict]
    out: Path
    strict: bool = False

    @property
    def any_success(self) -> bool:
        return any(s.succeeded + s.skipped > 0 for s in self.stages)

    @property
    def any_failure(self) -> bool:
        return bool(self.errors)

    def exit_code(self, strict: bool) -> int:
        if not self.any_success:
            return 1
        if strict and self.any_failure:
            return 1
        return 0


class _Lock:
    """One run per output directory at a time (flock on ``.contactkit/lock``)."""

    def __init__(self, state: Path):
        state.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(state / "lock", os.O_RDWR | os.O_CREAT, 0o644)

    def __enter__(self):
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise ContactkitError("another pipeline run holds this output directory") from exc
        return self

    def __exit__(self, *exc):
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)


def rebuild_errors(ctx: RunContext, stage_order: list[str]) -> list[dict]:
    """Rewrite ``errors.jsonl`` from the per-unit error records (no duplicates)."""
    records = []
    order = {s: i for i, s in enumerate(stage_order)}
    root = ctx.state / "errors"
    if root.is_dir():
        for path in root.glob("*/*.json"):
            try:
                records.append(json.loads(path.read_text()))
            except (OSError, json.JSONDecodeError):
                continue
    records.sort(key=lambda r: (order.get(r["stage"], 99), r["episode"]))
    tmp = ctx.out / f".errors.jsonl.{uuid.uuid4().hex}.tmp"
    with open(tmp, "w") as f:
        for r in records:
            # A record from before ``retry`` existed has no key either: the next run tries it again.
            line = {**{k: r[k] for k in ("episode", "stage", "reason", "error")}, "retry": r.get("retry", True)}
            f.write(json.dumps(line) + "\n")
    os.replace(tmp, ctx.out / "errors.jsonl")
    return records


def run_job(stages: list[Stage], ctx: RunContext, executor=None, stream=None) -> JobReport:
    """Run ``stages`` in order on ``executor`` (built from ``ctx.config`` if None)."""
    ctx.out.mkdir(parents=True, exist_ok=True)
    reports: list[StageReport] = []
    with _Lock(ctx.state):
        # Anything left in tmp/ belongs to a run that died: it is garbage.
        _remove(ctx.state / "tmp")
        own_executor = executor is None
        executor = executor or make_executor(ctx.config)
        try:
            plan: dict[str, list[str]] = {}
            _atomic_write_json(ctx.state / "job.json", {
                "job": ctx.config.get("job"), "stages": [s.name for s in stages],
                "config": ctx.config})
            for stage in stages:
                t0 = time.perf_counter()
                units = stage.units(ctx)
                plan[stage.name] = [u.id for u in units]
                _atomic_write_json(ctx.state / "plan" / f"{stage.name}.json", plan[stage.name])
                todo, skipped, kept = [], 0, 0
                for u in units:
                    key = unit_key(stage, u)
                    if is_committed(ctx, stage, u, key):
                        skipped += 1
                        err = ctx.error_path(stage.name, u.id)
                        if err.exists():
                            err.unlink()
                    elif kept_quarantined(ctx, stage, u, key):
                        kept += 1
                    else:
                        todo.append((u, key))
                if kept:
                    log.info("%s: %d unit(s) stay quarantined from an earlier run (same input; "
                             "retry_quarantined=true runs them again)", stage.name, kept)
                # Units of this stage that are no longer planned (an episode removed
                # from raw/) keep neither an error record nor a stale claim.
                planned = set(plan[stage.name])
                err_dir = ctx.state / "errors" / stage.name
                if err_dir.is_dir():
                    for p in err_dir.glob("*.json"):
                        if p.stem not in planned:
                            p.unlink()
                progress = Progress(stage.name, len(todo), skipped, stream)
                ok = failed = 0
                for result in executor.map(stage, ctx, todo):
                    ok += result["ok"]
                    failed += not result["ok"]
                    if not result["ok"]:
                        log.warning("%s: %s quarantined: %s", stage.name, result["unit"], result["reason"])
                    progress.update(result["ok"])
                progress.close()
                reports.append(StageReport(stage.name, len(units), skipped, ok, failed + kept,
                                           time.perf_counter() - t0, kept))
        finally:
            if own_executor:
                executor.close()
        errors = rebuild_errors(ctx, [s.name for s in stages])
    return JobReport(reports, errors, ctx.out)


def job_status(out: Path) -> list[dict]:
    """Done / failed / pending per stage of the last job run on ``out``."""
    ctx = RunContext(out=Path(out), raw=None, config={})
    job_file = ctx.state / "job.json"
    if not job_file.exists():
        raise ContactkitError(f"{out}: no pipeline run found (no {STATE_DIR}/job.json)")
    job = json.loads(job_file.read_text())
    rows = []
    for name in job["stages"]:
        plan_file = ctx.state / "plan" / f"{name}.json"
        planned = json.loads(plan_file.read_text()) if plan_file.exists() else []
        done = set(ctx.committed_units(name))
        failed = {p.stem for p in (ctx.state / "errors" / name).glob("*.json")} \
            if (ctx.state / "errors" / name).is_dir() else set()
        failed -= done
        pending = [u for u in planned if u not in done and u not in failed]
        rows.append({"stage": name, "done": len(done & set(planned)) if planned else len(done),
                     "failed": len(failed), "pending": len(pending)})
    return rows
