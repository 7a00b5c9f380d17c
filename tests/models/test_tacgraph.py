"""TacGraph (thesis ch. VI): factor Jacobians against finite differences, recovery on a noiseless
synthetic grasp, the comparison with ICP and the ablation, and the bad-input cases."""

from __future__ import annotations

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")
pytest.importorskip("open3d")  # the scene's grid SDFs are built from meshes (offline, as on the lab PC)

from benchmarks.tacgraph_scene import add_mm, grids, make_scene, symmetries  # noqa: E402
from contactkit.errors import ContactkitError  # noqa: E402
from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose  # noqa: E402
from contactkit.models.tacgraph import IcpBaseline, TacGraph, TacGraphConfig  # noqa: E402

X0, C1, F1 = gtsam.symbol("x", 0), gtsam.symbol("c", 1), gtsam.symbol("f", 1)


@pytest.fixture(scope="module")
def scene():
    return make_scene("box", sdfs=grids("box", 1e-3, 2e-3))


def _fd_check(factor, values, keys, eps=1e-6):
    """The factor's whitened Jacobian against central differences of its whitened error through retract."""
    A = factor.linearize(values).jacobian()[0]
    cols, col = [], 0
    for key in keys:
        is_pose = key == X0
        dim = 6 if is_pose else 3
        for i in range(dim):
            xi = np.zeros(dim)
            xi[i] = eps
            out = []
            for s in (1, -1):
                v = gtsam.Values(values)
                v.erase(key)
                v.insert(key, values.atPose3(key).retract(s * xi) if is_pose else values.atPoint3(key) + s * xi)
                out.append(factor.whitenedError(v))
            cols.append((out[0] - out[1]) / (2 * eps))
        col += dim
    fd = np.stack(cols, axis=1)
    # linearize gives A with b = -error: the Jacobian itself, whitened.
    return np.abs(A - fd).max(), np.abs(fd).max()


def _random_values(rng, scene, t_scale=0.005):
    pose = scene.X_GO @ make_pose(axis_angle_to_matrix(rng.normal(0, 0.05, 3)), rng.normal(0, t_scale, 3))
    v = gtsam.Values()
    v.insert(X0, gtsam.Pose3(pose))
    return v, pose


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_factor_jacobian_matches_central_differences(scene, seed):
    rng = np.random.default_rng(seed)
    est = TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, TacGraphConfig(sigma_h1=1.0, sigma_h2=1.0,
                                                                                        sigma_h3=1.0,
                                                                                        sigma_h4=(1.0,) * 6))
    values, _ = _random_values(rng, scene)
    poke = scene.pokes[int(rng.integers(len(scene.pokes)))]
    M = poke.g @ poke.delta
    # Points near the object's surface (some inside, some out), contact and force off their true values.
    P = scene.tactile + rng.normal(0, 1e-3, scene.tactile.shape)
    M_in = M.copy()
    M_in[2, 3] -= 0.003  # push the object 3 mm into the environment: h2's hinge is active on some rows
    values.insert(C1, poke.contact + rng.normal(0, 2e-3, 3))
    values.insert(F1, poke.force + rng.normal(0, 0.5, 3))
    factors = [(est._h1_factors(P)[0], [X0]), (est._h2_factors(M_in)[0], [X0]), (est._h3_factor(1, M), [X0, C1]),
               (est._h4_factor(1, poke.g, poke.wrench + rng.normal(0, 0.1, 6)), [C1, F1])]
    r2 = factors[1][0].whitenedError(values)
    assert 0 < np.count_nonzero(r2) < len(r2), "the hinge should be active on some rows only"
    for factor, keys in factors:
        err, scale = _fd_check(factor, values, keys)
        assert scale > 1e-3
        assert err <= 1e-6, (factor, err)


def test_h2_skipping_far_points_is_exact(scene):
    """h2 evaluates only the points the environment grid's lower bound cannot clear: the same
    residual and Jacobian as the full h2, whether few or many points are near the environment."""
    from contactkit.models.tacgraph import _Hinge, h2_error, h2_value

    rng = np.random.default_rng(4)
    few = 0
    for k in range(40):
        p = scene.pokes[k % len(scene.pokes)]
        M = p.g @ p.delta
        M[2, 3] -= 0.002 * (k % 3)  # some steps pressed into the environment
        hinge = _Hinge(M, scene.object_points, scene.env_sdf)
        Y = scene.X_GO @ make_pose(axis_angle_to_matrix(rng.normal(0, 0.05, 3)), rng.normal(0, 0.003, 3))
        R, t = Y[:3, :3], Y[:3, 3]
        few += 2 * len(hinge._active(R, t)) <= len(scene.object_points)
        r, J = hinge.error(R, t)
        r0, J0 = h2_error(R, t, M, scene.object_points, scene.env_sdf)
        assert np.count_nonzero(r0) == 0 or np.count_nonzero(r0) <= len(hinge._active(R, t))
        assert np.array_equal(r, r0) and np.array_equal(J, J0)
        assert np.array_equal(hinge.value(R, t), h2_value(R, t, M, scene.object_points, scene.env_sdf))
    assert few >= 20  # the skipping path was exercised


def test_a_wrong_rotation_sign_is_caught(scene):
    """The check above fails for h1 with the rotation block's sign flipped (the trap the issue names)."""
    rng = np.random.default_rng(3)
    est = TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, TacGraphConfig(sigma_h1=1.0))
    values, _ = _random_values(rng, scene)
    import contactkit.models.tacgraph as tg

    good = tg.h1_error

    def flipped(R, t, P, sdf):
        r, J = good(R, t, P, sdf)
        J = J.copy()
        J[:, :3] *= -1
        return r, J

    tg.h1_error = flipped
    try:
        err, _ = _fd_check(est._h1_factors(scene.tactile)[0], values, [X0])
    finally:
        tg.h1_error = good
    assert err > 1e-3


