"""Fixtures for the dataset tests: a factory of packed toy datasets."""

from __future__ import annotations

from pathlib import Path

import pytest
from toy_kind import TOY, toy_samples

from contactkit.datasets.shards import pack_shards, stage_episode_samples


@pytest.fixture
def make_dataset(tmp_path):
    """``make(name, n_episodes, steps, **pack_kwargs) -> dataset dir`` of the toy kind."""

    def make(
        name: str = "ds",
        n_episodes: int = 12,
        steps: int = 7,
        order=None,
        **pack_kwargs,
    ) -> Path:
        root = tmp_path / name
        staged = []
        ids = list(range(n_episodes)) if order is None else order
        for e in ids:
            eid = f"ep_{e:03d}"
            dest = root / "staging" / eid
            stage_episode_samples(TOY, eid, eid, toy_samples(e, steps), dest)
            staged.append(dest)
        pack_kwargs.setdefault("provenance", {"inputs": {"raw/a.mcap": "0" * 64}, "config": {"k": 1}})
        out = root / "out"
        pack_shards(TOY, staged, out, **pack_kwargs)
        return out

    return make
