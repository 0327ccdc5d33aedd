"""Where the EKF-SLAM step time goes: phases of one jitted step on a mid-flight state.

Runs :func:`jvslam.filters.run_slam` over the first ``--frames`` frames of a flight to get a
realistic state (map partly full, landmarks matched), then times one more step, jitted on its
own, stopped after each phase (``slam_step(..., stop_after=...)``):

- ``propagate``: IMU propagation of the robot block and the stacked telemetry update;
- ``update``: + landmark prediction (per-block Jacobians, innovation covariances), active
  search (``SlamConfig.matcher``: the host ZNCC matcher or the in-scan XLA one), RANSAC and
  the visual update(s);
- ``full``: + map management (reparametrisation, deletion, persistent map, re-entry, new
  landmarks) and the end-of-step symmetrisation and guards.

With ``--matchers host xla`` both matchers are timed on the same state in the same process
(interleaved per phase). The active search alone (each matcher on the same landmarks) is
timed directly, and a
dense numpy EKF update ``P - K S K^T`` (dense H, same n and measurement rows) in the same
process is the reference. Medians of ``--repeats`` runs; the machine is shared, so compare
the ratios.

Usage::

    python experiments/slam_phase_timing.py FLIGHT.mcap [--frames 192] [--capacity 100]
        [--matchers host xla] [--max-search 64]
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
    ap.add_argument("--matchers", nargs="+", default=["host"], choices=["host", "xla"])
    ap.add_argument("--max-search", type=int, default=None, help="SlamConfig.max_search")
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
    from jvslam.filters._matching import match_patches_host, match_patches_xla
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
    if args.max_search is not None:
        cfg = dataclasses.replace(cfg, max_search=args.max_search)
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
        fns = {}
        for m in args.matchers:
            cfg_m = dataclasses.replace(cfg, matcher=m)
            for stop in ("propagate", "update", None):
                if stop == "propagate" and fns:
                    continue  # matcher-independent
                f = jax.jit(functools.partial(slam_step, cfg_m, stop_after=stop))
                t0 = time.perf_counter()
                r = f(noise, geo, state, xs)
                jax.block_until_ready(r)
                name = f"{m} {stop or 'full'}"
                print(f"compiled {name} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
                fns[name] = f
                if stop is None:
                    info[m] = {kk: int(v) for kk, v in r[1].items() if kk.startswith("n_")}
        # interleaved timing rounds (the machine is shared)
        times = {k: [] for k in fns}
        for f in fns.values():
            jax.block_until_ready(f(noise, geo, state, xs))
        for _ in range(args.repeats):
            for k, f in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(noise, geo, state, xs))
                times[k].append(time.perf_counter() - t0)
        med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
        prop = med[f"{args.matchers[0]} propagate"]
        for m in args.matchers:
            res[m] = {"propagate": prop, "update": med[f"{m} update"], "full": med[f"{m} full"]}
        # the active search alone, host matcher, same landmarks as this step
        sl = state.slots
        act = np.asarray(sl.active)
        pred = np.asarray(out.lm_pixel_pred[-1])[act][: cfg.max_search]
        S = np.asarray(out.lm_search_cov[-1])[act][: cfg.max_search]
        p0 = np.asarray(sl.patch0)[act][: cfg.max_search]
        p1 = np.asarray(sl.patch1)[act][: cfg.max_search]
        ok = np.all(np.isfinite(S), axis=(1, 2))
        search = {}
        if "host" in args.matchers:
            search["host"] = _median_ms(
                lambda: match_patches_host(
                    frame[0], p0, p1, pred, S, ok, cfg.n_sigma, cfg.search_radius_px
                ),
                args.repeats,
            )
        if "xla" in args.matchers:
            fx = jax.jit(functools.partial(match_patches_xla, n_sigma=cfg.n_sigma,
                                           radius=cfg.search_radius_px))  # fmt: skip
            xa = (jnp.asarray(frame[0]), p0, p1, pred, S, ok)
            search["xla"] = _median_ms(lambda: fx(*xa), args.repeats)
            if "host" in args.matchers:
                zh, sh, _ = match_patches_host(frame[0], p0, p1, pred, S, ok, cfg.n_sigma,
                                               cfg.search_radius_px)  # fmt: skip
                zx, sx, _ = (np.asarray(a) for a in fx(*xa))
                fh, fxm = sh >= cfg.min_zncc, sx >= cfg.min_zncc
                both = fh & fxm
                dmax = float(np.max(np.linalg.norm(zh - zx, axis=1)[both])) if both.any() else 0
                print(f"host vs xla on these {int(ok.sum())} landmarks: matched {int(fh.sum())}"
                      f" / {int(fxm.sum())}, same decision {float(np.mean(fh == fxm)):.3f}, max"
                      f" |xy| difference {dmax:.4f} px")  # fmt: skip
        n = 23 + 6 * cfg.map_capacity
        mm = 2 * cfg.max_update
        rng = np.random.default_rng(0)
        A = rng.normal(size=(n, n)) / np.sqrt(n)
        P = A @ A.T + np.eye(n)
        H = rng.normal(size=(mm, n))
        R = np.eye(mm)

        def dense():
            S_ = H @ P @ H.T + R
            K_ = np.linalg.solve(S_, H @ P).T
            return P - K_ @ S_ @ K_.T

        dense_ms = _median_ms(dense, args.repeats)
    for m in args.matchers:
        inf = info[m]
        print(
            f"\nEKF-SLAM step phases, matcher {m}, capacity {cfg.map_capacity} (n = {n}), "
            f"max_search {cfg.max_search}, after {n0} frames: {inf.get('n_active')} active, "
            f"{inf.get('n_visible')} visible, {inf.get('n_searched')} searched, "
            f"{inf.get('n_inliers')} inliers"
        )
        r = res[m]
        print(f"{'phase':40s} {'ms':>8s}")
        rows = [
            ("propagation + telemetry", r["propagate"]),
            ("prediction + search + RANSAC + update", r["update"] - r["propagate"]),
            (f"  of which active search ({m}, alone)", search[m]),
            ("map management + guards", r["full"] - r["update"]),
            ("full step", r["full"]),
            (f"dense numpy EKF update (n={n}, m={mm})", dense_ms),
        ]
        for name, v in rows:
            print(f"{name:40s} {v:8.2f}")
        print(f"full step / dense numpy update: {r['full'] / dense_ms:.2f}")
    load = __import__("os").getloadavg()
    print(f"load average {load[0]:.1f}; medians of {args.repeats} interleaved rounds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
