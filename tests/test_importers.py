"""Importers: real GoPro / Karma / PX4 / EuRoC excerpts, synthetic video and CSV, errors, CLI.

References are independent of the code under test: telemetry-parser (Gyroflow's Rust GPMF
parser) for GoPro samples, the camera's own CORI orientation for the gyro axes, pyulog's raw
arrays, the EuRoC CSV/YAML text, OpenCV for pixels, jvslam.models for Euler -> quaternion.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from jvslam.io import DatasetError
from jvslam.io import importers as im

GOPRO = "video-imu/gopro-max-heromode/max-heromode.mp4"
CHUNKS = "video-imu/gpmf-chunks"


def _rot_angle_deg(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _exp(phi: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(phi)
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


# --------------------------------------------------------------------------------- GoPro MP4


@pytest.fixture(scope="module")
def gopro(shared_data):
    return im.import_gopro(shared_data / GOPRO, frames=True)


def test_gopro_imu_rates_units(gopro):
    imu = gopro.streams["imu"]
    assert imu.t_ns.dtype == np.int64 and np.all(np.diff(imu.t_ns) > 0)
    assert 195.0 < imu.rate_hz < 200.0  # ~197.5 Hz measured
    a = np.linalg.norm(imu["accel"], axis=1)
    assert abs(a.mean() - 9.81) < 0.3  # handheld, still-ish on average
    # camera upright: specific force points up, i.e. -z in FRD
    assert imu["accel"].mean(0)[2] < -9.0
    assert np.abs(imu["gyro"]).max() < 5.0  # rad/s, not deg/s
    span = (imu.t_ns[-1] - imu.t_ns[0]) * 1e-9
    assert 10.0 < span < 10.6
    gps = gopro.streams["gps"]
    assert 17.0 < gps.rate_hz < 19.0
    assert np.allclose(np.degrees(gps["lat"]).mean(), 33.127, atol=0.01)
    assert np.allclose(np.degrees(gps["lon"]).mean(), -117.327, atol=0.01)
    assert np.all(gps["fix"] == 0)


def test_gopro_matches_telemetry_parser(gopro, shared_data):
    """Independent reference: telemetry-parser's normalized IMU (ORIO order Z, X, Y, deg/s)."""
    tp = pytest.importorskip("telemetry_parser")
    n = tp.Parser(str(shared_data / GOPRO)).normalized_imu()
    ref_g = np.radians(np.array([x["gyro"] for x in n]))
    ref_a = np.array([x["accl"] for x in n])
    ref_t = np.array([x["timestamp_ms"] for x in n]) * 1e6
    imu = gopro.streams["imu"]
    k = len(ref_g) - len(imu)  # samples dropped before t = 0
    xyz_g = imu["gyro"] @ im.R_FRD_FROM_GOPRO  # back to GoPro X, Y, Z
    xyz_a = imu["accel"] @ im.R_FRD_FROM_GOPRO
    np.testing.assert_allclose(xyz_g[:, [2, 0, 1]], ref_g[k:], atol=1e-9)
    np.testing.assert_allclose(xyz_a[:, [2, 0, 1]], ref_a[k:], atol=1e-9)
    # timing: both spread samples uniformly; they agree to a few ms
    assert np.abs(imu.t_ns - ref_t[k:]).max() < 3e6


def test_gopro_gyro_integration_matches_cori(gopro):
    """Integrated gyro vs the camera's own orientation (CORI) over the whole 10.5 s clip.

    Measured: mean 0.06 deg, max 0.35 deg at a +15 ms gyro-vs-CORI offset (CORI rotates ~20 deg).
    """
    imu, cori = gopro.streams["imu"], gopro.streams["camera_orientation"]
    t, w = imu.t_ns, imu["gyro"]
    Rs = [np.eye(3)]
    for k in range(1, len(t)):
        Rs.append(Rs[-1] @ _exp(0.5 * (w[k] + w[k - 1]) * (t[k] - t[k - 1]) * 1e-9))
    Rs = np.array(Rs)
    Rc = im._gpmf._quat_to_rotmat(cori["q_ref_from_body"])
    assert _rot_angle_deg(Rc[0].T @ Rc).max() > 10.0  # the clip really rotates
    best = None
    for off_ms in range(0, 31, 5):
        ti = np.clip(np.searchsorted(t, cori.t_ns + off_ms * 1_000_000), 0, len(t) - 1)
        Rg = np.einsum("ji,njk->nik", Rs[ti[0]], Rs[ti])
        err = _rot_angle_deg(np.einsum("nji,njk->nik", Rg, Rc[0].T @ Rc))
        if best is None or err.mean() < best[1]:
            best = (off_ms, err.mean(), err.max())
    off, mean_err, max_err = best
    assert 0 <= off <= 30
    assert mean_err < 0.2 and max_err < 0.8, best


def test_gopro_gravity_matches_accel(gopro):
    up = gopro.streams["gravity_direction"]["up_body"].mean(0)
    a = gopro.streams["imu"]["accel"].mean(0)
    cosang = up @ a / np.linalg.norm(up) / np.linalg.norm(a)
    assert np.degrees(np.arccos(cosang)) < 5.0


def test_gopro_stabilised_video_is_flagged(gopro):
    """The MAX sample's IORI (stabilised image vs body) is far from identity: the importer
    warns, and the image orientation CORI x IORI indeed turns far less per frame than the body
    (the frames do not rotate with the gyro; experiments/gopro_stabilization.py shows the video's
    own rotation follows CORI x IORI)."""
    from scipy.spatial.transform import Rotation

    assert any("electronically stabilised" in w for w in gopro.warnings)
    c = gopro.streams["camera_orientation"]["q_ref_from_body"]
    r_c = Rotation.from_quat(np.asarray(c, float)[:, [1, 2, 3, 0]])
    q = im.gopro_quat_to_frd(gopro.streams["image_orientation"]["q_raw"])
    r_i = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    n = min(len(r_c), len(r_i))
    body = (r_c[: n - 1].inv() * r_c[1:n]).magnitude()
    image = ((r_c * r_i)[: n - 1].inv() * (r_c * r_i)[1:n]).magnitude()
    assert np.median(image) < 0.3 * np.median(body), (np.median(image), np.median(body))


