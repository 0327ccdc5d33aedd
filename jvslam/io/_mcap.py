"""Read and write flights as MCAP files with standard ROS 2 messages (cdr + ros2msg schemas).

``read_mcap`` accepts a single ``.mcap`` file, a rosbag2 directory (``metadata.yaml`` + MCAP or
sqlite3 storage) or a ROS 1 ``.bag``; ``write_mcap`` writes a single MCAP file (chunked, zstd /
lz4 / uncompressed) or, with ``rosbag2_dir=True``, a rosbag2 directory that ``ros2 bag`` opens.

MCAP files are read with a streaming pass over the records (parsed here after the MCAP spec,
chunk by chunk, no summary needed), so a truncated or partly corrupt file yields every message
before the damage plus a warning saying where it stopped; schemas and channels are taken from
the summary section first when it is intact, so a damaged chunk loses only its own messages.
Messages are decoded with rosbags from the schemas stored in the file. Image payloads are not
kept in memory: each frame is located by (chunk offset, offset in the decompressed chunk) and
re-read on access through a small cache of decompressed chunks. Frames, policies and the topic
map: docs/io.md.
"""

from __future__ import annotations

import contextlib
import gc
import json
import struct
import threading
import warnings
import zlib
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

from . import _ros2
from ._dataset import CameraInfo, Dataset, DatasetError, ImageStream, Stream
from ._topics import DEFAULT_TOPICS, STREAM_TYPES, load_topic_map, normalize_msgtype, resolve_topics
from ._validate import clean_stream

__all__ = ["read_mcap", "write_mcap", "read_messages", "TopicMessages", "REFERENCE_LLA_KEY"]

REFERENCE_LLA_KEY = "jvslam.reference_lla"
UNMAPPED_KEY = "jvslam.read.unmapped_topics"
_IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_OP_CHUNK_INDEX, _OP_STATISTICS, _OP_METADATA, _OP_DATA_END = 0x08, 0x0B, 0x0C, 0x0F


# --------------------------------------------------------------------------- collection


@dataclass
class _Topic:
    """Raw messages of one topic, in file order."""

    topic: str
    msgtype: str
    schema_encoding: str
    schema_text: str
    message_encoding: str
    log_time: list[int] = field(default_factory=list)
    data: list[Any] = field(default_factory=list)  # bytes, or None where ``loc`` is used
    loc: list[tuple[int, int, int, int]] = field(default_factory=list)  # file, chunk, off, len
    head: list[Any] = field(default_factory=list)  # image topics: small decoded header tuples


@dataclass
class _Collected:
    source: str
    files: list[Path]
    topics: dict[str, _Topic]
    metadata: dict[str, str]
    warnings: list[str]


_DECODER_CACHE: dict[tuple[str, str, str, str], Callable[[Any], Any]] = {}


def _decoder(t: _Topic) -> Callable[[Any], Any]:
    """bytes -> rosbags message object, from the schema stored in the file."""
    key = (t.msgtype, t.schema_encoding, t.schema_text, t.message_encoding)
    if key in _DECODER_CACHE:
        return _DECODER_CACHE[key]
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    # rosbags names every parsed type pkg/msg/Name; service events (pkg/srv/X_Event) too.
    parts = t.msgtype.split("/")
    reg_name = f"{parts[0]}/msg/{parts[-1]}" if len(parts) == 3 else t.msgtype
    store = None
    if t.schema_encoding or t.schema_text.strip():
        try:
            store = get_typestore(Stores.EMPTY)
            if t.schema_encoding == "ros2idl":
                types = {}
                for part in t.schema_text.split("=" * 80 + "\n")[1:]:
                    _hdr, idl = part.split("\n", 1)
                    types.update(get_types_from_idl(idl))
                store.register(types)
            else:
                store.register(get_types_from_msg(_service_event_text(t), reg_name))
            if reg_name not in store.types:
                store = None
        except Exception:  # noqa: BLE001 - unparsable schema: fall back to built-in types
            store = None
    if store is None:
        if t.msgtype in _ros2.typestore().types:
            store, reg_name = _ros2.typestore(), t.msgtype
        else:
            raise DatasetError(
                f"topic {t.topic!r}: no usable schema for message type {t.msgtype!r}"
            )
    if t.message_encoding == "ros1":
        fn = _bind(store.deserialize_ros1, typename=reg_name)
    elif t.message_encoding in ("cdr", ""):
        fn = _bind(store.deserialize_cdr, typename=reg_name)
    else:
        raise DatasetError(
            f"topic {t.topic!r}: unsupported message encoding {t.message_encoding!r}"
        )
    _DECODER_CACHE[key] = fn
    return fn


_SERVICE_EVENT_INFO = """uint8 event_type
builtin_interfaces/Time stamp
char[16] client_gid
int64 sequence_number
"""


def _service_event_text(t: _Topic) -> str:
    """rosbag2 (Iron+) records service events with the .srv text as schema: expand it into the
    ``<srv>_Event`` message (service_msgs/ServiceEventInfo + bounded request/response)."""
    text = t.schema_text
    parts = t.msgtype.split("/")
    if not (len(parts) == 3 and parts[1] == "srv" and parts[2].endswith("_Event")):
        return text
    srv = parts[2][: -len("_Event")]
    base = text.split("=" * 80 + "\n")[0]
    if "\n---" not in "\n" + base:
        return text
    req, resp = ("\n" + base).split("\n---", 1)
    sep = "=" * 80 + "\n"
    pkg = parts[0]
    return (
        f"service_msgs/ServiceEventInfo info\n{pkg}/{srv}_Request[<=1] request\n"
        f"{pkg}/{srv}_Response[<=1] response\n"
        f"{sep}MSG: service_msgs/ServiceEventInfo\n{_SERVICE_EVENT_INFO}"
        f"{sep}MSG: {pkg}/{srv}_Request\n{req.strip()}\n"
        f"{sep}MSG: {pkg}/{srv}_Response\n{resp.strip()}\n"
    )


def _bind(f: Callable[..., Any], typename: str) -> Callable[[Any], Any]:
    return lambda data: f(data, typename)


def _image_head(msgtype: str, msg: Any, log_time: int) -> tuple:
    """(t_ns, frame_id, fmt/encoding, width, height, step, nbytes, is_bigendian)."""
    t = _ros2.stamp_to_ns(msg.header.stamp) or log_time
    if msgtype == "sensor_msgs/msg/CompressedImage":
        return (t, msg.header.frame_id, str(msg.format), 0, 0, 0, len(msg.data), 0)
    return (
        t,
        msg.header.frame_id,
        str(msg.encoding),
        int(msg.width),
        int(msg.height),
        int(msg.step),
        len(msg.data),
        int(msg.is_bigendian),
    )


class _Accumulator:
    """Receives channels and messages from a source and stores them per topic."""

    def __init__(self, lazy_images: bool) -> None:
        self.lazy_images = lazy_images
        self.topics: dict[str, _Topic] = {}
        self.channels: dict[tuple[int, int], _Topic | None] = {}
        self.count = 0
        self.dropped_unknown = 0  # messages whose channel was never defined
        self.warnings: list[str] = []

    def add_channel(
        self,
        file_idx: int,
        cid: int,
        topic: str,
        msgtype: str,
        schema_encoding: str,
        schema_text: str,
        message_encoding: str,
    ) -> None:
        msgtype = normalize_msgtype(msgtype)
        t = self.topics.get(topic)
        if t is None:
            t = _Topic(topic, msgtype, schema_encoding, schema_text, message_encoding)
            self.topics[topic] = t
        elif t.msgtype != msgtype:
            self.warnings.append(
                f"topic {topic!r} carries both {t.msgtype} and {msgtype}; the latter is skipped"
            )
            self.channels[(file_idx, cid)] = None
            return
        self.channels[(file_idx, cid)] = t

    def add_message(
        self,
        file_idx: int,
        cid: int,
        log_time: int,
        data: Any,
        loc: tuple[int, int, int, int] | None,
    ) -> None:
        t = self.channels.get((file_idx, cid), False)
        if t is False:
            self.dropped_unknown += 1
            return
        if t is None:  # a channel skipped on purpose (no schema, type clash): warned already
            return
        self.count += 1
        t.log_time.append(log_time)
        if self.lazy_images and t.msgtype in _IMAGE_TYPES:
            # Keep only a small header; the payload is re-read from the file via ``loc``
            # (kept in memory only where there is no offset: ROS 1 / sqlite3 / salvaged chunk).
            raw = bytes(data)
            try:
                head = _image_head(t.msgtype, _decoder(t)(raw), log_time)
            except Exception as e:  # noqa: BLE001 - reported per message when the stream is built
                head = e
            t.head.append(head)
            t.loc.append(loc if loc is not None else (-1, -1, -1, -1))
            t.data.append(None if loc is not None else raw)
        else:
            t.data.append(bytes(data))


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise DatasetError(f"unsupported MCAP chunk compression {compression!r}")


