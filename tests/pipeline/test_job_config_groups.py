"""The job configs share their executor settings (``configs/executor/{local,ray}.yaml``) and the usual
episode split (``configs/split/by_episode.yaml``) through Hydra config groups. What every job composes to
is pinned here: ``data/job_configs_composed.json`` holds the resolved configs, keys in order, that the job
configs gave when each carried its own copy of those blocks, for typical command lines (raw/out,
``executor=ray``, ``ray.address=…``, value overrides inside the shared blocks), less the
``stage_modules`` key that the catalog made obsolete (removed on purpose: docs/architecture.md). Key
order matters: the pack stages write the config into ``manifest.json`` and ``--cfg job`` prints it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from contactkit.cli import main as cli
from contactkit.pipeline.jobs import list_jobs, load_job_config
from contactkit.pipeline.stages import provenance_config

BEFORE = json.loads((Path(__file__).parent / "data" / "job_configs_composed.json").read_text())


#: Jobs added after the groups (they never had a copy of their own to compare with): they compose with
#: the shared executor settings.
NEWER = {"deformable_rigid", "fem_push_generate", "tactile_generate", "tacgraph"}


def test_every_job_is_pinned():
    assert sorted({row["job"] for row in BEFORE} | NEWER) == list_jobs()
    ingest = load_job_config("ingest", ["raw=RAW", "out=OUT"])
    shared = {k: ingest[k] for k in ("executor", "workers", "worker_memory_mb", "strict", "retry_quarantined", "ray")}
    for job in sorted(NEWER):
        cfg = load_job_config(job, ["raw=RAW", "out=OUT"])
        assert list(cfg)[:3] == ["job", "raw", "out"] and {k: cfg[k] for k in shared} == shared, job


@pytest.mark.parametrize("row", BEFORE, ids=lambda r: " ".join([r["job"], *r["overrides"]]))
def test_a_job_composes_what_it_composed_before_the_groups(row):
    cfg = load_job_config(row["job"], row["overrides"])
    assert cfg == row["config"]
    assert json.dumps(cfg) == json.dumps(row["config"])  # the same keys in the same order
    assert json.dumps(provenance_config(cfg)) == json.dumps(provenance_config(row["config"]))


def test_executor_ray_and_its_address_from_the_command_line(capsys):
    assert cli(["pipeline", "run", "ingest", "raw=RAW", "out=OUT", "executor=ray", "ray.address=10.1.2.3:6379",
                "--cfg", "job"]) == 0
    out = capsys.readouterr().out
    assert "executor: ray\n" in out and "  address: 10.1.2.3:6379\n" in out
    assert out.startswith("job: ingest\nraw: RAW\nout: OUT\nexecutor: ray\nworkers: null\n")


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_pipeline_override_errors_carry_hydras_reason_on_one_line(capsys):
    assert cli(["pipeline", "run", "ingest", "raw=RAW", "out=OUT", "ray.adress=h:1"]) == 2
    err = _err(capsys)
    assert err.startswith("contactkit: error: bad override for job ingest: Could not override 'ray.adress'.")
    assert "Key 'adress' is not in struct" in err and "+ray.adress=h:1" in err
    assert "(did you mean ray.address?)" in err
    assert cli(["pipeline", "run", "contact_dynamics", "raw=RAW", "out=OUT", "sample.horizon=2"]) == 2
    err = _err(capsys)
    assert "Key 'sample' is not in struct" in err and "(did you mean samples.horizon?)" in err
    assert cli(["pipeline", "run", "ingest", "raw=RAW", "out=OUT", "executor=slurm"]) == 2
    err = _err(capsys)
    assert "Could not find 'executor/slurm'" in err and "local" in err and "ray" in err
    assert cli(["pipeline", "run", "shear", "out=OUT"]) == 2
    assert _err(capsys).endswith("raw=… is required (e.g. contactkit pipeline run shear raw=DIR out=DIR)")


def test_train_override_errors_go_through_the_same_compose(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli(["train", "fit", "data=/nowhere", "optim.l=0.1"]) == 2
    err = _err(capsys)
    assert err.startswith("contactkit: error: bad override: Could not override 'optim.l'.")
    assert "Key 'l' is not in struct" in err and "(did you mean optim.lr?)" in err
    assert cli(["train", "fit", "model=contact_dynamics"]) == 2
    assert _err(capsys).endswith("data=… is required")
