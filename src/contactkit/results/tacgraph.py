"""Reproduce docs/results/tacgraph.md (thesis ch. VI part 2: TacGraph against ICP, Tables 6.1–6.4, on a CPU).

    python scripts/results_tacgraph.py --preset cpu                  # the documented run (see --plan for its time)
    python scripts/results_tacgraph.py --quick --out DIR             # tiny models and data (the tests' run)
    python scripts/results_tacgraph.py --preset cpu --plan           # print the commands and the estimate, run nothing

Steps (each timed, each resumable):

1. **Tactile models.** Seed k of TacGraph is the three tactile models of training seed k of the tactile page
   (docs/results/tactile.md, work folder ``T``, default ``results-work/tactile``):
   ``T/runs/<family>_seed<k>/checkpoint.pt`` for ``tactile_depth``, ``tactile_displacement``,
   ``tactile_wrench``. Each is exported (``contactkit serve export``) to ``W/models/seed<k>/<family>`` and
   run through the serve runtime's onnxruntime runners, as ``contactkit estimate tacgraph --models`` runs
   them. ``--quick`` trains tiny ones in this process instead (32×24 images, as tests/tactile/conftest.py).
2. **Evaluation data**, its own generation, never used for any choice: poke episodes of generation seed
   630, object j (:data:`OBJECTS` order) from index ``200000 + 1000·j`` (``contactkit sim tactile --task
   poke --objects <name>``), then ``contactkit pipeline run tacgraph`` into the ``tacgraph`` kind.
3. **Inputs**: per seed and episode, the three models' outputs (P^T, δ_t, w_t, b_t) once, in ``W/inputs``.
4. **Estimates**: per seed and episode, TacGraph, ICP and the ablation without h3/h4, each with vision +
   tactile and tactile only, with the estimator's defaults as they are (K = 16, the sigmas and thresholds
   of ``TacGraphConfig``); two processes at a time; one JSON each in ``W/estimates``.
5. **Insertion** (Table 6.4): the tactile-only final rest pose of every episode of the four insertion objects
   into its kinematic fixture (``contactkit.models.tacgraph_insertion``).
6. **Write** the page (``pages.write_page``, the hand-written reading kept), ``results.json`` and the PNGs
   in the page's figure folder.

``--quick`` is the ``quick`` preset in a temporary work folder (two objects, one episode each, two seeds,
K = 4); its figures mean nothing. ``--out DIR`` writes ``DIR/tacgraph.md`` and its figures instead of docs/.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from .pages import HAND_END, HAND_START, template_for, write_page
from .protocol import SeedFigure, bar_status, ordering
from .runs import StageSeconds, page_parser, save_figure, settle_quick
from .runs import git_rev as _git_rev
from .tactile import QUICK_LAB

PAGE = "tacgraph"
OBJECTS = ("cylinder", "rectangle", "quarter_cylinder", "slanted_rectangle", "wrench", "screwdriver")
TRAIN_OBJECTS = OBJECTS[:3]
INSERTION_OBJECTS = ("cylinder", "rectangle", "quarter_cylinder", "wrench")  # Table 6.4
FAMILIES = ("tactile_depth", "tactile_displacement", "tactile_wrench")
GEN_SEED = 630
GEN_START = 200_000
OBJECT_STRIDE = 1000
ADD_POINTS = 1000  # Table 6.1: ADD over 1000 model points
METHODS = ("tacgraph", "icp", "ablation")
METHOD_LABELS = {"tacgraph": "TacGraph (thesis's method)", "icp": "ICP (6.5.1)",
                 "ablation": "TacGraph without h3/h4 (ablation, ours)", "wrench_model": "wrench model alone"}
CONDITIONS = ("vision_tactile", "tactile")
CONDITION_LABELS = {"vision_tactile": "vision + tactile", "tactile": "tactile only"}
#: Seconds the cpu preset's steps cost on this 2-core machine (--plan's estimate): per poke episode for
#: generation and the pipeline (2 workers), per episode and seed for the 4 TacGraph runs (K = 16, about 0.12 s
#: an update, 10 updates a run, measured 4-7 s on the quick preset's 7-step episodes) and the model inference, and once for the grid SDFs and exports.
COST_S = {"generate": 1.5, "pipeline": 2.0, "inputs": 0.5, "estimate": 7.0, "fixed": 120.0}

# the thesis's figures (thesis.txt lines 1087–1150): method -> condition -> per object (OBJECTS order)
THESIS_ADD = {  # Table 6.1 (line 1102); overall = the mean over the six objects (the 3.77 / 17.97)
    "icp": {"vision_tactile": (3.08, 3.68, 3.09, 4.86, 2.19, 3.33),
            "tactile": (17.80, 17.15, 23.70, 20.10, 16.77, 12.32)},
    "tacgraph": {"vision_tactile": (0.68, 1.48, 1.34, 1.05, 0.92, 1.62),
                 "tactile": (2.96, 1.29, 8.45, 7.58, 0.78, 1.54)},
}
THESIS_CONTACT = {  # Table 6.2 (line 1131), then its Overall column
    "icp": {"vision_tactile": (3.43, 4.77, 4.33, 5.30, 2.61, 4.38, 4.14),
            "tactile": (18.20, 17.38, 18.65, 20.71, 17.06, 13.20, 17.53)},
    "tacgraph": {"vision_tactile": (2.78, 4.79, 1.93, 7.03, 2.29, 3.29, 3.68),
                 "tactile": (3.29, 2.60, 3.82, 7.63, 2.34, 2.64, 3.72)},
}
THESIS_FORCE = {"icp": {"vision_tactile": 0.68, "tactile": 0.68}, "tacgraph": {"vision_tactile": 0.61, "tactile": 0.61}}
THESIS_INSERTION = {"icp": (4, 2, 0, 5), "tacgraph": (7, 6, 1, 9)}  # Table 6.4 (line 1150), of 10 each

_SMALL_LAB = QUICK_LAB  # the tactile page's quick lab (32x24 images)
_TINY_FIT = {
    "tactile_depth": ["model.net_size=[16,16]", "model.channels=[4,8]", "batch_size=4", "trainer.max_epochs=20",
                      "optim.lr=1e-2"],
    "tactile_displacement": ["model.channels=[4,8]", "model.hidden=[8]", "batch_size=8", "trainer.max_epochs=3"],
    "tactile_wrench": ["model.channels=[4,8]", "model.hidden=[8]", "batch_size=8", "trainer.max_epochs=3"],
}

PRESETS = {
    # issue 31: 10 poke episodes of each of the six objects (Table 6.4 takes the 10 of each insertion object),
    # 160x120 images (the tactile preset's size), 3 seeds, the estimator's defaults.
    # P^T is subsampled to 300 points (150 a sensor): the cost figure (300 tactile + 500 object points);
    # at 160x120 a patch is about 10 000 points a sensor, which would make ICP alone about 7 s a start.
    "cpu": {"episodes": 10, "objects": OBJECTS, "seeds": (0, 1, 2), "workers": 2, "particles": None,
            "tactile_points": 300,
            "sim": ["generate_tactile.tactile.image_size=[160,120]"], "pipeline": []},
    # --quick: end to end in a minute or two (a test runs it); tiny models trained here; the figures mean nothing.
    "quick": {"episodes": 1, "objects": ("cylinder", "wrench"), "seeds": (0, 1), "workers": 0, "particles": 4,
              "tactile_points": 300,
              "sim": ["generate_tactile.tactile.image_size=[32,24]", "+generate_tactile.tactile.camera_size=[40,30]",
                      "+generate_tactile.tactile.frames_per_poke=1"], "pipeline": [], "train_lab": True},
}


def episode_ids(obj: str, n: int) -> list[str]:
    from contactkit.sim.tactile import tactile_episode_id

    start = GEN_START + OBJECT_STRIDE * OBJECTS.index(obj)
    return [tactile_episode_id(i) for i in range(start, start + n)]


def generation_calls(p: dict, raw: Path) -> list[dict]:
    calls = []
    for obj in p["objects"]:
        over = [f"generate_tactile.start={GEN_START + OBJECT_STRIDE * OBJECTS.index(obj)}", *p["sim"]]
        cmd = (f"contactkit sim tactile --out {raw} --episodes {p['episodes']} --task poke --objects {obj} "
               f"--seed {GEN_SEED} --workers {p['workers']} " + " ".join(over))
        calls.append({"object": obj, "overrides": over, "command": cmd, "ids": episode_ids(obj, p["episodes"])})
    return calls


def pipeline_overrides(p: dict, raw: Path, out: Path) -> list[str]:
    return [f"raw={raw}", f"out={out}", f"workers={p['workers']}", *p["pipeline"]]


def estimated_seconds(p: dict) -> dict:
    n = p["episodes"] * len(p["objects"])
    s = len(p["seeds"])
    est = {"generate": COST_S["generate"] * n, "pipeline": COST_S["pipeline"] * n, "inputs": COST_S["inputs"] * n * s,
           "estimate": COST_S["estimate"] * n * s / max(1, p["workers"]), "fixed": COST_S["fixed"]}
    est["total"] = sum(est.values())
    return est


def plan(p: dict, work: Path, tactile: Path) -> list[str]:
    """The commands the preset runs, in order, and the time it should take."""
    raw, out = work / "raw", work / "out"
    lines = []
    for k in p["seeds"]:
        for fam in FAMILIES:
            lines.append(f"contactkit serve export {tactile}/runs/{fam}_seed{k}/checkpoint.pt {work}/models/seed{k}/{fam}")
    lines += [c["command"] for c in generation_calls(p, raw)]
    lines.append("contactkit pipeline run tacgraph " + " ".join(pipeline_overrides(p, raw, out)))
    k = "" if p["particles"] is None else f" --particles {p['particles']}"
    lines.append(f"# per seed k and episode E: contactkit estimate tacgraph {out}/datasets/tacgraph/E --models "
                 f"{work}/models/seed<k>/{{{','.join(FAMILIES)}}}{k} [--tactile-only], and ICP and the ablation "
                 "(in process, P^T subsampled as the page says: contactkit.results.tacgraph)")
    est = estimated_seconds(p)
    lines.append("# estimated time on 2 cores: " + ", ".join(f"{key} {v / 60:.1f} min" for key, v in est.items()))
    return lines


# --------------------------------------------------------------------------- step 1: the tactile models


def train_quick_models(tactile: Path, seeds) -> None:
    """--quick: a small lab (32×24 images, train and held-out objects) and tiny fits of the three families per
    seed, laid out as the tactile page's work folder (``T/runs/<family>_seed<k>``)."""
    from contactkit.pipeline import jobs
    from contactkit.sim.tactile import generate_tactile
    from contactkit.train.fit import compose, evaluate, fit

    raw, out = tactile / "raw", tactile / "out"
    if not (out / "datasets" / "tacgraph" / "manifest.json").is_file():
        for n, objects, start in ((6, "train", 0), (3, "test", 6)):
            rep = generate_tactile(raw, episodes=n, task="all", objects=objects, seed=1, workers=0,
                                   overrides=[f"generate_tactile.start={start}", *_SMALL_LAB])
            if rep.exit_code(False):
                raise RuntimeError("the quick lab's generation failed")
        jobs.run("tacgraph", [f"raw={raw}", f"out={out}", "workers=0", "samples.split.fractions.train=0.6",
                              "samples.split.fractions.val=0.4", "samples.split.fractions.test=0.0"])
    kinds = {"tactile_depth": "tactile_depth", "tactile_displacement": "tactile_grasp", "tactile_wrench": "tactile_grasp"}
    for k in seeds:
        for fam, tiny in _TINY_FIT.items():
            run = tactile / "runs" / f"{fam}_seed{k}"
            if (run / "checkpoint.pt").is_file():
                continue
            fit(compose("train", [f"model={fam}", f"data={out / 'datasets' / kinds[fam]}", f"experiment={fam}_cpu",
                                  f"run_dir={run}", f"seed={k}", "logger=csv", "trainer.enable_progress_bar=false",
                                  "eval_after_fit=false", "model.image_size=[32,24]", *tiny]))
            evaluate(run / "checkpoint.pt", out / "datasets" / kinds[fam], split="test_unseen",
                     out_dir=run / "eval_test_unseen")


