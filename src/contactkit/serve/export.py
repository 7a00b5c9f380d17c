"""``contactkit serve export CKPT OUT_DIR``: a training checkpoint -> an exported model directory.

Runs on the training machine (the ``export`` extra: ``serve`` plus torch and
onnx). The checkpoint is read with ``torch.load(weights_only=True)``
(:func:`contactkit.checkpoint.load_checkpoint`, the ground-floor format module,
which imports torch only), the plain module is rebuilt by the family's serving
adapter (:mod:`contactkit.serve.families`, no Lightning), and the directory
described in :mod:`contactkit.serve.spec` is written to a temporary sibling
and renamed into place, so OUT_DIR is either complete or absent.

Each ONNX graph is traced with the legacy exporter (``dynamo=False``, dynamic
axes for every symbolic size) and then checked against the torch module on
fresh random inputs whose sizes differ from the traced ones, so a size baked
into the graph by tracing fails the export rather than the robot.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from contactkit.errors import ContactkitError, require
from contactkit.serve import spec as S
from contactkit.serve.families import ExportModule, get_serve_family

ONNX_OPSET = 17
PARITY_ATOL = 1e-4
# Sizes used to trace the graphs and (different, to catch baked-in sizes) to check them.
TRACE_SIZES = {"B": 2, "P": 64, "seed": 0}
CHECK_SIZES = {"B": 5, "P": 97, "seed": 1}


def export_model(checkpoint: Path, out_dir: Path, *, metrics: Path | None = None, onnx: bool = True,
                 overwrite: bool = False, parity_atol: float = PARITY_ATOL) -> Path:
    """Write the exported-model directory for ``checkpoint`` at ``out_dir``; returns out_dir.

    metrics: an eval ``metrics.json`` for card.md and config.json (default:
    ``eval/metrics.json`` beside the checkpoint, when present). onnx=False
    skips the ONNX graphs (the torch runtime does not need them). Raises
    ContactkitError when out_dir exists (unless overwrite), the family cannot
    be served, or an ONNX graph differs from torch by more than parity_atol.
    Needs the ``export`` extra (``serve`` plus torch and onnx).
    """
    torch = require("torch", "export")
    from safetensors.torch import save_file

    from contactkit import __version__
    from contactkit.checkpoint import load_checkpoint

    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise ContactkitError(f"{out_dir} exists; choose a new directory or pass --overwrite")
    ckpt = load_checkpoint(checkpoint)
    family = get_serve_family(ckpt["family"])
    model = family.build(ckpt["model_config"], ckpt["state_dict"])
    metrics_path = Path(metrics) if metrics else checkpoint.parent / "eval" / "metrics.json"
    eval_metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else None
    if metrics and eval_metrics is None:
        raise ContactkitError(f"{metrics}: no such metrics file")

    with S.staged_model_dir(out_dir) as stage:  # complete or absent
        state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(state, str(stage / S.WEIGHTS_FILE), metadata={"format": S.FORMAT, "family": family.name})
        sort_safetensors_metadata(stage / S.WEIGHTS_FILE)
        (stage / S.STATS_FILE).write_text(json.dumps(ckpt.get("stats") or {}, indent=1, sort_keys=True))
        modules = {}
        for m in family.modules(model):
            entry: dict[str, Any] = {"inputs": m.inputs, "outputs": m.outputs}
            if onnx:
                rel = f"{S.ONNX_DIR}/{m.name}.onnx"
                (stage / S.ONNX_DIR).mkdir(exist_ok=True)
                _export_onnx(m, stage / rel)
                err = onnx_parity(m, stage / rel)
                if not err <= parity_atol:
                    raise ContactkitError(f"export: ONNX {m.name} differs from torch by {err:.3g} "
                                          f"(> {parity_atol}); not exporting a graph that disagrees")
                entry.update(onnx=rel, onnx_opset=ONNX_OPSET, parity_max_abs_err=err, parity_atol=parity_atol)
            modules[m.name] = entry
        config = {
            "format": S.FORMAT, "format_version": S.FORMAT_VERSION,
            "family": family.name, "family_version": str(ckpt.get("family_version", "")),
            "model_config": ckpt["model_config"], "modules": modules,
            "predict": family.predict_spec(model),
            "config": ckpt.get("config") or {},
            "data": {k: (ckpt.get("data") or {}).get(k) for k in ("kind", "manifest_hash")},
            "train": ckpt.get("train") or {}, "metrics": eval_metrics,
            "source": {"checkpoint": checkpoint.name, "sha256": S.sha256_file(checkpoint),
                       "contactkit": ckpt.get("contactkit")},
            "contactkit": __version__, "torch": torch.__version__,
        }
        (stage / S.CONFIG_FILE).write_text(json.dumps(config, indent=1, sort_keys=True, default=_jsonable))
        (stage / S.CARD_FILE).write_text(model_card(config, family.intended_use))
    return out_dir


def sort_safetensors_metadata(path: Path) -> None:
    """Rewrite a safetensors header's ``__metadata__`` with sorted keys, in place and at the same length.

    safetensors writes the metadata from a hash map whose order changes from process to process, so two
    exports of one checkpoint differed in their bytes (and their sha256 in the registry). The header is
    compact JSON padded with spaces to its declared length; only the order of the metadata keys changes.
    """
    import struct

    with open(path, "r+b") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = f.read(n)
        obj = json.loads(header)
        meta = obj.get("__metadata__")
        if not isinstance(meta, dict) or list(meta) == sorted(meta):
            return
        obj["__metadata__"] = dict(sorted(meta.items()))
        text = json.dumps(obj, separators=(",", ":"), ensure_ascii=False).encode()
        if len(text) > n or json.loads(text) != json.loads(header):
            return  # not the compact form we expect: leave the file as safetensors wrote it
        f.seek(8)
        f.write(text + b" " * (n - len(text)))


def _jsonable(obj: Any) -> Any:
    # Resolved configs may hold tuples or paths; anything else is a bug upstream worth seeing as text.
    if isinstance(obj, (tuple, set)):
        return list(obj)
    return str(obj)


def _export_onnx(m: ExportModule, path: Path) -> None:
    import torch

    require("onnx", "export")  # torch.onnx writes the graph with it; say which extra, not torch's message
    require("onnxruntime", "serve")

    inputs = m.example(TRACE_SIZES)
    in_names = [s["name"] for s in m.inputs]
    out_names = [s["name"] for s in m.outputs]
    dynamic = {s["name"]: {i: d for i, d in enumerate(s["shape"]) if isinstance(d, str)}
               for s in (*m.inputs, *m.outputs)}
    with warnings.catch_warnings():
        # Python-side shape checks inside the modules are constant-folded by tracing; that is intended.
        warnings.simplefilter("ignore")
        torch.onnx.export(m.module.eval(), inputs, str(path), input_names=in_names, output_names=out_names,
                          dynamic_axes={k: v for k, v in dynamic.items() if v}, opset_version=ONNX_OPSET,
                          dynamo=False)


def onnx_parity(m: ExportModule, path: Path, sizes: Mapping[str, int] = CHECK_SIZES) -> float:
    """Max |onnxruntime - torch| over all outputs of ``m`` on random inputs of ``sizes``."""
    import numpy as np
    import onnxruntime as ort
    import torch

    inputs = m.example(sizes)
    with torch.no_grad():
        ref = m.module.eval()(*inputs)
    ref = ref if isinstance(ref, tuple) else (ref,)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feed = {s["name"]: x.numpy() for s, x in zip(m.inputs, inputs)}
    got = sess.run([s["name"] for s in m.outputs], feed)
    if len(got) != len(ref):
        raise ContactkitError(f"export: ONNX {m.name} has {len(got)} outputs, torch {len(ref)}")
    return max(float(np.abs(g - r.numpy()).max()) if g.size else 0.0 for g, r in zip(got, ref))


def _scalar_rows(metrics: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    rows = []
    for k, v in sorted(metrics.items()):
        if isinstance(v, Mapping):
            rows.extend(_scalar_rows(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float, str, bool)) and not str(k).endswith(("checkpoint", "hash")):
            rows.append((f"{prefix}{k}", v))
    return rows


def model_card(config: Mapping[str, Any], intended_use: str) -> str:
    """card.md text: data, metrics from eval, intended use, files."""
    data, train, metrics = config.get("data") or {}, config.get("train") or {}, config.get("metrics")
    lines = [f"# {config['family']} model", "",
             f"- family: `{config['family']}` version {config.get('family_version') or '?'}",
             f"- variant: `{config['model_config'].get('variant', '-')}`",
             f"- exported by contactkit {config['contactkit']} (torch {config['torch']}) from "
             f"`{config['source']['checkpoint']}` (sha256 `{config['source']['sha256'][:16]}…`)", "",
             "## Data", "",
             f"- dataset kind: `{data.get('kind')}`",
             f"- manifest hash: `{data.get('manifest_hash')}`",
             f"- training: {train.get('epochs', '?')} epochs, {train.get('steps', '?')} steps, "
             f"best val loss {train.get('best_val')}", "",
             "## Metrics", ""]
    if metrics:
        lines += [f"From eval on split `{metrics.get('split', '?')}`.", "", "| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |"
                  for k, v in _scalar_rows(metrics)[:60]]
    else:
        lines.append("No eval metrics were found next to the checkpoint (run `contactkit train eval`).")
    lines += ["", "## Intended use", "", intended_use or "-", "", "## Modules", "",
              "| module | inputs | outputs | ONNX | parity (max abs err) |", "|---|---|---|---|---|"]
    for name, mod in config["modules"].items():
        ins = ", ".join(f"{s['name']} {S.fmt_shape(s['shape'])}" for s in mod["inputs"])
        outs = ", ".join(f"{s['name']} {S.fmt_shape(s['shape'])}" for s in mod["outputs"])
        err = mod.get("parity_max_abs_err")
        lines.append(f"| {name} | {ins} | {outs} | {mod.get('onnx', '-')} | "
                     f"{'-' if err is None else f'{err:.1e}'} |")
    lines += ["", "Inputs and outputs are SI (m, N, N·m, rad); normalisation is inside the model.", ""]
    return "\n".join(lines)
