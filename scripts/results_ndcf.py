#!/usr/bin/env python
"""Reproduce docs/results/ndcf.md (thesis ch. IV on a CPU).

    python scripts/results_ndcf.py --preset cpu      # the documented run (about 90 min on 2 cores)
    python scripts/results_ndcf.py --preset quick    # minutes; a smoke run

Steps (each timed; a step whose output exists is reused, so a killed run
resumes): FEM presses with Drake (``contactkit sim press``) → ``pipeline run
ndcf`` (labels, rotation copies, shards) → ``stage=pretrain`` (O) →
``stage=train`` (NDCF) → the 4.5.1 baseline for the same wall-clock time →
evaluation of both on the held-out test presses (Table 4.1 / 4.2, pictures)
→ the markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

PRESETS = {
    # at most 200 presses, about 6k query points per step, training within 60 min on 2 cores
    "cpu": {"presses": 200, "rotations": 4, "pretrain_epochs": 30, "train_minutes": 45.0, "limit": None},
    "quick": {"presses": 12, "rotations": 2, "pretrain_epochs": 2, "train_minutes": 1.0, "limit": 3},
}


def _git_rev() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return out + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _hms(minutes: float) -> str:
    s = int(round(minutes * 60))
    return f"00:{s // 3600:02d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _fit(overrides: list[str]) -> dict:
    """One fit in this process."""
    from contactkit.train.fit import compose, fit

    return fit(compose("train", overrides))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    ap.add_argument("--work", default="results-work/ndcf", help="scratch folder (raw, out, runs)")
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results" / "ndcf.md"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    p = PRESETS[args.preset]
    work = Path(args.work).resolve()
    raw, out, runs = work / "raw", work / "out", work / "runs"
    data = out / "datasets" / "ndcf"
    times: dict[str, float] = {}

    import torch

    torch.set_num_threads(2)
    from contactkit.pipeline import jobs

    t = time.perf_counter()
    jobs.run("fem_generate", [f"out={raw}", f"generate.episodes={p['presses']}", "generate.terrain=all",
                              f"generate.seed={args.seed}"])
    times["generate"] = time.perf_counter() - t
    t = time.perf_counter()
    jobs.run("ndcf", [f"raw={raw}", f"out={out}", f"samples.rotations={p['rotations']}"])
    times["label"] = time.perf_counter() - t
    manifest = json.loads((data / "manifest.json").read_text())

    common = [f"data={data}", "logger=csv", "trainer.enable_progress_bar=false", f"seed={args.seed}"]
    evals = ["+eval.limit=" + str(p["limit"])] if p["limit"] else []
    pre_ckpt = runs / "ndcf_cpu_pretrain" / "checkpoint.pt"
    if not pre_ckpt.is_file():
        t = time.perf_counter()
        _fit(["model=ndcf", "experiment=ndcf_pretrain_cpu", *common, f"run_dir={pre_ckpt.parent}",
              f"trainer.max_epochs={p['pretrain_epochs']}"])
        times["pretrain"] = time.perf_counter() - t
    budget = _hms(p["train_minutes"])
    # NDCF and the baseline train at the same time, one core and one thread each, for the same
    # wall-clock budget (4.5.1: "trained on the same data for the same wall-clock budget").
    jobs_ = {"ndcf": (runs / "ndcf_cpu_train",
                      ["model=ndcf", "experiment=ndcf_cpu", "stage=train", f"model.pretrained={pre_ckpt}",
                       "trainer.max_epochs=100000", f"+trainer.max_time={budget}"]),
             "baseline": (runs / "ndcf_baseline_cpu",
                          ["model=ndcf_baseline", "experiment=ndcf_baseline_cpu", f"trainer.max_time={budget}"])}
    procs, t = {}, time.perf_counter()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    from contactkit.train.checkpoint import load_checkpoint

    for name, (run_dir, over) in jobs_.items():
        done = (run_dir / "eval" / "metrics.json").is_file()
        last = run_dir / "lightning" / "last.ckpt"
        trained = load_checkpoint(run_dir / "checkpoint.pt")["train"] if done else {}
        if done and trained.get("train_seconds_total", trained.get("seconds", 0)) < 60 * (p["train_minutes"] - 1):
            # A run of a smaller budget (or one killed part-way) is continued to the budget:
            # Lightning restores its weights, optimiser and elapsed time from last.ckpt.
            over = [*over, f"resume={last}"]
            (run_dir / "eval" / "metrics.json").unlink()
            done = False
        elif not done and last.is_file():
            over = [*over, f"resume={last}"]
        if not done:
            run_dir.mkdir(parents=True, exist_ok=True)
            log = open(run_dir / "fit.log", "a")
            procs[name] = subprocess.Popen([sys.executable, "-m", "contactkit", "train", "fit", *over, *common,
                                            *evals, f"run_dir={run_dir}"], env=env, stdout=log,
                                           stderr=subprocess.STDOUT, cwd=ROOT)
    for name, proc in procs.items():
        if proc.wait() != 0:
            raise SystemExit(f"{name} training failed: see {jobs_[name][0] / 'fit.log'}")
    if procs:
        times["train+eval (ndcf and baseline in parallel)"] = time.perf_counter() - t
    nd_metrics = jobs_["ndcf"][0] / "eval" / "metrics.json"
    if "eps_selection" not in json.loads(nd_metrics.read_text()):
        # Evaluated before the preset selected ε on the val presses: evaluate again with the selection.
        from contactkit.train.fit import compose, evaluate

        want = compose("train", ["model=ndcf", "experiment=ndcf_cpu", f"data={data}"])["eval"]
        t = time.perf_counter()
        evaluate(jobs_["ndcf"][0] / "checkpoint.pt", data, eval_overrides=want)
        times["eval ndcf (eps selected on val)"] = time.perf_counter() - t
    results = {}
    for name, (run_dir, _) in jobs_.items():
        results[name] = json.loads((run_dir / "eval" / "metrics.json").read_text())
        results[name]["train"] = load_checkpoint(run_dir / "checkpoint.pt")["train"]
    figs = Path(args.doc).with_suffix("")
    figs.mkdir(parents=True, exist_ok=True)
    for name, (run_dir, _) in jobs_.items():
        for png in results[name].get("plots", []):
            shutil.copy(run_dir / "eval" / png, figs / png)
    results["pretrain"] = {"train": load_checkpoint(pre_ckpt)["train"]}
    _write_doc(Path(args.doc), args, p, manifest, results, times, figs)
    print(f"wrote {args.doc}")
    return 0


def _fmt(m, nd=3):
    return "–" if not m else f"{m['mean']:.{nd}f} ({m['std']:.{nd}f})"


def _eps02(nd: dict) -> str:
    v = nd.get("eps_selection", {}).get("test_patch_cd_mm2_at_0.2")
    return "see trials.json" if v is None else f"{v:.2f} mm²"


def _write_doc(path: Path, args, p, manifest, results, times, figs: Path) -> None:
    nd, bl = results["ndcf"], results["baseline"]
    s_nd, s_bl = nd["summary"]["all"], bl["summary"]["all"]
    splits = {k: v["samples"] for k, v in manifest["splits"].items()}
    presses = {k: len({t["episode"] for t in rows}) for k, rows in manifest["ndcf"]["trials"].items()}
    bars = {"IoU >= 0.95": nd["iou"] >= 0.95, "deformed CD < 2 mm²": nd["geometry_cd_mm2"] < 2.0,
            "beats baseline on deformed CD": nd["geometry_cd_mm2"] < bl["geometry_cd_mm2"],
            "beats baseline on IoU": nd["iou"] > bl["iou"],
            "beats baseline on patch CD": (nd["patch_cd_mm2"] or 1e9) < (bl["patch_cd_mm2"] or 1e9)}
    lines = [
        "# NDCF on FEM presses (thesis ch. IV), CPU preset",
        "",
        f"_Written by `python scripts/results_ndcf.py --preset {args.preset}` at git revision `{_git_rev()}`, "
        f"{time.strftime('%Y-%m-%d')}; 2-core CPU, no GPU._",
        "",
        "## Result",
        "",
        "Held-out test presses (never seen in training; rotation copy 0 of each), thesis 4.5.2 metrics: deformed "
        "geometry Chamfer distance (mm², 10k points), volumetric IoU (100k samples), contact patch Chamfer (mm², "
        "300 points after 1 mm voxel downsampling); mean (std).",
        "",
        "| method | presses | deformed CD mm² | IoU | patch CD mm² | no patch |",
        "|---|---|---|---|---|---|",
        f"| NDCF (ours) | {s_nd['trials']} | {_fmt(s_nd['geometry_cd_mm2'])} | {_fmt(s_nd['iou'])} | "
        f"{_fmt(s_nd['patch_cd_mm2'], 2)} | {s_nd['no_patch']} |",
        f"| point-cloud baseline (4.5.1) | {s_bl['trials']} | {_fmt(s_bl['geometry_cd_mm2'])} | {_fmt(s_bl['iou'])} | "
        f"{_fmt(s_bl['patch_cd_mm2'], 2)} | {s_bl['no_patch']} |",
        "| thesis Table 4.1, NDCF (sim, 298 presses) | 298 | 0.910 (0.158) | 0.987 (0.007) | 22.840 (40.414) | 2 |",
        "| thesis Table 4.1, baseline | 298 | 5.746 (1.091) | 0.817 (0.058) | 36.537 (19.046) | – |",
        "",
        (f"NDCF's contact threshold ε = {nd['eps_selection']['eps']} was picked on the {nd['eps_selection']['val_presses']} "
         "val presses from " + ", ".join(f"{e} ({m:.1f} mm²)" for e, m in nd["eps_selection"]["val_patch_cd_mm2"].items())
         + " (mean val patch CD), as 4.5.3 selects its inference settings on validation presses; the thesis's "
         "ε = 0.2 on the test presses: " + _eps02(nd) + ".") if nd.get("eps_selection") else "",
        "",
        "Per terrain:",
        "",
        "| method (terrain) | presses | deformed CD mm² | IoU | patch CD mm² |",
        "|---|---|---|---|---|",
    ]
    for label, res in (("NDCF", nd), ("baseline", bl)):
        for terrain, b in res["summary"].items():
            if terrain != "all":
                lines.append(f"| {label} ({terrain}) | {b['trials']} | {_fmt(b['geometry_cd_mm2'])} | {_fmt(b['iou'])} | "
                             f"{_fmt(b['patch_cd_mm2'], 2)} |")
    lines += [
        "",
        "Timing per press on this CPU (Table 4.2; the evaluation run inside each training process, one "
        "thread each, both processes at once):",
        "",
        "| method | inference s | meshing s |",
        "|---|---|---|",
        f"| NDCF | {_fmt(s_nd['infer_s'])} | {_fmt(s_nd['mesh_s'])} |",
        f"| baseline | {_fmt(s_bl['infer_s'])} | {_fmt(s_bl['mesh_s'])} |",
        "| thesis Table 4.2 NDCF (GPU) | 0.173 (0.006) | 1.906 (0.378) |",
        "",
        "The fixed-protocol timing (1024 points, 100 latent steps, 64³ mesh, 2 threads) is in "
        "[docs/benchmarks.md](../benchmarks.md#ndcf).",
        "",
        "Bars of the issue: " + "; ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in bars.items()) + ".",
        "",
        "## Reading the numbers",
        "",
        f"- The baseline is 4.5.1's encoder-decoder with one change for CPU training: its decoders output offsets "
        f"from points on the nominal cube instead of absolute points (`contactkit.models.ndcf_baseline`). It is much "
        f"stronger on geometry than the thesis's baseline ({_fmt(s_bl['geometry_cd_mm2'])} vs 5.746 mm² deformed CD), "
        "so it is a harder bar for NDCF than Table 4.1's.",
        "- Where NDCF's patch Chamfer is large, the predicted patch covers the main contact but misses a second, "
        "smaller one (for example a second ridge: see the ridges picture): the contact field T follows "
        "the code inferred from the partial cloud, and a contact the cameras barely see moves the geometry little.",
        "",
        "## Pictures",
        "",
        "Predicted vs true deformed geometry and contact patch, the first test press of each terrain "
        "(like Fig. 4.6 / 4.7):",
        "",
    ]
    for name, res in (("NDCF", nd), ("baseline", bl)):
        for png in res.get("plots", []):
            lines.append(f"![{name} {png}]({figs.name}/{png})")
            lines.append("")
    tr_nd, tr_bl = nd["train"], bl["train"]
    lines += [
        "## Data and training",
        "",
        f"- Presses: {p['presses']} generated with Drake's FEM (`contactkit sim press --terrain all`, seed "
        f"{args.seed}), {len(manifest['ndcf']['pruned'])} pruned for contact area under 1e-5 m² (4.4.3.1); quarantined "
        "presses (not at rest, failed) are listed in the raw folder's errors.jsonl.",
        f"- Trials (×{p['rotations']} rotation copies about z_E): {splits}; presses per split: {presses} (split by "
        "press, so the copies of a press share a split).",
        f"- NDCF: `stage=pretrain` ({p['pretrain_epochs']} epochs of O on the nominal samples, "
        f"{results['pretrain']['train']['seconds'] / 60:.1f} min), then `stage=train` "
        f"for {tr_nd.get('train_seconds_total', tr_nd['seconds']) / 60:.1f} min ({tr_nd['epochs']} epochs, {tr_nd['steps']} steps; 4 trials × "
        "(1000 off-surface + 500 surface) points per step).",
        f"- Baseline: the same trials, {tr_bl.get('train_seconds_total', tr_bl['seconds']) / 60:.1f} min ({tr_bl['epochs']} epochs, {tr_bl['steps']} "
        "steps), camera-subset augmentation; its surface cloud is meshed by Poisson reconstruction for the IoU.",
        "- Wall time of each step of this script (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items())
        + " (steps reused from an earlier run are not listed).",
        "",
        "## Reproduce",
        "",
        "```",
        f"python scripts/results_ndcf.py --preset {args.preset}",
        "```",
        "",
        "which runs:",
        "",
        "```",
        f"contactkit sim press --out RAW --episodes {p['presses']} --terrain all --seed {args.seed}",
        f"contactkit pipeline run ndcf raw=RAW out=OUT samples.rotations={p['rotations']}",
        "contactkit train fit model=ndcf experiment=ndcf_pretrain_cpu data=OUT/datasets/ndcf",
        f"contactkit train fit model=ndcf experiment=ndcf_cpu stage=train data=OUT/datasets/ndcf "
        f"trainer.max_epochs=100000 +trainer.max_time={_hms(p['train_minutes'])}",
        f"contactkit train fit model=ndcf_baseline experiment=ndcf_baseline_cpu data=OUT/datasets/ndcf "
        f"trainer.max_time={_hms(p['train_minutes'])}",
        "```",
        "",
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    (path.parent / f"{path.stem}.json").write_text(json.dumps(_relative({"results": results, "times": times}),
                                                              indent=1, default=str))


def _relative(obj):
    """Paths under the checkout written relative to it (the JSON is committed; this machine's paths are not)."""
    if isinstance(obj, dict):
        return {k: _relative(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_relative(v) for v in obj]
    if isinstance(obj, str) and obj.startswith(f"{ROOT}/"):
        return obj[len(str(ROOT)) + 1:]
    return obj


if __name__ == "__main__":
    sys.exit(main())
