# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
import json
import time
import warnings

import sys

import numpy as np

from jvslam.calibration import calibrate_flight, rotation_error_deg
from jvslam.io import read_mcap

from jvslam._cache import cache_dir

p = sys.argv[1] if len(sys.argv) > 1 else str(cache_dir() / "default-flight-v0.1.0-seed7-30s.mcap")
ds = read_mcap(p)
truth = json.loads(ds.metadata["jvslam.sim.truth"])
t = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    r = calibrate_flight(ds)
print(f"total {time.perf_counter()-t:.0f} s; timings {({k: round(v,1) for k,v in r.timings_s.items()})}")
print(f"offset err {(r.t_offset_cam_to_imu-truth['t_offset_cam_to_imu'])*1e3:+.3f} ms std {r.t_offset_std*1e3:.3f}; mount err {rotation_error_deg(r.R_cam_from_body, np.asarray(truth['R_body_from_cam']).T):.3f} deg; used {r.n_used}/{r.n_pairs} low {r.n_low_texture}")
print(r.warnings)
