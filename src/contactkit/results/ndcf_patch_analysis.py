"""Where NDCF's contact-patch Chamfer comes from: docs/results/ndcf_patch_analysis.md.

    python scripts/ndcf_patch_analysis.py [--work results-work/ndcf] [--split val] [--data DIR --doc FILE]

Reads the kept weights of the runs of ``scripts/results_ndcf.py`` (the NDCF it
reports, ``stage=train``, at the ε, η and latent steps its evaluation selected on
val, and the 4.5.1 baseline) and, on each press of the split (rotation copy 0;
``--data`` for another dataset, such as the dev presses of
``scripts/results_ndcf_mirror.py``), splits the
patch Chamfer into its two directions: predicted -> true (patch points where
there is no contact) and true -> predicted (true contact the patch misses).
It also scores three other ways of reading a patch off the same NDCF
prediction:

- connected-cluster filtering of the ε patch;
- ε relative to the press's highest contact probability;
- T read at φ = 0 instead of the inferred code (how much of the patch the
  inferred code carries), and codes inferred with a 100x smaller η;
- the ε patch gated by indentation: only points that O, NDCF's own nominal
  SDF, puts more than 1 mm inside the undeformed sponge (a press indents the
  sponge where it touches);
- indentation alone on the *true* deformed surface (no NDCF at all): true
  surface points more than 1.5 or 2 mm inside the undeformed cube. This is what
  a readout from geometry alone could reach with perfect geometry;
- oracles that label NDCF's own predicted surface by its distance (< 1 mm,
  < 1.5 mm) to the true patch. This is about the best any contact field T
  could do on that geometry, so it separates geometry error from contact
  error.

``--quick --work W`` (W: the work folder of ``results_ndcf.py --quick``) reads
that quick run's kept weights and writes the page into ``--out`` (default: W),
never into docs/. The figures of a quick run mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

from .pages import HAND_END, HAND_START, template_for, write_page
from .runs import ROOT
from .selection import picked as _picked

import numpy as np


def _directional(patch: np.ndarray, true: np.ndarray, rng: int) -> tuple[float, float] | None:
    """(pred -> true, true -> pred) terms of the patch Chamfer (mm², downsampled as
    :func:`contactkit.train.ndcf_eval.patch_chamfer` does, same rng); None when either cloud is empty."""
    from contactkit.geometry.metrics import chamfer_terms_mm2
    from contactkit.train.ndcf_eval import N_PATCH, PATCH_VOXEL

    if len(patch) == 0 or len(true) == 0:
        return None
    return chamfer_terms_mm2(patch, true, n=N_PATCH, voxel=PATCH_VOXEL, rng=rng)


def _cluster_filter(points: np.ndarray, radius: float = 0.002, keep: float = 0.3) -> np.ndarray:
    """Drop connected clusters (radius graph) smaller than ``keep`` times the largest one."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return points
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points),) * 2)
    _, label = connected_components(graph, directed=False)
    sizes = np.bincount(label)
    return points[sizes[label] >= keep * sizes.max()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--work", default="results-work/ndcf", help="the results_ndcf.py work folder")
    ap.add_argument("--split", default="val")
    ap.add_argument("--data", default=None, help="the ndcf dataset (default: WORK/out/datasets/ndcf)")
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results" / "ndcf_patch_analysis.md"))
    ap.add_argument("--out", default=None, help="write the page (ndcf_patch_analysis.md) and its figures (figures/ndcf_patch_analysis.json) into this folder instead of --doc")
    ap.add_argument("--quick", action="store_true",
                    help="the runs of a results_ndcf.py --quick work folder, page into --out (default: --work)")
    args = ap.parse_args(argv)
    if args.quick and args.out is None and args.doc == ap.get_default("doc"):
        args.out = args.work  # never docs/ unless asked
    if args.out is not None:
        args.doc = str(Path(args.out) / "ndcf_patch_analysis.md")
    if args.data and args.doc == ap.get_default("doc"):
        ap.error("--data needs its own --doc (the default page is the preset's val presses)")

    import torch
    from scipy.spatial import cKDTree

    torch.set_num_threads(2)
    # denormals flushed for the whole command (a process of its own), as contactkit.train.fit.denormals_flushed
    # does for a fit or an evaluation
    torch.set_flush_denormal(True)
    from contactkit.train import ndcf as ndcf_train
    from contactkit.train import ndcf_baseline
    from contactkit.models.ndcf import _eval_field
    from contactkit.train.checkpoint import load_model
    from contactkit.geometry.sdf import box_sdf, sample_surface
    from contactkit.train.ndcf_data import load_split

    work = Path(args.work)
    data = Path(args.data) if args.data else work / "out" / "datasets" / "ndcf"
    runs = work / "runs"
    run = runs / "ndcf_cpu_train"
    ndcf, _ = load_model(run / "selected" / "checkpoint.pt")
    base, _ = load_model(runs / "ndcf_baseline_cpu" / "selected" / "checkpoint.pt")
    sel_file = run / "selected" / "selection.json"
    sel = json.loads(sel_file.read_text()) if sel_file.is_file() else {}
    picked = _picked(run)
    eps = float(picked.get("eps", 0.1))
    icfg = dataclasses.replace(ndcf_train.InferenceConfig(), eta=picked.get("eta"), steps=picked.get("steps"))
    eta = icfg.eta if icfg.eta is not None else ndcf.cfg.eta
    steps = icfg.steps if icfg.steps is not None else ndcf.cfg.infer_steps
    loose_icfg = dataclasses.replace(icfg, eta=eta / 100)
    trials = [t for t in load_split(data, args.split) if int(t.get("rotation", 0)) == 0]
    if not trials:
        print(f"{data}: no presses in split {args.split!r}", file=sys.stderr)
        return 1
    keys = ["ndcf", "ndcf_cluster", "ndcf_relative_0.3", "ndcf_code_zero", "ndcf_eta_small", "ndcf_indent_gate",
            "oracle_labels_on_ndcf_surface", "oracle_1.5mm", "true_indent_1.5mm", "true_indent_2mm", "baseline"]
    rows, norms = [], []
    for i, t in enumerate(trials):
        true = np.asarray(t["surface_points"], np.float64)[np.asarray(t["surface_contact"], bool)]
        p = ndcf_train.predict(ndcf, t, icfg, rng=int(t["trial"]))
        b = ndcf_baseline.predict(base, t, rng=int(t["trial"]))
        S, P = p["surface_samples"], p["surface_prob"]
        dist = cKDTree(true).query(S)[0]
        w = torch.as_tensor(np.asarray(t["wrench"], np.float32))[None]
        pl = ndcf_train.predict(ndcf, t, loose_icfg, rng=int(t["trial"]))
        norms.append((float(np.linalg.norm(p["phi"])), float(np.linalg.norm(pl["phi"]))))
        zero = torch.zeros(1, ndcf.cfg.latent_dim)
        p_zero = _eval_field(lambda q: torch.sigmoid(ndcf.contact_logit(q, zero, w)), S)
        with torch.no_grad():
            indent = -_eval_field(ndcf.nominal_sdf, S)
        true_surf, _ = sample_surface(np.asarray(t["mesh_vertices"], np.float64),
                                      np.asarray(t["mesh_triangles"], np.int64), len(S), int(t["trial"]))
        nominal = np.asarray(t["nominal_points"], np.float64)[np.asarray(t["nominal_surface"], bool)]
        true_indent = -box_sdf(true_surf, nominal.min(0), nominal.max(0))[0]  # the undeformed sponge, a box
        patches = {"ndcf": S[P > eps], "ndcf_cluster": _cluster_filter(S[P > eps]),
                   "ndcf_relative_0.3": S[P > 0.3 * P.max()],
                   "ndcf_code_zero": S[p_zero > eps],
                   "ndcf_eta_small": pl["surface_samples"][pl["surface_prob"] > eps],
                   "ndcf_indent_gate": S[(P > eps) & (indent > 0.001)],
                   "oracle_labels_on_ndcf_surface": S[dist < 0.001],
                   "oracle_1.5mm": S[dist < 0.0015],
                   "true_indent_1.5mm": true_surf[true_indent > 0.0015],
                   "true_indent_2mm": true_surf[true_indent > 0.002],
                   "baseline": np.asarray(b["patch"], np.float64)}
        row = {"key": t["__key__"], "terrain": int(t["terrain"])}
        for k, patch in patches.items():
            d = _directional(patch, true, i)
            row[k] = None if d is None else {"cd": d[0] + d[1], "dir": d}
        rows.append(row)
        print(f"{i + 1}/{len(trials)} {t['__key__']}: " + ", ".join(
            f"{k} {row[k]['cd']:.1f}" for k in keys if row[k]), flush=True)

    def summary(k):
        v = [r[k] for r in rows if r[k]]
        return (np.mean([x["cd"] for x in v]), np.mean([x["dir"][0] for x in v]), np.mean([x["dir"][1] for x in v]),
                len(v))

    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                         text=True).stdout.strip()
    names = {"ndcf": f"NDCF ({run.name}), ε = {eps:g}, η = {eta:g}, {steps} latent steps (the kept weights "
                     "and val-picked settings of docs/results/ndcf.md)",
             "ndcf_cluster": "NDCF, ε patch without clusters under 30 % of the largest (2 mm graph)",
             "ndcf_relative_0.3": "NDCF, ε = 0.3 × the press's highest probability",
             "ndcf_code_zero": "NDCF, T read at φ = 0 instead of the inferred code (same surface, same ε)",
             "ndcf_eta_small": f"NDCF, codes inferred with η = {loose_icfg.eta:g} instead of {eta:g}",
             "ndcf_indent_gate": "NDCF, the ε patch where O puts the point > 1 mm inside the undeformed sponge",
             "oracle_labels_on_ndcf_surface": "oracle: NDCF's surface samples within 1 mm of the true patch",
             "oracle_1.5mm": "oracle: NDCF's surface samples within 1.5 mm of the true patch",
             "true_indent_1.5mm": "geometry alone: the true deformed surface > 1.5 mm inside the undeformed cube",
             "true_indent_2mm": "geometry alone: the true deformed surface > 2 mm inside the undeformed cube",
             "baseline": "4.5.1 baseline (kept weights)"}
    lines = ["# Where NDCF's contact-patch Chamfer comes from", "",
             f"_Written by `python scripts/ndcf_patch_analysis.py --split {args.split}"
             + (f" --data {args.data if not Path(args.data).is_absolute() else 'DIR'} --doc …" if args.data else "")
             + f"` at git revision `{rev}`, from the runs of `scripts/results_ndcf.py --preset cpu`; {len(trials)} "
             f"{args.split} presses._", "",
             "Patch Chamfer (mm², 300 points, 1 mm voxels), split into its two directions: predicted → true "
             "(patch where there is no contact) and true → predicted (contact the patch misses).", "",
             "| patch | patch CD mm² | predicted → true | true → predicted | presses |", "|---|---|---|---|---|"]
    for k in keys:
        cd, a, b, n = summary(k)
        lines.append(f"| {names[k]} | {cd:.2f} | {a:.2f} | {b:.2f} | {n} |")
    cd_o, _, miss_o, _ = summary("oracle_labels_on_ndcf_surface")
    cd_b = summary("baseline")[0]
    cd_n = summary("ndcf")[0]
    d_cl, d_rel = summary("ndcf_cluster")[0] - cd_n, summary("ndcf_relative_0.3")[0] - cd_n
    cd_o15 = summary("oracle_1.5mm")[0]
    lines += ["", HAND_START, "Reading:", "",
              f"- The 1 mm oracle labels NDCF's predicted surface perfectly and scores {cd_o:.1f} mm²; the baseline "
              f"scores {cd_b:.1f} mm². Of the oracle's error, {miss_o:.1f} mm² is true contact that the predicted "
              f"surface does not come within 1 mm of (true → predicted). Counting surface within 1.5 mm of the true "
              f"patch as contact (what `stage=contact`'s band teaches T), the oracle scores {cd_o15:.1f} mm²; "
              f"NDCF's own patch scores {cd_n:.1f} mm²."]
    if cd_o >= 0.8 * cd_b:
        lines.append("- So on these presses NDCF's geometry near the contact limits the patch metric as much as its "
                     "contact field T does: a better T alone would not beat the baseline clearly; the deformation D "
                     "near the contact, which the partial cloud seldom sees (the terrain hides it), has to improve "
                     "too.")
    else:
        lines.append("- A better contact field T on the same geometry would beat the baseline: the gap is in T.")
    d_zero = summary("ndcf_code_zero")[0] - cd_n
    d_gate = summary("ndcf_indent_gate")[0] - cd_n
    geo = min(summary("true_indent_1.5mm")[0], summary("true_indent_2mm")[0])
    lines += [f"- Reading the patch differently changes the mean by {d_cl:+.2f} mm² (cluster filtering), "
              f"{d_rel:+.2f} mm² (relative threshold) and {d_gate:+.2f} mm² (indentation gate).",
              f"- Geometry alone, on the *true* deformed surface, labels contact where the sponge is indented: "
              f"{geo:.1f} mm² at the better of the two depths (picked on these presses, so optimistic), against the "
              f"baseline's {cd_b:.1f} mm²"
              + (". Perfect geometry read this way does not beat the baseline: the patch has to come from a learned "
                 "contact field." if geo >= cd_b else "."),
              f"- Reading T at φ = 0 instead of the inferred code changes it by {d_zero:+.2f} mm²"
              + (": the code inferred from the partial cloud carries little of the contact; T's patch comes from the "
                 "wrench code ψ." if abs(d_zero) < 0.1 * cd_n else "."),
              f"- The inferred codes are small: mean ‖φ‖ {np.mean([n[0] for n in norms]):.2f} on these presses, "
              "against "
              f"{float(ndcf.codes.weight.detach().norm(dim=1).mean()):.2f} for the train trials' auto-decoded codes "
              "(η of "
              f"Eq. 4.6, {eta:g}, holds them near 0). With η = {loose_icfg.eta:g}, ‖φ‖ is "
              f"{np.mean([n[1] for n in norms]):.2f} and the patch CD {summary('ndcf_eta_small')[0]:.2f} mm².", HAND_END, ""]
    if sel:
        lines.append(f"Weights: `{sel.get('selected')}` of the NDCF run, picked on val by {sel.get('metric')}.")
    doc = Path(args.doc)
    write_page(doc.stem, "\n".join(lines) + "\n", doc.parent, template_for(doc, "ndcf_patch_analysis"))
    (Path(args.doc).with_suffix(".json")).write_text(json.dumps(rows, indent=1, default=float))
    print(f"wrote {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
