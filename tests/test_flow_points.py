"""Stored point templates and bounded active search (jvslam.flow._points).

References: analytic textures moved by exactly known sub-pixel shifts and rotations (rendered
from the texture function, so the truth is exact), cv2.warpAffine of the real Middlebury frame
by a known rotation + shift, the Middlebury ground-truth flow, and cv2.calcOpticalFlowPyrLK on
the same points.
"""

from __future__ import annotations

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jvslam.flow as F
from jvslam._status import Status

CFG = F.FlowConfig()
OK = int(Status.OK)


def texture(xs: np.ndarray, ys: np.ndarray, seed: int = 0, n: int = 14) -> np.ndarray:
    """(..., 3) smooth RGB texture in [0, 1]: random sinusoids with periods 10..40 px."""
    rng = np.random.default_rng(seed)
    out = np.full(xs.shape + (3,), 0.5)
    for c in range(3):
        for _ in range(n):
            period = rng.uniform(10.0, 40.0)
            th, ph = rng.uniform(0, 2 * np.pi, 2)
            k = 2 * np.pi / period
            out[..., c] += 0.3 / n * 2 * np.cos(k * (np.cos(th) * xs + np.sin(th) * ys) + ph)
    return np.clip(out, 0.0, 1.0)


def moved_pair(hw=(180, 240), shift=(0.37, -0.61), angle_deg=2.0, seed=0):
    """Frame 0 = texture; frame 1 = texture rotated about the image centre and shifted:
    a frame-0 point p appears at ``c + R (p - c) + shift`` (exact, analytic rendering)."""
    h, w = hw
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    q = np.stack([xs - c[0] - shift[0], ys - c[1] - shift[1]], -1) @ rot  # R^T (q - c - t)
    img1 = texture(q[..., 0] + c[0], q[..., 1] + c[1], seed)
    img0 = texture(xs, ys, seed)

    def truth(p):
        return (p - c) @ rot.T + c + np.asarray(shift)

    return jnp.asarray(img0, jnp.float32), jnp.asarray(img1, jnp.float32), truth


def grid_points(hw, n_side, margin):
    h, w = hw
    xs = np.linspace(margin, w - 1 - margin, n_side)
    ys = np.linspace(margin, h - 1 - margin, n_side)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)


def iso_cov(n, sigma):
    return np.tile(np.eye(2, dtype=np.float32) * sigma**2, (n, 1, 1))


def mahalanobis2(xy, pred, cov):
    d = np.asarray(xy, np.float64) - pred
    return np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d)


@pytest.fixture(scope="module")
def synthetic():
    img0, img1, truth = moved_pair()
    pyr0, pyr1 = F.build_pyramid(img0, 3), F.build_pyramid(img1, 3)
    pts = grid_points((180, 240), 8, 40.0)  # 64 points
    return pyr0, pyr1, pts, truth(pts.astype(np.float64)), F.extract_point_templates(pyr0, pts)


def test_templates_fixed_shapes_and_mask(synthetic):
    pyr0, _, pts, _, tpl = synthetic
    assert len(tpl.levels) == CFG.point_levels
    assert tpl.levels[0].values.shape == (64, 300, 3) and tpl.levels[0].values.dtype == jnp.float32
    assert tpl.levels[2].hess.shape == (64, 3, 3) and bool(jnp.all(tpl.valid))
    bad = np.array([[-5.0, 10.0], [np.nan, 3.0], [10.0, 10.0]], np.float32)
    t2 = F.extract_point_templates(pyr0, bad)
    assert np.asarray(t2.valid).tolist() == [False, False, True]
    for leaf in jax.tree.leaves(t2):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))


def test_recovers_known_subpixel_shift_and_rotation(synthetic):
    _, pyr1, pts, gt, tpl = synthetic
    rng = np.random.default_rng(1)
    pred = gt + rng.uniform(-1.5, 1.5, gt.shape)
    r = F.track_point_templates(pyr1, tpl, pred, iso_cov(64, 1.0))
    err = np.linalg.norm(np.asarray(r.xy) - gt, axis=1)
    assert np.all(np.asarray(r.status) == OK), np.asarray(r.status)
    assert np.max(err) < 0.05 and np.median(err) < 0.02, err
    np.testing.assert_allclose(np.degrees(np.asarray(r.alpha)), 2.0, atol=0.1)
    assert np.all(np.asarray(r.quality) > 0.5) and np.all(np.isfinite(np.asarray(r.cov)))


