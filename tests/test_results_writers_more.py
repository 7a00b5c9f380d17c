"""The held-out and mirror page writers on small made-up per-press rows (no runs: their quick runs need
chapter IV fits, see tests/ndcf/test_results_ndcf_quick.py): their text follows the committed templates, the
figures JSON is written beside the page, and a second write keeps an edited hand-written reading."""

from __future__ import annotations

import json
import math
from argparse import Namespace

from contactkit.results import ndcf_heldout, ndcf_mirror, pages, plans

TERRAINS = ("box", "curves", "ridges")


def _rows(keys, shift):
    return {k: {"key": k, "terrain": TERRAINS[i % 3], "patch_cd_mm2": 10.0 + i + shift,
                "geometry_cd_mm2": 1.0 + 0.1 * i, "iou": 0.9} for i, k in enumerate(keys)}


def _edit_reading(page, new):
    text = page.read_text()
    [old] = pages.hand_sections(text)
    page.write_text(text.replace(old, new))


def _check(page, name, template):
    text = page.read_text()
    figures = json.loads((page.parent / "figures" / f"{name}.json").read_text())["page"]
    assert pages.render(pages.template_path(template).read_text(), figures, pages.hand_sections(text)) == text
    return text, figures


def test_the_heldout_page_is_its_template_and_keeps_its_reading(tmp_path):
    work = tmp_path / "work"
    (work / "heldout" / "raw").mkdir(parents=True)
    keys = [f"press_{i:05d}__000000" for i in range(6)]
    found = [("baseline", "4.5.1 baseline", None), ("ndcf_train", "NDCF", None)]
    per = {"baseline": _rows(keys, 0.0), "ndcf_train": _rows(keys, 2.0)}
    settings = {"baseline": None, "ndcf_train": {"eps": 0.1, "eta": 1e-3, "steps": 100}}
    page = tmp_path / "out" / "ndcf_heldout.md"
    page.parent.mkdir()
    args = Namespace(presses=8, seed=0)
    manifest = {"ndcf": {"pruned": ["press_00007"]}}
    ndcf_heldout._write_doc(page, args, 200, manifest, found, per, settings, {}, work)
    text, figures = _check(page, "ndcf_heldout", "ndcf_heldout")
    assert "| NDCF | 0.1, 0.001, 100 | 6 |" in text and "| +2.000 | [+2.000, +2.000] | baseline |" in text
    assert set(figures) == {"intro_0", "intro_1", "reproduce"}
    record = json.loads(page.with_suffix(".json").read_text())
    assert math.isfinite(record["ndcf_minus_baseline"]["patch_cd_mm2"]["diff"])
    _edit_reading(page, "Reading: by hand.\n")
    per["ndcf_train"] = _rows(keys, -1.0)
    ndcf_heldout._write_doc(page, args, 200, manifest, found, per, settings, {}, work)
    again = page.read_text()
    assert pages.hand_sections(again) == ["Reading: by hand.\n"] and "| -1.000 | [-1.000, -1.000] | NDCF |" in again


def test_the_mirror_page_is_its_template_and_keeps_its_reading(tmp_path):
    work, data, dev = tmp_path / "work", tmp_path / "mirror", tmp_path / "dev"
    for d in (work / "dev" / "raw", data, dev):
        d.mkdir(parents=True)
    (data / "manifest.json").write_text(json.dumps({"ndcf": {"trials": {"train": [{}] * 16, "val": [{}] * 4}}}))
    (dev / "manifest.json").write_text(json.dumps({"ndcf": {"pruned": []}}))
    sets = {s: [f"{s}_{i:05d}__000000" for i in range(5)] for s in ("test", "heldout", "dev")}
    per = {key: {**{s: _rows(k, 1.0 * n) for s, k in sets.items()},
                 "picked": {} if key.startswith("baseline") else {"eps": 0.2, "eta": 1e-3, "steps": 50}}
           for n, key in enumerate(plans.MIRROR_RUNS)}
    for n, (_, rel, _) in enumerate(plans.MIRROR_RUNS.values()):  # what train select kept of each run
        (work / rel / "selected").mkdir(parents=True)
        (work / rel / "selected" / "selection.json").write_text(json.dumps(
            {"candidates": [{"name": "snap-1", "patch_cd_mm2": 20.0 + n}], "selected": "snap-1"}))
    page = tmp_path / "out" / "ndcf_mirror.md"
    page.parent.mkdir()
    ndcf_mirror._write_doc(page, work, data, dev, per, {})
    text, figures = _check(page, "ndcf_mirror", "ndcf_mirror")
    assert "16 train trials" in text and "| NDCF − baseline, both on mirrored data |" in text
    record = json.loads(page.with_suffix(".json").read_text())
    assert all(math.isfinite(d["diff"]) for d in record["diffs"].values())
    _edit_reading(page, "Reading: by hand, twice.\n")
    ndcf_mirror._write_doc(page, work, data, dev, per, {"train (two at a time)": 75.0})
    again = page.read_text()
    assert pages.hand_sections(again) == ["Reading: by hand, twice.\n"] and "train (two at a time) 75" in again
