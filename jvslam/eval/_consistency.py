"""Filter consistency: NEES / NIS and their chi-square bands (Bar-Shalom, Li, Kirubarajan,
"Estimation with Applications to Tracking and Navigation", 2001, sec. 5.4)."""

from __future__ import annotations

import numpy as np

from jvslam.eval._trajectory import EvalError


def nees(err: np.ndarray, cov: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Normalised estimation error squared per step: ``e_i^T P_i^-1 e_i``.

    Args:
        err: (N, k) estimation error (estimate minus truth, in the state's tangent space:
            position in m, attitude as a rotation vector in rad, ...).
        cov: (N, k, k) the filter's covariance of that error (symmetric positive definite on
            the unmasked components).
        mask: optional (N, k) bool, True where a component counts (NIS with partly-empty
            measurement slots, or a subset of states); masked rows and columns are removed
            from ``P_i``, so step i has ``mask[i].sum()`` degrees of freedom (see
            :func:`nees_dof`). A step with no component gives NaN.

    Returns:
        (N,) NEES values (chi-square with ``k`` (or ``mask.sum(1)``) degrees of freedom when
        the filter is consistent). A NaN error component gives NaN for its step.

    Raises:
        EvalError: wrong shapes, or a covariance that is not positive definite (names the step).
    """
    e = np.asarray(err, np.float64)
    P = np.asarray(cov, np.float64)
    if e.ndim == 1:
        e = e[:, None]
        P = P.reshape(-1, 1, 1)
    if e.ndim != 2 or P.shape != (e.shape[0], e.shape[1], e.shape[1]):
        raise EvalError(f"nees: need err (N, k) and cov (N, k, k), got {e.shape} and {P.shape}")
    n, k = e.shape
    if mask is None:
        m = np.ones((n, k), bool)
    else:
        m = np.asarray(mask, bool)
        if m.shape != (n, k):
            raise EvalError(f"nees: mask must have shape {(n, k)}, got {m.shape}")
    # Masked components: zero error, identity covariance block, no coupling: contribute 0.
    mm = m[:, :, None] & m[:, None, :]
    eye = np.broadcast_to(np.eye(k, dtype=bool), (n, k, k))
    P = np.where(mm, P, np.where(eye, 1.0, 0.0))
    e = np.where(m, e, 0.0)
    P = 0.5 * (P + np.swapaxes(P, 1, 2))
    finite_P = np.isfinite(P).all(axis=(1, 2))
    P_safe = np.where(finite_P[:, None, None], P, np.eye(k))
    try:
        L = np.linalg.cholesky(P_safe)
    except np.linalg.LinAlgError:
        for i in range(n):
            try:
                np.linalg.cholesky(P_safe[i])
            except np.linalg.LinAlgError:
                raise EvalError(f"nees: covariance at step {i} is not positive definite") from None
        raise
    # solve L y = e per step; nees = |y|^2
    y = np.linalg.solve(L, e[:, :, None])[:, :, 0]
    out = np.sum(y * y, axis=1)
    out = np.where(finite_P, out, np.nan)
    return np.where(m.any(axis=1), out, np.nan)


def nis(innov: np.ndarray, S: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Normalised innovation squared ``r_i^T S_i^-1 r_i`` (innovation (N, m), its covariance
    (N, m, m), optional (N, m) mask): the same computation as :func:`nees`."""
    return nees(innov, S, mask)


def nees_dof(k: int, mask: np.ndarray | None = None) -> np.ndarray | int:
    """Degrees of freedom per step: ``k``, or ``mask.sum(1)`` for a (N, k) mask."""
    return k if mask is None else np.asarray(mask, bool).sum(axis=1)


def nees_band(dof, n_runs: int = 1, prob: float = 0.95) -> tuple:  # noqa: ANN001
    """Two-sided chi-square acceptance band of the (run-averaged) NEES.

    For ``n_runs`` independent Monte-Carlo runs the average NEES times ``n_runs`` is chi-square
    with ``n_runs * dof`` degrees of freedom, so the band is
    ``chi2.ppf([(1 - prob) / 2, (1 + prob) / 2], n_runs * dof) / n_runs``.
    ``dof`` may be an array (per step, e.g. from a mask); the result then is two arrays.

    Returns:
        ``(lower, upper)``.
    """
    from scipy.stats import chi2

    d = np.asarray(dof, np.float64) * n_runs
    if np.any(d <= 0):
        lo = np.where(d > 0, chi2.ppf(0.5 * (1 - prob), np.maximum(d, 1)), np.nan)
        hi = np.where(d > 0, chi2.ppf(0.5 * (1 + prob), np.maximum(d, 1)), np.nan)
    else:
        lo = chi2.ppf(0.5 * (1.0 - prob), d)
        hi = chi2.ppf(0.5 * (1.0 + prob), d)
    lo, hi = lo / n_runs, hi / n_runs
    if np.ndim(lo) == 0:
        return float(lo), float(hi)
    return lo, hi


def nees_summary(values: np.ndarray, dof, prob: float = 0.95) -> dict:  # noqa: ANN001
    """Consistency of one run's NEES (or NIS) series.

    Returns a dict: ``steps`` (finite values used), ``dof`` (mean), ``mean`` (expected: dof),
    ``band`` (per-step ``prob`` band; for per-step dof the band of the mean dof),
    ``fraction_inside`` (share of steps inside their own band: ~``prob`` when consistent),
    ``fraction_above``, ``fraction_below``, and ``mean_band``: the ``prob`` band of the time
    average (chi-square with the summed dof, divided by the steps), which a consistent filter's
    ``mean`` falls in (assuming independent steps).
    """
    from scipy.stats import chi2

    v = np.asarray(values, np.float64)
    d = np.broadcast_to(np.asarray(dof, np.float64), v.shape)
    ok = np.isfinite(v) & (d > 0)
    v, d = v[ok], d[ok]
    if v.size == 0:
        raise EvalError("nees_summary: no finite values")
    lo, hi = nees_band(d, 1, prob)
    tot = float(np.sum(d))
    return {
        "steps": int(v.size),
        "dof": float(np.mean(d)),
        "mean": float(np.mean(v)),
        "band": list(nees_band(float(np.mean(d)), 1, prob)),
        "fraction_inside": float(np.mean((v >= lo) & (v <= hi))),
        "fraction_below": float(np.mean(v < lo)),
        "fraction_above": float(np.mean(v > hi)),
        "mean_band": [
            float(chi2.ppf(0.5 * (1 - prob), tot) / v.size),
            float(chi2.ppf(0.5 * (1 + prob), tot) / v.size),
        ],
        "prob": prob,
    }
