"""Job configs: Hydra compose of ``configs/pipeline/<job>.yaml`` plus overrides."""

from __future__ import annotations

from pathlib import Path

from contactkit.catalog import job_hint_for_kind, job_output_kinds  # noqa: F401 (where they were)
from contactkit.errors import ContactkitError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def list_jobs() -> list[str]:
    return sorted(p.stem for p in (CONFIG_DIR / "pipeline").glob("*.yaml"))


def load_job_config(job: str, overrides: list[str] | None = None) -> dict:
    """Resolve a job config to a plain dict, with a one-line error on bad input."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

    if job not in list_jobs():
        raise ContactkitError(f"unknown job {job!r}; jobs: {', '.join(list_jobs())}")
    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3", job_name=job):
            cfg = compose(config_name=f"pipeline/{job}", overrides=list(overrides or []))
        return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    except MissingMandatoryValue as exc:
        key = getattr(exc, "full_key", None) or str(exc).split("\n")[0]
        raise ContactkitError(f"{key}=… is required (e.g. contactkit pipeline run {job} raw=DIR out=DIR)") from exc
    except (HydraException, OmegaConfBaseException) as exc:
        raise ContactkitError(f"bad override for job {job}: {str(exc).splitlines()[0]}") from exc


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
