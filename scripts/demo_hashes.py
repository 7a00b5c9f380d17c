"""sha256 of what ``make demo`` writes that must not change when code only moves: the datasets (shards,
manifests, stats) and the exported model.

The export's ``config.json`` and ``card.md`` record where the demo ran (absolute paths), how long training
took, and the checkpoint's sha256 (the checkpoint holds those paths and seconds too); those values are
replaced by ``<volatile>`` before hashing, everything else (weights, ONNX graphs, configs, stats) is
hashed as written.

    python scripts/demo_hashes.py demo-out            # one line per file, then the digest of them all
    python scripts/demo_hashes.py demo-out --digest   # the digest only

Run the demo on two revisions (``python -m contactkit.demo --out DIR``) and compare the digests: equal
digests mean byte-identical shards, manifests and export. docs/architecture.md records the last check.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from pathlib import Path

#: What the demo writes that a refactor must leave byte for byte (run folders hold times and paths).
PARTS = ("synth/datasets", "spatula/datasets", "serve/export")


#: config.json keys whose values depend on the run's folder or duration, not on the code.
VOLATILE_KEYS = {"data", "run_dir", "checkpoint", "seconds", "train_seconds_total"}


def _scrub(value, key=None, parent=None):
    if isinstance(value, dict):
        return {k: _scrub(v, k, key) for k, v in value.items()}
    if isinstance(value, list):
        return [_scrub(v, None, key) for v in value]
    if (key in VOLATILE_KEYS and isinstance(value, (str, float))) or (parent == "source" and key == "sha256"):
        return "<volatile>"
    return value


def normalised_bytes(path: Path) -> bytes:
    """The bytes hashed for ``path``: the export's config.json and card.md without run-dependent values."""
    data = path.read_bytes()
    if path.parent.name == "export" and path.name == "config.json":
        return json.dumps(_scrub(json.loads(data)), sort_keys=True).encode()
    if path.parent.name == "export" and path.name == "card.md":
        return re.sub(rb"sha256 `[0-9a-f]+", b"sha256 `<volatile>", data)
    return data


def file_hashes(out: Path) -> dict[str, str]:
    hashes = {}
    for part in PARTS:
        root = out / part
        if not root.is_dir():
            raise SystemExit(f"demo_hashes: {root} is missing (run python -m contactkit.demo --out {out})")
        for p in sorted(root.rglob("*")):
            if p.is_file() and not p.is_symlink():
                hashes[p.relative_to(out).as_posix()] = hashlib.sha256(normalised_bytes(p)).hexdigest()
    return hashes


def digest(hashes: dict[str, str]) -> str:
    return hashlib.sha256("".join(f"{k} {v}\n" for k, v in sorted(hashes.items())).encode()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the demo's --out folder")
    parser.add_argument("--digest", action="store_true", help="print the digest only")
    args = parser.parse_args(argv)
    hashes = file_hashes(args.out)
    if not args.digest:
        for k, v in sorted(hashes.items()):
            print(f"{v}  {k}")
    print(f"{digest(hashes)}  ({len(hashes)} files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
