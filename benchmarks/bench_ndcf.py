"""NDCF inference + meshing time per press (thesis Table 4.2), with the accuracy under the same protocol.

Protocol (fixed, as in the issue and 4.5.3):

- 1024 partial points per press (all 8 virtual cameras, resampled), the
  wrist wrench, 100 Adam steps of latent optimisation (Eq. 4.6, lr 2e-3,
  η = 1e-3), then marching cubes on a 64³-equivalent grid over the sponge's
  padded box (coarse to fine: a 16³ pass, then the fine grid only near the
  surface) and the contact patch from 20k surface samples (Eq. 4.2, ε = 0.2);
  ``torch.set_num_threads(2)``, denormal floats flushed to zero as in
  training and evaluation (``contactkit.train.fit.denormals_flushed``), one
  press at a time. Field evaluations
  without gradients run in cache-sized calls of 4096 points
  (``contactkit.models.ndcf.EVAL_CHUNK``; 65536-point calls were about 1.8x
  slower here, memory-bound), and the fine grid is evaluated exactly only
  where the interpolated sign could be wrong, plus the corners of the cells
  that change sign (the mesh stays the dense grid's: a test checks it).
- The model is the CPU-preset NDCF checkpoint of ``docs/results/ndcf.md``
  (its val-selected weights, ``selected/checkpoint.pt``, when the run has
  them) and the presses its held-out test presses (``CONTACTKIT_NDCF_CKPT`` and
  ``CONTACTKIT_NDCF_DATA`` override the paths the results script writes).
  Without them, an untrained thesis-size model on a synthetic partial cloud
  of the nominal cube gives the timing alone (the network cost does not
  depend on the weights) and the accuracy columns stay empty.
- Baselines in the same run: the same protocol with dense 64³ meshing (no
  coarse-to-fine), and the thesis's figures (0.173 s inference + 1.906 s
  meshing, a desktop GPU machine) for reference.
- Noise: on this 2-core VM the median total of the same code and model
  moves by about 20 % between runs (0.72 to 1.0 s in five runs on
  2026-12-12, most near 0.8 s); compare rows of one run.
- Accuracy (same trials, same protocol): deformed-geometry Chamfer (mm², 10k
  points), volumetric IoU (100k samples), contact-patch Chamfer (mm², 300
  points, 1 mm voxels); ``contactkit.train.ndcf_eval.score_trial``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

NAME = "ndcf"
TITLE = "NDCF: inference + meshing per press (1024 points, 100 latent steps, 64³ mesh, 2 threads)"

REPO = Path(__file__).resolve().parent.parent
DEFAULT_CKPT = REPO / "results-work" / "ndcf" / "runs" / "ndcf_cpu_train" / "checkpoint.pt"  # the NDCF reported
DEFAULT_DATA = REPO / "results-work" / "ndcf" / "out" / "datasets" / "ndcf"
THESIS_INFER_S, THESIS_MESH_S = 0.173, 1.906
TARGET_S = 1.0


def _synthetic_trial(rng: np.random.Generator) -> dict:
    """A partial cloud of the nominal 46 mm cube (three visible faces) and a press wrench."""
    h, c = 0.023, np.array([0.0, 0.0, 0.023])
    pts = []
    for axis, sign in ((0, 1), (1, 1), (2, 1)):
        p = rng.uniform(-h, h, (400, 3))
        p[:, axis] = sign * h
        pts.append(p + c)
    return {"partial_points": np.concatenate(pts).astype(np.float32),
            "partial_camera": np.zeros(1200, np.int8), "wrench": np.array([0, 0, -5.0, 0, 0, 0], np.float32),
            "trial": 0, "__key__": "synthetic"}


def _load(quick: bool):
    """(model, trials, source text): the trained model on its test presses, else an untrained one."""
    from contactkit.models.ndcf import NdcfConfig, NdcfModel

    # The weights docs/results/ndcf.md reports: the run's val-selected ones when it has them.
    selected = DEFAULT_CKPT.parent / "selected" / "checkpoint.pt"
    ckpt = Path(os.environ.get("CONTACTKIT_NDCF_CKPT", selected if selected.is_file() else DEFAULT_CKPT))
    data = Path(os.environ.get("CONTACTKIT_NDCF_DATA", DEFAULT_DATA))
    n = 3 if quick else 10
    if ckpt.is_file() and (data / "manifest.json").is_file():
        from contactkit.train.checkpoint import load_model
        from contactkit.train.ndcf_data import load_split

        model, _ = load_model(ckpt)
        trials = [t for t in load_split(data, "test") if int(t.get("rotation", 0)) == 0][:n]
        if trials:
            rel = lambda p: os.path.relpath(p, REPO)  # noqa: E731
            return model, trials, f"trained CPU-preset checkpoint `{rel(ckpt)}` on {len(trials)} test presses of `{rel(data)}`"
    import torch

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    return NdcfModel(NdcfConfig(), n_trials=1).eval(), [_synthetic_trial(rng) for _ in range(n)], (
        "untrained thesis-size model on synthetic cube clouds (no trained checkpoint found: run "
        "`python scripts/results_ndcf.py` first for the accuracy columns)")


def run(quick: bool, workdir: Path) -> dict:
    import torch

    from contactkit.train.ndcf import InferenceConfig, predict
    from contactkit.train.ndcf_eval import score_trial

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    torch.set_flush_denormal(True)  # as a fit or an evaluation runs (contactkit.train.fit.denormals_flushed)
    try:
        model, trials, source = _load(quick)
        has_truth = "mesh_vertices" in trials[0]
        rows = []
        for label, icfg in (("NDCF, coarse-to-fine 64³ meshing (contactkit default)",
                             InferenceConfig(n_partial=1024, steps=100, resolution=64, coarse=4)),
                            ("NDCF, dense 64³ meshing", InferenceConfig(n_partial=1024, steps=100, resolution=64,
                                                                        coarse=1))):
            predict(model, trials[0], icfg)  # warm-up (allocator, marching-cubes import)
            infer, mesh, scores = [], [], []
            for i, trial in enumerate(trials):
                t0 = time.perf_counter()
                pred = predict(model, trial, icfg, rng=i)
                total = time.perf_counter() - t0
                infer.append(pred["infer_s"])
                mesh.append(total - pred["infer_s"])
                if has_truth:
                    scores.append(score_trial(pred, trial, rng=i))
            row = {"method": label, "presses": len(trials), "inference_s": float(np.median(infer)),
                   "meshing_s": float(np.median(mesh)), "total_s": float(np.median(np.add(infer, mesh)))}
            row["under_1s"] = "yes" if row["total_s"] < TARGET_S else "no"
            if scores:
                for key in ("geometry_cd_mm2", "iou", "patch_cd_mm2"):
                    vals = [s[key] for s in scores if s[key] is not None]
                    row[key] = round(float(np.mean(vals)), 4) if vals else ""
            rows.append(row)
        rows.append({"method": "thesis Table 4.2 (NDCF, GPU desktop)", "presses": 298,
                     "inference_s": THESIS_INFER_S, "meshing_s": THESIS_MESH_S,
                     "total_s": THESIS_INFER_S + THESIS_MESH_S, "under_1s": "no",
                     "geometry_cd_mm2": 0.910, "iou": 0.987, "patch_cd_mm2": 22.84})
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    for r in rows:
        for k in ("inference_s", "meshing_s", "total_s"):
            r[k] = round(r[k], 3)
    ours, dense = rows[0], rows[1]
    figures = {"inference_s": ours["inference_s"], "meshing_s": ours["meshing_s"], "total_s": ours["total_s"],
               "under_1s": float(ours["total_s"] < TARGET_S),
               "speedup_vs_thesis": round((THESIS_INFER_S + THESIS_MESH_S) / ours["total_s"], 2),
               "coarse_to_fine_meshing_speedup": round(dense["meshing_s"] / max(ours["meshing_s"], 1e-9), 2)}
    for k in ("geometry_cd_mm2", "iou", "patch_cd_mm2"):
        if isinstance(ours.get(k), float):
            figures[k] = ours[k]
    notes = (__doc__.split("Protocol", 1)[1].split("\n", 1)[1].strip() + "\n\n"
             f"Model and presses: {source}. Times are medians over the presses; `meshing_s` includes the "
             f"contact patch. Target: inference + meshing under {TARGET_S:.0f} s per press on this CPU: "
             f"{'met' if figures['under_1s'] else 'NOT met'} ({ours['total_s']:.3f} s).")
    return {"table": rows, "notes": notes, "figures": figures}


if __name__ == "__main__":  # pragma: no cover - python benchmarks/bench_ndcf.py [--quick]
    res = run("--quick" in sys.argv, Path("."))
    for row in res["table"]:
        print(row)
    print(res["figures"])
