"""``results_tacgraph --quick`` end to end (tiny tactile models trained in process, real poke episodes of the
page's layout, the real tacgraph job, the exported models through the serve runtime, TacGraph, ICP and the
ablation, the kinematic insertion): page, figures JSON, results JSON and plots; a rewrite keeps the
hand-written reading and trains and estimates nothing again. The bars and the page writer on made-up runs."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import pytest

from contactkit.results import pages
from contactkit.results import tacgraph as tg


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    pytest.importorskip("gtsam")
    pytest.importorskip("open3d")
    work, out = tmp_path_factory.mktemp("tg_quick"), tmp_path_factory.mktemp("tg_page")
    assert tg.main(["--quick", "--work", str(work), "--out", str(out)]) == 0
    return work, out


@pytest.mark.slow  # the page end to end on tiny data (about a minute of CPU): make test-slow
def test_the_quick_run_writes_its_page_figures_and_plots(quick):
    work, out = quick
    page = (out / "tacgraph.md").read_text()
    figures = json.loads((out / "figures" / "tacgraph.json").read_text())["page"]
    assert pages.render(pages.template_path("tacgraph").read_text(), figures, pages.hand_sections(page)) == page
    assert "--quick" in figures["intro"] and "seed 630" in figures["data"] and "never used for any choice" in figures["data"]
    res = json.loads((out / "tacgraph" / "results.json").read_text())
    assert res["seeds"] == [0, 1] and res["generation_seed"] == 630
    for method in tg.METHODS:
        for cond in tg.CONDITIONS:
            r = tg.find(res["rows"], method, cond, "add")
            assert len(r["seeds"]) == 2 and all(math.isfinite(v) for v in r["seeds"].values()), (method, cond)
    # the layout: one poke episode per object, at the page's indices
    assert sorted(p.name for p in (work / "raw").glob("tac_*")) == ["tac_200000", "tac_204000"]
    assert {d["episode"] for d in res["per_episode"]["0"]} == {"tac_200000", "tac_204000"}
    # every (seed, episode) ran both conditions of the three methods and both insertions
    for ds in res["per_episode"].values():
        for d in ds:
            assert {f"{m}/{c}" for m in tg.METHODS for c in tg.CONDITIONS} <= set(d)
            assert set(d["insertion"]) == {"tacgraph", "icp"}
    # P^T is the preset's seeded subsample of the depth model's cloud (150 points a sensor)
    cyl = res["sizes"]["objects"]["cylinder"]
    assert cyl["tactile_points"] <= 300 < cyl["tactile_points_raw"]
    for png in ("weights.png", "add.png"):
        assert (out / "tacgraph" / png).stat().st_size > 1000, png
    assert "peg insertion: TacGraph succeeds more often than ICP over the 2 insertions" in figures["bars_of_the_issue"]
    assert "3 mm total clearance (1.5 mm a side)" in figures["table_6_4"]
    assert str(work) not in page  # the work folder is W on the page


@pytest.mark.slow  # the page end to end on tiny data (about a minute of CPU): make test-slow
def test_a_second_write_keeps_the_edited_reading_and_redoes_nothing(quick):
    work, out = quick
    page = out / "tacgraph.md"
    stamps = {p: p.stat().st_mtime for pat in ("tactile/runs/*/checkpoint.pt", "estimates/*/*.json", "inputs/*/*.npz")
              for p in work.glob(pat)}
    assert len([p for p in stamps if p.suffix == ".json"]) == 4
    edited = "- read by hand: the quick run means nothing   \n"
    text = page.read_text()
    start = text.index(pages.HAND_START) + len(pages.HAND_START) + 1
    page.write_text(text[:start] + edited + text[start:])
    assert tg.main(["--quick", "--work", str(work), "--out", str(out)]) == 0
    assert pages.hand_sections(page.read_text()) == [edited]
    assert {p: p.stat().st_mtime for p in stamps} == stamps


def _doc(seed: int, obj: str, eid: str, add: dict, contact: dict, force: dict, success: dict) -> dict:
    runs = {}
    for m in tg.METHODS:
        for c in tg.CONDITIONS:
            runs[f"{m}/{c}"] = {"add_mm": add[m] + (0.5 if c == "tactile" else 0.0), "contact_error_mm": [contact[m]] * 2,
                                "force_error_N": [force[m]] * 2, "weights": [[0.5, 0.5], [0.9, 0.1]], "seconds": 1.0}
    return {"episode": eid, "seed": seed, "object": obj, "steps": 4, "tactile_points": 300, "visual_points": 50,
            "contact_steps": 2, "flagged_steps": 2, "missed_contacts": 0, "false_contacts": 0,
            "wrench_force_error_N": [0.6, 0.6], "runs": runs,
            "insertion": {m: {"success": success[m]} for m in ("tacgraph", "icp")}}


def _made_up():
    docs = {}
    for k in (0, 1, 2):
        docs[k] = [_doc(k, "cylinder", "tac_200000", {"tacgraph": 2.0 + 0.1 * k, "icp": 10.0, "ablation": 4.0},
                        {"tacgraph": 3.0, "icp": 12.0, "ablation": 9.0}, {"tacgraph": 0.62, "icp": 0.6, "ablation": 0.6},
                        {"tacgraph": True, "icp": k == 0}),
                   _doc(k, "wrench", "tac_204000", {"tacgraph": 12.0, "icp": 11.0, "ablation": 13.0},
                        {"tacgraph": 5.0, "icp": 14.0, "ablation": 9.0}, {"tacgraph": 0.7, "icp": 0.6, "ablation": 0.6},
                        {"tacgraph": k > 0, "icp": False})]
    return docs


def test_bars_on_made_up_runs():
    res = tg.collect(_made_up(), ["cylinder", "wrench"])
    r = tg.find(res["rows"], "tacgraph", "tactile", "add", "cylinder")
    assert r["seeds"] == {"0": 2.5, "1": pytest.approx(2.6), "2": pytest.approx(2.7)}
    assert r["spread"] == pytest.approx(0.1) and tg.fmt(r) == "2.60 ± 0.10"
    # overall: the mean over the objects
    assert tg.find(res["rows"], "tacgraph", "tactile", "add")["seeds"]["0"] == pytest.approx((2.5 + 12.5) / 2)
    assert tg.find(res["rows"], "wrench_model", "tactile", "force")["mean"] == pytest.approx(0.6)
    text = "\n".join(tg.bars(res, ["cylinder", "wrench"], total_minutes=30.0))
    # the wrench is worse than ICP: the every-object bar is missed, naming the order of the seed ranges
    assert "tactile-only ADD below ICP's on every object (seed means): **missed**" in text
    assert "cylinder: 2.60 ± 0.10 vs 10.50 ± 0.00 mm (holds); wrench: 12.50 ± 0.00 vs 11.50 ± 0.00 mm (reversed)" in text
    # overall tactile ADD 7.55 against 0.5 x 11.0 = 5.50 mm: missed by 2.05
    assert "tactile-only ADD overall ≤ 0.5× ICP's (thesis 3.77 against 17.97 mm): **missed** — 7.55 ± 0.05 mm against 5.50 mm" in text
    # contact (3 + 5) / 2 = 4.0 against 0.5 x 13 = 6.5: met; force (0.62 + 0.7) / 2 = 0.66 > 0.6 + 0.05: missed
    assert "contact point error ≤ 0.5× ICP's (thesis 3.72 against 17.53 mm): met — 4.00 ± 0.00 mm against 6.50 mm" in text
    assert "force error (tactile only) ≤ the wrench model's own + 0.05 N: **missed** — 0.660 ± 0.000 N against 0.650 N" in text
    assert "beats the ablation without h3/h4 on tactile-only ADD: met" in text and "(seed ranges: holds)" in text
    # insertion: TacGraph 1, 2, 2 against ICP 1, 0, 0 of 2 per seed
    assert "over the 2 insertions: met — 1.7 against 0.3 successes of 2" in text
    assert "0: 1 vs 1, 1: 2 vs 0, 2: 2 vs 0; overlapping" in text
    assert "within 90 minutes here: met — 30.0 min" in text


def test_the_page_writer_on_made_up_runs_follows_its_template(tmp_path):
    docs = _made_up()
    res = tg.collect(docs, ["cylinder", "wrench"])
    res["model_errors"] = {"tactile_wrench": {"label": "w force RMSE (N)", "seeds": {"0": 0.5, "1": None},
                                              "contact_flag_accuracy": {"0": 0.9}}}
    res["weights_episode"] = "tac_200000 (cylinder, seed 0)"
    p = {**tg.PRESETS["cpu"], "objects": ("cylinder", "wrench")}
    sizes = tg.data_sizes(p, docs, {"tac_200000", "tac_204000"})
    args = SimpleNamespace(quick=False, preset="cpu")
    doc = tmp_path / "tacgraph.md"
    tg.write_doc(doc, args, p, tmp_path / "W", tmp_path / "T", res, sizes, {"estimates": 100.0}, {}, tmp_path / "tacgraph")
    page = doc.read_text()
    figures = json.loads((tmp_path / "figures" / "tacgraph.json").read_text())["page"]
    assert pages.render(pages.template_path("tacgraph").read_text(), figures, pages.hand_sections(page)) == page
    assert "| tactile only | TacGraph (thesis's method) | 2.60 ± 0.10 | 12.50 ± 0.00 | 7.55 ± 0.05 |" in figures["table_6_1"]
    assert "| tactile only | thesis: TacGraph | 2.96 | 0.78 | 3.77 |" in figures["table_6_1"]
    assert "| TacGraph (thesis's method) | 1.7 / 2 (1, 2, 2) | 1.3 / 1 (0, 1, 1) |" not in figures["table_6_4"]
    assert "| TacGraph (thesis's method) | 1.0 / 1 (1, 1, 1) | 0.7 / 1 (0, 1, 1) | 1.7 / 2 (1, 2, 2) |" in figures["table_6_4"]
    assert "| thesis: ICP | 4 / 10 | 5 / 10 | 11 / 40 |" in figures["table_6_4"]
    assert "| tactile_wrench | w force RMSE (N) | 0: 0.500, 1: — | 0.500 |" in figures["table_6_3"]
    assert "K = 16 particles" in figures["intro"] and "Not the issue's CPU preset" not in figures["intro"]
    assert str(tmp_path) not in page and "W/raw" in figures["commands"]


def test_the_oracle_takes_delta_w_and_contact_from_the_truth_at_the_steps_frames(tmp_path):
    import numpy as np

    from contactkit.models.tacgraph_episode import EpisodeInputs

    n = 6
    rng = np.random.default_rng(0)
    truth = {"delta_T": np.tile(np.eye(4), (n, 1, 1)) + rng.normal(0, 1e-3, (n, 4, 4)), "w": rng.normal(size=(n, 6)),
             "contact": np.array([0, 0, 1, 1, 0, 1], bool)}
    np.savez(tmp_path / "frames.npz", **truth)
    frames = np.array([2, 3, 5])
    inp = EpisodeInputs("e", 1, frames, np.zeros((4, 3)), np.zeros((0, 3)), np.tile(np.eye(4), (3, 1, 1)),
                        np.tile(np.eye(4), (3, 1, 1)), np.zeros((3, 6)), np.zeros(3, bool), 4)
    out = tg.oracle_inputs(inp, tmp_path / "frames.npz")
    np.testing.assert_array_equal(out.deltas, truth["delta_T"][frames])
    np.testing.assert_array_equal(out.wrenches, truth["w"][frames])
    assert out.contact.tolist() == [True, True, True] and out.tactile is inp.tactile and inp.contact.sum() == 0
