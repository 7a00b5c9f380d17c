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
