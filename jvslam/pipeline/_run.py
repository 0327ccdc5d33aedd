"""A whole SLAM run over a flight file: calibration, filter, references, scores, outputs.

:func:`run_flight` is what ``jvslam run`` and ``jvslam demo`` call. It

1. reads the flight (MCAP / ROS 2, or an already loaded :class:`jvslam.io.Dataset`);
2. resolves the camera calibration: a calibration YAML (``jvslam calibrate``), ``"truth"``
   (a simulated file's recorded calibration, for ablations), or None: the file's camera_info
   plus the time offset and mount rotation estimated by :mod:`jvslam.calibration`;
3. where a magnetometer is fused (no FC attitude fused, :func:`jvslam.filters.mag_in_use`),
   calibrates its field and hard-iron offset on the flight (:func:`magnetometer_for_run`);
   builds the fixed-shape replay at the calibrated clock offset and runs
   :func:`jvslam.filters.run_slam` chunk by chunk (frames decoded per chunk: memory bounded);
4. runs the INS-only filter on the same replay and takes the GPS fixes and the flight
   controller's attitude as they are, as references;
5. scores all of them against ground truth where the file has it (simulator files, EuRoC)
   through :mod:`jvslam.eval`: ATE without alignment and after SE(3) alignment, RPE, attitude
   error, NEES with its 95 % band;
6. writes ``trajectory.tum``, ``slam.mcap`` (Foxglove), ``summary.json``, ``frames.csv`` and
   ``diagnostics.npz`` (per frame), and plots.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from jvslam.pipeline._truth import (
    PoseTrack,
    fc_attitude_track,
    gps_track,
    ground_truth,
    interpolate_track,
    quat_angle_deg,
)

__all__ = ["run_flight", "resolve_calibration", "magnetometer_for_run", "score_run", "RunError"]


class RunError(Exception):
    """A user-facing problem with the inputs of a run (one line, names the file)."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- calibration
def resolve_calibration(ds, spec: str | Path | None, log: Callable[[str], None] = _log):
    """The :class:`jvslam.filters.CameraCalibration` for ``ds`` and a word on where it came from.

    ``spec``: a calibration YAML path, ``"truth"`` (simulated files only), or None (estimate the
    clock offset and mount rotation from the flight with :mod:`jvslam.calibration`).
    """
    from jvslam.filters import CameraCalibration

    if spec is not None and not isinstance(spec, str | Path):  # an object: convert it
        return _calibration_from_file(spec, ds), f"given ({type(spec).__name__})"
    if spec is not None and str(spec) == "truth":
        if "jvslam.sim.truth" not in ds.metadata:
            raise RunError(
                f"{ds.source}: --calibration truth needs a jvslam-simulated file (no "
                "'jvslam.sim.truth' metadata); give a calibration YAML instead"
            )
        return CameraCalibration.from_dataset_truth(ds), "truth (simulator metadata)"
    if spec is not None:
        path = Path(spec)
        if not path.exists():
            raise RunError(f"{path}: no such calibration file")
        try:
            from jvslam.calibration import read_calibration
        except ImportError as e:  # pragma: no cover - calibration package absent
            raise RunError(f"reading {path} needs jvslam.calibration ({e})") from e
        cal = read_calibration(path)
        return _calibration_from_file(cal, ds), f"file {path}"
    try:
        from jvslam.calibration import calibrate_flight
    except ImportError as e:
        raise RunError(
            f"{ds.source}: no --calibration given and jvslam.calibration is not available ({e}); "
            "run 'jvslam calibrate flight' first and pass --calibration CALIB.yaml"
        ) from e
    euroc = (getattr(ds, "metadata", None) or {}).get("jvslam.euroc.extrinsics")
    if euroc is not None and "camera" in ds.camera_info:
        # EuRoC: the dataset's own camera-IMU calibration (sensor.yaml T_BS); the camera and
        # the IMU are hardware-synchronised, so the clock offset is 0
        ext = json.loads(euroc)
        cal = CameraCalibration.from_camera_info(
            ds.camera_info["camera"],
            np.asarray(ext["R_cam_from_body"], np.float64),
            np.asarray(ext["p_cam_in_body"], np.float64),
            0.0,
        )
        return cal, "EuRoC sensor.yaml (T_BS, synchronised clocks)"
    log("no --calibration: estimating the camera-telemetry offset and mount rotation ...")
    t = time.perf_counter()
    try:
        fc = calibrate_flight(ds)
    except ValueError as e:  # CalibrationError and the solvers' own value errors
        raise RunError(
            f"the calibration from the flight failed: {e}. Give one with --calibration "
            "CALIB.yaml ('jvslam calibrate flight' with other options, or your own file)"
        ) from e
    log(f"  calibration from the flight in {time.perf_counter() - t:.1f} s")
    return _calibration_from_file(fc, ds), "estimated from the flight (jvslam.calibration)"


