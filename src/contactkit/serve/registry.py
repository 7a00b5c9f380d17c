"""Model registry: immutable numbered versions, movable aliases, sha256-verified pulls, offline cache.

A registry is a *store* named by a URL:

- a local path (or ``file://``): :class:`LocalStore`; versions are claimed with
  ``os.mkdir`` so concurrent pushes of one name always get distinct numbers;
- any other fsspec URL (``s3://…``, ``memory://…``; needs that filesystem's
  package): :class:`FsspecStore`, same layout, but object stores have no
  atomic create-if-absent, so concurrent pushes of one name must go through
  the service;
- ``http(s)://HOST:PORT``: :class:`HttpStore`, the inference service
  (:mod:`contactkit.serve.service`) in front of one of the above, which
  serialises pushes.

Store layout (docs/serving.md)::

    <root>/<name>/versions/<n>/<files of the exported model>
    <root>/<name>/versions/<n>/MANIFEST.json   written last: the version exists once it does
    <root>/<name>/aliases/<alias>.json         {"version": n, "set_at", "set_by"}

``MANIFEST.json`` records every file's sha256 and size at push. A pull
(:meth:`Registry.pull`) downloads into a hidden staging directory of the
local cache, verifies every file, and only then renames it into the cache and
copies it to the destination the same way, so a tampered or missing file
fails the pull and leaves the destination as it was. Cached versions load with
the network down, and the last resolution of each alias is remembered for that
case.

References: ``name``, ``name:3`` (a version), ``name@production`` (an alias);
names and aliases match ``[a-z0-9][a-z0-9_-]*`` (at most 64 characters).
"""

from __future__ import annotations

import getpass
import hashlib
import io
import json
import logging
import os
import re
import shutil
import socket
import tarfile
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from contactkit.errors import ContactkitError
from contactkit.serve import spec as S

log = logging.getLogger(__name__)

MANIFEST_FILE = "MANIFEST.json"
MANIFEST_FORMAT = "contactkit.registry.version"
NAME_RE = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}\Z")
_CHUNK = 1 << 20


class RegistryError(ContactkitError):
    """A registry operation was refused (bad name, unknown version, unreachable store…)."""


class IntegrityError(RegistryError):
    """A pulled file is missing or its sha256/size differs from the manifest."""


class StoreUnavailable(RegistryError):
    """The store cannot be reached (network down, mount missing)."""


# --------------------------------------------------------------------------- names and references


def validate_name(name: str, what: str = "model name") -> str:
    """``name`` if it matches ``[a-z0-9][a-z0-9_-]*`` (<= 64 chars); else RegistryError."""
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise RegistryError(f"{what} {name!r} is invalid: use lower-case letters, digits, '_' and '-', "
                            "starting with a letter or digit (at most 64 characters)")
    return name


@dataclass(frozen=True)
class ModelRef:
    """``name``, ``name:version`` or ``name@alias``."""

    name: str
    version: int | None = None
    alias: str | None = None

    def __str__(self) -> str:
        if self.version is not None:
            return f"{self.name}:{self.version}"
        return f"{self.name}@{self.alias}" if self.alias else self.name


def parse_ref(text: str | ModelRef) -> ModelRef:
    """Parse ``name``, ``name:VERSION`` or ``name@ALIAS``; RegistryError naming what is wrong."""
    if isinstance(text, ModelRef):
        return text
    text = str(text).strip()
    if "@" in text:
        name, alias = text.split("@", 1)
        return ModelRef(validate_name(name), alias=validate_name(alias, "alias"))
    if ":" in text:
        name, version = text.split(":", 1)
        if not version.isdigit() or int(version) < 1:
            raise RegistryError(f"{text!r}: version must be a positive integer (name:3)")
        return ModelRef(validate_name(name), version=int(version))
    return ModelRef(validate_name(text))


