"""Serving: export, registry, inference service and robot-side runtime. Runs
with the core install plus the ``serve`` extra (no torch: the ONNX runtime);
``export_model`` and the torch runtime need the ``export`` extra (``serve``
plus torch).

- :func:`export_model` (``contactkit serve export``): checkpoint -> exported
  model directory (config.json, model.safetensors, stats.json, onnx/, card.md);
  :mod:`contactkit.serve.spec` documents the format.
- :class:`Registry` (``contactkit registry …``): versions, aliases, verified
  pulls and the offline cache, on a path, an fsspec URL or the service.
- :func:`create_app` / :func:`serve` (``contactkit serve run``): the HTTP service.
- :func:`load`: a predictor from ``name@alias`` or a directory, for the
  controllers on the robot PC.
- :func:`demo_roundtrip`: the end-to-end path the demo runs after training.

Families plug in by name through :mod:`contactkit.serve.families`. Names
here import lazily, so ``import contactkit.serve`` costs nothing.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "export_model": "contactkit.serve.export",
    "Registry": "contactkit.serve.registry",
    "parse_ref": "contactkit.serve.registry",
    "create_app": "contactkit.serve.service",
    "serve": "contactkit.serve.service",
    "load": "contactkit.serve.runtime",
    "load_dir": "contactkit.serve.runtime",
    "demo_roundtrip": "contactkit.serve.demo",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'contactkit.serve' has no attribute {name!r}")
