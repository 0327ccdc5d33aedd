"""OpenPilot / LibrePilot ground-station logs (``.opl``, UAVTalk telemetry) -> Dataset.

**File framing** (GCS ``LogFile::writeData``): records of ``int32`` milliseconds since the log
was opened, ``int64`` byte count, that many bytes of the UAVTalk stream as the GCS received (or
sent) them. A packet may span records. The stamps are the *ground station's receive times*:
they include the radio / USB latency and its jitter, and several packets that arrive in one
burst share a millisecond. A packet's time is that of the record holding its last (CRC) byte,
i.e. when the GCS could decode it.

**UAVTalk packet** (``flight/uavtalk/uavtalk.c``): ``0x3C`` sync, type (``0x20`` | 0 OBJ,
1 OBJ_REQ, 2 OBJ_ACK, 3 ACK, 4 NACK; ``0x80`` = timestamped), ``uint16`` length (every byte
before the CRC), ``uint32`` object ID, ``uint16`` instance ID (14.x firmware: always; 2012
firmware: only for multi-instance objects; detected per packet from the length), ``uint16``
FC time in ms (timestamped packets only), payload (fields in packing order, little-endian),
CRC-8 (polynomial 0x07, init 0) over everything before it. ``object ID | 1`` is the object's
metadata (7-byte 2012 or 8-byte 14.x ``UAVObjMetadata``: flags, three update periods).

**Robustness** (bad-input policy of ``jvslam.io``): CRC failures (packet skipped), garbage
between packets (resynchronisation on the next valid header + CRC), a corrupt record header
(resynchronised on the next plausible record), a truncated last record (its complete packets
kept), packets of unknown object IDs, requests / acks / nacks and metadata packets are all
counted in ``Dataset.metadata["jvslam.import.opl"]`` and repairs listed in
``Dataset.warnings``; ``strict=True`` raises :class:`DatasetError` instead of repairing.

Mapping to jvslam streams (SI, NED / FRD; see docs/importers.md for the table):
``AttitudeState``/``AttitudeActual`` -> ``fc_attitude``; ``GyroSensor``/``GyroState``/``Gyros`` +
``AccelSensor``/``AccelState``/``Accels`` -> ``imu``; ``MagSensor``/``MagState``/
``Magnetometer`` -> ``mag``; ``BaroSensor``/``BaroAltitude`` -> ``baro``;
``GPSPositionSensor``/``GPSPosition`` -> ``gps``; ``GPSVelocitySensor``/``GPSVelocity`` ->
``gps_vel``; ``PositionState``/``PositionActual`` -> ``fc_position``;
``VelocityState``/``VelocityActual`` -> ``fc_velocity``; ``HomeLocation`` ->
``Dataset.reference_lla``. Every other decoded object is kept as a generic stream
``uavo_<Name>`` (``uavo_<Name>_<instance>`` for multi-instance objects) in its declared units.
"""

from __future__ import annotations

import functools
import json
import re
import struct
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._dataset import Dataset, DatasetError, Stream
from ._summary import use_default_topics
from ._uavobjects import UAVObjectDef, UAVObjectSet, read_uavobject_definitions

__all__ = [
    "crc8",
    "read_opl_records",
    "parse_uavtalk",
    "UAVTalkPackets",
    "import_opl",
    "opl_summary",
    "format_opl_summary",
]

SYNC = 0x3C
TYPE_VER = 0x20
TYPE_MASK = 0x78
TIMESTAMPED = 0x80
OBJ, OBJ_REQ, OBJ_ACK, ACK, NACK = 0, 1, 2, 3, 4
TYPE_NAMES = {OBJ: "obj", OBJ_REQ: "req", OBJ_ACK: "obj_ack", ACK: "ack", NACK: "nack"}
#: the GCS's own replay rejects records claiming more than this (LogFile::timerFired)
MAX_RECORD_BYTES = 1024 * 1024
#: and a jump of more than an hour between records
MAX_RECORD_GAP_MS = 60 * 60 * 1000
_META_SIZES = (7, 8)  # 2012: uint8 flags + 3 x uint16 periods; 14.x: uint16 flags + 3 x uint16


def _crc_table() -> np.ndarray:
    t = np.zeros(256, np.uint8)
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x07) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t[i] = c
    return t


CRC8_TABLE = _crc_table()
_CRC_LIST = CRC8_TABLE.tolist()


