"""``make demo``: the main job end to end on the embedded defaults, small.

1. synthetic raw robot logs → ``pipeline run ingest`` → episode store + shards;
2. the compliant-spatula scene (thesis ch. III) → ``pipeline run
   contact_dynamics`` (ingest, contact-line labels, windows, shards) → fit a
   few epochs → eval → one closed-loop MPPI contact-servoing run;
3. when the serving part is installed: export, push to a local registry,
   promote to ``@production``, serve on 127.0.0.1, pull over HTTP, one
   controller step from the pulled copy.

Every step prints where its outputs went. Re-running resumes: committed
pipeline work is skipped.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _say(msg: str) -> None:
    print(f"\n== {msg}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m contactkit.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="demo-out", help="output root")
    parser.add_argument("--episodes", type=int, default=16, help="spatula episodes")
    parser.add_argument("--epochs", type=int, default=4)
    args = parser.parse_args(argv)
    out = Path(args.out).resolve()
    t0 = time.perf_counter()

    from contactkit.pipeline import jobs
    from contactkit.sim.spatula import generate_spatula_episodes
    from contactkit.sim.synth_raw import synth_raw

    _say("1/4 synthetic raw logs → episode store → shards")
    raw = out / "raw_synth"
    if not raw.exists():
        synth_raw(raw, episodes=4, seed=0, duration_s=2.0)
    rep = jobs.run("ingest", [f"raw={raw}", f"out={out / 'synth'}"])
    print(f"raw episodes:   {raw}")
    print(f"episode store:  {out / 'synth' / 'episodes.zarr'}")
    print(f"shards:         {out / 'synth' / 'datasets' / 'ft_pose'}")
    if rep.exit_code(False):
        print("ingest failed; see errors.jsonl", file=sys.stderr)
        return 1

    _say("2/4 spatula scene → labels → contact_dynamics shards")
    raw_sp = out / "raw_spatula"
    if not raw_sp.exists():
        generate_spatula_episodes(raw_sp, episodes=args.episodes, seed=0, steps=30)
    rep = jobs.run("contact_dynamics", [f"raw={raw_sp}", f"out={out / 'spatula'}"])
    data = out / "spatula" / "datasets" / "contact_dynamics"
    man = json.loads((data / "manifest.json").read_text())
    print(f"labels:         {out / 'spatula' / 'labels.zarr'}")
    print(f"shards:         {data}  " + ", ".join(f"{k}={v['samples']}" for k, v in man["splits"].items()))

    _say("3/4 fit contact_dynamics (full model) and evaluate")
    from contactkit.train.fit import compose, fit

    run_dir = out / "runs" / "cd_full"
    cfg = compose("train", [f"data={data}", "experiment=cd_demo", f"run_dir={run_dir}",
                            f"trainer.max_epochs={args.epochs}", "logger=csv"])
    res = fit(cfg)
    print(f"checkpoint:     {res['checkpoint']}")
    print(f"eval:           {run_dir / 'eval' / 'metrics.json'} (+ contact_dynamics.png)")
    if res["metrics"]:
        for row in res["metrics"]["per_step"]:
            print(f"  step {row['step']}: balanced acc {row['balanced_accuracy']:.3f}, "
                  f"line {row['line_error_mm'] or float('nan'):.1f} mm, force {row.get('force_error_N', float('nan')):.2f} N")

    _say("4/4 closed-loop contact servoing (MPPI) in the scene")
    from contactkit.train.checkpoint import load_model
    from contactkit.train.servo_eval import ServoConfig, evaluate_closed_loop

    model, ckpt = load_model(Path(res["checkpoint"]))
    from contactkit.datasets.contact_dynamics import ContactDynamicsDataConfig

    data_cfg = ContactDynamicsDataConfig.from_mapping(man["provenance"]["config"].get("samples", {}))
    closed = evaluate_closed_loop({"learned": model, "rigid": "rigid"}, tools=["spatula_a"],
                                  kinds=("straight",), runs=1, cfg=ServoConfig(max_steps=15),
                                  data_cfg=data_cfg, out_dir=run_dir / "closed_loop")
    for row in closed["table"]:
        print(f"  {row['model']:>8} {row['tool']} {row['trajectory']}: IoU {row['mean_iou']:.2f}")
    print(f"closed loop:    {run_dir / 'closed_loop'}")

    try:
        from contactkit.serve import demo_roundtrip
    except ImportError:
        demo_roundtrip = None
    if demo_roundtrip is not None:
        _say("serve: export → registry → service → pull → one controller step")
        info = demo_roundtrip(Path(res["checkpoint"]), out / "serve")
        for k, v in info.items():
            print(f"  {k}: {v}")
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s; everything is under {out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
