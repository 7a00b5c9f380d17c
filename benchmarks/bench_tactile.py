"""Simulated GelSight lab (thesis ch. VI): one tactile frame, both sensors, today's renderer beside the old one.

Protocol (one run, same scenes, same process):

- Scenes: for each of three objects (cylinder, rectangle, wrench) a lab grasp drawn by
  ``_Lab.sample_grasp`` (seed 0) and an in-hand motion of 0.3 mm and about 0.02 rad, so that the
  markers move; the gels at the grasp's width.
- A frame is what ``write_tactile_episode`` does per stamp: for both sensors the penetration depth
  (ray casting through open3d), the marker shift and the image (smoothing, normals, three-light
  shading, the warped marker texture, flicker and noise). Today's code is
  ``contactkit.sim.tactile``; the baseline is the renderer as it was before the speed-up
  (``benchmarks/_legacy_tactile_render.py``, a frozen copy kept only here). The two alternate
  frame by frame so that load on a shared machine hits both alike; each is run once untimed first.
- Agreement: the largest depth difference (m) and how many image values (of all pixels x 3
  channels) differ, by how much, with the same noise draws.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

NAME = "tactile"
TITLE = "Simulated GelSight frame (both sensors): today's renderer vs the old one"

OBJECTS = ("cylinder", "rectangle", "wrench")


def _scenes(size: tuple[int, int]):
    from contactkit.geometry.transforms import axis_angle_to_matrix
    from contactkit.sim import tactile as T
    from contactkit.sim.gelsight_render import make_texture

    W, H = size
    cfg = T.TactileConfig(image_size=size)
    out = []
    for obj in OBJECTS:
        rng = np.random.default_rng(0)
        lab = T._Lab(cfg, obj, rng)
        grasp = lab.sample_grasp()
        gcal = lab.cal["gelsight"]
        px_m = (gcal["left"]["gel_size_m"][0] / W, gcal["left"]["gel_size_m"][1] / H)
        textures = {s: make_texture(rng, W, H, marker_spacing_px=20.0 * W / 320, marker_sigma_px=2.2 * W / 320)
                    for s in ("left", "right")}
        motion = np.eye(4)
        motion[:3, :3] = axis_angle_to_matrix(np.array([0.01, -0.015, 0.01]))
        motion[:3, 3] = [3e-4, -1e-4, 5e-5]
        out.append((lab, grasp, px_m, textures, motion, cfg.smooth_sigma_m / px_m[0], cfg.noise_std))
    return out


def _frame(scene, depth_fn, shift_fn, render_fn, seed: int):
    """One stamp's two images; returns (depths, images, seconds in depth, seconds in shift + render)."""
    from contactkit.sim.tactile import gel_poses_P

    lab, grasp, px_m, textures, motion, sigma_px, noise = scene
    gels = gel_poses_P(lab.cal, grasp.width)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    dep = {s: depth_fn(lab.obj_caster, grasp.o_r, gels[s], lab.pix_G[s]) for s in gels}
    t1 = time.perf_counter()
    img = {s: render_fn(textures[s], dep[s], shift_fn(lab, s, gels[s], motion, dep[s], px_m), px_m, sigma_px, rng,
                        noise) for s in gels}
    return dep, img, t1 - t0, time.perf_counter() - t1


def _compare(size: tuple[int, int], repeats: int) -> dict:
    from benchmarks import _legacy_tactile_render as old
    from contactkit.sim import tactile as T

    ways = {"today": (T.penetration_depth, T._marker_shift, T._render),
            "before": (old.penetration_depth, old.marker_shift, old.render)}
    scenes = _scenes(size)
    times = {w: {"depth": [], "image": []} for w in ways}
    depth_diff, differing, worst, values = 0.0, 0, 0, 0
    for i, scene in enumerate(scenes):
        out = {w: _frame(scene, *fns, seed=i) for w, fns in ways.items()}  # warm-up, and the agreement
        for s in ("left", "right"):
            depth_diff = max(depth_diff, float(np.abs(out["today"][0][s] - out["before"][0][s]).max()))
            d = np.abs(out["today"][1][s].astype(int) - out["before"][1][s].astype(int))
            differing += int((d > 0).sum())
            worst = max(worst, int(d.max()))
            values += d.size
        for r in range(repeats):
            for w in (("today", "before") if r % 2 == 0 else ("before", "today")):
                _, _, td, ti = _frame(scene, *ways[w], seed=i)
                times[w]["depth"].append(td)
                times[w]["image"].append(ti)
    med = {w: {k: float(np.median(v)) for k, v in t.items()} for w, t in times.items()}
    return {"med": med, "depth_diff": depth_diff, "differing": differing, "worst": worst, "values": values}


def run(quick: bool, workdir: Path) -> dict:
    repeats = 2 if quick else 8
    table, figures, agree = [], {}, []
    for size in ((320, 240), (160, 120)):
        r = _compare(size, repeats)
        tag = f"{size[0]}x{size[1]}"
        total = {w: m["depth"] + m["image"] for w, m in r["med"].items()}
        for w, label in (("before", "before (one ray per pixel, per-pixel vectors)"), ("today", "today")):
            m = r["med"][w]
            table.append({"size": tag, "renderer": label, "frame ms": total[w] * 1e3, "depth ms": m["depth"] * 1e3,
                          "shift + image ms": m["image"] * 1e3,
                          "speed-up": f"{total['before'] / total[w]:.2f}x"})
        figures[f"frame_ms_{size[0]}"] = total["today"] * 1e3
        figures[f"frame_ms_{size[0]}_before"] = total["before"] * 1e3
        agree.append(f"at {tag} the depths differ by at most {r['depth_diff']:.1e} m and {r['differing']} of "
                     f"{r['values']} image values differ (by at most {r['worst']} grey level)")
    notes = (f"One frame = both sensors' penetration depth, marker shift and image at a grasp of each of "
             f"{', '.join(OBJECTS)} (lab seed 0; the markers moved by 0.3 mm and about 0.02 rad); median of "
             f"{repeats} frames per object per renderer, the renderers alternating frame by frame after one untimed "
             f"frame each. Baseline: the renderer before the speed-up (`benchmarks/_legacy_tactile_render.py`, "
             f"frozen). Same noise draws for both: {'; '.join(agree)}.")
    return {"table": table, "notes": notes, "figures": figures}
