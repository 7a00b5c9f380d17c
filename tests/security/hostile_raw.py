"""Hostile raw episodes: each function turns one good raw episode into one attack.

Every generator takes the directory of a *good* episode made by the usual
helpers (``helpers_raw.basic_episode``, ``contactkit.sim.synth_raw.synth_raw``,
or a ``kind: fem_press`` episode from :func:`press_episode` for
:func:`vtk_cells_bomb`), changes it in place and returns the path of the
hostile file (or link) it wrote. Everything else of the episode stays valid, so
the attack is the only reason ingest can have to quarantine it.

Files are written with their official libraries (``mcap`` / ``mcap_ros2``,
``plyfile``, OpenCV, PyYAML's emitter for the good part of ``episode.yaml``);
only the lie itself is written by hand, the way an attacker would.

The pipeline-level test builds a raw folder of good episodes plus one episode
of each kind in :data:`ROBOT_KINDS` (robot episodes) and :func:`vtk_cells_bomb`
(a FEM press) and checks that the good ones complete and the others are
quarantined.
"""

from __future__ import annotations

import io
import os
import shutil
from pathlib import Path

import numpy as np

__all__ = [
    "yaml_bomb",
    "vtk_cells_bomb",
    "big_csv",
    "fifo_in_episode",
    "symlink_out_of_episode",
    "lying_cloud_header",
    "lying_image_header",
    "lying_ply_count",
    "ROBOT_KINDS",
    "press_episode",
    "finishes",
]

T_HOSTILE = 1_600_000_000_000_000_000  # a stamp before any helper's first sample (they start at 1.7e18)


# --------------------------------------------------------------------------- episode.yaml


def yaml_bomb(ep: Path, levels: int = 9, width: int = 9) -> Path:
    """Append a "billion laughs" block to ``episode.yaml`` (about 1-2 KB in all).

    The episode's own keys stay valid; an extra top-level key ``lab_notes``
    holds ``levels`` anchored lists, each made of ``width`` aliases of the one
    before, so the expanded document has ``width ** levels`` (9**9, 387 M)
    strings. PyYAML's ``safe_load`` shares the aliased objects, so the load
    itself is quick; everything that then walks the tree (validation, the
    JSON of the store's attributes) never finishes. A safe reader must refuse
    the anchors/aliases (or cap nodes) before expanding anything.
    """
    path = Path(ep) / "episode.yaml"
    lines = ["lab_notes:", '  l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels):
        lines.append(f"  l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * width) + "]")
    text = path.read_text().rstrip("\n") + "\n" + "\n".join(lines) + "\n"
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- FEM VTK


def vtk_cells_bomb(ep: Path, name: str = "sponge_nominal.vtk", declared: int = 1_000_000_000_000) -> Path:
    """Rewrite ``fem/<name>`` of a ``kind: fem_press`` episode so its cell section
    reads ``CELLS 1000000000000 1`` followed by the single value ``-1``.

    The POINTS section before it is kept. A cell of ``-1`` vertices moves the
    parser's cursor by zero, so a reader that trusts the declared count loops
    ``declared`` times appending empty cells (unbounded time and memory). A
    safe reader checks the count against the values present (1 here) and the
    budget, and each cell size against the values left.
    """
    path = Path(ep) / "fem" / name
    text = path.read_text()
    head = text.split("\nCELLS ", 1)[0]
    path.write_text(head + f"\nCELLS {declared} 1\n-1\n")
    return path


# --------------------------------------------------------------------------- GelSight CSV


def _tiny_video(path: Path, frames: int = 3) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    video = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (32, 24))
    if not video.isOpened():  # pragma: no cover - depends on the OpenCV build
        raise RuntimeError("OpenCV cannot open an mp4v writer")
    for i in range(frames):
        video.write(np.full((24, 32, 3), 40 * i, np.uint8))
    video.release()


