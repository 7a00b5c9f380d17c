"""The push/pivot source of chapter V (thesis 5.4.1): real Drake FEM episodes on a tiny sponge.

One push and one pivot run through :func:`generate_push_episode_isolated` (27-vertex sponge, a few actions).
Checks: the files match docs/deformable-rigid.md (names, shapes, dtypes, finite); at every step at rest the
tool force, the table's vertex forces and gravity balance (2 % + 0.02 N); the block stays in its plane; the
pivot turns the block about its far bottom vertex; a toppled run and a Drake abort report their reasons;
bad settings are refused before Drake starts.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

pytest.importorskip("pydrake")

from contactkit.errors import ContactkitError, EpisodeError  # noqa: E402
from contactkit.sim.fem_push import (STEP_FIELDS, PushConfig, generate_push_episode, generate_push_episode_isolated,  # noqa: E402
                                     sample_push, simulate_push_isolated)

TINY = {"cells": 2, "shapes": ["rectangle"]}
# A tall, narrow block on a grippy table, so that the pivot turns it rather than sliding it.
PIVOT = {**TINY, "primitive": "pivot", "max_actions": 3, "friction_range": [0.75, 0.8],
         "height_range": [0.14, 0.15], "width_range": [0.05, 0.055]}
PUSH = {**TINY, "primitive": "push", "max_actions": 3}


def _tilt(X):
    return np.arctan2(X[..., 0, 2], X[..., 0, 0])


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    root = tmp_path_factory.mktemp("push_raw")
    out = {}
    for name, cfg in (("push", PUSH), ("pivot", PIVOT)):
        d = generate_push_episode_isolated(root / name, 0, 7, cfg, timeout_s=300)
        out[name] = (d, yaml.safe_load((d / "episode.yaml").read_text()), dict(np.load(d / "fem" / "steps.npz")))
    return out


@pytest.mark.parametrize("name", ["push", "pivot"])
def test_files_match_the_contract(episodes, name):
    d, meta, steps = episodes[name]
    assert sorted(p.name for p in d.iterdir()) == ["episode.yaml", "fem"]
    assert sorted(p.name for p in (d / "fem").iterdir()) == ["object.vtk", "sponge_nominal.vtk", "steps.npz"]
    assert not [p for p in d.parent.iterdir() if p.name.startswith(".tmp")]
    assert meta["kind"] == "fem_push" and meta["task"] == name and meta["policy"]["primitive"] == name
    obj = meta["object"]
    assert obj["shape"] == "rectangle" and obj["depth"] == 0.09 and 0.3 <= obj["mass"] <= 0.43
    assert 0.2 <= obj["friction"] <= 0.8 and meta["table"]["friction"] == obj["friction"]
    assert meta["material"] == {"youngs_modulus": 1.1e4, "poissons_ratio": 0.1, "mass_density": 30.0,
                                "stiffness_damping": 0.02, "tool_friction": 1.0}
    N = meta["simulator"]["actions"]
    assert 1 <= N <= 3 and set(steps) == set(STEP_FIELDS)
    sizes = {"S": N + 1, "N": N, "V": 27, "K": 8}
    for key, (dtype, shape) in STEP_FIELDS.items():
        a = steps[key]
        assert a.dtype == np.dtype(dtype), key
        assert a.shape == tuple(sizes.get(s, s) for s in shape), key
        if a.dtype.kind == "f":
            assert np.all(np.isfinite(a)), key
    assert np.all(np.diff(steps["t_ns"]) > 0)
    assert steps["tool_contact"][:-1].all()  # every step but a last one that lost contact
    text = (d / "fem" / "object.vtk").read_text()
    assert "POINTS 8 double" in text and "POLYGONS 6 30" in text
    if name == "pivot":
        assert meta["policy"]["pivot_vertex"] == 1 and meta["policy"]["d"] > 0
    else:
        assert meta["policy"]["pivot_vertex"] is None


@pytest.mark.parametrize("name", ["push", "pivot"])
def test_forces_balance_at_rest(episodes, name):
    _, meta, steps = episodes[name]
    rest = steps["at_rest"]
    # Step 0 and at least one step after an action are at rest (block and sponge under 5 mm/s).
    assert rest[0] and rest[1:].any(), (steps["block_speed"], steps["sponge_speed_max"])
    mg = meta["object"]["mass"] * 9.81
    for k in np.flatnonzero(rest):
        f_tool = steps["F_Bc_W"][k, :3]
        f_env = steps["f_env_W"][k]
        net = f_tool + f_env.sum(axis=0) + [0.0, 0.0, -mg]
        scale = max(np.linalg.norm(f_tool), np.linalg.norm(f_env.sum(axis=0)), mg)
        assert np.linalg.norm(net[[0, 2]]) <= 0.02 * scale + 0.02, (k, net)
        assert steps["balance_residual_N"][k] == pytest.approx(np.linalg.norm(net[[0, 2]]), abs=1e-9)
        # The tool pushes (+x) and the table holds the block up: the forces are the real ones, not zeros.
        assert f_tool[0] > 0.05 and f_env[:, 2].sum() > 0.5 * mg
        inactive = ~steps["env_active"][k]
        assert np.all(f_env[inactive] == 0)


@pytest.mark.parametrize("name", ["push", "pivot"])
def test_block_stays_in_its_plane(episodes, name):
    _, _, steps = episodes[name]
    X = steps["X_WB"]
    assert np.allclose(X[:, 1, 3], 0.0, atol=1e-9) and np.allclose(X[:, 1, 1], 1.0, atol=1e-9)
    # It rests on the table: its lowest vertex (or contact point) is within a sphere radius of the top.
    assert np.all(np.abs(steps["p_env_W"][:, :, 2].min(axis=1)) < 1e-3)
    # Commanded actions are planar: translation in E's x–z, rotation about E's y.
    a = steps["action_E"]
    assert np.allclose(a[:, [1, 3, 5]], 0.0, atol=1e-12)


def test_push_slides_and_pivot_turns(episodes):
    _, _, push = episodes["push"]
    _, _, pivot = episodes["pivot"]
    assert push["X_WB"][-1, 0, 3] - push["X_WB"][0, 0, 3] > 0.002 and abs(_tilt(push["X_WB"][-1])) < 0.01
    tilt = _tilt(pivot["X_WB"])
    assert tilt[-1] > math.radians(3) and np.all(np.diff(tilt) > 0)
    # Turning about the far bottom vertex (1, and 5 behind it): the near side's spheres lift off the table.
    assert pivot["env_active"][-1].tolist() == [False, True, False, False, False, True, False, False]


def test_toppled_run_reports_its_reason(tmp_path):
    cfg = PushConfig.from_mapping({**PIVOT, "max_tilt": 0.02})
    with pytest.raises(EpisodeError, match=r"push_00000: block toppled at step \d \(tilt [\d.]+ deg, max_tilt 1.1"):
        generate_push_episode_isolated(tmp_path, 0, 7, cfg, timeout_s=300)
    assert list(tmp_path.iterdir()) == []


def test_drake_abort_costs_that_episode_alone(tmp_path):
    # Built directly, the config skips validate(): Drake's own assertion aborts, in the forked child only.
    cfg = PushConfig(cells=2, poissons_ratio=0.6)
    with pytest.raises(ContactkitError, match="push_00000: .*poissons_ratio"):
        simulate_push_isolated(cfg, sample_push(cfg, 0, 0), tmp_path, timeout_s=120)


@pytest.mark.parametrize("override, message", [
    ({"poissons_ratio": 0.5}, "poissons_ratio must lie in"),
    ({"mass_range": [0.0, 0.4]}, "mass_range must be"),
    ({"friction_range": [0.5, 0.2]}, "friction_range must be"),
    ({"youngs_modulus": -1.0}, "youngs_modulus must be > 0"),
    ({"shapes": ["hexagon"]}, "shapes must be"),
    ({"primitive": "shove"}, "primitive must be"),
    ({"speed": 0.0}, "speed must be > 0"),
    ({"noise": [-1e-3, 0.0]}, "noise must be"),
    ({"gripper": 1}, "unknown keys"),
])
def test_bad_settings_refused_before_drake(tmp_path, override, message):
    with pytest.raises(ContactkitError, match=message) as err:
        generate_push_episode(tmp_path, 0, 0, override)
    assert "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ContactkitError, match=message):
        generate_push_episode(tmp_path, 0, 0, PushConfig(**{**{"cells": 2}, **override})
                              if "gripper" not in override else override)


def test_free_body_option_balances_in_3d(tmp_path):
    d = generate_push_episode(tmp_path, 0, 7, {**PUSH, "planar": False, "max_actions": 1})
    meta = yaml.safe_load((d / "episode.yaml").read_text())
    steps = np.load(d / "fem" / "steps.npz")
    assert meta["simulator"]["block_joint"] == "free"
    X = steps["X_WB"]
    assert np.all(np.abs(X[:, 1, 3]) < 2e-3)  # drifts out of plane a little, not away
    mg = meta["object"]["mass"] * 9.81
    for k in np.flatnonzero(steps["at_rest"]):
        net = steps["F_Bc_W"][k, :3] + steps["f_env_W"][k].sum(axis=0) + [0.0, 0.0, -mg]
        assert np.linalg.norm(net) <= 0.02 * mg + 0.02
        assert steps["balance_residual_N"][k] == pytest.approx(np.linalg.norm(net), abs=1e-9)
    assert steps["at_rest"][0]
