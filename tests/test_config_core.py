"""contactkit.config: typed configs from mappings, file digests, atomic JSON writes."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys

import pytest

from contactkit.config import check_keys, from_mapping, mapping_kwargs, sha256_file, sha256_fileobj, write_json_atomic
from contactkit.errors import ContactkitError, SchemaError


@dataclasses.dataclass(frozen=True)
class Demo:
    size: tuple[int, int] = (2, 3)
    name: str = "demo"
    widths: tuple[float, ...] = ()
    seed: int = 0


def test_none_and_empty_give_the_defaults():
    assert from_mapping(Demo, None, what="demo config") == Demo()
    assert from_mapping(Demo, {}, what="demo config") == Demo()


def test_values_are_taken():
    out = from_mapping(Demo, {"name": "x", "seed": 4}, what="demo config")
    assert out == Demo(name="x", seed=4)


def test_unknown_keys_are_one_line_naming_config_unknown_and_known():
    with pytest.raises(ContactkitError) as info:
        from_mapping(Demo, {"seeed": 1, "nme": "x", "seed": 2}, what="demo config")
    msg = str(info.value)
    assert msg == "demo config: unknown keys ['nme', 'seeed'] (known: ['name', 'seed', 'size', 'widths'])"
    assert "\n" not in msg


def test_custom_error_type():
    with pytest.raises(SchemaError, match=r"^Demo: unknown keys \['x'\]"):
        from_mapping(Demo, {"x": 1}, what="Demo", error=SchemaError)
    with pytest.raises(KeyError):
        check_keys({"x": 1}, ["y"], what="plain", error=KeyError)


def test_ignore_unknown_drops_them():
    assert from_mapping(Demo, {"seed": 1, "other": 2}, what="demo", ignore_unknown=True) == Demo(seed=1)


def test_tuples_turn_lists_into_tuples():
    out = from_mapping(Demo, {"size": [4, 5], "widths": [1.0, 2.0]}, what="demo", tuples=True)
    assert out.size == (4, 5) and out.widths == (1.0, 2.0)
    assert hash(out) == hash(Demo(size=(4, 5), widths=(1.0, 2.0)))
    # without tuples=True the list is passed as it is
    assert from_mapping(Demo, {"size": [4, 5]}, what="demo").size == [4, 5]


def test_convert_applies_to_present_keys_only():
    kw = mapping_kwargs(Demo, {"widths": [1, 2]}, what="demo",
                        convert={"widths": lambda v: tuple(float(x) for x in v), "size": lambda v: 1 / 0})
    assert kw == {"widths": (1.0, 2.0)}
    assert isinstance(kw["widths"][0], float)


def test_omegaconf_mapping():
    omegaconf = pytest.importorskip("omegaconf")
    cfg = omegaconf.OmegaConf.create({"name": "y", "seed": 3})
    assert from_mapping(Demo, cfg, what="demo") == Demo(name="y", seed=3)


def test_config_is_import_light():
    code = ("import sys, contactkit.config; "
            "bad = sorted(m for m in ('numpy', 'yaml', 'omegaconf', 'torch') if m in sys.modules); "
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


# --------------------------------------------------------------------------- files


def test_sha256_file_and_fileobj(tmp_path):
    data = bytes(range(256)) * 9000  # > one chunk
    p = tmp_path / "blob.bin"
    p.write_bytes(data)
    want = hashlib.sha256(data).hexdigest()
    assert sha256_file(p) == want
    assert sha256_file(str(p), chunk=7) == want
    with open(p, "rb") as f:
        f.read(10)
        assert sha256_fileobj(f) == hashlib.sha256(data[10:]).hexdigest()


def test_sha256_aliases_are_the_one_function():
    from contactkit.pipeline import runner
    from contactkit.serve import spec

    assert runner.sha256_file is sha256_file
    assert spec.sha256_file is sha256_file and spec.sha256_fileobj is sha256_fileobj


def test_write_json_atomic_writes_and_replaces(tmp_path):
    p = tmp_path / "sub" / "state.json"
    write_json_atomic(p, {"b": 1, "a": [1, 2]})
    assert json.loads(p.read_text()) == {"a": [1, 2], "b": 1}
    assert p.read_text() == json.dumps({"a": [1, 2], "b": 1}, indent=1, sort_keys=True)
    write_json_atomic(p, {"c": 3}, indent=None, sort_keys=False, default=None)
    assert p.read_text() == '{"c": 3}'
    assert sorted(x.name for x in p.parent.iterdir()) == ["state.json"]


def test_write_json_atomic_keeps_the_old_file_when_the_write_fails(tmp_path):
    p = tmp_path / "state.json"
    write_json_atomic(p, {"ok": True})
    before = p.read_bytes()
    with pytest.raises(TypeError):
        write_json_atomic(p, {"bad": object()}, default=None)  # json cannot encode it
    circular: list = []
    circular.append(circular)
    with pytest.raises(ValueError):
        write_json_atomic(p, circular)  # circular reference
    assert p.read_bytes() == before
    assert [x.name for x in tmp_path.iterdir()] == ["state.json"]  # no temporary left behind


def test_write_json_atomic_failure_during_the_write_leaves_no_temporary(tmp_path, monkeypatch):
    import os as _os

    p = tmp_path / "state.json"
    write_json_atomic(p, {"ok": 1})

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(_os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        write_json_atomic(p, {"ok": 2})
    monkeypatch.undo()
    assert json.loads(p.read_text()) == {"ok": 1}
    assert [x.name for x in tmp_path.iterdir()] == ["state.json"]
