"""Regression tests for data that was lost or distorted on real / damaged files (issue 13).

Each test cuts, corrupts or writes a small file and checks the property the fix restores.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from jvslam.io import Dataset, DatasetError, Stream, read_mcap, write_mcap

T0 = 1_700_000_000_000_000_000


def _imu_dataset(n: int = 4000, seed: int = 0) -> Dataset:
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    return Dataset(
        {
            "imu": Stream("imu", t, {"accel": rng.normal(size=(n, 3)), "gyro": rng.normal(size=(n, 3))}),
            "mag": Stream("mag", t[::4], {"field": rng.normal(size=(n // 4, 3)) * 5e-5}),
        },
        source="test",
    )


def _chunks(path: Path) -> list:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


def _read_quiet(path: Path, **kw) -> Dataset:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_mcap(path, **kw)


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_flipped_byte_in_first_chunk_loses_only_that_chunk(tmp_path: Path, compression: str):
    """Schemas/channels live in the first chunk that uses them; the summary repeats them."""
    ds = _imu_dataset()
    p = write_mcap(ds, tmp_path / "x.mcap", chunk_size=16384, compression=compression)
    ci = _chunks(p)
    assert len(ci) >= 8
    data = bytearray(p.read_bytes())
    c0 = ci[0]
    data[c0.chunk_start_offset + c0.chunk_length - 100] ^= 0xFF  # inside chunk 1's records
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    r = _read_quiet(bad)
    assert any("corrupt" in w for w in r.warnings)
    # every message outside chunk 1 survives, bit for bit
    full = _read_quiet(p)
    for name in ("imu", "mag"):
        got, ref = r.streams[name], full.streams[name]
        assert 0.8 * len(ref) < len(got) < len(ref)
        j = np.searchsorted(ref.t_ns, got.t_ns)
        np.testing.assert_array_equal(ref.t_ns[j], got.t_ns)
        for k in ref.fields:
            np.testing.assert_array_equal(ref[k][j], got[k])
    # the loss is reported against the statistics record
    lost = sum(len(full.streams[n]) - len(r.streams[n]) for n in full.streams)
    msg = [w for w in r.warnings if "statistics record" in w]
    assert msg and f"({lost} lost to damage)" in msg[0]


def test_messages_of_undefined_channels_are_counted(tmp_path: Path):
    """Without a readable summary, a damaged first chunk orphans later messages: say how many."""
    ds = _imu_dataset()
    p = write_mcap(ds, tmp_path / "x.mcap", chunk_size=16384, compression="none")
    ci = _chunks(p)
    data = bytearray(p.read_bytes())
    data[ci[0].chunk_start_offset + ci[0].chunk_length - 100] ^= 0xFF
    data = data[: ci[-1].chunk_start_offset + ci[-1].chunk_length]  # no summary, no footer
    bad = tmp_path / "nosummary.mcap"
    bad.write_bytes(bytes(data))
    r = _read_quiet(bad)
    full = _read_quiet(p)
    n_read = sum(len(s) for s in r.streams.values())
    msg = [w for w in r.warnings if "channel's definition was not found" in w]
    assert msg
    n_dropped = int(msg[0].split(": ")[1].split(" ")[0])
    n_chunk0 = sum(int(np.sum(s.t_ns <= ci[0].message_end_time)) for s in full.streams.values())
    assert n_read + n_dropped + n_chunk0 == sum(len(s) for s in full.streams.values())


# --------------------------------------------------------------------------------- GoPro GPMF

GOPRO = "video-imu/gopro-max-heromode/max-heromode.mp4"


def _gpmd_stts_last(src: Path, dst: Path, delta: int) -> int:
    """Copy an MP4 with the gpmd track's last stts delta set to ``delta`` (in place, same size)."""
    import struct

    from jvslam.io.importers._gpmf import _find

    buf = bytearray(src.read_bytes())
    with open(src, "rb") as f:
        moov = _find(f, 0, len(buf), ["moov"])[0]
        for ts, te in _find(f, *moov, ["trak"]):
            stbl = _find(f, ts, te, ["mdia", "minf", "stbl"])[0]
            sd = _find(f, *stbl, ["stsd"])[0][0]
            if bytes(buf[sd + 12 : sd + 16]) != b"gpmd":
                continue
            st = _find(f, *stbl, ["stts"])[0][0]
            ne = struct.unpack(">I", buf[st + 4 : st + 8])[0]
            last = st + 8 + 8 * (ne - 1)
            cnt, old = struct.unpack(">II", buf[last : last + 8])
            assert cnt == 1
            struct.pack_into(">I", buf, last + 4, delta)
            dst.write_bytes(bytes(buf))
            return old
    raise AssertionError("no gpmd track")


