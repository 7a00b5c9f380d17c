"""``results_contact_dynamics --quick`` end to end on the train tests' tiny dataset (real shards, real fits, the
real closed loop), and the checks the page names on its runs: page, figures and a kept hand-written reading."""

from __future__ import annotations

import json
import math

import pytest

from contactkit.results import contact_dynamics, contact_dynamics_closed_loop, contact_dynamics_offsets
from contactkit.results import contact_dynamics_vs_truth, pages


@pytest.fixture(scope="module")
def quick(dataset, tmp_path_factory):
    """(work folder, page folder) of one --quick run that reads the session's tiny dataset (its raw/ and out/)."""
    made = dataset.parent.parent.parent
    work, out = tmp_path_factory.mktemp("cd_quick"), tmp_path_factory.mktemp("cd_page")
    assert contact_dynamics.main(["--quick", "--data", str(made), "--work", str(work), "--out", str(out)]) == 0
    return made, work, out


def _numbers(text: str) -> list[float]:
    import re

    return [float(x) for x in re.findall(r"(?<![\w.])-?\d+\.\d+", text)]


def test_the_quick_run_writes_its_page_figures_and_plots(quick):
    _, work, out = quick
    page = (out / "contact_dynamics.md").read_text()
    figures = json.loads((out / "figures" / "contact_dynamics.json").read_text())["page"]
    assert set(figures) == {"intro", "data", "bars_of_the_issue", "open_loop_per_horizon_step_fig_3_3",
                            "closed_loop_swept_area_iou_fig_3_6"}
    tmpl = pages.template_path("contact_dynamics").read_text()
    assert pages.render(tmpl, figures, pages.hand_sections(page)) == page
    assert "--quick" in figures["intro"] and "| full | 0 |" in figures["open_loop_per_horizon_step_fig_3_3"]
    assert "| rigid | spatula_a | tilted |" in figures["closed_loop_swept_area_iou_fig_3_6"]
    nums = _numbers(figures["open_loop_per_horizon_step_fig_3_3"] + figures["closed_loop_swept_area_iou_fig_3_6"])
    assert nums and all(math.isfinite(x) for x in nums)
    assert (out / "contact_dynamics" / "closed_loop_iou.png").is_file()
    assert sorted(p.name for p in (work / "runs").iterdir()) == ["full", "no_offset", "vision_only"]
    assert not (work / "raw").exists()  # --data: the dataset's episodes were read, not made again


def test_a_second_write_keeps_the_edited_reading(quick):
    made, work, out = quick
    page = out / "contact_dynamics.md"
    edited = "- read by hand: the tiny run means nothing   \n"
    text = page.read_text()
    start = text.index(pages.HAND_START) + len(pages.HAND_START) + 1
    page.write_text(text[:start] + edited + text[start:])
    # --reuse: the runs' weights are loaded, not trained again
    assert contact_dynamics.main(["--quick", "--reuse", "--data", str(made), "--work", str(work),
                                  "--out", str(out), "--seed", "1"]) == 0
    again = page.read_text()
    assert pages.hand_sections(again) == [edited]
    assert json.loads((out / "figures" / "contact_dynamics.json").read_text())["page"]["intro"] in again


def test_the_pages_checks_run_on_the_quick_runs(quick, capsys):
    made, work, _ = quick
    full = str(work / "runs" / "full")
    assert contact_dynamics_vs_truth.main(["--work", str(made), "--split", "val", full]) == 0
    scored = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert scored["model_vs_truth_mm"] and all(math.isfinite(x) for x in scored["model_vs_truth_mm"])
    assert contact_dynamics_offsets.main(["--work", str(made), "--split", "val", full]) == 0
    printed = capsys.readouterr().out
    assert "its own offsets" in printed and "balanced acc at 0.5" in printed
    data = made / "out" / "datasets" / "contact_dynamics"
    assert contact_dynamics_closed_loop.main(["--data", str(data), "--kinds", "tilted", "--tools", "spatula_a",
                                              "--runs", "1", "--max-steps", "1", full, "rigid"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert {r["model"] for r in rows} == {full, "rigid"} and all(0.0 <= r["mean_iou"] <= 1.0 for r in rows)
