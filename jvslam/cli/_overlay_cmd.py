"""``jvslam overlay FLIGHT --calibration CALIB.yaml --out DIR``: horizon + ground grid."""

from __future__ import annotations

import argparse
from pathlib import Path

from jvslam.cli import _common
from jvslam.cli._common import CliError


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "overlay",
        help="draw the artificial horizon and the NED ground grid over the frames, before and "
        "after calibration side by side",
        description="The original work's two visual calibration checks, automatic: the "
        "horizon from the recorded attitude (yellow) and the ground grid of the NED plane "
        "z = --ground-z (cyan) drawn over each frame through the camera model, the mount "
        "rotation and the time offset. Left: before (--before CALIB.yaml, default the "
        "flight's camera_info with a forward camera and zero offset); right: --calibration. "
        "Writes PNGs and an MP4 (cv2.VideoWriter) to --out.",
    )
    p.add_argument("flight", type=Path, help="flight file (MCAP, rosbag2 directory, ROS 1 bag)")
    p.add_argument("--calibration", type=Path, required=True, metavar="CALIB.yaml")
    p.add_argument("--before", type=Path, default=None, metavar="CALIB.yaml")
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--every", type=int, default=10, metavar="N", help="every N-th frame (10)")
    p.add_argument("--max-frames", type=int, default=60, metavar="N", help="at most N (60)")
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="skip S seconds")
    p.add_argument("--ground-z", type=float, default=0.0, metavar="M",
                   help="ground plane z_ned (m, down; default 0: the reference point)")
    p.add_argument("--grid", type=float, default=25.0, metavar="M", help="grid step, m (25)")
    p.add_argument("--fps", type=float, default=6.0, help="MP4 frame rate (6)")
    p.add_argument("--no-mp4", action="store_true")
    _common.add_topics_flag(p)
    _common.add_common_flags(p)
    p.set_defaults(func=run)
    return p


def _forward_calibration(ds):  # noqa: ANN001, ANN202
    import numpy as np

    from jvslam.calibration import Calibration

    info = ds.camera_info.get("camera")
    if info is None:
        raise CliError(f"{ds.source}: no camera_info; pass --before CALIB.yaml")
    fwd = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # R_body_from_cam
    return Calibration.from_camera_info(info, R_cam_from_body=fwd.T, t_offset_cam_to_imu=0.0)


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from jvslam.calibration import CalibrationError, read_calibration
    from jvslam.calibration._overlay import PoseSource, draw_overlay
    from jvslam.io import DatasetError, read_mcap

    if not args.flight.exists():
        raise CliError(f"flight not found: {args.flight}")
    try:
        after = read_calibration(args.calibration)
        ds = read_mcap(args.flight, args.topics)
        before = read_calibration(args.before) if args.before else _forward_calibration(ds)
        poses = PoseSource(ds)
    except (CalibrationError, DatasetError) as e:
        raise CliError(str(e).splitlines()[0]) from None
    if "camera" not in ds.images or len(ds.images["camera"]) == 0:
        raise CliError(f"{args.flight}: no camera frames")
    for name, c in (("--calibration", after), ("before", before)):
        if c.R_cam_from_body is None:
            raise CliError(f"{name}: the calibration has no R_cam_from_body")
    images = ds.images["camera"]
    t0 = images.t_ns[0] + args.start * 1e9
    idx = np.flatnonzero(images.t_ns >= t0)[:: max(1, args.every)][: args.max_frames]
    if idx.size == 0:
        raise CliError(f"{args.flight}: no frames after --start {args.start} s")
    args.out.mkdir(parents=True, exist_ok=True)
    cams = {"before": before.camera(), "after": after.camera()}
    writer = None
    written = []
    for i in _common.progress(idx, total=len(idx), desc="overlay", disable=args.quiet):
        rgb = images[int(i)]
        panels = []
        for key, cal in (("before", before), ("after", after)):
            t = float(images.t_ns[i]) + (cal.t_offset_cam_to_imu or 0.0) * 1e9
            q = poses.attitude(t)
            p = poses.position(t)
            if q is None:
                panels.append(rgb.copy())
                continue
            R_nb = _rot(q)
            p_cam = None if p is None else p + R_nb @ (
                cal.p_cam_in_body if cal.p_cam_in_body is not None else np.zeros(3))
            label = (f"{key}: offset {1e3 * (cal.t_offset_cam_to_imu or 0):+.1f} ms, "
                     f"f {cal.fx:.1f}")  # fmt: skip
            panels.append(draw_overlay(rgb, cams[key], cal.R_cam_from_body, q, p_cam,
                                       args.ground_z, args.grid, label=label))  # fmt: skip
        frame = np.concatenate(panels, axis=1)
        bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        f = args.out / f"overlay_{int(i):06d}.png"
        cv2.imwrite(str(f), bgr)
        written.append(str(f))
        if not args.no_mp4:
            if writer is None:
                writer = cv2.VideoWriter(str(args.out / "overlay.mp4"),
                                         cv2.VideoWriter_fourcc(*"mp4v"), args.fps,
                                         (bgr.shape[1], bgr.shape[0]))  # fmt: skip
            writer.write(bgr)
    if writer is not None:
        writer.release()
    summary = {"frames": len(written), "out": str(args.out), "attitude": poses.att_name,
               "mp4": None if args.no_mp4 else str(args.out / "overlay.mp4"),
               "png": written[:3] + (["..."] if len(written) > 3 else [])}  # fmt: skip
    if not args.quiet:
        _common.info(f"overlay: {len(written)} frames -> {args.out}")
    if args.json:
        _common.emit_json(summary)
    return 0


def _rot(q):  # noqa: ANN001, ANN202
    from jvslam.calibration._overlay import _rotmat

    return _rotmat(q)
