"""``contactkit sim push``: the ``fem_push_generate`` job, one push/pivot per unit, resumable, a failed
episode quarantined while the others complete (real Drake, the smallest sponge)."""

from __future__ import annotations

import json

import pytest

from contactkit.cli import main
from contactkit.errors import ContactkitError
from contactkit.pipeline import jobs

#: 8-vertex sponge, one rectangle, 2 actions: each episode a few seconds of Drake.
TINY = ["+generate_push.push.cells=1", "+generate_push.push.max_actions=2"]


def test_sim_push_writes_resumes_and_quarantines_one_episode(tmp_path, capsys):
    raw = tmp_path / "raw"
    argv = ["sim", "push", "--out", str(raw), "--episodes", "3", "--shape", "rectangle", "--primitive", "all",
            "--workers", "0", *TINY, "+generate_push.per_push.2.poissons_ratio=0.5"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "wrote 2 push/pivot episodes" in out and "1 quarantined" in out
    eps = sorted(p.name for p in raw.iterdir() if p.is_dir() and (p / "episode.yaml").is_file())
    assert eps == ["push_00000", "push_00001"]
    import yaml

    metas = [yaml.safe_load((raw / e / "episode.yaml").read_text()) for e in eps]
    assert [m["kind"] for m in metas] == ["fem_push", "fem_push"]
    assert [m["policy"]["primitive"] for m in metas] == ["push", "pivot"]  # all: alternating
    assert {m["object"]["shape"] for m in metas} == {"rectangle"}
    errors = [json.loads(line) for line in (raw / "errors.jsonl").read_text().splitlines()]
    assert [e["episode"] for e in errors] == ["push_00002"] and "poissons_ratio" in errors[0]["reason"]

    # Run again: nothing committed is simulated again; the quarantined one is kept as failed.
    before = {e: (raw / e / "fem" / "steps.npz").stat().st_mtime_ns for e in eps}
    rep = jobs.run("fem_push_generate", [f"out={raw}", "generate_push.episodes=3", "workers=0",
                                          "generate_push.push.shapes=[rectangle]", *TINY,
                                          "+generate_push.per_push.2.poissons_ratio=0.5"])
    (stage,) = rep.stages
    assert stage.succeeded == 0 and stage.skipped == 2 and stage.kept == 1
    assert before == {e: (raw / e / "fem" / "steps.npz").stat().st_mtime_ns for e in eps}


def test_bad_shared_settings_fail_the_job_before_drake(tmp_path, capsys):
    with pytest.raises(ContactkitError, match=r"poissons_ratio must lie in \(-1, 0.5\)"):
        jobs.run("fem_push_generate", [f"out={tmp_path}", "workers=0", "+generate_push.push.poissons_ratio=0.6"])
    assert not list(tmp_path.glob("push_*"))  # no episode simulated
    with pytest.raises(SystemExit) as exit_:
        main(["sim", "push", "--out", str(tmp_path), "--shape", "hexagon"])
    assert exit_.value.code == 2 and "invalid choice: 'hexagon'" in capsys.readouterr().err
