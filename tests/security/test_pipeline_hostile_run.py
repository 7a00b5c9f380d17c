"""Issue 26, the whole pipeline: one ingest job, through the real CLI, over 3 good episodes plus one episode
of each hostile kind. The run exits 0, completes the good ones, quarantines each hostile one with its reason,
and its processes (driver and workers) stay under 1.5 GB RSS.

The hostile kinds are the raw-file attacks of :mod:`hostile_raw` (the readers refuse them), an id longer than
the id contract allows (the runner refuses it at discovery), and three units no real input can produce any
more once the readers are safe, so a test-only stage fakes them: one that allocates without bound (stopped by
``worker_memory_mb``), one that segfaults, and one killed by SIGKILL the way the kernel's OOM killer kills.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from contactkit.pipeline.stages import IngestStage, register_stage

HERE = Path(__file__).resolve().parent
PEAK_RSS_MB = 1536
WORKER_MEMORY_MB = 768


@register_stage
class HostileIngest(IngestStage):
    """The real ingest stage, except for an episode carrying ``hostile.txt`` (a file ingest ignores): ``oom``
    allocates until its worker's memory limit stops it, ``segv`` segfaults, ``kill`` gets SIGKILL."""

    name = "ingest_hostile"

    def execute(self, ctx, unit, tmp):
        marker = Path(unit.payload) / "hostile.txt"
        how = marker.read_text().strip() if marker.is_file() and not marker.is_symlink() else ""
        if how == "segv":
            ctypes.string_at(0)
        if how == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        if how == "oom":
            blocks = []
            while True:
                blocks.append(np.ones(32 << 20, np.uint8))
        return super().execute(ctx, unit, tmp)


def _rename(ep: Path, new_id: str) -> Path:
    """Move an episode to a new id (directory and episode.yaml agree, as the contract asks)."""
    import yaml

    dest = ep.with_name(new_id)
    ep.rename(dest)
    doc = yaml.safe_load((dest / "episode.yaml").read_text())
    doc["episode_id"] = new_id
    (dest / "episode.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return dest


def _raw_folder(root: Path) -> tuple[Path, list[str], dict[str, str]]:
    """raw/ with 3 good episodes and one of each hostile kind; returns (raw, good ids, {hostile id: kind})."""
    import hostile_raw
    from helpers_raw import basic_episode

    from contactkit.sim.synth_raw import synth_raw

    raw = root / "raw"
    synth_raw(raw, episodes=3, seed=3, duration_s=1.0, gelsight=True, cameras=True)
    good = sorted(p.name for p in raw.iterdir())
    hostile: dict[str, str] = {}
    for i, (kind, make) in enumerate(sorted(hostile_raw.ROBOT_KINDS.items())):
        uid = f"hostile_{kind}"
        make(basic_episode(raw, uid))
        hostile[uid] = kind
    fem = _rename(hostile_raw.press_episode(raw), "hostile_vtk_cells_bomb")
    hostile_raw.vtk_cells_bomb(fem)
    hostile[fem.name] = "vtk_cells_bomb"
    for how in ("oom", "segv", "kill"):
        ep = basic_episode(raw, f"hostile_{how}")
        (ep / "hostile.txt").write_text(how)
        hostile[ep.name] = how
    long_id = "ep_" + "x" * 200
    shutil.copytree(raw / good[0], raw / long_id)
    hostile[long_id] = "long_id"
    return raw, good, hostile


RUN = """
import json, resource, sys
import test_pipeline_hostile_run  # registers the ingest_hostile stage (a lab's own stage, at run time)
from contactkit.cli import main
code = main(sys.argv[1:])
kb = {who: resource.getrusage(getattr(resource, who)).ru_maxrss for who in ("RUSAGE_SELF", "RUSAGE_CHILDREN")}
print("PEAK_RSS_KB " + json.dumps(kb), flush=True)
sys.exit(code)
"""


@pytest.mark.slow
def test_hostile_episodes_are_quarantined_and_the_good_ones_complete(tmp_path):
    raw, good, hostile = _raw_folder(tmp_path)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parent),
                                                       os.environ.get("PYTHONPATH", "")]))
    argv = ["pipeline", "run", "ingest", f"raw={raw}", f"out={out}", "workers=2",
            f"worker_memory_mb={WORKER_MEMORY_MB}",
            "stages=[ingest_hostile,samples,pack]", "samples.after=[ingest_hostile]"]
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-c", RUN, *argv], env=env, capture_output=True, text=True,
                         timeout=600)  # a hang guard only
    wall = time.perf_counter() - t0
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    peak = json.loads(run.stdout.split("PEAK_RSS_KB ", 1)[1].splitlines()[0])
    errors = {e["episode"]: e for e in map(json.loads, (out / "errors.jsonl").read_text().splitlines())}
    print(f"wall {wall:.1f} s, peak RSS driver {peak['RUSAGE_SELF'] / 1024:.0f} MB, "
          f"largest worker {peak['RUSAGE_CHILDREN'] / 1024:.0f} MB")
    for uid, e in sorted(errors.items()):
        print(f"  {hostile.get(uid, '?'):>24} [{e['stage']}] retry={e['retry']}: {e['reason']}")

    # Every hostile episode is quarantined at ingest, with a one-line reason; no good one is.
    assert sorted(errors) == sorted(u[:255] for u in hostile)
    assert {e["stage"] for e in errors.values()} == {"ingest_hostile"}
    assert all(e["reason"] and "\n" not in e["reason"] for e in errors.values())
    reason = {hostile_kind: errors[uid[:255]]["reason"] for uid, hostile_kind in hostile.items()}
    assert reason["segv"].startswith(f"worker died (signal {int(signal.SIGSEGV)}")
    assert reason["kill"].startswith(f"worker died (signal {int(signal.SIGKILL)}")
    assert reason["oom"] == f"MemoryError in stage ingest_hostile: out of memory (worker_memory_mb={WORKER_MEMORY_MB})"
    assert "id is 203 characters long" in reason["long_id"]
    # The readers refuse the raw-file attacks themselves, naming what they refused; no worker had to die.
    named = {"yaml_bomb": "episode.yaml", "big_csv": "left.csv", "fifo_in_episode": "FIFO",
             "symlink_out_of_episode": "symlink", "lying_cloud_header": "PointCloud2",
             "lying_image_header": "Image", "lying_ply_count": "PLY", "vtk_cells_bomb": "sponge_nominal.vtk"}
    for kind, word in named.items():
        assert word in reason[kind] and "worker died" not in reason[kind], (kind, reason[kind])

    # The good episodes went through every stage.
    commits = out / ".contactkit" / "commits"
    for stage in ("ingest_hostile", "samples"):
        assert sorted(p.stem for p in (commits / stage).glob("*.json")) == good
    manifest = json.loads((out / "datasets" / "ft_pose" / "manifest.json").read_text())
    assert sum(s["episodes"] for s in manifest["splits"].values()) == len(good)

    # Driver and every worker stayed under the bound (the largest worker is the one the limit stopped).
    assert peak["RUSAGE_SELF"] < PEAK_RSS_MB * 1024
    assert peak["RUSAGE_CHILDREN"] < PEAK_RSS_MB * 1024
