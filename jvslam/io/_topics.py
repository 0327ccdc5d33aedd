"""Which ROS topic carries which canonical jvslam stream: defaults, auto-detection, user config.

A topic map is a dict ``canonical name -> topic``. Canonical names are the stream names of
``jvslam.io.Dataset`` (``imu``, ``gps``, ``camera``, ...) plus a few auxiliary ones that only exist
at the ROS boundary: ``camera_info`` (the main camera's ``sensor_msgs/CameraInfo``),
``baro_temperature`` (``sensor_msgs/Temperature``, merged into ``baro.temperature``) and
``gps_geoid_sep`` (``std_msgs/Float64``, merged into ``gps.geoid_sep``). Further cameras use
``<name>`` and ``<name>_info``.

Resolution order when reading (first match wins, each topic is used once):

1. the user map (``topic_map=`` dict, or a TOML/JSON file with ``--topics FILE``),
2. the default topics below (jvslam's own files, common driver names),
3. auto-detection by message type where exactly one channel of that type is left
   (only for types with one obvious meaning: Imu, MagneticField, FluidPressure, NavSatFix,
   Image/CompressedImage, CameraInfo, QuaternionStamped; never Pose/Twist, which could be
   flight controller, ground truth or GPS).

Topics that match nothing are listed (``jvslam.read.unmapped_topics`` metadata), not fatal.

Pose streams (``gt_pose``, ``fc_position``) are also read from ``nav_msgs/Odometry`` (pose,
plus the twist in the child frame as ``v_body`` / ``w_body``, FRD) and
``geometry_msgs/PoseWithCovarianceStamped`` (plus ``pos_cov``), only through the user map. A
``tf2_msgs/TFMessage`` topic gives a pose stream for one child frame: map it as
``gt_pose = "/tf:base_link"`` (topic, a colon, the ``child_frame_id``; ROS names cannot contain
a colon).
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path

from ._dataset import DatasetError

__all__ = [
    "DEFAULT_TOPICS",
    "TOPIC_ALIASES",
    "STREAM_TYPES",
    "load_topic_map",
    "normalize_msgtype",
    "resolve_topics",
]

#: Message types (ROS 2 names) each canonical stream can be read from; the first is written.
STREAM_TYPES: dict[str, tuple[str, ...]] = {
    "imu": ("sensor_msgs/msg/Imu",),
    "mag": ("sensor_msgs/msg/MagneticField",),
    "baro": ("sensor_msgs/msg/FluidPressure",),
    "baro_temperature": ("sensor_msgs/msg/Temperature",),
    "gps": ("sensor_msgs/msg/NavSatFix",),
    "gps_geoid_sep": ("std_msgs/msg/Float64",),
    "gps_vel": ("geometry_msgs/msg/TwistStamped",),
    "fc_attitude": ("geometry_msgs/msg/QuaternionStamped", "geometry_msgs/msg/PoseStamped"),
    "fc_position": (
        "geometry_msgs/msg/PoseStamped",
        "geometry_msgs/msg/PointStamped",
        "geometry_msgs/msg/PoseWithCovarianceStamped",
        "nav_msgs/msg/Odometry",
    ),
    "fc_velocity": ("geometry_msgs/msg/TwistStamped",),
    "gt_pose": (
        "geometry_msgs/msg/PoseStamped",
        "geometry_msgs/msg/PoseWithCovarianceStamped",
        "nav_msgs/msg/Odometry",
        "tf2_msgs/msg/TFMessage",
    ),
    "gt_velocity": ("geometry_msgs/msg/TwistStamped",),
    "camera": ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"),
    "camera_info": ("sensor_msgs/msg/CameraInfo",),
}

#: Topic each canonical stream is written to by ``write_mcap`` (and read from first).
DEFAULT_TOPICS: dict[str, str] = {
    "imu": "/imu/data",
    "mag": "/mag",
    "baro": "/baro",
    "baro_temperature": "/baro/temperature",
    "gps": "/gps/fix",
    "gps_geoid_sep": "/gps/geoid_separation",
    "gps_vel": "/gps/vel",
    "fc_attitude": "/fc/attitude",
    "fc_position": "/fc/pose",
    "fc_velocity": "/fc/velocity",
    "gt_pose": "/ground_truth/pose",
    "gt_velocity": "/ground_truth/twist",
    "camera": "/camera/image/compressed",
    "camera_info": "/camera/camera_info",
}

#: Further topic names recognised when reading (common ROS drivers, MAVROS, EuRoC bags).
TOPIC_ALIASES: dict[str, tuple[str, ...]] = {
    "imu": ("/imu", "/imu0", "/mavros/imu/data", "/imu/data_raw"),
    "mag": ("/imu/mag", "/mavros/imu/mag", "/magnetic_field"),
    "baro": ("/mavros/imu/static_pressure", "/pressure", "/air_pressure"),
    "baro_temperature": ("/mavros/imu/temperature_baro",),
    "gps": ("/fix", "/gps", "/mavros/global_position/raw/fix", "/navsat/fix"),
    "gps_vel": ("/vel", "/mavros/global_position/raw/gps_vel", "/gps/fix_velocity"),
    "fc_position": ("/mavros/local_position/pose",),
    "fc_velocity": ("/mavros/local_position/velocity_local",),
    "camera": (
        "/camera/image_raw",
        "/camera/image_raw/compressed",
        "/camera/image_color/compressed",
        "/camera/image_color",
        "/cam0/image_raw",
        "/image_raw",
    ),
    "camera_info": ("/cam0/camera_info", "/camera_info"),
}

# Types that auto-detection may assign when exactly one unassigned channel has them.
_AUTO_TYPES: dict[str, str] = {
    "sensor_msgs/msg/Imu": "imu",
    "sensor_msgs/msg/MagneticField": "mag",
    "sensor_msgs/msg/FluidPressure": "baro",
    "sensor_msgs/msg/NavSatFix": "gps",
    "sensor_msgs/msg/CompressedImage": "camera",
    "sensor_msgs/msg/Image": "camera",
    "sensor_msgs/msg/CameraInfo": "camera_info",
    "geometry_msgs/msg/QuaternionStamped": "fc_attitude",
}


def normalize_msgtype(name: str) -> str:
    """``pkg/Type`` (ROS 1, old rosbag2) -> ``pkg/msg/Type``; ROS 2 names unchanged."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


