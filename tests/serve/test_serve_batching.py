"""Micro-batching of concurrent predict requests: one batched call, answers equal to one-by-one calls."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest
from serve_fixtures import observation

from contactkit.serve.batching import MicroBatcher
from contactkit.serve.registry import Registry
from contactkit.serve.runtime import load_dir
from contactkit.serve.service import BackgroundServer, create_app
from contactkit.serve.spec import validate_inputs


def _inputs(predictor, B, seed, with_pose=True):
    points, wrench, actions, X = observation(B=B, seed=seed)
    payload = {"points": points.numpy(), "wrench_hist": wrench.numpy(), "actions": actions.numpy()}
    if with_pose:
        payload["X_WE0"] = X.numpy()
    return validate_inputs(predictor.config["predict"]["inputs"], {k: v.tolist() for k, v in payload.items()})


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_concurrent_calls_run_as_one_batch_with_per_request_answers(exported, backend):
    predictor = load_dir(exported, backend=backend)
    assert predictor.batchable
    requests = [_inputs(predictor, B=1 + i % 3, seed=i) for i in range(6)]
    batcher = MicroBatcher()

    async def main():
        tickets = [batcher.started() for _ in requests]  # as the service does when each request arrives
        return await asyncio.gather(*(batcher.run(predictor, "rollout", r, t) for r, t in zip(requests, tickets)))

    answers = asyncio.run(main())
    assert (batcher.calls, batcher.samples) == (1, 6)
    for req, got in zip(requests, answers):
        want = predictor.run("rollout", req)
        assert set(got) == set(want)
        for key in want:
            assert got[key].shape == want[key].shape, key
            np.testing.assert_allclose(got[key], want[key], rtol=1e-5, atol=1e-6, err_msg=key)


def test_requests_of_other_signatures_are_batched_apart_and_errors_stay_with_their_request(exported):
    predictor = load_dir(exported, backend="onnx")
    with_pose = [_inputs(predictor, B=2, seed=i) for i in range(3)]
    without_pose = [_inputs(predictor, B=1, seed=10 + i, with_pose=False) for i in range(2)]
    # A request whose actions are longer than the others' (T = 5 instead of 3) has another signature.
    points, wrench, actions, _ = observation(B=1, T=5, seed=20)
    longer = {"points": points.numpy(), "wrench_hist": wrench.numpy(), "actions": actions.numpy()}
    broken = dict(with_pose[0], X_WE0=np.zeros((2, 3, 3)))  # passes no validator: fails in the model
    batcher = MicroBatcher()
    calls = [*with_pose, *without_pose, longer, broken]

    async def main():
        tickets = [batcher.started() for _ in calls]
        return await asyncio.gather(*(batcher.run(predictor, "rollout", r, t) for r, t in zip(calls, tickets)),
                                    return_exceptions=True)

    answers = asyncio.run(main())
    assert isinstance(answers[-1], Exception)
    for req, got in zip(calls[:-1], answers[:-1]):
        assert not isinstance(got, Exception), got
        want = predictor.run("rollout", req)
        np.testing.assert_allclose(got["line_W"], want["line_W"], rtol=1e-5, atol=1e-6)
    # with_pose + broken share a signature (the batch fails, then each runs alone); the others batch apart.
    assert batcher.samples == len(calls) - 1


def test_concurrent_http_predicts_are_batched_and_each_answer_is_its_own(exported, tmp_path):
    app = create_app(tmp_path / "store", cache_dir=tmp_path / "cache")
    Registry(tmp_path / "store", cache_dir=tmp_path / "push-cache").push(exported, "m")
    reference = load_dir(exported, backend="onnx")

    def body(i):
        B = 1 + i % 2
        points, wrench, actions, X = observation(B=B, seed=100 + i)
        return {"inputs": {"points": points.tolist(), "wrench_hist": wrench.tolist(),
                           "actions": actions.tolist(), "X_WE0": X.tolist()}}

    bodies = [body(i) for i in range(48)]
    with BackgroundServer(app) as url:
        async def main():
            async with httpx.AsyncClient(limits=httpx.Limits(max_connections=16), timeout=30) as client:
                sem = asyncio.Semaphore(16)

                async def one(b):
                    async with sem:
                        return await client.post(f"{url}/v1/models/m:1/predict", json=b)

                return await asyncio.gather(*(one(b) for b in bodies))

        responses = asyncio.run(main())
    for b, resp in zip(bodies, responses):
        assert resp.status_code == 200, resp.text
        req = validate_inputs(reference.config["predict"]["inputs"], b["inputs"])
        want = reference.run("rollout", req)["line_W"]
        np.testing.assert_allclose(np.asarray(resp.json()["outputs"]["line_W"]), want, rtol=1e-5, atol=1e-6)
    batcher = app.state.batcher
    assert batcher.samples == len(bodies)
    assert batcher.calls < len(bodies), "16 requests in flight at once never shared a batch"
