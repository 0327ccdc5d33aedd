"""Attitude accuracy and consistency of the EKF-SLAM: telemetry-only runs of the SLAM step
(IMU + GPS + FC attitude + baro, no vision) and whole SLAM runs, per configuration variant.

For each variant prints the attitude RMSE per body axis (roll, pitch, yaw; deg), the median
attitude standard deviation the filter claims, the fraction of frames whose attitude NEES
(3 dof) lies inside its 95 % band, and for SLAM runs the position / pose NEES and the ATE
after SE(3) alignment next to INS-only, GPS alone and the flight controller (same run).

Usage::

    python experiments/slam_attitude_consistency.py FLIGHT.mcap --robot-only \\
        '{"white": {"fc_attitude_error_state": false}, "gauss-markov": {}}'
    python experiments/slam_attitude_consistency.py FLIGHT.mcap \\
        '{"default": {}, "support 2": {"min_ransac_support": 2}}'

Variants are JSON: name -> SlamConfig field overrides. The first 5 s are left out.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def _att_err(q_est: np.ndarray, q_gt: np.ndarray) -> np.ndarray:
    """Body-side rotation vector log(q_gt^-1 q_est) (N, 3), rad (the pose_cov convention)."""
    import jax
    import jax.numpy as jnp

    from jvslam.models import quat_log, quat_multiply

    with jax.enable_x64(True):
        conj = jnp.asarray(q_gt) * jnp.array([1.0, -1.0, -1.0, -1.0])
        return np.asarray(jax.vmap(quat_log)(jax.vmap(quat_multiply)(conj, jnp.asarray(q_est))))


def _nees_in_band(e: np.ndarray, P: np.ndarray) -> tuple[float, float]:
    from scipy.stats import chi2

    nees = np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])
    lo, hi = chi2.ppf(0.025, e.shape[1]), chi2.ppf(0.975, e.shape[1])
    return float(np.mean((nees >= lo) & (nees <= hi))), float(np.mean(nees))


def _robot_only(ds, steps, meas, calib, cfg):
    """Telemetry-only run: the SLAM step stopped after propagation + telemetry."""
    import jax
    import jax.numpy as jnp

    from jvslam.filters import _slam as S
    from jvslam.filters._ins import ins_inputs

    with jax.enable_x64(True):
        m_used = S._robot_only_measurements(meas, cfg)
        noise = cfg.ins_noise()
        noise = jax.tree.map(
            lambda a: jnp.asarray(a, jnp.float64) if isinstance(a, jax.Array) else a, noise
        )
        b0 = S.slam_initial_belief(steps, m_used, noise, cfg)
        cfg1 = cfg.replace(map_capacity=1)
        state = S.initial_slam_state(b0, cfg1, (calib.height, calib.width))
        geo = S._Static(
            calib.camera(), jnp.asarray(calib.R_cam_from_body), jnp.asarray(calib.p_cam_in_body)
        )
        n = len(steps)
        xs = S.SlamStepInputs(
            ins_inputs(steps, m_used, jnp.float64),
            jnp.zeros((n, 1, 1, 3), jnp.uint8),
            jnp.zeros((n, 1, 2)),
            jnp.zeros((n, 1), bool),
        )

        def body(st, inp):
            st2, _ = S.slam_step(cfg1, noise, geo, st, inp, stop_after="propagate")
            x, P = st2.belief
            return st2, (x[:7], S._pose_cov(x, P))

        _, (xo, Po) = jax.jit(lambda s, x: jax.lax.scan(body, s, x))(state, xs)
        return np.asarray(xo), np.asarray(Po)


def _save_diag(dirname, name, steps, keep, xo, Po, p_gt, q_gt, e_fc, out) -> None:
    """Per-frame diagnostics of one SLAM run (scored frames only) to DIR/NAME.npz."""
    import os

    from scipy.stats import chi2

    os.makedirs(dirname, exist_ok=True)
    e_p = xo[keep, 0:3] - p_gt[keep]
    e_a = _att_err(xo[keep, 3:7], q_gt[keep])
    P = Po[keep]
    e = np.concatenate([e_p, e_a], 1)

    def nees(v, C):
        return np.einsum("ni,ni->n", v, np.linalg.solve(C, v[..., None])[..., 0])

    arr = {
        "t": np.asarray(steps.t)[keep],
        "e_p": e_p,
        "e_a": e_a,
        "e_fc": e_fc,
        "P": P,
        "nees_pose": nees(e, P),
        "nees_pos": nees(e_p, P[:, 0:3, 0:3]),
        "nees_att": nees(e_a, P[:, 3:6, 3:6]),
        "band3": np.array(chi2.ppf([0.025, 0.975], 3)),
        "band6": np.array(chi2.ppf([0.025, 0.975], 6)),
        "p_gt": p_gt[keep],
        "q_gt": q_gt[keep],
        "robot_mean": xo[keep],
        "robot_cov_diag": np.asarray(out.robot_cov_diag)[keep],
        "nis": np.asarray(out.nis)[keep],
        "sensor_status": np.asarray(out.sensor_status)[keep],
        "mount_error": np.asarray(out.mount_error)[keep],
        "mount_error_std": np.asarray(out.mount_error_std)[keep],
        "focal_scale": np.asarray(out.focal_scale)[keep],
        "focal_scale_std": np.asarray(out.focal_scale_std)[keep],
    }
    for k in ("n_active", "n_new", "n_matched", "n_inliers", "n_deleted", "n_reobserved",
              "n_searched", "n_visible", "n_to_persistent"):  # fmt: skip
        arr[k] = np.asarray(getattr(out, k))[keep]
    np.savez_compressed(os.path.join(dirname, f"{name.replace(' ', '_')}.npz"), **arr)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("flight")
    ap.add_argument("variants", nargs="?", default='{"default": {}}')
    ap.add_argument("--robot-only", action="store_true", help="telemetry only (no vision)")
    ap.add_argument(
        "--mount-error-deg",
        default=None,
        help="run with a WRONG mount: 'r,p,y' rotation vector (deg, body side) e; the filter "
        "gets R_cam_from_body Exp(-e), so the correct online mount correction is d = e",
    )
    ap.add_argument(
        "--focal-error",
        type=float,
        default=0.0,
        help="run with a WRONG focal length: fx, fy given to the filter times (1 + this); "
        "the correct online focal scale is then 1 / (1 + this)",
    )
    ap.add_argument(
        "--k1-error",
        type=float,
        default=0.0,
        help="run with the first distortion coefficient given as k1 - this (the correct "
        "online k1 correction is then this)",
    )
    ap.add_argument(
        "--diag",
        default=None,
        metavar="DIR",
        help="save per-frame diagnostics of every SLAM variant to DIR/VARIANT.npz (time, "
        "position / attitude error, pose covariance, NEES per block and the bands, map "
        "counts, NIS, robot variances)",
    )
    args = ap.parse_intermixed_args()
    from jvslam._cache import enable_compilation_cache
    from jvslam.filters import CameraCalibration, SlamConfig, prepare_ins_measurements
    from jvslam.io import build_replay_steps, read_mcap
    from jvslam.pipeline._run import run_flight
    from jvslam.pipeline._truth import fc_attitude_track, ground_truth, interpolate_track

    enable_compilation_cache()
    variants = json.loads(args.variants)
    ds = read_mcap(args.flight)
    calib = CameraCalibration.from_dataset_truth(ds)
    steps = build_replay_steps(ds, t_offset_cam_to_imu=float(calib.t_offset_cam_to_imu))
    meas = prepare_ins_measurements(steps, ds.reference_lla)
    run_calib, e_mount = "truth", None
    if args.mount_error_deg or args.focal_error or args.k1_error:
        from scipy.spatial.transform import Rotation

        from jvslam.calibration import Calibration

        e_mount = np.radians(
            np.asarray([float(v) for v in (args.mount_error_deg or "0,0,0").split(",")])
        )
        R_given = calib.R_cam_from_body @ Rotation.from_rotvec(-e_mount).as_matrix()
        g = 1.0 + args.focal_error
        K = np.array([[calib.fx * g, 0, calib.cx], [0, calib.fy * g, calib.cy], [0, 0, 1.0]])
        dist = np.asarray(calib.distortion, float).copy()
        dist[0] -= args.k1_error
        run_calib = Calibration(
            calib.width, calib.height, K, calib.distortion_model,
            dist, R_cam_from_body=R_given,
            p_cam_in_body=calib.p_cam_in_body, t_offset_cam_to_imu=calib.t_offset_cam_to_imu,
        )  # fmt: skip
        print(
            f"mount given to the filter is off by e = {np.degrees(e_mount).round(3)} deg, "
            f"focal by {100 * args.focal_error:+.2f} %, k1 by {-args.k1_error:+.4f}"
        )
    t_ns = steps.info.t0_ns + np.round(np.asarray(steps.t) * 1e9).astype(np.int64)
    p_gt, q_gt, inside = interpolate_track(ground_truth(ds), t_ns)
    valid = np.asarray(steps.step_valid)
    keep = valid & inside & (t_ns >= t_ns[valid][0] + int(5e9))
    fc = fc_attitude_track(ds)
    _, q_fc, _ = interpolate_track(fc._replace(p_ned=np.zeros((len(fc.t_ns), 3))), t_ns)
    e_fc = _att_err(q_fc, q_gt)[keep]
    print(f"{args.flight}: {int(np.sum(keep))} frames scored")
    print(
        f"{'variant':22s} {'roll':>5s} {'pitch':>5s} {'yaw':>5s} {'total':>5s} | "
        f"{'sd r':>5s} {'sd p':>5s} {'sd y':>5s} | {'attNEES%':>8s} "
        + ("" if args.robot_only else f"{'poseNEES%':>9s} {'ATE':>5s} {'INS':>5s} {'GPS':>5s} ")
        + "  s"
    )
    rm = np.degrees(np.sqrt(np.mean(e_fc**2, 0)))
    tot = np.degrees(np.sqrt(np.mean(np.sum(e_fc**2, 1))))
    print(f"{'flight controller':22s} {rm[0]:5.2f} {rm[1]:5.2f} {rm[2]:5.2f} {tot:5.2f} |")
    for name, kw in variants.items():
        cfg = SlamConfig().replace(**kw)
        t0 = time.perf_counter()
        extra = ""
        if args.robot_only:
            xo, Po = _robot_only(ds, steps, meas, calib, cfg)
        else:
            import os
            import pickle
            import tempfile

            dump = os.path.join(tempfile.mkdtemp(), "run.pkl")
            os.environ["JVSLAM_RUN_DUMP"] = dump
            s = run_flight(
                ds,
                calibration=run_calib,
                config=cfg,
                out_dir=None,
                foxglove=False,
                plots=False,
                progress=False,
                log=lambda m: None,
            )
            del os.environ["JVSLAM_RUN_DUMP"]
            with open(dump, "rb") as fh:
                out = pickle.load(fh)["out"]
            xo, Po = np.asarray(out.robot_mean), np.asarray(out.pose_cov)
            m = s["metrics"]

            def g(k, m=m):
                return m.get(k, {}).get("ate_se3", {}).get("rmse", float("nan"))

            pose_in, _ = _nees_in_band(
                np.concatenate(
                    [xo[keep, 0:3] - p_gt[keep], _att_err(xo[keep, 3:7], q_gt[keep])], 1
                ),
                Po[keep],
            )
            if args.diag:
                _save_diag(args.diag, name, steps, keep, xo, Po, p_gt, q_gt, e_fc, out)
            extra = f"{100 * pose_in:9.0f} {g('slam'):5.2f} {g('ins'):5.2f} {g('gps'):5.2f} "
            if e_mount is not None and cfg.mount_error_state:
                d, sd_d = np.degrees(out.mount_error[-1]), np.degrees(out.mount_error_std[-1])
                print(
                    f"  {name}: final mount correction d = {d.round(3)} +- {sd_d.round(3)} deg "
                    f"(truth {np.degrees(e_mount).round(3)}; error "
                    f"{np.degrees(np.linalg.norm(out.mount_error[-1] - e_mount)):.3f} deg)"
                )
            if e_mount is not None and cfg.focal_error_state:
                f_true = 1.0 / (1.0 + args.focal_error)
                print(
                    f"  {name}: final focal scale {out.focal_scale[-1]:.4f} +- "
                    f"{out.focal_scale_std[-1]:.4f} (truth {f_true:.4f}); k1 correction "
                    f"{out.k1_correction[-1]:+.4f} +- {out.k1_correction_std[-1]:.4f} (truth "
                    f"{args.k1_error:+.4f})"
                )
        e = _att_err(xo[keep, 3:7], q_gt[keep])
        Pa = Po[keep][:, 3:6, 3:6]
        att_in, _ = _nees_in_band(e, Pa)
        rm = np.degrees(np.sqrt(np.mean(e**2, 0)))
        tot = np.degrees(np.sqrt(np.mean(np.sum(e**2, 1))))
        sd = np.degrees(np.sqrt(np.median(np.diagonal(Pa, axis1=1, axis2=2), 0)))
        print(
            f"{name:22s} {rm[0]:5.2f} {rm[1]:5.2f} {rm[2]:5.2f} {tot:5.2f} | {sd[0]:5.2f} "
            f"{sd[1]:5.2f} {sd[2]:5.2f} | {100 * att_in:8.0f} {extra}{time.perf_counter() - t0:5.0f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
