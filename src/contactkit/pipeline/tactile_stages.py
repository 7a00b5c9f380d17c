"""Old path of :mod:`contactkit.pipeline.shear_stages` (the shear job's stages, thesis chapter VII).

Importing this module registers the shear stages. ``configs/pipeline/shear.yaml`` names it under
``stage_modules``, and the job config is recorded in each shear dataset's ``manifest.json``
(``provenance.config.stage_modules``), so the job keeps naming this path until a release changes
the shear manifests on purpose. New code imports ``contactkit.pipeline.shear_stages``.
"""

from __future__ import annotations

from contactkit.pipeline.shear_stages import *  # noqa: F401,F403  (registers the stages)
from contactkit.pipeline.shear_stages import __all__  # noqa: F401
