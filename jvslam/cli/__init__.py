"""The ``jvslam`` command line: a thin layer over the public API.

Each subcommand lives in its own module ``jvslam.cli._<name>`` that defines
``register(subparsers) -> argparse.ArgumentParser`` and sets ``func`` via ``set_defaults``;
``func(args) -> int`` is the exit code. Heavy imports (jax, cv2) happen inside ``func`` so
that ``jvslam --help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from jvslam.cli._common import CliError

# Order is the order shown by --help.
_COMMANDS = (
    "demo",
    "run",
    "simulate",
    "info",
    "import",
    "replay",
    "flow",
    "calibrate",
    "overlay",
    "eval",
    "tune",
    "cache",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jvslam",
        description="Differentiable visual-inertial state estimation for small UAVs (JAX).",
    )
    from jvslam import __version__

    parser.add_argument("--version", action="version", version=f"jvslam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMANDS:
        modname = f"jvslam.cli._{name.replace('-', '_')}_cmd"
        if importlib.util.find_spec(modname) is None:  # command not installed in this build
            continue
        importlib.import_module(modname).register(sub)
    return parser


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
    """Warnings on the command line as one ``warning: ...`` line (no source excerpt)."""
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    import warnings

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    shown = warnings.showwarning
    warnings.showwarning = _one_line_warning
    try:
        return int(args.func(args) or 0)
    except CliError as e:
        print(f"jvslam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `jvslam info x.mcap | head`: the reader went away, not an error
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second BrokenPipeError at interpreter exit
        return 141
    finally:
        warnings.showwarning = shown


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
