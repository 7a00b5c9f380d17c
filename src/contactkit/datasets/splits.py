"""Deterministic train/val/test splits by group key.

A sample's split depends only on its group key (the episode id by default, or
e.g. the tool id, so that a tool's episodes never straddle train and test), the
split seed and the fractions: sha256 of ``f"{seed}:{key}"`` mapped to [0, 1)
and cut at the cumulative fractions. It never depends on which other episodes
exist, so adding episodes to a dataset never moves an old one to another split.
Groups named in ``holdout`` go to their own split whatever their hash (e.g.
``{"test_unseen": ["spatula_d"]}`` for the unseen-tool evaluations of the
thesis). The contract is in ``docs/data-layout.md`` (Splits).
"""

from __future__ import annotations

import hashlib
import math
import re
from typing import Any, Mapping

from contactkit.config import check_keys
from contactkit.errors import ContactkitError

__all__ = ["DEFAULT_FRACTIONS", "assign_split", "hash_unit", "resolve_split_config"]

_SPLIT_NAME = re.compile(r"^[A-Za-z0-9_-]+$")

DEFAULT_FRACTIONS: dict[str, float] = {"train": 0.8, "val": 0.1, "test": 0.1}


def hash_unit(group_key: str, seed: int = 0) -> float:
    """``group_key`` hashed to a float in [0, 1): sha256 of ``f"{seed}:{key}"``.

    The first 8 bytes of the digest, big-endian, divided by 2**64: the same
    number on every machine and Python version (unlike ``hash()``).
    """
    digest = hashlib.sha256(f"{seed}:{group_key}".encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "big") / 2.0**64


def _check_fractions(fractions: Mapping[str, float]) -> None:
    if not fractions:
        raise ContactkitError("split fractions are empty; give e.g. {train: 0.8, val: 0.1, test: 0.1}")
    for name, frac in fractions.items():
        if not isinstance(frac, (int, float)) or not math.isfinite(frac) or frac < 0:
            raise ContactkitError(f"split fraction {name}={frac!r} must be a finite number >= 0")
    total = float(sum(fractions.values()))
    if abs(total - 1.0) > 1e-6:
        raise ContactkitError(f"split fractions must sum to 1, got {total:g} ({dict(fractions)})")


def _holdout_lookup(holdout: Mapping[str, list[str]] | None) -> dict[str, str]:
    lookup: dict[str, str] = {}
    for split, groups in (holdout or {}).items():
        if isinstance(groups, str):
            raise ContactkitError(f"holdout {split!r} must be a list of group keys, got a string")
        for group in groups:
            other = lookup.setdefault(str(group), split)
            if other != split:
                raise ContactkitError(f"group {group!r} is held out in both {other!r} and {split!r}")
    return lookup


def assign_split(
    group_key: str,
    fractions: Mapping[str, float] = DEFAULT_FRACTIONS,
    seed: int = 0,
    holdout: Mapping[str, list[str]] | None = None,
    holdout_key: str | None = None,
) -> str:
    """The split a group belongs to.

    Args:
        group_key: the group's key (episode id, tool id, ...).
        fractions: split name -> fraction, summing to 1; cut in this order.
        seed: changes the assignment; recorded in the manifest.
        holdout: split name -> group keys sent there whatever their hash.
        holdout_key: the key ``holdout`` is matched against when it differs
            from ``group_key`` (``split.holdout_by``: e.g. hash episodes into
            train/val/test but hold out a whole tool).

    Returns:
        the split name.

    Raises:
        ContactkitError: fractions not summing to 1 or negative; a group held
            out in two splits.
    """
    lookup = _holdout_lookup(holdout)
    match = str(group_key if holdout_key is None else holdout_key)
    if match in lookup:
        return lookup[match]
    _check_fractions(fractions)
    u = hash_unit(str(group_key), seed)
    cumulative = 0.0
    last = None
    for name, frac in fractions.items():
        if frac <= 0:
            continue
        last = name
        cumulative += frac
        if u < cumulative:
            return name
    # Fractions that sum to 1 up to rounding can leave u just above the last cut.
    return last  # type: ignore[return-value]


def resolve_split_config(split_cfg: Mapping[str, Any] | None, default_by: str = "episode_id") -> dict:
    """Fill defaults into a split config and check it.

    Returns ``{"by", "holdout_by", "fractions", "holdout", "seed"}`` exactly as the manifest
    records it (holdout lists sorted, so that equal configs give equal bytes).
    """
    cfg = dict(split_cfg or {})
    check_keys(cfg, ("by", "holdout_by", "fractions", "holdout", "seed"), what="split config")
    fractions = {str(k): float(v) for k, v in dict(cfg.get("fractions") or DEFAULT_FRACTIONS).items()}
    _check_fractions(fractions)
    _holdout_lookup(cfg.get("holdout"))
    holdout = {str(k): sorted(str(g) for g in v) for k, v in dict(cfg.get("holdout") or {}).items()}
    for name in [*fractions, *holdout]:
        # Split names become directory names under shards/.
        if not _SPLIT_NAME.match(name):
            raise ContactkitError(f"split name {name!r} must match [A-Za-z0-9_-]+")
    seed = cfg.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ContactkitError(f"split seed must be an int, got {seed!r}")
    by = str(cfg.get("by") or default_by)
    return {"by": by, "holdout_by": str(cfg.get("holdout_by") or by), "fractions": fractions,
            "holdout": holdout, "seed": seed}
