"""GoPro GPMF telemetry: a KLV walker, MP4 ``gpmd`` track extraction, and the GoPro importer.

GPMF (github.com/gopro/gpmf-parser, README "GPMF Deeper Dive") is a big-endian
key-length-value format, 32-bit aligned: 4-char key, 1-byte type char, 1-byte structure size,
2-byte repeat count, then ``size * repeat`` bytes padded to a multiple of 4. Type ``\\0`` (null)
nests further KLVs; ``?`` is a complex structure described by a preceding ``TYPE`` string.
Inside a ``STRM`` the sticky properties (``STNM``, ``SCAL`` divisor, ``SIUN``/``UNIT``,
``TYPE``, ``TSMP`` total samples, ``STMP`` µs timestamp, ``ORIN``/``ORIO``/``MTRX``, ...)
modify the *last* KLV of the nest, which is the data.

Timing: a GPMF payload carries no sample times. Each MP4 sample (payload) has a start time and a
duration from the ``gpmd`` track's ``stts``; the samples of a stream inside one payload are
spread uniformly over it. :func:`stream_times_ns` fits one linear clock per stream through all
payload boundaries (cumulative sample count vs payload time), which is what gpmf-parser's
``GPMF_SampleRate`` does, so per-payload count jitter (199, 202, 198 ...) does not become timing
jitter.

GoPro camera axes (gpmf-parser README figure; ``ORIN`` gives the stored channel order, e.g.
``ZXY`` on HERO5 and ``XzY`` on the MAX, lower case = negated): Z up, Y backwards (out of the
back screen, opposite the lens), X left (right-handed) when the camera stands upright. For a
camera-as-body import jvslam uses FRD = (forward = lens direction, right, down):
``x_frd = -Y_gopro``, ``y_frd = -X_gopro``, ``z_frd = -Z_gopro``. ``R_frd_from_gopro`` below.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..._quaternion_np import quat_from_rotmat_np, quat_to_rotmat_np
from .._dataset import Dataset, DatasetError, Stream
from ._summary import reference_from_first_fix, use_default_topics

__all__ = [
    "Klv",
    "GpmfStream",
    "walk_gpmf",
    "parse_gpmf_payload",
    "mp4_track_samples",
    "gpmd_payloads",
    "stream_times_ns",
    "R_FRD_FROM_GOPRO",
    "gopro_quat_to_frd",
    "apply_orin",
    "import_gopro",
    "import_gpmf_raw",
]

# GPMF basic types: char -> (numpy big-endian dtype, byte size)
_TYPES: dict[str, str] = {
    "b": ">i1",
    "B": ">u1",
    "c": "S1",
    "d": ">f8",
    "f": ">f4",
    "F": "S4",
    "G": "V16",
    "j": ">i8",
    "J": ">u8",
    "l": ">i4",
    "L": ">u4",
    "q": ">i4",  # Q15.16 fixed point, scaled by 1/65536 below
    "Q": ">i8",  # Q31.32
    "s": ">i2",
    "S": ">u2",
    "U": "S16",
}
_PROPS = {
    "STNM",
    "RMRK",
    "SCAL",
    "SIUN",
    "UNIT",
    "TYPE",
    "TSMP",
    "TIMO",
    "EMPT",
    "STMP",
    "ORIN",
    "ORIO",
    "MTRX",
    "TMPC",
    "GPSF",
    "GPSU",
    "GPSP",
    "GPSA",
    "VPTS",
    "TICK",
    "TOCK",
    "DVID",
    "DVNM",
    "QUAN",
    "VERS",
}

# jvslam body FRD (x forward through the lens, y right, z down) from GoPro XYZ (X left,
# Y back, Z up): v_frd = R_FRD_FROM_GOPRO @ v_gopro.
R_FRD_FROM_GOPRO = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass
class Klv:
    """One GPMF key-length-value item; ``children`` for nested (null-type) items."""

    key: str
    type: str  # "\0" for nested
    size: int
    repeat: int
    data: bytes
    children: list[Klv] = field(default_factory=list)


def walk_gpmf(
    buf: bytes, source: str = "gpmf", problems: list[str] | None = None, _base: int = 0
) -> list[Klv]:
    """Parse a GPMF byte buffer into a KLV tree (big-endian, 32-bit aligned).

    A truncated buffer raises DatasetError, unless ``problems`` is a list: then the KLVs before
    the cut are returned (a nest cut off keeps its complete children) and the problem is
    appended there.
    """
    out: list[Klv] = []
    i, n = 0, len(buf)
    while i + 8 <= n:
        key_b = buf[i : i + 4]
        if key_b == b"\0\0\0\0":  # padding
            i += 4
            continue
        try:
            key = key_b.decode("ascii")
            if not key.isprintable():
                raise UnicodeDecodeError("ascii", key_b, 0, 4, "not printable")
        except UnicodeDecodeError as e:
            raise DatasetError(f"{source}: byte {_base + i}: not a GPMF key {key_b!r}") from e
        typ = chr(buf[i + 4])
        size = buf[i + 5]
        (repeat,) = struct.unpack(">H", buf[i + 6 : i + 8])
        length = size * repeat
        j = i + 8
        if j + length > n:
            msg = (
                f"{source}: KLV {key!r} at byte {_base + i} needs {length} bytes, {n - j} left "
                "(truncated)"
            )
            if problems is None:
                raise DatasetError(msg)
            problems.append(msg)
            if typ == "\0":  # keep the complete children of a cut-off nest
                kids = walk_gpmf(bytes(buf[j:n]), source, problems, _base + j)
                out.append(Klv(key, typ, size, repeat, bytes(buf[j:n]), kids))
            break
        data = bytes(buf[j : j + length])
        item = Klv(key, typ, size, repeat, data)
        if typ == "\0":
            item.children = walk_gpmf(data, source, problems, _base + j)
        out.append(item)
        i = j + ((length + 3) & ~3)
    return out


def _expand_type(type_str: str) -> list[str]:
    """Expand a complex TYPE string like ``"f[8]L"`` into one char per scalar field."""
    out: list[str] = []
    for m in re.finditer(r"(.)(?:\[(\d+)\])?", type_str):
        out.extend(m.group(1) * (int(m.group(2)) if m.group(2) else 1))
    return out


def _decode_values(klv: Klv, type_str: str | None) -> np.ndarray | list[str]:
    """Raw values of one KLV as an (repeat, n_elem) float64 array, or strings for 'c'/'U'."""
    t = klv.type
    if t in ("c", "U"):
        if t == "c" and klv.size > 1 and klv.repeat > 1:
            return [
                klv.data[k * klv.size : (k + 1) * klv.size].split(b"\0")[0].decode("latin-1")
                for k in range(klv.repeat)
            ]
        return [klv.data.split(b"\0")[0].decode("latin-1")]
    if t == "F":
        return [klv.data[k : k + 4].decode("latin-1") for k in range(0, len(klv.data), 4)]
    if t == "?":
        if not type_str:
            raise DatasetError(f"GPMF {klv.key}: complex '?' data without a TYPE")
        chars = _expand_type(type_str)
        # numeric view of every field: FourCC -> uint32, char -> uint8, UTC/GUID -> 0
        num = {"F": ">u4", "c": "u1"}
        dt = np.dtype([(f"f{k}", num.get(c, _TYPES.get(c, "V1"))) for k, c in enumerate(chars)])
        if dt.itemsize != klv.size:
            raise DatasetError(
                f"GPMF {klv.key}: TYPE {type_str!r} is {dt.itemsize} bytes, sample size {klv.size}"
            )
        rec = np.frombuffer(klv.data, dtype=dt, count=klv.repeat)
        cols = []
        for k, c in enumerate(chars):
            r = rec[f"f{k}"]
            v = np.zeros(len(r)) if r.dtype.kind == "V" else r.astype(np.float64)
            cols.append(v / 65536.0 if c == "q" else v / 2.0**32 if c == "Q" else v)
        return np.stack(cols, axis=1) if cols else np.zeros((klv.repeat, 0))
    if t not in _TYPES or t == "G":
        raise DatasetError(f"GPMF {klv.key}: unsupported type {t!r}")
    dt = np.dtype(_TYPES[t])
    n_elem = klv.size // dt.itemsize
    arr = np.frombuffer(klv.data, dtype=dt, count=n_elem * klv.repeat).astype(np.float64)
    if t == "q":
        arr = arr / 65536.0
    elif t == "Q":
        arr = arr / 2.0**32
    return arr.reshape(klv.repeat, n_elem)


@dataclass
class GpmfStream:
    """The data of one STRM in one payload, scaled to its SIUN/UNIT (not yet SI-converted).

    Attributes:
        device: DVNM of the enclosing DEVC; device_id: its DVID.
        key: FourCC of the data KLV (ACCL, GYRO, GPS5, CORI, ...).
        name: STNM (stream name), "" if none.
        values: (n, k) float64 after dividing by SCAL (per element or global).
        units: per-element unit strings (SIUN, else UNIT), possibly empty.
        props: other sticky properties (TSMP, STMP, ORIN, ORIO, MTRX, TMPC, GPSF, ...) decoded.
        type_str: the TYPE string for complex data, else "".
    """

    device: str
    device_id: int
    key: str
    name: str
    values: np.ndarray
    units: list[str]
    props: dict[str, object]
    type_str: str = ""


def _prop_value(klv: Klv) -> object:
    v = _decode_values(klv, None) if klv.type != "?" else None
    if isinstance(v, list):
        return v[0] if len(v) == 1 else v
    if v is None:
        return None
    return v.reshape(-1)[0].item() if v.size == 1 else v.reshape(-1)


def _split_units(u: object, n: int) -> list[str]:
    if u is None:
        return []
    if isinstance(u, list):
        return [str(x).strip() for x in u]
    return [str(u).strip()] * n


def parse_gpmf_payload(
    buf: bytes, source: str = "gpmf", problems: list[str] | None = None
) -> list[GpmfStream]:
    """Decode every STRM of one GPMF payload (all DEVCs) into :class:`GpmfStream` items.

    Errors name ``source`` and the stream. ``problems``: see :func:`walk_gpmf` (a truncated
    payload gives the streams before the cut; a stream that cannot be decoded is skipped).
    """
    out: list[GpmfStream] = []
    for dev in walk_gpmf(buf, source, problems):
        if dev.key != "DEVC":
            continue
        dvnm, dvid = "", 0
        for item in dev.children:
            if item.key == "DVNM":
                dvnm = str(_prop_value(item))
            elif item.key == "DVID":
                v = _prop_value(item)
                dvid = int(v) if isinstance(v, int | float) else 0
            elif item.key == "STRM":
                try:
                    out.extend(_parse_strm(item, dvnm, dvid))
                except (DatasetError, ValueError) as e:
                    where = f"{source}: device {dvnm!r} STRM: {e}"
                    if problems is None:
                        raise DatasetError(where) from None
                    problems.append(where + "; stream skipped")
    return out


def _parse_strm(item: Klv, dvnm: str, dvid: int) -> list[GpmfStream]:
    """The data KLVs of one STRM, with its sticky properties applied."""
    out: list[GpmfStream] = []
    props: dict[str, object] = {}
    type_str = ""
    for sub in item.children:
        if sub.key == "TYPE":
            type_str = str(_prop_value(sub))
            continue
        if sub.key in _PROPS or sub.type == "\0":
            props[sub.key] = _prop_value(sub) if sub.type != "\0" else None
            continue
        vals = _decode_values(sub, type_str)
        if isinstance(vals, list):  # string data stream
            props[sub.key] = vals
            continue
        scal = props.get("SCAL")
        if scal is not None:
            s = np.asarray(scal, dtype=np.float64).reshape(-1)
            s = np.where(s == 0, 1.0, s)
            if s.size == vals.shape[1] or s.size == 1:
                vals = vals / s
            elif vals.shape[1] % s.size == 0:  # per-field scale repeated
                vals = vals / np.tile(s, vals.shape[1] // s.size)
        units = _split_units(props.get("SIUN", props.get("UNIT")), vals.shape[1])
        out.append(
            GpmfStream(
                dvnm,
                dvid,
                sub.key,
                str(props.get("STNM", "")),
                vals,
                units,
                dict(props),
                type_str,
            )
        )
    return out


# ----------------------------------------------------------------------------------------- MP4


def _boxes(f, start: int, end: int) -> Iterator[tuple[str, int, int]]:
    """(type, payload_start, box_end) of the ISO-BMFF boxes in [start, end)."""
    pos = start
    while pos + 8 <= end:
        f.seek(pos)
        hdr = f.read(8)
        if len(hdr) < 8:
            return
        size, typ = struct.unpack(">I4s", hdr)
        hlen = 8
        if size == 1:
            size = struct.unpack(">Q", f.read(8))[0]
            hlen = 16
        elif size == 0:
            size = end - pos
        if size < hlen:
            return
        yield typ.decode("latin-1"), pos + hlen, min(pos + size, end)
        pos += size


def _find(f, start: int, end: int, path: list[str]) -> list[tuple[int, int]]:
    res: list[tuple[int, int]] = []
    for typ, s, e in _boxes(f, start, end):
        if typ == path[0]:
            if len(path) == 1:
                res.append((s, e))
            else:
                res.extend(_find(f, s, e, path[1:]))
    return res


@dataclass
class Mp4Track:
    """One MP4 track's sample table: handler, sample format, timescale and per-sample data."""

    handler: str
    codec: str
    timescale: int
    offsets: np.ndarray  # (n,) int64 byte offsets
    sizes: np.ndarray  # (n,) int64
    dts: np.ndarray  # (n,) int64 decode times, track timescale
    durations: np.ndarray  # (n,) int64
    cts_offsets: np.ndarray  # (n,) int64 composition offsets (ctts), zeros if none
    width: int = 0
    height: int = 0

    def pts_ns(self) -> np.ndarray:
        """Presentation times in ns (dts + ctts), shifted so the first presented sample is 0."""
        pts = self.dts + self.cts_offsets
        pts = pts - pts.min() if pts.size else pts
        return (pts.astype(np.int64) * 1_000_000_000) // self.timescale


