"""OpenPilot .opl / UAVTalk importer and UAVObject definitions.

References independent of the code under test: object IDs printed by OpenPilot's own tools
(GCS, RELEASE-14.06) and the IDs in a third-party 12.10 UAVTalk header (MinimOSD-Extra
``UAVTalk.h``), the literal last row of OpenPilot's ``pios_crc.c`` table, a bitwise CRC-8, and a
small .opl writer here that reads the shared XML definitions with its own parser and packs
payloads with ``struct``. Logs are written in both wire layouts (14.x: instance ID always;
2012: only for multi-instance objects).
"""

from __future__ import annotations

import json
import re
import struct
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from jvslam.io import DatasetError
from jvslam.io.importers import _opl as opl
from jvslam.io.importers._uavobjects import parse_uavobject_xml, read_uavobject_definitions

DEFS = "openpilot-uavobjects"

# ----------------------------------------------------------------------- independent writer

_FMT = {
    "int8": "b",
    "int16": "h",
    "int32": "i",
    "uint8": "B",
    "uint16": "H",
    "uint32": "I",
    "float": "f",
    "enum": "B",
}
_SZ = {
    "int8": 1,
    "int16": 2,
    "int32": 4,
    "uint8": 1,
    "uint16": 2,
    "uint32": 4,
    "float": 4,
    "enum": 1,
}


def _crc8_bitwise(data: bytes) -> int:
    c = 0
    for b in data:
        c ^= b
        for _ in range(8):
            c = ((c << 1) ^ 0x07) & 0xFF if c & 0x80 else (c << 1) & 0xFF
    return c


class Layout:
    """The test's own reading of one XML definition: fields in packing order."""

    def __init__(self, path: Path) -> None:
        obj = ET.parse(path).getroot().find("object")
        self.name = obj.get("name")
        self.single = obj.get("singleinstance") == "true"
        fields = []
        for fe in obj.findall("field"):
            if fe.get("cloneof"):
                src = next(f for f in fields if f[0] == fe.get("cloneof"))
                fields.append((fe.get("name"),) + src[1:])
                continue
            if fe.get("elementnames"):
                n = len([x for x in fe.get("elementnames").split(",") if x.strip()])
            elif fe.find("elementnames") is not None:
                n = len(fe.find("elementnames").findall("elementname"))
            else:
                n = int(fe.get("elements"))
            opts = ()
            if fe.get("type") == "enum":
                opts = (
                    tuple(o.strip() for o in fe.get("options").split(","))
                    if fe.get("options")
                    else tuple(o.text for o in fe.iter("option"))
                )
            fields.append((fe.get("name"), fe.get("type"), n, opts))
        # largest element first, ties in XML order
        self.fields = sorted(fields, key=lambda f: -_SZ[f[1]])
        self.size = sum(_SZ[t] * n for _, t, n, _ in self.fields)

    def pack(self, values: dict) -> bytes:
        out = b""
        for name, t, n, opts in self.fields:
            v = values.get(name, [0] * n)
            v = [v] if np.ndim(v) == 0 else list(v)
            v = [opts.index(x) if isinstance(x, str) else x for x in v]
            out += struct.pack("<" + _FMT[t] * n, *v)
        return out

    def random(self, rng: np.random.Generator) -> dict:
        vals = {}
        for name, t, n, opts in self.fields:
            if t == "float":
                v = rng.normal(0, 100, n).astype(np.float32).astype(float)
            elif t == "enum":
                v = rng.integers(0, len(opts), n)
            else:
                info = np.iinfo(np.dtype(_FMT[t]))
                v = rng.integers(info.min, info.max, n, endpoint=True)
            vals[name] = v.tolist() if n > 1 else v.tolist()[0]
        return vals


def packet(
    oid: int, payload: bytes = b"", kind: int = 0, inst: int | None = None, ts: int | None = None
) -> bytes:
    typ = 0x20 | kind | (0x80 if ts is not None else 0)
    extra = (struct.pack("<H", inst) if inst is not None else b"") + (
        struct.pack("<H", ts & 0xFFFF) if ts is not None else b""
    )
    body = struct.pack("<BBHI", 0x3C, typ, 8 + len(extra) + len(payload), oid) + extra + payload
    return body + bytes([_crc8_bitwise(body)])


def opl_file(records: list[tuple[int, bytes]]) -> bytes:
    return b"".join(struct.pack("<iq", ms, len(b)) + b for ms, b in records)


@pytest.fixture(scope="module")
def d14(shared_data):
    return read_uavobject_definitions(shared_data / DEFS / "release-14.06")


@pytest.fixture(scope="module")
def d12(shared_data):
    return read_uavobject_definitions(shared_data / DEFS / "opencvslam-2012")


def _lay(shared_data: Path, version: str, name: str) -> Layout:
    return Layout(shared_data / DEFS / version / f"{name.lower()}.xml")


# ------------------------------------------------------------------------- definitions / IDs


