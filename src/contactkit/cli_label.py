"""``contactkit label <verb>``: run one labeler on one file and print the label.

For looking at a single scan by hand (is this scan's contact line right?)
without building an episode store. The ``contactkit`` CLI hands each verb
its remaining arguments; every verb here returns an exit code and prints
problems as one line, ``contactkit: error: …``, on stderr (exit 2), never a
traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from contactkit.errors import ContactkitError

__all__ = ["contact_line_main"]


def _read_pose(path: str, name: str) -> np.ndarray:
    """A 4x4 rigid transform from a JSON file holding a nested list."""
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(contact_line_main(sys.argv[1:]))
