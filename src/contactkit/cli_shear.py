"""CLI verbs of the shear (TaVLA, thesis chapter VII) tools.

``contactkit sim gelsight``, ``contactkit label shear``,
``contactkit datasets export-lerobot``, ``contactkit datasets viz`` and
``contactkit datasets info``.
:func:`add_shear_parsers` adds them to the top-level ``groups``
subparsers: to the existing ``sim`` and ``label`` groups, and a
``datasets`` group (created if missing). Every verb returns an exit code;
bad input prints one line ``contactkit: error: …`` and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from contactkit.errors import ContactkitError
from contactkit.cli_verbs import add_verb

__all__ = ["add_shear_parsers", "sim_gelsight", "label_shear", "datasets_export_lerobot", "datasets_viz",
           "datasets_info", "label_shear_main"]


def _verbs(groups, name: str, help_: str):
    """The verb subparsers of group ``name`` (reusing it when cli.py made it already)."""
    parser = groups.choices.get(name)
    if parser is None:
        parser = groups.add_parser(name, help=help_)
    for action in parser._actions:  # argparse offers no public accessor for existing subparsers
        if isinstance(action, argparse._SubParsersAction):
            return action
    return parser.add_subparsers(dest="verb", metavar="<verb>", required=True)




def sim_gelsight(args) -> int:
    """GelSight grasp scene (thesis ch. VII) → raw episodes with tactile video, cameras and truth."""
    from contactkit.sim.gelsight import GelsightSceneConfig, generate_gelsight_episodes

    cfg = GelsightSceneConfig(duration_s=args.duration)
    paths = generate_gelsight_episodes(Path(args.out), episodes=args.episodes, seed=args.seed, config=cfg,
                                       progress=True)
    print(f"wrote {len(paths)} raw tactile episodes to {args.out}")
    return 0


def label_shear(args) -> int:
    """Shear fields of one GelSight video → NPZ with shear (N, H_S, W_S, 2) px and t_ns (N)."""
    return label_shear_main(args.rest)


def _label_shear_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="contactkit label shear",
        description="Pooled shear fields of a GelSight video (thesis 7.3.1.1): flow of each frame against "
                    "a base frame, reset when the grasp state changes. Writes an NPZ with shear "
                    "(N, H_S, W_S, 2) float32 px, magnitude, base_index and t_ns (N) int64.")
    p.add_argument("video", metavar="VIDEO.mp4")
    p.add_argument("--csv", help="frame times (frame,t_ns); default VIDEO.csv beside the video, else 25 Hz")
    p.add_argument("--grasped", metavar="CSV", help="grasp events t_ns,grasped (0/1) for base resets")
    p.add_argument("--grid", default="13x18", help="ROWSxCOLS of the pooled field (default 13x18)")
    p.add_argument("--method", default="farneback", choices=("farneback", "dis"))
    p.add_argument("--out", help="output NPZ (default VIDEO.shear.npz)")
    return p


def _read_grasp_csv(path: Path):
    """(t_ns (M,) int64, grasped (M,) bool) from a ``t_ns,grasped`` CSV."""
    import csv

    import numpy as np

    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as exc:
        raise ContactkitError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not rows or [c.strip() for c in rows[0]] != ["t_ns", "grasped"]:
        raise ContactkitError(f"{path}: header must be 't_ns,grasped'")
    try:
        t = np.array([int(r[0]) for r in rows[1:]], np.int64)
        g = np.array([bool(int(r[1])) for r in rows[1:]], bool)
    except (ValueError, IndexError):
        raise ContactkitError(f"{path}: rows must be two integers t_ns,grasped (0/1)") from None
    if np.any(np.diff(t) <= 0):
        raise ContactkitError(f"{path}: t_ns must be strictly increasing")
    return t, g


def label_shear_main(argv: list[str]) -> int:
    """``contactkit label shear VIDEO.mp4 [--csv FILE] [--grasped CSV] [--grid 13x18] [--out FILE.npz]``."""
    parser = _label_shear_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        import numpy as np

        from contactkit.pipeline.shear import ShearConfig, compute_shear, parse_grid
        from contactkit.pipeline.sources.gelsight import iter_video_frames, read_frame_times

        video = Path(args.video)
        if not video.is_file():
            raise ContactkitError(f"{video}: no such file")
        csv_path = Path(args.csv) if args.csv else video.with_suffix(".csv")
        if args.csv and not csv_path.is_file():
            raise ContactkitError(f"{csv_path}: no such file")
        cfg = ShearConfig(grid=parse_grid(args.grid), method=args.method)
        frames = iter_video_frames(video, label=str(video))
        if csv_path.is_file():
            t = read_frame_times(csv_path, label=str(csv_path))  # a length mismatch fails in compute_shear
        else:
            frames = list(frames)
            t = np.arange(len(frames), dtype=np.int64) * 40_000_000  # 25 Hz
        tg, g = _read_grasp_csv(Path(args.grasped)) if args.grasped else (None, None)
        res = compute_shear(frames, t, tg, g, cfg, label=str(video))
        out = Path(args.out) if args.out else video.with_suffix(".shear.npz")
        np.savez_compressed(out, shear=res.shear, magnitude=res.magnitude, base_index=res.base_index,
                            t_ns=t, grid=np.array(cfg.grid))
    except ContactkitError as exc:
        print(f"contactkit: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}: {len(t)} frames, grid {cfg.grid[0]}x{cfg.grid[1]}, "
          f"max |shear| {float(res.magnitude.max(initial=0)):.2f} px")
    return 0


def datasets_export_lerobot(args) -> int:
    """Export a shear shard dataset to LeRobot's format (v3.0 default, or v2.1 for lerobot <= 0.3 / openpi)."""
    from contactkit.datasets.lerobot_export import export_lerobot

    info = export_lerobot(Path(args.shards_dir), Path(args.out_dir), format=args.format, fps=args.fps,
                          tactile_views=args.tactile_views, overwrite=args.overwrite)
    print(f"wrote LeRobot {info['codebase_version']} dataset to {args.out_dir}: "
          f"{info['total_episodes']} episodes, {info['total_frames']} frames at {info['fps']} fps")
    return 0


