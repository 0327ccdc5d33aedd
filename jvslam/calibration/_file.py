"""One calibration file for jvslam, OpenCV and ROS: ``read_calibration`` / ``write_calibration``.

The file is plain YAML 1.1 (no ``%YAML:1.0`` directive, no ``!!opencv-matrix`` tags) laid out as
a ROS ``camera_info`` YAML (``camera_calibration_parsers``: ``image_width``, ``image_height``,
``camera_name``, ``camera_matrix``, ``distortion_model``, ``distortion_coefficients``,
``rectification_matrix``, ``projection_matrix``, matrices as ``{rows, cols, data}``), so ROS
tools, PyYAML and ``cv2.FileStorage`` all read it (OpenCV as map nodes:
``fs.getNode("camera_matrix").getNode("data").at(i).real()``). jvslam's extra keys sit beside
them, each with its convention written as a string in the file:

- ``R_cam_from_body`` (3x3): ``v_cam = R_cam_from_body @ v_body``; body FRD, camera x right,
  y down, z forward (docs/conventions.md).
- ``p_cam_in_body`` (3,) m, when known.
- ``t_offset_cam_to_imu`` (s): ``t_imu = t_cam + t_offset_cam_to_imu``. Kalibr's
  ``timeshift_cam_imu`` (``t_imu = t_cam + shift``) is the same number with the same sign, and
  is written as well.
- ``*_std``: one standard deviation of each estimate (same units; rotation as a rotation
  vector std in rad about the camera axes).
- ``distortion_correction``: the RT-SLAM unprojection polynomial of a ``radial`` model.

Reading uses ``cv2.FileStorage`` (OpenCV is a dependency), so every file this writes is
checked to be OpenCV-readable by construction.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Calibration", "CalibrationError", "read_calibration", "write_calibration"]

# ROS name <-> jvslam distortion model (jvslam.models)
_MODELS = {
    "none": "none",
    "plumb_bob": "radtan",
    "radtan": "radtan",
    "radial-tangential": "radtan",
    "equidistant": "fisheye",
    "fisheye": "fisheye",
    "radial": "radial",
}
_ROS_NAME = {"none": "none", "radtan": "plumb_bob", "fisheye": "equidistant", "radial": "radial"}

ROTATION_CONVENTION = (
    "v_cam = R_cam_from_body @ v_body; body FRD (x forward, y right, z down), "
    "camera x right, y down, z forward (optical axis)"
)
OFFSET_CONVENTION = (
    "t_imu = t_cam + t_offset_cam_to_imu (s): a frame stamped t_cam on the camera clock was "
    "exposed at telemetry/IMU time t_cam + t_offset_cam_to_imu; positive = the camera clock "
    "runs behind. Kalibr's timeshift_cam_imu (t_imu = t_cam + shift) is the same number, "
    "same sign."
)


class CalibrationError(ValueError):
    """A calibration file that cannot be read or a calibration that cannot be written; the
    message names the file and the key."""


@dataclass
class Calibration:
    """Camera intrinsics, lens model, mount rotation and clock offset (SI, jvslam frames).

    Attributes:
        width, height: image size in pixels.
        K: (3, 3) camera matrix, pixels (OpenCV: centre of the top-left pixel at (0, 0)).
        distortion_model: "none", "radtan" (OpenCV k1 k2 p1 p2 k3), "fisheye" (OpenCV fisheye
            k1..k4) or "radial" (RT-SLAM k1..kn on r^2..r^2n).
        distortion: (n,) coefficients of that model.
        correction: (m,) RT-SLAM correction polynomial of a radial model, or None.
        R_cam_from_body: (3, 3) or None (``v_cam = R_cam_from_body @ v_body``).
        p_cam_in_body: (3,) m or None.
        t_offset_cam_to_imu: s or None (``t_imu = t_cam + t_offset_cam_to_imu``).
        std: standard deviations by name (``fx``, ``fy``, ``cx``, ``cy``, ``distortion``,
            ``R_cam_from_body`` (3,) rad rotation vector, ``t_offset_cam_to_imu`` s, ...).
        camera_name: ROS camera name.
        info: free-form scalars/strings kept in the file (rms_px, source, method, ...).
    """

    width: int
    height: int
    K: np.ndarray
    distortion_model: str = "radtan"
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))
    correction: np.ndarray | None = None
    R_cam_from_body: np.ndarray | None = None
    p_cam_in_body: np.ndarray | None = None
    t_offset_cam_to_imu: float | None = None
    std: dict[str, Any] = field(default_factory=dict)
    camera_name: str = "camera"
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, np.float64).reshape(3, 3)
        self.distortion = np.asarray(self.distortion, np.float64).reshape(-1)
        model = _MODELS.get(str(self.distortion_model))
        if model is None:
            raise CalibrationError(
                f"unknown distortion model {self.distortion_model!r} "
                f"(known: {sorted(set(_MODELS))})"
            )
        self.distortion_model = model
        if self.correction is not None:
            self.correction = np.asarray(self.correction, np.float64).reshape(-1)
        if self.R_cam_from_body is not None:
            R = np.asarray(self.R_cam_from_body, np.float64).reshape(3, 3)
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                raise CalibrationError("R_cam_from_body is not a rotation matrix")
            self.R_cam_from_body = R
        if self.p_cam_in_body is not None:
            self.p_cam_in_body = np.asarray(self.p_cam_in_body, np.float64).reshape(3)
        if self.t_offset_cam_to_imu is not None:
            self.t_offset_cam_to_imu = float(self.t_offset_cam_to_imu)

    # ---------------------------------------------------------------- conversions
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def camera(self):  # noqa: ANN201 - jvslam.models.Camera (lazy import: jax)
        """The ``jvslam.models.Camera`` (float64 parameters when x64 is on)."""
        import jax.numpy as jnp

        from ..models import Camera, Pinhole, RadialPolynomial

        if self.distortion_model == "radial":
            intr = Pinhole(
                jnp.asarray(self.fx), jnp.asarray(self.fy), jnp.asarray(self.cx),
                jnp.asarray(self.cy), self.width, self.height,
            )  # fmt: skip
            corr = None if self.correction is None else jnp.asarray(self.correction)
            return Camera(intr, RadialPolynomial(jnp.asarray(self.distortion), corr))
        return Camera.from_opencv(
            self.K, self.distortion, self.width, self.height, self.distortion_model
        )

    @classmethod
    def from_camera(cls, camera, **kw: Any) -> Calibration:  # noqa: ANN001
        """From a ``jvslam.models.Camera`` (any keyword of the dataclass may be added)."""
        from ..models import Equidistant, NoDistortion, RadialPolynomial, RadTan

        K = np.asarray(camera.intrinsics.K(), np.float64)
        d = camera.distortion
        if isinstance(d, RadTan):
            model, coeffs, corr = "radtan", np.asarray(d.coeffs), None
        elif isinstance(d, Equidistant):
            model, coeffs, corr = "fisheye", np.asarray(d.k), None
        elif isinstance(d, RadialPolynomial):
            model, coeffs = "radial", np.asarray(d.k)
            corr = None if d.correction is None else np.asarray(d.correction)
        elif isinstance(d, NoDistortion):
            model, coeffs, corr = "none", np.zeros(0), None
        else:
            raise CalibrationError(f"cannot store distortion {type(d).__name__}")
        return cls(camera.width, camera.height, K, model, coeffs, corr, **kw)

    @classmethod
    def from_camera_info(cls, info, **kw: Any) -> Calibration:  # noqa: ANN001
        """From a ``jvslam.io.CameraInfo``."""
        return cls(info.width, info.height, info.K, info.distortion_model, info.D, **kw)

    def replace(self, **kw: Any) -> Calibration:
        return dataclasses.replace(self, **kw)


# -------------------------------------------------------------------- writing
def _num(x: float) -> str:
    x = float(x)
    if not math.isfinite(x):
        return ".nan" if math.isnan(x) else (".inf" if x > 0 else "-.inf")
    if x == int(x) and abs(x) < 1e15:
        return f"{x:.1f}"
    return repr(x)


def _matrix(name: str, a: np.ndarray, rows: int, cols: int) -> list[str]:
    vals = ", ".join(_num(v) for v in np.asarray(a, np.float64).ravel())
    return [f"{name}:", f"  rows: {rows}", f"  cols: {cols}", f"  data: [{vals}]"]


def _quote(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"  # OpenCV FileStorage has no booleans
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return _num(v)
    return _quote(str(v))


def write_calibration(path: str | Path, calibration: Calibration) -> Path:
    """Write ``calibration`` as ROS camera_info YAML plus jvslam keys (see module docstring).

    Returns the path. Raises ``CalibrationError`` when the file cannot be written.
    """
    c = calibration
    path = Path(path)
    ros_model = _ROS_NAME[c.distortion_model]
    P = np.zeros((3, 4))
    P[:, :3] = c.K
    lines = [
        "# jvslam calibration: ROS camera_info layout (camera_calibration_parsers), readable by",
        "# cv2.FileStorage and any YAML parser; jvslam keys below state their conventions.",
        f"image_width: {int(c.width)}",
        f"image_height: {int(c.height)}",
        f"camera_name: {_quote(c.camera_name)}",
        *_matrix("camera_matrix", c.K, 3, 3),
        f"distortion_model: {ros_model}",
        *_matrix("distortion_coefficients", c.distortion, 1, c.distortion.shape[0]),
        *_matrix("rectification_matrix", np.eye(3), 3, 3),
        *_matrix("projection_matrix", P, 3, 4),
        "pixel_convention: " + _quote("OpenCV: centre of the top-left pixel at (0, 0)"),
    ]
    if c.distortion_model == "radial":
        lines.append(
            "distortion_model_definition: "
            + _quote("RT-SLAM radial: xy_d = xy_n (1 + k1 r^2 + ... + kn r^2n), r = |xy_n|")
        )
    if c.correction is not None:
        lines += _matrix("distortion_correction", c.correction, 1, c.correction.shape[0])
        lines.append(
            "distortion_correction_definition: "
            + _quote("xy_n ~= xy_d (1 + c1 rd^2 + ... + cm rd^2m), rd = |xy_d|")
        )
    if c.R_cam_from_body is not None:
        lines += _matrix("R_cam_from_body", c.R_cam_from_body, 3, 3)
        lines.append("R_cam_from_body_convention: " + _quote(ROTATION_CONVENTION))
    if c.p_cam_in_body is not None:
        lines += _matrix("p_cam_in_body", c.p_cam_in_body, 3, 1)
        lines.append("p_cam_in_body_convention: " + _quote("camera centre in body FRD, m"))
    if c.t_offset_cam_to_imu is not None:
        lines.append(f"t_offset_cam_to_imu: {_num(c.t_offset_cam_to_imu)}")
        lines.append("t_offset_cam_to_imu_convention: " + _quote(OFFSET_CONVENTION))
        lines.append(f"timeshift_cam_imu: {_num(c.t_offset_cam_to_imu)}")
    for k, v in c.std.items():
        a = np.asarray(v, np.float64)
        if a.ndim == 0:
            lines.append(f"{k}_std: {_num(a)}")
        else:
            lines += _matrix(f"{k}_std", a, 1, a.size)
    if c.std:
        lines.append(
            "std_convention: "
            + _quote("one standard deviation; R_cam_from_body_std: rad, rotation vector "
                     "about the camera axes (R_true = exp(delta) R_cam_from_body)")  # fmt: skip
        )
    for k, v in c.info.items():
        if isinstance(v, list | tuple | np.ndarray):
            a = np.asarray(v, np.float64)
            lines += _matrix(f"info_{k}", a, 1, a.size)
        else:
            lines.append(f"info_{k}: {_scalar(v)}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(lines) + "\n")
    except OSError as e:
        raise CalibrationError(f"{path}: cannot write ({e.strerror or e})") from e
    return path


# -------------------------------------------------------------------- reading
def _node_array(fs, key: str, path: Path) -> np.ndarray | None:  # noqa: ANN001
    n = fs.getNode(key)
    if n.empty() or n.isNone():
        return None
    if n.isMap():
        d = n.getNode("data")
        if d.empty():
            m = n.mat()  # an !!opencv-matrix (OpenCV-written files)
            if m is None:
                raise CalibrationError(f"{path}: key {key!r} has no data")
            return np.asarray(m, np.float64)
        vals = [d.at(i).real() for i in range(d.size())] if d.isSeq() else [d.real()]
        rows, cols = int(n.getNode("rows").real() or 0), int(n.getNode("cols").real() or 0)
        a = np.asarray(vals, np.float64)
        if rows * cols == a.size and rows > 0:
            a = a.reshape(rows, cols)
        return a
    if n.isSeq():
        return np.asarray([n.at(i).real() for i in range(n.size())], np.float64)
    if n.isReal() or n.isInt():
        return np.asarray(n.real(), np.float64)
    raise CalibrationError(f"{path}: key {key!r} is not numeric")


def _scalar_node(fs, key: str):  # noqa: ANN001, ANN202
    n = fs.getNode(key)
    if n.empty() or n.isNone():
        return None
    if n.isString():
        return n.string()
    if n.isInt():
        return int(n.real())
    if n.isReal():
        return float(n.real())
    return None


def read_calibration(path: str | Path) -> Calibration:
    """Read a calibration YAML written by ``write_calibration``, a ROS camera_info YAML, or an
    OpenCV FileStorage file with ``camera_matrix`` / ``distortion_coefficients`` (e.g.
    OpenCV's ``calibration.cpp`` output). Missing jvslam keys stay None.

    Raises ``CalibrationError`` (one line naming the file and key) on a missing file, a file
    OpenCV cannot parse, or missing / malformed required keys.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file not found: {path}")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        ok = fs.isOpened()
    except (cv2.error, SystemError) as e:  # cv2 raises SystemError on some parse errors
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else "parse error"
        raise CalibrationError(f"{path}: not a readable YAML/OpenCV file ({msg})") from None
    if not ok or not fs.root().isMap():
        raise CalibrationError(f"{path}: not a readable YAML/OpenCV file")
    try:
        K = _node_array(fs, "camera_matrix", path)
        if K is None:
            raise CalibrationError(f"{path}: missing key 'camera_matrix'")
        if K.size != 9:
            raise CalibrationError(f"{path}: camera_matrix must have 9 values, got {K.size}")
        w, h = _scalar_node(fs, "image_width"), _scalar_node(fs, "image_height")
        if not isinstance(w, int | float) or not isinstance(h, int | float):
            raise CalibrationError(f"{path}: missing key 'image_width' / 'image_height'")
        D = _node_array(fs, "distortion_coefficients", path)
        D = np.zeros(0) if D is None else D.ravel()
        model = _scalar_node(fs, "distortion_model")
        if model is None:
            model = "radtan" if D.size else "none"
        if str(model) not in _MODELS:
            raise CalibrationError(
                f"{path}: unknown distortion_model {model!r} (known: {sorted(set(_MODELS))})"
            )
        if _MODELS[str(model)] == "radtan" and D.size not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"{path}: plumb_bob needs 4 or 5 coefficients, got {D.size}")
        R = _node_array(fs, "R_cam_from_body", path)
        p = _node_array(fs, "p_cam_in_body", path)
        corr = _node_array(fs, "distortion_correction", path)
        t_off = _scalar_node(fs, "t_offset_cam_to_imu")
        if t_off is None:
            t_off = _scalar_node(fs, "timeshift_cam_imu")
        if t_off is not None and not isinstance(t_off, int | float):
            raise CalibrationError(f"{path}: t_offset_cam_to_imu must be a number")
        std: dict[str, Any] = {}
        info: dict[str, Any] = {}
        for key in fs.root().keys():
            if key.endswith("_std"):
                a = _node_array(fs, key, path)
                std[key[:-4]] = float(a) if a.ndim == 0 else a.ravel()
            elif key.startswith("info_"):
                v = _scalar_node(fs, key)
                info[key[5:]] = v if v is not None else _node_array(fs, key, path).ravel()
        name = _scalar_node(fs, "camera_name")
    finally:
        fs.release()
    try:
        return Calibration(
            int(w), int(h), K.reshape(3, 3), str(model), D, corr,
            None if R is None else R.reshape(3, 3), None if p is None else p.ravel(),
            None if t_off is None else float(t_off), std,
            str(name) if name is not None else "camera", info,
        )  # fmt: skip
    except CalibrationError as e:
        raise CalibrationError(f"{path}: {e}") from None
    except ValueError as e:
        raise CalibrationError(f"{path}: {e}") from None
