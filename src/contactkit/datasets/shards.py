"""The deterministic webdataset shard writer: staging, packing, manifest.

Shards are written in two steps so that the expensive part runs per episode
in parallel and the serial part is plain I/O:

1. ``stage_episode_samples`` (a *map* stage, one episode): validates each
   sample against its kind, encodes every field to the exact bytes its tar
   member will hold (``.npy``, ``.png`` or ``.jpg``) and appends them to one
   file per field in a staging directory, streaming (one sample in memory).
2. ``pack_shards`` (a *reduce* stage, all episodes): assigns each episode to a
   split by its group key, copies the staged bytes into
   ``shards/<split>/shard-%06d.tar`` in (episode, step) order with
   ``webdataset.TarWriter`` and fixed tar headers, computes ``stats.json`` over
   the train split and writes ``manifest.json``. It streams one staged episode
   at a time.

The same staged inputs give byte-identical tars, ``manifest.json`` and
``stats.json`` on any machine: samples are ordered by episode id, not by the
order of the inputs; every tar header has mtime 0, uid/gid 0, empty user and
group names and mode 0644; the manifest holds no wall-clock time, host name or
absolute path. PNG/JPEG bytes come from OpenCV's encoder at fixed settings,
so image shards are reproducible for a given OpenCV build.

Staging directory layout (private to this module; ``STAGE_FORMAT`` versions it)::

    <dest>/episode.json          {"format", "kind", "kind_version", "episode_id",
                                  "group_key", "samples", "fields": {name: encoding}}
    <dest>/<field>.bin           the members' bytes, concatenated over steps
    <dest>/<field>.offsets.npy   int64 (samples + 1,): step s is bin[o[s]:o[s+1]]

The published layout is ``docs/data-layout.md`` (Shards).
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from contactkit.datasets.kinds import DatasetKind, Field, validate_sample
from contactkit.datasets.splits import assign_split, resolve_split_config
from contactkit.datasets.stats import DatasetStats
from contactkit.errors import ContactkitError, EpisodeError, SchemaError

__all__ = [
    "MANIFEST_SCHEMA_VERSION",
    "stage_episode_samples",
    "pack_shards",
    "read_manifest",
    "read_manifest_entry",
    "manifest_hash",
    "empty_split_warning",
    "sample_key",
    "encode_field",
    "decode_member",
]

MANIFEST_SCHEMA_VERSION = 1
STAGE_FORMAT = 1
SHARD_NAME = "shard-{:06d}.tar"

_EPISODE_ID = re.compile(r"^[A-Za-z0-9_-]+$")
# USTAR stores member names of up to 100 bytes without a '/' to split at.
_MAX_MEMBER_NAME = 100
_TAR_BLOCK = 512
# Fixed encoder settings: part of what makes image shards reproducible.
_PNG_PARAMS = (16, 3)  # cv2.IMWRITE_PNG_COMPRESSION, level 3
_JPG_PARAMS = (1, 95)  # cv2.IMWRITE_JPEG_QUALITY, 95


def sample_key(episode_id: str, step: int) -> str:
    """The webdataset key of a sample: ``<episode_id>__<step:06d>``, ``step`` counting the episode's samples."""
    return f"{episode_id}__{step:06d}"


def encode_field(f: Field, value: np.ndarray) -> bytes:
    """The bytes of ``value``'s tar member for field ``f`` (``.npy``/``.png``/``.jpg``)."""
    if f.encoding == "npy":
        buf = io.BytesIO()
        # C order always: np.save would record a Fortran-ordered input as such,
        # and equal arrays must give equal bytes.
        np.save(buf, np.asarray(value, order="C"), allow_pickle=False)
        return buf.getvalue()
    import cv2

    image = value if value.ndim == 2 else cv2.cvtColor(value, cv2.COLOR_RGB2BGR)
    ext, params = (".png", _PNG_PARAMS) if f.encoding == "png" else (".jpg", _JPG_PARAMS)
    ok, buf = cv2.imencode(ext, image, list(params))
    if not ok:  # pragma: no cover - cv2 fails only on unsupported input
        raise SchemaError(f"field {f.name!r}: OpenCV could not encode a {value.shape} image as {ext}")
    return buf.tobytes()


