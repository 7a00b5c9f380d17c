"""Contact-line labeler (thesis 3.3.3): scans per second at one thread, today's code beside the old one.

Protocol (one run, same scans, same process):

- Scans: ``make_scan`` renders seeded Photoneo-like full-field scans of a
  tool pressed on a table, about 233k finite points each: a 0.5 m x 0.47 m
  table seen from above at 1 mm spacing (a PhoXi export of the whole field of
  view, not a window around the tool), a spatula blade 1-2.5 mm thick, tilted
  8-40 degrees and bent, touching with its whole edge or (30 %) with a corner,
  a quarter of the scans hovering 5-20 mm up, its shaft up to the end
  effector, a cube and a ball out of the band; a z-buffer along the table
  normal (the table under the blade is hidden), 0.3-0.5 mm noise along the
  view, 0.1 mm across, 1 % NaN dropouts, an arbitrary world frame. The truth
  line is the stretch of the edge that touches.
- Ways: ``label_contact_line`` as it is now, and the labeler as it was
  before the speed-up (``benchmarks/_legacy_contact_line.py``, a frozen copy
  kept only here), both with the default ``ContactLineConfig`` and the scan's
  pose. They alternate scan by scan so that load on a shared machine hits
  both alike.
- One thread: the timing runs in a child process started with
  ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS`` = 1
  (numpy's BLAS and scipy read them when they load). Each way labels every
  scan once untimed first (warm-up), then the scans are timed.
- Accuracy: per way, the contact flag against the truth and the mean and
  median endpoint error (``line_error``) over the scans in contact; and the
  largest endpoint distance between the two ways' lines on the same scan
  (``max_diff_mm``), with how many flags differ.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose, transform_points

NAME = "labeler"
TITLE = "Contact-line labeler: 233k-point scans per second at one thread, today's code vs the old one"

SEED = 0
GRID = 1.0e-3
"""Scanner spacing on the table, m (a PhoXi M gives about 0.5-1 mm)."""
TABLE = (-0.25, 0.25, -0.2, 0.27)
"""The scanned table patch in the table frame, m: x0, x1, y0, y1 (about 235k cells at GRID)."""
TARGET_SCANS_PER_S = 10.0


@dataclass
class Scan:
    points_W: np.ndarray  # (N, 3) float64 metres, finite
    X_WE: np.ndarray  # (4, 4)
    line_W: np.ndarray | None  # (2, 3) the touching stretch of the edge, None when hovering


def _cells(x0: float, x1: float, y0: float, y1: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    xs = np.arange(x0, x1, step) + step / 2
    ys = np.arange(y0, y1, step) + step / 2
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return X.ravel(), Y.ravel()


def _top_view(points_T: np.ndarray) -> np.ndarray:
    """The highest point per GRID cell: what a scanner above the table sees."""
    cells = np.floor(points_T[:, :2] / GRID).astype(np.int64)
    order = np.lexsort((-points_T[:, 2], cells[:, 1], cells[:, 0]))
    c = cells[order]
    first = np.r_[True, np.any(c[1:] != c[:-1], axis=1)]
    return points_T[order[first]]


def make_scan(rng: np.random.Generator, contact: bool, partial: bool | None = None) -> Scan:
    """One seeded full-field scan of a spatula pressed on (or hovering over) a table; see the module doc."""
    width = rng.uniform(0.04, 0.08)  # blade width along the edge
    blade_len = 0.06
    thick = rng.uniform(1.0e-3, 2.5e-3)
    tan_tilt = np.tan(np.deg2rad(rng.uniform(8, 40)))
    bend = rng.uniform(0.0, 3.0)  # height += bend * s^2, 1/m
    partial = rng.random() < 0.3 if partial is None else partial
    if partial:  # a rolled tool: a corner stretch touches, the rest of the edge rises off
        seg = rng.uniform(0.015, width)
        a_lo = rng.uniform(-width / 2, width / 2 - seg)
        a_hi, roll = a_lo + seg, np.tan(np.deg2rad(rng.uniform(12, 30)))
    else:
        a_lo, a_hi, roll = -width / 2, width / 2, 0.0
    gap = 0.0 if contact else rng.uniform(5e-3, 20e-3)

    # Table frame T: the table is z = 0, the edge lies along x at y = 0, the blade runs toward +y.
    tx, ty = _cells(*TABLE, GRID)
    parts = [np.stack([tx, ty, np.zeros_like(tx)], axis=1)]
    a, s = _cells(-width / 2, width / 2, 0.0, blade_len, GRID / 2)
    under = gap + s * tan_tilt + bend * s**2 + roll * (np.maximum(0.0, a - a_hi) + np.maximum(0.0, a_lo - a))
    parts.append(np.stack([a, s, under + thick], axis=1))
    top = np.array([0.0, blade_len, gap + blade_len * tan_tilt + bend * blade_len**2 + thick])
    p_E = np.array([0.0, blade_len + 0.05, 0.18])
    axis = p_E - top
    u1 = np.cross(axis, [1.0, 0.0, 0.0])
    u1 /= np.linalg.norm(u1)
    u2 = np.cross(axis / np.linalg.norm(axis), u1)
    t, phi = np.meshgrid(np.linspace(0, 1, 200), np.linspace(0, 2 * np.pi, 40), indexing="ij")
    parts.append((top + t[..., None] * axis + 0.008 * (np.cos(phi)[..., None] * u1 + np.sin(phi)[..., None] * u2))
                 .reshape(-1, 3))
    cx, cy = _cells(-0.20, -0.16, 0.12, 0.16, GRID)  # a 30 mm high box, its top
    parts.append(np.stack([cx, cy, np.full_like(cx, 0.03)], axis=1))
    ball = rng.normal(size=(3000, 3))
    parts.append(0.02 * ball / np.linalg.norm(ball, axis=1, keepdims=True) + [0.15, 0.15, 0.06])
    pts_T = _top_view(np.concatenate(parts))
    pts_T = pts_T + rng.normal(size=pts_T.shape) * [0.1e-3, 0.1e-3, rng.uniform(0.3e-3, 0.5e-3)]
    pts_T = pts_T[rng.random(len(pts_T)) >= 0.01]  # dropouts (a PLY reader drops the NaN rows)

    z_E = -p_E / np.linalg.norm(p_E)  # E: z toward the contact, y along the edge (either way round)
    y_E = np.array([1.0, 0.0, 0.0]) * (1 if rng.random() < 0.5 else -1)
    y_E -= (y_E @ z_E) * z_E
    y_E /= np.linalg.norm(y_E)
    X_TE = make_pose(np.stack([np.cross(y_E, z_E), y_E, z_E], axis=1), p_E)
    X_WT = make_pose(axis_angle_to_matrix(rng.normal(size=3) * 0.5), rng.uniform(-0.5, 0.5, 3))
    line_T = np.array([[a_lo, 0.0, 0.0], [a_hi, 0.0, 0.0]])
    return Scan(points_W=transform_points(X_WT, pts_T), X_WE=X_WT @ X_TE,
                line_W=transform_points(X_WT, line_T) if contact else None)


def make_scans(n: int, seed: int = SEED) -> list[Scan]:
    """n seeded scans, a quarter of them hovering (every fourth)."""
    rng = np.random.default_rng(seed)
    return [make_scan(rng, contact=i % 4 != 3) for i in range(n)]


# --------------------------------------------------------------------------- timing (child process)

THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
WAYS = ("today", "before (baseline)")


def _label_fns() -> dict:
    from benchmarks import _legacy_contact_line as legacy
    from contactkit.pipeline.labelers import label_contact_line

    return {"today": label_contact_line, "before (baseline)": legacy.label_contact_line}


def _as_json(lab) -> dict:
    return {"contact": bool(lab.contact), "n_points": int(lab.n_points),
            "clearance": None if not np.isfinite(lab.clearance) else float(lab.clearance),
            "line_W": None if lab.line_W is None else np.asarray(lab.line_W).tolist()}


def measure(n_scans: int, rounds: int, seed: int = SEED) -> dict:
    """Label ``n_scans`` seeded scans with both ways in this process: warm-up, then ``rounds`` timed rounds.

    Within a round the ways alternate scan by scan (which goes first flips each scan). Returns
    ``{"seconds": {way: [[s per scan] per round]}, "labels": {way: [label dict per scan]},
    "truth": [line or None per scan], "points": [points per scan]}``.
    """
    scans = make_scans(n_scans, seed)
    fns = _label_fns()
    labels = {w: [_as_json(f(s.points_W, s.X_WE)) for s in scans] for w, f in fns.items()}  # warm-up
    seconds = {w: [] for w in fns}
    for _ in range(rounds):
        times = {w: [0.0] * n_scans for w in fns}
        for i, s in enumerate(scans):
            for w in (WAYS if i % 2 == 0 else WAYS[::-1]):
                t = time.perf_counter()
                fns[w](s.points_W, s.X_WE)
                times[w][i] = time.perf_counter() - t
        for w in fns:
            seconds[w].append(times[w])
    return {"seconds": seconds, "labels": labels, "points": [len(s.points_W) for s in scans],
            "truth": [None if s.line_W is None else s.line_W.tolist() for s in scans]}


def _child(n_scans: int, rounds: int, workdir: Path) -> dict:
    """:func:`measure` in a fresh interpreter limited to one BLAS/OpenMP thread."""
    repo = Path(__file__).resolve().parent.parent
    out = Path(workdir) / "labeler_times.json"
    env = {**os.environ, **dict.fromkeys(THREAD_ENV, "1"),
           "PYTHONPATH": os.pathsep.join([str(repo), *filter(None, [os.environ.get("PYTHONPATH")])])}
    code = ("import json, sys; from benchmarks.bench_labeler import measure; "
            "json.dump(measure(int(sys.argv[1]), int(sys.argv[2])), open(sys.argv[3], 'w'))")
    proc = subprocess.run([sys.executable, "-c", code, str(n_scans), str(rounds), str(out)], cwd=repo, env=env,
                          stderr=subprocess.PIPE, text=True)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"benchmark labeler: the timing process failed ({tail[0]})")
    return json.loads(out.read_text())


# --------------------------------------------------------------------------- report


def _accuracy(labels: list[dict], truth: list) -> tuple[int, np.ndarray]:
    """(scans with the right contact flag, endpoint errors in m over the contact scans with a line)."""
    from contactkit.pipeline.labelers import line_error

    right = sum(lab["contact"] == (t is not None) for lab, t in zip(labels, truth))
    errs = [line_error(np.array(lab["line_W"]), np.array(t)) for lab, t in zip(labels, truth)
            if t is not None and lab["line_W"] is not None]
    return right, np.array(errs)


def report(raw: dict, rounds: int) -> dict:
    """The table, notes and figures of a :func:`measure` result."""
    from contactkit.pipeline.labelers import line_error

    n = len(raw["truth"])
    table, figures = [], {}
    rate = {}
    for w in WAYS:
        per_round = raw["seconds"][w]
        rate[w] = n / min(sum(r) for r in per_round)  # the least disturbed round
        per_scan = np.min(np.array(per_round), axis=0)
        right, errs = _accuracy(raw["labels"][w], raw["truth"])
        table.append({"labeler": w, "scans/s (1 thread)": rate[w], "ms/scan (median)": 1e3 * float(np.median(per_scan)),
                      "ms/scan (max)": 1e3 * float(per_scan.max()),
                      "contact flag right": f"{right}/{n}",
                      "mean endpoint error (mm)": 1e3 * float(errs.mean()) if len(errs) else float("nan"),
                      "median (mm)": 1e3 * float(np.median(errs)) if len(errs) else float("nan")})
        key = "today" if w == "today" else "before"
        figures[f"scans_per_s_{key}"] = round(rate[w], 2)
        figures[f"mean_endpoint_error_mm_{key}"] = round(table[-1]["mean endpoint error (mm)"], 3)
    for row in table:
        row["speed vs before"] = rate[row["labeler"]] / rate["before (baseline)"]
    new, old = raw["labels"]["today"], raw["labels"]["before (baseline)"]
    both = [(a, b) for a, b in zip(new, old) if a["line_W"] is not None and b["line_W"] is not None]
    diff = np.array([line_error(np.array(a["line_W"]), np.array(b["line_W"])) for a, b in both]) * 1e3
    cl = np.array([abs(a["clearance"] - b["clearance"]) for a, b in zip(new, old)
                   if a["clearance"] is not None and b["clearance"] is not None]) * 1e3
    figures["speedup"] = round(rate["today"] / rate["before (baseline)"], 2)
    figures["max_line_diff_mm"] = round(float(diff.max()), 4) if len(diff) else 0.0
    figures["mean_line_diff_mm"] = round(float(diff.mean()), 4) if len(diff) else 0.0
    figures["max_clearance_diff_mm"] = round(float(cl.max()), 4) if len(cl) else 0.0
    figures["flags_differ"] = sum(a["contact"] != b["contact"] for a, b in zip(new, old))
    figures["lines_found_differ"] = sum((a["line_W"] is None) != (b["line_W"] is None) for a, b in zip(new, old))
    notes = (
        f"{n} seeded full-field scans (`make_scan`: {min(raw['points']) / 1e3:.1f}k-{max(raw['points']) / 1e3:.1f}k "
        f"finite points, a quarter hovering 5-20 mm up, 30 % corner contacts), default `ContactLineConfig`, the "
        f"scan's pose given. Timed in a child process with {', '.join(THREAD_ENV)} = 1 after one untimed pass; "
        f"{rounds} round{'s' if rounds > 1 else ''}, the two labelers alternating scan by scan; scans/s is the "
        "scans over the least disturbed round's total, ms/scan the per-scan minimum over rounds. The baseline "
        "is the labeler before the speed-up (`benchmarks/_legacy_contact_line.py`, a frozen copy). Labels: "
        f"today's lines lie within {figures['max_line_diff_mm']:.3f} mm (mean endpoint distance, at most; "
        f"{figures['mean_line_diff_mm']:.4f} mm on average) of the baseline's on the same scans, the clearance "
        f"within {figures['max_clearance_diff_mm']:.3f} mm, {figures['flags_differ']} contact flags differ. "
        f"Target: >= {TARGET_SCANS_PER_S:g} scans/s at one thread. What changed: docs/labelers.md, \"Speed\".")
    return {"table": table, "notes": notes, "figures": figures}


def run(quick: bool, workdir: Path) -> dict:
    n_scans, rounds = (8, 1) if quick else (40, 3)
    return report(_child(n_scans, rounds, Path(workdir)), rounds)
