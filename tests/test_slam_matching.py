"""Active search: the batched host matcher against the per-landmark cv2.matchTemplate loop, and
the in-scan XLA matcher against the host matcher."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam.filters._matching import (
    _match_patches_loop,
    _templates,
    _zncc_batch,
    extract_patches,
    half_resolution_patches,
    match_patches,
    match_patches_host,
    match_patches_xla,
)
from jvslam.sim import _footage as syn


@pytest.fixture(scope="module")
def case():
    """The procedural aerial pair (exact flow), 48 corners of frame 0, their patches, and
    predictions in frame 1 with mixed search ellipses (fine only and coarse-to-fine, some
    clipped to the 24 px radius, correlated axes), every 9th inactive."""
    pair = syn.procedural_pair(0)
    img0, img1 = pair.img0, pair.img1
    h, w = img0.shape[:2]
    g = cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY)
    c = cv2.goodFeaturesToTrack(g, 200, 0.01, 15, blockSize=5)[:, 0]
    keep = (c[:, 0] > 30) & (c[:, 0] < w - 31) & (c[:, 1] > 30) & (c[:, 1] < h - 31)
    c = np.round(c[keep][:48])
    k = len(c)
    rng = np.random.default_rng(1)
    ix, iy = c.astype(int).T
    gt = c + pair.flow[iy, ix]
    sig = rng.choice([0.8, 1.5, 2.5, 4.0, 7.0], k)
    pred = gt + rng.normal(size=(k, 2)) * sig[:, None] * 0.7
    rho = rng.uniform(-0.5, 0.5, k)
    sxy = rho * sig * sig * 1.3
    S = np.stack([np.stack([sig**2, sxy], -1), np.stack([sxy, (1.3 * sig) ** 2], -1)], -2)
    act = np.ones(k, bool)
    act[::9] = False
    cc = jnp.asarray(c)
    p0 = np.asarray(extract_patches(jnp.asarray(img0), cc, 11))
    p1 = np.asarray(half_resolution_patches(jnp.asarray(img0), cc, 11))
    return dict(img1=img1, p0=p0, p1=p1, pred=pred, S=S, act=act, gt=gt, sig=sig)


@pytest.fixture(scope="module")
def xla_fn():
    return jax.jit(match_patches_xla)


def _run_xla(fn, frame, p0, p1, pred, S, act):
    out = fn(frame, p0, p1, pred.astype(np.float32), S.astype(np.float32), act)
    return [np.asarray(a) for a in out]


def test_xla_matches_host(case, xla_fn):
    a = (case["img1"], case["p0"], case["p1"], case["pred"], case["S"], case["act"])
    xh, sh, eh = match_patches_host(*a)
    xx, sx, ex = _run_xla(xla_fn, *a)
    assert np.array_equal(eh, ex)
    assert np.array_equal(eh, case["act"])
    # same scores (float32 FFT correlation vs OpenCV) and the same matches
    assert np.max(np.abs(sh - sx)[eh]) < 1e-3
    fh, fx = sh >= 0.8, sx >= 0.8
    assert np.array_equal(fh, fx)
    assert fh.sum() >= 0.6 * eh.sum()  # the test exercises real matches
    assert np.max(np.linalg.norm(xh - xx, axis=1)[fh]) < 0.01
    # and they are right: sub-pixel error against the exact flow
    err = np.linalg.norm(xx - case["gt"], axis=1)[fx]
    assert np.median(err) < 0.3
    # both search levels were exercised
    assert np.any(case["sig"][fx] >= 4.0) and np.any(case["sig"][fx] <= 1.5)
    # inactive: not searched, prediction and score -1 returned
    assert np.all(sx[~case["act"]] == -1.0)
    np.testing.assert_allclose(xx[~case["act"]], case["pred"][~case["act"]], atol=1e-4)


def test_xla_bad_inputs_and_black_frame(case, xla_fn):
    pred = case["pred"].copy()
    S = case["S"].copy()
    pred[1] = np.nan
    S[2] = np.nan
    S[3] = np.zeros((2, 2))  # singular
    pred[4] = (-500.0, 3000.0)  # far outside the frame
    pred[5] = (3.0, 2.0)  # at the corner: box clipped by the frame
    a = (case["img1"], case["p0"], case["p1"], pred, S, case["act"])
    xh, sh, eh = match_patches_host(*a)
    xx, sx, ex = _run_xla(xla_fn, *a)
    assert np.all(np.isfinite(sx))
    assert not ex[1] and not ex[2] and not ex[3]
    assert np.array_equal(eh, ex)
    assert sx[4] == -1.0 and sh[4] == -1.0
    np.testing.assert_allclose(sx[5], sh[5], atol=1e-3)
    assert np.all(np.isfinite(xx[ex]))
    # a black frame: nothing has variance, nothing is found (host: the same)
    black = np.zeros_like(case["img1"])
    xh, sh, _ = match_patches_host(black, *a[1:])
    xx, sx, _ = _run_xla(xla_fn, black, *a[1:])
    assert np.all(sx < 0.3) and np.all(sh < 0.3)
    fin = np.all(np.isfinite(pred), axis=1)  # a NaN prediction is returned as given (host too)
    assert np.all(np.isfinite(xx[fin]))


def test_callback_wrapper_same_as_host(case):
    """:func:`match_patches` (``pure_callback`` under jit) returns the host results."""
    a = (case["img1"], case["p0"], case["p1"], case["pred"], case["S"], case["act"])
    xh, sh, eh = match_patches_host(*a)
    xc, sc, ec = jax.jit(match_patches)(*(jnp.asarray(v) for v in a))
    np.testing.assert_allclose(np.asarray(xc), xh, atol=1e-3)
    np.testing.assert_allclose(np.asarray(sc), sh, atol=1e-5)
    assert np.array_equal(np.asarray(ec), eh)


def test_callback_under_vmap_and_jvp(case):
    """The callback vmapped (one host call per element) and under ``jax.jvp`` with
    stop_gradient'ed inputs (the tuner's forward mode): the host results, zero tangents."""
    a = [jnp.asarray(v) for v in (case["img1"], case["p0"], case["p1"], case["pred"],
                                  case["S"], case["act"])]  # fmt: skip
    shift = jnp.asarray([[0.0, 0.0], [1.5, -2.0]])
    xv, sv, ev = jax.jit(
        jax.vmap(lambda d: match_patches(a[0], a[1], a[2], a[3] + d, a[4], a[5]))
    )(shift)
    for i in range(2):
        xh, sh, eh = match_patches_host(case["img1"], case["p0"], case["p1"],
                                        case["pred"] + np.asarray(shift[i]), case["S"],
                                        case["act"])  # fmt: skip
        np.testing.assert_array_equal(np.asarray(xv[i]), xh.astype(np.float32))
        np.testing.assert_array_equal(np.asarray(sv[i]), sh.astype(np.float32))
        assert np.array_equal(np.asarray(ev[i]), eh)

    def f(pred):  # noqa: ANN001, ANN202
        xy, sc, _ = match_patches(a[0], a[1], a[2], jax.lax.stop_gradient(pred), a[4], a[5])
        return jnp.sum(jnp.where(jnp.isfinite(xy), xy, 0.0)) + jnp.sum(sc)

    val, tan = jax.jit(lambda p: jax.jvp(f, (p,), (jnp.ones_like(p),)))(a[3])
    assert np.isfinite(float(val)) and float(tan) == 0.0


# --- the batched host matcher against the per-landmark cv2 loop ------------------------------


def _assert_same(new, ref, tol_score=1e-4, tol_xy=1e-3):
    """Same outputs as the reference loop: searched flags, scores (OpenCV's float32
    correlation vs the batched GEMM: ~1e-5), matches (integer offset + parabola)."""
    xn, sn, en = new
    xr, sr, er = ref
    assert np.array_equal(en, er)
    assert np.array_equal(sn == -1.0, sr == -1.0)  # nothing found / not searched: the same
    assert np.max(np.abs(sn - sr), initial=0.0) < tol_score
    both_nan = np.isnan(xn) & np.isnan(xr)
    d = np.where(both_nan, 0.0, np.abs(xn - xr))
    assert np.max(d, initial=0.0) < tol_xy


def test_zncc_batch_is_cv2_matchtemplate():
    """The batched ZNCC maps are cv2.matchTemplate's TM_CCOEFF_NORMED, edge cases included
    (constant template: 1; window without variance: 0; low contrast; saturated)."""
    rng = np.random.default_rng(3)
    k, nb, p = 40, 19, 11
    img = cv2.GaussianBlur(rng.integers(0, 256, (k * nb, nb, 3), dtype=np.uint8), (5, 5), 1.2)
    blocks = img.reshape(k, nb, nb, 3).copy()
    tmpl = rng.integers(0, 256, (k, p, p, 3), dtype=np.uint8)
    tmpl[:10] = blocks[:10, 2:13, 5:16]  # true matches
    tmpl[10] = 77  # constant template
    blocks[11] = 9  # no variance anywhere
    tmpl[12] = blocks[12, 4:15, 4:15] // 50  # low contrast
    blocks[13, :, :, 0] = 255  # one saturated channel
    blocks[14, 3:9] = 0  # flat band: some windows partly flat
    got = _zncc_batch(blocks, _templates(tmpl), p)
    ref = np.stack([cv2.matchTemplate(blocks[i], tmpl[i], cv2.TM_CCOEFF_NORMED) for i in range(k)])
    assert got.shape == ref.shape and got.dtype == np.float32
    assert np.max(np.abs(got - ref)) < 5e-5
    assert np.all(got[10] == 1.0) and np.all(got[11] == 0.0)
    assert np.all(np.argmax(got[:10].reshape(10, -1), 1) == np.argmax(ref[:10].reshape(10, -1), 1))


def test_batched_equals_loop_on_the_aerial_pair(case):
    """Mixed ellipses (fine and coarse-to-fine, clipped to the radius, correlated axes, some
    inactive): the batched matcher returns the loop's matches."""
    a = (case["img1"], case["p0"], case["p1"], case["pred"], case["S"], case["act"])
    new, ref = match_patches_host(*a), _match_patches_loop(*a)
    _assert_same(new, ref)
    assert np.sum(ref[1] >= 0.8) >= 0.6 * case["act"].sum()  # real matches were compared
    # again with every ellipse large (all coarse) and every ellipse tiny (all fine, +-2 px)
    for scale in (25.0, 0.05):
        S = case["S"] * scale
        _assert_same(match_patches_host(*a[:4], S, a[5]), _match_patches_loop(*a[:4], S, a[5]))


