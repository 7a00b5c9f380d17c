"""A checkpoint's predictions over one dataset episode, for ``contactkit datasets view --ckpt``.

The viewer (:mod:`contactkit.datasets.view`) reads shards and draws; this module runs the model, so the
viewer imports no model and the flow stays one-way (train may import datasets and models).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from contactkit.datasets.view import Episode
from contactkit.errors import ContactkitError, require

__all__ = ["contact_dynamics_predictions"]


def contact_dynamics_predictions(ckpt: Path, ep: Episode) -> dict[str, np.ndarray]:
    """A contact_dynamics checkpoint's prediction for each window of the episode.

    Returns ``line_W`` (N, T+1, 2, 3) in W and ``contact_prob`` (N, T+1): the
    state encoded from the window's first observation, unrolled over its actions.
    """
    require("torch", "train")
    import torch

    from contactkit.models.contact_dynamics import ContactDynamicsModel, encoder_inputs
    from contactkit.train.checkpoint import load_model

    model, meta = load_model(Path(ckpt))
    if meta.get("family") != "contact_dynamics" or not isinstance(model, ContactDynamicsModel):
        raise ContactkitError(f"--ckpt {ckpt}: family {meta.get('family')!r}; datasets view draws the "
                              "predictions of contact_dynamics checkpoints")
    keys = ("points", "wrench_hist", "action", "X_WE", "prev_wrench", "prev_action")
    b = {k: torch.as_tensor(np.stack([s[k] for s in ep.samples])) for k in keys if k in ep.samples[0]}
    if model.cfg.prev_step and model.cfg.uses_wrench and "prev_wrench" not in b:
        raise ContactkitError(f"--ckpt {ckpt}: the model reads prev_wrench, which this dataset lacks "
                              "(kind version < 3)")
    with torch.no_grad():
        state = model.encode(b["points"][:, 0], **encoder_inputs(model.cfg, b, 0))
        pred = model.unroll(state, b["action"], b["X_WE"][:, 0])
    return {"line_W": pred["line_W"].double().numpy(), "contact_prob": pred["contact_prob"].double().numpy()}
