"""The chapter V data path (docs/deformable-rigid.md): fem_push episodes → ingest → dr_label → samples → pack.

On three real Drake pushes (a push and a pivot of a rectangle, a push of a triangle) and four hostile copies:
the job writes shards of kind deformable_rigid, the triangle held out by shape; the table-contact flags from
pose and geometry agree with Drake's active vertices; the tool's contact centroid lies on the block's surface;
the Δq labels compose back to the block's poses; each hostile steps.npz is quarantined with a one-line reason
while the rest complete; a second run skips everything.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

GOOD = ("push_00000", "push_00001", "push_00002")


def _labels(out, eid):
    return zarr.open_group(out / "labels.zarr" / eid / "dr", mode="r")


def test_job_writes_shards_of_the_kind_with_padding_and_the_shape_holdout(dr_job):
    from contactkit.datasets.loader import ShardDataset

    raw, out, first, _ = dr_job[:4]
    manifest = json.loads((out / "datasets" / "deformable_rigid" / "manifest.json").read_text())
    assert manifest["kind"] == "deformable_rigid" and manifest["split"]["holdout_by"] == "shape"
    splits = manifest["splits"]
    assert splits["test_unseen"]["episodes"] == 1 and splits["test_unseen"]["samples"] >= 1
    assert sum(s["episodes"] for s in splits.values()) == 3
    held = list(ShardDataset(out / "datasets" / "deformable_rigid", "test_unseen"))
    assert all(s["__key__"].startswith("push_00002__") and int(s["shape"]) == 1 for s in held)
    s = held[0]
    assert s["tool_points"].shape == (5, 128, 3) and s["object_vertices"].shape == (5, 16, 4)
    n = int(s["n_vertices"])
    assert n == 6  # a triangular prism
    assert np.array_equal(s["object_vertices"][:, n:], np.repeat(s["object_vertices"][:, :1], 16 - n, axis=1))
    assert np.all(np.isnan(s["env_points"][:, n:])) and not s["env_active"][:, n:].any()
    act = s["env_active"][:, :n]
    assert act.any() and np.all(np.isnan(s["env_forces"][:, :n][~act])) and np.all(np.isfinite(s["env_forces"][:, :n][act]))
    # the vertex flag of the encoder's input is the label's table contact
    lab = _labels(out, "push_00002")
    k = int(s["step"])
    assert np.array_equal(s["object_vertices"][:, :n, 3] == 1, lab["table_contact"][k:k + 5])
    # gravity is m·g in E_k: its norm is the mass times g
    assert np.allclose(np.linalg.norm(s["gravity"], axis=1), float(s["mass"]) * 9.81, rtol=1e-5)


def test_table_contact_flags_agree_with_drakes_active_vertices(dr_job):
    """>= 95 % of steps agree on every vertex. The rest (docs/deformable-rigid.md) are pivot steps where a
    vertex has just lifted off: above its contact sphere's radius but within ``table_margin`` of it, so
    flagged, while Drake's sphere carries no force; the test allows only that kind of disagreement."""
    _, out, _, _ = dr_job[:4]
    steps = agree = 0
    for eid in GOOD:
        lab = _labels(out, eid)
        ep = zarr.open_group(out / "episodes.zarr" / eid, mode="r")
        radius = float(ep["object_mesh"].attrs["contact_sphere_radius"])
        margin = float(lab.attrs["labeler"]["config"]["table_margin"])
        flag, active, height = lab["table_contact"][:], lab["env_active"][:], lab["vertex_height"][:]
        steps += len(flag)
        agree += int(np.all(flag == active, axis=1).sum())
        assert lab.attrs["table_contact_agreement"] == pytest.approx(np.all(flag == active, axis=1).mean())
        for k, v in zip(*np.nonzero(flag != active)):
            assert flag[k, v] and not active[k, v], (eid, k, v)  # flagged, Drake not touching
            assert radius < height[k, v] <= radius + margin, (eid, k, v, height[k, v])
            assert np.all(ep["env_contact/f_W"][k, v] == 0.0)
    assert agree / steps >= 0.95, f"flags agree on {agree}/{steps} steps"
    # the pivot lifts a vertex: both say so
    lab = _labels(out, "push_00001")
    assert (~lab["env_active"][:]).sum(axis=1).min() > (~lab["env_active"][0]).size // 2