@pytest.mark.parametrize("k_px", [1.0, 3.0, 6.0])
def test_prediction_off_by_k_inside_ellipse_converges(synthetic, k_px):
    """A prediction k px off (random direction) with sigma = k/2 (truth at 2 sigma, inside
    the 3-sigma ellipse) converges; the levels used grow with the ellipse."""
    _, pyr1, pts, gt, tpl = synthetic
    ang = np.random.default_rng(2).uniform(0, 2 * np.pi, 64)
    pred = gt + k_px * np.stack([np.cos(ang), np.sin(ang)], 1)
    r = F.track_point_templates(pyr1, tpl, pred, iso_cov(64, k_px / 2))
    err = np.linalg.norm(np.asarray(r.xy) - gt, axis=1)
    assert np.mean(np.asarray(r.status) == OK) >= 0.95 and np.median(err) < 0.03, (err, r.status)
    expect = np.asarray(F.levels_for_radius(jnp.full(64, 3 * k_px / 2), CFG))
    np.testing.assert_array_equal(np.asarray(r.n_levels), expect)


def test_prediction_outside_ellipse_is_gated(synthetic):
    """Truth 4 px from the prediction, sigma 0.5 px (8 sigma): no match may be reported OK
    outside the 3-sigma ellipse, and the points that found the truth are GATED."""
    _, pyr1, pts, gt, tpl = synthetic
    ang = np.random.default_rng(3).uniform(0, 2 * np.pi, 64)
    pred = gt + 4.0 * np.stack([np.cos(ang), np.sin(ang)], 1)
    cov = iso_cov(64, 0.5)
    r = F.track_point_templates(pyr1, tpl, pred, cov)
    st = np.asarray(r.status)
    m2 = mahalanobis2(r.xy, pred, cov)
    assert np.all((st & int(Status.GATED) != 0) | (m2 <= 9.0 + 1e-3))
    assert np.all(st != OK) or np.all(m2[st == OK] <= 9.0 + 1e-3)
    assert np.asarray(r.n_levels).max() == 1  # 1.5 px radius: the finest level only
    assert np.mean(st != OK) > 0.9, st


def test_black_and_constant_images_lost_without_nan(synthetic):
    pts = synthetic[2]
    for value in (0, 128):
        img = np.full((180, 240, 3), value, np.uint8)  # the synthetic size: no new compile
        pyr = F.build_pyramid(img, 3)
        tpl = F.extract_point_templates(pyr, pts)
        r = F.track_point_templates(pyr, tpl, pts + 0.5, iso_cov(64, 2.0))
        for leaf in r:
            assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
        assert np.all(np.asarray(r.status) & int(Status.LOST)), r.status
        np.testing.assert_allclose(np.asarray(r.quality), 0.0)


def test_outside_image_nan_and_empty_slots(synthetic):
    _, pyr1, pts, gt, tpl = synthetic
    pred = np.array(gt, np.float64)
    pred[0] = [-30.0, 50.0]  # outside the image
    pred[1] = [np.nan, 50.0]  # bad input
    cov = iso_cov(64, 1.0)
    store = F.scatter_point_templates(
        tpl, jnp.array([2]), F.empty_point_templates(1), jnp.array([True])
    )  # slot 2 emptied
    r = F.track_point_templates(pyr1, store, pred, cov)
    st = np.asarray(r.status)
    assert st[0] & int(Status.BEHIND_CAMERA)
    assert st[1] & int(Status.NONFINITE_INPUT) and st[1] & int(Status.LOST)
    assert st[2] & int(Status.LOST) and st[3] == OK
    for leaf in r:
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))


