"""The shard writer: staging, byte-identical packing, tar headers, manifest."""

from __future__ import annotations

import hashlib
import json
import tarfile

import numpy as np
import pytest
from toy_kind import TOY, toy_samples

from contactkit.datasets.kinds import DatasetKind, Field
from contactkit.datasets.shards import (
    decode_member,
    manifest_hash,
    pack_shards,
    read_manifest,
    stage_episode_samples,
)
from contactkit.datasets.splits import assign_split
from contactkit.errors import ContactkitError, EpisodeError, SchemaError


def sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def all_files(root):
    return {p.relative_to(root).as_posix(): sha256(p) for p in sorted(root.rglob("*")) if p.is_file()}


def test_two_packs_are_byte_identical(make_dataset):
    a = make_dataset("a", max_samples_per_shard=10)
    # Staged in another order, in another directory: the same bytes.
    b = make_dataset("b", order=list(reversed(range(12))), max_samples_per_shard=10)
    files_a, files_b = all_files(a), all_files(b)
    assert any(name.endswith(".tar") for name in files_a)
    assert files_a == files_b
    assert manifest_hash(a) == manifest_hash(b) == sha256(a / "manifest.json")
    # A different input changes the hash.
    c = make_dataset("c", steps=6, max_samples_per_shard=10)
    assert manifest_hash(c) != manifest_hash(a)


def test_tar_headers_are_fixed(make_dataset):
    out = make_dataset()
    tars = sorted(out.rglob("*.tar"))
    assert tars
    for path in tars:
        with tarfile.open(path) as tar:
            for m in tar.getmembers():
                assert (m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) == (0, 0, 0, "", "", 0o644)
                assert m.isfile()


def test_members_adjacent_and_ordered(make_dataset):
    out = make_dataset(max_samples_per_shard=5)
    manifest = read_manifest(out)
    for split, info in manifest["splits"].items():
        names = []
        for shard in info["shards"]:
            with tarfile.open(out / "shards" / split / shard["name"]) as tar:
                members = tar.getnames()
            keys = [n.split(".")[0] for n in members]
            # Adjacent: each key forms one run of exactly the kind's three fields.
            runs = [k for i, k in enumerate(keys) if i == 0 or keys[i - 1] != k]
            assert len(runs) == len(set(runs)) == shard["samples"]
            assert all(keys.count(k) == 3 for k in runs)
            names += runs
        # (episode, step) order across the split's shards.
        parsed = [(k.split("__")[0], int(k.split("__")[1])) for k in names]
        assert parsed == sorted(parsed)
        assert len(parsed) == info["samples"]


def test_manifest_contents(make_dataset, tmp_path):
    out = make_dataset(n_episodes=12, steps=7, max_samples_per_shard=10)
    text = (out / "manifest.json").read_text()
    assert str(tmp_path) not in text  # no absolute paths
    m = json.loads(text)
    assert (m["schema_version"], m["kind"], m["kind_version"]) == (1, "toy", 1)
    assert m["fields"]["cloud"] == {
        "dtype": "float32", "shape": [None, 3], "units": "m", "frame": "W", "doc": "a ragged cloud", "encoding": "npy",
    }
    assert m["split"] == {"by": "episode_id", "holdout_by": "episode_id", "fractions": {"train": 0.8, "val": 0.1, "test": 0.1}, "holdout": {}, "seed": 0}
    assert m["provenance"]["inputs"] == {"raw/a.mcap": "0" * 64}
    assert m["provenance"]["contactkit"]
    expected = {s: [e for e in range(12) if assign_split(f"ep_{e:03d}") == s] for s in ("train", "val", "test")}
    for split, info in m["splits"].items():
        assert info["episodes"] == len(expected[split])
        assert info["samples"] == 7 * len(expected[split])
        assert sum(s["samples"] for s in info["shards"]) == info["samples"]
        assert all(s["samples"] <= 10 for s in info["shards"])
        for s in info["shards"]:
            path = out / "shards" / split / s["name"]
            assert s["sha256"] == sha256(path) and s["bytes"] == path.stat().st_size
    assert sum(i["samples"] for i in m["splits"].values()) == 84


def test_values_round_trip_through_the_tar(make_dataset):
    out = make_dataset(n_episodes=3, steps=4, split_cfg={"fractions": {"train": 1.0}})
    want = {f"ep_{e:03d}__{s:06d}": smp for e in range(3) for s, smp in enumerate(toy_samples(e, 4))}
    got = {}
    with tarfile.open(out / "shards" / "train" / "shard-000000.tar") as tar:
        for m in tar.getmembers():
            key, field, enc = m.name.split(".")
            got.setdefault(key, {})[field] = decode_member(enc, tar.extractfile(m).read())
    assert set(got) == set(want)
    for key, sample in want.items():
        for field, value in sample.items():
            np.testing.assert_array_equal(got[key][field], value)
            assert got[key][field].dtype == value.dtype and got[key][field].shape == value.shape


def test_shards_roll_over_by_bytes(make_dataset):
    out = make_dataset(n_episodes=4, steps=10, split_cfg={"fractions": {"train": 1.0}}, max_shard_bytes=8 * 1024)
    shards = read_manifest(out)["splits"]["train"]["shards"]
    assert len(shards) > 1 and sum(s["samples"] for s in shards) == 40
    # Sample bytes (3 members, 512-byte headers, padded) stay under the cap; the
    # tar adds its end-of-archive record padding on top.
    for s in shards:
        assert s["samples"] * 3 * 1024 <= 8 * 1024


