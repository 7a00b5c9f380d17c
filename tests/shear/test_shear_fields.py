"""Shear fields (thesis 7.3.1.1): pooling, base resets, and accuracy on generated noisy videos."""

from __future__ import annotations

import numpy as np
import pytest

from contactkit.errors import ContactkitError, EpisodeError
from contactkit.pipeline.shear import (
    ShearConfig,
    base_indices,
    cell_edges,
    compute_shear,
    grasp_state_at,
    parse_grid,
    pool_grid,
)
from contactkit.pipeline.sources.gelsight import iter_video_frames, read_frame_times
from contactkit.sim.gelsight_render import FieldParams, displacement, inverse_rest_positions, pixel_grid, pool_mean
from shear_helpers import make_raw


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    """One generated episode: grasp, carry, set down, release, re-grasp (2 s, 50 frames per sensor)."""
    root = tmp_path_factory.mktemp("raw")
    (ep,) = make_raw(root, episodes=1, seed=3, duration_s=2.0)
    return ep


def _shear(ep, side, method, reset=True):
    truth = np.load(ep / "truth" / f"gelsight_{side}.npz")
    t = read_frame_times(ep / "gelsight" / f"{side}.csv")
    res = compute_shear(iter_video_frames(ep / "gelsight" / f"{side}.mp4"), t, truth["t"], truth["grasped"],
                        ShearConfig(method=method, reset_on_grasp_change=reset))
    return res, truth


def test_pool_grid_matches_a_loop_over_cells():
    rng = np.random.default_rng(0)
    flow = rng.normal(size=(240, 320, 2))
    for grid in [(13, 18), (7, 5), (240, 320)]:
        np.testing.assert_allclose(pool_grid(flow, grid), pool_mean(flow, grid), atol=1e-5)
    np.testing.assert_array_equal(cell_edges(240, 13), np.round(np.linspace(0, 240, 14)).astype(int))
    with pytest.raises(ContactkitError):
        pool_grid(flow[:5], (13, 18))


def test_grasp_state_and_base_resets():
    t = np.arange(10) * 10
    # events at 25 (grasp) and 65 (release); frames before the first event take its state
    states = grasp_state_at(t, np.array([5, 25, 65]), np.array([False, True, False]))
    np.testing.assert_array_equal(states, [0, 0, 0, 1, 1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(base_indices(states), [0, 0, 0, 3, 3, 3, 3, 7, 7, 7])
    np.testing.assert_array_equal(base_indices(states, reset=False), np.zeros(10))
    assert not grasp_state_at(t, None, None).any()
    assert parse_grid("13x18") == (13, 18)
    with pytest.raises(ContactkitError):
        parse_grid("13-18")
    with pytest.raises(ContactkitError):
        ShearConfig(method="lucas")


def test_renderer_inverse_is_exact():
    p = FieldParams(t=(1.5, -2.0), theta=0.02, c=(150, 110), s=(3.0, 4.0), a=1.4, c_i=(140, 120))
    q = pixel_grid(320, 240)
    rest = inverse_rest_positions(p, q)
    np.testing.assert_allclose(rest + displacement(p, rest), q, atol=1e-4)


def test_farneback_accuracy_on_noisy_mp4(episode):
    """Done-when: mean end-point error of the pooled field < 0.2 px (Farneback); DIS reported beside it."""
    errors = {}
    for method in ("farneback", "dis"):
        per_side = []
        for side in ("left", "right"):
            res, truth = _shear(episode, side, method)
            np.testing.assert_array_equal(res.base_index, truth["base_index"])
            epe = np.linalg.norm(res.shear - truth["shear"], axis=-1)
            per_side.append(epe.mean())
        errors[method] = float(np.mean(per_side))
    # The field is not trivially small: a zero prediction would fail the bound.
    _, truth = _shear(episode, "left", "dis")
    assert np.linalg.norm(truth["shear"], axis=-1).max() > 3.0
    assert errors["farneback"] < 0.2, errors
    assert errors["dis"] < 0.4, errors


def test_regrasp_resets_the_base(episode):
    """Done-when: after each re-grasp the shear matches the truth relative to the re-grasp frame (< 0.2 px)."""
    res, truth = _shear(episode, "left", "farneback")
    resets = np.unique(truth["base_index"])
    assert len(resets) >= 4  # start, grasp, release, re-grasp
    grasps = [r for r in resets if truth["grasped"][r]]
    assert len(grasps) == 2
    for r in grasps:
        seg = np.flatnonzero(truth["base_index"] == r)
        epe = np.linalg.norm(res.shear[seg] - truth["shear"][seg], axis=-1).mean(axis=(1, 2))
        assert epe.max() < 0.2, (r, epe)
        np.testing.assert_allclose(res.shear[r], 0.0)  # the re-grasp frame is its own base
    # Without resets the grasp indentation stays in the field: far from the truth.
    no_reset, _ = _shear(episode, "left", "farneback", reset=False)
    seg = np.flatnonzero(truth["base_index"] == grasps[-1])
    assert np.linalg.norm(no_reset.shear[seg] - truth["shear"][seg], axis=-1).mean() > 0.3


def test_length_mismatch_is_an_episode_error(episode):
    t = read_frame_times(episode / "gelsight" / "left.csv")
    with pytest.raises(EpisodeError, match="more frames than frame times"):
        compute_shear(iter_video_frames(episode / "gelsight" / "left.mp4"), t[:-1], None, None)