def _read_chunk_at(path: Path, offset: int) -> bytes:
    """Decompressed records of the chunk whose record starts at byte ``offset``."""
    with open(path, "rb") as f:
        f.seek(offset)
        head = f.read(9)
        if len(head) < 9 or head[0] != _OP_CHUNK:
            raise DatasetError(f"{path}: no chunk record at byte {offset} (file changed?)")
        (length,) = struct.unpack_from("<Q", head, 1)
        rec = f.read(length)
    _t0, _t1, usize, crc, clen = struct.unpack_from("<QQQII", rec, 0)
    comp = rec[32 : 32 + clen].decode()
    (dlen,) = struct.unpack_from("<Q", rec, 32 + clen)
    data = rec[40 + clen : 40 + clen + dlen]
    out = _decompress(comp, data, usize)
    if crc and zlib.crc32(out) != crc:
        raise DatasetError(f"{path}: chunk at byte {offset} fails its CRC check")
    return out


class _Rec:
    """Little-endian MCAP record-body reader (spec: mcap.dev/spec); raises ValueError on
    overruns, so a damaged record is an error, never an IndexError deep inside."""

    __slots__ = ("b", "p")

    def __init__(self, b: bytes | memoryview, p: int = 0) -> None:
        self.b, self.p = b, p

    def _take(self, n: int) -> bytes | memoryview:
        if n < 0 or self.p + n > len(self.b):
            raise ValueError(f"field of {n} bytes overruns its record")
        out = self.b[self.p : self.p + n]
        self.p += n
        return out

    def u16(self) -> int:
        return struct.unpack("<H", self._take(2))[0]

    def u32(self) -> int:
        return struct.unpack("<I", self._take(4))[0]

    def u64(self) -> int:
        return struct.unpack("<Q", self._take(8))[0]

    def string(self) -> str:
        return bytes(self._take(self.u32())).decode("utf-8")

    def bytes32(self) -> bytes:
        return bytes(self._take(self.u32()))

    def str_map(self) -> dict[str, str]:
        end = self.u32() + self.p
        out = {}
        while self.p < end:
            k = self.string()
            out[k] = self.string()
        if self.p != end:
            raise ValueError("map overruns its length")
        return out


def _parse_schema(body: bytes | memoryview) -> tuple[int, str, str, bytes]:
    r = _Rec(body)
    return r.u16(), r.string(), r.string(), r.bytes32()


def _parse_channel(body: bytes | memoryview) -> tuple[int, int, str, str]:
    """(channel id, schema id, topic, message encoding); the metadata map is not needed."""
    r = _Rec(body)
    cid, sid = r.u16(), r.u16()
    return cid, sid, r.string(), r.string()


def _read_summary(f: Any, size: int) -> tuple[Any, ...] | None:
    """(schemas, channels, per-channel message counts, chunk start offsets) from the summary
    section, or None when the file has no (intact) footer / summary. Checked with the footer's
    summary CRC."""
    foot = 9 + 20
    if size < 8 + foot + 8:
        return None
    f.seek(size - 8 - foot)
    tail = f.read(foot + 8)
    if tail[-8:] != _MAGIC or tail[0] != _OP_FOOTER:
        return None
    summary_start, offset_start, crc = struct.unpack_from("<QQI", tail, 9)
    footer_at = size - 8 - foot
    if summary_start == 0 or not 8 <= summary_start <= footer_at:
        return None
    end = offset_start if 8 <= summary_start <= offset_start <= footer_at else footer_at
    f.seek(summary_start)
    buf = f.read(footer_at - summary_start)
    if crc and zlib.crc32(tail[:25], zlib.crc32(buf)) != crc:
        return None
    schemas: dict[int, tuple[str, str, str]] = {}
    channels: list[tuple[int, int, str, str]] = []
    counts: dict[int, int] = {}
    chunk_starts: list[int] = []
    pos, n = 0, end - summary_start
    try:
        while pos + 9 <= n:
            op, ln = struct.unpack_from("<BQ", buf, pos)
            body = memoryview(buf)[pos + 9 : pos + 9 + ln]
            if pos + 9 + ln > n:
                return None
            if op == _OP_SCHEMA:
                sid, name, enc, data = _parse_schema(body)
                schemas[sid] = (name, enc, data.decode("utf-8", "replace"))
            elif op == _OP_CHANNEL:
                channels.append(_parse_channel(body))
            elif op == _OP_CHUNK_INDEX:
                chunk_starts.append(struct.unpack_from("<Q", body, 16)[0])
            elif op == _OP_STATISTICS:
                r = _Rec(body, 8 + 2 + 4 + 4 + 4 + 4 + 8 + 8)
                stop = r.u32() + r.p
                while r.p < stop:
                    cid = r.u16()
                    counts[cid] = r.u64()
            pos += 9 + ln
    except (ValueError, UnicodeDecodeError, struct.error):
        return None
    return schemas, channels, counts, sorted(chunk_starts)


def _scan_mcap(path: Path, file_idx: int, acc: _Accumulator, metadata: dict[str, str]) -> None:
    """Stream every record of one MCAP file into ``acc``; damage -> warning, keep what was read.

    The file is parsed here (MCAP spec, no private API of the ``mcap`` package). Schemas and
    channels come from the summary section when it is intact (writers put each one only into
    the first chunk that uses it, so one damaged chunk would otherwise orphan every later
    message of its topics), then from the records met while streaming. Messages whose channel
    is unknown are counted and reported.
    """
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed in the finally below
    except OSError as e:
        raise DatasetError(f"{path}: cannot open ({e.strerror})") from None
    try:
        _scan_mcap_file(path, f, file_idx, acc, metadata)
    finally:
        f.close()