def default_registry_url() -> str:
    """``$CONTACTKIT_REGISTRY``, else ``~/.local/share/contactkit/registry``."""
    return os.environ.get("CONTACTKIT_REGISTRY") or str(Path.home() / ".local/share/contactkit/registry")


def default_cache_dir() -> Path:
    """``$CONTACTKIT_CACHE``, else ``~/.cache/contactkit/models``."""
    return Path(os.environ.get("CONTACTKIT_CACHE") or Path.home() / ".cache/contactkit/models")


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _whoami() -> str:
    try:
        user = getpass.getuser()
    except Exception:  # noqa: BLE001 - no passwd entry in some containers
        user = "unknown"
    return f"{user}@{socket.gethostname()}"


# --------------------------------------------------------------------------- model trees


def model_files(src: Path) -> list[str]:
    """Relative posix paths of the files of an exported model directory, checked for pushing.

    Refuses a directory without a valid config.json, symlinks (their target
    could change after the hash), and the reserved name MANIFEST.json.
    """
    src = Path(src)
    if not src.is_dir():
        raise RegistryError(f"{src}: not a directory")
    S.read_config(src)
    files = []
    for path in sorted(src.rglob("*")):
        rel = path.relative_to(src).as_posix()
        if path.is_symlink():
            raise RegistryError(f"{src}: {rel} is a symlink; push real files only")
        if path.is_dir():
            continue
        if rel == MANIFEST_FILE:
            raise RegistryError(f"{src}: {MANIFEST_FILE} is reserved for the registry; remove it before pushing")
        if "/." in "/" + rel:
            continue  # hidden files (editor swap files, staging leftovers) are not part of the model
        files.append(rel)
    return files


def _safe_rel(rel: str) -> str:
    p = PurePosixPath(rel)
    if p.is_absolute() or ".." in p.parts or not p.parts or rel != p.as_posix():
        raise IntegrityError(f"manifest lists an unsafe path {rel!r}")
    return rel


def verify_tree(root: Path, manifest: dict) -> None:
    """Check every file of ``manifest`` in ``root`` (sha256 and size); IntegrityError naming the first bad one."""
    for rel, meta in sorted(manifest["files"].items()):
        path = Path(root) / _safe_rel(rel)
        if not path.is_file():
            raise IntegrityError(f"{manifest['name']}:{manifest['version']}: {rel} is missing")
        if path.stat().st_size != meta["size"] or S.sha256_file(path) != meta["sha256"]:
            raise IntegrityError(f"{manifest['name']}:{manifest['version']}: {rel} does not match its "
                                 "sha256 from push (tampered or corrupt); refusing it")


# --------------------------------------------------------------------------- stores


class Store:
    """Where versions live. Subclasses implement the primitives; the layout is shared."""

    url: str

    def names(self) -> list[str]:
        raise NotImplementedError

    def versions(self, name: str) -> list[int]:
        raise NotImplementedError

    def aliases(self, name: str) -> dict[str, int]:
        raise NotImplementedError

    def manifest(self, name: str, version: int) -> dict:
        raise NotImplementedError

    def download(self, name: str, version: int, rel: str, dest: Path) -> None:
        raise NotImplementedError

    def push(self, src: Path, name: str) -> dict:
        raise NotImplementedError

    def set_alias(self, name: str, alias: str, version: int) -> dict:
        raise NotImplementedError

    def has_version(self, name: str, version: int) -> bool:
        """Whether name:version exists (is complete)."""
        return int(version) in self.versions(name)

    def resolve_alias(self, name: str, alias: str) -> int:
        """The version ``name@alias`` points at; RegistryError when there is no such alias."""
        aliases = self.aliases(name)
        if alias not in aliases:
            raise RegistryError(f"{name}@{alias}: no such alias; aliases of {name}: {sorted(aliases) or 'none'}")
        return aliases[alias]

    def local_version_dir(self, name: str, version: int) -> Path | None:
        """A local directory holding the version's files, if the store has one (no copy needed)."""
        return None


