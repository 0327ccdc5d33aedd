"""An MCAP of a SLAM run for Foxglove: poses, landmarks, the camera image and its annotations.

Messages use Foxglove's own JSON schemas (``foxglove.PoseInFrame``, ``foxglove.PointCloud``,
``foxglove.CompressedImage``, ``foxglove.ImageAnnotations``, ``foxglove.FrameTransform``), so
Foxglove's 3D and Image panels show them without plug-ins. Frames:

- ``ned``: the world frame of jvslam (north, east, down around the flight's reference point);
  ``enu`` is published as its parent (a fixed rotation) so that Foxglove's z-up view is upright.
- ``body``: FRD body frame, pose of the estimate (``/slam/pose``) and, where present, of the
  ground truth (``/truth/pose``).
- ``camera``: x right, y down, z forward (the camera frame of jvslam's models).

Topics: ``/tf`` (FrameTransform), ``/slam/pose``, ``/truth/pose`` (PoseInFrame), ``/slam/landmarks``
(PointCloud of the active EKF landmarks, coloured: green matched inlier, red rejected, yellow
predicted but not matched), ``/slam/map`` (PointCloud of the persistent map, grey, once per
second), ``/camera/image`` (CompressedImage JPEG), ``/camera/annotations`` (ImageAnnotations:
predicted pixel, 3-sigma search ellipse per landmark).
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

__all__ = ["FoxgloveFrame", "write_foxglove_mcap", "NED_TO_ENU_QUAT_XYZW"]

# Rotation taking NED coordinates to ENU: x_enu = y_ned, y_enu = x_ned, z_enu = -z_ned.
# As the pose of frame "ned" in parent "enu": quaternion (x, y, z, w) = (0.7071, 0.7071, 0, 0).
NED_TO_ENU_QUAT_XYZW = (np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0)

_OBJECT = {"type": "object"}
_SCHEMAS = {
    "foxglove.FrameTransform": {
        "type": "object",
        "properties": {
            "timestamp": _OBJECT,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _OBJECT,
            "rotation": _OBJECT,
        },
    },
    "foxglove.PoseInFrame": {
        "type": "object",
        "properties": {"timestamp": _OBJECT, "frame_id": {"type": "string"}, "pose": _OBJECT},
    },
    "foxglove.PointCloud": {
        "type": "object",
        "properties": {
            "timestamp": _OBJECT,
            "frame_id": {"type": "string"},
            "pose": _OBJECT,
            "point_stride": {"type": "integer"},
            "fields": {"type": "array"},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    },
    "foxglove.CompressedImage": {
        "type": "object",
        "properties": {
            "timestamp": _OBJECT,
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
    "foxglove.ImageAnnotations": {
        "type": "object",
        "properties": {"circles": {"type": "array"}, "points": {"type": "array"}},
    },
}

# foxglove.NumericType
_UINT8, _FLOAT32 = 1, 7
# foxglove.PointsAnnotationType
_LINE_LOOP = 2

GREEN = (0.1, 0.9, 0.2, 1.0)
RED = (1.0, 0.15, 0.1, 1.0)
YELLOW = (1.0, 0.85, 0.0, 1.0)
GREY = (0.7, 0.7, 0.7, 1.0)


class FoxgloveFrame:
    """What one SLAM step shows (all in the frames of the module docstring).

    Attributes:
        t_ns: int telemetry-clock time of the step (ns).
        p_body_ned: (3,) m; q_ned_from_body: (4,) Hamilton [w, x, y, z].
        p_gt_ned, q_gt: ground-truth pose or None.
        landmarks_ned: (L, 3) m, landmark_state: (L,) int8, 0 inactive, 1 predicted not
            matched, 2 matched inlier, 3 matched rejected.
        pixels: (L, 2) predicted pixels; search_cov: (L, 2, 2) px^2 (3-sigma ellipse drawn).
        image: (H, W, 3) uint8 RGB or None.
        map_ned: (M, 3) persistent map or None (published when given).
    """

    __slots__ = (
        "t_ns",
        "p_body_ned",
        "q_ned_from_body",
        "p_gt_ned",
        "q_gt",
        "landmarks_ned",
        "landmark_state",
        "pixels",
        "search_cov",
        "image",
        "map_ned",
    )

    def __init__(self, **kw):
        for k in self.__slots__:
            setattr(self, k, kw.get(k))


def _time(t_ns: int) -> dict:
    t_ns = int(t_ns)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _pose(p, q_wxyz) -> dict:
    p = np.asarray(p, float)
    q = np.asarray(q_wxyz, float)
    q = q / max(float(np.linalg.norm(q)), 1e-12)
    return {
        "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        "orientation": {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])},
    }


def _color(c) -> dict:
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}


def _cloud(t_ns: int, xyz: np.ndarray, rgba: np.ndarray) -> dict:
    """A foxglove.PointCloud of float32 x, y, z and uint8 r, g, b, a (stride 16 bytes)."""
    n = xyz.shape[0]
    rec = np.zeros(n, dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
    rec["xyz"] = xyz
    rec["rgba"] = rgba
    fields = [{"name": k, "offset": 4 * i, "type": _FLOAT32} for i, k in enumerate("xyz")]
    fields += [
        {"name": k, "offset": 12 + i, "type": _UINT8}
        for i, k in enumerate(("red", "green", "blue", "alpha"))
    ]
    return {
        "timestamp": _time(t_ns),
        "frame_id": "ned",
        "pose": _pose(np.zeros(3), [1.0, 0.0, 0.0, 0.0]),
        "point_stride": 16,
        "fields": fields,
        "data": base64.b64encode(rec.tobytes()).decode("ascii"),
    }


def ellipse_points(center: np.ndarray, cov: np.ndarray, n_sigma: float = 3.0, n: int = 24):
    """(n, 2) points of the ``n_sigma`` ellipse ``(x - c)^T cov^-1 (x - c) = n_sigma^2``."""
    cov = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
    w, v = np.linalg.eigh(cov)
    w = np.sqrt(np.clip(w, 0.0, None))
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    unit = np.stack([np.cos(a), np.sin(a)], -1)
    return np.asarray(center, float) + n_sigma * (unit * w) @ v.T


_STATE_COLOURS = {1: YELLOW, 2: GREEN, 3: RED}


def _annotations(fr: FoxgloveFrame) -> dict:
    circles, points = [], []
    ts = _time(fr.t_ns)
    if fr.pixels is not None and fr.landmark_state is not None:
        for k in np.flatnonzero(np.asarray(fr.landmark_state) > 0):
            col = _color(_STATE_COLOURS.get(int(fr.landmark_state[k]), YELLOW))
            u, v = (float(x) for x in fr.pixels[k])
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            circles.append(
                {
                    "timestamp": ts,
                    "position": {"x": u, "y": v},
                    "diameter": 5.0,
                    "thickness": 2.0,
                    "fill_color": col,
                    "outline_color": col,
                }
            )
            if fr.search_cov is not None and np.all(np.isfinite(fr.search_cov[k])):
                pts = ellipse_points(fr.pixels[k], fr.search_cov[k])
                points.append(
                    {
                        "timestamp": ts,
                        "type": _LINE_LOOP,
                        "points": [{"x": float(a), "y": float(b)} for a, b in pts],
                        "outline_color": col,
                        "outline_colors": [],
                        "fill_color": _color((0.0, 0.0, 0.0, 0.0)),
                        "thickness": 1.0,
                    }
                )
    return {"circles": circles, "points": points, "texts": []}


def _rgba_of_state(state: np.ndarray) -> np.ndarray:
    cols = np.array([GREY, YELLOW, GREEN, RED])
    return (np.clip(cols[np.clip(state, 0, 3)], 0, 1) * 255).astype(np.uint8)


def write_foxglove_mcap(
    path: str | Path,
    frames: Iterable[FoxgloveFrame],
    *,
    R_cam_from_body: np.ndarray | None = None,
    p_cam_in_body: np.ndarray | None = None,
    jpeg_quality: int = 80,
    map_every_s: float = 1.0,
    progress: Callable[[int], None] | None = None,
) -> dict[str, int]:
    """Write a Foxglove-ready MCAP of a SLAM run; returns message counts per topic.

    ``frames`` may be a generator (frames are encoded as they come, memory stays bounded).
    ``R_cam_from_body`` / ``p_cam_in_body`` give the static ``body -> camera`` transform.
    """
    import cv2
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    counts: dict[str, int] = {}
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="jvslam")
        sid = {
            name: w.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode()
            )
            for name, schema in _SCHEMAS.items()
        }
        chans: dict[str, int] = {}

        def chan(topic: str, schema: str) -> int:
            if topic not in chans:
                chans[topic] = w.register_channel(
                    topic=topic, message_encoding="json", schema_id=sid[schema]
                )
            return chans[topic]

        def put(topic: str, schema: str, t_ns: int, msg: dict) -> None:
            w.add_message(
                chan(topic, schema),
                log_time=int(t_ns),
                publish_time=int(t_ns),
                data=json.dumps(msg, separators=(",", ":")).encode(),
            )
            counts[topic] = counts.get(topic, 0) + 1

        first = True
        last_map_t = None
        for i, fr in enumerate(frames):
            t = int(fr.t_ns)
            if first:
                put(
                    "/tf",
                    "foxglove.FrameTransform",
                    t,
                    {
                        "timestamp": _time(t),
                        "parent_frame_id": "enu",
                        "child_frame_id": "ned",
                        "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                        "rotation": dict(zip("xyzw", NED_TO_ENU_QUAT_XYZW, strict=True)),
                    },
                )
                if R_cam_from_body is not None:
                    from scipy.spatial.transform import Rotation

                    # pose of the camera in the body: R_body_from_cam = R_cam_from_body^T
                    qx, qy, qz, qw = Rotation.from_matrix(np.asarray(R_cam_from_body).T).as_quat()
                    pc = np.zeros(3) if p_cam_in_body is None else np.asarray(p_cam_in_body)
                    put(
                        "/tf",
                        "foxglove.FrameTransform",
                        t,
                        {
                            "timestamp": _time(t),
                            "parent_frame_id": "body",
                            "child_frame_id": "camera",
                            "translation": dict(zip("xyz", map(float, pc), strict=True)),
                            "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
                        },
                    )
                first = False
            pose = _pose(fr.p_body_ned, fr.q_ned_from_body)
            put(
                "/tf",
                "foxglove.FrameTransform",
                t,
                {
                    "timestamp": _time(t),
                    "parent_frame_id": "ned",
                    "child_frame_id": "body",
                    "translation": pose["position"],
                    "rotation": pose["orientation"],
                },
            )
            put(
                "/slam/pose",
                "foxglove.PoseInFrame",
                t,
                {"timestamp": _time(t), "frame_id": "ned", "pose": pose},
            )
            if fr.p_gt_ned is not None and fr.q_gt is not None:
                put(
                    "/truth/pose",
                    "foxglove.PoseInFrame",
                    t,
                    {"timestamp": _time(t), "frame_id": "ned", "pose": _pose(fr.p_gt_ned, fr.q_gt)},
                )
            if fr.landmarks_ned is not None and fr.landmark_state is not None:
                st = np.asarray(fr.landmark_state)
                act = st > 0
                xyz = np.asarray(fr.landmarks_ned, np.float32)[act]
                ok = np.all(np.isfinite(xyz), axis=1)
                put(
                    "/slam/landmarks",
                    "foxglove.PointCloud",
                    t,
                    _cloud(t, xyz[ok], _rgba_of_state(st[act][ok])),
                )
            if fr.map_ned is not None and (
                last_map_t is None or (t - last_map_t) >= map_every_s * 1e9
            ):
                m = np.asarray(fr.map_ned, np.float32)
                m = m[np.all(np.isfinite(m), axis=1)]
                put(
                    "/slam/map",
                    "foxglove.PointCloud",
                    t,
                    _cloud(t, m, np.tile(np.array([180, 180, 180, 255], np.uint8), (len(m), 1))),
                )
                last_map_t = t
            if fr.image is not None:
                ok, buf = cv2.imencode(
                    ".jpg",
                    cv2.cvtColor(np.asarray(fr.image), cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)],
                )
                if ok:
                    put(
                        "/camera/image",
                        "foxglove.CompressedImage",
                        t,
                        {
                            "timestamp": _time(t),
                            "frame_id": "camera",
                            "data": base64.b64encode(buf.tobytes()).decode("ascii"),
                            "format": "jpeg",
                        },
                    )
                put("/camera/annotations", "foxglove.ImageAnnotations", t, _annotations(fr))
            if progress is not None:
                progress(i)
        w.finish()
    return counts
