"""A tiny chapter III dataset for the train tests (the ``dataset`` fixture in conftest.py) and tiny sizes."""

from __future__ import annotations

from pathlib import Path

TINY = ["model.pointnet_widths=[8,16]", "model.latent=16", "model.wrench_embed=8", "model.action_embed=8",
        "model.dynamics_hidden=[16]", "model.offset_hidden=[16]", "model.contact_hidden=[8]",
        "model.line_hidden=[16]", "model.wrench_head_hidden=[16]", "batch_size=8", "logger=csv",
        "trainer.max_epochs=1", "trainer.enable_progress_bar=false"]


def make_dataset(root: Path) -> Path:
    """Spatula scene → contact_dynamics job → shards (5 episodes of 10 steps); returns the dataset dir."""
    from contactkit.pipeline import jobs
    from contactkit.sim.spatula import generate_spatula_episodes

    raw = root / "raw"
    generate_spatula_episodes(raw, episodes=5, seed=0, steps=10, tools=["spatula_a", "spatula_b", "spatula_d"])
    rep = jobs.run("contact_dynamics", [f"raw={raw}", f"out={root / 'out'}", "samples.n_points=64",
                                        "samples.split.fractions={train: 0.6, val: 0.2, test: 0.2}"])
    assert rep.exit_code(False) == 0, rep.errors
    return root / "out" / "datasets" / "contact_dynamics"