def export_models(tactile: Path, work: Path, seeds) -> tuple[dict, int]:
    """``W/models/seed<k>/<family>`` of each checkpoint (exported again when the checkpoint is newer), and how
    many were exported in this call."""
    from contactkit.errors import ContactkitError
    from contactkit.serve import export_model

    dirs, exported = {}, 0
    for k in seeds:
        for fam in FAMILIES:
            ckpt = tactile / "runs" / f"{fam}_seed{k}" / "checkpoint.pt"
            if not ckpt.is_file():
                raise ContactkitError(f"{ckpt}: no trained {fam} model of seed {k}; run the tactile page first "
                                      "(contactkit.results.tactile) or pass --tactile-work")
            d = work / "models" / f"seed{k}" / fam
            if not (d / "config.json").is_file() or (d / "config.json").stat().st_mtime < ckpt.stat().st_mtime:
                export_model(ckpt, d, overwrite=True)
                exported += 1
            dirs[(k, fam)] = d
    return dirs, exported


def model_errors(tactile: Path, seeds) -> dict:
    """The tactile models' own test_unseen errors (their ``eval_test_unseen/metrics.json``), per seed."""
    picks = {"tactile_depth": (("mae_contact_mm",), "depth MAE on contact pixels (mm)", 1.0),
             "tactile_displacement": (("trans", "rmse"), "δ translation RMSE (mm)", 1e3),
             "tactile_wrench": (("force", "rmse"), "w force RMSE (N)", 1.0)}
    out = {}
    for fam, (path, label, scale) in picks.items():
        vals = {}
        for k in seeds:
            f = tactile / "runs" / f"{fam}_seed{k}" / "eval_test_unseen" / "metrics.json"
            if f.is_file():
                v = json.loads(f.read_text())
                for key in path:
                    v = v.get(key) if isinstance(v, dict) else None
                vals[str(k)] = None if v is None else float(v) * scale
        extra = {}
        if fam == "tactile_wrench":
            acc = {}
            for k in seeds:
                f = tactile / "runs" / f"{fam}_seed{k}" / "eval_test_unseen" / "metrics.json"
                if f.is_file():
                    acc[str(k)] = json.loads(f.read_text()).get("contact_flag_accuracy")
            extra = {"contact_flag_accuracy": acc}
        out[fam] = {"label": label, "seeds": vals, **extra}
    return out


