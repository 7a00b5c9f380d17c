"""Pipeline stages that live with the simulator: FEM press generation (thesis ch. IV, docs/ndcf.md).

- ``generate`` (map, one unit per press): simulates press ``i`` of a
  generation and writes its raw episode ``<out>/<press_id>/``
  (:mod:`contactkit.sim.fem_press`). Job ``fem_generate``
  (``configs/pipeline/fem_generate.yaml``, run by ``contactkit sim press``); a
  killed run resumes, ``executor=ray`` scales out, a failed or diverged press
  is quarantined with its reason.

The stage is declared in :data:`contactkit.catalog.STAGES`, so the pipeline
runs it by name without importing the simulator until a job asks for it.
"""

from __future__ import annotations

import json
from pathlib import Path

from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.runner import RunContext, Stage, Unit
from contactkit.pipeline.stages import register_stage

__all__ = ["GenerateStage"]


@register_stage
class GenerateStage(Stage):
    """Simulate press ``i`` and write its raw episode ``<out>/<press_id>`` (map, no upstream).

    Config: ``episodes`` (N), ``terrain`` (box|curves|ridges|all), ``seed``,
    ``start`` (first press index, default 0), ``press`` (:class:`PressConfig`
    fields) and ``per_press`` (``{index: {PressConfig field: value}}``, to
    redo single presses with other settings).
    """

    name = "generate"
    version = "1"
    kind = "map"

    #: Keys that say which presses to run, not how: kept out of ``config`` (which
    #: the runner hashes into every unit's key), so extending a generation, or
    #: redoing one press with ``per_press``, leaves the other presses committed.
    PLAN_KEYS = ("episodes", "start", "per_press", "timeout_s")

    def __init__(self, config: dict | None = None):
        config = dict(config or {})
        self.plan = {k: config.pop(k) for k in self.PLAN_KEYS if k in config}
        super().__init__(config)

    def _press_cfg(self, index: int, per_press: bool = True):
        from contactkit.sim.fem_press import PressConfig

        over = {}
        if per_press:
            table = self.plan.get("per_press") or {}
            over = dict(table.get(index) or table.get(str(index)) or {})
        return PressConfig.from_mapping({**dict(self.config.get("press") or {}), **over})

    def units(self, ctx: RunContext) -> list[Unit]:
        from contactkit.sim.fem_press import press_episode_id, terrain_of

        n = int(self.plan.get("episodes", 0))
        if n < 1:
            raise ContactkitError("generate: episodes must be >= 1")
        start = int(self.plan.get("start", 0))
        seed = int(self.config.get("seed", 0))
        terrain = str(self.config.get("terrain", "all"))
        units = []
        self._press_cfg(start, per_press=False)  # a bad shared config fails the job early
        table = self.plan.get("per_press") or {}
        for i in range(start, start + n):
            over = table.get(i) or table.get(str(i)) or {}
            units.append(Unit(id=press_episode_id(i),
                              inputs=(("press", json.dumps([seed, i, terrain_of(terrain, i),
                                                            dict(self.config.get("press") or {}), dict(over)],
                                                           sort_keys=True, default=str)),),
                              payload={"index": i, "seed": seed, "terrain": terrain_of(terrain, i)}))
        return units

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.out / unit.id

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        import shutil
        import tempfile

        from contactkit.sim.fem_press import sample_press, simulate_press_isolated, write_press_episode

        i = unit.payload["index"]
        try:
            cfg = self._press_cfg(i)
        except ContactkitError as exc:
            # A per-press override Drake would reject: this press fails, the others go on.
            raise EpisodeError(f"{unit.id}: {exc}") from exc
        spec = sample_press(cfg, unit.payload["terrain"], unit.payload["seed"], i)
        timeout = self.plan.get("timeout_s")
        with tempfile.TemporaryDirectory(prefix="ck-press-") as work:
            res = simulate_press_isolated(cfg, spec, Path(work), None if timeout is None else float(timeout))
            # The runner renames tmp into place: write the episode under a
            # scratch root, then move its folder to tmp.
            ep = write_press_episode(Path(work) / "root", cfg, spec, res)
            shutil.move(str(ep), str(tmp))
        return {"terrain": spec.terrain.kind, "depth": spec.depth, "wall_s": round(res.wall_s, 3),
                "contact_area_m2": float(sum(c["area"] for c in res.contacts))}
