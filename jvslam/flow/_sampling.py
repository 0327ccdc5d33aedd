"""Bilinear sub-pixel sampling of pixel-interleaved (H, W, C) images.

Layout matters more than arithmetic for XLA:CPU gathers. Under ``vmap`` over 1024 windows of
300 px, gathering whole pixels (C contiguous floats) from the (H*W, C) view of an interleaved
image was measured ~5x faster than ``jnp.take`` along axis 1 of a planar (C, H*W) image (that
lowers to (C, 1)-slice gathers plus a transposing copy) and ~1.3x faster than one 1-D take per
channel plane; and the (H, W, C) layout needs no transpose of the input frames at all
(docs/flow_core.md). Samples come out channel-last, (..., C).

The sampler has a custom JVP: the derivative w.r.t. the sample positions is the exact
derivative of the bilinear interpolant (piecewise linear; one-sided at pixel centres), computed
from the four neighbours already gathered for the value. ``jax.jacfwd`` of a template residual
w.r.t. the motion parameters therefore costs one gather, not one per tangent direction.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

Array = jax.Array


def _inside(shape: tuple[int, ...], xy: Array) -> Array:
    h, w = shape[0], shape[1]
    x = xy[..., 0]
    y = xy[..., 1]
    return (x >= 0.0) & (x <= w - 1.0) & (y >= 0.0) & (y <= h - 1.0)


def _corners(shape: tuple[int, int, int], xy: Array) -> tuple[Array, Array, Array]:
    """Flat pixel indices (4, ...) of the 2x2 neighbours and the fractional offsets fx, fy."""
    h, w = shape[0], shape[1]
    x = xy[..., 0]
    y = xy[..., 1]
    x0f = jnp.clip(jnp.floor(x), 0.0, max(w - 2, 0))
    y0f = jnp.clip(jnp.floor(y), 0.0, max(h - 2, 0))
    fx = jnp.clip(x - x0f, 0.0, 1.0)
    fy = jnp.clip(y - y0f, 0.0, 1.0)
    dx1 = 1 if w > 1 else 0
    dy1 = w if h > 1 else 0
    i00 = y0f.astype(jnp.int32) * w + x0f.astype(jnp.int32)
    idx = jnp.stack([i00, i00 + dx1, i00 + dy1, i00 + dy1 + dx1], axis=0)
    return idx, fx, fy


def _gather(img: Array, idx: Array) -> Array:
    """Pixels (idx.shape + (C,)) of an (H, W, C) image at in-range flat indices ``idx``."""
    h, w, c = img.shape
    rows = img.reshape(h * w, c)
    return jnp.take(rows, idx.reshape(-1), axis=0, mode="clip").reshape(idx.shape + (c,))


def _interp(vals: Array, fx: Array, fy: Array) -> tuple[Array, Array, Array]:
    """Value and its x, y derivatives (each (..., C)) from the 2x2 neighbours (4, ..., C)."""
    fx = fx[..., None]
    fy = fy[..., None]
    v00, v01, v10, v11 = vals[0], vals[1], vals[2], vals[3]
    top = v00 + fx * (v01 - v00)
    bot = v10 + fx * (v11 - v10)
    val = top + fy * (bot - top)
    gx = (v01 - v00) + fy * ((v11 - v10) - (v01 - v00))
    gy = bot - top
    return val, gx, gy


@jax.custom_jvp
def _sample(img: Array, xy: Array) -> Array:
    idx, fx, fy = _corners(img.shape, xy)
    return _interp(_gather(img, idx), fx, fy)[0]


def _sample_jvp(primals, tangents):
    img, xy = primals
    t_img, t_xy = tangents
    idx, fx, fy = _corners(img.shape, xy)
    val, gx, gy = _interp(_gather(img, idx), fx, fy)
    out = jnp.zeros_like(val)
    if not isinstance(t_xy, SymbolicZero):
        out = out + gx * t_xy[..., 0:1] + gy * t_xy[..., 1:2]
    if not isinstance(t_img, SymbolicZero):
        out = out + _interp(_gather(t_img, idx), fx, fy)[0]
    return val, out


_sample.defjvp(_sample_jvp, symbolic_zeros=True)


def bilinear_sample(img: Array, xy: Array) -> tuple[Array, Array]:
    """Sample an (H, W, C) image at sub-pixel points.

    Args:
        img: (H, W, C) float32 image (e.g. a level of :func:`~jvslam.flow.build_pyramid`).
        xy: (..., 2) points (x right, y down) in pixels of ``img``, pixel centres at integers.

    Returns:
        values: (..., C) bilinear interpolation (finite everywhere; clamped at the border).
        valid: (...) bool, True where the point lies inside ``[0, W-1] x [0, H-1]`` so that all
            four neighbours exist.

    Differentiable in ``img`` and ``xy`` (custom JVP, see module docstring).
    """
    return _sample(img, xy), _inside(img.shape, xy)


def bilinear_sample_grad(img: Array, xy: Array) -> tuple[Array, Array, Array, Array]:
    """Like :func:`bilinear_sample`, also returning the x and y derivatives (..., C) of the
    interpolant (the same numbers the custom JVP uses), from one gather."""
    idx, fx, fy = _corners(img.shape, jax.lax.stop_gradient(xy))
    val, gx, gy = _interp(_gather(img, idx), fx, fy)
    return val, gx, gy, _inside(img.shape, xy)


def pixel_sample(img: Array, xy: Array) -> tuple[Array, Array]:
    """Values (..., C) of an (H, W, C) image at (..., 2) points that lie on pixel centres.

    Like :func:`bilinear_sample` for integer coordinates (rounded to the nearest pixel, so
    float error in ``xy`` does not matter), from one gather; ``valid`` as there. Not
    differentiable in ``xy`` (zero derivative).
    """
    h, w, _ = img.shape
    xi = jnp.round(jax.lax.stop_gradient(xy))
    xc = jnp.clip(xi[..., 0], 0, w - 1).astype(jnp.int32)
    yc = jnp.clip(xi[..., 1], 0, h - 1).astype(jnp.int32)
    return _gather(img, yc * w + xc), _inside(img.shape, xi)
