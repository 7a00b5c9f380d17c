"""Reproduce docs/results/deformable_rigid.md (thesis ch. V, a deformable tool on a rigid block, on a CPU).

    python scripts/results_deformable_rigid.py --preset cpu      # the documented run (hours)
    python scripts/results_deformable_rigid.py --preset small    # about an hour: 48 train episodes, 6-min fits
    python scripts/results_deformable_rigid.py --quick --out DIR # seconds: tiny data and models (the tests' run)
    python scripts/results_deformable_rigid.py --preset cpu --plan   # print the commands, run nothing

Steps (each timed, each resumable):

1. **Generate** into ``W/raw`` with ``contactkit sim push`` (the ``fem_push_generate`` job, which skips the
   episodes it already committed), one call per split and shape: shape s (rectangle 0, triangle 1,
   pentagon 2), ``--primitive all`` (even indices push, odd ones pivot), ``generate_push.start=START``:
   train seed 510 from s·10000, val seed 520 from s·10000 + 5000, test seed 530 from s·10000 + 8000
   (:data:`SPLITS`; counts per shape in :data:`PRESETS`). Episode ids are ``push_<index>``.
2. **Pipeline**: ``contactkit pipeline run deformable_rigid`` once on ``W/raw`` with the split given by
   episode id: ``samples.split.holdout_by=episode_id``, the val and test ids as
   ``samples.split.holdout.val`` / ``.test`` and every other episode in train (``fractions`` 1/0/0).
3. **Train** ``experiment=dr_cpu`` with ``model.env=cqp`` and ``model.env=mlp``, seeds 0, 1, 2, in child
   processes two at a time (``runs.fit_in_subprocess``), each for the preset's ``trainer.max_time``; the
   training length is picked on val (the fit keeps the weights of the best ``val/loss`` epoch).
4. **Evaluate** each run's kept weights once on test (``train.fit.evaluate``): per horizon step 1..4 and
   the mean over steps 1-3, per shape and per primitive, with the Rigid baseline, the CQP (env=cqp) or
   MLP head (env=mlp) table forces, and the CQP on Drake's own pose, tool force and contacts (the floor;
   p_tool the contact-mesh centroid or the centre of pressure).
5. **Force tracking** (5.5.3): the greedy controller against fixed d on the env=cqp seed-0 run
   (``contactkit.train.force_tracking``), trials of generation seed 540 (none of the data's).
6. **Write** the page through ``pages.write_page`` (its hand-written reading kept), ``results.json`` and the
   PNGs (Figs. 5.4, 5.5 and 5.8 like) in the page's figure folder (the page's path without ``.md``).

The test split (seed 530) is read once, by step 4; nothing is chosen on it. ``--quick`` is the ``quick``
preset (one shape, a few 6-action episodes of the coarsest sponge, narrow networks fitted in this process
for one epoch, one force-tracking trial of 2 steps) in a temporary work folder; its figures mean nothing.
``--out DIR`` writes the page (``DIR/deformable_rigid.md``, ``DIR/figures/deformable_rigid.json``, the
figure folder ``DIR/deformable_rigid/``) instead of ``--doc``.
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
from .protocol import SeedFigure, bar_status, ordering
from .runs import StageSeconds, page_parser, save_figure, settle_page, train_runs
from .runs import git_rev as _git_rev

PAGE = "deformable_rigid"
SHAPES = ("rectangle", "triangle", "pentagon")  # shape s starts its indices at s * SHAPE_STRIDE
SHAPE_STRIDE = 10_000
#: split -> (generation seed, first index of shape 0); shape s adds s * SHAPE_STRIDE.
SPLITS = {"train": (510, 0), "val": (520, 5000), "test": (530, 8000)}
ENVS = ("cqp", "mlp")
FT_SEED = 540  # force-tracking trials: trial i is episode i of this generation seed (none of the data's)

_TINY_MODEL = ["model.pointnet_widths=[8,16]", "model.pointnet_head=[8]", "model.latent=16", "model.tool_embed=8",
               "model.vertex_embed=8", "model.action_embed=8", "model.fuse_hidden=[16]",
               "model.dynamics_hidden=[16]", "model.motion_hidden=[16]", "model.tool_hidden=[16]",
               "model.env_hidden=[16]", "batch_size=2"]

PRESETS = {
    # issue 29's CPU preset: 3 shapes x (100 push + 100 pivot) train, 10 + 10 val and 20 + 20 test per shape,
    # each variant trained for 60 min (dr_cpu's budget), 10 force-tracking trials of 15 steps.
    "cpu": {"episodes": {"train": 200, "val": 20, "test": 40}, "shapes": SHAPES, "seeds": (0, 1, 2),
            "train_minutes": 60.0, "trials": 10, "ft_steps": None, "workers": 2,
            "sim": [], "pipeline": ["samples.n_points=128"], "fit": []},
    # a scaled-down run of the same layout (its episodes are the first ones of the cpu preset's ranges):
    # 3 x 16 train, 3 x 4 val, 3 x 8 test, 6-min fits, 10 force-tracking trials of 8 steps.
    "small": {"episodes": {"train": 16, "val": 4, "test": 8}, "shapes": SHAPES, "seeds": (0, 1, 2),
              "train_minutes": 6.0, "trials": 10, "ft_steps": 8, "workers": 2,
              "sim": [], "pipeline": ["samples.n_points=128"], "fit": []},
    # --quick: end to end in seconds (a test runs it); the figures mean nothing.
    "quick": {"episodes": {"train": 2, "val": 1, "test": 2}, "shapes": ("rectangle",), "seeds": (0, 1),
              "train_minutes": None, "trials": 1, "ft_steps": 2, "ft_cells": 1, "workers": 0, "in_process": True,
              "sim": ["+generate_push.push.cells=1", "+generate_push.push.max_actions=6"],
              "pipeline": ["dr_label.params.camera_size=[64,48]", "samples.n_points=128"],
              "fit": [*_TINY_MODEL, "trainer.max_epochs=1", "trainer.max_time=null"]},
}

#: (page label, metric key of an env run, key of the env=mlp run or None) per reported error.
METRICS = {
    "tool_point": ("tool contact point (mm)", "tool_point_error_mm"),
    "tool_force": ("tool force (N)", "tool_force_error_N"),
    "position": ("block position (mm)", "block_position_error_mm"),
    "rotation": ("block rotation (°)", "block_rotation_error_deg"),
    "table_force": ("table force per vertex (N)", None),
    "table_net": ("net table force (N)", None),
}
#: model -> {metric: key in metrics.json}; cqp/mlp read their own runs, rigid and the floors any run.
MODEL_KEYS = {
    "cqp": {"tool_point": "tool_point_error_mm", "tool_force": "tool_force_error_N",
            "position": "block_position_error_mm", "rotation": "block_rotation_error_deg",
            "table_force": "cqp_table_force_error_N", "table_net": "cqp_table_net_force_error_N"},
    "mlp": {"tool_point": "tool_point_error_mm", "tool_force": "tool_force_error_N",
            "position": "block_position_error_mm", "rotation": "block_rotation_error_deg",
            "table_force": "mlp_table_force_error_N", "table_net": "mlp_table_net_force_error_N"},
    "rigid": {"position": "rigid_block_position_error_mm", "rotation": "rigid_block_rotation_error_deg"},
    "floor_centroid": {"table_force": "floor_cqp_table_force_error_N",
                       "table_net": "floor_cqp_table_net_force_error_N"},
    "floor_cop": {"table_force": "floor_cqp_cop_table_force_error_N",
                  "table_net": "floor_cqp_cop_table_net_force_error_N"},
}
MODEL_LABELS = {"cqp": "ours (env=cqp)", "mlp": "MLP head (env=mlp)", "rigid": "Rigid (5.5.1.2)",
                "floor_centroid": "CQP on Drake's truth, p_tool = centroid",
                "floor_cop": "CQP on Drake's truth, p_tool = centre of pressure"}
GROUPS = (None, "shape=rectangle", "shape=triangle", "shape=pentagon", "task=push", "task=pivot")
STEPS = (1, 2, 3, 4, "mean")
#: The thesis's figures (5.5.1; Figs. 5.4, 5.5 plot them, the text gives these bars), mean over 3 steps.
THESIS = {"tool_point": "< 6 mm", "tool_force": "< 0.2 N", "position": "sub-mm", "rotation": "< 0.5°",
          "table_force": "< 0.08 N", "table_net": "–"}


def episode_ids(split: str, shape_index: int, n: int) -> list[str]:
    """The ids the layout gives split ``split`` of shape ``shape_index`` (n episodes)."""
    from contactkit.sim.fem_push import push_episode_id

    start = shape_index * SHAPE_STRIDE + SPLITS[split][1]
    return [push_episode_id(i) for i in range(start, start + n)]


def generation_calls(p: dict, raw: Path) -> list[dict]:
    """One ``sim push`` call per split and shape: its arguments and its command line."""
    calls = []
    for split, (seed, start0) in SPLITS.items():
        for shape in p["shapes"]:
            s = SHAPES.index(shape)
            n = p["episodes"][split]
            over = [f"generate_push.start={s * SHAPE_STRIDE + start0}", *p["sim"]]
            cmd = (f"contactkit sim push --out {raw} --episodes {n} --shape {shape} --primitive all --seed {seed}"
                   + (f" --workers {p['workers']}" if p.get("workers") is not None else "") + " " + " ".join(over))
            calls.append({"split": split, "shape": shape, "seed": seed, "episodes": n, "overrides": over,
                          "ids": episode_ids(split, s, n), "command": cmd})
    return calls


def pipeline_overrides(p: dict, raw: Path, out: Path) -> list[str]:
    ids = {split: [i for shape in p["shapes"] for i in episode_ids(split, SHAPES.index(shape), p["episodes"][split])]
           for split in ("val", "test")}
    return [f"raw={raw}", f"out={out}", *([f"workers={p['workers']}"] if p.get("workers") is not None else []),
            "samples.split.holdout_by=episode_id", "samples.split.fractions={train:1.0,val:0.0,test:0.0}",
            f"+samples.split.holdout.val=[{','.join(ids['val'])}]",
            f"+samples.split.holdout.test=[{','.join(ids['test'])}]", *p["pipeline"]]


def run_name(env: str, seed: int) -> str:
    return f"{env}_seed{seed}"


def fit_overrides(p: dict, data: Path, env: str, seed: int) -> list[str]:
    budget = [] if p["train_minutes"] is None else [f"trainer.max_time={hms(p['train_minutes'])}"]
    return ["model=deformable_rigid", "experiment=dr_cpu", f"data={data}", f"model.env={env}", f"seed={seed}",
            "eval_after_fit=false", "logger=csv", "trainer.enable_progress_bar=false", *budget, *p["fit"]]


def force_tracking_cfg(p: dict) -> dict:
    cells = {"cells": p["ft_cells"]} if p.get("ft_cells") else {}
    cfg = {"seed": FT_SEED, "push": {"shapes": ["rectangle"], **cells}}
    if p.get("ft_steps"):
        cfg["steps"] = p["ft_steps"]
    return cfg


def plan(p: dict, work: Path) -> list[str]:
    """The commands the preset runs, in order (``W`` the work folder)."""
    raw, out = work / "raw", work / "out"
    data = out / "datasets" / "deformable_rigid"
    lines = [c["command"] for c in generation_calls(p, raw)]
    lines.append("contactkit pipeline run deformable_rigid "
                 + " ".join(shlex.quote(o) for o in pipeline_overrides(p, raw, out)))
    for env in ENVS:
        for seed in p["seeds"]:
            run = work / "runs" / run_name(env, seed)
            lines.append("contactkit train fit " + " ".join(shlex.quote(o) for o in fit_overrides(p, data, env, seed))
                         + f" run_dir={run}")
    for env in ENVS:
        for seed in p["seeds"]:
            run = work / "runs" / run_name(env, seed)
            lines.append(f"contactkit train eval ckpt={run}/checkpoint.pt data={data} split=test")
    ft = force_tracking_cfg(p)
    lines.append("python scripts/deformable_rigid_force_tracking.py --checkpoint "
                 f"{work}/runs/{run_name('cqp', p['seeds'][0])}/checkpoint.pt --trials {p['trials']} --seed {FT_SEED}"
                 + (f" --steps {ft['steps']}" if "steps" in ft else "")
                 + (f" --cells {p['ft_cells']}" if p.get("ft_cells") else "") + f" --out {work}/force_tracking")
    return lines


# --------------------------------------------------------------------------- collecting the figures


def _block(metrics: dict, group: str | None) -> dict | None:
    return metrics if group is None else (metrics.get("groups") or {}).get(group)


def metric_value(metrics: dict, group: str | None, step, key: str):
    """One figure of a run's metrics.json: ``step`` 1..T or ``"mean"`` (the mean over steps 1-3)."""
    b = _block(metrics, group)
    if b is None:
        return None
    if step == "mean":
        row = next((v for k, v in b.items() if k.startswith("mean_steps_1_")), None)
    else:
        row = next((r for r in b.get("per_step", []) if r["step"] == step), None)
    return None if row is None else row.get(key)


