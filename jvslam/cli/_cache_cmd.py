"""``jvslam cache info|clear``: the compiled-code cache (and the demo's simulated flights)."""

from __future__ import annotations

import argparse

from jvslam.cli import _common


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "cache",
        help="show or clear the compiled-code cache",
        description=(
            "jvslam keeps compiled XLA code (JAX's persistent cache and whole saved "
            "executables) in $JVSLAM_CACHE_DIR, else $XDG_CACHE_HOME/jvslam, else "
            "~/.cache/jvslam, so that a second 'jvslam flow' / 'jvslam demo' skips "
            "compilation. Bounded by $JVSLAM_CACHE_MAX_MB (default 2048); "
            "JVSLAM_NO_COMPILE_CACHE=1 switches it off."
        ),
    )
    p.add_argument("action", choices=("info", "clear"), help="info: sizes; clear: delete")
    p.add_argument(
        "--flights",
        action="store_true",
        help="with clear: also delete the demo's cached simulated flights",
    )
    _common.add_common_flags(p)
    p.set_defaults(func=run)
    return p


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def run(args: argparse.Namespace) -> int:
    from jvslam import cache_clear, cache_info

    try:
        if args.action == "clear":
            summary = {"removed": cache_clear(flights=args.flights), **cache_info()}
        else:
            summary = cache_info()
    except (ValueError, OSError) as e:
        raise _common.CliError(str(e)) from None
    if args.json:
        _common.emit_json(summary)
        return 0
    if args.action == "clear":
        r = summary["removed"]
        print(f"removed {r['files']} files ({_mb(r['bytes'])}) from {summary['dir']}")
        return 0
    state = "on" if summary["enabled"] else "off ($JVSLAM_NO_COMPILE_CACHE)"
    print(f"cache {summary['dir']} (compiled code {state}, bound {_mb(summary['max_bytes'])})")
    for key, what in (
        ("xla", "XLA compilations"),
        ("aot", "saved executables"),
        ("flights", "demo flights"),
    ):
        s = summary[key]
        print(f"  {what:<18} {s['files']:>5} files {_mb(s['bytes']):>10}")
    return 0
