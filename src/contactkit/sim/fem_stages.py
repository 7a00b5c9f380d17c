"""Pipeline stages that live with the simulator: FEM data generation, one simulated episode per unit.

- ``generate`` (thesis ch. IV, docs/ndcf.md): press ``i`` of a sponge into
  terrain → raw episode ``<out>/<press_id>/`` (:mod:`contactkit.sim.fem_press`).
  Job ``fem_generate``, run by ``contactkit sim press``.
- ``generate_push`` (thesis ch. V, docs/deformable-rigid.md): push or pivot
  ``i`` of a rigid block by the sponge → raw episode ``<out>/<push_id>/``
  (:mod:`contactkit.sim.fem_push`). Job ``fem_push_generate``, run by
  ``contactkit sim push``.
- ``generate_tactile`` (thesis ch. VI, docs/tactile.md): grasp, displacement or poke episode ``i`` of the
  simulated GelSight lab → raw episode ``<out>/<tac_id>/`` (:mod:`contactkit.sim.tactile`). Job
  ``tactile_generate``, run by ``contactkit sim tactile``.

All: a killed run resumes, ``executor=ray`` scales out, a failed, diverged or
(push) toppled episode is quarantined with its reason while the others
complete, and an episode running past ``timeout_s`` is quarantined (a Drake
hang).

The stage is declared in :data:`contactkit.catalog.STAGES`, so the pipeline
runs it by name without importing the simulator until a job asks for it.
"""

from __future__ import annotations

import json
from pathlib import Path

from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.runner import RunContext, Stage, Unit
from contactkit.pipeline.stages import register_stage

__all__ = ["SimGenerateStage", "GenerateStage", "PushGenerateStage", "TactileGenerateStage"]


class SimGenerateStage(Stage):
    """Base of the generation stages: episode ``i`` of ``episodes`` from ``start``, simulated and written
    as ``<out>/<episode id>`` (map, no upstream).

    Config: ``episodes`` (N), ``start`` (first index, default 0), ``seed``, the simulator's settings under
    ``<section>`` and ``per_<section>`` (``{index: {field: value}}``, to redo single episodes with other
    settings), ``timeout_s``. A subclass sets ``section`` and implements :meth:`settings_type`,
    :meth:`episode_id`, :meth:`unit_extra` and :meth:`simulate`.
    """

    version = "1"
    kind = "map"
    plan_is_complete = False  # ranges from other `start`s in the same folder stay, quarantined ones too
    section = ""

    #: Keys that say which episodes to run, not how: kept out of ``config`` (which the runner hashes into
    #: every unit's key), so extending a generation, or redoing one episode with ``per_<section>``,
    #: leaves the other episodes committed.
    def plan_keys(self) -> tuple[str, ...]:
        return ("episodes", "start", f"per_{self.section}", "timeout_s")

    def __init__(self, config: dict | None = None):
        config = dict(config or {})
        self.plan = {k: config.pop(k) for k in self.plan_keys() if k in config}
        super().__init__(config)

    def settings_type(self):
        raise NotImplementedError

    def episode_id(self, index: int) -> str:
        raise NotImplementedError

    def unit_extra(self, index: int) -> tuple[list, dict]:
        """What besides seed, index and settings identifies episode ``index``: (key parts, payload)."""
        return [], {}

    def simulate(self, cfg, unit: Unit, work: Path, timeout_s: float | None) -> tuple[Path, dict]:
        """Simulate ``unit``'s episode and write it under ``work / "root"``: (its folder, commit record)."""
        raise NotImplementedError

    def _overrides(self, index: int) -> dict:
        table = self.plan.get(f"per_{self.section}") or {}
        return dict(table.get(index) or table.get(str(index)) or {})

    def check_settings(self, cfg) -> None:
        """Refuse settings the simulator would abort on (ContactkitError); the settings' own
        ``from_mapping`` checks the rest."""

    def settings(self, index: int, per_episode: bool = True):
        over = self._overrides(index) if per_episode else {}
        cfg = self.settings_type().from_mapping({**dict(self.config.get(self.section) or {}), **over})
        self.check_settings(cfg)
        return cfg

    def units(self, ctx: RunContext) -> list[Unit]:
        n = int(self.plan.get("episodes", 0))
        if n < 1:
            raise ContactkitError(f"{self.name}: episodes must be >= 1")
        start = int(self.plan.get("start", 0))
        seed = int(self.config.get("seed", 0))
        self.settings(start, per_episode=False)  # a bad shared config fails the job early
        units = []
        for i in range(start, start + n):
            key, payload = self.unit_extra(i)
            units.append(Unit(id=self.episode_id(i),
                              inputs=((self.section, json.dumps([seed, i, *key, dict(self.config.get(self.section) or {}),
                                                                 self._overrides(i)], sort_keys=True, default=str)),),
                              payload={"index": i, "seed": seed, **payload}))
        return units

    def dest(self, ctx: RunContext, unit: Unit) -> Path:
        return ctx.out / unit.id

    def execute(self, ctx: RunContext, unit: Unit, tmp: Path) -> dict:
        import shutil
        import tempfile

        try:
            cfg = self.settings(unit.payload["index"])
        except ContactkitError as exc:
            # A per-episode override Drake would reject: this episode fails, the others go on.
            raise EpisodeError(f"{unit.id}: {exc}") from exc
        timeout = self.plan.get("timeout_s")
        with tempfile.TemporaryDirectory(prefix=f"ck-{self.section}-") as work:
            # The runner renames tmp into place: the episode is written under a scratch root, then moved.
            ep, record = self.simulate(cfg, unit, Path(work), None if timeout is None else float(timeout))
            shutil.move(str(ep), str(tmp))
        return record


