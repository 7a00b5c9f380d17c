"""Ingest: one raw episode directory -> one episode group of the zarr store.

The first stage of the pipeline (DESIGN.md, "The one-way flow"): it reads a
raw episode in the contract of docs/raw-format.md and writes the episode
group of docs/data-layout.md — SI units, F/T bias removed, wrench in F,
camera clouds and scans moved to world, non-finite points dropped and
counted, images chunked by time (``image_chunk`` frames a chunk), and the parsed
``episode.yaml`` with provenance in the group's attributes.

The robot ingester (:mod:`.ingest_robot`) streams: it reads a log once, of any
size, in bounded memory.

Ingesters are registered by episode ``kind`` (``@register_ingester(kind)``);
``robot`` (:mod:`.ingest_robot`) and ``fem_press`` (:mod:`.ingest_fem`) are lazy entries, each imported
on its first episode. Bad input raises EpisodeError with a one-line
reason; the runner quarantines the episode and goes on.
"""

from __future__ import annotations

import os
import stat
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import contactkit
from contactkit.config import check_keys
from contactkit.errors import ContactkitError, EpisodeError
from contactkit.catalog import INGESTERS
from contactkit.pipeline.sources.limits import DEFAULT_BUDGET, ReadBudget, check_dir, sha256_episode_file
from contactkit.pipeline.sources.meta import SCHEMA_VERSION, load_episode_meta

__all__ = [
    "DEFAULT_CONFIG",
    "ingest_episode",
    "raw_inputs",
    "register_ingester",
    "ingesters",
    "warm_ingesters",
    "IngestContext",
]

#: Ingest stage config (the ``config`` argument of :func:`ingest_episode`).
DEFAULT_CONFIG: dict[str, Any] = {
    # frames per zarr chunk for image streams (camera images and depth, GelSight): chunked by time, so
    # zarr's per-chunk cost is paid once per 8 frames (docs/data-layout.md, "Chunks and codecs")
    "image_chunk": 8,
    # codec of image streams: "lz4" (Blosc LZ4, the fastest to write), "zstd" (smaller) or "none"
    "image_codec": "lz4",
    # MiB buffered over all streams (images, clouds, ...) before appending to zarr
    "image_batch_mb": 64,
    # how far (ms) a wrist-camera cloud may lie outside the ee_pose time range
    # before it is rejected rather than given the end pose
    "pose_tolerance_ms": 50,
    # overrides of the read budget (contactkit.pipeline.sources.limits.ReadBudget:
    # max_points, max_image_pixels, max_cells, max_csv_rows, max_file_mb, ...;
    # docs/raw-format.md, "Limits"); empty: the defaults
    "budget": {},
}

#: the values of ``image_codec``
IMAGE_CODECS = ("lz4", "zstd", "none")


# ---------------------------------------------------------------------------
# Registry


@dataclass
class IngestContext:
    """What an ingester gets: the raw directory, parsed meta, the fresh group, config."""

    raw_dir: Path
    meta: dict
    group: Any  # zarr.Group
    config: dict
    budget: ReadBudget = DEFAULT_BUDGET  # limits on what the raw files may make a reader allocate
    counts: dict[str, int] = field(default_factory=dict)  # stream group -> samples
    dropped: dict[str, int] = field(default_factory=dict)  # stream group -> non-finite points dropped


IngestFn = Callable[[IngestContext], None]
#: The ingesters (:data:`contactkit.catalog.INGESTERS`), by the ``kind:`` of ``episode.yaml``: ``robot``
#: (MCAP log, scans, GelSight videos, docs/raw-format.md) and ``fem_press`` (FEM presses, docs/ndcf.md),
#: each module imported on first use.
_INGESTERS = INGESTERS


def register_ingester(kind: str) -> Callable[[IngestFn], IngestFn]:
    """Register ``fn(ctx: IngestContext) -> None`` as the ingester of episodes of ``kind``."""

    def deco(fn: IngestFn) -> IngestFn:
        if _INGESTERS.loaded(kind) not in (None, fn):
            raise ContactkitError(f"an ingester for kind {kind!r} is already registered")
        _INGESTERS.register(kind, fn)
        return fn

    return deco


def ingesters() -> list[str]:
    """Registered episode kinds."""
    return _INGESTERS.names()


