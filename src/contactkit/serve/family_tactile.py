"""Serving the chapter VI tactile families (thesis 6.3.1): ``tactile_depth``, ``tactile_displacement`` and
``tactile_wrench`` (docs/tactile.md, "Serving").

Each exports one network to ONNX, with a dynamic batch and the image size fixed at the model's
``image_size`` (a frame of another size is refused at predict time, naming the field):

- ``tactile_depth`` — ``depth_net``: (image, reference) uint8 (B, H, W, 3) -> depth (B, H, W) m;
- ``tactile_displacement`` — ``displacement_net``: (image_left, image_right, reference_left, reference_right)
  -> delta (B, 6) ``[ω, v]`` in P;
- ``tactile_wrench`` — ``wrench_net``: the same images -> wrench (B, 6) ``[f, τ]`` in P, ``wrench_norm``
  ``‖w‖_Σ`` (B,) and ``contact_margin`` ``‖w‖_Σ − ε`` (B,) (Σ and ε chosen on val, inside the graph).

The default predict (the service's ``rollout`` call) adds what the online estimator reads, in numpy:
the tactile cloud P^T (contact pixels de-projected with the calibration given in the request: ``points``
(N, 3) in P and ``points_sample`` (N,), which request sample each point is of; a frame without contact
adds no point, so a batch without contact answers an empty cloud), δ as a 4x4 pose, and the contact flag
``b_t``. Two runtimes answer the same ``run(module, inputs)``: :class:`OnnxTactileRunner` (onnxruntime
and numpy only: the robot PC) and the torch predictor of :mod:`contactkit.serve.family_tactile_torch`.

This module imports no torch.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from contactkit.errors import SchemaError, require
from contactkit.models.tactile_inputs import grasp_inputs
from contactkit.serve.families import (ExportModule, ServeFamily, check_config_limits, check_declared_weights,
                                       check_weight_total, open_onnx_sessions, register_serve_family,
                                       torch_available)
from contactkit.serve.spec import tensor_spec

#: family -> (its one exported module, the TactileGraspCNN target or "" for the depth U-Net)
FAMILIES = {"tactile_depth": ("depth_net", ""), "tactile_displacement": ("displacement_net", "delta"),
            "tactile_wrench": ("wrench_net", "wrench")}
TARGETS = {"delta": "tactile_displacement", "wrench": "tactile_wrench"}
"""``TactileGraspConfig.target`` values (repeated here: the config lives in a torch module)."""
PREDICT_LIMITS = {"B": 64}
"""Most frames (or frame pairs) in one predict call."""
MAX_IMAGE_SIDE = 2048
"""Largest image width or height a model config may declare."""
_GRASP_DOCS = {"image": "the tactile frame", "reference": "the sensor's reference frame (frame 0, no contact)",
               "start": "the sensor's frame at the grasp's first grasped frame (g_0 of δ_t)"}


def grasp_image_specs(model_config: Mapping[str, Any], W: int, H: int) -> list[dict]:
    return [image_spec(n, W, H, f"{n.split('_')[1]}: {_GRASP_DOCS[n.split('_')[0]]}")
            for n in grasp_inputs(model_config)]


def _torch_half():
    """:mod:`contactkit.serve.family_tactile_torch`, or MissingExtraError naming the extra."""
    require("torch", "export")
    from contactkit.serve import family_tactile_torch

    return family_tactile_torch


def image_size(model_config: Mapping[str, Any]) -> tuple[int, int]:
    """[W, H] of ``model_config`` (SchemaError unless two ints in 1..MAX_IMAGE_SIDE)."""
    size = model_config.get("image_size")
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and 1 <= s <= MAX_IMAGE_SIDE for s in size)):
        raise SchemaError(f"model_config.image_size: need [width, height] in 1..{MAX_IMAGE_SIDE}, got {size!r}")
    return int(size[0]), int(size[1])


def image_spec(name: str, W: int, H: int, doc: str) -> dict:
    return tensor_spec(name, ["B", H, W, 3], dtype="uint8", doc=f"{doc} (RGB, {W}x{H})")


# --------------------------------------------------------------------------- the numpy half of predict


def check_calibration(inputs: Mapping[str, np.ndarray]) -> None:
    """SchemaError for calibration values the shapes do not catch: X_PG rigid, gel sizes > 0, unit and
    orthogonal image axes."""
    X = inputs["X_PG"].astype(np.float64)
    R = X[:, :3, :3]
    if not (np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-6) and np.allclose(X[:, 3], [0, 0, 0, 1])
            and (np.linalg.det(R) > 0).all()):
        raise SchemaError("X_PG: not a rigid transform (rotation and last row [0, 0, 0, 1])")
    if not (inputs["gel_size_m"] > 0).all():
        raise SchemaError("gel_size_m: must be > 0 m")
    ax = inputs["image_axes_G"].astype(np.float64)
    if not (np.allclose(np.linalg.norm(ax, axis=-1), 1.0, atol=1e-4)
            and np.allclose((ax[:, 0] * ax[:, 1]).sum(-1), 0.0, atol=1e-4)):
        raise SchemaError("image_axes_G: u and v must be orthogonal unit vectors")


def deproject(depth: np.ndarray, X_PG: np.ndarray, gel_size_m: np.ndarray, image_axes_G: np.ndarray,
              threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """The tactile cloud of a batch: contact pixels (depth > threshold) at ``pixel − d z_G``, moved into P.

    depth (B, H, W) m; X_PG (B, 4, 4); gel_size_m (B, 2); image_axes_G (B, 2, 3). Returns points (N, 3)
    float64 in P and points_sample (N,) int64, in sample then row-major pixel order (as
    :func:`contactkit.models.tactile.deproject`)."""
    B, H, W = depth.shape
    u = (np.arange(W) + 0.5) / W - 0.5
    v = (np.arange(H) + 0.5) / H - 0.5
    gs, ax = gel_size_m.astype(np.float64), image_axes_G.astype(np.float64)
    b, r, c = np.nonzero(depth > threshold)
    p = (gs[b, 0, None] * ax[b, 0]) * u[c, None] + (gs[b, 1, None] * ax[b, 1]) * v[r, None]
    p[:, 2] -= depth[b, r, c].astype(np.float64)
    X = X_PG.astype(np.float64)
    points = (X[b, :3, :3] @ p[:, :, None])[:, :, 0] + X[b, :3, 3]
    return points, b.astype(np.int64)


def finish_predict(family: str, config: Mapping[str, Any], inputs: Mapping[str, np.ndarray],
                   net: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The default predict's outputs from the network's (``net``: the exported module's outputs, numpy)."""
    if family == "tactile_depth":
        depth = net["depth"]
        threshold = float(config["model_config"].get("cloud_threshold_m", 5e-5))
        points, sample = deproject(depth, inputs["X_PG"], inputs["gel_size_m"], inputs["image_axes_G"], threshold)
        out = {"depth": depth, "mask": depth > threshold, "points": points, "points_sample": sample}
    elif family == "tactile_displacement":
        from contactkit.geometry.transforms import axis_angle_to_matrix

        d = net["delta"]
        T = np.zeros((len(d), 4, 4))
        T[:, :3, :3] = axis_angle_to_matrix(d[:, :3].astype(np.float64))
        T[:, :3, 3], T[:, 3, 3] = d[:, 3:], 1.0
        out = {"delta": d, "delta_T": T}
    else:
        out = {"wrench": net["wrench"], "wrench_norm": net["wrench_norm"], "contact": net["contact_margin"] > 0}
    return {k: out[k] for k in (s["name"] for s in config["predict"]["outputs"])}


