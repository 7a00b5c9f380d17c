"""The inference service on a real uvicorn server on 127.0.0.1: registry over HTTP, predict, auth, limits."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
import torch
from serve_fixtures import observation, small_model

from contactkit.serve.registry import IntegrityError, Registry, RegistryError
from contactkit.serve.runtime import load_dir
from contactkit.serve.service import BackgroundServer, create_app
from contactkit.serve.spec import tensor_to_b64

TOKEN = "s3cret-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def server(tmp_path_factory, exported, exported_v2):
    """(url, store path, tmp root): a service with m:1 = exported, m:2 = exported_v2, m@production -> 1."""
    root = tmp_path_factory.mktemp("service")
    app = create_app(root / "store", token=TOKEN, cache_dir=root / "service-cache", max_body=256 << 10)
    with BackgroundServer(app) as url:
        client = Registry(url, token=TOKEN, cache_dir=root / "client-cache")
        assert client.push(exported, "m")["version"] == 1
        assert client.push(exported_v2, "m")["version"] == 2
        client.alias("m", 1, "production")
        yield url, root / "store", root


def predict_body(B=2, P=50, seed=0, **override):
    points, wrench, actions, X = observation(B=B, P=P, seed=seed)
    inputs = {"points": points.tolist(), "wrench_hist": wrench.tolist(), "actions": actions.tolist(),
              "X_WE0": X.tolist()}
    inputs.update(override)
    return {"inputs": {k: v for k, v in inputs.items() if v is not None}}


def test_push_alias_pull_over_http_then_load_equals_original(server, tmp_path):
    url, _, _ = server
    robot = Registry(url, token=TOKEN, cache_dir=tmp_path / "robot-cache")
    assert robot.list() == [{"name": "m", "versions": [1, 2], "aliases": {"production": 1}}]
    dest = robot.pull("m@production", to=tmp_path / "model")
    pred = load_dir(dest)
    points, wrench, actions, X = observation(B=3, seed=4)
    with torch.no_grad():
        ref = small_model().rollout(points, wrench, actions, X)
    got = pred.rollout(points, wrench, actions, X)
    assert all(torch.equal(got[k], ref[k]) for k in ("contact_prob", "line_W", "wrench", "delta_a"))


def test_predict_matches_the_model_and_names_the_version(server):
    url, _, _ = server
    body = predict_body(B=2, seed=3)
    resp = httpx.post(f"{url}/v1/models/m@production/predict", json=body, headers=AUTH)
    assert resp.status_code == 200, resp.text
    out = resp.json()
    assert (out["model"], out["version"], resp.headers["x-contactkit-version"]) == ("m", 1, "1")
    points, wrench, actions, X = observation(B=2, seed=3)
    with torch.no_grad():
        ref = small_model().rollout(points, wrench, actions, X)
    for key in ("contact_prob", "line", "wrench", "delta_a", "X_WE", "line_W"):
        # The service answers from the ONNX graphs: equal to torch up to float32 rounding.
        np.testing.assert_allclose(np.asarray(out["outputs"][key]), ref[key].numpy(), rtol=1e-5, atol=1e-6,
                                   err_msg=key)
    # One module alone, tensors as base64.
    z = torch.randn(4, 16)
    resp = httpx.post(f"{url}/v1/models/m:1/predict", headers=AUTH,
                      json={"module": "decoder", "format": "b64", "inputs": {"z": tensor_to_b64(z.numpy())}})
    assert resp.status_code == 200, resp.text
    line = resp.json()["outputs"]["line"]
    assert line["shape"] == [4, 2, 3] and line["dtype"] == "float32"
    info = httpx.get(f"{url}/v1/models/m@production", headers=AUTH).json()
    assert info["version"] == 1 and [s["name"] for s in info["predict"]["inputs"]][0] == "points"


def test_alias_is_re_resolved_on_every_request(server):
    url, store, root = server
    admin = Registry(url, token=TOKEN, cache_dir=root / "client-cache")
    body = predict_body()
    first = httpx.post(f"{url}/v1/models/m@staging/predict", json=body, headers=AUTH)
    assert first.status_code == 404 and "staging" in first.json()["detail"]
    admin.alias("m", 1, "staging")
    a = httpx.post(f"{url}/v1/models/m@staging/predict", json=body, headers=AUTH).json()
    admin.alias("m", 2, "staging")
    b = httpx.post(f"{url}/v1/models/m@staging/predict", json=body, headers=AUTH).json()
    assert (a["version"], b["version"]) == (1, 2)
    assert a["outputs"]["line_W"] != b["outputs"]["line_W"]  # a different model answered


def test_token_is_required(server):
    url, _, root = server
    assert httpx.get(f"{url}/healthz").json()["status"] == "ok"
    for method, path in [("GET", "/v1/registry/models"), ("GET", "/v1/registry/models/m/versions/1"),
                         ("POST", "/v1/models/m@production/predict"), ("PUT", "/v1/registry/models/m/aliases/x"),
                         ("POST", "/v1/registry/models/m/versions")]:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
            resp = httpx.request(method, url + path, headers=headers, json={})
            assert resp.status_code == 401, (method, path, headers)
    with pytest.raises(RegistryError, match="unauthorized"):
        Registry(url, token="wrong", cache_dir=root / "x").pull("m@production")


@pytest.mark.parametrize("override, status, needle", [
    ({"points": None}, 422, "points: missing"),
    ({"wrench_hist": np.zeros((2, 3, 6)).tolist()}, 422, "wrench_hist: dim 1 is 3, expected 4"),
    ({"actions": np.zeros((3, 3, 6)).tolist()}, 422, "actions: dim 0 (B) is 3 but points has B=2"),
    ({"points": [[[0.0, 0.0]]] * 2}, 422, "points"),
    ({"points": [["a", "b", "c"]]}, 422, "points: expected float32 numbers"),
    ({"points": tensor_to_b64(np.zeros((2, 5, 3), np.int64))}, 422, "points: dtype 'int64', expected 'float32'"),
    ({"actions": [[[0.0] * 6], [[0.0] * 5]]}, 422, "actions: not a rectangular"),
    ({"X_WE0": np.full((2, 4, 4), np.nan).tolist()}, 422, "X_WE0: contains non-finite"),
    ({"extra": [1.0]}, 422, "extra: unknown input"),
])
def test_malformed_inputs_get_4xx_naming_the_field(server, override, status, needle):
    url, _, _ = server
    # json.dumps writes NaN as the (non-standard) literal Python's and the server's parsers accept.
    resp = httpx.post(f"{url}/v1/models/m@production/predict", content=json.dumps(predict_body(**override)),
                      headers={**AUTH, "Content-Type": "application/json"})
    assert resp.status_code == status, resp.text
    assert needle in resp.json()["detail"]


def test_other_bad_requests(server):
    url, _, _ = server
    post = lambda path, **kw: httpx.post(url + path, headers=AUTH, **kw)  # noqa: E731
    assert post("/v1/models/m@production/predict", content=b"{nope").status_code == 400
    assert post("/v1/models/m@production/predict", json={"x": 1}).json()["detail"].startswith("inputs")
    resp = post("/v1/models/m:1/predict", json={"module": "teleport", **predict_body()})
    assert resp.status_code == 422 and "module" in resp.json()["detail"]
    assert post("/v1/models/m:9/predict", json=predict_body()).status_code == 404
    assert post("/v1/models/nope@production/predict", json=predict_body()).status_code == 404
    assert post("/v1/models/Bad@x/predict", json=predict_body()).status_code == 422
    big = predict_body(B=2, P=3000)  # ~400 kB of JSON, over this server's 256 kB limit
    resp = post("/v1/models/m@production/predict", json=big)
    assert resp.status_code == 413 and "limit" in resp.json()["detail"]
    resp = httpx.put(f"{url}/v1/registry/models/m/aliases/prod", headers=AUTH, json={"version": "1"})
    assert resp.status_code == 422
    resp = httpx.post(f"{url}/v1/registry/models/m/versions", headers=AUTH, content=b"not a tar")
    assert resp.status_code == 400


def test_tampered_file_fails_the_http_pull_and_leaves_destination_untouched(server, tmp_path, exported):
    url, store, _ = server
    admin = Registry(url, token=TOKEN, cache_dir=tmp_path / "admin")
    version = admin.push(exported, "tamper")["version"]
    target = store / "tamper" / "versions" / str(version) / "model.safetensors"
    data = bytearray(target.read_bytes())
    data[-1] ^= 0x01
    target.write_bytes(bytes(data))
    dest = tmp_path / "robot-model"
    dest.mkdir()
    with pytest.raises(IntegrityError, match="model.safetensors"):
        Registry(url, token=TOKEN, cache_dir=tmp_path / "robot").pull(f"tamper:{version}", to=dest)
    assert list(dest.iterdir()) == []
    assert not [p for p in tmp_path.rglob("*") if ".partial" in p.name]


def test_concurrent_pushes_through_the_service_get_distinct_versions(server, exported, tmp_path):
    url, _, _ = server

    def push(i):
        return Registry(url, token=TOKEN, cache_dir=tmp_path / f"c{i}").push(exported, "busy")["version"]

    with ThreadPoolExecutor(8) as pool:
        versions = list(pool.map(push, range(8)))
    assert sorted(versions) == list(range(1, 9))


def test_a_model_that_fails_to_load_fails_alone(server, exported, tmp_path):
    url, _, root = server
    broken = tmp_path / "broken"
    shutil.copytree(exported, broken)
    # Pushed as is (the hashes match what was pushed), so only loading it fails.
    (broken / "model.safetensors").write_bytes(b"\x00" * 64)
    (broken / "onnx" / "encoder.onnx").write_bytes(b"\x00" * 64)
    cfg = json.loads((broken / "config.json").read_text())
    Registry(url, token=TOKEN, cache_dir=tmp_path / "c").push(broken, "broken")
    resp = httpx.post(f"{url}/v1/models/broken:1/predict", json=predict_body(), headers=AUTH)
    assert resp.status_code == 500 and "broken:1 failed to load" in resp.json()["detail"]
    assert httpx.post(f"{url}/v1/models/m:1/predict", json=predict_body(), headers=AUTH).status_code == 200
    assert httpx.get(f"{url}/healthz").status_code == 200
    assert cfg["family"] == "contact_dynamics"