def test_scatter_replaces_rows_and_jitted_step_matches(synthetic):
    """A fixed-capacity map filled by scatters tracks like the templates it holds, inside a
    jitted step that builds the pyramid once; a 1-level pyramid gives the same result (the
    coarser levels are built inside only when an ellipse needs them)."""
    pyr0, pyr1, pts, gt, tpl = synthetic
    store = F.empty_point_templates(64)
    slots = jnp.arange(8, 64)
    rows = jax.tree.map(lambda a: a[8:], tpl)
    store = F.scatter_point_templates(store, slots, rows)
    assert int(jnp.sum(store.valid)) == 56
    np.testing.assert_array_equal(np.asarray(store.levels[1].values[8:]),
                                  np.asarray(tpl.levels[1].values[8:]))  # fmt: skip
    pred = (gt + 0.8).astype(np.float32)
    cov = iso_cov(64, 1.0)

    @jax.jit
    def step(img, store, pred, cov):
        pyr = F.build_pyramid(img, 3)  # once per frame
        return F.track_point_templates(pyr, store, pred, cov)

    r = step(pyr1[0], store, pred, cov)
    r0 = F.track_point_templates(pyr1, tpl, pred, cov)
    np.testing.assert_allclose(np.asarray(r.xy[8:]), np.asarray(r0.xy[8:]), atol=1e-4)
    assert np.all(np.asarray(r.status[:8]) & int(Status.LOST))
    r1 = F.track_point_templates(pyr1[:1], tpl, pred, cov)
    np.testing.assert_allclose(np.asarray(r1.xy), np.asarray(r0.xy), atol=1e-4)


# ----------------------------------------------------------------------------- real images
@pytest.fixture(scope="module")
def rubberwhale(shared_data):
    d = shared_data / "flow" / "middlebury-rubberwhale"
    a = cv2.cvtColor(cv2.imread(str(d / "rubberwhale1.png")), cv2.COLOR_BGR2RGB)
    b = cv2.cvtColor(cv2.imread(str(d / "rubberwhale2.png")), cv2.COLOR_BGR2RGB)
    gt, known = F.read_flo(d / "flow_gt_from_OpticalFlowToolkit.flo")
    return a, b, gt, known


