"""``open_dataset``: a shard dataset directory read once, for everything that trains on it.

A fit reads a dataset's ``manifest.json`` and ``stats.json`` once, through :func:`open_dataset`, and hands
the :class:`DatasetHandle` to the model family (its ``build`` and ``make_datamodule``) and to the data
modules and :class:`~contactkit.datasets.loader.ShardDataset` s, which take a handle wherever they take a
directory. Nothing downstream goes back to the directory for the manifest or the stats.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

from contactkit.errors import ContactkitError

__all__ = ["DatasetHandle", "open_dataset"]


@dataclasses.dataclass(frozen=True, eq=False)
class DatasetHandle:
    """A dataset directory's manifest, stats and manifest hash, read once.

    ``path`` is the directory as given (``~`` expanded; checkpoints record it so), ``resolved`` the same,
    absolute with links resolved.
    """

    path: Path
    resolved: Path
    manifest: dict[str, Any]
    stats: dict[str, Any]
    manifest_hash: str

    @property
    def kind(self) -> str | None:
        return self.manifest.get("kind")

    @property
    def splits(self) -> dict[str, Any]:
        return self.manifest.get("splits", {})

    def samples(self, split: str) -> int:
        """Samples in ``split`` (0 for a split the dataset does not have)."""
        return int(self.splits.get(split, {}).get("samples", 0))

    def __fspath__(self) -> str:
        return os.fspath(self.path)

    def __str__(self) -> str:
        return str(self.path)


def open_dataset(data_dir: str | os.PathLike | DatasetHandle) -> DatasetHandle:
    """Read ``manifest.json`` (its bytes once: parsed and hashed) and ``stats.json`` of a dataset
    directory written by ``pack_shards``; a handle is returned as it is. ContactkitError, one line, when
    either file is missing or of another schema."""
    from contactkit.datasets.shards import MANIFEST_SCHEMA_VERSION
    from contactkit.datasets.stats import load_stats

    if isinstance(data_dir, DatasetHandle):
        return data_dir
    path = Path(data_dir).expanduser()
    mpath = path / "manifest.json"
    if not mpath.is_file():
        raise ContactkitError(f"{mpath}: no manifest.json; is this a dataset directory written by pack_shards?")
    raw = mpath.read_bytes()
    manifest = json.loads(raw.decode())
    if manifest.get("schema_version") != MANIFEST_SCHEMA_VERSION:
        raise ContactkitError(f"{mpath}: manifest schema_version {manifest.get('schema_version')!r}, "
                              f"this contactkit reads {MANIFEST_SCHEMA_VERSION}")
    return DatasetHandle(path=path, resolved=path.resolve(), manifest=manifest, stats=load_stats(path),
                         manifest_hash=hashlib.sha256(raw).hexdigest())
