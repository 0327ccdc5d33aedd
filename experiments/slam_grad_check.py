"""Gradient of a whole EKF-SLAM replay (``jvslam.tune.SlamModel``) against central differences.

The loss is NLL + position MSE + 100 x attitude (chordal) over a simulated flight's replay in
float64; the gradient is taken with every discrete decision held (docs/tuning.md, "Tuning
through the EKF-SLAM"). For each parameter coordinate the central difference is taken at
several steps; a step is *decision-free* when the replays at ``u +- eps`` took the same
decisions at every frame as the replay at ``u`` (``SlamModel.replay(decisions=True)``: search,
match, inlier, birth, deletion, departure, re-entry counts and a checksum of the inlier and
matched slot sets). The table lists, per coordinate, the gradient, the central difference at
the largest decision-free step and their relative difference, and which steps changed
decisions. Also: forward and gradient wall times and compile times (same process).

    nice -n 10 python experiments/slam_grad_check.py                  # 16 s of seed 7, 50 slots
    nice -n 10 python experiments/slam_grad_check.py --flight f.mcap --window 0 20
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

PARAMS = (
    "sigma_accel", "sigma_gyro", "sigma_gps_h", "sigma_gps_vel", "sigma_baro", "sigma_pixel",
    "t_offset_cam_to_imu", "R_cam_from_body",
)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flight", help="MCAP of a simulated flight (default: simulate --seed)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--duration", type=float, default=16.0, help="simulated flight length (s)")
    ap.add_argument("--window", type=float, nargs=2, default=None, help="start stop (s)")
    ap.add_argument("--capacity", type=int, default=50, help="EKF map slots")
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--eps", type=float, nargs="+", default=[1e-5, 1e-6, 1e-7])
    ap.add_argument("--json", help="write the rows here")
    a = ap.parse_args()

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from jvslam._cache import enable_compilation_cache
    from jvslam.filters import CameraCalibration, SlamConfig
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
    if a.flight:
        from jvslam.io import read_mcap

        ds = read_mcap(a.flight)
        src = a.flight
    else:
        from jvslam.sim import SimConfig, Simulation

        t = time.perf_counter()
        ds = Simulation(SimConfig(duration_s=a.duration, seed=a.seed)).dataset()
        src = f"simulated seed {a.seed}, {a.duration:g} s ({time.perf_counter() - t:.0f} s)"
    calib = CameraCalibration.from_dataset_truth(ds)
    cfg = SlamConfig(map_capacity=a.capacity)
    fl = prepare_slam_flight(ds, calib, cfg, window_s=a.window, settle_s=5.0)
    S = int(fl.frames.shape[0])
    model = SlamModel(cfg, chunk=a.chunk)
    batch = put_batch(stack_flights([fl], a.chunk))
    cal = {
        "t_offset_cam_to_imu": float(calib.t_offset_cam_to_imu),
        "R_cam_from_body": np.asarray(calib.R_cam_from_body),
    }
    pset = slam_param_set(cfg, tune=list(PARAMS), calibration=cal)
    loss = Loss(nll=1.0, position=1.0, attitude=100.0)
    val, vg = make_objective(model, pset, loss)

    @jax.jit
    def decisions(u, b):
        values = pset.from_unconstrained(pset.project(u))
        return jax.vmap(lambda f: model.replay(values, f, decisions=True)[1])(b)

    u0 = jnp.asarray(pset.to_unconstrained())
    times = {}
    t = time.perf_counter()
    v0, m0 = val(u0, batch)
    times["value_compile_s"] = time.perf_counter() - t
    t = time.perf_counter()
    float(val(u0, batch)[0])
    times["value_s"] = time.perf_counter() - t
    t = time.perf_counter()
    d0 = np.asarray(decisions(u0, batch))
    times["decisions_compile_s"] = time.perf_counter() - t
    t = time.perf_counter()
    _, _, g, ok = vg(u0, batch)
    g = np.asarray(g)
    times["grad_compile_s"] = time.perf_counter() - t
    t = time.perf_counter()
    np.asarray(vg(u0, batch)[2])
    times["grad_s"] = time.perf_counter() - t
    print(f"{src}: {S} frames, map {a.capacity} slots, chunk {a.chunk}; loss {float(v0):.6f} "
          f"(nll/step {float(m0['nll_per_step']):.4f}, position RMSE "
          f"{float(m0['position_rmse_m']):.3f} m), gradient finite: {bool(ok)}")
    print("timings: " + ", ".join(f"{k} {v:.1f}" for k, v in times.items())
          + f"; gradient / forward {times['grad_s'] / times['value_s']:.1f}x", flush=True)

    labels = []
    for p in pset.free:
        labels += [p.name] if p.size == 1 else [f"{p.name}[{i}]" for i in range(3)]
    gmax = float(np.abs(g).max())
    rows = []
    print("\n| coordinate u | gradient | central difference | step | relative difference | "
          "steps that changed a decision |")
    print("|---|---|---|---|---|---|")
    for i, lab in enumerate(labels):
        flipped, best = [], None
        for eps in a.eps:
            du = jnp.zeros_like(u0).at[i].set(eps)
            same = all(np.array_equal(np.asarray(decisions(u0 + s * du, batch)), d0)
                       for s in (1, -1))
            if not same:
                flipped.append(eps)
                continue
            fd = (float(val(u0 + du, batch)[0]) - float(val(u0 - du, batch)[0])) / (2 * eps)
            best = (eps, fd)
            break
        if best is None:
            rows.append((lab, float(g[i]), None, None, None, flipped))
            print(f"| {lab} | {g[i]:.6e} | (every step changed a decision) | | | {flipped} |")
            continue
        eps, fd = best
        rel = abs(g[i] - fd) / max(abs(fd), 1e-3 * gmax)
        rows.append((lab, float(g[i]), fd, eps, rel, flipped))
        print(f"| {lab} | {g[i]:.6e} | {fd:.6e} | {eps:g} | {rel:.1e} | "
              f"{', '.join(f'{e:g}' for e in flipped) or '-'} |", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"source": src, "frames": S, "times": times, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
