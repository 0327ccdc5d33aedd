"""MCAP / ROS 2 reading and writing: round trips, frame conversion at the ROS edge, real rosbag2
files, independent decoding with mcap + mcap_ros2, damaged and bad input, ``jvslam info``."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from jvslam.io import (
    CameraInfo,
    Dataset,
    DatasetError,
    ImageStream,
    Stream,
    _ros2,
    read_mcap,
    read_messages,
    summarize,
    write_mcap,
)

T0 = 1_700_000_000_000_000_000
H, W = 48, 64


def _frames(n: int) -> list[np.ndarray]:
    yy, xx = np.mgrid[0:H, 0:W]
    return [
        np.stack(
            [(xx * 4 + 7 * k) % 256, (yy * 5) % 256, np.full_like(xx, (k * 10) % 256)], -1
        ).astype(np.uint8)
        for k in range(n)
    ]


def _quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.sign(q[:, :1])


def make_dataset(n_imu: int = 1000, n_img: int = 12, seed: int = 0) -> tuple[Dataset, list]:
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n_imu, dtype=np.int64) * 5_000_000
    tb, tg, ta = t[::10], t[::40], t[::8]
    ng = tg.size
    A = rng.normal(size=(ng, 3, 3))
    s = {
        "imu": Stream(
            "imu",
            t,
            {
                "accel": rng.normal(size=(n_imu, 3)),
                "gyro": rng.normal(size=(n_imu, 3)),
                "temperature": 300 + rng.normal(size=n_imu),  # no ROS field: /jvslam/imu/...
            },
        ),
        "mag": Stream("mag", t[::4], {"field": rng.normal(size=(t[::4].size, 3)) * 5e-5}),
        "baro": Stream(
            "baro",
            tb,
            {
                "pressure": 101325 + rng.normal(size=tb.size),
                "temperature": 290 + rng.normal(size=tb.size),
            },
        ),
        "gps": Stream(
            "gps",
            tg,
            {
                "lat": np.deg2rad(47 + rng.normal(size=ng) * 1e-4),
                "lon": np.deg2rad(8 + rng.normal(size=ng) * 1e-4),
                "h": 500 + rng.normal(size=ng),
                "geoid_sep": 48 + rng.normal(size=ng),
                "pos_cov": A @ A.transpose(0, 2, 1),
                "fix": rng.integers(-1, 3, size=ng),
            },
        ),
        "gps_vel": Stream("gps_vel", tg, {"v_ned": rng.normal(size=(ng, 3))}),
        "fc_attitude": Stream("fc_attitude", ta, {"q_ned_from_body": _quats(rng, ta.size)}),
        "fc_position": Stream("fc_position", ta, {"p_ned": rng.normal(size=(ta.size, 3))}),
        "fc_velocity": Stream("fc_velocity", ta, {"v_ned": rng.normal(size=(ta.size, 3))}),
        "gt_pose": Stream(
            "gt_pose",
            t,
            {"p_ned": rng.normal(size=(n_imu, 3)) * 100, "q_ned_from_body": _quats(rng, n_imu)},
        ),
        "gt_velocity": Stream("gt_velocity", t, {"v_ned": rng.normal(size=(n_imu, 3))}),
        "airspeed": Stream(
            "airspeed", tb, {"tas": rng.normal(size=tb.size), "wind": rng.normal(size=(tb.size, 2))}
        ),
    }
    t_img = T0 + np.cumsum(rng.uniform(30e6, 100e6, size=n_img)).astype(np.int64)
    frames = _frames(n_img)
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    ds = Dataset(
        s,
        {"camera": ImageStream(t_img, lambda i: frames[i], W, H, "rgb8")},
        {"camera": CameraInfo(W, H, K, np.array([-0.1, 0.01, 1e-3, -2e-3, 0.0]))},
        {"jvslam.camera.nominal_fps": "30", "note": "unit test"},
        (np.deg2rad(47.0), np.deg2rad(8.0), 500.0),
        "test",
    )
    return ds, frames


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Dataset, list, Path]:
    ds, frames = make_dataset()
    p = tmp_path_factory.mktemp("mcap") / "flight.mcap"
    write_mcap(ds, p)
    return ds, frames, p


def _assert_streams_equal(a: Dataset, b: Dataset) -> None:
    for name, s in a.streams.items():
        r = b.streams[name]
        np.testing.assert_array_equal(r.t_ns, s.t_ns, err_msg=name)
        for k, v in s.fields.items():
            np.testing.assert_allclose(r[k], v, rtol=0, atol=1e-12, err_msg=f"{name}.{k}")


# --------------------------------------------------------------------------- round trips


def test_roundtrip_every_stream(written: tuple) -> None:
    ds, frames, p = written
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = read_mcap(p)
    assert r.warnings == []
    _assert_streams_equal(ds, r)
    assert r.reference_lla == pytest.approx(ds.reference_lla, abs=0)
    assert r.metadata["note"] == "unit test"
    assert r.streams["imu"].topic == "/imu/data" and r.streams["imu"].frame_id == "imu_link"
    info = r.camera_info["camera"]
    np.testing.assert_array_equal(info.K, ds.camera_info["camera"].K)
    np.testing.assert_array_equal(info.D, ds.camera_info["camera"].D)
    assert info.distortion_model == "plumb_bob" and (info.width, info.height) == (W, H)
    im = r.images["camera"]
    np.testing.assert_array_equal(im.t_ns, ds.images["camera"].t_ns)
    assert (im.width, im.height, im.encoding) == (W, H, "jpeg")
    assert all(d is None for d in im.loader.t.data)  # payloads are re-read, not held
    # Pixels equal what OpenCV gives for the same JPEG quality (independent encode/decode).
    import cv2

    for i in (0, 5, len(frames) - 1):
        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(frames[i], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90]
        )
        ref = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(im[i], ref)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_compression_modes(tmp_path: Path, compression: str) -> None:
    from mcap.reader import make_reader

    ds, _ = make_dataset(n_imu=300, n_img=4)
    p = write_mcap(ds, tmp_path / "c.mcap", compression=compression, chunk_size=4096)
    with open(p, "rb") as f:
        summ = make_reader(f).get_summary()
    assert len(summ.chunk_indexes) > 1
    assert {c.compression for c in summ.chunk_indexes} == {
        "" if compression == "none" else compression
    }
    r = read_mcap(p)
    _assert_streams_equal(ds, r)
    assert r.images["camera"][3].shape == (H, W, 3)  # lazy frame re-read from its chunk


@pytest.mark.parametrize("image_format", ["png", "raw"])
def test_lossless_image_formats(tmp_path: Path, image_format: str) -> None:
    ds, frames = make_dataset(n_imu=50, n_img=5)
    r = read_mcap(write_mcap(ds, tmp_path / "i.mcap", image_format=image_format, progress=True))
    im = r.images["camera"]
    assert im.encoding == ("png" if image_format == "png" else "rgb8")
    for i in range(5):
        np.testing.assert_array_equal(im[i], frames[i])
    eager = read_mcap(tmp_path / "i.mcap", decode_images="eager").images["camera"]
    np.testing.assert_array_equal(eager[4], frames[4])
    assert "camera" not in read_mcap(tmp_path / "i.mcap", decode_images="none").images


def test_rewrite_copies_jpeg_bytes(tmp_path: Path, written: tuple) -> None:
    r = read_mcap(written[2])
    p2 = write_mcap(r, tmp_path / "copy.mcap")
    r2 = read_mcap(p2)
    _assert_streams_equal(r, r2)
    a = r.images["camera"].loader.compressed(2)
    b = r2.images["camera"].loader.compressed(2)
    assert a == b  # passthrough, no second JPEG generation


def test_rosbag2_directory(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader

    ds, _ = make_dataset(n_imu=200, n_img=4)
    d = write_mcap(ds, tmp_path / "bag", rosbag2_dir=True)
    assert (d / "metadata.yaml").exists()
    with Reader(d) as rd:  # independent: rosbags parses metadata.yaml and the MCAP storage
        counts = {c.topic: c.msgcount for c in rd.connections}
    assert counts["/imu/data"] == 200 and counts["/camera/image/compressed"] == 4
    r = read_mcap(d)
    _assert_streams_equal(ds, r)
    assert r.reference_lla == pytest.approx(ds.reference_lla)
    assert r.metadata["note"] == "unit test"
    # The bare MCAP inside the directory carries the same data.
    mc = next(d.glob("*.mcap"))
    _assert_streams_equal(ds, read_mcap(mc))


# --------------------------------------------------------------------------- frames at the edge


def _decoded(path: Path) -> dict[str, list]:
    """Independent decode of every message with mcap + mcap_ros2."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, ch, msg, dec in r.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and ch.message_encoding == "cdr"
            out.setdefault(ch.topic, []).append((schema.name, msg, dec))
    return out


