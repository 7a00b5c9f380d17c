"""Ingest of ``kind: fem_push`` raw episodes (a sponge pushing or pivoting a block, thesis ch. V;
docs/deformable-rigid.md, "Episode store").

The raw ``fem/`` folder holds the sponge's nominal tet mesh, the block's surface (legacy VTK) and one
``steps.npz`` with a row per recorded step. The archive is read member by member under the read budget:
each member must be a ``.npy`` of a plain dtype (no pickles, ``allow_pickle=False``) whose header's shape
and dtype account for exactly the bytes the member holds, and whose archive entry lies within the bytes of
the file; every field of the contract is checked for dtype, shape and finiteness before the groups are
written. Frames stay as the simulator wrote them (W for poses, deformed vertices and forces; E for the
nominal mesh; B for the block's vertices); the ``dr_label`` stage moves everything into E_k.
"""

from __future__ import annotations

import math
import os
import zipfile
from pathlib import Path

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.npzfile import read_member
from contactkit.geometry.transforms import is_rigid_transform
from contactkit.pipeline.ingest import IngestContext, fem_inputs, register_ingester
from contactkit.pipeline.sources.limits import ReadBudget, open_episode_file
from contactkit.pipeline.sources.vtk import read_vtk

__all__ = ["ingest_fem_push", "FEM_PUSH_FILES", "STEPS", "read_steps"]

#: Files every ``fem/`` folder of a push must hold.
FEM_PUSH_FILES = ("sponge_nominal.vtk", "object.vtk", "steps.npz")

#: The fields of ``steps.npz`` (docs/deformable-rigid.md): name -> (dtype, shape) with S = N + 1 steps,
#: N actions, V sponge vertices, K object vertices.
STEPS: dict[str, tuple[str, tuple]] = {
    "t_ns": ("int64", ("S",)), "X_WE": ("float64", ("S", 4, 4)), "X_WE_cmd": ("float64", ("S", 4, 4)),
    "X_WB": ("float64", ("S", 4, 4)), "sponge_vertices_W": ("float64", ("S", "V", 3)),
    "action_E": ("float64", ("N", 6)), "F_Bc_W": ("float64", ("S", 6)), "p_WC": ("float64", ("S", 3)),
    "area": ("float64", ("S",)), "tool_contact": ("bool", ("S",)), "f_env_W": ("float64", ("S", "K", 3)),
    "p_env_W": ("float64", ("S", "K", 3)), "env_active": ("bool", ("S", "K")),
    "balance_residual_N": ("float64", ("S",)), "balance_residual_Nm": ("float64", ("S",)),
    "block_speed": ("float64", ("S",)), "block_rate": ("float64", ("S",)),
    "sponge_speed_max": ("float64", ("S",)), "at_rest": ("bool", ("S",)),
}

_LABEL = "fem/steps.npz"




