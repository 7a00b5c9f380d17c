"""Contact-line labeler (thesis 3.3.3): accuracy on synthetic noisy scans, the
pipeline stage's zarr output, and the ``label contact-line`` command.

The scans come from a small scene model written here: a table with a
Photoneo-like noise (0.3-0.5 mm along the view direction, NaN dropouts), a
spatula blade of 1-2.5 mm thickness bent against the table so that its edge
lies on it along a known segment (the whole edge or part of it: a tilted
tool touches with a corner), its shaft up to the end effector, a cube and a
ball out of the band, and a coin *in* the band but outside the clip box.
Visibility is a z-buffer along the table normal, so the table under the
blade is hidden as a scanner would see it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from contactkit.errors import ContactkitError, EpisodeError
from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose, pose_inverse, transform_points
from contactkit.pipeline.labelers import (
    ContactLineConfig,
    label_contact_line,
    label_episode_contact_lines,
    line_error,
)

# --------------------------------------------------------------------------- scene model

GRID = 1.0e-3  # scanner sampling on the table, m (a PhoXi M gives ~0.5-1 mm)


@dataclass
class Scene:
    points_W: np.ndarray  # (N, 3) with NaN rows, metres
    X_WE: np.ndarray  # (4, 4)
    line_W: np.ndarray | None  # (2, 3) truth, None when not in contact
    X_WT: np.ndarray  # table frame in W (table is z_T = 0)


def _zbuffer(points_T: np.ndarray) -> np.ndarray:
    """Keep the highest point per GRID cell: what a scanner above the table sees."""
    cells = np.floor(points_T[:, :2] / GRID).astype(np.int64)
    order = np.lexsort((-points_T[:, 2], cells[:, 1], cells[:, 0]))
    c = cells[order]
    first = np.r_[True, np.any(c[1:] != c[:-1], axis=1)]
    return points_T[order[first]]


def _grid(x0, x1, y0, y1, step=GRID / 2):
    # Samples at cell centres, so a GRID-step surface fills each cell once.
    xs, ys = np.arange(x0, x1, step) + step / 2, np.arange(y0, y1, step) + step / 2
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return X.ravel(), Y.ravel()


def make_scene(rng: np.random.Generator, contact: bool, partial: bool | None = None) -> Scene:
    """A random spatula press, in contact or hovering 5-20 mm above the table."""
    width = rng.uniform(0.04, 0.08)  # blade width along the edge, m
    length = 0.06  # blade length from the edge toward the handle, m
    thick = rng.uniform(1.0e-3, 2.5e-3)
    tilt = np.deg2rad(rng.uniform(8, 40))  # blade angle at the edge
    curv = rng.uniform(0.0, 3.0)  # bending, 1/m: height += curv * s^2
    partial = rng.random() < 0.3 if partial is None else partial
    if partial:  # a tilted tool: only part of the edge touches, the rest lifts off
        seg = rng.uniform(0.015, width)
        a_lo = rng.uniform(-width / 2, width / 2 - seg)
        a_hi = a_lo + seg
        k_lift = np.tan(np.deg2rad(rng.uniform(12, 30)))
    else:
        a_lo, a_hi, k_lift = -width / 2, width / 2, 0.0
    gap = 0.0 if contact else rng.uniform(5e-3, 20e-3)

    def bottom(a, s):
        lift = k_lift * (np.maximum(0.0, a - a_hi) + np.maximum(0.0, a_lo - a))
        return gap + s * np.tan(tilt) + curv * s**2 + lift

    # Table frame T: table z=0, edge along x at y=0, blade toward +y.
    tx, ty = _grid(-0.15, 0.15, -0.12, 0.15, GRID)
    parts = [np.stack([tx, ty, np.zeros_like(tx)], axis=1)]
    a, s = _grid(-width / 2, width / 2, 0.0, length)
    parts.append(np.stack([a, s, bottom(a, s) + thick], axis=1))
    # Shaft from the blade's end to the end effector (a cylinder, far above the band).
    p_end = np.array([0.0, length, bottom(0.0, length) + thick])
    p_E = np.array([0.0, length + 0.05, 0.18])
    u, phi = np.meshgrid(np.linspace(0, 1, 200), np.linspace(0, 2 * np.pi, 40), indexing="ij")
    axis = p_E - p_end
    n1 = np.cross(axis, [1.0, 0, 0])
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(axis / np.linalg.norm(axis), n1)
    ring = 0.008 * (np.cos(phi)[..., None] * n1 + np.sin(phi)[..., None] * n2)
    parts.append((p_end + u[..., None] * axis + ring).reshape(-1, 3))
    # Out-of-band objects: a 30 mm cube on the table and a ball in the air.
    cx, cy = _grid(-0.13, -0.10, 0.08, 0.11, GRID)
    parts.append(np.stack([cx, cy, np.full_like(cx, 0.03)], axis=1))
    ball = rng.normal(size=(3000, 3))
    parts.append(0.02 * ball / np.linalg.norm(ball, axis=1, keepdims=True) + [0.10, 0.10, 0.06])
    # In-band distractor outside the clip box: a 2.5 mm coin on a far patch of table.
    fx, fy = _grid(0.36, 0.44, -0.04, 0.04, GRID)
    coin = np.hypot(fx - 0.40, fy) < 0.012
    parts.append(np.stack([fx, fy, np.where(coin, 2.5e-3, 0.0)], axis=1))
    pts_T = _zbuffer(np.concatenate(parts))

    sigma = rng.uniform(0.3e-3, 0.5e-3)
    pts_T = pts_T + rng.normal(size=pts_T.shape) * [0.1e-3, 0.1e-3, sigma]
    pts_T[rng.random(len(pts_T)) < 0.01] = np.nan

    # E: z toward the contact, y along the edge (either way round).
    z_E = np.array([0.0, 0.0, 0.0]) - p_E
    z_E /= np.linalg.norm(z_E)
    y_E = np.array([1.0, 0, 0]) * (1 if rng.random() < 0.5 else -1)
    y_E -= (y_E @ z_E) * z_E
    y_E /= np.linalg.norm(y_E)
    X_TE = make_pose(np.stack([np.cross(y_E, z_E), y_E, z_E], axis=1), p_E)

    # An arbitrary world frame: the labeler must not assume "z is up".
    X_WT = make_pose(axis_angle_to_matrix(rng.normal(size=3) * 0.5), rng.uniform(-0.5, 0.5, 3))
    line_T = np.array([[a_lo, 0.0, 0.0], [a_hi, 0.0, 0.0]])
    return Scene(
        points_W=transform_points(X_WT, pts_T),
        X_WE=X_WT @ X_TE,
        line_W=transform_points(X_WT, line_T) if contact else None,
        X_WT=X_WT,
    )


# --------------------------------------------------------------------------- accuracy


def test_accuracy_on_noisy_synthetic_scans():
    rng = np.random.default_rng(12345)
    cfg = ContactLineConfig()
    errors, correct, n = [], 0, 0
    for i in range(48):
        contact = i % 4 != 0  # a quarter hover 5-20 mm above the table
        scene = make_scene(rng, contact)
        lab = label_contact_line(scene.points_W, scene.X_WE, None, cfg)
        n += 1
        correct += lab.contact == contact
        if contact and lab.line_W is not None:
            errors.append(line_error(lab.line_W, scene.line_W))
    errors = np.array(errors)
    assert correct / n >= 0.98, f"contact accuracy {correct}/{n}"
    assert len(errors) >= 0.98 * 36
    assert errors.mean() < 3e-3, f"mean endpoint error {errors.mean() * 1e3:.2f} mm"
    assert np.median(errors) < 2e-3


def test_partial_edge_contacts_end_where_the_edge_lifts_off():
    # A tool tilted about its length: only part of the edge touches, the rest
    # of the edge rises out of the band a few millimetres further on.
    rng = np.random.default_rng(7)
    errors, length_errors = [], []
    for _ in range(10):
        scene = make_scene(rng, contact=True, partial=True)
        lab = label_contact_line(scene.points_W, scene.X_WE)
        assert lab.contact
        errors.append(line_error(lab.line_W, scene.line_W))
        length = lambda line: np.linalg.norm(line[1] - line[0])  # noqa: E731
        length_errors.append(abs(length(lab.line_W) - length(scene.line_W)))
    assert np.mean(errors) < 3e-3, np.round(np.array(errors) * 1e3, 1)
    assert np.mean(length_errors) < 4e-3


def test_thesis_furthest_pair_is_the_fallback_and_less_accurate_on_tilted_blades():
    rng = np.random.default_rng(3)
    edge, pair = [], []
    for _ in range(5):
        scene = make_scene(rng, contact=True, partial=False)
        a = label_contact_line(scene.points_W, scene.X_WE, None, ContactLineConfig(refine="edge"))
        b = label_contact_line(scene.points_W, scene.X_WE, None, ContactLineConfig(refine="none"))
        edge.append(line_error(a.line_W, scene.line_W))
        pair.append(line_error(b.line_W, scene.line_W))
    assert np.mean(edge) < np.mean(pair)


def test_endpoints_are_ordered_by_y_in_E_and_line_E_matches_line_W():
    rng = np.random.default_rng(11)
    for _ in range(4):
        scene = make_scene(rng, contact=True)
        lab = label_contact_line(scene.points_W, scene.X_WE)
        assert lab.line_E[0, 1] <= lab.line_E[1, 1]
        np.testing.assert_allclose(transform_points(scene.X_WE, lab.line_E), lab.line_W, atol=1e-9)
        # The table normal points up: toward the end effector.
        assert lab.plane[:3] @ scene.X_WE[:3, 3] + lab.plane[3] > 0


def test_without_pose_box_centres_on_points_above_table_and_orders_by_world_y():
    rng = np.random.default_rng(5)
    scene = make_scene(rng, contact=True)
    # The coin is in band but far from the tool; a smaller box around the
    # points above the table (tool, cube, ball) leaves it out.
    lab = label_contact_line(scene.points_W, None, None, ContactLineConfig(box_size=(0.4, 0.4, 0.4)))
    assert lab.contact and lab.line_E is None
    assert lab.line_W[0, 1] <= lab.line_W[1, 1]
    assert line_error(lab.line_W, scene.line_W) < 4e-3


def test_clip_box_excludes_an_in_band_distractor():
    rng = np.random.default_rng(21)
    scene = make_scene(rng, contact=False)
    assert not label_contact_line(scene.points_W, scene.X_WE).contact
    # A box big enough to reach the coin finds it: the clip is what excludes it.
    huge = ContactLineConfig(box_size=(3.0, 3.0, 3.0))
    lab = label_contact_line(scene.points_W, scene.X_WE, None, huge)
    assert lab.contact
    coin_W = transform_points(scene.X_WT, np.array([0.40, 0.0, 0.0]))
    assert np.linalg.norm(lab.line_W.mean(axis=0) - coin_W) < 0.015


def test_known_plane_skips_the_fit():
    rng = np.random.default_rng(2)
    scene = make_scene(rng, contact=True)
    n = scene.X_WT[:3, 2]
    plane = (*n, -float(n @ scene.X_WT[:3, 3]))
    lab = label_contact_line(scene.points_W, scene.X_WE, None, ContactLineConfig(table_plane=plane))
    np.testing.assert_allclose(lab.plane, plane)
    assert line_error(lab.line_W, scene.line_W) < 4e-3


def test_contact_from_force():
    rng = np.random.default_rng(4)
    scene = make_scene(rng, contact=False)
    push = np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0])
    idle = np.array([0.5, 0.0, 0.3, 0.1, 0.0, 0.0])
    for mode, wrench, expect in [
        ("ft", push, True), ("ft", idle, False), ("either", push, True),
        ("both", push, False), ("line", push, False),
    ]:
        lab = label_contact_line(scene.points_W, scene.X_WE, wrench, ContactLineConfig(contact_from=mode))
        assert lab.contact is expect, mode
    with pytest.raises(ContactkitError, match="needs a wrench"):
        label_contact_line(scene.points_W, scene.X_WE, None, ContactLineConfig(contact_from="ft"))


def _load_wrench(X_WT: np.ndarray, a_lo: float, a_hi: float, deep: str, f: float = 6.0) -> np.ndarray:
    """The wrench in W (about W's origin) of a linearly growing load on the table-frame edge [a_lo, a_hi]
    along x, deepest at ``deep`` ("lo" | "hi" | "even": uniform), with some friction."""
    a = np.linspace(a_lo, a_hi, 201)
    w = {"lo": a_hi - a, "hi": a - a_lo, "even": np.ones_like(a)}[deep]
    w = f * w / w.sum()
    R = X_WT[:3, :3]
    p = transform_points(X_WT, np.stack([a, np.zeros_like(a), np.zeros_like(a)], 1))
    F = (R @ np.array([0.15, -0.1, 1.0]))[None] * w[:, None]  # pushing the tool off the table, with friction
    return np.concatenate([F.sum(0), np.cross(p, F).sum(0)])


def test_wrench_cut_keeps_the_stretch_the_centre_of_pressure_says_touches():
    from contactkit.pipeline.labelers.contact_line import _wrench_cut

    rng = np.random.default_rng(5)
    X_WT = make_pose(axis_angle_to_matrix(rng.normal(size=3) * 0.5), rng.uniform(-0.5, 0.5, 3))
    n = X_WT[:3, 2]
    plane = np.r_[n, -n @ X_WT[:3, 3]]
    full = transform_points(X_WT, np.array([[-0.035, 0, 0], [0.035, 0, 0]]))
    cfg = ContactLineConfig(refine_with_wrench=True)
    # a corner contact over [0.015, 0.035] that the scan sees as the whole edge: cut to it
    for deep, lo, hi in (("hi", 0.015, 0.035), ("lo", -0.035, -0.01)):
        cut = _wrench_cut(full, plane, _load_wrench(X_WT, lo, hi, deep), cfg)
        true = transform_points(X_WT, np.array([[lo, 0, 0], [hi, 0, 0]]))
        assert line_error(cut, true) < 1e-4, deep
    # a load the whole edge carries (even, or a trapezoid), a weak force, a load off the line: unchanged
    for w in (_load_wrench(X_WT, -0.035, 0.035, "even"), _load_wrench(X_WT, -0.035, 0.035, "hi"),
              _load_wrench(X_WT, 0.02, 0.035, "hi", f=0.1),
              _load_wrench(X_WT @ make_pose(p=[0.0, 0.03, 0.0]), 0.015, 0.035, "hi")):
        np.testing.assert_array_equal(_wrench_cut(full, plane, w, cfg), full)


def test_refine_with_wrench_needs_a_pose_and_a_wrench():
    rng = np.random.default_rng(6)
    scene = make_scene(rng, contact=True)
    cfg = ContactLineConfig(refine_with_wrench=True)
    with pytest.raises(ContactkitError, match="refine_with_wrench needs a wrench"):
        label_contact_line(scene.points_W, scene.X_WE, None, cfg)
    with pytest.raises(ContactkitError, match="X_WE"):
        label_contact_line(scene.points_W, None, np.zeros(6), cfg)
    with pytest.raises(ContactkitError, match="X_EF"):
        label_contact_line(scene.points_W, scene.X_WE, np.zeros(6), cfg, X_EF=np.ones((4, 4)))


def test_line_error_takes_the_better_order():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    np.testing.assert_allclose(line_error(a, a[::-1]), 0.0)
    b = a + [0, 0.003, 0]
    np.testing.assert_allclose(line_error(b[::-1], a), 0.003)
    np.testing.assert_allclose(line_error(np.stack([a, b]), np.stack([a, a])), [0.0, 0.003])


def test_config_validation():
    with pytest.raises(ContactkitError, match="band_min"):
        ContactLineConfig(band_min=5e-3, band_max=4e-3)
    with pytest.raises(ContactkitError, match="contact_from"):
        ContactLineConfig(contact_from="maybe")
    with pytest.raises(ContactkitError, match="unknown key"):
        ContactLineConfig.from_dict({"band_mx": 1.0})
    with pytest.raises(ContactkitError, match="cop_fraction"):
        ContactLineConfig(cop_fraction=0.7)
    with pytest.raises(ContactkitError, match="cop_tol"):
        ContactLineConfig(cop_tol=0.0)
    cfg = ContactLineConfig.from_dict({"box_size": [0.3, 0.3, 0.3], "band_max": 0.005})
    assert cfg.box_size == (0.3, 0.3, 0.3) and cfg.to_dict()["box_size"] == [0.3, 0.3, 0.3]


# --------------------------------------------------------------------------- stage


def _write_episode(root: Path, scenes: list[Scene], t_scans: list[int], with_wrench=True, wrench_F=None, X_EF=None):
    """wrench_F: one (6,) wrench in F per scene (default: 6 N along -z in contact); X_EF: into the episode's meta."""
    import zarr

    g = zarr.open_group(str(root / "episodes.zarr"), mode="w", zarr_format=3).create_group("ep_000")
    if X_EF is not None:
        g.attrs["episode"] = {"episode_id": "ep_000", "calibration": {"ft": {"X_EF": np.asarray(X_EF).tolist()}}}
    pts = [s.points_W[np.all(np.isfinite(s.points_W), axis=1)].astype(np.float32) for s in scenes]
    scans = g.create_group("scans", attributes={"units": "m", "frame": "W"})
    scans.create_array("t", data=np.asarray(t_scans, dtype=np.int64))
    scans.create_array("points", data=np.concatenate(pts) if pts else np.zeros((0, 3), np.float32))
    scans.create_array("offsets", data=np.cumsum([0] + [len(p) for p in pts]).astype(np.int64))
    # Poses at 100 Hz; the pose of scan k holds for 0.2 s around its stamp.
    t_pose, X = [], []
    for s, t in zip(scenes, t_scans):
        for dt in range(-100_000_000, 100_000_001, 10_000_000):
            t_pose.append(t + dt)
            X.append(s.X_WE)
    pose = g.create_group("ee_pose")
    pose.create_array("t", data=np.asarray(t_pose, dtype=np.int64))
    pose.create_array("data", data=np.asarray(X, dtype=np.float64).reshape(-1, 4, 4))
    if with_wrench:
        w = g.create_group("wrench")
        tw = np.asarray(t_pose, dtype=np.int64)
        fz = np.array([-6.0 if s.line_W is not None else 0.2 for s in scenes for _ in range(21)])
        w.create_array("t", data=tw)
        if wrench_F is None:
            w.create_array("data", data=np.stack([np.zeros_like(fz)] * 2 + [fz] + [np.zeros_like(fz)] * 3, axis=1))
        else:
            w.create_array("data", data=np.repeat(np.asarray(wrench_F, dtype=np.float64), 21, axis=0))
    return g


def test_stage_writes_the_documented_layout(tmp_path):
    import zarr

    rng = np.random.default_rng(99)
    scenes = [make_scene(rng, True), make_scene(rng, False), make_scene(rng, True)]
    t_scans = [1_000_000_000, 2_000_000_000, 3_000_000_000]
    g = _write_episode(tmp_path, scenes, t_scans)
    dest = tmp_path / "labels_tmp" / "contact_line"
    summary = label_episode_contact_lines(g, dest, {"contact_from": "both"})
    assert summary["scans"] == 3 and summary["contact"] == 2 and summary["lines"] == 2

    out = zarr.open_group(str(dest), mode="r")
    assert out.metadata.zarr_format == 3
    np.testing.assert_array_equal(out["t"][:], t_scans)
    assert out["t"].dtype == np.int64 and out["contact"].dtype == bool
    assert out["data"].shape == (3, 2, 3) and out["line_E"].shape == (3, 2, 3)
    np.testing.assert_array_equal(out["contact"][:], [True, False, True])
    assert np.all(np.isnan(out["data"][1])) and np.all(np.isnan(out["line_E"][1]))
    for k in (0, 2):
        assert line_error(out["data"][k], scenes[k].line_W) < 4e-3
        np.testing.assert_allclose(transform_points(scenes[k].X_WE, out["line_E"][k]), out["data"][k], atol=1e-6)
    attrs = dict(out.attrs)
    assert attrs["units"] == "m" and attrs["frame"] == "W"
    assert attrs["labeler"]["name"] == "contact_line"
    assert attrs["labeler"]["config"]["contact_from"] == "both"
    json.dumps(attrs)  # plain JSON
    with pytest.raises(Exception):  # a fresh group: never writes over one
        label_episode_contact_lines(g, dest, {})


def test_stage_moves_the_wrench_into_W_with_the_episodes_X_EF(tmp_path):
    import zarr

    from contactkit.geometry.transforms import transform_wrench

    rng = np.random.default_rng(12)
    scene = make_scene(rng, True, partial=False)
    a, b = transform_points(pose_inverse(scene.X_WT), scene.line_W)[:, 0]
    lo, hi = min(a, b), max(a, b)
    # the whole edge lies on the table, but a corner carries the load: the wrench says where
    w_W = _load_wrench(scene.X_WT, hi - 0.4 * (hi - lo), hi, "hi")
    X_EF = make_pose(axis_angle_to_matrix([0.0, 0.0, 0.5]), [0.0, 0.01, 0.04])
    w_F = transform_wrench(pose_inverse(scene.X_WE @ X_EF), w_W)
    g = _write_episode(tmp_path, [scene], [1_000_000_000], wrench_F=[w_F], X_EF=X_EF)
    params = {"contact_from": "both", "refine_with_wrench": True}
    label_episode_contact_lines(g, tmp_path / "lab" / "contact_line", params)
    got = zarr.open_group(str(tmp_path / "lab" / "contact_line"), mode="r")["data"][0]
    cfg = ContactLineConfig.from_dict(params)
    direct = label_contact_line(scene.points_W, scene.X_WE, w_F, cfg, X_EF=X_EF).line_W
    np.testing.assert_allclose(got, direct, atol=1e-9)
    true = transform_points(scene.X_WT, np.array([[hi - 0.4 * (hi - lo), 0, 0], [hi, 0, 0]]))
    assert line_error(got, true) < 3e-3
    scan_only = label_contact_line(scene.points_W, scene.X_WE, w_F, ContactLineConfig(contact_from="both")).line_W
    assert line_error(scan_only, true) > 0.01  # the scan alone labels the whole edge


def test_stage_rejects_bad_episodes(tmp_path):
    rng = np.random.default_rng(1)
    scene = make_scene(rng, True)
    g = _write_episode(tmp_path / "a", [scene], [1_000_000_000])
    # A scan two seconds away from any pose: the clocks are off.
    g["scans"]["t"][:] = np.array([5_000_000_000])
    with pytest.raises(EpisodeError, match="no ee_pose within"):
        label_episode_contact_lines(g, tmp_path / "a" / "out", {})

    g = _write_episode(tmp_path / "b", [scene], [1_000_000_000], with_wrench=False)
    with pytest.raises(EpisodeError, match="'wrench' is missing"):
        label_episode_contact_lines(g, tmp_path / "b" / "out", {"contact_from": "ft"})
    with pytest.raises(ContactkitError, match="unknown key"):
        label_episode_contact_lines(g, tmp_path / "b" / "out", {"bogus": 1})


def test_stage_empty_scan_is_an_episode_error(tmp_path):
    import zarr

    g = zarr.open_group(str(tmp_path / "e.zarr"), mode="w", zarr_format=3).create_group("ep_empty")
    scans = g.create_group("scans")
    scans.create_array("t", data=np.array([10, 20], dtype=np.int64))
    scans.create_array("points", data=np.zeros((0, 3), np.float32))
    scans.create_array("offsets", data=np.zeros(3, np.int64))
    pose = g.create_group("ee_pose")
    pose.create_array("t", data=np.array([10, 20], dtype=np.int64))
    pose.create_array("data", data=np.stack([np.eye(4)] * 2))
    with pytest.raises(EpisodeError, match="ep_empty: scan 0 at t=10 ns is empty"):
        label_episode_contact_lines(g, tmp_path / "out", {})
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- CLI


def _write_ply(path: Path, points_mm: np.ndarray, text: bool) -> None:
    from plyfile import PlyData, PlyElement

    v = np.empty(len(points_mm), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    v["x"], v["y"], v["z"] = points_mm.T
    PlyData([PlyElement.describe(v, "vertex")], text=text).write(str(path))


@pytest.mark.parametrize("text", [True, False], ids=["ascii", "binary"])
def test_cli_labels_a_ply_in_mm_in_the_scanner_frame(tmp_path, capsys, text):
    from contactkit.cli.label import contact_line_main

    rng = np.random.default_rng(8)
    scene = make_scene(rng, contact=True)
    # A scanner 1 m above the table looking down; the PLY is in S, in mm, with NaNs.
    X_WS = scene.X_WT @ make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 1.0])
    if text:  # ASCII PLY is slow to parse: keep the scan near the tool.
        keep = np.linalg.norm(scene.points_W - scene.line_W.mean(axis=0), axis=1) < 0.08
        scene.points_W = scene.points_W[keep | np.isnan(scene.points_W[:, 0])]
    points_S = transform_points(pose_inverse(X_WS), scene.points_W)
    _write_ply(tmp_path / "scan.ply", points_S * 1e3, text=text)
    (tmp_path / "X_WS.json").write_text(json.dumps(X_WS.tolist()))
    (tmp_path / "X_WE.json").write_text(json.dumps(scene.X_WE.tolist()))

    rc = contact_line_main([str(tmp_path / "scan.ply"), "--X-WS", str(tmp_path / "X_WS.json"),
                            "--X-WE", str(tmp_path / "X_WE.json")])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and len(out) == 1
    label = json.loads(out[0])
    assert label["contact"] is True
    assert line_error(np.array(label["line"]), scene.line_W) < 4e-3
    # Same scan without poses: the line comes back in the scan frame.
    rc = contact_line_main([str(tmp_path / "scan.ply")])
    label = json.loads(capsys.readouterr().out)
    assert rc == 0 and label["contact"] is True
    line_S = transform_points(pose_inverse(X_WS), scene.line_W)
    assert line_error(np.array(label["line"]), line_S) < 4e-3


