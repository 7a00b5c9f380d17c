"""Every verb of the README's command table answers --help through the real entry point, with defaults."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from contactkit.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_verbs() -> list[tuple[str, str]]:
    """(group, verb) of each row of the README's command table, the ``/ list / show`` forms included."""
    verbs = []
    text = README.read_text().replace("\\|", "/")  # an escaped pipe inside a cell
    for row in re.findall(r"^\| `contactkit ([^|]*?)`(?: / ([^|]*?))? \|", text, re.M):
        first, more = row
        group, verb = first.split()[:2]
        verbs.append((group, verb))
        verbs += [(group, v.strip("` ").split()[0]) for v in more.split("/") if v.strip("` ")]
    return sorted(set(verbs))


def test_the_readme_lists_the_verbs_of_every_group():
    groups = {g for g, _ in readme_verbs()}
    assert {"sim", "pipeline", "label", "train", "datasets", "serve", "registry"} <= groups
    assert {("registry", "alias"), ("train", "presets"), ("datasets", "export-lerobot")} <= set(readme_verbs())


@pytest.mark.parametrize("group, verb", readme_verbs())
def test_every_readme_verb_answers_help(group, verb, capsys):
    with pytest.raises(SystemExit) as exc:
        main([group, verb, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: contactkit") and f" {group} {verb}" in out.splitlines()[0]


def test_help_shows_the_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["sim", "spatula", "--help"])
    out = capsys.readouterr().out
    assert "(default: 8)" in out and "(default: 40)" in out


def test_bad_pipeline_settings_are_one_line_errors(tmp_path, capsys):
    for setting, said in [("workers=two", "workers='two'"), ("executor=nope", "Could not find 'executor/nope'"),
                          ("samples.nope=1", "Could not override 'samples.nope'")]:
        assert main(["pipeline", "run", "ingest", f"raw={tmp_path}", f"out={tmp_path / 'out'}", setting]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and said in err, err
