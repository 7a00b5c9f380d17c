"""A PointNet training step: the encoder's fused max pool against the plain ReLU-then-amax pool.

The chapter III, IV and V families encode every cloud with ``contactkit.models.pointnet.PointNetEncoder``. Its
pool takes the max over points of the last layer's pre-activation through ``linear_max_pool``, whose backward
reads only each channel's argmax point; the baseline, in the same run and on the same weights and clouds, is
the formulation it replaced (ReLU on every point, then ``amax``, whose backward builds an equality mask over
every point and channel). Both give the same values and gradients (tests/models/test_pointnet.py).

Shapes of ``experiment=cd_cpu``: a batch of 32 windows x 4 clouds = 128 clouds of 256 points, widths 32-64-128,
one thread; forward + backward of a sum of the embedding, rounds interleaved; the median per step.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

NAME = "pointnet"
TITLE = "PointNet training step: fused max pool against ReLU-then-amax"


def measure(rounds: int, clouds: int = 128, points: int = 256, widths=(32, 64, 128)) -> dict:
    import torch

    from contactkit.models.pointnet import PointNetEncoder

    torch.set_num_threads(1)
    torch.manual_seed(0)
    enc = PointNetEncoder(out_dim=64, widths=widths, head=(128,))
    x = torch.randn(clouds, points, 3)

    def ours():
        enc(x).sum().backward()

    def baseline():
        enc.head(enc.point_mlp(x).amax(dim=1)).sum().backward()

    rows = {"fused max pool (ours)": ours, "ReLU then amax (baseline)": baseline}
    for fn in rows.values():  # warm-up, untimed
        fn()
    times: dict[str, list[float]] = {k: [] for k in rows}
    for _ in range(rounds):
        for k, fn in rows.items():
            enc.zero_grad(set_to_none=True)
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    base = med["ReLU then amax (baseline)"]
    table = [{"pool": k, "median ms": round(m * 1e3, 2), "best ms": round(min(times[k]) * 1e3, 2),
              "speed-up over baseline": round(base / m, 2)} for k, m in med.items()]
    notes = (f"{clouds} clouds of {points} points, widths {'-'.join(map(str, widths))}, one thread, forward + "
             f"backward of the summed embedding, {rounds} interleaved rounds after one warm-up each; median and "
             "best per step. Baseline in the same run: the same encoder and clouds pooled as before "
             "(ReLU on every point, then amax). Equal values and gradients: tests/models/test_pointnet.py.")
    return {"table": table, "notes": notes,
            "figures": {"ours_ms": round(med["fused max pool (ours)"] * 1e3, 3), "baseline_ms": round(base * 1e3, 3),
                        "speedup": round(base / med["fused max pool (ours)"], 3)}}


def run(quick: bool, workdir: Path) -> dict:
    """The benchmark entry point (see :mod:`benchmarks.run`): quick 5 rounds, full 30."""
    return measure(5 if quick else 30)
