"""Gradient tuning through the EKF-SLAM replay (``jvslam.tune.SlamModel``) vs random search.

Simulated, rendered flights (``jvslam.sim``, default noise models); the telemetry noise levels
the SLAM models exactly (GPS white position error h / v, GPS velocity, barometer) start 10x
wrong (alternately too large / too small); ``jvslam.tune.tune`` (innovation NLL through the
whole SLAM replay, telemetry and visual updates, optax Adam) and random search (log-uniform
within 30x of the start, same post-compilation wall clock, same compiled objective) run on the
training seeds; the values are scored on held-out seeds (position / attitude RMSE vs ground
truth after ``--settle`` s, NLL per step, position NEES per dof). ``--calibration`` adds a
second part: the camera mount rotated by ``--mount-error-deg`` about a random axis, tuned by
gradient through the same replay (loss ``--calib-loss``), its error against the simulator's
truth before and after.

    nice -n 10 python experiments/bench_tune_slam.py
    nice -n 10 python experiments/bench_tune_slam.py --calibration --iterations 8
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

PARAMS = ("sigma_gps_h", "sigma_gps_v", "sigma_gps_vel", "sigma_gps_vel_v", "sigma_baro")


def flights(seeds, a, cfg):
    from jvslam.filters import CameraCalibration
    from jvslam.sim import SimConfig, Simulation
    from jvslam.tune import prepare_slam_flight

    out = []
    for s in seeds:
        t = time.perf_counter()
        ds = Simulation(SimConfig(seed=s, duration_s=a.duration)).dataset()
        calib = CameraCalibration.from_dataset_truth(ds)
        out.append(prepare_slam_flight(ds, calib, cfg, settle_s=a.settle))
        print(f"  seed {s}: {out[-1].frames.shape[0]} frames ({time.perf_counter() - t:.0f} s)",
              flush=True)
    return out


def _angle_deg(R: np.ndarray) -> float:
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--test", type=int, nargs="+", default=[10, 11])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--settle", type=float, default=5.0)
    ap.add_argument("--capacity", type=int, default=32, help="EKF map slots")
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--iterations", type=int, default=12)
    ap.add_argument("--lr", type=float, default=0.3)
    ap.add_argument("--max-decays", type=int, default=3,
                    help="step halvings on plateaus before stopping (0: the plain patience rule)")
    ap.add_argument("--patience", type=int, default=6)
    ap.add_argument("--calibration", action="store_true", help="also the mount-by-gradient part")
    ap.add_argument("--mount-error-deg", type=float, default=0.5)
    ap.add_argument("--calib-loss", default="nll", choices=("nll", "ate"))
    a = ap.parse_args()

    from bench_tune import compare_with_random_search, true_values

    from jvslam._cache import enable_compilation_cache
    from jvslam.filters import SlamConfig
    from jvslam.sim import SimConfig
    from jvslam.tune import (
        Loss,
        SlamModel,
        evaluate,
        slam_param_set,
        tune,
    )

    enable_compilation_cache()
    cfg = SlamConfig(map_capacity=a.capacity)
    truth_all = true_values(SimConfig(seed=0, duration_s=a.duration))
    truth = {k: truth_all[k] for k in PARAMS}
    start = {k: truth[k] * (10.0 if i % 2 == 0 else 0.1) for i, k in enumerate(PARAMS)}
    print(f"rendering {len(a.train)} training + {len(a.test)} held-out flights of "
          f"{a.duration:g} s", flush=True)
    train = flights(a.train, a, cfg)
    test = flights(a.test, a, cfg)
    model = SlamModel(cfg, chunk=a.chunk)
    # the other noise levels at the simulator's truth where it has one (frozen)
    init = {k: v for k, v in truth_all.items() if k in slam_param_set(cfg).names} | start
    pset = slam_param_set(cfg, initial=init, tune=list(PARAMS))
    res, rs = compare_with_random_search(
        train, test, pset, model, truth, start, list(PARAMS), a,
        f"EKF-SLAM ({a.capacity} slots), training seeds {a.train}, held-out seeds {a.test}, "
        f"{a.duration:g} s flights, loss NLL; errors after {a.settle:g} s",
    )  # fmt: skip

    if not a.calibration:
        return
    # part 2: the camera mount by gradient through the SLAM replay
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R_true = np.asarray(train[0].R_cam_from_body)
    dR = Rotation.from_rotvec(np.radians(a.mount_error_deg) * axis).as_matrix()
    R_start = R_true @ dR
    cal_set = slam_param_set(cfg, initial=init | truth, tune=["R_cam_from_body"],
                             calibration={"R_cam_from_body": R_start})
    closs = Loss.named(a.calib_loss)
    t0 = time.perf_counter()
    cres = tune(train, cal_set, model=model, loss=closs, max_iterations=a.iterations,
                learning_rate=0.002, max_step=0.005, patience=a.patience,
                max_decays=a.max_decays, progress=True)
    R_est = np.asarray(cres.values["R_cam_from_body"])
    print(f"\nmount by gradient through the SLAM replay (loss {a.calib_loss}, "
          f"{len(cres.history)} iterations, {time.perf_counter() - t0:.0f} s): error vs truth "
          f"{_angle_deg(R_true.T @ R_start):.3f} deg -> {_angle_deg(R_true.T @ R_est):.3f} deg")
    for label, R in (("start", R_start), ("tuned", R_est)):
        _, m = evaluate(test, cal_set, {"R_cam_from_body": R}, model=model, loss=closs)
        print(f"  held-out at the {label} mount: position RMSE {m['position_rmse_m']:.3f} m, "
              f"attitude RMSE {m['attitude_rmse_deg']:.3f} deg, NLL/step {m['nll_per_step']:.4f}")


if __name__ == "__main__":
    main()
