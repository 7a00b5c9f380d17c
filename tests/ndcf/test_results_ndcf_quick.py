"""The chapter IV results scripts' ``--quick`` modes end to end on real tiny data: ``results_ndcf --quick`` labels
the shared fixture's real Drake presses and trains real tiny fits; ``ndcf_heldout``, ``ndcf_dev`` and
``ndcf_patch_analysis --quick`` read the runs it made, ``ndcf_mirror --quick`` relabels the same presses mirrored and
trains one tiny NDCF and baseline on them. Each writes its figures JSON and page through write_page."""

from __future__ import annotations

import json
import math
import re

import pytest

pytest.importorskip("pydrake")
# Each chapter IV page end to end on tiny data (about 90 s of CPU): `make test-slow`.
pytestmark = pytest.mark.slow

from contactkit.results import ndcf, ndcf_dev, ndcf_heldout, ndcf_mirror, ndcf_patch_analysis, pages, plans  # noqa: E402


@pytest.fixture(scope="module")
def quick(press_job, tmp_path_factory):
    """(work folder, page folder) of one ``results_ndcf --quick`` run on the presses of the session's fixture."""
    raw = press_job[0]
    work, out = tmp_path_factory.mktemp("ndcf_quick"), tmp_path_factory.mktemp("ndcf_pages")
    assert ndcf.main(["--quick", "--data", str(raw.parent), "--work", str(work), "--out", str(out)]) == 0
    return raw.parent, work, out


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"(?<![\w.])-?\d+\.\d+", text)]


def _page(out, name: str) -> dict[str, str]:
    """The page's figures, checked to render the page written beside them."""
    page = (out / f"{name}.md").read_text()
    figures = json.loads((out / "figures" / f"{name}.json").read_text())["page"]
    tmpl = pages.template_path(name).read_text()
    assert pages.render(tmpl, figures, pages.hand_sections(page)) == page
    return figures


def test_ndcf_quick_writes_its_page_and_figures(quick):
    _, work, out = quick
    figures = _page(out, "ndcf")
    assert set(figures) == {"intro", "result_0", "result_1", "pictures", "data_and_training", "reproduce"}
    assert "--quick" in figures["intro"]
    assert "| NDCF (`stage=train`, the thesis's method) | 1 |" in figures["result_0"]
    nums = _numbers(figures["result_0"])
    assert nums and all(math.isfinite(x) for x in nums)
    runs = sorted(p.name for p in (work / "runs").iterdir())
    assert runs == ["ndcf_baseline_cpu", "ndcf_cpu_contact", "ndcf_cpu_pretrain", "ndcf_cpu_train"]
    for run in ("ndcf_baseline_cpu", "ndcf_cpu_train"):  # kept weights, picked on the val press
        assert json.loads((work / "runs" / run / "selected" / "selection.json").read_text())["split"] == "val"
    sel = json.loads((work / "runs" / "ndcf_cpu_train" / "selected" / "eval" / "metrics.json").read_text())
    # the tiny grid (two ε at one η and step count), not the 45 settings
    assert set(sel["eps_selection"]["val_patch_cd_mm2"]) == {"0.0", "0.3"} and sel["eps_selection"]["steps"] == 5
    assert not (work / "raw").exists()  # --data: the fixture's presses were labelled, not generated again


def test_a_second_ndcf_write_keeps_the_edited_reading(quick):
    made, work, out = quick
    page = out / "ndcf.md"
    edited = "- read by hand: the tiny run means nothing   \n"
    text = page.read_text()
    start = text.index(pages.HAND_START) + len(pages.HAND_START) + 1
    page.write_text(text[:start] + edited + text[start:])
    before = pages.hand_sections(page.read_text())
    # every run is done: reused, not trained again
    assert ndcf.main(["--quick", "--data", str(made), "--work", str(work), "--out", str(out)]) == 0
    again = page.read_text()
    assert pages.hand_sections(again) == before and before[0].startswith(edited)
    assert json.loads((out / "figures" / "ndcf.json").read_text())["page"]["result_0"] in again