def _calibration_from_file(cal: Any, ds) -> Any:
    """The filter's CameraCalibration from a :class:`jvslam.calibration.Calibration` (a YAML
    file) or a :class:`jvslam.calibration.FlightCalibration` (estimated from the flight).

    A file without a mount rotation or clock offset gets the flight's camera_info defaults
    (forward camera, no offset), with a warning on stderr; a flight calibration keeps the
    file's camera_info intrinsics unless it refined the focal length.
    """
    from jvslam.calibration import Calibration, FlightCalibration
    from jvslam.filters import CameraCalibration

    if isinstance(cal, CameraCalibration):
        return cal
    if isinstance(cal, FlightCalibration):
        cam_info = _camera_info(ds)
        base = CameraCalibration.from_camera_info(cam_info)
        s = float(cal.focal_scale)
        return dataclasses.replace(
            base,
            fx=base.fx * s,
            fy=base.fy * s,
            R_cam_from_body=np.asarray(cal.R_cam_from_body, float),
            t_offset_cam_to_imu=float(cal.t_offset_cam_to_imu),
        )
    if isinstance(cal, Calibration):
        missing = [k for k in ("R_cam_from_body", "t_offset_cam_to_imu") if getattr(cal, k) is None]
        if missing:
            _log(
                f"warning: calibration file has no {' / '.join(missing)}; using a forward "
                "camera and no clock offset for those (run 'jvslam calibrate flight')"
            )
        K = np.asarray(cal.K, float)
        kw = {}
        if cal.R_cam_from_body is not None:
            kw["R_cam_from_body"] = np.asarray(cal.R_cam_from_body, float)
        if cal.p_cam_in_body is not None:
            kw["p_cam_in_body"] = np.asarray(cal.p_cam_in_body, float)
        cam = ds.images.get("camera") if ds.images else None
        if cam is not None and (cam.width, cam.height) != (int(cal.width), int(cal.height)):
            raise RunError(
                f"{ds.source}: frames are {cam.width}x{cam.height} but the calibration is for "
                f"{cal.width}x{cal.height}"
            )
        return CameraCalibration(
            width=int(cal.width),
            height=int(cal.height),
            fx=float(K[0, 0]),
            fy=float(K[1, 1]),
            cx=float(K[0, 2]),
            cy=float(K[1, 2]),
            distortion_model=str(cal.distortion_model),
            distortion=tuple(np.asarray(cal.distortion, float).tolist()),
            t_offset_cam_to_imu=float(cal.t_offset_cam_to_imu or 0.0),
            **kw,
        )
    raise RunError(f"{ds.source}: cannot use a calibration of type {type(cal).__name__}")


def magnetometer_for_run(
    ds, steps, meas, cfg, log: Callable[[str], None] = _log
) -> tuple[Any, dict]:
    """The magnetometer calibration ``run_slam`` fuses (or None) and a summary entry.

    Only where :func:`jvslam.filters.mag_wanted` says it is to be fused (``use_mag``, a
    ``mag`` stream, no FC attitude fused unless ``mag_with_attitude``). The attitude
    reference of the fit (:func:`jvslam.calibration.calibrate_magnetometer`): with GPS and
    IMU, the INS solution without FC attitude and magnetometer (:func:`ins_reference`) after
    its first 30 s (its yaw comes from the GPS velocity and the accelerometer; on simulated
    flights it calibrates the declination to 0.1 deg, the FC attitude only to its own ~1.3
    deg yaw error: experiments/bench_mag.py); otherwise the FC attitude stream. A fit that
    fails or sees less than 120 deg of headings is not used, with a warning.
    """
    from jvslam.filters import mag_wanted

    if not cfg.use_mag or "mag" not in ds.streams:
        return None, {"used": False, "reason": "no magnetometer" if cfg.use_mag else "use_mag off"}
    if not mag_wanted(cfg, meas):
        why = "FC attitude fused (it contains the FC's own magnetometer; set mag_with_attitude)"
        if not np.any(meas.mag_valid):
            why = "no valid magnetometer sample"
        return None, {"used": False, "reason": why}
    from jvslam.calibration import CalibrationError, calibrate_magnetometer

    t0 = time.perf_counter()
    try:
        has_imu = bool(np.any(np.asarray(steps.imu_mask)))
        if has_imu and np.any(meas.gps_valid) and np.any(meas.gps_vel_valid):
            ins, _ = ins_reference(steps, meas, cfg.replace(use_attitude=False, use_mag=False))
            t_ns = steps.info.t0_ns + np.round(np.asarray(steps.t) * 1e9).astype(np.int64)
            ok = np.asarray(steps.step_valid)
            fit = calibrate_magnetometer(
                ds, (t_ns[ok], np.asarray(ins.mean)[ok, 3:7]), skip_s=30.0,
                source="INS (GPS, IMU, baro) without FC attitude",
            )
        else:
            fit = calibrate_magnetometer(ds)
    except CalibrationError as e:
        log(f"warning: magnetometer not used: its calibration failed ({e})")
        return None, {"used": False, "reason": f"calibration failed: {e}"}
    entry = {"used": True, **fit.to_dict(), "calibration_s": time.perf_counter() - t0}
    if fit.heading_span_deg < 120.0:
        log(
            f"warning: magnetometer not used: the flight covered {fit.heading_span_deg:.0f} deg "
            "of headings, too few to separate the field from the hard-iron offset"
        )
        return None, entry | {"used": False, "reason": "heading span below 120 deg"}
    log(
        f"  magnetometer calibrated against the {fit.source}: {fit.strength_ut:.1f} uT, "
        f"declination {fit.declination_deg:+.1f} deg, inclination {fit.inclination_deg:.1f} "
        f"deg, hard iron {np.round(fit.hard_iron_ut, 1).tolist()} uT, residual "
        f"{fit.residual_rms_ut:.2f} uT RMS"
    )
    return fit.calibration(), entry


