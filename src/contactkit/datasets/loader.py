"""``ShardDataset``: a torch ``IterableDataset`` over one split of a shard dataset.

Distribution contract (ranks x DataLoader workers; no Lightning needed):

- The split's N samples are laid out as one global sequence: the manifest's
  shards in order, each in its (episode, step) order. For a shuffled split the
  *shard order* is permuted with ``(seed, epoch)``, so every rank agrees on the
  sequence without talking to the others.
- Each (rank, worker) *slot* ``s = rank * K + worker`` of ``S = W * K`` gets one
  contiguous range of the sequence and opens only the shards that range
  overlaps, seeking past the samples before its start.
- Balanced mode (default for ``train``): every slot gets the same quota
  ``Q = floor(N / (S * B)) * B`` samples, so every (rank, worker) yields the
  same number of full batches and DDP ranks never wait on each other; fewer
  than ``S * B`` samples are dropped per epoch, and which ones changes with the
  epoch when shuffling. Exact mode (default for every other split): the ranges
  partition all N samples, so val and test see every sample exactly once
  across ranks and workers (ranks may differ by one sample); a rank gives its
  workers whole batches, so only its last batch is partial and ``len()`` of
  the DataLoader is exact (Lightning stops after ``len()`` batches).
- With ``shuffle=True`` a slot also shuffles its samples through a bounded
  buffer (``shuffle_buffer`` samples) seeded by ``(seed, epoch, slot)``.
  Everything is a pure function of (manifest, seed, epoch, rank, world,
  workers): the same epoch replays the same order.

Samples are dicts of numpy arrays (``.npy`` members decoded with
``allow_pickle=False``, images decoded by OpenCV to RGB uint8) plus
``"__key__"`` (``<episode_id>__<step:06d>``). Turning them into tensors is the
collate function's job (``contactkit.train.datamodule.collate_samples``), so a
``transform`` can still work in numpy.

With ``cache=True`` a dataset keeps every shard it has read, decoded, in memory, and later epochs
read from there: the same samples in the same order (the cache changes no batch), without the tar
reading and ``.npy`` decoding that otherwise take a good part of a small model's epoch. The cache
lives in the process that iterates, so it lasts across epochs with ``num_workers=0`` or persistent
workers; the split must fit in memory.

Call ``set_epoch(epoch)`` before each epoch. DataLoader workers receive a
copy of the dataset when an epoch's iterator starts, so ``set_epoch`` reaches
them unless the loader uses ``persistent_workers=True`` (then rebuild it).
"""

from __future__ import annotations

import tarfile
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from contactkit.datasets.handle import DatasetHandle
from contactkit.datasets.shards import decode_member, read_manifest
from contactkit.errors import ContactkitError, SchemaError

__all__ = ["ShardDataset", "slot_range"]


