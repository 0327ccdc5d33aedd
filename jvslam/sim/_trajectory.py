"""Smooth ground-truth trajectories with exact derivatives (fixed-wing and quadcopter).

Each profile is a velocity ``v_ned(t)`` built from septic smoothsteps (zero 1st-3rd derivatives
at both ends, so acceleration, jerk and hence the body angular rate are continuous) and an
attitude that is a smooth function of (velocity, acceleration, t):

- fixed-wing: the body x axis is the flight direction pitched up by the angle of attack,
  ``x_b = [cos(th) cos(psi), cos(th) sin(psi), -sin(th)]`` with th = flight-path angle + AoA;
  ``z_b`` is minus the specific force made orthogonal to ``x_b``. The specific force thus has no
  lateral (body y) component: a coordinated turn, bank = atan(v^2 / (R g)).
- quadcopter: ``z_b = -f / |f|`` (thrust along -z), ``x_b`` the heading projected orthogonal to it.

A smooth random wobble (sum of sinusoids, "turbulence") rotates the body on top. The
acceleration ``dv/dt`` and the body rate ``omega = vee(R^T dR/dt)`` are fourth-order central
differences of these closed-form functions with h = 1 ms (float64; truncation and rounding both
~1e-11 relative, i.e. exact for any sensor), so IMU readings are exact; positions are the
4-point Gauss-Legendre integral of ``v_ned`` over each 1 ms step (exact for the quadcopter's
polynomials, ~1e-12 m otherwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._quaternion_np import (  # noqa: F401 - re-exported (tests, experiments)
    euler_to_rotmat_np,
    quat_exp_np,
    quat_from_rotmat_np,
    quat_log_np,
    quat_multiply_np,
    quat_to_rotmat_np,
)
from ._config import SimConfig

__all__ = ["Trajectory", "make_trajectory", "GRAVITY"]

GRAVITY = 9.80665
"""Standard gravity (m/s^2): g_ned = [0, 0, +GRAVITY]; the simulator uses it everywhere."""

_GL_X = np.array([-0.8611363115940526, -0.3399810435848563, 0.3399810435848563, 0.8611363115940526])
_GL_W = np.array([0.3478548451374538, 0.6521451548625461, 0.6521451548625461, 0.3478548451374538])
_CHUNK = 8192
_BODY_HEIGHT_ON_GROUND_M = 0.25


# ----------------------------------------------------------------------------- smoothsteps
def _s7(x):
    """Septic smoothstep 0 -> 1 on [0, 1], flat outside (C3)."""
    x = np.clip(x, 0.0, 1.0)
    return x**4 * (35.0 - 84.0 * x + 70.0 * x**2 - 20.0 * x**3)


def _ds7(x):
    """d/dx of ``_s7``."""
    x = np.clip(x, 0.0, 1.0)
    return 140.0 * x**3 * (1.0 - x) ** 3


def _is7(x):
    """Integral of ``_s7`` from -inf (0 for x < 0; 0.5 + (x - 1) for x > 1)."""
    xc = np.clip(x, 0.0, 1.0)
    inside = xc**5 * (7.0 - 14.0 * xc + 10.0 * xc**2 - 2.5 * xc**3)
    return inside + np.maximum(x - 1.0, 0.0)


def _normalize(v):
    return v / np.sqrt(np.sum(v * v, axis=-1, keepdims=True))


def _dot(a, b):
    return np.sum(a * b, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------- profiles
def _fixed_wing_plan(cfg: SimConfig) -> dict[str, np.ndarray]:
    """Curvature breakpoints along the horizontal arc length: climb-out, a circle, racetracks."""
    V, R = cfg.cruise_speed_mps, cfg.turn_radius_m
    T = cfg.takeoff_accel_time_s
    s_liftoff = V * T * float(_is7(cfg.liftoff_time_s / T))
    total = V * (cfg.duration_s + 10.0) + 1000.0
    segs: list[tuple[float, float]] = [(s_liftoff + cfg.climbout_leg_m, 0.0)]  # (length, kappa)
    segs.append((2.0 * math.pi * R, -1.0 / R))  # a full left circle
    lap = 0
    while sum(s for s, _ in segs) < total:
        d = -1.0 if lap % 2 == 0 else 1.0  # alternate the racetrack direction every lap
        segs += [
            (cfg.leg_m, 0.0),
            (math.pi * R, d / R),
            (cfg.leg_m, 0.0),
            (3.0 * math.pi * R, d / R),  # half turn + a full circle over the same ground
        ]
        lap += 1
    s_break, dk = [], []
    s_acc, k_prev = 0.0, 0.0
    for length, k in segs:
        if k != k_prev:
            s_break.append(s_acc)
            dk.append(k - k_prev)
        s_acc += length
        k_prev = k
    return {"s_break": np.array(s_break), "dkappa": np.array(dk)}


def _quad_plan(cfg: SimConfig) -> dict[str, np.ndarray]:
    """Displacement and yaw events (start time, duration, delta) for the quadcopter."""
    rng = np.random.default_rng([cfg.seed, 11])
    t_start, t_dur, dp = [2.0], [10.0], [np.array([0.0, 0.0, -cfg.quad_alt_m])]
    y_start, y_dur, dy = [], [], []
    t = 12.0 + cfg.quad_hover_s
    psi = math.radians(cfg.initial_heading_deg)
    i = 0
    while t < cfg.duration_s + 10.0:
        L = cfg.quad_leg_m
        T = 2.1875 * L / cfg.quad_speed_mps
        dz = float(rng.uniform(-8.0, 8.0)) if i % 2 else 0.0
        t_start.append(t)
        t_dur.append(T)
        dp.append(np.array([L * math.cos(psi), L * math.sin(psi), dz]))
        t += T + 0.5 * cfg.quad_hover_s
        turn = math.radians(90.0 if i % 3 != 2 else -135.0)
        y_start.append(t)
        y_dur.append(4.0)
        dy.append(turn)
        psi += turn
        t += 4.0 + 0.5 * cfg.quad_hover_s
        i += 1
    return {
        "t_start": np.array(t_start),
        "t_dur": np.array(t_dur),
        "dp": np.array(dp),
        "y_start": np.array(y_start),
        "y_dur": np.array(y_dur),
        "dyaw": np.array(dy),
    }


def _wobble_params(cfg: SimConfig) -> dict[str, np.ndarray]:
    rng = np.random.default_rng([cfg.seed, 7])
    n = 6
    freq = rng.uniform(0.2, 1.6, size=(3, n))
    phase = rng.uniform(0.0, 2.0 * math.pi, size=(3, n))
    amp = rng.uniform(0.5, 1.0, size=(3, n)) / np.sqrt(freq)
    amp *= math.sqrt(2.0) / np.sqrt(np.sum(amp**2, axis=1, keepdims=True))  # RMS 1 per axis
    amp *= math.radians(cfg.turbulence_deg) * np.array([[1.0], [0.8], [0.5]])
    return {"freq": freq, "phase": phase, "amp": amp}


def _build_functions(cfg: SimConfig):
    """(v_ned(t), R_ned_from_body(t)) as vectorised numpy functions of t (N,) float64 s."""
    g_ned = np.array([0.0, 0.0, GRAVITY])
    wob = _wobble_params(cfg)
    psi0 = math.radians(cfg.initial_heading_deg)

    if cfg.profile == "fixed-wing":
        plan = _fixed_wing_plan(cfg)
        V, Tacc = cfg.cruise_speed_mps, cfg.takeoff_accel_time_s
        Ltr = cfg.turn_transition_m
        t_lo, c = cfg.liftoff_time_s, cfg.climb_rate_mps
        t_top = t_lo + cfg.cruise_alt_m / c
        Tr = 4.0
        alpha0 = math.radians(cfg.angle_of_attack_deg)
        air_t = t_lo

        def heading(t):
            s = V * Tacc * _is7(t / Tacc)
            x = (s[:, None] - plan["s_break"][None, :]) / Ltr + 0.5
            return psi0 + np.sum(plan["dkappa"] * Ltr * _is7(x), axis=1)

        def v_ned(t):
            vh = V * _s7(t / Tacc)
            psi = heading(t)
            climb = c * (_s7((t - t_lo) / Tr) - _s7((t - t_top) / Tr))
            env = _s7((t - t_top - Tr) / 8.0)
            wave = (
                cfg.alt_wave_mps * env * np.sin(2.0 * np.pi * (t - t_top) / cfg.alt_wave_period_s)
            )
            return np.stack([vh * np.cos(psi), vh * np.sin(psi), -(climb + wave)], -1)

        def attitude(t, v, a):
            vh = np.sqrt(v[:, 0] ** 2 + v[:, 1] ** 2)
            gamma = np.arctan2(-v[:, 2], vh + 1e-3)
            psi = heading(t)
            th = gamma + alpha0 * _s7((t - t_lo + 1.5) / 2.0)
            x = np.stack([np.cos(th) * np.cos(psi), np.cos(th) * np.sin(psi), -np.sin(th)], -1)
            f = a - g_ned
            z = _normalize(-(f - _dot(f, x) * x))
            y = np.cross(z, x)
            return np.stack([x, y, z], axis=-1)

    else:
        qp = _quad_plan(cfg)
        air_t = 2.0

        def v_ned(t):
            x = (t[:, None] - qp["t_start"][None, :]) / qp["t_dur"][None, :]
            ds = _ds7(x) / qp["t_dur"][None, :]
            return ds @ qp["dp"]

        def attitude(t, v, a):
            x = (t[:, None] - qp["y_start"][None, :]) / qp["y_dur"][None, :]
            psi = psi0 + _s7(x) @ qp["dyaw"]
            h = np.stack([np.cos(psi), np.sin(psi), 0.0 * psi], -1)
            f = a - g_ned
            z = _normalize(-f)
            x = _normalize(h - _dot(h, z) * z)
            y = np.cross(z, x)
            return np.stack([x, y, z], axis=-1)

    def accel(t):
        return _fd4(v_ned, t, _H_ACC)

    def R_ned_from_body(t):
        env = _s7((t - air_t) / 3.0)[:, None]
        arg = 2.0 * np.pi * wob["freq"][None] * t[:, None, None] + wob["phase"][None]
        e = env * np.sum(wob["amp"][None] * (np.sin(arg) - np.sin(wob["phase"])[None]), -1)
        return attitude(t, v_ned(t), accel(t)) @ euler_to_rotmat_np(e)

    return v_ned, accel, R_ned_from_body


_H_ACC = 1e-3
_H_ROT = 1e-3


def _fd4(fn, t, h):
    """Fourth-order central difference d fn / dt (truncation ~h^4 f^(5) / 30, ~1e-12 here)."""
    return (fn(t - 2 * h) - 8.0 * fn(t - h) + 8.0 * fn(t + h) - fn(t + 2 * h)) / (12.0 * h)


euler_zyx_to_rotmat_np = euler_to_rotmat_np
"""[roll, pitch, yaw] (rad) -> Rz(yaw) Ry(pitch) Rx(roll) (``jvslam._quaternion_np``)."""


# ----------------------------------------------------------------------------- trajectory
@dataclass(frozen=True)
class Trajectory:
    """Ground truth sampled on a uniform grid (default 1 kHz), numpy float64.

    Attributes:
        t: (N,) s since the start of the flight (telemetry clock minus its start value).
        p_ned: (N, 3) m, body (IMU) origin in NED.
        v_ned: (N, 3) m/s.
        a_ned: (N, 3) m/s^2, kinematic acceleration dv/dt.
        q_ned_from_body: (N, 4) Hamilton [w, x, y, z].
        omega_body: (N, 3) rad/s, body angular rate in FRD (what an ideal gyro reads).
        f_body: (N, 3) m/s^2, specific force R^T (a - g), g_ned = [0, 0, 9.80665].
    """

    t: np.ndarray
    p_ned: np.ndarray
    v_ned: np.ndarray
    a_ned: np.ndarray
    q_ned_from_body: np.ndarray
    omega_body: np.ndarray
    f_body: np.ndarray

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    def state_at(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p_ned (..., 3), v_ned (..., 3), q_ned_from_body (..., 4)) at arbitrary times (s).

        Quintic Hermite on (p, v, a) and rotation-vector interpolation with the endpoint rates
        (cubic on SO(3)); errors are far below 1e-6 m / 1e-8 rad at the 1 kHz grid.
        """
        t = np.asarray(t, dtype=np.float64)
        dt = self.dt
        k = np.clip(np.floor((t - self.t[0]) / dt).astype(np.int64), 0, len(self.t) - 2)
        u = ((t - self.t[k]) / dt)[..., None]
        p0, p1 = self.p_ned[k], self.p_ned[k + 1]
        v0, v1 = self.v_ned[k] * dt, self.v_ned[k + 1] * dt
        a0, a1 = self.a_ned[k] * dt * dt, self.a_ned[k + 1] * dt * dt
        u2, u3, u4, u5 = u * u, u**3, u**4, u**5
        h00 = 1 - 10 * u3 + 15 * u4 - 6 * u5
        h10 = u - 6 * u3 + 8 * u4 - 3 * u5
        h20 = 0.5 * u2 - 1.5 * u3 + 1.5 * u4 - 0.5 * u5
        h01 = 10 * u3 - 15 * u4 + 6 * u5
        h11 = -4 * u3 + 7 * u4 - 3 * u5
        h21 = 0.5 * u3 - u4 + 0.5 * u5
        p = h00 * p0 + h10 * v0 + h20 * a0 + h01 * p1 + h11 * v1 + h21 * a1
        # velocity: cubic Hermite on (v, a)
        g00, g10 = 2 * u3 - 3 * u2 + 1, u3 - 2 * u2 + u
        g01, g11 = -2 * u3 + 3 * u2, u3 - u2
        v = (g00 * v0 + g10 * a0 + g01 * v1 + g11 * a1) / dt
        # attitude: q0 exp(phi(u)), phi cubic with phi(0)=0, phi'(0)=w0 dt, phi(1)=d, phi'(1)~w1 dt
        q0, q1 = self.q_ned_from_body[k], self.q_ned_from_body[k + 1]
        q0c = q0 * np.array([1.0, -1.0, -1.0, -1.0])
        d = quat_log_np(quat_multiply_np(q0c, q1))
        w0, w1 = self.omega_body[k] * dt, self.omega_body[k + 1] * dt
        phi = g10 * w0 + g01 * d + g11 * w1
        q = quat_multiply_np(q0, quat_exp_np(phi))
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        return p, v, np.where(q[..., :1] < 0.0, -q, q)