@register_stage
class GenerateStage(SimGenerateStage):
    """Simulate press ``i`` and write its raw episode ``<out>/<press_id>`` (map, no upstream).

    Config: ``episodes`` (N), ``terrain`` (box|curves|ridges|all), ``seed``,
    ``start`` (first press index, default 0), ``press`` (:class:`PressConfig`
    fields) and ``per_press`` (``{index: {PressConfig field: value}}``, to
    redo single presses with other settings).
    """

    name = "generate"
    section = "press"

    def settings_type(self):
        from contactkit.sim.fem_press import PressConfig

        return PressConfig

    def episode_id(self, index: int) -> str:
        from contactkit.sim.fem_press import press_episode_id

        return press_episode_id(index)

    def unit_extra(self, index: int) -> tuple[list, dict]:
        from contactkit.sim.fem_press import terrain_of

        terrain = terrain_of(str(self.config.get("terrain", "all")), index)
        return [terrain], {"terrain": terrain}

    def simulate(self, cfg, unit: Unit, work: Path, timeout_s: float | None) -> tuple[Path, dict]:
        from contactkit.sim.fem_press import sample_press, simulate_press_isolated, write_press_episode

        spec = sample_press(cfg, unit.payload["terrain"], unit.payload["seed"], unit.payload["index"])
        res = simulate_press_isolated(cfg, spec, work, timeout_s)
        ep = write_press_episode(work / "root", cfg, spec, res)
        return ep, {"terrain": spec.terrain.kind, "depth": spec.depth, "wall_s": round(res.wall_s, 3),
                    "contact_area_m2": float(sum(c["area"] for c in res.contacts))}


@register_stage
class PushGenerateStage(SimGenerateStage):
    """Simulate push/pivot ``i`` and write its raw episode ``<out>/<push_id>`` (map, no upstream).

    Config: ``episodes`` (N), ``seed``, ``start`` (first index, default 0), ``push``
    (:class:`~contactkit.sim.fem_push.PushConfig` fields: ``shapes``, ``primitive``, …) and ``per_push``
    (``{index: {PushConfig field: value}}``).
    """

    name = "generate_push"
    section = "push"

    def settings_type(self):
        from contactkit.sim.fem_push import PushConfig

        return PushConfig

    def check_settings(self, cfg) -> None:
        cfg.validate()  # what Drake would abort on is refused before it starts

    def episode_id(self, index: int) -> str:
        from contactkit.sim.fem_push import push_episode_id

        return push_episode_id(index)

    def simulate(self, cfg, unit: Unit, work: Path, timeout_s: float | None) -> tuple[Path, dict]:
        from contactkit.sim.fem_push import sample_push, simulate_push_isolated, write_push_episode

        spec = sample_push(cfg, unit.payload["seed"], unit.payload["index"])
        res = simulate_push_isolated(cfg, spec, work, timeout_s)
        ep = write_push_episode(work / "root", cfg, spec, res)
        return ep, {"shape": spec.shape, "primitive": spec.primitive, "steps": int(len(res.steps["t_ns"])),
                    "end_reason": res.end_reason, "wall_s": round(res.wall_s, 3)}


@register_stage
class TactileGenerateStage(SimGenerateStage):
    """Simulate tactile episode ``i`` (thesis ch. VI, docs/tactile.md) and write ``<out>/<tac_id>`` (map,
    no upstream).

    Config: ``episodes`` (N), ``seed``, ``start`` (first index, default 0), ``tactile``
    (:class:`~contactkit.sim.tactile.TactileConfig` fields: ``task``, ``objects``, ``image_size``, …) and
    ``per_tactile`` (``{index: {field: value}}``).
    """

    name = "generate_tactile"
    section = "tactile"

    def settings_type(self):
        from contactkit.sim.tactile import TactileConfig

        return TactileConfig

    def episode_id(self, index: int) -> str:
        from contactkit.sim.tactile import tactile_episode_id

        return tactile_episode_id(index)

    def simulate(self, cfg, unit: Unit, work: Path, timeout_s: float | None) -> tuple[Path, dict]:
        from contactkit.sim.tactile import write_tactile_episode

        return write_tactile_episode(work / "root", cfg, unit.payload["seed"], unit.payload["index"])