def ins_reference(steps, meas, cfg, magnetometer=None):
    """The INS-only comparison run: the SLAM's robot model and the telemetry it fuses (the
    same ``use_*`` switches, ``ins_*`` noise levels and magnetometer; the FC attitude as white
    noise, the INS having no attitude-error state), no camera. Returns ``(InsOutput, the
    updaters' names)``."""
    from jvslam.filters import INS_UPDATERS, MagnetometerUpdater, initial_ins_belief, run_ins
    from jvslam.filters._slam import _initial_without_attitude, _robot_only_measurements

    use = {"gps": cfg.use_gps, "gps_vel": cfg.use_gps_vel, "attitude": cfg.use_attitude,
           "baro": cfg.use_baro}
    ups = tuple(u for u in INS_UPDATERS if use[u.name])
    mag = magnetometer if cfg.use_mag else None
    if mag is not None:
        ups = ups + (MagnetometerUpdater(mag),)
    m = _robot_only_measurements(meas, cfg.replace(use_mag=mag is not None))
    noise = cfg.ins_noise()
    b0 = initial_ins_belief(m, noise, baro_bias_from_fix=cfg.baro_bias_from_fix)
    if not cfg.use_attitude or not np.any(m.attitude_valid):
        b0 = _initial_without_attitude(b0, steps, m, cfg, mag)
    return run_ins(steps, m, noise, b0, updaters=ups), tuple(u.name for u in ups)


def _camera_info(ds):
    info = (getattr(ds, "camera_info", None) or {}).get("camera")
    if info is None:
        raise RunError(
            f"{ds.source}: no camera_info for the camera; give --calibration CALIB.yaml "
            "(jvslam calibrate camera) with the intrinsics"
        )
    return info


def _online_calibration(out, calib, cfg, valid) -> dict[str, Any]:
    """The SLAM's online calibration at the last frame: the mount correction ``d`` (deg, body
    side) with its std and the refined ``R_cam_from_body Exp(d)``
    (``SlamConfig.mount_error_state``), the focal scale with its std and the refined fx, fy
    (``focal_error_state``)."""
    res: dict[str, Any] = {}
    if not np.any(valid):
        return res
    k = int(np.flatnonzero(valid)[-1])
    if cfg.mount_error_state:
        from scipy.spatial.transform import Rotation

        d = np.asarray(out.mount_error[k], float)
        sd = np.asarray(out.mount_error_std[k], float)
        if np.all(np.isfinite(d)) and np.all(np.isfinite(sd)):
            R = np.asarray(calib.R_cam_from_body) @ Rotation.from_rotvec(d).as_matrix()
            res["mount_correction_deg"] = np.degrees(d).tolist()
            res["mount_correction_std_deg"] = np.degrees(sd).tolist()
            res["R_cam_from_body_refined"] = R.tolist()
    if cfg.focal_error_state:
        f, sf = float(out.focal_scale[k]), float(out.focal_scale_std[k])
        if np.isfinite(f) and np.isfinite(sf):
            res["focal_scale"], res["focal_scale_std"] = f, sf
            res["fx_refined"], res["fy_refined"] = float(calib.fx) * f, float(calib.fy) * f
    if cfg.focal_error_state and cfg.k1_error_state:
        dk, sk = float(out.k1_correction[k]), float(out.k1_correction_std[k])
        if np.isfinite(dk) and np.isfinite(sk) and len(calib.distortion) > 0:
            res["k1_correction"], res["k1_correction_std"] = dk, sk
            res["distortion_refined"] = [float(calib.distortion[0]) + dk] + [
                float(v) for v in calib.distortion[1:]
            ]
    return res


# --------------------------------------------------------------------------- scoring
def _rms(a: np.ndarray) -> float:
    a = np.asarray(a, float)
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else float("nan")


def _ate(t_ns, p_est, gt: PoseTrack, q_est=None) -> dict:
    """ATE (no alignment and SE(3)-aligned), RPE over 50 m and attitude error against ground
    truth, through :mod:`jvslam.eval` (numbers equal to evo's; ground truth interpolated at the
    estimate's stamps)."""
    from jvslam import eval as jev

    t = np.asarray(t_ns, np.int64)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1)) if q_est is None else np.asarray(q_est, float)
    est = jev.Trajectory((t - gt.t_ns[0]) * 1e-9, np.asarray(p_est, float), q, name="estimate")
    ref = jev.Trajectory((gt.t_ns - gt.t_ns[0]) * 1e-9, gt.p_ned, gt.q, name="ground truth")
    res: dict[str, Any] = {}
    for align in ("none", "se3"):
        r = jev.evaluate(est, ref, align=align, sync="interpolate", rpe_delta=50.0, rpe_unit="m")
        res[f"ate_{align}"] = r["ate_m"]
        if align == "se3" and r.get("rpe"):
            res["rpe_50m_trans_m"] = r["rpe"]["trans_m"]
            if q_est is not None:
                res["rpe_50m_rot_deg"] = r["rpe"]["rot_deg"]
    return res


