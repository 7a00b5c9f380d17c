"""Smoke test of the tactile-renderer benchmark: the contract of `benchmarks.run` and the renderers'
agreement (times are not checked)."""

from __future__ import annotations

import importlib
import math

import pytest

pytest.importorskip("open3d")
pytest.importorskip("cv2")
bench = importlib.import_module("benchmarks.bench_tactile")


def test_quick_run_keeps_the_contract_and_the_renderers_agree(tmp_path, monkeypatch):
    from benchmarks.run import check_result

    monkeypatch.setattr(bench, "OBJECTS", ("rectangle",))
    r = bench._compare((64, 48), 1)
    assert r["depth_diff"] == 0.0  # the depth is exact: same rays where it can be non-zero
    assert r["worst"] <= 1 and r["differing"] <= r["values"] // 1000
    result = check_result("tactile", bench.run(True, tmp_path))
    assert bench.NAME == "tactile" and len(result["table"]) == 4
    assert all(math.isfinite(row["frame ms"]) and row["frame ms"] > 0 for row in result["table"])
