"""Helpers for tests that need raw episodes: small metas and hand-made streams.

Everything is written with the official writers through RawEpisodeWriter, so
the readers are tested against real files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from contactkit.geometry.transforms import axis_angle_to_matrix, make_pose
from contactkit.sim.raw_writer import RawEpisodeWriter

T0 = 1_700_000_000_000_000_000
X_WS = make_pose(axis_angle_to_matrix([np.pi, 0.0, 0.0]) @ axis_angle_to_matrix([0.1, 0.2, 0.3]), [0.5, 0.1, 1.0])
X_EF = make_pose(axis_angle_to_matrix([0.0, 0.0, 0.5]), [0.0, 0.0, 0.03])
BIAS = np.array([1.0, -2.0, 3.0, 0.1, -0.2, 0.3])
X_WC = make_pose(axis_angle_to_matrix([-2.0, 0.0, 0.3]), [0.4, -0.7, 0.5])
X_EC = make_pose(axis_angle_to_matrix([0.0, 0.0, np.pi / 2]), [0.05, 0.0, 0.02])
K = [[50.0, 0.0, 16.0], [0.0, 50.0, 12.0], [0.0, 0.0, 1.0]]


def basic_meta(**overrides) -> dict:
    """A valid robot meta with scanner, F/T and a fixed + a wrist camera."""
    meta = {
        "kind": "robot",
        "task": "test",
        "tool": "spatula_a",
        "calibration": {
            "scanner": {"X_WS": X_WS, "units": "mm"},
            "ft": {"X_EF": X_EF, "bias": BIAS},
            "cameras": {
                "scene": {"K": K, "width": 32, "height": 24, "X_WC": X_WC},
                "wrist": {"K": K, "width": 32, "height": 24, "parent": "E", "X_EC": X_EC},
            },
        },
    }
    meta.update(overrides)
    return meta


def pose_at(k: int) -> np.ndarray:
    """A deterministic, varied X_WE for sample k."""
    return make_pose(axis_angle_to_matrix([0.01 * k, -0.02 * k, 0.03 * k + 0.1]), [0.4 + 0.001 * k, 0.01 * k, 0.2])


def wrench_at(k: int) -> np.ndarray:
    """A deterministic wrench (bias-free) for sample k."""
    return np.array([0.1 * k, -0.2 * k, 1.0 + 0.05 * k, 0.01 * k, 0.0, -0.01 * k])


def write_basic(w: RawEpisodeWriter, n: int = 20, dt_ns: int = 10_000_000) -> None:
    """Valid wrench (raw = truth + BIAS) and ee_pose streams, n samples each, dt apart."""
    for k in range(n):
        t = T0 + k * dt_ns
        w.wrench(t, wrench_at(k) + BIAS)
        w.ee_pose(t, pose_at(k))


def basic_episode(root: Path, episode_id: str = "ep_000000", n: int = 20, meta: dict | None = None, **kw) -> Path:
    """Write and close a minimal valid episode; returns its directory."""
    w = RawEpisodeWriter(root, episode_id, meta or basic_meta(), **kw)
    write_basic(w, n)
    return w.close()


def edit_yaml(episode_dir: Path, fn) -> None:
    """Apply fn(doc) -> None to episode.yaml in place (to make bad metas)."""
    path = Path(episode_dir) / "episode.yaml"
    doc = yaml.safe_load(path.read_text())
    fn(doc)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
