"""Running the experiments of a results page: fits in child processes two at a time, the val-picked
test evaluation, and the revision and paths a page records."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

from .plans import INFERENCE_GRID

#: The checkout (a page's commands run here; paths under it are written relative to it).
ROOT = Path(__file__).resolve().parents[3]


def git_rev() -> str:
    """The checkout's short revision (``+dirty`` with uncommitted changes), ``unknown`` outside git."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return out + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def fit_in_subprocess(run_dir: Path, overrides: list[str]) -> int:
    """``contactkit train fit … run_dir=RUN`` in a child process on one thread (two run at a time, one per
    core), its output appended to ``RUN/fit.log``; the return code."""
    run_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with open(run_dir / "fit.log", "a") as log:
        return subprocess.run([sys.executable, "-m", "contactkit", "train", "fit", *overrides, f"run_dir={run_dir}"],
                              env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT).returncode


def in_parallel(slots) -> None:
    """Run each callable in its own thread and wait for all; re-raise the first error one raised."""
    errors: list[BaseException] = []

    def guard(fn):
        try:
            fn()
        except BaseException as e:  # noqa: BLE001 (re-raised below)
            errors.append(e)

    threads = [threading.Thread(target=guard, args=(fn,)) for fn in slots]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    if errors:
        raise errors[0]


def test_eval(run_dir: Path, data: Path, p: dict) -> None:
    """Pick the run's training length on val (if not done), then evaluate its kept weights on test; an NDCF
    run's test evaluation first picks its inference settings on val (the preset's ``grid``, else
    INFERENCE_GRID). Reused when done."""
    from contactkit.train.checkpoint import load_checkpoint
    from contactkit.train.fit import evaluate
    from contactkit.train.select import select_snapshot

    if not (run_dir / "selected" / "selection.json").is_file():
        select_snapshot(run_dir, data, metric="patch_cd_mm2", mode="min", split="val",
                        eval_overrides={"limit": p["limit"]} if p["limit"] else None)
    grid = p.get("grid", INFERENCE_GRID) if load_checkpoint(run_dir / "checkpoint.pt")["family"] == "ndcf" else None
    test_file = run_dir / "selected" / "eval" / "metrics.json"
    done = json.loads(test_file.read_text()) if test_file.is_file() else None
    if done is None or (grid and "grid" not in (done.get("eps_selection") or {})):
        over = {**(grid or {}), **({"limit": p["limit"]} if p["limit"] else {})}
        evaluate(run_dir / "selected" / "checkpoint.pt", data, split="test", eval_overrides=over or None)


test_eval.__test__ = False  # not a pytest test


def relative(obj, root: Path = ROOT):
    """Paths under the checkout written relative to it (the JSON is committed; this machine's paths are not)."""
    if isinstance(obj, dict):
        return {k: relative(v, root) for k, v in obj.items()}
    if isinstance(obj, list):
        return [relative(v, root) for v in obj]
    if isinstance(obj, str) and obj.startswith(f"{root}/"):
        return obj[len(str(root)) + 1:]
    return obj


class StageSeconds(dict):
    """``W/stage_seconds.json`` of a results run: each step's wall-clock seconds (a dict), kept across resumed
    runs; :meth:`record` sets one and writes the file at once (a killed run keeps what it measured)."""

    def __init__(self, work: Path):
        self.file = Path(work) / "stage_seconds.json"
        super().__init__(json.loads(self.file.read_text()) if self.file.is_file() else {})

    def record(self, name: str, seconds) -> None:
        self[name] = seconds
        self.file.parent.mkdir(parents=True, exist_ok=True)
        self.file.write_text(json.dumps(self, indent=1))

    def run_job(self, job: str, overrides: list[str]) -> bool:
        """``contactkit pipeline run JOB`` in this process; the seconds of each stage that did work are added to
        its entry of ``pipeline_stages`` (a resumed run keeps those of the stages it skipped, and a stage resumed
        midway adds the rest) and their sum goes to ``pipeline``. False when the job failed (its report
        printed)."""
        from contactkit.pipeline import jobs

        rep = jobs.run(job, overrides)
        if rep.exit_code(False):
            return False
        ran = {st.stage: st.seconds for st in rep.stages if st.succeeded}
        if ran:  # a resumed stage adds the seconds of the units it did to those an earlier call recorded
            prev = dict(self.get("pipeline_stages", {}))
            self["pipeline_stages"] = {**prev, **{k: prev.get(k, 0.0) + v for k, v in ran.items()}}
            self.record("pipeline", sum(self["pipeline_stages"].values()))
        return True


