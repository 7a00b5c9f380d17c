"""ROS 2 message definitions for the topics of a raw episode (docs/raw-format.md).

MCAP files recorded by ``ros2 bag record`` carry, for every channel, a
``ros2msg`` schema: the message's own ``.msg`` text followed by the text of
every message type it depends on, each introduced by a separator line of
``=`` and a ``MSG: pkg/Name`` line. ``mcap_ros2.writer.Writer.register_msgdef``
takes exactly that text. The field lists below are those of ROS 2 (Humble and
later) ``builtin_interfaces``, ``std_msgs``, ``geometry_msgs`` and
``sensor_msgs``; they are written out here so that no ROS install is needed.

Use :func:`msgdef` (``msgdef("geometry_msgs/msg/WrenchStamped")``) or the
``MSGDEFS`` table.
"""

from __future__ import annotations

__all__ = ["MSGDEFS", "msgdef", "POINTFIELD_FLOAT32", "POINTFIELD_FLOAT64"]

# sensor_msgs/PointField datatype constants (the ones the readers use).
POINTFIELD_FLOAT32 = 7
POINTFIELD_FLOAT64 = 8

# Each entry: the .msg text of one type, and the types it references (by
# "pkg/Name"), so a full definition can be assembled depth-first.
_BASE: dict[str, tuple[str, tuple[str, ...]]] = {
    "builtin_interfaces/Time": (
        "int32 sec\nuint32 nanosec\n",
        (),
    ),
    "std_msgs/Header": (
        "builtin_interfaces/Time stamp\nstring frame_id\n",
        ("builtin_interfaces/Time",),
    ),
    "std_msgs/Bool": ("bool data\n", ()),
    "std_msgs/Float64": ("float64 data\n", ()),
    "geometry_msgs/Vector3": ("float64 x\nfloat64 y\nfloat64 z\n", ()),
    "geometry_msgs/Point": ("float64 x\nfloat64 y\nfloat64 z\n", ()),
    "geometry_msgs/Quaternion": (
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
        (),
    ),
    "geometry_msgs/Pose": (
        "Point position\nQuaternion orientation\n",
        ("geometry_msgs/Point", "geometry_msgs/Quaternion"),
    ),
    "geometry_msgs/PoseStamped": (
        "std_msgs/Header header\nPose pose\n",
        ("std_msgs/Header", "geometry_msgs/Pose"),
    ),
    "geometry_msgs/Wrench": (
        "Vector3 force\nVector3 torque\n",
        ("geometry_msgs/Vector3",),
    ),
    "geometry_msgs/WrenchStamped": (
        "std_msgs/Header header\nWrench wrench\n",
        ("std_msgs/Header", "geometry_msgs/Wrench"),
    ),
    "sensor_msgs/JointState": (
        "std_msgs/Header header\n"
        "string[] name\n"
        "float64[] position\n"
        "float64[] velocity\n"
        "float64[] effort\n",
        ("std_msgs/Header",),
    ),
    "sensor_msgs/PointField": (
        "uint8 INT8    = 1\n"
        "uint8 UINT8   = 2\n"
        "uint8 INT16   = 3\n"
        "uint8 UINT16  = 4\n"
        "uint8 INT32   = 5\n"
        "uint8 UINT32  = 6\n"
        "uint8 FLOAT32 = 7\n"
        "uint8 FLOAT64 = 8\n"
        "string name\n"
        "uint32 offset\n"
        "uint8  datatype\n"
        "uint32 count\n",
        (),
    ),
    "sensor_msgs/PointCloud2": (
        "std_msgs/Header header\n"
        "uint32 height\n"
        "uint32 width\n"
        "PointField[] fields\n"
        "bool    is_bigendian\n"
        "uint32  point_step\n"
        "uint32  row_step\n"
        "uint8[] data\n"
        "bool is_dense\n",
        ("std_msgs/Header", "sensor_msgs/PointField"),
    ),
    "sensor_msgs/Image": (
        "std_msgs/Header header\n"
        "uint32 height\n"
        "uint32 width\n"
        "string encoding\n"
        "uint8 is_bigendian\n"
        "uint32 step\n"
        "uint8[] data\n",
        ("std_msgs/Header",),
    ),
    "sensor_msgs/CompressedImage": (
        "std_msgs/Header header\nstring format\nuint8[] data\n",
        ("std_msgs/Header",),
    ),
}

_SEPARATOR = "=" * 80


def _dependencies(name: str, seen: list[str]) -> None:
    for dep in _BASE[name][1]:
        if dep not in seen:
            seen.append(dep)
            _dependencies(dep, seen)


def msgdef(datatype: str) -> str:
    """Full concatenated ``ros2msg`` definition of ``datatype``.

    datatype: "pkg/msg/Name" (as a ROS 2 channel's schema name) or "pkg/Name".
    """
    pkg, *_, name = datatype.split("/")
    short = f"{pkg}/{name}"
    if short not in _BASE:
        raise KeyError(f"no ROS 2 message definition for {datatype!r}; known: {sorted(_BASE)}")
    deps: list[str] = []
    _dependencies(short, deps)
    parts = [_BASE[short][0]]
    for dep in deps:
        parts.append(f"{_SEPARATOR}\nMSG: {dep}\n{_BASE[dep][0]}")
    return "".join(parts)


MSGDEFS: dict[str, str] = {
    f"{k.split('/')[0]}/msg/{k.split('/')[1]}": msgdef(k)
    for k in (
        "geometry_msgs/WrenchStamped",
        "geometry_msgs/PoseStamped",
        "sensor_msgs/JointState",
        "sensor_msgs/PointCloud2",
        "sensor_msgs/PointField",
        "sensor_msgs/Image",
        "sensor_msgs/CompressedImage",
        "std_msgs/Bool",
        "std_msgs/Float64",
    )
}
