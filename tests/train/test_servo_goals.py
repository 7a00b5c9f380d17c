"""Closed-loop goal trajectories are the same in every Python process (reproducible results docs)."""

import os
import subprocess
import sys

import numpy as np

from contactkit.train.servo_eval import goal_rng

SNIPPET = ("from contactkit.train.servo_eval import goal_rng; "
           "print(goal_rng(0, 1, 'tilted', 'spatula_d').integers(1 << 30))")


def test_goal_rng_does_not_depend_on_the_process_hash_seed():
    seen = set()
    for hash_seed in ("1", "2"):
        out = subprocess.run([sys.executable, "-c", SNIPPET], capture_output=True, text=True, check=True,
                             env={**os.environ, "PYTHONHASHSEED": hash_seed})
        seen.add(int(out.stdout))
    assert len(seen) == 1
    assert seen == {int(goal_rng(0, 1, "tilted", "spatula_d").integers(1 << 30))}


def test_goal_rng_separates_tools_runs_and_kinds():
    draws = {goal_rng(0, r, k, t).integers(1 << 30) for r in (0, 1) for k in ("straight", "tilted")
             for t in ("spatula_a", "spatula_d")}
    assert len(draws) == 8
    assert isinstance(goal_rng(0, 0, "tilted", "spatula_a"), np.random.Generator)
