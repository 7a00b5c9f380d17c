"""Control rate of MPPI contact servoing (thesis 3.2, 3.3.2, Eq. 3.3) beside pytorch_mppi 0.9.1.

The chapter III controller replans every control step: it encodes the
current tool cloud (P = 512 points) and the last four wrenches into the
latent z, unrolls K = 512 sampled action sequences of horizon H = 3 through
the contact-feature dynamics model, scores them with Eq. 3.3 and executes the
first action of the path-integral mean. The chapter III benchmark issue
sets the target: at least 20 Hz on this CPU (the thesis gives no rate).

This benchmark times that whole step, numpy observation in, numpy action out,
for three controllers driving the *same* :class:`ContactDynamicsModel`:

- ours, :class:`contactkit.models.mppi.MPPIController` with its default
  ``n_iterations`` (3 MPPI updates per command);
- ours with ``n_iterations=1``, the like-for-like row against pytorch_mppi,
  which makes one update per ``command()``;
- ours with ``n_iterations=1`` and ``fused_rollout=False``: the same
  controller scoring samples with the model's generic ``unroll`` instead of
  its fused planning rollout (the code path before the fused one existed), so
  the run also shows what the fused rollout gains;
- :class:`pytorch_mppi.MPPI` (the peer implementation) with the same K, H,
  noise sigma (as the diagonal covariance sigma^2), temperature lambda,
  action bounds and zero initial / shift-fill action. Its state is z with the
  end-effector pose appended (the cost needs the contact line in W), its
  dynamics is :meth:`ContactDynamicsModel.step` plus the 3.3.1 pose
  propagation, and its step-dependent running cost is Eq. 3.3 on the decoded
  line and contact likelihood at step t against goal g_t.

It does so for the A.1 sizes and again for the architecture of the documented
CPU run (``experiment=cd_cpu``: the table plane fitted at encode time, learned
tool keypoints, both carried in the state), which costs more per step.

The controllers are stepped round-robin (one command each, in turn) so that a
burst of load on this shared machine hits all of them alike; rates are only
compared within one run. Both also get a sanity figure: the Eq. 3.3 cost of
the plan each one returns, scored by one shared scorer, on goals the model
reach with a known action sequence (which scores about 0). Weights are untrained (seeded), which is fine for speed;
normalisation statistics of plausible scale are set so that actions and lines
move the untrained network as a trained one's would.

Entry point: :func:`run` (the ``benchmarks.run`` interface); the pieces
(:func:`build_model`, :func:`make_problem`, :class:`PytorchMPPIDriver`,
:func:`plan_cost`) are public so tests can check them against our controller.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from contactkit.errors import ContactkitError
from contactkit.models.contact_dynamics import (
    ContactDynamicsConfig,
    ContactDynamicsModel,
    line_distance,
    line_to_world,
    propagate_poses,
)
from contactkit.models.mppi import MPPIConfig, MPPIController

NAME = "mppi"
TITLE = "MPPI contact servoing: control rate at K=512 x H=3 with cloud encoding, beside pytorch_mppi"

TARGET_HZ = 20.0
"""Control rate the benchmark issue asks of the servoing loop on a 2-core CPU."""

N_POINTS = 512
"""Points in the encoded tool cloud per control step (thesis A.1)."""

SEED = 0

# Dataset-like normalisation scales for the untrained model (SI): with the
# default mean 0 / std 1, a 4 mm action would barely move the network's input
# and every sample would score alike, which would make the cost figure empty.
_STATS = {
    "wrench": {"mean": [0.0, 0.0, 5.0, 0.0, 0.0, 0.0], "std": [2.0, 2.0, 5.0, 0.2, 0.2, 0.1]},
    "line": {"mean": [0.0, 0.0, -0.15], "std": [0.03, 0.03, 0.01]},
    "action": {"mean": [0.0] * 6, "std": [0.004] * 3 + [0.03] * 3},
    "delta_a": {"mean": [0.0] * 6, "std": [0.001] * 3 + [0.01] * 3},
    # read only by models with normalize_points (the cd_cpu preset): a tool cloud some 0.26 m below E
    "points": {"mean": [0.03, -0.02, 0.26], "std": [0.1, 0.1, 0.04]},
}

PRESET = "cd_cpu"
"""The experiment preset of the documented chapter III run, timed beside the A.1 model."""


# --------------------------------------------------------------------------- problem


def build_model(seed: int = SEED, cfg: ContactDynamicsConfig | None = None) -> ContactDynamicsModel:
    """The chapter III model (thesis A.1 sizes unless ``cfg``), untrained but seeded, in eval mode."""
    torch.manual_seed(seed)
    model = ContactDynamicsModel(cfg or ContactDynamicsConfig())
    model.set_normalization(_STATS)
    return model.eval()


def preset_config(experiment: str = PRESET) -> ContactDynamicsConfig:
    """The model configuration of an ``experiment=`` preset, as ``contactkit train fit`` builds it."""
    from contactkit.train.contact_dynamics import model_config_from
    from contactkit.train.fit import compose

    return model_config_from(compose("train", [f"experiment={experiment}", "data=unused"])["model"])


@dataclass
class Problem:
    """One servoing scene: what each control step observes and where it should go (SI, float64 poses)."""

    clouds: np.ndarray
    """(S, P, 3) float32 metres in E: the tool cloud seen at each of S control steps."""
    wrench_hists: np.ndarray
    """(S, 4, 6) float32 N, N·m in E: the wrench history at each step."""
    X_WE: np.ndarray
    """(4, 4) float64 pose of the end effector in W (held fixed: nothing executes the actions)."""
    goals_W: np.ndarray
    """(H, 2, 3) float64 metres in W: goal contact lines g_1..g_H."""
    reference_actions: np.ndarray
    """(H, 6) [m, rad] the action sequence the goals were made from (so they are reachable)."""


def _tool_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    """A spatula-like blade 15 cm below the flange: (n, 3) float32 metres in E."""
    u = rng.uniform(-1.0, 1.0, size=(n, 2))
    blade = np.stack([0.05 * u[:, 0], 0.03 * u[:, 1], -0.15 + 0.002 * rng.standard_normal(n)], axis=-1)
    return blade.astype(np.float32)


def make_problem(
    model: ContactDynamicsModel, n_steps: int, horizon: int = 3, seed: int = SEED, n_points: int = N_POINTS
) -> Problem:
    """A scene whose goals are the model's own prediction under a constant reference action.

    Per step the cloud gets 1 mm sensor noise and the wrench history 0.2 N,
    so each command really encodes a new observation. The reference action
    per step is drawn inside a third of the action bounds, so the goal lies
    within reach of the sampler.
    """
    rng = np.random.default_rng(seed)
    base = _tool_cloud(rng, n_points)
    clouds = base[None] + 0.001 * rng.standard_normal((n_steps, n_points, 3)).astype(np.float32)
    wrench0 = np.array([0.3, -0.2, 6.0, 0.01, -0.02, 0.0], dtype=np.float32)
    wrench_hists = wrench0 + 0.2 * rng.standard_normal((n_steps, 4, 6)).astype(np.float32)
    # Tool pointing down (rotation pi about x), the blade at the table plane z = 0 in W.
    X_WE = np.diag([1.0, -1.0, -1.0, 1.0])
    X_WE[:3, 3] = [0.5, 0.0, 0.15]
    step = np.concatenate([rng.uniform(-0.006, 0.006, 3), rng.uniform(-0.04, 0.04, 3)])
    reference = np.repeat(step[None], horizon, axis=0)
    with torch.no_grad():
        z0 = model.encode(torch.from_numpy(clouds[:1]), torch.from_numpy(wrench_hists[:1]))
        out = model.unroll(
            z0, torch.as_tensor(reference, dtype=torch.float32)[None], torch.as_tensor(X_WE)[None]
        )
    goals = out["line_W"][0, 1:].double().numpy()
    return Problem(clouds, wrench_hists, X_WE, goals, reference)


@torch.no_grad()
def plan_cost(
    model: ContactDynamicsModel, cfg: MPPIConfig, points: np.ndarray, wrench_hist: np.ndarray,
    X_WE: np.ndarray, actions: np.ndarray, goals_W: np.ndarray,
) -> float:
    """Eq. 3.3 cost of one action sequence, scored the way our controller scores it.

    points (P, 3) m in E, wrench_hist (4, 6), X_WE (4, 4), actions (H, 6)
    [m, rad], goals_W (H, 2, 3) m. The one scorer for every controller's plan.
    """
    z0 = model.encode(torch.as_tensor(points, dtype=torch.float32)[None],
                      torch.as_tensor(wrench_hist, dtype=torch.float32)[None])
    out = model.unroll(z0, torch.as_tensor(actions, dtype=torch.float32)[None],
                       torch.as_tensor(X_WE, dtype=torch.float64)[None])
    scorer = MPPIController(model, cfg)
    return float(scorer.cost(out, torch.as_tensor(goals_W, dtype=torch.float64))[0])


# --------------------------------------------------------------------------- pytorch_mppi peer


_BOTTOM_ROW = torch.tensor([0.0, 0.0, 0.0, 1.0])


class PytorchMPPIDriver:
    """:class:`pytorch_mppi.MPPI` driving a :class:`ContactDynamicsModel` with the Eq. 3.3 cost.

    MPPI state s = [z (state_dim), X_WE[:3, :4] row-major (12)] float32, so the
    running cost can put the decoded line in W. ``dynamics(s, a)`` is one
    :meth:`ContactDynamicsModel.step` and X_WE(t+1) = X_WE(t) T(a_t) T(Δa_{t+1});
    ``running_cost(s_{t+1}, a_t, t)`` is d(^W c_l, g_{t+1}) + phi max(0, psi - c_b)
    on the decoded step, so the sum over t = 0..H-1 is Eq. 3.3. Settings are
    taken from an :class:`MPPIConfig` (K, H, sigma, lambda, bounds, seed).
    """

    def __init__(self, model: ContactDynamicsModel, cfg: MPPIConfig):
        try:
            from pytorch_mppi import MPPI
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise ContactkitError("benchmark mppi needs pytorch_mppi: pip install pytorch-mppi==0.9.1") from exc
        self.model, self.cfg = model, cfg
        self.n_state = model.cfg.state_dim  # the whole state z: latent, carried plane and keypoints
        self.goals = torch.zeros(cfg.horizon, 2, 3)
        sigma = torch.tensor(cfg.noise_sigma, dtype=torch.float32)
        self.mppi = MPPI(
            self._dynamics,
            self._running_cost,
            nx=self.n_state + 12,
            noise_sigma=torch.diag(sigma**2),
            num_samples=cfg.n_samples,
            horizon=cfg.horizon,
            lambda_=cfg.temperature,
            u_min=torch.tensor(cfg.action_low, dtype=torch.float32),
            u_max=torch.tensor(cfg.action_high, dtype=torch.float32),
            # Start from the zero sequence as ours does (its default is a noise draw).
            U_init=torch.zeros(cfg.horizon, 6),
            u_init=torch.zeros(6),
            step_dependent_dynamics=True,
        )

    def _goals(self, goals_W: np.ndarray) -> torch.Tensor:
        g = torch.as_tensor(np.asarray(goals_W), dtype=torch.float32)
        if g.shape != (self.cfg.horizon, 2, 3) or not torch.isfinite(g).all():
            raise ContactkitError(
                f"PytorchMPPIDriver: goals must be finite ({self.cfg.horizon}, 2, 3) metres, got {tuple(g.shape)}"
            )
        return g

    def _split(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(K, state_dim + 12) -> z (K, state_dim), X_WE (K, 4, 4)."""
        X = s[:, self.n_state :].reshape(-1, 3, 4)
        return s[:, : self.n_state], torch.cat([X, _BOTTOM_ROW.expand(X.shape[0], 1, 4)], dim=1)

    def _dynamics(self, s: torch.Tensor, a: torch.Tensor, t: int) -> torch.Tensor:
        z, X = self._split(s)
        z_next, delta = self.model.step(z, a)
        offset = delta[:, None] if self.model.cfg.has_offset else None
        X_next = propagate_poses(X, a[:, None], offset)[:, 1]
        return torch.cat([z_next, X_next[:, :3].flatten(1)], dim=-1)

    def _running_cost(self, s: torch.Tensor, a: torch.Tensor, t: int) -> torch.Tensor:
        z, X = self._split(s)
        logit, line_E, _ = self.model.decode(z)
        dist = line_distance(line_to_world(X, line_E), self.goals[t])
        penalty = torch.clamp(self.cfg.contact_threshold - torch.sigmoid(logit), min=0.0)
        return dist + self.cfg.contact_weight * penalty

    def state(self, points: np.ndarray, wrench_hist: np.ndarray, X_WE: np.ndarray) -> torch.Tensor:
        """Encode one observation: points (P, 3) m in E, wrench_hist (4, 6), X_WE (4, 4) -> s (state_dim + 12,)."""
        z = self.model.encode(torch.from_numpy(np.asarray(points, dtype=np.float32))[None],
                              torch.from_numpy(np.asarray(wrench_hist, dtype=np.float32))[None])[0]
        return torch.cat([z, torch.as_tensor(X_WE[:3], dtype=torch.float32).flatten()])

    @torch.no_grad()
    def command(self, points: np.ndarray, wrench_hist: np.ndarray, goals_W: np.ndarray, X_WE: np.ndarray) -> np.ndarray:
        """Next action (6,) [m, rad] in E; arguments as :meth:`MPPIController.plan`, but exactly H goals (H, 2, 3)."""
        self.goals = self._goals(goals_W)
        action = self.mppi.command(self.state(points, wrench_hist, X_WE))
        return action.double().numpy()

    @property
    def actions(self) -> np.ndarray:
        """(H, 6) the mean sequence after the last command (before the next one shifts it)."""
        return self.mppi.U.double().numpy()

    @torch.no_grad()
    def rollout_cost(self, points: np.ndarray, wrench_hist: np.ndarray, X_WE: np.ndarray,
                     actions: torch.Tensor, goals_W: np.ndarray) -> torch.Tensor:
        """Eq. 3.3 as pytorch_mppi sums it for (K, H, 6) action sequences -> (K,) (for tests)."""
        self.goals = self._goals(goals_W)
        s = self.state(points, wrench_hist, X_WE).expand(actions.shape[0], -1)
        total = torch.zeros(actions.shape[0])
        for t in range(actions.shape[1]):
            s = self._dynamics(s, actions[:, t], t)
            total = total + self._running_cost(s, actions[:, t], t)
        return total


