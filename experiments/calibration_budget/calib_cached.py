# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
"""calibrate_from_rotations on cached pair rotations: flow (true lens / nominal) and truth."""
import dataclasses
import pickle
import sys
import time
import warnings

import numpy as np

warnings.simplefilter("ignore")
from jvslam.calibration import rotation_error_deg
from jvslam.calibration._flight import calibrate_from_rotations


def run(path, variants=("true_lens", "truth", "nominal")):
    d = pickle.load(open(path, "rb")); truth = d["truth"]
    R_true = np.asarray(truth["R_body_from_cam"]).T
    rot = d["rot"]
    rows = []
    for v in variants:
        if v == "true_lens": r_in, cam = rot, d["cam_true"]
        elif v == "truth": r_in, cam = dataclasses.replace(rot, phi=d["phi_true"]), d["cam_true"]
        elif v == "nominal": r_in, cam = dataclasses.replace(rot, phi=d["nom"]["phi"], cov=d["nom"]["cov"], dphi_dscale=d["nom"]["dphi"]), d["cam_nom"]
        elif v == "nominal_focal": r_in, cam = dataclasses.replace(rot, phi=d["nom"]["phi"], cov=d["nom"]["cov"], dphi_dscale=d["nom"]["dphi"]), d["cam_nom"]
        elif isinstance(v, tuple): r_in, cam = v[1], d["cam_true"]; v = v[0]
        t = time.perf_counter()
        r = calibrate_from_rotations(r_in, d["tb"], d["wb"], "gyro", camera=cam, refine_focal=(v == "nominal_focal"))
        rows.append((path.split("/")[-1][:6], v, (r.t_offset_cam_to_imu - truth["t_offset_cam_to_imu"]) * 1e3, r.t_offset_std * 1e3,
                     rotation_error_deg(r.R_cam_from_body, R_true), np.degrees(r.rotation_std.max()), r.focal_scale, r.n_used, time.perf_counter() - t))
        print("%s %-14s offset err %+.3f ms (std %.3f)  mount err %.3f deg (std max %.3f)  focal %.4f used %d  %.0fs" % rows[-1], flush=True)
    return rows
if __name__ == "__main__":
    for p in sys.argv[1:]:
        run(p)