def test_stream_clock_with_short_last_payload():
    """True clock 199.8 Hz; 10 full payloads of 1.001 s and a last one holding 0.07 s whose
    stts still says 1.001 s: the fit must not stretch the clock."""
    from jvslam.io.importers import stream_times_ns

    rate, dur = 199.8, 1_001_000_000
    t_true = np.arange(int(10.07 * rate)) / rate * 1e9  # sample k at k / rate
    start = np.arange(11) * dur
    counts = np.histogram(t_true, bins=np.append(start, 11 * dur))[0]
    assert counts[-1] < 20
    t = stream_times_ns(counts, start, np.full(11, dur))
    # sample k is somewhere in [its true time, + one period) since payload starts are not
    # sample-aligned; the fitted clock is within one period everywhere, drift-free
    assert np.abs(t - t_true).max() < 1e9 / rate
    slope = np.polyfit(np.arange(len(t)), t, 1)[0]
    assert abs(1e9 / slope / rate - 1) < 2e-4
    # a payload that could not be decoded: same clock on both sides of the gap
    c2 = counts.copy()
    c2[4] = 0
    valid = np.ones(11, bool)
    valid[4] = False
    t2 = stream_times_ns(c2, start, np.full(11, dur), valid=valid)
    keep = np.ones(len(t_true), bool)
    keep[counts[:4].sum() : counts[:5].sum()] = False
    assert np.abs(t2 - t_true[keep]).max() < 1e9 / rate


@pytest.fixture(scope="module")
def gopro_short_last(shared_data, tmp_path_factory):
    """The MAX clip with its last payload's stts duration set to the nominal 1.001 s (as
    HERO5 writes it) although it holds 0.53 s of samples."""
    from jvslam.io.importers import import_gopro

    p = tmp_path_factory.mktemp("gopro") / "last1001.mp4"
    assert _gpmd_stts_last(shared_data / GOPRO, p, 1001) == 533
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return import_gopro(shared_data / GOPRO), import_gopro(p)


def test_gopro_one_per_frame_stream_on_the_frames(gopro_short_last):
    import json

    for ds in gopro_short_last:
        cam, cori = ds.images["camera"], ds.streams["camera_orientation"]
        n = min(len(cam), len(cori))
        assert n >= 314
        assert np.abs(cori.t_ns[:n] - cam.t_ns[:n]).max() < 1_000_000  # 1 ms over the clip
        chk = json.loads(ds.metadata["jvslam.import.gpmf"])["per_frame_check"]
        assert chk["camera_orientation"]["max_abs_ms"] < 1.0
        assert not any("drifts" in w for w in ds.warnings)
    a, b = (d.streams["imu"] for d in gopro_short_last)
    np.testing.assert_array_equal(a.t_ns, b.t_ns)  # the nominal last duration changes nothing
    # the rate agrees with the camera's own STMP microsecond stamps to 0.1 %
    meta = json.loads(gopro_short_last[1].metadata["jvslam.import.gpmf"])["streams"]
    acc = meta["GoPro Max/ACCL"]
    assert abs(acc["rate_hz"] / acc["stmp_rate_hz"] - 1) < 1e-3


def test_gopro_short_last_payload_matches_telemetry_parser(gopro_short_last, tmp_path, shared_data):
    """telemetry-parser (Gyroflow's parser) times the patched clip as the original: so do we."""
    tp = pytest.importorskip("telemetry_parser")
    p = tmp_path / "last1001.mp4"
    _gpmd_stts_last(shared_data / GOPRO, p, 1001)
    n = tp.Parser(str(p)).normalized_imu()
    ref_t = np.array([x["timestamp_ms"] for x in n]) * 1e6
    imu = gopro_short_last[1].streams["imu"]
    k = len(ref_t) - len(imu)
    assert 0 <= k <= 3
    assert np.abs(imu.t_ns - ref_t[k:]).max() < 3e6  # was 124 ms with the stretched fit


def test_gopro_multirow_samples_are_one_sample(gopro_short_last):
    """MAX SCEN (6 class rows per sample) and HUES (3 rows) are sampled like YAVG (~9.25 Hz)."""
    ds = gopro_short_last[0]
    y, sc, hu = (ds.streams[f"gpmf_max_{k}"] for k in ("yavg", "scen", "hues"))
    for s, rows in ((sc, 6), (hu, 3)):
        np.testing.assert_array_equal(s.t_ns, y.t_ns)
        assert np.all(s["rows"] == rows) and s["value"].shape == (len(y), rows * 2)
    assert 9.0 < sc.rate_hz < 9.5
    span = (sc.t_ns[-1] - sc.t_ns[0]) * 1e-9
    assert span < 10.6  # within the 10.5 s clip
    # the SCEN probabilities of one sample sum to ~1
    p = sc["value"][:, 1::2].sum(axis=1)
    assert np.abs(p - 1).max() < 0.05


def test_gopro_damaged_payload_is_skipped(shared_data, tmp_path):
    from jvslam.io.importers import import_gopro
    from jvslam.io.importers._gpmf import mp4_track_samples

    src = shared_data / GOPRO
    t = next(t for t in mp4_track_samples(src) if t.codec == "gpmd")
    buf = bytearray(src.read_bytes())
    o = int(t.offsets[3])
    buf[o + 20 : o + 60] = b"\xff" * 40
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(bytes(buf))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = import_gopro(src, frames=False)
        ds = import_gopro(bad, frames=True)
    w = [x for x in ds.warnings if "payloads damaged and skipped" in x]
    assert w and "1 of 11" in w[0] and "payload 3" in w[0] and str(bad) in w[0]
    assert len(ds.images["camera"]) == 315  # the video survives
    imu, r = ds.streams["imu"], ref.streams["imu"]
    assert 0.85 * len(r) < len(imu) < 0.95 * len(r)
    # the intact payloads' samples: same values at the same times (to the clock fit's ns)
    j = np.clip(np.searchsorted(r.t_ns, imu.t_ns), 1, len(r) - 1)
    j = np.where(np.abs(r.t_ns[j - 1] - imu.t_ns) < np.abs(r.t_ns[j] - imu.t_ns), j - 1, j)
    assert np.abs(r.t_ns[j] - imu.t_ns).max() < 1_000_000  # 1 ms (gyro period 5 ms)
    np.testing.assert_array_equal(r["gyro"][j], imu["gyro"])


