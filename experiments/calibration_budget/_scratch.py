"""Scratch folder of the calibration-budget diagnostics: ``$JVSLAM_CALIB_SCRATCH``, else
``<jvslam cache>/calibration_budget`` (``jvslam._cache.cache_dir``; was /tmp/cal)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def scratch_dir() -> Path:
    env = os.environ.get("JVSLAM_CALIB_SCRATCH")
    if env:
        d = Path(env).expanduser()
    else:
        from jvslam._cache import cache_dir

        d = cache_dir() / "calibration_budget"
    d.mkdir(parents=True, exist_ok=True)
    return d


SCRATCH = scratch_dir()


def load_sim_flight(path: Path):  # noqa: ANN201
    """A simulated flight and its calibration truth: ``(ds, cam_true, cam_nominal, R_true
    (R_cam_from_body), t_offset_true (s), t_ref_ns of the first IMU sample)``."""
    import json

    import numpy as np

    from jvslam.calibration._flight import _default_camera
    from jvslam.io import read_mcap
    from jvslam.sim import SimConfig, make_camera

    ds = read_mcap(path)
    truth = json.loads(ds.metadata["jvslam.sim.truth"])
    cam_true = make_camera(SimConfig.from_dict(json.loads(ds.metadata["jvslam.sim.config"])))
    cam_nom = _default_camera(ds, "camera")
    R_true = np.asarray(truth["R_body_from_cam"]).T
    t_ref = int(ds.streams["imu"].t_ns[0])
    return ds, cam_true, cam_nom, R_true, truth["t_offset_cam_to_imu"], t_ref
