"""contactkit.registry.Table: the one name -> entry table (register, get, names, lazy entries)."""

from __future__ import annotations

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


def test_lazy_entries_are_imported_on_first_get():
    t: Table = Table("function")
    t.register_lazy("dumps", "json:dumps")
    import json

    assert t.names() == ["dumps"] and t.get("dumps") is json.dumps
    with pytest.raises(ValueError):
        t.register_lazy("x", "no-colon")


def test_the_dataset_pictures_and_viewers_cover_every_builtin_kind():
    from contactkit.datasets.view import VIEWERS
    from contactkit.datasets.viz import RENDERERS

    kinds = ["contact_dynamics", "ft_pose", "ndcf", "shear"]
    assert RENDERERS.names() == kinds and VIEWERS.names() == kinds


def test_loaded_imports_nothing_and_sees_only_imported_entries():
    t: Table = Table("function")
    t.register_lazy("dumps", "json:dumps")
    t.register("one", 1)
    assert t.loaded("dumps") is None and t.loaded("one") == 1 and t.loaded("none") is None
    import json

    t.get("dumps")
    assert t.loaded("dumps") is json.dumps