def test_object_ids_release_14_06(d14):
    # printed by OpenPilot's ground station for RELEASE-14.06
    assert d14.by_name["AttitudeState"].id == 0xD7E0D964
    assert d14.by_name["PositionState"].id == 0x4AFDB658
    assert d14.by_name["CameraDesired"].id == 0x6440104E
    assert len(d14) == 101


def test_object_ids_2012_vs_12_10_header(d12, shared_data):
    # IDs of OpenPilot RELEASE-12.10 as listed in MinimOSD-Extra's UAVTalk.h; the 2012
    # opencvslam branch shares these definitions
    ref = {
        "AttitudeActual": 0x33DAD5E6,
        "GPSPosition": 0xE2A323B6,
        "FlightTelemetryStats": 0x2F7E2902,
        "GCSTelemetryStats": 0xABC72744,
        "ManualControlCommand": 0x1E82C2D2,
        "GPSTime": 0xD4478084,
    }
    for name, oid in ref.items():
        assert d12.by_name[name].id == oid, name
    # the branch's FlightStatus lacks 12.10's "Autotune" flight mode: adding that option back
    # gives 12.10's ID, so enum options are hashed as the generator does
    text = (shared_data / DEFS / "opencvslam-2012" / "flightstatus.xml").read_text()
    assert d12.by_name["FlightStatus"].id != 0x9B6A127E
    (fs,) = parse_uavobject_xml(
        text.replace("Stabilized3,AltitudeHold", "Stabilized3,Autotune,AltitudeHold")
    )
    assert fs.id == 0x9B6A127E
    assert len(d12) == 60


def test_definitions_both_layouts(d14, d12, shared_data):
    root = shared_data / DEFS / "release-14.06"
    ti = d14.by_name["TaskInfo"]  # <elementnames><elementname> child lists
    n_names = len(re.findall(r"<elementname>", (root / "taskinfo.xml").read_text())) // 3
    assert ti.field("StackRemaining").elements == n_names
    assert ti.field("StackRemaining").element_names[0] == "System"
    assert ti.field("Running").type == "enum" and ti.field("Running").options == ("False", "True")
    ms = d14.by_name["MixerSettings"]  # <options><option> lists and cloneof
    assert ms.field("Curve2Source").options[:3] == ("Throttle", "Roll", "Pitch")
    for k in range(2, 13):
        c, p = ms.field(f"Mixer{k}Type"), ms.field("Mixer1Type")
        assert (c.type, c.elements, c.options) == (p.type, p.elements, p.options)
    g = d12.by_name["GPSPosition"]  # 2012 attribute layout; packing: largest first, stable
    assert [f.name for f in g.fields] == [
        "Latitude",
        "Longitude",
        "Altitude",
        "GeoidSeparation",
        "Heading",
        "Groundspeed",
        "PDOP",
        "HDOP",
        "VDOP",
        "Status",
        "Satellites",
    ]
    assert g.field("Latitude").units == "degrees x 10^-7" and g.num_bytes == 38
    for ver, defs in (("release-14.06", d14), ("opencvslam-2012", d12)):
        for d in defs.values():  # the test's own parser agrees on size and order
            lay = Layout(Path(d.path))
            assert lay.size == d.num_bytes and [f[0] for f in lay.fields] == [
                f.name for f in d.fields
            ], (ver, d.name)


