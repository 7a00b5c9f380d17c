"""Config core: typed dataclass configs from mappings, file digests and atomic JSON writes.

Ground floor: this module imports only :mod:`contactkit.errors` and the standard library (numpy, yaml or
omegaconf, if ever needed, are imported inside the function that needs them), so every part of contactkit
may import it, serve included (the robot PC installs no other extras).

Typed configs
-------------
A config section is a frozen dataclass with defaults. Its classmethod (``from_mapping``, ``from_dict``,
... — each class keeps its public name) is one call to :func:`from_mapping`::

    @classmethod
    def from_mapping(cls, cfg):
        return from_mapping(cls, cfg, what="annotate config")

which does, in this order:

1. ``None`` (or an empty mapping) gives the defaults; a plain dict or an OmegaConf ``DictConfig`` is read
   with ``dict(cfg)``.
2. Keys that are not fields raise ``error(f"{what}: unknown keys [...] (known: [...])")`` — one line
   naming the config, the unknown keys and the known ones (``error`` defaults to ContactkitError; the
   model configs whose callers expect SchemaError pass it). ``ignore_unknown=True`` drops them instead,
   for sections that share their mapping with other settings (the dataset kinds' sample configs).
3. ``tuples=True``: every list value becomes a tuple (YAML and JSON have no tuples; the frozen
   dataclasses' tuple fields want them, and hashing needs them).
4. ``convert={key: fn}``: ``fn(value)`` replaces the value of each of those keys that is present (for
   element types or parsing, e.g. ``"13x18"`` -> ``(13, 18)``).
5. ``cls(**kwargs)``; ``__post_init__`` validates as before. Checks that need the built object (a
   ``validate()`` call, ranges across fields) stay in the class's classmethod, after this call.

:func:`mapping_kwargs` is steps 1-4 alone, and :func:`check_keys` step 2 alone, for configs that are
plain dicts rather than dataclasses.

Files
-----
:func:`sha256_file` / :func:`sha256_fileobj` hash in 1 MiB chunks (``hashlib.file_digest`` is Python 3.11+;
the robot PC may run 3.10). :func:`write_json_atomic` writes JSON to a unique temporary file beside the
target and renames it over the target: a reader sees the old file or the new one, never a part, and a
failure (an object JSON cannot encode, a full disk) leaves the old file as it was and no temporary behind.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import uuid
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from contactkit.errors import ContactkitError

__all__ = ["check_keys", "from_mapping", "mapping_kwargs", "sha256_file", "sha256_fileobj", "write_json_atomic"]

T = TypeVar("T")

#: Chunk size of the file digests.
CHUNK = 1 << 20


def check_keys(cfg: Mapping[str, Any], known: Iterable[str], *, what: str,
               error: type[Exception] = ContactkitError) -> None:
    """Raise ``error`` naming ``what``, the keys of ``cfg`` not in ``known`` and the known ones."""
    names = set(known)
    unknown = sorted(set(cfg) - names)
    if unknown:
        raise error(f"{what}: unknown keys {unknown} (known: {sorted(names)})")


def mapping_kwargs(cls: type, cfg: Mapping[str, Any] | None, *, what: str,
                   error: type[Exception] = ContactkitError, tuples: bool = False,
                   ignore_unknown: bool = False,
                   convert: Mapping[str, Callable[[Any], Any]] | None = None) -> dict[str, Any]:
    """The keyword arguments :func:`from_mapping` passes to ``cls`` (steps 1-4 of the module doc)."""
    cfg = dict(cfg or {})
    names = {f.name for f in dataclasses.fields(cls)}
    if ignore_unknown:
        cfg = {k: v for k, v in cfg.items() if k in names}
    else:
        check_keys(cfg, names, what=what, error=error)
    if tuples:
        cfg = {k: (tuple(v) if isinstance(v, list) else v) for k, v in cfg.items()}
    for key, fn in (convert or {}).items():
        if key in cfg:
            cfg[key] = fn(cfg[key])
    return cfg


def from_mapping(cls: type[T], cfg: Mapping[str, Any] | None, *, what: str,
                 error: type[Exception] = ContactkitError, tuples: bool = False,
                 ignore_unknown: bool = False,
                 convert: Mapping[str, Callable[[Any], Any]] | None = None) -> T:
    """A ``cls`` (a dataclass) from a config mapping; see the module doc for the steps and options."""
    return cls(**mapping_kwargs(cls, cfg, what=what, error=error, tuples=tuples,
                                ignore_unknown=ignore_unknown, convert=convert))


# --------------------------------------------------------------------------- files


def sha256_fileobj(f: Any, chunk: int = CHUNK) -> str:
    """Hex sha256 of what is left to read in the binary file object ``f``, read in chunks."""
    h = hashlib.sha256()
    while block := f.read(chunk):
        h.update(block)
    return h.hexdigest()


def sha256_file(path: str | os.PathLike, chunk: int = CHUNK) -> str:
    """Hex sha256 of a file, read in chunks."""
    with open(path, "rb") as f:
        return sha256_fileobj(f, chunk)


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int | None = 1, sort_keys: bool = True,
                      default: Callable[[Any], Any] | None = str) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (parents created; the defaults: ``indent=1``, sorted
    keys, ``str`` for what JSON cannot encode). On any failure the old file stays whole and the error
    propagates."""
    path = Path(path)
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, default=default)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
