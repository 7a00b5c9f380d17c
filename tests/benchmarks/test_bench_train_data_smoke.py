"""Smoke test of the training-data benchmark: it runs end to end on a tiny scene and keeps the benchmark
contract. Nothing here asserts a speed; the one claim checked is that the cache trains the same weights."""

from __future__ import annotations

import importlib
import math

import pytest

from benchmarks import run as bench_run

bench = importlib.import_module("benchmarks.bench_train_data")


@pytest.mark.slow  # long; make test-slow runs it (the default suite's time budget)
def test_train_data_benchmark_runs_and_the_cache_changes_no_weight(tmp_path):
    res = bench_run.check_result(bench.NAME, bench.measure(tmp_path, episodes=6, steps=12, loader_epochs=2,
                                                           fit_epochs=1))
    assert [r["data reading"] for r in res["table"]] == ["shards each epoch (baseline)", "cache_samples=true"]
    fig = res["figures"]
    assert fig["same_weights"] == 1
    assert all(math.isfinite(fig[k]) and fig[k] > 0 for k in ("plain_loader_later_s", "cache_loader_later_s",
                                                               "plain_fit_s", "cache_fit_s"))
