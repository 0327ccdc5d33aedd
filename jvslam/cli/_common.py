"""Helpers shared by the CLI subcommands: --json output, progress bars, errors."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2, no traceback."""


def add_common_flags(parser: argparse.ArgumentParser) -> None:
    """--json (machine-readable summary on stdout) and --quiet (no progress bars)."""
    parser.add_argument(
        "--json", action="store_true", help="print a machine-readable JSON summary on stdout"
    )
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bars")


def add_topics_flag(parser: argparse.ArgumentParser) -> None:
    """--topics FILE: a topic map (canonical stream name = topic) for reading MCAP / bags."""
    parser.add_argument(
        "--topics",
        metavar="FILE",
        default=None,
        help="topic map (TOML or JSON: canonical stream name = topic)",
    )


def to_jsonable(x: Any) -> Any:
    """``x`` with numpy/jax arrays as lists, Paths as str, NaN/Inf as None (for json.dump)."""
    import numpy as np

    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [to_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, np.generic):
        return x.item()
    if hasattr(x, "__array__") and not isinstance(x, str | bytes):
        arr = np.asarray(x)
        return arr.item() if arr.ndim == 0 else arr.tolist()
    if isinstance(x, float) and (x != x or x in (float("inf"), float("-inf"))):
        return None
    return x


def emit_json(summary: dict[str, Any]) -> None:
    """Print ``summary`` as JSON on stdout (numpy/jax arrays become lists, NaN -> null)."""
    json.dump(to_jsonable(summary), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")
    sys.stdout.flush()


def progress(
    iterable: Iterable[T], total: int | None = None, desc: str = "", disable: bool = False
) -> Iterator[T]:
    """A tqdm progress bar on stderr (hidden when ``disable`` or stderr is not a terminal)."""
    from tqdm.auto import tqdm

    return iter(
        tqdm(
            iterable,
            total=total,
            desc=desc,
            disable=disable or None,
            file=sys.stderr,
            dynamic_ncols=True,
            leave=False,
        )
    )


def progress_bar(total: int, desc: str = "", disable: bool = False):  # noqa: ANN201 - tqdm
    """A manual tqdm bar on stderr (``.update(n)``, ``.close()``); hidden like :func:`progress`."""
    from tqdm.auto import tqdm

    return tqdm(
        total=total,
        desc=desc,
        disable=disable or None,
        file=sys.stderr,
        dynamic_ncols=True,
        leave=False,
    )


def info(msg: str, args: argparse.Namespace | None = None) -> None:
    """Human-oriented message on stderr (stdout stays clean for --json)."""
    print(msg, file=sys.stderr)
