# ruff: noqa: E402, I001
"""Is the nominal-lens mount error the nominal lens' principal point? (docs/calibration.md)

The rotation ``R_d`` that best maps the true lens' rays onto the nominal lens' rays of the same
pixels (Kabsch over a pixel grid) is the mount rotation the nominal camera would need to see
the world as the true one does: ``R_cam_from_body`` seen through the nominal lens is
``R_d R_true``. Compares the nominal-lens estimate (the cached pairs of ``speed_variants.py``)
with ``R_true`` and with ``R_d R_true``.

    python experiments/calibration_budget/lens_equivalent.py /tmp/h5/seed01.mcap --variant 5:5:6,6,5,4,4,4
"""
import argparse
import json
import pickle
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def main() -> None:
    from jvslam._cache import cache_dir

    ap = argparse.ArgumentParser()
    ap.add_argument("flights", nargs="+", type=Path)
    ap.add_argument("--variant", default="5:5:6,6,5,4,4,4")
    ap.add_argument("--out", type=Path, default=cache_dir() / "calibration_budget")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    import jax
    import jax.numpy as jnp

    from jvslam.calibration import rotation_error_deg
    from jvslam.calibration._flight import _body_samples, _default_camera, calibrate_from_rotations
    from jvslam.io import read_mcap
    from jvslam.sim import SimConfig, make_camera

    print("| flight | R_d angle deg | nominal-lens estimate vs R_true deg | vs R_d R_true deg |")
    print("|---|---|---|---|")
    for path in a.flights:
        ds = read_mcap(path)
        truth = json.loads(ds.metadata["jvslam.sim.truth"])
        cam_t = make_camera(SimConfig.from_dict(json.loads(ds.metadata["jvslam.sim.config"])))
        cam_n = _default_camera(ds, "camera")
        u, v = np.meshgrid(np.linspace(40, 600, 15), np.linspace(40, 440, 11))
        uv = jnp.asarray(np.c_[u.ravel(), v.ravel()])
        with jax.enable_x64(True):
            rt, ok_t = cam_t.unproject(uv)
            rn, ok_n = cam_n.unproject(uv)
        ok = np.asarray(ok_t) & np.asarray(ok_n)
        rt, rn = np.asarray(rt, np.float64)[ok], np.asarray(rn, np.float64)[ok]
        U, _, Vt = np.linalg.svd(rn.T @ rt)  # rn ~ R_d rt
        R_d = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
        R_true = np.asarray(truth["R_body_from_cam"]).T
        tag = f"{path.stem}_{a.variant.replace(':', '_').replace(',', '')}_all"
        with open(a.out / f"{tag}.pkl", "rb") as f:
            d = pickle.load(f)
        rot = d["rot"]
        rot_n = type(rot)(**{**rot.__dict__, "phi": d["nom"]["phi"], "cov": d["nom"]["cov"]})
        t_ref = int(ds.streams["imu"].t_ns[0])
        kind, tb, wb = _body_samples(ds, "gyro", t_ref)
        r = calibrate_from_rotations(rot_n, tb, wb, kind)
        print(f"| {path.stem} | {rotation_error_deg(R_d, np.eye(3)):.3f} | "
              f"{rotation_error_deg(r.R_cam_from_body, R_true):.3f} | "
              f"{rotation_error_deg(r.R_cam_from_body, R_d @ R_true):.3f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
