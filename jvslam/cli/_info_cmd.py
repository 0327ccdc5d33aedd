"""``jvslam info FILE``: topics, message counts, rates, gaps and the camera's real frame timing."""

from __future__ import annotations

import argparse
import sys

from jvslam.cli import _common


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "info",
        help="summarise an MCAP file / rosbag2 directory / ROS 1 bag",
        description=(
            "List every topic (type, message count, rate, duration, first time, gaps longer "
            "than 3x the median interval) and the camera's measured frame rate and interval "
            "spread, compared with the nominal rate the file claims."
        ),
    )
    p.add_argument("file", help=".mcap file, rosbag2 directory or ROS 1 .bag")
    _common.add_topics_flag(p)
    _common.add_common_flags(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    import warnings

    from jvslam.cli._import_cmd import quiet_native
    from jvslam.io import DatasetError, format_summary, summarize

    extra: list[str] = []
    try:
        with quiet_native(extra), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the reader's warnings are part of the summary
            s = summarize(args.file, args.topics)
    except DatasetError as e:
        raise _common.CliError(str(e)) from None
    s["warnings"] += [w for w in extra if w not in s["warnings"]]
    if args.json:
        _common.emit_json(s)
    else:
        print(format_summary(s), file=sys.stdout)
    return 0
