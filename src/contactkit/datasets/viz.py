"""Pictures of a ``shear`` dataset: one step's annotated views and tactile frames (``contactkit datasets viz``).

For looking at what a VLA will be fine-tuned on (thesis Fig. 7.2): the top
row holds the step's annotated camera views side by side, the bottom row
each GelSight frame with its pooled shear drawn as arrows from the cell
centres (colour graded on the same scale as the views: 0 .. clip x p95).
Reads the shards directly (tar members), so it needs nothing but the
dataset directory.
"""

from __future__ import annotations

import tarfile
from pathlib import Path

import numpy as np

from contactkit.datasets.shards import decode_member, read_manifest, sample_key
from contactkit.errors import ContactkitError

__all__ = ["read_sample", "render_step", "compose_step"]


def read_sample(dataset_dir: Path, episode_id: str, step: int) -> tuple[dict[str, np.ndarray], str]:
    """The decoded fields of sample ``<episode_id>__<step>`` and the split it is in."""
    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir)
    key = sample_key(episode_id, int(step))
    for split, info in manifest["splits"].items():
        for shard in info["shards"]:
            fields: dict[str, np.ndarray] = {}
            with tarfile.open(dataset_dir / "shards" / split / shard["name"]) as tar:
                for member in tar:
                    name = member.name
                    if not name.startswith(key + "."):
                        if fields:
                            break  # a sample's members are adjacent
                        continue
                    _, field, enc = name.split(".")
                    fields[field] = decode_member(enc, tar.extractfile(member).read())
            if fields:
                return fields, split
    raise ContactkitError(f"{dataset_dir}: no sample {key} (episode {episode_id!r}, step {step}) in any split")


def _fit_height(img: np.ndarray, h: int) -> np.ndarray:
    import cv2

    if img.shape[0] == h:
        return img
    w = int(round(img.shape[1] * h / img.shape[0]))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2

    img = img.copy()
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def compose_step(sample: dict[str, np.ndarray], p95_px: float, clip_factor: float = 2.0,
                 height: int = 240) -> np.ndarray:
    """(H, W, 3) uint8 RGB picture of one ``shear`` sample (views on top, tactile frames below)."""
    from contactkit.pipeline.annotate import draw_tactile_arrows

    views = [_label(_fit_height(sample[k], height), k.removeprefix("image_"))
             for k in sorted(sample) if k.startswith("image_")]
    vmax = clip_factor * p95_px
    # Arrows on the raw frame: a p95 shear draws as long as half a pooling cell.
    tact = []
    for side in ("left", "right"):
        frame, shear = sample.get(f"tactile_{side}"), sample.get(f"shear_{side}")
        if frame is None or shear is None:
            continue
        gain = 0.5 * frame.shape[1] / shear.shape[1] / max(p95_px, 1e-6)
        tact.append(_label(_fit_height(draw_tactile_arrows(frame, shear, gain=gain, vmax_px=vmax), height),
                           f"tactile {side}"))
    rows = [np.concatenate(r, axis=1) for r in (views, tact) if r]
    if not rows:
        raise ContactkitError("sample has no image_* or tactile_* fields to draw")
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return np.concatenate(rows, axis=0)


def render_step(dataset_dir: Path, episode_id: str, step: int, out_png: Path) -> Path:
    """Write the picture of one step of a ``shear`` dataset as a PNG; returns its path."""
    import cv2

    dataset_dir = Path(dataset_dir)
    manifest = read_manifest(dataset_dir)
    if manifest.get("kind") != "shear":
        raise ContactkitError(f"{dataset_dir}: dataset kind is {manifest.get('kind')!r}; viz draws kind shear")
    sample, _ = read_sample(dataset_dir, episode_id, step)
    sec = manifest.get("shear") or {}
    task = (sec.get("episodes") or {}).get(episode_id, {}).get("task")
    p95 = (sec.get("p95_px") or {}).get(task)
    if p95 is None:
        mags = [np.linalg.norm(sample[f"shear_{s}"], axis=-1) for s in ("left", "right") if f"shear_{s}" in sample]
        p95 = float(np.percentile(np.concatenate([m.ravel() for m in mags]), 95)) if mags else 1.0
    img = compose_step(sample, max(float(p95), 1e-3), float(sec.get("clip_factor", 2.0)))
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_png), np.ascontiguousarray(img[..., ::-1])):
        raise ContactkitError(f"{out_png}: could not write the PNG")
    return out_png
