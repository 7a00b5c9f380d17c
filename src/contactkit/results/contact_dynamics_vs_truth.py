#!/usr/bin/env python
"""Score contact-dynamics runs against the simulator's true contact lines, not the labels.

    python scripts/contact_dynamics_vs_truth.py --work results-work/contact_dynamics [--split test] RUN...

The open-loop eval (``contactkit train eval``) measures a model against the labels in its shards: what a
lab with real scans can measure. Scenes from ``contactkit sim spatula`` also write the true line of every
step (``truth/contact.npz``), so there two labelers (or two label settings) can be compared by what their
models learn of the real contact. For each RUN (a run folder with ``checkpoint.pt``, trained on the
shards of ``<work>/out``) this prints, per horizon step, the mean and median world-frame line error of
the rollout (poses propagated by the model, as in the eval) against the true line, and the labels' own
error against it, over the windows where both the label and the truth say contact; and both at step 0 per
tool (each episode's ``truth/tool.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch


def score(work: Path, run: Path, split: str) -> dict:
    from contactkit.datasets.loader import ShardDataset
    from contactkit.models.contact_dynamics import encoder_inputs
    from contactkit.pipeline.labelers.contact_line import line_error
    from contactkit.sim.spatula import episode_tools
    from contactkit.train.checkpoint import load_model

    model, _ = load_model(run / "checkpoint.pt")
    ds = ShardDataset(work / "out" / "datasets" / "contact_dynamics", split, shuffle=False, rank=0, world_size=1)
    truth: dict[str, dict] = {}
    tools = episode_tools(work / "raw")
    model_err: dict[int, list] = {}
    label_err: dict[int, list] = {}
    per_tool: dict[str, dict[str, list]] = {}  # tool -> model / label errors at step 0
    batch: list[dict] = []

    def flush() -> None:
        keys = ("points", "wrench_hist", "action", "X_WE", "prev_wrench", "prev_action")
        b = {k: torch.as_tensor(np.stack([s[k] for s in batch])) for k in keys if k in batch[0]}
        with torch.no_grad():
            z = model.encode(b["points"][:, 0], **encoder_inputs(model.cfg, b, 0))
            out = model.unroll(z, b["action"], b["X_WE"][:, 0])
        line_W = out["line_W"].numpy()
        for i, s in enumerate(batch):
            # The key numbers an episode's samples (docs/data-layout.md); the window's first command
            # is the sample's ``step`` field (they differ with window_stride > 1 or skipped windows).
            episode, step = s["__key__"].split("__")[0], s["step"]
            if episode not in truth:
                path = work / "raw" / episode / "truth" / "contact.npz"
                if not path.is_file():
                    raise SystemExit(f"{path}: no truth file (only contactkit sim spatula episodes have one)")
                truth[episode] = dict(np.load(path))
            d, t0 = truth[episode], int(step)
            for t in range(line_W.shape[1]):
                if s["contact"][t] and d["contact"][t0 + t]:
                    m = line_error(line_W[i, t], d["line_W"][t0 + t])
                    lab = line_error(s["line_W"][t], d["line_W"][t0 + t])
                    model_err.setdefault(t, []).append(m)
                    label_err.setdefault(t, []).append(lab)
                    if t == 0:
                        tool = per_tool.setdefault(tools.get(episode, "?"), {"model": [], "label": []})
                        tool["model"].append(m)
                        tool["label"].append(lab)
        batch.clear()

    for s in ds:
        batch.append(s)
        if len(batch) == 128:
            flush()
    if batch:
        flush()
    steps = sorted(model_err)
    return {"run": str(run), "split": split, "windows": {t: len(model_err[t]) for t in steps},
            "model_vs_truth_mm": [round(float(np.mean(model_err[t])) * 1e3, 2) for t in steps],
            "model_vs_truth_median_mm": [round(float(np.median(model_err[t])) * 1e3, 2) for t in steps],
            "labels_vs_truth_mm": [round(float(np.mean(label_err[t])) * 1e3, 2) for t in steps],
            "step0_by_tool_mm": {tool: {"model_vs_truth": round(float(np.mean(e["model"])) * 1e3, 2),
                                        "labels_vs_truth": round(float(np.mean(e["label"])) * 1e3, 2),
                                        "windows": len(e["model"])} for tool, e in sorted(per_tool.items())}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--work", required=True, help="the results script's work folder (raw/, out/)")
    ap.add_argument("--split", default="test")
    ap.add_argument("runs", nargs="+", help="run folders holding checkpoint.pt")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    for run in args.runs:
        print(json.dumps(score(Path(args.work), Path(run), args.split)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
