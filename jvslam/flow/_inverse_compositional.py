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

from .._numerics import safe_sqrt
from ._sampling import bilinear_sample
from ._search import SearchResult, lm_loop
from ._template import Evaluation, Template, warp_points

Array = jax.Array


class TemplateJacobian(NamedTuple):
    """Inverse-compositional Jacobian of one template.

    Attributes:
        tx, ty: (3, P) template gradients (central differences), zero outside frame 0; the
            rotation column is ``-tx d_y + ty d_x`` (formed on the fly).
        hess: (3, 3) ``J^T J`` over the template pixels inside frame 0 (constant, as usual in
            the inverse-compositional method; scaled by the fraction of pixels still compared
            when used for the covariance).
        n0: () number of template pixels inside frame 0.
    """

    tx: Array
    ty: Array
    hess: Array
    n0: Array


def template_jacobian(tmpl: Template, window: tuple[int, int]) -> TemplateJacobian:
    """Template Jacobian from central differences of the template's own samples.

    The template is sampled on a unit-spaced ``window`` grid, so ``(T[j+1] - T[j-1]) / 2``
    along its rows/columns is the central-difference image gradient at the template pixels
    (one-sided on the template's outer rows/columns): no extra gathers.
    """
    tw, th = window
    vals = tmpl.values.reshape(3, th, tw)
    w = tmpl.valid0.astype(jnp.float32)
    tx = jnp.gradient(vals, axis=2).reshape(3, -1) * w
    ty = jnp.gradient(vals, axis=1).reshape(3, -1) * w
    dx, dy = tmpl.offsets[:, 0], tmpl.offsets[:, 1]
    ta = -tx * dy + ty * dx
    cols = (tx, ty, ta)
    h = [[jnp.sum(cols[i] * cols[j]) for j in range(3)] for i in range(3)]
    hess = jnp.stack([jnp.stack(row) for row in h])
    return TemplateJacobian(tx, ty, hess, jnp.sum(w))


def _evaluate_ic(img1: Array, tmpl: Template, tj: TemplateJacobian, params: Array) -> Evaluation:
    pts = warp_points(tmpl.center, tmpl.offsets, params)
    vals, valid1 = bilinear_sample(img1, pts)
    valid = tmpl.valid0 & valid1
    w = valid.astype(jnp.float32)
    pen = safe_sqrt(tmpl.penalty / 3.0)
    d = vals - tmpl.values
    r = jnp.where(valid, d, jnp.where(tmpl.valid0, pen, 0.0))
    rv = d * w
    dx, dy = tmpl.offsets[:, 0], tmpl.offsets[:, 1]
    a = tmpl.values
    aw = a * w
    gx = tj.tx[0] * rv[0] + tj.tx[1] * rv[1] + tj.tx[2] * rv[2]
    gy = tj.ty[0] * rv[0] + tj.ty[1] * rv[1] + tj.ty[2] * rv[2]
    # Separate reductions: XLA:CPU fuses each into one pass with the sampling; one stacked
    # (15, P) reduction was measured ~3.5x slower for 1024 windows (docs/flow_core.md).
    grad = jnp.stack([jnp.sum(gx), jnp.sum(gy), jnp.sum(-gx * dy + gy * dx)])
    n_w = jnp.sum(w)
    n = jnp.maximum(n_w, 1.0)
    sa, sb = jnp.sum(aw, axis=1), jnp.sum(vals * w, axis=1)
    saa = jnp.sum(aw * a) - jnp.sum(sa * sa) / n
    sbb = jnp.sum(vals * vals * w) - jnp.sum(sb * sb) / n
    sab = jnp.sum(aw * vals) - jnp.sum(sa * sb) / n
    den2 = jnp.maximum(saa, 0.0) * jnp.maximum(sbb, 0.0)
    ok = den2 > 1e-16
    zncc = jnp.clip(jnp.where(ok, sab * jax.lax.rsqrt(jnp.where(ok, den2, 1.0)), 0.0), -1.0, 1.0)
    frac = n_w / jnp.maximum(tj.n0, 1.0)
    return Evaluation(
        ssd=jnp.sum(r * r),
        r2_valid=jnp.sum(rv * d),
        n_valid=n_w.astype(jnp.int32),
        zncc=zncc,
        hess=tj.hess * frac,
        grad=grad,
    )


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
) -> SearchResult:
    """Inverse-compositional Levenberg-Marquardt (same interface and bookkeeping as
    :func:`~jvslam.flow._search.gauss_newton`: accept/reject with Marquardt damping, best kept,
    optional unevaluated final step < 0.5 px, Q2 along accepted points).

    ``window`` is the template's (width, height) (static; ``tmpl`` was made with it)."""
    f32 = jnp.float32
    init = jnp.asarray(init, f32)
    tj = template_jacobian(tmpl, window)
    scale = jnp.array([1.0, 1.0, rot_radius], f32)

    return lm_loop(
        lambda cand: _evaluate_ic(img1, tmpl, tj, cand),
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