def decode_member(encoding: str, data: bytes) -> np.ndarray:
    """Inverse of ``encode_field``: ``.npy`` via numpy (no pickles), images via cv2 to RGB."""
    if encoding == "npy":
        return np.load(io.BytesIO(data), allow_pickle=False)
    import cv2

    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ContactkitError(f"could not decode a {encoding} member of {len(data)} bytes")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image


# ---------------------------------------------------------------- staging


def stage_episode_samples(
    kind: DatasetKind,
    episode_id: str,
    group_key_value: str,
    samples: Iterable[Mapping[str, Any]],
    dest: str | Path,
    holdout_key_value: str | None = None,
) -> int:
    """Validate and stage one episode's samples for ``pack_shards``.

    Args:
        kind: the dataset kind the samples follow.
        episode_id: ``[A-Za-z0-9_-]+``; samples get keys ``<episode_id>__<step:06d>``
            with ``step`` their position in ``samples``.
        group_key_value: the value of ``kind.group_key`` for this episode
            (the episode id itself, or e.g. its tool id); splits hash it.
        samples: field name -> numpy array per step; consumed once, streaming.
        holdout_key_value: the episode's value of ``split.holdout_by`` when
            that differs from the group key (e.g. its tool); None: the group key.
        dest: staging directory. Created if missing, must be empty otherwise;
            nothing is written outside it (the runner renames it into place).

    Returns:
        the number of samples staged (0 is allowed: the episode adds nothing).

    Raises:
        EpisodeError: bad episode id, or non-finite values in a float field
            (bad data: the runner quarantines the episode).
        SchemaError: a sample does not match the kind (a builder bug: names
            the field, episode and step).
    """
    if not isinstance(episode_id, str) or not _EPISODE_ID.match(episode_id):
        raise EpisodeError(f"episode id {episode_id!r} must match [A-Za-z0-9_-]+")
    longest = max(len(f"{f.name}.{f.encoding}") for f in kind.fields)
    if len(sample_key(episode_id, 0)) + 1 + longest > _MAX_MEMBER_NAME:
        raise EpisodeError(
            f"episode id {episode_id!r} is too long for a tar member name (max {_MAX_MEMBER_NAME} bytes "
            f"with the key suffix and field name): shorten it"
        )
    if not isinstance(group_key_value, str) or not group_key_value:
        raise SchemaError(f"episode {episode_id}: group key {kind.group_key!r} must be a non-empty string")
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    if any(dest.iterdir()):
        raise ContactkitError(f"{dest}: staging directory is not empty; stage into a fresh directory")

    offsets: dict[str, list[int]] = {f.name: [0] for f in kind.fields}
    handles = {f.name: open(dest / f"{f.name}.bin", "wb") for f in kind.fields}
    count = 0
    try:
        for step, sample in enumerate(samples):
            try:
                validate_sample(kind, sample)
            except SchemaError as exc:
                raise SchemaError(f"episode {episode_id} step {step}: {exc}") from exc
            for f in kind.fields:
                value = sample[f.name]
                if value.dtype.kind == "f" and not np.all(np.isfinite(value) | (f.nan_missing & np.isnan(value))):
                    raise EpisodeError(
                        f"episode {episode_id} step {step}: field {f.name!r} has non-finite values"
                    )
                data = encode_field(f, np.asarray(value))
                handles[f.name].write(data)
                offsets[f.name].append(offsets[f.name][-1] + len(data))
            count += 1
    finally:
        for handle in handles.values():
            handle.close()
    for f in kind.fields:
        np.save(dest / f"{f.name}.offsets.npy", np.asarray(offsets[f.name], np.int64))
    meta = {
        "format": STAGE_FORMAT,
        "kind": kind.name,
        "kind_version": kind.version,
        "episode_id": episode_id,
        "group_key": group_key_value,
        "holdout_key": group_key_value if holdout_key_value is None else str(holdout_key_value),
        "samples": count,
        "fields": {f.name: f.encoding for f in kind.fields},
    }
    (dest / "episode.json").write_text(json.dumps(meta, indent=2) + "\n")
    return count


