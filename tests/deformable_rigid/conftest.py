"""Shared fixture of the deformable_rigid tests: three real Drake pushes (fem_push's smallest settings), four
hostile copies of one of them, and one run of the deformable_rigid job over all seven."""

from __future__ import annotations

import io
import shutil
import zipfile

import numpy as np
import pytest
import yaml

TINY = {"cells": 2, "max_actions": 5}
EPISODES = (
    (0, {**TINY, "shapes": ["rectangle"], "primitive": "push"}),
    # a tall, narrow block on a grippy table: the pivot turns it, one bottom vertex lifts off
    (1, {**TINY, "shapes": ["rectangle"], "primitive": "pivot", "friction_range": [0.75, 0.8],
         "height_range": [0.14, 0.15], "width_range": [0.05, 0.055]}),
    (2, {**TINY, "shapes": ["triangle"], "primitive": "push"}),
)
HOSTILE = ("push_90000", "push_90001", "push_90002", "push_90003")


def _copy(src, raw, name):
    d = raw / name
    shutil.copytree(src, d)
    meta = yaml.safe_load((d / "episode.yaml").read_text())
    meta["episode_id"] = name
    (d / "episode.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return d


def _rewrite(npz, replace):
    """Rewrite ``npz`` (stored members) with the member bytes ``replace`` gives for some names."""
    with zipfile.ZipFile(npz) as zf:
        members = {i.filename: zf.read(i) for i in zf.infolist()}
    members.update(replace(members))
    with zipfile.ZipFile(npz, "w", zipfile.ZIP_STORED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)


def make_hostile(good, raw):
    """Four copies of ``good``, each with one hostile steps.npz; returns {episode: what is wrong}."""
    # 1: a member whose header declares 100 more rows than its bytes hold
    d = _copy(good, raw, HOSTILE[0])

    def longer(m):
        arr = np.load(io.BytesIO(m["X_WB.npy"]), allow_pickle=False)
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, {"descr": np.lib.format.dtype_to_descr(arr.dtype),
                                                   "fortran_order": False, "shape": (len(arr) + 100, 4, 4)})
        return {"X_WB.npy": buf.getvalue() + arr.tobytes()}

    _rewrite(d / "fem" / "steps.npz", longer)
    # 2: a pickled (object) member
    d = _copy(good, raw, HOSTILE[1])

    def pickled(m):
        buf = io.BytesIO()
        np.save(buf, np.array([{"boom": 1}] * 6, dtype=object), allow_pickle=True)
        return {"area.npy": buf.getvalue()}

    _rewrite(d / "fem" / "steps.npz", pickled)
    # 3: steps.npz a symlink leaving the episode
    d = _copy(good, raw, HOSTILE[2])
    outside = raw.parent / "outside_steps.npz"
    shutil.copy(d / "fem" / "steps.npz", outside)
    (d / "fem" / "steps.npz").unlink()
    (d / "fem" / "steps.npz").symlink_to(outside)
    # 4: truncated to half its bytes
    d = _copy(good, raw, HOSTILE[3])
    data = (d / "fem" / "steps.npz").read_bytes()
    (d / "fem" / "steps.npz").write_bytes(data[: len(data) // 2])
    return {HOSTILE[0]: "declared size", HOSTILE[1]: "pickle", HOSTILE[2]: "symlink", HOSTILE[3]: "truncated"}


@pytest.fixture(scope="session")
def dr_job(tmp_path_factory):
    """(raw, out, first report, second report, hostile episode ids): 3 good pushes + 4 hostile copies, the job run twice."""
    pytest.importorskip("pydrake")
    pytest.importorskip("open3d")
    from contactkit.pipeline import jobs
    from contactkit.sim.fem_push import generate_push_episode_isolated

    root = tmp_path_factory.mktemp("dr")
    raw, out = root / "raw", root / "out"
    good = [generate_push_episode_isolated(raw, i, 7, cfg, timeout_s=300) for i, cfg in EPISODES]
    hostile = make_hostile(good[0], raw)
    args = [f"raw={raw}", f"out={out}", "workers=0", "+samples.split.holdout.test_unseen=[triangle]",
            "dr_label.params.camera_size=[64,48]", "samples.n_points=128"]
    first = jobs.run("deformable_rigid", args)
    second = jobs.run("deformable_rigid", args)
    return raw, out, first, second, tuple(hostile)