def _scan_mcap_file(
    path: Path, f: Any, file_idx: int, acc: _Accumulator, metadata: dict[str, str]
) -> None:
    magic = f.read(8)
    if magic != _MAGIC:
        raise DatasetError(
            f"{path}: not an MCAP file (starts with {magic[:8]!r}, expected MCAP magic)"
        )
    f.seek(0, 2)
    size = f.tell()
    schemas: dict[int, tuple[str, str, str]] = {}
    n_before = acc.count
    dropped_before = acc.dropped_unknown

    def on_schema(sid: int, name: str, enc: str, data: bytes) -> None:
        schemas.setdefault(sid, (name, enc, data.decode("utf-8", "replace")))

    def on_channel(cid: int, topic: str, msg_enc: str, sid: int) -> None:
        if (file_idx, cid) in acc.channels:
            return
        name, enc, text = schemas.get(sid, ("", "", ""))
        if not name:
            acc.warnings.append(f"{path}: channel {topic!r} has no schema; skipped")
            acc.channels[(file_idx, cid)] = None
            return
        acc.add_channel(file_idx, cid, topic, name, enc, text, msg_enc)

    expected: dict[int, int] = {}
    summary = None
    try:
        summary = _read_summary(f, size)
    except (OSError, ValueError, struct.error):
        summary = None
    chunk_starts: list[int] = []
    if summary is not None:
        s_schemas, s_channels, expected, chunk_starts = summary
        for sid, v in s_schemas.items():
            schemas.setdefault(sid, v)
        for cid, sid, topic, enc in s_channels:
            on_channel(cid, topic, enc, sid)

    def inner(buf: bytes, chunk_start: int, salvage: bool = False) -> int:
        """Records of a decompressed chunk. ``salvage``: the chunk is cut off; stop quietly at
        the first incomplete record and keep payloads in memory (the chunk cannot be re-read)."""
        pos, n, count = 0, len(buf), 0
        mv = memoryview(buf)
        while pos + 9 <= n:
            op, ln = struct.unpack_from("<BQ", buf, pos)
            pos += 9
            end = pos + ln
            if end > n:
                if salvage:
                    break
                raise DatasetError(f"record overruns its chunk at byte {chunk_start}")
            if op == _OP_MESSAGE:
                if ln < 22:
                    raise DatasetError(f"message record of {ln} bytes")
                cid, _seq, lt, _pt = struct.unpack_from("<HIQQ", buf, pos)
                acc.add_message(
                    file_idx,
                    cid,
                    lt,
                    mv[pos + 22 : end],
                    None if salvage else (file_idx, chunk_start, pos + 22, end - pos - 22),
                )
                count += 1
            elif op == _OP_SCHEMA:
                on_schema(*_parse_schema(mv[pos:end]))
            elif op == _OP_CHANNEL:
                cid, sid, topic, enc = _parse_channel(mv[pos:end])
                on_channel(cid, topic, enc, sid)
            pos = end
        return count

    last_ok = 8
    pos = 8
    in_summary = False
    ended = False
    resumed: list[str] = []
    f.seek(8)
    while True:
        try:
            while True:
                head = f.read(9)
                if not head or (in_summary and len(head) < 9):
                    break
                if len(head) < 9:
                    raise EOFError(f"record header cut off at byte {pos}")
                op, ln = struct.unpack("<BQ", head)
                if op == 0:
                    raise DatasetError(f"invalid record opcode 0 at byte {pos}")
                if ln > size - pos - 9:
                    if in_summary:  # a cut-off summary: every message was read already
                        break
                    raise EOFError(f"record at byte {pos} needs {ln} bytes, {size - pos - 9} left")
                body = f.read(ln)
                start, pos = pos, pos + 9 + ln
                if op == _OP_FOOTER:
                    ended = True
                    break
                if in_summary:  # schemas/channels only (already taken when the footer is intact)
                    try:
                        if op == _OP_SCHEMA:
                            on_schema(*_parse_schema(body))
                        elif op == _OP_CHANNEL:
                            cid, sid, topic, enc = _parse_channel(body)
                            on_channel(cid, topic, enc, sid)
                    except (ValueError, UnicodeDecodeError, struct.error):
                        break  # channels without messages are listed there; not essential
                    last_ok = pos
                    continue
                if op == _OP_CHUNK:
                    try:
                        r = _Rec(body)
                        r.u64(), r.u64()
                        usize, ucrc = r.u64(), r.u32()
                        comp = r.string()
                        dlen = r.u64()
                        if r.p + dlen != len(body):
                            raise ValueError("records length does not match the chunk length")
                        buf = _decompress(comp, bytes(body[r.p :]), usize)
                        if len(buf) != usize:
                            raise ValueError(f"{len(buf)} bytes decompressed, header says {usize}")
                        if ucrc and zlib.crc32(buf) != ucrc:
                            raise DatasetError("CRC mismatch")
                    except Exception as e:  # noqa: BLE001 - a damaged chunk is skipped, not fatal
                        acc.warnings.append(
                            f"{path}: chunk at byte {start} is corrupt ({e}); its messages skipped"
                        )
                        # a damaged length field would put ``pos`` inside the data: go on at
                        # the next chunk the summary's chunk index lists
                        nxt = next((c for c in chunk_starts if c > start), None)
                        if nxt is not None and nxt != pos:
                            pos = nxt
                            f.seek(nxt)
                        last_ok = pos
                        continue
                    try:
                        inner(buf, start)
                    except (DatasetError, struct.error, ValueError, UnicodeDecodeError) as e:
                        acc.warnings.append(
                            f"{path}: chunk at byte {start} has damaged records ({e}); "
                            "the rest of it skipped"
                        )
                elif op == _OP_MESSAGE:
                    if ln < 22:
                        raise DatasetError(f"message record of {ln} bytes at byte {start}")
                    cid, _seq, lt, _pt = struct.unpack_from("<HIQQ", body, 0)
                    acc.add_message(
                        file_idx, cid, lt, body[22:], (file_idx, -1, start + 31, ln - 22)
                    )
                elif op == _OP_SCHEMA:
                    on_schema(*_parse_schema(body))
                elif op == _OP_CHANNEL:
                    cid, sid, topic, enc = _parse_channel(body)
                    on_channel(cid, topic, enc, sid)
                elif op == _OP_METADATA:
                    r = _Rec(body)
                    name = r.string()
                    _merge_metadata(name, r.str_map(), metadata)
                elif op == _OP_DATA_END:
                    in_summary = True
                last_ok = pos
            if not ended and not in_summary:
                raise EOFError("file ends without a data-end record")
            break
        except (
            DatasetError,
            struct.error,
            EOFError,
            ValueError,
            UnicodeDecodeError,
            MemoryError,
            OverflowError,
        ) as e:
            nxt = next((c for c in chunk_starts if c > last_ok), None) if not in_summary else None
            if nxt is not None:  # the summary's chunk index says where the next chunk starts
                resumed.append(f"{last_ok} -> {nxt} ({type(e).__name__}: {e})")
                pos = last_ok = nxt
                f.seek(nxt)
                continue
            salvaged = 0
            if not in_summary:
                try:
                    salvaged = _salvage_chunk(path, last_ok, inner)
                except Exception:  # noqa: BLE001 - salvage is best effort
                    salvaged = 0
            kept = acc.count - n_before
            extra = f", {salvaged} of them from the cut-off chunk" if salvaged else ""
            acc.warnings.append(
                f"{path}: file is truncated or corrupt after byte {last_ok} "
                f"({type(e).__name__}: {str(e) or 'unexpected end of file'}); kept the {kept} "
                "message(s) "
                f"before it{extra}"
            )
        break
    if resumed:
        acc.warnings.append(
            f"{path}: damaged record framing; skipped to the next chunk listed in the "
            f"summary's chunk index {len(resumed)} time(s) (bytes {'; '.join(resumed[:3])})"
        )
    dropped = acc.dropped_unknown - dropped_before
    if dropped:
        acc.warnings.append(
            f"{path}: {dropped} message(s) dropped: their channel's definition was not found "
            "(it was in a damaged part of the file and the summary section is unreadable)"
        )
    total = sum(expected.values())
    kept = acc.count - n_before
    if total and kept + dropped < total:
        acc.warnings.append(
            f"{path}: read {kept} of the {total} messages the file's statistics record lists "
            f"({total - kept} lost to damage)"
        )


def _salvage_chunk(path: Path, offset: int, inner: Callable[..., int]) -> int:
    """Messages of a chunk record cut off at the end of the file (a crashed recording).

    Uncompressed chunks (rosbag2's default) give every complete record; zstd / lz4 give what
    their streaming decompressors can produce from the frames present.
    """
    with open(path, "rb") as f:
        f.seek(offset)
        rec = f.read()
    if len(rec) < 9 + 32 or rec[0] != _OP_CHUNK:
        return 0
    _t0, _t1, _usize, _crc, clen = struct.unpack_from("<QQQII", rec, 9)
    comp = rec[41 : 41 + clen].decode("utf-8", "replace")
    data = rec[41 + clen + 8 :]
    if comp == "":
        buf = data
    elif comp == "zstd":
        import zstandard

        try:
            buf = zstandard.ZstdDecompressor().decompressobj().decompress(data)
        except zstandard.ZstdError:
            return 0
    elif comp == "lz4":
        import lz4.frame

        try:
            buf = lz4.frame.LZ4FrameDecompressor().decompress(data)
        except RuntimeError:
            return 0
    else:
        return 0
    return inner(buf, offset, salvage=True)


def _merge_metadata(name: str, md: dict[str, str], out: dict[str, str]) -> None:
    if name == "jvslam":
        out.update(md)
    elif name == "rosbag2" and "serialized_metadata" in md:
        _merge_rosbag2_yaml(md["serialized_metadata"], out)
    else:
        for k, v in md.items():
            out[f"mcap.{name}.{k}"] = v


def _merge_rosbag2_yaml(text: str, out: dict[str, str]) -> dict[str, Any]:
    from ruamel.yaml import YAML

    try:
        y = YAML(typ="safe").load(text) or {}
    except Exception:  # noqa: BLE001 - metadata is optional
        return {}
    if not isinstance(y, dict):
        return {}
    info = y.get("rosbag2_bagfile_information", y)
    if not isinstance(info, dict):
        return {}
    custom = info.get("custom_data") or {}
    if not isinstance(custom, dict):
        custom = {}
    for k, v in custom.items():
        out[str(k)] = str(v)
    if info.get("ros_distro"):
        out.setdefault("rosbag2.ros_distro", str(info["ros_distro"]))
    return info


def _salvage_ros1(path: Path, acc: _Accumulator, why: str) -> None:
    """Read a ROS 1 bag without its index: records in file order, chunk by chunk, up to the
    first damage (an interrupted ``rosbag record`` leaves exactly that: no index, a cut-off
    last chunk). Uses rosbags' record pieces (``Header``, the chunk decompressors)."""
    from rosbags.rosbag1.reader import Header, RecordType, decompressors

    n_before = acc.count
    chunks = 0
    stop = ""
    conns: set[int] = set()

    def add_conn(hdr: Any, data: bytes) -> None:
        cid = hdr.get_uint32("conn")
        if cid in conns:
            return
        d = Header.read(BytesIO(struct.pack("<I", len(data)) + data))
        acc.add_channel(
            0,
            cid,
            hdr.get_string("topic"),
            d.get_string("type"),
            "ros2msg",
            d.get_string("message_definition"),
            "ros1",
        )
        conns.add(cid)

    def records(src: BytesIO, n: int, partial: bool) -> None:
        """Connection and message records of a (decompressed) chunk."""
        while src.tell() < n:
            at = src.tell()
            try:
                hdr = Header.read(src)
                (ln,) = struct.unpack("<I", src.read(4))
                data = src.read(ln)
                if len(data) != ln:
                    raise EOFError
            except Exception:  # noqa: BLE001 - cut-off record
                if partial:
                    return
                raise DatasetError(f"damaged record at byte {at} of a chunk") from None
            op = hdr.get_uint8("op")
            if op == RecordType.CONNECTION:
                add_conn(hdr, data)
            elif op == RecordType.MSGDATA:
                acc.add_message(0, hdr.get_uint32("conn"), hdr.get_time("time"), data, None)

    with open(path, "rb") as f:
        f.readline()  # magic
        pos = f.tell()
        try:
            hdr = Header.read(f, RecordType.BAGHEADER)
            f.seek(struct.unpack("<I", f.read(4))[0], 1)  # the header's padding
            while True:
                pos = f.tell()
                head = f.read(4)
                if not head:
                    break
                f.seek(pos)
                hdr = Header.read(f)
                (ln,) = struct.unpack("<I", f.read(4))
                data = f.read(ln)
                op = hdr.get_uint8("op")
                if op == RecordType.CHUNK:
                    comp = hdr.get_string("compression")
                    if len(data) != ln:  # a chunk cut off by the end of the file
                        if comp == "none":
                            records(BytesIO(data), len(data), partial=True)
                            stop = f"cut-off chunk at byte {pos}, its complete records kept"
                        else:
                            stop = f"cut-off {comp} chunk at byte {pos} skipped"
                        break
                    raw = decompressors[comp](data)
                    records(BytesIO(raw), len(raw), partial=False)
                    chunks += 1
                elif len(data) != ln:
                    stop = f"record cut off at byte {pos}"
                    break
                elif op == RecordType.CONNECTION:
                    add_conn(hdr, data)
                elif op == RecordType.MSGDATA:
                    acc.add_message(0, hdr.get_uint32("conn"), hdr.get_time("time"), data, None)
        except Exception as e:  # noqa: BLE001 - stop at the damage, keep what was read
            stop = f"damaged record at byte {pos} ({type(e).__name__}: {e})"
    n = acc.count - n_before
    acc.warnings.append(
        f"{path}: ROS 1 bag index unusable ({why}); read the records in file order instead: "
        f"recovered {n} message(s) on {len(conns)} connection(s) from {chunks} complete "
        f"chunk(s)" + (f"; stopped at a {stop}" if stop else "")
    )
    if not conns:
        raise DatasetError(
            f"{path}: ROS 1 bag index unusable ({why}) and no connection record found before "
            f"the damage" + (f" ({stop})" if stop else "")
        )


