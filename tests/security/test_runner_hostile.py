"""The runner under hostile units: a worker that dies (segfault, abort, SIGKILL as the OOM killer sends it,
an exit without a result), one that allocates without bound, ids that break the id contract, and a failure
while recording a failure. Each costs its unit, never the run, and never the driver (this test process)."""

from __future__ import annotations

import ctypes
import faulthandler
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from contactkit.errors import EpisodeError
from contactkit.pipeline.runner import (MAX_ID_LEN, LocalExecutor, RunContext, Stage, Unit, job_status,
                                        run_job)


class HostileStage(Stage):
    """Writes <out>/items/<id>.txt; an id's prefix picks how its unit fails."""

    name = "hostile"
    kind = "map"

    def units(self, ctx):
        return [Unit(id=i, inputs=(("id", i),)) for i in self.config["ids"]]

    def dest(self, ctx, unit):
        return ctx.out / "items" / f"{unit.id}.txt"

    def execute(self, ctx, unit, tmp):
        with open(ctx.out / "attempts.log", "a") as f:
            f.write(unit.id + "\n")
        tmp.write_text("half")  # staging exists when the worker dies
        uid = unit.id
        if uid.startswith(("segv", "abort")):
            faulthandler.disable()  # these crashes are the test's: no traceback in the suite's output
        if uid.startswith("segv"):
            ctypes.string_at(0)  # a real segfault: a NULL read
        if uid.startswith("abort"):
            os.abort()
        if uid.startswith("kill"):
            os.kill(os.getpid(), signal.SIGKILL)  # what the OOM killer sends
        if uid.startswith("exit"):
            os._exit(3)
        if uid.startswith("hog"):
            blocks = []
            while True:  # unbounded: only the worker's memory limit stops it
                blocks.append(np.ones(16 << 20, np.uint8))
                with open(ctx.out / "hog.log", "a") as f:
                    f.write(f"{16 * len(blocks)}\n")
        if uid.startswith("bad"):
            raise EpisodeError(f"{uid}: wrench has non-finite values")
        tmp.write_text(uid)
        return {"pid": os.getpid()}


def _ctx(tmp_path: Path) -> RunContext:
    return RunContext(out=tmp_path / "out", raw=None, config={})


def _errors(ctx: RunContext) -> dict[str, dict]:
    return {l["episode"]: l for l in map(json.loads, (ctx.out / "errors.jsonl").read_text().splitlines())}


def _attempts(ctx: RunContext) -> list[str]:
    return (ctx.out / "attempts.log").read_text().split()


def _staging(ctx: RunContext) -> list[str]:
    tmp = ctx.state / "tmp"
    return sorted(p.name for p in tmp.iterdir()) if tmp.is_dir() else []


@pytest.mark.parametrize("workers", [None, 1, 2])
def test_a_dead_worker_costs_its_unit_not_the_run(tmp_path, workers):
    ctx = _ctx(tmp_path)
    ids = ["ok1", "segv1", "abort1", "kill1", "exit1", "ok2", "ok3"]
    rep = run_job([HostileStage({"ids": ids})], ctx, LocalExecutor(workers))
    s = rep.stages[0]
    assert (s.succeeded, s.failed) == (3, 4) and rep.exit_code(strict=False) == 0
    assert sorted(p.name for p in (ctx.out / "items").iterdir()) == ["ok1.txt", "ok2.txt", "ok3.txt"]
    err = _errors(ctx)
    assert sorted(err) == ["abort1", "exit1", "kill1", "segv1"]
    assert err["segv1"]["reason"].startswith(f"worker died (signal {int(signal.SIGSEGV)}")
    assert err["abort1"]["reason"].startswith(f"worker died (signal {int(signal.SIGABRT)}")
    assert err["kill1"]["reason"].startswith(f"worker died (signal {int(signal.SIGKILL)}")
    assert err["exit1"]["reason"].startswith("worker died (exit code 3)")
    assert all("\n" not in e["reason"] for e in err.values())
    # A crash repeats with the same input; a kill from outside (the OOM killer) or a lost result may not.
    assert {k: e["retry"] for k, e in err.items()} == {"segv1": False, "abort1": False, "kill1": True,
                                                       "exit1": True}
    assert _staging(ctx) == []  # the driver removed the dead workers' staging
    # The re-run keeps the crashes quarantined without running them; the others are tried again.
    n = len(_attempts(ctx))
    rep = run_job([HostileStage({"ids": ids})], ctx, LocalExecutor(workers))
    s = rep.stages[0]
    assert (s.skipped, s.kept, s.failed) == (3, 2, 4)
    assert sorted(_attempts(ctx)[n:]) == ["exit1", "kill1"]
    assert job_status(ctx.out) == [{"stage": "hostile", "done": 3, "failed": 4, "pending": 0}]


def _mapped_unused_mb() -> int:
    """MiB this process has mapped for data but not touched or since freed (VmData - RssAnon): a forked
    child may reuse it before the data-segment limit, counted from its VmData at fork, stops it."""
    status = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
    kb = lambda k: int(status[k].split()[0])  # noqa: E731
    return max(0, kb("VmData") - kb("RssAnon")) >> 10


