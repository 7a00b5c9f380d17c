"""The relaxed contact QP of thesis 5.3.2 (Eq. 5.7): table forces on a pushed rigid block.

Chapter V predicts the tool's summary contact point and force and the block's
next pose; the forces between block and table are then not learned but
recovered from quasi-static balance and Coulomb friction. This module is that
model-based part, planar (the block moves in the world x-z plane, gravity in
that plane, the table the horizontal line ``z = table_z``).

Conventions (SI throughout, every quantity in the world frame W):

- A planar pose ``q_WB = (x, z, theta)`` places the block frame B: a point
  ``p_B = (x_B, z_B)`` of the block is ``p_W = (x, z) + R(theta) p_B`` with
  ``R(theta) = [[cos, sin], [-sin, cos]]``, the rotation by ``theta`` about
  +y (the x-z block of ``R_y(theta)`` in 3-D, so a Drake ``PlanarJoint``
  angle carries over).
- Generalised forces on the block are ``[f_x, f_z, tau_y]`` taken about the
  centre of mass C; a force ``f`` at ``p`` gives ``tau_y = r_z f_x - r_x f_z``
  with ``r = p - p_WC`` (the y part of ``r x f``), so its Jacobian is
  ``J(p) = [[1, 0], [0, 1], [r_z, -r_x]]``.
- The table's contact frame is W itself (normal +z, tangent +x): a table
  force is ``(f_t, f_n) = (f_x, f_z)``.

Active contacts are the block's vertices at most ``contact_threshold`` above
the table (penetrating ones included), taken from the pose given (the
*predicted* pose in chapter V); each acts at the vertex itself.

The problem solved for each step, with ``x = (f_hat, f_1, ..., f_K)``, is Eq. 5.7

    min   (f_tool - f_hat)^T U (f_tool - f_hat) + rho sum_k f_k^T U f_k
    s.t.  tau_g + J_tool f_hat + sum_k J_k f_k = 0            (3 rows)
          f_k,t - mu f_k,n <= 0,  -f_k,t - mu f_k,n <= 0,  -f_k,n <= 0

with ``tau_g = m (g_x, g_z, 0)`` (gravity acts at C). In the plane the
Coulomb cone ``|f_t| <= mu f_n`` is exactly these two linear rows, so the QP
is exact, not a pyramid approximation. ``rho = 1e-3`` and ``U = I`` as in the
thesis. ``f_hat`` is the tool force nearest the predicted one for which the
block balances; the ``f_k`` are the table forces the chapter reports.

Solving: :class:`ContactQP` builds one Clarabel solver per contact count K
(presolve off, so its data can be overwritten) and for every further step of
that K only updates ``q``, ``A`` and ``b`` and re-solves. Because rho makes
the objective nearly flat in the table forces, Clarabel's default tolerances
(1e-8) leave errors of up to about 1e-3 N in them; :class:`CqpConfig`
tightens the gap and feasibility tolerances to 1e-11, which brings them to
about 1e-6 N of the exact optimum (1e-12 is tighter still but a freshly
built solver then sometimes stops short) (see docs/deformable-rigid.md). :func:`solve_exact` is an
exact reference solver (active-set enumeration on the KKT system) for small K.

A step that cannot balance (no table contact, or no cone force that closes
the torque) has status ``INFEASIBLE`` or ``NO_CONTACT`` and NaN forces,
never zeros: Clarabel reports ``PrimalInfeasible`` with ``x = 0``, which
would otherwise read as "no force".

Entry points: :func:`build_step` (one step's QP data), :meth:`ContactQP.solve`
(one step), :meth:`ContactQP.solve_batch` (arrays of any leading shape, e.g.
(samples, steps), in; forces and status out).
"""

from __future__ import annotations

import enum
import itertools
from dataclasses import dataclass, field

import numpy as np

from contactkit.errors import ContactkitError

__all__ = [
    "CqpConfig",
    "CqpStatus",
    "CqpStep",
    "CqpSolution",
    "CqpBatch",
    "ContactQP",
    "build_step",
    "planar_jacobian",
    "solve_exact",
    "GRAVITY_W",
]

