"""Serving the ``contact_dynamics`` family (thesis ch. III, 3.3): export, runtime, predict.

The MPPI contact-servoing controller (:mod:`contactkit.models.mppi`) encodes
the observation once and then unrolls K sampled action sequences, so the
family exports three modules, each to its own ONNX graph with a dynamic batch:

- ``encoder``: (points, wrench_hist) -> z            e(v_0, h_0)
  (a model trained with ``prev_step`` also takes prev_wrench and prev_action)
- ``dynamics``: (z, a) -> (z_next, delta_a)          f(z_t, a_t), offset included
- ``decoder``: z -> (contact_logit, line, wrench)    d(z)

All in SI (normalisation is inside the graphs). :class:`ContactDynamicsPredictor`
is the robot-side runtime: the ``encode`` / ``step`` / ``decode`` / ``unroll``
interface the controller plans with, over the plain torch module.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from contactkit.errors import SchemaError
from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel
from contactkit.serve.families import (MAX_DEPTH, MAX_WIDTH, ExportModule, ServeFamily, check_weight_total,
                                       register_serve_family)
from contactkit.serve.spec import tensor_spec

FAMILY = "contact_dynamics"
MODULES = ("encoder", "dynamics", "decoder")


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


class OnnxContactDynamicsRunner:
    """The service's predict over the exported ONNX graphs (onnxruntime), no torch on the request path.

    About twice as fast as the torch module for one observation on one core
    (fewer per-op overheads), which is what a service pinned to a core needs.
    Same ``run(module, inputs)`` contract and ``config`` / ``name`` /
    ``version`` attributes as :class:`ContactDynamicsPredictor`; poses are
    propagated in float64 numpy (:mod:`contactkit.geometry.transforms`).
    """

    family = FAMILY
    batchable = True
    """Samples are independent along the batch axis: the service may run concurrent requests as one batch."""

    def __init__(self, model_dir, config: Mapping[str, Any], name: str | None = None,
                 version: int | None = None, threads: int = 1):
        import onnxruntime as ort

        self.config, self.name, self.version = dict(config), name, version
        self.cfg = ContactDynamicsConfig.from_dict(self.config["model_config"])
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        self.sessions = {}
        for module in MODULES:
            rel = self.config["modules"][module].get("onnx")
            if rel is None:
                raise SchemaError(f"{model_dir}: module {module} has no ONNX graph; export without --no-onnx")
            self.sessions[module] = ort.InferenceSession(f"{model_dir}/{rel}", opts,
                                                         providers=["CPUExecutionProvider"])
        self._in = {m: [s["name"] for s in self.config["modules"][m]["inputs"]] for m in MODULES}

    def _call(self, module: str, inputs: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        return self.sessions[module].run(None, {k: inputs[k] for k in self._in[module]})

    def run(self, module: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One service call, as :meth:`ContactDynamicsPredictor.run`."""
        from contactkit.geometry.transforms import axis_angle_to_matrix, transform_points

        if module in MODULES:
            names = [s["name"] for s in self.config["modules"][module]["outputs"]]
            return dict(zip(names, self._call(module, inputs)))
        if module != "rollout":
            raise SchemaError(f"module: {module!r} is not one of rollout, {', '.join(MODULES)}")
        actions = inputs["actions"]
        B, T = actions.shape[:2]
        (z,) = self._call("encoder", inputs)
        zs, deltas = [z], []
        for t in range(T):
            z, delta = self._call("dynamics", {"z": z, "a": np.ascontiguousarray(actions[:, t])})
            zs.append(z)
            deltas.append(delta)
        Z = np.stack(zs, 1)
        logit, line, wrench = self._call("decoder", {"z": Z.reshape(B * (T + 1), -1)})
        logit, line, wrench = logit.reshape(B, T + 1), line.reshape(B, T + 1, 2, 3), wrench.reshape(B, T + 1, 6)
        delta_a = np.stack(deltas, 1) if deltas else np.zeros_like(actions)

        def T_of(a):  # the 3.3.1 action transform: rotation exp(w^), translation v
            X = np.zeros(a.shape[:-1] + (4, 4))
            X[..., :3, :3] = axis_angle_to_matrix(a[..., 3:])
            X[..., :3, 3] = a[..., :3]
            X[..., 3, 3] = 1.0
            return X

        step = T_of(actions.astype(np.float64))
        if self.cfg.has_offset:
            step = step @ T_of(delta_a.astype(np.float64))
        X_WE0 = inputs.get("X_WE0")
        poses = [np.broadcast_to(np.eye(4), (B, 4, 4)) if X_WE0 is None else X_WE0.astype(np.float64)]
        for t in range(T):
            poses.append(poses[-1] @ step[:, t])
        X_WE = np.stack(poses, 1)
        with np.errstate(over="ignore"):  # a logit of -1e30 is probability 0, not a warning per request
            prob = 1.0 / (1.0 + np.exp(-logit))
        out = {"contact_prob": prob, "contact_logit": logit, "line": line,
               "wrench": wrench, "delta_a": delta_a, "X_WE": X_WE,
               "line_W": transform_points(X_WE[:, :, None], line.astype(np.float64))}
        keys = [s["name"] for s in self.config["predict"]["outputs"]]
        return {k: out[k] for k in keys}


