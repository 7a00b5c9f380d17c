"""Solve rate of the relaxed contact QP (thesis Eq. 5.7, :mod:`contactkit.models.cqp`).

One run times three ways of solving the same seeded steps: our
:class:`ContactQP` with one Clarabel solver per contact count that is updated
and re-solved (the default), the same with a Clarabel solver built for every
step (``reuse=False``, the baseline), and :func:`solve_exact`, the
active-set reference. The steps are Table 5.1-sized blocks resting on one or
two corners, pushed at a point of their boundary with a random tool force.
The ways are interleaved in rounds so that load on a shared machine hits them
alike; read the ratios. Every step's Clarabel answers are also compared with
the reference (the ``max_err_N`` figure), so a fast wrong solver shows.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from contactkit.models.cqp import ContactQP, CqpConfig, CqpStatus, build_step, solve_exact

NAME = "cqp"
TITLE = "Relaxed contact QP (Eq. 5.7): Clarabel updated in place vs built per step vs the exact reference"

SEED = 0


def make_steps(n: int, seed: int = SEED) -> list:
    """n seeded steps: a w x h box, flat on two corners or tipped onto one, pushed with a random force."""
    rng = np.random.default_rng(seed)
    steps = []
    for _ in range(n):
        w, h = rng.uniform(0.05, 0.1), rng.uniform(0.08, 0.15)
        V = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
        theta = 0.0 if rng.random() < 0.5 else rng.uniform(0.05, 0.35)
        c, s = np.cos(theta), np.sin(theta)
        z_W = (np.array([[c, s], [-s, c]]) @ V.T)[1]
        low = z_W.min()
        q = np.array([rng.uniform(-0.1, 0.1), -low + rng.uniform(-2e-4, 3e-4), theta])
        p_tool = q[:2] + np.array([-w / 2, rng.uniform(-h / 3, h / 3)])
        f_tool = np.array([rng.uniform(0.2, 3.0), rng.uniform(-2.0, 0.5)])
        steps.append(build_step(q, V, rng.uniform(-0.005, 0.005, 2), rng.uniform(0.3, 0.43),
                                0.2 + 0.6 * rng.beta(2, 5), p_tool, f_tool))
    return steps


def run(quick: bool, workdir: Path) -> dict:
    n, rounds = (200, 3) if quick else (1000, 5)
    steps = make_steps(n)
    ways = {"clarabel, updated in place": ContactQP(),
            "clarabel, built per step": ContactQP(CqpConfig(reuse=False))}
    seconds = {name: 0.0 for name in [*ways, "exact active-set reference"]}
    results: dict[str, list] = {}
    for _ in range(rounds):
        for name, qp in ways.items():
            t = time.perf_counter()
            results[name] = [qp.solve(s) for s in steps]
            seconds[name] += time.perf_counter() - t
        t = time.perf_counter()
        exact = [solve_exact(s) for s in steps]
        seconds["exact active-set reference"] += time.perf_counter() - t
    base = seconds["clarabel, built per step"]
    table, figures = [], {}
    for name, sec in seconds.items():
        row = {"solver": name, "solves/s": rounds * n / sec, "us/solve": sec / (rounds * n) * 1e6,
               "speed vs built per step": base / sec}
        if name in results:
            errs = [max(np.abs(a.f_W_contacts - b.f_W_contacts).max(), np.abs(a.f_W_tool_hat - b.f_W_tool_hat).max())
                    for a, b in zip(results[name], exact) if b.status is CqpStatus.SOLVED]
            row["max |err| vs exact (N)"] = float(max(errs))
            row["solved"] = sum(r.status is CqpStatus.SOLVED for r in results[name])
        table.append(row)
    figures["reuse_speedup"] = base / seconds["clarabel, updated in place"]
    figures["reuse_solves_per_s"] = rounds * n / seconds["clarabel, updated in place"]
    figures["max_err_N"] = max(r["max |err| vs exact (N)"] for r in table if "solved" in r)
    notes = (f"{n} seeded steps (boxes of Table 5.1 size on one or two corners), {rounds} interleaved rounds; "
             "each solve includes building the Clarabel update data from the step (not `build_step`). "
             "Tolerances: `CqpConfig.tol` = 1e-11. Built per step is the baseline: one "
             "`clarabel.DefaultSolver` per step, as a caller without the cache would do.")
    return {"table": table, "notes": notes, "figures": figures}
