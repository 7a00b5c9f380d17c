"""What the chapter VI dataset kinds (``tactile_depth``, ``tactile_grasp``, ``tacgraph``) share: the codes of
objects, environments, sensors and tasks, and the sample settings every builder takes (docs/tactile.md,
"Dataset kinds").

The object codes follow the thesis's table order (Table 6.1: the three train objects, then the three
held-out ones); a name not in the table is coded −1.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from contactkit.config import from_mapping as _from_mapping
from contactkit.errors import ContactkitError

__all__ = ["OBJECT_CODES", "ENVIRONMENT_CODES", "SIDE_CODES", "TASK_CODES", "TASKS", "TactileDataConfig", "code"]

OBJECT_CODES = {"cylinder": 0, "rectangle": 1, "quarter_cylinder": 2, "slanted_rectangle": 3, "wrench": 4,
                "screwdriver": 5}
ENVIRONMENT_CODES = {"step_plate": 0}
SIDE_CODES = {"left": 0, "right": 1}
TASK_CODES = {"depth": 0, "displace": 1, "poke": 2}
TASKS = tuple(TASK_CODES)


def code(table: Mapping[str, int], name: Any) -> int:
    """``table[name]``, or −1 for a name not in it."""
    return int(table.get(str(name), -1))


@dataclasses.dataclass(frozen=True)
class TactileDataConfig:
    """The settings of a chapter VI sample builder (its ``samples@<kind>`` section; other keys are ignored)."""

    tasks: tuple[str, ...] = TASKS
    """Which tasks' episodes (episode.yaml's ``task``) give samples; the others give none."""
    label: str = "tactile"
    """Label group in labels.zarr (written by the ``tactile_label`` stage)."""

    @classmethod
    def from_mapping(cls, cfg: Mapping[str, Any] | None, default_tasks: tuple[str, ...] = TASKS) -> "TactileDataConfig":
        cfg = dict(cfg or {})
        cfg.setdefault("tasks", list(default_tasks))
        out = _from_mapping(cls, cfg, what="tactile samples", ignore_unknown=True, tuples=True)
        bad = [t for t in out.tasks if t not in TASK_CODES]
        if bad or not out.tasks:
            raise ContactkitError(f"tactile samples: tasks must be a non-empty list of {', '.join(TASKS)}, "
                                  f"got {list(out.tasks)!r}")
        return out
