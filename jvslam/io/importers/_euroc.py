"""EuRoC MAV / ASL folder format (``mav0/``) -> Dataset.

Layout: ``cam0/data.csv`` (``#timestamp [ns],filename``) + ``cam0/data/*.png`` (752x480
greyscale, replicated to RGB on load), ``cam0/sensor.yaml`` (intrinsics ``[fu, fv, cu, cv]``,
``radial-tangential`` distortion ``[k1, k2, p1, p2]``, ``T_BS`` camera -> body),
``imu0/data.csv`` (``timestamp, w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s^2]``), optional
``state_groundtruth_estimate0/data.csv`` (p_RS_R, q_RS_R w-first, v_RS_R, biases).

Frames: EuRoC's body frame *is* the IMU (ADIS16448) frame, and jvslam keeps it as the body
frame as is. It is not FRD-aligned with the MAV's flight direction (on V1_01 the IMU x axis
points mostly up: accel ~ (+9.1, 0.1, -3.7) m/s^2 in the first second). The ground-truth
world frame R (Vicon/Leica, z up) is turned into a NED-like frame by a 180 deg rotation about
its x axis (``p_ned = (x, -y, -z)``, ``q_ned_from_body = (0, 1, 0, 0) * q_RS``), so gravity is
+z as in NED; "north" is EuRoC's x.
Camera extrinsics: ``R_cam_from_body = R_BS^T``, ``p_cam_in_body = t_BS``
(``jvslam.euroc.extrinsics`` metadata, JSON). Camera and IMU are hardware-synchronised on one
clock, so the camera-to-IMU time offset is ~0.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from .._dataset import CameraInfo, Dataset, DatasetError, ImageStream, Stream
from .._validate import clean_stream
from ._summary import use_default_topics

__all__ = ["import_euroc", "read_euroc_sensor_yaml"]


def read_euroc_sensor_yaml(path: str | Path) -> dict[str, object]:
    """Parse an ASL ``sensor.yaml`` (OpenCV ``%YAML:1.0`` flavour) without a YAML library.

    Returns a dict with scalars, lists, and ``T_BS`` as a (4, 4) array when present.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e})") from e
    text = "\n".join(
        line.split("#", 1)[0] if not line.startswith("%") else "" for line in text.splitlines()
    )
    out: dict[str, object] = {}
    for m in re.finditer(r"^(\w+):\s*(.*)$", text, re.M):
        key, val = m.group(1), m.group(2).strip()
        if val.startswith("[") and not val.endswith("]"):  # multi-line list
            val = val + text[m.end() :].split("]", 1)[0] + "]"
        if val.startswith("["):
            items = [v.strip() for v in val.strip("[]").replace("\n", " ").split(",") if v.strip()]
            try:
                out[key] = [float(v) for v in items]
            except ValueError:
                out[key] = items
        elif val:
            try:
                out[key] = float(val)
            except ValueError:
                out[key] = val
    tm = re.search(
        r"T_BS:\s*\n\s*cols:\s*(\d+)\s*\n\s*rows:\s*(\d+)\s*\n\s*data:\s*\[([^\]]*)\]", text
    )
    if tm:
        vals = [float(v) for v in tm.group(3).replace("\n", " ").split(",") if v.strip()]
        out["T_BS"] = np.array(vals).reshape(int(tm.group(2)), int(tm.group(1)))
    return out


def _read_csv(
    path: Path, min_cols: int, strict: bool, warns: list[str], text_col: int | None = None
) -> tuple[np.ndarray, list[list[str]], np.ndarray]:
    """Rows of an ASL ``data.csv``: (int64 timestamps, the other cells as strings, line
    numbers).

    Bad input follows the MCAP reader's policy: a malformed row (unreadable bytes, too few
    cells, a timestamp that is not an integer, a number that does not parse) is dropped with
    a counted warning naming the file and line; a truncated last line likewise; ``strict``
    raises DatasetError instead. NaN cells pass here and are dropped by ``clean_stream``.
    ``text_col``: index (after the timestamp) of a cell that is text (the image file name).
    """
    if not path.is_file():
        have = sorted(p.name for p in path.parent.iterdir()) if path.parent.is_dir() else []
        raise DatasetError(f"{path}: missing (found in {path.parent}: {have})")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e.strerror})") from None
    t: list[int] = []
    rows: list[list[str]] = []
    line_no: list[int] = []
    bad: list[str] = []
    lines = raw.split(b"\n")
    last = max((i for i, x in enumerate(lines) if x.strip()), default=-1)
    for i, b in enumerate(lines):
        ln = i + 1
        try:
            line = b.decode("utf-8").strip()
        except UnicodeDecodeError:
            bad.append(f"line {ln}: not text")
            continue
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < min_cols:
            what = "truncated last line" if i == last and not raw.endswith(b"\n") else "row"
            bad.append(f"line {ln}: {what} with {len(parts)} cells, need {min_cols}")
            continue
        try:
            ts = int(parts[0])
            for k, c in enumerate(parts[1:min_cols]):
                if k != text_col:
                    float(c)
        except ValueError as e:
            bad.append(f"line {ln}: {e}")
            continue
        t.append(ts)
        rows.append(parts[1:])
        line_no.append(ln)
    if bad:
        more = f"; ... {len(bad) - 3} more" if len(bad) > 3 else ""
        msg = f"{path}: {len(bad)} malformed row(s) (first: {'; '.join(bad[:3])}{more})"
        if strict:
            raise DatasetError(msg)
        warns.append(msg + "; dropped")
    if not rows:
        raise DatasetError(f"{path}: no data rows")
    return np.asarray(t, np.int64), rows, np.asarray(line_no, np.int64)


