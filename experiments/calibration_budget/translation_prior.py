# ruff: noqa: E402, I001
"""Mount accuracy with the pair fit's translation direction from telemetry instead of free
(docs/calibration.md, "Mount accuracy").

Per flight: the cached flow of ``speed_variants.py`` (same --out, same variant), a first
calibration with free translation directions, then each pair's direction in the camera frame
``t = R_cam_from_body R_body_from_ned v_ned`` from the FC attitude and velocity telemetry at
the pair's mid time on the telemetry clock (first-pass offset and mount), or from the
simulator's truth (upper bound); the pairs re-fitted with that direction as a prior of the
given std, and stages 2-5 again. True lens and nominal lens.

    nice -n 10 python experiments/calibration_budget/translation_prior.py /tmp/h5/seed01.mcap \\
        --variant 2:5:6,6,5,4,4,4 --std 0.02 0.005
"""
import argparse
import pickle
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scratch import load_sim_flight  # noqa: E402


def direction_in_camera(ds, stream_q, stream_v, t_ref, t_tel, R_cb, t_att=None):  # noqa: ANN001, ANN201
    """(P, 3) unit ``R_cb R_body_from_ned(t_att) v_ned(t_tel)`` (telemetry times, s since t_ref;
    ``t_att`` defaults to ``t_tel``)."""
    t_att = t_tel if t_att is None else t_att
    from jvslam.calibration._body_rotation import _qmul_np

    sq, sv = ds.streams[stream_q], ds.streams[stream_v]
    tq = (sq.t_ns - t_ref) * 1e-9
    tv = (sv.t_ns - t_ref) * 1e-9
    v = np.stack([np.interp(t_tel, tv, sv["v_ned"][:, k]) for k in range(3)], 1)
    q = np.asarray(sq["q_ned_from_body"], np.float64)
    i = np.clip(np.searchsorted(tq, t_att), 0, len(tq) - 1)  # next sample (FC: 30 ms, gt: 5 ms)
    qc = q[i] * np.array([1.0, -1, -1, -1])  # q_body_from_ned
    vq = np.concatenate([np.zeros((len(v), 1)), v], 1)
    vb = _qmul_np(_qmul_np(qc, vq), q[i])[:, 1:]
    d = vb @ np.asarray(R_cb).T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def main() -> None:
    from jvslam._cache import cache_dir

    ap = argparse.ArgumentParser()
    ap.add_argument("flights", nargs="+", type=Path)
    ap.add_argument("--variant", default="2:5:6,6,5,4,4,4")
    ap.add_argument("--window", default=None)
    ap.add_argument("--std", nargs="+", type=float, default=[0.02, 0.005])
    ap.add_argument("--out", type=Path, default=cache_dir() / "calibration_budget")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    from jvslam.calibration import rotation_error_deg
    from jvslam.calibration._flight import (
        _body_samples,
        calibrate_from_rotations,
        fit_pairs,
    )

    print("| flight | lens | translation | offset err ms | mount err deg | mount std deg |")
    print("|---|---|---|---|---|---|")
    for path in a.flights:
        ds, cam_true, cam_nom, R_true, off_true, t_ref = load_sim_flight(path)
        tag = f"{path.stem}_{a.variant.replace(':', '_').replace(',', '')}_{a.window or 'all'}"
        with open(a.out / f"{tag}.pkl", "rb") as f:
            rot = pickle.load(f)["rot"]
        kind, tb, wb = _body_samples(ds, "gyro", t_ref)
        for lens, cam in (("true", cam_true), ("nominal", cam_nom)):
            base = fit_pairs(cam, rot.centers, rot.flow, rot.weight, derivative=False)
            r0 = type(rot)(**{**rot.__dict__, "phi": base["phi"], "cov": base["cov"]})
            res = calibrate_from_rotations(r0, tb, wb, kind)

            def row(label, r, lens=lens, name=path.stem, off_true=off_true, R_true=R_true):  # noqa: ANN001, ANN202
                print(f"| {name} | {lens} | {label} | "
                      f"{(r.t_offset_cam_to_imu - off_true) * 1e3:+.3f} | "
                      f"{rotation_error_deg(r.R_cam_from_body, R_true):.3f} | "
                      f"{np.degrees(np.max(r.rotation_std)):.3f} |", flush=True)  # fmt: skip

            row("free (per pair)", res)
            # t is expressed in camera frame 1 (b . (t x R a), R = R_c1_from_c0): the attitude
            # at the pair's second frame, the velocity at its mid time (the chord direction)
            tm = 0.5 * (rot.t0_cam + rot.t1_cam)
            srcs = {
                "telemetry (FC attitude, FC velocity)": direction_in_camera(
                    ds, "fc_attitude", "fc_velocity", t_ref, tm + res.t_offset_cam_to_imu,
                    res.R_cam_from_body, rot.t1_cam + res.t_offset_cam_to_imu),
                "truth (gt pose, velocity, mount)": direction_in_camera(
                    ds, "gt_pose", "gt_velocity", t_ref, tm + off_true, R_true,
                    rot.t1_cam + off_true),
            }  # fmt: skip
            for label, tp in srcs.items():
                for sd in a.std:
                    fp = fit_pairs(cam, rot.centers, rot.flow, rot.weight, derivative=False,
                                   t_prior=tp, t_prior_std=sd)  # fmt: skip
                    r1 = type(rot)(**{**rot.__dict__, "phi": fp["phi"], "cov": fp["cov"]})
                    try:
                        row(f"{label}, std {sd * 1e3:.0f} mrad",
                            calibrate_from_rotations(r1, tb, wb, kind))
                    except Exception as e:  # noqa: BLE001 - reported
                        print(f"| {path.stem} | {lens} | {label} {sd} | error {e} |")


if __name__ == "__main__":
    main()