def test_holdout_split_and_empty_splits(make_dataset):
    out = make_dataset(
        n_episodes=6, steps=2,
        split_cfg={"fractions": {"train": 1.0, "val": 0.0}, "holdout": {"test_unseen": ["ep_002"]}},
    )
    m = read_manifest(out)
    assert m["splits"]["test_unseen"]["samples"] == 2 and m["splits"]["test_unseen"]["episodes"] == 1
    assert m["splits"]["val"] == {"samples": 0, "episodes": 0, "shards": []}
    assert (out / "shards" / "val").is_dir()
    assert m["splits"]["train"]["samples"] == 10


def test_image_fields_round_trip(tmp_path):
    kind = DatasetKind("img_kind", 1, (
        Field("rgb", "uint8", (8, 10, 3), encoding="png"),
        Field("gray", "uint8", (8, 10), encoding="png"),
        Field("photo", "uint8", (8, 10, 3), encoding="jpg"),
    ))
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (8, 10, 3), dtype=np.uint8)
    gray = rng.integers(0, 255, (8, 10), dtype=np.uint8)
    flat = np.zeros((8, 10, 3), np.uint8)
    flat[..., 0] = 200  # pure red: catches a BGR/RGB swap even through JPEG
    stage_episode_samples(kind, "e", "e", [{"rgb": rgb, "gray": gray, "photo": flat}], tmp_path / "st")
    pack_shards(kind, [tmp_path / "st"], tmp_path / "out", split_cfg={"fractions": {"train": 1.0}})
    with tarfile.open(tmp_path / "out" / "shards" / "train" / "shard-000000.tar") as tar:
        names = tar.getnames()
        got = {n.split(".")[1]: decode_member(n.split(".")[2], tar.extractfile(n).read()) for n in names}
    assert sorted(names) == ["e__000000.gray.png", "e__000000.photo.jpg", "e__000000.rgb.png"]
    np.testing.assert_array_equal(got["rgb"], rgb)
    np.testing.assert_array_equal(got["gray"], gray)
    assert np.abs(got["photo"].astype(int) - flat).max() < 10
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["fields"] == {}  # images have no stats


def test_nan_missing_fields_carry_nan_and_nothing_else(tmp_path):
    with pytest.raises(SchemaError, match="nan_missing needs a floating"):
        Field("n", "int64", (), nan_missing=True)
    kind = DatasetKind("gappy", 1, (Field("gap", "float32", (3,), "m", nan_missing=True), Field("x", "float32", (3,))))
    samples = [{"gap": np.array([0.1, np.nan, 0.3], np.float32), "x": np.zeros(3, np.float32)}]
    stage_episode_samples(kind, "e", "e", samples, tmp_path / "st")
    pack_shards(kind, [tmp_path / "st"], tmp_path / "out", split_cfg={"fractions": {"train": 1.0}})
    assert read_manifest(tmp_path / "out")["fields"]["gap"]["nan_missing"] is True
    with tarfile.open(tmp_path / "out" / "shards" / "train" / "shard-000000.tar") as tar:
        got = decode_member("npy", tar.extractfile("e__000000.gap.npy").read())
    np.testing.assert_array_equal(got, samples[0]["gap"])  # NaN kept where it was
    for bad in ({"gap": np.array([0.1, np.inf, 0.3], np.float32), "x": np.zeros(3, np.float32)},
                {"gap": np.zeros(3, np.float32), "x": np.array([np.nan, 0, 0], np.float32)}):
        with pytest.raises(EpisodeError, match="non-finite"):
            stage_episode_samples(kind, "e", "e", [bad], tmp_path / f"bad{len(list(tmp_path.iterdir()))}")


def test_stage_rejects_bad_input(tmp_path):
    bad = list(toy_samples(0, 3))
    bad[1]["x"] = np.array([0, np.nan, 0], np.float32)
    with pytest.raises(EpisodeError, match="step 1: field 'x' has non-finite"):
        stage_episode_samples(TOY, "ep", "ep", bad, tmp_path / "a")
    wrong = list(toy_samples(0, 3))
    wrong[2]["step"] = np.int32(2)
    with pytest.raises(SchemaError, match="episode ep step 2: .*'step' has dtype int32"):
        stage_episode_samples(TOY, "ep", "ep", wrong, tmp_path / "b")
    with pytest.raises(EpisodeError, match="must match"):
        stage_episode_samples(TOY, "ep.1", "ep.1", toy_samples(0, 1), tmp_path / "c")
    with pytest.raises(EpisodeError, match="too long"):
        stage_episode_samples(TOY, "e" * 90, "e", toy_samples(0, 1), tmp_path / "d")
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "junk").write_text("x")
    with pytest.raises(ContactkitError, match="not empty"):
        stage_episode_samples(TOY, "ep", "ep", toy_samples(0, 1), tmp_path / "e")


def test_pack_rejects_bad_input(tmp_path):
    stage_episode_samples(TOY, "ep", "ep", toy_samples(0, 2), tmp_path / "s1")
    stage_episode_samples(TOY, "ep", "ep", toy_samples(0, 2), tmp_path / "s2")
    with pytest.raises(ContactkitError, match="staged twice"):
        pack_shards(TOY, [tmp_path / "s1", tmp_path / "s2"], tmp_path / "o1")
    other = DatasetKind("toy", 2, TOY.fields)
    with pytest.raises(ContactkitError, match="re-stage"):
        pack_shards(other, [tmp_path / "s1"], tmp_path / "o2")
    with pytest.raises(ContactkitError, match="absolute path"):
        pack_shards(TOY, [tmp_path / "s1"], tmp_path / "o3", provenance={"inputs": {"/abs/x": "0"}})
    pack_shards(TOY, [tmp_path / "s1"], tmp_path / "o4")
    with pytest.raises(ContactkitError, match="not empty"):
        pack_shards(TOY, [tmp_path / "s1"], tmp_path / "o4")
