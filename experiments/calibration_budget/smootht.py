# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
import pickle
import sys
import warnings

import numpy as np

warnings.simplefilter("ignore")
import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)
from jvslam.calibration._camera_rotation import fit_rotation_from_rays

d = pickle.load(open(sys.argv[1], "rb"))
rot = d["rot"]; cam = d["cam_true"]
@jax.jit
def tfit(F, Wt):
    a, ok0 = cam.unproject(jnp.asarray(rot.centers), check_image=True)
    b, ok1 = cam.unproject(jnp.asarray(rot.centers) + F, check_image=True)
    return fit_rotation_from_rays(a, b, jnp.where(ok0 & ok1, Wt, 0.0))["t"]
T = np.array([np.asarray(tfit(jnp.asarray(rot.flow[k]), jnp.asarray(rot.weight[k]))) for k in range(len(rot.flow))])
T *= np.sign(T[:, 2:3])
tm = 0.5 * (rot.t0_cam + rot.t1_cam)
ok = ~rot.low_texture
def smooth(T, half):
    S = np.zeros_like(T)
    for k in range(len(T)):
        m = ok & (np.abs(tm - tm[k]) <= half)
        if m.sum() < 3: m = ok
        # robust: median then mean of those within 3 MAD
        med = np.median(T[m], 0)
        S[k] = med / np.linalg.norm(med)
    return S
out = {"T": T}
if "t1" in sys.argv[2:] or True:
    try:
        from jvslam._quaternion_np import quat_to_rotmat_np
        from jvslam.sim import SimConfig, Simulation
        sim = Simulation(SimConfig.from_dict(d["cfg"]))
        p, q = sim.camera_pose(d["t_frames_sim"]); R = quat_to_rotmat_np(q)
        t1 = np.einsum("kji,kj->ki", R[1:], p[:-1] - p[1:]); t1 /= np.linalg.norm(t1, axis=1, keepdims=True); t1 *= np.sign(t1[:, 2:3])
        print("true t cam mean", t1.mean(0).round(4), "std mrad", (1e3*t1.std(0)).round(1))
        print("free-fit t err std mrad", (1e3*(T[ok]-t1[ok]).std(0)).round(1), "mean", (1e3*(T[ok]-t1[ok]).mean(0)).round(1))
        for half in (0.25, 0.5, 1.0, 2.0):
            S = smooth(T, half); out[half] = S
            print(f"smoothed +-{half}s t err std mrad", (1e3*(S[ok]-t1[ok]).std(0)).round(1), "mean", (1e3*(S[ok]-t1[ok]).mean(0)).round(1))
        out["t1"] = t1
    except Exception as e:
        print(e)
pickle.dump(out, open(sys.argv[1].replace("_flow.pkl", "_t.pkl"), "wb"))