def _attitude_rmse(t_ns, q_est, gt: PoseTrack) -> float:
    """RMS of the attitude error angle (deg) against interpolated ground truth (jvslam.eval)."""
    from jvslam import eval as jev

    t = np.asarray(t_ns, np.int64)
    est = jev.Trajectory((t - gt.t_ns[0]) * 1e-9, np.zeros((len(t), 3)), q_est, name="estimate")
    ref = jev.Trajectory((gt.t_ns - gt.t_ns[0]) * 1e-9, gt.p_ned, gt.q, name="ground truth")
    r = jev.evaluate(est, ref, align="none", sync="interpolate", rpe_delta=None)
    return float(r["attitude_deg"]["angle"]["rmse"])


def score_run(ds, t_ns: np.ndarray, tracks: dict[str, dict], settle_s: float = 0.0) -> dict:
    """Scores of each estimate in ``tracks`` (name -> {t_ns, p, q, cov?}) against ds's truth."""
    gt = ground_truth(ds)
    if gt is None:
        return {}
    out: dict[str, Any] = {}
    t0 = int(np.min(t_ns)) + int(settle_s * 1e9)
    for name, tr in tracks.items():
        tt = np.asarray(tr["t_ns"], np.int64)
        keep = tt >= t0
        p = None if tr.get("p") is None else np.asarray(tr["p"])[keep]
        q = None if tr.get("q") is None else np.asarray(tr["q"])[keep]
        res: dict[str, Any] = {}
        if p is not None:
            res.update(_ate(tt[keep], p, gt, q))
        if q is not None:
            res["attitude_rmse_deg"] = _attitude_rmse(tt[keep], q, gt)
        out[name] = res
    return out


