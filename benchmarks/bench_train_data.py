"""Training data reading: shards decoded every epoch against ``cache_samples=true``.

A small model's epoch spends a good part of its time reading tar members and
decoding ``.npy`` arrays. ``cache_samples=true`` keeps the decoded samples in
memory after the first epoch and yields the same samples in the same order.
This benchmark generates spatula episodes with ``contactkit sim spatula``,
runs the ``contact_dynamics`` job (clouds of 512 points, as the ``cd_cpu``
preset stores them) and measures, at one torch thread:

* the train loader alone (``ShardDataModule``, batches collated): seconds per
  epoch after the first, reading the shards (the baseline) and from the cache;
* ``contactkit train fit experiment=cd_cpu`` for a few epochs both ways: the
  wall time, and whether the two runs saved the same weights (they must: the
  cache changes no batch).
"""

from __future__ import annotations

import time
from pathlib import Path

NAME = "train_data"
TITLE = "Training data: shards decoded each epoch vs cache_samples"


def _dataset(workdir: Path, episodes: int, steps: int) -> Path:
    from contactkit.pipeline import jobs
    from contactkit.sim.spatula import generate_spatula_episodes

    raw = workdir / "raw"
    generate_spatula_episodes(raw, episodes=episodes, seed=0, steps=steps)
    rep = jobs.run("contact_dynamics", [f"raw={raw}", f"out={workdir / 'out'}", "samples.n_points=512"])
    if rep.exit_code(False):
        raise RuntimeError(f"contact_dynamics job failed: {rep.errors[:1]}")
    return workdir / "out" / "datasets" / "contact_dynamics"


def _loader_epochs(data: Path, cache: bool, epochs: int) -> list[float]:
    from contactkit.train.datamodule import ShardDataModule

    loader = ShardDataModule(str(data), batch_size=32, cache=cache).train_dataloader()
    times = []
    for _ in range(epochs):
        t0 = time.perf_counter()
        for _batch in loader:
            pass
        times.append(time.perf_counter() - t0)
    return times


def measure(workdir: Path, episodes: int, steps: int, loader_epochs: int, fit_epochs: int) -> dict:
    import torch

    from contactkit.datasets.shards import read_manifest
    from contactkit.train.fit import compose, fit

    workdir = Path(workdir)
    data = _dataset(workdir, episodes, steps)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows, fig, weights = [], {}, {}
    try:
        for cache in (False, True):
            label = "cache_samples=true" if cache else "shards each epoch (baseline)"
            key = "cache" if cache else "plain"
            ep = _loader_epochs(data, cache, loader_epochs)
            later = sum(ep[1:]) / len(ep[1:])
            t0 = time.perf_counter()
            res = fit(compose("train", [f"data={data}", "experiment=cd_cpu", f"trainer.max_epochs={fit_epochs}",
                                        f"run_dir={workdir / key}", "logger=csv",
                                        "trainer.enable_progress_bar=false", "eval_after_fit=false",
                                        f"cache_samples={cache}"]))
            fit_s = time.perf_counter() - t0
            weights[cache] = torch.load(res["checkpoint"], weights_only=True)["state_dict"]
            rows.append({"data reading": label, "loader s, epoch 1": round(ep[0], 2),
                         "loader s/epoch, later": round(later, 3), f"fit s ({fit_epochs} epochs)": round(fit_s, 1)})
            fig[f"{key}_loader_later_s"] = round(later, 4)
            fig[f"{key}_fit_s"] = round(fit_s, 2)
    finally:
        torch.set_num_threads(threads)
    same = all(torch.equal(weights[True][k], weights[False][k]) for k in weights[True])
    for r in rows:
        r["same weights"] = "yes" if same else "NO"
    fig["loader_speedup_later_epochs"] = round(fig["plain_loader_later_s"] / fig["cache_loader_later_s"], 1)
    fig["fit_ratio_cache_over_plain"] = round(fig["cache_fit_s"] / fig["plain_fit_s"], 3)
    fig["same_weights"] = int(same)  # 1: the two runs saved identical tensors
    n_train = read_manifest(data)["splits"]["train"]["samples"]
    notes = (f"{episodes} generated spatula episodes x {steps} actions, the `contact_dynamics` job with 512-point "
             f"clouds: {n_train} train windows. Loader: the train split's batches of 32, collated, "
             f"{loader_epochs} epochs; epoch 1 fills the cache, so the later epochs are the comparison. Fit: "
             f"`experiment=cd_cpu` (256 of the 512 points per batch, `resample_points`), {fit_epochs} epochs, "
             "validation included, one torch thread, the same seed both ways; 'same weights' compares the two "
             "saved checkpoints tensor by tensor. Baseline: the same loader and fit reading the shards each epoch.")
    return {"table": rows, "notes": notes, "figures": fig}


def run(quick: bool, workdir: Path) -> dict:
    if quick:
        return measure(workdir, episodes=6, steps=12, loader_epochs=3, fit_epochs=2)
    return measure(workdir, episodes=40, steps=30, loader_epochs=4, fit_epochs=4)
