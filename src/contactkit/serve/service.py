"""Inference service for the robot network: predictions and the registry over HTTP (FastAPI + uvicorn).

``contactkit serve run --registry URL [--host --port --token]`` serves one
store (a local path or an fsspec URL). Endpoints (details in docs/serving.md):

    GET  /healthz                                            liveness, no token
    GET  /v1/models/{name}@{alias} | {name}:{version}        the resolved version's specs
    POST /v1/models/{name}@{alias}/predict | {name}:{version}/predict
    GET  /v1/registry/models                                 list
    GET  /v1/registry/models/{name}                          versions and aliases
    GET  /v1/registry/models/{name}/versions/{v}             manifest
    GET  /v1/registry/models/{name}/versions/{v}/files/{path}
    POST /v1/registry/models/{name}/versions                 push (a tar of the model directory)
    PUT  /v1/registry/models/{name}/aliases/{alias}          {"version": n}

With a token (``--token-file``, ``$CONTACTKIT_TOKEN_FILE``, ``$CONTACTKIT_TOKEN``
or ``--token``) every endpoint but ``/healthz`` needs ``Authorization: Bearer
<token>``; ``/docs`` and ``/openapi.json`` are off unless asked for. Every
predict is bounded before the model runs (sizes per module, output elements,
body, head and body timeouts) and large calls run in a low-priority compute
thread, so ``/healthz`` and small requests keep answering. An alias is resolved on
every request and each response names the version that answered. Models load
lazily on first use (pulled into the service's verified cache) and stay
loaded; a model that fails to load answers 500 for that model only, the rest
of the service keeps working. Predict inputs are validated against the
model's config.json (4xx naming the field); bodies over the limit get 413.

Pushes are serialised by a lock in the service, so concurrent pushes of one
name get distinct versions on every store the service fronts.
"""

# No `from __future__ import annotations`: FastAPI reads the handlers' annotations at runtime.
import asyncio
import gc
import hmac
import json
import logging
import logging.handlers
import os
import queue
import sys
import tarfile
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from contactkit.config import sha256_file
from contactkit.errors import ContactkitError, SchemaError
from contactkit.serve.batching import MAX_BATCH
from contactkit.serve import families as F
from contactkit.serve import spec as S
from contactkit.serve.registry import (HttpStore, IntegrityError, PushTooLarge, Registry, RegistryError,
                                       StoreUnavailable, broken_records, extract_push_tar, parse_ref,
                                       validate_name)

log = logging.getLogger(__name__)
access_log = logging.getLogger("contactkit.serve.access")
"""One INFO record per request (see :class:`_AccessLog`); below INFO it costs one level check."""

MAX_PREDICT_BODY = 4 << 20
"""Default limit of a predict request body, bytes (a 16k-point cloud as JSON is about 1 MB)."""
MAX_PUSH_BODY = 2 << 30
"""Default limit of a pushed model tar, bytes."""
LOAD_RETRY_S = 30.0
"""A model that failed to load is not retried for this long (its requests get the cached error)."""
HEADER_TIMEOUT_S = 10.0
"""A connection that has not sent a complete request head this long after connecting (or after its
last response) is closed."""
BODY_TIMEOUT_S = 30.0
"""A request body that stalls (no bytes) this long is answered 408."""
INLINE_BODY = 256 << 10
"""Predict bodies up to this size are parsed on the event loop; larger ones in the compute thread."""
INLINE_WORK = 1 << 18
"""Predict calls whose inputs and outputs hold at most this many elements (a batch of small requests:
about 1 ms of model time) run on the event loop through the micro-batcher; larger ones run one at a
time in a low-priority compute thread, so they never hold up /healthz or the small requests. A
predictor's ``extra_work(module, inputs)``, where it has one, adds what the elements do not show."""
HEAVY_QUEUE = 4
"""Most large predict requests waiting for or in the compute thread; more get 503 (retry later)."""


@dataclass
class _Loaded:
    lock: threading.Lock = field(default_factory=threading.Lock)
    predictor: Any = None
    error: str | None = None
    failed_at: float = 0.0


class ModelCache:
    """Predictors by (name, version), loaded once on first use; failures kept per model."""

    def __init__(self, registry: Registry):
        self.registry = registry
        self._lock = threading.Lock()
        self._entries: dict[tuple[str, int], _Loaded] = {}

    def __len__(self) -> int:
        return sum(e.predictor is not None for e in self._entries.values())

    @staticmethod
    def _load(load_dir, path: Path, name: str, version: int) -> Any:
        # onnxruntime when the export has graphs and the family a runner: about 2x less time per
        # request than torch eager for one observation, and no torch needed (the `serve` extra alone);
        # otherwise the torch predictor, which needs torch (the `export` extra).
        from contactkit.serve.runtime import has_onnx

        # load_dir checks the declared model against the limits and the weights' header before
        # anything is built: a config that declares a huge network fails there, for this model alone.
        config = json.loads((path / S.CONFIG_FILE).read_text())
        if has_onnx(config):
            try:
                return load_dir(path, verify=False, name=name, version=version, backend="onnx")
            except NotImplementedError:
                pass
        return load_dir(path, verify=False, name=name, version=version, backend="torch")

    def loaded(self, name: str, version: int) -> bool:
        """Whether name:version is loaded (versions are immutable, so it needs no store check)."""
        entry = self._entries.get((name, version))
        return entry is not None and entry.predictor is not None

    def get(self, name: str, version: int) -> Any:
        """The loaded predictor; raises ContactkitError with the load failure's message."""
        from contactkit.serve.runtime import load_dir

        with self._lock:
            entry = self._entries.setdefault((name, version), _Loaded())
        with entry.lock:
            if entry.predictor is None and (entry.error is None or time.monotonic() - entry.failed_at > LOAD_RETRY_S):
                try:
                    path = self.registry.pull(f"{name}:{version}")
                    entry.predictor = self._load(load_dir, path, name, version)
                    entry.error = None
                except Exception as exc:  # noqa: BLE001 - any failure is this model's, not the service's
                    entry.error, entry.failed_at = f"{type(exc).__name__}: {exc}", time.monotonic()
                    log.error("model %s:%d failed to load: %s", name, version, entry.error)
        if entry.predictor is None:
            raise ContactkitError(f"model {name}:{version} failed to load ({entry.error})")
        return entry.predictor


