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

import ctypes
import errno
import getpass
import hashlib
import io
import json
import logging
import os
import re
import shutil
import socket
import stat
import sys
import tarfile
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from contactkit.config import write_json_atomic
from contactkit.errors import ContactkitError
from contactkit.serve import spec as S

log = logging.getLogger(__name__)

MANIFEST_FILE = "MANIFEST.json"
MANIFEST_FORMAT = "contactkit.registry.version"
PULL_MARKER = "pulled"
"""Key of the record that ``pull --to`` adds to the MANIFEST.json it writes: only a directory with that
marker (and nothing else but the pulled files) is ever replaced by a later pull."""
PULL_MARKER_FORMAT = "contactkit.pull"
NAME_RE = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}\Z")
FILE_MODE = 0o644
"""Mode of every file the registry writes (store, cache, pull destination), whatever the source's mode."""
MAX_PUSH_MEMBERS = 10_000
STALE_AGE_S = 24 * 3600.0
"""A staging directory written from another host is removed once it is this old."""
_CHUNK = 1 << 20
_HOST = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]
_SHA_RE = re.compile(r"[0-9a-f]{64}\Z")


class RegistryError(ContactkitError):
    """A registry operation was refused (bad name, unknown version, unreachable store…)."""


class IntegrityError(RegistryError):
    """A pulled file is missing or its sha256/size differs from the manifest."""


class StoreUnavailable(RegistryError):
    """The store cannot be reached (network down, mount missing)."""


class PushTooLarge(RegistryError):
    """A pushed model would write more bytes than the push limit allows."""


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
    refs = list(S.config_file_refs(S.read_config(src)).values())  # read_config has checked they stay inside
    files = []
    for path in sorted(src.rglob("*")):
        rel = path.relative_to(src).as_posix()
        mode = path.lstat().st_mode
        if stat.S_ISLNK(mode):
            raise RegistryError(f"{src}: {rel} is a symlink; push real files only")
        if stat.S_ISDIR(mode):
            continue
        if "/." in "/" + rel:
            continue  # hidden files (editor swap files, staging leftovers) are not part of the model
        if not stat.S_ISREG(mode):
            raise RegistryError(f"{src}: {rel} is not a regular file (a device, FIFO or socket); push real files only")
        if rel == MANIFEST_FILE:
            raise RegistryError(f"{src}: {MANIFEST_FILE} is reserved for the registry; remove it before pushing")
        files.append(rel)
    missing = [r for r in refs if r not in files]
    if missing:
        raise RegistryError(f"{src}: {S.CONFIG_FILE} names {missing[0]}, which is not a file of the model; "
                            "re-export it")
    return files


def _safe_rel(rel: str) -> str:
    p = PurePosixPath(rel)
    if p.is_absolute() or ".." in p.parts or not p.parts or rel != p.as_posix():
        raise IntegrityError(f"manifest lists an unsafe path {rel!r}")
    return rel


def open_regular(root: Path, rel: str, *, what: str = "", size: int | None = None,
                 label: str | None = None) -> io.BufferedReader:
    """Open ``root/rel`` for reading: a regular file reached without following any link below ``root``.

    IntegrityError when it is missing, when ``rel`` or any directory on the
    way is a symlink (so a store or model tree can never hand out a file from
    elsewhere on the host), when it is not a regular file (device, FIFO), or
    when ``size`` is given and differs.
    """
    parts = PurePosixPath(_safe_rel(rel)).parts
    fd, st = _open_regular_fd(str(root), parts, what or str(root), label or rel)
    if size is not None and st.st_size != size:
        os.close(fd)
        raise IntegrityError(f"{what or root}: {label or rel} has {st.st_size} bytes, its manifest says {size} "
                             "(tampered or corrupt); refusing it")
    return os.fdopen(fd, "rb")


