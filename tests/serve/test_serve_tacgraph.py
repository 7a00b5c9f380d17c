"""The ``tacgraph`` serve family: an estimator's export (config + grid SDF artifacts), the registry round
trip, the service's ``estimate`` call against the in-process estimator, and the robot side without torch,
open3d, Lightning or pipeline code (docs/serving.md, "Estimators")."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gtsam")

from benchmarks.tacgraph_scene import make_scene  # noqa: E402
from contactkit.errors import ContactkitError, SchemaError  # noqa: E402
from contactkit.models.tacgraph import TacGraph, TacGraphConfig  # noqa: E402
from contactkit.serve import load  # noqa: E402
from contactkit.serve.family_tacgraph import estimate_outputs, export_tacgraph  # noqa: E402
from contactkit.serve.registry import IntegrityError, Registry  # noqa: E402
from contactkit.serve.service import BackgroundServer, create_app  # noqa: E402
from contactkit.serve.spec import tensor_to_b64  # noqa: E402
from test_serve_robot_imports import BLOCKER  # noqa: E402  (the robot-side scripts' import blocker)

CFG = TacGraphConfig(particles=4)
N_POKES = 3


@pytest.fixture(scope="module")
def scene():
    return make_scene("box", n_tactile=150, n_object=200, n_pokes=N_POKES)


@pytest.fixture(scope="module")
def exported(scene, tmp_path_factory) -> Path:
    return export_tacgraph(tmp_path_factory.mktemp("tg") / "tacgraph-box", scene.object_sdf, scene.env_sdf,
                           scene.object_points, CFG, object_name="box", environment_name="plate_with_step")


def steps(scene, t: int) -> dict[str, np.ndarray]:
    """The estimate call's inputs with the first ``t`` pokes."""
    p = scene.pokes[:t]
    return {"tactile_points": scene.tactile, "g": np.array([x.g for x in p]).reshape(t, 4, 4),
            "delta": np.array([x.delta for x in p]).reshape(t, 4, 4),
            "wrench": np.array([x.wrench for x in p]).reshape(t, 6)}


def in_process(scene, t: int, contact=None) -> dict[str, np.ndarray]:
    tg = TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, CFG)
    est = tg.start(scene.tactile)
    for i, p in enumerate(scene.pokes[:t]):
        est = tg.update(p.g, p.delta, p.wrench, None if contact is None else bool(contact[i]))
    return estimate_outputs(est)


def test_the_export_holds_the_config_and_hashed_sdf_artifacts(exported, scene):
    cfg = json.loads((exported / "config.json").read_text())
    assert cfg["family"] == "tacgraph" and cfg["model_config"]["particles"] == 4
    assert set(cfg["artifacts"]) == {"object_sdf", "env_sdf"}
    for a in cfg["artifacts"].values():
        assert (exported / a["file"]).is_file() and a["format"] == "contactkit-grid-sdf" and a["version"] == 1
    assert cfg["predict"]["outputs"][-1]["shape"] == [4, 4, 4]  # K fixed from the config
    runner = load(exported, backend="torch")  # an estimator: the same runner whichever backend
    assert type(runner).__name__ == "TacGraphRunner"
    np.testing.assert_array_equal(runner.object_points, scene.object_points)
    np.testing.assert_array_equal(runner.env_sdf.values, scene.env_sdf.values.astype(np.float32))


def test_registry_push_pull_round_trips_the_artifacts_and_refuses_a_changed_one(exported, tmp_path, scene):
    reg = Registry(tmp_path / "store", cache_dir=tmp_path / "cache")
    manifest = reg.push(exported, "tacgraph-box")
    assert {"artifacts/object_sdf.npz", "artifacts/env_sdf.npz", "model.safetensors"} <= set(manifest["files"])
    pulled = reg.pull("tacgraph-box:1", to=tmp_path / "pulled")
    for rel in ("artifacts/object_sdf.npz", "artifacts/env_sdf.npz"):
        assert (pulled / rel).read_bytes() == (exported / rel).read_bytes()
    t = 2
    got = load(pulled).run("estimate", steps(scene, t))
    want = in_process(scene, t)
    for k, v in want.items():
        np.testing.assert_allclose(got[k], v, atol=1e-12, err_msg=k)
    # a changed artifact: the pulled tree fails its manifest, a plain directory its recorded sha256
    (pulled / "artifacts/env_sdf.npz").write_bytes((exported / "artifacts/object_sdf.npz").read_bytes())
    with pytest.raises(IntegrityError, match="env_sdf.npz does not match its sha256"):
        load(pulled)
    (pulled / "MANIFEST.json").unlink()
    with pytest.raises(SchemaError, match="env_sdf.npz: does not match the sha256 recorded at export"):
        load(pulled)


