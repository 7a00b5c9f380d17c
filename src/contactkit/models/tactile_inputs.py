"""The input frames of the tactile grasp CNNs (thesis 6.3.1; docs/tactile.md), without torch: the model
(:mod:`contactkit.models.tactile`), its training and the serving half that runs it on the robot name the same
frames in the same order from here."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

GRASP_INPUTS = ("image_left", "image_right", "reference_left", "reference_right", "start_left", "start_right")
"""The grasp CNN's inputs, in its forward's order (the first four for a model with ``start`` false)."""


def grasp_inputs(cfg: Any) -> tuple[str, ...]:
    """The inputs a grasp CNN of config ``cfg`` (a TactileGraspConfig or its dict; ``start`` default true) reads."""
    start = cfg.get("start", True) if isinstance(cfg, Mapping) else cfg.start
    return GRASP_INPUTS if start else GRASP_INPUTS[:4]
