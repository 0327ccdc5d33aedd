"""Flight data: datasets, MCAP / ROS 2 reading and writing, importers, replay.

The replay names (``build_replay_steps``, ``ReplaySteps``, ``PacedReplayer``, ...) load
lazily: they need JAX (equinox PyTrees), which would otherwise add ~2 s to ``import jvslam.io``
(e.g. to ``jvslam info``).
"""

from typing import TYPE_CHECKING

from ._dataset import CameraInfo as CameraInfo
from ._dataset import Dataset as Dataset
from ._dataset import DatasetError as DatasetError
from ._dataset import ImageStream as ImageStream
from ._dataset import Stream as Stream
from ._mcap import REFERENCE_LLA_KEY as REFERENCE_LLA_KEY
from ._mcap import TopicMessages as TopicMessages
from ._mcap import read_mcap as read_mcap
from ._mcap import read_messages as read_messages
from ._mcap import write_mcap as write_mcap
from ._summary import format_summary as format_summary
from ._summary import summarize as summarize
from ._topics import DEFAULT_TOPICS as DEFAULT_TOPICS
from ._topics import load_topic_map as load_topic_map

_LAZY = {
    "AUX_STREAMS": "_replay",
    "IMU_STAMP_KEY": "_replay",
    "IMU_STAMPS": "_replay",
    "imu_stamp_of": "_replay",
    "STREAM_PRIORITY": "_replay",
    "AuxSamples": "_replay",
    "MergedOrder": "_replay",
    "Message": "_replay",
    "ReplayChunk": "_replay",
    "ReplayEvents": "_replay",
    "ReplayInfo": "_replay",
    "ReplaySteps": "_replay",
    "build_replay_events": "_replay",
    "build_replay_steps": "_replay",
    "imu_dt_at_offset": "_replay",
    "iter_messages": "_replay",
    "iter_replay_chunks": "_replay",
    "load_frames": "_replay",
    "merge_order": "_replay",
    "steps_at_offset": "_replay",
    "PacedReplayer": "_paced",
    "ReplayStats": "_paced",
    "lateness_stats": "_paced",
    "replay_window_ns": "_paced",
}

if TYPE_CHECKING:
    from ._paced import PacedReplayer as PacedReplayer
    from ._paced import ReplayStats as ReplayStats
    from ._paced import lateness_stats as lateness_stats
    from ._paced import replay_window_ns as replay_window_ns
    from ._replay import AUX_STREAMS as AUX_STREAMS
    from ._replay import IMU_STAMP_KEY as IMU_STAMP_KEY
    from ._replay import IMU_STAMPS as IMU_STAMPS
    from ._replay import STREAM_PRIORITY as STREAM_PRIORITY
    from ._replay import AuxSamples as AuxSamples
    from ._replay import MergedOrder as MergedOrder
    from ._replay import Message as Message
    from ._replay import ReplayChunk as ReplayChunk
    from ._replay import ReplayEvents as ReplayEvents
    from ._replay import ReplayInfo as ReplayInfo
    from ._replay import ReplaySteps as ReplaySteps
    from ._replay import build_replay_events as build_replay_events
    from ._replay import build_replay_steps as build_replay_steps
    from ._replay import imu_dt_at_offset as imu_dt_at_offset
    from ._replay import imu_stamp_of as imu_stamp_of
    from ._replay import iter_messages as iter_messages
    from ._replay import iter_replay_chunks as iter_replay_chunks
    from ._replay import load_frames as load_frames
    from ._replay import merge_order as merge_order
    from ._replay import steps_at_offset as steps_at_offset


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + list(_LAZY))