@dataclass
class _Call:
    """What a predict of one module of one loaded version needs from its config, looked up once."""

    predictor: Any
    specs: list
    out_specs: list | None
    limits: dict
    nan_ok: frozenset
    count_outputs: Any
    extra_work: Any


def _call_of(predictor: Any, name: str, version: int, module: str) -> _Call:
    """The :class:`_Call` of ``module``; 422 for a module the model does not have, 500 for a config
    without a usable spec."""
    from fastapi import HTTPException

    config = predictor.config
    try:
        spec = config["predict"] if module == "rollout" else config.get("modules", {}).get(module)
        if spec is None:
            known = ", ".join(["rollout", *config.get("modules", {})])
            raise HTTPException(422, f"module: {module!r} is not one of {known}")
        limits = F.get_serve_family(config["family"]).request_limits(config, module)
        specs, out_specs = spec["inputs"], spec.get("outputs")
        counter = S.output_counter(out_specs or [])
    except (KeyError, TypeError, AttributeError, ContactkitError) as exc:
        raise HTTPException(500, f"model {name}:{version}: config.json has no usable spec for {module!r} "
                                 f"({type(exc).__name__}: {exc})") from exc
    extra = getattr(predictor, "extra_work", None)
    return _Call(predictor, specs, out_specs, limits, S.nan_missing_outputs(out_specs), counter,
                 extra if callable(extra) else None)


class _ComputeThread:
    """One low-priority thread for the large predict calls, with a bounded queue.

    The thread runs at the lowest CPU priority (nice 19, Linux) so that on a busy core the event
    loop and the small requests it computes go first; a large request only uses what they leave.
    """

    def __init__(self, queue: int = HEAVY_QUEUE):
        self.limit, self.pending = queue, 0
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="contactkit-compute",
                                       initializer=_lower_priority)

    def try_enter(self) -> bool:
        if self.pending >= self.limit:
            return False
        self.pending += 1
        return True

    def leave(self) -> None:
        self.pending -= 1

    async def run(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)


def _lower_priority() -> None:
    try:  # per thread on Linux: the thread id as the "process" of setpriority
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        pass