def test_service_estimate_per_poke_matches_the_in_process_estimator(exported, tmp_path, scene):
    import httpx

    reg = Registry(tmp_path / "store", cache_dir=tmp_path / "cache")
    reg.push(exported, "tacgraph-box")
    reg.alias("tacgraph-box", 1, "production")
    with BackgroundServer(create_app(tmp_path / "store", cache_dir=tmp_path / "sc")) as url:
        post = lambda body: httpx.post(f"{url}/v1/models/tacgraph-box@production/predict", json=body, timeout=120)
        for t in range(1, N_POKES + 1):  # one call per poke step, each carrying the steps so far
            resp = post({"module": "estimate", "inputs": {k: v.tolist() for k, v in steps(scene, t).items()}})
            assert resp.status_code == 200, resp.text
            got, want = resp.json()["outputs"], in_process(scene, t)
            for k, v in want.items():
                np.testing.assert_allclose(np.asarray(got[k], dtype=v.dtype), v, atol=1e-9, err_msg=f"{k} t={t}")
        # a step the wrench model calls free adds no contact: c_t and f_t come back null
        inputs = {k: v.tolist() for k, v in steps(scene, 2).items()}
        resp = post({"module": "estimate", "inputs": {**inputs, "contact": [True, False]}})
        assert resp.status_code == 200, resp.text
        out = resp.json()["outputs"]
        assert out["in_contact"] == [True, False] and out["contact_points"][1] == [None] * 3
        np.testing.assert_allclose(out["weights"], in_process(scene, 2, contact=[True, False])["weights"], atol=1e-9)
        # bad input: no tactile point and no vision; a NaN model output
        no_touch = {k: v for k, v in inputs.items() if k != "tactile_points"}  # omitted: neither sensor in contact
        resp = post({"module": "estimate", "inputs": no_touch})
        assert resp.status_code == 422 and "unobservable" in resp.json()["detail"]
        assert "\n" not in resp.json()["detail"]
        empty = tensor_to_b64(np.zeros((0, 3)))  # sizes are at least 1: an empty cloud is refused, naming it
        resp = post({"module": "estimate", "inputs": {**inputs, "tactile_points": empty}})
        assert resp.status_code == 422 and resp.json()["detail"].startswith("tactile_points:")
        resp = post({"module": "estimate", "inputs": {**no_touch, "visual_points": scene.tactile.tolist()}})
        assert resp.status_code == 200, resp.text  # vision alone observes the rest pose
        bad = np.asarray(inputs["wrench"])
        bad[1, 2] = np.nan
        resp = httpx.post(f"{url}/v1/models/tacgraph-box@production/predict", timeout=60,
                          content=json.dumps({"module": "estimate", "inputs": {**inputs, "wrench": bad.tolist()}}),
                          headers={"content-type": "application/json"})
        assert resp.status_code == 422 and "wrench" in resp.json()["detail"]


def test_a_config_over_the_limits_is_refused_before_loading(exported, tmp_path):
    import shutil

    d = tmp_path / "big"
    shutil.copytree(exported, d)
    cfg = json.loads((d / "config.json").read_text())
    cfg["model_config"]["particles"] = 10_000
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ContactkitError, match=r"particles = 10000: must be an integer in 1\.\.256"):
        load(d)


# --------------------------------------------------------------------------- the robot side

ROBOT = BLOCKER + r"""
import numpy as np
from contactkit.serve import load
from contactkit.serve.registry import Registry

store, cache, inputs_file = sys.argv[2:5]
runner = load("tacgraph-box@production", registry=store, cache_dir=cache)
inputs = dict(np.load(inputs_file))
out = runner.run("estimate", inputs)
tg = runner.estimator()  # the in-process estimator over the pulled artifacts, stepped by the caller
est = tg.start(inputs["tactile_points"])
for g, d, w in zip(inputs["g"], inputs["delta"], inputs["wrench"]):
    est = tg.update(g, d, w)
leaked = sorted(m for m in sys.modules if m in BLOCKED or m.split(".")[0] in BLOCKED)
print(json.dumps({"out": {k: np.asarray(v, float).tolist() for k, v in out.items()}, "leaked": leaked,
                  "stepped_equal": bool(np.array_equal(est.rest_pose, out["rest_pose"]))}))
"""

ROBOT_BLOCKED = ["torch", "torchvision", "safetensors.torch", "onnx", "lightning", "pytorch_lightning",
                 "lightning_fabric", "hydra", "omegaconf", "open3d", "trimesh", "zarr", "webdataset", "ray",
                 "pydrake", "wandb", "matplotlib", "cv2", "contactkit.pipeline", "contactkit.train",
                 "contactkit.datasets", "contactkit.sim"]


def test_robot_runs_tacgraph_from_the_registry_with_serve_and_tacgraph_deps_only(exported, tmp_path, scene):
    reg = Registry(tmp_path / "store", cache_dir=tmp_path / "c")
    reg.push(exported, "tacgraph-box")
    reg.alias("tacgraph-box", 1, "production")
    inputs = steps(scene, N_POKES)
    np.savez(tmp_path / "inputs.npz", **inputs)
    proc = subprocess.run([sys.executable, "-c", ROBOT, json.dumps(ROBOT_BLOCKED), str(tmp_path / "store"),
                           str(tmp_path / "robot-cache"), str(tmp_path / "inputs.npz")],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["leaked"] == [] and got["stepped_equal"]
    want = in_process(scene, N_POKES)
    for k, v in want.items():
        np.testing.assert_allclose(np.asarray(got["out"][k]), v.astype(float), atol=1e-12, err_msg=k)
