"""Inference-service load test: contact-dynamics predict with 16 concurrent clients on loopback.

Protocol (all in one run, same model, same machine):

- The model is the thesis-size contact-dynamics model (``ContactDynamicsConfig()``:
  PointNet 64-128-256 on P = 512 points, latent 128; untrained weights cost the
  same as trained ones), exported, pushed to a local registry and aliased
  ``@production``.
- ``contactkit serve run`` runs in its own process **pinned to one core**
  (``os.sched_setaffinity``), one torch thread, micro-batching on (the
  default: concurrent requests for one model run as one batched call,
  ``contactkit.serve.batching``). The clients run in this process on the
  remaining cores: 16 asyncio tasks over one ``aiohttp`` pool of 16
  connections to 127.0.0.1 (loopback only), each in a closed loop (send, wait
  for the answer, send again) until its share of the request count is done or
  the time cap is reached. (The load generator must not be the bottleneck: an
  ``httpx.AsyncClient`` pool saturates its one core at about 600 requests/s,
  a tenth of what ``aiohttp`` reaches on ``/healthz`` here.)
- Requests: ``POST /v1/models/bench@production/predict`` with the default
  ``rollout`` module, B = 1, T = 3 actions, tensors as base64 (the compact
  format a robot client uses) and, for comparison, as JSON lists. Every
  answer is checked (HTTP 200, the expected output shapes); any other answer
  counts as a failure.
- Baselines: ``GET /healthz`` under the same 16 clients (the HTTP stack
  alone); the same service restarted with ``--max-batch 1`` (every request its
  own model call); and the same rollout called in-process through the loaded
  predictor, one call at a time on one core (the model alone). With 16
  closed-loop clients on one server core, latency is about 16 service times
  divided by the batch that forms: the p99 reported is what a 16th client in
  the queue waits.
- Today's code (issue 34): the closed-loop and paced base64 rows are measured again on the service
  of a fixed earlier revision (``BASELINE_REV``, the request path before the robot-path work), started
  the same way from that revision's ``src/``, alternating with the current service so that both see the
  same machine; ``throughput_vs_baseline`` is the current closed-loop throughput over today's (target at
  least 1.3x) and the robot target is a paced p99 of at most 5 ms.
- Hostile stream (issue 26): the paced robot load again while, from another
  process, ``HOSTILE_CLIENTS`` clients send maximal-but-valid requests back to
  back (``HOSTILE``: JSON lists near the 4 MiB body limit, B = 64 clouds of
  512 points, T = 128 actions, about 350k output elements) and a probe asks
  ``/healthz`` every 20 ms. Reported: the paced clients' p99 against the paced
  row without the stream (``hostile_p99_ratio``, target under 2x), the
  probe's worst ``/healthz`` latency (target under 100 ms) and how many
  maximal requests were answered (200) or turned away (503 while the compute
  queue is full).
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from contactkit.serve.batching import MAX_BATCH

NAME = "serve"
TITLE = "Inference service: contact-dynamics predict, 16 concurrent clients, server on one core"

CLIENTS = 16
PREDICT = "/v1/models/bench@production/predict"
P99_TARGET_MS = 50.0
HOSTILE = {"B": 64, "P": 512, "T": 128}
"""The maximal-but-valid request of the hostile stream (JSON lists, near the body limit)."""
HOSTILE_CLIENTS = 2
HEALTHZ_PROBE_S = 0.02
HEALTHZ_TARGET_MS = 100.0
P99_RATIO_TARGET = 2.0

HOSTILE_CLIENT = r"""
import json, pathlib, sys, threading, time
import httpx
url, body_path, n_clients, stop_path, out_path = sys.argv[1:6]
body = pathlib.Path(body_path).read_bytes()
stats = {"ok": 0, "busy": 0, "other": 0, "ms": []}
lock = threading.Lock()
def client():
    with httpx.Client(timeout=120) as c:
        while not pathlib.Path(stop_path).exists():
            t0 = time.perf_counter()
            try:
                r = c.post(url, content=body, headers={"Content-Type": "application/json"})
                key = "ok" if r.status_code == 200 else "busy" if r.status_code == 503 else "other"
            except httpx.HTTPError:
                key = "other"
            with lock:
                stats[key] += 1
                stats["ms"].append((time.perf_counter() - t0) * 1e3)
            pathlib.Path(out_path + ".ready").touch()  # the stream is under way
