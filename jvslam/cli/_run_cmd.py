"""``jvslam run``: EKF-SLAM over a flight (camera + IMU + GPS / attitude / baro / magnetometer).

Writes to --out: trajectory.tum (body pose in NED, telemetry clock), slam.mcap (open it in
Foxglove: poses, landmarks, the camera image with search ellipses), summary.json (metrics,
timings, status counts; also --json), frames.csv and diagnostics.npz (per frame), and plots
(camera_view.png, map_3d.png, errors.png). Metrics against ground truth appear when the file has
it (simulated flights, EuRoC); SLAM is printed next to the INS-only filter, GPS alone and the
flight controller's attitude.

Calibration: --calibration CALIB.yaml (from 'jvslam calibrate'), --calibration truth (a
simulated file's recorded calibration: ablations only), or nothing: the time offset and camera
mount rotation are then estimated from the flight.

Sensors: each telemetry stream is used when present (switches in --config). The magnetometer is
fused where no flight-controller attitude is (that attitude already contains the FC's own
magnetometer), after fitting its field and hard-iron offset on the flight. A flight without an
IMU runs a constant-velocity robot (motion_model = "auto"; no INS reference then).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from jvslam.cli._common import CliError, add_common_flags, emit_json


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "run",
        help="EKF-SLAM over a flight: trajectory, map, Foxglove MCAP, metrics, plots",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("flight", type=Path, help="flight file (MCAP / ROS 2 bag)")
    p.add_argument(
        "--calibration",
        default=None,
        metavar="CALIB.yaml|truth",
        help="camera calibration YAML, or 'truth' for a simulated file's recorded calibration",
    )
    p.add_argument("--config", type=Path, default=None, help="SLAM configuration (TOML)")
    p.add_argument("--out", type=Path, default=Path("jvslam-run"), help="output folder")
    p.add_argument("--no-compare", action="store_true", help="skip the INS-only reference run")
    p.add_argument("--no-mcap", action="store_true", help="do not write slam.mcap")
    p.add_argument("--no-images", action="store_true", help="slam.mcap without camera images")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--settle",
        type=float,
        default=5.0,
        help="seconds at the start left out of the metrics (default 5)",
    )
    p.add_argument(
        "--write-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the default (or --config) configuration as TOML to FILE and exit",
    )
    add_common_flags(p)
    p.set_defaults(func=run)
    return p


def print_summary(s: dict, pr=print) -> None:
    """The human-readable table of a run summary."""
    m = s.get("metrics", {})
    pr(f"jvslam run: {s['flight']} ({s['frames']} frames, {s['mode']})")
    pr(f"  calibration: {s['calibration']['source']}")
    mg = s.get("magnetometer") or {}
    if mg.get("used"):
        pr(
            f"  magnetometer: fused; {mg['strength_ut']:.1f} uT, declination "
            f"{mg['declination_deg']:+.1f} deg, hard iron "
            + ", ".join(f"{v:.1f}" for v in mg["hard_iron_ut"])
            + f" uT (fitted against the {mg['source']})"
        )
    elif mg.get("reason") and mg.get("reason") != "no magnetometer":
        pr(f"  magnetometer: not fused ({mg['reason']})")
    mp = s.get("map", {})
    pr(
        f"  map: median {mp.get('active_median')} active landmarks, {mp.get('n_new', 0)} created, "
        f"{mp.get('n_deleted', 0)} deleted, {mp.get('n_reobserved', 0)} re-observed from the "
        "persistent map"
    )
    tm = s.get("timings", {})
    if "step_ms_median" in tm:
        pr(
            f"  speed: median step {tm['step_ms_median']:.1f} ms "
            f"({1e3 / max(tm['step_ms_median'], 1e-9):.0f} Hz), "
            f"compile {tm.get('compile_s', 0):.1f} s"
            + (f", peak memory {tm['peak_rss_mb']:.0f} MiB" if "peak_rss_mb" in tm else "")
        )
    if m:
        pr("  error vs ground truth (after the first settle seconds):")
        pr(f"    {'':18s} {'ATE m':>8s} {'ATE SE3 m':>10s} {'attitude deg':>13s}")
        for name in ("slam", "ins", "gps", "flight_controller"):
            if name not in m:
                continue
            r = m[name]
            a = r.get("ate_none", {}).get("rmse")
            b = r.get("ate_se3", {}).get("rmse")
            c = r.get("attitude_rmse_deg")
            f = lambda v, w: f"{v:{w}.3f}" if v is not None else " " * (w - 1) + "-"  # noqa: E731
            pr(f"    {name:18s} {f(a, 8)} {f(b, 10)} {f(c, 13)}")
        r = s.get("ratios", {})
        parts = [f"{k} {v:.2f}" for k, v in r.items() if v is not None]
        if parts:
            pr("    ratios: " + ", ".join(parts))
        c = s.get("consistency", {}).get("pose")
        if c:
            pr(
                f"    pose NEES inside its 95% band {100 * c['inside_band_frac']:.0f}% of frames "
                f"(below the upper bound {100 * c['below_upper_frac']:.0f}%)"
            )
    st = s.get("status", {})
    bad = {k: v for k, v in st.items() if v and k != "ok_steps"}
    pr(f"  status: {st.get('ok_steps', 0)} clean steps" + (f"; {bad}" if bad else ""))
    files = s.get("files", {})
    if files:
        pr("  outputs: " + ", ".join(files.values()))


def run(args: argparse.Namespace) -> int:
    from jvslam.pipeline import RunError, run_flight

    if args.write_config is not None:
        from jvslam.filters import SlamConfig

        cfg = SlamConfig.from_toml(args.config) if args.config else SlamConfig()
        cfg.to_toml(args.write_config)
        print(f"wrote {args.write_config}")
        return 0
    if not args.flight.exists():
        raise CliError(f"{args.flight}: no such file or folder")
    if args.config is not None and not args.config.exists():
        raise CliError(f"{args.config}: no such config file")
    if args.calibration not in (None, "truth") and not Path(args.calibration).exists():
        raise CliError(f"{args.calibration}: no such calibration file")
    from jvslam._cache import enable_compilation_cache

    enable_compilation_cache()
    try:
        s = run_flight(
            args.flight,
            calibration=args.calibration,
            config=args.config,
            out_dir=args.out,
            compare=not args.no_compare,
            foxglove=not args.no_mcap,
            foxglove_images=not args.no_images,
            plots=not args.no_plots,
            settle_s=args.settle,
            progress=not args.quiet,
        )
    except RunError as e:
        raise CliError(str(e)) from e
    if args.json:
        emit_json(s)
    else:
        print_summary(s)
    return 0
