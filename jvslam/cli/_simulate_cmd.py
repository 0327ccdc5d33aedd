"""``jvslam simulate``: render a deterministic simulated UAV flight with ground truth to MCAP."""

from __future__ import annotations

import argparse
import sys
import time

from jvslam.cli import _common


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "simulate",
        help="write a simulated flight (camera + telemetry + ground truth) to MCAP",
        description=(
            "Simulate a small UAV flight over procedurally textured terrain: a 640x480 RGB "
            "camera with lens distortion, a tilted mount and a camera-clock offset, jittered "
            "~18.3 fps frames, IMU/mag/baro/GPS and flight-controller EKF telemetry, and the "
            "ground truth (trajectory, calibration in the metadata). Deterministic from --seed. "
            "See docs/simulator.md."
        ),
    )
    p.add_argument(
        "--duration",
        type=float,
        default=60.0,
        metavar="S",
        help="flight duration in seconds (default 60)",
    )
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    p.add_argument(
        "--out",
        default="flight.mcap",
        metavar="FILE",
        help="output MCAP file (default flight.mcap)",
    )
    p.add_argument(
        "--profile",
        choices=("fixed-wing", "quadcopter"),
        default="fixed-wing",
        help="trajectory profile (default fixed-wing)",
    )
    p.add_argument(
        "--supersample",
        type=int,
        default=1,
        metavar="K",
        help="rays per pixel side, odd (default 1): K x K rays per pixel remove the far-field "
        "aliasing near the horizon (~0.5 px flow errors there with 1 ray), ~K^2 x render time",
    )
    p.add_argument(
        "--workers",
        choices=("auto", "threads", "processes"),
        default=None,
        help="render on 2 worker processes or 2 threads (default: $JVSLAM_SIM_WORKERS, else "
        "auto = processes for flights of at least 10 s; same output either way)",
    )
    _common.add_common_flags(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from jvslam.sim import (
        SimConfig,
        choose_mode,  # validates $JVSLAM_SIM_WORKERS up front
        frame_count,
        write_simulated_flight_dataset,  # also returns the Dataset
    )

    if args.duration <= 0 or args.duration > 1800:
        # the 1 kHz truth and IMU arrays take ~0.4 GB per 1000 s of flight
        raise _common.CliError(f"--duration must be in (0, 1800] s, got {args.duration}")
    out = Path(args.out)
    if out.parent and not out.parent.exists():
        raise _common.CliError(f"output folder {str(out.parent)!r} does not exist")
    try:
        cfg = SimConfig(
            duration_s=float(args.duration),
            seed=int(args.seed),
            profile=args.profile,
            supersample=int(args.supersample),
        )
    except ValueError as e:
        raise _common.CliError(str(e)) from None
    try:
        choose_mode(cfg.duration_s, args.workers)
    except ValueError as e:  # bad $JVSLAM_SIM_WORKERS
        raise _common.CliError(str(e)) from None
    t0 = time.perf_counter()
    n_frames = frame_count(cfg)
    if not args.json:
        _common.info(
            f"simulating {cfg.profile} flight: {cfg.duration_s:g} s, seed {cfg.seed}, "
            f"{n_frames} frames -> {out}",
        )
    show = not (args.quiet or args.json)
    try:
        _, ds = write_simulated_flight_dataset(cfg, out, progress=show, workers=args.workers)
    except OSError as e:
        raise _common.CliError(f"cannot write {out}: {e}") from None
    dt = time.perf_counter() - t0
    summary = {
        "out": str(out),
        "profile": cfg.profile,
        "seed": cfg.seed,
        "duration_s": cfg.duration_s,
        "frames": n_frames,
        "fps_mean": float(ds.images["camera"].rate_hz),
        "streams": {k: len(s) for k, s in ds.streams.items()},
        "bytes": out.stat().st_size,
        "wall_s": dt,
        "t_offset_cam_to_imu": cfg.t_offset_cam_to_imu,
        "mount_rpy_deg": list(cfg.mount_rpy_deg),
    }
    if args.json:
        _common.emit_json(summary)
    else:
        print(
            f"wrote {out} ({summary['bytes'] / 1e6:.1f} MB): {n_frames} frames at "
            f"{summary['fps_mean']:.1f} fps, "
            + ", ".join(f"{k} {v}" for k, v in summary["streams"].items())
            + f" in {dt:.1f} s",
            file=sys.stdout,
        )
    return 0