GRAVITY_W = (0.0, -9.81)
"""Default gravity in W's x-z plane [m/s^2]."""

N_EQ = 3
"""Balance rows: f_x, f_z, tau_y."""
ROWS_PER_CONTACT = 3
"""Inequality rows per contact: the two cone sides and f_n >= 0."""


class CqpStatus(enum.IntEnum):
    """Outcome of one step. Only ``SOLVED`` steps carry finite forces."""

    SOLVED = 0
    """Optimal to the configured tolerances."""
    NO_CONTACT = 1
    """No vertex within the contact threshold of the table: nothing to solve."""
    INFEASIBLE = 2
    """No table forces in the friction cones balance the block (Clarabel: (Almost)PrimalInfeasible)."""
    FAILED = 3
    """The solver stopped short (iteration limit, numerical trouble, reduced accuracy)."""


@dataclass(frozen=True)
class CqpConfig:
    """Settings of the relaxed contact QP (rho, U: thesis Eq. 5.7; the rest: ours)."""

    rho: float = 1e-3
    """Weight of the table-force term against the tool-force change (thesis: 1e-3)."""
    weight: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    """U, the symmetric positive definite 2x2 force metric of both terms (thesis: identity)."""
    contact_threshold: float = 1e-3
    """A vertex at most this far above the table [m] is an active contact."""
    table_z: float = 0.0
    """Height of the table line in W [m]."""
    tol: float = 1e-11
    """Clarabel tol_gap_abs, tol_gap_rel and tol_feas (its default 1e-8 leaves up to ~1e-3 N error here)."""
    max_iter: int = 200
    """Clarabel iteration limit per solve."""
    reuse: bool = True
    """Keep one Clarabel solver per contact count and update it (False: build one per step)."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.rho) and self.rho > 0):
            raise ContactkitError(f"CqpConfig.rho must be a finite positive number, got {self.rho}")
        U = np.asarray(self.weight, dtype=np.float64)
        if U.shape != (2, 2) or not np.all(np.isfinite(U)) or not np.allclose(U, U.T):
            raise ContactkitError(f"CqpConfig.weight must be a finite symmetric 2x2 matrix, got {self.weight}")
        if np.linalg.eigvalsh(U)[0] <= 0:
            raise ContactkitError(f"CqpConfig.weight must be positive definite, got {self.weight}")
        if not (np.isfinite(self.contact_threshold) and self.contact_threshold >= 0):
            raise ContactkitError(f"CqpConfig.contact_threshold must be >= 0 m, got {self.contact_threshold}")
        if not np.isfinite(self.table_z):
            raise ContactkitError(f"CqpConfig.table_z must be finite, got {self.table_z}")
        if not (np.isfinite(self.tol) and 0 < self.tol < 1e-3):
            raise ContactkitError(f"CqpConfig.tol must be in (0, 1e-3), got {self.tol}")
        if not (isinstance(self.max_iter, int) and self.max_iter > 0):
            raise ContactkitError(f"CqpConfig.max_iter must be a positive int, got {self.max_iter}")

    @property
    def U(self) -> np.ndarray:
        return np.asarray(self.weight, dtype=np.float64)


def planar_jacobian(p_W: np.ndarray, p_WC: np.ndarray) -> np.ndarray:
    """Map from a force at points to generalised forces ``[f_x, f_z, tau_y]`` about C.

    p_W: (..., 2) points (x, z) [m] in W; p_WC: (2,) or broadcastable centre
    of mass [m] in W. Returns (..., 3, 2).
    """
    r = np.asarray(p_W, dtype=np.float64) - np.asarray(p_WC, dtype=np.float64)
    J = np.zeros(r.shape[:-1] + (3, 2))
    J[..., 0, 0] = 1.0
    J[..., 1, 1] = 1.0
    J[..., 2, 0] = r[..., 1]
    J[..., 2, 1] = -r[..., 0]
    return J


def _rotate(theta: np.ndarray, p: np.ndarray) -> np.ndarray:
    """R(theta) p for (..., 2) points, theta broadcast over their leading axes."""
    c, s = np.cos(theta)[..., None], np.sin(theta)[..., None]
    return np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]], axis=-1)


@dataclass(frozen=True)
class CqpStep:
    """One step's QP: ``min 1/2 x^T P x + q^T x  s.t.  A_eq x = b_eq,  G x <= h``.

    ``x = (f_hat_x, f_hat_z, f_1x, f_1z, ..., f_Kx, f_Kz)`` [N].
    """

    vertex_index: np.ndarray
    """(K,) int, which of the block's vertices are the active contacts."""
    p_W_contacts: np.ndarray
    """(K, 2) contact points in W [m]."""
    p_WC: np.ndarray
    """(2,) centre of mass in W [m]."""
    mu: float
    """Table friction coefficient."""
    P: np.ndarray
    """(n, n) Hessian, n = 2 + 2K."""
    q: np.ndarray
    """(n,) linear term."""
    A_eq: np.ndarray
    """(3, n) balance rows [J_tool, J_1, ..., J_K]."""
    b_eq: np.ndarray
    """(3,) right-hand side -tau_g."""
    G: np.ndarray
    """(3K, n) friction-cone and unilateral rows."""
    h: np.ndarray = field(repr=False)
    """(3K,) zeros."""

    @property
    def n_contacts(self) -> int:
        return int(self.vertex_index.shape[0])


