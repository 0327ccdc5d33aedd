"""How far below the INS can ANY causal filter bring the SE(3)-aligned position error? (issue 11)

The EKF-SLAM acceptance asks for an SE(3)-aligned ATE at most 0.5x the INS-only filter's on
the same flight. Both filters get their absolute position from the same GPS, whose error is a
Gauss-Markov process (simulator: 2.5 m horizontal / 4.5 m vertical, 90 s correlation time)
that no other sensor in the file observes; vision and IMU only add *relative* motion, which
the GPS velocity (0.08 m/s white) already gives the INS precisely. This measures, on simulated
flights that were never used for tuning (frames are not rendered: seconds per flight):

* ``GPS``: the GPS fixes themselves;
* ``INS``: the aided INS (``jvslam.filters.run_ins``, defaults);
* ``oracle``: the minimum-mean-square-error causal estimate for someone who knows the flown
  shape EXACTLY (truth minus its start point: what a perfect vision + IMU front end could at
  best provide) and fuses the same GPS fixes and barometer with the simulator's own error
  models (a linear Kalman filter on [start offset (3), GPS error (3), baro offset, baro
  error]). No causal, consistent filter fed these sensors can beat it pointwise; its aligned
  ATE is what remains of the GPS wander after the best possible use of relative motion;
* ``INS w/o GPS velocity``: the INS without the GPS velocity fixes (what the vision front end
  has to replace on a receiver without Doppler velocity);
* ``INS, GPS w/o wander``: the INS fed GPS fixes without the correlated error (truth + the
  white part only): shows that the INS's aligned error IS the GPS wander.

    nice -n 10 .venv/bin/python experiments/position_bound.py --seeds 101 102 103 104 105

Every number is an SE(3)-aligned ATE (m) through ``jvslam.eval`` (equal to evo's), at the
replay's frame times after a 5 s settling time, the same way ``jvslam run`` scores.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import NamedTuple

import numpy as np


def oracle_mmse(
    t: np.ndarray,
    shape: np.ndarray,
    gps: np.ndarray,
    gps_ok: np.ndarray,
    gps_shape: np.ndarray,
    baro_up: np.ndarray,
    baro_ok: np.ndarray,
    cfg,
    return_cov: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Causal MMSE positions (N, 3) NED given the exact shape and the sim's error models.

    ``shape`` (N, 3): truth minus its first sample at the step times; ``gps_shape`` (N, 3):
    the same at each GPS fix's own sample time; ``baro_up`` (N,): barometric altitude (m, up).
    State s = [x0 (3), b_gps (3), baro offset, baro weather error]; x(t) = x0 + shape(t).
    ``return_cov``: also the positions' covariances (N, 3, 3) (m^2; the x0 block, the shape
    being exact): the filter is linear with the simulator's own models, so its errors are
    consistent with them by construction.
    """
    sig_g = np.array([cfg.gps_sigma_h_m, cfg.gps_sigma_h_m, cfg.gps_sigma_v_m])
    # Baro weather error: sigma_pa -> m near the flight's altitude (dh/dp = R T / (g p)).
    dh_dp = 287.05 * cfg.baro_temperature_k / (9.80665 * cfg.baro_qnh_pa)
    sig_w = cfg.baro_weather_sigma_pa * dh_dp
    r_baro = (cfg.baro_noise_pa * dh_dp) ** 2
    r_gps = cfg.gps_white_m**2
    s = np.zeros(8)
    P = np.diag([1e4] * 3 + list(sig_g**2) + [1e4, sig_w**2])
    first = np.flatnonzero(gps_ok)[0]
    s[0:3] = gps[first] - gps_shape[first]
    out = np.zeros((len(t), 3))
    cov = np.zeros((len(t), 3, 3))
    t_prev = t[0]
    for k in range(len(t)):
        dt = t[k] - t_prev
        t_prev = t[k]
        phi_g = np.exp(-dt / cfg.gps_tau_s)
        phi_w = np.exp(-dt / cfg.baro_weather_tau_s)
        F = np.eye(8)
        F[3:6, 3:6] *= phi_g
        F[7, 7] = phi_w
        Q = np.zeros((8, 8))
        Q[3:6, 3:6] = np.diag(sig_g**2 * (1 - phi_g**2))
        Q[7, 7] = sig_w**2 * (1 - phi_w**2)
        s = F @ s
        P = F @ P @ F.T + Q
        rows, z, r = [], [], []
        if gps_ok[k]:
            for a in range(3):
                h = np.zeros(8)
                h[a], h[3 + a] = 1.0, 1.0
                rows.append(h)
                z.append(gps[k, a] - gps_shape[k, a])
                r.append(r_gps)
        if baro_ok[k]:
            # baro_up = -(x0_d + shape_d) + offset + weather + noise
            h = np.zeros(8)
            h[2], h[6], h[7] = -1.0, 1.0, 1.0
            rows.append(h)
            z.append(baro_up[k] + shape[k, 2])
            r.append(r_baro)
        if rows:
            H = np.asarray(rows)
            S = H @ P @ H.T + np.diag(r)
            K = np.linalg.solve(S, H @ P).T
            s = s + K @ (np.asarray(z) - H @ s)
            IKH = np.eye(8) - K @ H
            P = IKH @ P @ IKH.T + K @ np.diag(r) @ K.T
        out[k] = s[0:3] + shape[k]
        cov[k] = P[0:3, 0:3]
    return (out, cov) if return_cov else out


