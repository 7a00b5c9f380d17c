"""Reproduce docs/results/tactile.md (thesis ch. VI, 6.3.1: the tactile depth, displacement and wrench models,
on a CPU, on objects no model has seen).

    python scripts/results_tactile.py --preset cpu        # the documented run (about 1.5 h here)
    python scripts/results_tactile.py --quick --out DIR   # seconds: tiny lab and models (the tests' run)
    python scripts/results_tactile.py --preset cpu --plan # print the commands, run nothing

Steps (each timed, each resumable):

1. **Generate** into ``W/raw`` with ``contactkit sim tactile`` (the ``tactile_generate`` job, which skips the
   episodes it already committed), ``--task all`` (episode i: depth, displace, poke for i mod 3), two calls
   (:data:`GENERATIONS`): the train objects (cylinder, rectangle, quarter cylinder) with seed 610 from index 0,
   and the held-out objects (slanted rectangle, wrench, screwdriver: Table 6.1's test objects) with seed 620
   from index 100000. No earlier run used either seed.
2. **Pipeline**: ``contactkit pipeline run tacgraph`` on ``W/raw`` with its default split: the train objects'
   episodes hashed 80/10/10 to train / val / test by episode id, the held-out objects' episodes to
   ``test_unseen`` (``holdout_by: tool``).
3. **Train** each family (:data:`FAMILIES`) with its CPU preset ``experiment=<family>_cpu``, seeds 0, 1, 2, in
   child processes two at a time (``runs.fit_in_subprocess``), each for the preset's ``train_minutes``. What is
   chosen, is chosen on val: the kept weights are the best ``val/loss`` epoch's, and the wrench model's
   contact-flag scale Σ and threshold ε are picked on the val frames with those weights.
4. **Evaluate** each run's kept weights once on ``test_unseen`` (the issue's bars) and once on ``test`` (the
   seen objects' held-back episodes), each beside its trivial baseline (the train-mean depth map or
   prediction). Nothing is chosen on either.
5. **Write** the page through ``pages.write_page`` (its hand-written reading kept), ``results.json``, the bar
   chart ``ratios.png`` and seed 0's example plots in the page's figure folder (the page's path without ``.md``).

``--quick`` is the ``quick`` preset (32x24 images, a few episodes, tiny networks fitted in this process) in a
temporary work folder; its figures mean nothing. ``--out DIR`` writes the page (``DIR/tactile.md``,
``DIR/figures/tactile.json``, ``DIR/tactile/``) instead of ``--doc``.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import shutil
import sys
import time
from pathlib import Path

from .pages import HAND_END, HAND_START, template_for, write_page
from .plans import hms
from .protocol import SeedFigure, bar_status
from .runs import ROOT, StageSeconds, page_parser, save_figure, settle_page, train_runs
from .runs import git_rev as _git_rev

PAGE = "tactile"
FAMILIES = ("tactile_depth", "tactile_displacement", "tactile_wrench")
#: the dataset kind each family trains on (docs/tactile.md, "Dataset kinds").
DATA = {"tactile_depth": "tactile_depth", "tactile_displacement": "tactile_grasp", "tactile_wrench": "tactile_grasp"}
#: name -> (object set, generation seed, first episode index); the count is the preset's.
GENERATIONS = {"train_objects": ("train", 610, 0), "heldout_objects": ("test", 620, 100_000)}
EVAL_SPLITS = ("test_unseen", "test")
TRAIN_OBJECTS = ("cylinder", "rectangle", "quarter_cylinder")
HELDOUT_OBJECTS = ("slanted_rectangle", "wrench", "screwdriver")

#: the quick presets' lab (32x24 tactile images, fewer grasps, deltas and poke frames; the tacgraph page's too).
QUICK_LAB = ["generate_tactile.tactile.image_size=[32,24]", "+generate_tactile.tactile.camera_size=[40,30]",
              "+generate_tactile.tactile.grasps=2", "+generate_tactile.tactile.deltas=3",
              "+generate_tactile.tactile.frames_per_poke=2"]
_QUICK_FIT = {
    "tactile_depth": ["model.net_size=[16,16]", "model.channels=[4,8]", "batch_size=4", "trainer.max_epochs=3",
                      "optim.lr=1e-2"],
    "tactile_displacement": ["model.channels=[4,8]", "model.hidden=[8]", "batch_size=8", "trainer.max_epochs=2"],
    "tactile_wrench": ["model.channels=[4,8]", "model.hidden=[8]", "batch_size=8", "trainer.max_epochs=2"],
}

PRESETS = {
    # issue 30's CPU preset: 360 train-object + 120 held-out episodes at 160x120 (the presets' image size);
    # the nine fits (3 families x 3 seeds) two at a time at 11 min each: five rounds, about 60 min of wall clock.
    "cpu": {"episodes": {"train_objects": 360, "heldout_objects": 120}, "seeds": (0, 1, 2), "train_minutes": 11.0,
            "workers": 2, "sim": ["generate_tactile.tactile.image_size=[160,120]"], "pipeline": [],
            "fit": {f: [] for f in FAMILIES}},
    # --quick: end to end in seconds (a test runs it); the figures mean nothing.
    "quick": {"episodes": {"train_objects": 9, "heldout_objects": 3}, "seeds": (0, 1), "train_minutes": None,
              "workers": 0, "in_process": True, "sim": QUICK_LAB,
              "pipeline": ["samples.split.fractions.train=0.5", "samples.split.fractions.val=0.25",
                           "samples.split.fractions.test=0.25"],
              "fit": {f: ["model.image_size=[32,24]", "trainer.max_time=null", *o] for f, o in _QUICK_FIT.items()}},
}

#: (key, label, unit, digits, lower is better) of the figures each family reports.
FIGURES = {
    "tactile_depth": (("mae_contact_mm", "depth MAE on contact pixels", "mm", 4, True),
                      ("baseline_mae_contact_mm", "the train-mean depth map's MAE", "mm", 4, True),
                      ("mae_contact_ratio", "MAE / the train mean's", "", 3, True),
                      ("mask_iou", "contact-mask IoU", "", 3, False),
                      ("cloud_error_mm", "tactile cloud point error", "mm", 4, True)),
    "tactile_displacement": (("rot_rmse", "δ rotation RMSE", "mrad", 3, True),
                             ("rot_ratio", "δ rotation RMSE / label std", "", 3, True),
                             ("rot_base_ratio", "train-mean δ rotation / label std", "", 3, True),
                             ("trans_rmse", "δ translation RMSE", "mm", 4, True),
                             ("trans_ratio", "δ translation RMSE / label std", "", 3, True),
                             ("trans_base_ratio", "train-mean δ translation / label std", "", 3, True)),
    "tactile_wrench": (("force_rmse", "w force RMSE", "N", 3, True),
                       ("force_ratio", "w force RMSE / label std", "", 3, True),
                       ("force_base_ratio", "train-mean force / label std", "", 3, True),
                       ("torque_rmse", "w torque RMSE", "N·mm", 2, True),
                       ("torque_ratio", "w torque RMSE / label std", "", 3, True),
                       ("torque_base_ratio", "train-mean torque / label std", "", 3, True),
                       ("flag_accuracy", "contact-flag accuracy", "", 3, False)),
}
#: issue 30's bars on the held-out objects: (family, figure key, bar, lower is better, text).
BARS = (("tactile_depth", "mae_contact_ratio", 0.5, True, "Depth MAE on contact pixels ≤ 0.5× the train-mean map's"),
        ("tactile_depth", "mask_iou", 0.8, False, "Depth contact-mask IoU ≥ 0.8"),
        ("tactile_displacement", "rot_ratio", 0.5, True, "δ rotation error ≤ 0.5× the label std"),
        ("tactile_displacement", "trans_ratio", 0.5, True, "δ translation error ≤ 0.5× the label std"),
        ("tactile_wrench", "force_ratio", 0.5, True, "w force error ≤ 0.5× the label std"),
        ("tactile_wrench", "torque_ratio", 0.5, True, "w torque error ≤ 0.5× the label std"),
        ("tactile_wrench", "flag_accuracy", 0.95, False, "Contact-flag accuracy ≥ 95 %"))
TIME_BARS = {"generate": 30.0, "train": 60.0}  # minutes on this machine (issue 30)
MIN_SAMPLES = 5  # a per-group ratio to the label std needs at least this many samples


def episode_ids(p: dict, name: str) -> list[str]:
    from contactkit.sim.tactile import tactile_episode_id

    start = GENERATIONS[name][2]
    return [tactile_episode_id(i) for i in range(start, start + p["episodes"][name])]


def generation_calls(p: dict, raw: Path) -> list[dict]:
    calls = []
    for name, (objects, seed, start) in GENERATIONS.items():
        over = [*([f"generate_tactile.start={start}"] if start else []), *p["sim"]]
        n = p["episodes"][name]
        cmd = (f"contactkit sim tactile --out {raw} --episodes {n} --task all --objects {objects} --seed {seed} "
               f"--workers {p['workers']} " + " ".join(shlex.quote(o) for o in over))
        calls.append({"name": name, "objects": objects, "seed": seed, "start": start, "episodes": n,
                      "overrides": over, "command": cmd})
    return calls


def pipeline_overrides(p: dict, raw: Path, out: Path) -> list[str]:
    return [f"raw={raw}", f"out={out}", f"workers={p['workers']}", *p["pipeline"]]


def run_name(family: str, seed: int) -> str:
    return f"{family}_seed{seed}"


def fit_overrides(p: dict, out: Path, family: str, seed: int) -> list[str]:
    budget = [] if p["train_minutes"] is None else [f"trainer.max_time={hms(p['train_minutes'])}"]
    return [f"model={family}", f"experiment={family}_cpu", f"data={out / 'datasets' / DATA[family]}", f"seed={seed}",
            "eval_after_fit=false", "logger=csv", "trainer.enable_progress_bar=false", *budget, *p["fit"][family]]


def plan(p: dict, work: Path) -> list[str]:
    """The commands the preset runs, in order (``W`` the work folder)."""
    raw, out = work / "raw", work / "out"
    lines = [c["command"] for c in generation_calls(p, raw)]
    lines.append("contactkit pipeline run tacgraph " + " ".join(shlex.quote(o) for o in pipeline_overrides(p, raw, out)))
    for family in FAMILIES:
        for seed in p["seeds"]:
            lines.append("contactkit train fit " + " ".join(shlex.quote(o) for o in fit_overrides(p, out, family, seed))
                         + f" run_dir={work / 'runs' / run_name(family, seed)}")
    for family in FAMILIES:
        for seed in p["seeds"]:
            run = work / "runs" / run_name(family, seed)
            for split in EVAL_SPLITS:
                lines.append(f"contactkit train eval ckpt={run}/checkpoint.pt data={out / 'datasets' / DATA[family]} "
                             f"split={split}  # into {run}/eval_{split}")
    return lines


# --------------------------------------------------------------------------- collecting the figures


def figures_of_block(family: str, m: dict | None) -> dict[str, float | None]:
    """The page's figures (:data:`FIGURES` keys) of one metrics block of a family's evaluation."""
    if not m:
        return {}
    if family == "tactile_depth":
        return {k: m.get(k) for k in ("mae_contact_mm", "baseline_mae_contact_mm", "mae_contact_ratio", "mask_iou",
                                      "cloud_error_mm")}
    groups = {"tactile_displacement": (("rot", 1e3), ("trans", 1e3)),
              "tactile_wrench": (("force", 1.0), ("torque", 1e3))}[family]
    out: dict[str, float | None] = {}
    for g, scale in groups:
        b = m.get(g) or {}
        std = b.get("label_std")
        # a ratio to the std needs a spread to divide by: none over fewer than MIN_SAMPLES samples or a std at
        # rounding level (one object's few frames)
        ratios = std is not None and std > 1e-9 and int(m.get("samples") or 0) >= MIN_SAMPLES
        out[f"{g}_rmse"] = None if b.get("rmse") is None else b["rmse"] * scale
        out[f"{g}_ratio"] = b.get("ratio_to_std") if ratios else None
        out[f"{g}_base_ratio"] = (b["baseline_rmse"] / std) if ratios and b.get("baseline_rmse") is not None else None
    if family == "tactile_wrench":
        out["flag_accuracy"] = m.get("contact_flag_accuracy")
    return out


def collect_rows(evals: dict) -> list[dict]:
    """``evals[family][split][seed]`` = metrics.json → rows {family, split, group, key, seeds: {seed: value},
    mean, spread, min, max, n} (groups ``all`` and ``object=<name>``)."""
    rows = []
    for family, by_split in evals.items():
        for split, by_seed in by_split.items():
            groups = ["all", *sorted({g for m in by_seed.values() for g in (m.get("groups") or {})})]
            for group in groups:
                per_seed = {seed: figures_of_block(family, m if group == "all" else (m.get("groups") or {}).get(group))
                            for seed, m in by_seed.items()}
                for key, *_ in FIGURES[family]:
                    vals = {s: f.get(key) for s, f in per_seed.items() if f.get(key) is not None}
                    try:
                        fig = SeedFigure.of(vals.values())
                    except ValueError:
                        continue
                    rows.append({"family": family, "split": split, "group": group, "key": key,
                                 "seeds": {str(s): v for s, v in vals.items()}, **fig.as_json()})
    return rows


def find(rows: list[dict], family: str, key: str, split: str = "test_unseen", group: str = "all") -> dict | None:
    for r in rows:
        if (r["family"], r["key"], r["split"], r["group"]) == (family, key, split, group):
            return r
    return None


def _fmt(r: dict | None, digits: int) -> str:
    return "—" if r is None else SeedFigure(tuple(r["values"])).text(digits)


def bars(rows: list[dict], done: dict) -> list[str]:
    out = []
    for family, key, bar, lower, text in BARS:
        r = find(rows, family, key)
        if r is None:
            out.append(f"- **{text}**: no figure (no test_unseen evaluation).")
            continue
        st = bar_status(r["values"], bar, lower_is_better=lower, digits=3)
        digits = next(d for k, _, _, d, _ in FIGURES[family] if k == key)
        out.append(f"- {text}: {_fmt(r, digits)} over {st['n']} seeds: **{st['text']}**.")
    for step, limit in TIME_BARS.items():
        s = done.get(step)
        if s is None:
            out.append(f"- {step} within {limit:g} min: not timed.")
        else:
            met = s / 60 <= limit
            out.append(f"- {'Generation' if step == 'generate' else 'Training (all fits, wall clock)'} within "
                       f"{limit:g} min: {s / 60:.1f} min, **{'met' if met else 'missed'}**.")
    return out


def family_table(rows: list[dict], family: str, split: str) -> list[str]:
    if not any(r["family"] == family and r["split"] == split for r in rows):
        return [f"No `{split}` samples of this family's kind."]
    objects = _objects(rows, family, split)
    lines = ["| figure | unit | all objects |" + "".join(f" {o} |" for o in objects),
             "|---|---|---|" + "---|" * len(objects)]
    for key, label, unit, digits, _ in FIGURES[family]:
        cells = [_fmt(find(rows, family, key, split), digits)]
        cells += [_fmt(find(rows, family, key, split, f"object={o}"), digits) for o in objects]
        lines.append(f"| {label} | {unit or '–'} | " + " | ".join(cells) + " |")
    return lines


def _objects(rows: list[dict], family: str, split: str) -> list[str]:
    order = (*TRAIN_OBJECTS, *HELDOUT_OBJECTS)
    have = {r["group"].split("=", 1)[1] for r in rows if r["family"] == family and r["split"] == split
            and r["group"].startswith("object=")}
    return [o for o in order if o in have]


def plot_ratios(rows: list[dict], path: Path) -> Path:
    """Each model's error over its label std (depth: over the train-mean map's MAE) on test_unseen, every seed,
    beside the trivial baseline's; the bar at 0.5."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    items = [("depth MAE", "tactile_depth", "mae_contact_ratio", None),
             ("δ rotation", "tactile_displacement", "rot_ratio", "rot_base_ratio"),
             ("δ translation", "tactile_displacement", "trans_ratio", "trans_base_ratio"),
             ("w force", "tactile_wrench", "force_ratio", "force_base_ratio"),
             ("w torque", "tactile_wrench", "torque_ratio", "torque_base_ratio")]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for i, (label, family, key, base) in enumerate(items):
        r = find(rows, family, key)
        if r is not None:
            ax.bar(i - 0.18, r["mean"], 0.34, color="tab:blue", label="model" if i == 0 else None)
            ax.plot([i - 0.18] * r["n"], r["values"], "k.", ms=4)
        b = find(rows, family, base) if base else None
        base_val = 1.0 if base is None else (b["mean"] if b else None)
        if base_val is not None:
            ax.bar(i + 0.18, base_val, 0.34, color="tab:gray", label="train mean" if i == 0 else None)
    ax.axhline(0.5, color="tab:red", lw=1, ls="--", label="bar (0.5)")
    ax.set_xticks(range(len(items)), [it[0] for it in items])
    ax.set_ylabel("error / label std\n(depth: / train-mean MAE)")
    ax.set_title("held-out objects (test_unseen): mean over seeds, dots per seed")
    ax.legend(fontsize=7, loc="upper right")
    return save_figure(fig, path)


