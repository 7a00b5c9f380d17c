"""Smoke test of benchmarks/bench_serve.py: its full quick run takes ~40 s, so check the parts.

The load generator runs against a real service on 127.0.0.1 for a handful of
requests; the interface (NAME, TITLE, run) is checked by import.
"""

from __future__ import annotations

import asyncio
import json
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


def test_hostile_stream_mode_reports_paced_healthz_and_stream_figures(tmp_path):
    """The hostile mode, tiny: paced clients beside a maximal-request stream and a /healthz probe."""
    body = bench_serve._hostile_body({"B": 1, "P": 4, "T": 2})
    assert set(json.loads(body)["inputs"]) == {"points", "wrench_hist", "actions"}
    with BackgroundServer(create_app(tmp_path / "store", cache_dir=tmp_path / "cache")) as url:
        paced, health, stream = bench_serve._paced_with_hostile(url, b"{}", 50.0, 16, 10.0, tmp_path, body,
                                                                hostile_clients=1)
    # No model in this store: every predict is answered 404, which the figures count as failures.
    assert (paced["requests"], paced["failed"]) == (16, 16) and paced["p50_ms"] <= paced["p99_ms"]
    assert health["probes"] > 0 and health["failed"] == 0 and health["p99_ms"] <= health["max_ms"]
    assert stream["ok"] == 0 and stream["other"] >= 1 and stream["p50_ms"] > 0
