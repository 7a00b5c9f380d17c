"""Meshes, ``object`` / ``environment`` / ``calibration.ft_env`` and ``/ft_env/wrench`` of robot episodes
(docs/raw-format.md, "Meshes"): the validator, ``raw_inputs``, the mesh reader and the robot ingester,
against files written by trimesh and the MCAP writer."""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh
import zarr
from helpers_raw import T0, basic_meta, edit_yaml, write_basic

from contactkit.errors import EpisodeError
from contactkit.geometry.transforms import make_pose
from contactkit.pipeline.ingest import ingest_episode, raw_inputs
from contactkit.pipeline.sources import load_episode_meta, read_mesh
from contactkit.pipeline.sources.limits import ReadBudget
from contactkit.pipeline.sources.mesh import closed_mesh_problem
from contactkit.sim.raw_writer import RawEpisodeWriter

X_WO = make_pose(None, [0.5, 0.0, 0.05])
X_WN = make_pose(None, [0.5, 0.0, 0.01])
X_WA = make_pose(None, [0.5, 0.0, 0.0])
ENV_BIAS = np.array([0.5, -0.1, 2.0, 0.01, 0.02, -0.03])


def mesh_episode(root, n=6, eid="ep_000000", **meta_over):
    box = trimesh.creation.box([0.03, 0.02, 0.08])
    plate = trimesh.creation.box([0.2, 0.2, 0.01])
    meta = basic_meta(object={"name": "rectangle", "mesh": "meshes/object.ply", "X_WO": X_WO, "fixture": "plate"},
                      environment={"name": "plate", "mesh": "meshes/environment.ply", "X_WN": X_WN}, **meta_over)
    meta["calibration"]["ft_env"] = {"X_WA": X_WA, "bias": ENV_BIAS}
    with RawEpisodeWriter(root, eid, meta) as w:
        write_basic(w, n)
        for k in range(n):
            w.ft_env_wrench(T0 + k * 10_000_000, ENV_BIAS + [0, 0, -0.1 * k, 0, 0, 0])
        assert w.mesh("object", box.vertices, box.faces) == "meshes/object.ply"
        w.mesh("environment", plate.vertices, plate.faces)
    return root / eid


def test_validator_keeps_object_environment_and_ft_env(tmp_path):
    m = load_episode_meta(mesh_episode(tmp_path))
    assert m["object"]["name"] == "rectangle" and m["object"]["fixture"] == "plate"
    np.testing.assert_allclose(m["object"]["X_WO"], X_WO)
    assert m["environment"]["mesh"] == "meshes/environment.ply"
    np.testing.assert_allclose(m["calibration"]["ft_env"]["bias"], ENV_BIAS)
    assert m["topics"]["ft_env_wrench"] == "/ft_env/wrench"
    assert m["calibration"]["time_offset_ns"]["ft_env"] == 0


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["object"].update(mesh="../outside.ply"), "object.mesh must be meshes/<name>.ply"),
    (lambda d: d["object"].update(mesh="meshes/sub/o.ply"), "object.mesh must be meshes/<name>.ply"),
    (lambda d: d["object"].pop("X_WO"), "object.X_WO is required"),
    (lambda d: d["object"].update(fixture="hand"), "object.fixture must be one of plate, stand"),
    (lambda d: d["object"].update(colour="red"), "colour"),
    (lambda d: d["environment"].update(X_WN=np.eye(4).tolist()[:3]), "environment.X_WN"),
    (lambda d: d["calibration"]["ft_env"].pop("X_WA"), "calibration.ft_env.X_WA is required"),
    (lambda d: d["calibration"]["ft_env"].update(X_EF=np.eye(4).tolist()), "X_EF"),
])
def test_validator_refuses_bad_keys_with_one_line(tmp_path, edit, match):
    ep = mesh_episode(tmp_path)
    edit_yaml(ep, edit)
    with pytest.raises(EpisodeError, match=match) as err:
        load_episode_meta(ep)
    assert "\n" not in str(err.value)


def test_fem_kinds_keep_their_own_object(tmp_path):
    ep = mesh_episode(tmp_path)
    edit_yaml(ep, lambda d: d.update(kind="fem_push", object={"shape": "rectangle", "size_m": [0.1, 0.05]}))
    assert load_episode_meta(ep)["object"] == {"shape": "rectangle", "size_m": [0.1, 0.05]}


