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
import zlib
from pathlib import Path

import numpy as np

from contactkit.errors import ContactkitError

__all__ = ["GridSDF", "FORMAT", "VERSION"]

FORMAT = "contactkit-grid-sdf"
VERSION = 1
MAX_FILE_BYTES = 1 << 30  # 1 GiB: a 1 mm grid of a 0.6 m cube in float32
MAX_CELLS = 1 << 28

# The 8 corners of a cell, as (di, dj, dk).
_CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], np.int64)


class GridSDF:
    """A signed-distance grid. origin (3,) m: the node (0, 0, 0); spacing m; values (nx, ny, nz) m.

    ``query(points)`` returns (sdf (N,), gradient (N, 3)) in the grid's frame.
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
        self._flat = values.ravel()
        self._strides = np.array([values.shape[1] * values.shape[2], values.shape[2], 1], np.int64)
        self._corner_offsets = _CORNERS @ self._strides  # (8,)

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
        c = self._flat[(i @ self._strides)[:, None] + self._corner_offsets]  # (N, 8): corner (a, b, c) at 4a+2b+c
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
                arr = {k[:-4]: _member(zf, i, size, max_bytes, label) for k, i in infos.items()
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


def _member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, file_bytes: int, max_bytes: int, label: str) -> np.ndarray:
    """One ``.npy`` member: plain dtype only, its declared shape checked against the bytes present."""
    name = f"{label}:{info.filename}"
    if info.flag_bits & 0x1:
        raise ContactkitError(f"{name}: encrypted members are not read")
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise ContactkitError(f"{name}: compression method {info.compress_type} is not read")
    if info.file_size > max_bytes:
        raise ContactkitError(f"{name}: declares {info.file_size} bytes, over the limit of {max_bytes}")
    if info.header_offset + 30 + len(info.filename) + info.compress_size > file_bytes:
        raise ContactkitError(f"{name}: declares {info.compress_size} bytes beyond the {file_bytes} bytes "
                              "of the file (truncated)")
    if info.compress_type == zipfile.ZIP_DEFLATED and info.file_size > 1032 * max(info.compress_size, 1):
        raise ContactkitError(f"{name}: declares a deflate ratio over 1032 (a zip bomb)")
    try:
        with zf.open(info) as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ContactkitError(f"{name}: .npy format version {version} is not read")
            header = f.tell()
            if dtype.hasobject or dtype.fields is not None or dtype.kind not in "biufU":
                raise ContactkitError(f"{name}: dtype {dtype} is not a plain dtype (object arrays are pickles; "
                                      "refusing to load it)")
            count = math.prod(shape)
            if count > MAX_CELLS:
                raise ContactkitError(f"{name}: declares {count} elements, over the cap of {MAX_CELLS}")
            if header + count * dtype.itemsize != info.file_size:
                raise ContactkitError(f"{name}: header declares shape {tuple(shape)} of {dtype} "
                                      f"({count * dtype.itemsize} bytes) but the member holds "
                                      f"{info.file_size - header} bytes")
            data = f.read(count * dtype.itemsize + 1)
    except (zipfile.BadZipFile, zlib.error, OSError, ValueError, EOFError) as exc:
        raise ContactkitError(f"{name}: unreadable ({type(exc).__name__}: {exc})") from exc
    if len(data) != count * dtype.itemsize:
        raise ContactkitError(f"{name}: holds {len(data)} bytes of data, its header declares "
                              f"{count * dtype.itemsize}")
    arr = np.frombuffer(data, dtype=dtype)
    arr = arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)

    return np.array(arr, order="C")  # a copy that keeps 0-d members 0-d
