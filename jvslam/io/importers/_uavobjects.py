"""OpenPilot / LibrePilot UAVObject definitions (one XML file per object) and their object IDs.

A UAVObject is a fixed-size record of typed fields. The firmware and the ground station (GCS)
are generated from the same XML files by OpenPilot's ``uavobjgenerator``; on the wire (UAVTalk)
an object is identified only by a 32-bit ID that the generator hashes from its definition, so a
log decodes only with the definitions of the firmware that wrote it.

What is read (both the 2012-era layout, attributes only, and the 14.x layout, which also allows
``<elementnames><elementname>`` / ``<options><option>`` child lists and ``cloneof``):

- object: ``name``, ``singleinstance``, ``settings``, ``category``, ``<description>``,
  ``<access gcs flight>``, ``<telemetrygcs>`` / ``<telemetryflight>`` / ``<logging>``
  (``updatemode``, ``period`` ms, ``acked``);
- field: ``name``, ``type`` (int8 int16 int32 uint8 uint16 uint32 float enum; enum = uint8 index
  into ``options``), ``elements`` or ``elementnames``, ``units``, ``options``, ``defaultvalue``,
  ``limits``, ``cloneof`` (copy of an earlier field under a new name).

Packing (the generator's ``qStableSort`` by element size, largest first; ties keep the XML
order) and the ID (``UAVObjectParser::calculateID``): a shift-add-xor hash
``h = h ^ ((h << 5) + (h >> 2) + v)`` (32 bit) over the name's bytes, ``settings`` (0/1),
``singleinstance`` (0/1), then per field in packing order its name's bytes, element count, type
index and, for enums, every option's bytes; the lowest bit is cleared (ID | 1 = the object's
metadata object). Payloads are little-endian, fields packed without padding.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._dataset import DatasetError

__all__ = [
    "FIELD_TYPES",
    "UAVField",
    "UAVObjectDef",
    "UAVObjectSet",
    "uavobject_id",
    "parse_uavobject_xml",
    "read_uavobject_definitions",
]

#: Field type names in the generator's order (the index is what the ID hashes).
FIELD_TYPES: tuple[str, ...] = (
    "int8",
    "int16",
    "int32",
    "uint8",
    "uint16",
    "uint32",
    "float",
    "enum",
)
_SIZE = {
    "int8": 1,
    "int16": 2,
    "int32": 4,
    "uint8": 1,
    "uint16": 2,
    "uint32": 4,
    "float": 4,
    "enum": 1,
}
_DTYPE = {
    "int8": "<i1",
    "int16": "<i2",
    "int32": "<i4",
    "uint8": "<u1",
    "uint16": "<u2",
    "uint32": "<u4",
    "float": "<f4",
    "enum": "<u1",
}


@dataclass(frozen=True)
class UAVField:
    """One field of a UAVObject.

    Attributes:
        name: field name as in the XML.
        type: one of :data:`FIELD_TYPES`.
        elements: number of elements (1 = scalar).
        element_names: one name per element ("0", "1", ... when the XML gives only a count).
        options: enum option names (index = stored value); empty for other types.
        units: the ``units`` attribute, verbatim (OpenPilot's own labels, e.g. "deg/s").
        defaults: ``defaultvalue`` split per element (empty if none).
        limits: ``limits`` attribute verbatim ("" if none).
    """

    name: str
    type: str
    elements: int
    element_names: tuple[str, ...] = ()
    options: tuple[str, ...] = ()
    units: str = ""
    defaults: tuple[str, ...] = ()
    limits: str = ""

    @property
    def type_index(self) -> int:
        return FIELD_TYPES.index(self.type)

    @property
    def size(self) -> int:
        """Bytes per element."""
        return _SIZE[self.type]

    @property
    def num_bytes(self) -> int:
        return self.size * self.elements

    @property
    def dtype(self) -> str:
        """numpy dtype string of one element (little-endian)."""
        return _DTYPE[self.type]


@dataclass(frozen=True)
class UAVObjectDef:
    """A UAVObject definition with its fields in packing order and its computed ID.

    Attributes:
        name: object name (e.g. "AttitudeState").
        id: 32-bit object ID, lowest bit 0 (the metadata object is ``id | 1``).
        single_instance: False for multi-instance objects (instance ID on the wire).
        settings: settings objects (persistent configuration, sent on change / request).
        fields: in packing order (size-sorted, stable), which is also the payload order.
        xml_order: field names in the order the XML declares them.
        category, description: informational.
        telemetry: ``{"flight"|"gcs"|"logging": {"updatemode", "period_ms", "acked"}}``.
        access: ``{"gcs": "readwrite"|"readonly", "flight": ...}``.
        path: the XML file it came from.
    """

    name: str
    id: int
    single_instance: bool
    settings: bool
    fields: tuple[UAVField, ...]
    xml_order: tuple[str, ...] = ()
    category: str = ""
    description: str = ""
    telemetry: Mapping[str, Mapping[str, object]] = field(default_factory=dict)
    access: Mapping[str, str] = field(default_factory=dict)
    path: str = ""

    @property
    def meta_id(self) -> int:
        return self.id | 1

    @property
    def num_bytes(self) -> int:
        """Payload size in bytes (sum over fields)."""
        return sum(f.num_bytes for f in self.fields)

    @property
    def dtype(self) -> np.dtype:
        """Packed little-endian structured dtype of one payload (for ``np.frombuffer``)."""
        return np.dtype(
            [
                (f.name, f.dtype, (f.elements,)) if f.elements != 1 else (f.name, f.dtype)
                for f in self.fields
            ]
        )

    def field(self, name: str) -> UAVField:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(
            f"{self.name} has no field {name!r} (fields: {[f.name for f in self.fields]})"
        )

    def unpack(self, payloads: bytes, count: int | None = None) -> dict[str, np.ndarray]:
        """Decode ``count`` concatenated payloads: field -> (count,) or (count, elements)."""
        n = len(payloads) // max(self.num_bytes, 1) if count is None else count
        rec = np.frombuffer(payloads, dtype=self.dtype, count=n)
        return {f.name: np.array(rec[f.name]) for f in self.fields}

    def pack(self, values: Mapping[str, object]) -> bytes:
        """Encode one payload (missing fields are 0; enums may be given by option name)."""
        rec = np.zeros((), dtype=self.dtype)
        for f in self.fields:
            if f.name not in values:
                continue
            v = values[f.name]
            if f.type == "enum":
                v = [f.options.index(x) if isinstance(x, str) else x for x in np.atleast_1d(v)]
                v = v[0] if f.elements == 1 else v
            rec[f.name] = v
        return rec.tobytes()


def _hash_value(h: int, value: int) -> int:
    return (h ^ (((h << 5) & 0xFFFFFFFF) + (h >> 2) + (value & 0xFFFFFFFF))) & 0xFFFFFFFF


def _hash_text(h: int, text: str) -> int:
    # QString::toAscii() then each byte as a (signed) char promoted to quint32.
    for b in text.encode("latin-1", "replace"):
        h = _hash_value(h, b - 256 if b >= 128 else b)
    return h


def uavobject_id(
    name: str, settings: bool, single_instance: bool, fields: tuple[UAVField, ...] | list[UAVField]
) -> int:
    """The object ID OpenPilot's generator computes (``fields`` in packing order)."""
    h = _hash_text(0, name)
    h = _hash_value(h, int(bool(settings)))
    h = _hash_value(h, int(bool(single_instance)))
    for f in fields:
        h = _hash_text(h, f.name)
        h = _hash_value(h, f.elements)
        h = _hash_value(h, f.type_index)
        if f.type == "enum":
            for o in f.options:
                h = _hash_text(h, o)
    return h & 0xFFFFFFFE


def _split(value: str) -> list[str]:
    # QString::split(",", SkipEmptyParts) followed by trimmed()
    return [p.strip() for p in value.split(",") if p != ""]


def _qt_int(value: str | None) -> int:
    try:
        return int(str(value).strip())
    except (TypeError, ValueError):
        return 0


def _child_texts(el: ET.Element, list_tag: str, item_tag: str) -> list[str]:
    lst = el.find(list_tag)
    if lst is None:
        return []
    return [c.text for c in lst.findall(item_tag) if c.text]


def _bool_attr(obj: ET.Element, key: str, where: str) -> bool:
    v = obj.get(key)
    if v not in ("true", "false"):
        raise DatasetError(f"{where}: object attribute {key}={v!r} (expected 'true' or 'false')")
    return v == "true"


def parse_uavobject_xml(text: str, path: str = "<xml>") -> list[UAVObjectDef]:
    """Every ``<object>`` in one XML document (normally one per file)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise DatasetError(f"{path}: not well-formed XML ({e})") from e
    objs = [root] if root.tag == "object" else list(root.iter("object"))
    out = []
    for obj in objs:
        name = obj.get("name")
        if not name:
            raise DatasetError(f"{path}: <object> without a name attribute")
        where = f"{path}: object {name}"
        single = _bool_attr(obj, "singleinstance", where)
        settings = _bool_attr(obj, "settings", where)
        fields: list[UAVField] = []
        for fe in obj.findall("field"):
            fname = fe.get("name")
            if not fname:
                raise DatasetError(f"{where}: <field> without a name")
            parent = fe.get("cloneof")
            if parent is not None:
                src = next((f for f in fields if f.name == parent), None)
                if src is None:
                    raise DatasetError(f"{where}: field {fname} is a clone of unknown {parent!r}")
                fields.append(
                    UAVField(
                        fname,
                        src.type,
                        src.elements,
                        src.element_names,
                        src.options,
                        src.units,
                        src.defaults,
                        src.limits,
                    )
                )
                continue
            ftype = fe.get("type")
            if ftype not in FIELD_TYPES:
                raise DatasetError(
                    f"{where}: field {fname} has type {ftype!r} (not one of {list(FIELD_TYPES)})"
                )
            if fe.get("elementnames") is not None:
                names = _split(fe.get("elementnames", ""))
            else:
                names = _child_texts(fe, "elementnames", "elementname")
            if names:
                n = len(names)
            else:
                if fe.get("elements") is None:
                    raise DatasetError(
                        f"{where}: field {fname} has neither elements nor elementnames"
                    )
                n = _qt_int(fe.get("elements"))
                names = [str(k) for k in range(n)]
            options: list[str] = []
            if ftype == "enum":
                if fe.get("options") is not None:
                    options = _split(fe.get("options", ""))
                else:
                    options = _child_texts(fe, "options", "option")
                if not options:
                    raise DatasetError(f"{where}: enum field {fname} has no options")
            defaults = _split(fe.get("defaultvalue", "")) if fe.get("defaultvalue") else []
            if defaults and len(defaults) == 1 and n > 1:
                defaults = defaults * n
            fields.append(
                UAVField(
                    fname,
                    ftype,
                    n,
                    tuple(names),
                    tuple(options),
                    fe.get("units", ""),
                    tuple(defaults),
                    fe.get("limits", ""),
                )
            )
        if not fields:
            raise DatasetError(f"{where}: no fields")
        xml_order = tuple(f.name for f in fields)
        packed = tuple(sorted(fields, key=lambda f: -f.size))  # stable, largest first
        tele: dict[str, dict[str, object]] = {}
        for tag, key in (
            ("telemetryflight", "flight"),
            ("telemetrygcs", "gcs"),
            ("logging", "logging"),
        ):
            te = obj.find(tag)
            if te is not None:
                tele[key] = {
                    "updatemode": te.get("updatemode", ""),
                    "period_ms": _qt_int(te.get("period")),
                    "acked": te.get("acked") == "true",
                }
        acc = obj.find("access")
        desc = obj.find("description")
        out.append(
            UAVObjectDef(
                name=name,
                id=uavobject_id(name, settings, single, packed),
                single_instance=single,
                settings=settings,
                fields=packed,
                xml_order=xml_order,
                category=obj.get("category", ""),
                description=" ".join((desc.text or "").split()) if desc is not None else "",
                telemetry=tele,
                access=dict(acc.attrib) if acc is not None else {},
                path=path,
            )
        )
    return out


class UAVObjectSet(Mapping[int, UAVObjectDef]):
    """Definitions by object ID (``defs[0xD7E0D964]``), also by name (``defs.by_name[...]``)."""

    def __init__(self, defs: list[UAVObjectDef], source: str = "") -> None:
        self.source = source
        self._by_id: dict[int, UAVObjectDef] = {}
        self.by_name: dict[str, UAVObjectDef] = {}
        for d in defs:
            if d.id in self._by_id:
                o = self._by_id[d.id]
                raise DatasetError(
                    f"{source}: {d.name} ({d.path}) and {o.name} ({o.path}) "
                    f"hash to the same object ID 0x{d.id:08X}"
                )
            if d.name in self.by_name:
                raise DatasetError(
                    f"{source}: object {d.name} defined twice "
                    f"({self.by_name[d.name].path}, {d.path})"
                )
            self._by_id[d.id] = d
            self.by_name[d.name] = d

    def __getitem__(self, key: int) -> UAVObjectDef:
        return self._by_id[key]

    def __iter__(self) -> Iterator[int]:
        return iter(self._by_id)

    def __len__(self) -> int:
        return len(self._by_id)

    @property
    def largest(self) -> int:
        """Largest payload in bytes (bounds a plausible UAVTalk packet length)."""
        return max((d.num_bytes for d in self._by_id.values()), default=0)


_XML_RE = re.compile(r"\.xml$", re.I)


def read_uavobject_definitions(folder: str | Path) -> UAVObjectSet:
    """Read every ``*.xml`` with ``<object>`` elements in ``folder`` (not recursive).

    Raises DatasetError for a missing folder, a folder without definitions, malformed XML or
    invalid definitions (naming the file and object).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: UAVObject definitions folder not found")
    defs: list[UAVObjectDef] = []
    files = sorted(p for p in folder.iterdir() if p.is_file() and _XML_RE.search(p.name))
    for p in files:
        try:
            text = p.read_text(encoding="utf-8", errors="replace")
        except OSError as e:
            raise DatasetError(f"{p}: cannot read ({e})") from e
        if "<object" not in text:
            continue
        defs.extend(parse_uavobject_xml(text, str(p)))
    if not defs:
        raise DatasetError(
            f"{folder}: no UAVObject definitions (*.xml with <object>) found "
            f"({len(files)} xml file(s)); pass the firmware's shared/uavobjectdefinition folder"
        )
    return UAVObjectSet(defs, str(folder))