def create_app(registry: str | Path, *, token: str | None = None, cache_dir: str | Path | None = None,
               max_body: int = MAX_PREDICT_BODY, max_push: int = MAX_PUSH_BODY, max_batch: int = MAX_BATCH,
               max_output: int = F.MAX_OUTPUT_ELEMENTS, body_timeout: float = BODY_TIMEOUT_S,
               docs: bool = False):
    """The FastAPI application serving the store at ``registry`` (a path or fsspec URL).

    ``max_batch``: most samples that concurrent predict requests for one model are run with as one
    batch (:mod:`contactkit.serve.batching`); 1 runs every request alone. ``max_output``: most
    output elements one predict may ask for (413 before the model runs). ``body_timeout``: seconds
    a request body may stall (408). ``docs``: serve ``/docs`` and ``/openapi.json`` (behind the
    token); off by default.
    """
    from fastapi import Depends, HTTPException, Request
    from fastapi.responses import Response, StreamingResponse

    from contactkit.serve.batching import MicroBatcher

    from contactkit import __version__

    reg = Registry(registry, cache_dir=cache_dir)
    if isinstance(reg.store, HttpStore):
        raise ContactkitError("serve run --registry must be a path or fsspec URL, not another service")
    store = reg.store
    if hasattr(store, "ensure"):
        store.ensure()
    models = ModelCache(reg)
    if max_batch < 1:
        raise ContactkitError(f"max_batch must be >= 1, got {max_batch}")
    batcher = MicroBatcher(max_batch=max_batch)
    compute = _ComputeThread()
    push_lock = threading.Lock()
    token = token or None

    # No /docs, /redoc or /openapi.json unless asked for (then behind the token, below).
    app = _service_app_class()(title="contactkit inference service", version=__version__, docs_url=None,
                               redoc_url=None, openapi_url=None)

    def token_ok(header: str) -> bool:
        scheme, _, given = header.partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), token.encode())

    async def check_token(request: Request) -> None:  # async: no thread-pool hop per request
        if token is not None and not token_ok(request.headers.get("authorization", "")):
            raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})

    auth = [Depends(check_token)]

    def http_error(exc: ContactkitError) -> HTTPException:
        msg = str(exc)
        if isinstance(exc, StoreUnavailable):
            return HTTPException(503, msg)
        if isinstance(exc, IntegrityError):
            return HTTPException(500, msg)
        if isinstance(exc, SchemaError):
            return HTTPException(422, msg)
        if isinstance(exc, RegistryError):
            missing = any(w in msg for w in ("does not exist", "no such", "no versions", "not found"))
            return HTTPException(404 if missing else 422, msg)
        return HTTPException(500, msg)

    async def read_limited(request: Request, limit: int, sink=None) -> bytes:
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            raise HTTPException(413, f"body of {declared} bytes exceeds the limit of {limit} bytes")
        chunks, n = [], 0
        stream = request.stream().__aiter__()
        while True:
            try:  # a client that stops sending mid-body gets 408, not a connection held forever
                chunk = await asyncio.wait_for(stream.__anext__(), body_timeout)
            except StopAsyncIteration:
                break
            except asyncio.TimeoutError:
                raise HTTPException(408, f"request body stalled for {body_timeout:g} s") from None
            n += len(chunk)
            if n > limit:
                raise HTTPException(413, f"body exceeds the limit of {limit} bytes")
            if sink is not None:
                sink.write(chunk)
            else:
                chunks.append(chunk)
        return b"".join(chunks)

    def resolve(ref_text: str) -> tuple[str, int]:
        # Called on every predict: one small read for an alias, one stat for a version not yet loaded.
        try:
            ref = parse_ref(ref_text)
            if ref.alias is not None:
                return ref.name, store.resolve_alias(ref.name, ref.alias)
            if ref.version is None:
                raise RegistryError(f"{ref_text!r}: name a version or alias (name:3, name@production)")
            if not models.loaded(ref.name, ref.version) and not store.has_version(ref.name, ref.version):
                raise RegistryError(f"{ref}: no such version; versions: {store.versions(ref.name) or 'none'}")
            return ref.name, ref.version
        except ContactkitError as exc:
            raise http_error(exc) from exc

    # -- health and predictions ---------------------------------------------------

    @app.get("/healthz")
    async def healthz():
        return {"status": "ok", "contactkit": __version__, "registry": reg.url, "models_loaded": len(models),
                "predict_calls": batcher.calls, "predict_samples": batcher.samples}

    @app.get("/v1/models/{ref}", dependencies=auth)
    def model_info(ref: str):
        name, version = resolve(ref)
        try:
            config = models.get(name, version).config
        except ContactkitError as exc:
            raise HTTPException(500, str(exc)) from exc
        return {"name": name, "version": version, "family": config["family"],
                "predict": config.get("predict"), "modules": config.get("modules")}

    @app.post("/v1/models/{ref}/predict", dependencies=auth)
    async def predict(ref: str, request: Request):
        # Not reached for requests that come through the service app (its predict_asgi answers them
        # without FastAPI's routing); kept so that /docs lists the endpoint, and answering the same.
        ticket = batcher.started()
        try:
            body = await read_limited(request, max_body)
            content, version = await predict_body(ref, body, ticket)
        finally:
            batcher.leave(ticket)
        return Response(content, media_type="application/json", headers={"X-Contactkit-Version": str(version)})

    async def predict_asgi(ref: str, scope, receive, send) -> None:
        """POST /v1/models/{ref}/predict straight from ASGI: the robot path.

        Answers as the FastAPI route would (token, limits, errors as ``{"detail": ...}``) without its
        per-request routing, dependency solving and middleware layers. Small calls are computed inline
        on the event loop (a hop to a thread costs more than a small model call, and the service is
        pinned to few cores anyway), concurrent requests for one model as one batch
        (contactkit.serve.batching). Large bodies and calls go to the low-priority compute thread,
        bounded by HEAVY_QUEUE.
        """
        started = False

        async def answer(status: int, content: bytes, headers: list[tuple[bytes, bytes]],
                         media: bytes = b"application/json") -> None:
            nonlocal started
            started = True
            await send({"type": "http.response.start", "status": status,
                        "headers": [(b"content-length", str(len(content)).encode()), (b"content-type", media),
                                    *headers]})
            await send({"type": "http.response.body", "body": content})

        try:
            try:
                if token is not None and not token_ok(_header(scope, b"authorization")):
                    raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})
                ticket = batcher.started()
                try:
                    body = await read_body(scope, receive, max_body)
                    if body is None:  # the client went away: nobody to answer
                        return
                    content, version = await predict_body(ref, body, ticket)
                finally:
                    batcher.leave(ticket)  # no-op once the request has joined a batch
            except HTTPException as exc:
                await answer(exc.status_code, _error_body(exc.detail),
                             [(k.lower().encode("latin-1"), v.encode("latin-1"))
                              for k, v in (exc.headers or {}).items()])
                return
            await answer(200, content, [(b"x-contactkit-version", str(version).encode())])
        except Exception:
            if not started:  # as FastAPI's ServerErrorMiddleware: a plain 500, the error raised to the server
                await answer(500, b"Internal Server Error", [], b"text/plain; charset=utf-8")
            raise

    app.predict_asgi = predict_asgi

    async def read_body(scope, receive, limit: int) -> bytes | None:
        """The request body from ASGI messages with :func:`read_limited`'s limits (413, 408 when it
        stalls ``body_timeout`` s); None if the client disconnected.

        One timer per request, re-armed per chunk, instead of a ``wait_for`` task per chunk (a
        body that has already arrived is read without a turn of the event loop)."""
        declared = _header(scope, b"content-length")
        if declared and declared.isdigit() and int(declared) > limit:
            raise HTTPException(413, f"body of {declared} bytes exceeds the limit of {limit} bytes")
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        state = {"reading": True, "stalled": False}

        def stall() -> None:
            if state["reading"]:  # only while this coroutine waits in the loop below
                state["stalled"] = True
                task.cancel()

        chunks, n = [], 0
        timer = loop.call_later(body_timeout, stall)
        try:
            while True:
                message = await receive()
                if message["type"] == "http.disconnect":
                    return None
                chunk = message.get("body", b"")
                n += len(chunk)
                if n > limit:
                    raise HTTPException(413, f"body exceeds the limit of {limit} bytes")
                chunks.append(chunk)
                if not message.get("more_body", False):
                    break
                timer.cancel()
                timer = loop.call_later(body_timeout, stall)
        except asyncio.CancelledError:
            if not state["stalled"]:
                raise
            if hasattr(task, "uncancel"):  # Python 3.11+: this cancellation was ours, and it is handled
                task.uncancel()
            raise HTTPException(408, f"request body stalled for {body_timeout:g} s") from None
        finally:
            state["reading"] = False
            timer.cancel()
        return chunks[0] if len(chunks) == 1 else b"".join(chunks)

    calls: dict[tuple[str, int, str], _Call] = {}  # per loaded version and module: versions are immutable

    async def predict_body(ref: str, body: bytes, ticket) -> tuple[bytes, int]:
        """(response content, version that answered) of one predict body; HTTPException otherwise."""
        heavy = False
        try:
            if len(body) > INLINE_BODY:  # parsing and validating it would hold the loop for tens of ms
                batcher.leave(ticket)
                if not compute.try_enter():
                    raise HTTPException(503, "busy with large requests; retry shortly", headers={"Retry-After": "1"})
                heavy = True
                req = await compute.run(_parse, body)
            else:
                req = _parse(body)
            module, fmt = _call_fields(req)
            name, version = resolve(ref)
            if models.loaded(name, version):
                predictor = models.get(name, version)
            else:  # loading reads files and builds sessions: not on the event loop
                from starlette.concurrency import run_in_threadpool

                try:
                    predictor = await run_in_threadpool(models.get, name, version)
                except ContactkitError as exc:
                    raise HTTPException(500, str(exc)) from exc
            call = calls.get((name, version, module))
            if call is None or call.predictor is not predictor:
                call = calls[(name, version, module)] = _call_of(predictor, name, version, module)
            specs, out_specs, limits, nan_ok = call.specs, call.out_specs, call.limits, call.nan_ok

            def prepare():
                inputs, bound = S.validate_inputs_bound(specs, req["inputs"], limits=limits)
                n_out = call.count_outputs({k: v[0] for k, v in bound.items()})
                if out_specs is not None:
                    S.check_output_elements(n_out, bound, max_output)
                # work the elements do not show (deformable_rigid's contact QP per sample and step)
                extra = call.extra_work
                return inputs, sum(a.size for a in inputs.values()) + n_out + (
                    int(extra(module, inputs)) if extra is not None else 0)

            head = {"model": name, "version": version, "module": module}

            def compute_alone(inputs):  # pieces: the compute thread lets the GIL go between them
                return _dumps_outputs_chunked(head, predictor.run(module, inputs), fmt, nan_ok)

            try:
                if heavy:
                    inputs, work = await compute.run(prepare)
                else:
                    inputs, work = prepare()
                if not heavy and work > INLINE_WORK:
                    batcher.leave(ticket)
                    if not compute.try_enter():
                        raise HTTPException(503, "busy with large requests; retry shortly",
                                            headers={"Retry-After": "1"})
                    heavy = True
                if heavy:
                    return await compute.run(compute_alone, inputs), version
                outputs = await batcher.run(predictor, module, inputs, ticket)
                return _dumps({**head, "outputs": S.encode_outputs(outputs, fmt, check_finite=True,
                                                                   nan_ok=nan_ok)}), version
            except S.RequestTooLarge as exc:
                raise HTTPException(413, str(exc)) from exc
            except SchemaError as exc:
                raise HTTPException(422, str(exc)) from exc
        finally:
            if heavy:
                compute.leave()

    # -- registry ---------------------------------------------------------------

    @app.get("/v1/registry/models", dependencies=auth)
    def list_models():
        try:
            return {"models": reg.list()}
        except ContactkitError as exc:
            raise http_error(exc) from exc

    @app.get("/v1/registry/models/{name}", dependencies=auth)
    def show_model(name: str):
        try:
            validate_name(name)
            return {"name": name, "versions": store.versions(name), "aliases": store.aliases(name)}
        except ContactkitError as exc:
            raise http_error(exc) from exc

    @app.get("/v1/registry/models/{name}/versions/{version}", dependencies=auth)
    def get_manifest(name: str, version: int):
        try:
            return store.manifest(validate_name(name), version)
        except ContactkitError as exc:
            raise http_error(exc) from exc

    @app.get("/v1/registry/models/{name}/versions/{version}/files/{rel:path}", dependencies=auth)
    def get_file(name: str, version: int, rel: str):
        try:
            manifest = store.manifest(validate_name(name), version)
        except ContactkitError as exc:
            raise http_error(exc) from exc
        if rel not in manifest["files"]:  # only what the manifest lists: never .claim or temp files
            raise HTTPException(404, f"{name}:{version} has no file {rel!r}")
        try:  # a regular file of the store, never through a link, of the size the manifest records
            fobj = store.open_file(name, version, rel, size=manifest["files"][rel]["size"])
        except IntegrityError as exc:
            raise HTTPException(404, str(exc)) from exc
        except ContactkitError as exc:
            raise http_error(exc) from exc

        def chunks():
            with fobj:
                while block := fobj.read(1 << 20):
                    yield block

        return StreamingResponse(chunks(), media_type="application/octet-stream")

    @app.post("/v1/registry/models/{name}/versions", dependencies=auth, status_code=201)
    async def push(name: str, request: Request):
        try:
            validate_name(name)
        except ContactkitError as exc:
            raise HTTPException(422, str(exc)) from exc
        with tempfile.TemporaryDirectory(prefix="contactkit-push-") as tmp:
            tar_path = Path(tmp) / "push.tar"
            with open(tar_path, "wb") as sink:
                await read_limited(request, max_push, sink=sink)
            from starlette.concurrency import run_in_threadpool

            return await run_in_threadpool(_store_push, tar_path, Path(tmp) / "model", name,
                                           request.headers.get("x-content-sha256"))

    def _store_push(tar_path: Path, model_dir: Path, name: str, want_sha: str | None) -> dict:
        if want_sha is not None:
            if sha256_file(tar_path) != want_sha.lower():
                raise HTTPException(400, "push body does not match its X-Content-SHA256 (corrupted upload)")
        try:
            model_dir.mkdir()
            with open(tar_path, "rb") as f:  # bounded by what it writes, not by the archive's size
                extract_push_tar(f, model_dir, max_bytes=max_push)
        except tarfile.TarError as exc:
            raise HTTPException(400, f"push body is not a readable tar ({exc})") from exc
        except PushTooLarge as exc:
            raise HTTPException(413, str(exc)) from exc
        except ContactkitError as exc:
            raise HTTPException(422, str(exc)) from exc
        try:
            with push_lock:  # the guarantee for stores without an atomic create
                return store.push(model_dir, name)
        except ContactkitError as exc:
            raise http_error(exc) from exc

    @app.put("/v1/registry/models/{name}/aliases/{alias}", dependencies=auth)
    async def put_alias(name: str, alias: str, request: Request):
        body = await read_limited(request, 4096)
        try:
            version = json.loads(body)["version"]
            if not isinstance(version, int) or isinstance(version, bool):
                raise TypeError
        except (ValueError, KeyError, TypeError) as exc:
            raise HTTPException(422, "version: send {\"version\": <int>}") from exc
        try:
            return store.set_alias(validate_name(name), validate_name(alias, "alias"), version)
        except ContactkitError as exc:
            raise http_error(exc) from exc

    if docs:  # the API description names every endpoint: only for token holders
        from fastapi.openapi.docs import get_swagger_ui_html

        @app.get("/openapi.json", dependencies=auth, include_in_schema=False)
        async def openapi_json():
            return app.openapi()

        @app.get("/docs", dependencies=auth, include_in_schema=False)
        async def docs_page():
            return get_swagger_ui_html(openapi_url="/openapi.json", title=app.title)

    app.state.registry = reg
    app.state.token_required = token is not None
    app.state.models = models
    app.state.compute = compute
    app.state.batcher = batcher
    return app


