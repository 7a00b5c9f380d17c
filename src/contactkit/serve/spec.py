"""The exported-model directory format and the input/output specs it declares.

An exported model (``contactkit serve export``) is a directory::

    config.json         what the model is and how to call it (see below)
    model.safetensors   weights of the plain nn.Module (normalisation buffers included)
    stats.json          the dataset statistics it was trained with (informational)
    onnx/<module>.onnx  one ONNX graph per module the family's online algorithm calls
    card.md             data, metrics, intended use (for people)

``config.json`` (``FORMAT`` / ``FORMAT_VERSION``) holds ``family``,
``family_version``, ``model_config`` (the family's typed config as a dict),
``modules`` ({module: {inputs, outputs, onnx, parity_max_abs_err}}),
``predict`` (the spec of the service's default ``predict`` call), the resolved
training ``config``, ``data`` ({kind, manifest_hash}), ``train``, ``metrics``
and the exporting ``contactkit`` version. Full field list: docs/serving.md.

A tensor spec is a plain dict, so config.json stays readable without code::

    {"name": "points", "shape": ["B", "P", 3], "dtype": "float32",
     "units": "m", "frame": "E", "doc": "tool cloud", "optional": false}

Strings in ``shape`` are symbolic sizes bound consistently across one call's
inputs (every input's ``B`` must agree); ints are fixed. This module needs only
numpy, so the service can validate requests before touching torch.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import json
import shutil
import sys
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from contactkit import config as _config
from contactkit.errors import SchemaError

FORMAT = "contactkit.model"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
STATS_FILE = "stats.json"
CARD_FILE = "card.md"
ONNX_DIR = "onnx"

DTYPES = ("float32", "float64", "int64", "uint8", "bool")
"""``uint8``: images (tactile frames); a nested-list value must hold integers in 0..255."""


def tensor_spec(name: str, shape: Sequence[int | str], dtype: str = "float32", units: str = "",
                frame: str = "", doc: str = "", optional: bool = False, nan_missing: bool = False) -> dict[str, Any]:
    """One input or output as the plain dict config.json stores.

    nan_missing: an output whose NaN entries mean "not computed" (the service writes them as JSON null,
    or as NaN in a b64 tensor, instead of refusing the answer); only then is the key stored."""
    if dtype not in DTYPES:
        raise SchemaError(f"tensor_spec {name}: dtype {dtype!r} is not one of {DTYPES}")
    spec = {"name": name, "shape": list(shape), "dtype": dtype, "units": units, "frame": frame,
            "doc": doc, "optional": bool(optional)}
    if nan_missing:
        spec["nan_missing"] = True
    return spec


def nan_missing_outputs(outputs: Sequence[Mapping[str, Any]] | None) -> frozenset[str]:
    """Names of the output specs whose NaN entries are answers ("not computed"), not errors."""
    return frozenset(s["name"] for s in outputs or () if isinstance(s, Mapping) and s.get("nan_missing") is True)


#: ``sha256_file(path, chunk)`` / ``sha256_fileobj(f, chunk)``: contactkit.config's (ground floor, no extras)
sha256_file = _config.sha256_file
sha256_fileobj = _config.sha256_fileobj


def read_config(model_dir: Path) -> dict[str, Any]:
    """config.json of an exported model directory, checked for format and family."""
    path = Path(model_dir) / CONFIG_FILE
    if not path.is_file():
        raise SchemaError(f"{model_dir}: no {CONFIG_FILE}; not an exported contactkit model "
                          "(make one with `contactkit serve export CKPT OUT`)")
    try:
        cfg = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SchemaError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(cfg, dict) or cfg.get("format") != FORMAT:
        raise SchemaError(f"{path}: format is not {FORMAT!r}")
    if int(cfg.get("format_version", 0)) > FORMAT_VERSION:
        raise SchemaError(f"{path}: format_version {cfg['format_version']} is newer than this contactkit "
                          f"({FORMAT_VERSION}); upgrade contactkit on this machine")
    if not isinstance(cfg.get("family"), str):
        raise SchemaError(f"{path}: no family field")
    check_closed(model_dir, cfg)
    return cfg


def config_file_refs(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """{field: value} of every config.json field that names a file of the model (``modules.<m>.onnx``, and an
    estimator's ``artifacts.<name>.file``)."""
    refs: dict[str, Any] = {}
    artifacts = cfg.get("artifacts")
    if artifacts is not None:
        if not isinstance(artifacts, Mapping):
            raise SchemaError(f"{CONFIG_FILE}: artifacts must be an object {{name: {{file, sha256, ...}}}}")
        for name, art in artifacts.items():
            if not isinstance(art, Mapping) or "file" not in art:
                raise SchemaError(f"{CONFIG_FILE}: artifacts.{name} must be an object with a file")
            refs[f"artifacts.{name}.file"] = art["file"]
    modules = cfg.get("modules")
    if modules is None:
        return refs
    if not isinstance(modules, Mapping):
        raise SchemaError(f"{CONFIG_FILE}: modules must be an object {{module: {{inputs, outputs, onnx}}}}")
    for name, mod in modules.items():
        if not isinstance(mod, Mapping):
            raise SchemaError(f"{CONFIG_FILE}: modules.{name} must be an object")
        if "onnx" in mod and mod["onnx"] is not None:
            refs[f"modules.{name}.onnx"] = mod["onnx"]
    return refs


def check_closed(model_dir: Path, cfg: Mapping[str, Any]) -> list[str]:
    """The relative paths config.json names, each checked to stay inside ``model_dir``; SchemaError if not.

    An exported model is a closed tree: a path field must be a plain relative
    posix path (no ``..``, no absolute path, no backslash) and, where it
    exists, resolve (symlinks followed) inside ``model_dir``. Every loader
    reads config.json through :func:`read_config`, which calls this.
    """
    root = Path(model_dir).resolve()
    rels = []
    for field_name, rel in config_file_refs(cfg).items():
        bad = (not isinstance(rel, str) or not rel or "\\" in rel or "\x00" in rel or rel.startswith("/")
               or any(part in ("", ".", "..") for part in rel.split("/")))
        if not bad:
            try:
                (root / rel).resolve().relative_to(root)
            except ValueError:
                bad = True
        if bad:
            raise SchemaError(f"{Path(model_dir) / CONFIG_FILE}: {field_name} = {rel!r} points outside the "
                              "model directory; an export may only name its own files (re-export it)")
        rels.append(rel)
    return rels


# --------------------------------------------------------------------------- request decoding


class RequestTooLarge(SchemaError):
    """A request within the schema but over a size limit (the service answers 413)."""


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


if sys.version_info >= (3, 11):
    def _b64decode_strict(text: str) -> bytes:
        """Base64 text -> bytes; ValueError for anything but the base64 alphabet with correct padding."""
        return binascii.a2b_base64(text, strict_mode=True)  # no regex pass first: about 2x faster
else:  # pragma: no cover - Python 3.10 (the robot PC on ROS 2 Humble)
    def _b64decode_strict(text: str) -> bytes:
        """Base64 text -> bytes; ValueError for anything but the base64 alphabet with correct padding."""
        return base64.b64decode(text, validate=True)


def _decode_value(spec: Mapping[str, Any], value: Any) -> np.ndarray:
    """A request value (nested list of numbers, or a base64 tensor object) -> array of spec dtype."""
    name, want = spec["name"], spec["dtype"]
    if isinstance(value, dict) or isinstance(value, Mapping):
        # {"dtype": "float32", "shape": [...], "b64": "<little-endian C-order bytes>"}
        missing = [k for k in ("dtype", "shape", "b64") if k not in value]
        if missing:
            raise SchemaError(f"{name}: a tensor object needs dtype, shape and b64 (missing {missing})")
        if not isinstance(value["dtype"], str) or value["dtype"] != want:
            raise SchemaError(f"{name}: dtype {value['dtype']!r}, expected {want!r}")
        shape = value["shape"]
        if not isinstance(shape, list) or len(shape) > 32 or not all(_is_int(s) and s >= 0 for s in shape):
            raise SchemaError(f"{name}: shape must be a list of non-negative ints, got {shape!r}"[:300])
        if not isinstance(value["b64"], str):
            raise SchemaError(f"{name}: b64 must be a string, got {type(value['b64']).__name__}")
        try:
            raw = _b64decode_strict(value["b64"])
        except (ValueError, TypeError) as exc:
            raise SchemaError(f"{name}: b64 is not valid base64") from exc
        dt = np.dtype(want).newbyteorder("<")
        n = 1
        for s in shape:  # Python ints: a product that overflows int64 must not wrap to a match
            n *= s
        if len(raw) != n * dt.itemsize:
            raise SchemaError(f"{name}: {len(raw)} bytes do not fill shape {shape} of {want}")
        return np.frombuffer(raw, dtype=dt).reshape(shape).astype(want)
    if not isinstance(value, (list, int, float)) or isinstance(value, bool) and want != "bool":
        raise SchemaError(f"{name}: expected a nested list of numbers or a tensor object "
                          f"{{dtype, shape, b64}}, got {type(value).__name__}")
    try:
        arr = _as_array(value)
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:  # ragged nesting, odd leaves
        raise SchemaError(f"{name}: not a rectangular nested list of numbers ({type(exc).__name__})") from exc
    if want == "bool":
        ok = arr.dtype.kind == "b"
    elif want.startswith(("int", "uint")):
        ok = arr.dtype.kind in "iu"
    else:
        ok = arr.dtype.kind in "iuf"  # JSON has no float type for 1.0 written as 1
    if not ok:
        raise SchemaError(f"{name}: expected {want} numbers, got {arr.dtype.name} values")
    if want == "uint8" and arr.size and (arr.min() < 0 or arr.max() > 255):
        raise SchemaError(f"{name}: uint8 values must lie in 0..255, got {arr.min()}..{arr.max()}")
    try:
        return arr.astype(want)
    except OverflowError as exc:  # pragma: no cover - numpy raises for ints beyond the dtype
        raise SchemaError(f"{name}: values out of range for {want}") from exc


CHUNK_ELEMENTS = 1 << 15
"""Nested lists larger than this are converted in pieces along their first axes, so a thread that
decodes a large request lets the GIL go between pieces (the event loop keeps answering)."""


def _as_array(value: Any) -> np.ndarray:
    """np.asarray of a nested list; large ones piece by piece along the first axis (same result)."""
    n, v = 1, value
    while isinstance(v, list) and v:
        n *= len(v)
        v = v[0]
    if n <= CHUNK_ELEMENTS or not isinstance(value, list):
        return np.asarray(value)
    if len(value) == 1:
        return _as_array(value[0])[None]
    parts = [_as_array(v) for v in value]
    if any(p.shape != parts[0].shape for p in parts):
        raise ValueError("ragged nesting")
    return np.stack(parts)


def _dim_size(dim: int | str, bound: Mapping[str, int]) -> int | None:
    """A spec dimension's size: an int, a bound symbol, or ``SYMBOL+n`` / ``SYMBOL-n``; None if unknown."""
    if type(dim) is int:
        return dim
    if not isinstance(dim, str):
        return None
    size = bound.get(dim)
    if size is not None:
        return size
    parsed = _OFFSET_DIMS.get(dim)
    if parsed is None:
        parsed = _OFFSET_DIMS[dim] = _parse_offset_dim(dim) if len(_OFFSET_DIMS) < 4096 else (None, 0)
    sym, off = parsed
    return bound[sym] + off if sym is not None and sym in bound else None


_OFFSET_DIMS: dict[str, tuple[str | None, int]] = {}
"""``SYMBOL+n`` / ``SYMBOL-n`` dimensions parsed once: {text: (symbol or None, signed offset)}."""


def _parse_offset_dim(dim: str) -> tuple[str | None, int]:
    for op in ("+", "-"):
        sym, sep, off = dim.partition(op)
        if sep and off.strip().isdigit():
            return sym.strip(), int(off) if op == "+" else -int(off)
    return None, 0


def output_elements(outputs: Sequence[Mapping[str, Any]], bound: Mapping[str, int]) -> int:
    """Elements a call's outputs will hold, from their specs and the sizes its inputs bound."""
    total = 0
    for spec in outputs:
        n = 1
        for dim in spec.get("shape", []):
            size = _dim_size(dim, bound)
            n *= max(size, 0) if size is not None else 1
        total += n
    return total


def output_counter(outputs: Sequence[Mapping[str, Any]]):
    """``count(bound)`` equal to ``output_elements(outputs, bound)``, with the specs' shapes parsed once
    (the service compiles each model call's output specs when it first answers it)."""
    terms = []
    for spec in outputs:
        const, syms = 1, []
        for dim in spec.get("shape", []):
            if type(dim) is int:
                const *= max(dim, 0)
            elif isinstance(dim, str):
                syms.append((dim, *_parse_offset_dim(dim)))
        terms.append((const, syms))

    def count(bound: Mapping[str, int]) -> int:
        total = 0
        for const, syms in terms:
            n = const
            for dim, sym, off in syms:
                size = bound.get(dim)
                if size is None and sym is not None and sym in bound:
                    size = bound[sym] + off
                if size is not None:
                    n *= max(size, 0)
            total += n
        return total

    return count


def validate_inputs(specs: Sequence[Mapping[str, Any]], payload: Any, *, limits: Mapping[str, int] | None = None,
                    outputs: Sequence[Mapping[str, Any]] | None = None,
                    max_output_elements: int | None = None) -> dict[str, np.ndarray]:
    """Check a request's inputs against the specs; returns {name: array of the spec dtype}.

    Raises SchemaError naming the field for: a missing required input, an
    unknown input, a wrong rank, a fixed dimension that differs, a symbolic
    dimension that disagrees with another input's, a wrong dtype, or
    non-finite floats. With ``limits`` ({symbol: largest size}, e.g. B, T, P),
    a symbolic dimension above its limit raises :class:`RequestTooLarge`;
    with ``outputs`` and ``max_output_elements``, so does a call whose outputs
    (sized from the output specs) would hold more elements. Both are checked
    before any model runs.
    """
    out, bound = validate_inputs_bound(specs, payload, limits=limits)
    if outputs is not None and max_output_elements is not None:
        check_output_elements(output_elements(outputs, {k: v[0] for k, v in bound.items()}), bound,
                              max_output_elements)
    return out


def check_output_elements(n_out: int, bound: Mapping[str, tuple[int, str]], max_output_elements: int) -> None:
    """RequestTooLarge when a call's ``n_out`` output elements are over the limit (``bound``: the sizes
    :func:`validate_inputs_bound` found)."""
    if n_out > max_output_elements:
        sizes = ", ".join(f"{k}={v[0]}" for k, v in bound.items())
        raise RequestTooLarge(f"outputs: {n_out:,} elements for {sizes}, over the limit of "
                              f"{max_output_elements:,} per request; send fewer samples or steps")


def validate_inputs_bound(specs: Sequence[Mapping[str, Any]], payload: Any, *,
                          limits: Mapping[str, int] | None = None
                          ) -> tuple[dict[str, np.ndarray], dict[str, tuple[int, str]]]:
    """:func:`validate_inputs` without the output check: ({name: array}, {symbol: (size, input that set
    it)}), the symbols in the order the inputs bound them."""
    if not isinstance(payload, Mapping):
        raise SchemaError("inputs: expected a JSON object {name: value}")
    known = {s["name"] for s in specs}
    unknown = sorted(set(payload) - known)
    if unknown:
        raise SchemaError(f"{unknown[0]}: unknown input; expected {sorted(known)}"[:300])
    limits = limits or {}
    bound: dict[str, tuple[int, str]] = {}
    out: dict[str, np.ndarray] = {}
    for spec in specs:
        name = spec["name"]
        if name not in payload or payload[name] is None:
            if spec.get("optional"):
                continue
            raise SchemaError(f"{name}: missing input (shape {fmt_shape(spec['shape'])}, {spec['dtype']})")
        value = payload[name]
        want = spec["shape"]
        tensor = isinstance(value, Mapping) and isinstance(value.get("shape"), list)
        if tensor:
            _check_limits(name, value["shape"], want, limits)  # before decoding the bytes
        arr = _decode_value(spec, value)
        if arr.ndim != len(want):
            raise SchemaError(f"{name}: shape {list(arr.shape)} has rank {arr.ndim}, expected "
                              f"{fmt_shape(want)}")
        if not tensor:  # a tensor object's array has the shape just checked
            _check_limits(name, list(arr.shape), want, limits)
        for axis, (got, dim) in enumerate(zip(arr.shape, want)):
            if isinstance(dim, int):
                if got != dim:
                    raise SchemaError(f"{name}: dim {axis} is {got}, expected {dim} "
                                      f"(shape {fmt_shape(want)})")
            elif dim in bound and bound[dim][0] != got:
                raise SchemaError(f"{name}: dim {axis} ({dim}) is {got} but {bound[dim][1]} has "
                                  f"{dim}={bound[dim][0]}")
            else:
                if got < 1:
                    raise SchemaError(f"{name}: dim {axis} ({dim}) must be >= 1")
                bound.setdefault(dim, (got, name))
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise SchemaError(f"{name}: contains non-finite values")
        out[name] = arr
    return out, bound


def _check_limits(name: str, shape: Sequence[Any], want: Sequence[Any], limits: Mapping[str, int]) -> None:
    for axis, (got, dim) in enumerate(zip(shape, want)):
        if isinstance(dim, str) and dim in limits and _is_int(got) and got > limits[dim]:
            raise RequestTooLarge(f"{name}: dim {axis} ({dim}) is {got}, over the limit of {limits[dim]} "
                                  f"per request")


def fmt_shape(shape: Sequence[int | str]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def encode_outputs(outputs: Mapping[str, Any], fmt: str = "json", *, check_finite: bool = False,
                   nan_ok: frozenset[str] | set[str] = frozenset()) -> dict[str, Any]:
    """Arrays -> JSON-able values: nested lists (``json``) or base64 tensor objects (``b64``).

    check_finite: SchemaError naming the first output with NaN or infinity (JSON has no such
    numbers, so it would be written as null); the service answers that as an error. Outputs named
    in ``nan_ok`` (specs with ``nan_missing``) may hold NaN (never infinity): JSON null, NaN in b64.
    """
    result = {}
    for name, value in outputs.items():
        arr = np.asarray(value)
        if check_finite and arr.dtype.kind in "fc" and name in nan_ok:
            if np.isinf(arr).any():
                raise SchemaError(f"outputs.{name}: infinite values; the inputs are outside the range the "
                                  "model computes in (check their units and magnitudes)")
        elif check_finite and arr.dtype.kind in "fc" and not np.isfinite(arr).all():
            raise SchemaError(f"outputs.{name}: non-finite values; the inputs are outside the range the "
                              "model computes in (check their units and magnitudes)")
        if fmt == "b64":
            if arr.ndim == 0 or arr.dtype.byteorder == ">" or not arr.flags.c_contiguous:  # (0-d: as 1-d, as before)
                arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
            dtype_name = _DTYPE_NAMES.get(arr.dtype) or arr.dtype.name  # .name is a slow property
            # b2a_base64 reads the array's buffer in place (no tobytes copy)
            result[name] = {"dtype": dtype_name, "shape": list(arr.shape),
                            "b64": binascii.b2a_base64(arr, newline=False).decode("ascii") if arr.size else ""}
        elif name in nan_ok and arr.dtype.kind == "f" and np.isnan(arr).any():
            result[name] = np.where(np.isnan(arr), None, arr.astype(object)).tolist()  # null, not NaN
        else:
            result[name] = arr.tolist()
    return result


_DTYPE_NAMES = {np.dtype(d).newbyteorder("<"): d for d in DTYPES + ("float16", "int32", "int16", "int8", "uint8")}
"""Little-endian dtypes -> their names, for the b64 tensor objects."""


def tensor_to_b64(arr: np.ndarray) -> dict[str, Any]:
    """One array as a base64 tensor object (what clients send for compact requests)."""
    return encode_outputs({"x": arr}, "b64")["x"]


@contextlib.contextmanager
def staged_model_dir(out_dir: Path):
    """An exported model directory written whole or not at all: yields a hidden sibling of ``out_dir`` to write
    into; when the block ends, checks it (:func:`read_config`: a closed tree) and renames it to ``out_dir``
    (replacing one there: the caller has refused an existing one unless told to overwrite); on any error the
    sibling is removed and ``out_dir`` is left as it was."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = out_dir.parent / f".{out_dir.name}.partial-{uuid.uuid4().hex[:8]}"
    stage.mkdir()
    try:
        yield stage
        read_config(stage)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        stage.rename(out_dir)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
