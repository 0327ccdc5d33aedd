"""Importers for the data people really have; each returns a :class:`jvslam.io.Dataset`.

- :func:`import_video` - mp4/mov/avi frames with real per-frame timestamps (+ telemetry CSV)
- :func:`import_telemetry_csv` - flight-controller CSV with a unit-aware column map
- :func:`import_gopro` / :func:`import_gpmf_raw` - GoPro GPMF telemetry (own KLV parser)
- :func:`import_px4_ulog` - PX4 ULog via pyulog
- :func:`import_euroc` - EuRoC / ASL ``mav0`` folders
- :func:`import_rosbag` - ROS 2 MCAP, rosbag2 folders, ROS 1 bags (via ``read_mcap``)
- :func:`import_camera` - camera / logger IMU of any format telemetry-parser reads
- :func:`import_opl` - OpenPilot / LibrePilot GCS logs (.opl, UAVTalk) + UAVObject XMLs

See docs/importers.md.
"""

from ._camera import R_FRD_FROM_NORMALIZED as R_FRD_FROM_NORMALIZED
from ._camera import import_camera as import_camera
from ._csv import DEFAULT_COLUMNS as DEFAULT_COLUMNS
from ._csv import UNITS as UNITS
from ._csv import import_telemetry_csv as import_telemetry_csv
from ._csv import load_column_map as load_column_map
from ._euroc import import_euroc as import_euroc
from ._euroc import read_euroc_sensor_yaml as read_euroc_sensor_yaml
from ._gpmf import R_FRD_FROM_GOPRO as R_FRD_FROM_GOPRO
from ._gpmf import GpmfStream as GpmfStream
from ._gpmf import Klv as Klv
from ._gpmf import apply_orin as apply_orin
from ._gpmf import gopro_quat_to_frd as gopro_quat_to_frd
from ._gpmf import gpmd_payloads as gpmd_payloads
from ._gpmf import import_gopro as import_gopro
from ._gpmf import import_gpmf_raw as import_gpmf_raw
from ._gpmf import mp4_track_samples as mp4_track_samples
from ._gpmf import parse_gpmf_payload as parse_gpmf_payload
from ._gpmf import stream_times_ns as stream_times_ns
from ._gpmf import walk_gpmf as walk_gpmf
from ._opl import format_opl_summary as format_opl_summary
from ._opl import import_opl as import_opl
from ._opl import opl_summary as opl_summary
from ._opl import parse_uavtalk as parse_uavtalk
from ._opl import read_opl_records as read_opl_records
from ._px4 import import_px4_ulog as import_px4_ulog
from ._px4 import px4_topics_to_dataset as px4_topics_to_dataset
from ._rosbag import import_rosbag as import_rosbag
from ._summary import format_summary as format_summary
from ._summary import summarize as summarize
from ._uavobjects import UAVObjectDef as UAVObjectDef
from ._uavobjects import UAVObjectSet as UAVObjectSet
from ._uavobjects import read_uavobject_definitions as read_uavobject_definitions
from ._uavobjects import uavobject_id as uavobject_id
from ._video import VideoInfo as VideoInfo
from ._video import import_video as import_video
from ._video import probe_video as probe_video
from ._video import video_image_stream as video_image_stream
