"""``contactkit datasets export-lerobot|viz|info|view``: inspect and export shard datasets."""

from __future__ import annotations

from pathlib import Path

from contactkit.cli.verbs import Verb, arg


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


VERBS = [
    Verb("datasets", "export-lerobot", datasets_export_lerobot, args=(
        arg("shards_dir", metavar="SHARDS_DIR", help="a datasets/shear directory"),
        arg("out_dir", metavar="OUT_DIR"),
        arg("--format", default="v3.0", choices=("v2.1", "v3.0"),
            help="v3.0 (default; lerobot >= 0.4) or v2.1 (lerobot <= 0.3.3, openpi)"),
        arg("--fps", type=int, default=None, help="default: from the step times"),
        arg("--tactile-views", action="store_true", help="also export the raw tactile frames as views"),
        arg("--overwrite", action="store_true"),
    )),
    Verb("datasets", "viz", datasets_viz, args=(
        arg("dataset", metavar="DATASET_DIR"),
        arg("--episode", required=True),
        arg("--step", type=int, default=0),
        arg("--out", required=True, help="PNG path"),
    )),
    Verb("datasets", "info", datasets_info, args=(
        arg("dataset", metavar="DIR", help="a dataset directory (manifest.json, stats.json, shards/)"),
        arg("--json", action="store_true", help="print the summary as one JSON document"),
    )),
    Verb("datasets", "view", datasets_view, args=(
        arg("dataset", metavar="DIR", help="a dataset directory (manifest.json, shards/)"),
        arg("--episode", required=True, metavar="ID"),
        arg("--split", default=None, help="look only in this split (default: the one holding the episode)"),
        arg("--out", default=None, metavar="FILE.rrd", help="save the recording instead of spawning the viewer"),
        arg("--ckpt", default=None, metavar="CKPT",
            help="a contact_dynamics checkpoint: its predicted contact line beside the label"),
    )),
]