def _resuming(run: Path, overrides: list[str]) -> list[str]:
    """A run an earlier call left without ``checkpoint.pt`` but with Lightning's ``last.ckpt`` resumes from it
    (``resume=last``: its epochs, optimiser and time budget go on) instead of starting again."""
    if (run / "lightning" / "last.ckpt").is_file() and not (run / "checkpoint.pt").is_file():
        print(f"[results] resuming {run.name} from its last epoch", flush=True)
        return [*overrides, "resume=last"]
    return overrides


def train_runs(todo: list[tuple[Path, list[str]]], in_process: bool = False) -> None:
    """Fit each ``(run_dir, overrides)`` of ``todo``: in this process one after the other on one thread (the
    quick presets), else in child processes two at a time (:func:`fit_in_subprocess`); a run an interrupted
    call left half-trained resumes from its last epoch; a failed fit raises RuntimeError naming its log."""
    todo = [(run, _resuming(run, overrides)) for run, overrides in todo]
    if in_process:
        import torch

        from contactkit.train.fit import compose, fit

        torch.set_num_threads(1)
        for run, overrides in todo:
            fit(compose("train", [*overrides, f"run_dir={run}"]))
        return
    queue = list(todo)

    def slot():
        while True:
            try:
                run, overrides = queue.pop(0)  # atomic: the two slots never take the same run
            except IndexError:
                return
            print(f"[results] training {run.name} (log {run / 'fit.log'})", flush=True)
            if fit_in_subprocess(run, overrides) != 0:
                raise RuntimeError(f"training {run.name} failed; see {run / 'fit.log'}")

    in_parallel([slot, slot])


def page_parser(doc: str, page: str, presets, work_help: str = "work folder W (raw, out, runs)",
                plan_help: str = "print the commands the preset runs and stop", until: bool = False):
    """The arguments every generated page's command shares: ``--preset`` (default cpu), ``--work`` (default
    ``results-work/<page>``), ``--doc``, ``--out``, ``--quick``, ``--plan`` and with ``until`` ``--until
    generate|pipeline|train|all``; the module docstring's first line as the description. Pass the parsed arguments through :func:`settle_quick`."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(presets), default="cpu")
    ap.add_argument("--work", default=f"results-work/{page}", help=work_help)
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results" / f"{page}.md"))
    ap.add_argument("--out", default=None, help="write the page, its figures and plots into this folder")
    ap.add_argument("--quick", action="store_true", help="the quick preset in a temporary work folder (seconds)")
    ap.add_argument("--plan", action="store_true", help=plan_help)
    if until:
        ap.add_argument("--until", choices=("generate", "pipeline", "train", "all"), default="all",
                        help="stop after this step")
    return ap


def settle_quick(args, ap, page: str) -> None:
    """``--quick``: the quick preset, in a temporary work folder unless ``--work`` is given, and the page in the
    work folder unless ``--out`` or ``--doc`` is (never docs/ unless asked); ``--out DIR``: the page at
    ``DIR/<page>.md``."""
    if args.quick:
        args.preset = "quick"
        if args.work == ap.get_default("work"):
            import tempfile

            args.work = tempfile.mkdtemp(prefix=f"{page}_quick_")
        if args.out is None and args.doc == ap.get_default("doc"):
            args.out = args.work
    if args.out is not None:
        args.doc = str(Path(args.out) / f"{page}.md")


def settle_page(args, ap, page: str, presets, plan) -> tuple[dict, Path] | None:
    """:func:`settle_quick`, then the preset and the resolved work folder; with ``--plan``, print what
    ``plan(preset, work)`` lists and return None (the command runs nothing)."""
    settle_quick(args, ap, page)
    p = presets[args.preset]
    work = Path(args.work).resolve()
    if args.plan:
        print("\n".join(plan(p, work)))
        return None
    return p, work


def save_figure(fig, path: Path) -> Path:
    """A page's PNG: tight layout, 110 dpi, its folder made, the figure closed; returns ``path``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
