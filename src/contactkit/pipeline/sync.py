"""Sync: resample an episode's streams onto one reference stream's clock.

Sensors run on their own rates (F/T 500 Hz, poses 100 Hz, cameras 10 Hz,
scans 1 Hz...). Models of thesis chapter III and later consume time-aligned
samples, so ``sync`` writes, beside the originals, a group
``sync_<reference>/<stream>`` per chosen stream with the reference's ``t``
(docs/data-layout.md, "Synchronised streams"):

- ``linear`` streams (wrench, joint states, gripper width): values
  interpolated linearly;
- ``slerp`` streams (poses): position linearly, rotation by slerp;
- ``nearest`` streams (images, clouds, scans, booleans): the index of the
  nearest sample in the original stream.

Every synced group has ``valid`` (bool): the reference stamp has a source
sample within ``tolerance_ns``; where it does not, ``index`` is -1 and the
interpolated values are the clamped end values (masked by ``valid``).
Bulky nearest streams (images, clouds) are not copied: read the original at
``index``. Small ones (``grasped``) also get ``data`` copied.

The method comes from the stream group's ``interpolation`` attribute (ingest
writes it); streams without it are classified by their arrays.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.geometry.transforms import interpolate_poses

__all__ = ["resample_linear", "resample_poses", "nearest_index", "sync_episode", "stream_method"]

#: per-sample size (bytes) up to which a nearest stream's data is copied
COPY_LIMIT_BYTES = 4096


def _check_times(t: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(t)
    if t.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {t.shape}")
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        raise ValueError(f"{name} must be strictly increasing")
    return t


def resample_linear(t_src: np.ndarray, x_src: np.ndarray, t_ref: np.ndarray) -> np.ndarray:
    """Linear interpolation of samples onto reference times.

    t_src: (N,) int64 ns strictly increasing, N >= 1; x_src: (N, ...) numbers;
    t_ref: (M,) int64 ns. Returns (M, ...) float64; references outside
    [t_src[0], t_src[-1]] get the end values (no extrapolation).
    """
    t_src = _check_times(t_src, "t_src")
    t_ref = np.asarray(t_ref)
    x = np.asarray(x_src, dtype=np.float64)
    if x.shape[0] != t_src.shape[0] or len(t_src) == 0:
        raise ValueError(f"x_src has {x.shape[0]} samples for {len(t_src)} stamps")
    if len(t_src) == 1:
        return np.broadcast_to(x[0], (len(t_ref),) + x.shape[1:]).copy()
    i1 = np.clip(np.searchsorted(t_src, t_ref, side="right"), 1, len(t_src) - 1)
    i0 = i1 - 1
    # Subtract in int64 first: ns epochs (~1.7e18) lose precision as float64.
    s = (t_ref - t_src[i0]).astype(np.float64) / (t_src[i1] - t_src[i0]).astype(np.float64)
    s = np.clip(s, 0.0, 1.0).reshape((-1,) + (1,) * (x.ndim - 1))
    return x[i0] + s * (x[i1] - x[i0])


def resample_poses(t_src: np.ndarray, X_src: np.ndarray, t_ref: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) at t_src resampled at t_ref: (M, 4, 4), linear position + slerp."""
    _check_times(t_src, "t_src")
    return interpolate_poses(t_src, X_src, t_ref)


def nearest_index(t_src: np.ndarray, t_ref: np.ndarray, tol_ns: int) -> np.ndarray:
    """Index of the nearest source stamp for each reference stamp, -1 if none within tol_ns.

    t_src: (N,) int64 strictly increasing; t_ref: (M,) int64. Returns (M,)
    int64. Ties go to the earlier sample.
    """
    t_src = _check_times(t_src, "t_src")
    t_ref = np.asarray(t_ref, dtype=np.int64)
    if len(t_src) == 0:
        return np.full(len(t_ref), -1, dtype=np.int64)
    hi = np.clip(np.searchsorted(t_src, t_ref, side="left"), 0, len(t_src) - 1)
    lo = np.clip(hi - 1, 0, len(t_src) - 1)
    d_hi = np.abs(t_src[hi] - t_ref)
    d_lo = np.abs(t_ref - t_src[lo])
    idx = np.where(d_lo <= d_hi, lo, hi).astype(np.int64)
    best = np.minimum(d_lo, d_hi)
    idx[best > tol_ns] = -1
    return idx