def read_regular(root: str, parts: tuple[str, ...], *, what: str) -> bytes:
    """The bytes of ``root/<parts>``, opened as :func:`open_regular` opens it (no link followed, a
    regular file only; IntegrityError otherwise). ``parts`` must be plain names (no ``/``, ``..``):
    the caller validated them (a record path made of checked model and alias names)."""
    fd, st = _open_regular_fd(root, parts, what, "/".join(parts))
    try:
        chunks, n = [], 0
        while chunk := os.read(fd, max(st.st_size - n, 0) + 1):  # +1: a file that grew is read whole
            chunks.append(chunk)
            n += len(chunk)
        return b"".join(chunks)
    finally:
        os.close(fd)


def _open_regular_fd(root: str, parts: tuple[str, ...], what: str, rel: str) -> tuple[int, os.stat_result]:
    """(fd, its fstat) of the regular file ``root/<parts>`` reached without following links."""
    nofollow = getattr(os, "O_NOFOLLOW", 0)
    try:
        if os.open in os.supports_dir_fd:
            dfd = os.open(root, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
            try:
                for part in parts[:-1]:
                    nxt = os.open(part, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | nofollow, dir_fd=dfd)
                    os.close(dfd)
                    dfd = nxt
                fd = os.open(parts[-1], os.O_RDONLY | nofollow | getattr(os, "O_NONBLOCK", 0), dir_fd=dfd)
            finally:
                os.close(dfd)
        else:  # pragma: no cover - no dir_fd (Windows): check each component, then open
            for i in range(1, len(parts) + 1):
                if os.path.islink(Path(root, *parts[:i])):
                    raise OSError(errno.ELOOP, "symlink")
            fd = os.open(Path(root, *parts), os.O_RDONLY | getattr(os, "O_BINARY", 0))
    except FileNotFoundError:
        raise IntegrityError(f"{what}: {rel} is missing") from None
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.ENOTDIR, errno.EMLINK):
            raise IntegrityError(f"{what}: {rel} is a symlink (or under one); refusing to follow it") from None
        raise
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise IntegrityError(f"{what}: {rel} is not a regular file; refusing it")
    if hasattr(os, "O_NONBLOCK"):
        os.set_blocking(fd, True)
    return fd, st


def write_file(dest: Path, fin: io.RawIOBase | io.BufferedIOBase, limit: int | None = None) -> tuple[str, int]:
    """Create ``dest`` (it must not exist; links are not followed) at :data:`FILE_MODE` from ``fin``.

    Returns (sha256, size). With ``limit``, stops with PushTooLarge once more
    than ``limit`` bytes have been written.
    """
    dest.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
    fd = os.open(dest, flags, FILE_MODE)
    h, size = hashlib.sha256(), 0
    with os.fdopen(fd, "wb") as fout:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, FILE_MODE)  # the umask does not decide what a pulled model's modes are
        while block := fin.read(_CHUNK):
            size += len(block)
            if limit is not None and size > limit:
                raise PushTooLarge(f"{dest.name}: more than {limit} bytes")
            h.update(block)
            fout.write(block)
    return h.hexdigest(), size


def check_manifest(manifest: Any, name: str, version: int) -> dict:
    """``manifest`` if it is a well-formed version record of name:version; IntegrityError otherwise."""
    what = f"{name}:{version}"
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        raise IntegrityError(f"{what}: its {MANIFEST_FILE} is corrupt (no files table); that version is broken")
    if manifest.get("name") != name or manifest.get("version") != int(version):
        raise IntegrityError(f"{what}: the store's manifest names {manifest.get('name')}:{manifest.get('version')}")
    for rel, meta in manifest["files"].items():
        _safe_rel(rel)
        if (not isinstance(meta, dict) or not isinstance(meta.get("sha256"), str)
                or not _SHA_RE.match(meta["sha256"]) or not isinstance(meta.get("size"), int)
                or isinstance(meta["size"], bool) or meta["size"] < 0):
            raise IntegrityError(f"{what}: its {MANIFEST_FILE} has a corrupt entry for {rel!r}; that version is broken")
    return manifest


def _parse_manifest(data: bytes, name: str, version: int) -> dict:
    try:
        manifest = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise IntegrityError(f"{name}:{version}: its {MANIFEST_FILE} is not valid JSON; that version is broken") from None
    return check_manifest(manifest, name, version)


