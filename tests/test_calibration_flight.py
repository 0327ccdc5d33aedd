"""Flight calibration: body rotation interpolation, the epipolar pair fit, the refinement
residual's Jacobian, recovery on synthetic rotations, degenerate motion and bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam.calibration import CalibrationError, calibrate_flight, rotation_error_deg
from jvslam.calibration._body_rotation import (
    make_body_rates,
    rates_from_attitude,
    relative_rotation,
)
from jvslam.calibration._camera_rotation import fit_rotation_from_rays
from jvslam.calibration._flight import (
    CameraRotations,
    _jac_fn,
    calibrate_from_rotations,
    make_residual_fn,
    parameter_std,
)
from jvslam.models import so3_exp


def _rate(t: np.ndarray, axes: str = "xyz") -> np.ndarray:
    """Smooth body rate (rad/s) with angular acceleration on every axis in ``axes``."""
    w = np.zeros((t.shape[0], 3))
    amp = {"x": 0.25, "y": 0.18, "z": 0.22}
    for k, ax in enumerate("xyz"):
        if ax in axes:
            w[:, k] = amp[ax] * (np.sin(2 * np.pi * (0.6 + 0.3 * k) * t + k)
                                 + 0.5 * np.sin(2 * np.pi * (1.3 + 0.2 * k) * t + 2 * k))  # fmt: skip
    return w


def _fine_rates(duration: float, axes: str = "xyz"):
    t = np.arange(0.0, duration, 1e-3)
    return make_body_rates(t, _rate(t, axes))


def _synthetic(offset=0.1234, duration=24.0, axes="xyz", noise=3e-5, seed=0, bias=(0.004, -0.003, 0.002)):
    rng = np.random.default_rng(seed)
    R_cb = np.asarray(so3_exp(jnp.asarray([1.3, -0.4, 1.1])), np.float64)
    fine = _fine_rates(duration + 3.0, axes)
    # gyro: instantaneous rate at 200 Hz + bias + white noise
    tg = np.arange(0.0, duration + 3.0, 0.005)
    wg = _rate(tg, axes) + np.asarray(bias) + rng.normal(0, 2e-4 / np.sqrt(0.005), (tg.size, 3))
    # frames: irregular 30-100 ms, camera clock t_cam = t_imu - offset
    iv = rng.uniform(0.03, 0.1, 600)
    t_imu = 1.2 + np.concatenate([[0.0], np.cumsum(iv)])
    t_imu = t_imu[t_imu < duration + 1.0]
    t_cam = t_imu - offset
    with jax.enable_x64(True):
        pb = np.asarray(relative_rotation(fine, jnp.asarray(t_imu[:-1]), jnp.asarray(t_imu[1:])))
    phi = pb @ R_cb.T + rng.normal(0, noise, pb.shape)
    P = phi.shape[0]
    rot = CameraRotations(
        t_cam[:-1], t_cam[1:], phi, np.tile(noise**2 * np.eye(3), (P, 1, 1)), np.zeros((P, 3)),
        np.full(P, 200), np.zeros(P, bool), 1.0, np.arange(P + 1), None, None, None,
    )  # fmt: skip
    return rot, tg, wg, R_cb


def test_relative_rotation_fixed_axis_exact():
    # rotation about a fixed axis: the relative rotation is the integral of the rate, exactly
    t = np.arange(0.0, 2.0, 0.005)
    n = np.array([0.48, -0.6, 0.64])
    a = 0.3 + 0.4 * t  # linear rate: piecewise-linear interpolation is exact
    rates = make_body_rates(t, a[:, None] * n)
    with jax.enable_x64(True):
        t0, t1 = jnp.asarray([0.1234, 0.5]), jnp.asarray([0.9876, 1.7])
        got = np.asarray(relative_rotation(rates, t0, t1))
    ang = lambda x: 0.3 * x + 0.2 * x * x  # noqa: E731
    want = (ang(np.asarray(t1)) - ang(np.asarray(t0)))[:, None] * n
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_relative_rotation_general_vs_fine_integration():
    # a 200 Hz piecewise-linear interpolant of a smooth 3-axis rate vs a 10 kHz integration
    fine = make_body_rates(np.arange(0, 3, 1e-4), _rate(np.arange(0, 3, 1e-4)))
    tg = np.arange(0, 3, 0.005)
    coarse = make_body_rates(tg, _rate(tg))
    with jax.enable_x64(True):
        t0 = jnp.linspace(0.2, 2.5, 50)
        a = np.asarray(relative_rotation(fine, t0, t0 + 0.055))
        b = np.asarray(relative_rotation(coarse, t0, t0 + 0.055))
    assert np.max(np.abs(a - b)) < 5e-6  # rad, vs ~1e-2 rad of rotation (flow noise ~3e-5)


def test_rates_from_attitude_round_trip():
    t = np.arange(0, 2, 0.03)
    fine = _fine_rates(2.5)
    with jax.enable_x64(True):
        from jvslam.calibration._body_rotation import attitude_at

        q = np.asarray(attitude_at(fine, jnp.asarray(t)))
        tm, w = rates_from_attitude(t, q)
        rates = make_body_rates(tm, w)
        # relative rotations between the attitude samples are reproduced to second order
        a = np.asarray(relative_rotation(fine, jnp.asarray(tm[5:-5]), jnp.asarray(tm[6:-4])))
        b = np.asarray(relative_rotation(rates, jnp.asarray(tm[5:-5]), jnp.asarray(tm[6:-4])))
    # trapezoid error of 30 ms samples of a 1.7 Hz, 0.25 rad/s rate: ~T^3 |d3w/dt3| / 12
    assert np.max(np.abs(a - b)) < 1e-4


def test_pair_fit_recovers_rotation_with_translation_and_outliers():
    rng = np.random.default_rng(0)
    n = 256
    xy = rng.uniform(-0.6, 0.45, (n, 2))
    z = rng.uniform(80, 400, n)
    p0 = np.c_[xy * z[:, None], z]
    phi_true = np.array([0.01, -0.02, 0.005])
    R01 = np.asarray(so3_exp(jnp.asarray(phi_true)), np.float64)  # R_c0_from_c1
    tr = np.array([0.1, -0.3, 0.8])
    p1 = (p0 - tr) @ R01
    a = p0 / np.linalg.norm(p0, axis=1, keepdims=True)
    b = p1 / np.linalg.norm(p1, axis=1, keepdims=True) + rng.normal(0, 2e-4, (n, 3))
    b[:20] += rng.normal(0, 0.02, (20, 3))  # gross flow errors
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    out = jax.jit(fit_rotation_from_rays)(jnp.asarray(a), jnp.asarray(b), jnp.ones(n))
    err = np.asarray(out["phi"]) - phi_true
    std = np.sqrt(np.diag(np.asarray(out["cov"])))
    assert np.all(np.abs(err) < 1.5e-4), err  # 0.08 px at f = 520
    assert np.all(np.abs(err) < 5 * std + 2e-5)
    t_true = -R01.T @ tr
    t_true /= np.linalg.norm(t_true)
    assert abs(abs(float(np.dot(np.asarray(out["t"]), t_true))) - 1.0) < 1e-3


def test_pair_fit_translation_prior():
    # forward flight over near ground (strong parallax, narrow field of view): the free fit
    # trades rotation against translation; the true direction as a prior removes that, and a
    # zero prior vector is the free fit
    rng = np.random.default_rng(4)
    n = 256  # the shapes of the test above: its compiled free fit is reused
    xy = rng.uniform(-0.35, 0.35, (n, 2))
    z = rng.uniform(20, 60, n)
    p0 = np.c_[xy * z[:, None], z]
    phi_true = np.array([0.004, -0.006, 0.002])
    R01 = np.asarray(so3_exp(jnp.asarray(phi_true)), np.float64)
    tr = np.array([0.3, 0.2, 1.0])
    p1 = (p0 - tr) @ R01
    a = p0 / np.linalg.norm(p0, axis=1, keepdims=True)
    b = p1 / np.linalg.norm(p1, axis=1, keepdims=True) + rng.normal(0, 3e-4, (n, 3))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    t_true = -R01.T @ tr
    t_true /= np.linalg.norm(t_true)
    fit = jax.jit(lambda a, b, w, t: fit_rotation_from_rays(a, b, w, t_prior=t, t_prior_std=1e-3))
    free = jax.jit(fit_rotation_from_rays)(jnp.asarray(a), jnp.asarray(b), jnp.ones(n))
    zero = fit(jnp.asarray(a), jnp.asarray(b), jnp.ones(n), jnp.zeros(3))
    known = fit(jnp.asarray(a), jnp.asarray(b), jnp.ones(n), jnp.asarray(-t_true))  # sign free
    np.testing.assert_allclose(np.asarray(zero["phi"]), np.asarray(free["phi"]), atol=1e-12)
    e_free = np.linalg.norm(np.asarray(free["phi"]) - phi_true)
    e_known = np.linalg.norm(np.asarray(known["phi"]) - phi_true)
    assert e_known < e_free, (e_known, e_free)
    # the prior tightens the rotation covariance (the translation no longer trades with it),
    # and the error stays within its own (smaller) standard deviation
    tr_known, tr_free = np.trace(np.asarray(known["cov"])), np.trace(np.asarray(free["cov"]))
    assert tr_known < 0.8 * tr_free, (tr_known, tr_free)
    assert e_known < 3 * np.sqrt(tr_known)
    assert abs(float(np.dot(np.asarray(known["t"]), t_true))) > 1 - 1e-5


def test_residual_jacobian_vs_finite_differences():
    rot, tg, wg, R_cb = _synthetic()  # the shapes of the recovery tests: shared compiles
    rates = make_body_rates(tg, wg, np.array([0.001, 0.0, -0.001]))
    free = ("offset", "rotation", "bias", "focal")
    residuals, _ = make_residual_fn(free)
    P = rot.phi.shape[0]
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        args = {
            "rates": rates, "t0": jnp.asarray(rot.t0_cam), "t1": jnp.asarray(rot.t1_cam),
            "phi": jnp.asarray(rot.phi), "dphi": jnp.asarray(rng.normal(0, 0.01, (P, 3))),
            "L": jnp.asarray(np.tile(np.eye(3) * 1e3, (P, 1, 1))),
            "w": jnp.asarray(rng.uniform(0.5, 1, P)), "dt": jnp.asarray(rot.t1_cam - rot.t0_cam),
            "R0": jnp.asarray(R_cb), "offset0": jnp.asarray(0.12), "bias0": jnp.zeros(3),
            "s0": jnp.asarray(1.0), "s_lin": jnp.asarray(1.0),
        }  # fmt: skip
        theta = jnp.asarray([0.1231, 0.01, -0.02, 0.005, 0.003, -0.002, 0.001, 1.01])
        # the refinement's own jitted Jacobian and residuals (compiled once, shared with the
        # focal refinement test below: same shapes); reverse mode as a second opinion
        J = np.asarray(_jac_fn(free)(theta, args)[0])
        Jr = np.asarray(jax.jit(jax.jacrev(residuals))(theta, args))
        res_fn = _jac_fn(free, jac=False)
        h = np.array([1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6])
        fd = np.stack([
            (np.asarray(res_fn(theta.at[i].add(h[i]), args))
             - np.asarray(res_fn(theta.at[i].add(-h[i]), args))) / (2 * h[i])
            for i in range(theta.shape[0])
        ], axis=1)  # fmt: skip
    scale = np.max(np.abs(fd), axis=0)
    np.testing.assert_allclose(J, fd, atol=1e-6 * scale.max(), rtol=1e-5)
    np.testing.assert_allclose(Jr, J, atol=1e-9 * scale.max())


@pytest.mark.parametrize("offset", [0.1234, -0.4321])
def test_recovery_on_synthetic_rotations(offset):
    rot, tg, wg, R_cb = _synthetic(offset=offset)
    with _no_warn():
        res = calibrate_from_rotations(rot, tg, wg, "gyro")
    assert abs(res.t_offset_cam_to_imu - offset) < 2e-4  # 0.2 ms
    assert abs(res.t_offset_cam_to_imu - offset) < 5 * res.t_offset_std + 2e-5
    assert rotation_error_deg(res.R_cam_from_body, R_cb) < 0.05
    np.testing.assert_allclose(res.gyro_bias, [0.004, -0.003, 0.002], atol=3e-4)
    assert res.solver["result"] == ""  # optimistix RESULTS.successful has an empty message


class _no_warn:
    def __enter__(self):
        import warnings

        self.cm = warnings.catch_warnings()
        self.cm.__enter__()
        warnings.simplefilter("ignore")

    def __exit__(self, *a):
        return self.cm.__exit__(*a)


def test_degenerate_pair_covariances_are_left_out():
    # regression (demo flight, seed 7): textureless pairs (0-3 usable windows) carry NaN or
    # indefinite covariances; whitening every pair raised LinAlgError ("not positive definite")
    rot, tg, wg, R_cb = _synthetic()
    indefinite = np.diag([-4.7e7, -2.7e-10, 1.0e7])  # as measured on the demo flight
    rot.phi[:10], rot.cov[:10], rot.low_texture[:10] = np.nan, np.nan, True
    rot.cov[10:20], rot.low_texture[10:20] = indefinite, True
    rot.cov[20:25] = indefinite  # not flagged low-texture: the SPD check drops them
    with _no_warn():
        res = calibrate_from_rotations(rot, tg, wg, "gyro")
    assert any("singular rotation covariance" in w and w.startswith("5 of") for w in res.warnings)
    assert abs(res.t_offset_cam_to_imu - 0.1234) < 2e-4
    assert rotation_error_deg(res.R_cam_from_body, R_cb) < 0.05
    assert np.isfinite(res.t_offset_std) and np.all(np.isfinite(res.rotation_std))
    assert res.n_used <= rot.phi.shape[0] - 25


def test_parameter_std_pseudo_inverse_and_null_directions():
    rng = np.random.default_rng(3)
    J = rng.normal(size=(60, 4)) * np.array([1e3, 1.0, 1e-2, 10.0])  # mixed units
    np.testing.assert_allclose(parameter_std(J, 2.0),
                               np.sqrt(2.0 * np.diag(np.linalg.inv(J.T @ J))), rtol=1e-8)  # fmt: skip
    # parameters 1 and 2 enter only as p1 + 3 p2: both undetermined (inf), 0 and 3 keep the
    # std of the reduced problem (estimable: the same for any generalised inverse)
    J2 = J.copy()
    J2[:, 2] = 3.0 * J2[:, 1]
    std = parameter_std(J2)
    assert np.isinf(std[1]) and np.isinf(std[2])
    red = np.sqrt(np.diag(np.linalg.inv(J[:, [0, 1, 3]].T @ J[:, [0, 1, 3]])))
    np.testing.assert_allclose(std[[0, 3]], red[[0, 2]], rtol=1e-6)
    assert np.all(np.isinf(parameter_std(np.zeros((5, 2)))))


def test_degenerate_motion_flagged():
    # rotation about body x only: the mount rotation about that axis is not determined
    rot, tg, wg, R_cb = _synthetic(axes="x")
    with _no_warn():
        res = calibrate_from_rotations(rot, tg, wg, "gyro", refine_bias=False)
    assert any("too little rotation about body axis" in w for w in res.warnings), res.warnings
    assert abs(res.t_offset_cam_to_imu - 0.1234) < 1e-3  # the offset is still determined


def test_offset_outside_search_range():
    rot, tg, wg, _ = _synthetic(offset=0.5)
    # inside the range only a spurious minimum (normalised residual ~0.98 vs 4e-4 at the truth)
    with pytest.raises(CalibrationError, match="outside the search range"):
        calibrate_from_rotations(rot, tg, wg, "gyro", offset_range=(-0.3, 0.3))
    # the true offset just beyond the end of the range: the optimum sits at the edge
    with pytest.raises(CalibrationError, match="edge of the search range"):
        calibrate_from_rotations(rot, tg, wg, "gyro", offset_range=(-0.49, 0.49))


def test_no_rotation_is_an_error():
    rot, tg, wg, _ = _synthetic()
    rot.phi = np.random.default_rng(0).normal(0, 3e-5, rot.phi.shape)
    with pytest.raises(CalibrationError, match="too little rotation"):
        calibrate_from_rotations(rot, tg, wg * 0, "gyro")


def _dataset(with_images=True, imu_shift_s=0.0):
    from jvslam.io import CameraInfo, Dataset, ImageStream, Stream

    t = np.arange(0, 5, 0.005)
    ds = Dataset(source="test.mcap")
    ds.streams["imu"] = Stream("imu", ((t + imu_shift_s) * 1e9).astype(np.int64),
                               {"gyro": _rate(t), "accel": np.zeros((t.size, 3))})  # fmt: skip
    if with_images:
        tf = np.arange(0, 5, 0.05)
        ds.images["camera"] = ImageStream((tf * 1e9).astype(np.int64),
                                          lambda i: np.zeros((48, 64, 3), np.uint8), 64, 48)
        ds.camera_info["camera"] = CameraInfo(64, 48, [[50, 0, 32], [0, 50, 24], [0, 0, 1]],
                                              np.zeros(5))  # fmt: skip
    return ds


def test_bad_input_one_line_errors(tmp_path):
    with pytest.raises(CalibrationError, match="no camera frames"):
        calibrate_flight(_dataset(with_images=False))
    with pytest.raises(CalibrationError, match="no gyro overlap"):
        calibrate_flight(_dataset(imu_shift_s=100.0))
    with pytest.raises(CalibrationError, match="not found"):
        calibrate_flight(tmp_path / "missing.mcap")
    ds = _dataset()
    del ds.streams["imu"]
    with pytest.raises(CalibrationError, match="telemetry"):
        calibrate_flight(ds)


@pytest.mark.slow  # ~20 s: compiles the refinement with the focal scale free
def test_focal_refinement_leaves_the_callers_rotations_alone(monkeypatch):
    # regression: with refine_focal the pairs are re-fitted at the new focal scale, and that
    # re-fit used to overwrite the caller's rot.phi / cov / dphi_dscale / focal_scale in place
    # (a second call on the same rotations, e.g. the benchmark's next row, started from them)
    import jvslam.calibration._flight as fl

    rot, tg, wg, R_cb = _synthetic()  # the shapes of the tests above: shared compiles
    # measured rotations 3 % short: phi(s) = phi_true (1 - 0.03) + phi_true (s - 1)
    true_scale = 1.03
    phi_true = rot.phi.copy()
    rot.phi = phi_true * (2.0 - true_scale)
    rot.dphi_dscale = phi_true.copy()
    P = rot.phi.shape[0]
    rot.centers, rot.flow, rot.weight = np.zeros((4, 2)), np.zeros((P, 4, 2)), np.ones((P, 4))
    calls = []

    def refit(camera, centers, flow, weight, s=1.0, progress=None):
        # the pair fit as a function of the focal scale, linear as the refinement assumes
        calls.append(float(s))
        return {"phi": phi_true * (2.0 - true_scale) + phi_true * (s - 1.0), "cov": rot.cov.copy(),
                "dphi": phi_true.copy(), "n_used": np.full(P, 200)}  # fmt: skip

    monkeypatch.setattr(fl, "fit_pairs", refit)
    from jvslam.models import Camera

    cam = Camera.from_opencv(np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), np.zeros(5), 64,
                             48, "radtan")  # fmt: skip
    before = {k: np.array(getattr(rot, k), copy=True) for k in ("phi", "cov", "dphi_dscale")}
    with _no_warn():
        res = calibrate_from_rotations(rot, tg, wg, "gyro", camera=cam, refine_focal=True,
                                       keep_rotations=True)  # fmt: skip
    assert calls, "the focal moved by > 0.2 %: the pairs must have been re-fitted"
    assert abs(res.focal_scale - true_scale) < 2e-3
    for k, v in before.items():
        np.testing.assert_array_equal(getattr(rot, k), v, err_msg=k)
    assert rot.focal_scale == 1.0
    assert float(res.camera.intrinsics.fx) == pytest.approx(50.0 * res.focal_scale)
    # the returned rotations are the re-fitted copy
    assert res.rotations is not rot and res.rotations.focal_scale == pytest.approx(calls[-1])


def test_frame_step():
    from jvslam.calibration._flight import frame_step

    t = np.arange(1120) * 0.054  # the simulator's 60 s flight
    assert frame_step(t, 0.25) == 5 and frame_step(t, None) == 1 and frame_step(t, 0.0) == 1
    assert frame_step(t, 0.01) == 1
    # a short clip keeps at least 50 pairs
    assert frame_step(np.arange(120) * 0.05, 0.25) == 2
    assert frame_step(np.arange(40) * 0.05, 0.25) == 1



def test_body_noise_variance_components():
    # attitude-only refinement: the body-frame noise (rad^2/s, here 2.5x larger about body z,
    # as the FC attitude error) is what the pair residuals carry beyond the camera covariance;
    # recovered from 400 pairs with varying intervals and camera covariances
    from jvslam.calibration._flight import _body_noise

    rng = np.random.default_rng(5)
    R_cb = np.asarray(so3_exp(jnp.asarray([1.3, -0.4, 1.1])), np.float64)
    q = np.array([4e-3, 4e-3, 1e-2])  # rad / sqrt(s) per body axis
    P = 400
    dt = rng.uniform(0.2, 0.3, P)
    A = rng.normal(0.0, 1e-3, (P, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + 1e-7 * np.eye(3)  # camera covariances, ~(1-2 mrad)^2
    n_body = rng.normal(0.0, 1.0, (P, 3)) * q * np.sqrt(dt)[:, None]
    m_cam = np.einsum("kij,kj->ki", np.linalg.cholesky(cov), rng.normal(0.0, 1.0, (P, 3)))
    e = n_body @ R_cb.T + m_cam
    sel = np.ones(P, bool)
    Q = _body_noise(e, R_cb, cov, 0.0, dt, sel)
    np.testing.assert_allclose(np.sqrt(np.diag(Q)), q, rtol=0.15)
    assert np.all(np.abs(Q - np.diag(np.diag(Q))) < 0.2 * q[0] ** 2)
    # residuals the camera covariance explains fully: the floor, positive definite
    Q0 = _body_noise(m_cam, R_cb, cov, 0.0, dt, sel, floor=1e-4)
    assert np.all(np.linalg.eigvalsh(Q0) >= 1e-8 * (1 - 1e-9))
    assert np.max(np.linalg.eigvalsh(Q0)) < (1e-3) ** 2