def mp4_track_samples(path: str | Path) -> list[Mp4Track]:
    """Minimal ISO-BMFF reader: every track's sample table (stsd/stts/ctts/stsz/stsc/stco/co64)."""
    path = Path(path)
    tracks: list[Mp4Track] = []
    try:
        f = open(path, "rb")
    except OSError as e:
        raise DatasetError(f"{path}: cannot open ({e})") from e
    with f:
        f.seek(0, 2)
        size = f.tell()
        moovs = _find(f, 0, size, ["moov"])
        if not moovs:
            raise DatasetError(f"{path}: no 'moov' box: not an MP4/MOV file")
        for ts, te in _find(f, *moovs[0], ["trak"]):
            mdia = _find(f, ts, te, ["mdia"])
            if not mdia:
                continue
            hd = _find(f, *mdia[0], ["hdlr"])
            f.seek(hd[0][0] + 8)
            handler = f.read(4).decode("latin-1")
            md = _find(f, *mdia[0], ["mdhd"])
            f.seek(md[0][0])
            ver = f.read(1)[0]
            f.seek(md[0][0] + (20 if ver == 1 else 12))
            timescale = struct.unpack(">I", f.read(4))[0]
            stbl = _find(f, *mdia[0], ["minf", "stbl"])
            if not stbl:
                continue
            sb = stbl[0]

            def read_box(name: str, sb=sb) -> bytes | None:
                b = _find(f, *sb, [name])
                if not b:
                    return None
                f.seek(b[0][0])
                return f.read(b[0][1] - b[0][0])

            stsd = read_box("stsd") or b""
            codec = stsd[12:16].decode("latin-1") if len(stsd) >= 16 else ""
            width = height = 0
            if handler == "vide" and len(stsd) >= 44:
                width, height = struct.unpack(">HH", stsd[40:44])
            stsz = read_box("stsz") or b""
            fixed, count = struct.unpack(">II", stsz[4:12])
            sizes = (
                np.full(count, fixed, np.int64)
                if fixed
                else np.frombuffer(stsz[12 : 12 + 4 * count], ">u4").astype(np.int64)
            )
            co = read_box("stco")
            if co is not None:
                nc = struct.unpack(">I", co[4:8])[0]
                chunk_off = np.frombuffer(co[8 : 8 + 4 * nc], ">u4").astype(np.int64)
            else:
                co = read_box("co64") or b"\0" * 8
                nc = struct.unpack(">I", co[4:8])[0]
                chunk_off = np.frombuffer(co[8 : 8 + 8 * nc], ">u8").astype(np.int64)
            stsc = read_box("stsc") or b"\0" * 8
            ne = struct.unpack(">I", stsc[4:8])[0]
            sc = np.frombuffer(stsc[8 : 8 + 12 * ne], ">u4").reshape(ne, 3).astype(np.int64)
            offsets = np.zeros(count, np.int64)
            k = 0
            for ci in range(nc):
                # samples per chunk from the last stsc entry whose first_chunk <= ci+1
                e = np.searchsorted(sc[:, 0], ci + 1, side="right") - 1
                spc = int(sc[e, 1]) if e >= 0 else 0
                o = int(chunk_off[ci])
                for _ in range(spc):
                    if k >= count:
                        break
                    offsets[k] = o
                    o += int(sizes[k])
                    k += 1
            stts = read_box("stts") or b"\0" * 8
            ne = struct.unpack(">I", stts[4:8])[0]
            st = np.frombuffer(stts[8 : 8 + 8 * ne], ">u4").reshape(ne, 2).astype(np.int64)
            durations = np.repeat(st[:, 1], st[:, 0])[:count]
            dts = np.concatenate([[0], np.cumsum(durations)[:-1]]).astype(np.int64)
            ctts = read_box("ctts")
            cts = np.zeros(count, np.int64)
            if ctts is not None:
                ne = struct.unpack(">I", ctts[4:8])[0]
                ct = np.frombuffer(ctts[8 : 8 + 8 * ne], ">u4").reshape(ne, 2)
                vals = ct[:, 1].astype(np.int64)
                if ctts[0] == 1:
                    vals = ct[:, 1].view(">i4").astype(np.int64)
                cts = np.repeat(vals, ct[:, 0].astype(np.int64))[:count]
            tracks.append(
                Mp4Track(
                    handler,
                    codec,
                    timescale,
                    offsets,
                    sizes,
                    dts,
                    durations,
                    cts,
                    int(width),
                    int(height),
                )
            )
    return tracks


