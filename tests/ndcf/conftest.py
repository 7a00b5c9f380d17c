"""Shared fixture of the ndcf tests: five real Drake presses through fem_generate and the ndcf job."""

from __future__ import annotations

import pytest

COARSE = ["+generate.press.terrain_cell=0.004"]  # fewer convex terrain pieces: faster presses


@pytest.fixture(scope="session")
def press_job(tmp_path_factory):
    """(raw, out, generate result, ndcf result): presses 0-2 good (box, curves, ridges), 3 rejected, 4 not at rest."""
    pytest.importorskip("pydrake")
    from contactkit.pipeline import jobs

    root = tmp_path_factory.mktemp("ndcf")
    raw, out = root / "raw", root / "out"
    gen = jobs.run("fem_generate", [f"out={raw}", "generate.episodes=5", "generate.terrain=all", "workers=0",
                                    "+generate.per_press.3.poissons_ratio=0.5",
                                    "+generate.per_press.4.hold=0.0", *COARSE])
    lab = jobs.run("ndcf", [f"raw={raw}", f"out={out}", "workers=0", "samples.rotations=4",
                            "ndcf_label.params.n_query=8000", "ndcf_label.params.n_surface=6000",
                            "ndcf_label.params.n_nominal=4000"])
    return raw, out, gen, lab