def stream_method(group) -> str:
    """``linear`` | ``slerp`` | ``nearest`` for a stream group of the episode store."""
    method = group.attrs.get("interpolation")
    if method in ("linear", "slerp", "nearest"):
        return method
    names = set(group.array_keys())
    if "offsets" in names:
        return "nearest"
    if "data" in names:
        data = group["data"]
        if data.dtype == np.bool_ or data.dtype == np.uint8:
            return "nearest"
        if data.ndim == 3 and data.shape[1:] == (4, 4):
            return "slerp"
        return "linear" if data.ndim <= 2 else "nearest"
    return "linear"


def sync_episode(episode_group_path: Path, dest: Path, reference: str, streams: list[str], tolerance_ns: int) -> dict:
    """Resample ``streams`` of one episode group onto ``reference``'s ``t``.

    episode_group_path: ``<out>/episodes.zarr/<episode_id>``.
    dest: a fresh zarr v3 group to create (the runner renames it to
    ``<episode>/sync_<reference>``); one subgroup per stream with ``t``
    (the reference's), ``valid`` bool, and ``data`` (or the joint-state
    arrays) for linear/slerp streams, ``index`` int64 for nearest streams.
    tolerance_ns: the largest gap to a source sample that still counts.

    Returns ``{"reference", "samples", "tolerance_ns", "streams": {name:
    {"method", "valid"}}}``. Raises EpisodeError when the reference or a
    stream is missing or empty.
    """
    import zarr

    src = zarr.open_group(Path(episode_group_path), mode="r")
    episode = Path(episode_group_path).name
    if reference not in src.group_keys():
        raise EpisodeError(f"{episode}: reference stream {reference!r} is not in the episode")
    t_ref = np.asarray(src[reference]["t"][:], dtype=np.int64)
    if len(t_ref) == 0:
        raise EpisodeError(f"{episode}: reference stream {reference!r} is empty")
    missing = [s for s in streams if s not in src.group_keys()]
    if missing:
        raise EpisodeError(f"{episode}: streams {missing} are not in the episode (has {sorted(src.group_keys())})")

    out = zarr.open_group(Path(dest), mode="w-", zarr_format=3)
    out.attrs.update({"reference": reference, "tolerance_ns": int(tolerance_ns), "streams": list(streams)})
    summary: dict = {"reference": reference, "samples": int(len(t_ref)), "tolerance_ns": int(tolerance_ns), "streams": {}}
    for name in streams:
        g = src[name]
        t_src = np.asarray(g["t"][:], dtype=np.int64)
        if len(t_src) == 0:
            raise EpisodeError(f"{episode}: stream {name!r} is empty; cannot sync it")
        method = stream_method(g)
        idx = nearest_index(t_src, t_ref, tolerance_ns)
        valid = idx >= 0
        o = out.create_group(name)
        o.attrs.update({
            "method": method,
            "source_stream": name,
            "tolerance_ns": int(tolerance_ns),
            **{k: g.attrs[k] for k in ("units", "frame", "names") if k in g.attrs},
        })
        o.create_array("t", data=t_ref)
        o.create_array("valid", data=valid)
        if method == "nearest":
            o.create_array("index", data=idx)
            if "data" in g.array_keys() and "offsets" not in g.array_keys():
                data = g["data"]
                per_sample = int(np.prod(data.shape[1:], dtype=np.int64)) * data.dtype.itemsize
                if per_sample <= COPY_LIMIT_BYTES:
                    values = np.asarray(data[:])[np.maximum(idx, 0)]
                    values[~valid] = np.zeros((), dtype=values.dtype)
                    o.create_array("data", data=values)
        else:
            for key in g.array_keys():
                if key == "t":
                    continue
                arr = g[key]
                if arr.ndim == 0 or arr.shape[0] != len(t_src):
                    continue
                x = np.asarray(arr[:])
                if method == "slerp" and x.ndim == 3 and x.shape[1:] == (4, 4):
                    o.create_array(key, data=resample_poses(t_src, x, t_ref))
                else:
                    o.create_array(key, data=resample_linear(t_src, x, t_ref))
        summary["streams"][name] = {"method": method, "valid": int(valid.sum())}
    return summary
