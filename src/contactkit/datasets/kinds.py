"""Dataset kinds: the declared schema of one model family's training samples.

A kind is a name, a version and a list of fields (dtype, shape with ``None``
for a free axis, units, frame, on-disk encoding). The shard writer validates
every sample against its kind and writes the field table into
``manifest.json``; loaders and models read it back from there. Each model
family of the thesis (chapters III-VII, see ``docs/data-layout.md``) declares
one kind and registers it by name.

A kind is a schema: it builds nothing. What turns an episode into samples of a
kind is the pipeline's sample builder of that kind
(:data:`contactkit.catalog.SAMPLE_BUILDERS`). Registering or looking up a kind
imports only numpy: the modules that declare the shipped kinds are named in
:data:`contactkit.catalog.KINDS` and imported on first lookup.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from contactkit.errors import ContactkitError, SchemaError
from contactkit.catalog import KINDS

__all__ = [
    "Field",
    "DatasetKind",
    "register_kind",
    "get_kind",
    "list_kinds",
    "validate_sample",
    "ENCODINGS",
    "KINDS",
]

#: On-disk encodings of a field inside a shard: ``<key>.<field>.<encoding>``.
ENCODINGS = ("npy", "png", "jpg")

# Field names become the middle part of a tar member name and webdataset splits
# member names at dots, so a field name must not contain one.
_FIELD_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_KIND_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True)
class Field:
    """One named array of a sample.

    Args:
        name: ``[A-Za-z][A-Za-z0-9_]*`` (no dots: it is part of the member name).
        dtype: numpy dtype name, e.g. ``"float32"``; normalised to the canonical
            name (``np.float32`` and ``"f4"`` both become ``"float32"``).
        shape: per-sample shape, ``()`` for a scalar, ``None`` for a free axis,
            e.g. ``(None, 3)`` for a point cloud of any size.
        units: SI units of the values, e.g. ``"m"``, ``"N, N*m"``, ``"ns"``.
        frame: frame the values are expressed in (monogram letter), if any.
        doc: one line saying what the field holds.
        encoding: ``"npy"`` (any dtype) or ``"png"`` / ``"jpg"`` for uint8
            images of shape ``(H, W)`` or ``(H, W, 3)`` RGB.
        nan_missing: a floating field whose NaN entries mean "not measured"
            (the shard writer accepts NaN there, still not inf; stats skip it).
            Every other float field must be finite.
    """

    name: str
    dtype: Any
    shape: tuple[int | None, ...]
    units: str = ""
    frame: str = ""
    doc: str = ""
    encoding: str = "npy"
    nan_missing: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _FIELD_NAME.match(self.name):
            raise SchemaError(
                f"field name {self.name!r} must match [A-Za-z][A-Za-z0-9_]* (no dots)"
            )
        try:
            dtype = np.dtype(self.dtype)
        except TypeError as exc:
            raise SchemaError(f"field {self.name!r}: unknown dtype {self.dtype!r}") from exc
        if dtype.hasobject or dtype.fields is not None or dtype.kind in "SUV":
            raise SchemaError(
                f"field {self.name!r}: dtype {dtype} is not a plain numeric or bool dtype"
            )
        object.__setattr__(self, "dtype", dtype.name)
        shape = tuple(self.shape)
        for dim in shape:
            if dim is not None and (not isinstance(dim, (int, np.integer)) or dim < 0):
                raise SchemaError(
                    f"field {self.name!r}: shape {shape} must hold non-negative ints or None"
                )
        object.__setattr__(self, "shape", tuple(None if d is None else int(d) for d in shape))
        if self.encoding not in ENCODINGS:
            raise SchemaError(
                f"field {self.name!r}: encoding {self.encoding!r} is not one of {ENCODINGS}"
            )
        if self.nan_missing and dtype.kind != "f":
            raise SchemaError(f"field {self.name!r}: nan_missing needs a floating dtype, got {dtype}")
        if self.encoding != "npy":
            is_image = len(self.shape) == 2 or (len(self.shape) == 3 and self.shape[2] == 3)
            if self.dtype != "uint8" or not is_image:
                raise SchemaError(
                    f"field {self.name!r}: {self.encoding} encoding needs uint8 (H, W) or "
                    f"(H, W, 3), got {self.dtype} {self.shape}"
                )

    @property
    def numeric(self) -> bool:
        """True for integer and floating fields stored as ``.npy`` (the ones with stats)."""
        return self.encoding == "npy" and np.dtype(self.dtype).kind in "iuf"

    def to_json(self) -> dict:
        """The field's entry in ``manifest.json`` (shape as a list, ``null`` free axes)."""
        return {
            "dtype": self.dtype,
            "shape": list(self.shape),
            "units": self.units,
            "frame": self.frame,
            "doc": self.doc,
            "encoding": self.encoding,
            **({"nan_missing": True} if self.nan_missing else {}),
        }


