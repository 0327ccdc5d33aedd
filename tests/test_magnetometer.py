"""Magnetometer: the field / hard-iron fit against an attitude reference, the EKF update's
Jacobian, and the INS without FC attitude with and without it (issue 11)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam._quaternion_np import euler_to_quat_np, quat_to_rotmat_np
from jvslam._status import Status
from jvslam.calibration import CalibrationError, calibrate_magnetometer, fit_magnetometer
from jvslam.filters import (
    INS_LAYOUT,
    INS_UPDATERS,
    MagnetometerCalibration,
    MagnetometerUpdater,
    SlamConfig,
    initial_ins_belief,
    mag_in_use,
    prepare_ins_measurements,
    run_ins,
    with_mag_columns,
)

FIELD = np.array([21.0, 1.5, 42.0])  # uT NED
HARD = np.array([3.0, -2.0, 1.2])  # uT body


def _synthetic(n, rng, roll_pitch_deg=25.0, yaw_span_deg=360.0, noise=0.3):
    rpy = np.stack(
        [
            np.radians(rng.uniform(-roll_pitch_deg, roll_pitch_deg, n)),
            np.radians(rng.uniform(-roll_pitch_deg, roll_pitch_deg, n)),
            np.radians(rng.uniform(0.0, yaw_span_deg, n)),
        ],
        -1,
    )
    q = euler_to_quat_np(rpy)
    R = quat_to_rotmat_np(q)
    z = np.einsum("nji,j->ni", R, FIELD) + HARD + noise * rng.standard_normal((n, 3))
    return q, z


def test_fit_recovers_field_and_hard_iron_within_its_std():
    rng = np.random.default_rng(0)
    q, z = _synthetic(3000, rng)
    fit = fit_magnetometer(q, z)
    err = np.concatenate([fit.field_ned_ut - FIELD, fit.hard_iron_ut - HARD])
    std = np.concatenate([fit.field_ned_std_ut, fit.hard_iron_std_ut])
    assert np.all(np.abs(err) < 4.0 * std), (err, std)
    assert np.all(np.abs(err) < 0.05)
    assert fit.residual_rms_ut == pytest.approx(0.3, rel=0.1)
    assert fit.heading_span_deg > 350.0 and fit.n_used >= 2990  # 4-sigma clip: a few drops
    assert fit.declination_deg == pytest.approx(np.degrees(np.arctan2(1.5, 21.0)), abs=0.2)


def test_fit_drops_spikes_and_flags_a_narrow_heading_span():
    rng = np.random.default_rng(1)
    q, z = _synthetic(2000, rng)
    bad = rng.choice(2000, 100, replace=False)
    z[bad] += rng.normal(0.0, 30.0, (100, 3))  # motor-current spikes
    fit = fit_magnetometer(q, z)
    assert fit.n_used <= 1910 and fit.n_used >= 1800
    assert np.linalg.norm(fit.field_ned_ut - FIELD) < 0.1
    assert np.linalg.norm(fit.hard_iron_ut - HARD) < 0.1
    q2, z2 = _synthetic(2000, rng, yaw_span_deg=60.0)
    assert fit_magnetometer(q2, z2).heading_span_deg < 65.0


def test_level_flight_observes_the_sum_of_vertical_field_and_offset():
    """Without bank or pitch only m_down + b_z is observable: the fit gets the sum right and
    the prior splits it."""
    rng = np.random.default_rng(2)
    q, z = _synthetic(2000, rng, roll_pitch_deg=0.0)
    fit = fit_magnetometer(q, z, hard_iron_prior_ut=5.0)
    assert fit.field_ned_ut[2] + fit.hard_iron_ut[2] == pytest.approx(FIELD[2] + HARD[2], abs=0.05)
    assert np.allclose(fit.field_ned_ut[:2], FIELD[:2], atol=0.05)
    assert fit.tilt_std_deg < 1e-6


def test_fit_errors_are_clear():
    with pytest.raises(CalibrationError, match="finite attitude"):
        fit_magnetometer(np.full((10, 4), np.nan), np.zeros((10, 3)))
    with pytest.raises(CalibrationError, match=r"\(N, 4\)"):
        fit_magnetometer(np.zeros((10, 3)), np.zeros((10, 3)))


@pytest.fixture(scope="module")
def sim():
    from jvslam.io import build_replay_steps
    from jvslam.sim import SimConfig, simulate_flight

    ds = simulate_flight(SimConfig(duration_s=90.0, seed=11))
    steps = build_replay_steps(ds)
    meas = prepare_ins_measurements(steps, ds.reference_lla)
    truth = json.loads(ds.metadata["jvslam.sim.truth"])
    true = MagnetometerCalibration(
        1e6 * np.asarray(truth["mag_field_ned_t"]), 1e6 * np.asarray(truth["mag_hard_iron_t"])
    )
    return ds, steps, meas, true


def test_calibrate_against_ground_truth_attitude_recovers_the_simulator(sim):
    ds, _, _, true = sim
    gt = ds.streams["gt_pose"]
    fit = calibrate_magnetometer(ds, (gt.t_ns, gt["q_ned_from_body"]))
    assert np.allclose(fit.field_ned_ut, true.field_ned_ut, atol=0.05)
    assert np.allclose(fit.hard_iron_ut, true.hard_iron_ut, atol=0.05)
    # against the FC attitude: its own slowly wandering error goes into the field direction
    fc = calibrate_magnetometer(ds)
    assert fc.source == "flight-controller attitude"
    assert abs(fc.declination_deg - np.degrees(np.arctan2(*true.field_ned_ut[1::-1]))) < 4.0
    with pytest.raises(CalibrationError, match="no 'mag' stream"):
        from jvslam.io import Dataset

        calibrate_magnetometer(Dataset(streams={}, source="empty"))


def test_magnetometer_jacobian_matches_finite_differences(sim):
    from jvslam.filters import ins_inputs

    _, steps, meas, true = sim
    with jax.enable_x64(True):
        inp = jax.tree.map(lambda a: a[40], ins_inputs(steps, meas, jnp.float64))
        inp = inp._replace(mag_age=jnp.asarray(0.02))
        x = jnp.asarray(initial_ins_belief(meas).mean)
        x = x.at[3:7].set(jnp.asarray(euler_to_quat_np(np.radians([5.0, -8.0, 130.0]))))
        x = x.at[16:19].set(jnp.asarray([1e-3, -2e-3, 5e-4]))
        u = MagnetometerUpdater(true)
        cols = INS_LAYOUT.indices(*u.columns)

        def res(xc):
            return u.residual(x.at[cols].set(xc), inp, INS_LAYOUT)

        J = jax.jacfwd(res)(x[cols])
        h = 1e-6
        fd = np.stack(
            [
                (np.asarray(res(x[cols].at[k].add(h))) - np.asarray(res(x[cols].at[k].add(-h))))
                / (2 * h)
                for k in range(len(cols))
            ],
            -1,
        )
        assert np.allclose(np.asarray(J), fd, atol=1e-5 * np.abs(fd).max())


def _yaw_err_deg(q_est, q_gt):
    Re, Rg = quat_to_rotmat_np(q_est), quat_to_rotmat_np(q_gt)
    d = np.arctan2(Re[:, 1, 0], Re[:, 0, 0]) - np.arctan2(Rg[:, 1, 0], Rg[:, 0, 0])
    return np.degrees(np.abs(np.angle(np.exp(1j * d))))


def test_ins_without_fc_attitude_gets_yaw_from_the_magnetometer(sim):
    """Yaw comes from the GPS velocity only once the flight turns; the magnetometer gives it
    from the start, and a NaN sample marked valid is rejected with the status saying so."""
    from jvslam.cli._demo_cmd import _interp_gt
    from jvslam.filters._slam import _initial_without_attitude

    ds, steps, meas, true = sim
    no_att = meas._replace(attitude_valid=np.zeros_like(meas.attitude_valid))
    cfg = SlamConfig(use_attitude=False)
    base = tuple(u for u in INS_UPDATERS if u.name != "attitude")
    t = np.asarray(steps.t)
    gt = _interp_gt(ds.streams["gt_pose"], steps.info.t0_ns, t)
    b0 = _initial_without_attitude(initial_ins_belief(no_att), steps, no_att, cfg)
    out0 = run_ins(steps, no_att, belief0=b0, updaters=base)
    bad = no_att._replace(mag_body=np.array(no_att.mag_body), mag_valid=np.array(no_att.mag_valid))
    k = 200
    bad.mag_body[k] = np.nan
    bad.mag_valid[k] = True
    b1 = _initial_without_attitude(initial_ins_belief(bad), steps, bad, cfg, true)
    out1 = run_ins(steps, bad, belief0=b1, updaters=base + (MagnetometerUpdater(true),))
    assert np.all(np.isfinite(out1.mean)) and np.all(np.isfinite(out1.cov_diag))
    assert out1.status[k, 3] & int(Status.NONFINITE_INPUT)
    assert np.sum((out1.status[:, 3] & int(Status.NONFINITE_INPUT)) != 0) == 1
    e0 = _yaw_err_deg(np.asarray(out0.mean)[:, 3:7], np.asarray(gt.q))
    e1 = _yaw_err_deg(np.asarray(out1.mean)[:, 3:7], np.asarray(gt.q))
    first = t < t[0] + 20.0
    assert np.sqrt(np.mean(e1[first] ** 2)) < 0.5 * np.sqrt(np.mean(e0[first] ** 2))
    assert np.sqrt(np.mean(e1[~first] ** 2)) < 0.5


def test_mag_in_use_follows_the_fc_attitude():
    n = 5
    z3, ok = np.zeros((n, 3)), np.ones(n, bool)
    from jvslam.filters import InsMeasurements

    meas = InsMeasurements(
        z3, ok, np.zeros(n), z3, ok, np.tile([1.0, 0, 0, 0], (n, 1)), ok, np.zeros(n),
        np.zeros(n), ok, np.zeros(n), np.zeros(n),
    )
    cal = MagnetometerCalibration(FIELD, HARD)
    assert not mag_in_use(SlamConfig(), meas, cal)  # no magnetometer columns at all
    assert with_mag_columns(meas).mag_body.shape == (n, 3)
    meas = meas._replace(mag_body=z3, mag_valid=ok, mag_age=np.zeros(n))
    assert not mag_in_use(SlamConfig(), meas, cal)  # FC attitude fused
    assert mag_in_use(SlamConfig(mag_with_attitude=True), meas, cal)
    assert mag_in_use(SlamConfig(use_attitude=False), meas, cal)
    assert not mag_in_use(SlamConfig(use_attitude=False), meas, None)
    assert not mag_in_use(SlamConfig(use_attitude=False, use_mag=False), meas, cal)


def test_run_calibrates_the_magnetometer_only_where_it_is_fused(sim):
    """``jvslam run``'s step: with the FC attitude fused the magnetometer is left out (and
    says why); without it the field is fitted against the INS without FC attitude, whose
    declination is closer to the truth than the FC attitude's own."""
    from jvslam.pipeline._run import magnetometer_for_run

    ds, steps, meas, true = sim
    cal, entry = magnetometer_for_run(ds, steps, meas, SlamConfig(), log=lambda m: None)
    assert cal is None and not entry["used"] and "FC attitude fused" in entry["reason"]
    cal, entry = magnetometer_for_run(
        ds, steps, meas, SlamConfig(use_attitude=False), log=lambda m: None
    )
    assert entry["used"] and entry["source"].startswith("INS")
    decl = lambda m: np.degrees(np.arctan2(m[1], m[0]))  # noqa: E731
    err = abs(decl(cal.field_ned_ut) - decl(true.field_ned_ut))
    assert err < 0.5, entry
    assert np.linalg.norm(np.asarray(cal.hard_iron_ut) - true.hard_iron_ut) < 0.5
    off, entry = magnetometer_for_run(
        ds, steps, meas, SlamConfig(use_attitude=False, use_mag=False), log=lambda m: None
    )
    assert off is None and entry["reason"] == "use_mag off"