# --------------------------------------------------------------------------- the run


def main(argv=None) -> int:
    ap = page_parser(__doc__, PAGE, PRESETS, until=True)
    ap.add_argument("--families", default=",".join(FAMILIES),
                    help="train only these families (comma list) in this call; the page needs all three")
    args = ap.parse_args(argv)
    train_only = [f for f in args.families.split(",") if f]
    unknown = sorted(set(train_only) - set(FAMILIES))
    if unknown:
        ap.error(f"--families: unknown {', '.join(unknown)}; choose from {', '.join(FAMILIES)}")
    settled = settle_page(args, ap, PAGE, PRESETS, plan)
    if settled is None:
        return 0
    p, work = settled
    raw, out = work / "raw", work / "out"
    done = StageSeconds(work)
    record = done.record

    # 1. generation: committed episodes are skipped (the job resumes)
    from contactkit.sim.tactile import generate_tactile

    t0, simulated = time.perf_counter(), 0
    for c in generation_calls(p, raw):
        print(f"[results] {c['command']}", flush=True)
        rep = generate_tactile(raw, episodes=c["episodes"], task="all", objects=c["objects"], seed=c["seed"],
                               workers=p["workers"], overrides=c["overrides"])
        simulated += sum(s.succeeded for s in rep.stages)
    if simulated:
        record("generate", done.get("generate", 0.0) + time.perf_counter() - t0)
    if args.until == "generate":
        return 0

    # 2. the pipeline (default split: train objects hashed 80/10/10, held-out objects to test_unseen)
    if not done.run_job("tacgraph", pipeline_overrides(p, raw, out)):
        print("pipeline failed", file=sys.stderr)
        return 1
    if args.until == "pipeline":
        return 0

    # 3. training, two at a time (one thread each); a run holding checkpoint.pt is kept
    runs = [(family, seed, work / "runs" / run_name(family, seed)) for seed in p["seeds"] for family in FAMILIES]
    todo = [r for r in runs if not (r[2] / "checkpoint.pt").is_file() and r[0] in train_only]
    t0 = time.perf_counter()
    train_runs([(run, fit_overrides(p, out, family, seed)) for family, seed, run in todo], bool(p.get("in_process")))
    if todo:
        record("train", done.get("train", 0.0) + time.perf_counter() - t0)
    if args.until == "train":
        return 0
    missing = [run.name for _, _, run in runs if not (run / "checkpoint.pt").is_file()]
    if missing:
        print(f"not trained yet: {', '.join(missing)} (the page needs every family and seed; run without "
              "--families)", file=sys.stderr)
        return 1

    # 4. one evaluation per run and split (kept when newer than its checkpoint)
    from contactkit.train.checkpoint import load_checkpoint
    from contactkit.train.fit import evaluate

    manifests = {k: json.loads((out / "datasets" / k / "manifest.json").read_text()) for k in set(DATA.values())}
    evals: dict = {f: {} for f in FAMILIES}
    fits: dict = {}
    for family, seed, run in runs:
        ckpt = run / "checkpoint.pt"
        for split in EVAL_SPLITS:
            if not (manifests[DATA[family]]["splits"].get(split) or {}).get("samples"):
                continue
            mf = run / f"eval_{split}" / "metrics.json"
            if not mf.is_file() or mf.stat().st_mtime < ckpt.stat().st_mtime:
                t0 = time.perf_counter()
                evaluate(ckpt, out / "datasets" / DATA[family], split=split, out_dir=run / f"eval_{split}")
                record(f"eval_{run.name}_{split}", time.perf_counter() - t0)
            evals[family].setdefault(split, {})[seed] = json.loads(mf.read_text())
        train = load_checkpoint(ckpt).get("train") or {}
        fits[run.name] = {k: train.get(k) for k in ("seconds", "epochs", "steps", "best_val", "stopped")}

    # 5. figures, JSON and the page
    doc = Path(args.doc)
    figs = doc.with_suffix("")
    figs.mkdir(parents=True, exist_ok=True)
    rows = collect_rows(evals)
    plot_ratios(rows, figs / "ratios.png")
    examples = []
    for family in FAMILIES:
        run = work / "runs" / run_name(family, p["seeds"][0])
        for png in sorted((run / "eval_test_unseen").glob("*.png")):
            shutil.copyfile(png, figs / f"{family}_{png.name}")
            examples.append(f"{family}_{png.name}")
    sizes = data_sizes(p, raw, out, manifests)
    flags = {run: (evals["tactile_wrench"].get("test_unseen", {}).get(seed) or {}).get("contact_flag")
             for run, seed in ((run_name("tactile_wrench", s), s) for s in p["seeds"])}
    result = {"preset": args.preset, "git": _git_rev(), "seeds": list(p["seeds"]), "rows": rows, "fits": fits,
              "sizes": sizes, "stage_seconds": done, "contact_flag": flags}
    (figs / "results.json").write_text(json.dumps(result, indent=1, ensure_ascii=False) + "\n")
    write_doc(doc, args, p, work, rows, sizes, done, fits, figs, examples)
    print(f"wrote {doc}")
    return 0


