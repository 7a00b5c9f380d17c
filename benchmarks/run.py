"""Run the benchmarks and write their figures into docs/benchmarks.md.

    python -m benchmarks.run [--quick] [--only NAME ...] [--no-doc]   (make bench)

Every module ``benchmarks/bench_<name>.py`` is a benchmark. It exposes

* ``NAME: str``, the section key (``--only`` takes it);
* ``TITLE: str``, the section heading;
* ``run(quick: bool, workdir: Path) -> dict`` returning
  ``{"table": [{column: value, ...}, ...], "notes": "markdown: protocol,
  machine, what the baseline is", "figures": {key: number}}``.

A benchmark compares against a baseline measured in the same run (absolute
times on shared machines are noisy), stays bounded in time (quick < ~1 min,
full < ~10 min) and asserts nothing about speed: benchmarks are not tests.

This runner gives each benchmark a fresh ``<workdir>/<NAME>`` (removed after
unless ``--keep``), prints its table and figures, writes them to
``<workdir>/<NAME>.json``, and rewrites that benchmark's section of
docs/benchmarks.md between ``<!-- bench:NAME:start -->`` and
``<!-- bench:NAME:end -->`` with the date, CPU model, core count and command,
leaving every other section as it was.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import json
import os
import platform
import re
import shlex
import shutil
import sys
import time
import traceback
from pathlib import Path
from types import ModuleType
from typing import Any

from contactkit.errors import ContactkitError

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "benchmarks.md"
WORKDIR = REPO / "bench-out"  # `make clean` removes it

DOC_HEADER = """\
# Benchmarks

Figures written by `python -m benchmarks.run` (`make bench`; `--quick` for the
small sizes, `--only NAME` for one section). Each benchmark measures its
baseline in the same run, on the same machine and data: read the ratios, not
the absolute times, which vary between machines and runs. Each section below
is rewritten by its benchmark between its `bench:` markers; edit the text
outside the markers only.
"""

_NAME_RE = re.compile(r"^[A-Za-z0-9_-]+$")


def discover(broken: dict[str, str] | None = None) -> dict[str, ModuleType]:
    """Every ``benchmarks/bench_*.py`` module by its ``NAME``; checks the interface.

    broken: when given, a module that fails to import is recorded there
    (file name -> one-line error) instead of raising, so one broken benchmark
    does not stop the others.
    """
    found: dict[str, ModuleType] = {}
    for path in sorted(Path(__file__).resolve().parent.glob("bench_*.py")):
        try:
            mod = importlib.import_module(f"{__package__ or 'benchmarks'}.{path.stem}")
        except Exception as exc:
            if broken is None:
                raise
            broken[path.name] = f"{type(exc).__name__}: {exc}".splitlines()[0]
            continue
        name, title, fn = getattr(mod, "NAME", None), getattr(mod, "TITLE", None), getattr(mod, "run", None)
        if not (isinstance(name, str) and _NAME_RE.match(name) and isinstance(title, str) and callable(fn)):
            raise ContactkitError(f"{path.name}: a benchmark module needs NAME (matching [A-Za-z0-9_-]+), "
                                  "TITLE and run(quick, workdir)")
        if name in found:
            raise ContactkitError(f"{path.name}: NAME {name!r} is also used by {found[name].__name__}")
        found[name] = mod
    return found


def machine_info() -> dict[str, Any]:
    """CPU model (``/proc/cpuinfo``), logical cores, Python and platform, today's date (UTC)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))  # what this process may use, not the host's total
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d"),
        "cpu": cpu,
        "cores": cores,
        "python": platform.python_version(),
        "platform": f"{platform.system()} {platform.machine()}",
    }


def check_result(name: str, result: Any) -> dict:
    """The result of ``run`` as the interface says, or a ContactkitError naming what is off."""
    if not isinstance(result, dict):
        raise ContactkitError(f"benchmark {name}: run() must return a dict, got {type(result).__name__}")
    table, notes, figures = result.get("table"), result.get("notes"), result.get("figures")
    if not isinstance(table, list) or not all(isinstance(r, dict) for r in table):
        raise ContactkitError(f"benchmark {name}: 'table' must be a list of dicts (one per row)")
    if not isinstance(notes, str):
        raise ContactkitError(f"benchmark {name}: 'notes' must be a markdown string")
    if not isinstance(figures, dict) or not all(
        isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool) for k, v in figures.items()
    ):
        raise ContactkitError(f"benchmark {name}: 'figures' must map names to numbers")
    return result