def _rotmat_xyzw(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_frames_and_conformance_seen_by_plain_decoder(tmp_path: Path) -> None:
    """Known NED/FRD values -> what a ROS tool sees in ENU/FLU (decoded by mcap_ros2)."""
    yaw, pitch = np.deg2rad(90.0), np.deg2rad(10.0)  # heading East, nose 10 deg up
    cy, sy, cp, sp = np.cos(yaw / 2), np.sin(yaw / 2), np.cos(pitch / 2), np.sin(pitch / 2)
    q_ned = np.array([[cy * cp, -sy * sp, cy * sp, sy * cp]])  # Rz(yaw) Ry(pitch), w first
    t = np.array([T0])
    ds = Dataset(
        {
            "imu": Stream("imu", t, {"accel": [[1.0, 2.0, -9.81]], "gyro": [[0.1, 0.2, 0.3]]}),
            "mag": Stream("mag", t, {"field": [[2e-5, 1e-6, 4e-5]]}),
            "baro": Stream("baro", t, {"pressure": [95000.0]}),
            "gps": Stream(
                "gps",
                t,
                {
                    "lat": [np.deg2rad(47.5)],
                    "lon": [np.deg2rad(-8.25)],
                    "h": [512.0],
                    "geoid_sep": [48.0],
                    "pos_cov": [np.diag([1.0, 4.0, 9.0])],
                    "fix": [0],
                },
            ),
            "gps_vel": Stream("gps_vel", t, {"v_ned": [[3.0, 4.0, -1.0]]}),
            "fc_attitude": Stream("fc_attitude", t, {"q_ned_from_body": q_ned}),
            "gt_pose": Stream(
                "gt_pose", t, {"p_ned": [[10.0, 20.0, -30.0]], "q_ned_from_body": q_ned}
            ),
        },
        {"camera": ImageStream(t, lambda i: _frames(1)[0], W, H)},
        {"camera": CameraInfo(W, H, np.diag([50.0, 50.0, 1.0]), np.zeros(4), "equidistant")},
    )
    p = write_mcap(ds, tmp_path / "f.mcap")
    d = _decoded(p)
    imu = d["/imu/data"][0][2]
    assert d["/imu/data"][0][0] == "sensor_msgs/msg/Imu"
    # Body forward stays forward, right -> -left, down -> -up (specific force at rest = +z up).
    a = imu.linear_acceleration
    assert (a.x, a.y, a.z) == (1.0, -2.0, 9.81)
    assert (imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z) == (
        0.1,
        -0.2,
        -0.3,
    )
    assert imu.orientation_covariance[0] == -1.0 and imu.header.frame_id == "imu_link"
    assert imu.header.stamp.sec * 10**9 + imu.header.stamp.nanosec == T0
    mag = d["/mag"][0][2].magnetic_field
    assert (mag.x, mag.y, mag.z) == (2e-5, -1e-6, -4e-5)  # tesla, FLU
    assert d["/baro"][0][2].fluid_pressure == 95000.0
    fix = d["/gps/fix"][0][2]
    assert (fix.latitude, fix.longitude, fix.altitude) == pytest.approx((47.5, -8.25, 512.0))
    assert fix.status.status == 0 and fix.status.service == 1
    assert fix.position_covariance_type == 2  # DIAGONAL_KNOWN
    np.testing.assert_allclose(fix.position_covariance, [4, 0, 0, 0, 1, 0, 0, 0, 9])  # E, N, U
    assert d["/gps/geoid_separation"][0][2].data == 48.0
    v = d["/gps/vel"][0][2].twist.linear
    assert (v.x, v.y, v.z) == (4.0, 3.0, 1.0)  # East, North, Up
    for topic, attr in (("/fc/attitude", "quaternion"), ("/ground_truth/pose", "pose")):
        m = d[topic][0][2]
        q = m.quaternion if attr == "quaternion" else m.pose.orientation
        R = _rotmat_xyzw(q)  # R_enu_from_flu
        np.testing.assert_allclose(R @ [1, 0, 0], [np.cos(pitch), 0, np.sin(pitch)], atol=1e-12)
        np.testing.assert_allclose(R @ [0, 1, 0], [0, 1, 0], atol=1e-12)  # left wing -> North
        assert m.header.frame_id == "map"
    pp = d["/ground_truth/pose"][0][2].pose.position
    assert (pp.x, pp.y, pp.z) == (20.0, 10.0, 30.0)
    img = d["/camera/image/compressed"][0][2]
    assert img.format == "jpeg" and img.header.frame_id == "camera_optical"
    ci = d["/camera/camera_info"][0][2]
    assert ci.distortion_model == "equidistant" and len(ci.d) == 4
    assert list(ci.p) == [50, 0, 0, 0, 0, 50, 0, 0, 0, 0, 1, 0]
    # And back: the NED attitude survives the ENU/FLU round trip.
    r = read_mcap(p)
    np.testing.assert_allclose(r.streams["fc_attitude"]["q_ned_from_body"], q_ned, atol=1e-12)
    np.testing.assert_allclose(r.streams["gps"]["pos_cov"][0], np.diag([1.0, 4.0, 9.0]))


def test_every_written_message_decodes_independently(written: tuple) -> None:
    from mcap.reader import make_reader

    ds, _, p = written
    d = _decoded(p)
    with open(p, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert sum(len(v) for v in d.values()) == stats.message_count
    assert len(d["/imu/data"]) == len(ds.streams["imu"])
    for msgs in d.values():  # log_time = publish_time = header stamp
        for _name, m, dec in msgs[:50]:
            assert m.log_time == m.publish_time
            if hasattr(dec, "header"):
                assert dec.header.stamp.sec * 10**9 + dec.header.stamp.nanosec == m.log_time


def test_quaternion_conversion_matches_matrices() -> None:
    rng = np.random.default_rng(3)
    q = _quats(rng, 20)  # q_ned_from_frd
    q_enu = _ros2.q_enu_flu_from_ned_frd(q)

    def R(qw):
        w, x, y, z = qw
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )

    M, B = _ros2.M_NED_FROM_ENU, _ros2.B_FRD_FROM_FLU
    for a, b in zip(q, q_enu, strict=True):
        np.testing.assert_allclose(R(b), M @ R(a) @ B, atol=1e-12)
    np.testing.assert_allclose(_ros2.q_ned_frd_from_enu_flu(q_enu), q, atol=1e-12)


# --------------------------------------------------------------------------- real files


def _plain_counts(path: Path) -> dict[str, int]:
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for _s, ch, _m in make_reader(f).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
    return counts


def test_real_rosbag2_files(shared_data: Path) -> None:
    files = sorted((shared_data / "mcap" / "rosbag2").glob("*.mcap"))
    assert len(files) >= 5
    for f in files:
        tables = read_messages(f)
        got = {t: len(v.messages) for t, v in tables.items() if len(v.messages)}
        assert got == _plain_counts(f), f.name
        ds = read_mcap(f)  # no jvslam streams in these: everything is listed as unmapped
        unmapped = json.loads(ds.metadata["jvslam.read.unmapped_topics"])
        assert {u["topic"] for u in unmapped} == set(tables)
        rows = {r["topic"]: r["count"] for r in summarize(f)["topics"]}
        assert {t: c for t, c in rows.items() if c} == got
    talker = read_messages(shared_data / "mcap/rosbag2/talker.mcap")
    assert [m.data for m in talker["/topic"].messages] == [f"Hello, world! {i}" for i in range(10)]
    assert talker["/topic"].msgtype == "std_msgs/msg/String"
    seek = read_messages(shared_data / "mcap/rosbag2/test_bag_for_seek_0.mcap")["topic1"]
    assert seek.msgtype == "test_msgs/msg/BasicTypes"  # stored as the old name test_msgs/BasicTypes
    assert np.all(np.diff(seek.log_time_ns) > 0)
    strings = read_messages(shared_data / "mcap/rosbag2/rewriter_b_0.mcap")["c_strings"]
    assert all(m.string_value_default1 == "Hello world!" for m in strings.messages)
    assert all(m.string_value.startswith("stringval") for m in strings.messages)
    # Service events (schema = .srv text): responses carry sum = a + b of their request.
    ev = read_messages(shared_data / "mcap/rosbag2/topics_and_services.mcap")
    events = ev["/add_two_ints/_service_event"].messages
    assert len(events) == 6
    reqs = {e.info.sequence_number: e.request[0] for e in events if len(e.request)}
    resps = [e for e in events if len(e.response)]
    assert resps and all(
        e.response[0].sum == reqs[e.info.sequence_number].a + reqs[e.info.sequence_number].b
        for e in resps
        if e.info.sequence_number in reqs
    )


# --------------------------------------------------------------------------- damaged / bad input


def test_truncated_file_keeps_messages_before_damage(tmp_path: Path) -> None:
    ds, _ = make_dataset(n_imu=2000, n_img=6)
    p = write_mcap(ds, tmp_path / "full.mcap", chunk_size=8192)
    from mcap.reader import make_reader

    data = p.read_bytes()
    with open(p, "rb") as f:
        data_end = make_reader(f).get_summary().chunk_indexes[-1].chunk_start_offset
    ref_imu = ds.streams["imu"]
    prev = -1
    for frac in (0.2, 0.45, 0.7, 0.999):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(data_end * frac)])
        with pytest.warns(UserWarning, match="truncated or corrupt"):
            r = read_mcap(cut)
        assert any("truncated" in w and str(cut) in w for w in r.warnings)
        n = len(r.streams["imu"]) if "imu" in r.streams else 0
        assert n >= prev and n < len(ref_imu)
        prev = n
        if n:
            np.testing.assert_array_equal(r.streams["imu"]["accel"], ref_imu["accel"][:n])
    assert prev > len(ref_imu) // 2
    # Damage only in the summary section: every message is still there.
    (tmp_path / "tail.mcap").write_bytes(data[:-30])
    r = read_mcap(tmp_path / "tail.mcap")
    assert len(r.streams["imu"]) == len(ref_imu)


