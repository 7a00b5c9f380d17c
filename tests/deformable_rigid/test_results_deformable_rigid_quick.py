"""``results_deformable_rigid --quick`` end to end (real Drake episodes of the fixed layout, the real job with
the split by episode id, real fits of both variants and two seeds, the test evaluation, force tracking in
Drake): page, figures JSON, results JSON and plots; a rewrite keeps the hand-written reading and trains
nothing again. The page writer and the bars on made-up rows."""

from __future__ import annotations

import json
import math

import pytest

from contactkit.results import deformable_rigid as dr
from contactkit.results import pages
from contactkit.results.runs import ROOT


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    pytest.importorskip("pydrake")
    pytest.importorskip("open3d")
    work, out = tmp_path_factory.mktemp("dr_quick"), tmp_path_factory.mktemp("dr_page")
    assert dr.main(["--quick", "--work", str(work), "--out", str(out)]) == 0
    return work, out


@pytest.mark.slow  # the page end to end on tiny data (about 50 s of CPU): make test-slow
def test_the_layout_gives_the_planned_ids_and_splits(quick):
    work, _ = quick
    raw = work / "raw"
    p = dr.PRESETS["quick"]
    for split in dr.SPLITS:
        for i in dr.episode_ids(split, 0, p["episodes"][split]):
            assert (raw / i / "episode.yaml").is_file(), i
    assert dr.episode_ids("test", 2, 2) == ["push_28000", "push_28001"]
    manifest = json.loads((work / "out" / "datasets" / "deformable_rigid" / "manifest.json").read_text())
    split = manifest["provenance"]["config"]["samples"]["split"]
    assert split["holdout_by"] == "episode_id" and split["holdout"]["test"] == ["push_08000", "push_08001"]
    assert split["holdout"]["val"] == ["push_05000"]
    assert {k: v["episodes"] for k, v in manifest["splits"].items() if v["episodes"]} == {"train": 2, "val": 1,
                                                                                           "test": 2}


@pytest.mark.slow  # the page end to end on tiny data (about 50 s of CPU): make test-slow
def test_the_quick_run_writes_its_page_figures_and_plots(quick):
    work, out = quick
    page = (out / "deformable_rigid.md").read_text()
    figures = json.loads((out / "figures" / "deformable_rigid.json").read_text())["page"]
    tmpl = pages.template_path("deformable_rigid").read_text()
    assert pages.render(tmpl, figures, pages.hand_sections(page)) == page
    assert "--quick" in figures["intro"] and "seed 530 was never used" in figures["data"]
    res = json.loads((out / "deformable_rigid" / "results.json").read_text())
    assert res["seeds"] == [0, 1]
    rows = res["rows"]
    for model, metric in (("cqp", "position"), ("mlp", "position"), ("rigid", "position"), ("cqp", "table_force"),
                          ("mlp", "table_force"), ("floor_centroid", "table_force"), ("floor_cop", "table_force")):
        for step in (1, 2, 3, 4, "mean"):
            r = dr.find(rows, model, metric, "all", step)
            assert r is not None and isinstance(r["mean"], float) and math.isfinite(r["mean"]), (model, metric, step)
            assert len(r["seeds"]) == (2 if model in dr.ENVS else 1)
    # the seeds' runs differ (two fits), and their mean is the row's
    r = dr.find(rows, "cqp", "tool_point")
    assert len(set(r["seeds"].values())) == 2 and r["mean"] == pytest.approx(sum(r["seeds"].values()) / 2)
    # the floor is the QP on Drake's truth: far below a one-epoch model's error
    assert dr.find(rows, "floor_centroid", "table_net")["mean"] < 0.05
    assert res["force_tracking"]["trials"] == 1 and res["force_tracking"]["steps"] == 2
    for png in ("horizon.png", "groups.png", "force_tracking.png"):
        assert (out / "deformable_rigid" / png).stat().st_size > 1000, png
    assert "tool contact point error below 6 mm" in figures["bars_of_the_issue"]
    assert "| greedy |" in figures["force_tracking"]
    assert str(work) not in page  # the work folder is W on the page