threads = [threading.Thread(target=client) for _ in range(int(n_clients))]
for t in threads: t.start()
for t in threads: t.join()
pathlib.Path(out_path).write_text(json.dumps(stats))
"""

SERVER = r"""
import os, sys
os.sched_setaffinity(0, {int(sys.argv[1])})
from contactkit.serve.service import serve
serve(sys.argv[2], host="127.0.0.1", port=int(sys.argv[3]), cache_dir=sys.argv[4], max_batch=int(sys.argv[5]))
"""

BASELINE_REV = "687d07ebd06cad9df3a423805c2342737e9d56a5"
"""The revision whose request path is the baseline rows' (before issue 34's robot-path work): its
``src/`` is checked out of this repository's git history into the work directory and the same
``serve()`` is started from it, beside the current code, on the same model and core."""
ROUNDS = 2
"""Each current-vs-baseline comparison alternates between the two services this many times."""
PACED_P99_TARGET_MS = 5.0
THROUGHPUT_GAIN_TARGET = 1.3


def _baseline_src(workdir: Path) -> Path | None:
    """``src/`` of :data:`BASELINE_REV` extracted under ``workdir`` (``git archive``); None without git
    or that revision (an installed copy, a shallow clone): the baseline rows are then left out."""
    repo = Path(__file__).resolve().parent.parent
    dest = workdir / "baseline"
    try:
        archive = subprocess.run(["git", "-C", str(repo), "archive", BASELINE_REV, "src"], capture_output=True,
                                 check=True, timeout=120).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    dest.mkdir(parents=True, exist_ok=True)
    import io
    import tarfile

    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(dest, filter="data")
    return dest / "src"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make_model(workdir: Path) -> Path:
    """Export a thesis-size contact-dynamics model and push it as bench@production; returns the store."""
    import torch

    from contactkit.models.contact_dynamics import ContactDynamicsConfig, ContactDynamicsModel
    from contactkit.serve.export import export_model
    from contactkit.serve.registry import Registry
    from contactkit.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    model = ContactDynamicsModel(ContactDynamicsConfig())
    ckpt = save_checkpoint(workdir / "checkpoint.pt", family="contact_dynamics", family_version="1",
                           state_dict=model.state_dict(), model_config=model.cfg.to_dict(), config={},
                           data={"kind": "contact_dynamics", "manifest_hash": "bench"}, stats={},
                           train={})
    exported = export_model(ckpt, workdir / "export", overwrite=True)
    reg = Registry(workdir / "store", cache_dir=workdir / "cache")
    reg.push(exported, "bench")
    reg.alias("bench", 1, "production")
    return workdir / "store"


def _bodies(fmt: str) -> bytes:
    from contactkit.serve.spec import tensor_to_b64

    rng = np.random.default_rng(0)
    arrays = {"points": (rng.normal(size=(1, 512, 3)) * 0.05).astype(np.float32),
              "wrench_hist": rng.normal(size=(1, 4, 6)).astype(np.float32),
              "actions": (rng.normal(size=(1, 3, 6)) * 0.01).astype(np.float32)}
    enc = tensor_to_b64 if fmt == "b64" else (lambda a: a.tolist())
    return json.dumps({"inputs": {k: enc(v) for k, v in arrays.items()}, "format": fmt}).encode()


async def _load(url: str, method: str, body: bytes | None, n_total: int, cap_s: float,
                rate_per_client: float | None = None) -> dict:
    """16 clients, closed loop (rate None) or each sending at a fixed rate (Hz, staggered over one period).

    Returns req/s, latency quantiles (ms) and failures. A paced client that falls behind sends at
    once but does not burst to catch up.
    """
    import aiohttp

    latencies: list[float] = []
    failures = 0
    remaining = n_total
    deadline = time.perf_counter() + cap_s
    headers = {"Content-Type": "application/json"}
    connector = aiohttp.TCPConnector(limit=CLIENTS)

    async with aiohttp.ClientSession(connector=connector, timeout=aiohttp.ClientTimeout(total=30)) as client:
        async def worker(i: int):
            nonlocal remaining, failures
            period = 1.0 / rate_per_client if rate_per_client else 0.0
            next_t = time.perf_counter() + period * i / CLIENTS
            while remaining > 0 and time.perf_counter() < deadline:
                if period:
                    await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
                    next_t = max(next_t + period, time.perf_counter())
                if remaining <= 0:  # another client took the last request while this one slept
                    break
                remaining -= 1
                t0 = time.perf_counter()
                try:
                    async with client.request(method, url, data=body, headers=headers) as resp:
                        raw = await resp.read()
                    ok = resp.status == 200 and (body is None or b'"line_W"' in raw)
                except (aiohttp.ClientError, asyncio.TimeoutError):
                    ok = False
                latencies.append(time.perf_counter() - t0)
                failures += not ok

        t0 = time.perf_counter()
        await asyncio.gather(*(worker(i) for i in range(CLIENTS)))
        wall = time.perf_counter() - t0
    return _figures(np.array(latencies) * 1e3, failures, wall)


def _figures(ms: np.ndarray, failures: int, wall: float) -> dict:
    return {"requests": len(ms), "failed": failures, "req_per_s": len(ms) / wall,
            "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()), "_ms": ms, "_wall_s": wall}


def _merged(parts: list[dict]) -> dict:
    """One scenario's figures from its rounds (see :func:`_alternating`)."""
    r = _figures(np.concatenate([p["_ms"] for p in parts]), sum(p["failed"] for p in parts),
                 sum(p["_wall_s"] for p in parts))
    if all(isinstance(p.get("mean_batch"), float) for p in parts):
        r["mean_batch"] = float(np.average([p["mean_batch"] for p in parts], weights=[p["requests"] for p in parts]))
    else:
        r["mean_batch"] = ""
    return r


