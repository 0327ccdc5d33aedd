"""Checks applied to every stream read from a file: NaN/Inf, time order, duplicate stamps.

Policies (``strict=False``, the default; ``strict=True`` raises DatasetError instead of each
repair marked "warn"):

| problem | policy |
|---|---|
| non-finite value (NaN/Inf) in any field of a sample | sample dropped, counted warning ("warn") |
| stamps out of order by <= ``REORDER_WINDOW_NS`` (100 ms) | sorted silently (normal jitter) |
| timestamps out of order by more | sorted, counted warning ("warn") |
| exact duplicate timestamp | later duplicates dropped, counted warning ("warn") |

Every warning names the file, the topic and the first affected message index (in file order).
"""

from __future__ import annotations

import numpy as np

from ._dataset import DatasetError

__all__ = ["REORDER_WINDOW_NS", "clean_stream"]

REORDER_WINDOW_NS = 100_000_000


def _first(idx: np.ndarray) -> int:
    return int(idx[0]) if idx.size else -1


def clean_stream(
    t_ns: np.ndarray,
    fields: dict[str, np.ndarray],
    *,
    where: str,
    strict: bool,
    warnings_out: list[str],
    check_finite: tuple[str, ...] | None = None,
    message_index: np.ndarray | None = None,
    index_name: str = "message index",
) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Drop non-finite samples, sort by time, drop exact duplicate stamps.

    Args:
        t_ns: (N,) int64 timestamps in file order.
        fields: name -> (N, ...) arrays.
        where: "FILE topic TOPIC" prefix for messages.
        strict: raise DatasetError instead of repairing.
        warnings_out: warnings are appended here.
        check_finite: fields to check (default: all floating fields).
        message_index: (N,) index of each sample in the file's message order, for messages
            (default: 0..N-1).
        index_name: what ``message_index`` counts, for messages ("line" for a CSV).

    Returns:
        (t_ns, fields, kept) where ``kept`` are the original message indices that survived, in
        output order.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = t_ns.shape[0]
    mi = np.arange(n) if message_index is None else np.asarray(message_index, dtype=np.int64)
    keep = np.ones(n, dtype=bool)
    names = check_finite if check_finite is not None else tuple(fields)
    for k in names:
        v = np.asarray(fields[k])
        if not np.issubdtype(v.dtype, np.floating) or n == 0:
            continue
        bad = ~np.isfinite(v.reshape(n, -1)).all(axis=1)
        if bad.any():
            idx = np.flatnonzero(bad)
            msg = (
                f"{where}: {idx.size} message(s) with NaN/Inf in {k!r} "
                f"(first at {index_name} {_first(mi[idx])})"
            )
            if strict:
                raise DatasetError(msg)
            warnings_out.append(msg + "; dropped")
            keep &= ~bad
    idx = np.flatnonzero(keep)
    t = t_ns[idx]
    if t.size > 1:
        d = np.diff(t)
        if (d < 0).any():
            # How far back does time jump? (running max minus current stamp)
            back = np.maximum.accumulate(t) - t
            worst = int(back.max())
            first = int(mi[idx[np.flatnonzero(back > 0)[0]]])
            if worst > REORDER_WINDOW_NS:
                msg = (
                    f"{where}: timestamps go back by up to {worst * 1e-9:.3f} s "
                    f"({int((d < 0).sum())} decrease(s), first at {index_name} {first})"
                )
                if strict:
                    raise DatasetError(msg)
                warnings_out.append(msg + "; sorted")
            order = np.argsort(t, kind="stable")
            idx, t = idx[order], t[order]
        dup = np.flatnonzero(np.diff(t) == 0) + 1
        if dup.size:
            msg = (
                f"{where}: {dup.size} message(s) with a duplicate timestamp "
                f"(first at {index_name} {int(mi[idx[dup[0]]])}, t = {int(t[dup[0]])} ns)"
            )
            if strict:
                raise DatasetError(msg)
            warnings_out.append(msg + "; later duplicates dropped")
            m = np.ones(t.size, dtype=bool)
            m[dup] = False
            idx, t = idx[m], t[m]
    return t, {k: np.asarray(v)[idx] for k, v in fields.items()}, idx