def check_predict_inputs(family: str, inputs: Mapping[str, np.ndarray]) -> None:
    if family == "tactile_depth":
        check_calibration(inputs)


class OnnxTactileRunner:
    """The service's predict of a tactile family over its ONNX graph (onnxruntime); no torch.

    ``run(module, inputs)`` for ``rollout`` (the default predict) or the exported module, on numpy arrays."""

    def __init__(self, model_dir, config: Mapping[str, Any], name: str | None = None,
                 version: int | None = None, threads: int = 1):
        self.config, self.name, self.version = dict(config), name, version
        self.family = str(self.config["family"])
        self.module = FAMILIES[self.family][0]
        self.batchable = self.family != "tactile_depth"  # the cloud's points are not along the batch axis
        self.sessions, self._in = open_onnx_sessions(model_dir, self.config, (self.module,), threads)
        self._out = [s["name"] for s in self.config["modules"][self.module]["outputs"]]

    def _net(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        got = self.sessions[self.module].run(None, {k: np.ascontiguousarray(inputs[k]) for k in self._in[self.module]})
        return dict(zip(self._out, got))

    def run(self, module: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        if module == self.module:
            return self._net(inputs)
        if module != "rollout":
            raise SchemaError(f"module: {module!r} is not one of rollout, {self.module}")
        check_predict_inputs(self.family, inputs)
        return finish_predict(self.family, self.config, inputs, self._net(inputs))

    def __repr__(self) -> str:
        ident = f"{self.name}:{self.version}" if self.name else "(directory)"
        return f"OnnxTactileRunner({ident}, family={self.family})"


# --------------------------------------------------------------------------- the adapters


class TactileServe(ServeFamily):
    """Serving adapter of one tactile family (``name`` in :data:`FAMILIES`)."""

    USES = {
        "tactile_depth": "Predicts, from one GelSight-like sensor's RGB tactile image and its reference image (the "
                         "same sensor with nothing touching), the gel's indentation depth per pixel and the tactile "
                         "point cloud P^T in the grasp frame (thesis 6.3.1), de-projected with the calibration sent "
                         "with the request. ",
        "tactile_displacement": "Predicts, from both sensors' tactile images and references, the grasped object's "
                                "in-hand displacement δ_t (axis-angle rad, translation m) in the grasp frame "
                                "(thesis 6.3.1). ",
        "tactile_wrench": "Predicts, from both sensors' tactile images and references, the grasp wrench w_t on the "
                          "object (N, N·m, grasp frame) and the contact flag b_t = ‖w_t‖_Σ > ε with Σ and ε chosen "
                          "on the validation split (thesis 6.3.1). ",
    }

    def __init__(self, name: str):
        self.name = name
        self.module, self.target = FAMILIES[name]
        self.intended_use = self.USES[name] + (
            "Trained on the simulated lab of docs/tactile.md (a shading model, not calibrated optics; a linear "
            "grasp compliance); trust it only for that sensor, image size and the objects and loads of its "
            "training data (see the data manifest hash).")

    def _check_limits(self, model_config) -> None:
        check_config_limits(model_config, {})
        image_size(model_config)
        target = model_config.get("target", "")
        if self.target and target != self.target:
            raise SchemaError(f"model_config.target: {target!r} is not {self.target!r} (family {self.name})")

    def check_model(self, model_config, weight_shapes) -> None:
        check_weight_total(weight_shapes)
        self._check_limits(model_config)
        if torch_available():
            half = _torch_half()
            check_declared_weights(half.declared_shapes(self.name, half.typed_config(self.name, model_config)),
                                   weight_shapes)

    def build(self, model_config, state_dict):
        half = _torch_half()
        self.check_model(model_config, {k: tuple(v.shape) for k, v in dict(state_dict).items()})
        return half.build_model(self.name, half.typed_config(self.name, model_config), state_dict)

    def modules(self, model) -> list[ExportModule]:
        return _torch_half().export_modules(self.name, model)

    def predict_spec(self, model) -> dict[str, Any]:
        W, H = model.cfg.image_size
        if self.name == "tactile_depth":
            inputs = [image_spec("image", W, H, "the tactile frame"),
                      image_spec("reference", W, H, "the same sensor's reference frame (no contact)"),
                      tensor_spec("X_PG", ["B", 4, 4], dtype="float64", units="m", frame="P",
                                  doc="the gel's pose in the grasp frame at this frame's opening"),
                      tensor_spec("gel_size_m", ["B", 2], units="m", frame="G",
                                  doc="imaged gel width and height along the image's u, v"),
                      tensor_spec("image_axes_G", ["B", 2, 3], frame="G",
                                  doc="unit vectors of the image's u (right) and v (down) in G")]
            outputs = [tensor_spec("depth", ["B", H, W], units="m", frame="G", doc="indentation along -z_G (>= 0)"),
                       tensor_spec("mask", ["B", H, W], dtype="bool",
                                   doc=f"contact pixels: depth > {model.cfg.cloud_threshold_m:g} m"),
                       tensor_spec("points", ["N", 3], dtype="float64", units="m", frame="P",
                                   doc="the tactile cloud P^T: every contact pixel's touched point (N = 0 without "
                                       "contact)"),
                       tensor_spec("points_sample", ["N"], dtype="int64", doc="the request sample of each point")]
        else:
            inputs = grasp_image_specs(model.cfg.to_dict(), W, H)
            if self.name == "tactile_displacement":
                outputs = [tensor_spec("delta", ["B", 6], units="rad, m", frame="P",
                                       doc="in-hand displacement δ_t [axis-angle, translation]"),
                           tensor_spec("delta_T", ["B", 4, 4], dtype="float64", frame="P", doc="δ_t as a pose")]
            else:
                outputs = [tensor_spec("wrench", ["B", 6], units="N, N*m", frame="P",
                                       doc="grasp wrench [f, tau] on the object about P's origin"),
                           tensor_spec("wrench_norm", ["B"], doc="‖w‖_Σ (Σ chosen on val)"),
                           tensor_spec("contact", ["B"], dtype="bool", doc="the contact flag b_t = ‖w‖_Σ > ε")]
        return {"inputs": inputs, "outputs": outputs, "limits": dict(PREDICT_LIMITS)}

    def predictor(self, model, config, name=None, version=None):
        return _torch_half().TactilePredictor(self.name, model, config, name=name, version=version)

    def onnx_runner(self, model_dir, config, name=None, version=None) -> OnnxTactileRunner:
        return OnnxTactileRunner(model_dir, config, name=name, version=version)


DEPTH_SERVE = register_serve_family(TactileServe("tactile_depth"))
DISPLACEMENT_SERVE = register_serve_family(TactileServe("tactile_displacement"))
WRENCH_SERVE = register_serve_family(TactileServe("tactile_wrench"))