_ACCESS = "%s %s %s %d %.2f ms"
_ACCESS_PREDICT = _ACCESS + " model=%s version=%s"
_PREDICT_PREFIX, _PREDICT_SUFFIX = "/v1/models/", "/predict"


def _header(scope, name: bytes) -> str:
    """The first value of request header ``name`` (lower case) in an ASGI scope, or ""."""
    for key, value in scope["headers"]:
        if key == name:
            return value.decode("latin-1")
    return ""


def _error_body(detail: Any) -> bytes:
    """``{"detail": ...}`` as FastAPI's HTTPException handler writes it."""
    return json.dumps({"detail": detail}, ensure_ascii=False, allow_nan=False, indent=None,
                      separators=(",", ":")).encode("utf-8")


_SERVICE_APP = None


def _service_app_class():
    """The service's FastAPI subclass (made on first use: fastapi is imported lazily here).

    Every request passes the access log (:class:`_AccessLog`) first; ``POST /v1/models/{ref}/predict``
    then goes to the app's ``predict_asgi`` (set by :func:`create_app`), everything else to FastAPI.
    """
    global _SERVICE_APP
    if _SERVICE_APP is None:
        from fastapi import FastAPI

        class ServiceApp(FastAPI):
            predict_asgi = None
            _entry = None

            async def __call__(self, scope, receive, send) -> None:
                if self._entry is None:
                    self._entry = _AccessLog(self._dispatch)
                await self._entry(scope, receive, send)

            async def _dispatch(self, scope, receive, send) -> None:
                if (scope["type"] == "http" and scope["method"] == "POST" and self.predict_asgi is not None
                        and not scope.get("root_path")):
                    path = scope["path"]  # the route's {ref}: one non-empty path segment
                    if path.startswith(_PREDICT_PREFIX) and path.endswith(_PREDICT_SUFFIX):
                        ref = path[len(_PREDICT_PREFIX):-len(_PREDICT_SUFFIX)]
                        if ref and "/" not in ref:
                            return await self.predict_asgi(ref, scope, receive, send)
                await FastAPI.__call__(self, scope, receive, send)

        _SERVICE_APP = ServiceApp
    return _SERVICE_APP