# --------------------------------------------------------------------------- measurement


class _Ours:
    """Our controller behind the same step call as the peer: ``command()``, the action only, as the robot
    runtime calls it (``plan()`` also rolls the optimised mean out once more to report its lines)."""

    def __init__(self, model: ContactDynamicsModel, cfg: MPPIConfig):
        self.controller = MPPIController(model, cfg)
        self.actions = np.zeros((cfg.horizon, 6))

    def command(self, points: np.ndarray, wrench_hist: np.ndarray, goals_W: np.ndarray, X_WE: np.ndarray) -> np.ndarray:
        action = self.controller.command(points, wrench_hist, goals_W, X_WE)
        self.actions = self.controller.last_actions
        return action


def _peer_version() -> str:
    try:
        return importlib.metadata.version("pytorch_mppi")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - depends on the install
        return "(version unknown)"


def _controllers(model: ContactDynamicsModel, base: MPPIConfig) -> dict[str, Any]:
    """The three contenders, freshly initialised (zero mean sequence), each seeded."""
    n1 = dataclasses.replace(base, n_iterations=1)
    return {
        f"contactkit MPPIController (n_iterations={base.n_iterations}, default)": _Ours(model, base),
        "contactkit MPPIController (n_iterations=1)": _Ours(model, n1),
        "contactkit MPPIController (n_iterations=1, generic unroll)": _Ours(
            model, dataclasses.replace(n1, fused_rollout=False)),
        f"pytorch_mppi {_peer_version()} MPPI (1 update / command)": PytorchMPPIDriver(model, base),
    }


