"""Rotations: Hamilton unit quaternions [w, x, y, z], rotation matrices, SO(3) exp/log, ZYX Euler.

Conventions (docs/conventions.md): ``q_a_from_b`` rotates b-frame vectors into frame a,
``quat_multiply(q_ab, q_bc) = q_ac``; Euler angles are roll, pitch, yaw with
``R = Rz(yaw) Ry(pitch) Rx(roll)``. All functions broadcast over leading axes, are pure, and
have finite values and gradients at the identity (Taylor branches guarded with double ``where``,
as in jaxlie's SO3 exp/log).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jvslam._numerics import safe_div, safe_norm, safe_sqrt, skew, wrap_angle

Array = jax.Array

__all__ = [
    "quat_identity",
    "quat_multiply",
    "quat_conjugate",
    "quat_inverse",
    "quat_normalize",
    "quat_rotate",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "quat_exp",
    "quat_log",
    "so3_exp",
    "so3_log",
    "so3_right_jacobian",
    "so3_left_jacobian",
    "euler_to_quat",
    "quat_to_euler",
    "euler_to_rotmat",
    "rotmat_to_euler",
    "quat_slerp",
    "quat_angle_between",
    "skew",
    "wrap_angle",
]


def quat_identity(dtype=jnp.float32) -> Array:
    """The identity rotation [1, 0, 0, 0]."""
    return jnp.array([1.0, 0.0, 0.0, 0.0], dtype=dtype)


def quat_multiply(q1: Array, q2: Array) -> Array:
    """Hamilton product q1 * q2 (apply q2 first, then q1). Shapes (..., 4)."""
    w1, x1, y1, z1 = jnp.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(q2, -1, 0)
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conjugate(q: Array) -> Array:
    """[w, -x, -y, -z]."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalize(q: Array) -> Array:
    """Unit quaternion with w >= 0; a zero quaternion becomes the identity (never NaN)."""
    n = safe_norm(q, keepdims=True)
    ok = n > 0.0
    qn = q / jnp.where(ok, n, 1.0)
    qn = jnp.where(ok, qn, jnp.array([1.0, 0.0, 0.0, 0.0], dtype=q.dtype))
    return jnp.where(qn[..., :1] < 0.0, -qn, qn)


def quat_inverse(q: Array) -> Array:
    """Inverse of a (not necessarily unit) quaternion: conj(q) / |q|^2."""
    n2 = jnp.sum(q * q, axis=-1, keepdims=True)
    return quat_conjugate(q) / jnp.where(n2 > 0.0, n2, 1.0)