# --------------------------------------------------------------------------- the run
def run_flight(
    flight,
    *,
    calibration: str | Path | None = None,
    config=None,
    out_dir: str | Path | None = None,
    compare: bool = True,
    foxglove: bool = True,
    foxglove_images: bool = True,
    plots: bool = True,
    settle_s: float = 5.0,
    progress: bool = True,
    log: Callable[[str], None] = _log,
) -> dict:
    """Run EKF-SLAM over a flight and write its outputs; returns the summary (also written as
    ``out_dir/summary.json``). See the module docstring for the steps and files.

    Args:
        flight: path of an MCAP / ROS 2 bag, or a loaded :class:`jvslam.io.Dataset`.
        calibration: YAML path, ``"truth"`` or None (estimated from the flight).
        config: :class:`jvslam.filters.SlamConfig`, a TOML path, or None (defaults).
        out_dir: where to write; None writes nothing.
        compare: also run the INS-only filter and score GPS alone / the flight controller.
        settle_s: seconds at the start left out of the scores (initial convergence).
    """
    from jvslam.filters import describe_ins_status, prepare_ins_measurements

    try:
        from jvslam.filters import SlamConfig, resolve_motion_model, run_slam
    except ImportError as e:  # pragma: no cover - a build without the SLAM filter
        raise RunError(f"this jvslam build has no EKF-SLAM filter ({e})") from e
    from jvslam.io import Dataset, build_replay_steps, load_frames, read_mcap

    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    if isinstance(flight, Dataset):
        ds = flight
    else:
        path = Path(flight)
        if not path.exists():
            raise RunError(f"{path}: no such file or folder")
        t = time.perf_counter()
        ds = read_mcap(path)
        timings["read_s"] = time.perf_counter() - t
    if not ds.images:
        raise RunError(f"{ds.source}: no camera stream; EKF-SLAM needs frames")
    if config is None:
        cfg = SlamConfig()
    elif isinstance(config, str | Path):
        p = Path(config)
        if not p.exists():
            raise RunError(f"{p}: no such config file")
        cfg = SlamConfig.from_toml(p)
    else:
        cfg = config
    if "imu" not in ds.streams and cfg.motion_model == "inertial":
        raise RunError(
            f"{ds.source}: no IMU stream for motion_model = 'inertial'; use 'constant_velocity' "
            "or 'auto' (the default picks it for flights without an IMU)"
        )
    calib, calib_source = resolve_calibration(ds, calibration, log)
    steps = build_replay_steps(
        ds, t_offset_cam_to_imu=float(calib.t_offset_cam_to_imu), require_imu=False
    )
    try:
        cfg = resolve_motion_model(cfg, steps)
    except ValueError as e:
        raise RunError(f"{ds.source}: {e}") from e
    has_imu = cfg.motion_model == "inertial"
    ref = ds.reference_lla if ds.reference_lla is not None else (0.0, 0.0, 0.0)
    meas = prepare_ins_measurements(steps, ref)
    gps_aided = bool(np.any(meas.gps_valid))
    mode = "gps-aided" if gps_aided else "visual-inertial"
    if not has_imu:
        mode = ("gps-aided" if gps_aided else "visual") + ", no IMU"
    t = time.perf_counter()
    mag_cal, mag_entry = magnetometer_for_run(ds, steps, meas, cfg, log)
    if mag_entry.get("used"):
        timings["magnetometer_s"] = time.perf_counter() - t
    log(
        f"{ds.source}: {len(steps)} frames, {mode}, {cfg.motion_model.replace('_', '-')} robot, "
        f"calibration {calib_source}; map {cfg.map_capacity} EKF slots / "
        f"{cfg.persistent_capacity} persistent landmarks"
    )

    bar = None
    if progress and sys.stderr.isatty():
        from tqdm.auto import tqdm

        bar = tqdm(total=len(steps), desc="slam", file=sys.stderr, dynamic_ncols=True, leave=False)

    def on_progress(done: int, total: int) -> None:
        if bar is not None:
            bar.n = done
            bar.refresh()

    _LOAD = _dev_load()
    t = time.perf_counter()
    out = (
        _LOAD["out"]
        if _LOAD
        else run_slam(
            steps,
            lambda idx: load_frames(ds, steps.slice(int(idx[0]), int(idx[-1]) + 1)),
            meas,
            calib,
            cfg,
            progress=on_progress,
            magnetometer=mag_cal,
        )
    )
    timings["slam_s"] = time.perf_counter() - t
    if bar is not None:
        bar.close()
    t_ns = steps.info.t0_ns + np.round(np.asarray(steps.t) * 1e9).astype(np.int64)
    valid = np.asarray(steps.step_valid)

    tracks: dict[str, dict] = {
        "slam": {
            "t_ns": t_ns[valid],
            "p": np.asarray(out.robot_mean)[valid, 0:3],
            "q": np.asarray(out.robot_mean)[valid, 3:7],
        }
    }
    ins = None
    if compare and has_imu:  # the INS-only reference needs the IMU
        t = time.perf_counter()
        ins, ins_names = (_LOAD["ins"], None) if _LOAD else ins_reference(steps, meas, cfg, mag_cal)
        timings["ins_s"] = time.perf_counter() - t
        tracks["ins"] = {
            "t_ns": t_ns[valid],
            "p": np.asarray(ins.mean)[valid, 0:3],
            "q": np.asarray(ins.mean)[valid, 3:7],
        }
    if compare:
        g = gps_track(ds)
        if g is not None and gps_aided:
            tracks["gps"] = {"t_ns": g.t_ns, "p": g.p_ned, "q": None}
        a = fc_attitude_track(ds)
        if a is not None:
            tracks["flight_controller"] = {"t_ns": a.t_ns, "p": None, "q": a.q}
    if os.environ.get("JVSLAM_RUN_DUMP"):
        import pickle

        with open(os.environ["JVSLAM_RUN_DUMP"], "wb") as fh:
            pickle.dump({"out": out, "ins": ins}, fh)
    t = time.perf_counter()
    scores = score_run(ds, t_ns[valid], tracks, settle_s=settle_s)
    consistency = _consistency(ds, t_ns, valid, out, settle_s)
    nees_series = {k: v.pop("_series") for k, v in consistency.items() if "_series" in v}
    timings["score_s"] = time.perf_counter() - t

    counts = {k: int(np.sum(np.asarray(getattr(out, k)))) for k in _COUNT_FIELDS if hasattr(out, k)}
    n_active = np.asarray(out.n_active) if hasattr(out, "n_active") else None
    summary: dict[str, Any] = {
        "flight": str(ds.source),
        "frames": int(np.sum(valid)),
        "mode": mode,
        "motion_model": cfg.motion_model,
        "calibration": {
            "source": calib_source,
            "t_offset_cam_to_imu_s": float(calib.t_offset_cam_to_imu),
            "R_cam_from_body": np.asarray(calib.R_cam_from_body).tolist(),
            **_online_calibration(out, calib, cfg, valid),
        },
        "magnetometer": mag_entry,
        "config": cfg.to_dict(),
        "metrics": scores,
        "ratios": _ratios(scores),
        "consistency": consistency,
        "map": {
            "active_median": None if n_active is None else float(np.median(n_active[valid])),
            "active_max": None if n_active is None else int(np.max(n_active[valid])),
            **counts,
        },
        "status": _status_counts(out, valid),
        "timings": {**timings, **_slam_timings(out)},
    }
    n_low = summary["status"].get("low_altitude", 0)
    if n_low > 0.5 * max(summary["frames"], 1):
        log(
            f"warning: vision paused on {n_low} of {summary['frames']} frames: the camera was "
            f"estimated less than min_vision_agl_m = {cfg.min_vision_agl_m:g} m above the ground "
            "plane (set initial_agl_m when the log starts in the air, min_vision_agl_m = 0 for "
            "indoor flights)"
        )
    cal = summary["calibration"]
    if "mount_correction_deg" in cal:
        pairs = zip(cal["mount_correction_deg"], cal["mount_correction_std_deg"], strict=True)
        log(
            "  online mount correction (roll, pitch, yaw; body side): "
            + ", ".join(f"{a:+.2f} +- {b:.2f}" for a, b in pairs)
            + " deg"
        )
    if "focal_scale" in cal:
        k1 = ""
        if "k1_correction" in cal:
            k1 = f", k1 correction {cal['k1_correction']:+.4f} +- {cal['k1_correction_std']:.4f}"
        log(
            f"  online focal scale {cal['focal_scale']:.4f} +- {cal['focal_scale_std']:.4f} "
            f"(fx {cal['fx_refined']:.1f} px){k1}"
        )
    if ins is not None:
        summary["ins_status"] = describe_ins_status(np.asarray(ins.status), ins_names)
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        summary["files"] = _write_outputs(
            out_dir,
            ds,
            steps,
            t_ns,
            valid,
            out,
            ins,
            calib,
            tracks,
            nees_series,
            foxglove=foxglove,
            foxglove_images=foxglove_images,
            plots=plots,
            log=log,
        )
        timings["write_s"] = time.perf_counter() - t
        summary["timings"]["write_s"] = timings["write_s"]
    summary["timings"]["total_s"] = time.perf_counter() - t_all
    rss = peak_rss_mb()
    if rss is not None:
        summary["timings"]["peak_rss_mb"] = rss
    if out_dir is not None:
        from jvslam.cli._common import to_jsonable

        (Path(out_dir) / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2))
    return summary


