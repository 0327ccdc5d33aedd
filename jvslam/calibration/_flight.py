"""Target-free camera-to-body calibration from a flight (docs/calibration.md).

1. Camera rotation per frame pair from the flow field through the lens model
   (``_camera_rotation``): ``phi_cam_k = Log(R_c(k-1)_from_c(k))`` with its covariance.
2. Body rotation over the same interval on the telemetry clock, from gyro samples or the
   flight controller's attitude (``_body_rotation``), at ``t = t_cam + t_offset_cam_to_imu``.
3. Model: ``phi_cam_k = R_cam_from_body (phi_body_k(t_offset) - b dt_k)``, exact for relative
   rotations (``R_c0_from_c1 = R_cb R_b0_from_b1 R_cb^T``).
4. Coarse search over offsets (vmapped; per candidate the best rotation in closed form,
   Kabsch), then one optimistix Levenberg-Marquardt problem over
   (t_offset, R_cam_from_body, gyro bias, focal scale), whitened by each pair's covariance,
   with robust (Cauchy) pair weights and the camera rotation linearised in the focal scale
   (forward-mode derivative through the pair fit); a few outer rounds re-weight, re-integrate
   the gyro with the new bias and re-fit the pairs at the new focal length.
5. Standard deviations from the Jacobian at the optimum; warnings where the motion does not
   determine a parameter.
"""

from __future__ import annotations

import time
import warnings as _warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ._file import Calibration, CalibrationError

ProgressFn = Callable[[str, int, int], None]

_AXES = ("x", "y", "z")


@dataclass
class CameraRotations:
    """Per frame pair camera rotations (all numpy, float64; P pairs).

    t0_cam, t1_cam: (P,) frame times of the pair, s since the time origin, camera clock.
    phi: (P, 3) ``Log(R_c0_from_c1)`` rad; cov: (P, 3, 3) rad^2; dphi_dscale: (P, 3) rad per
    unit focal scale (None when not computed: the focal refinement then re-fits); n_used: (P,)
    windows used; low_texture: (P,) bool; focal_scale: the scale they were computed at;
    frame_index: (P + 1,) frame indices; centers (N, 2),
    flow (P, N, 2), weight (P, N) the flow the fits used.
    """

    t0_cam: np.ndarray
    t1_cam: np.ndarray
    phi: np.ndarray
    cov: np.ndarray
    dphi_dscale: np.ndarray | None
    n_used: np.ndarray
    low_texture: np.ndarray
    focal_scale: float
    frame_index: np.ndarray
    centers: np.ndarray
    flow: np.ndarray
    weight: np.ndarray


@dataclass
class FlightCalibration:
    """Result of :func:`calibrate_flight` (SI, jvslam frames; see docs/calibration.md).

    Attributes:
        t_offset_cam_to_imu: s, ``t_imu = t_cam + t_offset_cam_to_imu``; ``t_offset_std``.
        R_cam_from_body: (3, 3); ``rotation_std``: (3,) rad about the camera axes.
        gyro_bias: (3,) rad/s body FRD (0 for attitude-only telemetry); ``gyro_bias_std``.
        focal_scale: refined / nominal focal length (1 if not refined); ``focal_scale_std``.
        camera: the camera (focal refined if asked), a ``jvslam.models.Camera``.
        body_source: "gyro" or "fc_attitude".
        coarse_offsets, coarse_scores: the coarse search (normalised residual per candidate).
        n_pairs, n_used, n_low_texture: frame pairs in all / used / flagged low-texture.
        rms_rad: RMS of the rotation residual of the used pairs (rad per pair).
        warnings: one line each.  solver: optimistix result message and steps.
        timings_s: seconds per stage.
        frame_step: the pairs are frames ``frame_step`` apart (``pair_interval_s``).
    """

    t_offset_cam_to_imu: float
    t_offset_std: float
    R_cam_from_body: np.ndarray
    rotation_std: np.ndarray
    gyro_bias: np.ndarray
    gyro_bias_std: np.ndarray
    focal_scale: float
    focal_scale_std: float
    camera: Any
    body_source: str
    coarse_offsets: np.ndarray
    coarse_scores: np.ndarray
    n_pairs: int
    n_used: int
    n_low_texture: int
    rms_rad: float
    warnings: list[str] = field(default_factory=list)
    solver: dict[str, Any] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    rotations: CameraRotations | None = None
    frame_step: int = 1

    def to_calibration(self, camera_name: str = "camera") -> Calibration:
        """The calibration file content (intrinsics, mount rotation, offset, stds)."""
        cam = self.camera
        cal = Calibration.from_camera(
            cam,
            R_cam_from_body=self.R_cam_from_body,
            t_offset_cam_to_imu=self.t_offset_cam_to_imu,
            camera_name=camera_name,
        )
        cal.std = {
            "t_offset_cam_to_imu": self.t_offset_std,
            "R_cam_from_body": np.asarray(self.rotation_std),
        }
        if self.focal_scale_std > 0:
            cal.std["fx"] = self.focal_scale_std * cal.fx / self.focal_scale
            cal.std["fy"] = self.focal_scale_std * cal.fy / self.focal_scale
        cal.info = {
            "method": "jvslam calibrate flight (flow rotation vs " + self.body_source + ")",
            "n_pairs_used": self.n_used,
            "rms_rad": self.rms_rad,
            "gyro_bias": list(np.asarray(self.gyro_bias, float)),
        }
        return cal

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary with the documented names (docs/calibration.md)."""
        c = self.to_calibration()
        return {
            "t_offset_cam_to_imu_s": self.t_offset_cam_to_imu,
            "t_offset_cam_to_imu_std_s": self.t_offset_std,
            "R_cam_from_body": np.asarray(self.R_cam_from_body).tolist(),
            "R_cam_from_body_std_rad": np.asarray(self.rotation_std).tolist(),
            "gyro_bias_rad_s": np.asarray(self.gyro_bias).tolist(),
            "gyro_bias_std_rad_s": np.asarray(self.gyro_bias_std).tolist(),
            "focal_scale": self.focal_scale,
            "focal_scale_std": self.focal_scale_std,
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            "fx_std": c.std.get("fx", 0.0), "fy_std": c.std.get("fy", 0.0),
            "cx_std": 0.0, "cy_std": 0.0,
            "distortion_model": c.distortion_model,
            "distortion": c.distortion.tolist(),
            "body_source": self.body_source,
            "n_pairs": self.n_pairs, "n_used": self.n_used, "n_low_texture": self.n_low_texture,
            "frame_step": self.frame_step,
            "rms_rad": self.rms_rad,
            "warnings": list(self.warnings),
            "solver": dict(self.solver),
            "timings_s": dict(self.timings_s),
        }  # fmt: skip


# ----------------------------------------------------------------------------- helpers
def _rotation_angle_deg(R: np.ndarray) -> float:
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle (deg) of ``R_a R_b^T``."""
    return _rotation_angle_deg(np.asarray(R_a) @ np.asarray(R_b).T)