def datasets_viz(args) -> int:
    """Picture of one sample of a dataset of any kind (PNG): shear views + tactile arrows, poses, clouds, meshes."""
    from contactkit.datasets.viz import render_step

    out = render_step(Path(args.dataset), args.episode, args.step, Path(args.out))
    print(f"wrote {out}")
    return 0


def datasets_info(args) -> int:
    """Kind, splits, field stats, manifest hash and the job that made a dataset directory."""
    from contactkit.datasets.info import dataset_info, format_info

    info = dataset_info(Path(args.dataset))
    if args.json:
        import json

        print(json.dumps(info, indent=2, sort_keys=False))
    else:
        print(format_info(info))
    return 0


def datasets_view(args) -> int:
    """One episode of a dataset in the rerun viewer (spawned), or saved as an .rrd with --out."""
    from contactkit.datasets.view import view_episode

    out = Path(args.out) if args.out else None
    predict = None
    if args.ckpt:
        from functools import partial

        from contactkit.train.view_predictions import contact_dynamics_predictions

        predict = partial(contact_dynamics_predictions, Path(args.ckpt))
    ep = view_episode(Path(args.dataset), args.episode, split=args.split, out=out, predict=predict)
    where = f"wrote {out}" if out is not None else "sent to the viewer"
    print(f"{where}: {ep.kind} episode {ep.episode_id} (split {ep.split}), {len(ep.samples)} samples")
    return 0


def add_shear_parsers(groups) -> None:
    """Add the shear verbs to the top-level subparsers object of ``contactkit``."""
    sim = _verbs(groups, "sim", "simulated data sources")
    p = add_verb(sim, "gelsight", sim_gelsight)
    p.add_argument("--out", required=True)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=3.2, help="seconds per episode (>= 1)")

    label = _verbs(groups, "label", "run a labeler on one file")
    p = add_verb(label, "shear", label_shear)
    p.add_argument("rest", nargs=argparse.REMAINDER,
                   help="VIDEO.mp4 [--csv FILE] [--grasped CSV] [--grid 13x18] [--method farneback|dis] [--out FILE.npz]")

    ds = _verbs(groups, "datasets", "inspect and export shard datasets")
    p = add_verb(ds, "export-lerobot", datasets_export_lerobot)
    p.add_argument("shards_dir", metavar="SHARDS_DIR", help="a datasets/shear directory")
    p.add_argument("out_dir", metavar="OUT_DIR")
    p.add_argument("--format", default="v3.0", choices=("v2.1", "v3.0"),
                   help="v3.0 (default; lerobot >= 0.4) or v2.1 (lerobot <= 0.3.3, openpi)")
    p.add_argument("--fps", type=int, default=None, help="default: from the step times")
    p.add_argument("--tactile-views", action="store_true", help="also export the raw tactile frames as views")
    p.add_argument("--overwrite", action="store_true")
    p = add_verb(ds, "viz", datasets_viz)
    p.add_argument("dataset", metavar="DATASET_DIR")
    p.add_argument("--episode", required=True)
    p.add_argument("--step", type=int, default=0)
    p.add_argument("--out", required=True, help="PNG path")
    p = add_verb(ds, "info", datasets_info)
    p.add_argument("dataset", metavar="DIR", help="a dataset directory (manifest.json, stats.json, shards/)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON document")
    p = add_verb(ds, "view", datasets_view)
    p.add_argument("dataset", metavar="DIR", help="a dataset directory (manifest.json, shards/)")
    p.add_argument("--episode", required=True, metavar="ID")
    p.add_argument("--split", default=None, help="look only in this split (default: the one holding the episode)")
    p.add_argument("--out", default=None, metavar="FILE.rrd", help="save the recording instead of spawning the viewer")
    p.add_argument("--ckpt", default=None, metavar="CKPT",
                   help="a contact_dynamics checkpoint: its predicted contact line beside the label")
