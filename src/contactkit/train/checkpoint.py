"""Checkpoints in training: the format of :mod:`contactkit.checkpoint` (re-exported here for the
scripts and tests that import it from this path) and :func:`load_model`, which builds the model
through train's family registry.
"""

from __future__ import annotations

from pathlib import Path

from contactkit.checkpoint import FORMAT, FORMAT_VERSION, load_checkpoint, save_checkpoint

__all__ = ["FORMAT", "FORMAT_VERSION", "load_checkpoint", "save_checkpoint", "load_model"]


def load_model(path: Path):
    """Checkpoint → (plain nn.Module in eval mode, checkpoint dict)."""
    from contactkit.train.registry import get_family

    ckpt = load_checkpoint(path)
    fam = get_family(ckpt["family"])
    model = fam.load_model(ckpt["model_config"], ckpt["state_dict"], ckpt["stats"])
    return model, ckpt