class FsspecStore(Store):
    """A registry on any fsspec filesystem (layout in the module docstring).

    Version numbers are claimed by writing ``versions/<n>/.claim`` when it is
    absent and reading it back: without an atomic create-if-absent (S3, GCS
    through fsspec) two simultaneous pushes of one name can still collide, so
    push concurrently through the service. Aliases are single objects,
    replaced whole.
    """

    def __init__(self, url: str):
        import fsspec

        self.url = url
        try:
            self.fs, self.root = fsspec.core.url_to_fs(url)
        except ImportError as exc:
            raise RegistryError(f"registry {url}: its filesystem package is not installed ({exc})") from exc
        self.root = self.root.rstrip("/")

    # -- primitives (LocalStore overrides the ones that must be atomic) ---------

    def _p(self, *parts: Any) -> str:
        return "/".join([self.root, *(str(p) for p in parts)])

    def _listdir(self, path: str) -> list[str]:
        try:
            return sorted(PurePosixPath(p.rstrip("/")).name for p in self.fs.ls(path, detail=False))
        except FileNotFoundError:
            return []

    def _exists(self, path: str) -> bool:
        return self.fs.exists(path)

    def _read(self, path: str) -> bytes:
        try:
            return self.fs.cat_file(path)
        except FileNotFoundError as exc:
            raise RegistryError(f"registry {self.url}: {path} not found") from exc

    def _write_atomic(self, path: str, data: bytes) -> None:
        self.fs.pipe_file(path, data)

    def _claim(self, vdir: str) -> bool:
        marker = f"{vdir}/.claim"
        if self.fs.exists(marker):
            return False
        token = uuid.uuid4().hex.encode()
        self.fs.pipe_file(marker, token)
        return self.fs.cat_file(marker) == token

    def _check_root(self) -> None:
        # An object store has no directories: an absent root is an empty registry, not an outage.
        try:
            self.fs.exists(self.root)
        except OSError as exc:
            raise StoreUnavailable(f"registry {self.url} is unreachable ({exc})") from exc

    # -- layout ----------------------------------------------------------------

    def names(self) -> list[str]:
        self._check_root()
        return [n for n in self._listdir(self.root) if NAME_RE.match(n) and self.versions(n)]

    def _claimed(self, name: str) -> list[int]:
        return sorted(int(v) for v in self._listdir(self._p(name, "versions")) if v.isdigit())

    def versions(self, name: str) -> list[int]:
        validate_name(name)
        self._check_root()
        return [v for v in self._claimed(name) if self._exists(self._p(name, "versions", v, MANIFEST_FILE))]

    def aliases(self, name: str) -> dict[str, int]:
        validate_name(name)
        self._check_root()
        out = {}
        for fname in self._listdir(self._p(name, "aliases")):
            if fname.endswith(".json") and NAME_RE.match(fname[:-5]):
                out[fname[:-5]] = int(json.loads(self._read(self._p(name, "aliases", fname)))["version"])
        return out

    def has_version(self, name: str, version: int) -> bool:
        return self._exists(self._p(validate_name(name), "versions", int(version), MANIFEST_FILE))

    def resolve_alias(self, name: str, alias: str) -> int:
        path = self._p(validate_name(name), "aliases", f"{validate_name(alias, 'alias')}.json")
        try:
            return int(json.loads(self.fs.cat_file(path))["version"])
        except FileNotFoundError:
            self._check_root()
            raise RegistryError(f"{name}@{alias}: no such alias; aliases of {name}: "
                                f"{sorted(self.aliases(name)) or 'none'}") from None

    def manifest(self, name: str, version: int) -> dict:
        validate_name(name)
        self._check_root()
        path = self._p(name, "versions", int(version), MANIFEST_FILE)
        if not self._exists(path):
            known = self.versions(name)
            raise RegistryError(f"{name}:{version} does not exist in {self.url}; versions: {known or 'none'}")
        return json.loads(self._read(path))

    def download(self, name: str, version: int, rel: str, dest: Path) -> None:
        src = self._p(name, "versions", int(version), _safe_rel(rel))
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            with self.fs.open(src, "rb") as fin, open(dest, "wb") as fout:
                shutil.copyfileobj(fin, fout, _CHUNK)
        except FileNotFoundError as exc:
            raise IntegrityError(f"{name}:{version}: {rel} is missing from the store") from exc

    def _put(self, src: Path, dest: str) -> tuple[str, int]:
        """Copy a local file into the store, hashing the bytes as they are written."""
        h, size = hashlib.sha256(), 0
        self.fs.makedirs(str(PurePosixPath(dest).parent), exist_ok=True)
        with open(src, "rb") as fin, self.fs.open(dest, "wb") as fout:
            while block := fin.read(_CHUNK):
                h.update(block)
                size += len(block)
                fout.write(block)
        return h.hexdigest(), size

    def push(self, src: Path, name: str) -> dict:
        """Store ``src`` (an exported model dir) as the next version of ``name``; returns its manifest."""
        validate_name(name)
        src = Path(src)
        files = model_files(src)
        cfg = S.read_config(src)
        version = max(self._claimed(name), default=0) + 1
        while not self._claim(self._p(name, "versions", version)):
            version += 1  # someone else took it: the next one
        vdir = self._p(name, "versions", version)
        entries = {}
        for rel in files:
            sha, size = self._put(src / rel, f"{vdir}/{rel}")
            entries[rel] = {"sha256": sha, "size": size}
        manifest = {"format": MANIFEST_FORMAT, "format_version": 1, "name": name, "version": version,
                    "files": entries, "family": cfg["family"], "family_version": cfg.get("family_version"),
                    "data_manifest_hash": (cfg.get("data") or {}).get("manifest_hash"),
                    "pushed_at": _now(), "pushed_by": _whoami()}
        self._write_atomic(f"{vdir}/{MANIFEST_FILE}", json.dumps(manifest, indent=1, sort_keys=True).encode())
        return manifest

    def set_alias(self, name: str, alias: str, version: int) -> dict:
        validate_name(name)
        validate_name(alias, "alias")
        if not self._exists(self._p(name, "versions", int(version), MANIFEST_FILE)):
            raise RegistryError(f"cannot point {name}@{alias} at {name}:{version}: no such version "
                                f"(versions: {self.versions(name) or 'none'})")
        record = {"name": name, "alias": alias, "version": int(version), "set_at": _now(), "set_by": _whoami()}
        self._write_atomic(self._p(name, "aliases", f"{alias}.json"), json.dumps(record).encode())
        return record


