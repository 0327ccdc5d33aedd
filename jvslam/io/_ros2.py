"""Conversion between jvslam streams (NED / FRD, SI) and standard ROS 2 messages (ENU / FLU).

REP-103 / REP-105 at the ROS boundary: world frame East-North-Up (``frame_id`` "map"), body
Forward-Left-Up ("base_link" / "imu_link"), camera optical frame x right, y down, z forward
("camera_optical", identical to jvslam's ``cam`` frame, so pixels and intrinsics pass unchanged).

    v_ned = M @ v_enu,  M = [[0,1,0],[1,0,0],[0,0,-1]]   (M = M^T = M^-1, det +1)
    v_frd = B @ v_flu,  B = diag(1,-1,-1)
    R_ned_from_frd = M @ R_enu_from_flu @ B,  C_ned = M @ C_enu @ M^T

As quaternions (Hamilton, w first): q_ned_from_frd = qM * q_enu_from_flu * qB with
qM = [0, 1/sqrt2, 1/sqrt2, 0] (180 deg about (1,1,0)) and qB = [0, 1, 0, 0] (180 deg about x).
ROS quaternions are (x, y, z, w); jvslam's are (w, x, y, z).

Message serialisation uses the rosbags type store (``Stores.ROS2_HUMBLE`` definitions, which
are unchanged in later distros for every type used here).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from .._quaternion_np import quat_canonical_np, quat_multiply_np
from ._dataset import CameraInfo, DatasetError

__all__ = [
    "M_NED_FROM_ENU",
    "B_FRD_FROM_FLU",
    "enu_to_ned",
    "ned_to_enu",
    "flu_to_frd",
    "frd_to_flu",
    "cov_enu_to_ned",
    "cov_ned_to_enu",
    "q_ned_frd_from_enu_flu",
    "q_enu_flu_from_ned_frd",
    "typestore",
    "msgdef",
    "stamp_to_ns",
    "ns_to_stamp",
]

M_NED_FROM_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FRD_FROM_FLU = np.diag([1.0, -1.0, -1.0])
_S = np.sqrt(0.5)
_QM = np.array([0.0, _S, _S, 0.0])  # NED <- ENU
_QB = np.array([0.0, 1.0, 0.0, 0.0])  # FLU <- FRD (and FRD <- FLU)


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """(..., 3) ENU vectors -> NED (x N, y E, z D)."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the swap is its own inverse


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """(..., 3) body FLU vectors -> FRD."""
    v = np.asarray(v, dtype=np.float64)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


frd_to_flu = flu_to_frd


def cov_enu_to_ned(c: np.ndarray) -> np.ndarray:
    """(..., 3, 3) covariance in ENU -> NED (M C M^T)."""
    return M_NED_FROM_ENU @ np.asarray(c, dtype=np.float64) @ M_NED_FROM_ENU.T


cov_ned_to_enu = cov_enu_to_ned


def q_ned_frd_from_enu_flu(q_enu_from_flu_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) q_enu_from_flu (w, x, y, z) -> q_ned_from_frd (w, x, y, z), normalised, w >= 0."""
    q = np.asarray(q_enu_from_flu_wxyz, dtype=np.float64)
    qm, qb = np.broadcast_to(_QM, q.shape), np.broadcast_to(_QB, q.shape)
    return quat_canonical_np(quat_multiply_np(quat_multiply_np(qm, q), qb))


q_enu_flu_from_ned_frd = q_ned_frd_from_enu_flu  # qM and qB are their own inverses (up to sign)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q[..., [3, 0, 1, 2]]


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q[..., [1, 2, 3, 0]]


# --------------------------------------------------------------------------- type store


@functools.cache
def typestore() -> Any:
    """The rosbags type store used for writing (ROS 2 Humble message definitions)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@functools.cache
def msgdef(msgtype: str) -> str:
    """ros2msg schema text (with dependencies, ``MSG:`` separated) as rosbag2 stores it."""
    return typestore().generate_msgdef(msgtype, ros_version=2)[0]


def stamp_to_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(t_ns: int) -> Any:
    T = typestore().types["builtin_interfaces/msg/Time"]
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return T(sec=sec, nanosec=nsec)


def _header(t_ns: int, frame_id: str) -> Any:
    return typestore().types["std_msgs/msg/Header"](stamp=ns_to_stamp(t_ns), frame_id=frame_id)


def _vec3(v: np.ndarray) -> Any:
    return typestore().types["geometry_msgs/msg/Vector3"](
        x=float(v[0]), y=float(v[1]), z=float(v[2])
    )


def _quat_xyzw(q: np.ndarray) -> Any:
    return typestore().types["geometry_msgs/msg/Quaternion"](
        x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
    )


_ZERO9 = np.zeros(9)
_UNKNOWN_ORIENTATION_COV = np.array([-1.0, 0, 0, 0, 0, 0, 0, 0, 0])