def slot_range(
    n: int,
    rank: int,
    world_size: int,
    worker: int = 0,
    num_workers: int = 1,
    batch_size: int = 1,
    balanced: bool = False,
) -> tuple[int, int]:
    """The half-open range ``[start, stop)`` of the global sequence one (rank, worker) reads.

    Args:
        n: samples in the split.
        rank, world_size: the data-parallel process and their count.
        worker, num_workers: the DataLoader worker and their count (0, 1
            without workers).
        batch_size: the DataLoader's batch size.
        balanced: equal quotas ``floor(n / (slots * batch_size)) * batch_size``
            per slot (``slots = world_size * num_workers``; drops fewer than
            ``slots * batch_size``) instead of a partition of all n.

    In exact mode rank r reads ``[r*n//W, (r+1)*n//W)`` and hands its workers
    whole batches, so only its last batch is partial and the DataLoader's
    ``len()`` (``ceil(len(dataset) / batch_size)``) is the true batch count:
    Lightning stops an epoch after ``len()`` batches and would otherwise
    silently skip samples.
    """
    if not (0 <= rank < world_size and 0 <= worker < num_workers) or batch_size < 1:
        raise ContactkitError(
            f"bad slot: rank {rank} of {world_size}, worker {worker} of {num_workers}, batch {batch_size}"
        )
    if balanced:
        slot, slots = rank * num_workers + worker, world_size * num_workers
        quota = (n // (slots * batch_size)) * batch_size
        return slot * quota, (slot + 1) * quota
    lo, hi = rank * n // world_size, (rank + 1) * n // world_size
    batches = -(-(hi - lo) // batch_size)
    b0, b1 = worker * batches // num_workers, (worker + 1) * batches // num_workers
    return min(lo + b0 * batch_size, hi), min(lo + b1 * batch_size, hi)


def _resolve_world(rank: int | None, world_size: int | None) -> tuple[int, int]:
    if rank is None or world_size is None:
        dist = torch.distributed
        if dist.is_available() and dist.is_initialized():
            rank = dist.get_rank() if rank is None else rank
            world_size = dist.get_world_size() if world_size is None else world_size
        else:
            rank = 0 if rank is None else rank
            world_size = 1 if world_size is None else world_size
    if world_size < 1 or not 0 <= rank < world_size:
        raise ContactkitError(f"rank {rank} is outside a world of size {world_size}")
    return int(rank), int(world_size)


class ShardDataset(IterableDataset):
    """One split of a dataset directory written by ``pack_shards``.

    Args:
        dataset_dir: directory holding ``manifest.json`` and ``shards/``, or a
            :class:`~contactkit.datasets.handle.DatasetHandle` of one (its manifest is used as read).
        split: split name, e.g. ``"train"``, ``"val"``, ``"test"``.
        shuffle: permute shard order per epoch and shuffle within a buffer.
        seed: shuffling seed (all ranks must use the same one).
        epoch: initial epoch; see ``set_epoch``.
        batch_size: the per-rank batch size the loader will use; balanced
            quotas are whole batches of it.
        drop_last_balanced: equal per-slot quotas (True) or an exact partition
            (False); ``None`` means True for ``"train"`` and False otherwise.
        rank, world_size: this process's place in data-parallel training;
            from ``torch.distributed`` when initialised, else 0 and 1.
            Resolved when the dataset is constructed.
        fields: field names to decode (default all); others are skipped
            without reading their bytes.
        transform: applied to each sample dict before it is yielded.
        shuffle_buffer: samples held by the per-slot shuffle buffer.
        num_workers: the DataLoader's ``num_workers``, only needed for
            ``len()`` in balanced mode (the iterator then checks it).
        cache: keep decoded shards in memory for later epochs (see above).
    """

    def __init__(
        self,
        dataset_dir: str | Path | DatasetHandle,
        split: str,
        *,
        shuffle: bool = False,
        seed: int = 0,
        epoch: int = 0,
        batch_size: int = 1,
        drop_last_balanced: bool | None = None,
        rank: int | None = None,
        world_size: int | None = None,
        fields: Sequence[str] | None = None,
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        shuffle_buffer: int = 1000,
        num_workers: int | None = None,
        cache: bool = False,
    ) -> None:
        super().__init__()
        if isinstance(dataset_dir, DatasetHandle):
            self.dataset_dir, self.manifest = dataset_dir.path, dataset_dir.manifest
        else:
            self.dataset_dir = Path(dataset_dir)
            self.manifest = read_manifest(self.dataset_dir)
        splits = self.manifest["splits"]
        if split not in splits:
            raise ContactkitError(
                f"{self.dataset_dir}: no split {split!r}; splits: {', '.join(sorted(splits))}"
            )
        if batch_size < 1:
            raise ContactkitError(f"batch_size must be >= 1, got {batch_size}")
        self.split = split
        self.shards: list[tuple[str, int]] = [
            (s["name"], int(s["samples"])) for s in splits[split]["shards"]
        ]
        self.num_samples = int(splits[split]["samples"])
        if sum(c for _, c in self.shards) != self.num_samples:
            raise ContactkitError(
                f"{self.dataset_dir}/manifest.json: split {split!r} shard counts do not sum to its samples"
            )
        all_fields = {name: spec["encoding"] for name, spec in self.manifest["fields"].items()}
        if fields is None:
            fields = list(all_fields)
        unknown = [f for f in fields if f not in all_fields]
        if unknown:
            raise SchemaError(
                f"kind {self.manifest['kind']!r} has no field {unknown[0]!r}; fields: {', '.join(all_fields)}"
            )
        self.fields = tuple(fields)
        self._encodings = all_fields
        self.shuffle = bool(shuffle)
        self.seed = int(seed)
        self.epoch = int(epoch)
        self.batch_size = int(batch_size)
        self.balanced = (split == "train") if drop_last_balanced is None else bool(drop_last_balanced)
        self.rank, self.world_size = _resolve_world(rank, world_size)
        self.transform = transform
        self.shuffle_buffer = max(1, int(shuffle_buffer))
        self.num_workers = num_workers
        self._cache: dict[str, list[dict[str, Any]]] | None = {} if cache else None
        if num_workers is not None:
            self._check_quota(max(1, num_workers))

    # ------------------------------------------------------------ plan

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose order the next iteration yields."""
        self.epoch = int(epoch)

    def shard_order(self, epoch: int | None = None) -> list[int]:
        """Indices into the manifest's shard list, in this epoch's global order."""
        order = list(range(len(self.shards)))
        if self.shuffle:
            epoch = self.epoch if epoch is None else epoch
            rng = np.random.default_rng([self.seed, epoch])
            order = [int(i) for i in rng.permutation(len(self.shards))]
        return order

    def __len__(self) -> int:
        """Samples this rank yields per epoch, summed over its workers."""
        if not self.balanced:
            # A rank's workers together cover [rank*N//W, (rank+1)*N//W) whatever their count.
            n, w = self.num_samples, self.world_size
            return (self.rank + 1) * n // w - self.rank * n // w
        if self.num_workers is None:
            # DataLoader and Lightning treat TypeError as "no length".
            raise TypeError("balanced ShardDataset needs num_workers=... to know its length")
        workers = max(1, self.num_workers)
        start, stop = slot_range(self.num_samples, 0, self.world_size, 0, workers, self.batch_size, True)
        return workers * (stop - start)

    # ------------------------------------------------------------ iteration

    def _check_quota(self, workers: int) -> None:
        # A balanced epoch shorter than one batch per slot would train on
        # nothing without a word: say what to change instead.
        slots = self.world_size * workers
        if self.balanced and 0 < self.num_samples < slots * self.batch_size:
            raise ContactkitError(
                f"split {self.split!r} has {self.num_samples} samples, fewer than ranks x workers x batch "
                f"= {self.world_size} x {workers} x {self.batch_size}: lower batch_size or num_workers"
            )

    def _worker(self) -> tuple[int, int]:
        info = get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        if self.num_workers is not None and max(1, self.num_workers) != workers:
            raise ContactkitError(
                f"ShardDataset was built for num_workers={self.num_workers} but runs with {workers} workers"
            )
        return worker, workers

    def __iter__(self) -> Iterator[dict[str, Any]]:
        worker, workers = self._worker()
        self._check_quota(workers)
        slot = self.rank * workers + worker
        start, stop = slot_range(
            self.num_samples, self.rank, self.world_size, worker, workers, self.batch_size, self.balanced
        )
        samples = self._read_range(self.shard_order(), start, stop)
        if self.shuffle:
            samples = self._buffer_shuffle(samples, np.random.default_rng([self.seed, self.epoch, slot]))
        for sample in samples:
            yield self.transform(sample) if self.transform is not None else sample

    def _buffer_shuffle(self, samples: Iterator[dict], rng: np.random.Generator) -> Iterator[dict]:
        buffer: list[dict] = []
        for sample in samples:
            buffer.append(sample)
            if len(buffer) >= self.shuffle_buffer:
                i = int(rng.integers(len(buffer)))
                buffer[i], buffer[-1] = buffer[-1], buffer[i]
                yield buffer.pop()
        while buffer:
            i = int(rng.integers(len(buffer)))
            buffer[i], buffer[-1] = buffer[-1], buffer[i]
            yield buffer.pop()

    def _read_range(self, order: list[int], start: int, stop: int) -> Iterator[dict[str, Any]]:
        offset = 0
        for idx in order:
            name, count = self.shards[idx]
            lo, hi = max(start - offset, 0), min(stop - offset, count)
            if lo < hi:
                if self._cache is None:
                    yield from self._read_shard(name, count, lo, hi)
                else:
                    if name not in self._cache:  # the whole shard, so any later range is there
                        self._cache[name] = list(self._read_shard(name, count, 0, count))
                    # copies: a transform that edits a sample in place leaves the cache as read
                    for sample in self._cache[name][lo:hi]:
                        yield {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in sample.items()}
            offset += count
            if offset >= stop:
                return

    def _read_shard(self, name: str, count: int, lo: int, hi: int) -> Iterator[dict[str, Any]]:
        """Samples ``lo..hi-1`` (by position) of one shard, streaming."""
        path = self.dataset_dir / "shards" / self.split / name
        index = -1
        key = None
        sample: dict[str, Any] = {}
        try:
            tar = tarfile.open(path, "r:")
        except (OSError, tarfile.TarError) as exc:
            raise ContactkitError(f"{path}: cannot open shard ({exc})") from exc
        with tar:
            while True:
                member = tar.next()
                if member is None:
                    break
                parts = member.name.split(".")
                if len(parts) != 3 or self._encodings.get(parts[1]) != parts[2]:
                    raise ContactkitError(f"{path}: unexpected member {member.name!r} for this manifest")
                if parts[0] != key:
                    if index >= lo and sample:
                        yield sample
                    index += 1
                    key = parts[0]
                    if index >= hi:
                        return
                    sample = {"__key__": key}
                if index >= lo and parts[1] in self.fields:
                    data = tar.extractfile(member).read()
                    sample[parts[1]] = decode_member(parts[2], data)
            if index >= lo and sample:
                yield sample
        if index + 1 != count:
            raise ContactkitError(f"{path}: holds {index + 1} samples, the manifest says {count}")
