"""contactkit.results' shared pieces: the paired bootstrap, the selection readers, the plans."""

from __future__ import annotations

import json

import numpy as np
import pytest

from contactkit.results import bootstrap, plans, selection


def test_the_interval_holds_the_point_estimate_and_is_seeded():
    rng = np.random.default_rng(3)
    a, b = rng.normal(10, 3, 40), rng.normal(9, 3, 40)
    d, lo, hi = bootstrap.paired_ci(a, b, n_boot=2000, seed=1)
    assert d == pytest.approx(float((a - b).mean()))
    assert lo < d < hi
    assert bootstrap.paired_ci(a, b, n_boot=2000, seed=1) == (d, lo, hi)
    assert bootstrap.paired_ci(a, b, n_boot=2000, seed=2) != (d, lo, hi)


def test_identical_inputs_give_zero_and_a_constant_shift_gives_that_shift():
    a = np.linspace(0, 5, 30)
    assert bootstrap.paired_ci(a, a.copy()) == (0.0, 0.0, 0.0)
    d, lo, hi = bootstrap.paired_ci(a + 2.0, a)
    assert d == pytest.approx(2.0) and lo == pytest.approx(2.0) and hi == pytest.approx(2.0)


def test_the_interval_narrows_with_more_presses():
    rng = np.random.default_rng(0)
    widths = []
    for n in (10, 100, 1000):
        a, b = rng.normal(0, 1, n), rng.normal(0, 1, n)
        _, lo, hi = bootstrap.paired_ci(a, b, n_boot=2000)
        widths.append(hi - lo)
    assert widths[0] > widths[1] > widths[2]


def test_a_paired_difference_is_not_the_unpaired_one():
    # Presses vary a lot and both methods follow them: the paired interval is narrow, and excludes 0.
    rng = np.random.default_rng(5)
    press = rng.normal(0, 20, 60)
    d, lo, hi = bootstrap.paired_ci(press + 1.0 + rng.normal(0, 0.1, 60), press)
    assert 0 < lo < d < hi < 2


def test_column_keeps_the_key_order_and_none_as_nan():
    rows = {"p1": {"m": 1.0}, "p0": {"m": None}}
    out = bootstrap.column(rows, ["p0", "p1"], "m")
    assert np.isnan(out[0]) and out[1] == 1.0
    with pytest.raises(ValueError):
        bootstrap.paired_ci(np.array([]), np.array([]))


def _run(tmp_path, name, *, grid=None, candidates=None, selected=None, checkpoint=True):
    sel = tmp_path / name / "selected"
    (sel / "eval").mkdir(parents=True)
    if checkpoint:
        (sel / "checkpoint.pt").write_bytes(b"")
    if grid is not None:
        (sel / "eval" / "metrics.json").write_text(json.dumps({"eps_selection": {"eps": 0.1, "eta": 1e-3,
                                                                                  "steps": 100, "grid": grid}}))
    if candidates is not None:
        (sel / "selection.json").write_text(json.dumps({"candidates": candidates, "selected": selected}))
    return tmp_path / name


def test_selection_readers_read_what_train_select_and_eval_wrote(tmp_path):
    nd = _run(tmp_path, "ndcf_cpu_train", grid=[{"val_patch_cd_mm2": 31.0}, {"val_patch_cd_mm2": 28.5}])
    bl = _run(tmp_path, "ndcf_baseline_cpu", candidates=[{"name": "snap-1", "patch_cd_mm2": 25.0},
                                                         {"name": "snap-2", "patch_cd_mm2": 21.0}],
              selected="snap-1")
    _run(tmp_path, "ndcf_cpu_contact", checkpoint=False)
    assert selection.picked(nd)["eps"] == 0.1 and selection.picked(bl) == {}
    assert selection.val_figure(nd) == 28.5
    assert selection.val_figure(bl) == 25.0  # the kept snapshot's, not the lowest
    assert selection.val_figure(tmp_path / "nothing") is None
    assert selection.fmt_settings(selection.picked(nd)) == "0.1, 0.001, 100"
    assert selection.fmt_settings(None) == "–"
    assert [k for k, _, _ in selection.kept_runs(tmp_path)] == ["baseline", "ndcf_train"]


def test_quarantined_counts_the_lines_of_errors_jsonl(tmp_path):
    assert selection.quarantined(tmp_path) == 0
    (tmp_path / "errors.jsonl").write_text('{"a": 1}\n\n{"b": 2}\n')
    assert selection.quarantined(tmp_path) == 2


def test_the_plans():
    assert plans.hms(45) == "00:00:45:00" and plans.hms(90.5) == "00:01:30:30"
    assert set(plans.EXTRAS) >= {f"ndcf_train_{n}" for n in plans.TRAIN_VARIANTS}
    assert set(plans.DEV_VARIANTS) <= set(plans.TRAIN_VARIANTS)
    # every mirrored run trains from overrides; every unmirrored one is a run of the ndcf page
    assert all((over is None) == (not key.endswith("_mirror")) for key, (_, _, over) in plans.MIRROR_RUNS.items())
    assert plans.PRESETS["quick"]["presses"] < plans.PRESETS["cpu"]["presses"]
