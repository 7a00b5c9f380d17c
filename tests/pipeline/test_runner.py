"""The runner's commit protocol, quarantine and executors, on a small stage
defined here (the real stages are exercised in test_jobs.py)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from contactkit.errors import EpisodeError
from contactkit.pipeline.runner import (LocalExecutor, RunContext, Stage, Unit, job_status,
                                        run_job)


class IdsStage(Stage):
    """A map over the ids in ``config["ids"]``; a unit's output is <out>/<folder>/<id>.txt."""

    kind = "map"
    folder = "items"

    def units(self, ctx):
        return [Unit(id=i, inputs=(("id", i),)) for i in self.config["ids"]]

    def dest(self, ctx, unit):
        return ctx.out / self.folder / f"{unit.id}.txt"


class WriteStage(IdsStage):
    """Writes <out>/items/<id>.txt; ids containing 'bad' are bad input, 'boom' crash."""

    name = "write"

    def execute(self, ctx, unit, tmp):
        with open(ctx.out / "attempts.log", "a") as f:
            f.write(unit.id + "\n")
        if "flaky" in unit.id:
            raise EpisodeError(f"{unit.id}: timed out", retry=True)
        if "eio" in unit.id:
            try:
                raise OSError(5, "Input/output error")
            except OSError as exc:
                raise EpisodeError(f"{unit.id}: unreadable") from exc
        if "bad" in unit.id:
            raise EpisodeError(f"{unit.id}: wrench has non-finite values")
        if "boom" in unit.id:
            raise RuntimeError("division by zero somewhere")
        log = ctx.out / "calls.log"
        with open(log, "a") as f:
            f.write(unit.id + "\n")
        tmp.write_text(f"{unit.id}:{self.config.get('salt', '')}")
        return {"n": 1}


class CountStage(Stage):
    name = "count"
    kind = "reduce"

    def units(self, ctx):
        recs = ctx.committed_units("write")
        return [Unit(id="_all", inputs=tuple(sorted((k, v["key"]) for k, v in recs.items())))]

    def dest(self, ctx, unit):
        return ctx.out / "count.json"

    def execute(self, ctx, unit, tmp):
        tmp.write_text(json.dumps(sorted(k for k, _ in unit.inputs)))
        return {}


def _ctx(tmp_path: Path) -> RunContext:
    return RunContext(out=tmp_path / "out", raw=None, config={})


def test_commit_skip_and_rerun_on_config_change(tmp_path):
    ctx = _ctx(tmp_path)
    ids = ["a", "b", "c"]
    rep = run_job([WriteStage({"ids": ids}), CountStage()], ctx, LocalExecutor(0))
    assert [s.succeeded for s in rep.stages] == [3, 1]
    assert json.loads((ctx.out / "count.json").read_text()) == ids
    # Same config: nothing runs again.
    rep = run_job([WriteStage({"ids": ids}), CountStage()], ctx, LocalExecutor(0))
    assert [s.skipped for s in rep.stages] == [3, 1]
    assert (ctx.out / "calls.log").read_text().split() == ids
    # A config change re-keys every unit: all redone, each output once.
    rep = run_job([WriteStage({"ids": ids, "salt": "x"})], ctx, LocalExecutor(0))
    assert rep.stages[0].succeeded == 3
    assert sorted(p.name for p in (ctx.out / "items").iterdir()) == ["a.txt", "b.txt", "c.txt"]
    assert (ctx.out / "items" / "a.txt").read_text() == "a:x"


def test_quarantine_keeps_others_and_errors_jsonl_has_no_duplicates(tmp_path):
    ctx = _ctx(tmp_path)
    ids = ["ok1", "bad1", "boom1", "ok2"]
    for _ in range(2):
        rep = run_job([WriteStage({"ids": ids})], ctx, LocalExecutor(2))
    lines = [json.loads(l) for l in (ctx.out / "errors.jsonl").read_text().splitlines()]
    assert [(l["episode"], l["stage"]) for l in lines] == [("bad1", "write"), ("boom1", "write")]
    assert lines[0]["reason"] == "bad1: wrench has non-finite values"
    assert "RuntimeError" in lines[1]["reason"] and "\n" not in lines[1]["reason"]
    assert sorted(p.name for p in (ctx.out / "items").iterdir()) == ["ok1.txt", "ok2.txt"]
    assert rep.exit_code(strict=False) == 0 and rep.exit_code(strict=True) == 1
    status = job_status(ctx.out)
    assert status == [{"stage": "write", "done": 2, "failed": 2, "pending": 0}]
    # Fixing the input (here: dropping the bad ids) clears their error lines.
    run_job([WriteStage({"ids": ["ok1", "ok2"]})], ctx, LocalExecutor(0))
    assert (ctx.out / "errors.jsonl").read_text() == ""