def crc8(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """UAVTalk's CRC-8 (``PIOS_CRC_updateCRC``: polynomial 0x07, MSB first, no final xor)."""
    t = _CRC_LIST
    for b in bytes(data):
        crc = t[crc ^ b]
    return crc


# ------------------------------------------------------------------------------ .opl records


@dataclass
class OplRecords:
    """The record layer of an .opl file.

    Attributes:
        t_ms: (R,) int64 record stamps (ms since the GCS opened the log).
        starts: (R,) int64 offset of each record's first byte in ``stream``.
        stream: the concatenated UAVTalk bytes.
        file_offsets: (R,) int64 byte offset of each record header in the file.
        issues: what was repaired, as ``(kind, message)``.
        stats: counts for the summary.
    """

    t_ms: np.ndarray
    starts: np.ndarray
    stream: bytes
    file_offsets: np.ndarray
    issues: list[tuple[str, str]] = field(default_factory=list)
    stats: dict[str, object] = field(default_factory=dict)

    def record_of(self, byte_index: np.ndarray) -> np.ndarray:
        """Index of the record holding each stream byte."""
        return np.searchsorted(self.starts, byte_index, side="right") - 1


def _plausible_headers(buf: bytes, lo: int, hi: int, prev_ms: int) -> np.ndarray:
    """Offsets p in [lo, hi) whose 12 bytes parse as a plausible record header."""
    n = len(buf)
    hi = min(hi, n - 12 + 1)
    if hi <= lo:
        return np.zeros(0, np.int64)
    a = np.frombuffer(buf, np.uint8)
    win = np.lib.stride_tricks.sliding_window_view(a[lo : hi + 11], 12)
    ts = win[:, :4].copy().view("<i4")[:, 0].astype(np.int64)
    size = win[:, 4:].copy().view("<i8")[:, 0]
    ok = (size >= 1) & (size <= MAX_RECORD_BYTES) & (ts >= max(prev_ms, 0))
    ok &= ts <= max(prev_ms, 0) + MAX_RECORD_GAP_MS
    return lo + np.flatnonzero(ok)


def _resync(buf: bytes, pos: int, prev_ms: int) -> int | None:
    """The next offset after ``pos`` where a plausible record header starts a plausible chain
    (its successor header is plausible too, or it ends exactly at / past the end of file)."""
    n = len(buf)
    lo = pos + 1
    step = 1 << 20
    while lo < n - 12:
        cands = _plausible_headers(buf, lo, lo + step, prev_ms)
        for p in cands.tolist():
            ts, size = struct.unpack_from("<iq", buf, p)
            end = p + 12 + size
            if end >= n:
                return p
            if end + 12 <= n:
                ts2, size2 = struct.unpack_from("<iq", buf, end)
                if 1 <= size2 <= MAX_RECORD_BYTES and ts <= ts2 <= ts + MAX_RECORD_GAP_MS:
                    return p
        lo += step
    return None


def read_opl_records(buf: bytes, path: str = "<opl>") -> OplRecords:
    """Split an .opl file into records (robust to a truncated end and corrupt headers)."""
    n = len(buf)
    t_ms: list[int] = []
    offs: list[int] = []
    ends: list[int] = []
    issues: list[tuple[str, str]] = []
    skipped = 0
    back = 0
    pos = 0
    prev = 0
    unpack = struct.Struct("<iq").unpack_from
    t_add, o_add, e_add = t_ms.append, offs.append, ends.append
    while pos < n:
        while pos + 12 <= n:  # fast path: well-formed records
            ts, size = unpack(buf, pos)
            e = pos + 12 + size
            if size < 1 or size > MAX_RECORD_BYTES or ts < 0 or ts > prev + MAX_RECORD_GAP_MS:
                break
            if e > n:
                break
            t_add(ts)
            o_add(pos)
            e_add(e)
            if ts < prev:
                back += 1
            else:
                prev = ts
            pos = e
        if pos >= n:
            break
        if n - pos < 12:
            issues.append(
                (
                    "truncated",
                    f"{path}: the last {n - pos} byte(s) are a partial "
                    f"record header (file cut off at byte {n}); ignored",
                )
            )
            skipped += n - pos
            break
        ts, size = unpack(buf, pos)
        if 1 <= size <= MAX_RECORD_BYTES and 0 <= ts <= prev + MAX_RECORD_GAP_MS:
            # the record runs past the end of the file
            issues.append(
                (
                    "truncated",
                    f"{path}: last record (record {len(t_ms)}, byte {pos}) "
                    f"is truncated: {n - pos - 12} of {size} byte(s) present; kept its "
                    "complete packets",
                )
            )
            t_add(ts)
            o_add(pos)
            e_add(n)
            break
        nxt = _resync(buf, pos, prev)
        if not t_ms and (nxt is None or nxt > 65536):
            raise DatasetError(
                f"{path}: not an OpenPilot .opl log (first record header at byte {pos}: "
                f"time {ts} ms, {size} bytes)"
            )
        if nxt is None:
            issues.append(
                (
                    "framing",
                    f"{path}: record framing lost at byte {pos} (record "
                    f"{len(t_ms)}: time {ts} ms, size {size}); kept the {len(t_ms)} "
                    "record(s) before it",
                )
            )
            skipped += n - pos
            break
        issues.append(
            (
                "framing",
                f"{path}: corrupt record header at byte {pos} (record "
                f"{len(t_ms)}: time {ts} ms, size {size}); resynchronised at byte "
                f"{nxt} ({nxt - pos} byte(s) skipped)",
            )
        )
        skipped += nxt - pos
        pos = nxt
    if not t_ms:
        raise DatasetError(
            f"{path}: not an OpenPilot .opl log (no complete record header in {n} byte(s))"
        )
    o = np.asarray(offs, np.int64)
    e = np.asarray(ends, np.int64)
    lens = e - o - 12
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    mv = memoryview(buf)
    stream = b"".join([mv[a_ + 12 : b_] for a_, b_ in zip(offs, ends, strict=True)])
    stats: dict[str, object] = {
        "file_bytes": n,
        "skipped_file_bytes": skipped,
        "records": len(t_ms),
        "stream_bytes": len(stream),
    }
    if back:
        stats["records_back_in_time"] = back
    return OplRecords(np.asarray(t_ms, np.int64), starts, stream, o, issues, stats)


# -------------------------------------------------------------------------- UAVTalk packets


@dataclass
class UAVTalkPackets:
    """Accepted (CRC-valid) UAVTalk packets of a stream, in stream order.

    Attributes:
        start: (P,) int64 byte offset of the sync byte in the stream.
        length: (P,) int64 the length field (bytes before the CRC).
        type: (P,) uint8 the type byte (``& 0x07`` = OBJ..NACK, ``& 0x80`` = timestamped).
        obj_id: (P,) uint32 object ID as sent (lowest bit 1 = metadata object).
        inst_len: (P,) int64 2 when an instance ID is present, else 0 (-1: unknown object).
        data_start, data_len: (P,) int64 payload offset in the stream and its length.
        instance: (P,) int64 instance ID (0 when absent).
        fc_ms16: (P,) int64 the 16-bit FC timestamp of timestamped packets, -1 otherwise.
        crc_errors: packets of known objects whose CRC failed (skipped).
        crc_error_first: stream offset of the first one (or -1).
        garbage_bytes, garbage_runs: stream bytes outside accepted packets, and in how many
            separate runs (each run is a resynchronisation), not counting the partial packet
            a log may start with (``leading_bytes``) or end with (``trailing_bytes``).
        first_garbage: stream offset of the first garbage run (or -1).
    """

    start: np.ndarray
    length: np.ndarray
    type: np.ndarray
    obj_id: np.ndarray
    inst_len: np.ndarray
    data_start: np.ndarray
    data_len: np.ndarray
    instance: np.ndarray
    fc_ms16: np.ndarray
    crc_errors: int = 0
    crc_error_first: int = -1
    garbage_bytes: int = 0
    garbage_runs: int = 0
    first_garbage: int = -1
    leading_bytes: int = 0
    trailing_bytes: int = 0
    trailing_partial_packet: bool = False

    def __len__(self) -> int:
        return int(self.start.shape[0])


def _known_sizes(defs: UAVObjectSet) -> dict[int, int]:
    """obj_id -> payload size; metadata IDs -> -1 (7 or 8 bytes)."""
    out: dict[int, int] = {}
    for d in defs.values():
        out[d.id] = d.num_bytes
        out[d.id | 1] = -1
    return out


def _header_ok(
    stream: bytes, pos: int, n: int, sizes: dict[int, int], max_len: int
) -> tuple[int, int, int] | None:
    """(type, length, obj_id) if the header at ``pos`` is plausible, else None."""
    if pos + 8 > n:
        return None
    _s, t, ln, oid = struct.unpack_from("<BBHI", stream, pos)
    if (t & TYPE_MASK) != TYPE_VER or (t & 0x07) > NACK or ln < 8 or ln > max_len:
        return None
    kind = t & 0x07
    if kind in (OBJ_REQ, ACK, NACK):
        return (t, ln, oid) if ln in (8, 10) else None
    ts = 2 if t & TIMESTAMPED else 0
    size = sizes.get(oid)
    if size is None:
        return (t, ln, oid) if ln >= 8 + ts else None
    rest = ln - 8 - ts
    if size >= 0:
        return (t, ln, oid) if rest - size in (0, 2) else None
    return (t, ln, oid) if rest in (7, 8, 9, 10) else None


def _scan(
    stream: bytes,
    lo: int,
    hi: int,
    sizes: dict[int, int],
    max_len: int,
    out: list[tuple[int, int, int, int]],
    fails: list[tuple[int, int]],
) -> int | None:
    """Scan [lo, hi) byte by byte for CRC-valid packets, appending (start, length, type,
    obj_id) to ``out``; a CRC failure goes to ``fails`` and scanning resumes one byte later.
    Returns the offset of a header that runs past the end of the stream, if any."""
    n = len(stream)
    pos = lo
    find = stream.find
    crc_t = _CRC_LIST
    partial = None
    while True:
        pos = find(b"<", pos, hi)
        if pos < 0:
            break
        h = _header_ok(stream, pos, n, sizes, max_len)
        if h is None:
            if pos + 8 > n and partial is None:
                partial = pos
            pos += 1
            continue
        t, ln, oid = h
        if pos + ln + 1 > hi:
            if pos + ln + 1 > n and partial is None:
                partial = pos
            pos += 1
            continue
        c = 0
        for b in stream[pos : pos + ln]:
            c = crc_t[c ^ b]
        if c != stream[pos + ln]:
            fails.append((pos, oid))
            pos += 1
            continue
        out.append((pos, ln, t, oid))
        pos += ln + 1
    return partial


def _crc_vectorized(a: np.ndarray, start: np.ndarray, length: np.ndarray) -> np.ndarray:
    """CRC-8 of a[start_i : start_i + length_i] for every i (numpy, one pass per byte column)."""
    m = start.shape[0]
    order = np.argsort(-length, kind="stable")
    s = start[order]
    ln = length[order]
    crc = np.zeros(m, np.uint8)
    if m == 0:
        return crc
    neg = -ln  # ascending
    for k in range(int(ln[0])):
        c = int(np.searchsorted(neg, -k, side="left"))  # how many have length > k
        crc[:c] = CRC8_TABLE[crc[:c] ^ a[s[:c] + k]]
    out = np.empty(m, np.uint8)
    out[order] = crc
    return out


def _header_candidates(
    a: np.ndarray, sizes: dict[int, int], max_len: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every sync position whose 8-byte header is plausible (vectorised ``_header_ok``):
    (position, length field, type, object ID)."""
    n = a.shape[0]
    pos = np.flatnonzero(a[: max(n - 7, 0)] == SYNC)
    t = a[pos + 1]
    ln = a[pos + 2].astype(np.int64) | (a[pos + 3].astype(np.int64) << 8)
    oid = (
        a[pos + 4].astype(np.int64)
        | (a[pos + 5].astype(np.int64) << 8)
        | (a[pos + 6].astype(np.int64) << 16)
        | (a[pos + 7].astype(np.int64) << 24)
    )
    kind = t & 0x07
    ok = ((t & TYPE_MASK) == TYPE_VER) & (kind <= NACK) & (ln >= 8) & (ln <= max_len)
    ctrl = (kind == OBJ_REQ) | (kind == ACK) | (kind == NACK)
    rest = ln - 8 - np.where((t & TIMESTAMPED) != 0, 2, 0)
    ids = np.fromiter(sizes.keys(), np.int64, len(sizes))
    sz = np.fromiter(sizes.values(), np.int64, len(sizes))
    order = np.argsort(ids)
    ids, sz = ids[order], sz[order]
    j = np.minimum(np.searchsorted(ids, oid), max(ids.shape[0] - 1, 0))
    found = ids[j] == oid if ids.shape[0] else np.zeros(oid.shape[0], bool)
    size = np.where(found, sz[j] if ids.shape[0] else 0, -2)
    d = rest - size
    ok_len = np.where(
        ctrl,
        (ln == 8) | (ln == 10),
        np.where(
            size >= 0,
            (d == 0) | (d == 2),
            np.where(size == -1, (rest >= 7) & (rest <= 10), rest >= 0),
        ),
    )
    ok &= ok_len
    return pos[ok], ln[ok], t[ok], oid[ok]


def parse_uavtalk(
    stream: bytes,
    defs: UAVObjectSet,
    progress: Callable[[int], None] | None = None,
) -> UAVTalkPackets:
    """Find every CRC-valid UAVTalk packet in ``stream``.

    The headers at every sync byte are checked at once (numpy), the chain of back-to-back
    packets is followed from them, all their CRCs are checked together, and every stretch
    around a failed CRC is rescanned byte by byte with the CRC checked per candidate, so a
    corrupted or false packet never hides the real packets after it.
    """
    n = len(stream)
    sizes = _known_sizes(defs)
    max_len = 12 + max(defs.largest, 512)  # unknown objects may be larger
    a = np.frombuffer(stream, np.uint8)
    hp, hl, ht, ho = _header_candidates(a, sizes, max_len)
    end = hp + hl + 1
    fits = (end <= n).tolist()
    nxt = np.searchsorted(hp, end).tolist()  # first candidate at or after this one's end
    m = hp.shape[0]
    chain: list[int] = []
    partial = None
    i = 0
    while i < m:
        if fits[i]:
            chain.append(i)
            i = nxt[i]
            if progress is not None and (len(chain) & 0xFFFF) == 0:
                progress(int(hp[min(i, m - 1)]))
        else:
            if partial is None:
                partial = int(hp[i])
            i += 1
    if partial is None:  # a sync byte in the last 7 bytes, after the last packet: cut header
        lo = max(n - 7, int(end[chain[-1]]) if chain else 0)
        tail = np.flatnonzero(a[lo:] == SYNC)
        if tail.size:
            partial = lo + int(tail[0])
    ci = np.asarray(chain, np.int64)
    c_start, c_len, c_type, c_oid = hp[ci], hl[ci], ht[ci], ho[ci]
    ok = _crc_vectorized(a, c_start, c_len) == a[c_start + c_len]
    start, length, typ, oid = c_start[ok], c_len[ok], c_type[ok], c_oid[ok]
    fails: list[tuple[int, int]] = list(
        zip(c_start[~ok].tolist(), c_oid[~ok].tolist(), strict=True)
    )
    if (~ok).any() or partial is not None:
        # rescan [failed start + 1, next accepted start) exactly
        regions: list[tuple[int, int]] = []
        for s_ in c_start[~ok].tolist():
            j = int(np.searchsorted(start, s_, side="right"))
            regions.append((s_ + 1, int(start[j]) if j < start.shape[0] else n))
        if partial is not None:
            regions.append((partial + 1, n))
        regions.sort()
        merged: list[list[int]] = []
        for lo, hi in regions:
            if merged and lo <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], hi)
            else:
                merged.append([lo, hi])
        extra: list[tuple[int, int, int, int]] = []
        for lo, hi in merged:
            p2 = _scan(stream, lo, hi, sizes, max_len, extra, fails)
            if p2 is not None and (partial is None or p2 > partial):
                partial = p2
        if extra:
            e = np.asarray(extra, np.int64).reshape(-1, 4)
            start = np.concatenate([start, e[:, 0]])
            order = np.argsort(start, kind="stable")
            start = start[order]
            length = np.concatenate([length, e[:, 1]])[order]
            typ = np.concatenate([typ, e[:, 2].astype(np.uint8)])[order]
            oid = np.concatenate([oid, e[:, 3]])[order]
    npk = int(start.shape[0])
    typ = typ.astype(np.uint8)
    oid = oid.astype(np.uint32)
    # instance / timestamp layout per packet
    ts_len = np.where((typ & TIMESTAMPED) != 0, 2, 0)
    kind = typ & 0x07
    u, inv = np.unique(oid, return_inverse=True)
    size = np.array([sizes.get(int(o), -2) for o in u.tolist()], np.int64)[inv.reshape(-1)]
    rest = length - 8
    inst_len = np.full(npk, -1, np.int64)
    ctrl = (kind == OBJ_REQ) | (kind == ACK) | (kind == NACK)
    inst_len[ctrl] = rest[ctrl]
    ts_len[ctrl] = 0
    dat = ~ctrl & (size >= 0)
    inst_len[dat] = rest[dat] - ts_len[dat] - size[dat]
    meta = ~ctrl & (size == -1)
    r = rest[meta] - ts_len[meta]
    inst_len[meta] = np.where(r >= 9, 2, 0)
    unk = ~ctrl & (size == -2)
    inst_len[unk] = -1
    il = np.maximum(inst_len, 0)
    data_start = start + 8 + il + ts_len
    data_len = np.where(ctrl, 0, length - 8 - il - ts_len)
    inst = np.zeros(npk, np.int64)
    has_inst = inst_len == 2
    if has_inst.any():
        p = start[has_inst] + 8
        inst[has_inst] = a[p].astype(np.int64) | (a[p + 1].astype(np.int64) << 8)
    fc = np.full(npk, -1, np.int64)
    has_ts = ts_len == 2
    if has_ts.any():
        p = start[has_ts] + 8 + il[has_ts]
        fc[has_ts] = a[p].astype(np.int64) | (a[p + 1].astype(np.int64) << 8)
    out = UAVTalkPackets(start, length, typ, oid, inst_len, data_start, data_len, inst, fc)
    known_fail = sorted({(s, o) for s, o in fails if (o & 0xFFFFFFFE) in sizes})
    out.crc_errors = len(known_fail)
    out.crc_error_first = known_fail[0][0] if known_fail else -1
    # accounting of bytes outside packets (the bytes of CRC-failed packets of known objects
    # are counted as CRC errors, not as garbage)
    fs = np.asarray([s for s, _ in known_fail], np.int64)
    fl = np.asarray([struct.unpack_from("<H", stream, s + 2)[0] for s, _ in known_fail], np.int64)
    if n:
        # uncovered runs between the (sorted) spans of accepted and CRC-failed packets
        lo_ = np.concatenate([start, fs])
        hi_ = np.concatenate([start + length + 1, np.minimum(fs + fl + 1, n)])
        o_ = np.argsort(lo_, kind="stable")
        lo_, hi_ = lo_[o_], hi_[o_]
        reach = np.maximum.accumulate(hi_) if hi_.size else hi_
        run_lo = np.concatenate([[0], reach])
        run_hi = np.concatenate([lo_, [n]])
        keep = run_hi > run_lo
        runs = np.stack([run_lo[keep], run_hi[keep]], axis=1).astype(np.int64)
        if runs.shape[0] and npk and runs[0, 0] == 0 and runs[0, 1] <= start[0]:
            out.leading_bytes = int(runs[0, 1])
            runs = runs[1:]
        elif runs.shape[0] and not npk:
            out.leading_bytes = int(runs[0, 1] - runs[0, 0])
            runs = runs[1:]
        if runs.shape[0] and partial is not None and runs[-1, 1] == n and runs[-1, 0] <= partial:
            out.trailing_bytes = int(n - runs[-1, 0])
            out.trailing_partial_packet = True
            runs = runs[:-1]
        out.garbage_bytes = int((runs[:, 1] - runs[:, 0]).sum()) if runs.shape[0] else 0
        out.garbage_runs = int(runs.shape[0])
        out.first_garbage = int(runs[0, 0]) if runs.shape[0] else -1
    return out


# ------------------------------------------------------------------------------- mapping

#: canonical role -> candidate objects (2012 and 14.x names); among those present the one with
#: the most packets is used (ties: the first listed, i.e. the calibrated sensor over the state)
ROLES: dict[str, tuple[str, ...]] = {
    "attitude": ("AttitudeState", "AttitudeActual"),
    "gyro": ("GyroSensor", "GyroState", "Gyros"),
    "accel": ("AccelSensor", "AccelState", "Accels"),
    "mag": ("MagSensor", "MagState", "Magnetometer"),
    "baro": ("BaroSensor", "BaroAltitude"),
    "gps": ("GPSPositionSensor", "GPSPosition"),
    "gps_vel": ("GPSVelocitySensor", "GPSVelocity"),
    "position": ("PositionState", "PositionActual"),
    "velocity": ("VelocityState", "VelocityActual"),
    "home": ("HomeLocation",),
}
_REQUIRED = {
    "attitude": ("q1", "q2", "q3", "q4"),
    "gyro": ("x", "y", "z"),
    "accel": ("x", "y", "z"),
    "mag": ("x", "y", "z"),
    "baro": ("Pressure",),
    "gps": ("Latitude", "Longitude", "Altitude", "Status"),
    "gps_vel": ("North", "East", "Down"),
    "position": ("North", "East", "Down"),
    "velocity": ("North", "East", "Down"),
    "home": ("Latitude", "Longitude", "Altitude", "Set"),
}
#: 1-sigma user-equivalent range error used to turn DOPs into a covariance (a heuristic)
GPS_UERE_M = 2.0
_TS_FIELD = re.compile(r"^time_?stamp(_?(ms|us|s))?$", re.I)
_TS_UNITS = {"ms": 1e6, "us": 1e3, "µs": 1e3, "s": 1e9, "": 1e6}


@dataclass
class _Obj:
    """Decoded samples of one object (one instance)."""

    d: UAVObjectDef
    instance: int
    rx_ms: np.ndarray  # receive time of each sample
    values: dict[str, np.ndarray]
    fc_ms: np.ndarray | None = None  # FC time (ms, unwrapped), NaN where unknown
    t_ns: np.ndarray | None = None


def _unwrap16(rx_ms: np.ndarray, ms16: np.ndarray) -> np.ndarray:
    """Unwrap 16-bit ms ticks: each step is the multiple of 65536 that best matches the
    receive-time step."""
    out = np.empty(ms16.shape[0], np.int64)
    if not out.size:
        return out
    out[0] = ms16[0]
    d_tick = np.diff(ms16) % 65536
    d_rx = np.diff(rx_ms)
    k = np.round((d_rx - d_tick) / 65536.0).astype(np.int64)
    out[1:] = ms16[0] + np.cumsum(d_tick + 65536 * k)  # small backward steps allowed
    return out


def _unique_ns(ms: np.ndarray) -> tuple[np.ndarray, int]:
    """ms -> ns with samples sharing a millisecond spread by 1 µs each (keeps times unique)."""
    t = ms.astype(np.int64) * 1_000_000
    n = t.shape[0]
    if n < 2:
        return t, 0
    same = np.r_[False, t[1:] == t[:-1]]
    idx = np.arange(n)
    grp = np.maximum.accumulate(np.where(~same, idx, 0))
    return t + (idx - grp) * 1000, int(same.sum())


def _intervals(t_ns: np.ndarray) -> dict[str, object]:
    n = t_ns.shape[0]
    out: dict[str, object] = {"samples": int(n)}
    if n < 2:
        out.update(rate_hz=0.0, median_interval_ms=None, gaps=0, max_gap_s=0.0)
        return out
    iv = np.diff(t_ns) * 1e-9
    med = float(np.median(iv))
    span = (t_ns[-1] - t_ns[0]) * 1e-9
    big = iv > 3 * max(med, 1e-3)
    out.update(
        rate_hz=round((n - 1) / span, 3) if span > 0 else 0.0,
        median_interval_ms=round(med * 1e3, 3),
        gaps=int(big.sum()),
        max_gap_s=round(float(iv.max()), 3),
    )
    return out


def _f64(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, np.float64)


def _xyz(o: _Obj, names: tuple[str, str, str] = ("x", "y", "z")) -> np.ndarray:
    return np.stack([_f64(o.values[k]).reshape(-1) for k in names], axis=1)


def _generic_fields(o: _Obj) -> dict[str, np.ndarray]:
    f: dict[str, np.ndarray] = {}
    for fd in o.d.fields:
        v = o.values[fd.name]
        f[fd.name] = _f64(v) if fd.type == "float" else np.asarray(v, np.int64)
    if o.fc_ms is not None:
        f["t_fc_s"] = o.fc_ms * 1e-3
    return f


def _finite_rows(fields: dict[str, np.ndarray]) -> np.ndarray:
    ok = None
    for v in fields.values():
        if v.dtype.kind == "f":
            r = np.isfinite(v.reshape(v.shape[0], -1)).all(axis=1)
            ok = r if ok is None else ok & r
    n = next(iter(fields.values())).shape[0] if fields else 0
    return np.ones(n, bool) if ok is None else ok


@functools.lru_cache(maxsize=16)
def _cached_definitions(folder: str, _mtime_ns: int) -> UAVObjectSet:
    return read_uavobject_definitions(folder)


def _sibling_hint(source: str, ids: Counter) -> str:
    """'; <sibling folder> matches N of the packets' for definition folders next to
    ``source`` that match the log better (at most 12 folders are tried)."""
    folder = Path(source)
    if not folder.is_dir() or folder.parent == folder:
        return ""
    best: tuple[int, str] | None = None
    total = sum(ids.values())
    for sib in sorted(p for p in folder.parent.iterdir() if p.is_dir() and p != folder)[:12]:
        try:
            other = _cached_definitions(str(sib), sib.stat().st_mtime_ns)
        except (DatasetError, OSError):
            continue
        hit = sum(c for i, c in ids.items() if (i & 0xFFFFFFFE) in other)
        if hit and (best is None or hit > best[0]):
            best = (hit, str(sib))
    if best is None:
        return ""
    return f"; {best[1]} matches {best[0]} of the {total} packets"


def import_opl(
    path: str | Path,
    uavobjects: str | Path | UAVObjectSet,
    *,
    strict: bool = False,
    time_source: str = "auto",
    progress: bool = False,
) -> Dataset:
    """Import an OpenPilot / LibrePilot GCS log (.opl) with the firmware's UAVObject XMLs.

    Args:
        path: the .opl file.
        uavobjects: folder of UAVObject XML definitions (the firmware's
            ``shared/uavobjectdefinition``), or a :class:`UAVObjectSet`.
        strict: raise DatasetError on anything that would be repaired or skipped (CRC
            failures, garbage, corrupt or truncated records, unknown object IDs, bad samples).
        time_source: "auto" = the flight controller's own time where a packet is timestamped
            or the object has a timestamp field (mapped onto the log clock with the smallest
            receive delay seen), else the GCS receive time; "receive" = always the receive time.
        progress: a progress bar on stderr while scanning long logs.

    Returns:
        A Dataset on the log's clock (ns since the GCS opened the log) with the canonical
        streams found, generic ``uavo_*`` streams, and ``metadata["jvslam.import.opl"]``
        (JSON: framing, packet counts by type, per-object rates and gaps, what was skipped).
    """
    if time_source not in ("auto", "receive"):
        raise ValueError(f"time_source must be 'auto' or 'receive', got {time_source!r}")
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    defs = (
        uavobjects
        if isinstance(uavobjects, UAVObjectSet)
        else read_uavobject_definitions(uavobjects)
    )
    buf = path.read_bytes()
    if not buf:
        raise DatasetError(f"{path}: empty file (not an .opl log)")
    rec = read_opl_records(buf, src)
    repairs: list[str] = []

    def repair(msg: str) -> None:
        if strict:
            raise DatasetError(msg + " (strict)")
        repairs.append(msg)

    for _kind, msg in rec.issues:
        repair(msg)

    bar = None
    tick = None
    if progress and len(rec.stream) > (4 << 20):
        import sys

        from tqdm.auto import tqdm

        bar = tqdm(
            total=len(rec.stream),
            desc=f"scan {path.name}",
            unit="B",
            unit_scale=True,
            file=sys.stderr,
            leave=False,
            dynamic_ncols=True,
        )

        def tick(pos: int) -> None:
            bar.update(pos - bar.n)

    try:
        pk = parse_uavtalk(rec.stream, defs, tick)
    finally:
        if bar is not None:
            bar.close()
    stream_bytes = len(rec.stream)
    if len(pk) == 0:
        raise DatasetError(
            f"{path}: no UAVTalk packets found in {stream_bytes} byte(s) of {rec.t_ms.shape[0]} "
            "record(s) (sync byte 0x3C, type 0x2n, length, CRC-8)"
        )

    def where(off: int) -> str:
        r = int(rec.record_of(np.asarray([off]))[0])
        return f"stream byte {off}, record {r} at file byte {int(rec.file_offsets[r])}"

    if pk.crc_errors:
        repair(
            f"{path}: {pk.crc_errors} packet(s) failed the CRC-8 check (first at "
            f"{where(pk.crc_error_first)}): skipped"
        )
    if pk.garbage_runs:
        repair(
            f"{path}: {pk.garbage_bytes} byte(s) between packets in {pk.garbage_runs} "
            f"place(s) are not valid UAVTalk (first at {where(pk.first_garbage)}): skipped, "
            "resynchronised on the next valid packet"
        )
    if pk.trailing_partial_packet:
        repair(f"{path}: the log ends inside a packet ({pk.trailing_bytes} byte(s)): ignored")

    # packet times = time of the record holding the CRC byte
    rx_ms = rec.t_ms[rec.record_of(pk.start + pk.length)]
    kind = pk.type & 0x07
    base = pk.obj_id & np.uint32(0xFFFFFFFE)
    is_meta = (pk.obj_id & 1) == 1
    ub, binv = np.unique(base, return_inverse=True)
    binv = binv.reshape(-1)
    known = np.array([int(b) in defs for b in ub.tolist()], bool)[binv]
    n_unknown = int((~known).sum())
    unknown_ids = Counter(int(o) for o in pk.obj_id[~known].tolist())
    if not known.any():
        hint = _sibling_hint(defs.source, unknown_ids)
        raise DatasetError(
            f"{path}: none of the {len(unknown_ids)} object ID(s) in {len(pk)} UAVTalk "
            f"packet(s) is among the {len(defs)} definitions in {defs.source} (e.g. "
            f"{', '.join(f'0x{i:08X}' for i, _ in unknown_ids.most_common(5))}): the "
            "definitions are probably from another firmware version (an object ID is a hash of "
            "its XML definition); use the shared/uavobjectdefinition folder of the firmware "
            "that wrote the log" + hint
        )
    if n_unknown:
        repair(
            f"{path}: {n_unknown} packet(s) of {len(unknown_ids)} object ID(s) not in "
            f"{defs.source} skipped (most frequent: "
            f"{', '.join(f'0x{i:08X} x{c}' for i, c in unknown_ids.most_common(5))}); the "
            "definitions may be from a slightly different firmware version"
        )

    # FC clock: timestamped packets (16-bit ms ticks)
    fc_all = np.full(len(pk), np.nan)
    has_ts = pk.fc_ms16 >= 0
    if has_ts.any():
        fc_all[has_ts] = _unwrap16(rx_ms[has_ts], pk.fc_ms16[has_ts]).astype(np.float64)

    # decode data packets per object / instance
    a = np.frombuffer(rec.stream, np.uint8)
    data = known & ~is_meta & ((kind == OBJ) | (kind == OBJ_ACK))
    objs: dict[tuple[str, int], _Obj] = {}
    counts: dict[str, Counter] = {}
    cat = np.where(is_meta & ((kind == OBJ) | (kind == OBJ_ACK)), 5, kind)
    cat_names = {**TYPE_NAMES, 5: "meta"}
    keys, cnt = np.unique(binv[known] * 8 + cat[known], return_counts=True)
    for key, c_ in zip(keys.tolist(), cnt.tolist(), strict=True):
        counts.setdefault(defs[int(ub[key // 8])].name, Counter())[cat_names[key % 8]] += c_
    insts_seen = np.where(pk.inst_len == 2, pk.instance, 0)
    for oid in np.unique(base[data]).tolist():
        d = defs[int(oid)]
        sel_all = np.flatnonzero(data & (base == oid))
        for inst in np.unique(insts_seen[sel_all]).tolist():
            sel = sel_all[insts_seen[sel_all] == inst]
            nb = d.num_bytes
            idx = (pk.data_start[sel][:, None] + np.arange(nb)[None, :]).reshape(-1)
            vals = d.unpack(a[idx].tobytes(), sel.shape[0])
            fc = fc_all[sel] if np.isfinite(fc_all[sel]).any() else None
            for fd in d.fields:  # an object's own timestamp field
                if (
                    fc is None
                    and _TS_FIELD.match(fd.name)
                    and fd.elements == 1
                    and (fd.type != "enum")
                ):
                    scale = _TS_UNITS.get(fd.units.strip().lower(), 1e6) / 1e6
                    v = _f64(vals[fd.name])
                    if fd.type in ("uint16", "int16"):
                        v = (
                            _unwrap16(rx_ms[sel], vals[fd.name].astype(np.int64) % 65536).astype(
                                np.float64
                            )
                            * scale
                        )
                    else:
                        v = v * scale
                    fc = v
            objs[(d.name, int(inst))] = _Obj(d, int(inst), rx_ms[sel], vals, fc)
    meta_sel = known & is_meta & ((kind == OBJ) | (kind == OBJ_ACK))
    meta_objs: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    for oid in np.unique(base[meta_sel]).tolist():
        d = defs[int(oid)]
        sel = np.flatnonzero(meta_sel & (base == oid))
        rows = []
        for s, ln in zip(pk.data_start[sel].tolist(), pk.data_len[sel].tolist(), strict=True):
            raw = rec.stream[s : s + ln]
            if ln == 7:
                rows.append(struct.unpack("<BHHH", raw))
            elif ln >= 8:
                rows.append(struct.unpack("<HHHH", raw[:8]))
            else:
                rows.append((0, 0, 0, 0))
        r = np.asarray(rows, np.int64).reshape(-1, 4)
        meta_objs[d.name] = (
            rx_ms[sel],
            {
                "flags": r[:, 0],
                "flight_period_ms": r[:, 1],
                "gcs_period_ms": r[:, 2],
                "logging_period_ms": r[:, 3],
                # bits 4-5 / 6-7: flight / GCS telemetry update mode
                # (0 manual, 1 periodic, 2 on change, 3 throttled)
                "flight_update_mode": (r[:, 0] >> 4) & 3,
                "gcs_update_mode": (r[:, 0] >> 6) & 3,
            },
        )

    # map FC times onto the log clock: offset = smallest (receive - FC) seen
    fc_clock: dict[str, object] = {}
    use_fc = time_source == "auto" and any(o.fc_ms is not None for o in objs.values())
    if use_fc:
        rx_c = np.concatenate(
            [o.rx_ms[np.isfinite(o.fc_ms)] for o in objs.values() if o.fc_ms is not None]
        )
        fc_c = np.concatenate(
            [o.fc_ms[np.isfinite(o.fc_ms)] for o in objs.values() if o.fc_ms is not None]
        )
        delay = rx_c - fc_c
        off = float(delay.min())
        fc_clock = {
            "samples": int(rx_c.shape[0]),
            "offset_ms": round(off, 3),
            "receive_delay_ms": {
                "median": round(float(np.median(delay - off)), 3),
                "p95": round(float(np.percentile(delay - off, 95)), 3),
                "max": round(float((delay - off).max()), 3),
            },
        }
    dup_total = 0
    dropped_neg = 0
    for o in objs.values():
        if use_fc and o.fc_ms is not None and np.isfinite(o.fc_ms).all():
            t = np.round((o.fc_ms + fc_clock["offset_ms"]) * 1e6).astype(np.int64)
            o.t_ns = t
        else:
            o.t_ns, dup = _unique_ns(o.rx_ms)
            dup_total += dup
        if np.any(np.diff(o.t_ns) < 0):
            order = np.argsort(o.t_ns, kind="stable")
            o.t_ns = o.t_ns[order]
            o.rx_ms = o.rx_ms[order]
            o.values = {k: v[order] for k, v in o.values.items()}
            if o.fc_ms is not None:
                o.fc_ms = o.fc_ms[order]
        neg = o.t_ns < 0
        if neg.any():
            dropped_neg += int(neg.sum())
            keep = ~neg
            o.t_ns, o.rx_ms = o.t_ns[keep], o.rx_ms[keep]
            o.values = {k: v[keep] for k, v in o.values.items()}
            if o.fc_ms is not None:
                o.fc_ms = o.fc_ms[keep]
    if dropped_neg:
        repair(f"{path}: {dropped_neg} sample(s) whose FC time maps before the log start dropped")
    if rec.stats.get("records_back_in_time"):
        repair(
            f"{path}: record times go backwards {rec.stats['records_back_in_time']} time(s); "
            "samples sorted by time"
        )

    ds = Dataset(source=src)
    notes: list[str] = []
    used: dict[str, str] = {}
    roles: dict[str, list[str]] = {}
    consumed: set[tuple[str, int]] = set()

    def pick(role: str) -> _Obj | None:
        best = None
        for name in ROLES[role]:
            o = objs.get((name, 0))
            if o is None or not len(o.rx_ms):
                continue
            missing = [f for f in _REQUIRED[role] if f not in o.values]
            if missing:
                notes.append(f"{name} lacks field(s) {missing}: not mapped to {role}")
                continue
            if best is None or len(o.rx_ms) > len(best.rx_ms):
                best = o
        return best

    def add(
        name: str,
        o: _Obj,
        fields: dict[str, np.ndarray],
        topic: str,
        frame: str = "",
        mask: np.ndarray | None = None,
    ) -> None:
        t = o.t_ns
        if o.fc_ms is not None:
            fields["t_fc_s"] = o.fc_ms * 1e-3
        ok = _finite_rows(fields)
        if mask is not None:
            ok &= mask
        bad = int((~_finite_rows(fields)).sum())
        if bad:
            first = int(np.flatnonzero(~_finite_rows(fields))[0])
            repair(
                f"{path}: {o.d.name}: {bad} sample(s) with NaN/Inf dropped (first: sample {first})"
            )
        ds.streams[name] = Stream(name, t[ok], {k: v[ok] for k, v in fields.items()}, topic, frame)
        used[name] = o.d.name
        roles.setdefault(o.d.name, []).append(name)
        consumed.add((o.d.name, o.instance))

    o = pick("attitude")
    if o is not None:
        q = np.stack([_f64(o.values[k]) for k in ("q1", "q2", "q3", "q4")], axis=1)
        nq = np.linalg.norm(q, axis=1, keepdims=True)
        good = (nq[:, 0] > 0.5) & (nq[:, 0] < 1.5)
        if (~good & np.isfinite(nq[:, 0])).any():
            repair(
                f"{path}: {o.d.name}: {int((~good).sum())} sample(s) with |q| far from 1 dropped"
            )
        f = {"q_ned_from_body": q / np.where(nq > 0, nq, 1.0)}
        if all(k in o.values for k in ("Roll", "Pitch", "Yaw")):
            f["rpy"] = np.radians(
                np.stack([_f64(o.values[k]) for k in ("Roll", "Pitch", "Yaw")], axis=1)
            )
        add("fc_attitude", o, f, f"/opl/{o.d.name}", "base_link", good)
    og, oa = pick("gyro"), pick("accel")
    if og is not None and oa is not None:
        tg, ta = og.t_ns, oa.t_ns
        gyro = np.radians(_xyz(og))
        acc = _xyz(oa)
        inside = (tg >= ta[0]) & (tg <= ta[-1])
        acc_on_g = np.stack(
            [np.interp(tg.astype(np.float64), ta.astype(np.float64), acc[:, k]) for k in range(3)],
            axis=1,
        )
        f = {"accel": acc_on_g, "gyro": gyro}
        if "temperature" in og.values:
            f["gyro_temperature"] = _f64(og.values["temperature"]) + 273.15
        add("imu", og, f, f"/opl/{og.d.name}", "base_link", inside)
        used["imu"] = f"{og.d.name} + {oa.d.name} (accel linearly interpolated to gyro times)"
        roles.setdefault(oa.d.name, []).append("imu")
        consumed.discard((og.d.name, 0))  # both also kept raw, on their own times
        notes.append(
            f"imu: {og.d.name} times ({og.t_ns.shape[0]} samples), {oa.d.name} "
            f"({oa.t_ns.shape[0]} samples) interpolated; both also kept as uavo_ streams"
        )
    elif og is not None or oa is not None:
        notes.append(f"imu not built: only {(og or oa).d.name} is in the log")
    o = pick("mag")
    if o is not None:
        add("mag", o, {"field": _xyz(o) * 1e-7}, f"/opl/{o.d.name}", "base_link")
    o = pick("baro")
    if o is not None:
        f = {"pressure": _f64(o.values["Pressure"]) * 1e3}
        if "Temperature" in o.values:
            f["temperature"] = _f64(o.values["Temperature"]) + 273.15
        if "Altitude" in o.values:
            f["alt_baro"] = _f64(o.values["Altitude"])
        add("baro", o, f, f"/opl/{o.d.name}", "baro")
    o = pick("gps")
    if o is not None:
        status = np.asarray(o.values["Status"], np.int64)
        opts = o.d.field("Status").options
        fix_ok = np.array([i < len(opts) and opts[i] in ("Fix2D", "Fix3D") for i in status], bool)
        lat = _f64(o.values["Latitude"]) * 1e-7
        lon = _f64(o.values["Longitude"]) * 1e-7
        fix_ok &= (lat != 0) | (lon != 0)
        gsep = _f64(o.values["GeoidSeparation"]) if "GeoidSeparation" in o.values else None
        if gsep is None:
            gsep = np.zeros_like(lat)
            repair(f"{path}: {o.d.name} has no GeoidSeparation: h = altitude MSL, geoid_sep = 0")
        h = _f64(o.values["Altitude"]) + gsep
        n = lat.shape[0]
        hd = _f64(o.values.get("HDOP", np.zeros(n)))
        vd = _f64(o.values.get("VDOP", np.zeros(n)))
        sh = np.where((hd > 0) & (hd < 50), hd * GPS_UERE_M, 5.0)
        sv = np.where((vd > 0) & (vd < 50), vd * GPS_UERE_M, 7.5)
        cov = np.zeros((n, 3, 3))
        cov[:, 0, 0] = cov[:, 1, 1] = sh**2
        cov[:, 2, 2] = sv**2
        f = {
            "lat": np.radians(lat),
            "lon": np.radians(lon),
            "h": h,
            "geoid_sep": gsep,
            "pos_cov": cov,
            "fix": np.where(fix_ok, 0, -1).astype(np.int64),
            "status": status,
        }
        for src_k, dst in (
            ("Satellites", "satellites"),
            ("PDOP", "pdop"),
            ("HDOP", "hdop"),
            ("VDOP", "vdop"),
            ("Groundspeed", "ground_speed"),
        ):
            if src_k in o.values:
                f[dst] = _f64(o.values[src_k])
        if "Heading" in o.values:
            f["course"] = np.radians(_f64(o.values["Heading"]))
        nofix = int((~fix_ok).sum())
        if nofix:
            notes.append(
                f"gps: {nofix} {o.d.name} sample(s) without a fix (Status "
                "NoGPS/NoFix) left out of 'gps' (kept in uavo_" + o.d.name + ")"
            )
        add("gps", o, f, f"/opl/{o.d.name}", "gps", fix_ok)
        if nofix:
            consumed.discard((o.d.name, 0))
    o = pick("gps_vel")
    if o is not None:
        add("gps_vel", o, {"v_ned": _xyz(o, ("North", "East", "Down"))}, f"/opl/{o.d.name}")
    o = pick("position")
    if o is not None:
        add("fc_position", o, {"p_ned": _xyz(o, ("North", "East", "Down"))}, f"/opl/{o.d.name}")
    o = pick("velocity")
    if o is not None:
        add("fc_velocity", o, {"v_ned": _xyz(o, ("North", "East", "Down"))}, f"/opl/{o.d.name}")
    home = pick("home")
    home_info: dict[str, object] | None = None
    if home is not None:
        opts = home.d.field("Set").options
        st = np.asarray(home.values["Set"], np.int64)
        is_set = np.array([i < len(opts) and opts[i] == "TRUE" for i in st], bool)
        if is_set.any():
            lat = _f64(home.values["Latitude"])[is_set] * 1e-7
            lon = _f64(home.values["Longitude"])[is_set] * 1e-7
            alt = _f64(home.values["Altitude"])[is_set]
            ds.reference_lla = (
                float(np.radians(lat[-1])),
                float(np.radians(lon[-1])),
                float(alt[-1]),
            )
            distinct = {(a_, b_, c_) for a_, b_, c_ in zip(lat, lon, alt, strict=True)}
            home_info = {
                "lat_deg": float(lat[-1]),
                "lon_deg": float(lon[-1]),
                "h_m": float(alt[-1]),
                "samples": int(is_set.sum()),
            }
            if len(distinct) > 1:
                repair(
                    f"{path}: HomeLocation changes {len(distinct) - 1} time(s) during the "
                    "log; reference_lla is the last one (earlier fc_position samples are "
                    "relative to an earlier home)"
                )
    if (
        ds.reference_lla is None
        and "fc_position" in ds.streams
        and "gps" in ds.streams
        and len(ds.streams["gps"])
    ):
        g = ds.streams["gps"]
        ds.reference_lla = (float(g["lat"][0]), float(g["lon"][0]), float(g["h"][0]))
        repair(
            f"{path}: no HomeLocation with Set=TRUE in the log: reference_lla is the first GPS "
            "fix, but the FC's fc_position is relative to its own home (not logged)"
        )

    # generic streams: everything else (plus the raw gyro/accel objects used for imu)
    info: dict[str, dict[str, object]] = {}
    for (name, inst), o in sorted(objs.items()):
        sname = f"uavo_{name}" if o.d.single_instance else f"uavo_{name}_{inst}"
        stream_used = list(roles.get(name, [])) if inst == 0 else []
        if (name, inst) not in consumed:
            f = _generic_fields(o)
            ds.streams[sname] = Stream(sname, o.t_ns, f, f"/opl/{name}", "")
        key = name if o.d.single_instance else f"{name}[{inst}]"
        info[key] = {
            "id": f"0x{o.d.id:08X}",
            "streams": stream_used + ([sname] if (name, inst) not in consumed else []),
            "declared_period_ms": int(o.d.telemetry.get("flight", {}).get("period_ms", 0))
            if o.d.telemetry.get("flight", {}).get("updatemode") == "periodic"
            else None,
            "time_source": "fc" if (use_fc and o.fc_ms is not None) else "receive",
            **_intervals(o.t_ns),
        }
    for name, (t_meta, f) in meta_objs.items():
        sname = f"uavo_{name}Meta"
        t_ns, dup = _unique_ns(t_meta)
        ds.streams[sname] = Stream(sname, t_ns, f, f"/opl/{name}Meta", "")
    for name, c in counts.items():
        entry = info.setdefault(name, {"id": f"0x{defs.by_name[name].id:08X}", "samples": 0})
        entry["packets"] = dict(sorted(c.items()))
    for name in list(ds.streams):
        if len(ds.streams[name]) == 0:
            del ds.streams[name]
            notes.append(f"{name}: no valid samples, dropped")

    # the FC's uptime (SystemStats.FlightTime, ms) against the receive clock: drift and delay
    flight_clock = None
    ss = objs.get(("SystemStats", 0))
    if ss is not None and "FlightTime" in ss.values and ss.rx_ms.shape[0] >= 3:
        ft = _f64(ss.values["FlightTime"])
        rx = ss.rx_ms.astype(np.float64)
        keep = np.r_[True, np.diff(ft) > 0]  # a reboot or a repeated sample breaks the fit
        ft, rx = ft[keep], rx[keep]
        if ft.shape[0] >= 3 and ft[-1] > ft[0]:
            slope, icpt = np.polyfit(ft - ft[0], rx, 1)
            res = rx - (icpt + slope * (ft - ft[0]))
            res -= res.min()
            flight_clock = {
                "samples": int(ft.shape[0]),
                "drift_ppm": round((slope - 1.0) * 1e6, 1),
                "receive_delay_ms": {
                    "median": round(float(np.median(res)), 3),
                    "p95": round(float(np.percentile(res, 95)), 3),
                    "max": round(float(res.max()), 3),
                },
            }

    # absolute time from GPSTime (second resolution)
    utc0 = None
    gt = objs.get(("GPSTime", 0))
    if gt is not None and all(
        k in gt.values for k in ("Year", "Month", "Day", "Hour", "Minute", "Second")
    ):
        import datetime as _dt

        yr = np.asarray(gt.values["Year"], np.int64)
        ok = np.flatnonzero(yr >= 2000)
        if ok.size:
            i = int(ok[0])
            try:
                t_utc = _dt.datetime(
                    int(yr[i]),
                    *(int(gt.values[k][i]) for k in ("Month", "Day", "Hour", "Minute", "Second")),
                    tzinfo=_dt.UTC,
                )
                utc0 = (t_utc - _dt.timedelta(milliseconds=int(gt.rx_ms[i]))).isoformat()
            except ValueError:
                utc0 = None

    # framing era from the instance-ID layout of known single-instance data packets
    single = np.array([int(b) in defs and defs[int(b)].single_instance for b in ub.tolist()], bool)[
        binv
    ]
    li = pk.inst_len[known & single & ~is_meta & ((kind == OBJ) | (kind == OBJ_ACK))]
    if li.size == 0:
        framing = "unknown"
    elif (li == 2).all():
        framing = "14.x (instance ID in every packet)"
    elif (li == 0).all():
        framing = "2012 (instance ID only for multi-instance objects)"
    else:
        framing = "mixed"
    t_all = rec.t_ms
    summary = {
        "definitions": defs.source,
        "definitions_count": len(defs),
        "framing": framing,
        "clock": "GCS receive time (ms since the log was opened)"
        + ("; FC time where packets/objects carry it" if use_fc else ""),
        "records": int(t_all.shape[0]),
        "log_span_s": round(float(t_all.max() - t_all.min()) * 1e-3, 3),
        "stream_bytes": stream_bytes,
        "packets": {
            "total": len(pk),
            **{TYPE_NAMES[k]: int((kind == k).sum()) for k in TYPE_NAMES},
            "metadata": int((is_meta & known & ((kind == OBJ) | (kind == OBJ_ACK))).sum()),
            "timestamped": int(has_ts.sum()),
            "unknown_id": n_unknown,
        },
        "skipped": {
            "crc_errors": pk.crc_errors,
            "garbage_bytes": pk.garbage_bytes,
            "resyncs": pk.garbage_runs,
            "leading_bytes": pk.leading_bytes,
            "trailing_bytes": pk.trailing_bytes,
            "corrupt_or_truncated_records": len(rec.issues),
            "skipped_file_bytes": int(rec.stats.get("skipped_file_bytes", 0)),
            "unknown_ids": {f"0x{i:08X}": c for i, c in unknown_ids.most_common()},
        },
        "same_ms_samples": dup_total,
        "fc_clock": fc_clock or None,
        "flight_time_clock": flight_clock,
        "utc_start": utc0,
        "home": home_info,
        "mapping": used,
        "objects": dict(sorted(info.items())),
        "notes": notes,
    }
    ds.metadata["jvslam.import.opl"] = json.dumps(summary)
    ds.metadata["jvslam.opl.objects"] = json.dumps(
        {
            d.name: {
                "id": f"0x{d.id:08X}",
                "single_instance": d.single_instance,
                "fields": {
                    fd.name: {
                        "type": fd.type,
                        "units": fd.units,
                        "elements": fd.elements,
                        **({"element_names": list(fd.element_names)} if fd.elements > 1 else {}),
                        **({"options": list(fd.options)} if fd.options else {}),
                    }
                    for fd in d.fields
                },
            }
            for d in sorted({o.d.name: o.d for o in objs.values()}.values(), key=lambda d: d.name)
        }
    )
    if utc0:
        ds.metadata["jvslam.opl.utc_start"] = utc0
    ds.warnings.extend(repairs)
    if repairs:
        warnings.warn(
            f"{path}: {len(repairs)} repair(s) while importing: {repairs[0]}"
            + (" (and more, see Dataset.warnings)" if len(repairs) > 1 else ""),
            stacklevel=2,
        )
    return use_default_topics(ds)


def opl_summary(ds: Dataset) -> dict[str, object] | None:
    """The importer's OPL report (``metadata["jvslam.import.opl"]``) as a dict, or None."""
    s = ds.metadata.get("jvslam.import.opl")
    return None if s is None else json.loads(s)


def format_opl_summary(s: dict[str, object]) -> str:
    """Text lines for :func:`opl_summary`: packets, skipped, per-object counts/rates/gaps."""
    p = s["packets"]
    sk = s["skipped"]
    lines = [
        f"opl: {s['records']} records over {s['log_span_s']:.3f} s, {s['stream_bytes']} bytes; "
        f"framing {s['framing']}; definitions {s['definitions']} ({s['definitions_count']})",
        f"  clock: {s['clock']}",
        f"  packets: {p['total']} ({p['obj']} obj, {p['obj_ack']} obj+ack, {p['req']} requests, "
        f"{p['ack']} acks, {p['nack']} nacks; {p['metadata']} metadata, {p['timestamped']} "
        f"timestamped, {p['unknown_id']} of unknown objects)",
        f"  skipped: {sk['crc_errors']} CRC errors, {sk['garbage_bytes']} garbage bytes in "
        f"{sk['resyncs']} place(s), {sk['corrupt_or_truncated_records']} corrupt/truncated "
        f"record(s), {len(sk['unknown_ids'])} unknown object ID(s)",
    ]
    if s.get("fc_clock"):
        fc = s["fc_clock"]
        lines.append(
            f"  fc clock: {fc['samples']} stamps, receive delay median "
            f"{fc['receive_delay_ms']['median']} ms, p95 {fc['receive_delay_ms']['p95']} "
            "ms (above the smallest)"
        )
    if s.get("flight_time_clock"):
        fc = s["flight_time_clock"]
        lines.append(
            f"  SystemStats.FlightTime vs receive time: {fc['samples']} samples, drift "
            f"{fc['drift_ppm']} ppm, receive delay median {fc['receive_delay_ms']['median']} ms, "
            f"p95 {fc['receive_delay_ms']['p95']} ms (above the smallest)"
        )
    if s.get("utc_start"):
        lines.append(f"  log start (from GPSTime, +-1 s): {s['utc_start']}")
    lines.append(
        f"  {'object':<28} {'id':<10} {'samples':>8} {'rate Hz':>9} {'decl. ms':>9} "
        f"{'gaps>3x':>7} {'max gap s':>9}  stream"
    )
    for name, o in s["objects"].items():
        if not o.get("samples") and not o.get("packets"):
            continue
        per = o.get("declared_period_ms")
        lines.append(
            f"  {name:<28} {o['id']:<10} {o.get('samples', 0):>8} {o.get('rate_hz', 0.0):>9.3f} "
            f"{per if per is not None else '-':>9} {o.get('gaps', 0):>7} "
            f"{o.get('max_gap_s', 0.0):>9.3f}  {', '.join(o.get('streams', [])) or '-'}"
            + (f"  {o['packets']}" if set(o.get("packets", {})) - {"obj"} else "")
        )
    for n in s.get("notes", []):
        lines.append(f"  note: {n}")
    return "\n".join(lines)