def _fmt(v: Any) -> str:
    """A value for a table cell: floats to 4 significant digits, no exponent below 10^15."""
    if isinstance(v, float) and v == v and abs(v) < 1e15:
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def format_table(rows: list[dict]) -> str:
    """Rows as a markdown table; columns in first-seen order, empty cells where a row lacks one."""
    if not rows:
        return "_(no rows)_"
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]

    def cell(v: Any) -> str:
        return "" if v is None else _fmt(v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def markers(name: str) -> tuple[str, str]:
    return f"<!-- bench:{name}:start -->", f"<!-- bench:{name}:end -->"


def render_section(name: str, title: str, result: dict, *, quick: bool, command: str,
                   info: dict, timing: dict) -> str:
    """The markdown of one benchmark's section, markers included.

    timing: ``{"seconds", "load_before", "load_after"}`` from :func:`run_one`.
    """
    start, end = markers(name)
    figures = ", ".join(f"`{k}` = {_fmt(v)}" for k, v in result["figures"].items())
    return "\n".join([
        start,
        f"## {title}",
        "",
        f"_{info['date']}, {info['cpu']}, {info['cores']} cores, Python {info['python']} "
        f"({info['platform']}); {'quick' if quick else 'full'} mode, {timing['seconds']:.0f} s, "
        f"1-min load average {timing['load_before']:.1f} before, {timing['load_after']:.1f} after; "
        f"`{command}`_",
        "",
        format_table(result["table"]),
        "",
        result["notes"].strip(),
        "",
        f"Figures: {figures}" if figures else "Figures: none",
        end,
    ])


def update_doc(path: Path, name: str, section: str) -> None:
    """Put ``section`` between NAME's markers in ``path``; append it (creating the file) if absent.

    Only that span changes; the rest of the file is kept byte for byte.
    """
    import fcntl

    path = Path(path)
    start, end = markers(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Two benchmarks run at once (two shells) must not lose each other's section:
    # read-modify-write under a lock on the folder (no lock file left in docs/).
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        text = path.read_text() if path.exists() else DOC_HEADER
        i, j = text.find(start), text.find(end)
        if (i < 0) != (j < 0) or (i >= 0 and j < i):
            raise ContactkitError(f"{path}: the markers of section {name!r} are unpaired or out of order; "
                                  "fix them by hand")
        if i >= 0:
            text = text[:i] + section + text[j + len(end):]
        else:
            text = text.rstrip("\n") + "\n\n" + section + "\n"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)  # a crash mid-write never leaves half a doc
    finally:
        os.close(fd)  # releases the lock


def _load() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:  # not available on this platform
        return float("nan")


def run_one(mod: ModuleType, *, quick: bool, workdir: Path, keep: bool = False) -> tuple[dict, dict]:
    """Run one benchmark in a fresh ``workdir/NAME``.

    Returns (checked result, ``{"seconds", "load_before", "load_after"}``): the
    load average says whether other work shared the machine meanwhile.
    """
    work = Path(workdir) / mod.NAME
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    load_before, t0 = _load(), time.perf_counter()
    try:
        result = check_result(mod.NAME, mod.run(quick, work))
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    return result, {"seconds": time.perf_counter() - t0, "load_before": load_before, "load_after": _load()}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (each benchmark under about a minute)")
    ap.add_argument("--only", action="append", metavar="NAME", help="run only this benchmark (repeatable)")
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    ap.add_argument("--no-doc", action="store_true", help="print only; leave docs/benchmarks.md alone")
    ap.add_argument("--doc", type=Path, default=DOC, help="the markdown file to update (default docs/benchmarks.md)")
    ap.add_argument("--workdir", type=Path, default=WORKDIR, help="scratch space (default bench-out/)")
    ap.add_argument("--keep", action="store_true", help="keep each benchmark's scratch data")
    args = ap.parse_args(argv)

    broken: dict[str, str] = {}
    benches = discover(broken)
    for file, why in broken.items():
        print(f"benchmarks.run: warning: {file} does not import ({why})", file=sys.stderr)
    if args.list:
        for name, mod in benches.items():
            print(f"{name}: {mod.TITLE}")
        return 0
    unknown = sorted(set(args.only or []) - set(benches))
    if unknown:
        print(f"benchmarks.run: error: unknown benchmark {', '.join(unknown)}; known: {', '.join(benches)}",
              file=sys.stderr)
        return 2
    names = args.only or list(benches)
    info = machine_info()
    command = "python -m benchmarks.run" + ("" if not argv else " " + shlex.join(argv))
    failed = [] if args.only else list(broken)
    for name in names:
        mod = benches[name]
        print(f"== {name}: {mod.TITLE} ({'quick' if args.quick else 'full'})", flush=True)
        try:
            result, timing = run_one(mod, quick=args.quick, workdir=args.workdir, keep=args.keep)
        except Exception:  # noqa: BLE001 - report it and run the others
            traceback.print_exc()
            failed.append(name)
            continue
        print(format_table(result["table"]))
        for k, v in result["figures"].items():
            print(f"  {k} = {v}")
        print(f"  ({timing['seconds']:.0f} s)", flush=True)
        args.workdir.mkdir(parents=True, exist_ok=True)
        (args.workdir / f"{name}.json").write_text(json.dumps(
            {"name": name, "quick": args.quick, **timing, "machine": info, **result},
            indent=2, default=str))
        if not args.no_doc:
            update_doc(args.doc, name, render_section(name, mod.TITLE, result, quick=args.quick,
                                                      command=command, info=info, timing=timing))
    if failed:
        print(f"benchmarks.run: failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