# --------------------------------------------------------------------------- steps 3-4: inputs and estimates


def _episodes(data: Path) -> dict[str, dict]:
    """Every sample of the tacgraph dataset by episode id (all splits: nothing trains on these)."""
    from contactkit.datasets.loader import ShardDataset
    from contactkit.datasets.shards import read_manifest

    out = {}
    for split, info in read_manifest(data)["splits"].items():
        if not info.get("samples"):
            continue
        for s in ShardDataset(data, split, shuffle=False):
            eid = s["__key__"].rsplit("__", 1)[0]
            out[eid] = {k: np.asarray(v) for k, v in s.items() if not k.startswith("__")}
    return out


def oracle_inputs(inp, truth_file: Path):
    """``inp`` with the simulator's truth (``RAW/<episode>/truth/frames.npz``: δ_t as ``delta_T``, the grasp
    wrench ``w`` and ``contact``) in place of the displacement and wrench models' outputs at its steps; the
    depth model's P^T and the vision cloud stay. The ``--oracle`` diagnostic: the graph's error with perfect
    δ, w and b."""
    import dataclasses

    z = np.load(truth_file)
    f = np.asarray(inp.frames, np.int64)
    return dataclasses.replace(inp, deltas=np.asarray(z["delta_T"][f], np.float64),
                               wrenches=np.asarray(z["w"][f], np.float64), contact=np.asarray(z["contact"][f], bool))


def write_inputs(samples: dict, model_dirs: dict, work: Path, seeds, max_tactile_points: int | None,
                 oracle_raw: Path | None = None) -> int:
    """``W/inputs/seed<k>/<episode>.npz``: the models' outputs (with ``oracle_raw``, δ, w and b from that raw
    folder's truth: :func:`oracle_inputs`); ``W/episodes/<episode>.npz``: meshes and labels.
    Returns how many input files were (re)written."""
    from contactkit.models.tacgraph_episode import episode_inputs
    from contactkit.serve import load

    keep = ("object_vertices", "object_faces", "environment_vertices", "environment_faces", "X_WN", "o_r", "g",
            "grasped", "contact", "contact_point", "contact_force", "wrench", "object", "visual_points")
    (work / "episodes").mkdir(parents=True, exist_ok=True)
    for eid, s in samples.items():
        f = work / "episodes" / f"{eid}.npz"
        if not f.is_file():
            np.savez(f, **{k: s[k] for k in keep})
    written = 0
    for k in seeds:
        runners = None
        for eid, s in samples.items():
            f = work / "inputs" / f"seed{k}" / f"{eid}.npz"
            cap = -1 if max_tactile_points is None else int(max_tactile_points)
            if (f.is_file() and f.stat().st_mtime >= (model_dirs[(k, FAMILIES[0])] / "config.json").stat().st_mtime
                    and int(np.load(f).get("max_tactile_points", -2)) == cap):
                continue
            if runners is None:
                runners = [load(str(model_dirs[(k, fam)]), backend="onnx") for fam in FAMILIES]
            inp = episode_inputs(s, eid, *runners, max_tactile_points=max_tactile_points)
            if oracle_raw is not None:
                inp = oracle_inputs(inp, oracle_raw / eid / "truth" / "frames.npz")
            f.parent.mkdir(parents=True, exist_ok=True)
            np.savez(f, t0=inp.t0, frames=inp.frames, tactile=inp.tactile, visual=inp.visual, g=inp.g,
                     deltas=inp.deltas, wrenches=inp.wrenches, contact=inp.contact, tactile_raw=inp.tactile_raw,
                     max_tactile_points=cap)
            written += 1
    return written


def _add_mm(X_hat: np.ndarray, X: np.ndarray, pts: np.ndarray) -> float:
    """ADD (mm): the mean distance of the model points under the two poses."""
    a = pts @ X_hat[:3, :3].T + X_hat[:3, 3]
    b = pts @ X[:3, :3].T + X[:3, 3]
    return float(np.linalg.norm(a - b, axis=1).mean() * 1e3)