def test_definition_errors(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        read_uavobject_definitions(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no UAVObject definitions"):
        read_uavobject_definitions(tmp_path)
    (tmp_path / "bad.xml").write_text("<xml><object name='X' singleinstance='true'")
    with pytest.raises(DatasetError, match="bad.xml: not well-formed"):
        read_uavobject_definitions(tmp_path)


def test_crc8():
    # last row of crc_table[] in OpenPilot's pios_crc.c
    last = [
        0xDE,
        0xD9,
        0xD0,
        0xD7,
        0xC2,
        0xC5,
        0xCC,
        0xCB,
        0xE6,
        0xE1,
        0xE8,
        0xEF,
        0xFA,
        0xFD,
        0xF4,
        0xF3,
    ]
    assert opl.CRC8_TABLE[240:].tolist() == last
    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 100):
        b = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert opl.crc8(b) == _crc8_bitwise(b)


# ---------------------------------------------------------------------------- round trips


def _roundtrip_log(shared_data, d14, rng):
    names = [
        "SystemStats",
        "GPSTime",
        "ManualControlCommand",
        "OPLinkStatus",
        "TaskInfo",
        "GPSPositionSensor",
    ]
    lays = {n: _lay(shared_data, "release-14.06", n) for n in names}
    wp = _lay(shared_data, "release-14.06", "Waypoint")
    sent: dict[str, list] = {n: [] for n in names}
    sent_wp: dict[int, list] = {0: [], 1: [], 2: []}
    recs = []
    t = 5
    for i in range(40):
        buf = b""
        for n in names:
            v = lays[n].random(rng)
            if n == "GPSPositionSensor":
                v["Status"] = "NoFix"  # keeps it a generic stream
            sent[n].append(v)
            buf += packet(d14.by_name[n].id, lays[n].pack(v), inst=0)
        inst = i % 3
        v = wp.random(rng)
        sent_wp[inst].append(v)
        buf += packet(d14.by_name["Waypoint"].id, wp.pack(v), inst=inst)
        recs.append((t, buf))
        t += 20
    return recs, sent, sent_wp, lays


def _check_values(stream, sent_list, lay):
    for name, t, _n, opts in lay.fields:
        got = stream[name]
        want = np.array([v[name] for v in sent_list])
        if t == "enum":
            want = np.array(
                [
                    [opts.index(x) if isinstance(x, str) else x for x in np.atleast_1d(w)]
                    for w in want
                ]
            ).reshape(want.shape)
        np.testing.assert_array_equal(got.reshape(want.shape), want, err_msg=f"{lay.name}.{name}")


def test_roundtrip_every_field_type(shared_data, d14, tmp_path):
    rng = np.random.default_rng(1)
    recs, sent, sent_wp, lays = _roundtrip_log(shared_data, d14, rng)
    p = tmp_path / "rt.opl"
    p.write_bytes(opl_file(recs))
    ds = opl.import_opl(p, d14, strict=True)
    covered = set()
    for n, lay in lays.items():
        _check_values(ds.streams[f"uavo_{n}"], sent[n], lay)
        covered |= {f[1] for f in lay.fields}
    assert covered == set(_FMT)  # int8 .. enum
    wp = _lay(shared_data, "release-14.06", "Waypoint")
    for inst, vals in sent_wp.items():  # multi-instance: one stream per instance
        s = ds.streams[f"uavo_Waypoint_{inst}"]
        _check_values(s, vals, wp)
        assert len(s) == len(vals)
    s = opl.opl_summary(ds)
    assert s["framing"].startswith("14.x") and s["packets"]["total"] == 40 * 7
    assert s["objects"]["SystemStats"]["rate_hz"] == pytest.approx(50.0)
    assert s["objects"]["Waypoint[1]"]["samples"] == 13
    assert ds.warnings == []
    meta = json.loads(ds.metadata["jvslam.opl.objects"])
    assert meta["GPSPositionSensor"]["fields"]["Status"]["options"] == [
        "NoGPS",
        "NoFix",
        "Fix2D",
        "Fix3D",
    ]
    assert meta["GPSPositionSensor"]["fields"]["Latitude"]["units"] == "degrees x 10^-7"
    # generic streams (arrays, enums, instances) come back from the MCAP unchanged
    from jvslam.io import read_mcap, write_mcap

    back = read_mcap(write_mcap(ds, tmp_path / "rt.mcap"))
    assert back.warnings == []
    for name, st in ds.streams.items():
        np.testing.assert_array_equal(back.streams[name].t_ns, st.t_ns)
        for k, v in st.fields.items():
            np.testing.assert_array_equal(back.streams[name][k], v, err_msg=f"{name}.{k}")


def test_roundtrip_2012_framing(shared_data, d12, tmp_path):
    """2012 wire layout: no instance ID for single-instance objects, one for multi-instance
    ones; a timestamped single-instance packet has its FC time right after the object ID."""
    rng = np.random.default_rng(2)
    ss, acc = (_lay(shared_data, "opencvslam-2012", n) for n in ("SystemStats", "AccessoryDesired"))
    gt = _lay(shared_data, "opencvslam-2012", "GPSTime")
    sent_ss, sent_acc = [], {0: [], 1: []}
    recs = []
    for i in range(20):
        v = ss.random(rng)
        sent_ss.append(v)
        buf = packet(d12.by_name["SystemStats"].id, ss.pack(v))  # no instance ID
        w = acc.random(rng)
        sent_acc[i % 2].append(w)
        buf += packet(d12.by_name["AccessoryDesired"].id, acc.pack(w), inst=i % 2)
        g = {"Year": 2012, "Month": 5, "Day": 1, "Hour": 10, "Minute": 0, "Second": i}
        buf += packet(d12.by_name["GPSTime"].id, gt.pack(g), ts=1000 * i + 7)
        recs.append((100 + 1000 * i + 3 * (i % 3), buf))
    p = tmp_path / "f2012.opl"
    p.write_bytes(opl_file(recs))
    ds = opl.import_opl(p, d12, strict=True)
    _check_values(ds.streams["uavo_SystemStats"], sent_ss, ss)
    for inst, vals in sent_acc.items():
        _check_values(ds.streams[f"uavo_AccessoryDesired_{inst}"], vals, acc)
    g = ds.streams["uavo_GPSTime"]
    assert g["Second"].tolist() == list(range(20))
    np.testing.assert_array_equal(np.diff(g.t_ns), 1_000_000_000)  # FC time, not receive jitter
    s = opl.opl_summary(ds)
    assert s["framing"].startswith("2012") and s["packets"]["timestamped"] == 20


def _flight_records(shared_data, defs, era: str, n: int = 200):
    """A synthetic flight with the sensor/state objects of one definition version."""
    from scipy.spatial.transform import Rotation

    v = "release-14.06" if era == "14" else "opencvslam-2012"
    names = {
        "att": "AttitudeState" if era == "14" else "AttitudeActual",
        "gyro": "GyroSensor" if era == "14" else "Gyros",
        "acc": "AccelSensor" if era == "14" else "Accels",
        "mag": "MagSensor" if era == "14" else "Magnetometer",
        "baro": "BaroSensor" if era == "14" else "BaroAltitude",
        "gps": "GPSPositionSensor" if era == "14" else "GPSPosition",
        "pos": "PositionState" if era == "14" else "PositionActual",
        "vel": "VelocityState" if era == "14" else "VelocityActual",
        "home": "HomeLocation",
    }
    if era == "14":
        names["gvel"] = "GPSVelocitySensor"
    lay = {k: _lay(shared_data, v, nm) for k, nm in names.items()}
    oid = {k: defs.by_name[nm].id for k, nm in names.items()}
    inst = 0 if era == "14" else None

    def pk(k, vals):
        return packet(oid[k], lay[k].pack(vals), inst=inst)

    truth = {k: [] for k in ("t_att", "q", "rpy", "t_gyro", "gyro", "t_acc", "acc", "gps")}
    ii = np.arange(n)
    rpy_all = np.radians(np.stack([10 * np.sin(0.05 * ii), -5.0 + 0.01 * ii, 170.0 + 0.2 * ii], 1))
    rpy_all[:, 2] = (rpy_all[:, 2] + np.pi) % (2 * np.pi) - np.pi
    xyzw = Rotation.from_euler("ZYX", rpy_all[:, ::-1]).as_quat()  # yaw, pitch, roll
    q_all = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)  # scalar first (q1)
    recs = [
        (
            0,
            pk(
                "home",
                {"Set": "TRUE", "Latitude": 472345678, "Longitude": 85123456, "Altitude": 480.5},
            ),
        )
    ]
    for i in range(n):
        t = 10 + 10 * i  # 100 Hz
        rpy, q = rpy_all[i], q_all[i]
        g = [0.5 * i, -0.25 * i, 1.0]
        a = [0.01 * i, 0.2, -9.81 + 0.001 * i]
        buf = pk(
            "att",
            {
                "q1": q[0],
                "q2": q[1],
                "q3": q[2],
                "q4": q[3],
                "Roll": np.degrees(rpy[0]),
                "Pitch": np.degrees(rpy[1]),
                "Yaw": np.degrees(rpy[2]),
            },
        )
        buf += pk("gyro", {"x": g[0], "y": g[1], "z": g[2], "temperature": 30.0})
        recs.append((t, buf))
        # accel arrives 3 ms later in its own record
        recs.append((t + 3, pk("acc", {"x": a[0], "y": a[1], "z": a[2], "temperature": 31.0})))
        truth["t_att"].append(t)
        truth["q"].append(np.asarray(q, np.float32))
        truth["rpy"].append(np.float32(np.degrees(rpy)))
        truth["t_gyro"].append(t)
        truth["gyro"].append(g)
        truth["t_acc"].append(t + 3)
        truth["acc"].append(a)
        if i % 2 == 0:
            recs.append(
                (
                    t + 5,
                    pk("mag", {"x": 200.0, "y": -10.0, "z": 420.0})
                    + pk("baro", {"Pressure": 96.5, "Temperature": 25.0, "Altitude": 440.0})
                    + pk("pos", {"North": 0.1 * i, "East": -0.05 * i, "Down": -2.0})
                    + pk("vel", {"North": 1.0, "East": -0.5, "Down": 0.0}),
                )
            )
        if i % 20 == 0:
            st = "NoFix" if i == 0 else "Fix3D"
            gv = {
                "Status": st,
                "Latitude": 472345678 + 10 * i,
                "Longitude": 85123456 - 5 * i,
                "Altitude": 432.1,
                "GeoidSeparation": 48.4,
                "Heading": 90.0,
                "Groundspeed": 1.2,
                "Satellites": 9,
                "PDOP": 1.8,
                "HDOP": 1.1,
                "VDOP": 1.5,
            }
            buf = pk("gps", gv)
            if "gvel" in lay:
                buf += pk("gvel", {"North": 1.0, "East": -0.5, "Down": 0.1})
            recs.append((t + 7, buf))
            truth["gps"].append((t + 7, gv))
    return recs, truth


