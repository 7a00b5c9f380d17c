"""Reading what ``contactkit train select`` and the evaluations left in a run folder
(``RUN/selected/selection.json``, ``RUN/selected/eval/metrics.json``) and in a raw folder."""

from __future__ import annotations

import json
import time
from pathlib import Path

from .plans import kept_run_candidates


def picked(run_dir: Path) -> dict:
    """What a run's evaluation picked on the preset's val presses (``selected/eval/metrics.json``,
    ``eps_selection``: ε, η, steps and the grid); {} for a run without it (the baseline)."""
    own = Path(run_dir) / "selected" / "eval" / "metrics.json"
    return (json.loads(own.read_text()).get("eps_selection") or {}) if own.is_file() else {}


def selection(run_dir: Path) -> dict | None:
    """``train select``'s record of a run (candidates, the selected one), None when not selected yet."""
    f = Path(run_dir) / "selected" / "selection.json"
    return json.loads(f.read_text()) if f.is_file() else None


def selected_candidate(sel: dict | None) -> dict | None:
    """The candidate ``train select`` kept (its name is ``selected``), None if there is none."""
    if not sel:
        return None
    return next((c for c in sel.get("candidates", []) if c["name"] == sel.get("selected")), None)


def val_figure(run_dir: Path) -> float | None:
    """A run's val patch CD at what it picked: the best point of its inference grid (NDCF), else its kept
    snapshot's figure (the baseline); None when the run has neither."""
    chosen = picked(run_dir)
    if chosen.get("grid"):
        return min(g["val_patch_cd_mm2"] for g in chosen["grid"])
    kept = selected_candidate(selection(run_dir))
    return None if kept is None else kept["patch_cd_mm2"]


def quarantined(raw: Path) -> int:
    """Presses of a generated raw folder that the simulation check quarantined (its ``errors.jsonl``)."""
    errors = Path(raw) / "errors.jsonl"
    return sum(1 for line in errors.read_text().splitlines() if line.strip()) if errors.is_file() else 0


def kept_runs(runs: Path) -> list[tuple[str, str, Path]]:
    """(key, label, run dir) of every run with val-picked weights: the baseline first, then NDCF as reported."""
    return [(k, label, d) for k, label, d in kept_run_candidates(Path(runs))
            if (d / "selected" / "checkpoint.pt").is_file()]


def fmt_settings(st: dict | None) -> str:
    """``ε, η, steps`` of picked settings, ``–`` for none."""
    return ", ".join(f"{st[k]:g}" for k in ("eps", "eta", "steps")) if st else "–"


def eval_at_picked(sel: Path, data: Path, split: str, name: str) -> tuple[dict | None, list[dict], float | None]:
    """Evaluate a run's kept weights (``RUN/selected``) on another dataset with the ε, η and latent steps it
    picked on the preset's val presses (``selected/eval/metrics.json``); nothing is selected on that dataset.
    Writes ``selected/<name>``, reused when done at those settings. Returns (settings or None for a run without
    them, per-press rows, seconds spent or None when reused)."""
    from contactkit.train.fit import evaluate

    chosen = picked(sel.parent)
    settings = {k: chosen[k] for k in ("eps", "eta", "steps") if chosen.get(k) is not None}
    out_dir = sel / name
    done = json.loads((out_dir / "metrics.json").read_text()) if (out_dir / "metrics.json").is_file() else None
    used = (done or {}).get("inference") or {}
    seconds = None
    if done is None or any(used.get(k) != v for k, v in settings.items()):
        t = time.perf_counter()
        over = {"select_eps": [], "select_eta": [], "select_steps": [], **settings} if settings else None
        evaluate(sel / "checkpoint.pt", data, split=split, out_dir=out_dir, eval_overrides=over)
        seconds = time.perf_counter() - t
    return settings or None, json.loads((out_dir / "trials.json").read_text()), seconds
