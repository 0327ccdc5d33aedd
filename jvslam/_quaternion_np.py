"""Numpy float64 quaternion helpers (Hamilton, w-first ``[w, x, y, z]``, active rotations).

The one numpy implementation in jvslam, for the imperative edges that must not load JAX (the
simulator's trajectory and sensors, the ROS 2 message conversions and importers of
``jvslam.io``); the jit-compiled models use :mod:`jvslam.models._rotation`, which the tests check
these against (tests/test_rotation.py). Euler angles are [roll, pitch, yaw] (rad) with
``R = Rz(yaw) Ry(pitch) Rx(roll)`` (docs/conventions.md). All functions broadcast over leading
axes.
"""

from __future__ import annotations

import numpy as np


def quat_from_rotmat_np(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) w >= 0, Shepperd's method (numpy float64)."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    k = np.argmax(np.stack([tr, m00, m11, m22], -1), -1)
    q = np.empty(R.shape[:-2] + (4,))
    with np.errstate(invalid="ignore", divide="ignore"):
        s = 2.0 * np.sqrt(np.maximum(1.0 + tr, 1e-300))
        c0 = np.stack(
            [
                0.25 * s,
                (R[..., 2, 1] - R[..., 1, 2]) / s,
                (R[..., 0, 2] - R[..., 2, 0]) / s,
                (R[..., 1, 0] - R[..., 0, 1]) / s,
            ],
            -1,
        )
        s = 2.0 * np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300))
        c1 = np.stack(
            [
                (R[..., 2, 1] - R[..., 1, 2]) / s,
                0.25 * s,
                (R[..., 0, 1] + R[..., 1, 0]) / s,
                (R[..., 0, 2] + R[..., 2, 0]) / s,
            ],
            -1,
        )
        s = 2.0 * np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 1e-300))
        c2 = np.stack(
            [
                (R[..., 0, 2] - R[..., 2, 0]) / s,
                (R[..., 0, 1] + R[..., 1, 0]) / s,
                0.25 * s,
                (R[..., 1, 2] + R[..., 2, 1]) / s,
            ],
            -1,
        )
        s = 2.0 * np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 1e-300))
        c3 = np.stack(
            [
                (R[..., 1, 0] - R[..., 0, 1]) / s,
                (R[..., 0, 2] + R[..., 2, 0]) / s,
                (R[..., 1, 2] + R[..., 2, 1]) / s,
                0.25 * s,
            ],
            -1,
        )
    for i, c in enumerate((c0, c1, c2, c3)):
        q[k == i] = c[k == i]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_rotmat_np(q: np.ndarray) -> np.ndarray:
    """(..., 4) Hamilton [w, x, y, z] -> (..., 3, 3) (numpy)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quat_multiply_np(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product ``q1 * q2`` of (..., 4) w-first quaternions."""
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def quat_exp_np(phi: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) -> unit quaternion (..., 4)."""
    th = np.linalg.norm(phi, axis=-1, keepdims=True)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    k = np.where(small, 0.5 - th**2 / 48.0, np.sin(0.5 * ths) / ths)
    return np.concatenate([np.cos(0.5 * th), k * phi], -1)


def quat_log_np(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (..., 4) -> rotation vector (..., 3), the short way round."""
    q = np.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    small = n < 1e-12
    ns = np.where(small, 1.0, n)
    scale = np.where(small, 2.0 / q[..., :1], 2.0 * np.arctan2(ns, q[..., :1]) / ns)
    return scale * v


def quat_canonical_np(q: np.ndarray) -> np.ndarray:
    """Normalise (..., 4) and pick the sign with w >= 0 (q and -q are the same rotation)."""
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.where(n > 0, n, 1.0)
    return np.where(q[..., :1] < 0, -q, q)


def quat_conjugate_np(q: np.ndarray) -> np.ndarray:
    """[w, -x, -y, -z] (the inverse of a unit quaternion)."""
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def euler_to_rotmat_np(rpy: np.ndarray) -> np.ndarray:
    """[roll, pitch, yaw] (rad) (..., 3) -> Rz(yaw) Ry(pitch) Rx(roll) (..., 3, 3)."""
    e = np.asarray(rpy, np.float64)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            np.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )


def euler_to_quat_np(rpy: np.ndarray) -> np.ndarray:
    """[roll, pitch, yaw] (rad) (..., 3) -> unit q_ned_from_body (..., 4), w >= 0 not enforced
    (``qz(yaw) qy(pitch) qx(roll)``, the same as ``euler_to_rotmat_np``)."""
    e = 0.5 * np.asarray(rpy, np.float64)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        -1,
    )
    return q / np.linalg.norm(q, axis=-1, keepdims=True)
