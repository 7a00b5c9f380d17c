"""contactkit benchmarks: throughput figures measured against a same-run baseline.

Run them with ``python -m benchmarks.run [--quick] [--only NAME]`` (what
``make bench`` calls). Each ``benchmarks/bench_<name>.py`` module exposes
``NAME``, ``TITLE`` and ``run(quick, workdir) -> dict``; see
:mod:`benchmarks.run` for the interface and ``docs/benchmarks.md`` for the
figures. Benchmarks are not timed tests: they report, they do not assert speed.
"""
