"""The robot-side path needs only the ``serve`` extra: it runs with the training stack blocked.

A subprocess installs an import blocker (a ``sys.meta_path`` finder that raises
ImportError for the pipeline/training/simulation packages), then pulls a model
over HTTP from a real service, loads it, runs encode/step/decode and one MPPI
command, and checks the pulled ONNX graph with onnxruntime.

The ``serve`` extra has no torch: a second subprocess blocks torch as well and
runs the ONNX path (CLI pull, ``load_dir(backend="onnx")``, the default
backend, a rollout, the service's predict), checking it against torch here and
that torch was never imported. ``test_robot_install.py`` (slow) does the same
in fresh Python 3.10 and 3.12 venvs with ``pip install '.[serve]'``.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from contactkit.serve.registry import Registry
from contactkit.serve.service import BackgroundServer, create_app

BLOCKED = ["lightning", "pytorch_lightning", "lightning_fabric", "hydra", "omegaconf", "zarr", "webdataset",
           "open3d", "ray", "pydrake", "wandb", "mcap", "mcap_ros2", "cv2", "trimesh", "plyfile",
           "matplotlib", "pytorch_mppi", "skimage"]

BLOCKER = r"""
import importlib.abc, json, sys
BLOCKED = set(json.loads(sys.argv[1]))

class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name in BLOCKED or name.split(".")[0] in BLOCKED:
            raise ImportError(f"not installed on the robot PC: {name}")
        return None

sys.meta_path.insert(0, Blocker())
"""
"""The start of each robot-side script: an import blocker for the names in argv[1] (a JSON list)."""

ROBOT = BLOCKER + r"""
try:
    import lightning  # noqa: F401
    raise SystemExit("the blocker does not block")
except ImportError:
    pass

import numpy as np, onnxruntime as ort, torch
from contactkit.serve import load
from contactkit.models.mppi import MPPIConfig, MPPIController
from contactkit.serve.registry import Registry

url, token, cache, dest = sys.argv[2:6]
path = Registry(url, token=token, cache_dir=cache).pull("spatula@production", to=dest)
model = load(path)
model2 = load("spatula@production", registry=url, token=token, cache_dir=cache)
points = torch.randn(1, 64, 3) * 0.05
wrench = torch.randn(1, 4, 6)
z = model.encode(points, wrench)
z1, delta_a = model.step(z, torch.full((1, 6), 0.001))
logit, line, wrench_pred = model.decode(z1)
assert torch.equal(z, model2.encode(points, wrench))
sess = ort.InferenceSession(f"{path}/onnx/encoder.onnx", providers=["CPUExecutionProvider"])
onnx_z = sess.run(None, {"points": points.numpy(), "wrench_hist": wrench.numpy()})[0]
controller = MPPIController(model, MPPIConfig(n_samples=64, horizon=3, seed=0))
action = controller.command(points[0].numpy(), wrench[0].numpy(), np.array([[0.0, -0.03, -0.1], [0.0, 0.03, -0.1]]))
leaked = sorted({m.split(".")[0] for m in sys.modules} & BLOCKED)
print(json.dumps({"z": list(z.shape), "line": list(line.shape), "delta_a": list(delta_a.shape),
                  "onnx_err": float(np.abs(onnx_z - z.numpy()).max()), "action": action.tolist(),
                  "leaked": leaked, "version": model2.version}))
"""


def test_robot_path_runs_without_the_training_stack(tmp_path, exported):
    Registry(tmp_path / "store", cache_dir=tmp_path / "c").push(exported, "spatula")
    Registry(tmp_path / "store", cache_dir=tmp_path / "c").alias("spatula", 1, "production")
    with BackgroundServer(create_app(tmp_path / "store", token="t0k", cache_dir=tmp_path / "sc")) as url:
        proc = subprocess.run([sys.executable, "-c", ROBOT, json.dumps(BLOCKED), url, "t0k",
                               str(tmp_path / "robot-cache"), str(tmp_path / "robot-model")],
                              capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["z"] == [1, 16] and out["line"] == [1, 2, 3] and out["delta_a"] == [1, 6]
    assert out["onnx_err"] < 1e-4 and len(out["action"]) == 6 and out["version"] == 1
    assert out["leaked"] == []


# --------------------------------------------------------------------------- the ONNX path without torch

NO_TORCH = BLOCKER + r"""
BLOCKED |= {"torch", "torchvision", "safetensors.torch"}
try:
    import torch  # noqa: F401
    raise SystemExit("the blocker does not block torch")
except ImportError:
    pass

import httpx
import numpy as np
from contactkit.cli import main
from contactkit.errors import MissingExtraError
from contactkit.serve import load, load_dir
from contactkit.serve.service import BackgroundServer, create_app