def test_real_image_known_warp(rubberwhale):
    """The real Middlebury frame rotated by 1.5 deg and shifted by (3.2, -1.7) px
    (cv2.warpAffine): tracked from predictions within 1.5 px, as PyrLK on the same points."""
    a = rubberwhale[0]
    h, w = a.shape[:2]
    m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), -1.5, 1.0)
    m[:, 2] += (3.2, -1.7)
    b = cv2.warpAffine(a, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    pts = grid_points((h, w), 8, 45.0)
    gt = pts.astype(np.float64) @ m[:, :2].T + m[:, 2]
    pred = gt + np.random.default_rng(4).uniform(-1.5, 1.5, gt.shape)
    tpl = F.extract_point_templates(F.build_pyramid(a, 3), pts)
    r = F.track_point_templates(F.build_pyramid(b, 3), tpl, pred, iso_cov(64, 1.0))
    err = np.linalg.norm(np.asarray(r.xy) - gt, axis=1)
    ok = np.asarray(r.status) == OK
    assert ok.mean() > 0.9 and np.median(err[ok]) < 0.05 and np.mean(err[ok] < 0.2) > 0.95, err
    assert abs(np.degrees(np.median(np.asarray(r.alpha)[ok])) - 1.5) < 0.1
    ga, gb = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cv2.cvtColor(b, cv2.COLOR_RGB2GRAY)
    p1, _, _ = cv2.calcOpticalFlowPyrLK(ga, gb, pts[:, None], pred[:, None].astype(np.float32),
                                        winSize=(21, 21), maxLevel=2,
                                        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)  # fmt: skip
    err_lk = np.linalg.norm(p1[:, 0] - gt, axis=1)
    assert np.median(err[ok]) <= np.median(err_lk) + 0.01, (np.median(err), np.median(err_lk))


def test_real_pair_ground_truth(rubberwhale):
    """RubberWhale frame 1 -> 2 (non-rigid, occlusions) against the ground-truth flow, from
    predictions within 1 px of it: the points reported OK are accurate."""
    a, b, gt_flow, gt_known = rubberwhale
    h, w = a.shape[:2]
    pts = grid_points((h, w), 8, 45.0)  # 64 points (the compile of the test above)
    ix, iy = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
    gt = pts + gt_flow[iy, ix].astype(np.float64)
    pred = gt + np.random.default_rng(5).uniform(-1.0, 1.0, gt.shape)
    tpl = F.extract_point_templates(F.build_pyramid(a, 3), pts)
    r = F.track_point_templates(F.build_pyramid(b, 3), tpl, pred, iso_cov(len(pts), 1.0))
    err = np.linalg.norm(np.asarray(r.xy) - gt, axis=1)[gt_known[iy, ix]]
    ok = (np.asarray(r.status) == OK)[gt_known[iy, ix]]
    assert ok.mean() > 0.7 and np.median(err[ok]) < 0.15, (ok.mean(), np.median(err[ok]))
    # templates straddling the motion boundaries (occlusions) keep a few large errors
    assert np.mean(err[ok] > 1.0) < 0.1


# ----------------------------------------------------------------------------- frame to frame
def test_flow_at_points_slices_known_shift_and_rotation(synthetic):
    """flow_at_points' block-slice path (``point_slices`` or ``search_cov``) on the analytic pair: frame 0's
    templates at the points, the known sub-pixel shift and 2-deg rotation recovered from
    predictions within 1 px, with all levels and with one level chosen by ``search_cov``
    (a 1-level pyramid given: nothing else is built)."""
    pyr0, pyr1, pts, gt, _ = synthetic
    pred = gt + np.random.default_rng(6).uniform(-1.0, 1.0, gt.shape)
    init = np.concatenate([pred - pts, np.zeros((64, 1))], 1).astype(np.float32)
    for r in (
        F.flow_at_points(pyr0, pyr1, pts, init, F.FlowConfig(point_slices=True)),
        F.flow_at_points(pyr0[:1], pyr1[:1], pts, init, search_cov=iso_cov(64, 0.5)),
    ):
        err = np.linalg.norm(pts + np.asarray(r.flow) - gt, axis=1)
        assert np.max(err) < 0.05 and np.median(err) < 0.02, err
        np.testing.assert_allclose(np.degrees(np.asarray(r.alpha)), 2.0, atol=0.1)
        assert not np.any(np.asarray(r.failed)) and np.all(np.isfinite(np.asarray(r.cov)))


def test_point_samplers_uint8_frame_match_float():
    """The block-slice samplers read a uint8 frame by converting only the blocks (issue 14):
    the same values as on the float frame ``to_float_image`` makes of it, for the plain
    blocks, the sheared (rotated) blocks with 3 and 1 extra rows/columns, the border
    gathers and a coarser level built from the uint8 frame."""
    from jvslam.flow import _points as P

    rng = np.random.default_rng(3)
    u8 = rng.integers(0, 256, (80, 100, 3), dtype=np.uint8)
    f32 = F.to_float_image(u8)
    tl = jnp.asarray(rng.uniform(8.0, 40.0, (5, 2)), jnp.float32)  # blocks inside the frame
    np.testing.assert_array_equal(P._slice_blocks(u8, tl, 20, 15), P._slice_blocks(f32, tl, 20, 15))
    alpha = jnp.asarray(rng.uniform(-0.04, 0.04, 5), jnp.float32)
    d = jnp.asarray(rng.uniform(-1.0, 1.0, (5, 2)), jnp.float32)
    o = tl + 12.0
    s8 = P._shear_sampler(u8, o, (20, 15), 3, alpha)(d)
    np.testing.assert_array_equal(s8, P._shear_sampler(f32, o, (20, 15), 3, alpha)(d))
    small = alpha * (0.9 * P._shear_max_rad((20, 15), 1) / 0.04)  # within the 1-row bound
    np.testing.assert_allclose(P._shear_sampler(u8, o, (20, 15), 3, small, 1)(d),
                               P._shear_sampler(f32, o, (20, 15), 3, small)(d), atol=1e-6)  # fmt: skip
    xy = jnp.asarray(rng.uniform(-2.0, 82.0, (5, 4, 6, 2)), jnp.float32)  # some outside
    for a, b in zip(P._grid_gather(u8, xy), P._grid_gather(f32, xy), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(P._level_image((u8,), 2), F.build_pyramid(u8, 3)[2], atol=1e-6)


# ---------------------------------------------- projected colour, border slices (session 13)
@pytest.mark.parametrize("colour", ["project", "grey"])
def test_flow_at_points_projected_colour_known_shift_and_rotation(synthetic, colour):
    """``point_colour="project"`` / ``"grey"`` (one channel per point) on the analytic pair:
    the known sub-pixel shift as with RGB (< 0.05 px), the 2-deg rotation (mean within 0.05
    deg, every point within 0.2 deg; RGB: 0.1), within 0.05 px of the RGB path's flow, and
    finite quality measures."""
    pyr0, pyr1, pts, gt, _ = synthetic
    pred = gt + np.random.default_rng(6).uniform(-1.0, 1.0, gt.shape)
    init = np.concatenate([pred - pts, np.zeros((64, 1))], 1).astype(np.float32)
    cov = iso_cov(64, 0.5)
    ref = F.flow_at_points(pyr0[:1], pyr1[:1], pts, init, search_cov=cov)
    for r in (
        F.flow_at_points(
            pyr0[:1], pyr1[:1], pts, init, F.FlowConfig(point_colour=colour), search_cov=cov
        ),  # fmt: skip
        F.flow_at_points(
            pyr0, pyr1, pts, init, F.FlowConfig(point_colour=colour, point_slices=True)
        ),  # fmt: skip
    ):
        err = np.linalg.norm(pts + np.asarray(r.flow) - gt, axis=1)
        assert np.max(err) < 0.05 and np.median(err) < 0.02, err
        a_deg = np.degrees(np.asarray(r.alpha))  # one channel: a little less on the rotation
        assert abs(np.mean(a_deg) - 2.0) < 0.05 and np.max(np.abs(a_deg - 2.0)) < 0.2, a_deg
        np.testing.assert_allclose(np.asarray(r.flow), np.asarray(ref.flow), atol=0.05)
        assert not np.any(np.asarray(r.failed)) and np.all(np.isfinite(np.asarray(r.cov)))
        assert np.all(np.asarray(r.quality) > 0.5)


def test_fast_points_preset_tracks_the_analytic_pair(synthetic):
    """``FlowConfig.fast_points()`` (projected channel, no rotated round) is those settings and
    still tracks the analytic 2-deg pair: shift within 0.1 px (median 0.05), rotation to first
    order within 0.5 deg of the truth, finite covariance, nothing failed."""
    cfg = F.FlowConfig.fast_points()
    assert cfg == F.FlowConfig(point_colour="project", point_rounds=1)
    assert F.FlowConfig.fast_points(point_rounds=2).point_rounds == 2
    pyr0, pyr1, pts, gt, _ = synthetic
    pred = gt + np.random.default_rng(6).uniform(-1.0, 1.0, gt.shape)
    init = np.concatenate([pred - pts, np.zeros((64, 1))], 1).astype(np.float32)
    r = F.flow_at_points(pyr0[:1], pyr1[:1], pts, init, cfg, search_cov=iso_cov(64, 0.5))
    err = np.linalg.norm(pts + np.asarray(r.flow) - gt, axis=1)
    assert np.max(err) < 0.1 and np.median(err) < 0.05, err
    a_deg = np.degrees(np.asarray(r.alpha))
    assert np.max(np.abs(a_deg - 2.0)) < 0.5, a_deg
    assert not np.any(np.asarray(r.failed)) and np.all(np.isfinite(np.asarray(r.cov)))


def test_colour_projection_isoluminant_texture():
    """A texture whose channels sum to a constant (red against green, isoluminant for the grey
    direction): ``"grey"`` sees a uniform patch (not determinable), the per-point direction
    (``"project"``) recovers the shift as RGB does (< 0.05 px), its direction ~ (1, -1, 0)."""
    from jvslam.flow import _points as P

    h, w, shift = 120, 160, np.array([0.31, -0.47])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)

    def frame(dx: float, dy: float) -> np.ndarray:
        a = texture(xs - dx, ys - dy, seed=4)[..., 0] - 0.5  # one smooth channel, zero mean
        return np.stack([0.5 + a, 0.5 - a, np.full_like(a, 0.5)], -1).astype(np.float32)

    img0, img1 = jnp.asarray(frame(0.0, 0.0)), jnp.asarray(frame(*shift))
    pts = grid_points((h, w), 4, 35.0)
    gt = pts + shift
    init = np.concatenate([gt - pts + 0.4, np.zeros((16, 1))], 1).astype(np.float32)
    cov = iso_cov(16, 0.5)
    res = {c: F.flow_at_points((img0,), (img1,), pts, init, F.FlowConfig(point_colour=c),
                               search_cov=cov) for c in ("rgb", "project", "grey")}  # fmt: skip
    for c in ("rgb", "project"):
        err = np.linalg.norm(pts + np.asarray(res[c].flow) - gt, axis=1)
        assert np.max(err) < 0.05, (c, err)
        assert np.all(np.asarray(res[c].quality) > 0.5), c
    assert np.all(np.asarray(res["grey"].quality) == 0.0)
    v = jnp.asarray(np.asarray(img0)[20:37, 30:52].reshape(1, 17, 66))
    u = np.asarray(P._colour_direction(v))[0]
    assert abs(u @ np.array([1.0, -1.0, 0.0]) / np.sqrt(2.0)) > 0.999, u
    flat = P._colour_direction(jnp.full((1, 17, 66), 0.3, jnp.float32))  # uniform: grey
    np.testing.assert_allclose(np.asarray(flat)[0], np.full(3, 1.0 / np.sqrt(3.0)), atol=1e-6)


def test_projected_samplers_match_projection_of_rgb():
    """The samplers' projection of each block before the interpolation equals the projection
    of their RGB samples (linearity), for plain and sheared blocks, uint8 and float frames."""
    from jvslam.flow import _points as P

    rng = np.random.default_rng(5)
    u8 = rng.integers(0, 256, (80, 100, 3), dtype=np.uint8)
    tl = jnp.asarray(rng.uniform(8.0, 40.0, (5, 2)), jnp.float32)
    col = rng.normal(size=(5, 3))
    col = jnp.asarray(col / np.linalg.norm(col, axis=1, keepdims=True), jnp.float32)
    np.testing.assert_allclose(P._slice_blocks(u8, tl, 20, 15, col),
                               P._project(P._slice_blocks(u8, tl, 20, 15), col), atol=1e-5)  # fmt: skip
    alpha = jnp.asarray(rng.uniform(-0.04, 0.04, 5), jnp.float32)
    d = jnp.asarray(rng.uniform(-1.0, 1.0, (5, 2)), jnp.float32)
    for img in (u8, F.to_float_image(u8)):
        np.testing.assert_allclose(
            P._shear_sampler(img, tl + 12.0, (20, 15), 3, alpha, colour=col)(d),
            P._project(P._shear_sampler(img, tl + 12.0, (20, 15), 3, alpha)(d), col),
            atol=1e-5,
        )


@pytest.mark.parametrize("colour", ["rgb", "project"])
def test_flow_at_points_near_border_and_few_large_rotations(synthetic, colour):
    """Points whose blocks leave the frame (4-9 px from the border: slices of a zero-bordered
    copy, validity from the positions) are tracked as accurately as interior points, and a
    few points with an implausible rotation prediction (8 deg on the 2-deg pair; their grids
    are clipped to the shears' range) converge like the rest."""
    pyr0, pyr1, pts, gt, _ = synthetic
    img0, img1 = pyr0[0], pyr1[0]
    h, w = img0.shape[:2]
    _, _, truth = moved_pair()
    edge = np.array([[4.0, 60.0], [w - 6.0, 90.0], [120.0, 5.0], [150.5, h - 9.0],
                     [9.0, 9.0], [w - 9.0, h - 9.0]], np.float32)  # fmt: skip
    p_all = np.concatenate([pts, edge]).astype(np.float32)
    g_all = np.concatenate([gt, truth(edge.astype(np.float64))])
    rng = np.random.default_rng(8)
    init = np.concatenate([g_all - p_all + rng.uniform(-0.5, 0.5, g_all.shape),
                           np.zeros((len(p_all), 1))], 1).astype(np.float32)  # fmt: skip
    init[:4, 2] = math.radians(8.0)
    cfg = F.FlowConfig(point_colour=colour)
    r = jax.jit(lambda a, b, x, i: F.flow_at_points((a,), (b,), x, i, cfg,
                                                    search_cov=iso_cov(len(x), 0.5)))(
        img0, img1, p_all, init)  # fmt: skip
    err = np.linalg.norm(p_all + np.asarray(r.flow) - g_all, axis=1)
    assert np.max(err[:64]) < 0.05, err[:64]
    assert np.max(err[64:]) < 0.1, err[64:]
    np.testing.assert_allclose(np.degrees(np.asarray(r.alpha)[:64]), 2.0, atol=0.15)
