"""``contactkit estimate tacgraph``: run the chapter VI estimator on one recorded poke episode.

The input is one sample of the ``tacgraph`` dataset kind (docs/tactile.md), given as
``OUT/datasets/tacgraph/<episode_id>``: that sample already holds what the estimator needs and the episode
store does not in one place (the frames with their gel calibration at each opening, the gripper poses in P,
the scene cloud, both meshes and the environment's pose). The three tactile models are exported model
directories or registry references, run through the serve runtime's onnxruntime runners (no torch). Frames:
the first grasp's first frame is t = 0 (the tactile cloud from ``tactile_depth`` on both sensors, the visual
cloud unless ``--tactile-only``); every later frame of that grasp is one step (δ_t from
``tactile_displacement``, w_t and b_t from ``tactile_wrench``). The grid SDFs are built from the sample's
meshes (open3d, offline), or loaded from ``--sdf-dir`` where an earlier run saved them. The inputs are built
by :mod:`contactkit.models.tacgraph_episode`, which the results page (docs/results/tacgraph.md) runs too.
"""

from __future__ import annotations

import json
from pathlib import Path

from contactkit.cli.verbs import FromEnv, Verb, arg


def _models(refs, args):
    from contactkit.errors import ContactkitError
    from contactkit.serve import load

    runners = []
    for ref, family in zip(refs, ("tactile_depth", "tactile_displacement", "tactile_wrench")):
        r = load(ref, registry=args.registry, token=args.token, cache_dir=args.cache, backend="onnx")
        got = r.config.get("family")
        if got != family:
            raise ContactkitError(f"--models: {ref} is a {got} model; give DEPTH DISP WRENCH in that order "
                                  f"({family} expected here)")
        runners.append(r)
    return runners


def estimate_tacgraph(args) -> int:
    """Run TacGraph on one poke episode: contactkit estimate tacgraph DATASET/<episode> --models DEPTH DISP WRENCH"""
    import numpy as np

    from contactkit.datasets.shards import read_manifest
    from contactkit.datasets.viz import read_sample
    from contactkit.errors import ContactkitError
    from contactkit.models.tacgraph import TacGraph, TacGraphConfig
    from contactkit.models.tacgraph_episode import episode_geometry, episode_inputs
    from contactkit.serve.family_tacgraph import estimate_outputs

    sample_path = Path(args.sample)
    dataset, episode = sample_path.parent, sample_path.name
    kind = read_manifest(dataset).get("kind")
    if kind != "tacgraph":
        raise ContactkitError(f"{dataset}: a {kind} dataset; give a sample of the tacgraph kind "
                              "(OUT/datasets/tacgraph/<episode_id>)")
    s, _ = read_sample(dataset, episode, 0)
    depth, disp, wrench = _models(args.models, args)
    inp = episode_inputs(s, episode, depth, disp, wrench)
    tactile, frames, n = inp.tactile, inp.frames, len(inp.frames)
    visual = None if args.tactile_only or not len(inp.visual) else inp.visual
    object_sdf, env_sdf, points = episode_geometry(s, Path(args.sdf_dir) if args.sdf_dir else None)

    tg = TacGraph(object_sdf, env_sdf, points, TacGraphConfig(particles=args.particles))
    est = tg.start(tactile, visual)  # one line when neither sensor shows contact and there is no vision
    t0 = inp.t0
    print(f"{episode}: t0 = frame {t0}, {len(tactile)} tactile + {0 if visual is None else len(visual)} visual "
          f"points, {n} steps, K = {args.particles}")
    rows = []
    for i, t in enumerate(frames):
        est = tg.update(inp.g[i], inp.deltas[i], inp.wrenches[i], bool(inp.contact[i]))
        X = est.poses[-1]
        c, f = est.contacts[-1], est.forces[-1]
        cs = "-" if c is None else "[" + ", ".join(f"{1e3 * x:.1f}" for x in c) + "] mm"
        fs = "-" if f is None else "[" + ", ".join(f"{x:.2f}" for x in f) + "] N"
        print(f"step {i + 1:3d} frame {t:4d}  X_WO t [{', '.join(f'{1e3 * x:.1f}' for x in X[:3, 3])}] mm  "
              f"contact {cs}  force {fs}  best weight {float(est.weights[est.best]):.3f}")
        rows.append({"step": i + 1, "frame": int(t), "X_WO": X.tolist(),
                     "contact_point": None if c is None else c.tolist(), "force": None if f is None else f.tolist(),
                     "best_weight": float(est.weights[est.best])})
    if args.out:
        out = estimate_outputs(est)
        err_mm = float(np.linalg.norm(out["rest_pose"][:3, 3] - np.asarray(s["o_r"])[:3, 3]) * 1e3)
        doc = {"episode": episode, "dataset": str(dataset), "t0_frame": t0, "particles": args.particles,
               "tactile_only": bool(args.tactile_only or visual is None), "models": list(args.models),
               "tactile_points": len(tactile), "visual_points": 0 if visual is None else len(visual),
               "rest_pose": out["rest_pose"].tolist(), "rest_translation_error_mm": err_mm,
               "H": out["H"].tolist(), "weights": out["weights"].tolist(), "steps": rows}
        Path(args.out).write_text(json.dumps(doc, indent=1))
        print(f"wrote {args.out}")
    return 0


VERBS = [
    Verb("estimate", "tacgraph", estimate_tacgraph, args=(
        arg("sample", help="a tacgraph dataset sample: OUT/datasets/tacgraph/<episode_id>"),
        arg("--models", nargs=3, required=True, metavar=("DEPTH", "DISP", "WRENCH"),
            help="the tactile_depth, tactile_displacement and tactile_wrench models: exported directories "
                 "or registry references (name@alias)"),
        arg("--particles", type=int, default=16, help="K, rest-pose particles"),
        arg("--tactile-only", action="store_true", help="ignore the scene camera's cloud"),
        arg("--out", default=None, help="write the estimates as JSON here"),
        arg("--sdf-dir", default=None, help="save and reuse the meshes' grid SDFs here"),
        arg("--registry", default=None, help="store for registry references (default $CONTACTKIT_REGISTRY)"),
        arg("--token", default=FromEnv("CONTACTKIT_TOKEN"), help="bearer token for an http(s) registry"),
        arg("--cache", default=None, help="pull cache directory (default $CONTACTKIT_CACHE)"),
    )),
]