class ContactDynamicsServe(ServeFamily):
    """Serving adapter of the chapter III contact-feature dynamics family."""

    name = FAMILY
    intended_use = (
        "Predicts how the contact between a deforming tool and a flat surface evolves under "
        "commanded end-effector motions (thesis ch. III), for MPPI contact servoing "
        "(`contactkit.models.mppi.MPPIController`) on the robot PC. Inputs are the tool cloud and "
        "wrench history in the current end-effector frame, in SI units. Trust it only for the tool, "
        "surface and motion range of its training data (see the data manifest hash): it has not "
        "seen other tools, and its contact line is meaningful only when the contact likelihood is "
        "above the planner's threshold.")

    # Sizes a served config may declare (far above the thesis model: widths 256, 512 points, latent 128).
    MAX_SIZES = {"n_points": 65536, "n_wrench_hist": 1024, "latent": MAX_WIDTH, "wrench_embed": MAX_WIDTH,
                 "action_embed": MAX_WIDTH, "tool_keypoints": 1024}

    def _config(self, model_config) -> ContactDynamicsConfig:
        """The typed config, every width and size checked against the serving limits first."""
        if not isinstance(model_config, Mapping):
            raise SchemaError("model_config: must be an object")
        for key, value in model_config.items():
            if isinstance(value, list):
                if len(value) > MAX_DEPTH:
                    raise SchemaError(f"model_config.{key}: {len(value)} layers, over the limit of {MAX_DEPTH}")
                for i, w in enumerate(value):
                    if isinstance(w, int) and w > MAX_WIDTH:
                        raise SchemaError(f"model_config.{key}[{i}] = {w} is over the width limit of {MAX_WIDTH}")
            elif key in self.MAX_SIZES and isinstance(value, int) and value > self.MAX_SIZES[key]:
                raise SchemaError(f"model_config.{key} = {value} is over the limit of {self.MAX_SIZES[key]}")
        try:
            return ContactDynamicsConfig.from_dict(dict(model_config))
        except SchemaError as exc:
            raise SchemaError(f"model_config: {exc}") from exc
        except (TypeError, ValueError) as exc:
            raise SchemaError(f"model_config: not a ContactDynamicsConfig ({exc})") from exc

    def check_model(self, model_config, weight_shapes) -> None:
        """Limits, then the shapes of the model the config declares (built on the meta device: no
        memory) against the weights' header: names and shapes must match exactly."""
        check_weight_total(weight_shapes)
        cfg = self._config(model_config)
        with torch.device("meta"):
            declared = {k: list(v.shape) for k, v in ContactDynamicsModel(cfg).state_dict().items()}
        check_weight_total(declared)
        missing = sorted(set(declared) - set(weight_shapes))
        unexpected = sorted(set(weight_shapes) - set(declared))
        if missing or unexpected:
            raise SchemaError(f"model.safetensors does not match model_config: missing {missing[:3]}, "
                              f"unexpected {unexpected[:3]}")
        for k, shape in declared.items():
            if list(weight_shapes[k]) != shape:
                raise SchemaError(f"model.safetensors does not match model_config: {k} is "
                                  f"{list(weight_shapes[k])} in the weights, {shape} in model_config")

    def build(self, model_config, state_dict):
        self.check_model(model_config, {k: tuple(v.shape) for k, v in dict(state_dict).items()})
        model = ContactDynamicsModel(self._config(model_config))
        missing, unexpected = model.load_state_dict(dict(state_dict), strict=False)
        if missing or unexpected:
            raise SchemaError(f"model.safetensors does not match model_config: missing {sorted(missing)[:3]}, "
                              f"unexpected {sorted(unexpected)[:3]}")
        return model.eval()

    def _obs_specs(self, cfg: ContactDynamicsConfig) -> list[dict]:
        specs = [tensor_spec("points", ["B", "P", 3], units="m", frame="E",
                             doc="tool point cloud in the current end-effector frame (clipped around E)")]
        if cfg.uses_wrench:
            specs.append(tensor_spec("wrench_hist", ["B", cfg.n_wrench_hist, 6], units="N, N·m", frame="E",
                                     doc="last H wrenches [fx fy fz tx ty tz] on the tool, oldest first"))
            if cfg.prev_step:
                specs.append(tensor_spec("prev_wrench", ["B", 6], units="N, N·m", frame="E",
                                         doc="newest wrench before the previous command "
                                             "(at rest: wrench_hist's newest)"))
                specs.append(tensor_spec("prev_action", ["B", 6], units="m, rad", frame="E",
                                         doc="the previous commanded motion a_{t-1} (at rest: zeros)"))
        return specs

    def modules(self, model: ContactDynamicsModel) -> list[ExportModule]:
        cfg = model.cfg
        L = cfg.state_dim  # the state z: the latent, and the table plane with table_state
        obs = self._obs_specs(cfg)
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

    def predict_spec(self, model: ContactDynamicsModel) -> dict[str, list[dict]]:
        cfg = model.cfg
        inputs = self._obs_specs(cfg) + [
            tensor_spec("actions", ["B", "T", 6], units="m, rad", frame="E_t",
                        doc="commanded action sequence a_0..a_{T-1}"),
            tensor_spec("X_WE0", ["B", 4, 4], dtype="float64", frame="W", optional=True,
                        doc="current end-effector pose; without it poses and line_W are in E_0"),
        ]
        outputs = [
            tensor_spec("contact_prob", ["B", "T+1"], doc="contact likelihood per step"),
            tensor_spec("contact_logit", ["B", "T+1"], doc="its logit"),
            tensor_spec("line", ["B", "T+1", 2, 3], units="m", frame="E_t", doc="contact line in each step's frame"),
            tensor_spec("wrench", ["B", "T+1", 6], units="N, N·m", frame="E_t", doc="contact wrench per step"),
            tensor_spec("delta_a", ["B", "T", 6], units="m, rad", doc="predicted action offsets"),
            tensor_spec("X_WE", ["B", "T+1", 4, 4], dtype="float64", frame="W", doc="propagated poses"),
            tensor_spec("line_W", ["B", "T+1", 2, 3], dtype="float64", units="m", frame="W",
                        doc="contact line in W after pose propagation"),
        ]
        return {"inputs": inputs, "outputs": outputs}

    def predictor(self, model, config, name=None, version=None) -> ContactDynamicsPredictor:
        return ContactDynamicsPredictor(model, config, name=name, version=version)

    def onnx_runner(self, model_dir, config, name=None, version=None) -> OnnxContactDynamicsRunner:
        return OnnxContactDynamicsRunner(model_dir, config, name=name, version=version)


register_serve_family(ContactDynamicsServe())
