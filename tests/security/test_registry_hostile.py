"""Hostile input at the registry / export boundary: every attack is refused or confined, nothing is lost.

Real parts only: a LocalStore on tmp_path, the service on 127.0.0.1 (BackgroundServer), a real
exported model, the CLI through ``contactkit.cli.main``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import stat
import subprocess
import sys
import tarfile
from pathlib import Path

import httpx
import pytest

from contactkit.cli import main as cli
from contactkit.errors import SchemaError
from contactkit.serve import registry as R
from contactkit.serve.export import export_model
from contactkit.serve.registry import IntegrityError, Registry
from contactkit.serve.runtime import load_dir
from contactkit.serve.service import BackgroundServer, create_app
from tests.serve.serve_fixtures import make_checkpoint, observation


def tree(path: Path) -> dict[str, bytes]:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile-export")
    return export_model(make_checkpoint(root / "checkpoint.pt"), root / "model")


@pytest.fixture
def store(tmp_path):
    return tmp_path / "store"


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    rc = cli(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def rewrite_stored(store: Path, name: str, version: int, rel: str, data: bytes) -> None:
    """What a writer with access to the store can do: change a file and fix its manifest entry."""
    vdir = store / name / "versions" / str(version)
    (vdir / rel).write_bytes(data)
    manifest = json.loads((vdir / "MANIFEST.json").read_text())
    manifest["files"][rel] = {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
    (vdir / "MANIFEST.json").write_text(json.dumps(manifest))


def escaping_config(model: Path, outside: Path) -> bytes:
    cfg = json.loads((model / "config.json").read_text())
    cfg["modules"]["encoder"]["onnx"] = os.path.relpath(outside, model)
    assert cfg["modules"]["encoder"]["onnx"].startswith("../")
    return json.dumps(cfg).encode()


def predict_body() -> dict:
    points, wrench, actions, X = observation(B=1, P=40)
    return {"inputs": {"points": points.tolist(), "wrench_hist": wrench.tolist(), "actions": actions.tolist(),
                       "X_WE0": X.tolist()}}


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


# --------------------------------------------------------------------------- 6: exports are closed trees


def test_config_path_outside_the_model_is_refused_at_push_pull_load_and_by_the_service(
        exported, store, tmp_path, capsys):
    outside = tmp_path / "elsewhere" / "encoder.onnx"
    outside.parent.mkdir()
    shutil.copy(exported / "onnx" / "encoder.onnx", outside)  # a working graph: opening it would "succeed"

    hostile = tmp_path / "hostile"
    shutil.copytree(exported, hostile)
    (hostile / "config.json").write_bytes(escaping_config(hostile, outside))
    with pytest.raises(SchemaError, match="outside the model directory"):
        load_dir(hostile, backend="onnx")
    rc, _, err = run_cli(capsys, "registry", "push", str(hostile), "m", "--registry", str(store))
    assert rc == 2 and "modules.encoder.onnx" in err and len(err.strip().splitlines()) == 1
    assert not (store / "m").exists()

    # A link inside the tree that leads out is the same escape.
    linked = tmp_path / "linked"
    shutil.copytree(exported, linked)
    (linked / "onnx" / "encoder.onnx").unlink()
    (linked / "onnx" / "encoder.onnx").symlink_to(outside)
    with pytest.raises(SchemaError, match="outside the model directory"):
        load_dir(linked, backend="onnx")

    # A store writer rewrites config.json and its manifest entry: pull and the service refuse it.
    assert run_cli(capsys, "registry", "push", str(exported), "m", "--registry", str(store))[0] == 0
    vdir = store / "m" / "versions" / "1"
    rewrite_stored(store, "m", 1, "config.json", escaping_config(vdir, outside))
    dest = tmp_path / "robot"
    rc, _, err = run_cli(capsys, "registry", "pull", "m:1", "--to", str(dest), "--registry", str(store),
                         "--cache", str(tmp_path / "cache"))
    assert rc == 2 and "outside the model directory" in err
    assert not dest.exists()
    assert list((tmp_path / "cache").rglob("config.json")) == []
    app = create_app(store, cache_dir=tmp_path / "service-cache")
    with BackgroundServer(app) as url:
        resp = httpx.post(f"{url}/v1/models/m:1/predict", json=predict_body(), timeout=30)
        assert resp.status_code == 500 and "outside the model directory" in resp.json()["detail"]
        with pytest.raises(IntegrityError, match="outside the model directory"):
            Registry(url, cache_dir=tmp_path / "http-cache").pull("m:1")


def test_config_naming_a_file_the_manifest_does_not_list_is_refused(exported, store, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(exported, src)
    (src / "onnx" / "encoder.onnx").unlink()
    with pytest.raises(R.RegistryError, match="onnx/encoder.onnx, which is not a file of the model"):
        Registry(store, cache_dir=tmp_path / "c").push(src, "m")
    assert not (store / "m").exists()


# --------------------------------------------------------------------------- 9: pull never destroys


def test_pull_to_refuses_a_directory_that_merely_holds_a_manifest(exported, store, tmp_path, capsys):
    reg = Registry(store, cache_dir=tmp_path / "cache")
    reg.push(exported, "m")
    victim = tmp_path / "home"
    victim.mkdir()
    (victim / "MANIFEST.json").write_text(json.dumps({"files": {}, "name": "m", "version": 1}))
    (victim / "thesis.tex").write_text("years of work")
    before = tree(victim)
    rc, _, err = run_cli(capsys, "registry", "pull", "m:1", "--to", str(victim), "--registry", str(store),
                         "--cache", str(tmp_path / "cache"))
    assert rc == 2 and "not a pulled model" in err and tree(victim) == before

    # A real previous pull with a file added by someone: refused too, the file kept.
    dest = reg.pull("m:1", to=tmp_path / "robot")
    (dest / "notes.txt").write_text("mine")
    with pytest.raises(R.RegistryError, match="notes.txt, which no pull wrote"):
        reg.pull("m:1", to=dest)
    assert (dest / "notes.txt").read_text() == "mine"
    # Without it, a previous pull is replaced, and nothing is left beside it.
    (dest / "notes.txt").unlink()
    assert reg.pull("m:1", to=dest) == dest.absolute()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "home", "robot", "store"]


def test_switch_is_one_atomic_exchange(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "new").write_text("new")
    (b / "old").write_text("old")
    if R._exchange(a, b):
        assert [p.name for p in b.iterdir()] == ["new"] and [p.name for p in a.iterdir()] == ["old"]
    else:  # no exchange on this filesystem: nothing moved, pull uses its two-rename fallback
        assert [p.name for p in b.iterdir()] == ["old"] and [p.name for p in a.iterdir()] == ["new"]


def test_an_interrupted_pull_is_repaired_and_stale_partials_are_cleaned(exported, store, tmp_path):
    reg = Registry(store, cache_dir=tmp_path / "cache")
    reg.push(exported, "m")
    reg.push(exported, "m")
    dest = reg.pull("m:1", to=tmp_path / "robot")
    v1 = tree(dest)
    gone, alive = dead_pid(), os.getpid()
    # A pull killed between its two renames (the fallback path) left the previous copy aside.
    dest.rename(tmp_path / f".robot.old-{R._HOST}-{gone}-0000aaaa")
    (tmp_path / f".robot.partial-{R._HOST}-{gone}-0000bbbb" / "onnx").mkdir(parents=True)
    (tmp_path / f".robot.partial-{R._HOST}-{alive}-0000cccc").mkdir()  # a live writer's: kept
    cache_stale = tmp_path / "cache" / reg.cache.name / "m" / f".partial-2-{R._HOST}-{gone}-0000dddd"
    cache_stale.mkdir(parents=True)
    # The next pull fails (version 2 was tampered with) but first puts the previous model back.
    target = store / "m" / "versions" / "2" / "model.safetensors"
    target.write_bytes(target.read_bytes()[:-1] + b"\x00")
    with pytest.raises(IntegrityError, match="model.safetensors"):
        reg.pull("m:2", to=dest)
    assert tree(dest) == v1
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == [
        f".robot.partial-{R._HOST}-{alive}-0000cccc"]
    assert not cache_stale.exists()


def test_a_symlinked_destination_is_refused(exported, store, tmp_path):
    reg = Registry(store, cache_dir=tmp_path / "cache")
    reg.push(exported, "m")
    real = reg.pull("m:1", to=tmp_path / "real")
    (tmp_path / "link").symlink_to(real)
    with pytest.raises(R.RegistryError, match="symlink"):
        reg.pull("m:1", to=tmp_path / "link")
    assert (tmp_path / "link").is_symlink() and (real / "config.json").is_file()


# --------------------------------------------------------------------------- 6: regular files only


@pytest.mark.parametrize("how", ["file", "directory", "host"])
def test_a_store_file_replaced_by_a_symlink_is_neither_served_nor_copied(exported, store, tmp_path, capsys,
                                                                         how):
    Registry(store, cache_dir=tmp_path / "c").push(exported, "m")
    vdir = store / "m" / "versions" / "1"
    outside = tmp_path / "outside"
    outside.mkdir()
    if how == "file":  # identical bytes: sha256 and size match, only the link is wrong
        shutil.copy(vdir / "stats.json", outside / "stats.json")
        (vdir / "stats.json").unlink()
        (vdir / "stats.json").symlink_to(outside / "stats.json")
        rel = "stats.json"
    elif how == "directory":
        shutil.copytree(vdir / "onnx", outside / "onnx")
        shutil.rmtree(vdir / "onnx")
        (vdir / "onnx").symlink_to(outside / "onnx")
        rel = "onnx/encoder.onnx"
    else:
        (vdir / "stats.json").unlink()
        (vdir / "stats.json").symlink_to("/etc/passwd")
        rel = "stats.json"
    rc, _, err = run_cli(capsys, "registry", "pull", "m:1", "--to", str(tmp_path / "robot"), "--registry",
                         str(store), "--cache", str(tmp_path / "cache"))
    assert rc == 2 and "symlink" in err and not (tmp_path / "robot").exists()
    with BackgroundServer(create_app(store, cache_dir=tmp_path / "svc")) as url:
        resp = httpx.get(f"{url}/v1/registry/models/m/versions/1/files/{rel}")
        assert resp.status_code == 404 and "symlink" in resp.json()["detail"] and "root:" not in resp.text
        with pytest.raises(IntegrityError, match="symlink"):
            Registry(url, cache_dir=tmp_path / "http-cache").pull("m:1", to=tmp_path / "robot2")
    assert not (tmp_path / "robot2").exists()


def test_pulled_files_have_fixed_modes(exported, store, tmp_path):
    reg = Registry(store, cache_dir=tmp_path / "cache")
    reg.push(exported, "m")
    stored = store / "m" / "versions" / "1" / "card.md"
    assert stat.S_IMODE(stored.stat().st_mode) == 0o644
    stored.chmod(0o4777)  # same bytes, hostile mode
    dest = reg.pull("m:1", to=tmp_path / "robot")
    modes = {p.relative_to(dest).as_posix(): stat.S_IMODE(p.stat().st_mode) for p in dest.rglob("*") if p.is_file()}
    assert modes and set(modes.values()) == {0o644}


def test_a_fifo_in_the_store_is_refused_without_blocking(exported, store, tmp_path):
    Registry(store, cache_dir=tmp_path / "c").push(exported, "m")
    vdir = store / "m" / "versions" / "1"
    (vdir / "card.md").unlink()
    os.mkfifo(vdir / "card.md")
    with pytest.raises(IntegrityError, match="not a regular file"):
        Registry(store, cache_dir=tmp_path / "cache").pull("m:1")


# --------------------------------------------------------------------------- 7: pushing is bounded


def sparse_tar(name: str, real_size: int, chunk: bytes) -> bytes:
    """An old-GNU sparse member: two data chunks, one at 0 and one at the end of ``real_size`` bytes."""
    info = tarfile.TarInfo(name)
    info.type, info.size, info.mode = tarfile.GNUTYPE_SPARSE, 2 * len(chunk), 0o644
    header = bytearray(info.tobuf(format=tarfile.GNU_FORMAT))
    for i, (offset, numbytes) in enumerate([(0, len(chunk)), (real_size - len(chunk), len(chunk))]):
        header[386 + 24 * i: 398 + 24 * i] = b"%011o\0" % offset
        header[398 + 24 * i: 410 + 24 * i] = b"%011o\0" % numbytes
    header[483:495] = b"%011o\0" % real_size
    header[148:156] = b" " * 8
    header[148:156] = b"%06o\0 " % sum(header[:512])
    data = chunk * 2
    return bytes(header[:512]) + data + b"\0" * (-len(data) % 512) + b"\0" * 1024


@pytest.fixture
def service(tmp_path):
    store = tmp_path / "store"
    with BackgroundServer(create_app(store, cache_dir=tmp_path / "svc", max_push=1 << 20)) as url:
        yield url, store


def test_a_sparse_tar_is_refused_before_anything_is_written(service):
    url, store = service
    body = sparse_tar("model.safetensors", 3 << 30, b"\x01" * (16 << 10))
    member = tarfile.open(fileobj=io.BytesIO(body)).getmembers()[0]
    assert member.issparse() and member.size == 3 << 30 and len(body) < 40 << 10  # the fixture is the attack
    resp = httpx.post(f"{url}/v1/registry/models/sp/versions", content=body, timeout=30)
    assert resp.status_code == 422 and "sparse" in resp.json()["detail"]
    assert not (store / "sp").exists()


def test_the_push_limit_counts_extracted_bytes(service):
    url, store = service
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        info = tarfile.TarInfo("model.safetensors")
        info.size = 8 << 20  # declares 8 MiB behind a body of a few KB: over this service's 1 MiB limit
        tar.addfile(info, io.BytesIO(b"\0" * info.size))
    body = buf.getvalue()[:4096]
    resp = httpx.post(f"{url}/v1/registry/models/big/versions", content=body, timeout=30)
    assert resp.status_code == 413 and "limit" in resp.json()["detail"]
    assert not (store / "big").exists()


def _tar_with(kind: str) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as tar:
        data = b"{}"
        info = tarfile.TarInfo("config.json")
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
        info = tarfile.TarInfo("../escape" if kind == "escape" else ("config.json" if kind == "dup" else "x"))
        if kind == "symlink":
            info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
        elif kind == "hardlink":
            info.type, info.linkname = tarfile.LNKTYPE, "config.json"
        elif kind == "fifo":
            info.type = tarfile.FIFOTYPE
        elif kind == "chardev":
            info.type, info.devmajor, info.devminor = tarfile.CHRTYPE, 1, 3
        tar.addfile(info, io.BytesIO(b"") if info.isreg() else None)
    return buf.getvalue()


@pytest.mark.parametrize("kind", ["symlink", "hardlink", "fifo", "chardev", "dup", "escape"])
def test_links_devices_fifos_duplicates_and_escapes_are_refused(service, kind):
    url, store = service
    resp = httpx.post(f"{url}/v1/registry/models/evil/versions", content=_tar_with(kind), timeout=30)
    assert resp.status_code == 422, resp.text
    assert len(resp.json()["detail"].splitlines()) == 1
    assert not (store / "evil").exists()


# --------------------------------------------------------------------------- 12: corrupt records are isolated


def test_a_corrupt_alias_or_version_record_affects_only_itself(exported, store, tmp_path, capsys):
    reg = Registry(store, cache_dir=tmp_path / "cache")
    for _ in range(3):
        reg.push(exported, "m")
    reg.alias("m", 1, "production")
    reg.alias("m", 2, "staging")
    (store / "m" / "aliases" / "staging.json").write_text("{not json")
    (store / "m" / "versions" / "3" / "MANIFEST.json").write_text('{"files": 7}')
    args = ["--registry", str(store), "--cache", str(tmp_path / "cache")]

    rc, out, _ = run_cli(capsys, "registry", "list", "--json", *args)
    (row,) = json.loads(out)
    assert rc == 0 and row["aliases"] == {"production": 1} and row["versions"] == [1, 2, 3]
    assert set(row["broken"]["aliases"]) == {"staging"} and set(row["broken"]["versions"]) == {"3"}
    rc, out, _ = run_cli(capsys, "registry", "list", *args)
    assert rc == 0 and "broken" in out and "staging" in out
    assert run_cli(capsys, "registry", "pull", "m@production", *args)[0] == 0
    rc, _, err = run_cli(capsys, "registry", "pull", "m@staging", *args)
    assert rc == 2 and "corrupt" in err and len(err.strip().splitlines()) == 1
    rc, _, err = run_cli(capsys, "registry", "pull", "m:3", *args)
    assert rc == 2 and "corrupt" in err and len(err.strip().splitlines()) == 1
    with BackgroundServer(create_app(store, cache_dir=tmp_path / "svc")) as url:
        client = Registry(url, cache_dir=tmp_path / "http-cache")
        assert client.list()[0]["broken"]["aliases"].keys() == {"staging"}
        assert client.pull("m@production", to=tmp_path / "robot").is_dir()
        resp = httpx.post(f"{url}/v1/models/m@staging/predict", json=predict_body(), timeout=30)
        assert 400 <= resp.status_code < 600 and "corrupt" in resp.json()["detail"]
        assert httpx.post(f"{url}/v1/models/m@production/predict", json=predict_body(),
                          timeout=30).status_code == 200
