"""``contactkit sim synth-raw|spatula|press|push|gelsight|tactile``: simulated data sources that write raw episodes."""

from __future__ import annotations

from pathlib import Path

from contactkit.cli.verbs import Verb, arg

#: ``sim press --terrain``: contactkit.sim.fem_mesh.TERRAINS and ``all`` (written out: the parser loads no sim
#: module; a test checks that the two agree).
PRESS_TERRAINS = ("box", "curves", "ridges", "all")
#: ``sim push --shape`` / ``--primitive``: contactkit.sim.fem_push.SHAPES / PRIMITIVES and ``all`` (the same test).
PUSH_SHAPES = ("rectangle", "triangle", "pentagon", "all")
PUSH_PRIMITIVES = ("push", "pivot", "all")
#: ``sim tactile --task`` / ``--objects``: contactkit.sim.tactile.TASKS and the object sets, and ``all`` (the same test);
#: ``--objects`` also takes a comma list of object names (checked by the simulator, not the parser).
TACTILE_TASKS = ("depth", "displace", "poke", "all")
TACTILE_OBJECTS = ("train", "test", "all")


def sim_synth_raw(args) -> int:
    """Write synthetic raw episodes (MCAP, PLY, MP4+CSV) with a truth/ sidecar."""
    from contactkit.sim.synth_raw import synth_raw

    paths = synth_raw(Path(args.out), episodes=args.episodes, seed=args.seed,
                      duration_s=args.duration)
    print(f"wrote {len(paths)} raw episodes to {args.out}")
    return 0


def sim_spatula(args) -> int:
    """Compliant-spatula contact scene (thesis ch. III) → raw episodes."""
    from contactkit.sim.spatula import generate_spatula_episodes

    tools = [t for t in (args.tools or "").split(",") if t] or None
    paths = generate_spatula_episodes(Path(args.out), episodes=args.episodes, seed=args.seed,
                                      steps=args.steps, tools=tools, progress=True, skip_existing=args.resume)
    print(f"wrote {len(paths)} raw spatula episodes to {args.out}")
    return 0


def sim_press(args) -> int:
    """``contactkit sim press --out DIR --episodes N --terrain box|curves|ridges|all --seed S``.

    Runs the ``fem_generate`` pipeline job (one press per unit: a killed run
    resumes; ``--executor ray`` scales out). A press whose simulation fails or
    diverges is quarantined in ``DIR/errors.jsonl``; the others complete.
    """
    from contactkit.sim.fem_press import generate_presses

    report = generate_presses(args.out, episodes=args.episodes, terrain=args.terrain, seed=args.seed,
                              executor=args.executor, workers=args.workers, overrides=args.overrides)
    done = sum(s.succeeded + s.skipped for s in report.stages)
    kept = sum(s.kept for s in report.stages)
    again = f", {kept} of them from an earlier run and not simulated again" if kept else ""
    print(f"wrote {done} presses to {args.out}; {len(report.errors)} quarantined{again}: see {args.out}/errors.jsonl"
          + (" (retry_quarantined=true simulates them again)" if kept else ""))
    return report.exit_code(report.strict)


def sim_push(args) -> int:
    """``contactkit sim push --out DIR --episodes N --shape … --primitive push|pivot|all --seed S``.

    Runs the ``fem_push_generate`` pipeline job (one push or pivot per unit: a
    killed run resumes; ``--executor ray`` scales out). An episode whose
    simulation fails, diverges or topples the block is quarantined in
    ``DIR/errors.jsonl``; the others complete.
    """
    from contactkit.sim.fem_push import generate_pushes

    report = generate_pushes(args.out, episodes=args.episodes, shape=args.shape, primitive=args.primitive,
                             seed=args.seed, executor=args.executor, workers=args.workers, overrides=args.overrides)
    done = sum(s.succeeded + s.skipped for s in report.stages)
    kept = sum(s.kept for s in report.stages)
    again = f", {kept} of them from an earlier run and not simulated again" if kept else ""
    print(f"wrote {done} push/pivot episodes to {args.out}; {len(report.errors)} quarantined{again}: "
          f"see {args.out}/errors.jsonl" + (" (retry_quarantined=true simulates them again)" if kept else ""))
    return report.exit_code(report.strict)


def sim_gelsight(args) -> int:
    """GelSight grasp scene (thesis ch. VII) → raw episodes with tactile video, cameras and truth."""
    from contactkit.sim.gelsight import GelsightSceneConfig, generate_gelsight_episodes

    cfg = GelsightSceneConfig(duration_s=args.duration)
    paths = generate_gelsight_episodes(Path(args.out), episodes=args.episodes, seed=args.seed, config=cfg,
                                       progress=True)
    print(f"wrote {len(paths)} raw tactile episodes to {args.out}")
    return 0


