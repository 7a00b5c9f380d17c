"""``contactkit sim push``: the ``fem_push_generate`` job, one push/pivot per unit, resumable, failed
episodes quarantined with their reasons while the others complete (real Drake, the smallest sponge).

Of five episodes, three fail three ways: a per-episode setting Drake would abort on (refused before Drake
starts), a pivot that topples the block (a tight ``max_tilt`` on a tall, grippy block) and a sponge so soft
(E = 1 Pa) that the simulation diverges. A Drake abort in its forked child is tested in test_fem_push.py."""

from __future__ import annotations

import json
import re

import pytest

from contactkit.cli import main
from contactkit.errors import ContactkitError
from contactkit.pipeline import jobs

#: 8-vertex sponge, one rectangle, 2 actions: each episode a few seconds of Drake.
TINY = ["+generate_push.push.cells=1", "+generate_push.push.max_actions=2"]
#: Episode 2: refused before Drake; 3 (a pivot): topples; 4: diverges.
FAILING = ["+generate_push.per_push.2.poissons_ratio=0.5",
           "+generate_push.per_push.3.max_tilt=0.02", "+generate_push.per_push.3.friction_range=[0.75,0.8]",
           "+generate_push.per_push.3.height_range=[0.14,0.15]", "+generate_push.per_push.3.width_range=[0.05,0.055]",
           "+generate_push.per_push.4.youngs_modulus=1.0"]


def test_sim_push_writes_resumes_and_quarantines_one_episode(tmp_path, capsys):
    raw = tmp_path / "raw"
    argv = ["sim", "push", "--out", str(raw), "--episodes", "5", "--shape", "rectangle", "--primitive", "all",
            "--workers", "0", *TINY, *FAILING]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "wrote 2 push/pivot episodes" in out and "3 quarantined" in out
    eps = sorted(p.name for p in raw.iterdir() if p.is_dir() and (p / "episode.yaml").is_file())
    assert eps == ["push_00000", "push_00001"]
    import yaml

    metas = [yaml.safe_load((raw / e / "episode.yaml").read_text()) for e in eps]
    assert [m["kind"] for m in metas] == ["fem_push", "fem_push"]
    assert [m["policy"]["primitive"] for m in metas] == ["push", "pivot"]  # all: alternating
    assert {m["object"]["shape"] for m in metas} == {"rectangle"}
    errors = {e["episode"]: e["reason"] for e in map(json.loads, (raw / "errors.jsonl").read_text().splitlines())}
    assert sorted(errors) == ["push_00002", "push_00003", "push_00004"]
    assert "poissons_ratio must lie in (-1, 0.5)" in errors["push_00002"]
    assert re.search(r"push_00003: block toppled at step \d \(tilt [\d.]+ deg, max_tilt 1.1", errors["push_00003"])
    assert re.search(r"push_00004: simulation diverged at step \d \(a sponge vertex is [\d.]+ mm from the sponge "
                     r"centre\)", errors["push_00004"])
    assert all("\n" not in r for r in errors.values())
    assert not list(raw.glob(".tmp-*")) and not (raw / "push_00003").exists() and not (raw / "push_00004").exists()

    # Run again: nothing committed is simulated again; the quarantined one is kept as failed.
    before = {e: (raw / e / "fem" / "steps.npz").stat().st_mtime_ns for e in eps}
    rep = jobs.run("fem_push_generate", [f"out={raw}", "generate_push.episodes=5", "workers=0",
                                          "generate_push.push.shapes=[rectangle]", *TINY, *FAILING])
    (stage,) = rep.stages
    assert stage.succeeded == 0 and stage.skipped == 2 and stage.kept == 3
    assert before == {e: (raw / e / "fem" / "steps.npz").stat().st_mtime_ns for e in eps}

    # Another range into the same folder (generate_push.start): the first range's quarantined episodes
    # stay listed, and stay quarantined when that range runs again (nothing is simulated twice).
    base = [f"out={raw}", "workers=0", "generate_push.push.shapes=[rectangle]", *TINY, *FAILING]
    rep = jobs.run("fem_push_generate", [*base, "generate_push.episodes=1", "generate_push.start=5"])
    assert rep.stages[0].succeeded == 1 and (raw / "push_00005" / "episode.yaml").is_file()
    listed = {e["episode"] for e in map(json.loads, (raw / "errors.jsonl").read_text().splitlines())}
    assert listed == {"push_00002", "push_00003", "push_00004"}
    (stage,) = jobs.run("fem_push_generate", [*base, "generate_push.episodes=5"]).stages
    assert stage.succeeded == 0 and stage.skipped == 2 and stage.kept == 3


def test_bad_shared_settings_fail_the_job_before_drake(tmp_path, capsys):
    with pytest.raises(ContactkitError, match=r"poissons_ratio must lie in \(-1, 0.5\)"):
        jobs.run("fem_push_generate", [f"out={tmp_path}", "workers=0", "+generate_push.push.poissons_ratio=0.6"])
    assert not list(tmp_path.glob("push_*"))  # no episode simulated
    with pytest.raises(SystemExit) as exit_:
        main(["sim", "push", "--out", str(tmp_path), "--shape", "hexagon"])
    assert exit_.value.code == 2 and "invalid choice: 'hexagon'" in capsys.readouterr().err
