"""run_slam on a short simulated flight: the RT-SLAM UAV failures (NaN crash, full map stalls),
faults (NaN gyro, black frames, GPS dropout, frozen camera) and the black-frame flight.

One small configuration for every run here (one compilation); slow (rendering + compile)."""

from __future__ import annotations

import numpy as np
import pytest

from jvslam._status import Status
from jvslam.filters import (
    CameraCalibration,
    SlamConfig,
    describe_slam_status,
    prepare_ins_measurements,
    run_ins,
    run_slam,
)
from jvslam.io import build_replay_steps

pytestmark = pytest.mark.slow

CFG = SlamConfig(
    map_capacity=12,
    persistent_capacity=64,
    max_search=12,
    max_update=8,
    max_new_per_step=4,
    max_reactivate_per_step=2,
    # the 7 s flight is the take-off roll: vision from the first frame (the default pauses it
    # below 5 m above the ground plane) so the map machinery is exercised
    min_vision_agl_m=0.0,
)
CHUNK = 48


@pytest.fixture(scope="module")
def sim_ds():
    from jvslam.sim import SimConfig, Simulation

    return Simulation(SimConfig(duration_s=7.0, seed=4)).dataset()


@pytest.fixture(scope="module")
def flight(sim_ds):
    ds = sim_ds
    calib = CameraCalibration.from_dataset_truth(ds)
    steps = build_replay_steps(ds, t_offset_cam_to_imu=calib.t_offset_cam_to_imu)
    meas = prepare_ins_measurements(steps, ds.reference_lla)
    cam = ds.images["camera"]
    frames = np.stack([cam[int(i)] for i in np.asarray(steps.frame_index)])
    gt = ds.streams["gt_pose"]
    t_ns = steps.info.t0_ns + np.round(np.asarray(steps.t) * 1e9).astype(np.int64)
    p_gt = np.stack([np.interp(t_ns, gt.t_ns, gt["p_ned"][:, k]) for k in range(3)], -1)
    return steps, meas, calib, frames, p_gt


@pytest.fixture(scope="module")
def clean(flight):
    steps, meas, calib, frames, _ = flight
    fi = np.asarray(steps.frame_index)
    table = np.zeros(fi.max() + 1, int)
    table[fi] = np.arange(len(fi))
    return run_slam(steps, lambda idx: frames[table[idx]], meas, calib, CFG, chunk=CHUNK)


