"""Evaluation of the chapter IV families on held-out trials: Table 4.1 / 4.2 metrics and pictures (4.5.2).

Both ``ndcf`` and ``ndcf_baseline`` evaluate through :func:`evaluate_family`
with their own ``predict(model, trial) -> dict``:

- ``mesh``: (vertices (V,3), faces (F,3)) of the predicted deformed surface
  in E, m, watertight and outward, or None;
- ``surface_points`` (optional): the predicted surface as points (a family
  without a mesh of its own, or whose mesh is a post-processing step);
- ``patch``: (M,3) predicted contact patch points, m (may be empty);
- ``infer_s``, ``mesh_s``: seconds of inference and of meshing.

Metrics per trial (4.5.2), against the trial's ground truth (``mesh_vertices``
/ ``mesh_triangles``; patch = ``surface_points[surface_contact]``):

- deformed-geometry Chamfer distance (Eq. 4.3), mm²: the predicted surface
  (sampled from the predicted mesh when there is one, else the predicted
  points) and the true surface (sampled from the true mesh), each 10k points;
- volumetric IoU of the predicted and the true mesh from 100k uniform samples
  in a box around both (inside by ray parity), 0 when no mesh was predicted;
- contact-patch Chamfer, mm²: both patches voxel-downsampled (``patch_voxel``,
  1 mm) then to 300 points. A trial without a predicted patch is counted
  (``no_patch``) and left out of the patch mean, as the thesis does.

Written to ``out_dir``: ``trials.json`` (every trial's numbers), ``table.md``
(Table 4.1 and 4.2 rows, overall and per terrain: mean (std)) and PNG
pictures of predicted vs true geometry and patches for the first trial of
each terrain (like Fig. 4.6 / 4.7).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from contactkit.errors import ContactkitError

__all__ = ["evaluate_family", "score_trial", "patch_chamfer", "summarise", "TERRAINS"]

TERRAINS = {0: "box", 1: "curves", 2: "ridges"}
N_GEOMETRY = 10_000
N_IOU = 100_000
N_PATCH = 300
PATCH_VOXEL = 0.001


def score_trial(pred: Mapping[str, Any], trial: Mapping[str, Any], rng: int = 0,
                patch_voxel: float = PATCH_VOXEL, voxel_truth: bool = True) -> dict[str, Any]:
    """Table 4.1 numbers of one trial (see the module doc)."""
    from contactkit.geometry.metrics import chamfer_mm2, mesh_inside_fn, volumetric_iou
    from contactkit.geometry.sdf import sample_surface

    tv = np.asarray(trial["mesh_vertices"], np.float64)
    tf = np.asarray(trial["mesh_triangles"], np.int64)
    true_pts, _ = sample_surface(tv, tf, N_GEOMETRY, rng)
    mesh = pred.get("mesh")
    if mesh is not None and len(mesh[1]):
        pv, pf = np.asarray(mesh[0], np.float64), np.asarray(mesh[1], np.int64)
        pred_pts, _ = sample_surface(pv, pf, N_GEOMETRY, rng + 1)
    else:
        pv = pf = None
        pred_pts = np.asarray(pred.get("surface_points", np.zeros((0, 3))), np.float64)
    row: dict[str, Any] = {"key": trial.get("__key__"), "trial": int(trial.get("trial", -1)),
                           "terrain": TERRAINS.get(int(trial.get("terrain", -1)), "other"),
                           "infer_s": float(pred.get("infer_s", float("nan"))),
                           "mesh_s": float(pred.get("mesh_s", float("nan")))}
    row["geometry_cd_mm2"] = chamfer_mm2(pred_pts, true_pts, n=N_GEOMETRY, rng=rng) if len(pred_pts) else None
    if pv is not None:
        lo = np.minimum(pv.min(0), tv.min(0)) - 0.002
        hi = np.maximum(pv.max(0), tv.max(0)) + 0.002
        row["iou"] = volumetric_iou(mesh_inside_fn(pv, pf), mesh_inside_fn(tv, tf), lo, hi, n=N_IOU, rng=rng)
    else:
        row["iou"] = 0.0
    patch = np.asarray(pred.get("patch", np.zeros((0, 3))), np.float64)
    row["patch_points"] = int(len(patch))
    row["patch_cd_mm2"] = patch_chamfer(patch, trial, rng=rng, voxel=patch_voxel, voxel_truth=voxel_truth)
    # the same patch against each stored label (kind version 3): the band and Drake's contact surfaces
    for label in CONTACT_LABELS:
        if f"surface_contact_{label}" in trial:
            row[f"patch_cd_{label}_mm2"] = patch_chamfer(patch, trial, rng=rng, voxel=patch_voxel,
                                                         label=f"surface_contact_{label}", voxel_truth=voxel_truth)
    return row


#: the contact labels a trial may carry besides the one it trains on (docs/ndcf.md, "Labels")
CONTACT_LABELS = ("band", "drake")


def patch_chamfer(patch: np.ndarray, trial: Mapping[str, Any], rng: int = 0,
                  voxel: float = PATCH_VOXEL, label: str = "surface_contact", voxel_truth: bool = True) -> float | None:
    """Contact-patch Chamfer (mm²) of predicted points against the trial's true patch (the surface points its
    ``label`` field marks); None if either is empty. ``voxel_truth``: voxel-downsample the true patch as well
    as the prediction (ours); False: the prediction only (the thesis authors' protocol, issue 33 H7)."""
    from contactkit.geometry.metrics import chamfer_mm2

    keep = np.asarray(trial[label], bool)
    if "surface_uniform" in trial:  # the true patch of the area-uniform samples only (not the added positives)
        keep = keep & np.asarray(trial["surface_uniform"], bool)
    true = np.asarray(trial["surface_points"], np.float64)[keep]
    if len(patch) == 0 or len(true) == 0:
        return None
    return chamfer_mm2(patch, true, n=N_PATCH, voxel=voxel, rng=rng, **({} if voxel_truth else {"true_voxel": None}))


def _ms(values: list[float]) -> dict[str, float] | None:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], np.float64)
    if len(v) == 0:
        return None
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(len(v))}


