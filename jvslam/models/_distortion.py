"""Lens distortion models on normalised image coordinates.

All models map *undistorted* normalised coordinates ``xy_n = (x/z, y/z)`` (camera frame ``cam``:
x right, y down, z forward) to *distorted* normalised coordinates ``xy_d``; pixels are then
``u = fx * x_d + cx`` (see ``jvslam.models.Pinhole``). Every method works on arrays of shape
``(..., 2)``, is pure, jit/vmap/grad-able, follows the dtype of its input (parameters are cast
to it) and never returns NaN/Inf for finite inputs.

Inverses (``undistort``) run a fixed number of Newton iterations under ``stop_gradient`` and
finish with two differentiable Newton steps (the full Newton map, its Jacobian differentiated
too) from the converged point. At a root the Newton map N has ``dN/dx = 0``, so one step has
exactly the implicit-function derivative ``d xy_n = J^-1 (d xy_d - dD/dtheta dtheta)`` and two
steps also the exact second derivatives (what a gradient through an EKF whose Jacobians contain
``undistort`` needs, e.g. the tuner's gradient through landmark initialisation: one step with a
frozen Jacobian got them wrong by ~1e-3 relative); reverse mode does not differentiate through
the loop, and the derivatives are exact (not "derivatives of an iteration") at convergence.

Formulas:
- ``RadialPolynomial``: RT-SLAM (Sola et al., "Impact of landmark parametrization on monocular
  EKF-SLAM with points and lines", IJCV 2012, sec. 2 "The camera model"), any order, with the
  RT-SLAM "correction" polynomial for unprojection.
- ``RadTan``: OpenCV ``projectPoints`` 5-coefficient plumb-bob (Brown-Conrady),
  https://docs.opencv.org/4.x/d9/d0c/group__calib3d.html
- ``Equidistant``: OpenCV fisheye (Kannala-Brandt without the affine part),
  https://docs.opencv.org/4.x/db/d58/group__calib3d__fisheye.html
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from jvslam._numerics import safe_div

Array = jax.Array

# Newton iterates are clipped to this normalised radius (89.4 deg off axis) so that diverging
# iterations for points far outside any real field of view stay finite in float32.
_CLIP = 100.0


def _dtype(x: Array) -> jnp.dtype:
    return jnp.result_type(x, jnp.float32)


def _cast(param: Array, like: Array) -> Array:
    return jnp.asarray(param).astype(_dtype(like))


def _poly(c: Array, t: Array) -> Array:
    """sum_{i=1..n} c[i-1] t^i (Horner), elementwise in t; c has static length n."""
    acc = jnp.zeros_like(t)
    for i in range(c.shape[0] - 1, -1, -1):
        acc = (acc + c[i]) * t
    return acc


def _dpoly(c: Array, t: Array) -> Array:
    """d/dt of ``_poly(c, t)`` = sum_{i=1..n} i c[i-1] t^(i-1)."""
    acc = jnp.zeros_like(t)
    for i in range(c.shape[0] - 1, -1, -1):
        acc = acc * t + (i + 1) * c[i]
    return acc


def _radial_inverse_scale(c: Array, rd2: Array, iters: int, s0: Array | None = None) -> Array:
    """Solve s * (1 + P(s^2 rd2)) = 1 for s (P = ``_poly(c, .)``), starting at s0 (default 1).

    This is the inverse of any odd radial model r_d = r (1 + P(r^2)): r = s * r_d. It needs
    only rd2 = r_d^2, so it is smooth (and exact: s = 1) on the optical axis. Newton under
    stop_gradient, then two differentiable steps (exact first and second derivatives at the
    root, module docstring).
    """
    c_ng = lax.stop_gradient(c)
    rd2_ng = lax.stop_gradient(rd2)

    def f_df(s, cc, r2):
        t = s * s * r2
        p = _poly(cc, t)
        return s * (1.0 + p) - 1.0, 1.0 + p + 2.0 * t * _dpoly(cc, t)

    def body(_, s):
        f, df = f_df(s, c_ng, rd2_ng)
        s = s - safe_div(f, df)
        return jnp.clip(s, 0.0, _CLIP)

    s = jnp.ones_like(rd2) if s0 is None else lax.stop_gradient(s0)
    s = lax.stop_gradient(lax.fori_loop(0, iters, body, s))
    for _ in range(2):
        f, df = f_df(s, c, rd2)
        s = s - safe_div(f, df)
    return s


def _radial_monotonic(c: Array, r2: Array) -> Array:
    """d/dr [r (1 + P(r^2))] > 0: the radial model is locally invertible (no fold-over)."""
    return 1.0 + _poly(c, r2) + 2.0 * r2 * _dpoly(c, r2) > 0.0


class AbstractDistortion(eqx.Module):
    """Lens distortion on normalised image coordinates (``cam`` frame, dimensionless)."""

    @abc.abstractmethod
    def distort(self, xy_n: Array) -> Array:
        """Undistorted normalised (x/z, y/z), shape (..., 2) -> distorted normalised (..., 2)."""

    @abc.abstractmethod
    def undistort(self, xy_d: Array) -> Array:
        """Distorted normalised (..., 2) -> undistorted normalised (..., 2); inverse of distort."""

    def distort_valid(self, xy_n: Array) -> Array:
        """(...,) bool: the model is locally invertible at xy_n (inside the lens' fold radius).

        Points beyond the fold of a polynomial model can be mapped *into* the image although
        they are far outside the field of view; ``Camera.project`` marks them invalid.
        """
        return jnp.ones(xy_n.shape[:-1], dtype=bool)

    def undistort_valid(self, xy_d: Array, tol: float = 5e-3, xy_n: Array | None = None) -> Array:
        """(...,) bool: ``undistort(xy_d)`` is a genuine inverse (on the invertible branch, and
        distorting it back reproduces xy_d to ``tol`` normalised units, ~tol*f pixels).
        Pass ``xy_n = undistort(xy_d)`` if already computed."""
        xy_d = jnp.asarray(xy_d, dtype=_dtype(xy_d))
        if xy_n is None:
            xy_n = self.undistort(xy_d)
        back = self.distort(xy_n)
        err = jnp.max(jnp.abs(back - xy_d), axis=-1)
        ok = err <= tol * (1.0 + jnp.max(jnp.abs(xy_d), axis=-1))
        return ok & self.distort_valid(xy_n) & jnp.all(jnp.isfinite(xy_n), axis=-1)


class NoDistortion(AbstractDistortion):
    """Identity: an ideal pinhole."""

    def distort(self, xy_n: Array) -> Array:
        return jnp.asarray(xy_n, dtype=_dtype(xy_n))

    def undistort(self, xy_d: Array) -> Array:
        return jnp.asarray(xy_d, dtype=_dtype(xy_d))


class RadialPolynomial(AbstractDistortion):
    """RT-SLAM radial model ``xy_d = xy_n (1 + k1 r^2 + k2 r^4 + ... + kn r^2n)``, r = |xy_n|.

    ``correction`` (m,) optionally holds the RT-SLAM correction polynomial
    ``xy_n ~= xy_d (1 + c1 rd^2 + ... + cm rd^2m)`` used by ``undistort`` (one polynomial, no
    iterations; fit it with ``fit_correction``). Without it ``undistort`` is
    ``undistort_exact`` (Newton on the scalar radial equation).
    """

    k: Array
    correction: Array | None = None
    iters: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        if jnp.ndim(self.k) != 1:
            raise ValueError(f"RadialPolynomial.k must have shape (n,), got {jnp.shape(self.k)}")
        if self.correction is not None and jnp.ndim(self.correction) != 1:
            raise ValueError("RadialPolynomial.correction must have shape (m,) or be None")

    def distort(self, xy_n: Array) -> Array:
        xy_n = jnp.asarray(xy_n, dtype=_dtype(xy_n))
        r2 = jnp.sum(xy_n * xy_n, axis=-1, keepdims=True)
        return xy_n * (1.0 + _poly(_cast(self.k, xy_n), r2))

    def undistort(self, xy_d: Array) -> Array:
        if self.correction is None:
            return self.undistort_exact(xy_d)
        xy_d = jnp.asarray(xy_d, dtype=_dtype(xy_d))
        rd2 = jnp.sum(xy_d * xy_d, axis=-1, keepdims=True)
        return xy_d * (1.0 + _poly(_cast(self.correction, xy_d), rd2))

    def undistort_exact(self, xy_d: Array, iters: int | None = None) -> Array:
        """Exact inverse by Newton on the scalar radial equation (``iters`` default self.iters)."""
        xy_d = jnp.asarray(xy_d, dtype=_dtype(xy_d))
        rd2 = jnp.sum(xy_d * xy_d, axis=-1, keepdims=True)
        s = _radial_inverse_scale(_cast(self.k, xy_d), rd2, self.iters if iters is None else iters)
        return xy_d * s

    def distort_valid(self, xy_n: Array) -> Array:
        xy_n = jnp.asarray(xy_n, dtype=_dtype(xy_n))
        r2 = jnp.sum(xy_n * xy_n, axis=-1)
        return _radial_monotonic(_cast(self.k, xy_n), r2)


class RadTan(AbstractDistortion):
    """OpenCV plumb-bob: ``coeffs = [k1, k2, p1, p2, k3]`` (OpenCV ``distCoeffs`` order).

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
    ``undistort``: ``iters`` Newton steps with the analytic 2x2 Jacobian (OpenCV's
    ``undistortPoints`` uses a 5-step fixed-point iteration instead, less accurate at the
    image corners of strong lenses).
    """

    coeffs: Array
    iters: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        if jnp.shape(self.coeffs) != (5,):
            raise ValueError(f"RadTan.coeffs must have shape (5,), got {jnp.shape(self.coeffs)}")

    def _parts(self, xy: Array, coeffs: Array):
        k1, k2, p1, p2, k3 = (coeffs[i] for i in range(5))
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)  # d rad / d r2
        xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        j00 = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
        j01 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
        j11 = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
        return jnp.stack([xd, yd], axis=-1), (j00, j01, j01, j11)

    def distort(self, xy_n: Array) -> Array:
        xy_n = jnp.asarray(xy_n, dtype=_dtype(xy_n))
        return self._parts(xy_n, _cast(self.coeffs, xy_n))[0]

    def distort_jacobian(self, xy_n: Array) -> Array:
        """Analytic d xy_d / d xy_n, shape (..., 2, 2)."""
        xy_n = jnp.asarray(xy_n, dtype=_dtype(xy_n))
        j00, j01, j10, j11 = self._parts(xy_n, _cast(self.coeffs, xy_n))[1]
        return jnp.stack([jnp.stack([j00, j01], -1), jnp.stack([j10, j11], -1)], -2)

    def _newton_step(self, xy: Array, xy_d: Array, coeffs: Array, coeffs_j: Array) -> Array:
        f, jac = self._parts(xy, coeffs)
        if coeffs_j is not coeffs:
            _, jac = self._parts(xy, coeffs_j)
        a, b, c, d = jac
        r = f - xy_d
        det = a * d - b * c
        dx = safe_div(d * r[..., 0] - b * r[..., 1], det)
        dy = safe_div(a * r[..., 1] - c * r[..., 0], det)
        return xy - jnp.stack([dx, dy], axis=-1)

    def undistort(self, xy_d: Array) -> Array:
        xy_d = jnp.asarray(xy_d, dtype=_dtype(xy_d))
        coeffs = _cast(self.coeffs, xy_d)
        c_ng, xyd_ng = lax.stop_gradient(coeffs), lax.stop_gradient(xy_d)

        def body(_, xy):
            xy = self._newton_step(xy, xyd_ng, c_ng, c_ng)
            return jnp.clip(jnp.nan_to_num(xy), -_CLIP, _CLIP)

        xy = lax.stop_gradient(lax.fori_loop(0, self.iters, body, xyd_ng))
        xy = self._newton_step(xy, xy_d, coeffs, coeffs)
        return self._newton_step(xy, xy_d, coeffs, coeffs)

    def distort_valid(self, xy_n: Array) -> Array:
        xy_n = jnp.asarray(xy_n, dtype=_dtype(xy_n))
        a, b, c, d = self._parts(xy_n, _cast(self.coeffs, xy_n))[1]
        # det J > 0 and the radial part alone unfolded (det can turn positive again far out).
        r2 = jnp.sum(xy_n * xy_n, axis=-1)
        k = _cast(self.coeffs, xy_n)[jnp.array([0, 1, 4])]
        return (a * d - b * c > 0.0) & _radial_monotonic(k, r2)


def _atan_over_r(r2: Array) -> Array:
    """atan(r) / r as a function of r^2, smooth (value and gradient) at r = 0."""
    small = r2 < 1e-4
    r2_safe = jnp.where(small, jnp.ones_like(r2), r2)
    r = jnp.sqrt(r2_safe)
    series = 1.0 + r2 * (-1.0 / 3.0 + r2 * (1.0 / 5.0 - r2 / 7.0))
    return jnp.where(small, series, jnp.arctan(r) / r)


def _tan_over_theta(t2: Array) -> Array:
    """tan(theta) / theta as a function of theta^2 (theta in [0, pi/2)), smooth at 0."""
    small = t2 < 1e-4
    t2_safe = jnp.where(small, jnp.ones_like(t2), t2)
    t = jnp.sqrt(t2_safe)
    series = 1.0 + t2 * (1.0 / 3.0 + t2 * (2.0 / 15.0 + t2 * 17.0 / 315.0))
    return jnp.where(small, series, jnp.tan(t) / t)


class Equidistant(AbstractDistortion):
    """OpenCV fisheye: theta = atan(r), theta_d = theta (1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8)
    with t = theta, and ``xy_d = theta_d / r * xy_n`` (so |xy_d| = theta_d, radians).

    Smooth at r = 0 (value and gradient). ``undistort`` solves for theta by Newton and returns
    ``tan(theta) / theta_d * xy_d``; rays at or beyond 90 deg cannot be represented by x/z and
    are clamped (``undistort_valid`` is False there).
    """

    k: Array
    iters: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        if jnp.shape(self.k) != (4,):
            raise ValueError(f"Equidistant.k must have shape (4,), got {jnp.shape(self.k)}")

    def distort(self, xy_n: Array) -> Array:
        xy_n = jnp.asarray(xy_n, dtype=_dtype(xy_n))
        r2 = jnp.sum(xy_n * xy_n, axis=-1, keepdims=True)
        g = _atan_over_r(r2)  # theta / r
        t2 = r2 * g * g  # theta^2
        return xy_n * (g * (1.0 + _poly(_cast(self.k, xy_n), t2)))

    def undistort(self, xy_d: Array) -> Array:
        xy_d = jnp.asarray(xy_d, dtype=_dtype(xy_d))
        rd2 = jnp.sum(xy_d * xy_d, axis=-1, keepdims=True)  # theta_d^2
        s = _radial_inverse_scale(_cast(self.k, xy_d), rd2, self.iters)  # theta = s theta_d
        t2 = jnp.minimum(s * s * rd2, (0.5 * jnp.pi - 1e-4) ** 2)
        return xy_d * (s * _tan_over_theta(t2))

    def distort_valid(self, xy_n: Array) -> Array:
        xy_n = jnp.asarray(xy_n, dtype=_dtype(xy_n))
        r2 = jnp.sum(xy_n * xy_n, axis=-1)
        g = _atan_over_r(r2)
        return _radial_monotonic(_cast(self.k, xy_n), r2 * g * g)

    def undistort_valid(self, xy_d: Array, tol: float = 5e-3, xy_n: Array | None = None) -> Array:
        xy_d = jnp.asarray(xy_d, dtype=_dtype(xy_d))
        if xy_n is None:
            xy_n = self.undistort(xy_d)
        # theta < 90 deg - 1 mrad  <=>  |xy_n| = tan(theta) < tan(pi/2 - 1e-3) (= 1000).
        below_90 = jnp.sum(xy_n * xy_n, axis=-1) < 1e6
        return below_90 & super().undistort_valid(xy_d, tol, xy_n)
