"""The platform's stages: ingest, sync, label, samples and pack.

A job config lists stage names in order (``stages: [ingest, samples, pack]``)
and gives each one its section of the config under the same name. Every stage
a job may name, here or in another module (the FEM generation in ``sim/``, the
ndcf and shear stages), is declared in :data:`contactkit.catalog.STAGES`; its
module registers the class with :func:`register_stage` when imported.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

from contactkit.config import write_json_atomic
from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.runner import REDUCE_UNIT, RunContext, Stage, Unit, sha256_file
from contactkit.catalog import LABELERS, SAMPLE_BUILDERS, STAGES

EPISODE_ID = re.compile(r"^[A-Za-z0-9_-]+$")

log = logging.getLogger("contactkit.pipeline")



def register_stage(cls: type[Stage]) -> type[Stage]:
    """Class decorator: register ``cls`` under ``cls.name`` in :data:`~contactkit.catalog.STAGES`."""
    return STAGES.register(cls.name, cls)


def build_stages(config: dict) -> list[Stage]:
    """Instantiate the stages a job config lists, each with its own section."""
    names = config.get("stages") or []
    if not names:
        raise ContactkitError("job config lists no stages")
    out = []
    for name in names:
        # Stage names may carry a suffix to run a stage twice: "samples@cd".
        base = name.split("@")[0]
        stage = STAGES.get(base)(dict(config.get(name) or {}))
        stage.name = name
        out.append(stage)
    return out


# --------------------------------------------------------------------------- hashing


class HashCache:
    """sha256 of raw files, cached by (size, mtime_ns) so re-runs don't re-read logs."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self.data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            self.data = {}
        self.dirty = False

    def __call__(self, file: Path) -> str:
        st = file.stat()
        k = str(file.resolve())
        sig = [st.st_size, st.st_mtime_ns]
        hit = self.data.get(k)
        if hit and hit[0] == sig:
            return hit[1]
        digest = sha256_file(file)
        self.data[k] = [sig, digest]
        self.dirty = True
        return digest

    def save(self) -> None:
        if self.dirty:
            write_json_atomic(self.path, self.data, indent=None, sort_keys=False, default=None)


def upstream_units(ctx: RunContext, upstream: str) -> list[tuple[str, str]]:
    """(unit id, commit key) of the upstream stage's units committed and planned now."""
    plan_file = ctx.state / "plan" / f"{upstream}.json"
    planned = set(json.loads(plan_file.read_text())) if plan_file.exists() else None
    recs = ctx.committed_units(upstream)
    return sorted((uid, rec["key"]) for uid, rec in recs.items()
                  if planned is None or uid in planned)


# --------------------------------------------------------------------------- ingest


@register_stage
class IngestStage(Stage):
    """Raw episode directory → one group of ``<out>/episodes.zarr`` (map)."""

    name = "ingest"
    version = "1"
    kind = "map"

    def units(self, ctx: RunContext) -> list[Unit]:
        from contactkit.pipeline.ingest import raw_inputs, warm_ingesters

        if ctx.raw is None:
            raise ContactkitError("raw=DIR is required: the folder of raw episode directories")
        if not ctx.raw.is_dir():
            raise ContactkitError(f"raw={ctx.raw}: no such directory")
        cache = HashCache(ctx.state / "hash-cache.json")
        units = []
        for d in sorted(p for p in ctx.raw.iterdir() if p.is_dir() and not p.name.startswith(".")):
            try:
                files = raw_inputs(d)
                inputs = tuple((str(f.relative_to(ctx.raw)), cache(f)) for f in files)
            except (OSError, EpisodeError) as exc:
                # Hashing failed (unreadable file): let execute() report it.
                inputs = (("unreadable", f"{type(exc).__name__}:{exc}"),)
            units.append(Unit(id=d.name, inputs=inputs, payload=str(d)))
        cache.save()
        self._ensure_root(ctx.out / "episodes.zarr")
        # Imports the workers would each repeat (the local executor forks one per episode) happen once here.
        warm_ingesters([Path(u.payload) for u in units])
        return units

    @staticmethod
    def _ensure_root(path: Path) -> None:
        if not (path / "zarr.json").exists():
            import zarr

            zarr.open_group(path, mode="a", zarr_format=3, attributes={"schema_version": 1})

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.out / "episodes.zarr" / unit.id

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        from contactkit.pipeline.ingest import ingest_episode

        if not EPISODE_ID.match(unit.id):
            raise EpisodeError(f"{unit.id}: episode directory names must match [A-Za-z0-9_-]+")
        # The unit's inputs are the raw files' sha256s, hashed once in the driver.
        prefix = f"{unit.id}/"
        hashes = {k[len(prefix):]: v for k, v in unit.inputs if k.startswith(prefix)}
        return ingest_episode(Path(unit.payload), tmp, self.config, input_sha256=hashes)


