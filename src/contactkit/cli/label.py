"""``contactkit label contact-line|shear``: run one labeler on one file and print or write the label.

For looking at a single scan or video by hand (is this scan's contact line right?) without building an
episode store. Each verb parses its own arguments (``contact_line_main``, ``label_shear_main``), returns an
exit code and prints problems as one line, ``contactkit: error: …``, on stderr (exit 2), never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from contactkit.cli.verbs import Verb, arg
from contactkit.errors import ContactkitError

__all__ = ["contact_line_main", "label_shear_main", "VERBS"]


def _read_pose(path: str, name: str):
    """A 4x4 rigid transform (float64 array) from a JSON file holding a nested list."""
    import numpy as np

    from contactkit.geometry.transforms import is_rigid_transform

    try:
        X = np.asarray(json.loads(Path(path).read_text()), dtype=np.float64)
    except OSError as exc:
        raise ContactkitError(f"{name} {path}: cannot read ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, ValueError, TypeError):
        raise ContactkitError(f"{name} {path}: not a JSON 4x4 nested list of numbers") from None
    if X.shape != (4, 4):
        raise ContactkitError(f"{name} {path}: expected a 4x4 nested list, got shape {X.shape}")
    if not is_rigid_transform(X, atol=1e-5):
        raise ContactkitError(f"{name} {path}: not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return X


def _parse_set(items: list[str]) -> dict:
    from contactkit.pipeline.sources.limits import load_yaml

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ContactkitError(f"--set {item!r}: expected KEY=VALUE")
        # The one input-YAML loader: no anchors/aliases, capped size, nodes and depth.
        out[key] = load_yaml(value, f"--set {key}")
    return out


def _contact_line_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="contactkit label contact-line",
        description="Label one Photoneo scan with binary contact and a contact line (thesis 3.3.3). "
        'Prints one JSON line {"contact": bool, "line": [[x,y,z],[x,y,z]] | null}, world frame, metres.',
    )
    p.add_argument("scan", metavar="SCAN.ply", help="PLY scan (ASCII or binary) in the scanner frame S")
    p.add_argument("--units", choices=("mm", "m"), default="mm", help="units of the PLY coordinates (default mm)")
    p.add_argument("--X-WS", dest="X_WS", metavar="FILE",
                   help="scanner pose in world, JSON 4x4; default: the scan frame is the world frame")
    p.add_argument("--X-WE", dest="X_WE", metavar="FILE",
                   help="end-effector pose in world, JSON 4x4; default: box centred on the points above the table")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="labeler config override, e.g. --set band_max=0.005 (see docs/labelers.md)")
    p.add_argument("--png", metavar="OUT.png",
                   help="also draw the scan (subsampled), the table plane and the line found into a PNG")
    return p


def contact_line_main(argv: list[str]) -> int:
    """``contactkit label contact-line SCAN.ply [--units mm|m] [--X-WS FILE] [--X-WE FILE] [--png OUT]``.

    Returns 0 after printing the label, 2 on a usage error or an unreadable,
    missing or empty scan (one line on stderr).
    """
    parser = _contact_line_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse has printed usage or help already
        return int(exc.code or 0)
    try:
        import numpy as np

        from contactkit.geometry.transforms import transform_points
        from contactkit.pipeline.labelers.contact_line import ContactLineConfig, label_contact_line
        from contactkit.pipeline.sources.ply import read_scan

        cfg = ContactLineConfig.from_dict(_parse_set(args.overrides))
        path = Path(args.scan)
        if not path.is_file():
            raise ContactkitError(f"{args.scan}: no such file")
        X_WS = _read_pose(args.X_WS, "--X-WS") if args.X_WS else None
        X_WE = _read_pose(args.X_WE, "--X-WE") if args.X_WE else None
        scan = read_scan(path, args.units, label=str(args.scan))
        points_W = scan.points.astype(np.float64)
        if X_WS is not None:
            points_W = transform_points(X_WS, points_W)
        label = label_contact_line(points_W, X_WE, None, cfg)
        if args.png:
            from contactkit.datasets.viz import plot_contact_line

            plot_contact_line(points_W, label, Path(args.png))
    except ContactkitError as exc:
        print(f"contactkit: error: {exc}", file=sys.stderr)
        return 2
    line = None if label.line_W is None else [[round(float(v), 7) for v in p] for p in label.line_W]
    print(json.dumps({"contact": label.contact, "line": line}))
    return 0


def label_contact_line(args) -> int:
    """Label the contact line of one scan; prints one JSON line."""
    rest = args.rest[1:] if args.rest[:1] == ["--"] else args.rest
    return contact_line_main(rest)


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


VERBS = [
    Verb("label", "contact-line", label_contact_line, passthrough=True, args=(
        arg("rest", nargs=argparse.REMAINDER, help="SCAN.ply [--units mm|m] [--X-WS FILE] [--X-WE FILE]"),
    )),
    Verb("label", "shear", label_shear, args=(
        arg("rest", nargs=argparse.REMAINDER,
            help="VIDEO.mp4 [--csv FILE] [--grasped CSV] [--grid 13x18] [--method farneback|dis] [--out FILE.npz]"),
    )),
]
