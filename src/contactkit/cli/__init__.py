"""``contactkit <group> <verb>``: one command family for the whole platform.

:data:`VERBS` is the one table of verbs, built from each group module's ``VERBS`` list
(``contactkit.cli.pipeline``, ``.sim``, ``.label``, ``.train``, ``.datasets``, ``.serve`` for the ``serve``
and ``registry`` groups, ``.estimate``); :func:`build_parser` makes the parser from it and docs/cli.md lists it. Each verb
function imports its implementation lazily, so ``contactkit --help`` loads no heavy library and the robot PC
(``serve`` extra only) can run ``contactkit registry …`` without the training stack installed. Errors a user
can act on print one line (``contactkit: error: …``) and exit 2.
"""

from __future__ import annotations

import argparse
import os
import sys

from contactkit.cli import datasets, estimate, label, pipeline, serve, sim, train
from contactkit.cli.verbs import Group, Verb, add_verb
from contactkit.cli.verbs import build_parser as _build_parser
from contactkit.errors import ContactkitError

__all__ = ["GROUPS", "VERBS", "Verb", "add_verb", "build_parser", "main"]

#: The groups, in the order ``contactkit --help`` lists them.
GROUPS: tuple[Group, ...] = (
    Group("pipeline", "run and inspect pipeline jobs"),
    Group("sim", "simulated data sources"),
    Group("label", "run a labeler on one file"),
    Group("train", "fit and evaluate model families"),
    Group("datasets", "inspect and export shard datasets"),
    Group("serve", "export models and run the inference service"),
    Group("registry", "push, list, show, alias and pull models"),
    Group("estimate", "run an online estimator on a recorded episode"),
)

#: Every verb of every group, in the order each group's --help lists them.
VERBS: list[Verb] = [*pipeline.VERBS, *sim.VERBS, *label.VERBS, *train.VERBS, *datasets.VERBS, *serve.VERBS,
                     *estimate.VERBS]


def build_parser() -> argparse.ArgumentParser:
    """The ``contactkit`` parser, built from :data:`GROUPS` and :data:`VERBS`."""
    return _build_parser(GROUPS, VERBS)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    passthrough = {(v.group, v.name) for v in VERBS if v.passthrough}
    if tuple(argv[:2]) in passthrough and not {"-h", "--help"} & set(argv[2:]):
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
    except BrokenPipeError:  # the reader went away (`contactkit … | head`): stop quietly
        try:
            sys.stdout = open(os.devnull, "w")  # Python's flush at exit would fail again
        except OSError:
            pass
        return 141
