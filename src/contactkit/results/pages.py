"""Results pages: a template (``docs/results/templates/<page>.md``) plus the page's figures
(``docs/results/figures/<page>.json``) give the page; hand-written reading sits between
:data:`HAND_START` and :data:`HAND_END` and is kept, byte for byte, when the page is written again.

A template is ``string.Template`` text (``${name}`` is a figure, ``$$`` a dollar sign). Its marked
sections hold the reading a freshly written page starts with (usually nothing); a page that already
exists keeps its own. A script that writes a page builds the page's text (its marked sections holding
the reading it would write), :func:`figures_of` reads the figures back out of that text by the
template, and :func:`write_page` renders the template with them and the kept reading.
"""

from __future__ import annotations

import json
import re
import string
from pathlib import Path

from contactkit.errors import ContactkitError

HAND_START = "<!-- hand-written: kept when this page is regenerated -->"
HAND_END = "<!-- end hand-written -->"

#: docs/results of this checkout: the committed pages, their templates and figures.
DOCS = Path(__file__).resolve().parents[3] / "docs" / "results"


class PageError(ContactkitError):
    """A results page, its template or its figures do not fit together (one line: what and where)."""


def hand_sections(text: str, where: str = "page") -> list[str]:
    """The text of each marked section, in order (what lies between the marker lines)."""
    out: list[str] = []
    opened: int | None = None
    start = 0
    pos = 0
    for n, line in enumerate(text.splitlines(keepends=True), 1):
        mark = line.strip()
        if mark == HAND_START:
            if opened is not None:
                raise PageError(f"{where}:{n}: a hand-written section opens inside the one opened at line {opened}")
            opened, start = n, pos + len(line)
        elif mark == HAND_END:
            if opened is None:
                raise PageError(f"{where}:{n}: '{HAND_END}' closes no hand-written section")
            out.append(text[start:pos])
            opened = None
        elif "hand-written" in mark and mark.startswith("<!--"):
            raise PageError(f"{where}:{n}: unknown marker {mark!r} (the markers are {HAND_START!r} and {HAND_END!r})")
        pos += len(line)
    if opened is not None:
        raise PageError(f"{where}:{opened}: the hand-written section opened here has no '{HAND_END}'")
    return out


def _replace_sections(text: str, kept: list[str], where: str) -> str:
    """``text`` with its marked sections' contents replaced by ``kept`` (same count)."""
    have = hand_sections(text, where)
    if len(have) != len(kept):
        raise PageError(f"{where}: the template has {len(have)} hand-written section(s), the page {len(kept)}")
    out, rest = [], text
    for new in kept:
        head, _, rest = rest.partition(HAND_START)
        rest = rest.partition("\n")[2]
        old_end = rest.index(HAND_END)
        line_start = rest.rfind("\n", 0, old_end) + 1  # the end marker's line may be indented
        out += [head, HAND_START, "\n", new]
        rest = rest[line_start:]
    return "".join(out) + rest


def render(template: str, figures: dict[str, str], kept: list[str] | None = None, where: str = "template") -> str:
    """The page: ``template`` with its ``${name}`` figures filled in and, if ``kept`` is given, its marked
    sections holding ``kept`` (else the template's own)."""
    try:
        text = string.Template(template).substitute(figures)
    except KeyError as e:
        raise PageError(f"{where}: needs the figure {e.args[0]!r}, which the figures do not have") from None
    except ValueError as e:
        raise PageError(f"{where}: not a valid template ({e})") from None
    return text if kept is None else _replace_sections(text, kept, where)


def _pattern(template: str, where: str) -> re.Pattern:
    parts: list[str] = []
    seen: set[str] = set()
    pos = 0
    hand = re.compile(re.escape(HAND_START) + r"\n.*?" + re.escape(HAND_END), re.S)
    for m in re.finditer(string.Template.pattern.pattern + "|" + hand.pattern, template, re.X | re.S):
        parts.append(re.escape(template[pos:m.start()]))
        name = m.group("named") or m.group("braced")
        if m.group("escaped") is not None:
            parts.append(re.escape("$"))
        elif name:
            parts.append(f"(?P={name})" if name in seen else f"(?P<{name}>.*?)")
            seen.add(name)
        elif m.group("invalid") is not None:
            raise PageError(f"{where}: a '$' that is neither a figure nor '$$'")
        else:
            parts.append(re.escape(HAND_START + "\n") + ".*?" + re.escape(HAND_END))
        pos = m.end()
    parts.append(re.escape(template[pos:]))
    return re.compile("".join(parts), re.S)


def figures_of(template: str, text: str, where: str = "page") -> dict[str, str]:
    """The figures that make ``template`` render to ``text`` (outside its marked sections)."""
    m = _pattern(template, where).fullmatch(text)
    if m is None:
        raise PageError(f"{where}: the text does not follow its template (a heading or fixed line differs)")
    return m.groupdict()


def template_path(name: str, docs: Path = DOCS) -> Path:
    return docs / "templates" / f"{name}.md"


def template_for(page: Path, default: str, docs: Path = DOCS) -> Path:
    """The template of the page a script writes at ``page``: the page's own (``ndcf_heldout_rerun.md`` has one),
    else that of the script's default page ``default`` (a page written under another folder or name)."""
    own = template_path(Path(page).stem, docs)
    return own if own.is_file() else template_path(default, docs)


def figures_path(name: str, docs: Path = DOCS) -> Path:
    return docs / "figures" / f"{name}.json"


def read_page(name: str, docs: Path = DOCS) -> str:
    """Page ``name`` rendered from its committed template and figures, keeping the committed page's reading."""
    page = docs / f"{name}.md"
    kept = hand_sections(page.read_text(), str(page)) if page.is_file() else None
    figures = json.loads(figures_path(name, docs).read_text())["page"]
    return render(template_path(name, docs).read_text(), figures, kept, str(template_path(name, docs)))


def write_page(name: str, text: str, out: Path, template: Path | None = None) -> Path:
    """Write ``out/<name>.md`` and ``out/figures/<name>.json`` from ``text`` (what the script would write):
    its figures are read by the template (``template``, else the committed one of ``name``); a page already
    at ``out/<name>.md`` keeps its hand-written sections, a new one gets those of ``text``."""
    template = template or template_path(name)
    if not template.is_file():
        raise PageError(f"{template}: no template for the page {name!r}")
    tmpl = template.read_text()
    figures = figures_of(tmpl, text, f"{name} (written text)")
    page = out / f"{name}.md"
    kept = hand_sections(page.read_text(), str(page)) if page.is_file() else hand_sections(text, name)
    rendered = render(tmpl, figures, kept, str(template))
    fig_file = out / "figures" / f"{name}.json"
    fig_file.parent.mkdir(parents=True, exist_ok=True)
    fig_file.write_text(json.dumps({"page": figures}, indent=1, ensure_ascii=False) + "\n")
    page.write_text(rendered)
    return page