def test_full_map_keeps_accepting_landmarks(clean):
    """RT-SLAM's map filled after half a circle and stalled; here a full map evicts."""
    out = clean
    assert np.all(np.isfinite(out.robot_mean)) and np.all(np.isfinite(out.pose_cov))
    assert np.all(out.n_active <= CFG.map_capacity)
    full = (out.step_status & int(Status.MAP_FULL)) != 0
    assert np.sum(full) >= 5, describe_slam_status(out)["step"]
    # new landmarks keep arriving while the map is full
    assert np.sum(out.n_new[full]) >= 5
    assert np.sum(out.n_new[len(out.t) // 2 :]) > 0
    assert np.sum(out.n_inliers) > 50
    # ids are unique among the active slots at every step
    for k in range(0, len(out.t), 10):
        ids = out.lm_id[k][out.lm_active[k]]
        assert len(np.unique(ids)) == len(ids)


def test_faults_leave_state_finite_and_status_says_so(flight, clean):
    steps, meas, calib, frames, p_gt = flight
    n = len(steps)
    fi = np.asarray(steps.frame_index)
    # NaN gyro sample (RT-SLAM's NaN crash), black frames, GPS dropout, frozen camera
    nan_steps = [20, 21]
    gyro = np.array(steps.imu_gyro)
    for k in nan_steps:
        gyro[k, 0, 1] = np.nan
    import equinox as eqx

    bad_steps = eqx.tree_at(lambda s: s.imu_gyro, steps, gyro)
    black = [40, 41, 42]
    frozen = list(range(90, 96))
    drop = slice(50, 85)
    gps_valid = np.array(meas.gps_valid)
    gps_valid[drop] = False
    vel_valid = np.array(meas.gps_vel_valid)
    vel_valid[drop] = False
    bad_meas = meas._replace(gps_valid=gps_valid, gps_vel_valid=vel_valid)
    pos = {int(f): k for k, f in enumerate(fi)}

    def load(idx):
        out = []
        for i in idx:
            k = pos[int(i)]
            if k in black:
                out.append(np.zeros_like(frames[k]))
            elif k in frozen:
                out.append(frames[frozen[0] - 1])
            else:
                out.append(frames[k])
        return np.stack(out)

    out = run_slam(bad_steps, load, bad_meas, calib, CFG, chunk=CHUNK)
    assert np.all(np.isfinite(out.robot_mean)) and np.all(np.isfinite(out.robot_cov_diag))
    assert np.all(np.isfinite(out.pose_cov)) and np.all(np.isfinite(out.lm_xyz))
    st = out.step_status
    for k in nan_steps:
        assert st[k] & int(Status.NONFINITE_INPUT), (k, st[k])
    for k in black:
        assert st[k] & int(Status.IMAGE_UNUSABLE), (k, st[k])
        assert out.n_inliers[k] == 0
    for k in frozen:
        assert st[k] & int(Status.FROZEN_IMAGE), (k, st[k])
        assert out.n_inliers[k] == 0
    assert np.all(out.sensor_status[drop, 0] == 0) and np.all(out.nis[drop, 0] == 0)
    # through the dropout the position keeps following the flight (IMU + camera): its error
    # stays at the level of the GPS's own slow error (the absolute error includes it). The
    # covariance is overconfident there (known issue, docs/slam.md): not asserted.
    err = out.robot_mean[drop, 0:3] - p_gt[drop]
    err_clean = clean.robot_mean[drop, 0:3] - p_gt[drop]
    assert np.max(np.linalg.norm(err, axis=1)) < 10.0
    assert np.max(np.linalg.norm(err - err_clean, axis=1)) < 5.0
    # nothing else flagged the clean steps as non-finite
    others = np.setdiff1d(np.arange(n), nan_steps)
    assert not np.any(st[others] & int(Status.NONFINITE_STATE))


def test_without_fc_attitude_the_magnetometer_is_fused_and_a_nan_sample_rejected(sim_ds, flight):
    """No FC attitude: the magnetometer (the simulator's field and hard iron) holds yaw (RMS
    0.50 deg measured; without it 1.29 deg from the take-off course); a NaN sample marked
    valid is rejected with the status saying so and the state stays finite."""
    import json

    from jvslam._quaternion_np import quat_to_rotmat_np
    from jvslam.filters import SENSOR_NAMES, MagnetometerCalibration

    steps, meas, calib, frames, _ = flight
    truth = json.loads(sim_ds.metadata["jvslam.sim.truth"])
    cal = MagnetometerCalibration(
        1e6 * np.asarray(truth["mag_field_ned_t"]), 1e6 * np.asarray(truth["mag_hard_iron_t"])
    )
    k = 30
    mag, mag_valid = np.array(meas.mag_body), np.array(meas.mag_valid)
    mag[k], mag_valid[k] = np.nan, True
    bad = meas._replace(mag_body=mag, mag_valid=mag_valid)
    fi = np.asarray(steps.frame_index)
    table = np.zeros(fi.max() + 1, int)
    table[fi] = np.arange(len(fi))
    cfg = CFG.replace(use_attitude=False)
    out = run_slam(steps, lambda i: frames[table[i]], bad, calib, cfg, chunk=CHUNK, magnetometer=cal)
    assert np.all(np.isfinite(out.robot_mean)) and np.all(np.isfinite(out.robot_cov_diag))
    im, ia = SENSOR_NAMES.index("mag"), SENSOR_NAMES.index("attitude")
    assert out.sensor_status[k, im] & int(Status.NONFINITE_INPUT)
    assert out.step_status[k] & int(Status.NONFINITE_INPUT)
    assert np.mean(out.nis[:, im] > 0) > 0.9 and np.all(out.nis[:, ia] == 0)
    gt = sim_ds.streams["gt_pose"]
    t_ns = steps.info.t0_ns + np.round(np.asarray(steps.t) * 1e9).astype(np.int64)
    j = np.clip(np.searchsorted(gt.t_ns, t_ns), 0, len(gt.t_ns) - 1)
    Re, Rg = quat_to_rotmat_np(out.robot_mean[:, 3:7]), quat_to_rotmat_np(gt["q_ned_from_body"][j])
    d = np.arctan2(Re[:, 1, 0], Re[:, 0, 0]) - np.arctan2(Rg[:, 1, 0], Rg[:, 0, 0])
    yaw_rms = np.degrees(np.sqrt(np.mean(np.angle(np.exp(1j * d)) ** 2)))
    assert yaw_rms < 1.0, yaw_rms


def test_black_flight_follows_telemetry_and_stays_consistent(flight):
    steps, meas, calib, frames, p_gt = flight
    out = run_slam(
        steps, lambda idx: np.zeros((len(idx),) + frames.shape[1:], np.uint8), meas, calib, CFG,
        chunk=CHUNK,
    )
    assert np.all((out.step_status[1:] & int(Status.IMAGE_UNUSABLE)) != 0)
    assert np.all(out.n_active == 0)
    ins = run_ins(steps, meas)
    s = slice(len(steps) // 3, None)
    e_slam = np.sqrt(np.mean(np.sum((out.robot_mean[s, 0:3] - p_gt[s]) ** 2, 1)))
    e_ins = np.sqrt(np.mean(np.sum((ins.mean[s, 0:3] - p_gt[s]) ** 2, 1)))
    # the same sensors as the INS (one stacked update instead of four sequential ones)
    assert e_slam < 1.2 * e_ins + 0.2, (e_slam, e_ins)
    err = out.robot_mean[s, 0:3] - p_gt[s]
    sd = np.sqrt(out.robot_cov_diag[s, 0:3])
    assert np.mean(np.abs(err) < 3 * sd) > 0.9


def test_slam_model_is_run_slams_step_and_its_loss_terms_equal_run_slams_outputs(
    sim_ds, flight, clean
):
    """jvslam.tune.SlamModel replays slam_step itself (not a copy): on the same flight its
    NLL and position-error terms equal those of run_slam's outputs (the gradient of this
    replay against central differences: experiments/slam_grad_check.py, docs/tuning.md)."""
    import jax
    import jax.numpy as jnp

    from jvslam.tune import (
        Loss,
        SlamModel,
        make_objective,
        prepare_slam_flight,
        put_batch,
        slam_param_set,
        stack_flights,
    )

    steps, _, calib, _, _ = flight
    fl = prepare_slam_flight(sim_ds, calib, CFG, settle_s=1.0)
    assert fl.frames.shape[0] == len(steps)
    pset = slam_param_set(CFG, tune=["sigma_pixel", "sigma_gps_h"])
    assert "sigma_attitude" not in pset.names  # the FC attitude error state's white part
    with jax.enable_x64(True):
        batch = put_batch(stack_flights([fl], CHUNK))
        val, _ = make_objective(SlamModel(CFG, chunk=CHUNK), pset, Loss(nll=1.0, position=1.0))
        _, m0 = val(jnp.asarray(pset.to_unconstrained()), batch)
    out = clean
    assert np.sum(out.n_inliers) > 50  # visual updates are part of the replay
    assert np.all(np.isfinite(out.log_likelihood)) and np.sum(out.log_likelihood != 0) > 0
    nll = -np.sum(out.log_likelihood) / np.sum(np.asarray(steps.step_valid))
    np.testing.assert_allclose(float(m0["nll_per_step"]), nll, rtol=1e-9)
    gv = np.asarray(fl.ins.gt_valid)
    e = out.robot_mean[gv, 0:3] - np.asarray(fl.ins.p_gt)[gv]
    rmse = np.sqrt(np.mean(np.sum(e * e, 1)))
    np.testing.assert_allclose(float(m0["position_rmse_m"]), rmse, rtol=1e-9)


def test_flight_without_imu_runs_the_constant_velocity_robot(sim_ds):
    """`jvslam run` on a flight without an IMU stream: the default picks the constant-velocity
    robot (no INS reference: it needs the IMU); the track follows the truth from GPS, FC
    attitude and the camera (measured on this 7 s take-off roll: attitude 2.7 deg RMS vs 1.7
    with the IMU, position 5.3 m, the GPS's own error)."""
    import dataclasses

    from jvslam.pipeline._run import RunError, run_flight

    ds = dataclasses.replace(
        sim_ds, streams={k: v for k, v in sim_ds.streams.items() if k != "imu"}
    )
    with pytest.raises(RunError, match="no IMU stream"):
        run_flight(ds, calibration="truth", config=CFG.replace(motion_model="inertial"),
                   progress=False, log=lambda m: None)
    s = run_flight(ds, calibration="truth", config=CFG, progress=False, settle_s=0.0,
                   log=lambda m: None)
    assert s["motion_model"] == "constant_velocity" and s["mode"] == "gps-aided, no IMU"
    assert "ins" not in s["metrics"] and "slam" in s["metrics"]
    m = s["metrics"]["slam"]
    assert np.isfinite(m["attitude_rmse_deg"]) and m["attitude_rmse_deg"] < 5.0
    assert m["ate_none"]["rmse"] < 9.0
    assert s["status"].get("nonfinite_state", 0) == 0
    assert s["map"]["n_new"] > 10, s["map"]
