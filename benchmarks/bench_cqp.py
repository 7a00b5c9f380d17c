"""Solve rate of the relaxed contact QP (thesis Eq. 5.7, :mod:`contactkit.models.cqp`) and what uses it.

One run, the same seeded steps for every QP row:

- **Per solve.** Our :class:`ContactQP` (one Clarabel solver per contact count, updated and re-solved:
  the default) against the same with a Clarabel solver built for every step (``reuse=False``), OSQP
  warm-started (one solver per contact count, updated; the previous step's solution is its warm
  start; only where ``osqp`` is installed: it comes with cvxpy in the ``dev`` extra), cvxpy with DPP
  parameters and ``solver=CLARABEL`` (one compiled problem per contact count, its parameters set per
  step; only where cvxpy is installed) and :func:`solve_exact`, the active-set reference. The steps
  are Table 5.1-sized boxes resting on one or two corners, pushed at a point of their boundary with a
  random tool force. Clarabel and cvxpy run at the same tolerances (``CqpConfig.tol`` = 1e-11).
- **Batched.** :meth:`ContactQP.solve_batch` on the same steps as arrays against the loop a caller
  without it writes (``build_step`` then ``solve`` per step).
- **Serving.** One ``rollout`` predict of the ``deformable_rigid`` serve family through its ONNX runner
  (B = 1, T = 4: encoder, 4 latent steps, heads, the QP at the 5 steps), and one decision of the
  greedy force-tracking controller (:func:`contactkit.train.force_tracking.greedy_step`: the virtual
  cameras' observation, the torch model on 16 candidates, the QP on each). The model has the
  thesis's sizes (``DeformableRigidConfig()``) and untrained weights, which cost what trained ones
  do; its output statistics are set so that every prediction is the block resting on the table and
  the tool pushing its near face, so the QP solves at every step as it does on a trained model's
  predictions (random motions would lift the block off the table and skip the QP).

The QP ways are interleaved in rounds so that load on a shared machine hits them alike; read the
ratios. Every QP row's answers are compared with the reference (``max |err| vs exact``), so a fast
wrong solver shows.
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path

import numpy as np

from contactkit.models.cqp import ContactQP, CqpConfig, CqpStatus, build_step, solve_exact

NAME = "cqp"
TITLE = ("Relaxed contact QP (Eq. 5.7): ours (Clarabel updated in place) vs OSQP, cvxpy and the exact "
         "reference; the batched path; rollout and controller step")

SEED = 0
CANDIDATES = 16
"""Candidate arc distances of the greedy controller step."""
MODEL_CONFIG: dict = {}
"""DeformableRigidConfig overrides of the serving rows' model (empty: the thesis's sizes)."""
N_POINTS = 512
"""Tool cloud points of the rollout's observation (the samples' default)."""
TARGETS = {"vs_cvxpy": 10.0, "batch": 3.0, "rollout_ms": 10.0, "controller_ms": 50.0}
"""The issue's targets: ours >= 10x cvxpy, batched >= 3x the loop, rollout < 10 ms, controller step < 50 ms."""

OURS = "clarabel, updated in place (ours)"
BUILT = "clarabel, built per step"
OSQP = "osqp, warm-started"
CVXPY = "cvxpy (DPP parameters), CLARABEL"
EXACT = "exact active-set reference"
BATCH = "solve_batch, all steps at once"
LOOP = "loop of build_step + solve"


