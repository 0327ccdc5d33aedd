"""Search strategies for one window: Levenberg-Marquardt, finite-difference descent, particles,
and the full error surface on a grid.

Every strategy is a pure function of one :class:`~jvslam.flow._template.Template` and frame 1 at
the same pyramid level, with a fixed amount of work (fixed iteration counts and an ``active``
mask), so it vmaps over windows without divergence. All keep the best hypothesis seen.
Parameters are ``(tx, ty, alpha)`` in px of the matched level and rad.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import safe_norm
from ._config import FlowConfig
from ._template import Evaluation, Template, evaluate, make_template, residuals, ssd_of

Array = jax.Array

#: unroll the LM iterations (XLA fuses across them; more compile time)
UNROLL = False


class SearchResult(NamedTuple):
    """Outcome of one window's search.

    Attributes:
        params: (3,) best ``(tx, ty, alpha)``.
        ssd: () SSD at ``params`` (incl. out-of-image penalties).
        n_steps: () int32 iterations / steps / rounds used.
        failed: () bool: descent hit ``max_steps``; LM's last proposed step longer than
            ``fail_step`` (``FlowConfig.gn_fail_step``).
        q2: () the original quality heuristic along the path (0 where no path exists).
        ev: :class:`~jvslam.flow._template.Evaluation` at ``params`` (``J^T J``, ZNCC, ...).
    """

    params: Array
    ssd: Array
    n_steps: Array
    failed: Array
    q2: Array
    ev: Evaluation


def linearize(img1: Array, tmpl: Template, params: Array) -> tuple[Array, Array, Array]:
    """Residuals (P, 3), their Jacobian (3P, 3) w.r.t. ``params`` (``jax.jacfwd``) and validity."""

    def fun(p: Array) -> tuple[Array, tuple[Array, Array]]:
        r, valid = residuals(img1, tmpl, p)
        return r.reshape(-1), (r, valid)

    jac, (r, valid) = jax.jacfwd(fun, has_aux=True)(params)
    return r, jac, valid


def solve3(a: Array, b: Array) -> Array:
    """Solve a 3x3 system by the adjugate (cheap under vmap); 0 where ``a`` is singular."""
    c0 = jnp.cross(a[1], a[2])
    c1 = jnp.cross(a[2], a[0])
    c2 = jnp.cross(a[0], a[1])
    det = jnp.dot(a[0], c0)
    adj = jnp.stack([c0, c1, c2], axis=1)  # inverse = adj / det
    ok = jnp.abs(det) > 1e-30
    x = (adj @ b) / jnp.where(ok, det, 1.0)
    return jnp.where(ok, x, jnp.zeros_like(x))


def _q2(g_start: Array, g_end: Array, sum_dn: Array) -> Array:
    """Q2 = abs(|g_end| - |g_start|) / sum_k |n_k - n_{k-1}| (guarded; 0 without any turn)."""
    num = jnp.abs(g_end - g_start)
    return jnp.where(sum_dn > 1e-6, num / jnp.maximum(sum_dn, 1e-6), 0.0)


def lm_loop(
    evaluate_fn,
    compose_fn,
    grad_sign: float,
    init: Array,
    scale: Array,
    tol: float,
    lambda0: float,
    n_iters: int,
    fail_step: float,
    final_step: bool,
) -> SearchResult:
    """Levenberg-Marquardt over (tx, ty, alpha) with a fixed iteration count, vmap-friendly.

    Shared by the forward-additive (:func:`gauss_newton`) and inverse-compositional searches:
    ``evaluate_fn(params) -> Evaluation`` (SSD, gradient, Gauss-Newton Hessian),
    ``compose_fn(best, delta)`` applies a step, and the damped step solves
    ``(H + lam diag(H)) delta = grad_sign * grad``. A candidate is accepted when its SSD is
    lower (lam / 3), otherwise lam * 4; iteration stops (mask) when the step, scaled by
    ``scale`` to pixels, is below ``tol``. Q2 bookkeeping runs along the accepted points. With
    ``final_step`` the last (unevaluated) step is applied when it is below 0.5 px.
    """

    def body(_, st):
        (cand, best, ev_b, lam, active, n_steps, sdn, g0, g1, n_prev, has_prev, last_step) = st
        ev = evaluate_fn(cand)
        accept = active & (ev.ssd < ev_b.ssd)
        best = jnp.where(accept, cand, best)
        ev_b = jax.tree.map(lambda a, b: jnp.where(accept, a, b), ev, ev_b)
        lam = jnp.where(accept, jnp.maximum(lam / 3.0, 1e-7), jnp.minimum(lam * 4.0, 1e7))
        # Q2 bookkeeping along the accepted points (SSD gradient = 2 J^T r).
        gn = safe_norm(ev.grad)
        n = ev.grad / jnp.where(gn > 0.0, gn, 1.0)
        sdn = sdn + jnp.where(accept & has_prev, safe_norm(n - n_prev), 0.0)
        g0 = jnp.where(accept & ~has_prev, 2.0 * gn, g0)
        g1 = jnp.where(accept, 2.0 * gn, g1)
        n_prev = jnp.where(accept, n, n_prev)
        has_prev = has_prev | accept
        d = jnp.diagonal(ev_b.hess)
        eps = 1e-6 * jnp.sum(d) / 3.0 + 1e-12
        delta = solve3(ev_b.hess + jnp.diag(lam * d + eps), grad_sign * ev_b.grad)
        step = safe_norm(delta * scale)
        n_steps = n_steps + active.astype(jnp.int32)
        last_step = jnp.where(active, step, last_step)
        active = active & (step >= tol)
        cand = jnp.where(active, compose_fn(best, delta), best)
        return (cand, best, ev_b, lam, active, n_steps, sdn, g0, g1, n_prev, has_prev, last_step)

    f32 = jnp.float32
    zero3 = jnp.zeros(3, f32)
    ev0 = Evaluation(
        jnp.array(jnp.inf, f32),
        jnp.array(0.0, f32),
        jnp.array(0, jnp.int32),
        jnp.array(0.0, f32),
        jnp.zeros((3, 3), f32),
        zero3,
    )
    st0 = (
        init,
        init,
        ev0,
        jnp.array(lambda0, f32),
        jnp.array(True),
        jnp.array(0, jnp.int32),
        jnp.array(0.0, f32),
        jnp.array(0.0, f32),
        jnp.array(0.0, f32),
        zero3,
        jnp.array(False),
        jnp.array(jnp.inf, f32),
    )
    st = jax.lax.fori_loop(0, n_iters, body, st0, unroll=UNROLL)
    (cand, best, ev_b, _, _, n_steps, sdn, g0, g1, _, _, last_step) = st
    failed = last_step > fail_step
    if final_step:
        best = jnp.where(last_step < 0.5, cand, best)
    return SearchResult(best, ev_b.ssd, n_steps, failed, _q2(g0, g1, sdn), ev_b)


def gauss_newton(
    img1: Array,
    tmpl: Template,
    init: Array,
    n_iters: int,
    lambda0: float = 1e-3,
    tol: float = 1e-3,
    rot_radius: float = 14.3,
    fail_step: float = 0.125,
    jacobian: str = "analytic",
    final_step: bool = True,
) -> SearchResult:
    """Levenberg-Marquardt on the Jacobian of the residual vector w.r.t. ``(tx, ty, alpha)``.

    Each iteration evaluates one candidate (residuals, ``H = J^T J``, ``g = J^T r``; ``J``
    analytic or by ``jax.jacfwd``, see :func:`~jvslam.flow._template.evaluate`). An improving
    candidate is accepted and the damping ``lambda`` divided by 3, otherwise ``lambda`` is
    multiplied by 4; the next candidate solves ``(H + lambda diag(H) + eps I) delta = -g`` at
    the best point. Converged when ``|delta|`` (rotation scaled by ``rot_radius`` px/rad)
    < ``tol`` px; ``failed`` when the last proposed step was still > ``fail_step`` px.
    With ``final_step`` the last proposed step is applied without evaluating it when it is
    shorter than 0.5 px (Gauss-Newton's usual trust in a small step; saves one template
    comparison per window); ``ssd`` and ``ev`` then refer to the last evaluated point.
    """
    init = jnp.asarray(init, dtype=jnp.float32)
    scale = jnp.array([1.0, 1.0, rot_radius], dtype=jnp.float32)

    return lm_loop(
        lambda cand: evaluate(img1, tmpl, cand, True, jacobian),
        lambda best, delta: best + delta,
        -1.0,
        init,
        scale,
        tol,
        lambda0,
        n_iters,
        fail_step,
        final_step,
    )


def _finish(img1: Array, tmpl: Template, params: Array) -> Evaluation:
    """Evaluation (with ``J^T J``) at the final hypothesis (one extra template comparison)."""
    return evaluate(img1, tmpl, params, True)


class DescentState(NamedTuple):
    p: Array
    step: Array
    n_prev: Array
    has_prev: Array
    best: Array
    best_ssd: Array
    start_ssd: Array
    g_start: Array
    g_end: Array
    sum_dn: Array
    active: Array
    converged: Array
    n_steps: Array
    key: Array


def _descent_scan(
    img1: Array,
    tmpl: Template,
    init: Array,
    key: Array,
    max_steps: int,
    stop_step: float,
    step0: float,
    fd_step_t: float,
    fd_step_alpha: float,
    worse_factor: float,
    restart_radius: float,
) -> tuple[DescentState, tuple[Array, Array, Array]]:
    f32 = jnp.float32
    rho = fd_step_t / fd_step_alpha  # px per rad: scaled coordinates u = (tx, ty, rho * alpha)
    to_params = jnp.array([1.0, 1.0, 1.0 / rho], f32)
    offs = jnp.asarray(
        np.array([[0, 0, 0], [fd_step_t, 0, 0], [0, fd_step_t, 0], [0, 0, fd_step_alpha]]), f32
    )
    ssd4 = jax.vmap(lambda q: ssd_of(img1, tmpl, q)[0])

    def step_fn(st: DescentState, _):
        s4 = ssd4(st.p[None, :] + offs)
        s0 = s4[0]
        g = (s4[1:] - s0) / fd_step_t  # gradient w.r.t. scaled coordinates
        gnorm = safe_norm(g)
        first = st.n_steps == 0
        better = st.active & (s0 < st.best_ssd)
        best = jnp.where(better, st.p, st.best)
        best_ssd = jnp.where(better, s0, st.best_ssd)
        start_ssd = jnp.where(first, s0, st.start_ssd)
        g_start = jnp.where(first, gnorm, st.g_start)
        g_end = jnp.where(st.active, gnorm, st.g_end)
        vanish = gnorm <= 1e-9 + 1e-7 * s0
        worse = s0 > worse_factor * start_ssd + 1e-12
        restart = st.active & (vanish | worse)
        n = g / jnp.where(gnorm > 0.0, gnorm, 1.0)
        dot = jnp.where(st.has_prev, jnp.dot(n, st.n_prev), 1.0)
        step = jnp.where(dot < 0.0, st.step * (1.0 + 2.0 * dot / 3.0), st.step)
        d = jnp.where(st.has_prev, n + st.n_prev, n)
        dn = safe_norm(d)
        d = jnp.where(dn > 1e-6, d / jnp.where(dn > 1e-6, dn, 1.0), n)
        conv_now = st.active & ~restart & (step < stop_step)
        move = st.active & ~restart & ~conv_now
        sum_dn = st.sum_dn + jnp.where(move & st.has_prev, safe_norm(n - st.n_prev), 0.0)
        key, sub = jax.random.split(st.key)
        jump = jax.random.uniform(sub, (3,), f32, -restart_radius, restart_radius) * to_params
        p = jnp.where(move, st.p - step * d * to_params, st.p)
        p = jnp.where(restart, best + jump, p)
        step = jnp.where(restart, jnp.asarray(step0, f32), step)
        has_prev = jnp.where(restart, False, st.has_prev | move)
        n_prev = jnp.where(move, n, st.n_prev)
        new = DescentState(
            p=p,
            step=step,
            n_prev=n_prev,
            has_prev=has_prev,
            best=best,
            best_ssd=best_ssd,
            start_ssd=start_ssd,
            g_start=g_start,
            g_end=g_end,
            sum_dn=sum_dn,
            active=st.active & ~conv_now,
            converged=st.converged | conv_now,
            n_steps=st.n_steps + st.active.astype(jnp.int32),
            key=key,
        )
        return new, (st.p, s0, st.active)

    init = jnp.asarray(init, f32)
    st0 = DescentState(
        p=init,
        step=jnp.asarray(step0, f32),
        n_prev=jnp.zeros(3, f32),
        has_prev=jnp.array(False),
        best=init,
        best_ssd=jnp.array(jnp.inf, f32),
        start_ssd=jnp.array(0.0, f32),
        g_start=jnp.array(0.0, f32),
        g_end=jnp.array(0.0, f32),
        sum_dn=jnp.array(0.0, f32),
        active=jnp.array(True),
        converged=jnp.array(False),
        n_steps=jnp.array(0, jnp.int32),
        key=key,
    )
    return jax.lax.scan(step_fn, st0, None, length=max_steps)


def descent(
    img1: Array,
    tmpl: Template,
    init: Array,
    key: Array,
    max_steps: int = 50,
    stop_step: float = 0.125,
    step0: float = 0.5,
    fd_step_t: float = 1.0 / 32.0,
    fd_step_alpha: float = float(np.radians(1.0 / 8.0)),
    worse_factor: float = 1.5,
    restart_radius: float = 1.0,
) -> SearchResult:
    """The original finite-difference gradient descent (2012 C++ method).

    Each step compares 4 templates: the current hypothesis and one forward step in ``tx``,
    ``ty`` (``fd_step_t`` px) and ``alpha`` (``fd_step_alpha`` rad). With ``n_k`` the normalised
    gradient (rotation scaled by ``rho = fd_step_t / fd_step_alpha`` px/rad), the step direction
    is ``-(n_k + n_{k-1})`` normalised; when ``n_k . n_{k-1} < 0`` the step length is multiplied
    by ``1 + 2 (n_k . n_{k-1}) / 3``. Stops when the step is below ``stop_step`` px; after
    ``max_steps`` steps without stopping the match is ``failed``. A vanishing gradient or an SSD
    above ``worse_factor`` times the starting one restarts from the best hypothesis plus a
    uniform random jump of ``restart_radius`` px (and the equivalent rotation).
    """
    st, _ = _descent_scan(
        img1,
        tmpl,
        init,
        key,
        max_steps,
        stop_step,
        step0,
        fd_step_t,
        fd_step_alpha,
        worse_factor,
        restart_radius,
    )
    ev = _finish(img1, tmpl, st.best)
    return SearchResult(
        st.best, ev.ssd, st.n_steps, ~st.converged, _q2(st.g_start, st.g_end, st.sum_dn), ev
    )


def descent_path(
    img0: Array,
    img1: Array,
    center_xy: Array,
    init: Array,
    window: tuple[int, int] | None = None,
    key: Array | None = None,
    config: FlowConfig = FlowConfig(),
) -> tuple[Array, Array, Array]:
    """The hypotheses visited by :func:`descent` for one window (for plots).

    Args:
        img0, img1: (H, W, 3) one pyramid level of both frames.
        center_xy: (2,) window centre (px of that level). init: (3,) start ``(tx, ty, alpha)``.
        window: template (width, height), default ``config.window``.
        config: the descent settings (``max_steps``, ``stop_step``, ``step0``, finite-difference
            steps, restarts) and the out-of-image penalty, as in :func:`hierarchical_flow`.

    Returns:
        path: (max_steps, 3) hypothesis at the start of each step; ssd: (max_steps,) its SSD;
        active: (max_steps,) bool, the step was still running (later rows repeat the end).
    """
    key = jax.random.PRNGKey(0) if key is None else key
    window = tuple(config.window) if window is None else window
    tmpl = make_template(
        img0, center_xy, window, config.out_penalty_factor, config.out_penalty_floor
    )
    _, (path, ssd, active) = _descent_scan(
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
    return path, ssd, active


def particles(
    img1: Array,
    tmpl: Template,
    init: Array,
    key: Array,
    n_particles: int = 50,
    n_rounds: int = 4,
    spread: tuple[float, float, float] = (1.0, 1.0, float(np.radians(1.0))),
    shrink: float = 0.4,
) -> SearchResult:
    """Random search: each round draws ``n_particles`` Gaussian hypotheses around the best so
    far (std ``spread * shrink**round``) and keeps the best (``n_particles * n_rounds``
    evaluations, ~200 by default)."""
    f32 = jnp.float32
    init = jnp.asarray(init, f32)
    ssd_b = jax.vmap(lambda q: ssd_of(img1, tmpl, q)[0])
    best = init
    best_ssd = ssd_of(img1, tmpl, init)[0]
    sp = jnp.asarray(spread, f32)
    for k in range(n_rounds):
        key, sub = jax.random.split(key)
        cand = best + jax.random.normal(sub, (n_particles, 3), f32) * sp * (shrink**k)
        s = ssd_b(cand)
        i = jnp.argmin(s)
        better = s[i] < best_ssd
        best = jnp.where(better, cand[i], best)
        best_ssd = jnp.where(better, s[i], best_ssd)
    ev = _finish(img1, tmpl, best)
    zero = jnp.array(0.0, f32)
    return SearchResult(best, ev.ssd, jnp.array(n_rounds, jnp.int32), jnp.array(False), zero, ev)


def error_surface(
    img0_level: Array,
    img1_level: Array,
    center: Array,
    window: tuple[int, int],
    base_params: Array,
    tx_range: tuple[float, float] = (-2.0, 2.0),
    ty_range: tuple[float, float] = (-2.0, 2.0),
    alpha: float | Array | None = None,
    n: int = 41,
    penalty_factor: float = 1.0,
    penalty_floor: float = 1e-4,
) -> tuple[Array, Array, Array]:
    """SSD on an ``n x n`` grid of translations around ``base_params`` (ground truth of the
    optimum, and for plots).

    Args:
        img0_level, img1_level: (H, W, 3) one pyramid level of both frames.
        center: (2,) window centre, px of that level. window: template (width, height) px.
        base_params: (3,) ``(tx, ty, alpha)``; the grid spans ``base + range`` in tx and ty.
        alpha: rotation used on the whole grid (default ``base_params[2]``), rad.

    Returns:
        grid_ssd: (n, n) SSD, rows ty, columns tx; tx_grid, ty_grid: (n, n) absolute tx, ty px.
        The optimum is ``surface_argmin(grid_ssd, tx_grid, ty_grid)``.
    """
    base = jnp.asarray(base_params, jnp.float32)
    a = base[2] if alpha is None else jnp.asarray(alpha, jnp.float32)
    tx = base[0] + jnp.linspace(tx_range[0], tx_range[1], n, dtype=jnp.float32)
    ty = base[1] + jnp.linspace(ty_range[0], ty_range[1], n, dtype=jnp.float32)
    tx_grid, ty_grid = jnp.meshgrid(tx, ty)
    params = jnp.stack([tx_grid, ty_grid, jnp.full_like(tx_grid, a)], axis=-1)
    tmpl = make_template(img0_level, center, window, penalty_factor, penalty_floor)
    ssd = jax.vmap(lambda q: ssd_of(img1_level, tmpl, q)[0])(params.reshape(-1, 3))
    return ssd.reshape(n, n), tx_grid, ty_grid


def surface_argmin(grid_ssd: Array, tx_grid: Array, ty_grid: Array) -> tuple[Array, Array]:
    """(tx, ty) of the smallest SSD of an :func:`error_surface` grid."""
    i = jnp.argmin(grid_ssd)
    return tx_grid.reshape(-1)[i], ty_grid.reshape(-1)[i]
