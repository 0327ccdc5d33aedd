# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
"""Cache flow + pair rotations (true lens and nominal lens) + true camera rotations per flight."""
import sys as _sys
from pathlib import Path

_sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scratch import SCRATCH  # noqa: E402

import json
import os
import pickle
import sys
import time

import numpy as np

from jvslam.calibration._body_rotation import _qlog_np, _qmul_np
from jvslam.calibration._flight import _body_samples, _default_camera, camera_rotations, fit_pairs
from jvslam.io import read_mcap
from jvslam.sim import SimConfig, Simulation, make_camera

for path in sys.argv[1:]:
    out = SCRATCH / (Path(path).stem + "_flow" + os.environ.get("TAG", "") + ".pkl")
    ds = read_mcap(path)
    cfg = SimConfig.from_dict(json.loads(ds.metadata["jvslam.sim.config"]))
    truth = json.loads(ds.metadata["jvslam.sim.truth"])
    sim = Simulation(cfg)
    cam_true = make_camera(cfg)
    cam_nom = _default_camera(ds, "camera")
    t_ref = int(ds.streams["imu"].t_ns[0])
    images = ds.images["camera"]
    idx = np.arange(len(images))
    t = time.perf_counter()
    import os; gi = tuple(int(v) for v in os.environ["GN"].split(",")) if os.environ.get("GN") else None
    rot = camera_rotations(images, cam_true, t_ref, idx, gn_iters=gi)
    tf = time.perf_counter() - t
    q = [o for o in sim.camera_pose(sim.t_frames[idx]) if np.shape(o)[-1] == 4][0]
    phi_true = _qlog_np(_qmul_np(q[:-1] * np.array([1.0, -1, -1, -1]), q[1:]))
    kind, tb, wb = _body_samples(ds, "gyro", t_ref)
    ka, ta, wa = _body_samples(ds, "fc_attitude", t_ref)
    nom = fit_pairs(cam_nom, rot.centers, rot.flow, rot.weight)
    pickle.dump(dict(rot=rot, phi_true=phi_true, tb=tb, wb=wb, ta=ta, wa=wa, cam_true=cam_true,
                     cam_nom=cam_nom, nom=nom, truth=truth, cfg=json.loads(ds.metadata["jvslam.sim.config"]),
                     t_frames_sim=np.asarray(sim.t_frames[idx]), t_ref=t_ref, t_img_ns=images.t_ns), open(out, "wb"))
    print(path, f"flow {tf:.0f} s", len(idx), flush=True)