def _time_loop(model: ContactDynamicsModel, base: MPPIConfig, problem: Problem, n_warmup: int,
               threads: int) -> dict[str, dict[str, Any]]:
    """Round-robin control steps; per controller the timed command seconds and the plan cost per step."""
    torch.set_num_threads(threads)
    torch.manual_seed(SEED)  # pytorch_mppi samples from the global generator
    ctrls = _controllers(model, base)
    res: dict[str, dict[str, Any]] = {name: {"seconds": [], "costs": []} for name in ctrls}
    res["encode only"] = {"seconds": [], "costs": []}
    clouds, hists = problem.clouds, problem.wrench_hists
    for i in range(len(clouds)):
        for name, ctrl in ctrls.items():
            t0 = time.perf_counter()
            action = ctrl.command(clouds[i], hists[i], problem.goals_W, problem.X_WE)
            dt = time.perf_counter() - t0
            if not np.all(np.isfinite(action)):
                raise ContactkitError(f"benchmark mppi: {name} returned a non-finite action at step {i}")
            if i >= n_warmup:
                res[name]["seconds"].append(dt)
                res[name]["costs"].append(
                    plan_cost(model, base, clouds[i], hists[i], problem.X_WE, ctrl.actions, problem.goals_W)
                )
        # What encoding alone costs inside that step (the same call both controllers make).
        with torch.no_grad():
            t0 = time.perf_counter()
            model.encode(torch.from_numpy(clouds[i])[None], torch.from_numpy(hists[i])[None])
            if i >= n_warmup:
                res["encode only"]["seconds"].append(time.perf_counter() - t0)
    return res


