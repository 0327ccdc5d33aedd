"""Quality of a match: flow covariance from the Gauss-Newton Hessian, ZNCC, determinability.

Principled measure: with residuals ``r`` (3 channels x valid pixels) and Jacobian ``J`` w.r.t.
``(tx, ty, alpha)``, the Gauss-Newton Hessian is ``H = J^T J`` and, for i.i.d. residual noise of
variance ``sigma^2`` (estimated from the residual at the optimum, floored), the parameter
covariance is ``sigma^2 H^-1``. The translation block marginalised over the rotation is
``sigma^2 S^-1`` with the Schur complement ``S = H_tt - H_ta H_aa^-1 H_at``; that 2x2 matrix
(scaled to level-0 px^2) is the window's flow covariance for the EKF. ``quality =
1 / (1 + sigma_max / quality_scale)`` with ``sigma_max`` the std along the weakest direction,
in [0, 1]. A match is *determinable* when enough pixels were compared and the weakest
direction of ``S`` has an RMS image gradient of at least ``min_grad`` per pixel; otherwise
(uniform or black windows, windows off the image) quality is 0 and the covariance is
``UNDETERMINED_VAR`` * I.

The original heuristic Q2 (change of gradient length over the summed change of normalised
gradient direction along the path) is computed by the searches (:mod:`._search`).

Consistency with the neighbours (:func:`median_test`): the normalised median test of particle
image velocimetry (Westerweel & Scarano, Exp. Fluids 39, 2005), ``r = |u - u_med| / (r_med +
eps)`` with ``u_med`` the median flow of the (up to) 8 neighbouring windows and ``r_med`` the
median of their own distances to it; ``r > 2`` is the usual outlier threshold. It sees what
the Hessian cannot: a window that is confidently matched to the wrong place.
``combined_quality = quality / (1 + (r / 2)^2)`` uses both.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._numerics import safe_sqrt
from ._search import SearchResult
from ._template import Template  # noqa: F401

Array = jax.Array

#: Flow variance (px^2) reported for matches that are not determinable.
UNDETERMINED_VAR = 1e6


class MatchQuality(NamedTuple):
    """Quality of one match.

    Attributes:
        quality: () in [0, 1], from the flow covariance (0 when not determinable).
        cov: (2, 2) flow covariance, px^2 of level 0.
        zncc: () zero-mean normalised cross-correlation at the optimum, in [-1, 1].
        determinable: () bool.
        n_valid: () int32 pixels compared.
    """

    quality: Array
    cov: Array
    zncc: Array
    determinable: Array
    n_valid: Array


def sym2_eigvals(m: Array) -> tuple[Array, Array]:
    """(min, max) eigenvalues of a symmetric 2x2 matrix (closed form, NaN-free)."""
    a, b, d = m[0, 0], 0.5 * (m[0, 1] + m[1, 0]), m[1, 1]
    mean = 0.5 * (a + d)
    rad = safe_sqrt(0.25 * jnp.square(a - d) + jnp.square(b))
    return mean - rad, mean + rad


def match_quality(
    res: SearchResult,
    tmpl: Template,
    level_scale: float = 1.0,
    sigma_floor: float = 1.0 / 255.0,
    quality_scale: float = 0.25,
    min_valid_fraction: float = 0.25,
    min_grad: float = 1e-3,
) -> MatchQuality:
    """Covariance, quality, ZNCC and determinability of one search result.

    ``level_scale`` = 2**level converts px of the matched pyramid level to level-0 px.
    """
    ev = res.ev
    n_valid = ev.n_valid
    n_res = 3.0 * n_valid.astype(jnp.float32)
    sigma2 = jnp.maximum(ev.r2_valid / jnp.maximum(n_res - 3.0, 1.0), sigma_floor**2)
    h = 0.5 * (ev.hess + ev.hess.T)
    h_tt, h_ta, h_aa = h[:2, :2], h[:2, 2], h[2, 2]
    ok_a = h_aa > 1e-12
    schur = h_tt - jnp.where(ok_a, jnp.outer(h_ta, h_ta) / jnp.where(ok_a, h_aa, 1.0), 0.0)
    lmin, _ = sym2_eigvals(schur)
    p_count = tmpl.values.shape[0]
    det = (n_valid >= min_valid_fraction * p_count) & (lmin > (min_grad**2) * n_res) & (lmin > 0)
    a, b, d = schur[0, 0], 0.5 * (schur[0, 1] + schur[1, 0]), schur[1, 1]
    dd = a * d - b * b
    dd_safe = jnp.where(det & (dd > 0.0), dd, 1.0)
    inv = jnp.stack([jnp.stack([d, -b]), jnp.stack([-b, a])]) / dd_safe
    s2 = jnp.float32(level_scale * level_scale)
    cov = jnp.where(det, sigma2 * inv * s2, UNDETERMINED_VAR * jnp.eye(2, dtype=jnp.float32))
    _, cmax = sym2_eigvals(cov)
    quality = jnp.where(det, 1.0 / (1.0 + safe_sqrt(cmax) / quality_scale), 0.0)
    return MatchQuality(quality.astype(jnp.float32), cov.astype(jnp.float32), ev.zncc, det, n_valid)


def median_test(
    flow: Array, grid_shape: tuple[int, int], usable: Array | None = None, eps: float = 0.1
) -> Array:
    """Normalised median residual of every window of a grid (Westerweel & Scarano 2005).

    Args:
        flow: (N, 2) flow of a row-major ``grid_shape`` window grid, level-0 px.
        grid_shape: (rows, cols), static.
        usable: (N,) bool, windows whose flow may serve as a neighbour (e.g. ``determinable``);
            default all.
        eps: px, the noise floor of the residuals (0.1 px: the sub-pixel accuracy of a good
            match; keeps ``r`` finite in a uniform field).

    Returns:
        (N,) ``r >= 0``: ``|u - median(neighbours)| / (median_k |u_k - median| + eps)`` with the
        component-wise median over the usable ones of the 8 surrounding windows (continued
        across the grid border by point reflection); 0 where no neighbour is usable.
    """
    n_r, n_c = grid_shape
    f = jnp.asarray(flow).reshape(n_r, n_c, 2)
    ok = jnp.ones((n_r, n_c), bool) if usable is None else jnp.asarray(usable).reshape(n_r, n_c)
    fn = jnp.where(ok[..., None], f, jnp.nan)
    # Beyond the border the field is continued by point reflection (2 f_edge - f_inner), exact
    # for an affine field: with only the real neighbours, border windows of a rotating image
    # read as outliers (r ~ 2.3 at the corners; pooled AUC 0.91 instead of 0.925).
    pad = jnp.pad(fn, ((1, 1), (1, 1), (0, 0)), mode="reflect", reflect_type="odd")
    nb = jnp.stack(
        [pad[i : i + n_r, j : j + n_c] for i in range(3) for j in range(3) if (i, j) != (1, 1)],
        axis=2,
    )  # (rows, cols, 8, 2)
    valid = jnp.isfinite(nb[..., 0])
    has = jnp.any(valid, axis=2)
    med = jnp.where(has[..., None], _median_of_valid(nb, valid[..., None], 2), f)
    dist = jnp.linalg.norm(nb - med[:, :, None], axis=-1)  # NaN where invalid: masked below
    spread = jnp.where(has, _median_of_valid(dist, valid, 2), 0.0)
    r = jnp.linalg.norm(f - med, axis=-1) / (spread + eps)
    return jnp.where(has, r, 0.0).reshape(-1).astype(jnp.float32)


# An optimal 19-comparator sorting network for 8 values (depth 6; checked on all 0/1 inputs).
_SORT8 = (
    (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7), (0, 1), (2, 3),
    (4, 5), (6, 7), (2, 4), (3, 5), (1, 4), (3, 6), (1, 2), (3, 4), (5, 6),
)  # fmt: skip


def _median_of_valid(x: Array, valid: Array, axis: int) -> Array:
    """Median along ``axis`` (of size 8) over the entries where ``valid`` (broadcast against
    ``x``); 0 where none is. Invalid entries become +inf and a sorting network of elementwise
    min/max orders the 8 values, so everything fuses into one loop (``jnp.nanmedian`` and
    ``jnp.sort`` each took > 1 ms for the 32x32 grid on XLA:CPU)."""
    valid = jnp.broadcast_to(valid, x.shape)
    v = list(jnp.moveaxis(jnp.where(valid, x, jnp.inf), axis, 0))
    if len(v) != 8:
        raise ValueError(f"expected 8 values along axis {axis}, got {len(v)}")
    for i, j in _SORT8:
        v[i], v[j] = jnp.minimum(v[i], v[j]), jnp.maximum(v[i], v[j])
    n = jnp.sum(valid, axis=axis)
    lo_i, hi_i = jnp.maximum((n - 1) // 2, 0), jnp.maximum(n // 2, 0)
    lo = sum(jnp.where(lo_i == k, v[k], 0.0) for k in range(8))
    hi = sum(jnp.where(hi_i == k, v[k], 0.0) for k in range(8))
    return jnp.where(n > 0, 0.5 * (lo + hi), 0.0)


def combined_quality(quality: Array, median_residual: Array) -> Array:
    """``quality / (1 + (r / 2)^2)``: the Hessian quality, halved at the outlier threshold
    ``r = 2`` of :func:`median_test` (pooled ROC AUC for EPE > 1 px on the benchmark pairs
    0.94 vs 0.87 for ``quality`` alone, ``experiments/bench_flow.py``)."""
    return quality / (1.0 + jnp.square(median_residual / 2.0))
