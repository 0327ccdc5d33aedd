"""What the magnetometer update buys where no flight-controller attitude is fused (issue 11).

The flight controller's attitude already contains its own magnetometer fusion, so jvslam fuses
the magnetometer only where that attitude is absent (or switched off): a ROS 2 bag with raw
IMU, GPS, baro and magnetometer, or a flight whose FC estimate is not trusted. Then yaw comes
only from the GPS velocity through the accelerometer (observable in turns and accelerations),
and the magnetometer should make it observable all the time. This runs the aided INS
(``jvslam.filters.run_ins``, the SLAM's robot part and its telemetry updaters) on simulated
flights that were never used for tuning (frames not rendered: seconds per flight), without the
FC attitude, in four ways:

* ``no mag``: GPS, GPS velocity, baro (yaw from the first GPS course, 35 deg std);
* ``mag, self-calibrated``: the magnetometer calibrated (field + hard iron,
  :func:`jvslam.calibration.calibrate_magnetometer`) against the ``no mag`` run's own attitude
  after ``--skip`` seconds, then fused (what ``jvslam run`` does on such a flight);
* ``mag, FC-calibrated``: calibrated against the FC attitude stream (logged, not fused);
* ``mag, true calibration``: the simulator's field and hard iron (the calibration's ceiling).

and, for reference, the default INS with the FC attitude. Attitude errors (deg RMS of the
rotation angle, and of yaw alone) and the SE(3)-aligned position ATE (m) after ``--settle``
seconds, the yaw RMS in the first ``--settle`` seconds (``yaw 0-s``: the start, before turns
make yaw observable from the GPS); the attitude NEES (3 dof) share inside its 95 % band.

    nice -n 10 .venv/bin/python experiments/bench_mag.py --seeds 401 402 403 404 405 406

Prints a table per flight and the medians; ``--json`` prints the rows instead.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _angle_errors(q_est: np.ndarray, q_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation angle (N,) deg, yaw difference (N,) deg) of q_gt^-1 q_est."""
    from jvslam._quaternion_np import (
        quat_conjugate_np,
        quat_log_np,
        quat_multiply_np,
        quat_to_rotmat_np,
    )

    dq = quat_multiply_np(quat_conjugate_np(q_gt), q_est)
    ang = np.degrees(np.linalg.norm(quat_log_np(dq), axis=-1))
    Re, Rg = quat_to_rotmat_np(q_est), quat_to_rotmat_np(q_gt)
    ye = np.arctan2(Re[:, 1, 0], Re[:, 0, 0])
    yg = np.arctan2(Rg[:, 1, 0], Rg[:, 0, 0])
    dy = np.degrees(np.angle(np.exp(1j * (ye - yg))))
    return ang, dy


def _attitude_nees_in_band(mean: np.ndarray, cov_diag: np.ndarray, q_gt: np.ndarray) -> float:
    """Share of steps whose attitude NEES (3 dof, diagonal tangent covariance from the
    quaternion variances) lies in the 95 % band; an approximation (the INS output keeps only
    the diagonal), so read it as a rough consistency check."""
    from scipy.stats import chi2

    from jvslam._quaternion_np import quat_conjugate_np, quat_log_np, quat_multiply_np

    dq = quat_multiply_np(quat_conjugate_np(mean[:, 3:7]), q_gt)
    e = quat_log_np(dq)  # body-side rotation vector (rad)
    # quaternion variances -> tangent variances: dtheta = 2 dq_vec for small errors
    var = 4.0 * np.maximum(cov_diag[:, 4:7], 1e-12)
    nees = np.sum(e * e / var, axis=1)
    lo, hi = chi2.ppf(0.025, 3), chi2.ppf(0.975, 3)
    return float(np.mean((nees >= lo) & (nees <= hi)))