def _alias_version(data: bytes, what: str) -> int:
    try:
        record = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        record = None
    version = record.get("version") if isinstance(record, dict) else None
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise IntegrityError(f"{what}: its alias record is corrupt; point it again with "
                             "`contactkit registry alias NAME VERSION ALIAS`")
    return version


def verify_tree(root: Path, manifest: dict) -> None:
    """Check every file of ``manifest`` in ``root`` (sha256 and size); IntegrityError naming the first bad one.

    Files are opened without following links and must be regular files.
    """
    what = f"{manifest['name']}:{manifest['version']}"
    for rel, meta in sorted(manifest["files"].items()):
        with open_regular(Path(root), rel, what=what) as f:
            if os.fstat(f.fileno()).st_size != meta["size"] or S.sha256_fileobj(f) != meta["sha256"]:
                raise IntegrityError(f"{what}: {rel} does not match its sha256 from push (tampered or corrupt); "
                                     "refusing it")


def check_export(root: Path, manifest: dict, cfg: dict | None = None) -> dict:
    """config.json of a pulled tree: valid, every path it names inside ``root`` and listed in the manifest.

    ``cfg``: the tree's config.json as :func:`~contactkit.serve.spec.read_config` returned it (not read again).
    """
    what = f"{manifest['name']}:{manifest['version']}"
    if cfg is None:
        try:
            cfg = S.read_config(root)
        except ContactkitError as exc:
            raise IntegrityError(f"{what}: {exc}") from None
    for rel in S.config_file_refs(cfg).values():
        if rel not in manifest["files"]:
            raise IntegrityError(f"{what}: {S.CONFIG_FILE} names {rel}, which its manifest does not list; refusing it")
    return cfg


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

    def open_file(self, name: str, version: int, rel: str, size: int | None = None) -> io.BufferedIOBase:
        """A stored file of name:version for reading (a regular file, never through a link)."""
        raise NotImplementedError

    def push(self, src: Path, name: str) -> dict:
        raise NotImplementedError

    def broken(self, name: str) -> dict[str, dict[str | int, str]]:
        """{"aliases": {alias: why}, "versions": {n: why}}: the records of ``name`` that cannot be read."""
        return {"aliases": {}, "versions": {}}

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

    def _alias_records(self, name: str) -> tuple[dict[str, int], dict[str, str]]:
        validate_name(name)
        self._check_root()
        good, bad = {}, {}
        for fname in self._listdir(self._p(name, "aliases")):
            if fname.endswith(".json") and NAME_RE.match(fname[:-5]):
                alias = fname[:-5]
                try:
                    good[alias] = _alias_version(self._read(self._p(name, "aliases", fname)), f"{name}@{alias}")
                except StoreUnavailable:
                    raise
                except RegistryError as exc:  # one corrupt record is that alias's problem only
                    bad[alias] = str(exc)
        return good, bad

    def aliases(self, name: str) -> dict[str, int]:
        """{alias: version} of the readable alias records (a corrupt one is listed by :meth:`broken`)."""
        return self._alias_records(name)[0]

    def broken(self, name: str) -> dict[str, dict[str | int, str]]:
        versions = {}
        for v in self.versions(name):
            try:
                self.manifest(name, v)
            except StoreUnavailable:
                raise
            except RegistryError as exc:
                versions[v] = str(exc)
        return {"aliases": self._alias_records(name)[1], "versions": versions}

    def has_version(self, name: str, version: int) -> bool:
        return self._exists(self._p(validate_name(name), "versions", int(version), MANIFEST_FILE))

    def resolve_alias(self, name: str, alias: str) -> int:
        path = self._p(validate_name(name), "aliases", f"{validate_name(alias, 'alias')}.json")
        if not self._exists(path):
            self._check_root()
            raise RegistryError(f"{name}@{alias}: no such alias; aliases of {name}: "
                                f"{sorted(self.aliases(name)) or 'none'}")
        return _alias_version(self._read(path), f"{name}@{alias}")

    def manifest(self, name: str, version: int) -> dict:
        validate_name(name)
        self._check_root()
        path = self._p(name, "versions", int(version), MANIFEST_FILE)
        if not self._exists(path):
            known = self.versions(name)
            raise RegistryError(f"{name}:{version} does not exist in {self.url}; versions: {known or 'none'}")
        return _parse_manifest(self._read(path), name, int(version))

    def open_file(self, name: str, version: int, rel: str, size: int | None = None) -> io.BufferedIOBase:
        src = self._p(validate_name(name), "versions", int(version), _safe_rel(rel))
        try:
            return self.fs.open(src, "rb")
        except FileNotFoundError:
            raise IntegrityError(f"{name}:{version}: {rel} is missing from the store") from None

    def download(self, name: str, version: int, rel: str, dest: Path) -> None:
        with self.open_file(name, version, rel) as fin:
            write_file(dest, fin)

    def _put(self, src: Path, dest: str) -> tuple[str, int]:
        """Copy a local file into the store, hashing the bytes as they are written."""
        h, size = hashlib.sha256(), 0
        self.fs.makedirs(str(PurePosixPath(dest).parent), exist_ok=True)
        with open_regular(src.parent, src.name, what="push") as fin, self.fs.open(dest, "wb") as fout:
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

    def _rel(self, path: str) -> str:
        return PurePosixPath(path).relative_to(PurePosixPath(self.root)).as_posix()

    def _read(self, path: str) -> bytes:
        # Records (manifests, aliases) are read without following links out of the store.
        try:
            with open_regular(Path(self.root), self._rel(path), what=f"registry {self.root}") as f:
                return f.read()
        except IntegrityError as exc:
            if "is missing" in str(exc):
                raise RegistryError(f"registry {self.url}: {path} not found") from None
            raise

    def open_file(self, name: str, version: int, rel: str, size: int | None = None) -> io.BufferedIOBase:
        path = f"{validate_name(name)}/versions/{int(version)}/{_safe_rel(rel)}"
        return open_regular(Path(self.root), path, what=f"{name}:{version}", size=size, label=rel)

    def resolve_alias(self, name: str, alias: str) -> int:
        # Every predict resolves its alias: one read of the record, without fsspec or pathlib on the
        # way (the names are checked, so the parts are plain); a missing record takes the general path,
        # which names the aliases there are and refuses a linked or odd record as before.
        parts = (validate_name(name), "aliases", f"{validate_name(alias, 'alias')}.json")
        try:
            data = read_regular(self.root, parts, what=f"registry {self.root}")
        except (IntegrityError, OSError):
            return super().resolve_alias(name, alias)
        return _alias_version(data, f"{name}@{alias}")

    def _put(self, src: Path, dest: str) -> tuple[str, int]:
        with open_regular(src.parent, src.name, what="push") as fin:
            return write_file(Path(dest), fin)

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

    def list_rows(self) -> list[dict]:
        """The service's list (with any ``broken`` records it reports)."""
        return self._request("GET", "/v1/registry/models").json()["models"]

    def names(self) -> list[str]:
        return [m["name"] for m in self.list_rows()]

    def resolve_alias(self, name: str, alias: str) -> int:
        aliases = self.aliases(name)
        if alias in aliases:
            return aliases[alias]
        for row in self.list_rows():
            why = (row.get("broken") or {}).get("aliases", {}).get(alias) if row.get("name") == name else None
            if why:
                raise IntegrityError(why)
        raise RegistryError(f"{name}@{alias}: no such alias; aliases of {name}: {sorted(aliases) or 'none'}")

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
                    resp.read()
                    try:
                        detail = resp.json().get("detail")
                    except ValueError:
                        detail = None
                    raise IntegrityError(detail if isinstance(detail, str) and rel in detail
                                         else f"{name}:{version}: {rel} is missing from the store")
                if resp.status_code >= 400:
                    resp.read()
                    self._raise_for(resp)
                write_file(dest, _Chunks(resp.iter_bytes(_CHUNK)))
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
            size = buf.tell()
            buf.seek(0)
            digest = S.sha256_fileobj(buf, _CHUNK)
            buf.seek(0)

            def body() -> Iterator[bytes]:  # streamed: a model of several GB never sits in memory
                while block := buf.read(_CHUNK):
                    yield block

            headers = {"Content-Type": "application/x-tar", "Content-Length": str(size),
                       "X-Content-SHA256": digest}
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