def run_episode(job: tuple) -> str:
    """One (seed, episode): the three methods under both conditions; writes its JSON and returns its path."""
    work, seed, eid, particles = job
    from contactkit.errors import ContactkitError
    from contactkit.geometry.sdf import sample_surface
    from contactkit.models.tacgraph import IcpBaseline, TacGraph, TacGraphConfig, with_config
    from contactkit.models.tacgraph_episode import episode_geometry

    work = Path(work)
    ep = dict(np.load(work / "episodes" / f"{eid}.npz"))
    inp = dict(np.load(work / "inputs" / f"seed{seed}" / f"{eid}.npz"))
    object_sdf, env_sdf, points = episode_geometry(ep, work / "sdf")
    add_pts, _ = sample_surface(ep["object_vertices"], ep["object_faces"], ADD_POINTS, 1)
    cfg = TacGraphConfig() if particles is None else TacGraphConfig(particles=particles)
    frames = inp["frames"].astype(int)
    true_contact = ep["contact"].astype(bool)[frames]
    c_true, f_true = ep["contact_point"][frames], ep["contact_force"][frames].astype(np.float64)
    flags = inp["contact"].astype(bool)
    wrench_force = [(inp["g"][i][:3, :3] @ inp["wrenches"][i][:3]) for i in range(len(frames))]
    doc = {"episode": eid, "seed": seed, "object": OBJECTS[int(ep["object"])], "steps": len(frames),
           "tactile_points": len(inp["tactile"]), "tactile_points_raw": int(inp["tactile_raw"]),
           "visual_points": len(inp["visual"]),
           "contact_steps": int(true_contact.sum()), "flagged_steps": int(flags.sum()),
           "missed_contacts": int((true_contact & ~flags).sum()), "false_contacts": int((~true_contact & flags).sum()),
           "wrench_force_error_N": [float(np.linalg.norm(wrench_force[i] - f_true[i]))
                                    for i in range(len(frames)) if true_contact[i] and flags[i]],
           "rest_pose_true": ep["o_r"].tolist(), "runs": {}}
    for method in METHODS:
        for cond in CONDITIONS:
            key = f"{method}/{cond}"
            visual = inp["visual"] if cond == "vision_tactile" and len(inp["visual"]) else None
            if method == "icp":
                est = IcpBaseline(object_sdf, env_sdf, points, cfg)
            else:
                est = TacGraph(object_sdf, env_sdf, points,
                               with_config(cfg, contact_factors=False) if method == "ablation" else cfg)
            t = time.perf_counter()
            try:
                e = est.start(inp["tactile"], visual)
                add = [_add_mm(e.rest_pose, ep["o_r"], add_pts)]
                weights = [e.weights.tolist()]
                for i in range(len(frames)):
                    e = est.update(inp["g"][i], inp["deltas"][i], inp["wrenches"][i], bool(flags[i]))
                    add.append(_add_mm(e.rest_pose, ep["o_r"], add_pts))
                    weights.append(e.weights.tolist())
            except (ContactkitError, RuntimeError) as exc:
                # refused input (e.g. neither sensor in contact and no vision) or a failed solve (GTSAM raises
                # RuntimeError): reported on the page and in results.json, counted as a failed insertion
                doc["runs"][key] = {"error": f"{type(exc).__name__}: {exc}".splitlines()[0]}
                continue
            cerr, ferr = [], []
            for i in range(len(frames)):
                if true_contact[i] and flags[i] and e.contacts[i] is not None:
                    cerr.append(float(np.linalg.norm(e.contacts[i] - c_true[i]) * 1e3))
                    ferr.append(float(np.linalg.norm(e.forces[i] - f_true[i])))
            doc["runs"][key] = {"add_mm": add[-1], "add_mm_per_step": add, "contact_error_mm": cerr,
                                "force_error_N": ferr, "rest_pose": e.rest_pose.tolist(),
                                "weights": weights if method == "tacgraph" else None,
                                "seconds": time.perf_counter() - t}
    out = work / "estimates" / f"seed{seed}" / f"{eid}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc))
    return str(out)


def run_estimates(work: Path, ids: list[str], seeds, p: dict) -> int:
    """Every (seed, episode) whose estimate is missing or older than its inputs; returns how many ran."""
    jobs = []
    for k in seeds:
        for eid in ids:
            f, src = work / "estimates" / f"seed{k}" / f"{eid}.json", work / "inputs" / f"seed{k}" / f"{eid}.npz"
            if not f.is_file() or f.stat().st_mtime < src.stat().st_mtime:
                jobs.append((str(work), k, eid, p["particles"]))
    if not jobs:
        return 0
    if not p["workers"]:
        for j in jobs:
            run_episode(j)
        return len(jobs)
    import multiprocessing as mp

    old = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    os.environ.update({k: "1" for k in old})  # one thread a process, one process a core
    try:
        with mp.get_context("spawn").Pool(p["workers"]) as pool:
            for i, path in enumerate(pool.imap_unordered(run_episode, jobs), 1):
                if i % 10 == 0 or i == len(jobs):
                    print(f"[results] estimates {i}/{len(jobs)}", flush=True)
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return len(jobs)


# --------------------------------------------------------------------------- figures


def _row(method, cond, metric, group, seeds: dict) -> dict:
    got = [v for v in seeds.values() if v is not None]
    return {"method": method, "condition": cond, "metric": metric, "group": group, "seeds": seeds,
            "mean": float(np.mean(got)) if got else None,
            "spread": SeedFigure.of(got).spread if len(got) > 1 else None}


def collect(docs: dict[int, list[dict]], objects) -> dict:
    """Rows of every (method, condition, metric, object|all) over the seeds, the insertion counts, failures.

    Per object: ADD the mean over its episodes; contact and force errors the mean over its evaluated steps.
    Overall: the mean over the objects (as the thesis's Table 6.1 overall, the issue's 3.77 / 17.97)."""
    rows = []
    failures = {}
    for method in (*METHODS, "wrench_model"):
        for cond in CONDITIONS:
            for metric in ("add", "contact", "force"):
                if method == "wrench_model" and metric != "force":
                    continue
                per_obj = {}
                for obj in objects:
                    seeds = {}
                    for k, ds in docs.items():
                        vals = []
                        for d in ds:
                            if d["object"] != obj:
                                continue
                            if method == "wrench_model":
                                vals += d["wrench_force_error_N"]
                                continue
                            r = d["runs"].get(f"{method}/{cond}", {})
                            if "error" in r:
                                failures.setdefault(f"{method}/{cond}", set()).add((k, d["episode"]))
                                continue
                            vals += [r["add_mm"]] if metric == "add" else (
                                r["contact_error_mm"] if metric == "contact" else r["force_error_N"])
                        seeds[str(k)] = float(np.mean(vals)) if vals else None
                    per_obj[obj] = seeds
                    rows.append(_row(method, cond, metric, obj, seeds))
                overall = {}
                for k in docs:
                    v = [per_obj[o][str(k)] for o in objects if per_obj[o][str(k)] is not None]
                    overall[str(k)] = float(np.mean(v)) if v else None
                rows.append(_row(method, cond, metric, "all", overall))
    insertion = {}
    for method in ("tacgraph", "icp"):
        per = {}
        for obj in INSERTION_OBJECTS:
            if obj not in objects:
                continue
            per[obj] = {str(k): [d["insertion"][method] for d in ds if d["object"] == obj and "insertion" in d
                                 and d["insertion"].get(method) is not None] for k, ds in docs.items()}
        insertion[method] = per
    return {"rows": rows, "insertion": insertion,
            "failures": {k: sorted([list(x) for x in v]) for k, v in failures.items()}}


def find(rows, method, cond, metric, group="all"):
    return next((r for r in rows if r["method"] == method and r["condition"] == cond and r["metric"] == metric
                 and r["group"] == group), None)


