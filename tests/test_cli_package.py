"""The command line is one package built from one verb table: docs/cli.md lists that table, and building the
parser (``--help``) loads no heavy library; ``registry pull`` loads no simulation module and no torch.

The import checks run ``contactkit.cli:main`` in a fresh interpreter and look at its ``sys.modules``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from contactkit.cli import GROUPS, VERBS, build_parser

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "lightning", "pytorch_lightning", "hydra", "omegaconf", "numpy", "zarr", "pydrake", "open3d",
         "ray")


def modules_after(argv: list[str]) -> tuple[int, list[str], str]:
    """(exit code, sorted sys.modules, stderr) of ``main(argv)`` run in a fresh interpreter."""
    code = ("import json, sys\nfrom contactkit.cli import main\n"
            "try:\n    rc = main(json.loads(sys.argv[1]))\nexcept SystemExit as exc:\n    rc = exc.code or 0\n"
            "print(json.dumps([rc, sorted(sys.modules)]))\n")
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(argv)], capture_output=True, text=True,
                          timeout=120, env=env(), cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rc, modules = json.loads(proc.stdout.strip().splitlines()[-1])
    return rc, modules, proc.stderr


def heavy(modules: list[str]) -> list[str]:
    return [m for m in modules if m.split(".")[0] in HEAVY]


def test_help_and_every_group_help_load_nothing_heavy():
    for argv in [["--help"], *([g.name, "--help"] for g in GROUPS)]:
        rc, modules, _ = modules_after(argv)
        assert rc == 0 and heavy(modules) == [], (argv, heavy(modules))
        assert not [m for m in modules if m.startswith(("contactkit.sim", "contactkit.train", "contactkit.models",
                                                        "contactkit.pipeline", "contactkit.datasets"))], argv


def test_registry_pull_loads_no_sim_module_and_no_torch(tmp_path):
    from contactkit.serve.export import export_model
    from contactkit.serve.registry import Registry
    from tests.serve.serve_fixtures import make_checkpoint

    model = export_model(make_checkpoint(tmp_path / "checkpoint.pt"), tmp_path / "model")
    reg = Registry(tmp_path / "store", cache_dir=tmp_path / "cache")
    reg.push(model, "m")
    reg.alias("m", 1, "production")
    rc, modules, err = modules_after(["registry", "pull", "m@production", "--registry", str(tmp_path / "store"),
                                      "--cache", str(tmp_path / "cache2"), "--to", str(tmp_path / "robot")])
    assert rc == 0, err
    assert (tmp_path / "robot" / "config.json").is_file()
    assert "contactkit.serve.registry" in modules
    assert [m for m in modules if m == "torch" or m.startswith(("torch.", "contactkit.sim"))] == []


#: The positionals and required options of the verbs that have some, to parse each verb once.
REQUIRED = {
    ("pipeline", "status"): ["OUT"], ("sim", "synth-raw"): ["--out", "R"], ("sim", "spatula"): ["--out", "R"],
    ("sim", "press"): ["--out", "R"], ("sim", "push"): ["--out", "R"], ("sim", "gelsight"): ["--out", "R"],
    ("sim", "tactile"): ["--out", "R"],
    ("datasets", "export-lerobot"): ["S", "O"], ("datasets", "viz"): ["D", "--episode", "e", "--out", "x.png"],
    ("datasets", "info"): ["D"], ("datasets", "view"): ["D", "--episode", "e"],
    ("serve", "export"): ["C", "O"], ("registry", "push"): ["D", "m"], ("registry", "show"): ["m"],
    ("registry", "alias"): ["m", "1", "production"], ("registry", "pull"): ["m@production"],
    ("estimate", "tacgraph"): ["S", "--models", "a", "b", "c"],
}


def env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]))


def test_the_verb_table_is_whole():
    names = [(v.group, v.name) for v in VERBS]
    assert len(names) == len(set(names))
    assert {g.name for g in GROUPS} == {v.group for v in VERBS}
    for v in VERBS:
        assert v.module.startswith("contactkit.cli.") and v.summary, v
        assert v.fn.__name__ == f"{v.group}_{v.name.replace('-', '_')}", v  # the function a row names
    for v in VERBS:  # the parser is built from the table: each row parses to its function
        args = build_parser().parse_args([v.group, v.name, *REQUIRED.get((v.group, v.name), [])])
        assert args.fn is v.fn, v


def test_the_press_terrains_are_the_sims():
    from contactkit.cli.sim import PRESS_TERRAINS
    from contactkit.sim.fem_mesh import TERRAINS

    assert PRESS_TERRAINS == (*TERRAINS, "all")


def test_the_push_shapes_and_primitives_are_the_sims():
    from contactkit.cli.sim import PUSH_PRIMITIVES, PUSH_SHAPES
    from contactkit.sim.fem_push import PRIMITIVES, SHAPES

    assert PUSH_SHAPES == (*SHAPES, "all") and PUSH_PRIMITIVES == (*PRIMITIVES, "all")


def doc_rows() -> list[tuple[str, str, str, str]]:
    text = (ROOT / "docs" / "cli.md").read_text()
    table = text.split("<!-- verbs:start -->", 1)[1].split("<!-- verbs:end -->", 1)[0]
    rows = []
    for line in table.strip().splitlines()[2:]:
        cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        rows.append((cells[0], cells[1], cells[2], cells[3].strip("`")))
    return rows


def test_docs_cli_lists_every_verb_of_the_table():
    expected = [(v.group, v.name, v.summary, v.module) for v in VERBS]
    rows = doc_rows()
    missing = [f"| {g} | {n} | " + s.replace("|", "\\|") + f" | `{m}` |" for g, n, s, m in expected if
               (g, n, s, m) not in rows]
    assert not missing, "docs/cli.md lacks (or differs on) these rows:\n" + "\n".join(missing)
    assert rows == expected, "docs/cli.md has rows the verb table has not, or in another order"


@pytest.mark.parametrize("module", ["contactkit", "contactkit.cli"])
def test_python_m_runs_the_cli(module):
    from contactkit import __version__

    proc = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True, timeout=60,
                          env=env(), cwd=ROOT)
    assert proc.returncode == 0 and proc.stdout.strip() == __version__, proc.stderr


def test_a_reader_that_goes_away_stops_the_command_quietly(monkeypatch, capsys):
    """``contactkit train presets | head -1``: the pipe closes under the command; it stops with exit 141 (as a
    shell reports it) and no BrokenPipeError traceback."""
    from contactkit.cli import main

    class ClosedPipe:
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(sys, "stdout", ClosedPipe())
    assert main(["train", "presets"]) == 141
    assert "Traceback" not in capsys.readouterr().err