@pytest.fixture(scope="module")
def random_scene():
    """A random smooth texture and patches cut from a shifted copy, with predictions spread
    over the frame, at the borders and corners, and far outside."""
    rng = np.random.default_rng(7)
    h, w = 120, 160
    big = cv2.GaussianBlur(rng.integers(0, 256, (h + 40, w + 40, 3), dtype=np.uint8), (7, 7), 2)
    frame0, frame1 = big[20 : 20 + h, 20 : 20 + w], big[17 : 17 + h, 22 : 22 + w]
    n = 60
    c = np.stack([rng.uniform(6, w - 7, n), rng.uniform(6, h - 7, n)], 1).round()
    c[4:8] = [[6, 60], [80, 6], [w - 7, 50], [70, h - 7]]
    cc = jnp.asarray(c)
    p0 = np.array(extract_patches(jnp.asarray(frame0), cc, 11))
    p1 = np.array(half_resolution_patches(jnp.asarray(frame0), cc, 11))
    pred = c + np.array([-2.0, 3.0]) + rng.normal(size=(n, 2))
    # four patches cut from frame 1 at its corners (the boxes are clipped by the frame)
    corners = np.array([[5, 5], [w - 6, 5], [5, h - 6], [w - 6, h - 6]], float)
    p0[:4] = np.asarray(extract_patches(jnp.asarray(frame1), jnp.asarray(corners), 11))
    pred[:4] = corners + np.array([[1.2, -0.6], [-0.8, 1.1], [0.4, 0.9], [-1.3, -0.2]])
    pred[8] = (-40.0, 30.0)  # outside the frame: box clipped away
    pred[9] = (w + 3.0, h + 2.0)  # just outside the corner
    pred[10] = (1e12, -1e12)  # very far
    sig = rng.choice([0.6, 1.2, 2.0, 3.5, 6.0, 12.0], n)
    rho = rng.uniform(-0.7, 0.7, n)
    sy = sig * rng.uniform(0.5, 1.6, n)
    S = np.stack([np.stack([sig**2, rho * sig * sy], -1), np.stack([rho * sig * sy, sy**2], -1)], -2)
    sig[:4], sy[:4], rho[:4] = 1.0, 1.0, 0.0
    S = np.stack([np.stack([sig**2, rho * sig * sy], -1), np.stack([rho * sig * sy, sy**2], -1)], -2)
    act = rng.random(n) > 0.15
    act[:11] = True
    return dict(frame=frame1, p0=p0, p1=p1, pred=pred, S=S, act=act)