store, cache, dest, inputs_file = sys.argv[2:6]
inputs = dict(np.load(inputs_file))
rc = main(["registry", "pull", "spatula@production", "--to", dest, "--registry", store, "--cache", cache])
assert rc == 0, rc
runner = load_dir(dest, backend="onnx")
auto = load_dir(dest)  # auto: no torch here, so the onnxruntime runner
by_ref = load("spatula@production", registry=store, cache_dir=cache)
out = runner.run("rollout", inputs)
try:
    load_dir(dest, backend="torch")
    torch_error = ""
except MissingExtraError as exc:
    torch_error = str(exc)
with BackgroundServer(create_app(store, cache_dir=cache + "-service")) as url:
    body = {"inputs": {k: v.tolist() for k, v in inputs.items()}}
    resp = httpx.post(f"{url}/v1/models/spatula@production/predict", json=body, timeout=60)
    served = resp.json()
    plain = httpx.post(f"{url}/v1/models/plain@production/predict", json=body, timeout=60)
leaked = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED or m == "safetensors.torch")
print(json.dumps({
    "runner": type(runner).__name__, "auto": type(auto).__name__, "by_ref": type(by_ref).__name__,
    "version": by_ref.version, "repr": repr(by_ref), "out": {k: v.tolist() for k, v in out.items()},
    "by_ref_equal": all(np.array_equal(by_ref.run("rollout", inputs)[k], v) for k, v in out.items()),
    "torch_error": torch_error, "status": resp.status_code, "served": served,
    "plain": [plain.status_code, plain.json().get("detail", "")], "leaked": leaked}))
"""


def test_onnx_path_pulls_loads_predicts_and_serves_without_torch(tmp_path, exported, exported_v2):
    """With torch (and the training stack) unimportable: the CLI pull, load_dir(backend="onnx"), the
    default backend, load("name@alias"), a rollout and the service's predict all work and agree with
    torch; the torch backend, and the service for an export without ONNX graphs, say which extra they
    need; torch was never imported."""
    import numpy as np
    from serve_fixtures import observation

    from contactkit.serve.runtime import load_dir

    reg = Registry(tmp_path / "store", cache_dir=tmp_path / "c")
    reg.push(exported, "spatula")
    reg.alias("spatula", 1, "production")
    reg.push(exported_v2, "plain")  # exported with --no-onnx: only torch runs it
    reg.alias("plain", 1, "production")
    points, wrench, actions, X = observation(B=2, P=40, T=3, seed=5)
    inputs = {"points": points.numpy(), "wrench_hist": wrench.numpy(), "actions": actions.numpy(),
              "X_WE0": X.numpy()}
    np.savez(tmp_path / "inputs.npz", **inputs)
    ref = load_dir(exported, backend="torch").run("rollout", inputs)  # the torch module, in this process

    proc = subprocess.run([sys.executable, "-c", NO_TORCH, json.dumps(BLOCKED), str(tmp_path / "store"),
                           str(tmp_path / "robot-cache"), str(tmp_path / "robot-model"), str(tmp_path / "inputs.npz")],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["leaked"] == []
    assert got["runner"] == got["auto"] == got["by_ref"] == "OnnxContactDynamicsRunner"
    assert got["version"] == 1 and got["by_ref_equal"]
    assert got["repr"] == "OnnxContactDynamicsRunner(spatula:1, variant=full)"
    assert (tmp_path / "robot-model" / "MANIFEST.json").is_file()
    assert set(got["out"]) == set(ref)
    for k, v in ref.items():
        assert np.allclose(np.asarray(got["out"][k]), v, atol=1e-4), k
    assert "contactkit[export]" in got["torch_error"]
    assert got["status"] == 200, got["served"]
    assert got["served"]["version"] == 1
    for k, v in ref.items():
        assert np.allclose(np.asarray(got["served"]["outputs"][k]), v, atol=1e-4), k
    status, detail = got["plain"]
    assert status == 500 and "plain:1" in detail and "contactkit[export]" in detail and "no ONNX" in detail


# Names whose use needs Python 3.11+ (the robot PC may run 3.10: ROS 2 Humble).
NEW_IN_311 = {("hashlib", "file_digest"), ("datetime", "UTC"), ("asyncio", "TaskGroup"), ("asyncio", "timeout"),
              ("asyncio", "Runner"), ("contextlib", "chdir"), ("itertools", "batched"), ("enum", "StrEnum"),
              ("typing", "Self"), ("typing", "LiteralString"), ("typing", "Never"), ("typing", "assert_never"),
              ("typing", "reveal_type"), ("typing", "Required"), ("typing", "NotRequired"), ("typing", "override"),
              ("typing", "Unpack"), ("typing", "TypeVarTuple"), ("logging", "getLevelNamesMapping")}
NEW_MODULES_311 = {"tomllib", "wsgiref.types"}


def py311_uses(path: str) -> list[str]:
    """Uses of 3.11+ syntax or names in one source file (what Python 3.10 cannot run)."""
    import ast

    src = open(path, encoding="utf-8").read()
    found = []
    try:
        tree = ast.parse(src, path, feature_version=(3, 10))
    except SyntaxError as exc:
        return [f"{path}:{exc.lineno}: {exc.msg}"]
    for node in ast.walk(tree):
        if type(node).__name__ == "TryStar":
            found.append(f"{path}:{node.lineno}: except*")
        elif isinstance(node, ast.Import):
            found += [f"{path}:{node.lineno}: import {a.name}" for a in node.names if a.name in NEW_MODULES_311]
        elif isinstance(node, ast.ImportFrom):
            if node.module in NEW_MODULES_311:
                found.append(f"{path}:{node.lineno}: from {node.module}")
            found += [f"{path}:{node.lineno}: from {node.module} import {a.name}" for a in node.names
                      if (node.module, a.name) in NEW_IN_311]
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            if (node.value.id, node.attr) in NEW_IN_311:
                found.append(f"{path}:{node.lineno}: {node.value.id}.{node.attr}")
    return found


def test_robot_modules_import_without_torch_and_run_on_python_310():
    """The modules the robot imports (families, the family's ONNX half, runtime, registry, service, the
    CLI and what its parser loads) import with torch unimportable; the torch half and the export path
    say which extra; and none of them uses 3.11+ syntax or names (test_robot_install.py runs them on 3.10)."""
    code = BLOCKER + r"""
