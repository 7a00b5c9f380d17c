"""Registry on a local path and on an fsspec store: versions, aliases, verified pulls, the cache."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import torch
from serve_fixtures import observation, small_model

from contactkit.errors import SchemaError
from contactkit.serve.registry import (IntegrityError, Registry, RegistryError, StoreUnavailable, parse_ref,
                                       validate_name)
from contactkit.serve.runtime import load


def tree(path: Path) -> dict[str, bytes]:
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture
def reg(tmp_path):
    return Registry(tmp_path / "store", cache_dir=tmp_path / "cache")


def test_push_alias_show_pull(reg, exported, exported_v2, tmp_path):
    assert reg.push(exported, "spatula")["version"] == 1
    m2 = reg.push(exported_v2, "spatula")
    assert m2["version"] == 2 and m2["family"] == "contact_dynamics"
    assert set(m2["files"]) == {"card.md", "config.json", "model.safetensors", "stats.json"}
    reg.alias("spatula", 1, "production")
    reg.alias("spatula", 2, "staging")
    assert reg.list() == [{"name": "spatula", "versions": [1, 2], "aliases": {"production": 1, "staging": 2}}]
    assert reg.show("spatula@production")["version"] == 1
    assert reg.show("spatula@production")["aliases"] == ["production"]
    assert reg.show("spatula")["versions"] == [1, 2]

    dest = reg.pull("spatula@production", to=tmp_path / "robot")
    pulled = tree(dest)
    assert pulled.pop("MANIFEST.json") and pulled == tree(exported)
    reg.alias("spatula", 2, "production")  # aliases move
    assert reg.resolve("spatula@production") == 2 and reg.resolve("spatula") == 2
    reg.pull("spatula@production", to=dest)  # a previous pull is replaced
    assert tree(dest)["model.safetensors"] == (exported_v2 / "model.safetensors").read_bytes()
    # Loading a reference gives the model, equal to the original.
    pred = load("spatula:1", registry=reg.url, cache_dir=tmp_path / "cache")
    points, wrench, actions, X = observation()
    with torch.no_grad():
        ref = small_model().rollout(points, wrench, actions, X)["line_W"]
    assert (pred.name, pred.version) == ("spatula", 1)
    assert torch.equal(pred.rollout(points, wrench, actions, X)["line_W"], ref)


@pytest.mark.parametrize("bad", ["Spatula", "-x", "a b", "", "a/b", "x" * 65, "ü"])
def test_bad_names_are_refused(reg, exported, bad):
    with pytest.raises(RegistryError, match="invalid"):
        reg.push(exported, bad)
    with pytest.raises(RegistryError, match="invalid"):
        parse_ref(f"ok@{bad}" if bad else "ok@")
    assert not (Path(reg.url)).exists() or not any(Path(reg.url).iterdir())


def test_refs_and_refusals(reg, exported, tmp_path):
    assert parse_ref("a-1:3").version == 3 and parse_ref("a_b@prod").alias == "prod"
    assert validate_name("a0_-z") == "a0_-z"
    with pytest.raises(RegistryError, match="positive integer"):
        parse_ref("a:0")
    with pytest.raises(SchemaError, match="not an exported contactkit model"):
        reg.push(tmp_path, "empty")
    reg.push(exported, "m")
    with pytest.raises(RegistryError, match="no such version"):
        reg.alias("m", 7, "production")
    with pytest.raises(RegistryError, match="no such alias"):
        reg.pull("m@production")
    (tmp_path / "occupied").mkdir()
    (tmp_path / "occupied" / "notes.txt").write_text("mine")
    with pytest.raises(RegistryError, match="not a pulled model"):
        reg.pull("m:1", to=tmp_path / "occupied")
    assert tree(tmp_path / "occupied") == {"notes.txt": b"mine"}


@pytest.mark.parametrize("damage", ["tamper", "delete"])
def test_damaged_store_fails_the_pull_and_leaves_destination_untouched(reg, exported, exported_v2, tmp_path,
                                                                      damage):
    reg.push(exported_v2, "m")
    reg.push(exported, "m")
    dest = reg.pull("m:1", to=tmp_path / "robot")
    before = tree(dest)
    target = Path(reg.url) / "m" / "versions" / "2" / "onnx" / "dynamics.onnx"
    if damage == "tamper":
        data = bytearray(target.read_bytes())
        data[len(data) // 2] ^= 0xFF
        target.write_bytes(bytes(data))
    else:
        target.unlink()
    with pytest.raises(IntegrityError, match="onnx/dynamics.onnx"):
        reg.pull("m:2", to=dest)
    assert tree(dest) == before
    with pytest.raises(IntegrityError):
        reg.pull("m:2", to=tmp_path / "fresh")
    assert not (tmp_path / "fresh").exists()
    assert reg.cached("m", 2) is None  # nothing half-written in the cache either
    assert [p.name for p in (tmp_path / "cache").rglob(".partial*")] == []


def test_cached_versions_load_with_the_store_gone(reg, exported, tmp_path):
    reg.push(exported, "m")
    reg.alias("m", 1, "production")
    reg.pull("m@production")
    shutil.move(reg.url, tmp_path / "unplugged")  # the NFS mount / network is gone
    offline = Registry(reg.url, cache_dir=tmp_path / "cache")
    with pytest.raises(StoreUnavailable):
        offline.list()
    assert offline.resolve("m@production") == 1  # the last resolution, remembered
    pred = load("m@production", registry=reg.url, cache_dir=tmp_path / "cache")
    assert pred.version == 1
    # A corrupted cache entry is dropped, not trusted.
    cached = offline.cached("m", 1)
    (cached / "stats.json").write_text("{}")
    assert offline.cached("m", 1) is None
    with pytest.raises(StoreUnavailable):
        offline.pull("m:1")


# Each pusher is its own process (a light one: the registry imports no torch) and waits for a
# shared start signal, so the eight pushes really overlap.
PUSHER = """
import sys, time
from pathlib import Path
from contactkit.serve.registry import Registry
store, src, cache, go = sys.argv[1:5]
while not Path(go).exists():
    time.sleep(0.005)
