"""Pipeline stages of the TaVLA job (thesis chapter VII): shear, shear_p95, annotate, pack_shear.

``configs/pipeline/shear.yaml`` runs

    ingest -> shear@left, shear@right (map) -> shear_p95 (reduce) -> annotate (map) -> pack_shear (reduce)

- ``shear`` (map, once per side: the stage-name suffix or ``side:`` picks
  it) writes ``labels.zarr/<ep>/shear_<side>`` (:func:`contactkit.pipeline.shear.shear_episode`);
- ``shear_p95`` (reduce) writes ``<out>/shear_p95.json``: per task, the 95th
  percentile of the pooled shear magnitudes of both sensors over the train
  split's episodes (7.4.3); the split is the one ``pack_shear`` will use;
- ``annotate`` (map) stages the ``shear`` dataset kind's samples of an
  episode, drawn with its task's p95 (a ``samples`` stage with the p95 as an
  input, so a new p95 re-annotates);
- ``pack_shear`` (reduce) packs the shards like ``pack`` and adds a
  ``shear`` section to ``manifest.json``: p95 and α per task, drawing
  settings, and each episode's task and language instruction (what the
  LeRobot export needs).

The stages are declared in :data:`contactkit.catalog.STAGES`, so a job names them
and :func:`contactkit.pipeline.stages.build_stages` finds this module by itself.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.runner import REDUCE_UNIT, RunContext, Stage, Unit
from contactkit.pipeline.stages import PackStage, SamplesStage, ensure_group, register_stage, upstream_units

__all__ = ["ShearStage", "ShearP95Stage", "AnnotateStage", "ShearPackStage", "P95_FILE",
           "compute_p95", "HIST_BIN_PX"]

P95_FILE = "shear_p95.json"
HIST_BIN_PX = 1e-3  # shear magnitude histogram bin: p95 is exact to a thousandth of a pixel
HIST_MAX_PX = 200.0


def _side(stage: Stage) -> str:
    side = stage.config.get("side") or (stage.name.split("@")[1] if "@" in stage.name else None)
    if side not in ("left", "right"):
        raise ContactkitError(f"stage {stage.name}: name it shear@left / shear@right or set side: left|right")
    return side


@register_stage
class ShearStage(Stage):
    """Tactile video of one sensor -> ``labels.zarr/<ep>/shear_<side>`` (map).

    Config: ``side`` (default the name suffix), ``after`` (default ingest),
    ``params`` (:class:`contactkit.pipeline.shear.ShearConfig` fields).
    """

    name = "shear"
    version = "1"
    kind = "map"

    def units(self, ctx: RunContext) -> list[Unit]:
        from contactkit.pipeline.shear import ShearConfig

        _side(self)
        ShearConfig.from_mapping(self.config.get("params"))  # fail early on a bad config
        ensure_group(ctx.out / "labels.zarr", {"schema_version": 1})
        up = self.config.get("after", "ingest")
        return [Unit(id=uid, inputs=((up, key),)) for uid, key in upstream_units(ctx, up)]

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.out / "labels.zarr" / unit.id / f"shear_{_side(self)}"

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        import zarr

        from contactkit.pipeline.shear import shear_episode

        group = zarr.open_group(ctx.out / "episodes.zarr" / unit.id, mode="r")
        ensure_group(ctx.out / "labels.zarr" / unit.id)
        return shear_episode(group, tmp, _side(self), dict(self.config.get("params") or {}))


def _split_of(ctx: RunContext, uid: str, split_cfg: dict) -> tuple[str, str]:
    """(split name, task) of an ingested episode under the job's split config."""
    import zarr

    from contactkit.datasets.splits import assign_split, resolve_split_config

    split = resolve_split_config(split_cfg)
    meta = dict(zarr.open_group(ctx.out / "episodes.zarr" / uid, mode="r").attrs.get("episode", {}))

    def value(key: str) -> str:
        v = uid if key == "episode_id" else meta.get(key)
        if v is None:
            raise EpisodeError(f"{uid}: episode.yaml has no {key!r} to split by")
        return str(v)

    name = assign_split(value(split["by"]), split["fractions"], split["seed"], split["holdout"],
                        holdout_key=value(split.get("holdout_by") or split["by"]))
    return name, str(meta.get("task", ""))


