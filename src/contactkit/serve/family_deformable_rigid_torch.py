"""The torch half of serving ``deformable_rigid``: the torch predictor and what export traces.

:mod:`contactkit.serve.family_deformable_rigid` imports this module only when torch is asked for (the
torch backend, ``serve export``, the full model check), so pulling an export and running its ONNX graphs
never imports torch. Needs the ``export`` extra (``serve`` plus torch).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from contactkit.errors import SchemaError
from contactkit.models.deformable_rigid import (DeformableRigidConfig, DeformableRigidModel,
                                                commanded_wrist_poses, compose_block_poses)
from contactkit.serve.families import ExportModule
from contactkit.serve.family_deformable_rigid import FAMILY, MODULES, check_rollout_inputs, extra_work, table_forces
from contactkit.serve import torch_models
from contactkit.serve.spec import tensor_spec


def typed_config(model_config: Mapping[str, Any]) -> DeformableRigidConfig:
    """``DeformableRigidConfig`` from config.json's ``model_config`` (SchemaError naming the problem)."""
    return torch_models.typed_config(DeformableRigidConfig, model_config)


def declared_shapes(cfg: DeformableRigidConfig) -> dict[str, list[int]]:
    """{tensor name: shape} of the model ``cfg`` declares (allocates nothing)."""
    return torch_models.declared_shapes(DeformableRigidModel, cfg)


def build_model(cfg: DeformableRigidConfig, state_dict: Mapping[str, Any]) -> DeformableRigidModel:
    """The plain module in eval mode with ``state_dict`` loaded; SchemaError when they disagree."""
    return torch_models.build_model(DeformableRigidModel, cfg, state_dict)


class _Encoder(nn.Module):
    def __init__(self, model: DeformableRigidModel):
        super().__init__()
        self.model = model

    def forward(self, tool_points, object_vertices, mass, friction, gravity):
        return self.model.encode(tool_points, object_vertices, mass, friction, gravity)


class _Dynamics(nn.Module):
    def __init__(self, model: DeformableRigidModel):
        super().__init__()
        self.model = model

    def forward(self, latent, a):
        return self.model.step(latent, a)


class _Heads(nn.Module):
    def __init__(self, model: DeformableRigidModel):
        super().__init__()
        self.model = model

    def forward(self, latent):
        p, f = self.model.tool(latent)
        if self.model.env_head is None:
            return self.model.motion(latent), p, f
        return self.model.motion(latent), p, f, self.model.env_forces(latent)