def _cold_start_costs(
    model: ContactDynamicsModel, base: MPPIConfig, n_problems: int
) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """One command from a zero mean on each of n_problems scenes, each by a freshly built controller:
    Eq. 3.3 of each returned plan, and the seconds of that first command (what a new controller's first
    call costs, the fused rollout's weight copy included)."""
    costs: dict[str, list[float]] = {}
    seconds: dict[str, list[float]] = {}
    for k in range(n_problems):
        problem = make_problem(model, n_steps=1, horizon=base.horizon, seed=1000 + k)
        torch.manual_seed(1000 + k)
        cfg = dataclasses.replace(base, seed=1000 + k)
        args = (problem.clouds[0], problem.wrench_hists[0], problem.X_WE)
        for name, ctrl in _controllers(model, cfg).items():
            t0 = time.perf_counter()
            ctrl.command(problem.clouds[0], problem.wrench_hists[0], problem.goals_W, problem.X_WE)
            seconds.setdefault(name, []).append(time.perf_counter() - t0)
            costs.setdefault(name, []).append(plan_cost(model, base, *args, ctrl.actions, problem.goals_W))
        costs.setdefault("zero actions", []).append(
            plan_cost(model, base, *args, np.zeros((base.horizon, 6)), problem.goals_W))
        costs.setdefault("reference actions (made the goals)", []).append(
            plan_cost(model, base, *args, problem.reference_actions, problem.goals_W))
    return costs, seconds


