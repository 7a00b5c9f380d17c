"""Serving the chapter V family (docs/deformable-rigid.md, "Serving"): a tiny fit on the job's shards,
exported through the CLI; each ONNX module against torch on real windows; the ONNX runner's rollout
against the torch predictor's and the training evaluation's contact QP; NaN forces and the QP status
where it does not solve; and, with torch unimportable, the ONNX rollout and one request through the
service on 127.0.0.1."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import onnxruntime as ort
import pytest
import torch

from contactkit.cli import main as cli

TINY = ["model.pointnet_widths=[8,16]", "model.pointnet_head=[8]", "model.latent=16", "model.tool_embed=8",
        "model.vertex_embed=8", "model.action_embed=8", "model.fuse_hidden=[16]", "model.dynamics_hidden=[16]",
        "model.motion_hidden=[16]", "model.tool_hidden=[16]", "batch_size=2", "logger=csv",
        "trainer.enable_progress_bar=false", "trainer.max_epochs=1", "eval_split=test_unseen"]


@pytest.fixture(scope="module")
def served(dr_job, tmp_path_factory):
    """(export dir, the torch model of the checkpoint, shards): one epoch of dr_cpu, then `serve export`."""
    from contactkit.train.checkpoint import load_model

    shards = dr_job[1] / "datasets" / "deformable_rigid"
    root = tmp_path_factory.mktemp("dr_serve")
    assert cli(["train", "fit", "model=deformable_rigid", f"data={shards}", "trainer=cpu", "experiment=dr_cpu",
                f"run_dir={root / 'run'}", *TINY]) == 0
    assert cli(["serve", "export", str(root / "run" / "checkpoint.pt"), str(root / "model")]) == 0
    model, _ = load_model(root / "run" / "checkpoint.pt")
    return root / "model", model.eval(), shards


def _batch(shards):
    from contactkit.datasets.loader import ShardDataset
    from contactkit.train.deformable_rigid import _to_batch

    return _to_batch([*ShardDataset(shards, "train", shuffle=False), *ShardDataset(shards, "test_unseen",
                                                                                  shuffle=False)])


def rollout_inputs(b) -> dict[str, np.ndarray]:
    """The rollout's inputs at step 0 of each window of batch ``b``: the observation in E, the poses in W,
    the block polygon (rectangles and triangles in one batch: padded, with polygon_mask) and its com."""
    from contactkit.train.deformable_rigid import block_geometry

    _, vxz_B, com_B, _ = block_geometry(b)
    sides = [int(n) // 2 for n in b["n_vertices"]]  # the prism's first n/2 vertices are its polygon
    N = max(sides)
    polygon = np.zeros((len(sides), N, 2))
    mask = np.zeros((len(sides), N), dtype=bool)
    for i, n in enumerate(sides):
        polygon[i, :n], mask[i, :n] = vxz_B[i, :n], True
        polygon[i, n:] = vxz_B[i, 0]
    return {"tool_points": b["tool_points"][:, 0].numpy(), "object_vertices": b["object_vertices"][:, 0].numpy(),
            "mass": b["mass"].float().numpy(), "friction": b["friction"].float().numpy(),
            "gravity": b["gravity"][:, 0].float().numpy(), "actions": b["action"].float().numpy(),
            "X_WE0": b["X_WE"][:, 0].double().numpy(), "X_WB0": b["X_WB"][:, 0].double().numpy(),
            "polygon_B": polygon, "com_B": com_B, "polygon_mask": mask}


def test_export_writes_three_parity_checked_graphs_that_match_torch_on_real_windows(served):
    out, model, shards = served
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["family"] == "deformable_rigid" and cfg["data"]["kind"] == "deformable_rigid"
    assert sorted(cfg["modules"]) == ["dynamics", "encoder", "heads"]
    for m in cfg["modules"].values():
        assert m["onnx_opset"] == 17 and m["parity_max_abs_err"] <= m["parity_atol"] == 1e-4
    assert [s["name"] for s in cfg["modules"]["heads"]["outputs"]] == ["delta_q", "tool_point", "tool_force"]
    assert cfg["predict"]["limits"]["T"] == 64
    # independent of the export's own check: the dataset's windows (16 padded vertices, 128 points)
    b = _batch(shards)
    B = b["action"].shape[0]
    sess = {m: ort.InferenceSession(str(out / "onnx" / f"{m}.onnx"), providers=["CPUExecutionProvider"])
            for m in cfg["modules"]}
    obs = rollout_inputs(b)
    with torch.no_grad():
        l0 = model.encode(b["tool_points"][:, 0], b["object_vertices"][:, 0], b["mass"], b["friction"],
                          b["gravity"][:, 0])
        l1 = model.step(l0, b["action"][:, 0].float())
        ref = [l0, l1, model.motion(l1), *model.tool(l1)]
    (got_l0,) = sess["encoder"].run(None, {k: obs[k] for k in ("tool_points", "object_vertices", "mass",
                                                               "friction", "gravity")})
    (got_l1,) = sess["dynamics"].run(None, {"latent": l0.numpy(), "a": obs["actions"][:, 0]})
    got = [got_l0, got_l1, *sess["heads"].run(None, {"latent": l1.numpy()})]
    assert got_l0.shape == (B, 16)
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_allclose(g, r.numpy(), atol=1e-4, rtol=0)
    # the tiny fit learned something: the tool force is the data's scale, not the untrained zero
    assert np.abs(got[-1]).max() > 0.1


@pytest.fixture(scope="module")
def rolled(served):
    """(inputs, batch, ONNX rollout, torch rollout) on every window of the shards."""
    from contactkit.serve.runtime import load_dir

    out, _, shards = served
    b = _batch(shards)
    inputs = rollout_inputs(b)
    runner, predictor = load_dir(out, backend="onnx"), load_dir(out, backend="torch")
    assert type(runner).__name__ == "OnnxDeformableRigidRunner"
    assert type(predictor).__name__ == "DeformableRigidPredictor"
    return inputs, b, runner.run("rollout", inputs), predictor.run("rollout", inputs)


def test_the_onnx_rollout_equals_the_torch_predictors_and_the_model(rolled, served):
    from contactkit.models.deformable_rigid import commanded_wrist_poses, compose_block_poses

    inputs, b, onnx_out, torch_out = rolled
    _, model, _ = served
    B, T = inputs["actions"].shape[:2]
    N = inputs["polygon_B"].shape[1]
    shapes = {"delta_q": (B, T, 6), "tool_point": (B, T + 1, 3), "tool_force": (B, T + 1, 3),
              "X_WE": (B, T + 1, 4, 4), "X_WB": (B, T + 1, 4, 4), "table_forces": (B, T + 1, N, 2),
              "table_active": (B, T + 1, N), "cqp_status": (B, T + 1)}
    assert {k: v.shape for k, v in onnx_out.items()} == shapes == {k: v.shape for k, v in torch_out.items()}
    for k in shapes:
        if k in ("table_active", "cqp_status"):
            assert np.array_equal(onnx_out[k], torch_out[k]), k
        else:
            np.testing.assert_allclose(onnx_out[k], torch_out[k], atol=1e-4, rtol=0, equal_nan=True, err_msg=k)
    # the torch predictor is the model's own rollout and pose composition
    with torch.no_grad():
        ref = model(b)
    X_WE = commanded_wrist_poses(b["X_WE"][:, 0].double(), b["action"].double())
    assert torch.allclose(torch.as_tensor(torch_out["delta_q"]), ref["delta_q"], atol=1e-6)
    assert torch.allclose(torch.as_tensor(torch_out["X_WE"]), X_WE, atol=1e-12)
    assert torch.allclose(torch.as_tensor(torch_out["X_WB"]),
                          compose_block_poses(b["X_WB"][:, 0].double(), X_WE, ref["delta_q"]), atol=1e-9)


def test_the_qp_forces_are_finite_where_solved_and_agree_with_the_evaluations(rolled):
    """Solved steps carry finite forces, zero off the table; the net table force and the contacts are the
    training evaluation's (which solves the same QP on the prism's 3-D vertices, two per polygon vertex)."""
    from contactkit.models.cqp import ContactQP, CqpConfig, CqpStatus
    from contactkit.serve.family_deformable_rigid import CONTACT_THRESHOLD
    from contactkit.train.deformable_rigid import EVAL_DEFAULTS, cqp_table_forces

    inputs, b, out, _ = rolled
    assert CONTACT_THRESHOLD == EVAL_DEFAULTS["contact_threshold"]
    solved = out["cqp_status"] == int(CqpStatus.SOLVED)
    assert solved.mean() > 0.5, out["cqp_status"]
    f, active = out["table_forces"], out["table_active"]
    assert np.isfinite(f[solved]).all() and np.isnan(f[~solved]).all()
    assert (f[solved][~active[solved]] == 0).all()
    mask = np.broadcast_to(inputs["polygon_mask"][:, None], active.shape)
    assert not active[~mask].any()  # padding rows never touch
    net = f.sum(-2)
    # the table holds the block up: the net normal force on it is about its weight
    assert (net[solved][:, 1] > 0).all()
    f_eval, act_eval, solved_eval = cqp_table_forces(
        ContactQP(CqpConfig(contact_threshold=CONTACT_THRESHOLD)), torch.as_tensor(out["X_WB"]),
        torch.as_tensor(out["X_WE"]), torch.as_tensor(out["tool_point"]), torch.as_tensor(out["tool_force"]), b)
    both = solved & solved_eval
    assert both.mean() > 0.5
    np.testing.assert_allclose(net[both], f_eval[..., [0, 2]].sum(-2)[both], atol=0.02)
    for i, n in enumerate(inputs["polygon_mask"].sum(1)):
        assert np.array_equal(active[i, :, :n], act_eval[i, :, :n]), i


def test_a_block_off_the_table_gives_nan_forces_and_its_status(served, rolled):
    """Where the QP does not solve, the forces are NaN (never zeros) and cqp_status says why; moving the
    table, the block and the wrist down together changes nothing."""
    from contactkit.models.cqp import CqpStatus
    from contactkit.serve.runtime import load_dir

    out, _, _ = served
    inputs, _, ref, _ = rolled
    runner = load_dir(out, backend="onnx")
    lifted = {**inputs, "table_z": np.full(len(inputs["mass"]), -0.05)}
    got = runner.run("rollout", lifted)
    assert (got["cqp_status"] == int(CqpStatus.NO_CONTACT)).all()
    assert np.isnan(got["table_forces"]).all() and not got["table_active"].any()
    np.testing.assert_array_equal(got["X_WB"], ref["X_WB"])  # the learned part does not see the table
    down = {**inputs, "table_z": np.full(len(inputs["mass"]), -0.2)}
    for k in ("X_WE0", "X_WB0"):
        down[k] = inputs[k].copy()
        down[k][:, 2, 3] -= 0.2
    moved = runner.run("rollout", down)
    assert np.array_equal(moved["cqp_status"], ref["cqp_status"])
    np.testing.assert_allclose(moved["table_forces"], ref["table_forces"], atol=1e-6, equal_nan=True)
    # a request the QP cannot take is refused naming the input, before any QP runs
    from contactkit.errors import SchemaError

    with pytest.raises(SchemaError, match="mass"):
        runner.run("rollout", {**inputs, "mass": -inputs["mass"]})


ROBOT = r"""
import importlib.abc, json, sys

