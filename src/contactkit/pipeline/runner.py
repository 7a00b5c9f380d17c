"""The runner: the one place that owns execution of pipeline stages.

A job is an ordered list of stages. A stage is a *map* (one unit per episode)
or a *reduce* (a single unit, ``_all``, over every episode that the stage it
follows committed). The runner

* computes each unit's key (sha256 of stage name + version, the stage config
  and the keys or file hashes of its inputs) and skips units whose commit
  record carries the same key and whose outputs exist;
* checks every unit id against the id contract (at most :data:`MAX_ID_LEN`
  characters of ``[A-Za-z0-9_-]``) when the stage lists its units, and
  quarantines a unit whose id breaks it without running it: every name the
  runner writes under an id (records, staging) is bounded;
* runs the rest on an executor: ``local`` (one forked child process per unit,
  at most ``workers`` at a time, each under a memory limit; inline only with
  ``workers=0``, for tests and debugging) or ``ray`` (one Ray task per unit) —
  stages never know which. A child that dies (OOM kill, segfault, abort) costs
  its unit, quarantined as ``worker died (signal N)``, never the run;
* commits each unit atomically: the stage writes under ``.contactkit/tmp``,
  the runner renames the result into place, then writes the commit record
  (also by rename). A run killed at any moment leaves no half output and no
  second copy (see docs/data-layout.md, "Run state");
* quarantines a unit whose input is bad (:class:`contactkit.errors.EpisodeError`)
  or whose stage crashed, with a one-line reason, and goes on with the others
  (a failure while recording a failure is logged, never raised).
  Bad input stays bad: a later run keeps such a unit quarantined without running
  it again while its key is unchanged (``retry_quarantined=true`` runs it
  anyway); a crash, a worker killed from outside, a MemoryError, or an
  EpisodeError raised with ``retry=True`` or from an OSError or MemoryError, is
  tried again (a worker killed by SIGSEGV, SIGABRT, SIGBUS, SIGILL or SIGFPE is
  not: the same input crashes the same way);
* shows progress: a bar on a terminal, plain log lines otherwise.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import os
import pickle
import re
import shutil
import signal
import sys
import threading
import time
import traceback
import uuid
from pathlib import Path
from typing import Any, Iterable

from contactkit import config as _config
from contactkit.errors import ContactkitError, EpisodeError

log = logging.getLogger("contactkit.pipeline")

STATE_DIR = ".contactkit"
REDUCE_UNIT = "_all"

MAX_ID_LEN = 64
"""The longest unit (episode) id, in characters of ``[A-Za-z0-9_-]`` (docs/raw-format.md). Everything written
under an id then has a bounded name: records, staging, zarr groups, shard member names (USTAR's 100 bytes hold
``<id>__<step>.<field>.npy``)."""
_ID = re.compile(r"[A-Za-z0-9_-]+")
_SHOWN_ID = 48  # characters of a bad id shown in its one-line reason


def id_problem(uid: Any) -> str | None:
    """The one-line reason ``uid`` breaks the id contract, or None when it keeps it."""
    if not isinstance(uid, str):
        return f"unit id {uid!r:.{_SHOWN_ID}} is not a string"
    shown = ascii(uid[:_SHOWN_ID])[1:-1] + ("..." if len(uid) > _SHOWN_ID else "")
    if len(uid) > MAX_ID_LEN:
        return (f"{shown}: id is {len(uid)} characters long; ids are at most {MAX_ID_LEN} characters "
                "of [A-Za-z0-9_-]")
    if not _ID.fullmatch(uid):
        return f"{shown}: ids must match [A-Za-z0-9_-]+ (at most {MAX_ID_LEN} characters)"
    return None


def record_name(uid: str) -> str:
    """The file stem of a unit's records: the id itself when it keeps the contract, else ``~`` and a hash of
    it (no valid id starts with ``~``), so a hostile id never becomes a file name."""
    if isinstance(uid, str) and id_problem(uid) is None:
        return uid
    return "~" + hashlib.sha256(str(uid).encode("utf-8", "surrogatepass")).hexdigest()[:32]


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
        return self.state / "commits" / stage / f"{record_name(unit)}.json"

    def error_path(self, stage: str, unit: str) -> Path:
        return self.state / "errors" / stage / f"{record_name(unit)}.json"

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
    #: Whether a unit missing from this run's plan is gone (an episode removed from raw/: its error
    #: record is dropped). False for a stage whose plan is a requested range (generation): another
    #: range written into the same folder stays valid, quarantined units included.
    plan_is_complete: bool = True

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


#: kept for importers (pipeline.stages): the one in contactkit.config
sha256_file = _config.sha256_file


# --------------------------------------------------------------------------- commit protocol


#: unit records, commits and plans: indent=1, sorted keys, str() for what JSON cannot encode
_atomic_write_json = _config.write_json_atomic


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _discard(path: Path) -> None:
    """Remove a stale record (whatever sits at its path); a failure is logged, never raised."""
    try:
        _remove(path)
    except OSError as exc:
        log.error("could not remove %s: %s", path, exc)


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


_WORKER_MEMORY_MB: int | None = None
"""The memory limit this process runs units under (set in a local executor's child), named in MemoryError reasons."""


def _one_line(text: str, limit: int = 500) -> str:
    return " ".join(str(text).split())[:limit]


def staging_path(ctx: RunContext, stage: Stage, unit: Unit, dest: Path, token: str) -> Path:
    """Where ``run_unit`` stages the unit's output: a bounded name (stage and id are bounded by the contract,
    the suffix is cut) that the driver can find again from ``token`` when the worker dies."""
    suffix = dest.suffix if len(dest.suffix) <= 16 else ""
    return ctx.state / "tmp" / f"{record_name(stage.name)}-{record_name(unit.id)}-{token}{suffix}"


def record_failure(ctx: RunContext, stage: Stage, unit: Unit, key: str, reason: str, error: str,
                   retry: bool, tb: str | None = None, dest: Path | None = None) -> dict:
    """Quarantine ``unit``: retract an older output of it, write its error record, return the failure result.

    Never raises: a failure while recording a failure (a full disk, a name the filesystem refuses) is logged
    and the record travels in the result (``record``) so that the driver still lists it in errors.jsonl.
    """
    reason = _one_line(reason)
    record = {"episode": unit.id[:255] if isinstance(unit.id, str) else str(unit.id)[:255],
              "stage": stage.name, "reason": reason, "error": error, "key": key, "retry": bool(retry)}
    if tb:
        record["traceback"] = tb
    result = {"unit": record["episode"], "ok": False, "reason": reason}
    try:
        # An older output of this unit no longer reflects its inputs: retract it.
        stale = ctx.commit_path(stage.name, unit.id)
        if stale.exists():
            stale.unlink()
            _remove(dest if dest is not None else stage.dest(ctx, unit))
    except Exception as exc:  # noqa: BLE001 - never let recording a failure fail the run
        log.error("%s: %s: could not retract the older output: %s", stage.name, record["episode"][:80],
                  _one_line(f"{type(exc).__name__}: {exc}", 200))
    try:
        _atomic_write_json(ctx.error_path(stage.name, unit.id), record)
    except Exception as exc:  # noqa: BLE001
        log.error("%s: %s: could not write its error record: %s", stage.name, record["episode"][:80],
                  _one_line(f"{type(exc).__name__}: {exc}", 200))
        result["record"] = record
    return result


def run_unit(stage: Stage, ctx: RunContext, unit: Unit, key: str, token: str | None = None) -> dict:
    """Run one unit and commit it; never raises for bad input or a crash of the stage (returns a failure
    record instead).

    This is the function executors run in workers. ``token`` names its staging (see :func:`staging_path`).
    """
    t0 = time.perf_counter()
    tmp: Path | None = None
    dest: Path | None = None
    try:
        dest = stage.dest(ctx, unit)
        rel = str(dest.relative_to(ctx.out))
        tmp_root = ctx.state / "tmp"
        tmp_root.mkdir(parents=True, exist_ok=True)
        tmp = staging_path(ctx, stage, unit, dest, token or uuid.uuid4().hex[:12])
        err_path = ctx.error_path(stage.name, unit.id)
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
        tb = None
        if isinstance(exc, MemoryError):
            # Free what the failed allocation's frames still hold before recording anything.
            traceback.clear_frames(exc.__traceback__)
            limit = f" (worker_memory_mb={_WORKER_MEMORY_MB})" if _WORKER_MEMORY_MB else ""
            reason = f"MemoryError in stage {stage.name}: out of memory{limit}"
        elif isinstance(exc, EpisodeError):
            reason = str(exc)
        else:
            reason = f"{type(exc).__name__} in stage {stage.name}: {exc}"
        if not isinstance(exc, EpisodeError):
            try:
                tb = traceback.format_exc(limit=8)
            except Exception:  # noqa: BLE001 - no memory left to format it
                tb = None
        try:
            if tmp is not None:
                _remove(tmp)
        except Exception:  # noqa: BLE001 - tmp/ is swept at the start of every run
            pass
        result = record_failure(ctx, stage, unit, key, reason, type(exc).__name__, _may_pass(exc), tb, dest)
        result["seconds"] = time.perf_counter() - t0
        return result


# --------------------------------------------------------------------------- executors


_CRASH_SIGNALS = frozenset(int(getattr(signal, n)) for n in ("SIGSEGV", "SIGABRT", "SIGBUS", "SIGILL", "SIGFPE")
                           if hasattr(signal, n))
"""A worker killed by one of these crashed on its input: the same input crashes the same way (no retry). A
SIGKILL (the OOM killer, a person) or any other signal may not repeat."""

MEMORY_FRACTION = 0.75
"""The share of the machine's memory (RAM, or the cgroup's limit when lower) that the local executor's
workers may use together when ``worker_memory_mb`` is not set."""


def machine_memory_mb() -> int | None:
    """Physical memory, or this cgroup's memory limit when that is lower, in MiB (None when unknown)."""
    total = None
    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        pass
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and (total is None or int(text) < total):
            total = int(text)
    return None if total is None else int(total >> 20)


def default_worker_memory_mb(workers: int) -> int | None:
    total = machine_memory_mb()
    if total is None:
        return None
    return max(256, int(total * MEMORY_FRACTION / max(1, workers)))


def _vm_data_bytes() -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmData:"):
                return int(line.split()[1]) << 10
    except (OSError, ValueError, IndexError):
        pass
    return None


def limit_memory(memory_mb: int | None) -> None:
    """Let this process's data segment (heap and private mappings: what numpy and malloc allocate) grow by at
    most ``memory_mb`` MiB past what it holds now, so an allocation beyond it raises MemoryError here instead
    of exhausting the host. The inherited pages a forked child shares with its parent are not counted twice;
    heap space the parent had mapped and freed counts as held, so a child may reuse that much more."""
    global _WORKER_MEMORY_MB
    if not memory_mb:
        return
    import resource

    base = _vm_data_bytes()
    if base is None:  # not Linux: the limit would count from zero
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
    want = base + (int(memory_mb) << 20)
    if hard != resource.RLIM_INFINITY:
        want = min(want, hard)
    if soft != resource.RLIM_INFINITY:
        want = min(want, soft)
    resource.setrlimit(resource.RLIMIT_DATA, (want, hard))
    _WORKER_MEMORY_MB = int(memory_mb)


def die_with_parent() -> None:
    """Linux: this (forked) child gets SIGKILL when its parent dies, so no orphan keeps committing (or holds
    the lock, or simulates on). The caller then checks ``os.getppid()`` for a parent gone before the call."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def _sigint_held():
    """SIGINT held back while a child is forked, delivered when the block ends.

    A Ctrl-C that lands inside ``fork()`` would raise KeyboardInterrupt in Python's at-fork hooks, which
    ignore exceptions ("Exception ignored in _releaseLock"): the interrupt would be lost and the run go on.
    Here the handler only notes it, and it is raised again after the fork, where the driver stops and kills
    its children. (A handler rather than a signal mask: another thread would take a masked signal.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    noted: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: noted.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if noted:
            signal.raise_signal(signal.SIGINT)


def _child_main(send, parent: int, stage: Stage, ctx: RunContext, unit: Unit, key: str, token: str,
                memory_mb: int | None) -> None:
    """The body of a local executor's child: one unit, its result pickled down ``send``."""
    # Ctrl-C reaches the whole process group: the driver stops and kills its children at once, so a child
    # ignores SIGINT rather than print a KeyboardInterrupt traceback from wherever it was.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()
    if os.getppid() != parent:  # the driver died before the line above took effect
        os._exit(1)
    try:
        limit_memory(memory_mb)
        result = run_unit(stage, ctx, unit, key, token)
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 - SystemExit from a stage, a MemoryError while recording
        result = {"unit": unit.id, "ok": False, "escaped": _one_line(f"{type(exc).__name__}: {exc}", 300),
                  "error": type(exc).__name__}
    try:
        data = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as exc:  # noqa: BLE001 - an info dict that does not pickle
        data = pickle.dumps({"unit": unit.id, "ok": bool(result.get("ok")), "reason": result.get("reason", ""),
                             "info": {"unpicklable": _one_line(str(exc), 200)}})
    send.send_bytes(data)
    send.close()


class LocalExecutor:
    """One forked child process per unit, at most ``workers`` at a time (``None``: one per core), each under a
    memory limit of ``memory_mb`` MiB (``None``: :data:`MEMORY_FRACTION` of the machine's memory shared by
    the workers); or inline execution in this process with ``workers == 0`` (tests and debugging only: a unit
    that crashes or exhausts memory then takes the driver with it).

    A child per unit means the driver always knows which unit a dead worker ran: it quarantines that unit as
    ``worker died (signal N)`` and starts the next unit in a fresh child. Forking keeps start-up cheap (the
    child inherits the imported modules) and needs no pickling of the stage or the context.
    """

    name = "local"

    def __init__(self, workers: int | None = None, memory_mb: int | None = None):
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
            raise ContactkitError(f"workers={workers!r}: give a number of processes >= 0 (0 = inline) or null")
        if memory_mb is not None and (isinstance(memory_mb, bool) or not isinstance(memory_mb, (int, float))
                                      or memory_mb <= 0):
            raise ContactkitError(f"worker_memory_mb={memory_mb!r}: give MiB > 0, or null (sized to the machine)")
        self.workers = workers
        self.memory_mb = None if memory_mb is None else int(memory_mb)

    def map(self, stage: Stage, ctx: RunContext, todo: list[tuple[Unit, str]]) -> Iterable[dict]:
        if self.workers == 0:
            for unit, key in todo:
                yield run_unit(stage, ctx, unit, key)
            return
        if not todo:
            return
        workers = self.workers or (os.cpu_count() or 1)
        workers = max(1, min(workers, len(todo)))
        memory_mb = self.memory_mb or default_worker_memory_mb(workers)
        yield from self._fork_map(stage, ctx, todo, workers, memory_mb)

    def _fork_map(self, stage: Stage, ctx: RunContext, todo: list[tuple[Unit, str]], workers: int,
                  memory_mb: int | None) -> Iterable[dict]:
        import multiprocessing as mp
        from multiprocessing.connection import wait

        fork = mp.get_context("fork")
        queue = list(reversed(todo))
        running: dict[Any, tuple[Any, Any, Unit, str, str]] = {}  # sentinel -> (process, conn, unit, key, token)
        try:
            while queue or running:
                while queue and len(running) < workers:
                    unit, key = queue.pop()
                    token = uuid.uuid4().hex[:12]
                    recv, send = fork.Pipe(duplex=False)
                    try:
                        proc = fork.Process(target=_child_main, name=f"contactkit-{stage.name}",
                                            args=(send, os.getpid(), stage, ctx, unit, key, token, memory_mb))
                        with _sigint_held():
                            proc.start()
                    except Exception as exc:  # noqa: BLE001 - no process left (EAGAIN) or memory to fork
                        recv.close()
                        yield record_failure(ctx, stage, unit, key,
                                             f"could not start a worker: {type(exc).__name__}: {exc}",
                                             type(exc).__name__, True)
                        continue
                    finally:
                        send.close()
                    running[proc.sentinel] = (proc, recv, unit, key, token)
                # A child's result arrives before it exits; waiting on the pipes as well as the sentinels
                # lets a child whose result is larger than the pipe's buffer finish writing it.
                ready = set(wait([*running, *(r[1] for r in running.values())]))
                for sentinel in list(running):
                    proc, recv, unit, key, token = running[sentinel]
                    if sentinel not in ready and recv not in ready:
                        continue
                    result = None
                    try:
                        if recv in ready or recv.poll(0):
                            result = pickle.loads(recv.recv_bytes())
                    except Exception:  # noqa: BLE001 - EOF (it died), a torn or unreadable message
                        result = None
                    del running[sentinel]
                    recv.close()
                    if result is None:
                        proc.join()  # the pipe closed without a result: the child is on its way out
                    proc.join(30)
                    if proc.exitcode is None:  # sent its result, then hung on the way out
                        proc.kill()
                        proc.join()
                    yield self._settle(stage, ctx, unit, key, token, proc.exitcode, result)
        finally:
            # The consumer stopped (an exception, Ctrl-C): the children go too, at once. A killed child leaves
            # at worst staging in tmp/, swept by the next run.
            for proc, recv, *_ in running.values():
                try:
                    proc.kill()
                    proc.join()
                    recv.close()
                except Exception:  # noqa: BLE001
                    pass

    @staticmethod
    def _settle(stage: Stage, ctx: RunContext, unit: Unit, key: str, token: str, exitcode: int | None,
                result: dict | None) -> dict:
        if result is not None and "escaped" not in result:
            return result
        # The child left no result of its own: the driver records the failure.
        try:
            dest = stage.dest(ctx, unit)
            _remove(staging_path(ctx, stage, unit, dest, token))
        except Exception:  # noqa: BLE001 - tmp/ is swept at the start of every run
            pass
        if result is not None:
            return record_failure(ctx, stage, unit, key, f"{result['escaped']} in stage {stage.name}",
                                  result.get("error", "WorkerError"), True)
        if exitcode is not None and exitcode < 0:
            sig = -exitcode
            try:
                name = signal.Signals(sig).name
            except ValueError:
                name = f"signal {sig}"
            return record_failure(ctx, stage, unit, key, f"worker died (signal {sig}, {name}) in stage {stage.name}",
                                  "WorkerDied", sig not in _CRASH_SIGNALS)
        return record_failure(ctx, stage, unit, key,
                              f"worker died (exit code {exitcode}) in stage {stage.name} without a result",
                              "WorkerDied", True)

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
            host = str(kwargs["address"]).rpartition("://")[2].rpartition(":")[0]
            if kwargs["address"] == "local" or host in ("127.0.0.1", "localhost"):
                # a cluster on this machine: the driver's node stays on loopback too, not the first interface
                kwargs["_node_ip_address"] = "127.0.0.1"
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
        units = {}
        for unit, key in todo:
            units[opts.remote(stage, ctx, unit, key)] = (unit, key)
        pending = list(units)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                unit, key = units.pop(ref)
                try:
                    yield ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a worker died on every try: the unit, not the run
                    # WorkerCrashedError, OutOfMemoryError (Ray's memory monitor), NodeDiedError, ...
                    yield record_failure(
                        ctx, stage, unit, key,
                        f"worker died ({type(exc).__name__}, after {self.max_retries} retries) in stage "
                        f"{stage.name}", "WorkerDied", True)

    def close(self) -> None:
        if self._started:
            self.ray.shutdown()


def make_executor(config: dict):
    name = config.get("executor", "local")
    if name == "local":
        return LocalExecutor(config.get("workers"), memory_mb=config.get("worker_memory_mb"))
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


def rebuild_errors(ctx: RunContext, stage_order: list[str], extra: Iterable[dict] = ()) -> list[dict]:
    """Rewrite ``errors.jsonl`` from the per-unit error records (no duplicates), plus ``extra``: failures
    whose record could not be written. Never raises: a failure to write the file is logged."""
    records = {}
    order = {s: i for i, s in enumerate(stage_order)}
    root = ctx.state / "errors"
    try:
        paths = sorted(root.glob("*/*.json")) if root.is_dir() else []
    except OSError:
        paths = []
    for path in paths:
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(rec, dict):
            records[(str(rec.get("stage")), str(rec.get("episode")))] = rec
    for rec in extra:
        records.setdefault((str(rec.get("stage")), str(rec.get("episode"))), rec)
    out = sorted(records.values(), key=lambda r: (order.get(r.get("stage"), 99), str(r.get("episode"))))
    tmp = ctx.out / f".errors.jsonl.{uuid.uuid4().hex}.tmp"
    try:
        with open(tmp, "w") as f:
            for r in out:
                # A record from before ``retry`` existed has no key either: the next run tries it again.
                line = {**{k: r.get(k) for k in ("episode", "stage", "reason", "error")},
                        "retry": r.get("retry", True)}
                f.write(json.dumps(line) + "\n")
        os.replace(tmp, ctx.out / "errors.jsonl")
    except OSError as exc:
        log.error("could not write %s: %s", ctx.out / "errors.jsonl", exc)
        try:
            tmp.unlink()
        except OSError:
            pass
    return out


def run_job(stages: list[Stage], ctx: RunContext, executor=None, stream=None) -> JobReport:
    """Run ``stages`` in order on ``executor`` (built from ``ctx.config`` if None)."""
    ctx.out.mkdir(parents=True, exist_ok=True)
    reports: list[StageReport] = []
    unrecorded: list[dict] = []  # failures whose error record could not be written
    errors: list[dict] = []
    with _Lock(ctx.state):
        # Anything left in tmp/ belongs to a run that died: it is garbage.
        _remove(ctx.state / "tmp")
        own_executor = executor is None
        try:
            executor = executor or make_executor(ctx.config)
            plan: dict[str, list[str]] = {}
            _atomic_write_json(ctx.state / "job.json", {
                "job": ctx.config.get("job"), "stages": [s.name for s in stages],
                "config": ctx.config})
            for stage in stages:
                t0 = time.perf_counter()
                units = stage.units(ctx)
                plan[stage.name] = [u.id for u in units]
                _atomic_write_json(ctx.state / "plan" / f"{stage.name}.json", plan[stage.name])
                todo, skipped, kept, refused = [], 0, 0, []
                for u in units:
                    key = unit_key(stage, u)
                    problem = id_problem(u.id)
                    if problem is not None:
                        # Checked before anything is written under the id: the unit never runs.
                        if kept_quarantined(ctx, stage, u, key):
                            kept += 1
                        else:
                            refused.append(record_failure(ctx, stage, u, key, problem, "InvalidId", False))
                    elif is_committed(ctx, stage, u, key):
                        skipped += 1
                        _discard(ctx.error_path(stage.name, u.id))
                    elif kept_quarantined(ctx, stage, u, key):
                        kept += 1
                    else:
                        todo.append((u, key))
                if kept:
                    log.info("%s: %d unit(s) stay quarantined from an earlier run (same input; "
                             "retry_quarantined=true runs them again)", stage.name, kept)
                # Units of this stage that are no longer planned (an episode removed
                # from raw/) keep neither an error record nor a stale claim; a generation
                # stage's other ranges keep theirs (Stage.plan_is_complete).
                planned = {record_name(u) for u in plan[stage.name]}
                err_dir = ctx.state / "errors" / stage.name
                if err_dir.is_dir() and stage.plan_is_complete:
                    for p in err_dir.glob("*.json"):
                        if p.stem not in planned:
                            _discard(p)
                progress = Progress(stage.name, len(todo), skipped, stream)
                ok, failed = 0, len(refused)
                for result in refused:
                    log.warning("%s: unit quarantined: %s", stage.name, result["reason"])
                    unrecorded.extend([result["record"]] if "record" in result else [])
                for result in executor.map(stage, ctx, todo):
                    ok += result["ok"]
                    failed += not result["ok"]
                    if not result["ok"]:
                        log.warning("%s: %s quarantined: %s", stage.name, str(result["unit"])[:80],
                                    result["reason"])
                        if "record" in result:
                            unrecorded.append(result["record"])
                    progress.update(result["ok"])
                progress.close()
                reports.append(StageReport(stage.name, len(units), skipped, ok, failed + kept,
                                           time.perf_counter() - t0, kept))
        finally:
            try:
                if own_executor and executor is not None:
                    executor.close()
            finally:
                # Also when a stage raised: what was quarantined so far is listed.
                errors = rebuild_errors(ctx, [s.name for s in stages], unrecorded)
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
        failed -= {record_name(u) for u in done}
        pending = [u for u in planned if u not in done and record_name(u) not in failed]
        rows.append({"stage": name, "done": len(done & set(planned)) if planned else len(done),
                     "failed": len(failed), "pending": len(pending)})
    return rows
