"""Inverse-compositional Levenberg-Marquardt for the (tx, ty, alpha) window motion.

Baker & Matthews, "Lucas-Kanade 20 Years On" (IJCV 2004), sec. 3.2: with the warp
``W(d; p) = c + t + R(alpha) d`` (a group, SE(2)), minimise ``sum [T(W(d; dp)) - I1(W(d; p))]^2``
over ``dp`` and update ``W(p) <- W(p) o W(dp)^-1``, i.e. ``alpha <- alpha - dalpha``,
``t <- t - R(alpha - dalpha) dt``. The Jacobian ``J = [T_x, T_y, -T_x d_y + T_y d_x]`` (per
channel) comes from the template (central differences of its own unit-spaced samples) and is
computed once per window; each iteration then only samples frame 1 (values, no derivatives),
so it costs about a third of a forward-additive Gauss-Newton iteration. ``H = J^T J`` is
constant (template pixels inside frame 0); pixels warped out of frame 1 drop out of ``J^T r``,
and ``H`` is scaled by the fraction of pixels still compared.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._sampling import bilinear_sample
from ._search import SearchResult, lm_loop
from ._template import Evaluation, Template, warp_points

Array = jax.Array


class TemplateJacobian(NamedTuple):
    """Inverse-compositional Jacobian of one template.

    Attributes:
        tx, ty: (P, 3) template gradients (central differences), zero outside frame 0.
        ta: (P, 3) rotation column ``-tx d_y + ty d_x`` (d = template pixel offset).
        hess: (3, 3) ``J^T J`` over the template pixels inside frame 0 (constant, as usual in
            the inverse-compositional method; scaled by the fraction of pixels still compared
            when used for the covariance).
        n0: () number of template pixels inside frame 0.
    """

    tx: Array
    ty: Array
    ta: Array
    hess: Array
    n0: Array


def template_jacobian(tmpl: Template, window: tuple[int, int]) -> TemplateJacobian:
    """Template Jacobian from central differences of the template's own samples.

    The template is sampled on a unit-spaced ``window`` grid, so ``(T[j+1] - T[j-1]) / 2``
    along its rows/columns is the central-difference image gradient at the template pixels
    (one-sided on the template's outer rows/columns): no extra gathers.
    """
    tw, th = window
    vals = tmpl.values.reshape(th, tw, 3)
    w = tmpl.valid0.astype(jnp.float32)
    tx = jnp.gradient(vals, axis=1).reshape(-1, 3) * w[:, None]
    ty = jnp.gradient(vals, axis=0).reshape(-1, 3) * w[:, None]
    dx, dy = tmpl.offsets[:, 0:1], tmpl.offsets[:, 1:2]
    ta = -tx * dy + ty * dx
    cols = (tx, ty, ta)
    h = [[jnp.sum(cols[i] * cols[j]) for j in range(3)] for i in range(3)]
    hess = jnp.stack([jnp.stack(row) for row in h])
    return TemplateJacobian(tx, ty, ta, hess, jnp.sum(w))


def _evaluate_ic(
    img1: Array, tmpl: Template, tj: TemplateJacobian, params: Array, with_zncc: bool = True
) -> Evaluation:
    """One template comparison: sample frame 1 once, then only multiply-reduce passes.

    Each sum is a separate reduction of (at most) two materialised arrays, which XLA:CPU
    runs as one fused multiply-reduce each; a stacked (15, P) reduction, or per-pixel
    channel sums feeding further reductions, were measured ~1.4-3.5x slower for 1024
    windows (docs/flow_core.md). The SSD and ``sum(a b w)`` follow algebraically:
    ``ssd = sum(d^2 w) + penalty * (n0 - n_valid)`` (every pixel inside frame 0 but warped
    out of frame 1 costs ``penalty``), ``2 sum(a b w) = sum(a^2 w) + sum(b^2 w) - sum(d^2 w)``.
    ``with_zncc=False`` skips the four ZNCC moment passes (``zncc`` = 0): the hierarchy's
    coarse levels do not report it.
    """
    pts = warp_points(tmpl.center, tmpl.offsets, params)
    vals, valid1 = bilinear_sample(img1, pts)
    valid = tmpl.valid0 & valid1
    w = valid.astype(jnp.float32)
    a = tmpl.values
    rv = (vals - a) * w[:, None]
    grad = jnp.stack([jnp.sum(tj.tx * rv), jnp.sum(tj.ty * rv), jnp.sum(tj.ta * rv)])
    r2 = jnp.sum(rv * rv)
    n_w = jnp.sum(w)
    zncc = _zncc_moments(a, vals, w, r2, n_w) if with_zncc else jnp.zeros((), jnp.float32)
    frac = n_w / jnp.maximum(tj.n0, 1.0)
    ssd = r2 + tmpl.penalty * jnp.maximum(tj.n0 - n_w, 0.0)
    return Evaluation(
        ssd=ssd,
        r2_valid=r2,
        n_valid=n_w.astype(jnp.int32),
        zncc=zncc,
        hess=tj.hess * frac,
        grad=grad,
    )


def _zncc_moments(a: Array, b: Array, w: Array, r2: Array, n_w: Array) -> Array:
    """ZNCC of (P, 3) ``a``, ``b`` over pixel weights ``w`` (P,) from raw moments, with
    ``r2 = sum((b - a)^2 w)`` already known (saves the ``sum(a b w)`` pass)."""
    n = jnp.maximum(n_w, 1.0)
    sa, sb = w @ a, w @ b  # per-channel sums as products (faster than axis-0 reductions)
    w = w[:, None]
    saa_raw, sbb_raw = jnp.sum(a * a * w), jnp.sum(b * b * w)
    saa = saa_raw - jnp.sum(sa * sa) / n
    sbb = sbb_raw - jnp.sum(sb * sb) / n
    sab = 0.5 * (saa_raw + sbb_raw - r2) - jnp.sum(sa * sb) / n
    den2 = jnp.maximum(saa, 0.0) * jnp.maximum(sbb, 0.0)
    ok = den2 > 1e-16
    z = jnp.where(ok, sab * jax.lax.rsqrt(jnp.where(ok, den2, 1.0)), 0.0)
    return jnp.clip(z, -1.0, 1.0)


def _compose_inverse(params: Array, dp: Array) -> Array:
    """``W(params) o W(dp)^-1`` for the SE(2) window warp."""
    a = params[2] - dp[2]
    c, s = jnp.cos(a), jnp.sin(a)
    tx = params[0] - (c * dp[0] - s * dp[1])
    ty = params[1] - (s * dp[0] + c * dp[1])
    return jnp.stack([tx, ty, a])


def inverse_compositional(
    img1: Array,
    tmpl: Template,
    init: Array,
    n_iters: int,
    window: tuple[int, int] = (20, 15),
    lambda0: float = 1e-3,
    tol: float = 1e-3,
    rot_radius: float = 14.3,
    fail_step: float = 0.125,
    final_step: bool = True,
    with_zncc: bool = True,
) -> SearchResult:
    """Inverse-compositional Levenberg-Marquardt (same interface and bookkeeping as
    :func:`~jvslam.flow._search.gauss_newton`: accept/reject with Marquardt damping, best kept,
    optional unevaluated final step < 0.5 px, Q2 along accepted points).

    ``window`` is the template's (width, height) (static; ``tmpl`` was made with it);
    ``with_zncc=False`` leaves ``ev.zncc`` at 0 (saves four passes per iteration)."""
    f32 = jnp.float32
    init = jnp.asarray(init, f32)
    tj = template_jacobian(tmpl, window)
    scale = jnp.array([1.0, 1.0, rot_radius], f32)

    return lm_loop(
        lambda cand: _evaluate_ic(img1, tmpl, tj, cand, with_zncc),
        _compose_inverse,
        1.0,
        init,
        scale,
        tol,
        lambda0,
        n_iters,
        fail_step,
        final_step,
    )
