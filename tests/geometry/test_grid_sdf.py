"""Grid SDFs: trilinear value and exact gradient, accuracy against the mesh SDF, the .npz artifact."""

from __future__ import annotations

import io
import os
import zipfile

import numpy as np
import pytest

from contactkit.errors import ContactkitError
from contactkit.geometry.grid_sdf import GridSDF
from contactkit.geometry.sdf import box_sdf

trimesh = pytest.importorskip("trimesh")


def _box_grid():
    lo, hi = np.array([-0.02, -0.015, -0.03]), np.array([0.02, 0.015, 0.03])
    return GridSDF.from_function(lambda p: box_sdf(p, lo, hi)[0], lo - 0.005, hi + 0.005, 1e-3), lo, hi


def test_gradient_is_the_derivative_of_the_value_inside_and_outside_the_grid():
    g, lo, hi = _box_grid()
    p = np.random.default_rng(0).uniform(lo - 0.02, hi + 0.02, (3000, 3))
    v, grad = g.query(p)
    e = 1e-7
    fd = np.stack([(g(p + e * np.eye(3)[i]) - g(p - e * np.eye(3)[i])) / (2 * e) for i in range(3)], axis=1)
    assert np.abs(fd - grad).max() < 1e-6
    # A plane is reproduced exactly by trilinear interpolation: beside a face, away from its edges.
    q = np.random.default_rng(1).uniform([-0.015, -0.01, 0.027], [0.015, 0.01, 0.034], (500, 3))
    assert np.abs(g(q) - box_sdf(q, lo, hi)[0]).max() < 1e-9


@pytest.mark.parametrize("name", ["box", "cylinder"])
def test_against_the_mesh_sdf_away_from_edges(name):
    pytest.importorskip("open3d")
    from contactkit.geometry.sdf import MeshSDF

    mesh = (trimesh.creation.box(extents=(0.04, 0.03, 0.06)) if name == "box"
            else trimesh.creation.cylinder(radius=0.015, height=0.06, sections=48))
    g = GridSDF.from_mesh(mesh.vertices, mesh.faces, spacing=1e-3, padding=0.006)
    rng = np.random.default_rng(0)
    p = rng.uniform(mesh.bounds[0] - 0.005, mesh.bounds[1] + 0.005, (20000, 3))
    if name == "box":
        q = np.sort(np.abs(np.abs(p) - np.array([0.02, 0.015, 0.03])), axis=1)
        away = q[:, 1] - q[:, 0] > 0.002  # one face clearly nearest: not by an edge, a corner or a medial sheet
    else:
        r, z = np.linalg.norm(p[:, :2], axis=1), np.abs(p[:, 2])
        away = (np.abs(np.abs(r - 0.015) - np.abs(z - 0.03)) > 0.002) & (r > 0.002)  # not by the rims or the axis
    near = np.abs(MeshSDF(mesh.vertices, mesh.faces).signed_distance(p)) < 0.005
    sel = p[away & near]
    err = np.abs(g(sel) - MeshSDF(mesh.vertices, mesh.faces).signed_distance(sel))
    assert len(sel) > 2000
    assert err.max() < 1.5e-4, err.max()  # m: 0.15 mm at a 1 mm grid


def test_artifact_round_trip(tmp_path):
    g, _, _ = _box_grid()
    path = g.save(tmp_path / "box.sdf.npz")
    h = GridSDF.load(path)
    assert np.array_equal(h.values, g.values.astype(np.float32))
    assert np.allclose(h.origin, g.origin) and h.spacing == g.spacing


def _write(path, **members):
    buf = io.BytesIO()
    np.savez(buf, **members)
    path.write_bytes(buf.getvalue())
    return path


def _good(g):
    return dict(format=np.array("contactkit-grid-sdf"), version=np.array(1), origin=g.origin,
                spacing=np.array(g.spacing), values=g.values.astype(np.float32))


def test_hostile_artifacts_are_refused_with_one_line(tmp_path):
    g, _, _ = _box_grid()
    good = g.save(tmp_path / "good.npz")
    link = tmp_path / "link.npz"
    os.symlink(good, link)
    cases = {"not a regular file": link, "not a regular file ": tmp_path}
    for why, path in cases.items():
        with pytest.raises(ContactkitError, match=why.strip()):
            GridSDF.load(path)
    data = good.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ContactkitError):
        GridSDF.load(tmp_path / "cut.npz")
    m = _good(g)
    m["values"] = np.array([object()], dtype=object)
    buf = io.BytesIO()
    np.savez(buf, **{k: v for k, v in m.items()})
    (tmp_path / "pickle.npz").write_bytes(buf.getvalue())
    with pytest.raises(ContactkitError, match="pickles"):
        GridSDF.load(tmp_path / "pickle.npz")
    # A header that declares more elements than the member holds.
    src = _write(tmp_path / "src.npz", **_good(g))
    out = tmp_path / "lie.npz"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            raw = zin.read(info)
            if info.filename == "values.npy":
                raw = raw[: len(raw) - 400]
            zout.writestr(info.filename, raw)
    with pytest.raises(ContactkitError, match="header declares shape"):
        GridSDF.load(out)
    for key, value, match in [("version", np.array(2), "version"), ("format", np.array("other"), "format"),
                              ("spacing", np.array(-1.0), "spacing")]:
        m = _good(g)
        m[key] = value
        with pytest.raises(ContactkitError, match=match) as info:
            GridSDF.load(_write(tmp_path / f"{key}.npz", **m))
        assert "\n" not in str(info.value)
    m = _good(g)
    m["values"] = m["values"].copy()
    m["values"][1, 2, 3] = np.nan
    with pytest.raises(ContactkitError, match="non-finite"):
        GridSDF.load(_write(tmp_path / "nan.npz", **m))
    m = _good(g)
    del m["values"]
    with pytest.raises(ContactkitError, match="missing values"):
        GridSDF.load(_write(tmp_path / "missing.npz", **m))
