"""Tests for jvslam.models._rotation against independent constructions and finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jvslam import models as M
from tests.helpers import fd_jacobian
from tests.test_motion import check_jacobian

SETTINGS = settings(max_examples=25, deadline=None)

# jit once per function (eager op-by-op dispatch compiles every primitive separately)
euler_to_quat = jax.jit(M.euler_to_quat)
euler_to_rotmat = jax.jit(M.euler_to_rotmat)
quat_angle_between = jax.jit(M.quat_angle_between)
quat_conjugate = jax.jit(M.quat_conjugate)
quat_exp = jax.jit(M.quat_exp)
quat_inverse = jax.jit(M.quat_inverse)
quat_log = jax.jit(M.quat_log)
quat_multiply = jax.jit(M.quat_multiply)
quat_normalize = jax.jit(M.quat_normalize)
quat_rotate = jax.jit(M.quat_rotate)
quat_slerp = jax.jit(M.quat_slerp)
quat_to_euler = jax.jit(M.quat_to_euler)
quat_to_rotmat = jax.jit(M.quat_to_rotmat)
rotmat_to_euler = jax.jit(M.rotmat_to_euler)
rotmat_to_quat = jax.jit(M.rotmat_to_quat)
so3_exp = jax.jit(M.so3_exp)
so3_left_jacobian = jax.jit(M.so3_left_jacobian)
so3_log = jax.jit(M.so3_log)
so3_right_jacobian = jax.jit(M.so3_right_jacobian)
wrap_angle = jax.jit(M.wrap_angle)
angles = st.floats(-np.pi, np.pi, allow_nan=False)
pitches = st.floats(-np.pi / 2, np.pi / 2, allow_nan=False)
vec3 = st.tuples(*[st.floats(-3.0, 3.0, allow_nan=False)] * 3)


def Rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def rodrigues(phi):
    phi = np.asarray(phi, float)
    t = np.linalg.norm(phi)
    if t < 1e-12:
        return np.eye(3)
    k = phi / t
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def rot_err(R1, R2):
    return np.linalg.norm(np.asarray(R1) - np.asarray(R2))


@SETTINGS
@given(angles, pitches, angles)
def test_euler_to_rotmat_matches_elementary_zyx(r, p, y):
    R = np.asarray(quat_to_rotmat(euler_to_quat(jnp.array([r, p, y]))))
    np.testing.assert_allclose(R, Rz(y) @ Ry(p) @ Rx(r), atol=1e-12)
    np.testing.assert_allclose(np.asarray(euler_to_rotmat(jnp.array([r, p, y]))), R, atol=1e-12)


@SETTINGS
@given(angles, st.floats(-1.5, 1.5), angles)
def test_euler_quat_round_trip(r, p, y):
    rpy = np.array([r, p, y])
    out = np.asarray(quat_to_euler(euler_to_quat(jnp.asarray(rpy))))
    np.testing.assert_allclose(np.asarray(wrap_angle(jnp.asarray(out - rpy))), 0.0, atol=1e-9)
    assert -np.pi < out[0] <= np.pi and -np.pi < out[2] <= np.pi


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-10, -np.pi / 2 + 1e-12])
@pytest.mark.parametrize("roll,yaw", [(0.3, 1.0), (-2.5, 2.9), (0.0, -3.1), (1.2, 0.0)])
def test_euler_gimbal_lock_reproduces_rotation(pitch, roll, yaw):
    q = euler_to_quat(jnp.array([roll, pitch, yaw]))
    rpy = quat_to_euler(q)
    assert np.all(np.isfinite(np.asarray(rpy)))
    assert abs(float(rpy[1]) - pitch) < 1e-6
    # compare rotations, not angles: roll/yaw are not separable at gimbal lock
    R_back = np.asarray(quat_to_rotmat(euler_to_quat(rpy)))
    assert rot_err(R_back, Rz(yaw) @ Ry(pitch) @ Rx(roll)) < 1e-7
    J = np.asarray(jax.jacrev(quat_to_euler)(q))
    assert np.all(np.isfinite(J))


@SETTINGS
@given(vec3)
def test_quat_to_rotmat_matches_rodrigues(phi):
    q = quat_exp(jnp.array(phi))
    np.testing.assert_allclose(np.asarray(quat_to_rotmat(q)), rodrigues(phi), atol=1e-12)
    np.testing.assert_allclose(np.asarray(so3_exp(jnp.array(phi))), rodrigues(phi), atol=1e-12)


@SETTINGS
@given(vec3, vec3, vec3)
def test_multiply_composes_like_matrices_and_rotate(a, b, v):
    qa, qb = quat_exp(jnp.array(a)), quat_exp(jnp.array(b))
    Ra, Rb = rodrigues(a), rodrigues(b)
    np.testing.assert_allclose(
        np.asarray(quat_to_rotmat(quat_multiply(qa, qb))), Ra @ Rb, atol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(quat_rotate(qa, jnp.array(v))), Ra @ np.array(v), atol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(quat_multiply(qa, quat_inverse(qa))), [1, 0, 0, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(quat_inverse(2.0 * qa)), np.asarray(quat_conjugate(qa)) / 2.0, atol=1e-12
    )


@SETTINGS
@given(vec3)
def test_rotmat_quat_round_trip(phi):
    R = rodrigues(phi)
    q = rotmat_to_quat(jnp.asarray(R))
    assert float(q[0]) >= 0.0
    np.testing.assert_allclose(np.asarray(quat_to_rotmat(q)), R, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(rotmat_to_euler(jnp.asarray(R))), np.asarray(quat_to_euler(q)), atol=1e-9
    )


@pytest.mark.parametrize(
    "phi",
    [
        [0.0, 0.0, 0.0],
        [1e-9, -2e-9, 0.0],
        [1e-4, 2e-4, -3e-4],
        [0.3, -0.2, 0.9],
        [np.pi - 1e-6, 0.0, 0.0],
        [0.0, (np.pi - 1e-9) / np.sqrt(2), (np.pi - 1e-9) / np.sqrt(2)],
    ],
)
def test_exp_log_round_trip(phi):
    phi = jnp.array(phi)
    np.testing.assert_allclose(np.asarray(quat_log(quat_exp(phi))), np.asarray(phi), atol=1e-9)
    np.testing.assert_allclose(np.asarray(so3_log(so3_exp(phi))), np.asarray(phi), atol=1e-6)
    np.testing.assert_allclose(float(jnp.linalg.norm(quat_exp(phi))), 1.0, atol=1e-14)


def test_log_at_pi_returns_angle_pi():
    q = quat_exp(jnp.array([0.0, 0.0, np.pi]))
    assert abs(float(jnp.linalg.norm(quat_log(q))) - np.pi) < 1e-9
    assert abs(float(jnp.linalg.norm(quat_log(-q))) - np.pi) < 1e-9


def test_quat_log_grad_at_identity_is_finite():
    @jax.jit
    def run(q, z):
        out = [
            jax.grad(lambda q: jnp.sum(M.quat_log(q)))(q),
            jax.grad(lambda q: jnp.sum(M.quat_log(q) ** 2))(q),
            jax.jacrev(M.quat_log)(q),
        ]
        for f in (M.quat_exp, M.so3_exp, M.so3_right_jacobian):
            out += [jax.jacfwd(f)(z), jax.jacrev(f)(z)]
        return out

    out = [np.asarray(a) for a in run(jnp.array([1.0, 0.0, 0.0, 0.0]), jnp.zeros(3))]
    for a in out:
        assert np.all(np.isfinite(a))
    np.testing.assert_allclose(out[2][:, 1:], 2.0 * np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    "phi", [[0.3, -0.2, 0.9], [1e-4, 0.0, 2e-4], [1.0, 2.0, -0.5], [0.0, 0.0, 0.0]]
)
def test_exp_log_jacobians_match_fd(phi):
    phi = np.array(phi)
    q = np.asarray(quat_exp(jnp.asarray(phi)))
    # forward mode vs FD here; reverse mode at the singular points in the test above
    check_jacobian(_rotation_maps, np.concatenate([phi, q]), rtol=1e-5, atol=1e-7, rev=False)


def _rotation_maps(z):
    phi, q = z[:3], z[3:]
    return jnp.concatenate(
        [
            M.quat_exp(phi),
            M.quat_log(q),
            M.quat_to_euler(q),
            M.quat_to_rotmat(M.euler_to_quat(phi)).ravel(),
            M.rotmat_to_quat(M.quat_to_rotmat(q)),
        ]
    )


@pytest.mark.parametrize(
    "phi", [[0.3, -0.2, 0.9], [1e-5, 2e-5, 0.0], [0.0, 0.0, 0.0], [2.0, -1.0, 1.5]]
)
def test_right_jacobian_matches_fd_of_exp(phi):
    phi = jnp.array(phi)

    def local(d):
        return quat_log(quat_multiply(quat_conjugate(quat_exp(phi)), quat_exp(phi + d)))

    J_fd = fd_jacobian(local, np.zeros(3), eps=1e-6)
    np.testing.assert_allclose(np.asarray(so3_right_jacobian(phi)), J_fd, atol=1e-7)

    def local_left(d):
        return quat_log(quat_multiply(quat_exp(phi + d), quat_conjugate(quat_exp(phi))))

    J_fd_l = fd_jacobian(local_left, np.zeros(3), eps=1e-6)
    np.testing.assert_allclose(np.asarray(so3_left_jacobian(phi)), J_fd_l, atol=1e-7)


def test_yaw_wraps_at_180():
    a = jnp.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, 0.0, 1.0, -1.0, 7.0, -7.0])
    w = np.asarray(wrap_angle(a))
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(w[:4], np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(np.asarray(a)), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(np.asarray(a)), atol=1e-12)
    # yaw of +179 deg minus yaw of -179 deg is -2 deg, not 358 deg
    d = wrap_angle(jnp.asarray(np.deg2rad(-179.0) - np.deg2rad(179.0), dtype=jnp.float64))
    np.testing.assert_allclose(float(d), np.deg2rad(2.0), atol=1e-12)
    # yaw returned by quat_to_euler for a 180 deg heading is +pi, never -pi
    q = euler_to_quat(jnp.array([0.0, 0.0, np.pi]))
    assert float(quat_to_euler(q)[2]) > 0.0
    assert float(quat_to_euler(quat_normalize(-q))[2]) > 0.0


def test_slerp_and_angle_between():
    q0 = quat_exp(jnp.array([0.1, 0.2, -0.3]))
    q1 = quat_exp(jnp.array([-0.5, 0.4, 1.0]))
    np.testing.assert_allclose(np.asarray(quat_slerp(q0, q1, 0.0)), np.asarray(q0), atol=1e-12)
    end = quat_slerp(q0, q1, 1.0)
    assert float(quat_angle_between(end, q1)) < 1e-9
    mid = quat_slerp(q0, q1, 0.5)
    total = float(quat_angle_between(q0, q1))
    np.testing.assert_allclose(float(quat_angle_between(q0, mid)), total / 2, atol=1e-9)
    np.testing.assert_allclose(float(quat_angle_between(mid, q1)), total / 2, atol=1e-9)
    # q and -q are the same rotation
    assert float(quat_angle_between(q1, -q1)) < 1e-7
    R0, R1 = rodrigues([0.1, 0.2, -0.3]), rodrigues([-0.5, 0.4, 1.0])
    ang = np.arccos(np.clip((np.trace(R0.T @ R1) - 1) / 2, -1, 1))
    np.testing.assert_allclose(total, ang, atol=1e-9)


def test_normalize_zero_and_sign():
    np.testing.assert_allclose(np.asarray(quat_normalize(jnp.zeros(4))), [1, 0, 0, 0])
    q = quat_normalize(jnp.array([-2.0, 0.0, 0.0, 2.0]))
    np.testing.assert_allclose(np.asarray(q), [np.sqrt(0.5), 0, 0, -np.sqrt(0.5)], atol=1e-12)
    g = jax.grad(lambda q: jnp.sum(quat_normalize(q)))(jnp.zeros(4))
    assert np.all(np.isfinite(np.asarray(g)))


def test_float32_follows_dtype_and_vmap_jit():
    rng = np.random.default_rng(0)
    phis = jnp.asarray(rng.normal(size=(16, 3)), dtype=jnp.float32)
    qs = jax.jit(jax.vmap(quat_exp))(phis)
    assert qs.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(qs), np.asarray(quat_exp(phis)), atol=1e-6)
    e = jax.vmap(quat_to_euler)(qs)
    assert e.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(e), np.asarray(quat_to_euler(qs)), atol=1e-6)


def test_numpy_quaternion_helpers_match_the_models():
    """The numpy helpers of the imperative edges (simulator, ROS 2 conversions) agree with the
    jit-compiled models (float64, conftest), including rotations near 180 deg and ~0."""
    from jvslam import _quaternion_np as Q

    rng = np.random.default_rng(3)
    q1 = rng.normal(size=(200, 4))
    q1 /= np.linalg.norm(q1, axis=1, keepdims=True)
    q2 = Q.quat_canonical_np(rng.normal(size=(200, 4)))
    axis = rng.normal(size=(200, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.concatenate([rng.uniform(0, 3.1, 150), np.full(25, 3.14159), np.full(25, 1e-9)])
    phi = axis * angle[:, None]
    np.testing.assert_allclose(Q.quat_multiply_np(q1, q2), M.quat_multiply(q1, q2), atol=1e-12)
    np.testing.assert_allclose(Q.quat_to_rotmat_np(q1), M.quat_to_rotmat(q1), atol=1e-12)
    r = Q.quat_to_rotmat_np(q1)
    back = Q.quat_from_rotmat_np(r)
    np.testing.assert_allclose(Q.quat_to_rotmat_np(back), r, atol=1e-12)
    assert np.all(back[:, 0] >= 0) and np.allclose(np.linalg.norm(back, axis=1), 1.0)
    np.testing.assert_allclose(Q.quat_exp_np(phi), M.quat_exp(jnp.asarray(phi)), atol=1e-12)
    np.testing.assert_allclose(Q.quat_log_np(Q.quat_exp_np(phi)), phi, atol=1e-9)
    assert np.all(Q.quat_canonical_np(-q1)[:, 0] >= 0)


def _jr_reference(phi: np.ndarray) -> np.ndarray:
    """Jr in float64: 20-term Taylor series of a, b below t = 0.5, closed form above."""
    import math

    p = np.asarray(phi, np.float64)
    t = np.linalg.norm(p, axis=-1)
    ts = np.where(t < 0.5, 1.0, t)
    a_ser = sum((-1) ** k * t ** (2 * k) / math.factorial(2 * k + 2) for k in range(20))
    b_ser = sum((-1) ** k * t ** (2 * k) / math.factorial(2 * k + 3) for k in range(20))
    a = np.where(t < 0.5, a_ser, (1 - np.cos(ts)) / ts**2)[:, None, None]
    b = np.where(t < 0.5, b_ser, (ts - np.sin(ts)) / ts**3)[:, None, None]
    z = np.zeros_like(t)
    S = np.stack(
        [
            np.stack([z, -p[:, 2], p[:, 1]], -1),
            np.stack([p[:, 2], z, -p[:, 0]], -1),
            np.stack([-p[:, 1], p[:, 0], z], -1),
        ],
        -2,
    )
    return np.eye(3) - a * S + b * S @ S


def test_so3_right_jacobian_float32_accuracy_above_taylor_switch():
    # Regression: in float32, (1 - cos t) / t^2 just above the old Taylor switch (t = 1e-3) had
    # ~4 % relative error in J - I. Measured bound (elementwise, beyond 2 float32 ulps of J):
    # was 3.6e-2 at t = 1.0e-3, now 6.6e-8.
    rng = np.random.default_rng(4)
    ang = np.concatenate([np.geomspace(1e-8, np.pi, 1500), np.linspace(5e-4, 3e-3, 300)])
    ax = rng.normal(size=(ang.size, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    phi32 = jnp.asarray(ax * ang[:, None], jnp.float32)
    J = np.asarray(jax.jit(jax.vmap(M.so3_right_jacobian))(phi32), np.float64)
    assert J.dtype == np.float64 and np.asarray(M.so3_right_jacobian(phi32[0])).dtype == np.float32
    R = _jr_reference(np.asarray(phi32, np.float64))  # reference at the float32 input itself
    ulp = np.spacing(np.abs(R).astype(np.float32)).astype(np.float64)
    scale = np.linalg.norm(R - np.eye(3), axis=(1, 2))[:, None, None]
    excess = np.maximum(np.abs(J - R) - 2 * ulp, 0.0) / scale
    assert excess.max() < 1e-6, (excess.max(), ang[np.argmax(excess.max(axis=(1, 2)))])
    # float64 stays at rounding level
    J64 = np.asarray(jax.jit(jax.vmap(M.so3_right_jacobian))(jnp.asarray(ax * ang[:, None])))
    R64 = _jr_reference(ax * ang[:, None])
    rel64 = np.linalg.norm(J64 - R64, axis=(1, 2)) / np.linalg.norm(R64 - np.eye(3), axis=(1, 2))
    assert rel64.max() < 1e-13
    # finite gradients through the series at and near 0, in both dtypes
    x = np.array([0.0, 1e-4, 0.29, 0.31, 1.4, 1.6])[:, None] * np.array([1.0, 0.3, -0.2])
    for dt in (jnp.float32, jnp.float64):
        g = jax.jit(jax.vmap(jax.jacfwd(M.so3_right_jacobian)))(jnp.asarray(x, dt))
        assert np.all(np.isfinite(np.asarray(g)))


def test_numpy_euler_and_conjugate_helpers_match_the_models():
    # One numpy quaternion module (jvslam._quaternion_np): the Euler and conjugate helpers the
    # simulator and the importers use agree with the jit-compiled models.
    from jvslam import _quaternion_np as Q
    from jvslam.sim._trajectory import euler_zyx_to_rotmat_np

    rng = np.random.default_rng(5)
    rpy = rng.uniform([-3.1, -1.5, -3.1], [3.1, 1.5, 3.1], (300, 3))
    R = Q.euler_to_rotmat_np(rpy)
    np.testing.assert_allclose(R, M.euler_to_rotmat(jnp.asarray(rpy)), atol=1e-12)
    np.testing.assert_allclose(euler_zyx_to_rotmat_np(rpy[7]), R[7], atol=0)
    q = Q.euler_to_quat_np(rpy)
    np.testing.assert_allclose(q, M.euler_to_quat(jnp.asarray(rpy)), atol=1e-12)
    np.testing.assert_allclose(Q.quat_to_rotmat_np(q), R, atol=1e-12)
    np.testing.assert_allclose(Q.quat_conjugate_np(q), M.quat_conjugate(jnp.asarray(q)), atol=0)


def test_rotmat_to_quat_gradients_finite_on_every_branch():
    # rotmat_to_quat uses the shared safe_sqrt / safe_div (no private clamp): the unused
    # Shepperd branches stay finite in value and gradient, at 0, 90 and 180 deg about each axis.
    phi = np.concatenate([ax * ang for ax in np.eye(3) for ang in (0.0, np.pi / 2, np.pi)])
    phi = np.concatenate([phi.reshape(-1, 3), [[0.0, 0.0, np.pi - 1e-9]]])
    R = jax.vmap(M.so3_exp)(jnp.asarray(phi))
    q = jax.jit(jax.vmap(M.rotmat_to_quat))(R)
    np.testing.assert_allclose(np.asarray(jax.vmap(M.quat_to_rotmat)(q)), np.asarray(R), atol=1e-12)
    J = jax.jit(jax.vmap(jax.jacrev(M.rotmat_to_quat)))(R)
    assert J.shape == (phi.shape[0], 4, 3, 3) and np.all(np.isfinite(np.asarray(J)))