def summarise(rows: list[dict]) -> dict[str, Any]:
    """Mean (std) of each metric, over all trials and per terrain."""
    def block(rs):
        return {"trials": len(rs), "geometry_cd_mm2": _ms([r["geometry_cd_mm2"] for r in rs]),
                "iou": _ms([r["iou"] for r in rs]), "patch_cd_mm2": _ms([r["patch_cd_mm2"] for r in rs]),
                "no_patch": sum(r["patch_cd_mm2"] is None for r in rs),
                "infer_s": _ms([r["infer_s"] for r in rs]), "mesh_s": _ms([r["mesh_s"] for r in rs]),
                **{f"patch_cd_{lb}_mm2": _ms([r.get(f"patch_cd_{lb}_mm2") for r in rs]) for lb in CONTACT_LABELS
                   if any(f"patch_cd_{lb}_mm2" in r for r in rs)}}

    out = {"all": block(rows)}
    for name in TERRAINS.values():
        rs = [r for r in rows if r["terrain"] == name]
        if rs:
            out[name] = block(rs)
    return out


def _fmt(m: dict | None, digits: int = 3) -> str:
    return "–" if m is None else f"{m['mean']:.{digits}f} ({m['std']:.{digits}f})"


def table_markdown(summaries: Mapping[str, Mapping[str, Any]]) -> str:
    """Table 4.1 and Table 4.2 as markdown, one row per (method, terrain group)."""
    lines = ["| method | trials | deformed CD mm² | IoU | patch CD mm² | no patch |", "|---|---|---|---|---|---|"]
    for label, summ in summaries.items():
        for group, b in summ.items():
            lines.append(f"| {label} ({group}) | {b['trials']} | {_fmt(b['geometry_cd_mm2'])} | {_fmt(b['iou'])} | "
                         f"{_fmt(b['patch_cd_mm2'])} | {b['no_patch']} |")
    lines += ["", "| method | inference s | meshing s |", "|---|---|---|"]
    for label, summ in summaries.items():
        b = summ["all"]
        lines.append(f"| {label} | {_fmt(b['infer_s'])} | {_fmt(b['mesh_s'])} |")
    return "\n".join(lines) + "\n"


