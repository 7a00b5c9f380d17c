"""In-memory access to an ``ndcf`` dataset for the chapter IV families (``ndcf``, ``ndcf_baseline``).

An ``ndcf`` dataset is small in trials (hundreds to a few thousand presses)
but each trial is large and ragged (40k query points, 20k surface points, a
partial cloud whose size depends on what the cameras saw), so the families do
not stream fixed-shape batches through :class:`ShardDataModule`. Instead:

- :func:`load_split` reads one split's trials into memory once, as numpy
  dicts, each with ``__key__`` and ``trial`` (its row in the manifest's
  ``ndcf.trials[split]`` list: the row of its trial code for the train split);
- :class:`NdcfDataModule` serves the train split as batches of ``batch_size``
  trials that the family's LightningModule makes itself
  (``module.make_batch(trials, rng)``: it draws its own point subsets per step,
  so every epoch sees fresh query points), reshuffled each epoch, seeded;
- :func:`partial_cloud` picks a camera subset of a trial's partial cloud and
  resamples it to a fixed size (the benchmark protocol: 1024 points).

Everything stays in E, metres, as written by the pipeline (docs/ndcf.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import lightning as L
import numpy as np
import torch

from contactkit.errors import ContactkitError

__all__ = ["load_split", "trial_keys", "NdcfDataModule", "partial_cloud", "pick_indices", "GEOMETRY_FIELDS"]

GEOMETRY_FIELDS = ("query_points", "query_sdf", "surface_points", "surface_normals", "surface_contact",
                   "nominal_points", "nominal_sdf", "nominal_normals", "nominal_surface", "partial_points",
                   "partial_camera", "wrench", "mesh_vertices", "mesh_triangles", "terrain", "rotation",
                   "contact_area")


def trial_keys(manifest: dict, split: str) -> list[str]:
    """Sample keys of ``split`` in trial order (the manifest's ``ndcf.trials``)."""
    try:
        return [t["key"] for t in manifest["ndcf"]["trials"].get(split, [])]
    except KeyError as exc:
        raise ContactkitError("manifest.json has no ndcf section: pack the data with the pack_ndcf stage") from exc


def load_split(data_dir, split: str, fields: Sequence[str] | None = None,
               limit: int | None = None) -> list[dict[str, Any]]:
    """The trials of one split as numpy dicts in trial order (``trial`` = row index), at most ``limit``.
    ``data_dir``: a dataset directory or its :class:`~contactkit.datasets.handle.DatasetHandle`."""
    from contactkit.datasets.handle import DatasetHandle
    from contactkit.datasets.loader import ShardDataset
    from contactkit.datasets.shards import read_manifest

    if isinstance(data_dir, DatasetHandle):
        data, manifest = data_dir, data_dir.manifest
        data_dir = data.path
    else:
        data = data_dir = Path(data_dir)
        manifest = read_manifest(data_dir)
    if manifest.get("kind") != "ndcf":
        raise ContactkitError(f"{data_dir}: dataset kind {manifest.get('kind')!r}, expected 'ndcf'")
    order = {k: i for i, k in enumerate(trial_keys(manifest, split))}
    if split not in manifest.get("splits", {}) or not manifest["splits"][split].get("samples"):
        return []
    ds = ShardDataset(data, split, shuffle=False, drop_last_balanced=False,
                      fields=list(fields) if fields is not None else None)
    trials = []
    for sample in ds:
        key = sample["__key__"]
        if key not in order:
            raise ContactkitError(f"{data_dir}: sample {key} of split {split} is not in the manifest's trials")
        sample["trial"] = order[key]
        trials.append(sample)
    trials.sort(key=lambda s: s["trial"])
    return trials[:limit] if limit is not None else trials


def partial_cloud(trial: dict[str, Any], n_points: int | None = 1024, cameras: Sequence[int] | None = None,
                  rng: np.random.Generator | int = 0) -> np.ndarray:
    """The partial cloud of ``cameras`` (default all), resampled to ``n_points`` (None: as is), float32 (n, 3).

    Fewer points than asked are drawn with replacement (a duplicate point does
    not change a mean-|SDF| inference loss); more are subsampled without.
    """
    rng = np.random.default_rng(rng)
    pts = np.asarray(trial["partial_points"], np.float32)
    if cameras is not None:
        pts = pts[np.isin(np.asarray(trial["partial_camera"]), np.asarray(cameras))]
    if len(pts) == 0:
        raise ContactkitError(f"{trial.get('__key__', '?')}: no partial points from cameras {cameras}")
    if n_points is None:
        return pts
    return pts[pick_indices(rng, len(pts), n_points)]


def pick_indices(rng: np.random.Generator, n_have: int, n: int) -> np.ndarray:
    """``n`` indices into ``n_have`` items: without replacement when there are enough, with otherwise."""
    return rng.choice(n_have, n, replace=n_have < n)


class NdcfDataModule(L.LightningDataModule):
    """Batches of train trials for a chapter IV LightningModule.

    ``make_batch(trials, rng) -> dict of tensors`` (the module's) makes each
    batch; one epoch is every train trial once, in an order reshuffled per
    epoch (seeded by ``seed`` and the epoch). A trial's ``trial`` index travels
    in the batch as ``trial`` (int64), for the auto-decoded codes.
    """

    def __init__(self, data_dir, batch_size: int, make_batch: Callable, seed: int = 0,
                 fields: Sequence[str] | None = None, limit: int | None = None):
        super().__init__()
        # data_dir: a dataset directory or its handle (contactkit.datasets.handle), read through as given
        self.data = data_dir
        self.data_dir, self.batch_size, self.make_batch = Path(data_dir), int(batch_size), make_batch
        self.seed, self.fields, self.limit = int(seed), fields, limit
        self.trials: list[dict] | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.trials is None:
            self.trials = load_split(self.data, "train", self.fields, self.limit)
            if not self.trials:
                raise ContactkitError(f"{self.data_dir}: the train split has no trials")

    def train_dataloader(self):
        epoch = 0 if self.trainer is None else int(self.trainer.current_epoch)
        return _EpochBatches(self.trials, self.batch_size, self.make_batch, self.seed, epoch)


class _EpochBatches:
    """One epoch of batches (an iterable with len, which Lightning accepts as a dataloader)."""

    def __init__(self, trials, batch_size, make_batch, seed, epoch):
        self.trials, self.batch_size, self.make_batch = trials, batch_size, make_batch
        self.seed, self.epoch = seed, epoch

    def __len__(self) -> int:
        return max(1, len(self.trials) // self.batch_size)

    def __iter__(self):
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(len(self.trials))
        for b in range(len(self)):
            chosen = [self.trials[i] for i in order[b * self.batch_size:(b + 1) * self.batch_size]]
            batch = self.make_batch(chosen, rng)
            batch["trial"] = torch.as_tensor([t["trial"] for t in chosen], dtype=torch.int64)
            yield batch
        self.epoch += 1