class _StagedEpisode:
    """A staged episode directory, opened for reading one sample at a time."""

    def __init__(self, path: Path, kind: DatasetKind) -> None:
        self.path = Path(path)
        meta_path = self.path / "episode.json"
        if not meta_path.is_file():
            raise ContactkitError(f"{self.path}: not a staged episode (no episode.json)")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != STAGE_FORMAT:
            raise ContactkitError(
                f"{self.path}: staging format {meta.get('format')!r}, expected {STAGE_FORMAT}; re-stage it"
            )
        if (meta["kind"], meta["kind_version"]) != (kind.name, kind.version):
            raise ContactkitError(
                f"{self.path}: staged for kind {meta['kind']} v{meta['kind_version']}, "
                f"packing {kind.name} v{kind.version}; re-stage it"
            )
        want = {f.name: f.encoding for f in kind.fields}
        if meta["fields"] != want:
            raise ContactkitError(f"{self.path}: staged fields {meta['fields']} differ from the kind's {want}")
        self.kind = kind
        self.episode_id: str = meta["episode_id"]
        self.group_key: str = meta["group_key"]
        self.holdout_key: str = meta.get("holdout_key", self.group_key)
        self.samples: int = int(meta["samples"])

    def iter_members(self) -> Iterator[tuple[int, dict[str, bytes]]]:
        """(step, {"<field>.<encoding>": bytes}) in step order, one step in memory."""
        offsets = {f.name: np.load(self.path / f"{f.name}.offsets.npy") for f in self.kind.fields}
        for f in self.kind.fields:
            if offsets[f.name].shape != (self.samples + 1,):
                raise ContactkitError(f"{self.path}: {f.name}.offsets.npy does not match {self.samples} samples")
        handles = {f.name: open(self.path / f"{f.name}.bin", "rb") for f in self.kind.fields}
        try:
            for step in range(self.samples):
                members = {}
                for f in self.kind.fields:
                    o = offsets[f.name]
                    size = int(o[step + 1] - o[step])
                    data = handles[f.name].read(size)
                    if len(data) != size:
                        raise ContactkitError(f"{self.path}: {f.name}.bin is truncated; re-stage it")
                    members[f"{f.name}.{f.encoding}"] = data
                yield step, members
        finally:
            for handle in handles.values():
                handle.close()


# ---------------------------------------------------------------- packing


