#!/usr/bin/env python
"""Reproduce docs/results/contact_dynamics.md (thesis ch. III on a CPU).

    python scripts/results_contact_dynamics.py --preset cpu      # the documented run
    python scripts/results_contact_dynamics.py --preset quick    # minutes; a smoke run

Steps (each timed): generate spatula episodes → ``pipeline run
contact_dynamics`` → fit the full model and the "no_offset" and
"vision_only" ablations → evaluate them and the rigid-body baseline per
horizon step on the test split and on the unseen tool → closed-loop MPPI
servoing (full model vs rigid baseline; straight and tilted goals; a training
tool and the unseen tool) → write the markdown, JSON and plots.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

PRESETS = {
    # ≤ 10k windows; generation plus training of one model well inside 90 min on 2 cores
    "cpu": {"episodes": 240, "steps": 40, "epochs": 12, "n_points": 256, "runs": 3, "max_steps": 20},
    "quick": {"episodes": 24, "steps": 24, "epochs": 2, "n_points": 256, "runs": 1, "max_steps": 12},
}
VARIANTS = ("full", "no_offset", "vision_only")


def _git_rev() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    ap.add_argument("--work", default="results-work/contact_dynamics", help="scratch folder (raw, out, runs)")
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results" / "contact_dynamics.md"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    p = PRESETS[args.preset]
    work = Path(args.work).resolve()
    times: dict[str, float] = {}

    import numpy as np
    import torch

    torch.set_num_threads(2)
    from contactkit.pipeline import jobs
    from contactkit.sim.spatula import generate_spatula_episodes

    t = time.perf_counter()
    raw = work / "raw"
    if not raw.exists():
        generate_spatula_episodes(raw, episodes=p["episodes"], seed=args.seed, steps=p["steps"], progress=True)
    times["generate"] = time.perf_counter() - t

    t = time.perf_counter()
    out = work / "out"
    rep = jobs.run("contact_dynamics", [f"raw={raw}", f"out={out}", f"samples.n_points={p['n_points']}"])
    if rep.exit_code(False):
        print("pipeline failed", file=sys.stderr)
        return 1
    times["pipeline"] = time.perf_counter() - t
    data = out / "datasets" / "contact_dynamics"
    manifest = json.loads((data / "manifest.json").read_text())

    from contactkit.train.contact_dynamics import metrics_from_predictions, plot_metrics, predict_split
    from contactkit.train.fit import compose, fit
    from contactkit.train.checkpoint import load_model

    evals: dict[str, dict[str, dict]] = {s: {} for s in ("test", "test_unseen")
                                         if manifest["splits"].get(s, {}).get("samples", 0) > 0}
    models = {}
    for v in VARIANTS:
        t = time.perf_counter()
        cfg = compose("train", [f"data={data}", "experiment=cd_cpu", f"model.variant={v}",
                                f"model.n_points={p['n_points']}", f"trainer.max_epochs={p['epochs']}",
                                f"run_dir={work / 'runs' / v}", "logger=csv", f"seed={args.seed}"])
        res = fit(cfg)
        times[f"fit_{v}"] = time.perf_counter() - t
        model, _ = load_model(Path(res["checkpoint"]))
        models[v] = model
        for split in evals:
            evals[split][v] = metrics_from_predictions(predict_split(model, data, split))

    # The rigid-body baseline has the tool geometry instead of a learned model.
    rigid_rows = {}
    for split in evals:
        rigid_rows[split] = _rigid_eval(data, split, manifest)
        if rigid_rows[split]:
            evals[split]["rigid"] = rigid_rows[split]

    figs = Path(args.doc).with_suffix("")
    figs.mkdir(parents=True, exist_ok=True)
    for split, res in evals.items():
        plot_metrics(res, figs / f"open_loop_{split}.png")

    t = time.perf_counter()
    from contactkit.datasets.contact_dynamics import ContactDynamicsDataConfig
    from contactkit.train.servo_eval import ServoConfig, evaluate_closed_loop

    data_cfg = ContactDynamicsDataConfig.from_mapping(manifest["provenance"]["config"]["samples"])
    closed = evaluate_closed_loop({"full": models["full"], "rigid": "rigid"}, tools=["spatula_a", "spatula_d"],
                                  runs=p["runs"], seed=args.seed, cfg=ServoConfig(max_steps=p["max_steps"]),
                                  data_cfg=data_cfg, out_dir=figs)
    times["closed_loop"] = time.perf_counter() - t
    (figs / "open_loop.json").write_text(json.dumps(evals, indent=1))
    _write_doc(Path(args.doc), args, p, manifest, evals, closed, times, figs)
    print(f"wrote {args.doc}")
    return 0


def _rigid_eval(data: Path, split: str, manifest: dict) -> dict | None:
    """Rigid baseline per horizon step; windows are grouped by their episode's tool."""
    import numpy as np

    from contactkit.errors import ContactkitError
    from contactkit.sim.spatula import SpatulaScene
    from contactkit.train.contact_dynamics import metrics_from_predictions, predict_split
    from contactkit.train.servo_eval import rigid_baseline_for

    # Tool of each episode, from the simulator's truth sidecar.
    raw = data.parent.parent.parent / "raw"
    tools = {}
    for ep in raw.iterdir():
        tj = ep / "truth" / "tool.json"
        if tj.is_file():
            tools[ep.name] = json.loads(tj.read_text())["name"]
    parts = []
    for tool in sorted(set(tools.values())):
        model = rigid_baseline_for(SpatulaScene(tool))
        try:
            parts.append(predict_split(model, data, split, episodes={e for e, t in tools.items() if t == tool}))
        except ContactkitError:
            continue  # no windows of this tool in the split
    if not parts:
        return None
    merged = {k: np.concatenate([pp[k] for pp in parts if k in pp]) for k in parts[0]}
    return metrics_from_predictions(merged)


