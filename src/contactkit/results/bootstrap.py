"""Paired bootstrap intervals over presses (the difference of two methods scored on the same presses)."""

from __future__ import annotations

import numpy as np


def paired_ci(a: np.ndarray, b: np.ndarray, n_boot: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of a − b over presses and its 95 % bootstrap interval (presses resampled with replacement,
    ``n_boot`` times, from a generator seeded with ``seed``): (mean, low, high)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    if d.ndim != 1 or not len(d):
        raise ValueError(f"paired_ci needs two equal-length 1-d arrays of at least one press, got {d.shape}")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(n_boot, len(d)))].mean(axis=1)
    return float(d.mean()), float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def column(rows: dict[str, dict], keys: list[str], metric: str) -> np.ndarray:
    """One metric of per-press rows (by press key) in the order of ``keys``; NaN where it is None."""
    return np.array([np.nan if rows[k][metric] is None else rows[k][metric] for k in keys], float)
