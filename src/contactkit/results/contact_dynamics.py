"""Reproduce docs/results/contact_dynamics.md (thesis ch. III on a CPU) under docs/results/PROTOCOL.md.

    python scripts/results_contact_dynamics.py --preset cpu          # the documented run (under 3 hours here)
    python scripts/results_contact_dynamics.py --preset cpu --plan   # print the commands, run nothing
    python scripts/results_contact_dynamics.py --quick --out DIR     # a minute: tiny data and models (a test)

Steps (each timed, each resumable; ``--until generate|pipeline|train`` stops after one):

1. **Generate** into ``W/raw`` with ``contactkit sim spatula`` (:data:`GENERATIONS`):
   - ``main``: seed 0, the data every earlier run and exploration used (the eight tools of the default
     cycle). Its episodes are hashed by id to train / val / **dev** (0.8 / 0.1 / 0.1, split seed 0): the
     split the earlier pages called ``test`` is ``dev`` now, where exploration may go on. Its ``spatula_d``
     episodes are ``dev_unseen``.
   - ``fresh``: seed 3200, never used before, generated once for the test splits: every tool of the default
     cycle and the outside tool ``spatula_i`` (docs/sim-spatula.md). Its training-tool episodes are ``test``,
     its ``spatula_d`` ones ``test_unseen``, its ``spatula_i`` ones ``test_outside``. Nothing is chosen on them.
2. **Pipeline**: ``contactkit pipeline run contact_dynamics`` twice, the split given by episode id
   (``samples.split.holdout_by=episode_id``, explicit id lists, every other episode hashed):
   - ``span`` (``W/out``, on ``W/raw``): ours, trained on the seven spanning tools (a–c, e–h).
   - ``thesis`` (``W/thesis/out``, on ``W/thesis/raw``: hard links of the main a–c episodes and the fresh
     a–d and i ones): the thesis's setting, trained on its three tools (a–c) alone.
3. **Train** each row of :data:`ROWS` (``experiment=cd_cpu`` plus the row's overrides), its seeds in child
   processes two at a time, one thread each, for ``epochs`` epochs within ``train_minutes``; the kept weights
   are the best ``val/loss`` epoch's (the training length is chosen on val).
4. **Evaluate** each run once per split it is scored on (:data:`ROWS`): the ablation ladder on dev only (it is
   a choice), every other row on dev and the test splits; the rigid baseline on each. Per horizon step:
   balanced contact accuracy, line error, force and torque error.
5. **Closed loop** (3.4.5): MPPI servoing on goals of seed 32 (none of the data's, not the earlier pages'
   seed 0) for every seed of ours, A.1 and ours in the thesis setting, and the rigid baseline, on a training
   tool, the unseen tool and the outside tool.
6. **Write** the page through ``pages.write_page`` (its hand-written reading kept), ``results.json`` and the
   PNGs in the page's figure folder.

``--quick`` is the ``quick`` preset (a few 8-step episodes, narrow networks fitted for one epoch in this
process, one short closed-loop goal) in a temporary work folder; its figures mean nothing. ``--out DIR``
writes the page (``DIR/contact_dynamics.md``, ``DIR/figures/contact_dynamics.json``, ``DIR/contact_dynamics/``)
instead of ``--doc``.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

from .pages import HAND_END, HAND_START, template_for, write_page
from .plans import hms
from .protocol import SeedFigure, bar_status, ordering
from .runs import ROOT, StageSeconds, page_parser, save_figure, settle_page, train_runs
from .runs import git_rev as _git_rev

PAGE = "contact_dynamics"
#: name -> (generation seed, tools of its cycle or None for the default eight); counts are the preset's.
GENERATIONS = {"main": (0, None), "fresh": (3200, "fresh")}
CLOSED_LOOP_SEED = 32
SETTINGS = ("span", "thesis")
SPLITS = ("dev", "dev_unseen", "test", "test_unseen", "test_outside")
TEST_SPLITS = ("test", "test_unseen", "test_outside")
STEP_KEYS = ("balanced_accuracy", "line_error_mm", "force_error_N", "torque_error_Nm")

#: Override groups on top of experiment=cd_cpu. A1: the thesis's Full Model as appendix A.1 writes it (keeping
#: cd_cpu's CPU widths, lr and schedule): none of our additions, the thesis's loss weights. Then our additions,
#: one at a time (the ladder from A.1 to ours; cd_cpu itself is A1 + NORM + TABLE + KEYPOINTS + CLEARANCE).
GROUPS = {
    "A1": ["model.resample_points=false", "model.normalize_points=false", "model.alpha=100.0", "model.rho=0.1",
           "model.table_height=false", "model.table_state=false", "model.tool_keypoints=0",
           "model.keypoints_from=lowest", "model.keypoint_encoder=shared", "model.clearance_weight=0.0",
           "model.clearance_label_weight=0.0"],
    "NORM": ["model.resample_points=true", "model.normalize_points=true", "model.alpha=10.0", "model.rho=1.0"],
    "TABLE": ["model.table_height=true", "model.table_state=true"],
    "KEYPOINTS": ["model.tool_keypoints=8", "model.keypoints_from=learned", "model.keypoint_encoder=own",
                  "model.clearance_weight=1.0"],
    "NO_OFFSET": ["model.variant=no_offset"],
    "VISION_ONLY": ["model.variant=vision_only"],
}

#: name -> (setting, override groups, role). Roles: "main" rows train every seed and are scored on dev and
#: the test splits; "ladder" rows train the first seed and are scored on dev only (they are choices).
ROWS = {
    "ours": ("span", (), "main"),
    "a1": ("span", ("A1",), "main"),
    "ours_no_offset": ("span", ("NO_OFFSET",), "main"),
    "ours_vision_only": ("span", ("VISION_ONLY",), "main"),
    "ours_thesis_tools": ("thesis", (), "main"),
    "a1_norm": ("span", ("A1", "NORM"), "ladder"),
    "a1_norm_table": ("span", ("A1", "NORM", "TABLE"), "ladder"),
    "a1_norm_table_keypoints": ("span", ("A1", "NORM", "TABLE", "KEYPOINTS"), "ladder"),
}


def row_overrides(row: str) -> list[str]:
    return [o for g in ROWS[row][1] for o in GROUPS[g]]


LABELS = {
    "ours": "ours (A.1 + table plane + keypoints + clearance labels + normalised errors)",
    "a1": "A.1 Full Model as written",
    "ours_no_offset": "ours, No Offset (3.4.3)",
    "ours_vision_only": "ours, Vision Only (3.4.3)",
    "ours_thesis_tools": "ours, trained on the thesis's three tools (a–c)",
    "a1_norm": "A.1 + normalised errors (resampled, standardised clouds; α = 10, ρ = 1)",
    "a1_norm_table": "… + table plane (height channel, plane in the state)",
    "a1_norm_table_keypoints": "… + learned keypoints (own PointNet) with the clearance hinge",
    "rigid": "rigid baseline",
    "rigid_thesis_tools": "rigid baseline (thesis-setting data)",
}
LADDER = ("a1", "a1_norm", "a1_norm_table", "a1_norm_table_keypoints", "ours")
CLOSED_LOOP_ROWS = ("ours", "a1", "ours_thesis_tools")
#: The thesis's figures (3.4.4, Fig. 3.3 and 3.6): its bars; it gives no per-step table.
THESIS = {"balanced_accuracy": "≥ 0.95", "line_error_mm": "< 5 mm", "closed_loop": "above rigid"}

_TINY_MODEL = ["model.pointnet_widths=[8,16]", "model.latent=16", "model.wrench_embed=8", "model.action_embed=8",
               "model.dynamics_hidden=[16]", "model.offset_hidden=[16]", "model.contact_hidden=[8]",
               "model.line_hidden=[16]", "model.wrench_head_hidden=[16]", "batch_size=8"]

PRESETS = {
    # issue 32's documented run: the main data of the earlier pages (480 episodes) and 117 fresh ones (13 per
    # tool); 18 fits (4 main rows x 3 seeds in ours' setting, 3 seeds of ours in the thesis's, 3 ladder rows x 1
    # seed), two at a time: 9 rounds of at most 14 min, so that the whole run stays under 3 hours here. 30
    # epochs is an estimate from one profiled training step (about 0.1 s a batch of 32 since the PointNet's
    # pool is fused), not a measured fit; the time limit stops a slower fit, keeping its best val epoch.
    "cpu": {"episodes": {"main": 480, "fresh": 117}, "steps": 40, "window_stride": 2, "epochs": 30,
            "train_minutes": 14.0, "n_points": 256, "store_points": 512, "seeds": (0, 1, 2),
            "fractions": {"train": 0.8, "val": 0.1, "dev": 0.1}, "model": [],
            "closed_loop": {"tools": ("spatula_a", "spatula_d", "spatula_i"), "kinds": ("straight", "tilted"),
                            "runs": 5, "max_steps": 20, "servo": {}}},
    # --quick: end to end in about a minute (a slow test runs it); the figures mean nothing.
    "quick": {"episodes": {"main": 16, "fresh": 9}, "steps": 8, "window_stride": 1, "epochs": 1,
              "train_minutes": None, "n_points": 64, "store_points": 64, "seeds": (0, 1),
              "fractions": {"train": 0.5, "val": 0.25, "dev": 0.25}, "model": _TINY_MODEL, "in_process": True,
              "closed_loop": {"tools": ("spatula_a",), "kinds": ("tilted",), "runs": 1, "max_steps": 2,
                              "servo": {"goal_steps": 2, "n_samples": 16, "horizon": 2}}},
}


# --------------------------------------------------------------------------- the layout


def generation_tools(name: str) -> list[str]:
    from contactkit.sim.spatula import OUTSIDE_TOOLS, TOOLS

    return list(TOOLS) if GENERATIONS[name][1] is None else [*TOOLS, *OUTSIDE_TOOLS]


def episodes_of(p: dict, name: str) -> list[tuple[str, str]]:
    """(episode id, tool) of each episode generation ``name`` writes (the generator's id and tool cycle)."""
    seed = GENERATIONS[name][0]
    tools = generation_tools(name)
    return [(f"spatula_s{seed}_{i:05d}", tools[i % len(tools)]) for i in range(p["episodes"][name])]


def setting_tools(setting: str) -> list[str]:
    """The tools a setting trains on."""
    from contactkit.sim.spatula import THESIS_TOOLS, TRAINING_TOOLS

    return list(TRAINING_TOOLS if setting == "span" else THESIS_TOOLS)


def layout(p: dict, setting: str) -> dict:
    """The episodes a setting's data set holds and the ids its split config lists: ``{"episodes": [ids],
    "holdout": {split: [ids]}}`` (the main episodes of its training tools are hashed to train/val/dev)."""
    from contactkit.sim.spatula import HOLDOUT_TOOLS, OUTSIDE_TOOLS

    train = set(setting_tools(setting))
    held = {"dev_unseen": [], "test": [], "test_unseen": [], "test_outside": []}
    episodes = []
    for eid, tool in episodes_of(p, "main"):
        if tool in train:
            episodes.append(eid)
        elif tool in HOLDOUT_TOOLS and setting == "span":
            episodes.append(eid)
            held["dev_unseen"].append(eid)
    for eid, tool in episodes_of(p, "fresh"):
        split = ("test" if tool in train else "test_unseen" if tool in HOLDOUT_TOOLS
                 else "test_outside" if tool in OUTSIDE_TOOLS else None)
        if split is not None:  # the thesis setting leaves out the fresh episodes of e-h (neither seen nor asked)
            episodes.append(eid)
            held[split].append(eid)
    return {"episodes": episodes, "holdout": {k: v for k, v in held.items() if v}}


def setting_paths(work: Path, setting: str) -> tuple[Path, Path]:
    """(raw folder, pipeline out folder) of a setting: ``W/raw``, ``W/out`` (span; the page's checks read this
    pair) and ``W/thesis/raw``, ``W/thesis/out``."""
    base = work if setting == "span" else work / setting
    return base / "raw", base / "out"


def generation_command(p: dict, name: str, raw: Path) -> str:
    seed, _ = GENERATIONS[name]
    tools = "" if GENERATIONS[name][1] is None else f" --tools {','.join(generation_tools(name))}"
    return (f"contactkit sim spatula --out {raw} --episodes {p['episodes'][name]} --seed {seed} "
            f"--steps {p['steps']}{tools} --resume")


def pipeline_overrides(p: dict, setting: str, work: Path) -> list[str]:
    raw, out = setting_paths(work, setting)
    lay = layout(p, setting)
    # the job's fractions are {train, val, test}: test's goes to dev (the same hash cuts), test holds fresh ids
    fr = [f"samples.split.fractions.{k}={v}" for k, v in p["fractions"].items() if k != "dev"]
    fr += ["samples.split.fractions.test=0.0", f"+samples.split.fractions.dev={p['fractions']['dev']}"]
    held = [f"+samples.split.holdout.{k}=[{','.join(v)}]" for k, v in lay["holdout"].items() if k != "test_unseen"]
    # the job's default holdout is {test_unseen: [spatula_d]} (by tool): replaced by the fresh d episodes' ids
    unseen = lay["holdout"].get("test_unseen", [])
    return [f"raw={raw}", f"out={out}", f"samples.n_points={p['store_points']}",
            f"samples.window_stride={p['window_stride']}", "samples.split.holdout_by=episode_id",
            *fr, f"samples.split.holdout.test_unseen=[{','.join(unseen)}]", *held]


def run_name(row: str, seed: int) -> str:
    return f"{row}_seed{seed}"


def row_seeds(p: dict, row: str) -> tuple[int, ...]:
    return p["seeds"] if ROWS[row][2] == "main" else p["seeds"][:1]


def runs_of(p: dict, work: Path) -> list[tuple[str, int, Path]]:
    return [(row, seed, work / "runs" / run_name(row, seed)) for seed in p["seeds"] for row in ROWS
            if seed in row_seeds(p, row)]


def fit_overrides(p: dict, work: Path, row: str, seed: int) -> list[str]:
    setting, over = ROWS[row][0], row_overrides(row)
    data = setting_paths(work, setting)[1] / "datasets" / "contact_dynamics"
    budget = [] if p["train_minutes"] is None else [f"trainer.max_time={hms(p['train_minutes'])}"]
    return [f"data={data}", "experiment=cd_cpu", f"model.n_points={p['n_points']}",
            f"trainer.max_epochs={p['epochs']}", f"seed={seed}", "eval_after_fit=false", "logger=csv",
            "trainer.enable_progress_bar=false", *budget, *over, *p["model"]]


def scored_splits(row: str) -> tuple[str, ...]:
    return ("dev", "dev_unseen") if ROWS[row][2] == "ladder" else SPLITS


def plan(p: dict, work: Path) -> list[str]:
    """The commands the preset runs, in order (``W`` the work folder)."""
    lines = [generation_command(p, name, work / "raw") for name in GENERATIONS]
    lines.append(f"# W/thesis/raw: hard links of the {len(layout(p, 'thesis')['episodes'])} episodes the thesis "
                 "setting holds")
    for setting in SETTINGS:
        lines.append("contactkit pipeline run contact_dynamics "
                     + " ".join(shlex.quote(o) for o in pipeline_overrides(p, setting, work)))
    for row, seed, run in runs_of(p, work):
        lines.append("contactkit train fit " + " ".join(shlex.quote(o) for o in fit_overrides(p, work, row, seed))
                     + f" run_dir={run}")
    lines.append("# each run scored once per split of scored_splits(row), the rigid baseline per data set and split")
    cl = p["closed_loop"]
    runs = " ".join(str(run) for row, seed, run in runs_of(p, work) if row in CLOSED_LOOP_ROWS)
    lines.append(f"python scripts/contact_dynamics_closed_loop.py --data {setting_paths(work, 'span')[1]}"
                 f"/datasets/contact_dynamics --tools {' '.join(cl['tools'])} --kinds {' '.join(cl['kinds'])} "
                 f"--runs {cl['runs']} --max-steps {cl['max_steps']} --seed {CLOSED_LOOP_SEED} {runs} rigid")
    return lines


def link_thesis_raw(p: dict, work: Path) -> int:
    """Hard-link (copy across devices) the episodes of the thesis setting into ``W/thesis/raw``; returns how
    many were linked now (those present are kept)."""
    import shutil

    src, dst = work / "raw", setting_paths(work, "thesis")[0]
    n = 0
    for eid in layout(p, "thesis")["episodes"]:
        if (dst / eid).is_dir() or not (src / eid / "episode.yaml").is_file():
            continue
        tmp = dst / f".{eid}.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        for f in sorted((src / eid).rglob("*")):
            if f.is_symlink() or not (f.is_file() or f.is_dir()):
                continue
            target = tmp / f.relative_to(src / eid)
            if f.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(f, target)
            except OSError:
                shutil.copy2(f, target)
        tmp.rename(dst / eid)
        n += 1
    return n


# --------------------------------------------------------------------------- scoring


def rigid_metrics(data: Path, raw: Path, split: str) -> dict | None:
    """The rigid baseline on one split, each window with its episode's tool's geometry."""
    import numpy as np

    from contactkit.errors import ContactkitError
    from contactkit.sim.spatula import SpatulaScene, episode_tools
    from contactkit.train.contact_dynamics import metrics_from_predictions, predict_split
    from contactkit.train.servo_eval import rigid_baseline_for

    tools = episode_tools(raw)
    parts = []
    for tool in sorted(set(tools.values())):
        try:
            parts.append(predict_split(rigid_baseline_for(SpatulaScene(tool)), data, split,
                                       episodes={e for e, t in tools.items() if t == tool}))
        except ContactkitError:
            continue  # no windows of this tool in the split
    if not parts:
        return None
    return metrics_from_predictions({k: np.concatenate([pp[k] for pp in parts if k in pp]) for k in parts[0]})


def collect_rows(evals: dict) -> list[dict]:
    """``evals[row][split][seed]`` = metrics (``per_step``) → rows {row, split, step, key, values, mean, spread,
    min, max, n} over the seeds."""
    out = []
    for row, by_split in evals.items():
        for split, by_seed in by_split.items():
            steps = sorted({r["step"] for m in by_seed.values() for r in m["per_step"]})
            for step in steps:
                for key in STEP_KEYS:
                    vals = [next((r.get(key) for r in m["per_step"] if r["step"] == step), None)
                            for m in by_seed.values()]
                    try:
                        fig = SeedFigure.of(vals)
                    except ValueError:
                        continue
                    out.append({"row": row, "split": split, "step": step, "key": key, **fig.as_json()})
    return out


def find(rows: list[dict], row: str, split: str, step: int, key: str) -> dict | None:
    return next((r for r in rows if (r["row"], r["split"], r["step"], r["key"]) == (row, split, step, key)), None)


def _steps(rows: list[dict], split: str) -> list[int]:
    return sorted({r["step"] for r in rows if r["split"] == split})


def _fmt(r: dict | None, digits: int) -> str:
    return "—" if r is None else SeedFigure(tuple(r["values"])).text(digits)


def closed_loop_rows(table: list[dict]) -> list[dict]:
    """The closed loop's per-run table (``model`` = run name or ``rigid``) → {row, tool, trajectory, values
    (each seed's mean IoU), mean, spread, ...} over the seeds."""
    groups: dict[tuple, list[float]] = {}
    for r in table:
        row = r["model"] if r["model"] == "rigid" else r["model"].rsplit("_seed", 1)[0]
        groups.setdefault((row, r["tool"], r["trajectory"]), []).append(r["mean_iou"])
    return [{"row": row, "tool": tool, "trajectory": kind, **SeedFigure.of(v).as_json()}
            for (row, tool, kind), v in sorted(groups.items())]


def bars(rows: list[dict], closed: list[dict]) -> list[str]:
    """Issue 32's bars on the fresh test split: the thesis's bars for A.1 and ours, the line-error ordering
    ours > No Offset > rigid at every step, and the closed loop above rigid on the unseen tool."""
    out = []
    for row in ("a1", "ours"):
        steps = _steps([r for r in rows if r["row"] == row], "test")
        if not steps:
            out.append(f"- {LABELS[row]}: no test figures.")
            continue
        for key, bar, lower, text, digits in (("balanced_accuracy", 0.95, False, "balanced accuracy ≥ 0.95", 3),
                                               ("line_error_mm", 5.0, True, "line error < 5 mm", 2)):
            parts, met = [], True
            for step in steps:
                r = find(rows, row, "test", step, key)
                if r is None:
                    continue
                st = bar_status(r["values"], bar, lower_is_better=lower, digits=digits)
                met &= st["met"]
                parts.append(f"step {step} {_fmt(r, digits)}: {st['text']}")
            out.append(f"- {LABELS[row]}, {text} at every step (test): **{'met' if met else 'missed'}** — "
                       + "; ".join(parts))
    for a, b in (("ours", "ours_no_offset"), ("ours_no_offset", "rigid"), ("ours", "rigid")):
        words = []
        for step in _steps(rows, "test"):
            ra, rb = find(rows, a, "test", step, "line_error_mm"), find(rows, b, "test", step, "line_error_mm")
            if ra is not None and rb is not None:
                words.append(f"step {step} {ordering(ra['values'], rb['values'])} ({ra['mean']:.2f} vs {rb['mean']:.2f})")
        if words:
            ok = all(" holds " in f" {w} " for w in words)
            out.append(f"- line error, {a} below {b} at every step with the seed ranges apart (test): "
                       f"**{'holds' if ok else 'does not hold'}** — " + "; ".join(words))
    rig = {(r["tool"], r["trajectory"]): r for r in closed if r["row"] == "rigid"}
    from contactkit.sim.spatula import HOLDOUT_TOOLS

    for row in CLOSED_LOOP_ROWS:
        for r in closed:
            if r["row"] != row or r["tool"] not in HOLDOUT_TOOLS:
                continue
            base = rig.get((r["tool"], r["trajectory"]))
            if base is None:
                continue
            st = bar_status(r["values"], base["mean"], lower_is_better=False, digits=3)
            out.append(f"- closed loop above rigid on the unseen tool ({r['tool']}, {r['trajectory']} goals), "
                       f"{LABELS[row]}: IoU {_fmt(r, 3)} vs rigid {base['mean']:.3f}: **{st['text']}**")
    return out


def step_table(rows: list[dict], split: str, names) -> list[str]:
    steps = _steps(rows, split)
    if not steps:
        return [f"No `{split}` figures."]
    head = "| model | " + " | ".join(f"step {s}" for s in steps) + " |"
    lines = []
    for key, label, digits in (("balanced_accuracy", "balanced contact accuracy", 3),
                               ("line_error_mm", "line error (mm, W; in-contact windows)", 2),
                               ("force_error_N", "force error (N)", 2), ("torque_error_Nm", "torque error (N·m)", 3)):
        have = [n for n in names if any(find(rows, n, split, s, key) for s in steps)]
        if not have:
            continue
        lines += [f"**{label}**", "", head, "|---|" + "---|" * len(steps)]
        for n in have:
            lines.append(f"| {LABELS.get(n, n)} | " + " | ".join(_fmt(find(rows, n, split, s, key), digits)
                                                               for s in steps) + " |")
        lines.append("")
    return lines


def plot_open_loop(rows: list[dict], split: str, names, path: Path) -> Path:
    """Fig. 3.3-like: balanced accuracy and line error per step, one line per row (mean, bars = seed range)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.3))
    for ax, (key, title) in zip(axes, (("balanced_accuracy", "balanced contact accuracy"),
                                       ("line_error_mm", "line error (mm)"))):
        for n in names:
            pts = [(s, find(rows, n, split, s, key)) for s in _steps(rows, split)]
            pts = [(s, r) for s, r in pts if r is not None]
            if not pts:
                continue
            xs = [s for s, _ in pts]
            ys = [r["mean"] for _, r in pts]
            err = [[r["mean"] - r["min"] for _, r in pts], [r["max"] - r["mean"] for _, r in pts]]
            ax.errorbar(xs, ys, yerr=err, marker="o", ms=3, capsize=2, label=n)
        ax.axhline(0.95 if key == "balanced_accuracy" else 5.0, color="tab:red", lw=0.8, ls="--")
        ax.set_xlabel("horizon step")
        ax.set_title(title)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"split {split}: mean over seeds, bars = seed range; dashed = the thesis's bar", fontsize=9)
    return save_figure(fig, path)


def plot_closed_loop(closed: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tools = sorted({r["tool"] for r in closed})
    names = [n for n in (*CLOSED_LOOP_ROWS, "rigid") if any(r["row"] == n for r in closed)]
    kinds = sorted({r["trajectory"] for r in closed})
    fig, axes = plt.subplots(1, len(tools), figsize=(4.2 * len(tools), 3.2), squeeze=False)
    w = 0.8 / max(len(names), 1)
    for ax, tool in zip(axes[0], tools):
        for j, n in enumerate(names):
            for k, kind in enumerate(kinds):
                r = next((r for r in closed if (r["row"], r["tool"], r["trajectory"]) == (n, tool, kind)), None)
                if r is None:
                    continue
                x = k + (j - (len(names) - 1) / 2) * w
                ax.bar(x, r["mean"], w, color=f"C{j}", label=n if k == 0 else None)
                ax.plot([x] * r["n"], r["values"], "k.", ms=3)
        ax.set_xticks(range(len(kinds)), kinds)
        ax.set_title(tool)
        ax.set_ylim(0, 1)
    axes[0][0].set_ylabel("swept-area IoU")
    axes[0][-1].legend(fontsize=7)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- the run


def main(argv=None) -> int:
    ap = page_parser(__doc__, PAGE, PRESETS, until=True)
    args = ap.parse_args(argv)
    settled = settle_page(args, ap, PAGE, PRESETS, plan)
    if settled is None:
        return 0
    p, work = settled
    done = StageSeconds(work)
    record = done.record
    t_all = time.perf_counter()

    # 1. generation (an episode whose episode.yaml is written is kept; a half-written one is made again)
    from contactkit.sim.spatula import generate_spatula_episodes

    t0, made = time.perf_counter(), 0
    try:
        for name in GENERATIONS:
            todo = [eid for eid, _ in episodes_of(p, name) if not (work / "raw" / eid / "episode.yaml").is_file()]
            if todo:
                print(f"[results] {generation_command(p, name, work / 'raw')}", flush=True)
                made += len(todo)  # counted first: an interrupted call still records the seconds it spent
                generate_spatula_episodes(work / "raw", episodes=p["episodes"][name], seed=GENERATIONS[name][0],
                                          steps=p["steps"], tools=generation_tools(name),
                                          progress=not p.get("in_process"), skip_existing=True)
        made += link_thesis_raw(p, work)
    finally:
        if made:
            record("generate", done.get("generate", 0.0) + time.perf_counter() - t0)
    stray = sorted({d.name for d in (work / "raw").iterdir() if (d / "episode.yaml").is_file()}
                   - set(layout(p, "span")["episodes"]))
    if stray:  # they would be hashed into train/val/dev unnoticed
        print(f"{work / 'raw'}: {len(stray)} episode(s) the layout does not name ({', '.join(stray[:3])}"
              f"{', ...' if len(stray) > 3 else ''}); use a fresh --work", file=sys.stderr)
        return 1
    if args.until == "generate":
        return 0

    # 2. the two pipelines, the split given by episode id
    for setting in SETTINGS:
        sub = StageSeconds(work / "pipeline_seconds" / setting)
        if not sub.run_job("contact_dynamics", pipeline_overrides(p, setting, work)):
            print(f"pipeline of the {setting} setting failed", file=sys.stderr)
            return 1
        if "pipeline" in sub:
            record(f"pipeline_{setting}", sub["pipeline"])
    if args.until == "pipeline":
        return 0

    # 3. training, two at a time (one thread each); a run holding checkpoint.pt is kept
    runs = runs_of(p, work)
    todo = [(run, fit_overrides(p, work, row, seed)) for row, seed, run in runs if not (run / "checkpoint.pt").is_file()]
    t0 = time.perf_counter()
    try:
        train_runs(todo, bool(p.get("in_process")))
    finally:  # a failed or interrupted call still records its wall clock (fits done are kept)
        if todo:
            record("train", done.get("train", 0.0) + time.perf_counter() - t0)
    if args.until == "train":
        return 0

    # 4. scoring: each run once per split (kept when newer than its checkpoint), the rigid baseline per split
    import torch

    from contactkit.train.checkpoint import load_checkpoint, load_model
    from contactkit.train.contact_dynamics import metrics_from_predictions, predict_split

    torch.set_num_threads(2)
    manifests = {s: json.loads((setting_paths(work, s)[1] / "datasets" / "contact_dynamics" / "manifest.json")
                               .read_text()) for s in SETTINGS}

    def has(setting, split):
        return (manifests[setting]["splits"].get(split) or {}).get("samples", 0) > 0

    t0, scored = time.perf_counter(), False
    evals: dict = {}
    fits: dict = {}
    for row, seed, run in runs:
        setting = ROWS[row][0]
        data = setting_paths(work, setting)[1] / "datasets" / "contact_dynamics"
        ckpt = run / "checkpoint.pt"
        model = None
        for split in scored_splits(row):
            if not has(setting, split):
                continue
            f = run / "scores" / f"{split}.json"
            if not f.is_file() or f.stat().st_mtime < ckpt.stat().st_mtime:
                if model is None:
                    model, _ = load_model(ckpt)
                f.parent.mkdir(parents=True, exist_ok=True)
                f.write_text(json.dumps(metrics_from_predictions(predict_split(model, data, split)), indent=1))
                scored = True
            evals.setdefault(row, {}).setdefault(split, {})[seed] = json.loads(f.read_text())
        train = load_checkpoint(ckpt).get("train") or {}
        fits[run.name] = {k: train.get(k) for k in ("seconds", "epochs", "steps", "best_val", "stopped")}
    for setting in SETTINGS:
        raw, out = setting_paths(work, setting)
        data = out / "datasets" / "contact_dynamics"
        name = "rigid" if setting == "span" else "rigid_thesis_tools"
        for split in SPLITS:
            f = work / "rigid" / setting / f"{split}.json"
            if has(setting, split) and not f.is_file():
                m = rigid_metrics(data, raw, split)
                if m is not None:
                    f.parent.mkdir(parents=True, exist_ok=True)
                    f.write_text(json.dumps(m, indent=1))
                    scored = True
            if f.is_file():
                evals.setdefault(name, {})[split] = {0: json.loads(f.read_text())}
    if scored:
        record("score", done.get("score", 0.0) + time.perf_counter() - t0)
    rows = collect_rows(evals)

    # 5. closed loop on fresh goals: every seed of the closed-loop rows and the rigid baseline
    f = work / "closed_loop.json"
    if not f.is_file() or any(f.stat().st_mtime < (run / "checkpoint.pt").stat().st_mtime
                              for row, _, run in runs if row in CLOSED_LOOP_ROWS):
        from contactkit.datasets.contact_dynamics import ContactDynamicsDataConfig
        from contactkit.train.servo_eval import ServoConfig, evaluate_closed_loop

        t0 = time.perf_counter()
        cl = p["closed_loop"]
        models = {run.name: load_model(run / "checkpoint.pt")[0] for row, _, run in runs if row in CLOSED_LOOP_ROWS}
        models["rigid"] = "rigid"
        data_cfg = ContactDynamicsDataConfig.from_mapping(manifests["span"]["provenance"]["config"]["samples"])
        res = evaluate_closed_loop(models, tools=list(cl["tools"]), kinds=tuple(cl["kinds"]), runs=cl["runs"],
                                   seed=CLOSED_LOOP_SEED, cfg=ServoConfig(max_steps=cl["max_steps"], **cl["servo"]),
                                   data_cfg=data_cfg)
        f.write_text(json.dumps(res, indent=1))
        record("closed_loop", done.get("closed_loop", 0.0) + time.perf_counter() - t0)
    closed = closed_loop_rows(json.loads(f.read_text())["table"])

    # 6. figures, JSON and the page
    doc = Path(args.doc)
    figs = doc.with_suffix("")
    figs.mkdir(parents=True, exist_ok=True)
    main_rows = ("ours", "a1", "ours_no_offset", "ours_vision_only", "rigid")
    for split in TEST_SPLITS:
        if any(r["split"] == split for r in rows):
            plot_open_loop(rows, split, main_rows, figs / f"open_loop_{split}.png")
    plot_closed_loop(closed, figs / "closed_loop_iou.png")
    sizes = data_sizes(p, work, manifests)
    result = {"preset": args.preset, "git": _git_rev(), "seeds": list(p["seeds"]), "rows": rows, "closed_loop": closed,
              "fits": fits, "sizes": sizes, "stage_seconds": dict(done)}
    (figs / "results.json").write_text(json.dumps(result, indent=1, ensure_ascii=False) + "\n")
    write_doc(doc, args, p, work, rows, closed, sizes, done, fits, figs)
    print(f"wrote {doc} ({(time.perf_counter() - t_all) / 60:.1f} min in this call)")
    return 0


def data_sizes(p: dict, work: Path, manifests: dict) -> dict:
    """Episodes planned and present per generation and tool; windows and episodes per setting and split."""
    gens = {}
    for name in GENERATIONS:
        eps = episodes_of(p, name)
        per_tool: dict[str, int] = {}
        for eid, tool in eps:
            if (work / "raw" / eid).is_dir():
                per_tool[tool] = per_tool.get(tool, 0) + 1
        gens[name] = {"seed": GENERATIONS[name][0], "planned": len(eps), "written": sum(per_tool.values()),
                      "tools": per_tool}
    splits = {s: {k: {"episodes": v.get("episodes", 0), "windows": v.get("samples", 0)}
                  for k, v in m["splits"].items()} for s, m in manifests.items()}
    return {"generations": gens, "splits": splits}


def _minutes(s) -> str:
    if s is None:
        return "—"
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def tools_lines() -> list[str]:
    """Which unseen tool is interpolation and which extrapolation, per setting (computed: outside_range)."""
    from contactkit.sim.spatula import HOLDOUT_TOOLS, OUTSIDE_TOOLS, outside_range

    lines = ["| setting | trains on | unseen tool | parameters outside the training tools' range | so |",
             "|---|---|---|---|---|"]
    for setting in SETTINGS:
        for tool in (*HOLDOUT_TOOLS, *OUTSIDE_TOOLS):
            out = outside_range(tool, setting_tools(setting))
            what = ", ".join(f"{k} {v:.4g} ∉ [{lo:.4g}, {hi:.4g}]" for k, (v, lo, hi) in out.items()) or "none"
            lines.append(f"| {setting} | {', '.join(setting_tools(setting))} | {tool} | {what} | "
                         f"{'extrapolation' if out else 'interpolation'} |")
    return lines


def write_doc(doc: Path, args, p: dict, work: Path, rows, closed, sizes, done, fits, figs: Path) -> None:
    import torch

    rel = figs.name
    seeds = ", ".join(map(str, p["seeds"]))
    cmd = "--quick" if args.quick else f"--preset {args.preset}"
    machine = (f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}, "
               "no GPU")
    quick = " **The quick preset: tiny data and networks; the figures mean nothing.**" if args.quick else ""
    total = sum(v for k, v in done.items() if isinstance(v, (int, float)) and k != "pipeline")
    lines = ["# Contact-feature dynamics and contact servoing (thesis ch. III) — CPU results", "",
             f"Reproduce: `python scripts/results_contact_dynamics.py {cmd}` (git revision `{_git_rev()}`; {machine}). "
             f"Every figure is a mean ± spread (half the range) over the training seeds ({seeds}) of one evaluation, "
             "under docs/results/PROTOCOL.md: a bar is met by the seed mean, with the worst seed's margin beside it; "
             "an ordering is claimed only with the seed ranges apart. The test splits are episodes of a generation "
             "seed (3200) that no earlier run or exploration used, scored once; nothing was chosen on them. The "
             "split earlier pages called `test` is `dev` here."
             + quick, "", "## Bars of the issue", "", *bars(rows, closed), ""]
    # data
    lines += ["## Data", "",
              "Episodes of `contactkit sim spatula` through `contactkit pipeline run contact_dynamics` (the contact-line "
              f"labeler on the scan and the F/T), windows of T = 3 every {p['window_stride']} step(s), clouds of "
              f"{p['store_points']} points of which the models encode {p['n_points']}.", "",
              "| generation | seed | episodes planned / present | per tool |", "|---|---|---|---|"]
    for name, g in sizes["generations"].items():
        lines.append(f"| {name} | {g['seed']} | {g['planned']} / {g['written']} | "
                     + ", ".join(f"{t} {n}" for t, n in sorted(g["tools"].items())) + " |")
    names = sorted({k for s in sizes["splits"].values() for k in s}, key=lambda k: (k not in ("train", "val"), k))
    lines += ["", "Windows (episodes) per setting and split:", "",
              "| setting | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for setting, sp in sizes["splits"].items():
        lines.append(f"| {setting} | " + " | ".join(f"{(sp.get(k) or {}).get('windows', 0)} "
                                                   f"({(sp.get(k) or {}).get('episodes', 0)})" for k in names) + " |")
    lines += ["", "Unseen tools, interpolation or extrapolation (`sim.spatula.outside_range`, docs/sim-spatula.md):",
              "", *tools_lines(), ""]
    # open loop
    main = ("ours", "a1", "ours_no_offset", "ours_vision_only", "rigid")
    lines += ["## Open loop, per horizon step (Fig. 3.3)", "",
              "Step 0 is the current scene; steps 1–3 are predicted. The thesis reports these as plots with its bars "
              f"(balanced accuracy {THESIS['balanced_accuracy']}, line error {THESIS['line_error_mm']} at every step); "
              "our rows are named for what they are: A.1 as written, and ours with its additions.", ""]
    for split, what in (("test", "fresh episodes of the training tools"),
                        ("test_unseen", "fresh episodes of spatula_d"),
                        ("test_outside", "fresh episodes of spatula_i, outside the training range")):
        lines += [f"### `{split}`: {what}", "", *step_table(rows, split, main)]
        if (figs / f"open_loop_{split}.png").is_file():
            lines += [f"![open loop {split}]({rel}/open_loop_{split}.png)", ""]
    lines += ["## The thesis's setting: trained on its three tools", "",
              "Ours trained on spatula_a–c alone (the thesis's tools), scored on the fresh episodes of those tools "
              "(`test`), of spatula_d (`test_unseen`) and of spatula_i (`test_outside`); the tools table above says "
              "how far outside those three the unseen tools lie.", ""]
    for split in TEST_SPLITS:
        lines += [f"### `{split}`", "", *step_table(rows, split, ("ours_thesis_tools", "rigid_thesis_tools"))]
    lines += ["## What each addition to A.1 brings (dev)", "",
              "The ladder from A.1 to ours, one addition per row, on `dev` (the earlier pages' test split, where the "
              "additions were explored; a choice, so never on test). The ladder's middle rows are one seed each "
              "(the first); A.1 and ours carry their seed spread, the yardstick an addition has to beat.", ""]
    lines += [*step_table(rows, "dev", LADDER), "### `dev_unseen` (spatula_d episodes of the main data)", "",
              *step_table(rows, "dev_unseen", LADDER)]
    # closed loop
    lines += ["## Closed loop: swept-area IoU (Fig. 3.6)", "",
              f"MPPI servoing (3.4.5) towards scripted goal lines of seed {CLOSED_LOOP_SEED} (none of the data's; "
              f"{p['closed_loop']['runs']} goals per tool and kind, at most {p['closed_loop']['max_steps']} steps); "
              "mean IoU over the goals, then mean ± spread over the training seeds. The thesis's bar: above rigid "
              "on the held-out tool.", "",
              "| model | tool | trajectory | mean IoU | per seed |", "|---|---|---|---|---|"]
    for r in closed:
        lines.append(f"| {LABELS.get(r['row'], r['row'])} | {r['tool']} | {r['trajectory']} | {_fmt(r, 3)} | "
                     + ", ".join(f"{v:.3f}" for v in r["values"]) + " |")
    lines += ["", f"![closed loop]({rel}/closed_loop_iou.png)", ""]
    # training
    lines += ["## Training", "",
              f"`experiment=cd_cpu` (configs/experiment/cd_cpu.yaml) plus each row's overrides, {p['epochs']} epochs "
              + ("" if p["train_minutes"] is None else f"within {p['train_minutes']:g} minutes ")
              + "per fit, one thread, two fits at a time; the kept weights are the best `val/loss` epoch's. "
              "Deviations from the thesis in every row: PointNet widths 32-64-128 (A.1: 64-128-256) on 256 points, "
              "and the time-bounded training. Each row is `experiment=cd_cpu` (ours) plus override groups:", "",
              "| group | overrides |", "|---|---|"]
    for g, over in GROUPS.items():
        lines.append(f"| {g} | {' '.join(f'`{o}`' for o in over)} |")
    lines += ["", "| row | setting | groups | seeds | scored on |", "|---|---|---|---|---|"]
    for row, (setting, groups, role) in ROWS.items():
        lines.append(f"| {row} | {setting} | {' + '.join(groups) or '— (cd_cpu)'} | "
                     f"{', '.join(map(str, row_seeds(p, row)))} | {', '.join(scored_splits(row))} |")
    lines += ["", "| run | epochs | steps | best val loss | seconds |", "|---|---|---|---|---|"]
    for name, f in fits.items():
        bv = f.get("best_val")
        lines.append(f"| {name} | {f.get('epochs') if f.get('epochs') is not None else '—'} | "
                     f"{f.get('steps') if f.get('steps') is not None else '—'} | "
                     f"{'—' if bv is None else f'{bv:.4g}'} | {_minutes(f.get('seconds'))} |")
    lines += ["", "## Times", "", "| step | wall clock |", "|---|---|"]
    for k in ("generate", "pipeline_span", "pipeline_thesis", "train", "score", "closed_loop"):
        lines.append(f"| {k} | {_minutes(done.get(k))} |")
    lines += [f"| all steps | {_minutes(total)} (bar: 3 hours) |", ""]
    lines += ["## Commands", "", "What the command runs (`W` the work folder):", "", "```"]
    lines += [ln.replace(str(work), "W").replace(str(ROOT) + "/", "") for ln in plan(p, work)]
    lines += ["```", "", "## Reading these numbers", "", HAND_START, HAND_END, ""]
    write_page(PAGE, "\n".join(lines), doc.parent, template_for(doc, PAGE))


if __name__ == "__main__":
    sys.exit(main())
