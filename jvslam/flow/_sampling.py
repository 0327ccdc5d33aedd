"""Bilinear sub-pixel sampling of planar (3, H, W) images.

Per ``shared/PERF-NOTES.md``, one 1-D ``jnp.take`` of flat indices into a (3, H*W) array is
~10x faster on XLA:CPU than gathering rows of an (H*W, 3) array, so images stay planar.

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

_BARRIER = False  # see _interp()


def _corners(shape: tuple[int, int, int], xy: Array) -> tuple[Array, Array, Array]:
    """Flat indices (4, ...) of the 2x2 neighbours and the fractional offsets fx, fy."""
    _, h, w = shape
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
    c, h, w = img.shape
    flat = img.reshape(c, h * w)
    return jnp.take(flat, idx.reshape(-1), axis=1, mode="fill").reshape((c,) + idx.shape)


def _interp(vals: Array, fx: Array, fy: Array) -> tuple[Array, Array, Array]:
    """Value and its x, y derivatives from the 2x2 neighbours (C, 4, ...).

    With ``_BARRIER`` the outputs pass an ``optimization_barrier`` (forces one materialised
    gather instead of XLA fusing it into each consumer); measured slower overall on the
    full hierarchy (~190 vs ~290 ms on the loaded 2-core machine), so it is off.
    """
    v00, v01, v10, v11 = vals[:, 0], vals[:, 1], vals[:, 2], vals[:, 3]
    top = v00 + fx * (v01 - v00)
    bot = v10 + fx * (v11 - v10)
    val = top + fy * (bot - top)
    gx = (v01 - v00) + fy * ((v11 - v10) - (v01 - v00))
    gy = bot - top
    if _BARRIER:
        return jax.lax.optimization_barrier((val, gx, gy))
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
        out = out + gx * t_xy[..., 0] + gy * t_xy[..., 1]
    if not isinstance(t_img, SymbolicZero):
        out = out + _interp(_gather(t_img, idx), fx, fy)[0]
    return val, out


_sample.defjvp(_sample_jvp, symbolic_zeros=True)


def bilinear_sample(img: Array, xy: Array) -> tuple[Array, Array]:
    """Sample a (C, H, W) image at sub-pixel points.

    Args:
        img: (C, H, W) float32 image.
        xy: (..., 2) points (x right, y down) in pixels of ``img``, pixel centres at integers.

    Returns:
        values: (C, ...) bilinear interpolation (finite everywhere; clamped at the border).
        valid: (...) bool, True where the point lies inside ``[0, W-1] x [0, H-1]`` so that all
            four neighbours exist.

    Differentiable in ``img`` and ``xy`` (custom JVP, see module docstring).
    """
    _, h, w = img.shape
    x = xy[..., 0]
    y = xy[..., 1]
    valid = (x >= 0.0) & (x <= w - 1.0) & (y >= 0.0) & (y <= h - 1.0)
    return _sample(img, xy), valid


def bilinear_sample_grad(img: Array, xy: Array) -> tuple[Array, Array, Array, Array]:
    """Like :func:`bilinear_sample`, also returning the x and y derivatives (C, ...) of the
    interpolant (the same numbers the custom JVP uses), from one gather."""
    _, h, w = img.shape
    x = xy[..., 0]
    y = xy[..., 1]
    valid = (x >= 0.0) & (x <= w - 1.0) & (y >= 0.0) & (y <= h - 1.0)
    idx, fx, fy = _corners(img.shape, jax.lax.stop_gradient(xy))
    val, gx, gy = _interp(_gather(img, idx), fx, fy)
    return val, gx, gy, valid
