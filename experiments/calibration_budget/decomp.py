# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
from pathlib import Path
import dataclasses
import pickle
import sys
import warnings

import numpy as np

warnings.simplefilter("ignore")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from calib_cached import run

path = sys.argv[1]
d = pickle.load(open(path, "rb")); rot = d["rot"]; pt = d["phi_true"]
ok = ~rot.low_texture & np.isfinite(rot.cov.reshape(len(rot.cov), -1)).all(1)
e = rot.phi - pt
X = np.c_[pt[ok], np.ones(ok.sum())]
A, *_ = np.linalg.lstsq(X, e[ok], rcond=None)
M, b = A[:3].T, A[3]
print("M=\n", np.round(M, 4), "\nb", b)
lin = pt @ M.T + b
S = np.diag(np.diag(M))
Ma = 0.5 * (M - M.T)
Ms = 0.5 * (M + M.T) - S
v = [("scale_only", dataclasses.replace(rot, phi=pt + pt @ S.T)),
     ("antisym_only", dataclasses.replace(rot, phi=pt + pt @ Ma.T)),
     ("sym_offdiag", dataclasses.replace(rot, phi=pt + pt @ Ms.T)),
     ("linear+b", dataclasses.replace(rot, phi=pt + lin)),
     ("noise_only", dataclasses.replace(rot, phi=pt + (e - lin)))]
run(path, variants=tuple(v))