class LocalStore(FsspecStore):
    """A registry in a local (or NFS-mounted) directory; version claims are ``os.mkdir`` (atomic)."""

    def __init__(self, root: str | Path):
        root = str(root)
        if root.startswith("file://"):
            root = root[len("file://"):]
        super().__init__(str(Path(root).expanduser().absolute()))
        self.root = str(Path(self.root))

    def _claim(self, vdir: str) -> bool:
        Path(vdir).parent.mkdir(parents=True, exist_ok=True)
        try:
            os.mkdir(vdir)  # fails if it exists, atomically: the one primitive the guarantee rests on
            return True
        except FileExistsError:
            return False

    def _write_atomic(self, path: str, data: bytes) -> None:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)

    def _check_root(self) -> None:
        if not Path(self.root).is_dir():
            raise StoreUnavailable(f"registry {self.root} does not exist; create it or check the mount")

    def ensure(self) -> LocalStore:
        """Create the root directory (a new, empty registry)."""
        Path(self.root).mkdir(parents=True, exist_ok=True)
        return self

    def local_version_dir(self, name: str, version: int) -> Path | None:
        return Path(self._p(name, "versions", int(version)))


class HttpStore(Store):
    """The registry behind a running ``contactkit serve run`` (endpoints: docs/serving.md)."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0):
        import httpx

        self.url = url.rstrip("/")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._client = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)
        self._httpx = httpx

    def _request(self, method: str, path: str, **kw):
        try:
            resp = self._client.request(method, path, **kw)
        except self._httpx.TransportError as exc:
            raise StoreUnavailable(f"registry {self.url} is unreachable ({type(exc).__name__})") from exc
        self._raise_for(resp)
        return resp

    def _raise_for(self, resp) -> None:
        if resp.status_code < 400:
            return
        try:
            detail = resp.json().get("detail", resp.text)
        except ValueError:
            detail = resp.text
        if resp.status_code == 401:
            raise RegistryError(f"registry {self.url}: unauthorized ({detail}); pass --token or set CONTACTKIT_TOKEN")
        raise RegistryError(f"registry {self.url}: {detail} (HTTP {resp.status_code})")

    def names(self) -> list[str]:
        return [m["name"] for m in self._request("GET", "/v1/registry/models").json()["models"]]

    def _model(self, name: str) -> dict:
        return self._request("GET", f"/v1/registry/models/{validate_name(name)}").json()

    def versions(self, name: str) -> list[int]:
        return self._model(name)["versions"]

    def aliases(self, name: str) -> dict[str, int]:
        return self._model(name)["aliases"]

    def manifest(self, name: str, version: int) -> dict:
        return self._request("GET", f"/v1/registry/models/{validate_name(name)}/versions/{int(version)}").json()

    def download(self, name: str, version: int, rel: str, dest: Path) -> None:
        dest.parent.mkdir(parents=True, exist_ok=True)
        url = f"/v1/registry/models/{validate_name(name)}/versions/{int(version)}/files/{_safe_rel(rel)}"
        try:
            with self._client.stream("GET", url) as resp:
                if resp.status_code == 404:
                    raise IntegrityError(f"{name}:{version}: {rel} is missing from the store")
                if resp.status_code >= 400:
                    resp.read()
                    self._raise_for(resp)
                with open(dest, "wb") as f:
                    for block in resp.iter_bytes(_CHUNK):
                        f.write(block)
        except self._httpx.TransportError as exc:
            raise StoreUnavailable(f"registry {self.url} is unreachable ({type(exc).__name__})") from exc

    def push(self, src: Path, name: str) -> dict:
        """Upload ``src`` as one tar; the server hashes what it stored and the client compares."""
        validate_name(name)
        src = Path(src)
        files = model_files(src)
        local = {rel: S.sha256_file(src / rel) for rel in files}
        with tempfile.TemporaryFile() as buf:
            with tarfile.open(fileobj=buf, mode="w") as tar:
                for rel in files:
                    tar.add(src / rel, arcname=rel, recursive=False)
            size, h = buf.tell(), hashlib.sha256()
            buf.seek(0)
            while block := buf.read(_CHUNK):
                h.update(block)
            buf.seek(0)

            def body() -> Iterator[bytes]:  # streamed: a model of several GB never sits in memory
                while block := buf.read(_CHUNK):
                    yield block

            headers = {"Content-Type": "application/x-tar", "Content-Length": str(size),
                       "X-Content-SHA256": h.hexdigest()}
            manifest = self._request("POST", f"/v1/registry/models/{name}/versions", content=body(),
                                     headers=headers).json()
        stored = {rel: meta["sha256"] for rel, meta in manifest["files"].items()}
        if stored != local:
            raise IntegrityError(f"push {name}:{manifest['version']}: the server stored different bytes "
                                 "than were sent; do not use that version")
        return manifest

    def set_alias(self, name: str, alias: str, version: int) -> dict:
        validate_name(alias, "alias")
        return self._request("PUT", f"/v1/registry/models/{validate_name(name)}/aliases/{alias}",
                             json={"version": int(version)}).json()


def open_store(url: str | Path | None = None, token: str | None = None) -> Store:
    """The store for ``url`` (default :func:`default_registry_url`): http(s) service, fsspec URL or path."""
    url = str(url or default_registry_url())
    if url.startswith(("http://", "https://")):
        return HttpStore(url, token=token if token is not None else os.environ.get("CONTACTKIT_TOKEN"))
    if "://" not in url or url.startswith("file://"):
        return LocalStore(url)
    return FsspecStore(url)


# --------------------------------------------------------------------------- the registry a user talks to


def _copy_tree(src: Path, dest: Path, rels: Iterator[str]) -> None:
    for rel in rels:
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / rel, dest / rel)


class Registry:
    """Push, list, show, alias and pull against one store, with a local verified cache.

    url: store URL (see :func:`open_store`); token: bearer token for an
    http(s) store (default ``$CONTACTKIT_TOKEN``); cache_dir: where pulled
    versions are kept (default :func:`default_cache_dir`), one subdirectory
    per store URL so two registries never mix.
    """

    def __init__(self, url: str | Path | None = None, *, token: str | None = None,
                 cache_dir: str | Path | None = None):
        self.store = open_store(url, token)
        self.url = self.store.url
        key = hashlib.sha256(self.url.encode()).hexdigest()[:12]
        self.cache = Path(cache_dir or default_cache_dir()).expanduser() / key

    # -- writes ----------------------------------------------------------------

    def push(self, src: str | Path, name: str) -> dict:
        """Push an exported model directory as the next version of ``name``; returns the manifest."""
        if isinstance(self.store, LocalStore):
            self.store.ensure()
        return self.store.push(Path(src), name)

    def alias(self, name: str, version: int, alias: str) -> dict:
        """Point ``name@alias`` at ``name:version`` (moves it if it exists)."""
        return self.store.set_alias(name, alias, int(version))

    # -- reads -----------------------------------------------------------------

    def list(self) -> list[dict]:
        """[{name, versions, aliases}] for every model in the store."""
        return [{"name": n, "versions": self.store.versions(n), "aliases": self.store.aliases(n)}
                for n in self.store.names()]

    def resolve(self, ref: str | ModelRef) -> int:
        """The version a reference names; an alias is looked up now (cached resolution if offline).

        A bare name resolves to the newest version.
        """
        ref = parse_ref(ref)
        if ref.version is not None:
            return ref.version
        record = self.cache / ref.name / "aliases" / f"{ref.alias}.json"
        try:
            if ref.alias is None:
                versions = self.store.versions(ref.name)
                if not versions:
                    raise RegistryError(f"{ref.name}: no versions in {self.url}")
                return versions[-1]
            aliases = self.store.aliases(ref.name)
        except StoreUnavailable:
            if ref.alias is None or not record.is_file():
                raise
            version = int(json.loads(record.read_text())["version"])
            log.warning("registry %s unreachable: using the cached resolution %s -> %d", self.url, ref, version)
            return version
        if ref.alias not in aliases:
            raise RegistryError(f"{ref}: no such alias; aliases of {ref.name}: {sorted(aliases) or 'none'}")
        record.parent.mkdir(parents=True, exist_ok=True)
        tmp = record.with_name(f".{record.name}.{uuid.uuid4().hex[:8]}")
        tmp.write_text(json.dumps({"version": aliases[ref.alias], "resolved_at": _now()}))
        os.replace(tmp, record)
        return aliases[ref.alias]

    def show(self, ref: str | ModelRef) -> dict:
        """A bare name: {name, versions, aliases}; with :version or @alias: that version's manifest."""
        ref = parse_ref(ref)
        if ref.version is None and ref.alias is None:
            versions = self.store.versions(ref.name)
            if not versions:
                raise RegistryError(f"{ref.name}: no such model in {self.url}")
            return {"name": ref.name, "versions": versions, "aliases": self.store.aliases(ref.name)}
        version = self.resolve(ref)
        manifest = self.store.manifest(ref.name, version)
        return {**manifest, "aliases": [a for a, v in self.store.aliases(ref.name).items() if v == version]}

    # -- pull ------------------------------------------------------------------

    def cached(self, name: str, version: int) -> Path | None:
        """The verified cache directory of name:version, or None (a corrupt entry is removed)."""
        path = self.cache / validate_name(name) / str(int(version))
        if not (path / MANIFEST_FILE).is_file():
            return None
        try:
            verify_tree(path, json.loads((path / MANIFEST_FILE).read_text()))
        except (IntegrityError, json.JSONDecodeError, KeyError) as exc:
            log.warning("cache entry %s is corrupt (%s): dropping it", path, exc)
            shutil.rmtree(path, ignore_errors=True)
            return None
        return path

    def _fetch(self, name: str, version: int) -> Path:
        """Download name:version into the cache through a verified staging directory."""
        manifest = self.store.manifest(name, version)
        if manifest.get("name") != name or int(manifest.get("version", -1)) != int(version):
            raise IntegrityError(f"{name}:{version}: the store's manifest names "
                                 f"{manifest.get('name')}:{manifest.get('version')}")
        final = self.cache / name / str(version)
        final.parent.mkdir(parents=True, exist_ok=True)
        stage = final.parent / f".partial-{version}-{uuid.uuid4().hex[:8]}"
        try:
            local = self.store.local_version_dir(name, version)
            for rel in sorted(manifest["files"]):
                _safe_rel(rel)
                if local is not None:
                    if not (local / rel).is_file():
                        raise IntegrityError(f"{name}:{version}: {rel} is missing from the store")
                    _copy_tree(local, stage, iter([rel]))
                else:
                    self.store.download(name, version, rel, stage / rel)
            verify_tree(stage, manifest)
            (stage / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1, sort_keys=True))
            try:
                stage.rename(final)
            except OSError:
                if self.cached(name, version) is None:  # not a concurrent puller's complete copy
                    raise
                shutil.rmtree(stage, ignore_errors=True)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        return final

    def pull(self, ref: str | ModelRef, to: str | Path | None = None) -> Path:
        """Fetch a version (verified) into the cache and, with ``to``, copy it there; returns the directory.

        A cached version is used without contacting the store. ``to`` must be
        absent, empty, or a previous pull (it is then replaced); on any failure
        it is left exactly as it was.
        """
        ref = parse_ref(ref)
        dest = Path(to) if to is not None else None
        if dest is not None and dest.exists():
            if not dest.is_dir() or (any(dest.iterdir()) and not (dest / MANIFEST_FILE).is_file()):
                raise RegistryError(f"--to {dest}: exists and is not a pulled model; choose an empty directory")
        version = self.resolve(ref)
        path = self.cached(ref.name, version) or self._fetch(ref.name, version)
        if dest is None:
            return path
        manifest = json.loads((path / MANIFEST_FILE).read_text())
        dest.parent.mkdir(parents=True, exist_ok=True)
        stage = dest.parent / f".{dest.name}.partial-{uuid.uuid4().hex[:8]}"
        old = dest.parent / f".{dest.name}.old-{uuid.uuid4().hex[:8]}"
        try:
            _copy_tree(path, stage, iter([*manifest["files"], MANIFEST_FILE]))
            verify_tree(stage, manifest)
            if dest.exists():
                dest.rename(old)
            stage.rename(dest)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            if old.exists() and not dest.exists():
                old.rename(dest)
            raise
        shutil.rmtree(old, ignore_errors=True)
        return dest


def read_manifest(model_dir: Path) -> dict | None:
    """MANIFEST.json of a pulled directory, or None for a directory that was never pushed."""
    path = Path(model_dir) / MANIFEST_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def extract_push_tar(data: io.BufferedIOBase, dest: Path) -> None:
    """Unpack an uploaded push tar into ``dest`` (regular files only; no links, no escaping paths)."""
    with tarfile.open(fileobj=data, mode="r:") as tar:
        for member in tar.getmembers():
            if not (member.isfile() or member.isdir()):
                raise RegistryError(f"push: {member.name} is not a regular file")
            _safe_rel(member.name)
        tar.extractall(dest, filter="data")
