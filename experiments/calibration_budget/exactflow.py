# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
"""Exact flow at the window centres from the simulator's depth and poses, for a window of pairs:
flow error of the estimated flow, and the pair fit on exact flow (fit-only error)."""
import pickle
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jvslam._quaternion_np import quat_to_rotmat_np
from jvslam.sim import SimConfig, Simulation
from jvslam.sim._scene import render_frame

d = pickle.load(open(sys.argv[1], "rb"))
w0, w1 = float(sys.argv[2]), float(sys.argv[3])
out = sys.argv[4]
rot = d["rot"]; cam = d["cam_true"]
sim = Simulation(SimConfig.from_dict(d["cfg"]))
tfr = d["t_frames_sim"]
rel = tfr - tfr[0]
ks = np.flatnonzero((rel[:-1] >= w0) & (rel[:-1] <= w1))
p, q = sim.camera_pose(tfr)
R = quat_to_rotmat_np(q)
C = rot.centers
t = time.perf_counter()
exact = np.full((len(ks),) + C.shape, np.nan)
depths = np.zeros((len(ks), C.shape[0]))
with jax.enable_x64(True):
    for j, k in enumerate(ks):
        _, dep = render_frame(sim.scene, sim.camera, p[k], q[k])
        # bilinear depth at the centres
        x, y = C[:, 0], C[:, 1]
        x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - x0, y - y0
        z = (dep[y0, x0] * (1 - fx) * (1 - fy) + dep[y0, x0 + 1] * fx * (1 - fy)
             + dep[y0 + 1, x0] * (1 - fx) * fy + dep[y0 + 1, x0 + 1] * fx * fy)
        depths[j] = z
        P0, ok0 = cam.unproject_to_point(jnp.asarray(C), jnp.asarray(z))
        Pn = np.asarray(P0) @ R[k].T + p[k]
        P1 = (Pn - p[k + 1]) @ R[k + 1]
        uv1, ok1 = cam.project(jnp.asarray(P1), check_image=True)
        ex = np.asarray(uv1) - C
        ex[~(np.asarray(ok0) & np.asarray(ok1) & np.isfinite(z))] = np.nan
        exact[j] = ex
print(f"rendered {len(ks)} depths in {time.perf_counter()-t:.0f} s")
pickle.dump(dict(ks=ks, exact=exact, depths=depths), open(out, "wb"))