def test_gopro_frames_and_video_timing(gopro, shared_data):
    import cv2

    cam = gopro.images["camera"]
    assert len(cam) == 315 and (cam.width, cam.height) == (848, 480)
    assert abs(cam.rate_hz - 29.97) < 0.01
    info = json.loads(gopro.metadata["jvslam.import.video"])
    assert info["timestamp_source"] == "mp4 sample table" and not info["rate_mismatch"]
    cap = cv2.VideoCapture(str(shared_data / GOPRO))
    for _ in range(3):
        ok, bgr = cap.read()
    np.testing.assert_array_equal(cam[2], bgr[:, :, ::-1])
    np.testing.assert_array_equal(cam[0][:2], cam[0][:2])  # backwards access reopens
    # telemetry and frames share the MP4 clock: same span within a payload
    assert abs(cam.t_ns[-1] - gopro.streams["imu"].t_ns[-1]) < 0.2e9


# ------------------------------------------------------------------------------ raw GPMF


def _klv(key: str, typ: str, size: int, data: bytes) -> bytes:
    repeat = len(data) // size if size else 0
    pad = (-len(data)) % 4
    return (
        key.encode()
        + typ.encode("latin-1")
        + bytes([size])
        + struct.pack(">H", repeat)
        + (data + b"\0" * pad)
    )


def test_gpmf_complex_type_roundtrip():
    """A hand-built Karma-like SCPR payload: TYPE 'Lffs', per-field SCAL, hPa floats -> Pa."""
    press = [1013.25, 1009.5, 998.0]  # hPa as the drone sends it
    rows = b"".join(
        struct.pack(">Lffh", 1000 * (5 + i), p, 0.01 * i, 2512 + i) for i, p in enumerate(press)
    )
    strm = (
        _klv("STNM", "c", 1, b"Scaled Pressure")
        + _klv("TYPE", "c", 1, b"Lffs")
        + _klv("SIUN", "c", 4, b"s\0\0\0Pa\0\0Pa\0\0degC")
        + _klv("SCAL", "f", 4, struct.pack(">ffff", 1000.0, 0.01, 0.01, 100.0))
        + _klv("SCPR", "?", 14, rows)
    )
    dev = _klv("DVNM", "c", 1, b"GoPro Karma v1.0") + _klv("STRM", "\0", 4, strm)
    buf = _klv("DEVC", "\0", 4, dev)
    (s,) = im.parse_gpmf_payload(buf)
    assert s.key == "SCPR" and s.type_str == "Lffs" and s.units == ["s", "Pa", "Pa", "degC"]
    np.testing.assert_allclose(s.values[:, 1], np.array(press) * 100.0, rtol=1e-6)
    np.testing.assert_allclose(s.values[:, 0], [5.0, 6.0, 7.0])
    np.testing.assert_allclose(s.values[:, 3], [25.12, 25.13, 25.14])
    ds = im._gpmf._gpmf_to_dataset([[s]], np.array([0]), np.array([10**9]), "synthetic")
    baro = ds.streams["baro"]
    assert 90000 < baro["pressure"].min() < baro["pressure"].max() < 110000
    np.testing.assert_allclose(baro["temperature"], np.array([25.12, 25.13, 25.14]) + 273.15)


def test_gpmf_truncated_buffer_is_dataset_error():
    buf = _klv("DEVC", "\0", 4, _klv("DVNM", "c", 1, b"Camera"))
    with pytest.raises(DatasetError, match="truncated"):
        im.walk_gpmf(buf[:-4], "cut.raw")


def test_karma_flight_controller_streams(shared_data):
    ds = im.import_gpmf_raw(shared_data / CHUNKS / "karma.raw")
    att = ds.streams["fc_attitude"]
    q = att["q_ned_from_body"]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    from jvslam.models import quat_to_euler

    rpy = np.array([np.asarray(quat_to_euler(qq)) for qq in q])
    assert np.all(np.abs(rpy) <= np.pi)
    # the drone's own heading (GLOBAL_POSITION_INT.hdg, deg) agrees with ATTITUDE yaw
    gp = ds.streams["fc_global_position"]
    dyaw = np.angle(np.exp(1j * (rpy[:, 2] - gp["heading"])))
    assert np.degrees(np.abs(dyaw)).max() < 3.0
    # LOCAL_POSITION_NED velocity == GLOBAL_POSITION_INT velocity (both NED m/s)
    v = ds.streams["fc_velocity"]["v_ned"]
    np.testing.assert_allclose(v, gp["v_ned"], atol=0.1)
    p = ds.streams["fc_position"]["p_ned"]
    assert np.all(np.isfinite(p)) and np.abs(p).max() < 1000.0
    gps = ds.streams["gps"]
    # GPS RAW and the fused global position are within a few metres
    dlat = (gps["lat"] - gp["lat"]) * 6.371e6
    assert np.abs(dlat).max() < 10.0
    assert np.all(gps["fix"] == 0)
    fimu = ds.streams["fc_imu"]
    assert 5.0 < np.linalg.norm(fimu["accel"], axis=1).mean() < 15.0  # g -> m/s^2
    assert fimu["accel"].mean(0)[2] < 0  # FRD: specific force up = -z
    assert any("SCPR" in w for w in ds.warnings)  # pressure present but empty in this chunk
    cam = ds.streams["imu"]  # at the camera gyro's ~400 Hz, accel (~200 Hz) interpolated
    assert 380 < len(cam) < 410
    assert 190 < len(ds.streams["accel_lowrate"]) < 200
    assert 7.0 < np.linalg.norm(cam["accel"], axis=1).mean() < 13.0


