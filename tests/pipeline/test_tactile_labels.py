"""The ``tacgraph`` job (docs/tactile.md, "Labels" and "Dataset kinds"): tactile episodes of every task are
labelled from their recorded streams and the labels agree with the simulator's ``truth/`` (depth exactly, δ
and the grasp-frame wrench to 1e-6, the Eq. 6.12 contact point within the candidate spacing); the three kinds
are packed with the held-out objects apart; a bad episode is quarantined with its reason."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
import zarr

from contactkit.cli import main
from contactkit.datasets.tactile_common import OBJECT_CODES
from contactkit.pipeline import jobs
from contactkit.pipeline.tactile_stages import candidate_grid, eq612_contact

SMALL = ["generate_tactile.tactile.image_size=[32,24]", "+generate_tactile.tactile.camera_size=[40,30]",
         "+generate_tactile.tactile.grasps=2", "+generate_tactile.tactile.deltas=3",
         "+generate_tactile.tactile.frames_per_poke=2"]
SPACING = 0.001
HELD_OUT = {"slanted_rectangle", "wrench", "screwdriver"}


def _generate(out: Path, episodes: int, task: str, seed: int, start: int = 0) -> None:
    assert main(["sim", "tactile", "--out", str(out), "--episodes", str(episodes), "--task", task, "--objects",
                 "all", "--seed", str(seed), "--workers", "0", f"generate_tactile.start={start}", *SMALL]) == 0


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """One episode of each task and five more pokes (8 episodes, 36 poke frames in contact), labelled and packed."""
    root = tmp_path_factory.mktemp("tacgraph")
    raw, out = root / "raw", root / "out"
    _generate(raw, 3, "all", seed=5)
    _generate(raw, 5, "poke", seed=5, start=3)
    seen: list[str] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = lambda record: seen.append(record.getMessage())
    logger = logging.getLogger("contactkit.pipeline")
    logger.addHandler(handler)
    try:
        report = jobs.run("tacgraph", [f"raw={raw}", f"out={out}", "workers=0"])
    finally:
        logger.removeHandler(handler)
    report.warnings = seen
    return raw, out, report


def episodes(raw: Path) -> list[Path]:
    return sorted(p for p in raw.iterdir() if (p / "episode.yaml").is_file())


def labels(out: Path, eid: str):
    return zarr.open_group(out / "labels.zarr" / eid / "tactile", mode="r")


def test_every_episode_is_labelled_and_packed(job):
    raw, out, report = job
    assert not report.errors, report.errors
    assert [s.succeeded for s in report.stages] == [8, 8, 8, 1, 8, 1, 8, 1]
    tasks = [yaml.safe_load((ep / "episode.yaml").read_text())["task"] for ep in episodes(raw)]
    assert tasks[:3] == ["depth", "displace", "poke"] and set(tasks[3:]) == {"poke"}
    for kind in ("tactile_depth", "tactile_grasp", "tacgraph"):
        m = json.loads((out / "datasets" / kind / "manifest.json").read_text())
        assert m["kind"] == kind and set(m["splits"]) == {"train", "val", "test", "test_unseen"}
        assert m["split"]["holdout_by"] == "tool" and set(m["split"]["holdout"]["test_unseen"]) == HELD_OUT
    # a split left empty by so few episodes is reported with the shared section's override
    empty = [w for w in report.warnings if "are empty" in w or "is empty" in w]
    assert empty and all("samples.split.fractions=" in w and "samples@" not in w.split("e.g.")[-1] for w in empty)


def test_labels_agree_with_truth(job):
    raw, out, _ = job
    checked = {"depth": 0, "delta": 0, "o_r": 0}
    for ep in episodes(raw):
        meta = yaml.safe_load((ep / "episode.yaml").read_text())
        fr = np.load(ep / "truth" / "frames.npz")
        truth_depth = np.load(ep / "truth" / "depth.npz")
        grasps = json.loads((ep / "truth" / "grasp.json").read_text())["grasps"]
        L = labels(out, ep.name)
        np.testing.assert_array_equal(L["t"][:], fr["t"])
        np.testing.assert_allclose(L["g"][:], fr["g"], atol=1e-12)
        np.testing.assert_array_equal(L["grasped"][:], fr["grasped"])
        # the grasp-frame wrench from the environment F/T, on every frame
        np.testing.assert_allclose(L["w"][:], fr["w"], atol=1e-6)
        held = L["held"][:]
        # depth rendered from the fixture mesh at its pose: the geometric penetration truth/ holds
        for side in ("left", "right"):
            d = L[f"depth_{side}"][:]
            assert np.isnan(d[~held]).all() and np.isfinite(d[held]).all()
            assert np.abs(d[held] - truth_depth[side][held]).max() <= 1e-7
            np.testing.assert_array_equal(d[held] > 1e-5, truth_depth[side][held] > 1e-5)
            checked["depth"] += int(np.sum(d[held] > 1e-5))
        # the fixture pose where it holds the object, the rest pose of each grasp
        np.testing.assert_allclose(L["o"][:][held], fr["o"][held], atol=1e-12)
        o_r, grasp = L["o_r"][:], L["grasp"][:]
        for k in np.flatnonzero(grasp >= 0):
            np.testing.assert_allclose(o_r[k], np.asarray(grasps[fr["grasp"][k]]["o_r"]), atol=1e-9)
            checked["o_r"] += 1
        delta = L["delta"][:]
        if meta["object"]["fixture"] == "plate":  # δ_t = g_t⁻¹ g_0 for a fixture-held object
            k = np.flatnonzero(fr["grasped"])
            np.testing.assert_allclose(delta[k], fr["delta"][k], atol=1e-6)
            np.testing.assert_allclose(L["delta_T"][:][k], fr["delta_T"][k], atol=1e-6)
            checked["delta"] += int(np.sum(np.abs(fr["delta"][k]).max(1) > 1e-4))
        else:  # a poked object's δ is not measured
            assert np.isnan(delta).all() and held[:2].all() and not held[2:].any()
            np.testing.assert_array_equal(L["contact"][:], fr["contact"])
            np.testing.assert_allclose(L["f"][:], fr["f"], atol=1e-6)
    assert checked["depth"] > 200 and checked["delta"] >= 3 and checked["o_r"] > 20


def test_eq612_contact_point_lies_within_the_candidate_spacing(job):
    raw, out, _ = job
    errors = []
    for ep in episodes(raw):
        fr = np.load(ep / "truth" / "frames.npz")
        L = labels(out, ep.name)
        c = L["c"][:]
        assert np.isnan(c[~fr["contact"]]).all()
        k = np.flatnonzero(fr["contact"])
        errors += list(np.linalg.norm(c[k] - fr["c"][k], axis=1))
        assert L.attrs["candidate_spacing_m"] == SPACING and L.attrs["candidates"] > 50_000
    errors = np.asarray(errors)
    assert len(errors) == 36  # 6 poke episodes x 3 pokes x 2 frames in contact
    assert np.mean(errors <= SPACING) >= 0.95, np.sort(errors)


@pytest.mark.slow
def test_eq612_on_many_pokes(tmp_path):
    """60 poke episodes (360 frames in contact) of every object."""
    raw, out = tmp_path / "raw", tmp_path / "out"
    _generate(raw, 60, "poke", seed=11)
    report = jobs.run("tacgraph", [f"raw={raw}", f"out={out}", "workers=2", "stages=[ingest,tactile_label]"])
    assert not report.errors
    errors = []
    for ep in episodes(raw):
        fr = np.load(ep / "truth" / "frames.npz")
        k = np.flatnonzero(fr["contact"])
        errors += list(np.linalg.norm(labels(out, ep.name)["c"][:][k] - fr["c"][k], axis=1))
    assert len(errors) >= 300 and np.mean(np.asarray(errors) <= SPACING) >= 0.95


def test_candidate_grid_covers_the_faces_at_its_spacing():
    # A 40 x 30 x 10 mm box: no candidates on its underside, every point of its top within the spacing of one.
    import trimesh

    box = trimesh.creation.box([0.04, 0.03, 0.01])
    C = candidate_grid(box.vertices, box.faces, 0.002)
    assert not np.any(np.isclose(C[:, 2], -0.005) & (np.abs(C[:, 0]) < 0.019) & (np.abs(C[:, 1]) < 0.014))
    rng = np.random.default_rng(0)
    top = np.c_[rng.uniform(-0.02, 0.02, 500), rng.uniform(-0.015, 0.015, 500), np.full(500, 0.005)]
    gap = np.linalg.norm(top[:, None] - C[None], axis=2).min(1)
    assert gap.max() <= 0.002 / np.sqrt(2) + 1e-9
    assert len(np.unique(np.round(C, 9), axis=0)) == len(C)
    # Eq. 6.12 picks the candidate on the wrench's line of action
    c, f = C[123], np.array([0.3, -0.2, 2.0])
    p, r = eq612_contact(np.r_[f, np.cross(c, f)], C)
    np.testing.assert_allclose(p, c)
    assert r < 1e-12


def test_samples_of_the_three_kinds(job):
    from contactkit.datasets.view import read_episode

    raw, out, _ = job
    truth = {ep.name: (np.load(ep / "truth" / "frames.npz"), np.load(ep / "truth" / "depth.npz")) for ep in episodes(raw)}
    tools = {ep.name: yaml.safe_load((ep / "episode.yaml").read_text())["tool"] for ep in episodes(raw)}
    for kind in ("tactile_depth", "tactile_grasp", "tacgraph"):
        m = json.loads((out / "datasets" / kind / "manifest.json").read_text())
        for split in ("train", "val", "test", "test_unseen"):
            assert m["splits"][split]["samples"] >= 0
    # depth: one sample per grasped frame and sensor of the depth episode, the depth equal to truth's
    d = read_episode(out / "datasets" / "tactile_depth", "tac_00000")
    fr, depth = truth["tac_00000"]
    assert len(d.samples) == 2 * int(fr["grasped"].sum())
    s = d.samples[1]
    k = int(np.flatnonzero(fr["t"] == s["t_ns"])[0])
    side = ("left", "right")[int(s["side"])]
    np.testing.assert_allclose(s["depth"], depth[side][k], atol=1e-7)
    assert s["image"].shape == (24, 32, 3) and s["mask"].any() and int(s["object"]) == OBJECT_CODES[tools["tac_00000"]]
    assert s["X_PG"][:3, 2] @ np.array([0.0, 1.0, 0.0]) != 0  # the gel faces across the grasp (y_P)
    # grasp: δ where fixture-held, NaN (and has_delta false) for the pokes; the wrench everywhere
    g = read_episode(out / "datasets" / "tactile_grasp", "tac_00001")
    fr, _ = truth["tac_00001"]
    assert len(g.samples) == int(fr["grasped"].sum()) and all(bool(s["has_delta"]) for s in g.samples)
    np.testing.assert_allclose(g.samples[-1]["delta"], fr["delta"][fr["grasped"]][-1], atol=1e-6)
    p = read_episode(out / "datasets" / "tactile_grasp", "tac_00002")
    assert not any(bool(s["has_delta"]) for s in p.samples) and sum(bool(s["contact"]) for s in p.samples) == 6
    # tacgraph: the poke episodes only, every frame, meshes and the label trajectory
    for eid in ("tac_00000", "tac_00001"):
        with pytest.raises(Exception, match="no episode"):
            read_episode(out / "datasets" / "tacgraph", eid)
    t = read_episode(out / "datasets" / "tacgraph", "tac_00002").samples[0]
    fr, _ = truth["tac_00002"]
    assert t["images_left"].shape == (len(fr["t"]), 24, 32, 3) and t["X_PG"].shape == (len(fr["t"]), 2, 4, 4)
    np.testing.assert_array_equal(t["contact"], fr["contact"])
    np.testing.assert_allclose(t["wrench"], fr["w"], atol=1e-5)
    np.testing.assert_array_equal(t["reference_left"], t["images_left"][0])
    assert len(t["visual_points"]) > 0 and int(t["visual_t_ns"]) in fr["t"]
    assert t["object_faces"].dtype == np.int32 and len(t["environment_faces"]) > 10
    # held-out objects only in test_unseen
    for kind in ("tactile_depth", "tactile_grasp", "tacgraph"):
        from contactkit.datasets.view import list_episodes

        for split, eids in list_episodes(out / "datasets" / kind).items():
            assert all((tools[e] in HELD_OUT) == (split == "test_unseen") for e in eids), (kind, split)


def test_viz_draws_the_tactile_kinds(job, tmp_path):
    raw, out, _ = job
    for kind, eid in (("tactile_depth", "tac_00000"), ("tactile_grasp", "tac_00001"), ("tacgraph", "tac_00002")):
        png = tmp_path / f"{kind}.png"
        assert main(["datasets", "viz", str(out / "datasets" / kind), "--episode", eid, "--out", str(png)]) == 0
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    pytest.importorskip("rerun")
    from contactkit.datasets.view import view_episode

    ep = view_episode(out / "datasets" / "tacgraph", "tac_00002", out=tmp_path / "t.rrd")
    assert ep.steps == [0] and (tmp_path / "t.rrd").stat().st_size > 1000


# --------------------------------------------------------------------------- quarantine


def _drop_message(src: Path, dst: Path, topic: str, index: int) -> None:
    """Copy an MCAP log leaving out message ``index`` of ``topic`` (schemas, channels and the rest as they were)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        writer = Writer(g)
        writer.start(profile=reader.get_header().profile, library="test")
        schemas, channels, n = {}, {}, 0
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], channel.metadata)
            if channel.topic == topic:
                n += 1
                if n - 1 == index:
                    continue
            writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        writer.finish()


