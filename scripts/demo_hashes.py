"""sha256 of what ``make demo`` writes that must not change when code only moves: the datasets (shards,
manifests, stats) and the exported model.

    python scripts/demo_hashes.py demo-out            # one line per file, then the digest of them all
    python scripts/demo_hashes.py demo-out --digest   # the digest only

Run the demo on two revisions (``python -m contactkit.demo --out DIR``) and compare the digests: equal
digests mean byte-identical shards, manifests and export. docs/architecture.md records the last check.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

#: What the demo writes that a refactor must leave byte for byte (run folders hold times and paths).
PARTS = ("synth/datasets", "spatula/datasets", "serve/export")


def file_hashes(out: Path) -> dict[str, str]:
    hashes = {}
    for part in PARTS:
        root = out / part
        if not root.is_dir():
            raise SystemExit(f"demo_hashes: {root} is missing (run python -m contactkit.demo --out {out})")
        for p in sorted(root.rglob("*")):
            if p.is_file() and not p.is_symlink():
                hashes[p.relative_to(out).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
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
