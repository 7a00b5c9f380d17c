"""contactkit.catalog: one table each for stages, labelers, ingesters, kinds, sample builders and families.

Each declared module exists, lives in the part its table allows (docs/architecture.md), and registers the
names declared for it; docs/architecture.md lists the same rows.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from contactkit import catalog

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"

#: table -> the parts its modules may live in.
PARTS = {
    "STAGES": {"pipeline", "sim"},  # sim: generation stages live with the simulator
    "LABELERS": {"pipeline"},
    "INGESTERS": {"pipeline"},
    "KINDS": {"datasets"},
    "SAMPLE_BUILDERS": {"pipeline"},
    "TRAIN_FAMILIES": {"train"},
    "SERVE_FAMILIES": {"serve"},
}


def _tables():
    return {name: getattr(catalog, name) for name in PARTS}


def _module_file(module: str) -> Path | None:
    base = SRC / Path(*module.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def test_every_declared_module_exists_in_the_part_its_table_allows():
    for tname, table in _tables().items():
        assert len(table), tname
        for name in table.declared():
            module = table.module_of(name)
            assert module and _module_file(module), f"{tname}[{name!r}]: no module {module!r} under src/"
            part = module.split(".")[1]
            assert part in PARTS[tname], f"{tname}[{name!r}] = {module}: a {part} module, allowed {PARTS[tname]}"
    for f in catalog.FAMILIES:
        assert f.model.split(".")[1] == "models" and _module_file(f.model), f
        assert f.kind in catalog.KINDS and f.kind in catalog.SAMPLE_BUILDERS, f
        assert (SRC / "contactkit" / "configs" / "model" / f"{f.config}.yaml").is_file(), f
    assert catalog.KINDS.declared() == catalog.SAMPLE_BUILDERS.declared()


def test_each_module_registers_the_names_declared_for_it():
    for tname, table in _tables().items():
        for name in table.declared():  # (other tests register entries of their own at run time)
            module = table.module_of(name)
            entry = table.get(name)  # imports the module; ContactkitError if it registers nothing
            if tname == "KINDS":
                assert entry.name == name
            elif tname == "STAGES":
                assert entry.name == name and entry.__module__ == module, (name, entry)
            elif tname in ("TRAIN_FAMILIES", "SERVE_FAMILIES"):
                assert entry.name == name, (tname, name, entry)
            else:
                assert entry.__module__ == module, (tname, name, entry.__module__)
    from contactkit.train.registry import get_family

    for f in catalog.FAMILIES:  # the kind is said once, in the catalog
        if f.train:  # an estimator (tacgraph) is served, not trained
            assert get_family(f.name).kind == f.kind
        else:
            assert f.serve and f.name not in catalog.TRAIN_FAMILIES, f


def test_a_family_registered_with_another_kind_than_its_declaration_is_refused():
    from contactkit.errors import ContactkitError
    from contactkit.train.registry import Family, get_family, register_family

    cd = get_family("contact_dynamics")
    with pytest.raises(ContactkitError, match=r"trains on kind 'contact_dynamics' \(contactkit.catalog\), not 'ndcf'"):
        register_family(Family(name=cd.name, version=cd.version, build=cd.build, evaluate=cd.evaluate,
                               load_model=cd.load_model, kind="ndcf"))
    with pytest.raises(ContactkitError, match=r"name its dataset kind"):
        register_family(Family(name="a_labs_own", version="1", build=cd.build, evaluate=cd.evaluate,
                               load_model=cd.load_model))
    assert get_family("contact_dynamics") is cd and "a_labs_own" not in catalog.TRAIN_FAMILIES


def _doc_rows(section: str) -> list[list[str]]:
    doc = (ROOT / "docs" / "architecture.md").read_text()
    body = doc.split(f"### {section}", 1)[1].split("\n#", 1)[0]
    rows = [[c.strip().strip("`") for c in ln.strip().strip("|").split("|")] for ln in body.splitlines()
            if ln.startswith("| `")]
    return rows


def test_the_architecture_page_lists_the_catalog():
    def rows(table):
        return {n: table.module_of(n) for n in table.declared()}

    assert {r[0]: r[1] for r in _doc_rows("Stages")} == rows(catalog.STAGES)
    assert {r[0]: r[1] for r in _doc_rows("Labelers")} == rows(catalog.LABELERS)
    assert {r[0]: r[1] for r in _doc_rows("Ingesters")} == rows(catalog.INGESTERS)
    assert {r[0]: (r[1], r[2]) for r in _doc_rows("Dataset kinds")} == {
        n: (catalog.KINDS.module_of(n), catalog.SAMPLE_BUILDERS.module_of(n)) for n in catalog.KINDS.declared()}
    want = {f.name: [f.kind, f.model, f.train or "—", f.serve or "—", f"model={f.config}"] for f in catalog.FAMILIES}
    assert {r[0]: r[1:] for r in _doc_rows("Model families")} == want


def test_importing_the_catalog_imports_nothing_it_names():
    import subprocess
    import sys

    code = ("import sys; import contactkit.catalog as c; "
            "print(sorted(m for m in sys.modules if m.startswith('contactkit')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert re.findall(r"'([\w.]+)'", out) == ["contactkit", "contactkit.catalog", "contactkit.errors",
                                             "contactkit.registry"]