def _scan_rosbags(path: Path, acc: _Accumulator, metadata: dict[str, str], ros1: bool) -> None:
    """ROS 1 bags and sqlite3 rosbag2 via rosbags' readers (messages kept in memory)."""
    try:
        if ros1:
            from rosbags.rosbag1 import Reader
        else:
            from rosbags.rosbag2 import Reader
        reader = Reader(path)
        reader.open()
    except Exception as e:  # noqa: BLE001 - library error -> DatasetError naming the file
        if ros1 and not isinstance(e, PermissionError | FileNotFoundError):
            _salvage_ros1(path, acc, str(e).rstrip("."))
            return
        kind = "ROS 1 bag" if ros1 else "rosbag2"
        raise DatasetError(f"{path}: cannot open as {kind}: {e}") from None
    try:
        for c in reader.connections:
            fmt = "ros2idl" if str(c.msgdef.format).endswith("IDL") else "ros2msg"
            acc.add_channel(
                0, c.id, c.topic, c.msgtype, fmt, c.msgdef.data, "ros1" if ros1 else "cdr"
            )
        n_before = acc.count
        try:
            for c, t, raw in reader.messages():
                acc.add_message(0, c.id, int(t), raw, None)
        except Exception as e:  # noqa: BLE001
            acc.warnings.append(
                f"{path}: stopped reading at a damaged record ({type(e).__name__}: {e}); kept "
                f"{acc.count - n_before} message(s)"
            )
    finally:
        reader.close()


#: Files of one folder (no rosbag2 metadata.yaml) are read as one recording only when every
#: gap between their time spans is at most this long.
MAX_SPLIT_GAP_NS = 60_000_000_000


def _check_one_recording(folder: Path, spans: list[tuple[str, int, int]]) -> None:
    """A folder of MCAPs without metadata.yaml is merged only if the files are pieces of one
    recording (their spans chain with gaps <= MAX_SPLIT_GAP_NS); else DatasetError."""
    if len(spans) < 2:
        return
    sp = sorted(spans, key=lambda x: x[1])
    end = sp[0][2]
    gaps = []
    for name, a, b in sp[1:]:
        if a - end > MAX_SPLIT_GAP_NS:
            gaps.append((name, (a - end) * 1e-9))
        end = max(end, b)
    if not gaps:
        return
    total = (max(x[2] for x in sp) - sp[0][1]) * 1e-9
    years = f" ({total / 3.15576e7:.1f} years)" if total > 3.15576e7 else ""
    listing = "; ".join(f"{n}: {a * 1e-9:.3f} .. {b * 1e-9:.3f} s" for n, a, b in sp[:8])
    raise DatasetError(
        f"{folder}: the {len(sp)} MCAP files in this folder are not one recording: merged they "
        f"would span {total:.0f} s{years}, with a gap of {gaps[0][1]:.0f} s before "
        f"{gaps[0][0]} (times: {listing}); read one file at a time (jvslam info FILE), or put "
        "the pieces of one bag in a rosbag2 folder with its metadata.yaml"
    )


def _collect(path: str | Path, lazy_images: bool) -> _Collected:
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file or directory")
    acc = _Accumulator(lazy_images)
    metadata: dict[str, str] = {}
    files: list[Path] = []
    if p.is_dir():
        meta = p / "metadata.yaml"
        info: dict[str, Any] = {}
        if meta.exists():
            info = _merge_rosbag2_yaml(meta.read_text(), metadata)
        storage = str(info.get("storage_identifier", ""))
        rel = info.get("relative_file_paths") or []
        files = [p / r for r in rel] if rel else sorted(p.glob("*.mcap")) or sorted(p.glob("*.db3"))
        if not files:
            raise DatasetError(f"{p}: directory has no metadata.yaml and no .mcap/.db3 files")
        if storage == "sqlite3" or files[0].suffix == ".db3":
            _scan_rosbags(p, acc, metadata, ros1=False)
        else:
            if info.get("compression_mode") == "FILE":
                raise DatasetError(f"{p}: file-compressed rosbag2 bags are not supported")
            spans = []
            for i, f in enumerate(files):
                if not f.exists():
                    acc.warnings.append(f"{p}: listed file {f.name} is missing")
                    continue
                before = {k: len(t.log_time) for k, t in acc.topics.items()}
                _scan_mcap(f, i, acc, metadata)
                new = [t.log_time[before.get(k, 0) :] for k, t in acc.topics.items()]
                new = [x for x in new if x]
                if new:
                    spans.append((f.name, min(min(x) for x in new), max(max(x) for x in new)))
            if not meta.exists():
                _check_one_recording(p, spans)
    else:
        files = [p]
        with open(p, "rb") as fh:
            magic = fh.read(13)
        if magic.startswith(b"#ROSBAG V2.0"):
            _scan_rosbags(p, acc, metadata, ros1=True)
        else:
            _scan_mcap(p, 0, acc, metadata)
    return _Collected(str(p), files, acc.topics, metadata, acc.warnings)


# --------------------------------------------------------------------------- generic reading


@dataclass
class TopicMessages:
    """Every message of one topic, decoded (rosbags message objects), in file order."""

    topic: str
    msgtype: str
    log_time_ns: np.ndarray
    messages: list[Any]


def read_messages(
    path: str | Path, topics: Sequence[str] | None = None
) -> dict[str, TopicMessages]:
    """Decode every message of any ROS 2 / ROS 1 type into a per-topic table.

    Types are taken from the schemas stored in the file, so custom and test message types
    work. Damage handling is as in ``read_mcap`` (warnings via ``warnings.warn``).
    """
    with _gc_paused():
        col = _collect(path, lazy_images=False)
    out: dict[str, TopicMessages] = {}
    for name, t in col.topics.items():
        if topics is not None and name not in topics:
            continue
        dec = _decoder(t)
        msgs = []
        for i, d in enumerate(t.data):
            try:
                msgs.append(dec(d))
            except Exception as e:  # noqa: BLE001
                raise DatasetError(
                    f"{col.source}: topic {name!r} message {i}: cannot decode as {t.msgtype}: {e}"
                ) from None
        out[name] = TopicMessages(name, t.msgtype, np.asarray(t.log_time, np.int64), msgs)
    _emit_warnings(col.source, col.warnings)
    return out


def _emit_warnings(source: str, lines: list[str]) -> None:
    if lines:
        head = "; ".join(lines[:3]) + (f"; ... ({len(lines)} in all)" if len(lines) > 3 else "")
        warnings.warn(f"{source}: {len(lines)} problem(s) while reading: {head}", stacklevel=3)


# --------------------------------------------------------------------------- images


class _ChunkCache:
    """A few decompressed chunks, shared by every frame loader of one read (thread-safe)."""

    def __init__(self, files: list[Path], size: int = 4) -> None:
        self.files = files
        self.size = size
        self._lru: OrderedDict[tuple[int, int], bytes] = OrderedDict()
        self._lock = threading.Lock()

    def payload(self, loc: tuple[int, int, int, int]) -> bytes:
        fi, chunk, off, n = (int(x) for x in loc)
        if chunk < 0:
            with open(self.files[fi], "rb") as f:
                f.seek(off)
                return f.read(n)
        key = (fi, chunk)
        with self._lock:
            buf = self._lru.get(key)
            if buf is not None:
                self._lru.move_to_end(key)
        if buf is None:
            buf = _read_chunk_at(self.files[fi], chunk)
            with self._lock:
                self._lru[key] = buf
                while len(self._lru) > self.size:
                    self._lru.popitem(last=False)
        return buf[off : off + n]