def test_batched_equals_loop_at_borders_and_bad_inputs(random_scene):
    r = random_scene
    pred, S, act = r["pred"].copy(), r["S"].copy(), r["act"].copy()
    pred[11] = np.nan  # non-finite prediction
    S[12] = np.inf  # non-finite S
    S[13] = np.nan
    S[14] = [[4.0, 2.0], [2.0, 1.0]]  # singular
    a = (r["frame"], r["p0"], r["p1"], pred, S, act)
    new, ref = match_patches_host(*a), _match_patches_loop(*a)
    _assert_same(new, ref)
    xy, sc, se = new
    assert not se[11:15].any() and np.all(sc[11:15] == -1.0)
    good = np.isfinite(S).all((1, 2)) & np.isfinite(pred).all(1)
    good[good] &= np.linalg.det(S[good]) > 1e-9
    assert np.array_equal(se, act & good)
    assert sc[10] == -1.0 and np.array_equal(xy[10], pred[10])  # far: kept, nothing found
    assert np.all(sc[~act] == -1.0) and np.array_equal(xy[~act], pred[~act])
    # the corner patches were matched (clipped boxes)
    assert np.all(sc[:4] > 0.9)
    # not positive definite (the loop cannot size its box): not searched
    S2 = S.copy()
    S2[0] = -np.eye(2)
    assert not match_patches_host(r["frame"], r["p0"], r["p1"], pred, S2, act)[2][0]


