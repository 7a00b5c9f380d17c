"""One way to make a pluggable table: a name → entry :class:`Table` with ``register``, ``get`` and ``names``.

Every table contactkit ships is declared once, in :mod:`contactkit.catalog`, with the module behind each
name; the module registers its entry with the table's decorator when it is imported::

    # contactkit/catalog.py
    STAGES = Table("pipeline stage", "name", {"pack": "contactkit.pipeline.stages", ...})

    # contactkit/pipeline/stages.py
    @STAGES.register("pack")
    class PackStage(Stage): ...

    STAGES.get("pack")     # imports contactkit.pipeline.stages on first use
    STAGES.get("pck")      # ContactkitError: no pipeline stage for name 'pck'; known: ingest, label, pack, …

A table lists its names without importing what sits behind them, so naming a stage does not import every
stage's dependencies. A table may also hold entries registered at run time (a lab's own labeler, a test's
stage), with no module behind them. This is the ground floor: it imports nothing of contactkit's but its
errors.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from typing import Generic, TypeVar

from contactkit.errors import ContactkitError

T = TypeVar("T")


class _Lazy(str):
    """A module path standing in for an entry until the module is imported."""


class Table(Generic[T]):
    """Named entries of one kind (``what``), looked up by a key of one kind (``key``).

    Args:
        what: what an entry is, for errors ("pipeline stage").
        key: what the name is, for errors ("name", "dataset kind").
        modules: ``{name: "module.path"}``: the module that registers each entry on import.
    """

    def __init__(self, what: str, key: str = "name", modules: Mapping[str, str] | None = None):
        self.what, self.key = what, key
        self._entries: dict[str, T | _Lazy] = {}
        self._modules: dict[str, str] = {}
        for name, module in (modules or {}).items():
            self.register_lazy(name, module)

    def register(self, name: str, entry: T | None = None):
        """Add ``entry`` under ``name``; without ``entry``, a decorator that adds what it decorates."""
        if entry is not None:
            self._entries[str(name)] = entry
            return entry

        def add(obj: T) -> T:
            self._entries[str(name)] = obj
            return obj

        return add

    def register_lazy(self, name: str, module: str) -> None:
        """Name ``module`` as the one that registers ``name`` when imported (on the first :meth:`get`)."""
        if not isinstance(module, str) or not module or ":" in module or not all(
                part.isidentifier() for part in module.split(".")):
            raise ValueError(f"{module!r}: expected a module path such as 'contactkit.pipeline.stages'")
        self._entries[str(name)] = _Lazy(module)
        self._modules[str(name)] = module

    def module_of(self, name: str) -> str | None:
        """The module declared for ``name`` (None: registered at run time, or unknown); imports nothing."""
        return self._modules.get(str(name))

    def get(self, name: str) -> T:
        """The entry of ``name``; a ContactkitError naming the known ones when there is none."""
        try:
            entry = self._entries[str(name)]
        except KeyError:
            raise ContactkitError(f"no {self.what} for {self.key} {name!r}; known: "
                                  f"{', '.join(self.names()) or 'none'}") from None
        if isinstance(entry, _Lazy):
            importlib.import_module(entry)
            entry = self._entries[str(name)]
            if isinstance(entry, _Lazy):
                raise ContactkitError(f"{entry} is declared for {self.what} {name!r} but registers none")
        return entry

    def loaded(self, name: str) -> T | None:
        """The entry of ``name`` if it is registered and already imported; None otherwise (imports nothing).

        For a ``register`` that checks what it would replace: a lazy entry's module registering its own
        entry on import finds nothing there yet."""
        entry = self._entries.get(str(name))
        return None if entry is None or isinstance(entry, _Lazy) else entry

    def names(self) -> list[str]:
        """Every name, declared or registered at run time, sorted."""
        return sorted(self._entries)

    def declared(self) -> list[str]:
        """The names declared with a module (what ships), sorted; imports nothing."""
        return sorted(self._modules)

    def __contains__(self, name: object) -> bool:
        return str(name) in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._entries)