def collect_rows(evals: dict[str, dict[int, dict]]) -> list[dict]:
    """Every (model, metric, group, step) figure: its value per seed, their mean and spread.

    ``evals``: env -> seed -> that run's test metrics.json. Rigid and the floors do not depend on the run (the
    same test windows, nothing learned): they are read from the first env=cqp run, as one value."""
    import numpy as np

    rows = []
    first = next(iter(evals.get("cqp", {}).values()), None) or next(iter(next(iter(evals.values())).values()))
    for model, keys in MODEL_KEYS.items():
        runs = evals.get(model, {}) if model in ENVS else {None: first}
        for metric, key in keys.items():
            for group in GROUPS:
                for step in STEPS:
                    vals = {("-" if s is None else str(s)): metric_value(m, group, step, key) for s, m in runs.items()}
                    got = [v for v in vals.values() if v is not None]
                    rows.append({"model": model, "metric": metric, "group": group or "all", "step": step,
                                 "seeds": vals, "mean": float(np.mean(got)) if got else None,
                                 "spread": SeedFigure.of(got).spread if len(got) > 1 else None,
                                 "worst": float(np.max(got)) if got else None})
    return rows


def find(rows: list[dict], model: str, metric: str, group: str = "all", step="mean") -> dict | None:
    return next((r for r in rows if r["model"] == model and r["metric"] == metric and r["group"] == group
                 and r["step"] == step), None)


