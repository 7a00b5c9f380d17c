"""What every raw reader relies on: the read budget, safe file opening, safe YAML.

Raw episodes come from outside (a lab, a collaborator's disk, a download), so
the readers treat them as hostile (issue 26):

- :class:`ReadBudget` bounds every size an input can declare (points, pixels,
  cells, CSV rows, bytes of one file or one log record). A reader compares a
  declared size with the bytes actually present and with the budget *before*
  it allocates anything.
- :func:`check_regular` / :func:`open_episode_file`: only regular files inside
  the episode directory are read. FIFOs, devices and sockets are refused
  before ``open`` (nothing blocks), and so is a symlink whose target leaves
  the episode.
- :func:`load_yaml`: the one YAML loader for input files (``episode.yaml``,
  rosbag2 ``metadata.yaml``, command-line values). It refuses anchors and
  aliases (no "billion laughs") and caps the number of nodes and the nesting
  depth.

Every violation is an :class:`~contactkit.errors.EpisodeError` with a one-line
reason naming the file. This module imports nothing of the other readers.
"""

from __future__ import annotations

import os
import stat
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from contactkit.config import check_keys, sha256_fileobj
from contactkit.errors import ContactkitError, EpisodeError

__all__ = ["ReadBudget", "DEFAULT_BUDGET", "check_regular", "check_dir", "open_episode_file", "episode_rel",
           "read_episode_bytes", "load_yaml"]


@dataclass(frozen=True)
class ReadBudget:
    """Limits on what one raw input may make a reader allocate (docs/raw-format.md, "Limits").

    The defaults leave several times the largest real lab data: a Photoneo
    scan is 2-5 M points, an hour of GelSight at 60 Hz 216 k frames, a FEM
    press a few thousand tets.
    """

    #: any raw file read whole or parsed (PLY, VTK, JSON, CSV, YAML); MCAP logs are
    #: streamed and exempt (their records are bounded by ``max_record_mb``)
    max_file_mb: float = 2048.0
    #: episode.yaml / metadata.yaml / a command-line value
    max_yaml_kb: float = 1024.0
    max_yaml_nodes: int = 200_000
    max_yaml_depth: int = 64
    #: points in one scan or one PointCloud2 message
    max_points: int = 20_000_000
    #: pixels in one image message (raw or compressed)
    max_image_pixels: int = 50_000_000
    #: points or cells of one VTK mesh, and vertices of one cell / polygon
    max_cells: int = 20_000_000
    max_cell_size: int = 64
    #: rows of one GelSight CSV (frames of its video)
    max_csv_rows: int = 1_000_000
    #: one MCAP record (a chunk, a message, a summary record) or one row of a rosbag2 .db3
    max_record_mb: float = 1024.0

    @classmethod
    def from_config(cls, config: "dict | ReadBudget | None") -> "ReadBudget":
        """A budget from a mapping of overrides (unknown keys and non-positive values are errors)."""
        if isinstance(config, ReadBudget):
            return config
        config = dict(config or {})
        known = {f.name: f for f in fields(cls)}
        check_keys(config, known, what="read budget")
        for key, value in config.items():
            want_int = known[key].type in (int, "int")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 \
                    or (want_int and int(value) != value):
                raise ContactkitError(f"read budget {key} must be a positive {'integer' if want_int else 'number'}, "
                                      f"got {value!r}")
            config[key] = int(value) if want_int else float(value)
        return cls(**config)

    def as_dict(self) -> dict:
        return asdict(self)

    @property
    def max_file_bytes(self) -> int:
        return int(self.max_file_mb * (1 << 20))

    @property
    def max_record_bytes(self) -> int:
        return int(self.max_record_mb * (1 << 20))


DEFAULT_BUDGET = ReadBudget()

_KINDS = {stat.S_IFIFO: "a FIFO", stat.S_IFCHR: "a character device", stat.S_IFBLK: "a block device",
          stat.S_IFSOCK: "a socket", stat.S_IFDIR: "a directory"}


def _label(path: Path, root: Path | None, label: str | None) -> str:
    if label:
        return label
    if root is not None:
        try:
            return Path(os.path.abspath(path)).relative_to(os.path.abspath(root)).as_posix()
        except ValueError:
            pass
    return str(path)


def _size(n: float) -> str:
    if n < 1024:
        return f"{n:.0f} B"
    if n < 1 << 20:
        return f"{n / 1024:.1f} KiB"
    return f"{n / (1 << 20):.1f} MiB"