def big_csv(ep: Path, mb: float = 46.0, side: str = "left") -> Path:
    """Write ``gelsight/<side>.csv`` of about ``mb`` MB of well-formed rows.

    Rows are ``frame,t_ns`` numbered from 0 with increasing stamps (about 28
    bytes a row: 46 MB is ~1.7 M rows, more than the default ``max_csv_rows``).
    When the episode has no ``gelsight/<side>.mp4`` a 3-frame mp4v video is
    written beside it (so ingest reaches the CSV). The old reader held every
    row as a list of Python strings (~16x the file: 46 MB took ~740 MB); a
    safe reader streams it in memory proportional to its content and stops at
    the row cap. Writing 46 MB takes about a second.
    """
    folder = Path(ep) / "gelsight"
    video = folder / f"{side}.mp4"
    if not video.exists():
        _tiny_video(video)
    path = folder / f"{side}.csv"
    target = int(mb * 1e6)
    block = 100_000
    written = 0
    frame = 0
    with open(path, "w", newline="") as f:
        f.write("frame,t_ns\n")
        while written < target:
            idx = np.arange(frame, frame + block, dtype=np.int64)
            chunk = "".join(f"{i},{1_700_000_000_000_000_000 + 40_000_000 * i}\n" for i in idx.tolist())
            f.write(chunk)
            written += len(chunk)
            frame += block
    return path


# --------------------------------------------------------------------------- special files


def _first_scan_or_log(ep: Path) -> str:
    scans = sorted((ep / "scans").glob("*.ply")) if (ep / "scans").is_dir() else []
    return f"scans/{scans[0].name}" if scans else f"scans/{T_HOSTILE}.ply"


def fifo_in_episode(ep: Path, rel: str | None = None) -> Path:
    """Put a FIFO (named pipe) where the reader will open a file.

    rel: the path inside the episode (default: the first scan, or a new
    ``scans/<t>.ply``; also good: ``gelsight/left.mp4``, ``gelsight/left.csv``,
    ``episode.yaml``, ``log.mcap``, ``fem/terrain.vtk``). A file already there
    is removed. Nothing ever writes to the FIFO, so a reader that ``open()``s
    it blocks forever; a safe reader checks the file type with ``lstat``
    first and refuses it.
    """
    ep = Path(ep)
    rel = rel or _first_scan_or_log(ep)
    path = ep / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() or path.is_symlink():
        path.unlink()
    os.mkfifo(path)
    return path


def symlink_out_of_episode(ep: Path, rel: str | None = None, target: Path | None = None) -> Path:
    """Replace ``rel`` inside the episode by a symlink to a file outside it.

    rel: default ``episode.yaml``; also e.g. ``log.mcap`` or a scan.
    target: default: the file that was at ``rel`` moved to
    ``<episode's parent's parent>/outside_<episode_id>/`` (so the link points
    at a perfectly valid file outside the raw folder, and following it would
    ingest the episode as if nothing were wrong); when ``rel`` did not exist,
    ``/etc/hostname``. A reader that follows the
    link reads data the episode does not own; a safe reader resolves the path
    and refuses anything that leaves the episode directory.
    """
    ep = Path(ep)
    rel = rel or "episode.yaml"
    path = ep / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    if target is None:
        if path.is_file() and not path.is_symlink():
            outside = ep.parent.parent / f"outside_{ep.name}"
            outside.mkdir(parents=True, exist_ok=True)
            target = outside / path.name
            shutil.move(str(path), str(target))
        else:
            target = Path("/etc/hostname")
    if path.exists() or path.is_symlink():
        path.unlink()
    os.symlink(Path(target).resolve(), path)
    return path


# --------------------------------------------------------------------------- MCAP messages


def _encode_ros2(datatype: str, msg: dict) -> tuple[bytes, bytes]:
    """(schema text, CDR bytes) of one message, encoded by mcap_ros2's own writer."""
    from mcap.reader import make_reader
    from mcap_ros2.writer import Writer

    from contactkit.sim.ros2_msgs import msgdef

    buf = io.BytesIO()
    w = Writer(buf)
    schema = w.register_msgdef(datatype, msgdef(datatype))
    w.write_message("/tmp", schema, msg, log_time=0, publish_time=0)
    w.finish()
    buf.seek(0)
    for sch, _, message in make_reader(buf).iter_messages():
        return sch.data, message.data
    raise RuntimeError("mcap_ros2 wrote no message")  # pragma: no cover


