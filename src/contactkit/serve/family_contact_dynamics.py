"""Serving the ``contact_dynamics`` family (thesis ch. III, 3.3): export, runtime, predict.

The MPPI contact-servoing controller (:mod:`contactkit.models.mppi`) encodes
the observation once and then unrolls K sampled action sequences, so the
family exports three modules, each to its own ONNX graph with a dynamic batch:

- ``encoder``: (points, wrench_hist) -> z            e(v_0, h_0)
  (a model trained with ``prev_step`` also takes prev_wrench and prev_action)
- ``dynamics``: (z, a) -> (z_next, delta_a)          f(z_t, a_t), offset included
- ``decoder``: z -> (contact_logit, line, wrench)    d(z)

All in SI (normalisation is inside the graphs). Two runtimes answer the same
``run(module, inputs)``: :class:`OnnxContactDynamicsRunner` (onnxruntime and
numpy only: what the robot PC and the service run with the ``serve`` extra) and
:class:`ContactDynamicsPredictor`, the ``encode`` / ``step`` / ``decode`` /
``unroll`` interface the MPPI controller plans with, over the plain torch module
(:mod:`contactkit.serve.family_contact_dynamics_torch`, the ``export`` extra).

This module imports no torch: everything that needs it imports the torch half
when called (build, export, the torch predictor, the full model check).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from contactkit.errors import SchemaError, require
from contactkit.serve.families import (MAX_WIDTH, ExportModule, ServeFamily, check_config_limits,
                                       check_declared_weights, check_weight_total, open_onnx_sessions,
                                       register_serve_family, torch_available)
from contactkit.serve.spec import tensor_spec

FAMILY = "contact_dynamics"
MODULES = ("encoder", "dynamics", "decoder")
VARIANTS = ("full", "no_offset", "vision_only")
"""``ContactDynamicsConfig.variant`` values (repeated here: the config lives in a torch module)."""


def _torch_half():
    """:mod:`contactkit.serve.family_contact_dynamics_torch`, or MissingExtraError naming the extra."""
    require("torch", "export")
    from contactkit.serve import family_contact_dynamics_torch

    return family_contact_dynamics_torch


def __getattr__(name: str) -> Any:
    # ContactDynamicsPredictor moved to the torch half; importing it from here still works (with torch).
    if name == "ContactDynamicsPredictor":
        return _torch_half().ContactDynamicsPredictor
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")



class OnnxContactDynamicsRunner:
    """The service's predict over the exported ONNX graphs (onnxruntime), no torch on the request path.

    About twice as fast as the torch module for one observation on one core
    (fewer per-op overheads), which is what a service pinned to a core needs.
    Same ``run(module, inputs)`` contract and ``config`` / ``name`` /
    ``version`` attributes as :class:`ContactDynamicsPredictor`; poses are
    propagated in float64 numpy (:mod:`contactkit.geometry.transforms`).
    Needs onnxruntime and numpy only: it never imports torch.
    """

    family = FAMILY
    batchable = True
    """Samples are independent along the batch axis: the service may run concurrent requests as one batch."""

    def __init__(self, model_dir, config: Mapping[str, Any], name: str | None = None,
                 version: int | None = None, threads: int = 1):
        self.config, self.name, self.version = dict(config), name, version
        # The typed ContactDynamicsConfig lives in a torch module; the rollout needs only the variant.
        variant = (self.config.get("model_config") or {}).get("variant", "full")
        if variant not in VARIANTS:
            raise SchemaError(f"model_config.variant: {variant!r} is not one of {VARIANTS}")
        self.variant = variant
        self.has_offset = variant != "no_offset"
        self.sessions, self._in = open_onnx_sessions(model_dir, self.config, MODULES, threads)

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

        if self.has_offset:  # both transforms in one call (numpy's per-call cost dominates at small B)
            both = T_of(np.stack([actions, delta_a]).astype(np.float64))
            step = both[0] @ both[1]
        else:
            step = T_of(actions.astype(np.float64))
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

    def __repr__(self) -> str:
        ident = f"{self.name}:{self.version}" if self.name else "(directory)"
        return f"OnnxContactDynamicsRunner({ident}, variant={self.variant})"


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

    def _check_limits(self, model_config) -> None:
        """Every width, depth and size of config.json's ``model_config`` against the serving limits
        (plain dict checks: no torch)."""
        check_config_limits(model_config, self.MAX_SIZES)
        variant = model_config.get("variant", "full")
        if variant not in VARIANTS:
            raise SchemaError(f"model_config.variant: {variant!r} is not one of {VARIANTS}")

    def _config(self, model_config):
        """The typed ``ContactDynamicsConfig`` (needs torch), every width and size checked against the
        serving limits first."""
        self._check_limits(model_config)
        return _torch_half().typed_config(model_config)

    def check_model(self, model_config, weight_shapes) -> None:
        """Limits, then the shapes of the model the config declares (built on the meta device: no
        memory) against the weights' header: names and shapes must match exactly.

        Without torch (the ``serve`` extra alone) only the limits and the weights' total are checked:
        nothing is then built from ``model_config`` (the ONNX graphs hold their own weights), and the
        declared shapes come from building the torch module."""
        check_weight_total(weight_shapes)
        if not torch_available():
            self._check_limits(model_config)
            return
        check_declared_weights(_torch_half().declared_shapes(self._config(model_config)), weight_shapes)

    def build(self, model_config, state_dict):
        half = _torch_half()
        self.check_model(model_config, {k: tuple(v.shape) for k, v in dict(state_dict).items()})
        return half.build_model(self._config(model_config), state_dict)

    def _obs_specs(self, cfg) -> list[dict]:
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

    def modules(self, model) -> list[ExportModule]:
        return _torch_half().export_modules(self._obs_specs(model.cfg), model)

    def predict_spec(self, model) -> dict[str, list[dict]]:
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

    def predictor(self, model, config, name=None, version=None):
        return _torch_half().ContactDynamicsPredictor(model, config, name=name, version=version)

    def onnx_runner(self, model_dir, config, name=None, version=None) -> OnnxContactDynamicsRunner:
        return OnnxContactDynamicsRunner(model_dir, config, name=name, version=version)


SERVE_FAMILY = register_serve_family(ContactDynamicsServe())
