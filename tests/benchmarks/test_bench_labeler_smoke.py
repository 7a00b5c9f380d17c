"""Smoke test of the labeler benchmark, and today's contact-line labels against the labeler before its
speed-up (the benchmark's frozen baseline) on the benchmark's full-field scans.

Not a timed test: rates are only checked to be positive and finite.
"""

from __future__ import annotations

import importlib
import math

import numpy as np
import pytest

from contactkit.pipeline.labelers import ContactLineConfig, label_contact_line, line_error

bench = importlib.import_module("benchmarks.bench_labeler")
legacy = importlib.import_module("benchmarks._legacy_contact_line")


def test_quick_run_keeps_the_contract(tmp_path, monkeypatch):
    from benchmarks.run import check_result

    monkeypatch.setattr(bench, "run", lambda quick, workdir: bench.report(bench._child(2, 1, workdir), 1))
    result = check_result("labeler", bench.run(True, tmp_path))
    assert bench.NAME == "labeler" and bench.TITLE
    assert [r["labeler"] for r in result["table"]] == list(bench.WAYS)
    assert all(math.isfinite(r["scans/s (1 thread)"]) and r["scans/s (1 thread)"] > 0 for r in result["table"])
    assert result["figures"]["flags_differ"] == 0


def test_scans_are_full_field_and_seeded():
    a, b = bench.make_scans(2), bench.make_scans(2)
    assert all(225_000 < len(s.points_W) < 240_000 and np.isfinite(s.points_W).all() for s in a)
    np.testing.assert_array_equal(a[1].points_W, b[1].points_W)
    assert a[0].line_W is not None  # every fourth scan hovers


@pytest.fixture(scope="module")
def scans():
    return bench.make_scans(4, seed=11)  # three in contact (one may be a corner contact), one hovering


@pytest.mark.parametrize("case", ["pose", "no pose, NaN rows", "furthest pair", "known plane"])
def test_labels_match_the_labeler_before_the_speed_up(scans, case):
    cfg = ContactLineConfig(refine="none") if case == "furthest pair" else ContactLineConfig()
    for k, s in enumerate(scans):
        pts, X_WE = s.points_W, (None if case.startswith("no pose") else s.X_WE)
        if case.startswith("no pose"):
            pts = pts.copy()
            pts[np.random.default_rng(k).random(len(pts)) < 0.01] = np.nan
        if case == "known plane":
            cfg = ContactLineConfig(table_plane=tuple(label_contact_line(pts, X_WE).plane))
        new, old = label_contact_line(pts, X_WE, None, cfg), legacy.label_contact_line(pts, X_WE, None, cfg)
        assert new.contact == old.contact and (new.line_W is None) == (old.line_W is None)
        if new.line_W is not None:
            assert line_error(new.line_W, old.line_W) < 0.2e-3, (case, k)
            assert abs(new.n_points - old.n_points) <= 0.05 * old.n_points
        assert np.isnan(new.clearance) == np.isnan(old.clearance)
        if np.isfinite(old.clearance):
            assert abs(new.clearance - old.clearance) < 0.1e-3
        assert abs(new.plane[:3] @ old.plane[:3]) > 1 - 1e-8 and new.plane[:3] @ old.plane[:3] > 0
