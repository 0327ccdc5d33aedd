"""Forward vs reverse mode for the EKF-SLAM tuning gradient (``make_objective(mode=...)``).

One rendered simulated flight, the SLAM replay (``jvslam.tune.SlamModel``) in float64, the
NLL objective of ``--params`` (default the four GPS / baro noise levels of
``bench_tune_slam.py``; add ``R_cam_from_body`` for 3 more coordinates): compile time and
run time of the value alone, of the reverse-mode gradient (remat chunks) and of the
forward-mode gradient (one vmapped jvp per coordinate), and the largest relative difference
between the two gradients.

    nice -n 10 python experiments/slam_gradient_modes.py --duration 8 --capacity 24
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--capacity", type=int, default=24)
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--params", default="sigma_gps_h,sigma_gps_v,sigma_gps_vel,sigma_baro")
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from jvslam._cache import enable_compilation_cache
    from jvslam.filters import CameraCalibration, SlamConfig
    from jvslam.sim import SimConfig, Simulation
    from jvslam.tune import (
        Loss,
        SlamModel,
        make_objective,
        prepare_slam_flight,
        put_batch,
        slam_param_set,
        stack_flights,
    )

    enable_compilation_cache()
    cfg = SlamConfig(map_capacity=a.capacity)
    ds = Simulation(SimConfig(seed=a.seed, duration_s=a.duration)).dataset()
    calib = CameraCalibration.from_dataset_truth(ds)
    fl = prepare_slam_flight(ds, calib, cfg, settle_s=min(5.0, a.duration / 2))
    names = a.params.split(",")
    cal = {"R_cam_from_body": np.asarray(calib.R_cam_from_body)} if "R_cam_from_body" in names else None
    pset = slam_param_set(cfg, tune=names, calibration=cal)
    model = SlamModel(cfg, chunk=a.chunk)
    loss = Loss.named("nll")
    S = fl.frames.shape[0]
    print(f"seed {a.seed}, {a.duration:g} s, {S} frames, {a.capacity} slots, {pset.size} free "
          f"coordinates ({', '.join(names)}), float64", flush=True)
    rows, grads = [], {}
    with jax.enable_x64(True):
        batch = put_batch(stack_flights([fl], a.chunk))
        u = jnp.asarray(pset.to_unconstrained(), jnp.float64)
        for mode in ("reverse", "forward"):
            value, vg = make_objective(model, pset, loss, mode=mode)
            if mode == "reverse":
                t = time.perf_counter()
                jax.block_until_ready(value(u, batch))
                c = time.perf_counter() - t
                ts = []
                for _ in range(a.repeats):
                    t = time.perf_counter()
                    jax.block_until_ready(value(u, batch))
                    ts.append(time.perf_counter() - t)
                rows.append(("value only", c, min(ts)))
            t = time.perf_counter()
            out = jax.block_until_ready(vg(u, batch))
            c = time.perf_counter() - t
            ts = []
            for _ in range(a.repeats):
                t = time.perf_counter()
                out = jax.block_until_ready(vg(u, batch))
                ts.append(time.perf_counter() - t)
            rows.append((f"{mode} gradient", c, min(ts)))
            grads[mode] = np.asarray(out[2])
            print(f"  {mode}: ok {bool(out[3])}, gradient {np.array2string(grads[mode], precision=6)}",
                  flush=True)
    base = rows[0][2]
    print("\n| computation | first call (compile + run) s | run s | run / value |")
    print("|---|---|---|---|")
    for name, c, r in rows:
        print(f"| {name} | {c:.1f} | {r:.2f} | {r / base:.1f} |")
    g_r, g_f = grads["reverse"], grads["forward"]
    rel = np.max(np.abs(g_f - g_r) / np.maximum(np.abs(g_r), 1e-12 * max(1.0, np.max(np.abs(g_r)))))
    rev, fwd = rows[1][2], rows[2][2]
    print(f"\nforward / reverse run time {fwd / rev:.2f} (reverse {rev / fwd:.1f}x slower); "
          f"largest relative gradient difference {rel:.1e}; {1e3 * fwd / S:.0f} ms per frame "
          f"for the forward-mode gradient ({math.ceil(S / a.chunk) * a.chunk} padded steps)")


if __name__ == "__main__":
    main()