def _as_tensor(x: Any, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


class DeformableRigidPredictor:
    """Robot-side runtime of an exported deformable-rigid model over the plain torch module.

    ``encode`` / ``step`` / ``heads`` / ``rollout`` on torch tensors or array-likes (results: torch tensors;
    the rollout's poses and QP results as numpy), and the service's ``run(module, inputs)``. Everything
    runs under ``torch.no_grad``. Attributes: ``model``, ``config`` (config.json), ``name`` / ``version``.
    """

    family = FAMILY
    batchable = True
    extra_work = staticmethod(extra_work)

    def __init__(self, model: DeformableRigidModel, config: Mapping[str, Any],
                 name: str | None = None, version: int | None = None):
        self.model = model.eval()
        self.config = dict(config)
        self.name, self.version = name, version
        self.cfg: DeformableRigidConfig = model.cfg

    def to(self, device: str | torch.device) -> DeformableRigidPredictor:
        self.model.to(device)
        return self

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @torch.no_grad()
    def encode(self, tool_points: Any, object_vertices: Any, mass: Any, friction: Any, gravity: Any) -> torch.Tensor:
        """l_0 = E(...): (B, P, 3), (B, V, 4), (B,), (B,), (B, 3), SI in E -> (B, latent)."""
        dev, f = self.device, torch.float32
        return self.model.encode(_as_tensor(tool_points, f, dev), _as_tensor(object_vertices, f, dev),
                                 _as_tensor(mass, f, dev), _as_tensor(friction, f, dev), _as_tensor(gravity, f, dev))

    @torch.no_grad()
    def step(self, latent: Any, a: Any) -> torch.Tensor:
        """l_{t+1} = D(l_t, a_t): (B, latent), (B, 6) [m, rad] in E_t -> (B, latent)."""
        dev = self.device
        return self.model.step(_as_tensor(latent, torch.float32, dev), _as_tensor(a, torch.float32, dev))

    @torch.no_grad()
    def heads(self, latent: Any) -> dict[str, torch.Tensor]:
        """M and T (and the env=mlp head) of a latent (..., L): delta_q, tool_point, tool_force[, env_forces]."""
        out = _Heads(self.model)(_as_tensor(latent, torch.float32, self.device))
        names = [s["name"] for s in self.config["modules"]["heads"]["outputs"]]
        return dict(zip(names, out))

    @torch.no_grad()
    def rollout(self, inputs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The ``rollout`` predict in torch (the predict spec's inputs, numpy or torch) -> numpy outputs.

        The same computation as the ONNX runner's, with the model's own pose composition
        (:func:`~contactkit.models.deformable_rigid.compose_block_poses`) and the same QP."""
        arrays = {k: (v.cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)) for k, v in inputs.items()
                  if v is not None}
        check_rollout_inputs(arrays)
        l0 = self.encode(arrays["tool_points"], arrays["object_vertices"], arrays["mass"], arrays["friction"],
                         arrays["gravity"])
        actions = _as_tensor(arrays["actions"], torch.float32, self.device)
        pred = self.model.rollout(l0, actions)
        X_WE = commanded_wrist_poses(torch.as_tensor(arrays["X_WE0"], dtype=torch.float64), actions.cpu())
        X_WB = compose_block_poses(torch.as_tensor(arrays["X_WB0"], dtype=torch.float64), X_WE,
                                   pred["delta_q"].cpu())
        out = {k: pred[k].cpu().numpy() for k in ("delta_q", "tool_point", "tool_force", "env_forces") if k in pred}
        out.update(X_WE=X_WE.numpy(), X_WB=X_WB.numpy())
        out.update(table_forces(out["X_WE"], out["X_WB"], out["tool_point"], out["tool_force"], arrays))
        return {k: out[k] for k in (s["name"] for s in self.config["predict"]["outputs"])}

    def run(self, module: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One service call: ``module`` in rollout | encoder | dynamics | heads, validated inputs."""
        if module == "rollout":
            return self.rollout(inputs)
        if module == "encoder":
            return {"latent": self.encode(inputs["tool_points"], inputs["object_vertices"], inputs["mass"],
                                          inputs["friction"], inputs["gravity"]).cpu().numpy()}
        if module == "dynamics":
            return {"latent_next": self.step(inputs["latent"], inputs["a"]).cpu().numpy()}
        if module == "heads":
            return {k: v.cpu().numpy() for k, v in self.heads(inputs["latent"]).items()}
        raise SchemaError(f"module: {module!r} is not one of rollout, {', '.join(MODULES)}")

    def __repr__(self) -> str:
        ident = f"{self.name}:{self.version}" if self.name else "(directory)"
        return f"DeformableRigidPredictor({ident}, env={self.cfg.env}, latent={self.cfg.latent})"


def export_modules(obs: list[dict], model: DeformableRigidModel) -> list[ExportModule]:
    """The three exported modules of ``model`` with their specs and random SI example inputs.

    The vertex count of the examples follows the seed (6 traced, 10 checked), so a vertex count baked into
    a graph fails the export's parity check."""
    cfg = model.cfg
    L = cfg.latent
    l_spec = lambda name, doc: tensor_spec(name, ["B", L], doc=doc)  # noqa: E731

    def obs_example(s):
        seed = int(s.get("seed", 0))
        g = torch.Generator().manual_seed(seed)
        B, V = s["B"], int(s.get("V", 6 + 4 * seed))
        points = torch.randn(B, s["P"], 3, generator=g) * 0.02 + torch.tensor([0.0, 0.0, 0.03])
        verts = torch.cat([torch.randn(B, V, 3, generator=g) * 0.05,
                           (torch.rand(B, V, 1, generator=g) < 0.3).float()], -1)
        mass = 0.3 + 0.13 * torch.rand(B, generator=g)
        friction = 0.2 + 0.6 * torch.rand(B, generator=g)
        down = torch.nn.functional.normalize(torch.randn(B, 3, generator=g), dim=-1)
        return points, verts, mass, friction, 9.81 * mass[:, None] * down

    def latent_example(s):
        g = torch.Generator().manual_seed(int(s.get("seed", 0)) + 1)
        return (torch.randn(s["B"], L, generator=g),)

    def step_example(s):
        g = torch.Generator().manual_seed(int(s.get("seed", 0)) + 2)
        return torch.randn(s["B"], L, generator=g), torch.randn(s["B"], 6, generator=g) * 0.004

    heads_out = [
        tensor_spec("delta_q", ["B", 6], units="m, rad", frame="E_{t-1}",
                    doc="block motion of the transition into this latent's step (Eq. 5.2; meaningless for l_0)"),
        tensor_spec("tool_point", ["B", 3], units="m", frame="E_t", doc="tool contact point p_tool (Eq. 5.3)"),
        tensor_spec("tool_force", ["B", 3], units="N", frame="E_t", doc="tool force f_tool on the block (Eq. 5.3)"),
    ]
    if cfg.env == "mlp":
        heads_out.append(tensor_spec("env_forces", ["B", cfg.max_vertices, 3], units="N", frame="E_t",
                                     doc="env=mlp: table force per candidate vertex"))
    return [
        ExportModule("encoder", _Encoder(model), obs, [l_spec("latent", "latent l_0")], obs_example),
        ExportModule(
            "dynamics", _Dynamics(model),
            [l_spec("latent", "latent l_t"),
             tensor_spec("a", ["B", 6], units="m, rad", frame="E_t",
                         doc="commanded wrist motion [translation, axis-angle]: X_WE(t+1) = X_WE(t) T(a)")],
            [l_spec("latent_next", "latent l_{t+1} (Eq. 5.1)")], step_example),
        ExportModule("heads", _Heads(model), [l_spec("latent", "latent l_t")], heads_out, latent_example),
    ]
