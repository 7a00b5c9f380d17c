"""Hostile input against a real inference service on 127.0.0.1: each attack fails safely.

A request over a limit or of the wrong type gets a 4xx for itself, a model that
cannot load gets a 500 for itself, and the service keeps answering /healthz and
the other models throughout (issue 26, the service boundary).
"""

from __future__ import annotations

import json
import shutil
import socket
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "serve"))
from serve_fixtures import make_checkpoint, observation  # noqa: E402

from contactkit.serve import service as service_mod  # noqa: E402
from contactkit.serve.export import export_model  # noqa: E402
from contactkit.serve.registry import Registry  # noqa: E402
from contactkit.serve.service import BackgroundServer, create_app, read_token  # noqa: E402
from contactkit.serve.spec import tensor_to_b64  # noqa: E402

TOKEN = "hostile-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _push_with_config(exported: Path, client: Registry, name: str, tmp: Path, **model_config) -> None:
    """Push a copy of ``exported`` whose config.json declares other model_config values (weights unchanged)."""
    copy = tmp / name
    shutil.copytree(exported, copy)
    cfg = json.loads((copy / "config.json").read_text())
    cfg["model_config"].update(model_config)
    (copy / "config.json").write_text(json.dumps(cfg))
    client.push(copy, name)
    client.alias(name, 1, "production")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile-ckpt")
    return export_model(make_checkpoint(root / "checkpoint.pt"), root / "model")


@pytest.fixture(scope="module")
def server(tmp_path_factory, exported):
    """(url, app): good@production, huge@production (dynamics_hidden 40000x40000 declared over small
    weights), mismatch@production (dynamics_hidden [64] over weights of [32])."""
    root = tmp_path_factory.mktemp("hostile-service")
    app = create_app(root / "store", token=TOKEN, cache_dir=root / "service-cache")
    with BackgroundServer(app) as url:
        client = Registry(url, token=TOKEN, cache_dir=root / "client-cache")
        client.push(exported, "good")
        client.alias("good", 1, "production")
        _push_with_config(exported, client, "huge", root, dynamics_hidden=[40000, 40000])
        _push_with_config(exported, client, "mismatch", root, dynamics_hidden=[64])
        yield url, app


def body(B=1, P=50, T=3, fmt="b64", seed=0, **override):
    points, wrench, actions, _ = observation(B=B, P=P, T=T, seed=seed)
    enc = tensor_to_b64 if fmt == "b64" else (lambda a: a.tolist())
    inputs = {"points": enc(points.numpy()), "wrench_hist": enc(wrench.numpy()), "actions": enc(actions.numpy())}
    inputs.update(override)
    return {"inputs": inputs}


def predict(url, name="good", json_body=None, **kw):
    return httpx.post(f"{url}/v1/models/{name}@production/predict", json=json_body if json_body is not None
                      else body(), headers=AUTH, timeout=60, **kw)


def assert_service_up(url):
    assert httpx.get(f"{url}/healthz", timeout=10).status_code == 200
    resp = predict(url)
    assert resp.status_code == 200, resp.text
    assert np.isfinite(np.asarray(resp.json()["outputs"]["contact_prob"])).all()


# -- principle 8: a model's declared size is checked before it is built -------------------------


def test_model_declaring_a_huge_network_fails_alone_before_it_is_built(server):
    url, app = server
    resp = predict(url, "huge")
    assert resp.status_code == 500
    detail = resp.json()["detail"]
    assert "huge:1" in detail and "dynamics_hidden" in detail and "limit" in detail
    # Failed before anything was built: the service is up, the other model answers, nothing is loaded for it.
    assert_service_up(url)
    assert not app.state.models.loaded("huge", 1)
    info = httpx.get(f"{url}/v1/models/huge@production", headers=AUTH, timeout=30)
    assert info.status_code == 500 and "dynamics_hidden" in info.json()["detail"]


def test_model_whose_config_disagrees_with_its_weights_fails_alone(server):
    url, _ = server
    resp = predict(url, "mismatch")
    assert resp.status_code == 500
    detail = resp.json()["detail"]
    assert "does not match model_config" in detail and "dynamics_mlp" in detail and "[32" in detail
    assert_service_up(url)


