"""Deterministic simulated UAV flights with ground truth: trajectory, rendered terrain, telemetry.

``simulate_flight(SimConfig(...))`` gives a ``jvslam.io.Dataset`` (frames render lazily),
``write_simulated_flight(cfg, "flight.mcap")`` writes it, ``Simulation`` exposes the truth, the
scene and the cameras, ``render_frame`` / ``ground_truth_flow`` render any pose. See
docs/simulator.md.
"""

from ._config import SimConfig as SimConfig
from ._flight import R_BODY_FROM_CAM_FORWARD as R_BODY_FROM_CAM_FORWARD
from ._flight import Simulation as Simulation
from ._flight import frame_count as frame_count
from ._flight import make_camera as make_camera
from ._flight import simulate_flight as simulate_flight
from ._flight import write_simulated_flight as write_simulated_flight
from ._flight import write_simulated_flight_dataset as write_simulated_flight_dataset
from ._parallel import choose_mode as choose_mode
from ._scene import Scene as Scene
from ._scene import camera_rays as camera_rays
from ._scene import ground_truth_flow as ground_truth_flow
from ._scene import make_scene as make_scene
from ._scene import render_exposure as render_exposure
from ._scene import render_frame as render_frame
from ._scene import render_frames as render_frames
from ._scene import terrain_height as terrain_height
from ._trajectory import GRAVITY as GRAVITY
from ._trajectory import Trajectory as Trajectory
from ._trajectory import make_trajectory as make_trajectory