def run_seed(seed: int, duration: float, settle: float, skip: float) -> list[dict]:
    from jvslam.calibration import calibrate_magnetometer
    from jvslam.cli._demo_cmd import _interp_gt
    from jvslam.filters import (
        INS_UPDATERS,
        MagnetometerCalibration,
        MagnetometerUpdater,
        SlamConfig,
        initial_ins_belief,
        prepare_ins_measurements,
        run_ins,
    )
    from jvslam.filters._slam import _initial_without_attitude
    from jvslam.io import build_replay_steps
    from jvslam.sim import SimConfig, simulate_flight

    sys_cfg = SimConfig(duration_s=duration, seed=seed)
    ds = simulate_flight(sys_cfg)
    steps = build_replay_steps(ds)
    meas = prepare_ins_measurements(steps, ds.reference_lla)
    t = np.asarray(steps.t, float)
    t_ns = steps.info.t0_ns + np.round(t * 1e9).astype(np.int64)
    gt = _interp_gt(ds.streams["gt_pose"], steps.info.t0_ns, t)
    truth = json.loads(ds.metadata["jvslam.sim.truth"])
    true_cal = MagnetometerCalibration(
        1e6 * np.asarray(truth["mag_field_ned_t"]), 1e6 * np.asarray(truth["mag_hard_iron_t"])
    )
    no_att = meas._replace(attitude_valid=np.zeros_like(meas.attitude_valid))
    cfg = SlamConfig(use_attitude=False)
    base = tuple(u for u in INS_UPDATERS if u.name != "attitude")
    keep = (t >= t[0] + settle) & np.asarray(steps.step_valid)
    first = ~keep & np.asarray(steps.step_valid)

    def score(name, out, cal=None, cal_s=None) -> dict:
        from experiments.position_bound import aligned_ate

        mean = np.asarray(out.mean)
        ang, dy = _angle_errors(mean[keep, 3:7], np.asarray(gt.q)[keep])
        _, dy0 = _angle_errors(mean[first, 3:7], np.asarray(gt.q)[first])
        row = {
            "seed": seed,
            "run": name,
            "att_rms_deg": float(np.sqrt(np.mean(ang**2))),
            "yaw_rms_deg": float(np.sqrt(np.mean(dy**2))),
            "yaw_max_deg": float(np.max(np.abs(dy))),
            "yaw_first_deg": float(np.sqrt(np.mean(dy0**2))),
            "ate_se3_m": aligned_ate(t[keep], mean[keep, 0:3], _gt_sub(gt, keep)),
            "att_nees_in_band": _attitude_nees_in_band(
                mean[keep], np.asarray(out.cov_diag)[keep], np.asarray(gt.q)[keep]
            ),
        }
        if cal is not None:
            row["declination_err_deg"] = float(
                np.degrees(
                    np.arctan2(cal.field_ned_ut[1], cal.field_ned_ut[0])
                    - np.arctan2(true_cal.field_ned_ut[1], true_cal.field_ned_ut[0])
                )
            )
            row["hard_iron_err_ut"] = float(
                np.linalg.norm(np.asarray(cal.hard_iron_ut) - true_cal.hard_iron_ut)
            )
        if cal_s is not None:
            row["calibration_s"] = cal_s
        return row

    rows = []
    b_fc = initial_ins_belief(meas)
    rows.append(score("FC attitude (default INS)", run_ins(steps, meas, belief0=b_fc)))
    b_nomag = _initial_without_attitude(initial_ins_belief(no_att), steps, no_att, cfg)
    out_nomag = run_ins(steps, no_att, belief0=b_nomag, updaters=base)
    rows.append(score("no mag", out_nomag))
    tc = time.perf_counter()
    fit_self = calibrate_magnetometer(
        ds, (t_ns, np.asarray(out_nomag.mean)[:, 3:7]), skip_s=skip, source="INS without mag"
    )
    cal_s = time.perf_counter() - tc
    fit_fc = calibrate_magnetometer(ds)
    for name, cal, cs in (
        ("mag, self-calibrated", fit_self.calibration(), cal_s),
        ("mag, FC-calibrated", fit_fc.calibration(), None),
        ("mag, true calibration", true_cal, None),
    ):
        b0 = _initial_without_attitude(initial_ins_belief(no_att), steps, no_att, cfg, cal)
        ups = base + (MagnetometerUpdater(cal),)
        out = run_ins(steps, no_att, belief0=b0, updaters=ups)
        rows.append(score(name, out, cal, cs))
    return rows


def _gt_sub(gt, keep):
    from jvslam.eval import Trajectory

    return Trajectory(np.asarray(gt.t)[keep], np.asarray(gt.p)[keep], np.asarray(gt.q)[keep],
                      "ground truth")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[401, 402, 403, 404, 405, 406])
    ap.add_argument("--duration", type=float, default=300.0, help="flight length (s)")
    ap.add_argument("--settle", type=float, default=30.0, help="seconds left out of scores")
    ap.add_argument("--skip", type=float, default=30.0,
                    help="seconds of the INS solution left out of the self-calibration")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    rows = []
    for s in a.seeds:
        t0 = time.perf_counter()
        rows += run_seed(s, a.duration, a.settle, a.skip)
        if not a.json:
            print(f"seed {s}: {time.perf_counter() - t0:.1f} s", flush=True)
    if a.json:
        print(json.dumps(rows, indent=1))
        return
    hdr = (f"{'seed':>5} {'run':<27} {'att deg':>8} {'yaw deg':>8} {'yaw max':>8} {'yaw 0-s':>8} "
           f"{'ATE m':>7} {'NEES%':>6} {'decl err':>8} {'hi err uT':>9}")
    print(hdr)
    for r in rows:
        de = r.get("declination_err_deg")
        he = r.get("hard_iron_err_ut")
        print(
            f"{r['seed']:>5} {r['run']:<27} {r['att_rms_deg']:8.2f} {r['yaw_rms_deg']:8.2f} "
            f"{r['yaw_max_deg']:8.2f} {r['yaw_first_deg']:8.2f} {r['ate_se3_m']:7.2f} {100 * r['att_nees_in_band']:6.1f} "
            f"{'' if de is None else f'{de:8.2f}':>8} {'' if he is None else f'{he:9.2f}':>9}"
        )
    settle = a.settle
    print("\nmedians over the seeds")
    for name in dict.fromkeys(r["run"] for r in rows):
        sub = [r for r in rows if r["run"] == name]
        med = {k: float(np.median([r[k] for r in sub]))
               for k in ("att_rms_deg", "yaw_rms_deg", "yaw_max_deg", "yaw_first_deg",
                         "ate_se3_m", "att_nees_in_band")}
        print(f"  {name:<27} att {med['att_rms_deg']:.2f} deg, yaw {med['yaw_rms_deg']:.2f} deg "
              f"(max {med['yaw_max_deg']:.2f}; first {settle:.0f} s {med['yaw_first_deg']:.2f}), ATE {med['ate_se3_m']:.2f} m, attitude NEES in "
              f"band {100 * med['att_nees_in_band']:.0f} %")


if __name__ == "__main__":
    main()
