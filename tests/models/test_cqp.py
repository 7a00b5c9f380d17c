"""The relaxed contact QP (thesis Eq. 5.7): Clarabel against an exact active-set oracle and cvxpy.

cvxpy is a test-only reference (the ``dev`` extra), always called with the solver named.

Instances are blocks from Table 5.1 (rectangle, triangle, pentagon; mass
0.3-0.43 kg; mu = 0.2 + 0.6 Beta(2, 5)) resting on the table on one or two
vertices, pushed at a point of their boundary. Three kinds, seeded:

- *balanced*: table forces drawn inside the friction cones and the tool
  force and point chosen so that Eq. 5.6 (no relaxation) is feasible;
- *relaxed*: the tool force of a balanced instance perturbed until Eq. 5.6 is
  infeasible (checked by an LP), so only the relaxation balances it;
- *unbalanced*: Eq. 5.7 itself infeasible (mu = 0 on one vertex with the
  tool point horizontally between it and the centre of mass, or the block
  lifted off the table), which must come back flagged with NaN forces.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from contactkit.errors import ContactkitError
from contactkit.geometry.transforms import axis_angle_to_matrix
from contactkit.models.cqp import (
    ContactQP,
    CqpConfig,
    CqpStatus,
    build_step,
    solve_exact,
)

G_W = np.array([0.0, -9.81])
ACCURACY_N = 1e-5
"""The agreement asked of Clarabel against the oracle and against cvxpy."""


def shape_vertices(rng, kind: str) -> np.ndarray:
    """A Table 5.1 polygon in B (x, z) [m], counter-clockwise seen from -y, centred near 0."""
    w, h = rng.uniform(0.05, 0.1), rng.uniform(0.08, 0.15)
    if kind == "rectangle":
        V = [[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]]
    elif kind == "triangle":
        V = [[-w / 2, -h / 3], [w / 2, -h / 3], [rng.uniform(-w / 2, w / 2), 2 * h / 3]]
    else:
        l = rng.uniform(0.05, 0.1)
        R = l / (2 * np.sin(np.pi / 5))
        a = -np.pi / 2 - np.pi / 5 + 2 * np.pi * np.arange(5) / 5
        V = np.stack([R * np.cos(a), R * np.sin(a)], axis=1)
    return np.asarray(V, dtype=np.float64)


@functools.lru_cache(maxsize=4096)
def rotation_y(theta: float) -> np.ndarray:
    return axis_angle_to_matrix(np.array([0.0, theta, 0.0]))


def world_points(q_WB, p_B):
    """p_B (N, 2) in W through the 3-D rotation about +y (independent of the module's planar one)."""
    R = rotation_y(float(q_WB[2]))
    p3 = np.stack([p_B[:, 0], np.zeros(len(p_B)), p_B[:, 1]], axis=1) @ R.T
    return p3[:, [0, 2]] + q_WB[:2]


def torque_y(r, f):
    """y component of r x f for planar (x, z) vectors, via the 3-D cross product."""
    r3 = np.stack([r[..., 0], np.zeros(r.shape[:-1]), r[..., 1]], axis=-1)
    f3 = np.stack([f[..., 0], np.zeros(f.shape[:-1]), f[..., 1]], axis=-1)
    return np.cross(r3, f3)[..., 1]


def eq56_feasible(inst, contacts_W, tol=1e-9):
    """Whether Eq. 5.6 (the unrelaxed balance) has a solution, by hand for one or two contacts.

    The balance is 3 equations in the 2K table-force components. K = 1: the
    least-squares solution must balance exactly and lie in the cone. K = 2:
    the solutions are a line f_p + t n (n spans the null space), and the six
    cone rows each bound t; feasible iff the bounds leave an interval.
    """
    K = len(contacts_W)
    if K == 0:
        return False
    p_WC = world_points(inst["q_WB"], inst["com_B"][None])[0]
    r = contacts_W - p_WC
    A = np.zeros((3, 2 * K))
    A[0, 0::2], A[1, 1::2] = 1.0, 1.0
    A[2, 0::2], A[2, 1::2] = r[:, 1], -r[:, 0]
    f_t = inst["f_W_tool"]
    rhs = -np.array([inst["mass"] * G_W[0] + f_t[0], inst["mass"] * G_W[1] + f_t[1],
                     torque_y(inst["p_W_tool"] - p_WC, f_t)])
    mu = inst["mu"]
    C = np.zeros((3 * K, 2 * K))  # C f <= 0: both cone sides and f_n >= 0
    for k in range(K):
        C[3 * k:3 * k + 3, 2 * k:2 * k + 2] = [[1.0, -mu], [-1.0, -mu], [0.0, -1.0]]
    f_p = np.linalg.lstsq(A, rhs, rcond=None)[0]
    if np.abs(A @ f_p - rhs).max() > tol:
        return False
    if K == 1:
        return bool(np.all(C @ f_p <= tol))
    assert K == 2
    n = np.linalg.svd(A)[2][-1]
    a, c = C @ n, -(C @ f_p)  # rows: a t <= c
    lo = max([ci / ai for ai, ci in zip(a, c) if ai < -1e-12], default=-np.inf)
    hi = min([ci / ai for ai, ci in zip(a, c) if ai > 1e-12], default=np.inf)
    return bool(lo <= hi + tol and np.all(c[np.abs(a) <= 1e-12] >= -tol))


def make_instance(rng, kind: str) -> dict:
    """One seeded instance of the given kind (see the module docstring)."""
    shape = ["rectangle", "triangle", "pentagon"][rng.integers(3)]
    V = shape_vertices(rng, shape)
    two = rng.random() < 0.6 and kind != "unbalanced"  # an unbalanced block is lifted or on one vertex
    # Rest on the edge V0-V1 (two contacts, within the threshold) or tip onto V0 alone.
    edge = V[1] - V[0]
    theta = np.arctan2(edge[1], edge[0])  # rotating by +theta about +y levels the edge
    if not two:
        theta += rng.uniform(0.05, 0.35)
    q = np.array([rng.uniform(-0.2, 0.2), 0.0, theta])
    low = world_points(q, V)[:, 1].min()
    q[1] = -low + rng.uniform(-2e-4, 3e-4)
    com_B = V.mean(axis=0) + rng.uniform(-0.005, 0.005, 2)
    inst = dict(q_WB=q, vertices_B=V, com_B=com_B, mass=rng.uniform(0.3, 0.43),
                mu=0.2 + 0.6 * rng.beta(2, 5))
    V_W = world_points(q, V)
    contacts = V_W[V_W[:, 1] <= 1e-3]
    if kind == "unbalanced":
        if rng.random() < 0.5:
            inst["q_WB"] = q + np.array([0.0, rng.uniform(0.002, 0.02), 0.0])  # lifted: no contact
        else:
            inst["mu"] = 0.0
    # Table forces inside the cones, then the tool wrench that balances them.
    f_c = []
    for _ in contacts:
        fn = rng.uniform(0.3, 4.0)
        f_c.append([rng.uniform(-0.95, 0.95) * inst["mu"] * fn, fn])
    f_c = np.asarray(f_c).reshape(-1, 2)
    p_WC = world_points(q, com_B[None])[0]
    force = -(inst["mass"] * G_W + f_c.sum(axis=0))
    torque = -torque_y(contacts - p_WC, f_c).sum()
    # A point on the force's line of action (r . n = torque, n = (-f_z, f_x)) near a random side point.
    i = rng.integers(len(V))
    side = world_points(q, (V[i] + rng.uniform(0.2, 0.8) * (V[(i + 1) % len(V)] - V[i]))[None])[0]
    n = np.array([-force[1], force[0]])
    r0 = side - p_WC
    r = r0 + (torque - r0 @ n) / (n @ n) * n
    inst["p_W_tool"], inst["f_W_tool"] = p_WC + r, force
    inst["f_c_drawn"] = f_c
    if kind == "balanced" and inst["mu"] > 0:
        assert eq56_feasible(inst, contacts)
    if kind == "relaxed":
        for _ in range(50):
            trial = dict(inst, f_W_tool=force + rng.normal(0, 1.5, 2))
            if not eq56_feasible(trial, contacts):
                inst = trial
                break
        else:  # pragma: no cover - the seeds below always find one
            raise AssertionError("no Eq. 5.6-infeasible perturbation found")
    if kind == "unbalanced" and inst["mu"] == 0.0:
        # f_hat is free, so it takes the force balance; what is left is the moment about the tool point:
        # sum_k (x_k - x_t) f_n,k = (x_C - x_t) m |g| with f_n,k >= 0 (mu = 0: normal forces only). With the
        # tool point horizontally between the centre of mass and the one contact no f_n >= 0 closes it.
        (x_k,) = contacts[:, 0]
        inst["p_W_tool"] = np.array([0.5 * (p_WC[0] + x_k), inst["p_W_tool"][1]])
    inst["kind"] = kind
    return inst


def make_instances(n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    kinds = rng.choice(["balanced", "relaxed", "unbalanced"], size=n, p=[0.45, 0.4, 0.15])
    return [make_instance(rng, str(k)) for k in kinds]


def step_of(inst, config=None):
    return build_step(inst["q_WB"], inst["vertices_B"], inst["com_B"], inst["mass"], inst["mu"],
                      inst["p_W_tool"], inst["f_W_tool"], G_W, config=config)


def max_force_error(a, b) -> float:
    return max(float(np.abs(a.f_W_contacts - b.f_W_contacts).max(initial=0.0)),
               float(np.abs(a.f_W_tool_hat - b.f_W_tool_hat).max()))


@pytest.fixture(scope="module")
def instances():
    return make_instances(1000, seed=29)


@pytest.fixture(scope="module")
def solved(instances):
    """(steps, Clarabel solutions with reuse, oracle solutions) for the 1000 instances."""
    qp = ContactQP()
    steps = [step_of(i) for i in instances]
    return steps, [qp.solve(s) for s in steps], [solve_exact(s) for s in steps], qp


def test_instances_cover_every_case(instances, solved):
    steps, _, exact, _ = solved
    kinds = [i["kind"] for i in instances]
    K = np.array([s.n_contacts for s in steps])
    assert min(kinds.count(k) for k in ("balanced", "relaxed", "unbalanced")) >= 100
    assert (K == 0).sum() >= 30 and (K == 1).sum() >= 200 and (K == 2).sum() >= 200
    infeasible = sum(e.status is CqpStatus.INFEASIBLE and s.n_contacts > 0 for e, s in zip(exact, steps))
    assert infeasible >= 50  # mu = 0 instances the oracle rejects with a contact, not only "no contact"


def test_clarabel_matches_exact_oracle(instances, solved):
    steps, sols, exact, qp = solved
    errors = []
    for inst, step, sol, ex in zip(instances, steps, sols, exact):
        if step.n_contacts == 0:
            assert sol.status is CqpStatus.NO_CONTACT
            continue
        assert sol.status == ex.status, inst["kind"]
        if ex.status is CqpStatus.SOLVED:
            errors.append(max_force_error(sol, ex))
    assert len(errors) >= 700
    assert max(errors) <= ACCURACY_N, max(errors)
    assert qp.builds == 2  # one Clarabel solver per contact count (1 and 2), updated for every other step


def test_every_feasible_kind_solves(instances, solved):
    _, sols, _, _ = solved
    for inst, sol in zip(instances, sols):
        if inst["kind"] in ("balanced", "relaxed"):
            assert sol.status is CqpStatus.SOLVED, inst["kind"]


def test_infeasible_steps_are_nan_not_zero(instances, solved):
    steps, sols, _, _ = solved
    flagged = [s for s in sols if s.status is not CqpStatus.SOLVED]
    assert len(flagged) >= 50
    for sol in flagged:
        assert sol.status in (CqpStatus.NO_CONTACT, CqpStatus.INFEASIBLE)
        assert np.isnan(sol.f_W_contacts).all() and np.isnan(sol.f_W_tool_hat).all()
    # Clarabel's own infeasibility certificate (x = 0 there) on steps with a contact, not only "no contact".
    assert sum(s.status is CqpStatus.INFEASIBLE and s.f_W_contacts.shape == (1, 2) for s in flagged) >= 50


def test_solution_satisfies_balance_and_cones(instances, solved):
    """Independently of both solvers: balance with f_hat (3-D cross products) and the cones."""
    steps, sols, _, _ = solved
    for inst, step, sol in zip(instances, steps, sols):
        if sol.status is not CqpStatus.SOLVED:
            continue
        p_WC = world_points(inst["q_WB"], inst["com_B"][None])[0]
        f_c = sol.f_W_contacts
        force = inst["mass"] * G_W + sol.f_W_tool_hat + f_c.sum(axis=0)
        torque = torque_y(inst["p_W_tool"] - p_WC, sol.f_W_tool_hat) + torque_y(step.p_W_contacts - p_WC, f_c).sum()
        assert np.abs(force).max() < 1e-7 and abs(torque) < 1e-8
        assert (f_c[:, 1] >= -1e-7).all() and (np.abs(f_c[:, 0]) <= inst["mu"] * f_c[:, 1] + 1e-7).all()


def test_balanced_instances_barely_move_the_tool_force(instances, solved):
    """Where Eq. 5.6 is feasible, |f_hat - f_tool| <= sqrt(rho) |f_c*| for the drawn balancing f_c*.

    (The optimum costs no more than the point (f_tool, f_c*), whose cost is
    rho |f_c*|^2.) Where Eq. 5.6 is infeasible f_hat must move.
    """
    _, sols, _, _ = solved
    for inst, sol in zip(instances, sols):
        shift = np.linalg.norm(sol.f_W_tool_hat - inst["f_W_tool"])
        if inst["kind"] == "balanced":
            assert shift <= np.sqrt(1e-3) * np.linalg.norm(inst["f_c_drawn"]) + 1e-9
        elif inst["kind"] == "relaxed":
            assert shift > 1e-6


def test_reuse_gives_the_same_answer_as_building_each_time(instances, solved):
    steps, sols, _, _ = solved
    fresh = ContactQP(CqpConfig(reuse=False))
    for step, sol in zip(steps[:100], sols[:100]):
        other = fresh.solve(step)
        assert other.status == sol.status
        if sol.status is CqpStatus.SOLVED:
            # An updated solver keeps the equilibration of its first problem: equal to solver accuracy.
            assert max_force_error(other, sol) < 1e-6  # (both within ACCURACY_N of the oracle)
    assert fresh.builds == sum(s.n_contacts > 0 for s in steps[:100])


def test_default_clarabel_tolerances_are_not_enough(solved):
    """Why CqpConfig tightens the tolerances: at Clarabel's 1e-8 the rho-flat objective leaves > 1e-5 N."""
    steps, _, exact, _ = solved
    loose = ContactQP(CqpConfig(tol=1e-8))
    worst = max(max_force_error(loose.solve(s), e) for s, e in zip(steps, exact) if e.status is CqpStatus.SOLVED)
    assert worst > ACCURACY_N


class CvxpyReference:
    """Eq. 5.7 written out in cvxpy from an instance alone (its own contacts, lever arms and cone), one
    DPP-parametrised problem per contact count K, solved with the solver named (``cp.CLARABEL``: cvxpy
    would pick MOSEK when it is installed) at tolerances 1e-10."""

    def __init__(self, cp):
        self.cp, self.problems = cp, {}

    def _problem(self, K: int):
        cp = self.cp
        f_tool, r_t, mg, mu = cp.Parameter(2), cp.Parameter(2), cp.Parameter(2), cp.Parameter(nonneg=True)
        r_c = cp.Parameter((K, 2))
        f_hat, F = cp.Variable(2), cp.Variable((K, 2))
        cons = [mg + f_hat + cp.sum(F, axis=0) == 0,
                r_t[1] * f_hat[0] - r_t[0] * f_hat[1] + cp.sum(cp.multiply(r_c[:, 1], F[:, 0])
                                                            - cp.multiply(r_c[:, 0], F[:, 1])) == 0,
                cp.abs(F[:, 0]) <= mu * F[:, 1], F[:, 1] >= 0]
        prob = cp.Problem(cp.Minimize(cp.sum_squares(f_tool - f_hat) + 1e-3 * cp.sum_squares(F)), cons)
        assert prob.is_dpp()
        return prob, (f_tool, r_t, mg, mu, r_c), (f_hat, F)

    def solve(self, inst):
        V_W = world_points(inst["q_WB"], inst["vertices_B"])
        contacts = V_W[V_W[:, 1] <= 1e-3]
        K = len(contacts)
        if K not in self.problems:
            self.problems[K] = self._problem(K)
        prob, (f_tool, r_t, mg, mu, r_c), (f_hat, F) = self.problems[K]
        p_WC = world_points(inst["q_WB"], inst["com_B"][None])[0]
        f_tool.value, r_t.value = inst["f_W_tool"], inst["p_W_tool"] - p_WC
        mg.value, mu.value, r_c.value = inst["mass"] * G_W, inst["mu"], contacts - p_WC
        prob.solve(solver=self.cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        return prob.status, F.value, f_hat.value


def test_matches_cvxpy_on_every_instance(instances, solved):
    """All 1000 instances with a contact: the same status (optimal or infeasible) and forces to 1e-5 N."""
    cp = pytest.importorskip("cvxpy")
    steps, sols, _, _ = solved
    ref = CvxpyReference(cp)
    errors, infeasible = [], 0
    for inst, step, sol in zip(instances, steps, sols):
        if step.n_contacts == 0:
            continue
        status, F, f_hat = ref.solve(inst)
        if sol.status is CqpStatus.INFEASIBLE:
            assert status == cp.INFEASIBLE, inst["kind"]
            infeasible += 1
            continue
        assert status == cp.OPTIMAL, inst["kind"]
        errors.append(max(np.abs(F - sol.f_W_contacts).max(), np.abs(f_hat - sol.f_W_tool_hat).max()))
    assert len(errors) >= 700 and infeasible >= 20
    assert max(errors) <= ACCURACY_N, max(errors)


def test_block_resting_pushed_horizontally():
    """A 0.4 kg box flat on two corners, pushed in +x at mid-height with 1 N < mu m g."""
    w, h, m, mu = 0.08, 0.12, 0.4, 0.5
    V = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    q = np.array([0.0, h / 2, 0.0])
    f_tool = np.array([1.0, 0.0])
    p_tool = np.array([-w / 2, h / 2])
    qp = ContactQP()
    sol = qp.solve(build_step(q, V, [0.0, 0.0], m, mu, p_tool, f_tool, G_W))
    assert sol.status is CqpStatus.SOLVED and sol.f_W_contacts.shape == (2, 2)
    f_c, f_hat = sol.f_W_contacts, sol.f_W_tool_hat
    # Balance with the balancing tool force, about the origin this time.
    assert np.abs(m * G_W + f_hat + f_c.sum(axis=0)).max() < 1e-6
    corners = np.array([[-w / 2, 0.0], [w / 2, 0.0]])
    torque = torque_y(np.array([0.0, h / 2]), m * G_W) + torque_y(p_tool, f_hat) + torque_y(corners, f_c).sum()
    assert abs(torque) < 1e-6
    # The relaxation moves the tool force only by O(rho): rho |F| / K with F = m g + f_tool.
    assert np.linalg.norm(f_hat - f_tool) < 1e-3 * np.linalg.norm(m * G_W + f_tool)
    assert np.abs(m * G_W + f_tool + f_c.sum(axis=0)).max() < 5e-3
    # Sticking, friction opposes the push, and the push loads the front (+x) corner more.
    assert (np.abs(f_c[:, 0]) < mu * f_c[:, 1]).all() and (f_c[:, 0] < 0).all()
    assert f_c[1, 1] > f_c[0, 1] > 0
    # As rho -> 0 the relaxed optimum tends to Eq. 5.6's min-norm solution (pseudo-inverse of the balance).
    A = np.array([[1.0, 0, 1, 0], [0, 1, 0, 1], [-h / 2, w / 2, -h / 2, -w / 2]])
    b = -np.array([f_tool[0], m * G_W[1], torque_y(p_tool - [0, h / 2], f_tool)])
    assert np.abs(np.linalg.pinv(A) @ b - f_c.ravel()).max() < 1e-2


def test_batched_matches_per_step(instances, solved):
    """(samples, steps) arrays in, per-vertex forces out, equal to solving step by step."""
    steps, sols, _, _ = solved
    rect = [(i, inst) for i, inst in enumerate(instances) if len(inst["vertices_B"]) == 4][:24]
    idx = [i for i, _ in rect]
    stack = {k: np.stack([inst[k] for _, inst in rect]).reshape((4, 6) + np.shape(rect[0][1][k]))
             for k in ("q_WB", "vertices_B", "com_B", "mass", "mu", "p_W_tool", "f_W_tool")}
    out = ContactQP().solve_batch(stack["q_WB"], stack["vertices_B"], stack["com_B"], stack["mass"],
                                  stack["mu"], stack["p_W_tool"], stack["f_W_tool"], G_W)
    assert out.status.shape == (4, 6) and out.f_W_contacts.shape == (4, 6, 4, 2)
    flat_f = out.f_W_contacts.reshape(24, 4, 2)
    for j, i in enumerate(idx):
        assert out.status.reshape(-1)[j] == sols[i].status
        assert set(np.flatnonzero(out.active.reshape(24, 4)[j])) == set(steps[i].vertex_index)
        if sols[i].status is CqpStatus.SOLVED:
            # A cached solver keeps the equilibration of the first step it was built for, and the two
            # ContactQPs were built on different steps: equal to solver accuracy.
            np.testing.assert_allclose(flat_f[j, steps[i].vertex_index], sols[i].f_W_contacts, atol=1e-6, rtol=0)
            others = np.setdiff1d(np.arange(4), steps[i].vertex_index)
            assert (flat_f[j, others] == 0.0).all()
        else:
            assert np.isnan(flat_f[j]).all()


def test_batched_path_on_every_instance_matches_the_oracle(instances, solved):
    """All 1000 instances in one call (3-, 4- and 5-gons padded with vertex_mask): the oracle's status and
    its forces to ACCURACY_N; a batch whose first step builds the solver gives the per-step path's answer
    to the last bit (the same data, in the same order)."""
    steps, _, exact, _ = solved
    Vmax = 5
    V = np.zeros((len(instances), Vmax, 2))
    mask = np.zeros((len(instances), Vmax), dtype=bool)
    for i, inst in enumerate(instances):
        n = len(inst["vertices_B"])
        V[i, :n], V[i, n:], mask[i, :n] = inst["vertices_B"], inst["vertices_B"][0], True
    arr = {k: np.stack([inst[k] for inst in instances]) for k in ("q_WB", "com_B", "mass", "mu", "p_W_tool",
                                                                   "f_W_tool")}
    qp = ContactQP()
    out = qp.solve_batch(arr["q_WB"], V, arr["com_B"], arr["mass"], arr["mu"], arr["p_W_tool"], arr["f_W_tool"],
                         G_W, vertex_mask=mask)
    assert qp.builds == 2
    seen = set()
    for i, (step, ex) in enumerate(zip(steps, exact)):
        assert set(np.flatnonzero(out.active[i])) == set(step.vertex_index)
        if step.n_contacts == 0:
            assert out.status[i] == CqpStatus.NO_CONTACT and np.isnan(out.f_W_contacts[i]).all()
            continue
        assert out.status[i] == ex.status
        seen.add(CqpStatus(out.status[i]))
        if ex.status is CqpStatus.SOLVED:
            err = max(np.abs(out.f_W_contacts[i, step.vertex_index] - ex.f_W_contacts).max(),
                      np.abs(out.f_W_tool_hat[i] - ex.f_W_tool_hat).max())
            assert err <= ACCURACY_N, (i, err)
        else:
            assert np.isnan(out.f_W_contacts[i]).all() and np.isnan(out.f_W_tool_hat[i]).all()
    assert seen == {CqpStatus.SOLVED, CqpStatus.INFEASIBLE}
    # Step by step with solvers built on the same first steps: identical.
    ref = ContactQP()
    first = {}
    for i, s in enumerate(steps):
        first.setdefault(s.n_contacts, i)
    order = sorted(first.values()) + [i for i in range(len(steps)) if i not in first.values()]
    per = {i: ref.solve(steps[i]) for i in order if steps[i].n_contacts}
    for i, sol in per.items():
        assert out.status[i] == sol.status
        if sol.status is CqpStatus.SOLVED:
            assert np.array_equal(out.f_W_contacts[i, steps[i].vertex_index], sol.f_W_contacts)


def test_vertex_mask_drops_padding():
    V = np.array([[-0.04, -0.06], [0.04, -0.06], [0.04, 0.06], [-0.04, 0.06]])
    args = (np.array([0.0, 0.06, 0.0]), V, np.zeros(2), 0.4, 0.5, np.array([-0.04, 0.06]), np.array([1.0, 0.0]))
    out = ContactQP().solve_batch(*args, vertex_mask=np.array([True, False, True, True]))
    assert out.active.tolist() == [True, False, False, False]


@pytest.mark.parametrize("field, value, message", [
    ("mass", 0.0, "mass must be positive"),
    ("mass", -1.0, "mass must be positive"),
    ("mu", -0.1, "mu must be >= 0"),
    ("mu", np.nan, "mu has a non-finite value"),
    ("f_W_tool", np.array([np.nan, 0.0]), "f_W_tool has a non-finite value at index (0,)"),
    ("q_WB", np.array([0.0, np.inf, 0.0]), "q_WB has a non-finite value"),
])
def test_bad_inputs_are_refused(field, value, message):
    inst = make_instances(1, seed=1)[0]
    with pytest.raises(ContactkitError) as info:
        step_of({**inst, field: value})
    assert message in str(info.value) and "\n" not in str(info.value)
    batch = {k: inst[k] for k in ("q_WB", "vertices_B", "com_B", "mass", "mu", "p_W_tool", "f_W_tool")}
    batch[field] = np.stack([np.asarray(inst[field], dtype=float), np.asarray(value, dtype=float)])
    with pytest.raises(ContactkitError, match="cqp:"):
        ContactQP().solve_batch(**batch)


def test_bad_config_is_refused():
    with pytest.raises(ContactkitError, match="rho"):
        CqpConfig(rho=0.0)
    with pytest.raises(ContactkitError, match="positive definite"):
        CqpConfig(weight=((1.0, 2.0), (2.0, 1.0)))
