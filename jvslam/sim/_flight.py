"""Assemble a simulated flight: trajectory + sensors + camera into a ``jvslam.io.Dataset``.

``Simulation(cfg)`` holds everything (truth, scene, cameras, frame times) and renders frames on
demand; ``simulate_flight(cfg)`` returns its Dataset (cheap: images render lazily when
accessed); ``write_simulated_flight(cfg, path)`` renders every frame (2 worker processes, or
2 threads for short flights: ``_parallel``) and writes one MCAP with the same ROS 2 schemas as
real data.

Clocks: telemetry stamps are ``telemetry_start_s + t``; a frame exposed (mid-exposure) at
telemetry time ``t_exp`` is stamped ``t_cam = t_exp - t_offset_cam_to_imu`` on the camera clock
(docs/conventions.md: ``t_imu = t_cam + t_offset_cam_to_imu``).
"""

from __future__ import annotations

import json
import logging
import math
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from .._quaternion_np import (
    euler_to_rotmat_np,
    quat_from_rotmat_np,
    quat_multiply_np,
    quat_to_rotmat_np,
)
from ..io._dataset import CameraInfo, Dataset, ImageStream, Stream
from ..io._replay import IMU_STAMP_KEY
from ._config import SimConfig
from ._scene import Scene, camera_rays, make_scene, prepare_renderer, render_exposure
from ._sensors import (
    baro_samples,
    fc_samples,
    gps_samples,
    imu_samples,
    log_imu,
    mag_samples,
)
from ._trajectory import Trajectory, make_trajectory

__all__ = [
    "Simulation",
    "simulate_flight",
    "write_simulated_flight",
    "R_BODY_FROM_CAM_FORWARD",
    "make_camera",
]

