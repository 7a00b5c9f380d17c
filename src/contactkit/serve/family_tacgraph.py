"""Serving TacGraph (thesis ch. VI, 6.3.2–6.3.4): the first served *estimator*, an optimisation with no network.

An estimator travels in the same exported-model directory as a network (docs/serving.md, "Estimators"):

    config.json               family ``tacgraph``; ``model_config`` = the TacGraphConfig; ``artifacts``:
                              {name: {file, format, version, sha256, bytes, source}} of every non-weight file
    model.safetensors         ``object_points`` (N_P, 3) float64 in O: h2's points on the object surface
    artifacts/object_sdf.npz  the object's grid SDF (in O), ``contactkit-grid-sdf`` version 1
    artifacts/env_sdf.npz     the environment's grid SDF (in W)
    stats.json, card.md

The artifacts are files the config names (``artifacts.<name>.file``), so the registry hashes them in its
manifest, pushes and pulls them with the rest and refuses a tree where one is missing or changed; the runner
also checks each one against the sha256 recorded at export, so a directory that never went through the
registry is checked too. :func:`export_tacgraph` writes the directory with numpy alone (no torch).

The service's ``estimate`` call is stateless: a request carries the t = 0 clouds and every poke step so far
(g_t, δ_t, w_t and optionally the tactile model's contact flag b_t), the runner replays them through a fresh
:class:`~contactkit.models.tacgraph.TacGraph` and answers the estimate after the last step. The answer is a
function of the request alone (the same as the in-process estimator given the same steps), nothing is kept
between calls, and a restarted or load-balanced service answers the same; the cost is that call t re-solves
t steps (a few pokes per episode: ``T`` is capped at :data:`ESTIMATE_LIMITS`).

This module imports numpy, safetensors, scipy and gtsam (the last two when an estimate runs): the robot
installs ``contactkit[serve,tacgraph]``; no torch, open3d, Lightning or pipeline code.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from contactkit.errors import ContactkitError, SchemaError
from contactkit.serve import spec as S
from contactkit.serve.families import ServeFamily, check_weight_total, register_serve_family
from contactkit.serve.spec import tensor_spec

FAMILY = "tacgraph"
FAMILY_VERSION = "1"
ARTIFACT_DIR = "artifacts"
SDF_ARTIFACTS = ("object_sdf", "env_sdf")
"""The grid SDF artifacts: the object's (in O) and the environment's (in W)."""
MAX_OBJECT_POINTS = 200_000
"""Most h2 points (``object_points``) an export may hold."""
MAX_PARTICLES = 256
MAX_ITERATIONS = 50
ESTIMATE_LIMITS = {"N": 8192, "V": 32768, "T": 32}
"""Largest sizes of one estimate call: tactile points, visual points, poke steps."""
ESTIMATE_WORK = 1 << 40
"""What an estimate adds to the service's work count: always past the inline limit, so it runs in the
low-priority compute thread and never on the event loop (an update is tens of ms per step)."""


def _config_dict(config) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()}


def typed_config(model_config: Mapping[str, Any]):
    """The :class:`~contactkit.models.tacgraph.TacGraphConfig` of ``model_config``; SchemaError outside the
    serving limits (particles, iterations)."""
    from contactkit.models.tacgraph import TacGraphConfig

    if not isinstance(model_config, Mapping):
        raise SchemaError("model_config: must be an object")
    try:
        cfg = TacGraphConfig.from_mapping(dict(model_config))
    except ContactkitError as exc:
        raise SchemaError(f"model_config: {exc}") from exc
    for key, limit in (("particles", MAX_PARTICLES), ("iterations", MAX_ITERATIONS)):
        value = getattr(cfg, key)
        if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= limit:
            raise SchemaError(f"model_config.{key} = {value!r}: must be an integer in 1..{limit}")
    return cfg


def estimate_spec(particles: int) -> dict[str, Any]:
    """The spec of the ``estimate`` call (also the default predict) for K = ``particles``."""
    K = int(particles)
    inputs = [
        tensor_spec("tactile_points", ["N", 3], dtype="float64", units="m", frame="G", optional=True,
                    doc="P^T at t = 0: both sensors' tactile clouds (tactile_depth's points, in G); omit it "
                        "when neither sensor shows contact (a request's sizes are at least 1)"),
        tensor_spec("visual_points", ["V", 3], dtype="float64", units="m", frame="G", optional=True,
                    doc="P^V at t = 0 in G (g_0^-1 P_W); omit for tactile-only"),
        tensor_spec("g", ["T", 4, 4], dtype="float64", units="m", frame="W",
                    doc="X_WG per poke step so far (proprioception)"),
        tensor_spec("delta", ["T", 4, 4], dtype="float64", units="m", frame="G",
                    doc="in-hand displacement δ_t per step (tactile_displacement's delta_T)"),
        tensor_spec("wrench", ["T", 6], dtype="float64", units="N, N*m", frame="G",
                    doc="grasp wrench w_t [f, tau] per step (tactile_wrench's wrench)"),
        tensor_spec("contact", ["T"], dtype="bool", optional=True,
                    doc="contact flag b_t per step (tactile_wrench's contact); omitted: ‖w_t/σ4‖ > contact_eps"),
    ]
    outputs = [
        tensor_spec("rest_pose", [4, 4], dtype="float64", units="m", frame="G", doc="o_r* = X_GO of the best particle"),
        tensor_spec("poses", ["T", 4, 4], dtype="float64", units="m", frame="W", doc="X_WO = g_t δ_t o_r* per step"),
        tensor_spec("contact_points", ["T", 3], dtype="float64", units="m", frame="W", nan_missing=True,
                    doc="c_t per step; NaN (null) where the step had no contact"),
        tensor_spec("forces", ["T", 3], dtype="float64", units="N", frame="W", nan_missing=True,
                    doc="f_t on the object at c_t per step; NaN (null) without contact"),
        tensor_spec("in_contact", ["T"], dtype="bool", doc="b_t as the estimator used it"),
        tensor_spec("H", [K], dtype="float64", doc="Eq. 6.3 per particle (the best is the lowest)"),
        tensor_spec("weights", [K], dtype="float64", doc="e^-H normalised over the particles"),
        tensor_spec("particle_rest_poses", [K, 4, 4], dtype="float64", units="m", frame="G",
                    doc="every particle's o_r"),
    ]
    return {"inputs": inputs, "outputs": outputs, "limits": dict(ESTIMATE_LIMITS)}


# --------------------------------------------------------------------------- export


def export_tacgraph(out_dir: str | Path, object_sdf, env_sdf, object_points, config=None, *,
                    object_name: str = "", environment_name: str = "", overwrite: bool = False) -> Path:
    """Write the exported TacGraph directory (module doc) at ``out_dir``; returns it.

    object_sdf / env_sdf: :class:`~contactkit.geometry.grid_sdf.GridSDF` (O / W); object_points: (N_P, 3) in
    O; config: a TacGraphConfig (default: its defaults). Staged in a sibling and renamed into place, so
    ``out_dir`` is either complete or absent. numpy and safetensors only.
    """
    from safetensors.numpy import save_file

    from contactkit import __version__
    from contactkit.geometry import grid_sdf
    from contactkit.models.tacgraph import TacGraphConfig, _points
    from contactkit.serve.export import sort_safetensors_metadata

    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise ContactkitError(f"{out_dir} exists; choose a new directory or pass --overwrite")
    cfg = typed_config(_config_dict(config or TacGraphConfig()))
    P = np.ascontiguousarray(_points("object_points", object_points, allow_empty=False))
    if len(P) > MAX_OBJECT_POINTS:
        raise ContactkitError(f"object_points: {len(P)} points, over the limit of {MAX_OBJECT_POINTS}")
    with S.staged_model_dir(out_dir) as stage:  # complete or absent
        (stage / ARTIFACT_DIR).mkdir()
        save_file({"object_points": P}, str(stage / S.WEIGHTS_FILE), metadata={"format": S.FORMAT, "family": FAMILY})
        sort_safetensors_metadata(stage / S.WEIGHTS_FILE)
        artifacts = {}
        for name, grid in zip(SDF_ARTIFACTS, (object_sdf, env_sdf)):
            rel = f"{ARTIFACT_DIR}/{name}.npz"
            path = grid.save(stage / rel)
            artifacts[name] = {"file": rel, "format": grid_sdf.FORMAT, "version": grid_sdf.VERSION,
                               "sha256": S.sha256_file(path), "bytes": path.stat().st_size,
                               "source": grid.source, "spacing_m": float(grid.spacing),
                               "shape": list(grid.values.shape),
                               "frame": "O" if name == "object_sdf" else "W"}
        spec = estimate_spec(cfg.particles)
        config_json = {
            "format": S.FORMAT, "format_version": S.FORMAT_VERSION, "family": FAMILY,
            "family_version": FAMILY_VERSION, "model_config": _config_dict(cfg), "artifacts": artifacts,
            "modules": {"estimate": {k: spec[k] for k in ("inputs", "outputs", "limits")}}, "predict": spec,
            "data": {"kind": FAMILY, "manifest_hash": None, "object": object_name, "environment": environment_name,
                     "object_points": len(P)},
            "config": {}, "train": {}, "metrics": None, "source": {"estimator": "contactkit.models.tacgraph"},
            "contactkit": __version__, "torch": None,
        }
        (stage / S.CONFIG_FILE).write_text(json.dumps(config_json, indent=1, sort_keys=True))
        (stage / S.STATS_FILE).write_text("{}")
        (stage / S.CARD_FILE).write_text(_card(config_json))
    return out_dir


def _card(config: Mapping[str, Any]) -> str:
    mc, data = config["model_config"], config["data"]
    lines = ["# tacgraph estimator", "",
             f"- family: `tacgraph` version {config['family_version']} (an estimator: no network weights)",
             f"- object: `{data.get('object') or '-'}`, environment: `{data.get('environment') or '-'}`, "
             f"{data['object_points']} h2 points",
             f"- K = {mc['particles']} particles, {mc['iterations']} iSAM2 updates per step, contact factors "
             f"{'on' if mc['contact_factors'] else 'off (the ablation)'}", "",
             "## Intended use", "", TacGraphServe.intended_use, "",
             "## Artifacts", "", "| name | file | format | sha256 | source |", "|---|---|---|---|---|"]
    for name, a in config["artifacts"].items():
        lines.append(f"| {name} | {a['file']} | {a['format']} v{a['version']} | `{a['sha256'][:16]}…` | "
                     f"{a['source'] or '-'} |")
    lines += ["", "One `estimate` call per poke step; inputs and outputs in docs/serving.md.", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------- runtime


def load_artifacts(model_dir: str | Path, config: Mapping[str, Any]) -> dict[str, Any]:
    """{name: GridSDF} of an export's grid SDF artifacts, each a regular file inside ``model_dir`` whose
    sha256 matches the one recorded at export; SchemaError naming the artifact otherwise."""
    from contactkit.geometry.grid_sdf import GridSDF

    arts = config.get("artifacts")
    if not isinstance(arts, Mapping):
        raise SchemaError(f"{S.CONFIG_FILE}: artifacts must be an object")
    out = {}
    for name in SDF_ARTIFACTS:
        a = arts.get(name)
        if not isinstance(a, Mapping) or not isinstance(a.get("file"), str) or not isinstance(a.get("sha256"), str):
            raise SchemaError(f"{S.CONFIG_FILE}: artifacts.{name} must name a file and its sha256")
        path = Path(model_dir) / a["file"]  # read_config checked it stays inside model_dir
        grid = GridSDF.load(path)  # regular files only, sizes against bytes, format and version
        if S.sha256_file(path) != a["sha256"]:
            raise SchemaError(f"{a['file']}: does not match the sha256 recorded at export; refusing it")
        out[name] = grid
    return out


class TacGraphRunner:
    """The service's (and the robot's) TacGraph over an export: ``run("estimate", inputs)``; no torch.

    ``estimator()`` gives a fresh in-process :class:`~contactkit.models.tacgraph.TacGraph` over the same
    artifacts, for a caller that keeps its own state between steps (``start`` once, ``update`` per step).
    """

    batchable = False

    def __init__(self, model_dir, config: Mapping[str, Any], name: str | None = None, version: int | None = None):
        from safetensors.numpy import load_file

        self.config, self.name, self.version = dict(config), name, version
        self.cfg = typed_config(self.config["model_config"])
        sdfs = load_artifacts(model_dir, self.config)
        self.object_sdf, self.env_sdf = sdfs["object_sdf"], sdfs["env_sdf"]
        self.object_points = load_file(str(Path(model_dir) / S.WEIGHTS_FILE))["object_points"].astype(np.float64)

    def estimator(self, **changes):
        """A fresh TacGraph over the export's SDFs and points; ``changes`` override config fields."""
        from contactkit.models.tacgraph import TacGraph

        cfg = dataclasses.replace(self.cfg, **changes) if changes else self.cfg
        return TacGraph(self.object_sdf, self.env_sdf, self.object_points, cfg)

    def extra_work(self, module: str, inputs: Mapping[str, np.ndarray]) -> int:
        return ESTIMATE_WORK

    def run(self, module: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        if module not in ("estimate", "rollout"):
            raise SchemaError(f"module: {module!r} is not one of rollout, estimate")
        g, delta, wrench = (np.asarray(inputs[k], np.float64) for k in ("g", "delta", "wrench"))
        contact = inputs.get("contact")
        tg = self.estimator()
        try:
            est = tg.start(inputs.get("tactile_points", np.zeros((0, 3))), inputs.get("visual_points"))
            for t in range(len(g)):
                est = tg.update(g[t], delta[t], wrench[t], None if contact is None else bool(contact[t]))
        except SchemaError:
            raise
        except ContactkitError as exc:  # bad input (an unobservable start, a non-rigid pose): the caller's
            raise SchemaError(str(exc)) from exc
        return estimate_outputs(est)

    def __repr__(self) -> str:
        ident = f"{self.name}:{self.version}" if self.name else "(directory)"
        return f"TacGraphRunner({ident}, K={self.cfg.particles})"


def estimate_outputs(est) -> dict[str, np.ndarray]:
    """The ``estimate`` call's outputs of a :class:`~contactkit.models.tacgraph.TacGraphEstimate`."""
    T = len(est.poses)
    nan3 = np.full(3, np.nan)
    return {"rest_pose": np.asarray(est.rest_pose, np.float64),
            "poses": np.asarray(est.poses, np.float64).reshape(T, 4, 4),
            "contact_points": np.array([nan3 if c is None else c for c in est.contacts], np.float64).reshape(T, 3),
            "forces": np.array([nan3 if f is None else f for f in est.forces], np.float64).reshape(T, 3),
            "in_contact": np.array(est.in_contact, bool).reshape(T),
            "H": np.asarray(est.H, np.float64), "weights": np.asarray(est.weights, np.float64),
            "particle_rest_poses": np.asarray(est.particle_poses, np.float64)}


# --------------------------------------------------------------------------- the adapter


class TacGraphServe(ServeFamily):
    """Serving adapter of the TacGraph estimator (an estimator family: no network, no ONNX, no torch)."""

    name = FAMILY
    estimator = True
    intended_use = (
        "Estimates, per poke step, the grasped object's rest pose in the gripper o_r, the extrinsic contact "
        "point c_t and force f_t (W) from the tactile models' cloud, in-hand displacement and grasp wrench "
        "(thesis 6.3.2-6.3.4), with the object and environment meshes shipped as grid SDFs. Trust it only for "
        "the object and environment whose SDFs it carries (their sources are in the artifact table), a rigid "
        "object in a parallel grasp and a static environment; it is as good as the tactile models feeding it.")

    def check_model(self, model_config, weight_shapes) -> None:
        check_weight_total(weight_shapes)
        typed_config(model_config)
        shape = weight_shapes.get("object_points")
        if set(weight_shapes) != {"object_points"} or shape is None or len(shape) != 2 or shape[1] != 3:
            raise SchemaError(f"model.safetensors: must hold object_points (N, 3) only, got {dict(weight_shapes)}")
        if not 1 <= shape[0] <= MAX_OBJECT_POINTS:
            raise SchemaError(f"model.safetensors: {shape[0]} object points, not in 1..{MAX_OBJECT_POINTS}")

    def request_limits(self, config, module):
        return super().request_limits(config, "estimate" if module == "rollout" else module)

    def build(self, model_config, state_dict):
        raise ContactkitError("tacgraph is an estimator with no network: load the export with "
                              "contactkit.serve.load (or export_tacgraph to make one)")

    def modules(self, model):
        return []

    def runner(self, model_dir, config, name=None, version=None) -> TacGraphRunner:
        """The runtime, whichever backend was asked for (numpy, scipy and gtsam only)."""
        return TacGraphRunner(model_dir, config, name=name, version=version)


SERVE_FAMILY = register_serve_family(TacGraphServe())