class NoTorch(importlib.abc.MetaPathFinder):  # the robot PC has no torch (nor the training stack)
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "lightning") or name == "safetensors.torch":
            raise ImportError(f"not installed on the robot PC: {name}")

sys.meta_path.insert(0, NoTorch())
import httpx
import numpy as np
from contactkit.serve import load_dir
from contactkit.serve.registry import Registry
from contactkit.serve.service import BackgroundServer, create_app

model_dir, store, inputs_file = sys.argv[1:4]
inputs = dict(np.load(inputs_file))
runner = load_dir(model_dir)  # auto: no torch here, so the onnxruntime runner
out = runner.run("rollout", inputs)
Registry(store, cache_dir=store + "-c").push(model_dir, "sponge")
with BackgroundServer(create_app(store, cache_dir=store + "-service")) as url:
    resp = httpx.post(f"{url}/v1/models/sponge:1/predict", timeout=60,
                      json={"inputs": {k: v.tolist() for k, v in inputs.items()}})
    # one sample-step pair: small enough for the event loop (the first ran in the compute thread)
    small = {k: (v[1:2, :1] if k == "actions" else v[1:2]).tolist() for k, v in inputs.items()}
    small = httpx.post(f"{url}/v1/models/sponge:1/predict", timeout=60, json={"inputs": small})
