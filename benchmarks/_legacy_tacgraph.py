"""TacGraph as it was before the speed-up (issue 31), kept as the benchmark's baseline.

A frozen copy of what the speed-up changed, at the revision before it: the grid SDF's query
(``LegacyGridSDF``), the factors' error functions, their CustomFactors, the iSAM2 loop and the
update (``LegacyTacGraph``), so that ``bench_tacgraph`` times today's estimator beside it in one
run. Not part of the product: nothing in ``contactkit`` imports it. What did not change (the
start, ICP, the estimate, the input checks) comes from the product.
"""

from __future__ import annotations

import numpy as np

from contactkit.errors import ContactkitError
from contactkit.geometry.grid_sdf import GridSDF
from contactkit.models.tacgraph import TacGraph, TacGraphEstimate, _closest_to_env, _Particle, _pose, _Step, \
    contact_flag

__all__ = ["LegacyGridSDF", "LegacyTacGraph", "legacy_grid"]


_CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], np.int64)


class LegacyGridSDF(GridSDF):
    """The grid with its old query (value and gradient in one pass over (N, 3) arrays)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._old_strides = np.array([self.values.shape[1] * self.values.shape[2], self.values.shape[2], 1], np.int64)
        self._old_offsets = _CORNERS @ self._old_strides  # (8,)

    def query(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear SDF (N,) and its exact gradient (N, 3) at points (N, 3) in the grid frame."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        u = (p - self.origin) * (1.0 / self.spacing)
        top = self.shape - 1
        inside = bool(u.min() >= 0) and bool((u <= top).all())
        if not inside:  # clamp to the box; the distance to it is added below
            u = np.clip(u, 0, top)
            out = p - np.clip(p, self.lo, self.hi)
        i = np.minimum(u.astype(np.int64), self.shape - 2)  # u >= 0: the cast floors
        t = u - i
        c = self._flat[(i @ self._old_strides)[:, None] + self._old_offsets]  # (N, 8): corner (a, b, c) at 4a+2b+c
        tx, ty, tz = t[:, 0], t[:, 1:2], t[:, 2:3]
        # Along z, then y, then x, keeping the derivatives.
        c0, c1 = c[:, 0::2], c[:, 1::2]
        dz = c1 - c0                                  # (N, 4) by (a, b)
        cz = c0 + dz * tz
        cy = cz[:, 0::2] + (cz[:, 1::2] - cz[:, 0::2]) * ty   # (N, 2) by a
        dy = cz[:, 1::2] - cz[:, 0::2]
        dzy = dz[:, 0::2] + (dz[:, 1::2] - dz[:, 0::2]) * ty
        gx = cy[:, 1] - cy[:, 0]
        val = cy[:, 0] + gx * tx
        grad = np.empty_like(p)
        grad[:, 0] = gx
        grad[:, 1] = dy[:, 0] + (dy[:, 1] - dy[:, 0]) * tx
        grad[:, 2] = dzy[:, 0] + (dzy[:, 1] - dzy[:, 0]) * tx
        grad *= 1.0 / self.spacing
        if not inside:
            clamped = out != 0
            grad[clamped] = 0.0  # a clamped coordinate does not move the interpolant
            far = clamped.any(axis=1)
            d = np.linalg.norm(out[far], axis=1)
            val[far] += d
            grad[far] += out[far] / d[:, None]
        return val, grad

    def __call__(self, points) -> np.ndarray:
        return self.query(points)[0]

    def value(self, points) -> np.ndarray:
        return self.query(points)[0]


def legacy_grid(g: GridSDF) -> LegacyGridSDF:
    return LegacyGridSDF(g.origin, g.spacing, g.values, source=g.source)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b of (N, 3) arrays (np.cross is several times slower on small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def h1_error(R: np.ndarray, t: np.ndarray, P_G: np.ndarray, sdf_O) -> tuple[np.ndarray, np.ndarray]:
    """h1 (Eq. 6.5): SDF_O(o_r⁻¹ P_i). Returns (N,) and the (N, 6) Jacobian in o_r."""
    q = (P_G - t) @ R
    s, g = sdf_O.query(q)
    return s, np.hstack([_cross(g, q), -g])


def h2_error(R: np.ndarray, t: np.ndarray, M: np.ndarray, P_O: np.ndarray,
             sdf_E) -> tuple[np.ndarray, np.ndarray]:
    """h2 (Eq. 6.7): min(0, SDF_E(M o_r P_i)), M = g_t δ_t. (N,) and (N, 6); rows outside E are zero."""
    R_WO = M[:3, :3] @ R
    x = P_O @ R_WO.T + (M[:3, :3] @ t + M[:3, 3])
    s, g = sdf_E.query(x)
    inside = s < 0
    n = g @ R_WO
    J = np.hstack([_cross(P_O, n), n])
    J[~inside] = 0.0
    return np.where(inside, s, 0.0), J


def h3_error(R: np.ndarray, t: np.ndarray, c_W: np.ndarray, M: np.ndarray, sdf_O,
             sdf_E) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """h3 (Eq. 6.8): [SDF_E(c), SDF_O((M o_r)⁻¹ c)]. (2,), (2, 6) in o_r, (2, 3) in c."""
    R_WO = M[:3, :3] @ R
    t_WO = M[:3, :3] @ t + M[:3, 3]
    q = (c_W - t_WO) @ R_WO
    sE, gE = sdf_E.query(c_W[None])
    sO, gO = sdf_O.query(q[None])
    J_pose = np.zeros((2, 6))
    J_pose[1] = np.concatenate([_skew(gO[0]) @ q, -gO[0]])
    J_c = np.stack([gE[0], R_WO @ gO[0]])
    return np.array([sE[0], sO[0]]), J_pose, J_c


def predicted_wrench(g: np.ndarray, c_W: np.ndarray, f_W: np.ndarray) -> np.ndarray:
    """Eq. 6.9: the wrench [f, τ] in G about G's origin of force f_W applied at c_W."""
    Rg = g[:3, :3]
    f_G = Rg.T @ f_W
    p = Rg.T @ (c_W - g[:3, 3])
    return np.concatenate([f_G, _skew(p) @ f_G])


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def h4_error(g: np.ndarray, c_W: np.ndarray, f_W: np.ndarray,
             w_G: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """h4 (Eq. 6.10): ŵ − w. (6,), (6, 3) in c, (6, 3) in f."""
    Rg = g[:3, :3]
    f_G = Rg.T @ f_W
    p = Rg.T @ (c_W - g[:3, 3])
    J_c = np.zeros((6, 3))
    J_c[3:] = -_skew(f_G) @ Rg.T
    J_f = np.vstack([Rg.T, _skew(p) @ Rg.T])
    return np.concatenate([f_G, _skew(p) @ f_G]) - w_G, J_c, J_f


class LegacyTacGraph(TacGraph):
    """The estimator with its old factors, iSAM2 loop and update; give it ``LegacyGridSDF`` grids."""

    def _noise(self, sigma, dim: int | None = None):
        nm = self.gtsam.noiseModel
        if dim is not None:
            return nm.Isotropic.Sigma(dim, float(sigma))
        return nm.Diagonal.Sigmas(np.asarray(sigma, np.float64))

    def _h1_factors(self, P: np.ndarray) -> list:
        gt, key, sdf = self.gtsam, self._keys(0)[0], self.sdf_O

        def make(Pset):
            def err(this, values, H):
                pose = values.atPose3(key)
                r, J = h1_error(pose.rotation().matrix(), pose.translation(), Pset, sdf)
                if H is not None:
                    H[0] = J
                return r
            return gt.CustomFactor(self._noise(self.cfg.sigma_h1, len(Pset)), gt.KeyVector([key]), err)

        return [make(P)] if self.cfg.batched else [make(P[i:i + 1]) for i in range(len(P))]

    def _h2_factors(self, M: np.ndarray) -> list:
        gt, key, sdf = self.gtsam, self._keys(0)[0], self.sdf_E

        def make(Pset):
            def err(this, values, H):
                pose = values.atPose3(key)
                r, J = h2_error(pose.rotation().matrix(), pose.translation(), M, Pset, sdf)
                if H is not None:
                    H[0] = J
                return r
            return gt.CustomFactor(self._noise(self.cfg.sigma_h2, len(Pset)), gt.KeyVector([key]), err)

        P = self.P_obj
        return [make(P)] if self.cfg.batched else [make(P[i:i + 1]) for i in range(len(P))]

    def _h3_factor(self, t: int, M: np.ndarray):
        gt = self.gtsam
        kx, kc, _ = self._keys(t)
        sdf_O, sdf_E = self.sdf_O, self.sdf_E

        def err(this, values, H):
            pose = values.atPose3(kx)
            r, Jp, Jc = h3_error(pose.rotation().matrix(), pose.translation(), values.atPoint3(kc), M, sdf_O, sdf_E)
            if H is not None:
                H[0], H[1] = Jp, Jc
            return r

        return gt.CustomFactor(self._noise(self.cfg.sigma_h3, 2), gt.KeyVector([kx, kc]), err)

    def _h4_factor(self, t: int, g: np.ndarray, w: np.ndarray):
        gt = self.gtsam
        _, kc, kf = self._keys(t)

        def err(this, values, H):
            r, Jc, Jf = h4_error(g, values.atPoint3(kc), values.atPoint3(kf), w)
            if H is not None:
                H[0], H[1] = Jc, Jf
            return r

        return gt.CustomFactor(self._noise(self.cfg.sigma_h4), gt.KeyVector([kc, kf]), err)

    def _solve(self, part: _Particle, graph, values) -> None:
        part.isam.update(graph, values)
        for _ in range(self.cfg.iterations - 1):
            part.isam.update()
        part.values = part.isam.calculateEstimate()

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
        for part in self.particles:
            graph = gt.NonlinearFactorGraph()
            values = gt.Values()
            new = self._h2_factors(M)
            if b and self.cfg.contact_factors:
                X_WO = M @ part.values.atPose3(kx).matrix()
                c0 = _closest_to_env(X_WO, self.P_obj, self.sdf_E)
                f0 = g[:3, :3] @ w[:3]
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
        """H (Eq. 6.3) of a particle at its current values: Σ ‖h_i‖²_Σ (twice GTSAM's error)."""
        return 2.0 * sum(f.error(part.values) for f in part.h_factors)
