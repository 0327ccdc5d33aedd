"""Active search of stored landmark patches: ZNCC template matching inside the search ellipse.

Each landmark keeps the RGB patch of the frame it was first seen in, at full resolution and at
half resolution (2x2 box mean). Given a predicted pixel and its 2x2 innovation covariance S,
the patch is matched by zero-mean normalised cross-correlation (per-channel means, RGB) at
every integer offset inside the ``n_sigma`` ellipse ``d^T S^-1 d <= n_sigma^2`` (box clipped to
``radius`` px): a coarse search at half resolution when the ellipse is larger than 6 px, then
a +-2 px search at full resolution and a parabola fit for the sub-pixel peak (MonoSLAM /
RT-SLAM active search).

The matching runs on the host (``cv2.matchTemplate``, TM_CCOEFF_NORMED) through
``jax.pure_callback`` from inside the jitted scan: on this 2-core CPU XLA's gathers or grouped
convolutions for 64 patches of 11x11x3 over +-8 px took ~10x OpenCV's time (same run). The
callback is a pure function of its inputs (deterministic), so the scan stays a pure function.
:func:`match_patches_host` is the same function for numpy inputs (tests, tools).
"""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

__all__ = [
    "match_patches",
    "match_patches_host",
    "extract_patches",
    "half_resolution",
    "half_resolution_patches",
]

_COARSE_ABOVE_PX = 6