class _FrameLoader:
    """index -> RGB frame, re-reading the message from the file (or from memory)."""

    def __init__(self, source: str, topic: _Topic, cache: _ChunkCache, index: np.ndarray) -> None:
        self.source = source
        self.t = topic
        self.cache = cache
        self.index = index  # output frame -> original message index
        self.decode = _decoder(topic)

    def message(self, i: int) -> Any:
        j = int(self.index[i])
        data = self.t.data[j]
        if data is None:
            data = self.cache.payload(self.t.loc[j])
        try:
            return self.decode(data)
        except Exception as e:  # noqa: BLE001
            raise DatasetError(
                f"{self.source}: topic {self.t.topic!r} message {j}: cannot decode: {e}"
            ) from None

    def compressed(self, i: int) -> tuple[str, bytes] | None:
        """('jpeg'|'png', payload) for compressed frames, None for raw ones."""
        if self.t.msgtype != "sensor_msgs/msg/CompressedImage":
            return None
        m = self.message(i)
        return _ros2.compressed_format_name(m.format), np.asarray(m.data, np.uint8).tobytes()

    def __call__(self, i: int) -> np.ndarray:
        m = self.message(i)
        where = f"{self.source}: topic {self.t.topic!r} message {int(self.index[i])}"
        if self.t.msgtype == "sensor_msgs/msg/CompressedImage":
            return _ros2.decode_compressed(np.asarray(m.data, np.uint8), m.format, where)
        return _ros2.decode_raw(m, where)


class _EagerLoader:
    def __init__(self, frames: list[np.ndarray]) -> None:
        self.frames = frames

    def __call__(self, i: int) -> np.ndarray:
        return self.frames[i]


# --------------------------------------------------------------------------- read_mcap


def _decode_all(
    col: _Collected, t: _Topic, strict: bool, warns: list[str]
) -> tuple[list[Any], np.ndarray]:
    """Decode every message of a topic; undecodable ones skipped (or raise when strict)."""
    dec = _decoder(t)
    msgs, ok = [], []
    bad = []
    for i, d in enumerate(t.data):
        try:
            msgs.append(dec(d))
            ok.append(i)
        except Exception as e:  # noqa: BLE001
            msg = f"{col.source}: topic {t.topic!r} message {i}: cannot decode as {t.msgtype}: {e}"
            if strict:
                raise DatasetError(msg) from None
            bad.append(msg)
    if bad:
        warns.append(f"{bad[0]} ({len(bad)} undecodable message(s) skipped)")
    return msgs, np.asarray(ok, dtype=np.int64)


_BATCH = 4096


def _pose_fields(poses: list[Any]) -> dict[str, np.ndarray]:
    """geometry_msgs/Pose list (ENU world, FLU body) -> p_ned, q_ned_from_body."""
    n = len(poses)
    p, q = np.empty((n, 3)), np.empty((n, 4))
    for i, m in enumerate(poses):
        p[i] = (m.position.x, m.position.y, m.position.z)
        o = m.orientation
        q[i] = (o.w, o.x, o.y, o.z)
    return {"p_ned": _ros2.enu_to_ned(p), "q_ned_from_body": _ros2.q_ned_frd_from_enu_flu(q)}


def _pos_cov(covs: list[Any]) -> np.ndarray:
    """6x6 pose covariances (x y z, rotations; parent ENU) -> (n, 3, 3) position part, NED."""
    c = np.array([np.asarray(x, np.float64).reshape(6, 6)[:3, :3] for x in covs]).reshape(-1, 3, 3)
    return _ros2.cov_enu_to_ned(c)


def _parse_messages(msgtype: str, msgs: list[Any]) -> dict[str, np.ndarray]:
    """``_ros2.parse_messages`` plus the pose types read here: nav_msgs/Odometry (pose; twist in
    the child frame, FLU -> FRD, as ``v_body`` / ``w_body``), PoseWithCovarianceStamped."""
    if msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped":
        out = _pose_fields([m.pose.pose for m in msgs])
        out["pos_cov"] = _pos_cov([m.pose.covariance for m in msgs])
        return out
    if msgtype == "nav_msgs/msg/Odometry":
        out = _pose_fields([m.pose.pose for m in msgs])
        out["pos_cov"] = _pos_cov([m.pose.covariance for m in msgs])
        lin = np.array(
            [(m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z) for m in msgs]
        ).reshape(-1, 3)
        ang = np.array(
            [
                (m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z)
                for m in msgs
            ]
        ).reshape(-1, 3)
        out["v_body"] = _ros2.flu_to_frd(lin)
        out["w_body"] = _ros2.flu_to_frd(ang)
        return out
    return _ros2.parse_messages(msgtype, msgs)


def _tf_stream(
    col: _Collected, name: str, t: _Topic, child: str, strict: bool, warns: list[str]
) -> Stream:
    """The transforms of one child frame in a tf2_msgs/TFMessage topic, as a pose stream
    (parent frame ENU world, child FLU body -> p_ned, q_ned_from_body)."""
    msgs, _ok = _decode_all(col, t, strict, warns)
    want = child.strip("/")
    stamps, poses, parents = [], [], set()
    seen: dict[str, int] = {}
    for m in msgs:
        for tr in m.transforms:
            c = str(tr.child_frame_id).strip("/")
            seen[c] = seen.get(c, 0) + 1
            if c != want:
                continue
            stamps.append(_ros2.stamp_to_ns(tr.header.stamp))
            parents.add(str(tr.header.frame_id))
            poses.append(tr.transform)
    where = f"{col.source}: topic {t.topic!r}"
    if not poses:
        have = ", ".join(f"{k} ({v})" for k, v in sorted(seen.items())) or "none"
        raise DatasetError(f"{where}: no transform to child frame {child!r} (child frames: {have})")
    if len(parents) > 1:
        warns.append(f"{where}: child frame {child!r} has several parents {sorted(parents)}")
    p = np.array([(x.translation.x, x.translation.y, x.translation.z) for x in poses])
    q = np.array([(x.rotation.w, x.rotation.x, x.rotation.y, x.rotation.z) for x in poses])
    fields = {"p_ned": _ros2.enu_to_ned(p), "q_ned_from_body": _ros2.q_ned_frd_from_enu_flu(q)}
    t_ns, fields, _k = clean_stream(
        np.asarray(stamps, np.int64), fields, where=where, strict=strict, warnings_out=warns
    )
    return Stream(name, t_ns, fields, t.topic, sorted(parents)[0])


def _telemetry_stream(
    col: _Collected, name: str, t: _Topic, strict: bool, warns: list[str]
) -> Stream | None:
    """Decode a topic in batches (message objects are dropped after conversion to arrays)."""
    dec = _decoder(t)
    n = len(t.data)
    parts: list[dict[str, np.ndarray]] = []
    stamps: list[np.ndarray] = []
    ok: list[int] = []
    bad: list[str] = []
    frame = ""
    with_header = _ros2.has_header(t.msgtype)
    for start in range(0, max(n, 1), _BATCH):
        batch = []
        for i in range(start, min(n, start + _BATCH)):
            try:
                batch.append(dec(t.data[i]))
                ok.append(i)
            except Exception as e:  # noqa: BLE001
                msg = (
                    f"{col.source}: topic {t.topic!r} message {i}: cannot decode as "
                    f"{t.msgtype}: {e}"
                )
                if strict:
                    raise DatasetError(msg) from None
                bad.append(msg)
        try:
            parts.append(_parse_messages(t.msgtype, batch))
        except DatasetError as e:
            raise DatasetError(
                f"{col.source}: topic {t.topic!r} (batch from message {start}): {e}"
            ) from None
        if with_header:
            stamps.append(
                np.array([_ros2.stamp_to_ns(m.header.stamp) for m in batch], dtype=np.int64)
            )
            if batch and not frame:
                frame = str(batch[0].header.frame_id)
    if bad:
        warns.append(f"{bad[0]} ({len(bad)} undecodable message(s) skipped)")
    keys = [k for k in parts[0] if all(k in p for p in parts)] if parts else []
    if not keys and t.msgtype not in STREAM_TYPES.get(name, ()):
        return None
    fields = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    ok_a = np.asarray(ok, dtype=np.int64)
    lt = np.asarray(t.log_time, np.int64)[ok_a]
    if with_header:
        t_ns = np.concatenate(stamps) if stamps else np.zeros(0, np.int64)
        zero = t_ns == 0
        t_ns[zero] = lt[zero]
        if zero.any():
            warns.append(
                f"{col.source}: topic {t.topic!r}: {int(zero.sum())} message(s) with a zero "
                "header stamp; log time used"
            )
    else:
        t_ns = lt
    where = f"{col.source}: topic {t.topic!r}"
    t_ns, fields, _kept = clean_stream(
        t_ns, fields, where=where, strict=strict, warnings_out=warns, message_index=ok_a
    )
    return Stream(name, t_ns, fields, t.topic, frame)


