"""Camera time offset and mount rotation by gradient through the full INS replay, against the
offline flight calibration (``jvslam.calibration.calibrate_from_rotations``) on the same data.

A simulated flight (``bench_tune.py``'s configuration: white 1-deg FC attitude error; frames
never rendered). The per-frame-pair camera rotations are the simulator's true ones (at the
true mid-exposure times, through the true mount) plus white noise of ``--pair-sigma-mrad`` per
axis; both methods get exactly these pairs and the same gyro:

- offline: ``calibrate_from_rotations`` (coarse offset search over +-1 s, then
  Levenberg-Marquardt over offset, mount and a constant gyro bias);
- gradient: :class:`jvslam.tune.InsCameraModel` (the INS replay at the true noise levels plus
  the camera-rotation likelihood against its attitude), Adam on (offset, mount tangent) from a
  wrong start, the flight rebuilt at the current offset every iteration (the sample-to-step
  assignment is held within one gradient, ``jvslam.io.steps_at_offset``); one compilation.

Also the pure INS (no camera term): its NLL and position error along the offset, to show it
does not see the camera.

    nice -n 10 python experiments/tune_calibration.py --seed 3
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_tune  # noqa: E402  (same flight configuration and true noise levels)


def _rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def _exp(v) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(v, np.float64)).as_matrix()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--pair-sigma-mrad", type=float, default=0.2)
    ap.add_argument("--start-offset-ms", type=float, default=20.0, help="start error (ms)")
    ap.add_argument("--start-mount-deg", type=float, default=2.0, help="start error (deg)")
    ap.add_argument("--iterations", type=int, default=15, help="Adam iterations (coarse)")
    ap.add_argument("--lr-ms", type=float, default=3.0)
    ap.add_argument("--lr-rad", type=float, default=0.01)
    ap.add_argument("--decay", type=float, default=0.85)
    ap.add_argument("--newton", type=int, default=3,
                    help="Newton steps after Adam (Hessian: central differences of the gradient)")
    ap.add_argument("--ins-weight", type=float, default=0.0,
                    help="weight of the INS's own NLL in the objective (0: camera term only; the "
                    "INS NLL carries no offset information and jumps where an aiding sample "
                    "changes step)")
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--ins-profile-ms", type=float, nargs="*", default=[-20, -5, 0, 5, 20])
    a = ap.parse_args()

    import jax
    import jax.numpy as jnp
    import optax

    from jvslam import enable_compilation_cache
    from jvslam.calibration import CalibrationError, rotation_error_deg
    from jvslam.calibration._body_rotation import _qlog_np, _qmul_np
    from jvslam.calibration._flight import CameraRotations, _body_samples, calibrate_from_rotations
    from jvslam.io import build_replay_steps
    from jvslam.sim import Simulation
    from jvslam.tune import (
        INS_PARAMS,
        InsCameraFlight,
        InsCameraModel,
        InsModel,
        Loss,
        camera_pairs_for_steps,
        ins_param_set,
        make_objective,
        prepare_ins_flight,
        put_batch,
        stack_camera_flights,
        stack_flights,
    )

    enable_compilation_cache()
    cfg = bench_tune.sim_config(a.seed, a.duration)
    t = time.perf_counter()
    sim = Simulation(cfg)
    ds = sim.dataset()
    truth = bench_tune.true_values(cfg)
    off_true = cfg.t_offset_cam_to_imu
    R_true = np.asarray(sim.R_body_from_cam).T  # R_cam_from_body
    images = ds.images["camera"]
    t_ref = int(ds.streams["imu"].t_ns[0])
    q_nc = sim.camera_pose(sim.t_frames)[1]
    phi_true = _qlog_np(_qmul_np(q_nc[:-1] * np.array([1.0, -1, -1, -1]), q_nc[1:]))
    P = phi_true.shape[0]
    rng = np.random.default_rng([a.seed, 15])
    sig = a.pair_sigma_mrad * 1e-3
    phi = phi_true + sig * rng.standard_normal(phi_true.shape)
    cov = np.tile(np.eye(3) * sig**2, (P, 1, 1))
    print(f"seed {a.seed}, {a.duration:g} s, {P} frame pairs, pair noise {a.pair_sigma_mrad} mrad; "
          f"true offset {off_true * 1e3:.2f} ms ({time.perf_counter() - t:.0f} s)", flush=True)

    # ---- offline calibration on the same pairs and gyro
    tt = (np.asarray(images.t_ns, np.int64) - t_ref) * 1e-9
    rot = CameraRotations(
        t0_cam=tt[:-1], t1_cam=tt[1:], phi=phi, cov=cov, dphi_dscale=np.zeros((P, 3)),
        n_used=np.full(P, 100), low_texture=np.zeros(P, bool), focal_scale=1.0,
        frame_index=np.arange(P + 1), centers=np.zeros((0, 2)), flow=np.zeros((P, 0, 2)),
        weight=np.zeros((P, 0)),
    )
    kind, tb, wb = _body_samples(ds, "gyro", t_ref)
    t = time.perf_counter()
    off_cal = R_cal = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cal = calibrate_from_rotations(rot, tb, wb, kind)
        off_cal, R_cal = cal.t_offset_cam_to_imu, cal.R_cam_from_body
        t_cal = time.perf_counter() - t
        print(f"offline: offset error {(off_cal - off_true) * 1e3:+.3f} ms (std "
              f"{cal.t_offset_std * 1e3:.3f}), mount error {rotation_error_deg(R_cal, R_true):.4f} "
              f"deg, {t_cal:.1f} s", flush=True)
    except (np.linalg.LinAlgError, CalibrationError) as e:
        t_cal = time.perf_counter() - t
        print(f"offline calibration failed: {type(e).__name__}: {e}", flush=True)

    # ---- gradient through the INS replay + camera term
    off0 = off_true + a.start_offset_ms * 1e-3
    axis = np.array([0.6, -0.48, 0.64])
    R0 = _exp(axis / np.linalg.norm(axis) * math.radians(a.start_mount_deg)) @ R_true
    values = {k: truth[k] for k in (p.name for p in INS_PARAMS)}
    pset = ins_param_set(values, tune=["t_offset_cam_to_imu", "R_cam_from_body"],
                         calibration={"t_offset_cam_to_imu": off0, "R_cam_from_body": R0})
    steps0 = build_replay_steps(ds, t_offset_cam_to_imu=off0)
    K = int(steps0.info.max_imu_per_step) + 2
    S = len(steps0)

    def flight_at(offset: float) -> InsCameraFlight:
        steps = build_replay_steps(ds, t_offset_cam_to_imu=offset, max_imu_per_step=K)
        ins = prepare_ins_flight(ds, steps, settle_s=5.0)
        ph, cv, ok = camera_pairs_for_steps(steps.frame_index, np.arange(1, P + 1), phi, cov)
        return InsCameraFlight(ins, ph, np.linalg.inv(cv), ok, np.asarray(1.0))

    model = InsCameraModel(chunk=a.chunk, ins_weight=a.ins_weight)
    with jax.enable_x64(True):
        _, vg = make_objective(model, pset, Loss.named("nll"))
        u = np.asarray(pset.to_unconstrained())
        lr = np.array([a.lr_ms, a.lr_rad, a.lr_rad, a.lr_rad])
        adam = optax.scale_by_adam()
        st = adam.init(jnp.asarray(u))
        hist = []
        t0 = time.perf_counter()
        for it in range(a.iterations):
            off = float(u[0]) * 1e-3
            batch = put_batch(stack_camera_flights([flight_at(off)], a.chunk, K, S + 8))
            v, m, g, ok = vg(jnp.asarray(u), batch)
            if it == 0:
                t_compile = time.perf_counter() - t0
            R = np.asarray(pset.from_unconstrained(jnp.asarray(u))["R_cam_from_body"])
            hist.append((it, (off - off_true) * 1e3, rotation_error_deg(R, R_true), float(v)))
            print(f"  it {it:2d}: offset error {hist[-1][1]:+8.3f} ms, mount error "
                  f"{hist[-1][2]:.4f} deg, NLL/step {float(v):.5f}", flush=True)
            upd, st = adam.update(g, st)
            u = np.asarray(pset.project(jnp.asarray(u - lr * (a.decay**it) * np.asarray(upd))))
        # Newton steps: H from central differences of the exact gradient (the flight rebuilt
        # at the base point only; the steps stay within the held sample assignment)
        hs = np.array([0.2, 1e-3, 1e-3, 1e-3])
        H_tot = None
        for it in range(a.newton):
            off = float(u[0]) * 1e-3
            batch = put_batch(stack_camera_flights([flight_at(off)], a.chunk, K, S + 8))
            v, m, g, _ = vg(jnp.asarray(u), batch)
            n = float(m["n_steps"])
            H = np.zeros((4, 4))
            for i in range(4):
                e = np.zeros(4)
                e[i] = hs[i]
                gp = np.asarray(vg(jnp.asarray(u + e), batch)[2])
                gm = np.asarray(vg(jnp.asarray(u - e), batch)[2])
                H[i] = (gp - gm) / (2 * hs[i])
            H = 0.5 * (H + H.T)
            H_tot = H * n
            w, V = np.linalg.eigh(H)  # a non-convex direction: its curvature's magnitude
            w = np.maximum(np.abs(w), 1e-6 * np.abs(w).max())
            step = -(V / w) @ (V.T @ np.asarray(g))
            step[0] = np.clip(step[0], -5.0, 5.0)
            R = np.asarray(pset.from_unconstrained(jnp.asarray(u))["R_cam_from_body"])
            print(f"  Newton {it}: offset error {(off - off_true) * 1e3:+8.3f} ms, mount error "
                  f"{rotation_error_deg(R, R_true):.4f} deg, NLL/step {float(v):.5f}", flush=True)
            u = np.asarray(pset.project(jnp.asarray(u + step)))
        t_grad = time.perf_counter() - t0
        std = np.sqrt(np.diag(np.linalg.inv(H_tot))) if H_tot is not None else np.full(4, np.nan)
        off_g = float(u[0]) * 1e-3
        R_g = np.asarray(pset.from_unconstrained(jnp.asarray(u))["R_cam_from_body"])

        # ---- the pure INS along the offset (no camera term)
        pins = ins_param_set(values, tune=["t_offset_cam_to_imu"],
                             calibration={"t_offset_cam_to_imu": off_true})
        val_ins, _ = make_objective(InsModel(chunk=a.chunk), pins, Loss(nll=1.0, position=1.0))
        prof = []
        for d in a.ins_profile_ms:  # each offset rebuilt (the forward objective only)
            off = off_true + d * 1e-3
            steps = build_replay_steps(ds, t_offset_cam_to_imu=off, max_imu_per_step=K)
            b = put_batch(stack_flights([prepare_ins_flight(ds, steps, settle_s=5.0)], a.chunk))
            _, m = val_ins(jnp.asarray([off * 1e3]), b)
            prof.append((d, float(m["nll_per_step"]) * float(m["n_steps"]),
                         float(m["position_rmse_m"])))
        # the camera term's total NLL along the offset at the gradient's mount (the same rebuilt
        # flights): its curvature is the offset's information from the pairs
        prof_cam = []
        for d in a.ins_profile_ms:
            off = off_true + d * 1e-3
            uu = u.copy()
            uu[0] = off * 1e3
            b = put_batch(stack_camera_flights([flight_at(off)], a.chunk, K, S + 8))
            v, m, _, _ = vg(jnp.asarray(uu), b)
            prof_cam.append(float(v) * float(m["n_steps"]))

    print(f"\nseed {a.seed}, {a.duration:g} s flight, {P} pairs with {a.pair_sigma_mrad} mrad white "
          f"noise; start {a.start_offset_ms:+g} ms / {a.start_mount_deg:g} deg off")
    print("| method | offset error ms | mount error deg | wall s |")
    print("|---|---|---|---|")
    print(f"| start | {(off0 - off_true) * 1e3:+.3f} | {rotation_error_deg(R0, R_true):.4f} | |")
    if off_cal is not None:
        print(f"| offline calibrate_from_rotations | {(off_cal - off_true) * 1e3:+.3f} | "
              f"{rotation_error_deg(R_cal, R_true):.4f} | {t_cal:.1f} |")
    else:
        print(f"| offline calibrate_from_rotations | failed | failed | {t_cal:.1f} |")
    print(f"| gradient through the INS replay ({a.iterations} Adam + {a.newton} Newton) | "
          f"{(off_g - off_true) * 1e3:+.3f} (std {std[0]:.3f}) | "
          f"{rotation_error_deg(R_g, R_true):.4f} (std {np.degrees(std[1:]).round(4).tolist()}) | "
          f"{t_grad:.0f} (first {t_compile:.0f}) |")
    print(f"objective: camera term + {a.ins_weight:g} x INS NLL; std from the Newton Hessian "
          "(the last one, at the step before the final)")
    print("\nalong the offset (flight rebuilt at each): the pure INS (no camera term) total NLL "
          "and position RMSE vs ground truth, and the INS + camera term total NLL (gradient's "
          "mount); differences to the true offset's row, nats")
    print("| offset - true ms | INS NLL - NLL(true) | INS position RMSE m | "
          "INS + camera NLL - NLL(true) |")
    print("|---|---|---|---|")
    i0 = [d for d, *_ in prof].index(0.0) if 0.0 in [d for d, *_ in prof] else 0
    for (d, nll, pos), c in zip(prof, prof_cam, strict=True):
        print(f"| {d:+g} | {nll - prof[i0][1]:+.3f} | {pos:.4f} | {c - prof_cam[i0]:+.1f} |")


if __name__ == "__main__":
    main()