print(Registry(store, cache_dir=cache).push(Path(src), "race")["version"])
"""


def test_concurrent_pushes_get_distinct_versions(tmp_path, exported):
    store, go = tmp_path / "store", tmp_path / "go"
    store.mkdir()
    procs = [subprocess.Popen([sys.executable, "-c", PUSHER, str(store), str(exported), str(tmp_path / "c"),
                               str(go)], stdout=subprocess.PIPE, text=True) for _ in range(8)]
    time.sleep(1.0)
    go.touch()
    versions = [int(p.communicate(timeout=60)[0]) for p in procs]
    assert sorted(versions) == list(range(1, 9))
    reg = Registry(store, cache_dir=tmp_path / "c")
    assert reg.list()[0]["versions"] == list(range(1, 9))
    for v in range(1, 9):
        assert json.loads((store / "race" / "versions" / str(v) / "MANIFEST.json").read_text())["version"] == v
        reg.pull(f"race:{v}")  # every one complete and verifiable


def test_fsspec_memory_store_round_trip(exported, tmp_path):
    url = f"memory://contactkit-test-{uuid.uuid4().hex[:8]}/registry"
    reg = Registry(url, cache_dir=tmp_path / "cache")
    assert reg.push(exported, "m")["version"] == 1 and reg.push(exported, "m")["version"] == 2
    reg.alias("m", 2, "staging")
    dest = reg.pull("m@staging", to=tmp_path / "out")
    assert json.loads((dest / "MANIFEST.json").read_text())["version"] == 2
    assert tree(dest)["model.safetensors"] == (exported / "model.safetensors").read_bytes()
    reg.store.fs.pipe_file(f"{reg.store.root}/m/versions/1/config.json", b"{}")
    with pytest.raises(IntegrityError, match="config.json"):
        reg.pull("m:1")
