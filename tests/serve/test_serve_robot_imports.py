"""The robot-side path needs only the ``serve`` extra: it runs with the training stack blocked.

A subprocess installs an import blocker (a ``sys.meta_path`` finder that raises
ImportError for the pipeline/training/simulation packages), then pulls a model
over HTTP from a real service, loads it, runs encode/step/decode and one MPPI
command, and checks the pulled ONNX graph with onnxruntime.
"""

from __future__ import annotations

import json
import subprocess
import sys

from contactkit.serve.registry import Registry
from contactkit.serve.service import BackgroundServer, create_app

BLOCKED = ["lightning", "pytorch_lightning", "lightning_fabric", "hydra", "omegaconf", "zarr", "webdataset",
           "open3d", "ray", "pydrake", "wandb", "mcap", "mcap_ros2", "cv2", "trimesh", "plyfile",
           "matplotlib", "pytorch_mppi", "skimage"]

ROBOT = r"""
import importlib.abc, json, sys
BLOCKED = set(json.loads(sys.argv[1]))

class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked on the robot PC: {name}")
        return None

sys.meta_path.insert(0, Blocker())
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
