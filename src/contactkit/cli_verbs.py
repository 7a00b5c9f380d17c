"""How every ``contactkit <group> <verb>`` is declared: one parser per verb, its docstring as the help, and
the defaults shown in ``--help``."""

from __future__ import annotations

import argparse


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The verb's docstring as written, and ``(default: …)`` after each option that has one."""


def add_verb(sub, name: str, fn, help_: str | None = None) -> argparse.ArgumentParser:
    """Add verb ``name`` running ``fn(args)`` to the subparsers ``sub``."""
    doc = (fn.__doc__ or "").strip()
    p = sub.add_parser(name, help=help_ or (doc.splitlines()[0] if doc else None), description=doc,
                       formatter_class=HelpFormatter)
    p.set_defaults(fn=fn)
    return p
