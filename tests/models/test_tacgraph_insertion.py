"""The kinematic peg insertion of Table 6.4 (contactkit.models.tacgraph_insertion): an exact estimate goes in,
an error within the clearance goes in, one beyond it (shifted, turned, tilted) hits the walls by the depth
the geometry gives."""

from __future__ import annotations

import numpy as np
import pytest

from contactkit.errors import ContactkitError
from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose
from contactkit.models.tacgraph_insertion import Fixture, InsertionConfig, polygon_distance
from contactkit.sim.tactile import build_object


@pytest.fixture(scope="module")
def fixtures():
    return {name: Fixture(*build_object(name)) for name in ("cylinder", "rectangle", "quarter_cylinder", "wrench")}


# a grasp: the object's O in G, turned and offset (the insertion must not depend on it)
GRASP = make_pose(axis_angle_to_matrix(np.array([0.3, -1.1, 0.4])), [0.004, -0.01, 0.02])


def _shifted(X_GO, shift_O=(0.0, 0.0, 0.0), rot_O=(0.0, 0.0, 0.0)):
    """The true rest pose: the estimate moved by a pose error expressed in O."""
    return X_GO @ make_pose(axis_angle_to_matrix(np.asarray(rot_O, float)), shift_O)


def test_polygon_distance_of_a_square():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    d = polygon_distance(sq, np.array([[0.5, 0.5], [0.5, 1.5], [2.0, 2.0], [0.9, 0.5]]))
    np.testing.assert_allclose(d, [-0.5, 0.5, np.sqrt(2), -0.1], atol=1e-12)


@pytest.mark.parametrize("name", ["cylinder", "rectangle", "quarter_cylinder", "wrench"])
def test_an_exact_estimate_goes_in_and_a_shift_beyond_the_clearance_does_not(fixtures, name):
    fx = fixtures[name]
    exact = fx.insert(GRASP, GRASP)
    assert exact.success and exact.penetration_m == 0.0 and exact.lateral_error_m < 1e-9 and exact.tilt_deg < 1e-6
    # 1 mm sideways: within the 1.5 mm a side of a 3 mm total clearance
    assert fx.insert(GRASP, _shifted(GRASP, (0.001, 0.0, 0.0))).success
    # 2.5 mm sideways: 1 mm into the wall, over the 0.5 mm allowed
    far = fx.insert(GRASP, _shifted(GRASP, (0.0, 0.0025, 0.0)))
    assert not far.success and far.penetration_m > 0.0005
    # along the descent: no effect (the object is lowered until its own lowest point is 5 mm above the floor)
    assert fx.insert(GRASP, _shifted(GRASP, (0.0, 0.0, 0.01))).success
    # a 10° tilt swings the bottom 20 mm sideways by several mm
    tilted = fx.insert(GRASP, _shifted(GRASP, rot_O=(np.radians(10), 0.0, 0.0)))
    assert not tilted.success and tilted.tilt_deg == pytest.approx(10.0, abs=1e-6)


def test_the_penetration_is_the_shift_beyond_half_the_clearance(fixtures):
    """The rectangle's 30 mm faces (normal y_O) are flat: shifted by s > 1.5 mm along y_O, its face lies
    s − 1.5 mm inside the wall, the deepest penetration; 0.3 mm passes, 0.7 mm fails."""
    fx = fixtures["rectangle"]
    for over, ok in ((0.0003, True), (0.0007, False)):
        r = fx.insert(GRASP, _shifted(GRASP, (0.0, 0.0015 + over, 0.0)))
        assert r.penetration_m == pytest.approx(over, abs=1e-9) and r.success is ok
        assert r.lateral_error_m == pytest.approx(0.0015 + over, abs=1e-9)
    # a total clearance of 3 mm is not 3 mm a side: 2.9 mm fails, and passes with per-side 3 mm (6 mm total)
    assert not fx.insert(GRASP, _shifted(GRASP, (0.0029, 0.0, 0.0))).success
    wide = Fixture(*build_object("rectangle"), InsertionConfig(clearance_total_m=0.006))
    assert wide.insert(GRASP, _shifted(GRASP, (0.0029, 0.0, 0.0))).success


def test_turning_about_the_hole_axis_passes_only_for_the_round_object(fixtures):
    quarter_turn = (0.0, 0.0, np.pi / 2)
    assert fixtures["cylinder"].insert(GRASP, _shifted(GRASP, rot_O=quarter_turn)).success
    assert not fixtures["rectangle"].insert(GRASP, _shifted(GRASP, rot_O=quarter_turn)).success
    # upside down: the rectangle's other end is the same box, the wrench's is a 14 mm handle (it fits a hole
    # made for the 36 mm head), the quarter cylinder's is its own footprint mirrored (it does not)
    flip = (np.pi, 0.0, 0.0)
    assert fixtures["rectangle"].insert(GRASP, _shifted(GRASP, rot_O=flip)).success
    assert fixtures["wrench"].insert(GRASP, _shifted(GRASP, rot_O=flip)).success
    assert not fixtures["quarter_cylinder"].insert(GRASP, _shifted(GRASP, rot_O=(0.0, np.pi, 0.0))).success


def test_bad_input_is_one_line():
    v, f = build_object("cylinder")
    with pytest.raises(ContactkitError, match="rest_estimate must be a finite 4x4 pose") as e:
        Fixture(v, f).insert(np.full((4, 4), np.nan), np.eye(4))
    assert "\n" not in str(e.value)
    with pytest.raises(ContactkitError, match="insertion config out of range"):
        Fixture(v, f, InsertionConfig(clearance_total_m=-1.0))
