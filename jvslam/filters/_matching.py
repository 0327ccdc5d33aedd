"""Active search of stored landmark patches: ZNCC template matching inside the search ellipse.

Each landmark keeps the RGB patch of the frame it was first seen in, at full resolution and at
half resolution (2x2 box mean). Given a predicted pixel and its 2x2 innovation covariance S,
the patch is matched by zero-mean normalised cross-correlation (per-channel means, RGB) at
every integer offset inside the ``n_sigma`` ellipse ``d^T S^-1 d <= n_sigma^2`` (box clipped to
``radius`` px): a coarse search at half resolution when the ellipse is larger than 6 px, then
a +-2 px search at full resolution and a parabola fit for the sub-pixel peak (MonoSLAM /
RT-SLAM active search).

The matching runs on the host through a Python callback from inside the jitted scan
(:func:`match_patches`: jax's ``pure_callback`` lowering, without its wrapper's operand
``device_put``s): OpenCV's TM_CCOEFF_NORMED score, computed for all landmarks of a level at
once (:func:`match_patches_host`: batched GEMMs and integral images, the outputs of the
per-landmark ``cv2.matchTemplate`` loop :func:`_match_patches_loop`, 3-7x faster for 64
landmarks). The callback is a pure function of its inputs (deterministic), so the scan stays
a pure function. :func:`match_patches_xla` is the same search in XLA (no callback).
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

__all__ = [
    "match_patches",
    "match_patches_host",
    "match_patches_xla",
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


def _match_patches_loop(
    frame: np.ndarray,
    patch0: np.ndarray,
    patch1: np.ndarray,
    pred: np.ndarray,
    S: np.ndarray,
    active: np.ndarray,
    n_sigma: float = 3.0,
    radius: int = 24,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-landmark reference of :func:`match_patches_host` (one ``cv2.matchTemplate`` per
    search, ~10x slower): kept for the tests and the benchmark."""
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


# --- batched host matcher -------------------------------------------------------------------

_FLT_EPS = float(np.finfo(np.float32).eps)
_DBL_EPS = float(np.finfo(np.float64).eps)
# m n k of one GEMM at most: OpenBLAS runs larger ones on all cores, and on this loaded
# 2-core machine a 700x33x33 float32 GEMM then took 4-8 ms instead of 0.03 ms (same run)
_GEMM_MNK = 1 << 18
# cost model of one batched search (ms on this machine at load ~3, fitted to groups of 5..64
# searches at R = 2..13): _GROUP_MS per group + _ELEM_MS per element of its (K, rows, cols)
# window matrix; it chooses the block sizes (_plan_groups)
_GROUP_MS = 0.55
_ELEM_MS = 2.0e-6


