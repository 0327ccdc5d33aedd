"""Point tracking against stored templates, with a search region bounded per point.

For the EKF's active search: a landmark's RGB patch is taken once, from the frame it was first
seen (:func:`extract_point_templates`), at every pyramid level the tracker may use, together
with its inverse-compositional Jacobian (central differences of a bordered sample, so the
tracker does no template work at all). :func:`track_point_templates` matches those patches in
a later frame from a predicted position and a search covariance (the innovation covariance,
level-0 px^2):

- the number of pyramid levels of each point is chosen from its search ellipse: with the
  n-sigma semi-major axis ``r``, level ``l >= 1`` is used only when
  ``r > FlowConfig.point_capture_px * 2**(l - 1)`` (each level doubles the capture range of the
  finer one); a level no point needs is skipped for the whole batch (``lax.cond``);
- per level, inverse-compositional Levenberg-Marquardt on the shift, with the rotation since
  the template was stored estimated alongside (first order within a round; the grid is
  rotated by the estimate once it exceeds ``point_rectify_deg``), batched over the points and
  stopping as soon as every point's step is below ``gn_tol`` (a ``while_loop``). Unrotated
  points away from the border are read as one block slice per point and iteration with the
  same bilinear weights for the whole block (as PyrLK does), not by per-pixel gathers, which
  cost ~5x more on XLA:CPU; rotated and border points use gathers;
- pyramid levels that are not given are built from the finest given one, inside the branch
  that needs them (so ``(img,)`` suffices when every ellipse is small);
- the result is gated: a match outside the n-sigma ellipse of the prediction gets
  :attr:`~jvslam._status.Status.GATED`.

Status bits (:class:`jvslam._status.Status`, int32): ``BEHIND_CAMERA`` the prediction or the
match lies outside the image (fewer than ``min_valid_fraction`` of the template compared),
``LOST`` an empty template slot, no texture (not determinable) or quality below
``point_min_quality``, ``NOT_CONVERGED`` the last proposed LM step was longer than
``gn_fail_step``, ``GATED`` outside the ellipse, ``NONFINITE_INPUT`` a NaN/Inf prediction or
covariance (then also ``LOST``). Everything is float32, fixed-shape and NaN-free (black and
constant images included), jit- and vmap-friendly.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._status import Status
from ._config import FlowConfig
from ._pyramid import pyr_down
from ._quality import match_quality, sym2_eigvals
from ._sampling import bilinear_sample
from ._search import SearchResult, solve3
from ._template import Evaluation, Template, template_offsets

Array = jax.Array


class LevelTemplates(NamedTuple):
    """Stored patches of N points at one pyramid level (leading axis N on every array).

    Attributes:
        values: (N, P, 3) float32 RGB of the ``P = w * h`` template pixels (row-major).
        grad_x, grad_y: (N, P, 3) central-difference image gradients at the template pixels
            (per level px), zero where the pixel is outside the first frame.
        grad_a: (N, P, 3) rotation column ``-grad_x d_y + grad_y d_x`` of the IC Jacobian.
        valid0: (N, P) bool, template pixel inside the first frame.
        penalty: (N,) per-pixel SSD charged for a warped pixel outside the current frame.
        hess: (N, 3, 3) ``J^T J`` over the template pixels.
        n0: (N,) number of template pixels inside the first frame.
    """

    values: Array
    grad_x: Array
    grad_y: Array
    grad_a: Array
    valid0: Array
    penalty: Array
    hess: Array
    n0: Array


class PointTemplates(NamedTuple):
    """Stored templates of N landmarks (a PyTree with leading axis N on every leaf, so it can
    live in a fixed-capacity map; :func:`scatter_point_templates` replaces rows).

    Attributes:
        levels: one :class:`LevelTemplates` per pyramid level ``0 .. L-1``
            (``L = FlowConfig.point_levels``; level 0 uses ``FlowConfig.finest().window``,
            the others ``FlowConfig.window``).
        xy: (N, 2) float32 where each template was taken, level-0 px of its first frame.
        valid: (N,) bool, the slot holds a template (point finite and inside its first frame).
    """

    levels: tuple[LevelTemplates, ...]
    xy: Array
    valid: Array


class PointTrack(NamedTuple):
    """Result of :func:`track_point_templates` for N points.

    Attributes:
        xy: (N, 2) matched position, level-0 px (the prediction where nothing could be
            matched).
        quality: (N,) in [0, 1] from the match covariance (0 when not determinable).
        residual: (N,) RMS RGB residual per compared pixel and channel at the match ([0, 1]
            intensity units).
        status: (N,) int32 bit mask of :class:`jvslam._status.Status` (0 = OK).
        cov: (N, 2, 2) measurement covariance of ``xy``, level-0 px^2 (1e6 I when not
            determinable).
        alpha: (N,) rotation of the patch since it was stored, rad (+x towards +y).
        n_levels: (N,) int32 pyramid levels used (from the search ellipse).
    """

    xy: Array
    quality: Array
    residual: Array
    status: Array
    cov: Array
    alpha: Array
    n_levels: Array


def _level_windows(config: FlowConfig) -> tuple[tuple[int, int], ...]:
    """Template (w, h) at each stored pyramid level (level 0 first)."""
    fine = tuple(config.finest().window)
    return tuple(fine if lv == 0 else tuple(config.window) for lv in range(config.point_levels))


def _extract_one(img: Array, center: Array, window: tuple[int, int], config: FlowConfig):
    """Template, Jacobian and penalty of one point at one level (``center`` in level px)."""
    tw, th = window
    xs = np.arange(-1, tw + 1, dtype=np.float32) - (tw - 1) / 2.0
    ys = np.arange(-1, th + 1, dtype=np.float32) - (th - 1) / 2.0
    grid = np.stack(np.meshgrid(xs, ys), axis=-1)  # (th+2, tw+2, 2) with a 1 px border
    vals, inside = bilinear_sample(img, center + jnp.asarray(grid))
    v = vals[1:-1, 1:-1].reshape(-1, 3)
    valid0 = inside[1:-1, 1:-1].reshape(-1)
    # central differences need both neighbours inside the frame
    okx = (inside[1:-1, :-2] & inside[1:-1, 2:]).reshape(-1)
    oky = (inside[:-2, 1:-1] & inside[2:, 1:-1]).reshape(-1)
    w = valid0.astype(jnp.float32)
    gx = 0.5 * (vals[1:-1, 2:] - vals[1:-1, :-2]).reshape(-1, 3) * (w * okx)[:, None]
    gy = 0.5 * (vals[2:, 1:-1] - vals[:-2, 1:-1]).reshape(-1, 3) * (w * oky)[:, None]
    offs = template_offsets(window)
    dx, dy = jnp.asarray(offs[:, 0:1]), jnp.asarray(offs[:, 1:2])
    ga = -gx * dy + gy * dx
    cols = (gx, gy, ga)
    hess = jnp.stack([jnp.stack([jnp.sum(cols[i] * cols[j]) for j in range(3)]) for i in range(3)])
    n = jnp.maximum(jnp.sum(w), 1.0)
    mean = (w @ v) / n
    var = jnp.maximum((w @ jnp.square(v)) / n - jnp.square(mean), 0.0)
    pen = jnp.maximum(config.out_penalty_factor * 2.0 * jnp.sum(var), config.out_penalty_floor)
    v = v * w[:, None]
    return LevelTemplates(v, gx, gy, ga, valid0, pen.astype(jnp.float32), hess, jnp.sum(w))


def _check_pyramid(pyr: tuple[Array, ...], config: FlowConfig, what: str) -> None:
    if len(pyr) < config.point_levels:
        raise ValueError(
            f"{what}: the pyramid has {len(pyr)} levels, FlowConfig.point_levels needs "
            f"{config.point_levels} (build_pyramid(img, {config.point_levels}))"
        )


@eqx.filter_jit
def extract_point_templates(
    pyr: tuple[Array, ...], points_xy: Array, config: FlowConfig = FlowConfig()
) -> PointTemplates:
    """Store the RGB patches of N points of one frame (for :func:`track_point_templates`).

    Args:
        pyr: pyramid of the frame (:func:`~jvslam.flow.build_pyramid`, at least
            ``config.point_levels`` levels).
        points_xy: (N, 2) points, level-0 px (x right, y down, pixel centres at integers).
        config: static settings (``point_levels``, ``window``, ``fine_window``, penalty).

    Returns:
        :class:`PointTemplates` (float32); rows with a non-finite point or a point outside
        the frame have ``valid = False`` (and zero patches).
    """
    _check_pyramid(pyr, config, "extract_point_templates")
    pts = jnp.asarray(points_xy, jnp.float32)
    h, w = pyr[0].shape[:2]
    finite = jnp.all(jnp.isfinite(pts), axis=-1)
    pts = jnp.where(finite[:, None], pts, 0.0)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
    valid = finite & inside
    levels = []
    for lv, win in enumerate(_level_windows(config)):
        img = jnp.asarray(pyr[lv], jnp.float32)
        lt = jax.vmap(lambda c, img=img, win=win: _extract_one(img, c, win, config))(
            pts / float(2**lv)
        )
        levels.append(jax.tree.map(lambda a: _mask_rows(a, valid), lt))
    return PointTemplates(tuple(levels), pts, valid)


def _mask_rows(a: Array, keep: Array) -> Array:
    k = keep.reshape(keep.shape + (1,) * (a.ndim - 1))
    return jnp.where(k, a, jnp.zeros_like(a))


def empty_point_templates(n: int, config: FlowConfig = FlowConfig()) -> PointTemplates:
    """A map of ``n`` empty template slots (``valid`` all False), shaped for ``config``."""
    levels = []
    f32 = jnp.float32
    for win in _level_windows(config):
        p = win[0] * win[1]
        z = jnp.zeros((n, p, 3), f32)
        levels.append(
            LevelTemplates(
                z, z, z, z, jnp.zeros((n, p), bool), jnp.zeros(n, f32),
                jnp.zeros((n, 3, 3), f32), jnp.zeros(n, f32),
            )
        )  # fmt: skip
    return PointTemplates(tuple(levels), jnp.zeros((n, 2), f32), jnp.zeros(n, bool))


def scatter_point_templates(
    store: PointTemplates, index: Array, new: PointTemplates, mask: Array | None = None
) -> PointTemplates:
    """Write the rows of ``new`` into the slots ``index`` (M,) of ``store`` (where ``mask``).

    Rows with ``mask`` False leave their slot unchanged. Indices must be unique where
    ``mask`` is True (as in any scatter). Jit-friendly (fixed shapes).
    """
    index = jnp.asarray(index, jnp.int32)
    if mask is None:
        mask = jnp.ones(index.shape, bool)
    mask = jnp.asarray(mask, bool)

    def put(old: Array, rows: Array) -> Array:
        k = mask.reshape(mask.shape + (1,) * (rows.ndim - 1))
        return old.at[index].set(jnp.where(k, rows, old[index]))

    return jax.tree.map(put, store, new)


def search_radius(search_cov: Array, n_sigma: float = 3.0) -> Array:
    """(N,) n-sigma semi-major axis (px) of the search ellipses ``search_cov`` (N, 2, 2)."""
    _, lmax = jax.vmap(sym2_eigvals)(search_cov)
    return n_sigma * jnp.sqrt(jnp.maximum(lmax, 0.0))


def levels_for_radius(radius: Array, config: FlowConfig = FlowConfig()) -> Array:
    """(N,) int32 pyramid levels to use for n-sigma search radii ``radius`` (level-0 px):
    level ``l >= 1`` when ``radius > point_capture_px * 2**(l - 1)``, at most
    ``point_levels``."""
    n = jnp.ones(radius.shape, jnp.int32)
    for lv in range(1, config.point_levels):
        n = n + (radius > config.point_capture_px * 2.0 ** (lv - 1)).astype(jnp.int32)
    return n


def _unit(x: Array) -> Array:
    """float32 in [0, 1] of image values: uint8 0..255 scaled by 1/255 (as
    :func:`~jvslam.flow.to_float_image`, bit-identical), float unchanged."""
    if x.dtype == jnp.uint8:
        return x.astype(jnp.float32) * np.float32(1.0 / 255.0)
    return x.astype(jnp.float32)


def _materialise(tree):  # noqa: ANN001, ANN202
    """``tree`` unchanged, but computed before what reads it: XLA:CPU fuses cheap elementwise
    producers into every consumer (a per-point sine or a pyramid level is then recomputed per
    sampled pixel and tap) and drops ``lax.optimization_barrier``; a conditional is a fusion
    boundary (one extra thunk, ~2-5 us)."""
    leaf = next(x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating))
    leaf = leaf.reshape(-1)[0]  # a float: ``x == x`` is not folded (NaN), an int's would be
    return jax.lax.cond(leaf == leaf, lambda: tree, lambda: jax.tree.map(jnp.zeros_like, tree))


def _level_image(pyr: tuple[Array, ...], lv: int) -> Array:
    """Pyramid level ``lv`` (float32 in [0, 1]; a uint8 level is converted), built from the
    finest given level when ``pyr`` is shorter (so that a level no point needs is never
    computed: call this inside a branch)."""
    if lv < len(pyr):
        return _unit(jnp.asarray(pyr[lv]))
    img = _unit(jnp.asarray(pyr[-1]))
    for _ in range(lv - len(pyr) + 1):
        img = pyr_down(img)
    return img


def _slice_sampler(img: Array, origin: Array, window: tuple[int, int], m: int):  # noqa: ANN202
    """Sampler of each point's template grid anchored at ``origin`` (pixel-aligned, ``floor(pos
    - h) + h`` with ``h`` the half-pixel phase of the template offsets), shifted by ``delta``
    (N, 2) in [-m, m]: one block slice of the frame per point and the same bilinear weights
    for all its pixels, no per-pixel gathers. Only for points whose block stays inside the
    frame (:func:`_near_border` False), so validity is 1."""
    tw, th = window
    h, w, _ = img.shape
    rows = img.reshape(h, w * 3)
    tl = jnp.round(origin - np.array([(tw - 1) / 2.0, (th - 1) / 2.0], np.float32))

    def one(t: Array, d: Array) -> Array:
        dd = jnp.clip(d, -float(m), float(m))
        k = jnp.floor(dd)
        f = dd - k
        start = ((t[1] + k[1]).astype(jnp.int32), (3 * (t[0] + k[0])).astype(jnp.int32))
        b = jax.lax.dynamic_slice(rows, start, (th + 1, 3 * (tw + 1)))
        bx = b[:, :-3] + f[0] * (b[:, 3:] - b[:, :-3])
        return bx[:-1] + f[1] * (bx[1:] - bx[:-1])

    return lambda delta: jax.vmap(one)(tl, delta)


#: Extra rows/columns of a sheared block (:func:`_shear_sampler`): the per-column (per-row)
#: integer offsets of a rotation of at most :func:`_shear_max_rad` stay within 0..SHEAR_PAD.
SHEAR_PAD = 3


def _shear_max_rad(window: tuple[int, int], e: int = SHEAR_PAD) -> float:
    """Largest rotation (rad) :func:`_shear_sampler` handles for a template of ``window`` with
    ``e`` extra block rows/columns (the per-column / per-row integer offsets of the two shears
    stay within ``0..e``: ``|tan a| (tw + e) <= e`` and ``|sin a| (th - 1) <= e``; 5 % margin;
    ``e = SHEAR_PAD``: the original, more conservative bound, 4.6 deg for 20x15)."""
    tw, th = window
    if e == SHEAR_PAD:
        side = max(window) + 2 + SHEAR_PAD
        return float(np.arctan((SHEAR_PAD - 1) / side))
    rows = np.arcsin(min(0.95 * e / max(th - 1, 1), 1.0))
    return float(min(np.arctan(0.95 * e / (tw + e)), rows))


def _shear_sampler(img: Array, origin: Array, window: tuple[int, int], m: int, alpha: Array,
                   e: int = SHEAR_PAD, colour: Array | None = None):  # fmt: skip  # noqa: ANN202
    """Like :func:`_slice_sampler` for a grid rotated by small ``alpha`` (N,) rad (at most
    :func:`_shear_max_rad` for ``e``): the rotation is applied as a vertical shear per block
    column followed by a horizontal shear per row (two passes of linear interpolation with one
    weight per column / row), on one block slice per point (``e`` extra rows and columns), so
    rotated points need no per-pixel gathers. Exact for ``alpha = 0``; for ``alpha != 0`` the
    sample positions are ``o + (ux - sin(a) uy, uy + tan(a) (X - ox))`` instead of
    ``o + R(a) u``: a scale error of order ``a^2`` about the template centre (< 0.01 px at
    2 deg over a 20 px template), no shift bias. Only for points whose block stays inside the
    frame (``_near_border`` with margin ``m + SHEAR_PAD + 1``). ``img`` float or uint8 (only
    the blocks are converted). Batched over the points in the (N, rows, 3 cols) layout of the
    frame's rows (no (.., 3) reshapes inside the pixel loops). With ``colour`` (N, 3) each block
    is projected on it first (:func:`_project`): (N, th, tw) samples."""
    tw, th = window
    ch = 3 if colour is None else 1
    hb, wb = th + 1 + e, tw + 1 + e
    h, w, _ = img.shape
    rows = img.reshape(h, w * 3)
    half = np.array([(tw - 1) / 2.0, (th - 1) / 2.0], np.float32)
    qy = (np.arange(th, dtype=np.float32) - half[1])[None]
    xcol = np.arange(wb, dtype=np.float32)[None]

    def sample(delta: Array) -> Array:
        dd = jnp.clip(delta, -float(m), float(m))
        sn, t = jnp.sin(alpha)[:, None], jnp.tan(alpha)[:, None]
        # pass 2 (rows): X of row j's first pixel
        xl = origin[:, 0:1] - half[0] + dd[:, 0:1] - sn * (qy + dd[:, 1:2])  # (N, th)
        ic = jnp.floor(xl)
        c0 = jnp.min(ic, axis=1, keepdims=True)
        e2 = jnp.clip(ic - c0, 0, e).astype(jnp.int32)[:, :, None]
        fc = (xl - ic)[:, :, None]
        # pass 1 (columns X = c0 .. c0 + wb - 1): Y of row 0
        yt = origin[:, 1:2] - half[1] + dd[:, 1:2] + t * (c0 + xcol - origin[:, 0:1])  # (N, wb)
        ib = jnp.floor(yt)
        r0 = jnp.min(ib, axis=1, keepdims=True)
        e1 = jnp.repeat(jnp.clip(ib - r0, 0, e).astype(jnp.int32), ch, axis=1)[:, None, :]
        fb = jnp.repeat(yt - ib, ch, axis=1)[:, None, :]
        st = jnp.concatenate([r0, 3.0 * c0], axis=1).astype(jnp.int32)
        # materialised: fused into the pixel loops, XLA:CPU recomputes sin, tan and the
        # offsets per pixel and tap
        e1, fb, e2, fc, st = _materialise((e1, fb, e2, fc, st))
        b = jax.vmap(lambda s_: jax.lax.dynamic_slice(rows, (s_[0], s_[1]), (hb, 3 * wb)))(st)
        b = _project(_unit(b), colour)  # (N, hb, ch wb)
        k = b[:, 0 : th + 1]
        for i in range(1, e + 1):
            k = jnp.where(e1 == i, b[:, i : i + th + 1], k)
        k = k[:, :-1] + fb * (k[:, 1:] - k[:, :-1])  # (N, th, ch wb)
        ll = k[:, :, 0 : ch * (tw + 1)]
        for i in range(1, e + 1):
            ll = jnp.where(e2 == i, k[:, :, ch * i : ch * (i + tw + 1)], ll)
        return ll[:, :, :-ch] + fc * (ll[:, :, ch:] - ll[:, :, :-ch])  # (N, th, ch tw)

    return sample


def _near_border(origin: Array, hw: tuple[int, int], window: tuple[int, int], m: int) -> Array:
    """(N,) the template block shifted by up to ``m`` px would leave the frame."""
    tw, th = window
    tl = jnp.round(origin - np.array([(tw - 1) / 2.0, (th - 1) / 2.0], np.float32))
    lo = jnp.any(tl - m < 0, axis=1)
    hi = (tl[:, 0] + m + tw > hw[1] - 1) | (tl[:, 1] + m + th > hw[0] - 1)
    return lo | hi


class _LM(NamedTuple):
    delta: Array  # (N, 2) candidate shift of the grid (px of this level, grid frame)
    best: Array  # (N, 2) best shift so far
    alpha_x: Array  # (N,) rotation beyond the grid's, estimated at the best shift
    cand_alpha: Array  # (N,) the same at the candidate
    ev: Evaluation  # batched, at ``best``
    lam: Array  # (N,)
    active: Array  # (N,)
    last_step: Array  # (N,)
    it: Array  # ()


def _lm_patch(
    sample,  # noqa: ANN001 - (N, 2) shift -> (values, validity), each (N, th, tw * 3)
    lt: LevelTemplates,
    w0: Array,
    use: Array,
    window: tuple[int, int],
    n_iters: int,
    config: FlowConfig,
    delta0: Array,
) -> _LM:
    """Inverse-compositional Levenberg-Marquardt of the shift of every point's template grid.

    ``sample(delta)`` gives the frame on the grid shifted by ``delta`` (rotated by the round's
    angle). The rotation beyond that angle is estimated with the shift (the IC Jacobian's
    third column) but not applied, which is exact to first order in that angle (a new round
    rotates the grid when it exceeds ``point_rectify_deg``). Stops when no point's shift step
    is above ``gn_tol``."""
    f32 = jnp.float32
    n = use.shape[0]
    tw, th = window
    t_rows = lt.values.reshape(n, th, tw * 3)
    gx = lt.grad_x.reshape(n, th, tw * 3)
    gy = lt.grad_y.reshape(n, th, tw * 3)
    ga = lt.grad_a.reshape(n, th, tw * 3)

    def evaluate(delta: Array) -> Evaluation:
        vals, vv = sample(delta)
        w = vv * w0
        r = (vals - t_rows) * w
        grad = jnp.stack(
            [jnp.sum(gx * r, axis=(1, 2)), jnp.sum(gy * r, axis=(1, 2)),
             jnp.sum(ga * r, axis=(1, 2))], axis=1)  # fmt: skip
        r2 = jnp.sum(r * r, axis=(1, 2))
        n_w = jnp.sum(w, axis=(1, 2)) / 3.0
        frac = n_w / jnp.maximum(lt.n0, 1.0)
        ssd = r2 + lt.penalty * jnp.maximum(lt.n0 - n_w, 0.0)
        return Evaluation(ssd, r2, jnp.round(n_w).astype(jnp.int32), jnp.zeros(n, f32),
                          lt.hess * frac[:, None, None], grad)  # fmt: skip

    def body(st: _LM) -> _LM:
        ev = evaluate(st.delta)
        accept = st.active & (ev.ssd < st.ev.ssd)
        best = jnp.where(accept[:, None], st.delta, st.best)
        alpha_x = jnp.where(accept, st.cand_alpha, st.alpha_x)
        ev_b = jax.tree.map(
            lambda a, b: jnp.where(accept.reshape((n,) + (1,) * (a.ndim - 1)), a, b), ev, st.ev
        )
        lam = jnp.where(accept, jnp.maximum(st.lam / 3.0, 1e-7), jnp.minimum(st.lam * 4.0, 1e7))
        d = jnp.diagonal(ev_b.hess, axis1=1, axis2=2)
        eps = 1e-6 * jnp.sum(d, axis=1) / 3.0 + 1e-12
        a = ev_b.hess + jax.vmap(jnp.diag)(lam[:, None] * d + eps[:, None])
        dp = jax.vmap(solve3)(a, ev_b.grad)
        # W(p) o W(dp)^-1 for a shift-only warp: the shift moves by -dt; the rotation
        # estimate is the whole remainder (-dalpha, the grid is not rotated further).
        step = jnp.sqrt(jnp.sum(jnp.square(dp[:, :2]), axis=1))  # the shift's step only
        last = jnp.where(st.active, step, st.last_step)
        active = st.active & (step >= config.gn_tol)
        cand = jnp.where(active[:, None], best - dp[:, :2], best)
        cand_alpha = jnp.where(st.active, -dp[:, 2], st.cand_alpha)
        return _LM(cand, best, alpha_x, cand_alpha, ev_b, lam, active, last, st.it + 1)

    ev0 = _empty_eval(n)._replace(ssd=jnp.full(n, jnp.inf, f32))
    d0 = jnp.zeros(n, f32)
    st = _LM(delta0, delta0, d0, d0, ev0, jnp.full(n, config.gn_lambda0, f32), use, d0,
             jnp.zeros((), jnp.int32))  # fmt: skip
    if n_iters == 1:
        st = body(st)
    else:
        st = jax.lax.while_loop(lambda s: (s.it < n_iters) & jnp.any(s.active), body, st)
    if config.gn_final_step:  # the last proposed step, when small, applied unevaluated
        fin = use & (st.last_step < 0.5)
        st = st._replace(best=jnp.where(fin[:, None], st.delta, st.best),
                         alpha_x=jnp.where(fin, st.cand_alpha, st.alpha_x))  # fmt: skip
    return st


#: Shift (px of the matched level) searched per round around its start (a point that
#: reaches it starts a new round from its new position).
PATCH_MARGIN = 3


class _Level(NamedTuple):
    pos: Array  # (N, 2) level px
    alpha: Array  # (N,)
    alpha_r: Array  # (N,) rotation of the last round's grid
    ev: Evaluation
    last_step: Array  # (N,)
    hit: Array  # (N,) bool, at the search margin after the last round
    rounds: Array  # ()


def _track_level(
    img: Array,
    lt: LevelTemplates,
    window: tuple[int, int],
    pos: Array,
    alpha: Array,
    use: Array,
    n_iters: int,
    config: FlowConfig,
    rerotate: bool = True,
) -> _Level:
    """Track all points at one level in rounds (at most ``point_rounds``): the shift is
    searched within +-``PATCH_MARGIN`` px of the round's start on a grid rotated by the
    rotation estimate where that exceeds ``point_rectify_deg`` (else not rotated). Unrotated
    points away from the border are sampled by block slices; rotated or border points by
    bilinear gathers (the first ``max(8, N // 4)`` of them next to the slices, or all points
    by gathers when there are more). A new round starts where a point reached the margin or
    its rotation estimate moved by more than ``point_rectify_deg`` from the round's (the
    latter only with ``rerotate``: coarse levels pass their first-order rotation estimate on
    to the finer level, whose first round is rotated by it, instead of resampling again).
    ``pos``/``alpha``: template centre (level px) and rotation to start from."""
    m = PATCH_MARGIN
    n = pos.shape[0]
    tw, th = window
    w0 = jnp.repeat(lt.valid0.astype(jnp.float32), 3, axis=-1).reshape(n, th, tw * 3)
    thr = float(np.radians(config.point_rectify_deg))

    def needs(lv: _Level) -> Array:
        if not rerotate:
            return use & lv.hit
        return use & (lv.hit | (jnp.abs(lv.alpha - lv.alpha_r) > thr))

    hw = (int(img.shape[0]), int(img.shape[1]))
    n_special = max(8, n // 4)  # points resampled by gathers without resampling all
    ones = jnp.ones((n, th, tw * 3), jnp.float32)
    h_ = np.array([(tw - 1) / 2.0 % 1.0, (th - 1) / 2.0 % 1.0], np.float32)
    shear_max = _shear_max_rad(window)
    m_b = m + SHEAR_PAD + 1

    def one_round(lv: _Level) -> _Level:
        act = jnp.where(lv.rounds == 0, use, needs(lv))
        a_r = jnp.where(jnp.abs(lv.alpha) > thr, lv.alpha, 0.0)
        origin = jnp.floor(lv.pos - h_) + h_
        # rotated beyond the shears' range or near the border: resampled by gathers; the
        # others are sliced (rotated ones by shears)
        special = act & ((jnp.abs(a_r) > shear_max) | _near_border(origin, hw, window, m_b))
        count = jnp.sum(special)

        def gathered(sel: Array):  # noqa: ANN202 - bilinear gathers at the rotated grid
            offs = jnp.asarray(template_offsets(window))
            o, ar = origin[sel], a_r[sel]
            c, s_ = jnp.cos(ar)[:, None], jnp.sin(ar)[:, None]

            def sample(d: Array) -> tuple[Array, Array]:
                q = offs[None] + jnp.clip(d[sel], -float(m), float(m))[:, None, :]
                xy = jnp.stack([o[:, 0:1] + c * q[..., 0] - s_ * q[..., 1],
                                o[:, 1:2] + s_ * q[..., 0] + c * q[..., 1]], -1)  # fmt: skip
                v, ok = bilinear_sample(img, xy)
                k = sel.shape[0]
                okf = jnp.repeat(ok.astype(jnp.float32), 3, axis=-1)
                return v.reshape(k, th, tw * 3), okf.reshape(k, th, tw * 3)

            return sample

        def all_gathered():  # noqa: ANN202
            return gathered(jnp.arange(n))

        a_sl = jnp.where(jnp.abs(a_r) <= shear_max, a_r, 0.0)

        def sliced():  # noqa: ANN202
            sl = _shear_sampler(img, origin, window, m, a_sl)
            return lambda d: (sl(d), ones)

        def mixed():  # noqa: ANN202 - slices for all, gathers for the few special ones
            idx = jnp.nonzero(special, size=n_special, fill_value=n)[0]
            smp = gathered(jnp.minimum(idx, n - 1))
            sl = _shear_sampler(img, origin, window, m, a_sl)

            def sample(d: Array) -> tuple[Array, Array]:
                v_sp, m_sp = smp(d)
                v = sl(d).at[idx].set(v_sp, mode="drop")
                return v, ones.at[idx].set(m_sp, mode="drop")

            return sample

        def search(make):  # noqa: ANN001, ANN202
            sample = make()
            c, s_ = jnp.cos(a_r), jnp.sin(a_r)
            e = lv.pos - origin  # the sub-pixel rest, into the patch frame
            d_loc = jnp.stack([c * e[:, 0] + s_ * e[:, 1], -s_ * e[:, 0] + c * e[:, 1]], 1)
            st = _lm_patch(sample, lt, w0, act, window, n_iters, config, d_loc)
            d = st.best
            rot_d = jnp.stack([c * d[:, 0] - s_ * d[:, 1], s_ * d[:, 0] + c * d[:, 1]], 1)
            new_pos = origin + rot_d
            hit = jnp.any(jnp.abs(d) >= m, axis=1)
            return new_pos, a_r + st.alpha_x, a_r, st.ev, st.last_step, hit

        branch = jnp.where(count == 0, 0, jnp.where(count <= n_special, 1, 2))
        out = jax.lax.switch(
            branch, [lambda: search(sliced), lambda: search(mixed), lambda: search(all_gathered)]
        )
        new_pos, new_alpha, alpha_r, ev, last_step, hit = out

        def keep(a: Array, b: Array) -> Array:
            return jnp.where(act.reshape((n,) + (1,) * (a.ndim - 1)), a, b)

        return _Level(
            keep(new_pos, lv.pos), keep(new_alpha, lv.alpha), keep(alpha_r, lv.alpha_r),
            jax.tree.map(keep, ev, lv.ev), keep(last_step, lv.last_step), keep(hit, lv.hit),
            lv.rounds + 1,
        )  # fmt: skip

    def more(lv: _Level) -> Array:
        return (lv.rounds == 0) | ((lv.rounds < config.point_rounds) & jnp.any(needs(lv)))

    z = jnp.zeros(n, jnp.float32)
    lv0 = _Level(pos, alpha, z, _empty_eval(n), z, jnp.zeros(n, bool), jnp.zeros((), jnp.int32))
    return jax.lax.while_loop(more, one_round, lv0)


@eqx.filter_jit
def track_point_templates(
    pyr: tuple[Array, ...],
    templates: PointTemplates,
    predicted_xy: Array,
    search_cov: Array,
    config: FlowConfig = FlowConfig(),
    n_sigma: float = 3.0,
    predicted_alpha: Array | None = None,
) -> PointTrack:
    """Match stored templates in a frame, each from its prediction, inside its search ellipse.

    Args:
        pyr: pyramid of the current frame (:func:`~jvslam.flow.build_pyramid`); levels
            beyond the ones given are built here, and only when a point needs them (so a
            1-level ``(img,)`` suffices when predictions are good).
        templates: :class:`PointTemplates` of N points (from :func:`extract_point_templates`).
        predicted_xy: (N, 2) predicted positions in the current frame, level-0 px.
        search_cov: (N, 2, 2) covariance of the prediction (e.g. the EKF innovation
            covariance), level-0 px^2; it sets the number of pyramid levels of each point and
            the gate.
        config: static settings (``point_levels``, ``point_capture_px``,
            ``point_track_iters``, ``point_min_quality``, LM settings).
        n_sigma: gate and search region, in standard deviations.
        predicted_alpha: (N,) optional rotation of each patch since it was stored (rad, +x
            towards +y; e.g. the camera's roll about its optical axis), default 0.

    Returns:
        :class:`PointTrack` (float32; ``status`` int32 :class:`~jvslam._status.Status` bits).
    """
    f32 = jnp.float32
    pred = jnp.asarray(predicted_xy, f32)
    cov_s = jnp.asarray(search_cov, f32)
    n = pred.shape[0]
    finite = jnp.all(jnp.isfinite(pred), axis=-1) & jnp.all(jnp.isfinite(cov_s), axis=(-2, -1))
    pred = jnp.where(finite[:, None], pred, 0.0)
    cov_s = jnp.where(finite[:, None, None], cov_s, jnp.eye(2, dtype=f32))
    cov_s = 0.5 * (cov_s + jnp.swapaxes(cov_s, -1, -2)) + 1e-6 * jnp.eye(2, dtype=f32)
    radius = search_radius(cov_s, n_sigma)
    n_lv = levels_for_radius(radius, config)
    h, w = pyr[0].shape[:2]
    inside0 = (pred[:, 0] >= 0) & (pred[:, 0] <= w - 1) & (pred[:, 1] >= 0) & (pred[:, 1] <= h - 1)
    ok_in = finite & templates.valid & inside0

    windows = _level_windows(config)
    pos0 = pred
    alpha0 = (
        jnp.zeros(n, f32)
        if predicted_alpha is None
        else jnp.where(finite, jnp.nan_to_num(jnp.asarray(predicted_alpha, f32)), 0.0)
    )
    pos, alpha = pos0, alpha0
    for lv in range(config.point_levels - 1, 0, -1):  # coarse levels, only where needed
        s = float(2**lv)
        use = ok_in & (n_lv > lv)

        def run(pos=pos, alpha=alpha, use=use, lv=lv, s=s):
            img = _level_image(pyr, lv)
            r = _track_level(img, templates.levels[lv], windows[lv], pos / s, alpha, use,
                             config.point_track_iters_at(lv), config, rerotate=False)  # fmt: skip
            return r.pos * s, r.alpha

        pos_l, alpha_l = jax.lax.cond(jnp.any(use), run, lambda pos=pos, alpha=alpha: (pos, alpha))
        pos = jnp.where(use[:, None], pos_l, pos)
        alpha = jnp.where(use, alpha_l, alpha)
    fin = _track_level(_level_image(pyr, 0), templates.levels[0], windows[0], pos, alpha, ok_in,
                       config.point_track_iters_at(0), config)  # fmt: skip
    ev, last_step = fin.ev, fin.last_step
    params = jnp.concatenate([fin.pos - pred, fin.alpha[:, None]], axis=1)
    lt0 = templates.levels[0]
    tmpl0 = Template(pred, lt0.values, lt0.valid0, lt0.penalty, lt0.values[..., :2])
    not_conv = (last_step > config.gn_fail_step) | fin.hit
    res = SearchResult(params, ev.ssd, jnp.zeros(n, jnp.int32), not_conv,
                       jnp.zeros(n, f32), ev)  # fmt: skip
    q = jax.vmap(
        lambda r, t: match_quality(
            r, t, 1.0, config.sigma_floor, config.quality_scale, config.min_valid_fraction,
            config.min_grad,
        )
    )(res, tmpl0)  # fmt: skip
    xy = pred + params[:, :2]
    d = xy - pred
    a, b, c = cov_s[:, 0, 0], cov_s[:, 0, 1], cov_s[:, 1, 1]
    det = jnp.maximum(a * c - b * b, 1e-12)
    m2 = (c * d[:, 0] ** 2 - 2 * b * d[:, 0] * d[:, 1] + a * d[:, 1] ** 2) / det
    inside1 = (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)
    p_count = templates.levels[0].values.shape[1]
    enough = ev.n_valid >= config.min_valid_fraction * p_count
    behind = ~inside0 | ~inside1 | ~enough
    lost = ~templates.valid | ~finite | ~q.determinable | (q.quality < config.point_min_quality)
    st = jnp.zeros(n, jnp.int32)
    st = st | jnp.where(~finite, int(Status.NONFINITE_INPUT), 0)
    st = st | jnp.where(finite & templates.valid & behind, int(Status.BEHIND_CAMERA), 0)
    st = st | jnp.where(lost, int(Status.LOST), 0)
    st = st | jnp.where(ok_in & res.failed, int(Status.NOT_CONVERGED), 0)
    st = st | jnp.where(ok_in & (m2 > n_sigma**2), int(Status.GATED), 0)
    good = ok_in & q.determinable
    residual = jnp.sqrt(ev.r2_valid / jnp.maximum(3.0 * ev.n_valid.astype(f32), 1.0))
    return PointTrack(
        xy=jnp.where(ok_in[:, None], xy, jnp.where(finite[:, None], pred, 0.0)),
        quality=jnp.where(good, q.quality, 0.0),
        residual=jnp.where(ok_in, residual, 0.0),
        status=st.astype(jnp.int32),
        cov=jnp.where(good[:, None, None], q.cov, q.cov.dtype.type(1e6) * jnp.eye(2, dtype=f32)),
        alpha=jnp.where(ok_in, params[:, 2], 0.0),
        n_levels=jnp.where(ok_in, n_lv, 0).astype(jnp.int32),
    )


def _empty_eval(n: int) -> Evaluation:
    f32 = jnp.float32
    return Evaluation(
        jnp.zeros(n, f32), jnp.zeros(n, f32), jnp.zeros(n, jnp.int32), jnp.zeros(n, f32),
        jnp.zeros((n, 3, 3), f32), jnp.zeros((n, 3), f32),
    )  # fmt: skip


# ----------------------------------------------------------------------------- frame to frame
# The fast path of :func:`jvslam.flow.flow_at_points`: templates of frame 0 and samples of
# frame 1 read as one block slice per point with the same bilinear weights for the whole block
# (no per-pixel gathers unless a point is near the border), a fixed number of plain
# inverse-compositional Gauss-Newton steps per level (no while loops), the rotation estimated to
# first order and applied by shears in one more round at the finest level. Level 0 may be the
# uint8 frame itself: only the blocks read are converted (converting both 640x480 frames was
# ~1/3 of a 64-point call).


def _project(v: Array, colour: Array | None) -> Array:
    """(N, a, b) rows of (N, a, 3 b) RGB rows ``v`` projected on ``colour`` (N, 3) (one value
    per pixel, ``sum_c v_c colour_c``); ``colour=None``: ``v`` unchanged."""
    if colour is None:
        return v
    c = colour[:, :, None, None]
    return v[..., 0::3] * c[:, 0] + v[..., 1::3] * c[:, 1] + v[..., 2::3] * c[:, 2]


def _sym3_sums(prods: tuple[Array, ...]) -> Array:
    """(N, 3, 3) symmetric matrices from the six products ``(00, 11, 22, 01, 02, 12)``, each
    (N, ...), summed over their trailing axes by one variadic reduction (the products are fused
    into it and their operands read once; six separate sums on XLA:CPU cost six passes)."""
    axes = tuple(range(1, prods[0].ndim))
    s00, s11, s22, s01, s02, s12 = jax.lax.reduce(
        prods, (np.float32(0.0),) * 6,
        lambda a, b: tuple(x + y for x, y in zip(a, b, strict=True)), axes)  # fmt: skip
    return jnp.stack([jnp.stack([s00, s01, s02], -1), jnp.stack([s01, s11, s12], -1),
                      jnp.stack([s02, s12, s22], -1)], -2)  # fmt: skip


def _colour_direction(v: Array, m: Array | None = None, n_square: int = 4) -> Array:
    """(N, 3) unit colour direction of bordered RGB samples ``v`` (N, th + 2, 3 (tw + 2)) (and
    validity ``m``, same shape, or None): the top eigenvector of the template's colour gradient
    matrix ``G = sum_pixels gx gx^T + gy gy^T`` (3x3, central differences of the inner pixels),
    i.e. the projection keeping the most gradient energy. ``n_square`` squarings of ``G``
    (normalised by the trace), then its column of largest diagonal: power iteration with
    exponent ``2**n_square``; a uniform patch (``G = 0``) gets the grey direction
    ``(1, 1, 1)/sqrt(3)``. The sign is arbitrary (template and samples share it). NaN-free."""
    gx = 0.5 * (v[:, 1:-1, 6:] - v[:, 1:-1, :-6])
    gy = 0.5 * (v[:, 2:, 3:-3] - v[:, :-2, 3:-3])
    if m is not None:
        w0 = m[:, 1:-1, 3:-3]
        gx = gx * (w0 * m[:, 1:-1, 6:] * m[:, 1:-1, :-6])
        gy = gy * (w0 * m[:, 2:, 3:-3] * m[:, :-2, 3:-3])
    ch = [(gx[..., k::3], gy[..., k::3]) for k in range(3)]
    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    prods = tuple(ch[i][0] * ch[j][0] + ch[i][1] * ch[j][1] for i, j in pairs)
    mat = _sym3_sums(prods)  # (N, 3, 3)
    for _ in range(n_square):
        tr = jnp.trace(mat, axis1=1, axis2=2)[:, None, None]
        mat = mat / jnp.where(tr > 0.0, tr, 1.0)
        mat = jnp.einsum("nij,njk->nik", mat, mat)
    grey = jnp.full((3,), 1.0 / np.sqrt(3.0), jnp.float32)
    # the column of largest diagonal: never orthogonal to the top eigenvector (a fixed start
    # vector is, e.g. grey for an isoluminant red-green texture)
    i = jnp.argmax(jnp.diagonal(mat, axis1=1, axis2=2), axis=1)
    c = jnp.take_along_axis(mat, i[:, None, None], axis=2)[..., 0]
    nrm = jnp.sqrt(jnp.sum(c * c, axis=1, keepdims=True))
    return jnp.where(nrm > 1e-20, c / jnp.where(nrm > 1e-20, nrm, 1.0), grey[None])


def _slice_blocks(img: Array, top_left: Array, gw: int, gh: int,
                  colour: Array | None = None) -> Array:  # fmt: skip
    """(N, gh, gw * 3) bilinear samples of ``img`` (H, W, 3) on unrotated ``gw x gh`` grids whose
    first sample is at ``top_left`` (N, 2) (x, y; level px): one (gh + 1, gw + 1)-pixel block slice
    per point, the same weights for all its pixels. Only for blocks inside the frame. ``img``
    float in [0, 1] or uint8 (only the blocks are converted, :func:`_unit`). With ``colour``
    (N, 3): each block is projected on it before the interpolation (:func:`_project`), giving
    (N, gh, gw)."""
    h, w, _ = img.shape
    rows = img.reshape(h, w * 3)
    k = jnp.floor(top_left)
    f = top_left - k
    k = k.astype(jnp.int32)
    b = jax.vmap(lambda t: jax.lax.dynamic_slice(rows, (t[1], 3 * t[0]), (gh + 1, 3 * (gw + 1))))(k)
    # a uint8 frame: only the blocks are converted; materialised (fused into the interpolation,
    # XLA:CPU re-gathers, re-converts and re-projects the 4 taps of every sample: ~10 % of an RGB
    # call, half of a projected one)
    b, f = _materialise((_project(_unit(b), colour), f))
    ch = 3 if colour is None else 1
    fx, fy = f[:, 0, None, None], f[:, 1, None, None]
    bx = b[:, :, :-ch] + fx * (b[:, :, ch:] - b[:, :, :-ch])
    return bx[:, :-1] + fy * (bx[:, 1:] - bx[:, :-1])


def _blocks_inside(top_left: Array, hw: tuple[int, int], gw: int, gh: int, m: float = 0.0) -> Array:
    """() every ``gw x gh`` grid (top-left sample ``top_left`` (N, 2)) moved by up to ``m`` px
    keeps its bilinear block inside an (H, W) frame."""
    k = jnp.floor(top_left)
    lo = jnp.all(k - m >= 0)
    hi = jnp.all((k[:, 0] + m + gw <= hw[1] - 1) & (k[:, 1] + m + gh <= hw[0] - 1))
    return lo & hi


def _grid_gather(img: Array, xy: Array) -> tuple[Array, Array]:
    """Bilinear samples (N, gh, gw * 3) and validity (same, float) at points (N, gh, gw, 2)
    (``img`` float, or uint8: converted whole, this is the rare border / large-rotation path)."""
    v, ok = bilinear_sample(_unit(img), xy)
    n, gh, gw = ok.shape
    okf = jnp.repeat(ok.astype(jnp.float32), 3, axis=-1)
    return v.reshape(n, gh, gw * 3), okf.reshape(n, gh, gw * 3)


class _PointTemplate(NamedTuple):
    values: Array  # (N, Q) with Q = th * tw * ch (row-major RGB, or ch = 1), zero where invalid
    jac: Array  # (N, 3, Q) IC Jacobian rows (x, y, rotation)
    w0: Array  # (N, Q) float, pixel inside frame 0
    hess: Array  # (N, 3, 3)
    n0: Array  # (N,) valid template pixels
    penalty: Array  # (N,)
    colour: Array | None = None  # (N, 3) unit projection direction (ch = 1), None: RGB

    @property
    def channels(self) -> int:
        """Values per template pixel: 3 (RGB) or 1 (projected on ``colour``)."""
        return 3 if self.colour is None else 1


def _grid_mask(xy: Array, hw: tuple[int, int]) -> Array:
    """(N, gh, gw * 3) float: sample positions ``xy`` (N, gh, gw, 2) inside an (H, W) frame."""
    x, y = xy[..., 0], xy[..., 1]
    ok = (x >= 0) & (x <= hw[1] - 1) & (y >= 0) & (y <= hw[0] - 1)
    n, gh, gw = ok.shape
    return jnp.repeat(ok.astype(jnp.float32), 3, axis=-1).reshape(n, gh, gw * 3)


def _point_template(img: Array, center: Array, window: tuple[int, int], config: FlowConfig,
                    pad: int = 0, colour_mode: str = "rgb"):  # fmt: skip  # noqa: ANN202
    """Templates of frame 0 at ``center`` (N, 2) level px: a bordered sample by block slices
    (by gathers when a point is near the border), central-difference gradients, ``J^T J``.
    ``pad > 0``: ``img`` carries a zero margin of ``pad`` px (``center`` is in the unpadded
    frame), always sliced, validity from the positions. ``colour_mode`` (``FlowConfig.
    point_colour``): ``"rgb"``, or the bordered sample projected on each point's colour
    direction (``"project"``: :func:`_colour_direction`; ``"grey"``: ``(1, 1, 1) / sqrt(3)``)
    and the template that one channel (``colour`` set)."""
    tw, th = window
    n = center.shape[0]
    hw = (int(img.shape[0]) - 2 * pad, int(img.shape[1]) - 2 * pad)
    half = np.array([(tw - 1) / 2.0, (th - 1) / 2.0], np.float32)
    o = center - half - 1.0  # first sample of the bordered (tw + 2) x (th + 2) grid
    grid = np.stack(np.meshgrid(np.arange(tw + 2.0), np.arange(th + 2.0)), -1).astype(np.float32)
    project = colour_mode != "rgb"
    ch = 1 if project else 3
    dx = np.repeat(np.arange(tw, dtype=np.float32) - half[0], ch)[None, None, :]
    dy = (np.arange(th, dtype=np.float32) - half[1])[None, :, None]

    def build(v: Array, m: Array | None):  # noqa: ANN202
        colour = None
        v = _materialise(v)  # converted once (else fused into, and recomputed by, every
        # gradient and product below)
        if project:
            if colour_mode == "project":
                colour = _colour_direction(v, m)
            else:
                colour = jnp.full((n, 3), 1.0 / np.sqrt(3.0), jnp.float32)
            v = _materialise(_project(v, colour))
            m = None if m is None else m[..., ::3]
        t = v[:, 1:-1, ch:-ch]
        gx = 0.5 * (v[:, 1:-1, 2 * ch :] - v[:, 1:-1, : -2 * ch])
        gy = 0.5 * (v[:, 2:, ch:-ch] - v[:, :-2, ch:-ch])
        if m is None:
            w0 = jnp.ones((n, th, tw * ch), jnp.float32)
        else:
            w0 = m[:, 1:-1, ch:-ch]
            t = t * w0
            gx = gx * (w0 * m[:, 1:-1, 2 * ch :] * m[:, 1:-1, : -2 * ch])
            gy = gy * (w0 * m[:, 2:, ch:-ch] * m[:, :-2, ch:-ch])
        gr = gy * dx - gx * dy
        jac = jnp.stack([gx, gy, gr], 1).reshape(n, 3, -1)
        hess = jnp.einsum("niq,njq->nij", jac, jac)  # a batched matmul: ~2x the 6 sums' speed
        n0 = jnp.full(n, float(tw * th), jnp.float32) if m is None else jnp.sum(w0, (1, 2)) / ch
        nn = jnp.maximum(n0, 1.0)[:, None]
        tp = t.reshape(n, -1, ch)
        mean = jnp.sum(tp, axis=1) / nn
        var = jnp.maximum(jnp.sum(tp * tp, axis=1) / nn - mean * mean, 0.0)
        pen = jnp.maximum(config.out_penalty_factor * 2.0 * jnp.sum(var, axis=1),
                          config.out_penalty_floor)  # fmt: skip
        return _PointTemplate(t.reshape(n, -1), jac, w0.reshape(n, -1), hess, n0,
                              pen.astype(jnp.float32), colour)  # fmt: skip

    def gathered():  # noqa: ANN202
        return build(*_grid_gather(img, o[:, None, None, :] + grid[None]))

    if pad:
        mask = _grid_mask(o[:, None, None, :] + grid[None], hw)
        return build(_slice_blocks(img, o + float(pad), tw + 2, th + 2), mask)

    def padded():  # noqa: ANN202 - a block would leave the frame: slices of a zero-bordered copy
        mp = max(tw, th) + 3
        ip, c = _materialise((jnp.pad(img, ((mp, mp), (mp, mp), (0, 0))), center))
        return _point_template(ip, c, window, config, mp, colour_mode)

    if th + 3 > hw[0] or tw + 3 > hw[1]:  # the frame is smaller than one block
        return gathered()
    return jax.lax.cond(
        _blocks_inside(o, hw, tw + 2, th + 2),
        lambda: build(_slice_blocks(img, o, tw + 2, th + 2), None),
        padded,
    )


def _gn_round(sample, tp: _PointTemplate, delta0: Array, n_iters: int, m: float):  # noqa: ANN001, ANN202
    """``n_iters`` plain inverse-compositional Gauss-Newton steps of the grid shift ``delta``
    (clipped to +-``m``), the rotation beyond the grid's estimated to first order (the third
    Jacobian column, not applied). Returns the shift after the last step, that step's rotation
    estimate and length, and the :class:`Evaluation` before it (the last one sampled)."""
    f32 = jnp.float32
    d = jnp.diagonal(tp.hess, axis1=1, axis2=2)
    eps = 1e-6 * jnp.sum(d, axis=1) / 3.0 + 1e-12
    delta = delta0
    best = None
    for _ in range(n_iters):
        vals, mask = sample(jnp.clip(delta, -m, m))
        vals = vals.reshape(tp.values.shape)
        if mask is None:  # every pixel inside frame 1: the template's own validity only
            r = (vals - tp.values) * tp.w0
            n_w, hess = tp.n0, tp.hess
            a = hess + jax.vmap(jnp.diag)(1e-6 * d + eps[:, None])
        else:
            w = tp.w0 * mask.reshape(tp.w0.shape)
            r = (vals - tp.values) * w
            n_w = jnp.sum(w, axis=1) / tp.channels
            frac = n_w / jnp.maximum(tp.n0, 1.0)
            hess = tp.hess * frac[:, None, None]
            a = hess + jax.vmap(jnp.diag)(1e-6 * d * frac[:, None] + eps[:, None])
        grad = jnp.einsum("niq,nq->ni", tp.jac, r)
        dp = jax.vmap(solve3)(a, grad)
        r2 = jnp.sum(r * r, axis=1)
        ssd = r2 + tp.penalty * jnp.maximum(tp.n0 - n_w, 0.0)
        n_valid = jnp.round(n_w).astype(jnp.int32)
        ev = Evaluation(ssd, r2, n_valid, jnp.zeros_like(r2, f32), hess, grad)
        step = jnp.sqrt(jnp.sum(jnp.square(dp[:, :2]), axis=1))
        cur = (jnp.clip(delta, -m, m), -dp[:, 2], step, ev, jnp.clip(delta, -m, m) - dp[:, :2])
        if best is None:
            best = cur
        else:  # keep the evaluated iterate of least SSD (a safeguard against divergence)
            better = ev.ssd <= best[3].ssd
            best = jax.tree.map(
                lambda x, y, b=better: jnp.where(b.reshape((-1,) + (1,) * (x.ndim - 1)), x, y),
                cur, best)  # fmt: skip
        delta = cur[4]
    # the last step of the best iterate is applied unevaluated when small (gn_final_step)
    d_b, a_b, step, ev, nxt = best
    d = jnp.where((step < 0.5)[:, None], nxt, d_b)
    return jnp.clip(d, -m - 0.5, m + 0.5), jnp.where(step < 0.5, a_b, 0.0), step, ev


#: :func:`_flow_round`: when at most this fraction of the points has a rotation beyond the
#: shears' range (:func:`_shear_max_rad`), their grids are rotated by the range's limit (the
#: first-order estimate on top) instead of resampling every point by per-pixel gathers.
SHEAR_CLIP_FRACTION = 0.25


def _flow_round(img: Array, tp: _PointTemplate, window: tuple[int, int], pos: Array,
                alpha_r: Array, n_iters: int, rotated: bool, pad: int = 0):  # fmt: skip  # noqa: ANN202
    """:func:`_flow_round_grid` with the grid rotations ``alpha_r`` (N,) rad of a rotated round
    clipped to the shears' range when at most ``SHEAR_CLIP_FRACTION`` of the points exceed it
    (a few ill-determined rotation estimates, e.g. of edge-like patches, would otherwise send
    every point to the gathered path: 2-3x the call at 256 points). The returned rotation is
    relative to the given ``alpha_r``."""
    if not rotated:
        return _flow_round_grid(img, tp, window, pos, alpha_r, n_iters, rotated, pad)
    amax = _shear_max_rad(window)
    few = jnp.mean((jnp.abs(alpha_r) > amax).astype(jnp.float32)) <= SHEAR_CLIP_FRACTION
    alpha_g = jnp.where(few, jnp.clip(alpha_r, -amax, amax), alpha_r)
    p, a_x, step, ev = _flow_round_grid(img, tp, window, pos, alpha_g, n_iters, rotated, pad)
    return p, a_x + (alpha_g - alpha_r), step, ev


def _flow_round_grid(img: Array, tp: _PointTemplate, window: tuple[int, int], pos: Array,
                     alpha_r: Array, n_iters: int, rotated: bool, pad: int = 0):  # fmt: skip  # noqa: ANN202
    """One round at one level from the grid centres ``pos`` (N, 2), level px: slices (rotated by
    ``alpha_r`` with shears when ``rotated``) when every block stays inside the frame, bilinear
    gathers otherwise (``pad > 0``: ``img`` has a zero margin of ``pad`` px, always sliced,
    validity from the positions). Returns the new centres, the first-order rotation beyond
    ``alpha_r``, the last step length and the :class:`Evaluation`."""
    tw, th = window
    hw = (int(img.shape[0]) - 2 * pad, int(img.shape[1]) - 2 * pad)
    m = float(PATCH_MARGIN)
    half = np.array([(tw - 1) / 2.0, (th - 1) / 2.0], np.float32)
    h_ = half % 1.0
    origin = jnp.floor(pos - h_) + h_  # pixel-aligned grid centre; the rest is the shift
    c, s_ = jnp.cos(alpha_r), jnp.sin(alpha_r)
    e = pos - origin
    d0 = jnp.stack([c * e[:, 0] + s_ * e[:, 1], -s_ * e[:, 0] + c * e[:, 1]], 1)
    offs = jnp.asarray(template_offsets(window))

    def grid(d: Array) -> Array:  # (N, th, tw, 2) sample positions, unpadded level px
        q = offs[None] + d[:, None, :]
        xy = jnp.stack([origin[:, 0:1] + c[:, None] * q[..., 0] - s_[:, None] * q[..., 1],
                        origin[:, 1:2] + s_[:, None] * q[..., 0] + c[:, None] * q[..., 1]],
                       -1)  # fmt: skip
        return xy.reshape(-1, th, tw, 2)

    col = tp.colour

    def pm(mask: Array) -> Array:  # per-value validity of the (projected) samples
        return mask if col is None else mask[..., ::3]

    def gather(xy: Array) -> tuple[Array, Array]:
        v, ok = _grid_gather(img, xy)
        return _project(v, col), pm(ok)

    def gathered():  # noqa: ANN202
        return _gn_round(lambda d: gather(grid(d)), tp, d0, n_iters, m)

    if pad:
        if rotated:
            sl = _shear_sampler(img, origin + float(pad), window, PATCH_MARGIN, alpha_r,
                                colour=col)  # fmt: skip

            def g_pad(d: Array) -> tuple[Array, Array]:  # rotations beyond the shears' range
                return gather(grid(d) + float(pad))[0], pm(_grid_mask(grid(d), hw))

            d, a_x, step, ev = jax.lax.cond(
                jnp.all(jnp.abs(alpha_r) <= _shear_max_rad(window)),
                lambda: _gn_round(
                    lambda d: (sl(d), pm(_grid_mask(grid(d), hw))), tp, d0, n_iters, m
                ),  # fmt: skip
                lambda: _gn_round(g_pad, tp, d0, n_iters, m),
            )
        else:

            def sample(d: Array) -> tuple[Array, Array]:
                v = _slice_blocks(img, origin - half + d + float(pad), tw, th, col)
                return v, pm(_grid_mask(grid(d), hw))

            d, a_x, step, ev = _gn_round(sample, tp, d0, n_iters, m)
        new_pos = origin + jnp.stack([c * d[:, 0] - s_ * d[:, 1], s_ * d[:, 0] + c * d[:, 1]], 1)
        return new_pos, a_x, step, ev

    def sliced():  # noqa: ANN202
        if rotated:
            sl = _shear_sampler(img, origin, window, PATCH_MARGIN, alpha_r, colour=col)
            return _gn_round(lambda d: (sl(d), None), tp, d0, n_iters, m)
        return _gn_round(lambda d: (_slice_blocks(img, origin - half + d, tw, th, col), None),
                         tp, d0, n_iters, m)  # fmt: skip

    def finish(r):  # noqa: ANN001, ANN202
        d, a_x, step, ev = r
        new_pos = origin + jnp.stack([c * d[:, 0] - s_ * d[:, 1], s_ * d[:, 0] + c * d[:, 1]], 1)
        return new_pos, a_x, step, ev

    def padded():  # noqa: ANN202 - a block would leave the frame: slices of a zero-bordered
        # copy (validity from the positions) instead of per-pixel gathers for every point
        mp = max(window) + PATCH_MARGIN + SHEAR_PAD + 3
        ip, _ = _materialise((jnp.pad(img, ((mp, mp), (mp, mp), (0, 0))), pos))
        return _flow_round_grid(ip, tp, window, pos, alpha_r, n_iters, rotated, mp)

    pad = float(SHEAR_PAD + 1) if rotated else 1.0
    inside = _blocks_inside(origin - half, hw, tw, th, m + pad)
    if th + 2 + 2 * (m + pad) > hw[0] or tw + 2 + 2 * (m + pad) > hw[1]:
        return finish(gathered())  # the frame is smaller than one block
    if rotated:
        rot_ok = jnp.all(jnp.abs(alpha_r) <= _shear_max_rad(window))
        return jax.lax.cond(
            inside & rot_ok,
            lambda: finish(sliced()),
            lambda: jax.lax.cond(rot_ok, padded, lambda: finish(gathered())),
        )
    return jax.lax.cond(inside, lambda: finish(sliced()), padded)


def point_flow(
    pyr0: tuple[Array, ...],
    pyr1: tuple[Array, ...],
    points_xy: Array,
    init: Array,
    config: FlowConfig,
    n_lv: Array | None = None,
) -> tuple[SearchResult, Template]:
    """Fast coarse-to-fine flow of N points from frame 0 to frame 1 (the engine of
    :func:`jvslam.flow.flow_at_points`). ``pyr0[0]``, ``pyr1[0]``: float32 in [0, 1] or the
    (H, W, 3) uint8 frames (only the blocks read are converted, :func:`_unit`).

    Per pyramid level ``L - 1 .. 0`` (``L = config.point_levels``): frame 0's template at the
    point (``config.window``; ``fine_window`` at level 0) and ``point_track_iters_at(level)``
    inverse-compositional Gauss-Newton steps of frame 1's grid, on a grid rotated by the current
    rotation (shears) where that exceeds ``point_rectify_deg``; at level 0 one more round
    (``point_rot_iters`` steps) on the grid rotated by the estimate when any point's rotation
    estimate moved by more than ``point_rectify_deg`` (``point_rounds >= 2``). Levels >= 1
    get a zero margin so that every point is sliced; level 0 is sliced, from a zero-bordered
    copy of the frame (validity from the positions) when a point's block would leave it
    (``lax.cond``); per-pixel gathers only for rotations beyond the shears' range (when more
    than ``SHEAR_CLIP_FRACTION`` of the points exceed it; otherwise their grids are clipped to
    it). ``config.point_colour``: RGB, or each point's template and samples projected on one
    colour direction (``"project"``: its own, :func:`_colour_direction`; ``"grey"``) and
    matched as one channel. Steps are clipped to ``PATCH_MARGIN`` px
    per round. With ``n_lv`` (N,) int32, a
    point uses only its finest ``n_lv`` levels and a coarse level runs only when some point needs
    it (``lax.cond``; missing pyramid levels are built from the finest given one inside).

    Returns the :class:`~._search.SearchResult` (params ``(tx, ty, alpha)`` level-0 px / rad,
    ``failed`` = last step > ``gn_fail_step``) and frame 0's level-0 :class:`Template` (for the
    quality measures).
    """
    f32 = jnp.float32
    pts = jnp.asarray(points_xy, f32)
    init = jnp.asarray(init, f32)
    n = pts.shape[0]
    finite = jnp.all(jnp.isfinite(pts), axis=1) & jnp.all(jnp.isfinite(init), axis=1)
    pts = jnp.where(finite[:, None], pts, 0.0)
    init = jnp.where(finite[:, None], init, 0.0)
    windows = _level_windows(config)
    thr = float(np.radians(config.point_rectify_deg))
    proj = config.point_colour
    n_levels = config.point_levels if n_lv is not None else min(config.point_levels, len(pyr1))
    pos, alpha = pts + init[:, :2], init[:, 2]
    for lv in range(n_levels - 1, 0, -1):
        s = float(2**lv)
        use = jnp.ones(n, bool) if n_lv is None else n_lv > lv

        def run(pos=pos, alpha=alpha, lv=lv, s=s, n_iters=config.point_track_iters_at(lv)):  # noqa: ANN202
            wl = windows[lv]
            mp = max(wl) + PATCH_MARGIN + SHEAR_PAD + 3  # zero margin: every block sliced
            # materialised once (fused into the block gathers, XLA:CPU would recompute the
            # pyramid level per gathered pixel and iteration: ~6 ms per level for 64 points;
            # lax.optimization_barrier does not prevent that on XLA:CPU)
            i0, i1 = _materialise(
                tuple(jnp.pad(_level_image(p_, lv), ((mp, mp), (mp, mp), (0, 0)))
                      for p_ in (pyr0, pyr1)))  # fmt: skip
            tp = _point_template(i0, pts / s, wl, config, mp, proj)
            a_r = jnp.where(jnp.abs(alpha) > thr, alpha, 0.0)
            p, a_x, _, _ = jax.lax.cond(
                jnp.any(a_r != 0.0),
                lambda: _flow_round(i1, tp, wl, pos / s, a_r, n_iters, True, mp),
                lambda: _flow_round(i1, tp, wl, pos / s, a_r, n_iters, False, mp),
            )
            return p * s, a_r + a_x

        if n_lv is None:
            p_l, a_l = run()
        else:
            p_l, a_l = jax.lax.cond(jnp.any(use), run, lambda pos=pos, alpha=alpha: (pos, alpha))
        pos = jnp.where(use[:, None], p_l, pos)
        alpha = jnp.where(use, a_l, alpha)
    # level 0 as given (uint8 or float): the samplers convert only the blocks they read
    i0, i1 = jnp.asarray(pyr0[0]), jnp.asarray(pyr1[0])
    tp = _point_template(i0, pts, windows[0], config, 0, proj)
    n_it = config.point_track_iters_at(0)

    def fine(pos: Array, a_r: Array, n_it: int = n_it):  # noqa: ANN202
        return jax.lax.cond(
            jnp.any(a_r != 0.0),
            lambda: _flow_round(i1, tp, windows[0], pos, a_r, n_it, True),
            lambda: _flow_round(i1, tp, windows[0], pos, a_r, n_it, False),
        )

    a_r = jnp.where(jnp.abs(alpha) > thr, alpha, 0.0)
    pos, a_x, step, ev = fine(pos, a_r)
    alpha = a_r + a_x
    if config.point_rounds >= 2:
        a_r2 = jnp.where(jnp.abs(alpha) > thr, alpha, 0.0)
        again = jnp.any(jnp.abs(a_r2 - a_r) > thr)
        n_rot = config.point_rot_iters
        pos, alpha, step, ev = jax.lax.cond(
            again,
            lambda: (lambda r: (r[0], a_r2 + r[1], r[2], r[3]))(fine(pos, a_r2, n_rot)),
            lambda: (pos, alpha, step, ev),
        )
    params = jnp.concatenate([pos - pts, alpha[:, None]], 1)
    params = jnp.where(finite[:, None], jnp.nan_to_num(params), 0.0)
    res = SearchResult(params, ev.ssd, jnp.full(n, n_it, jnp.int32), step > config.gn_fail_step,
                       jnp.zeros(n, f32), ev)  # fmt: skip
    p, ch = windows[0][0] * windows[0][1], tp.channels
    w0 = tp.w0[:, ::ch] > 0
    tmpl = Template(pts, tp.values.reshape(n, p, ch), w0, tp.penalty,
                    jnp.zeros((n, p, 2), f32))  # fmt: skip
    return res, tmpl
