"""Reproduce docs/results/contact_dynamics.md (thesis ch. III on a CPU).

    python scripts/results_contact_dynamics.py --preset cpu      # the documented run
    python scripts/results_contact_dynamics.py --preset quick    # minutes; a smoke run
    python scripts/results_contact_dynamics.py --quick --out DIR # seconds: tiny data and models (the tests' run)

Steps (each timed): generate spatula episodes → ``pipeline run
contact_dynamics`` → fit the full model and the "no_offset" and
"vision_only" ablations → evaluate them and the rigid-body baseline per
horizon step on the test split and on the unseen tool → closed-loop MPPI
servoing (full model vs rigid baseline; straight and tilted goals; a training
tool and the unseen tool) → write the markdown, JSON and plots, with the
issue's bars checked against the figures.

Every step resumes: raw episodes that exist are kept, the pipeline skips
committed units, and with ``--reuse`` a variant whose run folder already holds
a ``checkpoint.pt`` is loaded instead of trained again. The seconds of the
generation and the pipeline are kept in ``<work>/stage_seconds.json`` by the
run that did them, so a resumed run reports what they cost, not the skip.
``--until pipeline`` stops after the data is made; ``--data W`` reads the raw
episodes and shards of such a work folder W instead of making them (runs and
the page go to ``--work``). ``--quick`` is the ``tiny`` preset (a few short
episodes, a narrow model, one epoch, one closed-loop goal of few steps) in a
temporary work folder unless ``--work`` is given; ``--out DIR`` writes the page
(``DIR/contact_dynamics.md``, its figures ``DIR/figures/contact_dynamics.json``
and plots) there instead of ``--doc``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from .pages import HAND_END, HAND_START, template_for, write_page
from .runs import ROOT
from .runs import git_rev as _git_rev


PRESETS = {
    # ≤ 10k windows; generation plus training of one model inside 90 min on 2 cores
    "cpu": {"episodes": 480, "steps": 40, "window_stride": 2, "epochs": 60, "n_points": 256, "store_points": 512,
            "runs": 5, "max_steps": 20},
    "quick": {"episodes": 24, "steps": 24, "window_stride": 1, "epochs": 2, "n_points": 256, "store_points": 512,
              "runs": 1, "max_steps": 12},
    # --quick: end to end in seconds (a test runs it); the figures mean nothing
    "tiny": {"episodes": 6, "steps": 10, "window_stride": 1, "epochs": 1, "n_points": 64, "store_points": 64,
             "runs": 1, "max_steps": 2, "in_process": True, "tools": ["spatula_a"], "kinds": ["tilted"], "servo": {"goal_steps": 2, "n_samples": 16, "horizon": 2},
             "model": ["model.pointnet_widths=[8,16]", "model.latent=16", "model.wrench_embed=8",
                       "model.action_embed=8", "model.dynamics_hidden=[16]", "model.offset_hidden=[16]",
                       "model.contact_hidden=[8]", "model.line_hidden=[16]", "model.wrench_head_hidden=[16]",
                       "batch_size=8"]},
}
VARIANTS = ("full", "no_offset", "vision_only")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    ap.add_argument("--work", default="results-work/contact_dynamics", help="scratch folder (raw, out, runs)")
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results" / "contact_dynamics.md"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reuse", action="store_true", help="load a variant's existing run_dir/checkpoint.pt")
    ap.add_argument("--until", choices=("pipeline", "all"), default="all", help="stop after this step")
    ap.add_argument("--epochs", type=int, default=None, help="training epochs (default: the preset's)")
    ap.add_argument("--quick", action="store_true", help="the tiny preset in a temporary work folder (seconds)")
    ap.add_argument("--data", default=None, help="a work folder whose raw/ and out/ are made: read, not made again")
    ap.add_argument("--out", default=None, help="write the page, its figures and plots into this folder")
    args = ap.parse_args(argv)
    if args.quick:
        args.preset = "tiny"
        if args.work == ap.get_default("work"):
            import tempfile

            args.work = tempfile.mkdtemp(prefix="contact_dynamics_quick_")
        if args.out is None and args.doc == ap.get_default("doc"):
            args.out = args.work  # never docs/ unless asked
    if args.out is not None:
        args.doc = str(Path(args.out) / "contact_dynamics.md")
    p = dict(PRESETS[args.preset])
    if args.epochs is not None:
        p["epochs"] = args.epochs
    work = Path(args.work).resolve()
    made = Path(args.data).resolve() if args.data else work  # raw/ and out/
    times: dict[str, float] = {}

    import torch

    torch.set_num_threads(2)
    from contactkit.pipeline import jobs
    from contactkit.sim.spatula import generate_spatula_episodes

    stage_file = made / "stage_seconds.json"
    done = json.loads(stage_file.read_text()) if stage_file.exists() else {}

    def record(stage: str, seconds: float, did_work: bool) -> None:
        # a skipped stage reports the seconds of the run that did it (when that run recorded them)
        times[stage] = seconds if did_work or stage not in done else done[stage]
        if did_work:
            done[stage] = seconds
            made.mkdir(parents=True, exist_ok=True)
            stage_file.write_text(json.dumps(done, indent=1))

    raw, out = made / "raw", made / "out"
    if args.data:  # made by an earlier run (--until pipeline): its seconds, as that run recorded them
        if not (out / "datasets" / "contact_dynamics" / "manifest.json").is_file():
            raise SystemExit(f"{out}: no contact_dynamics shards; make them with --until pipeline --work {args.data}")
        times.update({k: done[k] for k in ("generate", "pipeline") if k in done})
    else:
        t = time.perf_counter()
        generated = not raw.exists()
        if generated:
            generate_spatula_episodes(raw, episodes=p["episodes"], seed=args.seed, steps=p["steps"], progress=True)
        record("generate", time.perf_counter() - t, generated)

        t = time.perf_counter()
        rep = jobs.run("contact_dynamics", [f"raw={raw}", f"out={out}", f"samples.n_points={p['store_points']}",
                                              f"samples.window_stride={p['window_stride']}"])
        if rep.exit_code(False):
            print("pipeline failed", file=sys.stderr)
            return 1
        # Per stage: a rerun that only redoes the last stages (say, shards with other settings) still
        # reports what ingest and labelling cost the run that did them.
        ran = {st.stage: st.seconds for st in rep.stages if st.succeeded}
        skipped = [st.stage for st in rep.stages if not st.succeeded]
        per_stage = dict(done.get("pipeline_stages", {}))
        if all(name in per_stage for name in skipped):
            before = sum(per_stage[name] for name in skipped)
        else:  # a record from before per-stage seconds were kept: its whole total (an upper bound)
            before = done.get("pipeline", 0.0)
        if ran:
            per_stage.update(ran)
            done["pipeline_stages"] = per_stage
        record("pipeline", before + sum(ran.values()) if ran else time.perf_counter() - t, bool(ran))
    if args.until == "pipeline":
        print(f"data ready in {out} ({times})")
        return 0
    data = out / "datasets" / "contact_dynamics"
    manifest = json.loads((data / "manifest.json").read_text())

    from contactkit.train.contact_dynamics import metrics_from_predictions, plot_metrics, predict_split
    from contactkit.train.checkpoint import load_model

    evals: dict[str, dict[str, dict]] = {s: {} for s in ("test", "test_unseen")
                                         if manifest["splits"].get(s, {}).get("samples", 0) > 0}
    # The three variants train at the same time, one CPU thread each: on this 2-core VM one process
    # with two threads was slower per epoch than that (thread contention), and the runs are independent.
    procs = {}
    for v in VARIANTS:
        run_dir = work / "runs" / v
        if args.reuse and (run_dir / "checkpoint.pt").is_file():
            print(f"reusing {run_dir / 'checkpoint.pt'}", flush=True)
            continue
        run_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "contactkit", "train", "fit", f"data={data}", "experiment=cd_cpu",
               f"model.variant={v}", f"model.n_points={p['n_points']}", f"trainer.max_epochs={p['epochs']}",
               f"run_dir={run_dir}", "logger=csv", f"seed={args.seed}", "eval_after_fit=false",
               "trainer.enable_progress_bar=false", *p.get("model", [])]
        if p.get("in_process"):  # tiny models: a child process would cost more than the fit
            from contactkit.train.fit import compose, fit

            t0 = time.perf_counter()
            fit(compose("train", cmd[5:]))
            (run_dir / "fit_seconds.json").write_text(json.dumps({"seconds": time.perf_counter() - t0}))
            continue
        log = open(run_dir / "fit.log", "w")
        procs[v] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                     env={**os.environ, "OMP_NUM_THREADS": "1"}), time.perf_counter(), log)
        print(f"training {v}: {' '.join(cmd[1:])} (log {run_dir / 'fit.log'})", flush=True)
    # Poll, so each variant's seconds end when it does, not when the variants before it are collected.
    pending = dict(procs)
    while pending:
        for v, (proc, t0, log) in list(pending.items()):
            if proc.poll() is None:
                continue
            del pending[v]
            log.close()
            if proc.returncode != 0:
                print(f"training {v} failed; see {work / 'runs' / v / 'fit.log'}", file=sys.stderr)
                return 1
            (work / "runs" / v / "fit_seconds.json").write_text(json.dumps({"seconds": time.perf_counter() - t0}))
        if pending:
            time.sleep(2.0)

    models = {}
    for v in VARIANTS:
        run_dir = work / "runs" / v
        if (run_dir / "fit_seconds.json").is_file():
            times[f"fit_{v}"] = json.loads((run_dir / "fit_seconds.json").read_text())["seconds"]
        model, _ = load_model(run_dir / "checkpoint.pt")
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
    closed = evaluate_closed_loop({"full": models["full"], "rigid": "rigid"},
                                  tools=p.get("tools", ["spatula_a", "spatula_d"]),
                                  kinds=tuple(p.get("kinds", ("straight", "tilted"))), runs=p["runs"], seed=args.seed,
                                  cfg=ServoConfig(max_steps=p["max_steps"], **p.get("servo", {})),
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
    from contactkit.sim.spatula import SpatulaScene, episode_tools
    from contactkit.train.contact_dynamics import metrics_from_predictions, predict_split
    from contactkit.train.servo_eval import rigid_baseline_for

    tools = episode_tools(data.parent.parent.parent / "raw")  # from the simulator's truth sidecars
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


def _bars(evals: dict, closed: dict) -> list[str]:
    """The issue's Done-when bars, checked against this run's figures."""
    def met(ok):
        return "met" if ok else "**NOT met**"

    out = []
    test = evals.get("test", {})
    full = test.get("full", {}).get("per_step", [])
    if full:
        rates = [r["contact_rate"] for r in full]
        out.append(f"- contact rate of the test split between 30 % and 70 %: "
                   f"{min(rates):.2f}–{max(rates):.2f}, {met(all(0.3 <= c <= 0.7 for c in rates))}")
        acc = [r["balanced_accuracy"] for r in full]
        out.append(f"- full model, balanced contact accuracy ≥ 95 % at every step: "
                   f"{', '.join(f'{a:.3f}' for a in acc)}, {met(min(acc) >= 0.95)}")
        err = [r["line_error_mm"] for r in full]
        out.append(f"- full model, line error < 5 mm at every step: "
                   f"{', '.join(_fmt(e) for e in err)} mm, {met(all(e is not None and e < 5 for e in err))}")
        for other in ("no_offset", "rigid"):
            o = test.get(other, {}).get("per_step", [])
            if o:
                ok = all(a["line_error_mm"] is not None and b["line_error_mm"] is not None
                         and a["line_error_mm"] < b["line_error_mm"] for a, b in zip(full, o))
                out.append(f"- full model better than {other} on line error at every step: "
                           f"{', '.join(_fmt(b['line_error_mm']) for b in o)} mm, {met(ok)}")
    rows = {(r["model"], r["tool"], r["trajectory"]): r["mean_iou"] for r in closed.get("table", [])}
    for tool in sorted({k[1] for k in rows}):
        f, r = rows.get(("full", tool, "tilted")), rows.get(("rigid", tool, "tilted"))
        if f is not None and r is not None:
            out.append(f"- closed loop, tilted goals on {tool}: learned mean IoU {f:.3f} vs rigid {r:.3f}, "
                       f"{met(f > r)}")
    return out


def _write_doc(path: Path, args, p, manifest, evals, closed, times, figs: Path) -> None:
    from contactkit.sim.spatula import HOLDOUT_TOOLS, TRAINING_TOOLS

    rel = figs.name
    counts = {k: v["samples"] for k, v in manifest["splits"].items()}
    lines = [
        "# Contact-feature dynamics and contact servoing (thesis ch. III) — CPU results",
        "",
        "Reproduce: `python scripts/results_contact_dynamics.py "
        + ("--quick" if args.quick else f"--preset {args.preset}") + ""
        f"{f' --epochs {args.epochs}' if args.epochs is not None else ''}` "
        f"(git revision `{_git_rev()}`; 2-core CPU, no GPU).",
        "",
        "## Data",
        "",
        f"- {p['episodes']} spatula episodes × {p['steps']} actions from `contactkit sim spatula` "
        f"(training tools {', '.join(TRAINING_TOOLS)}; {', '.join(HOLDOUT_TOOLS)} unseen, "
        "see docs/sim-spatula.md#tools), labelled by the pipeline's contact-line labeler "
        f"(scan + F/T), windows of T=3 starting every {p['window_stride']} step(s), "
        f"clouds of {p['store_points']} points, of which the model encodes {p['n_points']}.",
        f"- windows per split: {counts}",
        "- timings (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items()),
        f"- generation + pipeline + training of the full model: "
        f"{sum(times.get(k, 0.0) for k in ('generate', 'pipeline', 'fit_full')) / 60:.0f} min "
        f"(bar: 90 min; generation and pipeline seconds are those of the run that made the data, "
        f"kept in the work folder's stage_seconds.json)",
        "",
        "## Bars of the issue",
        "",
        *_bars(evals, closed),
        "",
        "How the preset's settings were chosen, with the short runs behind each: "
        "[contact_dynamics_exploration.md](contact_dynamics_exploration.md).",
        "",
        "## Open loop, per horizon step (Fig. 3.3)",
        "",
    ]
    for split, res in evals.items():
        lines += [f"### split `{split}`", "",
                  "| model | step | balanced acc | acc. making contact (n) | acc. breaking (n) | contact rate "
                  "| line err (mm, W) | line err (mm, E) | force err (N) | torque err (N·m) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, m in res.items():
            for r in m["per_step"]:
                mk = (f"{_fmt(r.get('make_accuracy'), 2)} ({r['make_windows']})" if "make_windows" in r else "—")
                br = (f"{_fmt(r.get('break_accuracy'), 2)} ({r['break_windows']})" if "break_windows" in r else "—")
                lines.append(f"| {name} | {r['step']} | {r['balanced_accuracy']:.3f} | {mk} | {br} | "
                             f"{r['contact_rate']:.2f} | {_fmt(r['line_error_mm'])} | "
                             f"{_fmt(r.get('line_error_E_mm'))} | {_fmt(r.get('force_error_N'), 2)} | "
                             f"{_fmt(r.get('torque_error_Nm'), 3)} |")
        lines += ["", f"![open loop {split}]({rel}/open_loop_{split}.png)", ""]
    lines += ["## Closed loop: swept-area IoU (Fig. 3.6)", "",
              "| model | tool | trajectory | mean IoU | std | runs |", "|---|---|---|---|---|---|"]
    for r in closed["table"]:
        lines.append(f"| {r['model']} | {r['tool']} | {r['trajectory']} | {r['mean_iou']:.3f} | "
                     f"{r['std_iou']:.3f} | {r['runs']} |")
    lines += ["", f"![closed loop]({rel}/closed_loop_iou.png)", "",
              f"![examples]({rel}/closed_loop_examples.png)", "", "", "## Reading these numbers", "",
              HAND_START, HAND_END]  # the reading is written by hand; a rewrite keeps it
    path.parent.mkdir(parents=True, exist_ok=True)
    write_page(path.stem, "\n".join(lines) + "\n", path.parent, template_for(path, "contact_dynamics"))


if __name__ == "__main__":
    sys.exit(main())
