"""The EKF-SLAM as a tunable model ``(values, flight) -> StepOutputs`` (docs/tuning.md).

:class:`SlamModel` replays :func:`jvslam.filters.slam_step` -- the very step ``jvslam run``
compiles, not a copy -- over a prepared :class:`SlamFlight` (the INS inputs, every frame and
its host corner candidates, the initial belief, the camera) with remat chunks
(:func:`jvslam.tune.scan_checkpointed`), so the losses, parameter sets, optimiser and batching
of the INS tuner serve it unchanged.

What is differentiated (the semantics of the gradient):

- traced values: the 13 INS noise levels (IMU, GPS, attitude, baro: through propagation, the
  telemetry updates and the initial covariance), the pixel noise ``sigma_pixel`` (the visual
  update's R, the search covariances, a new landmark's initial covariance), the camera mount
  ``R_cam_from_body`` (every projection and its Jacobian) and the camera time offset
  ``t_offset_cam_to_imu`` (the IMU intervals and aiding ages, as :class:`InsModel`);
- held: every discrete decision of a step -- which landmarks are searched (top-k), the matched
  pixels (the host matcher's output is data: ``stop_gradient``), match acceptance (ZNCC and
  Mahalanobis gates), the 1-point RANSAC hypothesis and its inliers, the update bucket,
  landmark births (cells, pixels), deletions, departures and re-entries, reparametrisation --
  is evaluated at the current values in the same pass and has zero derivative; the gradient is
  that of the piecewise-smooth replay with these decisions held (exact where no decision sits
  on its threshold; finite differences with steps that change no decision agree, tested).
  Decisions are re-taken at every evaluation, so an optimiser step that moves a decision
  sees the new one at the next iteration (no separate record / replay pass needed);
- not differentiated: the frames and corner candidates (data).

The innovation log-likelihood of a step is the telemetry update's plus the accepted visual
updates' (``slam_step``'s ``log_likelihood`` output). Because the visual updates' inlier set
depends on the values (a small ``sigma_pixel`` gates more matches away), the NLL over accepted
measurements is not a likelihood of fixed data for the visual part: use ``ate`` (ground truth)
to tune ``sigma_pixel`` and the mount, ``nll`` for the telemetry noises (docs/tuning.md).
"""

from __future__ import annotations

import math
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jvslam.tune._model import (
    InsFlight,
    InsModel,
    StepOutputs,
    _inputs_at_offset,
    ins_initial_cov,
    scan_checkpointed,
)
from jvslam.tune._params import _INS_NAMES, noise_from_values, slam_noise_names

Array = jax.Array

__all__ = ["SlamFlight", "SlamModel", "prepare_slam_flight"]


class SlamFlight(NamedTuple):
    """One flight prepared for tuning the EKF-SLAM (arrays, step axis first).

    Attributes:
        ins: the telemetry part as an :class:`InsFlight` (the SLAM's INS inputs -- only the
            sensors the configuration uses --, step times, ground truth, weight).
        frames: (S, H, W, 3) uint8 RGB frames.
        corners: (S, C, 2) corner candidates (px); corner_valid: (S, C) bool.
        x0: (r,) initial robot mean (SLAM robot layout); P0_rest: (r, r) initial robot
            covariance minus the part that follows the GPS noise levels
            (:func:`ins_initial_cov`, added back at the traced values).
        camera: :class:`jvslam.models.Camera` (the lens); R_cam_from_body: (3, 3);
            p_cam_in_body: (3,) m.
    """

    ins: InsFlight
    frames: Array
    corners: Array
    corner_valid: Array
    x0: Array
    P0_rest: Array
    camera: object
    R_cam_from_body: Array
    p_cam_in_body: Array

    @property
    def weight(self) -> Array:
        return self.ins.weight


def _embed(P23: Array, r: int) -> Array:
    return jnp.zeros((r, r), P23.dtype).at[:23, :23].set(P23)


