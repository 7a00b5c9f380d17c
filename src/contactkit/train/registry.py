"""Model families registered by name: the name configs and the CLI use.

A family ties together its dataset kind, a builder of its LightningModule
and its evaluation. Families register lazily: importing this module imports
no family code; :func:`get_family` imports the one asked for.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable

from contactkit.errors import ContactkitError


@dataclasses.dataclass(frozen=True)
class Family:
    """A trainable model family.

    build(model_cfg, stats) -> LightningModule with ``.model`` (the plain nn.Module)
    evaluate(module_or_model, data_dir, out_dir, cfg) -> metrics dict (writes JSON + PNG)
    load_model(model_cfg, state_dict, stats) -> the plain nn.Module, in eval mode
    make_datamodule(cfg, module) -> a LightningDataModule (default: ShardDataModule over the shards)
    monitor: the logged metric that selects the kept checkpoint (default: val/loss, else train/loss;
             "last": keep the last weights)
    """

    name: str
    kind: str
    version: str
    build: Callable[..., Any]
    evaluate: Callable[..., dict]
    load_model: Callable[..., Any]
    doc: str = ""
    make_datamodule: Callable[..., Any] | None = None
    monitor: str | None = None


_FAMILIES: dict[str, Family] = {}

# name -> module that registers it on import (heavy imports stay lazy)
_LAZY: dict[str, str] = {
    "contact_dynamics": "contactkit.train.contact_dynamics",
    "ndcf": "contactkit.train.ndcf",
    "ndcf_baseline": "contactkit.train.ndcf_baseline",
}


def register_family(family: Family) -> Family:
    _FAMILIES[family.name] = family
    return family


def get_family(name: str) -> Family:
    if name not in _FAMILIES and name in _LAZY:
        importlib.import_module(_LAZY[name])
    if name not in _FAMILIES:
        raise ContactkitError(f"unknown model family {name!r}; known: {', '.join(list_families())}")
    return _FAMILIES[name]


def list_families() -> list[str]:
    return sorted(set(_FAMILIES) | set(_LAZY))