class SimFlight(NamedTuple):
    """One simulated flight's INS inputs and ground truth at the replay's frame times."""

    cfg: object  # jvslam.sim.SimConfig
    steps: object  # jvslam.io.ReplaySteps
    meas: object  # jvslam.filters.InsMeasurements
    t: np.ndarray  # (N,) frame times (s)
    gt: object  # jvslam.eval.Trajectory of the truth at t
    gps_ok: np.ndarray  # (N,) a GPS fix at this step
    t_fix: np.ndarray  # (N,) each fix's own sample time (s)
    p_fix: np.ndarray  # (N, 3) the truth at t_fix (NED, m)


def sim_flight(seed: int, duration: float) -> SimFlight:
    """Simulate (frames not rendered; ``jvslam simulate``'s ``SimConfig(duration_s, seed)``, so
    the telemetry and its errors are those of the rendered flight) and prepare one flight."""
    from jvslam.cli._demo_cmd import _interp_gt
    from jvslam.filters import prepare_ins_measurements
    from jvslam.io import build_replay_steps
    from jvslam.sim import SimConfig, simulate_flight

    cfg = SimConfig(duration_s=duration, seed=seed)
    ds = simulate_flight(cfg)
    steps = build_replay_steps(ds)
    meas = prepare_ins_measurements(steps, ds.reference_lla)
    t = np.asarray(steps.t, float)
    gt_stream = ds.streams["gt_pose"]
    gt = _interp_gt(gt_stream, steps.info.t0_ns, t)
    t_fix = t - np.asarray(meas.gps_age, float)
    p_fix = _interp_gt(gt_stream, steps.info.t0_ns, t_fix).p
    return SimFlight(cfg, steps, meas, t, gt, np.asarray(meas.gps_valid, bool), t_fix, p_fix)


def aligned_ate(t: np.ndarray, p: np.ndarray, gt) -> float:
    """SE(3)-aligned ATE RMSE (m) of positions ``p`` at times ``t`` against ``gt``."""
    from jvslam import eval as jev

    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    est = jev.Trajectory(t, p, q, name="estimate")
    return float(
        jev.evaluate(est, gt, align="se3", sync="interpolate", rpe_delta=None)["ate_m"]["rmse"]
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103, 104, 105])
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--json", action="store_true", help="print the rows as JSON too")
    a = ap.parse_args()

    from jvslam import enable_compilation_cache
    from jvslam.filters import run_ins

    enable_compilation_cache()
    rows = []
    for seed in a.seeds:
        t_wall = time.perf_counter()
        cfg, steps, meas, t, gt, gps_ok, t_fix, p_fix = sim_flight(seed, a.duration)
        settle = int(np.searchsorted(t, t[0] + 5.0))
        sl = slice(settle, None)
        gt_sl = gt.subset(np.arange(len(t)) >= settle)
        gps = np.asarray(meas.gps_ned, float)
        shape = gt.p - gt.p[0]
        r = {"seed": seed, "duration_s": a.duration}
        r["gps"] = aligned_ate(t_fix[gps_ok & (t >= t[settle])], gps[gps_ok & (t >= t[settle])], gt)

        out = run_ins(steps, meas)
        r["ins"] = aligned_ate(t[sl], np.asarray(out.mean)[sl, 0:3], gt_sl)

        p_or = oracle_mmse(
            t,
            shape,
            gps,
            gps_ok,
            p_fix - gt.p[0],
            np.asarray(meas.baro_alt, float),
            np.asarray(meas.baro_valid, bool),
            cfg,
        )
        r["oracle"] = aligned_ate(t[sl], p_or[sl], gt_sl)
        r["oracle_pointwise_rmse"] = float(
            np.sqrt(np.mean(np.sum((p_or[sl] - gt.p[sl]) ** 2, axis=1)))
        )

        rng = np.random.default_rng(seed + 1000)
        gps_clean = p_fix + rng.standard_normal(p_fix.shape) * cfg.gps_white_m
        out_c = run_ins(steps, meas._replace(gps_ned=np.where(gps_ok[:, None], gps_clean, gps)))
        r["ins_gps_without_wander"] = aligned_ate(t[sl], np.asarray(out_c.mean)[sl, 0:3], gt_sl)
        out_v = run_ins(steps, meas._replace(gps_vel_valid=np.zeros_like(meas.gps_vel_valid)))
        r["ins_without_gps_velocity"] = aligned_ate(t[sl], np.asarray(out_v.mean)[sl, 0:3], gt_sl)
        r["wall_s"] = time.perf_counter() - t_wall
        rows.append(r)
        print(
            f"seed {seed}: GPS {r['gps']:.2f}  INS {r['ins']:.2f}  oracle {r['oracle']:.2f}  "
            f"INS w/o wander {r['ins_gps_without_wander']:.2f}  "
            f"INS w/o GPS velocity {r['ins_without_gps_velocity']:.2f} m  ({r['wall_s']:.0f} s)",
            flush=True,
        )

    print(f"\nSE(3)-aligned ATE (m), {a.duration:g} s simulated flights, after 5 s settling")
    print(
        "| seed | GPS | INS | oracle (exact shape) | oracle / INS | 0.5x INS | "
        "INS, GPS w/o wander | INS w/o GPS velocity |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['seed']} | {r['gps']:.2f} | {r['ins']:.2f} | {r['oracle']:.2f} | "
            f"{r['oracle'] / r['ins']:.2f}x | {0.5 * r['ins']:.2f} | "
            f"{r['ins_gps_without_wander']:.2f} | {r['ins_without_gps_velocity']:.2f} |"
        )
    if a.json:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
