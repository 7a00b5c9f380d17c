"""``contactkit <group> <verb>``: one command family for the whole platform.

Each verb is a small function here that imports its implementation lazily, so
``contactkit --help`` is instant and the robot PC (``serve`` extra only) can
run ``contactkit registry …`` without the training stack installed. Errors a
user can act on print one line (``contactkit: error: …``) and exit 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from contactkit.errors import ContactkitError
from contactkit.cli_verbs import add_verb


# --------------------------------------------------------------------------- pipeline


def _hydra_flags(rest: list[str], allowed: tuple[str, ...] = ("cfg", "multirun", "info")) -> tuple[list[str], dict]:
    """Hydra's command-line flags among ``key=value`` overrides: ``--cfg|-c job|hydra|all``,
    ``-m|--multirun`` and ``--info``, in any position."""
    flags: dict = {"cfg": None, "multirun": False, "info": False}
    overrides, i = [], 0
    rest = rest[1:] if rest[:1] == ["--"] else rest
    while i < len(rest):
        a = rest[i]
        if a in ("--cfg", "-c") or a.startswith("--cfg="):
            value = a.partition("=")[2] if "=" in a else (rest[i + 1] if i + 1 < len(rest) else "")
            i += 1 if "=" in a else 2
            if value not in ("job", "hydra", "all"):
                raise ContactkitError(f"--cfg {value or '(nothing)'}: expected job | hydra | all")
            flags["cfg"] = value
            continue
        if a in ("-m", "--multirun"):
            flags["multirun"] = True
        elif a == "--info":
            flags["info"] = True
        elif a.startswith("-") and "=" not in a:
            raise ContactkitError(f"unknown option {a}; Hydra's flags here: "
                                  + ", ".join({"cfg": "--cfg job|hydra|all", "multirun": "-m/--multirun",
                                               "info": "--info"}[k] for k in allowed))
        else:
            overrides.append(a)
        i += 1
    for k in ("multirun", "info"):
        if flags[k] and k not in allowed:
            raise ContactkitError(f"--{k} is not available for this verb")
    return overrides, flags


def pipeline_run(args) -> int:
    """Run a pipeline job: contactkit pipeline run <job> key=value … [--cfg job|hydra|all] [--info]"""
    from contactkit.pipeline import jobs

    rest = list(args.rest[1:] if args.rest[:1] == ["--"] else args.rest)
    job = rest.pop(0) if rest and not rest[0].startswith("-") else None
    overrides, flags = _hydra_flags(rest, ("cfg", "info"))
    if flags["info"]:
        print("\n".join(jobs.list_jobs()))
        return 0
    if job is None:
        raise ContactkitError("usage: contactkit pipeline run JOB key=value … (contactkit pipeline jobs lists them)")
    if flags["cfg"]:
        from contactkit.train.fit import print_config

        print_config(jobs.load_job_config(job, overrides), "job")
        return 0
    report = jobs.run(job, overrides)
    for s in report.stages:
        kept = f" ({s.kept} kept from an earlier run)" if s.kept else ""
        print(f"{s.stage:>10}: {s.succeeded} done, {s.skipped} skipped, {s.failed} failed{kept} "
              f"of {s.total} ({s.seconds:.1f} s)")
    if any(s.kept for s in report.stages):
        print("bad input fails the same way again: fix it (its key changes) or re-run with retry_quarantined=true")
    if report.errors:
        print(f"{len(report.errors)} quarantined: see {report.out / 'errors.jsonl'}")
        for e in report.errors[:10]:
            print(f"  {e['episode']} [{e['stage']}]: {e['reason']}")
    print(f"outputs in {report.out}")
    return report.exit_code(report.strict)


def pipeline_status(args) -> int:
    """Done / failed / pending per stage of the last run on OUT."""
    from contactkit.pipeline.runner import job_status

    rows = job_status(Path(args.out))
    print(f"{'stage':>10}  {'done':>6}  {'failed':>6}  {'pending':>7}")
    for r in rows:
        print(f"{r['stage']:>10}  {r['done']:>6}  {r['failed']:>6}  {r['pending']:>7}")
    return 0


def pipeline_jobs(args) -> int:
    """List the job configs in configs/pipeline/."""
    from contactkit.pipeline.jobs import list_jobs

    print("\n".join(list_jobs()))
    return 0


# --------------------------------------------------------------------------- sim


def sim_synth_raw(args) -> int:
    """Write synthetic raw episodes (MCAP, PLY, MP4+CSV) with a truth/ sidecar."""
    from contactkit.sim.synth_raw import synth_raw

    paths = synth_raw(Path(args.out), episodes=args.episodes, seed=args.seed,
                      duration_s=args.duration)
    print(f"wrote {len(paths)} raw episodes to {args.out}")
    return 0


def sim_spatula(args) -> int:
    """Compliant-spatula contact scene (thesis ch. III) → raw episodes."""
    from contactkit.sim.spatula import generate_spatula_episodes

    paths = generate_spatula_episodes(Path(args.out), episodes=args.episodes, seed=args.seed,
                                      steps=args.steps, progress=True)
    print(f"wrote {len(paths)} raw spatula episodes to {args.out}")
    return 0


# --------------------------------------------------------------------------- label


def label_contact_line(args) -> int:
    """Label the contact line of one scan; prints one JSON line."""
    from contactkit.cli_label import contact_line_main

    rest = args.rest[1:] if args.rest[:1] == ["--"] else args.rest
    return contact_line_main(rest)


# --------------------------------------------------------------------------- train


def train_fit(args) -> int:
    """Train a model family: contactkit train fit model=<family> data=DIR trainer=cpu …

    Hydra's flags: --cfg job|hydra|all prints the resolved config and trains nothing; -m/--multirun
    sweeps comma-separated values (optim.lr=1e-3,1e-4), one run directory per job; --info lists the presets.
    """
    from contactkit.train.fit import fit_main

    overrides, flags = _hydra_flags(args.rest)
    return fit_main(overrides, cfg_mode=flags["cfg"], multirun=flags["multirun"], info=flags["info"])


def train_eval(args) -> int:
    """Evaluate a checkpoint: contactkit train eval ckpt=FILE data=DIR [split=test] [--cfg job]"""
    from contactkit.train.fit import eval_main

    overrides, flags = _hydra_flags(args.rest, ("cfg",))
    return eval_main(overrides, cfg_mode=flags["cfg"])


def train_presets(args) -> int:
    """List the config groups of train fit and their presets (model=, trainer=, logger=, experiment=)."""
    from contactkit.train.fit import print_presets

    print_presets()
    return 0


def train_select(args) -> int:
    """Pick a run's training length on a validation metric: contactkit train select run=DIR data=DIR metric=NAME"""
    from contactkit.train.select import select_main

    return select_main(args.overrides)


