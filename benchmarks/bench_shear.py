"""Shear stage throughput: Farneback and the fast flow against the 25 Hz GelSight rate (thesis 7.3.1.1).

The shear stage runs once per tactile frame of every episode, so its cost
per frame decides whether shear fields can be computed on the robot PC at
the sensor's rate and how long a re-label of a data set takes. This
benchmark generates tactile episodes with ``contactkit.sim.gelsight``
(320x240 marker frames, mp4v), decodes them once into memory and times the
stage's per-frame work — grey conversion, dense flow against the base frame
(with the grasp-change resets), mean pooling to 13 x 18 — with OpenCV held
to **one thread** (``cv2.setNumThreads(1)``), so the rates are frames per
second per core. Each method runs on the same frames; the best of the
repeats counts.

Baselines, in the same run: the sensor rate (25 frames/s: "x realtime" is
fps / 25) and the thesis' method (Farneback ``(0.5, 3, 15, 3, 5, 1.2, 0)``):
"vs Farneback" is the speed-up of each method over it. Each row also gives
the method's pooled end-point error against the generator's true
displacement (mean over frames and cells, px), so speed is never read
without accuracy. Target of the issue: >= 300 fps per core on the fast path.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

NAME = "shear"
TITLE = "Shear fields per core: Farneback vs DIS against the 25 Hz sensor rate"

SENSOR_HZ = 25.0
METHODS = (("farneback", {}), ("dis", {"dis_preset": "fast"}), ("dis", {"dis_preset": "ultrafast"}))


def _frames(workdir: Path, episodes: int, duration_s: float):
    from contactkit.pipeline.shear import grasp_state_at
    from contactkit.pipeline.sources.gelsight import iter_video_frames, read_frame_times
    from contactkit.sim.gelsight import GelsightSceneConfig, generate_gelsight_episodes

    out = []
    for ep in generate_gelsight_episodes(workdir / "raw", episodes, seed=0,
                                         config=GelsightSceneConfig(duration_s=duration_s)):
        for side in ("left", "right"):
            truth = np.load(ep / "truth" / f"gelsight_{side}.npz")
            t = read_frame_times(ep / "gelsight" / f"{side}.csv")
            frames = list(iter_video_frames(ep / "gelsight" / f"{side}.mp4"))
            out.append((frames, grasp_state_at(t, truth["t"], truth["grasped"]), truth["shear"]))
    return out


def measure(workdir: Path, episodes: int, duration_s: float, repeats: int) -> dict:
    """Time and score every method on the same generated frames; the benchmark's result dict."""
    import cv2

    from contactkit.pipeline.shear import ShearConfig, iter_shear

    data = _frames(Path(workdir), episodes, duration_s)
    n = sum(len(f) for f, _, _ in data)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    rows, fig = [], {}
    try:
        for method, extra in METHODS:
            cfg = ShearConfig(method=method, **extra)
            best = float("inf")
            errors = []
            for rep in range(repeats):
                t0 = time.perf_counter()
                fields = [np.stack(list(iter_shear(frames, states, cfg))) for frames, states, _ in data]
                best = min(best, time.perf_counter() - t0)
                if rep == 0:
                    errors = [np.linalg.norm(f - truth, axis=-1).mean() for f, (_, _, truth) in zip(fields, data)]
            label = method if method == "farneback" else f"dis ({extra['dis_preset']})"
            fps = n / best
            rows.append({"method": label, "frames": n, "fps/core": round(fps, 1),
                         "x realtime (25 Hz)": round(fps / SENSOR_HZ, 1),
                         "ms/frame": round(1e3 / fps, 2), "mean EPE px": round(float(np.mean(errors)), 3)})
            key = label.replace(" (", "_").rstrip(")")
            fig[f"{key}_fps"] = round(fps, 1)
            fig[f"{key}_epe_px"] = round(float(np.mean(errors)), 4)
    finally:
        cv2.setNumThreads(threads)
    base = rows[0]["fps/core"]
    for r in rows:
        r["vs Farneback"] = round(r["fps/core"] / base, 2)
    fig["dis_fast_speedup"] = rows[1]["vs Farneback"]
    fig["fast_path_target_fps"] = 300.0
    notes = (f"{episodes} generated episode(s) of {duration_s:g} s, both sensors: {n} frames of 320x240 "
             "(mp4v-decoded, noisy markers, grasp/release/re-grasp resets), in memory. Per frame: grey, "
             "flow against the base frame, mean pooling to 13 x 18. OpenCV at 1 thread; best of "
             f"{repeats} repeat(s). Baselines: the 25 Hz sensor rate (x realtime) and Farneback with the "
             "thesis parameters (vs Farneback). EPE: pooled field vs the generator's true displacement, "
             "mean over frames and cells. The fast-path target is 300 fps per core.")
    return {"table": rows, "notes": notes, "figures": fig}


def run(quick: bool, workdir: Path) -> dict:
    if quick:
        return measure(workdir, episodes=1, duration_s=2.0, repeats=2)
    return measure(workdir, episodes=3, duration_s=3.2, repeats=3)
