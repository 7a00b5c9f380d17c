"""Quasi-static physics of the compliant-spatula scene (thesis chapter III, 3.4.1).

A flat rectangular blade is cantilevered from a mount M that is rigidly fixed
to the end effector E; the end effector follows a commanded pose through an
impedance controller; the table is the plane z = 0 of W. One call of
:func:`solve_equilibrium` finds the consistent quasi-static state for one
commanded pose:

1. impedance controller: the realised pose is ``X_WE = X_WE_cmd · T(ξ)`` with
   the offset ``ξ = K⁻¹ · w_E`` (``w_E`` the contact wrench at E, ``K`` the
   diagonal Cartesian stiffness), so contact pushes the flange away from its
   command (the action offset Δa of 3.3.1);
2. blade: Euler–Bernoulli bending under the tip load plus uniform torsion, so
   a point ``(x, y, z)`` of the undeformed blade (frame M: x along the blade,
   y across it, z its normal) moves to ``(x, y, z + w(x) + φ(x)·y)`` with
   ``w(x) = δ x²(3L − x)/(2L³)``, ``δ = P/k_b``, ``k_b = 3EI/L³``,
   ``φ(x) = φ_tip x/L``, ``φ_tip = T/k_t``, ``k_t = GJ/L``;
3. table: a penalty line load ``q(y) = k_line · max(0, −z(y))`` (N/m) on the
   tip edge, plus sliding Coulomb friction ``μ·q`` against the tip's motion.

Only the tip edge (the lower corner line ``x = L, z = −t/2`` of the blade)
touches the table: the scene keeps the blade leaning (its normal z_M points
up, ``z_M · z_W > 0``) and the deflections small enough that the tip stays the
lowest part (``cot θ > 3δ/(2L)``, θ the blade angle from vertical). Because
the deformed tip edge is a straight line, its height is affine in y,
``z(y) = a + b·y``, the contact set is one segment, and the load reduces to two
numbers: ``Q0 = ∫q dy`` (N) and ``Q1 = ∫q·y dy`` (N·m). The solver iterates
on (Q0, Q1): the geometry is nearly affine in them, so each outer iteration
solves the exact piecewise-quadratic penalty problem of an affine model (a
convex 2-D minimisation, Newton with backtracking) and re-linearises; it
converges in three to six iterations and cannot diverge for stiff tables.

Frames: W world (table z = 0, z up), E flange, F F/T sensor, M blade root
(x_M along the blade towards the tip, z_M the blade normal). Wrenches are
``[f, τ]`` the environment exerts on the tool, expressed in the named frame
about its origin. SI units throughout.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from contactkit.errors import ContactkitError
from contactkit.geometry.transforms import make_pose, transform_wrench

__all__ = [
    "ToolSpec",
    "SceneParams",
    "ContactState",
    "TOOLS",
    "TRAINING_TOOLS",
    "HOLDOUT_TOOLS",
    "action_transform",
    "solve_equilibrium",
    "blade_points_M",
    "line_load",
]


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rodrigues(v: np.ndarray) -> np.ndarray:
    """3x3 rotation of the axis-angle vector v (rad); scalar code for the hot loop."""
    th = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    Kx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + Kx + 0.5 * (Kx @ Kx)
    return np.eye(3) + (math.sin(th) / th) * Kx + ((1.0 - math.cos(th)) / th**2) * (Kx @ Kx)


def action_transform(a: np.ndarray) -> np.ndarray:
    """T(a) of thesis 3.3.1: 4x4 ``[Rodrigues(a[3:]) | a[:3]]``.

    a: (6,) [translation m, axis-angle rad], expressed in the frame it is
    right-multiplied onto (``X_WE' = X_WE · T(a)``).
    """
    a = np.asarray(a, dtype=np.float64)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ContactkitError(f"action must be a finite (6,) vector, got shape {a.shape}")
    X = np.eye(4)
    X[:3, :3] = _rodrigues(a[3:])
    X[:3, 3] = a[:3]
    return X


# M's axes expressed in E for a zero mount pitch: the blade runs along the tool
# axis z_E, its normal z_M along x_E, so pitching about y_E leans the blade
# forward with its normal pointing up when z_E points down.
_R_E_M0 = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class ToolSpec:
    """One compliant spatula: blade geometry, material and mount on the flange.

    The blade is a rectangular plate cantilevered at its root M; ``X_EM``
    places M in the end-effector frame.
    """

    name: str
    length: float  # L: blade length from the clamped root to the tip, m
    width: float  # w: blade width across (y_M), m
    thickness: float  # t: plate thickness (z_M), m
    youngs_modulus: float  # E: Pa
    poissons_ratio: float  # ν: for the shear modulus G = E / (2(1 + ν))
    handle_length: float  # root distance from the flange along z_E, m
    mount_pitch: float  # blade lean about y_E away from the tool axis, rad
    mount_yaw: float = 0.0  # rotation of the mount about z_E, rad
    mount_offset: tuple[float, float] = (0.0, 0.0)  # root offset in x_E, y_E, m
    material: str = ""  # free text for the tool card

    def __post_init__(self) -> None:
        for name in ("length", "width", "thickness", "youngs_modulus", "handle_length"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ContactkitError(f"ToolSpec {self.name!r}: {name} must be > 0, got {value}")
        if not 0.0 <= self.poissons_ratio < 0.5:
            raise ContactkitError(f"ToolSpec {self.name!r}: poissons_ratio must be in [0, 0.5)")
        if not 0.05 < self.mount_pitch < 1.2:
            raise ContactkitError(
                f"ToolSpec {self.name!r}: mount_pitch {self.mount_pitch} rad outside (0.05, 1.2): "
                "the blade must lean so that its tip edge is its lowest part"
            )

    @property
    def second_moment(self) -> float:
        """I = w t³ / 12, m⁴ (bending about y_M)."""
        return self.width * self.thickness**3 / 12.0

    @property
    def bending_stiffness(self) -> float:
        """k_b = 3EI/L³, N/m: tip deflection per newton of tip load normal to the blade."""
        return 3.0 * self.youngs_modulus * self.second_moment / self.length**3

    @property
    def torsional_stiffness(self) -> float:
        """k_t = GJ/L with the thin-plate J = w t³/3, N·m/rad: tip twist per N·m about x_M."""
        shear = self.youngs_modulus / (2.0 * (1.0 + self.poissons_ratio))
        return shear * self.width * self.thickness**3 / 3.0 / self.length

    @property
    def X_EM(self) -> np.ndarray:
        """(4, 4) pose of the blade root M in E."""
        R = _rot_z(self.mount_yaw) @ _rot_y(self.mount_pitch) @ _R_E_M0
        p = np.array([self.mount_offset[0], self.mount_offset[1], self.handle_length])
        return make_pose(R, p)

    def to_dict(self) -> dict:
        """Plain dict (JSON/YAML-safe) with the derived stiffnesses and X_EM."""
        d = asdict(self)
        d["mount_offset"] = list(self.mount_offset)
        d["bending_stiffness"] = self.bending_stiffness
        d["torsional_stiffness"] = self.torsional_stiffness
        d["X_EM"] = self.X_EM.tolist()
        return d


_DEG = math.pi / 180.0

# Seven training spatulas and one unseen one. The first three follow thesis
# Fig. 3.5 (thin steel, nylon, a very soft steel blade); e-h widen the span of
# geometry and mount (lengths 70-120 mm, widths 50-90 mm, pitch 20-45 deg,
# yaw -12..+10 deg, root offsets up to 8 mm) so that the hold-out blade, short
# and wide, in polymer, on an offset, yawed mount, lies inside the training
# tools' range on every parameter without being close to any one of them.
TOOLS: dict[str, ToolSpec] = {
    t.name: t
    for t in (
        ToolSpec("spatula_a", 0.100, 0.060, 0.00060, 200e9, 0.30, 0.200, 35 * _DEG,
                 material="stainless steel"),
        ToolSpec("spatula_b", 0.090, 0.070, 0.00180, 2.8e9, 0.39, 0.190, 30 * _DEG,
                 mount_yaw=5 * _DEG, material="nylon"),
        ToolSpec("spatula_c", 0.110, 0.055, 0.00055, 200e9, 0.30, 0.210, 40 * _DEG,
                 material="thin stainless steel"),
        ToolSpec("spatula_d", 0.080, 0.080, 0.00160, 2.5e9, 0.40, 0.180, 25 * _DEG,
                 mount_yaw=-8 * _DEG, mount_offset=(0.0, 0.005), material="polymer"),
        ToolSpec("spatula_e", 0.085, 0.090, 0.00165, 2.8e9, 0.39, 0.170, 20 * _DEG,
                 mount_yaw=-12 * _DEG, mount_offset=(0.004, 0.008), material="nylon, wide"),
        ToolSpec("spatula_f", 0.070, 0.075, 0.00160, 2.4e9, 0.37, 0.195, 28 * _DEG,
                 mount_yaw=-4 * _DEG, mount_offset=(-0.004, 0.002), material="polycarbonate, short"),
        ToolSpec("spatula_g", 0.120, 0.050, 0.00060, 200e9, 0.30, 0.185, 45 * _DEG,
                 mount_yaw=10 * _DEG, mount_offset=(0.0, -0.006), material="long thin stainless steel"),
        ToolSpec("spatula_h", 0.095, 0.065, 0.00185, 3.0e9, 0.35, 0.200, 32 * _DEG,
                 mount_yaw=-6 * _DEG, mount_offset=(0.003, 0.0), material="acetal"),
    )
}
HOLDOUT_TOOLS: list[str] = ["spatula_d"]
TRAINING_TOOLS: list[str] = [n for n in TOOLS if n not in HOLDOUT_TOOLS]
#: The thesis's own three training tools (Fig. 3.5): its setting trains on these and tests on another.
THESIS_TOOLS: list[str] = ["spatula_a", "spatula_b", "spatula_c"]

#: Tools outside every training tool's range in some parameter (an unseen tool that tests extrapolation).
#: They are not in TOOLS, so the default generation cycle (and every data set made with it) is unchanged;
#: SpatulaScene and ``generate_spatula_episodes(tools=...)`` take them by name.
OUTSIDE_TOOLS: dict[str, ToolSpec] = {
    t.name: t
    for t in (
        # a long steel blade: 135 mm against the training tools' 70-120 mm; every other parameter, the
        # stiffnesses included (k_b 335 N/m, k_t 3.13 N·m/rad), inside their range
        ToolSpec("spatula_i", 0.135, 0.060, 0.00065, 200e9, 0.30, 0.200, 35 * _DEG,
                 material="long stainless steel"),
    )
}
#: Every tool a scene can be built with, by name.
ALL_TOOLS: dict[str, ToolSpec] = {**TOOLS, **OUTSIDE_TOOLS}

#: The ToolSpec parameters :func:`outside_range` compares (mount offsets per axis).
RANGE_PARAMETERS = ("length", "width", "thickness", "youngs_modulus", "bending_stiffness", "torsional_stiffness",
                    "handle_length", "mount_pitch", "mount_yaw", "mount_offset_x", "mount_offset_y")


def _parameter(tool: ToolSpec, name: str) -> float:
    if name.startswith("mount_offset_"):
        return float(tool.mount_offset["xy".index(name[-1])])
    return float(getattr(tool, name))


def outside_range(tool: str | ToolSpec, training: list[str]) -> dict[str, tuple[float, float, float]]:
    """The parameters of ``tool`` outside the range [min, max] the ``training`` tools span:
    name -> (value, min, max). Empty: the tool lies inside their range on every parameter (a result on it is
    interpolation between the training tools); otherwise it is extrapolation in those parameters."""
    spec = ALL_TOOLS[tool] if isinstance(tool, str) else tool
    out = {}
    for name in RANGE_PARAMETERS:
        vals = [_parameter(ALL_TOOLS[t], name) for t in training]
        v, lo, hi = _parameter(spec, name), min(vals), max(vals)
        tol = 1e-12 * max(1.0, abs(lo), abs(hi))
        if v < lo - tol or v > hi + tol:
            out[name] = (v, lo, hi)
    return out


def _default_X_EF() -> np.ndarray:
    # ATI Gamma plus adapter: 35 mm along the tool axis, connector turned 90°
    # about z so that F differs from E in rotation as well.
    return make_pose(_rot_z(-math.pi / 2), np.array([0.0, 0.0, 0.035]))


@dataclass(frozen=True)
class SceneParams:
    """Controller, table and solver constants shared by every tool."""

    # Diagonal Cartesian impedance K in E: translational N/m, rotational N·m/rad
    # (the range Franka impedance controllers run at).
    impedance_stiffness: tuple[float, ...] = (800.0, 800.0, 800.0, 40.0, 40.0, 40.0)
    table_stiffness: float = 1.0e7  # k_line: penalty line stiffness, N/m per m of edge
    friction: float = 0.25  # μ: sliding Coulomb coefficient blade/table
    X_EF: np.ndarray = field(default_factory=_default_X_EF)  # F/T sensor in E
    tolerance: float = 1e-6  # convergence of the load, N (and 1e-2 of it in N·m for Q1)
    max_iterations: int = 25  # outer re-linearisations

    def __post_init__(self) -> None:
        k = np.asarray(self.impedance_stiffness, dtype=np.float64)
        if k.shape != (6,) or np.any(k <= 0):
            raise ContactkitError("SceneParams.impedance_stiffness must be six positive numbers")
        if self.table_stiffness <= 0 or self.friction < 0:
            raise ContactkitError("SceneParams: table_stiffness must be > 0 and friction >= 0")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["impedance_stiffness"] = list(self.impedance_stiffness)
        d["X_EF"] = np.asarray(self.X_EF).tolist()
        return d


@dataclass(frozen=True)
class ContactState:
    """Quasi-static equilibrium for one commanded pose.

    X_WE_cmd, X_WE: (4, 4) commanded and realised flange poses.
    offset: (6,) ξ = K⁻¹ w_E, [m, rad], in E of the command: X_WE = X_WE_cmd · T(ξ).
    wrench_E, wrench_F: (6,) contact wrench on the tool in E / F, N and N·m.
    force_W: (3,) total contact force on the tool in W, N.
    load: (2,) (Q0 N, Q1 N·m) of the penalty line load along the tip edge.
    deflection: δ, m, tip deflection along z_M; twist: φ_tip, rad, about x_M.
    interval: (y_lo, y_hi) m on the tip edge in contact, or None.
    X_WM: (4, 4) blade root pose in W (realised).
    friction_dir_W: (3,) unit horizontal direction of the friction force (or 0).
    """

    X_WE_cmd: np.ndarray
    X_WE: np.ndarray
    offset: np.ndarray
    wrench_E: np.ndarray
    wrench_F: np.ndarray
    force_W: np.ndarray
    load: np.ndarray
    deflection: float
    twist: float
    interval: tuple[float, float] | None
    X_WM: np.ndarray
    friction_dir_W: np.ndarray

    @property
    def contact(self) -> bool:
        return self.interval is not None

    def line_M(self, tool: ToolSpec) -> np.ndarray | None:
        """(2, 3) contact segment endpoints in M, m, or None out of contact."""
        if self.interval is None:
            return None
        y = np.asarray(self.interval)
        z = -0.5 * tool.thickness + self.deflection + self.twist * y
        return np.stack([np.full(2, tool.length), y, z], axis=1)


def line_load(a: float, b: float, half_width: float, k: float):
    """Penalty load of an edge at height z(y) = a + b·y, y in [-half_width, half_width].

    Returns (Q0 N, Q1 N·m, Φ J, H (2, 2), interval or None), where
    ``q(y) = k·max(0, -z(y))``, ``Q0 = ∫q``, ``Q1 = ∫q·y``, ``Φ = ∫k·z²/2``
    over the penetrating part (the penalty energy; ∇Φ = -(Q0, Q1)) and H its
    Hessian in (a, b).
    """
    if abs(b) < 1e-14:
        if a >= 0.0:
            return 0.0, 0.0, 0.0, np.zeros((2, 2)), None
        lo, hi = -half_width, half_width
    else:
        y_root = -a / b
        if b > 0.0:  # z < 0 left of the root
            lo, hi = -half_width, min(half_width, y_root)
        else:
            lo, hi = max(-half_width, y_root), half_width
        if hi <= lo:
            return 0.0, 0.0, 0.0, np.zeros((2, 2)), None
    m0 = hi - lo
    m1 = 0.5 * (hi * hi - lo * lo)
    m2 = (hi**3 - lo**3) / 3.0
    q0 = -k * (a * m0 + b * m1)
    q1 = -k * (a * m1 + b * m2)
    phi = 0.5 * k * (a * a * m0 + 2.0 * a * b * m1 + b * b * m2)
    H = k * np.array([[m0, m1], [m1, m2]])
    return q0, q1, phi, H, (lo, hi)


def _rotate_back(w: tuple, v: tuple) -> tuple:
    """Rodrigues(w)ᵀ · v for 3-tuples (rotation by -w), in scalar Python for the hot loop."""
    th = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if th < 1e-12:
        return v
    kx, ky, kz = w[0] / th, w[1] / th, w[2] / th
    c, s = math.cos(th), -math.sin(th)
    dot = (kx * v[0] + ky * v[1] + kz * v[2]) * (1.0 - c)
    return (
        v[0] * c + (ky * v[2] - kz * v[1]) * s + kx * dot,
        v[1] * c + (kz * v[0] - kx * v[2]) * s + ky * dot,
        v[2] * c + (kx * v[1] - ky * v[0]) * s + kz * dot,
    )


class _Kinematics:
    """Geometry of the loaded tool for a given load (Q0, Q1): the inner fixed point.

    The offset ξ = K⁻¹ w_E depends on the geometry only through the lever
    arms and the direction of the load in E, so plain iteration contracts
    fast (factor ≈ |r|·|f|/K_rot ≈ 0.1); it runs on Python floats because
    numpy's per-call overhead dominates for 3-vectors.
    """

    def __init__(self, tool: ToolSpec, params: SceneParams, X_WE_cmd: np.ndarray, d_W: np.ndarray):
        self.tool = tool
        self.k_inv = tuple(1.0 / np.asarray(params.impedance_stiffness, dtype=np.float64))
        self.R_cmd = X_WE_cmd[:3, :3]
        self.p_cmd = X_WE_cmd[:3, 3]
        X_EM = tool.X_EM
        self.d_cmd = tuple(self.R_cmd.T @ d_W)  # load direction in the commanded E
        self.y_M = tuple(X_EM[:3, 1])  # blade axes in E
        self.z_M = tuple(X_EM[:3, 2])
        self.c_tip = tuple(X_EM[:3, :3] @ np.array([tool.length, 0.0, -0.5 * tool.thickness]) + X_EM[:3, 3])
        self.kb = tool.bending_stiffness
        self.kt = tool.torsional_stiffness
        self.xi = np.zeros(6)

    def evaluate(self, q0: float, q1: float) -> np.ndarray:
        """Realised geometry under load; returns the edge line (a, b), keeps the state on self."""
        q0, q1 = float(q0), float(q1)
        kv = self.k_inv
        zx, zy, zz = self.z_M
        yx, yy, yz = self.y_M
        cx, cy, cz = self.c_tip
        xi = tuple(float(v) for v in self.xi)
        for _ in range(60):
            dx, dy, dz = _rotate_back(xi[3:], self.d_cmd)  # load direction in realised E
            n = zx * dx + zy * dy + zz * dz  # its share along the blade normal
            delta = n * q0 / self.kb
            phi = n * q1 / self.kt
            # moment arm of the line load: Q0·c(0) + Q1·e, c(0) the loaded tip centre
            rx = q0 * (cx + delta * zx) + q1 * (yx + phi * zx)
            ry = q0 * (cy + delta * zy) + q1 * (yy + phi * zy)
            rz = q0 * (cz + delta * zz) + q1 * (yz + phi * zz)
            new = (
                kv[0] * q0 * dx, kv[1] * q0 * dy, kv[2] * q0 * dz,
                kv[3] * (ry * dz - rz * dy), kv[4] * (rz * dx - rx * dz), kv[5] * (rx * dy - ry * dx),
            )
            change = max(abs(u - v) for u, v in zip(new, xi))
            xi = new
            if change < 1e-12:
                break
        # One last pass so that the stored geometry belongs to the final ξ.
        dx, dy, dz = _rotate_back(xi[3:], self.d_cmd)
        n = zx * dx + zy * dy + zz * dz
        self.delta = n * q0 / self.kb
        self.phi = n * q1 / self.kt
        self.xi = np.array(xi)
        R_WE = self.R_cmd @ _rodrigues(self.xi[3:])
        p_WE = self.p_cmd + self.R_cmd @ self.xi[:3]
        z_M = np.array(self.z_M)
        c0_E = np.array(self.c_tip) + self.delta * z_M
        e_E = np.array(self.y_M) + self.phi * z_M
        d_E = np.array([dx, dy, dz])
        self.R_WE, self.p_WE = R_WE, p_WE
        self.wrench_E = np.concatenate([q0 * d_E, np.cross(q0 * c0_E + q1 * e_E, d_E)])
        return np.array([R_WE[2] @ c0_E + p_WE[2], R_WE[2] @ e_E])


def _solve_affine(u_k: np.ndarray, Q_k: np.ndarray, C: np.ndarray, half_width: float, k: float):
    """Exact penalty load for the affine edge model u(Q) = u_k + C (Q - Q_k).

    Minimises the convex ½(u-u0)ᵀC⁻¹(u-u0) + Φ(u) over the edge line u = (a, b)
    (its stationarity is Q = load(u)) with Newton and backtracking.
    """
    Cs = 0.5 * (C + C.T)  # friction makes C slightly asymmetric; the outer loop corrects it
    w, V = np.linalg.eigh(Cs)
    w = np.maximum(w, 1e-9 * max(w.max(), 1e-12))
    A = (V / w) @ V.T
    u0 = u_k - Cs @ Q_k
    u = u_k.copy()

    def objective(uu):
        q0, q1, phi, H, _ = line_load(uu[0], uu[1], half_width, k)
        r = uu - u0
        return 0.5 * r @ A @ r + phi, A @ r - np.array([q0, q1]), A + H

    f, g, H = objective(u)
    for _ in range(60):
        if abs(g[0]) < 1e-10 * (1.0 + abs(Q_k[0])) and abs(g[1]) < 1e-12:
            break
        step = -np.linalg.solve(H, g)
        slope = g @ step
        # f is piecewise quadratic: once the contact interval settles, the
        # full Newton step is exact. Backtracking (with a round-off allowance
        # on f) only matters while the interval's ends move.
        slack = 1e-13 * (abs(f) + 1e-12)
        alpha = 1.0
        for _ in range(30):
            f_new, g_new, H_new = objective(u + alpha * step)
            if f_new <= f + 1e-4 * alpha * slope + slack:
                break
            alpha *= 0.5
        else:
            break  # no descent left at machine precision
        u = u + alpha * step
        f, g, H = f_new, g_new, H_new
    q0, q1, _, _, _ = line_load(u[0], u[1], half_width, k)
    return np.array([q0, q1])


def solve_equilibrium(
    tool: ToolSpec,
    params: SceneParams,
    X_WE_cmd: np.ndarray,
    friction_dir_W: np.ndarray | None = None,
    guess: ContactState | None = None,
) -> ContactState:
    """Quasi-static state of the tool for one commanded flange pose.

    X_WE_cmd: (4, 4) commanded pose of E in W. friction_dir_W: (3,) unit
    horizontal direction of the friction force on the tool (opposite the
    tip's sliding), or None / zeros for no friction. guess: a previous state
    to warm-start from. Raises ContactkitError if the solve does not converge.
    """
    X_WE_cmd = np.asarray(X_WE_cmd, dtype=np.float64)
    t_dir = np.zeros(3) if friction_dir_W is None else np.asarray(friction_dir_W, np.float64)
    d_W = np.array([0.0, 0.0, 1.0]) + params.friction * t_dir
    half_w = 0.5 * tool.width
    k = params.table_stiffness
    kin = _Kinematics(tool, params, X_WE_cmd, d_W)

    Q = np.zeros(2)
    u = kin.evaluate(0.0, 0.0)
    rigid_contact = u[0] - abs(u[1]) * half_w < 0.0
    if rigid_contact:
        if guess is not None and guess.contact:
            Q = np.asarray(guess.load, dtype=np.float64).copy()
            kin.xi = np.asarray(guess.offset, dtype=np.float64).copy()
            u = kin.evaluate(*Q)
        # Finite-difference steps: the geometry is nearly affine in the load,
        # so steps of typical size are as good as tiny ones and avoid round-off.
        h = np.array([1.0, 0.01])
        scale = 1.0 / h  # makes Q0 (N) and Q1 (N·m) comparable
        last = np.inf
        for it in range(params.max_iterations):
            q0, q1, *_ = line_load(u[0], u[1], half_w, k)
            residual = Q - np.array([q0, q1])
            if abs(residual[0]) < params.tolerance * (1.0 + Q[0]) and abs(residual[1]) < 0.01 * params.tolerance:
                break
            size = np.linalg.norm(residual * scale)
            if it == 0 or size > 0.5 * last:
                # Measure the edge compliance C = du/dQ by finite differences;
                # in between, Broyden's secant update keeps it current for free.
                xi_keep = kin.xi.copy()
                cols = []
                for j in range(2):
                    kin.xi = xi_keep.copy()
                    cols.append((kin.evaluate(*(Q + h[j] * np.eye(2)[j])) - u) / h[j])
                C = np.stack(cols, axis=1)
                kin.xi = xi_keep
            last = size
            Q_new = _solve_affine(u, Q, C, half_w, k)
            u_new = kin.evaluate(*Q_new)
            dQ, du = Q_new - Q, u_new - u
            if np.linalg.norm(dQ * scale) > 1e-4:  # smaller secants are round-off
                C = C + np.outer(du - C @ dQ, dQ) / (dQ @ dQ)
            Q, u = Q_new, u_new
        else:
            raise ContactkitError(
                f"spatula equilibrium did not converge for tool {tool.name} "
                f"(residual {residual}); lower the commanded penetration"
            )
    # Report the load the geometry was solved with, so that the blade balance
    # (k_b·δ = n·Q0) and the offset (ξ = K⁻¹w_E) hold exactly; the penalty law
    # Q = load(edge) holds to the solver tolerance.
    interval = line_load(u[0], u[1], half_w, k)[4]
    if Q[0] <= 1e-9:
        interval = None
    X_WE = make_pose(kin.R_WE, kin.p_WE)
    X_WM = X_WE @ tool.X_EM
    wrench_E = kin.wrench_E if interval is not None else np.zeros(6)
    X_FE = np.linalg.inv(params.X_EF)
    return ContactState(
        X_WE_cmd=X_WE_cmd.copy(),
        X_WE=X_WE,
        offset=kin.xi.copy() if interval is not None else np.zeros(6),
        wrench_E=wrench_E,
        wrench_F=transform_wrench(X_FE, wrench_E),
        force_W=Q[0] * d_W if interval is not None else np.zeros(3),
        load=Q.copy() if interval is not None else np.zeros(2),
        deflection=float(kin.delta) if interval is not None else 0.0,
        twist=float(kin.phi) if interval is not None else 0.0,
        interval=interval,
        X_WM=X_WM,
        friction_dir_W=t_dir,
    )


def blade_points_M(tool: ToolSpec, deflection: float, twist: float, x, y, z) -> np.ndarray:
    """Deformed blade points in M for undeformed material coordinates.

    x, y, z: broadcastable arrays, m (x in [0, L] from the root, y across,
    z in [-t/2, t/2] through the thickness). Returns (..., 3) float64, m, M.
    """
    L = tool.length
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    s = x / L
    w = deflection * s * s * (3.0 - s) / 2.0  # δ x²(3L − x)/(2L³)
    return np.stack(np.broadcast_arrays(x, y, z + w + twist * s * y), axis=-1)
