"""ShardDataset: exactly-once eval, balanced train epochs, ranks x real DataLoader workers."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from torch.utils.data import DataLoader, get_worker_info
from toy_kind import toy_samples

from contactkit.datasets.loader import ShardDataset, slot_range
from contactkit.datasets.shards import read_manifest
from contactkit.errors import ContactkitError, SchemaError

WORLD, WORKERS, BATCH = 2, 2, 4


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    # Module-scoped: the DataLoader tests share one packed dataset. Shards of 7
    # samples do not line up with episodes (5 steps) or slot ranges.
    from toy_kind import TOY

    from contactkit.datasets.shards import pack_shards, stage_episode_samples

    root = tmp_path_factory.mktemp("loader")
    staged = []
    for e in range(30):
        eid = f"ep_{e:03d}"
        stage_episode_samples(TOY, eid, eid, toy_samples(e, 5), root / "st" / eid)
        staged.append(root / "st" / eid)
    pack_shards(TOY, staged, root / "out", max_samples_per_shard=7)
    return root / "out"


def worker_keys(batch):
    # Runs inside the worker: tags the batch with the worker that made it.
    info = get_worker_info()
    return (info.id if info else 0), [s["__key__"] for s in batch]


def run_rank(ds, batch_size):
    """{worker: [keys]} for one epoch of one rank through a real DataLoader."""
    loader = DataLoader(ds, batch_size=batch_size, num_workers=WORKERS, collate_fn=worker_keys)
    per_worker: dict[int, list[str]] = {}
    batches = 0
    for worker, keys in loader:
        per_worker.setdefault(worker, []).extend(keys)
        batches += 1
    return per_worker, batches, len(loader)


def split_keys(dataset_dir, split):
    m = read_manifest(dataset_dir)
    return m["splits"][split]["samples"]


@pytest.mark.parametrize("split", ["val", "test"])
def test_eval_splits_yield_every_sample_exactly_once(dataset, split):
    n = split_keys(dataset, split)
    assert n > WORLD * WORKERS  # every slot has work
    seen = Counter()
    for rank in range(WORLD):
        ds = ShardDataset(dataset, split, rank=rank, world_size=WORLD, batch_size=2)
        per_worker, batches, length = run_rank(ds, 2)
        assert set(per_worker) <= {0, 1}
        assert sum(map(len, per_worker.values())) == len(ds)
        assert batches == length
        for keys in per_worker.values():
            seen.update(keys)
    assert sum(seen.values()) == n and len(seen) == n
    # Identity: the keys are exactly the split's episodes' samples.
    single = [s["__key__"] for s in ShardDataset(dataset, split)]
    assert sorted(seen) == sorted(single) and len(single) == n


def test_train_epoch_is_balanced_without_duplicates(dataset):
    n = split_keys(dataset, "train")
    counts, all_keys = [], []
    for rank in range(WORLD):
        ds = ShardDataset(dataset, "train", shuffle=True, seed=3, epoch=0, rank=rank, world_size=WORLD,
                          batch_size=BATCH, num_workers=WORKERS, shuffle_buffer=8)
        per_worker, batches, length = run_rank(ds, BATCH)
        assert batches == length and sum(map(len, per_worker.values())) == len(ds)
        counts += [len(per_worker[w]) for w in range(WORKERS)]
        all_keys += [k for w in range(WORKERS) for k in per_worker[w]]
    assert len(set(counts)) == 1 and counts[0] % BATCH == 0 and counts[0] > 0  # equal per (rank, worker)
    assert len(all_keys) == len(set(all_keys))  # no duplicates
    assert 0 <= n - len(all_keys) < WORLD * WORKERS * BATCH  # bounded drop


def epoch_order(dataset, epoch, rank=0):
    ds = ShardDataset(dataset, "train", shuffle=True, seed=3, rank=rank, world_size=WORLD, batch_size=BATCH,
                      shuffle_buffer=8)
    ds.set_epoch(epoch)
    return [s["__key__"] for s in ds]


def test_epochs_shuffle_differently_but_deterministically(dataset):
    e0, e1 = epoch_order(dataset, 0), epoch_order(dataset, 1)
    assert e0 == epoch_order(dataset, 0)
    assert e0 != e1 and len(e0) == len(e1)
    # Across epochs the dropped tail moves, but within an epoch the two ranks never overlap.
    for epoch in (0, 1):
        r0, r1 = set(epoch_order(dataset, epoch, 0)), set(epoch_order(dataset, epoch, 1))
        assert not r0 & r1
    # Shuffling is real: not in (episode, step) order.
    assert e0 != sorted(e0)


def test_samples_decode_to_the_staged_values(dataset):
    ds = ShardDataset(dataset, "val", fields=["x", "cloud"])
    for sample in ds:
        ep, step = sample["__key__"].split("__")
        want = list(toy_samples(int(ep[3:]), 5))[int(step)]
        assert set(sample) == {"__key__", "x", "cloud"}
        np.testing.assert_array_equal(sample["x"], want["x"])
        np.testing.assert_array_equal(sample["cloud"], want["cloud"])


def test_transform_is_applied(dataset):
    ds = ShardDataset(dataset, "val", transform=lambda s: {**s, "x2": s["x"] * 2})
    s = next(iter(ds))
    np.testing.assert_array_equal(s["x2"], s["x"] * 2)


def test_slot_range_contract():
    for n in (0, 1, 17, 100):
        for world, workers, batch in ((1, 1, 1), (2, 3, 4), (3, 2, 5)):
            exact = [slot_range(n, r, world, w, workers, batch) for r in range(world) for w in range(workers)]
            assert exact[0][0] == 0 and exact[-1][1] == n  # a partition of [0, n) ...
            assert all(a[1] == b[0] for a, b in zip(exact, exact[1:]))
            for r in range(world):  # ... with one partial batch at most per rank
                sizes = [b - a for a, b in exact[r * workers:(r + 1) * workers]]
                assert sum(-(-s // batch) for s in sizes) == -(-sum(sizes) // batch)
            bal = [slot_range(n, r, world, w, workers, batch, True) for r in range(world) for w in range(workers)]
            sizes = {b - a for a, b in bal}
            assert len(sizes) == 1 and sizes.pop() % batch == 0
            assert all(a[1] == b[0] for a, b in zip(bal, bal[1:]))
            assert 0 <= n - bal[-1][1] < world * workers * batch


def test_bad_arguments(dataset):
    with pytest.raises(ContactkitError, match="no split 'nope'; splits: test, train, val"):
        ShardDataset(dataset, "nope")
    with pytest.raises(SchemaError, match="no field 'y'"):
        ShardDataset(dataset, "val", fields=["y"])
    with pytest.raises(ContactkitError, match="outside a world"):
        ShardDataset(dataset, "val", rank=2, world_size=2)
    with pytest.raises(TypeError):
        len(ShardDataset(dataset, "train"))  # balanced length needs num_workers
    ds = ShardDataset(dataset, "train", num_workers=3)
    with pytest.raises(ContactkitError, match="num_workers=3"):
        list(ds)
    with pytest.raises(ContactkitError, match="fewer than ranks x workers x batch = 2 x 2 x 40"):
        ShardDataset(dataset, "train", rank=0, world_size=2, batch_size=40, num_workers=2)
    with pytest.raises(ContactkitError, match="lower batch_size"):
        list(ShardDataset(dataset, "train", batch_size=200))


def test_cache_yields_the_same_epochs_and_reads_no_shard_twice(dataset, monkeypatch):
    def epochs(ds):
        out = []
        for epoch in range(3):
            ds.set_epoch(epoch)
            out.append([(s["__key__"], s["x"].tobytes()) for s in ds])
        return out

    plain = ShardDataset(dataset, "train", shuffle=True, seed=3, batch_size=BATCH, num_workers=0, shuffle_buffer=8)
    cached = ShardDataset(dataset, "train", shuffle=True, seed=3, batch_size=BATCH, num_workers=0, shuffle_buffer=8,
                          cache=True)
    opened = Counter()
    read_shard = ShardDataset._read_shard

    def counting(self, name, count, lo, hi):
        opened[(id(self), name)] += 1
        return read_shard(self, name, count, lo, hi)

    monkeypatch.setattr(ShardDataset, "_read_shard", counting)
    want, got = epochs(plain), epochs(cached)
    assert got == want and want[0] != want[1]  # the same batches, epochs still shuffled
    n_shards = len(read_manifest(dataset)["splits"]["train"]["shards"])
    assert {k[1] for k in opened if k[0] == id(cached)} and all(
        c == 1 for k, c in opened.items() if k[0] == id(cached))  # each shard read once
    assert sum(c for k, c in opened.items() if k[0] == id(plain)) > n_shards  # the plain one re-reads
    # a transform that edits samples in place does not reach the cache
    editing = ShardDataset(dataset, "val", cache=True, transform=lambda s: (s["x"].__imul__(0), s)[1])
    first = [s["x"].copy() for s in editing]
    editing.transform = None
    again = [s["x"] for s in editing]
    assert all(not f.any() for f in first) and any(a.any() for a in again)