def _short(name: str) -> str:
    """Figure-key slug of a row name: pytorch_mppi | ours_n1 | ours_n1_generic | ours_default | encode | zero
    | reference."""
    if name.startswith("pytorch_mppi"):
        return "pytorch_mppi"
    if "generic unroll" in name:
        return "ours_n1_generic"
    if "n_iterations=1)" in name:
        return "ours_n1"
    if name.startswith("contactkit"):
        return "ours_default"
    return name.split(" ")[0]


def run(quick: bool, workdir: Path) -> dict[str, Any]:
    """Time the three controllers at torch threads 1 and 2; see the module docstring for the protocol.

    quick: 10 timed steps and 2 cold-start scenes (about 30 s on a busy 2-core
    machine) instead of 50 and 10. workdir: the raw per-step timings go to
    ``mppi_timings.json``. Returns ``{"table", "notes", "figures"}`` as
    ``benchmarks.run`` expects.
    """
    n_warmup, n_timed, n_problems = (3, 10, 2) if quick else (5, 50, 10)
    return run_sized(n_warmup, n_timed, n_problems, (1, 2), workdir)


def run_sized(
    n_warmup: int, n_timed: int, n_problems: int, threads_list: tuple[int, ...], workdir: Path
) -> dict[str, Any]:
    """:func:`run` with explicit sizes: warm-up and timed steps, cold-start scenes, torch thread counts."""
    if n_warmup < 0 or n_timed < 1 or n_problems < 1 or not threads_list or min(threads_list) < 1:
        raise ContactkitError("benchmark mppi: need n_warmup >= 0, n_timed >= 1, n_problems >= 1, threads >= 1")
    base = MPPIConfig(seed=SEED)  # K = 512, H = 3: the thesis setting and our defaults
    if (base.n_samples, base.horizon) != (512, 3):
        raise ContactkitError("benchmark mppi: MPPIConfig defaults changed from K=512, H=3; update the benchmark")
    threads_before = torch.get_num_threads()
    model = build_model(SEED)
    problem = make_problem(model, n_steps=n_warmup + n_timed, horizon=base.horizon, seed=SEED)
    ref_cost = plan_cost(model, base, problem.clouds[0], problem.wrench_hists[0], problem.X_WE,
                         problem.reference_actions, problem.goals_W)
    table: list[dict[str, Any]] = []
    zero_cost = plan_cost(model, base, problem.clouds[0], problem.wrench_hists[0], problem.X_WE,
                          np.zeros_like(problem.reference_actions), problem.goals_W)
    figures: dict[str, float] = {"cost_reference": round(ref_cost, 6), "cost_zero": round(zero_cost, 6)}
    raw: dict[str, Any] = {}
    # The documented run's architecture beside A.1's (same protocol, its own reachable goals).
    preset = build_model(SEED, preset_config())
    models = {"A.1": (model, problem, ""), PRESET: (preset, make_problem(preset, n_steps=n_warmup + n_timed,
                                                                          horizon=base.horizon, seed=SEED),
                                                   f"{PRESET}_")}
    try:
        for threads in threads_list:
            for label, (m, prob, prefix) in models.items():
                res = _time_loop(m, base, prob, n_warmup, threads)
                raw[f"{prefix}threads={threads}"] = res
                for name, r in res.items():
                    sec = r["seconds"]
                    mean = statistics.fmean(sec)
                    hz = 1.0 / mean
                    row = {
                        "model": label,
                        "controller": name,
                        "torch threads": threads,
                        "rate Hz": round(hz, 1),
                        "median ms": round(1e3 * statistics.median(sec), 2),
                        "p95 ms": round(1e3 * float(np.quantile(sec, 0.95)), 2),
                        f">= {TARGET_HZ:g} Hz": ("yes" if hz >= TARGET_HZ else "no") if r["costs"] else "",
                        "Eq. 3.3 cost (median, m)": round(statistics.median(r["costs"]), 5) if r["costs"] else "",
                    }
                    table.append(row)
                    key = prefix + _short(name)
                    figures[f"hz_{key}_t{threads}"] = round(hz, 2)
                    if r["costs"]:
                        figures[f"cost_{key}_t{threads}"] = round(statistics.median(r["costs"]), 6)
                figures[f"speedup_{prefix}ours_n1_vs_pytorch_mppi_t{threads}"] = round(
                    figures[f"hz_{prefix}ours_n1_t{threads}"] / figures[f"hz_{prefix}pytorch_mppi_t{threads}"], 3
                )
                figures[f"speedup_{prefix}ours_n1_fused_vs_generic_t{threads}"] = round(
                    figures[f"hz_{prefix}ours_n1_t{threads}"] / figures[f"hz_{prefix}ours_n1_generic_t{threads}"], 3
                )
        cold, cold_seconds = _cold_start_costs(model, base, n_problems)
    finally:
        torch.set_num_threads(threads_before)
    for name, values in cold.items():
        figures[f"cold_cost_{_short(name)}"] = round(statistics.fmean(values), 6)
    for name, values in cold_seconds.items():
        figures[f"cold_ms_{_short(name)}"] = round(1e3 * statistics.fmean(values), 2)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "mppi_timings.json").write_text(json.dumps(
        {"timed": raw, "cold_start_costs": cold, "cold_start_seconds": cold_seconds}, indent=1))

    verdicts = []
    for label, (_, _, prefix) in models.items():
        for threads in threads_list:
            rates = {k: figures[f"hz_{prefix}{k}_t{threads}"]
                     for k in ("ours_default", "ours_n1", "ours_n1_generic", "pytorch_mppi")}
            verdicts.append(
                f"{label}, {threads} thread{'s' if threads > 1 else ''}: ours (n_iterations={base.n_iterations}) "
                f"{rates['ours_default']:.1f} Hz ({'meets' if rates['ours_default'] >= TARGET_HZ else 'misses'} "
                f"{TARGET_HZ:g} Hz), ours (n_iterations=1) {rates['ours_n1']:.1f} Hz "
                f"({'meets' if rates['ours_n1'] >= TARGET_HZ else 'misses'}), pytorch_mppi "
                f"{rates['pytorch_mppi']:.1f} Hz; like-for-like ratio ours / pytorch_mppi "
                f"{figures[f'speedup_{prefix}ours_n1_vs_pytorch_mppi_t{threads}']:.2f} (with the generic "
                f"unroll {rates['ours_n1_generic']:.1f} Hz: the fused rollout gives "
                f"{figures[f'speedup_{prefix}ours_n1_fused_vs_generic_t{threads}']:.2f}x)."
            )
    verdict = "\n".join(f"- {v}" for v in verdicts)
    cold_lines = "\n".join(
        f"| {name} | {statistics.fmean(v):.5f} | "
        f"{f'{1e3 * statistics.fmean(cold_seconds[name]):.1f}' if name in cold_seconds else ''} |"
        for name, v in cold.items())
    notes = f"""\
**Result.**
{verdict}

**Protocol.** One control step = numpy observation in, numpy action out: encode the tool cloud
(P = {N_POINTS} points, float32, metres in E) and the 4 x 6 wrench history into z, then MPPI with
K = {base.n_samples} samples x H = {base.horizon} through the chapter III model (thesis A.1 sizes,
**untrained weights**, seeded; fine for speed), Eq. 3.3 cost. Each observation is new (1 mm cloud
noise, 0.2 N wrench noise per step). Warm-up: {n_warmup} steps, then {n_timed} timed steps per
controller, the controllers stepped round-robin so that load bursts hit all alike; rate = 1 / mean
step time. `torch.set_num_threads` in turn {', '.join(map(str, threads_list))}. Everything seeded (seed {SEED}).

**The `{PRESET}` rows** time the same loop with the architecture of the documented chapter III run
(`experiment={PRESET}`, untrained and seeded like the A.1 model, its own reachable goals): narrower
PointNet layers, but at encode time the table plane is fitted (reweighted PCA) and 8 tool keypoints
come from a second PointNet, and each step carries the plane and the keypoints in the state, whose
heights over the plane the heads read. Its encode alone: {1e3 / figures[f"hz_{PRESET}_encode_t1"]:.1f} ms at
1 thread, against {1e3 / figures["hz_encode_t1"]:.1f} ms for A.1.

**Baseline.** pytorch_mppi {_peer_version()} `MPPI` driving the same model object in the same run: state = [z, X_WE
rows 1-3] (float32), dynamics = `ContactDynamicsModel.step` + the 3.3.1 pose propagation, step-dependent
running cost = Eq. 3.3 on the decoded line and contact likelihood at each step (`decode`, wrench head
included), same sigma (as covariance sigma^2), lambda = {base.temperature:g}, bounds, zero initial sequence.
Ours scores the K samples with the model's fused planning rollout
(`ContactDynamicsModel.planning_rollout`, `contactkit.models.contact_dynamics.planning`): the same
network and Eq. 3.3 inputs to float rounding (tested against `unroll`), but what all K samples share is
computed once (the state's share of the first layers at t = 0, the decode at t = 0), layers that read
one input are one product, f's last linear layer is folded into the layers that read the latent, the
wrench head is skipped, and poses are propagated in float64 with elementwise 3x3 algebra. Both are
timed through `command()`, which returns the action (ours no longer rolls the optimised mean out a
second time there; `plan()` does, to report the plan's lines and cost to the trajectory follower).
The `generic unroll` row is the same controller with `fused_rollout=False`: every sample through
`ContactDynamicsModel.unroll`, as the controller did before.
pytorch_mppi makes **one** MPPI update per `command()`; the like-for-like row is ours with
`n_iterations=1`. Ours by default makes {base.n_iterations} (steadier plans, see `MPPIConfig.n_iterations`).
pytorch_mppi also adds its information-theoretic action-perturbation cost and does not evaluate the
noise-free mean; ours does (`include_mean`).

**Sanity (not a race).** The cost column is the Eq. 3.3 cost of each controller's returned plan,
scored by one shared scorer, on goals the model reaches with a known constant action (cost
{ref_cost:.5f} there; zero actions {zero_cost:.5f}), the observation and goals held fixed
while the mean sequence is warm-started and shifted each step. Cold start, one command from zero on
{n_problems} scenes (mean Eq. 3.3 cost of the returned plan, metres); there the controllers draw the
same noise (a `torch.Generator` and torch's global generator give one stream for one seed), so the
n_iterations=1 and pytorch_mppi plans differ only by the algorithms (mean sample, perturbation cost):

| plan | cost | first command, ms |
|---|---|---|
{cold_lines}

(The first command of a freshly built controller: ours with the fused rollout copies the weights into
their fused form then; nothing is compiled or traced.)

**Machine.** Compare rows within one run only: with 2 threads every op waits for both cores, so those
rows suffer most when other work holds one (see the load average above). Raw per-step timings and
costs: `mppi_timings.json` in the benchmark's work directory (`--keep` keeps it).
"""
    return {"table": table, "notes": notes, "figures": figures}
