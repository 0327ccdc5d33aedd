"""Far landmarks: the ground-plane inverse-depth prior against Civera's single guess.

Runs :func:`jvslam.filters.run_slam` twice on the same flight, ``depth_prior="ground"`` (the
default) and ``"single"`` (rho in [0, 1/d_min] at two sigma for every ray), and compares per
landmark (persistent id): how many were initialised, how many were used (RANSAC inliers) at
least ``--min-inliers`` times, split by the distance from the camera at initialisation to the
landmark's last estimate (near < 60 m <= mid < 150 m <= far), plus the position error after an
SE(3) alignment against the ground truth.

Usage::

    python experiments/slam_depth_prior.py FLIGHT.mcap [--frames N] [--min-inliers 10]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np


def _ate_se3(est: np.ndarray, gt: np.ndarray) -> float:
    mu_e, mu_g = est.mean(0), gt.mean(0)
    H = (est - mu_e).T @ (gt - mu_g)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ D @ U.T
    return float(np.sqrt(np.mean(np.sum((est @ R.T + (mu_g - R @ mu_e) - gt) ** 2, 1))))


def landmark_table(out, min_inliers: int) -> dict:
    ids = np.unique(out.lm_id[out.lm_active])
    ids = ids[ids >= 0]
    first_cam = {}
    last_xyz = {}
    n_inl = {}
    S = len(out.t)
    for k in range(S):
        act = out.lm_active[k]
        for j in np.flatnonzero(act):
            i = int(out.lm_id[k, j])
            if i not in first_cam:
                first_cam[i] = out.robot_mean[k, 0:3].copy()
            last_xyz[i] = out.lm_xyz[k, j]
            n_inl[i] = n_inl.get(i, 0) + int(out.lm_inlier[k, j])
    rows = {"near": [0, 0], "mid": [0, 0], "far": [0, 0]}
    for i in ids:
        i = int(i)
        d = float(np.linalg.norm(last_xyz[i] - first_cam[i]))
        b = "near" if d < 60 else ("mid" if d < 150 else "far")
        rows[b][0] += 1
        rows[b][1] += int(n_inl[i] >= min_inliers)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("flight")
    ap.add_argument("--frames", type=int, default=0, help="0 = all")
    ap.add_argument("--min-inliers", type=int, default=10)
    args = ap.parse_args(argv)
    from jvslam.filters import (
        CameraCalibration,
        SlamConfig,
        prepare_ins_measurements,
        run_slam,
    )
    from jvslam.io import build_replay_steps, read_mcap

    ds = read_mcap(args.flight)
    calib = CameraCalibration.from_dataset_truth(ds)
    steps = build_replay_steps(ds, t_offset_cam_to_imu=calib.t_offset_cam_to_imu)
    if args.frames:
        steps = steps.slice(0, min(args.frames, len(steps)))
    meas = prepare_ins_measurements(steps, ds.reference_lla)
    cam = ds.images["camera"]
    gt = ds.streams["gt_pose"]
    t_ns = steps.info.t0_ns + np.round(np.asarray(steps.t) * 1e9).astype(np.int64)
    p_gt = np.stack([np.interp(t_ns, gt.t_ns, gt["p_ned"][:, k]) for k in range(3)], -1)
    res = {}
    for prior in ("ground", "single"):
        cfg = dataclasses.replace(SlamConfig(), depth_prior=prior)
        out = run_slam(
            steps,
            lambda idx: np.stack([cam[int(i)] for i in idx]),
            meas,
            calib,
            cfg,
            progress=lambda a, b, p=prior: print(f"{p}: {a}/{b}", file=sys.stderr),
        )
        s = slice(len(out.t) // 5, None)
        res[prior] = (
            landmark_table(out, args.min_inliers),
            _ate_se3(out.robot_mean[s, 0:3], p_gt[s]),
            float(np.mean(out.n_active)),
            float(np.mean(out.n_inliers)),
        )
    print(
        f"landmarks initialised / used >= {args.min_inliers} times, by distance from the camera "
        "at initialisation (last estimate)"
    )
    print(f"{'prior':8s} {'near <60 m':>12s} {'mid <150 m':>12s} {'far >=150 m':>12s} "
          f"{'active':>7s} {'inliers':>8s} {'ATE SE(3) m':>12s}")
    for prior, (rows, ate, act, inl) in res.items():
        cells = " ".join(f"{rows[b][0]:5d}/{rows[b][1]:<6d}" for b in ("near", "mid", "far"))
        print(f"{prior:8s} {cells} {act:7.1f} {inl:8.1f} {ate:12.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
