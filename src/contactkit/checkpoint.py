"""The contactkit checkpoint format: one file every later step loads the same way.

``checkpoint.pt`` is a plain dict saved with ``torch.save`` and read with
``torch.load(weights_only=True)`` (no pickled classes):

    format            "contactkit.checkpoint"
    format_version    1
    family            registered family name, e.g. "contact_dynamics"
    family_version    the family's version string
    state_dict        {name: tensor} of the plain nn.Module (not the LightningModule)
    model_config      plain dict, the family's typed config as fields
    config            the whole resolved training config (plain dict)
    data              {"kind", "manifest_hash", "dir"}: what it was trained on
    stats             the dataset's stats.json (normalisation)
    train             {"epochs", "steps", "seconds", "best_val"}
    contactkit        package version

This is the ground floor (train writes checkpoints, serve exports them): it imports
nothing of contactkit's parts, and torch only inside the functions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from contactkit.errors import ContactkitError

FORMAT = "contactkit.checkpoint"
FORMAT_VERSION = 1


def save_checkpoint(path: Path, *, family: str, family_version: str, state_dict: dict,
                    model_config: dict, config: dict, data: dict, stats: dict,
                    train: dict) -> Path:
    import torch

    from contactkit import __version__

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    obj = {"format": FORMAT, "format_version": FORMAT_VERSION, "family": family,
           "family_version": family_version,
           "state_dict": {k: v.detach().cpu().contiguous() for k, v in state_dict.items()},
           "model_config": model_config, "config": config, "data": data, "stats": stats,
           "train": train, "contactkit": __version__}
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Read a checkpoint without unpickling code (``weights_only=True``)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise ContactkitError(f"{path}: no such checkpoint")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds here
        raise ContactkitError(f"{path}: not a readable contactkit checkpoint ({type(exc).__name__})") from exc
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise ContactkitError(f"{path}: not a contactkit checkpoint (format field missing)")
    if obj.get("format_version", 0) > FORMAT_VERSION:
        raise ContactkitError(f"{path}: checkpoint format {obj['format_version']} is newer than this contactkit")
    return obj

