"""Distortion models: inverses, Jacobians vs finite differences, fold detection, fitting."""

from __future__ import annotations

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_jacobian_matches_fd
from hypothesis import given, settings
from hypothesis import strategies as st

from jvslam.models._camera import Camera, Pinhole
from jvslam.models._distortion import (
    Equidistant,
    NoDistortion,
    RadialPolynomial,
    RadTan,
)
from jvslam.models._distortion_fit import (
    correction_report,
    fit_correction,
    radtan_to_radial,
)

EUROC_K = np.array([458.654, 457.296, 367.215, 248.375])
EUROC_D = np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0])

# A catalogue of realistic lenses: (name, distortion, extent of the normalised image).
CATALOGUE = [
    ("none", NoDistortion(), 0.8),
    ("radtan_euroc", RadTan(jnp.asarray(EUROC_D)), 0.75),
    ("radtan_k3", RadTan(jnp.array([-0.2664, -0.0386, 1.78e-3, -2.81e-4, 0.2384])), 0.6),
    ("radial3", RadialPolynomial(jnp.array([-0.28, 0.074, -0.0001])), 0.75),
    ("radial5", RadialPolynomial(jnp.array([-0.2, 0.05, -0.01, 0.002, -0.0002])), 0.7),
    ("fisheye", Equidistant(jnp.array([-0.013, 0.021, -0.018, 0.005])), 1.6),
    ("fisheye_strong", Equidistant(jnp.array([0.08, -0.05, 0.02, -0.004])), 2.5),
]
IDS = [c[0] for c in CATALOGUE]

# Fixed batch shape so that the jitted helpers compile once per distortion structure.
N_BATCH = 16


@eqx.filter_jit
def _roundtrip_n(dist, xy_n):
    return dist.undistort(dist.distort(xy_n))


@eqx.filter_jit
def _distort(dist, xy_n):
    return dist.distort(xy_n)


@eqx.filter_jit
def _roundtrip_d(dist, xy_d):
    return dist.distort(dist.undistort(xy_d))


def _sample(rng, extent, n=N_BATCH):
    xy = rng.uniform(-extent, extent, (n, 2))
    xy[0] = 0.0  # the optical axis
    xy[1] = [extent, extent * 0.75]  # an image corner
    return xy


@eqx.filter_jit
def _inverse_checks(dist, xy_n):
    xy_d = dist.distort(xy_n)
    return dist.undistort(xy_d), dist.distort_valid(xy_n), dist.undistort_valid(xy_d)


@pytest.mark.parametrize("name,dist,extent", CATALOGUE, ids=IDS)
def test_distort_undistort_inverse(name, dist, extent):
    xy = _sample(np.random.default_rng(1), extent)
    back, ok_n, ok_d = _inverse_checks(dist, jnp.asarray(xy))
    np.testing.assert_allclose(np.asarray(back), xy, atol=1e-11)
    assert np.all(np.asarray(ok_n)) and np.all(np.asarray(ok_d))


@settings(max_examples=30, deadline=None)
@given(
    idx=st.integers(0, len(CATALOGUE) - 1),
    seed=st.integers(0, 2**31 - 1),
    frac=st.floats(0.0, 1.0),
)
def test_roundtrip_property(idx, seed, frac):
    _, dist, extent = CATALOGUE[idx]
    xy = jnp.asarray(_sample(np.random.default_rng(seed), extent * max(frac, 1e-6)))
    np.testing.assert_allclose(np.asarray(_roundtrip_n(dist, xy)), np.asarray(xy), atol=1e-10)
    xy_d = _distort(dist, xy)
    np.testing.assert_allclose(np.asarray(_roundtrip_d(dist, xy_d)), np.asarray(xy_d), atol=1e-10)


def _param_fn(dist, which):
    """f(params) -> distortion with those parameters (for Jacobians w.r.t. parameters)."""
    field = {"RadTan": "coeffs", "Equidistant": "k", "RadialPolynomial": "k"}[type(dist).__name__]
    p0 = np.asarray(getattr(dist, field))

    def build(p):
        return eqx.tree_at(lambda d: getattr(d, field), dist, p)

    return p0, build


