"""One TacGraph update (thesis ch. VI): K = 16 particles, 300 tactile + 500 object points.

Times, on one synthetic noiseless grasp (benchmarks.tacgraph_scene, the box), the first
contact step's ``update`` (h2 + h3 + h4 added to every particle's iSAM2, then relinearised)
in the batched formulation (one CustomFactor per point set), the same update with one
factor per point (the slow formulation; fewer particles, compared per particle) and the
K ICP fits alone (TacGraph's initialisation, the ICP baseline's whole cost).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from benchmarks.tacgraph_scene import add_mm, grids, make_scene, symmetries
from contactkit.models.tacgraph import TacGraph, TacGraphConfig, icp, particle_starts

NAME = "tacgraph"
TITLE = "TacGraph: one estimator update at K = 16 (batched factors vs one factor per point vs ICP alone)"


def _time_update(scene, cfg, repeats: int) -> tuple[float, float]:
    """Median seconds of the first contact step's update, and the ADD after it (mm)."""
    times, add = [], float("nan")
    for _ in range(repeats):
        est = TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, cfg)
        est.start(scene.tactile)
        p = scene.pokes[0]
        t = time.perf_counter()
        e = est.update(p.g, p.delta, p.wrench)
        times.append(time.perf_counter() - t)
        add = add_mm(scene.model_points, scene.X_GO, e.rest_pose, symmetries(scene.name))
    return float(np.median(times)), add


def run(quick: bool, workdir: Path) -> dict:
    repeats = 2 if quick else 5
    per_point_k = 1 if quick else 2
    scene = make_scene("box", n_tactile=300, n_object=500, sdfs=grids("box", 1e-3, 2e-3))
    K = 16
    batched, add_b = _time_update(scene, TacGraphConfig(particles=K), repeats)
    slow, _ = _time_update(scene, TacGraphConfig(particles=per_point_k, batched=False), 1)
    est = TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, TacGraphConfig(particles=K))
    starts = particle_starts(scene.tactile, est.model.mean(0), K, (0, 1, 0))
    icp_times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for X in starts:
            icp(scene.tactile, est.tree, est.model, X)
        icp_times.append(time.perf_counter() - t)
    icp_s = float(np.median(icp_times))
    per_b, per_s = batched / K, slow / per_point_k
    table = [
        {"formulation": "TacGraph, one factor per point set (ours)", "particles": K, "update ms": batched * 1e3,
         "ms / particle": per_b * 1e3, "<= 50 ms": "yes" if batched <= 0.05 else "no"},
        {"formulation": "TacGraph, one factor per point", "particles": per_point_k, "update ms": slow * 1e3,
         "ms / particle": per_s * 1e3, "<= 50 ms": ""},
        {"formulation": "ICP alone (K point-to-point fits, scipy cKDTree)", "particles": K, "update ms": icp_s * 1e3,
         "ms / particle": icp_s / K * 1e3, "<= 50 ms": ""},
    ]
    notes = (f"Box 40 x 30 x 60 mm in a parallel grasp; plate with a 15 mm step; grid SDFs at 1 mm (object) and "
             f"2 mm (environment). The timed call is the first poke's `update` after `start` (not timed): 16 "
             f"iSAM2s, each gaining h2 (500 points), h3 and h4 and running `iterations` = 4 updates. Median of "
             f"{repeats} fresh estimators; the per-point row is one run with {per_point_k} particle(s), compared per "
             f"particle (its cost grows linearly in K). ICP: {K} fits of the 300 tactile points to 500 object "
             f"points from the grasp-direction starts. After the update the best particle's ADD is "
             f"{add_b:.2f} mm (one poke; the tests run all five).")
    return {"table": table, "notes": notes,
            "figures": {"update_ms_K16": batched * 1e3, "per_point_slowdown": per_s / per_b,
                        "icp_ms_K16": icp_s * 1e3}}
