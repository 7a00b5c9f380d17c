"""``contactkit estimate tacgraph`` on a recorded poke episode of the small lab, with the three tiny tactile
models as exported directories and as registry references (docs/cli.md, docs/tacgraph.md)."""

from __future__ import annotations

import json
import math
import tarfile

import pytest

from contactkit.cli import main as cli

pytest.importorskip("gtsam")


def _poke_episode(tactile_data) -> str:
    """The episode id of the tacgraph dataset's first sample."""
    from contactkit.datasets.shards import read_manifest

    d = tactile_data / "datasets" / "tacgraph"
    for split, info in read_manifest(d)["splits"].items():
        for shard in info["shards"]:
            with tarfile.open(d / "shards" / split / shard["name"]) as tar:
                for member in tar:
                    return member.name.split(".")[0].rsplit("__", 1)[0]
    raise AssertionError("no tacgraph sample")


def test_estimate_tacgraph_prints_a_line_per_step_and_writes_the_json(tactile_data, exported, tmp_path, capsys):
    eid = _poke_episode(tactile_data)
    sample = tactile_data / "datasets" / "tacgraph" / eid
    models = [str(exported[f]) for f in ("tactile_depth", "tactile_displacement", "tactile_wrench")]
    out = tmp_path / "est.json"
    rc = cli(["estimate", "tacgraph", str(sample), "--models", *models, "--particles", "4", "--out", str(out),
              "--sdf-dir", str(tmp_path / "sdf")])
    text = capsys.readouterr().out
    assert rc == 0, text
    doc = json.loads(out.read_text())
    assert doc["episode"] == eid and doc["particles"] == 4 and len(doc["weights"]) == 4
    assert doc["steps"] and len([ln for ln in text.splitlines() if ln.startswith("step ")]) == len(doc["steps"])
    assert math.isfinite(doc["rest_translation_error_mm"]) and abs(sum(doc["weights"]) - 1) < 1e-9
    assert len(list((tmp_path / "sdf").glob("*.npz"))) == 2  # saved, and reused below

    # the same with the models pulled from a registry, tactile-only
    for f, m in zip(("depth", "disp", "wrench"), models):
        assert cli(["registry", "push", m, f"tg-{f}", "--registry", str(tmp_path / "store")]) == 0
    refs = [f"tg-{f}:1" for f in ("depth", "disp", "wrench")]
    out2 = tmp_path / "est2.json"
    assert cli(["estimate", "tacgraph", str(sample), "--models", *refs, "--particles", "4", "--tactile-only",
                "--out", str(out2), "--sdf-dir", str(tmp_path / "sdf"), "--registry", str(tmp_path / "store"),
                "--cache", str(tmp_path / "cache")]) == 0
    doc2 = json.loads(out2.read_text())
    assert doc2["tactile_only"] and doc2["visual_points"] == 0 and len(doc2["steps"]) == len(doc["steps"])
    capsys.readouterr()

    # the models in the wrong order: one line naming the family
    assert cli(["estimate", "tacgraph", str(sample), "--models", models[1], models[0], models[2]]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "tactile_displacement model" in err


def test_the_visual_cloud_lands_on_the_object_at_its_rest_pose(tactile_data, exported):
    """P^V goes into P with the gripper pose of its own frame (after the lift), not the grasp's first frame:
    there it lies on the object's surface at the label's rest pose."""
    import numpy as np
    from scipy.spatial import cKDTree

    from contactkit.datasets.loader import ShardDataset
    from contactkit.geometry.sdf import sample_surface
    from contactkit.models.tacgraph_episode import episode_inputs
    from contactkit.serve import load

    runners = [load(exported[f]) for f in ("tactile_depth", "tactile_displacement", "tactile_wrench")]
    checked = 0
    for split in ("train", "val", "test_unseen"):
        for s in ShardDataset(tactile_data / "datasets" / "tacgraph", split, shuffle=False):
            if not len(s["visual_points"]):
                continue
            inp = episode_inputs(s, s["__key__"], *runners)
            surface, _ = sample_surface(np.asarray(s["object_vertices"], float), np.asarray(s["object_faces"], int),
                                        4000, 0)
            R_inv = np.linalg.inv(s["o_r"])
            in_O = inp.visual @ R_inv[:3, :3].T + R_inv[:3, 3]
            assert np.median(cKDTree(surface).query(in_O)[0]) < 0.003, s["__key__"]
            checked += 1
    assert checked
