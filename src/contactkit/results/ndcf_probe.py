"""Does NDCF's test-time code carry contact information? The eval-only probes of issue 33's H1.

For a held-out trial the code φ̂ comes from Eq. 4.6 (mean |SDF| of the partial points + η‖φ‖², Adam). H1 says
φ̂ shrinks towards 0 because the data term's gradient in φ is weaker than the prior's, so the patch the contact
field T draws at φ̂ is about the one it draws at φ = 0. The probes measure it:

- :func:`code_probe` (one held-out trial): ‖φ̂‖; at φ̂ the norms of the two gradients of Eq. 4.6 in φ, the
  data term's and the prior's (2ηφ̂); the Table 4.1 numbers (geometry CD, IoU, patch CD against every stored
  label) with the mesh and patch drawn at φ̂, at φ = 0 and at a train trial's code. A code that carries contact
  information gives a patch at φ̂ better than at 0 and than at another trial's code.
- :func:`train_code_recovery` (a train trial, whose code was learned in training): Eq. 4.6 from its own partial
  cloud and wrench; the cosine of the inferred code to the learned one, both norms, and the patch CD at each. If
  Eq. 4.6 cannot find the learned code where it exists, test-time inference, not T, is what fails.

Both run the model as evaluation does (:func:`contactkit.train.ndcf.predict`, the same ``InferenceConfig`` and
seeds), so a probe's patch at φ̂ is the evaluation's.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from contactkit.models.ndcf import NdcfModel
from contactkit.train.ndcf import InferenceConfig, infer_code, predict, trial_inputs
from contactkit.train.ndcf_eval import score_trial

__all__ = ["code_probe", "train_code_recovery", "eq46_gradients"]

#: the Table 4.1 numbers a probe keeps of each prediction
SCORES = ("geometry_cd_mm2", "iou", "patch_cd_mm2", "patch_cd_band_mm2", "patch_cd_drake_mm2")


def eq46_gradients(model: NdcfModel, partial: torch.Tensor, wrench: torch.Tensor, phi: torch.Tensor,
                   eta: float) -> tuple[float, float]:
    """The norms of the gradients in φ of Eq. 4.6's data term (mean |SDF| over the points) and prior (η‖φ‖²)
    at ``phi`` (1, L)."""
    phi = phi.detach().clone().requires_grad_(True)
    req = [p.requires_grad for p in model.parameters()]
    for p in model.parameters():
        p.requires_grad_(False)
    try:
        with torch.enable_grad():
            data = model.sdf(partial, phi, wrench).abs().mean()
            (g,) = torch.autograd.grad(data, phi)
    finally:
        for p, r in zip(model.parameters(), req):
            p.requires_grad_(r)
    return float(g.norm()), float((2.0 * eta * phi.detach()).norm())


def _scores(model, trial, icfg, rng, code) -> dict[str, float | None]:
    row = score_trial(predict(model, trial, icfg, rng=rng, code=code), trial, rng=rng)
    return {k: row.get(k) for k in SCORES if k in row}


def code_probe(model: NdcfModel, trial: Mapping[str, Any], icfg: InferenceConfig | None = None,
               rng: int | None = None, other_code: np.ndarray | None = None) -> dict[str, Any]:
    """H1 on one held-out trial: the inferred code's norm and gradients, and the predictions at φ̂, 0 and
    ``other_code`` (a train trial's learned code; skipped when None). ``rng``: the trial's seed (default its
    ``trial`` index, as evaluation)."""
    icfg = icfg or InferenceConfig()
    rng = int(trial.get("trial", 0)) if rng is None else int(rng)
    partial, wrench = trial_inputs(trial, icfg, rng)
    phi = infer_code(model, partial, wrench, icfg, generator=torch.Generator().manual_seed(rng))
    eta = model.cfg.eta if icfg.eta is None else icfg.eta
    g_data, g_prior = eq46_gradients(model, partial, wrench, phi, eta)
    out: dict[str, Any] = {"key": trial.get("__key__"), "phi_norm": float(phi.norm()), "grad_data": g_data,
                           "grad_prior": g_prior, "at": {}}
    codes = {"inferred": phi[0], "zero": torch.zeros_like(phi[0])}
    if other_code is not None:
        codes["other_train_code"] = torch.as_tensor(np.asarray(other_code, np.float32))
    for name, code in codes.items():
        out["at"][name] = _scores(model, trial, icfg, rng, code)
    return out


def train_code_recovery(model: NdcfModel, trial: Mapping[str, Any], icfg: InferenceConfig | None = None) -> dict:
    """Eq. 4.6 on a train trial (its row ``trial`` of the learned codes): cosine of the inferred code to the
    learned one, both norms, and the Table 4.1 numbers at each."""
    icfg = icfg or InferenceConfig()
    i = int(trial["trial"])
    learned = model.codes.weight[i].detach()
    partial, wrench = trial_inputs(trial, icfg, i)
    phi = infer_code(model, partial, wrench, icfg, generator=torch.Generator().manual_seed(i))[0]
    cos = float(torch.nn.functional.cosine_similarity(phi, learned, dim=0))
    return {"key": trial.get("__key__"), "trial": i, "cosine": cos, "phi_norm": float(phi.norm()),
            "learned_norm": float(learned.norm()),
            "at": {"inferred": _scores(model, trial, icfg, i, phi), "learned": _scores(model, trial, icfg, i, learned)}}


def summarise_probes(held_out: list[dict], train: list[dict]) -> dict[str, Any]:
    """The H1 figures over trials: median ‖φ̂‖ against the learned codes' median norm, the median ratio of
    Eq. 4.6's data gradient to its prior's at φ̂, and per label the patch CD at φ̂ minus that at 0 (and at another
    trial's code, and, on train trials, at the learned code) as a mean with its paired 95 % bootstrap interval."""
    from contactkit.results.bootstrap import paired_ci

    def diff(rows, a, b, key):
        pairs = [(r["at"][a].get(key), r["at"][b].get(key)) for r in rows if a in r["at"] and b in r["at"]]
        pairs = [(x, y) for x, y in pairs if x is not None and y is not None]
        if not pairs:
            return None
        mean, lo, hi = paired_ci(np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]))
        return {"mean": mean, "low": lo, "high": hi, "n": len(pairs)}

    labels = [k for k in ("patch_cd_mm2", "patch_cd_band_mm2", "patch_cd_drake_mm2")
              if any(k in r["at"].get("inferred", {}) for r in held_out + train)]
    out: dict[str, Any] = {"held_out": len(held_out), "train": len(train)}
    if held_out:
        out["phi_norm_median"] = float(np.median([r["phi_norm"] for r in held_out]))
        out["grad_ratio_median"] = float(np.median([r["grad_data"] / max(r["grad_prior"], 1e-30) for r in held_out]))
        out["inferred_minus_zero"] = {k: diff(held_out, "inferred", "zero", k) for k in labels}
        out["inferred_minus_other_code"] = {k: diff(held_out, "inferred", "other_train_code", k) for k in labels}
    if train:
        out["train_cosine_median"] = float(np.median([r["cosine"] for r in train]))
        out["train_phi_norm_median"] = float(np.median([r["phi_norm"] for r in train]))
        out["learned_norm_median"] = float(np.median([r["learned_norm"] for r in train]))
        out["train_inferred_minus_learned"] = {k: diff(train, "inferred", "learned", k) for k in labels}
    return out


