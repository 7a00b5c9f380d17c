"""The demo's end-to-end shipping step and the ``serve`` / ``registry`` CLI verbs."""

from __future__ import annotations

import json

import numpy as np
from serve_fixtures import make_checkpoint

from contactkit.cli import main
from contactkit.serve import demo_roundtrip


def test_demo_roundtrip_on_an_untrained_checkpoint(tmp_path):
    res = demo_roundtrip(make_checkpoint(tmp_path / "run" / "checkpoint.pt"), tmp_path / "demo")
    assert (res["version"], res["served_version"], res["alias"]) == (1, 1, "production")
    assert len(res["action"]) == 6 and np.isfinite(res["action"]).all()
    assert res["predict_max_abs_diff"] < 1e-6
    manifest = json.loads((tmp_path / "demo" / "robot-model" / "MANIFEST.json").read_text())
    assert manifest["name"] == res["name"] and "onnx/encoder.onnx" in manifest["files"]


def run_cli(*argv) -> int:
    """The real entry point, as a user runs it (a parser built here once hid a broken alias verb)."""
    return main([str(a) for a in argv])


def test_cli_export_push_alias_show_pull(tmp_path, checkpoint, capsys):
    store, cache = tmp_path / "store", tmp_path / "cache"
    common = ["--registry", store, "--cache", cache]
    assert run_cli("serve", "export", checkpoint, tmp_path / "exp") == 0
    assert "parity" in capsys.readouterr().out
    assert run_cli("registry", "push", tmp_path / "exp", "spatula", *common) == 0
    assert run_cli("registry", "push", tmp_path / "exp", "spatula", *common) == 0
    assert "pushed spatula:2" in capsys.readouterr().out
    assert run_cli("registry", "alias", "spatula", 2, "production", *common) == 0
    assert capsys.readouterr().out.strip() == "spatula@production -> 2"
    assert run_cli("registry", "list", "--json", *common) == 0
    out = capsys.readouterr().out
    assert json.loads(out[out.index("["):]) == [{"name": "spatula", "versions": [1, 2],
                                                 "aliases": {"production": 2}}]
    assert run_cli("registry", "show", "spatula@production", *common) == 0
    assert json.loads(capsys.readouterr().out)["version"] == 2
    assert run_cli("registry", "pull", "spatula@production", "--to", tmp_path / "robot", *common) == 0
    assert (tmp_path / "robot" / "MANIFEST.json").is_file()


def test_top_level_version_flag_still_prints_the_version(capsys):
    from contactkit import __version__

    assert run_cli("--version") == 0
    assert capsys.readouterr().out.strip() == __version__
