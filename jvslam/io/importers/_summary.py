"""What an import found: per-stream counts, rates, time spans; a JSON-able dict and text."""

from __future__ import annotations

import json

import numpy as np

from .._dataset import Dataset

__all__ = ["summarize", "format_summary", "reference_from_first_fix"]


def _intervals(t_ns: np.ndarray) -> dict[str, float]:
    iv = np.diff(t_ns) * 1e-6
    if iv.size == 0:
        return {}
    return {
        "min": float(iv.min()),
        "median": float(np.median(iv)),
        "max": float(iv.max()),
        "std": float(iv.std()),
    }


def summarize(ds: Dataset) -> dict[str, object]:
    """A JSON-able summary: streams (samples, rate, span, fields), images, duration, warnings."""
    out: dict[str, object] = {"source": ds.source, "streams": {}, "images": {}}
    for name, s in ds.streams.items():
        out["streams"][name] = {
            "samples": len(s),
            "rate_hz": round(s.rate_hz, 3),
            "t0_ns": int(s.t_ns[0]) if len(s) else None,
            "t1_ns": int(s.t_ns[-1]) if len(s) else None,
            "fields": {k: list(v.shape[1:]) for k, v in s.fields.items()},
        }
    from .._summary import irregular_timing

    for name, im in ds.images.items():
        w = irregular_timing(im.t_ns, f"{ds.source}: images {name!r}")
        if w is not None and w not in ds.warnings:
            ds.warnings.append(w)
        out["images"][name] = {
            "frames": len(im),
            "rate_hz": round(im.rate_hz, 3),
            "width": im.width,
            "height": im.height,
            "interval_ms": _intervals(im.t_ns),
        }
    for name, ci in ds.camera_info.items():
        out["images"].setdefault(name, {})["camera_info"] = {
            "K": ci.K.tolist(),
            "D": ci.D.tolist(),
            "model": ci.distortion_model,
        }
    if "jvslam.import.video" in ds.metadata:
        v = json.loads(ds.metadata["jvslam.import.video"])
        out["video"] = {
            k: v[k]
            for k in (
                "header_fps",
                "measured_fps",
                "interval_ms",
                "rate_mismatch",
                "timestamp_source",
                "frames",
            )
            if k in v
        }
    try:
        t0, t1 = ds.time_range_ns()
        out["duration_s"] = (t1 - t0) * 1e-9
    except Exception:  # noqa: BLE001 - empty dataset
        out["duration_s"] = 0.0
    out["reference_lla_deg"] = (
        None
        if ds.reference_lla is None
        else [
            float(np.degrees(ds.reference_lla[0])),
            float(np.degrees(ds.reference_lla[1])),
            float(ds.reference_lla[2]),
        ]
    )
    out["warnings"] = list(ds.warnings)
    return out


def format_summary(summary: dict[str, object]) -> str:
    """Human-readable lines for :func:`summarize`'s output."""
    lines = [f"source: {summary['source']}", f"duration: {summary['duration_s']:.3f} s"]
    v = summary.get("video")
    if v:
        iv = v.get("interval_ms") or {}
        lines.append(
            f"video: {v['frames']} frames, header {v['header_fps']:.3f} fps, measured "
            f"{v['measured_fps']:.3f} fps, intervals {iv.get('min', 0):.1f}/"
            f"{iv.get('median', 0):.1f}/{iv.get('max', 0):.1f} ms (min/median/max)"
            + ("  ** RATE MISMATCH **" if v.get("rate_mismatch") else "")
            + f" [{v['timestamp_source']}]"
        )
    for name, im in summary["images"].items():
        if "frames" in im:
            lines.append(
                f"  image {name:<20} {im['frames']:>7} frames {im['rate_hz']:>9.3f} Hz"
                f"  {im['width']}x{im['height']}"
            )
        if "camera_info" in im:
            K = im["camera_info"]["K"]
            lines.append(
                f"    camera_info fx={K[0][0]:.3f} fy={K[1][1]:.3f} cx={K[0][2]:.3f} "
                f"cy={K[1][2]:.3f} {im['camera_info']['model']} "
                f"D={[round(d, 6) for d in im['camera_info']['D']]}"
            )
    for name, s in summary["streams"].items():
        fields = ", ".join(f"{k}{tuple(sh) if sh else ''}" for k, sh in s["fields"].items())
        lines.append(
            f"  stream {name:<19} {s['samples']:>7} samples {s['rate_hz']:>9.3f} Hz  [{fields}]"
        )
    if summary.get("reference_lla_deg"):
        lines.append(f"reference (lat, lon deg, h m): {summary['reference_lla_deg']}")
    for w in summary["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


_CANONICAL = (
    "imu",
    "mag",
    "baro",
    "gps",
    "gps_vel",
    "fc_attitude",
    "fc_position",
    "fc_velocity",
    "gt_pose",
    "gt_velocity",
)


def use_default_topics(ds: Dataset) -> Dataset:
    """Blank the topic of canonical streams and the main camera, so that ``write_mcap`` puts
    them on ``DEFAULT_TOPICS`` and ``read_mcap`` maps them back without a topic map."""
    for name, s in ds.streams.items():
        if name in _CANONICAL:
            s.topic = ""
    if "camera" in ds.images:
        ds.images["camera"].topic = ""
    return ds


def reference_from_first_fix(ds: Dataset, stream: str = "gps") -> bool:
    """Set ``ds.reference_lla`` (when unset) from the first valid fix of a GPS stream: fix
    status >= 0, finite lat/lon/h, not (0, 0). Records where it came from in the metadata
    (``jvslam.reference_lla.source``). Returns True when it was set."""
    if ds.reference_lla is not None or stream not in ds.streams:
        return False
    g = ds.streams[stream]
    if not len(g) or not all(k in g.fields for k in ("lat", "lon", "h")):
        return False
    lat, lon, h = (np.asarray(g[k], np.float64) for k in ("lat", "lon", "h"))
    ok = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(h) & ((lat != 0) | (lon != 0))
    ok &= (np.abs(lat) <= np.pi / 2) & (np.abs(lon) <= 2 * np.pi)
    if "fix" in g.fields:
        ok &= np.asarray(g["fix"]) >= 0
    idx = np.flatnonzero(ok)
    if not idx.size:
        return False
    i = int(idx[0])
    ds.reference_lla = (float(lat[i]), float(lon[i]), float(h[i]))
    ds.metadata["jvslam.reference_lla.source"] = (
        f"first valid fix of '{stream}' (sample {i}, t = {int(g.t_ns[i])} ns)"
    )
    return True