def sim_tactile(args) -> int:
    """``contactkit sim tactile --out DIR --episodes N --task depth|displace|poke|all --objects train|test|all|NAME[,NAME…] --seed S``.

    Runs the ``tactile_generate`` pipeline job (one episode per unit: a killed run resumes; ``--executor
    ray`` scales out). An episode that cannot be simulated is quarantined in ``DIR/errors.jsonl``; the
    others complete.
    """
    from contactkit.sim.tactile import generate_tactile

    report = generate_tactile(args.out, episodes=args.episodes, task=args.task, objects=args.objects, seed=args.seed,
                              executor=args.executor, workers=args.workers, overrides=args.overrides)
    done = sum(s.succeeded + s.skipped for s in report.stages)
    kept = sum(s.kept for s in report.stages)
    again = f", {kept} of them from an earlier run and not simulated again" if kept else ""
    print(f"wrote {done} tactile episodes to {args.out}; {len(report.errors)} quarantined{again}: "
          f"see {args.out}/errors.jsonl" + (" (retry_quarantined=true simulates them again)" if kept else ""))
    return report.exit_code(report.strict)


VERBS = [
    Verb("sim", "synth-raw", sim_synth_raw, args=(
        arg("--out", required=True, help="the raw directory to write (one folder per episode)"),
        arg("--episodes", type=int, default=4, help="how many episodes"),
        arg("--seed", type=int, default=0, help="random seed (same seed, same episodes)"),
        arg("--duration", type=float, default=3.0, help="seconds per episode"),
    )),
    Verb("sim", "spatula", sim_spatula, args=(
        arg("--out", required=True, help="the raw directory to write (one folder per episode)"),
        arg("--episodes", type=int, default=8, help="how many episodes"),
        arg("--seed", type=int, default=0, help="random seed (same seed, same episodes)"),
        arg("--steps", type=int, default=40, help="actions per episode"),
        arg("--tools", default="", help="comma list of tools to cycle through (default: the eight of the default "
                                        "cycle; spatula_i by name, docs/sim-spatula.md)"),
        arg("--resume", action="store_true", help="keep the episodes already written (a killed run's half-written "
                                                  "one is made again)"),
    )),
    Verb("sim", "press", sim_press, help="FEM presses of a sponge into terrain (Drake, thesis 4.4.3.1)", args=(
        arg("--out", required=True, type=Path, help="folder of raw episode directories to write"),
        arg("--episodes", type=int, default=3, help="number of presses"),
        arg("--terrain", default="all", choices=list(PRESS_TERRAINS), help="terrain (all: cycle the three)"),
        arg("--seed", type=int, default=0, help="base seed; press i uses (seed, i)"),
        arg("--executor", default="local", choices=["local", "ray"], help="pipeline executor"),
        arg("--workers", type=int, default=None, help="local processes (0: inline)"),
        arg("overrides", nargs="*", help="job overrides, e.g. generate.press.cells=4"),
    )),
    Verb("sim", "push", sim_push, help="FEM pushes and pivots of a rigid block by a sponge (Drake, thesis 5.4.1)",
         args=(
        arg("--out", required=True, type=Path, help="folder of raw episode directories to write"),
        arg("--episodes", type=int, default=3, help="number of episodes"),
        arg("--shape", default="all", choices=list(PUSH_SHAPES), help="block shape (all: drawn uniformly)"),
        arg("--primitive", default="all", choices=list(PUSH_PRIMITIVES), help="push, pivot or all (alternating)"),
        arg("--seed", type=int, default=0, help="base seed; episode i uses (seed, i)"),
        arg("--executor", default="local", choices=["local", "ray"], help="pipeline executor"),
        arg("--workers", type=int, default=None, help="local processes (0: inline)"),
        arg("overrides", nargs="*", help="job overrides, e.g. +generate_push.push.cells=2"),
    )),
    Verb("sim", "tactile", sim_tactile, help="Simulated GelSight grasp-and-poke lab (thesis ch. VI, 6.4.2)", args=(
        arg("--out", required=True, type=Path, help="folder of raw episode directories to write"),
        arg("--episodes", type=int, default=3, help="number of episodes"),
        arg("--task", default="all", choices=list(TACTILE_TASKS), help="depth, displace, poke or all (cycling)"),
        arg("--objects", default="all", metavar="|".join(TACTILE_OBJECTS) + "|NAME[,NAME…]",
            help="object set (test: the held-out ones) or a comma list of object names, e.g. cylinder,wrench"),
        arg("--seed", type=int, default=0, help="base seed; episode i uses (seed, i)"),
        arg("--executor", default="local", choices=["local", "ray"], help="pipeline executor"),
        arg("--workers", type=int, default=None, help="local processes (0: inline)"),
        arg("overrides", nargs="*", help="job overrides, e.g. generate_tactile.tactile.image_size=[160,120]"),
    )),
    Verb("sim", "gelsight", sim_gelsight, args=(
        arg("--out", required=True),
        arg("--episodes", type=int, default=4),
        arg("--seed", type=int, default=0),
        arg("--duration", type=float, default=3.2, help="seconds per episode (>= 1)"),
    )),
]