def peak_rss_mb() -> float | None:
    """The process's peak resident memory so far (MiB; ``getrusage``: KiB on Linux, bytes on
    macOS), or None where the platform has no ``resource`` module (Windows)."""
    try:
        import resource
    except ImportError:
        return None
    r = float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    return r / 2**20 if sys.platform == "darwin" else r / 2**10


def _slam_timings(out) -> dict[str, float]:
    """Scalar timings of the SLAM run (the per-step series summarised by its median / p90)."""
    tm = dict(getattr(out, "timings", {}) or {})
    res = {k: float(v) for k, v in tm.items() if np.ndim(v) == 0}
    step_ms = np.asarray(tm.get("step_ms", []), float)
    step_ms = step_ms[np.isfinite(step_ms) & (step_ms > 0)]
    if step_ms.size:
        res["step_ms_median"] = float(np.median(step_ms))
        res["step_ms_p90"] = float(np.percentile(step_ms, 90))
    return res


# Development hooks (environment): JVSLAM_RUN_DUMP=FILE pickles the filter outputs of a run,
# JVSLAM_RUN_LOAD=FILE reuses them (scores, files and plots re-made without re-running).
def _dev_load() -> dict:
    path = os.environ.get("JVSLAM_RUN_LOAD")
    if not path:
        return {}
    import pickle

    with open(path, "rb") as fh:
        return pickle.load(fh)


_COUNT_FIELDS = ("n_new", "n_deleted", "n_reobserved")


def _status_counts(out, valid) -> dict[str, int]:
    from jvslam._status import Status

    st = np.asarray(out.step_status)[valid]
    res = {m.name.lower(): int(np.sum((st & int(m)) != 0)) for m in Status if m}
    extra = getattr(out, "status_names", None)
    if extra:
        res = {**res, **{k: int(np.sum((st & v) != 0)) for k, v in extra.items()}}
    res["ok_steps"] = int(np.sum(st == 0))
    return res


def _ratios(scores: dict) -> dict:
    """SLAM over the references (the acceptance numbers): < 1 means SLAM is better."""

    def rm(name: str, key: str) -> float | None:
        try:
            return float(scores[name][key]["rmse"])
        except (KeyError, TypeError):
            return None

    r: dict[str, float | None] = {}
    s = rm("slam", "ate_se3")
    for ref in ("gps", "ins"):
        v = rm(ref, "ate_se3")
        r[f"ate_se3_slam_over_{ref}"] = None if (s is None or not v) else s / v
    try:
        a, b = scores["slam"]["attitude_rmse_deg"], scores["flight_controller"]["attitude_rmse_deg"]
        r["attitude_slam_over_fc"] = a / b if b else None
    except KeyError:
        r["attitude_slam_over_fc"] = None
    return r