class _AccessLog:
    """ASGI middleware: one ``contactkit.serve.access`` INFO record per HTTP request (client, method,
    path, status, milliseconds; for a predict also the model ref as sent and the version that answered).

    When the logger does not take INFO the request goes straight through: no clock read, no record.
    The record's fields are also attributes (``method``, ``path``, ``status``, ``duration_ms``,
    ``model``, ``version``) for structured handlers. Its message is formatted by the handler, which
    :func:`configure_logging` runs on its own thread.
    """

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or not access_log.isEnabledFor(logging.INFO):
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        raw = scope.get("raw_path")  # as sent: no decoded newlines or other controls reach the log
        path = raw.decode("latin-1") if raw else scope["path"]
        predict = path.startswith(_PREDICT_PREFIX) and path.endswith(_PREDICT_SUFFIX)
        seen = [500, None]  # status, X-Contactkit-Version (500 if the app raises before answering)

        async def send_seen(message):
            if message["type"] == "http.response.start":
                seen[0] = message["status"]
                if predict:
                    for key, value in message.get("headers", ()):
                        if key == b"x-contactkit-version":
                            seen[1] = value.decode("latin-1")
            await send(message)

        try:
            await self.app(scope, receive, send_seen)
        finally:
            ms = (time.perf_counter() - t0) * 1e3
            client = scope.get("client")
            host = client[0] if client else "-"
            fields = {"method": scope["method"], "path": path, "status": seen[0], "duration_ms": ms,
                      "model": None, "version": seen[1]}
            if predict:
                fields["model"] = ref = path[len(_PREDICT_PREFIX):-len(_PREDICT_SUFFIX)]
                msg, args = _ACCESS_PREDICT, (host, scope["method"], path, seen[0], ms, ref, seen[1] or "-")
            else:
                msg, args = _ACCESS, (host, scope["method"], path, seen[0], ms)
            # makeRecord + handle is log.info without its caller lookup (a stack walk per record);
            # filters and handlers apply as usual.
            access_log.handle(access_log.makeRecord(access_log.name, logging.INFO, "", 0, msg, args, None,
                                                    extra=fields))


