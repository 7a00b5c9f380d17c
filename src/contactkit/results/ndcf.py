"""Reproduce docs/results/ndcf.md (thesis ch. IV on a CPU).

    python scripts/results_ndcf.py --preset cpu      # the documented run (about 80 min on 2 cores)
    python scripts/results_ndcf.py --preset cpu --extras   # + template baseline, ablation, variants (4 h more)
    python scripts/results_ndcf.py --preset quick    # minutes; a smoke run
    python scripts/results_ndcf.py --quick --out DIR [--data W]  # seconds: tiny data and models (the tests' run)

Steps (each timed; a step whose output exists is reused, so a killed run
resumes): FEM presses with Drake (``contactkit sim press``) → ``pipeline run
ndcf`` (labels, rotation copies, shards) → ``stage=pretrain`` (O) →
``stage=train`` then ``stage=contact`` (NDCF) beside the 4.5.1 baseline, for
the same wall-clock time → with ``--extras``, the template baseline beside
``stage=contact`` with a band (the ablation), then the ``stage=train`` variants
of ``TRAIN_VARIANTS``, two at a time → each run's training length picked on the
val presses, then (NDCF) its inference settings by grid on the val presses
(``INFERENCE_GRID``), then evaluation on the held-out test presses (Table 4.1 /
4.2, pictures) → the markdown. ``scripts/results_ndcf_heldout.py`` then scores
the same runs on more held-out presses.

``--quick`` is the ``tiny`` preset (three coarse presses, narrow networks
trained a few steps in this process, a two-setting inference grid) in a
temporary work folder, its page written into ``--out`` (default: the work
folder), never into docs/. ``--data W`` labels the presses of ``W/raw``
instead of generating them. The figures of a quick run mean nothing.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from .pages import HAND_END, HAND_START, template_for, write_page
from .plans import EXTRAS, PRESETS, TRAIN_VARIANTS
from .plans import hms as _hms
from .runs import ROOT
from .runs import fit_in_subprocess as _fit_in_subprocess
from .runs import git_rev as _git_rev
from .runs import in_parallel as _in_parallel
from .runs import relative as _relative
from .runs import test_eval as _test_eval


def _fit(overrides: list[str]) -> dict:
    """One fit in this process."""
    from contactkit.train.fit import compose, fit

    return fit(compose("train", overrides))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    ap.add_argument("--work", default="results-work/ndcf", help="scratch folder (raw, out, runs)")
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results" / "ndcf.md"))
    ap.add_argument("--out", default=None, help="write the page (ndcf.md) and its figures (figures/ndcf.json) into this folder instead of --doc")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--extras", action="store_true",
                    help="also the template baseline, the ablation (stage=contact with a 1.5 mm band) and the "
                         "stage=train variants (TRAIN_VARIANTS)")
    ap.add_argument("--quick", action="store_true", help="the tiny preset in a temporary work folder (seconds)")
    ap.add_argument("--data", default=None, help="a folder whose raw/ holds the presses: labelled, not generated")
    args = ap.parse_args(argv)
    if args.quick:
        args.preset = "tiny"
        if args.work == ap.get_default("work"):
            import tempfile

            args.work = tempfile.mkdtemp(prefix="ndcf_quick_")
        if args.out is None and args.doc == ap.get_default("doc"):
            args.out = args.work  # never docs/ unless asked
    if args.out is not None:
        args.doc = str(Path(args.out) / "ndcf.md")
    p = PRESETS[args.preset]
    work = Path(args.work).resolve()
    raw, out, runs = work / "raw", work / "out", work / "runs"
    if args.data:
        raw = Path(args.data).resolve() / "raw"
    data = out / "datasets" / "ndcf"
    times: dict[str, float] = {}

    import torch

    torch.set_num_threads(2)
    from contactkit.pipeline import jobs

    if not args.data:
        t = time.perf_counter()
        jobs.run("fem_generate", [f"out={raw}", f"generate.episodes={p['presses']}", "generate.terrain=all",
                                  f"generate.seed={args.seed}", *p.get("generate", [])])
        times["generate"] = time.perf_counter() - t
    t = time.perf_counter()
    jobs.run("ndcf", [f"raw={raw}", f"out={out}", f"samples.rotations={p['rotations']}", *p.get("label", [])])
    times["label"] = time.perf_counter() - t
    manifest = json.loads((data / "manifest.json").read_text())

    common = [f"data={data}", "logger=csv", "trainer.enable_progress_bar=false", f"seed={args.seed}"]
    evals = ["++eval.limit=" + str(p["limit"])] if p["limit"] else []
    tiny = {"ndcf": [*p.get("fit", []), *p.get("ndcf", [])], "ndcf_baseline": [*p.get("fit", []), *p.get("baseline", [])]}
    pre_ckpt = runs / "ndcf_cpu_pretrain" / "checkpoint.pt"
    if not pre_ckpt.is_file():
        t = time.perf_counter()
        _fit(["model=ndcf", "experiment=ndcf_pretrain_cpu", *common, f"run_dir={pre_ckpt.parent}", *tiny["ndcf"],
              f"trainer.max_epochs={p['pretrain_epochs']}"])
        times["pretrain"] = time.perf_counter() - t
    # NDCF and the baselines train two at a time, one core and one thread each, for the same
    # wall-clock budget (4.5.1: "trained on the same data for the same wall-clock budget"): NDCF's
    # is stage=train then stage=contact. Each run keeps its weights every few minutes; its training
    # length is then picked on the val presses.
    nd_train, nd_contact = p["train_minutes"] - p["contact_minutes"], p["contact_minutes"]
    snap, csnap = f"snapshot_minutes={p['snapshot_minutes']}", f"snapshot_minutes={p['contact_snapshot_minutes']}"
    train_ckpt = runs / "ndcf_cpu_train" / "checkpoint.pt"
    nd = ["model=ndcf", "experiment=ndcf_cpu", "trainer.max_epochs=100000"]
    jobs_ = {"ndcf_train": (runs / "ndcf_cpu_train", nd_train,
                            [*nd, "stage=train", f"model.pretrained={pre_ckpt}", snap]),
             "ndcf": (runs / "ndcf_cpu_contact", nd_contact,
                      [*nd, "stage=contact", f"model.trained={train_ckpt}", csnap]),
             "baseline": (runs / "ndcf_baseline_cpu", p["train_minutes"],
                          ["model=ndcf_baseline", "experiment=ndcf_baseline_cpu", snap]),
             "baseline_template": (runs / "ndcf_baseline_template_cpu", p["train_minutes"],
                                   ["model=ndcf_baseline", "experiment=ndcf_baseline_template_cpu", snap]),
             # stage=contact with a 1.5 mm band around the contact (the preset has none): the ablation row.
             "ndcf_band": (runs / "ndcf_cpu_contact_band", nd_contact,
                           [*nd, "stage=contact", f"model.trained={train_ckpt}", "model.contact_band=0.0015", csnap]),
             # stage=train with one of our contact-field options (docs/ndcf.md), same budget: the variants table.
             **{f"ndcf_train_{name}": (runs / f"ndcf_cpu_train_{name}", nd_train,
                                       [*nd, "stage=train", f"model.pretrained={pre_ckpt}", snap, *opts])
                for name, opts in TRAIN_VARIANTS.items()}}
    from contactkit.train.checkpoint import load_checkpoint

    def trained_to_budget(name: str) -> bool:
        run_dir, minutes, _ = jobs_[name]
        if not (run_dir / "eval" / "metrics.json").is_file():
            return False
        trained = load_checkpoint(run_dir / "checkpoint.pt")["train"]
        return trained.get("train_seconds_total", trained.get("seconds", 0)) >= 60 * (minutes - 1)

    def run_job(name: str) -> None:
        run_dir, minutes, over = jobs_[name]
        if p.get("in_process"):  # the tiny preset: a few epochs (its own overrides), not a time budget
            over = [*over, *tiny[over[0].split("=", 1)[1]]]
        else:
            over = [*over, f"++trainer.max_time={_hms(minutes)}"]  # ++: set whether or not the preset has one
        done = (run_dir / "eval" / "metrics.json").is_file()
        last = run_dir / "lightning" / "last.ckpt"
        if done and not trained_to_budget(name):
            # A run of a smaller budget (or one killed part-way) is continued to the budget:
            # Lightning restores its weights, optimiser and elapsed time from last.ckpt.
            over = [*over, f"resume={last}"]
            (run_dir / "eval" / "metrics.json").unlink()
            done = False
        elif not done and last.is_file():
            over = [*over, f"resume={last}"]
        if done:
            return
        own_seed = any(o.startswith("seed=") for o in over)  # a variant's own seed wins over --seed
        common_ = [c for c in common if not (own_seed and c.startswith("seed="))]
        if p.get("in_process"):
            _fit([*over, *common_, *evals, f"run_dir={run_dir}"])
        elif _fit_in_subprocess(run_dir, [*over, *common_, *evals]) != 0:
            failed.append(f"{name} training failed: see {run_dir / 'fit.log'}")

    def run_slot(names: tuple[str, ...]) -> None:
        for name in names:  # one after the other (stage=contact starts from stage=train's weights)
            run_job(name)
            if failed:
                return

    failed: list[str] = []
    t = time.perf_counter()
    waves = [(("ndcf_train", "ndcf"), ("baseline",))]
    if args.extras:  # two at a time, one core each, as the first wave; runs already trained are not paired
        pending = [name for name in EXTRAS if not trained_to_budget(name)]
        waves += [tuple((name,) for name in pending[i:i + 2]) for i in range(0, len(pending), 2)]
    else:  # an extra already trained (an earlier --extras run) is still reported
        jobs_ = {k: v for k, v in jobs_.items() if k not in EXTRAS or (v[0] / "eval" / "metrics.json").is_file()}
    for wave in waves:
        if p.get("in_process"):  # one fit at a time in this process
            for slot in wave:
                run_slot(slot)
        else:
            _in_parallel([lambda slot=slot: run_slot(slot) for slot in wave])
        if failed:
            raise SystemExit("; ".join(failed))
    if time.perf_counter() - t > 60:
        times["train (two runs at a time) + eval of the final weights"] = time.perf_counter() - t

    results = {}
    for name, (run_dir, _, _) in jobs_.items():
        final = json.loads((run_dir / "eval" / "metrics.json").read_text())
        final["train"] = load_checkpoint(run_dir / "checkpoint.pt")["train"]
        if not list((run_dir / "snapshots").glob("snap-*.ckpt")):
            results[name] = {**final, "selection": None}  # trained before snapshots were kept: final weights
            continue
        t = time.perf_counter()
        sel_file = run_dir / "selected" / "eval" / "metrics.json"
        _test_eval(run_dir, data, p)
        if time.perf_counter() - t > 5:
            times[f"select on val + test eval ({name})"] = time.perf_counter() - t
        res = json.loads(sel_file.read_text())
        res["train"] = load_checkpoint(run_dir / "selected" / "checkpoint.pt")["train"]
        res["selection"] = json.loads((run_dir / "selected" / "selection.json").read_text())
        res["final_weights"] = {k: final.get(k) for k in ("geometry_cd_mm2", "iou", "patch_cd_mm2")}
        res["final_train"] = final["train"]
        res["eval_dir"] = str(run_dir / "selected" / "eval")
        results[name] = res
    figs = Path(args.doc).with_suffix("")
    figs.mkdir(parents=True, exist_ok=True)
    for name, (run_dir, _, _) in jobs_.items():
        results[name]["doc_plots"] = []
        if name not in ("ndcf_train", "baseline", "baseline_template"):
            continue  # the page shows the reported NDCF and the baselines
        for png in results[name].get("plots", []):
            dest = png if name in ("ndcf_train", "baseline") else f"{name}_{png}"  # same label, other variant
            shutil.copy(Path(results[name].get("eval_dir", run_dir / "eval")) / png, figs / dest)
            results[name]["doc_plots"].append(dest)
    results["pretrain"] = {"train": load_checkpoint(pre_ckpt)["train"]}
    results["contact_variants"] = _contact_variants(runs, data, p)
    results["train_variants"] = _train_variants(results)
    _write_doc(Path(args.doc), args, p, manifest, results, times, figs, _code_seconds(jobs_["ndcf"][0]))
    print(f"wrote {args.doc}")
    return 0


def _fmt(m, nd=3):
    return "–" if not m else f"{m['mean']:.{nd}f} ({m['std']:.{nd}f})"


def _eps02(nd: dict) -> str:
    v = nd.get("eps_selection", {}).get("test_patch_cd_mm2_at_0.2")
    return "see trials.json" if v is None else f"{v:.2f} mm²"


def _settings_line(nd: dict) -> str:
    """How NDCF's inference settings (ε; with the grid also η and the latent steps) were picked on val."""
    sel = nd.get("eps_selection")
    if not sel:
        return ""
    by_eps = ", ".join(f"{e} ({m:.1f} mm²)" for e, m in sel["val_patch_cd_mm2"].items())
    tail = f" The thesis's ε = 0.2 with these η and steps, on the test presses: {_eps02(nd)}."
    if "grid" not in sel:
        return (f"NDCF's contact threshold ε = {sel['eps']} was picked on the {sel['val_presses']} val presses from "
                f"{by_eps} (mean val patch CD), as 4.5.3 selects its inference settings on validation presses."
                + tail)
    grid = sel["grid"]
    values = {k: sorted({g[k] for g in grid}) for k in ("eta", "steps", "eps")}
    default = [g for g in grid if g["eta"] == 1e-3 and g["steps"] == 100]
    at_default = (f" At the preset's η = 0.001 and 100 steps the best ε gave "
                  f"{min(g['val_patch_cd_mm2'] for g in default):.1f} mm² on val." if default else "")
    return (f"NDCF's inference settings were picked on the {sel['val_presses']} val presses by grid search, as "
            "4.4.2 picks η of Eq. 4.6, ε and the number of latent steps: η ∈ {"
            + ", ".join(f"{v:g}" for v in values["eta"]) + "}, steps ∈ {" + ", ".join(map(str, values["steps"]))
            + "}, ε ∈ {" + ", ".join(f"{v:g}" for v in values["eps"]) + f"}} ({len(grid)} settings, mean val patch "
            f"CD). Picked: ε = {sel['eps']:g}, η = {sel['eta']:g}, {sel['steps']} steps; val patch CD by ε there: "
            f"{by_eps}.{at_default}" + tail)


