"""Smoke test of the contact-QP benchmark: the contract of `benchmarks.run`, and right answers.

Not a timed test: rates are only checked to be positive and finite.
"""

from __future__ import annotations

import importlib
import math

bench = importlib.import_module("benchmarks.bench_cqp")


def test_quick_run_keeps_the_contract(tmp_path, monkeypatch):
    from benchmarks.run import check_result

    monkeypatch.setattr(bench, "make_steps", lambda n, seed=bench.SEED, f=bench.make_steps: f(20, seed))
    result = check_result("cqp", bench.run(True, tmp_path))
    assert bench.NAME == "cqp" and bench.TITLE
    assert [r["solver"] for r in result["table"]][:2] == ["clarabel, updated in place", "clarabel, built per step"]
    assert all(math.isfinite(r["solves/s"]) and r["solves/s"] > 0 for r in result["table"])
    assert result["figures"]["max_err_N"] <= 1e-5
    assert all(r["solved"] == 20 for r in result["table"] if "solved" in r)
