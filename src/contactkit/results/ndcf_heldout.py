"""Reproduce docs/results/ndcf_heldout.md: the kept weights of docs/results/ndcf.md on more held-out presses.

    python scripts/results_ndcf_heldout.py            # after scripts/results_ndcf.py --preset cpu (about 25 min)

The test split of the CPU preset has 12 presses, too few to tell apart two
methods whose patch Chamfer swings by several mm² from seed to seed. This
script draws new presses from the same generator (``contactkit sim press``,
same seed, press indices after the preset's, so none was trained on or used
for any choice), labels them into an ``ndcf`` dataset whose presses are all
in ``test`` (rotation copy 0 only), and evaluates on it every run of the
work folder that kept weights picked on the preset's val presses: each with
the ε, η and latent steps it picked there (no selection on these presses). The page reports
mean, median, per-press wins against the 4.5.1 baseline and a paired
bootstrap interval of the difference in means.

Steps are reused when their output exists, so a killed run resumes.

``--quick --work W`` (W: the work folder of ``results_ndcf.py --quick``) draws
no new presses: its runs are scored on the quick dataset's test presses, and
the page is written into ``--out`` (default: W), never into docs/. The figures
of a quick run mean nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .bootstrap import column as _column
from .bootstrap import paired_ci as _paired_ci
from .pages import HAND_END, HAND_START, template_for, write_page
from .plans import BIG, LABELS, METRICS, PRESETS
from .runs import ROOT
from .runs import git_rev as _git_rev
from .selection import eval_at_picked as _eval_at_picked
from .selection import kept_runs as _runs
from .selection import quarantined as _quarantined

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--work", default=str(ROOT / "results-work" / "ndcf"),
                    help="the work folder of scripts/results_ndcf.py (its runs are evaluated)")
    ap.add_argument("--presses", type=int, default=150, help="new presses to draw (some are quarantined or pruned)")
    ap.add_argument("--seed", type=int, default=0, help="the generator's seed (the preset's)")
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results" / "ndcf_heldout.md"))
    ap.add_argument("--out", default=None, help="write the page (ndcf_heldout.md) and its figures (figures/ndcf_heldout.json) into this folder instead of --doc")
    ap.add_argument("--quick", action="store_true",
                    help="score the runs of a results_ndcf.py --quick work folder on its own test presses (seconds)")
    args = ap.parse_args(argv)
    if args.quick and args.out is None and args.doc == ap.get_default("doc"):
        args.out = args.work  # never docs/ unless asked
    if args.out is not None:
        args.doc = str(Path(args.out) / "ndcf_heldout.md")
    work = Path(args.work).resolve()
    runs, held = work / "runs", work / "heldout"
    raw, out = held / "raw", held / "out"
    data = out / "datasets" / "ndcf"
    start = PRESETS["cpu"]["presses"]  # after the preset's presses: none of these was seen
    times: dict[str, float] = {}

    import torch

    torch.set_num_threads(2)
    from contactkit.pipeline import jobs

    found = _runs(runs)
    if not any(k == "baseline" for k, _, _ in found) or not any(k == "ndcf_train" for k, _, _ in found):
        raise SystemExit(f"{runs}: no kept weights of the baseline and NDCF; run scripts/results_ndcf.py first")
    if args.quick:  # no new presses: the quick dataset's test presses
        data = work / "out" / "datasets" / "ndcf"
        args.presses = len(json.loads((data / "manifest.json").read_text())["ndcf"]["trials"].get("test", []))
    else:
        t = time.perf_counter()
        jobs.run("fem_generate", [f"out={raw}", f"generate.episodes={args.presses}", f"generate.start={start}",
                                  "generate.terrain=all", f"generate.seed={args.seed}"])
        times["generate"] = time.perf_counter() - t
        t = time.perf_counter()
        jobs.run("ndcf", [f"raw={raw}", f"out={out}", "samples.rotations=1", "samples.split.fractions.train=0",
                          "samples.split.fractions.val=0", "samples.split.fractions.test=1"])
        times["label"] = time.perf_counter() - t
    manifest = json.loads((data / "manifest.json").read_text())

    per: dict[str, dict[str, dict]] = {}
    settings: dict[str, dict | None] = {}  # run -> the ε, η and steps it picked on the preset's val presses
    for key, label, run_dir in found:
        settings[key], rows, seconds = _eval_at_picked(run_dir / "selected", data, "test", "eval_heldout")
        if seconds is not None:
            times[f"eval ({key})"] = seconds
            print(f"[heldout] {key}: evaluated in {seconds:.0f} s", flush=True)
        per[key] = {r["key"]: r for r in rows}
    _write_doc(Path(args.doc), args, start, manifest, found, per, settings, times, work)
    print(f"wrote {args.doc}")
    return 0


def _doc_arg(path: Path, default: str = "ndcf_heldout.md") -> str:
    """`` --doc docs/results/NAME`` for a page written elsewhere than the script's default page ``default``
    (in docs/results); "" for the default: what the page's command lines add."""
    own = path.resolve() != (ROOT / "docs" / "results" / default).resolve()
    return f" --doc docs/results/{path.name}" if own else ""


