#!/usr/bin/env python
"""Closed-loop servoing IoU of several contact-dynamics runs on the same goals.

    python scripts/contact_dynamics_closed_loop.py --data OUT/datasets/contact_dynamics \\
        [--kinds tilted] [--tools spatula_a spatula_d] [--runs 5] [--max-steps 20] RUN...

The closed loop of docs/results/contact_dynamics.md (``contactkit.train.servo_eval``) for any set of run
folders (each with ``checkpoint.pt``), with the results script's settings for the cpu preset by default.
Every run faces the same scripted goal trajectories. Prints one JSON line per (run, tool, trajectory).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--data", required=True, help="the shards the runs trained on (their observation settings)")
    ap.add_argument("--kinds", nargs="+", default=["straight", "tilted"], choices=["straight", "tilted"])
    ap.add_argument("--tools", nargs="+", default=["spatula_a", "spatula_d"])
    ap.add_argument("--runs", type=int, default=5, help="goal trajectories per tool and kind")
    ap.add_argument("--max-steps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("run_dirs", nargs="+", help="run folders holding checkpoint.pt; 'rigid' for the baseline")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from contactkit.datasets.contact_dynamics import ContactDynamicsDataConfig
    from contactkit.train.checkpoint import load_model
    from contactkit.train.servo_eval import ServoConfig, evaluate_closed_loop

    manifest = json.loads((Path(args.data) / "manifest.json").read_text())
    data_cfg = ContactDynamicsDataConfig.from_mapping(manifest["provenance"]["config"]["samples"])
    models = {}
    for run in args.run_dirs:
        if run == "rigid":
            models[run] = "rigid"
            continue
        models[run], _ = load_model(Path(run) / "checkpoint.pt")
    res = evaluate_closed_loop(models, tools=args.tools, kinds=tuple(args.kinds), runs=args.runs, seed=args.seed,
                               cfg=ServoConfig(max_steps=args.max_steps), data_cfg=data_cfg)
    for row in res["table"]:
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
