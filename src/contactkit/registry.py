"""One way to make a pluggable table: a name → entry :class:`Table` with ``register``, ``get`` and ``names``.

A table is declared once where its entries are used, and each entry registers itself with a decorator::

    RENDERERS: Table[RenderFn] = Table("picture", "dataset kind")

    @RENDERERS.register("shear")
    def _shear(...): ...

    RENDERERS.get(kind)   # ContactkitError naming the known entries when ``kind`` has none

Entries may also be declared lazily, as ``"module.path:attribute"``, so that the table lists names without
importing what sits behind them (the entry is imported on first ``get``). This is the ground floor: it
imports nothing of contactkit's but its errors.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from typing import Generic, TypeVar

from contactkit.errors import ContactkitError

T = TypeVar("T")


class Table(Generic[T]):
    """Named entries of one kind (``what``), looked up by a key of one kind (``key``)."""

    def __init__(self, what: str, key: str = "name"):
        self.what, self.key = what, key
        self._entries: dict[str, T | str] = {}

    def register(self, name: str, entry: T | None = None):
        """Add ``entry`` under ``name``; without ``entry``, a decorator that adds what it decorates."""
        if entry is not None:
            self._entries[str(name)] = entry
            return entry

        def add(obj: T) -> T:
            self._entries[str(name)] = obj
            return obj

        return add

    def register_lazy(self, name: str, target: str) -> None:
        """Add ``"module.path:attribute"`` under ``name``, imported on first :meth:`get`."""
        if ":" not in target:
            raise ValueError(f"{target!r}: expected 'module.path:attribute'")
        self._entries[str(name)] = target

    def get(self, name: str) -> T:
        """The entry of ``name``; a ContactkitError naming the known ones when there is none."""
        try:
            entry = self._entries[str(name)]
        except KeyError:
            raise ContactkitError(f"no {self.what} for {self.key} {name!r}; known: "
                                  f"{', '.join(self.names()) or 'none'}") from None
        if isinstance(entry, str):
            module, _, attr = entry.partition(":")
            entry = getattr(importlib.import_module(module), attr)
            self._entries[str(name)] = entry
        return entry

    def loaded(self, name: str) -> T | None:
        """The entry of ``name`` if it is registered and already imported; None otherwise (imports nothing).

        For a ``register`` that checks what it would replace: a lazy entry's module registering its own
        entry on import finds nothing there yet."""
        entry = self._entries.get(str(name))
        return None if entry is None or isinstance(entry, str) else entry

    def names(self) -> list[str]:
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        return str(name) in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._entries)

