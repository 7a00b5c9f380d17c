"""Ingest of ``kind: fem_press`` raw episodes (FEM presses, thesis 4.4.3.1; docs/ndcf.md).

A press has no log: its raw ``fem/`` folder holds the state at rest (legacy
VTK meshes and two JSON files). This ingester reads them back, checks them
(finite, consistent connectivity, a rigid wrist pose) and writes the episode
group in the store's conventions (docs/data-layout.md): SI units, one group
per stream, each with ``t`` (the rest time, one stamp), ``units``, ``frame``,
``source`` and ``interpolation`` attributes. Frames are kept as the simulator
wrote them (W for the deformed mesh, terrain and contacts; E for the nominal
mesh and the wrench); the labeling stages move everything into E.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from contactkit.errors import EpisodeError
from contactkit.geometry.transforms import is_rigid_transform
from contactkit.pipeline.ingest import IngestContext, fem_inputs, register_ingester
from contactkit.pipeline.sources.limits import ReadBudget, read_episode_bytes
from contactkit.pipeline.sources.vtk import read_vtk

__all__ = ["ingest_fem_press", "FEM_FILES"]

#: Files every ``fem/`` folder must hold.
FEM_FILES = ("sponge_nominal.vtk", "sponge_deformed.vtk", "terrain.vtk", "contact_surfaces.vtk",
             "contact.json", "wrench.json")


def _json(path: Path, root: Path, budget: ReadBudget) -> dict:
    try:
        doc = json.loads(read_episode_bytes(root, path.relative_to(root), budget.max_file_bytes, f"fem/{path.name}"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise EpisodeError(f"fem/{path.name}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise EpisodeError(f"fem/{path.name}: must hold a JSON object")
    return doc


def _finite(a, where: str, shape_tail: tuple) -> np.ndarray:
    try:
        arr = np.asarray(a, np.float64)
    except (TypeError, ValueError) as exc:
        raise EpisodeError(f"{where}: not numbers") from exc
    if arr.shape[len(arr.shape) - len(shape_tail):] != shape_tail or not np.all(np.isfinite(arr)):
        raise EpisodeError(f"{where}: must be finite with shape (..., {', '.join(map(str, shape_tail))}), got {arr.shape}")
    return arr


def _stream(group, name: str, t_ns: int, arrays: dict, attrs: dict) -> None:
    g = group.create_group(name)
    g.attrs.update({"interpolation": "nearest", **attrs})
    t = np.asarray([t_ns], np.int64)
    g.create_array("t", shape=t.shape, dtype=np.int64)[:] = t
    for key, value in arrays.items():
        value = np.ascontiguousarray(value)
        g.create_array(key, shape=value.shape, dtype=value.dtype,
                       chunks=value.shape if value.size else None)[...] = value


@register_ingester("fem_press")
def ingest_fem_press(ctx: IngestContext) -> None:
    """Write the groups of a press (docs/ndcf.md, "Episode store"): ``ee_pose``,
    ``wrench``, ``fem_nominal``, ``fem_deformed``, ``terrain``, ``contact``."""
    fem = fem_inputs(ctx, FEM_FILES, "fem_press")
    root, budget = ctx.raw_dir, ctx.budget

    nominal = read_vtk(fem / "sponge_nominal.vtk", budget, root)
    deformed = read_vtk(fem / "sponge_deformed.vtk", budget, root)
    if nominal.cell_type != "tet" or deformed.cell_type != "tet":
        raise EpisodeError("fem/sponge_*.vtk: the sponge meshes must be tetrahedral UNSTRUCTURED_GRIDs")
    if nominal.points.shape != deformed.points.shape or not np.array_equal(nominal.cells, deformed.cells):
        raise EpisodeError("fem/sponge_deformed.vtk: connectivity differs from sponge_nominal.vtk")
    terrain = read_vtk(fem / "terrain.vtk", budget, root)
    contact_mesh = read_vtk(fem / "contact_surfaces.vtk", budget, root)
    wrench = _json(fem / "wrench.json", root, budget)
    contact = _json(fem / "contact.json", root, budget)

    if wrench.get("frame") != "E":
        raise EpisodeError(f"fem/wrench.json: frame must be E, got {wrench.get('frame')!r}")
    w_E = _finite(wrench.get("w_E"), "fem/wrench.json w_E", (6,))
    X_WE = _finite(wrench.get("X_WE"), "fem/wrench.json X_WE", (4, 4))
    if not is_rigid_transform(X_WE, atol=1e-6):
        raise EpisodeError("fem/wrench.json: X_WE is not a rigid transform")
    t_ns = wrench.get("t_ns")
    if isinstance(t_ns, bool) or not isinstance(t_ns, int) or t_ns < 0:
        raise EpisodeError(f"fem/wrench.json: t_ns must be a non-negative integer, got {t_ns!r}")

    surfaces = contact.get("surfaces")
    if not isinstance(surfaces, list):
        raise EpisodeError("fem/contact.json: surfaces must be a list")
    F = _finite([s.get("F_Ac_W") for s in surfaces] or np.zeros((0, 6)), "fem/contact.json F_Ac_W", (6,))
    p_WC = _finite([s.get("p_WC") for s in surfaces] or np.zeros((0, 3)), "fem/contact.json p_WC", (3,))
    area = np.asarray([float(s.get("area", np.nan)) for s in surfaces], np.float64)
    if not np.all(np.isfinite(area)):
        raise EpisodeError("fem/contact.json: every surface needs a finite area")

    polys = contact_mesh.cells
    flat = np.concatenate([np.asarray(p, np.int64) for p in polys]) if len(polys) else np.zeros(0, np.int64)
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in polys])]).astype(np.int64)
    surface_of = contact_mesh.cell_data.get("surface", np.zeros(len(polys))).astype(np.int64)

    src = "fem/"
    _stream(ctx.group, "ee_pose", t_ns, {"data": X_WE[None]},
            {"units": "m", "frame": "W", "source": src + "wrench.json"})
    _stream(ctx.group, "wrench", t_ns, {"data": w_E[None]},
            {"units": "N, N*m", "frame": "F", "source": src + "wrench.json", "bias_removed": True,
             "from": str(wrench.get("from", "actuation"))})
    _stream(ctx.group, "fem_nominal", t_ns, {"vertices": nominal.points, "tets": np.asarray(nominal.cells, np.int64)},
            {"units": "m", "frame": "E", "source": src + "sponge_nominal.vtk"})
    _stream(ctx.group, "fem_deformed", t_ns,
            {"vertices": deformed.points[None], "tets": np.asarray(deformed.cells, np.int64)},
            {"units": "m", "frame": "W", "source": src + "sponge_deformed.vtk"})
    _stream(ctx.group, "terrain", t_ns, {"vertices": terrain.points, "triangles": np.asarray(terrain.cells, np.int64)},
            {"units": "m", "frame": "W", "source": src + "terrain.vtk"})
    _stream(ctx.group, "contact", t_ns,
            {"vertices": contact_mesh.points, "polygon_vertices": flat, "polygon_offsets": offsets,
             "polygon_surface": surface_of, "F_Ac_W": F, "p_WC": p_WC, "area": area},
            {"units": "m; F_Ac_W N, N*m [f, tau] on the sponge at p_WC; area m^2", "frame": "W",
             "source": src + "contact_surfaces.vtk, contact.json"})
    for name, n in (("ee_pose", 1), ("wrench", 1), ("fem_nominal", 1), ("fem_deformed", 1),
                    ("terrain", 1), ("contact", len(surfaces))):
        ctx.counts[name] = n