@register_stage
class SyncStage(Stage):
    """Resample chosen streams onto a reference clock (map, after ingest)."""

    name = "sync"
    version = "1"
    kind = "map"

    def units(self, ctx: RunContext) -> list[Unit]:
        up = self.config.get("after", "ingest")
        return [Unit(id=uid, inputs=((up, key),)) for uid, key in upstream_units(ctx, up)]

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        ref = self.config.get("reference", "ee_command")
        return ctx.out / "episodes.zarr" / unit.id / f"sync_{ref}"

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        from contactkit.pipeline.sync import sync_episode

        return sync_episode(ctx.out / "episodes.zarr" / unit.id, tmp,
                            reference=self.config.get("reference", "ee_command"),
                            streams=list(self.config.get("streams", ["wrench", "ee_pose"])),
                            tolerance_ns=int(float(self.config.get("tolerance_ms", 20)) * 1e6))


# --------------------------------------------------------------------------- shards


def _kind_name(config: dict) -> str:
    kind = config.get("kind")
    if not kind:
        raise ContactkitError("the samples/pack stages need kind=<dataset kind>")
    return str(kind)


@register_stage
class SamplesStage(Stage):
    """Episode (+ labels) → the episode's samples of one dataset kind, staged (map)."""

    name = "samples"
    kind = "map"

    @property
    def version(self) -> str:
        """The stage's own version and the dataset kind's: bumping a kind (a new field, say) restages
        its samples on the next run instead of skipping them as done."""
        from contactkit.datasets.kinds import get_kind

        kind = _kind_name(self.config)
        return f"1+{kind}.v{get_kind(kind).version}"

    def units(self, ctx: RunContext) -> list[Unit]:
        from contactkit.datasets.kinds import get_kind

        get_kind(_kind_name(self.config))  # fail early on an unknown kind
        ups = self.config.get("after", ["ingest"])
        ups = [ups] if isinstance(ups, str) else list(ups)
        # An episode is ready when every upstream stage committed it.
        per_stage = [dict(upstream_units(ctx, u)) for u in ups]
        ready = set(per_stage[0]).intersection(*per_stage[1:]) if per_stage else set()
        return [Unit(id=uid, inputs=tuple((u, d[uid]) for u, d in zip(ups, per_stage)))
                for uid in sorted(ready)]

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.state / "staging" / _kind_name(self.config) / unit.id

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        import zarr

        from contactkit.datasets.kinds import get_kind
        from contactkit.datasets.shards import stage_episode_samples

        kind = get_kind(_kind_name(self.config))
        group = zarr.open_group(ctx.out / "episodes.zarr" / unit.id, mode="r")
        labels_path = ctx.out / "labels.zarr" / unit.id
        labels = zarr.open_group(labels_path, mode="r") if labels_path.exists() else None
        split = self.config.get("split") or {}
        by = split.get("by", kind.group_key)
        meta = dict(group.attrs.get("episode", {}))

        def value(key: str) -> str:
            v = unit.id if key == "episode_id" else meta.get(key)
            if v is None:
                raise EpisodeError(f"{unit.id}: episode.yaml has no {key!r} to split by")
            return str(v)

        samples = SAMPLE_BUILDERS.get(kind.name)(group, labels, self.config)
        n = stage_episode_samples(kind, unit.id, value(by), samples, tmp,
                                  holdout_key_value=value(split.get("holdout_by") or by))
        return {"samples": n}


def provenance_config(config: dict) -> dict:
    """The job config without execution settings or machine paths.

    Provenance must not depend on where or how a job ran, so the same inputs
    give the same manifest with ``executor=local`` and ``executor=ray``.
    """
    drop = {"executor", "workers", "worker_memory_mb", "ray", "strict", "retry_quarantined", "raw", "out", "verbose"}
    return {k: v for k, v in config.items() if k not in drop}