# none / radial3 / fisheye are also differentiated through the camera in test_camera.py.
JAC_CASES = [c for c in CATALOGUE if c[0] in ("radtan_k3", "radial5", "fisheye_strong")]


@pytest.mark.parametrize("name,dist,extent", JAC_CASES, ids=[c[0] for c in JAC_CASES])
def test_jacobians_match_fd(name, dist, extent):
    """d(distort, undistort) / d(point, parameters) vs central differences, float64, at the
    optical axis (r = 0), a generic point and an image corner (one stacked input: 3 compiles)."""
    xy = np.array([[0.0, 0.0], [0.31, -0.17], [extent, 0.75 * extent]])
    xy_d = np.asarray(jax.jit(lambda x: dist.distort(x))(jnp.asarray(xy)))
    if isinstance(dist, NoDistortion):
        p0, build = np.zeros(0), lambda p: dist
    else:
        p0, build = _param_fn(dist, "distort")
    n = xy.size

    @jax.jit
    def f(z):
        d = build(z[2 * n :])
        return jnp.concatenate(
            [
                d.distort(z[:n].reshape(-1, 2)).ravel(),
                d.undistort(z[n : 2 * n].reshape(-1, 2)).ravel(),
            ]
        )

    assert_jacobian_matches_fd(f, np.concatenate([xy.ravel(), xy_d.ravel(), p0]), atol=1e-8)


@pytest.mark.parametrize("name,dist,extent", JAC_CASES, ids=[c[0] for c in JAC_CASES])
def test_undistort_second_derivatives_match_fd(name, dist, extent):
    """The derivative of undistort's Jacobian (in the point and the coefficients) vs central
    differences of that Jacobian: the EKF's Jacobians contain undistort (landmark
    initialisation), and a gradient through the filter differentiates them once more."""
    xy = np.array([[0.31, -0.17], [0.8 * extent, -0.6 * extent]])
    xy_d = np.asarray(jax.jit(lambda x: dist.distort(x))(jnp.asarray(xy)))
    p0, build = _param_fn(dist, "distort")
    n = xy_d.size

    def und(z):
        return build(z[n:]).undistort(z[:n].reshape(-1, 2)).ravel()

    jac = jax.jit(jax.jacfwd(und))
    assert_jacobian_matches_fd(
        lambda z: jac(z).ravel(), np.concatenate([xy_d.ravel(), p0]), rtol=1e-5, atol=1e-6
    )


def test_radtan_jacobian_analytic_matches_autodiff():
    dist = CATALOGUE[2][1]
    xy = jnp.asarray(np.random.default_rng(3).uniform(-0.6, 0.6, (N_BATCH, 2)))
    J = jax.jit(lambda x: dist.distort_jacobian(x))(xy)
    J_ad = jax.jit(jax.vmap(jax.jacfwd(lambda x: dist.distort(x))))(xy)
    np.testing.assert_allclose(np.asarray(J), np.asarray(J_ad), rtol=1e-12, atol=1e-14)


def test_radial_exact_newton_inverse():
    dist = RadialPolynomial(jnp.array([-0.28, 0.074, -0.0001]))
    r = np.linspace(0.0, 1.2, 200)
    ang = np.linspace(0, 2 * np.pi, 200)
    xy = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
    xy_d = jax.jit(lambda x: dist.distort(x))(jnp.asarray(xy))
    inv = jax.jit(lambda x: dist.undistort_exact(x))(xy_d)
    np.testing.assert_allclose(np.asarray(inv), xy, atol=1e-9, rtol=0)