def _consistency(ds, t_ns, valid, out, settle_s: float) -> dict:
    """NEES of position (3 dof), attitude (3 dof) and pose (6 dof) and their 95 % bands."""
    gt = ground_truth(ds)
    if gt is None or not hasattr(out, "pose_cov"):
        return {}
    from scipy.stats import chi2

    from jvslam.models import quat_log, quat_multiply

    p_gt, q_gt, inside = interpolate_track(gt, t_ns)
    keep = valid & inside & (t_ns >= t_ns[valid][0] + int(settle_s * 1e9))
    x = np.asarray(out.robot_mean)
    P = np.asarray(out.pose_cov)
    e_p = x[:, 0:3] - p_gt
    import jax
    import jax.numpy as jnp

    with jax.enable_x64(True):
        # attitude error as a rotation vector in the convention of pose_cov (see SlamOutput)
        q_est = jnp.asarray(x[:, 3:7])
        q_t = jnp.asarray(q_gt)
        conj = q_t * jnp.array([1.0, -1.0, -1.0, -1.0])
        dq = jax.vmap(quat_multiply)(conj, q_est)  # q_gt^-1 q_est: body-side, as pose_cov
        e_a = np.asarray(jax.vmap(quat_log)(dq))
    e = np.concatenate([e_p, e_a], axis=1)
    res = {}
    for name, sl, dof in (
        ("position", slice(0, 3), 3),
        ("attitude", slice(3, 6), 3),
        ("pose", slice(0, 6), 6),
    ):
        ee = e[keep][:, sl]
        PP = P[keep][:, sl, sl]
        ok = np.all(np.isfinite(PP), axis=(1, 2))
        nees = np.full(ee.shape[0], np.nan)
        if np.any(ok):
            nees[ok] = np.einsum(
                "ni,ni->n", ee[ok], np.linalg.solve(PP[ok], ee[ok][..., None])[..., 0]
            )
        lo, hi = chi2.ppf(0.025, dof), chi2.ppf(0.975, dof)
        res[name] = {
            "dof": dof,
            "band_95": [float(lo), float(hi)],
            "mean": float(np.nanmean(nees)),
            "inside_band_frac": float(np.mean((nees >= lo) & (nees <= hi))),
            "below_upper_frac": float(np.mean(nees <= hi)),
        }
        res[name]["_series"] = (t_ns[keep], nees)
    return res


# --------------------------------------------------------------------------- outputs
def _write_outputs(
    out_dir,
    ds,
    steps,
    t_ns,
    valid,
    out,
    ins,
    calib,
    tracks,
    nees_series,
    *,
    foxglove,
    foxglove_images,
    plots,
    log,
) -> dict[str, str]:
    from jvslam import eval as jev

    files: dict[str, str] = {}
    x = np.asarray(out.robot_mean)
    traj = jev.Trajectory(t_ns[valid] * 1e-9, x[valid, 0:3], x[valid, 3:7])
    p = out_dir / "trajectory.tum"
    jev.write_tum(
        p,
        traj,
        header=(
            "jvslam EKF-SLAM body pose: position of the body (IMU) origin in the world NED frame "
            f"(origin at reference_lla = {ds.reference_lla}), orientation q_ned_from_body "
            "(FRD body), timestamps on the telemetry clock in seconds"
        ),
    )
    files["trajectory"] = str(p)
    # per-frame diagnostics
    diag = {
        "t_ns": t_ns,
        "step_valid": valid,
        "robot_mean": x,
        "robot_cov_diag": np.asarray(out.robot_cov_diag),
        "step_status": np.asarray(out.step_status),
    }
    for k in ("n_active", "n_new", "n_matched", "n_inliers", "n_deleted", "n_reobserved"):
        if hasattr(out, k):
            diag[k] = np.asarray(getattr(out, k))
    np.savez_compressed(out_dir / "diagnostics.npz", **diag)
    files["diagnostics"] = str(out_dir / "diagnostics.npz")
    cols = [
        k
        for k in ("n_active", "n_new", "n_matched", "n_inliers", "n_deleted", "n_reobserved")
        if k in diag
    ]
    with open(out_dir / "frames.csv", "w") as fh:
        fh.write("t_ns,frame_index,step_status," + ",".join(cols) + ",north_m,east_m,down_m\n")
        fi = np.asarray(steps.frame_index)
        for k in np.flatnonzero(valid):
            vals = ",".join(str(int(diag[c][k])) for c in cols)
            fh.write(
                f"{t_ns[k]},{fi[k]},{int(diag['step_status'][k])},{vals},"
                f"{x[k, 0]:.3f},{x[k, 1]:.3f},{x[k, 2]:.3f}\n"
            )
    files["frames_csv"] = str(out_dir / "frames.csv")
    gt = ground_truth(ds)
    if foxglove:
        t = time.perf_counter()
        p = out_dir / "slam.mcap"
        files["foxglove"] = str(p)
        _write_run_mcap(p, ds, steps, t_ns, valid, out, calib, gt, foxglove_images)
        log(f"  wrote {p} in {time.perf_counter() - t:.1f} s")
    if plots:
        try:
            files.update(_plots(out_dir, ds, steps, t_ns, valid, out, ins, gt, tracks, nees_series))
        except Exception as e:  # noqa: BLE001 - a plot must never fail the run
            log(f"  plots skipped: {type(e).__name__}: {e}")
    return files


def _landmark_state(out, k: int) -> np.ndarray:
    act = np.asarray(out.lm_active[k])
    st = np.where(act, 1, 0)
    if hasattr(out, "lm_matched"):
        m = np.asarray(out.lm_matched[k]) & act
        inl = np.asarray(out.lm_inlier[k]) & m
        st = np.where(m, 3, st)
        st = np.where(inl, 2, st)
    return st.astype(np.int8)


