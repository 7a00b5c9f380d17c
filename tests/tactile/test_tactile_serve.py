"""Serving the tactile families (docs/tactile.md, "Serving"): each exports its network to ONNX (parity on real
frames), the ONNX runner answers as the torch predictor, a frame without contact gives an empty cloud, the
registry CLI round-trips the export, and `contactkit serve run`, torch unimportable, answers predict and
refuses a frame of the wrong size or dtype with a 422 naming the field."""

from __future__ import annotations

import json
import queue
import re
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import onnxruntime as ort
import pytest
import torch

from conftest import DATA
from contactkit.cli import main as cli

FAMILIES = ("tactile_depth", "tactile_displacement", "tactile_wrench")
DEPTH_IN = ("image", "reference", "X_PG", "gel_size_m", "image_axes_G")
GRASP_IN = ("image_left", "image_right", "reference_left", "reference_right", "start_left", "start_right")


def _inputs(tactile_data, family, split="test_unseen"):
    from contactkit.datasets.loader import ShardDataset

    samples = list(ShardDataset(tactile_data / "datasets" / DATA[family], split, shuffle=False))
    names = DEPTH_IN if family == "tactile_depth" else GRASP_IN
    return {k: np.stack([s[k] for s in samples]) for k in names}


@pytest.mark.parametrize("family", FAMILIES)
def test_export_is_parity_checked_and_the_onnx_graph_matches_torch_on_real_frames(family, exported, tactile_runs,
                                                                                tactile_data):
    from contactkit.serve.family_tactile import FAMILIES as MODULES
    from contactkit.train.checkpoint import load_model

    out = exported[family]
    cfg = json.loads((out / "config.json").read_text())
    module = MODULES[family][0]
    assert cfg["family"] == family and list(cfg["modules"]) == [module]
    assert cfg["modules"][module]["parity_max_abs_err"] <= 1e-4
    assert cfg["predict"]["inputs"][0]["shape"] == ["B", 24, 32, 3] and cfg["predict"]["inputs"][0]["dtype"] == "uint8"
    inputs = _inputs(tactile_data, family)
    model, _ = load_model(tactile_runs[family] / "checkpoint.pt")
    sess = ort.InferenceSession(str(out / "onnx" / f"{module}.onnx"), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    got = sess.run(None, {k: inputs[k] for k in names})[0]
    with torch.no_grad():
        ref = model(*(torch.as_tensor(inputs[k]) for k in names)).numpy()
    scale = max(float(np.abs(ref).max()), 1e-12)
    assert np.abs(got - ref).max() <= 1e-4 * scale + 1e-9  # relative: δ is O(1e-3)
    if family == "tactile_depth":
        assert (ref > 0).any()  # the graph is checked where it predicts contact, not only on zeros


@pytest.mark.parametrize("family", FAMILIES)
def test_the_onnx_runner_answers_as_the_torch_predictor(family, exported, tactile_data):
    from contactkit.serve.runtime import load_dir

    inputs = _inputs(tactile_data, family)
    onnx_out = load_dir(exported[family], backend="onnx").run("rollout", inputs)
    torch_out = load_dir(exported[family], backend="torch").run("rollout", inputs)
    assert set(onnx_out) == set(torch_out)
    for k, v in torch_out.items():
        if v.dtype == bool:
            assert (onnx_out[k] == v).mean() > 0.95, k  # a norm within float error of ε may flip
        else:
            assert onnx_out[k].shape == v.shape, k
            np.testing.assert_allclose(onnx_out[k], v, atol=1e-5, rtol=1e-4, err_msg=k)
    if family == "tactile_depth":
        B = len(inputs["image"])
        assert onnx_out["points"].shape[0] == int(onnx_out["mask"].sum()) > 0
        assert set(np.unique(onnx_out["points_sample"])) <= set(range(B))
    if family == "tactile_displacement":
        T = onnx_out["delta_T"]
        np.testing.assert_allclose(T[:, :3, :3] @ T[:, :3, :3].transpose(0, 2, 1), np.broadcast_to(np.eye(3), (len(T), 3, 3)),
                                   atol=1e-9)


def test_a_frame_without_contact_gives_an_empty_cloud(exported, tactile_data):
    """Where the predicted depth has no pixel over the threshold the answer is an empty cloud, (0, 3), which
    the service writes as []; not an error. (The tiny fit is not trusted to predict no contact on a frame,
    so the depth is the one an untouched gel gives: zero.) A non-rigid X_PG is refused naming it."""
    from contactkit.serve import spec as S
    from contactkit.serve.family_tactile import finish_predict
    from contactkit.serve.runtime import load_dir

    inputs = _inputs(tactile_data, "tactile_depth")
    runner = load_dir(exported["tactile_depth"], backend="onnx")
    depth = runner.run("depth_net", inputs)["depth"]
    out = finish_predict("tactile_depth", runner.config, inputs, {"depth": np.zeros_like(depth)})
    assert out["points"].shape == (0, 3) and out["points_sample"].shape == (0,) and not out["mask"].any()
    assert S.encode_outputs(out, check_finite=True)["points"] == []
    one = finish_predict("tactile_depth", runner.config, inputs, {"depth": np.where(np.arange(len(depth))[:, None, None] == 1, depth, 0)})
    assert set(one["points_sample"].tolist()) <= {1} and len(one["points"]) == int((depth[1] > 5e-5).sum())
    with pytest.raises(Exception, match="X_PG"):
        runner.run("rollout", {**inputs, "X_PG": inputs["X_PG"] * 2})


SERVE_RUN = r"""
import importlib.abc, sys

class NoTorch(importlib.abc.MetaPathFinder):  # the robot PC's `serve` extra: no torch
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "lightning") or name == "safetensors.torch":
            raise ImportError(f"not installed on the robot PC: {name}")

sys.meta_path.insert(0, NoTorch())
from contactkit.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _tree(path):
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_registry_round_trip_and_serve_run_answers_predict_and_refuses_bad_frames(exported, tactile_data, tmp_path,
                                                                                 capsys):
    from contactkit.serve.runtime import load_dir

    store = tmp_path / "store"
    for family in FAMILIES:
        assert cli(["registry", "push", str(exported[family]), family, "--registry", str(store)]) == 0
        assert cli(["registry", "alias", family, "1", "production", "--registry", str(store)]) == 0
        dest = tmp_path / f"pulled_{family}"
        assert cli(["registry", "pull", f"{family}@production", "--to", str(dest), "--registry", str(store),
                    "--cache", str(tmp_path / "cache")]) == 0
        pulled = _tree(dest)
        assert json.loads(pulled.pop("MANIFEST.json"))["version"] == 1 and pulled == _tree(exported[family])
    capsys.readouterr()

    proc = subprocess.Popen([sys.executable, "-c", SERVE_RUN, "serve", "run", "--registry", str(store), "--port", "0",
                             "--cache", str(tmp_path / "service-cache")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(line) for line in proc.stderr], daemon=True).start()
        url, seen, deadline = None, [], time.monotonic() + 120
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                seen.append(lines.get(timeout=1))
            except queue.Empty:
                continue
            m = re.search(r"listening on (http://[^\s,]+)", seen[-1])
            url = m.group(1) if m else None
        assert url, "contactkit serve run did not start:\n" + "".join(seen)[-3000:]
        for family in FAMILIES:
            inputs = {k: v[:3] for k, v in _inputs(tactile_data, family).items()}
            ref = load_dir(exported[family], backend="onnx").run("rollout", inputs)
            post = lambda body: httpx.post(f"{url}/v1/models/{family}@production/predict", json=body,  # noqa: E731
                                           timeout=120)
            resp = post({"inputs": {k: v.tolist() for k, v in inputs.items()}})
            assert resp.status_code == 200, resp.text[:2000]
            outputs = resp.json()["outputs"]
            assert set(outputs) == set(ref)
            for k, v in ref.items():
                np.testing.assert_allclose(np.array(outputs[k], dtype=v.dtype).reshape(v.shape), v, atol=1e-6,
                                           err_msg=f"{family}: {k}")
            first = "image" if family == "tactile_depth" else "image_left"
            small = {k: v.tolist() for k, v in inputs.items()}
            small[first] = inputs[first][:, :12].tolist()  # a frame of the wrong size
            bad = post({"inputs": small})
            assert bad.status_code == 422 and bad.json()["detail"].startswith(f"{first}:"), bad.text[:300]
            floats = {k: v.tolist() for k, v in inputs.items()}
            floats[first] = (inputs[first] / 255.0).tolist()  # floats where uint8 pixels belong
            bad = post({"inputs": floats})
            assert bad.status_code == 422 and bad.json()["detail"].startswith(f"{first}:"), bad.text[:300]
            b64 = {k: v.tolist() for k, v in inputs.items()}
            b64[first] = {"dtype": "float32", "shape": list(inputs[first].shape),
                          "b64": __import__("base64").b64encode(inputs[first].astype(np.float32).tobytes()).decode()}
            bad = post({"inputs": b64})
            assert bad.status_code == 422 and "uint8" in bad.json()["detail"] and bad.json()["detail"].startswith(first)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
