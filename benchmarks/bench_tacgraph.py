"""One TacGraph update (thesis ch. VI): K = 16 particles, 300 tactile + 500 object points.

Times, on one synthetic noiseless grasp (benchmarks.tacgraph_scene, the box), the first
contact step's ``update`` (h2 + h3 + h4 added to every particle's iSAM2, then relinearised)
in the batched formulation (one CustomFactor per point set), the same with the estimator as it
was before its speed-up (``benchmarks/_legacy_tacgraph.py``, a frozen copy of the grid query,
the factors and the iSAM2 loop; the two alternate, a fresh estimator each time), the same
update with one factor per point (the slow formulation; fewer particles, compared per
particle) and the K ICP fits alone (TacGraph's initialisation, the ICP baseline's whole cost).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from benchmarks.tacgraph_scene import add_mm, grids, make_scene, symmetries
from benchmarks._legacy_tacgraph import LegacyTacGraph, legacy_grid
from contactkit.models.tacgraph import TacGraph, TacGraphConfig, icp, particle_starts

REPEATS = {True: 2, False: 5}  # fresh estimators timed per way (quick, full)

NAME = "tacgraph"
TITLE = "TacGraph: one estimator update at K = 16 (batched factors vs one factor per point vs ICP alone)"


def _estimator(scene, cfg, legacy: bool = False):
    if legacy:
        return LegacyTacGraph(legacy_grid(scene.object_sdf), legacy_grid(scene.env_sdf), scene.object_points, cfg)
    return TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, cfg)


def _time_update(scene, cfg, repeats: int, legacy: bool = False) -> tuple[list, list, float]:
    """Wall and CPU seconds of the first contact step's update (one fresh estimator per repeat),
    and the ADD after it (mm)."""
    times, cpu, add = [], [], float("nan")
    for _ in range(repeats):
        est = _estimator(scene, cfg, legacy)
        est.start(scene.tactile)
        p = scene.pokes[0]
        t, c = time.perf_counter(), time.process_time()
        e = est.update(p.g, p.delta, p.wrench)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        add = add_mm(scene.model_points, scene.X_GO, e.rest_pose, symmetries(scene.name))
    return times, cpu, add


def run(quick: bool, workdir: Path) -> dict:
    repeats = REPEATS[quick]
    per_point_k = 1 if quick else 2
    scene = make_scene("box", n_tactile=300, n_object=500, sdfs=grids("box", 1e-3, 2e-3))
    K = 16
    cfg = TacGraphConfig(particles=K)
    runs = {"today": ([], []), "before": ([], [])}
    for r in range(repeats):  # today's estimator and the old one alternate
        for way in (("today", "before") if r % 2 == 0 else ("before", "today")):
            w, c, add = _time_update(scene, cfg, 1, legacy=way == "before")
            runs[way][0].extend(w)
            runs[way][1].extend(c)
            if way == "today":
                add_b = add
            else:
                add_old = add
    batched, batched_cpu = (float(np.median(x)) for x in runs["today"])
    before, before_cpu = (float(np.median(x)) for x in runs["before"])
    w, c, _ = _time_update(scene, TacGraphConfig(particles=per_point_k, batched=False), 1)
    slow, slow_cpu = w[0], c[0]
    est = TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, TacGraphConfig(particles=K))
    starts = particle_starts(scene.tactile, est.model.mean(0), K, (0, 1, 0))
    icp_times, icp_cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        for X in starts:
            icp(scene.tactile, est.tree, est.model, X)
        icp_times.append(time.perf_counter() - t)
        icp_cpu.append(time.process_time() - c)
    icp_s, icp_c = float(np.median(icp_times)), float(np.median(icp_cpu))
    per_b, per_s = batched / K, slow / per_point_k
    table = [
        {"formulation": "TacGraph, one factor per point set (ours)", "particles": K, "update ms": batched * 1e3,
         "CPU ms": batched_cpu * 1e3, "ms / particle": per_b * 1e3, "<= 50 ms": "yes" if batched <= 0.05 else "no"},
        {"formulation": "TacGraph before the speed-up (frozen copy)", "particles": K, "update ms": before * 1e3,
         "CPU ms": before_cpu * 1e3, "ms / particle": before / K * 1e3, "<= 50 ms": "yes" if before <= 0.05 else "no"},
        {"formulation": "TacGraph, one factor per point", "particles": per_point_k, "update ms": slow * 1e3,
         "CPU ms": slow_cpu * 1e3, "ms / particle": per_s * 1e3, "<= 50 ms": ""},
        {"formulation": "ICP alone (K point-to-point fits, scipy cKDTree)", "particles": K, "update ms": icp_s * 1e3,
         "CPU ms": icp_c * 1e3, "ms / particle": icp_s / K * 1e3, "<= 50 ms": ""},
    ]
    notes = (f"Box 40 x 30 x 60 mm in a parallel grasp; plate with a 15 mm step; grid SDFs at 1 mm (object) and "
             f"2 mm (environment). The timed call is the first poke's `update` after `start` (not timed): 16 "
             f"iSAM2s, each gaining h2 (500 points), h3 and h4 and running up to `iterations` = 4 updates. 'update "
             f"ms' is wall time, 'CPU ms' this process's CPU time over the same call (on a shared machine the wall "
             f"time also holds the waits for a core; the load average is in the line above). Median of "
             f"{repeats} fresh estimators per way, today's and the old one alternating; the old one is "
             f"`benchmarks/_legacy_tacgraph.py` (same answer up to rounding: ADD {add_old:.2f} mm against "
             f"{add_b:.2f} mm today). The per-point row is one run with {per_point_k} particle(s), compared per "
             f"particle (its cost grows linearly in K). ICP: {K} fits of the 300 tactile points to 500 object "
             f"points from the grasp-direction starts. After the update the best particle's ADD is "
             f"{add_b:.2f} mm (one poke; the tests run all five).")
    return {"table": table, "notes": notes,
            "figures": {"update_ms_K16": batched * 1e3, "update_cpu_ms_K16": batched_cpu * 1e3,
                        "update_ms_K16_before": before * 1e3, "speedup": before / batched,
                        "per_point_slowdown": per_s / per_b,
                        "icp_ms_K16": icp_s * 1e3}}