def fmt(row, nd=2) -> str:
    """``mean ± spread`` over the seeds (half their range, docs/results/PROTOCOL.md)."""
    if row is None or row["mean"] is None:
        return "—"
    return f"{row['mean']:.{nd}f}" + (f" ± {row['spread']:.{nd}f}" if row.get("spread") is not None else "")


def _vals(row) -> list[float]:
    return [] if row is None else [v for v in row["seeds"].values() if v is not None]


def insertion_counts(ins: dict, method: str) -> dict:
    """{object | "all": {seed: (successes, trials)}}."""
    out = {}
    for obj, seeds in ins.get(method, {}).items():
        out[obj] = {k: (sum(1 for r in v if r["success"]), len(v)) for k, v in seeds.items()}
    seeds = {k for v in out.values() for k in v}
    out["all"] = {k: (sum(out[o][k][0] for o in out if o != "all" and k in out[o]),
                      sum(out[o][k][1] for o in out if o != "all" and k in out[o])) for k in sorted(seeds)}
    return out


def _met(ok: bool) -> str:
    return "met" if ok else "**missed**"


def bars(res: dict, objects, total_minutes: float | None) -> list[str]:
    """The Done-when bars of issue 31 that this page answers, under docs/results/PROTOCOL.md."""
    rows, out = res["rows"], []

    def line(text, row, bar, nd=2, unit="mm"):
        v = _vals(row)
        if not v or bar is None:
            out.append(f"- {text}: no figures")
            return
        st = bar_status(v, bar, digits=nd)
        out.append(f"- {text}: {_met(st['met'])} — {fmt(row, nd)} {unit} against {bar:.{nd}f} {unit}, {st['text']}")

    # tactile-only ADD below ICP's on every object, and <= 0.5x overall
    per = []
    for obj in objects:
        a, b = find(rows, "tacgraph", "tactile", "add", obj), find(rows, "icp", "tactile", "add", obj)
        if _vals(a) and _vals(b):
            per.append((obj, a["mean"] < b["mean"], ordering(_vals(a), _vals(b)), a, b))
    if per:
        out.append("- tactile-only ADD below ICP's on every object (seed means): "
                   f"{_met(all(p[1] for p in per) and len(per) == len(objects))} — "
                   + "; ".join(f"{o}: {fmt(a)} vs {fmt(b)} mm ({ordr})" for o, _, ordr, a, b in per))
    icp_t = find(rows, "icp", "tactile", "add")
    line("tactile-only ADD overall ≤ 0.5× ICP's (thesis 3.77 against 17.97 mm)", find(rows, "tacgraph", "tactile", "add"),
         None if icp_t is None or icp_t["mean"] is None else 0.5 * icp_t["mean"])
    icp_v = find(rows, "icp", "vision_tactile", "add")
    line("vision + tactile ADD overall ≤ ICP's (thesis 1.18 against 3.37 mm)", find(rows, "tacgraph", "vision_tactile", "add"),
         None if icp_v is None else icp_v["mean"])
    icp_c = find(rows, "icp", "tactile", "contact")
    line("tactile-only contact point error ≤ 0.5× ICP's (thesis 3.72 against 17.53 mm)",
         find(rows, "tacgraph", "tactile", "contact"), None if icp_c is None or icp_c["mean"] is None else 0.5 * icp_c["mean"])
    own = find(rows, "wrench_model", "tactile", "force")
    for cond in CONDITIONS:
        line(f"force error ({CONDITION_LABELS[cond]}) ≤ the wrench model's own + 0.05 N", find(rows, "tacgraph", cond, "force"),
             None if own is None or own["mean"] is None else own["mean"] + 0.05, nd=3, unit="N")
    abl = find(rows, "ablation", "tactile", "add")
    tg = find(rows, "tacgraph", "tactile", "add")
    line("full TacGraph beats the ablation without h3/h4 on tactile-only ADD", tg,
         None if abl is None else abl["mean"])
    if _vals(tg) and _vals(abl):
        out[-1] += f" (seed ranges: {ordering(_vals(tg), _vals(abl))})"
    # insertion
    t, i = insertion_counts(res["insertion"], "tacgraph").get("all", {}), insertion_counts(res["insertion"], "icp").get("all", {})
    if t and i:
        mt, mi = np.mean([s for s, _ in t.values()]), np.mean([s for s, _ in i.values()])
        n = next(iter(t.values()))[1]
        order = ordering([s for s, _ in t.values()], [s for s, _ in i.values()], lower_is_better=False)
        out.append(f"- peg insertion: TacGraph succeeds more often than ICP over the {n} insertions: {_met(mt > mi)} — "
                   f"{mt:.1f} against {mi:.1f} successes of {n} (seed means; per seed "
                   + ", ".join(f"{k}: {t[k][0]} vs {i.get(k, (None,))[0]}" for k in t) + f"; {order}); thesis 23/40 against 11/40")
    if total_minutes is not None:
        out.append(f"- the page by one command within 90 minutes here: {_met(total_minutes <= 90)} — "
                   f"{total_minutes:.1f} min for the stages this page runs (the tactile models' training belongs to "
                   "the tactile page and is not counted)")
    out.append("- not answered here: the factors' Jacobians, bad input and the robot-side service "
               "(tests/models/test_tacgraph.py, tests/tactile/), the benchmark (benchmarks/bench_tacgraph.py, "
               "docs/benchmarks.md)")
    return out


def plot_weights(doc: dict, path: Path) -> Path:
    """Fig. 6.5c like: each particle's weight e^{−H} (normalised) after t = 0 and every step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = np.asarray(doc["runs"]["tacgraph/tactile"]["weights"])  # (steps + 1, K)
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    for k in range(w.shape[1]):
        ax.plot(range(len(w)), w[:, k], marker="o", ms=3, lw=1)
    ax.set_xlabel("step (0: the grasp, then the poke frames)")
    ax.set_ylabel("particle weight e^{-H} (normalised)")
    ax.set_title(f"{doc['episode']} ({doc['object']}), seed {doc['seed']}, tactile only, K = {w.shape[1]}", fontsize=9)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_add(rows, objects, path: Path) -> Path:
    """ADD per object, both conditions: the seed mean, bars from the lowest to the highest seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    x = np.arange(len(objects) + 1)
    for ax, cond in zip(axes, CONDITIONS):
        for j, m in enumerate(METHODS):
            ys, lo, hi = [], [], []
            for g in (*objects, "all"):
                r = find(rows, m, cond, "add", g)
                v = _vals(r)
                ys.append(r["mean"] if v else np.nan)
                lo.append(r["mean"] - min(v) if v else 0)
                hi.append(max(v) - r["mean"] if v else 0)
            ax.bar(x + (j - 1) * 0.27, ys, 0.27, yerr=[lo, hi], capsize=2, label=METHOD_LABELS[m])
        ax.set_xticks(x, [*objects, "overall"], rotation=25, fontsize=7)
        ax.set_ylabel("ADD (mm)")
        ax.set_title(CONDITION_LABELS[cond], fontsize=9)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=6)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- the page


