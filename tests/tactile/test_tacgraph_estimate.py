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