def compute_p95(magnitude_arrays, quantile: float = 0.95) -> tuple[float, int]:
    """Quantile of shear magnitudes (px) streamed from arrays of any shape, and the number of values.

    A fixed histogram (``HIST_BIN_PX`` bins up to ``HIST_MAX_PX``) keeps
    memory bounded over any number of episodes; the answer is the bin's
    upper edge, so it is never below the true quantile by more than a bin.
    """
    n_bins = int(HIST_MAX_PX / HIST_BIN_PX)
    hist = np.zeros(n_bins, np.int64)
    count = 0
    for m in magnitude_arrays:
        m = np.asarray(m, np.float64).ravel()
        m = m[np.isfinite(m)]
        idx = np.minimum((m / HIST_BIN_PX).astype(np.int64), n_bins - 1)
        hist += np.bincount(idx, minlength=n_bins)
        count += m.size
    if count == 0:
        return float("nan"), 0
    k = int(np.searchsorted(np.cumsum(hist), quantile * count, side="left"))
    return (k + 1) * HIST_BIN_PX, count


@register_stage
class ShearP95Stage(Stage):
    """Per-task 95th-percentile shear magnitude over the train split -> ``<out>/shear_p95.json`` (reduce).

    Config: ``after`` (the shear stages), ``split`` (the job's split config,
    same as the pack stage's), ``quantile`` (0.95), ``train_split``
    ("train"), ``min_px`` (floor, 0.05: a task without shear still draws).
    A task with no train episode falls back to all its episodes (recorded
    as ``"from": "all_splits"``).
    """

    name = "shear_p95"
    version = "1"
    kind = "reduce"

    def _after(self) -> list[str]:
        ups = self.config.get("after", ["shear@left", "shear@right"])
        return [ups] if isinstance(ups, str) else list(ups)

    def units(self, ctx: RunContext) -> list[Unit]:
        per = [dict(upstream_units(ctx, u)) for u in self._after()]
        ready = sorted(set(per[0]).intersection(*per[1:])) if per else []
        if not ready:
            return []
        inputs = tuple((f"{u}/{uid}", d[uid]) for uid in ready for u, d in zip(self._after(), per))
        return [Unit(id=REDUCE_UNIT, inputs=inputs, payload=ready)]

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.out / P95_FILE

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        import zarr

        q = float(self.config.get("quantile", 0.95))
        train = str(self.config.get("train_split", "train"))
        floor = float(self.config.get("min_px", 0.05))
        split_cfg = dict(self.config.get("split") or {})
        sides = [s.split("@")[1] if "@" in s else s for s in self._after()]
        episodes: dict[str, dict] = {}
        for uid in unit.payload:
            split, task = _split_of(ctx, uid, split_cfg)
            episodes[uid] = {"task": task, "split": split}

        def magnitudes(uids):
            for uid in uids:
                labels = zarr.open_group(ctx.out / "labels.zarr" / uid, mode="r")
                for side in sides:
                    yield labels[f"shear_{side}"]["magnitude"][...]

        tasks = {}
        for task in sorted({e["task"] for e in episodes.values()}):
            mine = [u for u, e in episodes.items() if e["task"] == task]
            chosen = [u for u in mine if episodes[u]["split"] == train]
            source = train
            if not chosen:
                chosen, source = mine, "all_splits"
            p95, n = compute_p95(magnitudes(chosen), q)
            tasks[task] = {"p95_px": max(p95, floor) if np.isfinite(p95) else floor, "raw_p95_px": p95,
                           "values": n, "episodes": len(chosen), "from": source}
        doc = {"schema_version": 1, "quantile": q, "split": train, "bin_px": HIST_BIN_PX, "min_px": floor,
               "tasks": tasks, "episodes": episodes}
        tmp.write_text(json.dumps(doc, indent=2, sort_keys=True, allow_nan=False) + "\n")
        return {task: round(v["p95_px"], 4) for task, v in tasks.items()}