def warm_ingesters(raw_dirs: list[Path]) -> None:
    """Import the ingesters of the episodes in ``raw_dirs`` and let each warm up (its module's
    ``warm_up()``, if any), in this process: the driver calls it before its executor forks, so the
    workers inherit what would otherwise be imported once per episode. Never raises for a bad episode
    (ingest reports it)."""
    import importlib
    import sys

    kinds = set()
    for d in raw_dirs:
        try:
            kinds.add(load_episode_meta(Path(d), DEFAULT_BUDGET)["kind"])
        except Exception:  # noqa: BLE001 - the episode's own ingest names the problem
            continue
    for kind in sorted(k for k in kinds if k in _INGESTERS):
        try:
            fn = _INGESTERS.get(kind)
            warm = getattr(sys.modules.get(fn.__module__) or importlib.import_module(fn.__module__), "warm_up", None)
            if warm is not None:
                warm()
        except Exception:  # noqa: BLE001 - a missing extra: the episode's ingest reports it
            continue


def fem_inputs(ctx: IngestContext, files: tuple[str, ...], kind: str) -> Path:
    """The episode's ``fem/`` folder, checked (a directory inside the episode holding ``files``), with those
    files' hashes added to the ingest unit's provenance; returns its path.

    The provenance lists the raw inputs (fem/ included, hashed once by the runner or ingest); a fem/ file
    missing there (not a regular file inside the episode) is hashed here, which refuses it."""
    fem, root = ctx.raw_dir / "fem", ctx.raw_dir
    if os.path.lexists(fem):
        check_dir(fem, root, "fem/")
    missing = [f for f in files if not os.path.lexists(fem / f)]
    if missing:
        raise EpisodeError(f"fem/: missing {', '.join(missing)} (a {kind} episode needs {', '.join(files)})")
    prov = dict(ctx.group.attrs.get("provenance", {}))
    inputs = prov.get("inputs", {})
    prov["inputs"] = {**inputs, **{f"fem/{f}": inputs.get(f"fem/{f}") or sha256_episode_file(fem / f, root)
                                   for f in files}}
    ctx.group.attrs["provenance"] = prov
    return fem


# ---------------------------------------------------------------------------
# Entry points


def raw_inputs(raw_dir: Path) -> list[Path]:
    """The raw files that define an episode (their sha256s key the ingest unit).

    ``episode.yaml``, ``log.mcap``, every file of ``log/``, ``scans/*.ply``,
    ``gelsight/*.mp4``, ``gelsight/*.csv``, ``meshes/*.ply`` and every file of ``fem/``; sorted; ``truth/`` and other
    files are not inputs. Never raises for a broken episode: ingest reports that.
    """
    raw_dir = Path(raw_dir)
    root = os.path.realpath(raw_dir)

    def ok(p: Path) -> bool:
        # Only regular files that stay inside the episode: hashing a FIFO would block
        # the driver, and a link leaving the episode is not the episode's input
        # (ingest reports both; see contactkit.pipeline.sources.limits).
        real = os.path.realpath(p)
        if not (real.startswith(root.rstrip(os.sep) + os.sep)):
            return False
        try:
            return stat.S_ISREG(os.stat(real).st_mode)
        except OSError:
            return False

    def folder(name: str) -> bool:
        p = raw_dir / name
        return p.is_dir() and os.path.realpath(p).startswith(root.rstrip(os.sep) + os.sep)

    out = [p for p in (raw_dir / "episode.yaml", raw_dir / "log.mcap") if ok(p)]
    if folder("log"):
        out += [p for p in (raw_dir / "log").iterdir() if ok(p)]
    if folder("scans"):
        out += [p for p in (raw_dir / "scans").glob("*.ply") if ok(p)]
    if folder("gelsight"):
        out += [p for p in (raw_dir / "gelsight").glob("*") if p.suffix in (".mp4", ".csv") and ok(p)]
    # object and environment meshes (docs/raw-format.md, "Meshes")
    if folder("meshes"):
        out += [p for p in (raw_dir / "meshes").glob("*.ply") if ok(p)]
    # FEM outputs of simulated presses (kind fem_press, docs/ndcf.md)
    if folder("fem"):
        out += [p for p in (raw_dir / "fem").rglob("*") if ok(p)]
    return sorted(out, key=lambda p: p.relative_to(raw_dir).as_posix())