def test_fold_over_is_invalid():
    dv = eqx.filter_jit(lambda d, x: d.distort_valid(x))
    uv_ = eqx.filter_jit(lambda d, x: d.undistort_valid(x))
    # k1 < 0: r_d = r (1 + k1 r^2) folds back at r = 1 / sqrt(-3 k1).
    k1 = -0.3
    dist = RadialPolynomial(jnp.array([k1]))
    r_fold = 1.0 / np.sqrt(-3 * k1)
    inside = jnp.array([[0.9 * r_fold, 0.0]])
    beyond = jnp.array([[1.1 * r_fold, 0.0]])
    assert bool(dv(dist, inside)[0]) and not bool(dv(dist, beyond)[0])
    # The same for radtan with only k1.
    rt = RadTan(jnp.array([-0.3, 0.0, 0.0, 0.0, 0.0]))
    assert bool(dv(rt, inside)[0]) and not bool(dv(rt, beyond)[0])
    # A distorted radius beyond the fold maximum has no inverse.
    rd_max = r_fold * (1 + k1 * r_fold**2)
    assert not bool(uv_(dist, jnp.array([[1.05 * rd_max, 0.0]]))[0])
    assert bool(uv_(dist, jnp.array([[0.95 * rd_max, 0.0]]))[0])
    assert np.all(np.isfinite(np.asarray(dist.undistort(jnp.array([[5.0, 3.0]])))))


def test_fisheye_beyond_90_deg_invalid_but_finite():
    dist = Equidistant(jnp.zeros(4))
    xy_d = jnp.array([[2.0, 0.0], [1.5, 0.0]])  # theta_d = 2 rad > pi / 2
    xy_n = jax.jit(lambda x: dist.undistort(x))(xy_d)
    assert np.all(np.isfinite(np.asarray(xy_n)))
    valid = jax.jit(lambda x: dist.undistort_valid(x))(xy_d)
    np.testing.assert_array_equal(np.asarray(valid), [False, True])
    g = jax.jit(jax.jacrev(lambda x: jnp.sum(dist.undistort(x))))(xy_d)
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("name,dist,extent", CATALOGUE, ids=IDS)
def test_follows_float32(name, dist, extent):
    xy = jnp.asarray(_sample(np.random.default_rng(5), extent), dtype=jnp.float32)
    xy_n = _roundtrip_n(dist, xy)
    assert xy_n.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(xy_n), np.asarray(xy), atol=2e-5)


def test_vmap_jit_batched_equals_per_point():
    dist = CATALOGUE[2][1]
    xy = jnp.asarray(_sample(np.random.default_rng(6), 0.6))
    batched = jax.jit(lambda x: dist.undistort(x))(xy)
    one = jax.jit(lambda x: dist.undistort(x))
    per = jnp.stack([one(xy[i]) for i in range(3)])
    vm = jax.vmap(dist.undistort)(xy)
    np.testing.assert_allclose(np.asarray(batched[:3]), np.asarray(per), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(vm), rtol=0, atol=1e-15)


def test_correction_polynomial_accuracy():
    # A moderate lens (OpenCV chessboard camera, radial part), 640x480.
    intr = Pinhole(535.9, 535.9, 342.3, 235.6, 640, 480)
    dist = RadialPolynomial(jnp.array([-0.12, 0.02]))
    fitted = fit_correction(dist, intr, order=4, n_samples=1024)
    assert fitted.correction is not None and fitted.correction.shape == (4,)
    rep = correction_report(fitted, intr, n_samples=1024)
    assert rep["max_px"] < 0.05, rep
    assert rep["exact_max_px"] < 1e-9
    # Reported error is what undistort then actually does, checked on fresh random pixels.
    uv = np.random.default_rng(7).uniform([0, 0], [639, 479], (500, 2))
    xy_d = intr.to_normalised(jnp.asarray(uv))
    back = intr.to_pixels(dist.distort(fitted.undistort(xy_d)))
    assert np.max(np.linalg.norm(np.asarray(back) - uv, axis=-1)) <= rep["max_px"] * 1.05 + 1e-9


def _read_euroc_cam0(shared_data):
    path = shared_data / "euroc-v101-micro" / "mav0" / "cam0" / "sensor.yaml"
    if not path.is_file():
        pytest.skip("EuRoC cam0 sensor.yaml absent")
    text = path.read_text()

    def vec(key):
        m = re.search(key + r":\s*\[([^\]]*)\]", text)
        return np.array([float(x) for x in m.group(1).split(",")])

    intr = vec("intrinsics")
    dist = vec("distortion_coefficients")
    w, h = (int(x) for x in vec("resolution"))
    assert "radial-tangential" in text
    return intr, dist, w, h


