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

Hydra compose
-------------
:func:`hydra_compose` is the one Hydra compose of contactkit: ``contactkit train fit`` (its config
``train.yaml``) and ``contactkit pipeline run`` (``pipeline/<job>.yaml``) both resolve their configs
with it. It returns a plain dict; a mandatory value left unset is ``ContactkitError("<key>=… is
required<hint>")``, and any other composition error one line, ``"<prefix>: <Hydra's message>"``, with
Hydra's whole message and its causes' (``Could not override 'x'.`` and why: ``Key 'x' is not in
struct``, the ``+x=…`` hint, the available options of a group) and the nearest existing key (``did
you mean trainer.max_epochs?``). An override names a config group when a folder of that name is in
the config directory (Hydra's own rule), so ``data=DIR`` must never meet a ``configs/data/`` folder.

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

__all__ = ["check_keys", "from_mapping", "hydra_compose", "mapping_kwargs", "sha256_file", "sha256_fileobj", "write_json_atomic"]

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


# --------------------------------------------------------------------------- Hydra compose


def flat_keys(tree: Any, prefix: str = "") -> dict[str, Any]:
    """Every key path of a nested dict (``"a"``, ``"a.b"``, …) and its value."""
    out = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            out[f"{prefix}{k}"] = v
            out.update(flat_keys(v, f"{prefix}{k}."))
    return out


def hydra_message(exc: BaseException) -> str:
    """Hydra's whole message, and its causes', on one line."""
    parts: list[str] = []
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        for line in str(exc).splitlines():
            line = line.strip()
            noise = line.startswith(("full_key:", "object_type=", "See https://", "Config search path",
                                     "provider=", "reference_type="))
            if line and line != "None" and not noise and line not in parts:
                parts.append(line)
        exc = exc.__cause__ or exc.__context__
    return " ".join(parts).replace("Available options in", "; available options in").replace(":  ", ": ")


def _nearest_key(key: str, cfg: dict) -> str | None:
    import difflib

    near = difflib.get_close_matches(key, list(flat_keys(cfg)), n=1, cutoff=0.75)
    return near[0] if near else None


def group_overrides(config_dir: str | os.PathLike, overrides: Iterable[str]) -> list[str]:
    """The overrides of ``overrides`` that choose a config group option (``trainer=cpu``,
    ``executor=ray``, ``split@samples.split=…``): those whose key is a folder of ``config_dir``."""
    root = Path(config_dir)
    out = []
    for ov in overrides:
        key = ov.partition("=")[0].lstrip("+~").split("@")[0]
        if key and (root / key).is_dir():
            out.append(ov)
    return out


def hydra_compose(config_dir: str | os.PathLike, config_name: str, overrides: Iterable[str] | None = None, *,
                  hydra: bool = False, resolve: bool = True, prefix: str = "bad override",
                  required_hint: str = "") -> dict:
    """Compose ``config_name`` from ``config_dir`` with ``overrides`` into a plain dict (see the module
    doc for the errors). ``hydra=True`` keeps Hydra's own ``hydra:`` section, unresolved;
    ``resolve=False`` leaves interpolations and ``???`` as they are (no error for a missing value)."""
    from hydra import compose as hcompose
    from hydra import initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf, open_dict
    from omegaconf.errors import MissingMandatoryValue, OmegaConfBaseException

    overrides = [str(o) for o in (overrides or [])]

    def run(ovs: list[str], resolve: bool) -> dict:
        with initialize_config_dir(config_dir=str(config_dir), version_base="1.3", job_name=config_name):
            cfg = hcompose(config_name=config_name, overrides=ovs, return_hydra_config=hydra)
        hydra_part = None
        if hydra:  # Hydra's own section holds run-time values (job.num) that compose leaves unset
            hydra_part = OmegaConf.to_container(cfg.hydra, resolve=False)
            with open_dict(cfg):
                del cfg["hydra"]
        out = OmegaConf.to_container(cfg, resolve=resolve, throw_on_missing=resolve)
        if hydra_part is not None:
            out["hydra"] = hydra_part
        return out

    try:
        return run(overrides, resolve)
    except MissingMandatoryValue as exc:
        key = getattr(exc, "full_key", None) or "a value"
        raise ContactkitError(f"{key}=… is required{required_hint}") from exc
    except (HydraException, OmegaConfBaseException) as exc:
        message = hydra_message(exc)
        bad = next((o.partition("=")[0] for o in overrides if f"'{o.partition('=')[0]}'" in message), None)
        if bad is not None:
            try:
                near = _nearest_key(bad.lstrip("+~"), run(group_overrides(config_dir, overrides), False))
            except (HydraException, OmegaConfBaseException):
                near = None
            if near and near != bad:
                message += f" (did you mean {near}?)"
        raise ContactkitError(f"{prefix}: {message}") from exc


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
