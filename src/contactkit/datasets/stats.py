"""Per-field, per-channel statistics of a dataset's train split (``stats.json``).

Models normalise their inputs and outputs with these numbers, and an exported
model ships them (``stats.json`` beside ``model.safetensors``), so they must
be deterministic: the same samples in the same order give the same bytes.

For every numeric field (integer or floating, ``.npy``-encoded; bool and image
fields have no stats) the channel axis is the last axis of the field's shape;
a scalar field, or one whose last axis is free (``None``), is one channel over
all its values. Rows with a non-finite value (NaN marks a missing value, e.g.
an unmeasured label) are left out. Per channel:

- ``count``, ``mean``, ``std`` (population, ddof=0), ``min``, ``max``: exact,
  streamed in float64 with Chan/Welford merges (no sum-of-squares
  cancellation), whatever the dataset size;
- ``q01``, ``q50``, ``q99`` (numpy's default linear interpolation): exact while
  the field's values fit in ``max_exact_rows`` rows of channels; beyond that
  they come from a reservoir subsample of ``max_exact_rows`` rows drawn with a
  fixed seed, so still deterministic. ``"quantiles"`` says which
  (``"exact"`` or ``"subsample"``).

Masked statistics: a kind named in :data:`MASKED_STATS` also gets, under ``"masked"``, the per-channel
``mean`` and ``std`` of a field over the rows where a bool field of the same sample is true (the
``contact_dynamics`` contact line over in-contact steps: out of contact the line is stored as zeros, so
its plain statistics mix two populations, and the line head is normalised with these instead). They
are the training family's numbers, computed as it computed them on every fit before they were packed
(float64 sums and sums of squares, in the split's sample order), so a model gets bit-identical
normalisation either way: ``{"mask", "count", "mean", "std"}``, ``mean``/``std`` ``None`` under two rows.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from contactkit.datasets.kinds import DatasetKind, Field
from contactkit.errors import ContactkitError

__all__ = ["FieldStats", "DatasetStats", "MaskedStats", "MASKED_STATS", "load_stats", "STATS_SCHEMA_VERSION"]

STATS_SCHEMA_VERSION = 1
QUANTILES = {"q01": 0.01, "q50": 0.50, "q99": 0.99}

#: Dataset kind -> ``(field, bool mask field)`` pairs whose masked statistics ``stats.json`` carries.
MASKED_STATS: dict[str, tuple[tuple[str, str], ...]] = {"contact_dynamics": (("line", "contact"),)}


def _channels(f: Field) -> int:
    if not f.shape or f.shape[-1] is None:
        return 1
    return f.shape[-1]


class FieldStats:
    """Streaming statistics of one field.

    Args:
        field: the field (its shape fixes the channel count).
        max_exact_rows: rows kept for exact quantiles before switching to a
            reservoir subsample of this many rows.
        seed: seed of the reservoir sampler.
    """

    def __init__(self, field: Field, max_exact_rows: int = 2_000_000, seed: int = 0) -> None:
        self.field = field
        self.channels = _channels(field)
        self.max_exact_rows = int(max_exact_rows)
        self.n = 0
        self.mean = np.zeros(self.channels, np.float64)
        self.m2 = np.zeros(self.channels, np.float64)
        self.min = np.full(self.channels, np.inf)
        self.max = np.full(self.channels, -np.inf)
        self._chunks: list[np.ndarray] = []
        self._reservoir: np.ndarray | None = None
        self._rng = np.random.default_rng(seed)

    def update(self, value: np.ndarray) -> None:
        """Add one sample's value of the field (any array of the field's shape)."""
        rows = np.asarray(value, dtype=np.float64).reshape(-1, self.channels)
        rows = rows[np.isfinite(rows).all(axis=1)]
        nb = rows.shape[0]
        if nb == 0:
            return
        batch_mean = rows.mean(axis=0)
        batch_m2 = ((rows - batch_mean) ** 2).sum(axis=0)
        total = self.n + nb
        delta = batch_mean - self.mean
        self.mean = self.mean + delta * (nb / total)
        self.m2 = self.m2 + batch_m2 + delta**2 * (self.n * nb / total)
        np.minimum(self.min, rows.min(axis=0), out=self.min)
        np.maximum(self.max, rows.max(axis=0), out=self.max)
        self._keep(rows)
        self.n = total

    def _keep(self, rows: np.ndarray) -> None:
        if self._reservoir is None:
            if self.n + rows.shape[0] <= self.max_exact_rows:
                self._chunks.append(rows)
                return
            kept = np.concatenate(self._chunks + [rows[: self.max_exact_rows - self.n]])
            self._chunks = []
            self._reservoir = kept
            rows = rows[self.max_exact_rows - self.n :]
            start = self.max_exact_rows
        else:
            start = self.n
        # Algorithm R, vectorised over the batch: row i (global index start+i)
        # replaces a uniformly drawn slot j when j < capacity.
        idx = np.arange(start, start + rows.shape[0])
        j = self._rng.integers(0, idx + 1)
        hit = j < self.max_exact_rows
        self._reservoir[j[hit]] = rows[hit]

    def result(self) -> dict[str, Any]:
        """``{channels, count, mean, std, min, max, q01, q50, q99, quantiles}``; lists per channel.

        With no values every statistic is ``None`` (``null`` in JSON).
        """
        out: dict[str, Any] = {"channels": self.channels, "count": int(self.n)}
        if self.n == 0:
            out.update({k: None for k in ("mean", "std", "min", "max", *QUANTILES)})
            out["quantiles"] = "exact"
            return out
        kept = self._reservoir if self._reservoir is not None else np.concatenate(self._chunks)
        out["mean"] = self.mean.tolist()
        out["std"] = np.sqrt(self.m2 / self.n).tolist()
        out["min"] = self.min.tolist()
        out["max"] = self.max.tolist()
        for name, q in QUANTILES.items():
            out[name] = np.quantile(kept, q, axis=0).tolist()
        out["quantiles"] = "exact" if self._reservoir is None else "subsample"
        return out


class MaskedStats:
    """Mean and std per channel (the field's last axis) of a field's rows where ``mask`` is true."""

    def __init__(self, field: str, mask: str, channels: int) -> None:
        self.field, self.mask = field, mask
        self.total, self.sq, self.n = np.zeros(channels), np.zeros(channels), 0

    def update(self, value: np.ndarray, mask: np.ndarray) -> None:
        rows = value[mask].reshape(-1, self.total.shape[0]).astype(np.float64)
        self.total += rows.sum(0)
        self.sq += (rows ** 2).sum(0)
        self.n += len(rows)

    def result(self) -> dict[str, Any]:
        out: dict[str, Any] = {"mask": self.mask, "count": int(self.n), "mean": None, "std": None}
        if self.n >= 2:
            mean = self.total / self.n
            out["mean"] = mean.tolist()
            out["std"] = np.sqrt(np.maximum(self.sq / self.n - mean ** 2, 0.0)).tolist()
        return out


class DatasetStats:
    """Statistics of every numeric field of a kind, fed one sample at a time."""

    def __init__(self, kind: DatasetKind, split: str = "train", max_exact_rows: int = 2_000_000) -> None:
        self.kind = kind
        self.split = split
        self.fields = {f.name: FieldStats(f, max_exact_rows) for f in kind.fields if f.numeric}
        by_name = {f.name: f for f in kind.fields}
        self.masked = {name: MaskedStats(name, mask, _channels(by_name[name]))
                       for name, mask in MASKED_STATS.get(kind.name, ())}

    @property
    def needed(self) -> list[str]:
        """The fields :meth:`update` reads."""
        names = list(self.fields)
        for acc in self.masked.values():
            names += [n for n in (acc.field, acc.mask) if n not in names]
        return names

    def update(self, sample: dict[str, np.ndarray]) -> None:
        """Add one decoded sample (field name -> array; at least the fields in :attr:`needed`)."""
        for name, acc in self.fields.items():
            acc.update(sample[name])
        for acc in self.masked.values():
            acc.update(sample[acc.field], sample[acc.mask])

    def result(self) -> dict[str, Any]:
        """The ``stats.json`` document."""
        return {
            "schema_version": STATS_SCHEMA_VERSION,
            "kind": self.kind.name,
            "kind_version": self.kind.version,
            "split": self.split,
            "fields": {name: acc.result() for name, acc in self.fields.items()},
            **({"masked": {name: acc.result() for name, acc in self.masked.items()}} if self.masked else {}),
        }


def load_stats(dataset_dir: str | Path) -> dict[str, Any]:
    """Read ``<dataset_dir>/stats.json``; ContactkitError if missing or of another schema."""
    path = Path(dataset_dir) / "stats.json"
    if not path.is_file():
        raise ContactkitError(f"{path}: no stats.json; is this a dataset directory written by pack_shards?")
    stats = json.loads(path.read_text())
    if stats.get("schema_version") != STATS_SCHEMA_VERSION:
        raise ContactkitError(
            f"{path}: stats schema_version {stats.get('schema_version')!r}, "
            f"this contactkit reads {STATS_SCHEMA_VERSION}"
        )
    return stats