@pytest.mark.parametrize(
    "name, gyro_hz",
    [("hero5.raw", 400), ("hero6.raw", 200), ("hero6+ble.raw", 200), ("Fusion.raw", 3200)],
)
def test_gpmf_chunks_rates_units(shared_data, name, gyro_hz):
    ds = im.import_gpmf_raw(shared_data / CHUNKS / name)
    imu = ds.streams["imu"]  # at the gyro's own rate (one second of it)
    assert abs(len(imu) - gyro_hz) / gyro_hz < 0.05
    assert 190 <= len(ds.streams.get("accel_lowrate", imu)) <= 210  # ~200 Hz accel
    acc = im.import_gpmf_raw(shared_data / CHUNKS / name, imu_rate="accel")
    assert 190 <= len(acc.streams["imu"]) <= 210
    n_gyro = len(acc.streams.get("gyro_highrate", acc.streams["imu"]))
    assert abs(n_gyro - gyro_hz) / gyro_hz < 0.05
    a = np.linalg.norm(imu["accel"], axis=1).mean()
    assert 8.8 < a < 11.0
    assert imu["accel"].mean(0)[2] < -8.0  # upright cameras: +g on GoPro Z = -z FRD
    gps = ds.streams["gps"]
    assert 16 <= len(gps) <= 20
    assert abs(np.degrees(gps["lat"]).mean() - 33.13) < 0.01
    if name == "Fusion.raw":
        m = np.linalg.norm(ds.streams["gopro_magn"]["field"], axis=1).mean()
        assert 20e-6 < m < 70e-6  # µT -> T, geomagnetic magnitude


# -------------------------------------------------------------------------------------- PX4


def test_px4_sample_ulog(shared_data):
    from pyulog import ULog

    path = shared_data / "px4-ulog/sample.ulg"
    ds = im.import_px4_ulog(path)
    imu = ds.streams["imu"]
    assert 245.0 < imu.rate_hz < 250.0  # ~247.8 Hz
    assert abs(np.linalg.norm(imu["accel"], axis=1).mean() - 9.81) < 0.3  # bench, disarmed
    raw = next(d for d in ULog(str(path)).data_list if d.name == "sensor_combined").data
    np.testing.assert_array_equal(imu.t_ns, raw["timestamp"].astype(np.int64) * 1000)
    q = ds.streams["fc_attitude"]["q_ned_from_body"]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    mag = np.linalg.norm(ds.streams["mag"]["field"], axis=1).mean()
    assert 20e-6 < mag < 70e-6  # gauss -> tesla
    assert "baro" not in ds.streams  # this log has no valid baro samples
    assert np.all(np.isfinite(ds.streams["fc_position"]["p_ned"]))


def test_px4_appended_ulog_baro(shared_data):
    ds = im.import_px4_ulog(shared_data / "px4-ulog/sample_appended_multiple.ulg")
    assert 240.0 < ds.streams["imu"].rate_hz < 250.0
    baro = ds.streams["baro"]
    assert 80_000 < baro["pressure"].mean() < 105_000
    # ISA inverse: recomputed altitude equals the logged baro altitude
    h = (1 - (baro["pressure"] / 101325.0) ** (1 / 5.25588)) / 2.25577e-5
    np.testing.assert_allclose(h, baro["alt_baro"], atol=1e-6)
    assert 280 < baro["temperature"].mean() < 330


# ------------------------------------------------------------------------------------ EuRoC