def _alternating(loads: dict, rounds: int = ROUNDS) -> dict:
    """Run each ``{key: (base URL, make_load(n_share))}`` load in turn, ``rounds`` times, and merge each
    key's rounds: on a machine whose load drifts, two services compared this way see the same drift."""
    parts: dict = {k: [] for k in loads}
    for _ in range(rounds):
        for key, (base, make) in loads.items():
            parts[key].append(_measure(base, make()))
    return {k: _merged(v) for k, v in parts.items()}


def _hostile_body(sizes: dict | None = None) -> bytes:
    """A maximal-but-valid rollout request: JSON lists (the costliest format to parse) at ``HOSTILE``."""
    s = HOSTILE if sizes is None else sizes
    rng = np.random.default_rng(1)
    arrays = {"points": (rng.normal(size=(s["B"], s["P"], 3)) * 0.05).astype(np.float32),
              "wrench_hist": rng.normal(size=(s["B"], 4, 6)).astype(np.float32),
              "actions": (rng.normal(size=(s["B"], s["T"], 6)) * 0.01).astype(np.float32)}
    return json.dumps({"inputs": {k: v.tolist() for k, v in arrays.items()}}).encode()


async def _probe_healthz(url: str, stop: asyncio.Event, every_s: float = HEALTHZ_PROBE_S) -> dict:
    """GET /healthz every ``every_s`` until ``stop``; latency quantiles and the worst (ms)."""
    import aiohttp

    ms, failed = [], 0
    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=30)) as client:
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                async with client.get(url) as resp:
                    await resp.read()
                    failed += resp.status != 200
            except (aiohttp.ClientError, asyncio.TimeoutError):
                failed += 1
            ms.append((time.perf_counter() - t0) * 1e3)
            await asyncio.sleep(every_s)
    arr = np.array(ms or [0.0])
    return {"probes": len(ms), "failed": failed, "p99_ms": float(np.percentile(arr, 99)), "max_ms": float(arr.max())}


