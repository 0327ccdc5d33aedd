"""EKF-SLAM step time vs map size, next to a dense numpy EKF update of the same state size.

For each map capacity L (50..500 landmark slots, state n = robot states + 6 L) runs
:func:`jvslam.filters.run_slam` over the first frames of a flight (the map fills within a few
dozen frames: up to ``max_new_per_step`` new landmarks per frame) and reports the median step
time over the frames whose map is at least 80 % full, with a breakdown from ablations in the
same run:

- ``full``: the whole step (propagation, telemetry, prediction, active search, RANSAC, update,
  map management);
- ``no vision``: the same configuration with ``max_search = 0`` (prediction and map
  management still run, no search and no visual update): ``full - no vision`` is the cost of
  active search + RANSAC + the visual update;
- ``search``: the active search alone (the host matcher on the same frame for the same
  number of landmarks, pyramid / half-resolution image included), timed outside the scan;
- ``inliers``: mean RANSAC inliers per frame, ``lost``: share of the frames with the vision
  paused (low altitude) or lost (no RANSAC consensus), over the same frames;
- ``dense numpy``: one EKF update ``P - K S K^T`` with a *dense* H (2 k rows, k = searched
  landmarks, n columns) at the same n, numpy/OpenBLAS (one thread) in the same process (the reference
  implementation: what an EKF that ignores H's block structure costs for the update alone).

Usage::

    python experiments/bench_slam_speed.py [FLIGHT.mcap] [--capacities 50,100,200,300,500]
        [--frames 120] [--repeats R]

With ``--repeats R`` each capacity runs R interleaved rounds (full, no vision, dense update):
the machine's speed moves by up to half within minutes, so the table shows the median round
and the spread of the full step and of its ratio to the dense update is printed after it.

Without a flight it uses the demo's cached default flight (rendered on first use).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def dense_update_ms(n: int, m: int, repeats: int = 5) -> float:
    """Best of ``repeats`` dense updates, numpy with OpenBLAS on one thread (as the filter's
    own BLAS: on the loaded 2-core machine its threads spin-wait, 0.8 -> 17 ms at n = 330)."""
    from jvslam.filters._blas import single_threaded_blas

    with single_threaded_blas():
        return _dense_update_ms(n, m, repeats)


def _dense_update_ms(n: int, m: int, repeats: int) -> float:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(n, n)) / np.sqrt(n)
    P = A @ A.T + np.eye(n)
    H = rng.normal(size=(m, n))
    R = np.eye(m)
    r = rng.normal(size=m)
    x = np.zeros(n)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        PHt = P @ H.T
        S = H @ PHt + R
        c = np.linalg.cholesky(S)
        K = np.linalg.solve(c.T, np.linalg.solve(c, PHt.T)).T
        x1 = x + K @ r
        P1 = P - K @ S @ K.T
        P1 = 0.5 * (P1 + P1.T)
        best = min(best, time.perf_counter() - t)
    _ = x1
    return best * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("flight", nargs="?", type=Path, default=None)
    ap.add_argument("--capacities", default="50,100,200,300,500")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument(
        "--repeats", type=int, default=1,
        help="rounds per capacity (full, no vision and the dense update interleaved in each); "
        "the table shows the median round and the min-max range, the ratio per round",
    )
    ap.add_argument(
        "--no-agl-from-gps", dest="agl_from_gps", action="store_false",
        help="start with the default initial_agl_m (the session 7 / 8 runs: vision lost)",
    )
    args = ap.parse_args()

    import dataclasses

    from jvslam._status import Status
    from jvslam.filters import (
        CameraCalibration,
        SlamConfig,
        prepare_ins_measurements,
        run_slam,
        slam_layout,
    )
    from jvslam.filters._matching import match_patches_host
    from jvslam.io import build_replay_steps, load_frames, read_mcap

    if args.flight is None:
        from jvslam.cli._demo_cmd import _default_flight

        args.flight, _ = _default_flight(30.0, 7, False, True)
    ds = read_mcap(args.flight)
    calib = CameraCalibration.from_dataset_truth(ds)
    steps = build_replay_steps(ds, t_offset_cam_to_imu=calib.t_offset_cam_to_imu)
    # start in the air (after 40 % of the flight) so that the map fills with real landmarks
    s0 = int(0.4 * len(steps))
    # the filter's ground plane starts initial_agl_m below the body: in the air that is the
    # height above the take-off point (GPS; flat ground), else the vision stays paused (low
    # altitude) and then lost (landmarks at wrong depths) -- as in the session 7 / 8 runs
    gps = prepare_ins_measurements(steps, ds.reference_lla)
    ok = np.flatnonzero(np.asarray(gps.gps_valid))
    down = np.asarray(gps.gps_ned)[:, 2]
    agl0 = SlamConfig().initial_agl_m
    if ok.size and args.agl_from_gps:
        agl0 += float(down[ok[0]] - down[ok[ok >= s0][0]]) if np.any(ok >= s0) else 0.0
    steps = steps.slice(s0, min(len(steps), s0 + args.frames))
    meas = prepare_ins_measurements(steps, ds.reference_lla)

    def load(idx):
        return load_frames(
            ds,
            steps.slice(
                int(idx[0]) - int(steps.frame_index[0]),
                int(idx[-1]) - int(steps.frame_index[0]) + 1,
            ),
        )

    rows = []
    spread = {}
    for L in [int(c) for c in args.capacities.split(",")]:
        rounds = []
        for _round in range(max(1, args.repeats)):
            res = {}
            for name, over in (("full", {}), ("no_vision", {"max_search": 0})):
                cfg = dataclasses.replace(
                    SlamConfig(), map_capacity=L, max_new_per_step=max(6, L // 10),
                    initial_agl_m=agl0, **over,
                )
                out = run_slam(steps, load, meas, calib, cfg, chunk=args.chunk)
                full = np.asarray(out.n_active) >= 0.8 * L
                # the first chunk includes compilation-free warm-up effects: skip it
                ms = np.asarray(out.timings["step_ms"])
                sel = full & (np.arange(len(ms)) >= args.chunk)
                if not np.any(sel):
                    sel = np.arange(len(ms)) >= args.chunk
                res[name] = float(np.median(ms[sel])) if np.any(sel) else float("nan")
                if name == "full":
                    k = int(np.median(np.asarray(out.n_searched)[sel])) if np.any(sel) else 0
                    act = float(np.median(np.asarray(out.n_active)[sel])) if np.any(sel) else 0.0
                    # RANSAC inliers per frame and the share of frames with vision paused / lost
                    inl = float(np.mean(np.asarray(out.n_inliers)[sel])) if np.any(sel) else 0.0
                    st = np.asarray(out.step_status)[sel]
                    lost = float(np.mean((st & (int(Status.LOST) | int(Status.LOW_ALTITUDE))) != 0))
                    compile_s = out.timings["compile_s"]
                    # the search alone on one frame with k landmarks, host matcher
                    k_frame = (
                        int(np.flatnonzero(sel)[len(np.flatnonzero(sel)) // 2]) if np.any(sel) else 0
                    )
                    frame = load(np.array([int(steps.frame_index[k_frame])]))[0]
                    act_idx = np.flatnonzero(
                        np.asarray(out.lm_matched[k_frame]) | np.asarray(out.lm_visible[k_frame])
                    )[: max(k, 1)]
                    pred = np.asarray(out.lm_pixel_pred[k_frame])[act_idx]
                    Sc = np.asarray(out.lm_search_cov[k_frame])[act_idx]
                    p = cfg.patch_size
                    rng = np.random.default_rng(0)
                    patch0 = rng.integers(0, 255, (len(act_idx), p, p, 3), dtype=np.uint8)
                    patch1 = rng.integers(0, 255, (len(act_idx), p, p, 3), dtype=np.uint8)
                    t = time.perf_counter()
                    for _ in range(5):
                        match_patches_host(
                            frame,
                            patch0,
                            patch1,
                            pred,
                            Sc,
                            np.ones(len(act_idx), bool),
                            cfg.n_sigma,
                            cfg.search_radius_px,
                        )
                    search_ms = (time.perf_counter() - t) / 5 * 1e3
            n = slam_layout(cfg).dim  # robot states (INS + FC attitude error + camera) + 6 L
            dense = dense_update_ms(n, 2 * max(k, 1))
            rounds.append(
                (L, act, n, k, inl, lost, res["full"], res["no_vision"], search_ms, dense, compile_s)
            )
            print(rounds[-1], file=sys.stderr)
        # the median round (by full step time); compile time from the first round
        order = np.argsort([r[6] for r in rounds])
        mid = list(rounds[int(order[len(order) // 2])])
        mid[10] = rounds[0][10]
        rows.append(tuple(mid))
        full_v = np.array([r[6] for r in rounds])
        ratio_v = np.array([r[6] / r[9] for r in rounds])
        spread[L] = (full_v.min(), full_v.max(), np.median(ratio_v), ratio_v.min(), ratio_v.max())
    print("EKF-SLAM step time vs map size (median over frames with the map >= 80 % full)")
    print(
        f"{'slots':>5s} {'active':>6s} {'n':>5s} {'searched':>8s} {'inliers':>7s} {'lost':>5s} "
        f"{'full ms':>8s} {'Hz':>6s} "
        f"{'no-vision ms':>12s} {'search ms':>9s} {'dense numpy update ms':>21s} {'ratio':>6s} {'compile s':>9s}"
    )
    for L, act, n, k, inl, lost, full, nov, srch, dense, comp in rows:
        print(
            f"{L:5d} {act:6.0f} {n:5d} {k:8d} {inl:7.1f} {lost:5.2f} {full:8.2f} {1e3 / full:6.1f} "
            f"{nov:12.2f} {srch:9.2f} "
            f"{dense:21.2f} {full / dense:6.2f} {comp:9.1f}"
        )
    if args.repeats > 1:
        print(f"\n{args.repeats} rounds per capacity: full step ms min-max, full / dense "
              "median (min-max) over the rounds")  # fmt: skip
        for L, (lo, hi, rmed, rlo, rhi) in spread.items():
            print(f"{L:5d} slots: full {lo:.2f}-{hi:.2f} ms, full / dense {rmed:.2f} "
                  f"({rlo:.2f}-{rhi:.2f})")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