def gpmd_payloads(path: str | Path) -> tuple[list[bytes], np.ndarray, np.ndarray]:
    """The GPMF payloads of an MP4's ``gpmd`` track: (payloads, start_ns (n,), duration_ns (n,))."""
    path = Path(path)
    tracks = mp4_track_samples(path)
    gp = [t for t in tracks if t.codec == "gpmd"]
    if not gp:
        found = [f"{t.handler}/{t.codec}" for t in tracks]
        raise DatasetError(f"{path}: no GPMF ('gpmd') metadata track (tracks: {found})")
    t = gp[0]
    with open(path, "rb") as f:
        payloads = []
        for o, s in zip(t.offsets, t.sizes, strict=True):
            f.seek(int(o))
            payloads.append(f.read(int(s)))
    start = (t.dts * 1_000_000_000) // t.timescale
    dur = (t.durations * 1_000_000_000) // t.timescale
    return payloads, start.astype(np.int64), dur.astype(np.int64)


def stream_times_ns(
    counts: np.ndarray,
    start_ns: np.ndarray,
    dur_ns: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    end_bound_ns: int | None = None,
) -> np.ndarray:
    """Per-sample times for a stream with ``counts[i]`` samples in payload i.

    Fits one clock ``t = a_s + b * k`` (k the cumulative sample index, one slope ``b``) through
    the *starts* of the payloads: the start of payload i is the time of sample ``sum(counts[:i])``
    wherever the stream has data in payload i or i - 1. The end of the last payload is not used
    when the slope is otherwise determined: a clip's last payload is usually cut short while its
    ``stts`` duration stays nominal (1.001 s), which would stretch every stream. Payloads that
    could not be decoded (``valid[i]`` False) hold an unknown number of samples: the fit gets a
    new intercept ``a_s`` after each of them (same slope). With a single usable start the
    samples are spread uniformly over the payload, its end bounded by ``end_bound_ns`` (e.g. the
    video's end). Returns (sum(counts),) int64 ns.
    """
    counts = np.asarray(counts, np.int64)
    start_ns = np.asarray(start_ns, np.int64)
    dur_ns = np.asarray(dur_ns, np.int64)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    n = len(counts)
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    cum = np.concatenate([[0], np.cumsum(counts)])
    seg = np.cumsum(np.concatenate([[0], ~valid[:-1]]))  # segment of each payload's start
    has = counts > 0
    prev = np.concatenate([[False], has[:-1] & valid[:-1]])
    use = valid & (has | prev)
    k = cum[:-1][use].astype(np.float64)
    t = start_ns[use].astype(np.float64)
    s = seg[use]
    num = den = 0.0
    for g in np.unique(s):
        m = s == g
        dk, dt = k[m] - k[m].mean(), t[m] - t[m].mean()
        num += float(dk @ dt)
        den += float(dk @ dk)
    if den > 0:
        b = num / den
    else:  # one usable start: spread the first payload with data over its (bounded) duration
        i = int(np.flatnonzero(has)[0])
        end = int(start_ns[i] + dur_ns[i])
        if end_bound_ns is not None and start_ns[i] < end_bound_ns < end:
            end = int(end_bound_ns)
        b = (end - start_ns[i]) / max(int(counts[i]), 1)
    a = {int(g): float(np.mean(t[s == g] - b * k[s == g])) for g in np.unique(s)}
    p_of = np.repeat(np.arange(n), counts)  # payload of each sample
    seg_s = seg[p_of]
    # a sample in a segment without a usable start cannot happen (its payload's start is one)
    off = np.array([a.get(int(g), a[min(a)]) for g in seg_s])
    return np.round(off + b * np.arange(total)).astype(np.int64)


