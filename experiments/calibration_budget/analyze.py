# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
"""Per-pair rotation errors vs truth on cached flow: where does the error come from."""
import pickle
import sys

import numpy as np

from jvslam._quaternion_np import quat_to_rotmat_np
from jvslam.sim import SimConfig, Simulation

d = pickle.load(open(sys.argv[1], "rb"))
w0, w1 = (float(sys.argv[2]), float(sys.argv[3])) if len(sys.argv) > 3 else (0, 1e9)
rot = d["rot"]; pt = d["phi_true"]
sim = Simulation(SimConfig.from_dict(d["cfg"]))
tfr = d["t_frames_sim"]
p, q = sim.camera_pose(tfr)
Rnc = quat_to_rotmat_np(q)  # R_ned_from_cam
# translation of frame-1 camera centre in frame-0 camera coords
t01 = np.einsum("kji,kj->ki", Rnc[:-1], p[1:] - p[:-1])
rel = tfr[:-1] - tfr[0]
sel = (rel >= w0) & (rel <= w1)
ok = ~rot.low_texture & np.isfinite(rot.cov.reshape(len(rot.cov), -1)).all(1) & sel
def stats(phi, label):
    e = phi - pt
    print(f"-- {label}: pairs {ok.sum()}")
    print("axis | mean mrad | std mrad | scale est/true | corr(e, t_dir)")
    for k in range(3):
        s = np.sum(phi[ok, k] * pt[ok, k]) / np.sum(pt[ok, k] ** 2)
        tn = t01 / np.linalg.norm(t01, axis=1, keepdims=True)
        print(f"{'xyz'[k]} | {1e3*e[ok,k].mean():+.3f} | {1e3*e[ok,k].std():.3f} | {s:.4f} | "
              + " ".join(f"{np.corrcoef(e[ok,k], tn[ok,j])[0,1]:+.2f}" for j in range(3)))
    # least squares e = A phi_true + b
    X = np.c_[pt[ok], np.ones(ok.sum())]
    A, *_ = np.linalg.lstsq(X, e[ok], rcond=None)
    print("e ~ M phi_true + b: M^T=\n", np.round(A[:3].T, 4), "\n b mrad", np.round(1e3 * A[3], 3))
    return e
print("mean |t01| m", np.linalg.norm(t01[ok], axis=1).mean(), "mean t dir cam", np.round((t01/np.linalg.norm(t01,axis=1,keepdims=True))[ok].mean(0), 3))
print("rms true rot per axis mrad", np.round(1e3*np.sqrt((pt[ok]**2).mean(0)), 2))
stats(rot.phi, "flow, true lens")
if "nom" in d:
    stats(d["nom"]["phi"], "flow, nominal lens")