def test_raw_inputs_hash_meshes_but_only_regular_files_inside(tmp_path):
    ep = mesh_episode(tmp_path / "raw")
    outside = tmp_path / "elsewhere.ply"
    outside.write_bytes((ep / "meshes" / "object.ply").read_bytes())
    os.symlink(outside, ep / "meshes" / "leaving.ply")
    os.mkfifo(ep / "meshes" / "fifo.ply")
    os.symlink(ep / "meshes" / "object.ply", ep / "meshes" / "inside.ply")
    rels = [p.relative_to(ep).as_posix() for p in raw_inputs(ep)]
    assert "meshes/object.ply" in rels and "meshes/environment.ply" in rels and "meshes/inside.ply" in rels
    assert "meshes/leaving.ply" not in rels and "meshes/fifo.ply" not in rels


def test_read_mesh_round_trip_and_refusals(tmp_path):
    ep = mesh_episode(tmp_path)
    box = trimesh.creation.box([0.03, 0.02, 0.08])
    m = read_mesh(ep / "meshes" / "object.ply", root=ep)
    np.testing.assert_allclose(m.vertices, box.vertices)
    np.testing.assert_array_equal(m.faces, box.faces)
    assert closed_mesh_problem(m.vertices, m.faces) is None
    # a hole, an inward winding, one triangle's winding flipped
    assert "hole" in closed_mesh_problem(box.vertices, box.faces[1:])
    assert "wound inwards" in closed_mesh_problem(box.vertices, box.faces[:, ::-1])
    flipped = box.faces.copy()
    flipped[0] = flipped[0, ::-1]
    assert "not closed" in closed_mesh_problem(box.vertices, flipped)

    def write(name, verts, faces):
        path = ep / "meshes" / f"{name}.ply"
        path.write_bytes(trimesh.Trimesh(verts, faces, process=False).export(file_type="ply"))
        return path

    with pytest.raises(EpisodeError, match="open.ply: mesh is not closed"):
        read_mesh(write("open", box.vertices, box.faces[1:]), label="open.ply", root=ep)
    data = (ep / "meshes" / "object.ply").read_bytes()
    (ep / "meshes" / "cut.ply").write_bytes(data[:-40])
    with pytest.raises(EpisodeError, match="truncated PLY"):
        read_mesh(ep / "meshes" / "cut.ply", root=ep)
    with pytest.raises(EpisodeError, match="max_cells"):
        read_mesh(ep / "meshes" / "object.ply", root=ep, budget=ReadBudget(max_cells=10))
    with pytest.raises(EpisodeError, match="not a regular file|FIFO"):
        os.mkfifo(ep / "meshes" / "pipe.ply")
        read_mesh(ep / "meshes" / "pipe.ply", root=ep)


def test_ingest_stores_meshes_and_the_environment_wrench(tmp_path):
    ep = mesh_episode(tmp_path / "raw")
    info = ingest_episode(ep, tmp_path / "store" / "ep", {})
    g = zarr.open_group(tmp_path / "store" / "ep", mode="r")
    assert info["streams"]["ft_env_wrench"] == 6 and info["streams"]["mesh_object"] == 12
    np.testing.assert_allclose(g["ft_env_wrench/data"][:, 2], -0.1 * np.arange(6), atol=1e-12)  # bias removed
    assert g["ft_env_wrench"].attrs["frame"] == "A"
    assert g["mesh_object/faces"].shape == (12, 3) and g["mesh_object"].attrs["name"] == "rectangle"
    np.testing.assert_allclose(g["mesh_environment"].attrs["X_WN"], X_WN)
    assert set(g.attrs["provenance"]["inputs"]) >= {"meshes/object.ply", "meshes/environment.ply"}


@pytest.mark.parametrize("damage, match", [
    (lambda ep: (ep / "meshes" / "object.ply").unlink(), "meshes/object.ply: missing"),
    (lambda ep: (ep / "meshes" / "object.ply").write_bytes(trimesh.Trimesh(
        trimesh.creation.box([0.03, 0.02, 0.08]).vertices, trimesh.creation.box([0.03, 0.02, 0.08]).faces[2:],
        process=False).export(file_type="ply")), "meshes/object.ply: mesh is not closed"),
])
def test_ingest_quarantines_a_missing_or_open_mesh(tmp_path, damage, match):
    ep = mesh_episode(tmp_path / "raw")
    damage(ep)
    with pytest.raises(EpisodeError, match=match):
        ingest_episode(ep, tmp_path / "store" / "ep", {})
    assert not (tmp_path / "store" / "ep").exists()


def test_env_wrench_needs_its_calibration(tmp_path):
    ep = mesh_episode(tmp_path / "raw")
    edit_yaml(ep, lambda d: d["calibration"].pop("ft_env"))
    with pytest.raises(EpisodeError, match="/ft_env/wrench has no calibration.ft_env"):
        ingest_episode(ep, tmp_path / "store" / "ep", {})