def _merge_by_time(
    base: Stream, other: Stream, src_field: str, dst_field: str, tol_ns: int = 50_000_000
) -> bool:
    """Put ``other[src_field]`` into ``base[dst_field]`` by nearest timestamp (within tol)."""
    if not len(other) or not len(base):
        return False
    j = np.clip(np.searchsorted(other.t_ns, base.t_ns), 0, len(other) - 1)
    jm = np.clip(j - 1, 0, len(other) - 1)
    pick = np.where(np.abs(other.t_ns[jm] - base.t_ns) < np.abs(other.t_ns[j] - base.t_ns), jm, j)
    if np.abs(other.t_ns[pick] - base.t_ns).max() > tol_ns:
        return False
    base.fields[dst_field] = np.asarray(other.fields[src_field], dtype=np.float64)[pick]
    return True


def _image_stream(
    col: _Collected,
    name: str,
    t: _Topic,
    info: CameraInfo | None,
    strict: bool,
    decode_images: str,
    warns: list[str],
    cache: _ChunkCache,
) -> ImageStream:
    where = f"{col.source}: topic {t.topic!r}"
    heads = t.head
    if not heads:  # messages held in memory: decode the small header now
        dec = _decoder(t)
        heads = []
        for i, d in enumerate(t.data):
            try:
                heads.append(_image_head(t.msgtype, dec(d), t.log_time[i]))
            except Exception as e:  # noqa: BLE001
                heads.append(e)
    good = []
    for i, h in enumerate(heads):
        if isinstance(h, Exception):
            msg = f"{where} message {i}: cannot decode as {t.msgtype}: {h}"
            if strict:
                raise DatasetError(msg)
            warns.append(msg + "; skipped")
            continue
        good.append(i)
    good_a = np.asarray(good, dtype=np.int64)
    t_ns = np.asarray([heads[i][0] for i in good], dtype=np.int64)
    raw = t.msgtype == "sensor_msgs/msg/Image"
    width = height = 0
    if raw and good:
        for i in good:
            _t, _f, enc, w, h, step, nbytes, _be = heads[i]
            if not width:
                width, height = w, h
            if (w, h) != (width, height):
                raise DatasetError(
                    f"{where} message {i}: frame is {w}x{h}, earlier frames are {width}x{height}"
                )
            if enc.lower() not in _ros2._RAW_ENCODINGS:
                raise DatasetError(f"{where} message {i}: unsupported image encoding {enc!r}")
            if nbytes < h * step or step < w:
                raise DatasetError(
                    f"{where} message {i}: image data has {nbytes} bytes, expected "
                    f"{h} rows x step {step} for {w}x{h} {enc}"
                )
    if not raw and good:
        fmt = _ros2.compressed_format_name(heads[good[0]][2])
        if not fmt:
            raise DatasetError(
                f"{where} message {good[0]}: unsupported CompressedImage format "
                f"{heads[good[0]][2]!r} (expected jpeg or png)"
            )
    t_ns, _f, kept = clean_stream(
        t_ns, {}, where=where, strict=strict, warnings_out=warns, message_index=good_a
    )
    index = good_a[kept] if kept.size else np.zeros(0, np.int64)
    loader = _FrameLoader(col.source, t, cache, index)
    if raw and good:
        enc = heads[good[0]][2]
        encoding = enc
    else:
        encoding = _ros2.compressed_format_name(heads[good[0]][2]) if good else "jpeg"
    if not raw:
        if info is not None and info.width > 0 and info.height > 0:
            width, height = info.width, info.height
        elif len(index):
            first = loader(0)
            height, width = first.shape[:2]
    elif info is not None and info.width and (info.width, info.height) != (width, height):
        warns.append(
            f"{where}: CameraInfo says {info.width}x{info.height} but frames are {width}x{height}"
        )
    frame_id = heads[good[0]][1] if good else "camera_optical"
    stream = ImageStream(
        t_ns, loader, int(width), int(height), encoding, t.topic, str(frame_id) or "camera_optical"
    )
    if decode_images == "eager":
        frames = [stream[i] for i in range(len(stream))]
        stream = ImageStream(
            t_ns, _EagerLoader(frames), int(width), int(height), encoding, t.topic, stream.frame_id
        )
    return stream


def _camera_info(col: _Collected, t: _Topic, strict: bool, warns: list[str]) -> CameraInfo | None:
    msgs, _ok = _decode_all(col, t, strict, warns)
    if not msgs:
        return None
    info = _ros2.camera_info_from_msg(msgs[0])
    changed = sum(
        1
        for m in msgs[1:]
        if (m.width, m.height) != (info.width, info.height)
        or not np.allclose(np.asarray(m.k, np.float64), info.K.reshape(-1))
    )
    if changed:
        warns.append(
            f"{col.source}: topic {t.topic!r}: {changed} CameraInfo message(s) differ from the "
            "first; the first is used"
        )
    return info


def _read(
    path: str | Path,
    topic_map: Mapping[str, str] | str | Path | None,
    strict: bool,
    decode_images: str,
    require: Sequence[str],
) -> tuple[Dataset, _Collected, dict[str, str]]:
    if decode_images not in ("lazy", "eager", "none"):
        raise ValueError(f"decode_images must be 'lazy', 'eager' or 'none', got {decode_images!r}")
    col = _collect(path, lazy_images=decode_images != "eager")
    user = load_topic_map(topic_map)
    chans = [(name, t.msgtype) for name, t in col.topics.items()]
    try:
        assigned, unknown = resolve_topics(chans, user)
    except DatasetError as e:
        raise DatasetError(f"{col.source}: {e}") from None
    warns = list(col.warnings)
    ds = Dataset(source=col.source)
    cache = _ChunkCache(col.files)

    # Extra user-mapped cameras / infos.
    cams = [n for n, tp in assigned.items() if col.topics[tp].msgtype in _IMAGE_TYPES]
    for name, topic in assigned.items():
        t = col.topics[topic]
        if t.msgtype in _IMAGE_TYPES or t.msgtype == "sensor_msgs/msg/CameraInfo":
            continue
        if t.msgtype == "tf2_msgs/msg/TFMessage":
            ds.streams[name] = _tf_stream(col, name, t, user[name].split(":", 1)[1], strict, warns)
            continue
        s = _telemetry_stream(col, name, t, strict, warns)
        if s is not None:
            ds.streams[name] = s
    for cam in cams:
        info_name = "camera_info" if cam == "camera" else f"{cam}_info"
        info = None
        if info_name in assigned:
            info = _camera_info(col, col.topics[assigned[info_name]], strict, warns)
        if info is not None:
            ds.camera_info[cam] = info
        if decode_images != "none":
            ds.images[cam] = _image_stream(
                col, cam, col.topics[assigned[cam]], info, strict, decode_images, warns, cache
            )
    if "camera_info" in assigned and "camera" not in cams:
        info = _camera_info(col, col.topics[assigned["camera_info"]], strict, warns)
        if info is not None:
            ds.camera_info["camera"] = info

    # Auxiliary topics merged into their main stream.
    if "baro_temperature" in ds.streams:
        aux = ds.streams.pop("baro_temperature")
        if "baro" not in ds.streams or not _merge_by_time(
            ds.streams["baro"], aux, "temperature", "temperature"
        ):
            ds.streams["baro_temperature"] = aux
    if "gps" in ds.streams:
        g = ds.streams["gps"]
        aux = ds.streams.pop("gps_geoid_sep", None)
        if aux is None or not _merge_by_time(g, aux, "value", "geoid_sep"):
            g.fields["geoid_sep"] = np.zeros(len(g))
            if aux is not None:
                ds.streams["gps_geoid_sep"] = aux
    for name, s in list(ds.streams.items()):
        if name == "fc_attitude" and "p_ned" in s.fields:  # attitude read from a PoseStamped
            s.fields.pop("p_ned")

    # Non-canonical streams written by jvslam as /jvslam/<stream>/<field> Float64MultiArray.
    rest = []
    for topic in unknown:
        t = col.topics[topic]
        parts = topic.split("/")
        if (
            t.msgtype == "std_msgs/msg/Float64MultiArray"
            and len(parts) == 4
            and parts[1] == "jvslam"
        ):
            s = _telemetry_stream(col, parts[2], t, strict, warns)
            if s is None:
                continue
            base = ds.streams.get(parts[2])
            if base is not None:
                j = np.clip(np.searchsorted(s.t_ns, base.t_ns), 0, max(len(s) - 1, 0))
                if len(s) and np.array_equal(s.t_ns[j], base.t_ns):
                    base.fields[parts[3]] = s.fields["value"][j]
                else:
                    other = f"{parts[2]}_{parts[3]}"
                    warns.append(
                        f"{col.source}: topic {topic!r}: timestamps do not match stream "
                        f"{parts[2]!r}; kept as stream {other!r}"
                    )
                    ds.streams[other] = Stream(other, s.t_ns, {"value": s.fields["value"]}, topic)
            else:
                ds.streams[parts[2]] = Stream(
                    parts[2], s.t_ns, {parts[3]: s.fields["value"]}, f"/jvslam/{parts[2]}", ""
                )
        else:
            rest.append(topic)

    ds.metadata = dict(col.metadata)
    if REFERENCE_LLA_KEY in ds.metadata:
        try:
            lla = json.loads(ds.metadata[REFERENCE_LLA_KEY])
            ds.reference_lla = (float(lla[0]), float(lla[1]), float(lla[2]))
        except (ValueError, TypeError, IndexError):
            warns.append(f"{col.source}: metadata {REFERENCE_LLA_KEY!r} is not [lat, lon, h]")
    if rest:
        ds.metadata[UNMAPPED_KEY] = json.dumps(
            [
                {"topic": tp, "type": col.topics[tp].msgtype, "count": len(col.topics[tp].log_time)}
                for tp in rest
            ]
        )
    ds.warnings = warns
    if require:
        missing = [r for r in require if r not in ds.streams and r not in ds.images]
        empty = [r for r in require if r in ds.streams and len(ds.streams[r]) == 0]
        if missing or empty:
            have = (
                ", ".join(
                    f"{tp} [{t.msgtype}, {len(t.log_time)} msgs]" for tp, t in col.topics.items()
                )
                or "no topics"
            )
            what = ("missing " + ", ".join(missing)) if missing else ""
            if empty:
                what += ("; " if what else "") + "empty " + ", ".join(empty)
            raise DatasetError(
                f"{col.source}: required stream(s) {what} (mapped: "
                f"{ {k: v for k, v in assigned.items()} }; topics in file: {have})"
            )
    _emit_warnings(col.source, warns)
    return ds, col, assigned


