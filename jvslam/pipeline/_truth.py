"""Reference tracks for scoring a run: ground truth, GPS alone, the flight controller alone.

All on the telemetry clock (int64 ns), NED around the dataset's reference point, FRD body.
Ground truth is interpolated (linear position, slerp attitude), never taken at the next sample.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["PoseTrack", "ground_truth", "gps_track", "fc_attitude_track", "interpolate_track"]


class PoseTrack(NamedTuple):
    """Poses over time: t_ns (N,) int64, p_ned (N, 3) m or None, q (N, 4) [w, x, y, z] or None."""

    t_ns: np.ndarray
    p_ned: np.ndarray | None
    q: np.ndarray | None


def ground_truth(ds) -> PoseTrack | None:
    """The ``gt_pose`` stream (simulator files, imported EuRoC ground truth) or None."""
    gt = ds.streams.get("gt_pose")
    if gt is None or len(gt) < 2:
        return None
    q = np.asarray(gt["q_ned_from_body"], float)
    return PoseTrack(np.asarray(gt.t_ns, np.int64), np.asarray(gt["p_ned"], float), q)


def interpolate_track(
    track: PoseTrack, t_ns: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track at ``t_ns``: (p (N, 3), q (N, 4), inside (N,) bool). Outside the track's span the
    values are clamped to its ends and ``inside`` is False."""
    from scipy.spatial.transform import Rotation, Slerp

    t = np.asarray(track.t_ns, np.int64)
    tq = np.asarray(t_ns, np.int64)
    inside = (tq >= t[0]) & (tq <= t[-1])
    x = (t - t[0]).astype(np.float64) * 1e-9
    xq = np.clip((tq - t[0]).astype(np.float64) * 1e-9, x[0], x[-1])
    p = None
    if track.p_ned is not None:
        p = np.stack([np.interp(xq, x, track.p_ned[:, k]) for k in range(3)], -1)
    q = None
    if track.q is not None:
        qs = np.asarray(track.q, float)
        rot = Rotation.from_quat(qs[:, [1, 2, 3, 0]])
        xyzw = Slerp(x, rot)(xq).as_quat()
        q = xyzw[:, [3, 0, 1, 2]]
        q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
    return p, q, inside


def gps_track(ds) -> PoseTrack | None:
    """GPS fixes in NED around ``ds.reference_lla`` (positions only), or None."""
    g = ds.streams.get("gps")
    if g is None or len(g) == 0 or ds.reference_lla is None:
        return None
    import jax
    import jax.numpy as jnp

    from jvslam.models import geodetic_to_ned

    lla = np.stack([g["lat"], g["lon"], g["h"]], -1).astype(np.float64)
    ok = np.all(np.isfinite(lla), axis=1)
    with jax.enable_x64(True):
        ned = np.asarray(
            jax.vmap(geodetic_to_ned, (0, None))(
                jnp.asarray(lla[ok]), jnp.asarray(ds.reference_lla)
            )
        )
    return PoseTrack(np.asarray(g.t_ns, np.int64)[ok], ned, None)


def fc_attitude_track(ds) -> PoseTrack | None:
    """The flight controller's own attitude estimate (``fc_attitude``), or None."""
    a = ds.streams.get("fc_attitude")
    if a is None or len(a) == 0:
        return None
    q = np.asarray(a["q_ned_from_body"], float)
    ok = np.all(np.isfinite(q), axis=1)
    q = q[ok] / np.linalg.norm(q[ok], axis=1, keepdims=True)
    return PoseTrack(np.asarray(a.t_ns, np.int64)[ok], None, q)


def quat_angle_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Angle (deg) of the rotation between unit quaternions [w, x, y, z] (sign-invariant)."""
    d = np.abs(np.sum(np.asarray(q1) * np.asarray(q2), axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))