try:  # orjson (the serve extra) parses and writes the tensor payloads several times faster
    import orjson

    def _loads(body: bytes):
        try:
            return orjson.loads(body)
        except orjson.JSONDecodeError:  # NaN / Infinity literals (Python's json writes them): the stdlib
            return json.loads(body)  # reads them, so the field check can name the non-finite input

    def _dumps(obj) -> bytes:
        return orjson.dumps(obj)
except ImportError:  # pragma: no cover - the standard library does the same, slower
    _loads = json.loads

    def _dumps(obj) -> bytes:
        return json.dumps(obj).encode()


def _parse(body: bytes) -> Any:
    """A predict body as JSON; 400 naming the error otherwise."""
    from fastapi import HTTPException

    try:
        return _loads(body)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError, orjson's, deep nesting
        raise HTTPException(400, f"body is not JSON ({exc.__class__.__name__}: {exc})"[:500]) from exc


def _call_fields(req: Any) -> tuple[str, str]:
    """(module, format) of a parsed predict body; 422 naming the field for a wrong type."""
    from fastapi import HTTPException

    if not isinstance(req, dict) or "inputs" not in req:
        raise HTTPException(422, "inputs: missing; send {\"inputs\": {name: value}, \"module\": ...}")
    if not isinstance(req["inputs"], dict):
        raise HTTPException(422, f"inputs: expected a JSON object {{name: value}}, got {type(req['inputs']).__name__}")
    module = req.get("module")
    if module is None or module == "":
        module = "rollout"
    if not isinstance(module, str):
        raise HTTPException(422, f"module: expected a string, got {type(module).__name__}")
    fmt = req.get("format", "json")
    if not isinstance(fmt, str) or fmt not in ("json", "b64"):
        raise HTTPException(422, f"format: {fmt!r} is not json | b64"[:300])
    return module, fmt


def _dumps_outputs_chunked(head: dict, outputs, fmt: str, nan_ok: frozenset[str] = frozenset()) -> bytes:
    """The predict response as :func:`_dumps` writes it, output by output and row by row, so no
    single call holds the GIL for long. Non-finite outputs raise SchemaError as encode_outputs does
    (NaN in the ``nan_ok`` outputs is written as null)."""
    import numpy as np

    parts = [_dumps(head)[:-1], b',"outputs":{']
    for i, (key, value) in enumerate(outputs.items()):
        arr = np.asarray(value)
        if arr.ndim == 0 or fmt == "b64" or arr.size <= S.CHUNK_ELEMENTS:
            enc = _dumps(S.encode_outputs({key: arr}, fmt, check_finite=True, nan_ok=nan_ok)[key])
        else:
            for row in arr:
                if row.dtype.kind == "f" and not np.isfinite(row).all():
                    S.encode_outputs({key: row}, fmt, check_finite=True, nan_ok=nan_ok)  # raises naming it
            enc = b"[" + b",".join(_dumps(row.tolist()) for row in arr) + b"]"
        parts += [b"," if i else b"", _dumps(key), b":", enc]
    parts.append(b"}}")
    return b"".join(parts)


