"""The Done-when test of the FEM press source and NDCF labeling (thesis 4.4.3.1).

Three real Drake presses (box, curves, ridges) go through ``fem_generate`` and
the ``ndcf`` job; a fourth press with a material Drake rejects and a fifth that
is stopped before it comes to rest are quarantined with their reasons while
the others complete. Checks: the contact patch lies on the deformed surface
(and on Drake's own contact surface), the wrist wrench from the actuation
balances the total contact force at rest (5 % + 0.05 N), and the SDF signs
agree with an inside test on the tet mesh (volume, not ray parity).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

pytest.importorskip("pydrake")

from contactkit.pipeline import jobs  # noqa: E402

COARSE = ["+generate.press.terrain_cell=0.004"]  # as in conftest.py: fewer convex terrain pieces

def test_failed_and_diverged_presses_are_quarantined(press_job):
    raw, _, gen, _ = press_job
    errors = {e["episode"]: e["reason"] for e in gen.errors}
    assert set(errors) == {"press_00003", "press_00004"}
    assert "poissons_ratio" in errors["press_00003"]
    assert "not at rest" in errors["press_00004"]
    lines = [json.loads(x) for x in (raw / "errors.jsonl").read_text().splitlines()]
    assert {x["episode"] for x in lines} == set(errors)
    assert sorted(p.name for p in raw.iterdir() if p.is_dir() and not p.name.startswith(".")) == \
        ["press_00000", "press_00001", "press_00002"]
    # A re-run resumes: nothing is simulated again.
    again = jobs.run("fem_generate", [f"out={raw}", "generate.episodes=3", "workers=0", *COARSE])
    assert again.stages[0].skipped == 3 and again.stages[0].succeeded == 0


def test_quarantined_presses_are_not_simulated_again(press_job):
    raw, _, gen, _ = press_job
    same = [f"out={raw}", "generate.episodes=5", "generate.terrain=all", "workers=0",
            "+generate.per_press.3.poissons_ratio=0.5", "+generate.per_press.4.hold=0.0", *COARSE]
    jobs.run("fem_generate", same)  # the fixture's state, whatever ran on this folder before
    records = sorted((raw / ".contactkit" / "errors" / "generate").glob("*.json"))
    assert [p.stem for p in records] == ["press_00003", "press_00004"]
    before = [p.stat().st_mtime_ns for p in records]
    again = jobs.run("fem_generate", same)
    s = again.stages[0]
    assert (s.skipped, s.succeeded, s.failed, s.kept) == (3, 0, 2, 2)
    assert [p.stat().st_mtime_ns for p in records] == before  # no new attempt wrote its record
    assert {e["episode"]: e["reason"] for e in again.errors} == {e["episode"]: e["reason"] for e in gen.errors}
    assert all(e["retry"] is False for e in again.errors)


def test_raw_episode_contract(press_job):
    raw, out, _, lab = press_job
    assert not lab.errors
    terrains = set()
    for d in sorted(p for p in raw.iterdir() if p.is_dir() and not p.name.startswith(".")):
        import yaml

        meta = yaml.safe_load((d / "episode.yaml").read_text())
        assert meta["kind"] == "fem_press" and meta["material"]["youngs_modulus"] == 1.1e4
        assert 0.003 <= meta["press"]["depth"] <= 0.010
        terrains.add(meta["terrain"]["kind"])
        g = zarr.open_group(out / "episodes.zarr" / d.name, mode="r")
        assert set(g.group_keys()) >= {"ee_pose", "wrench", "fem_nominal", "fem_deformed", "terrain", "contact"}
        assert "fem/sponge_deformed.vtk" in g.attrs["provenance"]["inputs"]
    assert terrains == {"box", "curves", "ridges"}


def test_wrench_from_actuation_balances_contact_force(press_job):
    _, out, _, _ = press_job
    for ep in ("press_00000", "press_00001", "press_00002"):
        g = zarr.open_group(out / "episodes.zarr" / ep, mode="r")
        X_WE = g["ee_pose/data"][0]
        f_W = X_WE[:3, :3] @ g["wrench/data"][0][:3]
        total = g["contact/F_Ac_W"][:][:, :3].sum(axis=0)
        assert np.linalg.norm(total) > 0.05, ep  # the press made real contact
        assert np.linalg.norm(f_W - total) <= 0.05 * np.linalg.norm(total) + 0.05, (ep, f_W, total)
        # The terrain pushes the sponge back up, against the press.
        assert total[2] > 0


def test_contact_patch_on_deformed_surface_and_drake_contact(press_job):
    from contactkit.geometry.sdf import MeshSDF
    from contactkit.geometry.transforms import pose_inverse, transform_points

    _, out, _, _ = press_job
    for ep in ("press_00000", "press_00001", "press_00002"):
        lab = zarr.open_group(out / "labels.zarr" / ep / "ndcf", mode="r")
        g = zarr.open_group(out / "episodes.zarr" / ep, mode="r")
        patch = lab["data"][:]
        assert len(patch) > 0, ep
        surf = MeshSDF(lab["mesh_vertices"][:], lab["mesh_triangles"][:])
        assert np.abs(surf.signed_distance(patch)).max() < 1e-5
        # Drake's contact surfaces lie where the labels say contact is.
        X_EW = pose_inverse(g["ee_pose/data"][0])
        drake_E = transform_points(X_EW, g["contact/vertices"][:])
        d = np.linalg.norm(drake_E[:, None] - patch[None], axis=2).min(axis=1)
        assert np.median(d) < 0.003, (ep, np.median(d))
        # Every contact point sits within the threshold of the terrain, in E.
        terrain = MeshSDF(transform_points(X_EW, g["terrain/vertices"][:]), g["terrain/triangles"][:])
        assert terrain.signed_distance(patch).max() <= 5e-4 + 1e-6


def test_the_drake_label_is_drake_contact_and_both_labels_are_kept(press_job, tmp_path):
    from contactkit.geometry.sdf import MeshSDF
    from contactkit.geometry.transforms import pose_inverse
    from contactkit.pipeline.ndcf_stages import drake_contact_triangles

    raw, out, _, _ = press_job
    for ep in ("press_00000", "press_00001", "press_00002"):
        lab = zarr.open_group(out / "labels.zarr" / ep / "ndcf", mode="r")
        band, drake = lab["surface_contact_band"][:], lab["surface_contact_drake"][:]
        # the default label is the band, stored beside Drake's; Drake's patch is the smaller, inside the band's
        assert np.array_equal(lab["surface_contact"][:], band) and drake.any(), ep
        assert drake.sum() < band.sum() and (drake & ~band).sum() <= 0.02 * drake.sum(), ep
        area = lab.attrs["contact_area_m2"]
        assert abs(lab.attrs["contact_area_drake_label_m2"] - area) < abs(lab.attrs["contact_area_band_m2"] - area), ep
    # label.contact=drake: surface_contact is Drake's, with positives on the contact polygons moved onto the
    # deformed surface
    small = ["workers=0", "samples.rotations=1", "ndcf_label.params.n_query=2000", "ndcf_label.params.n_surface=2000",
             "ndcf_label.params.n_nominal=1000"]
    assert not jobs.run("ndcf", [f"raw={raw}", f"out={tmp_path / 'band'}", *small]).errors
    res = jobs.run("ndcf", [f"raw={raw}", f"out={tmp_path / 'out'}", *small, "ndcf_label.params.contact=drake",
                            "ndcf_label.params.drake_positives=300"])
    assert not res.errors
    for ep in ("press_00000", "press_00001", "press_00002"):
        lab = zarr.open_group(tmp_path / "out" / "labels.zarr" / ep / "ndcf", mode="r")
        g = zarr.open_group(tmp_path / "out" / "episodes.zarr" / ep, mode="r")
        pts, c = lab["surface_points"][:], lab["surface_contact"][:]
        assert len(pts) == 2000 + 300 and c[2000:].all() and np.array_equal(c, lab["surface_contact_drake"][:])
        assert lab["surface_uniform"][:2000].all() and not lab["surface_uniform"][2000:].any()
        surf = MeshSDF(lab["mesh_vertices"][:], lab["mesh_triangles"][:])
        assert np.abs(surf.signed_distance(pts[2000:])).max() < 1e-5  # on the deformed surface
        v, f = drake_contact_triangles(g, pose_inverse(g["ee_pose/data"][0]))
        d = MeshSDF(v, f).distance(pts[c])
        assert np.median(d) < 2e-4 and np.array_equal(lab["data"][:], pts[c])
        # only the label and the added positives differ from the band run: every other sample is the same
        band = zarr.open_group(tmp_path / "band" / "labels.zarr" / ep / "ndcf", mode="r")
        assert np.array_equal(band["query_points"][:], lab["query_points"][:])
        assert np.array_equal(band["surface_points"][:], pts[:2000])
    from contactkit.errors import ContactkitError

    with pytest.raises(ContactkitError, match="contact must be band or drake, got 'sdf'"):
        jobs.run("ndcf", [f"raw={raw}", f"out={tmp_path / 'bad'}", "workers=0", "ndcf_label.params.contact=sdf"])


def test_sdf_signs_agree_with_tet_inside_test(press_job):
    from contactkit.geometry.sdf import points_in_tets
    from contactkit.geometry.transforms import pose_inverse, transform_points

    _, out, _, _ = press_job
    for ep in ("press_00000", "press_00001", "press_00002"):
        lab = zarr.open_group(out / "labels.zarr" / ep / "ndcf", mode="r")
        g = zarr.open_group(out / "episodes.zarr" / ep, mode="r")
        q, s = lab["query_points"][:], lab["query_sdf"][:]
        v_E = transform_points(pose_inverse(g["ee_pose/data"][0]), g["fem_deformed/vertices"][0])
        inside = points_in_tets(q, v_E, g["fem_deformed/tets"][:])
        clear = np.abs(s) > 2e-5  # the surface itself is float-noise territory
        assert inside[clear].sum() > 100 and (~inside[clear]).sum() > 100
        assert np.mean(inside[clear] == (s[clear] < 0)) > 0.999, ep


def test_ndcf_shards_rotation_copies_and_trials(press_job):
    from contactkit.datasets.loader import ShardDataset

    _, out, _, _ = press_job
    ds = out / "datasets" / "ndcf"
    manifest = json.loads((ds / "manifest.json").read_text())
    trials = [t for rows in manifest["ndcf"]["trials"].values() for t in rows]
    assert sum(v["samples"] for v in manifest["splits"].values()) == len(trials) == 12 - 4 * len(manifest["ndcf"]["pruned"])
    split = next(s for s, rows in manifest["ndcf"]["trials"].items() if rows)
    samples = {s["__key__"]: s for s in ShardDataset(ds, split)}
    first = manifest["ndcf"]["trials"][split][0]["episode"]
    s0, s1 = samples[f"{first}__000000"], samples[f"{first}__000001"]
    # Copy 1 is copy 0 seen from E rotated by 90° about z: x' = y, y' = -x.
    np.testing.assert_allclose(s1["surface_points"][:, 0], s0["surface_points"][:, 1], atol=1e-6)
    np.testing.assert_allclose(s1["surface_points"][:, 1], -s0["surface_points"][:, 0], atol=1e-6)
    np.testing.assert_allclose(s1["wrench"][2], s0["wrench"][2], atol=1e-6)
    np.testing.assert_array_equal(s1["query_sdf"], s0["query_sdf"])
    assert set(np.unique(s0["partial_camera"])) <= set(range(8)) and len(np.unique(s0["partial_camera"])) >= 6


def test_ndcf_mirrored_copies_are_the_same_press_reflected(press_job):
    # samples.mirror=true: copy 4+k is copy k reflected in E's y-z plane. Its SDF labels still agree with its
    # own (reversed-triangle) mesh, its world points are the press's own, and its torque about the contact
    # centroid keeps its size (a torque is an axial vector: with the polar sign rule it would not).
    from contactkit.pipeline.samples.ndcf import build_samples
    from contactkit.geometry.sdf import MeshSDF
    from contactkit.geometry.transforms import transform_points

    _, out, _, _ = press_job
    ep = "press_00001"  # curves: an asymmetric patch
    group = zarr.open_group(out / "episodes.zarr" / ep, mode="r")
    labels = zarr.open_group(out / "labels.zarr" / ep, mode="r")
    copies = list(build_samples(group, labels, {"rotations": 4, "mirror": True}))
    assert [int(c["rotation"]) for c in copies] == list(range(8))
    assert [bool(c["mirrored"]) for c in copies] == [False] * 4 + [True] * 4
    assert len(list(build_samples(group, labels, {"rotations": 2}))) == 2
    s0, m0 = copies[0], copies[4]
    np.testing.assert_allclose(m0["surface_points"][:, 0], -s0["surface_points"][:, 0], atol=1e-7)
    np.testing.assert_allclose(m0["surface_points"][:, 1:], s0["surface_points"][:, 1:], atol=1e-7)
    p_W = transform_points(s0["X_WE"], s0["surface_points"].astype(np.float64))
    for c in copies[1:]:
        np.testing.assert_allclose(transform_points(c["X_WE"], c["surface_points"].astype(np.float64)), p_W, atol=1e-6)
    for c in (copies[5], copies[7]):
        sdf = MeshSDF(c["mesh_vertices"].astype(np.float64), c["mesh_triangles"])
        q, s = c["query_points"][:2000].astype(np.float64), c["query_sdf"][:2000]
        clear = np.abs(s) > 2e-4
        assert np.mean(np.sign(sdf.signed_distance(q[clear])) == np.sign(s[clear])) > 0.99

    def torque_about_patch(c):
        centroid = c["surface_points"][c["surface_contact"]].astype(np.float64).mean(axis=0)
        f, tau = c["wrench"][:3].astype(np.float64), c["wrench"][3:].astype(np.float64)
        return tau - np.cross(centroid, f)

    ref = np.linalg.norm(torque_about_patch(s0))
    lever = np.cross(s0["surface_points"][s0["surface_contact"]].mean(axis=0), s0["wrench"][:3])
    assert abs(np.linalg.norm(s0["wrench"][3:] + lever) - ref) > 0.1 * ref  # the wrong sign rule would show
    for c in copies:
        assert np.linalg.norm(torque_about_patch(c)) == pytest.approx(ref, rel=1e-3, abs=1e-7)
    with pytest.raises(Exception, match="mirror must be true or false"):
        list(build_samples(group, labels, {"rotations": 4, "mirror": "yes"}))


def test_ndcf_job_with_mirror_lists_twice_the_trials(press_job, tmp_path):
    # `contactkit pipeline run ndcf … samples.mirror=true`: the option reaches the kind through the job config.
    from contactkit.datasets.loader import ShardDataset

    raw, out, _, _ = press_job
    res = jobs.run("ndcf", [f"raw={raw}", f"out={tmp_path / 'out'}", "workers=0", "samples.rotations=2",
                            "samples.mirror=true", "ndcf_label.params.n_query=2000",
                            "ndcf_label.params.n_surface=2000", "ndcf_label.params.n_nominal=1000"])
    assert not res.errors
    ds = tmp_path / "out" / "datasets" / "ndcf"
    manifest = json.loads((ds / "manifest.json").read_text())
    reference = json.loads((out / "datasets" / "ndcf" / "manifest.json").read_text())
    trials = [t for rows in manifest["ndcf"]["trials"].values() for t in rows]
    presses = {t["episode"] for rows in reference["ndcf"]["trials"].values() for t in rows}
    assert len(trials) == 4 * len(presses) and {t["rotation"] for t in trials} == {0, 1, 2, 3}
    split = next(s for s, rows in manifest["ndcf"]["trials"].items() if rows)
    flags = {int(s["rotation"]): bool(s["mirrored"]) for s in ShardDataset(ds, split, fields=["rotation", "mirrored"])}
    assert flags == {0: False, 1: False, 2: True, 3: True}


def test_press_cli_and_parser(tmp_path, capsys):
    from contactkit.cli import build_parser, main

    assert main(["sim", "press", "--out", str(tmp_path / "raw"), "--episodes", "1", "--terrain", "box",
                 "--workers", "0"]) == 0
    assert capsys.readouterr().out.startswith(f"wrote 1 presses to {tmp_path / 'raw'}; 0 quarantined")
    assert (tmp_path / "raw" / "press_00000" / "fem" / "wrench.json").is_file()
    args = build_parser().parse_args(["sim", "press", "--out", "X", "--episodes", "7", "--terrain", "ridges",
                                      "--seed", "3"])
    assert (args.episodes, args.terrain, args.seed) == (7, "ridges", 3) and callable(args.fn)