class _Chunks:
    """An iterator of byte blocks as a minimal ``read()`` file for :func:`write_file`."""

    def __init__(self, blocks: Iterator[bytes]):
        self._blocks = iter(blocks)

    def read(self, n: int = -1) -> bytes:
        for block in self._blocks:
            if block:
                return block
        return b""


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
        with open_regular(src, rel) as fin:
            write_file(dest / rel, fin)


def _tag() -> str:
    """host, pid and a random part: names a staging directory so a later run can tell whether its writer is gone."""
    return f"{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


_TAG_RE = r"(?P<host>[0-9a-f]{8})-(?P<pid>\d+)-[0-9a-f]{8}"


def _writer_gone(path: Path, host: str, pid: int) -> bool:
    if host != _HOST:  # another machine's (a shared mount): only by age
        try:
            return time.time() - path.lstat().st_mtime > STALE_AGE_S
        except FileNotFoundError:
            return False
    if pid == os.getpid():
        return False  # this process: maybe another thread's pull in flight
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False  # alive, someone else's
    return False


def _clean_stale(parent: Path, pattern: str, restore_to: Path | None = None) -> None:
    """Remove staging directories in ``parent`` matching ``pattern`` (a regex with the tag) whose writer is gone.

    With ``restore_to``: a stale ``old`` copy (a pull killed between its two
    renames, where no atomic exchange exists) is renamed back to
    ``restore_to`` when that is absent, so the destination holds the previous
    model again.
    """
    try:
        entries = list(parent.iterdir())
    except (FileNotFoundError, NotADirectoryError):
        return
    for entry in entries:
        m = re.fullmatch(pattern, entry.name)
        if m is None or entry.is_symlink() or not entry.is_dir() or not _writer_gone(entry, m["host"], int(m["pid"])):
            continue
        if (restore_to is not None and m.groupdict().get("kind") == "old" and not os.path.lexists(restore_to)
                and _read_pulled_manifest(entry) is not None):
            try:
                entry.rename(restore_to)
                log.warning("restored %s from an interrupted pull's previous copy", restore_to)
                continue
            except OSError:
                pass
        log.info("removing %s, left by an interrupted pull", entry)
        shutil.rmtree(entry, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2(RENAME_EXCHANGE)``); False where that is unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # an old libc
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP, getattr(errno, "ENOTSUP", errno.EOPNOTSUPP)):
        return False  # the kernel or this filesystem has no exchange: the caller falls back
    raise OSError(err, os.strerror(err), str(b))


