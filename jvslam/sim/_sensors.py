"""Telemetry sensor models (numpy, seeded ``np.random.Generator``): IMU, magnetometer,
barometer, GPS and the flight controller's own EKF outputs.

All inputs are the ground truth ``Trajectory`` (1 kHz) and a ``SimConfig``; all outputs are
SI, jvslam frames (body FRD, NED), times in seconds since the start of the flight.

- IMU: specific force and body rate at 1 kHz + white noise (density / sqrt(dt) per sample) +
  bias (initial N(0, sigma) + random walk); logged as the *mean* of the 1 kHz samples of each
  log interval (what a flight controller's integrating logger does), stamped at the centre of
  the interval.
- Magnetometer: constant Earth field in NED rotated to body + hard-iron offset + noise.
- Barometer: ISA static pressure at the true MSL height, with sea-level pressure QNH + a
  first-order Gauss-Markov weather drift, + white noise.
- GPS: truth + first-order Gauss-Markov error (what a receiver's internal filter produces,
  correlation time ``gps_tau_s``) + small white noise; velocity truth + white noise. The
  receiver's time of week, rounded to whole seconds, goes to the ``gps_time`` stream.
- FC EKF: attitude = truth * exp(slow Gauss-Markov error per body axis; ``fc_att_model``
  "lowpass": the same amplitude, smooth at short lags, see :func:`fc_attitude_error`);
  position = truth + the GPS error low-passed (the EKF follows GPS) + noise; velocity =
  truth + Gauss-Markov error.
"""

from __future__ import annotations

import math

import numpy as np

from .._quaternion_np import quat_exp_np, quat_multiply_np, quat_to_rotmat_np
from ._config import SimConfig
from ._trajectory import Trajectory

__all__ = [
    "imu_samples",
    "log_imu",
    "gauss_markov",
    "mag_samples",
    "baro_samples",
    "gps_samples",
    "fc_samples",
    "fc_attitude_error",
    "fc_attitude_increment_rms",
    "isa_pressure",
]


def gauss_markov(rng: np.random.Generator, n: int, dt: float, tau: float, sigma, dim: int = 1):
    """(n, dim) stationary first-order Gauss-Markov process: x_{k+1} = phi x_k + w,
    phi = exp(-dt / tau), stationary std ``sigma`` (scalar or (dim,))."""
    sigma = np.broadcast_to(np.asarray(sigma, np.float64), (dim,))
    phi = math.exp(-dt / tau)
    w = rng.standard_normal((n, dim)) * sigma * math.sqrt(1.0 - phi * phi)
    x = np.empty((n, dim))
    x[0] = rng.standard_normal(dim) * sigma
    # x_k = phi^k x_0 + sum_j phi^(k-j) w_j, by a stable recursive filter
    from scipy.signal import lfilter

    x[1:] = lfilter([1.0], [1.0, -phi], w[1:], axis=0, zi=(phi * x[:1]))[0]
    return x


def imu_samples(traj: Trajectory, cfg: SimConfig, rng: np.random.Generator):
    """1 kHz IMU: (accel (N, 3) m/s^2, gyro (N, 3) rad/s, accel_bias (N, 3), gyro_bias (N, 3))."""
    n = traj.t.shape[0]
    dt = traj.dt
    sd_g = cfg.gyro_noise_density / math.sqrt(dt)
    sd_a = cfg.accel_noise_density / math.sqrt(dt)
    bg0 = rng.standard_normal(3) * cfg.gyro_bias_sigma
    ba0 = rng.standard_normal(3) * cfg.accel_bias_sigma
    bg = bg0 + np.cumsum(rng.standard_normal((n, 3)) * cfg.gyro_bias_walk * math.sqrt(dt), 0)
    ba = ba0 + np.cumsum(rng.standard_normal((n, 3)) * cfg.accel_bias_walk * math.sqrt(dt), 0)
    gyro = traj.omega_body + bg + rng.standard_normal((n, 3)) * sd_g
    accel = traj.f_body + ba + rng.standard_normal((n, 3)) * sd_a
    return accel, gyro, ba, bg


def log_imu(t: np.ndarray, accel: np.ndarray, gyro: np.ndarray, per_log: int, t_end: float):
    """Average consecutive groups of ``per_log`` samples (integrating logger).

    Returns (t_log (K,), accel (K, 3), gyro (K, 3)); t_log is the centre of each group's
    sample times, groups entirely at or before ``t_end``.
    """
    n = int(np.searchsorted(t, t_end + 1e-9, side="right"))
    k = n // per_log
    m = k * per_log
    a = accel[:m].reshape(k, per_log, 3).mean(1)
    g = gyro[:m].reshape(k, per_log, 3).mean(1)
    tl = t[:m].reshape(k, per_log).mean(1)
    return tl, a, g