def apply_orin(values: np.ndarray, orin: str) -> np.ndarray:
    """Reorder stored channels to GoPro X, Y, Z using ORIN (e.g. ``"ZXY"``, ``"XzY"``).

    ORIN names, per stored channel, which camera axis it holds; lower case = negated axis.
    """
    out = np.zeros_like(values[:, :3])
    for ch, c in enumerate(orin[:3]):
        axis = "XYZ".index(c.upper())
        out[:, axis] = values[:, ch] * (-1.0 if c.islower() else 1.0)
    return out


# ------------------------------------------------------------------------------ GoPro import

_G = 9.80665


def _default_orin(device: str) -> str:
    """Stored IMU channel order when a stream has no ORIN (gpmf-parser README, checked on the
    sample chunks: with it an upright camera reads +g on Z)."""
    return "yXZ" if "fusion" in device.lower() else "ZXY"


def _unit_factor(unit: str) -> float:
    """Multiplier from a GPMF unit string to SI (only units that appear in GoPro/Karma data)."""
    u = unit.replace("\xb2", "^2").replace("\xb5", "u").replace("µ", "u").strip()
    table = {
        "m/s^2": 1.0,
        "g": _G,
        "rad/s": 1.0,
        "deg/s": np.pi / 180,
        "uT": 1e-6,
        "mT": 1e-3,
        "T": 1.0,
        "Pa": 1.0,
        "hPa": 100.0,
        "mbar": 100.0,
        "m": 1.0,
        "mm": 1e-3,
        "cm": 1e-2,
        "m/s": 1.0,
        "rad": 1.0,
        "deg": np.pi / 180,
        "s": 1.0,
        "ms": 1e-3,
        "us": 1e-6,
    }
    return table.get(u, 1.0)


def _quat_from_euler(rpy: np.ndarray) -> np.ndarray:
    """(n, 3) roll, pitch, yaw (rad, ZYX) -> (n, 4) q_ned_from_body, Hamilton w-first."""
    r, p, y = (rpy[:, k] * 0.5 for k in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=1,
    )
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def gopro_quat_to_frd(v: np.ndarray) -> np.ndarray:
    """GoPro orientation quaternions as stored in CORI / IORI (N, 4) ``(w, X, Z, Y)`` of the
    GoPro XYZ frame -> (N, 4) ``[w, x, y, z]`` of the same rotation in jvslam's FRD body frame
    (``R_FRD_FROM_GOPRO R R_FRD_FROM_GOPRO^T``)."""
    R_g = _quat_to_rotmat(np.asarray(v, np.float64)[:, [0, 1, 3, 2]])
    return quat_from_rotmat_np(R_FRD_FROM_GOPRO @ R_g @ R_FRD_FROM_GOPRO.T)


