"""The torch half of serving the tactile families: the torch predictor and what export traces.

:mod:`contactkit.serve.family_tactile` imports this module only when torch is asked for (the torch backend,
``serve export``, the full model check). Needs the ``export`` extra (``serve`` plus torch).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from contactkit.errors import SchemaError
from contactkit.models.tactile import TactileDepthConfig, TactileDepthUNet, TactileGraspCNN, TactileGraspConfig
from contactkit.serve import torch_models
from contactkit.serve.families import ExportModule
from contactkit.serve.family_tactile import FAMILIES, check_predict_inputs, finish_predict, grasp_image_specs, image_spec
from contactkit.serve.spec import tensor_spec


def _classes(family: str):
    return (TactileDepthConfig, TactileDepthUNet) if family == "tactile_depth" else (TactileGraspConfig, TactileGraspCNN)


def typed_config(family: str, model_config: Mapping[str, Any]):
    return torch_models.typed_config(_classes(family)[0], model_config)


def declared_shapes(family: str, cfg) -> dict[str, list[int]]:
    return torch_models.declared_shapes(_classes(family)[1], cfg)


def build_model(family: str, cfg, state_dict: Mapping[str, Any]):
    return torch_models.build_model(_classes(family)[1], cfg, state_dict)


class _Wrench(nn.Module):
    """w, ‖w‖_Σ and ‖w‖_Σ − ε in one graph."""

    def __init__(self, model: TactileGraspCNN):
        super().__init__()
        self.model = model

    def forward(self, image_left, image_right, reference_left, reference_right, start_left=None, start_right=None):
        w = self.model(image_left, image_right, reference_left, reference_right, start_left, start_right)
        n = self.model.wrench_norm(w)
        return w, n, n - self.model.flag_eps


def _net(family: str, model) -> nn.Module:
    return _Wrench(model) if family == "tactile_wrench" else model


def export_modules(family: str, model) -> list[ExportModule]:
    """The family's one exported module, with random uint8 example frames (the batch size follows ``sizes``)."""
    W, H = model.cfg.image_size
    name = FAMILIES[family][0]
    if family == "tactile_depth":
        inputs = [image_spec("image", W, H, "the tactile frame"),
                  image_spec("reference", W, H, "the sensor's reference frame (no contact)")]
        outputs = [tensor_spec("depth", ["B", H, W], units="m", frame="G", doc="indentation along -z_G (>= 0)")]
    else:
        inputs = grasp_image_specs(model.cfg.to_dict(), W, H)
        if family == "tactile_displacement":
            outputs = [tensor_spec("delta", ["B", 6], units="rad, m", frame="P", doc="δ_t [axis-angle, translation]")]
        else:
            outputs = [tensor_spec("wrench", ["B", 6], units="N, N*m", frame="P", doc="grasp wrench [f, tau]"),
                       tensor_spec("wrench_norm", ["B"], doc="‖w‖_Σ"),
                       tensor_spec("contact_margin", ["B"], doc="‖w‖_Σ − ε: the contact flag where > 0")]

    def example(s):
        g = torch.Generator().manual_seed(int(s.get("seed", 0)))
        base = torch.randint(0, 256, (s["B"], H, W, 3), generator=g, dtype=torch.uint8)
        frames = [base]
        for _ in inputs[1:]:  # the other frames differ from the first by a little, as a sensor's do
            noise = torch.randint(-20, 21, (s["B"], H, W, 3), generator=g)
            frames.append((base.int() + noise).clamp(0, 255).to(torch.uint8))
        return tuple(frames)

    return [ExportModule(name, _net(family, model).eval(), inputs, outputs, example)]


class TactilePredictor:
    """Robot-side runtime of an exported tactile model over the plain torch module: the service's
    ``run(module, inputs)`` on numpy arrays (the same outputs as :class:`OnnxTactileRunner`)."""

    def __init__(self, family: str, model, config: Mapping[str, Any], name: str | None = None,
                 version: int | None = None):
        self.family, self.model = family, model.eval()
        self.config = dict(config)
        self.name, self.version = name, version
        self.module = FAMILIES[family][0]
        self.batchable = family != "tactile_depth"
        self._net = _net(family, self.model)
        self._in = [s["name"] for s in self.config["modules"][self.module]["inputs"]]
        self._out = [s["name"] for s in self.config["modules"][self.module]["outputs"]]

    @torch.no_grad()
    def net(self, inputs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        dev = next(self.model.parameters()).device
        args = [torch.as_tensor(np.asarray(inputs[k]), device=dev) for k in self._in]
        out = self._net(*args)
        out = out if isinstance(out, tuple) else (out,)
        return {k: v.cpu().numpy() for k, v in zip(self._out, out)}

    def run(self, module: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        if module == self.module:
            return self.net(inputs)
        if module != "rollout":
            raise SchemaError(f"module: {module!r} is not one of rollout, {self.module}")
        check_predict_inputs(self.family, inputs)
        return finish_predict(self.family, self.config, inputs, self.net(inputs))

    def __repr__(self) -> str:
        ident = f"{self.name}:{self.version}" if self.name else "(directory)"
        return f"TactilePredictor({ident}, family={self.family})"
