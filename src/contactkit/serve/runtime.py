"""Robot-side runtime: load an exported model (a directory or ``name@alias``) into its predictor.

Needs only the core install plus the ``serve`` extra (safetensors,
onnxruntime, httpx, fsspec): no torch, Lightning, Hydra, zarr, webdataset,
open3d, Ray or Drake. Two backends:

- ``onnx``: the family's onnxruntime runner, ``run(module, inputs)`` on numpy
  arrays. Never imports torch.
- ``torch``: the full predictor over the plain module (``encode`` / ``step`` /
  ``decode`` / ``rollout``, what :class:`~contactkit.models.mppi.MPPIController`
  plans with); needs torch (the ``export`` extra).

``auto`` (the default) is ``torch`` where torch is installed, else ``onnx``.
Weights come from ``model.safetensors`` (no unpickling); a directory that was
pulled from a registry is re-verified against its ``MANIFEST.json`` first.

    from contactkit.serve import load
    from contactkit.models.mppi import MPPIController

    model = load("spatula@production", registry="http://lab-server:8080")
    controller = MPPIController(model)
    action = controller.command(points_E, wrench_hist_E, goal_lines_W, X_WE)

    runner = load("spatula@production", backend="onnx")   # the robot PC without torch
    out = runner.run("rollout", {"points": P, "wrench_hist": H, "actions": A})
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from contactkit.errors import ContactkitError, MissingExtraError
from contactkit.serve import spec as S
from contactkit.serve.families import check_export as check_declared
from contactkit.serve.families import get_serve_family, torch_available

BACKENDS = ("auto", "torch", "onnx")


def resolve_backend(backend: str) -> str:
    """``torch`` or ``onnx`` for ``backend`` (``auto``: torch where it is installed, else onnx)."""
    if backend not in BACKENDS:
        raise ContactkitError(f"backend {backend!r} is not {' | '.join(BACKENDS)}")
    if backend == "auto":
        return "torch" if torch_available() else "onnx"
    return backend


def has_onnx(config: dict) -> bool:
    """Whether every module of an exported config.json has an ONNX graph (not exported with --no-onnx)."""
    modules = config.get("modules")
    return bool(modules) and isinstance(modules, dict) and all(
        isinstance(m, dict) and "onnx" in m for m in modules.values())


def load_dir(model_dir: str | Path, *, device: str = "cpu", verify: bool = True,
             name: str | None = None, version: int | None = None, backend: str = "auto") -> Any:
    """The family's predictor for an exported model directory.

    verify: when the directory holds a registry ``MANIFEST.json`` (a pull),
    check every file's sha256 before loading. name/version default to the
    manifest's. backend: ``torch`` (the full predictor, what controllers use;
    needs torch), ``onnx`` (the family's onnxruntime runner: ``run(module,
    inputs)`` only, what the service uses; no torch: the weights' header is
    checked against the config, the graphs carry their own weights) or
    ``auto`` (torch when installed, else onnx). device: torch backend only. An estimator family
    (``ServeFamily.estimator``, e.g. ``tacgraph``) has no network: its ``runner`` answers whichever
    backend was asked for.
    """
    from contactkit.serve.registry import check_export, read_manifest, verify_tree

    backend = resolve_backend(backend)
    model_dir = Path(model_dir)
    config = S.read_config(model_dir)  # refuses a config.json naming a path outside model_dir
    manifest = read_manifest(model_dir)
    if manifest is not None:
        if verify:
            verify_tree(model_dir, manifest)
            check_export(model_dir, manifest, config)
        name = name or manifest.get("name")
        version = version if version is not None else manifest.get("version")
    weights = model_dir / S.WEIGHTS_FILE
    if not weights.is_file():
        raise ContactkitError(f"{model_dir}: no {S.WEIGHTS_FILE}")
    family = get_serve_family(config["family"])
    if getattr(family, "estimator", False):  # no network: the same numpy runtime whichever backend
        check_declared(model_dir, config)
        return family.runner(model_dir, config, name=name, version=version)
    if backend == "onnx" and not has_onnx(config):
        raise ContactkitError(f"{model_dir}: exported without ONNX graphs (--no-onnx), so only the torch "
                              "backend runs it" + ("" if torch_available() else
                                                   "; torch is not installed: pip install 'contactkit[export]'"))
    if backend == "torch" and not torch_available():
        hint = "or load it with backend='onnx'" if has_onnx(config) else "this export has no ONNX graphs (--no-onnx)"
        raise MissingExtraError(f"{model_dir}: the torch backend needs torch, which is not installed: "
                                f"pip install 'contactkit[export]' ({hint})")
    # The declared model against the limits and the weights' header before anything is loaded or built:
    # a config that declares a huge network fails here, whichever backend and caller.
    check_declared(model_dir, config)
    if backend == "onnx":
        return family.onnx_runner(model_dir, config, name=name, version=version)
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        state = load_file(str(weights), device="cpu")
    except (SafetensorError, OSError) as exc:
        raise ContactkitError(f"{weights}: not a readable safetensors file ({exc})") from exc
    model = family.build(config["model_config"], state).to(device)
    return family.predictor(model, config, name=name, version=version)


def load(ref_or_dir: str | Path, *, registry: str | None = None, token: str | None = None,
         cache_dir: str | Path | None = None, device: str = "cpu", backend: str = "auto") -> Any:
    """Predictor from a directory or a registry reference (``name@production``, ``name:3``).

    A reference is pulled (sha256-verified) into the local cache first; a
    cached version loads without the network, and an alias falls back to its
    last cached resolution when the registry is unreachable. registry:
    store URL (default ``$CONTACTKIT_REGISTRY``); token: for an http(s)
    registry (default ``$CONTACTKIT_TOKEN``); backend: as :func:`load_dir` (``auto``: the torch
    predictor where torch is installed, else the onnxruntime runner).
    """
    from contactkit.serve.registry import Registry, parse_ref

    path = Path(ref_or_dir)
    if path.is_dir():
        return load_dir(path, device=device, backend=backend)
    if isinstance(ref_or_dir, Path) or "/" in str(ref_or_dir):
        raise ContactkitError(f"{ref_or_dir}: no such model directory")
    ref = parse_ref(str(ref_or_dir))
    reg = Registry(registry, token=token, cache_dir=cache_dir)
    version = reg.resolve(ref)
    # pull() hands back a directory it has just verified, so loading does not hash it again.
    return load_dir(reg.pull(f"{ref.name}:{version}"), device=device, verify=False, name=ref.name,
                    version=version, backend=backend)