def _write_doc(path: Path, args, start: int, manifest: dict, found, per, settings, times, work: Path) -> None:
    keys = sorted(per["baseline"])
    n_gen = args.presses
    n_press = len(keys)
    quarantined = _quarantined(work / "heldout" / "raw")

    def col(key: str, metric: str) -> np.ndarray:
        return _column(per[key], keys, metric)

    base_patch = col("baseline", "patch_cd_mm2")
    lines = [
        "# NDCF on more held-out presses",
        "",
        f"_Written by `python scripts/results_ndcf_heldout.py{_doc_arg(path)}` at git revision `{_git_rev()}`, "
        f"{time.strftime('%Y-%m-%d')}; 2-core CPU, no GPU._",
        "",
        "The kept weights of the runs of `scripts/results_ndcf.py` in the work folder (for ndcf_heldout.md: those of "
        "[ndcf.md](ndcf.md)), each run with the training length and the inference settings "
        f"(ε, η, latent steps) it picked on the preset's 17 val presses, on {n_press} new presses: {n_gen} drawn "
        "from the same generator and seed as the preset's presses, with "
        f"indices {start} to {start + n_gen - 1} (the preset used 0 to {start - 1}), so none was trained on or "
        f"used for a choice; {quarantined} quarantined by the simulation check, "
        f"{len(manifest['ndcf']['pruned'])} pruned for contact area under 1e-5 m², as in the preset. Rotation "
        "copy 0 of each press; the same metrics (thesis 4.5.2). Nothing was selected on these presses.",
        "",
        "| method | ε, η, latent steps (picked on val) | presses | deformed CD mm² | IoU | "
        f"patch CD mm² mean (std) | patch CD median | patch CD > {BIG:g} | "
        "presses better than the baseline on patch CD | no patch |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    summary: dict[str, dict] = {}
    for key, label, _ in found:
        geo, iou, patch = col(key, "geometry_cd_mm2"), col(key, "iou"), col(key, "patch_cd_mm2")
        ok = ~np.isnan(patch)
        both = ok & ~np.isnan(base_patch)
        wins = int(np.sum(patch[both] < base_patch[both])) if key != "baseline" else None
        summary[key] = {"presses": n_press, "geometry_cd_mm2": float(np.mean(geo)), "iou": float(np.mean(iou)),
                        "patch_cd_mm2": float(np.mean(patch[ok])), "patch_cd_median": float(np.median(patch[ok])),
                        "patch_cd_over_50": int(np.sum(patch[ok] > BIG)), "wins": wins,
                        "no_patch": int(np.sum(~ok)), "eps": settings.get(key)}
        s = summary[key]
        st = settings.get(key)
        picked = ", ".join("–" if st.get(k) is None else f"{st[k]:g}" for k in ("eps", "eta", "steps")) \
            if st else "–"
        lines.append(f"| {label} | {picked} | {n_press} | {np.mean(geo):.3f} ({np.std(geo):.3f}) | "
                     f"{np.mean(iou):.3f} ({np.std(iou):.3f}) | {s['patch_cd_mm2']:.2f} ({np.std(patch[ok]):.2f}) | "
                     f"{s['patch_cd_median']:.2f} | {s['patch_cd_over_50']} | "
                     f"{'–' if wins is None else f'{wins} of {int(both.sum())}'} | {s['no_patch']} |")
    lines += ["", "Reported NDCF minus the 4.5.1 baseline, mean over the presses both cover, with a 95 % paired "
              "bootstrap interval (10 000 resamples of the presses; an interval that excludes 0 is a difference "
              "these presses resolve):", "",
              "| metric | NDCF | baseline | NDCF − baseline | 95 % interval | better |", "|---|---|---|---|---|---|"]
    diffs = {}
    for metric in METRICS:
        a, b = col("ndcf_train", metric), col("baseline", metric)
        m = ~np.isnan(a) & ~np.isnan(b)
        d, lo, hi = _paired_ci(a[m], b[m])
        better = (d > 0) if metric == "iou" else (d < 0)
        resolved = lo > 0 or hi < 0
        diffs[metric] = {"ndcf": float(a[m].mean()), "baseline": float(b[m].mean()), "diff": d, "ci95": [lo, hi],
                         "presses": int(m.sum())}
        lines.append(f"| {LABELS[metric]} | {a[m].mean():.3f} | {b[m].mean():.3f} | {d:+.3f} | "
                     f"[{lo:+.3f}, {hi:+.3f}] | {('NDCF' if better else 'baseline') if resolved else 'unresolved'} |")
    # Per terrain, patch CD: where the failures are.
    terr = ("box", "curves", "ridges")  # trials.json names the terrain
    by_t: dict[str, dict[str, tuple[float, float]]] = {}  # run -> terrain -> (mean, median) patch CD
    lines += ["", "Patch CD by terrain (mean / median, mm²; presses in brackets):", "",
              "| method | " + " | ".join(f"{t} ({sum(per['baseline'][k]['terrain'] == t for k in keys)})"
                                        for t in terr) + " |", "|---" * 4 + "|"]
    for key, label, _ in found:
        cells = []
        for t in terr:
            v = np.array([per[key][k]["patch_cd_mm2"] for k in keys if per[key][k]["terrain"] == t
                          and per[key][k]["patch_cd_mm2"] is not None], float)
            cells.append(f"{v.mean():.1f} / {np.median(v):.1f}" if len(v) else "–")
            by_t.setdefault(key, {})[t] = (float(v.mean()), float(np.median(v))) if len(v) else (np.nan, np.nan)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    s_nd, s_bl = summary["ndcf_train"], summary["baseline"]
    bars = {"IoU ≥ 0.95": s_nd["iou"] >= 0.95, "deformed CD < 2 mm²": s_nd["geometry_cd_mm2"] < 2.0,
            "beats the baseline on deformed CD": s_nd["geometry_cd_mm2"] < s_bl["geometry_cd_mm2"],
            "on IoU": s_nd["iou"] > s_bl["iou"], "on patch CD (mean)": s_nd["patch_cd_mm2"] < s_bl["patch_cd_mm2"]}
    nd_runs = [(k, label) for k, label, _ in found if k not in ("baseline", "baseline_template")]
    slow = ", ".join(f"{k} {v:.0f}" for k, v in times.items() if v >= 60)
    best_k, best_label = min(nd_runs, key=lambda kl: summary[kl[0]]["patch_cd_mm2"])
    lines += ["", "Bars of the issue on these presses (reported NDCF): "
              + "; ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in bars.items()) + ".", "",
              HAND_START, "Reading:", "",
              "- NDCF's geometry lead over the baseline holds on these presses (deformed CD and IoU, intervals "
              "above). Its patch Chamfer does not: the reported NDCF's mean is "
              f"{s_nd['patch_cd_mm2'] - s_bl['patch_cd_mm2']:+.1f} mm² from the baseline's, an interval that "
              f"excludes 0, while its median press is {s_nd['patch_cd_median'] - s_bl['patch_cd_median']:+.1f} mm² "
              f"from the baseline's and it is better on {s_nd['wins']} of {n_press} presses. The mean is set by the "
              f"{s_nd['patch_cd_over_50']} presses over {BIG:g} mm² (the baseline has {s_bl['patch_cd_over_50']}): "
              "a patch in the wrong place or of the wrong extent costs far more under a Chamfer distance than "
              "the baseline's hedged cloud of points, as the thesis notes of its own NDCF (B.1: its average "
              "\"is pulled up by outliers\").",
              f"- By terrain (table above), the reported NDCF's median press is {by_t['ndcf_train']['box'][1]:.1f} "
              f"mm² on the flat box against the baseline's {by_t['baseline']['box'][1]:.1f}; on curves and ridges "
              f"its means are {by_t['ndcf_train']['curves'][0]:.1f} and {by_t['ndcf_train']['ridges'][0]:.1f} "
              f"against {by_t['baseline']['curves'][0]:.1f} and {by_t['baseline']['ridges'][0]:.1f}. There the "
              "patch's shape follows the terrain's, which the wrench does not carry and the code inferred from "
              "the partial cloud carries little of ([ndcf_patch_analysis.md](ndcf_patch_analysis.md)).",
              f"- No NDCF run of the work folder beats the baseline's mean on these presses; the lowest is "
              f"{best_label} at {summary[best_k]['patch_cd_mm2']:.1f} mm² (median "
              f"{summary[best_k]['patch_cd_median']:.1f}). It is listed, not adopted: these presses choose nothing.",
              HAND_END, "",
              *([f"Wall time of each step (s): {slow} (steps reused from an earlier run, or under a minute, are "
                 "not listed).", ""] if slow else []),
              "## Reproduce", "", "```", "python scripts/results_ndcf.py --preset cpu   # the runs (reused if present)",
              f"python scripts/results_ndcf_heldout.py --presses {n_gen}{_doc_arg(path)}", "```",
              "", "which runs:", "", "```",
              f"contactkit sim press --out HELD/raw --episodes {n_gen} --terrain all --seed {args.seed} "
              f"generate.start={start}",
              "contactkit pipeline run ndcf raw=HELD/raw out=HELD/out samples.rotations=1 "
              "samples.split.fractions.train=0 samples.split.fractions.val=0 samples.split.fractions.test=1",
              "contactkit train eval ckpt=RUNS/<run>/selected/checkpoint.pt data=HELD/out/datasets/ndcf "
              "eval.select_eps=[] eval.select_eta=[] eval.select_steps=[] eval.eps=E eval.eta=H eval.steps=S "
              "out=RUNS/<run>/selected/eval_heldout", "```", "",
              "with E, H, S the ε, η and steps the run picked on the preset's val presses "
              "(its `selected/eval/metrics.json`, `eps_selection`).", ""]
    write_page(path.stem, "\n".join(lines), path.parent, template_for(path, "ndcf_heldout"))
    record = {"revision": _git_rev(), "presses": n_press, "generated": n_gen, "start": start,
              "quarantined": quarantined, "pruned": len(manifest["ndcf"]["pruned"]), "summary": summary,
              "ndcf_minus_baseline": diffs, "bars": bars, "patch_cd_by_terrain_mean_median": by_t,
              "per_press_patch_cd_mm2": {key: [per[key][k]["patch_cd_mm2"] for k in keys] for key, _, _ in found},
              "press_keys": keys}
    path.with_suffix(".json").write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    sys.exit(main())
