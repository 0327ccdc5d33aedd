"""Chessboard calibration: vs cv2.calibrateCamera on the same corners, a synthetic RT-SLAM
radial camera recovered, a board that is never found."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from jvslam.calibration import (
    BoardObservations,
    CalibrationError,
    board_points,
    calibrate_camera,
    find_board_corners,
)

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
BOARD_DIR = DATA / "calibration" / "opencv-chessboard-left"


@pytest.mark.slow
@pytest.mark.skipif(not BOARD_DIR.is_dir(), reason="shared data absent")
def test_matches_opencv_on_same_corners():
    obs = find_board_corners(BOARD_DIR, (9, 6), 0.025)
    assert len(obs.names) == 13 and not obs.rejected
    res = calibrate_camera(observations=obs)
    rms, K, D, _, _ = cv2.calibrateCamera(
        [obs.object_points.astype(np.float32)] * 13, [c.astype(np.float32) for c in obs.corners],
        obs.size, None, None,
    )  # fmt: skip
    ours = np.array([res.fx, res.fy, res.cx, res.cy])
    ref = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    np.testing.assert_allclose(ours, ref, rtol=2e-3)  # acceptance: 0.2 %
    np.testing.assert_allclose(ours, ref, rtol=1e-5)  # measured: ~4e-8 relative
    assert abs(res.rms_px / rms - 1) < 0.01
    np.testing.assert_allclose(res.distortion, D.ravel(), atol=1e-4)
    # stds are positive and small; per-image residuals for every used image
    assert all(0 < res.std[k] < 5 for k in ("fx", "fy", "cx", "cy"))
    assert set(res.per_image_rms_px) == set(obs.names)
    # conversion to the RT-SLAM model reports its pixel error over the image
    assert res.conversion is not None and 0 < res.conversion["max_px"] < 3
    cal = res.to_calibration()
    assert cal.distortion_model == "radtan" and cal.std["fx"] == res.std["fx"]


def test_recovers_synthetic_radial_camera():
    rng = np.random.default_rng(0)
    K = np.array([[520.0, 0, 318.0], [0, 515.0, 242.0], [0, 0, 1]])
    k = np.array([-0.21, 0.05, -0.004])
    obj = board_points((9, 6), 0.03)
    corners = []
    for _ in range(10):
        rv = rng.normal(0, 0.35, 3)
        tv = np.array([rng.uniform(-0.15, 0.0), rng.uniform(-0.12, 0.0), rng.uniform(0.35, 0.6)])
        uv, _ = cv2.projectPoints(obj, rv, tv, K, np.array([k[0], k[1], 0, 0, k[2]]))
        corners.append(uv.reshape(-1, 2) + rng.normal(0, 0.05, (obj.shape[0], 2)))
    obs = BoardObservations([f"v{i}" for i in range(10)], np.stack(corners), obj, (640, 480))
    res = calibrate_camera(observations=obs, model="radial", radial_terms=3)
    np.testing.assert_allclose([res.fx, res.fy, res.cx, res.cy], [520, 515, 318, 242], atol=1.0)
    np.testing.assert_allclose(res.distortion[:2], k[:2], atol=0.02)
    assert res.rms_px < 0.1


def test_board_never_found(tmp_path):
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((120, 160), 128, np.uint8))
    with pytest.raises(CalibrationError, match="found in none"):
        find_board_corners(tmp_path, (9, 6))
    with pytest.raises(CalibrationError, match="no images"):
        find_board_corners(_empty(tmp_path), (9, 6))


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_cli_camera_errors(tmp_path, capsys):
    from jvslam.cli import main

    assert main(["calibrate", "camera", str(tmp_path / "nope")]) == 2
    assert "not found" in capsys.readouterr().err
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((120, 160), 128, np.uint8))
    assert main(["calibrate", "camera", str(tmp_path), "--board", "9x6", "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "found in none" in err[0]