def read_p95(out: Path) -> dict:
    path = Path(out) / P95_FILE
    if not path.is_file():
        raise ContactkitError(f"{path}: missing; run the shear_p95 stage before annotate")
    return json.loads(path.read_text())


@register_stage
class AnnotateStage(SamplesStage):
    """Episode + shear labels -> staged ``shear`` samples drawn with the task's p95 (map).

    The ``samples`` stage with the ``shear_p95`` commit as one more input.
    Config: as ``samples`` (``kind: shear``, ``after``, ``split``, the
    kind's settings) plus ``p95_from`` (default ``shear_p95``).
    """

    name = "annotate"
    version = "1"
    kind = "map"

    def units(self, ctx: RunContext) -> list[Unit]:
        p95_stage = self.config.get("p95_from", "shear_p95")
        rec = ctx.committed_units(p95_stage).get(REDUCE_UNIT)
        if rec is None:
            return []
        p95 = read_p95(ctx.out)
        out = []
        for u in super().units(ctx):
            task = p95["episodes"].get(u.id, {}).get("task")
            entry = p95["tasks"].get(task) if task is not None else None
            out.append(Unit(id=u.id, inputs=u.inputs + ((p95_stage, rec["key"]),),
                            payload=None if entry is None else float(entry["p95_px"])))
        return out

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        if unit.payload is None and self.config.get("annotate", True):
            raise EpisodeError(f"{unit.id}: no 95th-percentile shear for its task (it was not in shear_p95)")
        stage = copy.copy(self)
        stage.config = {**self.config, "p95_px": unit.payload}
        return SamplesStage.execute(stage, ctx, unit, tmp)


def _dump_json(obj) -> bytes:
    # The manifest's one serialisation (docs/data-layout.md): 2-space indent, ASCII, no NaN.
    return (json.dumps(obj, indent=2, ensure_ascii=True, allow_nan=False) + "\n").encode("ascii")


@register_stage
class ShearPackStage(PackStage):
    """Annotated samples -> ``<out>/datasets/shear`` with a ``shear`` manifest section (reduce)."""

    name = "pack_shear"
    version = "1"
    kind = "reduce"

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        import zarr

        from contactkit.datasets.shear import SIDES, ShearDataConfig
        from contactkit.pipeline.annotate import AnnotateConfig, scale_for

        info = super().execute(ctx, unit, tmp)
        p95 = read_p95(ctx.out)
        samples_cfg = dict(ctx.config.get(self.config.get("after", "annotate")) or {})
        data_cfg = ShearDataConfig.from_mapping(samples_cfg)
        draw = AnnotateConfig.from_mapping(data_cfg.draw)
        episodes = {}
        for uid, _ in unit.inputs:
            meta = dict(zarr.open_group(ctx.out / "episodes.zarr" / uid, mode="r").attrs.get("episode", {}))
            episodes[uid] = {"task": str(meta.get("task", "")), "language": str(meta.get("language", ""))}
        grid = None
        for uid in episodes:
            lab = ctx.out / "labels.zarr" / uid / f"shear_{SIDES[0]}"
            if lab.exists():
                grid = list(zarr.open_group(lab, mode="r").attrs.get("grid", []))
                break
        section = {
            "quantile": p95["quantile"], "split": p95["split"],
            "p95_px": {t: v["p95_px"] for t, v in p95["tasks"].items()},
            "alpha_m_per_px": {t: scale_for(v["p95_px"], draw) for t, v in p95["tasks"].items()},
            "arrow_length_m": draw.arrow_length_m, "clip_factor": draw.clip_factor,
            "grid": grid, "annotated": bool(data_cfg.annotate),
            "cameras": dict(data_cfg.cameras), "sides": list(SIDES),
            "episodes": dict(sorted(episodes.items())),
        }
        path = tmp / "manifest.json"
        manifest = json.loads(path.read_text())
        manifest["shear"] = section
        path.write_bytes(_dump_json(manifest))
        return info