leaked = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "lightning"))
print(json.dumps({"runner": type(runner).__name__, "out": {k: v.tolist() for k, v in out.items()},
                  "status": resp.status_code, "served": resp.json(), "leaked": leaked,
                  "small": [small.status_code, small.json()],
                  "torch_half": "contactkit.serve.family_deformable_rigid_torch" in sys.modules}))
"""


def test_without_torch_the_onnx_rollout_and_the_service_answer_as_torch(served, rolled, tmp_path):
    """With torch unimportable (the ``serve`` extra): load_dir's default backend is the ONNX runner, its
    rollout (QP included) equals torch's here, and one request through the service on 127.0.0.1 answers
    the same, a block off the table with null forces."""
    out, _, _ = served
    inputs = rolled[0]
    pick = [0, 1, len(inputs["mass"]) - 1]  # rectangles (train) and the held-out triangle
    sub = {k: v[pick] for k, v in inputs.items()}
    sub["table_z"] = np.array([0.0, -0.05, 0.0])  # the second sample's table far below: no contact
    np.savez(tmp_path / "inputs.npz", **sub)
    from contactkit.serve.runtime import load_dir

    ref = load_dir(out, backend="torch").run("rollout", sub)
    proc = subprocess.run([sys.executable, "-c", ROBOT, str(out), str(tmp_path / "store"),
                           str(tmp_path / "inputs.npz")], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["leaked"] == [] and not got["torch_half"] and got["runner"] == "OnnxDeformableRigidRunner"
    assert got["status"] == 200, got["served"]
    served_out = got["served"]["outputs"]
    assert set(served_out) == set(got["out"]) == set(ref)
    for name, answer in (("runner", got["out"]), ("service", served_out)):
        for k, v in ref.items():
            a = np.array(answer[k], dtype=np.float64 if v.dtype.kind == "f" else v.dtype)  # JSON null -> NaN
            np.testing.assert_allclose(a, v, atol=1e-4, rtol=0, equal_nan=True, err_msg=f"{name}: {k}")
    assert got["served"]["outputs"]["cqp_status"][1] == [1] * (sub["actions"].shape[1] + 1)
    assert all(x is None for step in served_out["table_forces"][1] for row in step for x in row)
    status, small = got["small"]
    assert status == 200, small
    assert small["outputs"]["cqp_status"] == [[1, 1]] and small["outputs"]["table_forces"][0][0][0] == [None, None]
    assert np.isfinite(np.array(served_out["table_forces"][0], dtype=np.float64)).all() == \
        (np.array(ref["cqp_status"][0]) == 0).all()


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


def test_registry_cli_round_trips_the_model_and_serve_run_answers_rollout(served, rolled, tmp_path, capsys):
    """`contactkit registry push` / `alias` / `pull` give back the exported files byte for byte (a verified
    copy that rolls out as the original), and `contactkit serve run` on that store, torch unimportable,
    answers a `rollout` predict over HTTP with the ONNX runner's outputs."""
    import queue
    import re
    import threading
    import time

    import httpx

    from contactkit.serve.runtime import load_dir

    out, _, _ = served
    inputs = rolled[0]
    store = tmp_path / "store"
    assert cli(["registry", "push", str(out), "sponge", "--registry", str(store)]) == 0
    assert cli(["registry", "alias", "sponge", "1", "production", "--registry", str(store)]) == 0
    dest = tmp_path / "pulled"
    assert cli(["registry", "pull", "sponge@production", "--to", str(dest), "--registry", str(store),
                "--cache", str(tmp_path / "cache")]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(dest)
    pulled = _tree(dest)
    assert json.loads(pulled.pop("MANIFEST.json"))["version"] == 1 and pulled == _tree(out)
    ref = load_dir(out, backend="onnx").run("rollout", inputs)
    again = load_dir(dest, backend="onnx").run("rollout", inputs)
    for k, v in ref.items():
        assert np.array_equal(again[k], v, equal_nan=True), k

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
        resp = httpx.post(f"{url}/v1/models/sponge@production/predict", timeout=120,
                          json={"module": "rollout", "inputs": {k: v.tolist() for k, v in inputs.items()}})
        assert resp.status_code == 200, resp.text[:2000]
        body = resp.json()
        assert body["version"] == 1 and set(body["outputs"]) == set(ref)
        for k, v in ref.items():
            got = np.array(body["outputs"][k], dtype=np.float64 if v.dtype.kind == "f" else v.dtype)  # null -> NaN
            np.testing.assert_allclose(got, v, atol=1e-6, rtol=0, equal_nan=True, err_msg=k)
        assert (np.array(body["outputs"]["cqp_status"]) == 0).any()  # the QP ran in the service
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