def _run(est, scene, n_pokes=None):
    e = est.start(scene.tactile)
    for p in scene.pokes[:n_pokes]:
        e = est.update(p.g, p.delta, p.wrench)
    return e


def test_recovers_pose_contact_force_and_beats_icp(scene):
    cfg = TacGraphConfig()
    syms = symmetries("box")
    # A perturbed start: the nominal orientation 0.2 rad off the scene's convention.
    nominal = make_pose(axis_angle_to_matrix(np.array([0.0, 0.2, 0.0])))
    tg = TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, cfg)
    e = tg.start(scene.tactile, nominal=nominal)
    for p in scene.pokes:
        e = tg.update(p.g, p.delta, p.wrench)
    icp = IcpBaseline(scene.object_sdf, scene.env_sdf, scene.object_points, cfg)
    ei = icp.start(scene.tactile, nominal=nominal)
    for p in scene.pokes:
        ei = icp.update(p.g, p.delta, p.wrench)
    add = add_mm(scene.model_points, scene.X_GO, e.rest_pose, syms)
    add_icp = add_mm(scene.model_points, scene.X_GO, ei.rest_pose, syms)
    c_err = max(np.linalg.norm(c - p.contact) for c, p in zip(e.contacts, scene.pokes)) * 1e3
    c_err_icp = np.mean([np.linalg.norm(c - p.contact) for c, p in zip(ei.contacts, scene.pokes)]) * 1e3
    f_err = max(np.linalg.norm(f - p.force) for f, p in zip(e.forces, scene.pokes))
    assert add < 0.5, add                 # mm, noiseless (the grid SDFs are the only error)
    assert c_err < 1.0, c_err             # mm
    assert f_err < 0.05, f_err            # N
    assert add_icp > 3.0 and add < 0.2 * add_icp, (add, add_icp)
    assert c_err < 0.2 * c_err_icp
    assert np.isclose(e.weights.sum(), 1.0) and e.weights[e.best] == e.weights.max()
    assert e.H[e.best] == e.H.min() and len(e.H) == 16


def test_ablation_without_contact_factors_is_worse(scene):
    cfg = TacGraphConfig(particles=8, iterations=3)
    syms = symmetries("box")
    full = _run(TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, cfg), scene, 3)
    abl = _run(TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points,
                        TacGraphConfig(particles=8, iterations=3, contact_factors=False)), scene, 3)
    assert add_mm(scene.model_points, scene.X_GO, full.rest_pose, syms) < \
        add_mm(scene.model_points, scene.X_GO, abl.rest_pose, syms)


def test_per_point_factors_give_the_batched_answer(scene):
    sub = make_scene("box", n_tactile=40, n_object=40, sdfs=(scene.object_sdf, scene.env_sdf))
    out = []
    for batched in (True, False):
        est = TacGraph(sub.object_sdf, sub.env_sdf, sub.object_points,
                       TacGraphConfig(particles=1, iterations=2, batched=batched))
        out.append(_run(est, sub, 1))
    assert np.allclose(out[0].rest_pose, out[1].rest_pose, atol=1e-7)
    assert np.allclose(out[0].H, out[1].H, rtol=1e-6, atol=1e-9)


# ---------------------------------------------------------------------------------------- bad input


def _small(scene):
    return TacGraph(scene.object_sdf, scene.env_sdf, scene.object_points, TacGraphConfig(particles=2, iterations=1))


def test_no_tactile_contact_and_no_vision_is_a_one_line_error(scene):
    est = _small(scene)
    with pytest.raises(ContactkitError, match="neither tactile sensor shows contact") as info:
        est.start(np.zeros((0, 3)), None)
    assert "\n" not in str(info.value)
    with pytest.raises(ContactkitError, match="neither tactile sensor"):
        IcpBaseline(scene.object_sdf, scene.env_sdf, scene.object_points).start(np.zeros((0, 3)))
    with pytest.raises(ContactkitError, match="before update"):
        est.update(np.eye(4), np.eye(4), np.zeros(6))


def test_nan_model_outputs_are_refused(scene):
    est = _small(scene)
    bad = scene.tactile.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ContactkitError, match="tactile_points holds non-finite"):
        est.start(bad)
    est.start(scene.tactile)
    p = scene.pokes[0]
    w = p.wrench.copy()
    w[4] = np.nan
    with pytest.raises(ContactkitError, match="wrench"):
        est.update(p.g, p.delta, w)
    d = p.delta.copy()
    d[0, 3] = np.nan
    with pytest.raises(ContactkitError, match="in-hand displacement"):
        est.update(p.g, d, p.wrench)
    with pytest.raises(ContactkitError, match="not a rigid transform"):
        est.update(p.g * 2, p.delta, p.wrench)
    assert est.steps == []  # nothing was added by the refused steps


def test_a_poke_without_detected_contact_adds_no_h3_h4(scene):
    est = _small(scene)
    est.start(scene.tactile)
    before = [len(p.h_factors) for p in est.particles]
    p = scene.pokes[0]
    e = est.update(p.g, p.delta, p.wrench * 0.01)  # 0.03 N: under the contact threshold
    assert e.in_contact == [False] and e.contacts == [None] and e.forces == [None]
    assert [len(q.h_factors) for q in est.particles] == [b + 1 for b in before]  # h2 only
    assert not est.particles[0].values.exists(C1)
    e = est.update(p.g, p.delta, p.wrench)
    assert e.in_contact == [False, True] and e.contacts[1] is not None
    assert [len(q.h_factors) for q in est.particles] == [b + 4 for b in before]  # h2 + h2, h3, h4
