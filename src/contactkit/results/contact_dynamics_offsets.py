#!/usr/bin/env python
"""Where the world-frame line error of contact-dynamics runs comes from: offsets, thresholds, ensembles.

    python scripts/contact_dynamics_offsets.py --work results-work/contact_dynamics [--split test] RUN...

The eval measures lines in W after the model's own pose propagation (3.3.1), so a future-step line error
is part line in E and part pose. For each RUN (a run folder with ``checkpoint.pt`` trained on the shards
of ``<work>/out``) this prints, per horizon step, the mean line error in W (mm, in-contact windows,
against the labels, as the eval) with the poses propagated by

- the model's own offsets Δa (the eval's number),
- the data's offsets (the realised ones: what is left is the line in E),
- the data's translation and the model's rotation, and the other way round,
- ``K⁻¹ · wrench`` with K the scene's impedance stiffness (``truth/scene.json``), from the model's
  predicted wrench and from the labelled one (the scene's offset is that, up to sensor noise),

the median line error and the share of its sum from windows over 15 mm, the line error with its own
offsets per tool (each episode's ``truth/tool.json``), the mean
force and torque error per step (the force error in contact also split, in W, into its part
along the table normal and its part along the table), and the balanced contact accuracy at the 0.5 threshold and
at the per-step threshold that is best on the val split. With more than one RUN it also scores their
ensemble: contact probabilities averaged, and the world-frame lines averaged after putting each run's
endpoints in the order of the first run's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch


def _load_split(data: Path, split: str) -> tuple[list[dict], dict[str, torch.Tensor]]:
    from contactkit.datasets.loader import ShardDataset

    samples = list(ShardDataset(data, split, shuffle=False, rank=0, world_size=1))
    if not samples:
        raise SystemExit(f"{data}: split {split!r} has no windows")
    keys = ("points", "wrench_hist", "action", "X_WE", "delta_a", "wrench", "line", "prev_wrench", "prev_action")
    batch = {k: torch.as_tensor(np.stack([s[k] for s in samples])) for k in keys if k in samples[0]}
    batch["contact"] = torch.as_tensor(np.stack([s["contact"] for s in samples]).astype(bool))
    return samples, batch


def _rollout(model, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    from contactkit.models.contact_dynamics import encoder_inputs

    with torch.no_grad():
        return model.unroll(model.encode(b["points"][:, 0], **encoder_inputs(model.cfg, b, 0)), b["action"],
                            b["X_WE"][:, 0])


def _line_errs_mm(line_W: np.ndarray, label_W: np.ndarray, contact: np.ndarray) -> list[np.ndarray]:
    """Per step, the line error (mm) of each window in contact there."""
    from contactkit.pipeline.labelers.contact_line import line_error

    return [line_error(line_W[contact[:, t], t], label_W[contact[:, t], t]) * 1e3 for t in range(contact.shape[1])]


def _line_err_mm(line_W: np.ndarray, label_W: np.ndarray, contact: np.ndarray) -> list[float]:
    return [float(e.mean()) for e in _line_errs_mm(line_W, label_W, contact)]


def _bacc(prob: np.ndarray, contact: np.ndarray, threshold) -> list[float]:
    from contactkit.train.contact_dynamics import balanced_accuracy

    th = np.broadcast_to(np.asarray(threshold, dtype=float), (contact.shape[1],))
    return [float(balanced_accuracy(prob[:, t] > th[t], contact[:, t])) for t in range(contact.shape[1])]


def _fmt(values, digits: int = 2) -> str:
    return " / ".join(f"{v:.{digits}f}" for v in values)


def main(argv: list[str] | None = None) -> int:
    from contactkit.models.contact_dynamics import line_to_world, propagate_poses
    from contactkit.sim.spatula import episode_tools
    from contactkit.train.checkpoint import load_model

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="work folder with out/ and raw/")
    ap.add_argument("--split", default="test")
    ap.add_argument("runs", nargs="+", type=Path)
    args = ap.parse_args(argv)
    data = args.work / "out" / "datasets" / "contact_dynamics"
    scenes = sorted((args.work / "raw").glob("*/truth/scene.json"))
    if not scenes:
        raise SystemExit(f"{args.work / 'raw'}: no truth/scene.json (only contactkit sim spatula episodes have one)")
    K = np.asarray(json.loads(scenes[0].read_text())["params"]["impedance_stiffness"], dtype=np.float64)
    k_inv = torch.as_tensor(1.0 / K)

    samples, b = _load_split(data, args.split)
    _, bv = _load_split(data, "val")
    tool_of = episode_tools(args.work / "raw")
    tools = np.array([tool_of.get(sm["__key__"].split("__")[0], "?") for sm in samples])
    contact = b["contact"].numpy()
    label_W = line_to_world(b["X_WE"], b["line"].double()).numpy()
    ths = np.linspace(0.05, 0.95, 91)
    probs, lines = [], []
    for run in args.runs:
        model, _ = load_model(run / "checkpoint.pt")
        out = _rollout(model, b)
        own, data_da = out["delta_a"].double(), b["delta_a"].double()
        line_E = out["line"].double()

        def err(delta: torch.Tensor) -> str:
            X = propagate_poses(b["X_WE"][:, 0], b["action"], delta)
            return _fmt(_line_err_mm(line_to_world(X, line_E).numpy(), label_W, contact))

        def mix(translation: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
            return torch.cat([translation[..., :3], rotation[..., 3:]], dim=-1)

        print(f"{run} ({args.split}), line error in W (mm) by step, poses propagated by:")
        print(f"  its own offsets               {err(own)}")
        print(f"  the data's offsets            {err(data_da)}")
        print(f"  data translation, own rotation {err(mix(data_da, own))}")
        print(f"  own translation, data rotation {err(mix(own, data_da))}")
        print(f"  K^-1 * its predicted wrench   {err(out['wrench'][:, 1:].double() * k_inv)}")
        print(f"  K^-1 * the labelled wrench    {err(b['wrench'][:, 1:].double() * k_inv)}")
        dw = (out["wrench"] - b["wrench"]).double()
        own_W = line_to_world(propagate_poses(b["X_WE"][:, 0], b["action"], own), line_E).numpy()
        # How heavy the tail is: the windows over 15 mm (one corner against the whole edge, mostly).
        errs = _line_errs_mm(own_W, label_W, contact)
        print(f"  median (its own offsets)      {_fmt([float(np.median(e)) for e in errs])}")
        print(f"  share of the sum over 15 mm   {_fmt([float(e[e > 15].sum() / e.sum()) for e in errs])} "
              f"({' / '.join(str(int((e > 15).sum())) for e in errs)} windows of "
              f"{' / '.join(str(len(e)) for e in errs)})")
        for tool in sorted(set(tools)):
            m = tools == tool
            print(f"  {tool + ' (its own offsets)':30s}{_fmt(_line_err_mm(own_W[m], label_W[m], contact[m]))}")
        print(f"  force error (N)               {_fmt(dw[..., :3].norm(dim=-1).mean(0).tolist())}")
        print(f"  torque error (N*m)            {_fmt(dw[..., 3:].norm(dim=-1).mean(0).tolist(), 3)}")
        # The force error in W, in contact: along the table normal (z_W) and along the table.
        f_W = torch.einsum("ntij,ntj->nti", b["X_WE"][..., :3, :3].double(), dw[..., :3])
        in_contact = torch.as_tensor(contact)
        normal = [float(f_W[in_contact[:, t], t, 2].abs().mean()) for t in range(contact.shape[1])]
        along = [float(f_W[in_contact[:, t], t, :2].norm(dim=-1).mean()) for t in range(contact.shape[1])]
        true_W = torch.einsum("ntij,ntj->nti", b["X_WE"][..., :3, :3].double(), b["wrench"][..., :3].double())
        size = [float(true_W[in_contact[:, t], t].norm(dim=-1).mean()) for t in range(contact.shape[1])]
        tangential = [float(true_W[in_contact[:, t], t, :2].norm(dim=-1).mean()) for t in range(contact.shape[1])]
        print(f"  in contact, labelled |F| (N)  {_fmt(size)} (along the table {_fmt(tangential)})")
        print(f"  in contact, along table normal {_fmt(normal)}")
        print(f"  in contact, along the table   {_fmt(along)}")
        prob = out["contact_prob"].numpy()
        prob_v, contact_v = _rollout(model, bv)["contact_prob"].numpy(), bv["contact"].numpy()
        best = [float(ths[int(np.argmax([_bacc(prob_v[:, [t]], contact_v[:, [t]], h)[0] for h in ths]))])
                for t in range(contact.shape[1])]
        print(f"  balanced acc at 0.5           {_fmt(_bacc(prob, contact, 0.5), 3)}")
        print(f"  at the val-best thresholds    {_fmt(_bacc(prob, contact, best), 3)} (thresholds {_fmt(best)})")
        probs.append(prob)
        lines.append(out["line_W"].numpy())
    if len(args.runs) > 1:
        ref, aligned = lines[0], [lines[0]]
        for other in lines[1:]:
            flipped = other[..., ::-1, :]
            keep = (np.linalg.norm(other - ref, axis=-1).sum(-1) <= np.linalg.norm(flipped - ref, axis=-1).sum(-1))
            aligned.append(np.where(keep[..., None, None], other, flipped))
        prob, line_W = np.mean(probs, axis=0), np.mean(aligned, axis=0)
        print(f"ensemble of {len(args.runs)} runs ({args.split}): balanced acc {_fmt(_bacc(prob, contact, 0.5), 3)}, "
              f"line error in W (mm) {_fmt(_line_err_mm(line_W, label_W, contact))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
