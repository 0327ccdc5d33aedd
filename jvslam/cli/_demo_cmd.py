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
    p.add_argument(
        "--calibration",
        choices=("estimate", "truth"),
        default="estimate",
        help="camera calibration for the EKF-SLAM: 'estimate' (default) finds the clock offset "
        "and mount rotation from the flight with jvslam.calibration, as for a real flight; "
        "'truth' uses the simulator's recorded values (ablation)",
    )
    p.add_argument("--no-slam", action="store_true", help="skip the EKF-SLAM part")
    p.add_argument("--regenerate", action="store_true", help="re-simulate even if cached")
    p.add_argument("--no-plots", action="store_true", help="skip writing PNG plots")
    add_common_flags(p)
    p.set_defaults(func=run)
    return p


def cache_dir() -> Path:
    """Where the default flight is cached: the jvslam cache folder ($JVSLAM_CACHE_DIR, else
    $XDG_CACHE_HOME/jvslam, else ~/.cache/jvslam; see ``jvslam cache``)."""
    from jvslam import cache_dir as _dir

    return _dir()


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
    if not quiet:
        info(f"INS EKF over {len(steps)} steps (compiles on first use, then cached)...")
    t = time.perf_counter()
    out = run_ins(steps, meas)
    jax_block(out)
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    out = run_ins(steps, meas)
    jax_block(out)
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
    fc_ape = ape_rotation(fc, gt_i.subset(att_ok))
    fc_att = fc_ape.stats["rmse"]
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
        "att_err_fc": np.asarray(fc_ape.values),
        "att_ok": att_ok,
    }
    return res, tracks


def jax_block(tree) -> None:  # noqa: ANN001
    """Wait for every array of ``tree`` (JAX dispatches asynchronously)."""
    import jax

    jax.block_until_ready(tree)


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
    (p0, q0), (p1, q1) = sim.frame_pose(i), sim.frame_pose(i + 1)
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

    from jvslam.cli._flow_cmd import compiled_flow
    from jvslam.flow import FlowConfig
    from jvslam.sim import Simulation

    cam = ds.images["camera"]
    n = len(cam)
    if n < 2:
        raise CliError(f"{ds.source}: fewer than two camera frames")
    sim = Simulation(cfg)
    # Frames in the air: the first frame at least 30 m above the take-off point after 60 % of
    # the flight (or the last frames of a short flight).
    t_cam = np.asarray(sim.t_frames)
    alt = np.array([-sim.frame_pose(k)[0][2] for k in range(n)])
    cand = np.flatnonzero((alt > 30.0) & (t_cam >= 0.6 * t_cam[-1]))
    start = int(cand[0]) if cand.size else max(0, n - 1 - n_pairs)
    idx = list(range(start, min(n - 1, start + n_pairs)))
    fc = FlowConfig()
    flow_fn = compiled_flow(fc, (cam.height, cam.width), quiet=quiet)
    rows = []
    last = None
    first = True
    for i in progress(idx, total=len(idx), desc="flow", disable=quiet):
        img0, img1 = cam[i], cam[i + 1]
        if first:  # the first call also allocates; time the second
            flow_fn(img0, img1).flow.block_until_ready()
            first = False
        t = time.perf_counter()
        res = flow_fn(img0, img1)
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
                "windows": int(ok.sum()),  # windows with ground truth (not sky) and determinable
                "windows_lk": int(lk_ok.sum()),
                "epe_mean": float(epe.mean()),
                "epe_gt1_frac": float(np.mean(epe > 1.0)),
                "ms": dt * 1e3,
                "lk_epe_mean": float(epe_lk.mean()),
                "lk_ms": dt_lk * 1e3,
            }
        )
        last = (img0, res, i, g, ok)
    sim.close()
    agg = {
        "pairs": len(rows),
        "windows_per_pair": int(np.asarray(last[1].centers).shape[0]),
        "windows_with_gt": int(sum(r["windows"] for r in rows)),
        "windows_with_gt_per_pair": [r["windows"] for r in rows],
        "compile_s": flow_fn.seconds,
        "compile_source": flow_fn.source,
        "epe_mean_px": float(np.mean([r["epe_mean"] for r in rows])),
        "epe_gt1_frac": float(np.mean([r["epe_gt1_frac"] for r in rows])),
        "ms_per_pair_median": float(np.median([r["ms"] for r in rows])),
        "lk_epe_mean_px": float(np.mean([r["lk_epe_mean"] for r in rows])),
        "lk_ms_per_pair_median": float(np.median([r["lk_ms"] for r in rows])),
        "per_pair": rows,
    }
    return agg, last