def _check_finite(name: str, value: np.ndarray) -> None:
    if not np.all(np.isfinite(value)):
        bad = np.argwhere(~np.isfinite(value))[0]
        raise ContactkitError(f"cqp: {name} has a non-finite value at index {tuple(int(i) for i in bad)}")


def _check_inputs(mass, mu, arrays: dict[str, np.ndarray]) -> None:
    for name, value in arrays.items():
        _check_finite(name, value)
    _check_finite("mass", mass)
    _check_finite("mu", mu)
    if np.any(mass <= 0):
        i = tuple(int(k) for k in np.argwhere(mass <= 0)[0])
        raise ContactkitError(f"cqp: mass must be positive, got {float(mass[i])} kg at index {i}")
    if np.any(mu < 0):
        i = tuple(int(k) for k in np.argwhere(mu < 0)[0])
        raise ContactkitError(f"cqp: friction mu must be >= 0, got {float(mu[i])} at index {i}")


def _step_from_checked(q_WB, vertices_B, com_B, mass, mu, gravity_W, p_W_tool, f_W_tool,
                       config: CqpConfig, vertex_mask=None) -> CqpStep:
    p_W_vertices = q_WB[:2] + _rotate(q_WB[2], vertices_B)
    active = p_W_vertices[:, 1] - config.table_z <= config.contact_threshold
    if vertex_mask is not None:
        active &= vertex_mask
    index = np.flatnonzero(active)
    contacts = p_W_vertices[index]
    p_WC = q_WB[:2] + _rotate(q_WB[2], com_B)
    K = index.shape[0]
    n = 2 + 2 * K
    U = config.U
    P = np.zeros((n, n))
    P[:2, :2] = 2.0 * U
    for k in range(K):
        P[2 + 2 * k:4 + 2 * k, 2 + 2 * k:4 + 2 * k] = 2.0 * config.rho * U
    q = np.zeros(n)
    q[:2] = -2.0 * U @ f_W_tool
    A_eq = np.zeros((N_EQ, n))
    A_eq[:, :2] = planar_jacobian(p_W_tool, p_WC)
    if K:
        A_eq[:, 2:] = planar_jacobian(contacts, p_WC).transpose(1, 0, 2).reshape(N_EQ, 2 * K)
    b_eq = -mass * np.array([gravity_W[0], gravity_W[1], 0.0])
    G = np.zeros((ROWS_PER_CONTACT * K, n))
    for k in range(K):
        r, c = ROWS_PER_CONTACT * k, 2 + 2 * k
        G[r, c], G[r, c + 1] = 1.0, -mu          # f_t <= mu f_n
        G[r + 1, c], G[r + 1, c + 1] = -1.0, -mu  # -f_t <= mu f_n
        G[r + 2, c + 1] = -1.0                    # f_n >= 0
    return CqpStep(vertex_index=index, p_W_contacts=contacts, p_WC=p_WC, mu=float(mu), P=P, q=q,
                   A_eq=A_eq, b_eq=b_eq, G=G, h=np.zeros(ROWS_PER_CONTACT * K))