def _write_run_mcap(path, ds, steps, t_ns, valid, out, calib, gt, images: bool) -> None:
    from jvslam.pipeline._foxglove import FoxgloveFrame, write_foxglove_mcap

    cam = ds.images[steps.info.camera]
    fi = np.asarray(steps.frame_index)
    x = np.asarray(out.robot_mean)
    pm = getattr(out, "pm_xyz", None)
    if gt is not None:
        p_gt, q_gt, inside = interpolate_track(gt, t_ns)

    def frames():
        for k in np.flatnonzero(valid):
            yield FoxgloveFrame(
                t_ns=int(t_ns[k]),
                p_body_ned=x[k, 0:3],
                q_ned_from_body=x[k, 3:7],
                p_gt_ned=None if gt is None or not inside[k] else p_gt[k],
                q_gt=None if gt is None or not inside[k] else q_gt[k],
                landmarks_ned=np.asarray(out.lm_xyz[k]),
                landmark_state=_landmark_state(out, k),
                pixels=np.asarray(out.lm_pixel_pred[k]),
                search_cov=np.asarray(out.lm_search_cov[k]),
                image=cam[int(fi[k])] if images else None,
                map_ned=None if pm is None else np.asarray(pm)[np.asarray(out.pm_valid)],
            )

    write_foxglove_mcap(
        path,
        frames(),
        R_cam_from_body=np.asarray(calib.R_cam_from_body),
        p_cam_in_body=np.asarray(getattr(calib, "p_cam_in_body", np.zeros(3))),
    )


def _plots(out_dir, ds, steps, t_ns, valid, out, ins, gt, tracks, nees_series) -> dict[str, str]:
    from jvslam.pipeline._plots import plot_camera_view, plot_errors, plot_map_3d

    files = {}
    cam = ds.images[steps.info.camera]
    fi = np.asarray(steps.frame_index)
    x = np.asarray(out.robot_mean)
    idx = np.flatnonzero(valid)
    picks = [idx[int(f * (len(idx) - 1))] for f in (0.25, 0.5, 0.75, 1.0)]
    p = plot_camera_view(
        out_dir / "camera_view.png",
        [cam[int(fi[k])] for k in picks],
        [np.asarray(out.lm_pixel_pred[k]) for k in picks],
        [np.asarray(out.lm_search_cov[k]) for k in picks],
        [_landmark_state(out, k) for k in picks],
        [
            f"frame {int(fi[k])}, t = {steps.t[k]:.1f} s, {int(np.sum(out.lm_active[k]))} active"
            for k in picks
        ],
    )
    files["plot_camera_view"] = str(p)
    pm = getattr(out, "pm_xyz", None)
    map_xyz = np.zeros((0, 3)) if pm is None else np.asarray(pm)[np.asarray(out.pm_valid)]
    last = idx[-1]
    act = np.asarray(out.lm_xyz[last])[np.asarray(out.lm_active[last])]
    p_gt = None
    if gt is not None:
        p_gt, q_gt, inside = interpolate_track(gt, t_ns)
    p = plot_map_3d(
        out_dir / "map_3d.png", x[valid, 0:3], None if p_gt is None else p_gt[valid], map_xyz, act
    )
    files["plot_map_3d"] = str(p)
    if gt is not None:
        t = np.asarray(steps.t)[valid]
        t0 = steps.info.t0_ns
        e = x[valid, 0:3] - p_gt[valid]
        sd = np.sqrt(np.maximum(np.asarray(out.robot_cov_diag)[valid, 0:3], 0))
        att = quat_angle_deg(x[valid, 3:7], q_gt[valid])
        kw: dict[str, Any] = {}
        if ins is not None:
            kw["err_ins"] = np.asarray(ins.mean)[valid, 0:3] - p_gt[valid]
            kw["att_err_ins_deg"] = quat_angle_deg(np.asarray(ins.mean)[valid, 3:7], q_gt[valid])
        if "gps" in tracks:
            g = tracks["gps"]
            gp, _, gin = interpolate_track(gt, g["t_ns"])
            kw["t_gps"] = (g["t_ns"][gin] - t0) * 1e-9
            kw["err_gps"] = g["p"][gin] - gp[gin]
        if "flight_controller" in tracks:
            a = tracks["flight_controller"]
            _, aq, ain = interpolate_track(gt, a["t_ns"])
            kw["t_fc"] = (a["t_ns"][ain] - t0) * 1e-9
            kw["att_err_fc_deg"] = quat_angle_deg(a["q"][ain], aq[ain])
        if hasattr(out, "n_active"):
            kw["n_active"] = np.asarray(out.n_active)[valid]
        if "pose" in nees_series:
            from scipy.stats import chi2

            tn, nv = nees_series["pose"]
            full = np.full(len(t), np.nan)
            full[np.isin(t_ns[valid], tn)] = nv
            kw["nees"] = full
            kw["nees_band"] = (float(chi2.ppf(0.025, 6)), float(chi2.ppf(0.975, 6)))
        p = plot_errors(out_dir / "errors.png", t, e, sd, att, **kw)
        files["plot_errors"] = str(p)
    return files
