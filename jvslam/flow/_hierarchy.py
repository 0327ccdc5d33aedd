"""Hierarchical (coarse-to-fine) window flow over the whole image, and flow at given points.

Window levels ``k = 0 .. n_levels-1`` tile the image into ``2**k x 2**k`` windows (one window
for the whole image at ``k = 0``; 32x32 windows of 20x15 px on a 640x480 frame at ``k = 5``).
Window level ``k`` is matched on pyramid level ``p = n_levels - 1 - k`` with a template of
``config.window`` pixels of that level, so each template has the same pixel count (~300) and
covers exactly its window when the image size is ``2**(n_levels-1) * window`` (640x480 for the
defaults). For other sizes (e.g. 584x388 Middlebury) the window centres still tile the image
regularly (centre of window ``(i, j)`` at ``((i + 0.5) W / n - 0.5, (j + 0.5) H / n - 0.5)`` in
level-0 px) and the fixed-size templates overlap their neighbours slightly (or leave small
gaps); template pixels that fall outside frame 0 at coarse levels are ignored.

Each window's four children start from the parent's motion: with the parent's translation
``t`` (level-0 px), rotation ``alpha`` and the child-centre offset ``o`` from the parent centre,
the child's translation is ``t + R(alpha) o - o`` (then divided by ``2**p`` of the child's
level, i.e. doubled per level going finer) and its rotation ``alpha``.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._config import FlowConfig
from ._inverse_compositional import inverse_compositional
from ._points import levels_for_radius, point_flow, search_radius
from ._pyramid import build_pyramid, pyramid_shapes, to_float_image
from ._quality import MatchQuality, combined_quality, match_quality, median_test
from ._search import SearchResult, descent, gauss_newton, particles
from ._template import (
    Template,
    interpolation_bias,
    lock_maps,
    make_template,
    rotation_2d,
    ssd_of,
    template_offsets,
)

Array = jax.Array


class LevelResult(NamedTuple):
    """Result of one window level of the hierarchy (for plots and diagnostics).

    Attributes: centers (n, 2) level-0 px; flow (n, 2) level-0 px; alpha (n,) rad; ssd (n,);
    quality (n,); pyr_level: pyramid level matched (int, static).
    """

    centers: Array
    flow: Array
    alpha: Array
    ssd: Array
    quality: Array


class FlowResult(eqx.Module):
    """Per-window flow from frame 0 to frame 1 (a PyTree).

    Attributes:
        centers: (N, 2) window centres in frame-0 pixels (x right, y down, pixel centres at
            integers, OpenCV convention).
        flow: (N, 2) displacement of the window centre from frame 0 to frame 1, px.
        alpha: (N,) rotation of the window about its centre, rad (+x towards +y).
        ssd: (N,) SSD at the optimum (incl. out-of-image penalties, [0,1]^2 units).
        n_valid: (N,) int32 template pixels compared inside both frames.
        quality: (N,) in [0, 1] from the flow covariance (see :mod:`._quality`).
        q2: (N,) the original heuristic Q2 (0 where the strategy has no path).
        zncc: (N,) ZNCC at the optimum (0 unless ``FlowConfig.zncc``).
        median_residual: (N,) normalised median test of the window against its 8 neighbours
            (:func:`~._quality.median_test`; > 2 = outlier; 0 for :func:`flow_at_points`).
        cov: (N, 2, 2) flow covariance, level-0 px^2.
        n_steps: (N,) int32 iterations used at the last level.
        failed: (N,) bool, the window's flow is not to be trusted: not ``determinable`` or
            ``combined_quality(quality, median_residual) < FlowConfig.fail_quality`` (for
            :func:`flow_at_points`, where there are no neighbours, ``quality <
            fail_quality``). Chosen to separate windows with EPE > 1 px from the others
            (docs/flow.md, "The `failed` flag").
        not_converged: (N,) bool, the last LM step was longer than ``gn_fail_step`` (the
            descent: it hit ``max_steps``); what ``failed`` meant before: weak evidence of a
            bad window (ROC AUC 0.6 for EPE > 1 px), most such windows are fine.
        determinable: (N,) bool, the match constrains both flow components.
        levels: per window level (coarsest first) :class:`LevelResult`; empty for
            :func:`flow_at_points`.
        grid_shape: (rows, cols) of the window grid (static), ``(N, 1)`` for points.
    """

    centers: Array
    flow: Array
    alpha: Array
    ssd: Array
    n_valid: Array
    quality: Array
    q2: Array
    zncc: Array
    median_residual: Array
    cov: Array
    n_steps: Array
    failed: Array
    not_converged: Array
    determinable: Array
    levels: tuple[LevelResult, ...] = ()
    grid_shape: tuple[int, int] = eqx.field(static=True, default=(0, 0))


def window_centers(hw: tuple[int, int], n_side: int) -> np.ndarray:
    """(n_side**2, 2) float32 centres (x, y) of an ``n_side x n_side`` tiling, level-0 px,
    row-major (row = y index)."""
    h, w = hw
    cx = (np.arange(n_side) + 0.5) * (w / n_side) - 0.5
    cy = (np.arange(n_side) + 0.5) * (h / n_side) - 0.5
    gx, gy = np.meshgrid(cx, cy)
    return np.stack([gx.ravel(), gy.ravel()], axis=-1).astype(np.float32)


def _search(
    config: FlowConfig,
    img1: Array,
    tmpl: Template,
    init: Array,
    key: Array,
    n_iters: int,
    with_zncc: bool = True,
) -> SearchResult:
    if config.strategy == "gauss_newton" and config.gn_variant == "inverse_compositional":
        return inverse_compositional(
            img1,
            tmpl,
            init,
            n_iters,
            config.window,
            config.gn_lambda0,
            config.gn_tol,
            config.rot_radius,
            config.gn_fail_step,
            config.gn_final_step,
            with_zncc,
        )
    if config.strategy == "gauss_newton":
        return gauss_newton(
            img1,
            tmpl,
            init,
            n_iters,
            config.gn_lambda0,
            config.gn_tol,
            config.rot_radius,
            config.gn_fail_step,
            config.jacobian,
            config.gn_final_step,
        )
    if config.strategy == "descent":
        return descent(
            img1,
            tmpl,
            init,
            key,
            config.max_steps,
            config.stop_step,
            config.step0,
            config.fd_step_t,
            config.fd_step_alpha,
            config.worse_factor,
            config.restart_radius,
        )
    return particles(
        img1,
        tmpl,
        init,
        key,
        config.n_particles,
        config.n_rounds,
        config.particle_spread,
        config.particle_shrink,
    )


def _match_level(
    img0: Array,
    img1: Array,
    centers_l: Array,
    init_l: Array,
    keys: Array,
    config: FlowConfig,
    n_iters: int,
    level_scale: float,
    on_pixels: bool = False,
    with_zncc: bool = True,
    lock_correct: bool = False,
) -> tuple[SearchResult, MatchQuality]:
    """Match all windows of one level (vmap over windows); centres and params in level px.

    ``on_pixels`` (static): every template pixel of every window lies on a pixel centre
    (see :func:`_on_pixels`), so templates are read without interpolation. ``with_zncc``
    (static): compute the ZNCC (only the last level reports it; the IC search skips it
    otherwise). ``lock_correct`` (static): subtract the bilinear sampling's bias
    (:func:`~._template.interpolation_bias`) from the translation (inverse-compositional LM
    only; the finest level)."""
    lock_correct = (
        lock_correct
        and config.strategy == "gauss_newton"
        and config.gn_variant == "inverse_compositional"
    )

    def one(c: Array, p0: Array, key: Array) -> tuple[SearchResult, MatchQuality]:
        tmpl = make_template(
            img0, c, config.window, config.out_penalty_factor, config.out_penalty_floor, on_pixels
        )
        if p0.ndim == 2:
            p0 = _pick_start(img1, tmpl, p0, config)
        res = _search(config, img1, tmpl, p0, key, n_iters, with_zncc)
        q = match_quality(
            res,
            tmpl,
            level_scale,
            config.sigma_floor,
            config.quality_scale,
            config.min_valid_fraction,
            config.min_grad,
        )
        return res, q

    res, q = jax.vmap(one)(centers_l, init_l, keys)
    if lock_correct:
        b = interpolation_bias(lock_maps(img0), centers_l, res.params, config.window, on_pixels)
        res = res._replace(params=res.params - jnp.pad(b, ((0, 0), (0, 1))))
    return res, q


#: The coarsest pyramid level must keep at least this many pixels per side.
MIN_COARSE_PX = 2


def max_levels(hw: tuple[int, int]) -> int:
    """The most window levels an (H, W) image supports (coarsest pyramid level >= 2 px)."""
    n = 1
    while min(pyramid_shapes(hw, n + 1)[-1]) >= MIN_COARSE_PX:
        n += 1
    return n


def _check_size(hw: tuple[int, int], n_levels: int) -> None:
    """ValueError when an (H, W) image is too small for ``n_levels`` window levels."""
    coarse = pyramid_shapes(hw, n_levels)[-1]
    if min(coarse) < MIN_COARSE_PX:
        raise ValueError(
            f"image {hw[1]}x{hw[0]} px is too small for n_levels={n_levels} (the coarsest "
            f"pyramid level would be {coarse[1]}x{coarse[0]} px); use n_levels <= "
            f"{max_levels(hw)} (jvslam flow --levels)"
        )


def _subsample_index(window: tuple[int, int], stride: int) -> np.ndarray:
    """Indices into a ``window`` template (row-major) of every ``stride``-th pixel in x and y
    (the grid centred in each stride cell)."""
    tw, th = window
    rows, cols = np.meshgrid(np.arange(th), np.arange(tw), indexing="ij")
    keep = (rows % stride == stride // 2) & (cols % stride == stride // 2)
    return np.flatnonzero(keep.ravel())


def _pick_start(img1: Array, tmpl: Template, cands: Array, config: FlowConfig) -> Array:
    """The (3,) start among (K, 3) candidate hypotheses (level px, own parent's first).

    Each candidate's SSD is taken on every ``neighbour_stride``-th template pixel (~35 of
    300 px for the default 3: enough to tell a wrong basin from a right one); another
    parent's prediction replaces the own parent's only when its SSD is below
    ``neighbour_margin`` times the own one (within the noise the own parent is the better
    start: it saw this window's pixels).
    """
    sub = _subsample_index(config.window, config.neighbour_stride)
    coarse = Template(
        tmpl.center, tmpl.values[sub], tmpl.valid0[sub], tmpl.penalty, tmpl.offsets[sub]
    )
    ssd = jax.vmap(lambda p: ssd_of(img1, coarse, p)[0])(cands)
    ssd = ssd.at[0].multiply(config.neighbour_margin)
    return cands[jnp.argmin(ssd)]


def _on_pixels(centers_l: np.ndarray, window: tuple[int, int]) -> bool:
    """True when ``centers_l + template_offsets(window)`` are all integers (static check)."""
    pts = centers_l.astype(np.float64)[:, None, :] + template_offsets(window)[None]
    return bool(np.all(np.abs(pts - np.round(pts)) < 1e-4))


# Parents whose predictions a child compares: its own, then the nearest other parents beside
# it (x), above/below it (y) and diagonally, as steps towards the child's quadrant.
_PARENT_STEPS = ((0, 0), (1, 0), (0, 1), (1, 1))


def _children_init(
    params0: Array,
    centers_parent: np.ndarray,
    n_parent: int,
    centers_child: np.ndarray,
    neighbours: bool = False,
) -> Array:
    """Children's initial (tx, ty, alpha) in level-0 px from the parents' level-0 params.

    A parent with motion ``(t, alpha)`` predicts ``t + R(alpha) o - o, alpha`` for a window at
    offset ``o`` from its centre (exact for a rigid image motion). Returns (n_child, 3) from
    each child's own parent, or with ``neighbours`` (n_child, 4, 3): the own parent's
    prediction first, then those of the three other parents nearest to the child (clamped at
    the border, where they repeat the own parent's).
    """
    n_child = 2 * n_parent
    col, row = np.meshgrid(np.arange(n_child), np.arange(n_child))
    col, row = col.ravel(), row.ravel()
    step_c, step_r = 2 * (col % 2) - 1, 2 * (row % 2) - 1  # towards the child's quadrant
    preds = []
    for dc, dr in _PARENT_STEPS if neighbours else _PARENT_STEPS[:1]:
        q_row = np.clip(row // 2 + dr * step_r, 0, n_parent - 1)
        q_col = np.clip(col // 2 + dc * step_c, 0, n_parent - 1)
        q = q_row * n_parent + q_col
        par = params0[q]
        o = jnp.asarray(centers_child - centers_parent[q])
        rot = jax.vmap(rotation_2d)(par[:, 2])
        t = par[:, :2] + jnp.einsum("nij,nj->ni", rot, o) - o
        preds.append(jnp.concatenate([t, par[:, 2:3]], axis=1))
    return jnp.stack(preds, axis=1) if neighbours else preds[0]


def _result(
    centers0: Array,
    res: SearchResult,
    q: MatchQuality,
    scale: float,
    levels: tuple,
    grid_shape: tuple[int, int],
    fail_quality: float,
    median_residual: Array | None = None,
) -> FlowResult:
    if median_residual is None:
        median_residual = jnp.zeros_like(q.quality)
    failed = ~q.determinable | (combined_quality(q.quality, median_residual) < fail_quality)
    return FlowResult(
        centers=centers0,
        flow=res.params[:, :2] * scale,
        alpha=res.params[:, 2],
        ssd=res.ssd,
        n_valid=q.n_valid,
        quality=q.quality,
        q2=res.q2,
        zncc=q.zncc,
        median_residual=median_residual,
        cov=q.cov,
        n_steps=res.n_steps,
        failed=failed,
        not_converged=res.failed,
        determinable=q.determinable,
        levels=levels,
        grid_shape=grid_shape,
    )


def _hierarchical_flow_pyr(
    pyr0: tuple[Array, ...],
    pyr1: tuple[Array, ...],
    config: FlowConfig,
    key: Array,
    init: Array,
) -> FlowResult:
    n_levels = config.n_levels
    if len(pyr0) < n_levels or len(pyr1) < n_levels:
        raise ValueError(f"pyramids need {n_levels} levels, got {len(pyr0)} and {len(pyr1)}")
    hw = tuple(int(s) for s in pyr0[0].shape[:2])
    _check_size(hw, n_levels)
    params0 = jnp.broadcast_to(jnp.asarray(init, jnp.float32), (1, 3))
    levels = []
    prev_centers = None
    for k in range(n_levels):
        n_side = 2**k
        p = n_levels - 1 - k
        scale = float(2**p)
        centers0 = window_centers(hw, n_side)
        if k > 0:
            params0 = _children_init(
                params0,
                prev_centers,
                n_side // 2,
                centers0,
                neighbours=k >= n_levels - config.neighbour_levels,
            )
        init_l = params0 * jnp.array([1.0 / scale, 1.0 / scale, 1.0], jnp.float32)
        key, sub = jax.random.split(key)
        keys = jax.random.split(sub, n_side * n_side)
        cfg = config.finest() if k == n_levels - 1 else config
        res, q = _match_level(
            pyr0[p],
            pyr1[p],
            jnp.asarray(centers0 / scale),
            init_l,
            keys,
            cfg,
            config.iters_at(k),
            scale,
            _on_pixels(centers0 / scale, cfg.window),
            k == n_levels - 1 and config.zncc,
            k == n_levels - 1 and config.lock_correction,
        )
        params0 = res.params * jnp.array([scale, scale, 1.0], jnp.float32)
        levels.append(
            LevelResult(jnp.asarray(centers0), params0[:, :2], params0[:, 2], res.ssd, q.quality)
        )
        prev_centers = centers0
    flow = res.params[:, :2]
    r = median_test(flow, (n_side, n_side), q.determinable)
    return _result(
        jnp.asarray(centers0),
        res,
        q,
        1.0,
        tuple(levels),
        (n_side, n_side),
        config.fail_quality,
        r,
    )


@eqx.filter_jit
def hierarchical_flow_pyr(
    pyr0: tuple[Array, ...],
    pyr1: tuple[Array, ...],
    config: FlowConfig = FlowConfig(),
    key: Array | None = None,
    init: Array | None = None,
) -> FlowResult:
    """:func:`hierarchical_flow` on pyramids built by :func:`build_pyramid` (>= n_levels)."""
    key = jax.random.PRNGKey(0) if key is None else key
    init = jnp.zeros(3, jnp.float32) if init is None else init
    return _hierarchical_flow_pyr(pyr0, pyr1, config, key, init)


@eqx.filter_jit
def hierarchical_flow(
    img0_rgb: Array,
    img1_rgb: Array,
    config: FlowConfig = FlowConfig(),
    key: Array | None = None,
    init: Array | None = None,
) -> FlowResult:
    """Coarse-to-fine window flow from frame 0 to frame 1 (one jit over the whole hierarchy).

    Args:
        img0_rgb, img1_rgb: (H, W, 3) RGB, uint8 or float32 in [0, 1].
        config: static settings (:class:`FlowConfig`).
        key: PRNG key for the random parts of the descent/particle strategies (default key 0).
        init: (3,) initial ``(tx, ty, alpha)`` of the whole image, level-0 px and rad
            (default 0), e.g. predicted from the gyro.

    Returns:
        :class:`FlowResult` of the ``4**(n_levels-1)`` finest windows (row-major grid), with
        the per-level results in ``levels``.
    """
    key = jax.random.PRNGKey(0) if key is None else key
    init = jnp.zeros(3, jnp.float32) if init is None else jnp.asarray(init, jnp.float32)
    pyr0 = build_pyramid(img0_rgb, config.n_levels)
    pyr1 = build_pyramid(img1_rgb, config.n_levels)
    return _hierarchical_flow_pyr(pyr0, pyr1, config, key, init)


@eqx.filter_jit
def flow_at_points(
    pyr0: tuple[Array, ...],
    pyr1: tuple[Array, ...],
    points_xy: Array,
    init: Array,
    config: FlowConfig = FlowConfig(),
    key: Array | None = None,
    search_cov: Array | None = None,
    n_sigma: float = 3.0,
) -> FlowResult:
    """Refine the flow of windows centred at given points only (partial image analysis).

    A short coarse-to-fine on the same centre: pyramid levels ``config.point_levels - 1 ... 0``
    with a ``config.window`` template at each level (``fine_window`` at level 0; coarser
    levels see a larger neighbourhood and have a proportionally larger capture range). With
    ``search_cov`` or ``config.point_slices`` by :func:`jvslam.flow._points.point_flow`
    (block slices, ``point_track_iters`` Gauss-Newton steps per level, a rotated round at
    level 0; RGB, or one projected channel per point with ``point_colour="project"``, ~2x
    faster); otherwise,
    and for other strategies / ``zncc`` / ``lock_correction``, by the hierarchy's per-window
    matcher (``point_gn_iters`` iterations per level).

    Args:
        pyr0, pyr1: pyramids of both frames (:func:`build_pyramid`); a level may also be the
            (H, W, 3) uint8 frame itself (0..255): the block-slice path then converts only the
            blocks it reads, not the frame (the per-window path converts the levels). Without
            ``search_cov`` the levels used are ``min(point_levels, len(pyr0), len(pyr1))``;
            with it, levels beyond the ones given are built inside, only when a point needs
            them (so ``(img,)`` suffices when every search ellipse is small).
        points_xy: (N, 2) window centres in frame-0 level-0 px.
        init: (N, 3) initial ``(tx, ty, alpha)``, level-0 px and rad (e.g. the EKF prediction).
        config: static settings. key: PRNG key for the descent/particle strategies.
        search_cov: optional (N, 2, 2) covariance of the predicted flow ``init[:, :2]``,
            level-0 px^2: each point uses pyramid level ``l >= 1`` only when its ``n_sigma``
            semi-major axis exceeds ``point_capture_px * 2**(l - 1)``
            (:func:`~jvslam.flow.levels_for_radius`), as :func:`track_point_templates`
            (selects the block-slice path; ignored by the other strategies, ``zncc`` and
            ``lock_correction``, which use the per-window path).
        n_sigma: see ``search_cov``.

    Returns:
        :class:`FlowResult` with ``centers = points_xy`` (no per-level results).
    """
    pts = jnp.asarray(points_xy, jnp.float32)
    params0 = jnp.asarray(init, jnp.float32)
    n = pts.shape[0]
    fast = (
        (config.point_slices or search_cov is not None)
        and config.strategy == "gauss_newton"
        and config.gn_variant == "inverse_compositional"
        and not config.zncc
        and not config.lock_correction
    )
    if fast:
        n_lv = None
        if search_cov is not None:
            cov = jnp.asarray(search_cov, jnp.float32)
            cov = jnp.where(jnp.all(jnp.isfinite(cov), axis=(1, 2))[:, None, None], cov,
                            jnp.eye(2, dtype=jnp.float32))  # fmt: skip
            cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2)) + 1e-6 * jnp.eye(2, dtype=jnp.float32)
            n_lv = levels_for_radius(search_radius(cov, n_sigma), config)
        res, tmpl = point_flow(pyr0, pyr1, pts, params0, config, n_lv)
        q = jax.vmap(
            lambda r, t: match_quality(
                r,
                t,
                1.0,
                config.sigma_floor,
                config.quality_scale,
                config.min_valid_fraction,
                config.min_grad,
            )  # fmt: skip
        )(res, tmpl)
        return _result(pts, res, q, 1.0, (), (n, 1), config.fail_quality)
    key = jax.random.PRNGKey(0) if key is None else key
    pyr0, pyr1 = (tuple(to_float_image(p) for p in pyr) for pyr in (pyr0, pyr1))
    n_lv = min(config.point_levels, len(pyr0), len(pyr1))
    for i, p in enumerate(range(n_lv - 1, -1, -1)):
        scale = float(2**p)
        sv = jnp.array([1.0 / scale, 1.0 / scale, 1.0], jnp.float32)
        key, sub = jax.random.split(key)
        res, q = _match_level(
            pyr0[p],
            pyr1[p],
            pts / scale,
            params0 * sv,
            jax.random.split(sub, n),
            config.finest() if p == 0 else config,
            config.point_iters_at(i),
            scale,
            False,
            p == 0 and config.zncc,
            p == 0 and config.lock_correction,
        )
        params0 = res.params / sv
    return _result(pts, res, q, 1.0, (), (n, 1), config.fail_quality)
