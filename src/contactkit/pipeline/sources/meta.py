"""``episode.yaml``: validation, defaults and calibration access (docs/raw-format.md).

:func:`load_episode_meta` is the one place that decides whether an episode's
description is usable. It returns a plain dict (JSON-safe, matrices as nested
lists) with every optional key filled, so the ingest stage can store it as the
episode group's ``episode`` attribute unchanged, and later stages never guess.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from contactkit.config import check_keys
from contactkit.errors import EpisodeError
from contactkit.pipeline.sources.limits import DEFAULT_BUDGET, ReadBudget, load_yaml, read_episode_bytes
from contactkit.geometry.transforms import is_rigid_transform

__all__ = [
    "SCHEMA_VERSION",
    "EPISODE_ID_RE",
    "DEFAULT_TOPICS",
    "OFFSET_KEYS",
    "load_episode_meta",
    "meta_pose",
    "time_offset_ns",
    "to_plain",
]

SCHEMA_VERSION = 1
EPISODE_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")
CAMERA_NAME_RE = re.compile(r"^[A-Za-z0-9_]+$")
GELSIGHT_SIDES = ("left", "right")

#: stream key -> default topic (the "ROS 2 log" table of docs/raw-format.md).
DEFAULT_TOPICS: dict[str, str] = {
    "wrench": "/ft/wrench",
    "ee_pose": "/robot/ee_pose",
    "ee_command": "/robot/ee_command",
    "joint_states": "/robot/joint_states",
    "grasped": "/gripper/grasped",
    "gripper_width": "/gripper/width",
    "ft_env_wrench": "/ft_env/wrench",
}

#: fixed ``time_offset_ns`` keys; ``camera_<name>`` keys are added per camera.
OFFSET_KEYS = ("ft", "ft_env", "robot", "gripper", "scanner", "gelsight")
#: ``object.mesh`` / ``environment.mesh``: a PLY file directly under ``meshes/`` (docs/raw-format.md, "Meshes").
MESH_PATH_RE = re.compile(r"^meshes/[A-Za-z0-9_-]+\.ply$")
NAME_RE = re.compile(r"^[A-Za-z0-9_-]+$")
#: where an ``object`` is held: ``plate`` (a fixture on the environment, the whole episode) or ``stand``.
OBJECT_FIXTURES = ("plate", "stand")

_IDENTITY = np.eye(4).tolist()


def _fail(msg: str) -> None:
    raise EpisodeError(f"episode.yaml: {msg}")


def _matrix(value: Any, where: str, shape: tuple[int, int]) -> list:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        _fail(f"{where} must be a {shape[0]}x{shape[1]} list of numbers")
    if m.shape != shape or not np.all(np.isfinite(m)):
        _fail(f"{where} must be a finite {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m.tolist()


def _pose(value: Any, where: str) -> list:
    m = _matrix(value, where, (4, 4))
    if not is_rigid_transform(np.asarray(m), atol=1e-4):
        _fail(f"{where} is not a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    return m


def _vector(value: Any, where: str, n: int | tuple[int, ...]) -> list:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        _fail(f"{where} must be a list of numbers")
    sizes = (n,) if isinstance(n, int) else n
    if v.ndim != 1 or v.shape[0] not in sizes or not np.all(np.isfinite(v)):
        _fail(f"{where} must be {' or '.join(map(str, sizes))} finite numbers")
    return v.tolist()


def _mapping(value: Any, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        _fail(f"{where} must be a mapping, got {type(value).__name__}")
    return value


def _positive_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        _fail(f"{where} must be a positive integer, got {value!r}")
    return value


def _text(doc: dict, key: str, required: bool = False) -> str:
    value = doc.get(key, None)
    if value is None:
        if required:
            _fail(f"{key} is required")
        return ""
    if not isinstance(value, str):
        _fail(f"{key} must be a string, got {value!r}")
    return value


def _camera(name: str, cam: Any) -> dict:
    where = f"calibration.cameras.{name}"
    if not CAMERA_NAME_RE.match(name):
        _fail(f"camera name {name!r} must match [A-Za-z0-9_]+")
    cam = _mapping(cam, where)
    for key in ("K", "width", "height"):
        if key not in cam:
            _fail(f"{where}.{key} is required")
    out = {
        "K": _matrix(cam["K"], f"{where}.K", (3, 3)),
        "D": _vector(cam.get("D", [0.0] * 5), f"{where}.D", (4, 5, 8, 12, 14)),
        "width": _positive_int(cam["width"], f"{where}.width"),
        "height": _positive_int(cam["height"], f"{where}.height"),
    }
    if "X_WC" in cam and ("parent" in cam or "X_EC" in cam):
        _fail(f"{where} has both X_WC (fixed) and parent/X_EC (mounted): keep one")
    if "X_WC" in cam:
        out["X_WC"] = _pose(cam["X_WC"], f"{where}.X_WC")
    elif "X_EC" in cam:
        parent = cam.get("parent", "E")
        if parent != "E":
            _fail(f"{where}.parent must be E (the end effector), got {parent!r}")
        out["parent"] = "E"
        out["X_EC"] = _pose(cam["X_EC"], f"{where}.X_EC")
    else:
        _fail(f"{where} needs X_WC (fixed camera) or parent: E with X_EC (wrist camera)")
    return out


def _calibration(cal: Any) -> dict:
    cal = _mapping(cal, "calibration")
    known = {"cameras", "scanner", "ft", "ft_env", "gelsight", "time_offset_ns"}
    check_keys(cal, known, what="episode.yaml: calibration", error=EpisodeError)

    cameras = {str(n): _camera(str(n), c) for n, c in _mapping(cal.get("cameras"), "calibration.cameras").items()}

    sc = _mapping(cal.get("scanner"), "calibration.scanner")
    scanner: dict[str, Any] = {"units": sc.get("units", "mm")}
    if scanner["units"] not in ("mm", "m"):
        _fail(f"calibration.scanner.units must be mm or m, got {scanner['units']!r}")
    if "X_WS" in sc:
        scanner["X_WS"] = _pose(sc["X_WS"], "calibration.scanner.X_WS")

    ft_in = _mapping(cal.get("ft"), "calibration.ft")
    ft: dict[str, Any] = {"bias": _vector(ft_in.get("bias", [0.0] * 6), "calibration.ft.bias", 6)}
    if "X_EF" in ft_in:
        ft["X_EF"] = _pose(ft_in["X_EF"], "calibration.ft.X_EF")

    ft_env = None
    if cal.get("ft_env") is not None:
        fe = _mapping(cal.get("ft_env"), "calibration.ft_env")
        check_keys(fe, {"X_WA", "bias"}, what="episode.yaml: calibration.ft_env", error=EpisodeError)
        if "X_WA" not in fe:
            _fail("calibration.ft_env.X_WA is required (the environment F/T sensor's pose in world)")
        ft_env = {"X_WA": _pose(fe["X_WA"], "calibration.ft_env.X_WA"),
                  "bias": _vector(fe.get("bias", [0.0] * 6), "calibration.ft_env.bias", 6)}

    gelsight = {}
    for side, g in _mapping(cal.get("gelsight"), "calibration.gelsight").items():
        if side not in GELSIGHT_SIDES:
            _fail(f"calibration.gelsight.{side}: side must be left or right")
        g = dict(_mapping(g, f"calibration.gelsight.{side}"))
        if "X_EG" in g:
            g["X_EG"] = _pose(g["X_EG"], f"calibration.gelsight.{side}.X_EG")
        gelsight[side] = g

    offsets_in = _mapping(cal.get("time_offset_ns"), "calibration.time_offset_ns")
    allowed = set(OFFSET_KEYS) | {f"camera_{n}" for n in cameras}
    offsets = {k: 0 for k in sorted(allowed)}
    for key, value in offsets_in.items():
        if key not in allowed:
            _fail(f"calibration.time_offset_ns.{key} is not a sensor (known: {sorted(allowed)})")
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(f"calibration.time_offset_ns.{key} must be an integer (ns), got {value!r}")
        offsets[key] = value
    out = {"cameras": cameras, "scanner": scanner, "ft": ft, "gelsight": gelsight, "time_offset_ns": offsets}
    if ft_env is not None:
        out["ft_env"] = ft_env
    return out


def _body(doc: dict, key: str, pose_key: str) -> dict | None:
    """``object`` / ``environment`` of a robot episode: name, mesh (meshes/<name>.ply) and pose."""
    if doc.get(key) is None:
        return None
    body = _mapping(doc[key], key)
    known = {"name", "mesh", pose_key} | ({"fixture"} if key == "object" else set())
    check_keys(body, known, what=f"episode.yaml: {key}", error=EpisodeError)
    for k in ("name", "mesh", pose_key):
        if k not in body:
            _fail(f"{key}.{k} is required")
    name, mesh = body["name"], body["mesh"]
    if not isinstance(name, str) or not NAME_RE.match(name):
        _fail(f"{key}.name must match [A-Za-z0-9_-]+, got {name!r}")
    if not isinstance(mesh, str) or not MESH_PATH_RE.match(mesh):
        _fail(f"{key}.mesh must be meshes/<name>.ply (name [A-Za-z0-9_-]+), got {mesh!r}")
    out = {"name": name, "mesh": mesh, pose_key: _pose(body[pose_key], f"{key}.{pose_key}")}
    if key == "object":
        fixture = body.get("fixture", "plate")
        if fixture not in OBJECT_FIXTURES:
            _fail(f"object.fixture must be one of {', '.join(OBJECT_FIXTURES)}, got {fixture!r}")
        out["fixture"] = fixture
    return out


def load_episode_meta(raw_dir: Path, budget: ReadBudget | None = None) -> dict:
    """Parse and validate ``<raw_dir>/episode.yaml``; fill the defaults.

    Returns a plain dict: ``schema_version``, ``episode_id``, ``kind``,
    ``task``, ``tool``, ``language``, ``calibration`` (``cameras``,
    ``scanner`` with ``units``, ``ft`` with ``bias``, ``ft_env`` with ``X_WA``
    and ``bias`` when given, ``gelsight``, ``time_offset_ns`` with every sensor
    key) and ``topics`` (every stream key, defaults filled); for ``kind: robot``
    also ``object`` (``name``, ``mesh``, ``X_WO``, ``fixture``) and
    ``environment`` (``name``, ``mesh``, ``X_WN``) when given. Extra top-level
    keys are kept as they are.
    The file is read as :func:`~contactkit.pipeline.sources.limits.load_yaml`
    reads inputs (regular file inside the episode, no anchors/aliases, capped
    size, nodes and depth; ``budget`` default: the default read budget).
    Raises EpisodeError naming the offending key.
    """
    raw_dir = Path(raw_dir)
    budget = budget or DEFAULT_BUDGET
    path = raw_dir / "episode.yaml"
    if not os.path.lexists(path):
        raise EpisodeError(f"{raw_dir.name}: episode.yaml is missing")
    data = read_episode_bytes(raw_dir, "episode.yaml", int(budget.max_yaml_kb * 1024), label="episode.yaml",
                              field="max_yaml_kb")
    doc = load_yaml(data, "episode.yaml", budget)
    if not isinstance(doc, dict):
        _fail("must be a mapping of keys")

    if doc.get("schema_version") != SCHEMA_VERSION:
        _fail(f"schema_version must be {SCHEMA_VERSION}, got {doc.get('schema_version')!r}")
    episode_id = _text(doc, "episode_id", required=True)
    if not EPISODE_ID_RE.match(episode_id):
        _fail(f"episode_id {episode_id!r} must match [A-Za-z0-9_-]+")
    if episode_id != raw_dir.name:
        _fail(f"episode_id {episode_id!r} does not match its directory name {raw_dir.name!r}")
    kind = _text(doc, "kind", required=True)

    topics_in = _mapping(doc.get("topics"), "topics")
    check_keys(topics_in, DEFAULT_TOPICS, what="episode.yaml: topics (stream keys)", error=EpisodeError)
    topics = dict(DEFAULT_TOPICS)
    for key, topic in topics_in.items():
        if not isinstance(topic, str) or not topic.startswith("/"):
            _fail(f"topics.{key} must be a topic name starting with /, got {topic!r}")
        topics[key] = topic

    out = dict(doc)
    out.update(
        {
            "schema_version": SCHEMA_VERSION,
            "episode_id": episode_id,
            "kind": kind,
            "task": _text(doc, "task"),
            "tool": _text(doc, "tool"),
            "language": _text(doc, "language"),
            "calibration": _calibration(doc.get("calibration")),
            "topics": topics,
        }
    )
    if kind == "robot":
        # The known geometry of chapter VI (docs/raw-format.md, "Meshes"); the FEM kinds keep their own `object`.
        for key, pose_key in (("object", "X_WO"), ("environment", "X_WN")):
            body = _body(doc, key, pose_key)
            if body is None:
                out.pop(key, None)
            else:
                out[key] = body
    _check_json_safe(out, "")
    return out


def _check_json_safe(obj: Any, where: str) -> None:
    # The parsed yaml becomes a zarr attribute (JSON): refuse what JSON cannot hold
    # (dates, NaN) here with a clear message rather than deep inside zarr.
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_json_safe(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _check_json_safe(v, f"{where}[{i}]")
    elif isinstance(obj, float) and not math.isfinite(obj):
        _fail(f"{where} is not finite")
    elif obj is not None and not isinstance(obj, (str, int, float, bool)):
        _fail(f"{where} has a value of type {type(obj).__name__}; use strings or numbers")


def meta_pose(meta: dict, *keys: str) -> np.ndarray | None:
    """A 4x4 float64 pose from the parsed meta, e.g. ``meta_pose(m, "calibration", "ft", "X_EF")``.

    Returns None when the key is absent.
    """
    node: Any = meta
    for key in keys:
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return np.asarray(node, dtype=np.float64)


def time_offset_ns(meta: dict, sensor: str) -> int:
    """The clock offset (ns) to add to ``sensor``'s stamps (0 when absent)."""
    return int(meta["calibration"]["time_offset_ns"].get(sensor, 0))


def to_plain(obj: Any) -> Any:
    """Numpy arrays/scalars inside ``obj`` as plain lists/numbers (YAML/JSON safe)."""
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_plain(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj
