"""The arithmetic of docs/results/PROTOCOL.md: a figure over training seeds (mean ± half-range), whether a
bar is met by the mean and by how much the worst seed misses or clears it, and whether an ordering of two
methods holds with their seed ranges apart."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence


@dataclass(frozen=True)
class SeedFigure:
    """One figure over training seeds: the per-seed values (NaN-free) and their summary."""

    values: tuple[float, ...]

    @classmethod
    def of(cls, values: Iterable[float | None]) -> "SeedFigure":
        vals = tuple(float(v) for v in values if v is not None and math.isfinite(float(v)))
        if not vals:
            raise ValueError("a seed figure needs at least one finite value")
        return cls(vals)

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return sum(self.values) / len(self.values)

    @property
    def low(self) -> float:
        return min(self.values)

    @property
    def high(self) -> float:
        return max(self.values)

    @property
    def spread(self) -> float:
        """Half the range over the seeds (PROTOCOL.md §3)."""
        return (self.high - self.low) / 2

    def worst(self, lower_is_better: bool = True) -> float:
        return self.high if lower_is_better else self.low

    def text(self, digits: int = 2) -> str:
        """``mean ± spread`` (``mean`` alone for one seed)."""
        if self.n == 1:
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} ± {self.spread:.{digits}f}"

    def as_json(self) -> dict:
        return {"mean": self.mean, "spread": self.spread, "min": self.low, "max": self.high, "n": self.n,
                "values": list(self.values)}


def bar_status(values: Sequence[float | None], bar: float, lower_is_better: bool = True,
               digits: int = 2) -> dict:
    """Whether the seed mean meets ``bar`` (strictly below it when ``lower_is_better``, else at or above),
    with the margins of the mean and of the worst seed (positive: on the good side) and one line of text,
    e.g. ``met by 0.40 (worst seed by 0.10)`` or ``missed by 1.20 (worst seed by 1.90)``."""
    fig = SeedFigure.of(values)
    sign = -1.0 if lower_is_better else 1.0
    mean_margin = sign * (fig.mean - bar)
    worst_margin = sign * (fig.worst(lower_is_better) - bar)
    met = mean_margin > 0 if lower_is_better else mean_margin >= 0
    clears = worst_margin > 0 if lower_is_better else worst_margin >= 0
    word = "met" if met else "missed"
    worst = f"worst seed {'clears' if clears else 'misses'} by {abs(worst_margin):.{digits}f}"
    return {"met": met, "bar": bar, "mean": fig.mean, "mean_margin": mean_margin, "worst_margin": worst_margin,
            "n": fig.n, "text": f"{word} by {abs(mean_margin):.{digits}f} ({worst})"}


def ordering(a: Sequence[float | None], b: Sequence[float | None], lower_is_better: bool = True) -> str:
    """``holds`` when a's worst seed beats b's best, ``reversed`` when b's worst beats a's best, else
    ``overlapping`` (PROTOCOL.md §3: an order is claimed only with the seed ranges apart)."""
    fa, fb = SeedFigure.of(a), SeedFigure.of(b)
    if lower_is_better:
        if fa.high < fb.low:
            return "holds"
        if fb.high < fa.low:
            return "reversed"
    else:
        if fa.low > fb.high:
            return "holds"
        if fb.low > fa.high:
            return "reversed"
    return "overlapping"
