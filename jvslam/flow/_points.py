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
- per level, inverse-compositional Levenberg-Marquardt on ``(tx, ty, alpha)`` (the template
  may have rotated since it was stored), batched over the points, stopping as soon as every
  point's step is below ``gn_tol`` (a ``while_loop`` over the batch);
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
from ._inverse_compositional import TemplateJacobian, _compose_inverse, _evaluate_ic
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


class _LM(NamedTuple):
    cand: Array  # (N, 3)
    best: Array  # (N, 3)
    ev: Evaluation  # batched, at best
    lam: Array  # (N,)
    active: Array  # (N,)
    last_step: Array  # (N,)
    it: Array  # ()


def _lm_level(
    img: Array,
    tmpl: Template,
    tj: TemplateJacobian,
    init: Array,
    use: Array,
    n_iters: int,
    config: FlowConfig,
) -> tuple[Array, Evaluation, Array]:
    """Batched IC Levenberg-Marquardt at one level; stops when no point is active.

    ``tmpl``/``tj`` are batched (leading N), ``init`` (N, 3) level px, ``use`` (N,) bool
    (points that skip this level are inactive from the start). Returns the best params
    (N, 3), the evaluation there and the last proposed step length (px).
    """
    f32 = jnp.float32
    n = init.shape[0]
    scale = jnp.array([1.0, 1.0, config.rot_radius], f32)
    ev_one = jax.vmap(lambda t, j, p: _evaluate_ic(img, t, j, p, False))

    def body(st: _LM) -> _LM:
        ev = ev_one(tmpl, tj, st.cand)
        accept = st.active & (ev.ssd < st.ev.ssd)
        best = jnp.where(accept[:, None], st.cand, st.best)
        ev_b = jax.tree.map(
            lambda a, b: jnp.where(accept.reshape((n,) + (1,) * (a.ndim - 1)), a, b), ev, st.ev
        )
        lam = jnp.where(accept, jnp.maximum(st.lam / 3.0, 1e-7), jnp.minimum(st.lam * 4.0, 1e7))
        d = jnp.diagonal(ev_b.hess, axis1=1, axis2=2)
        eps = 1e-6 * jnp.sum(d, axis=1) / 3.0 + 1e-12
        a = ev_b.hess + jax.vmap(jnp.diag)(lam[:, None] * d + eps[:, None])
        delta = jax.vmap(solve3)(a, ev_b.grad)
        step = jnp.sqrt(jnp.sum(jnp.square(delta * scale), axis=1))
        last = jnp.where(st.active, step, st.last_step)
        active = st.active & (step >= config.gn_tol)
        cand = jnp.where(active[:, None], jax.vmap(_compose_inverse)(best, delta), best)
        return _LM(cand, best, ev_b, lam, active, last, st.it + 1)

    ev0 = Evaluation(
        jnp.full(n, jnp.inf, f32),
        jnp.zeros(n, f32),
        jnp.zeros(n, jnp.int32),
        jnp.zeros(n, f32),
        jnp.zeros((n, 3, 3), f32),
        jnp.zeros((n, 3), f32),
    )
    st = _LM(init, init, ev0, jnp.full(n, config.gn_lambda0, f32), use, jnp.zeros(n, f32),
             jnp.zeros((), jnp.int32))  # fmt: skip
    if n_iters == 1:
        st = body(st)
    else:
        st = jax.lax.while_loop(lambda s: (s.it < n_iters) & jnp.any(s.active), body, st)
    best = st.best
    if config.gn_final_step:  # the last proposed step, when small, applied unevaluated
        best = jnp.where((use & (st.last_step < 0.5))[:, None], st.cand, best)
    return best, st.ev, st.last_step


@eqx.filter_jit
def track_point_templates(
    pyr: tuple[Array, ...],
    templates: PointTemplates,
    predicted_xy: Array,
    search_cov: Array,
    config: FlowConfig = FlowConfig(),
    n_sigma: float = 3.0,
) -> PointTrack:
    """Match stored templates in a frame, each from its prediction, inside its search ellipse.

    Args:
        pyr: pyramid of the current frame (:func:`~jvslam.flow.build_pyramid`, at least
            ``config.point_levels`` levels).
        templates: :class:`PointTemplates` of N points (from :func:`extract_point_templates`).
        predicted_xy: (N, 2) predicted positions in the current frame, level-0 px.
        search_cov: (N, 2, 2) covariance of the prediction (e.g. the EKF innovation
            covariance), level-0 px^2; it sets the number of pyramid levels of each point and
            the gate.
        config: static settings (``point_levels``, ``point_capture_px``,
            ``point_track_iters``, ``point_min_quality``, LM settings).
        n_sigma: gate and search region, in standard deviations.

    Returns:
        :class:`PointTrack` (float32; ``status`` int32 :class:`~jvslam._status.Status` bits).
    """
    _check_pyramid(pyr, config, "track_point_templates")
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

    params = jnp.zeros((n, 3), f32)  # (tx, ty, alpha) from the prediction, level-0 px
    windows = _level_windows(config)
    last_step = jnp.zeros(n, f32)
    ev = None
    for lv in range(config.point_levels - 1, -1, -1):
        s = float(2**lv)
        lt = templates.levels[lv]
        offs = jnp.asarray(template_offsets(windows[lv]))
        tmpl = Template(pred / s, lt.values, lt.valid0, lt.penalty,
                        jnp.broadcast_to(offs, (n,) + offs.shape))  # fmt: skip
        tj = TemplateJacobian(lt.grad_x, lt.grad_y, lt.grad_a, lt.hess, lt.n0)
        use = ok_in & (n_lv > lv) if lv > 0 else ok_in
        init = params * jnp.array([1.0 / s, 1.0 / s, 1.0], f32)
        iters = config.point_track_iters_at(lv)

        def run(init=init, tmpl=tmpl, tj=tj, use=use, iters=iters, img=pyr[lv]):
            return _lm_level(jnp.asarray(img, f32), tmpl, tj, init, use, iters, config)

        if lv > 0:
            skip = (init, _empty_eval(n), jnp.zeros(n, f32))
            best, ev_l, step_l = jax.lax.cond(jnp.any(use), run, lambda skip=skip: skip)
        else:
            best, ev_l, step_l = run()
            ev, last_step, tmpl0 = ev_l, step_l, tmpl
        params = jnp.where(use[:, None], best * jnp.array([s, s, 1.0], f32), params)

    res = SearchResult(params, ev.ssd, jnp.zeros(n, jnp.int32), last_step > config.gn_fail_step,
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
