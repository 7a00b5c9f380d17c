"""Force tracking in closed loop (thesis 5.5.3, Fig. 5.8) for one deformable_rigid checkpoint.

    python scripts/deformable_rigid_force_tracking.py --checkpoint RUN/checkpoint.pt --trials 10 --out DIR
    python scripts/deformable_rigid_force_tracking.py --checkpoint RUN/checkpoint.pt --quick --out DIR

Runs :func:`contactkit.train.force_tracking.run_force_tracking`: per trial, a pivot in the chapter's Drake
scene under the greedy controller (candidate arc distances d scored by the model and the contact QP, the one
whose predicted net table force is closest to ν = m g + 1.5 N executed) and under the fixed-d baseline; writes
``DIR/force_tracking.json`` (per-step true |‖F_env‖ − ν| of every trial and controller, the means and
standard deviations by step) and ``DIR/force_tracking.png`` (Fig. 5.8). ``--quick``: 1 trial, 2 steps, the
smallest sponge (``cells=1``) — a check that the loop runs, not a result. Prints one summary line per
controller.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

QUICK = {"trials": 1, "steps": 2, "cells": 1}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="a deformable_rigid (env=cqp) checkpoint.pt")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--steps", type=int, default=None, help="controller steps per trial (default 15)")
    ap.add_argument("--cells", type=int, default=None, help="sponge tet cells per edge (default: the simulator's, 3)")
    ap.add_argument("--seed", type=int, default=0, help="generation seed of the trials' blocks and starts")
    ap.add_argument("--out", type=Path, required=True, help="folder for force_tracking.json and .png")
    ap.add_argument("--quick", action="store_true", help="1 trial, 2 steps, cells=1")
    ap.add_argument("--verbose", action="store_true", help="print every step")
    args = ap.parse_args(argv)

    import torch

    from contactkit.train.force_tracking import CONTROLLERS, ForceTrackingConfig, run_force_tracking

    torch.set_num_threads(1)
    trials, steps, cells = args.trials, args.steps, args.cells
    if args.quick:
        trials, steps, cells = QUICK["trials"], steps or QUICK["steps"], cells or QUICK["cells"]
    cfg = {"seed": args.seed, "push": {"shapes": ["rectangle"], **({"cells": cells} if cells else {})}}
    if steps:
        cfg["steps"] = steps
    res = run_force_tracking(args.checkpoint, trials=trials, out=args.out, cfg=ForceTrackingConfig.from_mapping(cfg),
                             log=print if args.verbose else None)
    for c in CONTROLLERS:
        mean = [m for m in res["per_step"][c]["mean"][1:] if m is not None]
        print(json.dumps({"controller": c, "trials": trials, "steps": res["steps"],
                          "mean_error_N": sum(mean) / len(mean) if mean else None,
                          "per_step_mean_error_N": res["per_step"][c]["mean"]}), flush=True)
    print(f"wrote {args.out / 'force_tracking.json'} and {args.out / 'force_tracking.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
