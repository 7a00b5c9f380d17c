"""Labelers: per-episode functions that turn episode-store streams into
training labels under ``<out>/labels.zarr/<episode_id>/<label>`` (see
docs/labelers.md for each labeler's algorithm, parameters and output arrays).

- ``contact_line``: binary contact and contact line from scans (thesis 3.3.3).
"""

from contactkit.pipeline.labelers.contact_line import (
    ContactLineConfig,
    ContactLineLabel,
    label_contact_line,
    label_episode_contact_lines,
    line_error,
)

__all__ = [
    "ContactLineConfig",
    "ContactLineLabel",
    "label_contact_line",
    "label_episode_contact_lines",
    "line_error",
]
