"""Start-up of the command line: ``contactkit --help`` against a bare ``python -c pass``.

Every ``contactkit`` command pays the start-up before its verb runs, and on the robot PC
``contactkit registry pull`` runs from scripts, so building the parser must stay cheap: the verb table
(``contactkit.cli.VERBS``) is built without importing any implementation (tests/test_cli_package.py pins
which modules load). This benchmark runs each command as a fresh process, interleaved round by round so
that load changes hit every row alike, and reports the median and the best wall time of the rounds.

Baseline, in the same run: ``python -c pass`` with the same interpreter (the interpreter's own start-up);
"over bare python" is a row's median minus the baseline's. Target of the issue: ``contactkit --help``
under 0.5 s.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

NAME = "cli"
TITLE = "CLI start-up: contactkit --help against bare python"

COMMANDS = (
    ("python -c pass (baseline)", ["-c", "pass"]),
    ("contactkit --help", ["-m", "contactkit", "--help"]),
    ("contactkit registry --help", ["-m", "contactkit", "registry", "--help"]),
    ("contactkit registry pull --help", ["-m", "contactkit", "registry", "pull", "--help"]),
)


def _env() -> dict:
    """This checkout's contactkit first on the path of the child processes."""
    import contactkit

    src = str(Path(contactkit.__file__).resolve().parents[1])
    return dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (src, os.environ.get("PYTHONPATH")) if p))


def _wall(argv: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *argv], env=env, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=120)
    return time.perf_counter() - t0


def measure(rounds: int) -> dict:
    """Wall times of every command over ``rounds`` interleaved rounds; the benchmark's result dict."""
    env = _env()
    for _, argv in COMMANDS:  # warm the file cache (and .pyc files) once, untimed
        _wall(argv, env)
    times: dict[str, list[float]] = {label: [] for label, _ in COMMANDS}
    for _ in range(rounds):
        for label, argv in COMMANDS:
            times[label].append(_wall(argv, env))
    bare = statistics.median(times[COMMANDS[0][0]])
    table = []
    for label, _ in COMMANDS:
        med = statistics.median(times[label])
        table.append({"command": label, "median s": round(med, 4), "best s": round(min(times[label]), 4),
                      "over bare python s": round(med - bare, 4)})
    help_s = statistics.median(times["contactkit --help"])
    notes = (f"Each command as a fresh process with this interpreter (`python -m contactkit …`), {rounds} rounds, "
             "the commands interleaved within each round after one untimed warm-up run each; median and best "
             "wall time per command. Baseline: `python -c pass` in the same rounds; 'over bare python' is the "
             "median minus the baseline's median, the cost of importing contactkit.cli and building the "
             "parser from its verb table. Target: `contactkit --help` under 0.5 s.")
    return {"table": table, "notes": notes,
            "figures": {"help_s": round(help_s, 4), "bare_python_s": round(bare, 4),
                        "help_over_bare_s": round(help_s - bare, 4),
                        "registry_pull_help_s": round(statistics.median(times["contactkit registry pull --help"]), 4)}}


def run(quick: bool, workdir: Path) -> dict:
    """The benchmark entry point (see :mod:`benchmarks.run`): quick 5 rounds, full 20."""
    return measure(5 if quick else 20)
