"""Model families as the serving side knows them: export, load and predict by name.

This is the serve-side twin of :mod:`contactkit.train.registry`, kept apart
because that one imports Lightning and the robot PC does not install it. A
family here says how to rebuild its plain ``nn.Module`` from config.json and
safetensors, which modules its online algorithm calls (each exported to ONNX
and parity-checked), and how to answer a service ``predict`` call.

Each family is declared once, in :data:`contactkit.catalog.FAMILIES`; its
``serve`` module registers its :class:`ServeFamily` here when imported, and
:func:`get_serve_family` imports the one asked for. Adding one: write
``contactkit/serve/family_<name>.py`` with a :class:`ServeFamily` subclass
whose :meth:`~ServeFamily.modules` returns the networks the online algorithm
calls and whose predictor answers ``predict``; register it with
:func:`register_serve_family` and name the module in the family's catalog row
(docs/adding-a-family.md). Export, registry, service and
:func:`contactkit.serve.load` need no change.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from contactkit.errors import SchemaError
from contactkit.catalog import SERVE_FAMILIES as CATALOG_SERVE_FAMILIES

MAX_PARAMETERS = 64_000_000
"""Most weights (elements, all tensors together) a served model may declare: 256 MB of float32."""
MAX_WIDTH = 8192
"""Widest layer (or latent) a family's ``check_model`` accepts."""
MAX_DEPTH = 32
"""Most layers in one MLP of a ``model_config``."""
REQUEST_LIMITS = {"B": 1024, "T": 256, "P": 32768}
"""Default largest symbolic sizes of one predict request (batch, horizon, points); a spec's ``limits``
may only lower them."""
MAX_OUTPUT_ELEMENTS = 1 << 21
"""Most output elements one predict request may ask for (2M: 16 MiB of float64), checked before compute."""

#: The servable families, by name (:data:`contactkit.catalog.SERVE_FAMILIES`, the ``serve`` module of
#: each family the catalog declares): each module registers its adapter on import, and none is imported
#: before it is asked for (the robot PC has no torch).
SERVE_FAMILIES = CATALOG_SERVE_FAMILIES


@dataclasses.dataclass
class ExportModule:
    """One network the online algorithm calls, as exported to ``onnx/<name>.onnx``.

    module: an ``nn.Module`` whose ``forward(*inputs)`` returns a tensor or a
    tuple of tensors in the order of ``outputs``; ``inputs`` / ``outputs``:
    tensor specs (:func:`contactkit.serve.spec.tensor_spec`); ``example(sizes)``
    builds random inputs for symbolic sizes such as {"B": 2, "P": 64}, used to
    trace the graph and to check ONNX against torch.
    """

    name: str
    module: Any
    inputs: list[dict]
    outputs: list[dict]
    example: Callable[[Mapping[str, int]], tuple]


class ServeFamily:
    """What serving needs from a model family. Subclass and :func:`register_serve_family`."""

    name: str = ""
    """Registered family name; the same string as the training family's."""
    intended_use: str = ""
    """Markdown paragraph for card.md: what the model is for and where it is not to be trusted."""
    estimator: bool = False
    """True for an estimator with no network (``tacgraph``): its export holds its config and artifacts
    (``config.json``'s ``artifacts``, hashed by the registry like any file), and :func:`contactkit.serve.load`
    returns ``runner(model_dir, config, name, version)`` whichever backend is asked for (no torch, no ONNX)."""

    def build(self, model_config: Mapping[str, Any], state_dict: Mapping[str, Any]):
        """Plain nn.Module in eval mode from config.json's ``model_config`` and the weights.

        Implementations call :meth:`check_model` first, so a config that declares more than the
        limits (or other shapes than the weights) fails before anything is allocated."""
        raise NotImplementedError

    def check_model(self, model_config: Mapping[str, Any], weight_shapes: Mapping[str, Sequence[int]]) -> None:
        """SchemaError unless ``model_config`` is within the limits and declares exactly ``weight_shapes``.

        ``weight_shapes``: {tensor name: shape} as the safetensors header lists them. Must not
        allocate the model (build it on the ``meta`` device, or count from the config). This base
        check bounds only the weights' total size; families override it with their config check.
        """
        check_weight_total(weight_shapes)

    def request_limits(self, config: Mapping[str, Any], module: str) -> dict[str, int]:
        """Largest symbolic sizes of one predict call of ``module`` (``rollout`` or a module name).

        :data:`REQUEST_LIMITS`, lowered by a ``limits`` object in that call's spec in config.json
        (``predict.limits`` / ``modules.<m>.limits``); a declared limit never raises the default.
        """
        limits = dict(REQUEST_LIMITS)
        spec = config.get("predict") if module == "rollout" else (config.get("modules") or {}).get(module)
        declared = spec.get("limits") if isinstance(spec, Mapping) else None
        if isinstance(declared, Mapping):
            for dim, value in declared.items():
                if isinstance(value, int) and not isinstance(value, bool) and value >= 1:
                    limits[dim] = min(value, limits.get(dim, value))
        return limits

    def modules(self, model) -> list[ExportModule]:
        """The modules exported to ONNX (in the order the online algorithm calls them)."""
        raise NotImplementedError

    def predict_spec(self, model) -> dict[str, list[dict]]:
        """{"inputs": [...], "outputs": [...]} of the service's default predict call."""
        raise NotImplementedError

    def predictor(self, model, config: Mapping[str, Any], name: str | None = None, version: int | None = None):
        """The robot-side runtime object (see :func:`contactkit.serve.load`) over the torch module."""
        raise NotImplementedError

    def onnx_runner(self, model_dir, config: Mapping[str, Any], name: str | None = None,
                    version: int | None = None):
        """Optional: an object with ``config`` and ``run(module, inputs)`` over the ONNX graphs.

        The service prefers it when the export has ONNX files (faster per request); families
        without one are served by :meth:`predictor`'s ``run``. It must not import torch: it is
        what the robot PC and the service run with the ``serve`` extra alone.
        """
        raise NotImplementedError