def fmt(row: dict | None, nd: int = 2) -> str:
    """``mean ± spread`` over seeds (half their range, docs/results/PROTOCOL.md; a single value alone)."""
    if row is None or row["mean"] is None:
        return "—"
    return f"{row['mean']:.{nd}f}" + (f" ± {row['spread']:.{nd}f}" if row.get("spread") is not None else "")


DIGITS = {"tool_point": 2, "tool_force": 3, "position": 2, "rotation": 3, "table_force": 3, "table_net": 3}


def bars(rows: list[dict], ft: dict | None, mean_tool_force: float | None, seeds) -> list[str]:
    """The issue's Done-when accuracy and force-tracking bars against these figures (docs/results/PROTOCOL.md:
    a bar is met by the seed mean, with the worst seed's margin; "below X at every step" is an ordering, met
    when every seed beats X)."""
    out = []

    def met(ok):
        return "met" if ok else "**missed**"

    def per_seed(model, metric, group, step):
        r = find(rows, model, metric, group, step)
        return {} if r is None else {s: v for s, v in r["seeds"].items() if v is not None}

    # block motion below Rigid at every step, push and pivot, every seed
    for metric, unit in (("position", "mm"), ("rotation", "°")):
        worst = None  # (margin ours - rigid, seed, group, step, ours, rigid)
        missing = False
        for group in ("task=push", "task=pivot"):
            for step in (1, 2, 3, 4):
                rig = find(rows, "rigid", metric, group, step)
                ours = per_seed("cqp", metric, group, step)
                if rig is None or rig["mean"] is None or not ours:
                    missing = True
                    continue
                for s, v in ours.items():
                    d = v - rig["mean"]
                    if worst is None or d > worst[0]:
                        worst = (d, s, group, step, v, rig["mean"])
        if worst is None:
            out.append(f"- block {metric} below Rigid at every step, push and pivot: no figures")
            continue
        d, s, g, st, v, r = worst
        out.append(f"- block {metric} error below Rigid at every step, for push and for pivot: "
                   f"{met(d < 0 and not missing)}"
                   f" — closest (worst seed {s}, {g[5:]}, step {st}): ours {v:.3f} {unit} vs Rigid {r:.3f} {unit}"
                   f" ({'−' if d < 0 else '+'}{abs(d):.3f} {unit})"
                   + ("; a primitive or step has no test windows" if missing else ""))
    # CQP below MLP at every step: an ordering holds where CQP's worst seed beats MLP's best (PROTOCOL.md §3)
    orders, missing = {}, False
    for step in (1, 2, 3, 4):
        c, m = per_seed("cqp", "table_force", "all", step), per_seed("mlp", "table_force", "all", step)
        if not c or not m:
            missing = True
            continue
        orders[step] = (ordering(list(c.values()), list(m.values())), SeedFigure.of(c.values()),
                        SeedFigure.of(m.values()))
    if orders:
        detail = "; ".join(f"step {st}: CQP {a.text(3)} vs MLP {b.text(3)} N ({o})" for st, (o, a, b) in orders.items())
        out.append("- CQP table-force error below the MLP head's at every step, seed ranges apart: "
                   f"{met(all(o == 'holds' for o, _, _ in orders.values()) and not missing)} — {detail}")
    # tool contact point < 6 mm, tool force < max(0.2 N, 10 % of the mean test tool force)
    def seed_values(r):
        return [v for v in r["seeds"].values() if v is not None]

    tp = find(rows, "cqp", "tool_point")
    if tp and tp["mean"] is not None:
        st = bar_status(seed_values(tp), 6.0)
        out.append("- tool contact point error below 6 mm (mean over steps 1–3, seed mean): "
                   f"{met(st['met'])} — {fmt(tp)} mm, {st['text']} mm")
    tf = find(rows, "cqp", "tool_force")
    if tf and tf["mean"] is not None:
        tenth = None if mean_tool_force is None else 0.1 * mean_tool_force
        bar = 0.2 if tenth is None or tenth <= 0.2 else tenth
        which = ("0.2 N (the thesis's figure; 10 % of the test split's mean tool force, "
                 f"{'—' if tenth is None else f'{tenth:.3f} N'}, is smaller)" if bar == 0.2 else
                 f"10 % of the test split's mean tool force {mean_tool_force:.3f} N, i.e. {bar:.3f} N "
                 "(larger than 0.2 N)")
        st = bar_status(seed_values(tf), bar, digits=3)
        out.append(f"- tool force error below {which}, seed mean: {met(st['met'])} — {fmt(tf, 3)} N, "
                   f"{st['text']} N")
    # the rest, against the thesis's figures
    for metric, bar, unit, text in (("position", 1.0, "mm", "sub-mm"), ("rotation", 0.5, "°", "< 0.5°"),
                                    ("table_force", 0.08, "N", "< 0.08 N")):
        r = find(rows, "cqp", metric)
        if r and r["worst"] is not None:
            out.append(f"- against the thesis's {text} ({METRICS[metric][0]}, mean over steps 1–3): "
                       f"{'within' if r['worst'] < bar else '**above**'} — worst seed {r['worst']:.3f} {unit} "
                       f"({fmt(r, 3)})")
    if ft is not None:
        g, f = ft["mean_error_N"]["greedy"], ft["mean_error_N"]["fixed"]
        if g is not None and f is not None:
            out.append(f"- force tracking: the greedy controller's mean |‖F_env‖ − ν| below fixed d's over "
                       f"{ft['trials']} trials each: {met(g < f)} — greedy {g:.3f} N vs fixed {f:.3f} N "
                       f"(greedy lower in {ft['trials_greedy_lower']} of {ft['trials']} trials)")
    return out


