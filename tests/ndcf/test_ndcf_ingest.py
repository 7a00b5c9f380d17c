"""Ingest of kind fem_press: the store groups, and the bad inputs it rejects (no Drake needed)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from contactkit.errors import EpisodeError
from contactkit.pipeline.ingest import ingest_episode, ingesters
from contactkit.sim.fem_mesh import cube_tet_mesh
from contactkit.sim.fem_press import PressConfig, PressResult, first_contact_gap, sample_press, write_press_episode


def _press(tmp_path, index=0):
    cfg = PressConfig(cells=2)
    spec = sample_press(cfg, "box", seed=0, index=index)
    # A rigid "press": the nominal mesh carried to the final wrist pose.
    X_WE = spec.X_WE0.copy()
    X_WE[2, 3] -= spec.gap + spec.depth
    v_E, _ = cube_tet_mesh(cfg.sponge_size, cfg.cells, center=(0, 0, cfg.sponge_size / 2))
    res = PressResult(vertices_W=v_E @ X_WE[:3, :3].T + X_WE[:3, 3], vertex_speed=np.zeros(len(v_E)), X_WE=X_WE,
                      w_E=np.array([0.0, 0.0, -2.0, 0.0, 0.0, 0.0]),
                      contacts=[{"vertices": np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0.0]]), "polygons": [[0, 1, 2]],
                                 "F_Ac_W": np.array([0, 0, 2.0, 0, 0, 0]), "p_WC": np.zeros(3), "area": 5e-5}],
                      t_rest=0.5, wall_s=0.0, steps=50, wrist_tracking_error=0.0)
    return write_press_episode(tmp_path / "raw", cfg, spec, res), spec, cfg


def test_sampled_press_starts_just_above_first_contact():
    cfg = PressConfig()
    for i, kind in enumerate(["box", "curves", "ridges"]):
        spec = sample_press(cfg, kind, seed=1, index=i)
        assert spec.gap == pytest.approx(cfg.approach, abs=2e-4)
        # Moving the wrist down by the gap closes it (the geometry, not the simulator).
        X = spec.X_WE0.copy()
        X[2, 3] -= spec.gap
        assert abs(first_contact_gap(X, cfg.sponge_size, spec.terrain)) < 2e-4
        R = spec.X_WE0[:3, :3]
        assert R[2, 2] < -np.cos(0.3 * np.sqrt(3)) + 1e-9  # E's z points down, within the ±0.3 rad offsets


def test_ingest_fem_press_groups(tmp_path):
    assert "fem_press" in ingesters()
    d, spec, cfg = _press(tmp_path)
    info = ingest_episode(d, tmp_path / "ep", {})
    assert info["kind"] == "fem_press"
    g = zarr.open_group(tmp_path / "ep", mode="r")
    np.testing.assert_allclose(g["ee_pose/data"][0][2, 3], spec.X_WE0[2, 3] - spec.gap - spec.depth)
    assert g["wrench"].attrs["frame"] == "F" and g.attrs["episode"]["calibration"]["ft"]["X_EF"] == np.eye(4).tolist()
    assert g["fem_deformed/vertices"].shape == (1, 27, 3) and g["fem_nominal/tets"].shape == (48, 4)
    assert g["contact/F_Ac_W"].shape == (1, 6) and list(g["contact/polygon_offsets"][:]) == [0, 3]
    assert set(g.attrs["provenance"]["inputs"]) >= {"episode.yaml", "fem/wrench.json", "fem/terrain.vtk"}


@pytest.mark.parametrize("damage, match", [
    ("missing", "missing contact.json"),
    ("nan_wrench", "w_E"),
    ("bad_pose", "rigid transform"),
    ("truncated_mesh", "truncated|malformed|connectivity"),
])
def test_ingest_rejects_bad_press(tmp_path, damage, match):
    d, _, _ = _press(tmp_path)
    fem = d / "fem"
    if damage == "missing":
        (fem / "contact.json").unlink()
    elif damage in ("nan_wrench", "bad_pose"):
        doc = json.loads((fem / "wrench.json").read_text())
        if damage == "nan_wrench":
            doc["w_E"][0] = float("nan")
        else:
            doc["X_WE"][0][0] = 2.0
        (fem / "wrench.json").write_text(json.dumps(doc))
    else:
        text = (fem / "sponge_deformed.vtk").read_text()
        (fem / "sponge_deformed.vtk").write_text(text[: len(text) * 2 // 3])
    with pytest.raises(EpisodeError, match=match):
        ingest_episode(d, tmp_path / "ep", {})
    assert not (tmp_path / "ep").exists()
