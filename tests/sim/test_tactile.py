"""``contactkit sim tactile`` (docs/tactile.md): one episode of each task at a small image size, read back
with the official MCAP reader and checked against ``truth/`` (the recorded wrench is the quasi-static
solution, the grasp frame, the penetration depth against an independent ray cast)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from contactkit.cli import main
from contactkit.errors import ContactkitError
from contactkit.geometry.transforms import make_pose, pose_inverse, quat_to_matrix, transform_points, transform_wrench
from contactkit.pipeline import jobs

SMALL = ["generate_tactile.tactile.image_size=[64,48]", "+generate_tactile.tactile.camera_size=[32,24]",
         "+generate_tactile.tactile.grasps=2", "+generate_tactile.tactile.deltas=2",
         "+generate_tactile.tactile.frames_per_poke=2"]


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    out = tmp_path_factory.mktemp("tactile") / "raw"
    assert main(["sim", "tactile", "--out", str(out), "--episodes", "3", "--task", "all", "--objects", "all",
                 "--seed", "3", "--workers", "0", *SMALL]) == 0
    return out


def log(ep):
    msgs = {}
    with open(ep / "log.mcap", "rb") as f:
        for _, channel, _, ros_msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            msgs.setdefault(channel.topic, []).append(ros_msg)
    return msgs


def episodes(raw):
    return sorted(p for p in raw.iterdir() if (p / "episode.yaml").is_file())


def pose(msg):
    p, q = msg.pose.position, msg.pose.orientation
    return make_pose(quat_to_matrix(np.array([q.x, q.y, q.z, q.w])), [p.x, p.y, p.z])


def wrench(msg):
    f, t = msg.wrench.force, msg.wrench.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z])


def test_one_episode_of_each_task_reads_back(raw, capsys):
    eps = episodes(raw)
    assert [p.name for p in eps] == ["tac_00000", "tac_00001", "tac_00002"]
    assert not (raw / "errors.jsonl").exists() or not (raw / "errors.jsonl").read_text().strip()
    metas = [yaml.safe_load((ep / "episode.yaml").read_text()) for ep in eps]
    assert [m["task"] for m in metas] == ["depth", "displace", "poke"]
    assert [m["object"]["fixture"] for m in metas] == ["plate", "plate", "stand"]
    for ep, meta in zip(eps, metas):
        assert meta["kind"] == "robot" and meta["tool"] == meta["object"]["name"]
        assert meta["calibration"]["gelsight"]["left"]["image_size"] == [64, 48]
        fr = np.load(ep / "truth" / "frames.npz")
        msgs = log(ep)
        n = len(fr["t"])
        for topic in ("/robot/ee_pose", "/gripper/width", "/ft_env/wrench", "/ft/wrench",
                      "/gelsight/left/image", "/gelsight/right/image"):
            assert len(msgs[topic]) == n, topic
        img = msgs["/gelsight/left/image"][1]
        assert (img.encoding, img.height, img.width) == ("rgb8", 48, 64)
        assert len(msgs["/camera/scene/points"]) == 1 and msgs["/camera/scene/points"][0].height == 24
        assert [m.data for m in msgs["/gripper/grasped"]][0] is False
        assert (ep / "meshes" / "object.ply").is_file() and (ep / "meshes" / "environment.ply").is_file()
        # the reference frame (open, no contact) and a grasped frame with contact on both gels
        d = np.load(ep / "truth" / "depth.npz")
        assert d["left"][0].max() == 0 and d["left"][1].max() > 1e-4 and d["right"][1].max() > 1e-4
    grasp = json.loads((eps[2] / "truth" / "grasp.json").read_text())
    C = np.asarray(grasp["grasps"][0]["C"])
    assert C.shape == (6, 6) and np.all(np.diag(C) > 0)


def test_recorded_env_wrench_is_the_quasi_static_solution(raw):
    from contactkit.sim.tactile import X_EP, _twist_to_pose, build_object

    for ep in episodes(raw):
        meta = yaml.safe_load((ep / "episode.yaml").read_text())
        fr = np.load(ep / "truth" / "frames.npz")
        msgs = log(ep)
        X_WA = np.asarray(meta["calibration"]["ft_env"]["X_WA"])
        bias = np.asarray(meta["calibration"]["ft_env"]["bias"])
        grasp = json.loads((ep / "truth" / "grasp.json").read_text())["grasps"]
        for k in range(len(fr["t"])):
            g = pose(msgs["/robot/ee_pose"][k]) @ X_EP
            np.testing.assert_allclose(g, fr["g"][k], atol=1e-9)
            w_A = wrench(msgs["/ft_env/wrench"][k]) - bias
            w_P = -transform_wrench(pose_inverse(g) @ X_WA, w_A)  # the grasp-frame wrench on the object
            np.testing.assert_allclose(w_P, fr["w"][k], atol=1e-6)
            if fr["grasp"][k] >= 0 and fr["grasped"][k]:
                C = np.asarray(grasp[fr["grasp"][k]]["C"])
                # the elastic grasp: δ is the compliance's answer to w
                np.testing.assert_allclose(_twist_to_pose(C @ fr["w"][k]), fr["delta_T"][k], atol=1e-9)
                np.testing.assert_allclose(fr["o"][k], g @ fr["delta_T"][k] @ np.asarray(grasp[fr["grasp"][k]]["o_r"]),
                                           atol=1e-9)
        if meta["task"] == "displace":
            g0 = fr["g"][1]
            for k in range(2, len(fr["t"])):  # fixture-held: δ_t = g_t⁻¹ g_0, a real load
                np.testing.assert_allclose(fr["delta_T"][k], pose_inverse(fr["g"][k]) @ g0, atol=1e-9)
            assert np.abs(fr["w"][2:]).max() > 0.1
        if meta["task"] == "poke":
            v_O, _ = build_object(meta["object"]["name"])
            contact = np.flatnonzero(fr["contact"])
            assert len(contact) == 6 and set(fr["poke"][contact]) == {0, 1, 2}
            for k in contact:
                # the sticking point: some object vertex sits exactly on the recorded contact point, the force
                # balance holds (no contact torque) and the contact lies on the environment's surface
                on = np.linalg.norm(transform_points(fr["o"][k], v_O) - fr["c"][k], axis=1).min()
                assert on < 1e-9
                c_P = transform_points(pose_inverse(fr["g"][k]), fr["c"][k])
                f_P = fr["g"][k][:3, :3].T @ fr["f"][k]
                np.testing.assert_allclose(fr["w"][k], np.r_[f_P, np.cross(c_P, f_P)], atol=1e-9)
                # the pokes land on the plate's top (z_N = 0, x_N < 0.04) or the step's top (z_N = 0.03)
                c_N = transform_points(pose_inverse(np.asarray(meta["environment"]["X_WN"])), fr["c"][k])
                top = 0.0 if c_N[0] < 0.04 else 0.03
                assert abs(c_N[2] - top) < 1e-6 and abs(c_N[0]) < 0.12 and abs(c_N[1]) < 0.08
            assert np.all(np.isnan(fr["c"][~fr["contact"]]))


def first_hit(vertices, faces, origin, direction):
    """Distance along the ray to the nearest triangle (Möller–Trumbore over all triangles; inf: none)."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    e1, e2 = b - a, c - a
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-15
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return t[hit].min() if hit.any() else np.inf