def force_tracking_summary(res: dict) -> dict:
    """Mean over trials of each trial's mean |‖F_env‖ − ν| over its steps 1.. (step 0, after the press, is the
    same for both controllers), and how many trials the greedy controller tracked better."""
    import numpy as np

    per_trial = {}
    for c, rows in res["error_N"].items():
        per_trial[c] = [(float(np.mean(v)) if (v := [x for x in r[1:] if x is not None]) else None) for r in rows]
    mean = {c: (float(np.mean(v)) if (v := [x for x in t if x is not None]) else None) for c, t in per_trial.items()}
    lower = sum(1 for a, b in zip(per_trial["greedy"], per_trial["fixed"]) if a is not None and b is not None and a < b)
    return {"trials": res["trials"], "steps": res["steps"], "mean_error_N": mean, "per_trial_mean_error_N": per_trial,
            "trials_greedy_lower": lower, "per_step": res["per_step"]}


# --------------------------------------------------------------------------- plots


def plot_horizon(rows: list[dict], path: Path) -> Path:
    """Figs. 5.4 and 5.5 by horizon step: each error's mean over seeds, bars from the lowest to the highest seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("tool_point", ("cqp", "mlp"), 6.0), ("tool_force", ("cqp", "mlp"), 0.2),
              ("position", ("cqp", "mlp", "rigid"), 1.0), ("rotation", ("cqp", "mlp", "rigid"), 0.5),
              ("table_force", ("cqp", "mlp", "floor_centroid", "floor_cop"), 0.08),
              ("table_net", ("cqp", "mlp", "floor_centroid", "floor_cop"), None)]
    fig, axes = plt.subplots(2, 3, figsize=(12, 6.4))
    for ax, (metric, models, thesis) in zip(axes.ravel(), panels):
        for k, model in enumerate(models):
            xs, ys, lo, hi = [], [], [], []
            for step in (1, 2, 3, 4):
                r = find(rows, model, metric, "all", step)
                vals = [] if r is None else [v for v in r["seeds"].values() if v is not None]
                if vals:
                    xs.append(step + 0.06 * (k - (len(models) - 1) / 2))
                    ys.append(r["mean"])
                    lo.append(r["mean"] - min(vals))
                    hi.append(max(vals) - r["mean"])
            if xs:
                ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=MODEL_LABELS[model])
        if thesis is not None:
            ax.axhline(thesis, color="grey", ls="--", lw=1, label="thesis bar (mean of 3 steps)")
        ax.set_title(METRICS[metric][0], fontsize=9)
        ax.set_xlabel("horizon step")
        ax.set_xticks([1, 2, 3, 4])
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=6)
    return save_figure(fig, path)


def plot_groups(rows: list[dict], path: Path) -> Path:
    """Fig. 5.5 per shape and primitive: the mean over steps 1-3, ours against Rigid and CQP against MLP."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = [g for g in GROUPS if g is not None]
    panels = [("position", ("cqp", "rigid")), ("rotation", ("cqp", "rigid")), ("table_force", ("cqp", "mlp")),
              ("tool_point", ("cqp", "mlp")), ("tool_force", ("cqp", "mlp"))]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.8 * len(panels), 3.4))
    x = np.arange(len(groups))
    for ax, (metric, models) in zip(axes, panels):
        w = 0.8 / len(models)
        for k, model in enumerate(models):
            ys, lo, hi = [], [], []
            for g in groups:
                r = find(rows, model, metric, g)
                vals = [] if r is None else [v for v in r["seeds"].values() if v is not None]
                ys.append(r["mean"] if vals else np.nan)
                lo.append(r["mean"] - min(vals) if vals else 0.0)
                hi.append(max(vals) - r["mean"] if vals else 0.0)
            ax.bar(x + (k - (len(models) - 1) / 2) * w, ys, w, yerr=[lo, hi], capsize=2, label=MODEL_LABELS[model])
        ax.set_xticks(x, [g.split("=")[1] for g in groups], rotation=30, fontsize=7)
        ax.set_title(METRICS[metric][0] + ", steps 1–3", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=6)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- the run


