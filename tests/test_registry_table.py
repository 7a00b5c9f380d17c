"""contactkit.registry.Table: the one name -> entry table (register, get, names, modules behind names)."""

from __future__ import annotations

import sys

import pytest

from contactkit.errors import ContactkitError
from contactkit.registry import Table


def test_register_get_names_and_the_error_naming_the_known_entries():
    t: Table[int] = Table("picture", "dataset kind")
    add = t.register

    @add("b")
    def two():
        return 2

    t.register("a", 1)
    assert t.names() == ["a", "b"] and "a" in t and len(t) == 2 and t.get("b") is two
    with pytest.raises(ContactkitError, match=r"no picture for dataset kind 'c'; known: a, b"):
        t.get("c")


def test_a_declared_module_is_imported_on_first_get_and_registers_its_entry(tmp_path, monkeypatch):
    (tmp_path / "ck_plugin_demo.py").write_text(
        "from ck_plugin_table import T\n@T.register('demo')\ndef demo():\n    return 42\n")
    (tmp_path / "ck_plugin_silent.py").write_text("X = 1\n")
    t: Table = Table("plug-in", "name", {"demo": "ck_plugin_demo", "silent": "ck_plugin_silent"})
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(sys.modules, "ck_plugin_table", type(sys)("ck_plugin_table"))
    sys.modules["ck_plugin_table"].T = t
    assert t.names() == ["demo", "silent"] and "ck_plugin_demo" not in sys.modules
    assert t.module_of("demo") == "ck_plugin_demo" and t.loaded("demo") is None
    assert t.get("demo")() == 42 and t.loaded("demo") is t.get("demo")
    with pytest.raises(ContactkitError, match=r"ck_plugin_silent is declared for plug-in 'silent' but registers none"):
        t.get("silent")
    t.register("runtime", 7)  # a lab's own entry: listed, not declared
    assert t.names() == ["demo", "runtime", "silent"] and t.declared() == ["demo", "silent"]
    assert t.module_of("runtime") is None
    with pytest.raises(ValueError):
        t.register_lazy("x", "module:attr")


def test_the_dataset_pictures_and_viewers_cover_every_builtin_kind():
    from contactkit.catalog import KINDS
    from contactkit.datasets.view import VIEWERS
    from contactkit.datasets.viz import RENDERERS

    assert RENDERERS.names() == KINDS.declared() and VIEWERS.names() == KINDS.declared()
