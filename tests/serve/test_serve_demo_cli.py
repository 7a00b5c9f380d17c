"""The demo's end-to-end shipping step and the ``serve`` / ``registry`` CLI verbs."""

from __future__ import annotations

import argparse
import json

import numpy as np
from serve_fixtures import make_checkpoint

from contactkit.cli_serve import add_serve_parsers
from contactkit.serve import demo_roundtrip


def test_demo_roundtrip_on_an_untrained_checkpoint(tmp_path):
    res = demo_roundtrip(make_checkpoint(tmp_path / "run" / "checkpoint.pt"), tmp_path / "demo")
    assert (res["version"], res["served_version"], res["alias"]) == (1, 1, "production")
    assert len(res["action"]) == 6 and np.isfinite(res["action"]).all()
    assert res["predict_max_abs_diff"] < 1e-6
    manifest = json.loads((tmp_path / "demo" / "robot-model" / "MANIFEST.json").read_text())
    assert manifest["name"] == res["name"] and "onnx/encoder.onnx" in manifest["files"]


def run_cli(*argv) -> int:
    parser = argparse.ArgumentParser(prog="contactkit")
    add_serve_parsers(parser.add_subparsers(dest="group"))
    args = parser.parse_args([str(a) for a in argv])
    return args.fn(args)


def test_cli_export_push_alias_show_pull(tmp_path, checkpoint, capsys):
    store, cache = tmp_path / "store", tmp_path / "cache"
    common = ["--registry", store, "--cache", cache]
    assert run_cli("serve", "export", checkpoint, tmp_path / "exp") == 0
    assert "parity" in capsys.readouterr().out
    assert run_cli("registry", "push", tmp_path / "exp", "spatula", *common) == 0
    assert run_cli("registry", "push", tmp_path / "exp", "spatula", *common) == 0
    assert "pushed spatula:2" in capsys.readouterr().out
    assert run_cli("registry", "alias", "spatula", 2, "production", *common) == 0
    assert run_cli("registry", "list", "--json", *common) == 0
    out = capsys.readouterr().out
    assert json.loads(out[out.index("["):]) == [{"name": "spatula", "versions": [1, 2],
                                                 "aliases": {"production": 2}}]
    assert run_cli("registry", "show", "spatula@production", *common) == 0
    assert json.loads(capsys.readouterr().out)["version"] == 2
    assert run_cli("registry", "pull", "spatula@production", "--to", tmp_path / "robot", *common) == 0
    assert (tmp_path / "robot" / "MANIFEST.json").is_file()