@pytest.mark.slow  # the page end to end on tiny data (about 50 s of CPU): make test-slow
def test_a_second_write_keeps_the_edited_reading_and_trains_nothing_again(quick):
    work, out = quick
    page = out / "deformable_rigid.md"
    stamps = {p: p.stat().st_mtime for p in (work / "runs").glob("*/checkpoint.pt")}
    assert len(stamps) == 4
    edited = "- read by hand: the quick run means nothing   \n"
    text = page.read_text()
    start = text.index(pages.HAND_START) + len(pages.HAND_START) + 1
    page.write_text(text[:start] + edited + text[start:])
    assert dr.main(["--quick", "--work", str(work), "--out", str(out)]) == 0
    assert pages.hand_sections(page.read_text()) == [edited]
    assert {p: p.stat().st_mtime for p in stamps} == stamps


def _metrics(offset: float) -> dict:
    keys = {"tool_point_error_mm": 5.0, "tool_force_error_N": 0.1, "block_position_error_mm": 0.5,
            "block_rotation_error_deg": 0.2, "rigid_block_position_error_mm": 1.0, "rigid_block_rotation_error_deg": 1.0,
            "cqp_table_force_error_N": 0.05, "cqp_table_net_force_error_N": 0.1,
            "mlp_table_force_error_N": 0.09, "mlp_table_net_force_error_N": 0.2,
            "floor_cqp_table_force_error_N": 0.01, "floor_cqp_table_net_force_error_N": 0.01,
            "floor_cqp_cop_table_force_error_N": 0.005, "floor_cqp_cop_table_net_force_error_N": 0.005}

    def block():
        return {"windows": 3, "per_step": [{"step": t, **{k: v + offset * t for k, v in keys.items()}}
                                           for t in (1, 2, 3, 4)],
                "mean_steps_1_3": {k: v + 2 * offset for k, v in keys.items()}}

    return {**block(), "groups": {g: block() for g in dr.GROUPS if g}}


def test_bars_on_made_up_rows_name_the_worst_seed():
    evals = {"cqp": {0: _metrics(0.0), 1: _metrics(0.1)}, "mlp": {0: _metrics(0.0), 1: _metrics(0.0)}}
    # seed 1 of ours has block errors 0.5 + 0.1 t: above Rigid's 1.0 from step 5 on, below at 1..4
    rows = dr.collect_rows(evals)
    ft = {"trials": 2, "mean_error_N": {"greedy": 0.3, "fixed": 0.5}, "trials_greedy_lower": 2}
    text = "\n".join(dr.bars(rows, ft, mean_tool_force=3.0, seeds=(0, 1)))
    assert "block position error below Rigid at every step, for push and for pivot: met" in text
    assert "worst seed 1" in text and "step 4" in text
    # CQP seed 1 at step 4 is 0.05 + 0.4 = 0.45 N against the MLP's 0.09 N: the seed ranges overlap, missed
    assert "CQP table-force error below the MLP head's at every step, seed ranges apart: **missed**" in text
    assert "step 4: CQP 0.250 ± 0.200 vs MLP 0.090 ± 0.000 N (overlapping)" in text
    # 10 % of 3 N is 0.3 N > 0.2 N: that bar applies; the seed mean (0.1 + 0.3) / 2 = 0.2 N meets it, seed 1's
    # 0.3 N is not below it (PROTOCOL.md: met by the mean, the worst seed's margin beside)
    assert "10 % of the test split's mean tool force 3.000 N, i.e. 0.300 N" in text
    assert "seed mean: met — 0.200 ± 0.100 N, met by 0.100 (worst seed misses by 0.000) N" in text
    assert "force tracking" in text and "greedy 0.300 N vs fixed 0.500 N" in text
    r = dr.find(rows, "cqp", "tool_point")
    assert r["seeds"] == {"0": 5.0, "1": pytest.approx(5.2)} and r["worst"] == pytest.approx(5.2)
    assert dr.fmt(r, 2) == "5.10 ± 0.10"


def test_the_plan_lists_the_layout_and_every_run():
    lines = dr.plan(dr.PRESETS["small"], ROOT / "W")
    gen = [x for x in lines if x.startswith("contactkit sim push")]
    assert len(gen) == 9
    assert any("--episodes 16 --shape triangle --primitive all --seed 510" in x and "generate_push.start=10000" in x
               for x in gen)
    assert any("--episodes 8 --shape pentagon --primitive all --seed 530" in x and "generate_push.start=28000" in x
               for x in gen)
    fits = [x for x in lines if x.startswith("contactkit train fit")]
    assert len(fits) == 6 and all("trainer.max_time=00:00:06:00" in x for x in fits)
    pipe = next(x for x in lines if x.startswith("contactkit pipeline run"))
    assert "push_25003" in pipe and "push_28007" in pipe and "push_08008" not in pipe