def test_grasp_frame_and_penetration_depth_match_the_geometry(raw):
    ep = raw / "tac_00000"  # depth: a fixture-held object
    meta = yaml.safe_load((ep / "episode.yaml").read_text())
    fr = np.load(ep / "truth" / "frames.npz")
    depth = np.load(ep / "truth" / "depth.npz")
    mesh = trimesh.load(ep / "meshes" / "object.ply", process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    msgs = log(ep)
    checked = 0
    for k in np.flatnonzero(fr["grasped"]):
        X_WE = pose(msgs["/robot/ee_pose"][k])
        width = msgs["/gripper/width"][k].data
        centres = []
        for side in ("left", "right"):
            gcal = meta["calibration"]["gelsight"][side]
            X_EG = np.asarray(gcal["X_EG"], float)
            X_EG[:3, 3] += width / 2 * np.asarray(gcal["axis_E"])  # docs/raw-format.md
            X_WG = X_WE @ X_EG
            centres.append(X_WG[:3, 3])
            W, H = gcal["image_size"]
            (gw, gh), (u_G, v_G) = gcal["gel_size_m"], np.asarray(gcal["image_axes_G"])
            d = depth[side][k]
            rows, cols = np.nonzero(d > 1e-5)
            pick = np.linspace(0, len(rows) - 1, 5).astype(int)
            for r, c in zip(rows[pick], cols[pick]):
                p_G = ((c + 0.5) / W - 0.5) * gw * u_G + ((r + 0.5) / H - 0.5) * gh * v_G
                X_OW = pose_inverse(fr["o"][k])
                origin = transform_points(X_OW @ X_WG, p_G - [0, 0, 0.01])
                direction = (X_OW @ X_WG)[:3, 2]
                t = first_hit(np.asarray(mesh.vertices), np.asarray(mesh.faces), origin, direction)
                assert abs((0.01 - t) - d[r, c]) < 1e-6  # penetration behind the gel plane
                checked += 1
        # the grasp frame is the midpoint of the gel centres
        np.testing.assert_allclose((centres[0] + centres[1]) / 2, fr["g"][k][:3, 3], atol=1e-12)
    assert checked >= 10


def test_episodes_ingest(raw, tmp_path):
    import zarr

    from contactkit.pipeline.ingest import ingest_episode

    info = ingest_episode(raw / "tac_00002", tmp_path / "ep", {})
    assert info["streams"]["ft_env_wrench"] == info["streams"]["gelsight_left"] == info["streams"]["ee_pose"]
    g = zarr.open_group(tmp_path / "ep", mode="r")
    fr = np.load(raw / "tac_00002" / "truth" / "frames.npz")
    assert g["camera_scene_points"] is not None and g["mesh_object"].attrs["name"] == g.attrs["episode"]["tool"]
    assert np.abs(g["ft_env_wrench/data"][:]).max() > 0.1 and len(fr["t"]) == info["streams"]["ee_pose"]


def test_rerun_is_resumed_and_bad_settings_are_refused(raw, tmp_path, capsys):
    rep = jobs.run("tactile_generate", [f"out={raw}", "generate_tactile.episodes=3", "generate_tactile.seed=3",
                                        "workers=0", *SMALL])
    (stage,) = rep.stages
    assert stage.succeeded == 0 and stage.skipped == 3
    with pytest.raises(ContactkitError, match=r"image_size must be \[W, H\] integers") as err:
        jobs.run("tactile_generate", [f"out={tmp_path}", "workers=0", "generate_tactile.tactile.image_size=[7,5]"])
    assert "\n" not in str(err.value) and not list(tmp_path.glob("tac_*"))
    with pytest.raises(SystemExit) as exit_:
        main(["sim", "tactile", "--out", str(tmp_path), "--task", "grasp"])
    assert exit_.value.code == 2 and "invalid choice: 'grasp'" in capsys.readouterr().err


def test_the_cli_choices_are_the_sims():
    from contactkit.cli.sim import TACTILE_OBJECTS, TACTILE_TASKS
    from contactkit.sim.tactile import OBJECT_SETS, TASKS

    assert TACTILE_TASKS == (*TASKS, "all")
    assert TACTILE_OBJECTS == (*sorted(set(OBJECT_SETS.values()), key=["train", "test"].index), "all")


@pytest.mark.parametrize("name", ["cylinder", "rectangle", "quarter_cylinder", "slanted_rectangle", "wrench",
                                  "screwdriver", "step_plate"])
def test_meshes_are_closed_with_the_documented_sizes(name):
    from contactkit.pipeline.sources.mesh import closed_mesh_problem
    from contactkit.sim.tactile import build_environment, build_object

    v, f = build_environment() if name == "step_plate" else build_object(name)
    assert closed_mesh_problem(v, f) is None
    size = {"cylinder": (30, 30, 80), "rectangle": (30, 20, 80), "quarter_cylinder": (32, 32, 80),
            "slanted_rectangle": (30, 20, 80), "wrench": (36, 8, 120), "screwdriver": (26, 26, 120),
            "step_plate": (240, 160, 40)}[name]
    np.testing.assert_allclose((v.max(0) - v.min(0)) * 1000, size, atol=1e-6)


def test_rays_at_the_slab_pixels_give_the_depth_of_every_ray(monkeypatch):
    """Large images cast rays only where a triangle reaches into the slab behind the gel: the same
    depth, to the bit, as a ray at every pixel (the path the episodes above take at 64x48), on
    every object, shallow and deep squeezes and a gel that misses the object."""
    pytest.importorskip("open3d")
    from contactkit.sim import tactile as T

    fewer = 0
    for name in T.OBJECTS:
        lab = T._Lab(T.TactileConfig(image_size=(64, 48)), name, np.random.default_rng(1))
        grasp = lab.sample_grasp()
        for squeeze in (0.0, 0.002, 0.006, -0.01):
            gels = T.gel_poses_P(lab.cal, grasp.width - squeeze)
            for side, X_PG in gels.items():
                args = (lab.obj_caster, grasp.o_r, X_PG, lab.pix_G[side])
                monkeypatch.setattr(T, "SLAB_MIN_PIXELS", 10**9)
                every = T.penetration_depth(*args)
                monkeypatch.setattr(T, "SLAB_MIN_PIXELS", 0)
                assert np.array_equal(T.penetration_depth(*args), every)
                fewer += len(T._slab_pixels(*args)[0]) < every.size
                if squeeze == -0.01:
                    assert not every.any()  # the gels 5 mm off the object on both sides: nothing pressed
    assert fewer >= len(T.OBJECTS)


# sha256 (first 16 hex) of two poke episodes of generation seed 630 with --objects all at 32x24, written by the
# simulator before --objects took a list of names: the sets' episodes must stay byte for byte what they were.
OBJECTS_ALL_630 = {"tac_00000": ("96e48b4f26b43345", "119173dd249ed88a"),
                   "tac_00001": ("992a5368f7815b0e", "392f70478fda5645")}
TINY_POKE = ["generate_tactile.tactile.image_size=[32,24]", "+generate_tactile.tactile.camera_size=[16,12]",
             "+generate_tactile.tactile.frames_per_poke=1"]


def _digests(ep):
    import hashlib

    return tuple(hashlib.sha256((ep / f).read_bytes()).hexdigest()[:16] for f in ("log.mcap", "episode.yaml"))


def test_objects_takes_a_list_of_names_and_the_sets_episodes_are_unchanged(tmp_path, capsys):
    from contactkit.sim.tactile import OBJECTS, object_names

    assert object_names("all") == list(OBJECTS) and object_names("test") == list(OBJECTS[3:])
    assert object_names("wrench, cylinder") == ["wrench", "cylinder"]
    for bad, why in (("cylinder,spoon", "unknown object 'spoon'"), ("wrench,wrench", "named twice"),
                     ("", "expected train, test, all")):
        with pytest.raises(ContactkitError, match=why) as err:
            object_names(bad)
        assert "\n" not in str(err.value)

    sets = tmp_path / "all"
    assert main(["sim", "tactile", "--out", str(sets), "--episodes", "2", "--task", "poke", "--objects", "all",
                 "--seed", "630", "--workers", "0", *TINY_POKE]) == 0
    assert {ep.name: _digests(ep) for ep in episodes(sets)} == OBJECTS_ALL_630
    # the object draw takes nothing from the episode's own random stream: naming the object that `all` drew
    # for episode 0 (a rectangle) gives that episode byte for byte; episode 1 is then a rectangle too
    assert yaml.safe_load((sets / "tac_00000" / "episode.yaml").read_text())["tool"] == "rectangle"
    named = tmp_path / "named"
    assert main(["sim", "tactile", "--out", str(named), "--episodes", "2", "--task", "poke", "--objects",
                 "rectangle", "--seed", "630", "--workers", "0", *TINY_POKE]) == 0
    assert _digests(named / "tac_00000") == OBJECTS_ALL_630["tac_00000"]
    assert [yaml.safe_load((ep / "episode.yaml").read_text())["tool"] for ep in episodes(named)] == ["rectangle"] * 2
    capsys.readouterr()
    assert main(["sim", "tactile", "--out", str(tmp_path / "bad"), "--objects", "cylinder,spoon"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "unknown object 'spoon'" in err and not (tmp_path / "bad").exists()
