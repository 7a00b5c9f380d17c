"""Grid SDFs: signed distances sampled on a regular grid, trilinear value and analytic gradient.

Built offline per mesh (:meth:`GridSDF.from_mesh` through open3d's ray-casting SDF,
negative inside, metres) and shipped as a versioned ``.npz`` artifact, so that an
estimator on the robot (TacGraph, thesis ch. VI) needs numpy only. The gradient is
the exact derivative of the interpolant (not a finite difference), so a factor built
on it passes a finite-difference Jacobian test.

Outside the grid box the value is the interpolant at the clamped point plus the
distance to the box (exact for the far field's growth, continuous at the box).
"""

from __future__ import annotations

import math
import os
import stat
import zipfile
from pathlib import Path

import numpy as np

from contactkit.errors import ContactkitError
from contactkit.npzfile import read_member

__all__ = ["GridSDF", "FORMAT", "VERSION"]

FORMAT = "contactkit-grid-sdf"
VERSION = 1
MAX_FILE_BYTES = 1 << 30  # 1 GiB: a 1 mm grid of a 0.6 m cube in float32
MAX_CELLS = 1 << 28

# The 8 corners of a cell, as (di, dj, dk).
_CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], np.int64)
BLOCK = 2  # cells per block side of the lower-bound grid
SMALL_QUERY = 8  # up to this many points a query runs in plain Python (numpy's per-call cost dominates)


