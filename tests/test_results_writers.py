"""The results page writers on small made-up runs: their text follows the committed templates."""

from __future__ import annotations

import json

from contactkit.results import ndcf_dev, pages


def _per(keys, shift):
    rows = {k: {"key": k, "patch_cd_mm2": 10.0 + i + shift, "geometry_cd_mm2": 1.0, "iou": 0.9}
            for i, k in enumerate(keys)}
    return rows


def test_the_dev_page_is_written_by_its_template_and_keeps_its_reading(tmp_path):
    work, dev = tmp_path / "work", tmp_path / "dev"
    (work / "dev" / "raw").mkdir(parents=True)
    dev.mkdir()
    (dev / "manifest.json").write_text(json.dumps({"ndcf": {"pruned": ["p9"]}}))
    keys = [f"press_{i:05d}__000000" for i in range(8)]
    per = {"baseline": {"label": "4.5.1 baseline", "rows": _per(keys, 0.0), "val": 21.0, "settings": None},
           "ndcf_train": {"label": "NDCF", "rows": _per(keys, 3.0), "val": 28.0,
                          "settings": {"eps": 0.05, "eta": 1e-3, "steps": 200}}}
    doc = tmp_path / "out" / "ndcf_dev.md"
    doc.parent.mkdir()
    ndcf_dev._write_doc(doc, work, dev, per, {"dev eval (x)": 90.0}, every=False)
    page = doc.read_text()
    assert "| NDCF | 0.05, 0.001, 200 | 28.00 | 16.50 |" in page and "+3.00 [+3.00, +3.00]" in page
    figures = json.loads((doc.parent / "figures" / "ndcf_dev.json").read_text())["page"]
    assert pages.render(pages.template_path("ndcf_dev").read_text(), figures, pages.hand_sections(page)) == page
    assert json.loads(doc.with_suffix(".json").read_text())["summary"]["ndcf_train"]["over_50"] == 0
    # written again with other figures: the hand-edited reading stays
    [reading] = pages.hand_sections(page)
    doc.write_text(page.replace(reading, "Reading: by hand.\n"))
    per["ndcf_train"]["rows"] = _per(keys, 5.0)
    ndcf_dev._write_doc(doc, work, dev, per, {}, every=False)
    again = doc.read_text()
    assert pages.hand_sections(again) == ["Reading: by hand.\n"] and "+5.00 [+5.00, +5.00]" in again
