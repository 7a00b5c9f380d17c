"""Smoke test of benchmarks/bench_cli.py: its interface, and one round that returns every row."""

from __future__ import annotations

import importlib.util
import inspect
from pathlib import Path

# Loaded from its file: a `benchmarks` package in site-packages (a dependency's) can shadow ours.
_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_cli.py"
_spec = importlib.util.spec_from_file_location("contactkit_bench_cli", _PATH)
bench_cli = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_cli)


def test_interface_and_one_round():
    assert bench_cli.NAME == "cli" and bench_cli.TITLE
    assert list(inspect.signature(bench_cli.run).parameters) == ["quick", "workdir"]
    result = bench_cli.measure(1)
    assert [r["command"] for r in result["table"]] == [label for label, _ in bench_cli.COMMANDS]
    assert set(result["figures"]) == {"help_s", "bare_python_s", "help_over_bare_s", "registry_pull_help_s"}