def test_raw_gpmf_truncated_keeps_streams_before_the_cut(shared_data, tmp_path):
    from jvslam.io.importers import import_gpmf_raw

    src = shared_data / "video-imu/gpmf-chunks/hero5.raw"
    data = src.read_bytes()
    cut = tmp_path / "cut.raw"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = import_gpmf_raw(src)
        ds = import_gpmf_raw(cut)
    assert any("damaged part" in w and "truncated" in w for w in ds.warnings)
    assert 0 < len(ds.streams) < len(full.streams)
    for name, s in ds.streams.items():
        if name in full.streams and len(s) == len(full.streams[name]):
            for k in s.fields:
                np.testing.assert_array_equal(s[k], full.streams[name][k])


def test_gpmf_decode_error_names_the_source():
    from jvslam.io import DatasetError
    from jvslam.io.importers import parse_gpmf_payload

    def klv(key: str, typ: str, size: int, data: bytes) -> bytes:
        pad = (-len(data)) % 4
        return key.encode() + typ.encode() + bytes([size]) + (len(data) // size).to_bytes(2, "big") + data + b"\0" * pad

    strm = klv("STNM", "G", 16, b"x" * 16) + klv("ACCL", "s", 6, b"\0" * 12)
    buf = klv("DEVC", "\0", 1, klv("DVNM", "c", 1, b"cam") + klv("STRM", "\0", 1, strm))
    with pytest.raises(DatasetError, match=r"clip\.mp4 payload 7.*STNM.*unsupported type"):
        parse_gpmf_payload(buf, "clip.mp4 payload 7")
    problems: list[str] = []
    assert parse_gpmf_payload(buf, "clip.mp4", problems) == []
    assert problems and "clip.mp4" in problems[0]


# ----------------------------------------------------------------------------- reference_lla


def _gps_stream(n: int = 20) -> Stream:
    t = T0 + np.arange(n, dtype=np.int64) * 200_000_000
    lat = np.deg2rad(47.1 + np.arange(n) * 1e-6)
    lat[0] = np.nan  # no fix yet: NaN / (0, 0) / fix -1 rows come first in real logs
    lon = np.deg2rad(np.full(n, 8.5))
    lon[1] = lat[1] = 0.0
    fix = np.zeros(n, np.int64)
    fix[2] = -1
    return Stream(
        "gps",
        t,
        {"lat": lat, "lon": lon, "h": 400.0 + np.arange(n), "geoid_sep": np.zeros(n),
         "pos_cov": np.tile(np.eye(3), (n, 1, 1)), "fix": fix},
    )


def test_reference_lla_from_first_valid_fix_px4_and_rosbag(tmp_path):
    from jvslam.io.importers import import_rosbag, px4_topics_to_dataset

    g = _gps_stream()
    n = len(g)
    lat_d, lon_d = np.rad2deg(g["lat"]), np.rad2deg(g["lon"])
    lat_d[0] = lon_d[0] = 0.0  # PX4 logs 0 before the first fix
    px4 = {
        "vehicle_gps_position": {
            "timestamp": (g.t_ns // 1000).astype(np.uint64),
            "lat": (lat_d * 1e7).astype(np.int64),
            "lon": (lon_d * 1e7).astype(np.int64),
            "alt": (g["h"] * 1e3).astype(np.int64),
            "alt_ellipsoid": (g["h"] * 1e3).astype(np.int64),
            "fix_type": np.where(np.arange(n) == 2, 1, 3),
        }
    }
    ds = px4_topics_to_dataset(px4, "x.ulg")
    assert ds.reference_lla is not None
    i = 3  # rows 0 (0, 0 / no lat), 1 (0, 0), 2 (fix_type 1) are not fixes
    np.testing.assert_allclose(ds.reference_lla[:2], np.deg2rad([lat_d[i], lon_d[i]]), atol=1e-9)
    assert ds.reference_lla[2] == pytest.approx(g["h"][i], abs=1e-3)
    assert "first valid fix" in ds.metadata["jvslam.reference_lla.source"]
    # rosbag: a NavSatFix topic without jvslam metadata
    p = write_mcap(Dataset({"gps": g}, source="t"), tmp_path / "gps.mcap")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = import_rosbag(p)
    np.testing.assert_allclose(r.reference_lla, (g["lat"][3], g["lon"][3], g["h"][3]), atol=1e-12)
    # a file's own reference wins over the first fix
    ref = (0.8, 0.1, 12.0)
    p2 = write_mcap(Dataset({"gps": g}, reference_lla=ref, source="t"), tmp_path / "ref.mcap")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert import_rosbag(p2).reference_lla == pytest.approx(ref)


def test_reference_lla_gopro_and_karma_gps_accuracy(shared_data):
    from jvslam.io.importers import import_gpmf_raw

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = import_gpmf_raw(shared_data / "video-imu/gpmf-chunks/hero5.raw")
        k = import_gpmf_raw(shared_data / "video-imu/gpmf-chunks/karma.raw")
    for d in (ds, k):
        g = d.streams["gps"]
        i = int(np.flatnonzero(g["fix"] >= 0)[0])
        assert d.reference_lla == (g["lat"][i], g["lon"][i], g["h"][i])
    # Karma GPS_RAW_INT eph/epv are dilutions (x 100), not metres: 0.25 with 20 satellites
    g = k.streams["gps"]
    assert np.all(g["satellites"] >= 10) and np.all(g["hdop"] < 1.0)
    sig = np.sqrt(g["pos_cov"][:, 0, 0])
    np.testing.assert_allclose(sig, np.maximum(g["hdop"], 0.5) * 2.0)
    assert sig.min() >= 1.0  # not the 0.25 m a metre reading would give
    # the drone's own clock against the fitted one (the chunk's assumed 1 s payload): 1.3 %
    import json

    dev = json.loads(k.metadata["jvslam.import.gpmf"])["device_clock_s_per_s"]
    assert abs(dev["fc_attitude"] - 1) < 0.02
    t, td = k.streams["fc_attitude"].t_ns * 1e-9, k.streams["fc_attitude"]["t_device_s"]
    assert dev["fc_attitude"] == pytest.approx((td[-1] - td[0]) / (t[-1] - t[0]), rel=1e-3)


# ------------------------------------------------------------------------------ ROS 1 bags


def _ros1_imu_bag(path: Path, n: int, compression: str | None = None) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Imu, Header, Time = T["sensor_msgs/msg/Imu"], T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Q, V = T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"]
    w = Writer(path)
    if compression:
        w.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    w.chunk_threshold = 16 * 1024
    with w:
        c = w.add_connection("/imu/data", Imu.__msgtype__, typestore=ts)
        for i in range(n):
            t = T0 + i * 5_000_000
            m = Imu(
                Header(i, Time(t // 10**9, t % 10**9), "imu"), Q(0, 0, 0, 1), np.zeros(9),
                V(0.1, 0.2, 0.3), np.zeros(9), V(float(i), 1.0, 9.81), np.zeros(9),
            )
            w.write(c, t, ts.serialize_ros1(m, Imu.__msgtype__))


@pytest.mark.parametrize("compression", [None, "lz4"])
def test_truncated_ros1_bag_recovers_the_chunks_before_the_cut(tmp_path, compression):
    from jvslam.io.importers import import_rosbag

    p = tmp_path / "full.bag"
    _ros1_imu_bag(p, 3000, compression)
    data = p.read_bytes()
    prev = 0
    for frac in (0.3, 0.6, 0.9):
        cut = tmp_path / f"cut{frac}.bag"
        cut.write_bytes(data[: int(len(data) * frac)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = import_rosbag(cut)
        w = [x for x in ds.warnings if "index unusable" in x]
        assert w and "recovered" in w[0] and str(cut) in w[0]
        imu = ds.streams["imu"]
        n = len(imu)
        assert prev < n < 3000 and n > 0.2 * 3000 * frac
        prev = n
        np.testing.assert_array_equal(imu.t_ns, T0 + np.arange(n) * 5_000_000)  # the first n
        np.testing.assert_allclose(imu["accel"][:, 0], np.arange(n))
        assert f"recovered {n} message(s)" in w[0]
    # a bag whose header points to no index (rosbag record interrupted): same path
    b = bytearray(data)
    i = b.index(b"index_pos=") + len(b"index_pos=")
    b[i : i + 8] = b"\0" * 8
    (tmp_path / "noindex.bag").write_bytes(bytes(b))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = import_rosbag(tmp_path / "noindex.bag")
    assert len(ds.streams["imu"]) == 3000


# ------------------------------------------------------------------ rosbag: what users record


def _write_raw(path: Path, items: list) -> None:
    """Hand-made ROS 2 MCAP: (topic, msgtype, log_time, rosbags message) in the given order."""
    from mcap.writer import Writer

    from jvslam.io import _ros2

    ts = _ros2.typestore()
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        chans: dict[str, int] = {}
        for topic, typ, lt, msg in items:
            if topic not in chans:
                sid = w.register_schema(typ, "ros2msg", _ros2.msgdef(typ).encode())
                chans[topic] = w.register_channel(topic, "cdr", sid)
            w.add_message(chans[topic], lt, bytes(ts.serialize_cdr(msg, typ)), lt)
        w.finish()


def _pose_msgs(n: int, rng: np.random.Generator):
    """Random ENU/FLU poses and body twists, with the expected NED/FRD values."""
    from jvslam.io import _ros2

    T = _ros2.typestore().types
    p = rng.normal(size=(n, 3)) * 10
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)  # (w, x, y, z) ENU <- FLU
    v, w = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    t = T0 + np.arange(n, dtype=np.int64) * 10_000_000
    cov = np.zeros((n, 36))
    cov[:, 0], cov[:, 7], cov[:, 14], cov[:, 1], cov[:, 6] = 1.0, 4.0, 9.0, 0.5, 0.5

    def hdr(i, frame="map"):
        return T["std_msgs/msg/Header"](stamp=_ros2.ns_to_stamp(int(t[i])), frame_id=frame)

    def pose(i):
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[i, 0], y=p[i, 1], z=p[i, 2]),
            orientation=T["geometry_msgs/msg/Quaternion"](w=q[i, 0], x=q[i, 1], y=q[i, 2], z=q[i, 3]),
        )

    V3 = T["geometry_msgs/msg/Vector3"]
    odom, pwc, tf = [], [], []
    for i in range(n):
        pc = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(i), covariance=cov[i])
        tw = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=V3(x=v[i, 0], y=v[i, 1], z=v[i, 2]),
                                               angular=V3(x=w[i, 0], y=w[i, 1], z=w[i, 2])),
            covariance=np.zeros(36),
        )
        odom.append(T["nav_msgs/msg/Odometry"](header=hdr(i, "odom"), child_frame_id="base_link", pose=pc, twist=tw))
        pwc.append(T["geometry_msgs/msg/PoseWithCovarianceStamped"](header=hdr(i), pose=pc))
        trs = []
        for child, k in (("camera", 1.0), ("base_link", 0.0)):  # two children per message
            trs.append(T["geometry_msgs/msg/TransformStamped"](
                header=hdr(i, "world"), child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=V3(x=p[i, 0] + k, y=p[i, 1], z=p[i, 2]),
                    rotation=T["geometry_msgs/msg/Quaternion"](w=q[i, 0], x=q[i, 1], y=q[i, 2], z=q[i, 3]))))
        tf.append(T["tf2_msgs/msg/TFMessage"](transforms=trs))
    want = {
        "t": t,
        "p_ned": _ros2.enu_to_ned(p),
        "q_ned_from_body": _ros2.q_ned_frd_from_enu_flu(q),
        "v_body": _ros2.flu_to_frd(v),
        "w_body": _ros2.flu_to_frd(w),
        "pos_cov": _ros2.cov_enu_to_ned(cov.reshape(n, 6, 6)[:, :3, :3]),
    }
    return odom, pwc, tf, want


