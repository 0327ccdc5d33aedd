# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
import sys as _sys
from pathlib import Path

_sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scratch import SCRATCH  # noqa: E402

import pickle
import sys
import warnings

import numpy as np

warnings.simplefilter("ignore")
from jvslam.calibration._flight import fit_pairs

d = pickle.load(open(SCRATCH / "seed01_flow.pkl", "rb")); x = pickle.load(open(SCRATCH / "seed01_exact_20_32.pkl", "rb"))
ks = x["ks"]; pt = d["phi_true"][ks]; ex = x["exact"]
for name in sys.argv[1:]:
    f = pickle.load(open(SCRATCH / f"flowcfg_{name}.pkl", "rb"))
    for cut in (0, 240, 300, 360):
        for src in ("est", "exact") if cut in (0, 300) else ("est",):
            W = np.where(f["C"][None, :, 1] >= cut, f["W"], 0.0)
            F = f["F"] if src == "est" else np.nan_to_num(ex)
            if src == "exact": W = np.where(np.isfinite(ex).all(-1), W, 0)
            r = fit_pairs(d["cam_true"], f["C"], F, W)
            ok = r["n_used"] >= 20
            ee = r["phi"] - pt
            s = [np.sum(r["phi"][ok, k] * pt[ok, k]) / np.sum(pt[ok, k] ** 2) for k in range(3)]
            print(f"[{name}] {src:5s} rows>={cut}: pairs {ok.sum()} mean mrad {np.round(1e3*ee[ok].mean(0),3)} std {np.round(1e3*ee[ok].std(0),3)} scale {np.round(s,4)} pred std {np.round(1e3*np.sqrt(np.median(np.diagonal(r['cov'][ok],axis1=1,axis2=2),0)),3)}")
