"""Raw-episode readers: the boundary where lab files become SI arrays.

Each reader implements one part of docs/raw-format.md and turns every problem
it finds into a one-line :class:`~contactkit.errors.EpisodeError` naming the
file, the stream and what is wrong.

- :mod:`.meta`: ``episode.yaml`` (validation, defaults, calibration access).
- :mod:`.mcap_log`: streaming ROS 2 log reader (MCAP, rosbag2 with mcap or sqlite3
  storage) and message decoders.
- :mod:`.ply`: Photoneo PLY scans (ASCII or binary, mm or m, NaN drop).
- :mod:`.mesh`: closed triangle meshes of objects and environments (``meshes/*.ply``).
- :mod:`.gelsight`: GelSight MP4 videos and their CSV frame times.
"""

from contactkit.pipeline.sources.gelsight import iter_video_frames, read_frame_times
from contactkit.pipeline.sources.mcap_log import McapLog
from contactkit.pipeline.sources.meta import (
    DEFAULT_TOPICS,
    SCHEMA_VERSION,
    load_episode_meta,
    meta_pose,
    time_offset_ns,
)
from contactkit.pipeline.sources.mesh import Mesh, read_mesh
from contactkit.pipeline.sources.ply import Scan, read_scan

__all__ = [
    "DEFAULT_TOPICS",
    "SCHEMA_VERSION",
    "McapLog",
    "Mesh",
    "Scan",
    "iter_video_frames",
    "load_episode_meta",
    "meta_pose",
    "read_frame_times",
    "read_mesh",
    "read_scan",
    "time_offset_ns",
]