def test_tool_contact_centroid_lies_on_the_block_surface(dr_job):
    import open3d as o3d

    _, out, _, _ = dr_job[:4]
    for eid in GOOD:
        ep = zarr.open_group(out / "episodes.zarr" / eid, mode="r")
        V_B, tri = ep["object_mesh/vertices"][:], ep["object_mesh/triangles"][:]
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(V_B.astype(np.float32)), o3d.core.Tensor(tri.astype(np.uint32)))
        X_WB, p_WC = ep["object_pose/data"][:], ep["tool_contact/p_WC"][:]
        c = ep["tool_contact/data"][:]
        p_B = np.einsum("sji,sj->si", X_WB[:, :3, :3], p_WC - X_WB[:, :3, 3])[c]
        d = scene.compute_distance(o3d.core.Tensor(p_B.astype(np.float32))).numpy()
        assert len(d) and d.max() < 1e-3, (eid, d)
        # the label's own signed distance says the same, and its contact point is the centroid in E_k
        lab = _labels(out, eid)
        assert np.nanmax(np.abs(lab["tool_surface_distance"][:])) < 1e-3
        X_WE = ep["ee_pose/data"][:]
        p_W = np.einsum("sij,sj->si", X_WE[:, :3, :3], lab["data"][:]) + X_WE[:, :3, 3]
        assert np.allclose(p_W[c], p_WC[c], atol=1e-12)


def test_delta_q_labels_compose_to_the_block_poses(dr_job):
    from contactkit.geometry.transforms import axis_angle_to_matrix

    _, out, _, _ = dr_job[:4]
    for eid in GOOD:
        ep = zarr.open_group(out / "episodes.zarr" / eid, mode="r")
        X_WE, X_WB = ep["ee_pose/data"][:], ep["object_pose/data"][:]
        dq = _labels(out, eid)["delta_q"][:]
        assert np.all(np.isnan(dq[-1])) and np.all(np.isfinite(dq[:-1]))
        X = X_WB[0].copy()
        for k in range(len(dq) - 1):
            R_WE = X_WE[k, :3, :3]
            X[:3, 3] = X[:3, 3] + R_WE @ dq[k, :3]
            X[:3, :3] = R_WE @ axis_angle_to_matrix(dq[k, 3:]) @ R_WE.T @ X[:3, :3]
            assert np.abs(X - X_WB[k + 1]).max() < 1e-9, (eid, k)
        assert np.abs(X_WB[-1, :3, 3] - X_WB[0, :3, 3]).max() > 1e-3  # the block moved


def test_hostile_steps_npz_is_quarantined_and_the_rest_complete(dr_job):
    _, out, first, _, HOSTILE = dr_job
    reasons = {e["episode"]: e["reason"] for e in first.errors}
    assert set(reasons) == set(HOSTILE), reasons
    for eid, reason in reasons.items():
        assert "\n" not in reason and "fem/steps.npz" in reason, reason
    assert "declares shape (106, 4, 4)" in reasons[HOSTILE[0]]
    assert "pickle" in reasons[HOSTILE[1]]
    assert "symlink leads outside the episode" in reasons[HOSTILE[2]]
    assert "not a readable npz" in reasons[HOSTILE[3]]
    assert not any((out / "episodes.zarr" / eid).exists() for eid in HOSTILE)
    by_stage = {r.stage: r for r in first.stages}
    assert by_stage["ingest"].succeeded == 3 and by_stage["ingest"].failed == 4
    assert by_stage["dr_label"].succeeded == 3 and by_stage["samples"].succeeded == 3


def test_a_second_run_redoes_nothing(dr_job):
    _, _, first, second, HOSTILE = dr_job
    for r in second.stages:
        assert r.succeeded == 0 and r.skipped + r.kept == r.total, r
    assert {e["episode"] for e in second.errors} == set(HOSTILE)


def test_a_window_renders_and_views(dr_job, tmp_path):
    from contactkit.datasets.viz import render_step

    _, out, _, _ = dr_job[:4]
    ds = out / "datasets" / "deformable_rigid"
    png = render_step(ds, "push_00001", 0, tmp_path / "w.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    pytest.importorskip("rerun")
    from contactkit.datasets.view import view_episode

    ep = view_episode(ds, "push_00001", out=tmp_path / "w.rrd")
    assert ep.steps and (tmp_path / "w.rrd").stat().st_size > 1000