def test_cli_no_contact_prints_null_line(tmp_path, capsys):
    from contactkit.cli.label import contact_line_main

    scene = make_scene(np.random.default_rng(9), contact=False)
    _write_ply(tmp_path / "scan.ply", scene.points_W, text=False)
    (tmp_path / "X_WE.json").write_text(json.dumps(scene.X_WE.tolist()))
    rc = contact_line_main([str(tmp_path / "scan.ply"), "--units", "m", "--X-WE", str(tmp_path / "X_WE.json")])
    assert rc == 0
    assert json.loads(capsys.readouterr().out) == {"contact": False, "line": None}


def test_cli_errors_are_one_line(tmp_path, capsys):
    from contactkit.cli.label import contact_line_main

    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nthis is not a ply")
    nan = np.full((10, 3), np.nan)
    _write_ply(tmp_path / "empty.ply", nan, text=True)
    (tmp_path / "bad_pose.json").write_text("[[1, 0], [0, 1]]")
    scene = make_scene(np.random.default_rng(9), contact=False)
    _write_ply(tmp_path / "ok.ply", scene.points_W * 1e3, text=False)
    cases = [
        [str(tmp_path / "missing.ply")],
        [str(tmp_path / "garbage.ply")],
        [str(tmp_path / "empty.ply")],
        [str(tmp_path / "ok.ply"), "--X-WE", str(tmp_path / "bad_pose.json")],
        [str(tmp_path / "ok.ply"), "--X-WS", str(tmp_path / "nope.json")],
        [str(tmp_path / "ok.ply"), "--set", "band_mx=1"],
    ]
    for argv in cases:
        rc = contact_line_main(argv)
        cap = capsys.readouterr()
        lines = cap.err.strip().splitlines()
        assert rc == 2, argv
        assert len(lines) == 1 and lines[0].startswith("contactkit: error: "), (argv, cap.err)
        assert cap.out == ""


