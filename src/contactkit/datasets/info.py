"""What a packed dataset directory holds, for ``contactkit datasets info DIR``.

Everything comes from the two documents :func:`~contactkit.datasets.shards.pack_shards`
writes beside the shards: ``manifest.json`` (kind, fields, splits with their
sample, episode and shard counts, the split rule, provenance) and
``stats.json`` (per-field, per-channel statistics of the train split). No
shard is opened, so this is instant on a dataset of any size.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from contactkit.errors import ContactkitError

__all__ = ["dataset_info", "format_info"]


def _range(values: list | None) -> list[float] | None:
    """``[min, max]`` over a field's per-channel values (None when the field had no values)."""
    if not values:
        return None
    finite = [float(v) for v in values if v is not None]
    return [min(finite), max(finite)] if finite else None


def _field_summary(name: str, spec: dict, stats: dict | None) -> dict[str, Any]:
    out: dict[str, Any] = {"dtype": spec.get("dtype"), "shape": spec.get("shape"), "units": spec.get("units")}
    if stats is not None:
        out.update({"channels": stats.get("channels"), "count": stats.get("count"),
                    "mean": _range(stats.get("mean")), "std": _range(stats.get("std")),
                    "min": min(stats["min"]) if stats.get("min") else None,
                    "max": max(stats["max"]) if stats.get("max") else None})
    return out


def dataset_info(dataset_dir: str | Path) -> dict[str, Any]:
    """A summary of a ``pack_shards`` dataset directory.

    Returns:
        ``{"path", "kind", "kind_version", "manifest_sha256", "splits": {name: {"samples",
        "episodes", "shards"}}, "split": the split rule, "fields": {name: {"dtype", "shape",
        "units"[, "channels", "count", "mean", "std", "min", "max"]}}, "stats_split",
        "provenance": {"job", "contactkit", "upstream", "inputs", "config"}}``. ``mean`` and
        ``std`` are ``[lowest, highest]`` over the field's channels; fields without stats
        (images, bools) have only dtype, shape and units.

    Raises:
        ContactkitError: ``dataset_dir`` is not a dataset directory (no or unreadable
            ``manifest.json``, or a manifest of another schema).
    """
    from contactkit.datasets.shards import manifest_hash, read_manifest
    from contactkit.datasets.stats import load_stats

    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise ContactkitError(f"{dataset_dir}: no such directory")
    if not (dataset_dir / "manifest.json").is_file():
        raise ContactkitError(f"{dataset_dir}: not a dataset directory (no manifest.json); a job writes its "
                              "dataset to OUT/datasets/<kind>")
    try:
        manifest = read_manifest(dataset_dir)
    except ValueError as exc:  # invalid JSON
        raise ContactkitError(f"{dataset_dir / 'manifest.json'}: not valid JSON ({exc.msg})") from None
    if not isinstance(manifest.get("splits"), dict) or "kind" not in manifest:
        raise ContactkitError(f"{dataset_dir / 'manifest.json'}: has no kind or splits; not a dataset manifest")
    try:
        stats = load_stats(dataset_dir)
    except ContactkitError:
        stats = None  # a dataset without stats.json is still described; its fields get no ranges
    except ValueError as exc:
        raise ContactkitError(f"{dataset_dir / 'stats.json'}: not valid JSON ({exc.msg})") from None
    field_stats = (stats or {}).get("fields") or {}
    prov = manifest.get("provenance") or {}
    config = prov.get("config") or {}
    return {
        "path": str(dataset_dir),
        "kind": manifest["kind"],
        "kind_version": manifest.get("kind_version"),
        "manifest_sha256": manifest_hash(dataset_dir),
        "splits": {name: {"samples": int(s.get("samples", 0)), "episodes": int(s.get("episodes", 0)),
                          "shards": len(s.get("shards") or [])}
                   for name, s in manifest["splits"].items()},
        "split": manifest.get("split") or {},
        "fields": {name: _field_summary(name, spec, field_stats.get(name))
                   for name, spec in (manifest.get("fields") or {}).items()},
        "stats_split": (stats or {}).get("split"),
        "provenance": {"job": config.get("job"), "contactkit": prov.get("contactkit"),
                       "upstream": prov.get("upstream"), "inputs": len(prov.get("inputs") or {}),
                       "config": config},
    }


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.4g}"


def _span(r: list[float] | None) -> str:
    if r is None:
        return "-"
    return _num(r[0]) if r[0] == r[1] else f"{_num(r[0])}..{_num(r[1])}"


def _shape(shape: list | None) -> str:
    dims = ["N" if d is None else str(d) for d in (shape or [])]
    return f"({dims[0]},)" if len(dims) == 1 else "(" + ", ".join(dims) + ")"


def format_info(info: dict[str, Any]) -> str:
    """The text ``contactkit datasets info`` prints: a few aligned lines, no full config dump."""
    lines = [f"dataset   {info['path']}",
             f"kind      {info['kind']} v{info['kind_version']}",
             f"manifest  sha256 {info['manifest_sha256']}"]
    prov = info["provenance"]
    made = f"job {prov['job']}" if prov["job"] else "no job recorded"
    if prov.get("upstream"):
        made += f" (packed after {prov['upstream']})"
    made += f", contactkit {prov['contactkit']}, {prov['inputs']} input file(s)"
    lines.append(f"made by   {made}")
    cfg = prov["config"]
    if cfg:
        stages = cfg.get("stages")
        parts = [f"stages={','.join(map(str, stages))}"] if isinstance(stages, list) else []
        parts += [f"{k}={json.dumps(v)}" for k, v in info["split"].items()]
        lines.append(f"config    {' '.join(parts)}" if parts else "config    (see --json)")
    lines.append("splits")
    width = max([len(n) for n in info["splits"]] + [5])
    for name, s in info["splits"].items():
        lines.append(f"  {name:<{width}}  {s['samples']:>8} samples  {s['episodes']:>6} episodes  "
                     f"{s['shards']:>4} shard(s)")
    src = f" (stats of the {info['stats_split']} split)" if info["stats_split"] else " (no stats.json)"
    lines.append("fields" + src)
    fw = max([len(n) for n in info["fields"]] + [5])
    for name, f in info["fields"].items():
        row = f"  {name:<{fw}}  {f['dtype']:<8} {_shape(f['shape']):<14}"
        if "mean" in f:
            row += f" mean {_span(f['mean'])}  std {_span(f['std'])}  [{_num(f['min'])}, {_num(f['max'])}]"
        if f.get("units"):
            row += f"  {f['units']}"
        lines.append(row.rstrip())
    return "\n".join(lines)
