"""The torch half of serving ``contact_dynamics``: the robot-side predictor and what export traces.

:mod:`contactkit.serve.family_contact_dynamics` imports this module only when
torch is asked for (the torch backend, ``serve export``, the full model
check), so pulling an export and running its ONNX graphs never imports torch.
Needs the ``export`` extra (``serve`` plus torch).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from contactkit.errors import SchemaError
from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel
from contactkit.serve.families import ExportModule
from contactkit.serve import torch_models
from contactkit.serve.spec import tensor_spec

FAMILY = "contact_dynamics"
MODULES = ("encoder", "dynamics", "decoder")


def typed_config(model_config: Mapping[str, Any]) -> ContactDynamicsConfig:
    """``ContactDynamicsConfig`` from config.json's ``model_config`` (SchemaError naming the problem)."""
    return torch_models.typed_config(ContactDynamicsConfig, model_config, read=ContactDynamicsConfig.from_dict)


def declared_shapes(cfg: ContactDynamicsConfig) -> dict[str, list[int]]:
    """{tensor name: shape} of the model ``cfg`` declares (allocates nothing)."""
    return torch_models.declared_shapes(ContactDynamicsModel, cfg)


def build_model(cfg: ContactDynamicsConfig, state_dict: Mapping[str, Any]) -> ContactDynamicsModel:
    """The plain module in eval mode with ``state_dict`` loaded; SchemaError when they disagree."""
    return torch_models.build_model(ContactDynamicsModel, cfg, state_dict)


class _Encoder(nn.Module):
    def __init__(self, model: ContactDynamicsModel):
        super().__init__()
        self.model = model

    def forward(self, points, wrench_hist=None, prev_wrench=None, prev_action=None):
        return self.model.encode(points, wrench_hist, prev_wrench, prev_action)


class _Dynamics(nn.Module):
    def __init__(self, model: ContactDynamicsModel):
        super().__init__()
        self.model = model

    def forward(self, z, a):
        return self.model.step(z, a)


class _Decoder(nn.Module):
    def __init__(self, model: ContactDynamicsModel):
        super().__init__()
        self.model = model

    def forward(self, z):
        return self.model.decode(z)


