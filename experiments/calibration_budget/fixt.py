# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
"""Pair fit with the TRUE translation direction fixed vs free (translation-leak test)."""
import sys as _sys
from pathlib import Path

_sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scratch import SCRATCH  # noqa: E402

import pickle
import warnings

import numpy as np

warnings.simplefilter("ignore")
import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)
from jvslam._quaternion_np import quat_to_rotmat_np
from jvslam.calibration._camera_rotation import SOFTEN, epipolar_residuals, fit_rotation_from_rays
from jvslam.models import so3_exp, so3_log
from jvslam.sim import SimConfig, Simulation

d = pickle.load(open(SCRATCH / "seed01_flow.pkl", "rb"))
rot = d["rot"]; pt = d["phi_true"]; cam = d["cam_true"]
sim = Simulation(SimConfig.from_dict(d["cfg"]))
p, q = sim.camera_pose(d["t_frames_sim"]); R = quat_to_rotmat_np(q)
# translation direction in frame-1 camera coords: epipolar n = t x R a with R = R_c1_from_c0 -> t = c0 centre in c1
t1 = np.einsum("kji,kj->ki", R[1:], p[:-1] - p[1:])
sel = np.arange(len(pt))[::2]
def fit_fixed(a, b, w, v, iters=8):
    def resid(om):
        return epipolar_residuals(jnp.concatenate([om, v]), a, b)
    om = jnp.zeros(3)
    for soften in SOFTEN:
        e = resid(om)
        s = jnp.maximum(soften * 1.4826 * jnp.nanmedian(jnp.where(w > 0, jnp.abs(e), jnp.nan)), 2e-5)
        W = w / (1 + (e / (2.385 * s)) ** 2)
        for _ in range(iters):
            e = resid(om); J = jax.jacfwd(resid)(om)
            om = om - jnp.linalg.solve(J.T @ (W[:, None] * J) + 1e-15 * jnp.eye(3), J.T @ (W * e))
    return so3_log(so3_exp(om).T)
@jax.jit
def both(F, Wt, v):
    a, ok0 = cam.unproject(jnp.asarray(rot.centers), check_image=True)
    b, ok1 = cam.unproject(jnp.asarray(rot.centers) + F, check_image=True)
    w = jnp.where(ok0 & ok1, Wt, 0.0)
    return fit_fixed(a, b, w, v), fit_rotation_from_rays(a, b, w)["phi"]
fx, fr = [], []
for k in sel:
    a_, b_ = both(jnp.asarray(rot.flow[k]), jnp.asarray(rot.weight[k]), jnp.asarray(t1[k] / np.linalg.norm(t1[k])))
    fx.append(np.asarray(a_)); fr.append(np.asarray(b_))
fx, fr = np.array(fx), np.array(fr)
ok = ~rot.low_texture[sel]
for lab, ph in (("free t", fr), ("true t fixed", fx)):
    e = ph[ok] - pt[sel][ok]
    X = np.c_[pt[sel][ok], np.ones(ok.sum())]; A, *_ = np.linalg.lstsq(X, e, rcond=None); M = A[:3].T
    a = 0.5 * (M - M.T)
    print(f"{lab}: mean mrad {np.round(1e3*e.mean(0),3)} std {np.round(1e3*e.std(0),3)} diag {np.round(np.diag(M),4)} antisym {np.round(1e3*np.array([a[2,1],a[0,2],a[1,0]]),2)}")
pickle.dump(dict(sel=sel, fx=fx, fr=fr, t1=t1), open(SCRATCH / "fixt.pkl", "wb"))
