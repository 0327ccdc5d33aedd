"""GPS/attitude/baro aided INS EKF on a simulated flight, scored against ground truth."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam.eval import Trajectory, interpolate
from jvslam.filters import (
    InsNoise,
    initial_ins_belief,
    ins_negative_log_likelihood,
    prepare_ins_measurements,
    run_ins,
)
from jvslam.filters._ins import _scan_inputs
from jvslam.io import build_replay_steps
from jvslam.models import quat_angle_between


@pytest.fixture(scope="module")
def flight():
    from jvslam.sim import SimConfig, Simulation

    sim = Simulation(SimConfig(duration_s=30.0, seed=3))
    ds = sim.dataset()
    steps = build_replay_steps(ds)
    meas = prepare_ins_measurements(steps, ds.reference_lla)
    gt = ds.streams["gt_pose"]
    # ground truth at the step times: linear position, slerp attitude (not the next sample's)
    gt_tr = Trajectory((gt.t_ns - steps.info.t0_ns) * 1e-9, gt["p_ned"], gt["q_ned_from_body"])
    gt_i = interpolate(gt_tr, np.asarray(steps.t))
    return ds, steps, meas, gt_i.p, gt_i.q


def test_ins_beats_raw_sensors_and_is_consistent(flight):
    ds, steps, meas, p_gt, q_gt = flight
    out = run_ins(steps, meas)
    assert np.all(np.isfinite(out.mean)) and np.all(out.cov_diag > 0)
    s = slice(len(steps) // 5, None)  # after the first ~6 s of convergence
    err = out.mean[s, 0:3] - p_gt[s]
    gps_err = meas.gps_ned[meas.gps_valid] - p_gt[meas.gps_valid]
    rmse_ins = np.sqrt(np.mean(err**2))
    rmse_gps = np.sqrt(np.mean(gps_err**2))
    # GPS error is correlated over ~100 s, so without vision the filter can only smooth its
    # white part: it must not be worse than GPS (10 % margin).
    assert rmse_ins < 1.1 * rmse_gps, (rmse_ins, rmse_gps)
    ang = np.degrees(
        np.asarray(quat_angle_between(jnp.asarray(out.mean[s, 3:7]), jnp.asarray(q_gt[s])))
    )
    ang_fc = np.degrees(
        np.asarray(
            quat_angle_between(
                jnp.asarray(meas.q_attitude[meas.attitude_valid]),
                jnp.asarray(q_gt[meas.attitude_valid]),
            )
        )
    )
    # the FC attitude error is a slow Gauss-Markov process too: same argument, 15 % margin
    assert np.sqrt(np.mean(ang**2)) < 1.15 * np.sqrt(np.mean(ang_fc**2))
    # 3-sigma bounds hold for most of the flight (position per axis)
    sd = np.sqrt(out.cov_diag[s, 0:3])
    assert np.mean(np.abs(err) < 3 * sd) > 0.9


def test_nan_aiding_never_enters_state(flight):
    _, steps, meas, _, _ = flight
    bad = meas._replace(
        gps_ned=np.where(np.arange(len(steps))[:, None] % 7 == 0, np.nan, meas.gps_ned),
        baro_alt=np.where(np.arange(len(steps)) % 5 == 0, np.inf, meas.baro_alt),
    )
    out = run_ins(steps, bad)
    assert np.all(np.isfinite(out.mean)) and np.all(np.isfinite(out.cov_diag))
    flagged = (out.status[:, 0] & 1) != 0  # NONFINITE_INPUT on the gps column
    assert flagged[(np.arange(len(steps)) % 7 == 0) & meas.gps_valid].all()


@pytest.mark.slow  # the slowest test of the suite (gradient through the whole INS scan)
def test_likelihood_gradient_matches_finite_differences(flight):
    _, steps, meas, _, _ = flight
    n = 30
    with jax.enable_x64(True):
        sub = steps.slice(0, n)
        msub = type(meas)(*(np.asarray(a)[:n] for a in meas))
        inputs = _scan_inputs(sub, msub, jnp.float64)
        b0 = initial_ins_belief(msub)
        noise = jax.tree.map(
            lambda a: jnp.asarray(a, jnp.float64) if eqx.is_inexact_array(a) else a, InsNoise()
        )

        @jax.jit
        def f(ls_gps_h, ls_att):
            nz = eqx.tree_at(
                lambda z: (z.log_sigma_gps_h, z.log_sigma_attitude), noise, (ls_gps_h, ls_att)
            )
            return ins_negative_log_likelihood(nz, b0, inputs)

        x = (noise.log_sigma_gps_h, noise.log_sigma_attitude)
        g = jax.jit(jax.grad(f, argnums=(0, 1)))(*x)
        eps = 1e-5
        fd0 = (f(x[0] + eps, x[1]) - f(x[0] - eps, x[1])) / (2 * eps)
        fd1 = (f(x[0], x[1] + eps) - f(x[0], x[1] - eps)) / (2 * eps)
        assert np.isfinite(float(g[0])) and np.isfinite(float(g[1]))
        np.testing.assert_allclose(
            [float(g[0]), float(g[1])], [float(fd0), float(fd1)], rtol=1e-4, atol=1e-6
        )


def test_vertical_gps_velocity_noise_is_its_own_parameter(flight):
    """The down axis' GPS velocity std is separate (receivers' VDOP > HDOP): the NLL of a
    flight whose simulated vertical velocity noise is ``gps_vel_vertical_factor`` x the
    horizontal one is lower with that factor than with one std for all axes or 1.8x more, and
    ``sigma_gps_vel_v=None`` means the horizontal value."""
    from jvslam.filters._ins import GpsVelocityUpdater
    from jvslam.sim import SimConfig

    sim = SimConfig(duration_s=30.0, seed=3)
    _, steps, meas, _, _ = flight
    assert np.allclose(np.diag(GpsVelocityUpdater().noise_cov(InsNoise(sigma_gps_vel=0.2), jnp.float64)),
                       0.04)  # fmt: skip
    with jax.enable_x64(True):
        inputs = _scan_inputs(steps, meas, jnp.float64)
        b0 = initial_ins_belief(meas)
        nll = {}
        for f in (1.0, sim.gps_vel_vertical_factor, sim.gps_vel_vertical_factor**2):
            noise = InsNoise(
                sigma_gps_h=sim.gps_white_m, sigma_gps_v=sim.gps_white_m,
                sigma_gps_bias_h=sim.gps_sigma_h_m, sigma_gps_bias_v=sim.gps_sigma_v_m,
                tau_gps_bias=sim.gps_tau_s, sigma_gps_vel=sim.gps_vel_noise_mps,
                sigma_gps_vel_v=sim.gps_vel_noise_mps * f,
            )  # fmt: skip
            R = np.diag(GpsVelocityUpdater().noise_cov(noise, jnp.float64))
            np.testing.assert_allclose(np.sqrt(R), sim.gps_vel_noise_mps * np.array([1, 1, f]))
            nll[f] = float(ins_negative_log_likelihood(noise, b0, inputs))
        print(nll)
        one, true, more = nll.values()
        assert true < one and true < more


def test_aiding_samples_are_predicted_at_their_own_time():
    """A GPS velocity / baro sample ``age`` seconds old is compared with the state moved back
    by ``age`` (first order): on a constant-acceleration motion the innovation of an exact
    sample is zero to O(age^2), whatever the attitude, accelerometer bias and gravity, and
    the Jacobian (which now has q, b_a, g columns) equals central differences."""
    from helpers import fd_jacobian

    from jvslam.filters._ins import BaroUpdater, GpsVelocityUpdater, InsInputs
    from jvslam.filters._state import INS_LAYOUT
    from jvslam.models import quat_exp, quat_to_rotmat

    lay = INS_LAYOUT
    with jax.enable_x64(True):
        q = quat_exp(jnp.array([0.1, -0.2, 0.7]))
        ba, g = jnp.array([0.05, -0.02, 0.03]), jnp.array([0.01, -0.02, 9.81])
        a_ned = jnp.array([1.5, -3.0, 0.4])  # a turning climb, m/s^2
        f = quat_to_rotmat(q).T @ (a_ned - g) + ba  # R (f - ba) + g = a
        p, v = jnp.array([10.0, -5.0, -80.0]), jnp.array([14.0, 3.0, -2.0])
        x = jnp.zeros(lay.robot_dim)
        for name, val in (("p", p), ("q", q), ("v", v), ("ba", ba), ("g", g)):
            x = x.at[lay[name]].set(val)
        x = x.at[lay["baro_bias"]].set(3.0)
        age, k = 0.07, 4
        accel = jnp.zeros((k, 3)).at[:2].set(f)
        mask = jnp.array([True, True, False, False])
        z_v = v - a_ned * age
        p_then = p - v * age + 0.5 * a_ned * age**2
        z_b = -p_then[2] + 3.0
        inp = InsInputs(
            accel, jnp.zeros((k, 3)), jnp.zeros(k), mask, jnp.asarray(True),
            jnp.zeros(3), jnp.asarray(False), jnp.asarray(0.0),
            z_v, jnp.asarray(True), q, jnp.asarray(False), jnp.asarray(0.0),
            z_b, jnp.asarray(True), jnp.asarray(age), jnp.asarray(age),
        )  # fmt: skip
        r_v = GpsVelocityUpdater().residual(x, inp, lay)
        np.testing.assert_allclose(r_v, 0.0, atol=1e-12)
        r_b = BaroUpdater().residual(x, inp, lay)
        assert abs(float(r_b[0])) <= 0.5 * 0.4 * age**2 + 1e-12  # the neglected a age^2 / 2
        # without the compensation the same sample is 0.23 m/s off (more than the noise)
        r0 = GpsVelocityUpdater().residual(x, inp._replace(gps_vel_age=jnp.asarray(0.0)), lay)
        assert float(jnp.linalg.norm(r0)) > 0.2
        # a step without IMU samples (a dropout): no compensation, not a 1 g fall
        no_imu = inp._replace(mask=jnp.zeros(k, bool))
        np.testing.assert_allclose(GpsVelocityUpdater().residual(x, no_imu, lay), z_v - v, atol=1e-12)
        # the residual's Jacobian in every state entry against central differences
        res = lambda xx: GpsVelocityUpdater().residual(xx, inp, lay)  # noqa: E731
        Jn = fd_jacobian(res, np.asarray(x))
        np.testing.assert_allclose(np.asarray(jax.jacfwd(res)(x)), Jn, atol=1e-7)
        used = [c for c in range(lay.robot_dim) if np.any(np.abs(Jn[:, c]) > 1e-9)]
        cols = np.concatenate([np.arange(lay.robot_dim)[lay[n]] for n in GpsVelocityUpdater.columns])
        assert set(used) <= set(cols.tolist())


def test_gps_velocity_innovations_are_consistent_at_the_true_noise(flight):
    """At the simulator's true GPS velocity noise (and the FC attitude left out: the INS
    takes its slow error as white) the GPS velocity NIS averages its 3 dof once each sample
    is predicted at its own time; without the age compensation it is inflated by the
    turns' acceleration times the sample's age (10 Hz GPS, ~18 fps frames)."""
    from jvslam.sim import SimConfig

    sim = SimConfig(duration_s=30.0, seed=3)
    _, steps, meas, _, _ = flight
    from jvslam.filters import SlamConfig

    noise = SlamConfig(
        ins_sigma_accel=sim.accel_noise_density, ins_sigma_gyro=sim.gyro_noise_density,
        ins_sigma_accel_bias=sim.accel_bias_walk, ins_sigma_gyro_bias=sim.gyro_bias_walk,
        ins_sigma_gps_h=sim.gps_white_m, ins_sigma_gps_v=sim.gps_white_m,
        ins_sigma_gps_bias_h=sim.gps_sigma_h_m, ins_sigma_gps_bias_v=sim.gps_sigma_v_m,
        ins_tau_gps_bias=sim.gps_tau_s, ins_sigma_gps_vel=sim.gps_vel_noise_mps,
        ins_sigma_gps_vel_v=sim.gps_vel_noise_mps * sim.gps_vel_vertical_factor,
        ins_sigma_attitude=1.0,
    ).ins_noise()  # fmt: skip
    assert np.mean(meas.gps_vel_age[meas.gps_vel_valid]) > 0.01
    late = np.asarray(steps.t) - float(steps.t[0]) > 5.0
    means = {}
    for label, m in (("aged", meas), ("as if fresh", meas._replace(gps_vel_age=0 * meas.gps_vel_age))):
        nis = np.asarray(run_ins(steps, m, noise).nis)[:, 1]
        use = (nis > 0) & late
        means[label] = float(nis[use].mean())
        n = int(use.sum())
    print(means, n)
    # the mean of n chi2(3) values: std sqrt(6 / n)
    assert abs(means["aged"] - 3.0) < 3.0 * np.sqrt(6.0 / n)
    assert means["as if fresh"] > means["aged"]
    # and the flight's likelihood prefers the aged model (the true one)
    with jax.enable_x64(True):
        b0 = initial_ins_belief(meas, noise)
        nll = {
            label: float(ins_negative_log_likelihood(noise, b0, _scan_inputs(steps, m, jnp.float64)))
            for label, m in (("aged", meas), ("as if fresh", meas._replace(gps_vel_age=0 * meas.gps_vel_age)))
        }  # fmt: skip
    print(nll)
    assert nll["aged"] < nll["as if fresh"]
