"""Training progress for a log file: one line per interval instead of a progress bar's carriage returns."""

from __future__ import annotations

import sys
import time

from lightning.pytorch.callbacks import ProgressBar


class LineProgress(ProgressBar):
    """Print ``epoch E/N step S  train/loss=…  (T s)`` every ``every_s`` seconds and at each epoch's end.

    ``fit`` uses it in place of Lightning's bar when stdout is not a terminal (a job's log, CI, ``nohup``).
    """

    def __init__(self, every_s: float = 30.0, stream=None):
        super().__init__()
        self.every_s = float(every_s)
        self.stream = stream
        self._enabled = True
        self._t0 = self._last = 0.0

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    def _print(self, trainer, what: str) -> None:
        if not self._enabled or not trainer.is_global_zero:
            return
        metrics = {k: v for k, v in self.get_metrics(trainer, trainer.lightning_module).items() if k != "v_num"}
        shown = "  ".join(f"{k}={float(v):.4g}" if isinstance(v, (int, float)) else f"{k}={v}"
                          for k, v in sorted(metrics.items()))
        total = trainer.max_epochs if trainer.max_epochs not in (None, -1) else "?"
        print(f"[train] epoch {trainer.current_epoch + 1}/{total} step {trainer.global_step} {what}  {shown}  "
              f"({time.perf_counter() - self._t0:.0f} s)", file=self.stream or sys.stdout, flush=True)

    def on_train_start(self, trainer, pl_module) -> None:
        self._t0 = self._last = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        now = time.perf_counter()
        if now - self._last >= self.every_s:
            self._last = now
            self._print(trainer, "")

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self._last = time.perf_counter()
        self._print(trainer, "done")
