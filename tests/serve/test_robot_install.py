"""The robot PC's install: ``pip install '.[serve]'`` on Python 3.10 and 3.12, no torch (slow: it downloads wheels).

An exported model (made here, on the development Python) is pushed to a local
registry directory. For each interpreter (ROS 2 Humble runs 3.10, Jazzy 3.12;
skipped, saying why, when it is not installed) a fresh venv gets the package
with its ``serve`` extra, non-editable, from a copy of the source tree. In that
venv: ``import torch`` fails; the ``contactkit`` entry point pulls
``spatula@production``; ``load_dir(DIR, backend="onnx")`` and the default
backend give the onnxruntime runner, whose rollout must match the ONNX rollout
here; ``contactkit serve run`` answers a predict over HTTP with the same
outputs, all without torch ever being imported; and the chapter V contact QP
solves with only the standard library and the extra's numpy and clarabel
(with its scipy and cffi) importable.
"""

from __future__ import annotations

import glob
import json
import os
import queue
import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from serve_fixtures import observation
from test_serve_robot_imports import CQP_ALONE, CQP_DEPENDENCIES, check_cqp_alone

from contactkit.serve.registry import Registry
from contactkit.serve.runtime import load_dir

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
PIP_TIMEOUT = 1200

ROBOT = r"""
import json, sys
import numpy as np
from contactkit.serve.runtime import load_dir

model_dir, inputs_file, out_file = sys.argv[1:4]
inputs = dict(np.load(inputs_file))
runner = load_dir(model_dir, backend="onnx")
auto = load_dir(model_dir)
out = runner.run("rollout", inputs)
np.savez(out_file, **out)
print(json.dumps({"python": list(sys.version_info[:2]), "runner": type(runner).__name__,
                  "auto": type(auto).__name__, "version": runner.version,
                  "torch_imported": any(m == "torch" or m.startswith("torch.") for m in sys.modules)}))
"""


def find_python(minor: int) -> str | None:
    """An interpreter for Python 3.<minor>: ``python3.<minor>`` on PATH if it runs, else an installed
    pyenv version's (its shim fails unless that version is selected)."""
    name = f"python3.{minor}"
    candidates = [shutil.which(name)]
    pyenv = shutil.which("pyenv")
    if pyenv:
        root = subprocess.run([pyenv, "root"], capture_output=True, text=True).stdout.strip()
        if root:
            candidates += sorted(glob.glob(os.path.join(root, "versions", f"3.{minor}.*", "bin", name)), reverse=True)
    for exe in candidates:
        if not exe:
            continue
        probe = subprocess.run([exe, "-c", "import sys, venv; print(*sys.version_info[:2])"],
                               capture_output=True, text=True)
        if probe.returncode == 0 and probe.stdout.split() == ["3", str(minor)]:
            return exe
    return None


def source_copy(dest: Path) -> Path:
    """What a non-editable install of the repository reads, copied: pip builds in the source tree."""
    dest.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, dest / name)
    shutil.copytree(ROOT / "src", dest / "src", ignore=shutil.ignore_patterns("*.egg-info", "__pycache__"))
    return dest


@pytest.fixture(scope="module")
def robot_store(exported, tmp_path_factory):
    """(store, inputs.npz, the ONNX rollout on this Python): spatula@production -> 1."""
    root = tmp_path_factory.mktemp("robot-install")
    reg = Registry(root / "store", cache_dir=root / "cache")
    reg.push(exported, "spatula")
    reg.alias("spatula", 1, "production")
    points, wrench, actions, X = observation(B=3, P=48, T=4, seed=11)
    inputs = {"points": points.numpy(), "wrench_hist": wrench.numpy(), "actions": actions.numpy(),
              "X_WE0": X.numpy()}
    np.savez(root / "inputs.npz", **inputs)
    ref = load_dir(exported, backend="onnx").run("rollout", inputs)
    return root / "store", root / "inputs.npz", ref


