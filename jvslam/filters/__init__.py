"""Filters: EKF algebra, the aided INS and the EKF-SLAM over the fixed-shape replay.

Sensors only form ``(H, r, R)`` (or ``P H^T`` and ``H P H^T`` from Jacobian blocks); the EKF
algebra (:func:`ekf_update`, :func:`ekf_update_columns`, :func:`ekf_update_factored`) does the
rest with masks, gates and status bits. :class:`StateLayout` names the state blocks.
"""

from ._ekf import Gaussian as Gaussian
from ._ekf import UpdateInfo as UpdateInfo
from ._ekf import chi2_threshold as chi2_threshold
from ._ekf import ekf_predict as ekf_predict
from ._ekf import ekf_update as ekf_update
from ._ekf import ekf_update_columns as ekf_update_columns
from ._ekf import ekf_update_factored as ekf_update_factored
from ._ekf import gated_exponent as gated_exponent
from ._ins import INS_BARO_BIAS as INS_BARO_BIAS
from ._ins import INS_GPS_ERROR as INS_GPS_ERROR
from ._ins import INS_STATE_DIM as INS_STATE_DIM
from ._ins import INS_UPDATERS as INS_UPDATERS
from ._ins import AttitudeUpdater as AttitudeUpdater
from ._ins import BaroUpdater as BaroUpdater
from ._ins import GpsPositionUpdater as GpsPositionUpdater
from ._ins import GpsVelocityUpdater as GpsVelocityUpdater
from ._ins import InsInputs as InsInputs
from ._ins import InsMeasurements as InsMeasurements
from ._ins import InsNoise as InsNoise
from ._ins import InsOutput as InsOutput
from ._ins import MagnetometerCalibration as MagnetometerCalibration
from ._ins import MagnetometerUpdater as MagnetometerUpdater
from ._ins import RobotUpdater as RobotUpdater
from ._ins import apply_robot_updates as apply_robot_updates
from ._ins import describe_ins_status as describe_ins_status
from ._ins import initial_ins_belief as initial_ins_belief
from ._ins import ins_inputs as ins_inputs
from ._ins import ins_negative_log_likelihood as ins_negative_log_likelihood
from ._ins import ins_process as ins_process
from ._ins import prepare_ins_measurements as prepare_ins_measurements
from ._ins import robot_update as robot_update
from ._ins import run_ins as run_ins
from ._ins import with_mag_columns as with_mag_columns
from ._slam import SENSOR_NAMES as SENSOR_NAMES
from ._slam import LandmarkSlots as LandmarkSlots
from ._slam import PersistentMap as PersistentMap
from ._slam import SlamOutput as SlamOutput
from ._slam import SlamState as SlamState
from ._slam import SlamStepInputs as SlamStepInputs
from ._slam import describe_slam_status as describe_slam_status
from ._slam import detect_corners as detect_corners
from ._slam import initial_slam_state as initial_slam_state
from ._slam import mag_in_use as mag_in_use
from ._slam import mag_wanted as mag_wanted
from ._slam import resolve_motion_model as resolve_motion_model
from ._slam import run_slam as run_slam
from ._slam import slam_layout as slam_layout
from ._slam import slam_step as slam_step
from ._slam import visual_block_products as visual_block_products
from ._slam_config import CameraCalibration as CameraCalibration
from ._slam_config import SlamConfig as SlamConfig
from ._state import INS_LAYOUT as INS_LAYOUT
from ._state import StateLayout as StateLayout
from ._state import normalise_quaternion_block as normalise_quaternion_block
from ._state import propagate_robot_block as propagate_robot_block
