"""Camera IMU telemetry of any format telemetry-parser reads (Gyroflow's parser) -> Dataset.

telemetry-parser (``telemetry_parser.Parser``, Rust, a dependency) reads the gyro/accel that
action cameras, phones, gimbals and flight controllers record: GoPro (GPMF), Sony (rtmd),
Insta360, DJI, Blackmagic / RED / Canon raw metadata, Betaflight blackbox, ArduPilot logs,
Gyroflow ``.gcsv`` and more (its README lists them). ``Parser.normalized_imu()`` returns, for
every sample, ``timestamp_ms``, ``gyro`` (deg/s) and ``accl`` (m/s^2) already scaled and
rotated into telemetry-parser's *normalized* IMU frame (the ``orientation`` string of the file,
e.g. GoPro's ORIO or a gcsv ``orientation,YxZ`` line, applied).

Normalized frame -> jvslam camera-as-body FRD: checked on the GoPro MAX clip against jvslam's
own GPMF decoder, normalized (x, y, z) = GoPro (Z up, X left, Y back), so

    x_frd = -z_n (through the lens), y_frd = -y_n (right), z_frd = -x_n (down)
    R_FRD_FROM_NORMALIZED = [[0, 0, -1], [0, -1, 0], [-1, 0, 0]]

Other brands are normalized by telemetry-parser to the same convention (Gyroflow feeds every
format through one pipeline), but only GoPro and Gyroflow ``.gcsv`` could be checked here (no
Sony / Insta360 / DJI / blackbox sample file is in ``../shared/data`` or ships with the
package): ``imu_orientation`` (Gyroflow's "IMU orientation" string, e.g. ``"yXZ"``) remaps the
normalized axes first when a camera's mounting differs. Times: ms on the file's own clock; for
a video with embedded telemetry that is the video's media clock (frames stamped from the
container, first frame 0).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._dataset import Dataset, DatasetError, Stream
from ._summary import use_default_topics

__all__ = ["import_camera", "R_FRD_FROM_NORMALIZED"]

#: jvslam FRD body from telemetry-parser's normalized IMU frame (verified on GoPro GPMF).
R_FRD_FROM_NORMALIZED = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])

_VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".insv", ".mxf", ".avi", ".mkv", ".360", ".lrv")


def _orientation_matrix(spec: str) -> np.ndarray:
    """Gyroflow IMU-orientation string (3 letters from X/Y/Z, lower case = negated) -> R with
    ``v_out = R @ v_in``: output axis k is input axis ``spec[k]``."""
    if len(spec) != 3 or sorted(spec.upper()) != ["X", "Y", "Z"]:
        raise ValueError(
            f"imu_orientation must be a permutation of X, Y, Z like 'yXZ', got {spec!r}"
        )
    R = np.zeros((3, 3))
    for k, c in enumerate(spec):
        R[k, "XYZ".index(c.upper())] = -1.0 if c.islower() else 1.0
    return R


def import_camera(
    path: str | Path, frames: bool = True, imu_orientation: str | None = None
) -> Dataset:
    """Import the IMU (and, for videos, the frames) of any file telemetry-parser reads.

    Args:
        path: a camera video with embedded telemetry, or a telemetry log (.gcsv, .bbl, .bin ...).
        frames: for video files, also import the frames (real per-frame timestamps).
        imu_orientation: optional remap of telemetry-parser's normalized axes (Gyroflow's
            IMU-orientation string) before the fixed normalized -> FRD rotation.

    Returns:
        Dataset with ``imu`` (camera-as-body FRD, rad/s and m/s^2; ``camera_gyro`` when there
        is no accelerometer), ``mag`` when the file has one (µT -> T), ``camera`` frames for
        videos, and
        ``jvslam.import.camera`` metadata (camera, model, axis conventions).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        import telemetry_parser
    except ImportError as e:  # pragma: no cover - a declared dependency
        raise DatasetError(f"{path}: telemetry-parser is not installed ({e})") from None
    try:
        parser = telemetry_parser.Parser(str(path))
        imu = parser.normalized_imu()
    except Exception as e:  # noqa: BLE001 - Rust errors arrive as OSError / RuntimeError
        raise DatasetError(
            f"{path}: telemetry-parser cannot read this file ({type(e).__name__}: {e}); it "
            "reads camera telemetry (GoPro, Sony, Insta360, DJI, Blackmagic, RED, ...), "
            "Betaflight blackbox, ArduPilot and Gyroflow .gcsv logs"
        ) from None
    camera, model = str(parser.camera or ""), str(parser.model or "")
    rows = [x for x in imu if x.get("gyro") is not None and x.get("timestamp_ms") is not None]
    if not rows:
        raise DatasetError(
            f"{path}: telemetry-parser found no gyroscope samples (camera {camera!r} {model!r})"
        )
    t_ms = np.array([float(x["timestamp_ms"]) for x in rows])
    gyro = np.radians(np.array([x["gyro"] for x in rows], np.float64))
    has_acc = all(x.get("accl") is not None for x in rows)
    acc = np.array([x["accl"] for x in rows], np.float64) if has_acc else None
    R = R_FRD_FROM_NORMALIZED
    if imu_orientation:
        try:
            R = R @ _orientation_matrix(imu_orientation)
        except ValueError as e:
            raise DatasetError(f"{path}: {e}") from None
    t_ns = np.round(t_ms * 1e6).astype(np.int64)
    ds = Dataset(source=str(path))
    from .._validate import clean_stream

    def clean(f: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        t, out, _k = clean_stream(
            t_ns, f, where=str(path), strict=False, warnings_out=ds.warnings, index_name="sample"
        )
        return t, out

    if acc is not None:
        t, f = clean({"gyro": gyro @ R.T, "accel": acc @ R.T})
        ds.streams["imu"] = Stream("imu", t, f, "/camera/imu", "camera_imu")
    else:
        t, f = clean({"gyro": gyro @ R.T})
        ds.streams["camera_gyro"] = Stream("camera_gyro", t, f, "/camera/gyro", "camera_imu")
        ds.warnings.append(f"{path}: no accelerometer samples: gyro only, as 'camera_gyro'")
    mag_rows = [x.get("magn") for x in rows]
    if mag_rows and all(m is not None for m in mag_rows):
        t, f = clean({"field": np.array(mag_rows, np.float64) * 1e-6 @ R.T})  # µT -> T
        ds.streams["mag"] = Stream("mag", t, f, "/camera/mag", "camera_imu")
    ds.metadata["jvslam.import.camera"] = json.dumps(
        {
            "reader": "telemetry-parser normalized_imu",
            "camera": camera,
            "model": model,
            "samples": len(rows),
            "R_frd_from_normalized": R.tolist(),
            "imu_orientation": imu_orientation or "",
            "note": "normalized -> FRD verified on GoPro GPMF only (docs/importers.md)",
        }
    )
    if camera.lower() != "gopro":
        ds.warnings.append(
            f"{path}: {camera} {model}: telemetry-parser's normalized axes -> FRD was verified "
            "on GoPro only; check the gravity direction (upright camera: accel z ~ -9.8) and "
            "set imu_orientation if it differs"
        )
    if frames and path.suffix.lower() in _VIDEO_SUFFIXES:
        from ._video import video_image_stream

        try:
            cam, info = video_image_stream(path)
        except DatasetError as e:
            ds.warnings.append(f"{path}: video frames not imported ({e})")
        else:
            ds.images["camera"] = cam
            ds.metadata["jvslam.import.video"] = json.dumps(info.summary())
            ds.warnings.extend(info.warnings)
    return use_default_topics(ds)
