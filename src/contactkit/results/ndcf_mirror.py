"""Reproduce docs/results/ndcf_mirror.md: NDCF and the 4.5.1 baseline trained on mirrored presses as well.

    python scripts/results_ndcf_mirror.py   # after results_ndcf.py --preset cpu and results_ndcf_heldout.py (2.5 h)
    python scripts/results_ndcf_mirror.py --quick --work W --out DIR   # after results_ndcf.py --quick (seconds)

The dataset option ``samples.mirror=true`` (docs/ndcf.md) adds, to each of
the preset's 4 rotation copies, its mirror image in E's y-z plane: the same
142 train presses as 1136 trials instead of 568. The question is whether
twice the contact configurations close NDCF's patch-Chamfer gap to the
baseline (T's generalisation from 142 presses is the limit docs/results/
ndcf_heldout.md points to). Both methods train on the mirrored data with
the preset's budgets (NDCF ``stage=train`` 30 min, three times: the
thesis's settings, EMA 0.999, and T reading the wrench's line of action;
the baseline 45 min), two at a time, one thread each. Each run's training
length and inference settings are picked on the preset's 17 val presses
as in results_ndcf.py. Every run, the unmirrored
ones of the work folder included, is then scored on three held-out sets:
the preset's 12 test presses, the 135 held-out presses of
results_ndcf_heldout.py (indices 200–349), and a dev set of new presses
(indices 350–449, all in ``val``) drawn here. The dev set decides whether the
option is adopted; the test and held-out presses decide nothing.

Steps are reused when their output exists, so a killed run resumes.

``--quick --work W [--data D] --out DIR`` (W: the work folder of
``results_ndcf.py --quick``; D: the folder whose raw/ holds its presses, W by
default, as that script's ``--data``) relabels the tiny presses mirrored (the
``tiny`` preset, one rotation copy and its mirror image), trains one NDCF
(``stage=train`` from W's pretrained O) and one baseline on them for one epoch
at the preset's widths, in this process, and scores these and W's two runs on
the quick dataset's test presses (the test and held-out columns, one evaluation) and its val
presses (the dev column): no presses are drawn. The page is written into
``--out`` (default: W), never into docs/. The figures of a quick run mean nothing.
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
from .plans import BIG, DEV_PRESSES, DEV_START, PRESETS
from .plans import MIRROR_QUICK_RUNS
from .plans import MIRROR_RUNS as RUNS
from .plans import hms as _hms
from .runs import ROOT
from .runs import fit_in_subprocess as _fit_in_subprocess
from .runs import git_rev as _git_rev
from .runs import in_parallel as _in_parallel
from .runs import test_eval as _test_eval
from .selection import eval_at_picked as _eval_at_picked
from .selection import fmt_settings as _fmt_settings
from .selection import picked as _picked
from .selection import quarantined as _quarantined
from .selection import val_figure as _val_figure

import numpy as np


def make_dev_set(work: Path, seed: int = 0) -> Path:
    """The dev presses (indices DEV_START…, all in ``val``) under WORK/dev, generated and labelled when missing
    (both steps resume); returns their ndcf dataset."""
    from contactkit.pipeline import jobs

    jobs.run("fem_generate", [f"out={work / 'dev' / 'raw'}", f"generate.episodes={DEV_PRESSES}",
                              f"generate.start={DEV_START}", "generate.terrain=all", f"generate.seed={seed}"])
    jobs.run("ndcf", [f"raw={work / 'dev' / 'raw'}", f"out={work / 'dev' / 'out'}", "samples.rotations=1",
                      "samples.split.fractions.train=0", "samples.split.fractions.val=1",
                      "samples.split.fractions.test=0"])
    return work / "dev" / "out" / "datasets" / "ndcf"


def _train(work: Path, data: Path, key: str, minutes: float, seed: int, preset: str = "cpu") -> None:
    """Train one mirrored run for its budget (resumed from Lightning's last.ckpt if killed); the tiny preset
    (``--quick``): for its epochs, at its widths, in this process."""
    p = PRESETS[preset]
    _, rel, over = RUNS[key]
    run_dir = work / rel
    quick = p.get("in_process", False)
    # done: evaluated after the fit; a quick fit is not (only its val-picked weights are scored)
    if (run_dir / ("checkpoint.pt" if quick else "eval/metrics.json")).is_file():
        return
    last = run_dir / "lightning" / "last.ckpt"
    nd = over[0] == "model=ndcf"
    extra = [*([f"model.pretrained={work / 'runs' / 'ndcf_cpu_pretrain' / 'checkpoint.pt'}"] if nd else []),
             f"snapshot_minutes={p['snapshot_minutes']}"]
    over = [*over, *extra, f"data={data}", "logger=csv", "trainer.enable_progress_bar=false", f"seed={seed}"]
    if quick:  # as results_ndcf.py --quick: its own epochs and widths, not a time budget
        from .ndcf import _fit

        limit = [f"++eval.limit={p['limit']}"] if p["limit"] else []
        _fit([*over, *p.get("fit", []), *p.get("ndcf" if nd else "baseline", []), *limit, "++eval_after_fit=false",
              f"run_dir={run_dir}"])
        return
    over = [*over, f"++trainer.max_time={_hms(minutes)}", *([f"resume={last}"] if last.is_file() else [])]
    if _fit_in_subprocess(run_dir, over) != 0:
        raise SystemExit(f"{key}: training failed, see {run_dir / 'fit.log'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--work", default=str(ROOT / "results-work" / "ndcf"),
                    help="the work folder of results_ndcf.py and results_ndcf_heldout.py")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results" / "ndcf_mirror.md"))
    ap.add_argument("--out", default=None, help="write the page (ndcf_mirror.md) and its figures (figures/ndcf_mirror.json) into this folder instead of --doc")
    ap.add_argument("--quick", action="store_true",
                    help="mirror the presses of a results_ndcf.py --quick work folder, one tiny NDCF and baseline "
                         "fit, scored on its test and val presses (seconds)")
    ap.add_argument("--data", default=None,
                    help="a folder whose raw/ holds the presses (default: --work; results_ndcf.py's --data)")
    args = ap.parse_args(argv)
    if args.quick and args.out is None and args.doc == ap.get_default("doc"):
        args.out = args.work  # never docs/ unless asked
    if args.out is not None:
        args.doc = str(Path(args.out) / "ndcf_mirror.md")
    work = Path(args.work).resolve()
    raw = (Path(args.data).resolve() if args.data else work) / "raw"
    preset = "tiny" if args.quick else "cpu"
    p = PRESETS[preset]
    runs = {k: RUNS[k] for k in MIRROR_QUICK_RUNS} if args.quick else RUNS
    unmirrored = work / "out" / "datasets" / "ndcf"
    # --quick draws no presses: the quick dataset's test presses stand for the held-out ones (the test column's
    # rows, not evaluated again), its val presses for the dev set
    held = unmirrored if args.quick else work / "heldout" / "out" / "datasets" / "ndcf"
    first = "results_ndcf.py --quick" if args.quick else "results_ndcf.py --preset cpu --extras"
    for key, (_, rel, over) in runs.items():
        if over is None and not (work / rel / "selected" / "eval" / "metrics.json").is_file():
            raise SystemExit(f"{work / rel}: no kept weights; run scripts/{first} first")
    if not (held / "manifest.json").is_file():
        raise SystemExit(f"{held}: no held-out presses; run scripts/results_ndcf_heldout.py first")
    if not raw.is_dir():
        raise SystemExit(f"{raw}: no presses to mirror (--data: the folder whose raw/ holds them)")
    times: dict[str, float] = {}

    import torch

    torch.set_num_threads(2)
    from contactkit.pipeline import jobs

    t = time.perf_counter()
    jobs.run("ndcf", [f"raw={raw}", f"out={work / 'mirror' / 'out'}", f"samples.rotations={p['rotations']}",
                      "samples.mirror=true", *p.get("label", [])])
    data = work / "mirror" / "out" / "datasets" / "ndcf"
    dev = unmirrored if args.quick else make_dev_set(work, args.seed)
    times["data (mirrored copies, dev presses)"] = time.perf_counter() - t

    # Two at a time, one thread each, as results_ndcf.py: two NDCF runs one after the other, beside the baseline
    # and then the third.
    t = time.perf_counter()
    nd_minutes = p["train_minutes"] - p["contact_minutes"]
    if args.quick:  # one fit at a time in this process
        for key in ("ndcf_mirror", "baseline_mirror"):
            _train(work, data, key, nd_minutes, args.seed, preset)
    else:
        slots = [lambda: [_train(work, data, k, nd_minutes, args.seed) for k in ("ndcf_mirror", "ndcf_ema_mirror")],
                 lambda: [_train(work, data, "baseline_mirror", p["train_minutes"], args.seed),
                          _train(work, data, "ndcf_wrenchline_mirror", nd_minutes, args.seed)]]
        _in_parallel(slots)
    if time.perf_counter() - t > 60:
        times["train (two at a time)"] = time.perf_counter() - t

    per: dict[str, dict] = {}
    for key, (_, rel, over) in runs.items():
        t = time.perf_counter()
        run_dir = work / rel
        _test_eval(run_dir, data if over else unmirrored, p)
        sets = (("dev", dev, "val"),) if args.quick else (("heldout", held, "test"), ("dev", dev, "val"))
        per[key] = {name: {r["key"]: r for r in _eval_at_picked(run_dir / "selected", d, split, f"eval_{name}")[1]}
                    for name, d, split in sets}
        per[key]["test"] = {r["key"]: r for r in json.loads((run_dir / "selected" / "eval" / "trials.json")
                                                            .read_text())}
        if args.quick:  # the held-out presses are the test press, evaluated once (rotation copy 0 of each)
            per[key]["heldout"] = {k: r for k, r in per[key]["test"].items() if k.endswith("__000000")}
        per[key]["picked"] = _picked(run_dir)
        if time.perf_counter() - t > 60:
            times[f"select + eval ({key})"] = time.perf_counter() - t
    _write_doc(Path(args.doc), work, data, dev, per, times, quick=args.quick)
    print(f"wrote {args.doc}")
    return 0


def _col(per: dict, key: str, split: str, metric: str, keys: list[str]) -> np.ndarray:
    return _column(per[key][split], keys, metric)


def _mean(v: np.ndarray, how=np.mean) -> float | None:
    """``how`` of the defined values (None when there are none: a run that predicted no patch anywhere)."""
    v = v[~np.isnan(v)]
    return float(how(v)) if len(v) else None


def _f(v: float | None, nd: int = 2, sign: str = "") -> str:
    return "–" if v is None else f"{v:{sign}.{nd}f}"


def _write_doc(path: Path, work: Path, data: Path, dev: Path, per: dict, times: dict, quick: bool = False) -> None:
    """The page and its record from the per-press rows of the runs in ``per`` (those of MIRROR_RUNS it has)."""
    runs = {k: v for k, v in RUNS.items() if k in per}
    man = json.loads((data / "manifest.json").read_text())
    dev_man = json.loads((dev / "manifest.json").read_text())
    keys = {s: sorted(per["baseline"][s]) for s in ("test", "heldout", "dev")}
    n = {s: len(v) for s, v in keys.items()}
    summary: dict[str, dict] = {}
    for key in runs:
        row = {}
        for s in ("test", "heldout", "dev"):
            patch = _col(per, key, s, "patch_cd_mm2", keys[s])
            ok = ~np.isnan(patch)
            row[s] = {"patch_cd_mm2": _mean(patch), "patch_cd_median": _mean(patch, np.median),
                      "patch_cd_over_50": int(np.sum(patch[ok] > BIG)), "no_patch": int(np.sum(~ok)),
                      "geometry_cd_mm2": _mean(_col(per, key, s, "geometry_cd_mm2", keys[s])),
                      "iou": _mean(_col(per, key, s, "iou", keys[s]))}
        ch = per[key]["picked"]
        row["settings"] = {k: ch.get(k) for k in ("eps", "eta", "steps") if ch.get(k) is not None}
        row["val_patch_cd_mm2"] = _val_figure(work / RUNS[key][1])  # as ndcf.md reports it
        summary[key] = row

    trials = {s: len(rows) for s, rows in man["ndcf"]["trials"].items()}
    quarantined = _quarantined(work / "dev" / "raw")
    lines = [
        "# NDCF and the baseline on mirrored presses (`samples.mirror=true`)",
        "",
        f"_Written by `python scripts/results_ndcf_mirror.py{' --quick' if quick else ''}` at git revision "
        f"`{_git_rev()}`, {time.strftime('%Y-%m-%d')}; 2-core CPU, no GPU._",
        "",
        *(["A quick run (`--quick`): the tiny presses of `results_ndcf.py --quick` mirrored, one NDCF and one "
           "baseline trained one epoch at the tiny preset's widths; the test and held-out columns are the quick "
           "dataset's test presses, the dev column its val presses (none drawn). Its figures mean nothing; the "
           "text below is the documented run's.", ""] if quick else []),
        "The preset's presses with each of the 4 rotation copies also mirrored in E's y-z plane "
        f"([ndcf.md](../ndcf.md), dataset kind `ndcf`): {trials.get('train', 0)} train trials from the same "
        "142 presses (the preset has 568). NDCF (`stage=train`, the same pretrained O, 30 min; the thesis's "
        "settings, EMA 0.999, and T reading the wrench's line of action, `model.contact_inputs=wrench_line`) and "
        "the 4.5.1 baseline (45 min) trained on them, two at a time, one thread each, as in [ndcf.md](ndcf.md). "
        "Each run's training length and inference settings "
        "(ε, η, latent steps) were picked on the preset's 17 val presses. Patch CD in mm²; sets: the preset's "
        f"{n['test']} test presses; the {n['heldout']} held-out presses of [ndcf_heldout.md](ndcf_heldout.md) "
        f"(indices 200–349); a dev set of {DEV_PRESSES} new presses drawn here (indices {DEV_START}–"
        f"{DEV_START + DEV_PRESSES - 1}; {quarantined} quarantined, {len(dev_man['ndcf']['pruned'])} pruned, "
        f"{n['dev']} kept, all in `val`), which "
        "decides whether the option is adopted. The unmirrored rows are the runs of ndcf.md, scored the same way.",
        "",
        "| method | training data | ε, η, steps (val) | val | test | dev mean | held-out mean (median) | "
        f"held-out > {BIG:g} | held-out deformed CD / IoU |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, (label, _, over) in runs.items():
        r = summary[key]
        h = r["heldout"]
        lines.append(f"| {label} | {'mirrored' if over else 'rotations only'} | {_fmt_settings(r['settings'])} | "
                     f"{_f(r['val_patch_cd_mm2'])} | {_f(r['test']['patch_cd_mm2'])} | "
                     f"{_f(r['dev']['patch_cd_mm2'])} | {_f(h['patch_cd_mm2'])} ({_f(h['patch_cd_median'])}) | "
                     f"{h['patch_cd_over_50']} | {_f(h['geometry_cd_mm2'], 3)} / {_f(h['iou'], 3)} |")
    # Paired intervals on the dev + held-out presses together (235 presses, none used for a choice but dev's).
    pairs = [("ndcf_mirror", "baseline_mirror", "NDCF − baseline, both on mirrored data"),
             ("ndcf_ema_mirror", "baseline_mirror", "NDCF (EMA) − baseline, both on mirrored data"),
             ("ndcf_wrenchline_mirror", "baseline_mirror", "NDCF (wrench-line T) − baseline, both on mirrored data"),
             ("ndcf_mirror", "ndcf", "NDCF mirrored − NDCF rotations only"),
             ("ndcf_wrenchline_mirror", "ndcf_wrenchline", "NDCF (wrench-line T) mirrored − rotations only"),
             ("baseline_mirror", "baseline", "baseline mirrored − baseline rotations only")]
    pairs = [(a, b, label) for a, b, label in pairs if a in runs and b in runs]
    lines += ["", "Paired differences in patch CD, mean over the dev and held-out presses together "
              f"({n['dev'] + n['heldout']}), with a 95 % bootstrap interval (10 000 resamples of the presses):", "",
              "| difference | mean | 95 % interval |", "|---|---|---|"]
    diffs = {}
    for a, b, label in pairs:
        va = np.concatenate([_col(per, a, s, "patch_cd_mm2", keys[s]) for s in ("dev", "heldout")])
        vb = np.concatenate([_col(per, b, s, "patch_cd_mm2", keys[s]) for s in ("dev", "heldout")])
        m = ~np.isnan(va) & ~np.isnan(vb)
        if not m.any():  # no press where both predicted a patch (a quick run's tiny fits)
            diffs[f"{a} - {b}"] = {"diff": None, "ci95": None, "presses": 0}
            lines.append(f"| {label} | – | – |")
            continue
        d, lo, hi = _paired_ci(va[m], vb[m])
        diffs[f"{a} - {b}"] = {"diff": d, "ci95": [lo, hi], "presses": int(m.sum())}
        lines.append(f"| {label} | {d:+.2f} | [{lo:+.2f}, {hi:+.2f}] |")
    s = summary
    inf = float("inf")

    def dev_cd(k: str) -> float:
        v = s[k]["dev"]["patch_cd_mm2"]
        return inf if v is None else v

    def minus(a: float | None, b: float | None) -> float | None:
        return None if a is None or b is None else a - b

    best_nd = min((k for k in ("ndcf_mirror", "ndcf_ema_mirror", "ndcf_wrenchline_mirror") if k in runs), key=dev_cd)
    adopted = dev_cd(best_nd) < dev_cd("baseline_mirror")
    gain = {k: minus(s[k]["dev"]["patch_cd_mm2"], s[k.replace("_mirror", "")]["dev"]["patch_cd_mm2"])
            for k in ("ndcf_mirror", "ndcf_ema_mirror", "ndcf_wrenchline_mirror", "baseline_mirror")
            if k in runs and k.replace("_mirror", "") in runs}
    named = {"ndcf_mirror": "NDCF", "ndcf_ema_mirror": "NDCF with EMA",
             "ndcf_wrenchline_mirror": "NDCF with the wrench-line T", "baseline_mirror": "the baseline"}
    changes = []
    for k, g in gain.items():
        u = k.replace("_mirror", "")
        shown = k in ("ndcf_mirror", "baseline_mirror")  # the before → after of the reported pair
        changes.append(f"of {named[k]} by {_f(g, 1, '+')}" + (" mm²" if not changes else "")
                       + (f" ({_f(s[u]['dev']['patch_cd_mm2'], 1)} → {_f(s[k]['dev']['patch_cd_mm2'], 1)})"
                          if shown else ""))
    bm = s["baseline_mirror"]
    val_dev = []
    for label, m, u in (("NDCF", "ndcf_mirror", "ndcf"), ("with EMA", "ndcf_ema_mirror", "ndcf_ema"),
                        ("with the wrench-line T", "ndcf_wrenchline_mirror", "ndcf_wrenchline"),
                        ("the baseline", "baseline_mirror", "baseline")):
        if m not in runs or u not in runs:
            continue
        vm, vu, dm, du = (s[m]["val_patch_cd_mm2"], s[u]["val_patch_cd_mm2"], s[m]["dev"]["patch_cd_mm2"],
                          s[u]["dev"]["patch_cd_mm2"])
        order = "" if None in (vm, vu, dm, du) else \
            " (" + ("the same order" if (vm < vu) == (dm < du) else "opposite orders") + ")"
        val_dev.append(f"{label} {_f(vm, 1)} against {_f(vu, 1)} on val, {_f(dm, 1)} against {_f(du, 1)} on dev"
                       + order)
    lines += [
        "", HAND_START, "Reading:", "",
        "- Mirroring changes the dev patch CD (negative: better) " + ", ".join(changes) + ".",
        f"- The gap stays: on dev the best mirrored NDCF run ({RUNS[best_nd][0]}) scores "
        f"{_f(s[best_nd]['dev']['patch_cd_mm2'], 1)} "
        f"against the mirrored baseline's {_f(bm['dev']['patch_cd_mm2'], 1)}, and on the held-out "
        f"presses {_f(s[best_nd]['heldout']['patch_cd_mm2'], 1)} against "
        f"{_f(bm['heldout']['patch_cd_mm2'], 1)}, with {s[best_nd]['heldout']['patch_cd_over_50']} "
        f"presses over {BIG:g} mm² against {bm['heldout']['patch_cd_over_50']}. NDCF's geometry "
        "lead holds on every set.",
        "- Val (17 presses) and dev (" + str(n["dev"]) + "), mirrored against unmirrored: " + "; ".join(val_dev) + ".",
        "- " + ("Adopted: " if adopted else "Not adopted for the reported run: ") +
        ("the mirrored NDCF beats the mirrored baseline on dev." if adopted else
         "the option does not make NDCF beat the baseline trained on the same data, and the comparison of "
         "ndcf.md stays on the preset's data (both methods on rotation copies only). The option stays in the "
         "dataset kind, off by default."),
        HAND_END, "",
    ]
    slow = ", ".join(f"{k} {v:.0f}" for k, v in times.items() if v >= 60)
    if slow:
        lines += [f"Wall time of each step (s): {slow} (steps reused from an earlier run are not listed).", ""]
    lines += ["## Reproduce", "", "```",
              "python scripts/results_ndcf.py --preset cpu --extras   # the unmirrored runs (reused if present)",
              "python scripts/results_ndcf_heldout.py", "python scripts/results_ndcf_mirror.py", "```", "",
              "which runs, besides the evaluations of those scripts:", "", "```",
              "contactkit pipeline run ndcf raw=RAW out=MIRROR samples.rotations=4 samples.mirror=true",
              f"contactkit sim press --out DEV/raw --episodes {DEV_PRESSES} --terrain all --seed 0 "
              f"generate.start={DEV_START}",
              "contactkit pipeline run ndcf raw=DEV/raw out=DEV/out samples.rotations=1 "
              "samples.split.fractions.train=0 samples.split.fractions.val=1 samples.split.fractions.test=0",
              "contactkit train fit model=ndcf experiment=ndcf_cpu stage=train data=MIRROR/datasets/ndcf "
              "model.pretrained=RUNS/ndcf_cpu_pretrain/checkpoint.pt trainer.max_epochs=100000 "
              "+trainer.max_time=00:00:30:00 snapshot_minutes=5 [optim.ema_decay=0.999 | "
              "model.contact_inputs=wrench_line]",
              "contactkit train fit model=ndcf_baseline experiment=ndcf_baseline_cpu data=MIRROR/datasets/ndcf "
              "trainer.max_time=00:00:45:00 snapshot_minutes=5", "```", ""]
    write_page(path.stem, "\n".join(lines), path.parent, template_for(path, "ndcf_mirror"))
    record = {"revision": _git_rev(), "presses": n, "train_trials": trials, "summary": summary, "diffs": diffs,
              "adopted": bool(adopted)}
    path.with_suffix(".json").write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    sys.exit(main())