def plot_trial(pred: Mapping[str, Any], trial: Mapping[str, Any], path: Path, label: str) -> Path:
    """Predicted vs true deformed geometry (surface samples, coloured by height) and contact patches."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from contactkit.geometry.sdf import sample_surface

    tv, tf = np.asarray(trial["mesh_vertices"], np.float64), np.asarray(trial["mesh_triangles"], np.int64)
    true_pts, _ = sample_surface(tv, tf, 4000, 0)
    mesh = pred.get("mesh")
    if mesh is not None and len(mesh[1]):
        pred_pts, _ = sample_surface(np.asarray(mesh[0]), np.asarray(mesh[1]), 4000, 1)
    else:
        pred_pts = np.asarray(pred.get("surface_points", np.zeros((0, 3))))
    true_patch = np.asarray(trial["surface_points"])[np.asarray(trial["surface_contact"], bool)]
    patch = np.asarray(pred.get("patch", np.zeros((0, 3))))
    fig = plt.figure(figsize=(12, 4))
    panels = [(f"{label}: predicted geometry", pred_pts, None), ("true geometry", true_pts, None),
              ("contact patch (true grey, predicted red)", true_patch, patch)]
    lim_lo, lim_hi = true_pts.min(0) - 0.004, true_pts.max(0) + 0.004
    for i, (title, pts, over) in enumerate(panels):
        ax = fig.add_subplot(1, 3, i + 1, projection="3d")
        mm = lambda p: np.asarray(p) * 1e3  # noqa: E731
        if over is None and len(pts):
            ax.scatter(*mm(pts).T, s=0.5, c=pts[:, 2], cmap="viridis")
        else:
            if len(pts):
                ax.scatter(*mm(pts).T, s=1, c="0.6")
            if over is not None and len(over):  # no predicted patch: grey only
                ax.scatter(*mm(over).T, s=1, c="tab:red")
        ax.set_xlim(lim_lo[0] * 1e3, lim_hi[0] * 1e3)
        ax.set_ylim(lim_lo[1] * 1e3, lim_hi[1] * 1e3)
        ax.set_zlim(lim_lo[2] * 1e3, lim_hi[2] * 1e3)
        ax.view_init(elev=-25 if i == 2 else 20, azim=-60)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("x mm", fontsize=7)
        ax.set_ylabel("y mm", fontsize=7)
        ax.set_zlabel("z mm (E)", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"{trial.get('__key__')} ({TERRAINS.get(int(trial.get('terrain', -1)), '?')})", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def evaluate_family(predict: Callable[[Any, dict], dict], model, data_dir: Path, out_dir: Path,
                    cfg: Mapping[str, Any], label: str) -> dict[str, Any]:
    """Predict and score every evaluated trial of ``cfg['split']``; writes trials.json, table.md, PNGs.

    cfg keys: ``split`` (test), ``limit`` (at most this many trials),
    ``all_rotations`` (False: only rotation copy 0 of each press, the copies
    being the same press turned by a symmetry of the cube), ``patch_voxel_truth``
    (True: both patches voxelised before the Chamfer; False: the prediction only, H7).
    """
    from contactkit.train.ndcf_data import load_split

    split = cfg.get("split", "test")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    trials = load_split(data_dir, split)
    if not cfg.get("all_rotations", False):
        trials = [t for t in trials if int(t.get("rotation", 0)) == 0]
    if cfg.get("limit"):
        trials = trials[: int(cfg["limit"])]
    if not trials:
        raise ContactkitError(f"data={data_dir}: no trials to evaluate in split {split!r}")
    rows, plotted, t0 = [], set(), time.perf_counter()
    plots = []
    for i, trial in enumerate(trials):
        pred = predict(model, trial)
        row = score_trial(pred, trial, rng=i, voxel_truth=bool(cfg.get("patch_voxel_truth", True)))
        rows.append(row)
        if row["terrain"] not in plotted:
            plotted.add(row["terrain"])
            name = f"ndcf_{label.lower().replace(' ', '_')}_{row['terrain']}.png"
            plots.append(plot_trial(pred, trial, out_dir / name, label).name)
        f = lambda v, d: "–" if v is None else format(v, d)  # noqa: E731
        print(f"[contactkit] eval {label}: {i + 1}/{len(trials)} {row['key']} CD {f(row['geometry_cd_mm2'], '.3f')} "
              f"mm², IoU {row['iou']:.3f}, patch CD {f(row['patch_cd_mm2'], '.2f')} mm²", flush=True)
    summary = summarise(rows)
    (out_dir / "trials.json").write_text(json.dumps(rows, indent=1))
    (out_dir / "table.md").write_text(table_markdown({label: summary}))
    a = summary["all"]
    return {"label": label, "trials": len(rows), "summary": summary, "plots": plots,
            "geometry_cd_mm2": a["geometry_cd_mm2"]["mean"] if a["geometry_cd_mm2"] else None,
            "iou": a["iou"]["mean"] if a["iou"] else None,
            "patch_cd_mm2": a["patch_cd_mm2"]["mean"] if a["patch_cd_mm2"] else None,
            **{k: a[k]["mean"] if a[k] else None for k in (f"patch_cd_{lb}_mm2" for lb in CONTACT_LABELS) if k in a},
            "no_patch": a["no_patch"], "infer_s": a["infer_s"]["mean"], "mesh_s": a["mesh_s"]["mean"],
            "eval_s": time.perf_counter() - t0, **{k: v for k, v in cfg.items() if k == "inference"}}
