"""Deterministic splits by group key."""

from __future__ import annotations

import hashlib
from collections import Counter

import pytest

from contactkit.datasets.splits import assign_split, hash_unit, resolve_split_config
from contactkit.errors import ContactkitError

KEYS = [f"ep_{i:05d}" for i in range(1000)]


def test_hash_unit_is_sha256_of_seed_and_key():
    digest = hashlib.sha256(b"3:ep_1").digest()
    assert hash_unit("ep_1", 3) == int.from_bytes(digest[:8], "big") / 2**64
    assert 0 <= hash_unit("x") < 1


def test_deterministic_and_seed_dependent():
    a = [assign_split(k) for k in KEYS]
    assert a == [assign_split(k) for k in KEYS]
    b = [assign_split(k, seed=1) for k in KEYS]
    assert a != b


def test_fractions_roughly_right_on_1000_keys():
    counts = Counter(assign_split(k) for k in KEYS)
    assert set(counts) == {"train", "val", "test"}
    # Binomial std on 1000 draws is ~13 (train) / ~9.5 (val, test): 4 sigma.
    assert abs(counts["train"] - 800) < 55
    assert abs(counts["val"] - 100) < 40
    assert abs(counts["test"] - 100) < 40


def test_cut_follows_fraction_order_and_zero_fraction_is_empty():
    fr = {"train": 0.5, "val": 0.0, "test": 0.5}
    for k in KEYS[:200]:
        s = assign_split(k, fr)
        assert s == ("train" if hash_unit(k) < 0.5 else "test")


def test_holdout_wins_over_hash():
    held = [k for k in KEYS[:50] if assign_split(k) == "train"][:3]
    holdout = {"test_unseen": held}
    for k in held:
        assert assign_split(k, holdout=holdout) == "test_unseen"
    others = [k for k in KEYS[:50] if k not in held]
    assert [assign_split(k, holdout=holdout) for k in others] == [assign_split(k) for k in others]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(fractions={"train": 0.8, "val": 0.1}), "sum to 1"),
        (dict(fractions={"train": 1.2, "val": -0.2}), ">= 0"),
        (dict(holdout={"a": ["x"], "b": ["x"]}), "held out in both"),
        (dict(holdout={"a": "x"}), "list of group keys"),
    ],
)
def test_bad_config_raises(kwargs, match):
    with pytest.raises(ContactkitError, match=match):
        assign_split("x", **kwargs)


def test_resolve_split_config():
    cfg = resolve_split_config({"holdout": {"test_unseen": ["b", "a"]}, "seed": 2}, default_by="tool")
    assert cfg == {
        "by": "tool",
        "holdout_by": "tool",
        "fractions": {"train": 0.8, "val": 0.1, "test": 0.1},
        "holdout": {"test_unseen": ["a", "b"]},
        "seed": 2,
    }
    with pytest.raises(ContactkitError, match="split config: unknown keys"):
        resolve_split_config({"fraction": {}})
    with pytest.raises(ContactkitError, match="split name"):
        resolve_split_config({"holdout": {"../x": ["a"]}})


def test_holdout_by_another_key():
    """Hash episodes into train/val/test but keep a whole tool apart."""
    hold = {"test_unseen": ["spatula_d"]}
    for i in range(50):
        ep = f"ep_{i:06d}"
        assert assign_split(ep, holdout=hold, holdout_key="spatula_d") == "test_unseen"
        assert assign_split(ep, holdout=hold, holdout_key="spatula_a") == assign_split(ep)
