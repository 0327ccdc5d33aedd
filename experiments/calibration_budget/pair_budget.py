# ruff: noqa: E402, I001
"""Gyro path: how much of the mount error is the flow's per-pair rotations (docs/calibration.md).

For flights with saved pair rotations (``acceptance_seeds.py --save-rotations DIR``, gyro:
``seedNN_gyro_rot.pkl``, pairs as ``calibrate_flight``, true lens): the per-pair camera rotation
error against the simulator's exact camera rotation (``R_cb Log(R_b0_from_b1)`` from
``gt_pose`` at the pair times shifted by the true offset) per camera axis (mean, std, the fit's
predicted std, least-squares scale est/true), and stages 2-5 on the flow rotations and on the
exact ones (what the estimator alone leaves), and the flow estimate from each third of the
flight alone (is the error spread over the flight or one phase of it?).

    python experiments/calibration_budget/pair_budget.py /tmp/h5/seed05.mcap --rotations /tmp/att9
"""

import argparse
import dataclasses
import pickle
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("flights", nargs="+", type=Path)
    ap.add_argument("--rotations", type=Path, required=True)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    from attitude_bound import rel, slerp_at
    from jvslam.calibration import rotation_error_deg
    from jvslam.calibration._flight import _body_samples, calibrate_from_rotations, so3_log_np
    from jvslam.io import read_mcap

    for path in a.flights:
        d = pickle.load(open(a.rotations / f"{path.stem}_gyro_rot.pkl", "rb"))
        ds = read_mcap(path)
        rot, truth = d["rot"], d["truth"]
        R_cb = np.asarray(truth["R_body_from_cam"]).T
        off = truth["t_offset_cam_to_imu"]
        gt = ds.streams["gt_pose"]
        t_gt = (gt.t_ns - d["t_ref_ns"]) * 1e-9
        q_gt = np.asarray(gt["q_ned_from_body"], np.float64)
        pb = rel(slerp_at(t_gt, q_gt, rot.t0_cam + off), slerp_at(t_gt, q_gt, rot.t1_cam + off))
        phi_true = pb @ R_cb.T
        use = ~rot.low_texture & np.all(np.isfinite(rot.phi), axis=1)
        err = (rot.phi - phi_true)[use]
        pred = np.sqrt(np.nanmedian(np.diagonal(rot.cov[use], axis1=1, axis2=2), axis=0))
        pt = phi_true[use]
        scale = np.sum(rot.phi[use] * pt, 0) / np.sum(pt * pt, 0)
        print(f"{path.stem}: {use.sum()} pairs; per camera axis x, y, z: mean err "
              f"{np.round(err.mean(0) * 1e3, 3)} mrad, std {np.round(err.std(0) * 1e3, 3)}, "
              f"predicted {np.round(pred * 1e3, 3)}, scale est/true {np.round(scale, 4)}")  # fmt: skip
        kind, tb, wb = _body_samples(ds, "gyro", d["t_ref_ns"])
        for lab, r_in in (("flow", rot), ("exact camera rotations", dataclasses.replace(
                rot, phi=phi_true))):  # fmt: skip
            r = calibrate_from_rotations(r_in, tb, wb, kind)
            print(f"  {lab}: offset err {(r.t_offset_cam_to_imu - off) * 1e3:+.3f} ms, mount err "
                  f"{rotation_error_deg(r.R_cam_from_body, R_cb):.3f} deg (std "
                  f"{np.degrees(np.max(r.rotation_std)):.3f}), error vector (camera axes) "
                  f"{np.round(np.degrees(so3_log_np(r.R_cam_from_body @ R_cb.T)), 3)} deg",
                  flush=True)  # fmt: skip
        # the flow estimate from each third of the flight alone (~20 s of a 60 s flight)
        P = rot.phi.shape[0]
        thirds = []
        for k in range(3):
            other = np.ones(P, bool)
            other[k * P // 3 : (k + 1) * P // 3] = False
            r = calibrate_from_rotations(
                dataclasses.replace(rot, low_texture=rot.low_texture | other), tb, wb, kind
            )
            thirds.append(np.degrees(so3_log_np(r.R_cam_from_body @ R_cb.T)))
        print(f"  flow, each third alone: mount error vectors {np.round(thirds, 3).tolist()} deg",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