def _load(dataset_or_path, topics=None):  # noqa: ANN001, ANN202
    from ..io import Dataset

    if isinstance(dataset_or_path, Dataset):
        return dataset_or_path
    from ..io import read_mcap

    p = Path(dataset_or_path)
    if not p.exists():
        raise CalibrationError(f"flight not found: {p}")
    return read_mcap(p, topics)


def _default_camera(ds, camera_key: str):  # noqa: ANN001, ANN202
    from ..models import Camera

    info = ds.camera_info.get(camera_key)
    if info is None:
        raise CalibrationError(
            f"{ds.source or 'dataset'}: no camera_info for {camera_key!r}; pass a camera "
            "(--camera CALIB.yaml)"
        )
    model = {"plumb_bob": "radtan", "equidistant": "fisheye", "radial": "radial",
             "none": "none"}.get(info.distortion_model, None)  # fmt: skip
    if model is None:
        raise CalibrationError(
            f"{ds.source}: camera_info distortion model {info.distortion_model!r} not supported"
        )
    return Camera.from_opencv(info.K, info.D, info.width, info.height, model)


def _body_samples(ds, source: str, t_ref_ns: int):  # noqa: ANN001, ANN202
    """(kind, t (N,) s since t_ref, w (N, 3) rad/s)."""
    from ._body_rotation import rates_from_attitude

    have_gyro = "imu" in ds.streams and len(ds.streams["imu"]) > 1
    have_att = "fc_attitude" in ds.streams and len(ds.streams["fc_attitude"]) > 1
    if source == "auto":
        source = "gyro" if have_gyro else "fc_attitude" if have_att else ""
    if source == "gyro":
        if not have_gyro:
            raise CalibrationError(f"{ds.source or 'dataset'}: no gyro samples (stream 'imu')")
        s = ds.streams["imu"]
        t = (s.t_ns - t_ref_ns) * 1e-9
        w = np.asarray(s["gyro"], np.float64)
    elif source in ("fc_attitude", "attitude"):
        if not have_att:
            raise CalibrationError(
                f"{ds.source or 'dataset'}: no attitude samples (stream 'fc_attitude')"
            )
        s = ds.streams["fc_attitude"]
        t, w = rates_from_attitude((s.t_ns - t_ref_ns) * 1e-9, s["q_ned_from_body"])
        source = "fc_attitude"
    else:
        raise CalibrationError(
            f"{ds.source or 'dataset'}: neither gyro ('imu') nor attitude ('fc_attitude') "
            "telemetry"
        )
    good = np.all(np.isfinite(w), axis=1)
    t, w = t[good], w[good]
    order = np.argsort(t, kind="stable")
    t, w = t[order], w[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    return source, t[keep], w[keep]


# ----------------------------------------------------------------------------- stage 1
CALIBRATION_GN_ITERS: tuple[int, ...] = (6, 6, 5, 4, 4, 4)
"""Flow LM iterations per window level (coarsest first) of the calibration's flow. The flow
module's default ends in (..., 2, 1): one LM step on the finest level leaves most windows
"failed" (last step > 1/4 px); 4 there doubles the usable windows (87 -> 197 of 256 per pair on
seed 1, 20-32 s) and cut the mount error on seed 1 (60 s, true lens) 0.32 -> 0.24 deg
(docs/calibration.md)."""


PAIR_INTERVAL_S: float = 0.25
"""Default time between the two frames of a pair (s). Pairs of frames ~0.25 s apart instead
of consecutive ones (55 ms on the simulator): the rotation per pair grows ~5x while the flow
error does not, the longer baseline separates rotation from translation (the free per-pair
translation direction absorbed the flow's far-field error), and there are ~5x fewer pairs to
compute. Seed 1 (tuning), 60 s, true lens: mount error 0.24 / 0.11 / 0.068 / 0.070 / 0.039
deg for frames 1 / 2 / 3 / 4 / 6 apart; held-out seeds in docs/calibration.md."""


def frame_step(t_frames: np.ndarray, pair_interval_s: float | None, min_pairs: int = 50) -> int:
    """Frame step k >= 1 for pairs ``pair_interval_s`` apart (median frame interval of
    ``t_frames``, s), at most what leaves ``min_pairs`` pairs; 1 for None / 0."""
    n = t_frames.shape[0]
    if not pair_interval_s or n < 3:
        return 1
    dt = float(np.median(np.diff(t_frames)))
    if not dt > 0:
        return 1
    k = max(1, int(round(pair_interval_s / dt)))
    return int(min(k, max(1, (n - 1) // min_pairs)))


def camera_rotations(
    images,  # noqa: ANN001 - jvslam.io.ImageStream
    camera,  # noqa: ANN001 - jvslam.models.Camera
    t_ref_ns: int,
    frame_index: np.ndarray,
    flow_levels: int = 5,
    focal_scale: float = 1.0,
    progress: ProgressFn | None = None,
    min_used_fraction: float = 0.25,
    gn_iters: tuple[int, ...] | None = None,
    focal_derivative: bool = True,
) -> CameraRotations:
    """Flow between consecutive frames of ``frame_index`` and the camera rotation per pair.

    ``gn_iters``: LM iterations per window level, coarsest first (default
    :data:`CALIBRATION_GN_ITERS`, the last ``flow_levels`` entries). ``focal_derivative``:
    also ``d phi / d focal_scale`` (only the focal refinement needs it; it makes the pair fits
    ~4x dearer), else ``dphi_dscale`` is None."""
    import jax
    import jax.numpy as jnp

    from ..flow import FlowConfig, hierarchical_flow_pyr

    its = tuple(CALIBRATION_GN_ITERS if gn_iters is None else gn_iters)
    cfg = FlowConfig(n_levels=flow_levels, gn_iters=(its[:1] * 6 + its)[-flow_levels:])
    n = len(frame_index)
    if n < 3:
        raise CalibrationError(f"need at least 3 camera frames, got {n}")
    flows, weights, centers = [], [], None
    pyr_prev = None
    init = jnp.zeros(3, jnp.float32)
    pyramid = _pyramid_fn(cfg.n_levels)
    from concurrent.futures import ThreadPoolExecutor

    def load(i: int):  # noqa: ANN202
        return images[int(i)]

    def collect(res) -> None:  # noqa: ANN001
        nonlocal centers
        fl, det, nc, med_r, q = jax.device_get(
            (res.flow, res.determinable, _not_converged(res), res.median_residual, res.quality)
        )
        ok = det & ~nc & (med_r < 3.0)
        flows.append(np.asarray(fl, np.float64))
        weights.append(np.where(ok, np.clip(np.asarray(q, np.float64), 0.05, 1.0), 0.0))
        if centers is None:
            centers = np.asarray(res.centers, np.float64)

    # one decoding thread: frames are read in order (a video decoder is not thread-safe:
    # two threads crashed libavcodec on the GoPro clip), overlapping the flow on the device
    with ThreadPoolExecutor(1) as pool:
        futs = [pool.submit(load, frame_index[j]) for j in range(min(4, n))]
        pending = None
        for j in range(n):
            img = futs[j].result()
            if j + 4 < n:
                futs.append(pool.submit(load, frame_index[j + 4]))
            futs[j] = None
            pyr = pyramid(jnp.asarray(img))
            if pyr_prev is not None:
                res = hierarchical_flow_pyr(pyr_prev, pyr, cfg, None, init)
                # the next pair starts from this pair's median flow, computed on the device
                # (no host round trip between pairs: the host decodes while the flow runs)
                init = _median_init(
                    res.flow, res.determinable & ~_not_converged(res) & (res.median_residual < 3.0)
                )
                if pending is not None:
                    collect(pending)
                pending = res
            pyr_prev = pyr
            if progress is not None:
                progress("flow", j + 1, n)
        collect(pending)
    flow = np.stack(flows)
    weight = np.stack(weights)
    t_cam = (images.t_ns[frame_index] - t_ref_ns) * 1e-9
    out = fit_pairs(camera, centers, flow, weight, focal_scale, progress, focal_derivative)
    n_win = weight.shape[1]
    low = out["n_used"] < min_used_fraction * n_win
    return CameraRotations(
        t_cam[:-1], t_cam[1:], out["phi"], out["cov"], out["dphi"], out["n_used"], low,
        float(focal_scale), np.asarray(frame_index), centers, flow, weight,
    )  # fmt: skip


def _not_converged(res):  # noqa: ANN001, ANN202
    """The flow windows whose last LM step was > ``gn_fail_step`` (``FlowResult.not_converged``
    where the flow has it, else ``failed``, which meant the same before)."""
    nc = getattr(res, "not_converged", None)
    return res.failed if nc is None else nc


_PYRAMIDS: dict = {}
_MEDIAN = None


def _pyramid_fn(n_levels: int):  # noqa: ANN202
    """Jitted ``build_pyramid`` (eagerly, op by op, it cost ~40 ms of each frame)."""
    if n_levels not in _PYRAMIDS:
        import jax

        from ..flow import build_pyramid

        _PYRAMIDS[n_levels] = jax.jit(lambda img: build_pyramid(img, n_levels))
    return _PYRAMIDS[n_levels]


def _median_init(flow, ok):  # noqa: ANN001, ANN202
    """(3,) float32 ``(median dx, median dy, 0)`` of the usable windows' flow (0 if none)."""
    global _MEDIAN
    if _MEDIAN is None:
        import jax
        import jax.numpy as jnp

        @jax.jit
        def med(flow, ok):  # noqa: ANN001, ANN202
            m = jnp.nanmedian(jnp.where(ok[:, None], flow, jnp.nan), axis=0)
            m = jnp.where(jnp.isfinite(m), m, 0.0)
            return jnp.concatenate([m, jnp.zeros(1)]).astype(jnp.float32)

        _MEDIAN = med
    return _MEDIAN(flow, ok)


_PAIR_CHUNK = 64


def _pair_fn(derivative: bool = True, prior: bool = False):  # noqa: ANN202
    import equinox as eqx
    import jax

    from ._camera_rotation import pair_rotation, pair_rotation_with_focal_derivative

    @eqx.filter_jit
    def fit(camera, centers, flow, weight, s, tp, tp_std):  # noqa: ANN001, ANN202
        def one(f, w, t):  # noqa: ANN001, ANN202
            t = t if prior else None
            if derivative:
                out, d = pair_rotation_with_focal_derivative(camera, centers, f, w, s, 8, t,
                                                             tp_std)  # fmt: skip
                return out["phi"], out["cov"], d, out["n_inliers"]
            out = pair_rotation(camera, centers, f, w, s, 8, t, tp_std)
            return out["phi"], out["cov"], out["n_inliers"]

        return jax.vmap(one)(flow, weight, tp)

    return fit


_FITS: dict = {}


def fit_pairs(
    camera,  # noqa: ANN001
    centers,  # noqa: ANN001
    flow,  # noqa: ANN001
    weight,  # noqa: ANN001
    focal_scale=1.0,  # noqa: ANN001
    progress=None,  # noqa: ANN001
    derivative: bool = True,
    t_prior: np.ndarray | None = None,
    t_prior_std: float = 0.05,
) -> dict:
    """Camera rotation of every pair (vmapped in chunks of 64, float64); ``dphi`` (the focal
    derivative) is None unless ``derivative``. ``t_prior``: (P, 3) translation direction per
    pair (camera frame; a zero row = none) with ``t_prior_std`` rad, or None (free)."""
    import jax
    import jax.numpy as jnp

    key = (derivative, t_prior is not None)
    if key not in _FITS:
        _FITS[key] = _pair_fn(*key)
    fit = _FITS[key]
    P = flow.shape[0]
    tpr = np.zeros((P, 3)) if t_prior is None else np.asarray(t_prior, np.float64)
    outs = []
    with jax.enable_x64(True):
        cam = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64) if eqx_is_array(x) else x,
                           camera)  # fmt: skip
        c = jnp.asarray(centers, jnp.float64)
        s = jnp.asarray(focal_scale, jnp.float64)
        sd = jnp.asarray(t_prior_std, jnp.float64)
        for k in range(0, P, _PAIR_CHUNK):
            fl = np.zeros((_PAIR_CHUNK,) + flow.shape[1:])
            wt = np.zeros((_PAIR_CHUNK,) + weight.shape[1:])
            tp = np.zeros((_PAIR_CHUNK, 3))
            m = min(_PAIR_CHUNK, P - k)
            fl[:m], wt[:m], tp[:m] = flow[k : k + m], weight[k : k + m], tpr[k : k + m]
            r = fit(cam, c, jnp.asarray(fl), jnp.asarray(wt), s, jnp.asarray(tp), sd)
            outs.append([np.asarray(x)[:m] for x in r])
            if progress is not None:
                progress("rotation", min(k + m, P), P)
    cat = [np.concatenate([o[i] for o in outs]) for i in range(len(outs[0]))]
    if derivative:
        phi, cov, d, nin = cat
    else:
        (phi, cov, nin), d = cat, None
    return {"phi": phi, "cov": cov, "dphi": d, "n_used": nin.astype(int)}


def eqx_is_array(x) -> bool:  # noqa: ANN001
    import jax

    return isinstance(x, jax.Array | np.ndarray) and np.issubdtype(np.asarray(x).dtype,
                                                                  np.floating)  # fmt: skip


# ----------------------------------------------------------------------------- stage 2-4
_COARSE = None


def _coarse_fn():  # noqa: ANN202
    """The jitted coarse search, built once per process (a jit inside ``coarse_search`` would
    recompile on every call: 10-15 s of each calibration)."""
    import jax
    import jax.numpy as jnp

    from ._body_rotation import covered, relative_rotation

    @jax.jit
    def run(rates, t0, t1, phi, wpair, offsets):  # noqa: ANN001, ANN202
        def one(d):  # noqa: ANN001, ANN202
            ok = covered(rates, t0 + d, t1 + d) & (wpair > 0)
            pb = relative_rotation(rates, t0 + d, t1 + d)
            w = jnp.where(ok, wpair, 0.0)
            M = jnp.einsum("k,ki,kj->ij", w, phi, pb)
            U, _, Vt = jnp.linalg.svd(M)
            sgn = jnp.sign(jnp.linalg.det(U @ Vt))
            R = U @ jnp.diag(jnp.array([1.0, 1.0, 1.0]).at[2].set(sgn)) @ Vt
            e = phi - pb @ R.T
            den = jnp.maximum(jnp.sum(w * jnp.sum(phi * phi, -1)), 1e-30)
            return jnp.sum(w * jnp.sum(e * e, -1)) / den, R, jnp.sum(ok)

        return jax.lax.map(one, offsets, batch_size=64)

    return run


def coarse_search(rates, t0, t1, phi, wpair, offsets):  # noqa: ANN001, ANN201
    """Normalised Kabsch residual per candidate offset (vmapped): ``(score (C,), R (C, 3, 3),
    n_covered (C,))``."""
    global _COARSE
    import jax
    import jax.numpy as jnp

    if _COARSE is None:
        _COARSE = _coarse_fn()
    with jax.enable_x64(True):
        return [np.asarray(x) for x in _COARSE(rates, jnp.asarray(t0), jnp.asarray(t1),
                                               jnp.asarray(phi), jnp.asarray(wpair),
                                               jnp.asarray(offsets))]  # fmt: skip


_PAIR_BUCKET = 256
_SAMPLE_BUCKET = 4096


def _bucket(n: int, q: int) -> int:
    """``n`` rounded up to a multiple of ``q`` (at least ``q``)."""
    return max(q, -(-int(n) // q) * q)


def _padded_rates(t: np.ndarray, w: np.ndarray, bias: np.ndarray):  # noqa: ANN202
    """``make_body_rates`` of the samples padded to a bucket length by repeating the last
    sample: zero-length segments after the end, so the attitude, the relative rotations and
    the covered span are unchanged, and the jitted stages compile once per bucket."""
    from ._body_rotation import make_body_rates

    n = t.shape[0]
    m = _bucket(n, _SAMPLE_BUCKET) - n
    t = np.concatenate([t, np.full(m, t[-1])])
    w = np.concatenate([w, np.repeat(w[-1:], m, axis=0)])
    return make_body_rates(t, w, bias)


def _spd(cov: np.ndarray) -> np.ndarray:
    """(P,) bool: each 3x3 covariance is finite, symmetric to rounding and positive definite.

    A pair fit with fewer usable windows than unknowns (5) has a singular information matrix,
    and its "covariance" (an inverse of that matrix) is arbitrary: indefinite, huge or NaN."""
    P = cov.shape[0]
    ok = np.all(np.isfinite(cov.reshape(P, -1)), axis=1)
    c = np.where(ok[:, None, None], cov, np.eye(3))
    sym = 0.5 * (c + np.swapaxes(c, 1, 2))
    ok &= np.all(np.abs(c - sym) <= 1e-6 * np.abs(sym).max(axis=(1, 2), keepdims=True) + 1e-300,
                 axis=(1, 2))  # fmt: skip
    ev = np.linalg.eigvalsh(sym)
    return ok & (ev[:, 0] > 1e-12 * np.maximum(ev[:, 2], 1e-300)) & (ev[:, 0] > 0)


def _whitening(
    cov: np.ndarray,
    dt: np.ndarray,
    sigma_body: float,
    sigma_model: float,
    use: np.ndarray,
    q_cam: np.ndarray | None = None,
) -> np.ndarray:
    """(P, 3, 3) L with L^T L = (cov + (sigma_body^2 dt + sigma_model^2) I + dt q_cam)^-1 for
    the pairs in ``use`` (whose covariances must pass :func:`_spd`); identity for the others
    (weight 0). ``q_cam``: (3, 3) rad^2/s body-rotation noise in the camera frame, or None.

    L = C^-1 with C C^T = S the Cholesky factor of S itself (S is SPD whenever cov is PSD), so
    no inverse of a possibly ill-conditioned S is factorised."""
    P = cov.shape[0]
    c = np.where(use[:, None, None], cov, 0.0)
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    S = c + (sigma_body**2 * dt + sigma_model**2)[:, None, None] * np.eye(3)
    if q_cam is not None:
        S = S + dt[:, None, None] * (0.5 * (q_cam + q_cam.T))[None]
    S = np.where(use[:, None, None], S, np.eye(3))
    C = np.linalg.cholesky(S)  # lower, C C^T = S
    L = np.linalg.solve(C, np.broadcast_to(np.eye(3), (P, 3, 3)))  # C^-1
    return L  # L^T L = C^-T C^-1 = S^-1


def _body_noise(
    e: np.ndarray,
    R_cb: np.ndarray,
    cov: np.ndarray,
    sigma_model: float,
    dt: np.ndarray,
    sel: np.ndarray,
    floor: float = 1e-4,
) -> np.ndarray:
    """(3, 3) rad^2/s body-frame rotation noise of the telemetry from the pair residuals
    ``e`` (P, 3) rad (camera frame) of the pairs in ``sel``: the mean of
    ``(R^T e e^T R - R^T (cov + sigma_model^2 I) R) / dt`` (a variance-component estimate: what
    the camera covariance does not explain), made positive definite with eigenvalues at least
    ``floor^2`` (rad/sqrt(s)). For attitude-only telemetry: the FC attitude error's random-walk
    part differs per body axis and is not known beforehand."""
    eb = e[sel] @ R_cb  # R^T e per pair
    cb = np.einsum("ji,kjl,lm->kim", R_cb, cov[sel] + sigma_model**2 * np.eye(3), R_cb)
    Q = np.mean((eb[:, :, None] * eb[:, None, :] - cb) / dt[sel, None, None], axis=0)
    ev, V = np.linalg.eigh(0.5 * (Q + Q.T))
    return (V * np.maximum(ev, floor**2)) @ V.T


def _clean_pairs(rot: CameraRotations, use: np.ndarray):  # noqa: ANN202
    """(phi, cov, dphi) with the pairs outside ``use`` set to 0 / identity, so that their
    arbitrary values (NaN for a textureless pair) cannot reach a weighted sum as 0 * NaN."""
    u = use[:, None]
    phi = np.where(u, np.nan_to_num(rot.phi), 0.0)
    if rot.dphi_dscale is None:
        dphi = np.zeros_like(phi)
    else:
        dphi = np.where(u, np.nan_to_num(rot.dphi_dscale), 0.0)
    cov = np.where(u[:, :, None], np.nan_to_num(rot.cov), np.eye(3))
    return phi, cov, dphi


def parameter_std(J: np.ndarray, scale2: float = 1.0, rcond: float = 1e-10) -> np.ndarray:
    """(n,) standard deviations ``sqrt(diag((J^T J)^+ scale2))`` of least-squares parameters,
    ``inf`` for a parameter that a null direction of ``J`` touches (not determined).

    The columns are first scaled to unit norm (the parameters have different units: s, rad,
    rad/s, 1), then ``J^T J`` is eigen-decomposed: eigenvalues below ``rcond`` times the largest
    are null directions (the motion does not determine them; an inverse there would be
    arbitrary, ``np.linalg.inv`` may return it or raise), the rest give the pseudo-inverse."""
    J = np.asarray(J, np.float64)
    n = J.shape[1]
    if not np.all(np.isfinite(J)):
        return np.full(n, np.inf)
    d = np.linalg.norm(J, axis=0)
    std = np.full(n, np.inf)
    live = d > 0
    if not live.any():
        return std
    Js = J[:, live] / d[live]
    ev, V = np.linalg.eigh(Js.T @ Js)
    good = ev > rcond * max(ev[-1], 1e-300)
    cov = (V[:, good] / ev[good]) @ V[:, good].T
    s = np.sqrt(np.clip(np.diag(cov), 0.0, None) * scale2) / d[live]
    # a parameter with a component > 1e-3 along a null direction is not determined
    touched = np.any(np.abs(V[:, ~good]) > 1e-3, axis=1) if (~good).any() else np.zeros(
        live.sum(), bool)  # fmt: skip
    std[live] = np.where(touched, np.inf, s)
    return std


def make_residual_fn(free: tuple[str, ...]):
    """Residual function ``f(theta, args) -> (P * 3,)`` of the refinement (see module doc).

    theta packs the free parameters in order: offset (1) if "offset", rotation increment
    (3) if "rotation", gyro bias (3) if "bias", focal scale (1) if "focal". args: dict with
    rates, t0, t1, phi, dphi, L (whitening), w (pair weights), dt, R0, offset0, bias0, s0.
    """
    import jax.numpy as jnp

    from ..models import so3_exp
    from ._body_rotation import relative_rotation

    def unpack(theta, args):  # noqa: ANN001, ANN202
        i = 0
        out = {}
        for name, n, default in (
            ("offset", 1, args["offset0"][None]),
            ("rotation", 3, jnp.zeros(3, theta.dtype)),
            ("bias", 3, args["bias0"]),
            ("focal", 1, args["s0"][None]),
        ):
            if name in free:
                out[name] = theta[i : i + n]
                i += n
            else:
                out[name] = default
        return out

    def residuals(theta, args):  # noqa: ANN001, ANN202
        p = unpack(theta, args)
        d = p["offset"][0]
        R = so3_exp(p["rotation"]) @ args["R0"]
        pb = relative_rotation(args["rates"], args["t0"] + d, args["t1"] + d)
        pb = pb - (p["bias"] - args["rates"].bias_ref)[None, :] * args["dt"][:, None]
        pc = args["phi"] + args["dphi"] * (p["focal"][0] - args["s_lin"])
        e = pc - pb @ R.T
        r = jnp.einsum("kij,kj->ki", args["L"], e) * jnp.sqrt(args["w"])[:, None]
        return r.reshape(-1)

    return residuals, unpack


_SOLVERS: dict = {}


def _solve(free: tuple[str, ...]):  # noqa: ANN202
    """The jitted optimistix Levenberg-Marquardt solve of the refinement (one per free set)."""
    if free not in _SOLVERS:
        import equinox as eqx
        import optimistix as optx

        residuals, _ = make_residual_fn(free)
        lm = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12)

        @eqx.filter_jit
        def solve(theta0, args):  # noqa: ANN001, ANN202
            return optx.least_squares(
                residuals, lm, theta0, args=args, max_steps=200, throw=False
            )

        _SOLVERS[free] = solve
    return _SOLVERS[free]


_JACS: dict = {}


def _jac_fn(free: tuple[str, ...], jac: bool = True):  # noqa: ANN202
    """Jitted ``(jacfwd(residuals), residuals)`` at theta, or (``jac=False``) the residuals
    alone; one per free set."""
    if (free, jac) not in _JACS:
        import equinox as eqx
        import jax

        residuals, _ = make_residual_fn(free)

        @eqx.filter_jit
        def jr(theta, args):  # noqa: ANN001, ANN202
            return jax.jacfwd(residuals)(theta, args), residuals(theta, args)

        _JACS[(free, jac)] = jr if jac else eqx.filter_jit(residuals)
    return _JACS[(free, jac)]


def calibrate_flight(
    dataset_or_path,  # noqa: ANN001 - Dataset | str | Path
    *,
    camera=None,  # noqa: ANN001 - jvslam.models.Camera | Calibration | None
    body: str = "auto",
    offset_range: tuple[float, float] = (-1.0, 1.0),
    offset_step: float = 0.002,
    refine_focal: bool = False,
    refine_bias: bool = True,
    window_s: tuple[float, float] | None = None,
    max_frames: int | None = None,
    pair_interval_s: float | None = PAIR_INTERVAL_S,
    flow_levels: int = 5,
    camera_key: str = "camera",
    topics=None,  # noqa: ANN001
    progress: ProgressFn | None = None,
    keep_rotations: bool = False,
) -> FlightCalibration:
    """Camera-telemetry time offset, camera mount rotation, gyro bias and (optionally) the
    focal length from a flight's video and gyro (or attitude) telemetry, without a target.

    Args:
        dataset_or_path: a ``jvslam.io.Dataset`` or a flight file (MCAP / bag).
        camera: starting camera (``jvslam.models.Camera`` or ``Calibration``); default the
            flight's camera_info. Its R_cam_from_body / offset are not used as priors.
        body: "auto" (gyro if logged, else the FC attitude), "gyro" or "fc_attitude".
        offset_range: candidate ``t_offset_cam_to_imu`` range (s) of the coarse search; an
            optimum within 2 steps of either end raises ``CalibrationError``.
        offset_step: coarse grid step (s).
        refine_focal: also refine one scale on fx, fy.
        refine_bias: estimate a constant gyro bias (ignored for attitude telemetry).
        window_s: (start, end) s of frames to use, relative to the first frame.
        max_frames: use at most this many consecutive frames (from the window start).
        pair_interval_s: frame pairs about this far apart (s): every k-th frame, k =
            round(pair_interval_s / median frame interval), at most what leaves 50 pairs;
            None or 0: consecutive frames. Default :data:`PAIR_INTERVAL_S`.
        flow_levels: window levels of the flow (5: 16x16 windows).
        progress: ``progress(stage, done, total)`` callback.
        keep_rotations: keep the per-pair camera rotations in the result.

    Raises ``CalibrationError`` (one line) on bad input: no frames, no gyro/attitude, no time
    overlap, an offset outside the search range, too little rotation.
    """


    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    ds = _load(dataset_or_path, topics)
    src = ds.source or "dataset"
    if camera_key not in ds.images or len(ds.images[camera_key]) == 0:
        raise CalibrationError(f"{src}: no camera frames (image stream {camera_key!r})")
    images = ds.images[camera_key]
    if camera is None:
        camera = _default_camera(ds, camera_key)
    elif isinstance(camera, Calibration):
        camera = camera.camera()
    if (camera.width, camera.height) != (images.width, images.height):
        raise CalibrationError(
            f"{src}: camera is {camera.width}x{camera.height} but frames are "
            f"{images.width}x{images.height}"
        )
    # time origin: the first telemetry sample of the body stream
    body_stream = "imu" if body in ("auto", "gyro") and "imu" in ds.streams else "fc_attitude"
    if body_stream not in ds.streams or len(ds.streams[body_stream]) < 2:
        body_stream = "fc_attitude" if body == "auto" else body_stream
    if body_stream not in ds.streams or len(ds.streams[body_stream]) < 2:
        raise CalibrationError(
            f"{src}: neither gyro ('imu') nor attitude ('fc_attitude') telemetry"
        )
    t_ref_ns = int(ds.streams[body_stream].t_ns[0])
    kind, tb, wb = _body_samples(ds, body, t_ref_ns)
    if tb.shape[0] < 4:
        raise CalibrationError(f"{src}: fewer than 4 usable {kind} samples")

    t_frames = (images.t_ns - t_ref_ns) * 1e-9
    idx = np.arange(len(images))
    if window_s is not None:
        rel = t_frames - t_frames[0]
        idx = idx[(rel >= window_s[0]) & (rel <= window_s[1])]
    if max_frames is not None:
        idx = idx[: int(max_frames)]
    if idx.shape[0] < 3:
        raise CalibrationError(f"{src}: need at least 3 camera frames, got {idx.shape[0]}")
    step = frame_step(t_frames[idx], pair_interval_s)
    idx = idx[::step]
    lo, hi = float(offset_range[0]), float(offset_range[1])
    if not hi > lo:
        raise CalibrationError(f"offset range must have max > min, got [{lo}, {hi}]")
    tf = t_frames[idx]
    if tf[-1] + hi < tb[0] or tf[0] + lo > tb[-1]:
        raise CalibrationError(
            f"{src}: no {kind} overlap: frames span [{tf[0]:.3f}, {tf[-1]:.3f}] s, {kind} "
            f"[{tb[0]:.3f}, {tb[-1]:.3f}] s on the telemetry clock (offsets "
            f"[{lo:+.3f}, {hi:+.3f}] s searched)"
        )
    timings["load"] = time.perf_counter() - t_start

    # ---- stage 1: camera rotations
    t1_ = time.perf_counter()
    rot = camera_rotations(images, camera, t_ref_ns, idx, flow_levels, 1.0, progress,
                           focal_derivative=refine_focal)  # fmt: skip
    timings["flow_and_pairs"] = time.perf_counter() - t1_
    res = calibrate_from_rotations(
        rot, tb, wb, kind, camera=camera, offset_range=offset_range, offset_step=offset_step,
        refine_focal=refine_focal, refine_bias=refine_bias, source=src,
        keep_rotations=keep_rotations,
    )  # fmt: skip
    timings.update(res.timings_s)
    timings["total"] = time.perf_counter() - t_start
    res.timings_s = timings
    res.frame_step = step
    return res


def calibrate_from_rotations(
    rot: CameraRotations,
    t_body: np.ndarray,
    w_body: np.ndarray,
    kind: str = "gyro",
    *,
    camera=None,  # noqa: ANN001
    offset_range: tuple[float, float] = (-1.0, 1.0),
    offset_step: float = 0.002,
    refine_focal: bool = False,
    refine_bias: bool = True,
    source: str = "dataset",
    keep_rotations: bool = False,
) -> FlightCalibration:
    """Stages 2-5 of :func:`calibrate_flight` on given per-pair camera rotations and body rate
    samples ``t_body`` (N,) s (same time origin as ``rot``), ``w_body`` (N, 3) rad/s; ``kind``
    "gyro" or "fc_attitude" (rates from :func:`rates_from_attitude`, no bias). ``rot`` is not
    modified (the focal refinement re-fits a copy; ``keep_rotations`` returns that copy)."""
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from ..models import so3_exp

    src = source
    # the focal refinement re-fits the pairs: work on a copy, the caller's ``rot`` (e.g. shared
    # by several calls) keeps its rotations and focal scale
    rot = replace(rot)
    tb, wb = np.asarray(t_body, np.float64), np.asarray(w_body, np.float64)
    lo, hi = float(offset_range[0]), float(offset_range[1])
    if not hi > lo:
        raise CalibrationError(f"offset range must have max > min, got [{lo}, {hi}]")
    if refine_focal and (rot.flow is None or camera is None):
        raise CalibrationError("refine_focal needs the flow and the camera of the pairs")
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    P = rot.phi.shape[0]
    if refine_focal and rot.dphi_dscale is None:
        # rotations fitted without the focal derivative: re-fit them with it
        r2 = fit_pairs(camera, rot.centers, rot.flow, rot.weight, rot.focal_scale)
        rot.phi, rot.cov, rot.dphi_dscale = r2["phi"], r2["cov"], r2["dphi"]
    use = ~rot.low_texture & np.all(np.isfinite(rot.phi), axis=1)
    if rot.dphi_dscale is not None:
        use &= np.all(np.isfinite(rot.dphi_dscale), axis=1)
    bad_cov = use & ~_spd(rot.cov)
    use &= ~bad_cov
    warn: list[str] = []
    if rot.low_texture.any():
        warn.append(
            f"{int(rot.low_texture.sum())} of {P} frame pairs have too little texture "
            "(fewer than 25 % usable flow windows) and were left out"
        )
    if bad_cov.any():
        warn.append(
            f"{int(bad_cov.sum())} of {P} frame pairs have a singular rotation covariance "
            "(the flow does not determine their rotation) and were left out"
        )
    phi_c, cov_c, dphi_c = _clean_pairs(rot, use)
    if use.sum() < 10:
        raise CalibrationError(
            f"{src}: only {int(use.sum())} usable frame pairs (low texture); need >= 10"
        )

    # ---- stage 2: coarse search
    t2_ = time.perf_counter()
    bias0 = np.zeros(3)
    rates = _padded_rates(tb, wb, bias0)
    dt_pair = rot.t1_cam - rot.t0_cam
    # the jitted stages see the pairs padded to a bucket (weight 0): one compilation serves
    # flights of similar length (and JAX's persistent cache serves the next run)
    Pp = _bucket(P, _PAIR_BUCKET)

    def pad(x: np.ndarray) -> np.ndarray:
        return np.concatenate([x, np.zeros((Pp - P,) + x.shape[1:], x.dtype)])

    sig_cam = np.sqrt(np.clip(np.trace(cov_c, axis1=1, axis2=2) / 3.0, 0.0, None))
    noise = np.median(sig_cam[use])
    sigma_body = 2e-4 if kind == "gyro" else 5e-4  # rad/sqrt(s) integrated rate noise
    wpair = np.where(use, 1.0 / (sig_cam**2 + noise**2 + sigma_body**2 * dt_pair), 0.0)
    mag = np.linalg.norm(phi_c, axis=1)
    if np.median(mag[use]) < 5.0 * noise:
        raise CalibrationError(
            f"{src}: too little rotation (median {np.median(mag[use]):.2e} rad per frame pair, "
            f"noise {noise:.1e} rad): pure translation or hover determines neither the time "
            "offset nor the mount rotation"
        )
    n_c = int(round((hi - lo) / offset_step)) + 1
    offsets = np.linspace(lo, hi, n_c)
    scores, Rs, ncov = coarse_search(rates, pad(rot.t0_cam), pad(rot.t1_cam), pad(phi_c),
                                     pad(wpair), offsets)  # fmt: skip
    scores = np.where(ncov >= max(10, 0.2 * use.sum()), scores, np.inf)
    if not np.isfinite(scores).any():
        raise CalibrationError(
            f"{src}: no {kind} overlap for any offset in [{lo:+.3f}, {hi:+.3f}] s"
        )
    kbest = int(np.argmin(scores))
    if scores[kbest] > 0.5:
        raise CalibrationError(
            f"{src}: no time offset in [{lo:+.3f}, {hi:+.3f}] s explains the camera rotation "
            f"(best normalised residual {scores[kbest]:.2f} at {offsets[kbest]:+.3f} s; < 0.01 "
            "is typical): the offset is outside the search range (widen it), or the video and "
            "the telemetry do not belong together"
        )
    if kbest <= 1 or kbest >= n_c - 2:
        raise CalibrationError(
            f"{src}: the best time offset ({offsets[kbest]:+.3f} s) is at the edge of the "
            f"search range [{lo:+.3f}, {hi:+.3f}] s: the offset is outside it (widen the "
            "range) or the motion does not determine it"
        )
    # parabolic refinement of the minimum
    y0, y1, y2 = scores[kbest - 1 : kbest + 2]
    den = y0 - 2 * y1 + y2
    frac = 0.5 * (y0 - y2) / den if den > 0 else 0.0
    offset0 = float(offsets[kbest] + np.clip(frac, -1, 1) * offset_step)
    R0 = np.asarray(Rs[kbest], np.float64)
    timings["coarse"] = time.perf_counter() - t2_
    # second-best separated minimum: ambiguity warning
    sep = np.abs(offsets - offsets[kbest]) > 0.1
    if sep.any() and np.isfinite(scores[sep]).any():
        second = float(np.min(scores[sep]))
        if second < 1.15 * scores[kbest]:
            warn.append(
                f"time offset ambiguous: another minimum within 15 % of the best "
                f"(score {second:.3g} vs {scores[kbest]:.3g}) more than 0.1 s away"
            )

    # ---- stage 3: refinement (one optimistix LM problem per outer round)
    t3_ = time.perf_counter()
    free = ["offset", "rotation"]
    if refine_bias and kind == "gyro":
        free.append("bias")
    if refine_focal:
        free.append("focal")
    free_t = tuple(free)
    residuals, unpack = make_residual_fn(free_t)
    offset_c, bias_c, s_c = offset0, bias0.copy(), 1.0
    Rc = R0
    robust_w = use.astype(np.float64)
    sol = None
    steps_total = 0
    sigma_model = noise
    # attitude-only: the body noise per body axis is estimated from the residuals after the
    # first round (its random-walk density dominates the camera noise 10-50x and differs per
    # axis, e.g. yaw; docs/calibration.md "Attitude-only telemetry (session 9)")
    q_body = None
    with jax.enable_x64(True):
        for rnd in range(4):
            rates = _padded_rates(tb, wb, bias_c)
            if q_body is None:
                L = _whitening(cov_c, dt_pair, sigma_body, sigma_model, use)
            else:
                L = _whitening(cov_c, dt_pair, 0.0, sigma_model, use, Rc @ q_body @ Rc.T)
            cov_ok = (rot.t0_cam + offset_c >= tb[0]) & (rot.t1_cam + offset_c <= tb[-1])
            w_eff = robust_w * cov_ok
            args = {
                "rates": rates, "t0": jnp.asarray(pad(rot.t0_cam)),
                "t1": jnp.asarray(pad(rot.t1_cam)), "phi": jnp.asarray(pad(phi_c)),
                "dphi": jnp.asarray(pad(dphi_c)), "L": jnp.asarray(pad(L)),
                "w": jnp.asarray(pad(w_eff)), "dt": jnp.asarray(pad(dt_pair)),
                "R0": jnp.asarray(Rc), "offset0": jnp.asarray(offset_c),
                "bias0": jnp.asarray(bias_c), "s0": jnp.asarray(s_c),
                "s_lin": jnp.asarray(rot.focal_scale),
            }  # fmt: skip
            theta0 = [np.array([offset_c])]
            theta0.append(np.zeros(3))
            if "bias" in free_t:
                theta0.append(bias_c)
            if "focal" in free_t:
                theta0.append(np.array([s_c]))
            theta0 = jnp.asarray(np.concatenate(theta0))
            sol = _solve(free_t)(theta0, args)  # throw=False: the result code is checked
            steps_total += int(sol.stats["num_steps"])
            if sol.result != optx.RESULTS.successful:
                msg = optx.RESULTS[sol.result]
                if sol.result in (optx.RESULTS.max_steps_reached,
                                  optx.RESULTS.nonlinear_max_steps_reached):  # fmt: skip
                    warn.append(f"refinement round {rnd}: {msg}")
                else:
                    raise CalibrationError(f"{src}: refinement failed: {msg}")
            p = unpack(sol.value, args)
            offset_c = float(p["offset"][0])
            Rc = np.asarray(so3_exp(p["rotation"])) @ Rc
            bias_new = np.asarray(p["bias"], np.float64)
            s_new = float(p["focal"][0])
            # robust pair weights (Cauchy on the whitened pair residual norm)
            r = np.asarray(_jac_fn(free_t, jac=False)(sol.value, args))[: 3 * P].reshape(P, 3)
            rn = np.linalg.norm(r, axis=1) / np.sqrt(np.maximum(w_eff, 1e-300))
            med = np.median(rn[w_eff > 0]) if (w_eff > 0).any() else 1.0
            c = 2.385 * 1.4826 * med / 0.83  # median of a 3-dof chi norm ~ 1.54 sigma
            robust_w = use / (1.0 + (rn / max(c, 1e-12)) ** 2)
            bias_c = bias_new
            if kind != "gyro":
                from ._body_rotation import relative_rotation

                pb_ = np.asarray(relative_rotation(rates, jnp.asarray(rot.t0_cam + offset_c),
                                                   jnp.asarray(rot.t1_cam + offset_c)))  # fmt: skip
                e_ = phi_c + dphi_c * (s_new - rot.focal_scale) - pb_ @ Rc.T
                # pairs within twice the Cauchy scale (the gross outliers left out)
                sel = (w_eff > 0) & (rn < 2.0 * max(c, 1e-12))
                if sel.sum() >= 10:
                    q_body = _body_noise(e_, Rc, cov_c, sigma_model, dt_pair, sel)
            if "focal" in free_t and abs(s_new - rot.focal_scale) > 2e-3:
                rot2 = fit_pairs(camera, rot.centers, rot.flow, rot.weight, s_new)
                rot.phi, rot.cov, rot.dphi_dscale = rot2["phi"], rot2["cov"], rot2["dphi"]
                rot.focal_scale = s_new
                # a pair whose refit is degenerate leaves (its robust weight follows `use`)
                use &= np.all(np.isfinite(rot.phi), axis=1) & _spd(rot.cov)
                robust_w = robust_w * use
                phi_c, cov_c, dphi_c = _clean_pairs(rot, use)
            s_c = s_new
        # ---- stage 4: standard deviations at the optimum (last round's problem)
        theta = sol.value
        J, r = _jac_fn(free_t)(theta, args)
        J, r = np.asarray(J), np.asarray(r)
    timings["refine"] = time.perf_counter() - t3_
    n_res = int(3 * np.sum(np.asarray(args["w"]) > 1e-3))
    dof = max(n_res - theta.shape[0], 1)
    chi2 = float(r @ r) / dof
    std = parameter_std(J, max(chi2, 1.0))
    i = 0
    t_std = float(std[0])
    i = 1
    rot_std = std[i : i + 3]
    i += 3
    if "bias" in free_t:
        b_std = std[i : i + 3]
        i += 3
    else:
        b_std = np.zeros(3)
    s_std = float(std[i]) if "focal" in free_t else 0.0

    # residual RMS in rad (unwhitened)
    with jax.enable_x64(True):
        from ._body_rotation import relative_rotation

        pb = np.asarray(relative_rotation(rates, jnp.asarray(rot.t0_cam + offset_c),
                                          jnp.asarray(rot.t1_cam + offset_c)))  # fmt: skip
    pb = pb - (bias_c - np.asarray(rates.bias_ref))[None] * dt_pair[:, None]
    e = phi_c + dphi_c * (s_c - rot.focal_scale) - pb @ Rc.T
    w_used = np.asarray(args["w"])[:P]
    used = w_used > 0.5 * np.max(w_used)
    rms = float(np.sqrt(np.mean(np.sum(e[used] ** 2, 1)))) if used.any() else float("nan")

    # ---- warnings: what the motion does not determine
    if not np.isfinite(t_std):
        warn.append("time offset not determined: the flight needs angular acceleration")
    elif t_std > 5e-4:
        warn.append(
            f"time offset poorly determined (std {t_std * 1e3:.2f} ms): the flight needs "
            "more angular acceleration"
        )
    pbw = pb[used]
    ev, evec = np.linalg.eigh(pbw.T @ pbw / max(len(pbw), 1))
    for k in range(3):
        if not np.isfinite(rot_std[k]):
            warn.append(
                f"mount rotation about camera axis {_AXES[k]} not determined (the motion has "
                "no rotation that separates it)"
            )
        elif rot_std[k] > np.radians(0.1):
            warn.append(
                f"mount rotation about camera axis {_AXES[k]} poorly determined "
                f"(std {np.degrees(rot_std[k]):.2f} deg)"
            )
    if kind != "gyro":
        warn.append(
            "attitude-only telemetry: the mount rotation is relative to the flight controller's "
            "attitude estimate, whose slowly varying error (its mean over the flight: 0.3-3.7 "
            "deg on the simulator's 60 s flights) enters it one to one and is not in its std"
        )
    if ev[0] < 1e-3 * ev[2]:
        ax = evec[:, 0]
        warn.append(
            "too little rotation about body axis "
            f"[{ax[0]:+.2f}, {ax[1]:+.2f}, {ax[2]:+.2f}] (rms rotation per pair "
            f"{np.sqrt(max(ev[0], 0)):.1e} vs {np.sqrt(ev[2]):.1e} rad): the mount rotation "
            "about it is not determined"
        )
    if "bias" in free_t and not np.all(np.isfinite(b_std)):
        warn.append(
            "gyro bias not determined about body axes "
            + ", ".join(_AXES[k] for k in range(3) if not np.isfinite(b_std[k]))
        )
    if "focal" in free_t and not np.isfinite(s_std):
        warn.append("focal length not determined")
    elif "focal" in free_t and s_std > 0.005:
        warn.append(f"focal length poorly determined (std {100 * s_std:.2f} %)")
    edge = min(offset_c - lo, hi - offset_c)
    if edge < 5 * offset_step:
        warn.append(f"time offset {offset_c:+.4f} s is near the edge of the search range")

    if refine_focal:
        from ._camera_rotation import scaled_camera

        cam_out = scaled_camera(camera, s_c)
    else:
        cam_out = camera
    for w_ in warn:
        _warnings.warn(w_, stacklevel=2)
    timings["estimate"] = time.perf_counter() - t_start
    return FlightCalibration(
        t_offset_cam_to_imu=offset_c,
        t_offset_std=t_std,
        R_cam_from_body=Rc,
        rotation_std=np.asarray(rot_std),
        gyro_bias=bias_c if kind == "gyro" else np.zeros(3),
        gyro_bias_std=np.asarray(b_std),
        focal_scale=s_c,
        focal_scale_std=s_std,
        camera=cam_out,
        body_source=kind,
        coarse_offsets=offsets,
        coarse_scores=scores,
        n_pairs=P,
        n_used=int(used.sum()),
        n_low_texture=int(rot.low_texture.sum()),
        rms_rad=rms,
        warnings=warn,
        solver={"result": optx.RESULTS[sol.result], "steps": steps_total, "rounds": 4,
                "chi2_per_dof": chi2, "free": list(free_t),
                **({} if q_body is None else {"body_noise_rad_per_sqrt_s":
                                              np.sqrt(np.diag(q_body)).tolist()})},  # fmt: skip
        timings_s=timings,
        rotations=rot if keep_rotations else None,
    )


def so3_log_np(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (numpy)."""
    import jax

    from ..models import so3_log

    with jax.enable_x64(True):
        return np.asarray(so3_log(np.asarray(R, np.float64)))
