"""Core of jvslam.flow: pyramid, sampling, template matching strategies, quality, hierarchy.

References: OpenCV (pyrDown, remap, warpAffine, calcOpticalFlowPyrLK), analytic textures with
exactly known warps, finite differences, jax.jacfwd, Middlebury ground truth.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jvslam.flow as F
from jvslam.flow._inverse_compositional import inverse_compositional
from jvslam.flow._quality import match_quality
from jvslam.flow._template import evaluate, interpolation_bias, lock_maps

WIN = (20, 15)


# ----------------------------------------------------------------------------- helpers
def smooth_texture(xs: np.ndarray, ys: np.ndarray, seed: int = 0, n: int = 12) -> np.ndarray:
    """(..., 3) smooth RGB texture in [0, 1]: random sinusoids with periods 12..40 px."""
    rng = np.random.default_rng(seed)
    out = np.full(xs.shape + (3,), 0.5)
    for c in range(3):
        for _ in range(n):
            period = rng.uniform(12.0, 40.0)
            th = rng.uniform(0, 2 * np.pi)
            ph = rng.uniform(0, 2 * np.pi)
            k = 2 * np.pi / period
            out[..., c] += 0.35 / n * 2 * np.cos(k * (np.cos(th) * xs + np.sin(th) * ys) + ph)
    return np.clip(out, 0.0, 1.0)


def textured_pair(hw=(64, 80), center=(40.0, 32.0), params=(0.6, -0.3, 0.02), seed=0):
    """Frame 0 = texture; frame 1 = texture moved by (tx, ty, alpha) about ``center``, so that
    ``img1(c + t + R d) = img0(c + d)`` exactly (both rendered from the analytic texture)."""
    h, w = hw
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    img0 = smooth_texture(xs, ys, seed)
    tx, ty, a = params
    c, s = math.cos(a), math.sin(a)
    # inverse warp of frame-1 pixel q: d = R^T (q - c - t), source point c + d
    qx, qy = xs - center[0] - tx, ys - center[1] - ty
    dx, dy = c * qx + s * qy, -s * qx + c * qy
    img1 = smooth_texture(center[0] + dx, center[1] + dy, seed)
    return jnp.asarray(img0, jnp.float32), jnp.asarray(img1, jnp.float32)


def warp_rgb(img: np.ndarray, angle_deg: float, shift: tuple[float, float]):
    """cv2.warpAffine by a rotation about the image centre (positive = +x towards +y) plus
    shift; returns the warped image and the 2x3 map frame0 -> frame1."""
    h, w = img.shape[:2]
    c = ((w - 1) / 2.0, (h - 1) / 2.0)
    m = cv2.getRotationMatrix2D(c, -angle_deg, 1.0)
    m[:, 2] += shift
    out = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out, m


def read_flo(path) -> np.ndarray:
    with open(path, "rb") as f:
        magic = np.fromfile(f, np.float32, 1)[0]
        assert magic == np.float32(202021.25)
        w, h = np.fromfile(f, np.int32, 2)
        data = np.fromfile(f, np.float32, int(w) * int(h) * 2)
    return data.reshape(int(h), int(w), 2)


def rubberwhale(shared_data):
    d = shared_data / "flow" / "middlebury-rubberwhale"
    a = cv2.cvtColor(cv2.imread(str(d / "rubberwhale1.png")), cv2.COLOR_BGR2RGB)
    b = cv2.cvtColor(cv2.imread(str(d / "rubberwhale2.png")), cv2.COLOR_BGR2RGB)
    return a, b, d


# ----------------------------------------------------------------------------- pyramid
def test_binomial_kernel_and_constant_image():
    assert np.isclose(F.BINOMIAL_KERNEL.sum(), 1.0)
    np.testing.assert_allclose(F.BINOMIAL_KERNEL * 16, [1, 4, 6, 4, 1])
    img = jnp.full((37, 50, 3), 0.3, jnp.float32)
    pyr = jax.jit(F.build_pyramid, static_argnums=1)(img, 5)
    for lvl in pyr:
        assert lvl.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(lvl), 0.3, atol=1e-6)
    assert [p.shape[:2] for p in pyr] == [(37, 50), (19, 25), (10, 13), (5, 7), (3, 4)]
    assert F.pyramid_shapes((480, 640), 6)[-1] == (15, 20)
    assert F.pyramid_shapes((388, 584), 6)[-1] == (13, 19)


def test_pyramid_matches_cv2_pyrdown_interior():
    rng = np.random.default_rng(1)
    rgb = (rng.random((60, 80, 3)) * 255).astype(np.uint8)
    ours = np.asarray(jax.jit(lambda x: F.build_pyramid(x, 2)[1])(rgb))
    ref = cv2.pyrDown(rgb.astype(np.float32) / 255.0)
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours[2:-2, 2:-2], ref[2:-2, 2:-2], atol=1e-5)


def test_to_float_image():
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    p = F.to_float_image(rgb)
    assert p.shape == (2, 3, 3) and p.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(p), rgb / 255.0, rtol=1e-6)
    with pytest.raises(ValueError, match="RGB"):
        F.to_float_image(np.zeros((3, 4, 5), np.uint8))


# ----------------------------------------------------------------------------- sampling
def test_bilinear_matches_cv2_remap():
    rng = np.random.default_rng(2)
    img = rng.random((40, 50, 3)).astype(np.float32)
    pts = rng.uniform([0, 0], [48.9, 38.9], size=(500, 2)).astype(np.float32)
    vals, valid = jax.jit(F.bilinear_sample)(jnp.asarray(img), jnp.asarray(pts))
    ref = cv2.remap(img, pts[:, 0:1].copy(), pts[:, 1:2].copy(), cv2.INTER_LINEAR)[:, 0, :]
    assert bool(np.all(np.asarray(valid)))
    # OpenCV quantises the weights to 1/32 px
    np.testing.assert_allclose(np.asarray(vals), ref, atol=2.5e-2)
    _, valid_out = F.bilinear_sample(
        jnp.asarray(img), jnp.array([[-0.1, 3.0], [49.01, 3.0], [3.0, 39.5]])
    )
    assert not bool(np.any(np.asarray(valid_out)))


def test_sampler_jvp_matches_finite_differences():
    rng = np.random.default_rng(3)
    img = jnp.asarray(rng.random((20, 20, 3)), jnp.float32)
    pts = jnp.asarray(rng.uniform(2, 17, size=(30, 2)) + 0.1234, jnp.float32)

    f = jax.jit(lambda xy: F.bilinear_sample(img, xy)[0])
    jac = jax.jit(jax.jacfwd(f))(pts)  # (30, 3, 30, 2)
    jac = np.einsum("ncnk->nck", np.asarray(jac))
    eps = 1e-3
    for k in range(2):
        d = np.zeros((30, 2), np.float32)
        d[:, k] = eps
        fd = (np.asarray(f(pts + d)) - np.asarray(f(pts - d))) / (2 * eps)
        np.testing.assert_allclose(jac[..., k], fd, atol=2e-3)


def test_analytic_jacobian_equals_jacfwd():
    img0, img1 = textured_pair()
    p = jnp.array([0.37, -0.21, 0.013], jnp.float32)

    @jax.jit
    def both(a, b, p):
        tmpl = F.make_template(a, jnp.array([40.0, 32.0]), WIN)
        return evaluate(b, tmpl, p, True, "analytic"), evaluate(b, tmpl, p, True, "jacfwd")

    ea, ej = both(img0, img1, p)
    np.testing.assert_allclose(np.asarray(ea.hess), np.asarray(ej.hess), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ea.grad), np.asarray(ej.grad), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(ea.ssd), float(ej.ssd), rtol=1e-6)


# ----------------------------------------------------------------------------- strategies
TRUTHS = [(0.6, -0.3, 0.02), (-0.8, 0.45, -0.015), (0.25, 0.9, 0.0)]
CENTER = jnp.array([40.0, 32.0], jnp.float32)


def _run(strategy: str, img0, img1, init):
    tmpl = F.make_template(img0, CENTER, WIN)
    key = jax.random.PRNGKey(3)
    if strategy == "ic":
        return inverse_compositional(img1, tmpl, init, 8, WIN)
    if strategy == "fa":
        return F.gauss_newton(img1, tmpl, init, 8)
    if strategy == "descent":
        return F.descent(img1, tmpl, init, key, max_steps=80, stop_step=1 / 64, step0=0.5)
    return F.particles(img1, tmpl, init, key, n_particles=100, n_rounds=6, shrink=0.45)


# descent: the forward difference in alpha (1/8 deg) biases the rotation by ~1/16 deg;
# particles: ~200 random hypotheses resolve translation, but only ~1 deg of rotation.
@pytest.mark.parametrize(
    "strategy,tol_px,tol_deg",
    [("ic", 0.05, 0.05), ("fa", 0.05, 0.05), ("descent", 0.05, 0.15), ("particles", 0.1, 1.0)],
)
def test_strategies_recover_known_motion(strategy, tol_px, tol_deg):
    pairs = [textured_pair(params=t) for t in TRUTHS]
    black = jnp.zeros_like(pairs[0][0])
    img0 = jnp.stack([p[0] for p in pairs] + [black])  # + a black pair: no NaN, H = 0
    img1 = jnp.stack([p[1] for p in pairs] + [black])
    res = jax.jit(jax.vmap(lambda a, b: _run(strategy, a, b, jnp.zeros(3, jnp.float32))))(
        img0, img1
    )
    for leaf in jax.tree.leaves(res):
        assert np.all(np.isfinite(np.asarray(leaf))), strategy
    np.testing.assert_allclose(np.asarray(res.ev.hess[-1]), 0.0, atol=1e-12)
    q = jax.vmap(match_quality, in_axes=(0, None))(
        jax.tree.map(lambda x: x[-1:], res), F.make_template(black, CENTER, WIN)
    )
    assert not bool(q.determinable[0]) and float(q.quality[0]) == 0.0
    res = jax.tree.map(lambda x: x[:-1], res)
    p = np.asarray(res.params)
    truth = np.asarray(TRUTHS)
    err_px = np.hypot(p[:, 0] - truth[:, 0], p[:, 1] - truth[:, 1])
    err_deg = np.abs(np.degrees(p[:, 2] - truth[:, 2]))
    assert np.all(err_px < tol_px), (strategy, p, err_px)
    assert np.all(err_deg < tol_deg), (strategy, p, err_deg)
    assert np.all(np.isfinite(np.asarray(res.ssd)))
    assert res.params.dtype == jnp.float32


def test_error_surface_argmin_and_descent_path():
    truth = (0.6, -0.3, 0.0)
    img0, img1 = textured_pair(params=truth)
    grid, txg, tyg = F.error_surface(
        img0, img1, CENTER, WIN, jnp.zeros(3), (-1.5, 1.5), (-1.5, 1.5), alpha=0.0, n=31
    )
    tx, ty = F.surface_argmin(grid, txg, tyg)
    assert grid.shape == (31, 31)
    assert abs(float(tx) - 0.6) <= 0.051 and abs(float(ty) + 0.3) <= 0.051
    path, ssd, active = jax.jit(lambda a, b: F.descent_path(a, b, CENTER, jnp.zeros(3), WIN))(
        img0, img1
    )
    path, ssd, active = map(np.asarray, (path, ssd, active))
    np.testing.assert_allclose(path[0], 0.0)
    last = path[active].shape[0] - 1
    assert np.hypot(path[last, 0] - 0.6, path[last, 1] + 0.3) < 0.2
    assert ssd[last] < 0.2 * ssd[0]


def test_vmap_jit_invariance():
    img0, img1 = textured_pair(hw=(64, 96), center=(48.0, 32.0), params=(0.4, 0.2, 0.01))
    centers = jnp.array([[30.0, 25.0], [48.0, 32.0], [66.0, 40.0]], jnp.float32)
    inits = jnp.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.5, 0.01]], jnp.float32)

    def one(c, p0):
        t = F.make_template(img0, c, WIN)
        return inverse_compositional(img1, t, p0, 6, WIN).params

    batched = np.asarray(jax.jit(jax.vmap(one))(centers, inits))
    one_jit = jax.jit(one)
    single = np.stack([np.asarray(one_jit(centers[i], inits[i])) for i in range(3)])
    np.testing.assert_allclose(batched, single, atol=2e-5)


def test_patch_ssd_penalty_and_n_valid():
    img0, img1 = textured_pair(params=(0.0, 0.0, 0.0))
    c = jnp.array([40.0, 32.0])
    ssd0, n0 = F.patch_ssd(img0, img1, c, WIN, jnp.zeros(3))
    assert int(n0) == 300 and float(ssd0) < 1e-8
    # template x spans c +- 9.5 = 30.5..49.5; +35 -> 65.5..84.5, of which x <= 79 (the last
    # pixel centre of the 80 px frame) keeps 14 of the 20 columns
    ssd1, n1 = F.patch_ssd(img0, img1, c, WIN, jnp.array([35.0, 0.0, 0.0]))
    assert int(n1) == 14 * 15
    tmpl = F.make_template(img0, c, WIN)
    ssd_far, n_far = F.patch_ssd(img0, img1, c, WIN, jnp.array([500.0, 0.0, 0.0]))
    assert int(n_far) == 0
    np.testing.assert_allclose(float(ssd_far), 300 * float(tmpl.penalty), rtol=1e-5)
    # the penalty is about the SSD of a mismatch: leaving the image does not pay
    ssd_mis, _ = F.patch_ssd(img0, img1, c, WIN, jnp.array([7.0, 5.0, 0.0]))
    assert 0.3 * float(ssd_mis) < float(ssd_far) < 3.0 * float(ssd_mis)


def test_border_patch_does_not_drift_out():
    truth = (-1.3, 0.4, 0.0)
    img0, img1 = textured_pair(hw=(64, 80), center=(40.0, 32.0), params=truth)
    c = jnp.array([10.5, 30.0])  # template spans x in [1, 20]; truth moves it to x >= -0.3

    @jax.jit
    def run(a, b):
        tmpl = F.make_template(a, c, WIN)
        return inverse_compositional(b, tmpl, jnp.zeros(3), 10, WIN)

    res = run(img0, img1)
    p = np.asarray(res.params)
    # motion about (40, 32) seen by a window at c: t = truth_t (alpha = 0)
    assert np.hypot(p[0] - truth[0], p[1] - truth[1]) < 0.1
    assert 0 < int(res.ev.n_valid) < 300


# ----------------------------------------------------------------------------- uniform frames
def test_black_frames_no_nan_not_determinable():
    black = np.zeros((30, 40, 3), np.uint8)
    cfg = F.FlowConfig(n_levels=2)
    r = F.hierarchical_flow(black, black, cfg)
    for name in ("flow", "alpha", "ssd", "quality", "q2", "zncc", "cov", "median_residual"):
        assert np.all(np.isfinite(np.asarray(getattr(r, name)))), name
    assert r.flow.shape == (4, 2) and r.cov.shape == (4, 2, 2)
    assert not np.any(np.asarray(r.determinable))
    np.testing.assert_allclose(np.asarray(r.quality), 0.0)
    np.testing.assert_allclose(np.asarray(r.median_residual), 0.0)  # no usable neighbour
    pyr = jax.jit(lambda x: F.build_pyramid(x, 2))(black)
    rp = F.flow_at_points(pyr, pyr, jnp.array([[20.0, 15.0]]), jnp.zeros((1, 3)), cfg)
    assert np.all(np.isfinite(np.asarray(rp.flow))) and not bool(rp.determinable[0])


# ----------------------------------------------------------------------------- hierarchy
# One compiled hierarchy (584x388, 5 window levels) serves all tests below.
HIER_CFG = F.FlowConfig(n_levels=5)


@pytest.fixture(scope="module")
def middlebury(shared_data):
    a, b, d = rubberwhale(shared_data)
    return a, b, read_flo(d / "flow_gt_from_OpticalFlowToolkit.flo")


@pytest.fixture(scope="module")
def warped_real(middlebury):
    img0 = middlebury[0]
    img1, m = warp_rgb(img0, 1.5, (3.2, -1.7))
    return img0, img1, m, F.hierarchical_flow(img0, img1, HIER_CFG)


def test_hierarchical_flow_on_warped_real_image(warped_real):
    img0, img1, m, r = warped_real
    c = np.asarray(r.centers)
    assert c.shape == (256, 2) and r.flow.dtype == jnp.float32 and r.grid_shape == (16, 16)
    np.testing.assert_allclose(c[0], [584 / 32 - 0.5, 388 / 32 - 0.5], atol=1e-4)
    gt = c @ m[:, :2].T + m[:, 2] - c
    epe = np.linalg.norm(np.asarray(r.flow) - gt, axis=1)
    assert epe.mean() < 0.3, epe.mean()
    assert abs(np.degrees(np.median(np.asarray(r.alpha))) - 1.5) < 0.2
    assert len(r.levels) == 5 and r.levels[0].flow.shape == (1, 2)
    q = np.asarray(r.quality)
    assert np.all((q >= 0) & (q <= 1)) and np.mean(np.asarray(r.determinable)) > 0.9
    # windows the covariance calls precise are at least as accurate as the others
    sig = np.sqrt(np.linalg.eigvalsh(np.asarray(r.cov))[:, 1])
    assert np.median(epe[sig < np.median(sig)]) <= np.median(epe[sig >= np.median(sig)]) + 0.02


def test_flow_at_points_agrees_with_hierarchy(warped_real):
    img0, img1, _, r = warped_real
    idx = np.arange(0, 256, 4)  # 64 windows
    rng = np.random.default_rng(0)
    init = np.concatenate([np.asarray(r.flow)[idx], np.asarray(r.alpha)[idx, None]], 1)
    init[:, :2] += rng.uniform(-0.7, 0.7, size=(64, 2))
    mk = jax.jit(lambda x: F.build_pyramid(x, 2))
    pyr0, pyr1 = mk(img0), mk(img1)
    rp = F.flow_at_points(pyr0, pyr1, r.centers[idx], jnp.asarray(init, jnp.float32), HIER_CFG)
    d = np.linalg.norm(np.asarray(rp.flow) - np.asarray(r.flow)[idx], axis=1)
    ok = np.asarray(r.determinable)[idx]
    assert np.median(d[ok]) < 0.03 and np.mean(d[ok] < 0.1) > 0.9, d
    # points have no neighbours: failed = not determinable or quality < fail_quality
    want = ~np.asarray(rp.determinable) | (np.asarray(rp.quality) < HIER_CFG.fail_quality)
    np.testing.assert_array_equal(np.asarray(rp.failed), want)


@pytest.fixture(scope="module")
def middlebury_flow(middlebury):
    a, b, _ = middlebury
    return F.hierarchical_flow(a, b, HIER_CFG)


def test_middlebury_vs_lk_and_ground_truth(middlebury, middlebury_flow):
    a, b, gt = middlebury
    r = middlebury_flow
    c = np.asarray(r.centers)
    ours = np.asarray(r.flow)
    ix, iy = np.round(c[:, 0]).astype(int), np.round(c[:, 1]).astype(int)
    g = gt[iy, ix]
    known = np.all(np.abs(g) < 1e9, axis=1)
    ga, gb = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cv2.cvtColor(b, cv2.COLOR_RGB2GRAY)
    p0 = c.reshape(-1, 1, 2).astype(np.float32)
    p1, st, err = cv2.calcOpticalFlowPyrLK(ga, gb, p0, None, winSize=(21, 21), maxLevel=3)
    lk = (p1 - p0).reshape(-1, 2)
    conf = (st.ravel() == 1) & (err.ravel() < 10) & np.asarray(r.determinable)
    conf &= np.asarray(r.quality) > 0.5
    assert conf.sum() > 100
    assert np.median(np.linalg.norm(ours - lk, axis=1)[conf]) < 0.3
    epe = np.linalg.norm(ours - g, axis=1)
    epe_lk = np.linalg.norm(lk - g, axis=1)
    m = conf & known
    assert np.median(epe[m]) < 0.3 and np.median(epe[m]) < 1.5 * np.median(epe_lk[m]) + 0.05


def _binary_auc(flag: np.ndarray, positive: np.ndarray) -> float:
    """ROC AUC of a binary score: (TPR + TNR) / 2."""
    return 0.5 * (flag[positive].mean() + (~flag[~positive]).mean())


def test_failed_flag_separates_large_errors(middlebury, middlebury_flow):
    """``FlowResult.failed`` (= not determinable or ``combined_quality < fail_quality``) on
    Middlebury RubberWhale against its exact ground truth (5 levels, 256 windows; not among
    the pairs the threshold was chosen on): ROC AUC of the flag for EPE > 1 px >= 0.8
    (measured 0.84, docs/flow.md), well above the former last-LM-step flag (now
    ``not_converged``, 0.6), and it flags a minority of the windows."""
    _, _, gt = middlebury
    r = middlebury_flow
    c = np.asarray(r.centers)
    g = gt[np.round(c[:, 1]).astype(int), np.round(c[:, 0]).astype(int)]
    known = np.all(np.abs(g) < 1e9, axis=1)
    epe = np.linalg.norm(np.asarray(r.flow) - g, axis=1)[known]
    failed = np.asarray(r.failed)[known]
    comb = np.asarray(F.combined_quality(r.quality, r.median_residual))[known]
    det = np.asarray(r.determinable)[known]
    np.testing.assert_array_equal(failed, ~det | (comb < HIER_CFG.fail_quality))
    pos = epe > 1.0
    assert pos.sum() >= 8 and (~pos).sum() >= 100
    auc = _binary_auc(failed, pos)
    auc_old = _binary_auc(np.asarray(r.not_converged)[known], pos)
    assert auc >= 0.8 and auc > auc_old + 0.1, (auc, auc_old)
    assert failed.mean() < 0.35
    assert epe[failed].mean() > 3 * epe[~failed].mean()


def test_lm_failed_flag_means_not_converged():
    """The search's ``failed`` (``FlowResult.not_converged``) is set when the last proposed
    LM step exceeds ``fail_step`` (default ``FlowConfig.gn_fail_step``): one iteration from
    0.7 px away is not converged, eight are."""
    img0, img1 = textured_pair(params=TRUTHS[0])
    tmpl = F.make_template(img0, CENTER, WIN)
    fs = F.FlowConfig().gn_fail_step
    run = jax.jit(
        lambda n: inverse_compositional(img1, tmpl, jnp.zeros(3), n, WIN, fail_step=fs),
        static_argnums=0,
    )
    one, eight = run(1), run(8)
    assert bool(one.failed) and not bool(eight.failed)
    np.testing.assert_allclose(np.asarray(eight.params[:2]), TRUTHS[0][:2], atol=0.05)


def test_interpolation_bias_correction_on_fine_texture():
    """Bilinear sampling of frame 1 pulls the inverse-compositional optimum towards half
    pixels (by f (1 - f) (1 - 2 f) w^2 / 6 for frequency w): on an analytic texture of periods
    3-10 px moved by exactly known shifts with fractions 0.2-0.8, the raw error has the predicted
    sign and ``interpolation_bias`` removes at least half of it (a broadband texture: the
    per-axis estimate assumes no preferred direction)."""
    h, w = 48, 64
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rng = np.random.default_rng(3)
    waves = [(rng.uniform(3.0, 10.0), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi))
             for _ in range(60)]  # fmt: skip

    def tex(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        v = 0.5 + sum(0.02 * np.cos(2 * np.pi / p * (np.cos(t) * x + np.sin(t) * y) + ph)
                      for p, t, ph in waves)  # fmt: skip
        return np.repeat(v[..., None], 3, axis=2)

    img0 = jnp.asarray(tex(xs, ys), jnp.float32)
    center = jnp.array([31.5, 23.0], jnp.float32)  # 20x15 template on pixel centres
    tmpl = F.make_template(img0, center, WIN)
    maps = lock_maps(img0)

    @jax.jit
    def solve(img1):
        res = inverse_compositional(img1, tmpl, jnp.zeros(3), 8, WIN)
        p = res.params.at[2].set(0.0)
        return res.params[:2], interpolation_bias(maps, center[None], p[None], WIN, True)[0]

    raw, fixed, pred = [], [], []
    for f in (0.2, 0.3, 0.7, 0.8):
        s = np.array([1.0 + f, -2.0 + f])
        est, b = (np.asarray(a, np.float64) for a in solve(jnp.asarray(tex(xs - s[0], ys - s[1]),
                                                                        jnp.float32)))  # fmt: skip
        raw.append(est - s)
        fixed.append(est - b - s)
        pred.append(b)
    raw, fixed, pred = np.array(raw), np.array(fixed), np.array(pred)
    assert np.all(np.sign(raw) == np.sign(pred)), (raw, pred)  # towards half pixels
    assert np.abs(raw).mean() > 0.01  # the bias is there on this texture
    assert np.abs(fixed).mean() < 0.5 * np.abs(raw).mean(), (raw, fixed)


def test_children_predictions_exact_for_rigid_motion():
    """For a rigid image motion (rotation about a point + translation) every parent predicts
    every child exactly, so the four candidates agree with each other and with the truth."""
    from jvslam.flow._hierarchy import _children_init, window_centers

    hw, a, pivot, shift = (480, 640), math.radians(2.0), np.array([250.0, 300.0]), (3.0, -1.5)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])

    def truth(c: np.ndarray) -> np.ndarray:
        t = (c - pivot) @ rot.T + pivot + shift - c
        return np.concatenate([t, np.full((len(c), 1), a)], axis=1)

    cp, cc = window_centers(hw, 4), window_centers(hw, 8)
    par = jnp.asarray(truth(cp.astype(np.float64)), jnp.float32)
    cand = np.asarray(_children_init(par, cp, 4, cc, neighbours=True))
    own = np.asarray(_children_init(par, cp, 4, cc))
    assert cand.shape == (64, 4, 3) and own.shape == (64, 3)
    np.testing.assert_allclose(cand[:, 0], own, atol=1e-5)
    np.testing.assert_allclose(
        cand, np.repeat(truth(cc.astype(np.float64))[:, None], 4, 1), atol=1e-3
    )


def test_neighbour_candidates_replace_a_wrong_parent_only():
    """The start is another parent's prediction only when it matches clearly better: a 3 px
    wrong own prediction is replaced by the right neighbour; a right own prediction is kept
    against neighbours 3 px off, and against one 0.05 px better (within the noise: margin)."""
    from jvslam.flow._hierarchy import _pick_start

    truth = np.array([0.6, -0.3, 0.02], np.float32)
    img0, img1 = textured_pair(params=tuple(truth))
    img1 = img1 + 0.01 * jax.random.normal(jax.random.PRNGKey(1), img1.shape)
    tmpl = F.make_template(img0, CENTER, WIN)
    cfg = F.FlowConfig()
    bad = truth + np.array([3.0, -2.0, 0.0], np.float32)
    near = truth + np.array([0.05, 0.0, 0.0], np.float32)
    pick = jax.jit(lambda c: _pick_start(img1, tmpl, c, cfg))
    np.testing.assert_allclose(pick(jnp.asarray([bad, bad, truth, bad])), truth)
    np.testing.assert_allclose(pick(jnp.asarray([truth, bad, bad, bad])), truth)
    np.testing.assert_allclose(pick(jnp.asarray([near, truth, bad, bad])), near)


def test_neighbour_candidates_fix_low_contrast_sky_edge():
    """Procedural low-contrast pair (20 % contrast, noise sigma 2, a featureless sky band):
    with the own parent only, coarse windows over the sky mislead whole blocks of children
    (errors up to ~10 px); with neighbour candidates (default) no window is off by > 1 px.
    Measured: mean EPE 0.185 -> 0.053 px."""
    from jvslam.flow._flo import sample_dense, sample_valid
    from jvslam.sim import _footage as syn

    pair = syn.low_contrast(syn.procedural_pair(0), 0.2, 2.0, seed=2)
    epe = {}
    for n in (0, F.FlowConfig().neighbour_levels):
        r = F.hierarchical_flow(pair.img0, pair.img1, F.FlowConfig(neighbour_levels=n))
        c = np.asarray(r.centers)
        e = np.linalg.norm(np.asarray(r.flow) - sample_dense(pair.flow, c), axis=1)
        epe[n] = e[sample_valid(pair.valid, c)]
    new, old = epe[F.FlowConfig().neighbour_levels], epe[0]
    assert new.mean() < 0.1 and np.mean(new > 1.0) < 0.005, (new.mean(), np.mean(new > 1))
    assert old.mean() > 2 * new.mean()


@pytest.mark.slow
def test_fine_window_larger_templates_lower_low_contrast_error():
    """Overlapping 26x19 templates on the finest level (``fine_window``) against the 20x15
    default on the procedural low-contrast pair (noise-limited): measured 0.053 -> 0.045 px.
    ``fine_window == window`` is the default itself."""
    from jvslam.flow._flo import sample_dense, sample_valid
    from jvslam.sim import _footage as syn

    same = F.FlowConfig(fine_window=(20, 15))
    assert same.finest() is same
    assert F.FlowConfig(fine_window=(26, 19)).finest().window == (26, 19)
    pair = syn.low_contrast(syn.procedural_pair(0), 0.2, 2.0, seed=2)
    epe = []
    for cfg in (F.FlowConfig(), F.FlowConfig(fine_window=(26, 19))):
        r = F.hierarchical_flow(pair.img0, pair.img1, cfg)
        c = np.asarray(r.centers)
        e = np.linalg.norm(np.asarray(r.flow) - sample_dense(pair.flow, c), axis=1)
        epe.append(e[sample_valid(pair.valid, c)].mean())
        assert np.all(np.isfinite(np.asarray(r.flow)))
    assert epe[1] < 0.93 * epe[0], epe
    with pytest.raises(ValueError, match="fine_window"):
        F.FlowConfig(fine_window=(1, 15))


@pytest.mark.slow
def test_zncc_optional_same_flow(warped_real):
    """``FlowConfig.zncc`` only adds the ZNCC: same flow, ZNCC in [-1, 1] and high on a
    textured real image; 0 when off (the default)."""
    img0, img1, _, off = warped_real
    assert not HIER_CFG.zncc
    on = F.hierarchical_flow(img0, img1, dataclasses.replace(HIER_CFG, zncc=True))
    np.testing.assert_array_equal(np.asarray(off.flow), np.asarray(on.flow))
    assert np.all(np.asarray(off.zncc) == 0.0)
    z = np.asarray(on.zncc)
    assert np.all((z >= -1.0) & (z <= 1.0)) and np.median(z) > 0.9


def test_config_rejects_bad_neighbour_settings():
    for kw in (
        {"neighbour_margin": 0.0},
        {"neighbour_margin": 1.5},
        {"neighbour_stride": 0},
        {"neighbour_levels": -1},
        {"neighbour_stride": 16},
    ):
        with pytest.raises(ValueError, match="neighbour"):
            F.FlowConfig(**kw)


def test_median_test_flags_an_outlier_only():
    """Normalised median test on a 16x16 grid: an affine flow field is consistent everywhere,
    border and corners included (r ~ 0); one window moved by 2 px is an outlier (r > 2) and its neighbours are not;
    unusable windows are ignored as neighbours; no NaN, even with no usable neighbour."""
    from jvslam.flow._hierarchy import window_centers

    c = window_centers((480, 640), 16).astype(np.float64)
    flow = np.stack([0.01 * c[:, 0] + 0.003 * c[:, 1] + 2.0, -0.004 * c[:, 0] + 1.0], 1)
    r = np.asarray(F.median_test(jnp.asarray(flow), (16, 16)))
    assert r.shape == (256,) and np.all(np.isfinite(r)) and r.max() < 0.1
    bad = flow.copy()
    k = 5 * 16 + 7
    bad[k] += (1.2, -1.6)
    r = np.asarray(F.median_test(jnp.asarray(bad), (16, 16)))
    nbrs = [k + d for d in (-17, -16, -15, -1, 1, 15, 16, 17)]
    assert r[k] > 2.0 and np.all(r[nbrs] < 2.0), (r[k], r[nbrs])
    usable = np.ones(256, bool)
    usable[k] = False  # the outlier no longer disturbs its neighbours at all
    r2 = np.asarray(F.median_test(jnp.asarray(bad), (16, 16), jnp.asarray(usable)))
    assert r2[k] > 2.0 and r2[nbrs].max() < 1.0
    r0 = np.asarray(F.median_test(jnp.asarray(bad), (16, 16), jnp.zeros(256, bool)))
    assert np.all(r0 == 0.0)
    q = F.combined_quality(jnp.full(256, 0.8), jnp.asarray(r))
    np.testing.assert_allclose(np.asarray(q)[k], 0.8 / (1 + (r[k] / 2) ** 2), rtol=1e-6)


def test_masked_median_network_matches_numpy():
    """The sorting-network median over 8 values with a validity mask equals numpy's nanmedian
    for every count of valid entries (0 -> 0)."""
    from jvslam.flow._quality import _median_of_valid

    rng = np.random.default_rng(5)
    x = rng.normal(size=(500, 8))
    valid = rng.uniform(size=(500, 8)) < rng.uniform(0, 1, (500, 1))
    valid[:20] = False
    got = np.asarray(_median_of_valid(jnp.asarray(x), jnp.asarray(valid), 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
        want = np.nanmedian(np.where(valid, x, np.nan), axis=1)
    np.testing.assert_allclose(got, np.where(np.isnan(want), 0.0, want), atol=1e-12)
