"""Per-sensor normalised innovation squared of the EKF-SLAM next to the aided INS, both at the
simulator's true noise levels (``bench_tune.true_values``), on simulated flights.

A sensor whose NIS mean differs between the two filters shows a mismatch of the SLAM's own
model in that channel (docs/tuning.md, "Recovery after the two model fixes (session 11)").
Expected means: the sensor's dof (GPS 3, GPS velocity 3, FC attitude 3, baro 1); the first
5 s are left out.

    nice -n 10 python experiments/slam_sensor_nis.py --seeds 0 1 --duration 20
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

NAMES = ("gps", "gps_vel", "attitude", "baro", "vision")


def _row(label: str, nis: np.ndarray, late: np.ndarray) -> str:
    cells = []
    for j in range(nis.shape[1]):
        m = (nis[:, j] > 0) & late
        v = nis[m, j]
        cells.append(f"{np.mean(v):.2f} ({m.sum()})" if m.any() else "-")
    return f"| {label} | " + " | ".join(cells + ["-"] * (5 - len(cells))) + " |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--capacity", type=int, default=32)
    ap.add_argument("--variants", default='{"SLAM": {}, "SLAM without vision": {"max_search": 0}}',
                    help="JSON: name -> SlamConfig overrides")  # fmt: skip
    a = ap.parse_args()
    from bench_tune import true_values

    from jvslam._cache import enable_compilation_cache
    from jvslam.filters import (
        CameraCalibration,
        SlamConfig,
        prepare_ins_measurements,
        run_ins,
    )
    from jvslam.io import build_replay_steps
    from jvslam.pipeline._run import run_flight
    from jvslam.sim import SimConfig, Simulation

    enable_compilation_cache()
    tv = true_values(SimConfig(seed=0, duration_s=a.duration))
    truth = {f"ins_{k}": v for k, v in tv.items() if hasattr(SlamConfig(), f"ins_{k}")}
    print("| filter, seed | " + " | ".join(f"{n} NIS mean (n)" for n in NAMES) + " |")
    print("|---" * 6 + "|")
    for s in a.seeds:
        ds = Simulation(SimConfig(seed=s, duration_s=a.duration)).dataset()
        calib = CameraCalibration.from_dataset_truth(ds)
        steps = build_replay_steps(ds, t_offset_cam_to_imu=float(calib.t_offset_cam_to_imu))
        meas = prepare_ins_measurements(steps, ds.reference_lla)
        cfg0 = SlamConfig(map_capacity=a.capacity).replace(**truth)
        t = np.asarray(steps.t)
        late = t - t[0] > 5.0
        ins = run_ins(steps, meas, cfg0.ins_noise())
        print(_row(f"INS, seed {s}", np.asarray(ins.nis), late), flush=True)
        for name, kw in json.loads(a.variants).items():
            dump = os.path.join(tempfile.mkdtemp(), "run.pkl")
            os.environ["JVSLAM_RUN_DUMP"] = dump
            run_flight(ds, calibration="truth", config=cfg0.replace(**kw), out_dir=None,
                       foxglove=False, plots=False, progress=False, log=lambda m: None)  # fmt: skip
            del os.environ["JVSLAM_RUN_DUMP"]
            with open(dump, "rb") as fh:
                out = pickle.load(fh)["out"]
            print(_row(f"{name}, seed {s}", np.asarray(out.nis), late), flush=True)


if __name__ == "__main__":
    main()
