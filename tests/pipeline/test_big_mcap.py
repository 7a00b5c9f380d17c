"""A 1 GB MCAP log ingests in bounded memory (the platform issue's memory bound).

docs/raw-format.md promises that "a log is never loaded whole into memory";
this test holds ingest to it: it writes a real ~1 GB ``log.mcap`` (camera
images and clouds at high rate, through the official ``mcap_ros2`` writer),
runs the ingest job on it in a subprocess (``workers=0``: the episode is
ingested in that process) and requires the subprocess's peak resident memory
to stay under 500 MB, with the store complete: every message written is in
it, and the first and last frames are the ones written.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose
from contactkit.sim.raw_writer import RawEpisodeWriter

pytestmark = pytest.mark.slow

LOG_BYTES = 1_000_000_000  # "a 1 GB MCAP": at least this many bytes on disk
RSS_LIMIT = 500 * 2**20  # bytes
IMAGE_W, IMAGE_H = 640, 480  # 0.92 MB a frame: the log's bulk
IMAGE_HZ, CLOUD_HZ, WRENCH_HZ, POSE_HZ = 30, 10, 500, 100
CLOUD_POINTS = 20_000  # 240 KB a cloud
T0 = 1_700_000_000_000_000_000

# In the subprocess: run the job, then report its own peak RSS (the kernel's
# high-water mark, exact, unlike sampling) and its children's. VmHWM belongs to
# the process's own address space; ru_maxrss (RUSAGE_SELF) is not used for
# the process itself because Linux carries the parent's high-water mark across
# fork + exec, so a child of a big pytest process would report the parent's peak.
_CHILD = """
import json, resource, sys
from contactkit.cli import main
code = main(sys.argv[1:])
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
print(json.dumps({"code": code, "self_kb": hwm,
                  "children_kb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))
"""


def _frame(k: int) -> np.ndarray:
    """Camera frame k, (H, W, 3) uint8: a function of k alone, so the test can re-make it."""
    rng = np.random.default_rng(k)
    img = rng.integers(0, 256, size=(IMAGE_H, IMAGE_W, 3), dtype=np.uint8)
    img[: IMAGE_H // 4] = k % 251  # a flat band: frames are not pure noise
    return img


def _meta() -> dict:
    K = [[500.0, 0.0, IMAGE_W / 2], [0.0, 500.0, IMAGE_H / 2], [0.0, 0.0, 1.0]]
    return {
        "kind": "robot",
        "calibration": {
            "ft": {"X_EF": make_pose(None, [0.0, 0.0, 0.03]), "bias": [0.1, 0.2, 0.3, 0.0, 0.0, 0.0]},
            "cameras": {
                "scene": {"K": K, "width": IMAGE_W, "height": IMAGE_H,
                          "X_WC": make_pose(axis_angle_to_matrix([-2.0, 0.0, 0.3]), [0.4, -0.7, 0.5])},
                "wrist": {"K": K, "width": IMAGE_W, "height": IMAGE_H, "parent": "E",
                          "X_EC": make_pose(axis_angle_to_matrix([0.0, 0.0, np.pi / 2]), [0.05, 0.0, 0.02])},
            },
        },
    }


def _write_big_episode(root: Path) -> tuple[Path, dict[str, int]]:
    """Write ``root/big`` until its log passes LOG_BYTES; returns (dir, {store group: messages}).

    Streams in stamp order, one message at a time, one 10 ms tick per loop:
    memory stays at a few frames whatever the log's size.
    """
    counts = {"wrench": 0, "ee_pose": 0, "camera_scene_image": 0, "camera_wrist_points": 0}
    rng = np.random.default_rng(0)
    uv = rng.uniform(-0.3, 0.3, size=(CLOUD_POINTS, 2)).astype(np.float32)
    log = root / "big" / "log.mcap"
    with RawEpisodeWriter(root, "big", _meta()) as w:
        tick = 0
        while True:
            t0 = T0 + tick * 10_000_000  # 100 Hz ticks; faster streams fill in between
            for j in range(WRENCH_HZ // 100):
                t = t0 + j * (1_000_000_000 // WRENCH_HZ)
                w.wrench(t, [0.0, 0.0, 1.0 + 1e-3 * tick, 0.0, 0.0, 0.0])
                counts["wrench"] += 1
                if j == 0:
                    w.ee_pose(t, make_pose(axis_angle_to_matrix([np.pi, 0.0, 1e-4 * tick]), [0.45, 0.0, 0.13]))
                    counts["ee_pose"] += 1
                    if tick % (100 // CLOUD_HZ) == 0:
                        z = rng.uniform(0.3, 0.6, size=CLOUD_POINTS).astype(np.float32)
                        w.camera_points("wrist", t + 1, np.column_stack([uv * z[:, None], z]))
                        counts["camera_wrist_points"] += 1
            # 30 Hz camera on its own clock: frame k at k/30 s
            while T0 + counts["camera_scene_image"] * 1_000_000_000 // IMAGE_HZ < t0 + 10_000_000:
                k = counts["camera_scene_image"]
                w.camera_image("scene", T0 + k * 1_000_000_000 // IMAGE_HZ + 2, _frame(k))
                counts["camera_scene_image"] += 1
            tick += 1
            if tick % 100 == 0 and log.stat().st_size >= LOG_BYTES:
                break
    return root / "big", counts


def _peak_rss_of_tree(proc: subprocess.Popen, period_s: float = 0.05) -> int:
    """Sample the RSS of ``proc`` and its descendants until it exits; returns the peak, bytes."""
    import psutil

    peak = 0
    try:
        parent = psutil.Process(proc.pid)
    except psutil.NoSuchProcess:
        return 0
    while proc.poll() is None:
        total = 0
        try:
            for p in [parent, *parent.children(recursive=True)]:
                try:
                    total += p.memory_info().rss
                except psutil.NoSuchProcess:
                    pass
        except psutil.NoSuchProcess:
            break
        peak = max(peak, total)
        time.sleep(period_s)
    return peak


def test_ingest_of_a_1gb_mcap_stays_under_500mb(tmp_path):
    import zarr

    raw = tmp_path / "raw"
    ep_dir, counts = _write_big_episode(raw)
    log_bytes = (ep_dir / "log.mcap").stat().st_size
    assert log_bytes >= LOG_BYTES
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", _CHILD, "pipeline", "run", "ingest", f"raw={raw}", f"out={out}",
           "workers=0", "stages=[ingest]"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampled = _peak_rss_of_tree(proc)
    stdout, stderr = proc.communicate(timeout=600)
    seconds = time.perf_counter() - t0
    assert proc.returncode == 0, stderr[-3000:]
    report = json.loads(stdout.strip().splitlines()[-1])
    assert report["code"] == 0, stderr[-3000:]
    peak = max(report["self_kb"], report["children_kb"]) * 1024  # ru_maxrss is KiB on Linux
    print(f"\n1 GB MCAP: {log_bytes / 1e6:.0f} MB ingested in {seconds:.0f} s, "
          f"peak RSS {peak / 2**20:.0f} MiB (sampled {sampled / 2**20:.0f} MiB)")
    assert (out / "errors.jsonl").read_text() == ""
    assert peak < RSS_LIMIT, f"ingest peaked at {peak / 2**20:.0f} MiB for a {log_bytes / 1e9:.2f} GB log"
    assert sampled < RSS_LIMIT

    # Complete: every message that was written, the first and last frames intact.
    ep = zarr.open_group(out / "episodes.zarr", mode="r")["big"]
    for group, n in counts.items():
        assert ep[group]["t"].shape == (n,), group
    images = ep["camera_scene_image"]["data"]
    n_img = counts["camera_scene_image"]
    assert images.shape == (n_img, IMAGE_H, IMAGE_W, 3)
    np.testing.assert_array_equal(images[0], _frame(0))
    np.testing.assert_array_equal(images[n_img - 1], _frame(n_img - 1))
    assert ep["camera_wrist_points"]["offsets"][-1] == counts["camera_wrist_points"] * CLOUD_POINTS
    assert np.all(np.diff(ep["wrench"]["t"][:]) > 0)
