"""Samples of kind ``tactile_grasp`` (thesis 6.4.2.2-6.4.2.3): one per grasped frame of a labelled tactile
episode, both sensors. Fields: :mod:`contactkit.datasets.tactile_grasp`."""

from __future__ import annotations

from typing import Any, Iterator, Mapping

import numpy as np

from contactkit.catalog import SAMPLE_BUILDERS
from contactkit.datasets.tactile_grasp import DEFAULT_TASKS
from contactkit.pipeline.samples.tactile_common import SIDES, open_tactile

__all__ = ["build_samples"]


@SAMPLE_BUILDERS.register("tactile_grasp")
def build_samples(group, labels, config: Mapping[str, Any]) -> Iterator[dict]:
    ep = open_tactile(group, labels, config, DEFAULT_TASKS)
    if not ep.wanted:
        return
    t, grasped, grasp = ep.label("t"), ep.label("grasped"), ep.label("grasp")
    delta, w, contact = ep.label("delta"), ep.label("w"), ep.label("contact")
    refs = {s: ep.frame(s, 0) for s in SIDES}
    held = np.flatnonzero(grasped)
    # each grasp's first grasped frame (g_0 of δ_t = g_t⁻¹ g_0): the grasp-start images
    first = {int(g): int(k) for k, g in zip(held[::-1], grasp[held][::-1])}
    starts = {k0: {s: ep.frame(s, k0) for s in SIDES} for k0 in set(first.values())}
    for k in held:
        st = starts[first[int(grasp[k])]]
        yield {
            "image_left": ep.frame("left", int(k)), "image_right": ep.frame("right", int(k)),
            "reference_left": refs["left"], "reference_right": refs["right"],
            "start_left": st["left"], "start_right": st["right"],
            "delta": delta[k].astype(np.float32), "has_delta": np.bool_(np.isfinite(delta[k]).all()),
            "wrench": w[k].astype(np.float32), "contact": np.bool_(contact[k]),
            "object": np.int64(ep.object_code), "task": np.int64(ep.task_code), "grasp": np.int64(grasp[k]),
            "t_ns": np.int64(t[k]),
        }