import contactkit.cli, contactkit.cli.serve
import contactkit.serve.families as F, contactkit.serve.family_contact_dynamics as CD
import contactkit.serve.family_deformable_rigid as DR
import contactkit.serve.family_tactile as TA
import contactkit.serve.runtime, contactkit.serve.registry, contactkit.serve.service, contactkit.serve.spec
from contactkit.errors import MissingExtraError
assert not F.torch_available()
assert F.get_serve_family("contact_dynamics") is F.SERVE_FAMILIES.get("contact_dynamics") is CD.SERVE_FAMILY
assert F.get_serve_family("deformable_rigid") is DR.SERVE_FAMILY
assert [F.get_serve_family(n) for n in ("tactile_depth", "tactile_displacement", "tactile_wrench")] == [
    TA.DEPTH_SERVE, TA.DISPLACEMENT_SERVE, TA.WRENCH_SERVE]
import contactkit.models.cqp  # the rollout's contact QP: numpy and clarabel
for call in (lambda: CD.ContactDynamicsPredictor, lambda: F.get_serve_family("contact_dynamics").build({}, {}),
             lambda: F.get_serve_family("deformable_rigid").build({}, {}),
             *(lambda n=n: F.get_serve_family(n).build({}, {}) for n in ("tactile_depth", "tactile_displacement",
                                                                          "tactile_wrench"))):
    try:
        call()
        raise SystemExit("no MissingExtraError")
    except MissingExtraError as exc:
        assert "contactkit[export]" in str(exc), exc
from contactkit.serve.export import export_model
try:
    export_model("x.pt", "out")
    raise SystemExit("export ran without torch")
except MissingExtraError as exc:
    assert "contactkit[export]" in str(exc), exc
assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules)
contactkit.cli.build_parser()
import json
print(json.dumps(sorted(m.__file__ for n, m in sys.modules.items()
                        if n.split(".")[0] == "contactkit" and getattr(m, "__file__", None))))