def read_steps(path: Path, root: Path, budget: ReadBudget) -> dict[str, np.ndarray]:
    """The arrays of ``fem/steps.npz`` (checked: every contract field, its dtype, shape and finiteness).

    Raises EpisodeError with a one-line reason: not a regular file inside the episode, over the budget, not
    a zip, a member missing, a member whose declared sizes exceed the bytes present, an object (pickled)
    member, a wrong dtype or shape, non-finite values, inconsistent sizes.
    """
    with open_episode_file(root, Path(path).relative_to(root), "rb", label=_LABEL,
                           max_bytes=budget.max_file_bytes) as f:
        file_bytes = os.fstat(f.fileno()).st_size
        try:
            zf = zipfile.ZipFile(f)
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
            raise EpisodeError(f"{_LABEL}: not a readable npz archive ({exc})") from exc
        with zf:
            infos = {i.filename: i for i in zf.infolist()}
            missing = [k for k in STEPS if f"{k}.npy" not in infos]
            if missing:
                raise EpisodeError(f"{_LABEL}: missing {', '.join(missing)}")
            total = sum(infos[f"{k}.npy"].file_size for k in STEPS)
            if total > budget.max_file_bytes:
                raise EpisodeError(f"{_LABEL}: members declare {total} bytes, over the read budget (max_file_mb)")
            out = {k: read_member(zf, infos[f"{k}.npy"], file_bytes, max_bytes=budget.max_file_bytes,
                                    label=_LABEL, error=EpisodeError) for k in STEPS}
    sizes: dict[str, int] = {}
    for key, (dtype, shape) in STEPS.items():
        a = out[key]
        if a.dtype != np.dtype(dtype) or a.ndim != len(shape):
            raise EpisodeError(f"{_LABEL}: {key} must be {dtype} with {len(shape)} axes "
                               f"({', '.join(map(str, shape))}), got {a.dtype} {a.shape}")
        for dim, n in zip(shape, a.shape):
            if isinstance(dim, str):
                if sizes.setdefault(dim, n) != n:
                    raise EpisodeError(f"{_LABEL}: {key} has {dim} = {n}, other fields {sizes[dim]}")
            elif dim != n:
                raise EpisodeError(f"{_LABEL}: {key} must have shape ({', '.join(map(str, shape))}), got {a.shape}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise EpisodeError(f"{_LABEL}: {key} holds non-finite values")
    if sizes["S"] < 1 or sizes["N"] != sizes["S"] - 1:
        raise EpisodeError(f"{_LABEL}: {sizes['S']} steps need {sizes['S'] - 1} actions, got {sizes['N']}")
    if np.any(np.diff(out["t_ns"]) <= 0) or out["t_ns"][0] < 0:
        raise EpisodeError(f"{_LABEL}: t_ns must be non-negative and strictly increasing")
    for key in ("X_WE", "X_WE_cmd", "X_WB"):
        if not all(is_rigid_transform(X, atol=1e-6) for X in out[key]):
            raise EpisodeError(f"{_LABEL}: {key} holds a pose that is not a rigid transform")
    return out


def _stream(group, name: str, t_ns: np.ndarray, arrays: dict, attrs: dict) -> None:
    g = group.create_group(name)
    g.attrs.update({"interpolation": "nearest", **attrs})
    t = np.ascontiguousarray(t_ns, np.int64)
    g.create_array("t", shape=t.shape, dtype=np.int64)[:] = t
    for key, value in arrays.items():
        value = np.ascontiguousarray(value)
        g.create_array(key, shape=value.shape, dtype=value.dtype,
                       chunks=value.shape if value.size else None)[...] = value


def _object_meta(meta: dict, K: int) -> dict:
    obj = meta.get("object")
    table = meta.get("table")
    if not isinstance(obj, dict) or not isinstance(table, dict):
        raise EpisodeError("episode.yaml: a fem_push episode needs object and table sections")
    out = {}
    for key in ("mass", "friction", "depth", "contact_sphere_radius"):
        v = obj.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise EpisodeError(f"episode.yaml: object.{key} must be a positive number, got {v!r}")
        out[key] = float(v)
    try:
        com = np.asarray(obj.get("com_B"), np.float64)
    except (TypeError, ValueError) as exc:
        raise EpisodeError("episode.yaml: object.com_B must be three numbers") from exc
    if com.shape != (3,) or not np.all(np.isfinite(com)):
        raise EpisodeError(f"episode.yaml: object.com_B must be three finite numbers, got {obj.get('com_B')!r}")
    shape = obj.get("shape")
    if not isinstance(shape, str) or not shape:
        raise EpisodeError(f"episode.yaml: object.shape must be a name, got {shape!r}")
    top = table.get("top_z", 0.0)
    if isinstance(top, bool) or not isinstance(top, (int, float)) or not math.isfinite(top):
        raise EpisodeError(f"episode.yaml: table.top_z must be a number, got {top!r}")
    half = table.get("half_extent")
    if isinstance(half, bool) or not isinstance(half, (int, float)) or not half > 0:
        raise EpisodeError(f"episode.yaml: table.half_extent must be a positive number, got {half!r}")
    return {**out, "com_B": com.tolist(), "shape": shape, "table_top_z": float(top), "table_half_extent": float(half)}


@register_ingester("fem_push")
def ingest_fem_push(ctx: IngestContext) -> None:
    """Write the groups of a push (docs/deformable-rigid.md, "Episode store"): ``ee_pose``, ``ee_command``,
    ``object_pose``, ``fem_nominal``, ``fem_deformed``, ``object_mesh``, ``tool_contact``, ``env_contact``,
    ``action``, ``sim_state``."""
    fem = fem_inputs(ctx, FEM_PUSH_FILES, "fem_push")
    root, budget = ctx.raw_dir, ctx.budget

    nominal = read_vtk(fem / "sponge_nominal.vtk", budget, root)
    if nominal.cell_type != "tet":
        raise EpisodeError("fem/sponge_nominal.vtk: the sponge mesh must be a tetrahedral UNSTRUCTURED_GRID")
    obj = read_vtk(fem / "object.vtk", budget, root)
    if obj.cell_type != "polygon" or not len(obj.cells):
        raise EpisodeError("fem/object.vtk: the block must be a POLYDATA surface of polygons")
    steps = read_steps(fem / "steps.npz", root, budget)
    S, V, _ = steps["sponge_vertices_W"].shape
    K = steps["env_active"].shape[1]
    if V != len(nominal.points):
        raise EpisodeError(f"fem/steps.npz: sponge_vertices_W has {V} vertices, sponge_nominal.vtk {len(nominal.points)}")
    if K != len(obj.points):
        raise EpisodeError(f"fem/steps.npz: env_active has {K} object vertices, object.vtk {len(obj.points)}")
    props = _object_meta(ctx.meta, K)

    polys = [np.asarray(p, np.int64) for p in obj.cells]
    if any(len(p) < 3 for p in polys):
        raise EpisodeError("fem/object.vtk: a polygon has fewer than 3 vertices")
    flat = np.concatenate(polys)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in polys])]).astype(np.int64)
    # Fan triangles of each (convex) face, for ray casting and distances.
    tris = np.asarray([[p[0], p[i], p[i + 1]] for p in polys for i in range(1, len(p) - 1)], np.int64)

    # Splits may hold out a shape (split.holdout_by: shape): the episode's meta gains a top-level key.
    episode = dict(ctx.group.attrs["episode"])
    episode["shape"] = props["shape"]
    ctx.group.attrs["episode"] = episode

    t = steps["t_ns"]
    src = "fem/steps.npz"
    _stream(ctx.group, "ee_pose", t, {"data": steps["X_WE"]}, {"units": "m", "frame": "W", "source": src})
    _stream(ctx.group, "ee_command", t, {"data": steps["X_WE_cmd"]}, {"units": "m", "frame": "W", "source": src})
    _stream(ctx.group, "object_pose", t, {"data": steps["X_WB"]}, {"units": "m", "frame": "W", "source": src})
    _stream(ctx.group, "fem_nominal", t[:1], {"vertices": nominal.points, "tets": np.asarray(nominal.cells, np.int64)},
            {"units": "m", "frame": "E", "source": "fem/sponge_nominal.vtk"})
    _stream(ctx.group, "fem_deformed", t,
            {"vertices": steps["sponge_vertices_W"], "tets": np.asarray(nominal.cells, np.int64)},
            {"units": "m", "frame": "W", "source": src})
    _stream(ctx.group, "object_mesh", t[:1],
            {"vertices": obj.points, "polygon_vertices": flat, "polygon_offsets": offsets, "triangles": tris},
            {"units": "m", "frame": "B", "source": "fem/object.vtk", **props})
    _stream(ctx.group, "tool_contact", t,
            {"data": steps["tool_contact"], "F_Bc_W": steps["F_Bc_W"], "p_WC": steps["p_WC"], "area": steps["area"]},
            {"units": "F_Bc_W N, N*m [f, tau] on the block about p_WC; p_WC m; area m^2", "frame": "W",
             "source": src})
    _stream(ctx.group, "env_contact", t,
            {"active": steps["env_active"], "f_W": steps["f_env_W"], "p_W": steps["p_env_W"]},
            {"units": "N, m", "frame": "W", "source": src, "doc": "table force on the block at each object vertex"})
    _stream(ctx.group, "action", t[:-1], {"data": steps["action_E"]},
            {"units": "m, rad", "frame": "E_cmd", "source": src,
             "doc": "[v, w] from X_WE_cmd[k]: X_WE_cmd[k+1] = X_WE_cmd[k] T(a)"})
    _stream(ctx.group, "sim_state", t,
            {k: steps[k] for k in ("at_rest", "block_speed", "block_rate", "sponge_speed_max",
                                   "balance_residual_N", "balance_residual_Nm")},
            {"units": "m/s, rad/s, N, N*m", "frame": "", "source": src})
    for name, n in (("ee_pose", S), ("ee_command", S), ("object_pose", S), ("fem_nominal", 1), ("fem_deformed", S),
                    ("object_mesh", 1), ("tool_contact", S), ("env_contact", S), ("action", S - 1),
                    ("sim_state", S)):
        ctx.counts[name] = n