def test_bad_input_stays_quarantined_without_running_again(tmp_path):
    ctx = _ctx(tmp_path)
    ids = ["ok1", "bad1", "boom1", "flaky1", "eio1"]

    def attempts():
        return (ctx.out / "attempts.log").read_text().split()

    rep = run_job([WriteStage({"ids": ids})], ctx, LocalExecutor(0))
    assert (rep.stages[0].failed, rep.stages[0].kept) == (4, 0)
    assert attempts() == ids
    # Same key: the bad input is not run again; a crash, a retry=True failure and a read error are.
    rep = run_job([WriteStage({"ids": ids})], ctx, LocalExecutor(0))
    s = rep.stages[0]
    assert (s.skipped, s.succeeded, s.failed, s.kept) == (1, 0, 4, 1)
    assert attempts() == ids + ["boom1", "flaky1", "eio1"]
    lines = [json.loads(l) for l in (ctx.out / "errors.jsonl").read_text().splitlines()]
    assert [l["episode"] for l in lines] == ["bad1", "boom1", "eio1", "flaky1"]
    assert [l["retry"] for l in lines] == [False, True, True, True]
    assert job_status(ctx.out) == [{"stage": "write", "done": 1, "failed": 4, "pending": 0}]
    # retry_quarantined runs it anyway; so does a new key (a config change).
    n = len(attempts())
    ctx_retry = RunContext(out=ctx.out, raw=None, config={"retry_quarantined": True})
    rep = run_job([WriteStage({"ids": ids})], ctx_retry, LocalExecutor(0))
    assert rep.stages[0].kept == 0 and attempts()[n:] == ["bad1", "boom1", "flaky1", "eio1"]
    n = len(attempts())
    rep = run_job([WriteStage({"ids": ids, "salt": "x"})], ctx, LocalExecutor(2))
    assert rep.stages[0].kept == 0 and sorted(attempts()[n:]) == sorted(ids)


def test_a_record_from_before_retry_existed_is_tried_again(tmp_path):
    ctx = _ctx(tmp_path)
    run_job([WriteStage({"ids": ["bad1"]})], ctx, LocalExecutor(0))
    rec_path = ctx.error_path("write", "bad1")
    old = {k: v for k, v in json.loads(rec_path.read_text()).items() if k not in ("key", "retry")}
    rec_path.write_text(json.dumps(old))
    rep = run_job([CountStage()], ctx, LocalExecutor(0))  # another stage's run rebuilds errors.jsonl
    assert json.loads((ctx.out / "errors.jsonl").read_text())["retry"] is True
    rep = run_job([WriteStage({"ids": ["bad1"]})], ctx, LocalExecutor(0))
    assert rep.stages[0].kept == 0
    assert (ctx.out / "attempts.log").read_text().split() == ["bad1", "bad1"]


def test_episode_error_keeps_retry_across_processes():
    import pickle

    err = pickle.loads(pickle.dumps(EpisodeError("p1: timed out", retry=True)))
    assert isinstance(err, EpisodeError) and err.retry and str(err) == "p1: timed out"
    assert pickle.loads(pickle.dumps(EpisodeError("p2: bad"))).retry is False


def test_everything_failing_exits_nonzero(tmp_path):
    rep = run_job([WriteStage({"ids": ["bad1", "bad2"]})], _ctx(tmp_path), LocalExecutor(0))
    assert rep.exit_code(strict=False) == 1


def test_output_without_record_is_redone_once(tmp_path):
    """A run killed between the rename and the commit record leaves an output
    without a record: the next run replaces it, it never duplicates it."""
    ctx = _ctx(tmp_path)
    run_job([WriteStage({"ids": ["a", "b"]})], ctx, LocalExecutor(0))
    (ctx.state / "commits" / "write" / "a.json").unlink()
    (ctx.state / "tmp").mkdir(parents=True, exist_ok=True)
    (ctx.state / "tmp" / "write-a-deadbeef.txt").write_text("half")  # a dead run's staging
    rep = run_job([WriteStage({"ids": ["a", "b"]})], ctx, LocalExecutor(0))
    assert (rep.stages[0].succeeded, rep.stages[0].skipped) == (1, 1)
    assert sorted(p.name for p in (ctx.out / "items").iterdir()) == ["a.txt", "b.txt"]
    assert not (ctx.state / "tmp").exists() or not any((ctx.state / "tmp").iterdir())


