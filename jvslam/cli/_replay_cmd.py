"""``jvslam replay FILE``: replay a flight, paced (real time x rate) or as fast as possible."""

from __future__ import annotations

import argparse
import sys
import time

from jvslam.cli import _common


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "replay",
        help="replay a flight in log-time order, paced or as fast as possible",
        description=(
            "Replay every stream of an MCAP file / rosbag2 directory / ROS 1 bag in log-time "
            "order (camera placed on the telemetry clock with --offset-camera: t_imu = t_cam + "
            "offset). Paced by default (each message delivered at its log time / rate, sleep then "
            "spin); prints per-stream counts and delivery-lateness percentiles. --fast iterates as "
            "fast as possible and reports throughput. Ctrl-C stops and prints the stats so far."
        ),
    )
    p.add_argument("file", help=".mcap file, rosbag2 directory or ROS 1 .bag")
    p.add_argument(
        "--rate",
        type=float,
        default=1.0,
        metavar="R",
        help="playback speed factor (default 1 = real time; 0.25 = slow motion)",
    )
    p.add_argument(
        "--skip", type=float, default=0.0, metavar="S", help="skip the first S seconds of the log"
    )
    p.add_argument(
        "--start-offset",
        type=float,
        default=None,
        metavar="S",
        help="start at absolute log time S (seconds on the log clock, t_ns * 1e-9)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="replay only S seconds of log time",
    )
    p.add_argument(
        "--offset-camera",
        type=float,
        default=0.0,
        metavar="S",
        help="camera-to-IMU time offset in seconds (t_imu = t_cam + S)",
    )
    p.add_argument(
        "--streams",
        default=None,
        metavar="A,B",
        help="comma-separated stream names to replay (default: all)",
    )
    p.add_argument("--fast", action="store_true", help="as fast as possible, no pacing")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace under Linux SCHED_FIFO (needs root / CAP_SYS_NICE): sub-ms jitter under load",
    )
    p.add_argument(
        "--spin-ms",
        type=float,
        default=None,
        metavar="MS",
        help="busy-wait the last MS of each wait (default 0.1, 1.5 with --realtime)",
    )
    p.add_argument(
        "--decode", action="store_true", help="fetch every payload (decode frames) while replaying"
    )
    p.add_argument(
        "--steps",
        action="store_true",
        help="also build the fixed-shape per-frame steps and summarise them",
    )
    _common.add_topics_flag(p)
    _common.add_common_flags(p)
    p.set_defaults(func=run)
    return p