def main(argv=None) -> int:
    ap = page_parser(__doc__, PAGE, PRESETS, until=True)
    args = ap.parse_args(argv)
    settled = settle_page(args, ap, PAGE, PRESETS, plan)
    if settled is None:
        return 0
    p, work = settled
    raw, out = work / "raw", work / "out"
    data = out / "datasets" / "deformable_rigid"
    done = StageSeconds(work)
    record = done.record

    # 1. generation: one job per split and shape; committed episodes are skipped (the job resumes)
    from contactkit.sim.fem_push import generate_pushes

    t0, simulated = time.perf_counter(), 0
    for c in generation_calls(p, raw):
        print(f"[results] {c['command']}", flush=True)
        rep = generate_pushes(raw, episodes=c["episodes"], shape=c["shape"], primitive="all", seed=c["seed"],
                              workers=p.get("workers"), overrides=c["overrides"])
        simulated += sum(s.succeeded for s in rep.stages)
    if simulated:  # a resumed run adds its seconds; one that simulated nothing keeps those of the runs that did
        record("generate", done.get("generate", 0.0) + time.perf_counter() - t0)
    if args.until == "generate":
        return 0

    # 2. the pipeline, the split given by episode id
    if not done.run_job("deformable_rigid", pipeline_overrides(p, raw, out)):
        print("pipeline failed", file=sys.stderr)
        return 1
    if args.until == "pipeline":
        return 0

    # 3. training, two at a time (one thread each); a run holding checkpoint.pt is kept
    runs = [(env, seed, work / "runs" / run_name(env, seed)) for env in ENVS for seed in p["seeds"]]
    todo = [r for r in runs if not (r[2] / "checkpoint.pt").is_file()]
    train_runs([(run, fit_overrides(p, data, env, seed)) for env, seed, run in todo], bool(p.get("in_process")))
    if args.until == "train":
        return 0

    # 4. one test evaluation per run (kept when newer than its checkpoint)
    from contactkit.checkpoint import load_checkpoint
    from contactkit.train.fit import evaluate

    evals: dict[str, dict[int, dict]] = {env: {} for env in ENVS}
    fits: dict[str, dict] = {}
    for env, seed, run in runs:
        ckpt, metrics_file = run / "checkpoint.pt", run / "eval" / "metrics.json"
        if not metrics_file.is_file() or metrics_file.stat().st_mtime < ckpt.stat().st_mtime:
            t0 = time.perf_counter()
            evaluate(ckpt, data, split="test")
            record(f"eval_{run.name}", time.perf_counter() - t0)
        evals[env][seed] = json.loads(metrics_file.read_text())
        train = load_checkpoint(ckpt).get("train") or {}
        fits[run.name] = {"seconds": train.get("seconds"), "epochs": train.get("epochs"),
                          "steps": train.get("steps"), "best_val": train.get("best_val")}

    # 5. force tracking on the env=cqp run of the first seed
    from contactkit.train.force_tracking import run_force_tracking

    ft_dir = work / "force_tracking"
    ft_cfg = force_tracking_cfg(p)
    ft_file = ft_dir / "force_tracking.json"
    ckpt0 = work / "runs" / run_name("cqp", p["seeds"][0]) / "checkpoint.pt"
    res = json.loads(ft_file.read_text()) if ft_file.is_file() else None
    from contactkit.train.force_tracking import ForceTrackingConfig

    want = ForceTrackingConfig.from_mapping(ft_cfg)
    if (res is None or res.get("trials") != p["trials"] or res.get("steps") != want.steps
            or res.get("config", {}).get("seed") != FT_SEED or ft_file.stat().st_mtime < ckpt0.stat().st_mtime):
        import torch

        torch.set_num_threads(1)
        t0 = time.perf_counter()
        res = run_force_tracking(ckpt0, trials=p["trials"], out=ft_dir, cfg=ft_cfg)
        record("force_tracking", time.perf_counter() - t0)
    ft = force_tracking_summary(res)

    # 6. figures, JSON and the page
    doc = Path(args.doc)
    figs = doc.with_suffix("")
    figs.mkdir(parents=True, exist_ok=True)
    rows = collect_rows(evals)
    plot_horizon(rows, figs / "horizon.png")
    plot_groups(rows, figs / "groups.png")
    shutil.copyfile(ft_dir / "force_tracking.png", figs / "force_tracking.png")
    sizes = data_sizes(p, raw, data)
    result = {"preset": args.preset, "git": _git_rev(), "seeds": list(p["seeds"]), "rows": rows, "fits": fits,
              "force_tracking": ft, "sizes": sizes, "stage_seconds": done,
              "mean_test_tool_force_N": sizes.get("mean_test_tool_force_N")}
    (figs / "results.json").write_text(json.dumps(result, indent=1, ensure_ascii=False) + "\n")
    write_doc(doc, args, p, work, rows, ft, sizes, done, fits, figs)
    print(f"wrote {doc}")
    return 0