def test_heldout_quick_scores_the_quick_runs(quick, tmp_path):
    _, work, _ = quick
    assert ndcf_heldout.main(["--quick", "--work", str(work), "--out", str(tmp_path)]) == 0
    figures = _page(tmp_path, "ndcf_heldout")
    record = json.loads((tmp_path / "ndcf_heldout.json").read_text())
    assert record["presses"] == 1 and set(record["summary"]) >= {"baseline", "ndcf_train"}
    diff = record["ndcf_minus_baseline"]["geometry_cd_mm2"]
    assert math.isfinite(diff["diff"]) and diff["presses"] == 1
    assert any("4.5.1 baseline" in v for v in figures.values())
    assert not (work / "heldout").exists()  # --quick draws no presses


def test_dev_quick_scores_the_quick_runs(quick, tmp_path):
    _, work, _ = quick
    assert ndcf_dev.main(["--quick", "--work", str(work), "--out", str(tmp_path)]) == 0
    _page(tmp_path, "ndcf_dev")
    record = json.loads((tmp_path / "ndcf_dev.json").read_text())
    assert record["dev_presses"] == 1 and set(record["summary"]) == {"baseline", "ndcf_train"}
    s = record["summary"]["ndcf_train"]
    assert all(math.isfinite(s[k]) for k in ("patch_cd_mm2", "geometry_cd_mm2", "iou"))
    assert not (work / "dev").exists()


def test_patch_analysis_quick_reads_the_quick_runs(quick, tmp_path):
    _, work, _ = quick
    assert ndcf_patch_analysis.main(["--quick", "--work", str(work), "--split", "test", "--out", str(tmp_path)]) == 0
    _page(tmp_path, "ndcf_patch_analysis")
    rows = json.loads((tmp_path / "ndcf_patch_analysis.json").read_text())
    assert [r["key"] for r in rows] == ["press_00002__000000"]
    assert rows[0]["baseline"] and math.isfinite(rows[0]["baseline"]["cd"])
    assert rows[0]["oracle_1.5mm"] is None or math.isfinite(rows[0]["oracle_1.5mm"]["cd"])


def test_mirror_quick_trains_one_ndcf_and_one_baseline_on_the_mirrored_presses(quick, tmp_path):
    made, work, _ = quick
    assert ndcf_mirror.main(["--quick", "--work", str(work), "--data", str(made), "--out", str(tmp_path)]) == 0
    figures = _page(tmp_path, "ndcf_mirror")
    assert set(figures) == {"intro_0", "intro_1", "reproduce"} and "--quick" in figures["intro_0"]
    assert "| NDCF − baseline, both on mirrored data |" in figures["intro_0"]
    assert all(math.isfinite(x) for x in _numbers(figures["intro_0"]))
    record = json.loads((tmp_path / "ndcf_mirror.json").read_text())
    assert record["presses"] == {"test": 1, "heldout": 1, "dev": 1}
    assert record["train_trials"]["train"] == 2  # the train press, its rotation copy and its mirror image
    assert set(record["summary"]) == set(plans.MIRROR_QUICK_RUNS)
    for row in record["summary"].values():
        for split in ("test", "heldout", "dev"):
            r = row[split]
            assert math.isfinite(r["geometry_cd_mm2"]) and math.isfinite(r["iou"])
            assert (r["patch_cd_mm2"] is None) == (r["no_patch"] == 1)
            assert r["patch_cd_mm2"] is None or math.isfinite(r["patch_cd_mm2"])
    assert set(record["diffs"]) == {"ndcf_mirror - baseline_mirror", "ndcf_mirror - ndcf",
                                    "baseline_mirror - baseline"}
    assert all(d["diff"] is None or math.isfinite(d["diff"]) for d in record["diffs"].values())
    assert sorted(p.name for p in (work / "mirror" / "runs").iterdir()) == [
        "ndcf_baseline_cpu_mirror", "ndcf_cpu_train_mirror"]
    assert not (work / "dev").exists() and not (work / "heldout").exists()  # --quick draws no presses
