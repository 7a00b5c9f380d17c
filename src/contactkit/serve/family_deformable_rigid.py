"""Serving the ``deformable_rigid`` family (thesis ch. V, 5.3): export, runtime, predict.

The online loop encodes the current observation once, unrolls the latent dynamics with a sequence of
commanded actions and decodes every latent, so the family exports three modules, each to its own ONNX
graph with a dynamic batch (and point / vertex counts):

- ``encoder``: (tool_points, object_vertices, mass, friction, gravity) -> latent     E (Eq. 5.1's l_0)
- ``dynamics``: (latent, a) -> latent_next                                          D (Eq. 5.1)
- ``heads``: latent -> (delta_q, tool_point, tool_force[, env_forces])              M, T (Eqs. 5.2, 5.3)

All in SI (normalisation is inside the graphs). The ``rollout`` predict unrolls them, composes the block
poses from the predicted motions along the commanded wrist poses and, at every step, recovers the table
forces with the relaxed contact QP (:mod:`contactkit.models.cqp`, numpy and clarabel) on the predicted
pose: NaN forces and the QP's status where it does not solve. Two runtimes answer the same
``run(module, inputs)``: :class:`OnnxDeformableRigidRunner` (onnxruntime and numpy only: the robot PC and
the service with the ``serve`` extra) and :class:`DeformableRigidPredictor` over the plain torch module
(:mod:`contactkit.serve.family_deformable_rigid_torch`, the ``export`` extra).

This module imports no torch.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from contactkit.errors import ContactkitError, SchemaError, require
from contactkit.serve.families import (MAX_WIDTH, ExportModule, ServeFamily, check_config_limits,
                                       check_declared_weights, check_weight_total, open_onnx_sessions,
                                       register_serve_family, torch_available)
from contactkit.serve.spec import tensor_spec

FAMILY = "deformable_rigid"
MODULES = ("encoder", "dynamics", "heads")
ENVS = ("cqp", "mlp")
"""``DeformableRigidConfig.env`` values (repeated here: the config lives in a torch module)."""
CONTACT_THRESHOLD = 1.25e-3
"""m: a polygon vertex this close to the table (or below it) is a table contact of the QP (the family's
evaluation default: the labels' contact sphere radius plus margin)."""
ROLLOUT_LIMITS = {"B": 256, "T": 64, "V": 4096, "N": 64}
"""Largest sizes of one rollout call: the QP runs once per sample and step on the CPU, in Python."""
QP_WORK = 1 << 15
"""Element-equivalents of one QP solve (about 1 ms) for the service's inline-or-compute-thread choice
(``extra_work``): a rollout of more than 8 sample-steps runs in its compute thread, off the event loop."""


def extra_work(module: str, inputs: Mapping[str, np.ndarray]) -> int:
    """The QP solves of a ``rollout`` call, as element-equivalents (see :data:`QP_WORK`)."""
    if module != "rollout" or "actions" not in inputs:
        return 0
    B, T = inputs["actions"].shape[:2]
    return QP_WORK * int(B) * (int(T) + 1)


def _torch_half():
    """:mod:`contactkit.serve.family_deformable_rigid_torch`, or MissingExtraError naming the extra."""
    require("torch", "export")
    from contactkit.serve import family_deformable_rigid_torch

    return family_deformable_rigid_torch


# --------------------------------------------------------------------------- poses and the QP (numpy)


def action_pose(a: np.ndarray) -> np.ndarray:
    """``T(a)``: (..., 6) [translation m, axis-angle rad] -> (..., 4, 4) float64."""
    from contactkit.geometry.transforms import axis_angle_to_matrix

    a = np.asarray(a, dtype=np.float64)
    X = np.zeros(a.shape[:-1] + (4, 4))
    X[..., :3, :3] = axis_angle_to_matrix(a[..., 3:])
    X[..., :3, 3] = a[..., :3]
    X[..., 3, 3] = 1.0
    return X


def wrist_poses(X_WE0: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Commanded wrist poses ``X_WE(i+1) = X_WE(i) T(a_i)``: (B, 4, 4), (B, T, 6) -> (B, T+1, 4, 4)."""
    step = action_pose(actions)
    poses = [np.asarray(X_WE0, dtype=np.float64)]
    for t in range(step.shape[1]):
        poses.append(poses[-1] @ step[:, t])
    return np.stack(poses, 1)


def block_poses(X_WB0: np.ndarray, X_WE: np.ndarray, delta_q: np.ndarray) -> np.ndarray:
    """Block poses from the motions, as :func:`contactkit.models.deformable_rigid.compose_block_poses`:
    ``p_WB(i+1) = p_WB(i) + R_WE(i) Δp_i``, ``R_WB(i+1) = R_WE(i) exp(ω_i) R_EW(i) R_WB(i)``."""
    from contactkit.geometry.transforms import axis_angle_to_matrix

    dq = np.asarray(delta_q, dtype=np.float64)
    R_delta = axis_angle_to_matrix(dq[..., 3:])  # every step at once
    X = [np.asarray(X_WB0, dtype=np.float64)]
    for i in range(dq.shape[1]):
        R_WE = X_WE[:, i, :3, :3]
        nxt = np.zeros_like(X[-1])
        nxt[:, :3, :3] = R_WE @ R_delta[:, i] @ R_WE.transpose(0, 2, 1) @ X[-1][:, :3, :3]
        nxt[:, :3, 3] = X[-1][:, :3, 3] + (R_WE @ dq[:, i, :3, None])[..., 0]
        nxt[:, 3, 3] = 1.0
        X.append(nxt)
    return np.stack(X, 1)


_QP = threading.local()
"""This thread's contact QP (:class:`contactkit.models.cqp.ContactQP` keeps one Clarabel solver per contact
count and updates it: building one costs about as much as a whole rollout's solves)."""


def table_forces(X_WE: np.ndarray, X_WB: np.ndarray, tool_point: np.ndarray, tool_force: np.ndarray,
                 inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The relaxed contact QP (Eq. 5.7) at every sample and step, on the poses given.

    X_WE, X_WB: (B, T+1, 4, 4) wrist and block poses in W; tool_point (m), tool_force (N): (B, T+1, 3) in each
    step's E; ``inputs``: the rollout's (polygon_B, com_B, mass, friction, gravity in E_0 with X_WE0,
    table_z, polygon_mask). The QP is planar in W's x-z plane, the table the line ``z = table_z``.
    Returns ``table_forces`` (B, T+1, N, 2) (f_x, f_z) in W per polygon vertex (0 off the table, NaN unless
    solved), ``table_active`` (B, T+1, N) and ``cqp_status`` (B, T+1) int64 (:class:`CqpStatus` values).
    """
    from contactkit.models.cqp import ContactQP, CqpConfig

    B, T1 = X_WB.shape[:2]
    mass = inputs["mass"].astype(np.float64)
    mu = inputs["friction"].astype(np.float64)
    table_z = np.zeros(B) if inputs.get("table_z") is None else inputs["table_z"].astype(np.float64)
    mask = inputs.get("polygon_mask")
    polygon = inputs["polygon_B"].astype(np.float64)
    # gravity: the encoder's m·g in E_0, as acceleration in W's x-z plane (the QP's gravity_W)
    g_W = (inputs["X_WE0"][:, :3, :3].astype(np.float64) @ inputs["gravity"].astype(np.float64)[..., None])[..., 0]
    g_W = g_W[:, [0, 2]] / mass[:, None]
    R = X_WB[..., :3, :3]
    # the problem is the same with everything moved down by table_z: one solver setting for every sample
    q_WB = np.stack([X_WB[..., 0, 3], X_WB[..., 2, 3] - table_z[:, None], np.arctan2(R[..., 0, 2], R[..., 0, 0])], -1)
    p_tool = (X_WE[..., :3, :3] @ tool_point.astype(np.float64)[..., None])[..., 0] + X_WE[..., :3, 3]
    p_tool[..., 2] -= table_z[:, None]
    f_tool = (X_WE[..., :3, :3] @ tool_force.astype(np.float64)[..., None])[..., 0]
    rep = lambda a: np.broadcast_to(a[:, None], (B, T1) + a.shape[1:])  # noqa: E731
    qp = getattr(_QP, "qp", None)
    if qp is None:  # one per thread (the service may run two calls at once), kept: its solvers are reused
        qp = _QP.qp = ContactQP(CqpConfig(contact_threshold=CONTACT_THRESHOLD))
    try:
        sol = qp.solve_batch(q_WB, rep(polygon), rep(inputs["com_B"].astype(np.float64)), rep(mass), rep(mu),
                             p_tool[..., [0, 2]], f_tool[..., [0, 2]], gravity_W=rep(g_W),
                             vertex_mask=None if mask is None else rep(mask.astype(bool)))
    except SchemaError:
        raise
    except ContactkitError as exc:  # a value the QP refuses (a non-finite prediction): the request's fault
        raise SchemaError(f"rollout: the contact QP refused its inputs ({exc})") from exc
    return {"table_forces": sol.f_W_contacts, "table_active": sol.active,
            "cqp_status": sol.status.astype(np.int64)}


def check_rollout_inputs(inputs: Mapping[str, np.ndarray]) -> None:
    """SchemaError for values the spec's shapes do not catch: mass > 0, friction >= 0, rigid poses."""
    if not (inputs["mass"] > 0).all():
        raise SchemaError("mass: must be > 0 kg")
    if not (inputs["friction"] >= 0).all():
        raise SchemaError("friction: must be >= 0")
    mask = inputs.get("polygon_mask")
    if mask is not None and not mask.any(axis=-1).all():
        raise SchemaError("polygon_mask: every sample needs at least one real polygon vertex")
    for name in ("X_WE0", "X_WB0"):
        X = inputs[name].astype(np.float64)
        R = X[:, :3, :3]
        if not (np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-6)
                and np.allclose(X[:, 3], [0.0, 0.0, 0.0, 1.0]) and (np.linalg.det(R) > 0).all()):
            raise SchemaError(f"{name}: not a rigid transform (rotation and last row [0, 0, 0, 1])")


def finish_rollout(config: Mapping[str, Any], inputs: Mapping[str, np.ndarray],
                   heads: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Poses and table forces from the decoded latents, in the predict spec's output order.

    heads: ``delta_q`` (B, T, 6) (from l_1..l_T), ``tool_point`` / ``tool_force`` (B, T+1, 3) (from
    l_0..l_T) and, for env=mlp, ``env_forces`` (B, T+1, Vmax, 3), as numpy arrays."""
    X_WE = wrist_poses(inputs["X_WE0"], inputs["actions"])
    X_WB = block_poses(inputs["X_WB0"], X_WE, heads["delta_q"])
    out = {**heads, "X_WE": X_WE, "X_WB": X_WB,
           **table_forces(X_WE, X_WB, heads["tool_point"], heads["tool_force"], inputs)}
    return {k: out[k] for k in (s["name"] for s in config["predict"]["outputs"])}


class OnnxDeformableRigidRunner:
    """The service's predict over the exported ONNX graphs (onnxruntime); no torch on the request path.

    ``run(module, inputs)`` for ``rollout`` | ``encoder`` | ``dynamics`` | ``heads`` on numpy arrays,
    outputs as config.json's specs; ``config`` / ``name`` / ``version`` as the torch predictor's.
    """

    family = FAMILY
    batchable = True
    """Samples are independent along the batch axis: the service may run concurrent requests as one batch."""

    def __init__(self, model_dir, config: Mapping[str, Any], name: str | None = None,
                 version: int | None = None, threads: int = 1):
        self.config, self.name, self.version = dict(config), name, version
        env = (self.config.get("model_config") or {}).get("env", "cqp")
        if env not in ENVS:
            raise SchemaError(f"model_config.env: {env!r} is not one of {ENVS}")
        self.env = env
        self.sessions, self._in = open_onnx_sessions(model_dir, self.config, MODULES, threads)
        self._out = {m: [s["name"] for s in self.config["modules"][m]["outputs"]] for m in MODULES}

    extra_work = staticmethod(extra_work)

    def _call(self, module: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        got = self.sessions[module].run(None, {k: np.ascontiguousarray(inputs[k]) for k in self._in[module]})
        return dict(zip(self._out[module], got))

    def run(self, module: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One service call, as :meth:`DeformableRigidPredictor.run`."""
        if module in MODULES:
            return self._call(module, inputs)
        if module != "rollout":
            raise SchemaError(f"module: {module!r} is not one of rollout, {', '.join(MODULES)}")
        check_rollout_inputs(inputs)
        actions = inputs["actions"]
        B, T = actions.shape[:2]
        latent = self._call("encoder", inputs)["latent"]
        latents = [latent]
        for t in range(T):
            latent = self._call("dynamics", {"latent": latent, "a": actions[:, t]})["latent_next"]
            latents.append(latent)
        flat = self._call("heads", {"latent": np.stack(latents, 1).reshape(B * (T + 1), -1)})
        per_step = {k: v.reshape((B, T + 1) + v.shape[1:]) for k, v in flat.items()}
        heads = {"delta_q": per_step["delta_q"][:, 1:], "tool_point": per_step["tool_point"],
                 "tool_force": per_step["tool_force"]}
        if "env_forces" in per_step:
            heads["env_forces"] = per_step["env_forces"]
        return finish_rollout(self.config, inputs, heads)

    def __repr__(self) -> str:
        ident = f"{self.name}:{self.version}" if self.name else "(directory)"
        return f"OnnxDeformableRigidRunner({ident}, env={self.env})"


# --------------------------------------------------------------------------- the adapter


def obs_specs() -> list[dict]:
    """The encoder's inputs (the observation at the current step, everything in its wrist frame E)."""
    return [
        tensor_spec("tool_points", ["B", "P", 3], units="m", frame="E",
                    doc="the tool's segmented partial cloud"),
        tensor_spec("object_vertices", ["B", "V", 4], units="m, m, m, 1", frame="E",
                    doc="block vertices at the tracked pose and their table-contact flag (0/1); any count"),
        tensor_spec("mass", ["B"], units="kg", doc="block mass m^e (> 0)"),
        tensor_spec("friction", ["B"], doc="block-table friction coefficient mu^e (>= 0)"),
        tensor_spec("gravity", ["B", 3], units="N", frame="E", doc="m^e g, gravity on the block"),
    ]


class DeformableRigidServe(ServeFamily):
    """Serving adapter of the chapter V deformable-tool / rigid-block family."""

    name = FAMILY
    intended_use = (
        "Predicts, for a compliant tool pushing or pivoting a rigid prism block on a table (thesis ch. V), "
        "the block's motion and the tool's summary contact point and force under a sequence of commanded "
        "wrist motions, and from them the table forces with the relaxed contact QP (force tracking, "
        "5.5.3). Inputs are the tool cloud and the block's vertices in the current wrist frame, the block's "
        "mass, friction, polygon and centre of mass, and the wrist and block poses in W, in SI units. Trust "
        "it only for the tool, block shapes, masses, frictions and motion range of its training data (see "
        "the data manifest hash); the QP is planar (W's x-z plane) and its forces are NaN where it does "
        "not solve (see cqp_status).")

    MAX_SIZES = {"latent": MAX_WIDTH, "tool_embed": MAX_WIDTH, "vertex_embed": MAX_WIDTH,
                 "action_embed": MAX_WIDTH, "max_vertices": 4096, "horizon": 1024}

    def _check_limits(self, model_config) -> None:
        """Widths, depths and sizes of config.json's ``model_config`` against the serving limits (no torch)."""
        check_config_limits(model_config, self.MAX_SIZES)
        env = model_config.get("env", "cqp")
        if env not in ENVS:
            raise SchemaError(f"model_config.env: {env!r} is not one of {ENVS}")

    def _config(self, model_config):
        self._check_limits(model_config)
        return _torch_half().typed_config(model_config)

    def check_model(self, model_config, weight_shapes) -> None:
        """Limits, then (with torch) the declared model's shapes, built on the meta device, against the
        weights' header; without torch only the limits and the weights' total."""
        check_weight_total(weight_shapes)
        if not torch_available():
            self._check_limits(model_config)
            return
        check_declared_weights(_torch_half().declared_shapes(self._config(model_config)), weight_shapes)

    def build(self, model_config, state_dict):
        half = _torch_half()
        self.check_model(model_config, {k: tuple(v.shape) for k, v in dict(state_dict).items()})
        return half.build_model(self._config(model_config), state_dict)

    def modules(self, model) -> list[ExportModule]:
        return _torch_half().export_modules(obs_specs(), model)

    def predict_spec(self, model) -> dict[str, Any]:
        inputs = obs_specs() + [
            tensor_spec("actions", ["B", "T", 6], units="m, rad", frame="E_t",
                        doc="commanded wrist motions a_0..a_{T-1}: X_WE(t+1) = X_WE(t) T(a_t)"),
            tensor_spec("X_WE0", ["B", 4, 4], dtype="float64", frame="W", doc="current wrist pose"),
            tensor_spec("X_WB0", ["B", 4, 4], dtype="float64", frame="W",
                        doc="current block pose (B: bottom-edge midpoint, polygon in B's x-z plane)"),
            tensor_spec("polygon_B", ["B", "N", 2], dtype="float64", units="m", frame="B",
                        doc="the block polygon's vertices (x_B, z_B): the QP's candidate table contacts"),
            tensor_spec("com_B", ["B", 2], dtype="float64", units="m", frame="B",
                        doc="the block's centre of mass (x_B, z_B)"),
            tensor_spec("table_z", ["B"], dtype="float64", units="m", frame="W", optional=True,
                        doc="height of the table (horizontal, normal +z); default 0"),
            tensor_spec("polygon_mask", ["B", "N"], dtype="bool", optional=True,
                        doc="False for padding rows of polygon_B (blocks with fewer vertices in one batch)"),
        ]
        outputs = [
            tensor_spec("delta_q", ["B", "T", 6], units="m, rad", frame="E_t",
                        doc="block motion of transition t -> t+1 (Eq. 5.2), in the wrist frame of step t"),
            tensor_spec("tool_point", ["B", "T+1", 3], units="m", frame="E_t", doc="tool contact point p_tool"),
            tensor_spec("tool_force", ["B", "T+1", 3], units="N", frame="E_t", doc="tool force f_tool on the block"),
        ]
        if model.cfg.env == "mlp":
            outputs.append(tensor_spec("env_forces", ["B", "T+1", model.cfg.max_vertices, 3], units="N",
                                       frame="E_t", doc="the force head's table force per candidate vertex"))
        outputs += [
            tensor_spec("X_WE", ["B", "T+1", 4, 4], dtype="float64", frame="W", doc="commanded wrist poses"),
            tensor_spec("X_WB", ["B", "T+1", 4, 4], dtype="float64", frame="W",
                        doc="block poses composed from delta_q"),
            tensor_spec("table_forces", ["B", "T+1", "N", 2], dtype="float64", units="N", frame="W",
                        doc="relaxed contact QP: table force (f_x, f_z) on the block per polygon vertex; 0 off "
                            "the table; NaN (null in JSON) unless cqp_status is 0", nan_missing=True),
            tensor_spec("table_active", ["B", "T+1", "N"], dtype="bool",
                        doc=f"polygon vertices within {CONTACT_THRESHOLD * 1e3:g} mm of the table (the QP's contacts)"),
            tensor_spec("cqp_status", ["B", "T+1"], dtype="int64",
                        doc="0 solved, 1 no contact, 2 infeasible, 3 failed (CqpStatus)"),
        ]
        return {"inputs": inputs, "outputs": outputs, "limits": dict(ROLLOUT_LIMITS)}

    def predictor(self, model, config, name=None, version=None):
        return _torch_half().DeformableRigidPredictor(model, config, name=name, version=version)

    def onnx_runner(self, model_dir, config, name=None, version=None) -> OnnxDeformableRigidRunner:
        return OnnxDeformableRigidRunner(model_dir, config, name=name, version=version)


SERVE_FAMILY = register_serve_family(DeformableRigidServe())
