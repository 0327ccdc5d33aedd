"""Footage with exact ground-truth flow, for flow tests and benchmarks (moved here from
``jvslam.flow._synthetic``: the flow package neither imports the simulator nor reads files).

Kinds of pair, all 640x480 RGB ``uint8`` by default:

- :func:`warp_pair`: any image warped by a known 3x3 homography (rotation about the image centre
  plus translation by default: 1.5 deg, (3.2, -1.7) px). Both frames are rendered from the same
  source by ``cv2.warpPerspective`` with two homographies, so the ground truth
  ``flow(p) = H1 H0^-1 p - p`` is exact at every pixel of frame 0 (up to interpolation of the
  source, which is identical in both frames).
- :func:`procedural_aerial`: a low-contrast aerial-looking texture (green/brown fields with
  multi-scale noise, roads, a grey sky band) rendered procedurally, usable without shared data.
- :func:`load_real_image`: a real photo from the shared data folder (a GoPro video frame or
  the Middlebury frame) resized to 640x480; the folder is ``data_dir`` or
  ``$JVSLAM_SHARED_DATA`` (:func:`shared_data_dir`), never a path relative to the checkout.
- :class:`SimulatorFootage` / :func:`simulator_pairs`: consecutive frames rendered by
  :mod:`jvslam.sim` with the flow from the rendered depth (:func:`flow_from_depth`).

:func:`low_contrast` maps a pair to ~20 % RMS contrast and adds Gaussian noise (sigma 2 on
0..255), like aerial footage of fields. This module does I/O (reads images); it is an edge module
used by experiments and tests, not by the jit-compiled core.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Environment variable naming the shared data folder (``../shared/data`` of a checkout).
DATA_ENV = "JVSLAM_SHARED_DATA"
GOPRO_VIDEO = "video-imu/gopro-max-heromode/max-heromode.mp4"
MIDDLEBURY_DIR = "flow/middlebury-rubberwhale"


@dataclass(frozen=True)
class FlowPair:
    """Two RGB frames and the exact flow from frame 0 to frame 1.

    Attributes:
        img0, img1: (H, W, 3) uint8 RGB.
        flow: (H, W, 2) float32 px, ``p1 = p0 + flow[p0]`` (u right, v down).
        valid: (H, W) bool, False where ``p1`` leaves frame 1 or the truth is unknown.
        name: short label for tables.
    """

    img0: np.ndarray
    img1: np.ndarray
    flow: np.ndarray
    valid: np.ndarray
    name: str = ""


def shared_data_dir(default: Path | str | None = None) -> Path | None:
    """The shared data folder: ``$JVSLAM_SHARED_DATA``, else ``default``; None when neither
    is an existing folder (the library assumes no checkout layout: experiments and tests pass
    ``../shared/data`` themselves)."""
    env = os.environ.get(DATA_ENV)
    p = Path(env) if env else (Path(default) if default is not None else None)
    return p if p is not None and p.is_dir() else None


def rigid_homography(
    angle_rad: float,
    shift_xy: tuple[float, float],
    center_xy: tuple[float, float],
    scale: float = 1.0,
) -> np.ndarray:
    """3x3 map ``p1 = s R(angle) (p0 - c) + c + shift`` in pixels (angle positive clockwise on
    screen, i.e. from +u towards +v, because v points down)."""
    c, s = math.cos(angle_rad) * scale, math.sin(angle_rad) * scale
    cx, cy = center_xy
    a = np.array([[c, -s], [s, c]])
    t = np.array([cx, cy]) - a @ np.array([cx, cy]) + np.asarray(shift_xy, dtype=np.float64)
    h = np.eye(3)
    h[:2, :2] = a
    h[:2, 2] = t
    return h


def homography_flow(h: np.ndarray, shape_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Exact flow ``H p - p`` at every pixel of an (H, W) frame and the in-frame mask."""
    hh, ww = shape_hw
    ys, xs = np.mgrid[0:hh, 0:ww].astype(np.float64)
    den = h[2, 0] * xs + h[2, 1] * ys + h[2, 2]
    x1 = (h[0, 0] * xs + h[0, 1] * ys + h[0, 2]) / den
    y1 = (h[1, 0] * xs + h[1, 1] * ys + h[1, 2]) / den
    flow = np.stack([x1 - xs, y1 - ys], -1).astype(np.float32)
    valid = (x1 >= 0) & (x1 <= ww - 1) & (y1 >= 0) & (y1 <= hh - 1) & (den > 0)
    return flow, valid


