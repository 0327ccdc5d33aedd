"""Active search: the in-scan XLA matcher against the host (cv2.matchTemplate) matcher."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam.filters._matching import (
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
