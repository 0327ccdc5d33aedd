"""``jvslam run`` end to end on a short simulated flight, and its one-line errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import small_sim_config


@pytest.fixture(scope="module")
def short_flight(tmp_path_factory):
    from jvslam.sim import write_simulated_flight

    path = tmp_path_factory.mktemp("run") / "short.mcap"
    # 12 s: take-off roll and the start of the climb, 160x120 camera
    write_simulated_flight(small_sim_config(duration_s=12.0, seed=3), path, progress=False)
    return path


def _run(argv, capsys):
    from jvslam.cli import main

    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.slow
def test_run_writes_every_output_and_scores_through_eval(short_flight, tmp_path, capsys):
    out = tmp_path / "out"
    status = Path("/proc/self/status")
    vm = status.read_text().splitlines() if sys.platform.startswith("linux") else []
    rss_before = next((int(ln.split()[1]) / 1024 for ln in vm if ln.startswith("VmRSS:")), 0.0)
    rc, stdout, err = _run(
        ["run", str(short_flight), "--calibration", "truth", "--out", str(out), "--json", "-q"],
        capsys,
    )
    assert rc == 0, err
    s = json.loads(stdout)
    for f in ("trajectory.tum", "slam.mcap", "summary.json", "frames.csv", "diagnostics.npz"):
        assert (out / f).exists(), f
    assert s == json.loads((out / "summary.json").read_text()) | {"timings": s["timings"]}
    assert s["frames"] > 100 and s["mode"] == "gps-aided"
    # the peak memory reported is the process's own (getrusage): at least what it held before
    # the run, at most its peak so far
    from jvslam.pipeline._run import peak_rss_mb

    assert rss_before <= s["timings"]["peak_rss_mb"] <= peak_rss_mb()
    # the estimate never left the finite numbers, and the file holds every frame
    d = np.load(out / "diagnostics.npz")
    assert np.all(np.isfinite(d["robot_mean"]))
    assert s["status"].get("nonfinite_state", 0) == 0
    # the 12 s flight is the take-off roll and the start of the climb: by default vision waits
    # until the camera is 5 m above the ground plane (LOW_ALTITUDE) and makes no update,
    # creates no landmark before that
    from jvslam._status import Status

    low = (d["step_status"] & int(Status.LOW_ALTITUDE)) != 0
    assert s["status"]["low_altitude"] == int(np.sum(low[d["step_valid"]])) > 0
    assert np.all(d["n_inliers"][low] == 0) and np.all(d["n_new"][low] == 0)
    # the TUM file is what evo reads, and the ATE printed is evo's number on it
    from evo.core import metrics, sync
    from evo.tools import file_interface

    from jvslam import eval as jev
    from jvslam.io import read_mcap
    from jvslam.pipeline import ground_truth

    est = file_interface.read_tum_trajectory_file(str(out / "trajectory.tum"))
    assert est.num_poses == s["frames"]
    ds = read_mcap(short_flight)
    gt = ground_truth(ds)
    assert gt is not None
    # the run's scores are computed with interpolated ground truth: rebuild them with evo from
    # the same interpolation and compare the ATE without alignment (settle period excluded)
    t_est = est.timestamps
    t0 = t_est[0] + 5.0
    keep = t_est >= t0
    g = jev.interpolate(
        jev.Trajectory(gt.t_ns * 1e-9, gt.p_ned, gt.q), t_est[keep], extrapolate=False
    )
    from evo.core.trajectory import PoseTrajectory3D

    ref = PoseTrajectory3D(g.p, g.q, g.t)
    est_k = PoseTrajectory3D(est.positions_xyz[keep], est.orientations_quat_wxyz[keep], t_est[keep])
    ref, est_k = sync.associate_trajectories(ref, est_k, max_diff=1e-3)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est_k))
    rmse = ape.get_statistic(metrics.StatisticsType.rmse)
    assert s["metrics"]["slam"]["ate_none"]["rmse"] == pytest.approx(rmse, rel=1e-6)
    for name in ("slam", "ins", "gps"):
        assert np.isfinite(s["metrics"][name]["ate_se3"]["rmse"])
    assert set(s["ratios"]) >= {"ate_se3_slam_over_gps", "ate_se3_slam_over_ins"}


def test_run_errors_are_one_line(tmp_path, capsys):
    rc, _, err = _run(["run", str(tmp_path / "missing.mcap"), "--out", str(tmp_path)], capsys)
    assert rc == 2 and err.count("\n") == 1 and "missing.mcap" in err
    # --calibration truth on a file without the simulator's metadata
    from jvslam.io import Dataset, ImageStream, Stream, write_mcap

    t = 1_000_000_000 + np.arange(20) * 50_000_000
    ds = Dataset(
        streams={
            "imu": Stream("imu", t, {"accel": np.zeros((20, 3)), "gyro": np.zeros((20, 3))})
        },
        images={
            "camera": ImageStream(t, lambda i: np.zeros((48, 64, 3), np.uint8), 64, 48, "rgb8")
        },
    )
    p = tmp_path / "plain.mcap"
    write_mcap(ds, p)
    rc, _, err = _run(["run", str(p), "--calibration", "truth", "--out", str(tmp_path)], capsys)
    assert rc == 2 and err.count("\n") == 1 and "truth" in err
    rc, _, err = _run(
        ["run", str(p), "--calibration", str(tmp_path / "nope.yaml"), "--out", str(tmp_path)],
        capsys,
    )
    assert rc == 2 and "nope.yaml" in err


def test_write_config_round_trip(tmp_path, capsys):
    from jvslam.filters import SlamConfig

    p = tmp_path / "slam.toml"
    rc, _, _ = _run(["run", "--write-config", str(p), str(tmp_path)], capsys)
    assert rc == 0
    assert SlamConfig.from_toml(p) == SlamConfig()
