"""Smoke test of benchmarks/bench_serve.py: its full quick run takes ~40 s, so check the parts.

The load generator runs against a real service on 127.0.0.1 for a handful of
requests; the interface (NAME, TITLE, run) is checked by import.
"""

from __future__ import annotations

import asyncio
import importlib.util
import inspect
from pathlib import Path

from contactkit.serve.service import BackgroundServer, create_app

# Loaded from its file: a `benchmarks` package in site-packages (a dependency's) can shadow ours.
_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_serve.py"
_spec = importlib.util.spec_from_file_location("contactkit_bench_serve", _PATH)
bench_serve = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_serve)


def test_interface():
    assert bench_serve.NAME == "serve" and bench_serve.TITLE
    assert list(inspect.signature(bench_serve.run).parameters) == ["quick", "workdir"]


def test_load_generator_counts_requests_and_failures(tmp_path):
    with BackgroundServer(create_app(tmp_path / "store", cache_dir=tmp_path / "cache")) as url:
        ok = asyncio.run(bench_serve._load(f"{url}/healthz", "GET", None, 40, 10.0))
        bad = asyncio.run(bench_serve._load(f"{url}/v1/models/none@production/predict", "POST", b"{}", 16, 10.0,
                                            rate_per_client=50.0))
    assert (ok["requests"], ok["failed"]) == (40, 0) and ok["p50_ms"] <= ok["p99_ms"] <= ok["max_ms"]
    assert (bad["requests"], bad["failed"]) == (16, 16)
