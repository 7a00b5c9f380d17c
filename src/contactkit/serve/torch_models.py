"""What every family's torch half does with a plain model class: read its typed config from config.json,
declare its weight shapes without allocating, and build it from safetensors. Needs torch (the ``export``
extra); the torch-free halves import it only through their torch half."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from contactkit.errors import SchemaError

__all__ = ["typed_config", "declared_shapes", "build_model"]


def typed_config(config_cls, model_config: Mapping[str, Any], read=None):
    """``config_cls`` from config.json's ``model_config`` (SchemaError naming the problem); ``read`` is the
    class's reader (default ``config_cls.from_mapping``)."""
    read = read or config_cls.from_mapping
    try:
        return read(dict(model_config))
    except SchemaError as exc:
        raise SchemaError(f"model_config: {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"model_config: not a {config_cls.__name__} ({exc})") from exc


def declared_shapes(model_cls, cfg) -> dict[str, list[int]]:
    """{tensor name: shape} of the model ``cfg`` declares, built on the meta device (allocates nothing)."""
    with torch.device("meta"):
        return {k: list(v.shape) for k, v in model_cls(cfg).state_dict().items()}


def build_model(model_cls, cfg, state_dict: Mapping[str, Any]):
    """The plain module in eval mode with ``state_dict`` loaded; SchemaError when they disagree."""
    model = model_cls(cfg)
    missing, unexpected = model.load_state_dict(dict(state_dict), strict=False)
    if missing or unexpected:
        raise SchemaError(f"model.safetensors does not match model_config: missing {sorted(missing)[:3]}, "
                          f"unexpected {sorted(unexpected)[:3]}")
    return model.eval()