def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate vectors v (..., 3) by unit quaternion q (..., 4): q * [0, v] * q^-1."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_to_rotmat(q: Array) -> Array:
    """3x3 rotation matrix of a unit quaternion (..., 4) -> (..., 3, 3)."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def rotmat_to_quat(R: Array) -> Array:
    """Unit quaternion (w >= 0) of a rotation matrix (..., 3, 3).

    Shepperd's method: of the four candidate formulas, use the one with the largest
    denominator, so the result is accurate and finite for every rotation.
    """
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack([tr, m00, m11, m22], axis=-1)
    k = jnp.argmax(cands, axis=-1)

    # Only the branch with the largest denominator is used (there 4 q_i^2 >= 1, so s >= 1);
    # safe_sqrt / safe_div keep the unused branches' values and gradients finite.
    s0 = 2.0 * safe_sqrt(1.0 + tr)
    q0 = jnp.stack(
        [
            0.25 * s0,
            safe_div(R[..., 2, 1] - R[..., 1, 2], s0),
            safe_div(R[..., 0, 2] - R[..., 2, 0], s0),
            safe_div(R[..., 1, 0] - R[..., 0, 1], s0),
        ],
        -1,
    )
    s1 = 2.0 * safe_sqrt(1.0 + m00 - m11 - m22)
    q1 = jnp.stack(
        [
            safe_div(R[..., 2, 1] - R[..., 1, 2], s1),
            0.25 * s1,
            safe_div(R[..., 0, 1] + R[..., 1, 0], s1),
            safe_div(R[..., 0, 2] + R[..., 2, 0], s1),
        ],
        -1,
    )
    s2 = 2.0 * safe_sqrt(1.0 - m00 + m11 - m22)
    q2 = jnp.stack(
        [
            safe_div(R[..., 0, 2] - R[..., 2, 0], s2),
            safe_div(R[..., 0, 1] + R[..., 1, 0], s2),
            0.25 * s2,
            safe_div(R[..., 1, 2] + R[..., 2, 1], s2),
        ],
        -1,
    )
    s3 = 2.0 * safe_sqrt(1.0 - m00 - m11 + m22)
    q3 = jnp.stack(
        [
            safe_div(R[..., 1, 0] - R[..., 0, 1], s3),
            safe_div(R[..., 0, 2] + R[..., 2, 0], s3),
            safe_div(R[..., 1, 2] + R[..., 2, 1], s3),
            0.25 * s3,
        ],
        -1,
    )
    q = jnp.where(
        (k == 0)[..., None],
        q0,
        jnp.where((k == 1)[..., None], q1, jnp.where((k == 2)[..., None], q2, q3)),
    )
    return quat_normalize(q)


def quat_exp(phi: Array) -> Array:
    """Unit quaternion of a rotation vector phi (..., 3) (axis * angle, rad).

    Taylor branch below |phi| = 1e-3 (error < 1e-13): q = [1 - t^2/8, phi (1/2 - t^2/48)].
    """
    theta = safe_norm(phi, keepdims=True)
    small = theta < 1e-3
    t_safe = jnp.where(small, jnp.ones_like(theta), theta)
    half = 0.5 * t_safe
    w = jnp.where(small, 1.0 - theta**2 / 8.0 + theta**4 / 384.0, jnp.cos(half))
    k = jnp.where(small, 0.5 - theta**2 / 48.0 + theta**4 / 3840.0, jnp.sin(half) / t_safe)
    return jnp.concatenate([w, k * phi], axis=-1)


def quat_log(q: Array) -> Array:
    """Rotation vector (..., 3) of a unit quaternion; |result| <= pi (q and -q give the same).

    Uses atan2 on (|v|, w), so it is accurate near the identity and near pi; the Taylor branch
    near |v| = 0 keeps value and gradient finite.
    """
    q = jnp.where(q[..., :1] < 0.0, -q, q)
    w = q[..., :1]
    v = q[..., 1:]
    n = safe_norm(v, keepdims=True)
    small = n < 1e-6
    n_safe = jnp.where(small, jnp.ones_like(n), n)
    w_safe = jnp.where(small, jnp.ones_like(w), w)
    # 2 atan2(n, w) / n, and its Taylor series 2/w (1 - n^2 / (3 w^2)) near n = 0
    scale = jnp.where(
        small,
        2.0 / w_safe * (1.0 - n**2 / (3.0 * w_safe**2)),
        2.0 * jnp.arctan2(n_safe, w) / n_safe,
    )
    return scale * v


def so3_exp(phi: Array) -> Array:
    """Rotation matrix exp(skew(phi)) (Rodrigues), (..., 3) -> (..., 3, 3)."""
    return quat_to_rotmat(quat_exp(phi))


def so3_log(R: Array) -> Array:
    """Rotation vector of a rotation matrix (via the quaternion, robust near 0 and pi)."""
    return quat_log(rotmat_to_quat(R))


def _series(t2: Array, coeffs: tuple[float, ...]) -> Array:
    """sum_k coeffs[k] t2^k by Horner's rule."""
    acc = jnp.full_like(t2, coeffs[-1])
    for c in coeffs[-2::-1]:
        acc = acc * t2 + c
    return acc


# Taylor coefficients (in t^2) of a(t) = (1 - cos t) / t^2 and b(t) = (t - sin t) / t^3
_JR_A = tuple((-1.0) ** k / math.factorial(2 * k + 2) for k in range(6))
_JR_B = tuple((-1.0) ** k / math.factorial(2 * k + 3) for k in range(6))


def so3_right_jacobian(phi: Array) -> Array:
    """Right Jacobian Jr(phi) of SO(3): exp(phi + d) ~= exp(phi) exp(Jr(phi) d).

    Jr = I - a(t) [phi]x + b(t) [phi]x^2 with a = (1 - cos t)/t^2, b = (t - sin t)/t^3
    (Forster et al., "On-Manifold Preintegration", eq. 8). ``a`` is evaluated as
    ``(sin(t/2) / (t/2))^2 / 2``, free of the cancellation in ``1 - cos t``; below a per-dtype
    switch (t < 1.5 in float32, t < 0.3 in float64) both come from their 6-term Taylor series
    (truncation below the dtype's rounding there), above it ``b`` loses at most ~6 eps / t^2
    relative to cancellation. Relative error of ``J - I`` against a float64 reference over
    angles 1e-8..pi: < 1e-6 in float32 (was 5.8e-2 just above the old switch at t = 1e-3).
    Finite values and gradients at phi = 0.
    """
    t2 = jnp.sum(phi * phi, axis=-1)[..., None, None]
    tau = 1.5 if jnp.finfo(phi.dtype).eps > 1e-10 else 0.3
    small = t2 < tau * tau
    t2s = jnp.where(small, jnp.ones_like(t2), t2)
    ts = jnp.sqrt(t2s)
    sinc_half = jnp.sin(0.5 * ts) / (0.5 * ts)
    a = jnp.where(small, _series(t2, _JR_A), 0.5 * sinc_half * sinc_half)
    b = jnp.where(small, _series(t2, _JR_B), (ts - jnp.sin(ts)) / (t2s * ts))
    S = skew(phi)
    eye = jnp.eye(3, dtype=phi.dtype)
    return eye - a.astype(phi.dtype) * S + b.astype(phi.dtype) * (S @ S)