class SlamModel(eqx.Module):
    """:func:`jvslam.filters.slam_step` over a :class:`SlamFlight` (module docstring).

    Attributes:
        config: the :class:`jvslam.filters.SlamConfig` (static: capacities, gates, switches;
            its ``ins_*`` and ``pixel_sigma`` values are the defaults of values not given).
        chunk: steps per rematerialised chunk (reverse mode keeps one chunk's residuals:
            ~5-20 MB per step at 50-100 slots).
    """

    config: object = eqx.field(static=True)
    chunk: int = eqx.field(static=True, default=32)
    #: ``make_objective``'s "auto" differentiates this model in forward mode (a few
    #: parameters through thousands of small operations per step: 3.7x faster than reverse
    #: mode for 4 noise levels, 3x faster to compile; docs/tuning.md)
    gradient_mode: ClassVar[str] = "forward"
    #: the flights of a batch are replayed one after the other (``lax.map``), not vmapped:
    #: the host matcher runs unbatched (a vmapped batch of SLAM replays in forward mode hung
    #: XLA:CPU's runtime with every thread idle, jax 0.10.2) and memory is one flight's
    map_flights: ClassVar[bool] = True

    @property
    def param_names(self) -> tuple[str, ...]:
        """Every INS noise level and calibration value the configuration reads, plus
        ``sigma_pixel``. With ``fc_attitude_error_state`` (the default) the FC attitude's
        white noise is ``fc_att_white_sigma`` (static), so ``sigma_attitude`` is not read."""
        return slam_noise_names(self.config) + (
            "t_offset_cam_to_imu", "R_cam_from_body", "sigma_pixel",
        )  # fmt: skip

    def __call__(self, values: dict[str, Array], flight: SlamFlight) -> StepOutputs:
        return self.replay(values, flight)

    def replay(self, values: dict[str, Array], flight: SlamFlight, decisions: bool = False):
        """The scan; ``decisions`` also returns a (S, 8) int32 fingerprint of each step's
        discrete decisions (searched, matched, inlier, new, deleted, departed, re-entered
        counts, and a slot-weighted checksum of the inlier and matched sets): two replays
        with equal fingerprints took the same decisions (for finite-difference checks)."""
        from jvslam.filters import Gaussian
        from jvslam.filters._slam import (
            SlamStepInputs,
            _Static,
            initial_slam_state,
            slam_step,
        )

        cfg = self.config
        dtype = flight.x0.dtype
        logs = {}
        for k in _INS_NAMES:  # values not given: the configuration's ins_* fields
            v = values.get(k)
            logs[k] = (
                jnp.log(v).astype(dtype)
                if v is not None
                else jnp.asarray(math.log(float(getattr(cfg, f"ins_{k}"))), dtype)
            )
        noise = noise_from_values(logs, cfg.ins_gate_scale)
        inputs = flight.ins.inputs
        if "t_offset_cam_to_imu" in values:
            inputs = _inputs_at_offset(flight.ins, values["t_offset_cam_to_imu"])
        r = flight.x0.shape[0]
        P0 = flight.P0_rest + _embed(ins_initial_cov(noise, dtype), r)
        if cfg.ground_plane_state:  # the plane's row follows the (traced) altitude's
            from jvslam.filters._slam import ground_block_from_altitude, slam_layout

            P0 = ground_block_from_altitude(P0, slam_layout(cfg)["ground"].start, cfg)
        H, W = flight.frames.shape[1:3]
        state0 = initial_slam_state(Gaussian(flight.x0, P0), cfg, (H, W))
        R_cb = values.get("R_cam_from_body", flight.R_cam_from_body).astype(dtype)
        px = values.get("sigma_pixel")
        geo = _Static(
            flight.camera, R_cb, flight.p_cam_in_body.astype(dtype),
            None if px is None else px.astype(dtype),
        )  # fmt: skip

        def step(state, xs):
            ins_row, frame, corners, cvalid = xs
            state, out = slam_step(
                cfg, noise, geo, state, SlamStepInputs(ins_row, frame, corners, cvalid)
            )
            ll = jnp.where(ins_row.step_valid, out["log_likelihood"], 0.0)
            xr = out["robot_mean"]
            ys = (ll, xr[0:3], out["pose_cov"][0:3, 0:3], xr[3:7])
            if decisions:
                w = jnp.arange(1, out["lm_inlier"].shape[0] + 1, dtype=jnp.int32)
                counts = [out[k].astype(jnp.int32) for k in (
                    "n_searched", "n_matched", "n_inliers", "n_new", "n_deleted",
                    "n_to_persistent", "n_reobserved",
                )]  # fmt: skip
                check = jnp.sum(w * out["lm_inlier"]) + 1000 * jnp.sum(w * out["lm_matched"])
                ys = ys + (jnp.stack(counts + [check.astype(jnp.int32)]),)
            return state, ys

        xs = (inputs, flight.frames, flight.corners, flight.corner_valid)
        _, ys = scan_checkpointed(step, state0, xs, self.chunk)
        out = StepOutputs(*ys[:4], inputs.step_valid)
        return (out, ys[4]) if decisions else out

    def ground_truth(self, values: dict[str, Array], flight: SlamFlight):
        """As :meth:`InsModel.ground_truth` (the telemetry part carries the ground truth)."""
        return InsModel().ground_truth(values, flight.ins)


