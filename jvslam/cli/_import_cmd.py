"""``jvslam import {video,telemetry,gopro,px4,euroc,rosbag,camera,opl} INPUT --out FILE.mcap``."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

from jvslam.cli import _common

_KINDS = {
    "video": "a video file (mp4/mov/avi) with real per-frame timestamps, optionally plus a "
    "telemetry CSV",
    "telemetry": "a flight-controller telemetry CSV (column map: docs/importers.md)",
    "gopro": "a GoPro MP4 with GPMF telemetry (or a raw GPMF .raw/.bin payload)",
    "px4": "a PX4 ULog (.ulg)",
    "euroc": "an EuRoC / ASL mav0 folder",
    "rosbag": "a ROS 2 .mcap, a rosbag2 folder or a ROS 1 .bag",
    "camera": "the IMU (and frames) of any camera / logger file telemetry-parser reads (Sony, "
    "Insta360, DJI, GoPro, Betaflight blackbox, Gyroflow .gcsv, ...)",
    "opl": "an OpenPilot / LibrePilot ground-station log (.opl, UAVTalk) with the firmware's "
    "UAVObject XML definitions",
}


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "import",
        help="convert recorded data to a jvslam MCAP",
        description="Import recorded data into a jvslam Dataset, print what was found "
        "(streams, counts, rates, duration, header vs measured fps) and write it "
        "as MCAP with --out.",
    )
    sub = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    for kind, text in _KINDS.items():
        p = sub.add_parser(kind, help=text, description=f"Import {text}.")
        p.add_argument("input", type=Path, help="input file or folder")
        p.add_argument("--out", "-o", type=Path, help="output .mcap (omit to only summarise)")
        p.add_argument(
            "--image-format",
            choices=("jpeg", "png", "raw"),
            default="jpeg",
            help="how frames are stored in the MCAP (default jpeg)",
        )
        p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
        if kind in ("video", "telemetry"):
            if kind == "video":
                p.add_argument("--telemetry", type=Path, help="telemetry CSV to add")
                p.add_argument(
                    "--time-offset",
                    type=float,
                    default=0.0,
                    help="seconds added to frame times (camera -> telemetry clock)",
                )
            p.add_argument("--columns", help="column map JSON file or inline JSON object")
        if kind == "gopro":
            p.add_argument("--no-frames", action="store_true", help="telemetry only")
            p.add_argument(
                "--payload-duration",
                type=float,
                default=1.0,
                help="seconds per payload for raw GPMF chunks (default 1)",
            )
            p.add_argument(
                "--imu-rate",
                choices=("gyro", "accel"),
                default="gyro",
                help="when gyro and accel rates differ (HERO5: 400/200 Hz): /imu/data at the "
                "gyro's rate with accel interpolated (default), or at the accel's",
            )
        if kind == "camera":
            p.add_argument("--no-frames", action="store_true", help="telemetry only")
            p.add_argument(
                "--imu-orientation",
                metavar="XYZ",
                help="remap telemetry-parser's normalized IMU axes first (Gyroflow's IMU "
                "orientation string, lower case = negated, e.g. yXZ)",
            )
        if kind == "px4":
            p.add_argument("--instance", type=int, default=0, help="multi-instance id")
        if kind == "euroc":
            p.add_argument("--camera", default="cam0", help="camera folder (default cam0)")
            p.add_argument(
                "--strict", action="store_true", help="fail on bad rows instead of dropping them"
            )
        if kind == "rosbag":
            p.add_argument(
                "--topics",
                "--topic-map",
                dest="topics",
                metavar="FILE",
                help="topic map (TOML or JSON: canonical stream name = topic), as for info "
                "and replay; --topic-map is the old name",
            )
        if kind == "opl":
            p.add_argument(
                "--uavobjects",
                type=Path,
                required=True,
                metavar="DEFS_DIR",
                help="folder of the firmware's UAVObject XMLs (shared/uavobjectdefinition)",
            )
            p.add_argument("--strict", action="store_true", help="fail instead of repairing")
            p.add_argument(
                "--receive-time",
                action="store_true",
                help="stamp every sample with the GCS receive time, even where the FC's own "
                "timestamp is logged",
            )
        _common.add_common_flags(p)
        p.set_defaults(func=run)
    return parser


def _load(args: argparse.Namespace):
    from jvslam.io import importers as im

    k = args.kind
    if k == "video":
        return im.import_video(args.input, args.telemetry, args.columns, args.time_offset)
    if k == "telemetry":
        return im.import_telemetry_csv(args.input, args.columns)
    if k == "gopro":
        if args.input.suffix.lower() in (".raw", ".bin", ".gpmf"):
            return im.import_gpmf_raw(args.input, args.payload_duration, args.imu_rate)
        return im.import_gopro(args.input, frames=not args.no_frames, imu_rate=args.imu_rate)
    if k == "camera":
        return im.import_camera(
            args.input, frames=not args.no_frames, imu_orientation=args.imu_orientation
        )
    if k == "px4":
        return im.import_px4_ulog(args.input, args.instance)
    if k == "euroc":
        return im.import_euroc(args.input, args.camera, strict=args.strict)
    if k == "rosbag":
        return im.import_rosbag(args.input, args.topics)
    if k == "opl":
        return im.import_opl(
            args.input,
            args.uavobjects,
            strict=args.strict,
            time_source="receive" if args.receive_time else "auto",
            progress=not args.quiet,
        )
    raise _common.CliError(f"unknown kind {k!r}")


@contextlib.contextmanager
def quiet_native(out: list[str]) -> Iterator[None]:
    """Keep native libraries' stderr chatter (FFmpeg, libpng, OpenCV), libraries' print()s and
    Python warnings off the terminal: all are collected into ``out`` (one line each, repeats
    counted) for the summary's warnings. Python's own ``sys.stderr`` (progress bars, errors)
    still reaches it."""
    import tempfile

    try:
        fd = sys.stderr.fileno()
        sys.stderr.flush()
        saved = os.dup(fd)
    except (AttributeError, OSError, ValueError):  # no real stderr (e.g. captured in tests)
        saved = None
    tmp = tempfile.TemporaryFile()
    old_stderr = sys.stderr
    if saved is not None:
        os.dup2(tmp.fileno(), fd)
        sys.stderr = os.fdopen(os.dup(saved), "w", buffering=1)
    import io

    printed = io.StringIO()  # libraries that print() (pyulog) would corrupt --json on stdout
    try:
        with warnings.catch_warnings(record=True) as rec, contextlib.redirect_stdout(printed):
            warnings.simplefilter("always")
            yield
    finally:
        if saved is not None:
            sys.stderr.flush()
            sys.stderr.close()
            sys.stderr = old_stderr
            os.dup2(saved, fd)
            os.close(saved)
        tmp.seek(0)
        native = tmp.read().decode("utf-8", "replace").splitlines()
        native += printed.getvalue().splitlines()
        tmp.close()
        for w in rec:
            text = str(w.message)
            if "problem(s) while reading" in text:  # repeated in Dataset.warnings already
                continue
            out.append(f"{w.category.__name__}: {text}")
        counts: dict[str, int] = {}
        for line in native:
            if line.strip():
                counts[line.strip()] = counts.get(line.strip(), 0) + 1
        for line, n in counts.items():
            out.append(f"library message: {line}" + (f" (x{n})" if n > 1 else ""))


def run(args: argparse.Namespace) -> int:
    from jvslam.io import DatasetError
    from jvslam.io.importers import format_summary, summarize

    extra: list[str] = []
    try:
        with quiet_native(extra):
            ds = _load(args)
    except DatasetError as e:
        raise _common.CliError(str(e)) from e
    ds.warnings.extend(w for w in extra if w not in ds.warnings)
    summary = summarize(ds)
    if args.kind == "opl":
        from jvslam.io.importers import format_opl_summary, opl_summary

        summary["opl"] = opl_summary(ds)
    if not args.json:
        print(format_summary(summary))
        if summary.get("opl"):
            print(format_opl_summary(summary["opl"]))
    if args.out is not None:
        try:
            from jvslam.io import write_mcap
        except ImportError as e:  # pragma: no cover - the writer ships with jvslam.io
            raise _common.CliError(f"MCAP writer unavailable ({e})") from e
        if args.out.suffix.lower() != ".mcap":
            raise _common.CliError(f"--out {args.out}: expected a .mcap file name")
        late: list[str] = []
        try:
            with quiet_native(late):
                written = write_mcap(
                    ds,
                    args.out,
                    compression=args.compression,
                    image_format=args.image_format,
                    progress=not args.quiet,
                )
        except DatasetError as e:
            raise _common.CliError(str(e)) from e
        for w in late:
            summary["warnings"].append(w)
            if not args.json:
                print(f"warning: {w}", file=sys.stderr)
        summary["out"] = str(written)
        summary["out_bytes"] = Path(written).stat().st_size
        if not args.json:
            print(f"wrote {written} ({summary['out_bytes'] / 1e6:.2f} MB)")
    if args.json:
        _common.emit_json(summary)
    return 0
