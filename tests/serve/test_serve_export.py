"""Export: the directory format, ONNX parity against torch, loading from safetensors."""

from __future__ import annotations

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch
from safetensors.torch import load_file
from serve_fixtures import make_checkpoint, observation, small_model

from contactkit.errors import ContactkitError, SchemaError
from contactkit.serve.export import export_model
from contactkit.serve.runtime import load_dir


def test_layout_and_config_fields(exported):
    names = sorted(p.relative_to(exported).as_posix() for p in exported.rglob("*") if p.is_file())
    assert names == ["card.md", "config.json", "model.safetensors", "onnx/decoder.onnx",
                     "onnx/dynamics.onnx", "onnx/encoder.onnx", "stats.json"]
    cfg = json.loads((exported / "config.json").read_text())
    assert (cfg["format"], cfg["family"], cfg["family_version"]) == ("contactkit.model", "contact_dynamics", "1")
    assert cfg["data"] == {"kind": "contact_dynamics", "manifest_hash": "sha256:test0"}
    assert cfg["config"]["seed"] == 0 and cfg["model_config"]["latent"] == 16
    enc = cfg["modules"]["encoder"]
    assert [(s["name"], s["shape"], s["dtype"], s["units"], s["frame"]) for s in enc["inputs"]] == [
        ("points", ["B", "P", 3], "float32", "m", "E"), ("wrench_hist", ["B", 4, 6], "float32", "N, N·m", "E")]
    assert [s["name"] for s in cfg["modules"]["dynamics"]["outputs"]] == ["z_next", "delta_a"]
    assert [s["name"] for s in cfg["predict"]["inputs"]] == ["points", "wrench_hist", "actions", "X_WE0"]
    assert cfg["metrics"]["line_error_mm"] == 3.25
    card = (exported / "card.md").read_text()
    assert "sha256:test0" in card and "| line_error_mm | 3.25 |" in card and "Intended use" in card
    # Weights are the model's own tensors, normalisation buffers included.
    state = load_file(str(exported / "model.safetensors"))
    ref = small_model().state_dict()
    assert state.keys() == ref.keys() and all(torch.equal(state[k], ref[k]) for k in ref)


@pytest.mark.parametrize("module", ["encoder", "dynamics", "decoder"])
def test_onnx_matches_torch_on_new_random_inputs(exported, module):
    # Independent of the export's own check: other sizes, other seed, the original torch model.
    model = small_model()
    sess = ort.InferenceSession(str(exported / "onnx" / f"{module}.onnx"), providers=["CPUExecutionProvider"])
    points, wrench, actions, _ = observation(B=7, P=33, seed=5)
    z = torch.randn(7, 16)
    with torch.no_grad():
        if module == "encoder":
            feed, ref = {"points": points, "wrench_hist": wrench}, (model.encode(points, wrench),)
        elif module == "dynamics":
            feed, ref = {"z": z, "a": actions[:, 0]}, model.step(z, actions[:, 0])
        else:
            feed, ref = {"z": z}, model.decode(z)
    got = sess.run(None, {k: v.numpy() for k, v in feed.items()})
    assert len(got) == len(ref)
    for g, r in zip(got, ref):
        assert g.shape == tuple(r.shape)
        np.testing.assert_allclose(g, r.numpy(), atol=1e-4, rtol=0)
    if module == "dynamics":
        assert np.abs(got[1]).max() > 0  # the offset head is in the graph, not zeros


def test_vision_only_exports_points_only(tmp_path):
    out = export_model(make_checkpoint(tmp_path / "c.pt", variant="vision_only"), tmp_path / "m")
    cfg = json.loads((out / "config.json").read_text())
    assert [s["name"] for s in cfg["modules"]["encoder"]["inputs"]] == ["points"]
    sess = ort.InferenceSession(str(out / "onnx/encoder.onnx"), providers=["CPUExecutionProvider"])
    points = observation(B=3, P=20)[0]
    ref = small_model("vision_only").encode(points).detach().numpy()
    np.testing.assert_allclose(sess.run(None, {"points": points.numpy()})[0], ref, atol=1e-4, rtol=0)


def test_loaded_predictor_equals_original_model(exported):
    model, pred = small_model(), load_dir(exported)
    points, wrench, actions, X = observation(B=3, P=40, seed=2)
    with torch.no_grad():
        ref = model.rollout(points, wrench, actions, X)
    got = pred.rollout(points, wrench, actions, X)
    for key in ("contact_prob", "line", "wrench", "delta_a", "X_WE", "line_W"):
        assert torch.equal(got[key], ref[key]), key
    z = pred.encode(points.numpy(), wrench.numpy())  # numpy in works too
    assert torch.equal(z, model.encode(points, wrench))