@pytest.mark.parametrize("era", ["14", "2012"])
def test_mapping_units_frames_and_mcap(shared_data, d14, d12, tmp_path, era):
    from jvslam.io import read_mcap, write_mcap

    defs = d14 if era == "14" else d12
    recs, tr = _flight_records(shared_data, defs, era)
    p = tmp_path / f"flight{era}.opl"
    p.write_bytes(opl_file(recs))
    ds = opl.import_opl(p, defs)
    s = opl.opl_summary(ds)
    assert s["framing"].startswith("14.x" if era == "14" else "2012")
    att = ds.streams["fc_attitude"]
    np.testing.assert_array_equal(att.t_ns, np.asarray(tr["t_att"]) * 1_000_000)
    qt = np.asarray(tr["q"], np.float64)
    qt /= np.linalg.norm(qt, axis=1, keepdims=True)
    np.testing.assert_allclose(att["q_ned_from_body"], qt, atol=1e-12)
    # q1 is the scalar and q maps body to NED: its Hamilton rotation matrix equals
    # Rz(yaw) Ry(pitch) Rx(roll) built from the logged Roll/Pitch/Yaw
    w, x, y, z = att["q_ned_from_body"].T
    R_q = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    r, p_, yw = att["rpy"].T
    c, s_ = np.cos, np.sin
    one, zero = np.ones_like(r), np.zeros_like(r)
    Rx = np.stack(
        [
            np.stack([one, zero, zero], -1),
            np.stack([zero, c(r), -s_(r)], -1),
            np.stack([zero, s_(r), c(r)], -1),
        ],
        -2,
    )
    Ry = np.stack(
        [
            np.stack([c(p_), zero, s_(p_)], -1),
            np.stack([zero, one, zero], -1),
            np.stack([-s_(p_), zero, c(p_)], -1),
        ],
        -2,
    )
    Rz = np.stack(
        [
            np.stack([c(yw), -s_(yw), zero], -1),
            np.stack([s_(yw), c(yw), zero], -1),
            np.stack([zero, zero, one], -1),
        ],
        -2,
    )
    np.testing.assert_allclose(R_q, Rz @ Ry @ Rx, atol=1e-6)
    np.testing.assert_allclose(np.degrees(att["rpy"]), np.asarray(tr["rpy"]), atol=1e-4)
    imu = ds.streams["imu"]
    tg = np.asarray(tr["t_gyro"])
    keep = tg >= tr["t_acc"][0]  # gyro samples before the first accel are outside its span
    np.testing.assert_array_equal(imu.t_ns, tg[keep] * 1_000_000)
    np.testing.assert_allclose(imu["gyro"], np.radians(np.asarray(tr["gyro"]))[keep], rtol=1e-6)
    acc = np.asarray(tr["acc"], np.float32).astype(np.float64)
    ta = np.asarray(tr["t_acc"], np.float64)
    want = np.stack([np.interp(tg[keep], ta, acc[:, k]) for k in range(3)], axis=1)
    np.testing.assert_allclose(imu["accel"], want, atol=1e-9)
    assert ds.streams["mag"]["field"][0] == pytest.approx([200e-7, -10e-7, 420e-7])
    b = ds.streams["baro"]
    assert b["pressure"][0] == pytest.approx(96500.0, rel=1e-6)
    assert b["temperature"][0] == pytest.approx(298.15)
    g = ds.streams["gps"]
    fixes = [(t, v) for t, v in tr["gps"] if v["Status"] == "Fix3D"]
    assert len(g) == len(fixes) == 9  # the NoFix sample is left out of 'gps'
    t0, v0 = fixes[0]
    assert g.t_ns[0] == t0 * 1_000_000
    assert g["lat"][0] == pytest.approx(np.radians(v0["Latitude"] * 1e-7), abs=1e-15)
    assert g["lon"][0] == pytest.approx(np.radians(v0["Longitude"] * 1e-7), abs=1e-15)
    assert g["h"][0] == pytest.approx(432.1 + 48.4, abs=1e-4)
    assert g["geoid_sep"][0] == pytest.approx(48.4, abs=1e-5)
    assert g["fix"].tolist() == [0] * 9 and g["status"][0] == 3
    np.testing.assert_allclose(
        np.sqrt(np.diag(g["pos_cov"][0])),
        [1.1 * opl.GPS_UERE_M] * 2 + [1.5 * opl.GPS_UERE_M],
        rtol=1e-6,
    )
    assert ds.streams["fc_position"]["p_ned"][2] == pytest.approx([0.4, -0.2, -2.0], rel=1e-6)
    assert ds.streams["fc_velocity"]["v_ned"][0] == pytest.approx([1.0, -0.5, 0.0])
    if era == "14":
        assert ds.streams["gps_vel"]["v_ned"][0] == pytest.approx([1.0, -0.5, 0.1], rel=1e-6)
    lat0, lon0, h0 = ds.reference_lla
    assert (np.degrees(lat0), np.degrees(lon0), h0) == pytest.approx(
        (47.2345678, 8.5123456, 480.5), abs=1e-9
    )
    # the raw sensor objects behind imu are kept on their own times
    assert len(ds.streams[f"uavo_{'AccelSensor' if era == '14' else 'Accels'}"]) == 200
    # through MCAP: canonical topics, SI units and NED/FRD come back
    out = write_mcap(ds, tmp_path / f"flight{era}.mcap")
    back = read_mcap(out)
    for name in ("imu", "mag", "baro", "gps", "fc_attitude", "fc_position", "fc_velocity"):
        assert len(back.streams[name]) == len(ds.streams[name]), name
        np.testing.assert_array_equal(back.streams[name].t_ns, ds.streams[name].t_ns)
    np.testing.assert_allclose(back.streams["imu"]["gyro"], imu["gyro"], atol=1e-12)
    np.testing.assert_allclose(back.streams["imu"]["accel"], imu["accel"], atol=1e-12)
    np.testing.assert_allclose(back.streams["mag"]["field"], ds.streams["mag"]["field"], atol=1e-18)
    np.testing.assert_allclose(back.streams["baro"]["pressure"], b["pressure"])
    np.testing.assert_allclose(back.streams["gps"]["lat"], g["lat"], atol=1e-12)
    np.testing.assert_allclose(back.streams["gps"]["h"], g["h"], atol=1e-6)
    qb = back.streams["fc_attitude"]["q_ned_from_body"]
    np.testing.assert_allclose(np.abs(np.sum(qb * att["q_ned_from_body"], axis=1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(
        back.streams["fc_position"]["p_ned"], ds.streams["fc_position"]["p_ned"], atol=1e-9
    )
    assert back.reference_lla == pytest.approx(ds.reference_lla)
    assert json.loads(back.metadata["jvslam.import.opl"])["framing"] == s["framing"]


# ------------------------------------------------------------------------------ bad input


def test_damage_counted_and_strict(shared_data, d14, tmp_path):
    lay = _lay(shared_data, "release-14.06", "GyroState")
    oid = d14.by_name["GyroState"].id
    stream = []
    for i in range(30):
        stream.append(packet(oid, lay.pack({"x": float(i), "y": 0.0, "z": 0.0}), inst=0))
    bad = bytearray(stream[5])
    bad[12] ^= 0x40  # a payload bit flips: CRC fails
    stream[5] = bytes(bad)
    stream[10] = b"\x3c\x20\x00GARBAGE<<<" + stream[10]  # junk (with false syncs) before a packet
    att = d14.by_name["AttitudeState"].id
    stream[12] += packet(att, kind=1, inst=0)  # GCS asks for AttitudeState
    stream[13] += packet(oid, kind=3, inst=0) + packet(att, kind=4, inst=0)  # ack, nack
    stream[14] += packet(oid | 1, struct.pack("<HHHH", 0x0123, 100, 0, 0), inst=0)  # metadata
    blob = b"".join(stream)
    # records cut through packets; the last record is truncated inside packet 29
    cuts = list(range(0, len(blob), 37))
    recs = [(2 * k, blob[c : c + 37]) for k, c in enumerate(cuts)]
    data = opl_file(recs)[:-5]
    p = tmp_path / "damaged.opl"
    p.write_bytes(data)
    with pytest.warns(UserWarning, match="repair"):
        ds = opl.import_opl(p, d14)
    x = ds.streams["uavo_GyroState"]["x"]
    assert x.tolist() == [float(i) for i in range(29) if i != 5]
    s = opl.opl_summary(ds)
    sk = s["skipped"]
    assert sk["crc_errors"] == 1 and sk["resyncs"] == 1 and sk["garbage_bytes"] == 13
    assert sk["trailing_bytes"] > 0 and sk["corrupt_or_truncated_records"] == 1
    pkt = s["packets"]
    assert (pkt["req"], pkt["ack"], pkt["nack"], pkt["metadata"]) == (1, 1, 1, 1)
    assert s["objects"]["AttitudeState"]["packets"] == {"nack": 1, "req": 1}
    meta = ds.streams["uavo_GyroStateMeta"]
    assert (meta["flags"][0], meta["flight_period_ms"][0]) == (0x0123, 100)
    assert any("CRC" in w for w in ds.warnings) and any("truncated" in w for w in ds.warnings)
    assert any("not valid UAVTalk" in w for w in ds.warnings)
    with pytest.raises(DatasetError, match="damaged.opl: .*strict"):
        opl.import_opl(p, d14, strict=True)


def test_corrupt_record_header_resync(shared_data, d14, tmp_path):
    lay = _lay(shared_data, "release-14.06", "GyroState")
    oid = d14.by_name["GyroState"].id
    recs = [(10 * i, packet(oid, lay.pack({"x": float(i)}), inst=0)) for i in range(20)]
    data = bytearray(opl_file(recs))
    rec_len = 12 + len(recs[0][1])
    data[7 * rec_len + 4 : 7 * rec_len + 12] = struct.pack("<q", 1 << 40)  # record 7's size
    p = tmp_path / "hdr.opl"
    p.write_bytes(bytes(data))
    with pytest.warns(UserWarning):
        ds = opl.import_opl(p, d14)
    assert ds.streams["uavo_GyroState"]["x"].tolist() == [float(i) for i in range(20) if i != 7]
    assert any("resynchronised at byte" in w for w in ds.warnings)


def test_wrong_definitions_and_partial_match(shared_data, d14, d12, tmp_path):
    recs, _ = _flight_records(shared_data, d14, "14", n=20)
    p = tmp_path / "f14.opl"
    p.write_bytes(opl_file(recs))
    with pytest.raises(DatasetError) as e:
        opl.import_opl(p, d12)
    msg = str(e.value)
    assert "f14.opl" in msg and "another firmware version" in msg
    assert re.search(r"release-14.06 matches (\d+) of the \1 packets", msg)  # sibling folder
    n_pk = sum(len(re.findall(b"\x3c[\x20-\x24]", b)) for _, b in recs)
    assert re.search(r"none of the \d+ object ID\(s\) in \d+ UAVTalk packet", msg)
    assert int(re.search(r"in (\d+) UAVTalk", msg).group(1)) <= n_pk
    # GPSTime has the same definition in both versions: a partial match still decodes
    gt = _lay(shared_data, "release-14.06", "GPSTime")
    recs.append(
        (
            500,
            packet(
                d14.by_name["GPSTime"].id,
                gt.pack(
                    {"Year": 2014, "Month": 6, "Day": 20, "Hour": 12, "Minute": 30, "Second": 5}
                ),
                inst=0,
            ),
        )
    )
    p.write_bytes(opl_file(recs))
    with pytest.warns(UserWarning):
        ds = opl.import_opl(p, d12)
    assert ds.streams["uavo_GPSTime"]["Year"].tolist() == [2014]
    assert any("not in" in w for w in ds.warnings)
    assert ds.metadata["jvslam.opl.utc_start"] == "2014-06-20T12:30:04.500000+00:00"
    with pytest.raises(DatasetError, match="strict"):
        opl.import_opl(p, d12, strict=True)


def test_random_damage_never_crashes(shared_data, d14, d12, tmp_path):
    """Bit flips, deletions, insertions and cuts: a Dataset with ordered, unique times, or a
    DatasetError; never another exception."""
    import warnings

    recs, _ = _flight_records(shared_data, d14, "14", n=40)
    base = opl_file(recs)
    rng = np.random.default_rng(7)
    p = tmp_path / "fuzz.opl"
    outcomes = {"dataset": 0, "error": 0}
    for _ in range(30):
        b = bytearray(base)
        for _ in range(int(rng.integers(1, 12))):
            i = int(rng.integers(0, len(b)))
            op = int(rng.integers(0, 4))
            if op == 0:
                b[i] ^= 1 << int(rng.integers(0, 8))
            elif op == 1:
                del b[i : i + int(rng.integers(1, 30))]
            elif op == 2:
                b[i:i] = rng.integers(0, 256, int(rng.integers(1, 30)), dtype=np.uint8).tobytes()
            else:
                b[i] = 0x3C
        if rng.random() < 0.2:
            b = b[: int(rng.integers(0, len(b)))]
        p.write_bytes(bytes(b))
        for defs in (d14, d12):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    ds = opl.import_opl(p, defs)
            except DatasetError:
                outcomes["error"] += 1
                continue
            outcomes["dataset"] += 1
            for name, st in ds.streams.items():
                assert np.all(np.diff(st.t_ns) > 0) and np.all(st.t_ns >= 0), name
    assert outcomes["dataset"] > 15 and outcomes["error"] > 15  # d12 never matches


def test_not_an_opl(d14, tmp_path):
    p = tmp_path / "x.opl"
    with pytest.raises(DatasetError, match="no such file"):
        opl.import_opl(p, d14)
    p.write_bytes(b"")
    with pytest.raises(DatasetError, match="empty"):
        opl.import_opl(p, d14)
    p.write_bytes(b"\xff" * 100)
    with pytest.raises(DatasetError, match="not an OpenPilot .opl log"):
        opl.import_opl(p, d14)
    p.write_bytes(opl_file([(0, b"hello world, no packets here")]))
    with pytest.raises(DatasetError, match="no UAVTalk packets"):
        opl.import_opl(p, d14)


def test_fc_timestamps_and_timing(shared_data, d14, tmp_path):
    """Timestamped packets: the FC's 16-bit ms clock (wrapping at 65.536 s) replaces the
    jittery receive time; per-object rates, gaps and same-ms bursts are reported."""
    lay = _lay(shared_data, "release-14.06", "GyroState")
    oid = d14.by_name["GyroState"].id
    rng = np.random.default_rng(3)
    fc0 = 60000  # wraps after ~5.5 s
    fc = fc0 + 20 * np.arange(500)  # 50 Hz on the FC
    fc[300:] += 1000  # a 1 s telemetry gap
    delay = 15 + rng.integers(0, 40, fc.shape[0])  # 15-55 ms link delay
    rx = fc - fc0 + 100 + delay
    rx = np.maximum.accumulate(rx)
    recs = [
        (int(r), packet(oid, lay.pack({"x": float(i)}), inst=0, ts=int(f)))
        for i, (r, f) in enumerate(zip(rx, fc, strict=True))
    ]
    p = tmp_path / "ts.opl"
    p.write_bytes(opl_file(recs))
    ds = opl.import_opl(p, d14, strict=True)
    s = ds.streams["uavo_GyroState"]
    assert s["x"].tolist() == [float(i) for i in range(500)]
    np.testing.assert_array_equal(np.diff(s.t_ns), np.diff(fc) * 1_000_000)  # FC spacing
    np.testing.assert_allclose(s["t_fc_s"], fc * 1e-3)  # unwrapped across 65.536 s
    smin = opl.opl_summary(ds)
    assert smin["packets"]["timestamped"] == 500
    assert smin["fc_clock"]["receive_delay_ms"]["max"] <= 40
    o = smin["objects"]["GyroState"]
    assert o["time_source"] == "fc" and o["gaps"] == 1 and o["max_gap_s"] == pytest.approx(1.02)
    rec = opl.import_opl(p, d14, time_source="receive").streams["uavo_GyroState"]
    np.testing.assert_array_equal(rec.t_ns // 1_000_000, rx)
    # same-millisecond bursts on the receive clock stay unique and ordered
    burst = [(7, b"".join(packet(oid, lay.pack({"x": float(i)}), inst=0) for i in range(4)))]
    p.write_bytes(opl_file(burst))
    b = opl.import_opl(p, d14).streams["uavo_GyroState"]
    assert np.diff(b.t_ns).tolist() == [1000, 1000, 1000]
    assert opl.opl_summary(opl.import_opl(p, d14))["same_ms_samples"] == 3


def test_object_timestamp_field(tmp_path):
    """An object with its own timestamp field (a custom definition) is timed by it."""
    (tmp_path / "defs").mkdir()
    xml = """<xml><object name="TestSensor" singleinstance="true" settings="false">
        <description>test</description>
        <field name="Value" units="" type="float" elements="1"/>
        <field name="Timestamp" units="us" type="uint32" elements="1"/>
        <access gcs="readwrite" flight="readwrite"/>
        <telemetrygcs acked="false" updatemode="manual" period="0"/>
        <telemetryflight acked="false" updatemode="periodic" period="10"/>
        <logging updatemode="manual" period="0"/></object></xml>"""
    (tmp_path / "defs" / "testsensor.xml").write_text(xml)
    defs = read_uavobject_definitions(tmp_path / "defs")
    lay = Layout(tmp_path / "defs" / "testsensor.xml")
    oid = defs.by_name["TestSensor"].id
    t_us = 2_000_000 + 10_000 * np.arange(100)  # 100 Hz on the FC, µs
    rx = 50 + (t_us - t_us[0]) // 1000 + (np.arange(100) % 7) * 4  # 0-24 ms receive jitter
    rx = np.maximum.accumulate(rx)  # the GCS clock is monotonic
    recs = [
        (int(r), packet(oid, lay.pack({"Value": float(i), "Timestamp": int(t)}), inst=0))
        for i, (r, t) in enumerate(zip(rx, t_us, strict=True))
    ]
    p = tmp_path / "tsf.opl"
    p.write_bytes(opl_file(recs))
    s = opl.import_opl(p, defs).streams["uavo_TestSensor"]
    np.testing.assert_array_equal(np.diff(s.t_ns), 10_000_000)  # the FC's spacing, no jitter
    assert s.t_ns[0] == 50 * 1_000_000  # mapped with the smallest receive delay
    np.testing.assert_allclose(s["t_fc_s"], t_us * 1e-6)


def test_flight_time_clock_drift(shared_data, d14, tmp_path):
    """SystemStats.FlightTime (FC uptime, ms) against the receive clock: drift and delay."""
    lay = _lay(shared_data, "release-14.06", "SystemStats")
    oid = d14.by_name["SystemStats"].id
    rng = np.random.default_rng(4)
    k = np.arange(600)
    ft = 5000 + 1000 * k  # 1 Hz, 10 min
    delay = rng.uniform(0, 30, k.shape[0])
    rx = np.round(1000 * k * (1 + 100e-6) + 200 + delay).astype(int)  # GCS clock 100 ppm fast
    recs = [
        (int(r), packet(oid, lay.pack({"FlightTime": int(f)}), inst=0))
        for r, f in zip(rx, ft, strict=True)
    ]
    p = tmp_path / "ss.opl"
    p.write_bytes(opl_file(recs))
    fc = opl.opl_summary(opl.import_opl(p, d14))["flight_time_clock"]
    assert fc["samples"] == 600
    assert fc["drift_ppm"] == pytest.approx(100.0, abs=10.0)
    assert 10 < fc["receive_delay_ms"]["median"] < 20 and fc["receive_delay_ms"]["max"] <= 32


def test_cli_import_opl(shared_data, d14, tmp_path, capsys):
    import argparse

    from jvslam.cli import _common
    from jvslam.cli._import_cmd import register

    recs, _ = _flight_records(shared_data, d14, "14", n=50)
    p = tmp_path / "cli.opl"
    p.write_bytes(opl_file(recs))
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    out = tmp_path / "cli.mcap"
    defs = shared_data / DEFS / "release-14.06"
    args = parser.parse_args(
        ["import", "opl", str(p), "--uavobjects", str(defs), "--out", str(out), "--json", "-q"]
    )
    assert args.func(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["streams"]["imu"]["samples"] == 49 and summary["out_bytes"] > 0
    assert summary["opl"]["objects"]["AttitudeState"]["samples"] == 50
    args = parser.parse_args(["import", "opl", str(p), "--uavobjects", str(defs)])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "stream imu" in text and "AttitudeState" in text and "0xD7E0D964" in text
    args = parser.parse_args(
        ["import", "opl", str(p), "--uavobjects", str(shared_data / DEFS / "opencvslam-2012")]
    )
    with pytest.raises(_common.CliError, match="another firmware version"):
        args.func(args)