def test_family_check_reads_only_the_header(exported, tmp_path):
    from contactkit.errors import SchemaError
    from contactkit.serve.families import check_export, weight_shapes

    shapes = weight_shapes(exported / "model.safetensors")
    config = json.loads((exported / "config.json").read_text())
    check_export(exported, config)  # the real export passes
    assert shapes["dynamics_mlp.0.weight"][0] == 32
    config["model_config"]["pointnet_widths"] = [16, 9000]
    with pytest.raises(SchemaError, match=r"pointnet_widths\[1\] = 9000 is over the width limit"):
        check_export(exported, config)
    config["model_config"]["pointnet_widths"] = [16] * 33
    with pytest.raises(SchemaError, match="33 layers, over the limit"):
        check_export(exported, config)


# -- principle 10: every request is bounded ----------------------------------------------------


def test_horizon_over_the_limit_is_413_before_any_compute(server):
    url, app = server
    calls = app.state.batcher.calls
    actions = np.zeros((1, 130000, 6), np.float32)  # 3 MiB of base64: under the body limit
    resp = predict(url, json_body=body(actions=tensor_to_b64(actions)))
    assert resp.status_code == 413, resp.text
    assert resp.json()["detail"].startswith("actions: dim 1 (T) is 130000, over the limit of 256")
    assert app.state.batcher.calls == calls  # no model call was made
    assert_service_up(url)


@pytest.mark.parametrize("sizes,needle", [
    ({"B": 1025, "P": 1, "T": 1}, "points: dim 0 (B) is 1025, over the limit of 1024"),
    ({"B": 1, "P": 40000, "T": 1}, "points: dim 1 (P) is 40000, over the limit of 32768"),
    ({"B": 600, "P": 1, "T": 100}, "outputs: 2,"),  # each size within its limit, the answer too large
])
def test_batch_points_and_output_size_limits_are_413(server, sizes, needle):
    url, _ = server
    resp = predict(url, json_body=body(**sizes))
    assert resp.status_code == 413, resp.text
    assert needle in resp.json()["detail"]


@pytest.mark.parametrize("field,shape", [("wrench_hist", (1, 4, 6)), ("actions", (1, 3, 6))])
def test_huge_finite_inputs_are_an_error_not_200_with_nulls(server, field, shape):
    url, _ = server
    resp = predict(url, json_body=body(**{field: tensor_to_b64(np.full(shape, 3e38, np.float32))}))
    assert resp.status_code == 422, resp.text
    assert resp.json()["detail"].startswith("outputs.")
    assert "null" not in resp.text
    assert_service_up(url)


@pytest.mark.parametrize("mutate,status,needle", [
    (lambda b: b.update(module=["rollout"]), 422, "module: expected a string, got list"),
    (lambda b: b.update(module={"a": 1}), 422, "module: expected a string, got dict"),
    (lambda b: b.update(module=7), 422, "module: expected a string, got int"),
    (lambda b: b.update(format=["json"]), 422, "format:"),
    (lambda b: b.update(inputs=[1, 2]), 422, "inputs: expected a JSON object"),
    (lambda b: b["inputs"].update(points="abc"), 422, "points: expected a nested list"),
    (lambda b: b["inputs"].update(points={"dtype": "float32", "shape": [1, 50, 3], "b64": 5}), 422, "points: b64"),
    (lambda b: b["inputs"].update(points={"dtype": ["float32"], "shape": [1, 50, 3], "b64": ""}), 422,
     "points: dtype"),
    (lambda b: b["inputs"].update(points={"dtype": "float32", "shape": [True, 50, 3], "b64": ""}), 422,
     "points: shape must be"),
    # 2**64 elements: an int64 product wraps to 0, which 0 bytes would "fill".
    (lambda b: b["inputs"].update(points={"dtype": "float32", "shape": [2**32, 2**32, 3], "b64": ""}), 413,
     "points: dim 0 (B)"),
    (lambda b: b["inputs"].update(points=[[[1.0, 2.0, {"x": 1}]]]), 422, "points:"),
    (lambda b: b["inputs"].update(points=[[[1.0, 2.0, 1e400]]]), 422, "points: contains non-finite"),
    (lambda b: b["inputs"].update(points=[[[1.0, 2.0, 10**400]]]), 422, "points:"),
])
def test_type_confusion_is_4xx_naming_the_field(server, mutate, status, needle):
    url, _ = server
    b = body()
    mutate(b)
    raw = json.dumps(b).replace("Infinity", "1e400")  # Python writes 1e400 as Infinity
    resp = httpx.post(f"{url}/v1/models/good@production/predict", content=raw, headers=AUTH, timeout=30)
    assert resp.status_code == status, resp.text
    assert needle in resp.json()["detail"]