def _rot(q):
    from jvslam._quaternion_np import quat_to_rotmat_np

    return quat_to_rotmat_np(q)


def test_rosbag_odometry_posecov_and_tf_child_frame(tmp_path):
    from jvslam.io.importers import import_rosbag

    rng = np.random.default_rng(3)
    n = 30
    odom, pwc, tf, want = _pose_msgs(n, rng)
    items = []
    for i in range(n):
        lt = int(want["t"][i])
        items += [("/odom", "nav_msgs/msg/Odometry", lt, odom[i]),
                  ("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", lt, pwc[i]),
                  ("/tf", "tf2_msgs/msg/TFMessage", lt, tf[i])]
    p = tmp_path / "robot.mcap"
    _write_raw(p, items)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = import_rosbag(p, {"gt_pose": "/odom", "fc_position": "/amcl_pose"})
        tfd = import_rosbag(p, {"gt_pose": "/tf:base_link"})
    gt, fc, tfp = ds.streams["gt_pose"], ds.streams["fc_position"], tfd.streams["gt_pose"]
    for s in (gt, fc, tfp):
        np.testing.assert_array_equal(s.t_ns, want["t"])
        np.testing.assert_allclose(s["p_ned"], want["p_ned"], atol=1e-12)
        # the same rotation (quaternion sign free)
        np.testing.assert_allclose(_rot(s["q_ned_from_body"]), _rot(want["q_ned_from_body"]), atol=1e-12)
    np.testing.assert_allclose(gt["v_body"], want["v_body"], atol=1e-12)
    np.testing.assert_allclose(gt["w_body"], want["w_body"], atol=1e-12)
    np.testing.assert_allclose(fc["pos_cov"], want["pos_cov"], atol=1e-12)
    assert fc["pos_cov"][0, 0, 0] == 4.0  # ENU y (north) variance is NED x
    assert tfp.frame_id == "world"
    # the TF topic is listed as not imported when unused; /tf without a child frame is refused
    assert any("/tf [tf2_msgs/msg/TFMessage, 30 msgs" in w for w in ds.warnings)
    with pytest.raises(DatasetError, match="CHILD_FRAME_ID"):
        import_rosbag(p, {"gt_pose": "/tf"})
    with pytest.raises(DatasetError, match=r"no transform to child frame 'arm'.*base_link \(30\), camera \(30\)"):
        import_rosbag(p, {"gt_pose": "/tf:arm"})


