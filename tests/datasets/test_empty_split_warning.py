"""Packing with an empty val/test split warns once, naming the split and the override, and the
manifest stays the bytes ``pack_shards`` writes without the warning."""

from __future__ import annotations

import json
import logging

from contactkit.cli import main as cli_main
from contactkit.datasets.kinds import get_kind
from contactkit.datasets.shards import pack_shards
from helpers_raw import basic_episode


def _raw(root, n=3):
    # ep_000000..2 all hash to train with the default 80/10/10 split (seed 0)
    for i in range(n):
        basic_episode(root, f"ep_{i:06d}", n=12)
    return root


def _warnings(caplog):
    return [r.getMessage() for r in caplog.records
            if r.levelno == logging.WARNING and "empty" in r.getMessage()]


def test_empty_val_split_warns_and_leaves_the_manifest_alone(tmp_path, caplog):
    raw = _raw(tmp_path / "raw")
    out = tmp_path / "out"
    with caplog.at_level(logging.WARNING, logger="contactkit.pipeline"):
        assert cli_main(["pipeline", "run", "ingest", f"raw={raw}", f"out={out}", "workers=0"]) == 0
    ds = out / "datasets" / "ft_pose"
    manifest = json.loads((ds / "manifest.json").read_text())
    assert manifest["splits"]["val"]["samples"] == 0 and manifest["splits"]["train"]["episodes"] == 3
    warnings = _warnings(caplog)
    assert len(warnings) == 1
    assert "val" in warnings[0] and "samples.split.fractions=" in warnings[0] and "more episodes" in warnings[0]
    assert "\n" not in warnings[0]
    # the same staged episodes packed by pack_shards alone (no warning code) give the same manifest bytes
    staged = sorted((out / ".contactkit" / "staging" / "ft_pose").iterdir())
    assert len(staged) == 3
    again = tmp_path / "again"
    pack_shards(get_kind("ft_pose"), staged, again, split_cfg=manifest["split"], provenance=manifest["provenance"])
    assert (again / "manifest.json").read_bytes() == (ds / "manifest.json").read_bytes()
    assert (again / "stats.json").read_bytes() == (ds / "stats.json").read_bytes()


def test_a_split_left_empty_on_purpose_does_not_warn(tmp_path, caplog):
    raw = _raw(tmp_path / "raw", n=2)
    out = tmp_path / "out"
    with caplog.at_level(logging.WARNING, logger="contactkit.pipeline"):
        assert cli_main(["pipeline", "run", "ingest", f"raw={raw}", f"out={out}", "workers=0",
                         "samples.split.fractions={train: 1.0, val: 0.0, test: 0.0}"]) == 0
    manifest = json.loads((out / "datasets" / "ft_pose" / "manifest.json").read_text())
    assert manifest["splits"]["val"]["samples"] == 0
    assert _warnings(caplog) == []