def _row(label: str, res: dict) -> str:
    a = res["summary"]["all"]
    return (f"| {label} | {a['trials']} | {_fmt(a['geometry_cd_mm2'])} | {_fmt(a['iou'])} | "
            f"{_fmt(a['patch_cd_mm2'], 2)} | {a['no_patch']} |")


def _beats(nd: dict, other: dict) -> dict[str, bool]:
    return {"deformed CD": nd["geometry_cd_mm2"] < other["geometry_cd_mm2"], "IoU": nd["iou"] > other["iou"],
            "patch CD": (nd["patch_cd_mm2"] or 1e9) < (other["patch_cd_mm2"] or 1e9)}


def _selection_lines(label: str, res: dict, by_steps: bool = False) -> list[str]:
    """by_steps: name candidates by their step (stage=contact: its code inference comes before the first
    step, so a snapshot's share of the training time is not its share of the steps)."""
    sel = res.get("selection")
    if not sel:
        return [f"- {label}: the final weights (this run kept no snapshots)."]
    parts = []
    for c in sel["candidates"]:
        m = (c["train_seconds_total"] or 0) / 60
        when = f"step {c['step']}" if by_steps else (f"{m:.0f} min" if m >= 5 else f"{m:.1f} min")
        when = "end" if c["name"] == "final" else when
        mark = "**" if c["name"] == sel["selected"] else ""
        parts.append(f"{mark}{when}: {c[sel['metric']]:.1f}{mark}")
    fw = res.get("final_weights") or {}
    return [f"- {label}: val patch CD (mm²) by training " + ("step" if by_steps else "time") + ": "
            + ", ".join(parts) + ". "
            f"The final weights on the test presses: deformed CD {fw.get('geometry_cd_mm2', float('nan')):.3f} mm², "
            f"IoU {fw.get('iou', float('nan')):.3f}, patch CD {fw.get('patch_cd_mm2') or float('nan'):.2f} mm²."]