def _inside(real: str, root: Path) -> bool:
    real_root = os.path.realpath(root)
    return real == real_root or real.startswith(real_root.rstrip(os.sep) + os.sep)


def check_regular(path: Path, root: Path | None = None, label: str | None = None,
                  max_bytes: int | None = None, field: str = "max_file_mb") -> Path:
    """The resolved path of ``path`` when it is a regular file (inside ``root`` when given).

    Nothing is opened: FIFOs, devices, sockets and directories are refused by
    their ``stat``; a path whose symlinks lead outside ``root`` is refused as
    well (links that stay inside are fine). max_bytes: refuse larger files
    (``field``: the budget field named in the error).
    Raises EpisodeError naming ``label`` (default: the path relative to root).
    """
    path = Path(path)
    name = _label(path, root, label)
    real = os.path.realpath(path)
    if root is not None and not _inside(real, Path(root)):
        raise EpisodeError(f"{name}: a symlink leads outside the episode directory; refusing to read it")
    try:
        st = os.stat(real)
    except FileNotFoundError as exc:
        raise EpisodeError(f"{name}: missing") from exc
    except OSError as exc:
        raise EpisodeError(f"{name}: cannot stat ({exc.strerror or exc})") from exc
    if not stat.S_ISREG(st.st_mode):
        what = _KINDS.get(stat.S_IFMT(st.st_mode), "not a regular file")
        raise EpisodeError(f"{name}: is {what}, not a regular file; refusing to read it")
    if max_bytes is not None and st.st_size > max_bytes:
        raise EpisodeError(f"{name}: {_size(st.st_size)} is over the read budget's {_size(max_bytes)} ({field})")
    return Path(real)


def check_dir(path: Path, root: Path, label: str | None = None) -> Path:
    """The resolved path of a directory inside ``root`` (symlinks leaving it are refused)."""
    name = _label(path, root, label)
    real = os.path.realpath(path)
    if not _inside(real, Path(root)):
        raise EpisodeError(f"{name}: a symlink leads outside the episode directory; refusing to read it")
    if not os.path.isdir(real):
        raise EpisodeError(f"{name}: not a directory")
    return Path(real)


def episode_rel(path: "str | Path", root: Path | None) -> Path:
    """``path`` (a file inside ``root``) as :func:`open_episode_file` takes it: relative to ``root``, or
    ``path`` itself when ``root`` is None."""
    return Path(path) if root is None else Path(path).relative_to(root)