def _numeric(rows: list[list[str]], n: int) -> np.ndarray:
    return np.array([[float(c) for c in r[:n]] for r in rows], np.float64).reshape(-1, n)


def _png_loader(files: list[Path]):
    def load(i: int) -> np.ndarray:
        import cv2

        img = cv2.imread(str(files[i]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(f"{files[i]}: cannot be read as an image")
        if img.dtype != np.uint8:
            img = (img / 256).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
        if img.ndim == 2:
            return np.repeat(img[:, :, None], 3, axis=2)
        return np.ascontiguousarray(img[:, :, 2::-1])

    return load


def import_euroc(path: str | Path, camera: str = "cam0", strict: bool = False) -> Dataset:
    """Import an ASL/EuRoC ``mav0`` folder (or its parent) into a Dataset (see module doc).

    Every CSV is validated (``_read_csv`` and ``jvslam.io._validate.clean_stream``): malformed
    or truncated rows, NaN samples, duplicate stamps and stamps going back are dropped or
    sorted with counted warnings in ``Dataset.warnings``; ``strict=True`` raises DatasetError.
    """
    root = Path(path)
    if (root / "mav0").is_dir():
        root = root / "mav0"
    if not root.is_dir():
        raise DatasetError(f"{path}: no such folder")
    found = sorted(p.name for p in root.iterdir())
    if not (root / "imu0").is_dir() and not (root / camera).is_dir():
        raise DatasetError(
            f"{root}: not an ASL/EuRoC folder: no imu0/ or {camera}/ (found: {found})"
        )
    ds = Dataset(source=str(root))
    imu_dir = root / "imu0"
    warns = ds.warnings
    if imu_dir.is_dir():
        f = imu_dir / "data.csv"
        t, rows, lines = _read_csv(f, 7, strict, warns)
        v = _numeric(rows, 6)
        t, fields, _k = clean_stream(
            t,
            {"gyro": v[:, 0:3], "accel": v[:, 3:6]},
            where=str(f),
            strict=strict,
            warnings_out=warns,
            message_index=lines,
            index_name="line",
        )
        ds.streams["imu"] = Stream("imu", t, fields, "/imu0", "imu0")
        if (imu_dir / "sensor.yaml").is_file():
            y = read_euroc_sensor_yaml(imu_dir / "sensor.yaml")
            noise = {
                k: y[k]
                for k in (
                    "gyroscope_noise_density",
                    "gyroscope_random_walk",
                    "accelerometer_noise_density",
                    "accelerometer_random_walk",
                    "rate_hz",
                )
                if k in y
            }
            ds.metadata["jvslam.euroc.imu_noise"] = json.dumps(noise)
    else:
        ds.warnings.append(f"{root}: no imu0/ folder")
    cam_dir = root / camera
    if cam_dir.is_dir():
        f = cam_dir / "data.csv"
        t, rows, lines = _read_csv(f, 2, strict, warns, text_col=0)
        t, _f, kept = clean_stream(
            t,
            {},
            where=str(f),
            strict=strict,
            warnings_out=warns,
            message_index=lines,
            index_name="line",
        )
        files = [cam_dir / "data" / rows[int(k)][0] for k in kept]
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise DatasetError(
                f"{cam_dir / 'data'}: {len(missing)} image(s) listed in data.csv "
                f"are missing, e.g. {missing[:3]}"
            )
        yml = cam_dir / "sensor.yaml"
        if not yml.is_file():
            raise DatasetError(f"{yml}: missing (camera calibration)")
        y = read_euroc_sensor_yaml(yml)
        try:
            fu, fv, cu, cv = (float(x) for x in y["intrinsics"])
            w, h = (int(x) for x in y["resolution"])
        except (KeyError, ValueError, TypeError) as e:
            raise DatasetError(
                f"{yml}: needs 'intrinsics: [fu, fv, cu, cv]' and 'resolution: "
                f"[w, h]' (found keys: {sorted(y)})"
            ) from e
        model = str(y.get("distortion_model", "radial-tangential"))
        d = np.asarray(y.get("distortion_coefficients", []), np.float64)
        dm = {
            "radial-tangential": "plumb_bob",
            "radtan": "plumb_bob",
            "equidistant": "equidistant",
        }.get(model)
        if dm is None:
            raise DatasetError(
                f"{yml}: unsupported distortion_model {model!r} (radial-tangential, equidistant)"
            )
        if dm == "plumb_bob" and d.size == 4:
            d = np.concatenate([d, [0.0]])  # OpenCV k1, k2, p1, p2, k3
        K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
        ds.camera_info["camera"] = CameraInfo(w, h, K, d, dm, f"{camera}_optical")
        ds.images["camera"] = ImageStream(
            t, _png_loader(files), w, h, "mono8", f"/{camera}", f"{camera}_optical"
        )
        T_BS = y.get("T_BS")
        if isinstance(T_BS, np.ndarray) and T_BS.shape == (4, 4):
            R_bs = T_BS[:3, :3]
            ds.metadata["jvslam.euroc.extrinsics"] = json.dumps(
                {
                    "R_cam_from_body": R_bs.T.tolist(),
                    "p_cam_in_body": T_BS[:3, 3].tolist(),
                    "T_BS": T_BS.tolist(),
                    "note": "T_BS maps camera to body (IMU) coordinates",
                }
            )
        else:
            ds.warnings.append(f"{yml}: no T_BS extrinsics")
    else:
        ds.warnings.append(f"{root}: no {camera}/ folder")
    gt_dir = root / "state_groundtruth_estimate0"
    if (gt_dir / "data.csv").is_file():
        f = gt_dir / "data.csv"
        t, rows, lines = _read_csv(f, 11, strict, warns)
        v = _numeric(rows, 10)
        try:  # the bias columns are informative only: used when every row has them
            v = np.concatenate([v, _numeric([r[10:16] for r in rows], 6)], axis=1)
        except ValueError:
            pass
        t, vf, _k = clean_stream(
            t,
            {"v": v},
            where=str(f),
            strict=strict,
            warnings_out=warns,
            message_index=lines,
            index_name="line",
        )
        v = vf["v"]
        nq = np.linalg.norm(v[:, 3:7], axis=1, keepdims=True)
        if np.any(nq < 0.5):
            msg = f"{f}: {int(np.sum(nq < 0.5))} row(s) with a quaternion of norm < 0.5"
            if strict:
                raise DatasetError(msg)
            warns.append(msg + "; dropped")
            ok = nq[:, 0] >= 0.5
            t, v, nq = t[ok], v[ok], nq[ok]
        q_w = v[:, 3:7] / nq
        # EuRoC world R (z up) -> NED-like: 180 deg about x, R_ned_from_world = diag(1, -1, -1);
        # q_ned_from_body = q_x(pi) * q_world_from_body with q_x(pi) = (0, 1, 0, 0).
        flip = np.array([1.0, -1.0, -1.0])
        w, x, y, z = q_w.T
        q = np.stack([-x, w, -z, y], axis=1)
        q = np.where(q[:, :1] < 0, -q, q)
        ds.streams["gt_pose"] = Stream(
            "gt_pose", t, {"p_ned": v[:, 0:3] * flip, "q_ned_from_body": q}, "/gt/pose", "world"
        )
        ds.streams["gt_velocity"] = Stream(
            "gt_velocity", t, {"v_ned": v[:, 7:10] * flip}, "/gt/vel"
        )
        ds.metadata["jvslam.euroc.gt_biases"] = json.dumps(
            {
                "note": "b_w (rad/s), b_a (m/s^2) per row, EuRoC IMU frame",
                "rows": int(len(t)),
                "b_w_mean": v[:, 10:13].mean(0).tolist() if v.shape[1] >= 13 else [],
                "b_a_mean": v[:, 13:16].mean(0).tolist() if v.shape[1] >= 16 else [],
            }
        )
        ds.warnings.append(
            f"{gt_dir}: ground truth rotated from the EuRoC world frame (z up) into a NED-like "
            "frame (x kept, y and z negated); 'north' is the EuRoC world x axis, not geographic"
        )
    ds.metadata["jvslam.euroc.frames"] = json.dumps(
        {
            "body": "EuRoC IMU (ADIS16448) frame, not FRD-aligned with the MAV",
            "world": "NED-like: EuRoC ground-truth frame R rotated 180 deg about x (x, -y, -z)",
        }
    )
    if not ds.streams and not ds.images:
        raise DatasetError(f"{root}: nothing imported (found: {found})")
    return use_default_topics(ds)
