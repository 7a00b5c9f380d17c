"""``contactkit datasets view`` (rerun recordings), ``datasets viz`` (PNG per kind) and
``label contact-line --png``, through the real entry point on tiny datasets of every kind.

ft_pose and contact_dynamics come from one simulated spatula episode (the ``ingest`` and
``contact_dynamics`` jobs), shear from one simulated GelSight episode (the ``shear`` job), ndcf
from hand-made presses of a cube packed with the real kind (a Drake press takes minutes).
Recordings are read back with rerun's own RRD reader.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from contactkit.cli import main as cli_main
from contactkit.datasets.kinds import get_kind
from contactkit.datasets.shards import pack_shards, read_manifest, stage_episode_samples

SPLIT_ALL_TRAIN = "{train: 1.0, val: 0.0, test: 0.0}"


# --------------------------------------------------------------------------- datasets


@pytest.fixture(scope="module")
def spatula(tmp_path_factory) -> dict[str, Path]:
    """ft_pose and contact_dynamics datasets of one spatula episode (12 commands)."""
    from contactkit.pipeline import jobs
    from contactkit.sim.spatula import generate_spatula_episodes

    root = tmp_path_factory.mktemp("spatula")
    raw = root / "raw"
    generate_spatula_episodes(raw, episodes=1, seed=0, steps=12, tools=["spatula_a"])
    cd = jobs.run("contact_dynamics", [f"raw={raw}", f"out={root / 'cd'}", "workers=0", "samples.n_points=64",
                                       f"samples.split.fractions={SPLIT_ALL_TRAIN}"])
    assert cd.exit_code(False) == 0, cd.errors
    ft = jobs.run("ingest", [f"raw={raw}", f"out={root / 'ft'}", "workers=0",
                             f"samples.split.fractions={SPLIT_ALL_TRAIN}"])
    assert ft.exit_code(False) == 0, ft.errors
    scan = sorted((raw / "spatula_s0_00000" / "scans").glob("*.ply"))
    return {"contact_dynamics": root / "cd" / "datasets" / "contact_dynamics",
            "ft_pose": root / "ft" / "datasets" / "ft_pose", "raw": raw, "scans": scan}


@pytest.fixture(scope="module")
def shear(tmp_path_factory) -> Path:
    from contactkit.pipeline import jobs
    from contactkit.sim.gelsight import GelsightSceneConfig, generate_gelsight_episodes

    root = tmp_path_factory.mktemp("shear")
    generate_gelsight_episodes(root / "raw", episodes=1, seed=1, config=GelsightSceneConfig(duration_s=1.2))
    rep = jobs.run("shear", [f"raw={root / 'raw'}", f"out={root / 'out'}", "workers=0",
                             "annotate.split.fractions.train=1.0", "annotate.split.fractions.val=0.0",
                             "annotate.split.fractions.test=0.0"])
    assert rep.exit_code(False) == 0, rep.errors
    return root / "out" / "datasets" / "shear"


def _cube_press(rng: np.random.Generator, copy: int, n: int = 12) -> dict[str, np.ndarray]:
    """One ndcf sample: a 5 cm cube whose bottom face is pushed in by a bump, in E (z up, bottom at z=0)."""
    a = 0.05
    u = np.linspace(0.0, a, n)
    U, V = np.meshgrid(u, u, indexing="ij")
    faces, tris = [], []
    for axis in range(3):
        for side in (0.0, a):
            P = np.zeros((n * n, 3))
            others = [i for i in range(3) if i != axis]
            P[:, others[0]], P[:, others[1]], P[:, axis] = U.ravel(), V.ravel(), side
            base = sum(len(f) for f in faces)
            for i in range(n - 1):
                for j in range(n - 1):
                    k = base + i * n + j
                    tris += [[k, k + n, k + 1], [k + 1, k + n, k + n + 1]]
            faces.append(P)
    verts = np.concatenate(faces)
    r2 = (verts[:, 0] - a / 2) ** 2 + (verts[:, 1] - a / 2 - 0.005 * copy) ** 2
    bottom = verts[:, 2] < 1e-9
    verts[bottom, 2] += 0.006 * np.exp(-r2[bottom] / 0.012 ** 2)
    surface = verts + rng.normal(0.0, 2e-4, verts.shape)
    contact = surface[:, 2] < 1e-3
    normals = np.zeros_like(surface)
    normals[:, 2] = 1.0
    partial = surface[surface[:, 0] < a / 2]
    q = rng.uniform(-0.01, a + 0.01, (200, 3))
    return {
        "query_points": q.astype(np.float32), "query_sdf": rng.normal(0, 0.01, 200).astype(np.float32),
        "surface_points": surface.astype(np.float32), "surface_normals": normals.astype(np.float32),
        "surface_contact": contact, "surface_contact_band": contact, "surface_contact_drake": contact,
        "surface_uniform": np.ones(len(contact), bool),
        "nominal_points": q.astype(np.float32),
        "nominal_sdf": rng.normal(0, 0.01, 200).astype(np.float32), "nominal_normals": normals[:200].astype(np.float32),
        "nominal_surface": np.zeros(200, bool), "partial_points": partial.astype(np.float32),
        "partial_camera": (np.arange(len(partial)) % 3).astype(np.int8),
        "wrench": np.array([0.1, -0.2, 9.0 + copy, 0.01, 0.02, 0.0], np.float32),
        "mesh_vertices": verts.astype(np.float32), "mesh_triangles": np.array(tris, np.int32),
        "X_WE": np.eye(4), "rotation": np.int64(copy), "rotation_angle": np.float32(0.0),
        "mirrored": np.bool_(False), "terrain": np.int64(0), "contact_area": np.float32(contact.mean() * 0.015),
    }


@pytest.fixture(scope="module")
def ndcf(tmp_path_factory) -> Path:
    kind = get_kind("ndcf")
    root = tmp_path_factory.mktemp("ndcf")
    rng = np.random.default_rng(0)
    staged = []
    for e in range(2):
        dest = root / "staging" / f"press_{e}"
        stage_episode_samples(kind, f"press_{e}", f"press_{e}", [_cube_press(rng, c) for c in range(3)], dest)
        staged.append(dest)
    pack_shards(kind, staged, root / "ndcf", split_cfg={"fractions": {"train": 1.0}},
                provenance={"inputs": {}, "config": {}})
    return root / "ndcf"


# --------------------------------------------------------------------------- reading recordings


def read_rrd(path: Path) -> tuple[Counter, set[str], set[str], dict]:
    """(rows per temporal entity, static entities, timelines, {entity: [record batches]})."""
    from rerun.chunk import RrdReader

    rows, static, timelines, batches = Counter(), set(), set(), {}
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.is_static:
            static.add(chunk.entity_path)
            continue
        rows[chunk.entity_path] += chunk.num_rows
        timelines.update(chunk.timeline_names)
        batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return rows, static, timelines, batches


def column(batches: dict, entity: str, component: str) -> list:
    """Values of one component of an entity, in step order."""
    pairs = []
    for rb in batches[entity]:
        pairs += zip(rb.column("step").to_pylist(), rb.column(component).to_pylist())
    return [v for _, v in sorted(pairs, key=lambda p: p[0])]


def view(tmp_path: Path, dataset: Path, episode: str, *extra: str) -> tuple[Counter, set, set, dict]:
    rrd = tmp_path / f"{dataset.name}.rrd"
    assert cli_main(["datasets", "view", str(dataset), "--episode", episode, "--out", str(rrd), *extra]) == 0
    return read_rrd(rrd)


def _episode(dataset: Path) -> tuple[str, int]:
    """(first episode id, its sample count) of a single-split dataset."""
    from contactkit.datasets.view import list_episodes, read_episode

    manifest = read_manifest(dataset)
    split = next(s for s, info in manifest["splits"].items() if info["samples"])
    ep = list_episodes(dataset, split)[split][0]
    return ep, len(read_episode(dataset, ep, split).samples)


WRENCH = {f"/wrench/{n}" for n in ("fx", "fy", "fz", "tx", "ty", "tz")}


# --------------------------------------------------------------------------- datasets view


def test_view_ft_pose(spatula, tmp_path):
    pytest.importorskip("rerun")
    ds = spatula["ft_pose"]
    ep, n = _episode(ds)
    rows, static, timelines, batches = view(tmp_path, ds, ep)
    assert timelines == {"step"}  # one timeline, rerun's log_time/log_tick off
    assert {"/world/ee", *WRENCH} <= set(rows) and {"/world", "/world/trajectory"} <= static
    assert n >= 5 and all(rows[e] == n for e in ("/world/ee", *WRENCH))
    # the plotted fz is the dataset's wrench[2]
    from contactkit.datasets.view import read_episode

    want = [float(s["wrench"][2]) for s in read_episode(ds, ep).samples]
    got = [v[0] for v in column(batches, "/wrench/fz", "Scalars:scalars")]
    np.testing.assert_allclose(got, want, rtol=1e-6)


def _tiny_checkpoint(path: Path, dataset: Path) -> Path:
    import torch

    from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel
    from contactkit.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    cfg = ContactDynamicsConfig(n_points=64, pointnet_widths=(8, 16), latent=16, wrench_embed=8, action_embed=8,
                                dynamics_hidden=(16,), offset_hidden=(16,), contact_hidden=(8,), line_hidden=(16,),
                                wrench_head_hidden=(16,))
    model = ContactDynamicsModel(cfg)
    return save_checkpoint(path, family="contact_dynamics", family_version="test", state_dict=model.state_dict(),
                           model_config=cfg.to_dict(), config={}, stats={}, train={},
                           data={"kind": "contact_dynamics", "manifest_hash": "", "dir": str(dataset)})


def test_view_contact_dynamics_with_checkpoint(spatula, tmp_path):
    pytest.importorskip("rerun")
    import torch

    from contactkit.datasets.view import read_episode
    from contactkit.train.checkpoint import load_model

    ds = spatula["contact_dynamics"]
    ep, n = _episode(ds)
    ckpt = _tiny_checkpoint(tmp_path / "cd.pt", ds)
    rows, static, timelines, batches = view(tmp_path, ds, ep, "--ckpt", str(ckpt))
    assert timelines == {"step"}
    per_window = ("/world/ee", "/world/ee/cloud", "/world/window", "/world/contact_line/label",
                  "/world/contact_line/predicted", "/contact/label", "/contact/predicted", *WRENCH)
    assert n >= 3 and all(rows[e] == n for e in per_window), rows
    samples = read_episode(ds, ep).samples
    # one points row per window, holding that window's first cloud
    clouds = column(batches, "/world/ee/cloud", "Points3D:positions")
    assert [len(c) for c in clouds] == [s["points"].shape[1] for s in samples]
    # the label line is drawn exactly where the window starts in contact
    strips = column(batches, "/world/contact_line/label", "LineStrips3D:strips")
    assert [len(s) for s in strips] == [int(s["contact"][0]) for s in samples]
    assert any(s["contact"][0] for s in samples), "the fixture episode should reach the table"
    # the predicted line is the checkpoint's line at the window's first step, in W
    model, _ = load_model(ckpt)
    first = {k: torch.as_tensor(np.stack([s[k][0] for s in samples])) for k in ("points", "wrench_hist", "X_WE")}
    actions = torch.as_tensor(np.stack([s["action"] for s in samples]))
    with torch.no_grad():
        pred = model.rollout(first["points"], first["wrench_hist"], actions, first["X_WE"])
    got = np.array(column(batches, "/world/contact_line/predicted", "LineStrips3D:strips"), dtype=np.float64)
    np.testing.assert_allclose(got[:, 0], pred["line_W"][:, 0].numpy(), atol=1e-5)
    prob = [v[0] for v in column(batches, "/contact/predicted", "Scalars:scalars")]
    np.testing.assert_allclose(prob, pred["contact_prob"][:, 0].numpy(), atol=1e-6)


def test_view_ndcf(ndcf, tmp_path):
    pytest.importorskip("rerun")
    rows, static, timelines, batches = view(tmp_path, ndcf, "press_1")
    assert timelines == {"step"}
    assert all(rows[e] == 3 for e in ("/E/mesh", "/E/surface", "/E/partial_cloud", "/contact_area", *WRENCH))
    from contactkit.datasets.view import read_episode

    s = read_episode(ndcf, "press_1").samples[0]
    colors = column(batches, "/E/surface", "Points3D:colors")[0]
    # contact points red, the others grey: as many red as the label has contacts
    assert sum(c == colors[int(np.argmax(s["surface_contact"]))] for c in colors) == int(s["surface_contact"].sum())
    assert 0 < s["surface_contact"].sum() < len(colors)
    tris = column(batches, "/E/mesh", "Mesh3D:triangle_indices")[0]
    assert len(tris) == len(s["mesh_triangles"])


def test_view_shear(shear, tmp_path):
    pytest.importorskip("rerun")
    ep, n = _episode(shear)
    rows, static, timelines, batches = view(tmp_path, shear, ep)
    assert timelines == {"step"}
    per_step = ("/world/ee", "/cameras/scene", "/cameras/wrist", "/tactile/left", "/tactile/right",
                "/tactile/left/shear", "/tactile/right/shear", "/gripper/width", "/gripper/grasped", "/joints/q0")
    assert n >= 5 and all(rows[e] == n for e in per_step), rows
    from contactkit.datasets.view import read_episode

    s = read_episode(shear, ep).samples[0]
    arrows = column(batches, "/tactile/left/shear", "Arrows2D:vectors")[0]
    assert len(arrows) == s["shear_left"].shape[0] * s["shear_left"].shape[1]


def test_view_refuses_a_missing_episode_naming_the_ones_there(ndcf, tmp_path, capsys):
    pytest.importorskip("rerun")
    rrd = tmp_path / "x.rrd"
    assert cli_main(["datasets", "view", str(ndcf), "--episode", "press_9", "--out", str(rrd)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("contactkit: error:")
    assert "press_9" in err and "episodes: press_0, press_1" in err
    assert not rrd.exists()


def test_view_ckpt_is_refused_for_kinds_without_predictions(ndcf, tmp_path, capsys):
    assert cli_main(["datasets", "view", str(ndcf), "--episode", "press_0", "--out", str(tmp_path / "x.rrd"),
                     "--ckpt", str(tmp_path / "none.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "contact_dynamics" in err and "ndcf" in err


def test_view_without_rerun_names_the_viz_extra(ndcf, tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "rerun", None)  # what an install without the extra sees
    assert cli_main(["datasets", "view", str(ndcf), "--episode", "press_0", "--out", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "contactkit[viz]" in err


# --------------------------------------------------------------------------- datasets viz, label contact-line --png


def _png(path: Path) -> np.ndarray:
    from matplotlib.image import imread

    assert path.stat().st_size > 20_000
    return imread(path)


def _red_pixels(img: np.ndarray) -> int:
    """Pixels of matplotlib's tab:red (the contact lines)."""
    rgb = img[..., :3].astype(np.float64)
    return int((np.abs(rgb - np.array([0.839, 0.153, 0.157])).max(-1) < 0.06).sum())