def prepare_slam_flight(
    ds,
    calibration,
    config,
    *,
    window_s: tuple[float, float] | None = None,
    settle_s: float = 5.0,
) -> SlamFlight:
    """A :class:`SlamFlight` from a dataset: replay steps at the calibration's time offset
    (optionally only frames within ``window_s`` = (start, stop) s after the first IMU sample:
    set ``config.initial_agl_m`` for a window that starts in the air), the INS inputs of the
    sensors ``config`` uses, every frame decoded (``S * H * W * 3`` bytes: ~0.5 GB per 30 s at
    640x480 and 18 fps), host corner candidates, the SLAM's initial belief at ``config``'s noise
    levels, and ground truth at the frame times (:func:`prepare_ins_flight`).

    ``calibration``: a :class:`jvslam.filters.CameraCalibration`.
    """
    from jvslam.filters import ins_inputs, prepare_ins_measurements
    from jvslam.filters._slam import (
        N_CORNERS,
        _robot_only_measurements,
        detect_corners,
        slam_initial_belief,
    )
    from jvslam.io import build_replay_steps, load_frames
    from jvslam.tune._data import prepare_ins_flight

    src = getattr(ds, "source", "dataset")
    if not ds.images:
        raise ValueError(f"{src}: no camera stream; the EKF-SLAM needs frames")
    if "imu" not in ds.streams or len(ds.streams["imu"]) == 0:
        raise ValueError(f"{src}: no IMU stream (the EKF-SLAM propagates with the IMU)")
    window_ns = None
    if window_s is not None:
        a, b = (float(w) for w in window_s)
        if not b > a:
            raise ValueError(f"window_s={window_s}: stop must be after start")
        t0 = int(np.asarray(ds.streams["imu"].t_ns)[0])
        window_ns = (t0 + int(round(a * 1e9)), t0 + int(round(b * 1e9)))
    steps = build_replay_steps(
        ds, t_offset_cam_to_imu=float(calibration.t_offset_cam_to_imu), window_ns=window_ns
    )
    if len(steps) < 2:
        raise ValueError(f"{src}: only {len(steps)} frames in the window {window_s}")
    ins = prepare_ins_flight(ds, steps=steps, settle_s=settle_s)
    ref = ds.reference_lla if ds.reference_lla is not None else (0.0, 0.0, 0.0)
    meas = prepare_ins_measurements(steps, ref)
    meas_used = _robot_only_measurements(meas, config)
    with jax.enable_x64(True):
        noise0 = jax.tree.map(
            lambda a: jnp.asarray(a, jnp.float64) if eqx.is_inexact_array(a) else a,
            config.ins_noise(),
        )
        inputs = jax.tree.map(np.asarray, ins_inputs(steps, meas_used, jnp.float64))
        b0 = slam_initial_belief(steps, meas_used, noise0, config)
        r = int(b0.mean.shape[0])
        P_rest = np.asarray(b0.cov, np.float64) - np.asarray(
            _embed(ins_initial_cov(noise0, jnp.float64), r)
        )
        x0 = np.asarray(b0.mean, np.float64)
        cam = jax.tree.map(
            lambda a: np.asarray(a, np.float64) if eqx.is_inexact_array(a) else a,
            calibration.camera(),
        )
    frames = np.asarray(load_frames(ds, steps))
    if frames.shape[1:] != (calibration.height, calibration.width, 3):
        raise ValueError(
            f"{src}: frames are {frames.shape[1:]}, the calibration says "
            f"({calibration.height}, {calibration.width}, 3)"
        )
    corners, cvalid = detect_corners(frames, N_CORNERS)
    cvalid = np.asarray(cvalid) & np.asarray(steps.step_valid)[:, None]
    return SlamFlight(
        ins=ins._replace(inputs=inputs),
        frames=frames,
        corners=np.asarray(corners, np.float64),
        corner_valid=cvalid,
        x0=x0,
        P0_rest=P_rest,
        camera=cam,
        R_cam_from_body=np.asarray(calibration.R_cam_from_body, np.float64),
        p_cam_in_body=np.asarray(calibration.p_cam_in_body, np.float64),
    )
