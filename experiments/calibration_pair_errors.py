"""Where the flight calibration's error comes from: per-pair camera rotations from the flow
against the simulator's true camera rotations, and the estimate from the true rotations.

    nice -n 10 python experiments/calibration_pair_errors.py /tmp/h5/seed01.mcap 20 30

Prints the mean / std of the per-pair rotation error (camera axes, mrad) with the predicted std,
the per-axis scale of estimated vs true rotation, and calibrate_from_rotations on (a) the flow
rotations with the TRUE lens and (b) the true rotations (stages 2-5 alone).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    from jvslam.calibration import rotation_error_deg
    from jvslam.calibration._body_rotation import _qlog_np, _qmul_np
    from jvslam.calibration._flight import _body_samples, calibrate_from_rotations, camera_rotations
    from jvslam.io import read_mcap
    from jvslam.sim import SimConfig, Simulation, make_camera

    path, w0, w1 = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    ds = read_mcap(path)
    cfg = SimConfig.from_dict(json.loads(ds.metadata["jvslam.sim.config"]))
    truth = json.loads(ds.metadata["jvslam.sim.truth"])
    sim = Simulation(cfg)
    cam_true = make_camera(cfg)
    t_ref = int(ds.streams["imu"].t_ns[0])
    images = ds.images["camera"]
    rel = (images.t_ns - images.t_ns[0]) * 1e-9
    idx = np.flatnonzero((rel >= w0) & (rel <= w1))
    t = time.perf_counter()
    rot = camera_rotations(images, cam_true, t_ref, idx)
    print(f"flow + pair fits: {time.perf_counter() - t:.1f} s ({len(idx)} frames)")
    out = sim.camera_pose(sim.t_frames[idx])
    q = [o for o in out if np.shape(o)[-1] == 4][0]
    phi_true = _qlog_np(_qmul_np(q[:-1] * np.array([1.0, -1, -1, -1]), q[1:]))
    e = rot.phi - phi_true
    ok = ~rot.low_texture
    pred = np.sqrt(np.median(np.diagonal(rot.cov, axis1=1, axis2=2)[ok], 0))
    print("| camera axis | mean error mrad | std mrad | predicted std mrad | scale est/true |")
    print("|---|---|---|---|---|")
    for k in range(3):
        s = np.sum(rot.phi[ok, k] * phi_true[ok, k]) / np.sum(phi_true[ok, k] ** 2)
        print(f"| {'xyz'[k]} | {1e3 * e[ok, k].mean():+.3f} | {1e3 * e[ok, k].std():.3f} | "
              f"{1e3 * pred[k]:.3f} | {s:.4f} |")
    kind, tb, wb = _body_samples(ds, "gyro", t_ref)
    R_true = np.asarray(truth["R_body_from_cam"]).T
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for label, r_in in (("flow rotations, true lens", rot),
                            ("true rotations", dataclasses.replace(rot, phi=phi_true))):
            r = calibrate_from_rotations(r_in, tb, wb, kind, camera=cam_true)
            print(f"{label}: offset error {(r.t_offset_cam_to_imu - truth['t_offset_cam_to_imu']) * 1e3:+.3f} ms, "
                  f"mount error {rotation_error_deg(r.R_cam_from_body, R_true):.3f} deg, "
                  f"bias {np.round(r.gyro_bias, 5)} (true {np.round(truth['imu_gyro_bias_initial'], 5)})")


if __name__ == "__main__":
    main()
