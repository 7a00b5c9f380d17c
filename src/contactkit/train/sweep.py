"""``contactkit train fit -m``: Hydra's multirun over comma-separated overrides, one run directory per job.

Overrides are parsed with Hydra's own override grammar, so ``optim.lr=1e-3,1e-4``, ``seed=range(3)`` and
``model=a,b`` sweep as they do under ``@hydra.main``. The jobs run one after another in this process
(Hydra's basic launcher); a job that fails is recorded and the sweep goes on. The sweep directory is
``runs/<family>/<preset>/multirun/<date>_<time>/`` (or ``run_dir=``), with ``<n>/`` per job and
``sweep.json`` summarising them.
"""

from __future__ import annotations

import itertools
import sys
import time
from pathlib import Path

from contactkit.config import write_json_atomic
from contactkit.errors import ContactkitError


def expand(overrides: list[str]) -> list[list[str]]:
    """The jobs of a sweep: the cartesian product of every sweep override's values, in Hydra's order."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except HydraException as exc:
        raise ContactkitError(f"bad override: {' '.join(str(exc).split())}") from exc
    axes = []
    for o in parsed:
        key = o.get_key_element()
        if o.is_sweep_override():
            axes.append([f"{key}={v}" for v in o.sweep_string_iterator()])
        else:
            axes.append([o.input_line])
    return [list(job) for job in itertools.product(*axes)]


def sweep_main(overrides: list[str], cfg_mode: str | None = None, stream=None) -> int:
    from contactkit.train.fit import compose, fit, print_config
    from contactkit.train.runs import STAMP, run_base

    out = stream or sys.stdout
    given = next((o.partition("=")[2] for o in overrides if o.startswith("run_dir=")), None)
    overrides = [o for o in overrides if not o.startswith("run_dir=")]  # each job gets its own
    jobs = expand(overrides)
    root = Path(given) if given else run_base(compose("train", jobs[0])) / "multirun" / time.strftime(STAMP)
    if cfg_mode:
        for n, job in enumerate(jobs):
            print(f"# job {n}: {' '.join(job)}", file=out)
            print_config(compose("train", [*job, f"run_dir={root / str(n)}"], hydra=cfg_mode != "job"), cfg_mode,
                         stream=out)
        return 0
    root.mkdir(parents=True, exist_ok=True)
    print(f"[contactkit] sweep of {len(jobs)} jobs in {root}", file=out, flush=True)
    summary = {"overrides": overrides, "jobs": []}
    failed = 0
    for n, job in enumerate(jobs):
        run_dir = root / str(n)
        print(f"[contactkit] job {n}: {' '.join(job)}", file=out, flush=True)
        rec = {"job": n, "overrides": job, "run_dir": str(run_dir)}
        try:
            res = fit(compose("train", [*job, f"run_dir={run_dir}"]))
            rec.update(status="done", checkpoint=res["checkpoint"])
            metrics_file = run_dir / "eval" / "metrics.json"
            if metrics_file.is_file():
                rec["metrics"] = str(metrics_file)
        except ContactkitError as exc:
            failed += 1
            rec.update(status="failed", error=str(exc))
            print(f"[contactkit] job {n} failed: {exc}", file=out, flush=True)
        summary["jobs"].append(rec)
        write_json_atomic(root / "sweep.json", summary, indent=1, sort_keys=False, default=None)
    print(f"sweep: {len(jobs) - failed} done, {failed} failed; summary in {root / 'sweep.json'}", file=out)
    for rec in summary["jobs"]:
        print(f"  {rec['job']:>3}  {rec['status']:<6}  {' '.join(rec['overrides'])}  -> {rec['run_dir']}", file=out)
    return 1 if failed else 0
