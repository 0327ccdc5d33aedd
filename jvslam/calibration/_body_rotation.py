"""The body's rotation between any two telemetry times, continuous and differentiable in time.

From gyro samples ``w_i`` (rad/s, body FRD) at stamps ``s_i`` the angular rate is taken as
piecewise linear between stamps (a sample is the rate *at* its stamp; for a simulator sample
that is the mean over an interval centred on its stamp, the same to second order, with no
half-interval shift, which a zero-order hold from the stamp would introduce). The attitude at
the stamps ``q_i`` (relative to the first) is integrated once in float64 numpy with the exact
increment of a linear rate to second order, ``dphi_i = (w_i + w_{i+1}) T / 2 +
T^2 / 12 (w_i x w_{i+1})`` (the coning term). Inside a segment ``q(t) = q_i exp(w_i tau +
(w_{i+1} - w_i) tau^2 / (2 T))``, so the relative rotation ``Log(q(t0)^-1 q(t1))`` is a
smooth jnp function of ``t0, t1`` (the time offset is traced).

When only the flight controller's attitude ``q_ned_from_body`` is logged (e.g. every 30 ms),
it is turned into rate samples first: ``w = Log(q_i^-1 q_{i+1}) / T`` stamped at the interval
midpoints (the mean rate over the interval), corrected to point values with the second
difference of the means, and then treated like a gyro (bias 0). The interpolation of 30 ms
samples costs little (trapezoid error ~T^3 |d3w/dt3| / 12; measured on the simulator's 60 s
flights: 0.03-0.07 mrad per 0.25 s frame pair on noise-free attitude, the same as a slerp of
the attitude itself): what limits attitude-only telemetry is the FC attitude's own error
(docs/calibration.md, "Attitude-only telemetry (session 9)").
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..models import quat_exp, quat_inverse, quat_log, quat_multiply

Array = jax.Array


def _qexp_np(phi: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(phi, axis=-1, keepdims=True)
    half = 0.5 * a
    small = a < 1e-8
    s = np.where(small, 0.5 - a * a / 48.0, np.sin(half) / np.where(small, 1.0, a))
    return np.concatenate([np.cos(half), s * phi], axis=-1)


def _qmul_np(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        -1,
    )


def _qlog_np(q: np.ndarray) -> np.ndarray:
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(n, q[..., :1])
    return np.where(n > 1e-12, ang / np.where(n > 1e-12, n, 1.0), 2.0 / q[..., :1]) * v


class BodyRates(eqx.Module):
    """Angular-rate samples (piecewise linear) and their integrated attitude (a PyTree).

    Attributes:
        t: (N,) sample times, s since the calibration's time origin (telemetry clock).
        w: (N, 3) rad/s body FRD, with ``bias_ref`` already subtracted.
        q: (N, 4) attitude at the samples relative to the first (Hamilton, w first).
        bias_ref: (3,) the gyro bias subtracted before integrating (rad/s).
    """

    t: Array
    w: Array
    q: Array
    bias_ref: Array

    @property
    def t_start(self) -> float:
        return float(self.t[0])

    @property
    def t_end(self) -> float:
        return float(self.t[-1])


def make_body_rates(t: np.ndarray, w: np.ndarray, bias: np.ndarray | None = None) -> BodyRates:
    """Integrate rate samples ``w`` (N, 3) rad/s at increasing times ``t`` (N,) s."""
    t = np.asarray(t, np.float64)
    bias = np.zeros(3) if bias is None else np.asarray(bias, np.float64)
    w = np.asarray(w, np.float64) - bias
    T = np.diff(t)[:, None]
    dphi = 0.5 * (w[:-1] + w[1:]) * T + (T * T / 12.0) * np.cross(w[:-1], w[1:])
    dq = _qexp_np(dphi)
    q = np.empty((t.shape[0], 4))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    for i in range(dq.shape[0]):  # sequential product (numpy; ~10 us per 1000 samples)
        q[i + 1] = _qmul_np(q[i], dq[i])
        if i % 256 == 255:
            q[i + 1] /= np.linalg.norm(q[i + 1])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return BodyRates(jnp.asarray(t), jnp.asarray(w), jnp.asarray(q), jnp.asarray(bias))


def rates_from_attitude(
    t: np.ndarray, q_ned_from_body: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rate samples from an attitude stream: ``(t_mid (N-1,), w (N-1, 3))`` with
    ``w_i = Log(q_i^-1 q_{i+1}) / (t_{i+1} - t_i)`` (body frame) at the interval midpoints."""
    t = np.asarray(t, np.float64)
    q = np.asarray(q_ned_from_body, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    qi = q[:-1] * np.array([1.0, -1.0, -1.0, -1.0])
    rel = _qmul_np(qi, q[1:])
    dt = np.diff(t)
    keep = dt > 0
    w = _qlog_np(rel[keep]) / dt[keep, None]
    tm = 0.5 * (t[:-1] + t[1:])[keep]
    # interval means -> point values at the midpoints: w(m_i) = mean_i - T^2 w''/24, with w''
    # from the neighbouring means (exact for a quadratic rate on a uniform grid); without it a
    # piecewise-linear interpolant of 30 ms means is ~1 % off for 1-2 Hz motion
    if w.shape[0] >= 3:
        corr = (w[:-2] - 2.0 * w[1:-1] + w[2:]) / 24.0
        w = w.copy()
        w[1:-1] -= corr
    return tm, w


def attitude_at(rates: BodyRates, t: Array) -> Array:
    """(..., 4) attitude relative to the first sample at times ``t`` (...,) s; clamped to the
    sample span (callers mask times outside it). Differentiable in ``t``."""
    t = jnp.asarray(t, rates.t.dtype)
    n = rates.t.shape[0]
    i = jnp.clip(jnp.searchsorted(rates.t, t, side="right") - 1, 0, n - 2)
    t0 = rates.t[i]
    T = rates.t[i + 1] - t0
    tau = jnp.clip(t - t0, 0.0, T)
    w0, w1 = rates.w[i], rates.w[i + 1]
    Ts = jnp.where(T > 0, T, 1.0)
    phi = w0 * tau[..., None] + (w1 - w0) * (tau * tau / (2.0 * Ts))[..., None]
    return quat_multiply(rates.q[i], quat_exp(phi))


def relative_rotation(rates: BodyRates, t0: Array, t1: Array) -> Array:
    """(..., 3) ``Log(q(t0)^-1 q(t1))``: the body rotation from t0 to t1 as a rotation
    vector in the body frame at t0 (rad), i.e. ``Log(R_b0_from_b1)``."""
    return quat_log(quat_multiply(quat_inverse(attitude_at(rates, t0)), attitude_at(rates, t1)))


def covered(rates: BodyRates, t0: Array, t1: Array) -> Array:
    """(...,) bool: [t0, t1] lies inside the sample span."""
    return (t0 >= rates.t[0]) & (t1 <= rates.t[-1])