# --------------------------------------------------------------------------- builders
# Each builder takes a per-sample dict of jvslam values (already NED/FRD, SI) and returns a
# rosbags message object. Frame conversion happens in ``to_ros_arrays`` (vectorised).


def build_imu(t: int, frame: str, gyro_flu, accel_flu, q_xyzw=None, gyro_cov=None, accel_cov=None):
    ts = typestore()
    return ts.types["sensor_msgs/msg/Imu"](
        header=_header(t, frame),
        orientation=_quat_xyzw(q_xyzw if q_xyzw is not None else (0.0, 0.0, 0.0, 1.0)),
        orientation_covariance=_ZERO9.copy()
        if q_xyzw is not None
        else _UNKNOWN_ORIENTATION_COV.copy(),
        angular_velocity=_vec3(gyro_flu),
        angular_velocity_covariance=_ZERO9.copy() if gyro_cov is None else gyro_cov,
        linear_acceleration=_vec3(accel_flu),
        linear_acceleration_covariance=_ZERO9.copy() if accel_cov is None else accel_cov,
    )


def build_mag(t: int, frame: str, field_flu) -> Any:
    return typestore().types["sensor_msgs/msg/MagneticField"](
        header=_header(t, frame),
        magnetic_field=_vec3(field_flu),
        magnetic_field_covariance=_ZERO9.copy(),
    )


def build_pressure(t: int, frame: str, pressure: float) -> Any:
    return typestore().types["sensor_msgs/msg/FluidPressure"](
        header=_header(t, frame), fluid_pressure=float(pressure), variance=0.0
    )


def build_temperature(t: int, frame: str, temperature_k: float) -> Any:
    return typestore().types["sensor_msgs/msg/Temperature"](
        header=_header(t, frame), temperature=float(temperature_k) - 273.15, variance=0.0
    )


def build_float64(value: float) -> Any:
    return typestore().types["std_msgs/msg/Float64"](data=float(value))


def build_navsatfix(t: int, frame: str, lat_deg, lon_deg, h, cov_enu9, cov_type, status) -> Any:
    ts = typestore()
    st = ts.types["sensor_msgs/msg/NavSatStatus"](status=int(status), service=1)  # SERVICE_GPS
    return ts.types["sensor_msgs/msg/NavSatFix"](
        header=_header(t, frame),
        status=st,
        latitude=float(lat_deg),
        longitude=float(lon_deg),
        altitude=float(h),
        position_covariance=np.asarray(cov_enu9, dtype=np.float64),
        position_covariance_type=int(cov_type),
    )


def build_twist(t: int, frame: str, v_enu, w=None) -> Any:
    ts = typestore()
    tw = ts.types["geometry_msgs/msg/Twist"](
        linear=_vec3(v_enu), angular=_vec3(np.zeros(3) if w is None else w)
    )
    return ts.types["geometry_msgs/msg/TwistStamped"](header=_header(t, frame), twist=tw)


def build_quaternion(t: int, frame: str, q_xyzw) -> Any:
    return typestore().types["geometry_msgs/msg/QuaternionStamped"](
        header=_header(t, frame), quaternion=_quat_xyzw(q_xyzw)
    )


def build_pose(t: int, frame: str, p_enu, q_xyzw) -> Any:
    ts = typestore()
    pt = ts.types["geometry_msgs/msg/Point"](
        x=float(p_enu[0]), y=float(p_enu[1]), z=float(p_enu[2])
    )
    pose = ts.types["geometry_msgs/msg/Pose"](position=pt, orientation=_quat_xyzw(q_xyzw))
    return ts.types["geometry_msgs/msg/PoseStamped"](header=_header(t, frame), pose=pose)


def build_float64_array(values: np.ndarray, label: str) -> Any:
    ts = typestore()
    v = np.asarray(values, dtype=np.float64)
    dims = []
    stride = int(v.size)
    for i, n in enumerate(v.shape):
        dims.append(
            ts.types["std_msgs/msg/MultiArrayDimension"](
                label=label if i == 0 else f"{label}_{i}", size=int(n), stride=stride
            )
        )
        stride = stride // max(int(n), 1)
    layout = ts.types["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0)
    return ts.types["std_msgs/msg/Float64MultiArray"](layout=layout, data=v.reshape(-1))


def build_compressed_image(t: int, frame: str, fmt: str, data: bytes | np.ndarray) -> Any:
    return typestore().types["sensor_msgs/msg/CompressedImage"](
        header=_header(t, frame), format=fmt, data=np.frombuffer(data, dtype=np.uint8)
    )


def build_raw_image(t: int, frame: str, rgb: np.ndarray) -> Any:
    h, w = rgb.shape[:2]
    return typestore().types["sensor_msgs/msg/Image"](
        header=_header(t, frame),
        height=h,
        width=w,
        encoding="rgb8",
        is_bigendian=0,
        step=w * 3,
        data=np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1),
    )


