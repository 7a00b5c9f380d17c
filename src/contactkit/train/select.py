"""``contactkit train select``: pick a run's training length on a validation metric.

A run fitted with ``snapshot_minutes=N`` keeps its weights every N minutes
of training in ``run_dir/snapshots/`` (Lightning ``.ckpt`` files, weights
only). :func:`select_snapshot` turns each snapshot, and the run's final
weights, into a contactkit checkpoint, evaluates it on a validation split
with the family's own evaluation (the same code as ``contactkit train
eval``), and keeps the one with the best value of one metric of its
``metrics.json``. This is early stopping decided after the fact: families
whose validation metric is too costly to compute inside the training loop
(the chapter IV families infer a latent code and mesh per press) use it.

Layout (added to the run directory of ``contactkit.train.fit``)::

    snapshots/snap-epoch=E-step=S.ckpt     written during training
    snapshots/snap-epoch=E-step=S.json     its step and training seconds (``train_seconds_total``)
    snapshots/<name>/checkpoint.pt         each candidate as a contactkit checkpoint
    snapshots/<name>/eval/metrics.json     its validation metrics
    selected/checkpoint.pt                 the chosen candidate (a copy)
    selected/selection.json                metric, split, every candidate's value, the choice

The selected checkpoint's ``train`` section carries ``selected_from`` (the
candidate's name), its epoch and step, and ``train_seconds_total``: the
training seconds until the snapshot, which ``fit`` writes beside it
(``snap-….json``). For snapshots of runs older than that file, the run's
total scaled by the step count (``train_seconds_from: steps``), which is
off when a stage works before its first step.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

from contactkit.errors import ContactkitError
from contactkit.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["select_snapshot", "select_main"]

_SNAP = re.compile(r"snap-epoch=(\d+)-step=(\d+)\.ckpt$")
# What save_checkpoint takes besides the path and the train section.
_CHECKPOINT_FIELDS = ("family", "family_version", "state_dict", "model_config", "config", "data", "stats")


def _candidates(run_dir: Path) -> list[tuple[str, Path]]:
    snaps = []
    for p in sorted((run_dir / "snapshots").glob("snap-*.ckpt")):
        m = _SNAP.search(p.name)
        if m:
            snaps.append((int(m.group(2)), p.stem, p))
    return [(name, p) for _, name, p in sorted(snaps)]


def _as_checkpoint(final: dict, snap_path: Path, out: Path) -> Path:
    """The final checkpoint with a snapshot's weights (Lightning's ``model.`` prefix stripped)."""
    import torch

    snap = torch.load(snap_path, map_location="cpu", weights_only=True)
    state = {k[len("model."):]: v for k, v in snap["state_dict"].items() if k.startswith("model.")}
    missing = set(final["state_dict"]) - set(state)
    if missing:
        raise ContactkitError(f"{snap_path}: snapshot lacks {len(missing)} weights of the run's model "
                              f"(e.g. {sorted(missing)[0]}); was it written by another run?")
    train = dict(final.get("train") or {})
    steps_total = max(int(train.get("steps") or 0), 1)
    step = int(snap.get("global_step", 0))
    total_s = train.get("train_seconds_total", train.get("seconds"))
    clock = snap_path.with_suffix(".json")
    if clock.is_file():  # written by fit beside the snapshot: its own training seconds
        seconds, source = json.loads(clock.read_text()).get("train_seconds_total"), "snapshot"
    else:
        seconds, source = (float(total_s) * step / steps_total) if total_s else None, "steps"
    train.update({"epochs": int(snap.get("epoch", 0)), "steps": step, "snapshot": snap_path.name,
                  "train_seconds_total": seconds, "train_seconds_from": source})
    fields = {k: final[k] for k in _CHECKPOINT_FIELDS if k != "state_dict"}
    return save_checkpoint(out, **fields, state_dict=state, train=train)


def select_snapshot(run_dir: Path, data_dir: Path, metric: str, mode: str = "min", split: str = "val",
                    eval_overrides: dict | None = None) -> dict[str, Any]:
    """Evaluate every snapshot of ``run_dir`` (and its final weights) on ``split``; keep the best.

    metric: a numeric top-level key of the family's ``metrics.json`` (e.g.
    ``patch_cd_mm2``); mode: ``min`` or ``max``. Candidates evaluated before
    (their ``eval/metrics.json`` exists for the same split) are not evaluated
    again, so an interrupted selection resumes. Returns the selection record
    (also written to ``run_dir/selected/selection.json``).
    """
    from contactkit.train.fit import evaluate

    run_dir, data_dir = Path(run_dir), Path(data_dir)
    if mode not in ("min", "max"):
        raise ContactkitError(f"mode={mode!r}: use min or max")
    final_path = run_dir / "checkpoint.pt"
    final = load_checkpoint(final_path)
    cands = _candidates(run_dir)
    if not cands:
        raise ContactkitError(f"{run_dir}: no snapshots (snapshots/snap-*.ckpt); fit with snapshot_minutes=N")
    rows: list[dict[str, Any]] = []
    for i, (name, path) in enumerate([*cands, ("final", None)]):
        cdir = run_dir / "snapshots" / name
        ckpt = cdir / "checkpoint.pt"
        if path is not None and not ckpt.is_file():
            _as_checkpoint(final, path, ckpt)
        elif path is None:
            ckpt = final_path
        mfile = cdir / "eval" / "metrics.json"
        metrics = json.loads(mfile.read_text()) if mfile.is_file() else None
        if metrics is None or metrics.get("split") != split:
            t0 = time.perf_counter()
            metrics = evaluate(ckpt, data_dir, split=split, out_dir=cdir / "eval", eval_overrides=eval_overrides)
            print(f"[contactkit] select: {i + 1}/{len(cands) + 1} {name}: {split} {metric} = "
                  f"{metrics.get(metric)} ({time.perf_counter() - t0:.0f} s)", flush=True)
        value = metrics.get(metric)
        if not isinstance(value, (int, float)):
            raise ContactkitError(f"{mfile}: metric {metric!r} is not a number in the family's metrics "
                                  f"(numeric keys: {sorted(k for k, v in metrics.items() if isinstance(v, (int, float)))})")
        train = load_checkpoint(ckpt)["train"]
        rows.append({"name": name, "checkpoint": str(ckpt), "epoch": train.get("epochs"), "step": train.get("steps"),
                     "train_seconds_total": train.get("train_seconds_total"), metric: float(value),
                     **{k: metrics[k] for k in ("geometry_cd_mm2", "iou", "patch_cd_mm2") if k in metrics
                        and k != metric}})
    best = (min if mode == "min" else max)(rows, key=lambda r: r[metric])
    out = run_dir / "selected"
    # A copy, with the choice recorded in its train section.
    obj = load_checkpoint(Path(best["checkpoint"]))
    save_checkpoint(out / "checkpoint.pt", **{k: obj[k] for k in _CHECKPOINT_FIELDS},
                    train={**obj["train"], "selected_from": best["name"],
                           "selection": {"metric": metric, "mode": mode, "split": split}})
    record = {"metric": metric, "mode": mode, "split": split, "data": str(data_dir), "selected": best["name"],
              "checkpoint": str(out / "checkpoint.pt"), "candidates": rows}
    (out / "selection.json").write_text(json.dumps(record, indent=1))
    print(f"[contactkit] select: {best['name']} ({split} {metric} {best[metric]:.4g}); "
          f"checkpoint: {out / 'checkpoint.pt'}", flush=True)
    return record


def select_main(overrides: list[str]) -> int:
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.from_dotlist(list(overrides)))
    if "run" not in cfg or "data" not in cfg or "metric" not in cfg:
        raise ContactkitError("usage: contactkit train select run=RUN_DIR data=DIR metric=NAME [mode=min|max] "
                              "[split=val] [eval.KEY=VALUE …]")
    select_snapshot(Path(cfg["run"]), Path(cfg["data"]), str(cfg["metric"]), mode=str(cfg.get("mode", "min")),
                    split=str(cfg.get("split", "val")), eval_overrides=cfg.get("eval"))
    return 0