def _variant_lines(rows: list[dict]) -> list[str]:
    if len(rows) < 2:
        return []
    out = ["`stage=contact` settings tried, each from the same final `stage=train` weights for the same "
           "budget, its length picked on val (the first row has the settings of `experiment=ndcf_cpu "
           "stage=contact`, picked as the best of these on val):", "",
           "| run | band mm | learning rate | val patch CD, kept weights and settings | test patch CD, kept weights | "
           "test patch CD, final weights |", "|---|---|---|---|---|---|"]
    rows = sorted(rows, key=lambda r: r["run"] != "ndcf_cpu_contact")
    for r in rows:
        f = r.get("test_final_patch_cd_mm2")
        out.append(f"| `{r['run']}` | {r['band_mm']:g} | {r['lr']:g} | {r['val_best']:.1f} | "
                   f"{r['test_patch_cd_mm2']:.1f} | {'–' if f is None else f'{f:.1f}'} |")
    return out + [""]


def _val_min(res: dict) -> float:
    """A run's val patch CD as reported: with NDCF's inference grid, the best grid point of its kept weights
    (the settings its test figures use); otherwise the best of its selection candidates (inf: no snapshots)."""
    grid = (res.get("eps_selection") or {}).get("grid")
    if grid:
        return min(g["val_patch_cd_mm2"] for g in grid)
    sel = res.get("selection")
    return min(c[sel["metric"]] for c in sel["candidates"]) if sel else float("inf")