def build_camera_info(t: int, info: CameraInfo) -> Any:
    ts = typestore()
    K = np.asarray(info.K, dtype=np.float64)
    P = np.zeros((3, 4))
    P[:, :3] = K
    model = info.distortion_model
    D = np.asarray(info.D, dtype=np.float64)
    if model == "none":
        model, D = "plumb_bob", np.zeros(5)
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return ts.types["sensor_msgs/msg/CameraInfo"](
        header=_header(t, info.frame_id),
        height=int(info.height),
        width=int(info.width),
        distortion_model=model,
        d=D,
        k=K.reshape(-1),
        r=np.eye(3).reshape(-1),
        p=P.reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def camera_info_from_msg(msg: Any) -> CameraInfo:
    """sensor_msgs/CameraInfo -> jvslam CameraInfo (optical frame = jvslam cam frame)."""
    return CameraInfo(
        width=int(msg.width),
        height=int(msg.height),
        K=np.asarray(msg.k, dtype=np.float64).reshape(3, 3),
        D=np.asarray(msg.d, dtype=np.float64),
        distortion_model=str(msg.distortion_model) or "none",
        frame_id=str(msg.header.frame_id) or "camera_optical",
    )


# --------------------------------------------------------------------------- images

_RAW_ENCODINGS = {
    "rgb8",
    "bgr8",
    "mono8",
    "rgba8",
    "bgra8",
    "8uc1",
    "8uc3",
    "bayer_rggb8",
    "bayer_bggr8",
    "bayer_gbrg8",
    "bayer_grbg8",
    "mono16",
    "16uc1",
}


def encode_image(rgb: np.ndarray, image_format: str, jpeg_quality: int = 90) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG / PNG bytes (OpenCV)."""
    import cv2

    bgr = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR)
    if image_format == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif image_format == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        raise ValueError(f"image_format must be 'jpeg', 'png' or 'raw', got {image_format!r}")
    if not ok:
        raise DatasetError(f"OpenCV could not encode a {rgb.shape} frame as {image_format}")
    return buf.tobytes()


def compressed_format_name(fmt: str) -> str:
    """'jpeg', 'png' or '' from a CompressedImage.format ("jpeg", "rgb8; jpeg compressed bgr8")."""
    f = fmt.lower()
    if "jpeg" in f or "jpg" in f:
        return "jpeg"
    if "png" in f:
        return "png"
    return ""


def decode_compressed(data: np.ndarray | bytes, fmt: str, where: str) -> np.ndarray:
    """CompressedImage payload -> (H, W, 3) uint8 RGB (cv2.imdecode)."""
    import cv2

    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise DatasetError(f"{where}: cannot decode {fmt or 'compressed'} image ({buf.size} bytes)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_raw(msg: Any, where: str) -> np.ndarray:
    """sensor_msgs/Image -> (H, W, 3) uint8 RGB; checks size and encoding."""
    import cv2

    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if enc not in _RAW_ENCODINGS:
        raise DatasetError(f"{where}: unsupported image encoding {msg.encoding!r}")
    bpp = {"rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4, "mono16": 2, "16uc1": 2}.get(
        enc, 1
    )
    if h <= 0 or w <= 0 or step < w * bpp or data.size < h * step:
        raise DatasetError(
            f"{where}: image data has {data.size} bytes, expected {h} x step {step} "
            f"(width {w}, {bpp} B/px, encoding {msg.encoding})"
        )
    rows = data[: h * step].reshape(h, step)[:, : w * bpp]
    if bpp == 2:
        px = rows.copy().view(">u2" if msg.is_bigendian else "<u2").reshape(h, w)
        g = (px >> 8).astype(np.uint8)
        return np.repeat(g[:, :, None], 3, axis=2)
    px = rows.reshape(h, w, bpp)
    if enc in ("rgb8",):
        return np.ascontiguousarray(px)
    if enc in ("bgr8", "8uc3"):
        return np.ascontiguousarray(px[:, :, ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(px[:, :, :3])
    if enc == "bgra8":
        return np.ascontiguousarray(px[:, :, 2::-1])
    if enc.startswith("bayer_"):
        code = {
            "bayer_rggb8": cv2.COLOR_BayerRG2RGB,
            "bayer_bggr8": cv2.COLOR_BayerBG2RGB,
            "bayer_gbrg8": cv2.COLOR_BayerGB2RGB,
            "bayer_grbg8": cv2.COLOR_BayerGR2RGB,
        }[enc]
        return cv2.cvtColor(np.ascontiguousarray(px[:, :, 0]), code)
    return np.repeat(px[:, :, :1], 3, axis=2)  # mono8 / 8uc1


# --------------------------------------------------------------------------- parsing
# Vectorised extraction of decoded messages into jvslam arrays (frames converted).


def _v3(msgs: list[Any], attr: str) -> np.ndarray:
    out = np.empty((len(msgs), 3))
    for i, m in enumerate(msgs):
        v = attr_get(m, attr)
        out[i] = (v.x, v.y, v.z)
    return out


def _q(msgs: list[Any], attr: str) -> np.ndarray:
    out = np.empty((len(msgs), 4))
    for i, m in enumerate(msgs):
        q = attr_get(m, attr)
        out[i] = (q.w, q.x, q.y, q.z)
    return out


def _f(msgs: list[Any], attr: str) -> np.ndarray:
    return np.array([float(attr_get(m, attr)) for m in msgs], dtype=np.float64)


def attr_get(m: Any, path: str) -> Any:
    for a in path.split("."):
        m = getattr(m, a)
    return m


def parse_messages(msgtype: str, msgs: list[Any]) -> dict[str, np.ndarray]:
    """Decoded messages of one type -> jvslam fields (NED/FRD, SI). Unknown type -> {}."""
    n = len(msgs)
    if msgtype == "sensor_msgs/msg/Imu":
        out = {
            "accel": flu_to_frd(_v3(msgs, "linear_acceleration")),
            "gyro": flu_to_frd(_v3(msgs, "angular_velocity")),
        }
        has_q = np.array([float(m.orientation_covariance[0]) != -1.0 for m in msgs], dtype=bool)
        if n and has_q.all():
            q = _q(msgs, "orientation")
            if np.all(np.linalg.norm(q, axis=1) > 0.5):
                out["q_ned_from_body"] = q_ned_frd_from_enu_flu(q)
        return out
    if msgtype == "sensor_msgs/msg/MagneticField":
        return {"field": flu_to_frd(_v3(msgs, "magnetic_field"))}
    if msgtype == "sensor_msgs/msg/FluidPressure":
        return {"pressure": _f(msgs, "fluid_pressure")}
    if msgtype == "sensor_msgs/msg/Temperature":
        return {"temperature": _f(msgs, "temperature") + 273.15}
    if msgtype == "std_msgs/msg/Float64":
        return {"value": _f(msgs, "data")}
    if msgtype == "sensor_msgs/msg/NavSatFix":
        cov = np.array([np.asarray(m.position_covariance, dtype=np.float64) for m in msgs])
        cov = cov.reshape(n, 3, 3)
        return {
            "lat": np.deg2rad(_f(msgs, "latitude")),
            "lon": np.deg2rad(_f(msgs, "longitude")),
            "h": _f(msgs, "altitude"),
            "pos_cov": cov_enu_to_ned(cov),
            "pos_cov_type": np.array([int(m.position_covariance_type) for m in msgs], np.int64),
            "fix": np.array([int(m.status.status) for m in msgs], dtype=np.int64),
        }
    if msgtype == "geometry_msgs/msg/TwistStamped":
        return {"v_ned": enu_to_ned(_v3(msgs, "twist.linear"))}
    if msgtype == "geometry_msgs/msg/QuaternionStamped":
        return {"q_ned_from_body": q_ned_frd_from_enu_flu(_q(msgs, "quaternion"))}
    if msgtype == "geometry_msgs/msg/PoseStamped":
        p = np.empty((n, 3))
        for i, m in enumerate(msgs):
            pp = m.pose.position
            p[i] = (pp.x, pp.y, pp.z)
        return {
            "p_ned": enu_to_ned(p),
            "q_ned_from_body": q_ned_frd_from_enu_flu(_q(msgs, "pose.orientation")),
        }
    if msgtype == "geometry_msgs/msg/PointStamped":
        p = np.empty((n, 3))
        for i, m in enumerate(msgs):
            p[i] = (m.point.x, m.point.y, m.point.z)
        return {"p_ned": enu_to_ned(p)}
    if msgtype == "std_msgs/msg/Float64MultiArray":
        if not n:
            return {"value": np.zeros((0,))}
        # No dims: a scalar per sample (jvslam writes scalars so) or a flat vector.
        shape = tuple(int(d.size) for d in msgs[0].layout.dim)
        if not shape and len(msgs[0].data) != 1:
            shape = (len(msgs[0].data),)
        vals = []
        for i, m in enumerate(msgs):
            d = np.asarray(m.data, dtype=np.float64)
            if d.size != int(np.prod(shape)):
                raise DatasetError(
                    f"message {i}: Float64MultiArray has {d.size} values, expected {shape}"
                )
            vals.append(d.reshape(shape))
        return {"value": np.array(vals)}
    return {}


def has_header(msgtype: str) -> bool:
    return msgtype not in ("std_msgs/msg/Float64", "std_msgs/msg/Float64MultiArray")