"""
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(["torch"])], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    files = json.loads(proc.stdout.strip().splitlines()[-1])
    names = {f.replace("\\", "/").split("/contactkit/", 1)[-1] for f in files}
    assert {"serve/runtime.py", "serve/family_contact_dynamics.py", "serve/service.py", "cli/serve.py",
            "serve/family_deformable_rigid.py", "models/cqp.py", "serve/family_tactile.py"} <= names
    assert not {"serve/family_contact_dynamics_torch.py", "serve/family_deformable_rigid_torch.py",
                "serve/family_tactile_torch.py"} & names
    assert [u for f in files for u in py311_uses(f)] == []


def test_the_311_check_finds_what_310_cannot_run(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import hashlib, tomllib\nfrom typing import Self\nhashlib.file_digest\n"
                   "try:\n    pass\nexcept* ValueError:\n    pass\n")
    assert py311_uses(str(bad))  # except* is a syntax error for the 3.10 grammar
    bad.write_text("import hashlib, tomllib\nfrom typing import Self\nx = hashlib.file_digest\n")
    assert [u.split(": ", 1)[1] for u in py311_uses(str(bad))] == [
        "import tomllib", "from typing import Self", "hashlib.file_digest"]


def test_variants_match_the_model_config():
    """The torch-free variant lists of the family modules are the typed configs'."""
    from contactkit.models.contact_dynamics import VARIANTS
    from contactkit.models.deformable_rigid import ENVS
    from contactkit.serve import family_contact_dynamics as CD
    from contactkit.serve import family_deformable_rigid as DR

    assert CD.VARIANTS == VARIANTS and DR.ENVS == ENVS
    from contactkit.models.tactile import TARGETS
    from contactkit.serve import family_tactile as TA

    assert TA.TARGETS == TARGETS and {f for _, (m, t) in TA.FAMILIES.items() for f in [t] if t} == set(TARGETS)


CQP_ALONE = r"""
import importlib.abc, json, sys
# What the `serve` extra's contact QP may use: the standard library, contactkit and what `clarabel` pulls in
# (numpy, scipy, cffi). Everything else is refused, torch and the pipeline and serving stacks included.
ALLOWED = set(json.loads(sys.argv[1])) | set(sys.stdlib_module_names)

class OnlyTheQPsDependencies(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.split(".")[0]
        if top not in ALLOWED and not top.startswith("_sysconfigdata"):  # (the interpreter's build data)
            raise ImportError(f"not a dependency of the contact QP: {name}")
        return None

sys.meta_path.insert(0, OnlyTheQPsDependencies())
import numpy as np
from contactkit.models.cqp import ContactQP, CqpStatus, build_step

V = np.array([[-0.04, -0.06], [0.04, -0.06], [0.04, 0.06], [-0.04, 0.06]])
args = dict(q_WB=[0.0, 0.06, 0.0], vertices_B=V, com_B=[0.0, 0.0], mass=0.4, mu=0.5, p_W_tool=[-0.04, 0.06],
            f_W_tool=[1.0, 0.0])
qp = ContactQP()
one = qp.solve(build_step(**args))
lifted = qp.solve(build_step(**{**args, "q_WB": [0.0, 0.07, 0.0]}))
batch = qp.solve_batch(**{k: np.broadcast_to(np.asarray(v, float), (3,) + np.shape(v)) for k, v in args.items()})
print(json.dumps({"status": int(one.status), "forces": one.f_W_contacts.tolist(), "f_hat": one.f_W_tool_hat.tolist(),
                  "lifted": int(lifted.status), "batch": batch.f_W_contacts.tolist()}))
"""


CQP_DEPENDENCIES = ["contactkit", "numpy", "scipy", "clarabel", "cffi", "_cffi_backend"]
"""Top-level packages CQP_ALONE lets the contact QP import besides the standard library."""


def check_cqp_alone(stdout: str) -> None:
    """CQP_ALONE's answers against this process's own solve."""
    import numpy as np

    from contactkit.models.cqp import ContactQP, CqpStatus, build_step

    got = json.loads(stdout.strip().splitlines()[-1])
    V = np.array([[-0.04, -0.06], [0.04, -0.06], [0.04, 0.06], [-0.04, 0.06]])
    ref = ContactQP().solve(build_step([0.0, 0.06, 0.0], V, [0.0, 0.0], 0.4, 0.5, [-0.04, 0.06], [1.0, 0.0]))
    assert got["status"] == CqpStatus.SOLVED and got["lifted"] == CqpStatus.NO_CONTACT
    assert np.allclose(got["forces"], ref.f_W_contacts, atol=1e-9) and np.allclose(got["f_hat"], ref.f_W_tool_hat)
    # Flat on two corners: the table carries the block's weight, in the batch too.
    assert sum(f[1] for f in got["forces"]) == pytest.approx(0.4 * 9.81, abs=0.05)
    assert np.allclose(np.array(got["batch"])[:, :2], ref.f_W_contacts, atol=1e-9)


def test_the_contact_qp_runs_on_the_serve_extras_dependencies_alone():
    """The rollout's contact QP imports and solves (one step, a batch, a step off the table) with nothing but
    the standard library, numpy and clarabel's own dependencies importable, and gives this process's answer.
    (test_robot_install.py runs the same script in a fresh venv with only the ``serve`` extra installed.)"""
    proc = subprocess.run([sys.executable, "-c", CQP_ALONE, json.dumps(CQP_DEPENDENCIES)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    check_cqp_alone(proc.stdout)
