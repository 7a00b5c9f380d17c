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
import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from contactkit.errors import SchemaError

FORMAT = "contactkit.model"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
STATS_FILE = "stats.json"
CARD_FILE = "card.md"
ONNX_DIR = "onnx"

DTYPES = ("float32", "float64", "int64", "bool")


def tensor_spec(name: str, shape: Sequence[int | str], dtype: str = "float32", units: str = "",
                frame: str = "", doc: str = "", optional: bool = False) -> dict[str, Any]:
    """One input or output as the plain dict config.json stores."""
    if dtype not in DTYPES:
        raise SchemaError(f"tensor_spec {name}: dtype {dtype!r} is not one of {DTYPES}")
    return {"name": name, "shape": list(shape), "dtype": dtype, "units": units, "frame": frame,
            "doc": doc, "optional": bool(optional)}


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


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
    """{field: value} of every config.json field that names a file of the model (``modules.<m>.onnx``)."""
    refs: dict[str, Any] = {}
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


def _decode_value(spec: Mapping[str, Any], value: Any) -> np.ndarray:
    """A request value (nested list of numbers, or a base64 tensor object) -> array of spec dtype."""
    name, want = spec["name"], spec["dtype"]
    if isinstance(value, Mapping):
        # {"dtype": "float32", "shape": [...], "b64": "<little-endian C-order bytes>"}
        missing = [k for k in ("dtype", "shape", "b64") if k not in value]
        if missing:
            raise SchemaError(f"{name}: a tensor object needs dtype, shape and b64 (missing {missing})")
        if value["dtype"] != want:
            raise SchemaError(f"{name}: dtype {value['dtype']!r}, expected {want!r}")
        shape = value["shape"]
        if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise SchemaError(f"{name}: shape must be a list of non-negative ints, got {shape!r}")
        try:
            raw = base64.b64decode(value["b64"], validate=True)
        except (ValueError, TypeError) as exc:
            raise SchemaError(f"{name}: b64 is not valid base64") from exc
        dt = np.dtype(want).newbyteorder("<")
        if len(raw) != int(np.prod(shape, dtype=np.int64)) * dt.itemsize:
            raise SchemaError(f"{name}: {len(raw)} bytes do not fill shape {shape} of {want}")
        return np.frombuffer(raw, dtype=dt).reshape(shape).astype(want)
    try:
        arr = np.asarray(value)
    except ValueError as exc:  # numpy 2 refuses ragged nesting
        raise SchemaError(f"{name}: not a rectangular nested list ({exc})") from exc
    if want == "bool":
        ok = arr.dtype.kind == "b"
    elif want.startswith("int"):
        ok = arr.dtype.kind in "iu"
    else:
        ok = arr.dtype.kind in "iuf"  # JSON has no float type for 1.0 written as 1
    if not ok:
        raise SchemaError(f"{name}: expected {want} numbers, got {arr.dtype.name} values")
    return arr.astype(want)


def validate_inputs(specs: Sequence[Mapping[str, Any]], payload: Any) -> dict[str, np.ndarray]:
    """Check a request's inputs against the specs; returns {name: array of the spec dtype}.

    Raises SchemaError naming the field for: a missing required input, an
    unknown input, a wrong rank, a fixed dimension that differs, a symbolic
    dimension that disagrees with another input's, a wrong dtype, or
    non-finite floats.
    """
    if not isinstance(payload, Mapping):
        raise SchemaError("inputs: expected a JSON object {name: value}")
    known = {s["name"] for s in specs}
    unknown = sorted(set(payload) - known)
    if unknown:
        raise SchemaError(f"{unknown[0]}: unknown input; expected {sorted(known)}")
    bound: dict[str, tuple[int, str]] = {}
    out: dict[str, np.ndarray] = {}
    for spec in specs:
        name = spec["name"]
        if name not in payload or payload[name] is None:
            if spec.get("optional"):
                continue
            raise SchemaError(f"{name}: missing input (shape {fmt_shape(spec['shape'])}, {spec['dtype']})")
        arr = _decode_value(spec, payload[name])
        want = spec["shape"]
        if arr.ndim != len(want):
            raise SchemaError(f"{name}: shape {list(arr.shape)} has rank {arr.ndim}, expected "
                              f"{fmt_shape(want)}")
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
    return out


def fmt_shape(shape: Sequence[int | str]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def encode_outputs(outputs: Mapping[str, Any], fmt: str = "json") -> dict[str, Any]:
    """Arrays -> JSON-able values: nested lists (``json``) or base64 tensor objects (``b64``)."""
    result = {}
    for name, value in outputs.items():
        arr = np.asarray(value)
        if fmt == "b64":
            arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
            result[name] = {"dtype": arr.dtype.name, "shape": list(arr.shape),
                            "b64": base64.b64encode(arr.tobytes()).decode("ascii")}
        else:
            result[name] = arr.tolist()
    return result


def tensor_to_b64(arr: np.ndarray) -> dict[str, Any]:
    """One array as a base64 tensor object (what clients send for compact requests)."""
    return encode_outputs({"x": arr}, "b64")["x"]
