"""Benchmarks live in the repo's top-level ``benchmarks`` package (not installed):
put the repo root first on sys.path so it wins over any same-named package."""

import sys
from pathlib import Path

ROOT = str(Path(__file__).resolve().parents[2])
if sys.path[:1] != [ROOT]:
    sys.path.insert(0, ROOT)