def mag_samples(traj: Trajectory, cfg: SimConfig, rng: np.random.Generator, t: np.ndarray):
    """(field (K, 3) T in body FRD, hard_iron (3,) T)."""
    _, _, q = traj.state_at(t)
    R = quat_to_rotmat_np(q)
    b_ned = np.asarray(cfg.mag_field_ned_t, np.float64)
    hard = rng.standard_normal(3) * cfg.mag_hard_iron_sigma_t
    field = (
        np.einsum("kji,j->ki", R, b_ned)
        + hard
        + rng.standard_normal((t.shape[0], 3)) * (cfg.mag_noise_t)
    )
    return field, hard


def isa_pressure(h_msl: np.ndarray, p0: np.ndarray | float) -> np.ndarray:
    """ISA static pressure (Pa) at MSL height h (m) for sea-level pressure p0 (Pa).

    The one implementation the filters invert too (:func:`jvslam.models.altitude_to_pressure`,
    float64), so ``pressure_to_altitude(p, p0)`` recovers h exactly."""
    import jax
    import jax.numpy as jnp

    from ..models._geodesy import altitude_to_pressure

    with jax.enable_x64(True):
        p = altitude_to_pressure(
            jnp.asarray(h_msl, jnp.float64), jnp.asarray(p0, jnp.float64), 288.15
        )
        return np.asarray(p, np.float64)


def baro_samples(cfg: SimConfig, rng: np.random.Generator, t: np.ndarray, h_msl: np.ndarray):
    """(pressure (K,) Pa, temperature (K,) K, weather offset (K,) Pa) at times t (s)."""
    from ..models._geodesy import ISA_LAPSE_K_PER_M

    dt = float(t[1] - t[0]) if t.shape[0] > 1 else 1.0
    if cfg.baro_weather_sigma_pa > 0:
        w = gauss_markov(rng, t.shape[0], dt, cfg.baro_weather_tau_s, cfg.baro_weather_sigma_pa)[
            :, 0
        ]
    else:
        w = np.zeros(t.shape[0])
    p = isa_pressure(h_msl, cfg.baro_qnh_pa + w)
    p = p + rng.standard_normal(t.shape[0]) * cfg.baro_noise_pa
    temp = (
        cfg.baro_temperature_k
        - ISA_LAPSE_K_PER_M * (h_msl - cfg.ref_h_msl_m)
        + 0.05 * rng.standard_normal(t.shape[0])
    )
    return p, temp, w


def gps_samples(traj: Trajectory, cfg: SimConfig, rng: np.random.Generator, t: np.ndarray):
    """(p_meas_ned (K, 3), v_meas_ned (K, 3), error (K, 3) correlated part, pos_cov (K, 3, 3))."""
    p, v, _ = traj.state_at(t)
    dt = 1.0 / cfg.gps_rate_hz
    sig = np.array([cfg.gps_sigma_h_m, cfg.gps_sigma_h_m, cfg.gps_sigma_v_m])
    if np.any(sig > 0):
        err = gauss_markov(rng, t.shape[0], dt, cfg.gps_tau_s, sig, dim=3)
    else:
        err = np.zeros((t.shape[0], 3))
    white = rng.standard_normal((t.shape[0], 3)) * cfg.gps_white_m
    axis_factor = np.array([1.0, 1.0, cfg.gps_vel_vertical_factor])
    vn = rng.standard_normal((t.shape[0], 3)) * cfg.gps_vel_noise_mps * axis_factor
    var = sig**2 + cfg.gps_white_m**2
    cov = np.broadcast_to(np.diag(np.maximum(var, 1e-4)), (t.shape[0], 3, 3)).copy()
    return p + err + white, v + vn, err, cov


