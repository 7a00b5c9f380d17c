"""``contactkit datasets info DIR``: kind, split counts, stats summary, manifest hash, provenance; --json."""

from __future__ import annotations

import hashlib
import json

from contactkit.cli import main as cli_main

PROV = {"inputs": {"raw/a.mcap": "0" * 64, "raw/b.mcap": "1" * 64},
        "config": {"job": "ingest", "stages": ["ingest", "samples", "pack"]}, "upstream": "samples"}


def test_info_prints_kind_splits_hash_and_job(make_dataset, capsys):
    ds = make_dataset(n_episodes=12, steps=7, provenance=PROV)
    assert cli_main(["datasets", "info", str(ds)]) == 0
    text = capsys.readouterr().out
    manifest = json.loads((ds / "manifest.json").read_text())
    lines = text.splitlines()
    assert "kind      toy v1" in lines
    assert hashlib.sha256((ds / "manifest.json").read_bytes()).hexdigest() in text
    assert any(line.startswith("made by") and "job ingest" in line and "2 input file(s)" in line for line in lines)
    for name, split in manifest["splits"].items():
        row = next(line.split() for line in lines if line.split()[:1] == [name])
        assert row[1] == str(split["samples"]) and row[3] == str(split["episodes"])
    assert sum(s["samples"] for s in manifest["splits"].values()) == 12 * 7
    # numeric fields carry their train-split stats; the step field's mean over 0..6 is 3
    step_row = next(line for line in lines if line.split()[:1] == ["step"])
    assert "mean 3 " in step_row and "[0, 6]" in step_row


def test_info_json_keys_match_the_manifest(make_dataset, capsys):
    ds = make_dataset(n_episodes=6, steps=4, provenance=PROV)
    assert cli_main(["datasets", "info", str(ds), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    manifest = json.loads((ds / "manifest.json").read_text())
    stats = json.loads((ds / "stats.json").read_text())
    assert {"kind", "kind_version", "manifest_sha256", "splits", "split", "fields", "provenance"} <= set(info)
    assert info["kind"] == "toy"
    assert info["manifest_sha256"] == hashlib.sha256((ds / "manifest.json").read_bytes()).hexdigest()
    assert info["splits"] == {n: {"samples": s["samples"], "episodes": s["episodes"], "shards": len(s["shards"])}
                              for n, s in manifest["splits"].items()}
    x = stats["fields"]["x"]
    assert info["fields"]["x"]["shape"] == [3]
    assert info["fields"]["x"]["mean"] == [min(x["mean"]), max(x["mean"])]
    assert info["provenance"]["job"] == "ingest" and info["provenance"]["inputs"] == 2


def test_a_directory_that_is_not_a_dataset_is_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    assert cli_main(["datasets", "info", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("contactkit: error:") and "not a dataset directory" in err
