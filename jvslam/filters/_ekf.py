"""Extended Kalman filter algebra, separate from any sensor (OpenVINS' StateHelper idea).

Sensors build ``(H, r, R)`` (Jacobian, innovation, noise); these pure functions do the rest:

    S = H P H^T + R
    K = P H^T S^-1                      (Cholesky solve, S never inverted)
    x+ = x + K r
    P+ = (I - K H) P (I - K H)^T + K R K^T   (Joseph form, factored, symmetrised)

with a chi-square gate on the Mahalanobis distance r^T S^-1 r and status bits instead of
exceptions, so that no NaN or Inf ever enters the state: an update that would produce a
non-finite mean or covariance is skipped and flagged.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jvslam._numerics import symmetrize
from jvslam._status import Status

Array = jax.Array

__all__ = [
    "Gaussian",
    "UpdateInfo",
    "ekf_predict",
    "ekf_update",
    "ekf_update_columns",
    "ekf_update_factored",
    "chi2_threshold",
]


class Gaussian(NamedTuple):
    """Mean (n,) and covariance (n, n) of a Gaussian state estimate."""

    mean: Array
    cov: Array


class UpdateInfo(NamedTuple):
    """What an update did: status bits, Mahalanobis distance r^T S^-1 r, and log-likelihood."""

    status: Array
    mahalanobis: Array
    log_likelihood: Array


# 0.999 quantiles of chi-square with 1..6 degrees of freedom (scipy.stats.chi2.ppf(0.999, k)).
_CHI2_999 = (10.828, 13.816, 16.266, 18.467, 20.515, 22.458)


_FACTOR_BOUND = 1e150


def chi2_threshold(dof: int) -> float:
    """0.999 chi-square quantile for ``dof`` degrees of freedom (Wilson-Hilferty beyond 6)."""
    if 1 <= dof <= len(_CHI2_999):
        return _CHI2_999[dof - 1]
    z = 3.090232  # standard normal 0.999 quantile
    return dof * (1.0 - 2.0 / (9.0 * dof) + z * (2.0 / (9.0 * dof)) ** 0.5) ** 3


def gated_exponent(d2: Array, gate: float | Array) -> Array:
    """The Gaussian log-likelihood's exponent ``d2`` continued beyond the gate ``g`` as
    ``g + g log(d2 / g)`` (continuous with a continuous slope at ``d2 = g``).

    A gated (rejected) measurement is scored with this exponent in ``log_likelihood``
    (``-0.5 (expo + log det S + m log 2 pi)``): growing only logarithmically it tolerates
    real outliers, yet a noise level shrunk until its measurements are gated loses
    ``(g - m) ln 2`` nats per measurement and halving of its std (``m`` rows), so a loss of
    the log-likelihood cannot be lowered by rejecting data (scoring gated updates as 0
    could: docs/tuning.md).
    """
    g = jnp.asarray(gate, jnp.result_type(d2))
    return g + g * jnp.log(jnp.maximum(d2, g) / g)


def ekf_predict(belief: Gaussian, F: Array, Q: Array, mean_pred: Array) -> Gaussian:
    """Covariance propagation P+ = F P F^T + Q around an already propagated mean.

    Args:
        belief: current mean (n,) and covariance (n, n).
        F: (n, n) Jacobian of the transition at the current mean (from ``jax.jacfwd``).
        Q: (n, n) process noise covariance for this step (already mapped through the noise
            Jacobian if the noise enters non-additively).
        mean_pred: (n,) the propagated mean f(x).
    """
    return Gaussian(mean_pred, symmetrize(F @ belief.cov @ F.T + Q))


def ekf_update(
    belief: Gaussian,
    H: Array,
    innovation: Array,
    R: Array,
    gate: float | Array | None = None,
    mask: Array | None = None,
) -> tuple[Gaussian, UpdateInfo]:
    """One EKF measurement update in Joseph form, gated, masked and NaN-proof.

    Args:
        belief: prior mean (n,) and covariance (n, n).
        H: (m, n) measurement Jacobian at the prior mean.
        innovation: (m,) z - h(x) (angles already wrapped to (-pi, pi] by the caller).
        R: (m, m) measurement noise covariance.
        gate: chi-square threshold on r^T S^-1 r; None disables gating.
        mask: optional (m,) bool; rows with False are ignored exactly: the result (mean,
            covariance, Mahalanobis distance and log-likelihood) equals the update with those
            rows removed, and non-finite values in them are not looked at.

    Returns:
        The posterior (or the unchanged prior when the update was rejected) and UpdateInfo.
    """
    m = innovation.shape[0]
    mask = jnp.ones((m,), bool) if mask is None else jnp.asarray(mask, bool)
    H = jnp.where(mask[:, None], H, 0.0)
    PHt = belief.cov @ jnp.where(jnp.isfinite(H), H, 0.0).T
    HPHt = H @ PHt
    finite_h = jnp.all(jnp.isfinite(H))
    return ekf_update_factored(belief, PHt, HPHt, innovation, R, gate, mask, finite_h)


def ekf_update_columns(
    belief: Gaussian,
    columns: Array,
    H_columns: Array,
    innovation: Array,
    R: Array,
    gate: float | Array | None = None,
    mask: Array | None = None,
) -> tuple[Gaussian, UpdateInfo]:
    """:func:`ekf_update` for a Jacobian that is zero outside ``columns`` (sub-block Jacobian).

    ``H = zeros((m, n)).at[:, columns].set(H_columns)`` without forming it: ``P H^T`` is
    ``P[:, columns] @ H_columns^T`` (O(n k m) instead of O(n^2 m)).

    Args:
        columns: (k,) int state indices the measurement depends on (distinct).
        H_columns: (m, k) the Jacobian w.r.t. those states.
        Others as :func:`ekf_update`.
    """
    m = innovation.shape[0]
    mask = jnp.ones((m,), bool) if mask is None else jnp.asarray(mask, bool)
    Hc = jnp.where(mask[:, None], H_columns, 0.0)
    finite_h = jnp.all(jnp.isfinite(Hc))
    Hc = jnp.where(jnp.isfinite(Hc), Hc, 0.0)
    PHt = (Hc @ belief.cov[columns, :]).T  # row gather (P symmetric): column gathers are slow
    HPHt = Hc @ PHt[columns, :]
    return ekf_update_factored(belief, PHt, HPHt, innovation, R, gate, mask, finite_h)


def ekf_update_factored(
    belief: Gaussian,
    PHt: Array,
    HPHt: Array,
    innovation: Array,
    R: Array,
    gate: float | Array | None = None,
    mask: Array | None = None,
    finite_jacobian: Array | bool = True,
    symmetrize_result: bool = True,
    increment: bool = False,
) -> tuple[Gaussian, UpdateInfo]:
    """The EKF update from ``P H^T`` (n, m) and ``H P H^T`` (m, m) (block-sparse Jacobians).

    Callers with structured Jacobians (a landmark map: ``H = [H_r, 0, .., H_l, 0, ..]``) build
    both products from the blocks; nothing here needs ``H`` itself: with ``K = P H^T S^-1``
    the Joseph form is ``P - K (P H^T)^T - (P H^T) K^T + K S K^T`` (``H P = (P H^T)^T``).

    Masked rows (``mask`` False) are removed exactly: their columns of ``P H^T`` and rows and
    columns of ``H P H^T`` and ``R`` become 0 with a unit diagonal in ``S`` and a zero
    innovation, so they add nothing to the Mahalanobis distance, ``log det S`` or the
    ``2 pi`` count. Finiteness is tested after masking: a NaN in a masked-out row is ignored.
    ``finite_jacobian`` says the (masked) Jacobian the caller used was finite.

    The Joseph terms are one product ``C M C^T`` with ``C = [K, P H^T]`` (n, 2m) and
    ``M = [[S, -I], [-I, 0]]``: no n x n transpose (slow on CPU at SLAM sizes). The result
    is symmetric up to rounding; ``symmetrize_result`` (default) makes it exactly symmetric
    at the cost of one n x n transpose (the SLAM symmetrises once per step instead). A
    rejected update adds a zero factor, so it returns the prior exactly; the result's
    finiteness is tested on the (n, 2m) factors, not on the n x n covariance.
    ``increment`` returns the covariance change ``C M C^T`` (0 when rejected) instead of the
    posterior covariance (the caller adds it to ``P``; ``symmetrize_result`` is ignored).
    """
    m = innovation.shape[0]
    dtype = belief.cov.dtype
    mask = jnp.ones((m,), bool) if mask is None else jnp.asarray(mask, bool)
    both = mask[:, None] & mask[None, :]
    innovation = jnp.where(mask, innovation, 0.0)
    R = jnp.where(both, R, 0.0)
    PHt = jnp.where(mask[None, :], PHt, 0.0)
    HPHt = jnp.where(both, HPHt, 0.0)
    finite_in = (
        jnp.all(jnp.isfinite(innovation))
        & jnp.all(jnp.isfinite(R))
        & jnp.all(jnp.isfinite(PHt))
        & jnp.all(jnp.isfinite(HPHt))
        & jnp.asarray(finite_jacobian)
    )
    active = jnp.any(mask)
    # Replace non-finite values by harmless ones so that nothing downstream becomes NaN.
    innovation = jnp.where(jnp.isfinite(innovation), innovation, 0.0)
    R = jnp.where(jnp.isfinite(R), R, 0.0)
    PHt = jnp.where(jnp.isfinite(PHt), PHt, 0.0)
    HPHt = jnp.where(jnp.isfinite(HPHt), HPHt, 0.0)
    eye = jnp.eye(m, dtype=dtype)
    unit = jnp.where(mask & finite_in, 0.0, 1.0).astype(dtype)
    S = symmetrize(HPHt + R) + unit[:, None] * eye
    L = jnp.linalg.cholesky(S)
    spd = jnp.all(jnp.isfinite(L))
    L = jnp.where(spd, L, eye)
    # K = P H^T S^-1 via two triangular solves
    K = jax.scipy.linalg.cho_solve((L, True), PHt.T).T
    w = jax.scipy.linalg.solve_triangular(L, innovation, lower=True)
    d2 = jnp.sum(w * w)
    logdet = 2.0 * jnp.sum(jnp.where(mask, jnp.log(jnp.abs(jnp.diagonal(L))), 0.0))
    n_active = jnp.sum(mask)
    gated = jnp.asarray(False) if gate is None else d2 > gate
    # a gated update scores under a heavy tail beyond the gate (gated_exponent): it is
    # rejected, but rejecting it is never free for a tuner of the noise levels
    expo = d2 if gate is None else jnp.where(gated, gated_exponent(d2, gate), d2)
    loglik = -0.5 * (expo + logdet + n_active * jnp.log(2.0 * jnp.pi))
    P = belief.cov
    mean_new = belief.mean + K @ innovation
    C = jnp.concatenate([K, PHt], axis=1)
    # C M with M = [[S', -I], [-I, 0]] (S' = S without the unit rows) by blocks: [K S' - PHt, -K]
    CM = jnp.concatenate([K @ (S - unit[:, None] * eye) - PHt, -K], axis=1)
    # The result P + CM C^T is finite when P is and both (n, 2m) factors are finite and
    # bounded (|entries| < 1e150 cannot overflow in a 2m-term sum): tested on the factors,
    # not on the n x n result (one pass over P fewer).
    finite_out = (
        jnp.all(jnp.isfinite(mean_new))
        & jnp.all(jnp.abs(C) < _FACTOR_BOUND)
        & jnp.all(jnp.abs(CM) < _FACTOR_BOUND)
    )
    status = jnp.asarray(0, jnp.int32)
    status = status | jnp.where(finite_in, 0, int(Status.NONFINITE_INPUT))
    status = status | jnp.where(spd, 0, int(Status.NOT_POSITIVE_DEFINITE))
    status = status | jnp.where(gated, int(Status.GATED), 0)
    status = status | jnp.where(finite_out, 0, int(Status.NONFINITE_STATE))
    accept = active & finite_in & spd & ~gated & finite_out
    scored = accept | (active & finite_in & spd & gated)
    # a rejected update adds a zero factor: P exactly, without an n x n select
    Ca = jnp.where(accept, C, 0.0)
    delta = jnp.where(accept, CM, 0.0) @ Ca.T
    if increment:
        post = Gaussian(jnp.where(accept, mean_new, belief.mean), delta)
        return post, UpdateInfo(status.astype(jnp.int32), d2, jnp.where(scored, loglik, 0.0))
    cov_new = P + delta
    if symmetrize_result:
        cov_new = symmetrize(cov_new)
    post = Gaussian(jnp.where(accept, mean_new, belief.mean), cov_new)
    return post, UpdateInfo(status.astype(jnp.int32), d2, jnp.where(scored, loglik, 0.0))
