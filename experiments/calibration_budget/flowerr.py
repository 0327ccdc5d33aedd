# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
import pickle
import sys
import warnings

import numpy as np

warnings.simplefilter("ignore")
from jvslam.calibration._flight import fit_pairs

d = pickle.load(open(sys.argv[1], "rb")); x = pickle.load(open(sys.argv[2], "rb"))
rot = d["rot"]; ks = x["ks"]; ex = x["exact"]; pt = d["phi_true"][ks]
fl = rot.flow[ks]; wt = rot.weight[ks]; C = rot.centers
use = (wt > 0) & np.isfinite(ex).all(-1)
err = fl - ex
print("windows used", use.sum(), "of", use.size)
e = err[use]
print("flow err mean px", e.mean(0).round(4), "std", e.std(0).round(4), "median abs", np.median(np.abs(e), 0).round(4))
mag = np.linalg.norm(ex[use], axis=1)
print("flow mag mean", mag.mean().round(2))
# regression of flow error on exact flow (scale)
for k in range(2):
    s = np.sum(fl[use][:, k] * ex[use][:, k]) / np.sum(ex[use][:, k] ** 2)
    print("flow scale axis", k, round(s, 5))
# by image row band
rows = np.broadcast_to(C[None, :, 1], use.shape)[use]; cols = np.broadcast_to(C[None, :, 0], use.shape)[use]
for lo in range(0, 480, 60):
    m = (rows >= lo) & (rows < lo + 60)
    if m.sum():
        ss = [np.sum(e[m][:, k] * ex[use][m][:, k]) / np.sum(ex[use][m][:, k] ** 2) for k in range(2)]
        print(f"rows {lo:3d}-{lo+60:3d}: n {m.sum():5d} mean err {e[m].mean(0).round(4)} rel scale err {np.round(ss,4)} depth {np.median(np.broadcast_to(x['depths'][:, :, None], use.shape + (1,))[..., 0][use][m]):.0f}")
# fits
wz = np.where(use, wt, 0.0)
exf = np.nan_to_num(ex)
cam = d["cam_true"]
for label, flow in (("est flow (same windows)", fl), ("exact flow", exf)):
    r = fit_pairs(cam, C, flow, wz)
    ee = r["phi"] - pt
    ok = r["n_used"] > 64
    sc = [np.sum(r["phi"][ok, k] * pt[ok, k]) / np.sum(pt[ok, k] ** 2) for k in range(3)]
    X = np.c_[pt[ok], np.ones(ok.sum())]
    A, *_ = np.linalg.lstsq(X, ee[ok], rcond=None)
    print(f"{label}: pairs {ok.sum()} mean mrad {np.round(1e3*ee[ok].mean(0),3)} std {np.round(1e3*ee[ok].std(0),3)} scale {np.round(sc,4)}\n M=\n{np.round(A[:3].T,4)}")
