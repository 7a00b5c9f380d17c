"""Tiny contact-dynamics checkpoints for the serve tests (8-16 wide, no training)."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel
from contactkit.train.checkpoint import save_checkpoint

STATS = {"fields": {
    "wrench": {"mean": [0.1, -0.2, 1.5, 0.0, 0.01, 0.0], "std": [2.0, 2.0, 3.0, 0.1, 0.1, 0.05]},
    "line": {"mean": [0.0, 0.0, -0.1], "std": [0.02, 0.03, 0.01]},
    "action": {"mean": [0.0] * 6, "std": [0.01] * 3 + [0.05] * 3},
    "delta_a": {"mean": [0.0] * 6, "std": [0.001] * 3 + [0.004] * 3},
}}


def small_model(variant: str = "full", seed: int = 0) -> ContactDynamicsModel:
    torch.manual_seed(seed)
    cfg = ContactDynamicsConfig(variant=variant, n_points=64, latent=16, wrench_embed=8, action_embed=8,
                                pointnet_widths=(16, 32), pointnet_head=(16,), wrench_hidden=(16,),
                                dynamics_hidden=(32,), offset_hidden=(16,), contact_hidden=(8,),
                                line_hidden=(16,), wrench_head_hidden=(16,), horizon=3)
    model = ContactDynamicsModel(cfg)
    model.set_normalization(STATS)
    return model.eval()


def make_checkpoint(path: Path, variant: str = "full", seed: int = 0, metrics: dict | None = None,
                    family: str = "contact_dynamics") -> Path:
    """checkpoint.pt of an untrained small model; with metrics also eval/metrics.json beside it."""
    model = small_model(variant, seed)
    path = Path(path)
    save_checkpoint(path, family=family, family_version="1", state_dict=model.state_dict(),
                    model_config=model.cfg.to_dict(), config={"model": {"family": family, **model.cfg.to_dict()},
                                                              "seed": seed},
                    data={"kind": "contact_dynamics", "manifest_hash": f"sha256:test{seed}", "dir": "/data"},
                    stats=STATS, train={"epochs": 1, "steps": 3, "seconds": 0.1, "best_val": 0.5})
    if metrics is not None:
        (path.parent / "eval").mkdir(exist_ok=True)
        (path.parent / "eval" / "metrics.json").write_text(json.dumps(metrics))
    return path


def observation(B: int = 2, P: int = 50, T: int = 3, seed: int = 0):
    """Random SI inputs: points (B,P,3) m, wrench_hist (B,4,6), actions (B,T,6), X_WE0 (B,4,4) float64."""
    g = torch.Generator().manual_seed(seed)
    X = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    X[:, :3, 3] = torch.randn(B, 3, generator=g, dtype=torch.float64) * 0.1
    return (torch.randn(B, P, 3, generator=g) * 0.05, torch.randn(B, 4, 6, generator=g),
            torch.randn(B, T, 6, generator=g) * 0.01, X)