def _fmt(x, nd=1):
    return "—" if x is None else f"{x:.{nd}f}"


def _write_doc(path: Path, args, p, manifest, evals, closed, times, figs: Path) -> None:
    rel = figs.name
    counts = {k: v["samples"] for k, v in manifest["splits"].items()}
    lines = [
        "# Contact-feature dynamics and contact servoing (thesis ch. III) — CPU results",
        "",
        f"Reproduce: `python scripts/results_contact_dynamics.py --preset {args.preset}` "
        f"(git revision `{_git_rev()}`; 2-core CPU, no GPU).",
        "",
        "## Data",
        "",
        f"- {p['episodes']} spatula episodes × {p['steps']} actions from `contactkit sim spatula` "
        f"(training tools spatula_a–c; spatula_d unseen), labelled by the pipeline's contact-line labeler "
        f"(scan + F/T), windows of T=3, {p['n_points']}-point clouds.",
        f"- windows per split: {counts}",
        "- timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items()),
        "",
        "## Open loop, per horizon step (Fig. 3.3)",
        "",
    ]
    for split, res in evals.items():
        lines += [f"### split `{split}`", "",
                  "| model | step | balanced acc | contact rate | line err (mm, W) | force err (N) | torque err (N·m) |",
                  "|---|---|---|---|---|---|---|"]
        for name, m in res.items():
            for r in m["per_step"]:
                lines.append(f"| {name} | {r['step']} | {r['balanced_accuracy']:.3f} | {r['contact_rate']:.2f} | "
                             f"{_fmt(r['line_error_mm'])} | {_fmt(r.get('force_error_N'), 2)} | "
                             f"{_fmt(r.get('torque_error_Nm'), 3)} |")
        lines += ["", f"![open loop {split}]({rel}/open_loop_{split}.png)", ""]
    lines += ["## Closed loop: swept-area IoU (Fig. 3.6)", "",
              "| model | tool | trajectory | mean IoU | std | runs |", "|---|---|---|---|---|---|"]
    for r in closed["table"]:
        lines.append(f"| {r['model']} | {r['tool']} | {r['trajectory']} | {r['mean_iou']:.3f} | "
                     f"{r['std_iou']:.3f} | {r['runs']} |")
    lines += ["", f"![closed loop]({rel}/closed_loop_iou.png)", "",
              f"![examples]({rel}/closed_loop_examples.png)", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