def test_a_unit_that_exhausts_memory_fails_alone_at_the_limit(tmp_path):
    ctx = _ctx(tmp_path)
    reusable = _mapped_unused_mb()
    rep = run_job([HostileStage({"ids": ["hog1", "ok1"]})], ctx, LocalExecutor(1, memory_mb=256))
    assert (rep.stages[0].succeeded, rep.stages[0].failed) == (1, 1)
    err = _errors(ctx)["hog1"]
    assert err["reason"] == "MemoryError in stage hostile: out of memory (worker_memory_mb=256)"
    assert err["retry"] is True  # errors.py: a MemoryError may not repeat
    # It allocated up to the limit, not past it (nor into the host's memory): 256 MiB past what the child
    # held at fork, plus at most the space the driver had mapped and freed (a full test session's heap).
    allocated = [int(x) for x in (ctx.out / "hog.log").read_text().split()]
    assert 64 <= max(allocated) <= 256 + reusable + 16, (max(allocated), reusable)
    assert (ctx.out / "items" / "ok1.txt").read_text() == "ok1"


@pytest.mark.parametrize("workers", [0, 2])
def test_ids_breaking_the_contract_are_quarantined_at_discovery(tmp_path, workers):
    ctx = _ctx(tmp_path)
    long_id = "ep_" + "x" * 300
    longest = "e" * MAX_ID_LEN
    ids = ["ok1", long_id, "a.b", "../escape", "ok2", longest]
    rep = run_job([HostileStage({"ids": ids})], ctx, LocalExecutor(workers))
    assert (rep.stages[0].succeeded, rep.stages[0].failed) == (3, 3)
    assert sorted(_attempts(ctx)) == sorted(["ok1", "ok2", longest])  # the others never ran
    err = _errors(ctx)
    assert long_id[:255] in err  # errors.jsonl names a unit by at most 255 characters of its id
    assert err[long_id[:255]]["reason"] == (f"ep_{'x' * 45}...: id is 303 characters long; ids are at most "
                                      f"{MAX_ID_LEN} characters of [A-Za-z0-9_-]")
    assert err["a.b"]["reason"] == f"a.b: ids must match [A-Za-z0-9_-]+ (at most {MAX_ID_LEN} characters)"
    assert err["../escape"]["retry"] is False and err["a.b"]["error"] == "InvalidId"
    assert not (ctx.out / "escape.txt").exists()
    # Every name written under an id is bounded.
    longest_name = max(len(p.name) for p in ctx.out.rglob("*"))
    assert longest_name <= MAX_ID_LEN + 50
    assert job_status(ctx.out) == [{"stage": "hostile", "done": 3, "failed": 3, "pending": 0}]
    rep = run_job([HostileStage({"ids": ids})], ctx, LocalExecutor(workers))
    assert (rep.stages[0].skipped, rep.stages[0].kept, rep.stages[0].failed) == (3, 3, 3)
    assert sorted(_errors(ctx)) == sorted([long_id[:255], "a.b", "../escape"])


@pytest.mark.parametrize("workers", [0, 2])
def test_a_failure_while_recording_a_failure_never_escapes(tmp_path, workers):
    ctx = _ctx(tmp_path)
    # A directory where the error records go: writing them fails (as root too).
    for uid in ("bad1", "segv1"):
        blocker = ctx.error_path("hostile", uid)
        blocker.mkdir(parents=True)
        (blocker / "x").write_text("")
    ids = ["ok1", "bad1", "ok2"] + (["segv1"] if workers else [])
    rep = run_job([HostileStage({"ids": ids})], ctx, LocalExecutor(workers))
    assert rep.stages[0].succeeded == 2
    err = _errors(ctx)
    assert err["bad1"]["reason"] == "bad1: wrench has non-finite values"
    if workers:
        assert err["segv1"]["reason"].startswith("worker died (signal 11")
    assert sorted(p.name for p in (ctx.out / "items").iterdir()) == ["ok1.txt", "ok2.txt"]


RAY_RUN = """
import json, sys
from pathlib import Path
import ray
import test_runner_hostile as m
from contactkit.pipeline.runner import RayExecutor, RunContext, run_job
ray.cloudpickle.register_pickle_by_value(m)  # the workers cannot import a test module
ex = RayExecutor(address="local", max_retries=1)
try:
    rep = run_job([m.HostileStage({"ids": ["ok1", "segv1", "ok2"]})], RunContext(Path(sys.argv[1]), None, {}), ex)
finally:
    ex.close()
print("SUCCEEDED", rep.stages[0].succeeded)
"""


@pytest.mark.slow
def test_ray_quarantines_a_unit_whose_worker_died_on_every_try(tmp_path):
    """Ray retries a task whose worker died; after max_retries the unit is quarantined, the run goes on."""
    pytest.importorskip("ray")
    import subprocess
    import sys

    out = tmp_path / "out"
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_ENABLE_UV_RUN_RUNTIME_ENV="0",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))
    run = subprocess.run([sys.executable, "-c", RAY_RUN, str(out)], env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "SUCCEEDED 2" in run.stdout
    err = _errors(RunContext(out=out, raw=None, config={}))
    assert list(err) == ["segv1"]
    assert err["segv1"]["reason"] == "worker died (WorkerCrashedError, after 1 retries) in stage hostile"
    assert err["segv1"]["retry"] is True
    assert sorted(p.name for p in (out / "items").iterdir()) == ["ok1.txt", "ok2.txt"]
