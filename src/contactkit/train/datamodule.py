"""``ShardDataModule``: Lightning's view of a shard dataset (train/val/test loaders).

Every model family trains from ``pack_shards`` output through this module:
it builds one ``ShardDataset`` per split with the trainer's global rank and
world size, so DDP needs no ``DistributedSampler`` (Lightning does not inject
one for iterable datasets), and it moves the train split to the trainer's
current epoch each time the train loader starts, so shuffling changes per
epoch and a resumed run replays the right order.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from contactkit.datasets.handle import DatasetHandle, open_dataset
from contactkit.datasets.loader import ShardDataset

__all__ = ["ShardDataModule", "collate_samples"]


def collate_samples(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of sample dicts into a batch.

    Arrays become ``(B, *shape)`` torch tensors (``torch.from_numpy`` of the
    stacked array, so dtypes are kept: float64 poses stay float64); ``__key__``
    becomes a list of B strings. Fields with a free axis must agree in shape
    within a batch (pad or resample them in a ``transform``).
    """
    batch: dict[str, Any] = {}
    for name in samples[0]:
        values = [s[name] for s in samples]
        if name.startswith("__"):
            batch[name] = values
        else:
            batch[name] = torch.from_numpy(np.stack(values))
    return batch


class _EpochDataLoader(DataLoader):
    """A DataLoader that tells its ShardDataset the epoch each time it starts.

    Lightning calls ``set_epoch`` only on samplers, and an IterableDataset has
    none, so the epoch is pushed here, where the main process starts each
    epoch's iteration (before workers receive their copy of the dataset).
    """

    def __init__(self, dataset: ShardDataset, epoch_fn: Callable[[], int], **kwargs: Any) -> None:
        super().__init__(dataset, **kwargs)
        self._epoch_fn = epoch_fn
        self._epochs_started = 0

    def __iter__(self):
        epoch = self._epoch_fn()
        self.dataset.set_epoch(self._epochs_started if epoch is None else epoch)
        self._epochs_started += 1
        return super().__iter__()


class ShardDataModule(L.LightningDataModule):
    """Train/val/test DataLoaders over ``<data_dir>/shards/<split>``.

    Args:
        data_dir: a dataset directory from ``pack_shards`` (manifest.json,
            stats.json, shards/), or the handle :func:`~contactkit.datasets.handle.open_dataset`
            gave for one (its manifest and stats are not read again).
        batch_size: per-rank batch size.
        num_workers: DataLoader workers per rank.
        fields: field names to load (default: all of the kind's fields).
        seed: shuffling seed of the train split (same on every rank).
        shuffle_buffer: per-worker shuffle buffer of the train split, samples.
        splits: names of the train/val/test splits in the manifest.
        cache: keep the decoded samples of each split in memory after its first epoch
            (``ShardDataset(cache=True)``: the same batches, faster epochs; with workers, only
            when they persist).

    Batches are dicts: field name -> ``(B, *shape)`` tensor, ``"__key__"`` ->
    list of sample keys. ``manifest``, ``manifest_hash`` and ``stats`` are
    the handle's (read at construction from a directory).
    """

    def __init__(
        self,
        data_dir: str | Path | DatasetHandle,
        batch_size: int = 32,
        num_workers: int = 0,
        fields: Sequence[str] | None = None,
        seed: int = 0,
        shuffle_buffer: int = 1000,
        splits: tuple[str, str, str] = ("train", "val", "test"),
        cache: bool = False,
    ) -> None:
        super().__init__()
        # Lightning warns that an IterableDataset's len() may be wrong with
        # several workers; ShardDataset assigns each worker its own range and
        # its len() is exact (see contactkit.datasets.loader).
        warnings.filterwarnings("ignore", message="Your `IterableDataset` has `__len__` defined")
        self.data = open_dataset(data_dir)
        self.data_dir = self.data.path
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.fields = None if fields is None else list(fields)
        self.seed = int(seed)
        self.shuffle_buffer = int(shuffle_buffer)
        self.train_split, self.val_split, self.test_split = splits
        self.cache = bool(cache)
        self.manifest = self.data.manifest
        self.manifest_hash = self.data.manifest_hash
        self.stats = self.data.stats

    def _world(self) -> tuple[int | None, int | None]:
        trainer = self.trainer
        if trainer is None:
            return None, None  # ShardDataset falls back to torch.distributed, else 0/1
        return trainer.global_rank, trainer.world_size

    def _current_epoch(self) -> int | None:
        return None if self.trainer is None else self.trainer.current_epoch

    def _dataset(self, split: str, train: bool) -> ShardDataset:
        rank, world = self._world()
        return ShardDataset(
            self.data,
            split,
            shuffle=train,
            seed=self.seed,
            batch_size=self.batch_size,
            rank=rank,
            world_size=world,
            fields=self.fields,
            shuffle_buffer=self.shuffle_buffer,
            num_workers=self.num_workers,
            cache=self.cache,
        )

    def _loader(self, split: str, train: bool) -> DataLoader:
        dataset = self._dataset(split, train)
        kwargs = dict(batch_size=self.batch_size, num_workers=self.num_workers, collate_fn=collate_samples)
        if train:
            return _EpochDataLoader(dataset, self._current_epoch, **kwargs)
        return DataLoader(dataset, **kwargs)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_split, train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_split, train=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.test_split, train=False)