def test_deeply_nested_json_is_4xx(server):
    url, _ = server
    raw = '{"inputs": {"points": ' + "[" * 5000 + "]" * 5000 + "}}"
    resp = httpx.post(f"{url}/v1/models/good@production/predict", content=raw, headers=AUTH, timeout=30)
    assert 400 <= resp.status_code < 500, resp.text
    assert_service_up(url)


def test_healthz_and_small_requests_answer_while_maximal_requests_are_in_flight(server):
    """Maximal-but-valid requests (JSON lists near the body limit) run in the compute thread: /healthz
    and a small predict answer before the first of them does."""
    url, app = server
    big = body(B=100, P=1, T=256, fmt="json")  # 1M output elements, 3.6 MiB of JSON lists
    assert len(json.dumps(big)) < service_mod.MAX_PREDICT_BODY
    done: list[tuple[str, float, int]] = []

    def send_big():
        resp = predict(url, json_body=big)
        done.append(("big", time.monotonic(), resp.status_code))

    threads = [threading.Thread(target=send_big) for _ in range(3)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 30
    while app.state.compute.pending == 0 and time.monotonic() < deadline:
        time.sleep(0.001)
    assert app.state.compute.pending > 0, "no large request reached the compute thread"
    health = httpx.get(f"{url}/healthz", timeout=30)
    done.append(("healthz", time.monotonic(), health.status_code))
    small = predict(url)
    done.append(("small", time.monotonic(), small.status_code))
    for t in threads:
        t.join(60)
    order = [name for name, _, _ in sorted(done, key=lambda d: d[1])]
    assert order[:2] == ["healthz", "small"], order
    assert all(status == 200 for _, _, status in done), done


def test_a_stalled_body_is_408_and_a_stalled_head_is_closed(tmp_path, monkeypatch):
    monkeypatch.setattr(service_mod, "HEADER_TIMEOUT_S", 0.5)
    app = create_app(tmp_path / "store", cache_dir=tmp_path / "cache", body_timeout=0.5)
    with BackgroundServer(app) as url:
        host, port = url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(b"POST /v1/models/m@production/predict HTTP/1.1\r\nHost: x\r\n"
                      b"Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{\"inputs\"")
            reply = s.recv(4096)
        assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
        with socket.create_connection((host, int(port)), timeout=10) as s:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # never finishes its head
            # b"" is the service closing it; the 10 s socket timeout would raise instead (no timing asserted)
            assert s.recv(4096) == b""
        assert httpx.get(f"{url}/healthz", timeout=10).status_code == 200


def test_token_from_a_file_and_docs_off_by_default(tmp_path, monkeypatch):
    monkeypatch.delenv("CONTACTKIT_TOKEN", raising=False)
    monkeypatch.delenv("CONTACTKIT_TOKEN_FILE", raising=False)
    path = tmp_path / "token"
    path.write_text(TOKEN + "\n")
    path.chmod(0o600)
    assert read_token(token_file=path) == TOKEN
    monkeypatch.setenv("CONTACTKIT_TOKEN_FILE", str(path))
    assert read_token() == TOKEN
    monkeypatch.delenv("CONTACTKIT_TOKEN_FILE")
    monkeypatch.setenv("CONTACTKIT_TOKEN", "from-env")
    assert read_token() == "from-env"
    from contactkit.cli import build_parser

    args = build_parser().parse_args(["serve", "run", "--registry", str(tmp_path), "--token-file", str(path)])
    assert args.token_file == str(path) and args.token is None

    with BackgroundServer(create_app(tmp_path / "s1", cache_dir=tmp_path / "c1", token=TOKEN)) as url:
        assert httpx.get(f"{url}/docs").status_code == 404
        assert httpx.get(f"{url}/openapi.json", headers=AUTH).status_code == 404
    with BackgroundServer(create_app(tmp_path / "s2", cache_dir=tmp_path / "c2", token=TOKEN, docs=True)) as url:
        assert httpx.get(f"{url}/openapi.json").status_code == 401
        assert httpx.get(f"{url}/docs").status_code == 401
        spec = httpx.get(f"{url}/openapi.json", headers=AUTH)
        assert spec.status_code == 200 and "/v1/models/{ref}/predict" in spec.json()["paths"]
