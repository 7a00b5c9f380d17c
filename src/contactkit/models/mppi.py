"""MPPI extrinsic contact servoing (thesis 3.2, 3.3.2, Eq. 3.3) and the swept-area IoU of 3.4.4.

:class:`MPPIController` plans the next end-effector action with Model
Predictive Path Integral control (Williams et al., thesis ref. [125]) over a
contact-feature dynamics model: it encodes the current observation once,
unrolls K sampled action sequences of horizon H in latent space as one batch
(torch, on the model's device; through the model's fused ``planning_rollout()``
where it has one), scores them with Eq. 3.3

    sum_{t=1..H} d(^W c_l_t, g_{i+t}) + phi · max(0, psi - c_b_t)

(d: mean endpoint distance under the better endpoint order; the contact
likelihood below the classification threshold psi is penalised by its
distance to psi), and returns the path-integral weighted mean's first action.
Any model with the planning interface of
:mod:`contactkit.models.contact_dynamics` works: the learned model, the
:class:`~contactkit.models.contact_dynamics.RigidBaseline`, or a test toy.

:class:`ContactTrajectoryFollower` walks a goal contact trajectory
G = [g_1 .. g_L] (lines in W): it plans towards the next H goals and moves on
to the next goal when the planned next line is within epsilon of the current
one (3.2).

:func:`swept_area_iou` is the 3.4.4 metric between goal and realised contact.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from contactkit.errors import ContactkitError, SchemaError
from contactkit.models.contact_dynamics import line_distance


class PlanningModel(Protocol):
    """What the controller needs from a contact-feature dynamics model.

    A model may also offer ``planning_rollout()`` (the learned model does:
    :class:`~contactkit.models.contact_dynamics.planning.PlanningRollout`): an object whose
    ``start(state (1, ...), X_WE0 (1, 4, 4))`` returns a function of actions (K, T, 6) giving the same
    ``contact_prob`` and ``line_W`` as ``unroll`` of the state broadcast to K samples, computed once
    where the samples share it. The controller then scores with it (``MPPIConfig.fused_rollout``).
    """

    def encode(self, points: torch.Tensor, wrench_hist: torch.Tensor | None) -> torch.Tensor:
        """(B, P, 3) m in E, (B, H, 6) N/N·m in E -> state (B, ...)."""

    def unroll(self, state: torch.Tensor, actions: torch.Tensor, X_WE0: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """state (B, ...), actions (B, T, 6), X_WE0 (B, 4, 4) -> contact_prob (B, T+1), line_W (B, T+1, 2, 3)."""


@dataclass
class MPPIConfig:
    """MPPI contact-servoing settings (K, H: the thesis benchmark; psi, phi: 3.4.4; the rest: ours)."""

    n_samples: int = 512
    """K, sampled action sequences per iteration."""
    horizon: int = 3
    """H, planning horizon in actions (the model's training horizon T)."""
    temperature: float = 1e-3
    """lambda of the path-integral weights exp(-(S - min S) / lambda), in cost units (metres)."""
    noise_sigma: tuple[float, ...] = (0.004, 0.004, 0.004, 0.03, 0.03, 0.03)
    """Std of the Gaussian action noise per dimension [m, m, m, rad, rad, rad]."""
    action_low: tuple[float, ...] = (-0.02, -0.02, -0.02, -0.15, -0.15, -0.15)
    """Lower action bound per dimension (samples are clamped to it)."""
    action_high: tuple[float, ...] = (0.02, 0.02, 0.02, 0.15, 0.15, 0.15)
    """Upper action bound per dimension."""
    contact_threshold: float = 0.45
    """psi: predicted contact likelihood below which Eq. 3.3 penalises a step."""
    contact_weight: float = 0.05
    """phi: weight of the contact penalty against the line distance."""
    n_iterations: int = 3
    """MPPI updates of the mean sequence per command; 1 is classic warm-started MPPI but leaves the
    mean jittering by about sigma between steps, enough to stall the epsilon test of the follower."""
    include_mean: bool = True
    """Evaluate the current mean sequence as one of the K samples (noise-free), so a good plan is not lost."""
    shift_fill: str = "zero"
    """Warm start: after a command the mean shifts by one; the freed last action is zero | last."""
    seed: int | None = None
    """Seed of the controller's own noise generator (None: nondeterministic)."""
    fused_rollout: bool = True
    """Score samples with the model's fused planning rollout when it has one
    (``planning_rollout()``, e.g. :class:`~contactkit.models.contact_dynamics.planning.PlanningRollout`):
    the same Eq. 3.3 inputs as ``unroll`` to float rounding, computed once where all K samples share
    them. False: always the model's generic ``unroll`` (the reference the fused one is tested against)."""

    def __post_init__(self) -> None:
        for name in ("noise_sigma", "action_low", "action_high"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 6:
                raise SchemaError(f"MPPIConfig.{name}: need 6 values [m x3, rad x3], got {len(value)}")
            setattr(self, name, value)
        if any(s < 0 for s in self.noise_sigma):
            raise SchemaError("MPPIConfig.noise_sigma: must be >= 0")
        if any(lo > hi for lo, hi in zip(self.action_low, self.action_high)):
            raise SchemaError("MPPIConfig: action_low must be <= action_high in every dimension")
        if self.n_samples < 1 or self.horizon < 1 or self.n_iterations < 1:
            raise SchemaError("MPPIConfig: n_samples, horizon and n_iterations must be >= 1")
        if not self.temperature > 0:
            raise SchemaError(f"MPPIConfig.temperature: must be > 0, got {self.temperature}")
        if self.contact_weight < 0 or not 0 <= self.contact_threshold <= 1:
            raise SchemaError("MPPIConfig: need contact_weight >= 0 and 0 <= contact_threshold <= 1")
        if self.shift_fill not in ("zero", "last"):
            raise SchemaError(f"MPPIConfig.shift_fill: {self.shift_fill!r} is not zero | last")


@dataclass
class MPPIPlan:
    """Result of one :meth:`MPPIController.plan` (numpy, float64, SI)."""

    action: np.ndarray
    """(6,) first action of the optimised mean, [m, rad] in the current E frame: execute it."""
    actions: np.ndarray
    """(H, 6) optimised mean sequence (before the warm-start shift)."""
    cost: float
    """Eq. 3.3 cost of the mean sequence."""
    line_W: np.ndarray
    """(H+1, 2, 3) predicted contact lines of the mean sequence in the goal frame, metres."""
    contact_prob: np.ndarray
    """(H+1,) predicted contact likelihoods of the mean sequence."""


def _device_of(model: Any) -> torch.device:
    for tensor in list(getattr(model, "parameters", lambda: [])()) + list(getattr(model, "buffers", lambda: [])()):
        return tensor.device
    return torch.device("cpu")


class MPPIController:
    """Eq. 3.3 MPPI over a :class:`PlanningModel`; call :meth:`command` once per control step.

    The model is used in eval mode (a model whose ``training`` flag is set is
    switched to eval by each plan) under ``torch.no_grad``. Goals and
    the optional ``X_WE`` are in one frame W; without ``X_WE`` the planner
    works in the current end-effector frame (W := E_0), so goals are then
    given in E.
    """

    def __init__(self, model: PlanningModel, cfg: MPPIConfig | None = None, device: str | torch.device | None = None):
        self.model = model
        self.cfg = cfg = cfg or MPPIConfig()
        self.device = torch.device(device) if device is not None else _device_of(model)
        self.generator = torch.Generator(device=self.device)
        if cfg.seed is not None:
            self.generator.manual_seed(cfg.seed)
        else:
            self.generator.seed()
        as_t = lambda v: torch.tensor(v, dtype=torch.float32, device=self.device)  # noqa: E731
        self.sigma, self.low, self.high = as_t(cfg.noise_sigma), as_t(cfg.action_low), as_t(cfg.action_high)
        self.mean = torch.zeros(cfg.horizon, 6, device=self.device)
        # Eq. 3.3 needs lines and contact only: skip the wrench head when the model allows.
        import inspect

        self._unroll_kw = {"wrench": False} if "wrench" in inspect.signature(model.unroll).parameters else {}
        self._fused: tuple[list, Any] | None = None  # ([(tensor, data_ptr, version)], planning_rollout())
        self.last_actions: np.ndarray | None = None
        """(H, 6) float64 the optimised mean sequence of the last plan or command (before the warm-start shift)."""

    def _fused_rollout(self) -> Any:
        """The model's ``planning_rollout()`` (None: it has none or cfg.fused_rollout is off).

        It holds a copy of the weights, so it is built again when a parameter or buffer it was built
        from changed in place or moved (``optimizer.step``, ``load_state_dict``, ``.to``); after
        replacing parameter objects call :meth:`reset`.
        """
        make = getattr(self.model, "planning_rollout", None) if self.cfg.fused_rollout else None
        if make is None:
            return None
        if self._fused is not None and all(t.data_ptr() == ptr and t._version == version
                                           for t, ptr, version in self._fused[0]):
            return self._fused[1]
        tensors = [t for name in ("parameters", "buffers") if callable(getattr(self.model, name, None))
                   for t in getattr(self.model, name)()]
        self._fused = ([(t, t.data_ptr(), t._version) for t in tensors], make())
        return self._fused[1]

    def reset(self) -> None:
        """Forget the warm-start mean (call at the start of a new task) and the fused rollout's weights."""
        self.mean = torch.zeros_like(self.mean)
        self._fused = None

    def _goals(self, goals: Any) -> torch.Tensor:
        g = torch.as_tensor(np.asarray(goals, dtype=np.float64), device=self.device)
        if g.shape == (2, 3):
            g = g[None]
        if g.ndim != 3 or g.shape[1:] != (2, 3) or g.shape[0] == 0:
            raise SchemaError(f"MPPI: goals must be (2, 3) or (L>=1, 2, 3) metres, got {tuple(g.shape)}")
        if not torch.isfinite(g).all():
            raise ContactkitError("MPPI: goal lines contain non-finite values")
        H = self.cfg.horizon
        # Fewer goals than steps: hold the last goal (the end of the trajectory).
        return torch.cat([g, g[-1:].expand(max(H - g.shape[0], 0), 2, 3)])[:H]

    def cost(self, out: dict[str, torch.Tensor], goals: torch.Tensor) -> torch.Tensor:
        """Eq. 3.3 per sample: rollout dict (K, H+1, ...), goals (H, 2, 3) -> (K,)."""
        line_W = out["line_W"][:, 1:]
        p = out["contact_prob"][:, 1:].to(line_W.dtype)
        dist = line_distance(line_W, goals.to(line_W.dtype))
        penalty = torch.clamp(self.cfg.contact_threshold - p, min=0.0)
        return (dist + self.cfg.contact_weight * penalty).sum(-1)

    def plan(self, points: Any, wrench_hist: Any, goals: Any, X_WE: Any = None,
             prev_wrench: Any = None, prev_action: Any = None) -> MPPIPlan:
        """Optimise the action sequence for the current observation.

        points: (P, 3) metres in the current E frame; wrench_hist: (H, 6) N,
        N·m in E (may be None for models that ignore it); goals: (2, 3) one
        goal line or (L, 2, 3) the goal sequence g_{i+1}, g_{i+2}, ... in W
        (the first H are used, the last repeated if fewer); X_WE: (4, 4)
        current pose in W, or None to plan in E. prev_wrench, prev_action: (6,)
        each, the newest wrench before the previous command and that command's
        motion, for a model that reads them (``cfg.prev_step``); None: the robot
        held still.

        Besides optimising, a plan rolls the optimised mean out once more to
        report its cost, lines and contact likelihoods (:class:`MPPIPlan`);
        :meth:`command` skips that.
        """
        return self._plan(points, wrench_hist, goals, X_WE, prev_wrench, prev_action, report=True)

    @torch.no_grad()
    def _plan(self, points: Any, wrench_hist: Any, goals: Any, X_WE: Any, prev_wrench: Any, prev_action: Any,
              report: bool) -> MPPIPlan | np.ndarray:
        """:meth:`plan` (report) or :meth:`command` (not: the action only)."""
        cfg, K, H = self.cfg, self.cfg.n_samples, self.cfg.horizon
        pts = torch.as_tensor(np.asarray(points, dtype=np.float32), device=self.device)
        if pts.ndim != 2 or pts.shape[-1] != 3 or not torch.isfinite(pts).all():
            raise ContactkitError(f"MPPI: points must be finite (P, 3) metres, got shape {tuple(pts.shape)}")
        wh = None
        if wrench_hist is not None:
            wh = torch.as_tensor(np.asarray(wrench_hist, dtype=np.float32), device=self.device)
            if not torch.isfinite(wh).all():
                raise ContactkitError("MPPI: wrench_hist contains non-finite values")
            wh = wh[None]
        X = torch.eye(4, dtype=torch.float64, device=self.device) if X_WE is None else (
            torch.as_tensor(np.asarray(X_WE, dtype=np.float64), device=self.device)
        )
        if X.shape != (4, 4) or not torch.isfinite(X).all():
            raise ContactkitError(f"MPPI: X_WE must be a finite (4, 4) pose, got {tuple(X.shape)}")
        g = self._goals(goals)

        if getattr(self.model, "training", False):
            self.model.eval()
        prev = {}
        if getattr(getattr(self.model, "cfg", None), "prev_step", False):
            for name, value in (("prev_wrench", prev_wrench), ("prev_action", prev_action)):
                if value is None:
                    continue
                v = torch.as_tensor(np.asarray(value, dtype=np.float32), device=self.device)
                if v.shape != (6,) or not torch.isfinite(v).all():
                    raise ContactkitError(f"MPPI: {name} must be a finite (6,) vector, got shape {tuple(v.shape)}")
                prev[name] = v[None]
        state = self.model.encode(pts[None], wh, **prev)
        # The fused rollout shares what all K samples have in common (one state, one pose); see
        # MPPIConfig.fused_rollout.
        fused = self._fused_rollout()
        if fused is not None:
            rollout = fused.start(state, X[None])
        else:
            state_K, X_K = state.expand(K, *state.shape[1:]), X.expand(K, 4, 4)
            rollout = lambda acts: self.model.unroll(state_K, acts, X_K, **self._unroll_kw)  # noqa: E731
        for _ in range(cfg.n_iterations):
            noise = torch.randn(K, H, 6, generator=self.generator, device=self.device).mul_(self.sigma)
            if cfg.include_mean:
                noise[0] = 0.0
            actions = torch.clamp(noise.add_(self.mean), min=self.low, max=self.high)
            costs = self.cost(rollout(actions), g)
            costs = torch.nan_to_num(costs.float(), nan=float("inf"))
            if not torch.isfinite(costs).any():
                raise ContactkitError("MPPI: every sampled rollout has a non-finite cost; check the model inputs")
            weights = torch.softmax(-(costs - costs.min()) / cfg.temperature, dim=0)
            # The clamped samples are what would be executed, so average those.
            self.mean = (weights @ actions.view(K, H * 6)).view(H, 6)

        self.last_actions = actions_np = self.mean.double().cpu().numpy()
        if report:
            best = rollout(self.mean[None]) if fused is not None else self.model.unroll(state, self.mean[None], X[None])
            result: MPPIPlan | np.ndarray = MPPIPlan(
                action=actions_np[0].copy(),
                actions=actions_np.copy(),
                cost=float(self.cost(best, g)[0]),
                line_W=best["line_W"][0].double().cpu().numpy(),
                contact_prob=best["contact_prob"][0].double().cpu().numpy(),
            )
        else:
            result = actions_np[0].copy()
        fill = self.mean[-1:] if cfg.shift_fill == "last" else torch.zeros_like(self.mean[-1:])
        self.mean = torch.cat([self.mean[1:], fill])
        return result

    def command(self, points: Any, wrench_hist: Any, goals: Any, X_WE: Any = None,
                prev_wrench: Any = None, prev_action: Any = None) -> np.ndarray:
        """Next action (6,) [m, rad] in the current E frame; arguments as :meth:`plan`.

        The same optimisation as :meth:`plan` (the same action for the same state
        and seed) without rolling the result out again to report it;
        ``last_actions`` holds the optimised sequence (H, 6).
        """
        return self._plan(points, wrench_hist, goals, X_WE, prev_wrench, prev_action, report=False)


class ContactTrajectoryFollower:
    """Servo along a goal contact trajectory (thesis 3.2).

    goal_lines_W: (L, 2, 3) metres in W. ``index`` is the goal being reached
    (g_{i+1} in the thesis); each command plans towards goals index..index+H-1
    and, when the planned next contact line is within ``epsilon`` of the
    current goal, advances ``index`` for the next round. ``done`` once the
    last goal has been reached; then commands are zero actions.
    """

    def __init__(self, controller: MPPIController, goal_lines_W: Any, epsilon: float = 0.01):
        goals = np.asarray(goal_lines_W, dtype=np.float64)
        if goals.ndim != 3 or goals.shape[1:] != (2, 3) or goals.shape[0] == 0 or not np.isfinite(goals).all():
            raise SchemaError(f"ContactTrajectoryFollower: goals must be finite (L>=1, 2, 3), got {goals.shape}")
        if not epsilon > 0:
            raise SchemaError(f"ContactTrajectoryFollower: epsilon must be > 0 metres, got {epsilon}")
        self.controller, self.goals, self.epsilon = controller, goals, float(epsilon)
        self.index = 0
        self.last_plan: MPPIPlan | None = None

    @property
    def done(self) -> bool:
        """Whether every goal line has been reached."""
        return self.index >= len(self.goals)

    def command(self, points: Any, wrench_hist: Any, X_WE: Any, **prev: Any) -> np.ndarray:
        """Next action (6,); points/wrench_hist/prev_* as :meth:`MPPIController.plan`, X_WE (4, 4) in W."""
        if self.done:
            return np.zeros(6)
        plan = self.controller.plan(points, wrench_hist, self.goals[self.index :], X_WE, **prev)
        self.last_plan = plan
        g = torch.as_tensor(self.goals[self.index])
        if float(line_distance(torch.as_tensor(plan.line_W[1]), g)) < self.epsilon:
            self.index += 1
        return plan.action


# --------------------------------------------------------------------------- 3.4.4 metric


def _swept_mask(
    lines_xy: np.ndarray, active: np.ndarray, xs: np.ndarray, ys: np.ndarray
) -> np.ndarray:
    """Grid cells swept between consecutive active lines: (M, 2, 2) -> (ny, nx) bool."""
    mask = np.zeros((len(ys), len(xs)), dtype=bool)
    res = xs[1] - xs[0] if len(xs) > 1 else 1.0
    for a, b, on in zip(lines_xy[:-1], lines_xy[1:], active[:-1] & active[1:]):
        if not on:
            continue
        # Match endpoints (better order) so the quad does not twist needlessly.
        if np.linalg.norm(a - b[::-1], axis=-1).sum() < np.linalg.norm(a - b, axis=-1).sum():
            b = b[::-1]
        quad = np.array([a[0], a[1], b[1], b[0]])
        lo, hi = quad.min(0), quad.max(0)
        ix = np.nonzero((xs >= lo[0] - res) & (xs <= hi[0] + res))[0]
        iy = np.nonzero((ys >= lo[1] - res) & (ys <= hi[1] + res))[0]
        if len(ix) == 0 or len(iy) == 0:
            continue
        px, py = np.meshgrid(xs[ix], ys[iy])
        # Even-odd crossing test against the 4 edges.
        inside = np.zeros(px.shape, dtype=bool)
        for k in range(4):
            (x0, y0), (x1, y1) = quad[k], quad[(k + 1) % 4]
            if y0 == y1:
                continue
            crosses = (y0 > py) != (y1 > py)
            x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
            inside ^= crosses & (px < x_at)
        mask[np.ix_(iy, ix)] |= inside
    return mask


def swept_area_iou(
    goal_lines_W: Any,
    realised_lines_W: Any,
    realised_contact: Any = None,
    resolution: float = 1e-3,
    X_WT: Any = None,
) -> float:
    """IoU of the table area swept by goal and by realised contact lines (thesis 3.4.4).

    goal_lines_W: (L, 2, 3) and realised_lines_W: (M, 2, 3) metres in W;
    realised_contact: (M,) bool, a realised pair of consecutive lines counts
    only when both are in contact (default: all in contact). X_WT: (4, 4)
    table frame in W whose xy plane is the table (default identity: W's xy).

    Lines are projected on the table plane. The area swept between two
    consecutive lines a, b is the quadrilateral a0 a1 b1 b0 (endpoints matched
    in the better order) filled with the even-odd rule, so a line that pivots
    about a point in its span sweeps its two wedges rather than their convex
    hull. The union over consecutive pairs is rasterised on a grid of
    ``resolution`` metres (cell centres tested), and IoU counts cells.
    Raises ContactkitError if the goal sweeps no area.
    """
    goals = np.asarray(goal_lines_W, dtype=np.float64)
    real = np.asarray(realised_lines_W, dtype=np.float64)
    for name, arr in (("goal_lines_W", goals), ("realised_lines_W", real)):
        if arr.ndim != 3 or arr.shape[1:] != (2, 3) or not np.isfinite(arr).all():
            raise SchemaError(f"swept_area_iou: {name} must be finite (N, 2, 3) metres, got {arr.shape}")
    contact = np.ones(len(real), dtype=bool) if realised_contact is None else np.asarray(realised_contact, bool)
    if contact.shape != (len(real),):
        raise SchemaError(f"swept_area_iou: realised_contact must be ({len(real)},), got {contact.shape}")
    if not resolution > 0:
        raise SchemaError(f"swept_area_iou: resolution must be > 0 metres, got {resolution}")
    if X_WT is not None:
        X_TW = np.linalg.inv(np.asarray(X_WT, dtype=np.float64))
        goals = goals @ X_TW[:3, :3].T + X_TW[:3, 3]
        real = real @ X_TW[:3, :3].T + X_TW[:3, 3]
    goals_xy, real_xy = goals[..., :2], real[..., :2]
    every = np.concatenate([goals_xy.reshape(-1, 2), real_xy.reshape(-1, 2)])
    lo, hi = every.min(0) - resolution, every.max(0) + resolution
    xs = np.arange(lo[0], hi[0] + resolution, resolution) + 0.5 * resolution
    ys = np.arange(lo[1], hi[1] + resolution, resolution) + 0.5 * resolution
    goal_mask = _swept_mask(goals_xy, np.ones(len(goals), bool), xs, ys)
    if not goal_mask.any():
        raise ContactkitError("swept_area_iou: the goal lines sweep no area (need >= 2 distinct goal lines)")
    real_mask = _swept_mask(real_xy, contact, xs, ys) if len(real) > 1 else np.zeros_like(goal_mask)
    return float((goal_mask & real_mask).sum() / (goal_mask | real_mask).sum())
