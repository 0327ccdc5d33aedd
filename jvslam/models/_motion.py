"""Motion models x_k = f(x_{k-1}, u, dt, n) with process noise, for EKF prediction (RT-SLAM style).

Every model is an equinox Module holding its noise parameters (traced, stored as log-std so
gradient tuning stays unconstrained) with

- ``transition(x, u, dt, n)``: the full model with the discrete noise input ``n`` (``noise_dim``),
- ``propagate(x, u, dt)``: ``transition`` at ``n = 0``,
- ``noise_cov(dt, dtype)``: covariance ``Q_n`` of ``n`` (continuous densities discretised),
- ``noise_jacobian(x, u, dt)``: ``G = df/dn`` at ``n = 0`` (by ``jax.jacfwd``),
- ``process_noise(x, u, dt)``: ``Q = G Q_n G^T`` (``state_dim`` square, symmetric PSD),
- ``jacobians(x, u, dt)``: ``(F, G)`` with ``F = df/dx``,
- ``predict(x, P, u, dt)``: ``(f(x), F P F^T + Q)``.

States are flat vectors with documented index slices (module constants). Quaternions are
Hamilton ``q_ned_from_body`` [w, x, y, z], re-normalised after each step *without* the sign
flip of ``quat_normalize`` (flipping q -> -q would be a jump in the filter state).

Covariance convention (chosen: **4-dim quaternion in the covariance**, as RT-SLAM and MonoSLAM):
the EKF covariance is over the flat state vector, so ``F = jax.jacfwd(f)`` applies directly; the
quaternion block of ``Q`` is rank 3 (noise acts through ``dq/dtheta``). For error-state
consumers (NEES, tuning, error-state EKFs) :func:`error_state_jacobian`,
:func:`error_state_projection`, :func:`covariance_to_error_state`,
:func:`covariance_from_error_state`, :func:`state_retract` and :func:`state_difference` map
between the full state and the minimal one (3-dim rotation vector per quaternion, right/body
perturbation ``q = q_hat * exp(dtheta)``).
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from jvslam._numerics import symmetrize
from jvslam.models._rotation import quat_conjugate, quat_exp, quat_log, quat_multiply, quat_rotate

Array = jax.Array

__all__ = [
    "CV_P",
    "CV_Q",
    "CV_V",
    "CV_W",
    "ODO_P",
    "ODO_Q",
    "INS_P",
    "INS_Q",
    "INS_V",
    "INS_BA",
    "INS_BG",
    "INS_G",
    "AbstractMotionModel",
    "ConstantVelocityModel",
    "CentredConstantVelocityModel",
    "OdometryModel",
    "InertialModel",
    "inertial_transition",
    "integrate_imu",
    "quat_renormalize",
    "quat_tangent_jacobian",
    "error_state_jacobian",
    "error_state_projection",
    "covariance_to_error_state",
    "covariance_from_error_state",
    "state_retract",
    "state_difference",
]

# Constant velocity (13): [p_body_in_ned(3), q_ned_from_body(4), v_ned(3), w_body(3)]
CV_P = slice(0, 3)
CV_Q = slice(3, 7)
CV_V = slice(7, 10)
CV_W = slice(10, 13)
# Odometry (7): [p_body_in_ned(3), q_ned_from_body(4)]
ODO_P = slice(0, 3)
ODO_Q = slice(3, 7)
# Inertial (19): [p_body_in_ned, q_ned_from_body, v_ned, accel_bias, gyro_bias, gravity_ned]
INS_P = slice(0, 3)
INS_Q = slice(3, 7)
INS_V = slice(7, 10)
INS_BA = slice(10, 13)
INS_BG = slice(13, 16)
INS_G = slice(16, 19)


def quat_renormalize(q: Array) -> Array:
    """q / |q| keeping the sign (a zero quaternion becomes the identity; never NaN)."""
    n2 = jnp.sum(q * q, axis=-1, keepdims=True)
    ok = n2 > 0.0
    qn = q / jnp.sqrt(jnp.where(ok, n2, 1.0))
    return jnp.where(ok, qn, jnp.zeros_like(q).at[..., 0].set(1.0))


def _std(log_std: Array, dtype) -> Array:
    return jnp.broadcast_to(jnp.exp(log_std).astype(dtype), (3,))


def _log(x) -> Array:
    return jnp.log(jnp.asarray(x, dtype=jnp.result_type(float)))


def _integrated_white_cov(sigma: Array, dt: Array) -> Array:
    """(6, 6) covariance of [integral, state] for a per-axis white derivative of density sigma.

    For x' = w (white, PSD sigma^2): Var(dx) = s^2 dt, Var(int) = s^2 dt^3 / 3,
    Cov = s^2 dt^2 / 2 (exact discretisation of the double integrator, e.g. Bar-Shalom,
    "Estimation with Applications to Tracking and Navigation", sec. 6.2.2).
    """
    s2 = jnp.diag(sigma * sigma)
    return jnp.block([[s2 * dt**3 / 3.0, s2 * dt**2 / 2.0], [s2 * dt**2 / 2.0, s2 * dt]])


class AbstractMotionModel(eqx.Module):
    """Base class: subclasses define the class variables and ``transition`` / ``noise_cov``."""

    state_dim: ClassVar[int]
    input_dim: ClassVar[int]
    noise_dim: ClassVar[int]
    quat_starts: ClassVar[tuple[int, ...]]  # index of each quaternion block in the state

    @abc.abstractmethod
    def transition(self, x: Array, u: Array | None, dt: Array, n: Array) -> Array:
        """x_k = f(x_{k-1}, u, dt, n)."""

    @abc.abstractmethod
    def noise_cov(self, dt: Array, dtype=jnp.float32) -> Array:
        """Covariance (noise_dim, noise_dim) of the discrete noise input n over a step dt."""

    def _zero_noise(self, x: Array) -> Array:
        return jnp.zeros((self.noise_dim,), dtype=x.dtype)

    def propagate(self, x: Array, u: Array | None, dt: Array) -> Array:
        """Noise-free prediction f(x, u, dt, 0)."""
        return self.transition(x, u, dt, self._zero_noise(x))

    def jacobians(self, x: Array, u: Array | None, dt: Array) -> tuple[Array, Array]:
        """``(F, G) = (df/dx, df/dn)`` at n = 0, shapes (n, n) and (n, noise_dim)."""
        n0 = self._zero_noise(x)
        return jax.jacfwd(self.transition, argnums=(0, 3))(x, u, dt, n0)

    def noise_jacobian(self, x: Array, u: Array | None, dt: Array) -> Array:
        """G = df/dn at n = 0, (state_dim, noise_dim)."""
        return jax.jacfwd(self.transition, argnums=3)(x, u, dt, self._zero_noise(x))

    def process_noise(self, x: Array, u: Array | None, dt: Array) -> Array:
        """Q = G Q_n G^T (state_dim, state_dim), symmetric PSD."""
        G = self.noise_jacobian(x, u, dt)
        return symmetrize(G @ self.noise_cov(dt, x.dtype) @ G.T)

    def predict(self, x: Array, P: Array, u: Array | None, dt: Array) -> tuple[Array, Array]:
        """EKF prediction of (x, P) with the full-state (4-dim quaternion) covariance."""
        F, G = self.jacobians(x, u, dt)
        Q = G @ self.noise_cov(dt, x.dtype) @ G.T
        return self.propagate(x, u, dt), symmetrize(F @ P @ F.T + Q)


class ConstantVelocityModel(AbstractMotionModel):
    """Constant linear and angular velocity (Davison's MonoSLAM / RT-SLAM ``ConstantVelocity``).

    State (13): ``[p_body_in_ned(3) m, q_ned_from_body(4), v_ned(3) m/s, w_body(3) rad/s]``
    (slices ``CV_P, CV_Q, CV_V, CV_W``). No input (``u`` is ignored, pass None).

        p' = p + v dt + n_p          v' = v + n_v
        q' = q * exp(w dt + n_th)    w' = w + n_w

    Noise n (12) = ``[n_p, n_v, n_th, n_w]``: white linear acceleration in NED with density
    ``sigma_accel`` (m/s^2/sqrt(Hz)) and white angular acceleration in body with density
    ``sigma_alpha`` (rad/s^2/sqrt(Hz)), discretised exactly per axis:
    ``Var(n_v) = s^2 dt``, ``Var(n_p) = s^2 dt^3/3``, ``Cov(n_p, n_v) = s^2 dt^2/2``.
    """

    log_sigma_accel: Array
    log_sigma_alpha: Array

    state_dim: ClassVar[int] = 13
    input_dim: ClassVar[int] = 0
    noise_dim: ClassVar[int] = 12
    quat_starts: ClassVar[tuple[int, ...]] = (3,)

    def __init__(self, sigma_accel=1.0, sigma_alpha=1.0):
        """``sigma_accel`` m/s^2/sqrt(Hz), ``sigma_alpha`` rad/s^2/sqrt(Hz); scalar or (3,)."""
        self.log_sigma_accel = _log(sigma_accel)
        self.log_sigma_alpha = _log(sigma_alpha)

    def transition(self, x: Array, u: Array | None, dt: Array, n: Array) -> Array:
        dt, n = jnp.asarray(dt, x.dtype), jnp.asarray(n, x.dtype)
        p, q, v, w = x[CV_P], x[CV_Q], x[CV_V], x[CV_W]
        q_new = quat_renormalize(quat_multiply(q, quat_exp(w * dt + n[6:9])))
        return jnp.concatenate([p + v * dt + n[0:3], q_new, v + n[3:6], w + n[9:12]])

    def noise_cov(self, dt: Array, dtype=jnp.float32) -> Array:
        dt = jnp.asarray(dt, dtype)
        lin = _integrated_white_cov(_std(self.log_sigma_accel, dtype), dt)
        ang = _integrated_white_cov(_std(self.log_sigma_alpha, dtype), dt)
        z = jnp.zeros((6, 6), dtype)
        return jnp.block([[lin, z], [z, ang]])


class CentredConstantVelocityModel(ConstantVelocityModel):
    """Robot-centred constant velocity: the CV model expressed in a moving reference frame.

    State (13): ``[p_body_in_ref(3), q_ref_from_body(4), v_in_ref(3), w_body(3)]`` where ``ref``
    is the body frame at the last re-centring (typically the previous camera frame), so right
    after :meth:`recentre` the pose part is exactly ``p = 0, q = identity`` and the filter state
    (landmarks included) lives in body coordinates (robocentric mapping, Castellanos et al. 2007;
    Civera et al. 2010). Between re-centrings the equations and noise are those of
    :class:`ConstantVelocityModel` with NED replaced by ``ref``. The world pose of ``ref``
    (``p_ref_in_ned, q_ned_from_ref``) is kept outside the filter state (or as extra states).
    """

    def recentre(self, x: Array) -> tuple[Array, Array, Array]:
        """Move the reference to the current body frame.

        Returns ``(x_new, p_body_in_ref, q_ref_from_body)``: ``x_new`` has p = 0, q = identity,
        ``v_new = R_ref_from_body^T v`` (velocity in the new reference), w unchanged; the pair is
        the pose increment, used to compose the world pose (:meth:`compose_reference`) and to move
        landmarks (``landmark_change_frame`` with ``R_new_from_old = R^T``,
        ``p_old_in_new = -R^T p``). Linear in the map; differentiate it for the covariance.
        """
        p, q, v, w = x[CV_P], x[CV_Q], x[CV_V], x[CV_W]
        q_inv = q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=x.dtype)
        v_new = quat_rotate(q_inv, v)
        ident = jnp.zeros((4,), x.dtype).at[0].set(1.0)
        x_new = jnp.concatenate([jnp.zeros((3,), x.dtype), ident, v_new, w])
        return x_new, p, q

    @staticmethod
    def compose_reference(
        p_ref_in_ned: Array, q_ned_from_ref: Array, p_body_in_ref: Array, q_ref_from_body: Array
    ) -> tuple[Array, Array]:
        """World pose of the body: ``(p_body_in_ned, q_ned_from_body)``."""
        p = p_ref_in_ned + quat_rotate(q_ned_from_ref, p_body_in_ref)
        q = quat_renormalize(quat_multiply(q_ned_from_ref, q_ref_from_body))
        return p, q

    def to_world(self, x: Array, p_ref_in_ned: Array, q_ned_from_ref: Array) -> Array:
        """The equivalent :class:`ConstantVelocityModel` state in NED."""
        p, q = self.compose_reference(p_ref_in_ned, q_ned_from_ref, x[CV_P], x[CV_Q])
        v = quat_rotate(q_ned_from_ref, x[CV_V])
        return jnp.concatenate([p, q, v, x[CV_W]])


class OdometryModel(AbstractMotionModel):
    """Pose driven by measured body-frame increments (RT-SLAM ``RobotOdometry``).

    State (7): ``[p_body_in_ned(3), q_ned_from_body(4)]`` (``ODO_P, ODO_Q``).
    Input u (6): ``[dp_body(3) m, dphi(3) rad]``: translation of the body between the two
    instants expressed in the *previous* body frame, and the rotation vector of
    ``q_prev_from_new``. Noise n (6) on the increments, std per increment ``sigma_dp`` (m) and
    ``sigma_dphi`` (rad), independent of dt (odometry noise accrues per step, not per second):

        p' = p + R(q) (dp + n_dp)        q' = q * exp(dphi + n_dphi)
    """

    log_sigma_dp: Array
    log_sigma_dphi: Array

    state_dim: ClassVar[int] = 7
    input_dim: ClassVar[int] = 6
    noise_dim: ClassVar[int] = 6
    quat_starts: ClassVar[tuple[int, ...]] = (3,)

    def __init__(self, sigma_dp=0.01, sigma_dphi=0.001):
        self.log_sigma_dp = _log(sigma_dp)
        self.log_sigma_dphi = _log(sigma_dphi)

    def transition(self, x: Array, u: Array, dt: Array, n: Array) -> Array:
        u, n = jnp.asarray(u, x.dtype), jnp.asarray(n, x.dtype)
        p, q = x[ODO_P], x[ODO_Q]
        p_new = p + quat_rotate(q, u[0:3] + n[0:3])
        q_new = quat_renormalize(quat_multiply(q, quat_exp(u[3:6] + n[3:6])))
        return jnp.concatenate([p_new, q_new])

    def noise_cov(self, dt: Array, dtype=jnp.float32) -> Array:
        s = jnp.concatenate([_std(self.log_sigma_dp, dtype), _std(self.log_sigma_dphi, dtype)])
        return jnp.diag(s * s)


def inertial_transition(x: Array, u: Array, dt: Array, n: Array | None = None) -> Array:
    """Strapdown step of the 19-state inertial model (see :class:`InertialModel`)."""
    if n is None:
        n = jnp.zeros((12,), x.dtype)
    u, dt, n = jnp.asarray(u, x.dtype), jnp.asarray(dt, x.dtype), jnp.asarray(n, x.dtype)
    p, q, v = x[INS_P], x[INS_Q], x[INS_V]
    ba, bg, g = x[INS_BA], x[INS_BG], x[INS_G]
    a_m, w_m = u[0:3], u[3:6]
    dtheta = (w_m - bg) * dt + n[3:6]
    # attitude at mid-interval: second-order accurate rotation of the specific force
    q_mid = quat_multiply(q, quat_exp(0.5 * dtheta))
    dv_ned = quat_rotate(q_mid, (a_m - ba) * dt - n[0:3]) + g * dt
    p_new = p + v * dt + 0.5 * dv_ned * dt
    v_new = v + dv_ned
    q_new = quat_renormalize(quat_multiply(q, quat_exp(dtheta)))
    return jnp.concatenate([p_new, q_new, v_new, ba + n[6:9], bg + n[9:12], g])


def integrate_imu(x: Array, accel: Array, gyro: Array, dt: Array, mask: Array) -> Array:
    """Integrate a padded block of K IMU samples (noise-free) with ``lax.scan``.

    ``accel`` (K, 3) specific force (m/s^2, body FRD), ``gyro`` (K, 3) rad/s body, ``dt`` (K,) s
    (sample i is held over the dt[i] that follows it), ``mask`` (K,) bool: False samples
    (padding) leave the state unchanged.
    """

    def step(xc, inp):
        a, w, h, m = inp
        xn = inertial_transition(xc, jnp.concatenate([a, w]), h)
        return jnp.where(m, xn, xc), None

    dt = jnp.asarray(dt, x.dtype)
    out, _ = jax.lax.scan(step, x, (accel.astype(x.dtype), gyro.astype(x.dtype), dt, mask))
    return out


class InertialModel(AbstractMotionModel):
    """IMU-driven strapdown model (19 states), the RT-SLAM ``RobotInertial`` state.

    State: ``[p_body_in_ned(3) m, q_ned_from_body(4), v_ned(3) m/s, accel_bias(3) m/s^2,
    gyro_bias(3) rad/s, gravity_ned(3) m/s^2]`` (``INS_P, INS_Q, INS_V, INS_BA, INS_BG, INS_G``).
    Input u (6): ``[a_m(3), w_m(3)]`` accelerometer specific force (m/s^2, body FRD; about
    ``[0, 0, -9.81]`` at rest, level) and gyroscope (rad/s, body), held over dt:

        dtheta = (w_m - b_g) dt + n_th
        q_mid  = q * exp(dtheta / 2)
        dv     = R(q_mid) ((a_m - b_a) dt - n_v) + g dt
        p' = p + v dt + dv dt / 2      v' = v + dv     q' = q * exp(dtheta)
        b_a' = b_a + n_ba              b_g' = b_g + n_bg     g' = g

    (the mid-interval attitude makes the step second-order accurate for rotating specific force;
    it reduces to ``v += (R (a_m - b_a) + g) dt`` for ``w dt -> 0``).
    Noise n (12) = ``[n_v, n_th, n_ba, n_bg]``, white-noise densities discretised over dt
    (the integrated form has no 1/dt, so dt = 0 is a no-op):
    ``Var(n_v) = sigma_accel^2 dt`` (sigma in m/s^2/sqrt(Hz)), ``Var(n_th) = sigma_gyro^2 dt``
    (rad/s/sqrt(Hz)), ``Var(n_ba) = sigma_accel_bias^2 dt`` (m/s^3/sqrt(Hz)),
    ``Var(n_bg) = sigma_gyro_bias^2 dt`` (rad/s^2/sqrt(Hz)). Gravity is constant.
    """

    log_sigma_accel: Array
    log_sigma_gyro: Array
    log_sigma_accel_bias: Array
    log_sigma_gyro_bias: Array

    state_dim: ClassVar[int] = 19
    input_dim: ClassVar[int] = 6
    noise_dim: ClassVar[int] = 12
    quat_starts: ClassVar[tuple[int, ...]] = (3,)

    def __init__(
        self, sigma_accel=2e-2, sigma_gyro=2e-3, sigma_accel_bias=1e-3, sigma_gyro_bias=1e-5
    ):
        self.log_sigma_accel = _log(sigma_accel)
        self.log_sigma_gyro = _log(sigma_gyro)
        self.log_sigma_accel_bias = _log(sigma_accel_bias)
        self.log_sigma_gyro_bias = _log(sigma_gyro_bias)

    def transition(self, x: Array, u: Array, dt: Array, n: Array) -> Array:
        return inertial_transition(x, u, dt, n)

    def noise_cov(self, dt: Array, dtype=jnp.float32) -> Array:
        dt = jnp.asarray(dt, dtype)
        s = jnp.concatenate(
            [
                _std(self.log_sigma_accel, dtype),
                _std(self.log_sigma_gyro, dtype),
                _std(self.log_sigma_accel_bias, dtype),
                _std(self.log_sigma_gyro_bias, dtype),
            ]
        )
        return jnp.diag(s * s * dt)

    def integrate(
        self, x: Array, accel: Array, gyro: Array, dt: Array, mask: Array
    ) -> tuple[Array, Array, Array]:
        """Integrate a padded IMU block; also the block's transition matrix and noise.

        Returns ``(x_new, Phi, Qd)`` with ``Phi = prod F_k`` (19, 19) and
        ``Qd = sum Phi_k..K G_k Q_n,k G_k^T Phi_k..K^T``, so that the EKF applies
        ``P_xx <- Phi P_xx Phi^T + Qd`` and ``P_xm <- Phi P_xm`` for the map cross terms.
        Masked samples contribute ``F = I, Q = 0``.

        Three passes with the same operations per sample as a one-loop form: the mean sample by
        sample, the per-sample Jacobians ``F_k, G_k`` and noise ``G_k Q_n G_k^T`` for all
        samples at once (vmapped), then ``Phi`` and ``Qd`` sample by sample. The Jacobians
        were ~60 of the ~65 XLA operations of each sample's loop iteration; a step of ~18
        samples now runs ~3x fewer (the SLAM and INS steps are dominated by such small
        operations on the CPU).
        """
        n_state = self.state_dim
        eye = jnp.eye(n_state, dtype=x.dtype)
        u = jnp.concatenate([accel.astype(x.dtype), gyro.astype(x.dtype)], axis=-1)
        dt = jnp.asarray(dt, x.dtype)

        def mean_step(xc, inp):
            uk, h, m = inp
            return jnp.where(m, self.propagate(xc, uk, h), xc), xc

        xn, x_before = jax.lax.scan(mean_step, x, (u, dt, mask))
        F, G = jax.vmap(self.jacobians)(x_before, u, dt)
        Qn = jax.vmap(lambda h: self.noise_cov(h, x.dtype))(dt)
        Qk = G @ Qn @ jnp.swapaxes(G, 1, 2)
        F = jnp.where(mask[:, None, None], F, eye)
        Qk = jnp.where(mask[:, None, None], Qk, 0.0)

        def cov_step(carry, inp):
            Phi, Qd = carry
            Fk, Qkk = inp
            return (Fk @ Phi, symmetrize(Fk @ Qd @ Fk.T + Qkk)), None

        (Phi, Qd), _ = jax.lax.scan(cov_step, (eye, jnp.zeros_like(eye)), (F, Qk))
        return xn, Phi, Qd


# ---------------------------------------------------------------------------------------------
# Error-state (tangent-space) helpers for the quaternion blocks


def quat_tangent_jacobian(q: Array) -> Array:
    """(4, 3) ``d(q * exp(dtheta)) / d dtheta`` at ``dtheta = 0`` (right perturbation)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return 0.5 * jnp.stack(
        [
            jnp.stack([-x, -y, -z]),
            jnp.stack([w, -z, y]),
            jnp.stack([z, w, -x]),
            jnp.stack([-y, x, w]),
        ]
    )


def error_state_jacobian(x: Array, quat_starts: tuple[int, ...]) -> Array:
    """(n, n - len(quat_starts)) J with ``dx_full = J dx_err`` at x (quaternion -> 3 dims)."""
    n = x.shape[0]
    blocks, rows = [], []
    col, i = 0, 0
    starts = sorted(quat_starts)
    m = n - len(starts)
    for s in starts:
        if s > i:
            rows.append((i, s, col))
            col += s - i
        blocks.append((s, col))
        col += 3
        i = s + 4
    if i < n:
        rows.append((i, n, col))
    J = jnp.zeros((n, m), x.dtype)
    for a, b, c in rows:
        J = J.at[a:b, c : c + (b - a)].set(jnp.eye(b - a, dtype=x.dtype))
    for s, c in blocks:
        J = J.at[s : s + 4, c : c + 3].set(quat_tangent_jacobian(x[s : s + 4]))
    return J


def error_state_projection(x: Array, quat_starts: tuple[int, ...]) -> Array:
    """(n - k, n) pseudo-inverse of :func:`error_state_jacobian` (``dtheta = 2 vec(q^-1 dq)``).

    The quaternion columns of J are orthogonal with norm 1/2 for unit q, so J^+ = 4 J^T there.
    """
    J = error_state_jacobian(x, quat_starts)
    scale = jnp.ones((J.shape[1],), x.dtype)
    cols = []
    col, i = 0, 0
    for s in sorted(quat_starts):
        col += s - i
        cols.append(col)
        col += 3
        i = s + 4
    for c in cols:
        scale = scale.at[c : c + 3].set(4.0)
    return scale[:, None] * J.T


def covariance_to_error_state(x: Array, P: Array, quat_starts: tuple[int, ...]) -> Array:
    """Full-state covariance (n, n) -> error-state covariance (n - k, n - k)."""
    Jp = error_state_projection(x, quat_starts)
    return symmetrize(Jp @ P @ Jp.T)


def covariance_from_error_state(x: Array, P_err: Array, quat_starts: tuple[int, ...]) -> Array:
    """Error-state covariance -> full-state covariance (rank-deficient along each q)."""
    J = error_state_jacobian(x, quat_starts)
    return symmetrize(J @ P_err @ J.T)


def state_retract(x: Array, dx_err: Array, quat_starts: tuple[int, ...]) -> Array:
    """x (+) dx: vector blocks add, each quaternion block becomes ``q * exp(dtheta)``."""
    out = []
    i, j = 0, 0
    for s in sorted(quat_starts):
        out.append(x[i:s] + dx_err[j : j + (s - i)])
        j += s - i
        q = x[s : s + 4]
        out.append(quat_renormalize(quat_multiply(q, quat_exp(dx_err[j : j + 3]))))
        j += 3
        i = s + 4
    out.append(x[i:] + dx_err[j:])
    return jnp.concatenate(out)


def state_difference(x1: Array, x0: Array, quat_starts: tuple[int, ...]) -> Array:
    """x1 (-) x0: vector blocks subtract, quaternions give ``log(q0^-1 q1)`` (rad)."""
    out = []
    i = 0
    for s in sorted(quat_starts):
        out.append(x1[i:s] - x0[i:s])
        out.append(quat_log(quat_multiply(quat_conjugate(x0[s : s + 4]), x1[s : s + 4])))
        i = s + 4
    out.append(x1[i:] - x0[i:])
    return jnp.concatenate(out)