def _prepend_message(ep: Path, topic: str, datatype: str, msg: dict) -> Path:
    """Rewrite ``log.mcap`` with one extra message on ``topic``, first in the file.

    The old messages are copied record for record (same schemas, channels,
    bytes and times) with the ``mcap`` library's writer.
    """
    from mcap.reader import make_reader
    from mcap.writer import Writer

    ep = Path(ep)
    path = ep / "log.mcap"
    schema_text, data = _encode_ros2(datatype, msg)
    tmp = path.with_name("log.mcap.tmp")
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        reader = make_reader(src)
        w = Writer(dst)
        w.start(profile="ros2", library="hostile_raw")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        by_name: dict[str, int] = {}

        def schema_id(name: str, encoding: str, text: bytes, key) -> int:
            if key not in schemas:
                schemas[key] = w.register_schema(name, encoding, text)
                by_name.setdefault(name, schemas[key])
            return schemas[key]

        hostile_schema = schema_id(datatype, "ros2msg", schema_text, ("hostile", datatype))
        hostile_channel = w.register_channel(topic, "cdr", hostile_schema)
        w.add_message(hostile_channel, log_time=T_HOSTILE, data=data, publish_time=T_HOSTILE)
        for sch, ch, message in reader.iter_messages(log_time_order=False):
            if ch.id not in channels:
                sid = schema_id(sch.name, sch.encoding, sch.data, sch.id) if sch is not None else 0
                if ch.topic == topic:
                    channels[ch.id] = hostile_channel
                else:
                    channels[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
            w.add_message(channels[ch.id], log_time=message.log_time, data=message.data,
                          publish_time=message.publish_time, sequence=message.sequence)
        w.finish()
    os.replace(tmp, path)
    return path


def _header(t_ns: int, frame: str) -> dict:
    return {"stamp": {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}, "frame_id": frame}


def lying_cloud_header(ep: Path, camera: str = "scene", height: int = 1 << 30, width: int = 4,
                       point_step: int = 12, row_step: int = 0, data_bytes: int = 48) -> Path:
    """Add a ``/camera/<camera>/points`` PointCloud2 whose header lies, first in ``log.mcap``.

    It declares ``height=2**30`` rows of ``width=4`` points (4 G points) with
    ``point_step=12`` but ``row_step=0`` and carries 48 bytes. The old decoder
    checked ``(height-1)*row_step + width*point_step`` (= 48) against the
    bytes, then allocated the declared 4 G points (48 GB). A safe decoder requires
    ``point_step`` to hold the x, y, z fields, ``row_step >= width*point_step``,
    ``len(data) >= height*row_step`` and ``height*width <= max_points``.
    ``camera`` must have a ``calibration.cameras`` entry (the helpers' metas
    have ``scene``, a fixed camera). The other arguments make other lies
    (e.g. ``height=1000, row_step=0``: within ``max_points`` but rows that
    overlap; ``point_step=0``; ``width=1000, row_step=12000``: rows past the data).
    """
    msg = {
        "header": _header(T_HOSTILE, camera),
        "height": height,
        "width": width,
        "fields": [{"name": c, "offset": 4 * i, "datatype": 7, "count": 1} for i, c in enumerate("xyz")],
        "is_bigendian": False,
        "point_step": point_step,
        "row_step": row_step,
        "data": bytes(data_bytes),
        "is_dense": True,
    }
    return _prepend_message(ep, f"/camera/{camera}/points", "sensor_msgs/msg/PointCloud2", msg)


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose IHDR declares width x height RGB and whose IDAT holds one short row."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" + bytes(30))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def lying_image_header(ep: Path, camera: str = "scene", compressed: bool = False) -> Path:
    """Add a camera image whose declared size exceeds its bytes, first in ``log.mcap``.

    compressed=False: a ``/camera/<camera>/image`` ``sensor_msgs/Image``
    (rgb8) declaring 65536 x 65536 pixels with ``step = 3*width`` and 300
    bytes of data. compressed=True: a ``/camera/<camera>/image/compressed``
    PNG whose IHDR declares 30000 x 30000 RGB (2.7 GB decoded) with one short
    row of pixel data; OpenCV allocates the declared image before it finds
    the data missing. A safe decoder checks ``height*step`` against the bytes
    and the declared pixels against ``max_image_pixels`` before decoding.
    Use it on an episode whose camera has no other source on that topic
    kind (``basic_episode`` has none).
    """
    if compressed:
        msg = {"header": _header(T_HOSTILE, camera), "format": "png", "data": _png_header_only(30000, 30000)}
        return _prepend_message(ep, f"/camera/{camera}/image/compressed", "sensor_msgs/msg/CompressedImage", msg)
    msg = {"header": _header(T_HOSTILE, camera), "height": 1 << 16, "width": 1 << 16, "encoding": "rgb8",
           "is_bigendian": 0, "step": 3 << 16, "data": bytes(300)}
    return _prepend_message(ep, f"/camera/{camera}/image", "sensor_msgs/msg/Image", msg)


