"""Progress lines of the simulators: ``[sim spatula] 3/8 episodes (12.1 s, ~20 s left)`` on stderr.

The generators (``sim spatula``, ``sim gelsight``) write one line per finished episode, at most one
per ``min_interval_s`` when episodes are quicker than that, and always the last. ``sim press`` runs
through the pipeline runner, which prints its own stage progress.
"""

from __future__ import annotations

import sys
import time

__all__ = ["EpisodeProgress"]


def _seconds(s: float) -> str:
    return f"{s:.1f} s" if s < 100 else f"{s / 60:.1f} min"


class EpisodeProgress:
    """Episodes done of ``total`` for the simulator ``label``, with the time so far and an estimate
    of the time left (the mean episode so far times the episodes left).

    progress = EpisodeProgress("sim spatula", 8)
    for ...: write_episode(...); progress.update()
    """

    def __init__(self, label: str, total: int, stream=None, min_interval_s: float = 1.0):
        self.label, self.total, self.done = label, int(total), 0
        self.stream = stream
        self.min_interval_s = float(min_interval_s)
        self.t0 = time.perf_counter()
        self._last: float | None = None

    def line(self, elapsed: float) -> str:
        text = f"[{self.label}] {self.done}/{self.total} episodes ({_seconds(elapsed)}"
        if 0 < self.done < self.total:
            text += f", ~{_seconds(elapsed / self.done * (self.total - self.done))} left"
        return text + ")"

    def update(self, n: int = 1) -> None:
        """``n`` more episodes are done; prints a line unless the last one was under
        ``min_interval_s`` ago (the final episode always gets its line)."""
        self.done += n
        now = time.perf_counter()
        if self.done < self.total and self._last is not None and now - self._last < self.min_interval_s:
            return
        self._last = now
        print(self.line(now - self.t0), file=self.stream or sys.stderr, flush=True)
