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

With a token (``--token`` or ``$CONTACTKIT_TOKEN``) every endpoint but
``/healthz`` needs ``Authorization: Bearer <token>``. An alias is resolved on
every request and each response names the version that answered. Models load
lazily on first use (pulled into the service's verified cache) and stay
loaded; a model that fails to load answers 500 for that model only, the rest
of the service keeps working. Predict inputs are validated against the
model's config.json (4xx naming the field); bodies over the limit get 413.

Pushes are serialised by a lock in the service, so concurrent pushes of one
name get distinct versions on every store the service fronts.
"""

# No `from __future__ import annotations`: FastAPI reads the handlers' annotations at runtime.
import gc
import hashlib
import hmac
import json
import logging
import os
import tarfile
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from contactkit.errors import ContactkitError, SchemaError
from contactkit.serve.batching import MAX_BATCH
from contactkit.serve import spec as S
from contactkit.serve.registry import (HttpStore, IntegrityError, PushTooLarge, Registry, RegistryError,
                                       StoreUnavailable, extract_push_tar, parse_ref, validate_name)

log = logging.getLogger(__name__)

MAX_PREDICT_BODY = 4 << 20
"""Default limit of a predict request body, bytes (a 16k-point cloud as JSON is about 1 MB)."""
MAX_PUSH_BODY = 2 << 30
"""Default limit of a pushed model tar, bytes."""
LOAD_RETRY_S = 30.0
"""A model that failed to load is not retried for this long (its requests get the cached error)."""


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
        # request than torch eager for one observation; otherwise the torch predictor.
        config = json.loads((path / S.CONFIG_FILE).read_text())
        has_onnx = all("onnx" in m for m in config.get("modules", {}).values()) and config.get("modules")
        if has_onnx:
            try:
                return load_dir(path, verify=False, name=name, version=version, backend="onnx")
            except NotImplementedError:
                pass
        return load_dir(path, verify=False, name=name, version=version)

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


def create_app(registry: str | Path, *, token: str | None = None, cache_dir: str | Path | None = None,
               max_body: int = MAX_PREDICT_BODY, max_push: int = MAX_PUSH_BODY, max_batch: int = MAX_BATCH):
    """The FastAPI application serving the store at ``registry`` (a path or fsspec URL).

    ``max_batch``: most samples that concurrent predict requests for one model are run with as one
    batch (:mod:`contactkit.serve.batching`); 1 runs every request alone.
    """
    from fastapi import Depends, FastAPI, HTTPException, Request
    from fastapi.responses import FileResponse, Response, StreamingResponse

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
    push_lock = threading.Lock()
    token = token or None

    app = FastAPI(title="contactkit inference service", version=__version__)

    async def check_token(request: Request) -> None:  # async: no thread-pool hop per request
        if token is None:
            return
        header = request.headers.get("authorization", "")
        scheme, _, given = header.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token.encode()):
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
        async for chunk in request.stream():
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
        # Async and computed inline on the event loop (a hop to the thread pool costs more than a
        # small model call, and the service is pinned to few cores anyway); concurrent requests
        # for one model are run as one batch (contactkit.serve.batching).
        ticket = batcher.started()
        try:
            return await _predict(ref, request, ticket)
        finally:
            batcher.leave(ticket)  # no-op once the request has joined a batch

    async def _predict(ref: str, request: Request, ticket):
        body = await read_limited(request, max_body)
        try:
            req = _loads(body)
        except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError and orjson's error are ValueErrors
            raise HTTPException(400, f"body is not JSON ({exc.__class__.__name__}: {exc})") from exc
        if not isinstance(req, dict) or "inputs" not in req:
            raise HTTPException(422, "inputs: missing; send {\"inputs\": {name: value}, \"module\": ...}")
        name, version = resolve(ref)
        try:
            predictor = models.get(name, version)
        except ContactkitError as exc:
            raise HTTPException(500, str(exc)) from exc
        module = req.get("module") or "rollout"
        config = predictor.config
        if module == "rollout":
            specs = config["predict"]["inputs"]
        elif module in config.get("modules", {}):
            specs = config["modules"][module]["inputs"]
        else:
            known = ", ".join(["rollout", *config.get("modules", {})])
            raise HTTPException(422, f"module: {module!r} is not one of {known}")
        fmt = req.get("format", "json")
        if fmt not in ("json", "b64"):
            raise HTTPException(422, f"format: {fmt!r} is not json | b64")
        try:
            inputs = S.validate_inputs(specs, req["inputs"])
            outputs = await batcher.run(predictor, module, inputs, ticket)
        except SchemaError as exc:
            raise HTTPException(422, str(exc)) from exc
        return Response(_dumps({"model": name, "version": version, "module": module,
                                "outputs": S.encode_outputs(outputs, fmt)}),
                        media_type="application/json", headers={"X-Contactkit-Version": str(version)})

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
            h = hashlib.sha256()
            with open(tar_path, "rb") as f:
                while block := f.read(1 << 20):
                    h.update(block)
            if h.hexdigest() != want_sha.lower():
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

    app.state.registry = reg
    app.state.models = models
    app.state.batcher = batcher
    return app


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


# --------------------------------------------------------------------------- running it


def _set_threads() -> None:
    """One torch thread per core this process may run on (the service is often pinned)."""
    try:
        import torch

        torch.set_num_threads(max(1, len(os.sched_getaffinity(0))))
    except (ImportError, AttributeError):  # pragma: no cover - non-Linux
        pass


def serve(registry: str | Path, host: str = "127.0.0.1", port: int = 8080, token: str | None = None,
          cache_dir: str | Path | None = None, max_body: int = MAX_PREDICT_BODY, max_batch: int = MAX_BATCH) -> None:
    """Run the service in the foreground until interrupted."""
    import uvicorn

    token = token or os.environ.get("CONTACTKIT_TOKEN") or None
    if token is None and host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("serving on %s without a token: anyone on the network can push and move aliases", host)
    _set_threads()
    app = create_app(registry, token=token, cache_dir=cache_dir, max_body=max_body, max_batch=max_batch)
    gc.collect()
    gc.freeze()  # the imports' objects out of the collector's sight: shorter gen-2 pauses under load
    uvicorn.run(app, host=host, port=port, log_level="warning", access_log=False)


class BackgroundServer:
    """A real uvicorn server on 127.0.0.1 in a daemon thread, on a free port (tests, the demo).

    with BackgroundServer(app) as url: httpx.get(url + "/healthz")
    """

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0):
        import uvicorn

        self.server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning",
                                                    access_log=False, lifespan="off"))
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
