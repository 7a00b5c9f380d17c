"""Model families registered by name: the name configs and the CLI use.

Each family is declared once, in :data:`contactkit.catalog.FAMILIES` (its
model, dataset kind, this training side and its serving); its training module
registers a :class:`Family` here (the LightningModule builder and its
evaluation) when imported. Importing this module imports no family code;
:func:`get_family` imports the one asked for. See docs/adding-a-family.md.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from contactkit.catalog import FAMILIES as DECLARED, TRAIN_FAMILIES, family as declared_family
from contactkit.errors import ContactkitError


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
    version: str
    build: Callable[..., Any]
    evaluate: Callable[..., dict]
    load_model: Callable[..., Any]
    kind: str = ""
    doc: str = ""
    make_datamodule: Callable[..., Any] | None = None
    monitor: str | None = None


#: The training side of the families, by name (:data:`contactkit.catalog.TRAIN_FAMILIES`).
FAMILIES = TRAIN_FAMILIES


def register_family(family: Family) -> Family:
    """Register ``family``'s training side. A family the catalog declares takes its dataset kind from
    there (one place says it); one registered at run time (a lab's own, a test's) must name its kind."""
    if any(f.name == family.name for f in DECLARED):
        kind = declared_family(family.name).kind
        if family.kind and family.kind != kind:
            raise ContactkitError(f"family {family.name!r} trains on kind {kind!r} (contactkit.catalog), "
                                  f"not {family.kind!r}")
        family = dataclasses.replace(family, kind=kind)
    elif not family.kind:
        raise ContactkitError(f"family {family.name!r}: name its dataset kind (kind=...)")
    return FAMILIES.register(family.name, family)


def get_family(name: str) -> Family:
    return FAMILIES.get(name)


def list_families() -> list[str]:
    return FAMILIES.names()