@contextlib.contextmanager
def _gc_paused() -> Any:
    """Bulk decoding creates millions of small objects; the cyclic GC only slows it down."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def read_mcap(
    path: str | Path,
    topic_map: Mapping[str, str] | str | Path | None = None,
    *,
    strict: bool = False,
    decode_images: str = "lazy",
    require: Sequence[str] = (),
) -> Dataset:
    """Read a flight from an MCAP file, a rosbag2 directory or a ROS 1 bag.

    Args:
        path: ``.mcap`` file, rosbag2 directory (``metadata.yaml``) or ROS 1 ``.bag``.
        topic_map: canonical stream name -> topic (dict or TOML/JSON file), on top of the
            defaults and type auto-detection (``jvslam.io._topics``).
        strict: raise DatasetError on NaN samples, duplicate/badly ordered stamps and
            undecodable messages instead of repairing with a counted warning.
        decode_images: "lazy" (frames decoded on access; payloads re-read from the file),
            "eager" (all frames decoded now, memory heavy) or "none" (no image streams).
        require: canonical names that must be present and non-empty (DatasetError listing
            the topics in the file otherwise).

    Returns:
        Dataset in jvslam frames (NED / FRD, SI, int64 ns). Repairs are listed in
        ``Dataset.warnings`` and summarised by one ``warnings.warn``; truncated files yield
        the messages before the damage.
    """
    with _gc_paused():
        ds, _col, _assigned = _read(path, topic_map, strict, decode_images, require)
    return ds


# --------------------------------------------------------------------------- write_mcap


@dataclass
class _Out:
    topic: str
    msgtype: str
    t_ns: np.ndarray
    make: Callable[[int], Any]  # sample index -> rosbags message object


_WRITTEN_FIELDS: dict[str, tuple[str, ...]] = {
    "imu": ("accel", "gyro", "q_ned_from_body"),
    "mag": ("field",),
    "baro": ("pressure", "temperature"),
    "gps": ("lat", "lon", "h", "geoid_sep", "pos_cov", "pos_cov_type", "fix"),
    "gps_vel": ("v_ned",),
    "fc_velocity": ("v_ned",),
    "gt_velocity": ("v_ned",),
    "fc_attitude": ("q_ned_from_body",),
    "fc_position": ("p_ned", "q_ned_from_body"),
    "gt_pose": ("p_ned", "q_ned_from_body"),
}


def _nearest_prior(t_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    j = np.searchsorted(t_src, t_query, side="right") - 1
    return np.clip(j, 0, max(len(t_src) - 1, 0))


def _plan(
    ds: Dataset,
    topic_map: Mapping[str, str],
    image_format: str,
    jpeg_quality: int,
    warns: list[str],
) -> list[_Out]:
    R = _ros2
    topics = {**DEFAULT_TOPICS, **topic_map}
    outs: list[_Out] = []

    def frame(s: Stream, default: str) -> str:
        return s.frame_id or default

    for name, s in ds.streams.items():
        f = s.fields
        t = s.t_ns
        topic = topic_map.get(name) or s.topic or topics.get(name, "")
        if name == "imu":
            g, a = R.frd_to_flu(f["gyro"]), R.frd_to_flu(f["accel"])
            q = None
            if "q_ned_from_body" in f:
                q = R.wxyz_to_xyzw(R.q_enu_flu_from_ned_frd(f["q_ned_from_body"]))
            fr = frame(s, "imu_link")
            outs.append(
                _Out(
                    topic,
                    "sensor_msgs/msg/Imu",
                    t,
                    lambda i, g=g, a=a, q=q, fr=fr, t=t: R.build_imu(
                        t[i], fr, g[i], a[i], None if q is None else q[i]
                    ),
                )
            )
        elif name == "mag":
            m = R.frd_to_flu(f["field"])
            fr = frame(s, "imu_link")
            outs.append(
                _Out(
                    topic,
                    "sensor_msgs/msg/MagneticField",
                    t,
                    lambda i, m=m, fr=fr, t=t: R.build_mag(t[i], fr, m[i]),
                )
            )
        elif name == "baro":
            p = np.asarray(f["pressure"], np.float64)
            fr = frame(s, "baro")
            outs.append(
                _Out(
                    topic,
                    "sensor_msgs/msg/FluidPressure",
                    t,
                    lambda i, p=p, fr=fr, t=t: R.build_pressure(t[i], fr, p[i]),
                )
            )
            if "temperature" in f:
                tk = np.asarray(f["temperature"], np.float64)
                outs.append(
                    _Out(
                        topics["baro_temperature"],
                        "sensor_msgs/msg/Temperature",
                        t,
                        lambda i, tk=tk, fr=fr, t=t: R.build_temperature(t[i], fr, tk[i]),
                    )
                )
        elif name == "gps":
            lat, lon = np.rad2deg(f["lat"]), np.rad2deg(f["lon"])
            h = np.asarray(f["h"], np.float64)
            n = len(s)
            cov = np.asarray(f.get("pos_cov", np.zeros((n, 3, 3))), np.float64).reshape(n, 3, 3)
            cov_enu = R.cov_ned_to_enu(cov).reshape(n, 9)
            off = np.abs(cov - cov * np.eye(3)).reshape(n, 9).max(axis=1)
            diag_zero = np.abs(cov).reshape(n, 9).max(axis=1) == 0
            ctype = np.where(diag_zero, 0, np.where(off == 0, 2, 3))
            if "pos_cov_type" in f:
                ctype = np.where(diag_zero, np.asarray(f["pos_cov_type"]), ctype)
            fix = np.asarray(f.get("fix", np.zeros(n)), np.int64)
            fr = frame(s, "gps")
            outs.append(
                _Out(
                    topic,
                    "sensor_msgs/msg/NavSatFix",
                    t,
                    lambda i, fr=fr, t=t, lat=lat, lon=lon, h=h, c=cov_enu, ct=ctype, fx=fix: (
                        R.build_navsatfix(t[i], fr, lat[i], lon[i], h[i], c[i], ct[i], fx[i])
                    ),
                )
            )
            if "geoid_sep" in f:
                gs = np.asarray(f["geoid_sep"], np.float64)
                outs.append(
                    _Out(
                        topics["gps_geoid_sep"],
                        "std_msgs/msg/Float64",
                        t,
                        lambda i, gs=gs: R.build_float64(gs[i]),
                    )
                )
        elif name in ("gps_vel", "fc_velocity", "gt_velocity"):
            v = R.ned_to_enu(f["v_ned"])
            fr = frame(s, "map")
            outs.append(
                _Out(
                    topic,
                    "geometry_msgs/msg/TwistStamped",
                    t,
                    lambda i, v=v, fr=fr, t=t: R.build_twist(t[i], fr, v[i]),
                )
            )
        elif name == "fc_attitude":
            q = R.wxyz_to_xyzw(R.q_enu_flu_from_ned_frd(f["q_ned_from_body"]))
            fr = frame(s, "map")
            outs.append(
                _Out(
                    topic,
                    "geometry_msgs/msg/QuaternionStamped",
                    t,
                    lambda i, q=q, fr=fr, t=t: R.build_quaternion(t[i], fr, q[i]),
                )
            )
        elif name in ("fc_position", "gt_pose"):
            p = R.ned_to_enu(f["p_ned"])
            if "q_ned_from_body" in f:
                qn = np.asarray(f["q_ned_from_body"], np.float64)
            elif (
                name == "fc_position"
                and "fc_attitude" in ds.streams
                and len(ds.streams["fc_attitude"])
            ):
                att = ds.streams["fc_attitude"]
                qn = np.asarray(att["q_ned_from_body"])[_nearest_prior(att.t_ns, t)]
            else:
                qn = np.tile([1.0, 0.0, 0.0, 0.0], (len(s), 1))
            q = R.wxyz_to_xyzw(R.q_enu_flu_from_ned_frd(qn))
            fr = frame(s, "map")
            outs.append(
                _Out(
                    topic,
                    "geometry_msgs/msg/PoseStamped",
                    t,
                    lambda i, p=p, q=q, fr=fr, t=t: R.build_pose(t[i], fr, p[i], q[i]),
                )
            )
        # Fields no standard message carries (all fields of a non-canonical stream): one
        # Float64MultiArray topic per field, /jvslam/<stream>/<field>, log time = sample time.
        for k, v in f.items():
            if k in _WRITTEN_FIELDS.get(name, ()):
                continue
            arr = np.asarray(v, dtype=np.float64)
            outs.append(
                _Out(
                    f"/jvslam/{name}/{k}",
                    "std_msgs/msg/Float64MultiArray",
                    t,
                    lambda i, arr=arr, k=k: R.build_float64_array(arr[i], k),
                )
            )

    for cam, im in ds.images.items():
        t = im.t_ns
        info = ds.camera_info.get(cam)
        base = topics.get(cam) if cam == "camera" else topic_map.get(cam)
        if image_format == "raw":
            topic = topic_map.get(cam) or (
                "/camera/image_raw" if cam == "camera" else f"/{cam}/image_raw"
            )
        else:
            topic = base or f"/{cam}/image/compressed"
        fr = im.frame_id or (info.frame_id if info else "camera_optical")

        def make_img(i: int, im: ImageStream = im, fr: str = fr, t: np.ndarray = t) -> Any:
            if image_format == "raw":
                return R.build_raw_image(t[i], fr, im[i])
            loader = im.loader
            # pre-encoded frames (read from a compressed file, or a loader with the same
            # ``compressed(i) -> (format, bytes) | None`` method) are copied, not re-encoded
            compressed = getattr(loader, "compressed", None)
            if callable(compressed) and ((c := compressed(i)) is not None and c[0] == image_format):
                return R.build_compressed_image(t[i], fr, image_format, c[1])
            return R.build_compressed_image(
                t[i], fr, image_format, R.encode_image(im[i], image_format, jpeg_quality)
            )

        msgtype = (
            "sensor_msgs/msg/Image"
            if image_format == "raw"
            else ("sensor_msgs/msg/CompressedImage")
        )
        outs.append(_Out(topic, msgtype, t, make_img))
        if info is not None:
            info_topic = topic_map.get("camera_info" if cam == "camera" else f"{cam}_info") or (
                topics["camera_info"] if cam == "camera" else f"/{cam}/camera_info"
            )
            outs.append(
                _Out(
                    info_topic,
                    "sensor_msgs/msg/CameraInfo",
                    t,
                    lambda i, info=info, t=t: R.build_camera_info(t[i], info),
                )
            )
    for cam in ds.camera_info:
        if cam not in ds.images:
            warns.append(f"camera_info {cam!r} has no image stream; not written")
    seen: dict[str, str] = {}
    for o in outs:
        if seen.setdefault(o.topic, o.msgtype) != o.msgtype:
            raise ValueError(f"topic {o.topic!r} would carry both {seen[o.topic]} and {o.msgtype}")
    return outs


def _metadata_out(ds: Dataset) -> dict[str, str]:
    md = {
        k: str(v)
        for k, v in ds.metadata.items()
        if not k.startswith("jvslam.read.") and not k.startswith("mcap.")
    }
    if ds.reference_lla is not None:
        md[REFERENCE_LLA_KEY] = json.dumps([float(x) for x in ds.reference_lla])
    return md


def write_mcap(
    dataset: Dataset,
    path: str | Path,
    *,
    compression: str = "zstd",
    image_format: str = "jpeg",
    jpeg_quality: int = 90,
    progress: bool = False,
    topic_map: Mapping[str, str] | None = None,
    rosbag2_dir: bool = False,
    chunk_size: int = 1 << 20,
) -> Path:
    """Write a Dataset as ROS 2 messages (cdr, ros2msg schemas) to MCAP.

    Args:
        dataset: streams in jvslam frames; converted to ENU/FLU here.
        path: output ``.mcap`` file, or the directory to create when ``rosbag2_dir``.
        compression: chunk compression "zstd", "lz4" or "none" (rosbag2_dir: zstd or none).
        image_format: "jpeg" / "png" (sensor_msgs/CompressedImage) or "raw" (Image, rgb8).
            Frames read from a compressed file in the same format are copied, not re-encoded
            (so are those of an image loader with a ``compressed(i) -> (format, bytes) |
            None`` method: pre-encoded frames).
        jpeg_quality: OpenCV JPEG quality 0-100.
        progress: tqdm bar on stderr.
        topic_map: canonical name -> topic overrides (defaults: ``DEFAULT_TOPICS``).
        rosbag2_dir: write a rosbag2 directory (metadata.yaml + MCAP, via rosbags) that
            ``ros2 bag info/play`` open; jvslam metadata goes into ``custom_data``.
        chunk_size: MCAP chunk size in bytes.

    Returns:
        The path written (the .mcap file, or the directory).

    Header stamps, log_time and publish_time are all the sample time. Messages are written
    in time order across topics.
    """
    if compression not in ("zstd", "lz4", "none", None):
        raise ValueError(f"compression must be 'zstd', 'lz4' or 'none', got {compression!r}")
    if image_format not in ("jpeg", "png", "raw"):
        raise ValueError(f"image_format must be 'jpeg', 'png' or 'raw', got {image_format!r}")
    path = Path(path)
    warns: list[str] = []
    outs = _plan(dataset, dict(topic_map or {}), image_format, jpeg_quality, warns)
    # Global time order (stable: by time, then by the order of topics in ``outs``).
    t_all = np.concatenate([o.t_ns for o in outs]) if outs else np.zeros(0, np.int64)
    k_all = (
        np.concatenate([np.full(len(o.t_ns), k) for k, o in enumerate(outs)])
        if outs
        else (np.zeros(0, np.int64))
    )
    i_all = (
        np.concatenate([np.arange(len(o.t_ns)) for o in outs]) if outs else np.zeros(0, np.int64)
    )
    order = np.lexsort((k_all, t_all))
    if t_all.size and t_all.min() < 0:
        raise DatasetError(f"{path}: negative timestamps cannot be written to MCAP")
    ts = _ros2.typestore()
    md = _metadata_out(dataset)
    it: Any = order
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(order, desc=f"writing {path.name}", unit="msg", leave=False)

    if rosbag2_dir:
        from rosbags.rosbag2 import Writer as BagWriter
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin

        if compression == "lz4":
            raise ValueError("rosbag2_dir supports compression 'zstd' or 'none'")
        if path.exists():
            raise FileExistsError(f"{path} exists already")
        bag = BagWriter(path, version=8, storage_plugin=StoragePlugin.MCAP)
        if compression == "zstd":
            bag.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        for k, v in md.items():
            bag.set_custom_data(k, v)
        bag.open()
        try:
            conns = [None] * len(outs)
            by_topic: dict[str, Any] = {}
            for k, o in enumerate(outs):
                if o.topic not in by_topic:
                    by_topic[o.topic] = bag.add_connection(o.topic, o.msgtype, typestore=ts)
                conns[k] = by_topic[o.topic]
            for j in it:
                k, i = int(k_all[j]), int(i_all[j])
                o = outs[k]
                bag.write(conns[k], int(t_all[j]), ts.serialize_cdr(o.make(i), o.msgtype))
        finally:
            bag.close()
    else:
        from mcap.writer import CompressionType, Writer

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}.get(
            compression or "none", CompressionType.NONE
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:
            w = Writer(fh, chunk_size=chunk_size, compression=comp)
            from jvslam import __version__

            w.start(profile="ros2", library=f"jvslam {__version__}")
            schema_ids: dict[str, int] = {}
            chan_ids: dict[str, int] = {}
            cids = []
            for o in outs:
                if o.msgtype not in schema_ids:
                    schema_ids[o.msgtype] = w.register_schema(
                        name=o.msgtype,
                        encoding="ros2msg",
                        data=_ros2.msgdef(o.msgtype).encode(),
                    )
                if o.topic not in chan_ids:
                    chan_ids[o.topic] = w.register_channel(
                        topic=o.topic,
                        message_encoding="cdr",
                        schema_id=schema_ids[o.msgtype],
                        metadata={"offered_qos_profiles": ""},
                    )
                cids.append(chan_ids[o.topic])
            seq: dict[int, int] = {}
            for j in it:
                k, i = int(k_all[j]), int(i_all[j])
                o = outs[k]
                t = int(t_all[j])
                cid = cids[k]
                seq[cid] = seq.get(cid, -1) + 1
                w.add_message(
                    cid,
                    log_time=t,
                    data=bytes(ts.serialize_cdr(o.make(i), o.msgtype)),
                    publish_time=t,
                    sequence=seq[cid],
                )
            if md:
                w.add_metadata("jvslam", md)
            w.finish()
    if warns:
        warnings.warn(f"{path}: " + "; ".join(warns), stacklevel=2)
    return path