R_BODY_FROM_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Camera looking straight forward: z_cam = x_body, x_cam = y_body, y_cam = z_body."""

log = logging.getLogger(__name__)

TRUTH_KEY = "jvslam.sim.truth"
_PREFETCH = 4  # frames rendered ahead of a sequential reader
CONFIG_KEY = "jvslam.sim.config"
IMU_STAMP = "center"
"""The simulator's IMU stamp convention (``jvslam.io.IMU_STAMPS``): each logged sample is the mean
of the 1 kHz samples of its log interval, stamped at the interval's centre. Recorded in the truth
metadata (``"imu_stamp"``) and as ``metadata[jvslam.io.IMU_STAMP_KEY]``, which the replay reads."""


@jax.jit
def _ned_to_lla_jit(p_ned, ref):
    from ..models._geodesy import ned_to_geodetic

    return jax.vmap(lambda p: ned_to_geodetic(p, ref))(p_ned)


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t_s, np.float64) * 1e9).astype(np.int64)


def make_camera(cfg: SimConfig, nominal: bool = False):
    """The true camera (``nominal=False``) or the roughly known one written to camera_info."""
    from ..models import Camera, Pinhole, RadialPolynomial, RadTan

    if nominal:
        s = cfg.nominal_focal_scale
        f = 0.5 * (cfg.fx + cfg.fy) * s
        intr = Pinhole(f, f, (cfg.width - 1) / 2.0, (cfg.height - 1) / 2.0, cfg.width, cfg.height)
        return Camera(intr, RadTan(jnp.asarray(cfg.nominal_distortion, jnp.float32)))
    intr = Pinhole(cfg.fx, cfg.fy, cfg.cx, cfg.cy, cfg.width, cfg.height)
    if cfg.distortion_model == "radtan":
        dist = RadTan(jnp.asarray(cfg.distortion, jnp.float32))
    else:
        dist = RadialPolynomial(jnp.asarray(cfg.distortion, jnp.float32))
    return Camera(intr, dist)


def _frame_times(cfg: SimConfig, rng: np.random.Generator) -> np.ndarray:
    """Mid-exposure times (telemetry clock, s since start): jittered intervals in
    [frame_interval_min_s, frame_interval_max_s] with mean 1 / fps_mean (scaled Beta law)."""
    lo, hi = cfg.frame_interval_min_s, cfg.frame_interval_max_s
    m = (1.0 / cfg.fps_mean - lo) / (hi - lo)
    conc = 10.0
    a, b = m * conc, (1.0 - m) * conc
    t0 = cfg.t_offset_cam_to_imu + 0.05 + 0.05 * rng.uniform()  # camera clock stays >= 0
    n_max = int(cfg.duration_s * cfg.fps_mean * 1.5) + 10
    iv = lo + (hi - lo) * rng.beta(a, b, size=n_max)
    t = t0 + np.concatenate([[0.0], np.cumsum(iv)])
    half = 0.5 * cfg.exposure_s
    return t[t + half <= cfg.duration_s]


class Simulation:
    """One deterministic simulated flight (everything derived from ``cfg``, seeded by cfg.seed).

    Attributes:
        cfg: the configuration.
        trajectory: ground truth at 1 kHz (``Trajectory``).
        scene: terrain and sky (``Scene``), shared per process for the same scene fields.
        camera: true ``jvslam.models.Camera``; ``nominal_camera``: the one in camera_info.
        R_body_from_cam (3, 3), q_body_from_cam (4,), p_cam_in_body (3,) m: true extrinsics.
        t_frames: (F,) mid-exposure times of the frames, s on the telemetry time axis.
        gains: (F,) exposure gain of each frame.
    """

    def __init__(self, cfg: SimConfig | None = None) -> None:
        cfg = cfg or SimConfig()
        self.cfg = cfg
        self.trajectory: Trajectory = make_trajectory(cfg)
        self._scene: Scene | None = None
        self.camera = make_camera(cfg)
        self.nominal_camera = make_camera(cfg, nominal=True)
        R_mount = euler_to_rotmat_np(np.radians(np.asarray(cfg.mount_rpy_deg, np.float64)))
        self.R_body_from_cam = R_mount @ R_BODY_FROM_CAM_FORWARD
        self.q_body_from_cam = quat_from_rotmat_np(self.R_body_from_cam)
        self.p_cam_in_body = np.asarray(cfg.p_cam_in_body, np.float64)
        rng = np.random.default_rng([cfg.seed, 101])
        self.t_frames = _frame_times(cfg, rng)
        nf = self.t_frames.shape[0]
        per = rng.uniform(18.0, 45.0, size=2)
        ph = rng.uniform(0, 2 * math.pi, size=2)
        drift = 0.7 * np.sin(2 * math.pi * self.t_frames[:, None] / per + ph).sum(1) / 1.4
        self.gains = 1.0 + cfg.gain_drift * drift
        self.noise_offsets = rng.integers(0, 65536, size=nf)
        self._lock = threading.Lock()
        self._prep_lock = threading.Lock()
        self._prepared = False
        self._pool: ThreadPoolExecutor | None = None
        self._cv2_threads: int | None = None
        self._futures: dict[int, Future] = {}
        self._last = -10

    @property
    def scene(self) -> Scene:
        with self._lock:
            if self._scene is None:
                self._scene = make_scene(self.cfg)
            return self._scene

    # ------------------------------------------------------------------ camera poses / frames
    def camera_pose(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(p_cam_in_ned (..., 3) m, q_ned_from_cam (..., 4)) at telemetry times t (s).

        Position first, as everywhere in jvslam (``jvslam.models.camera_pose_in_ned`` returns
        ``(p_cam_in_ned, R_cam_from_ned)``; the renderer takes ``p_cam_in_ned, q_ned_from_cam``).
        """
        p, _, q = self.trajectory.state_at(t)
        q_nc = quat_multiply_np(q, np.broadcast_to(self.q_body_from_cam, q.shape))
        p_c = p + np.einsum("...ij,j->...i", quat_to_rotmat_np(q), self.p_cam_in_body)
        return p_c, q_nc

    def frame_pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Camera pose ``(p_cam_in_ned, q_ned_from_cam)`` at mid-exposure of frame i."""
        return self.camera_pose(self.t_frames[i])

    def _prepare(self) -> None:
        """Build the scene, the ray grid and the texture pyramids once, before the render
        threads need them (else each thread would compile the ray grid itself)."""
        if self._prepared:
            return
        with self._prep_lock:
            if not self._prepared:
                prepare_renderer(self.scene, self.camera, self.cfg.supersample)
                self._prepared = True

    def _exposure_poses(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Sub-frame camera poses (p (S, 3), q (S, 4)) of frame i's exposure (motion blur)."""
        cfg = self.cfg
        s = cfg.motion_blur_subframes
        off = (np.arange(s) / (s - 1) - 0.5) * cfg.exposure_s if s > 1 else np.zeros(1)
        return self.camera_pose(self.t_frames[i] + off)

    def _job(self, i: int) -> tuple[np.ndarray, np.ndarray, float, int]:
        """Frame i's exposure for a render worker (``_parallel``): the arguments of the
        ``render_exposure`` call in ``render(i)``: (p (S, 3), q (S, 4), gain, noise offset)."""
        p, q = self._exposure_poses(i)
        return p, q, float(self.gains[i]), int(self.noise_offsets[i])

    def render(self, i: int, with_noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Frame i as logged before JPEG: (rgb (H, W, 3) uint8, depth (H, W) float32 m, inf =
        sky) with motion blur, exposure gain and pixel noise (``with_noise=False``: the clean
        render, gain 1)."""
        self._prepare()
        cfg = self.cfg
        p, q = self._exposure_poses(i)
        pose = {"p_cam_in_ned": p, "q_ned_from_cam": q}  # by name (benchmarks swap renderers)
        if with_noise:
            return render_exposure(
                self.scene,
                self.camera,
                **pose,
                weights=None,
                gain=float(self.gains[i]),
                noise_sigma=cfg.pixel_noise,
                noise_offset=int(self.noise_offsets[i]),
                supersample=cfg.supersample,
            )
        return render_exposure(self.scene, self.camera, **pose, supersample=cfg.supersample)

    def _load(self, i: int) -> np.ndarray:
        """ImageStream loader: renders frame i; sequential access (i = previous + 1, as in
        write_mcap) prefetches the next ``_PREFETCH`` frames on a 2-thread pool (more than 2,
        so a render thread finds the next frame queued while the caller is still encoding)."""
        with self._lock:
            sequential = i == self._last + 1
            self._last = i
            fut = self._futures.pop(i, None)
            if sequential:
                if self._pool is None:
                    # the 2 render threads already use both cores: OpenCV's own worker
                    # threads inside cv2.remap would oversubscribe them (~15 % more CPU per
                    # frame); restored by close()
                    self._cv2_threads = cv2.getNumThreads()
                    cv2.setNumThreads(1)
                    self._pool = ThreadPoolExecutor(max_workers=2)
                n = self.t_frames.shape[0]
                for j in range(i + 1, min(i + 1 + _PREFETCH, n)):
                    if j not in self._futures:
                        self._futures[j] = self._pool.submit(lambda j=j: self.render(j)[0])
            for j in [k for k in self._futures if k < i or k > i + _PREFETCH]:
                self._futures.pop(j).cancel()
        if fut is not None:
            return fut.result()
        return self.render(i)[0]

    # ------------------------------------------------------------------ dataset
    def truth(self, extra: dict | None = None) -> dict:
        cfg = self.cfg
        d = {
            "t_offset_cam_to_imu": cfg.t_offset_cam_to_imu,
            "mount_rpy_deg": list(cfg.mount_rpy_deg),
            "mount_euler_convention": (
                "R_body_from_cam = Rz(yaw) Ry(pitch) Rx(roll) @ R_body_from_cam_forward, "
                "R_body_from_cam_forward = [[0,0,1],[1,0,0],[0,1,0]] (z_cam = x_body)"
            ),
            "R_body_from_cam": self.R_body_from_cam.tolist(),
            "q_body_from_cam": self.q_body_from_cam.tolist(),
            "p_cam_in_body": self.p_cam_in_body.tolist(),
            "intrinsics": {
                "fx": cfg.fx,
                "fy": cfg.fy,
                "cx": cfg.cx,
                "cy": cfg.cy,
                "width": cfg.width,
                "height": cfg.height,
            },
            "distortion_model": cfg.distortion_model,
            "distortion": list(cfg.distortion),
            "nominal_camera_info": "focal x nominal_focal_scale, principal point at the image "
            "centre, distortion = nominal_distortion (plumb_bob)",
            "gravity": 9.80665,
            "seed": cfg.seed,
            "telemetry_start_s": cfg.telemetry_start_s,
            "frame_time_reference": "mid-exposure",
        }
        if extra:
            d.update(extra)
        return d

    def dataset(self) -> Dataset:
        """All streams (telemetry clock) and the lazily rendered camera (camera clock)."""
        cfg = self.cfg
        tr = self.trajectory
        rng = np.random.default_rng([cfg.seed, 202])
        T0 = cfg.telemetry_start_s
        streams: dict[str, Stream] = {}

        # IMU
        accel, gyro, ba, bg = imu_samples(tr, cfg, rng)
        per = int(round(cfg.imu_rate_hz / cfg.imu_log_rate_hz))
        t_imu, a_log, g_log = log_imu(tr.t, accel, gyro, per, cfg.duration_s)
        streams["imu"] = Stream("imu", _ns(T0 + t_imu), {"accel": a_log, "gyro": g_log})
        step = max(1, int(round(cfg.imu_rate_hz / 10.0)))
        keep = tr.t <= cfg.duration_s
        idx = np.flatnonzero(keep)[::step]
        streams["gt_imu_bias"] = Stream(
            "gt_imu_bias", _ns(T0 + tr.t[idx]), {"accel_bias": ba[idx], "gyro_bias": bg[idx]}
        )

        def grid(rate: float) -> np.ndarray:
            n = int(math.floor(cfg.duration_s * rate + 1e-9)) + 1
            return np.arange(n) / rate

        # magnetometer
        t_mag = grid(cfg.mag_rate_hz)
        field, hard = mag_samples(tr, cfg, rng, t_mag)
        streams["mag"] = Stream("mag", _ns(T0 + t_mag), {"field": field})

        # geodesy (float64)
        ref = (
            math.radians(cfg.ref_lat_deg),
            math.radians(cfg.ref_lon_deg),
            cfg.ref_h_msl_m + cfg.geoid_sep_m,
        )

        def to_lla(p_ned: np.ndarray) -> np.ndarray:
            with jax.enable_x64(True):
                out = _ned_to_lla_jit(
                    jnp.asarray(p_ned, jnp.float64), jnp.asarray(ref, jnp.float64)
                )
                return np.asarray(out, np.float64)

        # barometer (true MSL height from exact geodesy)
        t_baro = grid(cfg.baro_rate_hz)
        p_b, _, _ = tr.state_at(t_baro)
        h_msl = to_lla(p_b)[:, 2] - cfg.geoid_sep_m
        pres, temp, weather = baro_samples(cfg, rng, t_baro, h_msl)
        streams["baro"] = Stream("baro", _ns(T0 + t_baro), {"pressure": pres, "temperature": temp})

        # GPS
        t_gps = grid(cfg.gps_rate_hz)
        p_meas, v_meas, gps_err, cov = gps_samples(tr, cfg, rng, t_gps)
        lla = to_lla(p_meas)
        ng = t_gps.shape[0]
        streams["gps"] = Stream(
            "gps",
            _ns(T0 + t_gps),
            {
                "lat": lla[:, 0],
                "lon": lla[:, 1],
                "h": lla[:, 2],
                "geoid_sep": np.full(ng, cfg.geoid_sep_m),
                "pos_cov": cov,
                "fix": np.zeros(ng, np.int64),
            },
        )
        streams["gps_vel"] = Stream("gps_vel", _ns(T0 + t_gps), {"v_ned": v_meas})
        streams["gps_time"] = Stream(
            "gps_time",
            _ns(T0 + t_gps),
            {"tow_s": np.round(cfg.gps_time_of_week_s + t_gps)},
        )

        # flight controller EKF
        t_fc = grid(cfg.fc_rate_hz)
        q_fc, p_fc, v_fc, _ = fc_samples(tr, cfg, rng, t_fc, t_gps, gps_err)
        streams["fc_attitude"] = Stream("fc_attitude", _ns(T0 + t_fc), {"q_ned_from_body": q_fc})
        streams["fc_position"] = Stream("fc_position", _ns(T0 + t_fc), {"p_ned": p_fc})
        streams["fc_velocity"] = Stream("fc_velocity", _ns(T0 + t_fc), {"v_ned": v_fc})

        # ground truth
        t_gt = grid(cfg.gt_rate_hz)
        p_gt, v_gt, q_gt = tr.state_at(t_gt)
        streams["gt_pose"] = Stream(
            "gt_pose", _ns(T0 + t_gt), {"p_ned": p_gt, "q_ned_from_body": q_gt}
        )
        streams["gt_velocity"] = Stream("gt_velocity", _ns(T0 + t_gt), {"v_ned": v_gt})

        # camera (camera clock)
        t_cam = T0 + self.t_frames - cfg.t_offset_cam_to_imu
        images = {
            "camera": ImageStream(
                _ns(t_cam), self._load, cfg.width, cfg.height, "rgb8", frame_id="camera_optical"
            )
        }
        nom = self.nominal_camera
        K = np.asarray(nom.intrinsics.K(), np.float64)
        camera_info = {
            "camera": CameraInfo(
                cfg.width,
                cfg.height,
                K,
                np.asarray(cfg.nominal_distortion, np.float64),
                "plumb_bob",
            )
        }
        truth = self.truth(
            {
                "imu_gyro_bias_initial": bg[0].tolist(),
                "imu_accel_bias_initial": ba[0].tolist(),
                "imu_noise": {
                    "gyro_noise_density": cfg.gyro_noise_density,
                    "accel_noise_density": cfg.accel_noise_density,
                    "gyro_bias_walk": cfg.gyro_bias_walk,
                    "accel_bias_walk": cfg.accel_bias_walk,
                    "imu_rate_hz": cfg.imu_rate_hz,
                    "imu_log_rate_hz": cfg.imu_log_rate_hz,
                    "log": "mean of the 1 kHz samples of each log interval, stamped at its centre",
                },
                "imu_stamp": IMU_STAMP,
                "mag_hard_iron_t": hard.tolist(),
                "mag_field_ned_t": list(cfg.mag_field_ned_t),
                "baro_qnh_pa": cfg.baro_qnh_pa,
                "baro_weather_offset_pa_first_last": [float(weather[0]), float(weather[-1])],
                "gps_time": "stream gps_time.tow_s: receiver time of week rounded to whole s",
                "reference_lla_deg": [cfg.ref_lat_deg, cfg.ref_lon_deg, ref[2]],
                "n_frames": int(self.t_frames.shape[0]),
                "frame_interval_mean_s": (
                    float(np.mean(np.diff(self.t_frames))) if len(self.t_frames) > 1 else None
                ),
            }
        )
        return Dataset(
            streams=streams,
            images=images,
            camera_info=camera_info,
            metadata={
                TRUTH_KEY: json.dumps(truth),
                CONFIG_KEY: cfg.to_json(),
                IMU_STAMP_KEY: IMU_STAMP,
            },
            reference_lla=ref,
            source="simulator",
        )

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        if self._cv2_threads is not None:
            cv2.setNumThreads(self._cv2_threads)
            self._cv2_threads = None


def simulate_flight(config: SimConfig | None = None) -> Dataset:
    """The simulated flight as a Dataset (frames render lazily on access; see ``Simulation``)."""
    return Simulation(config).dataset()


def frame_count(config: SimConfig | None = None) -> int:
    """Number of camera frames of the flight (cheap: no trajectory or rendering)."""
    cfg = config or SimConfig()
    return int(_frame_times(cfg, np.random.default_rng([cfg.seed, 101])).shape[0])


class _PooledFrames:
    """ImageStream loader of ``write_simulated_flight``'s process path: ``compressed(i)``
    gives the workers' JPEG bytes (``write_mcap`` copies them); ``__call__(i)`` the exact RGB
    render. A failed worker pool falls back to the thread path (same pixels)."""

    def __init__(self, sim: Simulation, pool) -> None:
        self.sim = sim
        self.pool = pool

    def compressed(self, i: int) -> tuple[str, bytes] | None:
        if self.pool is not None:
            from ._parallel import WorkerError

            try:
                return "jpeg", self.pool.jpeg(i)
            except WorkerError as e:
                log.warning("render processes failed, continuing with threads: %s", e)
                self.pool.close()
                self.pool = None
        return None  # write_mcap encodes __call__(i)

    def __call__(self, i: int) -> np.ndarray:
        return self.sim._load(i)


def _write_flight(
    config: SimConfig | None,
    path: str | Path,
    progress: bool = False,
    workers: str | None = None,
) -> tuple[Path, Dataset]:
    """``write_simulated_flight``, also returning the Dataset (its frames render lazily)."""
    from ..io._mcap import write_mcap
    from ._parallel import ProcessRenderer, choose_mode

    cfg = config or SimConfig()
    mode, why = choose_mode(cfg.duration_s, workers)
    pool = None
    if mode == "processes":
        try:  # first, so that the workers start up while the trajectory and scene are built
            pool = ProcessRenderer(cfg.to_json(), cfg.jpeg_quality)
        except Exception as e:  # noqa: BLE001  (restricted environments: no processes)
            why = f"cannot start render processes ({type(e).__name__}: {e})"
            mode = "threads"
    log.debug("write_simulated_flight: rendering on 2 %s (%s)", mode, why)
    sim: Simulation | None = None
    orig: ImageStream | None = None
    try:
        sim = Simulation(cfg)
        if pool is not None:
            pool.start(sim.scene, sim.t_frames.shape[0], sim._job)
        else:
            camera_rays(sim.camera)
        ds = sim.dataset()
        if pool is not None:
            orig = ds.images["camera"]
            ds.images["camera"] = ImageStream(
                orig.t_ns,
                _PooledFrames(sim, pool),
                orig.width,
                orig.height,
                orig.encoding,
                orig.topic,
                orig.frame_id,
            )
        out = write_mcap(
            ds,
            path,
            compression="zstd",
            image_format="jpeg",
            jpeg_quality=cfg.jpeg_quality,
            progress=progress,
        )
        if pool is not None:
            pool.close()
        return out, ds
    except BaseException:
        if pool is not None:
            pool.close(terminate=True)  # errors, Ctrl-C: do not render the queued jobs
        raise
    finally:
        if orig is not None:
            ds.images["camera"] = orig
        if sim is not None:
            sim.close()


def write_simulated_flight(
    config: SimConfig | None = None,
    path: str | Path = "flight.mcap",
    progress: bool = False,
    workers: str | None = None,
) -> Path:
    """Render every frame and write the flight to one MCAP (JPEG frames, zstd chunks).

    ``workers``: "processes" (2 spawned render processes), "threads" (2 render threads) or
    "auto" (processes for flights >= 10 s on >= 2 cores); default ``$JVSLAM_SIM_WORKERS`` or
    "auto". Both give the same file; processes are ~1.4 x faster on 2 cores (docs/simulator.md).
    """
    return _write_flight(config, path, progress, workers)[0]


def write_simulated_flight_dataset(
    config: SimConfig | None = None,
    path: str | Path = "flight.mcap",
    progress: bool = False,
    workers: str | None = None,
) -> tuple[Path, Dataset]:
    """:func:`write_simulated_flight`, also returning the :class:`jvslam.io.Dataset` written
    (its frames render lazily: for summaries without reading the file back)."""
    return _write_flight(config, path, progress, workers)