def warp_pair(
    source: np.ndarray,
    h_01: np.ndarray,
    out_hw: tuple[int, int] = (480, 640),
    h_src_to_0: np.ndarray | None = None,
    name: str = "warp",
) -> FlowPair:
    """Render frames 0 and 1 from ``source`` so that frame 1 = frame 0 moved by ``h_01``.

    Args:
        source: (Hs, Ws, 3) uint8 RGB.
        h_01: 3x3 homography taking frame-0 pixels to frame-1 pixels.
        out_hw: (H, W) of both frames.
        h_src_to_0: source-to-frame-0 homography (default: centre crop / identity).
        name: label.

    Pixels that sample outside ``source`` are reflected (they only occur when the source is not
    larger than the frames); ground truth is still exact there, only the texture repeats.
    """
    import cv2

    hh, ww = out_hw
    if h_src_to_0 is None:
        h_src_to_0 = np.eye(3)
        h_src_to_0[0, 2] = -(source.shape[1] - ww) / 2.0
        h_src_to_0[1, 2] = -(source.shape[0] - hh) / 2.0
    h_src_to_1 = h_01 @ h_src_to_0
    kw = dict(dsize=(ww, hh), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT_101)
    img0 = cv2.warpPerspective(source, h_src_to_0, **kw)
    img1 = cv2.warpPerspective(source, h_src_to_1, **kw)
    flow, valid = homography_flow(h_01, (hh, ww))
    return FlowPair(img0, img1, flow, valid, name)


