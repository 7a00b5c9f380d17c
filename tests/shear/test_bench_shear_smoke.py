"""Smoke test of benchmarks/bench_shear.py on a tiny episode (asserts nothing about speed)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks import bench_shear, run as bench_run  # noqa: E402


@pytest.mark.slow  # long; make test-slow runs it (the default suite's time budget)
def test_measure_tiny(tmp_path):
    res = bench_run.check_result("shear", bench_shear.measure(tmp_path, episodes=1, duration_s=1.0, repeats=1))
    methods = [r["method"] for r in res["table"]]
    assert methods == ["farneback", "dis (fast)", "dis (ultrafast)"]
    assert res["table"][0]["vs Farneback"] == 1.0
    for r in res["table"]:
        assert r["frames"] == 50 and r["fps/core"] > 0 and 0 <= r["mean EPE px"] < 1.0
    assert res["figures"]["farneback_epe_px"] < 0.2
    assert bench_run.discover()["shear"] is bench_shear
