"""Fitting and converting distortion models over the image area.

- ``fit_correction``: the RT-SLAM correction polynomial of a ``RadialPolynomial``
  (``xy_n ~= xy_d (1 + c1 rd^2 + ... + cm rd^2m)``), linear least squares against the exact
  (Newton) inverse of the forward model on a pixel grid covering the whole image.
- ``correction_report``: pixel error of that polynomial (distort back and compare pixels).
- ``radtan_to_radial``: the best radial-only (RT-SLAM) model of an OpenCV radial-tangential
  calibration, least squares in pixel space over the image, with a report of what dropping the
  tangential terms costs.

The fits are pure jnp (jit-able given static sizes, differentiable through ``lstsq``); the
``*_report`` dictionaries hold Python floats and are meant for printing at the edge.

Levenberg-Marquardt refits (optimistix, ``throw=False``) are checked for
``sol.result == optx.RESULTS.successful``: a refit that did not converge raises
:class:`DistortionFitError` (``on_failure="raise"``, the default; inside jit an
``equinox`` runtime error with the same message) or falls back to the linear least-squares fit
(``on_failure="linear"``, recorded in the report), never silently returns an unconverged value.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._camera import Camera, Pinhole
from ._distortion import RadialPolynomial, RadTan, _poly

Array = jax.Array

_ON_FAILURE = ("raise", "linear")


class DistortionFitError(RuntimeError):
    """A Levenberg-Marquardt refit did not converge (the message names the optimistix result)."""


def _check_on_failure(on_failure: str) -> None:
    if on_failure not in _ON_FAILURE:
        raise ValueError(f"on_failure must be one of {_ON_FAILURE}, got {on_failure!r}")


def _converged(sol) -> Array:
    """Scalar bool: optimistix reports success and the solution is finite."""
    return (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))


def image_grid(intrinsics: Pinhole, n_samples: int, dtype=None) -> Array:
    """About ``n_samples`` pixels on a regular grid covering the whole image area, corners
    included: shape (N, 2), u in [-0.5, W - 0.5], v in [-0.5, H - 0.5]."""
    w, h = intrinsics.width, intrinsics.height
    nx = max(2, round(math.sqrt(n_samples * w / h)))
    ny = max(2, round(n_samples / nx))
    dt = jnp.result_type(intrinsics.fx, jnp.float32) if dtype is None else dtype
    u = jnp.linspace(-0.5, w - 0.5, nx, dtype=dt)
    v = jnp.linspace(-0.5, h - 0.5, ny, dtype=dt)
    uu, vv = jnp.meshgrid(u, v, indexing="xy")
    return jnp.stack([uu.ravel(), vv.ravel()], axis=-1)


def _stats(err: Array, mask: Array) -> dict[str, float]:
    e = np.asarray(err)[np.asarray(mask)]
    if e.size == 0:
        return {"max_px": float("nan"), "rms_px": float("nan"), "p95_px": float("nan"), "n": 0}
    return {
        "max_px": float(np.max(e)),
        "rms_px": float(np.sqrt(np.mean(e * e))),
        "p95_px": float(np.percentile(e, 95)),
        "n": int(e.size),
    }


@eqx.filter_jit
def fit_correction(
    distortion: RadialPolynomial,
    intrinsics: Pinhole,
    order: int = 3,
    n_samples: int = 4096,
    refine: bool = True,
    max_steps: int = 100,
    on_failure: str = "raise",
) -> RadialPolynomial:
    """Fit the correction polynomial (``order`` coefficients) of ``distortion`` over the image.

    Pixels on a grid over the image are taken to distorted normalised ``xy_d``; the exact
    inverse ``xy_n`` comes from ``undistort_exact``; ``c`` minimises
    ``sum |f * (xy_n - xy_d (1 + sum_i c_i rd^2i))|^2`` (pixel-weighted, linear). Points beyond
    the fold of the forward model are left out. With ``refine`` (default) that linear fit
    starts a Levenberg-Marquardt refit of the distorted pixel error
    ``f * (distort(correct(xy_d)) - xy_d)`` (at most ``max_steps``). Returns a copy with
    ``correction`` set.

    If the refit does not converge (optimistix result not ``successful``, or non-finite):
    ``on_failure="raise"`` raises an ``equinox`` runtime error naming the problem (the function
    is jit-compiled, so it cannot raise a Python exception from inside); ``"linear"`` returns
    the linear fit instead.
    """
    if order < 1:
        raise ValueError("order must be >= 1")
    _check_on_failure(on_failure)
    k = distortion.k
    fwd = RadialPolynomial(k, None, iters=distortion.iters)
    uv = image_grid(intrinsics, n_samples)
    xy_d = intrinsics.to_normalised(uv)
    xy_n = fwd.undistort_exact(xy_d)
    ok = fwd.undistort_valid(xy_d, xy_n=xy_n)
    rd2 = jnp.sum(xy_d * xy_d, axis=-1)
    scale = jnp.max(jnp.where(ok, rd2, 0.0))
    scale = jnp.where(scale > 0, scale, 1.0)
    t = rd2 / scale
    cols = jnp.stack([t**i for i in range(1, order + 1)], axis=-1)  # (N, m), scaled
    f = jnp.stack([intrinsics.fx, intrinsics.fy]).astype(xy_d.dtype)
    w = ok.astype(xy_d.dtype)[:, None]
    A = (xy_d[:, :, None] * cols[:, None, :]) * f[None, :, None] * w[:, :, None]
    b = (xy_n - xy_d) * f[None, :] * w
    c_scaled = jnp.linalg.lstsq(A.reshape(-1, order), b.reshape(-1))[0].astype(xy_d.dtype)
    if refine:
        # Re-fit in distorted pixel space (what unprojection errors are measured in):
        # residual f * (distort(correct(xy_d)) - xy_d), Levenberg-Marquardt from the linear fit.
        kd = jnp.asarray(k).astype(xy_d.dtype)
        fw = f[None, :] * w

        def residuals(cs, _):
            xy_c = xy_d * (1.0 + _poly(cs, t[:, None]))
            r2 = jnp.sum(xy_c * xy_c, axis=-1, keepdims=True)
            return ((xy_c * (1.0 + _poly(kd, r2)) - xy_d) * fw).reshape(-1)

        tol = 1e-12 if xy_d.dtype == jnp.float64 else 1e-6
        sol = optx.least_squares(
            residuals,
            optx.LevenbergMarquardt(rtol=tol, atol=tol),
            c_scaled,
            max_steps=max_steps,
            throw=False,
        )
        ok = _converged(sol)
        if on_failure == "raise":
            c_scaled = eqx.error_if(
                sol.value,
                ~ok,
                "fit_correction: the Levenberg-Marquardt refit of the correction polynomial did "
                "not converge (optimistix result not 'successful', e.g. max_steps reached); "
                "raise max_steps, pass refine=False for the linear fit, or on_failure='linear' "
                "to fall back to it",
            )
        else:
            c_scaled = jnp.where(ok, sol.value, c_scaled)
    c = c_scaled / scale ** jnp.arange(1, order + 1, dtype=xy_d.dtype)
    return RadialPolynomial(k, c.astype(jnp.result_type(k, jnp.float32)), iters=distortion.iters)


def correction_report(
    distortion: RadialPolynomial, intrinsics: Pinhole, n_samples: int = 4096
) -> dict[str, float]:
    """Pixel error of ``distortion.undistort`` (the correction polynomial) over the image:
    each grid pixel is undistorted, distorted back with the forward model and compared.
    Also reports the exact Newton inverse for comparison (``exact_max_px``)."""
    err, err_exact, ok = _correction_errors(distortion, intrinsics, n_samples)
    rep = _stats(err, ok)
    rep["exact_max_px"] = _stats(err_exact, ok)["max_px"]
    return rep


@eqx.filter_jit
def _correction_errors(distortion: RadialPolynomial, intrinsics: Pinhole, n_samples: int):
    uv = image_grid(intrinsics, n_samples)
    xy_d = intrinsics.to_normalised(uv)
    fwd = RadialPolynomial(distortion.k, None, iters=distortion.iters)
    ok = fwd.undistort_valid(xy_d)
    back = intrinsics.to_pixels(distortion.distort(distortion.undistort(xy_d)))
    back_exact = intrinsics.to_pixels(distortion.distort(distortion.undistort_exact(xy_d)))
    return (
        jnp.linalg.norm(back - uv, axis=-1),
        jnp.linalg.norm(back_exact - uv, axis=-1),
        ok,
    )


@eqx.filter_jit
def _true_rays(camera: Camera, n_samples: int) -> tuple[Array, Array, Array]:
    uv = image_grid(camera.intrinsics, n_samples)
    xy_d = camera.intrinsics.to_normalised(uv)
    xy_n = camera.distortion.undistort(xy_d)
    ok = camera.distortion.undistort_valid(xy_d, xy_n=xy_n)
    return uv, xy_n, ok


@eqx.filter_jit
def _pixel_error(camera: Camera, uv: Array, xy_n: Array) -> Array:
    uv_pred = camera.intrinsics.to_pixels(camera.distortion.distort(xy_n))
    return jnp.linalg.norm(uv_pred - uv, axis=-1)


@eqx.filter_jit
def _fit_radial_fixed_intrinsics(intr: Pinhole, uv: Array, xy_n: Array, ok: Array, n: int):
    """Linear LS in k: u = fx x (1 + sum k_i r^2i) + cx exactly (pixel-space residual)."""
    dt = xy_n.dtype
    f = jnp.stack([intr.fx, intr.fy]).astype(dt)
    c = jnp.stack([intr.cx, intr.cy]).astype(dt)
    r2 = jnp.sum(xy_n * xy_n, axis=-1)
    scale = jnp.max(jnp.where(ok, r2, 0.0))
    scale = jnp.where(scale > 0, scale, 1.0)
    cols = jnp.stack([(r2 / scale) ** i for i in range(1, n + 1)], axis=-1)
    w = ok.astype(dt)[:, None]
    A = f[None, :, None] * xy_n[:, :, None] * cols[:, None, :] * w[:, :, None]
    b = (uv - c[None, :] - f[None, :] * xy_n) * w
    k_scaled = jnp.linalg.lstsq(A.reshape(-1, n), b.reshape(-1))[0]
    return k_scaled / scale ** jnp.arange(1, n + 1, dtype=dt)


@eqx.filter_jit
def _refit_intrinsics(
    intr: Pinhole,
    k: Array,
    uv: Array,
    xy_n: Array,
    ok: Array,
    z_min_rel: float,
    max_steps: int = 200,
) -> tuple[Camera, Array, Array, Array]:
    """Levenberg-Marquardt on (fx, fy, cx, cy, k) for the pixel reprojection error.

    Returns (camera, converged (bool), optimistix result, steps taken)."""
    n_coeffs = k.shape[0]
    dt = xy_n.dtype
    w = ok.astype(dt)[:, None]
    r2s = jnp.max(jnp.where(ok, jnp.sum(xy_n * xy_n, -1), 0.0))
    kscale = r2s ** jnp.arange(1, n_coeffs + 1, dtype=dt)

    def residuals(theta, _):
        fx, fy, cx, cy = theta[0], theta[1], theta[2], theta[3]
        kk = theta[4:] / kscale
        r2 = jnp.sum(xy_n * xy_n, axis=-1, keepdims=True)
        xy = xy_n * (1.0 + _poly(kk, r2))
        pred = jnp.stack([fx * xy[:, 0] + cx, fy * xy[:, 1] + cy], -1)
        return ((pred - uv) * w).reshape(-1)

    theta0 = jnp.concatenate(
        [jnp.stack([intr.fx, intr.fy, intr.cx, intr.cy]).astype(dt), k.astype(dt) * kscale]
    )
    tol = 1e-12 if dt == jnp.float64 else 1e-6
    sol = optx.least_squares(
        residuals,
        optx.LevenbergMarquardt(rtol=tol, atol=tol),
        theta0,
        max_steps=max_steps,
        throw=False,
    )
    converged = _converged(sol)
    th = jnp.where(converged, sol.value, theta0)
    pdt = jnp.result_type(intr.fx, jnp.float32)
    intr2 = Pinhole(
        th[0].astype(pdt),
        th[1].astype(pdt),
        th[2].astype(pdt),
        th[3].astype(pdt),
        intr.width,
        intr.height,
    )
    cam = Camera(intr2, RadialPolynomial((th[4:] / kscale).astype(pdt)), z_min_rel)
    return cam, converged, sol.result, sol.stats["num_steps"]


def radtan_to_radial(
    camera_radtan: Camera,
    n_coeffs: int = 3,
    n_samples: int = 4096,
    refit_intrinsics: bool = False,
    correction_order: int | None = None,
    max_steps: int = 200,
    on_failure: str = "raise",
) -> tuple[Camera, dict]:
    """Best radial-only (``RadialPolynomial`` with ``n_coeffs`` terms) model of a RadTan camera.

    For each pixel of a grid over the image the true ray comes from the RadTan inverse; the
    radial coefficients minimise the squared pixel reprojection error of those rays (a linear
    least-squares problem for fixed intrinsics). With ``refit_intrinsics`` the focal lengths
    and principal point are refined too (Levenberg-Marquardt, optimistix), which absorbs most
    of the decentering (tangential) effect. ``correction_order``: also fit the unprojection
    correction polynomial. ``max_steps`` bounds the refit; if it does not converge
    (optimistix result not ``successful``) ``on_failure="raise"`` raises
    :class:`DistortionFitError` naming the result, ``"linear"`` keeps the fixed-intrinsics fit
    (``report["radial_refit_intrinsics"]`` then has ``converged`` False and the message).

    Returns ``(camera_radial, report)``; report (Python floats, pixels):
    ``dropped_tangential`` (k1, k2, k3 kept, p1 = p2 = 0: what RT-SLAM did), ``radial_fit``
    (fixed intrinsics), ``radial_refit_intrinsics`` (if requested), each with max_px / rms_px /
    p95_px / n; the top-level max_px / rms_px / p95_px are those of the returned camera.
    """
    dist = camera_radtan.distortion
    if not isinstance(dist, RadTan):
        raise ValueError(f"radtan_to_radial needs a RadTan camera, got {type(dist).__name__}")
    if n_coeffs < 1:
        raise ValueError("n_coeffs must be >= 1")
    _check_on_failure(on_failure)
    intr = camera_radtan.intrinsics
    uv, xy_n, ok = _true_rays(camera_radtan, n_samples)
    report: dict = {}

    coeffs = jnp.asarray(dist.coeffs)
    k_dropped = coeffs[jnp.array([0, 1, 4])]
    if n_coeffs < 3:
        k_dropped = k_dropped[:n_coeffs]
    cam_dropped = Camera(intr, RadialPolynomial(k_dropped), camera_radtan.z_min_rel)
    report["dropped_tangential"] = _stats(_pixel_error(cam_dropped, uv, xy_n), ok)

    k = _fit_radial_fixed_intrinsics(intr, uv, xy_n, ok, n_coeffs)
    k = k.astype(jnp.result_type(coeffs, jnp.float32))
    best = Camera(intr, RadialPolynomial(k), camera_radtan.z_min_rel)
    report["radial_fit"] = _stats(_pixel_error(best, uv, xy_n), ok)

    if refit_intrinsics:
        cam2, converged, result, steps = _refit_intrinsics(
            intr, k, uv, xy_n, ok, camera_radtan.z_min_rel, max_steps
        )
        status = {
            "converged": bool(converged),
            "result": optx.RESULTS[result] if not bool(converged) else "successful",
            "steps": int(steps),
        }
        if not status["converged"]:
            if on_failure == "raise":
                raise DistortionFitError(
                    "radtan_to_radial: the Levenberg-Marquardt refit of the intrinsics did not "
                    f"converge after {status['steps']} steps (optimistix: {status['result']}); "
                    "raise max_steps, pass refit_intrinsics=False, or on_failure='linear' to "
                    "keep the fixed-intrinsics fit"
                )
            cam2 = best
        report["radial_refit_intrinsics"] = {
            **_stats(_pixel_error(cam2, uv, xy_n), ok),
            **status,
        }
        best = cam2

    if correction_order is not None:
        best = Camera(
            best.intrinsics,
            fit_correction(best.distortion, best.intrinsics, correction_order, n_samples),
            best.z_min_rel,
        )
        report["correction"] = correction_report(best.distortion, best.intrinsics, n_samples)

    final = report["radial_refit_intrinsics" if refit_intrinsics else "radial_fit"]
    report.update(max_px=final["max_px"], rms_px=final["rms_px"], p95_px=final["p95_px"])
    report["k"] = [float(x) for x in np.asarray(best.distortion.k)]
    return best, report