def _value_noise(rng: np.random.Generator, hw: tuple[int, int], cell: int) -> np.ndarray:
    """Smooth random field in ~[-1, 1]: random values on a coarse grid, bicubic upsampled."""
    import cv2

    hh, ww = hw
    gh, gw = max(2, hh // cell + 2), max(2, ww // cell + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(g, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)
    return big[:hh, :ww]


def procedural_aerial(
    seed: int = 0, hw: tuple[int, int] = (480, 640), sky_fraction: float = 0.12
) -> np.ndarray:
    """A procedural aerial-looking RGB uint8 texture: fields, multi-scale noise, sky band.

    Fields are Voronoi cells (random centres, each a green or brown tone) with furrow stripes
    in random directions, multi-scale value noise (cells 96 ... 3 px), a few darker roads, and a
    flat grey sky band (slight gradient, no texture) over the top ``sky_fraction`` of the rows.
    RMS contrast of the ground (std / mean of luma) is about 0.2.
    """
    import cv2

    rng = np.random.default_rng(seed)
    hh, ww = hw
    n_fields = max(8, (hh * ww) // 9000)
    pts = rng.uniform([0, 0], [ww, hh], size=(n_fields, 2)).astype(np.float32)
    ys, xs = np.mgrid[0:hh, 0:ww].astype(np.float32)
    d2 = (xs[None] - pts[:, 0, None, None]) ** 2 + (ys[None] - pts[:, 1, None, None]) ** 2
    label = np.argmin(d2, axis=0)
    palette = np.array(
        [
            [92, 122, 58],
            [110, 135, 66],
            [128, 120, 76],
            [140, 118, 84],
            [100, 112, 60],
            [120, 140, 80],
            [136, 126, 90],
            [96, 104, 70],
        ],
        dtype=np.float32,
    )
    colours = palette[rng.integers(0, len(palette), n_fields)]
    colours += rng.normal(0.0, 6.0, colours.shape).astype(np.float32)
    img = colours[label]
    # Furrows: per-field stripe direction and period.
    theta = rng.uniform(0, np.pi, n_fields)[label]
    period = rng.uniform(6.0, 16.0, n_fields)[label]
    phase = (xs * np.cos(theta) + ys * np.sin(theta)) * (2 * np.pi / period)
    amp = rng.uniform(0.0, 7.0, n_fields)[label]
    img += (amp * np.sin(phase))[..., None].astype(np.float32)
    # Multi-scale noise, luminance and a little colour.
    lum = np.zeros((hh, ww), np.float32)
    for cell, a in ((96, 10.0), (48, 7.0), (24, 6.0), (12, 5.0), (6, 4.0), (3, 3.0)):
        lum += a * _value_noise(rng, hw, cell)
    img += lum[..., None]
    img[..., 1] += 3.0 * _value_noise(rng, hw, 40)
    # Roads: a few darker lines.
    for _ in range(3):
        p0 = rng.uniform([0, 0], [ww, hh])
        ang = rng.uniform(0, np.pi)
        p1 = p0 + 2000 * np.array([np.cos(ang), np.sin(ang)])
        p0b = p0 - 2000 * np.array([np.cos(ang), np.sin(ang)])
        road = np.zeros((hh, ww), np.float32)
        cv2.line(
            road,
            tuple(int(v) for v in p0b),
            tuple(int(v) for v in p1),
            1.0,
            int(rng.integers(3, 7)),
            cv2.LINE_AA,
        )
        img = img * (1 - 0.25 * road[..., None]) + 0.25 * road[..., None] * 150.0
    # Sky band: flat grey with a vertical gradient.
    n_sky = int(round(sky_fraction * hh))
    if n_sky > 0:
        grad = np.linspace(185.0, 205.0, n_sky, dtype=np.float32)[:, None, None]
        img[:n_sky] = np.broadcast_to(grad + np.array([0.0, 2.0, 6.0], np.float32), (n_sky, ww, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def low_contrast(
    pair: FlowPair, rms_contrast: float = 0.2, noise_sigma: float = 2.0, seed: int = 0
) -> FlowPair:
    """Scale both frames about their mean to the given RMS contrast (std / mean of luma over the
    valid pixels; never increased) and add independent Gaussian noise (sigma on the 0..255
    scale) to each frame. Flow is unchanged."""
    rng = np.random.default_rng(seed)
    f0 = pair.img0.astype(np.float64)
    f1 = pair.img1.astype(np.float64)
    sel = pair.valid if pair.valid.any() else np.ones(pair.valid.shape, bool)
    luma = f0[sel] @ np.array([0.299, 0.587, 0.114])
    mean, std = float(luma.mean()), float(luma.std())
    k = min(1.0, rms_contrast * mean / max(std, 1e-6))
    mean_rgb = f0[sel].mean(0)

    def tx(f: np.ndarray) -> np.ndarray:
        g = mean_rgb + k * (f - mean_rgb) + rng.normal(0.0, noise_sigma, f.shape)
        return np.clip(np.round(g), 0, 255).astype(np.uint8)

    return FlowPair(tx(f0), tx(f1), pair.flow, pair.valid, pair.name + "-lowc")


def rms_contrast(img: np.ndarray) -> float:
    """std / mean of the luma of an RGB uint8 image."""
    luma = img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    return float(luma.std() / max(luma.mean(), 1e-6))


def load_real_image(
    which: str = "gopro",
    frame_index: int = 60,
    hw: tuple[int, int] = (480, 640),
    data_dir: Path | None = None,
) -> np.ndarray | None:
    """A real RGB uint8 photo from the shared data, resized to ``hw`` (None when absent).

    ``which``: "gopro" (frame ``frame_index`` of the GoPro MAX video, 848x480, via
    ``cv2.VideoCapture``) or "middlebury" (RubberWhale frame 1, 584x388).
    """
    import cv2

    d = data_dir or shared_data_dir()
    if d is None:
        return None
    if which == "gopro":
        path = d / GOPRO_VIDEO
        if not path.is_file():
            return None
        cap = cv2.VideoCapture(str(path))
        try:
            cap.set(cv2.CAP_PROP_POS_FRAMES, frame_index)
            ok, bgr = cap.read()
        finally:
            cap.release()
        if not ok or bgr is None:
            return None
    elif which == "middlebury":
        path = d / MIDDLEBURY_DIR / "rubberwhale1.png"
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            return None
    else:
        raise ValueError(f"unknown image {which!r} (gopro, middlebury)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return cv2.resize(rgb, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def default_motion(hw: tuple[int, int] = (480, 640)) -> np.ndarray:
    """The benchmark motion: 1.5 deg rotation about the image centre, shift (3.2, -1.7) px."""
    return rigid_homography(math.radians(1.5), (3.2, -1.7), ((hw[1] - 1) / 2, (hw[0] - 1) / 2))


def real_warp_pair(
    which: str = "gopro",
    frame_index: int = 60,
    hw: tuple[int, int] = (480, 640),
    h_01: np.ndarray | None = None,
    data_dir: Path | None = None,
) -> FlowPair | None:
    """A real photo (see :func:`load_real_image`) warped by ``h_01`` (default
    :func:`default_motion`); None when the shared data is absent."""
    img = load_real_image(which, frame_index, hw, data_dir)
    if img is None:
        return None
    h = default_motion(hw) if h_01 is None else h_01
    return warp_pair(img, h, hw, np.eye(3), name=f"{which}-warp")


def procedural_pair(
    seed: int = 0,
    hw: tuple[int, int] = (480, 640),
    h_01: np.ndarray | None = None,
    margin: int = 48,
) -> FlowPair:
    """The procedural aerial texture (rendered with a margin so no border repeats) warped by
    ``h_01`` (default :func:`default_motion`). Not yet low contrast: apply :func:`low_contrast`."""
    big = procedural_aerial(seed, (hw[0] + 2 * margin, hw[1] + 2 * margin), sky_fraction=0.0)
    h = default_motion(hw) if h_01 is None else h_01
    src_to_0 = np.eye(3)
    src_to_0[0, 2] = src_to_0[1, 2] = -float(margin)
    pair = warp_pair(big, h, hw, src_to_0, name="procedural")
    return _add_sky(pair, seed)


def _add_sky(pair: FlowPair, seed: int, sky_fraction: float = 0.12) -> FlowPair:
    """Paint a flat grey sky band over the top rows of both frames and mark the truth invalid
    there (the band does not move with the ground: its flow is undeterminable)."""
    hh, ww = pair.img0.shape[:2]
    n_sky = int(round(sky_fraction * hh))
    if n_sky == 0:
        return pair
    grad = np.linspace(185.0, 205.0, n_sky)[:, None, None] + np.array([0.0, 2.0, 6.0])
    band = np.broadcast_to(grad, (n_sky, ww, 3)).astype(np.uint8)
    img0, img1 = pair.img0.copy(), pair.img1.copy()
    img0[:n_sky] = band
    img1[:n_sky] = band
    valid = pair.valid.copy()
    valid[: n_sky + 20] = False  # sky rows and windows whose match would touch the band
    flow = pair.flow.copy()
    return FlowPair(img0, img1, flow, valid, pair.name)


def random_motion(
    rng: np.random.Generator,
    hw: tuple[int, int] = (480, 640),
    max_angle_deg: float = 2.0,
    max_shift_px: float = 4.0,
    max_scale: float = 0.01,
) -> np.ndarray:
    """A random similarity about the image centre (uniform angle, shift, scale): for sequences."""
    ang = math.radians(rng.uniform(-max_angle_deg, max_angle_deg))
    shift = tuple(rng.uniform(-max_shift_px, max_shift_px, 2))
    s = 1.0 + rng.uniform(-max_scale, max_scale)
    return rigid_homography(ang, shift, ((hw[1] - 1) / 2, (hw[0] - 1) / 2), s)


def middlebury_pair(data_dir: Path | None = None) -> FlowPair | None:
    """The Middlebury RubberWhale pair (584x388) with its dense ground truth, None when absent."""
    import cv2

    from jvslam.flow._flo import read_flo

    d = data_dir or shared_data_dir()
    if d is None:
        return None
    m = d / MIDDLEBURY_DIR
    files = [
        m / "rubberwhale1.png",
        m / "rubberwhale2.png",
        m / "flow_gt_from_OpticalFlowToolkit.flo",
    ]
    if not all(f.is_file() for f in files):
        return None
    img0 = cv2.cvtColor(cv2.imread(str(files[0])), cv2.COLOR_BGR2RGB)
    img1 = cv2.cvtColor(cv2.imread(str(files[1])), cv2.COLOR_BGR2RGB)
    flow, valid = read_flo(files[2])
    return FlowPair(img0, img1, flow, valid, "middlebury")


#: Pinhole intrinsics of the simulator pairs (the simulator's default camera, no distortion).
SIM_K = np.array([522.4, 521.7, 323.8, 236.1])
_R_BODY_FROM_CAMFWD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


class SimulatorFootage:
    """Consecutive frames rendered by ``jvslam.sim`` along a smooth flight with exact GT flow.

    The camera (pinhole ``SIM_K``, no distortion, 640x480) flies at ``speed`` m/s, 60-120 m
    above the terrain, looking forward and down (pitch -14 ... -28 deg: the horizon is often
    in view), roll up to +-15 deg, smoothly varying roll/pitch/yaw rates (up to ~25 deg/s);
    frame intervals jittered 40-80 ms. Ground-truth flow of every pixel of frame k: unproject
    with frame k's depth, move into camera k+1, project (:func:`flow_from_depth`), and keep
    pixels visible in frame k+1 (frame k+1's depth agrees within 3 % + 0.3 m).

    ``supersample`` (default 3): each frame is rendered at ``supersample`` x the resolution and
    box-averaged down (a camera pixel integrates light over its area; the renderer casts one
    ray per pixel). With one ray per pixel the far field near the horizon aliases: the
    grazing-incidence ground's image content jumps between frames in a way the centre-ray
    ground truth does not describe, and every flow method erred there by ~0.5 px (jvslam
    0.53, DIS MEDIUM 0.55, PyrLK 1.1 px in the first 6 window rows of the benchmark pair); at
    3x3 those rows are at 0.13 / 0.17 / 0.28 px. The ground truth still comes from the pixels'
    centre rays (for odd ``supersample`` the middle sub-pixel's depth).

    Raises ImportError when the simulator is not available. Building the scene takes a while
    (minutes on 2 cores, once per process); each frame ~0.1 s at ``supersample=1`` (~9x that
    at 3).
    """

    def __init__(
        self,
        seed: int = 0,
        speed: float = 15.0,
        hw: tuple[int, int] = (480, 640),
        supersample: int = 3,
    ):
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        from jvslam.models import Camera as camera_cls
        from jvslam.models import Pinhole as pinhole_cls
        from jvslam.models import euler_to_rotmat, rotmat_to_quat

        from ._config import SimConfig
        from ._scene import make_scene, render_frame, terrain_height

        self._render, self._terrain = render_frame, terrain_height
        self._euler, self._r2q = euler_to_rotmat, rotmat_to_quat
        self.scene = make_scene(SimConfig(seed=seed))
        fx, fy, cx, cy = (float(v) for v in SIM_K)
        self.supersample = int(supersample)
        self.camera = camera_cls(pinhole_cls(fx, fy, cx, cy, hw[1], hw[0]))
        k = self.supersample
        off = (k - 1) / 2.0  # pixel i of the frame covers pixels k i ... k i + k - 1
        self._camera_ss = camera_cls(
            pinhole_cls(k * fx, k * fy, k * cx + off, k * cy + off, k * hw[1], k * hw[0])
        )
        self.K = SIM_K.copy()
        self.hw = hw
        self.speed = speed
        self.rng = np.random.default_rng(seed)
        self.t = 0.0
        r = self.rng
        self._phase = r.uniform(0, 2 * np.pi, (3, 3))
        self._freq = r.uniform(0.15, 0.6, (3, 3))
        self._yaw0 = r.uniform(-np.pi, np.pi)
        self._pos = np.array([r.uniform(-500, 500), r.uniform(-500, 500)])
        self._frame = self._render_at(self.t)

    def _attitude(self, t: float) -> tuple[np.ndarray, float]:
        """(roll, pitch, yaw) rad of the camera-forward frame and the height above ground."""
        w = np.sin(2 * np.pi * self._freq * t + self._phase)
        roll = np.radians(15.0) * w[0].mean()
        pitch = np.radians(-21.0 + 7.0 * w[1].mean())
        yaw = self._yaw0 + np.radians(10.0) * w[2].mean() + 0.1 * t
        alt = 90.0 + 30.0 * np.sin(0.05 * t + self._phase[0, 0])
        return np.array([roll, pitch, yaw]), alt

    def _pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        rpy, alt = self._attitude(t)
        # Position: integrate the heading numerically (fine steps) from t = 0.
        n = max(2, int(t / 0.005) + 1)
        ts = np.linspace(0.0, t, n)
        yaws = (
            self._yaw0
            + np.radians(10.0)
            * np.sin(
                2 * np.pi * self._freq[2][None, :] * ts[:, None] + self._phase[2][None, :]
            ).mean(1)
            + 0.1 * ts
        )
        vn, ve = self.speed * np.cos(yaws), self.speed * np.sin(yaws)
        dn = np.trapezoid(vn, ts) if t > 0 else 0.0
        de = np.trapezoid(ve, ts) if t > 0 else 0.0
        north, east = self._pos[0] + dn, self._pos[1] + de
        h = float(
            np.asarray(self._terrain(self.scene, np.array([north]), np.array([east]))).reshape(-1)[
                0
            ]
        )
        p_cam_in_ned = np.array([north, east, -(h + alt)])
        R_ned_from_cam = np.asarray(self._euler(rpy), np.float64) @ _R_BODY_FROM_CAMFWD
        return R_ned_from_cam, p_cam_in_ned

    def _render_at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        import cv2

        R, p = self._pose(t)
        q = np.asarray(self._r2q(R), np.float64)
        k = self.supersample
        if k == 1:
            img, depth = self._render(self.scene, self.camera, p, q)
        else:
            big, depth_big = self._render(self.scene, self._camera_ss, p, q)
            img = cv2.resize(np.asarray(big), self.hw[::-1], interpolation=cv2.INTER_AREA)
            if k % 2 == 1:  # the middle sub-pixel's ray is the frame pixel's centre ray
                depth = np.asarray(depth_big)[k // 2 :: k, k // 2 :: k]
            else:
                _, depth = self._render(self.scene, self.camera, p, q)
        return np.asarray(img), np.asarray(depth, np.float64), R, p

    def next_pair(self, name: str = "sim") -> FlowPair:
        """The pair (current frame, next frame) and advance by one jittered frame interval."""
        img0, d0, R0, p0 = self._frame
        self.t += float(self.rng.uniform(0.040, 0.080))
        self._frame = self._render_at(self.t)
        img1, d1, R1, p1 = self._frame
        R_cam1_from_cam0 = R1.T @ R0
        p_cam1_in_cam0 = R0.T @ (p1 - p0)
        flow, valid = flow_from_depth(d0, self.K, R_cam1_from_cam0, p_cam1_in_cam0)
        # Visibility in frame 1: its depth at the target pixel matches the moved point's z.
        hh, ww = self.hw
        ys, xs = np.mgrid[0:hh, 0:ww]
        iu = np.clip(np.round(xs + flow[..., 0]).astype(np.int64), 0, ww - 1)
        iv = np.clip(np.round(ys + flow[..., 1]).astype(np.int64), 0, hh - 1)
        z = np.where(np.isfinite(d0), d0, 1.0)
        fx, fy, cx, cy = self.K
        X0 = np.stack([(xs - cx) / fx * z, (ys - cy) / fy * z, z], -1)
        z1 = ((X0 - p_cam1_in_cam0) @ R_cam1_from_cam0.T)[..., 2]
        d1t = d1[iv, iu]
        visible = np.isfinite(d1t) & (np.abs(d1t - z1) < 0.03 * np.abs(z1) + 0.3)
        return FlowPair(img0, img1, flow, valid & visible, name)


def simulator_pairs(
    n_pairs: int = 1, seed: int = 0, low_contrast_too: bool = True, supersample: int = 3
) -> tuple[list[FlowPair], str]:
    """``n_pairs`` consecutive :class:`SimulatorFootage` pairs (plus their 20 %-contrast +
    noise versions when ``low_contrast_too``), or ``([], why)`` without the simulator."""
    try:
        footage = SimulatorFootage(seed, supersample=supersample)
        out = []
        for i in range(n_pairs):
            pair = footage.next_pair("sim")
            out.append(pair)
            if low_contrast_too:
                out.append(low_contrast(pair, 0.2, 2.0, seed=seed * 1000 + i))
    except ImportError as e:
        return [], f"jvslam.sim renderer not available ({e})"
    except Exception as e:  # noqa: BLE001 - the simulator is developed in parallel
        return [], f"jvslam.sim renderer failed ({type(e).__name__}: {str(e)[:120]})"
    return out, ""


def flow_from_depth(
    depth0: np.ndarray,
    K: np.ndarray,
    R_cam1_from_cam0: np.ndarray,
    p_cam1_in_cam0: np.ndarray,
    valid0: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact flow of every pixel of frame 0 from its depth (z in camera 0, m) and the camera
    motion: unproject, ``X1 = R (X0 - p)``, project. ``K = (fx, fy, cx, cy)`` pinhole.

    Returns (H, W, 2) float32 flow and (H, W) valid (in front of camera 1, inside frame 1,
    finite positive depth, and ``valid0``). Occlusions are not detected here.
    """
    hh, ww = depth0.shape
    fx, fy, cx, cy = (float(v) for v in K)
    ys, xs = np.mgrid[0:hh, 0:ww].astype(np.float64)
    z = np.asarray(depth0, np.float64)
    ok = np.isfinite(z) & (z > 0)
    z = np.where(ok, z, 1.0)
    X0 = np.stack([(xs - cx) / fx * z, (ys - cy) / fy * z, z], -1)
    X1 = (X0 - np.asarray(p_cam1_in_cam0, np.float64)) @ np.asarray(R_cam1_from_cam0).T
    z1 = X1[..., 2]
    front = z1 > 1e-6
    z1s = np.where(front, z1, 1.0)
    u1 = fx * X1[..., 0] / z1s + cx
    v1 = fy * X1[..., 1] / z1s + cy
    flow = np.stack([u1 - xs, v1 - ys], -1).astype(np.float32)
    valid = ok & front & (u1 >= 0) & (u1 <= ww - 1) & (v1 >= 0) & (v1 <= hh - 1)
    if valid0 is not None:
        valid &= np.asarray(valid0, bool)
    return np.where(valid[..., None], flow, 0.0).astype(np.float32), valid