def _thesis(table, method, cond, obj):
    t = table.get(method, {}).get(cond)
    if t is None:
        return "—"
    if obj == "all":
        return f"{t[6]:.2f}" if len(t) > 6 else f"{np.mean(t):.2f}"
    return f"{t[OBJECTS.index(obj)]:.2f}"


def _minutes(s) -> str:
    if s is None:
        return "—"
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def write_doc(doc: Path, args, p: dict, work: Path, tactile: Path, res: dict, sizes: dict, done: dict,
              errors: dict, figs: Path) -> None:
    from contactkit.models.tacgraph import TacGraphConfig

    rows, objects = res["rows"], list(p["objects"])
    rel = figs.name
    seeds = ", ".join(map(str, p["seeds"]))
    cmd = ("--quick" if args.quick else f"--preset {args.preset}") + (" --oracle" if getattr(args, "oracle", False) else "")
    dev = "" if args.preset == "cpu" else (f" **Not the issue's CPU preset**: {args.preset} preset, "
                                          f"{p['episodes']} episode(s) per object on {', '.join(objects)}, "
                                          f"{len(p['seeds'])} seeds, K = {p['particles']}, tiny models.")
    total = sum(v for k, v in done.items() if isinstance(v, (int, float)))
    machine = f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, no GPU"
    cols = " | ".join(objects)
    lines = ["# TacGraph against ICP (thesis ch. VI, part 2) — CPU results", "",
             f"Reproduce: `python scripts/results_tacgraph.py {cmd}` (git revision `{_git_rev()}`; {machine}). "
             "Every figure is a mean ± spread (half the range) over the training seeds "
             f"({seeds}) of the tactile models: seed k of TacGraph runs the three tactile models of seed k. A bar "
             "is met by the seed mean, the worst seed's margin beside it (docs/results/PROTOCOL.md). The estimator "
             "runs with its defaults as they are (`TacGraphConfig`: K = "
             f"{TacGraphConfig().particles if p['particles'] is None else p['particles']} particles, its sigmas, contact threshold and "
             "iterations); nothing was chosen on these data. **Scaled down for cost**: the tactile cloud P^T is a "
             f"seeded uniform subsample of {p['tactile_points']} points ({p['tactile_points'] // 2} a sensor) of "
             "the depth model's (the issue's cost figure is for 300 tactile points; at 160×120 a grasp gives about "
             "10 000 a sensor); the vision cloud is kept whole; CHSEL and SCOPE are not run." + dev
             + (" **An oracle diagnostic, not a result**: δ_t, w_t and the contact flag are the simulator's truth "
                "(`truth/frames.npz`) in place of the displacement and wrench models' outputs; the depth model's "
                "P^T and the vision cloud are as on [tacgraph.md](tacgraph.md). The bars below are read as if it "
                "were the method, to show how far perfect δ, w and b would take the graph."
                if getattr(args, "oracle", False) else ""), "",
             "## Bars of the issue", "", *bars(res, objects, total / 60 if total else None), ""]
    # data
    lines += ["## Data", "",
              f"Poke episodes (`contactkit sim tactile --task poke`, three fixed pokes, docs/tactile.md) of generation "
              f"seed {GEN_SEED}, object j from index {GEN_START} + {OBJECT_STRIDE}·j (j in the order "
              f"{', '.join(OBJECTS)}), through `contactkit pipeline run tacgraph` into the `tacgraph` kind. This "
              f"generation was made for this page and never used for any choice (no setting, threshold or model "
              "was picked on it); every object counts, the dataset's splits do not matter (nothing trains on it). "
              "The tactile models were trained on the tactile page's data (its own seeds). Steps: every grasped "
              "frame after the grasp's first one; contact and force errors are taken on the steps where the label "
              "is in contact and the wrench model flags contact (the same steps for every method). The flag columns "
              f"below are those of seed {p['seeds'][0]}'s wrench model (every seed's are in `results.json`); a "
              "run the estimator refused counts as a failed insertion.", "",
              "| object | set | planned | in the dataset | steps | label-contact steps | flagged and in contact | "
              "missed / false flags | mean tactile points (of the depth model's) | mean visual points |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for obj in objects:
        z = sizes["objects"][obj]
        lines.append(f"| {obj} | {'train' if obj in TRAIN_OBJECTS else 'held out'} | {z['planned']} | {z['episodes']} | "
                     f"{z['steps']} | {z['contact_steps']} | {z['evaluated_steps']} | {z['missed']} / {z['false']} | "
                     f"{z['tactile_points']:.0f} ({z['tactile_points_raw']:.0f}) | {z['visual_points']:.0f} |")
    if errors:
        lines += ["", "Runs refused by the estimator (counted as missing in the tables; one line each in "
                  "`results.json`): " + "; ".join(f"{k}: {len(v)}" for k, v in errors.items()) + "."]
    lines.append("")
    # tables
    def table(metric, nd, thesis, title_note):
        out = [title_note, "", f"| condition | method | {cols} | overall |", "|---|---|" + "---|" * (len(objects) + 1)]
        for cond in CONDITIONS:
            for m in METHODS:
                out.append(f"| {CONDITION_LABELS[cond]} | {METHOD_LABELS[m]} | "
                           + " | ".join(fmt(find(rows, m, cond, metric, g), nd) for g in (*objects, "all")) + " |")
            for m in ("icp", "tacgraph"):
                if thesis is not None:
                    out.append(f"| {CONDITION_LABELS[cond]} | thesis: {METHOD_LABELS[m].split(' (')[0]} | "
                               + " | ".join(_thesis(thesis, m, cond, g) for g in (*objects, "all")) + " |")
        return out + [""]

    lines += ["## Table 6.1: pose (ADD, mm)", ""]
    lines += table("add", 2, THESIS_ADD,
                   f"ADD over {ADD_POINTS} points on the object's surface between the final estimated rest pose "
                   "o_r* and the label's (the stand fixture's pose, docs/tactile.md); per object the mean over its "
                   "episodes, overall the mean over the objects (as the thesis's overall, Table 6.1 line 1102). "
                   "Thesis rows: Table 6.1 (its std over trials not copied).")
    lines += [f"![ADD per object]({rel}/add.png)", ""]
    lines += ["## Table 6.2: contact point (mm)", ""]
    lines += table("contact", 2, THESIS_CONTACT,
                   "Euclidean error of c_t against the label (Eq. 6.12 on the environment F/T), mean over the "
                   "evaluated steps; ICP and the ablation take the object point closest to the environment. Thesis "
                   "rows: Table 6.2 (line 1131).")
    lines += ["## Table 6.3: contact force (N)", "",
              "Euclidean error of f_t (W) against the label f* = −R_WA f_A; the wrench model alone is R_WG ŵ_f "
              "(ICP's and the ablation's force). Thesis: Table 6.3 (line 1140), overall only.", "",
              "| method | " + " | ".join(f"{CONDITION_LABELS[c]}" for c in CONDITIONS) + " | thesis (V+T / T) |",
              "|---|---|---|---|"]
    for m in (*METHODS, "wrench_model"):
        th = THESIS_FORCE.get(m)
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(fmt(find(rows, m, c, "force"), 3) for c in CONDITIONS)
                     + f" | {'—' if th is None else f'{th[CONDITIONS[0]]:.2f} / {th[CONDITIONS[1]]:.2f}'} |")
    lines += ["", "Per object (tactile only):", "", f"| method | {cols} |", "|---|" + "---|" * len(objects)]
    for m in (*METHODS, "wrench_model"):
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(fmt(find(rows, m, "tactile", "force", g), 3) for g in objects)
                     + " |")
    lines += ["", "The tactile models' own errors on their test_unseen split (their `eval_test_unseen/metrics.json`):", "",
              "| model | figure | per seed | mean ± spread |", "|---|---|---|---|"]
    for fam, e in res["model_errors"].items():
        got = [v for v in e["seeds"].values() if v is not None]
        f = "—" if not got else SeedFigure.of(got).text(3)
        lines.append(f"| {fam} | {e['label']} | " + ", ".join(f"{k}: {'—' if v is None else f'{v:.3f}'}"
                                                              for k, v in e["seeds"].items()) + f" | {f} |")
        if "contact_flag_accuracy" in e:
            acc = [v for v in e["contact_flag_accuracy"].values() if v is not None]
            lines.append(f"| {fam} | contact flag accuracy | "
                         + ", ".join(f"{k}: {'—' if v is None else f'{v:.3f}'}" for k, v in e["contact_flag_accuracy"].items())
                         + f" | {'—' if not acc else SeedFigure.of(acc).text(3)} |")
    lines.append("")
    # particles
    lines += ["## Particle weights (Fig. 6.5c)", "",
              f"The weights e^{{−H}} (normalised over the K particles) of TacGraph's particles after the grasp and "
              f"each step, tactile only, on {res['weights_episode']}.", "", f"![particle weights]({rel}/weights.png)", ""]
    # insertion
    cnt = {m: insertion_counts(res["insertion"], m) for m in ("tacgraph", "icp")}
    ins_objs = [o for o in INSERTION_OBJECTS if o in objects]
    lines += ["## Table 6.4: peg insertion, tactile only (successes / trials)", "",
              "Kinematic, no contact physics (`contactkit.models.tacgraph_insertion`): a fixture per object whose "
              "hole is the object's footprint (the convex hull of its lowest 20 mm along z_O) with **3 mm total "
              "clearance (1.5 mm a side)**; the gripper moves open loop so that the object as estimated (the final "
              "tactile-only o_r*) stands in the hole; the true object is lowered until its lowest point is 5 mm "
              "above the floor; success means no point of it penetrates the fixture by more than 0.5 mm (our "
              "stand-in for the thesis's 5 N stop). One trial per episode (the grasp fixed by the episode, as the "
              "thesis fixes its grasps). Thesis: Table 6.4 (line 1150).", "",
              "| method | " + " | ".join(ins_objs) + " | overall |", "|---|" + "---|" * (len(ins_objs) + 1)]
    for m in ("tacgraph", "icp"):
        cells = []
        for o in (*ins_objs, "all"):
            c = cnt[m].get(o, {})
            if not c:
                cells.append("—")
                continue
            mean = np.mean([s for s, _ in c.values()])
            cells.append(f"{mean:.1f} / {next(iter(c.values()))[1]} (" + ", ".join(f"{s}" for s, _ in c.values()) + ")")
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(cells) + " |")
        th = THESIS_INSERTION[m]
        lines.append(f"| thesis: {METHOD_LABELS[m].split(' (')[0]} | "
                     + " | ".join(f"{th[INSERTION_OBJECTS.index(o)]} / 10" for o in ins_objs) + f" | {sum(th)} / 40 |")
    lines += ["", "Cells: the seed mean of the successes, then each seed's count in brackets.", ""]
    # times
    lines += ["## Times", "", "| stage | time |", "|---|---|"]
    for name, sec in done.items():
        if isinstance(sec, (int, float)):
            lines.append(f"| {name} | {_minutes(sec)} |")
    est = estimated_seconds(p)
    lines += ["", f"Seconds are those of the run that did the stage (`W/stage_seconds.json`), not of a resumed run "
              f"that skipped it; `--plan` estimated {est['total'] / 60:.0f} min for this preset. Estimator seconds "
              f"summed over the runs: {sizes['estimator_seconds'] / 60:.1f} min (two processes).", ""]
    # commands
    lines += ["## Commands", "", f"What `--preset {args.preset}` runs (`W` the work folder, `T` the tactile page's):",
              "", "```"]
    for c in plan(p, work, tactile):
        lines.append(c.replace(str(work), "W").replace(str(tactile), "T"))
    lines += ["```", "", "## Reading these numbers", "", HAND_START, HAND_END]
    doc.parent.mkdir(parents=True, exist_ok=True)
    write_page(doc.stem, "\n".join(lines) + "\n", doc.parent, template_for(doc, PAGE))