def test_second_concurrent_run_is_refused(tmp_path):
    from contactkit.errors import ContactkitError
    from contactkit.pipeline.runner import _Lock

    ctx = _ctx(tmp_path)
    with _Lock(ctx.state):
        with pytest.raises(ContactkitError, match="another pipeline run"):
            run_job([WriteStage({"ids": ["a"]})], ctx, LocalExecutor(0))


class PidStage(IdsStage):
    """Writes the pid of the process that ran the unit (a map, or the reduce ``_all``); ids starting with
    'slow' write their pid first, then sleep."""

    name = "pid"
    folder = "pids"

    def execute(self, ctx, unit, tmp):
        if unit.id.startswith("slow"):
            (ctx.out / "started").mkdir(parents=True, exist_ok=True)
            (ctx.out / "started" / unit.id).write_text(str(os.getpid()))
            time.sleep(120)
        tmp.write_text(str(os.getpid()))
        return {}


class PidReduce(PidStage):
    name = "pid_all"
    kind = "reduce"

    def units(self, ctx):
        return [Unit(id="_all")]


def _pids(ctx):
    return {p.stem: int(p.read_text()) for p in (ctx.out / "pids").iterdir()}


def test_untrusted_units_run_in_a_child_unless_workers_is_0(tmp_path):
    # One unit left, workers=1, a reduce: each still runs in a child, so a crash there cannot take the driver.
    for workers in (None, 1):
        ctx = RunContext(out=tmp_path / f"out{workers}", raw=None, config={})
        rep = run_job([PidStage({"ids": ["a"]}), PidReduce({})], ctx, LocalExecutor(workers))
        assert [s.succeeded for s in rep.stages] == [1, 1]
        assert os.getpid() not in _pids(ctx).values()
    ctx = RunContext(out=tmp_path / "inline", raw=None, config={})
    run_job([PidStage({"ids": ["a", "b"]}), PidReduce({})], ctx, LocalExecutor(0))
    assert set(_pids(ctx).values()) == {os.getpid()}


def test_each_unit_gets_a_fresh_worker(tmp_path):
    ctx = _ctx(tmp_path)
    run_job([PidStage({"ids": ["a", "b", "c", "d"]})], ctx, LocalExecutor(2))
    assert len(set(_pids(ctx).values())) == 4


def test_abandoning_a_map_kills_its_workers(tmp_path):
    """What Ctrl-C (or any exception in the driver) does to a running stage: its workers go at once, they do
    not go on committing."""
    ctx = _ctx(tmp_path)
    ctx.out.mkdir(parents=True)
    stage = PidStage({"ids": ["fast", "slow1", "slow2"]})
    todo = [(u, "k") for u in stage.units(ctx)]
    results = LocalExecutor(3).map(stage, ctx, todo)
    assert next(results)["unit"] == "fast"
    deadline = time.time() + 60
    while time.time() < deadline and len(list((ctx.out / "started").glob("slow*"))) < 2:
        time.sleep(0.05)
    pids = [int(p.read_text()) for p in (ctx.out / "started").iterdir()]
    assert len(pids) == 2
    results.close()
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert sorted(p.name for p in (ctx.out / "pids").iterdir()) == ["fast.txt"]


def test_executor_settings_are_checked_and_the_memory_limit_is_sized_to_the_machine():
    from contactkit.errors import ContactkitError
    from contactkit.pipeline.jobs import load_job_config
    from contactkit.pipeline.runner import (MEMORY_FRACTION, default_worker_memory_mb, machine_memory_mb,
                                            make_executor)

    for bad in ({"workers": -1}, {"workers": "2"}, {"worker_memory_mb": 0}, {"worker_memory_mb": "lots"}):
        with pytest.raises(ContactkitError):
            make_executor(bad)
    assert make_executor({"workers": 2, "worker_memory_mb": 512}).memory_mb == 512
    total = machine_memory_mb()
    assert total and default_worker_memory_mb(4) == max(256, int(total * MEMORY_FRACTION / 4))
    cfg = load_job_config("ingest", ["raw=r", "out=o", "worker_memory_mb=512"])
    assert cfg["worker_memory_mb"] == 512 and load_job_config("ingest", ["raw=r", "out=o"])["worker_memory_mb"] is None
