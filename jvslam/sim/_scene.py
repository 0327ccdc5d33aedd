"""Procedural terrain (fields, tracks, trees, hills) and a vectorised ray-casting renderer.

The terrain is a periodic square tile (default 4096 m, wrapping in x and y) described by

- a height map (4 m grid, bilinear): gentle hills (Gaussian random field) plus low tree bumps,
  flattened to 0 m around the take-off strip at the NED origin;
- a macro colour texture (2 m texels, mip-mapped): a patchwork of elongated Voronoi fields whose
  colours share nearly the same luminance but differ in hue (green, brown, stubble, olive, ...),
  ploughing stripes, hedges on some field boundaries, wavy tracks and a road, tree clusters
  and a mown grass strip;
- two tiling detail textures (0.15 m and 1.1 m texels) that modulate luminance and, separately,
  an iso-luminant red-green chroma axis, so greyscale loses much of the texture;
- a grey overcast sky with low-contrast clouds on a plane 1200 m up, and distance haze.

Rendering (``render_frame``): for each pixel the ray ``R_ned_from_cam @ camera.unproject(uv)``
(precomputed once per camera, so lens distortion is exactly the camera model's) is intersected
with the height field: on every 4th pixel by a 5-step march through the slab [h_min, h_max] and
5 Illinois false-position refinements, elsewhere by 2 secant steps from the interpolated coarse
range with a fallback to the full search at depth edges (``_intersect_image``). The texture is
sampled trilinearly from the mip level of the pixel's ground footprint (range * pixel angle /
sqrt(|cos incidence|)), which keeps the far field free of aliasing. Depth is z along the
optical axis (m), ``+inf`` where no converged ground hit (sky). numpy + OpenCV ``remap``
(float32, 4-channel wrap-padded mip levels, per-pixel stages in L2-sized chunks); ~35-50 ms CPU
per 640x480 frame (docs/simulator.md).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from ._config import SimConfig

__all__ = [
    "Scene",
    "make_scene",
    "CameraRays",
    "camera_rays",
    "render_frame",
    "render_frames",
    "render_exposure",
    "supersampled_camera",
    "ground_truth_flow",
    "terrain_height",
]

_LUMA = np.array([0.299, 0.587, 0.114])
_CHROMA = np.array([0.587, -0.299, 0.0]) / math.hypot(0.587, 0.299)  # luma(_CHROMA) = 0
_SKY_ZENITH = np.array([0.64, 0.66, 0.70])
_SKY_HORIZON = np.array([0.76, 0.77, 0.79])
_HAZE = np.array([0.70, 0.72, 0.75])
_CLOUD_ALT_M = 1200.0
_MARCH = 5
_REFINE = 5
_COARSE = 4  # 1 = full search at every pixel
_SECANT = 2
_CHUNK = 32768  # pixels per chunk of the per-pixel stages (L2-sized temporaries)
_CHUNK_GROUND = 32768  # per chunk: LOD sort + texture lookups + colour
_D1_TEXEL = 0.125  # detail texel sizes are power-of-two multiples of _LOD_UNIT
_D2_TEXEL = 1.0
_CLOUD_TEXEL = 40.0
_LOD_UNIT = 0.125
_WRAP = cv2.BORDER_WRAP

# field palette (RGB 0..1): similar luma ~0.41-0.44, different hue; (colour, probability)
_PALETTE = [
    ((0.36, 0.48, 0.23), 0.28),  # grass green
    ((0.27, 0.50, 0.30), 0.14),  # dark crop green
    ((0.58, 0.37, 0.27), 0.18),  # ploughed brown
    ((0.55, 0.44, 0.21), 0.16),  # stubble yellow
    ((0.44, 0.45, 0.22), 0.12),  # olive
    ((0.62, 0.35, 0.31), 0.12),  # reddish soil
]


# ----------------------------------------------------------------------------- scene data
@dataclass(frozen=True, eq=False)
class Scene:
    """Terrain, textures and sky (numpy; built once per seed by ``make_scene``).

    Textures are mip pyramids (lists of levels, level 0 finest, each half the previous size);
    all tiles are periodic with period ``size_m`` (textures wrap).
    """

    height: np.ndarray  # (nh, nh) float32, m above the NED origin (up), node (i, j) at (j, i) * sp
    macro: list[np.ndarray]  # levels (n, n, 3) uint8, RGB
    detail1: list[np.ndarray]  # levels (n, n, 2) float32: luma, chroma noise (std ~1)
    detail2: list[np.ndarray]  # levels (n, n, 2) float32
    clouds: np.ndarray  # (n, n) float32
    noise_bank: np.ndarray  # (M,) float32 N(0, 1) pixel noise, sliced per frame
    size_m: float
    height_spacing_m: float
    h_min: float
    h_max: float
    macro_texel_m: float
    detail1_texel_m: float
    detail2_texel_m: float
    clouds_texel_m: float
    visibility_m: float
    max_range_m: float


def _fft_noise(rng: np.random.Generator, n: int, spacing: float, scale_m: float) -> np.ndarray:
    """Periodic Gaussian random field (n, n), correlation length ~scale_m, zero mean, unit std."""
    import scipy.fft as sfft

    w = rng.standard_normal((n, n), dtype=np.float32)
    ky = np.fft.fftfreq(n, d=spacing)
    kx = np.fft.rfftfreq(n, d=spacing)
    k2 = ky[:, None] ** 2 + kx[None, :] ** 2
    filt = np.exp(-2.0 * (math.pi * scale_m) ** 2 * k2).astype(np.float32)
    f = sfft.irfft2(sfft.rfft2(w, workers=-1) * filt, s=(n, n), workers=-1)
    f -= f.mean()
    return (f / max(float(f.std()), 1e-12)).astype(np.float32)


def _blur_wrap(a: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of a periodic 2-D array."""
    r = int(math.ceil(3.0 * sigma_px)) + 1
    pad = np.pad(a, r, mode="wrap")
    return cv2.GaussianBlur(pad, (0, 0), sigma_px)[r:-r, r:-r]


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _pyramid(img: np.ndarray, dtype) -> list[np.ndarray]:
    """(n, n, C) float in [0, 1] (or any range for float32) -> levels down to 1x1 (2x2 means)."""
    levels = [img.astype(np.float32)]
    while levels[-1].shape[0] > 1:
        a = levels[-1]
        n, _, c = a.shape
        levels.append(a.reshape(n // 2, 2, n // 2, 2, c).mean(axis=(1, 3)))
    if dtype == np.uint8:
        return [np.clip(np.round(lv * 255.0), 0, 255).astype(np.uint8) for lv in levels]
    return [np.ascontiguousarray(lv, dtype=np.float32) for lv in levels]


def _pow2(x: float, what: str) -> int:
    n = int(round(x))
    if n < 8 or n & (n - 1) or abs(n - x) > 1e-6:
        raise ValueError(f"{what} must be a power of two >= 8, got {x}")
    return n


def _periodic_delta(a: np.ndarray, L: float) -> np.ndarray:
    return (a + 0.5 * L) % L - 0.5 * L


def _voronoi_fields(rng, n: int, texel: float, L: float, field_m: float):
    """Elongated periodic Voronoi fields: (label, second label, boundary distance m, nseeds)."""
    from scipy.spatial import cKDTree

    sx, sy = 1.0 / 1.45, 1.25  # metric scaling: fields elongated along x (north)
    nseeds = max(8, int(round((L / field_m) ** 2)))
    seeds = rng.uniform(0.0, 1.0, size=(nseeds, 2)) * np.array([L * sx, L * sy])
    box = np.array([L * sx, L * sy])
    tree = cKDTree(seeds, boxsize=box)
    c = ((np.arange(n) + 0.5) * texel).astype(np.float64)
    gx, gy = np.meshgrid(c * sx, c * sy)
    q = np.stack([gx.ravel(), gy.ravel()], -1)
    d, idx = tree.query(q, k=2, workers=-1)
    s1, s2 = seeds[idx[:, 0]], seeds[idx[:, 1]]
    sep = np.abs((s2 - s1 + 0.5 * box) % box - 0.5 * box)
    sep = np.hypot(sep[:, 0], sep[:, 1])
    dist = (d[:, 1] ** 2 - d[:, 0] ** 2) / (2.0 * np.maximum(sep, 1e-6))
    shape = (n, n)
    return (
        idx[:, 0].reshape(shape),
        idx[:, 1].reshape(shape),
        dist.reshape(shape).astype(np.float32),
        nseeds,
    )


def _build_macro(cfg: SimConfig, rng: np.random.Generator):
    L, texel = cfg.terrain_size_m, cfg.texel_m
    n = _pow2(L / texel, "terrain_size_m / texel_m")
    c = (np.arange(n) + 0.5) * texel
    gx, gy = np.meshgrid(c, c)  # NED: we map texture x -> north, y -> east
    label, label2, bdist, nseeds = _voronoi_fields(rng, n, texel, L, cfg.field_size_m)

    cols = np.array([p[0] for p in _PALETTE])
    grey = (cols @ _LUMA)[:, None]
    cols = grey + 0.75 * (cols - grey)  # desaturate a little (same luma)
    probs = np.array([p[1] for p in _PALETTE])
    kind = rng.choice(len(_PALETTE), size=nseeds, p=probs / probs.sum())
    base = cols[kind]
    base = base * (1.0 + rng.uniform(-0.035, 0.035, size=(nseeds, 1)))
    base = base + _CHROMA[None, :] * rng.uniform(-0.03, 0.03, size=(nseeds, 1))
    img = base[label]  # (n, n, 3)

    # ploughing / crop rows in the brown, stubble and reddish fields
    ang = rng.uniform(0.0, math.pi, size=nseeds)
    spacing = rng.uniform(9.0, 15.0, size=nseeds)
    striped = np.isin(kind, [2, 3, 5]) & (rng.uniform(size=nseeds) < 0.8)
    ph = (gx * np.cos(ang[label]) + gy * np.sin(ang[label])) / spacing[label]
    stripe = np.sin(2.0 * math.pi * ph) * striped[label]
    img = img * (1.0 + 0.05 * stripe[..., None])

    # hedges on ~35 % of the field boundaries, a slightly lighter margin on the others
    a, b = np.minimum(label, label2), np.maximum(label, label2)
    h = ((a * 73856093) ^ (b * 19349663)) % 1000 / 1000.0
    hedge = h < 0.35
    width = 2.5
    w_edge = (1.0 - _smoothstep((bdist - 0.5 * width) / texel + 0.5)) * min(1.0, width / texel)
    hedge_col = np.array([0.20, 0.31, 0.17])
    img = np.where(
        hedge[..., None], img * (1 - w_edge[..., None]) + hedge_col * w_edge[..., None], img
    )
    margin = (~hedge) * (1.0 - _smoothstep((bdist - 0.6) / texel + 0.5)) * min(1.0, 1.2 / texel)
    img = img * (1.0 + 0.06 * margin[..., None])

    # tree clusters
    r_origin = np.hypot(_periodic_delta(gx, L), _periodic_delta(gy, L))
    away = _smoothstep((r_origin - cfg.runway_flat_radius_m - 60.0) / 100.0)
    tree_field = _fft_noise(rng, n, texel, 30.0)
    thr = np.quantile(tree_field, 0.92)
    tree_mask = _smoothstep((tree_field - thr) / 0.25) * away
    crowns = _fft_noise(rng, n, texel, max(2.2, 0.6 * texel))
    tree_col = np.array([0.19, 0.30, 0.16])[None, None, :] * (1.0 + 0.22 * crowns[..., None])
    tree_col = tree_col + _CHROMA * 0.02 * crowns[..., None]
    img = img * (1.0 - tree_mask[..., None]) + tree_col * tree_mask[..., None]

    # tracks (wavy, periodic) and one road
    road = np.zeros((n, n))
    road_col = np.zeros((n, n, 3))
    for i in range(6):
        along_x = i % 2 == 0
        u, v = (gx, gy) if along_x else (gy, gx)
        k = int(rng.integers(1, 3))
        A = rng.uniform(40.0, 140.0)
        phi = rng.uniform(0, 2 * math.pi)
        v0 = rng.uniform(0, L)
        arg = 2 * math.pi * k * u / L + phi
        line = v0 + A * np.sin(arg)
        slope = A * 2 * math.pi * k / L * np.cos(arg)
        d = np.abs(_periodic_delta(v - line, L)) / np.sqrt(1.0 + slope**2)
        width = 5.0 if i == 0 else rng.uniform(3.0, 4.0)
        wgt = 1.0 - _smoothstep((d - 0.5 * width + 0.5 * texel) / texel)
        col = np.array([0.40, 0.40, 0.39]) if i == 0 else np.array([0.58, 0.54, 0.45])
        newer = wgt > road
        road_col = np.where(newer[..., None], col, road_col)
        road = np.maximum(road, wgt)
    img = img * (1.0 - road[..., None]) + road_col * road[..., None]

    # mown grass strip along the initial heading at the origin
    psi = math.radians(cfg.initial_heading_deg)
    dxo, dyo = _periodic_delta(gx, L), _periodic_delta(gy, L)
    along = dxo * math.cos(psi) + dyo * math.sin(psi)
    across = -dxo * math.sin(psi) + dyo * math.cos(psi)
    strip = (1.0 - _smoothstep((np.abs(across) - 12.0) / 2.0)) * (
        1.0 - _smoothstep((np.abs(along - 90.0) - 160.0) / 4.0)
    )
    mow = 1.0 + 0.05 * np.sign(np.sin(2 * math.pi * across / 6.0))
    strip_col = np.array([0.42, 0.56, 0.29])[None, None, :] * mow[..., None]
    img = img * (1.0 - strip[..., None]) + strip_col * strip[..., None]

    img = np.clip(img, 0.0, 1.0)
    return img, tree_mask, r_origin


def _build_height(cfg: SimConfig, rng, tree_mask: np.ndarray) -> np.ndarray:
    L, sp = cfg.terrain_size_m, cfg.height_spacing_m
    nh = _pow2(L / sp, "terrain_size_m / height_spacing_m")
    hills = _fft_noise(rng, nh, sp, cfg.hill_scale_m) * cfg.hill_sigma_m
    hills += _fft_noise(rng, nh, sp, cfg.hill_scale_m * 3.0) * cfg.hill_sigma_m * 0.8
    # sample point (i + 0.5) * sp is the height grid node used by the bilinear lookup
    c = np.arange(nh) * sp
    gx, gy = np.meshgrid(c, c)
    r = np.hypot(_periodic_delta(gx, L), _periodic_delta(gy, L))
    m = _smoothstep((r - cfg.runway_flat_radius_m) / 350.0)
    n_macro = tree_mask.shape[0]
    f = n_macro // nh
    if n_macro >= nh:
        trees = tree_mask.reshape(nh, f, nh, f).mean(axis=(1, 3))
        # macro texel centres are offset by half a texel; shift to grid nodes approximately
    else:
        trees = cv2.resize(tree_mask.astype(np.float32), (nh, nh), interpolation=cv2.INTER_LINEAR)
    trees = _blur_wrap(trees.astype(np.float32), 8.0 / sp)
    return ((hills - hills[0, 0]) * m + trees * cfg.tree_height_m).astype(np.float32)


@functools.lru_cache(maxsize=4)
def _make_scene_cached(key: str) -> Scene:
    cfg = SimConfig.from_dict(json.loads(key))
    rng = np.random.default_rng([cfg.seed, 3])
    img, tree_mask, _ = _build_macro(cfg, rng)
    height = _build_height(cfg, rng, tree_mask)

    def detail(n, texel, luma_scales, chroma_scale):
        lum = sum(w * _fft_noise(rng, n, texel, s) for s, w in luma_scales)
        lum /= max(float(lum.std()), 1e-12)
        chroma = _fft_noise(rng, n, texel, chroma_scale)
        return _pyramid(np.stack([lum, chroma], -1), np.float32)

    d1 = detail(512, _D1_TEXEL, [(0.25, 1.0), (0.9, 0.8)], 0.5)
    d2 = detail(256, _D2_TEXEL, [(2.5, 1.0), (9.0, 1.0)], 6.0)
    cl = _fft_noise(rng, 256, _CLOUD_TEXEL, 250.0) + 0.5 * _fft_noise(rng, 256, _CLOUD_TEXEL, 70.0)
    cl = (cl / cl.std()).astype(np.float32)
    bank = rng.standard_normal(_NOISE_BANK).astype(np.float32)
    return Scene(
        height=height,
        macro=_pyramid(img, np.uint8),
        detail1=d1,
        detail2=d2,
        clouds=cl,
        noise_bank=bank,
        size_m=float(cfg.terrain_size_m),
        height_spacing_m=float(cfg.height_spacing_m),
        h_min=float(height.min()),
        h_max=float(height.max()),
        macro_texel_m=float(cfg.texel_m),
        detail1_texel_m=_D1_TEXEL,
        detail2_texel_m=_D2_TEXEL,
        clouds_texel_m=_CLOUD_TEXEL,
        visibility_m=float(cfg.visibility_m),
        max_range_m=float(cfg.max_range_m),
    )


_SCENE_FIELDS = (
    "seed",
    "terrain_size_m",
    "texel_m",
    "height_spacing_m",
    "hill_sigma_m",
    "hill_scale_m",
    "tree_height_m",
    "field_size_m",
    "runway_flat_radius_m",
    "visibility_m",
    "max_range_m",
    "initial_heading_deg",
)
_NOISE_BANK = 640 * 480 * 3 + 65536


def make_scene(cfg: SimConfig) -> Scene:
    """The deterministic scene of ``cfg`` (its seed and scene fields); cached per process."""
    base = SimConfig().to_dict()
    d = cfg.to_dict()
    base.update({k: d[k] for k in _SCENE_FIELDS})
    return _make_scene_cached(json.dumps(base, sort_keys=True))


# ----------------------------------------------------------------------------- sampling
def _reduce(u: np.ndarray, n: int) -> np.ndarray:
    """In place u -> u mod n for float32 texel coordinates of a periodic image n texels wide.

    Exact for power-of-two n (u * 2^-k, floor, k * n and the difference are representable), so
    cv2.remap's 1/32-texel rounding and BORDER_WRAP pick the same texels and weights; the
    in-range coordinates then take cv2.remap's fast path (its wrap path for out-of-range ones
    is ~4x slower and sums the same 4 texels with different float rounding, ~1e-6 relative)."""
    k = u * np.float32(1.0 / n)
    np.floor(k, out=k)
    k *= np.float32(n)
    u -= k
    return u


def _remap(img: np.ndarray, u: np.ndarray, v: np.ndarray, wrap: bool = False) -> np.ndarray:
    """Bilinear periodic lookup (texel units, texel centres at integers) of a flat list of
    coordinates (M,) -> (M,) or (M, C). cv2.remap interpolates with 1/32-texel resolution and
    needs |coordinates| < 32767 (callers keep them near the tile); coordinates are reduced
    into the image first (``_reduce``, exact; ``wrap`` is accepted for compatibility)."""
    n_rows, n_cols = img.shape[:2]
    m = u.shape[0]
    cols = 1024
    rows = -(-m // cols)
    uu = np.zeros(rows * cols, np.float32)
    vv = np.zeros(rows * cols, np.float32)
    uu[:m] = u
    vv[:m] = v
    _reduce(uu[:m], n_cols)
    _reduce(vv[:m], n_rows)
    out = cv2.remap(
        img, uu.reshape(rows, cols), vv.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=_WRAP
    )
    out = out.reshape((rows * cols,) + img.shape[2:])
    return out[:m]


def _height_at(scene: Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear periodic terrain height (m, up) at NED north x, east y (m); node (i, j) is at
    north = j * spacing, east = i * spacing."""
    sp = np.float32(scene.height_spacing_m)
    return _remap(scene.height, x.reshape(-1) / sp, y.reshape(-1) / sp).reshape(x.shape)


def terrain_height(scene: Scene, north_m, east_m) -> np.ndarray:
    """Terrain height (m above the NED origin; the ground is at z_ned = -height)."""
    L = scene.size_m
    x = np.asarray(north_m, np.float64)
    y = np.asarray(east_m, np.float64)
    x, y = np.broadcast_arrays(np.mod(x, L), np.mod(y, L))
    return _height_at(
        scene, np.ascontiguousarray(x, np.float32), np.ascontiguousarray(y, np.float32)
    )


def _reduce_period(x: np.ndarray, period: float) -> np.ndarray:
    """x mod period (new float32 array in [0, period)); exact for a power-of-two period."""
    k = x * np.float32(1.0 / period)
    np.floor(k, out=k)
    k *= np.float32(period)
    np.subtract(x, k, out=k)
    return k


@functools.lru_cache(maxsize=8)
def _padded_pyramids(scene: Scene) -> dict:
    """4-channel texture pyramids for ``_Lod.sample`` (cached per scene): every level with a
    1-texel periodic border (wrap), so each bilinear lookup at texel coordinates in
    [0.5, n + 0.5) takes cv2.remap's in-range path and no coordinate is reduced per level;
    4 channels because cv2.remap's 4-channel paths are 2-3x faster than its 2- and 3-channel
    ones (uint8: the same values; float32: exact bilinear weights, where the 2-channel path
    rounds them to 1/32 texel: <= 1 DN changes in ~2 % of the values).

    "macro": RGB + 0 (uint8); "detail1" / "detail2": (luma, chroma, 0, 0); "detail12": for
    lookups at detail2's texel size or coarser, (detail1 luma, chroma, detail2 luma, chroma),
    level k = detail1 level k + s (its 1x1 top level repeating; s = log2 of the texel ratio)
    tiled to detail2's period, with detail2 level k.
    """

    def pad(levels):
        return [
            np.ascontiguousarray(np.pad(lv, ((1, 1), (1, 1), (0, 0)), mode="wrap")) for lv in levels
        ]

    def four(levels):
        return [
            np.concatenate([lv, np.zeros(lv.shape[:2] + (4 - lv.shape[2],), lv.dtype)], axis=2)
            for lv in levels
        ]

    d1, d2 = scene.detail1, scene.detail2
    s = int(round(math.log2(scene.detail2_texel_m / scene.detail1_texel_m)))
    joint = []
    for k, lv2 in enumerate(d2):
        lv1 = d1[min(k + s, len(d1) - 1)]
        reps = lv2.shape[0] // lv1.shape[0]
        joint.append(np.concatenate([np.tile(lv1, (reps, reps, 1)), lv2], axis=2))
    return {
        "macro": pad(four(scene.macro)),
        "detail1": pad(four(d1)),
        "detail2": pad(four(d2)),
        "detail12": pad(joint),
    }


class _Lod:
    """Pixels sorted by integer level of detail (log2 footprint / 0.125 m), shared by textures.

    ``sample`` returns values in the sorted order (``order``). Ground coordinates are reduced
    once per texture period (every level of a pyramid tiles with the same period in metres),
    and each level is looked up in its wrap-padded copy (``_padded_pyramids``): the same texels
    and weights as a periodic lookup of the unpadded level."""

    def __init__(self, x: np.ndarray, y: np.ndarray, footprint: np.ndarray, nmax: int = 24):
        lod = np.maximum(footprint, np.float32(1e-6))
        lod *= np.float32(1.0 / _LOD_UNIT)
        np.log2(lod, out=lod)
        np.clip(lod, np.float32(0.0), np.float32(nmax - 1e-3), out=lod)
        b = lod.astype(np.uint8)  # nmax < 256: one radix pass in the stable argsort
        self.order = np.argsort(b, kind="stable")
        bs = b[self.order]
        frac = lod[self.order]
        frac -= bs
        self.frac = frac
        self.x = x[self.order]
        self.y = y[self.order]
        self.starts = np.searchsorted(bs, np.arange(nmax + 1, dtype=np.uint8))
        self.n = x.shape[0]
        self._red: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        cols = 1024
        m = max(1, -(-self.n // cols)) * cols
        self._uu = (np.zeros(m, np.float32), np.zeros(m, np.float32))
        self._vv = (np.zeros(m, np.float32), np.zeros(m, np.float32))

    def _map(
        self, period: float, a: int, e: int, sc: float, slot: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps (rows, 1024) of the sorted pixels [a, e) into a padded level of
        texel size ``sc`` (m) of a texture with period ``period`` (m); valid until the next
        call with the same ``slot`` (0 or 1: shared buffers)."""
        red = self._red.get(period)
        if red is None:
            red = self._red[period] = (
                _reduce_period(self.x, period),
                _reduce_period(self.y, period),
            )
        m = e - a
        cols = 1024
        rows = -(-m // cols)
        uu, vv = self._uu[slot][: rows * cols], self._vv[slot][: rows * cols]
        inv = np.float32(1.0 / sc)
        np.multiply(red[0][a:e], inv, out=uu[:m])
        np.multiply(red[1][a:e], inv, out=vv[:m])
        uu[:m] += np.float32(0.5)  # texel centres at integers, +1 for the border
        vv[:m] += np.float32(0.5)
        uu[m:] = 0.0
        vv[m:] = 0.0
        return uu.reshape(rows, cols), vv.reshape(rows, cols)

    def sample(
        self,
        levels: list[np.ndarray],
        texel: float,
        out: np.ndarray | None = None,
        buckets: tuple[int, int] = (0, 255),
    ) -> np.ndarray:
        """Trilinear sample of a padded 4-channel pyramid (``_padded_pyramids``) whose level 0
        has ``texel`` m -> (N, 4) float32 in the sorted order (uint8 levels scaled to [0, 1]);
        into ``out`` (N, C <= 4: the first C channels) if given, and only for the pixels of
        the LOD buckets in [buckets[0], buckets[1])."""
        shift = int(round(math.log2(texel / _LOD_UNIT)))
        nlev = len(levels)
        period = texel * (levels[0].shape[0] - 2)
        if out is None:
            out = np.empty((self.n, 4), np.float32)
        c = out.shape[1]
        u8 = levels[0].dtype == np.uint8
        rep = cv2.BORDER_REPLICATE  # never reached: coordinates stay inside the padding
        for bkt in range(buckets[0], min(buckets[1], len(self.starts) - 1)):
            a, e = int(self.starts[bkt]), int(self.starts[bkt + 1])
            if a == e:
                continue
            m = e - a
            l0 = min(max(bkt - shift, 0), nlev - 1)
            l1 = min(max(bkt - shift + 1, 0), nlev - 1)
            u0, v0 = self._map(period, a, e, texel * (1 << l0), 0)
            s0 = cv2.remap(levels[l0], u0, v0, cv2.INTER_LINEAR, borderMode=rep)
            s0 = s0.reshape(-1, 4)[:m]
            if l1 != l0:
                u1, v1 = self._map(period, a, e, texel * (1 << l1), 1)
                s1 = cv2.remap(levels[l1], u1, v1, cv2.INTER_LINEAR, borderMode=rep)
                s1 = s1.reshape(-1, 4)[:m]
                if u8:
                    s1 = s1.astype(np.float32)
                    s0 = s0.astype(np.float32)
                s1 -= s0
                s1 *= self.frac[a:e, None]
                s1 += s0
                s0 = s1
            s0 = s0 if c == 4 else s0[:, :c]
            if u8:
                np.multiply(s0, np.float32(1.0 / 255.0), out=out[a:e], dtype=np.float32)
            else:
                out[a:e] = s0
        return out

    def sample_detail(self, pyr: dict, texel1: float, texel2: float) -> np.ndarray:
        """Both detail textures -> (N, 4) float32 (detail1 luma, chroma, detail2 luma,
        chroma) in the sorted order: separately while detail2 is magnified (its finest level),
        one joint lookup (``pyr["detail12"]``) beyond."""
        out = np.empty((self.n, 4), np.float32)
        b2 = int(round(math.log2(texel2 / _LOD_UNIT)))  # first bucket at detail2's texel size
        self.sample(pyr["detail1"], texel1, out[:, :2], (0, b2))
        self.sample(pyr["detail2"], texel2, out[:, 2:], (0, b2))
        self.sample(pyr["detail12"], texel2, out, (b2, 255))
        return out


# ----------------------------------------------------------------------------- camera rays
@dataclass(frozen=True, eq=False)
class CameraRays:
    """Per-pixel unit rays in ``cam`` (H*W, 3) float32 (``camera.unproject`` of each pixel
    centre), pixel angular size (H*W,) rad, and the unprojection validity (H*W,) bool."""

    rays: np.ndarray
    pix_angle: np.ndarray
    valid: np.ndarray
    width: int
    height: int
    rays_planar: np.ndarray  # (3, H*W) contiguous copy of ``rays``


_RAY_CACHE: dict[tuple, CameraRays] = {}


@jax.jit
def _unproject_jit(camera, uv):
    return camera.unproject(uv, check_image=False)


def _camera_key(camera) -> tuple:
    leaves = jax.tree_util.tree_leaves(camera)
    return (type(camera.distortion).__name__, camera.width, camera.height) + tuple(
        np.asarray(x, dtype=np.float64).tobytes() for x in leaves
    )


def camera_rays(camera) -> CameraRays:
    """Unproject every pixel centre once (cached per camera parameters)."""
    key = _camera_key(camera)
    hit = _RAY_CACHE.get(key)
    if hit is not None:
        return hit
    W, H = camera.width, camera.height
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    uv = np.stack([u, v], -1).reshape(-1, 2)
    with jax.enable_x64(True):
        cam64 = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a), jnp.float64), camera)
        ray, valid = _unproject_jit(cam64, jnp.asarray(uv, jnp.float64))
        r = np.asarray(ray, dtype=np.float64).reshape(H, W, 3)
        valid = np.asarray(valid).reshape(-1)
    ax = np.arccos(np.clip(np.sum(r[:, 1:] * r[:, :-1], -1), -1, 1))
    ay = np.arccos(np.clip(np.sum(r[1:] * r[:-1], -1), -1, 1))
    ax = np.concatenate([ax, ax[:, -1:]], 1)
    ay = np.concatenate([ay, ay[-1:]], 0)
    pa = np.sqrt(ax * ay)
    out = CameraRays(
        rays=np.ascontiguousarray(r.reshape(-1, 3), np.float32),
        pix_angle=pa.reshape(-1).astype(np.float32),
        valid=valid,
        width=W,
        height=H,
        rays_planar=np.ascontiguousarray(r.reshape(-1, 3).T, np.float32),
    )
    if len(_RAY_CACHE) > 8:
        _RAY_CACHE.clear()
    _RAY_CACHE[key] = out
    return out


# ----------------------------------------------------------------------------- renderer
def _intersect(scene: Scene, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, p: np.ndarray):
    """``_intersect_rays`` for the rays that enter the terrain slab within ``max_range_m``;
    the others (near-horizontal rays from high up) are misses without a search (at the
    range limit they are still >= 0.5 m above the highest terrain: the search finds no
    sign change either)."""
    z_top = np.float32(-scene.h_max - 0.5)
    reach = (z_top - np.float32(p[2])) / np.maximum(dz, np.float32(1e-4))
    sel = np.flatnonzero(reach < np.float32(scene.max_range_m))
    n = dx.shape[0]
    if sel.size == n:
        return _intersect_rays(scene, dx, dy, dz, p)
    t = np.full(n, np.float32(scene.max_range_m))
    found = np.zeros(n, bool)
    conv = np.zeros(n, bool)
    if sel.size:
        t[sel], found[sel], conv[sel] = _intersect_rays(scene, dx[sel], dy[sel], dz[sel], p)
    return t, found, conv


def _intersect_rays(scene: Scene, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, p: np.ndarray):
    """Range t (N,) along downward unit NED rays (dx, dy, dz) (N,) each from p (3,) to the
    terrain.

    Returns (t, found (N,) bool: a sign change was bracketed within max_range_m,
    converged (N,) bool: |residual| < 3 cm + 2e-4 t). The ray enters the slab
    [h_min, h_max] at t_a and leaves it at t_b; ``_MARCH`` uniform samples in between bracket
    the first crossing, ``_REFINE`` Illinois false-position steps refine it.
    """
    n = dx.shape[0]
    cols = 1024
    rows = max(1, -(-n // cols))
    m = rows * cols
    sp = np.float32(scene.height_spacing_m)
    dz_in = dz
    dz = np.empty(m, np.float32)
    du = np.empty(m, np.float32)
    dv = np.empty(m, np.float32)
    dz[:n], du[:n], dv[:n] = dz_in, dx / sp, dy / sp
    dz[n:], du[n:], dv[n:] = 1.0, 0.0, 0.0
    pu, pv, pz = np.float32(p[0] / sp), np.float32(p[1] / sp), np.float32(p[2])
    z_top = np.float32(-scene.h_max - 0.5)
    z_bot = np.float32(-scene.h_min + 0.5)
    inv = 1.0 / np.maximum(dz, np.float32(1e-4))
    t_a = np.maximum((z_top - pz) * inv, 0.0)
    t_b = np.minimum(np.maximum((z_bot - pz) * inv, 0.0), np.float32(scene.max_range_m))
    t_a = np.minimum(t_a, t_b)
    H = scene.height

    def f(t):  # > 0 below the ground; t has shape (k, m)
        k = t.shape[0]
        u = _reduce(pu + t * du, H.shape[1]).reshape(k * rows, cols)
        v = _reduce(pv + t * dv, H.shape[0]).reshape(k * rows, cols)
        h = cv2.remap(H, u, v, cv2.INTER_LINEAR, borderMode=_WRAP).reshape(k, m)
        h += pz
        h += t * dz
        return h

    frac = (np.arange(_MARCH + 1, dtype=np.float32) / np.float32(_MARCH))[:, None]
    T = t_a + (t_b - t_a) * frac  # (K+1, m), row 0 = slab entry (above all terrain)
    F = f(T)
    below = F > 0.0
    below[0] = False
    first = np.argmax(below, axis=0)
    found = np.take_along_axis(below, first[None], 0)[0]
    first = np.maximum(first, 1)[None]
    a = np.take_along_axis(T, first - 1, 0)[0]
    fa = np.minimum(np.take_along_axis(F, first - 1, 0)[0], 0.0)
    b = np.take_along_axis(T, first, 0)[0]
    fb = np.maximum(np.take_along_axis(F, first, 0)[0], np.float32(1e-6))
    # Illinois false position on [a, b], fa <= 0 < fb. The updates are arithmetic blends with
    # 0 / 1 weights (exact for finite values): masked numpy updates with data-dependent masks
    # are ~30x slower here (branch mispredictions)
    prev_pos = np.zeros(m, bool)
    prev_neg = np.zeros(m, bool)
    one, half = np.float32(1.0), np.float32(0.5)
    c, fc = b, fb
    for _ in range(_REFINE):
        c = b - fb * (b - a) / (fb - fa)
        fc = f(c[None])[0]
        pos = fc > 0.0
        neg = ~pos
        fa *= one - half * (pos & prev_pos)  # the same end kept twice: halve its value
        fb *= one - half * (neg & prev_neg)
        w = pos.astype(np.float32)
        nw = neg.astype(np.float32)
        b = c * w + b * nw  # pos: b <- c
        fb = fc * w + fb * nw
        a = a * w + c * nw  # neg: a <- c
        fa = fa * w + fc * nw
        prev_pos, prev_neg = pos, neg
    converged = np.abs(fc) < 0.03 + 2e-4 * c
    return c[:n], found[:n], converged[:n]


class _Along:
    """Height residual f(t) = z(t) + height(x(t), y(t)) (> 0 below the ground) along fixed rays
    (M,) near a base range t_base: the texel coordinates at t_base are reduced into the height
    grid once, later evaluations add (t - t_base) * direction (a few texels), so cv2.remap's
    in-range path is taken without reducing per call (BORDER_WRAP covers the rest exactly)."""

    def __init__(self, scene: Scene, p: np.ndarray, fx, fy, fz, t_base: np.ndarray):
        self.H = scene.height
        m = t_base.shape[0]
        self.m = m
        cols = 1024
        self.rows = max(1, -(-m // cols))
        self.uu = np.zeros(self.rows * cols, np.float32)
        self.vv = np.zeros(self.rows * cols, np.float32)
        inv_sp = np.float32(1.0 / scene.height_spacing_m)
        ub = t_base * fx
        ub += np.float32(p[0] * inv_sp)
        vb = t_base * fy
        vb += np.float32(p[1] * inv_sp)
        self.ub = _reduce(ub, self.H.shape[1])
        self.vb = _reduce(vb, self.H.shape[0])
        self.fx, self.fy, self.fz = fx, fy, fz
        self.pz = np.float32(p[2])
        self.t_base = t_base
        self.d = np.empty(m, np.float32)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        m, d = self.m, self.d
        u, v = self.uu[:m], self.vv[:m]
        np.subtract(t, self.t_base, out=d)
        np.multiply(d, self.fx, out=u)
        u += self.ub
        np.multiply(d, self.fy, out=v)
        v += self.vb
        cols = self.uu.shape[0] // self.rows
        h = cv2.remap(
            self.H,
            self.uu.reshape(self.rows, cols),
            self.vv.reshape(self.rows, cols),
            cv2.INTER_LINEAR,
            borderMode=_WRAP,
        ).reshape(-1)[:m]
        h += self.pz
        np.multiply(t, self.fz, out=d)
        h += d
        return h


def _secant_refine(scene: Scene, p, fx, fy, fz, t1, cf, tmin, tmax):
    """Secant steps from the interpolated coarse range t1 (M,) along rays (fx, fy, fz) (M,)
    (new arrays, modified) whose coarse cells cf (M,) span [tmin, tmax]: (t (M,), accepted
    (M,) bool: converged inside the cell's range +-3 % and no occluder in front)."""
    lo = tmin[cf]
    lo *= np.float32(0.97)
    lo -= np.float32(0.5)
    hi = tmax[cf]
    hi *= np.float32(1.03)
    hi += np.float32(0.5)
    inv_sp = np.float32(1.0 / scene.height_spacing_m)
    fx *= inv_sp  # scaled to height texels (exact for a power-of-two spacing)
    fy *= inv_sp
    along = _Along(scene, p, fx, fy, fz, t1)
    f1 = along(t1)
    t2 = t1 * np.float32(1.003) + np.float32(0.1)
    f2 = along(t2)
    for _ in range(_SECANT):
        den = f2 - f1
        den[np.abs(den) < 1e-6] = np.float32(1e-6)
        t3 = t2 - t1
        t3 *= f2
        t3 /= den
        np.subtract(t2, t3, out=t3)
        np.clip(t3, lo, hi, out=t3)
        t1, f1 = t2, f2
        t2 = t3
        f2 = along(t2)
    good = np.abs(f2) < 0.03 + 2e-4 * t2
    good &= t2 > lo
    good &= t2 < hi
    # no occluder in front: still above the ground at 85 % of the range (evaluated for every
    # pixel: cheaper than gathering the accepted ones first)
    good &= along(t2 * np.float32(0.85)) < 0.0
    return t2, good


def _intersect_image(scene: Scene, cr: CameraRays, dx, dy, dz, p: np.ndarray):
    """Terrain range t, hit and converged masks for every pixel (N,) of the image.

    Coarse-to-fine: every ``_COARSE``-th pixel gets the full march + Illinois search
    (``_intersect``); the others start from the bilinear interpolation of their coarse cell
    and take ``_SECANT`` secant steps, accepted only if the cell's four corners all hit, the
    root lies within the corners' range (+-3 %), the residual is converged and the ray is
    still above the ground at 85 % of the range (no occluder in front). All other pixels
    (depth edges, horizon, small occluders) fall back to the full search.
    """
    H, W, s = cr.height, cr.width, _COARSE
    n = H * W
    t = np.zeros(n, np.float32)
    hit = np.zeros(n, bool)
    conv = np.zeros(n, bool)
    down = (dz > 1e-4) & cr.valid
    ys, xs = np.arange(0, H, s), np.arange(0, W, s)
    Hc, Wc = len(ys), len(xs)
    gi = (ys[:, None] * W + xs[None, :]).reshape(-1)
    tc = np.zeros(gi.size, np.float32)
    okc = np.zeros(gi.size, bool)
    sub = np.flatnonzero(down[gi])
    if sub.size:
        g = gi[sub]
        t_s, h_s, c_s = _intersect(scene, dx[g], dy[g], dz[g], p)
        tc[sub] = t_s
        okc[sub] = h_s & c_s
        t[g], hit[g], conv[g] = t_s, h_s, c_s
    done = np.zeros(n, bool)
    done[gi] = True
    tc2, ok2 = tc.reshape(Hc, Wc), okc.reshape(Hc, Wc)
    tp = np.pad(tc2, ((0, 1), (0, 1)), mode="edge")
    okp = np.pad(ok2, ((0, 1), (0, 1)), mode="edge")
    quad = (tp[:-1, :-1], tp[1:, :-1], tp[:-1, 1:], tp[1:, 1:])
    tmin = np.minimum(np.minimum(quad[0], quad[1]), np.minimum(quad[2], quad[3])).reshape(-1)
    tmax = np.maximum(np.maximum(quad[0], quad[1]), np.maximum(quad[2], quad[3])).reshape(-1)
    okcell = (okp[:-1, :-1] & okp[1:, :-1] & okp[:-1, 1:] & okp[1:, 1:]).reshape(-1)
    cell = _coarse_cells(H, W, s, Hc, Wc)
    if H % s == 0 and W % s == 0:  # nearest-neighbour upsampling = okcell[cell]
        okimg = cv2.resize(
            okcell.reshape(Hc, Wc).view(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST
        )
        fine = np.flatnonzero(down & ~done & okimg.reshape(-1).view(bool))
    else:
        fine = np.flatnonzero(down & ~done & okcell[cell])
    if fine.size:
        mx, my = _coarse_maps(H, W, s)
        t0 = cv2.remap(tc2, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        t0 = t0.reshape(-1)
        accm = np.zeros(n, bool)
        for k in range(0, fine.size, _CHUNK):  # chunks: temporaries stay in the L2 cache
            fk = fine[k : k + _CHUNK]
            tk, ok = _secant_refine(scene, p, dx[fk], dy[fk], dz[fk], t0[fk], cell[fk], tmin, tmax)
            acc = fk[ok]
            t[acc] = tk[ok]
            accm[acc] = True
        hit |= accm
        conv |= accm
        done |= accm
    rest = np.flatnonzero(down & ~done)
    if rest.size:
        t_r, h_r, c_r = _intersect(scene, dx[rest], dy[rest], dz[rest], p)
        t[rest], hit[rest], conv[rest] = t_r, h_r, c_r
    return t, hit & down, conv


@functools.lru_cache(maxsize=8)
def _coarse_cells(H: int, W: int, s: int, Hc: int, Wc: int) -> np.ndarray:
    cy = np.minimum(np.arange(H) // s, Hc - 1)
    cx = np.minimum(np.arange(W) // s, Wc - 1)
    return (cy[:, None] * Wc + cx[None, :]).reshape(-1)


@functools.lru_cache(maxsize=8)
def _coarse_maps(H: int, W: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    mx = np.repeat((np.arange(W, dtype=np.float32) / s)[None, :], H, 0)
    my = np.repeat((np.arange(H, dtype=np.float32) / s)[:, None], W, 1)
    return mx, my


def _ground_colour(scene: Scene, cr: CameraRays, dx, dy, dz, p_rel, hit_idx, t, colour):
    """Terrain colour of the pixels hit_idx (K,) at ranges t (K,) into colour (3, N)."""
    hdz = dz[hit_idx]
    X = dx[hit_idx]
    X *= t
    X += p_rel[0]
    Y = dy[hit_idx]
    Y *= t
    Y += p_rel[1]
    np.maximum(hdz, np.float32(0.02), out=hdz)
    np.sqrt(hdz, out=hdz)
    fp = cr.pix_angle[hit_idx]
    fp *= t
    fp /= hdz
    lod = _Lod(X, Y, fp)
    pyr = _padded_pyramids(scene)
    macro = lod.sample(pyr["macro"], scene.macro_texel_m)  # (M, 4) RGB0, LOD-sorted order
    det = lod.sample_detail(pyr, scene.detail1_texel_m, scene.detail2_texel_m)  # (M, 4)
    lum = np.float32(0.075) * det[:, 0]
    lum += np.float32(1.0)
    tmp = np.float32(0.05) * det[:, 2]
    lum += tmp
    chroma = np.float32(0.012) * det[:, 1]
    np.multiply(det[:, 3], np.float32(0.016), out=tmp)
    chroma += tmp
    e = t[lod.order]
    e /= np.float32(-scene.visibility_m)
    np.exp(e, out=e)
    one_e = np.float32(1.0) - e
    dst = hit_idx[lod.order]
    for c in range(3):
        col = macro[:, c] * lum
        if _CHROMA[c] != 0.0:
            np.multiply(chroma, np.float32(_CHROMA[c]), out=tmp)
            col += tmp
        col *= e
        np.multiply(one_e, np.float32(_HAZE[c]), out=tmp)
        col += tmp
        colour[c, dst] = col


def _sky_colour(scene: Scene, dx, dy, dz, p_rel, sky_idx, colour):
    """Sky (clouds, gradient) or haze colour of the pixels sky_idx (K,) into colour (3, N)."""
    dzs = dz[sky_idx]
    g = np.clip(-dzs, np.float32(0.0), np.float32(1.0))
    np.sqrt(g, out=g)
    upward = dzs < -1e-3
    dzu = np.where(upward, -dzs, np.float32(1.0))
    tc = np.float32(_CLOUD_ALT_M + p_rel[2]) / dzu
    np.clip(tc, np.float32(0.0), np.float32(5e4), out=tc)
    tc[~upward] = np.float32(0.0)
    sc = np.float32(scene.clouds_texel_m)
    cu = dx[sky_idx]
    cu *= tc
    cu += p_rel[0]
    cu /= sc
    cv = dy[sky_idx]
    cv *= tc
    cv += p_rel[1]
    cv /= sc
    cl = _remap(scene.clouds, cu, cv)
    fade = tc / np.float32(-4.0 * scene.visibility_m)
    np.exp(fade, out=fade)
    fade[~upward] = np.float32(0.0)
    cl *= np.float32(0.045)
    cl *= fade
    mod = cl
    mod += np.float32(1.0)
    below = dzs > 1e-4
    one_g = np.float32(1.0) - g
    sky = np.empty_like(g)
    tmp = np.empty_like(g)
    for c in range(3):
        np.multiply(one_g, np.float32(_SKY_HORIZON[c]), out=sky)
        np.multiply(g, np.float32(_SKY_ZENITH[c]), out=tmp)
        sky += tmp
        sky *= mod
        sky[below] = np.float32(_HAZE[c])
        colour[c, sky_idx] = sky


def _render_linear(scene: Scene, cr: CameraRays, R_ned_from_cam: np.ndarray, p_cam_in_ned):
    """Colour (3, N) planar float32 in [0, 1] (before gain/noise) and depth (N,) (inf = no
    surface)."""
    R = np.asarray(R_ned_from_cam, np.float32)
    p = np.asarray(p_cam_in_ned, np.float64)
    # the scene is periodic: shift the camera into the central tile (exact: L is a multiple of
    # every texture period), so texel coordinates stay small for cv2.remap
    L = scene.size_m
    shift = L * np.round(p[:2] / L)
    p_rel = np.array([p[0] - shift[0], p[1] - shift[1], p[2]], np.float32)
    rx, ry, rz = cr.rays_planar
    dx = R[0, 0] * rx + R[0, 1] * ry + R[0, 2] * rz
    dy = R[1, 0] * rx + R[1, 1] * ry + R[1, 2] * rz
    dz = R[2, 0] * rx + R[2, 1] * ry + R[2, 2] * rz
    n = dx.shape[0]

    if _COARSE > 1:
        t_all, hit, conv_all = _intersect_image(scene, cr, dx, dy, dz, p_rel)
        hit_idx = np.flatnonzero(hit)
        t = t_all[hit_idx]
        # depth on the whole image (t_all is finite everywhere): no gather / scatter
        depth = t_all * rz
        depth[~(hit & conv_all)] = np.float32(np.inf)
    else:
        depth = np.full(n, np.inf, np.float32)
        down_idx = np.flatnonzero((dz > 1e-4) & cr.valid)
        t, hit, conv = _intersect(scene, dx[down_idx], dy[down_idx], dz[down_idx], p_rel)
        hit_idx = down_idx[hit]
        t, conv = t[hit], conv[hit]
        depth[hit_idx] = np.where(conv, t * rz[hit_idx], np.float32(np.inf))
    colour = np.empty((3, n), np.float32)
    for k in range(0, hit_idx.size, _CHUNK_GROUND):
        sl = slice(k, k + _CHUNK_GROUND)
        _ground_colour(scene, cr, dx, dy, dz, p_rel, hit_idx[sl], t[sl], colour)
    sky_idx = np.flatnonzero(~hit)
    for k in range(0, sky_idx.size, _CHUNK):
        _sky_colour(scene, dx, dy, dz, p_rel, sky_idx[k : k + _CHUNK], colour)
    return colour, depth


def _finish(scene: Scene, colour, gain: float, noise_sigma: float, noise_offset: int, H, W):
    """Gain, pixel noise, quantisation of planar colour (3, H*W) (overwritten) -> (H, W, 3)
    uint8; plane by plane, in place (L2-sized)."""
    n = colour.shape[1]
    bank = scene.noise_bank
    if noise_sigma > 0.0:
        if 3 * n + 65536 > bank.shape[0]:  # larger than 640x480: tile the bank
            bank = np.resize(bank, 3 * n + 65536)
        off = int(noise_offset) % (bank.shape[0] - 3 * n)
    planes = []
    for c in range(3):
        x = colour[c]
        x *= np.float32(255.0 * gain)
        if noise_sigma > 0.0:
            x += np.float32(noise_sigma) * bank[off + c * n : off + (c + 1) * n]
        x += np.float32(0.5)
        np.clip(x, np.float32(0.0), np.float32(255.0), out=x)
        planes.append(x.astype(np.uint8).reshape(H, W))
    return cv2.merge(planes)


def prepare_renderer(scene: Scene, camera, supersample: int = 1) -> None:
    """Build the per-process caches a render needs (ray grid of ``camera``, or of its
    ``supersample`` x version, padded texture pyramids of ``scene``) now; renders do it on
    first use otherwise."""
    camera_rays(supersampled_camera(camera, supersample))
    _padded_pyramids(scene)


def supersampled_camera(camera, k: int):
    """``camera`` with ``k`` x ``k`` sub-pixels per pixel (``k`` odd): focal lengths and size
    times ``k``, principal point ``k c + (k - 1) / 2``, same distortion. Sub-pixel ``k u + j``
    (j = 0 .. k-1) lies inside pixel ``u``, the middle one (j = (k - 1) / 2) on its centre:
    the same normalised ray, hence the same depth."""
    if k == 1:
        return camera
    if k < 1 or k % 2 == 0:
        raise ValueError(f"supersample must be an odd number >= 1, got {k}")
    from ..models import Camera, Pinhole

    i = camera.intrinsics
    off = (k - 1) / 2.0
    intr = Pinhole(k * i.fx, k * i.fy, k * i.cx + off, k * i.cy + off, k * i.width, k * i.height)
    return Camera(intr, camera.distortion, camera.z_min_rel, camera.max_radius)


def render_frame(
    scene: Scene, camera, p_cam_in_ned, q_ned_from_cam
) -> tuple[np.ndarray, np.ndarray]:
    """Render one noise-free frame (numpy + cv2, ~35-50 ms CPU at 640x480).

    Args:
        scene: from ``make_scene``.
        camera: ``jvslam.models.Camera`` (intrinsics + distortion); its rays are cached.
        p_cam_in_ned: (3,) m, camera centre in NED.
        q_ned_from_cam: (4,) Hamilton [w, x, y, z], camera optical frame -> NED.

    The pose is ``(p, q)``, position first, as ``Simulation.camera_pose`` returns it and as
    everywhere in jvslam (``jvslam.models.camera_pose_in_ned``).

    Returns:
        rgb (H, W, 3) uint8 and depth (H, W) float32: z along the optical axis (m), ``inf``
        where the ray has no (converged) terrain hit (sky / beyond ``max_range_m``).
    """
    cr = camera_rays(camera)
    colour, depth = _render_linear(scene, cr, _R_from_q(q_ned_from_cam), p_cam_in_ned)
    return _finish(scene, colour, 1.0, 0.0, 0, cr.height, cr.width), depth.reshape(
        cr.height, cr.width
    )


def render_exposure(
    scene: Scene,
    camera,
    p_cam_in_ned,
    q_ned_from_cam,
    weights=None,
    gain: float = 1.0,
    noise_sigma: float = 0.0,
    noise_offset: int = 0,
    supersample: int = 1,
):
    """A camera exposure: the weighted mean of sub-frame renders at poses p (S, 3), q (S, 4)
    (motion blur), times ``gain``, plus Gaussian pixel noise (DN) -> (rgb uint8, depth of the
    middle sub-frame).

    ``supersample`` (odd): each pixel integrates ``supersample`` x ``supersample`` rays (box
    filter, before gain and noise), which removes the aliasing of the grazing-incidence far
    field; the depth is that of the pixel's centre ray, as without supersampling. Costs
    ~``supersample**2`` x the render time."""
    k = int(supersample)
    cr = camera_rays(supersampled_camera(camera, k))
    q = np.atleast_2d(np.asarray(q_ned_from_cam, np.float64))
    p = np.atleast_2d(np.asarray(p_cam_in_ned, np.float64))
    w = np.full(q.shape[0], 1.0 / q.shape[0]) if weights is None else np.asarray(weights)
    acc = None
    depth = None
    for i in range(q.shape[0]):
        c, dpt = _render_linear(scene, cr, _R_from_q(q[i]), p[i])
        acc = c * np.float32(w[i]) if acc is None else acc + c * np.float32(w[i])
        if i == q.shape[0] // 2:
            depth = dpt
    h, w = cr.height // k, cr.width // k
    depth = depth.reshape(cr.height, cr.width)
    if k > 1:
        acc = np.ascontiguousarray(acc.reshape(3, h, k, w, k).mean(axis=(2, 4)).reshape(3, -1))
        depth = np.ascontiguousarray(depth[k // 2 :: k, k // 2 :: k])
    img = _finish(scene, acc, gain, noise_sigma, noise_offset, h, w)
    return img, depth


def render_frames(scene: Scene, camera, p_cam_in_ned, q_ned_from_cam, workers: int = 2):
    """Batched ``render_frame``: p (B, 3), q (B, 4) -> rgb (B, H, W, 3) uint8, depth (B, H, W)
    float32, rendered by ``workers`` threads (numpy and cv2 release the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    q = np.asarray(q_ned_from_cam, np.float64).reshape(-1, 4)
    p = np.asarray(p_cam_in_ned, np.float64).reshape(-1, 3)
    prepare_renderer(scene, camera)  # once, not in every thread
    with ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
        res = list(ex.map(lambda i: render_frame(scene, camera, p[i], q[i]), range(q.shape[0])))
    return np.stack([r[0] for r in res]), np.stack([r[1] for r in res])


def _rotate(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R @ v for v (N, 3), column by column (numpy's BLAS path for (N, 3) @ (3, 3) is slow)."""
    return np.stack(
        [R[i, 0] * v[:, 0] + R[i, 1] * v[:, 1] + R[i, 2] * v[:, 2] for i in range(3)], 1
    )


def _R_from_q(q) -> np.ndarray:
    from .._quaternion_np import quat_to_rotmat_np

    return quat_to_rotmat_np(np.asarray(q, dtype=np.float64))


def ground_truth_flow(
    scene: Scene,
    camera,
    pose0,
    pose1,
    depth0: np.ndarray | None = None,
    occlusion_tol: float = 0.03,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact optical flow from frame 0 to frame 1 of the static scene.

    Args:
        pose0, pose1: ``(p_cam_in_ned (3,), q_ned_from_cam (4,))`` of the two frames (as
            ``Simulation.frame_pose`` returns them).
        depth0: frame 0's depth if already rendered (else it is rendered).
        occlusion_tol: relative depth tolerance of the visibility check in frame 1.

    Returns:
        flow (H, W, 2) float32 px with ``uv1 = uv0 + flow`` and valid (H, W) bool: the frame-0
        pixel hits terrain, its 3-D point (depth0 + the camera model) projects into frame 1 in
        front of the camera, and is visible there: frame 1's inverse depth, bilinear at uv1,
        agrees within ``occlusion_tol`` (relative); next to sky, frame 1's depth at the
        nearest pixel within ``occlusion_tol`` relative + 0.3 m.
    """
    H, W = camera.height, camera.width
    cr = camera_rays(camera)
    if depth0 is None:
        _, depth0 = render_frame(scene, camera, *pose0)
    _, depth1 = render_frame(scene, camera, *pose1)
    finite = np.isfinite(depth0).reshape(-1)
    z0 = np.where(finite, depth0.reshape(-1), 1.0).astype(np.float64)
    rays = cr.rays.astype(np.float64)
    pts = rays * (z0 / rays[:, 2])[:, None]
    R0, R1 = _R_from_q(pose0[1]), _R_from_q(pose1[1])
    X = _rotate(R0, pts) + np.asarray(pose0[0], np.float64)
    p1 = _rotate(R1.T, X - np.asarray(pose1[0], np.float64))
    with jax.enable_x64(True):
        cam64 = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a), jnp.float64), camera)
        uv1, v1 = cam64.project(jnp.asarray(p1), check_image=True)
        uv1 = np.asarray(uv1, np.float64)
        v1 = np.asarray(v1)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    uv0 = np.stack([u.reshape(-1), v.reshape(-1)], -1)
    valid = finite & cr.valid & v1
    # visibility: frame 1's inverse depth interpolated bilinearly at uv1 (affine in the image
    # for a plane, so grazing ground stays accurate) against the point's; where a neighbour
    # is sky (or off the image), the nearest pixel's depth with an absolute margin
    z1 = p1[:, 2]
    x0 = np.clip(np.floor(uv1[:, 0]), 0, W - 2).astype(np.int64)
    y0 = np.clip(np.floor(uv1[:, 1]), 0, H - 2).astype(np.int64)
    ax = np.clip(uv1[:, 0] - x0, 0.0, 1.0)
    ay = np.clip(uv1[:, 1] - y0, 0.0, 1.0)
    inv1 = np.where(np.isfinite(depth1), 1.0 / np.maximum(depth1, 1e-9), 0.0)
    fin1 = np.isfinite(depth1)
    quad_ok = fin1[y0, x0] & fin1[y0, x0 + 1] & fin1[y0 + 1, x0] & fin1[y0 + 1, x0 + 1]
    inv_i = (inv1[y0, x0] * (1 - ax) + inv1[y0, x0 + 1] * ax) * (1 - ay) + (
        inv1[y0 + 1, x0] * (1 - ax) + inv1[y0 + 1, x0 + 1] * ax
    ) * ay
    vis_bilinear = quad_ok & (np.abs(inv_i * np.abs(z1) - 1.0) < occlusion_tol)
    iu = np.clip(np.round(uv1[:, 0]).astype(np.int64), 0, W - 1)
    iv = np.clip(np.round(uv1[:, 1]).astype(np.int64), 0, H - 1)
    d1 = depth1[iv, iu]
    vis_nearest = np.isfinite(d1) & (np.abs(d1 - z1) < occlusion_tol * np.abs(z1) + 0.3)
    valid &= np.where(quad_ok, vis_bilinear, vis_nearest)
    flow = np.where(valid[:, None], uv1 - uv0, 0.0).astype(np.float32)
    return flow.reshape(H, W, 2), valid.reshape(H, W)
