"""Job configs: Hydra compose of ``configs/pipeline/<job>.yaml`` plus overrides."""

from __future__ import annotations

from pathlib import Path

from contactkit.config import hydra_compose
from contactkit.errors import ContactkitError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def list_jobs() -> list[str]:
    return sorted(p.stem for p in (CONFIG_DIR / "pipeline").glob("*.yaml"))


def load_job_config(job: str, overrides: list[str] | None = None) -> dict:
    """Resolve a job config to a plain dict (:func:`contactkit.config.hydra_compose`), with a one-line
    error on bad input.

    ``executor=local|ray`` chooses an option of ``configs/executor/``. Hydra merges that group before the
    job's own keys; ``job``, ``raw`` and ``out`` are moved back in front, so the keys come in the order
    the job configs had when each held its executor block (``--cfg job`` prints the same).
    """
    if job not in list_jobs():
        raise ContactkitError(f"unknown job {job!r}; jobs: {', '.join(list_jobs())}")
    cfg = hydra_compose(CONFIG_DIR, f"pipeline/{job}", overrides, prefix=f"bad override for job {job}",
                        required_hint=f" (e.g. contactkit pipeline run {job} raw=DIR out=DIR)")
    head = {k: cfg.pop(k) for k in ("job", "raw", "out") if k in cfg}
    return {**head, **cfg}


def run(job: str, overrides: list[str] | None = None, stream=None):
    """Run a job by name; returns the :class:`~contactkit.pipeline.runner.JobReport`."""
    from contactkit.pipeline.runner import RunContext, run_job
    from contactkit.pipeline.stages import build_stages

    cfg = load_job_config(job, overrides)
    out = Path(cfg["out"]).expanduser().resolve()
    raw = Path(cfg["raw"]).expanduser().resolve() if cfg.get("raw") else None
    ctx = RunContext(out=out, raw=raw, config=cfg)
    report = run_job(build_stages(cfg), ctx, stream=stream)
    report.strict = bool(cfg.get("strict"))
    return report
