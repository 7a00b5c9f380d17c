"""``contactkit pipeline run|status|jobs``: run and inspect the pipeline jobs of configs/pipeline/."""

from __future__ import annotations

import argparse
from pathlib import Path

from contactkit.cli.verbs import Verb, arg, hydra_flags
from contactkit.errors import ContactkitError


def pipeline_run(args) -> int:
    """Run a pipeline job: contactkit pipeline run <job> key=value … [--cfg job|hydra|all] [--info]"""
    from contactkit.pipeline import jobs

    rest = list(args.rest[1:] if args.rest[:1] == ["--"] else args.rest)
    job = rest.pop(0) if rest and not rest[0].startswith("-") else None
    overrides, flags = hydra_flags(rest, ("cfg", "info"))
    if flags["info"]:
        print("\n".join(jobs.list_jobs()))
        return 0
    if job is None:
        raise ContactkitError("usage: contactkit pipeline run JOB key=value … (contactkit pipeline jobs lists them)")
    if flags["cfg"]:
        from contactkit.train.fit import print_config

        print_config(jobs.load_job_config(job, overrides), "job")
        return 0
    report = jobs.run(job, overrides)
    for s in report.stages:
        kept = f" ({s.kept} kept from an earlier run)" if s.kept else ""
        print(f"{s.stage:>10}: {s.succeeded} done, {s.skipped} skipped, {s.failed} failed{kept} "
              f"of {s.total} ({s.seconds:.1f} s)")
    if any(s.kept for s in report.stages):
        print("bad input fails the same way again: fix it (its key changes) or re-run with retry_quarantined=true")
    if report.errors:
        print(f"{len(report.errors)} quarantined: see {report.out / 'errors.jsonl'}")
        for e in report.errors[:10]:
            print(f"  {e['episode']} [{e['stage']}]: {e['reason']}")
    print(f"outputs in {report.out}")
    return report.exit_code(report.strict)


def pipeline_status(args) -> int:
    """Done / failed / pending per stage of the last run on OUT."""
    from contactkit.pipeline.runner import job_status

    rows = job_status(Path(args.out))
    print(f"{'stage':>10}  {'done':>6}  {'failed':>6}  {'pending':>7}")
    for r in rows:
        print(f"{r['stage']:>10}  {r['done']:>6}  {r['failed']:>6}  {r['pending']:>7}")
    return 0


def pipeline_jobs(args) -> int:
    """List the job configs in configs/pipeline/."""
    from contactkit.pipeline.jobs import list_jobs

    print("\n".join(list_jobs()))
    return 0


VERBS = [
    Verb("pipeline", "run", pipeline_run, passthrough=True, args=(
        arg("rest", nargs=argparse.REMAINDER, metavar="JOB [key=value …]",
            help="job name (configs/pipeline/<job>.yaml, see pipeline jobs) and key=value overrides, "
                 "e.g. raw=DIR out=DIR; --cfg job prints the resolved job config and runs nothing"),
    )),
    Verb("pipeline", "status", pipeline_status, args=(
        arg("out", help="the job's output directory"),
    )),
    Verb("pipeline", "jobs", pipeline_jobs),
]
