"""``jvslam calibrate flight FLIGHT`` and ``jvslam calibrate camera IMAGE_DIR``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from jvslam.cli import _common
from jvslam.cli._common import CliError


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate the camera: time offset + mount rotation from a flight, or intrinsics "
        "from chessboard images",
        description="Calibration with optimistix (docs/calibration.md). Writes one YAML that "
        "OpenCV FileStorage and ROS camera_info tools read, with R_cam_from_body and "
        "t_offset_cam_to_imu (t_imu = t_cam + t_offset_cam_to_imu).",
    )
    sub = p.add_subparsers(dest="what", metavar="WHAT")
    f = sub.add_parser(
        "flight",
        help="camera-telemetry time offset, camera mount rotation, gyro bias (and focal "
        "length) from a flight, target-free",
        description="Target-free calibration from a flight: the camera rotation of every "
        "frame pair from the flow field against the gyro (or the flight controller's "
        "attitude), coarse search over time offsets, then one Levenberg-Marquardt problem "
        "over (t_offset_cam_to_imu, R_cam_from_body, gyro bias[, focal]) with standard "
        "deviations and warnings where the motion does not determine a parameter.",
    )
    f.add_argument("flight", type=Path, help="flight file (MCAP, rosbag2 directory, ROS 1 bag)")
    f.add_argument("--out", type=Path, default=None, help="calibration YAML to write")
    f.add_argument(
        "--camera",
        type=Path,
        default=None,
        metavar="CALIB.yaml",
        help="starting intrinsics (default: the flight's camera_info)",
    )
    f.add_argument(
        "--body",
        choices=("auto", "gyro", "fc_attitude"),
        default="auto",
        help="body rotation from the gyro ('imu') or the FC attitude stream (default auto: "
        "gyro if logged)",
    )
    f.add_argument(
        "--max-offset",
        type=float,
        default=1.0,
        metavar="S",
        help="search time offsets in [-S, S] seconds (default 1.0)",
    )
    f.add_argument(
        "--offset-step", type=float, default=0.002, metavar="S", help="coarse step (0.002)"
    )
    f.add_argument("--refine-focal", action="store_true", help="also refine the focal length")
    f.add_argument("--no-bias", action="store_true", help="do not estimate a gyro bias")
    f.add_argument(
        "--window",
        default=None,
        metavar="T0:T1",
        help="use frames from T0 to T1 seconds after the first frame",
    )
    f.add_argument("--max-frames", type=int, default=None, metavar="N")
    f.add_argument(
        "--pair-interval",
        type=float,
        default=None,
        metavar="S",
        help="seconds between the two frames of a pair (default 0.25: every ~5th frame at 18 "
        "fps, at least 50 pairs; 0 = consecutive frames)",
    )
    f.add_argument(
        "--levels", type=int, default=5, metavar="N", help="flow window levels (5: 16x16)"
    )
    _common.add_topics_flag(f)
    _common.add_common_flags(f)
    f.set_defaults(func=run_flight)

    c = sub.add_parser(
        "camera",
        help="intrinsics and distortion from chessboard images",
        description="Chessboard calibration: OpenCV corners, then intrinsics, distortion and "
        "board poses solved with optimistix (Levenberg-Marquardt); RMS, standard deviations, "
        "per-image residuals and the images that were rejected.",
    )
    c.add_argument("image_dir", type=Path, help="directory of chessboard images (PNG/JPEG)")
    c.add_argument(
        "--board", default="9x6", metavar="COLSxROWS", help="inner corners (default 9x6)"
    )
    c.add_argument("--square", type=float, default=0.025, metavar="M", help="square size, m")
    c.add_argument(
        "--model",
        choices=("radtan", "radial", "fisheye"),
        default="radtan",
        help="lens model: OpenCV radial-tangential (default), RT-SLAM radial polynomial, "
        "OpenCV fisheye",
    )
    c.add_argument(
        "--radial-terms", type=int, default=3, metavar="N", help="radial model order (3)"
    )
    c.add_argument(
        "--correction-order",
        type=int,
        default=None,
        metavar="M",
        help="radial model: also fit the RT-SLAM correction polynomial of this order",
    )
    c.add_argument("--out", type=Path, default=None, help="calibration YAML to write")
    _common.add_common_flags(c)
    c.set_defaults(func=run_camera)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1])
    return p


class _Progress:
    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.bar = None
        self.stage = None
        self.t0 = time.perf_counter()

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.quiet:
            return
        if stage != self.stage:
            if self.bar is not None:
                self.bar.close()
            from tqdm.auto import tqdm

            desc = {"flow": "flow (frames)", "rotation": "pair rotations (compiling first)"}
            self.bar = tqdm(total=total, desc=desc.get(stage, stage), file=sys.stderr,
                            leave=False, dynamic_ncols=True)  # fmt: skip
            self.stage = stage
        self.bar.n = done
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _fmt_table(rows: list[tuple[str, str, str]]) -> str:
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    return "\n".join(f"  {a:<{w0}}  {b:>{w1}}  {c}" for a, b, c in rows)


def run_flight(args: argparse.Namespace) -> int:
    import warnings

    import numpy as np

    from jvslam.calibration import CalibrationError, calibrate_flight, read_calibration
    from jvslam.io import DatasetError

    if not args.flight.exists():
        raise CliError(f"flight not found: {args.flight}")
    window = None
    if args.window:
        try:
            a, b = (float(x) for x in args.window.split(":"))
        except ValueError:
            raise CliError(f"--window must look like 10:40, got {args.window!r}") from None
        window = (a, b)
    if args.max_offset <= 0 or args.offset_step <= 0:
        raise CliError("--max-offset and --offset-step must be > 0")
    if args.pair_interval is not None and not (0 <= args.pair_interval <= 5):
        raise CliError(f"--pair-interval must be in [0, 5] s, got {args.pair_interval}")
    extra = {} if args.pair_interval is None else {"pair_interval_s": args.pair_interval}
    from jvslam._cache import enable_compilation_cache

    enable_compilation_cache()  # a second flight skips XLA's compilations (57 -> 21 s, 60 s flight)
    prog = _Progress(args.quiet)
    try:
        camera = read_calibration(args.camera) if args.camera else None
        if not args.quiet:
            _common.info(f"calibrate flight: reading {args.flight}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = calibrate_flight(
                args.flight,
                camera=camera,
                body=args.body,
                offset_range=(-args.max_offset, args.max_offset),
                offset_step=args.offset_step,
                refine_focal=args.refine_focal,
                refine_bias=not args.no_bias,
                window_s=window,
                max_frames=args.max_frames,
                flow_levels=args.levels,
                topics=args.topics,
                progress=prog,
                **extra,
            )
    except (CalibrationError, DatasetError) as e:
        raise CliError(str(e).splitlines()[0]) from None
    finally:
        prog.close()
    if args.out is not None:
        from jvslam.calibration import write_calibration

        try:
            write_calibration(args.out, res.to_calibration())
        except CalibrationError as e:
            raise CliError(str(e)) from None
    s = res.summary()
    if args.out is not None:
        s["out"] = str(args.out)
    if not args.quiet or not args.json:
        rs = np.degrees(res.rotation_std)
        rpy = _mount_rpy_deg(res.R_cam_from_body)
        rows = [
            ("t_offset_cam_to_imu", f"{res.t_offset_cam_to_imu * 1e3:+.3f} ms",
             f"+- {res.t_offset_std * 1e3:.3f} ms"),
            ("mount roll/pitch/yaw", f"{rpy[0]:+.2f} {rpy[1]:+.2f} {rpy[2]:+.2f} deg",
             f"+- {rs[0]:.3f} {rs[1]:.3f} {rs[2]:.3f} deg (camera x y z)"),
            ("gyro bias", " ".join(f"{v:+.4f}" for v in res.gyro_bias) + " rad/s",
             "+- " + " ".join(f"{v:.4f}" for v in res.gyro_bias_std)),
            ("focal scale", f"{res.focal_scale:.4f}", f"+- {res.focal_scale_std:.4f}"),
            ("pairs used", f"{res.n_used}/{res.n_pairs}", f"({res.body_source})"),
            ("rms residual", f"{res.rms_rad * 1e3:.3f} mrad", "per frame pair"),
            ("time", f"{res.timings_s.get('total', 0):.1f} s", ""),
        ]  # fmt: skip
        _common.info("calibrate flight:\n" + _fmt_table(rows))
        for w in res.warnings:
            _common.info(f"warning: {w}")
        if args.out is not None:
            _common.info(f"wrote {args.out}")
    if args.json:
        _common.emit_json(s)
    return 0


def _mount_rpy_deg(R_cam_from_body):  # noqa: ANN001, ANN202
    """Mount roll/pitch/yaw (deg) in the simulator's convention: R_body_from_cam =
    Rz(yaw) Ry(pitch) Rx(roll) @ R_body_from_cam_forward."""
    import numpy as np

    from jvslam.models import rotmat_to_euler

    fwd = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    R_mount = np.asarray(R_cam_from_body).T @ fwd.T
    return np.degrees(np.asarray(rotmat_to_euler(R_mount), np.float64))


def run_camera(args: argparse.Namespace) -> int:
    from jvslam.calibration import CalibrationError, calibrate_camera, write_calibration

    if not args.image_dir.is_dir():
        raise CliError(f"image directory not found: {args.image_dir}")
    try:
        cols, rows = (int(v) for v in args.board.lower().split("x"))
    except ValueError:
        raise CliError(f"--board must look like 9x6, got {args.board!r}") from None
    from jvslam._cache import enable_compilation_cache

    enable_compilation_cache()  # the optimistix solve compiles once per board / model
    try:
        res = calibrate_camera(
            args.image_dir,
            board=(cols, rows),
            square_m=args.square,
            model=args.model,
            radial_terms=args.radial_terms,
            correction_order=args.correction_order,
            progress=None if args.quiet else _Progress(False),
        )
    except CalibrationError as e:
        raise CliError(str(e).splitlines()[0]) from None
    if args.out is not None:
        write_calibration(args.out, res.to_calibration())
    s = res.summary()
    if args.out is not None:
        s["out"] = str(args.out)
    if not args.quiet or not args.json:
        st = res.std
        rows_ = [
            ("fx fy", f"{res.fx:.3f} {res.fy:.3f} px", f"+- {st['fx']:.3f} {st['fy']:.3f}"),
            ("cx cy", f"{res.cx:.3f} {res.cy:.3f} px", f"+- {st['cx']:.3f} {st['cy']:.3f}"),
            ("distortion (" + res.model + ")",
             " ".join(f"{v:+.5f}" for v in res.distortion), ""),
            ("rms", f"{res.rms_px:.4f} px", f"{len(res.used)} images used"),
            ("rejected", str(len(res.rejected)), ", ".join(r[0] for r in res.rejected)),
            ("time", f"{res.timings_s['total']:.2f} s", ""),
        ]  # fmt: skip
        _common.info("calibrate camera:\n" + _fmt_table(rows_))
        if args.out is not None:
            _common.info(f"wrote {args.out}")
    if args.json:
        _common.emit_json(s)
    return 0