def train_families(args) -> int:
    """List registered model families."""
    from contactkit.train.registry import list_families

    print("\n".join(list_families()))
    return 0


# --------------------------------------------------------------------------- parser




def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="contactkit",
        description="Contact-rich manipulation data pipeline and training platform.")
    parser.add_argument("--version", dest="show_version", action="store_true", help="print the version and exit")
    groups = parser.add_subparsers(dest="group", metavar="<group>")

    g = groups.add_parser("pipeline", help="run and inspect pipeline jobs").add_subparsers(
        dest="verb", metavar="<verb>", required=True)
    p = add_verb(g, "run", pipeline_run)
    p.add_argument("rest", nargs=argparse.REMAINDER, metavar="JOB [key=value …]",
                   help="job name (configs/pipeline/<job>.yaml, see pipeline jobs) and key=value overrides, "
                        "e.g. raw=DIR out=DIR; --cfg job prints the resolved job config and runs nothing")
    p = add_verb(g, "status", pipeline_status)
    p.add_argument("out", help="the job's output directory")
    add_verb(g, "jobs", pipeline_jobs)

    g = groups.add_parser("sim", help="simulated data sources").add_subparsers(
        dest="verb", metavar="<verb>", required=True)
    p = add_verb(g, "synth-raw", sim_synth_raw)
    p.add_argument("--out", required=True, help="the raw directory to write (one folder per episode)")
    p.add_argument("--episodes", type=int, default=4, help="how many episodes")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same episodes)")
    p.add_argument("--duration", type=float, default=3.0, help="seconds per episode")
    p = add_verb(g, "spatula", sim_spatula)
    p.add_argument("--out", required=True, help="the raw directory to write (one folder per episode)")
    p.add_argument("--episodes", type=int, default=8, help="how many episodes")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same episodes)")
    p.add_argument("--steps", type=int, default=40, help="actions per episode")
    from contactkit.sim.fem_press import add_press_parser  # light: pydrake loads when a press runs

    add_press_parser(g)

    g = groups.add_parser("label", help="run a labeler on one file").add_subparsers(
        dest="verb", metavar="<verb>", required=True)
    p = add_verb(g, "contact-line", label_contact_line)
    p.add_argument("rest", nargs=argparse.REMAINDER,
                   help="SCAN.ply [--units mm|m] [--X-WS FILE] [--X-WE FILE]")

    g = groups.add_parser("train", help="fit and evaluate model families").add_subparsers(
        dest="verb", metavar="<verb>", required=True)
    p = add_verb(g, "fit", train_fit)
    p.add_argument("rest", nargs=argparse.REMAINDER, metavar="key=value …",
                   help="model=<family> data=DIR trainer=cpu experiment=<preset> …; "
                        "--cfg job|hydra|all, -m/--multirun, --info")
    p = add_verb(g, "eval", train_eval)
    p.add_argument("rest", nargs=argparse.REMAINDER, metavar="key=value …",
                   help="ckpt=FILE data=DIR [split=test] [out=DIR] [eval.KEY=VALUE …]; --cfg job")
    p = add_verb(g, "select", train_select)
    p.add_argument("overrides", nargs="*", help="run=RUN_DIR data=DIR metric=NAME [mode=min|max] [split=val]")
    add_verb(g, "families", train_families)
    add_verb(g, "presets", train_presets)

    from contactkit.cli_shear import add_shear_parsers

    add_shear_parsers(groups)
    __import__("contactkit.cli_serve", fromlist=["add_serve_parsers"]).add_serve_parsers(groups)
    return parser


# Verbs that parse their own arguments (their options may come before positionals).
_PASSTHROUGH = {("label", "contact-line"), ("pipeline", "run"), ("train", "fit"), ("train", "eval")}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if tuple(argv[:2]) in _PASSTHROUGH and not {"-h", "--help"} & set(argv[2:]):
        args = parser.parse_args(argv[:2] + ["--"] + argv[2:]) if len(argv) > 2 else parser.parse_args(argv)
    else:
        args = parser.parse_args(argv)
    if args.show_version:
        from contactkit import __version__

        print(__version__)
        return 0
    if not getattr(args, "fn", None):
        parser.print_help()
        return 2
    try:
        return int(args.fn(args) or 0)
    except ContactkitError as exc:
        print(f"contactkit: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("contactkit: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