# --------------------------------------------------------------------------- running it


def _set_threads() -> None:
    """One torch thread per core this process may run on (the service is often pinned); nothing
    without torch (onnxruntime sessions set their own threads)."""
    if not F.torch_available():
        return
    try:
        import torch

        torch.set_num_threads(max(1, len(os.sched_getaffinity(0))))
    except (ImportError, AttributeError):  # pragma: no cover - non-Linux
        pass


def read_token(token: str | None = None, token_file: str | Path | None = None) -> str | None:
    """The service token: ``token``, else the first line of ``token_file``, else the file named by
    ``$CONTACTKIT_TOKEN_FILE``, else ``$CONTACTKIT_TOKEN``; None when none is set.

    A file (or the environment) keeps the token out of the process list, where ``--token`` shows it.
    """
    token_file = token_file or os.environ.get("CONTACTKIT_TOKEN_FILE") or None
    if not token and token_file:
        path = Path(token_file)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ContactkitError(f"--token-file {path}: cannot read it ({exc})") from exc
        token = text.strip().splitlines()[0].strip() if text.strip() else ""
        if not token:
            raise ContactkitError(f"--token-file {path}: the file is empty")
        try:
            if path.stat().st_mode & 0o077:
                log.warning("token file %s is readable by other users (chmod 600 it)", path)
        except OSError:  # pragma: no cover - it was just read
            pass
    return token or os.environ.get("CONTACTKIT_TOKEN") or None


def _http_protocol():
    """uvicorn's HTTP protocol with a request-head timeout (uvicorn has none: a client that never
    finishes its headers would hold the connection forever)."""
    from uvicorn.protocols.http.auto import AutoHTTPProtocol

    class HeadTimeoutProtocol(AutoHTTPProtocol):  # type: ignore[valid-type, misc]
        _head_timer = None
        _head_cycle = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm_head_timer()

        def _arm_head_timer(self) -> None:
            self._head_cycle = getattr(self, "cycle", None)
            self._head_timer = self.loop.call_later(HEADER_TIMEOUT_S, self._head_timeout)

        def _head_timeout(self) -> None:
            self._head_timer = None
            cycle = getattr(self, "cycle", None)
            if cycle is self._head_cycle and (cycle is None or cycle.response_complete):
                self.transport.close()  # no new request began since the timer was armed

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            cycle = getattr(self, "cycle", None)
            if self._head_timer is None and (cycle is None or cycle.response_complete):
                self._arm_head_timer()

        def connection_lost(self, exc) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None
            super().connection_lost(exc)

    return HeadTimeoutProtocol


LOG_LEVELS = ("debug", "info", "warning", "error")


class _QueueHandler(logging.handlers.QueueHandler):
    """Hands records to the writer thread as they are: the event loop neither formats nor writes.

    A record whose arguments are not plain values is formatted here (they could change before the
    writer gets to it); when the queue is full (stderr not being read) records are dropped, so a
    stalled reader never holds up a request.
    """

    _PLAIN = frozenset({str, int, float, bool, type(None), bytes})

    def __init__(self, q, max_queued: int):
        super().__init__(q)
        self.max_queued, self.dropped = max_queued, 0

    def prepare(self, record):
        if record.args and not all(type(a) in self._PLAIN for a in
                                   (record.args if isinstance(record.args, tuple) else (record.args,))):
            record.msg, record.args = record.getMessage(), None
        return record

    def enqueue(self, record) -> None:
        if self.queue.qsize() < self.max_queued:
            self.queue.put_nowait(record)
        else:
            self.dropped += 1


class LogSetup:
    """What :func:`configure_logging` installed: the handler on the ``contactkit`` logger and its
    writer thread. :meth:`close` writes what is queued and removes both."""

    def __init__(self, logger: logging.Logger, handler: _QueueHandler, out: logging.Handler, old_level: int):
        self.logger, self.handler, self.out, self._old_level = logger, handler, out, old_level
        self.thread = threading.Thread(target=self._write, daemon=True, name="contactkit-log")
        self.thread.start()

    def _write(self) -> None:
        q = self.handler.queue
        while (record := q.get()) is not None:
            self.out.handle(record)

    def close(self, timeout: float = 5.0) -> None:
        """Stop logging here; waits up to ``timeout`` s for the queued lines (a reader that stopped
        reading stderr cannot hold up the exit)."""
        self.logger.removeHandler(self.handler)
        self.logger.setLevel(self._old_level)
        if self.handler.dropped:
            self.handler.queue.put(logging.makeLogRecord({
                "name": log.name, "levelno": logging.WARNING, "levelname": "WARNING",
                "msg": f"{self.handler.dropped} log records dropped (stderr was not read fast enough)"}))
        self.handler.queue.put(None)
        self.thread.join(timeout)