def test_export_refusals(checkpoint, exported, tmp_path):
    with pytest.raises(ContactkitError, match="exists"):
        export_model(checkpoint, exported)
    with pytest.raises(ContactkitError, match="no serving adapter for model family .ndcf.; known: contact_dynamics"):
        export_model(make_checkpoint(tmp_path / "n.pt", family="ndcf"), tmp_path / "ndcf")
    assert not (tmp_path / "ndcf").exists()
    assert not [p for p in tmp_path.iterdir() if ".partial" in p.name]  # no staging left behind
    with pytest.raises(SchemaError, match="not an exported contactkit model"):
        load_dir(tmp_path)


@pytest.mark.parametrize("with_pose", [True, False])
def test_onnx_runner_matches_the_torch_predictor(exported, with_pose):
    # What the service answers with (onnxruntime + numpy poses) against the torch predictor.
    runner, pred = load_dir(exported, backend="onnx"), load_dir(exported)
    points, wrench, actions, X = observation(B=3, P=40, seed=7)
    actions[:, :, 3:] *= 20  # rotations large enough to exercise the pose propagation
    inputs = {"points": points.numpy(), "wrench_hist": wrench.numpy(), "actions": actions.numpy()}
    if with_pose:
        inputs["X_WE0"] = X.numpy()
    got = runner.run("rollout", inputs)
    ref = pred.run("rollout", inputs)
    assert got.keys() == ref.keys() == {"contact_prob", "contact_logit", "line", "wrench", "delta_a", "X_WE",
                                        "line_W"}
    for key in ref:
        assert got[key].shape == ref[key].shape, key
        np.testing.assert_allclose(got[key], ref[key], rtol=1e-5, atol=1e-6, err_msg=key)
    z = runner.run("encoder", inputs)["z"]
    np.testing.assert_allclose(z, pred.run("encoder", inputs)["z"], atol=1e-5)


def _export(model, stats, tmp_path):
    """Save ``model`` as a checkpoint under tmp_path/run and export it to tmp_path/export."""
    from contactkit.train.checkpoint import save_checkpoint

    cfg = model.cfg
    ckpt = save_checkpoint(tmp_path / "run" / "checkpoint.pt", family="contact_dynamics", family_version="1",
                           state_dict=model.state_dict(), model_config=cfg.to_dict(),
                           config={"model": {"family": "contact_dynamics", **cfg.to_dict()}},
                           data={"kind": "contact_dynamics", "manifest_hash": "sha256:t", "dir": "/d"},
                           stats=stats, train={"epochs": 1})
    return export_model(ckpt or tmp_path / "run" / "checkpoint.pt", tmp_path / "export")


@pytest.mark.parametrize("table_state, keypoints, keypoints_from, keypoint_encoder, extra",
                         [(False, 0, "lowest", "shared", {}), (True, 0, "lowest", "shared", {}),
                          (True, 8, "lowest", "shared", {}), (True, 4, "learned", "shared", {}),
                          (True, 4, "learned", "own", {"head_heights": "each", "wrench_cop": True})])
def test_table_height_model_exports_to_onnx(tmp_path, table_state, keypoints, keypoints_from, keypoint_encoder,
                                            extra):
    # The cd_cpu preset's encoder (standardised cloud + dominant-plane channel) is plain matmuls:
    # it must export and agree with torch on a table-like cloud, not only on random points.
    from serve_fixtures import STATS

    from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel

    torch.manual_seed(0)
    cfg = ContactDynamicsConfig(n_points=64, latent=16, wrench_embed=8, action_embed=8, pointnet_widths=(16, 32),
                                pointnet_head=(16,), wrench_hidden=(16,), dynamics_hidden=(32,),
                                offset_hidden=(16,), contact_hidden=(8,), line_hidden=(16,),
                                wrench_head_hidden=(16,), normalize_points=True, table_height=True,
                                table_state=table_state, tool_keypoints=keypoints,
                                keypoints_from=keypoints_from, keypoint_encoder=keypoint_encoder, **extra)
    stats = {"fields": {**STATS["fields"], "points": {"mean": [0.0, 0.0, 0.27], "std": [0.1, 0.1, 0.04]}}}
    model = ContactDynamicsModel(cfg)
    model.set_normalization(stats)
    out = _export(model, stats, tmp_path)
    g = torch.Generator().manual_seed(1)
    table = torch.cat([(torch.rand(3, 200, 2, generator=g) - 0.5) * 0.35,
                       0.3 + torch.randn(3, 200, 1, generator=g) * 0.002], dim=-1)
    blade = torch.rand(3, 56, 3, generator=g) * torch.tensor([0.05, 0.04, 0.2]) + torch.tensor([0.0, 0.0, 0.05])
    points, wrench = torch.cat([table, blade], dim=1), torch.randn(3, 4, 6, generator=g)
    sess = ort.InferenceSession(str(out / "onnx" / "encoder.onnx"), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"points": points.numpy(), "wrench_hist": wrench.numpy()})[0]
    with torch.no_grad():
        np.testing.assert_allclose(got, model.encode(points, wrench).numpy(), atol=1e-4, rtol=0)
    # the dynamics step (with table_state it moves the carried plane by Rodrigues rotations) and decoder
    a = (torch.randn(3, 6, generator=g) * 0.01).numpy()
    dyn = ort.InferenceSession(str(out / "onnx" / "dynamics.onnx"), providers=["CPUExecutionProvider"])
    z_next, delta = dyn.run(None, {"z": got, "a": a})
    with torch.no_grad():
        z_ref, delta_ref = model.step(torch.as_tensor(got), torch.as_tensor(a))
    np.testing.assert_allclose(z_next, z_ref.numpy(), atol=1e-4, rtol=0)
    np.testing.assert_allclose(delta, delta_ref.numpy(), atol=1e-5, rtol=0)
    dec = ort.InferenceSession(str(out / "onnx" / "decoder.onnx"), providers=["CPUExecutionProvider"])
    logit = dec.run(None, {"z": z_next})[0]
    with torch.no_grad():
        np.testing.assert_allclose(logit, model.decode(z_ref)[0].numpy(), atol=1e-4, rtol=0)


