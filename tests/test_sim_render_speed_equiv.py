"""Renderer speed-ups vs independent references: padded / 4-channel mip lookups = periodic
trilinear sampling of the unpadded levels, the incremental height residual = z + terrain height,
the skipped far rays are misses, and frames do not depend on chunking, threads or render order."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import small_sim_config

import jvslam.sim._scene as sc
from jvslam.sim import Simulation, render_frame, render_frames, terrain_height

small = small_sim_config


@pytest.fixture(scope="module")
def sim() -> Simulation:
    return Simulation(small(duration_s=20.0))


def _bilinear_wrap(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Exact periodic bilinear lookup (float64), texel centres at integers: (M,) -> (M, C)."""
    img = img.astype(np.float64).reshape(img.shape[0], img.shape[1], -1)
    n_r, n_c = img.shape[:2]
    x0, y0 = np.floor(u), np.floor(v)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    i0, j0 = y0.astype(np.int64) % n_r, x0.astype(np.int64) % n_c
    i1, j1 = (i0 + 1) % n_r, (j0 + 1) % n_c
    return (
        img[i0, j0] * (1 - fx) * (1 - fy)
        + img[i0, j1] * fx * (1 - fy)
        + img[i1, j0] * (1 - fx) * fy
        + img[i1, j1] * fx * fy
    )


def _trilinear_reference(levels, texel: float, x, y, footprint) -> np.ndarray:
    """The documented lookup, independently: LOD = log2(footprint / 0.125 m), level
    clip(floor(LOD) - log2(texel / 0.125 m)), blend with the next level by frac(LOD)."""
    lod = np.clip(np.log2(np.maximum(footprint, 1e-6) / sc._LOD_UNIT), 0.0, 24 - 1e-3)
    b = np.floor(lod).astype(np.int64)
    frac = (lod - b)[:, None]
    shift = int(round(np.log2(texel / sc._LOD_UNIT)))
    nlev = len(levels)
    out = np.zeros((x.size, levels[0].reshape(levels[0].shape[0], levels[0].shape[1], -1).shape[2]))
    for bk in np.unique(b):
        m = b == bk
        l0 = int(np.clip(bk - shift, 0, nlev - 1))
        l1 = int(np.clip(bk - shift + 1, 0, nlev - 1))
        s0 = _bilinear_wrap(levels[l0], x[m] / (texel * 2**l0) - 0.5, y[m] / (texel * 2**l0) - 0.5)
        s1 = _bilinear_wrap(levels[l1], x[m] / (texel * 2**l1) - 0.5, y[m] / (texel * 2**l1) - 0.5)
        out[m] = s0 + (s1 - s0) * frac[m]
    return out


def test_padded_mip_lookups_match_periodic_trilinear(sim):
    """Wrong padding, period reduction or level choice would be off by a texel (errors ~ the
    texture's contrast); cv2.remap's 1/32-texel weights leave < ~1 % of it."""
    scene = sim.scene
    rng = np.random.default_rng(5)
    m = 60_000
    # ground points on and far beyond the tile (negative too), footprints 2 cm .. 300 m
    x = rng.uniform(-2.5, 3.5, m) * scene.size_m
    y = rng.uniform(-2.5, 3.5, m) * scene.size_m
    x[:2000] = rng.uniform(-0.3, 0.3, 2000)  # around the tile corner (wrap of every level)
    y[:2000] = rng.uniform(-0.3, 0.3, 2000)
    fp = np.exp(rng.uniform(np.log(0.02), np.log(300.0), m))
    x32, y32, fp32 = (a.astype(np.float32) for a in (x, y, fp))
    lod = sc._Lod(x32, y32, fp32)
    pyr = sc._padded_pyramids(scene)
    inv = np.empty_like(lod.order)
    inv[lod.order] = np.arange(m)
    xs, ys, fs = (a.astype(np.float64) for a in (x32, y32, fp32))

    macro = lod.sample(pyr["macro"], scene.macro_texel_m)[inv]
    ref = _trilinear_reference(scene.macro, scene.macro_texel_m, xs, ys, fs) / 255.0
    err = np.abs(macro[:, :3] - ref)
    assert np.all(macro[:, 3] == 0.0)
    assert err.max() < 0.02 and err.mean() < 2e-3, (err.max(), err.mean())

    det = lod.sample_detail(pyr, scene.detail1_texel_m, scene.detail2_texel_m)[inv]
    for cols, levels, texel in (
        (slice(0, 2), scene.detail1, scene.detail1_texel_m),
        (slice(2, 4), scene.detail2, scene.detail2_texel_m),
    ):
        ref = _trilinear_reference(levels, texel, xs, ys, fs)
        err = np.abs(det[:, cols] - ref)
        span = float(np.ptp(levels[0]))
        assert err.max() < 0.02 * span and err.mean() < 1e-3 * span, (err.max(), err.mean())