def _copy(src: Path, raw: Path, name: str, edit_meta=None) -> Path:
    dst = raw / name
    shutil.copytree(src, dst)
    meta = yaml.safe_load((dst / "episode.yaml").read_text())
    meta["episode_id"] = name
    if edit_meta:
        edit_meta(meta)
    (dst / "episode.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return dst


def test_bad_episodes_are_quarantined_with_their_reason(job, tmp_path):
    import trimesh

    raw0, _, _ = job
    src = raw0 / "tac_00002"
    raw, out = tmp_path / "raw", tmp_path / "out"
    raw.mkdir()
    _copy(src, raw, "good")
    (_copy(src, raw, "no_mesh") / "meshes" / "object.ply").unlink()
    open_mesh = _copy(src, raw, "open_mesh") / "meshes" / "object.ply"
    m = trimesh.load(open_mesh, process=False)
    open_mesh.write_bytes(trimesh.Trimesh(m.vertices, m.faces[1:], process=False).export(file_type="ply"))
    dropped = _copy(src, raw, "dropped_frame")
    _drop_message(src / "log.mcap", dropped / "log.mcap", "/gelsight/right/image", 5)

    def resize(meta):
        meta["calibration"]["gelsight"]["left"]["image_size"] = [16, 12]

    _copy(src, raw, "wrong_size", resize)
    _copy(src, raw, "no_environment", lambda meta: meta.pop("environment"))
    report = jobs.run("tacgraph", [f"raw={raw}", f"out={out}", "workers=0"])
    reasons = {e["episode"]: (e["stage"], e["reason"]) for e in report.errors}
    assert set(reasons) == {"no_mesh", "open_mesh", "dropped_frame", "wrong_size", "no_environment"}
    assert reasons["no_mesh"][0] == "ingest" and "meshes/object.ply: missing" in reasons["no_mesh"][1]
    assert reasons["open_mesh"][0] == "ingest" and "mesh is not closed" in reasons["open_mesh"][1]
    assert reasons["dropped_frame"] == ("tactile_label", "dropped_frame: gelsight_right has 11 frames but ee_pose "
                                        "has 12: the GelSight frames do not match the stream")
    assert reasons["wrong_size"] == ("tactile_label", "wrong_size: gelsight_left frames are 32x24 but "
                                     "calibration.gelsight.left.image_size is 16x12")
    assert reasons["no_environment"] == ("tactile_label", "no_environment: episode.yaml has no environment "
                                         "(tactile labels need the environment and its mesh)")
    lines = [json.loads(x) for x in (out / "errors.jsonl").read_text().splitlines()]
    assert {x["episode"] for x in lines} == set(reasons) and all(not x["retry"] for x in lines)
    assert all("\n" not in r for _, r in reasons.values())
    assert (out / "labels.zarr" / "good" / "tactile").is_dir()
