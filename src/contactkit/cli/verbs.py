"""How a ``contactkit <group> <verb>`` is declared, and how the parser is built from the declarations.

A :class:`Verb` names its group, its verb, the function that runs it (``fn(args) -> exit code``, whose
docstring is the verb's help) and its arguments as :func:`arg` entries. :func:`add_verb` adds one parser per
verb, its docstring as the help and the defaults shown in ``--help``. Only ``argparse`` and the standard
library are imported here: building the whole parser loads no implementation.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field
from typing import Any, Callable

from contactkit.errors import ContactkitError


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The verb's docstring as written, and ``(default: …)`` after each option that has one."""


def add_verb(sub, name: str, fn, help_: str | None = None) -> argparse.ArgumentParser:
    """Add verb ``name`` running ``fn(args)`` to the subparsers ``sub``."""
    doc = (fn.__doc__ or "").strip()
    p = sub.add_parser(name, help=help_ or (doc.splitlines()[0] if doc else None), description=doc,
                       formatter_class=HelpFormatter)
    p.set_defaults(fn=fn)
    return p


@dataclass(frozen=True)
class FromEnv:
    """An argument default read from the environment when the parser is built (not when the module loads)."""

    name: str


@dataclass(frozen=True)
class Arg:
    """One ``add_argument(*flags, **options)`` of a verb."""

    flags: tuple[str, ...]
    options: dict = field(default_factory=dict)

    def add_to(self, parser: argparse.ArgumentParser) -> None:
        options = dict(self.options)
        if isinstance(options.get("default"), FromEnv):
            options["default"] = os.environ.get(options["default"].name)
        parser.add_argument(*self.flags, **options)


def arg(*flags: str, **options: Any) -> Arg:
    """An argument of a verb, as ``ArgumentParser.add_argument`` takes it."""
    return Arg(flags, options)


@dataclass(frozen=True)
class Verb:
    """``contactkit <group> <name>``: runs ``fn(args)``; ``help`` replaces the docstring's first line.

    passthrough: the verb parses its own arguments (its options may come before its positionals), so
    ``main`` hands it everything after the verb.
    """

    group: str
    name: str
    fn: Callable[[argparse.Namespace], int]
    args: tuple[Arg, ...] = ()
    help: str | None = None
    passthrough: bool = False

    @property
    def summary(self) -> str:
        """The one line ``contactkit <group> --help`` shows for this verb."""
        doc = (self.fn.__doc__ or "").strip()
        return self.help or (doc.splitlines()[0] if doc else "")

    @property
    def module(self) -> str:
        return self.fn.__module__


@dataclass(frozen=True)
class Group:
    name: str
    help: str


def build_parser(groups: tuple[Group, ...], verbs: list[Verb]) -> argparse.ArgumentParser:
    """The ``contactkit`` parser: one subparser per group (in ``groups``' order), one per verb (in table order)."""
    parser = argparse.ArgumentParser(
        prog="contactkit",
        description="Contact-rich manipulation data pipeline and training platform.")
    parser.add_argument("--version", dest="show_version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="group", metavar="<group>")
    known = {g.name for g in groups}
    for v in verbs:
        if v.group not in known:
            raise ValueError(f"verb {v.group} {v.name}: no group {v.group!r} in the CLI's GROUPS")
    for g in groups:
        verb_sub = sub.add_parser(g.name, help=g.help).add_subparsers(dest="verb", metavar="<verb>", required=True)
        for v in verbs:
            if v.group == g.name:
                p = add_verb(verb_sub, v.name, v.fn, v.help)
                for a in v.args:
                    a.add_to(p)
    return parser


def hydra_flags(rest: list[str], allowed: tuple[str, ...] = ("cfg", "multirun", "info")) -> tuple[list[str], dict]:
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