def test_corrupt_chunk_is_skipped(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    ds, _ = make_dataset(n_imu=2000, n_img=2)
    p = write_mcap(ds, tmp_path / "x.mcap", chunk_size=8192, compression="none")
    with open(p, "rb") as f:
        ci = make_reader(f).get_summary().chunk_indexes
    data = bytearray(p.read_bytes())
    mid = ci[len(ci) // 2]
    at = mid.chunk_start_offset + mid.chunk_length // 2
    data[at : at + 64] = b"\xff" * 64
    p.write_bytes(bytes(data))
    with pytest.warns(UserWarning):
        r = read_mcap(p)
    assert any("corrupt" in w for w in r.warnings)
    assert 0.5 * 2000 < len(r.streams["imu"]) < 2000


def test_garbage_and_empty_files(tmp_path: Path) -> None:
    g = tmp_path / "garbage.mcap"
    g.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(DatasetError, match="garbage.mcap.*not an MCAP"):
        read_mcap(g)
    e = tmp_path / "empty.mcap"
    e.write_bytes(b"")
    with pytest.raises(DatasetError, match="empty.mcap"):
        read_mcap(e)
    with pytest.raises(DatasetError, match="no such file"):
        read_mcap(tmp_path / "missing.mcap")


def test_missing_required_topic_lists_what_exists(written: tuple, tmp_path: Path) -> None:
    p = written[2]
    with pytest.raises(DatasetError, match=r"missing wind.*/imu/data \[sensor_msgs/msg/Imu"):
        read_mcap(p, require=("imu", "wind"))
    with pytest.raises(DatasetError, match="not in the file.*topics: "):
        read_mcap(p, {"imu": "/does/not/exist"})


def _write_raw(path: Path, items: list[tuple[str, str, int, object]]) -> None:
    """Hand-made MCAP: (topic, msgtype, log_time, rosbags message) in the given order."""
    from mcap.writer import Writer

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


def _imu(t: int, ax: float = 0.0):
    return _ros2.build_imu(t, "imu_link", np.zeros(3), np.array([ax, 0.0, 0.0]))


def test_duplicate_and_out_of_order_stamps(tmp_path: Path) -> None:
    ms = 1_000_000
    stamps = [0, 5, 10, 10, 15, 12, 20, 25, 500, 30, 35]  # dup at 3, small swap at 5, big at 9
    items = [
        ("/imu/data", "sensor_msgs/msg/Imu", T0 + i * ms, _imu(T0 + s * ms, float(i)))
        for i, s in enumerate(stamps)
    ]
    p = tmp_path / "order.mcap"
    _write_raw(p, items)
    with pytest.warns(UserWarning):
        r = read_mcap(p)
    s = r.streams["imu"]
    assert np.all(np.diff(s.t_ns) > 0) and len(s) == len(stamps) - 1
    np.testing.assert_array_equal(s["accel"][:, 0], [0, 1, 2, 5, 4, 6, 7, 9, 10, 8])
    assert any("duplicate" in w and "message index 3" in w for w in r.warnings)
    assert any("go back" in w and "sorted" in w for w in r.warnings)
    with pytest.raises(DatasetError, match="/imu/data"):
        read_mcap(p, strict=True)
    # Only a small reorder (< 100 ms): sorted silently.
    small = [it for it in items if it[2] not in (T0 + 3 * ms, T0 + 8 * ms)]
    _write_raw(tmp_path / "small.mcap", small)
    r = read_mcap(tmp_path / "small.mcap", strict=True)
    assert r.warnings == [] and np.all(np.diff(r.streams["imu"].t_ns) > 0)


def test_nan_samples_dropped_or_strict(tmp_path: Path) -> None:
    ds, _ = make_dataset(n_imu=100, n_img=2)
    ds.streams["imu"].fields["accel"][7, 1] = np.nan
    ds.streams["gps"].fields["h"][1] = np.inf
    p = write_mcap(ds, tmp_path / "nan.mcap")
    with pytest.warns(UserWarning, match="NaN"):
        r = read_mcap(p)
    assert len(r.streams["imu"]) == 99 and np.isfinite(r.streams["imu"]["accel"]).all()
    assert T0 + 7 * 5_000_000 not in r.streams["imu"].t_ns
    assert len(r.streams["gps"]) == len(ds.streams["gps"]) - 1
    assert any("/imu/data" in w and "message index 7" in w for w in r.warnings)
    with pytest.raises(DatasetError, match=r"nan.mcap.*/imu/data.*message index 7"):
        read_mcap(p, strict=True)


def test_wrong_size_and_bad_encoding_frames(tmp_path: Path) -> None:
    good = _frames(1)[0]
    items = [
        (
            "/camera/image_raw",
            "sensor_msgs/msg/Image",
            T0 + i,
            _ros2.build_raw_image(T0 + i, "cam", good if i != 2 else good[:, :-4].copy()),
        )
        for i in range(4)
    ]
    p = tmp_path / "size.mcap"
    _write_raw(p, items)
    with pytest.raises(DatasetError, match=r"size.mcap.*/camera/image_raw.*message 2.*60x48"):
        read_mcap(p)
    bad = _ros2.build_raw_image(T0, "cam", good)
    bad.encoding = "yuv422"
    _write_raw(tmp_path / "enc.mcap", [("/camera/image_raw", "sensor_msgs/msg/Image", T0, bad)])
    with pytest.raises(DatasetError, match="enc.mcap.*/camera/image_raw.* message 0.*yuv422"):
        read_mcap(tmp_path / "enc.mcap")
    short = _ros2.build_raw_image(T0, "cam", good)
    short.data = short.data[:-10]
    _write_raw(tmp_path / "short.mcap", [("/cam", "sensor_msgs/msg/Image", T0, short)])
    with pytest.raises(DatasetError, match="short.mcap: topic '/cam' message 0.*bytes"):
        read_mcap(tmp_path / "short.mcap")
    # Compressed frame of the wrong size: found on access, naming topic and frame.
    jp = [
        _ros2.build_compressed_image(
            T0 + i, "cam", "jpeg", _ros2.encode_image(good if i != 1 else good[:-8], "jpeg")
        )
        for i in range(3)
    ]
    _write_raw(
        tmp_path / "cj.mcap",
        [
            ("/camera/image/compressed", "sensor_msgs/msg/CompressedImage", T0 + i, m)
            for i, m in enumerate(jp)
        ],
    )
    im = read_mcap(tmp_path / "cj.mcap").images["camera"]
    im[0]
    with pytest.raises(DatasetError, match=r"frame 1.*/camera/image/compressed"):
        im[1]


# --------------------------------------------------------------------------- topic map, info


def test_user_topic_map_and_autodetect(tmp_path: Path) -> None:
    items = [("/my/imu", "sensor_msgs/msg/Imu", T0 + i, _imu(T0 + i * 1000)) for i in range(5)]
    items += [
        (
            "/chatter",
            "sensor_msgs/msg/FluidPressure",
            T0 + 9,
            _ros2.build_pressure(T0 + 9, "b", 1e5),
        )
    ]
    items += [
        (
            "/a/vel",
            "geometry_msgs/msg/TwistStamped",
            T0 + 10,
            _ros2.build_twist(T0 + 10, "map", np.ones(3)),
        )
    ]
    p = tmp_path / "m.mcap"
    _write_raw(p, items)
    r = read_mcap(p)  # auto-detected: single Imu and FluidPressure channels
    assert len(r.streams["imu"]) == 5 and r.streams["baro"].topic == "/chatter"
    assert "fc_velocity" not in r.streams  # Twist is ambiguous: never auto-detected
    assert "/a/vel" in r.metadata["jvslam.read.unmapped_topics"]
    cfg = tmp_path / "topics.toml"
    cfg.write_text('[topics]\nfc_velocity = "/a/vel"\n')
    r = read_mcap(p, cfg)
    np.testing.assert_allclose(r.streams["fc_velocity"]["v_ned"], [[1.0, 1.0, -1.0]])
    (tmp_path / "t.json").write_text(json.dumps({"gps_vel": "/a/vel"}))
    assert "gps_vel" in read_mcap(p, tmp_path / "t.json").streams
    with pytest.raises(DatasetError, match="expected one of"):
        read_mcap(p, {"imu": "/a/vel"})


def test_info_json_reports_rates(written: tuple, capsys: pytest.CaptureFixture) -> None:
    from jvslam.cli import main

    ds, _, p = written
    assert main(["info", str(p), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    rows = {r["topic"]: r for r in s["topics"]}
    assert rows["/imu/data"]["count"] == 1000
    assert rows["/imu/data"]["rate_hz"] == pytest.approx(200.0, rel=1e-9)
    assert rows["/gps/fix"]["rate_hz"] == pytest.approx(5.0, rel=1e-9)
    cam = s["cameras"]["camera"]
    d = np.diff(ds.images["camera"].t_ns) * 1e-6
    assert cam["rate_hz"] == pytest.approx(1000.0 / d.mean())
    assert cam["interval_ms"]["p95"] == pytest.approx(np.percentile(d, 95))
    assert cam["interval_ms"]["max"] == pytest.approx(d.max())
    assert cam["nominal_fps"] == 30.0
    assert cam["rate_mismatch"] == pytest.approx(cam["rate_hz"] / 30.0 - 1.0)
    assert main(["info", str(p)]) == 0
    out = capsys.readouterr().out
    assert "/imu/data" in out and "nominal 30 fps" in out


def test_info_gaps_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from jvslam.cli import main
    from jvslam.io._summary import summarize

    stamps = list(range(0, 100, 10)) + [300, 310, 320, 900, 910]  # gaps of 180 and 580 ms
    _write_raw(
        tmp_path / "g.mcap",
        [
            ("/imu/data", "sensor_msgs/msg/Imu", T0 + s * 10**6, _imu(T0 + s * 10**6))
            for s in stamps
        ],
    )
    g = summarize(tmp_path / "g.mcap")["topics"][0]["gaps"]
    assert g["count"] == 2 and g["largest_s"] == pytest.approx(0.58)
    (tmp_path / "bad.mcap").write_bytes(b"not an mcap at all")
    assert main(["info", str(tmp_path / "bad.mcap")]) == 2
    assert "not an MCAP" in capsys.readouterr().err


# --------------------------------------------------------------------------- other containers


def test_ros1_bag_and_sqlite_rosbag2(tmp_path: Path) -> None:
    """Bags written by rosbags (independent writers): ROS 1 .bag and rosbag2 with sqlite3."""
    from rosbags.rosbag1 import Writer as Bag1Writer
    from rosbags.rosbag2 import Writer as Bag2Writer
    from rosbags.typesys import Stores, get_typestore

    ts1 = get_typestore(Stores.ROS1_NOETIC)
    T = ts1.types
    with Bag1Writer(tmp_path / "euroc.bag") as w:
        c = w.add_connection("/imu0", "sensor_msgs/msg/Imu", typestore=ts1)
        for i in range(10):
            t = T0 + i * 5_000_000
            stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
            V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
            m = T["sensor_msgs/msg/Imu"](
                header=T["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="imu4"),
                orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.array([-1.0] + [0.0] * 8),
                angular_velocity=V(x=0.1, y=0.2, z=0.3),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=V(x=float(i), y=0.5, z=9.81),
                linear_acceleration_covariance=np.zeros(9),
            )
            w.write(c, t + 123, ts1.serialize_ros1(m, "sensor_msgs/msg/Imu"))
    r = read_mcap(tmp_path / "euroc.bag")
    s = r.streams["imu"]
    np.testing.assert_array_equal(s.t_ns, T0 + np.arange(10) * 5_000_000)  # header stamps
    np.testing.assert_allclose(s["accel"][:, 0], np.arange(10))
    np.testing.assert_allclose(s["accel"][0], [0.0, -0.5, -9.81])
    np.testing.assert_allclose(s["gyro"][0], [0.1, -0.2, -0.3])
    assert s.frame_id == "imu4" and "q_ned_from_body" not in s.fields

    ts2 = _ros2.typestore()
    with Bag2Writer(tmp_path / "sq", version=8) as w:
        c = w.add_connection("/mag", "sensor_msgs/msg/MagneticField", typestore=ts2)
        for i in range(5):
            m = _ros2.build_mag(T0 + i, "imu_link", np.array([1e-5, 2e-5, 3e-5 * i]))
            w.write(c, T0 + i, ts2.serialize_cdr(m, "sensor_msgs/msg/MagneticField"))
    assert (tmp_path / "sq" / "sq.db3").exists()
    r = read_mcap(tmp_path / "sq")
    np.testing.assert_allclose(r.streams["mag"]["field"][:, 2], -3e-5 * np.arange(5))


def test_undecodable_messages_are_skipped_not_fatal(tmp_path: Path) -> None:
    from mcap.writer import Writer

    ts = _ros2.typestore()
    good = _ros2.encode_image(_frames(1)[0], "jpeg")
    p = tmp_path / "junk.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        chans = {}
        for topic, typ in (
            ("/imu/data", "sensor_msgs/msg/Imu"),
            ("/camera/image/compressed", "sensor_msgs/msg/CompressedImage"),
        ):
            sid = w.register_schema(typ, "ros2msg", _ros2.msgdef(typ).encode())
            chans[topic] = w.register_channel(topic, "cdr", sid)
        for i in range(6):
            t = T0 + i * 10**7
            imu = bytes(ts.serialize_cdr(_imu(t, float(i)), "sensor_msgs/msg/Imu"))
            img = bytes(
                ts.serialize_cdr(
                    _ros2.build_compressed_image(t, "cam", "jpeg", good),
                    "sensor_msgs/msg/CompressedImage",
                )
            )
            w.add_message(chans["/imu/data"], t, imu if i != 2 else b"\x00\x01junk", t)
            w.add_message(chans["/camera/image/compressed"], t, img if i != 4 else b"\xff" * 9, t)
        w.finish()
    with pytest.warns(UserWarning):
        r = read_mcap(p)
    np.testing.assert_array_equal(r.streams["imu"]["accel"][:, 0], [0, 1, 3, 4, 5])
    assert len(r.images["camera"]) == 5 and r.images["camera"][4].shape == (H, W, 3)
    assert any("/imu/data' message 2" in w for w in r.warnings)
    assert any("/camera/image/compressed' message 4" in w for w in r.warnings)
    assert not any("truncated" in w for w in r.warnings)
    with pytest.raises(DatasetError, match="message 2: cannot decode"):
        read_mcap(p, strict=True)


@pytest.mark.parametrize("compression", ["none", "zstd", "lz4"])
def test_cut_off_chunk_is_salvaged(tmp_path: Path, compression: str) -> None:
    """A recording that crashed mid-chunk (one big chunk here): its complete records survive."""
    ds, _ = make_dataset(n_imu=2000, n_img=3)
    p = write_mcap(ds, tmp_path / "big.mcap", chunk_size=1 << 24, compression=compression)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.warns(UserWarning, match="cut-off chunk"):
        r = read_mcap(cut)
    n = len(r.streams["imu"])
    assert 100 < n < 2000
    np.testing.assert_array_equal(r.streams["imu"]["accel"], ds.streams["imu"]["accel"][:n])
    assert r.images["camera"][0].shape == (H, W, 3)  # payload kept in memory: no chunk to re-read


def test_import_io_does_not_load_jax():
    """`jvslam info` stays fast: the replay names (which need JAX) load on first use."""
    import subprocess
    import sys

    code = (
        "import sys, jvslam.io as io; assert 'jax' not in sys.modules, 'jax imported'; "
        "io.build_replay_steps; assert 'jax' in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
