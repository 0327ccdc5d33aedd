"""Float RGB images and Gaussian (binomial) pyramids.

Images inside jvslam.flow are (H, W, 3) float32 in [0, 1], pixel-interleaved like the uint8
frames they come from (no transpose; see :mod:`._sampling` for why this layout is the fast one
for XLA:CPU gathers).

Level ``l + 1`` is the binomial-blurred level ``l`` sampled at its even pixels, so pixel ``i`` of
level ``l + 1`` sits exactly on pixel ``2 i`` of level ``l`` (pixel-centre convention): a point
``x_l`` in level-``l`` pixels is ``x_0 = 2**l * x_l`` at level 0. Sizes are ``ceil(n / 2)`` per
halving (640x480 -> 320x240 -> ... -> 20x15; 584x388 -> 292x194 -> ... -> 19x13).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

#: 1-D binomial kernel [1, 4, 6, 4, 1] / 16 (sums to 1); used separably.
BINOMIAL_KERNEL = np.array([1.0, 4.0, 6.0, 4.0, 1.0], dtype=np.float32) / 16.0


def to_float_image(rgb: Array) -> Array:
    """(H, W, 3) RGB, uint8 0..255 or float 0..1 -> (H, W, 3) float32 in [0, 1]."""
    rgb = jnp.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {rgb.shape}")
    if rgb.dtype == jnp.uint8:
        return rgb.astype(jnp.float32) * np.float32(1.0 / 255.0)
    return rgb.astype(jnp.float32)


def _blur_axis(img: Array, axis: int) -> Array:
    """Binomial blur along ``axis`` with edge-replicated borders (a constant stays constant)."""
    n = img.shape[axis]
    pad = [(0, 0)] * img.ndim
    pad[axis] = (2, 2)
    p = jnp.pad(img, pad, mode="edge")
    k = BINOMIAL_KERNEL
    out = k[0] * jax.lax.slice_in_dim(p, 0, n, axis=axis)
    for i in range(1, 5):
        out = out + k[i] * jax.lax.slice_in_dim(p, i, i + n, axis=axis)
    return out


def binomial_blur(img: Array) -> Array:
    """Separable 5x5 binomial blur of an (H, W, C) image (edge-replicated borders)."""
    return _blur_axis(_blur_axis(img, 1), 0)


def down_matrix(n: int) -> np.ndarray:
    """(n, ceil(n/2)) matrix of one blur-and-decimate step along an axis of length ``n``:
    column ``j`` holds the binomial weights of samples ``2j-2 .. 2j+2`` (edge-replicated)."""
    m = (n + 1) // 2
    d = np.zeros((n, m), np.float32)
    for j in range(m):
        for k, wgt in zip(range(-2, 3), BINOMIAL_KERNEL, strict=True):
            d[min(max(2 * j + k, 0), n - 1), j] += wgt
    return d


def _down_axis(img: Array, axis: int) -> Array:
    """Binomial blur along ``axis`` evaluated at the even samples only (edge-replicated):
    five stride-2 slices of the padded array, the same numbers as :func:`down_matrix`."""
    n = img.shape[axis]
    m = (n + 1) // 2
    pad = [(0, 0)] * img.ndim
    pad[axis] = (2, 2)
    p = jnp.pad(img, pad, mode="edge")

    def tap(i: int) -> Array:
        return jax.lax.slice_in_dim(p, i, i + 2 * (m - 1) + 1, stride=2, axis=axis)

    k = BINOMIAL_KERNEL
    return k[0] * (tap(0) + tap(4)) + k[1] * (tap(1) + tap(3)) + k[2] * tap(2)


def pyr_down(img: Array) -> Array:
    """One pyramid halving of an (H, W, C) image: binomial blur, keep even rows/columns.

    Computed as stride-2 five-tap stencils along y then x (blur only at the kept samples;
    equal to the banded-matrix form ``down_matrix(h).T @ img @ down_matrix(w)`` to float
    rounding). Measured 1.5 ms vs 8.4 ms for the matrix products for a 6-level 640x480
    pyramid on the 2-core machine, at the same compile time (~0.6 s).
    """
    return _down_axis(_down_axis(img, 0), 1)


def build_pyramid(img: Array, n_levels: int) -> tuple[Array, ...]:
    """Gaussian pyramid of an (H, W, 3) image; level 0 is the input as float32.

    Args:
        img: (H, W, 3) RGB, uint8 or float32 in [0, 1] (see :func:`to_float_image`).
        n_levels: number of levels (>= 1).

    Returns:
        ``n_levels`` float32 arrays, level ``l`` of shape (ceil(H / 2**l), ceil(W / 2**l), 3).
    """
    if n_levels < 1:
        raise ValueError("n_levels must be >= 1")
    levels = [to_float_image(img)]
    for _ in range(n_levels - 1):
        levels.append(pyr_down(levels[-1]))
    return tuple(levels)


def pyramid_shapes(hw: tuple[int, int], n_levels: int) -> tuple[tuple[int, int], ...]:
    """(H, W) of each pyramid level for a level-0 size ``hw``."""
    h, w = hw
    out = []
    for _ in range(n_levels):
        out.append((h, w))
        h, w = (h + 1) // 2, (w + 1) // 2
    return tuple(out)