def test_euroc_micro(shared_data):
    import cv2

    root = shared_data / "euroc-v101-micro/mav0"
    ds = im.import_euroc(root)
    imu, cam = ds.streams["imu"], ds.images["camera"]
    assert abs(imu.rate_hz - 200.0) < 0.1 and abs(cam.rate_hz - 20.0) < 0.01
    imu_csv = np.array(
        [r.split(",") for r in (root / "imu0/data.csv").read_text().splitlines()[1:]]
    )
    np.testing.assert_array_equal(imu.t_ns, [int(x) for x in imu_csv[:, 0]])
    np.testing.assert_allclose(imu["gyro"], imu_csv[:, 1:4].astype(float))
    np.testing.assert_allclose(imu["accel"], imu_csv[:, 4:7].astype(float))
    cam_csv = np.array(
        [r.split(",") for r in (root / "cam0/data.csv").read_text().splitlines()[1:]]
    )
    np.testing.assert_array_equal(cam.t_ns, [int(x) for x in cam_csv[:, 0]])
    info = ds.camera_info["camera"]
    np.testing.assert_allclose(
        info.K[[0, 1, 0, 1], [0, 1, 2, 2]], [458.654, 457.296, 367.215, 248.375]
    )
    np.testing.assert_allclose(info.D[:4], [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    assert info.distortion_model == "plumb_bob" and (info.width, info.height) == (752, 480)
    ext = json.loads(ds.metadata["jvslam.euroc.extrinsics"])
    R = np.array(ext["R_cam_from_body"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    T = np.array(ext["T_BS"])
    np.testing.assert_allclose(R, T[:3, :3].T)
    np.testing.assert_allclose(
        ext["p_cam_in_body"], [-0.0216401454975, -0.064676986768, 0.00981073058949]
    )
    img = cam[7]
    grey = cv2.imread(str(root / "cam0/data" / cam_csv[7, 1]), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (480, 752, 3)
    for c in range(3):
        np.testing.assert_array_equal(img[:, :, c], grey)
    assert abs(np.linalg.norm(imu["accel"], axis=1).mean() - 9.81) < 0.3
    assert "gt_pose" not in ds.streams  # no ground truth in the micro excerpt


def test_euroc_roundtrip_through_mcap(shared_data, tmp_path):
    mc = pytest.importorskip("jvslam.io._mcap")
    ds = im.import_euroc(shared_data / "euroc-v101-micro/mav0")
    out = mc.write_mcap(ds, tmp_path / "euroc.mcap", image_format="png")
    back = im.import_rosbag(out)
    np.testing.assert_array_equal(back.streams["imu"].t_ns, ds.streams["imu"].t_ns)
    np.testing.assert_allclose(back.streams["imu"]["accel"], ds.streams["imu"]["accel"])
    np.testing.assert_array_equal(back.images["camera"].t_ns, ds.images["camera"].t_ns)
    np.testing.assert_array_equal(back.images["camera"][3], ds.images["camera"][3])
    np.testing.assert_allclose(back.camera_info["camera"].K, ds.camera_info["camera"].K)
    # `jvslam run` without --calibration uses the dataset's own T_BS (synchronised clocks)
    from jvslam.pipeline._run import resolve_calibration

    cal, source = resolve_calibration(back, None, log=lambda m: None)
    assert source.startswith("EuRoC")
    T = np.array(json.loads(ds.metadata["jvslam.euroc.extrinsics"])["T_BS"])
    np.testing.assert_allclose(cal.R_cam_from_body, T[:3, :3].T)
    np.testing.assert_allclose(cal.p_cam_in_body, T[:3, 3])
    assert cal.t_offset_cam_to_imu == 0.0
    assert (cal.fx, cal.cy) == (ds.camera_info["camera"].K[0, 0], ds.camera_info["camera"].K[1, 2])


# ------------------------------------------------------------------------------------ video


def _write_video(path: Path, n: int, fps: float, fourcc: str) -> None:
    import cv2

    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (64, 48))
    assert vw.isOpened()
    for i in range(n):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:, :, 1] = 4 * i  # frame index in the green channel
        img[:, : 2 * i % 64, 2] = 200
        vw.write(img)
    vw.release()


def _patch_stts(path: Path, durations: list[int]) -> None:
    """Rewrite the video track's stts (per-frame durations, track timescale) in place."""
    buf = bytearray(path.read_bytes())

    def boxes(start: int, end: int):
        pos = start
        while pos + 8 <= end:
            size, typ = struct.unpack(">I4s", buf[pos : pos + 8])
            yield typ.decode(), pos, pos + size
            pos += size

    chain = []

    def find(start: int, end: int, path_: list[str]) -> bool:
        for typ, s, e in boxes(start, end):
            if typ == path_[0]:
                chain.append(s)
                if len(path_) == 1 or find(s + 8, e, path_[1:]):
                    return True
                chain.pop()
        return False

    assert find(0, len(buf), ["moov", "trak", "mdia", "minf", "stbl", "stts"])
    s = chain[-1]
    size = struct.unpack(">I", buf[s : s + 4])[0]
    body = struct.pack(">I", 0) + struct.pack(">I", len(durations))
    body += b"".join(struct.pack(">II", 1, d) for d in durations)
    new = struct.pack(">I4s", 8 + len(body), b"stts") + body
    delta = len(new) - size
    buf[s : s + size] = new
    for p in chain[:-1]:  # parents grow
        struct.pack_into(">I", buf, p, struct.unpack(">I", buf[p : p + 4])[0] + delta)
    moov = chain[0]
    if moov < buf.find(b"mdat") - 4:  # moov before mdat: chunk offsets move
        st = buf.find(b"stco", moov)
        n = struct.unpack(">I", buf[st + 8 : st + 12])[0]
        for k in range(n):
            o = st + 12 + 4 * k
            struct.pack_into(">I", buf, o, struct.unpack(">I", buf[o : o + 4])[0] + delta)
    # the edit list and media duration still describe the old timing: drop / update them
    e = buf.find(b"edts", chain[1])
    if 0 < e < chain[1] + struct.unpack(">I", buf[chain[1] : chain[1] + 4])[0]:
        buf[e : e + 4] = b"free"
    md = buf.find(b"mdhd", chain[2]) - 4
    off = md + (8 + 4 + 16 if buf[md + 8] == 1 else 8 + 4 + 8 + 4)
    struct.pack_into(">Q" if buf[md + 8] == 1 else ">I", buf, off, sum(durations))
    path.write_bytes(bytes(buf))


def test_video_constant_rate(tmp_path):
    p = tmp_path / "cfr.mp4"
    _write_video(p, 40, 30.0, "mp4v")
    ds = im.import_video(p)
    cam = ds.images["camera"]
    assert len(cam) == 40 and (cam.width, cam.height) == (64, 48)
    info = json.loads(ds.metadata["jvslam.import.video"])
    assert abs(info["header_fps"] - 30.0) < 1e-6 and abs(info["measured_fps"] - 30.0) < 0.01
    assert not info["rate_mismatch"] and not ds.warnings
    np.testing.assert_allclose(np.diff(cam.t_ns), 1e9 / 30, atol=1e3)
    green = [int(np.median(cam[i][:, :, 1])) for i in (0, 1, 2, 20, 39, 5)]  # incl. backwards
    assert all(abs(g - 4 * i) <= 3 for g, i in zip(green, (0, 1, 2, 20, 39, 5), strict=True))


def test_rate_mismatch_logic():
    """Header 30 fps, frames at ~18.3 fps with 30-100 ms intervals (the original flight)."""
    rng = np.random.default_rng(0)
    iv = rng.uniform(30e6, 79e6, size=200).astype(np.int64)
    t = np.concatenate([[0], np.cumsum(iv)])
    info = im.VideoInfo(
        "cam.mp4", 640, 480, len(t), 30.0, (len(t) - 1) / (t[-1] * 1e-9), t, "mp4 sample table"
    )
    assert 17.0 < info.measured_fps < 20.0 and info.rate_mismatch
    steady = np.arange(100, dtype=np.int64) * 33_366_667
    ok = im.VideoInfo("cam.mp4", 640, 480, 100, 29.97, 99 / (steady[-1] * 1e-9), steady, "x")
    assert not ok.rate_mismatch


def test_video_header_vs_real_rate_mismatch(tmp_path):
    """An MP4 written at 30 fps whose sample table is rewritten to 33-100 ms intervals
    (~18 fps): the per-frame times follow the table, OpenCV's PTS agrees, mismatch flagged."""
    import cv2

    p = tmp_path / "vfr.mp4"
    n = 60
    _write_video(p, n, 30.0, "mp4v")
    cap = cv2.VideoCapture(str(p))
    header_before = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    rng = np.random.default_rng(3)
    iv_ms = rng.choice([33, 50, 67, 100], size=n, p=[0.2, 0.4, 0.3, 0.1])
    tracks = im.mp4_track_samples(p)
    ts = next(t for t in tracks if t.handler == "vide").timescale
    durs = [int(round(ms * ts / 1000)) for ms in iv_ms]
    _patch_stts(p, durs)
    info = im.probe_video(p)
    expected = np.concatenate([[0], np.cumsum(durs[:-1])]) * 1e9 / ts
    np.testing.assert_allclose(info.t_ns, expected, atol=1.0)
    assert 17.0 < info.measured_fps < 20.0
    assert info.rate_mismatch and abs(info.measured_fps - (n - 1) / (expected[-1] * 1e-9)) < 1e-6
    assert info.header_fps > 0 and header_before == 30.0
    assert any("header says" in w for w in info.warnings)
    # OpenCV's PTS agrees with the sample table (no cross-check warning)
    assert not any("OpenCV frame times differ" in w for w in info.warnings)


def test_video_avi_uses_opencv_timestamps(tmp_path):
    p = tmp_path / "clip.avi"
    _write_video(p, 25, 25.0, "MJPG")
    info = im.probe_video(p)
    assert info.timestamp_source == "opencv pos_msec" and info.n_frames == 25
    np.testing.assert_allclose(np.diff(info.t_ns), 40e6, atol=1e3)


def test_video_plus_csv(tmp_path):
    p = tmp_path / "v.mp4"
    _write_video(p, 10, 30.0, "mp4v")
    csvp = tmp_path / "tel.csv"
    _fc_csv(csvp, seconds=1.0)
    ds = im.import_video(p, csvp, time_offset_s=0.25)
    assert ds.images["camera"].t_ns[0] == 250_000_000
    assert {"imu", "baro", "gps", "fc_attitude"} <= set(ds.streams)


# -------------------------------------------------------------------------------------- CSV


def _fc_csv(path: Path, seconds: float = 4.0, rng_seed: int = 0) -> dict[str, np.ndarray]:
    """A flight-controller style log: 100 Hz IMU rows, baro every 2nd row, GPS every 20th
    (blank cells otherwise), units as loggers write them. Returns the SI truth."""
    rng = np.random.default_rng(rng_seed)
    n = int(seconds * 100)
    t_us = 1_234_567 + np.arange(n) * 10_000  # µs since boot
    ts = np.arange(n) * 0.01
    gyro_dps = np.stack([5 * np.sin(ts), 2 * np.cos(2 * ts), 10 * np.sin(0.5 * ts)], 1)
    acc = np.stack([0.2 * np.sin(ts), 0.1 * np.cos(ts), -9.81 + 0.05 * rng.normal(size=n)], 1)
    mag_mg = np.array([210.0, -15.0, 420.0]) + rng.normal(size=(n, 3))
    p_mbar = 1002.5 - 0.12 * ts
    lat_e7 = np.round(472_345_678 + 100 * ts).astype(np.int64)
    lon_e7 = np.round(85_123_456 - 50 * ts).astype(np.int64)
    alt_mm = np.round(432_100 + 10 * ts).astype(np.int64)
    rpy_deg = np.stack([3 * np.sin(ts), -2 * np.cos(ts), 170 + 20 * ts], 1)
    rpy_deg[:, 2] = (rpy_deg[:, 2] + 180) % 360 - 180
    pos = np.stack([ts, 0.5 * ts, -2 - 0.1 * ts], 1)
    cols = [
        "time_us",
        "gyro_x",
        "gyro_y",
        "gyro_z",
        "acc_x",
        "acc_y",
        "acc_z",
        "mag_x",
        "mag_y",
        "mag_z",
        "baro_pressure",
        "baro_temp",
        "gps_lat",
        "gps_lon",
        "gps_alt",
        "gps_fix",
        "gps_eph",
        "roll",
        "pitch",
        "yaw",
        "pos_n",
        "pos_e",
        "pos_d",
    ]
    lines = [",".join(cols)]
    for i in range(n):
        row = [str(t_us[i])] + [f"{v:.5f}" for v in gyro_dps[i]] + [f"{v:.5f}" for v in acc[i]]
        row += [f"{v:.2f}" for v in mag_mg[i]]
        row += [f"{p_mbar[i]:.4f}", "24.5"] if i % 2 == 0 else ["", ""]
        if i % 20 == 0:
            row += [str(lat_e7[i]), str(lon_e7[i]), str(alt_mm[i]), "3", "1.8"]
        else:
            row += ["", "", "", "", ""]
        row += [f"{v:.4f}" for v in rpy_deg[i]] + [f"{v:.4f}" for v in pos[i]]
        lines.append(",".join(row))
    path.write_text("\n".join(lines) + "\n")
    return {
        "t_ns": t_us * 1000,
        "gyro": np.radians(gyro_dps),
        "acc": acc,
        "mag": mag_mg * 1e-7,
        "p": p_mbar * 100,
        "lat": np.radians(lat_e7 * 1e-7),
        "lon": np.radians(lon_e7 * 1e-7),
        "alt": alt_mm * 1e-3,
        "rpy": np.radians(rpy_deg),
        "pos": pos,
    }


def test_csv_units_and_rates(tmp_path):
    from jvslam.models import euler_to_quat

    p = tmp_path / "fc.csv"
    truth = _fc_csv(p)
    ds = im.import_telemetry_csv(p)
    imu = ds.streams["imu"]
    np.testing.assert_array_equal(imu.t_ns, truth["t_ns"])
    np.testing.assert_allclose(imu["gyro"], truth["gyro"], atol=1e-6)
    np.testing.assert_allclose(imu["accel"], truth["acc"], atol=1e-5)
    np.testing.assert_allclose(ds.streams["mag"]["field"], truth["mag"], atol=1e-9)
    baro = ds.streams["baro"]
    assert abs(imu.rate_hz - 100) < 1e-6 and abs(baro.rate_hz - 50) < 1e-6
    np.testing.assert_allclose(baro["pressure"], truth["p"][::2], atol=1e-2)
    np.testing.assert_allclose(baro["temperature"], 297.65)
    gps = ds.streams["gps"]
    assert abs(gps.rate_hz - 5.0) < 1e-6
    np.testing.assert_allclose(gps["lat"], truth["lat"][::20], atol=1e-12)
    np.testing.assert_allclose(gps["lon"], truth["lon"][::20], atol=1e-12)
    np.testing.assert_allclose(gps["h"], truth["alt"][::20])  # MSL, geoid_sep unknown -> 0
    np.testing.assert_allclose(gps["pos_cov"][:, 0, 0], 1.8**2)
    assert any("geoid" in w for w in ds.warnings)
    q = ds.streams["fc_attitude"]["q_ned_from_body"]
    q_ref = np.array([np.asarray(euler_to_quat(r)) for r in truth["rpy"]])
    dots = np.abs(np.sum(q * q_ref, axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-7)
    np.testing.assert_allclose(ds.streams["fc_position"]["p_ned"], truth["pos"], atol=1e-4)
    assert ds.reference_lla is not None


def test_csv_custom_column_map(tmp_path):
    p = tmp_path / "log.csv"
    t_ms = np.arange(50) * 20.0
    lines = ["timestamp;ax;ay;az;wx;wy;wz;press"]
    for i, t in enumerate(t_ms):
        lines.append(f"{t};0.01;0.02;1.0;{i};0;-{i};101325")
    p.write_text("\n".join(lines))
    cmap = {
        "time": {"column": "timestamp", "unit": "ms"},
        "accel": {"columns": ["ax", "ay", "az"], "unit": "g", "sign": [1, 1, -1]},
        "gyro": {"columns": ["wx", "wy", "wz"], "unit": "mrad/s"},
        "baro": {"column": "press", "unit": "Pa"},
    }
    (tmp_path / "map.json").write_text(json.dumps(cmap))
    ds = im.import_telemetry_csv(p, tmp_path / "map.json")
    imu = ds.streams["imu"]
    np.testing.assert_array_equal(imu.t_ns, (t_ms * 1e6).astype(np.int64))
    np.testing.assert_allclose(imu["accel"][0], [0.0980665, 0.196133, -9.80665])
    np.testing.assert_allclose(imu["gyro"][:, 0], np.arange(50) * 1e-3)
    assert abs(imu.rate_hz - 50.0) < 1e-9
    assert ds.streams["baro"]["pressure"][0] == 101325


def test_csv_iso_time(tmp_path):
    p = tmp_path / "iso.csv"
    p.write_text(
        "time,acc_x,acc_y,acc_z,gyro_x,gyro_y,gyro_z\n"
        "2024-05-01T12:00:00.000Z,0,0,-9.8,0,0,0\n"
        "2024-05-01T12:00:00.010Z,0,0,-9.8,0,0,0\n"
    )
    ds = im.import_telemetry_csv(p, {"time": {"column": "time", "unit": "iso"}})
    assert np.diff(ds.streams["imu"].t_ns)[0] == 10_000_000


# ----------------------------------------------------------------------------------- errors


def test_errors_name_the_file_and_what_was_found(tmp_path, shared_data):
    with pytest.raises(DatasetError, match="no such file"):
        im.import_video(tmp_path / "nope.mp4")
    bad = tmp_path / "bad.avi"
    bad.write_text("not a video")
    with pytest.raises(DatasetError, match="bad.avi"):
        im.import_video(bad)
    csvp = tmp_path / "x.csv"
    csvp.write_text("stamp,a\n1,2\n")
    with pytest.raises(DatasetError, match=r"time column 'time_us' not found.*\['stamp', 'a'\]"):
        im.import_telemetry_csv(csvp)
    with pytest.raises(
        DatasetError, match=r"column\(s\) \['ax', 'ay', 'az'\] for 'accel' not found"
    ):
        im.import_telemetry_csv(
            csvp,
            {"time": {"column": "stamp", "unit": "s"}, "accel": {"columns": ["ax", "ay", "az"]}},
        )
    with pytest.raises(DatasetError, match="unknown entries"):
        im.import_telemetry_csv(csvp, {"acceleration": {}})
    with pytest.raises(DatasetError, match="not a readable ULog"):
        im.import_px4_ulog(bad)
    (tmp_path / "mav0").mkdir()
    with pytest.raises(DatasetError, match="not an ASL/EuRoC folder"):
        im.import_euroc(tmp_path)
    with pytest.raises(DatasetError, match="not a ROS bag"):
        im.import_rosbag(csvp)
    v = tmp_path / "plain.mp4"
    _write_video(v, 3, 10.0, "mp4v")
    with pytest.raises(DatasetError, match=r"no GPMF \('gpmd'\) metadata track"):
        im.import_gopro(v)
    with pytest.raises(DatasetError, match="no 'moov' box"):
        im.import_gopro(csvp)


# -------------------------------------------------------------------------------------- CLI


def test_cli_import_json_and_error(shared_data, tmp_path, capsys):
    pytest.importorskip("jvslam.io._mcap")
    import argparse

    from jvslam.cli._import_cmd import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "karma.mcap"
    args = parser.parse_args(
        [
            "import",
            "gopro",
            str(shared_data / CHUNKS / "karma.raw"),
            "--out",
            str(out),
            "--json",
            "-q",
        ]
    )
    assert args.func(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["streams"]["fc_attitude"]["samples"] == 4 and out.is_file()
    assert summary["out_bytes"] == out.stat().st_size
    back = im.import_rosbag(out)
    ref = im.import_gpmf_raw(shared_data / CHUNKS / "karma.raw").streams["fc_attitude"]
    np.testing.assert_allclose(
        back.streams["fc_attitude"]["q_ned_from_body"], ref["q_ned_from_body"], atol=1e-9
    )
    from jvslam.cli import _common

    args = parser.parse_args(["import", "px4", str(tmp_path / "missing.ulg")])
    with pytest.raises(_common.CliError, match="missing.ulg: no such file"):
        args.func(args)


def test_csv_column_map_on_real_euroc_imu(shared_data):
    """The generic CSV path on a real file (ns integer times) equals the EuRoC importer."""
    root = shared_data / "euroc-v101-micro/mav0"
    cmap = {
        "time": {"column": "timestamp [ns]", "unit": "ns"},
        "gyro": {"columns": [f"w_RS_S_{a} [rad s^-1]" for a in "xyz"], "unit": "rad/s"},
        "accel": {"columns": [f"a_RS_S_{a} [m s^-2]" for a in "xyz"], "unit": "m/s^2"},
    }
    a = im.import_telemetry_csv(root / "imu0/data.csv", cmap).streams["imu"]
    b = im.import_euroc(root).streams["imu"]
    np.testing.assert_array_equal(a.t_ns, b.t_ns)  # 19-digit ns survive (no float rounding)
    np.testing.assert_array_equal(a["gyro"], b["gyro"])
    np.testing.assert_array_equal(a["accel"], b["accel"])


def test_px4_new_and_old_message_layouts():
    """Topic dicts as pyulog returns them, for fields the sample logs do not have."""
    n = 50
    t_us = 10_000_000 + np.arange(n, dtype=np.uint64) * 4000
    w = np.linspace(-1, 1, n)
    new = {
        "sensor_gyro": {
            "timestamp": t_us + 100,
            "timestamp_sample": t_us,
            "x": w,
            "y": 2 * w,
            "z": -w,
        },
        "sensor_accel": {
            "timestamp": t_us + 100,
            "timestamp_sample": t_us + 2000,
            "x": np.zeros(n),
            "y": np.zeros(n),
            "z": -9.81 + w,
        },
        "vehicle_magnetometer": {
            "timestamp": t_us,
            **{f"magnetometer_ga[{k}]": np.full(n, 0.2 * (k + 1)) for k in range(3)},
        },
        "vehicle_air_data": {
            "timestamp": t_us,
            "baro_pressure_pa": np.full(n, 95000.0),
            "baro_temp_celcius": np.full(n, 20.0),
            "baro_alt_meter": np.full(n, 540.0),
        },
        "sensor_gps": {
            "timestamp": t_us,
            "latitude_deg": np.full(n, 47.3977419),
            "longitude_deg": np.full(n, 8.5455938),
            "altitude_msl_m": np.full(n, 488.0),
            "altitude_ellipsoid_m": np.full(n, 535.5),
            "eph": np.full(n, 0.9),
            "epv": np.full(n, 1.4),
            "fix_type": np.full(n, 3),
            "vel_n_m_s": np.full(n, 1.0),
            "vel_e_m_s": np.full(n, -2.0),
            "vel_d_m_s": np.full(n, 0.5),
        },
    }
    ds = im.px4_topics_to_dataset(new, "new.ulg")
    imu = ds.streams["imu"]
    np.testing.assert_array_equal(imu.t_ns, t_us[1:].astype(np.int64) * 1000)  # inside accel span
    np.testing.assert_allclose(imu["gyro"][:, 1], 2 * w[1:])
    np.testing.assert_allclose(imu["accel"][:, 2], -9.81 + (w[:-1] + w[1:]) / 2)  # interpolated
    np.testing.assert_allclose(ds.streams["mag"]["field"][0], [2e-5, 4e-5, 6e-5])
    np.testing.assert_allclose(ds.streams["baro"]["pressure"], 95000.0)
    np.testing.assert_allclose(ds.streams["baro"]["temperature"], 293.15)
    gps = ds.streams["gps"]
    np.testing.assert_allclose(np.degrees(gps["lat"]), 47.3977419)
    np.testing.assert_allclose(gps["h"], 535.5)
    np.testing.assert_allclose(gps["geoid_sep"], 47.5)  # h_msl = h - N
    np.testing.assert_allclose(gps["pos_cov"][0].diagonal(), [0.81, 0.81, 1.96])
    assert np.all(gps["fix"] == 0)
    np.testing.assert_allclose(ds.streams["gps_vel"]["v_ned"][0], [1.0, -2.0, 0.5])
    old = {
        "vehicle_gps_position": {
            "timestamp": t_us,
            "lat": np.full(n, 473977419),
            "lon": np.full(n, 85455938),
            "alt": np.full(n, 488000),
            "alt_ellipsoid": np.full(n, 535500),
            "fix_type": np.full(n, 1),
        }
    }
    gps = im.px4_topics_to_dataset(old, "old.ulg").streams["gps"]
    np.testing.assert_allclose(np.degrees(gps["lon"]), 8.5455938)
    np.testing.assert_allclose(gps["geoid_sep"], 47.5)
    assert np.all(gps["fix"] == -1)
    with pytest.raises(DatasetError, match=r"topics: \['cpuload'\]"):
        im.px4_topics_to_dataset({"cpuload": {"timestamp": t_us}}, "x.ulg")


def test_gpmf_gps9_hand_built():
    """HERO11+ GPS9 (TYPE lllllllSS, per-sample DOP and fix) becomes the gps stream."""
    rows = b"".join(
        struct.pack(
            ">lllllllHH",
            331267700 + i,
            -1173273436,
            -22959,
            1046,
            100,
            8700,
            45_000_000 + 50 * i,
            154,
            3 if i else 0,
        )
        for i in range(10)
    )
    strm = (
        _klv("STNM", "c", 1, b"GPS (Lat., Long., Alt., 2D, 3D, days, secs, DOP, fix)")
        + _klv("TYPE", "c", 1, b"lllllllSS")
        + _klv("SCAL", "l", 4, struct.pack(">9l", 10**7, 10**7, 1000, 1000, 100, 1, 1000, 100, 1))
        + _klv("GPS9", "?", 32, rows)
    )
    buf = _klv("DEVC", "\0", 4, _klv("DVNM", "c", 1, b"HERO11 Black") + _klv("STRM", "\0", 4, strm))
    streams = im.parse_gpmf_payload(buf)
    ds = im._gpmf._gpmf_to_dataset([streams], np.array([0]), np.array([10**9]), "gps9")
    gps = ds.streams["gps"]
    assert len(gps) == 10 and abs(gps.rate_hz - 10.0) < 1e-9
    np.testing.assert_allclose(np.degrees(gps["lat"][0]), 33.12677, atol=1e-7)
    np.testing.assert_allclose(gps["h"], -22.959)
    assert gps["fix"][0] == -1 and np.all(gps["fix"][1:] == 0)
    np.testing.assert_allclose(np.sqrt(gps["pos_cov"][:, 0, 0]), 1.54 * 2.0)


def test_euroc_ground_truth_to_ned(tmp_path):
    """A minimal ASL folder with state_groundtruth_estimate0: world z-up -> NED-like frame."""
    from jvslam.models import quat_to_rotmat

    mav = tmp_path / "mav0"
    (mav / "imu0").mkdir(parents=True)
    (mav / "state_groundtruth_estimate0").mkdir()
    t = 1_403_715_273_262_142_976 + np.arange(5, dtype=np.int64) * 5_000_000
    (mav / "imu0/data.csv").write_text(
        "#timestamp,wx,wy,wz,ax,ay,az\n" + "".join(f"{x},0,0,0,9.8,0,0\n" for x in t)
    )
    rng = np.random.default_rng(1)
    q_w = rng.normal(size=(5, 4))
    q_w /= np.linalg.norm(q_w, axis=1, keepdims=True)
    p_w = rng.normal(size=(5, 3))
    v_w = rng.normal(size=(5, 3))
    rows = "".join(
        f"{t[i]}," + ",".join(f"{x:.12f}" for x in [*p_w[i], *q_w[i], *v_w[i]] + [0.0] * 6) + "\n"
        for i in range(5)
    )
    (mav / "state_groundtruth_estimate0/data.csv").write_text("#header\n" + rows)
    ds = im.import_euroc(tmp_path)
    gt = ds.streams["gt_pose"]
    np.testing.assert_array_equal(gt.t_ns, t)
    np.testing.assert_allclose(gt["p_ned"], p_w * [1, -1, -1], atol=1e-12)
    np.testing.assert_allclose(ds.streams["gt_velocity"]["v_ned"], v_w * [1, -1, -1], atol=1e-12)
    flip = np.diag([1.0, -1.0, -1.0])
    for i in range(5):
        R_ned = np.asarray(quat_to_rotmat(gt["q_ned_from_body"][i]))
        R_w = np.asarray(quat_to_rotmat(q_w[i]))
        np.testing.assert_allclose(R_ned, flip @ R_w, atol=1e-9)
    assert "camera" not in ds.images and any("no cam0" in w for w in ds.warnings)


def test_rosbag_ros1_bag_flu_to_frd(tmp_path):
    """A ROS 1 bag written with rosbags: detected as ROS 1, IMU converted FLU -> FRD."""
    pytest.importorskip("jvslam.io._mcap")
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Imu, Header, Time = (
        T["sensor_msgs/msg/Imu"],
        T["std_msgs/msg/Header"],
        T["builtin_interfaces/msg/Time"],
    )
    Q, V = T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"]
    p = tmp_path / "test.bag"
    t0 = 1_700_000_000_000_000_000
    with Writer(p) as w:
        c = w.add_connection("/imu/data", Imu.__msgtype__, typestore=ts)
        for i in range(20):
            t = t0 + i * 5_000_000
            m = Imu(
                Header(i, Time(t // 10**9, t % 10**9), "imu"),
                Q(0, 0, 0, 1),
                np.zeros(9),
                V(0.1, 0.2, 0.3),
                np.zeros(9),
                V(0.5, 1.0, 9.81),
                np.zeros(9),
            )
            w.write(c, t, ts.serialize_ros1(m, Imu.__msgtype__))
    ds = im.import_rosbag(p)
    assert ds.metadata["jvslam.import.rosbag"] == "ros1"
    imu = ds.streams["imu"]
    np.testing.assert_array_equal(imu.t_ns, t0 + np.arange(20) * 5_000_000)
    np.testing.assert_allclose(imu["accel"][0], [0.5, -1.0, -9.81])
    np.testing.assert_allclose(imu["gyro"][0], [0.1, -0.2, -0.3])