@pytest.mark.parametrize("kind", ["ft_pose", "contact_dynamics", "ndcf", "shear"])
def test_viz_writes_a_png_of_one_sample_of_every_kind(kind, request, tmp_path):
    ds = {"ft_pose": lambda: request.getfixturevalue("spatula")["ft_pose"],
          "contact_dynamics": lambda: request.getfixturevalue("spatula")["contact_dynamics"],
          "ndcf": lambda: request.getfixturevalue("ndcf"),
          "shear": lambda: request.getfixturevalue("shear")}[kind]()
    ep, n = _episode(ds)
    png = tmp_path / f"{kind}.png"
    assert cli_main(["datasets", "viz", str(ds), "--episode", ep, "--step", str(n - 1), "--out", str(png)]) == 0
    img = _png(png)
    assert img.ndim == 3 and img.shape[0] >= 400 and img.shape[1] >= 600 and img[..., :3].std() > 0.05
    if kind == "ndcf":  # the contact faces and patch are drawn red
        assert _red_pixels(img) > 200


def test_viz_refuses_a_step_the_episode_does_not_have(spatula, tmp_path, capsys):
    ds = spatula["ft_pose"]
    ep, n = _episode(ds)
    assert cli_main(["datasets", "viz", str(ds), "--episode", ep, "--step", str(n + 5),
                     "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"no step {n + 5}" in err


def test_label_contact_line_png_draws_the_line_when_there_is_one(spatula, tmp_path, capsys):
    import json

    drawn = {}
    for scan in spatula["scans"]:
        png = tmp_path / f"{scan.stem}.png"
        assert cli_main(["label", "contact-line", str(scan), "--png", str(png)]) == 0
        out = capsys.readouterr().out.strip().splitlines()
        assert len(out) == 1  # stdout is still the one JSON line
        drawn.setdefault(json.loads(out[0])["contact"], png)
        if len(drawn) == 2:
            break
    assert set(drawn) == {True, False}, "the fixture episode should have scans in and out of contact"
    with_line, without = _png(drawn[True]), _png(drawn[False])
    assert with_line.shape[0] >= 400 and with_line.shape[1] >= 800
    assert _red_pixels(with_line) > 100 and _red_pixels(without) < 10