def data_sizes(p: dict, docs: dict, samples_ids: set) -> dict:
    first = next(iter(docs.values()))
    out = {"objects": {}, "estimator_seconds": 0.0}
    for obj in p["objects"]:
        ds = [d for d in first if d["object"] == obj]
        out["objects"][obj] = {
            "planned": p["episodes"], "episodes": sum(1 for i in episode_ids(obj, p["episodes"]) if i in samples_ids),
            "steps": sum(d["steps"] for d in ds), "contact_steps": sum(d["contact_steps"] for d in ds),
            "evaluated_steps": sum(len(d["wrench_force_error_N"]) for d in ds),
            "missed": sum(d["missed_contacts"] for d in ds), "false": sum(d["false_contacts"] for d in ds),
            "tactile_points": float(np.mean([d["tactile_points"] for d in ds])) if ds else 0.0,
            "tactile_points_raw": float(np.mean([d.get("tactile_points_raw", 0) for d in ds])) if ds else 0.0,
            "visual_points": float(np.mean([d["visual_points"] for d in ds])) if ds else 0.0}
    for ds in docs.values():
        for d in ds:
            out["estimator_seconds"] += sum(r.get("seconds", 0.0) for r in d["runs"].values())
    return out


def _episode_summary(d: dict) -> dict:
    """One (seed, episode) for results.json: its flags, each run's ADD (final and per step) or error, insertion."""
    keys = ("episode", "object", "contact_steps", "flagged_steps", "missed_contacts", "false_contacts")
    return {**{k: d[k] for k in keys},
            **{m: {"add_mm": r.get("add_mm"), "add_mm_per_step": r.get("add_mm_per_step"), "error": r.get("error")}
               for m, r in d["runs"].items()},
            "insertion": d.get("insertion")}


