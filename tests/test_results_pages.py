"""docs/results pages are their template plus their figures; the hand-written reading survives a rewrite."""

from __future__ import annotations

import json
import pytest

from contactkit.results import pages
from contactkit.results.pages import HAND_END, HAND_START, PageError

# README.md (how pages are written) and PROTOCOL.md (what they may claim) are about the pages, not pages.
PAGES = sorted(p.stem for p in pages.DOCS.glob("*.md") if p.stem not in ("README", "PROTOCOL"))


def test_every_page_has_a_template_and_figures():
    assert PAGES, "no pages under docs/results"
    for name in PAGES:
        assert pages.template_path(name).is_file(), name
        assert pages.figures_path(name).is_file(), name


@pytest.mark.parametrize("name", PAGES)
def test_rendering_the_template_with_its_figures_is_the_committed_page(name):
    assert pages.read_page(name) == (pages.DOCS / f"{name}.md").read_text()


TEMPLATE = f"# Title\n\nWritten at `${{rev}}`; costs $$5.\n\n${{table}}\nReading:\n{HAND_START}\n{HAND_END}\n\n## Reproduce\n${{cmd}}"


def _text(rev, table, reading, cmd="python scripts/x.py\n"):
    return (f"# Title\n\nWritten at `{rev}`; costs $5.\n\n{table}\nReading:\n{HAND_START}\n{reading}{HAND_END}\n\n"
            f"## Reproduce\n{cmd}")


def test_figures_read_back_out_of_a_text_render_it_again():
    text = _text("abc123", "| a | 1 |\n", "- generated\n")
    figs = pages.figures_of(TEMPLATE, text)
    assert figs == {"rev": "abc123", "table": "| a | 1 |\n", "cmd": "python scripts/x.py\n"}
    assert pages.render(TEMPLATE, figs, ["- generated\n"]) == text
    with pytest.raises(PageError, match="does not follow its template"):
        pages.figures_of(TEMPLATE, text.replace("## Reproduce", "## Reproduced"))
    with pytest.raises(PageError, match="needs the figure 'cmd'"):
        pages.render(TEMPLATE, {"rev": "x", "table": ""})


def test_regenerating_keeps_the_hand_written_section_byte_for_byte(tmp_path):
    tmpl = tmp_path / "t.md"
    tmpl.write_text(TEMPLATE)
    first = pages.write_page("p", _text("rev1", "| a | 1 |\n", "- generated once\n"), tmp_path, tmpl)
    assert pages.hand_sections(first.read_text()) == ["- generated once\n"]
    edited = "- written by hand: trailing spaces   \n\n  and an indented line\n"
    first.write_text(first.read_text().replace("- generated once\n", edited))
    pages.write_page("p", _text("rev2", "| a | 2 |\n| b | 3 |\n", "- generated again\n"), tmp_path, tmpl)
    page = (tmp_path / "p.md").read_text()
    assert pages.hand_sections(page) == [edited]
    assert "`rev2`" in page and "| b | 3 |" in page and "generated again" not in page
    figs = json.loads((tmp_path / "figures" / "p.json").read_text())["page"]
    assert figs["rev"] == "rev2" and figs["table"] == "| a | 2 |\n| b | 3 |\n"


@pytest.mark.parametrize("broken, message", [
    (f"a\n{HAND_START}\nkept\n", r"p.md:2: the hand-written section opened here has no"),
    (f"a\nkept\n{HAND_END}\n", r"p.md:3: .* closes no hand-written section"),
    (f"{HAND_START}\n{HAND_START}\nx\n{HAND_END}\n", r"p.md:2: a hand-written section opens inside the one opened at line 1"),
    ("<!-- hand-written -->\nx\n", r"p.md:1: unknown marker"),
])
def test_a_malformed_marked_section_is_a_one_line_error_and_the_page_is_left_alone(tmp_path, broken, message):
    tmpl = tmp_path / "t.md"
    tmpl.write_text(TEMPLATE)
    (tmp_path / "p.md").write_text(broken)
    with pytest.raises(PageError, match=message) as info:
        pages.write_page("p", _text("rev2", "", "- new\n"), tmp_path, tmpl)
    assert "\n" not in str(info.value)
    assert (tmp_path / "p.md").read_text() == broken
    assert not (tmp_path / "figures").exists()


def test_a_page_with_another_number_of_sections_than_its_template_is_an_error(tmp_path):
    tmpl = tmp_path / "t.md"
    tmpl.write_text(TEMPLATE)
    (tmp_path / "p.md").write_text(f"{HAND_START}\na\n{HAND_END}\n{HAND_START}\nb\n{HAND_END}\n")
    with pytest.raises(PageError, match="the template has 1 hand-written section.*the page 2"):
        pages.write_page("p", _text("r", "", "- new\n"), tmp_path, tmpl)


def test_the_committed_pages_hand_written_sections_are_not_in_the_templates():
    for name in PAGES:
        figures = json.loads(pages.figures_path(name).read_text())["page"]
        bare = pages.render(pages.template_path(name).read_text(), figures)
        assert all(s == "" for s in pages.hand_sections(bare)), name
        assert pages.hand_sections((pages.DOCS / f"{name}.md").read_text()), f"{name} has no hand-written section"
