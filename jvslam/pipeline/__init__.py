"""The application layer: a whole SLAM run over a flight file, its outputs and its scores.

The imperative shell around the pure filters: reads the flight, resolves the calibration,
runs :func:`jvslam.filters.run_slam` (and the INS-only and GPS-only references), scores them
against ground truth through :mod:`jvslam.eval`, and writes ``trajectory.tum``, a Foxglove MCAP,
``summary.json``, per-frame diagnostics and plots. ``jvslam run`` is a thin CLI over it.
"""

from ._foxglove import FoxgloveFrame as FoxgloveFrame
from ._foxglove import write_foxglove_mcap as write_foxglove_mcap
from ._plots import plot_camera_view as plot_camera_view
from ._plots import plot_errors as plot_errors
from ._plots import plot_map_3d as plot_map_3d
from ._run import RunError as RunError
from ._run import resolve_calibration as resolve_calibration
from ._run import run_flight as run_flight
from ._run import score_run as score_run
from ._truth import PoseTrack as PoseTrack
from ._truth import fc_attitude_track as fc_attitude_track
from ._truth import gps_track as gps_track
from ._truth import ground_truth as ground_truth
from ._truth import interpolate_track as interpolate_track