def _load(args: argparse.Namespace):  # noqa: ANN202 - Dataset
    import warnings
    from pathlib import Path

    from jvslam.io import DatasetError, read_mcap

    if not Path(args.file).exists():
        raise _common.CliError(f"file not found: {args.file}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return read_mcap(args.file, args.topics)
    except DatasetError as e:
        raise _common.CliError(str(e)) from None


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from jvslam.io import (
        DatasetError,
        PacedReplayer,
        iter_messages,
        lateness_stats,
        merge_order,
        replay_window_ns,
    )

    if not args.rate > 0:
        raise _common.CliError(f"--rate must be > 0, got {args.rate}")
    if args.skip < 0:
        raise _common.CliError(f"--skip must be >= 0, got {args.skip}")
    ds = _load(args)
    streams = None if args.streams is None else [s for s in args.streams.split(",") if s]
    offsets = {}
    if args.offset_camera and "camera" in ds.images and (streams is None or "camera" in streams):
        offsets["camera"] = int(round(args.offset_camera * 1e9))
    try:
        t0, t1 = replay_window_ns(ds, args.skip, args.start_offset, args.duration, streams, offsets)
        order = merge_order(ds, streams, t0, t1, offsets)
    except DatasetError as e:
        raise _common.CliError(str(e)) from None
    log_s = (int(order.t_ns[-1]) - int(order.t_ns[0])) * 1e-9 if len(order) else 0.0
    summary: dict = {
        "file": str(args.file),
        "mode": "fast" if args.fast else "paced",
        "offset_camera_s": args.offset_camera,
        "start_ns": t0,
        "log_duration_s": log_s,
        "n_messages": len(order),
    }

    if args.fast:
        counts: dict[str, int] = {}
        t_wall = time.perf_counter()
        n = 0
        interrupted = False
        try:
            for m in iter_messages(ds, streams, t0, t1, offsets):
                if args.decode:
                    _ = m.sample
                counts[m.stream] = counts.get(m.stream, 0) + 1
                n += 1
        except KeyboardInterrupt:
            interrupted = True
        wall = time.perf_counter() - t_wall
        summary.update(
            counts=counts,
            n_delivered=n,
            wall_s=wall,
            msgs_per_s=n / wall if wall > 0 else 0.0,
            interrupted=interrupted,
        )
    else:
        rep = PacedReplayer(
            ds,
            rate=args.rate,
            skip_s=args.skip,
            start_offset_s=args.start_offset,
            offsets_ns=offsets,
            duration_s=args.duration,
            streams=streams,
            spin_s=None if args.spin_ms is None else args.spin_ms * 1e-3,
            realtime=args.realtime,
        )
        if not args.json:
            _common.info(
                f"replaying {len(rep)} messages, {log_s:.1f} s of log at {args.rate}x "
                f"(~{log_s / args.rate:.1f} s); Ctrl-C stops"
            )
        if args.decode:
            stats = rep.run(lambda m: m.sample)
        else:
            stats = rep.run(lambda m: None)
        per_stream = {}
        for c, name in enumerate(rep.order.names):
            sel = rep.order.code[: stats.n_delivered] == c
            per_stream[name] = lateness_stats(stats.lateness_ns[sel])
        summary.update(stats.summary(), rate=args.rate, lateness_per_stream=per_stream)

    if args.steps:
        from jvslam.io import build_replay_steps

        try:
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                st = build_replay_steps(ds, args.offset_camera)
        except DatasetError as e:
            raise _common.CliError(f"cannot build replay steps: {e}") from None
        summary["steps"] = {
            "n_steps": len(st),
            "max_imu_per_step": st.info.max_imu_per_step,
            "aux_streams": list(st.info.aux_streams),
            "n_imu_gap_steps": int(np.sum(st.imu_gap)),
            "n_dropped_before_imu": st.info.n_dropped_before_imu,
            "n_dropped_after_imu": st.info.n_dropped_after_imu,
            "warnings": list(st.info.warnings),
        }

    if args.json:
        _common.emit_json(summary)
        return 130 if summary.get("interrupted") else 0
    out = sys.stdout
    print(
        f"{summary['mode']} replay of {args.file}: {summary['n_messages']} messages, "
        f"{log_s:.2f} s of log",
        file=out,
    )
    counts = summary["counts"]
    if args.fast:
        print(
            f"  {summary['n_delivered']} messages in {summary['wall_s']:.3f} s = "
            f"{summary['msgs_per_s']:.0f} msg/s",
            file=out,
        )
        for name, c in counts.items():
            print(f"  {name:<16} {c:>9}", file=out)
    else:
        lat = summary["lateness"]
        print(
            f"  rate {args.rate}x, wall {summary['wall_duration_s']:.2f} s, "
            f"late (> {summary['late_threshold_ms']} ms): {summary['n_late']}",
            file=out,
        )
        print(
            f"  {'stream':<16} {'count':>8} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} "
            f"{'max ms':>8}",
            file=out,
        )
        rows = [
            (name, counts.get(name, 0), summary["lateness_per_stream"][name])
            for name in summary["lateness_per_stream"]
        ]
        rows.append(("all", summary["n_delivered"], lat))
        for name, c, s in rows:
            print(
                f"  {name:<16} {c:>8} {s['p50_ms']:>8.3f} {s['p90_ms']:>8.3f} "
                f"{s['p99_ms']:>8.3f} {s['max_ms']:>8.3f}",
                file=out,
            )
    if "steps" in summary:
        s = summary["steps"]
        print(
            f"  steps: {s['n_steps']} frames, K = {s['max_imu_per_step']}, "
            f"{s['n_imu_gap_steps']} with IMU gaps, dropped {s['n_dropped_before_imu']} before / "
            f"{s['n_dropped_after_imu']} after IMU; aux {', '.join(s['aux_streams'])}",
            file=out,
        )
    if summary.get("interrupted"):
        print("  (interrupted)", file=out)
        return 130
    return 0