def _as_tensor(x: Any, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


class ContactDynamicsPredictor:
    """Robot-side runtime of an exported contact-dynamics model.

    Implements the planning interface of :class:`contactkit.models.mppi.PlanningModel`
    (so ``MPPIController(load("spatula@production"))`` works) plus the three
    exported modules one by one. Inputs may be torch tensors or array-likes;
    results are torch tensors on the model's device. Everything runs under
    ``torch.no_grad``.

    Attributes: ``model`` (the plain nn.Module, eval mode), ``config`` (config.json),
    ``name`` / ``version`` (registry identity, None for a bare directory).
    """

    family = FAMILY
    batchable = True
    """Samples are independent along the batch axis: the service may run concurrent requests as one batch."""

    def __init__(self, model: ContactDynamicsModel, config: Mapping[str, Any],
                 name: str | None = None, version: int | None = None):
        self.model = model.eval()
        self.config = dict(config)
        self.name, self.version = name, version
        self.cfg: ContactDynamicsConfig = model.cfg

    # -- what MPPIController touches -------------------------------------------

    def eval(self) -> ContactDynamicsPredictor:
        self.model.eval()
        return self

    def parameters(self):
        return self.model.parameters()

    def buffers(self):
        return self.model.buffers()

    def to(self, device: str | torch.device) -> ContactDynamicsPredictor:
        self.model.to(device)
        return self

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    # -- e, f, d -----------------------------------------------------------------

    @torch.no_grad()
    def encode(self, points: Any, wrench_hist: Any = None, prev_wrench: Any = None,
               prev_action: Any = None) -> torch.Tensor:
        """z = e(v, h). points (B, P, 3) m in E; wrench_hist (B, H, 6) N, N·m in E -> (B, latent).

        prev_wrench, prev_action (B, 6): the step before, for a model with ``prev_step`` (None: held still)."""
        dev = self.device
        wh = None if wrench_hist is None or not self.cfg.uses_wrench else _as_tensor(wrench_hist, torch.float32, dev)
        return self.model.encode(_as_tensor(points, torch.float32, dev), wh, *self._prev(prev_wrench, prev_action))

    def _prev(self, prev_wrench: Any, prev_action: Any) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        dev = self.device
        return tuple(None if v is None else _as_tensor(v, torch.float32, dev) for v in (prev_wrench, prev_action))

    @torch.no_grad()
    def step(self, z: Any, a: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """z_next, delta_a = f(z, a). z (B, latent); a (B, 6) [m, rad] in E_t -> (B, latent), (B, 6)."""
        dev = self.device
        return self.model.step(_as_tensor(z, torch.float32, dev), _as_tensor(a, torch.float32, dev))

    @torch.no_grad()
    def decode(self, z: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """contact_logit (...), line (..., 2, 3) m in E_t, wrench (..., 6) N, N·m = d(z)."""
        return self.model.decode(_as_tensor(z, torch.float32, self.device))

    @staticmethod
    def contact_prob(contact_logit: torch.Tensor) -> torch.Tensor:
        """Likelihood of contact from a :meth:`decode` logit."""
        return torch.sigmoid(contact_logit)

    @torch.no_grad()
    def unroll(self, state: Any, actions: Any, X_WE0: Any = None) -> dict[str, torch.Tensor]:
        """Planning-interface unroll; see :meth:`ContactDynamicsModel.unroll` for the keys."""
        dev = self.device
        X = None if X_WE0 is None else _as_tensor(X_WE0, torch.float64, dev)
        return self.model.unroll(_as_tensor(state, torch.float32, dev), _as_tensor(actions, torch.float32, dev), X)

    @torch.no_grad()
    def rollout(self, points: Any, wrench_hist: Any, actions: Any, X_WE0: Any = None,
                prev_wrench: Any = None, prev_action: Any = None) -> dict[str, torch.Tensor]:
        """``unroll(encode(points, wrench_hist, prev_wrench, prev_action), actions, X_WE0)``; poses from
        identity without X_WE0."""
        dev = self.device
        wh = None if wrench_hist is None or not self.cfg.uses_wrench else _as_tensor(wrench_hist, torch.float32, dev)
        X = None if X_WE0 is None else _as_tensor(X_WE0, torch.float64, dev)
        return self.model.rollout(_as_tensor(points, torch.float32, dev), wh,
                                  _as_tensor(actions, torch.float32, dev), X, *self._prev(prev_wrench, prev_action))

    def planning_rollout(self):
        """The model's fused planning rollout (:meth:`ContactDynamicsModel.planning_rollout`), which
        ``MPPIController`` scores its samples with."""
        return self.model.planning_rollout()

    # -- the service's predict ---------------------------------------------------

    def run(self, module: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One service call: ``module`` in rollout | encoder | dynamics | decoder, validated inputs.

        Returns numpy arrays named as the module's output spec in config.json.
        """
        if module == "rollout":
            out = self.rollout(inputs["points"], inputs.get("wrench_hist"), inputs["actions"], inputs.get("X_WE0"),
                               inputs.get("prev_wrench"), inputs.get("prev_action"))
            keys = [s["name"] for s in self.config["predict"]["outputs"]]
            return {k: out[k].cpu().numpy() for k in keys}
        if module == "encoder":
            z = self.encode(inputs["points"], inputs.get("wrench_hist"), inputs.get("prev_wrench"),
                            inputs.get("prev_action"))
            return {"z": z.cpu().numpy()}
        if module == "dynamics":
            z_next, delta_a = self.step(inputs["z"], inputs["a"])
            return {"z_next": z_next.cpu().numpy(), "delta_a": delta_a.cpu().numpy()}
        if module == "decoder":
            logit, line, wrench = self.decode(inputs["z"])
            return {"contact_logit": logit.cpu().numpy(), "line": line.cpu().numpy(),
                    "wrench": wrench.cpu().numpy()}
        raise SchemaError(f"module: {module!r} is not one of rollout, {', '.join(MODULES)}")

    def __repr__(self) -> str:
        ident = f"{self.name}:{self.version}" if self.name else "(directory)"
        return f"ContactDynamicsPredictor({ident}, variant={self.cfg.variant}, latent={self.cfg.latent})"



def export_modules(obs: list[dict], model: ContactDynamicsModel) -> list[ExportModule]:
    """The three exported modules of ``model`` with their specs and random example inputs.

    obs: the encoder's input specs (:meth:`ContactDynamicsServe._obs_specs`)."""
    cfg = model.cfg
    L = cfg.state_dim  # the state z: the latent, and the table plane with table_state
    z_spec = lambda name, doc: tensor_spec(name, ["B", L], doc=doc)  # noqa: E731

    def obs_example(s):
        g = torch.Generator().manual_seed(int(s.get("seed", 0)))
        points = torch.randn(s["B"], s["P"], 3, generator=g) * 0.05
        if not cfg.uses_wrench:
            return (points,)
        hist = torch.randn(s["B"], cfg.n_wrench_hist, 6, generator=g) * 2.0
        if not cfg.prev_step:
            return points, hist
        return points, hist, hist[:, -1] + 0.5, torch.randn(s["B"], 6, generator=g) * 0.005

    def z_example(s):
        g = torch.Generator().manual_seed(int(s.get("seed", 0)) + 1)
        return (torch.randn(s["B"], L, generator=g),)

    def step_example(s):
        g = torch.Generator().manual_seed(int(s.get("seed", 0)) + 2)
        return torch.randn(s["B"], L, generator=g), torch.randn(s["B"], 6, generator=g) * 0.01

    return [
        ExportModule("encoder", _Encoder(model), obs, [z_spec("z", "latent state z_0")], obs_example),
        ExportModule(
            "dynamics", _Dynamics(model),
            [z_spec("z", "latent state z_t"),
             tensor_spec("a", ["B", 6], units="m, rad", frame="E_t",
                         doc="commanded action [translation, axis-angle]; X_WE(t) · T(a) is the command")],
            [z_spec("z_next", "latent state z_{t+1}"),
             tensor_spec("delta_a", ["B", 6], units="m, rad", frame="E_t · T(a_t)",
                         doc="predicted realised-motion offset Δa_{t+1} (zeros for no_offset)")],
            step_example),
        ExportModule(
            "decoder", _Decoder(model), [z_spec("z", "latent state")],
            [tensor_spec("contact_logit", ["B"], doc="logit of binary contact c_b (sigmoid = likelihood)"),
             tensor_spec("line", ["B", 2, 3], units="m", frame="E",
                         doc="contact line endpoints c_l in the step's end-effector frame"),
             tensor_spec("wrench", ["B", 6], units="N, N·m", frame="E", doc="contact wrench c_w")],
            z_example),
    ]
