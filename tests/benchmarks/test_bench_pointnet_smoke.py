"""Smoke test of benchmarks/bench_pointnet.py: its interface, and one small round that returns both rows."""

from __future__ import annotations

import importlib.util
import inspect
from pathlib import Path

# Loaded from its file: a `benchmarks` package in site-packages (a dependency's) can shadow ours.
_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_pointnet.py"
_spec = importlib.util.spec_from_file_location("contactkit_bench_pointnet", _PATH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_interface_and_one_round():
    assert bench.NAME == "pointnet" and bench.TITLE
    assert list(inspect.signature(bench.run).parameters) == ["quick", "workdir"]
    result = bench.measure(1, clouds=4, points=16, widths=(8, 16))
    assert [r["pool"] for r in result["table"]] == ["fused max pool (ours)", "ReLU then amax (baseline)"]
    assert set(result["figures"]) == {"ours_ms", "baseline_ms", "speedup"}
    assert all(r["median ms"] >= 0 for r in result["table"])
