"""``contactkit train fit|eval|select|families|presets``: fit and evaluate the model families (Hydra)."""

from __future__ import annotations

import argparse

from contactkit.cli.verbs import Verb, arg, hydra_flags


def train_fit(args) -> int:
    """Train a model family: contactkit train fit model=<family> data=DIR trainer=cpu …

    Hydra's flags: --cfg job|hydra|all prints the resolved config and trains nothing; -m/--multirun
    sweeps comma-separated values (optim.lr=1e-3,1e-4), one run directory per job; --info lists the presets.
    """
    from contactkit.train.fit import fit_main

    overrides, flags = hydra_flags(args.rest)
    return fit_main(overrides, cfg_mode=flags["cfg"], multirun=flags["multirun"], info=flags["info"])


def train_eval(args) -> int:
    """Evaluate a checkpoint: contactkit train eval ckpt=FILE data=DIR [split=test] [--cfg job]"""
    from contactkit.train.fit import eval_main

    overrides, flags = hydra_flags(args.rest, ("cfg",))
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


VERBS = [
    Verb("train", "fit", train_fit, passthrough=True, args=(
        arg("rest", nargs=argparse.REMAINDER, metavar="key=value …",
            help="model=<family> data=DIR trainer=cpu experiment=<preset> …; "
                 "--cfg job|hydra|all, -m/--multirun, --info"),
    )),
    Verb("train", "eval", train_eval, passthrough=True, args=(
        arg("rest", nargs=argparse.REMAINDER, metavar="key=value …",
            help="ckpt=FILE data=DIR [split=test] [out=DIR] [eval.KEY=VALUE …]; --cfg job"),
    )),
    Verb("train", "select", train_select, args=(
        arg("overrides", nargs="*", help="run=RUN_DIR data=DIR metric=NAME [mode=min|max] [split=val]"),
    )),
    Verb("train", "families", train_families),
    Verb("train", "presets", train_presets),
]
