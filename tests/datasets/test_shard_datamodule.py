"""ShardDataModule with a real Lightning Trainer: batch shapes, per-epoch shuffling, full validation."""

from __future__ import annotations

import lightning as L
import pytest
import torch

from contactkit.datasets.shards import manifest_hash, read_manifest
from contactkit.train.datamodule import ShardDataModule


class Probe(L.LightningModule):
    """Fits a linear map on ``x`` and records what each step saw."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Linear(3, 1)
        self.train_keys: dict[int, list[str]] = {}
        self.val_keys: list[str] = []
        self.shapes = set()

    def training_step(self, batch, batch_idx):
        self.shapes.add((tuple(batch["x"].shape), batch["x"].dtype, tuple(batch["step"].shape), batch["step"].dtype))
        self.train_keys.setdefault(self.current_epoch, []).extend(batch["__key__"])
        return self.net(batch["x"]).pow(2).mean()

    def validation_step(self, batch, batch_idx):
        if not self.trainer.sanity_checking:
            self.val_keys.extend(batch["__key__"])

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


@pytest.fixture
def data_dir(make_dataset):
    return make_dataset(n_episodes=20, steps=5, max_samples_per_shard=6)


def test_dataloaders_give_stacked_tensors(data_dir):
    dm = ShardDataModule(data_dir, batch_size=4, fields=["x", "step"])
    assert dm.manifest_hash == manifest_hash(data_dir) and "x" in dm.stats["fields"]
    batch = next(iter(dm.train_dataloader()))
    assert batch["x"].shape == (4, 3) and batch["x"].dtype == torch.float32
    assert batch["step"].shape == (4,) and batch["step"].dtype == torch.int64
    assert len(batch["__key__"]) == 4
    n_val = read_manifest(data_dir)["splits"]["val"]["samples"]
    assert sum(len(b["__key__"]) for b in dm.val_dataloader()) == n_val


def test_trainer_fit_shuffles_per_epoch_and_validates_everything(data_dir):
    manifest = read_manifest(data_dir)
    n_train, n_val = manifest["splits"]["train"]["samples"], manifest["splits"]["val"]["samples"]
    dm = ShardDataModule(data_dir, batch_size=4, num_workers=2, fields=["x", "step"], seed=1, shuffle_buffer=4)
    model = Probe()
    trainer = L.Trainer(
        max_epochs=2, accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
    )
    trainer.fit(model, datamodule=dm)
    assert model.shapes == {((4, 3), torch.float32, (4,), torch.int64)}  # only full batches
    e0, e1 = model.train_keys[0], model.train_keys[1]
    for keys in (e0, e1):
        assert len(keys) == len(set(keys)) and 0 <= n_train - len(keys) < 2 * 4
        assert len(keys) % 4 == 0
    assert e0 != e1  # set_epoch reached the workers
    # Two epochs of validation, each sample exactly once per epoch.
    assert len(model.val_keys) == 2 * n_val and len(set(model.val_keys)) == n_val