def build_step(q_WB, vertices_B, com_B, mass, mu, p_W_tool, f_W_tool, gravity_W=GRAVITY_W,
               config: CqpConfig | None = None, vertex_mask=None) -> CqpStep:
    """The QP of one step.

    q_WB: (3,) block pose (x [m], z [m], theta [rad]); vertices_B: (V, 2) the
    block polygon's vertices in B [m]; com_B: (2,) centre of mass in B [m];
    mass [kg] > 0; mu >= 0 table friction; p_W_tool: (2,) tool contact point
    in W [m]; f_W_tool: (2,) predicted tool force on the block in W [N];
    gravity_W: (2,) [m/s^2]; vertex_mask: optional (V,) bool, False for
    padding vertices (never in contact). Raises ContactkitError on bad input.
    """
    config = config or CqpConfig()
    arrays = {name: np.asarray(v, dtype=np.float64) for name, v in
              [("q_WB", q_WB), ("vertices_B", vertices_B), ("com_B", com_B), ("p_W_tool", p_W_tool),
               ("f_W_tool", f_W_tool), ("gravity_W", gravity_W)]}
    shapes = {"q_WB": (3,), "com_B": (2,), "p_W_tool": (2,), "f_W_tool": (2,), "gravity_W": (2,)}
    for name, shape in shapes.items():
        if arrays[name].shape != shape:
            raise ContactkitError(f"cqp: {name} must have shape {shape}, got {arrays[name].shape}")
    if arrays["vertices_B"].ndim != 2 or arrays["vertices_B"].shape[1] != 2:
        raise ContactkitError(f"cqp: vertices_B must have shape (V, 2), got {arrays['vertices_B'].shape}")
    mass_a, mu_a = np.asarray(mass, dtype=np.float64), np.asarray(mu, dtype=np.float64)
    _check_inputs(mass_a, mu_a, arrays)
    mask = None if vertex_mask is None else np.asarray(vertex_mask, dtype=bool)
    return _step_from_checked(arrays["q_WB"], arrays["vertices_B"], arrays["com_B"], float(mass_a),
                              float(mu_a), arrays["gravity_W"], arrays["p_W_tool"], arrays["f_W_tool"],
                              config, mask)


@dataclass(frozen=True)
class CqpSolution:
    """One step's result; forces are NaN unless ``status`` is SOLVED."""

    status: CqpStatus
    f_W_contacts: np.ndarray
    """(K, 2) table forces (f_t, f_n) = (f_x, f_z) on the block in W [N], in ``vertex_index`` order."""
    f_W_tool_hat: np.ndarray
    """(2,) the balancing tool force f_hat [N]."""
    iterations: int = 0
    """Clarabel iterations (0 for NO_CONTACT and for :func:`solve_exact`)."""


def _nan_solution(status: CqpStatus, K: int, iterations: int = 0) -> CqpSolution:
    return CqpSolution(status, np.full((K, 2), np.nan), np.full(2, np.nan), iterations)


