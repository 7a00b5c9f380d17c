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


def test_the_few_point_path_and_the_value_path_agree_with_the_array_path():
    """Up to SMALL_QUERY points are answered in plain Python, ``value`` skips the gradient: the
    same numbers as the array path, inside the grid, outside it and on its faces."""
    from contactkit.geometry.grid_sdf import SMALL_QUERY

    g = GridSDF([0.1, -0.2, 0.3], 0.01, np.random.default_rng(0).normal(size=(20, 15, 30)))
    p = np.random.default_rng(1).uniform([-0.1, -0.4, 0.1], [0.5, 0.1, 0.8], (400, 3))
    p[:4] = [[0.1, -0.2, 0.3], [0.29, -0.06, 0.59], [0.29, -0.2, 0.45], [0.6, -0.06, 0.4]]  # corners, faces
    v, grad = g.query(p)
    assert np.allclose(g.value(p), v, rtol=0, atol=1e-12) and np.allclose(g(p), v, rtol=0, atol=1e-12)
    k = SMALL_QUERY
    few = [g.query(p[i:i + k]) for i in range(0, 80, k)]
    assert np.allclose(np.concatenate([a for a, _ in few]), v[:80], rtol=0, atol=1e-12)
    assert np.allclose(np.concatenate([b for _, b in few]), grad[:80], rtol=0, atol=1e-9)
    assert np.allclose(np.concatenate([g.value(p[i:i + 3]) for i in range(0, 81, 3)]), v[:81], rtol=0, atol=1e-12)
    one = np.array([g.point(*x) for x in p[:50]])
    assert np.allclose(one[:, 0], v[:50], rtol=0, atol=1e-12) and np.allclose(one[:, 1:], grad[:50], atol=1e-9)
    rows_v, rows_g = g.query_rows(np.ascontiguousarray(p.T))
    assert np.allclose(rows_v, v, rtol=0, atol=1e-12) and np.allclose(rows_g, grad.T, rtol=0, atol=1e-9)


def test_a_grid_pickles():
    import pickle

    g, lo, hi = _box_grid()
    h = pickle.loads(pickle.dumps(g))
    p = np.random.default_rng(0).uniform(lo - 0.01, hi + 0.01, (100, 3))
    assert np.array_equal(h.query(p)[1], g.query(p)[1]) and h.point(*p[0]) == g.point(*p[0])


@pytest.mark.parametrize("shape", [(20, 15, 30), (2, 3, 2), (7, 8, 9)])
def test_lower_bound_is_below_the_value_everywhere(shape):
    rng = np.random.default_rng(2)
    g = GridSDF([0.1, -0.2, 0.3], 0.01, rng.normal(size=shape))
    p = rng.uniform(g.lo - 0.05, g.hi + 0.05, (20000, 3))
    lb, v = g.lower_bound_rows(np.ascontiguousarray(p.T)), g(p)
    assert np.all(lb <= v + 1e-12)
    box, _, _ = _box_grid()  # and useful: most points a few mm off a box's surface are cleared
    q = np.random.default_rng(3).uniform(-0.025, 0.025, (5000, 3)) * [1, 1, 0.2] + [0, 0, 0.04]
    assert np.mean(box.lower_bound_rows(np.ascontiguousarray(q.T)) > 0) > 0.5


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
