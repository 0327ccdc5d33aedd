"""GPS / attitude / barometer aided inertial navigation EKF over the fixed-shape replay.

The robot part of the future EKF-SLAM, usable on its own: the 19-state strapdown model of
:class:`jvslam.models.InertialModel` plus a barometer bias and a GPS position error (23 states),
propagated through every
IMU sample of a :class:`jvslam.io.ReplaySteps` step and updated at the frame time with whatever
new GPS position, GPS velocity, flight-controller attitude and barometric altitude arrived in
that step. One ``lax.scan`` over the whole flight; every noise level is a traced log-std, so
``jax.grad`` of the total negative log-likelihood tunes them
(see :func:`ins_negative_log_likelihood`).

State ``x`` (23): ``[p_body_in_ned (3) m, q_ned_from_body (4), v_ned (3) m/s, accel_bias (3)
m/s^2, gyro_bias (3) rad/s, gravity_ned (3) m/s^2, baro_bias (1) m, gps_error_ned (3) m]``.
A GPS receiver's own filter makes its position error slowly wandering (correlated over a minute
or two), not white: treating it as white makes any filter overconfident by an order of
magnitude. The error is therefore a first-order Gauss-Markov state
``b' = exp(-dt/tau) b + w``, ``Var(w) = sigma_b^2 (1 - exp(-2 dt/tau))``, and the GPS
measures ``p + b`` plus a small white noise; covariance over the
flat vector (4-dim quaternion block, kept consistent with the unit norm by the normalisation
Jacobian after each update, as RT-SLAM does).

Measurement models (``jvslam.models``), each at its sample's time ``age`` seconds before the
frame (first-order compensation): GPS position ``p - v age + b_gps``, GPS velocity ``v - a age``
(``a``: the last IMU sample's NED acceleration), attitude as the rotation-vector innovation
``log(q_pred^-1 q_fc)`` (no wrap problem at +-180 deg), barometric altitude
``-(p_down - v_down age) + bias``; optionally the magnetometer (:class:`MagnetometerUpdater`,
not in the default set: the body-frame field ``R(q)^T m_ned`` plus a hard-iron offset from a
:class:`MagnetometerCalibration`).
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jvslam._status import Status
from jvslam.filters._ekf import (
    Gaussian,
    chi2_threshold,
    ekf_update_columns,
    ekf_update_factored,
    gated_exponent,
)
from jvslam.filters._state import (
    INS_LAYOUT,
    StateLayout,
    normalise_quaternion_block,
    propagate_robot_block,
)
from jvslam.models._measurement import attitude_quat_innovation, baro_altitude, mag_field_body
from jvslam.models._motion import INS_P, InertialModel
from jvslam.models._rotation import quat_exp, quat_multiply, quat_to_rotmat

Array = jax.Array

__all__ = [
    "INS_STATE_DIM",
    "INS_BARO_BIAS",
    "INS_GPS_ERROR",
    "InsNoise",
    "InsMeasurements",
    "with_mag_columns",
    "InsOutput",
    "prepare_ins_measurements",
    "initial_ins_belief",
    "run_ins",
    "ins_negative_log_likelihood",
    "InsInputs",
    "ins_inputs",
    "RobotUpdater",
    "GpsPositionUpdater",
    "GpsVelocityUpdater",
    "AttitudeUpdater",
    "BaroUpdater",
    "MagnetometerUpdater",
    "MagnetometerCalibration",
    "INS_UPDATERS",
    "robot_update",
    "apply_robot_updates",
    "apply_robot_updates_stacked",
    "ins_process",
    "telemetry_error_transition",
]

INS_STATE_DIM = 23
INS_BARO_BIAS = slice(19, 20)
INS_GPS_ERROR = slice(20, 23)
_SENSORS = ("gps", "gps_vel", "attitude", "baro")


def _log(x: float) -> Array:
    return jnp.log(jnp.asarray(x, dtype=jnp.result_type(float)))


class InsNoise(eqx.Module):
    """All noise levels of the INS filter, stored as log standard deviations (tunable).

    Attributes:
        motion: IMU white-noise and bias random-walk densities (InertialModel).
        log_sigma_gps_h, log_sigma_gps_v: white part of the GPS horizontal / vertical position
            error (m).
        log_sigma_gps_bias_h, log_sigma_gps_bias_v: steady-state std of the correlated GPS
            position error (m); ``log_tau_gps_bias``: its correlation time (s).
        log_sigma_gps_vel: GPS velocity std of the north and east axes (m/s).
        log_sigma_gps_vel_v: GPS velocity std of the down axis (m/s); receivers' vertical
            velocity is noisier than the horizontal (VDOP > HDOP). ``sigma_gps_vel_v=None``
            in the constructor takes ``sigma_gps_vel``.
        log_sigma_attitude: flight-controller attitude std per axis (rad).
        log_sigma_baro: barometric altitude std (m).
        log_sigma_baro_bias: barometer bias random walk (m/sqrt(s)).
        log_sigma_mag: magnetometer std per axis (uT) after the hard-iron correction; it
            covers the sensor noise and what the calibration leaves (soft iron, motor
            currents), so it is well above the sensor's datasheet noise.
        gate_scale: chi-square gates are ``gate_scale * chi2_0.999(dof)``; 0 disables gating.
    """

    motion: InertialModel
    log_sigma_gps_h: Array
    log_sigma_gps_v: Array
    log_sigma_gps_bias_h: Array
    log_sigma_gps_bias_v: Array
    log_tau_gps_bias: Array
    log_sigma_gps_vel: Array
    log_sigma_gps_vel_v: Array
    log_sigma_attitude: Array
    log_sigma_baro: Array
    log_sigma_baro_bias: Array
    log_sigma_mag: Array
    gate_scale: float = eqx.field(static=True, default=4.0)

    def __init__(
        self,
        motion: InertialModel | None = None,
        sigma_gps_h: float = 0.7,
        sigma_gps_v: float = 1.0,
        sigma_gps_bias_h: float = 3.0,
        sigma_gps_bias_v: float = 5.0,
        tau_gps_bias: float = 100.0,
        sigma_gps_vel: float = 0.3,
        sigma_gps_vel_v: float | None = None,
        sigma_attitude: float = 0.03,
        sigma_baro: float = 0.5,
        sigma_baro_bias: float = 0.05,
        gate_scale: float = 4.0,
        sigma_mag: float = 3.0,
    ):
        self.motion = InertialModel() if motion is None else motion
        self.log_sigma_gps_h = _log(sigma_gps_h)
        self.log_sigma_gps_v = _log(sigma_gps_v)
        self.log_sigma_gps_bias_h = _log(sigma_gps_bias_h)
        self.log_sigma_gps_bias_v = _log(sigma_gps_bias_v)
        self.log_tau_gps_bias = _log(tau_gps_bias)
        self.log_sigma_gps_vel = _log(sigma_gps_vel)
        vel_v = sigma_gps_vel if sigma_gps_vel_v is None else sigma_gps_vel_v
        self.log_sigma_gps_vel_v = _log(vel_v)
        self.log_sigma_attitude = _log(sigma_attitude)
        self.log_sigma_baro = _log(sigma_baro)
        self.log_sigma_baro_bias = _log(sigma_baro_bias)
        self.log_sigma_mag = _log(sigma_mag)
        self.gate_scale = float(gate_scale)


class InsMeasurements(NamedTuple):
    """Per-step aiding measurements (step axis first), prepared at the edge in float64.

    ``*_valid`` (S,) bool says a new sample arrived in the step; ``*_age`` (S,) s is how long
    before the frame time it was taken (>= 0; 0 where invalid). Invalid slots hold finite
    placeholders.
    """

    gps_ned: np.ndarray
    gps_valid: np.ndarray
    gps_age: np.ndarray
    gps_vel_ned: np.ndarray
    gps_vel_valid: np.ndarray
    q_attitude: np.ndarray
    attitude_valid: np.ndarray
    attitude_age: np.ndarray
    baro_alt: np.ndarray
    baro_valid: np.ndarray
    gps_vel_age: np.ndarray
    baro_age: np.ndarray
    mag_body: np.ndarray | None = None
    mag_valid: np.ndarray | None = None
    mag_age: np.ndarray | None = None


def with_mag_columns(meas: InsMeasurements) -> InsMeasurements:
    """``meas`` with all-invalid magnetometer columns where it has none (older callers)."""
    if meas.mag_body is not None:
        return meas
    n = np.asarray(meas.gps_valid).shape[0]
    return meas._replace(
        mag_body=np.zeros((n, 3)), mag_valid=np.zeros(n, bool), mag_age=np.zeros(n)
    )


class InsOutput(NamedTuple):
    """Per-step filter output (step axis first).

    Attributes:
        mean: (S, 23) posterior state at each frame time.
        cov_diag: (S, 23) posterior variances.
        status: (S, k) int32 status bits of each updater (default: gps, gps_vel, attitude,
            baro; ``jvslam._status.Status``; 0 also when no sample arrived).
        nis: (S, k) normalised innovation squared of each update (0 when none).
        log_likelihood: (S,) sum of the updates' Gaussian log-likelihoods; a gated update
            counts with the heavy-tailed exponent of ``jvslam.filters.gated_exponent``.
    """

    mean: Array
    cov_diag: Array
    status: Array
    nis: Array
    log_likelihood: Array


def prepare_ins_measurements(steps, ref_lla: tuple[float, float, float]) -> InsMeasurements:
    """Aiding measurements from ReplaySteps aux streams, in NED around ``ref_lla`` (float64).

    Uses ``gps`` (lat, lon, h), ``gps_vel`` (v_ned), ``fc_attitude`` (q_ned_from_body) and
    ``baro`` (pressure, converted to ISA altitude) and ``mag`` (field, T, converted to uT);
    absent streams give all-invalid columns.
    """
    from jvslam.models._geodesy import geodetic_to_ned, pressure_to_altitude

    n = len(steps)
    aux = steps.aux
    zeros3 = np.zeros((n, 3))
    invalid = np.zeros(n, bool)
    with jax.enable_x64(True):
        if "gps" in aux:
            g = aux["gps"]
            lla = np.stack([g.values["lat"], g.values["lon"], g.values["h"]], -1).astype(np.float64)
            gps_ned = np.asarray(
                jax.vmap(geodetic_to_ned, (0, None))(jnp.asarray(lla), jnp.asarray(ref_lla))
            )
            gps_valid, gps_age = np.asarray(g.valid), np.asarray(g.age, np.float64)
        else:
            gps_ned, gps_valid, gps_age = zeros3, invalid, np.zeros(n)
        if "baro" in aux:
            b = aux["baro"]
            baro_alt = np.asarray(pressure_to_altitude(jnp.asarray(b.values["pressure"], float)))
            baro_valid, baro_age = np.asarray(b.valid), np.asarray(b.age, np.float64)
        else:
            baro_alt, baro_valid, baro_age = np.zeros(n), invalid, np.zeros(n)
    if "gps_vel" in aux:
        gv = aux["gps_vel"]
        gps_vel, gps_vel_valid = np.asarray(gv.values["v_ned"], np.float64), np.asarray(gv.valid)
        gps_vel_age = np.asarray(gv.age, np.float64)
    else:
        gps_vel, gps_vel_valid, gps_vel_age = zeros3, invalid, np.zeros(n)
    if "fc_attitude" in aux:
        a = aux["fc_attitude"]
        q_att, att_valid = np.asarray(a.values["q_ned_from_body"], np.float64), np.asarray(a.valid)
        att_age = np.asarray(a.age, np.float64)
    else:
        q_att, att_valid = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), invalid
        att_age = np.zeros(n)
    if "mag" in aux:
        mg = aux["mag"]
        mag = 1e6 * np.asarray(mg.values["field"], np.float64)
        mag_valid, mag_age = np.asarray(mg.valid), np.asarray(mg.age, np.float64)
    else:
        mag, mag_valid, mag_age = zeros3, invalid, np.zeros(n)
    ok = lambda x: np.all(np.isfinite(x), axis=tuple(range(1, x.ndim)))  # noqa: E731
    return InsMeasurements(
        gps_ned,
        gps_valid & ok(gps_ned),
        gps_age,
        gps_vel,
        gps_vel_valid & ok(gps_vel),
        q_att,
        att_valid & ok(q_att),
        att_age,
        baro_alt,
        baro_valid & np.isfinite(baro_alt),
        np.where(gps_vel_valid, gps_vel_age, 0.0),
        np.where(baro_valid, baro_age, 0.0),
        np.where(ok(mag)[:, None], mag, 0.0),
        mag_valid & ok(mag),
        np.where(mag_valid, mag_age, 0.0),
    )


def initial_ins_belief(
    meas: InsMeasurements,
    noise: InsNoise | None = None,
    gravity: float = 9.80665,
    baro_bias_from_fix: bool = False,
) -> Gaussian:
    """Initial state from the first valid GPS position/velocity, FC attitude and baro altitude.

    IMU biases start at zero with 0.2 m/s^2 and 0.5 deg/s standard deviations; the GPS error
    state at zero with its steady-state std, and the position error is correlated with it
    (``p0 = z = p + b + w``: ``cov(p0, b0) = -sigma_b^2``). The barometer bias starts as the
    first baro altitude plus ``p0``'s down component, so its error is that of ``p0_down`` plus
    the baro noise. ``baro_bias_from_fix=True`` says so in P0 (``var = var(p0_down) +
    sigma_baro^2``, ``cov(bias, p_down) = var(p0_down)``, ``cov(bias, b_down) =
    -sigma_b,v^2``). The default (False) gives the bias an independent 5 m std instead, with
    which the first baro update counts the first fix's altitude a second time (the down
    variance halves) and the absolute altitude stays over-confident; it is kept as the
    default because the consistent form cost aligned position error and attitude on 5 of 6
    simulated flights (docs/slam.md, "Pose NEES on 5-minute flights (session 11)").
    """
    noise = InsNoise() if noise is None else noise

    def first(valid, values, default):
        v = np.asarray(values)
        idx = np.flatnonzero(valid & np.all(np.isfinite(v.reshape(v.shape[0], -1)), axis=1))
        return np.asarray(values[idx[0]], np.float64) if idx.size else np.asarray(default, float)

    p0 = first(meas.gps_valid, meas.gps_ned, np.zeros(3))
    v0 = first(meas.gps_vel_valid, meas.gps_vel_ned, np.zeros(3))
    q0 = first(meas.attitude_valid, meas.q_attitude, [1.0, 0.0, 0.0, 0.0])
    b0 = first(meas.baro_valid, meas.baro_alt, [0.0]).reshape(()) + p0[2]
    x0 = np.concatenate(
        [p0, q0 / np.linalg.norm(q0), v0, np.zeros(6), [0.0, 0.0, gravity], [b0], np.zeros(3)]
    )
    e = lambda a: float(np.exp(np.asarray(a)))  # noqa: E731
    sb = np.array([e(noise.log_sigma_gps_bias_h)] * 2 + [e(noise.log_sigma_gps_bias_v)])
    sw = np.array([e(noise.log_sigma_gps_h)] * 2 + [e(noise.log_sigma_gps_v)])
    sd = np.concatenate(
        [
            np.sqrt(sb**2 + sw**2),
            np.full(4, 0.05),
            np.full(3, 1.0),
            np.full(3, 0.2),
            np.full(3, np.deg2rad(0.5)),
            np.full(3, 1e-3),
            [5.0],
            sb,
        ]
    )
    P0 = np.diag(sd**2)
    P0[INS_P, INS_GPS_ERROR] = P0[INS_GPS_ERROR, INS_P] = -np.diag(sb**2)
    if baro_bias_from_fix:
        ib, ipd, ibd = INS_BARO_BIAS.start, INS_P.start + 2, INS_GPS_ERROR.start + 2
        P0[ib, ib] = P0[ipd, ipd] + e(noise.log_sigma_baro) ** 2
        P0[ib, ipd] = P0[ipd, ib] = P0[ipd, ipd]
        P0[ib, ibd] = P0[ibd, ib] = P0[ipd, ibd]
    return Gaussian(jnp.asarray(x0), jnp.asarray(P0))


class InsInputs(NamedTuple):
    """Per-step inputs of the INS step (step axis first; one row per frame), public so that
    :func:`ins_negative_log_likelihood` and the SLAM filter take them without private helpers.

    Attributes:
        accel, gyro: (S, K, 3) IMU samples (m/s^2 specific force, rad/s; body FRD).
        dt: (S, K) s each sample is integrated over; mask: (S, K) bool real samples.
        step_valid: (S,) bool, False for padding steps.
        gps, gps_valid, gps_age: (S, 3) NED antenna position (m), bool, age (s).
        gps_vel, gps_vel_valid: (S, 3) NED velocity (m/s), bool.
        q_attitude, attitude_valid, attitude_age: (S, 4) FC ``q_ned_from_body``, bool, age (s).
        baro_alt, baro_valid: (S,) barometric altitude (m), bool.
        gps_vel_age, baro_age: (S,) age (s) of the GPS velocity and baro samples.
        mag, mag_valid, mag_age: (S, 3) magnetometer field (uT, body FRD), bool, age (s);
            None in hand-built inputs without a magnetometer.
        frame_dt: (S,) s since the previous frame (``ReplaySteps.dt_frame``; what a motion
            model without IMU propagates over); None in hand-built inputs.
    """

    accel: Array
    gyro: Array
    dt: Array
    mask: Array
    step_valid: Array
    gps: Array
    gps_valid: Array
    gps_age: Array
    gps_vel: Array
    gps_vel_valid: Array
    q_attitude: Array
    attitude_valid: Array
    attitude_age: Array
    baro_alt: Array
    baro_valid: Array
    gps_vel_age: Array
    baro_age: Array
    mag: Array | None = None
    mag_valid: Array | None = None
    mag_age: Array | None = None
    frame_dt: Array | None = None


def ins_inputs(steps, meas: InsMeasurements, dtype=jnp.float64) -> InsInputs:
    """:class:`InsInputs` from ReplaySteps and :class:`InsMeasurements` (jnp arrays)."""
    f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    b = lambda a: jnp.asarray(a, bool)  # noqa: E731
    meas = with_mag_columns(meas)
    return InsInputs(
        f(steps.imu_accel),
        f(steps.imu_gyro),
        f(steps.imu_dt),
        b(steps.imu_mask),
        b(steps.step_valid),
        f(meas.gps_ned),
        b(meas.gps_valid),
        f(meas.gps_age),
        f(meas.gps_vel_ned),
        b(meas.gps_vel_valid),
        f(meas.q_attitude),
        b(meas.attitude_valid),
        f(meas.attitude_age),
        f(meas.baro_alt),
        b(meas.baro_valid),
        f(meas.gps_vel_age),
        f(meas.baro_age),
        f(meas.mag_body),
        b(meas.mag_valid),
        f(meas.mag_age),
        f(steps.dt_frame),
    )


_scan_inputs = ins_inputs  # the former private name


def _s2(log_sigma: Array, dtype) -> Array:
    return jnp.exp(2.0 * log_sigma).astype(dtype)


class RobotUpdater(eqx.Module):
    """One aiding sensor of the robot state: forms ``r = z - h(x)`` and ``R``; the EKF algebra
    and the sub-block Jacobian (``jax.jacfwd`` w.r.t. the ``columns`` blocks only) are shared
    (:func:`apply_robot_updates`). Subclasses set ``name``, ``dof`` and ``columns``."""

    name: ClassVar[str]
    dof: ClassVar[int]
    columns: ClassVar[tuple[str, ...]]

    def columns_in(self, layout: StateLayout) -> tuple[str, ...]:
        """The blocks the residual depends on in ``layout``: ``columns``, with the gyro bias
        replaced by the angular rate ``w`` where the layout has one (the attitude at a
        sample's own time, :func:`_attitude_before`, then rotates back through ``w``)."""
        if "w" in dict(layout.blocks) and "bg" in self.columns:
            return tuple(c for c in self.columns if c != "bg") + ("w",)
        return self.columns

    def valid(self, inp: InsInputs) -> Array:
        raise NotImplementedError

    def noise_cov(self, noise: InsNoise, dtype) -> Array:
        raise NotImplementedError

    def residual(self, x: Array, inp: InsInputs, layout: StateLayout) -> Array:
        """Innovation (dof,) for the robot mean ``x`` (robot_dim,)."""
        raise NotImplementedError


class GpsPositionUpdater(RobotUpdater):
    """GPS antenna position ``p - v age + b_gps`` (first-order age compensation)."""

    name: ClassVar[str] = "gps"
    dof: ClassVar[int] = 3
    columns: ClassVar[tuple[str, ...]] = ("p", "v", "gps_error")

    def valid(self, inp):
        return inp.gps_valid

    def noise_cov(self, noise, dtype):
        h, v = _s2(noise.log_sigma_gps_h, dtype), _s2(noise.log_sigma_gps_v, dtype)
        return jnp.diag(jnp.stack([h, h, v]))

    def residual(self, x, inp, layout):
        p, v, b = x[layout["p"]], x[layout["v"]], x[layout["gps_error"]]
        return inp.gps - (p - v * inp.gps_age + b)


def _last_imu(samples: Array, mask: Array) -> Array:
    """The step's last real IMU sample (3,) (zeros if the step has none)."""
    last = jnp.clip(jnp.sum(mask) - 1, 0, mask.shape[0] - 1)
    return jnp.where(jnp.any(mask), samples[last], jnp.zeros(3, samples.dtype))


class GpsVelocityUpdater(RobotUpdater):
    """GPS velocity (NED) ``gps_vel_age`` seconds before the step's end: ``v - a age`` with the
    NED acceleration ``a = R(q) (f - b_a) + g`` of the last IMU sample (first order; in a
    4 m/s^2 turn a 50 ms old sample is 0.2 m/s off, more than the receiver's noise); a step
    without IMU samples compares ``v`` as it is (``f = 0`` would read as a 1 g fall)."""

    name: ClassVar[str] = "gps_vel"
    dof: ClassVar[int] = 3
    columns: ClassVar[tuple[str, ...]] = ("q", "v", "ba", "g")

    def valid(self, inp):
        return inp.gps_vel_valid

    def noise_cov(self, noise, dtype):
        h, v = _s2(noise.log_sigma_gps_vel, dtype), _s2(noise.log_sigma_gps_vel_v, dtype)
        return jnp.diag(jnp.stack([h, h, v]))

    def residual(self, x, inp, layout):
        f = _last_imu(inp.accel, inp.mask)
        a = quat_to_rotmat(x[layout["q"]]) @ (f - x[layout["ba"]]) + x[layout["g"]]
        a = jnp.where(jnp.any(inp.mask), a, jnp.zeros_like(a))  # no IMU sample: no compensation
        return inp.gps_vel - (x[layout["v"]] - a * inp.gps_vel_age)


def _attitude_before(x: Array, inp: InsInputs, layout: StateLayout, age: Array) -> Array:
    """The body attitude ``age`` seconds before the step's end, rotated back by the step's last
    bias-corrected gyro sample (first order), or by the state's angular rate ``w`` where the
    layout has one (the constant-velocity robot, no IMU)."""
    if "w" in dict(layout.blocks):
        rate = x[layout["w"]]
    else:
        rate = _last_imu(inp.gyro, inp.mask) - x[layout["bg"]]
    return quat_multiply(x[layout["q"]], quat_exp(-rate * age))


class AttitudeUpdater(RobotUpdater):
    """Flight-controller attitude, rotation-vector innovation ``log(q_pred^-1 q_fc)`` (no wrap
    problem at +-180 deg). The sample is ``attitude_age`` old: predicted by rotating back with
    the latest bias-corrected rate, ``q(t - age) = q(t) exp(-(w - b_g) age)``."""

    name: ClassVar[str] = "attitude"
    dof: ClassVar[int] = 3
    columns: ClassVar[tuple[str, ...]] = ("q", "bg")

    def valid(self, inp):
        return inp.attitude_valid

    def noise_cov(self, noise, dtype):
        return _s2(noise.log_sigma_attitude, dtype) * jnp.eye(3, dtype=dtype)

    @staticmethod
    def attitude_then(x, inp, layout):
        """The body attitude ``attitude_age`` seconds before the step's end (the FC sample's
        time), rotated back by the last bias-corrected gyro sample."""
        return _attitude_before(x, inp, layout, inp.attitude_age)

    def residual(self, x, inp, layout):
        return attitude_quat_innovation(inp.q_attitude, self.attitude_then(x, inp, layout))


class BaroUpdater(RobotUpdater):
    """Barometric altitude ``-p_down + baro_bias`` at the sample's time, ``baro_age`` seconds
    before the step's end (``p_down - v_down age``, first order)."""

    name: ClassVar[str] = "baro"
    dof: ClassVar[int] = 1
    columns: ClassVar[tuple[str, ...]] = ("p", "v", "baro_bias")

    def valid(self, inp):
        return inp.baro_valid

    def noise_cov(self, noise, dtype):
        return _s2(noise.log_sigma_baro, dtype) * jnp.eye(1, dtype=dtype)

    def residual(self, x, inp, layout):
        bias = x[layout["baro_bias"]][0]
        p_then = x[layout["p"]] - x[layout["v"]] * inp.baro_age
        return jnp.atleast_1d(inp.baro_alt - baro_altitude(p_then, bias))


class MagnetometerCalibration(NamedTuple):
    """What the magnetometer update needs: the local Earth field in NED and the hard-iron
    offset in the body frame (both uT), e.g. from
    :func:`jvslam.calibration.calibrate_magnetometer` or a geomagnetic model (WMM) with a
    zero offset."""

    field_ned_ut: np.ndarray  # (3,)
    hard_iron_ut: np.ndarray  # (3,)


class MagnetometerUpdater(RobotUpdater):
    """Three-axis magnetometer: ``z - b_hi = R(q(t - age))^T m_ned`` (uT, body FRD), the
    attitude at the sample's time as for the FC attitude (:func:`_attitude_before`). It
    observes yaw (and, through the field's vertical part, roll and pitch); the flight
    controller's own attitude already contains its magnetometer, so ``jvslam run`` fuses this
    only where no FC attitude is fused (``SlamConfig.use_mag``). Soft iron is not modelled:
    it goes into ``InsNoise.log_sigma_mag``."""

    name: ClassVar[str] = "mag"
    dof: ClassVar[int] = 3
    columns: ClassVar[tuple[str, ...]] = ("q", "bg")
    field_ned: Array
    hard_iron: Array

    def __init__(self, calibration: MagnetometerCalibration):
        f, b = calibration.field_ned_ut, calibration.hard_iron_ut
        # numpy values on the host; traced arrays inside a compiled step
        self.field_ned = f if isinstance(f, jax.Array) else np.asarray(f, np.float64).reshape(3)
        self.hard_iron = b if isinstance(b, jax.Array) else np.asarray(b, np.float64).reshape(3)

    def valid(self, inp):
        return inp.mag_valid

    def noise_cov(self, noise, dtype):
        return _s2(noise.log_sigma_mag, dtype) * jnp.eye(3, dtype=dtype)

    def residual(self, x, inp, layout):
        q_then = _attitude_before(x, inp, layout, inp.mag_age)
        m = jnp.asarray(self.field_ned, x.dtype)
        return (inp.mag - jnp.asarray(self.hard_iron, x.dtype)) - mag_field_body(q_then, m)


#: The INS's sensors, in the order they are applied (and of the status / NIS columns).
INS_UPDATERS: tuple[RobotUpdater, ...] = (
    GpsPositionUpdater(),
    GpsVelocityUpdater(),
    AttitudeUpdater(),
    BaroUpdater(),
)


def robot_update(
    noise: InsNoise,
    belief: Gaussian,
    layout: StateLayout,
    updater: RobotUpdater,
    inp: InsInputs,
    valid: Array,
) -> tuple[Gaussian, Array, Array, Array]:
    """One sensor's EKF update with ``H = -dr/dx`` on its ``columns`` blocks only, followed by
    the block quaternion normalisation. Returns ``(belief, status, nis, log_likelihood)``
    (status and nis 0 when ``valid`` is False)."""
    x = belief.mean
    rdim = layout.robot_dim
    xr = x[:rdim]
    cols = layout.indices(*updater.columns_in(layout))

    def res(xc):
        return updater.residual(xr.at[cols].set(xc), inp, layout)

    r = res(xr[cols])
    H = -jax.jacfwd(res)(xr[cols])
    gate = None if noise.gate_scale <= 0 else noise.gate_scale * chi2_threshold(updater.dof)
    R = updater.noise_cov(noise, x.dtype)
    post, info = ekf_update_columns(
        belief, jnp.asarray(cols), H, r, R, gate=gate, mask=jnp.broadcast_to(valid, r.shape)
    )
    status = jnp.where(valid, info.status, 0)
    nis = jnp.where(valid, info.mahalanobis, 0.0)
    return normalise_quaternion_block(post, layout), status, nis, info.log_likelihood


def apply_robot_updates(
    noise: InsNoise,
    belief: Gaussian,
    layout: StateLayout,
    updaters: tuple[RobotUpdater, ...],
    inp: InsInputs,
) -> tuple[Gaussian, Array, Array, Array]:
    """Apply each updater in turn (those whose sample is valid in this step).

    Returns ``(belief, status (k,), nis (k,), total log-likelihood)``.
    """
    st, ns, ll = [], [], jnp.zeros((), belief.mean.dtype)
    for u in updaters:
        belief, s_, n_, l_ = robot_update(
            noise, belief, layout, u, inp, u.valid(inp) & inp.step_valid
        )
        st.append(s_)
        ns.append(n_)
        ll = ll + l_
    return belief, jnp.stack(st).astype(jnp.int32), jnp.stack(ns), ll


def apply_robot_updates_stacked(
    noise: InsNoise,
    belief: Gaussian,
    layout: StateLayout,
    updaters: tuple[RobotUpdater, ...],
    inp: InsInputs,
    symmetrize_result: bool = True,
) -> tuple[Gaussian, Array, Array, Array]:
    """All updaters in one EKF update (one pass over a large P instead of one per sensor).

    Each sensor keeps its own chi-square gate (on its prior innovation and its block of S) and
    its own finiteness test; the rows of gated, invalid or non-finite sensors are masked out
    exactly. For a linear model this equals the sequential updates; the EKF relinearises
    only once. Returns ``(belief, status (k,), nis (k,), log-likelihood)`` like
    :func:`apply_robot_updates`.
    """
    x = belief.mean
    dtype = x.dtype
    rdim = layout.robot_dim
    xr = x[:rdim]
    rs, Hs, Rs, valids, finite = [], [], [], [], []
    for u in updaters:
        cols = layout.indices(*u.columns_in(layout))

        def res(xc, u=u, cols=cols):
            return u.residual(xr.at[cols].set(xc), inp, layout)

        r = res(xr[cols])
        Hc = -jax.jacfwd(res)(xr[cols])
        H = jnp.zeros((u.dof, rdim), dtype).at[:, cols].set(Hc)
        ok = jnp.all(jnp.isfinite(r)) & jnp.all(jnp.isfinite(H))
        v = u.valid(inp) & inp.step_valid
        rs.append(jnp.where(v & ok, r, 0.0))
        Hs.append(jnp.where(v & ok, H, 0.0))
        Rs.append(u.noise_cov(noise, dtype))
        valids.append(v)
        finite.append(ok)
    r = jnp.concatenate(rs)
    H = jnp.concatenate(Hs, 0)
    m = r.shape[0]
    R = jnp.zeros((m, m), dtype)
    PHt = belief.cov[:, :rdim] @ H.T
    HPHt = H @ PHt[:rdim]
    rows, nis, st, o = [], [], [], 0
    ll_gated = jnp.zeros((), dtype)
    for u, v, ok, Ri in zip(updaters, valids, finite, Rs, strict=True):
        sl = slice(o, o + u.dof)
        R = R.at[sl, sl].set(Ri)
        Si = HPHt[sl, sl] + Ri
        Li = jnp.linalg.cholesky(Si)
        wi = jax.scipy.linalg.solve_triangular(
            jnp.where(jnp.all(jnp.isfinite(Li)), Li, jnp.eye(u.dof, dtype=dtype)), r[sl], lower=True
        )
        d2 = jnp.sum(wi * wi)
        gate = None if noise.gate_scale <= 0 else noise.gate_scale * chi2_threshold(u.dof)
        gated = jnp.asarray(False) if gate is None else d2 > gate
        use = v & ok & ~gated
        if gate is not None:  # a gated sensor scores under the heavy tail (gated_exponent)
            Li_ok = jnp.all(jnp.isfinite(Li))
            logdet = 2.0 * jnp.sum(jnp.log(jnp.abs(jnp.where(Li_ok, jnp.diagonal(Li), 1.0))))
            tail = -0.5 * (gated_exponent(d2, gate) + logdet + u.dof * jnp.log(2.0 * jnp.pi))
            ll_gated = ll_gated + jnp.where(v & ok & gated & Li_ok, tail, 0.0)
        rows.append(jnp.broadcast_to(use, (u.dof,)))
        nis.append(jnp.where(v, d2, 0.0))
        s_ = jnp.where(v & ~ok, int(Status.NONFINITE_INPUT), 0)
        s_ = s_ | jnp.where(v & ok & gated, int(Status.GATED), 0)
        st.append(s_)
        o += u.dof
    mask = jnp.concatenate(rows)
    post, info = ekf_update_factored(
        belief, PHt, HPHt, r, R, None, mask, True, symmetrize_result
    )
    common = info.status & ~int(Status.GATED)
    status = jnp.stack(
        [jnp.where(v, s_ | jnp.where(jnp.any(rw), common, 0), 0) for v, s_, rw in zip(
            valids, st, rows, strict=True)]
    ).astype(jnp.int32)
    ll = info.log_likelihood + ll_gated
    return normalise_quaternion_block(post, layout), status, jnp.stack(nis), ll


def ins_process(
    noise: InsNoise, x_robot: Array, inp: InsInputs, layout: StateLayout = None
) -> tuple[Array, Array, Array]:
    """Robot-block transition over one step's IMU samples: ``(x_new, F, Q)`` (robot_dim).

    Strapdown integration (``InertialModel.integrate``), a baro-bias random walk and the GPS
    error's exact first-order Gauss-Markov discretisation ``b' = exp(-dt/tau) b``.
    """
    layout = INS_LAYOUT if layout is None else layout
    x = x_robot
    mask = inp.mask & inp.step_valid
    ns = InertialModel.state_dim
    xi, Phi, Qd = noise.motion.integrate(x[:ns], inp.accel, inp.gyro, inp.dt, mask)
    n = layout.robot_dim
    F = jnp.eye(n, dtype=x.dtype).at[:ns, :ns].set(Phi)
    Q = jnp.zeros((n, n), x.dtype).at[:ns, :ns].set(Qd)
    dt_total = jnp.sum(jnp.where(mask, inp.dt, 0.0))
    return telemetry_error_transition(noise, x.at[:ns].set(xi), F, Q, dt_total, layout)


def telemetry_error_transition(
    noise: InsNoise, x_new: Array, F: Array, Q: Array, dt_total: Array, layout: StateLayout
) -> tuple[Array, Array, Array]:
    """The telemetry error states over ``dt_total`` s, on top of a robot transition
    ``(x_new, F, Q)``: the baro bias's random walk and the GPS error's exact first-order
    Gauss-Markov discretisation ``b' = exp(-dt/tau) b`` (shared by every motion model)."""
    x = x_new
    q_baro = jnp.exp(2.0 * noise.log_sigma_baro_bias).astype(x.dtype) * dt_total
    ib = layout["baro_bias"].start
    Q = Q.at[ib, ib].set(q_baro)
    phi = jnp.exp(-dt_total / jnp.exp(noise.log_tau_gps_bias).astype(x.dtype))
    var_b = jnp.exp(
        2.0 * jnp.stack([noise.log_sigma_gps_bias_h] * 2 + [noise.log_sigma_gps_bias_v])
    )
    idx = jnp.asarray(layout.indices("gps_error"))
    F = F.at[idx, idx].set(phi)
    Q = Q.at[idx, idx].set(var_b.astype(x.dtype) * (1.0 - phi**2))
    return x.at[idx].set(phi * x[idx]), F, Q


def _step(
    noise: InsNoise, belief: Gaussian, inp: InsInputs, updaters=INS_UPDATERS
) -> tuple[Gaussian, tuple]:
    layout = INS_LAYOUT
    x_new, F, Q = ins_process(noise, belief.mean[: layout.robot_dim], inp, layout)
    belief = propagate_robot_block(belief, layout, x_new, F, Q)
    belief, status, nis, ll = apply_robot_updates(noise, belief, layout, updaters, inp)
    out = (belief.mean, jnp.diagonal(belief.cov), status, nis, ll)
    return belief, out


@eqx.filter_jit
def _run(noise: InsNoise, belief: Gaussian, inputs, updaters=INS_UPDATERS) -> InsOutput:
    _, out = jax.lax.scan(lambda b, i: _step(noise, b, i, updaters), belief, inputs)
    return InsOutput(*out)


def run_ins(
    steps,
    meas: InsMeasurements,
    noise: InsNoise | None = None,
    belief0: Gaussian | None = None,
    updaters: tuple[RobotUpdater, ...] = INS_UPDATERS,
) -> InsOutput:
    """Run the INS EKF over every step (one jit-compiled ``lax.scan``).

    ``updaters``: the aiding sensors in order (the status / NIS columns; default GPS, GPS
    velocity, FC attitude, baro; add ``MagnetometerUpdater(calibration)`` for the
    magnetometer, or leave out ``AttitudeUpdater()`` for a flight without FC attitude).
    Runs in float64 (the caller's x64 setting is restored afterwards). Status bits per sensor
    tell what was gated or rejected; no NaN can enter the state (see ``ekf_update``).
    """
    noise = InsNoise() if noise is None else noise
    with jax.enable_x64(True):
        belief0 = initial_ins_belief(meas, noise) if belief0 is None else belief0
        belief0 = Gaussian(
            jnp.asarray(belief0.mean, jnp.float64), jnp.asarray(belief0.cov, jnp.float64)
        )
        noise64 = jax.tree.map(
            lambda a: jnp.asarray(a, jnp.float64) if eqx.is_inexact_array(a) else a, noise
        )
        out = _run(noise64, belief0, ins_inputs(steps, meas, jnp.float64), tuple(updaters))
        return jax.tree.map(np.asarray, out)


def ins_negative_log_likelihood(noise: InsNoise, belief0: Gaussian, inputs: InsInputs) -> Array:
    """Total negative log-likelihood of all accepted updates: differentiable in ``noise``.

    ``inputs`` is :func:`ins_inputs` ``(steps, meas, dtype)``; use with ``jax.grad`` /
    ``eqx.filter_grad`` under float64 to tune noise levels by gradients through the whole
    flight.
    """
    _, out = jax.lax.scan(lambda b, i: _step(noise, b, i), belief0, inputs)
    return -jnp.sum(out[4])


def describe_ins_status(
    status: np.ndarray, names: tuple[str, ...] | None = None
) -> dict[str, dict[str, int]]:
    """Counts of each status bit per sensor over a run (for summaries); ``names``: the
    updaters' names (default the four of ``INS_UPDATERS``)."""
    res = {}
    for k, name in enumerate(names or _SENSORS):
        col = np.asarray(status)[:, k]
        res[name] = {m.name.lower(): int(np.sum((col & int(m)) != 0)) for m in Status if m}
    return res