def configure_logging(level: str = "info", stream=None, max_queued: int = 10_000) -> LogSetup:
    """Log the ``contactkit`` loggers at ``level`` (debug | info | warning | error) to ``stream``
    (default stderr), one ``time LEVEL logger: message`` line each; :meth:`LogSetup.close` undoes it.

    Records go through a queue (at most ``max_queued``; more are dropped and counted) to a writer
    thread, so a request that logs pays for the record only: the line is formatted and written off
    the event loop.
    """
    if level not in LOG_LEVELS:
        raise ContactkitError(f"log level {level!r}: expected one of {' | '.join(LOG_LEVELS)}")
    out = logging.StreamHandler(stream if stream is not None else sys.stderr)
    out.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler = _QueueHandler(queue.SimpleQueue(), max_queued)  # SimpleQueue: a lock-free put
    logger = logging.getLogger("contactkit")
    old = logger.level
    logger.setLevel(level.upper())
    logger.addHandler(handler)
    return LogSetup(logger, handler, out, old)


def _versions_text(versions: list[int]) -> str:
    if len(versions) <= 6:
        return ", ".join(map(str, versions)) or "none"
    return f"{versions[0]}..{versions[-1]} ({len(versions)})"


def log_startup(app, addresses: list[str]) -> None:
    """The startup lines: where the service listens, the registry, and the models it serves (names,
    versions and aliases as the registry lists them now; aliases are still resolved per request)."""
    from contactkit import __version__

    reg = app.state.registry
    log.info("contactkit %s inference service listening on %s (%s)", __version__, ", ".join(addresses),
             "bearer token required" if app.state.token_required else "no token")
    log.info("registry: %s", reg.url)
    try:
        rows = reg.list()
    except ContactkitError as exc:
        log.warning("registry: cannot list its models now (%s)", exc)
        return
    if not rows:
        log.info("no models in the registry yet (push one: contactkit registry push DIR NAME)")
    for r in rows:
        aliases = ", ".join(f"@{a} -> {v}" for a, v in sorted(r["aliases"].items()))
        log.info("model %s: versions %s%s", r["name"], _versions_text(r["versions"]),
                 f"; aliases {aliases}" if aliases else "")
        for what, why in broken_records(r):
            log.warning("model %s%s is broken: %s", r["name"], what, why)


def build_server(app, host: str = "127.0.0.1", port: int = 8080, log_level: str = "info"):
    """The uvicorn server :func:`serve` runs for ``app`` (``server.run()`` blocks); it logs
    :func:`log_startup` once its sockets are bound (``port=0``: the port the system picked).
    ``log_level`` is the service's: uvicorn's own loggers stay at warning unless it is higher."""
    import uvicorn

    class _Server(uvicorn.Server):
        async def startup(self, sockets=None) -> None:
            await super().startup(sockets=sockets)
            if self.started:
                addresses = []
                for server in self.servers:
                    for sock in server.sockets or ():
                        host_, port_ = sock.getsockname()[:2]
                        addresses.append(f"http://[{host_}]:{port_}" if ":" in host_ else f"http://{host_}:{port_}")
                log_startup(self.config.app, addresses)

    uv_level = log_level if log_level in ("warning", "error") else "warning"
    return _Server(uvicorn.Config(app, host=host, port=port, log_level=uv_level, access_log=False,
                                  http=_http_protocol(), timeout_keep_alive=5))


def serve(registry: str | Path, host: str = "127.0.0.1", port: int = 8080, token: str | None = None,
          cache_dir: str | Path | None = None, max_body: int = MAX_PREDICT_BODY, max_batch: int = MAX_BATCH,
          token_file: str | Path | None = None, docs: bool = False, log_level: str | None = None) -> None:
    """Run the service in the foreground until interrupted.

    ``log_level`` (debug | info | warning | error): log the startup lines and, at info or below, one
    access line per request to stderr (:func:`configure_logging`). None (the default for callers
    of this function) leaves logging as the process set it up; ``contactkit serve run`` passes info.
    """
    setup = configure_logging(log_level) if log_level is not None else None
    try:
        token = read_token(token, token_file)
        if token is None and host not in ("127.0.0.1", "localhost", "::1"):
            log.warning("serving on %s without a token: anyone on the network can push and move aliases", host)
        _set_threads()
        app = create_app(registry, token=token, cache_dir=cache_dir, max_body=max_body, max_batch=max_batch,
                         docs=docs)
        server = build_server(app, host, port, log_level=log_level or "warning")
        gc.collect()
        gc.freeze()  # the imports' objects out of the collector's sight: shorter gen-2 pauses under load
        try:
            server.run()
        except KeyboardInterrupt:  # Ctrl+C: uvicorn has shut down already
            pass
        if not server.started:  # it could not bind (uvicorn logged why)
            raise SystemExit(3)
    finally:
        if setup is not None:
            setup.close()


class BackgroundServer:
    """A real uvicorn server on 127.0.0.1 in a daemon thread, on a free port (tests, the demo).

    with BackgroundServer(app) as url: httpx.get(url + "/healthz")
    """

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0):
        import uvicorn

        self.server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning",
                                                    access_log=False, lifespan="off", http=_http_protocol()))
        self.thread = threading.Thread(target=self.server.run, daemon=True, name="contactkit-serve")
        self.url = ""

    def __enter__(self) -> str:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise ContactkitError("the inference service did not start")
            time.sleep(0.01)
        host, port = self.server.servers[0].sockets[0].getsockname()[:2]
        self.url = f"http://{host}:{port}"
        return self.url

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)
