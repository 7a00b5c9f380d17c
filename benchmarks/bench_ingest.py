"""Ingest throughput: ``executor=local`` and ``executor=ray`` beside bare MCAP decode.

The ingest stage (DESIGN.md, "The one-way flow") is the pipeline's widest
pipe: every byte a lab records goes through it once. This benchmark writes one
fixed, image- and cloud-heavy raw dataset and, in the same run and on the same
files, measures

1. **bare decode**: every message of every ``log.mcap`` iterated with
   ``mcap.reader.make_reader`` + ``mcap_ros2.decoder.DecoderFactory`` and
   nothing else, in 1 process and in ``WORKERS`` processes (the baseline: the
   fastest any MCAP-based ingest could go in Python);
2. **ingest, executor=local** with ``workers=1`` and ``workers=WORKERS``, each
   beside the bare decode with as many processes (the two alternate within each
   repeat, so that a burst of load from elsewhere hits both);
3. **ingest, executor=ray** (an embedded Ray with ``WORKERS`` CPUs; Ray
   start-up and the first job that spawns its workers are timed apart and
   excluded from throughput), beside local ingest with ``WORKERS``.

Ingest runs through the public job entry point
(``contactkit.pipeline.jobs.run("ingest", [..., "stages=[ingest]"])``) into a
fresh output directory each time, and every run is checked complete (every
episode, every stream, the message counts that were written) before its time
counts. Throughput is raw input bytes on disk (MB = 10^6 bytes) per second of
wall time and episodes per second.
"""

from __future__ import annotations

import io
import os
import shutil
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contactkit.errors import ContactkitError

NAME = "ingest"
TITLE = "Ingest throughput: executor=local and executor=ray against bare MCAP decode"

#: ingest workers (local processes, Ray CPUs) and decode processes of the fair baseline
WORKERS = 2
T0_NS = 1_700_000_000_000_000_000  # a fixed epoch: same spec, same bytes


@dataclass(frozen=True)
class DataSpec:
    """One fixed synthetic dataset: ``episodes`` raw episodes of ``duration_s``.

    Rates in Hz. The scene camera publishes raw ``rgb8`` images of
    ``image_size`` (width, height) pixels; the wrist camera publishes
    ``cloud_points``-point ``PointCloud2`` clouds (moved to world on ingest
    through ``X_WE(t)``, so they exercise pose interpolation).
    """

    episodes: int
    duration_s: float
    image_size: tuple[int, int] = (320, 240)
    image_hz: float = 30.0
    cloud_points: int = 8192
    cloud_hz: float = 15.0
    wrench_hz: float = 500.0
    pose_hz: float = 100.0


#: ~30 MB, well under a minute in all
QUICK = DataSpec(episodes=8, duration_s=0.5)
#: ~400 MB
FULL = DataSpec(episodes=16, duration_s=3.0)
#: two tiny episodes: the job that warms Ray's workers up before timing
WARMUP = DataSpec(episodes=2, duration_s=0.1, image_size=(32, 24), cloud_points=64)


# ---------------------------------------------------------------------------
# The dataset


def _meta(spec: DataSpec) -> dict:
    from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose

    w, h = spec.image_size
    K = [[0.8 * w, 0.0, w / 2], [0.0, 0.8 * w, h / 2], [0.0, 0.0, 1.0]]
    return {
        "kind": "robot",
        "task": "bench_ingest",
        "tool": "spatula_a",
        "calibration": {
            "ft": {"X_EF": make_pose(None, [0.0, 0.0, 0.035]), "bias": [0.5, -0.3, 1.0, 0.01, 0.02, -0.01]},
            "cameras": {
                "scene": {"K": K, "width": w, "height": h,
                          "X_WC": make_pose(axis_angle_to_matrix([-2.2, 0.0, 0.0]), [0.5, -0.8, 0.6])},
                "wrist": {"K": K, "width": w, "height": h, "parent": "E",
                          "X_EC": make_pose(axis_angle_to_matrix([0.0, 0.0, np.pi / 2]), [0.06, 0.0, 0.02])},
            },
        },
    }


