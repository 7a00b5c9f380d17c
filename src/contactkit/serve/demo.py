"""The demo's shipping step: export -> push -> @production -> service -> HTTP pull -> one MPPI command.

``make demo`` calls :func:`demo_roundtrip` after training. Everything runs on
this machine (the service on 127.0.0.1), but every hop is the one the robot PC
uses: the pull goes over HTTP with a bearer token into a fresh directory,
sha256-verified, and the controller runs from that pulled copy.
"""

from __future__ import annotations

import secrets
import time
from pathlib import Path
from typing import Any

import numpy as np


def _observation(n_points: int, n_hist: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A plausible synthetic observation: a tool edge 10 cm below E, light contact wrench, a goal line.

    Returns points (P, 3) m in E, wrench_hist (H, 6) N / N·m in E, goal (2, 3) m in E.
    The demo checks the shipping path, not the plan's quality, so the data need only be in range.
    """
    rng = np.random.default_rng(seed)
    y = np.linspace(-0.04, 0.04, n_points)
    points = np.stack([rng.normal(0, 0.002, n_points), y, -0.10 + rng.normal(0, 0.002, n_points)], -1)
    wrench = np.tile([0.0, 0.0, 2.0, 0.0, 0.0, 0.0], (n_hist, 1)) + rng.normal(0, 0.05, (n_hist, 6))
    goal = np.array([[0.01, -0.03, -0.105], [0.01, 0.03, -0.105]])
    return points.astype(np.float32), wrench.astype(np.float32), goal


def demo_roundtrip(checkpoint_path: Path, workdir: Path, name: str = "demo-contact-dynamics") -> dict[str, Any]:
    """Ship ``checkpoint_path`` through export, registry, service and robot-side pull; plan one step.

    Writes under ``workdir``: ``export/`` (the exported model), ``registry/``
    (a local store), ``service-cache/`` and ``robot-cache/`` (the two pull
    caches) and ``robot-model/`` (the pulled copy the controller runs from).
    Returns {name, version, alias, url, export_dir, pulled_dir, action (6,),
    predict_max_abs_diff (HTTP predict vs the pulled model, same inputs), seconds}.
    """
    import httpx

    from contactkit.models.mppi import MPPIConfig, MPPIController
    from contactkit.serve.export import export_model
    from contactkit.serve.registry import Registry
    from contactkit.serve.runtime import load_dir
    from contactkit.serve.service import BackgroundServer, create_app
    from contactkit.serve.spec import tensor_to_b64

    t0 = time.perf_counter()
    workdir = Path(workdir)
    export_dir = export_model(Path(checkpoint_path), workdir / "export", overwrite=True)
    local = Registry(workdir / "registry", cache_dir=workdir / "local-cache")
    version = local.push(export_dir, name)["version"]
    local.alias(name, version, "production")

    token = secrets.token_urlsafe(16)
    app = create_app(workdir / "registry", token=token, cache_dir=workdir / "service-cache")
    with BackgroundServer(app) as url:
        robot = Registry(url, token=token, cache_dir=workdir / "robot-cache")
        pulled = robot.pull(f"{name}@production", to=workdir / "robot-model")
        model = load_dir(pulled)
        cfg = model.cfg
        points, wrench_hist, goal = _observation(min(cfg.n_points, 256), cfg.n_wrench_hist)
        controller = MPPIController(model, MPPIConfig(n_samples=128, horizon=cfg.horizon, seed=0))
        action = controller.command(points, wrench_hist, goal)

        # The service answers for @production with the same numbers as the pulled copy.
        actions = np.zeros((1, cfg.horizon, 6), np.float32)
        actions[0, :, 2] = -0.002
        inputs = {"points": tensor_to_b64(points[None]), "actions": tensor_to_b64(actions)}
        if cfg.uses_wrench:
            inputs["wrench_hist"] = tensor_to_b64(wrench_hist[None])
        resp = httpx.post(f"{url}/v1/models/{name}@production/predict", json={"inputs": inputs},
                          headers={"Authorization": f"Bearer {token}"}, timeout=60)
        resp.raise_for_status()
        served = np.asarray(resp.json()["outputs"]["line_W"])
        local_out = model.rollout(points[None], wrench_hist[None], actions)["line_W"].numpy()
    return {"name": name, "version": version, "alias": "production", "url": url,
            "export_dir": str(export_dir), "pulled_dir": str(pulled), "action": action.tolist(),
            "served_version": resp.json()["version"],
            "predict_max_abs_diff": float(np.abs(served - local_out).max()),
            "seconds": time.perf_counter() - t0}
