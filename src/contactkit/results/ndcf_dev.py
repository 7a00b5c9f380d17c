"""NDCF runs against the baseline on the dev presses: docs/results/ndcf_dev.md.

    python scripts/results_ndcf_dev.py [--work results-work/ndcf] [--all]

The dev set is where a choice between runs is made: 100 presses drawn after
the held-out ones (indices 350–449; ``results_ndcf_mirror.make_dev_set``
generates and labels them when missing), all in ``val``, none trained on. The
preset's 17 val presses pick each run's training length and inference
settings (ε, η, latent steps), as in results_ndcf.py; this script scores each
run's kept weights at those settings on the dev presses (nothing is picked
there), with the paired difference to the baseline and its 95 % bootstrap
interval. Runs: the baseline, the reported NDCF and the ``stage=train``
variants named in ``DEV_VARIANTS`` (``--all``: every variant of
``results_ndcf.TRAIN_VARIANTS`` that has been trained; slower, about 4 min a
run on 2 cores). Evaluations are reused when done at the same settings.

``--quick --work W`` (W: the work folder of ``results_ndcf.py --quick``) draws
no dev presses: the runs are scored on the quick dataset's val presses, and the
page is written into ``--out`` (default: W), never into docs/. The figures of a
quick run mean nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .bootstrap import column as _column
from .bootstrap import paired_ci as _paired_ci
from .ndcf_heldout import _doc_arg
from .ndcf_mirror import make_dev_set
from .pages import HAND_END, HAND_START, template_for, write_page
from .plans import BIG, DEV_PRESSES, DEV_START, DEV_VARIANTS
from .runs import ROOT
from .runs import git_rev as _git_rev
from .selection import eval_at_picked as _eval_at_picked
from .selection import fmt_settings as _fmt_settings
from .selection import kept_runs as _runs
from .selection import quarantined as _quarantined
from .selection import val_figure as _val_figure

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--work", default=str(ROOT / "results-work" / "ndcf"), help="the results_ndcf.py work folder")
    ap.add_argument("--all", action="store_true", help="every trained stage=train variant, not only DEV_VARIANTS")
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results" / "ndcf_dev.md"))
    ap.add_argument("--out", default=None, help="write the page (ndcf_dev.md) and its figures (figures/ndcf_dev.json) into this folder instead of --doc")
    ap.add_argument("--quick", action="store_true",
                    help="score the runs of a results_ndcf.py --quick work folder on its own val presses (seconds)")
    args = ap.parse_args(argv)
    if args.quick and args.out is None and args.doc == ap.get_default("doc"):
        args.out = args.work  # never docs/ unless asked
    if args.out is not None:
        args.doc = str(Path(args.out) / "ndcf_dev.md")
    work = Path(args.work).resolve()

    import torch

    torch.set_num_threads(2)
    # denormals flushed for the whole command (a process of its own), as contactkit.train.fit.denormals_flushed
    # does for a fit or an evaluation
    torch.set_flush_denormal(True)
    wanted = {"baseline", "ndcf_train", *(f"ndcf_train_{n}" for n in DEV_VARIANTS)}
    runs = [(k, label, d) for k, label, d in _runs(work / "runs")
            if args.all and k.startswith("ndcf_train") or k in wanted]
    if not runs or runs[0][0] != "baseline":
        raise SystemExit(f"{work / 'runs'}: no kept baseline weights; run scripts/results_ndcf.py --preset cpu first")
    t = time.perf_counter()
    # the preset's generator seed: evaluations are reused by settings, not by set
    dev = work / "out" / "datasets" / "ndcf" if args.quick else make_dev_set(work)
    times = {"dev presses (generate + label)": time.perf_counter() - t}
    per: dict[str, dict] = {}
    for key, label, run_dir in runs:
        settings, rows, seconds = _eval_at_picked(run_dir / "selected", dev, "val", "eval_dev")
        per[key] = {"label": label, "settings": settings, "rows": {r["key"]: r for r in rows},
                    "val": _val_figure(run_dir)}
        if seconds:
            times[f"dev eval ({key})"] = seconds
        cds = [np.nan if r["patch_cd_mm2"] is None else r["patch_cd_mm2"] for r in rows]
        print(f"{key}: dev patch CD {np.nanmean(cds):.2f}", flush=True)
    _write_doc(Path(args.doc), work, dev, per, times, args.all)
    print(f"wrote {args.doc}")
    return 0


def _write_doc(path: Path, work: Path, dev: Path, per: dict, times: dict, every: bool) -> None:
    man = json.loads((dev / "manifest.json").read_text())
    keys = sorted(per["baseline"]["rows"])
    quarantined = _quarantined(work / "dev" / "raw")

    def col(key: str, metric: str) -> np.ndarray:
        return _column(per[key]["rows"], keys, metric)

    base = col("baseline", "patch_cd_mm2")
    summary = {}
    lines = ["# NDCF and the baseline on the dev presses", "",
             "_Written by `python scripts/results_ndcf_dev.py" + (" --all" if every else "")
             + _doc_arg(path, "ndcf_dev.md") + f"` at git revision `{_git_rev()}`, "
             f"{time.strftime('%Y-%m-%d')}; 2-core CPU, no GPU._", "",
             f"{DEV_PRESSES} presses drawn after the held-out ones (indices {DEV_START}–{DEV_START + DEV_PRESSES - 1}, "
             f"the generator and seed of the preset; {quarantined} quarantined, {len(man['ndcf']['pruned'])} pruned, "
             f"{len(keys)} kept), none trained on. Each run's kept weights, at the inference settings it picked on "
             "the preset's 17 val presses ([ndcf.md](ndcf.md)); nothing is picked on these presses. The dev set is "
             "where a choice between runs is made; the test presses of ndcf.md and the held-out presses of "
             "[ndcf_heldout.md](ndcf_heldout.md) decide nothing. Patch CD in mm². The difference is the run's "
             "patch CD minus the baseline's, press by press, mean with a 95 % paired bootstrap interval "
             "(10 000 resamples of the presses).", "",
             "| run | ε, η, steps (val) | val | dev mean | dev median | dev > 50 | − baseline (95 %) | "
             "deformed CD | IoU |",
             "|---|---|---|---|---|---|---|---|---|"]
    for key, r in per.items():
        patch = col(key, "patch_cd_mm2")
        ok = ~np.isnan(patch)
        s = {"patch_cd_mm2": float(patch[ok].mean()), "patch_cd_median": float(np.median(patch[ok])),
             "over_50": int((patch[ok] > BIG).sum()), "no_patch": int((~ok).sum()),
             "geometry_cd_mm2": float(np.nanmean(col(key, "geometry_cd_mm2"))),
             "iou": float(np.nanmean(col(key, "iou"))), "val_patch_cd_mm2": r["val"], "settings": r["settings"]}
        diff = "–"
        if key != "baseline":
            m = ok & ~np.isnan(base)
            d, lo, hi = _paired_ci(patch[m], base[m])
            s["minus_baseline"] = {"diff": d, "ci95": [lo, hi], "presses": int(m.sum())}
            diff = f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]"
        summary[key] = s
        val = "–" if r["val"] is None else f"{r['val']:.2f}"
        lines.append(f"| {r['label']} | {_fmt_settings(r['settings'])} | {val} | {s['patch_cd_mm2']:.2f} | "
                     f"{s['patch_cd_median']:.2f} | {s['over_50']} | {diff} | {s['geometry_cd_mm2']:.3f} | "
                     f"{s['iou']:.3f} |")
    nd = [k for k in per if k != "baseline"]
    best = min(nd, key=lambda k: summary[k]["patch_cd_mm2"])
    b = summary[best]["minus_baseline"]
    lines += ["", HAND_START, "Reading:", "",
              f"- The lowest dev mean of the NDCF runs: {per[best]['label']}, {summary[best]['patch_cd_mm2']:.2f} "
              f"mm² against the baseline's {summary['baseline']['patch_cd_mm2']:.2f} "
              f"({b['diff']:+.2f}, interval [{b['ci95'][0]:+.2f}, {b['ci95'][1]:+.2f}]): "
              + ("it beats the baseline on these presses." if b["ci95"][1] < 0 else
                 "no NDCF run beats the baseline on these presses." if b["ci95"][0] > 0 else
                 "these presses do not resolve the difference."),
              "- Val against dev: " + "; ".join(
                  f"{per[k]['label']} {summary[k]['val_patch_cd_mm2']:.1f} on val, "
                  f"{summary[k]['patch_cd_mm2']:.1f} on dev" for k in per if summary[k]["val_patch_cd_mm2"]) + ".",
              HAND_END, ""]
    slow = ", ".join(f"{k} {v:.0f}" for k, v in times.items() if v >= 60)
    if slow:
        lines += [f"Wall time of each step (s): {slow} (steps reused from an earlier run are not listed).", ""]
    lines += ["## Reproduce", "", "```",
              "python scripts/results_ndcf.py --preset cpu --extras   # the runs (reused if present)",
              "python scripts/results_ndcf_dev.py" + (" --all" if every else "") + _doc_arg(path, "ndcf_dev.md"),
              "```",
              "", "which runs:", "", "```",
              f"contactkit sim press --out DEV/raw --episodes {DEV_PRESSES} --terrain all --seed 0 "
              f"generate.start={DEV_START}",
              "contactkit pipeline run ndcf raw=DEV/raw out=DEV/out samples.rotations=1 "
              "samples.split.fractions.train=0 samples.split.fractions.val=1 samples.split.fractions.test=0",
              "contactkit train eval ckpt=RUNS/<run>/selected/checkpoint.pt data=DEV/out/datasets/ndcf split=val "
              "eval.select_eps=[] eval.select_eta=[] eval.select_steps=[] eval.eps=E eval.eta=H eval.steps=S "
              "out=RUNS/<run>/selected/eval_dev", "```", "",
              "with E, H, S the ε, η and steps the run picked on the preset's val presses.", ""]
    write_page(path.stem, "\n".join(lines), path.parent, template_for(path, "ndcf_dev"))
    path.with_suffix(".json").write_text(json.dumps({"revision": _git_rev(), "dev_presses": len(keys),
                                                     "summary": summary, "times": times}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
