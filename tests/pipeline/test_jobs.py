"""The ingest job end to end: real raw files → episode store → shards, through
the CLI, with quarantine, SIGKILL-and-resume, and Ray parity."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zarr

from contactkit.cli import main as cli
from contactkit.sim.synth_raw import synth_raw
from helpers_raw import basic_episode, edit_yaml

EXE = [sys.executable, "-m", "contactkit.cli"]


def _digest_tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("raw")
    synth_raw(root, episodes=6, seed=3, duration_s=1.0, gelsight=True, cameras=True)
    return root


@pytest.fixture(scope="module")
def reference(raw, tmp_path_factory) -> Path:
    """One clean local run everything else is compared with."""
    out = tmp_path_factory.mktemp("ref") / "out"
    assert cli(["pipeline", "run", "ingest", f"raw={raw}", f"out={out}", "workers=2"]) == 0
    return out


def test_ingest_job_writes_store_and_shards(raw, reference, capsys):
    ids = sorted(p.name for p in raw.iterdir())
    store = zarr.open_group(reference / "episodes.zarr", mode="r")
    assert sorted(store.group_keys()) == ids
    ep = store[ids[0]]
    assert ep["wrench/data"].shape[1] == 6 and ep["wrench"].attrs["units"]
    man = json.loads((reference / "datasets" / "ft_pose" / "manifest.json").read_text())
    assert man["kind"] == "ft_pose"
    assert sum(s["episodes"] for s in man["splits"].values()) == len(ids)
    total = sum(s["samples"] for s in man["splits"].values())
    # one sample per ee_command (100 Hz for 1 s) per episode, give or take the ends
    assert 6 * 90 <= total <= 6 * 101
    assert (reference / "errors.jsonl").read_text() == ""
    # provenance records every raw file by its path inside raw/, no absolute paths
    prov = man["provenance"]
    assert set(prov["inputs"]) >= {f"{i}/episode.yaml" for i in ids}
    assert str(raw) not in json.dumps(man)
    assert "retry_quarantined" not in prov["config"] and "strict" not in prov["config"]  # how it ran, not what
    assert cli(["pipeline", "status", str(reference)]) == 0
    out = capsys.readouterr().out
    assert "ingest" in out and " 6 " in out


def test_rerun_skips_everything(raw, reference, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    before = _digest_tree(out / "datasets")
    from contactkit.pipeline import jobs

    rep = jobs.run("ingest", [f"raw={raw}", f"out={out}", "workers=0"])
    assert [s.skipped for s in rep.stages] == [6, 6, 1]
    assert _digest_tree(out / "datasets") == before


def test_a_new_kind_version_restages_the_samples(raw, reference, tmp_path):
    import dataclasses

    from contactkit.datasets.kinds import get_kind, register_kind
    from contactkit.pipeline import jobs

    out = tmp_path / "out"
    shutil.copytree(reference, out)
    old = get_kind("ft_pose")
    register_kind(dataclasses.replace(old, version=old.version + 1), replace=True)
    try:
        rep = jobs.run("ingest", [f"raw={raw}", f"out={out}", "workers=0"])
    finally:
        register_kind(old, replace=True)
    # ingest is done; the samples of the new kind version and their pack are not
    assert [s.skipped for s in rep.stages] == [6, 0, 0]
    man = json.loads((out / "datasets" / "ft_pose" / "manifest.json").read_text())
    assert man["kind_version"] == old.version + 1


def _bad_raw(root: Path, good_from: Path) -> dict[str, str]:
    """Copy two good episodes and add one episode per kind of bad input.
    Returns {episode id: a word its quarantine reason must contain}."""
    for name in sorted(p.name for p in good_from.iterdir())[:2]:
        shutil.copytree(good_from / name, root / name)
    expect = {}

    d = basic_episode(root, "bad_truncated_mcap")
    data = (d / "log.mcap").read_bytes()
    (d / "log.mcap").write_bytes(data[: len(data) // 2])
    expect[d.name] = "log.mcap"

    d = basic_episode(root, "bad_units")
    edit_yaml(d, lambda doc: doc["calibration"]["scanner"].__setitem__("units", "inch"))
    expect[d.name] = "units"

    d = basic_episode(root, "bad_yaml")
    (d / "episode.yaml").write_text("episode_id: [unclosed\n")
    expect[d.name] = "episode.yaml"

    d = good_from / sorted(p.name for p in good_from.iterdir())[2]
    bad = root / "bad_csv_length"
    shutil.copytree(d, bad)
    edit_yaml(bad, lambda doc: doc.__setitem__("episode_id", "bad_csv_length"))
    csv = bad / "gelsight" / "left.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:-3]) + "\n")
    expect[bad.name] = "csv"

    bad = root / "bad_ply"
    shutil.copytree(d, bad)
    edit_yaml(bad, lambda doc: doc.__setitem__("episode_id", "bad_ply"))
    scan = sorted((bad / "scans").glob("*.ply"))[0]
    scan.write_bytes(scan.read_bytes()[:200])
    expect[bad.name] = ".ply"

    bad = root / "bad.dots"
    shutil.copytree(d, bad)
    expect[bad.name] = "[A-Za-z0-9_-]+"
    return expect


def test_bad_inputs_are_quarantined_and_good_ones_complete(raw, tmp_path, capsys):
    root = tmp_path / "raw"
    root.mkdir()
    expect = _bad_raw(root, raw)
    out = tmp_path / "out"
    code = cli(["pipeline", "run", "ingest", f"raw={root}", f"out={out}", "workers=2"])
    assert code == 0  # something succeeded
    errors = [json.loads(l) for l in (out / "errors.jsonl").read_text().splitlines()]
    got = {e["episode"]: e for e in errors}
    assert set(got) == set(expect)
    for ep, word in expect.items():
        assert got[ep]["stage"] == "ingest"
        assert word.lower() in got[ep]["reason"].lower(), (ep, got[ep]["reason"])
        assert "\n" not in got[ep]["reason"] and len(got[ep]["reason"]) < 400
    store = zarr.open_group(out / "episodes.zarr", mode="r")
    good = sorted(set(p.name for p in root.iterdir()) - set(expect))
    assert sorted(store.group_keys()) == good
    for ep in good:  # complete, not partial
        assert store[ep]["wrench/t"].shape[0] > 0 and "scans" in store[ep]
    # strict=true turns the quarantines into a failing exit code
    assert cli(["pipeline", "run", "ingest", f"raw={root}", f"out={out}", "strict=true", "workers=0"]) == 1
    assert len((out / "errors.jsonl").read_text().splitlines()) == len(expect)  # no duplicates


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert cli(["pipeline", "run", "ingest", f"out={tmp_path}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("contactkit: error:") and "raw" in err and "\n" not in err
    assert cli(["pipeline", "run", "nosuchjob"]) == 2
    assert cli(["pipeline", "run", "ingest", f"raw={tmp_path}/missing", f"out={tmp_path}/o"]) == 2
    assert "no such directory" in capsys.readouterr().err
    assert cli(["pipeline", "status", str(tmp_path)]) == 2


def _committed(out: Path) -> int:
    d = out / ".contactkit" / "commits" / "ingest"
    return len(list(d.glob("*.json"))) if d.is_dir() else 0


def test_sigkill_midway_then_rerun_gives_exactly_one_copy(raw, reference, tmp_path):
    out = tmp_path / "out"
    cmd = EXE + ["pipeline", "run", "ingest", f"raw={raw}", f"out={out}", "workers=1"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    while _committed(out) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    assert proc.poll() is None, "the run finished before it could be killed; make it longer"
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its worker processes
    proc.wait()
    n_before = _committed(out)
    assert 2 <= n_before < 6
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=300)
    store = zarr.open_group(out / "episodes.zarr", mode="r")
    ids = sorted(p.name for p in raw.iterdir())
    assert sorted(store.group_keys()) == ids
    ref = zarr.open_group(reference / "episodes.zarr", mode="r")
    for ep in ids:
        np.testing.assert_array_equal(store[ep]["wrench/data"][:], ref[ep]["wrench/data"][:])
        np.testing.assert_array_equal(store[ep]["scans/offsets"][:], ref[ep]["scans/offsets"][:])
    # no staging left behind, and the shards are exactly the clean run's
    tmp = out / ".contactkit" / "tmp"
    assert not tmp.exists() or not any(tmp.iterdir())
    assert _digest_tree(out / "datasets") == _digest_tree(reference / "datasets")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # 26-110 s with a Ray head that can miss its start-up deadline under load; make test-slow
def test_ray_executor_gives_the_same_shards(raw, reference, tmp_path):
    pytest.importorskip("ray")
    ray_bin = Path(sys.executable).with_name("ray")
    port = _free_port()
    # Ray >= 2.5x turns token authentication on for new clusters; give the head
    # and the driver one test-local token so nothing depends on ~/.ray/auth_token.
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_ENABLE_UV_RUN_RUNTIME_ENV="0",
               RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=uuid.uuid4().hex + uuid.uuid4().hex)
    for attempt in range(2):  # on a loaded machine the head's GCS can miss its start-up deadline once
        start = subprocess.run([str(ray_bin), "start", "--head", "--node-ip-address=127.0.0.1",
                                f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                                "--disable-usage-stats"],
                               env=env, capture_output=True, text=True, timeout=180)
        if start.returncode == 0 or "Timed out while waiting for GCS" not in start.stderr + start.stdout:
            break
        subprocess.run([str(ray_bin), "stop", "--force"], env=env, capture_output=True, timeout=120)
    assert start.returncode == 0, start.stderr[-2000:]
    try:
        out = tmp_path / "out"
        run = subprocess.run(EXE + ["pipeline", "run", "ingest", f"raw={raw}", f"out={out}",
                                    "executor=ray", f"ray.address=127.0.0.1:{port}"],
                             env=env, capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-3000:]
    finally:
        subprocess.run([str(ray_bin), "stop", "--force"], env=env, capture_output=True, timeout=120)
    assert _digest_tree(out / "datasets") == _digest_tree(reference / "datasets")