def make_trajectory(cfg: SimConfig) -> Trajectory:
    """Sample the configured profile on the truth grid (1 kHz) over ``cfg.duration_s`` (+1 s)."""
    dt = 1.0 / cfg.truth_rate_hz
    n = int(round((cfg.duration_s + 1.0) / dt)) + 1
    v_fn, a_fn, R_fn = _build_functions(cfg)
    t = np.arange(n, dtype=np.float64) * dt
    R = np.empty((n, 3, 3))
    omega = np.empty((n, 3))
    v = np.empty((n, 3))
    a = np.empty((n, 3))
    steps = np.empty((n, 3))
    for i0 in range(0, n, _CHUNK):
        tc = t[i0 : i0 + _CHUNK]
        Rc = R_fn(tc)
        dR = _fd4(R_fn, tc, _H_ROT)
        W = np.swapaxes(Rc, -1, -2) @ dR
        omega[i0 : i0 + _CHUNK] = 0.5 * np.stack(
            [W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], -1
        )
        R[i0 : i0 + _CHUNK] = Rc
        v[i0 : i0 + _CHUNK] = v_fn(tc)
        a[i0 : i0 + _CHUNK] = a_fn(tc)
        tn = (tc[:, None] + 0.5 * dt * (1.0 + _GL_X[None, :])).reshape(-1)
        vn = v_fn(tn).reshape(tc.shape[0], 4, 3)
        steps[i0 : i0 + _CHUNK] = np.einsum("j,kjc->kc", _GL_W * 0.5 * dt, vn)
    p = np.zeros((n, 3))
    p[1:] = np.cumsum(steps[:-1], axis=0)
    p[:, 2] -= _BODY_HEIGHT_ON_GROUND_M
    # re-orthonormalise (R is orthonormal to rounding already) and convert
    q = quat_from_rotmat_np(R)
    f = np.einsum("nji,nj->ni", quat_to_rotmat_np(q), a - np.array([0.0, 0.0, GRAVITY]))
    return Trajectory(t, p, v, a, q, omega, f)
