"""``jvslam demo``: the main job on the embedded default data.

1. Generates the default simulated flight on first use (cached under ``$XDG_CACHE_HOME/jvslam``
   or ``~/.cache/jvslam``; ``--regenerate`` forces it), written as a ROS 2 MCAP like real data.
2. Reads it back as a user's file would be read and summarises it (``jvslam info``).
3. Builds the fixed-shape replay and runs the GPS / attitude / baro aided INS EKF over the whole
   flight in one jit-compiled ``lax.scan``; scores it against the simulator's ground truth.
4. Measures hierarchical RGB optical flow on consecutive frame pairs against exact
   ground-truth flow, with OpenCV's pyramidal Lucas-Kanade on the same windows for reference.
5. Writes plots and ``summary.json`` to ``--out`` (default ``jvslam-demo/``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from jvslam.cli._common import CliError, add_common_flags, emit_json, info, progress

DEFAULT_DURATION_S = 30.0
DEFAULT_SEED = 7


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "demo",
        help="run the pipeline on the built-in simulated flight (generated on first use)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--duration",
        type=float,
        default=DEFAULT_DURATION_S,
        help=f"flight duration in seconds (default {DEFAULT_DURATION_S:g})",
    )
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="simulator seed")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("jvslam-demo"),
        help="output folder for plots and summary.json (default ./jvslam-demo)",
    )
    p.add_argument(
        "--flight",
        type=Path,
        default=None,
        help="use this MCAP instead of the cached default flight (must be a "
        "jvslam-simulated flight: the demo scores against its ground truth)",
    )
    p.add_argument(
        "--flow-pairs",
        type=int,
        default=6,
        help="number of consecutive frame pairs for the flow evaluation (default 6)",
    )
    p.add_argument("--regenerate", action="store_true", help="re-simulate even if cached")
    p.add_argument("--no-plots", action="store_true", help="skip writing PNG plots")
    add_common_flags(p)
    p.set_defaults(func=run)
    return p


def cache_dir() -> Path:
    """Where the default flight is cached."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jvslam"


def _default_flight(
    duration: float, seed: int, regenerate: bool, quiet: bool
) -> tuple[Path, float]:
    from jvslam import __version__
    from jvslam.sim import SimConfig, write_simulated_flight

    path = cache_dir() / f"default-flight-v{__version__}-seed{seed}-{duration:g}s.mcap"
    if path.exists() and not regenerate:
        return path, 0.0
    path.parent.mkdir(parents=True, exist_ok=True)
    info(f"simulating the default flight ({duration:g} s, seed {seed}) -> {path}")
    t = time.perf_counter()
    tmp = path.with_suffix(".mcap.tmp")
    write_simulated_flight(
        SimConfig(duration_s=duration, seed=seed), tmp, progress=not quiet and sys.stderr.isatty()
    )
    tmp.replace(path)
    return path, time.perf_counter() - t


def _sim_config_from(ds):
    """The SimConfig stored in a simulated flight's metadata."""
    import dataclasses
    import json

    from jvslam.sim import SimConfig

    raw = ds.metadata.get("jvslam.sim.config")
    if raw is None:
        raise CliError(
            f"{ds.source}: not a jvslam-simulated flight (no 'jvslam.sim.config' metadata); "
            "the demo needs ground truth. For your own data use 'jvslam info' / 'jvslam replay'."
        )
    d = json.loads(raw)
    names = {f.name: f for f in dataclasses.fields(SimConfig)}
    kwargs = {}
    for k, v in d.items():
        if k in names:
            kwargs[k] = tuple(v) if isinstance(v, list) else v
    return SimConfig(**kwargs)


def _interp_gt(gt, t0_ns: int, t):
    """Ground truth at replay times ``t`` (s after ``t0_ns``): a jvslam.eval Trajectory, linear
    in position and slerp in attitude (not the next sample's attitude: that is up to 5 ms late)."""
    from jvslam.eval import Trajectory, interpolate

    tr = Trajectory((gt.t_ns - t0_ns) * 1e-9, gt["p_ned"], gt["q_ned_from_body"], "ground truth")
    return interpolate(tr, t)


