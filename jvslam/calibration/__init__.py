"""Calibration (docs/calibration.md): the camera-telemetry time offset, the camera mount
rotation and the focal length from a flight (target-free, from flow and gyro or attitude),
intrinsics and distortion from chessboard images, and the calibration file shared with OpenCV
and ROS.
"""

from ._file import Calibration as Calibration
from ._file import CalibrationError as CalibrationError
from ._file import read_calibration as read_calibration
from ._file import write_calibration as write_calibration
