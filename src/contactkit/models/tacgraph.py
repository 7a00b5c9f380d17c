"""TacGraph (thesis ch. VI, 6.3.2–6.3.4): in-hand pose and extrinsic contact as a factor graph.

Variables: the rest pose ``o_r = X_GO`` (``Pose3``, gripper frame) and, per step in
contact, the contact point ``c_t`` and force ``f_t`` (both in **W**). Factors (Eqs.
6.4–6.10), each one GTSAM ``CustomFactor`` over a whole point set with a vectorised
numpy Jacobian:

- h1: ``SDF_O(o_r⁻¹ P_i)`` of the tactile (and visual) points, P in G;
- h2: ``min(0, SDF_E(g_t δ_t o_r P^obj_i))`` at every step, the hinge zeroes its rows;
- h3: ``[SDF_E(c_t), SDF_O((g_t δ_t o_r)⁻¹ c_t)]`` when in contact;
- h4: ``J(g_t⁻¹ c_t)ᵀ f_t − w_t = [R_WGᵀ f, p × R_WGᵀ f] − w_t`` when in contact.

Each of K particles has its own iSAM2, started by ICP (scipy ``cKDTree``) from a
grasp-direction heuristic; the answer is the particle of lowest H (Eq. 6.11), with
weights ``e^{−H}``. Baselines: :class:`IcpBaseline` and the ablation
``TacGraphConfig(contact_factors=False)``. Frames, units and the contract:
docs/tacgraph.md. numpy, scipy and gtsam only: it runs on the robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
import numpy as np

from contactkit.config import from_mapping
from contactkit.errors import ContactkitError, require
from contactkit.geometry.grid_sdf import GridSDF
from contactkit.geometry.transforms import axis_angle_to_matrix, is_rigid_transform

__all__ = ["TacGraphConfig", "TacGraph", "TacGraphEstimate", "IcpBaseline", "icp", "h1_error", "h2_error",
           "h3_error", "h4_error", "h1_value", "h2_value", "h3_value", "predicted_wrench", "contact_flag"]


RELINEARIZE_THRESHOLD = 1e-6  # iSAM2 relinearises a variable whose step has a component above this


def _gtsam():
    return require("gtsam", "tacgraph")


@dataclass(frozen=True)
class TacGraphConfig:
    """Settings of the estimator (sigmas are the factors' standard deviations)."""

    particles: int = 16
    """K, rest-pose particles (each with its own iSAM2)."""
    sigma_h1: float = 5e-4
    """h1 (geometric consistency), m."""
    sigma_h2: float = 5e-4
    """h2 (non-penetration), m."""
    sigma_h3: float = 5e-4
    """h3 (contact kinematics), m."""
    sigma_h4: tuple = (0.1, 0.1, 0.1, 0.005, 0.005, 0.005)
    """h4 (force balance): force N, torque N·m; also the scale of the contact flag."""
    contact_eps: float = 5.0
    """b_t = ‖w_t / σ₄‖ > contact_eps (Sec. 6.3.1)."""
    contact_factors: bool = True
    """False: the ablation without h3/h4 (contact and force then read as ICP's)."""
    batched: bool = True
    """One factor per point set (True) or one factor per point (the slow formulation, for comparison)."""
    iterations: int = 4
    """iSAM2 updates per step: one with the new factors, the rest relinearise."""
    prior_sigma_rot: float = 1.0
    """Weak prior on o_r at its ICP start, rad (keeps the first linear system determined; not in H)."""
    prior_sigma_trans: float = 0.05
    """The same, m."""
    prior_sigma_contact: float = 0.05
    """Weak prior on c_t at its start, m (not in H)."""
    prior_sigma_force: float = 50.0
    """Weak prior on f_t at its start, N (not in H)."""
    grasp_axis: tuple = (0.0, 1.0, 0.0)
    """The fingers' closing axis in G: particles turn about it."""
    icp_iterations: int = 30
    """Point-to-point ICP iterations per particle."""
    icp_model_points: int = 2000
    """At most this many object points are the ICP model (a subsample of object_points)."""

    @classmethod
    def from_mapping(cls, cfg):
        return from_mapping(cls, cfg, what="tacgraph config", tuples=True)


# ---------------------------------------------------------------------------------------------
# Error functions: (residual, Jacobians) with numpy only; the factors wrap them.
# Pose3 tangent [ω, v], right perturbation o · Exp(ξ): for q = o⁻¹ p, ∂q/∂ξ = [[q]ₓ, −I].
# ---------------------------------------------------------------------------------------------


# The factors call these at every linearisation of every particle, on a few hundred points: the
# cost is numpy's per-call overhead as much as arithmetic, so they work on (3, N) rows (the grid's
# gradient layout), allocate each Jacobian once and skip it where GTSAM only asks for the error.


def _cross_T(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Row-wise a × b of (3, N) arrays into ``out`` (3, N)."""
    np.multiply(a[1], b[2], out=out[0])
    out[0] -= a[2] * b[1]
    np.multiply(a[2], b[0], out=out[1])
    out[1] -= a[0] * b[2]
    np.multiply(a[0], b[1], out=out[2])
    out[2] -= a[1] * b[0]
    return out


def h1_error(R: np.ndarray, t: np.ndarray, P_G: np.ndarray, sdf_O: GridSDF) -> tuple[np.ndarray, np.ndarray]:
    """h1 (Eq. 6.5): SDF_O(o_r⁻¹ P_i). Returns (N,) and the (N, 6) Jacobian in o_r."""
    qT = _h1_rows(R, t, P_G)
    s, g = sdf_O.query_rows(qT)
    J = np.empty((6, qT.shape[1]))
    _cross_T(g, qT, J[:3])
    np.negative(g, out=J[3:])
    return s, J.T


def h1_value(R: np.ndarray, t: np.ndarray, P_G: np.ndarray, sdf_O: GridSDF) -> np.ndarray:
    """h1's residual alone."""
    return sdf_O.value_rows(_h1_rows(R, t, P_G))


def _h1_rows(R: np.ndarray, t: np.ndarray, P_G: np.ndarray) -> np.ndarray:
    """q = o_r⁻¹ P as (3, N) rows."""
    qT = R.T @ P_G.T
    qT -= (R.T @ t)[:, None]
    return qT


def _h2_rows(R: np.ndarray, t: np.ndarray, M: np.ndarray, P_O: np.ndarray, sdf_E: GridSDF,
             jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """SDF_E at the object points (N,), unclipped, and h2's Jacobian as (6, N) rows (hinged)."""
    R_WO = M[:3, :3] @ R
    xT = R_WO @ P_O.T
    xT += (M[:3, :3] @ t + M[:3, 3])[:, None]
    if not jacobian:
        return sdf_E.value_rows(xT), None
    s, g = sdf_E.query_rows(xT)
    J = np.empty((6, xT.shape[1]))
    np.matmul(R_WO.T, g, out=J[3:])  # n = R_WOᵀ ∇_E, the rows' translation block
    _cross_T(P_O.T, J[3:], J[:3])
    J *= s < 0  # the hinge: rows of points outside the environment are zero
    return s, J


def h2_error(R: np.ndarray, t: np.ndarray, M: np.ndarray, P_O: np.ndarray,
             sdf_E: GridSDF) -> tuple[np.ndarray, np.ndarray]:
    """h2 (Eq. 6.7): min(0, SDF_E(M o_r P_i)), M = g_t δ_t. (N,) and (N, 6); rows outside E are zero."""
    s, J = _h2_rows(R, t, M, P_O, sdf_E)
    return np.minimum(s, 0.0), J.T


def h2_value(R: np.ndarray, t: np.ndarray, M: np.ndarray, P_O: np.ndarray, sdf_E: GridSDF) -> np.ndarray:
    """h2's residual alone."""
    return np.minimum(_h2_rows(R, t, M, P_O, sdf_E, jacobian=False)[0], 0.0)


class _Hinge:
    """h2 of one step, evaluating only the points that can be inside the environment, exactly.

    The environment grid gives a cheap lower bound of its SDF (``GridSDF.lower_bound_rows``, the
    least node value of the point's block): where it is positive the point is outside, so its
    residual and Jacobian row are zero, as the full evaluation would give. Only the other points
    (in contact, or near the surface) are evaluated.
    """

    def __init__(self, M: np.ndarray, P_O: np.ndarray, sdf_E: GridSDF):
        self.M, self.P, self.sdf = M, P_O, sdf_E

    def _active(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The indices of the points whose SDF may be negative at (R, t)."""
        M = self.M
        xT = (M[:3, :3] @ R) @ self.P.T
        xT += (M[:3, :3] @ t + M[:3, 3])[:, None]
        return np.flatnonzero(self.sdf.lower_bound_rows(xT) <= 0.0)

    def error(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As :func:`h2_error`."""
        active = self._active(R, t)
        if 2 * len(active) > len(self.P):
            return h2_error(R, t, self.M, self.P, self.sdf)
        r, J = np.zeros(len(self.P)), np.zeros((len(self.P), 6))
        if len(active):
            s, Ja = _h2_rows(R, t, self.M, self.P[active], self.sdf)
            r[active], J[active] = np.minimum(s, 0.0), Ja.T
        return r, J

    def value(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """As :func:`h2_value`."""
        active = self._active(R, t)
        if 2 * len(active) > len(self.P):
            return h2_value(R, t, self.M, self.P, self.sdf)
        r = np.zeros(len(self.P))
        if len(active):
            r[active] = np.minimum(_h2_rows(R, t, self.M, self.P[active], self.sdf, False)[0], 0.0)
        return r


def _h3_points(R: np.ndarray, t: np.ndarray, c_W: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, list]:
    R_WO = M[:3, :3] @ R
    q = (c_W - (M[:3, :3] @ t + M[:3, 3])) @ R_WO
    return R_WO, q.tolist()


def h3_error(R: np.ndarray, t: np.ndarray, c_W: np.ndarray, M: np.ndarray, sdf_O: GridSDF,
             sdf_E: GridSDF) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """h3 (Eq. 6.8): [SDF_E(c), SDF_O((M o_r)⁻¹ c)]. (2,), (2, 6) in o_r, (2, 3) in c."""
    R_WO, (qx, qy, qz) = _h3_points(R, t, c_W, M)
    sE, *gE = sdf_E.point(*c_W.tolist())
    sO, ax, ay, az = sdf_O.point(qx, qy, qz)
    J_pose = np.array([[0.0] * 6, [ay * qz - az * qy, az * qx - ax * qz, ax * qy - ay * qx, -ax, -ay, -az]])
    J_c = np.empty((2, 3))
    J_c[0] = gE
    np.matmul(R_WO, (ax, ay, az), out=J_c[1])
    return np.array([sE, sO]), J_pose, J_c


def h3_value(R: np.ndarray, t: np.ndarray, c_W: np.ndarray, M: np.ndarray, sdf_O: GridSDF,
             sdf_E: GridSDF) -> np.ndarray:
    """h3's residual alone."""
    return np.array([sdf_E.point(*c_W.tolist())[0], sdf_O.point(*_h3_points(R, t, c_W, M)[1])[0]])


def predicted_wrench(g: np.ndarray, c_W: np.ndarray, f_W: np.ndarray) -> np.ndarray:
    """Eq. 6.9: the wrench [f, τ] in G about G's origin of force f_W applied at c_W."""
    Rg = g[:3, :3]
    f_G = Rg.T @ f_W
    p = Rg.T @ (c_W - g[:3, 3])
    return np.concatenate([f_G, _skew(p) @ f_G])


def _skew(v) -> np.ndarray:
    x, y, z = (float(a) for a in v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def h4_error(g: np.ndarray, c_W: np.ndarray, f_W: np.ndarray,
             w_G: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """h4 (Eq. 6.10): ŵ − w. (6,), (6, 3) in c, (6, 3) in f."""
    RgT = g[:3, :3].T
    f_G = RgT @ f_W
    p = RgT @ (c_W - g[:3, 3])
    J_c = np.zeros((6, 3))
    np.matmul(_skew(-f_G), RgT, out=J_c[3:])
    J_f = np.empty((6, 3))
    J_f[:3] = RgT
    np.matmul(_skew(p), RgT, out=J_f[3:])
    fx, fy, fz = f_G.tolist()
    px, py, pz = p.tolist()
    r = np.array([fx, fy, fz, py * fz - pz * fy, pz * fx - px * fz, px * fy - py * fx])
    r -= w_G
    return r, J_c, J_f


class _H4:
    """h4 of one step in plain Python floats (6 rows and two 6x3 Jacobians: numpy's per-call cost
    would dominate); the same numbers as :func:`h4_error`."""

    def __init__(self, g: np.ndarray, w_G: np.ndarray):
        self.RgT = g[:3, :3].T.tolist()
        self.cols = g[:3, :3].tolist()  # the columns of R_WGᵀ are the rows of R_WG
        self.g_t = g[:3, 3].tolist()
        self.w = w_G.tolist()

    def _fp(self, c_W: np.ndarray, f_W: np.ndarray):
        (a0, a1, a2), (b0, b1, b2), (d0, d1, d2) = self.RgT
        fx, fy, fz = f_W.tolist()
        cx, cy, cz = (x - o for x, o in zip(c_W.tolist(), self.g_t))
        f = (a0 * fx + a1 * fy + a2 * fz, b0 * fx + b1 * fy + b2 * fz, d0 * fx + d1 * fy + d2 * fz)
        p = (a0 * cx + a1 * cy + a2 * cz, b0 * cx + b1 * cy + b2 * cz, d0 * cx + d1 * cy + d2 * cz)
        return f, p

    def value(self, c_W: np.ndarray, f_W: np.ndarray) -> np.ndarray:
        (fx, fy, fz), (px, py, pz) = self._fp(c_W, f_W)
        w = self.w
        return np.array([fx - w[0], fy - w[1], fz - w[2], py * fz - pz * fy - w[3], pz * fx - px * fz - w[4],
                         px * fy - py * fx - w[5]])

    def error(self, c_W: np.ndarray, f_W: np.ndarray):
        (fx, fy, fz), (px, py, pz) = self._fp(c_W, f_W)
        Jc, Jf = [[0.0] * 3 for _ in range(3)], [list(r) for r in self.RgT]
        Jf += [[0.0] * 3 for _ in range(3)]
        for j, (ux, uy, uz) in enumerate(self.cols):  # column j of R_WGᵀ
            # -[f]x u = u x f (d torque / d c), [p]x u = p x u (d torque / d f)
            Jc[0][j], Jc[1][j], Jc[2][j] = uy * fz - uz * fy, uz * fx - ux * fz, ux * fy - uy * fx
            Jf[3][j], Jf[4][j], Jf[5][j] = py * uz - pz * uy, pz * ux - px * uz, px * uy - py * ux
        w = self.w
        r = np.array([fx - w[0], fy - w[1], fz - w[2], py * fz - pz * fy - w[3], pz * fx - px * fz - w[4],
                      px * fy - py * fx - w[5]])
        return r, np.array([[0.0] * 3] * 3 + Jc), np.array(Jf)


def contact_flag(wrench: np.ndarray, config: TacGraphConfig) -> bool:
    """b_t = ‖w_t / σ₄‖ > ε (Sec. 6.3.1)."""
    return bool(np.linalg.norm(np.asarray(wrench) / np.asarray(config.sigma_h4)) > config.contact_eps)


# ---------------------------------------------------------------------------------------------
# Input checks
# ---------------------------------------------------------------------------------------------


def _icp_model(object_points: np.ndarray, model_points, cap: int):
    """The ICP model cloud (``model_points``, else the object points; a seeded sample of ``cap`` when
    larger) and its KD-tree."""
    from scipy.spatial import cKDTree

    model = object_points if model_points is None else _points("model_points", model_points, allow_empty=False)
    if len(model) > cap:
        model = model[np.random.default_rng(0).choice(len(model), cap, replace=False)]
    return model, cKDTree(model)


def _points(name: str, value, allow_empty: bool = True) -> np.ndarray:
    a = np.asarray(value, np.float64)
    if a.size == 0 and allow_empty:
        return a.reshape(0, 3)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ContactkitError(f"tacgraph: {name} must be (N, 3), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ContactkitError(f"tacgraph: {name} holds non-finite values ({int((~np.isfinite(a)).any(1).sum())} "
                              "points); refusing a NaN model output")
    return a


def _pose(name: str, value) -> np.ndarray:
    a = np.asarray(value, np.float64)
    if a.shape != (4, 4):
        raise ContactkitError(f"tacgraph: {name} must be a 4x4 pose, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ContactkitError(f"tacgraph: {name} holds non-finite values; refusing a NaN model output")
    if not is_rigid_transform(a, atol=1e-5):
        raise ContactkitError(f"tacgraph: {name} is not a rigid transform")
    return a


# ---------------------------------------------------------------------------------------------
# ICP (point-to-point, scipy cKDTree + Kabsch) and the particles' starts
# ---------------------------------------------------------------------------------------------


def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising Σ‖R src + t − dst‖²."""
    ms, md = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - ms).T @ (dst - md))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, md - R @ ms


def icp(P_G: np.ndarray, tree, model: np.ndarray, X_GO: np.ndarray, iterations: int = 30,
        tol: float = 1e-7) -> tuple[np.ndarray, float]:
    """Point-to-point ICP of observed points P_G (in G) onto the object's model points (in O).

    tree: a ``scipy.spatial.cKDTree`` of ``model``. Returns the refined X_GO and the RMS
    distance of the observed points to their nearest model points, m.
    """
    A = np.linalg.inv(X_GO)  # X_OG
    rms = math.inf
    for _ in range(iterations):
        q = P_G @ A[:3, :3].T + A[:3, 3]
        d, idx = tree.query(q)
        R, t = _kabsch(P_G, model[idx])
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = R, t
        new = float(np.sqrt(np.mean(d ** 2)))
        if abs(rms - new) < tol:
            rms = new
            break
        rms = new
    q = P_G @ A[:3, :3].T + A[:3, 3]
    rms = float(np.sqrt(np.mean(tree.query(q)[0] ** 2)))
    return np.linalg.inv(A), rms


def particle_starts(P_G: np.ndarray, model_centre_O: np.ndarray, K: int, grasp_axis,
                    nominal: np.ndarray | None = None) -> list[np.ndarray]:
    """The grasp-direction heuristic: K rest poses turned by 2πk/K about the closing axis (in G)
    from the nominal orientation, the object's centre on the observed points' centroid."""
    axis = np.asarray(grasp_axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    R0 = np.eye(3) if nominal is None else np.asarray(nominal, np.float64)[:3, :3]
    centroid = P_G.mean(0)
    out = []
    for k in range(K):
        R = axis_angle_to_matrix(axis * (2 * math.pi * k / K)) @ R0
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = R, centroid - R @ model_centre_O
        out.append(X)
    return out


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------


@dataclass
class TacGraphEstimate:
    """The estimate after a step: the best particle's answer and every particle's score.

    rest_pose: X_GO (4, 4). poses: X_WO per step. contacts, forces: (3,) in W per step, or
    None where the step had no contact. H: (K,) Eq. 6.3 per particle; weights: e^{−H}
    normalised over the particles; best: the index of the lowest H.
    """

    rest_pose: np.ndarray
    poses: list
    contacts: list
    forces: list
    in_contact: list
    H: np.ndarray
    weights: np.ndarray
    best: int
    particle_poses: list = field(default_factory=list)


def _weights(H: np.ndarray) -> np.ndarray:
    w = np.exp(-(H - H.min()))
    return w / w.sum()


def _closest_to_env(X_WO: np.ndarray, P_O: np.ndarray, sdf_E: GridSDF) -> np.ndarray:
    """ICP's contact rule (6.5.1): the object point with the lowest environment SDF, in W."""
    x = P_O @ X_WO[:3, :3].T + X_WO[:3, 3]
    return x[int(np.argmin(sdf_E(x)))]


def _closest_to_env_all(poses: list, P_O: np.ndarray, sdf_E: GridSDF) -> np.ndarray:
    """:func:`_closest_to_env` for several poses X_WO at once: (K, 3)."""
    x = np.stack([P_O @ X[:3, :3].T + X[:3, 3] for X in poses])  # (K, N, 3)
    d = sdf_E(x.reshape(-1, 3)).reshape(len(poses), -1)
    return x[np.arange(len(poses)), np.argmin(d, axis=1)]


@dataclass
class _Step:
    g: np.ndarray
    delta: np.ndarray
    wrench: np.ndarray
    contact: bool


# ---------------------------------------------------------------------------------------------
# The estimator
# ---------------------------------------------------------------------------------------------


class _Particle:
    """One rest-pose hypothesis: its iSAM2, its h-factors (for H) and its current values."""

    def __init__(self, gtsam, X_GO: np.ndarray, params):
        self.isam = gtsam.ISAM2(params)
        self.start = X_GO
        self.h_factors: list = []
        self.values = None
        self.moving = False  # the last update's step was above the relinearisation threshold


class TacGraph:
    """The estimator (one object, one environment). See the module doc and docs/tacgraph.md.

    object_sdf: grid SDF of the object mesh, in O. env_sdf: of the environment, in W.
    object_points: (N_P, 3) points on the object surface in O (h2's P^obj; also ICP's model
    unless ``model_points`` is given).
    """

    def __init__(self, object_sdf: GridSDF, env_sdf: GridSDF, object_points, config: TacGraphConfig | None = None,
                 model_points=None):
        self.gtsam = _gtsam()
        self.cfg = config or TacGraphConfig()
        if self.cfg.particles < 1 or self.cfg.iterations < 1:
            raise ContactkitError("tacgraph: particles and iterations must be at least 1")
        self.sdf_O, self.sdf_E = object_sdf, env_sdf
        self.P_obj = _points("object_points", object_points, allow_empty=False)
        self.model, self.tree = _icp_model(self.P_obj, model_points, self.cfg.icp_model_points)
        self.steps: list[_Step] = []
        self.particles: list[_Particle] = []
        self.P: np.ndarray | None = None
        self.icp_rms: np.ndarray | None = None
        self._noise_models: dict = {}
        self._eager = False  # set by cost(): factors on o_r compute their Jacobians with the error

    # -- keys and factors --------------------------------------------------------------------------

    def _keys(self, t: int):
        from gtsam.symbol_shorthand import C, F, X

        return X(0), C(t), F(t)

    def _noise(self, sigma, dim: int | None = None):
        """The noise model (cached: a 500-row isotropic model is not free to build, and every
        particle's h2 at every step uses the same one)."""
        k = (float(sigma), dim) if dim is not None else tuple(float(x) for x in sigma)
        model = self._noise_models.get(k)
        if model is None:
            nm = self.gtsam.noiseModel
            model = nm.Isotropic.Sigma(dim, k[0]) if dim is not None else nm.Diagonal.Sigmas(np.array(k))
            self._noise_models[k] = model
        return model

    def _h1_factors(self, P: np.ndarray) -> list:
        key, sdf = self._keys(0)[0], self.sdf_O

        def make(Pset):
            def read(values):
                m = values.atPose3(key).matrix()
                return (m[:3, :3], m[:3, 3], Pset, sdf), m.tobytes()
            return self._factor(self._noise(self.cfg.sigma_h1, len(Pset)), [key], read, h1_value,
                                lambda *a: h1_error(*a), eager=True)

        return [make(P)] if self.cfg.batched else [make(P[i:i + 1]) for i in range(len(P))]

    def _h2_factors(self, M: np.ndarray) -> list:
        key, sdf = self._keys(0)[0], self.sdf_E

        def make(Pset):
            hinge = _Hinge(M, Pset, sdf)

            def read(values):
                m = values.atPose3(key).matrix()
                return (m[:3, :3], m[:3, 3]), m.tobytes()
            return self._factor(self._noise(self.cfg.sigma_h2, len(Pset)), [key], read, hinge.value, hinge.error,
                                eager=True)

        P = self.P_obj
        return [make(P)] if self.cfg.batched else [make(P[i:i + 1]) for i in range(len(P))]

    def _h3_factor(self, t: int, M: np.ndarray):
        kx, kc, _ = self._keys(t)
        sdf_O, sdf_E = self.sdf_O, self.sdf_E

        def read(values):
            m, c = values.atPose3(kx).matrix(), values.atPoint3(kc)
            return (m[:3, :3], m[:3, 3], c, M, sdf_O, sdf_E), m.tobytes() + c.tobytes()

        return self._factor(self._noise(self.cfg.sigma_h3, 2), [kx, kc], read, h3_value, lambda *a: h3_error(*a),
                            eager=True)

    def _h4_factor(self, t: int, g: np.ndarray, w: np.ndarray):
        _, kc, kf = self._keys(t)

        h4 = _H4(g, w)

        def read(values):
            c, f = values.atPoint3(kc), values.atPoint3(kf)
            return (c, f), c.tobytes() + f.tobytes()

        return self._factor(self._noise(self.cfg.sigma_h4), [kc, kf], read, h4.value, h4.error)

    def _factor(self, noise, keys: list, read, value, full, eager: bool = False):
        """A CustomFactor: ``read(values) -> (args, bytes of the variables)``; the error is
        ``value(*args)``, with Jacobians ``full(*args) -> (r, J_1, …)``.

        The last evaluation is kept, keyed by the variables' bytes: iSAM2 linearises a new factor
        twice at the same point in the update that adds it, and H (Eq. 6.3) is evaluated where
        the next step's first update relinearises the rest pose; ``eager`` factors (those on o_r)
        therefore compute their Jacobians with the error too.
        """
        last = [None, None, None]  # bytes, residual, Jacobians

        def err(this, values, H):
            args, k = read(values)
            if k != last[0]:
                last[:] = k, None, None
            if H is None and not (eager and self._eager):
                if last[1] is None:
                    last[1] = value(*args)
                return last[1]
            if H is None and last[1] is not None:
                return last[1]
            if last[2] is None:
                last[1], *last[2] = full(*args)
            if H is not None:
                for i, J in enumerate(last[2]):
                    H[i] = J
            return last[1]

        return self.gtsam.CustomFactor(noise, self.gtsam.KeyVector(keys), err)

    # -- the API --------------------------------------------------------------------------------------

    def _params(self):
        p = self.gtsam.ISAM2Params()
        p.setRelinearizeThreshold(RELINEARIZE_THRESHOLD)
        p.relinearizeSkip = 1
        return p

    def start(self, tactile_points, visual_points=None, nominal: np.ndarray | None = None) -> TacGraphEstimate:
        """The t = 0 clouds (in G): ICP-initialise the K particles and add h1 (Eq. 6.4)."""
        PT = _points("tactile_points", tactile_points)
        PV = _points("visual_points", [] if visual_points is None else visual_points)
        if len(PT) == 0 and len(PV) == 0:
            raise ContactkitError("tacgraph: neither tactile sensor shows contact and there are no visual points: "
                                  "the rest pose is unobservable")
        if len(PT) + len(PV) < 3:
            raise ContactkitError(f"tacgraph: {len(PT) + len(PV)} observed points; ICP needs at least 3")
        self.P = np.vstack([PT, PV])
        gt = self.gtsam
        starts = particle_starts(self.P, self.model.mean(0), self.cfg.particles, self.cfg.grasp_axis, nominal)
        fits = [icp(self.P, self.tree, self.model, X, self.cfg.icp_iterations) for X in starts]
        self.icp_rms = np.array([r for _, r in fits])
        key = self._keys(0)[0]
        prior_noise = self._noise([self.cfg.prior_sigma_rot] * 3 + [self.cfg.prior_sigma_trans] * 3)
        self.particles, self.steps = [], []
        for X, _ in fits:
            part = _Particle(gt, X, self._params())
            graph = gt.NonlinearFactorGraph()
            pose = gt.Pose3(X)
            graph.add(gt.PriorFactorPose3(key, pose, prior_noise))
            part.h_factors = self._h1_factors(self.P)
            for f in part.h_factors:
                graph.add(f)
            values = gt.Values()
            values.insert(key, pose)
            self._solve(part, graph, values)
            self.particles.append(part)
        return self.estimate()

    def _solve(self, part: _Particle, graph, values) -> None:
        """One update with the new factors, then up to ``iterations − 1`` relinearising ones. It
        stops early once every component of iSAM2's step is within the relinearisation threshold:
        a further update would relinearise nothing and change nothing."""
        part.isam.update(graph, values)
        for i in range(self.cfg.iterations):
            step = float(np.abs(part.isam.getDelta().vector()).max())
            if step <= RELINEARIZE_THRESHOLD or i == self.cfg.iterations - 1:
                break
            part.isam.update()
        part.values = part.isam.calculateEstimate()
        part.moving = step > RELINEARIZE_THRESHOLD  # the next update relinearises at these values

    def update(self, g, delta, wrench, contact: bool | None = None) -> TacGraphEstimate:
        """One step: gripper pose g = X_WG, in-hand displacement δ (G), grasp wrench w (G, [f, τ])."""
        if not self.particles:
            raise ContactkitError("tacgraph: call start() with the t = 0 clouds before update()")
        g, delta = _pose("gripper pose g_t", g), _pose("in-hand displacement delta_t", delta)
        w = np.asarray(wrench, np.float64).reshape(-1)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ContactkitError("tacgraph: wrench w_t must be 6 finite numbers [f, tau]; refusing a NaN model output")
        b = contact_flag(w, self.cfg) if contact is None else bool(contact)
        t = len(self.steps) + 1
        self.steps.append(_Step(g, delta, w, b))
        M = g @ delta
        gt = self.gtsam
        kx, kc, kf = self._keys(t)
        contact_factors = b and self.cfg.contact_factors
        if contact_factors:  # every particle's contact start in one SDF call
            starts = _closest_to_env_all([M @ p.values.atPose3(kx).matrix() for p in self.particles], self.P_obj,
                                         self.sdf_E)
            f0 = g[:3, :3] @ w[:3]
        for k, part in enumerate(self.particles):
            graph = gt.NonlinearFactorGraph()
            values = gt.Values()
            new = self._h2_factors(M)
            if contact_factors:
                c0 = starts[k]
                values.insert(kc, c0)
                values.insert(kf, f0)
                graph.add(gt.PriorFactorPoint3(kc, c0, self._noise(self.cfg.prior_sigma_contact, 3)))
                graph.add(gt.PriorFactorPoint3(kf, f0, self._noise(self.cfg.prior_sigma_force, 3)))
                new += [self._h3_factor(t, M), self._h4_factor(t, g, w)]
            for f in new:
                graph.add(f)
            part.h_factors += new
            self._solve(part, graph, values)
        return self.estimate()

    def cost(self, part: _Particle) -> float:
        """H (Eq. 6.3) of a particle at its current values: Σ ‖h_i‖²_Σ (twice GTSAM's error).

        Where the particle is still moving, the next update relinearises at these values: the
        factors on o_r then compute their Jacobians here too, for that update to reuse.
        """
        self._eager = part.moving
        try:
            return 2.0 * sum(f.error(part.values) for f in part.h_factors)
        finally:
            self._eager = False

    def estimate(self) -> TacGraphEstimate:
        """The best particle by H (Eq. 6.11) and every particle's H and weight."""
        kx = self._keys(0)[0]
        H = np.array([self.cost(p) for p in self.particles])
        best = int(np.argmin(H))
        part = self.particles[best]
        X_GO = part.values.atPose3(kx).matrix()
        poses, contacts, forces = [], [], []
        for t, s in enumerate(self.steps, start=1):
            X_WO = s.g @ s.delta @ X_GO
            poses.append(X_WO)
            c = f = None
            if s.contact:
                if self.cfg.contact_factors:
                    _, kc, kf = self._keys(t)
                    c, f = part.values.atPoint3(kc).copy(), part.values.atPoint3(kf).copy()
                else:
                    c, f = _closest_to_env(X_WO, self.P_obj, self.sdf_E), s.g[:3, :3] @ s.wrench[:3]
            contacts.append(c)
            forces.append(f)
        return TacGraphEstimate(X_GO, poses, contacts, forces, [s.contact for s in self.steps], H, _weights(H), best,
                                [p.values.atPose3(kx).matrix() for p in self.particles])


class IcpBaseline:
    """ICP (6.5.1): the best ICP particle's pose; contact = the object point closest to the
    environment, force = the wrench model's force (in W). Same start/update calls as TacGraph."""

    def __init__(self, object_sdf: GridSDF, env_sdf: GridSDF, object_points, config: TacGraphConfig | None = None,
                 model_points=None):
        self.cfg = config or TacGraphConfig()
        self.sdf_E = env_sdf
        self.P_obj = _points("object_points", object_points, allow_empty=False)
        self.model, self.tree = _icp_model(self.P_obj, model_points, self.cfg.icp_model_points)
        self.steps: list[_Step] = []
        self.X_GO: np.ndarray | None = None
        self.rms: np.ndarray | None = None
        self.particle_poses: list = []

    def start(self, tactile_points, visual_points=None, nominal: np.ndarray | None = None) -> TacGraphEstimate:
        PT = _points("tactile_points", tactile_points)
        PV = _points("visual_points", [] if visual_points is None else visual_points)
        if len(PT) == 0 and len(PV) == 0:
            raise ContactkitError("icp: neither tactile sensor shows contact and there are no visual points: "
                                  "the rest pose is unobservable")
        if len(PT) + len(PV) < 3:
            raise ContactkitError(f"icp: {len(PT) + len(PV)} observed points; ICP needs at least 3")
        P = np.vstack([PT, PV])
        starts = particle_starts(P, self.model.mean(0), self.cfg.particles, self.cfg.grasp_axis, nominal)
        fits = [icp(P, self.tree, self.model, X, self.cfg.icp_iterations) for X in starts]
        self.rms = np.array([r for _, r in fits])
        self.particle_poses = [X for X, _ in fits]
        self.X_GO = self.particle_poses[int(np.argmin(self.rms))]
        self.steps = []
        return self.estimate()

    def update(self, g, delta, wrench, contact: bool | None = None) -> TacGraphEstimate:
        if self.X_GO is None:
            raise ContactkitError("icp: call start() with the t = 0 clouds before update()")
        g, delta = _pose("gripper pose g_t", g), _pose("in-hand displacement delta_t", delta)
        w = np.asarray(wrench, np.float64).reshape(-1)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ContactkitError("icp: wrench w_t must be 6 finite numbers [f, tau]; refusing a NaN model output")
        b = contact_flag(w, self.cfg) if contact is None else bool(contact)
        self.steps.append(_Step(g, delta, w, b))
        return self.estimate()

    def estimate(self) -> TacGraphEstimate:
        poses, contacts, forces = [], [], []
        for s in self.steps:
            X_WO = s.g @ s.delta @ self.X_GO
            poses.append(X_WO)
            contacts.append(_closest_to_env(X_WO, self.P_obj, self.sdf_E) if s.contact else None)
            forces.append(s.g[:3, :3] @ s.wrench[:3] if s.contact else None)
        H = self.rms.copy()
        return TacGraphEstimate(self.X_GO, poses, contacts, forces, [s.contact for s in self.steps], H,
                                _weights(H / max(H.min(), 1e-12)), int(np.argmin(H)), list(self.particle_poses))


def with_config(config: TacGraphConfig, **changes) -> TacGraphConfig:
    """A copy of ``config`` with some fields changed (e.g. ``contact_factors=False``)."""
    return replace(config, **changes)