def _scene_image(rng: np.random.Generator, base: np.ndarray, k: int) -> np.ndarray:
    """(H, W, 3) uint8: a slowly panning textured scene plus sensor noise.

    Pure noise would make every compressor a no-op and a constant image would
    make them free; a real camera sits in between, so does this.
    """
    h, w = base.shape[0], base.shape[1] // 2
    shift = k % w
    img = base[:, shift:shift + w].astype(np.int16)
    img += rng.integers(-6, 7, size=img.shape, dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_episode(root: Path, episode_id: str, spec: DataSpec, seed: int) -> dict[str, int]:
    """Write one raw episode with RawEpisodeWriter; returns {store group: messages}.

    Messages are written in stamp order, as a recorder would, each frame or
    cloud made just before it is written: only the schedule of stamps (a few
    bytes a message) grows with ``duration_s``.
    """
    from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose
    from contactkit.sim.raw_writer import RawEpisodeWriter

    rng = np.random.default_rng(seed)
    w, h = spec.image_size
    yy, xx = np.mgrid[0:h, 0:2 * w]
    base = np.stack([(xx * 255 // (2 * w)), (yy * 255 // h), ((xx + yy) % 64) * 4], axis=-1).astype(np.uint8)
    duration_ns = int(round(spec.duration_s * 1e9))
    # Each stream's stamps (int ns) on the robot clock, merged into one write order.
    streams = {
        "wrench": spec.wrench_hz, "ee_pose": spec.pose_hz,
        "camera_scene_image": spec.image_hz, "camera_wrist_points": spec.cloud_hz,
    }
    events = []
    for order, (group, hz) in enumerate(streams.items()):
        # round(duration * rate) samples, each stamp rounded on its own (no drift)
        events += [(T0_NS + int(round(k * 1e9 / hz)), order, group) for k in range(int(round(spec.duration_s * hz)))]
    events.sort()
    counts = dict.fromkeys(streams, 0)
    depth = rng.uniform(0.3, 0.6, size=spec.cloud_points).astype(np.float32)
    uv = rng.uniform(-0.3, 0.3, size=(spec.cloud_points, 2)).astype(np.float32)
    with RawEpisodeWriter(root, episode_id, _meta(spec)) as wr:
        for t, _, group in events:
            s = (t - T0_NS) / max(duration_ns, 1)
            if group == "wrench":
                f = 5.0 * s
                wr.wrench(t, [0.1 * f, -0.2 * f, f, 0.01, 0.0, -0.01] + rng.normal(0.0, 0.02, 6))
            elif group == "ee_pose":
                wr.ee_pose(t, make_pose(axis_angle_to_matrix([np.pi, 0.0, 0.2 * s]), [0.45 + 0.05 * s, 0.0, 0.13]))
            elif group == "camera_scene_image":
                wr.camera_image("scene", t, _scene_image(rng, base, counts[group]))
            else:
                z = depth + rng.normal(0.0, 0.002, size=depth.shape).astype(np.float32)
                wr.camera_points("wrist", t, np.column_stack([uv * z[:, None], z]))
            counts[group] += 1
    return counts


def write_dataset(root: Path, spec: DataSpec, seed: int = 0) -> dict[str, dict[str, int]]:
    """``spec.episodes`` raw episodes ``ep_000000…`` under ``root``; {episode: {group: messages}}."""
    root.mkdir(parents=True, exist_ok=True)
    return {f"ep_{i:06d}": write_episode(root, f"ep_{i:06d}", spec, seed + i) for i in range(spec.episodes)}


# ---------------------------------------------------------------------------
# Measurements


def decode_logs(paths: list[str]) -> tuple[int, int]:
    """Decode every message of every MCAP in ``paths``; returns (messages, message bytes).

    The baseline: the official reader and ROS 2 decoder, nothing else done
    with the messages. ``log_time_order=False`` reads in file order, as ingest does.
    """
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = nbytes = 0
    for path in paths:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, _, message, _ in reader.iter_decoded_messages(log_time_order=False):
                n += 1
                nbytes += len(message.data)
    return n, nbytes


def bare_decode(paths: list[Path], processes: int) -> tuple[float, int, int]:
    """Wall seconds, messages and message bytes to decode ``paths`` with ``processes`` workers.

    Logs are dealt round-robin to the processes (forked, like the local executor's pool).
    """
    if processes <= 1:
        t0 = time.perf_counter()
        n, nbytes = decode_logs([str(p) for p in paths])
        return time.perf_counter() - t0, n, nbytes
    import multiprocessing as mp

    shares = [[str(p) for p in paths[i::processes]] for i in range(processes)]
    with mp.get_context("fork").Pool(processes) as pool:
        t0 = time.perf_counter()
        results = pool.map(decode_logs, shares, chunksize=1)
        seconds = time.perf_counter() - t0
    return seconds, sum(r[0] for r in results), sum(r[1] for r in results)


def _check_store(out: Path, written: dict[str, dict[str, int]]) -> None:
    """Raise unless ``out/episodes.zarr`` holds every episode and stream with the written counts."""
    import zarr

    store = zarr.open_group(out / "episodes.zarr", mode="r")
    if sorted(store.group_keys()) != sorted(written):
        raise ContactkitError(f"{out}: ingest wrote episodes {sorted(store.group_keys())}, expected {sorted(written)}")
    for ep, counts in written.items():
        for group, n in counts.items():
            got = store[ep][group]["t"].shape[0]
            if got != n:
                raise ContactkitError(f"{out}: {ep}/{group} has {got} samples, {n} were written")


def ingest_once(raw: Path, out: Path, overrides: list[str], written: dict) -> dict:
    """One ingest-only job into a fresh ``out``; checks it is complete; returns timings."""
    from contactkit.pipeline import jobs

    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    report = jobs.run("ingest", [f"raw={raw}", f"out={out}", "stages=[ingest]", *overrides], stream=io.StringIO())
    wall = time.perf_counter() - t0
    if report.errors:
        raise ContactkitError(f"ingest quarantined episodes during the benchmark: {report.errors[0]['reason']}")
    _check_store(out, written)
    stage = report.stages[0]
    out_bytes = sum(p.stat().st_size for p in (out / "episodes.zarr").rglob("*") if p.is_file())
    return {"wall_s": wall, "stage_s": stage.seconds, "out_bytes": out_bytes}


def _ray_env() -> None:
    # No telemetry from a benchmark, and no uv-managed runtime env for workers
    # (they must use this venv, as the tests do).
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")


def _zarr_codecs(out: Path, episode: str) -> str:
    import zarr

    arr = zarr.open_group(out / "episodes.zarr", mode="r")[episode]["camera_scene_image"]["data"]
    codecs = [*arr.filters, *([arr.serializer] if arr.serializer is not None else []), *arr.compressors]
    return ", ".join(repr(c) for c in codecs) + f"; chunks {list(arr.chunks)}"


def _sig(x: float, digits: int = 3) -> float:
    """``x`` to ``digits`` significant figures: a small positive rate on tiny data stays positive (a fixed
    number of decimals rounded 0.04 MB/s to 0.0 on a loaded machine)."""
    return float(f"{x:.{digits}g}")


def _row(what: str, includes: str, seconds: list[float], nbytes: int, per: str, n: int) -> dict:
    s = statistics.median(seconds)
    r = {"run": what, "includes": includes, "s": _sig(s), "MB/s": _sig(nbytes / 1e6 / s),
         "msg/s": None, "episodes/s": None, "vs decode": None, "baseline": None}
    r[per] = _sig(n / s)
    return r


_DECODE_INCLUDES = "read, zstd-decompress chunks, CDR-decode"
_INGEST_INCLUDES = "hash inputs, decode, to SI and world frame, zarr writes, commit"


def _ray_rows(raw: Path, workdir: Path, written: dict, in_bytes: int, repeats: int) -> tuple[dict, dict] | None:
    """The executor=ray row and its start-up timings, or None without Ray.

    Ray is started here, in-process (what ``ray.address=local`` does), so that
    its start-up can be timed apart; the job's RayExecutor then uses this
    instance and leaves it running. A first job on two tiny episodes spawns
    the worker processes and their imports; it is timed apart too.
    """
    try:
        import ray
    except ImportError:
        return None
    _ray_env()
    if ray.is_initialized():
        raise ContactkitError("Ray is already initialised in this process; the benchmark starts its own")
    t0 = time.perf_counter()
    # address="local": a new instance even when another Ray runs on this machine
    # (with no address, ray.init joins the latest cluster started here).
    ray.init(address="local", num_cpus=WORKERS, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t0
    overrides = ["executor=ray", "ray.address=local", "ray.num_cpus_per_task=1"]
    try:
        warm_written = write_dataset(workdir / "raw_warmup", WARMUP, seed=10_000)
        warm_s = ingest_once(workdir / "raw_warmup", workdir / "out_ray_warmup", overrides, warm_written)["wall_s"]
        shutil.rmtree(workdir / "out_ray_warmup")
        times = []
        for i in range(repeats):
            times.append(ingest_once(raw, workdir / f"out_ray_{i}", overrides, written)["wall_s"])
            shutil.rmtree(workdir / f"out_ray_{i}")
    finally:
        ray.shutdown()
    row = _row(f"ingest, executor=ray ({WORKERS} CPUs, embedded)", _INGEST_INCLUDES, times, in_bytes,
               "episodes/s", len(written))
    return row, {"init_s": init_s, "first_job_s": warm_s}


def measure(workdir: Path, spec: DataSpec, repeats: int = 1, ray: bool = True) -> dict:
    """Write ``spec``'s dataset under ``workdir`` and measure the rows (see the module doc).

    Returns the result dict of :func:`run`; each timed figure is the median of
    ``repeats`` runs. Rows run in order decode, local, Ray: the local pool
    forks, which must happen before Ray's threads exist in this process.
    """
    from contactkit.pipeline.ingest import raw_inputs

    workdir = Path(workdir)
    raw = workdir / "raw"
    if raw.exists():
        shutil.rmtree(raw)
    t0 = time.perf_counter()
    written = write_dataset(raw, spec)
    gen_s = time.perf_counter() - t0
    episodes = sorted(written)
    logs = [raw / ep / "log.mcap" for ep in episodes]
    in_bytes = sum(p.stat().st_size for ep in episodes for p in raw_inputs(raw / ep))
    log_bytes = sum(p.stat().st_size for p in logs)
    n_written = sum(sum(c.values()) for c in written.values())

    # 1-2. bare decode (the baseline) and local ingest, 1 process beside 1, WORKERS beside WORKERS; within
    # each repeat the decode runs just before the ingest it is the baseline of.
    procs = sorted({1, WORKERS})
    times: dict[str, list[float]] = {f"{k}{n}": [] for k in ("decode", "local") for n in procs}
    for i in range(repeats):
        for n in procs:
            sec, got, msg_bytes = bare_decode(logs, n)
            if got != n_written:
                raise ContactkitError(f"bare decode read {got} messages, {n_written} were written")
            times[f"decode{n}"].append(sec)
            out = workdir / f"out_local{n}_{i}"
            res = ingest_once(raw, out, ["executor=local", f"workers={n}"], written)
            times[f"local{n}"].append(res["wall_s"])
            codecs, out_bytes = _zarr_codecs(out, episodes[0]), res["out_bytes"]
            shutil.rmtree(out)
    rows, decode, local = [], {}, {}
    for n in procs:
        decode[n] = _row(f"bare decode, {n} process{'es' * (n > 1)}", _DECODE_INCLUDES, times[f"decode{n}"],
                         log_bytes, "msg/s", n_written)
        local[n] = _row(f"ingest, executor=local workers={n}", _INGEST_INCLUDES, times[f"local{n}"], in_bytes,
                        "episodes/s", len(episodes))
        local[n]["vs decode"] = round(local[n]["MB/s"] / decode[n]["MB/s"], 2)
        local[n]["baseline"] = decode[n]["run"]
        rows += [decode[n], local[n]]

    # 3. executor=ray, beside local ingest with as many workers
    ray_res = _ray_rows(raw, workdir, written, in_bytes, repeats) if ray else None
    if ray_res is not None:
        ray_row = ray_res[0]
        ray_row["vs decode"] = round(ray_row["MB/s"] / decode[WORKERS]["MB/s"], 2)
        ray_row["vs local"] = round(ray_row["MB/s"] / local[WORKERS]["MB/s"], 2)
        ray_row["baseline"] = f"{decode[WORKERS]['run']}; {local[WORKERS]['run']}"
        rows.append(ray_row)

    figures = {"decode_1p_MBps": decode[1]["MB/s"], f"decode_{WORKERS}p_MBps": decode[WORKERS]["MB/s"],
               "decode_1p_msgps": decode[1]["msg/s"],
               "local1_MBps": local[1]["MB/s"], "local1_vs_decode_1p": local[1]["vs decode"],
               "local_MBps": local[WORKERS]["MB/s"], "local_eps": local[WORKERS]["episodes/s"],
               "local_vs_decode": local[WORKERS]["vs decode"]}
    if ray_res is not None:
        ray_row, start = ray_res
        figures.update({"ray_MBps": ray_row["MB/s"], "ray_eps": ray_row["episodes/s"],
                        "ray_vs_decode": ray_row["vs decode"], "ray_vs_local": ray_row["vs local"],
                        "ray_init_s": round(start["init_s"], 2), "ray_first_job_s": round(start["first_job_s"], 2)})
        ray_note = (f"Ray start-up, excluded from its row: `ray.init(address=\"local\", num_cpus={WORKERS})` took "
                    f"{start['init_s']:.1f} s, then a first job on {WARMUP.episodes} tiny episodes "
                    f"(worker processes spawn and import contactkit) {start['first_job_s']:.1f} s.")
    else:
        ray_note = "No Ray row: Ray is not installed or was not asked for."
    MB = 1e6
    data = (
        f"**Data.** One dataset, written once: {spec.episodes} episodes × {spec.duration_s:g} s, "
        f"{in_bytes / MB:.0f} MB of raw inputs, {n_written} messages (F/T wrench {spec.wrench_hz:g} Hz, "
        f"`ee_pose` {spec.pose_hz:g} Hz, scene camera `rgb8` {spec.image_size[0]}×{spec.image_size[1]} "
        f"at {spec.image_hz:g} Hz, wrist `PointCloud2` of {spec.cloud_points} points at {spec.cloud_hz:g} Hz), "
        f"written by `RawEpisodeWriter` (the `mcap_ros2` writer, default zstd chunks) in {gen_s:.1f} s; "
        f"{msg_bytes / MB:.0f} MB of message payload in {log_bytes / MB:.0f} MB of logs."
    )
    protocol = (
        f"**Protocol.** Each figure is the median of {repeats} run(s), on files in the page cache. Within "
        "each repeat the bare decode with 1 process runs, then local ingest with `workers=1`, then the "
        f"decode with {WORKERS} processes and ingest with `workers={WORKERS}`; the Ray runs come last (the "
        "local executor forks, which must happen before Ray's threads exist in this process). Each ingest "
        "run writes a fresh output directory, runs `stages=[ingest]` through `contactkit.pipeline.jobs.run` "
        "(its wall time includes composing the job config, the driver hashing the inputs once, which the "
        "workers reuse for provenance, and the commit records), and is checked complete, message counts "
        f"included, before its time counts. The store came to {out_bytes / MB:.0f} MB (image arrays: "
        f"{codecs}). MB = 10^6 bytes of raw input on disk. OMP_NUM_THREADS is "
        f"{os.environ.get('OMP_NUM_THREADS', 'unset')} in the driver and local workers; Ray sets it "
        "to 1 in its workers."
    )
    baseline = (
        "**Baseline.** `vs decode` divides each ingest row by the bare decode with as many processes "
        "(`baseline` names it): the official MCAP reader and ROS 2 decoder doing nothing with the "
        "messages, the fastest a Python MCAP ingest could go. Ray's `vs local` divides by local ingest "
        f"with `workers={WORKERS}` in the same run. {ray_note}"
    )
    notes = "\n\n".join([data, protocol, baseline])
    return {"table": rows, "notes": notes, "figures": figures}


def run(quick: bool, workdir: Path) -> dict:
    """The benchmark entry point (see :mod:`benchmarks.run`): quick ~30 MB, full ~400 MB."""
    return measure(Path(workdir), QUICK if quick else FULL, repeats=1 if quick else 3)