def half_resolution(img: Array) -> Array:
    """(H, W, 3) uint8 -> (H // 2, W // 2, 3) uint8 by 2x2 box means (the coarse level).

    Level-1 pixel i covers level-0 pixels 2i, 2i+1: its centre is at level-0 x = 2 i + 0.5.
    """
    h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
    x = img[:h, :w].astype(jnp.float32).reshape(h // 2, 2, w // 2, 2, img.shape[2])
    return jnp.clip(jnp.floor(jnp.mean(x, axis=(1, 3)) + 0.5), 0, 255).astype(jnp.uint8)


def extract_patches(img: Array, centers_xy: Array, size: int) -> Array:
    """(N, size, size, C) patches of ``img`` (H, W, C) around the nearest pixel to each centre
    (clamped inside the image; callers keep centres ``size // 2`` px from the border)."""
    half = size // 2
    h, w = img.shape[0], img.shape[1]
    c = jnp.round(centers_xy).astype(jnp.int32)
    x0 = jnp.clip(c[:, 0] - half, 0, w - size)
    y0 = jnp.clip(c[:, 1] - half, 0, h - size)

    def one(x, y):
        return jax.lax.dynamic_slice(img, (y, x, jnp.int32(0)), (size, size, img.shape[2]))

    return jax.vmap(one)(x0, y0)


def _half_np(img: np.ndarray) -> np.ndarray:
    """2x2 box means (``cv2.resize`` INTER_AREA: 0.4 ms, numpy's reshape-mean 80 ms, same
    run)."""
    h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
    src = np.ascontiguousarray(img[:h, :w])
    return cv2.resize(src, (w // 2, h // 2), interpolation=cv2.INTER_AREA)


def half_resolution_patches(img: Array, centers_xy: Array, size: int) -> Array:
    """(N, size, size, C) half-resolution patches around level-0 centres: the (2 size)^2
    full-resolution window averaged 2x2 (the same pixels as :func:`half_resolution` for a
    window on the even grid), without halving the whole frame."""
    half = size // 2
    h1, w1 = img.shape[0] // 2, img.shape[1] // 2
    c1 = jnp.round((centers_xy - 0.5) / 2.0).astype(jnp.int32)  # level-1 pixel
    x0 = 2 * jnp.clip(c1[:, 0] - half, 0, w1 - size)
    y0 = 2 * jnp.clip(c1[:, 1] - half, 0, h1 - size)

    def one(x, y):
        return jax.lax.dynamic_slice(img, (y, x, jnp.int32(0)), (2 * size, 2 * size, img.shape[2]))

    big = jax.vmap(one)(x0, y0)
    x = big.astype(jnp.float32).reshape(big.shape[0], size, 2, size, 2, big.shape[-1])
    return jnp.clip(jnp.floor(jnp.mean(x, axis=(2, 4)) + 0.5), 0, 255).astype(jnp.uint8)


def _search(img, patch, center, rx, ry, Sinv, n_sigma2, scale, pred):
    """ZNCC map of ``patch`` around integer ``center`` (x, y) of ``img`` (+-rx, +-ry) with the
    offsets outside the ellipse masked; returns (best integer xy, score, 3x3 neighbourhood)."""
    ph, pw = patch.shape[0], patch.shape[1]
    hh, hw = ph // 2, pw // 2
    H, W = img.shape[0], img.shape[1]
    cx, cy = int(center[0]), int(center[1])
    x0, x1 = max(cx - rx - hw, 0), min(cx + rx + hw + 1, W)
    y0, y1 = max(cy - ry - hh, 0), min(cy + ry + hh + 1, H)
    if x1 - x0 < pw or y1 - y0 < ph:
        return None
    res = cv2.matchTemplate(img[y0:y1, x0:x1], patch, cv2.TM_CCOEFF_NORMED)
    res = np.where(np.isfinite(res), res, -1.0)
    ys = y0 + hh + np.arange(res.shape[0])
    xs = x0 + hw + np.arange(res.shape[1])
    # offsets in level-0 px from the prediction (level-1 pixel centres sit at 2 i + 0.5)
    dx = ((xs * scale + (0.5 if scale == 2 else 0.0)) - pred[0])[None, :]
    dy = ((ys * scale + (0.5 if scale == 2 else 0.0)) - pred[1])[:, None]
    slack = 1.0 if scale == 2 else 0.0  # coarse quantisation
    d2 = Sinv[0, 0] * dx * dx + 2 * Sinv[0, 1] * dx * dy + Sinv[1, 1] * dy * dy
    lim = n_sigma2 + slack * (Sinv[0, 0] + Sinv[1, 1])
    res = np.where(d2 <= lim, res, -1.0)
    k = int(np.argmax(res))
    iy, ix = divmod(k, res.shape[1])
    return xs[ix], ys[iy], float(res[iy, ix]), res, ix, iy


def _parabola(a: float, b: float, c: float) -> float:
    den = a - 2.0 * b + c
    if den >= 0.0 or not np.isfinite(den):
        return 0.0
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))


def match_patches_host(
    frame: np.ndarray,
    patch0: np.ndarray,
    patch1: np.ndarray,
    pred: np.ndarray,
    S: np.ndarray,
    active: np.ndarray,
    n_sigma: float = 3.0,
    radius: int = 24,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match N stored patches in ``frame`` (H, W, 3) uint8 (numpy version).

    Args:
        patch0, patch1: (N, p, p, 3) uint8 patches at full and half resolution.
        pred: (N, 2) predicted pixels (level 0); S: (N, 2, 2) innovation covariances (px^2).
        active: (N,) bool, which to search.

    Returns:
        ``(xy (N, 2) float64, score (N,) ZNCC in [-1, 1] (-1 = not searched / nothing in the
        region), searched (N,) bool)``.
    """
    frame = np.ascontiguousarray(frame)
    n = pred.shape[0]
    xy = np.array(pred, np.float64, copy=True)
    score = np.full(n, -1.0)
    searched = np.zeros(n, bool)
    if not np.any(active):
        return xy, score, searched
    f1 = None
    n2 = float(n_sigma) ** 2
    for k in np.flatnonzero(active):
        Sk = np.asarray(S[k], np.float64)
        if not (np.all(np.isfinite(Sk)) and np.all(np.isfinite(pred[k]))):
            continue
        det = Sk[0, 0] * Sk[1, 1] - Sk[0, 1] ** 2
        if det <= 0:
            continue
        Sinv = np.array([[Sk[1, 1], -Sk[0, 1]], [-Sk[0, 1], Sk[0, 0]]]) / det
        ex = min(int(np.ceil(n_sigma * np.sqrt(Sk[0, 0]))), radius)
        ey = min(int(np.ceil(n_sigma * np.sqrt(Sk[1, 1]))), radius)
        searched[k] = True
        p = pred[k]
        if max(ex, ey) > _COARSE_ABOVE_PX:
            if f1 is None:
                f1 = _half_np(frame)
            c1 = np.round((p - 0.5) / 2.0).astype(int)
            r = _search(
                f1, patch1[k], c1, ex // 2 + 1, ey // 2 + 1, Sinv, n2, 2, p
            )
            if r is None or r[2] < 0.3:
                continue
            c0 = np.array([2 * r[0] + 0.5, 2 * r[1] + 0.5])
            c0 = np.round(c0).astype(int)
            rx = ry = 2
        else:
            c0 = np.round(p).astype(int)
            rx, ry = max(ex, 2), max(ey, 2)
        r = _search(frame, patch0[k], c0, rx, ry, Sinv, n2, 1, p)
        if r is None:
            continue
        bx, by, s, res, ix, iy = r
        sx = sy = 0.0
        if 0 < ix < res.shape[1] - 1 and res[iy, ix - 1] > -1 and res[iy, ix + 1] > -1:
            sx = _parabola(res[iy, ix - 1], res[iy, ix], res[iy, ix + 1])
        if 0 < iy < res.shape[0] - 1 and res[iy - 1, ix] > -1 and res[iy + 1, ix] > -1:
            sy = _parabola(res[iy - 1, ix], res[iy, ix], res[iy + 1, ix])
        xy[k] = (bx + sx, by + sy)
        score[k] = s
    return xy, score, searched


def match_patches(
    frame: Array,
    patch0: Array,
    patch1: Array,
    pred: Array,
    S: Array,
    active: Array,
    n_sigma: float = 3.0,
    radius: int = 24,
) -> tuple[Array, Array, Array]:
    """:func:`match_patches_host` callable under jit (``jax.pure_callback``); same outputs,
    in the dtype of ``pred``."""
    n = pred.shape[0]
    dt = pred.dtype

    def cb(f, a, b, p, s, m):
        nt = cv2.getNumThreads()
        cv2.setNumThreads(1)  # tiny images: OpenCV's thread pool only adds overhead
        try:
            xy, sc, se = match_patches_host(
                np.asarray(f), np.asarray(a), np.asarray(b), np.asarray(p, np.float64),
                np.asarray(s, np.float64), np.asarray(m), n_sigma, radius,
            )
        finally:
            cv2.setNumThreads(nt)
        # float32 out: the callback thread may not see the caller's x64 setting
        return xy.astype(np.float32), sc.astype(np.float32), se

    shapes = (
        jax.ShapeDtypeStruct((n, 2), jnp.float32),
        jax.ShapeDtypeStruct((n,), jnp.float32),
        jax.ShapeDtypeStruct((n,), jnp.bool_),
    )
    xy, sc, se = jax.pure_callback(cb, shapes, frame, patch0, patch1, pred, S, active)
    return xy.astype(dt), sc.astype(dt), se