def data_sizes(p: dict, raw: Path, data: Path) -> dict:
    """Episodes planned, written (the rest quarantined) and in the shards, windows per split; push/pivot counts;
    Drake's seconds summed over the written episodes; the test windows' mean tool force."""
    import numpy as np
    import yaml

    manifest = json.loads((data / "manifest.json").read_text())
    out: dict = {"splits": {}, "drake_seconds": 0.0}
    for split in SPLITS:
        ids = [i for shape in p["shapes"] for i in episode_ids(split, SHAPES.index(shape), p["episodes"][split])]
        tasks = {"push": 0, "pivot": 0}
        for i in ids:
            f = raw / i / "episode.yaml"
            if f.is_file():
                meta = yaml.safe_load(f.read_text())
                tasks[meta["task"]] = tasks.get(meta["task"], 0) + 1
                out["drake_seconds"] += float((meta.get("simulator") or {}).get("wall_s") or 0.0)
        m = manifest["splits"].get(split, {})
        out["splits"][split] = {"planned": len(ids), "written": sum(tasks.values()), **tasks,
                                "episodes": m.get("episodes", 0), "windows": m.get("samples", 0)}
    from contactkit.datasets.loader import ShardDataset

    forces = [np.linalg.norm(s["tool_force"][1:4], axis=-1).mean() for s in ShardDataset(data, "test", shuffle=False)]
    out["mean_test_tool_force_N"] = float(np.mean(forces)) if forces else None
    out["samples"] = {k: manifest["provenance"]["config"]["samples"].get(k)
                      for k in ("horizon", "n_points", "max_vertices", "window_stride", "min_points")}
    return out


def _cell(rows, model, metric, group, step):
    r = find(rows, model, metric, group, step)
    return fmt(r, DIGITS[metric])


def deviation(p: dict, preset: str) -> str:
    """What a preset other than cpu changes against issue 29's CPU preset, for the row labels ("" for cpu)."""
    if preset == "cpu":
        return ""
    n = p["episodes"]["train"] * len(p["shapes"])
    budget = "1-epoch fits" if p["train_minutes"] is None else f"{p['train_minutes']:g}-min fits"
    return f"{preset} preset: {n} train episodes, {budget}, {len(p['seeds'])} seeds"


def _g(x) -> str:
    return "—" if x is None else f"{x:.4g}"