# --------------------------------------------------------------------------- PLY


def lying_ply_count(ep: Path, declared: int = 1_000_000_000, binary: bool = False) -> Path:
    """Write ``scans/<t>.ply``, 100 real vertices, whose header declares ``declared`` vertices.

    The file is written by ``plyfile`` (x, y, z float, millimetres, a 0.2 m
    wide patch, so it is a valid scan for the helpers' ``X_WS``) and then its
    ``element vertex 100`` line is changed. plyfile allocates the declared
    count before reading (12 GB for 1e9 ASCII vertices); a safe reader
    compares the declared count times the smallest size of a vertex with the
    bytes after the header, and with ``max_points``, first.
    """
    from plyfile import PlyData, PlyElement

    ep = Path(ep)
    (ep / "scans").mkdir(exist_ok=True)
    path = ep / "scans" / f"{T_HOSTILE + 1}.ply"
    rng = np.random.default_rng(0)
    v = np.empty(100, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    xyz = rng.uniform(-100.0, 100.0, (100, 3))
    for i, c in enumerate("xyz"):
        v[c] = xyz[:, i]
    PlyData([PlyElement.describe(v, "vertex")], text=not binary).write(str(path))
    data = path.read_bytes()
    head, sep, body = data.partition(b"end_header\n")
    head = head.replace(b"element vertex 100\n", f"element vertex {declared}\n".encode())
    path.write_bytes(head + sep + body)
    return path


#: The kinds that apply to a robot episode (``basic_episode`` / ``synth_raw``), by name.
ROBOT_KINDS = {
    "yaml_bomb": yaml_bomb,
    "big_csv": big_csv,
    "fifo_in_episode": fifo_in_episode,
    "symlink_out_of_episode": symlink_out_of_episode,
    "lying_cloud_header": lying_cloud_header,
    "lying_image_header": lying_image_header,
    "lying_ply_count": lying_ply_count,
}


# --------------------------------------------------------------------------- test helpers


def press_episode(root: Path) -> Path:
    """A valid ``kind: fem_press`` episode under ``root`` without Drake: the nominal mesh carried rigidly to
    the final wrist pose (as tests/ndcf/test_ndcf_ingest.py)."""
    from contactkit.sim.fem_mesh import cube_tet_mesh
    from contactkit.sim.fem_press import PressConfig, PressResult, sample_press, write_press_episode

    cfg = PressConfig(cells=2)
    spec = sample_press(cfg, "box", seed=0, index=0)
    X_WE = spec.X_WE0.copy()
    X_WE[2, 3] -= spec.gap + spec.depth
    v_E, _ = cube_tet_mesh(cfg.sponge_size, cfg.cells, center=(0, 0, cfg.sponge_size / 2))
    contact = {"vertices": np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0.0]]), "polygons": [[0, 1, 2]],
               "F_Ac_W": np.array([0, 0, 2.0, 0, 0, 0]), "p_WC": np.zeros(3), "area": 5e-5}
    res = PressResult(vertices_W=v_E @ X_WE[:3, :3].T + X_WE[:3, 3], vertex_speed=np.zeros(len(v_E)), X_WE=X_WE,
                      w_E=np.array([0.0, 0.0, -2.0, 0.0, 0.0, 0.0]), contacts=[contact], t_rest=0.5, wall_s=0.0,
                      steps=50, wrist_tracking_error=0.0)
    return write_press_episode(root, cfg, spec, res)


def finishes(fn, timeout: float = 120.0) -> dict:
    """Run ``fn`` in a thread: ``{"value"}`` or ``{"error"}``; the test fails (rather than hangs) if it blocks."""
    import threading

    box: dict = {}

    def run():
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - the test inspects it
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), "the reader blocked"
    return box