def _serve(contactkit: Path, store: Path, cache: Path, env: dict) -> tuple[subprocess.Popen, str]:
    """``contactkit serve run --port 0`` in the venv; (process, url) once it names its address."""
    proc = subprocess.Popen([str(contactkit), "serve", "run", "--registry", str(store), "--port", "0",
                             "--cache", str(cache)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=env)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stderr], daemon=True).start()
    seen, deadline = [], time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=1)
        except queue.Empty:
            if proc.poll() is not None:
                break
            continue
        seen.append(line)
        m = re.search(r"listening on (http://[^\s,]+)", line)
        if m:
            return proc, m.group(1)
    proc.kill()
    proc.wait()
    raise AssertionError("contactkit serve run did not start:\n" + "".join(seen)[-3000:])


@pytest.mark.parametrize("minor", [10, 12])
def test_serve_extra_installs_pulls_loads_predicts_and_serves_without_torch(minor, robot_store, tmp_path):
    python = find_python(minor)
    if python is None:
        pytest.skip(f"Python 3.{minor} is not installed (no working python3.{minor} on PATH, no pyenv 3.{minor}.x)")
    store, inputs_file, ref = robot_store
    venv = tmp_path / "venv"
    subprocess.run([python, "-m", "venv", str(venv)], check=True, timeout=300)
    vpy, contactkit = venv / "bin" / "python", venv / "bin" / "contactkit"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(PIP_DISABLE_PIP_VERSION_CHECK="1", OMP_NUM_THREADS="1")
    src = source_copy(tmp_path / "src-copy")
    pip = subprocess.run([str(vpy), "-m", "pip", "install", "--quiet", f"{src}[serve]"],
                         capture_output=True, text=True, timeout=PIP_TIMEOUT, env=env)
    assert pip.returncode == 0, pip.stderr[-3000:]

    no_torch = subprocess.run([str(vpy), "-c", "import torch"], capture_output=True, text=True, env=env)
    assert no_torch.returncode != 0 and "No module named 'torch'" in no_torch.stderr, no_torch.stderr

    # The chapter V rollout's contact QP, on what the serve extra installed (and nothing else importable).
    cqp = subprocess.run([str(vpy), "-c", CQP_ALONE, json.dumps(CQP_DEPENDENCIES)], capture_output=True, text=True,
                         timeout=300, env=env, cwd=tmp_path)
    assert cqp.returncode == 0, cqp.stderr[-3000:]
    check_cqp_alone(cqp.stdout)

    dest = tmp_path / "model"
    pull = subprocess.run([str(contactkit), "registry", "pull", "spatula@production", "--to", str(dest),
                           "--registry", str(store), "--cache", str(tmp_path / "robot-cache")],
                          capture_output=True, text=True, timeout=300, env=env)
    assert pull.returncode == 0, pull.stderr[-3000:]
    assert Path(pull.stdout.strip().splitlines()[-1]) == dest and (dest / "MANIFEST.json").is_file()

    run = subprocess.run([str(vpy), "-c", ROBOT, str(dest), str(inputs_file), str(tmp_path / "out.npz")],
                         capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    info = json.loads(run.stdout.strip().splitlines()[-1])
    assert info == {"python": [3, minor], "runner": "OnnxContactDynamicsRunner",
                    "auto": "OnnxContactDynamicsRunner", "version": 1, "torch_imported": False}
    got = dict(np.load(tmp_path / "out.npz"))
    assert set(got) == set(ref)
    for k, v in ref.items():
        assert got[k].shape == v.shape and np.allclose(got[k], v, rtol=1e-5, atol=1e-6), k

    proc, url = _serve(contactkit, store, tmp_path / "service-cache", env)
    try:
        inputs = dict(np.load(inputs_file))
        resp = httpx.post(f"{url}/v1/models/spatula@production/predict",
                          json={"inputs": {k: v.tolist() for k, v in inputs.items()}}, timeout=120)
        assert resp.status_code == 200, resp.text[:2000]
        body = resp.json()
        assert body["version"] == 1
        for k, v in ref.items():
            assert np.allclose(np.asarray(body["outputs"][k]), v, rtol=1e-5, atol=1e-6), k
        health = httpx.get(f"{url}/healthz", timeout=30).json()
        assert health["models_loaded"] == 1
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