def _val_best(res: dict) -> str:
    v = _val_min(res)
    return "–" if v == float("inf") else f"{v:.1f}"


def _train_variants(results: dict) -> list[dict]:
    """The stage=train runs with one of our contact-field options (TRAIN_VARIANTS) that this run has."""
    rows = []
    for name, opts in TRAIN_VARIANTS.items():
        res = results.get(f"ndcf_train_{name}")
        if not res:
            continue
        rows.append({"run": f"ndcf_cpu_train_{name}", "overrides": opts, "val_best": _val_min(res),
                     "test": {k: res.get(k) for k in ("geometry_cd_mm2", "iou", "patch_cd_mm2")},
                     "test_final": res.get("final_weights") or {},
                     "eps": (res.get("eps_selection") or {}).get("eps")})
    return rows


def _train_variant_lines(nd: dict, rows: list[dict]) -> list[str]:
    if not rows:
        return []
    out = ["`stage=train` with one of our contact-field options or another seed (docs/ndcf.md; `--extras`), each "
           "from the same pretrained O for the same budget, its training length and inference settings picked on val "
           "as above; the "
           "first row is "
           "the reported NDCF:", "",
           "| run | options | val patch CD, kept weights and settings | test deformed CD | test IoU | "
           "test patch CD, kept weights | test patch CD, final weights |", "|---|---|---|---|---|---|---|",
           f"| `ndcf_cpu_train` | (the thesis's) | {_val_best(nd)} | {nd['geometry_cd_mm2']:.3f} | {nd['iou']:.3f} | "
           f"{nd['patch_cd_mm2']:.1f} | {(nd.get('final_weights') or {}).get('patch_cd_mm2') or float('nan'):.1f} |"]
    for r in rows:
        t, f = r["test"], r["test_final"]
        out.append(f"| `{r['run']}` | {' '.join(f'`{o}`' for o in r['overrides'])} | {r['val_best']:.1f} | "
                   f"{t['geometry_cd_mm2']:.3f} | {t['iou']:.3f} | {t['patch_cd_mm2']:.1f} | "
                   f"{f.get('patch_cd_mm2') or float('nan'):.1f} |")
    return out + [""]


def _train_variant_reading(nd: dict, bl: dict, rows: list[dict]) -> list[str]:
    """Which variants beat the reported NDCF on val, and whether that held on test (this run's figures)."""
    if not rows:
        return []
    val_nd = _val_min(nd)
    better = [r for r in rows if r["val_best"] < val_nd]
    held = [r for r in better if r["test"]["patch_cd_mm2"] < nd["patch_cd_mm2"]]
    names = lambda rs: ", ".join(f"`{r['run']}`" for r in rs) or "none"  # noqa: E731
    pick = min(rows, key=lambda r: r["val_best"])
    pick_line = (f"Picked on val among these runs, NDCF would be `{pick['run']}` (val {pick['val_best']:.1f} mm²), which "
                 f"scores {pick['test']['patch_cd_mm2']:.1f} mm² on test (the baseline: {bl['patch_cd_mm2']:.1f})."
                 if pick["val_best"] < val_nd else "")
    return [f"Better than the reported NDCF on val ({val_nd:.1f} mm²): {names(better)}; of those, better on test "
            f"too: {names(held)}. {pick_line} The headline reports the thesis's `stage=train`, whose settings were "
            "fixed before these variants were tried; they are listed, not adopted, so that the test presses pick "
            "nothing.", "", *_seed_lines(nd, rows)]


def _seed_lines(nd: dict, rows: list[dict]) -> list[str]:
    """Runs that repeat another run's settings with another seed, beside it: how far one run's figures move."""
    by_opts = {tuple(r["overrides"]): r for r in rows}
    seed0 = {"run": "ndcf_cpu_train", "val_best": _val_min(nd), "test": nd}
    out = []
    for r in rows:
        if not any(o.startswith("seed=") for o in r["overrides"]):
            continue
        rest = tuple(o for o in r["overrides"] if not o.startswith("seed="))
        other = by_opts.get(rest) if rest else seed0
        if other is None:
            continue
        seed = " ".join(o for o in r["overrides"] if o.startswith("seed="))
        out.append(f"- Seed noise: `{r['run']}` repeats `{other['run']}` with `{seed}`: "
                   f"val {r['val_best']:.1f} against {other['val_best']:.1f} mm², "
                   f"test {r['test']['patch_cd_mm2']:.1f} against {other['test']['patch_cd_mm2']:.1f} mm² "
                   "(patch CD, kept weights).")
    return out + [""] if out else []