@dataclass(frozen=True)
class DatasetKind:
    """A named, versioned schema of training samples.

    Args:
        name: registry name, ``[a-z][a-z0-9_]*`` (configs and the CLI use it).
        version: bump it whenever a field or what its sample builder writes changes.
        fields: the sample's fields, in the order the manifest lists them.
        group_key: what splits group by (``"episode_id"`` or e.g. ``"tool"``).
        doc: one paragraph: what the samples are for (thesis section).
    """

    name: str
    version: int
    fields: tuple[Field, ...]
    group_key: str = "episode_id"
    doc: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _KIND_NAME.match(self.name):
            raise SchemaError(f"kind name {self.name!r} must match [a-z][a-z0-9_]*")
        if not isinstance(self.version, int) or self.version < 1:
            raise SchemaError(f"kind {self.name!r}: version must be an int >= 1")
        fields = tuple(self.fields)
        if not fields:
            raise SchemaError(f"kind {self.name!r} declares no fields")
        names = [f.name for f in fields]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise SchemaError(f"kind {self.name!r}: duplicate field names {dupes}")
        object.__setattr__(self, "fields", fields)

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def field(self, name: str) -> Field:
        """The field called ``name``; SchemaError listing the kind's fields otherwise."""
        for f in self.fields:
            if f.name == name:
                return f
        raise SchemaError(
            f"kind {self.name!r} has no field {name!r}; fields: {', '.join(self.field_names)}"
        )

    def fields_json(self) -> dict:
        """``{name: {dtype, shape, units, frame, doc, encoding}}`` for ``manifest.json``."""
        return {f.name: f.to_json() for f in self.fields}


def register_kind(kind: DatasetKind, *, replace: bool = False) -> DatasetKind:
    """Add ``kind`` to the registry and return it.

    Registering an equal kind again is a no-op (modules may be re-imported);
    a different kind under a taken name raises unless ``replace=True``.
    """
    if not isinstance(kind, DatasetKind):
        raise SchemaError(f"register_kind expects a DatasetKind, got {type(kind).__name__}")
    old = KINDS.loaded(kind.name)
    if old is not None and old != kind and not replace:
        raise ContactkitError(
            f"dataset kind {kind.name!r} is already registered (version {old.version}); "
            "pass replace=True to override it"
        )
    KINDS.register(kind.name, kind)
    return kind


def get_kind(name: str) -> DatasetKind:
    """The registered kind called ``name``; the error lists the known kinds."""
    return KINDS.get(name)


def list_kinds() -> list[str]:
    """Names of all registered kinds (the shipped ones included, imported), sorted."""
    for name in KINDS.names():
        KINDS.get(name)
    return KINDS.names()


def validate_sample(kind: DatasetKind, sample: Mapping[str, Any]) -> None:
    """Check that ``sample`` holds exactly ``kind``'s fields with their dtype and shape.

    Keys starting with ``__`` (e.g. ``__key__``) are metadata and ignored.
    Values must be numpy arrays or numpy scalars of exactly the declared dtype
    (no silent casts: a float64 where float32 is declared is a bug upstream).

    Raises:
        SchemaError: naming the first offending field (missing, extra, wrong
            type, dtype or shape).
    """
    if not isinstance(sample, Mapping):
        raise SchemaError(f"kind {kind.name!r}: a sample must be a dict, got {type(sample).__name__}")
    names = set(kind.field_names)
    keys = [k for k in sample if not (isinstance(k, str) and k.startswith("__"))]
    extra = sorted(str(k) for k in keys if k not in names)
    if extra:
        raise SchemaError(
            f"kind {kind.name!r}: extra field {extra[0]!r} not in the schema "
            f"({', '.join(kind.field_names)})"
        )
    for f in kind.fields:
        if f.name not in sample:
            raise SchemaError(f"kind {kind.name!r}: missing field {f.name!r}")
        value = sample[f.name]
        if not isinstance(value, (np.ndarray, np.generic)):
            raise SchemaError(
                f"kind {kind.name!r}: field {f.name!r} must be a numpy array, "
                f"got {type(value).__name__}"
            )
        if value.dtype.name != f.dtype:
            raise SchemaError(
                f"kind {kind.name!r}: field {f.name!r} has dtype {value.dtype.name}, "
                f"expected {f.dtype}"
            )
        shape = value.shape
        ok = len(shape) == len(f.shape) and all(
            want is None or want == got for want, got in zip(f.shape, shape)
        )
        if not ok:
            want = "(" + ", ".join("None" if d is None else str(d) for d in f.shape) + ")"
            raise SchemaError(
                f"kind {kind.name!r}: field {f.name!r} has shape {tuple(shape)}, expected {want}"
            )
