"""RGB templates, the (tx, ty, alpha) patch motion model and the masked SSD.

Motion model of a window centred at ``c`` (pixels of the level being matched): a template
pixel at offset ``d`` from the centre maps to ``c + t + R(alpha) d`` in frame 1, i.e.
translation of the centre by ``t = (tx, ty)`` and rotation by ``alpha`` about it. ``R(alpha) =
[[cos, -sin], [sin, cos]]`` in image axes (x right, y down), so positive ``alpha`` turns +x
towards +y (clockwise on screen). The flow of the window centre is ``t``.

SSD over all three channels with bilinear sampling. A template pixel whose warped position
leaves frame 1 contributes a constant ``penalty`` (per pixel) instead of its squared
difference, so that a patch cannot lower its error by sliding out of the image; template pixels
outside frame 0 (coarse levels of non-divisible sizes) are ignored altogether.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import safe_sqrt
from ._sampling import bilinear_sample, bilinear_sample_grad, pixel_sample

Array = jax.Array


class Template(NamedTuple):
    """One window of frame 0, sampled once.

    Attributes:
        center: (2,) window centre, pixels of the matched level.
        values: (P, 3) RGB values of the P template pixels.
        valid0: (P,) bool, template pixel lies inside frame 0.
        penalty: () per-pixel SSD charged for a warped pixel outside frame 1.
        offsets: (P, 2) template pixel offsets from the centre (see :func:`template_offsets`).
    """

    center: Array
    values: Array
    valid0: Array
    penalty: Array
    offsets: Array


def template_offsets(window: tuple[int, int]) -> np.ndarray:
    """(P, 2) float32 offsets (x, y) of the template pixels from the window centre.

    ``P = window[0] * window[1]``, row-major; offsets are symmetric about 0 (half-integers for
    even sizes), spacing 1 px.
    """
    tw, th = window
    xs = np.arange(tw, dtype=np.float32) - (tw - 1) / 2.0
    ys = np.arange(th, dtype=np.float32) - (th - 1) / 2.0
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=-1).astype(np.float32)


def rotation_2d(alpha: Array) -> Array:
    """(2, 2) rotation by ``alpha`` rad in image axes (x right, y down)."""
    c, s = jnp.cos(alpha), jnp.sin(alpha)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def warp_points(center: Array, offsets: Array, params: Array) -> Array:
    """Positions ``c + t + R(alpha) d`` (P, 2) of the template pixels in frame 1."""
    c, s = jnp.cos(params[2]), jnp.sin(params[2])
    dx, dy = offsets[..., 0], offsets[..., 1]
    x = center[0] + params[0] + c * dx - s * dy
    y = center[1] + params[1] + s * dx + c * dy
    return jnp.stack([x, y], axis=-1)


def make_template(
    img0: Array,
    center: Array,
    window: tuple[int, int],
    penalty_factor: float = 1.0,
    penalty_floor: float = 1e-4,
    on_pixels: bool = False,
) -> Template:
    """Sample the window of frame 0 centred at ``center`` (pixels of ``img0``).

    The out-of-image penalty is ``max(penalty_factor * 2 * sum_c var_c, penalty_floor)``: the
    mean squared RGB difference between two unrelated pixels of this template.
    ``on_pixels=True`` promises that every template pixel ``center + offset`` lies on a pixel
    centre (integer coordinates, as for the hierarchy's windows on 640x480): the values are
    then read directly (one gather instead of four plus interpolation; the same numbers).
    """
    offsets = jnp.asarray(template_offsets(window))
    center = jnp.asarray(center, dtype=jnp.float32)
    if on_pixels:
        values, valid0 = pixel_sample(img0, center + offsets)
    else:
        values, valid0 = bilinear_sample(img0, center + offsets)
    w = valid0.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(w), 1.0)
    # Per-channel moments as (P,) @ (P, 3) products, one pass (fine in float32 for [0, 1]
    # values): ~4 % faster for the whole hierarchy than two dependent axis-0 sums of (P, 3).
    mean = (w @ values) / n
    var = jnp.maximum((w @ jnp.square(values)) / n - jnp.square(mean), 0.0)
    penalty = jnp.maximum(penalty_factor * 2.0 * jnp.sum(var), penalty_floor)
    return Template(center, values, valid0, penalty.astype(jnp.float32), offsets)


def lock_maps(img: Array) -> Array:
    """(H, W, 4) per-pixel terms of :func:`interpolation_bias` for an (H, W, C) image:
    ``-Dc T * D2 D5 T`` and ``Dc T * D5 T`` along x, then the same along y (summed over the
    channels; edges repeated). ``Dc``: central difference, ``D5``: 5-tap derivative, ``D2``:
    second difference (frequency responses ``sin w``, ``~w``, ``-4 sin^2(w/2)``)."""

    def along(v: Array, ax: int) -> tuple[Array, Array]:
        n = v.shape[ax]
        pad = [(0, 0)] * v.ndim
        pad[ax] = (3, 3)
        p = jnp.pad(v, pad, mode="edge")

        def sh(a: Array, k: int, m: int) -> Array:  # a shifted by k, length m along ax
            return jax.lax.slice_in_dim(a, k, k + m, axis=ax)

        # D5 once over n + 2 samples (materialised: fused into each use, XLA:CPU recomputed
        # it per shift, ~20x the work), then D2 of it and Dc on the n samples
        d5 = 8.0 * (sh(p, 3, n + 2) - sh(p, 1, n + 2)) - (sh(p, 4, n + 2) - sh(p, 0, n + 2))
        d5 = jax.lax.optimization_barrier(d5 / 12.0)
        d2d5 = sh(d5, 2, n) - 2.0 * sh(d5, 1, n) + sh(d5, 0, n)
        dc = 0.5 * (sh(p, 4, n) - sh(p, 2, n))
        return -jnp.sum(dc * d2d5, axis=-1), jnp.sum(dc * sh(d5, 1, n), axis=-1)

    nx, dx = along(img, 1)
    ny, dy = along(img, 0)
    return jnp.stack([nx, dx, ny, dy], axis=-1)


def _subgrid(window: tuple[int, int], n: int = 5) -> np.ndarray:
    """Row-major indices of an ``n x n`` grid of template pixels spanning the window."""
    tw, th = window
    cols = np.round(np.linspace(0, tw - 1, n)).astype(int)
    rows = np.round(np.linspace(0, th - 1, n)).astype(int)
    return (rows[:, None] * tw + cols[None, :]).ravel()


def interpolation_bias(
    maps: Array,
    centers: Array,
    params: Array,
    window: tuple[int, int],
    on_pixels: bool = False,
) -> Array:
    """(N, 2) px: how far bilinear sampling of frame 1 moves each window's inverse-compositional
    optimum (subtract it from the translation).

    Linear interpolation at fraction ``f`` of a sinusoid of frequency ``w`` (rad/px) delays
    its phase, so that the fixed point of a gradient (LK / inverse-compositional) match lies
    at ``truth + f (1 - f) (1 - 2 f) w^2 / 6`` per axis (to order ``w^2``): towards half pixels,
    0 at ``f = 0, 1/2``, at most ~0.016 w^2 px. ``w^2`` is each window's own, averaged with
    the weights ``a(w)^2 w sin w`` of the match (``a``: spectrum; ``sin w``: the response of its
    central-difference gradient): ``-sum(Dc T * D2 D5 T) / sum(Dc T * D5 T)`` per axis over
    the template's pixels, from :func:`lock_maps` of frame 0 (the same level). ``f`` is
    averaged over a 5x5 subgrid of the template's warped pixels (a rotation spreads it),
    minus the same for the template's own pixels (non-zero when they lie between pixel
    centres: then frame 0 was interpolated too).

    Args:
        maps: (H, W, 4) :func:`lock_maps` of frame 0. centers: (N, 2) window centres, px.
        params: (N, 3) ``(tx, ty, alpha)`` found. window: template (w, h) px.
        on_pixels: every template pixel lies on a pixel centre (static; read, not
            interpolated).
    """
    offs = jnp.asarray(template_offsets(window))
    pts = centers[:, None, :] + offs[None]
    vals = (pixel_sample if on_pixels else bilinear_sample)(maps, pts)[0]
    s = jnp.sum(vals, axis=1)  # (N, 4)
    eps = jnp.float32(1e-20)
    k = jnp.maximum(s[:, 0::2], 0.0) / jnp.maximum(s[:, 1::2], eps)  # (N, 2)
    sub = offs[_subgrid(window)]

    def g(p: Array) -> Array:
        f = p - jnp.floor(p)
        return jnp.mean(f * (1.0 - f) * (1.0 - 2.0 * f), axis=1) / 6.0

    c, sn = jnp.cos(params[:, 2:3]), jnp.sin(params[:, 2:3])
    x1 = centers[:, 0:1] + params[:, 0:1] + c * sub[None, :, 0] - sn * sub[None, :, 1]
    y1 = centers[:, 1:2] + params[:, 1:2] + sn * sub[None, :, 0] + c * sub[None, :, 1]
    g1 = g(jnp.stack([x1, y1], axis=-1))
    g0 = g(centers[:, None, :] + sub[None])
    return (g1 - g0) * k


def residuals(img1: Array, tmpl: Template, params: Array) -> tuple[Array, Array]:
    """Masked residuals of one hypothesis.

    Args:
        img1: (H, W, 3) frame 1 at the matched level.
        tmpl: the window of frame 0.
        params: (3,) ``(tx, ty, alpha)``: px of this level, rad.

    Returns:
        r: (P, 3) ``img1(warp) - template`` where both are valid, ``sqrt(penalty / 3)`` in every
            channel where the warp leaves frame 1, 0 where the template pixel is outside frame 0.
            ``sum(r**2)`` is the SSD.
        valid: (P,) bool, pixel compared (inside both frames).
    """
    pts = warp_points(tmpl.center, tmpl.offsets, params)
    vals, valid1 = bilinear_sample(img1, pts)
    valid = tmpl.valid0 & valid1
    pen = safe_sqrt(tmpl.penalty / 3.0)
    r = jnp.where(valid[:, None], vals - tmpl.values, jnp.where(tmpl.valid0[:, None], pen, 0.0))
    return r, valid


def ssd_of(img1: Array, tmpl: Template, params: Array) -> tuple[Array, Array]:
    """SSD (incl. out-of-image penalties) and number of compared pixels of one hypothesis."""
    r, valid = residuals(img1, tmpl, params)
    return jnp.sum(jnp.square(r)), jnp.sum(valid, dtype=jnp.int32)


def patch_ssd(
    img0: Array,
    img1: Array,
    center_xy: Array,
    window: tuple[int, int],
    params: Array,
    penalty_factor: float = 1.0,
    penalty_floor: float = 1e-4,
) -> tuple[Array, Array]:
    """SSD of the window of ``img0`` centred at ``center_xy`` against ``img1`` warped by ``params``.

    Args:
        img0, img1: (H, W, 3) float32, the same pyramid level of both frames.
        center_xy: (2,) window centre in pixels of that level.
        window: (width, height) of the template in pixels (static).
        params: (3,) ``(tx, ty, alpha)`` (px of this level, rad), or (..., 3) for a batch of
            hypotheses (then both outputs have shape (...)).

    Returns:
        ssd: summed squared RGB difference plus ``penalty`` per pixel warped out of frame 1.
        n_valid: int32 number of pixels compared inside both frames.
    """
    tmpl = make_template(img0, center_xy, window, penalty_factor, penalty_floor)
    params = jnp.asarray(params, dtype=jnp.float32)
    f = lambda p: ssd_of(img1, tmpl, p)  # noqa: E731
    for _ in range(params.ndim - 1):
        f = jax.vmap(f)
    return f(params)


class Evaluation(NamedTuple):
    """Everything a search or the quality measures need from one hypothesis (all scalars or
    3x3, so nothing per pixel has to be kept across iterations).

    Attributes:
        ssd: () SSD incl. out-of-image penalties.
        r2_valid: () sum of squared residuals over the compared pixels only.
        n_valid: () int32 compared pixels.
        zncc: () zero-mean normalised cross-correlation over compared pixels (0 if flat).
        hess: (3, 3) ``J^T J`` (zeros unless ``with_jacobian``).
        grad: (3,) ``J^T r`` (half the SSD gradient; zeros unless ``with_jacobian``).
    """

    ssd: Array
    r2_valid: Array
    n_valid: Array
    zncc: Array
    hess: Array
    grad: Array


def _zncc_from(a: Array, b: Array, w: Array) -> Array:
    """ZNCC of (P, C) ``a`` and ``b`` over pixels with weight ``w`` (P,), per-channel means,
    from raw moments (one pass; fine in float32 for [0, 1] values and a few hundred pixels)."""
    n = jnp.maximum(jnp.sum(w), 1.0)
    sa, sb = w @ a, w @ b
    w = w[:, None]
    aw = a * w
    bw = b * w
    saa = jnp.sum(aw * a) - jnp.sum(sa * sa) / n
    sbb = jnp.sum(bw * b) - jnp.sum(sb * sb) / n
    sab = jnp.sum(aw * b) - jnp.sum(sa * sb) / n
    den2 = jnp.maximum(saa, 0.0) * jnp.maximum(sbb, 0.0)
    ok = den2 > 1e-16
    z = jnp.where(ok, sab * jax.lax.rsqrt(jnp.where(ok, den2, 1.0)), 0.0)
    return jnp.clip(z, -1.0, 1.0)


def evaluate(
    img1: Array,
    tmpl: Template,
    params: Array,
    with_jacobian: bool = True,
    jacobian: str = "analytic",
) -> Evaluation:
    """Evaluate one hypothesis: SSD, ZNCC and the Gauss-Newton ``J^T J``, ``J^T r``.

    ``jacobian="analytic"`` builds ``J`` from the bilinear interpolant's derivatives
    (``dr/dt = grad I``, ``dr/dalpha = grad I . dR/dalpha d``) in one fused pass;
    ``"jacfwd"`` differentiates :func:`residuals` with ``jax.jacfwd`` (same numbers, slower:
    the per-pixel Jacobian is materialised). Rows of pixels outside either frame are zero.
    """
    f32 = jnp.float32
    if with_jacobian and jacobian == "jacfwd":

        def fun(p: Array) -> tuple[Array, tuple[Array, Array]]:
            r, valid = residuals(img1, tmpl, p)
            return r.reshape(-1), (r, valid)

        jac, (r, valid) = jax.jacfwd(fun, has_aux=True)(params)
        hess = jac.T @ jac
        grad = jac.T @ r.reshape(-1)
        vals = tmpl.values + r
    else:
        pts = warp_points(tmpl.center, tmpl.offsets, params)
        vals, gx, gy, valid1 = bilinear_sample_grad(img1, pts)
        valid = tmpl.valid0 & valid1
        pen = safe_sqrt(tmpl.penalty / 3.0)
        r = jnp.where(valid[:, None], vals - tmpl.values, jnp.where(tmpl.valid0[:, None], pen, 0.0))
        if with_jacobian:
            vf = valid.astype(f32)[:, None]
            c, s = jnp.cos(params[2]), jnp.sin(params[2])
            dx, dy = tmpl.offsets[:, 0:1], tmpl.offsets[:, 1:2]
            j0 = gx * vf
            j1 = gy * vf
            j2 = j0 * (-s * dx - c * dy) + j1 * (c * dx - s * dy)
            cols = (j0, j1, j2)
            h = [[jnp.sum(cols[i] * cols[j]) for j in range(3)] for i in range(3)]
            hess = jnp.stack([jnp.stack(row) for row in h])
            grad = jnp.stack([jnp.sum(cj * r) for cj in cols])
        else:
            hess = jnp.zeros((3, 3), f32)
            grad = jnp.zeros(3, f32)
    w = valid.astype(f32)
    r2 = jnp.square(r)
    return Evaluation(
        ssd=jnp.sum(r2),
        r2_valid=jnp.sum(r2 * w[:, None]),
        n_valid=jnp.sum(valid, dtype=jnp.int32),
        zncc=_zncc_from(tmpl.values, vals, w),
        hess=hess,
        grad=grad,
    )
