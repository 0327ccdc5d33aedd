"""The calibration YAML: round trip, OpenCV FileStorage and PyYAML read it, bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from jvslam.calibration import Calibration, CalibrationError, read_calibration, write_calibration
from jvslam.models import so3_exp

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def _calib() -> Calibration:
    R = np.asarray(so3_exp(np.array([0.3, -0.2, 0.1])), np.float64)
    return Calibration(
        640, 480, [[522.4, 0, 323.8], [0, 521.7, 236.1], [0, 0, 1]], "plumb_bob",
        [-0.112, 0.031, 0.0007, -0.0004, -0.003], R_cam_from_body=R,
        p_cam_in_body=[0.12, 0.01, 0.04], t_offset_cam_to_imu=-0.123456789,
        std={"t_offset_cam_to_imu": 1.5e-4, "R_cam_from_body": [1e-3, 2e-3, 3e-3], "fx": 0.4},
        info={"rms_px": 0.25, "source": "test \"quoted\"", "n_pairs": 12},
    )  # fmt: skip


def test_round_trip(tmp_path):
    c = _calib()
    p = write_calibration(tmp_path / "c.yaml", c)
    r = read_calibration(p)
    assert (r.width, r.height, r.distortion_model) == (640, 480, "radtan")
    np.testing.assert_array_equal(r.K, c.K)
    np.testing.assert_array_equal(r.distortion, c.distortion)
    np.testing.assert_array_equal(r.R_cam_from_body, c.R_cam_from_body)
    np.testing.assert_array_equal(r.p_cam_in_body, c.p_cam_in_body)
    assert r.t_offset_cam_to_imu == c.t_offset_cam_to_imu
    assert r.std["t_offset_cam_to_imu"] == 1.5e-4
    np.testing.assert_array_equal(r.std["R_cam_from_body"], [1e-3, 2e-3, 3e-3])
    assert r.info["rms_px"] == 0.25 and r.info["n_pairs"] == 12
    assert r.info["source"] == 'test "quoted"'
    cam = r.camera()
    uv, ok = cam.project(np.array([0.1, -0.05, 1.0]))
    K, d = cam.to_opencv()
    ref, _ = cv2.projectPoints(np.array([[0.1, -0.05, 1.0]]), np.zeros(3), np.zeros(3), K, d)
    np.testing.assert_allclose(np.asarray(uv), ref.reshape(2), atol=1e-4)


def test_opencv_filestorage_reads_it(tmp_path):
    c = _calib()
    p = write_calibration(tmp_path / "c.yaml", c)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    assert int(fs.getNode("image_width").real()) == 640
    assert int(fs.getNode("image_height").real()) == 480
    d = fs.getNode("camera_matrix").getNode("data")
    np.testing.assert_array_equal([d.at(i).real() for i in range(d.size())], c.K.ravel())
    assert fs.getNode("distortion_model").string() == "plumb_bob"
    dd = fs.getNode("distortion_coefficients").getNode("data")
    np.testing.assert_array_equal([dd.at(i).real() for i in range(dd.size())], c.distortion)
    assert fs.getNode("t_offset_cam_to_imu").real() == c.t_offset_cam_to_imu
    assert fs.getNode("timeshift_cam_imu").real() == c.t_offset_cam_to_imu
    assert "t_imu = t_cam + t_offset_cam_to_imu" in fs.getNode(
        "t_offset_cam_to_imu_convention"
    ).string()
    fs.release()


def test_ros_camera_info_layout(tmp_path):
    yaml = pytest.importorskip("yaml")
    c = _calib()
    d = yaml.safe_load(write_calibration(tmp_path / "c.yaml", c).read_text())
    # the keys camera_calibration_parsers (ROS) reads
    for k in ("image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
              "distortion_coefficients", "rectification_matrix", "projection_matrix"):  # fmt: skip
        assert k in d
    assert d["camera_matrix"]["rows"] == 3 and d["camera_matrix"]["cols"] == 3
    np.testing.assert_array_equal(d["camera_matrix"]["data"], c.K.ravel())
    assert d["distortion_coefficients"]["cols"] == 5
    np.testing.assert_array_equal(np.reshape(d["projection_matrix"]["data"], (3, 4))[:, :3], c.K)
    np.testing.assert_array_equal(np.reshape(d["R_cam_from_body"]["data"], (3, 3)),
                                  c.R_cam_from_body)  # fmt: skip


def test_radial_with_correction_round_trip(tmp_path):
    c = Calibration(640, 480, np.diag([500.0, 500.0, 1.0]) + [[0, 0, 320], [0, 0, 240], [0, 0, 0]],
                    "radial", [-0.2, 0.05, 0.01], correction=[0.2, 0.01, 0.02])  # fmt: skip
    r = read_calibration(write_calibration(tmp_path / "r.yaml", c))
    assert r.distortion_model == "radial" and r.R_cam_from_body is None
    assert r.t_offset_cam_to_imu is None
    np.testing.assert_array_equal(r.correction, c.correction)
    cam = r.camera()
    np.testing.assert_allclose(np.asarray(cam.distortion.correction), c.correction)


@pytest.mark.skipif(
    not (DATA / "calibration/opencv-chessboard-left").is_dir(), reason="shared data absent"
)
def test_reads_opencv_written_file():
    r = read_calibration(DATA / "calibration/opencv-chessboard-left/left_intrinsics.yml")
    assert (r.width, r.height) == (640, 480)
    assert abs(r.fx - 535.91573396163199) < 1e-9
    assert r.distortion.shape == (5,) and r.distortion_model == "radtan"


def test_bad_files(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        read_calibration(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 640\nimage_height: [\n")
    with pytest.raises(CalibrationError, match="bad.yaml"):
        read_calibration(bad)
    nok = tmp_path / "nok.yaml"
    nok.write_text("image_width: 640\nimage_height: 480\n")
    with pytest.raises(CalibrationError, match="camera_matrix"):
        read_calibration(nok)
    with pytest.raises(CalibrationError, match="rotation"):
        Calibration(640, 480, np.eye(3), "none", [], R_cam_from_body=2 * np.eye(3))