def so3_left_jacobian(phi: Array) -> Array:
    """Left Jacobian Jl(phi) = Jr(-phi)."""
    return so3_right_jacobian(-phi)


def euler_to_quat(rpy: Array) -> Array:
    """q_ned_from_body from [roll, pitch, yaw] (rad), ZYX: q = qz(yaw) qy(pitch) qx(roll)."""
    r, p, y = rpy[..., 0] * 0.5, rpy[..., 1] * 0.5, rpy[..., 2] * 0.5
    cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def quat_to_euler(q: Array) -> Array:
    """[roll, pitch, yaw] (rad) of q_ned_from_body; roll, yaw in (-pi, pi], pitch in [-pi/2, pi/2].

    At gimbal lock (|pitch| = pi/2, detected as cos(pitch) < sqrt(eps)) roll and yaw are not
    separable: roll is set to 0 and yaw = atan2(-R01, R11) absorbs the rotation, so
    ``euler_to_quat(quat_to_euler(q))`` reproduces q there too. Pitch uses atan2(-R20,
    sqrt(R00^2 + R10^2)) (well conditioned near the poles, unlike asin). Values and gradients are
    finite everywhere (double-where guards on the atan2/sqrt singular points).
    """
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    sinp = jnp.clip(2.0 * (w * y - z * x), -1.0, 1.0)
    r00 = w * w + x * x - y * y - z * z
    r10 = 2.0 * (x * y + w * z)
    c2 = r00**2 + r10**2
    pos = c2 > 0.0
    cosp = jnp.where(pos, jnp.sqrt(jnp.where(pos, c2, 1.0)), 0.0)
    pitch = jnp.arctan2(sinp, cosp)
    tol = jnp.sqrt(jnp.finfo(q.dtype if jnp.issubdtype(q.dtype, jnp.floating) else jnp.float32).eps)
    lock = cosp < tol
    r21 = 2.0 * (w * x + y * z)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    roll = jnp.arctan2(jnp.where(lock, 0.0, r21), jnp.where(lock, 1.0, r22))
    yaw_reg = jnp.arctan2(jnp.where(lock, 0.0, r10), jnp.where(lock, 1.0, r00))
    r01 = 2.0 * (x * y - w * z)
    r11 = 1.0 - 2.0 * (x * x + z * z)
    # at sin(pitch) = +-1: R01 = -sin(yaw -+ roll), R11 = cos(yaw -+ roll); with roll = 0 -> yaw
    yaw_lock = jnp.arctan2(jnp.where(lock, -r01, 0.0), jnp.where(lock, r11, 1.0))
    yaw = jnp.where(lock, yaw_lock, yaw_reg)
    return jnp.stack([wrap_angle(roll), pitch, wrap_angle(yaw)], axis=-1)


def euler_to_rotmat(rpy: Array) -> Array:
    """R_ned_from_body = Rz(yaw) Ry(pitch) Rx(roll)."""
    return quat_to_rotmat(euler_to_quat(rpy))


def rotmat_to_euler(R: Array) -> Array:
    """[roll, pitch, yaw] of R_ned_from_body."""
    return quat_to_euler(rotmat_to_quat(R))


def quat_slerp(q0: Array, q1: Array, s: Array) -> Array:
    """Spherical interpolation from q0 (s=0) to q1 (s=1) along the shorter arc."""
    q1 = jnp.where(jnp.sum(q0 * q1, axis=-1, keepdims=True) < 0.0, -q1, q1)
    d = quat_log(quat_multiply(quat_conjugate(q0), q1))
    return quat_multiply(q0, quat_exp(jnp.asarray(s)[..., None] * d))


def quat_angle_between(q0: Array, q1: Array) -> Array:
    """Rotation angle (rad, in [0, pi]) of q0^-1 q1."""
    return safe_norm(quat_log(quat_multiply(quat_conjugate(q0), q1)))