def make_inputs(n: int, seed: int = SEED) -> dict[str, np.ndarray]:
    """n seeded steps as arrays: a w x h box, flat on two corners or tipped onto one, pushed with a random force."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        w, h = rng.uniform(0.05, 0.1), rng.uniform(0.08, 0.15)
        V = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
        theta = 0.0 if rng.random() < 0.5 else rng.uniform(0.05, 0.35)
        c, s = np.cos(theta), np.sin(theta)
        z_W = (np.array([[c, s], [-s, c]]) @ V.T)[1]
        low = z_W.min()
        q = np.array([rng.uniform(-0.1, 0.1), -low + rng.uniform(-2e-4, 3e-4), theta])
        p_tool = q[:2] + np.array([-w / 2, rng.uniform(-h / 3, h / 3)])
        f_tool = np.array([rng.uniform(0.2, 3.0), rng.uniform(-2.0, 0.5)])
        rows.append((q, V, rng.uniform(-0.005, 0.005, 2), rng.uniform(0.3, 0.43), 0.2 + 0.6 * rng.beta(2, 5),
                     p_tool, f_tool))
    names = ("q_WB", "vertices_B", "com_B", "mass", "mu", "p_W_tool", "f_W_tool")
    return {name: np.stack([np.asarray(r[i], np.float64) for r in rows]) for i, name in enumerate(names)}


def _steps(inputs: dict[str, np.ndarray]) -> list:
    n = len(inputs["mass"])
    return [build_step(*(inputs[k][i] for k in ("q_WB", "vertices_B", "com_B", "mass", "mu", "p_W_tool",
                                                "f_W_tool"))) for i in range(n)]


def make_steps(n: int, seed: int = SEED) -> list:
    """The same n steps as :func:`make_inputs`, each built by :func:`build_step`."""
    return _steps(make_inputs(n, seed))


# --------------------------------------------------------------------------- the other solvers


class OsqpQP:
    """Eq. 5.7 with OSQP: one solver per contact count, its data updated step after step; each solve starts
    from the previous one's solution (OSQP's warm start). Balance rows l = u = b, friction rows u = 0."""

    def __init__(self, tol: float = 1e-10):
        import osqp
        from scipy import sparse

        self._osqp, self._sparse, self.tol = osqp, sparse, tol
        self._solvers: dict[int, tuple] = {}

    def solve(self, step):
        K = step.n_contacts
        if K == 0:
            return CqpStatus.NO_CONTACT, None
        A = np.vstack([step.A_eq, step.G])
        l = np.concatenate([step.b_eq, np.full(len(step.h), -np.inf)])  # noqa: E741
        u = np.concatenate([step.b_eq, step.h])
        cached = self._solvers.get(K)
        if cached is None:
            rows, cols = ContactQP._pattern(K)
            indptr = np.searchsorted(cols, np.arange(A.shape[1] + 1))
            solver = self._osqp.OSQP()
            solver.setup(self._sparse.csc_matrix(np.triu(step.P)), step.q,
                         self._sparse.csc_matrix((A[rows, cols], rows, indptr), shape=A.shape), l, u,
                         verbose=False, eps_abs=self.tol, eps_rel=self.tol, polishing=True, warm_starting=True,
                         max_iter=50_000)
            self._solvers[K] = cached = (solver, rows, cols)
        else:
            solver, rows, cols = cached
            solver.update(q=step.q, Ax=A[rows, cols], l=l, u=u)
        res = cached[0].solve(raise_error=False)  # a failed solve is a status here, not an exception
        if str(res.info.status).lower() not in ("solved", "osqp_solved"):
            return CqpStatus.FAILED, None
        return CqpStatus.SOLVED, np.asarray(res.x, np.float64)


class CvxpyQP:
    """Eq. 5.7 written out in cvxpy with parameters (DPP: compiled once per contact count, then only the
    parameters change), solved by Clarabel at the given tolerances. From the step's contacts alone: the
    lever arms about the centre of mass, gravity and mu are parameters."""

    def __init__(self, tol: float = 1e-11, rho: float = 1e-3):
        import cvxpy as cp

        self.cp, self.tol, self.rho = cp, tol, rho
        self._problems: dict[int, tuple] = {}

    def _problem(self, K: int):
        cp = self.cp
        f_tool, r_tool, mg, mu = cp.Parameter(2), cp.Parameter(2), cp.Parameter(2), cp.Parameter(nonneg=True)
        r_c = cp.Parameter((K, 2))
        f_hat, F = cp.Variable(2), cp.Variable((K, 2))
        cons = [mg + f_hat + cp.sum(F, axis=0) == 0,
                r_tool[1] * f_hat[0] - r_tool[0] * f_hat[1]
                + cp.sum(cp.multiply(r_c[:, 1], F[:, 0]) - cp.multiply(r_c[:, 0], F[:, 1])) == 0,
                F[:, 0] <= mu * F[:, 1], -F[:, 0] <= mu * F[:, 1], F[:, 1] >= 0]
        prob = cp.Problem(cp.Minimize(cp.sum_squares(f_tool - f_hat) + self.rho * cp.sum_squares(F)), cons)
        assert prob.is_dpp()
        return prob, (f_tool, r_tool, mg, mu, r_c), (f_hat, F)

    def solve(self, step):
        K = step.n_contacts
        if K == 0:
            return CqpStatus.NO_CONTACT, None
        if K not in self._problems:
            self._problems[K] = self._problem(K)
        prob, (f_tool, r_tool, mg, mu, r_c), (f_hat, F) = self._problems[K]
        # The step's data, read back as physics: f_tool = -q/2 (U = I), r from the torque row of A_eq.
        f_tool.value = -0.5 * step.q[:2]
        r_tool.value = np.array([-step.A_eq[2, 1], step.A_eq[2, 0]])
        mg.value = -step.b_eq[:2]
        mu.value = step.mu
        r_c.value = step.p_W_contacts - step.p_WC
        prob.solve(solver=self.cp.CLARABEL, tol_gap_abs=self.tol, tol_gap_rel=self.tol, tol_feas=self.tol)
        if prob.status != self.cp.OPTIMAL:
            return CqpStatus.FAILED, None
        return CqpStatus.SOLVED, np.concatenate([f_hat.value, F.value.ravel()])


def _err(x: np.ndarray | None, ref) -> float:
    K = ref.f_W_contacts.shape[0]
    return max(float(np.abs(x[2:].reshape(K, 2) - ref.f_W_contacts).max(initial=0.0)),
               float(np.abs(x[:2] - ref.f_W_tool_hat).max()))


# --------------------------------------------------------------------------- serving rows


def _model(workdir: Path):
    """(torch model, exported dir): the thesis-size model whose predictions are the resting, pushed block."""
    import torch

    from contactkit.checkpoint import save_checkpoint
    from contactkit.models.deformable_rigid import DeformableRigidConfig, DeformableRigidModel
    from contactkit.serve.export import export_model

    torch.manual_seed(0)
    model = DeformableRigidModel(DeformableRigidConfig.from_mapping(MODEL_CONFIG)).eval()
    # Every prediction ~ its statistics' mean: no motion; the tool 44 mm along E's z (the sponge's tip at
    # the block's near face) pushing with (0.3, 0, 1.0) N in E, i.e. 1 N along W's x and 0.3 N down.
    with torch.no_grad():
        for key, mean in (("delta_q", [0.0] * 6), ("tool_point", [0.0, 0.0, 0.044]),
                          ("tool_force", [0.3, 0.0, 1.0])):
            getattr(model, f"{key}_mean").copy_(torch.tensor(mean))
            getattr(model, f"{key}_std").fill_(1e-9)
    ckpt = save_checkpoint(workdir / "checkpoint.pt", family="deformable_rigid", family_version="1",
                           state_dict=model.state_dict(), model_config=model.cfg.to_dict(), config={},
                           data={"kind": "deformable_rigid", "manifest_hash": "bench"}, stats={}, train={})
    return model, export_model(ckpt, workdir / "export", overwrite=True)


def _rollout_inputs(n_points: int) -> dict[str, np.ndarray]:
    """B = 1, T = 4: an 8 x 12 cm, 0.4 kg box at the origin, the wrist 2 mm into its near face, pushing on."""
    from contactkit.sim.fem_push import block_polygon, prism, wrist_pose

    w, h, m, s = 0.08, 0.12, 0.4, 0.046
    X_WE = wrist_pose((-w / 2 - s + 0.002, 0.05, math.pi / 2))
    R_EW = X_WE[:3, :3].T
    V_B, _ = prism(block_polygon("rectangle", {"w": w, "h": h}), 0.09)
    V_E = (V_B - X_WE[:3, 3]) @ R_EW.T
    flags = (V_B[:, 2] <= 1.25e-3).astype(np.float64)
    verts = np.concatenate([V_E, flags[:, None]], 1)
    verts = np.concatenate([verts, np.repeat(verts[:1], 16 - len(verts), 0)])
    rng = np.random.default_rng(1)
    cloud = rng.uniform([-s / 2, -s / 2, 0.0], [s / 2, s / 2, s], (n_points, 3))
    actions = np.zeros((1, 4, 6))
    actions[..., 2] = 0.004  # 4 mm along E's z: W's +x
    return {"tool_points": cloud[None].astype(np.float32), "object_vertices": verts[None].astype(np.float32),
            "mass": np.array([m], np.float32), "friction": np.array([0.5], np.float32),
            "gravity": (R_EW @ [0.0, 0.0, -m * 9.81])[None].astype(np.float32),
            "actions": actions.astype(np.float32), "X_WE0": X_WE[None], "X_WB0": np.eye(4)[None],
            "polygon_B": block_polygon("rectangle", {"w": w, "h": h})[None], "com_B": np.array([[0.0, h / 2]])}


def _time_calls(fn, n: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def _serving_rows(workdir: Path, quick: bool) -> tuple[list[dict], dict]:
    import torch

    from contactkit.models.cqp import ContactQP as QP
    from contactkit.serve.runtime import load_dir
    from contactkit.sim.fem_mesh import cube_tet_mesh
    from contactkit.sim.fem_push import pivot_frame, sample_push, wrist_pose
    from contactkit.train import force_tracking as FT

    torch.set_num_threads(1)
    model, exported = _model(workdir)
    runner = load_dir(exported, backend="onnx")
    inputs = _rollout_inputs(N_POINTS)
    out = runner.run("rollout", inputs)
    rollout_solved = int((out["cqp_status"] == 0).sum())
    t_roll = _time_calls(lambda: runner.run("rollout", inputs), 10 if quick else 100)

    # The controller step at the state after the press of force-tracking trial 0 (the sponge undeformed,
    # its tip at the block's face): the greedy decision of run_trial's first step.
    offsets = tuple(np.linspace(-0.003, 0.003, CANDIDATES))
    cfg = FT.ForceTrackingConfig(d_offsets=offsets)
    push_cfg = cfg.push_config()
    spec = sample_push(push_cfg, cfg.seed, 0)
    q_cmd = np.array([spec.X_WE0[0, 3] + spec.gap, spec.X_WE0[2, 3], math.pi / 2])
    X_WE = wrist_pose(q_cmd)
    s = push_cfg.sponge_size
    v_E, _ = cube_tet_mesh(s, push_cfg.cells, center=(0.0, 0.0, s / 2))
    row = {"X_WE": X_WE, "X_WB": spec.X_WB0, "sponge_vertices_W": np.asarray(v_E) @ X_WE[:3, :3].T + X_WE[:3, 3]}
    block = FT._Block(push_cfg, spec)
    obs = FT.ObservationSettings({}, N_POINTS, 16, 0, "defaults")
    qp = QP(CqpConfig(contact_threshold=cfg.contact_threshold))
    pivot, reach, u0 = pivot_frame(spec, spec.X_WB0, q_cmd)
    d0 = reach - spec.d_press
    nu = spec.mass * FT.GRAVITY + cfg.extra_force
    args = (model, obs, cfg, push_cfg, spec, block, qp, row, pivot, u0, d0, d0, push_cfg.arc_step, nu, 0)
    d, force = FT.greedy_step(*args)
    t_ctrl = _time_calls(lambda: FT.greedy_step(*args), 3 if quick else 30, warmup=1)
    rows = [{"path": "rollout predict, ONNX + CQP (B=1, T=4)", "us/call": statistics.median(t_roll) * 1e6,
             "calls": len(t_roll), "min us/call": min(t_roll) * 1e6, "target": f"< {TARGETS['rollout_ms']:g} ms",
             "solved": rollout_solved},
            {"path": f"greedy controller step ({CANDIDATES} candidates)", "us/call": statistics.median(t_ctrl) * 1e6,
             "calls": len(t_ctrl), "min us/call": min(t_ctrl) * 1e6, "target": f"< {TARGETS['controller_ms']:g} ms",
             "solved": int(math.isfinite(force))}]
    figures = {"rollout_ms": statistics.median(t_roll) * 1e3, "rollout_min_ms": min(t_roll) * 1e3,
               "rollout_p90_ms": float(np.quantile(t_roll, 0.9)) * 1e3,
               "controller_step_ms": statistics.median(t_ctrl) * 1e3, "controller_step_min_ms": min(t_ctrl) * 1e3,
               "rollout_qp_solved": rollout_solved}
    return rows, figures


# --------------------------------------------------------------------------- the run


def run(quick: bool, workdir: Path) -> dict:
    n, rounds = (200, 2) if quick else (1000, 5)
    inputs = make_inputs(n)
    n = len(inputs["mass"])
    steps = _steps(inputs)
    exact = [solve_exact(s) for s in steps]
    ways: dict = {OURS: ContactQP().solve, BUILT: ContactQP(CqpConfig(reuse=False)).solve}
    missing = []
    try:
        ways[OSQP] = OsqpQP().solve
    except ImportError:
        missing.append("osqp")
    try:
        ways[CVXPY] = CvxpyQP().solve
    except ImportError:
        missing.append("cvxpy")
    ways[EXACT] = solve_exact
    seconds = {name: 0.0 for name in [*ways, BATCH, LOOP]}
    results: dict[str, list] = {}
    batch_qp, loop_qp = ContactQP(), ContactQP()
    for name in (OSQP, CVXPY):  # compile / set up once per contact count, outside the timing
        if name in ways:
            for s in steps[:20]:
                ways[name](s)
    for _ in range(rounds):
        for name, fn in ways.items():
            t = time.perf_counter()
            results[name] = [fn(s) for s in steps]
            seconds[name] += time.perf_counter() - t
        t = time.perf_counter()
        batch = batch_qp.solve_batch(**inputs)
        seconds[BATCH] += time.perf_counter() - t
        t = time.perf_counter()
        loop = [loop_qp.solve(s) for s in _steps(inputs)]
        seconds[LOOP] += time.perf_counter() - t
    solved_ref = [i for i, e in enumerate(exact) if e.status is CqpStatus.SOLVED]
    table, figures = [], {}
    per = {name: sec / (rounds * n) for name, sec in seconds.items()}
    for name in [*ways, BATCH, LOOP]:
        row = {"path": name, "us/call": per[name] * 1e6, "calls": rounds * n}
        if CVXPY in per and name not in (BATCH, LOOP):
            row["vs cvxpy"] = per[CVXPY] / per[name]
        if name == BATCH:
            row["vs loop"] = per[LOOP] / per[BATCH]
            row["target"] = f">= {TARGETS['batch']:g}x the loop"
        if name == OURS:
            row["target"] = f">= {TARGETS['vs_cvxpy']:g}x cvxpy"
        if name == EXACT:
            table.append(row)
            continue
        if name in (BATCH, LOOP):
            K = [s.vertex_index for s in steps]
            got = [(batch.status[i], np.concatenate([batch.f_W_tool_hat[i], batch.f_W_contacts[i, K[i]].ravel()]))
                   for i in range(n)] if name == BATCH else \
                [(s.status, np.concatenate([s.f_W_tool_hat, s.f_W_contacts.ravel()])) for s in loop]
        elif name in (OURS, BUILT):
            got = [(s.status, np.concatenate([s.f_W_tool_hat, s.f_W_contacts.ravel()])) for s in results[name]]
        else:
            got = results[name]
        ok = [i for i in solved_ref if got[i][0] == CqpStatus.SOLVED]
        row["max |err| vs exact (N)"] = max((_err(got[i][1], exact[i]) for i in ok), default=float("nan"))
        row["solved"] = sum(g[0] == CqpStatus.SOLVED for g in got)
        table.append(row)
    serve_rows, serve_figures = _serving_rows(workdir, quick)
    table += serve_rows
    figures["ours_us_per_solve"] = per[OURS] * 1e6
    figures["reuse_speedup"] = per[BUILT] / per[OURS]
    if CVXPY in per:
        figures["cvxpy_us_per_solve"] = per[CVXPY] * 1e6
        figures["ours_vs_cvxpy"] = per[CVXPY] / per[OURS]
    if OSQP in per:
        figures["osqp_us_per_solve"] = per[OSQP] * 1e6
        figures["osqp_vs_cvxpy"] = per[CVXPY] / per[OSQP] if CVXPY in per else float("nan")
    figures["batch_speedup"] = per[LOOP] / per[BATCH]
    figures["batch_us_per_step"] = per[BATCH] * 1e6
    figures["max_err_N"] = max(r["max |err| vs exact (N)"] for r in table
                               if r["path"] in (OURS, BUILT, BATCH, LOOP))
    figures.update(serve_figures)
    notes = (f"{n} seeded steps (boxes of Table 5.1 size on one or two corners), {rounds} interleaved rounds, "
             f"every QP row on the same steps. Per-solve rows take a built step (`build_step` outside the "
             f"timing; the Clarabel rows include building the update data from it, cvxpy setting its "
             f"parameters); Clarabel and cvxpy at tolerance 1e-11 (`CqpConfig.tol`), OSQP at eps 1e-10 with "
             f"polishing. Batched: `solve_batch` on the steps as arrays, against `build_step` + `solve` per "
             f"step; both from the raw inputs. One block-diagonal Clarabel problem over many steps was tried "
             f"for the batched path and does not pay (about the same time per step, and the stacked gap "
             f"tolerance leaves up to 1e-4 N; docs/deformable-rigid.md). Rollout: the ONNX runner "
             f"(onnxruntime, one thread), {N_POINTS} cloud points, thesis-size model; controller step: "
             f"`force_tracking.greedy_step` with {CANDIDATES} candidates (observation by the virtual cameras "
             f"at the undeformed sponge touching the block, torch on one thread, the QP batch); medians over "
             f"the calls, and the fastest call (`min us/call`: the least contended on a shared machine).")
    if missing:
        notes += f" Not installed, rows skipped: {', '.join(missing)}."
    return {"table": table, "notes": notes, "figures": figures}
