"""The toy dataset kind and its samples, shared by the dataset tests."""

from __future__ import annotations

import numpy as np

from contactkit.datasets.kinds import DatasetKind, Field

TOY = DatasetKind(
    name="toy",
    version=1,
    fields=(
        Field("x", "float32", (3,), units="m", frame="W", doc="a point"),
        Field("step", "int64", (), doc="the step index"),
        Field("cloud", "float32", (None, 3), units="m", frame="W", doc="a ragged cloud"),
    ),
    doc="test kind",
)


def toy_samples(episode: int, steps: int):
    """Deterministic samples; values encode (episode, step) so tests can check identity."""
    rng = np.random.default_rng(episode)
    for s in range(steps):
        yield {
            "x": (rng.normal(size=3) + episode).astype(np.float32),
            "step": np.int64(s),
            "cloud": rng.normal(size=(1 + s % 4, 3)).astype(np.float32),
        }