def fc_attitude_error(rng: np.random.Generator, cfg: SimConfig, t: np.ndarray) -> np.ndarray:
    """(K, 3) rad: the FC attitude error ``e`` (``q_fc = q_true Exp(e)``, body frame) at the
    uniform times ``t`` (s), per body axis, stationary, model ``cfg.fc_att_model``:

    - "gauss_markov" (default): first-order Gauss-Markov, std ``s = fc_att_sigma_deg``,
      correlation time ``fc_att_tau_s`` (increments over a lag L: ``s sqrt(2 (1 - exp(-L/tau)))``,
      a random walk of ``s sqrt(2 / tau)`` at short lags: 4.4 / 9.9 mrad/sqrt(s)).
    - "lowpass": the sum of (1) that Gauss-Markov process low-passed (first order, time constant
      ``T = fc_att_lowpass_s``) and rescaled to the same stationary std ``s`` (a second-order
      process: smooth, increments ``s L / sqrt(tau T)`` at short lags), (2) a fast
      Gauss-Markov part of density ``q = fc_att_walk_rad_per_sqrt_s`` and correlation time
      ``fc_att_walk_tau_s`` (a random walk below it), (3) white ``fc_att_white_rad`` per sample.
      Measured (experiments/calibration_budget/fc_attitude_noise.py): PX4 logs' attitude
      against their own gyro differ by 0.02-0.09 mrad rms over 30 ms and 0.04-0.9 mrad over
      1 s (random walk 0.05-0.66 mrad/sqrt(s), white <= 0.074 mrad); the default model is
      9-19x (sample.ulg) and 18-118x (sample_appended_multiple.ulg) rougher at 30 ms. ``q``
      adds the gyro's own 0.2 mrad/sqrt(s), which a comparison with the same gyro cannot
      see. With T = tau = 20 s the slow part is rougher than the logs at 1 s (0.7 / 1.6
      mrad): conservative. :func:`fc_attitude_increment_rms` is the closed form.
    """
    n = t.shape[0]
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    sig = np.radians(np.asarray(cfg.fc_att_sigma_deg, np.float64))
    if cfg.fc_att_model == "gauss_markov":
        if np.any(sig > 0):
            return gauss_markov(rng, n, dt, cfg.fc_att_tau_s, sig, dim=3)
        return np.zeros((n, 3))
    from scipy.signal import lfilter

    tau, T = float(cfg.fc_att_tau_s), float(cfg.fc_att_lowpass_s)
    # (1) slow: x' = (g - x) / T on g ~ GM(tau, s0), var(x) = s0^2 tau / (tau + T) -> s0 so that
    # var(x) = s^2. Exact discretisation of the cascade: start the low-pass after a burn-in of
    # 5 max(tau, T) (prepended samples, dropped) so that x is stationary at t[0].
    s0 = sig * math.sqrt((tau + T) / tau)
    nb = int(math.ceil(5.0 * max(tau, T) / dt))
    g = gauss_markov(rng, n + nb, dt, tau, s0, dim=3)
    a = math.exp(-dt / T)
    x = lfilter([1.0 - a], [1.0, -a], g, axis=0, zi=(a * g[:1]))[0][nb:]
    # (2) fast: GM with std q sqrt(tf / 2) (density q), (3) white
    q = np.asarray(cfg.fc_att_walk_rad_per_sqrt_s, np.float64)
    tf = float(cfg.fc_att_walk_tau_s)
    fast = gauss_markov(rng, n, dt, tf, q * math.sqrt(tf / 2.0), dim=3)
    white = rng.standard_normal((n, 3)) * np.asarray(cfg.fc_att_white_rad, np.float64)
    return x + fast + white


def fc_attitude_increment_rms(cfg: SimConfig, lag: float) -> np.ndarray:
    """(3,) rad: rms of ``e(t + lag) - e(t)`` per axis for :func:`fc_attitude_error`'s model
    (continuous time; the "lowpass" slow part's discretisation: exact to O(dt / T))."""
    s = np.radians(np.asarray(cfg.fc_att_sigma_deg, np.float64))
    tau = float(cfg.fc_att_tau_s)
    if cfg.fc_att_model == "gauss_markov":
        return s * math.sqrt(2.0 * (1.0 - math.exp(-lag / tau)))
    T = float(cfg.fc_att_lowpass_s)
    if abs(tau - T) < 1e-9 * tau:  # critically damped: rho = (1 + L/tau) exp(-L/tau)
        rho = (1.0 + lag / tau) * math.exp(-lag / tau)
    else:
        rho = (tau * math.exp(-lag / tau) - T * math.exp(-lag / T)) / (tau - T)
    q = np.asarray(cfg.fc_att_walk_rad_per_sqrt_s, np.float64)
    tf = float(cfg.fc_att_walk_tau_s)
    w = np.asarray(cfg.fc_att_white_rad, np.float64)
    var = 2 * s**2 * (1 - rho) + q**2 * tf * (1 - math.exp(-lag / tf)) + 2 * w**2
    return np.sqrt(var)


def fc_samples(
    traj: Trajectory,
    cfg: SimConfig,
    rng: np.random.Generator,
    t: np.ndarray,
    t_gps: np.ndarray,
    gps_err: np.ndarray,
):
    """Flight-controller EKF outputs at times t: (q (K, 4), p (K, 3), v (K, 3), att_err (K, 3))."""
    p, v, q = traj.state_at(t)
    dt = float(t[1] - t[0]) if t.shape[0] > 1 else 1.0
    att_err = fc_attitude_error(rng, cfg, t)
    q_fc = quat_multiply_np(q, quat_exp_np(att_err))
    q_fc = np.where(q_fc[:, :1] < 0, -q_fc, q_fc)
    e = np.stack([np.interp(t, t_gps, gps_err[:, i]) for i in range(3)], -1)
    alpha = min(1.0, dt / cfg.fc_pos_smooth_s)
    from scipy.signal import lfilter

    e_lp = lfilter([alpha], [1.0, alpha - 1.0], e, axis=0, zi=np.tile((1 - alpha) * e[:1], (1, 1)))[
        0
    ]
    p_fc = p + e_lp + rng.standard_normal(p.shape) * cfg.fc_pos_noise_m
    if cfg.fc_vel_sigma_mps > 0:
        ve = gauss_markov(rng, t.shape[0], dt, cfg.fc_vel_tau_s, cfg.fc_vel_sigma_mps, dim=3)
    else:
        ve = np.zeros((t.shape[0], 3))
    return q_fc, p_fc, v + ve, att_err
