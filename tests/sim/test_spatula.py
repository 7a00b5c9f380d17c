"""Tests of the compliant-spatula scene (contactkit.sim.spatula, thesis chapter III).

Physics is checked against independent numerics (dense sampling of the
deformed blade, numerical integration of the penalty load), raw episodes
against the official readers (mcap_ros2, plyfile) and the pipeline's own
episode.yaml parser and ingest.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from contactkit.errors import ContactkitError
from contactkit.geometry.transforms import pose_inverse, transform_points
from contactkit.sim.spatula import (
    HOLDOUT_TOOLS,
    TOOLS,
    TRAINING_TOOLS,
    ContactSeekingPolicy,
    SpatulaScene,
    ToolSpec,
    generate_spatula_episodes,
    main,
    nonrigidity_figures,
)
from contactkit.sim.spatula_physics import action_transform, blade_points_M


def _rollout(tool: str, seed: int, steps: int):
    scene = SpatulaScene(tool, seed=seed)
    policy = ContactSeekingPolicy(rng=np.random.default_rng([seed, 5]))
    obs = scene.reset()
    out = []
    for _ in range(steps):
        obs = scene.step(policy(scene, obs))
        out.append(obs)
    return scene, out


def _edge_W(scene: SpatulaScene, obs, y: np.ndarray) -> np.ndarray:
    """Deformed tip-edge points (lower corner line) in W at blade coordinates y, m."""
    t = scene.tool
    p_M = blade_points_M(t, obs.deflection, obs.twist, t.length, y, -t.thickness / 2)
    return transform_points(obs.state.X_WM, p_M)


def _pressed(scene: SpatulaScene, depth: float, roll: float = 0.0):
    X = scene.pose_above_table([0.5, 0.0], -depth, tilt=[roll, 0.0, 0.0])
    return scene.reset(X)


# -- tools ------------------------------------------------------------------------------


def test_tools_have_three_training_and_one_holdout():
    assert len(TRAINING_TOOLS) >= 3
    assert HOLDOUT_TOOLS == ["spatula_d"]
    assert set(TRAINING_TOOLS) | set(HOLDOUT_TOOLS) == set(TOOLS)
    stiffness = {t.bending_stiffness for t in TOOLS.values()}
    assert len(stiffness) == len(TOOLS)  # every tool bends differently
    for tool in TOOLS.values():
        X = tool.X_EM
        assert np.allclose(X[:3, :3].T @ X[:3, :3], np.eye(3))
        assert abs(np.linalg.det(X[:3, :3]) - 1) < 1e-12


def test_toolspec_rejects_bad_values():
    good = TOOLS["spatula_a"]
    with pytest.raises(ContactkitError, match="thickness"):
        ToolSpec("bad", good.length, good.width, -1e-3, 2e11, 0.3, 0.2, 0.6)
    with pytest.raises(ContactkitError, match="mount_pitch"):
        ToolSpec("flat", good.length, good.width, 1e-3, 2e11, 0.3, 0.2, 0.0)
    with pytest.raises(ContactkitError, match="unknown tool"):
        SpatulaScene("spatula_z")


def test_cantilever_stiffness_matches_euler_bernoulli():
    t = TOOLS["spatula_a"]
    EI = t.youngs_modulus * t.width * t.thickness**3 / 12
    assert t.bending_stiffness == pytest.approx(3 * EI / t.length**3, rel=1e-12)
    # The deflected shape is w(x) = P x²(3L - x) / (6EI): check it at mid-span.
    P = 2.0
    delta = P / t.bending_stiffness
    p = blade_points_M(t, delta, 0.0, t.length / 2, 0.0, 0.0)
    assert p[2] == pytest.approx(P * (t.length / 2) ** 2 * (3 * t.length - t.length / 2) / (6 * EI), rel=1e-12)


# -- physics -----------------------------------------------------------------------------


def test_no_contact_above_table():
    scene = SpatulaScene("spatula_a", seed=0)
    obs = scene.reset(scene.pose_above_table([0.5, 0.05], 0.01))
    assert not obs.contact and obs.line_W is None and obs.line_E is None
    assert np.all(obs.wrench_E == 0) and np.all(obs.wrench_F == 0)
    assert obs.deflection == 0 and obs.twist == 0
    assert np.allclose(obs.X_WE, obs.X_WE_cmd)
    # Stepping sideways in the air stays out of contact.
    obs = scene.step(np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert not obs.contact and np.allclose(obs.X_WE, obs.X_WE_cmd)


def test_pressing_down_increases_force_monotonically():
    scene = SpatulaScene("spatula_b", seed=0)
    forces, deflections, errors = [], [], []
    for depth in np.linspace(0.001, 0.03, 12):
        obs = _pressed(scene, depth)
        assert obs.contact
        forces.append(obs.force_W[2])
        deflections.append(obs.deflection)
        errors.append(obs.pose_error)
    assert np.all(np.diff(forces) > 0)
    assert np.all(np.diff(deflections) > 0)
    assert np.all(np.diff(errors) > 0)
    # The series stiffness (controller + blade) is far below the table's.
    stiffness = np.diff(forces) / np.diff(np.linspace(0.001, 0.03, 12))
    assert np.all(stiffness < 1500.0) and np.all(stiffness > 100.0)


@pytest.mark.parametrize("tool, roll", [("spatula_a", 0.0), ("spatula_c", 0.08), ("spatula_d", -0.1)])
def test_force_balance_against_numerical_integration(tool, roll):
    scene = SpatulaScene(tool, seed=0)
    obs = _pressed(scene, 0.012, roll)
    # Slide it so friction acts as well.
    obs = scene.step(np.array([0.004, 0.003, 0.0, 0.0, 0.0, 0.0]))
    assert obs.contact
    t = scene.tool
    k = scene.params.table_stiffness
    y = np.linspace(-t.width / 2, t.width / 2, 200_001)
    z = _edge_W(scene, obs, y)[:, 2]
    q = k * np.maximum(0.0, -z)  # N/m along the edge
    normal = np.trapezoid(q, y)
    assert normal == pytest.approx(obs.force_W[2], rel=2e-4)
    # Blade restoring forces balance the table's load on it.
    n_W = obs.state.X_WM[:3, 2]
    assert t.bending_stiffness * obs.deflection == pytest.approx(obs.force_W @ n_W, rel=1e-9)
    mu_dir = obs.force_W / obs.force_W[2]
    torsion = np.trapezoid(q * y, y) * (mu_dir @ n_W)
    assert t.torsional_stiffness * obs.twist == pytest.approx(torsion, rel=2e-3, abs=1e-6)
    # Friction: tangential force is mu times normal, against the sliding tip.
    tangential = np.linalg.norm(obs.force_W[:2])
    assert tangential == pytest.approx(scene.params.friction * obs.force_W[2], rel=1e-9)
    slide_W = obs.X_WE_cmd[:3, :3] @ np.array([0.004, 0.003, 0.0])
    assert np.allclose(obs.force_W[:2] / tangential, -slide_W[:2] / np.linalg.norm(slide_W[:2]), atol=1e-6)


def test_offset_is_compliance_times_wrench():
    scene = SpatulaScene("spatula_a", seed=0)
    obs = _pressed(scene, 0.015, 0.05)
    obs = scene.step(np.array([0.0, 0.005, 0.0, 0.02, 0.0, 0.0]))
    assert obs.contact
    # Wrench at E from the numerically integrated line load on the deformed edge.
    t = scene.tool
    y = np.linspace(-t.width / 2, t.width / 2, 100_001)
    p_W = _edge_W(scene, obs, y)
    q = scene.params.table_stiffness * np.maximum(0.0, -p_W[:, 2])
    d_W = obs.force_W / obs.force_W[2]
    f_W = np.trapezoid(q, y) * d_W
    tau_W = np.cross(np.trapezoid(q[:, None] * (p_W - obs.X_WE[:3, 3]), y, axis=0), d_W)
    R_EW = obs.X_WE[:3, :3].T
    wrench_E = np.concatenate([R_EW @ f_W, R_EW @ tau_W])
    assert np.allclose(wrench_E, obs.wrench_E, rtol=1e-3, atol=1e-4)
    # Realised = commanded · T(K⁻¹ w_E).
    K = np.asarray(scene.params.impedance_stiffness)
    X_expected = obs.X_WE_cmd @ action_transform(obs.wrench_E / K)
    assert np.allclose(obs.X_WE, X_expected, atol=1e-10)
    assert obs.pose_error > 0.002
    # The F/T reading is the same wrench about F.
    X_EF = scene.params.X_EF
    f_F = X_EF[:3, :3].T @ obs.wrench_E[:3]
    tau_F = X_EF[:3, :3].T @ (obs.wrench_E[3:] - np.cross(X_EF[:3, 3], obs.wrench_E[:3]))
    assert np.allclose(obs.wrench_F, np.concatenate([f_F, tau_F]), atol=1e-12)


def test_truth_line_lies_on_table_and_on_deformed_blade():
    checked = 0
    for tool in ("spatula_a", "spatula_d"):
        scene, rollout = _rollout(tool, seed=3, steps=30)
        for obs in rollout:
            if not obs.contact:
                continue
            checked += 1
            t = scene.tool
            line = obs.line_W
            # On the table, up to the penalty penetration (a corner concentrates the load: < 1 mm).
            assert np.all(line[:, 2] <= 1e-9) and np.all(line[:, 2] > -1e-3)
            # On the deformed tip edge: each endpoint is the edge point at its y.
            y_ends = transform_points(pose_inverse(obs.state.X_WM), line)[:, 1]
            assert np.allclose(_edge_W(scene, obs, y_ends), line, atol=1e-9)
            # The segment is exactly the penetrating part of the edge.
            y = np.linspace(-t.width / 2, t.width / 2, 2001)
            z = _edge_W(scene, obs, y)[:, 2]
            lo, hi = np.sort(y_ends)
            assert np.all(z[(y > lo + 1e-6) & (y < hi - 1e-6)] < 0)
            assert np.all(z[(y < lo - 1e-6) | (y > hi + 1e-6)] > 0)
            # line_E is the same segment in the realised end-effector frame.
            assert np.allclose(transform_points(obs.X_WE, obs.line_E), line, atol=1e-12)
    assert checked > 20


def test_tip_edge_is_the_lowest_part_of_the_blade():
    # The solver only lets the tip edge touch the table; the policy must keep
    # the rest of the deformed blade above it.
    for tool in TOOLS:
        scene, rollout = _rollout(tool, seed=1, steps=30)
        t = scene.tool
        x = np.linspace(0, t.length, 60)[:, None]
        y = np.linspace(-t.width / 2, t.width / 2, 25)[None, :]
        for obs in rollout:
            p = transform_points(obs.state.X_WM, blade_points_M(t, obs.deflection, obs.twist, x, y, -t.thickness / 2))
            z = p[..., 2]
            assert z[-1].min() <= z[:-1].min() + 1e-9


def test_step_is_fast_and_substeps_end_at_the_state():
    scene, rollout = _rollout("spatula_a", seed=0, steps=5)
    policy = ContactSeekingPolicy(rng=np.random.default_rng(0))
    obs = rollout[-1]
    t0 = time.perf_counter()
    n = 0
    for _ in range(40):
        obs = scene.step(policy(scene, obs))
        n += obs.contact
    per_step = (time.perf_counter() - t0) / 40
    assert n > 10
    assert per_step < 0.025  # about 3 ms here; generous for loaded CI machines
    a = policy(scene, obs)
    obs2 = scene.step(a, substeps=4)
    assert len(obs2.path) == 4
    assert np.allclose(obs2.path[-1].X_WE, obs2.X_WE)
    assert np.allclose(obs2.path[1].X_WE_cmd, obs.X_WE_cmd @ action_transform(a * 0.5))


def test_bad_calls_raise():
    scene = SpatulaScene("spatula_a", seed=0)
    with pytest.raises(ContactkitError, match="reset"):
        scene.step(np.zeros(6))
    scene.reset()
    with pytest.raises(ContactkitError, match="action"):
        scene.step(np.array([0.0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(ContactkitError, match="action"):
        scene.step(np.zeros(3))


def test_nonrigidity_figures_on_a_small_sample():
    fig = nonrigidity_figures(episodes=24, steps=40, seed=0)  # seeded: the same 960 steps every run
    assert fig["in_contact_steps"] > 50
    assert fig["median_deflection_mm"] >= 5.0
    assert fig["median_pose_error_mm"] >= 2.0
    assert 0.3 < fig["contact_fraction"] < 0.98  # both contact and free steps occur


# -- sensors ------------------------------------------------------------------------------


def test_sensors_see_table_and_blade():
    scene = SpatulaScene("spatula_a", seed=0)
    obs = _pressed(scene, 0.01)
    cam = obs.camera_points()
    assert cam.shape == (scene.camera.width * scene.camera.height, 3) and cam.dtype == np.float32
    ok = np.isfinite(cam[:, 0])
    assert 0.5 < ok.mean() < 0.99  # dropouts are NaN
    cam_W = transform_points(scene.camera.X_WC, cam[ok])
    assert np.median(np.abs(cam_W[cam_W[:, 2] < 0.01, 2])) < 0.005  # table at z = 0 with mm noise
    assert np.sum(cam_W[:, 2] > 0.02) > 30  # the tool is in view
    scan = obs.scan_points()
    ok = np.isfinite(scan[:, 0])
    assert scan.shape == (scene.scanner.window**2, 3) and 0.9 < ok.mean() < 1.0
    scan_W = transform_points(scene.scanner.X_WS, scan[ok])
    table = scan_W[:, 2] < 0.001
    assert np.std(scan_W[table, 2]) < 4e-4  # sub-millimetre noise
    # Blade points just above the table along the true contact line (what 3.3.3 labels).
    a, b = obs.line_W
    s = np.clip((scan_W - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    dist = np.linalg.norm(scan_W - (a + s[:, None] * (b - a)), axis=1)
    assert np.sum((dist < 0.005) & (scan_W[:, 2] > 0.0015) & (scan_W[:, 2] < 0.004)) > 50
    # Sensor noise is a pure function of (seed, reset, step).
    assert np.array_equal(obs.scan_points(), obs.scan_points(), equal_nan=True)


def test_pipeline_labeler_recovers_the_truth_line():
    from contactkit.pipeline.labelers.contact_line import ContactLineConfig, label_contact_line, line_error

    scene = SpatulaScene("spatula_b", seed=0)
    # The spatula's tip is ~0.27 m below the flange: centre the clip box on it.
    cfg = ContactLineConfig(box_center_E=(0.0, 0.0, 0.25))
    errors = []
    # Level edges only: on a rolled edge (corner contact) the 1.5–4 mm band of
    # 3.3.3 still holds most of the lifted edge, so the label overshoots there.
    for depth, roll in ((0.008, 0.0), (0.015, 0.0), (0.02, 0.01), (0.012, -0.01)):
        obs = _pressed(scene, depth, roll)
        scan_W = transform_points(scene.scanner.X_WS, obs.scan_points())
        label = label_contact_line(scan_W, obs.X_WE, cfg=cfg)
        assert label.contact
        errors.append(line_error(label.line_W, obs.line_W))
    assert np.median(errors) < 0.005


@pytest.mark.parametrize("tool", ["spatula_b", "spatula_g"])
def test_labeler_clearance_measures_a_hovering_blade(tool):
    """The labeler's clearance (height of the lowest tool point the scan shows) against the scene's
    rigid tip edge, hovering 2-20 mm over the table: within the blade's thickness plus a millimetre of
    scan noise, and the same gap in the contact it reads about zero."""
    from contactkit.pipeline.labelers.contact_line import ContactLineConfig, label_contact_line

    scene = SpatulaScene(tool, seed=1)
    cfg = ContactLineConfig(box_center_E=(0.0, 0.0, 0.25))
    for gap in (0.003, 0.006, 0.012, 0.02):
        obs = scene.reset(scene.pose_above_table([0.5, 0.02], gap, tilt=[0.02, -0.03, 0.0]))
        lab = label_contact_line(transform_points(scene.scanner.X_WS, obs.scan_points()), obs.X_WE, cfg=cfg)
        true_gap = scene.rigid_edge_W(obs.X_WE)[:, 2].min()
        # within band_max (4 mm) a line-only label may read a hover as contact: the pipeline adds F/T
        assert gap < cfg.band_max or not lab.contact
        # the scanner sees the blade's upper face: the top of the edge, up to a thickness higher
        assert -1e-3 < lab.clearance - true_gap < scene.tool.thickness + 1e-3, (gap, lab.clearance, true_gap)
    pressed = label_contact_line(transform_points(scene.scanner.X_WS, _pressed(scene, 0.01).scan_points()),
                                 scene.observation.X_WE, cfg=cfg)
    assert pressed.contact and abs(pressed.clearance) < 2e-3


# -- raw episodes ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    out = tmp_path_factory.mktemp("raw")
    paths = generate_spatula_episodes(out, 2, seed=7, tools=["spatula_a", "spatula_d"], steps=4)
    return out, paths


def test_generated_episodes_follow_the_raw_contract(episodes):
    from contactkit.pipeline.sources.meta import load_episode_meta

    out, paths = episodes
    assert [p.name for p in paths] == ["spatula_s7_00000", "spatula_s7_00001"]
    tools = []
    for p in paths:
        meta = load_episode_meta(p)
        assert meta["kind"] == "robot" and meta["task"] == "spatula_contact"
        tools.append(meta["tool"])
        cal = meta["calibration"]
        assert set(cal["cameras"]) == {"scene"}
        assert cal["scanner"]["units"] == "mm"
        assert len(cal["ft"]["bias"]) == 6 and np.any(np.asarray(cal["ft"]["bias"]) != 0)
        assert (p / "log.mcap").is_file()
        assert len(list((p / "scans").glob("*.ply"))) == 5  # one per observation
        assert {f.name for f in (p / "truth").iterdir()} == {"contact.npz", "tool.json", "scene.json"}
    assert tools == ["spatula_a", "spatula_d"]


def test_mcap_decodes_and_matches_truth(episodes):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    _, paths = episodes
    p = paths[0]
    truth = np.load(p / "truth" / "contact.npz")
    import yaml

    meta = yaml.safe_load((p / "episode.yaml").read_text())
    bias = np.asarray(meta["calibration"]["ft"]["bias"])
    stamps: dict[str, list[int]] = {}
    wrench, poses, clouds = {}, {}, []
    with open(p / "log.mcap", "rb") as f:
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    for _, channel, _, msg in decoded:
        topic = channel.topic
        t = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        stamps.setdefault(topic, []).append(t)
        if topic == "/ft/wrench":
            f, tq = msg.wrench.force, msg.wrench.torque
            wrench[t] = np.array([f.x, f.y, f.z, tq.x, tq.y, tq.z])
        elif topic == "/robot/ee_pose":
            poses[t] = np.array([msg.pose.position.x, msg.pose.position.y, msg.pose.position.z])
        elif topic == "/camera/scene/points":
            pts = np.frombuffer(msg.data, dtype="<f4").reshape(-1, 3)
            clouds.append(pts)
    assert set(stamps) == {"/ft/wrench", "/robot/ee_pose", "/robot/ee_command", "/camera/scene/points"}
    for topic, ts in stamps.items():
        assert np.all(np.diff(ts) > 0), topic
    duration = truth["t"][-1] - stamps["/ft/wrench"][0]
    assert len(stamps["/ft/wrench"]) == duration // 2_000_000 + 1  # 500 Hz
    assert len(stamps["/robot/ee_pose"]) == duration // 10_000_000 + 1  # 100 Hz
    assert stamps["/camera/scene/points"] == list(truth["t"])
    # one command per action, issued at the observation that precedes it
    assert stamps["/robot/ee_command"] == list(truth["action_t"])
    # At rest, the bias-removed reading is the true wrench up to sensor noise.
    for k, t in enumerate(truth["t"]):
        assert np.all(np.abs(wrench[int(t)] - bias - truth["wrench_F"][k]) < 0.3)
        assert np.allclose(poses[int(t)], truth["X_WE"][k][:3, 3], atol=1e-9)
    assert all(len(c) == 96 * 72 and np.isnan(c).any() for c in clouds)
    assert truth["actions"].shape == (4, 6) and truth["line_W"].shape == (5, 2, 3)


def test_ply_scans_are_in_millimetres(episodes):
    from plyfile import PlyData

    _, paths = episodes
    p = paths[1]
    X_WS = np.asarray(__import__("yaml").safe_load((p / "episode.yaml").read_text())["calibration"]["scanner"]["X_WS"])
    for f in sorted((p / "scans").glob("*.ply")):
        v = PlyData.read(str(f))["vertex"]
        pts = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
        ok = np.isfinite(pts[:, 0])
        assert 0.9 < ok.mean() < 1.0
        # The scanner is about a metre from the table: depths of ~1000 in mm.
        assert 700 < np.median(pts[ok, 2]) < 1300
        table_W = transform_points(X_WS, pts[ok] / 1000.0)
        assert np.median(np.abs(table_W[table_W[:, 2] < 0.001, 2])) < 5e-4


def test_pipeline_ingests_generated_episode(episodes, tmp_path):
    from contactkit.pipeline.ingest import ingest_episode

    _, paths = episodes
    result = ingest_episode(paths[0], tmp_path / "ep", {})
    assert result["streams"]["scans"] == 5
    assert result["streams"]["camera_scene_points"] == 5
    assert result["streams"]["wrench"] > 400


def test_generation_is_deterministic_by_seed(tmp_path):
    a = generate_spatula_episodes(tmp_path / "a", 1, seed=3, steps=3, scans=False)[0]
    b = generate_spatula_episodes(tmp_path / "b", 1, seed=3, steps=3, scans=False)[0]
    c = generate_spatula_episodes(tmp_path / "c", 1, seed=4, steps=3, scans=False)[0]
    assert (a / "log.mcap").read_bytes() == (b / "log.mcap").read_bytes()
    assert (a / "log.mcap").read_bytes() != (c / "log.mcap").read_bytes()
    ta, tb = np.load(a / "truth" / "contact.npz"), np.load(b / "truth" / "contact.npz")
    for key in ta.files:
        assert np.array_equal(ta[key], tb[key], equal_nan=True), key
    assert not (a / "scans").exists()


def test_cli_writes_episodes(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--episodes", "1", "--steps", "2", "--seed", "5", "--no-scans",
                 "--tools", "spatula_c"]) == 0
    ep = tmp_path / "spatula_s5_00000"
    assert (ep / "episode.yaml").is_file()
    assert "tool: spatula_c" in (ep / "episode.yaml").read_text()
    assert "spatula_s5_00000" in capsys.readouterr().out
    with pytest.raises(ContactkitError, match="unknown tools"):
        main(["--out", str(tmp_path / "x"), "--episodes", "1", "--tools", "nope"])
    assert math.isfinite(TOOLS["spatula_c"].torsional_stiffness)


def test_episode_tools_names_each_generated_episodes_tool(tmp_path):
    from contactkit.sim.spatula import episode_tools

    generate_spatula_episodes(tmp_path, episodes=2, seed=0, steps=2, tools=["spatula_b", "spatula_d"], scans=False)
    (tmp_path / "not_generated").mkdir()
    tools = episode_tools(tmp_path)
    assert sorted(tools.values()) == ["spatula_b", "spatula_d"] and "not_generated" not in tools