# Colours that stand out against green / brown terrain and against each other.
_INS, _GPS, _FC, _GT = "#1f4fd8", "#ff7f0e", "#d62728", "black"
_AXES = ("#d62728", "#2ca02c", "#1f4fd8")  # N, E, D
_ARROW, _FAILED = "#ff00ff", "#00ffff"  # magenta arrows, cyan crosses


def _plots(out: Path, tracks: dict, flow_last) -> list[str]:
    """ins.png (trajectory, INS vs GPS position error, INS error with 3-sigma bands, INS vs
    flight-controller attitude error) and flow.png (arrows over the frame, error against
    the exact ground truth per window)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Patch

    written = []
    t = tracks["t"]
    ok = tracks["gps_ok"]
    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    ax = axes[0, 0]
    ax.plot(tracks["p_gt"][:, 1], tracks["p_gt"][:, 0], "-", color=_GT, lw=2, label="ground truth")
    ax.plot(tracks["p_gps"][ok, 1], tracks["p_gps"][ok, 0], ".", ms=2, color=_GPS, label="GPS")
    ax.plot(tracks["p_ins"][:, 1], tracks["p_ins"][:, 0], "-", lw=1, color=_INS, label="INS EKF")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("trajectory (NED, top view)")

    ax = axes[0, 1]
    e_ins = np.linalg.norm(tracks["p_ins"] - tracks["p_gt"], axis=1)
    e_gps = np.linalg.norm(tracks["p_gps"][ok] - tracks["p_gt"][ok], axis=1)
    ax.plot(t[ok], e_gps, ".", ms=2, color=_GPS, label="GPS alone")
    ax.plot(t, e_ins, "-", lw=1.2, color=_INS, label="INS EKF (GPS + IMU + attitude + baro)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m")
    ax.set_title("3-D position error against ground truth")
    ax.legend(fontsize=8)

    ax = axes[1, 0]
    err = tracks["p_ins"] - tracks["p_gt"]
    handles = []
    for k, (name, col) in enumerate(zip("NED", _AXES, strict=True)):
        (h,) = ax.plot(t, err[:, k], color=col, lw=1, label=f"{name} error")
        ax.fill_between(t, -3 * tracks["sd"][:, k], 3 * tracks["sd"][:, k], color=col, alpha=0.12)
        handles.append(h)
    handles.append(
        Patch(color="grey", alpha=0.3, label="shaded: the filter's +-3 sigma (axis colour)")
    )
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m")
    ax.set_title("INS position error per axis and its 3-sigma bounds")
    ax.legend(handles=handles, fontsize=8, loc="lower right", ncol=2, framealpha=0.9)

    ax = axes[1, 1]
    att_ok = tracks["att_ok"]
    ax.plot(
        t[att_ok], tracks["att_err_fc"], "-", lw=0.8, color=_FC, label="flight controller's EKF"
    )
    ax.plot(t, tracks["att_err"], "-", lw=1.2, color=_INS, label="INS EKF")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("deg")
    ax.set_title("attitude error against ground truth")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "ins.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    written.append(str(p))
    if flow_last is not None:
        try:
            written.append(str(_flow_plot(out / "flow.png", *flow_last)))
        except Exception as e:  # noqa: BLE001 - a plot must never fail the run
            info(f"flow plot skipped: {type(e).__name__}: {e}")
    return written


def _flow_plot(path: Path, img0, res, i: int, g, has_gt, scale: float = 3.0) -> Path:  # noqa: ANN001
    """Arrows (``scale`` x flow) over frame ``i`` and the end-point error per window."""
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.lines import Line2D

    c = np.asarray(res.centers)
    f = np.asarray(res.flow)
    bad = np.asarray(res.failed, bool)
    epe = np.linalg.norm(f - g, axis=1)
    fig, axes = plt.subplots(1, 2, figsize=(15, 5.8))
    ax = axes[0]
    ax.imshow(img0)
    good = ~bad
    ax.quiver(
        c[good, 0], c[good, 1], scale * f[good, 0], scale * f[good, 1],
        angles="xy", scale_units="xy", scale=1, color=_ARROW, width=0.0025,
        edgecolor="black", linewidth=0.3,
    )  # fmt: skip
    ax.plot(c[bad, 0], c[bad, 1], "x", color=_FAILED, ms=5, mew=1.2)
    ax.legend(
        handles=[
            Line2D([], [], color=_ARROW, lw=2, label=f"flow, arrows {scale:g}x the displacement"),
            Line2D(
                [], [], color=_FAILED, marker="x", ls="", label="failed window (FlowResult.failed)"
            ),
        ],
        loc="lower left",
        fontsize=8,
    )
    ax.set_title(f"jvslam flow, frame {i} -> {i + 1} ({len(c)} windows)")
    ax.set_axis_off()
    ax = axes[1]
    ax.imshow(np.asarray(img0) // 2 + 64)
    sc = ax.scatter(
        c[has_gt, 0], c[has_gt, 1], c=np.clip(epe[has_gt], 0, 2.0), cmap="magma", s=18,
        marker="s", vmin=0.0, vmax=2.0,
    )  # fmt: skip
    ax.plot(c[~has_gt, 0], c[~has_gt, 1], ".", color="white", ms=2)
    fig.colorbar(sc, ax=ax, fraction=0.035, pad=0.02, label="end-point error (px, clipped at 2)")
    ax.set_title(
        f"end-point error against the exact ground truth: mean {epe[has_gt].mean():.2f} px\n"
        f"over the {int(has_gt.sum())} windows with ground truth (white dots: none, e.g. sky)",
        fontsize=10,
    )
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _run_slam(ds, args: argparse.Namespace) -> dict:
    """Calibration from the flight (or the recorded truth), then EKF-SLAM with INS-only, GPS
    and flight-controller references, scored through jvslam.eval (jvslam.pipeline)."""
    import json

    import numpy as np

    from jvslam.pipeline import run_flight

    truth = json.loads(ds.metadata["jvslam.sim.truth"])
    cal_info: dict = {"source": args.calibration}
    if args.calibration == "estimate":
        from jvslam.calibration import calibrate_flight, rotation_error_deg

        info("  calibrating the camera against the gyro (time offset, mount rotation) ...")
        t = time.perf_counter()
        try:
            fc = calibrate_flight(ds)
        except Exception as e:  # noqa: BLE001 - the demo goes on with the recorded truth
            info(
                f"  calibration from the flight failed ({type(e).__name__}: {e}); the EKF-SLAM "
                "uses the simulator's recorded calibration instead"
            )
            cal_info.update({"source": "truth (estimate failed)", "error": f"{e}"})
            fc = None
    if args.calibration == "estimate" and fc is not None:
        R_true = np.asarray(truth["R_body_from_cam"], float).T
        cal_info.update(
            {
                "seconds": time.perf_counter() - t,
                "t_offset_cam_to_imu_s": fc.t_offset_cam_to_imu,
                "t_offset_std_s": fc.t_offset_std,
                "t_offset_true_s": truth["t_offset_cam_to_imu"],
                "t_offset_error_ms": 1e3 * (fc.t_offset_cam_to_imu - truth["t_offset_cam_to_imu"]),
                "rotation_error_deg": float(rotation_error_deg(fc.R_cam_from_body, R_true)),
                "warnings": list(fc.warnings),
            }
        )
        calibration = fc
    else:
        calibration = "truth"
    s = run_flight(
        ds,
        calibration=calibration,
        out_dir=args.out / "slam",
        plots=not args.no_plots,
        progress=not args.quiet,
        log=(lambda m: None) if args.quiet else (lambda m: info("  " + m)),
    )
    s["calibration_check"] = cal_info
    return s


def _print_slam(s: dict, pr) -> None:
    c = s.get("calibration_check", {})
    if c.get("source") == "estimate":
        pr(
            f"  calibration from the flight in {c['seconds']:.1f} s: camera clock offset "
            f"{1e3 * c['t_offset_cam_to_imu_s']:.1f} ms (true {1e3 * c['t_offset_true_s']:.1f}, "
            f"error {c['t_offset_error_ms']:+.2f} ms), mount rotation error "
            f"{c['rotation_error_deg']:.3f} deg"
        )
    elif "error" in c:
        pr(
            f"  calibration from the flight failed ({c['error']}); the EKF-SLAM used the "
            "simulator's recorded calibration"
        )
    else:
        pr("  calibration: the simulator's recorded truth (--calibration truth)")
    tm, mp = s.get("timings", {}), s.get("map", {})
    hz = 1e3 / tm["step_ms_median"] if tm.get("step_ms_median") else float("nan")
    pr(
        f"  EKF-SLAM over {s['frames']} frames: {hz:.0f} frames/s (median step "
        f"{tm.get('step_ms_median', float('nan')):.1f} ms) after a {tm.get('compile_s', 0):.1f} s "
        f"compile; median {mp.get('active_median', 0):.0f} active landmarks, "
        f"{mp.get('n_reobserved', 0)} re-observed from the persistent map"
    )
    m = s.get("metrics", {})

    def g(name, key):
        try:
            return m[name][key]["rmse"]
        except (KeyError, TypeError):
            return float("nan")

    pr(
        f"    position error after SE(3) alignment: SLAM {g('slam', 'ate_se3'):.2f} m, INS only "
        f"{g('ins', 'ate_se3'):.2f} m, GPS alone {g('gps', 'ate_se3'):.2f} m"
    )
    att = {k: m.get(k, {}).get("attitude_rmse_deg", float("nan")) for k in m}
    pr(
        f"    attitude: SLAM {att.get('slam', float('nan')):.2f} deg, INS only "
        f"{att.get('ins', float('nan')):.2f} deg, flight controller "
        f"{att.get('flight_controller', float('nan')):.2f} deg"
    )
    c = s.get("consistency", {}).get("pose")
    if c:
        pr(
            f"    pose NEES inside its 95% band {100 * c['inside_band_frac']:.0f}% of frames; "
            f"status: {s['status'].get('ok_steps', 0)} clean steps of {s['frames']}"
        )


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from jvslam import enable_compilation_cache, report_compiles
    from jvslam.io import build_replay_steps, read_mcap, summarize

    t_all = time.perf_counter()
    if args.flow_pairs < 1:
        raise CliError(f"--flow-pairs must be >= 1, got {args.flow_pairs}")
    if args.out.exists() and not args.out.is_dir():
        raise CliError(f"--out {args.out} exists and is not a folder")
    if args.flight is not None:
        if not args.flight.exists():
            raise CliError(f"{args.flight}: no such file")
        path, sim_s = args.flight, 0.0
    else:
        if args.duration < 5.0:
            raise CliError("--duration must be at least 5 s")
        path, sim_s = _default_flight(args.duration, args.seed, args.regenerate, args.quiet)
    enable_compilation_cache()
    ds = read_mcap(path)
    cfg = _sim_config_from(ds)
    summ = summarize(ds)
    steps = build_replay_steps(ds)  # offset 0: the true camera offset is for calibration to find
    info(f"flight {path}: {len(steps)} replay steps, K = {steps.imu_accel.shape[1]} IMU slots")
    # every XLA compilation of >= 2 s is printed as it finishes (with its source: compiled
    # or loaded from the cache); the rest are counted in the summary
    say = (lambda m: None) if args.quiet else (lambda m: info("  " + m))
    with report_compiles(say, min_s=2.0) as compiles:
        ins, tracks = _run_ins(ds, steps, args.quiet)
        flow, flow_last = _run_flow(ds, cfg, args.flow_pairs, args.quiet)
        slam = None if args.no_slam else _run_slam(ds, args)
    if not args.quiet:
        info(
            f"  {compiles['n']} XLA compilations ({compiles['n_cached']} from the cache) took "
            f"{compiles['seconds']:.1f} s; {compiles['n_small']} under 2 s not listed"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    plots = [] if args.no_plots else _plots(args.out, tracks, flow_last)
    summary = {
        "flight": str(path),
        "simulate_s": sim_s,
        "camera": summ.get("cameras", {}).get("camera", {}),
        "topics": summ,  # what `jvslam info` reports: every stream, its topic, count and rate
        "compilations": dict(compiles),
        "ins": ins,
        "flow": flow,
        "slam": slam,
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
    per = flow["windows_with_gt_per_pair"]
    pr(
        f"  optical flow on {flow['pairs']} pairs x {flow['windows_per_pair']} windows: mean EPE "
        f"{flow['epe_mean_px']:.3f} px over the {flow['windows_with_gt']} windows with ground "
        f"truth ({min(per)}-{max(per)} per pair; sky has none) in "
        f"{flow['ms_per_pair_median']:.1f} ms/pair "
        f"(OpenCV LK on the same windows {flow['lk_epe_mean_px']:.3f} px in "
        f"{flow['lk_ms_per_pair_median']:.1f} ms)"
    )
    if slam is not None:
        _print_slam(slam, pr)
        plots = plots + [f"{args.out}/slam/ (trajectory.tum, slam.mcap, plots)"]
    pr(f"  outputs: {args.out}/summary.json" + "".join(f", {p}" for p in plots))
    _ = np
    return 0