def test_radtan_to_radial_euroc(shared_data):
    (fx, fy, cx, cy), d, w, h = _read_euroc_cam0(shared_data)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    cam = Camera.from_opencv(K, d, w, h, model="radtan")
    radial, rep = radtan_to_radial(cam, n_coeffs=3, n_samples=1024)
    assert isinstance(radial.distortion, RadialPolynomial)
    for key in ("dropped_tangential", "radial_fit"):
        assert np.isfinite(rep[key]["max_px"]) and rep[key]["n"] > 900
    # EuRoC's tangential terms are tiny: dropping them costs well under a pixel.
    assert rep["dropped_tangential"]["max_px"] < 1.0
    assert rep["radial_fit"]["rms_px"] <= rep["dropped_tangential"]["rms_px"] + 1e-9
    # The fitted camera reproduces the radtan projections within the reported error.
    rng = np.random.default_rng(8)
    uv = rng.uniform([0, 0], [w - 1, h - 1], (400, 2))
    ray, ok = eqx.filter_jit(lambda c, x: c.unproject(x))(cam, jnp.asarray(uv))
    uv2, ok2 = eqx.filter_jit(lambda c, x: c.project(x, check_image=False))(radial, ray)
    err = np.linalg.norm(np.asarray(uv2) - uv, axis=-1)[np.asarray(ok & ok2)]
    assert err.size > 350
    assert err.max() <= rep["max_px"] * 1.05 + 1e-9


def test_radtan_to_radial_quantifies_large_tangential():
    # A strongly decentred lens: dropping p1, p2 costs many pixels; refitting K recovers much.
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cam = Camera.from_opencv(K, np.array([-0.2, 0.05, 0.004, -0.003, 0.0]), 640, 480)
    _, rep = radtan_to_radial(cam, n_coeffs=3, n_samples=1024, refit_intrinsics=True)
    assert rep["dropped_tangential"]["max_px"] > 2.0
    assert rep["radial_fit"]["rms_px"] <= rep["dropped_tangential"]["rms_px"]
    assert rep["radial_refit_intrinsics"]["rms_px"] < 0.8 * rep["dropped_tangential"]["rms_px"]
    st_ = rep["radial_refit_intrinsics"]  # optimistix result checked (the default raises)
    assert st_["converged"] is True and st_["result"] == "successful" and st_["steps"] > 1


def test_distortion_fit_checks_optimistix_result_code():
    # Regression: optimistix ran with throw=False and only finiteness was checked, so an
    # unconverged Levenberg-Marquardt refit (e.g. max_steps reached) was returned silently.
    intr = Pinhole(535.9, 535.9, 342.3, 235.6, 640, 480)
    dist = RadialPolynomial(jnp.array([-0.12, 0.02]))
    with pytest.raises(Exception, match="did not converge"):
        jax.block_until_ready(fit_correction(dist, intr, order=4, n_samples=256, max_steps=1))
    linear = fit_correction(dist, intr, order=4, n_samples=256, refine=False)
    fallback = fit_correction(dist, intr, order=4, n_samples=256, max_steps=1, on_failure="linear")
    np.testing.assert_array_equal(np.asarray(fallback.correction), np.asarray(linear.correction))
    with pytest.raises(ValueError, match="on_failure"):
        fit_correction(dist, intr, on_failure="ignore")


def test_radtan_to_radial_checks_optimistix_result_code():
    # Regression (as above) for the intrinsics refit of radtan_to_radial.
    from jvslam.models._distortion_fit import DistortionFitError

    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cam = Camera.from_opencv(K, np.array([-0.2, 0.05, 0.004, -0.003, 0.0]), 640, 480)
    kw = dict(n_coeffs=3, n_samples=256, refit_intrinsics=True)
    with pytest.raises(DistortionFitError, match="did not converge after 1 steps"):
        radtan_to_radial(cam, max_steps=1, **kw)
    best, rep = radtan_to_radial(cam, max_steps=1, on_failure="linear", **kw)
    st_ = rep["radial_refit_intrinsics"]
    assert st_["converged"] is False and "maximum number of steps" in st_["result"]
    assert st_["rms_px"] == pytest.approx(rep["radial_fit"]["rms_px"])  # the linear fit kept