def run_probes(checkpoint, data_dir, split: str = "val", limit: int | None = None, train_limit: int = 50,
               eval_overrides: Mapping[str, Any] | None = None, progress: bool = True) -> dict[str, Any]:
    """:func:`code_probe` on the first ``limit`` trials of ``split`` (rotation copy 0, as evaluation) and
    :func:`train_code_recovery` on ``train_limit`` train trials, with the checkpoint's eval settings (and
    ``eval_overrides``); returns {"held_out": rows, "train": rows, "summary": :func:`summarise_probes`}."""
    from contactkit.train.checkpoint import load_checkpoint, load_model
    from contactkit.train.ndcf_data import load_split

    ckpt = load_checkpoint(checkpoint)
    model, _ = load_model(checkpoint)
    ecfg = {**dict((ckpt.get("config") or {}).get("eval") or {}), **dict(eval_overrides or {})}
    icfg = InferenceConfig.from_mapping(ecfg)
    if icfg.eps is None and ecfg.get("select_eps"):
        icfg = InferenceConfig.from_mapping({**ecfg, "eps": model.cfg.contact_threshold})
    trials = [t for t in load_split(data_dir, split) if int(t.get("rotation", 0)) == 0][:limit]
    train = [t for t in load_split(data_dir, "train") if int(t.get("rotation", 0)) == 0][:train_limit]
    codes = model.codes.weight.detach().numpy()
    held, rec = [], []
    for i, t in enumerate(trials):
        # another trial's learned code: a train row picked by the trial's own index (the same for every run)
        held.append(code_probe(model, t, icfg, other_code=codes[int(t.get("trial", i)) % len(codes)]))
        if progress:
            print(f"[contactkit] probe {split} {i + 1}/{len(trials)} {t.get('__key__')}: |phi| "
                  f"{held[-1]['phi_norm']:.3f}", flush=True)
    for i, t in enumerate(train):
        rec.append(train_code_recovery(model, t, icfg))
        if progress:
            print(f"[contactkit] probe train {i + 1}/{len(train)} {t.get('__key__')}: cos {rec[-1]['cosine']:.3f}",
                  flush=True)
    return {"held_out": held, "train": rec, "summary": summarise_probes(held, rec),
            "inference": {k: v for k, v in icfg.__dict__.items()}}


def main(argv=None) -> int:
    """``python scripts/ndcf_h1_probe.py --checkpoint RUN/checkpoint.pt --data DATA [--split val] [--limit N]
    [--train 50] [--out FILE.json] [eval.KEY=VALUE ...]``: the probes, their rows in FILE.json, the summary
    printed."""
    import argparse
    import json
    from pathlib import Path

    import ast

    def parse_scalar(text: str):
        low = text.strip().lower()
        if low in ("true", "false", "null", "none"):
            return {"true": True, "false": False}.get(low)
        try:
            return ast.literal_eval(text)
        except (ValueError, SyntaxError):
            return text

    ap = argparse.ArgumentParser(description="Issue 33, H1: does NDCF's test-time code carry contact information?")
    ap.add_argument("--checkpoint", required=True, type=Path)
    ap.add_argument("--data", required=True, type=Path, help="the ndcf dataset the run was trained on")
    ap.add_argument("--split", default="val", help="held-out trials to probe (never test: a diagnosis informs choices)")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--train", type=int, default=50, help="train trials for the code recovery of Eq. 4.6")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("overrides", nargs="*", help="eval.KEY=VALUE, as contactkit train eval takes them")
    args = ap.parse_args(argv)
    over = {}
    for o in args.overrides:
        key, sep, value = o.partition("=")
        if not sep or not key.startswith("eval."):
            ap.error(f"override {o!r}: expected eval.KEY=VALUE")
        over[key[5:]] = parse_scalar(value)
    res = run_probes(args.checkpoint, args.data, args.split, args.limit, args.train, over)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1, default=float) + "\n")
    print(json.dumps(res["summary"], indent=1))
    return 0