def torch_available() -> bool:
    """Whether torch can be imported here, found without importing it.

    The robot PC installs the ``serve`` extra, which has no torch: there a family loads its ONNX
    runner and checks what it can without building the torch module."""
    if "torch" in sys.modules:
        return True
    try:
        return importlib.util.find_spec("torch") is not None
    except (ImportError, ValueError):  # an import hook that refuses torch counts as absent
        return False


def check_weight_total(weight_shapes: Mapping[str, Sequence[int]], limit: int = MAX_PARAMETERS) -> int:
    """Total elements of the weights; SchemaError over ``limit``."""
    total = 0
    for shape in weight_shapes.values():
        n = 1
        for d in shape:
            n *= int(d)
        total += n
    if total > limit:
        raise SchemaError(f"model.safetensors holds {total:,} weights, over the serving limit of {limit:,}")
    return total


def open_onnx_sessions(model_dir, config: Mapping[str, Any], modules: Sequence[str], threads: int = 1):
    """One onnxruntime CPU session per exported module of config.json, with ``threads`` intra-op threads:
    ``({module: session}, {module: [input name, …]})``; SchemaError for a module exported without ONNX."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    sessions = {}
    for module in modules:
        rel = config["modules"][module].get("onnx")
        if rel is None:
            raise SchemaError(f"{model_dir}: module {module} has no ONNX graph; export without --no-onnx")
        sessions[module] = ort.InferenceSession(f"{model_dir}/{rel}", opts, providers=["CPUExecutionProvider"])
    return sessions, {m: [s["name"] for s in config["modules"][m]["inputs"]] for m in modules}


def check_config_limits(model_config: Any, max_sizes: Mapping[str, int]) -> None:
    """config.json's ``model_config`` against the serving limits, with plain dict checks (no torch): an
    object; every list of layers at most :data:`MAX_DEPTH` long and :data:`MAX_WIDTH` wide; each size in
    ``max_sizes`` under its limit. SchemaError naming the key."""
    if not isinstance(model_config, Mapping):
        raise SchemaError("model_config: must be an object")
    for key, value in model_config.items():
        if isinstance(value, list):
            if len(value) > MAX_DEPTH:
                raise SchemaError(f"model_config.{key}: {len(value)} layers, over the limit of {MAX_DEPTH}")
            for i, w in enumerate(value):
                if isinstance(w, int) and w > MAX_WIDTH:
                    raise SchemaError(f"model_config.{key}[{i}] = {w} is over the width limit of {MAX_WIDTH}")
        elif key in max_sizes and isinstance(value, int) and value > max_sizes[key]:
            raise SchemaError(f"model_config.{key} = {value} is over the limit of {max_sizes[key]}")


def check_declared_weights(declared: Mapping[str, Sequence[int]], weight_shapes: Mapping[str, Sequence[int]]) -> None:
    """The weights a model_config declares against a safetensors header's: the total under the serving
    limit, the same names and the same shapes; SchemaError naming the first difference."""
    check_weight_total(declared)
    missing = sorted(set(declared) - set(weight_shapes))
    unexpected = sorted(set(weight_shapes) - set(declared))
    if missing or unexpected:
        raise SchemaError(f"model.safetensors does not match model_config: missing {missing[:3]}, "
                          f"unexpected {unexpected[:3]}")
    for k, shape in declared.items():
        if list(weight_shapes[k]) != list(shape):
            raise SchemaError(f"model.safetensors does not match model_config: {k} is "
                              f"{list(weight_shapes[k])} in the weights, {list(shape)} in model_config")


def weight_shapes(weights: str | Path) -> dict[str, list[int]]:
    """{tensor name: shape} from a safetensors file's header only (no tensor is read)."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(weights), framework="numpy") as f:
            return {k: list(f.get_slice(k).get_shape()) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise SchemaError(f"{Path(weights).name}: not a readable safetensors header ({exc})") from exc


def check_export(model_dir: str | Path, config: Mapping[str, Any]) -> None:
    """Before loading an exported model: its family's :meth:`~ServeFamily.check_model` against the
    safetensors header. SchemaError (or ContactkitError for an unknown family) naming why."""
    family = config.get("family")
    if not isinstance(family, str):
        raise SchemaError("config.json: family must be a string")
    model_config = config.get("model_config")
    if not isinstance(model_config, Mapping):
        raise SchemaError("config.json: model_config must be an object")
    from contactkit.serve.spec import WEIGHTS_FILE

    get_serve_family(family).check_model(model_config, weight_shapes(Path(model_dir) / WEIGHTS_FILE))


def register_serve_family(family: ServeFamily) -> ServeFamily:
    """Make ``family`` known under ``family.name``."""
    return SERVE_FAMILIES.register(family.name, family)


def get_serve_family(name: str) -> ServeFamily:
    """The serving adapter of family ``name``; ContactkitError naming the servable ones if none is registered."""
    return SERVE_FAMILIES.get(name)


def list_serve_families() -> list[str]:
    """Names of the families that can be exported and served."""
    return SERVE_FAMILIES.names()
