"""Deprecated: the shear (thesis chapter VII) CLI verbs moved to :mod:`contactkit.cli_shear`.

This module re-exports them for one release and will then be removed; import from
``contactkit.cli_shear`` (``add_tactile_parsers`` is now ``add_shear_parsers``).
"""

from __future__ import annotations

from contactkit.cli_shear import (add_shear_parsers, datasets_export_lerobot, datasets_info, datasets_view,
                                  datasets_viz, label_shear, label_shear_main, sim_gelsight)

add_tactile_parsers = add_shear_parsers  # deprecated name

__all__ = ["add_tactile_parsers", "add_shear_parsers", "sim_gelsight", "label_shear", "datasets_export_lerobot",
           "datasets_viz", "datasets_info", "datasets_view", "label_shear_main"]
