"""Tests of the applications built on the flow core: .flo I/O, densification, depth from flow,
synthetic pairs, plots and the ``jvslam flow`` CLI."""

from __future__ import annotations

import json
import math

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam.flow._depth import (
    advect_to_grid,
    depth_filter_init,
    depth_filter_step,
    depth_from_flow,
    relative_depth,
    remove_rotational_flow,
    rotational_flow,
)
from jvslam.flow._flo import (
    densify_grid,
    grid_shape,
    load_flow_npz,
    read_flo,
    sample_dense,
    sample_valid,
    save_flow_npz,
    write_flo,
)
from jvslam.sim import _footage as syn

K = np.array([520.0, 515.0, 319.5, 239.5])


def _centers(n_side: int = 32, hw: tuple[int, int] = (480, 640)) -> np.ndarray:
    """Window centres exactly as the flow core lays them out (regular row-major grid)."""
    h, w = hw
    cx = (np.arange(n_side) + 0.5) * (w / n_side) - 0.5
    cy = (np.arange(n_side) + 0.5) * (h / n_side) - 0.5
    gx, gy = np.meshgrid(cx, cy)
    return np.stack([gx.ravel(), gy.ravel()], -1)


def _rot(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _true_flow(centers: np.ndarray, depth: np.ndarray, R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Independent numpy projection: unproject with depth, move to camera 1, project."""
    ray = np.c_[(centers - K[2:]) / K[:2], np.ones(len(centers))]
    X1 = (depth[:, None] * ray - p) @ R.T
    return K[:2] * X1[:, :2] / X1[:, 2:] + K[2:] - centers


# --------------------------------------------------------------------------- .flo I/O
def test_flo_round_trip_and_unknown_pixels(tmp_path):
    rng = np.random.default_rng(0)
    flow = rng.normal(0, 5, (37, 53, 2)).astype(np.float32)
    valid = rng.random((37, 53)) > 0.1
    path = tmp_path / "x.flo"
    write_flo(path, flow, valid)
    assert path.stat().st_size == 12 + 37 * 53 * 8
    back, v = read_flo(path)
    np.testing.assert_array_equal(v, valid)
    np.testing.assert_array_equal(back[valid], flow[valid])
    assert np.all(back[~valid] == 0)
    # Independent reader: OpenCV's Middlebury reader sees the same values (unknown = 1e10).
    ref = cv2.readOpticalFlow(str(path))
    np.testing.assert_array_equal(ref[valid], flow[valid])
    assert np.all(np.abs(ref[~valid]) > 1e9)
    # And we read what OpenCV writes.
    cv2.writeOpticalFlow(str(tmp_path / "cv.flo"), flow)
    np.testing.assert_array_equal(read_flo(tmp_path / "cv.flo")[0], flow)


def test_flo_rejects_bad_files(tmp_path):
    (tmp_path / "bad.flo").write_bytes(b"ABCD" + b"\0" * 20)
    with pytest.raises(ValueError, match="magic"):
        read_flo(tmp_path / "bad.flo")
    good = tmp_path / "g.flo"
    write_flo(good, np.zeros((4, 5, 2), np.float32))
    (tmp_path / "t.flo").write_bytes(good.read_bytes()[:-8])
    with pytest.raises(ValueError, match="truncated"):
        read_flo(tmp_path / "t.flo")


def test_read_middlebury_ground_truth(shared_data):
    path = shared_data / syn.MIDDLEBURY_DIR / "flow_gt_from_OpticalFlowToolkit.flo"
    flow, valid = read_flo(path)
    assert flow.shape == (388, 584, 2)
    ref = cv2.readOpticalFlow(str(path))
    ref_valid = np.all(np.abs(ref) <= 1e9, axis=-1)
    np.testing.assert_array_equal(valid, ref_valid)
    np.testing.assert_array_equal(flow[valid], ref[valid])
    assert 0.9 < valid.mean() < 1.0  # a few occluded / unknown pixels
    assert np.abs(flow[valid]).max() < 5.0
    # The GT explains the image pair: frame 2 sampled at p + flow matches frame 1 much better
    # than frame 2 sampled at p.
    pair = syn.middlebury_pair(shared_data)
    g0 = pair.img0.astype(np.float32).mean(-1)
    g1 = pair.img1.astype(np.float32).mean(-1)
    ys, xs = np.mgrid[0:388, 0:584].astype(np.float32)
    warped = cv2.remap(g1, xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR)
    m = valid.copy()
    m[:8], m[-8:], m[:, :8], m[:, -8:] = False, False, False, False
    err_gt = np.abs(warped - g0)[m].mean()
    err_id = np.abs(g1 - g0)[m].mean()
    assert err_gt < 0.5 * err_id


# --------------------------------------------------------------------------- densification
def test_densify_reproduces_constant_and_affine_fields():
    c = _centers()
    assert grid_shape(c) == (32, 32)
    const = np.tile([1.25, -0.5], (len(c), 1))
    d = densify_grid(c, const, (480, 640))
    np.testing.assert_allclose(d, np.broadcast_to([1.25, -0.5], d.shape), atol=1e-6)
    A = np.array([[0.01, -0.02], [0.015, 0.005]])
    b = np.array([0.3, -1.1])
    aff = c @ A.T + b
    d = densify_grid(c, aff, (480, 640))
    ys, xs = np.mgrid[0:480, 0:640]
    want = np.stack([xs, ys], -1) @ A.T + b
    np.testing.assert_allclose(d, want, atol=2e-5)  # incl. linear extrapolation at the border
    # Masked windows are filled from their neighbours, still exact for an affine field inside.
    mask = np.ones(len(c), bool)
    mask[[100, 101, 500]] = False
    bad = aff.copy()
    bad[~mask] = 1e3
    dm = densify_grid(c, bad, (480, 640), mask=mask)
    assert np.all(np.abs(dm) < 20)
    np.testing.assert_allclose(dm[200:300, 200:300], want[200:300, 200:300], atol=2e-5)
    # sample_dense inverts densify at the centres.
    np.testing.assert_allclose(sample_dense(d, c), aff, atol=2e-5)


def test_npz_round_trip(tmp_path):
    class R:  # any object with FlowResult-like fields
        centers = _centers(4)
        flow = np.ones((16, 2))
        alpha = np.zeros(16)
        quality = np.linspace(0, 1, 16)

    save_flow_npz(tmp_path / "r.npz", R(), image_size=np.array([640, 480]))
    z = load_flow_npz(tmp_path / "r.npz")
    assert set(z) == {"centers", "flow", "alpha", "quality", "image_size"}
    np.testing.assert_array_equal(z["quality"], R.quality)


# --------------------------------------------------------------------------- synthetic pairs
def test_warp_pair_ground_truth_is_exact():
    h = syn.default_motion()
    src = syn.procedural_aerial(3, (576, 736), sky_fraction=0.0)
    h0 = np.eye(3)
    h0[:2, 2] = -48
    pair = syn.warp_pair(src, h, (480, 640), h0)
    # Independent check of the GT: render frame 1 from frame-0 coordinates through the
    # source directly and compare with frame 0 sampled at p: p0 -> source is H0^-1 p0.
    ys, xs = np.mgrid[0:480, 0:640].astype(np.float32)
    f1 = pair.img1.astype(np.float32)
    back = cv2.remap(f1, xs + pair.flow[..., 0], ys + pair.flow[..., 1], cv2.INTER_CUBIC)
    m = pair.valid.copy()
    m[:4], m[-4:], m[:, :4], m[:, -4:] = False, False, False, False
    err = np.abs(back - pair.img0.astype(np.float32))[m].mean()

    def err_at(dx: float, dy: float) -> float:
        b = cv2.remap(f1, xs + pair.flow[..., 0] + dx, ys + pair.flow[..., 1] + dy, cv2.INTER_CUBIC)
        return float(np.abs(b - pair.img0.astype(np.float32))[m].mean())

    assert err < 0.6  # interpolation + uint8 rounding only
    for dx, dy in ((0.2, 0), (-0.2, 0), (0, 0.2), (0, -0.2)):
        assert err < 0.8 * err_at(dx, dy)  # the GT is the photometric optimum
    # The flow field is the homography's: rotation 1.5 deg about the centre + (3.2, -1.7).
    np.testing.assert_allclose(pair.flow[239:241, 319:321].mean((0, 1)), [3.2, -1.7], atol=0.02)


def test_low_contrast_pair_statistics():
    pair = syn.procedural_pair(1)
    low = syn.low_contrast(syn.FlowPair(pair.img0, pair.img1, pair.flow, pair.valid), 0.2, 2.0)
    assert syn.rms_contrast(low.img0[80:]) <= 0.21
    noise = low.img0.astype(float) - low.img1.astype(float)
    assert noise.std() > 2.0  # independent noise in both frames (plus the motion)
    sky_dx = np.diff(low.img0[:50].astype(float), axis=1)
    assert sky_dx.std() < 3.5  # the sky band is flat: only the noise (sqrt(2) * 2) remains


def test_flow_from_depth_matches_plane_homography():
    """A plane n.X = d in camera 0 induces H = K (R - R p n^T / d) K^-1 (independent formula)."""
    R = _rot([0.1, 0.3, 1.0], math.radians(2.0))
    p = np.array([0.4, -0.1, 0.8])
    n = np.array([0.0, -0.8, -0.6])
    n = n / np.linalg.norm(n)
    d = -12.0  # plane below and ahead (n . X = d with X on the plane)
    hh, ww = 96, 128
    k = np.array([100.0, 100.0, 63.5, 47.5])
    km = np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1]])
    ys, xs = np.mgrid[0:hh, 0:ww].astype(np.float64)
    rays = np.stack([(xs - k[2]) / k[0], (ys - k[3]) / k[1], np.ones_like(xs)], -1)
    depth = d / (rays @ n)
    flow, valid = syn.flow_from_depth(depth, k, R, p)
    H = km @ (R - np.outer(R @ p, n) / d) @ np.linalg.inv(km)
    hf, hv = syn.homography_flow(H, (hh, ww))
    ok = valid & hv & (depth > 0)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(flow[ok], hf[ok], atol=1e-3)


# --------------------------------------------------------------------------- depth from flow
def test_rotation_removal_is_exact_for_pure_rotation():
    c = _centers()
    R = _rot([0.3, -1.0, 0.2], math.radians(3.0))
    depth = np.random.default_rng(1).uniform(2, 50, len(c))
    flow = _true_flow(c, depth, R, np.zeros(3))
    np.testing.assert_allclose(np.asarray(rotational_flow(jnp.asarray(c), K, R)), flow, atol=1e-9)
    res = np.asarray(remove_rotational_flow(jnp.asarray(c), jnp.asarray(flow), K, R))
    np.testing.assert_allclose(res, 0.0, atol=1e-9)
    # float32 inputs stay float32 and remain accurate.
    r32 = remove_rotational_flow(
        jnp.asarray(c, jnp.float32),
        jnp.asarray(flow, jnp.float32),
        jnp.asarray(K, jnp.float32),
        jnp.asarray(R, jnp.float32),
    )
    assert r32.dtype == jnp.float32
    assert np.abs(np.asarray(r32)).max() < 2e-3


def _scene(seed: int = 0):
    rng = np.random.default_rng(seed)
    c = _centers()
    depth = rng.uniform(4.0, 40.0, len(c))
    R = _rot([0.2, 1.0, 0.3], math.radians(1.5))
    p = np.array([0.3, 0.05, 0.4])
    return rng, c, depth, R, p


def test_metric_depth_exact_without_noise():
    _, c, depth, R, p = _scene()
    flow = _true_flow(c, depth, R, p)
    cov = np.tile(np.eye(2) * 0.01, (len(c), 1, 1))
    md = depth_from_flow(jnp.asarray(c), jnp.asarray(flow), jnp.asarray(cov), K, R, p)
    v = np.asarray(md.valid)
    assert v.mean() > 0.95
    np.testing.assert_allclose(np.asarray(md.depth)[v], depth[v], rtol=1e-6)
    assert np.asarray(md.epipolar_chi2)[v].max() < 1e-6
    # Near the focus of expansion there is no parallax: invalid.
    foe = K[:2] * p[:2] / p[2] + K[2:]
    near = np.linalg.norm(c - foe, axis=1) < 5.0
    if near.any():
        assert not v[near].any()


def test_metric_depth_uncertainty_is_consistent():
    """Normalised inverse-depth errors with correlated flow noise of known covariance are
    chi2(1): mean square ~1; fit residuals chi2(1) too; depth within its stated tolerance."""
    rng, c, depth, R, p = _scene(2)
    flow = _true_flow(c, depth, R, p)
    A = rng.normal(size=(len(c), 2, 2)) * 0.12
    cov = A @ A.transpose(0, 2, 1) + np.eye(2) * 0.003
    noise = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=flow.shape))
    md = depth_from_flow(jnp.asarray(c), jnp.asarray(flow + noise), jnp.asarray(cov), K, R, p)
    v = np.asarray(md.valid)
    assert v.mean() > 0.8
    e = (np.asarray(md.inv_depth) - 1.0 / depth) / np.asarray(md.sigma_inv_depth)
    nees = np.mean(e[v] ** 2)
    assert 0.8 < nees < 1.25, nees  # chi2(1) mean over ~1000 windows: 1 +- 0.05 (1 sigma)
    assert 0.8 < np.asarray(md.epipolar_chi2)[v].mean() < 1.25
    rel = np.abs(np.asarray(md.depth)[v] - depth[v]) / np.asarray(md.sigma_depth)[v]
    assert np.mean(rel < 3.0) > 0.97  # ~99.7 % within 3 sigma (first-order)
    # float32, as the flow core produces it.
    md32 = depth_from_flow(
        jnp.asarray(c, jnp.float32),
        jnp.asarray(flow + noise, jnp.float32),
        jnp.asarray(cov, jnp.float32),
        jnp.asarray(K, jnp.float32),
        jnp.asarray(R, jnp.float32),
        jnp.asarray(p, jnp.float32),
    )
    assert md32.depth.dtype == jnp.float32
    both = v & np.asarray(md32.valid)
    np.testing.assert_allclose(np.asarray(md32.depth)[both], np.asarray(md.depth)[both], rtol=2e-3)
    assert np.all(np.isfinite(np.asarray(md32.sigma_depth)))


def test_relative_depth_proportional_for_sideways_translation():
    rng, c, depth, _, _ = _scene(3)
    flow = _true_flow(c, depth, np.eye(3), np.array([0.5, 0.0, 0.0]))
    rel, ok = relative_depth(jnp.asarray(flow))
    ratio = np.asarray(rel)[np.asarray(ok)] / depth[np.asarray(ok)]
    np.testing.assert_allclose(ratio, np.median(ratio), rtol=1e-6)
    np.testing.assert_allclose(np.median(np.asarray(rel)), 1.0, rtol=1e-6)


def test_advect_to_grid_moves_by_whole_cells_and_conserves_weight():
    c = _centers(8)
    vals = np.arange(64, dtype=np.float64)
    w = np.ones(64)
    shift = np.array([640 / 8, 0.0])  # one cell to the right
    mean, den = advect_to_grid(
        jnp.asarray(vals), jnp.asarray(w), jnp.asarray(c + shift), jnp.asarray(c), (8, 8)
    )
    m, d = np.asarray(mean).reshape(8, 8), np.asarray(den).reshape(8, 8)
    np.testing.assert_allclose(m[:, 1:], vals.reshape(8, 8)[:, :-1], atol=1e-12)
    np.testing.assert_allclose(d[:, 0], 0.0)
    half = np.array([640 / 16, 480 / 16])  # half a cell: total weight conserved inside
    _, den2 = advect_to_grid(
        jnp.asarray(vals), jnp.asarray(w), jnp.asarray(c - half), jnp.asarray(c), (8, 8)
    )
    # Each point splats 0.25 onto its 4 neighbours; those left of / above the grid are lost:
    # per axis 1 (first row/column) + 7 * 2 neighbours inside -> total 0.25 * 15 * 15.
    assert abs(float(np.sum(np.asarray(den2))) - 0.25 * 15 * 15) < 1e-9


def test_depth_filter_converges_on_static_scene():
    """Camera flying over a tilted ground plane: noisy single-frame depths, carried along with
    the flow and fused by quality, converge to the true depth of each window."""
    rng = np.random.default_rng(5)
    c = _centers()
    n = np.array([0.0, -0.9, -0.3])
    n = n / np.linalg.norm(n)
    R = _rot([0.0, 1.0, 0.1], math.radians(0.3))
    p = np.array([0.25, 0.0, 0.2])
    state = depth_filter_init(len(c), jnp.float64)
    d_plane = -15.0  # plane n . X = d in the current camera frame

    errs_single, errs_filt = [], []
    n_cur = n.copy()
    for _k in range(12):
        rays = np.c_[(c - K[2:]) / K[:2], np.ones(len(c))]
        depth = d_plane / (rays @ n_cur)
        good = depth > 0
        depth = np.where(good, depth, 100.0)
        flow = _true_flow(c, depth, R, p)
        cov = np.tile(np.eye(2) * 0.2**2, (len(c), 1, 1))
        noisy = flow + rng.normal(0, 0.2, flow.shape)
        md = depth_from_flow(jnp.asarray(c), jnp.asarray(noisy), jnp.asarray(cov), K, R, p)
        valid = np.asarray(md.valid) & good
        quality = np.full(len(c), 0.8)
        w = quality * valid / np.maximum(np.asarray(md.sigma_depth) / depth, 1e-3) ** 2 * 1e-2
        new, fused = depth_filter_step(
            state,
            md.depth,
            jnp.asarray(w),
            jnp.asarray(c),
            jnp.asarray(noisy),
            jnp.asarray(valid),
            (32, 32),
            max_weight=1e3,
            K=K,
            R_cam1_from_cam0=R,
            p_cam1_in_cam0=p,
        )
        fw = np.asarray(fused.weight) > 0
        sel = fw & valid
        errs_single.append(np.median(np.abs(np.asarray(md.depth)[sel] / depth[sel] - 1)))
        errs_filt.append(np.median(np.abs(np.asarray(fused.depth)[sel] / depth[sel] - 1)))
        state = new
        # The plane in the next camera frame: X1 = R (X0 - p) -> n1 = R n, d1 = d - n . p.
        d_plane = d_plane - n_cur @ p
        n_cur = R @ n_cur
    assert errs_filt[-1] < 0.5 * errs_single[-1], (errs_single, errs_filt)
    assert errs_filt[-1] < 0.03


# --------------------------------------------------------------------------- plots
def test_plots_write_png_files(tmp_path):
    from jvslam.viz import (
        plot_depth,
        plot_error_surface,
        plot_flow_field,
        plot_histograms,
    )

    rng = np.random.default_rng(0)
    img = syn.procedural_aerial(0, (120, 160))
    c = _centers(4, (120, 160))
    f = rng.normal(0, 2, (16, 2))
    paths = [
        plot_flow_field(tmp_path / "f.png", img, c, f, rng.random(16), rng.random(16) > 0.8),
        plot_depth(
            tmp_path / "sub" / "d.png", rng.uniform(1, 9, 16), (4, 4), rng.random(16) > 0.2, img, c
        ),
    ]
    tx = np.linspace(-2, 2, 21)
    ssd = (tx[None, :] - 0.3) ** 2 + (tx[:, None] + 0.2) ** 2
    paths.append(
        plot_error_surface(
            tmp_path / "e.png",
            tx,
            tx,
            ssd,
            np.array([[1.5, 1.0], [0.8, 0.2], [0.3, -0.2]]),
            np.array([0.3, -0.2]),
        )
    )
    paths.append(plot_histograms(tmp_path / "h.png", {"a": rng.integers(0, 50, 100)}, "steps"))
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert cv2.imread(str(p)) is not None


# --------------------------------------------------------------------------- CLI
def _write_pair(tmp_path):
    pair = syn.procedural_pair(0, hw=(120, 160))
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), cv2.cvtColor(pair.img0, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(b), cv2.cvtColor(pair.img1, cv2.COLOR_RGB2BGR))
    write_flo(tmp_path / "gt.flo", pair.flow, pair.valid)
    return a, b, pair


@pytest.mark.slow
def test_cli_flow_json_out_and_plots(tmp_path, capsys):
    from jvslam.cli import main

    a, b, pair = _write_pair(tmp_path)
    out = tmp_path / "o.flo"
    rc = main(
        [
            "flow",
            str(a),
            str(b),
            "--levels",
            "3",
            "--out",
            str(out),
            "--plot",
            str(tmp_path / "plots"),
            "--gt",
            str(tmp_path / "gt.flo"),
            "--json",
        ]
    )
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["n_windows"] == 16 and s["size"] == [160, 120]
    assert s["run_ms"] > 0 and s["compile_ms"] >= 0
    assert 0.0 <= s["mean_quality"] <= 1.0
    assert 0 <= s["n_median_test_outliers"] <= 2  # a rigid warp: consistent windows
    assert s["epe"]["mean"] < 0.5  # exact GT of a 1.5 deg + (3.2, -1.7) px warp
    dense, valid = read_flo(out)
    assert dense.shape == (120, 160, 2) and valid.all()
    assert np.abs(sample_dense(dense, [[80, 60]]) - pair.flow[60, 80]).max() < 0.5
    assert len(s["plots"]) == 3
    for p in s["plots"]:
        assert cv2.imread(p) is not None
    rc = main(["flow", str(a), str(b), "--levels", "3", "--out", str(tmp_path / "o.npz"), "--json"])
    assert rc == 0
    capsys.readouterr()
    z = load_flow_npz(tmp_path / "o.npz")
    assert z["flow"].shape == (16, 2) and z["centers"].shape == (16, 2)
    assert z["median_residual"].shape == (16,) and np.all(np.isfinite(z["median_residual"]))
    assert np.all(sample_valid(np.ones((120, 160), bool), z["centers"]))
    assert np.all(z["zncc"] == 0.0)  # off by default
    args = ["flow", str(a), str(b), "--levels", "3", "--zncc", "--fine-window", "22x17"]
    assert main([*args, "--out", str(tmp_path / "z.npz"), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["fine_window"] == [22, 17] and 0.5 < s["median_zncc"] <= 1.0
    z = load_flow_npz(tmp_path / "z.npz")
    assert np.all((z["zncc"] >= -1.0) & (z["zncc"] <= 1.0)) and np.median(z["zncc"]) > 0.5


def test_cli_flow_user_errors(tmp_path, capsys):
    from jvslam.cli import main

    a, b, _ = _write_pair(tmp_path)
    assert main(["flow", str(a), str(tmp_path / "missing.png")]) == 2
    assert "not found" in capsys.readouterr().err
    (tmp_path / "junk.png").write_bytes(b"not an image")
    assert main(["flow", str(a), str(tmp_path / "junk.png")]) == 2
    assert "cannot read" in capsys.readouterr().err
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((50, 60, 3), np.uint8))
    assert main(["flow", str(a), str(small)]) == 2
    assert "sizes differ" in capsys.readouterr().err
    assert main(["flow", str(a), str(b), "--out", str(tmp_path / "x.txt")]) == 2
    assert ".flo or .npz" in capsys.readouterr().err
    assert main(["flow", str(a), str(b), "--fine-window", "26"]) == 2
    assert "26x19" in capsys.readouterr().err
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((12, 14, 3), np.uint8))
    assert main(["flow", str(tiny), str(tiny)]) == 2
    err = capsys.readouterr().err
    assert "too small for n_levels=6" in err and "n_levels <= 4" in err, err


def test_simulator_footage_supersampled_frames_keep_the_ground_truth():
    """3x3 supersampled frames (the flow benchmarks' default) come with the centre-ray ground
    truth of the 1x render (the middle sub-pixel's depth) to within 0.05 px, and are the
    box average of the fine render (close to, not equal to, the 1x frame)."""
    from jvslam.sim import _footage as syn

    ss = syn.SimulatorFootage(0).next_pair()
    one = syn.SimulatorFootage(0, supersample=1).next_pair()
    both = ss.valid & one.valid
    assert both.mean() > 0.5 and (ss.valid == one.valid).mean() > 0.99
    assert np.abs(ss.flow - one.flow)[both].max() < 0.05
    d = np.abs(ss.img0.astype(float) - one.img0.astype(float))
    assert 0.1 < d.mean() < 3.0  # DN: anti-aliased, same scene
    with pytest.raises(ValueError, match="supersample"):
        syn.SimulatorFootage(0, supersample=0)