def _run_ins(ds, steps, quiet: bool) -> tuple[dict, dict]:
    import numpy as np

    from jvslam.filters import describe_ins_status, prepare_ins_measurements, run_ins

    if ds.reference_lla is None:
        raise CliError(f"{ds.source}: no reference position (reference_lla) for the NED frame")
    meas = prepare_ins_measurements(steps, ds.reference_lla)
    t = time.perf_counter()
    out = run_ins(steps, meas)
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    out = run_ins(steps, meas)
    t_run = time.perf_counter() - t
    from jvslam.eval import Trajectory, ape_rotation, ate

    gt_i = _interp_gt(ds.streams["gt_pose"], steps.info.t0_ns, np.asarray(steps.t))
    p_gt = gt_i.p
    settle = min(len(steps) // 5, int(5.0 * max(1.0, len(steps) / max(float(steps.t[-1]), 1e-9))))
    sl = slice(settle, None)
    err = np.asarray(out.mean[:, 0:3]) - p_gt
    gps_ok = np.asarray(meas.gps_valid)
    gps_err = np.asarray(meas.gps_ned)[gps_ok] - p_gt[gps_ok]
    att_ok = np.asarray(meas.attitude_valid)
    # RMSEs through jvslam.eval (evo's definitions): position = RMS of the 3-D error (ATE),
    # attitude = RMS of the angle of q_est^-1 q_gt; no alignment (both in the same NED frame).
    t_s = np.asarray(steps.t)
    gps = Trajectory(t_s[gps_ok], np.asarray(meas.gps_ned)[gps_ok], gt_i.q[gps_ok], "GPS")
    gps_ate = ate(gps, gt_i.subset(gps_ok)).stats["rmse"]
    fc = Trajectory(t_s[att_ok], p_gt[att_ok], np.asarray(meas.q_attitude)[att_ok], "FC")
    fc_att = ape_rotation(fc, gt_i.subset(att_ok)).stats["rmse"]
    if np.all(np.isfinite(np.asarray(out.mean))):
        est = Trajectory(t_s, out.mean[:, 0:3], out.mean[:, 3:7], "INS EKF")
        ang = ape_rotation(est, gt_i).values
        ins_ate = ate(est.subset(sl), gt_i.subset(sl)).stats["rmse"]
        ins_att = ape_rotation(est.subset(sl), gt_i.subset(sl)).stats["rmse"]
    else:  # reported as nonfinite_state below
        ang = np.full(len(steps), np.nan)
        ins_ate = ins_att = float("nan")
    sd = np.sqrt(np.asarray(out.cov_diag[:, 0:3]))
    rms = lambda a, axis=None: float(np.sqrt(np.mean(np.square(a), axis=axis)))  # noqa: E731
    res = {
        "steps": len(steps),
        "compile_and_first_run_s": t_first,
        "run_s": t_run,
        "steps_per_s": len(steps) / max(t_run, 1e-9),
        "position_rmse_m": {"ins": ins_ate, "gps": gps_ate},
        "position_rmse_axis_m": {
            "ins_ned": [rms(err[sl, k]) for k in range(3)],
            "gps_ned": [rms(gps_err[:, k]) for k in range(3)],
        },
        "attitude_rmse_deg": {"ins": ins_att, "flight_controller": fc_att},
        "position_within_3sigma": float(np.mean(np.all(np.abs(err[sl]) < 3 * sd[sl], axis=1))),
        "status_counts": describe_ins_status(np.asarray(out.status)),
        "nonfinite_state": bool(not np.all(np.isfinite(np.asarray(out.mean)))),
    }
    tracks = {
        "t": np.asarray(steps.t),
        "p_ins": np.asarray(out.mean[:, 0:3]),
        "p_gt": p_gt,
        "p_gps": np.asarray(meas.gps_ned),
        "gps_ok": gps_ok,
        "sd": sd,
        "att_err": ang,
    }
    return res, tracks


def _true_flow_at(sim, i: int, uv0):
    """Exact flow of frame i -> i+1 at pixels uv0 (N, 2): the rendered depth of frame i, the true
    camera model (with distortion) and the true camera poses. Sky pixels are invalid."""
    import jax.numpy as jnp
    import numpy as np

    from jvslam.models import quat_to_rotmat

    _, depth = sim.render(i, with_noise=False)
    depth = np.asarray(depth, np.float64)
    h, w = depth.shape
    ui = np.clip(np.round(uv0).astype(int), 0, [w - 1, h - 1])
    z = depth[ui[:, 1], ui[:, 0]]
    finite = np.isfinite(z) & (z > 0)
    ray, ok_ray = sim.camera.unproject(jnp.asarray(uv0, jnp.float32))
    ray = np.asarray(ray, np.float64)
    X0 = ray * (np.where(finite, z, 1.0) / ray[:, 2])[:, None]
    (q0, p0), (q1, p1) = sim.frame_pose(i), sim.frame_pose(i + 1)
    R0 = np.asarray(quat_to_rotmat(jnp.asarray(q0)), np.float64)
    R1 = np.asarray(quat_to_rotmat(jnp.asarray(q1)), np.float64)
    Xw = X0 @ R0.T + p0
    X1 = (Xw - p1) @ R1
    uv1, ok_proj = sim.camera.project(jnp.asarray(X1, jnp.float32))
    flow = np.asarray(uv1, np.float64) - uv0
    return flow, finite & np.asarray(ok_ray) & np.asarray(ok_proj)


def _run_flow(ds, cfg, n_pairs: int, quiet: bool):
    import cv2
    import numpy as np

    from jvslam.flow import FlowConfig, hierarchical_flow
    from jvslam.sim import Simulation

    cam = ds.images["camera"]
    n = len(cam)
    if n < 2:
        raise CliError(f"{ds.source}: fewer than two camera frames")
    sim = Simulation(cfg)
    # Frames in the air: the first frame at least 30 m above the take-off point after 60 % of
    # the flight (or the last frames of a short flight).
    t_cam = np.asarray(sim.t_frames)
    alt = np.array([-sim.frame_pose(k)[1][2] for k in range(n)])
    cand = np.flatnonzero((alt > 30.0) & (t_cam >= 0.6 * t_cam[-1]))
    start = int(cand[0]) if cand.size else max(0, n - 1 - n_pairs)
    idx = list(range(start, min(n - 1, start + n_pairs)))
    fc = FlowConfig()
    rows = []
    last = None
    compile_s = None
    for i in progress(idx, total=len(idx), desc="flow", disable=quiet):
        img0, img1 = cam[i], cam[i + 1]
        t = time.perf_counter()
        res = hierarchical_flow(img0, img1, fc)
        res.flow.block_until_ready()
        dt = time.perf_counter() - t
        if compile_s is None:
            compile_s = dt
            t = time.perf_counter()
            res = hierarchical_flow(img0, img1, fc)
            res.flow.block_until_ready()
            dt = time.perf_counter() - t
        c = np.asarray(res.centers)
        g, valid = _true_flow_at(sim, i, c)
        ok = valid & np.asarray(res.determinable)
        epe = np.linalg.norm(np.asarray(res.flow) - g, axis=1)[ok]
        g0 = cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(img1, cv2.COLOR_RGB2GRAY)
        t = time.perf_counter()
        p1, st, _ = cv2.calcOpticalFlowPyrLK(
            g0, g1, c.astype(np.float32).reshape(-1, 1, 2), None, winSize=(21, 21), maxLevel=3
        )
        dt_lk = time.perf_counter() - t
        lk_ok = ok & (st.reshape(-1) == 1)
        epe_lk = np.linalg.norm(p1.reshape(-1, 2) - c - g, axis=1)[lk_ok]
        rows.append(
            {
                "frame": i,
                "windows": int(ok.sum()),
                "epe_mean": float(epe.mean()),
                "epe_gt1_frac": float(np.mean(epe > 1.0)),
                "ms": dt * 1e3,
                "lk_epe_mean": float(epe_lk.mean()),
                "lk_ms": dt_lk * 1e3,
            }
        )
        last = (img0, res, i)
    sim.close()
    agg = {
        "pairs": len(rows),
        "windows_per_pair": int(np.asarray(last[1].centers).shape[0]),
        "compile_s": compile_s,
        "epe_mean_px": float(np.mean([r["epe_mean"] for r in rows])),
        "epe_gt1_frac": float(np.mean([r["epe_gt1_frac"] for r in rows])),
        "ms_per_pair_median": float(np.median([r["ms"] for r in rows])),
        "lk_epe_mean_px": float(np.mean([r["lk_epe_mean"] for r in rows])),
        "lk_ms_per_pair_median": float(np.median([r["lk_ms"] for r in rows])),
        "per_pair": rows,
    }
    return agg, last


def _plots(out: Path, tracks: dict, flow_last) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    written = []
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    ax = axes[0]
    ok = tracks["gps_ok"]
    ax.plot(tracks["p_gt"][:, 1], tracks["p_gt"][:, 0], "k-", lw=2, label="ground truth")
    ax.plot(
        tracks["p_gps"][ok, 1], tracks["p_gps"][ok, 0], ".", ms=2, color="tab:orange", label="GPS"
    )
    ax.plot(
        tracks["p_ins"][:, 1], tracks["p_ins"][:, 0], "-", lw=1, color="tab:blue", label="INS EKF"
    )
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("trajectory (NED, top view)")
    ax = axes[1]
    err = tracks["p_ins"] - tracks["p_gt"]
    for k, (name, col) in enumerate(zip("NED", ("tab:red", "tab:green", "tab:blue"), strict=True)):
        ax.plot(tracks["t"], err[:, k], color=col, lw=1, label=f"{name} error")
        ax.fill_between(
            tracks["t"], -3 * tracks["sd"][:, k], 3 * tracks["sd"][:, k], color=col, alpha=0.12
        )
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m")
    ax.set_title("INS position error and 3-sigma bounds")
    ax.legend(fontsize=8)
    ax = axes[2]
    ax.plot(tracks["t"], tracks["att_err"], lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("deg")
    ax.set_title("INS attitude error")
    fig.tight_layout()
    p = out / "ins.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(str(p))
    if flow_last is not None:
        img0, res, i = flow_last
        try:
            from jvslam.viz import plot_flow_field

            p = out / "flow.png"
            plot_flow_field(
                p,
                img0,
                np.asarray(res.centers),
                np.asarray(res.flow),
                quality=np.asarray(res.quality),
                failed=np.asarray(res.failed),
                title=f"frame {i} -> {i + 1}",
            )
            written.append(str(p))
        except Exception as e:  # noqa: BLE001 - a plot must never fail the run
            info(f"flow plot skipped: {type(e).__name__}: {e}")
    return written


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from jvslam.io import build_replay_steps, read_mcap, summarize

    t_all = time.perf_counter()
    if args.flight is not None:
        if not args.flight.exists():
            raise CliError(f"{args.flight}: no such file")
        path, sim_s = args.flight, 0.0
    else:
        if args.duration < 5.0:
            raise CliError("--duration must be at least 5 s")
        path, sim_s = _default_flight(args.duration, args.seed, args.regenerate, args.quiet)
    ds = read_mcap(path)
    cfg = _sim_config_from(ds)
    summ = summarize(ds)
    steps = build_replay_steps(ds)  # offset 0: the true camera offset is for calibration to find
    info(f"flight {path}: {len(steps)} replay steps, K = {steps.imu_accel.shape[1]} IMU slots")
    ins, tracks = _run_ins(ds, steps, args.quiet)
    flow, flow_last = _run_flow(ds, cfg, max(1, args.flow_pairs), args.quiet)
    args.out.mkdir(parents=True, exist_ok=True)
    plots = [] if args.no_plots else _plots(args.out, tracks, flow_last)
    summary = {
        "flight": str(path),
        "simulate_s": sim_s,
        "camera": summ.get("cameras", {}).get("camera", {}),
        "ins": ins,
        "flow": flow,
        "plots": plots,
        "total_s": time.perf_counter() - t_all,
    }
    import json

    from jvslam.cli._common import to_jsonable

    (args.out / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2))
    if args.json:
        emit_json(summary)
        return 0
    pr = print
    pr(f"jvslam demo: {path}")
    cam = summary["camera"] or {}
    if cam:
        iv = cam.get("interval_ms", {})
        pr(
            f"  camera: {cam.get('frames', '?')} frames at {cam.get('rate_hz', 0.0):.2f} fps "
            f"(intervals {iv.get('min', 0):.0f}-{iv.get('max', 0):.0f} ms)"
        )
    pr(
        f"  INS EKF over {ins['steps']} frames: {ins['steps_per_s']:.0f} steps/s after a "
        f"{ins['compile_and_first_run_s']:.1f} s compile"
    )
    pr(
        f"    position RMSE {ins['position_rmse_m']['ins']:.2f} m (GPS alone "
        f"{ins['position_rmse_m']['gps']:.2f} m), attitude RMSE "
        f"{ins['attitude_rmse_deg']['ins']:.2f} deg "
        f"(flight controller {ins['attitude_rmse_deg']['flight_controller']:.2f} deg)"
    )
    pr(
        f"  optical flow on {flow['pairs']} pairs x {flow['windows_per_pair']} windows: mean EPE "
        f"{flow['epe_mean_px']:.3f} px in {flow['ms_per_pair_median']:.1f} ms/pair "
        f"(OpenCV LK {flow['lk_epe_mean_px']:.3f} px in {flow['lk_ms_per_pair_median']:.1f} ms)"
    )
    pr(f"  outputs: {args.out}/summary.json" + "".join(f", {p}" for p in plots))
    _ = np
    return 0