class _HashingFile:
    """A write-only file that also feeds a sha256, so a shard is hashed as it is written."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "wb")
        self.sha256 = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes) -> int:
        self.sha256.update(data)
        self.size += len(data)
        return self._file.write(data)

    def close(self) -> None:
        self._file.close()


class _ShardSink:
    """Writes one split's samples into numbered tars, rolling over at the limits."""

    def __init__(self, split_dir: Path, max_samples: int, max_bytes: int) -> None:
        self.split_dir = split_dir
        self.max_samples = max_samples
        self.max_bytes = max_bytes
        self.shards: list[dict[str, Any]] = []
        self._writer = None
        self._file: _HashingFile | None = None
        self._samples = 0
        self._bytes = 0

    def write(self, key: str, members: dict[str, bytes]) -> None:
        # Tar bytes of the sample: a 512-byte header per member plus its data
        # padded to whole blocks.
        size = sum(_TAR_BLOCK + -(-len(v) // _TAR_BLOCK) * _TAR_BLOCK for v in members.values())
        if self._writer is not None and (
            self._samples >= self.max_samples or self._bytes + size > self.max_bytes
        ):
            self._close()
        if self._writer is None:
            self._open()
        self._writer.write({"__key__": key, **members})
        self._samples += 1
        self._bytes += size

    def _open(self) -> None:
        import webdataset as wds

        name = SHARD_NAME.format(len(self.shards))
        self._file = _HashingFile(self.split_dir / name)
        # Fixed header fields (LIBRARIES.md: TarWriter stamps the wall clock
        # unless mtime is given); uid/gid stay TarInfo's default 0.
        self._writer = wds.TarWriter(
            self._file, user="", group="", mode=0o644, mtime=0, encoder=False, compress=False
        )
        self.shards.append({"name": name})
        self._samples = 0
        self._bytes = 0

    def _close(self) -> None:
        self._writer.close()
        self._file.close()
        self.shards[-1].update(
            {"samples": self._samples, "bytes": self._file.size, "sha256": self._file.sha256.hexdigest()}
        )
        self._writer = None
        self._file = None

    def finish(self) -> list[dict[str, Any]]:
        if self._writer is not None:
            self._close()
        return self.shards


def _dump_json(obj: Any) -> bytes:
    # One fixed serialisation: key order as built, ASCII only, no NaN.
    return (json.dumps(obj, indent=2, ensure_ascii=True, allow_nan=False) + "\n").encode("ascii")


def _check_provenance(provenance: Mapping[str, Any] | None) -> dict:
    from contactkit import __version__

    prov = json.loads(json.dumps(dict(provenance or {}), allow_nan=False))
    prov.setdefault("inputs", {})
    prov.setdefault("contactkit", __version__)
    prov.setdefault("config", {})
    for path in prov["inputs"]:
        if Path(path).is_absolute():
            raise ContactkitError(
                f"provenance input {path!r} is an absolute path; record paths relative to the job's input root"
            )
    return prov


def pack_shards(
    kind: DatasetKind,
    staged: list[str | Path],
    out_dir: str | Path,
    split_cfg: Mapping[str, Any] | None = None,
    max_samples_per_shard: int = 1000,
    max_shard_bytes: int = 256 * 2**20,
    provenance: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Pack staged episodes into ``out_dir/{manifest.json, stats.json, shards/<split>/*.tar}``.

    Args:
        kind: the dataset kind the episodes were staged for.
        staged: staging directories from ``stage_episode_samples`` (any order:
            samples are written in episode-id order).
        out_dir: the dataset directory; created if missing, must be empty.
        split_cfg: ``{"by", "fractions", "holdout", "seed"}``, defaults in
            ``splits.resolve_split_config``; ``by`` (default ``kind.group_key``)
            names what the staged group-key values are, for the manifest.
        max_samples_per_shard: a shard holds at most this many samples.
        max_shard_bytes: a shard closes before the sample that would take its
            members past this many bytes (a bigger single sample gets a shard
            of its own).
        provenance: ``{"inputs": {relative path: sha256}, "contactkit": version,
            "config": resolved config}``, recorded as given (missing keys are
            filled with ``{}`` and this contactkit's version).

    Returns:
        the manifest, as written to ``manifest.json``.
    """
    if max_samples_per_shard < 1 or max_shard_bytes < 1:
        raise ContactkitError("max_samples_per_shard and max_shard_bytes must be >= 1")
    split = resolve_split_config(split_cfg, default_by=kind.group_key)
    prov = _check_provenance(provenance)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if any(out_dir.iterdir()):
        raise ContactkitError(f"{out_dir}: output directory is not empty; pack into a fresh directory")

    episodes = [_StagedEpisode(Path(p), kind) for p in staged]
    episodes.sort(key=lambda e: e.episode_id)
    for a, b in zip(episodes, episodes[1:]):
        if a.episode_id == b.episode_id:
            raise ContactkitError(f"episode {a.episode_id} is staged twice ({a.path}, {b.path})")

    split_names = list(split["fractions"]) + [s for s in split["holdout"] if s not in split["fractions"]]
    by_split: dict[str, list[_StagedEpisode]] = {s: [] for s in split_names}
    for ep in episodes:
        name = assign_split(ep.group_key, split["fractions"], split["seed"], split["holdout"],
                            holdout_key=ep.holdout_key)
        by_split[name].append(ep)

    stats = DatasetStats(kind, "train")
    needed = set(stats.needed)
    encodings = {f"{f.name}.{f.encoding}": (f.name, f.encoding) for f in kind.fields if f.name in needed}
    splits_json: dict[str, Any] = {}
    for name in split_names:
        split_dir = out_dir / "shards" / name
        split_dir.mkdir(parents=True)
        sink = _ShardSink(split_dir, max_samples_per_shard, max_shard_bytes)
        n_samples = n_episodes = 0
        for ep in by_split[name]:
            n_episodes += ep.samples > 0
            for step, members in ep.iter_members():
                sink.write(sample_key(ep.episode_id, step), members)
                n_samples += 1
                if name == "train":
                    stats.update({f: decode_member(enc, members[m]) for m, (f, enc) in encodings.items()})
        splits_json[name] = {"samples": n_samples, "episodes": n_episodes, "shards": sink.finish()}

    manifest = {
        "schema_version": MANIFEST_SCHEMA_VERSION,
        "kind": kind.name,
        "kind_version": kind.version,
        "fields": kind.fields_json(),
        "splits": splits_json,
        "split": split,
        "provenance": prov,
    }
    (out_dir / "stats.json").write_bytes(_dump_json(stats.result()))
    (out_dir / "manifest.json").write_bytes(_dump_json(manifest))
    return manifest


def read_manifest(dataset_dir: str | Path) -> dict[str, Any]:
    """Read ``<dataset_dir>/manifest.json``; ContactkitError if missing or of another schema."""
    path = Path(dataset_dir) / "manifest.json"
    if not path.is_file():
        raise ContactkitError(f"{path}: no manifest.json; is this a dataset directory written by pack_shards?")
    manifest = json.loads(path.read_text())
    if manifest.get("schema_version") != MANIFEST_SCHEMA_VERSION:
        raise ContactkitError(
            f"{path}: manifest schema_version {manifest.get('schema_version')!r}, "
            f"this contactkit reads {MANIFEST_SCHEMA_VERSION}"
        )
    return manifest


def read_manifest_entry(dataset_dir: str | Path, table) -> tuple[dict[str, Any], Any]:
    """The manifest of ``dataset_dir`` and ``table``'s entry for its kind (a
    :class:`contactkit.registry.Table` by dataset kind); an unknown kind's error names the dataset."""
    manifest = read_manifest(dataset_dir)
    try:
        return manifest, table.get(manifest.get("kind"))
    except ContactkitError as exc:
        raise ContactkitError(f"{dataset_dir}: {exc}") from None


def manifest_hash(dataset_dir: str | Path) -> str:
    """sha256 (hex) of ``manifest.json``'s bytes: the data manifest hash checkpoints record."""
    path = Path(dataset_dir) / "manifest.json"
    if not path.is_file():
        raise ContactkitError(f"{path}: no manifest.json to hash")
    return hashlib.sha256(path.read_bytes()).hexdigest()


#: Splits that evaluation and checkpoint selection read: an empty one is worth a warning at pack time.
EVAL_SPLITS = ("val", "test")


def _flow(mapping: Mapping[str, float]) -> str:
    return "{" + ", ".join(f"{k}: {v:g}" for k, v in mapping.items()) + "}"


def empty_split_warning(manifest: Mapping[str, Any], setting: str = "split.fractions") -> str | None:
    """One line saying which of ``val``/``test`` came out empty and what to change; None if neither.

    A split whose fraction is 0 was left empty on purpose and is not reported; holdout
    splits are not either (their groups are named). ``setting`` is the override
    that sets the fractions (e.g. ``samples.split.fractions`` for a pipeline job).
    Reads the manifest only: nothing is written.
    """
    split = manifest.get("split") or {}
    fractions = {str(k): float(v) for k, v in (split.get("fractions") or {}).items()}
    splits = manifest.get("splits") or {}
    empty = [name for name in EVAL_SPLITS
             if fractions.get(name, 0.0) > 0 and name in splits and not splits[name].get("samples")]
    if not empty:
        return None
    episodes = sum(int(s.get("episodes", 0)) for s in splits.values())
    by = split.get("by", "episode_id")
    suggested = dict(fractions)
    for name in empty:
        suggested[name] = max(suggested[name], 0.2)
    if "train" in suggested:
        suggested["train"] = round(max(0.0, 1.0 - sum(v for k, v in suggested.items() if k != "train")), 6)
    what = f"split {empty[0]} is" if len(empty) == 1 else f"splits {' and '.join(empty)} are"
    unit = "episodes" if by == "episode_id" else f"distinct {by} values"
    return (f"{what} empty: {episodes} episode(s) split by {by} with fractions {_flow(fractions)}; "
            f"record more {unit}, or give {' and '.join(empty)} a larger share, "
            f"e.g. {setting}='{_flow(suggested)}'")