def _read_pulled_manifest(path: Path) -> dict | None:
    """MANIFEST.json of a directory a pull wrote (it carries our marker), else None."""
    try:
        with open_regular(path, MANIFEST_FILE) as f:
            manifest = json.loads(f.read())
    except (IntegrityError, OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        return None
    marker = manifest.get(PULL_MARKER)
    return manifest if isinstance(marker, dict) and marker.get("format") == PULL_MARKER_FORMAT else None


def check_pull_dest(dest: Path) -> bool:
    """Whether ``dest`` holds a previous pull (False: absent or empty); RegistryError when it may not be replaced.

    A previous pull is a directory whose MANIFEST.json carries our marker
    (:data:`PULL_MARKER`) and which holds nothing but the files that manifest
    lists: anything else (a file someone added, a link) makes the pull refuse
    rather than delete it.
    """
    refuse = f"--to {dest}: exists and is not a pulled model; choose an empty directory"
    if dest.is_symlink():
        raise RegistryError(f"--to {dest}: is a symlink; pass the directory it points to")
    if not dest.exists():
        return False
    if not dest.is_dir():
        raise RegistryError(refuse)
    if not any(dest.iterdir()):
        return False
    manifest = _read_pulled_manifest(dest)
    if manifest is None:
        raise RegistryError(refuse)
    ours = {*manifest["files"], MANIFEST_FILE}
    for top, dirs, files in os.walk(dest):
        for entry in [*dirs, *files]:
            path = Path(top, entry)
            rel = path.relative_to(dest).as_posix()
            mode = path.lstat().st_mode
            if stat.S_ISDIR(mode):
                continue
            if rel not in ours or not stat.S_ISREG(mode):
                raise RegistryError(f"--to {dest}: holds {rel}, which no pull wrote; move it away or choose "
                                    "an empty directory")
    return True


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
        """[{name, versions, aliases}] for every model in the store.

        A model with unreadable records also has ``broken``: {"aliases": {alias:
        why}, "versions": {n: why}}; the rest of it (and every other model) is
        listed as usual.
        """
        if isinstance(self.store, HttpStore):
            return self.store.list_rows()
        rows = []
        for n in self.store.names():
            row = {"name": n, "versions": self.store.versions(n), "aliases": self.store.aliases(n)}
            broken = self.store.broken(n)
            if broken["aliases"] or broken["versions"]:
                row["broken"] = {"aliases": broken["aliases"], "versions": {str(v): why for v, why in
                                                                           broken["versions"].items()}}
            rows.append(row)
        return rows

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
            try:
                version = _alias_version(record.read_bytes(), f"cached resolution of {ref}")
            except IntegrityError:
                raise StoreUnavailable(f"registry {self.url} is unreachable and the cached resolution of {ref} "
                                       "is corrupt; pull it again once the registry is back") from None
            log.warning("registry %s unreachable: using the cached resolution %s -> %d", self.url, ref, version)
            return version
        if ref.alias not in aliases:
            self.store.resolve_alias(ref.name, ref.alias)  # names a corrupt record as such
            raise RegistryError(f"{ref}: no such alias; aliases of {ref.name}: {sorted(aliases) or 'none'}")
        write_json_atomic(record, {"version": aliases[ref.alias], "resolved_at": _now()},
                          indent=None, sort_keys=False, default=None)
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
        if path.is_symlink() or not (path / MANIFEST_FILE).is_file():
            return None
        try:
            with open_regular(path, MANIFEST_FILE) as f:
                manifest = _parse_manifest(f.read(), name, int(version))
            verify_tree(path, manifest)
            check_export(path, manifest)
        except (RegistryError, OSError) as exc:
            log.warning("cache entry %s is corrupt (%s): dropping it", path, exc)
            shutil.rmtree(path, ignore_errors=True)
            return None
        return path

    def _fetch(self, name: str, version: int) -> Path:
        """Download name:version into the cache through a verified staging directory."""
        manifest = check_manifest(self.store.manifest(name, version), name, int(version))
        final = self.cache / name / str(version)
        final.parent.mkdir(parents=True, exist_ok=True)
        _clean_stale(final.parent, r"\.partial-\d+-" + _TAG_RE)
        stage = final.parent / f".partial-{version}-{_tag()}"
        try:
            stage.mkdir()
            for rel in sorted(manifest["files"]):
                self.store.download(name, version, rel, stage / rel)
            verify_tree(stage, manifest)
            check_export(stage, manifest)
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
        absent, empty, or a previous pull (our marker file, and nothing but
        the files that pull wrote); it is then replaced by one atomic exchange
        (or, where the filesystem has none, two renames that a later pull
        repairs if interrupted), so it always holds the old or the new model.
        On any failure it is left exactly as it was. Staging directories left
        by interrupted pulls are removed once their process is gone.
        """
        ref = parse_ref(ref)
        dest = Path(to).absolute() if to is not None else None
        if dest is not None:
            _clean_stale(dest.parent, re.escape(f".{dest.name}.") + r"(?P<kind>partial|old)-" + _TAG_RE,
                         restore_to=dest)
            check_pull_dest(dest)
        version = self.resolve(ref)
        path = self.cached(ref.name, version) or self._fetch(ref.name, version)
        if dest is None:
            return path
        with open_regular(path, MANIFEST_FILE) as f:
            manifest = _parse_manifest(f.read(), ref.name, version)
        dest.parent.mkdir(parents=True, exist_ok=True)
        stage = dest.parent / f".{dest.name}.partial-{_tag()}"
        old = dest.parent / f".{dest.name}.old-{_tag()}"
        marker = {"format": PULL_MARKER_FORMAT, "registry": self.url, "pulled_at": _now()}
        try:
            stage.mkdir()
            _copy_tree(path, stage, iter(manifest["files"]))
            verify_tree(stage, manifest)
            write_file(stage / MANIFEST_FILE, io.BytesIO(json.dumps({**manifest, PULL_MARKER: marker}, indent=1,
                                                                    sort_keys=True).encode()))
            if check_pull_dest(dest):  # again, just before replacing it
                if _exchange(stage, dest):
                    stage, old = old, stage  # the previous copy is now at the staging name
                else:
                    dest.rename(old)
                    stage.rename(dest)
            else:
                stage.rename(dest)  # onto an absent or empty directory: one rename
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            if old.exists() and not os.path.lexists(dest):
                old.rename(dest)
            raise
        if old.exists():
            try:
                check_pull_dest(old)  # someone wrote into it while we copied: keep their files
                shutil.rmtree(old, ignore_errors=True)
            except RegistryError:
                log.warning("kept the previous copy at %s: files appeared in it during the pull", old)
        return dest


def broken_records(row: dict) -> list[tuple[str, str]]:
    """[(``@alias`` or ``:version``, why)] of a :meth:`Registry.list` row's ``broken`` records, aliases first."""
    broken = row.get("broken") or {}
    return [*((f"@{a}", w) for a, w in sorted(broken.get("aliases", {}).items())),
            *((f":{v}", w) for v, w in sorted(broken.get("versions", {}).items()))]


def read_manifest(model_dir: Path) -> dict | None:
    """MANIFEST.json of a pulled directory, or None for a directory that was never pushed."""
    path = Path(model_dir) / MANIFEST_FILE
    if not os.path.lexists(path):
        return None
    with open_regular(Path(model_dir), MANIFEST_FILE) as f:
        data = f.read()
    try:
        manifest = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        manifest = None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        raise IntegrityError(f"{path}: not a readable registry manifest; pull the model again")
    return check_manifest(manifest, manifest.get("name"), manifest.get("version"))


def extract_push_tar(data: io.BufferedIOBase, dest: Path, max_bytes: int | None = None,
                     max_members: int = MAX_PUSH_MEMBERS) -> None:
    """Unpack an uploaded push tar into ``dest``, bounded by what it writes.

    Only plain regular files and directories with safe relative names are
    accepted: sparse members (a few KB that expand to GBs), hard or symbolic
    links, devices, FIFOs and duplicate names are refused (RegistryError)
    before anything is written. ``max_bytes`` bounds the sum of the files'
    extracted sizes (PushTooLarge), both as declared and as written; files
    are created at :data:`FILE_MODE`.
    """
    dest = Path(dest)
    with tarfile.open(fileobj=data, mode="r:") as tar:
        members, seen, total = [], set(), 0
        for member in tar:
            if len(members) >= max_members:
                raise RegistryError(f"push: more than {max_members} entries; a model is a few files")
            if member.issparse():
                raise RegistryError(f"push: {member.name} is a sparse file; push plain files")
            if not (member.isdir() or member.type in (tarfile.REGTYPE, tarfile.AREGTYPE)):
                raise RegistryError(f"push: {member.name} is not a regular file (a link, device or FIFO); "
                                    "push plain files")
            try:
                rel = _safe_rel(member.name)
            except IntegrityError:
                raise RegistryError(f"push: {member.name!r} is not a safe relative path") from None
            if rel in seen:
                raise RegistryError(f"push: {rel} appears twice in the tar")
            seen.add(rel)
            if member.isfile():
                total += member.size
                if max_bytes is not None and total > max_bytes:
                    raise PushTooLarge(f"push: the model's files add up to more than the limit of {max_bytes} "
                                       "bytes")
            members.append(member)
        files = {m.name for m in members if m.isfile()}
        for member in members:
            if any(p.as_posix() in files for p in PurePosixPath(member.name).parents):
                raise RegistryError(f"push: {member.name} is under a file of the same tar")
            if member.isdir():
                (dest / member.name).mkdir(parents=True, exist_ok=True)
                continue
            fin = tar.extractfile(member)
            _, size = write_file(dest / member.name, fin, limit=member.size)
            if size != member.size:
                raise RegistryError(f"push: {member.name} is truncated in the tar")