def solve_exact(step: CqpStep, tol: float = 1e-9) -> CqpSolution:
    """Exact optimum by enumerating the active sets of ``G x <= h`` (reference; small K only).

    For every set W of inequality rows whose gradients, with the balance rows,
    are linearly independent, the equality-constrained KKT system is solved;
    a point that satisfies every inequality (within ``tol`` relative) with
    multipliers of W >= 0 is the optimum (P is positive definite, so it is
    unique). Sets with dependent rows need not be tried: if the optimum's
    multipliers use a dependent set, Caratheodory's theorem gives an
    independent subset with non-negative multipliers too. No valid point:
    INFEASIBLE. Cost grows as the number of subsets of the 3K rows (K <= 4).
    """
    K = step.n_contacts
    if K > 4:
        raise ContactkitError(f"solve_exact enumerates active sets: at most 4 contacts, got {K}")
    # Reduce the balance rows to an independent set (they are dependent when every point coincides).
    Uu, S, Vt = np.linalg.svd(step.A_eq, full_matrices=True)
    scale = max(1.0, float(np.abs(step.A_eq).max()))
    r = int(np.sum(S > 1e-12 * scale))
    d = Uu.T @ step.b_eq
    rhs_scale = max(1.0, float(np.abs(step.b_eq).max()), float(np.abs(step.q).max()))
    if np.any(np.abs(d[r:]) > tol * rhs_scale):
        return _nan_solution(CqpStatus.INFEASIBLE, K)
    E = S[:r, None] * Vt[:r]
    e = d[:r]
    n = step.P.shape[0]
    m = step.G.shape[0]
    best: tuple[float, np.ndarray] | None = None
    # All active sets of one size at once: stacked rank checks and KKT solves.
    for size in range(0, min(m, n - r) + 1):
        combos = list(itertools.combinations(range(m), size))
        sets = np.array(combos, dtype=np.intp).reshape(len(combos), size)
        rows = r + size
        M = np.concatenate([np.broadcast_to(E, (len(sets), r, n)), step.G[sets]], axis=1)
        sv = np.linalg.svd(M, compute_uv=False)
        independent = sv[:, -1] > 1e-10 * scale if rows else np.ones(len(sets), dtype=bool)
        sets, M = sets[independent], M[independent]
        if not len(sets):
            continue
        kkt = np.zeros((len(sets), n + rows, n + rows))
        kkt[:, :n, :n] = step.P
        kkt[:, :n, n:] = M.transpose(0, 2, 1)
        kkt[:, n:, :n] = M
        rhs = np.concatenate([np.broadcast_to(-step.q, (len(sets), n)), np.broadcast_to(e, (len(sets), r)),
                              step.h[sets]], axis=1)
        sol = np.linalg.solve(kkt, rhs[..., None])[..., 0]
        x, lam = sol[:, :n], sol[:, n + r:]
        x_scale = np.maximum(1.0, np.abs(x).max(axis=1))
        ok = np.all(x @ step.G.T - step.h <= tol * x_scale[:, None], axis=1)
        ok &= np.all(lam >= -tol * rhs_scale, axis=1)
        for xi in x[ok]:
            obj = 0.5 * xi @ step.P @ xi + step.q @ xi
            if best is None or obj < best[0]:
                best = (obj, xi)
    if best is None:
        return _nan_solution(CqpStatus.INFEASIBLE, K)
    x = best[1]
    return CqpSolution(CqpStatus.SOLVED, x[2:].reshape(K, 2), x[:2].copy())


@dataclass(frozen=True)
class CqpBatch:
    """Results of :meth:`ContactQP.solve_batch` for leading shape ``S`` (e.g. (samples, steps)).

    Forces are NaN wherever ``status != SOLVED``; on SOLVED steps an inactive
    vertex carries an exact zero (it is not in contact).
    """

    status: np.ndarray
    """S int8, :class:`CqpStatus` values."""
    f_W_contacts: np.ndarray
    """S + (V, 2) table force per block vertex (f_t, f_n) = (f_x, f_z) in W [N]."""
    f_W_tool_hat: np.ndarray
    """S + (2,) balancing tool force f_hat in W [N]."""
    active: np.ndarray
    """S + (V,) bool, the vertices taken as contacts."""
    iterations: np.ndarray
    """S int32, Clarabel iterations."""


_STATUS_FROM_CLARABEL = {"Solved": CqpStatus.SOLVED, "PrimalInfeasible": CqpStatus.INFEASIBLE,
                         "AlmostPrimalInfeasible": CqpStatus.INFEASIBLE}