def _per_press_lines(results: dict) -> list[str]:
    """Test patch CD press by press (kept weights): the baseline, the reported NDCF and each stage=train variant,
    with the mean, the median and how many presses each beats the baseline on."""
    cols = [("baseline", "baseline"), ("NDCF", "ndcf_train"),
            *((name, f"ndcf_train_{name}") for name in TRAIN_VARIANTS if f"ndcf_train_{name}" in results)]
    per: dict[str, dict[str, float]] = {}
    for label, key in cols:
        res = results[key]
        trials_file = Path(res.get("eval_dir") or "") / "trials.json"
        if not trials_file.is_file():
            return [HAND_START, HAND_END, ""]
        per[label] = {t["key"]: t["patch_cd_mm2"] for t in json.loads(trials_file.read_text())}
    keys = list(per["baseline"])
    if not keys or any(set(v) != set(keys) for v in per.values()):
        return [HAND_START, HAND_END, ""]
    import numpy as np

    def cell(v):
        return "–" if v is None else f"{v:.1f}"

    lines = ["Test patch CD press by press (mm², kept weights; bold: better than the baseline; "
             "–: no point over ε):", "",
             "| press | " + " | ".join(label for label, _ in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for k in keys:
        b = per["baseline"][k]
        vals = [cell(b)] + [(f"**{cell(per[label][k])}**" if per[label][k] is not None and b is not None
                             and per[label][k] < b else cell(per[label][k])) for label, _ in cols[1:]]
        lines.append(f"| {k.split('__')[0]} | " + " | ".join(vals) + " |")
    stats = {label: [v for v in per[label].values() if v is not None] for label, _ in cols}
    lines.append("| mean | " + " | ".join(f"{np.mean(stats[label]):.1f}" for label, _ in cols) + " |")
    lines.append("| median | " + " | ".join(f"{np.median(stats[label]):.1f}" for label, _ in cols) + " |")
    wins = {label: sum(per[label][k] is not None and per["baseline"][k] is not None and
                       per[label][k] < per["baseline"][k] for k in keys) for label, _ in cols[1:]}
    lines.append(f"| presses better than the baseline (of {len(keys)}) | – | "
                 + " | ".join(str(wins[label]) for label, _ in cols[1:]) + " |")
    big = {label: sum(v is not None and v > 50 for v in per[label].values()) for label, _ in cols}
    nd_cols = [label for label, _ in cols[1:]]
    med_gap = [float(np.median(stats[label]) - np.median(stats["baseline"])) for label in nd_cols]
    close = sum(abs(g) <= 3 for g in med_gap)
    lines += ["", HAND_START, f"Reading: the reported NDCF's median press is {med_gap[0]:+.1f} mm² from the baseline's "
              f"({np.median(stats['baseline']):.1f}), and {close} of the {len(nd_cols)} NDCF runs have a median within "
              f"3 mm² of it; their means are set by the few presses over 50 mm² "
              f"({min(big[label] for label in nd_cols)} to {max(big[label] for label in nd_cols)} per run; the "
              f"baseline has {big['baseline']}), and which presses those are changes from run to run. A press "
              "without a patch is left out of the mean, as in the tables above.", HAND_END]
    return lines + [""]


def _contact_variants(runs: Path, data: Path, p: dict) -> list[dict]:
    """Every stage=contact run in the work folder (the preset's and the settings tried beside it): its band,
    learning rate, best val patch CD and the test patch CD of its val-picked weights."""
    from omegaconf import OmegaConf

    rows = []
    for run_dir in sorted(runs.glob("ndcf_cpu_contact*")):
        if not (run_dir / "config.yaml").is_file() or not list((run_dir / "snapshots").glob("snap-*.ckpt")):
            continue
        cfg = OmegaConf.to_container(OmegaConf.load(run_dir / "config.yaml"))
        _test_eval(run_dir, data, p)
        test_file = run_dir / "selected" / "eval" / "metrics.json"
        sel = json.loads((run_dir / "selected" / "selection.json").read_text())
        test = json.loads(test_file.read_text())
        final = json.loads((run_dir / "eval" / "metrics.json").read_text()) if (
            run_dir / "eval" / "metrics.json").is_file() else {}
        rows.append({"run": run_dir.name, "band_mm": 1e3 * float(cfg["model"].get("contact_band") or 0.0),
                     "lr": float(cfg["optim"]["lr"]), "val_best": _val_min({**test, "selection": sel}),
                     "selected": sel["selected"], "test_patch_cd_mm2": test.get("patch_cd_mm2"),
                     "test_final_patch_cd_mm2": final.get("patch_cd_mm2")})
    return rows


def _code_seconds(run_dir: Path) -> float | None:
    """Seconds stage=contact spent inferring the train trials' codes (its fit.log says), the last run's."""
    import re

    log = run_dir / "fit.log"
    found = re.findall(r"codes inferred in (\d+) s", log.read_text()) if log.is_file() else []
    return float(found[-1]) if found else None


def _write_doc(path: Path, args, p, manifest, results, times, figs: Path, code_s: float | None) -> None:
    """code_s: seconds of stage=contact's code inference (part of its budget)."""
    # nd: NDCF as reported (stage=train, the thesis's method); nt: + stage=contact (tried, not adopted).
    nt, nd, nb = results["ndcf"], results["ndcf_train"], results.get("ndcf_band")
    bl, bt = results["baseline"], results.get("baseline_template")
    s_nd, s_bl = nd["summary"]["all"], bl["summary"]["all"]
    splits = {k: v["samples"] for k, v in manifest["splits"].items()}
    presses = {k: len({t["episode"] for t in rows}) for k, rows in manifest["ndcf"]["trials"].items()}
    bars = {"IoU >= 0.95": nd["iou"] >= 0.95, "deformed CD < 2 mm²": nd["geometry_cd_mm2"] < 2.0,
            **{f"beats the 4.5.1 baseline on {k}": v for k, v in _beats(nd, bl).items()}}
    vs_template = _beats(nd, bt) if bt else None
    # The band of the stage=contact run this page reports (its own config, as _contact_variants read it).
    band_mm = next((r["band_mm"] for r in results.get("contact_variants") or [] if r["run"] == "ndcf_cpu_contact"),
                   0.0)
    lines = [
        "# NDCF on FEM presses (thesis ch. IV), CPU preset",
        "",
        "_Written by `python scripts/results_ndcf.py "
        + ("--quick" if args.preset == "tiny" else f"--preset {args.preset}") + f"` at git revision `{_git_rev()}`, "
        f"{time.strftime('%Y-%m-%d')}; 2-core CPU, no GPU._",
        "",
        "## Result",
        "",
        "Held-out test presses (never seen in training; rotation copy 0 of each), thesis 4.5.2 metrics: deformed "
        "geometry Chamfer distance (mm², 10k points), volumetric IoU (100k samples), contact patch Chamfer (mm², "
        "300 points after 1 mm voxel downsampling); mean (std). Each model's training length was picked on the "
        "val presses (below).",
        "",
        "| method | presses | deformed CD mm² | IoU | patch CD mm² | no patch |",
        "|---|---|---|---|---|---|",
        _row("NDCF (`stage=train`, the thesis's method)", nd),
        *([_row("NDCF + `stage=contact` with a 1.5 mm band (not adopted)", nb)] if nb else []),
        _row("NDCF + `stage=contact` (ours: T retrained on inferred codes; not adopted)", nt),
        _row("point-cloud baseline (4.5.1: decoders output points)", bl),
        *([_row("baseline with a nominal-cube template (ours, not in the thesis)", bt)] if bt else []),
        "| thesis Table 4.1, NDCF (sim, 298 presses) | 298 | 0.910 (0.158) | 0.987 (0.007) | 22.840 (40.414) | 2 |",
        "| thesis Table 4.1, baseline | 298 | 5.746 (1.091) | 0.817 (0.058) | 36.537 (19.046) | – |",
        "",
        _settings_line(nd),
        "",
        "Bars of the issue: " + "; ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in bars.items()) + ".",
        "",
        *(["Against the stronger template variant, NDCF is better on "
           + (", ".join(k for k, v in vs_template.items() if v) or "none of the three")
           + (" and worse on " + ", ".join(k for k, v in vs_template.items() if not v)
              if not all(vs_template.values()) else "") + ".", ""] if vs_template else []),
        "Training length, picked on the val presses (`contactkit train select metric=patch_cd_mm2`: the "
        f"`stage=train` and baseline runs kept their weights every {p['snapshot_minutes']} min, the "
        f"`stage=contact` runs every {p['contact_snapshot_minutes']} min; NDCF's snapshots are scored with the ε "
        "grid of the experiment's eval section at η = 0.001 and 100 latent steps, and the inference grid above then "
        "runs on the kept weights; bold: the one kept):",
        "",
        *_selection_lines("NDCF `stage=train`", nd),
        *(_selection_lines("NDCF, `stage=contact` with the band", nb, by_steps=True) if nb else []),
        *_selection_lines("NDCF + `stage=contact`", nt, by_steps=True),
        *_selection_lines("4.5.1 baseline", bl),
        *(_selection_lines("template baseline", bt) if bt else []),
        "",
        *_variant_lines(results.get("contact_variants") or []),
        *_train_variant_lines(nd, results.get("train_variants") or []),
        *_train_variant_reading(nd, bl, results.get("train_variants") or []),
        *_per_press_lines(results),
        "Per terrain:",
        "",
        "| method (terrain) | presses | deformed CD mm² | IoU | patch CD mm² |",
        "|---|---|---|---|---|",
    ]
    for label, res in (("NDCF", nd), ("NDCF with the band", nb), ("NDCF + stage=contact", nt),
                       ("4.5.1 baseline", bl), ("template baseline", bt)):
        if not res:
            continue
        for terrain, b in res["summary"].items():
            if terrain != "all":
                lines.append(f"| {label} ({terrain}) | {b['trials']} | {_fmt(b['geometry_cd_mm2'])} | {_fmt(b['iou'])} | "
                             f"{_fmt(b['patch_cd_mm2'], 2)} |")
    lines += [
        "",
        "Timing per press on this CPU (Table 4.2; the evaluation of the kept weights, one process at a time, "
        "two threads):",
        "",
        "| method | inference s | meshing s |",
        "|---|---|---|",
        f"| NDCF | {_fmt(s_nd['infer_s'])} | {_fmt(s_nd['mesh_s'])} |",
        f"| 4.5.1 baseline | {_fmt(s_bl['infer_s'])} | {_fmt(s_bl['mesh_s'])} |",
        *([f"| template baseline | {_fmt(bt['summary']['all']['infer_s'])} | {_fmt(bt['summary']['all']['mesh_s'])} |"]
          if bt else []),
        "| thesis Table 4.2 NDCF (GPU) | 0.173 (0.006) | 1.906 (0.378) |",
        "",
        "The fixed-protocol timing (1024 points, 100 latent steps, 64³ mesh, 2 threads) is in "
        "[docs/benchmarks.md](../benchmarks.md#ndcf).",
        "",
        "## Reading the numbers",
        "",
        HAND_START,
        *_reading(nt, nd, nb, bl, bt),
        f"- On the {nd['eps_selection']['val_presses'] if nd.get('eps_selection') else '?'} val presses, where "
        f"every training length and inference setting was picked, the kept weights score {_val_best(nd)} mm² (NDCF), "
        + (f"{_val_best(nb)} (with the band), " if nb else "")
        + f"{_val_best(nt)} (+ `stage=contact`) and {_val_best(bl)} (4.5.1 baseline)"
        + (f"; the template baseline {_val_best(bt)}" if bt else "")
        + f". The test set has {s_nd['trials']} presses and the patch CD's "
        "standard deviation is close to its mean there, so a difference of a few mm² on test alone is within its "
        "noise.",
        HAND_END,
        "",
        "## Pictures",
        "",
        "Predicted vs true deformed geometry and contact patch, the first test press of each terrain "
        "(like Fig. 4.6 / 4.7):",
        "",
    ]
    for name, res in (("NDCF", nd), ("4.5.1 baseline", bl), ("template baseline", bt)):
        if not res:
            continue
        for png in res.get("doc_plots", []):
            lines.append(f"![{name} {png}]({figs.name}/{png})")
            lines.append("")

    def minutes(tr):
        return tr.get("train_seconds_total") or tr.get("seconds") or 0.0

    def trained(label, res, by_steps=False):
        """by_steps: the kept weights by step alone (stage=contact infers its codes before its first step)."""
        tr, fin = res["train"], res.get("final_train") or res["train"]
        when = "" if by_steps else f"{minutes(tr) / 60:.1f} min "
        kept = (f"; weights kept from {when}({tr['epochs']} epochs, {tr['steps']} steps)"
                if res.get("selection") else "")
        return f"{label}: {minutes(fin) / 60:.1f} min ({fin['epochs']} epochs, {fin['steps']} steps){kept}"

    codes = f", of which {code_s:.0f} s inferred the codes of the {splits.get('train')} train trials" if code_s else ""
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
        + trained("trained for", nd) + "; 4 trials × (1000 off-surface + 500 surface) points per step. "
        "Then (tried, not adopted) `stage=contact` from the final `stage=train` weights, "
        + trained("trained for", nt, by_steps=True) + codes
        + "; 4 trials × 500 surface points per step" + (" + 1000 band points" if band_mm else "")
        + f". The budget of `stage=train` + "
        f"`stage=contact` is the baselines' {p['train_minutes']:g} min.",
        "- Baselines, on the same trials with camera-subset augmentation (their surface clouds meshed by Poisson "
        "reconstruction for the IoU): " + trained("4.5.1", bl) + ("; " + trained("template", bt) if bt else "") + ".",
        *(["- Ablation, `stage=contact` with a 1.5 mm band, from the same `stage=train` weights: "
           + trained("trained for", nb, by_steps=True) + "."] if nb else []),
        "- Two runs at a time, one core each: NDCF (`stage=train`, then `stage=contact`) beside the 4.5.1 "
        "baseline; the other runs of this page two at a time after them.",
        "- Wall time of each step of this script (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items())
        + " (steps reused from an earlier run are not listed).",
        "",
        "## Reproduce",
        "",
        "```",
        f"python scripts/results_ndcf.py --preset {args.preset}" + (" --extras" if bt or nb else ""),
        "```",
        "",
        "which runs:",
        "",
        "```",
        f"contactkit sim press --out RAW --episodes {p['presses']} --terrain all --seed {args.seed}",
        f"contactkit pipeline run ndcf raw=RAW out=OUT samples.rotations={p['rotations']}",
        "contactkit train fit model=ndcf experiment=ndcf_pretrain_cpu data=OUT/datasets/ndcf",
        f"contactkit train fit model=ndcf experiment=ndcf_cpu stage=train data=OUT/datasets/ndcf "
        f"trainer.max_epochs=100000 +trainer.max_time={_hms(p['train_minutes'] - p['contact_minutes'])} "
        f"snapshot_minutes={p['snapshot_minutes']} run_dir=RUNS/ndcf_cpu_train",
        f"contactkit train fit model=ndcf experiment=ndcf_cpu stage=contact data=OUT/datasets/ndcf "
        f"model.trained=RUNS/ndcf_cpu_train/checkpoint.pt trainer.max_epochs=100000 "
        f"+trainer.max_time={_hms(p['contact_minutes'])} snapshot_minutes={p['contact_snapshot_minutes']} "
        "run_dir=RUNS/ndcf_cpu_contact",
        f"contactkit train fit model=ndcf_baseline experiment=ndcf_baseline_cpu data=OUT/datasets/ndcf "
        f"trainer.max_time={_hms(p['train_minutes'])} snapshot_minutes={p['snapshot_minutes']} "
        "run_dir=RUNS/ndcf_baseline_cpu",
        *([f"contactkit train fit model=ndcf_baseline experiment=ndcf_baseline_template_cpu data=OUT/datasets/ndcf "
           f"trainer.max_time={_hms(p['train_minutes'])} run_dir=RUNS/ndcf_baseline_template_cpu"] if bt else []),
        *([f"contactkit train fit model=ndcf experiment=ndcf_cpu stage=contact data=OUT/datasets/ndcf "
           f"model.trained=RUNS/ndcf_cpu_train/checkpoint.pt model.contact_band=0.0015 trainer.max_epochs=100000 "
           f"+trainer.max_time={_hms(p['contact_minutes'])} snapshot_minutes={p['contact_snapshot_minutes']} "
           "run_dir=RUNS/ndcf_cpu_contact_band"] if nb else []),
        *(["# the other stage=contact settings of the table: the stage=contact command above with "
           "model.contact_band=BAND_M optim.lr=LR run_dir=RUNS/RUN"]
          if len(results.get("contact_variants") or []) > 2 else []),
        *(["# the stage=train variants of the table: the stage=train command above with the row's options and "
           "run_dir=RUNS/RUN"] if results.get("train_variants") else []),
        "# for each run: training length on the val presses, then the test presses",
        "contactkit train select run=RUN_DIR data=OUT/datasets/ndcf metric=patch_cd_mm2",
        "contactkit train eval ckpt=RUN_DIR/selected/checkpoint.pt data=OUT/datasets/ndcf",
        "```",
        "",
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_page(path.stem, "\n".join(lines), path.parent, template_for(path, "ndcf"))
    (path.parent / f"{path.stem}.json").write_text(json.dumps(_relative({"results": results, "times": times}),
                                                              indent=1, default=str))


def _reading(contact: dict, train: dict, nb: dict | None, bl: dict, bt: dict | None) -> list[str]:
    """What the numbers say that the tables alone do not (the figures are this run's); contact: the
    stage=contact run, train: the reported stage=train run."""
    def fw(res, key="patch_cd_mm2"):
        v = (res.get("final_weights") or {}).get(key)
        return "–" if v is None else f"{v:.1f}"

    def steps(res):
        sel = res.get("selection") or {}
        return next((c["step"] for c in sel.get("candidates", []) if c["name"] == sel.get("selected")), "?")

    lines = [
        "- Where NDCF's patch Chamfer comes from, split into missed and spurious contact, with oracle contact "
        "labellings of its own predicted surface: [ndcf_patch_analysis.md](ndcf_patch_analysis.md) "
        "(`python scripts/ndcf_patch_analysis.py`).",
        "- The same kept weights on all four rotation copies of the test presses (48 trials, correlated copies "
        "of 12 presses), a check of the headline on a larger sample: "
        "[ndcf_all_rotations.md](ndcf_all_rotations.md).",
        "- The same kept weights, with the settings each picked on val, on over a hundred new held-out presses, a far larger "
        "test than these 12: [ndcf_heldout.md](ndcf_heldout.md) (`python scripts/results_ndcf_heldout.py`).",
        "- Both methods trained again with every trial also mirrored (`samples.mirror=true`, twice the train "
        "trials), scored on these, the held-out presses and a 90-press dev set: "
        "[ndcf_mirror.md](ndcf_mirror.md) (`python scripts/results_ndcf_mirror.py`).",
        "- The baseline, this NDCF and chosen variants on that dev set, where a choice between runs is made: "
        "[ndcf_dev.md](ndcf_dev.md) (`python scripts/results_ndcf_dev.py`).",
        "- The 4.5.1 baseline is the thesis's encoder-decoder: a PointNet encoder of the partial cloud, the "
        "wrench embedding concatenated to its bottleneck, and two fully-connected decoders that output the "
        "deformed surface and the contact patch as points (`contactkit.models.ndcf_baseline`, `template=false`).",
        "- `stage=contact` (ours, docs/ndcf.md) was tried and is not adopted. It retrains only T's hypernetwork, "
        "on codes inferred from each train trial's partial cloud the way evaluation infers a held-out press's "
        "(in `stage=train`, T only ever reads auto-decoded codes, fitted to every label of their trial); the "
        f"geometry is unchanged. Its kept weights look better on val ({_val_best(contact)} mm² after "
        f"{steps(contact)} steps, against {_val_best(train)}) and are far worse on test "
        f"({_fmt(contact['summary']['all']['patch_cd_mm2'], 2)} against "
        f"{_fmt(train['summary']['all']['patch_cd_mm2'], 2)} "
        "mm²); so are the other settings tried (table above). On some held-out presses the retrained T marks "
        "contact far from the true patch, which a Chamfer distance punishes hard: it has learned the 568 train "
        "trials' inferred codes, and a held-out press's code, inferred from geometry alone, lands where that "
        "does not hold. 17 val presses did not show it; picking among settings on them was misleading here.",
    ]
    if nb:
        lines.append(f"- With a 1.5 mm band, `stage=contact`'s best val patch CD is {_val_best(nb)} mm² (without, "
                     f"{_val_best(contact)}); final weights on test {fw(nb)} mm².")
    lines += [
        "- E's wrench input is standardised (`model.normalize_wrench=true`): the torques of these presses are "
        "about 1e-3 N·m next to forces of about 1 N, so an unscaled E barely sees them. The run at revision "
        "`6d42b73` picked it on val (29.0 against 29.7 mm²; test 32.0 against 35.1).",
        "- Where NDCF's patch Chamfer is large, the predicted patch covers the main contact but misses a second, "
        "smaller one or is shifted along the face: the cameras seldom see the contact (the terrain hides it), "
        "and the code inferred from what they see moves little with it. The 4.5.1 baseline regresses the patch "
        "from the cloud and wrench directly, with a Chamfer loss on the patch itself, and is best on val after "
        "a few minutes of training (its decoders then fit the train presses).",
    ]
    if bt:
        lines.append("- The template baseline changes one thing: its decoders output offsets from points on the "
                     "nominal cube and on its contact face (`template=true`), so an untrained model already outputs "
                     "the undeformed sponge. It is reported as an extra, harder comparison; the issue's bars are "
                     "against 4.5.1's baseline.")
    return lines


if __name__ == "__main__":
    sys.exit(main())
