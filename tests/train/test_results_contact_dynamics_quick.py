"""``results_contact_dynamics`` under the protocol: the layout (fresh test episodes, the old test split as dev,
the thesis's three-tool setting), the plan, the figures and bars on made-up evaluations, the page writer (its
template, hand-written section kept), and ``--quick`` end to end (slow: real spatula episodes, both real
pipelines, real fits of every row and seed, the real closed loop), then the page's checks on its runs."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pytest

from contactkit.datasets.splits import DEFAULT_FRACTIONS, assign_split
from contactkit.results import contact_dynamics as cd
from contactkit.results import contact_dynamics_closed_loop, contact_dynamics_offsets, contact_dynamics_vs_truth
from contactkit.results import pages
from contactkit.sim.spatula import HOLDOUT_TOOLS, OUTSIDE_TOOLS, THESIS_TOOLS, TRAINING_TOOLS


def test_the_fresh_episodes_are_test_and_the_old_test_split_is_dev():
    p = cd.PRESETS["cpu"]
    main, fresh = cd.episodes_of(p, "main"), cd.episodes_of(p, "fresh")
    assert len(main) == 480 and len(fresh) == 117 and not {e for e, _ in main} & {e for e, _ in fresh}
    assert {t for _, t in fresh} == {*TRAINING_TOOLS, *HOLDOUT_TOOLS, *OUTSIDE_TOOLS}
    span = cd.layout(p, "span")
    tool = dict(main + fresh)
    assert {tool[e] for e in span["holdout"]["test_unseen"]} == set(HOLDOUT_TOOLS)
    assert {tool[e] for e in span["holdout"]["test_outside"]} == set(OUTSIDE_TOOLS)
    assert {tool[e] for e in span["holdout"]["test"]} == set(TRAINING_TOOLS)
    fresh_ids = {e for e, _ in fresh}
    assert set(span["holdout"]["test"]) | set(span["holdout"]["test_unseen"]) | set(span["holdout"]["test_outside"]) \
        == fresh_ids
    assert {tool[e] for e in span["holdout"]["dev_unseen"]} == set(HOLDOUT_TOOLS)
    assert not set(span["holdout"]["dev_unseen"]) & fresh_ids
    # the main episodes hashed with the new fractions land where the old split put them, its test now dev
    new = {**{k: v for k, v in p["fractions"].items() if k != "dev"}, "test": 0.0, "dev": p["fractions"]["dev"]}
    for eid, t in main:
        if t in TRAINING_TOOLS:
            old = assign_split(eid, DEFAULT_FRACTIONS)
            assert assign_split(eid, new) == {"test": "dev"}.get(old, old)
    # the thesis setting: the main episodes of a-c only; its unseen tools' fresh episodes, no e-h ones
    thesis = cd.layout(p, "thesis")
    held = {e for v in thesis["holdout"].values() for e in v}
    assert {tool[e] for e in set(thesis["episodes"]) - held} == set(THESIS_TOOLS)
    assert {tool[e] for e in thesis["holdout"]["test"]} == set(THESIS_TOOLS)
    assert "dev_unseen" not in thesis["holdout"]


def test_the_plan_runs_every_row_and_seed_and_fits_the_three_hour_budget(tmp_path):
    p = cd.PRESETS["cpu"]
    lines = cd.plan(p, tmp_path)
    fits = [ln for ln in lines if ln.startswith("contactkit train fit")]
    # 4 main rows and ours in the thesis setting x 3 seeds, 3 ladder rows x 1 seed
    assert len(fits) == 5 * 3 + 3 and all("trainer.max_time=00:00:14:00" in ln for ln in fits)
    assert sum("model.variant=no_offset" in ln for ln in fits) == 3
    assert sum(f"data={tmp_path}/thesis/out/datasets/contact_dynamics" in ln for ln in fits) == 3
    assert sum(ln.startswith("contactkit sim spatula") for ln in lines) == 2
    assert sum(ln.startswith("contactkit pipeline run contact_dynamics") for ln in lines) == 2
    assert "--seed 32" in lines[-1] and lines[-1].endswith(" rigid")
    # two fits at a time at the preset's minutes: under the 3 hours with an hour for the rest
    assert -(-len(fits) // 2) * p["train_minutes"] <= 180 - 40
    # ours is cd_cpu; A.1 undoes every addition; the ladder adds them back one group at a time
    assert cd.row_overrides("ours") == [] and "model.table_state=false" in cd.row_overrides("a1")
    ladder = [cd.ROWS[r][1] for r in cd.LADDER[1:-1]]
    assert all(a == b[:len(a)] and len(b) == len(a) + 1 for a, b in zip(ladder, ladder[1:]))
    assert {cd.scored_splits(r) for r in cd.LADDER[1:-1]} == {("dev", "dev_unseen")}


def test_the_sim_verb_generates_an_outside_tool_and_resumes(tmp_path):
    from contactkit.cli import main

    argv = ["sim", "spatula", "--out", str(tmp_path), "--episodes", "2", "--seed", "5", "--steps", "2",
            "--tools", "spatula_i,spatula_a"]
    assert main(argv) == 0
    tools = {e.name: json.loads((e / "truth" / "tool.json").read_text())["name"] for e in tmp_path.iterdir()}
    assert tools == {"spatula_s5_00000": "spatula_i", "spatula_s5_00001": "spatula_a"}
    first = (tmp_path / "spatula_s5_00000" / "log.mcap").read_bytes()
    (tmp_path / "spatula_s5_00001" / "episode.yaml").unlink()  # a killed run's half-written episode
    assert main([*argv, "--resume"]) == 0
    assert (tmp_path / "spatula_s5_00000" / "log.mcap").read_bytes() == first
    assert (tmp_path / "spatula_s5_00001" / "episode.yaml").is_file()


def _metrics(line: float, acc: float) -> dict:
    return {"per_step": [{"step": s, "balanced_accuracy": acc - 0.01 * s, "line_error_mm": line + s,
                          "force_error_N": 0.3, "torque_error_Nm": 0.03} for s in range(4)]}


def _evals() -> dict:
    """ours 2.0/3.0 mm at step 0 (acc 0.97/0.96), A.1 6/8 mm (0.9), no offset 4/4.5, rigid 15 (one value)."""
    ev: dict = {}
    for row, per_seed in (("ours", ((2.0, 0.97), (3.0, 0.96))), ("a1", ((6.0, 0.9), (8.0, 0.9))),
                          ("ours_no_offset", ((4.0, 0.95), (4.5, 0.95))), ("ours_vision_only", ((3.5, 0.95),)),
                          ("ours_thesis_tools", ((5.0, 0.9), (7.0, 0.9)))):
        for split in ("test", "test_unseen", "dev"):
            ev.setdefault(row, {})[split] = {s: _metrics(*v) for s, v in enumerate(per_seed)}
    ev["a1_norm"] = {"dev": {0: _metrics(5.0, 0.93)}}
    ev["rigid"] = {split: {0: _metrics(15.0, 0.9)} for split in ("test", "test_unseen", "dev")}
    return ev


def _closed() -> list[dict]:
    table = [{"model": f"{row}_seed{s}", "tool": tool, "trajectory": "tilted", "mean_iou": v}
             for row, vals in (("ours", (0.3, 0.4)), ("a1", (0.1, 0.2)), ("ours_thesis_tools", (0.05, 0.1)))
             for s, v in enumerate(vals) for tool in ("spatula_a", "spatula_d")]
    table += [{"model": "rigid", "tool": t, "trajectory": "tilted", "mean_iou": 0.12} for t in ("spatula_a", "spatula_d")]
    return cd.closed_loop_rows(table)


def test_rows_and_bars_follow_the_protocol():
    rows = cd.collect_rows(_evals())
    r = cd.find(rows, "ours", "test", 3, "line_error_mm")
    assert r["values"] == [5.0, 6.0] and r["mean"] == pytest.approx(5.5) and r["spread"] == pytest.approx(0.5)
    text = "\n".join(cd.bars(rows, _closed()))
    lines = text.splitlines()
    ours_line = next(ln for ln in lines if ln.startswith("- ours (") and "line error" in ln)
    # steps 0-2 met by the mean (2.5, 3.5, 4.5), step 3 missed (5.5): the bar is missed at every step
    assert "**missed**" in ours_line and "step 0 2.50 ± 0.50: met by 2.50 (worst seed clears by 2.00)" in ours_line
    assert "step 3 5.50 ± 0.50: missed by 0.50" in ours_line
    acc = next(ln for ln in lines if ln.startswith("- ours (") and "balanced accuracy" in ln)
    assert "step 3 0.935" in acc and "**missed**" in acc
    order = next(ln for ln in lines if "ours below ours_no_offset" in ln)
    assert "step 0 holds (2.50 vs 4.25)" in order and "**holds**" in order  # ranges 2-3 and 4-4.5 apart
    assert "ours_no_offset below rigid at every step with the seed ranges apart (test): **holds**" in text
    cl = next(ln for ln in lines if "closed loop" in ln and "spatula_d" in ln and lines and "ours (" in ln)
    assert "0.350 ± 0.050 vs rigid 0.120: **met by 0.230 (worst seed clears by 0.180)**" in cl
    thesis = next(ln for ln in lines if "closed loop" in ln and "thesis's three tools" in ln)
    assert "**missed by 0.045 (worst seed misses by 0.070)**" in thesis
    assert not any("spatula_a" in ln for ln in lines if "closed loop" in ln)  # the bar is on the unseen tool


def _write(tmp_path: Path, evals: dict) -> Path:
    rows = cd.collect_rows(evals)
    doc = tmp_path / "page" / "contact_dynamics.md"
    figs = doc.with_suffix("")
    figs.mkdir(parents=True)
    closed = _closed()
    cd.plot_open_loop(rows, "test", ("ours", "a1", "rigid"), figs / "open_loop_test.png")
    cd.plot_closed_loop(closed, figs / "closed_loop_iou.png")
    sizes = {"generations": {n: {"seed": cd.GENERATIONS[n][0], "planned": 3, "written": 3, "tools": {"spatula_a": 3}}
                             for n in cd.GENERATIONS},
             "splits": {"span": {"train": {"windows": 90, "episodes": 9}, "test": {"windows": 10, "episodes": 1}},
                        "thesis": {"train": {"windows": 30, "episodes": 3}}}}
    cd.write_doc(doc, argparse.Namespace(quick=False, preset="cpu"), cd.PRESETS["cpu"], tmp_path / "w", rows, closed,
                 sizes, {"generate": 400.0, "train": 7000.0}, {"ours_seed0": {"epochs": 20, "steps": 99,
                                                                              "best_val": 1.5, "seconds": 800.0}}, figs)
    return doc


def test_the_page_follows_its_template_and_keeps_its_reading(tmp_path):
    doc = _write(tmp_path, _evals())
    page = doc.read_text()
    figures = json.loads((doc.parent / "figures" / "contact_dynamics.json").read_text())["page"]
    assert pages.render(pages.template_path("contact_dynamics").read_text(), figures,
                        pages.hand_sections(page)) == page
    assert "| ours (A.1 + table plane" in figures["open_loop_per_horizon_step_fig_3_3"]
    assert "spatula_i | length 0.135 ∉ [0.07, 0.12] | extrapolation |" in figures["data"]
    assert "| span | spatula_a, spatula_b, spatula_c, spatula_e" in figures["data"]
    assert "| a1_norm | span | A1 + NORM | 0 | dev, dev_unseen |" in figures["training"]
    assert "| all steps | 123.3 min (bar: 3 hours) |" in figures["times"]
    doc.write_text(page.replace(pages.HAND_END, "Our reading.\n" + pages.HAND_END))
    ev = _evals()
    ev["ours"]["test"][0] = _metrics(1.0, 0.99)
    _write_again = cd.write_doc
    rows = cd.collect_rows(ev)
    _write_again(doc, argparse.Namespace(quick=False, preset="cpu"), cd.PRESETS["cpu"], tmp_path / "w", rows,
                 _closed(), {"generations": {}, "splits": {}}, {}, {}, doc.with_suffix(""))
    again = doc.read_text()
    assert "Our reading.\n" in again and "2.00 ± 1.00" in again


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    work, out = tmp_path_factory.mktemp("cd_quick"), tmp_path_factory.mktemp("cd_page")
    assert cd.main(["--quick", "--work", str(work), "--out", str(out)]) == 0
    return work, out


@pytest.mark.slow  # the page end to end on tiny data (about a minute): make test-slow
def test_the_quick_run_writes_its_page_from_real_fits_of_every_row_and_seed(quick):
    work, out = quick
    page = (out / "contact_dynamics.md").read_text()
    figures = json.loads((out / "figures" / "contact_dynamics.json").read_text())["page"]
    assert pages.render(pages.template_path("contact_dynamics").read_text(), figures, pages.hand_sections(page)) == page
    res = json.loads((out / "contact_dynamics" / "results.json").read_text())
    p = cd.PRESETS["quick"]
    assert set(res["fits"]) == {cd.run_name(r, s) for r in cd.ROWS for s in cd.row_seeds(p, r)}
    # the ladder is never scored on a test split; the main rows are, with every seed
    assert not [r for r in res["rows"] if r["row"] in cd.LADDER[1:-1] and r["split"].startswith("test")]
    r = cd.find(res["rows"], "ours", "test", 1, "line_error_mm")
    assert r is not None and r["n"] == 2 and all(math.isfinite(v) for v in r["values"])
    assert {r["row"] for r in res["closed_loop"]} == {*cd.CLOSED_LOOP_ROWS, "rigid"}
    # the thesis setting's data holds no episode of the tools it does not train on but its unseen ones
    man = json.loads((work / "thesis" / "out" / "datasets" / "contact_dynamics" / "manifest.json").read_text())
    assert man["splits"]["train"]["episodes"] > 0 and man["splits"]["test_outside"]["episodes"] == 1
    assert (out / "contact_dynamics" / "closed_loop_iou.png").is_file()


@pytest.mark.slow  # reuses the quick run above
def test_a_rerun_trains_and_scores_nothing_again_and_keeps_the_reading(quick):
    work, out = quick
    ckpts = {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/checkpoint.pt")}
    scores = {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/scores/*.json")}
    assert scores
    page = out / "contact_dynamics.md"
    page.write_text(page.read_text().replace(pages.HAND_END, "Kept.\n" + pages.HAND_END))
    assert cd.main(["--quick", "--work", str(work), "--out", str(out)]) == 0
    assert {p: p.stat().st_mtime_ns for p in ckpts} == ckpts and {p: p.stat().st_mtime_ns for p in scores} == scores
    assert "Kept.\n" in page.read_text()


@pytest.mark.slow  # reuses the quick run above
def test_the_pages_checks_run_on_the_quick_runs(quick, capsys):
    work, _ = quick
    ours = str(work / "runs" / "ours_seed0")
    made = work  # ours' setting: W/raw and W/out
    assert contact_dynamics_vs_truth.main(["--work", str(made), "--split", "val", ours]) == 0
    scored = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert scored["model_vs_truth_mm"] and all(math.isfinite(x) for x in scored["model_vs_truth_mm"])
    assert contact_dynamics_offsets.main(["--work", str(made), "--split", "val", ours]) == 0
    printed = capsys.readouterr().out
    assert "its own offsets" in printed and "balanced acc at 0.5" in printed
    data = made / "out" / "datasets" / "contact_dynamics"
    assert contact_dynamics_closed_loop.main(["--data", str(data), "--kinds", "tilted", "--tools", "spatula_a",
                                              "--runs", "1", "--max-steps", "1", ours, "rigid"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert {r["model"] for r in rows} == {ours, "rigid"} and all(0.0 <= r["mean_iou"] <= 1.0 for r in rows)


@pytest.mark.slow  # reuses the quick run above
def test_an_episode_the_layout_does_not_name_stops_the_run(quick, capsys):
    import shutil

    work, out = quick
    stray = work / "raw" / "spatula_s9_00000"
    shutil.copytree(work / "raw" / "spatula_s0_00000", stray)
    try:
        assert cd.main(["--quick", "--work", str(work), "--out", str(out)]) == 1
        assert "1 episode(s) the layout does not name (spatula_s9_00000)" in capsys.readouterr().err
    finally:
        shutil.rmtree(stray)


def test_a_half_trained_run_resumes_from_its_last_epoch(dataset, tmp_path, capsys):
    """train_runs on a run an interrupted call left without checkpoint.pt: it resumes (resume=last) and trains
    only the epochs left, not all of them again."""
    from contactkit.results.runs import train_runs
    from contactkit.train.checkpoint import load_checkpoint

    run = tmp_path / "run"
    over = [f"data={dataset}", "experiment=cd_cpu", "model.n_points=64", "logger=csv", "eval_after_fit=false",
            "trainer.enable_progress_bar=false", *cd.PRESETS["quick"]["model"]]
    train_runs([(run, [*over, "trainer.max_epochs=1"])], in_process=True)
    assert load_checkpoint(run / "checkpoint.pt")["train"]["epochs"] == 1
    first = (run / "lightning" / "last.ckpt").stat().st_mtime_ns
    (run / "checkpoint.pt").unlink()  # as if the call had been killed before the fit wrote it
    train_runs([(run, [*over, "trainer.max_epochs=2"])], in_process=True)
    train = load_checkpoint(run / "checkpoint.pt")["train"]
    assert train["epochs"] == 2 and (run / "lightning" / "last.ckpt").stat().st_mtime_ns > first
    assert "resuming run from its last epoch" in capsys.readouterr().out
    # epoch 0 was trained once: the second call went on from it (a fresh start would log epoch 0 again)
    rows = [line.split(",") for f in (run / "csv").rglob("metrics.csv") for line in f.read_text().splitlines()[1:]]
    train_rows = [r for r in rows if r[2]]  # the rows with a train/loss
    assert sorted(r[0] for r in train_rows) == ["0", "1"]
