"""Flights prepared for tuning (the edge: datasets -> arrays), padding and batching.

:func:`prepare_ins_flight` turns a :class:`jvslam.io.Dataset` (or its ReplaySteps) into an
:class:`~jvslam.tune.InsFlight` in float64 numpy; :func:`stack_flights` pads flights to one
step count (a multiple of the remat chunk) and IMU width with inert steps and stacks them on a
leading flight axis, adding zero-weight copies so the flight count divides the device count.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from jvslam.tune._model import AIDING_AGES, InsFlight

__all__ = ["prepare_ins_flight", "stack_flights", "pad_flight"]


def prepare_ins_flight(
    ds, steps=None, settle_s: float = 5.0, ref_lla: tuple[float, float, float] | None = None
) -> InsFlight:
    """An :class:`InsFlight` from a dataset (steps built with :func:`jvslam.io.build_replay_steps`
    when not given). Ground truth (``gt_pose``; ``gt_velocity`` or finite differences) is
    interpolated at the frame times (linear position, slerp attitude); without it ``gt_valid`` is
    all False (only the NLL loss applies). The first ``settle_s`` seconds are excluded from the
    ground-truth losses (the filter's convergence from its initial state)."""
    from jvslam.filters import initial_ins_belief, ins_inputs, prepare_ins_measurements
    from jvslam.io import build_replay_steps
    from jvslam.pipeline import ground_truth, interpolate_track

    src = getattr(ds, "source", "dataset")
    ref = ds.reference_lla if ref_lla is None else ref_lla
    if ref is None:
        raise ValueError(f"{src}: no reference position (reference_lla) for the NED frame")
    if steps is None:
        steps = build_replay_steps(ds)
    if len(steps) < 2:
        raise ValueError(f"{src}: only {len(steps)} replay steps (need >= 2 camera frames)")
    if "imu" not in ds.streams or len(ds.streams["imu"]) == 0:
        raise ValueError(f"{src}: no IMU stream (the INS needs 'imu')")
    meas = prepare_ins_measurements(steps, ref)
    with jax.enable_x64(True):
        inputs = jax.tree.map(np.asarray, ins_inputs(steps, meas))
        x0 = np.asarray(initial_ins_belief(meas).mean, np.float64)
    S = len(steps)
    t = np.asarray(steps.t, np.float64)

    def aux_t(name: str) -> np.ndarray:
        a = steps.aux.get(name)
        return t.copy() if a is None else np.where(a.valid, np.asarray(a.t, np.float64), t)

    gt = ground_truth(ds)
    if gt is not None:
        t_ns = steps.info.t0_ns + np.round(t * 1e9).astype(np.int64)
        p_gt, q_gt, inside = interpolate_track(gt, t_ns)
        gv = ds.streams.get("gt_velocity")
        if gv is not None and len(gv) >= 2:
            tv = (np.asarray(gv.t_ns, np.int64) - steps.info.t0_ns) * 1e-9
            v = np.asarray(gv["v_ned"], np.float64)
            v_gt = np.stack([np.interp(t, tv, v[:, k]) for k in range(3)], -1)
        else:
            v_gt = np.gradient(p_gt, t, axis=0) if S > 2 else np.zeros((S, 3))
        gt_valid = inside & (t - t[0] >= settle_s) & np.all(np.isfinite(p_gt), axis=1)
        p_gt = np.where(np.isfinite(p_gt), p_gt, 0.0)
        q_gt = np.where(np.isfinite(q_gt), q_gt, np.array([1.0, 0, 0, 0]))
    else:
        p_gt, v_gt = np.zeros((S, 3)), np.zeros((S, 3))
        q_gt = np.tile([1.0, 0.0, 0.0, 0.0], (S, 1))
        gt_valid = np.zeros(S, bool)
    return InsFlight(
        inputs=inputs,
        x0=x0,
        t_cam=np.asarray(steps.t_cam, np.float64),
        dt_frame=np.asarray(steps.dt_frame, np.float64),
        imu_t_start=np.asarray(steps.imu_t_start, np.float64),
        imu_t_end=np.asarray(steps.imu_t_end, np.float64),
        gps_t=aux_t("gps"),
        att_t=aux_t("fc_attitude"),
        gps_vel_t=aux_t("gps_vel"),
        baro_t=aux_t("baro"),
        offset0=np.asarray(steps.info.t_offset_cam_to_imu, np.float64),
        p_gt=p_gt,
        v_gt=v_gt,
        q_gt=q_gt,
        gt_valid=gt_valid,
        weight=np.asarray(1.0),
    )


_STEP_FLAGS = ("step_valid", "gps_valid", "gps_vel_valid", "attitude_valid", "baro_valid")
_AGE_NAMES = tuple(age for age, _, _ in AIDING_AGES)


def _pad_rows(x: np.ndarray, n: int, axis: int = 0) -> np.ndarray:
    x = np.asarray(x)
    k = x.shape[axis]
    if k >= n:
        return x
    if k == 0:
        shape = list(x.shape)
        shape[axis] = n
        return np.zeros(shape, x.dtype)
    last = np.take(x, [k - 1], axis=axis)
    return np.concatenate([x, np.repeat(last, n - k, axis=axis)], axis=axis)


def pad_flight(flight: Any, n_steps: int, n_imu: int | None = None) -> Any:
    """``flight`` (InsFlight, SlamFlight or RandomWalkFlight) padded to ``n_steps`` steps (and
    ``n_imu`` IMU slots for an InsFlight / SlamFlight) with inert steps: values repeat the
    last step (finite), every valid flag and mask False, every dt 0."""
    if _is_slam(flight):
        S = _n_steps(flight)
        pad = np.arange(n_steps) >= S
        cvalid = _pad_rows(flight.corner_valid, n_steps).copy()
        cvalid[pad] = False
        return flight._replace(
            ins=pad_flight(flight.ins, n_steps, n_imu),
            frames=_pad_rows(flight.frames, n_steps),
            corners=_pad_rows(flight.corners, n_steps),
            corner_valid=cvalid,
        )
    S = int(np.shape(flight.step_valid if hasattr(flight, "step_valid") else flight.t_cam)[0])
    pad = np.arange(n_steps) >= S
    if isinstance(flight, InsFlight):
        inp = flight.inputs
        K = inp.mask.shape[1]
        n_imu = K if n_imu is None else n_imu

        def rows(a):
            return _pad_rows(a, n_steps)

        def rows_k(a, fill=None):
            a = _pad_rows(rows(a), n_imu, axis=1)
            if a.shape[1] > K:
                a = a.copy()
                a[:, K:] = 0 if fill is None else fill
            return a

        new_inp = {}
        for name, a in inp._asdict().items():
            a = rows_k(a) if name in ("accel", "gyro", "dt", "mask") else rows(a)
            if name in _STEP_FLAGS or name == "mask":
                a = a.copy()
                a[pad] = False
            if name == "dt" or name in _AGE_NAMES:
                a = a.copy()
                a[pad] = 0.0
            new_inp[name] = a
        if n_imu > K:
            new_inp["mask"][:, K:] = False
            new_inp["dt"][:, K:] = 0.0
        gt_valid = rows(flight.gt_valid).copy()
        gt_valid[pad] = False
        dt_frame = rows(flight.dt_frame).copy()
        dt_frame[pad] = 0.0
        return flight._replace(
            inputs=type(inp)(**new_inp),
            t_cam=rows(flight.t_cam),
            dt_frame=dt_frame,
            imu_t_start=rows_k(flight.imu_t_start),
            imu_t_end=rows_k(flight.imu_t_end),
            gps_t=rows(flight.gps_t),
            att_t=rows(flight.att_t),
            gps_vel_t=rows(flight.gps_vel_t),
            baro_t=rows(flight.baro_t),
            p_gt=rows(flight.p_gt),
            v_gt=rows(flight.v_gt),
            q_gt=rows(flight.q_gt),
            gt_valid=gt_valid,
        )
    # generic NamedTuple with a step axis: pad arrays whose first dim is S
    out = {}
    for name, a in flight._asdict().items():
        a = np.asarray(a)
        if a.ndim and a.shape[0] == S:
            a = _pad_rows(a, n_steps).copy()
            if a.dtype == bool:
                a[pad] = False
            elif name == "dt":
                a[pad] = 0.0
        out[name] = a
    return type(flight)(**out)


def _is_slam(f: Any) -> bool:
    return type(f).__name__ == "SlamFlight" and hasattr(f, "ins")


def _n_steps(f: Any) -> int:
    if _is_slam(f):
        f = f.ins
    return int(np.shape(f.inputs.step_valid if isinstance(f, InsFlight) else f.step_valid)[0])


def _ins_part(f: Any) -> Any:
    return f.ins if _is_slam(f) else f


def stack_flights(flights: Sequence[Any], chunk: int, n_devices: int = 1) -> Any:
    """Stack flights on a leading axis, padded to a common step count (a multiple of ``chunk``)
    and IMU width; zero-weight copies of the first flight are appended until the count is a
    multiple of ``n_devices``. Returns numpy leaves."""
    if not flights:
        raise ValueError("stack_flights: no flights")
    S = max(_n_steps(f) for f in flights)
    if chunk > 0:
        S = -(-S // chunk) * chunk
    kw = {}
    if isinstance(_ins_part(flights[0]), InsFlight):
        kw["n_imu"] = max(int(_ins_part(f).inputs.mask.shape[1]) for f in flights)
    padded = [pad_flight(f, S, **kw) for f in flights]
    n_extra = (-len(padded)) % max(1, n_devices)
    for _ in range(n_extra):
        f0 = padded[0]
        if _is_slam(f0):
            padded.append(f0._replace(ins=f0.ins._replace(weight=np.asarray(0.0))))
        else:
            padded.append(f0._replace(weight=np.asarray(0.0)))
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *padded)