def test_batched_equals_loop_degenerate_frames(random_scene):
    """Black frame (no variance: 0), constant templates (OpenCV: 1 everywhere, the first
    offset inside the ellipse wins), a frame smaller than the search block."""
    r = random_scene
    a = (r["frame"], r["p0"], r["p1"], r["pred"], r["S"], r["act"])
    black = np.zeros_like(r["frame"])
    _assert_same(match_patches_host(black, *a[1:]), _match_patches_loop(black, *a[1:]))
    flat0, flat1 = np.full_like(r["p0"], 90), np.full_like(r["p1"], 90)
    args = (r["frame"], flat0, flat1, *a[3:])
    new, ref = match_patches_host(*args), _match_patches_loop(*args)
    _assert_same(new, ref)
    s = new[1][new[2]]
    assert np.all((s == 1.0) | (s == -1.0)) and np.mean(s == 1.0) > 0.9  # -1: box off-frame
    small = np.ascontiguousarray(r["frame"][:20, :30])
    pred = r["pred"] * 0.2
    args = (small, *a[1:3], pred, r["S"], r["act"])
    _assert_same(match_patches_host(*args), _match_patches_loop(*args))


def test_batched_empty_and_all_inactive(random_scene):
    r = random_scene
    a = (r["frame"], r["p0"], r["p1"], r["pred"], r["S"])
    xy, sc, se = match_patches_host(*a, np.zeros(len(r["pred"]), bool))
    assert not se.any() and np.all(sc == -1.0) and np.array_equal(xy, r["pred"])
    xy, sc, se = match_patches_host(r["frame"], r["p0"][:0], r["p1"][:0], r["pred"][:0],
                                    r["S"][:0], np.zeros(0, bool))  # fmt: skip
    assert xy.shape == (0, 2) and sc.shape == (0,) and se.shape == (0,)
