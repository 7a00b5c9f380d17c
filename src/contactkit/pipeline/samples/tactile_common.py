"""What the chapter VI sample builders share (``tactile_depth``, ``tactile_grasp``, ``tacgraph``): the episode's
``tactile`` labels, its GelSight frames and calibration, read once and checked (docs/tactile.md)."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from contactkit.datasets.tactile_common import OBJECT_CODES, TASK_CODES, TactileDataConfig, code
from contactkit.errors import EpisodeError

__all__ = ["TactileEpisode", "open_tactile"]

SIDES = ("left", "right")


class TactileEpisode:
    """One labelled tactile episode: ``meta``, ``labels`` (the label group), ``frames(side)`` (N, H, W, 3),
    ``reference(side)`` (frame 0), the calibration per side and the object/task codes."""

    def __init__(self, group, labels, cfg: TactileDataConfig):
        self.group, self.cfg = group, cfg
        self.meta = dict(group.attrs.get("episode", {}))
        self.eid = str(self.meta.get("episode_id", "?"))
        if labels is None or cfg.label not in labels:
            raise EpisodeError(f"{self.eid}: no {cfg.label!r} label (run the tactile_label stage first)")
        self.labels = labels[cfg.label]
        self.task = str(self.meta.get("task", ""))
        self.task_code = code(TASK_CODES, self.task)
        self.object_name = str((self.meta.get("object") or {}).get("name", ""))
        self.object_code = code(OBJECT_CODES, self.object_name)
        self.gelsight = self.meta["calibration"]["gelsight"]
        n = self.labels["t"].shape[0]
        for side in SIDES:
            if self.group[f"gelsight_{side}/data"].shape[0] != n:
                raise EpisodeError(f"{self.eid}: gelsight_{side} has {self.group[f'gelsight_{side}/data'].shape[0]} "
                                   f"frames but the labels have {n} (relabel the episode)")

    @property
    def wanted(self) -> bool:
        return self.task in self.cfg.tasks

    def label(self, name: str) -> np.ndarray:
        return np.asarray(self.labels[name][:])

    def frame(self, side: str, k: int) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(self.group[f"gelsight_{side}/data"][k], np.uint8))

    def frames(self, side: str) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(self.group[f"gelsight_{side}/data"][:], np.uint8))

    def calibration(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """(gel_size_m (2,), image_axes_G (2, 3)) float32 of one sensor."""
        g = self.gelsight[side]
        return np.asarray(g["gel_size_m"], np.float32), np.asarray(g["image_axes_G"], np.float32)

    def X_PG(self, k: int) -> np.ndarray:
        """(2, 4, 4) the gels' poses (left, right) in P at frame k's opening."""
        from contactkit.pipeline.tactile_stages import gel_poses_E, grasp_frame_E

        w = float(self.labels["width"][k])
        gels = gel_poses_E(self.gelsight, w)
        X_PE = np.linalg.inv(grasp_frame_E(self.gelsight, w))
        return np.stack([X_PE @ gels[s] for s in SIDES])


def open_tactile(group, labels, config: Mapping[str, Any] | None, default_tasks: tuple[str, ...]) -> TactileEpisode:
    return TactileEpisode(group, labels, TactileDataConfig.from_mapping(config, default_tasks))
