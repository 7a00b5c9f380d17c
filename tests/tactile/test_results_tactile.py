"""``results_tactile``: the layout and plan, the figures and bars on made-up evaluations, the page writer (its
template, hand-written section kept), and ``--quick`` end to end (slow: a real simulated lab, the real job, real
fits of the three families and two seeds, evaluations on test_unseen and test)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from contactkit.results import pages
from contactkit.results import tactile as tr


def _grasp_block(rmse: float, std: float, base: float, samples: int = 40, flag: float | None = None) -> dict:
    groups = ("force", "torque") if flag is not None else ("rot", "trans")
    out = {"samples": samples, **{g: {"rmse": rmse, "label_std": std, "ratio_to_std": rmse / std,
                                       "baseline_rmse": base} for g in groups}}
    if flag is not None:
        out["contact_flag_accuracy"] = flag
    return out


def _evals(shift: float = 0.0) -> dict:
    """Two seeds of made-up metrics: depth ratio 0.4/0.6, IoU 0.85/0.9; δ 0.3/0.7 of the std; w 0.45/0.5;
    flag 0.96/0.97; a per-object block with 2 samples (no ratio)."""
    ev: dict = {f: {"test_unseen": {}} for f in tr.FAMILIES}
    for seed, (ratio, iou, d, w, acc) in enumerate(((0.4, 0.85, 0.3, 0.45, 0.96), (0.6, 0.9, 0.7, 0.5, 0.97))):
        ev["tactile_depth"]["test_unseen"][seed] = {
            "mae_contact_mm": 0.1 * ratio, "baseline_mae_contact_mm": 0.1, "mae_contact_ratio": ratio + shift,
            "mask_iou": iou, "cloud_error_mm": 0.2, "groups": {"object=wrench": {"mae_contact_ratio": ratio,
                                                                                 "mask_iou": iou}}}
        ev["tactile_displacement"]["test_unseen"][seed] = {
            **_grasp_block(d * 0.002, 0.002, 0.0021),
            "groups": {"object=screwdriver": _grasp_block(0.001, 1e-3, 0.001, samples=2)}}
        ev["tactile_wrench"]["test_unseen"][seed] = {**_grasp_block(w * 2.0, 2.0, 2.1, flag=acc), "groups": {}}
    return ev


def test_the_layout_uses_fresh_seeds_and_the_plan_lists_every_fit_and_evaluation(tmp_path):
    p = tr.PRESETS["cpu"]
    assert {g[1] for g in tr.GENERATIONS.values()} == {610, 620}
    assert tr.episode_ids(p, "heldout_objects")[0].endswith("100000") and len(tr.episode_ids(p, "train_objects")) == 360
    lines = tr.plan(p, tmp_path)
    assert sum(ln.startswith("contactkit sim tactile") for ln in lines) == 2
    assert sum(ln.startswith("contactkit train fit") for ln in lines) == 9
    assert sum(ln.startswith("contactkit train eval") for ln in lines) == 18
    assert all("trainer.max_time=00:00:11:00" in ln for ln in lines if ln.startswith("contactkit train fit"))
    # the nine fits two at a time at the preset's minutes fit the 60-minute training budget
    assert -(-9 // 2) * p["train_minutes"] <= tr.TIME_BARS["train"]


def test_rows_carry_every_seed_and_skip_ratios_over_too_few_samples():
    rows = tr.collect_rows(_evals())
    r = tr.find(rows, "tactile_displacement", "rot_ratio")
    assert r["values"] == pytest.approx([0.3, 0.7]) and r["mean"] == pytest.approx(0.5)
    assert r["spread"] == pytest.approx(0.2)
    assert tr.find(rows, "tactile_displacement", "rot_base_ratio")["mean"] == pytest.approx(1.05)
    assert tr.find(rows, "tactile_displacement", "trans_rmse")["mean"] == pytest.approx(1.0)  # mm
    # two samples of the screwdriver: its RMSE is reported, its ratios are not
    assert tr.find(rows, "tactile_displacement", "rot_rmse", group="object=screwdriver") is not None
    assert tr.find(rows, "tactile_displacement", "rot_ratio", group="object=screwdriver") is None


def test_bars_are_met_by_the_seed_mean_with_the_worst_seed_beside():
    text = "\n".join(tr.bars(tr.collect_rows(_evals()), {"generate": 600.0, "train": 3700.0}))
    lines = text.splitlines()
    depth = next(ln for ln in lines if ln.startswith("- Depth MAE"))
    assert "met by 0.000" not in depth and "missed by 0.000 (worst seed misses by 0.100)" in depth  # mean 0.5
    assert "met by 0.075 (worst seed clears by 0.050)" in next(ln for ln in lines if "IoU" in ln)
    assert "missed by 0.000 (worst seed misses by 0.200)" in next(ln for ln in lines if "δ rotation" in ln)
    assert "met by 0.025 (worst seed misses by 0.000)" in next(ln for ln in lines if "w force" in ln)
    assert "met by 0.015 (worst seed clears by 0.010)" in next(ln for ln in lines if "flag" in ln)
    assert "Generation within 30 min: 10.0 min, **met**" in text
    assert "Training (all fits, wall clock) within 60 min: 61.7 min, **missed**" in text
    worse = "\n".join(tr.bars(tr.collect_rows(_evals(shift=0.3)), {}))
    assert "Depth MAE on contact pixels ≤ 0.5× the train-mean map's: 0.800 ± 0.100" in worse


def _write(tmp_path: Path, evals: dict) -> Path:
    rows = tr.collect_rows(evals)
    out = tmp_path / "page"
    doc = out / "tactile.md"
    figs = doc.with_suffix("")
    figs.mkdir(parents=True)
    tr.plot_ratios(rows, figs / "ratios.png")
    sizes = {"generations": {n: {"planned": 3, "written": 3, "tasks": {"depth": 1, "displace": 1, "poke": 1},
                                 "objects": {"cylinder": 3}} for n in tr.GENERATIONS},
             "kinds": {"tactile_depth": {"train": {"samples": 8, "episodes": 1}}}, "raw_bytes": 2**20}
    args = argparse.Namespace(quick=False, preset="cpu")
    tr.write_doc(doc, args, tr.PRESETS["cpu"], tmp_path / "w", rows, sizes, {"generate": 60.0},
                 {"tactile_depth_seed0": {"epochs": 3, "steps": 9, "best_val": 0.5, "seconds": 660.0}}, figs, [])
    return doc


def test_the_page_follows_its_template_and_keeps_its_reading(tmp_path):
    doc = _write(tmp_path, _evals())
    page = doc.read_text()
    figures = json.loads((doc.parent / "figures" / "tactile.json").read_text())["page"]
    tmpl = pages.template_path("tactile").read_text()
    assert pages.render(tmpl, figures, pages.hand_sections(page)) == page
    assert "| figure | unit | all objects | wrench |" in page and (doc.parent / "tactile" / "ratios.png").is_file()
    assert "seeds no earlier run used" in figures["data"] and "11 minutes per fit" in figures["training"]
    doc.write_text(page.replace(pages.HAND_END, "Our reading.\n" + pages.HAND_END))
    rows = tr.collect_rows(_evals(shift=0.3))
    tr.write_doc(doc, argparse.Namespace(quick=False, preset="cpu"), tr.PRESETS["cpu"], tmp_path / "w", rows,
                 {"generations": {n: {"planned": 1, "written": 1, "tasks": {}, "objects": {}} for n in tr.GENERATIONS},
                  "kinds": {}, "raw_bytes": 0}, {}, {}, doc.with_suffix(""), [])
    again = doc.read_text()
    assert "Our reading.\n" in again and "0.800 ± 0.100" in again


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    pytest.importorskip("open3d")
    work, out = tmp_path_factory.mktemp("tactile_quick"), tmp_path_factory.mktemp("tactile_page")
    assert tr.main(["--quick", "--work", str(work), "--out", str(out)]) == 0
    return work, out


@pytest.mark.slow  # the page end to end on a tiny lab (about a minute of CPU): make test-slow
def test_the_quick_run_writes_its_page_from_real_fits_of_every_family_and_seed(quick):
    work, out = quick
    page = (out / "tactile.md").read_text()
    figures = json.loads((out / "figures" / "tactile.json").read_text())["page"]
    assert pages.render(pages.template_path("tactile").read_text(), figures, pages.hand_sections(page)) == page
    res = json.loads((out / "tactile" / "results.json").read_text())
    assert res["seeds"] == [0, 1] and set(res["fits"]) == {tr.run_name(f, s) for f in tr.FAMILIES for s in (0, 1)}
    for family, key in (("tactile_depth", "mae_contact_ratio"), ("tactile_displacement", "rot_ratio"),
                        ("tactile_wrench", "force_ratio"), ("tactile_wrench", "flag_accuracy")):
        r = tr.find(res["rows"], family, key)
        assert r is not None and r["n"] == 2, (family, key)
    # every held-out sample is a held-out object's, and the seen objects' test split is not test_unseen
    manifest = json.loads((work / "out" / "datasets" / "tactile_grasp" / "manifest.json").read_text())
    assert manifest["splits"]["test_unseen"]["samples"] > 0
    groups = {r["group"] for r in res["rows"] if r["split"] == "test_unseen"} - {"all"}
    assert groups and groups <= {f"object={o}" for o in tr.HELDOUT_OBJECTS}
    assert (out / "tactile" / "ratios.png").is_file()


@pytest.mark.slow  # reuses the quick run above
def test_a_rerun_trains_and_evaluates_nothing_again_and_keeps_the_reading(quick):
    work, out = quick
    ckpts = {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/checkpoint.pt")}
    evals = {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/eval_*/metrics.json")}
    page = out / "tactile.md"
    page.write_text(page.read_text().replace(pages.HAND_END, "Kept.\n" + pages.HAND_END))
    assert tr.main(["--quick", "--work", str(work), "--out", str(out)]) == 0
    assert {p: p.stat().st_mtime_ns for p in ckpts} == ckpts and {p: p.stat().st_mtime_ns for p in evals} == evals
    assert "Kept.\n" in page.read_text()
