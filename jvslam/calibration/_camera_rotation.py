"""Camera rotation between two frames from a flow field, through the lens model.

Per frame pair, the window centres ``uv0`` and their flow ``uv1 = uv0 + flow`` are unprojected
to unit rays ``a`` (frame 0) and ``b`` (frame 1) with ``jvslam.models.Camera.unproject``. The
rays of a rigid scene satisfy the epipolar constraint ``b . (t x R a) = 0`` with
``R = R_c1_from_c0`` and ``t`` the translation direction: a 5-DOF fit that needs no depths, so
near ground points (parallax) and distant ones (pure rotation) both inform the rotation, and
the translation cannot leak into it (a pure-rotation fit of forward flight with the focus of
expansion off the image centre is biased by ~x_foe * |t| / Z per frame). Residual: the sine of
the angle between ``b`` and the epipolar plane, ``b . n / |n|`` with ``n = t x R a`` (radians
for small errors). Robust (Cauchy IRLS, scale from the median absolute residual), fixed
iteration count, pure and vmap-able over pairs.

Result: ``phi = Log(R_c0_from_c1)`` (rad, camera frame), i.e. the integral of the camera's
angular velocity over the frame interval for smooth motion (``R_ned_from_cam(t1) =
R_ned_from_cam(t0) exp(phi)``), with its 3x3 covariance (rad^2) from the Gauss-Newton
information at the optimum, marginalised over the translation direction.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..models import Camera, Pinhole, so3_exp, so3_log

Array = jax.Array

_CAUCHY_C = 2.385  # 95 % efficiency at the Gaussian
SOFTEN = (5.0, 2.0, 1.0, 1.0)  # Cauchy scale factors of the IRLS rounds (1 = Tukey)


def _safe_norm(x: Array, axis: int = -1) -> Array:
    n2 = jnp.sum(x * x, axis=axis)
    ok = n2 > 1e-30
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1.0)), 1e-15)


def epipolar_residuals(params: Array, a: Array, b: Array) -> Array:
    """(N,) sine of the angle between ray ``b`` and the epipolar plane of ``a``.

    params (6,) = (omega, v): ``R_c1_from_c0 = exp(omega)``, translation direction ``v/|v|``.
    """
    R = so3_exp(params[:3])
    n = jnp.cross(params[3:], a @ R.T)
    return jnp.sum(b * n, axis=-1) / _safe_norm(n)


def _weighted_median_abs(e: Array, w: Array) -> Array:
    x = jnp.where(w > 0, jnp.abs(e), jnp.nan)
    m = jnp.nanmedian(x)
    return jnp.where(jnp.isfinite(m), m, 1.0)


def fit_rotation_from_rays(
    a: Array,
    b: Array,
    w: Array,
    iters: int = 8,
    sigma_floor: float = 2e-5,
    t_prior: Array | None = None,
    t_prior_std: Array | float = 0.05,
) -> dict[str, Array]:
    """Robust epipolar fit of the rotation between two sets of unit rays (pure, vmap-able).

    Args:
        a, b: (N, 3) unit rays of the same scene points in frame 0 and frame 1 (``cam``).
        w: (N,) prior weights >= 0 (0 = unusable).
        iters: Gauss-Newton / IRLS iterations (8 converge to ~1e-9 rad here).
        sigma_floor: lower bound on the robust residual scale (rad).
        t_prior: (3,) translation direction known from elsewhere (frame 1, e.g. the body's
            velocity through the mount rotation), or None (free, the default). With a prior
            the fit starts from it and adds ``|v - t_prior|^2 / t_prior_std^2`` (rad^2,
            in units of the residual variance) to the cost; a zero vector = no prior.
        t_prior_std: its standard deviation (rad), scalar.

    Returns a dict: ``phi`` (3,) = Log(R_c0_from_c1) rad; ``cov`` (3, 3) rad^2 (NaN when
    fewer than 6 rays carry weight: the fit is then undetermined); ``t`` (3,) unit
    translation direction (frame 1, sign arbitrary); ``sigma`` robust residual scale (rad);
    ``n_inliers`` (points with Cauchy weight > 0.5); ``residuals`` (N,).
    """
    dt = a.dtype
    w = jnp.asarray(w, dt)
    # rotation-only linear initialisation: b - a ~= omega x a = -[a]x omega
    ax = jnp.stack(
        [
            jnp.stack([jnp.zeros_like(a[:, 0]), a[:, 2], -a[:, 1]], -1),
            jnp.stack([-a[:, 2], jnp.zeros_like(a[:, 0]), a[:, 0]], -1),
            jnp.stack([a[:, 1], -a[:, 0], jnp.zeros_like(a[:, 0])], -1),
        ],
        -2,
    )  # (N, 3, 3) = -[a]x
    H0 = jnp.einsum("n,nij,nik->jk", w, ax, ax) + 1e-12 * jnp.eye(3, dtype=dt)
    g0 = jnp.einsum("n,nij,ni->j", w, ax, b - a)
    omega0 = jnp.linalg.solve(H0, g0)
    # translation direction given the rotation: t . (R a x b) = 0 -> smallest eigenvector
    m = jnp.cross(a @ so3_exp(omega0).T, b)
    M = jnp.einsum("n,ni,nj->ij", w, m, m)
    _, vecs = jnp.linalg.eigh(M)
    v0 = vecs[:, 0]
    v0 = jnp.where(v0[2] < 0, -v0, v0)
    x = jnp.concatenate([jnp.zeros(3, dt), jnp.array([0.0, 0.0, 1.0], dt)])
    if t_prior is not None:
        tp = jnp.asarray(t_prior, dt)
        tn = jnp.sqrt(jnp.sum(tp * tp))
        has_prior = tn > 0
        tp = jnp.where(has_prior, tp / jnp.where(has_prior, tn, 1.0), 0.0)
        x = jnp.where(has_prior, jnp.concatenate([jnp.zeros(3, dt), tp]), x)
        prior_k = jnp.where(has_prior, 1.0 / jnp.asarray(t_prior_std, dt) ** 2, 0.0)
    else:
        tp, prior_k = jnp.zeros(3, dt), jnp.zeros((), dt)

    def resid(x_):
        return epipolar_residuals(x_, a, b)

    def weights(e, soften=1.0):
        s = jnp.maximum(soften * 1.4826 * _weighted_median_abs(e, w), sigma_floor)
        if soften > 1.0:
            return w / (1.0 + (e / (_CAUCHY_C * s)) ** 2), s
        # Tukey biweight for the final rounds: gross flow errors get exactly zero weight
        u = jnp.clip(e / (4.685 * s), -1.0, 1.0)
        return w * (1.0 - u * u) ** 2, s

    def cost(x_, W, kp):
        e = resid(x_)
        dv = x_[3:] - tp
        return jnp.sum(W * e * e) + kp * jnp.sum(dv * dv)

    def normal_equations(x_, W, kp):
        # the residual does not depend on |v|: a gauge prior along v (scaled like the data
        # curvature) removes the null direction; steps are retracted to |v| = 1. kp: weight
        # of the translation prior (residual variance / prior variance; 0 = none)
        e = resid(x_)
        J = jax.jacfwd(resid)(x_)
        v = x_[3:]
        H = J.T @ (W[:, None] * J)
        jp = jnp.concatenate([jnp.zeros(3, dt), v])
        H = H + jnp.outer(jp, jp) * (jnp.trace(H) / 6.0 + 1e-30)
        g = J.T @ (W * e)
        H = H.at[3:, 3:].add(kp * jnp.eye(3, dtype=dt))
        g = g.at[3:].add(kp * (v - tp))
        return H, g, e

    def lm_step(carry, _):
        # Levenberg-Marquardt with accept/reject; weights W fixed within a round
        x_, lam, W, kp = carry
        H, g, _e = normal_equations(x_, W, kp)
        D = jnp.diag(jnp.diag(H)) + 1e-12 * (jnp.trace(H) + 1e-30) * jnp.eye(6, dtype=dt)
        step = jnp.linalg.solve(H + lam * D, g)
        step = jnp.where(jnp.all(jnp.isfinite(step)), step, jnp.zeros_like(step))
        x_new = x_ - step
        x_new = x_new.at[3:].set(x_new[3:] / _safe_norm(x_new[3:]))
        better = cost(x_new, W, kp) < cost(x_, W, kp)
        x_ = jnp.where(better, x_new, x_)
        lam = jnp.where(better, lam * 0.3, lam * 10.0)
        lam = jnp.clip(lam, 1e-10, 1e9)
        return (x_, lam, W, kp), None

    lam0 = jnp.asarray(1e-8, dt)
    # graduated robustness: a soft Cauchy scale (5x the MAD of the starting residuals) first,
    # so gross flow errors cannot pull the first round, then the MAD scale twice
    for soften in SOFTEN:
        W, s_ = weights(resid(x), soften)
        kp = prior_k * (s_ / soften) ** 2  # the prior in units of the residual variance
        (x, _, _, _), _ = jax.lax.scan(lm_step, (x, lam0, W, kp), None, length=iters)
    W, s = weights(resid(x))
    H, _g, e = normal_equations(x, W, prior_k * s**2)
    v = x[3:]
    sw = jnp.sum(W)
    sigma2 = jnp.sum(W * e * e) / jnp.maximum(sw - 5.0, 1.0)
    sigma2 = jnp.maximum(sigma2, sigma_floor**2)
    cov6 = sigma2 * jnp.linalg.inv(H)
    R = so3_exp(x[:3])
    phi = so3_log(R.T)  # Log(R_c0_from_c1)
    # d(-omega) covariance == omega covariance (linear, sign only); exact for small angles
    cov = cov6[:3, :3]
    cov = 0.5 * (cov + cov.T)
    # fewer weighted rays than unknowns + 1 (the scale): H is singular and its inverse
    # arbitrary (indefinite or huge); say so with NaN rather than a number
    determined = (jnp.sum(W > 0) >= 6) & jnp.all(jnp.isfinite(cov))
    cov = jnp.where(determined, cov, jnp.nan)
    return {
        "phi": phi,
        "cov": cov,
        "t": v / _safe_norm(v),
        "sigma": jnp.sqrt(sigma2),
        "n_inliers": jnp.sum((W > 0.5 * w) & (w > 0)),
        "residuals": e,
    }


def scaled_camera(camera: Camera, focal_scale: Array) -> Camera:
    """``camera`` with fx and fy multiplied by ``focal_scale`` (traced)."""
    i = camera.intrinsics
    s = jnp.asarray(focal_scale)
    intr = Pinhole(i.fx * s, i.fy * s, i.cx, i.cy, i.width, i.height)
    return Camera(intr, camera.distortion, camera.z_min_rel, camera.max_radius)


def pair_rotation(
    camera: Camera,
    uv0: Array,
    flow: Array,
    weight: Array,
    focal_scale: Array | float = 1.0,
    iters: int = 8,
    t_prior: Array | None = None,
    t_prior_std: Array | float = 0.05,
) -> dict[str, Array]:
    """``fit_rotation_from_rays`` on the flow of one frame pair.

    Args:
        camera: the (nominal) camera; ``focal_scale`` multiplies its fx, fy.
        uv0: (N, 2) window centres in frame 0, px; flow: (N, 2) px; weight: (N,) >= 0.
        t_prior, t_prior_std: optional translation direction prior (see the fit).

    Returns the fit's dict; points whose rays are invalid (outside the image or the lens'
    invertible region) get weight 0.
    """
    cam = scaled_camera(camera, focal_scale)
    uv0 = jnp.asarray(uv0, jnp.result_type(float))
    a, ok0 = cam.unproject(uv0, check_image=True)
    b, ok1 = cam.unproject(uv0 + flow, check_image=True)
    w = jnp.where(ok0 & ok1, weight, 0.0)
    return fit_rotation_from_rays(a, b, w, iters, t_prior=t_prior, t_prior_std=t_prior_std)


def pair_rotation_with_focal_derivative(
    camera: Camera,
    uv0: Array,
    flow: Array,
    weight: Array,
    focal_scale: Array,
    iters: int = 8,
    t_prior: Array | None = None,
    t_prior_std: Array | float = 0.05,
) -> tuple[dict[str, Array], Array]:
    """``pair_rotation`` and ``d phi / d focal_scale`` (3,) by forward-mode differentiation
    through the fit (used to linearise the camera rotation in the focal length)."""

    def f(s):
        out = pair_rotation(camera, uv0, flow, weight, s, iters, t_prior, t_prior_std)
        return out["phi"], out

    phi, dphi, out = jax.jvp(f, (jnp.asarray(focal_scale),), (jnp.ones_like(focal_scale),),
                             has_aux=True)  # fmt: skip
    del phi
    return out, dphi