def _minutes(s) -> str:
    """A duration: seconds under two minutes, else minutes."""
    if s is None:
        return "—"
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def write_doc(doc: Path, args, p: dict, work: Path, rows, ft, sizes, done, fits, figs: Path) -> None:
    import torch

    rel = figs.name
    dev = deviation(p, args.preset)
    tag = "" if not dev else f" [{args.preset} preset: {p['episodes']['train'] * len(p['shapes'])} train episodes]"
    seeds = ", ".join(map(str, p["seeds"]))
    cmd = "--quick" if args.quick else f"--preset {args.preset}"
    machine = (f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}, "
               "no GPU (trainer=cpu)")
    lines = ["# Deformable tool on a rigid block (thesis ch. V) — CPU results", "",
             f"Reproduce: `python scripts/results_deformable_rigid.py {cmd}` (git revision `{_git_rev()}`; {machine}).",
             "Every figure is a mean ± spread (half the range) over the training seeds "
             f"({seeds}) of one evaluation on the test split, under docs/results/PROTOCOL.md: a bar is met by "
             "the seed mean, and the worst seed's margin is given beside it." +
             (f" **Not the issue's CPU preset**: {dev}." if dev else ""), "",
             "## Bars of the issue", "", *bars(rows, ft, sizes.get("mean_test_tool_force_N"), p["seeds"]), ""]
    # data
    lines += ["## Data", "",
              "Episodes of `contactkit sim push` (Drake, docs/deformable-rigid.md), one call per split and shape "
              "(shape s: rectangle 0, triangle 1, pentagon 2; `--primitive all`: even indices push, odd ones pivot), "
              "through `contactkit pipeline run deformable_rigid` with the split given by episode id. "
              "The test split's generation seed 530 was never used for any choice: nothing (training length, "
              "settings, presets) was picked on it; the training length of each run is its best `val/loss` epoch.", "",
              "| split | seed | first index (shape s) | planned | written (push / pivot) | in the shards | windows |",
              "|---|---|---|---|---|---|---|"]
    for split, (seed, start) in SPLITS.items():
        z = sizes["splits"][split]
        lines.append(f"| {split} | {seed} | s·{SHAPE_STRIDE} + {start} | {z['planned']} ({', '.join(p['shapes'])}) "
                     f"| {z['written']} ({z['push']} / {z['pivot']}) | {z['episodes']} | {z['windows']} |")
    smp = sizes["samples"]
    lines += ["", f"Windows of T + 1 = {smp['horizon'] + 1} in-contact steps every {smp['window_stride']} step(s), "
              f"tool clouds of {smp['n_points']} points, |V| padded to {smp['max_vertices']}. Planned minus written "
              "episodes were quarantined by the simulator (`W/raw/errors.jsonl`: toppled, diverged or no contact). "
              + ("" if sizes.get("mean_test_tool_force_N") is None else
                 f"Mean ‖f_tool‖ over the test windows' steps 1–3: {sizes['mean_test_tool_force_N']:.3f} N."), ""]
    # per step
    lines += ["## Errors by horizon step (Figs. 5.4, 5.5)", "",
              "All test windows. Ours = env=cqp (the method); the MLP head run (env=mlp) is trained the same "
              f"way.{tag}",
              "", "| error | model | step 1 | step 2 | step 3 | step 4 | mean 1–3 | thesis (mean 1–3) |",
              "|---|---|---|---|---|---|---|---|"]
    for metric, models in (("tool_point", ("cqp", "mlp")), ("tool_force", ("cqp", "mlp")),
                           ("position", ("cqp", "mlp", "rigid")), ("rotation", ("cqp", "mlp", "rigid")),
                           ("table_force", ("cqp", "mlp", "floor_centroid", "floor_cop")),
                           ("table_net", ("cqp", "mlp", "floor_centroid", "floor_cop"))):
        for model in models:
            th = THESIS[metric] if model == "cqp" else "figure only"
            lab = MODEL_LABELS[model] + (tag if model in ENVS else "")
            lines.append(f"| {METRICS[metric][0]} | {lab} | "
                         + " | ".join(_cell(rows, model, metric, "all", st) for st in STEPS) + f" | {th} |")
    lines += ["", f"![errors by horizon step]({rel}/horizon.png)", ""]
    # per group
    groups = [g for g in GROUPS if g is not None]
    lines += ["## Per shape and primitive (Fig. 5.5, mean over steps 1–3)", "",
              "| error | model | " + " | ".join(g.split("=")[1] for g in groups) + " |",
              "|---|---|" + "---|" * len(groups)]
    for metric, models in (("position", ("cqp", "rigid")), ("rotation", ("cqp", "rigid")),
                           ("table_force", ("cqp", "mlp", "floor_centroid")), ("tool_point", ("cqp",)),
                           ("tool_force", ("cqp",))):
        for model in models:
            lines.append(f"| {METRICS[metric][0]} | {MODEL_LABELS[model]}{tag if model in ENVS else ''} | "
                         + " | ".join(_cell(rows, model, metric, g, "mean") for g in groups) + " |")
    lines += ["", f"![per shape and primitive]({rel}/groups.png)", ""]
    # table forces
    lines += ["## Table forces: CQP, MLP head and the floor", "",
              "Per-vertex error: the mean ‖Δf‖ over the union of the true and the predicted active vertices; net: "
              "‖Σf − Σf*‖. The CQP (Eq. 5.7, ρ = 1e-3) runs on the predicted pose, tool point and force; the MLP "
              "head predicts a force per candidate vertex. The floor is the same QP on Drake's own pose, tool force "
              "and active vertices, nothing learned: what the quasi-static assumption costs on these (not quite "
              "quasi-static) data, with p_tool the contact-mesh centroid (what the model learns, as the thesis) or "
              "the centre of pressure (which carries Drake's moment about the centroid). The learned tool head "
              "predicts the centroid only, so the centroid-versus-centre-of-pressure comparison is made on the "
              "truth.", "", "| model | step 1 | step 2 | step 3 | step 4 | mean 1–3 |", "|---|---|---|---|---|---|"]
    for metric in ("table_force", "table_net"):
        for model in ("cqp", "mlp", "floor_centroid", "floor_cop"):
            lines.append(f"| {METRICS[metric][0]}, {MODEL_LABELS[model]}{tag if model in ENVS else ''} | "
                         + " | ".join(_cell(rows, model, metric, "all", st) for st in STEPS) + " |")
    lines.append("")
    # force tracking
    g, f = ft["mean_error_N"]["greedy"], ft["mean_error_N"]["fixed"]
    steps_note = "" if args.preset == "cpu" else f" ({args.preset} preset: {ft['steps']} steps per trial, not 15)"
    lines += ["## Force tracking (5.5.3, Fig. 5.8)", "",
              f"{ft['trials']} pivots of a rectangle (trial i: episode i of generation seed {FT_SEED}, no action noise) "
              f"under each controller, {ft['steps']} arc steps each{steps_note}, with the env=cqp seed-{p['seeds'][0]} "
              "checkpoint: the greedy controller picks the arc distance d whose predicted net table force (model + "
              "CQP) is closest to ν = m g + 1.5 N; the baseline keeps d at its initial value. The thesis ran five "
              "trials on a real robot; this is Drake in closed loop.", "",
              r"| controller | mean \|‖F_env‖ − ν\| over steps 1.. (N) | trials better than the other |", "|---|---|---|",
              f"| greedy | {'—' if g is None else f'{g:.3f}'} | {ft['trials_greedy_lower']} of {ft['trials']} |",
              f"| fixed d | {'—' if f is None else f'{f:.3f}'} | {ft['trials'] - ft['trials_greedy_lower']} of "
              f"{ft['trials']} (or tied) |", "", f"![force tracking]({rel}/force_tracking.png)", ""]
    # times
    gen = done.get("generate")
    lines += ["## Times", "",
              "| stage | time |", "|---|---|",
              f"| generate ({p.get('workers')} workers) | "
              + (_minutes(gen) if gen is not None else "not timed here (the episodes were made by an earlier command)")
              + f" (Drake's own time summed over the episodes: {_minutes(sizes['drake_seconds'])}) |"]
    for st, sec in (done.get("pipeline_stages") or {}).items():
        lines.append(f"| pipeline: {st} | {_minutes(sec)} |")
    for name, fi in fits.items():
        lines.append(f"| fit {name} ({fi['epochs']} epochs, best val/loss "
                     f"{_g(fi['best_val'])}) "
                     f"| {_minutes(fi['seconds'])} |")
    for name, sec in done.items():
        if name.startswith("eval_"):
            lines.append(f"| test evaluation {name[5:]} | {_minutes(sec)} |")
    if "force_tracking" in done:
        lines.append(f"| force tracking ({ft['trials']} trials × 2 controllers) | {_minutes(done['force_tracking'])} |")
    lines += ["", "Seconds are those of the run that did the stage (kept in `W/stage_seconds.json`), not of a "
              "resumed run that skipped it.", ""]
    # commands
    budget = "one epoch" if p["train_minutes"] is None else f"`trainer.max_time` {hms(p['train_minutes'])}"
    lines += ["## Commands", "",
              f"What `--preset {args.preset}` runs (`W` the work folder; training {budget}, two fits at a time, one "
              "thread each; the val and test id lists are the planned ids of those splits):", "", "```"]
    for c in plan(p, work):
        c = c.replace(str(work), "W")
        if "holdout.val=" in c:  # the id lists, summarised
            c = " ".join(_summarise(tok) for tok in shlex.split(c))
        lines.append(c)
    lines += ["```", "", "`[a,…,b]` stands for every planned id of the split, shape by shape (the generation calls "
              "above list the ranges); the manifest of `W/out/datasets/deformable_rigid` records them all.", "",
              "## Reading these numbers", "", HAND_START, HAND_END]
    doc.parent.mkdir(parents=True, exist_ok=True)
    write_page(doc.stem, "\n".join(lines) + "\n", doc.parent, template_for(doc, PAGE))


def _summarise(tok: str) -> str:
    """An id-list override shortened for the page: its first and last ids and their count."""
    if "holdout." in tok and tok.endswith("]"):
        key, _, val = tok.partition("=")
        ids = val.strip("[]").split(",")
        return f"'{key}=[{ids[0]},…,{ids[-1]}]'" if len(ids) > 2 else shlex.quote(tok)
    return shlex.quote(tok)


if __name__ == "__main__":
    sys.exit(main())
