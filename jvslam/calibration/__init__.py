"""Calibration (docs/calibration.md): the camera-telemetry time offset, the camera mount
rotation and the focal length from a flight (target-free, from flow and gyro or attitude),
intrinsics and distortion from chessboard images, the magnetometer's field and hard-iron
offset against an attitude reference, and the calibration file shared with OpenCV and ROS.
"""

from ._chessboard import BoardObservations as BoardObservations
from ._chessboard import CameraCalibrationResult as CameraCalibrationResult
from ._chessboard import board_points as board_points
from ._chessboard import calibrate_camera as calibrate_camera
from ._chessboard import find_board_corners as find_board_corners
from ._file import Calibration as Calibration
from ._file import CalibrationError as CalibrationError
from ._file import read_calibration as read_calibration
from ._file import write_calibration as write_calibration
from ._flight import CameraRotations as CameraRotations
from ._flight import FlightCalibration as FlightCalibration
from ._flight import calibrate_flight as calibrate_flight
from ._flight import rotation_error_deg as rotation_error_deg
from ._magnetometer import MagnetometerFit as MagnetometerFit
from ._magnetometer import calibrate_magnetometer as calibrate_magnetometer
from ._magnetometer import fit_magnetometer as fit_magnetometer