def _paced_with_hostile(base: str, body: bytes, rate: float, n: int, cap: float, workdir: Path,
                        hostile_body: bytes, hostile_clients: int = HOSTILE_CLIENTS) -> tuple[dict, dict, dict]:
    """The paced load while another process streams maximal requests and /healthz is probed.

    Returns (paced figures, healthz probe figures, hostile stream counts)."""
    body_path, stop_path, out_path = workdir / "hostile.json", workdir / "hostile.stop", workdir / "hostile.out"
    body_path.write_bytes(hostile_body)
    ready_path = Path(str(out_path) + ".ready")
    for path in (stop_path, out_path, ready_path):
        path.unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", HOSTILE_CLIENT, base + PREDICT, str(body_path),
                             str(hostile_clients), str(stop_path), str(out_path)], stderr=subprocess.PIPE)

    async def both():
        stop = asyncio.Event()
        probe = asyncio.create_task(_probe_healthz(f"{base}/healthz", stop))
        deadline = time.monotonic() + 120
        while not ready_path.exists() and proc.poll() is None and time.monotonic() < deadline:
            await asyncio.sleep(0.05)  # the stream is under way before the paced clients start
        paced = await _load(base + PREDICT, "POST", body, n, cap, rate_per_client=rate)
        stop.set()
        return paced, await probe

    try:
        paced, health = asyncio.run(both())
    finally:
        stop_path.touch()
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
    if not out_path.is_file():
        raise RuntimeError(f"hostile client failed: {proc.stderr.read().decode()[-2000:]}")
    stream = json.loads(out_path.read_text())
    ms = np.array(stream.pop("ms") or [0.0])
    stream["p50_ms"] = float(np.percentile(ms, 50))
    return paced, health, stream