def test_incremental_height_residual_matches_terrain_height(sim):
    """_Along(t) = z(t) + terrain height at (x(t), y(t)) for ranges away from its base range,
    including rays that leave the reduced coordinate range (BORDER_WRAP)."""
    scene = sim.scene
    rng = np.random.default_rng(6)
    m = 20_000
    p = np.array([rng.uniform(-500, 500), rng.uniform(-500, 500), -95.0])
    d = rng.normal(size=(m, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.05
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d.astype(np.float32)
    t_base = rng.uniform(50.0, 3000.0, m).astype(np.float32)
    t = (t_base * rng.uniform(0.8, 1.25, m)).astype(np.float32)
    inv_sp = np.float32(1.0 / scene.height_spacing_m)
    along = sc._Along(
        scene, p.astype(np.float32), d[:, 0] * inv_sp, d[:, 1] * inv_sp, d[:, 2], t_base
    )
    f = along(t)
    x = p[0] + t * d[:, 0].astype(np.float64)
    y = p[1] + t * d[:, 1].astype(np.float64)
    z = p[2] + t * d[:, 2].astype(np.float64)
    ref = z + terrain_height(scene, x, y).astype(np.float64)
    err = np.abs(f - ref)
    # float32 coordinates over up to ~4 km: ~1e-3 m; 1/32-texel interpolation on gentle slopes
    assert np.median(err) < 5e-3 and err.max() < 0.1, (np.median(err), err.max())


def test_rays_skipped_beyond_range_are_misses(sim):
    """The full search on every ray agrees with _intersect, which skips the rays entering the
    terrain slab beyond max_range_m."""
    scene = sim.scene
    rng = np.random.default_rng(7)
    m = 8000
    p = np.array([30.0, -40.0, -400.0], np.float32)  # high up: many rays never reach the slab
    dz = np.exp(rng.uniform(np.log(2e-4), np.log(0.5), m))
    az = rng.uniform(0, 2 * np.pi, m)
    h = np.sqrt(1 - dz**2)
    dx, dy, dz = (a.astype(np.float32) for a in (h * np.cos(az), h * np.sin(az), dz))
    t1, f1, c1 = sc._intersect(scene, dx, dy, dz, p)
    t2, f2, c2 = sc._intersect_rays(scene, dx, dy, dz, p)
    skipped = (np.float32(-scene.h_max - 0.5) - p[2]) / np.maximum(dz, 1e-4) >= scene.max_range_m
    assert 0.1 < skipped.mean() < 0.9  # both kinds present
    assert not np.any(f2[skipped])
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_array_equal(c1 & f1, c2 & f2)
    np.testing.assert_array_equal(t1[f1], t2[f2])


def test_frames_independent_of_chunking_threads_and_order(sim, monkeypatch):
    """Chunk sizes, the 2-thread batch and the order frames are rendered in change nothing."""
    idx = [5, 120, 300]
    poses = [sim.frame_pose(i) for i in idx]
    ref = [render_frame(sim.scene, sim.camera, *ps) for ps in poses]
    p = np.stack([ps[0] for ps in poses])
    q = np.stack([ps[1] for ps in poses])
    rgb, depth = render_frames(sim.scene, sim.camera, p[::-1], q[::-1], workers=2)
    for k, (r, d) in enumerate(ref):
        np.testing.assert_array_equal(rgb[len(idx) - 1 - k], r)
        np.testing.assert_array_equal(depth[len(idx) - 1 - k], d)
    monkeypatch.setattr(sc, "_CHUNK", 1500)
    monkeypatch.setattr(sc, "_CHUNK_GROUND", 2500)
    for (r, d), ps in zip(ref, poses, strict=True):
        r2, d2 = render_frame(sim.scene, sim.camera, *ps)
        np.testing.assert_array_equal(r2, r)
        np.testing.assert_array_equal(d2, d)
    monkeypatch.undo()
    a = sim.render(idx[1])
    sim.render(idx[2])
    b = sim.render(idx[1])
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