def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` (``a`` (..., M, K), ``b`` (K, N) or (..., K, N)) as GEMMs of at most
    ``_GEMM_MNK`` multiply-adds each (row chunks): single-threaded BLAS whatever its setting."""
    m, k = a.shape[-2], a.shape[-1]
    n = b.shape[-1]
    step = max(1, _GEMM_MNK // max(k * n, 1))
    if m <= step:
        return np.matmul(a, b)
    out = np.empty(np.broadcast_shapes(a.shape[:-2], b.shape[:-2]) + (m, n), np.result_type(a, b))
    for s in range(0, m, step):
        np.matmul(a[..., s : s + step, :], b, out=out[..., s : s + step, :])
    return out


def _view(
    a: np.ndarray, shape: tuple[int, ...], strides: tuple[int, ...], offset: int = 0
) -> np.ndarray:
    """Read-only strided view of the C-contiguous ``a`` (bounds checked against its buffer;
    ~4x cheaper than ``as_strided``)."""
    v = np.ndarray(shape, a.dtype, buffer=a, offset=offset, strides=strides)
    v.flags.writeable = False
    return v


class _Templates(NamedTuple):
    """Per-template terms of OpenCV's TM_CCOEFF_NORMED (``cv2.meanStdDev``, float64)."""

    tz: np.ndarray  # (K, ph, pw C) float32: the template minus its per-channel means
    tnorm: np.ndarray  # (K,) sqrt(sum_c var_c) sqrt(ph pw)
    const: np.ndarray  # (K,) bool: no variance (OpenCV then scores 1 everywhere)


def _templates(tmpl: np.ndarray) -> _Templates:
    """:class:`_Templates` of (K, ph, pw, C) uint8 patches."""
    k, ph, pw, c = tmpl.shape
    area = ph * pw
    inv_area = 1.0 / area
    t = tmpl.reshape(k, area, c).astype(np.float64)
    ones = np.ones(area)
    mean = (ones @ t) * inv_area  # (K, C)
    sd = np.sqrt(np.maximum((ones @ (t * t)) * inv_area - mean * mean, 0.0))
    tn2 = sd[:, 0] * sd[:, 0]
    for ch in range(1, c):
        tn2 = tn2 + sd[:, ch] * sd[:, ch]
    tz = (t - mean[:, None, :]).astype(np.float32).reshape(k, ph, pw * c)
    return _Templates(tz, np.sqrt(tn2) / np.sqrt(inv_area), tn2 < _DBL_EPS)


def _zncc_batch(blocks: np.ndarray, tpl: _Templates, pw: int) -> np.ndarray:
    """``cv2.matchTemplate(block, tmpl, TM_CCOEFF_NORMED)`` of K pairs at once: ``blocks``
    (K, nby, nbx, C) uint8 and templates ``tpl`` (:func:`_templates` of (K, ph, pw, C)) ->
    (K, nby - ph + 1, nbx - pw + 1) float32, with OpenCV's formula and rules (per-channel
    means, one norm over the channels; a window without variance scores 0, a constant
    template 1; ``|num| / den`` in [1, 1.1) saturates to +-1, beyond scores 0). Window sums
    (``cv2.integral2`` of the blocks stacked into one image) and template terms are exact;
    the correlation is a float32 GEMM of the zero-mean template (OpenCV: a float32 DFT), so
    scores agree with OpenCV's to ~1e-5."""
    k, nby, nbx, c = blocks.shape
    ph = tpl.tz.shape[1]
    ny, nx = nby - ph + 1, nbx - pw + 1
    inv_area = 1.0 / (ph * pw)
    # numerator: x-windows of every block row (K, nby, nx, pw C) times the template rows
    # (K, pw C, ph) -> R[y', x, i]; the correlation at (y, x) is sum_i R[y + i, x, i]
    b = blocks.reshape(k, nby, nbx * c)
    s = b.strides
    win = _view(b, (k, nby, nx, pw * c), (s[0], s[1], c * s[2], s[2]))
    r = _matmul(win.astype(np.float32).reshape(k, nby * nx, pw * c), tpl.tz.transpose(0, 2, 1))
    r = np.ascontiguousarray(r).reshape(k, nby, nx, ph)
    s = r.strides
    num = _view(r, (k, ny, nx, ph), (s[0], s[1], s[2], s[1] + s[3]))
    num = num.sum(axis=-1)
    # window sums of the values (per channel) and of the squares (over the channels):
    # integral images of the blocks stacked into one image, differences inside each block
    isum, isq = cv2.integral2(blocks.reshape(k * nby, nbx, c), sdepth=cv2.CV_32S,
                              sqdepth=cv2.CV_64F)  # fmt: skip
    isq = isq.reshape(isq.shape[0], -1, c)
    isq = isq[..., 0] + isq[..., 1] + isq[..., 2] if c == 3 else isq.sum(axis=-1)
    box = []
    for a, w in ((isum.reshape(isum.shape[0], -1), c), (isq, 1)):
        rs, es = a.strides
        top = _view(a, (k, ny, a.shape[1]), (nby * rs, rs, es))
        bot = _view(a, (k, ny, a.shape[1]), (nby * rs, rs, es), ph * rs)
        d = bot - top
        box.append(d[:, :, pw * w :] - d[:, :, : nx * w])
    ws = box[0].reshape(k, ny, nx, c).astype(np.float64)
    wsum2 = box[1]
    wmean2 = ws[..., 0] * ws[..., 0]
    for ch in range(1, c):
        wmean2 += ws[..., ch] * ws[..., ch]
    diff2 = wsum2 - wmean2 * inv_area
    np.maximum(diff2, 0.0, out=diff2)
    den = np.sqrt(diff2)
    den *= tpl.tnorm[:, None, None]
    if diff2.min() <= 0.5:  # "avoid rounding errors": no variance, score 0
        den[diff2 <= np.minimum(0.5, 10 * _FLT_EPS * wsum2)] = 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        q = num / den
    if not np.abs(q).max() < 1.0:  # some |num| >= den (den = 0 included: NaN, inf)
        bad = ~(np.abs(q) < 1.0)
        nb_, db_ = num[bad], den[bad]
        q[bad] = np.where(np.abs(nb_) < db_ * 1.1, np.sign(nb_), 0.0)
    out = q.astype(np.float32)
    if tpl.const.any():
        out[tpl.const] = 1.0
    return out


class _Hits(NamedTuple):
    bxy: np.ndarray  # (K, 2) best window centre, level px
    score: np.ndarray  # (K,) float32 (-1: none inside the ellipse)
    found: np.ndarray  # (K,) bool: some offset was searchable (else the loop's ``None``)
    sub: np.ndarray  # (K, 2) sub-pixel offsets (parabolas; 0 unless ``subpixel``)


def _search_batch(
    img: np.ndarray,
    tpl: _Templates,
    cxy: np.ndarray,
    rxy: np.ndarray,
    sinv: np.ndarray,
    lim: np.ndarray,
    scale: int,
    pxy: np.ndarray,
    R: int,
    subpixel: bool,
    level: bool = True,
) -> _Hits:
    """:func:`_search` (and the loop's parabolas) of K patches at once: integer centres
    ``cxy`` and half-sizes ``rxy`` (K, 2) (x, y; level px), ``sinv`` (K, 3) the entries 00, 01,
    11 of S^-1, ``pxy`` (K, 2) the level-0 predictions. Blocks of ``2 R + 1`` offsets (``R >=
    rxy``) are cut from ``img`` with their origins clipped inside the image (they still hold
    every window of the loop's clipped box). ``scale == 2`` with ``level=False``: ``img`` is
    the level-0 frame and only the blocks are halved (cheaper than the frame for few blocks)."""
    k, p = tpl.tz.shape[0], tpl.tz.shape[1]
    hp = p // 2
    n = 2 * R + 1 + (1 - p % 2)  # even patches: one more offset (the loop's box)
    nb = n + p - 1
    f = 2 if scale == 2 and not level else 1  # img is level 0, the blocks are halved here
    hl, wl = img.shape[0] // f, img.shape[1] // f
    if hl < nb or wl < nb:
        if f == 2:
            img, f = _half_np(img), 1
        img = np.pad(img, ((0, max(nb - hl, 0)), (0, max(nb - wl, 0)), (0, 0)))
    o = np.minimum(np.maximum(cxy - (R + hp), 0), (img.shape[1] // f - nb, img.shape[0] // f - nb))
    s0, s1, s2 = img.strides
    c = img.shape[2]
    shape = (img.shape[0] - f * nb + 1, img.shape[1] - f * nb + 1, f * nb, f * nb, c)
    blocks = _view(img, shape, (s0, s1, s0, s1, s2))[f * o[:, 1], f * o[:, 0]]
    if f == 2:  # 2x2 means of the level-0 blocks: the pixels of _half_np (INTER_AREA)
        mosaic = blocks.reshape(k * 2 * nb, 2 * nb, c)
        blocks = cv2.resize(mosaic, (nb, k * nb), interpolation=cv2.INTER_AREA)
        blocks = blocks.reshape(k, nb, nb, c)
    sc = _zncc_batch(blocks, tpl, p)
    # searchable window centres: those of the loop's clipped box
    lo = np.maximum(cxy - (rxy + hp), 0) + hp
    hi = np.minimum(cxy + (rxy + (hp + 1)), (wl, hl)) - (p - hp)
    cen = o[:, :, None] + (hp + np.arange(n))  # (K, 2, n) window centres
    ok = (cen >= lo[:, :, None]) & (cen <= hi[:, :, None])
    d = (cen * scale + (0.5 if scale == 2 else 0.0)) - pxy[:, :, None]
    dx, dy = d[:, 0, None, :], d[:, 1, :, None]
    s00, s01, s11 = (sinv[:, i, None, None] for i in range(3))
    d2 = s00 * dx * dx + 2 * s01 * dx * dy + s11 * dy * dy
    # the map in a frame of -2 (outside the box), -1 outside the ellipse; the first maximum in
    # row-major order is the loop's (same order on the box)
    res = np.empty((k, n + 2, n + 2), np.float32)
    res.fill(-2.0)
    inner = res[:, 1:-1, 1:-1]
    box = ok[:, 1, :, None] & ok[:, 0, None, :]
    np.copyto(inner, np.float32(-1.0), where=box)
    np.copyto(inner, sc, where=box & (d2 <= lim[:, None, None]))
    flat = res.reshape(k, -1)
    j = np.argmax(flat, axis=1)
    iy, ix = np.divmod(j, n + 2)
    bxy = o + (np.array([ix, iy]).T + (hp - 1))  # window centres (the frame offsets by 1)
    kk = np.arange(k)[:, None]
    found = (lo <= hi).all(axis=1)
    if not subpixel:
        return _Hits(bxy, flat[kk[:, 0], j], found, np.zeros((k, 2)))
    nbr = flat[kk, j[:, None] + np.array([0, -1, -(n + 2), 1, n + 2])]  # best, l, u, r, d
    sub = _parabola_batch(nbr[:, 1:3], nbr[:, :1], nbr[:, 3:])  # (K, 2): x, y
    return _Hits(bxy, nbr[:, 0], found, sub)


def _parabola_batch(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """:func:`_parabola` of float32 arrays (float32 arithmetic, as the loop's numpy scalars),
    0 where a neighbour is not searchable (<= -1). The map holds finite values only."""
    den = a - 2.0 * b + c
    ok = (den < 0.0) & (a > -1) & (c > -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.clip(0.5 * (a - c) / np.where(ok, den, np.float32(-1.0)), -0.5, 0.5)
    return np.where(ok, v, np.float32(0.0)).astype(np.float64)


def _plan_groups(need: np.ndarray, p: int) -> list[tuple[int, np.ndarray]]:
    """Split searches of half-sizes ``need`` (K,) into groups ``(R, members)`` sharing a block
    of ``2 R + 1`` offsets (``R`` = the group's largest need): the contiguous partition of the
    sorted sizes with the least modelled cost (per group a fixed cost plus one per element
    of its window matrix; ~10 sizes, exact by dynamic programming)."""
    counts = np.bincount(need)
    sizes = np.flatnonzero(counts).tolist()
    cum = np.concatenate([[0], np.cumsum(counts[sizes])]).tolist()
    m = len(sizes)
    best = [0.0] + [np.inf] * m
    cut = [0] * (m + 1)
    for j in range(1, m + 1):
        r = sizes[j - 1]
        per = _ELEM_MS * (2 * r + p) * (2 * r + 1) * 3 * p
        for i in range(j):
            v = best[i] + _GROUP_MS + per * (cum[j] - cum[i])
            if v < best[j]:
                best[j], cut[j] = v, i
    if m == 1:
        return [(sizes[0], np.arange(len(need)))]
    groups, j = [], m
    while j > 0:
        i = cut[j]
        sel = (need >= sizes[i]) & (need <= sizes[j - 1])
        groups.append((sizes[j - 1], np.flatnonzero(sel)))
        j = i
    return groups[::-1]


@np.errstate(all="ignore")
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

    All searches of a level run at once (blocks of a few sizes, ZNCC maps by batched GEMMs,
    :func:`_zncc_batch`): the outputs of the per-landmark ``cv2.matchTemplate`` loop
    (:func:`_match_patches_loop`; scores to ~1e-5, OpenCV's correlation being float32), 3-7x
    faster for 64 landmarks (``experiments/bench_slam_matching.py``). An ``S`` that is not
    positive definite is not searched (the loop fails on it)."""
    frame = np.ascontiguousarray(frame)
    n = pred.shape[0]
    xy = np.array(pred, np.float64, copy=True)
    score = np.full(n, -1.0)
    searched = np.zeros(n, bool)
    S = np.asarray(S, np.float64)
    h, w = frame.shape[0], frame.shape[1]
    ps = patch0.shape[1]
    if patch0.shape[2] != ps or patch1.shape[1:3] != patch0.shape[1:3]:
        raise ValueError(f"square patches of one size expected, got {patch0.shape[1:3]} and "
                         f"{patch1.shape[1:3]}")  # fmt: skip
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    det = a * c - b**2
    ok = np.asarray(active, bool) & np.all(np.isfinite(S), axis=(1, 2))
    ok &= np.all(np.isfinite(xy), axis=1) & (det > 0) & (a > 0) & (c > 0)
    idx = np.flatnonzero(ok)
    searched[idx] = True
    if idx.size == 0:
        return xy, score, searched
    a, b, c, det, p = a[idx], b[idx], c[idx], det[idx], xy[idx]
    sinv = np.stack([c / det, -b / det, a / det], 1)  # S^-1 00, 01, 11
    n2 = float(n_sigma) ** 2
    exy = np.minimum(np.ceil(n_sigma * np.sqrt(np.stack([a, c], 1))), radius).astype(np.int64)
    far = 4.0 * (abs(radius) + w + h + ps)  # far predictions: nothing there to match
    pc = np.clip(p, -far, far)
    coarse = np.max(exy, axis=1) > _COARSE_ABOVE_PX
    c0 = np.round(pc).astype(np.int64)
    rxy = np.maximum(exy, 2)
    fine = ~coarse
    ci = np.flatnonzero(coarse)
    if ci.size:
        t1 = _templates(patch1[idx[ci]])
        c1 = np.round((pc[ci] - 0.5) / 2.0).astype(np.int64)
        rxy1 = exy[ci] // 2 + 1
        lim1 = n2 + 1.0 * (sinv[ci, 0] + sinv[ci, 2])
        groups = _plan_groups(np.max(rxy1, axis=1), ps)
        # half resolution: of the whole frame, or of the level-0 blocks when they are smaller
        px_blocks = sum(len(g) * (2 * (2 * R + ps)) ** 2 for R, g in groups)
        level = px_blocks > 0.6 * h * w
        f1 = _half_np(frame) if level else frame
        for R, g in groups:
            k = ci[g]
            hit = _search_batch(f1, _Templates(*(v[g] for v in t1)), c1[g], rxy1[g], sinv[k],
                                lim1[g], 2, p[k], R, False, level)  # fmt: skip
            c0[k] = np.round(2 * hit.bxy + 0.5).astype(np.int64)
            fine[k] = hit.found & (hit.score >= 0.3)
        rxy[ci] = 2
    fi = np.flatnonzero(fine)
    if fi.size == 0:
        return xy, score, searched
    t0 = _templates(patch0[idx[fi]])
    lim0 = n2 + 0.0 * (sinv[:, 0] + sinv[:, 2])
    for R, g in _plan_groups(np.max(rxy[fi], axis=1), ps):
        k = fi[g]
        hit = _search_batch(frame, _Templates(*(v[g] for v in t0)), c0[k], rxy[k], sinv[k],
                            lim0[k], 1, p[k], R, True)  # fmt: skip
        f = hit.found
        out = idx[k[f]]
        xy[out] = hit.bxy[f] + hit.sub[f]
        score[out] = hit.score[f]
    return xy, score, searched


def _host_cb(
    n_sigma: float, radius: int, f: np.ndarray, ab: np.ndarray, q: np.ndarray
) -> np.ndarray:
    """The host side of :func:`match_patches`: (N, 4) float32 [x, y, score, searched]."""
    q = np.asarray(q, np.float64)
    ab = np.asarray(ab)
    nt = cv2.getNumThreads()
    cv2.setNumThreads(1)  # tiny images: OpenCV's thread pool only adds overhead
    try:
        xy, sc, se = match_patches_host(
            np.asarray(f), ab[:, 0], ab[:, 1], q[:, 0:2], q[:, 2:6].reshape(-1, 2, 2),
            q[:, 6] > 0.5, n_sigma, radius,
        )
    finally:
        cv2.setNumThreads(nt)
    # float32 out: the callback thread may not see the caller's x64 setting
    out = np.empty((q.shape[0], 4), np.float32)
    out[:, 0:2] = xy
    out[:, 2] = sc
    out[:, 3] = se
    return out


def _host_match_abstract(f, ab, q, *, n_sigma, radius):  # noqa: ANN001, ANN202
    return jax.core.ShapedArray((q.shape[0], 4), jnp.float32)


def _host_match_lowering(ctx, f, ab, q, *, n_sigma, radius):  # noqa: ANN001, ANN202
    def cb(*args):  # noqa: ANN002, ANN202
        return (_host_cb(n_sigma, radius, *args),)

    res, _, _ = _emit_python_callback(
        ctx, cb, None, [f, ab, q], ctx.avals_in, ctx.avals_out, has_side_effect=False,
        returns_token=False,
    )
    return res


def _host_match_batch(args, dims, *, n_sigma, radius):  # noqa: ANN001, ANN202
    """vmap: one host call per batch element (``lax.map``, as ``vmap_method="sequential"``)."""
    moved = [None if d is None else jnp.moveaxis(a, d, 0) for a, d in zip(args, dims, strict=True)]

    def one(xs):  # noqa: ANN001, ANN202
        it = iter(xs)
        full = [a if m is None else next(it) for a, m in zip(args, moved, strict=True)]
        return _host_match_p.bind(*full, n_sigma=n_sigma, radius=radius)

    return jax.lax.map(one, [m for m in moved if m is not None]), 0


try:  # jax's own callback lowering, without pure_callback's wrapper (see match_patches)
    from jax._src.callback import emit_python_callback as _emit_python_callback
    from jax._src.interpreters import batching as _batching
    from jax._src.interpreters import mlir as _mlir
    from jax.extend.core import Primitive as _Primitive

    _host_match_p = _Primitive("jvslam_match_patches_host")
    _host_match_p.def_impl(
        lambda f, ab, q, *, n_sigma, radius: jnp.asarray(
            _host_cb(n_sigma, radius, np.asarray(f), np.asarray(ab), np.asarray(q))
        )
    )
    _host_match_p.def_abstract_eval(_host_match_abstract)
    # not cacheable: the lowering registers the Python callback with the module (as
    # pure_callback's)
    _mlir.register_lowering(_host_match_p, _host_match_lowering, cacheable=False)
    _batching.primitive_batchers[_host_match_p] = _host_match_batch
except ImportError:  # pragma: no cover - other jax versions: the public pure_callback
    _host_match_p = None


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
    """:func:`match_patches_host` callable under jit (a host callback); same outputs, in the
    dtype of ``pred``.

    The callback is jax's own Python-callback lowering (the one ``jax.pure_callback`` uses)
    behind a primitive that hands the host the operands as numpy arrays:
    ``jax.pure_callback`` first ``device_put``s them back onto the CPU device and converts
    its results, ~0.3 ms per call (0.47 -> 0.15 ms for a trivial callback taking a 640x480
    frame in a scan, same process). Like ``pure_callback``: pure (deterministic), dropped
    when its result is unused, vmapped as one host call per batch element, no JVP rule
    (inputs without tangents pass, as ``stop_gradient``ed ones under ``jax.jvp``)."""
    n = pred.shape[0]
    dt = pred.dtype
    # few operands and one result: each costs a host conversion in the callback (packing
    # saved ~0.15 ms per call); the values are unchanged (bool <-> 0 / 1 exactly)
    qt = jnp.result_type(pred.dtype, S.dtype)
    q = jnp.concatenate(
        [pred.astype(qt), S.reshape(n, 4).astype(qt), active.reshape(n, 1).astype(qt)], 1
    )
    ab = jnp.stack([patch0, patch1], 1)
    if _host_match_p is not None:
        r = _host_match_p.bind(frame, ab, q, n_sigma=float(n_sigma), radius=int(radius))
    else:  # pragma: no cover
        r = jax.pure_callback(
            lambda f, ab_, q_: _host_cb(float(n_sigma), int(radius), np.asarray(f),
                                        np.asarray(ab_), np.asarray(q_)),
            jax.ShapeDtypeStruct((n, 4), jnp.float32), frame, ab, q, vmap_method="sequential",
        )  # fmt: skip
    return r[:, 0:2].astype(dt), r[:, 2].astype(dt), r[:, 3] > 0.5


# --- in-scan matcher (XLA) ----------------------------------------------------------------


def _fft_size(n: int) -> int:
    """Smallest 2^a 3^b 5^c >= n (fast FFT lengths)."""
    m = n
    while True:
        k = m
        for f in (2, 3, 5):
            while k % f == 0:
                k //= f
        if k == 1:
            return m
        m += 1


def _band(nb: int, p: int) -> np.ndarray:
    """(nb - p + 1, nb) float32 band of ones: ``A @ x`` sums every p consecutive rows."""
    d = np.arange(nb)[None, :] - np.arange(nb - p + 1)[:, None]
    return ((d >= 0) & (d < p)).astype(np.float32)


def _zncc_blocks(blocks: Array, tmpl: Array) -> Array:
    """TM_CCOEFF_NORMED of ``tmpl`` (K, p, p, 3) at every offset of ``blocks`` (K, nb, nb, 3)
    -> (K, n, n), n = nb - p + 1 (per-channel means, one norm over the channels, as
    ``cv2.matchTemplate``). The correlation is a batched FFT product, the window sums two
    products with a band of ones (~5x faster than sums of shifted slices on XLA:CPU, same
    run); windows or templates without variance score 0."""
    nb, p = blocks.shape[1], tmpl.shape[1]
    n = nb - p + 1
    b = jnp.moveaxis(blocks, -1, 1)  # (K, 3, nb, nb)
    t = jnp.moveaxis(tmpl, -1, 1)
    b = b - jnp.mean(b, axis=(2, 3), keepdims=True)  # float32 range
    t = t - jnp.mean(t, axis=(2, 3), keepdims=True)
    tn2 = jnp.sum(t * t, axis=(1, 2, 3))
    f = _fft_size(nb)
    bf = jnp.fft.rfft2(b, s=(f, f))
    tf = jnp.fft.rfft2(t, s=(f, f))
    num = jnp.fft.irfft2(jnp.sum(bf * jnp.conj(tf), axis=1), s=(f, f))[:, :n, :n]
    a = jnp.asarray(_band(nb, p))
    q = jnp.concatenate([b, jnp.sum(b * b, axis=1, keepdims=True)], axis=1)
    ws = jnp.einsum("ij,kcjl,ml->kcim", a, q, a)  # (K, 4, n, n) window sums
    wvar = ws[:, 3] - jnp.sum(ws[:, :3] ** 2, axis=1) / float(p * p)
    den2 = tn2[:, None, None] * wvar
    ok = (wvar > 0.5) & (tn2[:, None, None] > 0.5)  # integer images: a real variance is >= ~1
    score = num * jax.lax.rsqrt(jnp.where(ok, den2, 1.0))
    return jnp.where(ok, jnp.clip(score, -1.0, 1.0), 0.0)


def _blocks(frame: Array, x0: Array, y0: Array, nb: int, scale: int) -> Array:
    """(K, nb, nb, 3) float32 blocks at level-``scale`` origins (x0, y0) (level px): slices of
    the frame, or for ``scale == 2`` 2x2 box means of (2 nb)^2 slices (the pixels of
    :func:`half_resolution`)."""
    s = nb * scale

    def one(x, y):
        return jax.lax.dynamic_slice(frame, (scale * y, scale * x, jnp.int32(0)), (s, s, 3))

    b = jax.vmap(one)(x0, y0).astype(jnp.float32)
    if scale == 2:  # strided slices: a reshape-mean costs ~3x more on XLA:CPU
        q = b[:, 0::2, 0::2] + b[:, 1::2, 0::2] + b[:, 0::2, 1::2] + b[:, 1::2, 1::2]
        b = jnp.floor(0.25 * q + 0.5)
    return b


def _search_xla(frame, patch, center, rx, ry, R, Sinv, lim, scale, pred):  # noqa: ANN001, ANN202
    """Batched :func:`_search`: ZNCC of ``patch`` (K, p, p, 3) within +-``rx``/``ry`` (K,) of
    integer ``center`` (K, 2) (level px), static half-size ``R >= max(rx, ry)``, masked to the
    box, the frame and the ellipse. Returns (best x, best y (level px), score (-1 when
    nothing was searchable), 3x3 neighbourhood of the best (K, 3, 3), -1 outside)."""
    p = patch.shape[1]
    hw = p // 2
    nb, n = 2 * R + p, 2 * R + 1
    hl, wl = frame.shape[0] // scale, frame.shape[1] // scale
    if hl < nb or wl < nb:
        raise ValueError(f"frame {frame.shape[1]}x{frame.shape[0]} is smaller than a search "
                         f"block of {nb * scale} px")  # fmt: skip
    x0 = jnp.clip(center[:, 0] - R - hw, 0, wl - nb)
    y0 = jnp.clip(center[:, 1] - R - hw, 0, hl - nb)
    res = _zncc_blocks(_blocks(frame, x0, y0, nb, scale), patch.astype(jnp.float32))
    ar = jnp.arange(n, dtype=jnp.int32)
    xs = x0[:, None] + hw + ar  # (K, n) window centres, level px
    ys = y0[:, None] + hw + ar
    box = (jnp.abs(ys - center[:, 1:2]) <= ry[:, None])[:, :, None] & (
        jnp.abs(xs - center[:, 0:1]) <= rx[:, None]
    )[:, None, :]
    dt = pred.dtype
    off = 0.5 if scale == 2 else 0.0
    dx = (xs.astype(dt) * scale + off - pred[:, 0:1])[:, None, :]
    dy = (ys.astype(dt) * scale + off - pred[:, 1:2])[:, :, None]
    s00, s01, s11 = (Sinv[:, i, j, None, None] for i, j in ((0, 0), (0, 1), (1, 1)))
    d2 = s00 * dx * dx + 2 * s01 * dx * dy + s11 * dy * dy
    valid = box & (d2 <= lim[:, None, None])
    res = jnp.where(valid, res, -1.0)
    kbest = jnp.argmax(res.reshape(res.shape[0], -1), axis=1)
    iy, ix = kbest // n, kbest % n
    pad = jnp.pad(res, ((0, 0), (1, 1), (1, 1)), constant_values=-1.0)
    nbh = jax.vmap(lambda r, y, x: jax.lax.dynamic_slice(r, (y, x), (3, 3)))(pad, iy, ix)
    best = nbh[:, 1, 1]
    best = jnp.where(jnp.any(valid, axis=(1, 2)), best, -1.0)
    bx = jnp.take_along_axis(xs, ix[:, None], 1)[:, 0]
    by = jnp.take_along_axis(ys, iy[:, None], 1)[:, 0]
    return bx, by, best, nbh


def _parabola_xla(a: Array, b: Array, c: Array) -> Array:
    """Sub-pixel peak offset of three samples (0 when not a maximum or a neighbour is -1)."""
    den = a - 2.0 * b + c
    ok = (den < 0.0) & (a > -1.0) & (c > -1.0)
    return jnp.where(ok, jnp.clip(0.5 * (a - c) / jnp.where(ok, den, -1.0), -0.5, 0.5), 0.0)


def _radius_buckets(r_max: int, sizes: tuple[int, ...]) -> tuple[int, ...]:
    return tuple(sorted({s for s in sizes if s < r_max} | {r_max}))


def _switch_radius(need: Array, buckets: tuple[int, ...], fn, skip):  # noqa: ANN001, ANN202
    """``fn(R)`` for the smallest static bucket ``R >= need`` (``skip()`` when need <= 0)."""
    idx = jnp.int32(0)
    for b in buckets[:-1]:
        idx = idx + (need > b).astype(jnp.int32)
    idx = jnp.where(need > 0, idx + 1, 0)
    return jax.lax.switch(idx, [skip] + [lambda R=R: fn(R) for R in buckets])


def match_patches_xla(
    frame: Array,
    patch0: Array,
    patch1: Array,
    pred: Array,
    S: Array,
    active: Array,
    n_sigma: float = 3.0,
    radius: int = 24,
) -> tuple[Array, Array, Array]:
    """:func:`match_patches_host` in XLA (no host callback; jit/scan friendly): the same
    coarse-to-fine ZNCC search, outputs and rules, with the ZNCC maps of all patches computed
    at once (per-patch blocks cut from the frame by ``dynamic_slice``, batched FFT
    correlation). Every search uses the smallest of a few static block sizes that covers the
    largest box of its group (``lax.switch``; the coarse search in two groups: the
    ``max(8, K // 4)`` largest boxes and the others), a level is skipped when no ellipse
    needs it. Differences to the host: float32 ZNCC (scores agree to ~1e-5), a window without
    variance scores 0 (OpenCV also 0) and a constant template 0 (OpenCV 1); a landmark whose
    box holds no searchable offset keeps its prediction (score -1 on both)."""
    dt = pred.dtype
    n2 = float(n_sigma) ** 2
    h, w = frame.shape[0], frame.shape[1]
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    det = a * c - b * b
    ok = active & jnp.all(jnp.isfinite(S), axis=(1, 2)) & jnp.all(jnp.isfinite(pred), -1)
    ok = ok & (det > 0)
    safe = jnp.where(ok, det, 1.0)
    Sinv = jnp.stack([jnp.stack([c, -b], -1), jnp.stack([-b, a], -1)], -2) / safe[:, None, None]
    Sinv = jnp.where(ok[:, None, None], Sinv, jnp.eye(2, dtype=dt))
    p = jnp.where(ok[:, None], pred, 0.0)
    ex = jnp.ceil(n_sigma * jnp.sqrt(jnp.where(ok, jnp.maximum(a, 0.0), 0.0)))
    ey = jnp.ceil(n_sigma * jnp.sqrt(jnp.where(ok, jnp.maximum(c, 0.0), 0.0)))
    ex = jnp.minimum(ex, radius).astype(jnp.int32)
    ey = jnp.minimum(ey, radius).astype(jnp.int32)
    coarse = ok & (jnp.maximum(ex, ey) > _COARSE_ABOVE_PX)
    # very far predictions: keep the integer arithmetic in range (nothing there to match)
    p_cl = jnp.clip(p, -4.0 * (radius + w + h), 4.0 * (radius + w + h))
    kk = pred.shape[0]
    lim0 = jnp.full((kk,), n2, dt)

    # coarse level (half resolution)
    rx1, ry1 = ex // 2 + 1, ey // 2 + 1
    c1 = jnp.round((p_cl - 0.5) / 2.0).astype(jnp.int32)
    lim1 = n2 + 1.0 * (Sinv[:, 0, 0] + Sinv[:, 1, 1])

    # two tiers: the t largest coarse boxes, then the others, each with its own block size
    need1 = jnp.where(coarse, jnp.maximum(rx1, ry1), 0)
    t = min(kk, max(8, kk // 4))
    order = jnp.argsort(-need1)
    buckets1 = _radius_buckets(radius // 2 + 1, (4, 6, 10))
    c0c = jnp.zeros((kk, 2), jnp.int32)
    s1 = jnp.full((kk,), -1.0, jnp.float32)
    for sel in (order[:t], order[t:]):
        if sel.shape[0] == 0:
            continue
        m = sel.shape[0]

        def coarse_search(R: int, sel=sel):  # noqa: ANN202
            bx, by, s, _ = _search_xla(frame, patch1[sel], c1[sel], rx1[sel], ry1[sel], R,
                                       Sinv[sel], lim1[sel], 2, p_cl[sel])  # fmt: skip
            c = jnp.stack([2 * bx + 0.5, 2 * by + 0.5], -1).astype(dt)
            return jnp.round(c).astype(jnp.int32), s

        def no_coarse(m=m):  # noqa: ANN202
            return jnp.zeros((m, 2), jnp.int32), jnp.full((m,), -1.0, jnp.float32)

        cc, ss = _switch_radius(need1[sel[0]], buckets1, coarse_search, no_coarse)
        c0c = c0c.at[sel].set(cc)
        s1 = s1.at[sel].set(ss)
    fine_ok = ok & (~coarse | (s1 >= 0.3))
    c0 = jnp.where(coarse[:, None], c0c, jnp.round(p_cl).astype(jnp.int32))
    rx = jnp.where(coarse, 2, jnp.maximum(ex, 2))
    ry = jnp.where(coarse, 2, jnp.maximum(ey, 2))

    def fine_search(R: int):  # noqa: ANN202
        bx, by, s, nbh = _search_xla(frame, patch0, c0, rx, ry, R, Sinv, lim0, 1, p_cl)
        sx = _parabola_xla(nbh[:, 1, 0], nbh[:, 1, 1], nbh[:, 1, 2])
        sy = _parabola_xla(nbh[:, 0, 1], nbh[:, 1, 1], nbh[:, 2, 1])
        return jnp.stack([bx + sx, by + sy], -1).astype(dt), s

    def no_fine():  # noqa: ANN202
        return p, jnp.full((kk,), -1.0, jnp.float32)

    need0 = jnp.max(jnp.where(fine_ok, jnp.maximum(rx, ry), 0))
    r0_max = max(_COARSE_ABOVE_PX, 2)
    xy, s0 = _switch_radius(need0, _radius_buckets(r0_max, (2,)), fine_search, no_fine)
    found = fine_ok & (s0 > -1.0)
    xy = jnp.where(found[:, None], xy, pred)
    score = jnp.where(found, s0, -1.0).astype(dt)
    return xy, score, ok