def data_sizes(p: dict, raw: Path, out: Path, manifests: dict) -> dict:
    """Episodes planned and written per generation (per task and object), and samples per kind and split."""
    import yaml

    gens = {}
    for name in GENERATIONS:
        ids = episode_ids(p, name)
        tasks: dict[str, int] = {}
        objects: dict[str, int] = {}
        for i in ids:
            f = raw / i / "episode.yaml"
            if f.is_file():
                meta = yaml.safe_load(f.read_text())
                tasks[meta["task"]] = tasks.get(meta["task"], 0) + 1
                objects[meta["tool"]] = objects.get(meta["tool"], 0) + 1
        gens[name] = {"planned": len(ids), "written": sum(tasks.values()), "tasks": tasks, "objects": objects}
    kinds = {k: {s: {"episodes": v.get("episodes", 0), "samples": v.get("samples", 0)}
                 for s, v in m["splits"].items()} for k, m in manifests.items()}
    raw_bytes = sum(f.stat().st_size for f in raw.rglob("*") if f.is_file()) if raw.is_dir() else 0
    return {"generations": gens, "kinds": kinds, "raw_bytes": raw_bytes}


def _minutes(s) -> str:
    if s is None:
        return "—"
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def write_doc(doc: Path, args, p: dict, work: Path, rows, sizes, done, fits, figs: Path, examples) -> None:
    import torch

    rel = figs.name
    seeds = ", ".join(map(str, p["seeds"]))
    cmd = "--quick" if args.quick else f"--preset {args.preset}"
    machine = (f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}, "
               "no GPU (trainer=cpu)")
    quick = " **The quick preset: tiny data and networks; the figures mean nothing.**" if args.quick else ""
    lines = ["# Tactile models (thesis ch. VI, 6.3.1) — CPU results", "",
             f"Reproduce: `python scripts/results_tactile.py {cmd}` (git revision `{_git_rev()}`; {machine}). "
             "Every figure is a mean ± spread (half the range) over the training seeds "
             f"({seeds}) of one evaluation, under docs/results/PROTOCOL.md: a bar is met by the seed mean, and the "
             "worst seed's margin is given beside it. The issue's bars are on `test_unseen`, the held-out objects "
             "(slanted rectangle, wrench, screwdriver), which no model saw in training and no choice looked at." + quick,
             "", "## Bars of the issue", "", *bars(rows, done), ""]
    # data
    lines += ["## Data", "",
              "Episodes of `contactkit sim tactile --task all` (the simulated lab of docs/tactile.md: episode i is a "
              "depth, displace or poke episode for i mod 3), two generations from seeds no earlier run used, "
              "through `contactkit pipeline run tacgraph` with its default split: the train objects' episodes "
              "hashed 80/10/10 by episode id to train / val / test, the held-out objects' episodes to "
              "`test_unseen`.", "",
              "| generation | objects | seed | first index | planned | written | depth / displace / poke | per object |",
              "|---|---|---|---|---|---|---|---|"]
    for c in generation_calls(p, work / "raw"):
        g = sizes["generations"][c["name"]]
        t = g["tasks"]
        objs = ", ".join(f"{o} {n}" for o, n in sorted(g["objects"].items()))
        lines.append(f"| {c['name']} | {c['objects']} | {c['seed']} | {c['start']} | {g['planned']} | {g['written']} "
                     f"| {t.get('depth', 0)} / {t.get('displace', 0)} / {t.get('poke', 0)} | {objs} |")
    lines += ["", "Samples (episodes) per kind and split:", "",
              "| kind | train | val | test | test_unseen |", "|---|---|---|---|---|"]
    for kind, splits in sorted(sizes["kinds"].items()):
        cells = [f"{(splits.get(s) or {}).get('samples', 0)} ({(splits.get(s) or {}).get('episodes', 0)})"
                 for s in ("train", "val", "test", "test_unseen")]
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    lines += ["", f"Raw episodes: {sizes['raw_bytes'] / 2**20:.0f} MiB (lossless GelSight frames, "
              + ("160×120" if not args.quick else "32×24") + ").", ""]
    # held-out
    lines += ["## Held-out objects (test_unseen)", "",
              "Each model beside its trivial baseline (the train split's mean depth map, or its mean δ or w), "
              "per object. The thesis gives no figure for the tactile models themselves (its Table 6.3 reports the "
              "downstream contact force, about 0.6 N for every method, all of which use the wrench model); the "
              "bars are the issue's.", ""]
    for family in FAMILIES:
        lines += [f"### `{family}`", "", *family_table(rows, family, "test_unseen"), ""]
    lines += [f"![error over label std, held-out objects]({rel}/ratios.png)", ""]
    for ex in examples:
        lines.append(f"![{ex[:-4]}]({rel}/{ex})")
    lines += ["", "## Seen objects (test split of the train objects)", "",
              "The same figures on the train objects' held-back episodes (not the issue's bars; how much is lost "
              "on unseen shapes).", ""]
    for family in FAMILIES:
        lines += [f"### `{family}`", "", *family_table(rows, family, "test"), ""]
    # training
    lines += ["## Training", "",
              "Each family's CPU preset (`experiment=<family>_cpu`, configs/experiment/), one thread per fit, two "
              "fits at a time; the kept weights are the best `val/loss` epoch's; the wrench model's contact flag "
              "(Σ, ε) is chosen on val with them."
              + ("" if p["train_minutes"] is None else
                 f" Deviation from the presets' 20-minute budget: {p['train_minutes']:g} minutes per fit, so that "
                 "three seeds of the three families fit the issue's 60 minutes."), "",
              "| run | epochs | steps | best val loss | seconds |", "|---|---|---|---|---|"]
    for name, f in fits.items():
        bv = f.get("best_val")
        lines.append(f"| {name} | {f.get('epochs') if f.get('epochs') is not None else '—'} | "
                     f"{f.get('steps') if f.get('steps') is not None else '—'} | "
                     f"{'—' if bv is None else f'{bv:.4g}'} | {_minutes(f.get('seconds'))} |")
    lines += [""]
    lines += ["## Times", "", "| step | wall clock |", "|---|---|",
              f"| generate | {_minutes(done.get('generate'))} |", f"| pipeline | {_minutes(done.get('pipeline'))} |",
              f"| train (all fits) | {_minutes(done.get('train'))} |",
              f"| evaluate (all runs, both splits) | "
              f"{_minutes(sum(v for k, v in done.items() if k.startswith('eval_')) or None)} |", ""]
    lines += ["## Commands", "", "What the command runs (`W` the work folder):", "", "```"]
    lines += [ln.replace(str(work), "W").replace(str(ROOT) + "/", "") for ln in plan(p, work)]
    lines += ["```", ""]
    lines += ["## Reading these numbers", "", HAND_START, HAND_END, ""]
    text = "\n".join(lines)
    write_page(PAGE, text, doc.parent, template_for(doc, PAGE))
