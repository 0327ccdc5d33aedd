"""Where the EKF-SLAM step time goes: phases of one jitted step on a mid-flight state.

Runs :func:`jvslam.filters.run_slam` over the first ``--frames`` frames of a flight to get a
realistic state (map partly full, landmarks matched), then times one more step, jitted on its
own, stopped after each phase (``slam_step(..., stop_after=...)``):

- ``propagate``: IMU propagation of the robot block and the stacked telemetry update;
- ``update``: + landmark prediction (per-block Jacobians, innovation covariances), active
  search (host ZNCC matcher), RANSAC and the visual update(s);
- ``full``: + map management (reparametrisation, deletion, persistent map, re-entry, new
  landmarks) and the end-of-step symmetrisation and guards.

The active search alone (the host matcher on the same landmarks) is timed directly, and a
dense numpy EKF update ``P - K S K^T`` (dense H, same n and measurement rows) in the same
process is the reference. Medians of ``--repeats`` runs; the machine is shared, so compare
the ratios.

Usage::

    python experiments/slam_phase_timing.py FLIGHT.mcap [--frames 192] [--capacity 100]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time

import numpy as np


def _median_ms(f, repeats: int) -> float:
    import jax

    jax.block_until_ready(f())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("flight")
    ap.add_argument("--frames", type=int, default=192)
    ap.add_argument("--capacity", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from jvslam.filters import (
        CameraCalibration,
        SlamConfig,
        SlamStepInputs,
        ins_inputs,
        prepare_ins_measurements,
        run_slam,
        slam_step,
    )
    from jvslam.filters._blas import single_threaded_blas
    from jvslam.filters._matching import match_patches_host
    from jvslam.filters._slam import N_CORNERS, _Static, detect_corners
    from jvslam.io import build_replay_steps, read_mcap

    ds = read_mcap(args.flight)
    calib = CameraCalibration.from_dataset_truth(ds)
    steps_all = build_replay_steps(ds, t_offset_cam_to_imu=calib.t_offset_cam_to_imu)
    meas_all = prepare_ins_measurements(steps_all, ds.reference_lla)
    cam = ds.images["camera"]

    def load(idx):
        return np.stack([cam[int(i)] for i in idx])

    cfg = dataclasses.replace(SlamConfig(), map_capacity=args.capacity)
    n0 = min(args.frames, len(steps_all) - 1)
    steps = steps_all.slice(0, n0)
    meas = type(meas_all)(*(np.asarray(a)[:n0] for a in meas_all))
    print(f"running {n0} frames to get a state ...", file=sys.stderr)
    out, state = run_slam(steps, load, meas, calib, cfg, chunk=64, return_state=True)
    k = n0
    one = steps_all.slice(k, k + 1)
    m1 = type(meas_all)(*(np.asarray(a)[k : k + 1] for a in meas_all))
    frame = load(np.asarray(one.frame_index))
    corners, cvalid = detect_corners(frame, N_CORNERS)
    with jax.enable_x64(True), single_threaded_blas():
        noise = jax.tree.map(
            lambda a: jnp.asarray(a, jnp.float64) if isinstance(a, jax.Array) else a,
            cfg.ins_noise(),
        )
        geo = _Static(
            calib.camera(),
            jnp.asarray(calib.R_cam_from_body, jnp.float64),
            jnp.asarray(calib.p_cam_in_body, jnp.float64),
        )
        xs = SlamStepInputs(
            jax.tree.map(lambda a: a[0], ins_inputs(one, m1, jnp.float64)),
            jnp.asarray(frame[0]),
            jnp.asarray(corners[0]),
            jnp.asarray(cvalid[0]),
        )
        res = {}
        info = {}
        for stop in ("propagate", "update", None):
            f = jax.jit(functools.partial(slam_step, cfg, stop_after=stop))
            t0 = time.perf_counter()
            r = f(noise, geo, state, xs)
            jax.block_until_ready(r)
            print(f"compiled {stop or 'full'} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
            res[stop or "full"] = _median_ms(lambda f=f: f(noise, geo, state, xs), args.repeats)
            if stop is None:
                info = {kk: int(v) for kk, v in r[1].items() if kk.startswith("n_")}
        # the active search alone, host matcher, same landmarks as this step
        sl = state.slots
        act = np.asarray(sl.active)
        pred = np.asarray(out.lm_pixel_pred[-1])[act][: cfg.max_search]
        S = np.asarray(out.lm_search_cov[-1])[act][: cfg.max_search]
        p0 = np.asarray(sl.patch0)[act][: cfg.max_search]
        p1 = np.asarray(sl.patch1)[act][: cfg.max_search]
        ok = np.all(np.isfinite(S), axis=(1, 2))
        search = _median_ms(
            lambda: match_patches_host(
                frame[0], p0, p1, pred, S, ok, cfg.n_sigma, cfg.search_radius_px
            ),
            args.repeats,
        )
        n = 23 + 6 * cfg.map_capacity
        m = 2 * cfg.max_update
        rng = np.random.default_rng(0)
        A = rng.normal(size=(n, n)) / np.sqrt(n)
        P = A @ A.T + np.eye(n)
        H = rng.normal(size=(m, n))
        R = np.eye(m)

        def dense():
            S_ = H @ P @ H.T + R
            K_ = np.linalg.solve(S_, H @ P).T
            return P - K_ @ S_ @ K_.T

        dense_ms = _median_ms(dense, args.repeats)
    print(
        f"EKF-SLAM step phases, capacity {cfg.map_capacity} (n = {n}), after {n0} frames: "
        f"{info.get('n_active')} active, {info.get('n_visible')} visible, "
        f"{info.get('n_searched')} searched, {info.get('n_inliers')} inliers"
    )
    print(f"{'phase':38s} {'ms':>8s}")
    rows = [
        ("propagation + telemetry", res["propagate"]),
        ("prediction + search + RANSAC + update", res["update"] - res["propagate"]),
        ("  of which active search (host ZNCC)", search),
        ("map management + guards", res["full"] - res["update"]),
        ("full step", res["full"]),
        (f"dense numpy EKF update (n={n}, m={m})", dense_ms),
    ]
    for name, v in rows:
        print(f"{name:38s} {v:8.2f}")
    print(f"full step / dense numpy update: {res['full'] / dense_ms:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
