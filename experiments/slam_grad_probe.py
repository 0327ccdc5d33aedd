"""Can reverse mode go through the EKF-SLAM step, and at what cost? (docs/tuning.md, SLAM design)

``jax.grad`` of a scalar of the final state (position sum + trace of the robot covariance)
after ``--frames`` frames of :func:`jvslam.filters.slam_step` (the in-scan XLA matcher: the
default host matcher is a callback without a derivative) with respect to the INS noise
(``InsNoise`` log sigmas), on a simulated flight in the air. Prints compile time, compiled
peak memory (XLA buffer assignment) and run time of the forward scan and of its gradient, and
whether the gradient is finite. The discrete decisions inside the step (search selection,
gates, RANSAC, births, deletions) are whatever the forward pass takes: their own derivative is
zero, so this measures the mechanics and cost, not a tuning-ready gradient.

    nice -n 10 python experiments/slam_grad_probe.py --frames 8
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def _mib(c) -> float:
    ma = c.memory_analysis()
    if ma is None:
        return float("nan")
    return (ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes) / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--start-s", type=float, default=20.0, help="window start (in the air)")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--map-capacity", type=int, default=100)
    a = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from jvslam import enable_compilation_cache
    from jvslam.filters import (
        CameraCalibration,
        SlamConfig,
        initial_ins_belief,
        ins_inputs,
        prepare_ins_measurements,
    )
    from jvslam.filters._slam import (
        N_CORNERS,
        SlamStepInputs,
        _robot_only_measurements,
        _Static,
        detect_corners,
        initial_slam_state,
        slam_step,
    )
    from jvslam.io import build_replay_steps
    from jvslam.sim import SimConfig, Simulation

    enable_compilation_cache()
    cfg = SimConfig(seed=a.seed, duration_s=a.start_s + a.frames / 10 + 2)
    sim = Simulation(cfg)
    ds = sim.dataset()
    tr = sim.truth()
    calib = CameraCalibration(
        cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.cx, cfg.cy, cfg.distortion_model,
        tuple(cfg.distortion), R_cam_from_body=np.asarray(tr["R_body_from_cam"]).T,
        p_cam_in_body=np.asarray(tr["p_cam_in_body"]), t_offset_cam_to_imu=cfg.t_offset_cam_to_imu,
    )
    t0 = int(ds.streams["imu"].t_ns[0])
    w0 = t0 + int(a.start_s * 1e9)
    steps = build_replay_steps(ds, t_offset_cam_to_imu=cfg.t_offset_cam_to_imu,
                               window_ns=(w0, w0 + int((a.frames - 0.5) / cfg.fps_mean * 1e9)))
    F = len(steps)
    config = SlamConfig(matcher="xla", map_capacity=a.map_capacity)
    t = time.perf_counter()
    frames = np.stack([ds.images["camera"][int(i)] for i in steps.frame_index])
    corners, cvalid = detect_corners(frames, N_CORNERS)
    print(f"{F} frames from {a.start_s:g} s (seed {a.seed}), rendered in "
          f"{time.perf_counter() - t:.0f} s; map capacity {a.map_capacity}; load "
          f"{os.getloadavg()[0]:.1f}", flush=True)
    with jax.enable_x64(True):
        meas = _robot_only_measurements(prepare_ins_measurements(steps, ds.reference_lla), config)
        noise = jax.tree.map(
            lambda x: jnp.asarray(x, jnp.float64) if isinstance(x, jax.Array) else x,
            config.ins_noise())
        b0 = initial_ins_belief(meas, noise)
        if config.fc_attitude_error_state:  # as run_slam: the FC attitude error block
            from jvslam.filters import INS_LAYOUT, Gaussian

            ra = INS_LAYOUT.robot_dim
            var_a = np.radians(np.asarray(config.fc_att_error_sigma_deg, np.float64)) ** 2
            x_e = jnp.concatenate([b0.mean, jnp.zeros(3)])
            P_e = jnp.zeros((ra + 3, ra + 3)).at[:ra, :ra].set(b0.cov)
            b0 = Gaussian(x_e, P_e.at[ra:, ra:].set(jnp.diag(jnp.asarray(var_a))))
        geo = _Static(calib.camera(), jnp.asarray(calib.R_cam_from_body),
                      jnp.asarray(calib.p_cam_in_body))
        state = initial_slam_state(b0, config, (calib.height, calib.width))
        xs = SlamStepInputs(ins_inputs(steps, meas, jnp.float64), jnp.asarray(frames),
                            jnp.asarray(corners), jnp.asarray(cvalid))

        def loss(noise):
            s, out = jax.lax.scan(lambda s_, i: slam_step(config, noise, geo, s_, i), state, xs)
            P = s.belief.cov
            return jnp.sum(s.belief.mean[0:3]) + jnp.trace(P[:23, :23]), out["n_inliers"]

        for label, fn in (("forward", loss),
                          ("gradient", jax.grad(lambda n: loss(n)[0]))):
            t = time.perf_counter()
            try:
                c = jax.jit(fn).lower(noise).compile()
            except Exception as e:  # noqa: BLE001  (report what fails, e.g. no derivative rule)
                print(f"{label}: does not compile: {type(e).__name__}: {str(e)[:400]}", flush=True)
                continue
            tc = time.perf_counter() - t
            r = jax.block_until_ready(c(noise))
            t = time.perf_counter()
            r = jax.block_until_ready(c(noise))
            tr_ = time.perf_counter() - t
            extra = ""
            if label == "forward":
                extra = f"; inliers per frame {np.asarray(r[1]).tolist()}"
            else:
                leaves = [np.asarray(x) for x in jax.tree.leaves(r) if np.ndim(x) == 0]
                extra = (f"; {len(leaves)} scalar gradient leaves, all finite: "
                         f"{all(np.isfinite(x) for x in leaves)}, nonzero: "
                         f"{sum(float(abs(x)) > 0 for x in leaves)}")
            print(f"{label}: compile {tc:.0f} s, run {tr_:.2f} s ({1e3 * tr_ / F:.0f} ms/frame), "
                  f"compiled peak {_mib(c):.0f} MiB{extra}", flush=True)


if __name__ == "__main__":
    main()