class GridSDF:
    """A signed-distance grid. origin (3,) m: the node (0, 0, 0); spacing m; values (nx, ny, nz) m.

    ``query(points)`` returns (sdf (N,), gradient (N, 3)) in the grid's frame; ``query_T`` the
    same with the gradient as (3, N) rows, ``value(points)`` (or calling the grid) the SDF alone,
    ``point(x, y, z)`` one point as plain floats; ``query_rows``/``value_rows`` take (3, N)
    rows; ``lower_bound_rows`` a cheap lower bound of the SDF.
    """

    def __init__(self, origin, spacing: float, values, source: str = ""):
        values = np.ascontiguousarray(values, np.float64)
        origin = np.asarray(origin, np.float64).reshape(-1)
        spacing = float(spacing)
        if values.ndim != 3 or min(values.shape) < 2:
            raise ContactkitError(f"grid SDF: values must be (nx, ny, nz) with every axis >= 2, got {values.shape}")
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ContactkitError("grid SDF: origin must be 3 finite numbers")
        if not (math.isfinite(spacing) and spacing > 0):
            raise ContactkitError(f"grid SDF: spacing must be positive and finite, got {spacing}")
        if not np.all(np.isfinite(values)):
            raise ContactkitError("grid SDF: values hold non-finite numbers")
        self.origin, self.spacing, self.values, self.source = origin, spacing, values, str(source)
        self.shape = np.array(values.shape, np.int64)
        self.lo = origin
        self.hi = origin + spacing * (self.shape - 1)
        # Precomputed for the queries: grid coordinates u = p / spacing - origin / spacing, the flat
        # values with their strides and corner offsets, and plain-Python copies for one-point queries.
        self._flat = values.ravel()
        self._inv = 1.0 / spacing
        self._origin_u = (origin * self._inv)[:, None]          # (3, 1): the rows' layout
        self._top = (self.shape - 1).astype(np.float64)[:, None]
        self._imax = (self.shape - 2).astype(np.intp)[:, None]
        self._lo_col, self._hi_col = self.lo[:, None], self.hi[:, None]
        self._strides = np.array([values.shape[1] * values.shape[2], values.shape[2], 1], np.intp)
        self._corner_offsets = (_CORNERS @ self._strides).astype(np.intp)[:, None]  # (8, 1)
        self._mv = memoryview(self._flat)
        self._inv_o = (self._inv, *self._origin_u[:, 0].tolist())
        self._top_list, self._imax_list = self._top[:, 0].tolist(), self._imax[:, 0].tolist()
        self._lo_list, self._hi_list = self.lo.tolist(), self.hi.tolist()
        self._stride_list = self._strides[:2].tolist()
        self._block_min: np.ndarray | None = None

    def __reduce__(self):
        # Rebuilt from its defining arrays (the derived query state holds a memoryview).
        return type(self), (self.origin, self.spacing, self.values, self.source)

    # -- building ---------------------------------------------------------------------------------

    @classmethod
    def from_function(cls, sdf, lo, hi, spacing: float, source: str = "", chunk: int = 200_000) -> "GridSDF":
        """Sample ``sdf(points (N, 3)) -> (N,)`` on the nodes covering the box [lo, hi]."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        n = np.maximum(np.ceil((hi - lo) / spacing).astype(np.int64) + 1, 2)
        if int(np.prod(n)) > MAX_CELLS:
            raise ContactkitError(f"grid SDF: {tuple(n)} nodes is over the cap of {MAX_CELLS}")
        axes = [lo[i] + spacing * np.arange(n[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        vals = np.concatenate([np.asarray(sdf(pts[s:s + chunk]), np.float64).reshape(-1)
                               for s in range(0, len(pts), chunk)])
        return cls(lo, spacing, vals.reshape(tuple(n)), source=source)

    @classmethod
    def from_mesh(cls, vertices, triangles, spacing: float = 1e-3, padding: float = 0.01,
                  source: str = "", lo=None, hi=None) -> "GridSDF":
        """The grid of a watertight mesh (open3d, the ``ndcf`` extra; offline only).

        The box is the mesh's bounds padded by ``padding``, or [lo, hi] where given (a region
        of a large environment mesh).
        """
        from contactkit.geometry.sdf import MeshSDF

        v = np.asarray(vertices, np.float64)
        mesh = MeshSDF(v, triangles)
        lo = v.min(0) - padding if lo is None else np.asarray(lo, np.float64)
        hi = v.max(0) + padding if hi is None else np.asarray(hi, np.float64)
        return cls.from_function(mesh.signed_distance, lo, hi, spacing, source=source)

    # -- queries ------------------------------------------------------------------------------------
    #
    # The estimator calls these thousands of times per update, mostly on a few hundred points, so
    # the cost is the number of numpy calls rather than arithmetic. The array paths work on (3, N)
    # rows (numpy's inner loops then run over the N points, not over 3 coordinates), use about 25
    # calls for a value and gradient, and up to SMALL_QUERY points are answered in plain Python
    # (an h3 contact point is one).

    def query(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear SDF (N,) and its exact gradient (N, 3) at points (N, 3) in the grid frame."""
        val, grad = self.query_rows(_as_points(points).T)
        return val, grad.T

    def query_T(self, points) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`query` with the gradient as (3, N) rows."""
        return self.query_rows(_as_points(points).T)

    def query_rows(self, pT: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`query` of points given as (3, N) float64 rows; the gradient as (3, N) rows."""
        n = pT.shape[1]
        if n <= SMALL_QUERY:
            out = np.array([self.point(*x) for x in pT.T.tolist()]).reshape(-1, 4).T
            return out[0], out[1:]
        u, i, out = self._cells(pT)
        c = np.take(self._flat, self._corner_offsets + self._strides @ i)  # (8, N): corner (a, b, c) at 4a+2b+c
        tx, ty, tz = u - i
        # Along z, then y, then x, keeping the derivatives, on (…, N) blocks.
        c = c.reshape(2, 2, 2, n)                  # [a, b, k]
        z = np.empty((2, 2, 2, n))                 # [a, b, (d/dz, value)]
        np.subtract(c[:, :, 1], c[:, :, 0], out=z[:, :, 0])
        np.multiply(z[:, :, 0], tz, out=z[:, :, 1])
        z[:, :, 1] += c[:, :, 0]
        y = np.empty((2, 3, n))                    # [a, (d/dy, d/dz, value)]
        np.subtract(z[:, 1, 1], z[:, 0, 1], out=y[:, 0])
        np.subtract(z[:, 1], z[:, 0], out=y[:, 1:])
        y[:, 1:] *= ty
        y[:, 1:] += z[:, 0]
        r = np.empty((4, n))                       # (d/dx, d/dy, d/dz, value)
        np.subtract(y[1], y[0], out=r[1:])
        r[0] = r[3]
        r[1:] *= tx
        r[1:] += y[0]
        r[:3] *= self._inv
        val, grad = r[3], r[:3]
        if out is not None:
            self._outside(out, val, grad)
        return val, grad

    def value(self, points) -> np.ndarray:
        """The trilinear SDF (N,) alone (cheaper than :meth:`query`)."""
        return self.value_rows(_as_points(points).T)

    def value_rows(self, pT: np.ndarray) -> np.ndarray:
        """:meth:`value` of points given as (3, N) rows."""
        if pT.shape[1] <= SMALL_QUERY:
            return np.array([self.point(*x)[0] for x in pT.T.tolist()])
        u, i, out = self._cells(pT)
        c = np.take(self._flat, self._corner_offsets + self._strides @ i).reshape(2, 2, 2, -1)
        tx, ty, tz = u - i
        z = c[:, :, 1] - c[:, :, 0]
        z *= tz
        z += c[:, :, 0]                            # (2, 2, N) [a, b]
        y = z[:, 1] - z[:, 0]
        y *= ty
        y += z[:, 0]                               # (2, N) [a]
        val = y[1] - y[0]
        val *= tx
        val += y[0]
        if out is not None:
            self._outside(out, val)
        return val

    def __call__(self, points) -> np.ndarray:
        return self.value(points)

    def lower_bound_rows(self, pT: np.ndarray) -> np.ndarray:
        """A lower bound (N,) of the SDF at points given as (3, N) rows, cheaper than the value.

        The trilinear value in a cell is a convex combination of its corners, so the least node
        value over a block of BLOCK³ cells bounds it from below in that block; beyond the box
        the value only grows (the distance to the box is added). Used to skip, exactly, points
        that cannot be inside (h2's hinge).
        """
        if self._block_min is None:
            self._block_min = _block_min(self.values, BLOCK)
            nb = np.array(self._block_min.shape, np.intp)
            self._block_last = (nb - 1)[:, None]
            self._block_strides = np.array([nb[1] * nb[2], nb[2], 1], np.intp)
        u = pT * self._inv
        u -= self._origin_u
        np.clip(u, 0.0, self._top, out=u)
        u *= 1.0 / BLOCK
        b = u.astype(np.intp)
        np.minimum(b, self._block_last, out=b)
        return np.take(self._block_min.ravel(), self._block_strides @ b)

    def _cells(self, pT: np.ndarray):
        """Grid coordinates u (3, N) of the points clamped to the box, their cells i (3, N), and
        p minus the clamped point (3, N) where any point lies outside the box (else None)."""
        u = pT * self._inv
        u -= self._origin_u
        out = None
        if not (u.min() >= 0.0 and (u - self._top).max() <= 0.0):
            pc = np.maximum(pT, self._lo_col)
            np.minimum(pc, self._hi_col, out=pc)
            out = pT - pc
            u = pc * self._inv
            u -= self._origin_u
        i = u.astype(np.intp)                      # u >= 0 (up to rounding): the cast floors
        np.minimum(i, self._imax, out=i)
        return u, i, out

    @staticmethod
    def _outside(out: np.ndarray, val: np.ndarray, grad: np.ndarray | None = None) -> None:
        """Beyond the box: add the distance to it; a clamped coordinate does not move the
        interpolant, the distance does (points inside the box have out = 0 and are unchanged)."""
        d = np.sqrt(np.einsum("ij,ij->j", out, out))
        val += d
        if grad is not None:
            grad *= out == 0.0
            inv_d = np.divide(1.0, d, out=np.zeros_like(d), where=d > 0.0)
            out *= inv_d
            grad += out

    def point(self, x: float, y: float, z: float) -> tuple[float, float, float, float]:
        """One point in plain Python floats: (value, d/dx, d/dy, d/dz), the arithmetic of :meth:`query`."""
        inv, ox, oy, oz = self._inv_o
        ux, uy, uz = x * inv - ox, y * inv - oy, z * inv - oz
        tx_, ty_, tz_ = self._top_list
        ex = ey = ez = 0.0
        if ux < 0.0 or ux > tx_:
            cx = min(max(x, self._lo_list[0]), self._hi_list[0])
            ex, ux = x - cx, min(max(ux, 0.0), tx_)
        if uy < 0.0 or uy > ty_:
            cy = min(max(y, self._lo_list[1]), self._hi_list[1])
            ey, uy = y - cy, min(max(uy, 0.0), ty_)
        if uz < 0.0 or uz > tz_:
            cz = min(max(z, self._lo_list[2]), self._hi_list[2])
            ez, uz = z - cz, min(max(uz, 0.0), tz_)
        mx, my, mz = self._imax_list
        i, j, k = min(int(ux), mx), min(int(uy), my), min(int(uz), mz)
        tx, ty, tz = ux - i, uy - j, uz - k
        s0, s1 = self._stride_list
        v, b = self._mv, i * s0 + j * s1 + k
        c000, c001, c010, c011 = v[b], v[b + 1], v[b + s1], v[b + s1 + 1]
        b += s0
        c100, c101, c110, c111 = v[b], v[b + 1], v[b + s1], v[b + s1 + 1]
        d00, d01, d10, d11 = c001 - c000, c011 - c010, c101 - c100, c111 - c110
        z00, z01, z10, z11 = c000 + d00 * tz, c010 + d01 * tz, c100 + d10 * tz, c110 + d11 * tz
        dy0, dy1 = z01 - z00, z11 - z10
        dz0, dz1 = d00 + (d01 - d00) * ty, d10 + (d11 - d10) * ty
        y0, y1 = z00 + dy0 * ty, z10 + dy1 * ty
        gx = y1 - y0
        val = y0 + gx * tx
        gy = dy0 + (dy1 - dy0) * tx
        gz = dz0 + (dz1 - dz0) * tx
        gx, gy, gz = gx * inv, gy * inv, gz * inv
        if ex or ey or ez:
            if ex:
                gx = 0.0
            if ey:
                gy = 0.0
            if ez:
                gz = 0.0
            d = math.sqrt(ex * ex + ey * ey + ez * ez)
            val += d
            gx, gy, gz = gx + ex / d, gy + ey / d, gz + ez / d
        return val, gx, gy, gz

    # -- the artifact -------------------------------------------------------------------------------

    def save(self, path) -> Path:
        """Write the versioned ``.npz`` (no pickles); returns the path."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, format=np.array(FORMAT), version=np.array(VERSION, np.int64), origin=self.origin,
                     spacing=np.array(self.spacing), values=self.values.astype(np.float32),
                     source=np.array(self.source))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path, max_bytes: int = MAX_FILE_BYTES) -> "GridSDF":
        """Read an artifact written by :meth:`save`; one-line ContactkitError on anything else."""
        path = Path(path)
        label = path.name
        try:
            st = os.lstat(path)
        except OSError as exc:
            raise ContactkitError(f"{label}: cannot read the grid SDF ({exc.strerror})") from exc
        if not stat.S_ISREG(st.st_mode):
            raise ContactkitError(f"{label}: not a regular file (links, folders and devices are not read)")
        if st.st_size > max_bytes:
            raise ContactkitError(f"{label}: {st.st_size} bytes is over the limit of {max_bytes}")
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            try:
                zf = zipfile.ZipFile(f)
            except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
                raise ContactkitError(f"{label}: not a readable npz archive ({exc})") from exc
            with zf:
                infos = {i.filename: i for i in zf.infolist()}
                need = ("format", "version", "origin", "spacing", "values")
                missing = [k for k in need if f"{k}.npy" not in infos]
                if missing:
                    raise ContactkitError(f"{label}: not a grid SDF artifact (missing {', '.join(missing)})")
                arr = {k[:-4]: read_member(zf, i, size, max_bytes=max_bytes, label=label, kinds="biufU",
                                                  max_cells=MAX_CELLS) for k, i in infos.items()
                       if k[:-4] in (*need, "source")}
        if arr["format"].dtype.kind != "U" or str(arr["format"]) != FORMAT:
            raise ContactkitError(f"{label}: format is not {FORMAT!r}")
        if arr["version"].shape != () or arr["version"].dtype.kind not in "iu" or int(arr["version"]) != VERSION:
            raise ContactkitError(f"{label}: grid SDF version {arr['version']!r} is not read (this reads {VERSION})")
        if arr["origin"].shape != (3,) or arr["spacing"].shape != () or arr["values"].ndim != 3:
            raise ContactkitError(f"{label}: origin must be (3,), spacing a scalar and values 3-D")
        if arr["origin"].dtype.kind != "f" or arr["spacing"].dtype.kind != "f" or arr["values"].dtype.kind != "f":
            raise ContactkitError(f"{label}: origin, spacing and values must be floating point")
        source = str(arr["source"]) if "source" in arr and arr["source"].dtype.kind == "U" else ""
        return cls(arr["origin"], float(arr["spacing"]), arr["values"], source=source)


def _block_min(values: np.ndarray, block: int) -> np.ndarray:
    """The least node value of every block of ``block``³ cells (its boundary nodes included)."""
    v = values
    for axis in range(3):
        n = v.shape[axis]
        nb = max(1, -(-(n - 1) // block))
        need = nb * block + 1
        if need > n:  # repeat the last node: cells past the grid are never queried
            v = np.concatenate([v, np.repeat(np.take(v, [n - 1], axis=axis), need - n, axis=axis)], axis=axis)
        m = None
        for o in range(block + 1):
            sl = np.take(v, np.arange(o, o + nb * block, block), axis=axis)
            m = sl if m is None else np.minimum(m, sl)
        v = m
    return np.ascontiguousarray(v)


def _as_points(points) -> np.ndarray:
    """(N, 3) float64 without a copy where the input already is one."""
    if type(points) is np.ndarray and points.dtype == np.float64 and points.ndim == 2 and points.shape[1] == 3:
        return points
    return np.asarray(points, np.float64).reshape(-1, 3)