def resolve_config(config: dict | None) -> dict:
    """DEFAULT_CONFIG updated with ``config``; unknown keys are an error (typos)."""
    config = dict(config or {})
    check_keys(config, DEFAULT_CONFIG, what="ingest config")
    out = {**DEFAULT_CONFIG, **config}
    if isinstance(out["image_chunk"], bool) or not isinstance(out["image_chunk"], int) or out["image_chunk"] < 1:
        raise ContactkitError(f"ingest config image_chunk must be a positive integer, got {out['image_chunk']!r}")
    if out["image_codec"] not in IMAGE_CODECS:
        raise ContactkitError(f"ingest config image_codec must be one of {', '.join(IMAGE_CODECS)}, "
                              f"got {out['image_codec']!r}")
    for key in ("image_batch_mb", "pose_tolerance_ms"):
        value = out[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
            raise ContactkitError(f"ingest config {key} must be a positive number, got {value!r}")
    if not isinstance(out["budget"], (dict, ReadBudget)) and out["budget"] is not None:
        raise ContactkitError(f"ingest config budget must be a mapping of read-budget limits, got {out['budget']!r}")
    budget = ReadBudget.from_config(out["budget"])  # validates the keys and values
    out["budget"] = {k: v for k, v in budget.as_dict().items() if v != getattr(DEFAULT_BUDGET, k)}
    return out


def ingest_episode(raw_dir: Path, dest: Path, config: dict,
                   input_sha256: dict[str, str] | None = None) -> dict:
    """Write one raw episode as a fresh zarr v3 group at ``dest``.

    raw_dir: the raw episode directory (docs/raw-format.md).
    dest: where the group is created (must not exist); the runner renames
    it to ``<out>/episodes.zarr/<episode_id>`` afterwards. Nothing else is
    written. On failure ``dest`` is removed.
    config: see DEFAULT_CONFIG.
    input_sha256: sha256 of the raw inputs by their path inside ``raw_dir``,
    when the caller has already hashed them (the runner does, to key the
    unit); files missing from it are hashed here.

    Returns ``{"episode_id", "kind", "streams": {group: samples},
    "dropped_nonfinite": {group: points}, "bytes_read"}``.
    Raises EpisodeError for bad input (one line: file, stream, problem).
    """
    import zarr

    raw_dir, dest = Path(raw_dir), Path(dest)
    cfg = resolve_config(config)
    budget = ReadBudget.from_config(cfg["budget"])
    meta = load_episode_meta(raw_dir, budget)
    if meta["kind"] not in _INGESTERS:
        raise EpisodeError(f"episode.yaml: kind {meta['kind']!r} has no ingester (known: {ingesters()})")
    fn = _INGESTERS.get(meta["kind"])
    inputs = raw_inputs(raw_dir)
    provenance = {
        "inputs": {rel: (input_sha256 or {}).get(rel) or sha256_episode_file(p, raw_dir)
                   for p, rel in ((p, p.relative_to(raw_dir).as_posix()) for p in inputs)},
        "contactkit": contactkit.__version__,
        "config": cfg,
    }
    if dest.exists():
        raise ContactkitError(f"{dest} already exists; ingest writes a fresh group")
    group = zarr.open_group(dest, mode="w-", zarr_format=3, attributes={
        "schema_version": SCHEMA_VERSION, "episode": meta, "provenance": provenance})
    try:
        ctx = IngestContext(raw_dir, meta, group, cfg, budget)
        fn(ctx)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return {
        "episode_id": meta["episode_id"],
        "kind": meta["kind"],
        "streams": dict(sorted(ctx.counts.items())),
        "dropped_nonfinite": dict(sorted(ctx.dropped.items())),
        "bytes_read": int(sum(p.stat().st_size for p in inputs)),
    }


# ---------------------------------------------------------------------------
# Names that moved to .ingest_robot with the robot ingester, still importable from here

_MOVED_TO_ROBOT = frozenset({
    "ingest_robot", "_RobotIngest", "_Budget", "_Sink", "_RaggedSink", "_pose_matrix",
    "_STREAM_TYPES", "_CAMERA_TOPIC", "_GELSIGHT_TOPIC", "_IMAGE_TYPES", "_POINTS_CHUNK", "_T_CHUNK",
})


def __getattr__(name: str) -> Any:
    if name in _MOVED_TO_ROBOT:
        from contactkit.pipeline import ingest_robot

        return getattr(ingest_robot, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