def test_a_model_reading_the_step_before_exports_it_as_inputs(tmp_path):
    # prev_step: the encoder graph, the predict spec and both runtimes take prev_wrench / prev_action.
    from serve_fixtures import STATS

    from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel

    torch.manual_seed(0)
    cfg = ContactDynamicsConfig(n_points=64, latent=16, wrench_embed=8, action_embed=8, pointnet_widths=(16,),
                                pointnet_head=(), wrench_hidden=(16,), dynamics_hidden=(16,), offset_hidden=(8,),
                                contact_hidden=(8,), line_hidden=(8,), wrench_head_hidden=(8,), prev_step=True)
    model = ContactDynamicsModel(cfg)
    model.set_normalization(STATS)
    model.eval()
    out = _export(model, STATS, tmp_path)
    config = json.loads((out / "config.json").read_text())
    names = [s["name"] for s in config["modules"]["encoder"]["inputs"]]
    assert names == ["points", "wrench_hist", "prev_wrench", "prev_action"]
    assert [s["name"] for s in config["predict"]["inputs"]][:4] == names
    points, wrench, actions, X = observation(B=3, P=40, seed=3)
    g = torch.Generator().manual_seed(4)
    prev_w, prev_a = torch.randn(3, 6, generator=g), torch.randn(3, 6, generator=g) * 0.01
    inputs = {"points": points.numpy(), "wrench_hist": wrench.numpy(), "prev_wrench": prev_w.numpy(),
              "prev_action": prev_a.numpy(), "actions": actions.numpy(), "X_WE0": X.numpy()}
    with torch.no_grad():
        z_ref = model.encode(points, wrench, prev_w, prev_a).numpy()
        rollout_ref = model.rollout(points, wrench, actions, X)
    runner, pred = load_dir(out, backend="onnx"), load_dir(out)
    np.testing.assert_allclose(runner.run("encoder", inputs)["z"], z_ref, atol=1e-5)
    np.testing.assert_allclose(pred.run("encoder", inputs)["z"], z_ref, atol=1e-6)
    for backend in (runner, pred):
        got = backend.run("rollout", inputs)
        np.testing.assert_allclose(got["contact_logit"][:, 0], model.decode(torch.as_tensor(z_ref))[0].detach().numpy(),
                                   atol=1e-5)
    # the step before matters: the held-still rollout differs
    assert not np.allclose(pred.run("rollout", inputs)["line"], rollout_ref["line"].numpy(), atol=1e-6)


def test_two_exports_of_one_checkpoint_have_the_same_weights_file(checkpoint, tmp_path):
    """safetensors writes its metadata in a per-process hash order: each export sorts it, so the file (and its
    sha256 in the registry) is the same in every process."""
    import struct
    import subprocess
    import sys

    outs = []
    for i in range(2):  # two processes: the hash order differs between them
        out = tmp_path / f"exp{i}"
        run = subprocess.run([sys.executable, "-m", "contactkit", "serve", "export", str(checkpoint), str(out),
                              "--no-onnx"], capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]
        outs.append((out / "model.safetensors").read_bytes())
    assert outs[0] == outs[1]
    (n,) = struct.unpack("<Q", outs[0][:8])
    meta = json.loads(outs[0][8:8 + n])["__metadata__"]
    assert list(meta) == sorted(meta) and meta["format"] == "contactkit.model"
