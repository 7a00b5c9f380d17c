"""Samples of kind ``tactile_depth`` (thesis 6.4.2.1): one per (grasped frame with a fixture-known depth,
sensor) of a labelled tactile episode. Fields: :mod:`contactkit.datasets.tactile_depth`."""

from __future__ import annotations

from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.catalog import SAMPLE_BUILDERS
from contactkit.datasets.tactile_common import SIDE_CODES
from contactkit.datasets.tactile_depth import DEFAULT_TASKS
from contactkit.pipeline.samples.tactile_common import SIDES, open_tactile

__all__ = ["build_samples"]


@SAMPLE_BUILDERS.register("tactile_depth")
def build_samples(group, labels, config: Mapping[str, Any]) -> Iterator[dict]:
    ep = open_tactile(group, labels, config, DEFAULT_TASKS)
    if not ep.wanted:
        return
    t = ep.label("t")
    grasped, held, grasp = ep.label("grasped"), ep.label("held"), ep.label("grasp")
    threshold = float(ep.labels.attrs.get("contact_threshold_m", 1e-5))
    refs = {s: ep.frame(s, 0) for s in SIDES}
    cal = {s: ep.calibration(s) for s in SIDES}
    for k in np.flatnonzero(grasped & held):
        X_PG = ep.X_PG(int(k))
        for i, side in enumerate(SIDES):
            depth = np.asarray(ep.labels[f"depth_{side}"][k], np.float32)
            yield {
                "image": ep.frame(side, int(k)), "reference": refs[side],
                "depth": depth, "mask": depth > threshold,
                "X_PG": X_PG[i], "gel_size_m": cal[side][0], "image_axes_G": cal[side][1],
                "side": np.int64(SIDE_CODES[side]), "object": np.int64(ep.object_code),
                "task": np.int64(ep.task_code), "grasp": np.int64(grasp[k]), "t_ns": np.int64(t[k]),
            }
