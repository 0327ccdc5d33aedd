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
