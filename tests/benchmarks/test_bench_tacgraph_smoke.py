"""Smoke test of the TacGraph benchmark: the contract of `benchmarks.run` (times are not checked)."""

from __future__ import annotations

import importlib
import math

import pytest

pytest.importorskip("gtsam")
pytest.importorskip("open3d")
bench = importlib.import_module("benchmarks.bench_tacgraph")


def test_quick_run_keeps_the_contract(tmp_path, monkeypatch):
    from benchmarks.run import check_result

    monkeypatch.setitem(bench.REPEATS, True, 1)
    result = check_result("tacgraph", bench.run(True, tmp_path))
    assert bench.NAME == "tacgraph" and len(result["table"]) == 4
    assert all(math.isfinite(r["update ms"]) and r["update ms"] > 0 for r in result["table"])
    assert result["figures"]["per_point_slowdown"] > 1 and result["figures"]["speedup"] > 0
