"""Speed of the .opl / UAVTalk importer on a long synthetic 14.x flight log.

Reference in the same run: a direct Python port of the firmware's per-byte receive state
machine (``UAVTalkProcessInputStreamQuiet``: sync, type, size, object ID, instance ID,
timestamp, data, CRC), which is what a straightforward decoder does. Both must accept the same
packets (checked). The log: 20 telemetry objects at their usual rates (gyro/accel 100 Hz,
attitude 50 Hz, mag/baro/position/velocity 20 Hz, GPS 5 Hz, status objects 1-2 Hz), one record
per GCS read of 1-3 packets, 0.1 % of packets with a flipped payload bit and some garbage.

    nice -n 10 python experiments/bench_opl.py --minutes 10 --repeat 3
"""

from __future__ import annotations

import argparse
import struct
import tempfile
import time
from pathlib import Path

import numpy as np

from jvslam.io.importers import _opl as opl
from jvslam.io.importers._uavobjects import read_uavobject_definitions

DEFS = Path(__file__).resolve().parents[2] / "shared/data/openpilot-uavobjects/release-14.06"
RATES = {
    "GyroSensor": 100,
    "AccelSensor": 100,
    "GyroState": 100,
    "AccelState": 100,
    "AttitudeState": 50,
    "MagSensor": 20,
    "MagState": 20,
    "BaroSensor": 20,
    "PositionState": 20,
    "VelocityState": 20,
    "GPSPositionSensor": 5,
    "GPSVelocitySensor": 5,
    "ActuatorCommand": 20,
    "ManualControlCommand": 10,
    "FlightStatus": 2,
    "SystemStats": 1,
    "FlightBatteryState": 2,
    "GPSTime": 1,
    "SystemAlarms": 1,
    "TaskInfo": 1,
}


def make_log(defs, minutes: float, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    events = []
    for name, hz in RATES.items():
        d = defs.by_name[name]
        t = np.arange(0, minutes * 60_000, 1000 / hz) + rng.uniform(0, 5)
        payload = rng.integers(0, 256, d.num_bytes, dtype=np.uint8).tobytes()
        for tt in t:
            body = struct.pack("<BBHIH", 0x3C, 0x20, 10 + d.num_bytes, d.id, 0) + payload
            events.append((tt, body + bytes([opl.crc8(body)])))
    events.sort(key=lambda e: e[0])
    out = bytearray()
    i = 0
    while i < len(events):
        k = int(rng.integers(1, 4))
        chunk = b"".join(p for _, p in events[i : i + k])
        if rng.random() < 0.001:  # flipped bit inside a payload
            b = bytearray(chunk)
            b[12] ^= 0x10
            chunk = bytes(b)
        if rng.random() < 0.0005:
            chunk = b"\x00\x3c\x20garbage" + chunk
        rx = int(events[i + k - 1 if i + k - 1 < len(events) else -1][0]) + int(rng.integers(5, 30))
        out += struct.pack("<iq", rx, len(chunk)) + chunk
        i += k
    return bytes(out)


def reference_state_machine(stream: bytes, sizes: dict[int, int]) -> int:
    """Per-byte port of the firmware receiver (14.x framing); returns #packets accepted."""
    tbl = opl._CRC_LIST
    state, cs, ln, cnt, oid, size, got, n_ok = 0, 0, 0, 0, 0, 0, 0, 0
    for b in stream:
        got += 1
        if state == 0:
            if b == 0x3C:
                cs, got, state = tbl[b], 1, 1
        elif state == 1:
            if (b & 0x78) != 0x20:
                state = 0
                continue
            cs, state, ln, cnt = tbl[cs ^ b], 2, 0, 0
        elif state == 2:
            cs = tbl[cs ^ b]
            ln |= b << (8 * cnt)
            cnt += 1
            if cnt == 2:
                state, cnt, oid = (3, 0, 0) if 10 <= ln <= 300 else (0, 0, 0)
        elif state == 3:
            cs = tbl[cs ^ b]
            oid |= b << (8 * cnt)
            cnt += 1
            if cnt == 4:
                state, cnt = 4, 0
        elif state == 4:
            cs = tbl[cs ^ b]
            cnt += 1
            if cnt == 2:
                size = sizes.get(oid, ln - 10)
                if 10 + size != ln:
                    state = 0
                    continue
                state, cnt = (5 if size else 6), 0
        elif state == 5:
            cs = tbl[cs ^ b]
            cnt += 1
            if cnt == size:
                state = 6
        elif state == 6:
            if b == cs and got == ln + 1:
                n_ok += 1
            state = 0
    return n_ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    defs = read_uavobject_definitions(DEFS)
    data = make_log(defs, args.minutes)
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "bench.opl"
        p.write_bytes(data)
        rec = opl.read_opl_records(data, str(p))
        sizes = {d.id: d.num_bytes for d in defs.values()}
        rows = []

        def timed(label, fn):
            ts = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                r = fn()
                ts.append(time.perf_counter() - t0)
            rows.append((label, float(np.median(ts)), r))
            return r

        n_ref = timed(
            "reference: per-byte firmware state machine",
            lambda: reference_state_machine(rec.stream, sizes),
        )
        pk = timed(
            "jvslam parse_uavtalk (records already split)",
            lambda: opl.parse_uavtalk(rec.stream, defs),
        )
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            timed(
                "jvslam import_opl (records + packets + decode + map)",
                lambda: opl.import_opl(p, defs),
            )
    assert len(pk) == n_ref, (len(pk), n_ref)
    mb = len(data) / 1e6
    print(
        f"log: {args.minutes:g} min, {mb:.1f} MB, {len(rec.t_ms)} records, {len(pk)} packets "
        f"(reference accepted {n_ref}); median of {args.repeat}"
    )
    print(f"| {'step':<55} | {'s':>7} | {'MB/s':>7} | {'k pkt/s':>8} | vs reference |")
    print(f"|{'-' * 57}|{'-' * 9}|{'-' * 9}|{'-' * 10}|{'-' * 14}|")
    ref = rows[0][1]
    for label, t, _ in rows:
        print(
            f"| {label:<55} | {t:7.2f} | {mb / t:7.1f} | {len(pk) / t / 1e3:8.1f} | "
            f"{t / ref:11.3f}x |"
        )


if __name__ == "__main__":
    main()