class ContactQP:
    """The Eq. 5.7 solver: one Clarabel solver per contact count, updated step after step.

    ``clarabel`` is a core dependency. The matrix ``A = [A_eq; G]`` keeps one
    sparsity pattern per K (structural entries stay stored even when a lever
    arm or mu is exactly 0), so an update overwrites its values in place.
    """

    def __init__(self, config: CqpConfig | None = None):
        import clarabel
        from scipy import sparse

        self.config = config or CqpConfig()
        self._clarabel = clarabel
        self._sparse = sparse
        self._solvers: dict[int, tuple[object, np.ndarray, np.ndarray]] = {}
        self.builds = 0
        """How many Clarabel solvers were constructed (reuse: one per distinct K)."""

    def _settings(self):
        s = self._clarabel.DefaultSettings()
        s.verbose = False
        s.presolve_enable = False  # data updates are refused with presolve on
        s.input_sparse_dropzeros = False
        s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = self.config.tol
        s.max_iter = self.config.max_iter
        return s

    @staticmethod
    def _pattern(K: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of A's structural entries, in CSC (column-major) order."""
        rows, cols = [], []
        # f_hat_x, f_hat_z: force rows and the torque row.
        for c, pair in enumerate([(0, 2), (1, 2)]):
            rows += list(pair)
            cols += [c] * 2
        for k in range(K):
            r = N_EQ + ROWS_PER_CONTACT * k
            c = 2 + 2 * k
            rows += [0, 2, r, r + 1]
            cols += [c] * 4
            rows += [1, 2, r, r + 1, r + 2]
            cols += [c + 1] * 5
        return np.array(rows), np.array(cols)

    def _build(self, step: CqpStep, rows: np.ndarray, cols: np.ndarray):
        K = step.n_contacts
        A = np.vstack([step.A_eq, step.G])
        n = A.shape[1]
        indptr = np.searchsorted(cols, np.arange(n + 1))
        A_csc = self._sparse.csc_matrix((A[rows, cols], rows, indptr), shape=A.shape)
        P_csc = self._sparse.csc_matrix(np.triu(step.P))
        cones = [self._clarabel.ZeroConeT(N_EQ)]
        if K:
            cones.append(self._clarabel.NonnegativeConeT(ROWS_PER_CONTACT * K))
        self.builds += 1
        return self._clarabel.DefaultSolver(P_csc, step.q, A_csc, np.concatenate([step.b_eq, step.h]),
                                            cones, self._settings())

    def solve(self, step: CqpStep) -> CqpSolution:
        """Solve one step (from :func:`build_step`); NaN forces unless SOLVED."""
        K = step.n_contacts
        if K == 0:
            return _nan_solution(CqpStatus.NO_CONTACT, 0)
        b = np.concatenate([step.b_eq, step.h])
        cached = self._solvers.get(K) if self.config.reuse else None
        if cached is None:
            rows, cols = self._pattern(K)
            solver = self._build(step, rows, cols)
            if self.config.reuse:
                self._solvers[K] = (solver, rows, cols)
        else:
            solver, rows, cols = cached
            A = np.vstack([step.A_eq, step.G])
            solver.update(q=step.q, A=A[rows, cols], b=b)
        result = solver.solve()
        status = _STATUS_FROM_CLARABEL.get(str(result.status), CqpStatus.FAILED)
        if status is not CqpStatus.SOLVED:
            return _nan_solution(status, K, int(result.iterations))
        x = np.asarray(result.x, dtype=np.float64)
        return CqpSolution(status, x[2:].reshape(K, 2), x[:2].copy(), int(result.iterations))

    def solve_batch(self, q_WB, vertices_B, com_B, mass, mu, p_W_tool, f_W_tool, gravity_W=GRAVITY_W,
                    vertex_mask=None) -> CqpBatch:
        """Solve every step of a batch; inputs broadcast over a common leading shape S.

        q_WB: S + (3,) block poses (x, z [m], theta [rad]); vertices_B:
        S + (V, 2) block vertices in B [m] (e.g. (V, 2) for one block);
        com_B: S + (2,) [m]; mass: S [kg]; mu: S; p_W_tool, f_W_tool: S + (2,)
        [m], [N]; gravity_W: S + (2,) [m/s^2]; vertex_mask: S + (V,) bool,
        False marks padding when blocks with fewer vertices share the batch.
        Everything is checked first: one bad value anywhere raises a
        ContactkitError naming the field and index before anything is solved.
        """
        f = {name: np.asarray(v, dtype=np.float64) for name, v in
             [("q_WB", q_WB), ("com_B", com_B), ("p_W_tool", p_W_tool), ("f_W_tool", f_W_tool),
              ("gravity_W", gravity_W)]}
        V_B = np.asarray(vertices_B, dtype=np.float64)
        mass_a, mu_a = np.asarray(mass, dtype=np.float64), np.asarray(mu, dtype=np.float64)
        widths = {"q_WB": 3, "com_B": 2, "p_W_tool": 2, "f_W_tool": 2, "gravity_W": 2}
        for name, w in widths.items():
            if f[name].ndim < 1 or f[name].shape[-1] != w:
                raise ContactkitError(f"cqp: {name} must end in ({w},), got shape {f[name].shape}")
        if V_B.ndim < 2 or V_B.shape[-1] != 2:
            raise ContactkitError(f"cqp: vertices_B must end in (V, 2), got shape {V_B.shape}")
        mask = None if vertex_mask is None else np.asarray(vertex_mask, dtype=bool)
        try:
            S = np.broadcast_shapes(*(a.shape[:-1] for a in f.values()), V_B.shape[:-2], mass_a.shape,
                                    mu_a.shape, *(() if mask is None else (mask.shape[:-1],)))
        except ValueError as exc:
            raise ContactkitError(f"cqp: batch inputs do not broadcast to one leading shape ({exc})") from None
        _check_inputs(mass_a, mu_a, {**f, "vertices_B": V_B})
        V = V_B.shape[-2]
        if mask is not None and mask.shape[-1] != V:
            raise ContactkitError(f"cqp: vertex_mask must end in ({V},), got shape {mask.shape}")
        flat = {name: np.broadcast_to(a, S + a.shape[-1:]).reshape(-1, a.shape[-1]) for name, a in f.items()}
        V_flat = np.broadcast_to(V_B, S + (V, 2)).reshape(-1, V, 2)
        m_flat = np.broadcast_to(mass_a, S).reshape(-1)
        mu_flat = np.broadcast_to(mu_a, S).reshape(-1)
        mask_flat = None if mask is None else np.broadcast_to(mask, S + (V,)).reshape(-1, V)
        N = int(np.prod(S, dtype=np.int64))
        status = np.empty(N, dtype=np.int8)
        forces = np.full((N, V, 2), np.nan)
        f_hat = np.full((N, 2), np.nan)
        active = np.zeros((N, V), dtype=bool)
        iters = np.zeros(N, dtype=np.int32)
        if not self.config.reuse:
            # No solver cache to update: the step-by-step path, one solver built per step.
            for i in range(N):
                step = _step_from_checked(flat["q_WB"][i], V_flat[i], flat["com_B"][i], m_flat[i], mu_flat[i],
                                          flat["gravity_W"][i], flat["p_W_tool"][i], flat["f_W_tool"][i],
                                          self.config, None if mask_flat is None else mask_flat[i])
                sol = self.solve(step)
                status[i] = sol.status
                iters[i] = sol.iterations
                active[i, step.vertex_index] = True
                if sol.status is CqpStatus.SOLVED:
                    forces[i] = 0.0
                    forces[i, step.vertex_index] = sol.f_W_contacts
                    f_hat[i] = sol.f_W_tool_hat
        else:
            self._solve_flat(flat, V_flat, m_flat, mu_flat, mask_flat, status, forces, f_hat, active, iters)
        return CqpBatch(status=status.reshape(S), f_W_contacts=forces.reshape(S + (V, 2)),
                        f_W_tool_hat=f_hat.reshape(S + (2,)), active=active.reshape(S + (V,)),
                        iterations=iters.reshape(S))

    def _solve_flat(self, flat, V_flat, m_flat, mu_flat, mask_flat, status, forces, f_hat, active, iters) -> None:
        """The batched path: every step's QP data at once (numpy over the steps of each contact count K),
        then one ``update`` + ``solve`` of the cached K solver per step. The same data, in the same
        structural order, as :meth:`solve` on :func:`build_step`'s steps, so the same answers; what it saves
        is building a :class:`CqpStep` and its dense matrices per step. (One block-diagonal Clarabel problem
        over many steps was tried and does not pay here: Clarabel's time grows with the stacked size, its
        interior-point iterations with the number of blocks, and the stacked gap tolerance loosens each
        step's accuracy; docs/deformable-rigid.md.)"""
        cfg = self.config
        U = cfg.U
        theta = flat["q_WB"][:, 2]
        p_W = flat["q_WB"][:, None, :2] + _rotate(theta, V_flat)                   # (N, V, 2)
        act = p_W[..., 1] - cfg.table_z <= cfg.contact_threshold
        if mask_flat is not None:
            act &= mask_flat
        active[:] = act
        p_WC = flat["q_WB"][:, :2] + _rotate(theta, flat["com_B"][:, None])[:, 0]     # (N, 2)
        r_tool = flat["p_W_tool"] - p_WC
        K_all = act.sum(axis=1)
        status[K_all == 0] = CqpStatus.NO_CONTACT
        # Active vertices of each step in vertex order (a stable sort puts them first).
        order = np.argsort(~act, axis=1, kind="stable")
        for K in np.unique(K_all[K_all > 0]):
            K = int(K)
            idx = np.flatnonzero(K_all == K)
            M = len(idx)
            vid = order[idx, :K]                                                      # (M, K)
            r_c = np.take_along_axis(p_W[idx], vid[..., None], axis=1) - p_WC[idx, None]  # (M, K, 2)
            mu = mu_flat[idx]
            # A's values in the CSC order of _pattern(K): f_hat's two columns, then per contact its two.
            vals = np.empty((M, 4 + 9 * K))
            vals[:, 0], vals[:, 1] = 1.0, r_tool[idx, 1]
            vals[:, 2], vals[:, 3] = 1.0, -r_tool[idx, 0]
            per = vals[:, 4:].reshape(M, K, 9)
            per[..., 0], per[..., 1], per[..., 2], per[..., 3] = 1.0, r_c[..., 1], 1.0, -1.0
            per[..., 4], per[..., 5] = 1.0, -r_c[..., 0]
            per[..., 6], per[..., 7], per[..., 8] = -mu[:, None], -mu[:, None], -1.0
            q = np.zeros((M, 2 + 2 * K))
            q[:, :2] = -2.0 * flat["f_W_tool"][idx] @ U.T
            b = np.zeros((M, N_EQ + ROWS_PER_CONTACT * K))
            b[:, :2] = -m_flat[idx, None] * flat["gravity_W"][idx]
            start = 0
            if K not in self._solvers:  # the first step of this K builds (and caches) its solver
                i = idx[0]
                step = _step_from_checked(flat["q_WB"][i], V_flat[i], flat["com_B"][i], m_flat[i], mu_flat[i],
                                          flat["gravity_W"][i], flat["p_W_tool"][i], flat["f_W_tool"][i],
                                          cfg, None if mask_flat is None else mask_flat[i])
                self._store(i, self.solve(step), vid[0], status, forces, f_hat, iters)
                start = 1
            solver = self._solvers[K][0]
            for j in range(start, M):
                solver.update(q=q[j], A=vals[j], b=b[j])
                result = solver.solve()
                st = _STATUS_FROM_CLARABEL.get(str(result.status), CqpStatus.FAILED)
                i = idx[j]
                status[i], iters[i] = st, result.iterations
                if st is CqpStatus.SOLVED:
                    x = np.asarray(result.x, dtype=np.float64)
                    forces[i] = 0.0
                    forces[i, vid[j]] = x[2:].reshape(K, 2)
                    f_hat[i] = x[:2]

    @staticmethod
    def _store(i, sol: CqpSolution, vid, status, forces, f_hat, iters) -> None:
        status[i], iters[i] = sol.status, sol.iterations
        if sol.status is CqpStatus.SOLVED:
            forces[i] = 0.0
            forces[i, vid] = sol.f_W_contacts
            f_hat[i] = sol.f_W_tool_hat
