"""What ``jvslam info`` reports: per-topic counts, rates, gaps, the camera's real frame timing."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ._dataset import Dataset

__all__ = [
    "summarize",
    "format_summary",
    "NOMINAL_FPS_KEYS",
    "GAP_FACTOR",
    "IRREGULAR_CV",
    "irregular_timing",
]

#: Metadata keys that may state the camera's nominal (claimed) frame rate, in frames/s.
NOMINAL_FPS_KEYS = ("jvslam.camera.nominal_fps", "camera.nominal_fps", "camera.fps")
#: An interval longer than GAP_FACTOR x the median interval counts as a gap.
GAP_FACTOR = 3.0
#: Frame timing is flagged irregular when the interval std exceeds this fraction of the mean
#: (a steady camera is ~1 %; the jittery 18 fps UAV camera of the simulator's sim2 is ~29 %).
IRREGULAR_CV = 0.2


def irregular_timing(t_ns: np.ndarray, what: str) -> str | None:
    """A warning line when frame intervals alone show irregular timing (std > IRREGULAR_CV x
    mean, at least 5 frames), else None; needs no nominal rate."""
    d = np.diff(np.asarray(t_ns, np.int64)) * 1e-6
    if d.size < 4 or d.mean() <= 0:
        return None
    cv = float(d.std() / d.mean())
    if cv <= IRREGULAR_CV:
        return None
    return (
        f"{what}: irregular frame timing: interval std {cv * 100:.0f} % of the mean "
        f"{d.mean():.1f} ms (p5 {np.percentile(d, 5):.1f}, p95 {np.percentile(d, 95):.1f}, "
        f"max {d.max():.1f} ms): use the per-frame timestamps, not a nominal rate"
    )


def _timing(t_ns: np.ndarray) -> dict[str, Any]:
    t = np.asarray(t_ns, dtype=np.int64)
    n = int(t.size)
    out: dict[str, Any] = {
        "count": n,
        "first_ns": int(t[0]) if n else None,
        "last_ns": int(t[-1]) if n else None,
    }
    span = (t[-1] - t[0]) * 1e-9 if n > 1 else 0.0
    out["duration_s"] = float(span)
    out["rate_hz"] = float((n - 1) / span) if span > 0 else 0.0
    if n > 2:
        d = np.diff(np.sort(t)) * 1e-9
        med = float(np.median(d))
        big = d[d > GAP_FACTOR * med] if med > 0 else d[d > 0]
        out["gaps"] = {
            "threshold_s": GAP_FACTOR * med,
            "count": int(big.size),
            "largest_s": float(big.max()) if big.size else 0.0,
        }
    else:
        out["gaps"] = {"threshold_s": 0.0, "count": 0, "largest_s": 0.0}
    return out


def _camera(t_ns: np.ndarray, nominal: float | None) -> dict[str, Any]:
    d = np.diff(np.asarray(t_ns, np.int64)) * 1e-6  # ms
    out: dict[str, Any] = {"frames": int(len(t_ns))}
    if d.size:
        out["rate_hz"] = float(1000.0 / d.mean()) if d.mean() > 0 else 0.0
        out["interval_ms"] = {
            "mean": float(d.mean()),
            "std": float(d.std()),
            "min": float(d.min()),
            "p5": float(np.percentile(d, 5)),
            "median": float(np.median(d)),
            "p95": float(np.percentile(d, 95)),
            "max": float(d.max()),
        }
    else:
        out["rate_hz"] = 0.0
    out["interval_cv"] = float(d.std() / d.mean()) if d.size and d.mean() > 0 else 0.0
    out["irregular"] = bool(d.size >= 4 and out["interval_cv"] > IRREGULAR_CV)
    out["nominal_fps"] = nominal
    if nominal and out["rate_hz"]:
        out["rate_mismatch"] = float(out["rate_hz"] / nominal - 1.0)
        out["nominal_interval_ms"] = 1000.0 / nominal
    return out


def _nominal_fps(md: Mapping[str, str]) -> float | None:
    for k in NOMINAL_FPS_KEYS:
        if k in md:
            try:
                v = float(md[k])
            except ValueError:
                continue
            if v > 0:
                return v
    return None


def summarize(
    src: str | Path | Dataset, topic_map: Mapping[str, str] | str | Path | None = None
) -> dict[str, Any]:
    """Counts, rates, time range and gaps per topic/stream, and the camera's frame timing.

    Args:
        src: a file/rosbag2 directory (read with ``read_mcap``, images not decoded) or a Dataset.
        topic_map: as for ``read_mcap``.

    Returns:
        A JSON-able dict: ``source``, ``start_ns``, ``end_ns``, ``duration_s``, ``topics`` (list of
        {topic, type, stream, count, rate_hz, duration_s, first_ns, last_ns, gaps}), ``cameras``
        ({name: {frames, rate_hz, interval_ms{mean,std,min,p5,median,p95,max}, nominal_fps,
        rate_mismatch, width, height, encoding, topic}}), ``metadata``, ``warnings``.
        Mapped topics are timed by header stamps (sample time), others by log time.
    """
    rows: list[dict[str, Any]] = []
    if isinstance(src, Dataset):
        ds = src
        for name, s in ds.streams.items():
            rows.append({"topic": s.topic, "type": "", "stream": name, **_timing(s.t_ns)})
        for name, im in ds.images.items():
            rows.append({"topic": im.topic, "type": "", "stream": name, **_timing(im.t_ns)})
    else:
        from ._mcap import _gc_paused, _read

        with _gc_paused():
            ds, col, assigned = _read(src, topic_map, False, "lazy", ())
        by_topic = {v: k for k, v in assigned.items()}
        for topic, t in col.topics.items():
            name = by_topic.get(topic)
            times = None
            if name in ds.streams and ds.streams[name].topic == topic:
                times = ds.streams[name].t_ns
            elif name in ds.images:
                times = ds.images[name].t_ns
            if times is None:
                times = np.sort(np.asarray(t.log_time, np.int64))
            rows.append({"topic": topic, "type": t.msgtype, "stream": name, **_timing(times)})
    nominal = _nominal_fps(ds.metadata)
    cams = {}
    for name, im in ds.images.items():
        c = _camera(im.t_ns, nominal if name == "camera" else None)
        c.update(
            {"topic": im.topic, "width": im.width, "height": im.height, "encoding": im.encoding}
        )
        cams[name] = c
        w = irregular_timing(im.t_ns, f"camera {name!r} ({im.topic})")
        if w is not None and w not in ds.warnings:
            ds.warnings.append(w)
    firsts = [r["first_ns"] for r in rows if r["count"]]
    lasts = [r["last_ns"] for r in rows if r["count"]]
    start = min(firsts) if firsts else None
    end = max(lasts) if lasts else None
    return {
        "source": ds.source,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) * 1e-9 if firsts else 0.0,
        "topics": rows,
        "cameras": cams,
        "reference_lla_deg": None
        if ds.reference_lla is None
        else [
            float(np.rad2deg(ds.reference_lla[0])),
            float(np.rad2deg(ds.reference_lla[1])),
            float(ds.reference_lla[2]),
        ],
        "metadata": {k: v for k, v in ds.metadata.items() if len(v) < 200},
        "warnings": list(ds.warnings),
    }


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable table ``jvslam info`` prints."""
    lines = [f"{s['source']}", f"  duration {s['duration_s']:.3f} s"]
    if s["start_ns"] is not None:
        lines[-1] += f"  (t = {s['start_ns']} .. {s['end_ns']} ns)"
    if s.get("reference_lla_deg"):
        la, lo, h = s["reference_lla_deg"]
        lines.append(f"  reference {la:.7f} deg, {lo:.7f} deg, {h:.2f} m")
    # columns as wide as the longest topic / type / stream name (never cut)
    wt = max([32] + [len(r["topic"]) for r in s["topics"]])
    wy = max([36] + [len(r["type"]) for r in s["topics"]])
    ws = max([16] + [len(str(r["stream"] or "-")) for r in s["topics"]])
    hdr = (
        f"  {'topic':<{wt}} {'type':<{wy}} {'stream':<{ws}} {'count':>7} {'rate Hz':>8} "
        f"{'dur s':>8} {'first s':>9} {'gaps>3x':>7} {'max gap s':>9}"
    )
    lines += ["", hdr, "  " + "-" * (len(hdr) - 2)]
    t0 = s["start_ns"] or 0
    for r in s["topics"]:
        first = f"{(r['first_ns'] - t0) * 1e-9:9.3f}" if r["count"] else f"{'-':>9}"
        g = r["gaps"]
        lines.append(
            f"  {r['topic']:<{wt}} {r['type']:<{wy}} {str(r['stream'] or '-'):<{ws}} "
            f"{r['count']:>7} {r['rate_hz']:>8.2f} {r['duration_s']:>8.2f} {first} "
            f"{g['count']:>7} {g['largest_s']:>9.3f}"
        )
    for name, c in s["cameras"].items():
        lines += [
            "",
            f"  camera {name!r} ({c['topic']}): {c['frames']} frames "
            f"{c['width']}x{c['height']} {c['encoding']}, measured {c['rate_hz']:.2f} fps",
        ]
        iv = c.get("interval_ms")
        if iv:
            lines.append(
                f"    interval ms: mean {iv['mean']:.1f} std {iv['std']:.1f} min {iv['min']:.1f} "
                f"p5 {iv['p5']:.1f} median {iv['median']:.1f} p95 {iv['p95']:.1f} "
                f"max {iv['max']:.1f}"
            )
        if c.get("nominal_fps"):
            lines.append(
                f"    nominal {c['nominal_fps']:g} fps ({c['nominal_interval_ms']:.1f} ms): "
                f"measured rate is {c['rate_mismatch'] * 100:+.1f}% off nominal"
            )
    if s["warnings"]:
        lines += ["", f"  {len(s['warnings'])} warning(s):"]
        lines += [f"    - {w}" for w in s["warnings"]]
    return "\n".join(lines)