def canonical_types(name: str) -> tuple[str, ...]:
    """Message types accepted for canonical stream ``name`` (extra cameras included)."""
    if name in STREAM_TYPES:
        return STREAM_TYPES[name]
    if name.endswith("_info"):
        return STREAM_TYPES["camera_info"]
    return ()


def load_topic_map(src: Mapping[str, str] | str | Path | None) -> dict[str, str]:
    """A user topic map from a dict or a TOML/JSON file (``canonical = "/topic"``).

    A TOML file may put the entries at top level or under a ``[topics]`` table.
    """
    if src is None:
        return {}
    if isinstance(src, Mapping):
        data: object = dict(src)
    else:
        p = Path(src)
        try:
            text = p.read_text()
        except OSError as e:
            raise DatasetError(f"{p}: cannot read topic map ({e.strerror})") from None
        try:
            if p.suffix.lower() == ".json":
                data = json.loads(text)
            else:
                data = tomllib.loads(text)
        except ValueError as e:  # json.JSONDecodeError and tomllib.TOMLDecodeError
            raise DatasetError(f"{p}: cannot parse topic map: {e}") from None
        if isinstance(data, dict) and isinstance(data.get("topics"), dict):
            data = data["topics"]
    if not isinstance(data, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in data.items()
    ):
        raise DatasetError(f"topic map must map canonical names to topic strings, got {data!r}")
    return {k: v for k, v in data.items()}


def resolve_topics(
    channels: Sequence[tuple[str, str]],
    user_map: Mapping[str, str] | None = None,
) -> tuple[dict[str, str], list[str]]:
    """Assign topics to canonical names.

    Args:
        channels: (topic, message type) pairs present in the file (types normalised).
        user_map: canonical name -> topic, takes precedence over everything.

    Returns:
        (canonical -> topic, topics left unassigned). A user entry naming a topic that is not in
        the file raises DatasetError listing the topics that exist.
    """
    types = {}
    for topic, typ in channels:
        types.setdefault(topic, normalize_msgtype(typ))
    assigned: dict[str, str] = {}
    used: set[str] = set()

    def ok(name: str, topic: str) -> bool:
        allowed = canonical_types(name)
        return topic in types and topic not in used and (not allowed or types[topic] in allowed)

    for name, topic in (user_map or {}).items():
        topic = topic.split(":", 1)[0]  # "/tf:child_frame" selects one TF child frame
        if topic not in types:
            have = ", ".join(f"{t} [{types[t]}]" for t in sorted(types)) or "none"
            raise DatasetError(
                f"topic map: {name!r} -> {topic!r} but that topic is not in the file "
                f"(topics: {have})"
            )
        if canonical_types(name) and types[topic] not in canonical_types(name):
            raise DatasetError(
                f"topic map: {name!r} -> {topic!r} has type {types[topic]}, expected one of "
                f"{list(canonical_types(name))}"
            )
        if types[topic] == "tf2_msgs/msg/TFMessage" and ":" not in user_map[name]:
            raise DatasetError(
                f"topic map: {name!r} -> {topic!r} is a TFMessage topic: name the child frame "
                f'as "{topic}:CHILD_FRAME_ID"'
            )
        assigned[name] = topic
        used.add(topic)

    for name in STREAM_TYPES:
        if name in assigned:
            continue
        for topic in (DEFAULT_TOPICS[name], *TOPIC_ALIASES.get(name, ())):
            if ok(name, topic):
                assigned[name] = topic
                used.add(topic)
                break

    # Auto-detection: exactly one unassigned channel of an unambiguous type.
    by_type: dict[str, list[str]] = {}
    for topic, typ in types.items():
        if topic not in used:
            by_type.setdefault(typ, []).append(topic)
    for typ, name in _AUTO_TYPES.items():
        cands = by_type.get(typ, [])
        if name not in assigned and len(cands) == 1:
            # Both image types map to "camera": only if exactly one image channel in total.
            if name == "camera":
                imgs = by_type.get("sensor_msgs/msg/CompressedImage", []) + by_type.get(
                    "sensor_msgs/msg/Image", []
                )
                if len(imgs) != 1:
                    continue
            assigned[name] = cands[0]
            used.add(cands[0])

    unknown = sorted(t for t in types if t not in used)
    return assigned, unknown
