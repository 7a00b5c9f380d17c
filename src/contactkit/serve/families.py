"""Model families as the serving side knows them: export, load and predict by name.

This is the serve-side twin of :mod:`contactkit.train.registry`, kept apart
because that one imports Lightning and the robot PC does not install it. A
family here says how to rebuild its plain ``nn.Module`` from config.json and
safetensors, which modules its online algorithm calls (each exported to ONNX
and parity-checked), and how to answer a service ``predict`` call.

Families register lazily by name; :func:`get_serve_family` imports the module
that registers the one asked for.

Adding a family (``ndcf``, thesis ch. IV, is the next one): write
``contactkit/serve/family_ndcf.py`` with a :class:`ServeFamily` subclass whose
:meth:`~ServeFamily.modules` returns the field networks (decoder of the
deformation field and of the contact field, each with its inputs) and whose
predictor offers what the estimator calls (latent inference, field queries);
then add ``"ndcf": "contactkit.serve.family_ndcf"`` to ``_LAZY`` below. Export,
registry, service and :func:`contactkit.serve.load` need no change.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Mapping
from typing import Any

from contactkit.errors import ContactkitError

# name -> module that registers it on import. ndcf: see the module docstring.
_LAZY: dict[str, str] = {
    "contact_dynamics": "contactkit.serve.family_contact_dynamics",
}
_FAMILIES: dict[str, ServeFamily] = {}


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

    def build(self, model_config: Mapping[str, Any], state_dict: Mapping[str, Any]):
        """Plain nn.Module in eval mode from config.json's ``model_config`` and the weights."""
        raise NotImplementedError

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
        without one are served by :meth:`predictor`'s ``run``.
        """
        raise NotImplementedError


def register_serve_family(family: ServeFamily) -> ServeFamily:
    """Make ``family`` known under ``family.name``."""
    _FAMILIES[family.name] = family
    return family


def get_serve_family(name: str) -> ServeFamily:
    """The serving adapter of family ``name``; ContactkitError if none is registered."""
    if name not in _FAMILIES and name in _LAZY:
        importlib.import_module(_LAZY[name])
    if name not in _FAMILIES:
        raise ContactkitError(f"model family {name!r} cannot be served yet; servable: "
                              f"{', '.join(list_serve_families())}")
    return _FAMILIES[name]


def list_serve_families() -> list[str]:
    """Names of the families that can be exported and served."""
    return sorted(set(_FAMILIES) | set(_LAZY))