def test_cli_entry_point_unreadable_file_no_traceback(tmp_path):
    (tmp_path / "bad.ply").write_bytes(b"\x00\x01 definitely not a ply")
    proc = subprocess.run(
        [sys.executable, "-m", "contactkit.cli", "label", "contact-line", str(tmp_path / "bad.ply")],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("contactkit: error:"), proc.stderr


# --------------------------------------------------------------------------- simulator scans


@pytest.mark.slow
def test_on_spatula_scene_scans():
    """Scans rendered by the chapter III scene simulator (contactkit.sim.spatula).

    Its steel blades are 0.6-1.8 mm thin and its scanner's noise 0.15 mm, unlike
    the scene model above. Some of its corner contacts leave the rest of the
    edge hovering under half a millimetre: no scan resolves that, so the scan's
    label spans the whole edge there (its median, not its mean, is under 3 mm).
    The wrench's centre of pressure (``refine_with_wrench``) tells those apart:
    then the mean is under 3 mm too. Its policy also hovers the edge 0.3-3 mm
    above the table, in the band: the flag needs the F/T as well there
    (``contact_from="both"``).
    """
    sim = pytest.importorskip("contactkit.sim.spatula")
    cfgs = {"scan": ContactLineConfig(contact_from="both", force_threshold=0.25),  # 5 sigma of the F/T noise
            "wrench": ContactLineConfig(contact_from="both", force_threshold=0.25, refine_with_wrench=True)}
    errors = {k: [] for k in cfgs}
    correct, n = 0, 0
    for ep in range(6):  # 72 scans: 98 % allows one miss
        scene = sim.SpatulaScene(sim.TRAINING_TOOLS[ep % len(sim.TRAINING_TOOLS)], seed=ep)
        policy = sim.ContactSeekingPolicy(np.random.default_rng(ep))
        obs = scene.reset()
        for _ in range(12):
            obs = scene.step(policy(scene, obs))
            points_W = transform_points(scene.scanner.X_WS, obs.scan_points().astype(np.float64))
            n += 1
            for k, cfg in cfgs.items():
                lab = label_contact_line(points_W, obs.X_WE, obs.wrench_F, cfg, X_EF=scene.params.X_EF)
                correct += k == "scan" and lab.contact == obs.contact
                if obs.contact and lab.line_W is not None:
                    errors[k].append(line_error(lab.line_W, obs.line_W))
    assert correct / n >= 0.98
    scan, wrench = (np.array(errors[k]) for k in cfgs)
    assert len(scan) >= 5 and len(wrench) == len(scan)
    assert np.median(scan) < 3e-3, np.round(scan * 1e3, 1)
    # the F/T's centre of pressure settles the corner contacts the scan sees as whole edges
    assert wrench.mean() < 3e-3 and wrench.mean() < 0.6 * scan.mean(), (scan.mean(), wrench.mean())


def test_stage_with_a_malformed_X_EF_is_an_episode_error(tmp_path):
    rng = np.random.default_rng(13)
    g = _write_episode(tmp_path, [make_scene(rng, True)], [1_000_000_000], X_EF=np.eye(4))
    g.attrs["episode"] = {"calibration": {"ft": {"X_EF": [[1, 0], [0]]}}}
    with pytest.raises(EpisodeError, match="X_EF"):
        label_episode_contact_lines(g, tmp_path / "lab" / "contact_line", {"refine_with_wrench": True})
    # without the option the calibration is not read
    label_episode_contact_lines(g, tmp_path / "lab2" / "contact_line", {})
