"""stats.json against numpy on the same samples, and the subsample mode."""

from __future__ import annotations

import json

import numpy as np
import pytest
from toy_kind import toy_samples

from contactkit.datasets.kinds import Field
from contactkit.datasets.splits import assign_split
from contactkit.datasets.stats import FieldStats, load_stats


def test_stats_match_numpy_over_the_train_split(make_dataset):
    out = make_dataset(n_episodes=12, steps=7)
    stats = load_stats(out)
    assert stats["split"] == "train" and stats["kind"] == "toy"
    train = [e for e in range(12) if assign_split(f"ep_{e:03d}") == "train"]
    samples = [s for e in train for s in toy_samples(e, 7)]
    ref = {
        "x": np.stack([s["x"] for s in samples]).astype(np.float64),  # (S, 3): 3 channels
        "step": np.array([s["step"] for s in samples], np.float64)[:, None],  # scalar: 1 channel
        "cloud": np.concatenate([s["cloud"] for s in samples]).astype(np.float64),  # (sum N, 3)
    }
    assert set(stats["fields"]) == set(ref)
    for name, values in ref.items():
        got = stats["fields"][name]
        assert got["channels"] == values.shape[1] and got["count"] == values.shape[0]
        assert got["quantiles"] == "exact"
        np.testing.assert_allclose(got["mean"], values.mean(0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got["std"], values.std(0), rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(got["min"], values.min(0))
        np.testing.assert_array_equal(got["max"], values.max(0))
        for key, q in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99)):
            np.testing.assert_allclose(got[key], np.quantile(values, q, axis=0), rtol=1e-12, atol=1e-12)


def test_welford_is_stable_far_from_zero():
    f = Field("t", "float64", ())
    acc = FieldStats(f)
    rng = np.random.default_rng(0)
    values = 1e9 + rng.normal(size=5000)
    for chunk in np.array_split(values, 37):
        acc.update(chunk)
    res = acc.result()
    np.testing.assert_allclose(res["std"], [values.std()], rtol=1e-7)
    np.testing.assert_allclose(res["mean"], [values.mean()], rtol=1e-15)


def test_subsample_quantiles_are_deterministic_and_close():
    f = Field("w", "float32", (2,))
    rng = np.random.default_rng(1)
    data = rng.normal(size=(20000, 2)) * [1.0, 5.0]

    def run():
        acc = FieldStats(f, max_exact_rows=2000)
        for chunk in np.array_split(data, 100):
            acc.update(chunk)
        return acc.result()

    a, b = run(), run()
    assert a == b and a["quantiles"] == "subsample"
    np.testing.assert_allclose(a["mean"], data.mean(0), rtol=1e-12)  # still exact
    scale = np.array([1.0, 5.0])
    assert np.all(np.abs(np.array(a["q50"]) - np.quantile(data, 0.5, axis=0)) < 0.15 * scale)
    assert np.all(np.abs(np.array(a["q99"]) - np.quantile(data, 0.99, axis=0)) < 0.3 * scale)


def test_empty_train_split_gives_nulls(make_dataset):
    out = make_dataset(n_episodes=2, steps=2, split_cfg={"fractions": {"train": 0.0, "val": 1.0}})
    stats = json.loads((out / "stats.json").read_text())
    assert stats["fields"]["x"]["count"] == 0 and stats["fields"]["x"]["mean"] is None


def test_load_stats_missing(tmp_path):
    from contactkit.errors import ContactkitError

    with pytest.raises(ContactkitError, match="no stats.json"):
        load_stats(tmp_path)


def test_non_finite_rows_are_left_out():
    fs = FieldStats(Field("clearance", "float32", (None,), "m", "", "with gaps"))  # one channel
    fs.update(np.array([0.01, np.nan, 0.03, np.inf]))
    fs.update(np.array([0.05, 0.07, np.nan, np.nan]))
    r = fs.result()
    assert r["count"] == 4
    assert r["mean"] == pytest.approx([0.04]) and r["min"] == pytest.approx([0.01]) and r["max"] == pytest.approx([0.07])
