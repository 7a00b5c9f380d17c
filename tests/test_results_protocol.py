"""contactkit.results.protocol: seed summaries, bars and orderings as docs/results/PROTOCOL.md defines them."""

import math

import pytest

from contactkit.results.protocol import SeedFigure, bar_status, ordering


def test_seed_figure_is_mean_and_half_range_without_missing_values():
    f = SeedFigure.of([1.0, None, 3.0, float("nan"), 2.0])
    assert f.n == 3 and f.mean == pytest.approx(2.0) and f.spread == pytest.approx(1.0)
    assert f.text(1) == "2.0 ± 1.0" and SeedFigure.of([0.5]).text(2) == "0.50"
    assert f.as_json()["values"] == [1.0, 3.0, 2.0]
    with pytest.raises(ValueError, match="finite"):
        SeedFigure.of([None, math.nan])


def test_bar_met_by_the_mean_reports_the_worst_seed():
    s = bar_status([4.0, 4.5, 5.2], bar=5.0)  # mean 4.567 < 5, worst 5.2 misses
    assert s["met"] and s["mean_margin"] == pytest.approx(5.0 - 13.7 / 3)
    assert s["worst_margin"] == pytest.approx(-0.2) and "worst seed misses by 0.20" in s["text"]
    miss = bar_status([0.93, 0.94, 0.96], bar=0.95, lower_is_better=False)
    assert not miss["met"] and miss["text"].startswith("missed by 0.01")
    assert bar_status([0.95, 0.97], bar=0.95, lower_is_better=False)["met"]  # "≥ bar" for higher-is-better
    assert not bar_status([5.0], bar=5.0)["met"]  # "< bar" for lower-is-better


def test_ordering_needs_the_seed_ranges_apart():
    assert ordering([1.0, 1.2, 1.1], [1.5, 1.3]) == "holds"
    assert ordering([1.0, 1.4], [1.3, 1.6]) == "overlapping"
    assert ordering([2.0, 2.1], [1.0, 1.1]) == "reversed"
    assert ordering([0.9, 0.95], [0.8, 0.85], lower_is_better=False) == "holds"
