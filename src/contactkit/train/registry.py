"""Model families registered by name: the name configs and the CLI use.

A family ties together its dataset kind, a builder of its LightningModule
and its evaluation. Families register lazily: importing this module imports
no family code; :func:`get_family` imports the one asked for.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from contactkit.registry import Table


@dataclasses.dataclass(frozen=True)
class Family:
    """A trainable model family.

    build(cfg, data) -> LightningModule with ``.model`` (the plain nn.Module); ``data`` is the fit's
        :class:`~contactkit.datasets.handle.DatasetHandle` (manifest, stats.json, path), opened once
    evaluate(module_or_model, data, out_dir, cfg) -> metrics dict (writes JSON + PNG); ``data`` a handle
        (or a dataset directory, from code outside a fit)
    load_model(model_cfg, state_dict, stats) -> the plain nn.Module, in eval mode
    make_datamodule(cfg, module, data) -> a LightningDataModule over the handle ``data`` (default:
        ShardDataModule over the shards)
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


#: The model families, by name. The shipped ones are lazy entries: their module registers the family on
#: import (heavy imports stay lazy).
FAMILIES: Table[Family] = Table("model family", "name")
FAMILIES.register_lazy("contact_dynamics", "contactkit.train.contact_dynamics:TRAIN_FAMILY")
FAMILIES.register_lazy("ndcf", "contactkit.train.ndcf:TRAIN_FAMILY")
FAMILIES.register_lazy("ndcf_baseline", "contactkit.train.ndcf_baseline:TRAIN_FAMILY")


def register_family(family: Family) -> Family:
    return FAMILIES.register(family.name, family)


def get_family(name: str) -> Family:
    return FAMILIES.get(name)


def list_families() -> list[str]:
    return FAMILIES.names()