def test_rosbag_with_nothing_supported_fails_and_lists_topics(shared_data, tmp_path, capsys):
    from jvslam.cli import main

    rc = main(["import", "rosbag", str(shared_data / "mcap/rosbag2/talker.mcap"), "--out", str(tmp_path / "o.mcap")])
    err = capsys.readouterr().err
    assert rc == 2 and not (tmp_path / "o.mcap").exists()
    assert "nothing imported" in err and "/topic [std_msgs/msg/String, 10 msgs]" in err
    assert "--topics" in err and err.count("\n") == 1


# ------------------------------------------------------------------------- silent successes


def test_info_refuses_to_merge_unrelated_mcaps(shared_data, tmp_path, capsys):
    import shutil

    from jvslam.cli import main

    for f in ("talker.mcap", "cdr_test_0.mcap", "topics_and_services.mcap"):
        shutil.copy(shared_data / "mcap/rosbag2" / f, tmp_path / f)
    assert main(["info", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "not one recording" in err and "years" in err and "one file at a time" in err
    # pieces of one recording (contiguous spans) are still read together
    ds = _imu_dataset(n=2000)
    a, b = ds.streams["imu"].between(0, T0 + 5_000_000_000), ds.streams["imu"].between(T0 + 5_000_000_000, 2**62)
    one = tmp_path / "one"
    one.mkdir()
    write_mcap(Dataset({"imu": a}), one / "a_0.mcap")
    write_mcap(Dataset({"imu": b}), one / "a_1.mcap")
    assert len(_read_quiet(one).streams["imu"]) == 2000


def test_irregular_camera_timing_flagged_without_nominal_rate(tmp_path, capsys):
    from jvslam.cli import main
    from jvslam.io import ImageStream

    rng = np.random.default_rng(0)
    frames = [np.full((24, 32, 3), k, np.uint8) for k in range(40)]
    for cv, flagged in ((0.29, True), (0.01, False)):  # sim2-like jitter vs a steady camera
        iv = 55e6 * (1 + cv * rng.standard_normal(39) / 1.0)
        iv = np.clip(iv, 5e6, None)
        t = T0 + np.concatenate([[0], np.cumsum(iv)]).astype(np.int64)
        ds = Dataset(images={"camera": ImageStream(t, lambda i: frames[i], 32, 24, "rgb8")})
        p = write_mcap(ds, tmp_path / f"cam{cv}.mcap", image_format="png")
        assert main(["info", str(p), "--json"]) == 0
        import json

        s = json.loads(capsys.readouterr().out)
        measured = np.std(np.diff(t)) / np.mean(np.diff(t))
        assert s["cameras"]["camera"]["interval_cv"] == pytest.approx(measured, rel=1e-6)
        assert s["cameras"]["camera"]["irregular"] is flagged
        assert any("irregular frame timing" in w for w in s["warnings"]) is flagged


def test_info_keeps_long_type_names_and_survives_head(tmp_path):
    import subprocess
    import sys

    from jvslam.io import _ros2

    items = [(f"/a/rather/long/topic/name/number_{k:04d}", "std_msgs/msg/Float64", T0 + k, _ros2.build_float64(1.0)) for k in range(1500)]
    items.append(("/x", "diagnostic_msgs/msg/DiagnosticArray", T0,
                  _ros2.typestore().types["diagnostic_msgs/msg/DiagnosticArray"](
                      header=_ros2._header(T0, "x"), status=[])))
    p = tmp_path / "many.mcap"
    _write_raw(p, items)
    cmd = f"{sys.executable} -m jvslam info {p} | head -n 3"
    r = subprocess.run(["bash", "-c", "set -o pipefail; " + cmd], capture_output=True, text=True)
    assert r.stderr == "" and len(r.stdout.splitlines()) == 3
    full = subprocess.run([sys.executable, "-m", "jvslam", "info", str(p)], capture_output=True, text=True)
    assert "diagnostic_msgs/msg/DiagnosticArray " in full.stdout  # not cut at 36 characters
    assert "/a/rather/long/topic/name/number_1499 " in full.stdout
    assert full.stderr == ""


# ------------------------------------------------------------------------------- EuRoC input


def _euroc_copy(shared_data: Path, dst: Path) -> Path:
    """A writable mav0 copy: CSVs and YAMLs copied, image files linked."""
    import shutil

    src = shared_data / "euroc-v101-micro/mav0"
    root = dst / "mav0"
    for sub in ("imu0", "cam0"):
        (root / sub).mkdir(parents=True)
        for f in ("data.csv", "sensor.yaml"):
            shutil.copy(src / sub / f, root / sub / f)
    (root / "cam0/data").symlink_to(src / "cam0/data")
    return root


def test_euroc_bad_rows_are_counted_warnings_or_strict_errors(shared_data, tmp_path, capsys):
    from jvslam.cli import main
    from jvslam.io.importers import import_euroc

    root = _euroc_copy(shared_data, tmp_path)
    ref = import_euroc(root)
    imu_csv = root / "imu0/data.csv"
    lines = imu_csv.read_bytes().split(b"\n")
    hdr, rows = lines[0], [x for x in lines[1:] if x]
    n = len(rows)
    t = [int(r.split(b",")[0]) for r in rows]
    bad = list(rows)
    bad[10] = bad[10].replace(bad[10].split(b",")[3], b"nan")  # NaN gyro
    bad[20] = bad[19]  # duplicate stamp (and values)
    bad[30] = str(t[30] - 4_000_000_000).encode() + bad[30][len(str(t[30])) :]  # 4 s back
    bad[40] = bad[40].replace(b",", b",1.2.3,", 1)[: len(bad[40])]  # malformed cell
    bad[50] = b"\xff\xfe\x00garbage"  # not text
    bad[-1] = bad[-1][:25]  # truncated last line, no newline
    imu_csv.write_bytes(b"\n".join([hdr, *bad]))
    cam_csv = root / "cam0/data.csv"
    cl = cam_csv.read_text().splitlines()
    cl.insert(5, cl[4])  # a duplicated frame line
    cam_csv.write_text("\n".join(cl) + "\n")

    ds = import_euroc(root)
    imu = ds.streams["imu"]
    w = "\n".join(ds.warnings)
    assert "3 malformed row(s)" in w and "truncated last line" in w and str(imu_csv) in w
    assert "NaN/Inf in 'gyro' (first at line 12)" in w and "duplicate timestamp (first at line 22" in w
    assert "go back by up to 3.99" in w and "first at line 32" in w
    assert len(imu) == n - 3 - 1 - 1  # 3 malformed, 1 NaN, 1 duplicate; the jump is sorted
    assert np.all(np.isfinite(imu["gyro"])) and np.all(np.diff(imu.t_ns) > 0)
    cam = ds.images["camera"]
    assert len(cam) == len(ref.images["camera"]) and np.all(np.diff(cam.t_ns) > 0)
    assert any(str(cam_csv) in x and "duplicate" in x for x in ds.warnings)
    # no NaN reaches the replay
    from jvslam.io import build_replay_steps

    steps = build_replay_steps(ds)
    leaves = [np.asarray(x) for x in __import__("jax").tree_util.tree_leaves(steps)]
    assert all(np.all(np.isfinite(x)) for x in leaves if x.dtype.kind == "f")
    with pytest.raises(DatasetError, match=r"imu0/data.csv: 3 malformed row\(s\) \(first: line 42"):
        import_euroc(root, strict=True)
    # the CLI: exit 0, counted warnings, no traceback
    assert main(["import", "euroc", str(root), "--json"]) == 0
    out = capsys.readouterr()
    assert "Traceback" not in out.err and "malformed row" in out.out


# ------------------------------------------------------------------------------------- video


def test_video_telemetry_clocks_must_overlap_and_png_is_not_a_video(shared_data, tmp_path):
    import re

    from test_importers import _fc_csv, _write_video

    from jvslam.io.importers import import_video

    v = tmp_path / "v.mp4"
    _write_video(v, 10, 30.0, "mp4v")
    csvp = tmp_path / "tel.csv"
    _fc_csv(csvp, seconds=1.0)  # stamps from 1.234567 s (µs since boot)
    near = import_video(v, csvp, time_offset_s=-5.0)  # apart by seconds: a warning
    w = [x for x in near.warnings if "clocks do not overlap" in x]
    assert w and "--time-offset 1.235" in w[0]
    off = float(re.search(r"--time-offset (-?[\d.]+)", w[0]).group(1))
    ds = import_video(v, csvp, time_offset_s=off)  # the suggested offset lines up the starts
    t0 = min(s.t_ns[0] for s in ds.streams.values())
    assert abs(ds.images["camera"].t_ns[0] - t0) < 1_000_000
    # Unix-time telemetry against a video starting at 0: refused, not a 44-year flight
    with pytest.raises(DatasetError, match="do not overlap"):
        csv2 = tmp_path / "unix.csv"
        head, *rows = csvp.read_text().splitlines()
        shift = [f"{int(r.split(',', 1)[0]) + 1_700_000_000_000_000},{r.split(',', 1)[1]}" for r in rows]
        csv2.write_text("\n".join([head, *shift]) + "\n")  # µs of Unix time, ~1.7e9 s
        import_video(v, csv2)
    # a camera file with embedded IMU telemetry says which importer reads it
    assert not any("IMU telemetry" in w for w in ds.warnings)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        g = import_video(shared_data / GOPRO)
    assert any("IMU telemetry (2082 samples)" in w and "jvslam import gopro" in w for w in g.warnings)
    png = shared_data / "euroc-v101-micro/mav0/cam0/data/1403715273262142976.png"
    with pytest.raises(DatasetError, match=r"1403715273262142976\.png: this is a PNG image, not a video"):
        import_video(png)


def test_library_chatter_stays_off_stderr(shared_data, tmp_path):
    """FFmpeg's decoder errors on a damaged clip and Python warnings: summary warnings, not
    stray stderr lines; stdout stays valid JSON."""
    import json
    import subprocess
    import sys

    from jvslam.io.importers._gpmf import mp4_track_samples

    src = shared_data / GOPRO
    v = next(t for t in mp4_track_samples(src) if t.handler == "vide")
    buf = bytearray(src.read_bytes())
    rng = np.random.default_rng(1)
    for k in range(40, 300, 10):  # garble the middle of 26 frames
        o = int(v.offsets[k] + v.sizes[k] // 2)
        buf[o : o + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
    bad = tmp_path / "garbled.mp4"
    bad.write_bytes(bytes(buf))
    r = subprocess.run(
        [sys.executable, "-m", "jvslam", "import", "gopro", str(bad), "--json"],
        capture_output=True, text=True,
    )
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    s = json.loads(r.stdout)
    assert any(w.startswith("library message: [h264") for w in s["warnings"])


# ------------------------------------------------------------- camera telemetry (telemetry-parser)


def test_import_camera_gopro_equals_own_gpmf_decoder(shared_data):
    pytest.importorskip("telemetry_parser")
    from jvslam.io.importers import import_camera, import_gopro

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = import_camera(shared_data / GOPRO, frames=True)
        b = import_gopro(shared_data / GOPRO, frames=False)
    ia, ib = a.streams["imu"], b.streams["imu"]
    k = len(ia) - len(ib)
    assert 0 <= k <= 3
    np.testing.assert_allclose(ia["gyro"][k:], ib["gyro"], atol=1e-12)
    np.testing.assert_allclose(ia["accel"][k:], ib["accel"], atol=1e-12)
    assert np.abs(ia.t_ns[k:] - ib.t_ns).max() < 3e6
    assert len(a.images["camera"]) == 315
    assert not any("verified on GoPro only" in w for w in a.warnings)


def test_import_camera_gyroflow_gcsv(tmp_path):
    """A Gyroflow .gcsv log (the format any logger can write): scales, the orientation line
    and the normalized -> FRD rotation, against values computed here from the raw columns."""
    pytest.importorskip("telemetry_parser")
    from jvslam.io.importers import import_camera

    n, dt_ms = 400, 2.5
    rng = np.random.default_rng(0)
    g_raw = rng.integers(-2000, 2000, size=(n, 3))
    a_raw = rng.integers(-3000, 3000, size=(n, 3))
    gscale, ascale = 0.00122173047, 0.00048828125  # rad/s and g per count
    head = [
        "GYROFLOW IMU LOG", "version,1.3", "id,jvslam_test", "orientation,YxZ",
        "tscale,0.001", f"gscale,{gscale}", f"ascale,{ascale}", "t,gx,gy,gz,ax,ay,az",
    ]
    body = [
        f"{round(i * dt_ms)},{g[0]},{g[1]},{g[2]},{a[0]},{a[1]},{a[2]}"  # t in ms (tscale)
        for i, (g, a) in enumerate(zip(g_raw, a_raw, strict=True))
    ]
    p = tmp_path / "log.gcsv"
    p.write_text("\n".join(head + body) + "\n")
    ds = import_camera(p)
    imu = ds.streams["imu"]
    # orientation YxZ: normalized = (Y, -X, Z) of the stored axes; FRD = (-z_n, -y_n, -x_n)
    def frd(v):
        nrm = np.stack([v[:, 1], -v[:, 0], v[:, 2]], 1)
        return np.stack([-nrm[:, 2], -nrm[:, 1], -nrm[:, 0]], 1)

    np.testing.assert_allclose(imu["gyro"], frd(g_raw * gscale), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(imu["accel"], frd(a_raw * ascale * 9.80665), rtol=1e-6)
    np.testing.assert_array_equal(imu.t_ns, np.round(np.arange(n) * dt_ms) * 1_000_000)
    assert any("verified on GoPro only" in w for w in ds.warnings)
    # imu_orientation remaps the normalized axes first
    r = import_camera(p, imu_orientation="yXZ")
    nrm = np.stack([-imu["gyro"][:, 2], -imu["gyro"][:, 1], -imu["gyro"][:, 0]], 1)
    re = np.stack([-nrm[:, 1], nrm[:, 0], nrm[:, 2]], 1)
    np.testing.assert_allclose(r.streams["imu"]["gyro"], np.stack([-re[:, 2], -re[:, 1], -re[:, 0]], 1), atol=1e-12)
    with pytest.raises(DatasetError, match="imu_orientation"):
        import_camera(p, imu_orientation="XXZ")


def test_import_camera_unsupported_file_names_it(shared_data):
    pytest.importorskip("telemetry_parser")
    from jvslam.io.importers import import_camera

    with pytest.raises(DatasetError, match=r"sample\.ulg: telemetry-parser cannot read this file"):
        import_camera(shared_data / "px4-ulog/sample.ulg")


def test_damaged_chunk_length_resumes_at_the_next_indexed_chunk(tmp_path):
    """A flipped byte in a chunk record's length: streaming alone loses the rest of the file;
    the summary's chunk index says where the next chunk starts."""
    ds = _imu_dataset()
    p = write_mcap(ds, tmp_path / "x.mcap", chunk_size=16384)
    ci = _chunks(p)
    full = _read_quiet(p)
    n_all = sum(len(s) for s in full.streams.values())
    for k, (byte, val) in enumerate(((7, 0x40), (1, 0x00))):  # length x 2^56 (huge), or shorter
        data = bytearray(p.read_bytes())
        c = ci[3]
        data[c.chunk_start_offset + 1 + byte] = val
        bad = tmp_path / f"len{k}.mcap"
        bad.write_bytes(bytes(data))
        r = _read_quiet(bad)
        got = sum(len(s) for s in r.streams.values())
        lost = sum(
            int(np.sum((s.t_ns >= c.message_start_time) & (s.t_ns <= c.message_end_time)))
            for s in full.streams.values()
        )
        assert got == n_all - lost, (k, got, n_all, lost)
        assert any("statistics record" in w for w in r.warnings)
