"""EKF algebra against the exact Kalman filter on linear-Gaussian models (numpy reference)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam._status import Status, describe
from jvslam.filters import Gaussian, chi2_threshold, ekf_predict, ekf_update


def _kalman_reference(x, P, F, Q, H, R, z):
    """Textbook Kalman filter in numpy (explicit inverse, standard covariance form)."""
    x = F @ x
    P = F @ P @ F.T + Q
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x = x + K @ (z - H @ x)
    P = (np.eye(len(x)) - K @ H) @ P
    return x, P


def _random_spd(rng, n, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


@pytest.mark.parametrize("n,m", [(4, 2), (13, 3), (19, 6)])
def test_linear_filter_equals_exact_kalman(n, m):
    rng = np.random.default_rng(n * 10 + m)
    x = rng.normal(size=n)
    P = _random_spd(rng, n, 0.1)
    F = np.eye(n) + 0.05 * rng.normal(size=(n, n))
    Q = _random_spd(rng, n, 0.01)
    xs, Ps = x.copy(), P.copy()
    belief = Gaussian(jnp.asarray(x), jnp.asarray(P))
    step = jax.jit(
        lambda b, H, R, z: ekf_update(ekf_predict(b, F, Q, F @ b.mean), H, z - H @ (F @ b.mean), R)
    )
    for _ in range(20):
        H = rng.normal(size=(m, n))
        R = _random_spd(rng, m, 0.05)
        z = rng.normal(size=m)
        xs, Ps = _kalman_reference(xs, Ps, F, Q, H, R, z)
        belief, info = step(belief, jnp.asarray(H), jnp.asarray(R), jnp.asarray(z))
        assert int(info.status) == 0
    np.testing.assert_allclose(np.asarray(belief.mean), xs, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.asarray(belief.cov), Ps, rtol=1e-7, atol=1e-10)
    cov = np.asarray(belief.cov)
    np.testing.assert_array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0


def test_gate_rejects_outlier_and_keeps_prior():
    b = Gaussian(jnp.zeros(2), jnp.eye(2))
    H = jnp.eye(2)
    R = 0.01 * jnp.eye(2)
    post, info = ekf_update(b, H, jnp.array([100.0, 0.0]), R, gate=chi2_threshold(2))
    assert Status(int(info.status)) & Status.GATED
    np.testing.assert_array_equal(np.asarray(post.mean), 0.0)
    np.testing.assert_array_equal(np.asarray(post.cov), np.eye(2))
    assert float(info.mahalanobis) == pytest.approx(100.0**2 / 1.01, rel=1e-9)


def test_nan_measurement_never_enters_state():
    b = Gaussian(jnp.zeros(3), jnp.eye(3))
    post, info = jax.jit(ekf_update)(b, jnp.eye(3), jnp.array([1.0, jnp.nan, 0.0]), jnp.eye(3))
    assert Status(int(info.status)) & Status.NONFINITE_INPUT
    assert "nonfinite_input" in describe(int(info.status))
    assert np.all(np.isfinite(np.asarray(post.mean))) and np.all(np.isfinite(np.asarray(post.cov)))
    np.testing.assert_array_equal(np.asarray(post.mean), 0.0)


def test_not_positive_definite_innovation_is_flagged():
    b = Gaussian(jnp.zeros(2), jnp.zeros((2, 2)))
    post, info = ekf_update(b, jnp.eye(2), jnp.ones(2), -jnp.eye(2))
    assert Status(int(info.status)) & Status.NOT_POSITIVE_DEFINITE
    assert np.all(np.isfinite(np.asarray(post.cov)))


def test_masked_rows_equal_smaller_update():
    rng = np.random.default_rng(3)
    n = 6
    P = _random_spd(rng, n, 0.2)
    b = Gaussian(jnp.asarray(rng.normal(size=n)), jnp.asarray(P))
    H = rng.normal(size=(4, n))
    R = np.diag([0.1, 0.2, 0.3, 0.4])
    r = rng.normal(size=4)
    keep = np.array([True, False, True, False])
    full, _ = ekf_update(b, jnp.asarray(H), jnp.asarray(r), jnp.asarray(R), mask=jnp.asarray(keep))
    small, _ = ekf_update(
        b, jnp.asarray(H[keep]), jnp.asarray(r[keep]), jnp.asarray(R[keep][:, keep])
    )
    np.testing.assert_allclose(np.asarray(full.mean), np.asarray(small.mean), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.asarray(full.cov), np.asarray(small.cov), rtol=1e-6, atol=1e-9)


def test_update_is_differentiable_in_noise():
    """Gradients of the log-likelihood w.r.t. the noise level are finite and match FD."""

    def nll(log_sigma):
        b = Gaussian(jnp.zeros(2), jnp.eye(2))
        _, info = ekf_update(
            b, jnp.eye(2), jnp.array([0.5, -0.3]), jnp.exp(2 * log_sigma) * jnp.eye(2)
        )
        return -info.log_likelihood

    g = jax.grad(nll)(0.1)
    eps = 1e-6
    fd = (nll(0.1 + eps) - nll(0.1 - eps)) / (2 * eps)
    assert np.isfinite(float(g))
    assert float(g) == pytest.approx(float(fd), rel=1e-6)


def _masked_problem(seed=3, n=6):
    rng = np.random.default_rng(seed)
    P = _random_spd(rng, n, 0.2)
    b = Gaussian(jnp.asarray(rng.normal(size=n)), jnp.asarray(P))
    H = rng.normal(size=(4, n))
    A = rng.normal(size=(4, 4))
    R = 0.05 * (A @ A.T) + np.diag([0.1, 0.2, 0.3, 0.4])
    r = rng.normal(size=4)
    return b, H, R, r


def test_partial_mask_loglik_equals_smaller_update():
    """Regression: masked rows entered log det S (as log 1e12) but not the 2 pi count."""
    b, H, R, r = _masked_problem()
    keep = np.array([True, False, True, False])
    full, info_f = ekf_update(
        b, jnp.asarray(H), jnp.asarray(r), jnp.asarray(R), mask=jnp.asarray(keep)
    )
    small, info_s = ekf_update(
        b, jnp.asarray(H[keep]), jnp.asarray(r[keep]), jnp.asarray(R[keep][:, keep])
    )
    np.testing.assert_allclose(np.asarray(full.mean), np.asarray(small.mean), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(full.cov), np.asarray(small.cov), rtol=1e-11, atol=1e-14)
    assert float(info_f.log_likelihood) == pytest.approx(float(info_s.log_likelihood), rel=1e-12)
    assert float(info_f.mahalanobis) == pytest.approx(float(info_s.mahalanobis), rel=1e-12)
    # and the small update's log-likelihood is the Gaussian density of r under S
    S = H[keep] @ np.asarray(b.cov) @ H[keep].T + R[keep][:, keep]
    ref = -0.5 * (r[keep] @ np.linalg.solve(S, r[keep]) + np.linalg.slogdet(S)[1])
    ref -= np.log(2 * np.pi)
    assert float(info_s.log_likelihood) == pytest.approx(ref, rel=1e-12)


def test_nan_in_masked_out_row_is_ignored():
    """Regression: a NaN in a masked-out row marked the whole update nonfinite and skipped it."""
    b, H, R, r = _masked_problem(seed=5)
    keep = np.array([True, True, False, True])
    Hn, Rn, rn = H.copy(), R.copy(), r.copy()
    Hn[2, 1] = np.nan
    Rn[2, 2] = np.inf
    Rn[0, 2] = Rn[2, 0] = np.nan
    rn[2] = np.nan
    bad, info_b = jax.jit(ekf_update)(
        b, jnp.asarray(Hn), jnp.asarray(rn), jnp.asarray(Rn), None, jnp.asarray(keep)
    )
    ok, info_o = ekf_update(b, jnp.asarray(H), jnp.asarray(r), jnp.asarray(R), mask=keep)
    assert int(info_b.status) == 0
    np.testing.assert_allclose(np.asarray(bad.mean), np.asarray(ok.mean), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(bad.cov), np.asarray(ok.cov), rtol=1e-11, atol=1e-14)
    # a NaN in an active row still rejects the update
    keep2 = keep.copy()
    keep2[2] = True
    post, info = ekf_update(b, jnp.asarray(Hn), jnp.asarray(rn), jnp.asarray(Rn), mask=keep2)
    assert Status(int(info.status)) & Status.NONFINITE_INPUT
    np.testing.assert_array_equal(np.asarray(post.mean), np.asarray(b.mean))


def test_column_update_equals_dense_update():
    from jvslam.filters import ekf_update_columns

    rng = np.random.default_rng(11)
    n = 9
    b = Gaussian(jnp.asarray(rng.normal(size=n)), jnp.asarray(_random_spd(rng, n, 0.3)))
    cols = np.array([1, 4, 5, 8])
    Hc = rng.normal(size=(3, 4))
    H = np.zeros((3, n))
    H[:, cols] = Hc
    R = np.diag([0.2, 0.3, 0.1])
    r = rng.normal(size=3)
    d, info_d = ekf_update(b, jnp.asarray(H), jnp.asarray(r), jnp.asarray(R))
    c, info_c = ekf_update_columns(b, jnp.asarray(cols), jnp.asarray(Hc), jnp.asarray(r), R)
    np.testing.assert_allclose(np.asarray(c.mean), np.asarray(d.mean), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(c.cov), np.asarray(d.cov), rtol=1e-10, atol=1e-13)
    assert float(info_c.log_likelihood) == pytest.approx(float(info_d.log_likelihood), rel=1e-12)


def test_gated_update_scores_a_heavy_tail_so_rejecting_data_never_pays():
    """A gated update keeps the prior but scores ``-0.5 (g + g log(d2 / g) + log det S + m log
    2 pi)`` (scipy's Gaussian log-density with that exponent); shrinking the measurement noise
    until the sample is gated lowers the score, and below the gate the score is the exact
    Gaussian log-density; the score's slope is continuous at the gate."""
    from scipy.stats import multivariate_normal

    from jvslam.filters import gated_exponent

    with jax.enable_x64(True):
        P = jnp.diag(jnp.array([0.02, 0.01, 0.2]))
        H = jnp.eye(2, 3)
        r = jnp.array([0.9, -0.7])
        g = chi2_threshold(2)
        scores, sig_gated = [], []
        for sigma in (1.0, 0.3, 0.1, 0.03, 0.01):
            R = sigma**2 * jnp.eye(2)
            post, info = ekf_update(Gaussian(jnp.zeros(3), P), H, r, R, gate=g)
            S = np.asarray(H @ P @ H.T + R)
            d2 = float(r @ np.linalg.solve(S, r))
            gaussian = multivariate_normal(np.zeros(2), S).logpdf(np.asarray(r))
            if d2 > g:
                assert info.status & Status.GATED
                np.testing.assert_allclose(post.mean, 0.0)
                expect = gaussian + 0.5 * d2 - 0.5 * (g + g * np.log(d2 / g))
            else:
                expect = gaussian
            np.testing.assert_allclose(float(info.log_likelihood), expect, rtol=1e-10)
            scores.append(float(info.log_likelihood))
            sig_gated.append(d2 > g)
        n_gated = sum(1 for s in sig_gated if s)
        assert n_gated >= 2 and not sig_gated[0], sig_gated
        assert scores[-1] < scores[-2] < scores[-3]  # the gated ones: smaller noise, lower
        # continuous value and slope at the gate
        eps = 1e-6
        lo, hi = gated_exponent(g + eps, g), gated_exponent(g + 2 * eps, g)
        np.testing.assert_allclose(float(lo), g + eps, rtol=1e-12)
        np.testing.assert_allclose(float(hi - lo) / eps, 1.0, rtol=1e-5)