def main(argv=None) -> int:
    ap = page_parser(__doc__, PAGE, PRESETS, work_help="work folder W",
                     plan_help="print the commands and the estimated time, run nothing")
    ap.add_argument("--tactile-work", default="results-work/tactile",
                    help="the tactile page's work folder T (T/runs/<family>_seed<k>/checkpoint.pt)")
    ap.add_argument("--oracle", action="store_true",
                    help="a diagnostic: the simulator's δ, w and contact in place of the displacement and wrench "
                         "models' (work folder results-work/tacgraph_oracle, page docs/results/tacgraph_oracle.md)")
    args = ap.parse_args(argv)
    if args.oracle:
        if args.work == ap.get_default("work"):
            args.work = "results-work/tacgraph_oracle"
        if args.doc == ap.get_default("doc"):
            args.doc = str(Path(args.doc).with_name("tacgraph_oracle.md"))
    settle_quick(args, ap, PAGE)
    if args.quick and args.tactile_work == ap.get_default("tactile_work"):
        args.tactile_work = str(Path(args.work) / "tactile")
    p = PRESETS[args.preset]
    work, tactile = Path(args.work).resolve(), Path(args.tactile_work).resolve()
    if args.plan:
        print("\n".join(plan(p, work, tactile)))
        return 0
    raw, out = work / "raw", work / "out"
    data = out / "datasets" / "tacgraph"
    done = StageSeconds(work)
    record = done.record

    # 1. the tactile models
    if p.get("train_lab"):
        t0 = time.perf_counter()
        train_quick_models(tactile, p["seeds"])
        record("quick tactile models (--quick only)", time.perf_counter() - t0)
    t0 = time.perf_counter()
    model_dirs, exported = export_models(tactile, work, p["seeds"])
    if exported:  # a resumed run that exported nothing keeps the seconds of the run that did
        record("export the tactile models", time.perf_counter() - t0)

    # 2. evaluation data
    from contactkit.sim.tactile import generate_tactile

    t0, simulated = time.perf_counter(), 0
    for c in generation_calls(p, raw):
        print(f"[results] {c['command']}", flush=True)
        rep = generate_tactile(raw, episodes=p["episodes"], task="poke", objects=c["object"], seed=GEN_SEED,
                               workers=p["workers"], overrides=c["overrides"])
        simulated += sum(s.succeeded for s in rep.stages)
    if simulated:
        record("generate", done.get("generate", 0.0) + time.perf_counter() - t0)
    if not done.run_job("tacgraph", pipeline_overrides(p, raw, out)):
        print("pipeline failed", file=sys.stderr)
        return 1

    # 3-4. inputs and estimates
    t0 = time.perf_counter()
    samples = _episodes(data)
    ids = [i for c in generation_calls(p, raw) for i in c["ids"] if i in samples]
    if write_inputs({i: samples[i] for i in ids}, model_dirs, work, p["seeds"], p["tactile_points"],
                    raw if args.oracle else None):
        record("tactile models on the episodes", time.perf_counter() - t0)
    from contactkit.models.tacgraph_episode import episode_geometry

    for obj in p["objects"]:  # the grid SDFs once, before the workers load them
        first = next((i for i in ids if OBJECTS[int(samples[i]["object"])] == obj), None)
        if first is not None:
            episode_geometry(samples[first], work / "sdf")
    t0 = time.perf_counter()
    if run_estimates(work, ids, p["seeds"], p):
        record("estimates", time.perf_counter() - t0)

    # 5. insertion
    from contactkit.models.tacgraph_insertion import Fixture

    t0 = time.perf_counter()
    fixtures = {}
    docs = {k: [] for k in p["seeds"]}
    for k in p["seeds"]:
        for eid in ids:
            d = json.loads((work / "estimates" / f"seed{k}" / f"{eid}.json").read_text())
            if d["object"] in INSERTION_OBJECTS:
                if d["object"] not in fixtures:
                    s = samples[eid]
                    fixtures[d["object"]] = Fixture(s["object_vertices"], s["object_faces"])
                d["insertion"] = {}
                for m in ("tacgraph", "icp"):
                    r = d["runs"].get(f"{m}/tactile", {})
                    d["insertion"][m] = ({"success": False, "refused": r["error"]} if "error" in r else
                                         fixtures[d["object"]].insert(np.asarray(r["rest_pose"]),
                                                                      np.asarray(d["rest_pose_true"])).as_json())
            docs[k].append(d)
    record("insertion", time.perf_counter() - t0)

    # 6. figures, JSON and the page
    res = collect(docs, list(p["objects"]))
    res["model_errors"] = model_errors(tactile, p["seeds"])
    doc = Path(args.doc)
    figs = doc.with_suffix("")
    figs.mkdir(parents=True, exist_ok=True)
    # the weights figure: seed 0's tactile-only run on the first episode with the most flagged contact steps
    first = docs[p["seeds"][0]]
    pick = max((d for d in first if d["runs"].get("tacgraph/tactile", {}).get("weights")),
               key=lambda d: d["flagged_steps"], default=None)
    res["weights_episode"] = "—" if pick is None else f"{pick['episode']} ({pick['object']}, seed {pick['seed']})"
    if pick is not None:
        plot_weights(pick, figs / "weights.png")
    plot_add(res["rows"], list(p["objects"]), figs / "add.png")
    sizes = data_sizes(p, docs, set(samples))
    result = {"preset": args.preset, "git": _git_rev(), "seeds": list(p["seeds"]), "generation_seed": GEN_SEED,
              "rows": res["rows"], "insertion": res["insertion"], "failures": res["failures"],
              "model_errors": res["model_errors"], "sizes": sizes, "stage_seconds": done,
              "per_episode": {str(k): [_episode_summary(d) for d in ds] for k, ds in docs.items()}}
    (figs / "results.json").write_text(json.dumps(result, indent=1, ensure_ascii=False) + "\n")
    write_doc(doc, args, p, work, tactile, res, sizes, done, res["failures"], figs)
    print(f"wrote {doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
