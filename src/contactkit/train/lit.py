"""The LightningModule shape the dynamics families share: a plain model, a dict of loss terms per batch
(``"loss"`` the one optimised, every term logged per split), Adam or AdamW, and an optional cosine decay."""

from __future__ import annotations

import lightning as L
import torch

from contactkit.errors import ContactkitError

__all__ = ["LossTermsModule"]


class LossTermsModule(L.LightningModule):
    """Subclasses build ``self.model`` and implement :meth:`loss_terms` and :meth:`batch_size`."""

    def __init__(self, lr: float = 1e-3, weight_decay: float = 0.0, schedule: str = "none",
                 optimizer: str = "adam"):
        super().__init__()
        if schedule not in ("none", "cosine"):
            raise ContactkitError(f"optim.schedule: {schedule!r} is not none | cosine")
        if optimizer not in ("adam", "adamw"):
            raise ContactkitError(f"optim.optimizer: {optimizer!r} is not adam | adamw")
        self.lr, self.weight_decay, self.schedule, self.optimizer = lr, weight_decay, schedule, optimizer

    def loss_terms(self, batch) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def batch_size(self, batch) -> int:
        raise NotImplementedError

    def _step(self, batch, stage: str):
        terms = self.loss_terms(batch)
        bs = self.batch_size(batch)
        for k, v in terms.items():
            self.log(f"{stage}/{k}", v, batch_size=bs, prog_bar=(k == "loss"),
                     on_step=False, on_epoch=True, sync_dist=(stage != "train"))
        return terms["loss"]

    def training_step(self, batch, batch_idx):
        return self._step(batch, "train")

    def validation_step(self, batch, batch_idx):
        self._step(batch, "val")

    def test_step(self, batch, batch_idx):
        self._step(batch, "test")

    def configure_optimizers(self):
        # adam: weight_decay is an L2 term in the gradient; adamw: the weights decay apart from it
        Opt = torch.optim.AdamW if self.optimizer == "adamw" else torch.optim.Adam
        opt = Opt(self.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        if self.schedule == "none":
            return opt
        # cosine: lr decays from optim.lr to 1 % of it over trainer.max_epochs, stepped per epoch
        epochs = max(int(self.trainer.max_epochs or 1), 1)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs, eta_min=self.lr * 0.01)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}