def _in_process(store: Path, workdir: Path, n: int) -> dict:
    """The model alone: the same rollout through the loaded predictor, one call at a time, one thread."""
    import torch

    from contactkit.serve.registry import Registry
    from contactkit.serve.runtime import load_dir
    from contactkit.serve.spec import validate_inputs

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        # The runner the service answers with (onnxruntime), so the difference is the HTTP path.
        pred = load_dir(Registry(store, cache_dir=workdir / "cache").pull("bench@production"), backend="onnx")
        req = json.loads(_bodies("b64"))
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            pred.run("rollout", validate_inputs(pred.config["predict"]["inputs"], req["inputs"]))
            times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    ms = np.array(times[max(1, n // 10):]) * 1e3  # first calls warm caches
    return {"requests": n, "failed": 0, "req_per_s": 1e3 / float(ms.mean()),
            "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


def _start_server(server_core: int, store: Path, cache: Path, max_batch: int, src: Path | None = None):
    """``contactkit serve run`` in its own process pinned to ``server_core``; returns (process, base URL).

    ``src``: import contactkit from there (the baseline revision's checkout) instead of this process's."""
    import httpx

    port = _free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(src), *filter(None, [os.environ.get("PYTHONPATH")])])
    server = subprocess.Popen([sys.executable, "-c", SERVER, str(server_core), str(store), str(port),
                               str(cache), str(max_batch)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if server.poll() is not None or time.monotonic() > deadline:
            server.kill()
            raise RuntimeError(f"service did not start: {server.stderr.read().decode()[-2000:]}")
        time.sleep(0.1)
    for _ in range(20):  # loads the model
        httpx.post(f"{base}{PREDICT}", content=_bodies("b64"), headers={"Content-Type": "application/json"},
                   timeout=60)
    return server, base


def _measure(base: str, load) -> dict:
    """Run one load coroutine; its figures plus ``mean_batch`` from the service's /healthz counters
    ("" when no predict ran)."""
    import httpx

    before = httpx.get(f"{base}/healthz").json()
    r = asyncio.run(load)
    after = httpx.get(f"{base}/healthz").json()
    calls = after["predict_calls"] - before["predict_calls"]
    r["mean_batch"] = (after["predict_samples"] - before["predict_samples"]) / calls if calls else ""
    return r


def _stop(server) -> None:
    server.terminate()
    try:
        server.wait(timeout=10)
    except subprocess.TimeoutExpired:
        server.kill()


def run(quick: bool, workdir: Path) -> dict:
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    n, cap = (400, 15.0) if quick else (4000, 60.0)
    cores = sorted(os.sched_getaffinity(0))
    server_core = cores[0]
    store = _make_model(workdir)
    client_affinity = set(cores[1:]) or {server_core}
    saved_affinity = os.sched_getaffinity(0)
    rows = []
    baseline_rows = []
    body_b64 = _bodies("b64")
    baseline_src = _baseline_src(workdir)
    share, share_cap = n // ROUNDS, cap / ROUNDS
    try:
        server, base = _start_server(server_core, store, workdir / "service-cache", MAX_BATCH)
        # Today's request path beside it (BASELINE_REV's code, same model, same core; idle while the other runs).
        old, old_base = (_start_server(server_core, store, workdir / "baseline-cache", MAX_BATCH, src=baseline_src)
                         if baseline_src is not None else (None, None))
        try:
            os.sched_setaffinity(0, client_affinity)
            r = _measure(base, _load(f"{base}/healthz", "GET", None, n, cap))
            rows.append({"scenario": "GET /healthz (HTTP stack baseline)", "clients": CLIENTS,
                         "offered_req_per_s": "max", **r})

            def closed(url):
                return lambda: _load(url + PREDICT, "POST", body_b64, share, share_cap)

            loads = {"new": (base, closed(base))}
            if old is not None:
                loads["old"] = (old_base, closed(old_base))
            got = _alternating(loads)
            rows.append({"scenario": "predict rollout, base64 tensors", "clients": CLIENTS,
                         "offered_req_per_s": "max", **got["new"]})
            r = _measure(base, _load(base + PREDICT, "POST", _bodies("json"), n, cap))
            rows.append({"scenario": "predict rollout, JSON lists", "clients": CLIENTS, "offered_req_per_s": "max",
                         **r})
            # Robot-like load: every client at a fixed control rate, together half of the capacity just
            # measured; today's code gets the same offered load.
            rate = 0.5 * rows[1]["req_per_s"] / CLIENTS

            def paced(url):
                return lambda: _load(url + PREDICT, "POST", body_b64, share, share_cap, rate_per_client=rate)

            loads_paced = {"new": (base, paced(base))}
            if old is not None:
                loads_paced["old"] = (old_base, paced(old_base))
            got_paced = _alternating(loads_paced)
            rows.append({"scenario": f"predict rollout, base64, each client at {rate:.1f} Hz", "clients": CLIENTS,
                         "offered_req_per_s": round(rate * CLIENTS, 1), **got_paced["new"]})
            if old is not None:
                rev = BASELINE_REV[:7]
                baseline_rows = [
                    {"scenario": f"today's code ({rev}): predict rollout, base64 tensors", "clients": CLIENTS,
                     "offered_req_per_s": "max", **got["old"]},
                    {"scenario": f"today's code ({rev}): predict rollout, base64, each client at {rate:.1f} Hz",
                     "clients": CLIENTS, "offered_req_per_s": round(rate * CLIENTS, 1), **got_paced["old"]}]
            # The same paced load beside a stream of maximal-but-valid requests (issue 26).
            paced_h, health, stream = _paced_with_hostile(base, body_b64, rate, n, cap, workdir, _hostile_body())
            rows.append({"scenario": f"same paced load + {HOSTILE_CLIENTS} clients of maximal requests "
                                     f"(B={HOSTILE['B']}, P={HOSTILE['P']}, T={HOSTILE['T']}, JSON)",
                         "clients": CLIENTS, "offered_req_per_s": round(rate * CLIENTS, 1), **paced_h,
                         "mean_batch": "", "healthz_p99_ms": health["p99_ms"], "healthz_max_ms": health["max_ms"],
                         "healthz_failed": health["failed"], "maximal_answered": stream["ok"],
                         "maximal_busy_503": stream["busy"], "maximal_other": stream["other"],
                         "maximal_p50_ms": stream["p50_ms"]})
        finally:
            os.sched_setaffinity(0, saved_affinity)
            _stop(server)
            if old is not None:
                _stop(old)
        # Baseline in the same run: the same service with batching off (every request its own model call).
        server, base = _start_server(server_core, store, workdir / "service-cache", 1)
        try:
            os.sched_setaffinity(0, client_affinity)
            r = asyncio.run(_load(base + PREDICT, "POST", body_b64, n, cap))
            r["mean_batch"] = 1.0
            rows.append({"scenario": "predict rollout, base64, batching off (--max-batch 1)", "clients": CLIENTS,
                         "offered_req_per_s": "max", **r})
        finally:
            os.sched_setaffinity(0, saved_affinity)
            _stop(server)
    finally:
        os.sched_setaffinity(0, saved_affinity)
    rows.append({"scenario": "in-process rollout (model alone, no HTTP)", "clients": 1, "offered_req_per_s": "max",
                 **_in_process(store, workdir, 200 if quick else 1000), "mean_batch": 1.0})
    rows += baseline_rows

    for r in rows:
        r.pop("_ms", None)
        r.pop("_wall_s", None)
        for k in ("req_per_s", "p50_ms", "p99_ms", "max_ms", "mean_batch", "healthz_p99_ms", "healthz_max_ms",
                  "maximal_p50_ms"):
            if isinstance(r.get(k), float):
                r[k] = round(r[k], 2)
    health, b64, _json_lists, paced, hostile, unbatched, alone = rows[:7]
    old_b64, old_paced = baseline_rows or (None, None)
    figures = {"predict_req_per_s": b64["req_per_s"], "predict_p50_ms": b64["p50_ms"],
               "predict_p99_ms": b64["p99_ms"], "paced_p50_ms": paced["p50_ms"], "paced_p99_ms": paced["p99_ms"],
               "predict_failed": sum(r["failed"] for r in rows),
               "p99_under_50ms": float(b64["p99_ms"] < P99_TARGET_MS),
               "paced_p99_under_50ms": float(paced["p99_ms"] < P99_TARGET_MS),
               "unbatched_req_per_s": unbatched["req_per_s"], "unbatched_p99_ms": unbatched["p99_ms"],
               "mean_batch": b64["mean_batch"],
               "batching_throughput_gain": round(b64["req_per_s"] / unbatched["req_per_s"], 3),
               "predict_vs_healthz_throughput": round(b64["req_per_s"] / health["req_per_s"], 3),
               "http_overhead_ms": round(1e3 / b64["req_per_s"] - alone["p50_ms"], 2),
               "hostile_paced_p99_ms": hostile["p99_ms"],
               "hostile_p99_ratio": round(hostile["p99_ms"] / paced["p99_ms"], 3),
               "hostile_healthz_max_ms": hostile["healthz_max_ms"],
               "hostile_maximal_answered": hostile["maximal_answered"],
               "hostile_p99_ratio_under_2x": float(hostile["p99_ms"] < P99_RATIO_TARGET * paced["p99_ms"]),
               "hostile_healthz_under_100ms": float(hostile["healthz_max_ms"] < HEALTHZ_TARGET_MS),
               "paced_p99_under_5ms": float(paced["p99_ms"] <= PACED_P99_TARGET_MS)}
    if old_b64 is not None:
        figures.update({
            "baseline_req_per_s": old_b64["req_per_s"], "baseline_p99_ms": old_b64["p99_ms"],
            "baseline_paced_p50_ms": old_paced["p50_ms"], "baseline_paced_p99_ms": old_paced["p99_ms"],
            "throughput_vs_baseline": round(b64["req_per_s"] / old_b64["req_per_s"], 3),
            "paced_p99_vs_baseline": round(paced["p99_ms"] / old_paced["p99_ms"], 3),
            "throughput_gain_met": float(b64["req_per_s"] >= THROUGHPUT_GAIN_TARGET * old_b64["req_per_s"])})
    if old_b64 is None:
        baseline_note = (f"Baseline rows left out: revision {BASELINE_REV[:7]} is not in this checkout's git "
                         "history (an installed copy or a shallow clone).")
    else:
        baseline_note = (
            f"Today's code: the rows marked ({BASELINE_REV[:7]}) are the same `serve()` started from that "
            "revision's `src/` (extracted from git history with `git archive`, imported through PYTHONPATH), "
            "on the same model, core and clients; it was up beside the current service (idle while the other "
            f"ran), and each comparison alternated between the two {ROUNDS} times (half the requests per "
            "turn), so both saw the same machine. The paced rows of both run at the same offered rate. "
            f"Closed-loop throughput {figures['throughput_vs_baseline']}x today's (target at least "
            f"{THROUGHPUT_GAIN_TARGET:g}x: {'met' if figures['throughput_gain_met'] else 'NOT met'}); paced p99 "
            f"{paced['p99_ms']} ms against today's {old_paced['p99_ms']} ms "
            f"({figures['paced_p99_vs_baseline']}x).")
    notes = (__doc__.split("Protocol", 1)[1].split("\n", 1)[1].strip() + "\n\n"
             f"Server on core {server_core}, clients on cores {sorted(client_affinity)}; "
             f"{'quick' if quick else 'full'} mode: up to {n} requests or {cap:.0f} s per scenario. "
             f"Target: no failed requests and predict p99 under {P99_TARGET_MS:.0f} ms: "
             f"closed loop {'met' if figures['p99_under_50ms'] and not figures['predict_failed'] else 'NOT met'}, "
             f"paced {'met' if figures['paced_p99_under_50ms'] and not figures['predict_failed'] else 'NOT met'} "
             "here. Closed-loop latency is about 16 service times by construction (every client waits in one "
             "queue on one core), so it meets 50 ms only while a request costs under about 3 ms of server time; "
             "batching cuts that cost because one model call answers the requests that queued up meanwhile "
             "(`batching_throughput_gain`: batched over --max-batch 1 throughput). The paced row "
             "is the robot-like load (controllers at a fixed rate). "
             "`http_overhead_ms` is the server time per request beyond the model itself "
             "(1 / throughput minus the in-process p50). Hostile stream: paced p99 "
             f"{figures['hostile_p99_ratio']}x the paced row's (target under {P99_RATIO_TARGET:g}x: "
             f"{'met' if figures['hostile_p99_ratio_under_2x'] else 'NOT met'}), worst /healthz "
             f"{figures['hostile_healthz_max_ms']} ms (target under {HEALTHZ_TARGET_MS:.0f} ms: "
             f"{'met' if figures['hostile_healthz_under_100ms'] else 'NOT met'}), "
             f"{figures['hostile_maximal_answered']} maximal requests answered meanwhile. "
             f"Robot target (issue 34): paced p99 at most {PACED_P99_TARGET_MS:g} ms: "
             f"{'met' if figures['paced_p99_under_5ms'] else 'NOT met'} here. " + baseline_note)
    return {"table": rows, "notes": notes, "figures": figures}


if __name__ == "__main__":  # pragma: no cover - python benchmarks/bench_serve.py [--quick]
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        res = run("--quick" in sys.argv, Path(tmp))
    for row in res["table"]:
        print(row)
    print(res["figures"])