def _quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(n, 4) w-first quaternions (normalised here) -> (n, 3, 3)."""
    q = np.asarray(q, np.float64).reshape(-1, 4)
    return quat_to_rotmat_np(q / np.linalg.norm(q, axis=1, keepdims=True))


@dataclass
class _Collected:
    device: str
    key: str
    name: str
    units: list[str]
    type_str: str
    values: list[np.ndarray] = field(default_factory=list)
    counts: list[int] = field(default_factory=list)
    props: list[dict[str, object]] = field(default_factory=list)
    rows: list[int] | None = None  # multi-row samples (SCEN, HUES, FACE): rows of each sample


def _collect(payloads: list[list[GpmfStream]]) -> dict[tuple[str, str, str], _Collected]:
    """Group per-payload streams by (device, key, name); counts[i] = samples in payload i.

    A key repeated inside one STRM (GoPro MAX ``SCEN`` / ``HUES``, ``FACE``) holds one time
    sample per KLV, each with several class rows: such a sample is one flattened row (padded
    with zeros to the widest) and ``rows`` records how many rows it had.
    """
    per: list[dict[tuple[str, str, str], list[GpmfStream]]] = []
    for streams in payloads:
        d: dict[tuple[str, str, str], list[GpmfStream]] = {}
        for s in streams:
            d.setdefault((s.device, s.key, s.name), []).append(s)
        per.append(d)
    multi = {k for d in per for k, v in d.items() if len(v) > 1}
    out: dict[tuple[str, str, str], _Collected] = {}
    for i, d in enumerate(per):
        for k, lst in d.items():
            s0 = lst[0]
            c = out.setdefault(k, _Collected(s0.device, s0.key, s0.name, s0.units, s0.type_str))
            while len(c.counts) < i:
                c.counts.append(0)
                c.props.append({})
            c.props.append(s0.props)
            if k in multi:
                if c.rows is None:
                    c.rows = []
                c.counts.append(len(lst))
                for s in lst:
                    c.values.append(s.values.reshape(1, -1))
                    c.rows.append(len(s.values))
            else:
                c.counts.append(len(s0.values))
                if len(s0.values):
                    c.values.append(s0.values)
    n = len(payloads)
    for c in out.values():
        while len(c.counts) < n:
            c.counts.append(0)
            c.props.append({})
        if c.rows is not None and c.values:
            w = max(v.shape[1] for v in c.values)
            c.values = [np.pad(v, ((0, 0), (0, w - v.shape[1]))) for v in c.values]
    return out


def _per_sample(c: _Collected, key: str, default: float) -> np.ndarray:
    """Broadcast a sticky per-payload scalar property (e.g. GPSF) to every sample."""
    vals = []
    last = default
    for cnt, p in zip(c.counts, c.props, strict=True):
        v = p.get(key)
        if isinstance(v, int | float):
            last = float(v)
        vals.append(np.full(cnt, last))
    return np.concatenate(vals) if vals else np.zeros(0)


def _clock_checks(
    groups: dict[tuple[str, str, str], _Collected],
    times: dict[tuple[str, str, str], np.ndarray],
    valid: np.ndarray,
) -> dict[str, dict[str, float]]:
    """Per stream: the fitted rate and, where every payload has an ``STMP`` (µs, time of the
    payload's first sample on the camera's own clock), the rate that STMP implies."""
    out: dict[str, dict[str, float]] = {}
    for k, c in groups.items():
        t = times[k]
        rate = float((len(t) - 1) / ((t[-1] - t[0]) * 1e-9)) if len(t) > 1 and t[-1] > t[0] else 0
        row: dict[str, float] = {"rate_hz": rate}
        cum = np.concatenate([[0], np.cumsum(c.counts)])[:-1]
        ok = np.array(
            [
                valid[i] and c.counts[i] > 0 and isinstance(c.props[i].get("STMP"), int | float)
                for i in range(len(c.counts))
            ]
        )
        seg = np.cumsum(np.concatenate([[0], ~valid[:-1]]))
        if ok.sum() >= 3:
            kk = cum[ok].astype(np.float64)
            st = np.array([float(c.props[i]["STMP"]) for i in np.flatnonzero(ok)]) * 1e3
            sg = seg[ok]
            num = den = 0.0
            for g in np.unique(sg):
                m = sg == g
                dk, dt = kk[m] - kk[m].mean(), st[m] - st[m].mean()
                num, den = num + float(dk @ dt), den + float(dk @ dk)
            if den > 0 and num > 0:
                row["stmp_rate_hz"] = 1e9 / (num / den)
        out[f"{c.device}/{c.key}"] = row
    return out


def _gpmf_to_dataset(
    payloads: list[list[GpmfStream]],
    start_ns: np.ndarray,
    dur_ns: np.ndarray,
    source: str,
    *,
    valid: np.ndarray | None = None,
    end_bound_ns: int | None = None,
    imu_rate: str = "gyro",
) -> Dataset:
    if imu_rate not in ("gyro", "accel"):
        raise ValueError(f"imu_rate must be 'gyro' or 'accel', got {imu_rate!r}")
    ds = Dataset(source=source)
    groups = _collect(payloads)
    valid = np.ones(len(payloads), bool) if valid is None else np.asarray(valid, bool)
    times: dict[tuple[str, str, str], np.ndarray] = {}
    n_neg = 0
    for k, c in groups.items():
        times[k] = stream_times_ns(
            np.array(c.counts), start_ns, dur_ns, valid=valid, end_bound_ns=end_bound_ns
        )
    clock = _clock_checks(groups, times, valid)
    for k, c in groups.items():
        neg = times[k] < 0  # the fitted clock can put the first sample a few ms before 0
        if neg.any():
            m = int(neg.sum())
            n_neg += m
            c.values = [np.concatenate(c.values)[m:]]
            if c.rows is not None:
                c.rows = c.rows[m:]
            times[k] = times[k][m:]
            cum = np.maximum(np.cumsum(c.counts) - m, 0)  # drop from the first payloads
            c.counts = list(np.diff(np.concatenate([[0], cum])))
    if n_neg:
        ds.warnings.append(
            f"{source}: dropped {n_neg} sample(s) whose fitted time is before the start of the file"
        )

    def get(key: str, device_pred=None) -> tuple[_Collected, np.ndarray, np.ndarray] | None:
        for k, c in groups.items():
            if c.key == key and (device_pred is None or device_pred(c.device)) and c.values:
                return c, times[k], np.concatenate(c.values)
        return None

    used: set[tuple[str, str, str]] = set()

    def mark(c: _Collected) -> None:
        used.add((c.device, c.key, c.name))

    def camera_xyz(c: _Collected, v: np.ndarray) -> np.ndarray:
        orin = next((p["ORIN"] for p in c.props if isinstance(p.get("ORIN"), str)), None)
        return apply_orin(v, orin or _default_orin(c.device))

    is_cam = lambda d: "karma" not in d.lower()  # noqa: E731
    acc, gyr = get("ACCL", is_cam), get("GYRO", is_cam)
    if acc is not None and gyr is not None:
        (ca, ta, va), (cg, tg, vg) = acc, gyr
        mark(ca)
        mark(cg)
        a = camera_xyz(ca, va) * _unit_factor(ca.units[0] if ca.units else "m/s^2")
        w = camera_xyz(cg, vg) * _unit_factor(cg.units[0] if cg.units else "rad/s")
        a, w = a @ R_FRD_FROM_GOPRO.T, w @ R_FRD_FROM_GOPRO.T
        temp = _per_sample(cg, "TMPC", np.nan)[-len(tg) :] if len(tg) else np.zeros(0)
        if len(ta) == len(tg) and np.max(np.abs(ta - tg)) < 1_000_000:
            t_imu = tg
            keep = np.ones(len(tg), bool)
        elif imu_rate == "gyro":  # HERO5 gyro ~400 Hz, accel ~200 Hz: rotation at full rate
            keep = (tg >= ta[0]) & (tg <= ta[-1])
            t_imu, w = tg[keep], w[keep]
            a_lo = a
            a = np.stack([np.interp(t_imu, ta, a_lo[:, k]) for k in range(3)], axis=1)
            ds.streams["accel_lowrate"] = Stream(
                "accel_lowrate", ta, {"accel": a_lo}, "/gopro/accel", "gopro_imu"
            )
            ds.warnings.append(
                f"{source}: gyro ({len(tg)} samples, {clock[f'{cg.device}/GYRO']['rate_hz']:.1f} "
                f"Hz) and accel ({len(ta)}, {clock[f'{ca.device}/ACCL']['rate_hz']:.1f} Hz) "
                "rates differ; 'imu' is at the gyro times with accel linearly interpolated "
                "(imu_rate='accel' for the other way), measured accel in 'accel_lowrate'"
            )
        else:
            t_imu, keep = ta, None
            w_hi = w
            w = np.stack([np.interp(ta, tg, w_hi[:, k]) for k in range(3)], axis=1)
            ds.streams["gyro_highrate"] = Stream(
                "gyro_highrate", tg, {"gyro": w_hi}, "/gopro/gyro", "gopro_imu"
            )
            ds.warnings.append(
                f"{source}: gyro ({len(tg)} samples) and accel ({len(ta)}) rates differ; 'imu' "
                "uses the accel times with gyro linearly interpolated (imu_rate='accel'), "
                "full-rate gyro in 'gyro_highrate'"
            )
        ds.streams["imu"] = Stream("imu", t_imu, {"accel": a, "gyro": w}, "/gopro/imu", "gopro_imu")
        if keep is not None and temp.size == len(tg) and np.all(np.isfinite(temp)):
            ds.streams["imu"].fields["temperature"] = temp[keep] + 273.15
    gps = get("GPS5", is_cam)
    gps9 = get("GPS9", is_cam) if gps is None else None
    if gps is not None or gps9 is not None:
        c, t, v = gps if gps is not None else gps9
        mark(c)
        if gps is not None:  # GPS5: lat, lon, alt, 2D speed, 3D speed; GPSF/GPSP per payload
            fix = _per_sample(c, "GPSF", 0)
            dop = _per_sample(c, "GPSP", 9999) / 100.0
        else:  # GPS9 (HERO11+): ..., days since 2000, s of day, DOP (scaled), fix per sample
            fix, dop = v[:, 8], v[:, 7]
        sig_h = np.maximum(dop, 0.5) * 2.0  # DOP x 2 m UERE (heuristic, see docs)
        cov = np.zeros((len(t), 3, 3))
        cov[:, 0, 0] = cov[:, 1, 1] = sig_h**2
        cov[:, 2, 2] = (1.5 * sig_h) ** 2
        ds.streams["gps"] = Stream(
            "gps",
            t,
            {
                "lat": np.radians(v[:, 0]),
                "lon": np.radians(v[:, 1]),
                "h": v[:, 2],
                "geoid_sep": np.zeros(len(t)),
                "pos_cov": cov,
                "fix": np.where(fix >= 2, 0, -1).astype(np.int64),
                "speed_2d": v[:, 3],
                "speed_3d": v[:, 4],
            },
            "/gopro/gps",
            "gps",
        )
        ds.warnings.append(
            f"{source}: GoPro {c.key} altitude is above the WGS84 ellipsoid; the "
            "geoid separation is not recorded (geoid_sep = 0)"
        )
    cori = get("CORI", is_cam)
    if cori is not None:
        c, t, v = cori
        mark(c)
        # CORI components are (w, X, Z, Y) of the GoPro XYZ frame (verified against the
        # integrated gyro, docs/importers.md); express the relative rotation in FRD.
        ds.streams["camera_orientation"] = Stream(
            "camera_orientation",
            t,
            {"q_ref_from_body": gopro_quat_to_frd(v)},
            "/gopro/cori",
            "gopro_imu",
        )
    grav = get("GRAV", is_cam)
    if grav is not None:
        c, t, v = grav
        mark(c)
        up_g = v[:, [0, 2, 1]]
        ds.streams["gravity_direction"] = Stream(
            "gravity_direction",
            t,
            {"up_body": up_g @ R_FRD_FROM_GOPRO.T},
            "/gopro/grav",
            "gopro_imu",
        )
    iori = get("IORI", is_cam)
    if iori is not None:
        c, t, v = iori
        mark(c)
        ds.streams["image_orientation"] = Stream(
            "image_orientation", t, {"q_raw": v}, "/gopro/iori", "gopro_imu"
        )
        # IORI = the stabilised image's orientation relative to the camera body: far from
        # identity means in-camera stabilisation rotated the frames against the gyro
        # (experiments/gopro_stabilization.py: on the MAX sample the video rotates 0.03 deg per
        # frame while the body turns 0.33; CORI x IORI predicts the video to 0.015 deg).
        qn = np.asarray(v, np.float64)
        qn = qn / np.maximum(np.linalg.norm(qn, axis=1, keepdims=True), 1e-12)
        ang = np.degrees(2.0 * np.arccos(np.clip(np.abs(qn[:, 0]), 0.0, 1.0)))
        if ang.size and np.median(ang) > 0.5:
            ds.warnings.append(
                f"{source}: the video is electronically stabilised (IORI image orientation "
                f"{np.median(ang):.1f} deg median, {np.max(ang):.1f} deg max from the camera "
                "body): its frames do not rotate with the gyro, so flight calibration and SLAM "
                "will not fit; record with stabilisation (HyperSmooth) off"
            )
    magn = get("MAGN", is_cam)
    if magn is not None:
        c, t, v = magn
        mark(c)
        f = _unit_factor(c.units[-1] if c.units else "uT")
        if v.shape[1] == 3:
            ds.streams["gopro_magn"] = Stream(
                "gopro_magn", t, {"field": v * f}, "/gopro/magn", "gopro_magn"
            )
            ds.warnings.append(
                f"{source}: MAGN kept as 'gopro_magn' in stored channel order "
                "(tesla): GoPro does not document its axes"
            )
        else:
            ds.streams["gopro_magn"] = Stream(
                "gopro_magn", t, {"raw": v}, "/gopro/magn", "gopro_magn"
            )
            ds.warnings.append(
                f"{source}: MAGN has {v.shape[1]} channels (|field| "
                f"~{np.linalg.norm(v[:, 1:], axis=1).mean():.0f} {c.units[-1:]})"
                ": not a calibrated geomagnetic reading, kept raw"
            )

    # --- Karma (or other flight controller) complex streams
    is_fc = lambda d: "karma" in d.lower()  # noqa: E731
    for key in ("ATTD", "LNED", "GPRI", "GLPI", "SIMU", "SCPR"):
        r = get(key, is_fc)
        if r is None:
            hit = next((c for c in groups.values() if c.key == key and is_fc(c.device)), None)
            if hit is not None:
                ds.warnings.append(f"{source}: {hit.device} {key} ({hit.name!r}) has no samples")
            continue
        c, t, v = r
        mark(c)
        fac = np.array([_unit_factor(u) for u in c.units]) if c.units else np.ones(v.shape[1])
        vs = v * fac
        t_dev = vs[:, 0]  # the drone's own clock (s), first field of every MAVLink struct
        if key == "ATTD":  # MAVLink ATTITUDE: time, roll, pitch, yaw, rollspeed...
            ds.streams["fc_attitude"] = Stream(
                "fc_attitude",
                t,
                {
                    "q_ned_from_body": _quat_from_euler(vs[:, 1:4]),
                    "rates": vs[:, 4:7],
                    "t_device_s": t_dev,
                },
                "/karma/attitude",
                "base_link",
            )
        elif key == "LNED":  # LOCAL_POSITION_NED: time, x, y, z, vx, vy, vz
            ds.streams["fc_position"] = Stream(
                "fc_position",
                t,
                {"p_ned": vs[:, 1:4], "t_device_s": t_dev},
                "/karma/local_position",
            )
            ds.streams["fc_velocity"] = Stream(
                "fc_velocity",
                t,
                {"v_ned": vs[:, 4:7], "t_device_s": t_dev},
                "/karma/local_velocity",
            )
        elif key == "GPRI":  # GPS_RAW_INT: time, lat, lon, alt(MSL), eph, epv, vel, cog, fix, sats
            # eph / epv are HDOP / VDOP x 100 in MAVLink's GPS_RAW_INT (dimensionless; Karma
            # declares "m" after MAVLink's old "cm (m*100)" wording). The chunk's 0.25 / 0.42
            # with 20 satellites are dilutions, not metres: sigma = max(DOP, 0.5) x 2 m, the
            # heuristic used for the camera's own GPS5 (docs/importers.md).
            hdop, vdop = vs[:, 4], vs[:, 5]
            cov = np.zeros((len(t), 3, 3))
            cov[:, 0, 0] = cov[:, 1, 1] = (np.maximum(hdop, 0.5) * 2.0) ** 2
            cov[:, 2, 2] = (np.maximum(vdop, 0.5) * 2.0) ** 2
            name = "gps" if "gps" not in ds.streams else "fc_gps"
            ds.streams[name] = Stream(
                name,
                t,
                {
                    "lat": vs[:, 1],
                    "lon": vs[:, 2],
                    "h": vs[:, 3],
                    "geoid_sep": np.zeros(len(t)),
                    "pos_cov": cov,
                    "fix": np.where(v[:, 8] >= 2, 0, -1).astype(np.int64),
                    "ground_speed": vs[:, 6],
                    "course": vs[:, 7],
                    "satellites": v[:, 9],
                    "hdop": hdop,
                    "vdop": vdop,
                    "t_device_s": t_dev,
                },
                "/karma/gps_raw",
                "gps",
            )
            ds.warnings.append(
                f"{source}: Karma GPS RAW altitude is MSL and the geoid "
                "separation is not recorded: h = alt_msl, geoid_sep = 0"
            )
        elif key == "GLPI":  # GLOBAL_POSITION_INT: time, lat, lon, alt, rel_alt, vx, vy, vz, hdg
            ds.streams["fc_global_position"] = Stream(
                "fc_global_position",
                t,
                {
                    "lat": vs[:, 1],
                    "lon": vs[:, 2],
                    "h_msl": vs[:, 3],
                    "relative_alt": vs[:, 4],
                    "v_ned": vs[:, 5:8],
                    "heading": vs[:, 8],
                    "t_device_s": t_dev,
                },
                "/karma/global_position",
            )
        elif key == "SIMU":  # SCALED_IMU: time, acc xyz (g), gyro xyz, mag xyz
            ds.streams["fc_imu"] = Stream(
                "fc_imu",
                t,
                {
                    "accel": vs[:, 1:4],
                    "gyro": vs[:, 4:7],
                    "mag_raw": v[:, 7:10],
                    "t_device_s": t_dev,
                },
                "/karma/scaled_imu",
                "base_link",
            )
            ds.warnings.append(
                f"{source}: Karma Scaled IMU magnetometer unit is declared "
                f"{c.units[7]!r} but |m| ~ {np.linalg.norm(v[:, 7:10], axis=1).mean():.2f}"
                ": kept as 'mag_raw' (declared units, no SI conversion)"
            )
        elif key == "SCPR":  # SCALED_PRESSURE: time, press_abs, press_diff, temperature
            ds.streams["baro"] = Stream(
                "baro",
                t,
                {"pressure": vs[:, 1], "temperature": v[:, 3] + 273.15, "t_device_s": t_dev},
                "/karma/scaled_pressure",
            )
    # --- everything else, generic, in the declared units (scaled, not SI-converted)
    for k, c in groups.items():
        if k in used or not c.values:
            continue
        dev = (
            re.sub(r"[^a-z0-9]+", " ", c.device.lower()).replace("gopro", "").split() or ["camera"]
        )[0]
        name = f"gpmf_{dev}_{c.key.lower()}"
        if name in ds.streams:
            continue
        fields = {"value": np.concatenate(c.values)}
        if c.rows is not None:
            fields["rows"] = np.asarray(c.rows, np.float64)
        ds.streams[name] = Stream(name, times[k], fields, f"/gpmf/{c.key}")
    off = [
        f"{k} {v['rate_hz']:.2f} Hz (STMP says {v['stmp_rate_hz']:.2f})"
        for k, v in clock.items()
        if "stmp_rate_hz" in v and abs(v["rate_hz"] / v["stmp_rate_hz"] - 1) > 0.01
    ]
    if off:
        ds.warnings.append(
            f"{source}: fitted sample clock differs from the streams' own STMP timestamps by "
            f"more than 1 %: {', '.join(off)}"
        )
    reference_from_first_fix(ds)
    # the drone's own clock (t_device_s) against the fitted camera clock: a check of the fit
    dev_clock = {}
    for name, st in ds.streams.items():
        if "t_device_s" in st.fields and len(st) >= 2 and np.ptp(st.t_ns) > 0:
            dev_clock[name] = float(np.polyfit(st.t_ns * 1e-9, st["t_device_s"], 1)[0])
            if len(st) >= 10 and abs(dev_clock[name] - 1) > 0.02:
                ds.warnings.append(
                    f"{source}: {name}: the device's own clock runs {dev_clock[name]:.4f} s per "
                    "fitted second: the telemetry clock fit (or the device clock) is off"
                )
    devices = sorted({c.device for c in groups.values()})
    ds.metadata["jvslam.import.gpmf"] = _json(
        {
            "devices": devices,
            "streams": {
                f"{c.device}/{c.key}": {
                    "name": c.name,
                    "units": c.units,
                    "type": c.type_str,
                    "samples": int(sum(c.counts)),
                    **clock.get(f"{c.device}/{c.key}", {}),
                }
                for c in groups.values()
            },
            "R_frd_from_gopro": R_FRD_FROM_GOPRO.tolist(),
            "device_clock_s_per_s": dev_clock,
        }
    )
    return ds


def _json(obj: object) -> str:
    import json

    return json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


def import_gpmf_raw(
    path: str | Path, payload_duration_s: float = 1.0, imu_rate: str = "gyro"
) -> Dataset:
    """Decode one raw GPMF payload file (a ``.raw``/``.bin`` chunk) into a Dataset.

    Without an MP4 there is no payload clock: the payload starts at its TICK (ms) when present,
    else 0, and lasts ``payload_duration_s``; samples are spread uniformly over it. A truncated
    or partly damaged chunk keeps the streams before the damage (counted warning).
    ``imu_rate``: as for :func:`import_gopro`.
    """
    path = Path(path)
    try:
        buf = path.read_bytes()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e})") from e
    problems: list[str] = []
    try:
        streams = parse_gpmf_payload(buf, str(path), problems)
    except DatasetError as e:
        raise DatasetError(f"{path}: not a GPMF payload ({e})") from None
    if not streams:
        extra = f" ({problems[0]})" if problems else ""
        raise DatasetError(f"{path}: no GPMF DEVC/STRM data found{extra}")
    ticks = [s.props["TICK"] for s in streams if isinstance(s.props.get("TICK"), float)]
    t0 = int(min(ticks) * 1e6) if ticks else 0
    ds = _gpmf_to_dataset(
        [streams],
        np.array([t0], np.int64),
        np.array([int(payload_duration_s * 1e9)], np.int64),
        str(path),
        imu_rate=imu_rate,
    )
    if problems:
        ds.warnings.append(
            f"{path}: {len(problems)} damaged part(s) of the GPMF chunk skipped, kept the "
            f"{len(streams)} stream(s) before/around them (first: {problems[0]})"
        )
    ds.warnings.append(
        f"{path}: raw GPMF chunk, sample times assume a {payload_duration_s} s payload"
    )
    return use_default_topics(ds)


def import_gopro(path: str | Path, frames: bool = True, imu_rate: str = "gyro") -> Dataset:
    """Import a GoPro MP4: GPMF telemetry (imu, gps, camera_orientation, ...) + video frames.

    Camera-as-body: ``imu`` is in the camera's FRD frame (x through the lens, y right,
    z down; see module docstring). Telemetry and frames share the MP4 media clock (t = 0 at the
    start of the file), so ``t_offset_cam_to_imu`` is only the sensor-vs-exposure latency.

    Args:
        path: the MP4.
        frames: also import the video frames.
        imu_rate: where gyro and accel rates differ (HERO5: ~400 / ~200 Hz), ``"gyro"`` puts
            ``imu`` at the gyro times with accel linearly interpolated (measured accel kept as
            ``accel_lowrate``); ``"accel"`` the other way (full-rate gyro in ``gyro_highrate``).

    A GPMF payload that cannot be decoded is skipped with a counted warning (its samples are
    missing; the clock fit restarts its intercept after it).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    payloads, start_ns, dur_ns = gpmd_payloads(path)
    decoded = []
    bad: list[str] = []
    valid = np.ones(len(payloads), bool)
    for i, p in enumerate(payloads):
        try:
            decoded.append(parse_gpmf_payload(p, f"{path} GPMF payload {i}"))
        except DatasetError as e:
            decoded.append([])
            valid[i] = False
            bad.append(str(e))
    if not valid.any():
        raise DatasetError(f"{path}: none of the {len(payloads)} GPMF payloads decodes ({bad[0]})")
    end_bound = None
    try:
        vids = [t for t in mp4_track_samples(path) if t.handler == "vide" and len(t.dts)]
        if vids:
            v = vids[0]
            end_bound = int((v.dts[-1] + v.durations[-1]) * 1_000_000_000 // v.timescale)
    except DatasetError:
        end_bound = None
    ds = _gpmf_to_dataset(
        decoded,
        start_ns,
        dur_ns,
        str(path),
        valid=valid,
        end_bound_ns=end_bound,
        imu_rate=imu_rate,
    )
    if bad:
        ds.warnings.insert(
            0,
            f"{path}: {len(bad)} of {len(payloads)} GPMF payloads damaged and skipped "
            f"(their ~{len(bad) * float(np.median(dur_ns)) * 1e-9:.1f} s of telemetry is "
            f"missing; first: {bad[0]})",
        )
    if frames:
        from ._video import video_image_stream

        try:
            cam, info = video_image_stream(path)
        except DatasetError as e:  # e.g. a codec OpenCV cannot decode: keep the telemetry
            ds.warnings.append(f"{path}: video frames not imported ({e})")
        else:
            ds.images["camera"] = cam
            ds.metadata["jvslam.import.video"] = _json(info.summary())
            ds.warnings.extend(info.warnings)
            _per_frame_check(ds, str(path))
    return use_default_topics(ds)


def _per_frame_check(ds: Dataset, source: str) -> None:
    """Streams sampled once per video frame (CORI, IORI, GRAV, SHUT on most cameras) check the
    fitted telemetry clock against the frame times: the largest offset goes into the metadata
    (``jvslam.import.gpmf`` -> ``per_frame_check``), a warning above 5 ms."""
    import json

    cam = ds.images["camera"]
    n_f = len(cam)
    out = {}
    for name, st in ds.streams.items():
        if n_f < 10 or abs(len(st) - n_f) > 1:
            continue
        n = min(len(st), n_f)
        d = (st.t_ns[:n] - cam.t_ns[:n]) * 1e-6
        out[name] = {"max_abs_ms": float(np.abs(d).max()), "first_ms": float(d[0])}
        out[name]["last_ms"] = float(d[-1])
    if not out:
        return
    meta = json.loads(ds.metadata.get("jvslam.import.gpmf", "{}"))
    meta["per_frame_check"] = out
    ds.metadata["jvslam.import.gpmf"] = _json(meta)
    worst = max(out, key=lambda k: out[k]["max_abs_ms"])
    if out[worst]["max_abs_ms"] > 5.0:
        w = out[worst]
        ds.warnings.append(
            f"{source}: per-frame stream {worst!r} drifts from the video frames "
            f"({w['first_ms']:+.1f} ms at the start, {w['last_ms']:+.1f} ms at the end): the "
            "telemetry clock fit is off"
        )