def open_episode_file(root: Path | None, rel: "str | Path", mode: str = "rb", *, label: str | None = None,
                      max_bytes: int | None = None, buffering: int = -1, field: str = "max_file_mb"):
    """Open ``root / rel`` for reading after :func:`check_regular`; returns a file object.

    root None: ``rel`` is a path of its own (a file named on the command
    line): only its type and size are checked. The file is opened with
    ``O_NONBLOCK`` and checked again with ``fstat``, so a file swapped for a
    FIFO after the check cannot block either. mode: ``"rb"`` or ``"r"``
    (UTF-8 text).
    """
    if mode not in ("rb", "r"):
        raise ValueError(f"open_episode_file reads only ('rb' or 'r'), got {mode!r}")
    path = Path(rel) if root is None else Path(root) / rel
    name = _label(path, root, label)
    real = check_regular(path, root, name, max_bytes, field)
    try:
        fd = os.open(real, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise EpisodeError(f"{name}: cannot open ({exc.strerror or exc})") from exc
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise EpisodeError(f"{name}: is not a regular file; refusing to read it")
        os.set_blocking(fd, True)
        if mode == "rb":
            return os.fdopen(fd, "rb", buffering=buffering)
        return os.fdopen(fd, "r", encoding="utf-8", newline="", buffering=buffering)
    except BaseException:
        os.close(fd)
        raise


def sha256_episode_file(path: Path, root: Path) -> str:
    """sha256 of ``path`` (a file inside the episode ``root``), read through :func:`open_episode_file`."""
    with open_episode_file(root, Path(path).relative_to(root)) as f:
        return sha256_fileobj(f)


def read_episode_bytes(root: Path | None, rel: "str | Path", max_bytes: int, label: str | None = None,
                       field: str = "max_file_mb") -> bytes:
    """The whole content of a small file (checked as :func:`open_episode_file`), at most ``max_bytes``."""
    with open_episode_file(root, rel, "rb", label=label, max_bytes=max_bytes, field=field) as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:  # it grew after the check
        raise EpisodeError(f"{label or rel}: larger than the read budget allows")
    return data


# --------------------------------------------------------------------------- YAML


def _safe_loader(label: str, budget: ReadBudget):
    import yaml
    from yaml.events import AliasEvent, CollectionStartEvent, ScalarEvent

    class Loader(yaml.SafeLoader):
        """SafeLoader that refuses anchors and aliases and caps nodes and depth."""

        _nodes = 0
        _depth = 0

        def compose_node(self, parent, index):
            event = self.peek_event()
            if isinstance(event, AliasEvent) or (
                    isinstance(event, (ScalarEvent, CollectionStartEvent)) and event.anchor is not None):
                line = event.start_mark.line + 1 if event.start_mark is not None else "?"
                raise EpisodeError(f"{label}: YAML anchors and aliases are not allowed (line {line})")
            self._nodes += 1
            if self._nodes > budget.max_yaml_nodes:
                raise EpisodeError(f"{label}: more than {budget.max_yaml_nodes} YAML nodes (max_yaml_nodes)")
            self._depth += 1
            try:
                if self._depth > budget.max_yaml_depth:
                    raise EpisodeError(f"{label}: YAML nested deeper than {budget.max_yaml_depth} (max_yaml_depth)")
                return super().compose_node(parent, index)
            finally:
                self._depth -= 1

    return Loader


def _check_events(events, label: str, budget: ReadBudget) -> None:
    """The rules of :func:`_safe_loader` on a stream of parser events: no anchors or aliases, at most
    ``max_yaml_nodes`` nodes, nesting at most ``max_yaml_depth`` deep (a scalar counts one level)."""
    from yaml.events import AliasEvent, CollectionEndEvent, CollectionStartEvent, ScalarEvent

    nodes = depth = 0
    for event in events:
        if isinstance(event, (ScalarEvent, CollectionStartEvent, AliasEvent)):
            if isinstance(event, AliasEvent) or event.anchor is not None:
                line = event.start_mark.line + 1 if event.start_mark is not None else "?"
                raise EpisodeError(f"{label}: YAML anchors and aliases are not allowed (line {line})")
            nodes += 1
            if nodes > budget.max_yaml_nodes:
                raise EpisodeError(f"{label}: more than {budget.max_yaml_nodes} YAML nodes (max_yaml_nodes)")
            if depth + 1 > budget.max_yaml_depth:
                raise EpisodeError(f"{label}: YAML nested deeper than {budget.max_yaml_depth} (max_yaml_depth)")
            if isinstance(event, CollectionStartEvent):
                depth += 1
        elif isinstance(event, CollectionEndEvent):
            depth -= 1


def load_yaml(text: "str | bytes", label: str, budget: ReadBudget | None = None) -> Any:
    """Parse one YAML document from an input: safe tags only, no anchors/aliases, capped size.

    The one YAML loader for inputs (episode.yaml, rosbag2 metadata.yaml,
    values given on the command line). Raises EpisodeError naming ``label``:
    for invalid YAML (with its line), anchors or aliases, more than
    ``max_yaml_nodes`` nodes, nesting deeper than ``max_yaml_depth``, or more
    than ``max_yaml_kb``.
    """
    import yaml

    budget = budget or DEFAULT_BUDGET
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise EpisodeError(f"{label}: not valid YAML (not UTF-8)") from exc
    if len(text) > budget.max_yaml_kb * 1024:
        raise EpisodeError(f"{label}: {_size(len(text))} of YAML is over the read budget's "
                           f"{_size(budget.max_yaml_kb * 1024)} (max_yaml_kb)")
    if getattr(yaml, "__with_libyaml__", False):
        # libyaml: the events are checked first (the same rules as the Python loader's below), then the
        # document is composed in C, about ten times faster (an episode.yaml: 2 ms rather than 20)
        try:
            _check_events(yaml.parse(text, Loader=yaml.CSafeLoader), label, budget)
            return yaml.load(text, Loader=yaml.CSafeLoader)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}" if mark is not None else ""
            raise EpisodeError(f"{label}: not valid YAML{where}") from exc
    loader = _safe_loader(label, budget)(text)
    try:
        return loader.get_single_data()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise EpisodeError(f"{label}: not valid YAML{where}") from exc
    except RecursionError as exc:  # pragma: no cover - the depth cap comes first
        raise EpisodeError(f"{label}: YAML nested too deeply") from exc
    finally:
        loader.dispose()
