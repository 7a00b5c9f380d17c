"""``contactkit estimate tacgraph``: run the chapter VI estimator on one recorded poke episode.

The input is one sample of the ``tacgraph`` dataset kind (docs/tactile.md), given as
``OUT/datasets/tacgraph/<episode_id>``: that sample already holds what the estimator needs and the episode
store does not in one place (the frames with their gel calibration at each opening, the gripper poses in P,
the scene cloud, both meshes and the environment's pose). The three tactile models are exported model
directories or registry references, run through the serve runtime's onnxruntime runners (no torch). Frames:
the first grasp's first frame is t = 0 (the tactile cloud from ``tactile_depth`` on both sensors, the visual
cloud unless ``--tactile-only``); every later frame of that grasp is one step (δ_t from
``tactile_displacement``, w_t and b_t from ``tactile_wrench``). The grid SDFs are built from the sample's
meshes (open3d, offline), or loaded from ``--sdf-dir`` where an earlier run saved them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from contactkit.cli.verbs import FromEnv, Verb, arg

OBJECT_SPACING_M = 1e-3
ENV_SPACING_M = 2e-3
OBJECT_POINTS = 500
BATCH = 64  # the tactile families' largest predict batch


def _grid(vertices, faces, spacing: float, sdf_dir: Path | None, what: str):
    """A grid SDF of a mesh: loaded from ``sdf_dir`` when a run saved the same mesh there, else built."""
    import numpy as np

    from contactkit.geometry.grid_sdf import GridSDF

    h = hashlib.sha256(np.ascontiguousarray(vertices, "<f8").tobytes())
    h.update(np.ascontiguousarray(faces, "<i8").tobytes())
    h.update(repr(spacing).encode())
    path = None if sdf_dir is None else sdf_dir / f"{what}-{h.hexdigest()[:16]}.npz"
    if path is not None and path.is_file():
        return GridSDF.load(path)
    grid = GridSDF.from_mesh(vertices, faces, spacing=spacing, padding=0.01, source=f"{what} sha256 {h.hexdigest()}")
    if path is not None:
        sdf_dir.mkdir(parents=True, exist_ok=True)
        grid.save(path)
    return grid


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


def _batched(runner, inputs: dict, n: int) -> dict:
    import numpy as np

    outs = [runner.run("rollout", {k: v[i:i + BATCH] for k, v in inputs.items()}) for i in range(0, n, BATCH)]
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def estimate_tacgraph(args) -> int:
    """Run TacGraph on one poke episode: contactkit estimate tacgraph DATASET/<episode> --models DEPTH DISP WRENCH"""
    import numpy as np

    from contactkit.datasets.shards import read_manifest
    from contactkit.datasets.viz import read_sample
    from contactkit.errors import ContactkitError
    from contactkit.geometry.sdf import sample_surface
    from contactkit.models.tacgraph import TacGraph, TacGraphConfig
    from contactkit.serve.family_tacgraph import estimate_outputs

    sample_path = Path(args.sample)
    dataset, episode = sample_path.parent, sample_path.name
    kind = read_manifest(dataset).get("kind")
    if kind != "tacgraph":
        raise ContactkitError(f"{dataset}: a {kind} dataset; give a sample of the tacgraph kind "
                              "(OUT/datasets/tacgraph/<episode_id>)")
    s, _ = read_sample(dataset, episode, 0)
    depth, disp, wrench = _models(args.models, args)

    grasped = np.asarray(s["grasped"], bool)
    if not grasped.any():
        raise ContactkitError(f"{episode}: the gripper never holds the object")
    t0 = int(np.flatnonzero(grasped)[0])
    end = t0 + (int(np.flatnonzero(~grasped[t0:])[0]) if (~grasped[t0:]).any() else len(grasped) - t0)
    frames = np.arange(t0 + 1, end)
    g = np.asarray(s["g"], np.float64)

    clouds = []
    for k, side in enumerate(("left", "right")):
        out = depth.run("rollout", {"image": s[f"images_{side}"][t0:t0 + 1], "reference": s[f"reference_{side}"][None],
                                    "X_PG": s["X_PG"][t0:t0 + 1, k], "gel_size_m": s["gel_size_m"][None, k],
                                    "image_axes_G": s["image_axes_G"][None, k]})
        clouds.append(np.asarray(out["points"], np.float64).reshape(-1, 3))
    tactile = np.vstack(clouds)
    visual = None
    if not args.tactile_only and len(s["visual_points"]):
        P_W = np.asarray(s["visual_points"], np.float64)
        G0 = np.linalg.inv(g[t0])
        visual = P_W @ G0[:3, :3].T + G0[:3, 3]

    n = len(frames)
    images = {"image_left": s["images_left"][frames], "image_right": s["images_right"][frames],
              "reference_left": np.repeat(s["reference_left"][None], n, 0),
              "reference_right": np.repeat(s["reference_right"][None], n, 0)}
    deltas = _batched(disp, images, n)["delta_T"] if n else np.zeros((0, 4, 4))
    w_out = _batched(wrench, images, n) if n else {"wrench": np.zeros((0, 6)), "contact": np.zeros(0, bool)}

    sdf_dir = Path(args.sdf_dir) if args.sdf_dir else None
    obj_v, obj_f = np.asarray(s["object_vertices"], np.float64), np.asarray(s["object_faces"], np.int64)
    X_WN = np.asarray(s["X_WN"], np.float64)
    env_v = np.asarray(s["environment_vertices"], np.float64) @ X_WN[:3, :3].T + X_WN[:3, 3]
    object_sdf = _grid(obj_v, obj_f, OBJECT_SPACING_M, sdf_dir, "object")
    env_sdf = _grid(env_v, np.asarray(s["environment_faces"], np.int64), ENV_SPACING_M, sdf_dir, "environment")
    points, _ = sample_surface(obj_v, obj_f, OBJECT_POINTS, 0)

    tg = TacGraph(object_sdf, env_sdf, points, TacGraphConfig(particles=args.particles))
    est = tg.start(tactile, visual)  # one line when neither sensor shows contact and there is no vision
    print(f"{episode}: t0 = frame {t0}, {len(tactile)} tactile + {0 if visual is None else len(visual)} visual "
          f"points, {n} steps, K = {args.particles}")
    rows = []
    for i, t in enumerate(frames):
        est = tg.update(g[t], deltas[i], w_out["wrench"][i], bool(w_out["contact"][i]))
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