@register_stage
class PackStage(Stage):
    """All staged samples → ``<out>/datasets/<kind>`` shards, manifest, stats (reduce)."""

    name = "pack"
    version = "1"
    kind = "reduce"

    def units(self, ctx: RunContext) -> list[Unit]:
        up = self.config.get("after", "samples")
        ups = upstream_units(ctx, up)
        if not ups:
            return []
        return [Unit(id=REDUCE_UNIT, inputs=tuple(ups),
                     payload={"config": provenance_config(ctx.config)})]

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.out / "datasets" / _kind_name(self.config)

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        from contactkit import __version__
        from contactkit.datasets.kinds import get_kind
        from contactkit.datasets.shards import empty_split_warning, pack_shards

        kind = get_kind(_kind_name(self.config))
        up = self.config.get("after", "samples")
        staged = [ctx.state / "staging" / kind.name / uid for uid, _ in unit.inputs]
        # Raw-file hashes recorded by ingest, keyed by their path inside raw/.
        inputs: dict[str, str] = {}
        for uid, _ in unit.inputs:
            rec_path = ctx.commit_path("ingest", uid)
            if rec_path.exists():
                inputs.update(json.loads(rec_path.read_text()).get("inputs", {}))
        provenance = {"inputs": dict(sorted(inputs.items())), "contactkit": __version__,
                      "config": unit.payload["config"], "upstream": up}
        manifest = pack_shards(kind, staged, tmp,
                               split_cfg=dict(self.config.get("split") or {}),
                               max_samples_per_shard=int(self.config.get("max_samples_per_shard", 1000)),
                               max_shard_bytes=int(self.config.get("max_shard_bytes", 256 << 20)),
                               provenance=provenance)
        warning = empty_split_warning(manifest, self._split_setting(ctx))
        if warning:  # read from the manifest just written: its bytes stay as pack_shards wrote them
            log.warning("%s: warning: %s", self.name, warning)
        return {"splits": {k: v.get("samples") for k, v in manifest.get("splits", {}).items()}}

    def _split_setting(self, ctx: RunContext) -> str:
        """The override that sets this pack's split fractions: the section its ``split`` comes from.

        Job configs point ``pack.split`` at another section's (``${samples.split}``); that section
        is the one to override. Its upstream (``after``) is tried first; for a suffixed upstream
        (``samples@depth``) the shared section of its base name (``samples``) before it, since the
        suffixed sections point their ``split`` there.
        """
        split = self.config.get("split")
        after = self.config.get("after", "samples")
        ups = [after] if isinstance(after, str) else list(after or [])
        shared = [u.split("@")[0] for u in ups if "@" in u and u.split("@")[0] in ctx.config]
        names = shared + ups + list(ctx.config)
        for name in names:
            section = ctx.config.get(name)
            if name != self.name and split and isinstance(section, dict) and section.get("split") == split:
                return f"{name}.split.fractions"
        return f"{self.name}.split.fractions"


# --------------------------------------------------------------------------- labels

#: The labelers (:data:`contactkit.catalog.LABELERS`) are ``function(episode_group, dest, config) -> dict``;
#: a labeler's module is imported when the label stage runs.


def ensure_group(path: Path, attributes: dict | None = None) -> None:
    """Create the zarr v3 group at ``path`` (with ``attributes``) unless it exists."""
    if not (path / "zarr.json").exists():
        import zarr

        zarr.open_group(path, mode="a", zarr_format=3, attributes=attributes or {})


class EpisodeLabelStage(Stage):
    """Base of the per-episode label stages: an ingested episode → ``<out>/labels.zarr/<episode>/<label>``
    (map), after ``after`` (default ingest), with the stage's settings under ``params``.

    A subclass sets ``name``, ``label`` (the group name) and ``params`` (its typed settings, whose
    ``from_mapping`` fails a bad config before any unit runs) and implements :meth:`label_episode`.
    """

    version = "1"
    kind = "map"
    label: str = ""
    params: Any = None

    def label_name(self) -> str:
        return self.label

    def check(self) -> None:
        """Fail the job early on bad settings (before any unit runs)."""
        if self.params is not None:
            self.params.from_mapping(self.config.get("params"))

    def label_episode(self, group, dest: Path) -> dict:
        raise NotImplementedError

    def units(self, ctx: RunContext) -> list[Unit]:
        self.check()
        ensure_group(ctx.out / "labels.zarr", {"schema_version": 1})
        up = self.config.get("after", "ingest")
        return [Unit(id=uid, inputs=((up, key),)) for uid, key in upstream_units(ctx, up)]

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.out / "labels.zarr" / unit.id / self.label_name()

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        import zarr

        group = zarr.open_group(ctx.out / "episodes.zarr" / unit.id, mode="r")
        ensure_group(ctx.out / "labels.zarr" / unit.id)
        return self.label_episode(group, tmp)


@register_stage
class LabelStage(EpisodeLabelStage):
    """Run one labeler per episode → ``<out>/labels.zarr/<episode>/<label>`` (map).

    Config: ``labeler`` (a name in :data:`LABELERS`), ``label`` (the group name,
    default the labeler's name), ``after`` (default ingest), and the labeler's
    own settings under ``params``.
    """

    name = "label"

    def label_name(self) -> str:
        return str(self.config.get("label") or self.config.get("labeler"))

    def check(self) -> None:
        labeler = self.config.get("labeler")
        if labeler not in LABELERS:  # checked without importing the labeler (execute does)
            LABELERS.get(labeler)  # ContactkitError naming the known labelers

    def label_episode(self, group, dest: Path) -> dict:
        fn = LABELERS.get(self.config["labeler"])
        return fn(group, dest, dict(self.config.get("params") or {}))
