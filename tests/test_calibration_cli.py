"""CLI: jvslam calibrate flight errors, jvslam overlay on a small written flight."""

from __future__ import annotations

import json

import numpy as np

from jvslam.calibration import Calibration, write_calibration
from jvslam.cli import main


def test_calibrate_flight_missing_file(tmp_path, capsys):
    assert main(["calibrate", "flight", str(tmp_path / "nope.mcap"), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not found" in err[0]


def test_calibrate_flight_bad_pair_interval(tmp_path, capsys):
    """A pair interval outside [0, 5] s is refused in one line before any work."""
    path, _ = _flight(tmp_path)
    assert main(["calibrate", "flight", str(path), "--pair-interval", "9", "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--pair-interval" in err[0]


def _record_cache_and_calibration(monkeypatch, solver: str) -> list[str]:
    """Replace the cache switch and ``jvslam.calibration.<solver>`` by recorders; the solver
    raises a CalibrationError ("stop here") so the command ends right after it."""
    import jvslam._cache
    import jvslam.calibration
    from jvslam.calibration import CalibrationError

    calls: list[str] = []
    monkeypatch.setattr(jvslam._cache, "enable_compilation_cache", lambda: calls.append("cache"))

    def fake(*a, **k):  # noqa: ANN002, ANN003, ANN202
        calls.append("calibrate")
        raise CalibrationError("stop here")

    monkeypatch.setattr(jvslam.calibration, solver, fake)
    return calls


def test_calibrate_flight_enables_compilation_cache(tmp_path, monkeypatch, capsys):
    """The command turns on jvslam's persistent XLA cache before calibrating (as `jvslam run`)."""
    calls = _record_cache_and_calibration(monkeypatch, "calibrate_flight")
    path = tmp_path / "f.mcap"
    path.write_bytes(b"")
    assert main(["calibrate", "flight", str(path), "-q"]) == 2
    assert calls == ["cache", "calibrate"]
    assert "stop here" in capsys.readouterr().err


def test_calibrate_camera_enables_compilation_cache(tmp_path, monkeypatch, capsys):
    """`jvslam calibrate camera` turns the persistent XLA cache on too, after validating."""
    calls = _record_cache_and_calibration(monkeypatch, "calibrate_camera")
    assert main(["calibrate", "camera", str(tmp_path), "--board", "9x6", "-q"]) == 2
    assert calls == ["cache", "calibrate"]
    assert "stop here" in capsys.readouterr().err
    calls.clear()
    assert main(["calibrate", "camera", str(tmp_path), "--board", "nine", "-q"]) == 2
    assert calls == []  # a bad argument is rejected before anything is set up


def test_calibrate_help(capsys):
    assert main(["calibrate"]) == 0
    assert "flight" in capsys.readouterr().out


def _flight(tmp_path):
    from jvslam.io import CameraInfo, Dataset, ImageStream, Stream, write_mcap

    rng = np.random.default_rng(0)
    t = np.arange(0, 2, 0.02) + 0.01
    yaw = 0.2 * t
    q = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], -1)
    ds = Dataset(source="test")
    ds.streams["fc_attitude"] = Stream("fc_attitude", (t * 1e9).astype(np.int64),
                                       {"q_ned_from_body": q})  # fmt: skip
    ds.streams["fc_position"] = Stream("fc_position", (t * 1e9).astype(np.int64),
                                       {"p_ned": np.stack([10 * t, 0 * t, -50 + 0 * t], -1)})  # fmt: skip
    tf = np.arange(0.1, 1.9, 0.1)
    frames = rng.integers(0, 255, (len(tf), 120, 160, 3), dtype=np.uint8)
    ds.images["camera"] = ImageStream((tf * 1e9).astype(np.int64), lambda i: frames[i], 160, 120,
                                      "rgb8")  # fmt: skip
    K = [[100, 0, 79.5], [0, 100, 59.5], [0, 0, 1]]
    ds.camera_info["camera"] = CameraInfo(160, 120, K, np.zeros(5))
    path = write_mcap(ds, tmp_path / "f.mcap")
    R_fwd = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]).T
    pitch = np.radians(-10.0)  # camera 10 deg down: rotate about body y
    Ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    cal = Calibration(160, 120, K, "plumb_bob", np.zeros(5), R_cam_from_body=R_fwd @ Ry.T,
                      t_offset_cam_to_imu=0.05)  # fmt: skip
    return path, write_calibration(tmp_path / "c.yaml", cal)


def test_overlay_writes_pngs_and_mp4(tmp_path, capsys):
    flight, calib = _flight(tmp_path)
    out = tmp_path / "ov"
    rc = main(["overlay", str(flight), "--calibration", str(calib), "--out", str(out),
               "--every", "3", "--json", "-q"])  # fmt: skip
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    pngs = sorted(out.glob("overlay_*.png"))
    assert s["frames"] == len(pngs) == 6
    assert (out / "overlay.mp4").stat().st_size > 0
    import cv2

    img = cv2.imread(str(pngs[0]))
    assert img.shape == (120, 320, 3)  # before | after
    # the horizon is drawn (yellow, BGR (0, 230, 255)) in both panels
    yellow = (img[:, :, 0] < 60) & (img[:, :, 1] > 180) & (img[:, :, 2] > 200)
    assert yellow[:, :160].sum() > 50 and yellow[:, 160:].sum() > 50


def test_overlay_bad_calibration(tmp_path, capsys):
    flight, _ = _flight(tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 160\n")
    assert main(["overlay", str(flight), "--calibration", str(bad), "--out",
                 str(tmp_path / "o"), "-q"]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.yaml" in err[0]
