"""ROS bags (ROS 2 ``.mcap`` / rosbag2 directory / ROS 1 ``.bag``) -> Dataset.

The reading itself (MCAP streaming, rosbags decoding, ENU/FLU -> NED/FRD, the topic map) is
``jvslam.io._mcap.read_mcap``; this wrapper only checks the input kind, so that a wrong file
gets a message naming what was expected, and keeps the import API uniform.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from .._dataset import Dataset, DatasetError
from ._summary import reference_from_first_fix, use_default_topics

__all__ = ["import_rosbag"]

_HINT = (
    "map topics with --topics FILE (TOML: canonical name = topic), e.g. gt_pose = \"/odom\", "
    "fc_position = \"/pose\", or gt_pose = \"/tf:base_link\" for one TF child frame "
    "(docs/io.md lists the message types each stream accepts)"
)


def _unmapped_text(items: list[dict[str, object]]) -> str:
    from .._topics import STREAM_TYPES

    parts = []
    for u in items:
        names = [k for k, v in STREAM_TYPES.items() if u["type"] in v]
        extra = f", can be {'/'.join(names)}" if names else ""
        parts.append(f"{u['topic']} [{u['type']}, {u['count']} msgs{extra}]")
    return ", ".join(parts)


def _check_imported(ds: Dataset, p: Path) -> None:
    """Nothing imported -> DatasetError listing the topics; some topics left -> a warning."""
    from .._mcap import UNMAPPED_KEY

    unm = json.loads(ds.metadata.get(UNMAPPED_KEY, "[]"))
    n = sum(len(s) for s in ds.streams.values()) + sum(len(i) for i in ds.images.values())
    if n == 0:
        have = _unmapped_text(unm) if unm else "no topics with messages"
        raise DatasetError(
            f"{p}: nothing imported: no topic carries a stream jvslam knows (topics: {have}); "
            + _HINT
        )
    if unm:
        ds.warnings.append(
            f"{p}: {len(unm)} topic(s) not imported (no jvslam stream for them): "
            f"{_unmapped_text(unm)}"
        )


def _kind(p: Path) -> str:
    if p.is_dir():
        if (p / "metadata.yaml").is_file() or any(p.glob("*.mcap")) or any(p.glob("*.db3")):
            return "rosbag2"
        raise DatasetError(
            f"{p}: folder is not a rosbag2 bag (no metadata.yaml, .mcap or .db3; "
            f"found: {sorted(x.name for x in p.iterdir())[:20]})"
        )
    if not p.is_file():
        raise DatasetError(f"{p}: no such file or directory")
    with open(p, "rb") as f:
        head = f.read(13)
    if head.startswith(b"\x89MCAP0\r\n"):
        return "mcap"
    if head.startswith(b"#ROSBAG V2.0"):
        return "ros1"
    if head.startswith(b"SQLite format"):
        return "rosbag2-sqlite"
    raise DatasetError(
        f"{p}: not a ROS bag: expected an MCAP file (magic \\x89MCAP0), a ROS 1 "
        f"bag (#ROSBAG V2.0) or a rosbag2 folder; file starts with {head[:8]!r}"
    )


def import_rosbag(
    path: str | Path,
    topic_map: Mapping[str, str] | str | Path | None = None,
    require: Sequence[str] = (),
) -> Dataset:
    """Read a ROS 2 MCAP / rosbag2 folder / ROS 1 bag into a Dataset (via ``read_mcap``).

    Args:
        path: the bag.
        topic_map: canonical stream name -> topic overrides (dict, or a TOML/JSON file).
        require: stream names that must be present (DatasetError listing the topics otherwise).
    """
    p = Path(path)
    kind = _kind(p)
    if kind == "rosbag2-sqlite":
        p = p.parent  # rosbags opens the folder
    from .._mcap import read_mcap

    try:
        ds = read_mcap(p, topic_map, require=require)
    except DatasetError:
        raise
    except Exception as e:  # noqa: BLE001 - a library error becomes a message naming the file
        raise DatasetError(f"{p}: cannot read {kind} ({type(e).__name__}: {e})") from e
    _check_imported(ds, p)
    ds.metadata.setdefault("jvslam.import.rosbag", kind)
    reference_from_first_fix(ds)  # a jvslam file's own reference (metadata) wins
    return use_default_topics(ds)
