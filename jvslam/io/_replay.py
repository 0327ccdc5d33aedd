"""Replaying a logged flight: log-time merge, fixed-shape per-frame steps and per-event arrays.

Three views of one :class:`~jvslam.io.Dataset` (real-time pacing is in ``_paced.py``):

* :func:`iter_messages`: every sample of every stream in log-time order, as light
  :class:`Message` records whose sample is fetched only when asked for.
* :func:`build_replay_steps`: one fixed-shape step per camera frame (the IMU samples since the
  previous frame, padded to a static ``K``, plus the latest sample of each auxiliary sensor), a
  PyTree with the step axis first so that ``jax.lax.scan(step_fn, carry, steps)`` runs directly.
* :func:`build_replay_events`: all measurements as one time-sorted event array with type codes
  and padded payloads, for filters that update at every measurement.

Time offset convention (docs/conventions.md): ``t_imu = t_cam + t_offset_cam_to_imu``. Camera
frames are placed on the telemetry clock by *adding* the offset to their stamps; no other stream
is moved. Inside steps and events time is float64 seconds since ``t0_ns`` (by default the first
IMU sample, telemetry clock); int64 nanoseconds only at the edges (``Message.t_ns``,
``ReplayInfo.t0_ns``, ``dataset.images[camera].t_ns[steps.frame_index]``). See docs/replay.md.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, NamedTuple

import equinox as eqx
import numpy as np

from ._dataset import Dataset, DatasetError, ImageStream, Stream

__all__ = [
    "STREAM_PRIORITY",
    "AUX_STREAMS",
    "Message",
    "MergedOrder",
    "merge_order",
    "iter_messages",
    "ReplayInfo",
    "AuxSamples",
    "ReplaySteps",
    "ReplayEvents",
    "ReplayChunk",
    "build_replay_steps",
    "build_replay_events",
    "iter_replay_chunks",
    "load_frames",
    "imu_dt_at_offset",
    "steps_at_offset",
    "IMU_STAMP_KEY",
    "IMU_STAMPS",
    "imu_stamp_of",
]

#: Tie-break order for samples with equal (offset-applied) timestamps: IMU first (propagate
#: before updating), then ground truth, flight-controller outputs, the other sensors, and the
#: camera last. Streams not listed follow the listed telemetry streams in alphabetical order;
#: image streams other than ``camera`` come after ``camera``, alphabetically.
STREAM_PRIORITY: tuple[str, ...] = (
    "imu",
    "gt_pose",
    "gt_velocity",
    "fc_attitude",
    "fc_velocity",
    "fc_position",
    "mag",
    "baro",
    "gps",
    "gps_vel",
    "camera",
)

#: Dataset metadata key naming the IMU stamp convention of the file: what interval of time each
#: logged IMU sample stands for relative to its stamp (see :data:`IMU_STAMPS`). Importers and the
#: simulator that know their logger set it; :func:`build_replay_steps` uses it by default.
IMU_STAMP_KEY = "jvslam.imu_stamp"

#: IMU stamp conventions, with T_prev / T_next the intervals to the neighbouring stamps:
#: ``"start"``: a sample holds from its stamp to the next one, ``[s_i, s_i + T_next)`` (a
#: sample-and-hold driver that stamps when it reads); ``"center"``: ``[s_i - T_prev / 2,
#: s_i + T_next / 2)`` (an integrating/averaging logger stamping the middle of its window, e.g.
#: the jvslam simulator); ``"end"``: ``[s_i - T_prev, s_i)`` (a logger that stamps when an
#: accumulation window closes).
IMU_STAMPS: tuple[str, ...] = ("start", "center", "end")
_IMU_STAMP_FRACTION = {"start": 0.0, "center": 0.5, "end": 1.0}

#: Auxiliary streams that :func:`build_replay_steps` carries by default (those present).
AUX_STREAMS: tuple[str, ...] = ("gps", "gps_vel", "fc_attitude", "baro", "mag", "fc_position")


# --------------------------------------------------------------------------------------------
# Log-time merge
# --------------------------------------------------------------------------------------------


class Message(NamedTuple):
    """One sample in replay order; the payload is fetched only when ``sample`` is read.

    Attributes:
        t_ns: replay time, int64 ns on the telemetry clock (the stamp plus the stream's offset).
        stream: stream name (``"imu"``, ``"camera"``, ...).
        index: sample index in ``dataset.streams[stream]`` or ``dataset.images[stream]``.
        t_stamp_ns: the sample's own stamp (recorder clock, no offset applied).
        source: the Stream or ImageStream it comes from.
    """

    t_ns: int
    stream: str
    index: int
    t_stamp_ns: int
    source: Stream | ImageStream

    @property
    def is_image(self) -> bool:
        return isinstance(self.source, ImageStream)

    @property
    def sample(self) -> dict[str, np.ndarray] | np.ndarray:
        """Field name -> value for telemetry (views, no copy); the (H, W, 3) uint8 RGB frame
        (decoded now) for images."""
        if isinstance(self.source, ImageStream):
            return self.source[self.index]
        return {k: v[self.index] for k, v in self.source.fields.items()}


@dataclass(frozen=True)
class MergedOrder:
    """The merged replay order as flat arrays (length M), before any record is created.

    Attributes:
        names: stream names; ``code`` indexes into it.
        t_ns: (M,) int64 replay times (offset applied), non-decreasing.
        code: (M,) int32 stream code.
        index: (M,) int64 sample index within its stream.
        offsets_ns: the offset applied to each stream in ``names``.
    """

    names: tuple[str, ...]
    t_ns: np.ndarray
    code: np.ndarray
    index: np.ndarray
    offsets_ns: tuple[int, ...]

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def counts(self) -> dict[str, int]:
        """Messages per stream."""
        c = np.bincount(self.code, minlength=len(self.names))
        return {n: int(c[i]) for i, n in enumerate(self.names)}


def _priority_key(name: str, is_image: bool) -> tuple[int, int, str]:
    if name in STREAM_PRIORITY:
        i = STREAM_PRIORITY.index(name)
        group = 0 if name != "camera" else 2
        return (group, i, name)
    return (3 if is_image else 1, 0, name)


def _sources(dataset: Dataset) -> dict[str, Stream | ImageStream]:
    src: dict[str, Stream | ImageStream] = dict(dataset.streams)
    for k, v in dataset.images.items():
        if k in src:
            raise DatasetError(f"{dataset.source or 'dataset'}: {k!r} is both a stream and images")
        src[k] = v
    return src


def merge_order(
    dataset: Dataset,
    streams: Sequence[str] | None = None,
    t0_ns: int | None = None,
    t1_ns: int | None = None,
    offsets_ns: Mapping[str, int] | None = None,
) -> MergedOrder:
    """The replay order of all samples as arrays (what :func:`iter_messages` walks).

    Args:
        dataset: the flight.
        streams: names to include (telemetry and/or image streams); None = all.
        t0_ns, t1_ns: keep samples with ``t0_ns <= t < t1_ns`` (replay time, offsets applied).
        offsets_ns: stream name -> int ns added to that stream's stamps. For video-telemetry
            sync use ``{"camera": round(t_offset_cam_to_imu * 1e9)}``
            (``t_imu = t_cam + t_offset_cam_to_imu``).

    Ties (equal replay time) are broken by :data:`STREAM_PRIORITY`, then by sample index, so
    the order is deterministic.
    """
    src = _sources(dataset)
    offsets = dict(offsets_ns or {})
    unknown = sorted(set(offsets) - set(src))
    if unknown:
        raise DatasetError(f"offsets_ns names unknown stream(s) {unknown} (have: {sorted(src)})")
    if streams is None:
        names = list(src)
    else:
        missing = [s for s in streams if s not in src]
        if missing:
            raise DatasetError(
                f"{dataset.source or 'dataset'}: no stream(s) {missing} (have: {sorted(src)})"
            )
        names = list(dict.fromkeys(streams))
    names.sort(key=lambda n: _priority_key(n, isinstance(src[n], ImageStream)))
    ts, codes, idxs = [], [], []
    for c, n in enumerate(names):
        t = src[n].t_ns + np.int64(int(offsets.get(n, 0)))
        sel = np.ones(t.shape, bool)
        if t0_ns is not None:
            sel &= t >= np.int64(t0_ns)
        if t1_ns is not None:
            sel &= t < np.int64(t1_ns)
        idx = np.flatnonzero(sel)
        ts.append(t[idx])
        codes.append(np.full(idx.shape, c, np.int32))
        idxs.append(idx.astype(np.int64))
    if ts:
        t_all = np.concatenate(ts)
        c_all = np.concatenate(codes)
        i_all = np.concatenate(idxs)
    else:
        t_all = np.zeros(0, np.int64)
        c_all = np.zeros(0, np.int32)
        i_all = np.zeros(0, np.int64)
    # lexsort: last key is primary -> (time, priority code, index).
    order = np.lexsort((i_all, c_all, t_all))
    return MergedOrder(
        tuple(names),
        t_all[order],
        c_all[order],
        i_all[order],
        tuple(int(offsets.get(n, 0)) for n in names),
    )


def iter_messages(
    dataset: Dataset,
    streams: Sequence[str] | None = None,
    t0_ns: int | None = None,
    t1_ns: int | None = None,
    offsets_ns: Mapping[str, int] | None = None,
) -> Iterator[Message]:
    """Every sample of the chosen streams, as fast as possible, in replay-time order.

    Arguments as in :func:`merge_order`. Yields :class:`Message` records; reading
    ``msg.sample`` fetches the payload (decodes the frame for image streams).
    """
    order = merge_order(dataset, streams, t0_ns, t1_ns, offsets_ns)
    src = _sources(dataset)
    sources = [src[n] for n in order.names]
    offs = order.offsets_ns
    names = order.names
    for t, c, i in zip(order.t_ns.tolist(), order.code.tolist(), order.index.tolist(), strict=True):
        yield Message(t, names[c], i, t - offs[c], sources[c])


# --------------------------------------------------------------------------------------------
# Fixed-shape steps
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayInfo:
    """Static (hashable) description of a ReplaySteps / ReplayEvents; never traced.

    Attributes:
        t0_ns: time origin, int64 ns on the telemetry clock (float times are seconds from it).
        t_offset_cam_to_imu: the camera offset (s) the arrays were built with.
        camera: the image stream's key in ``dataset.images``.
        max_imu_per_step: K, the padded IMU length.
        k_computed: True if K was computed from the data.
        aux_streams: names of the auxiliary streams carried, in order.
        imu_max_hold_s: how long one IMU sample is held at most (longer gaps are gaps).
        imu_stamp: the IMU stamp convention used (:data:`IMU_STAMPS`).
        n_frames_total: frames in the image stream.
        n_dropped_before_imu: frames dropped because they come before the first IMU sample.
        n_dropped_after_imu: frames dropped because they come after IMU coverage ends.
        n_imu_before_first_frame: IMU samples before the first kept frame (not in any step).
        missing_streams: requested auxiliary streams that the dataset lacks or has empty.
        warnings: human-readable lines about what was dropped.
        event_types: for ReplayEvents, the stream of each type code.
        event_layout: for ReplayEvents, per type: ((field, offset, shape, dtype), ...).
    """

    t0_ns: int
    t_offset_cam_to_imu: float = 0.0
    camera: str = "camera"
    max_imu_per_step: int = 0
    k_computed: bool = True
    aux_streams: tuple[str, ...] = ()
    imu_max_hold_s: float = 0.0
    imu_stamp: str = "start"
    n_frames_total: int = 0
    n_dropped_before_imu: int = 0
    n_dropped_after_imu: int = 0
    n_imu_before_first_frame: int = 0
    missing_streams: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    event_types: tuple[str, ...] = ()
    event_layout: tuple[tuple[tuple[str, int, tuple[int, ...], str], ...], ...] = ()


class AuxSamples(NamedTuple):
    """The latest sample of one auxiliary stream per step (arrays have the step axis first).

    Attributes:
        values: field -> (S, ...) values. Where ``valid`` is False the slot holds the most
            recent earlier sample (or the stream's first sample), never NaN or zeros that could
            break a masked computation (e.g. a zero quaternion).
        valid: (S,) bool, a new sample arrived in (t[k-1], t[k]] (step 0: any sample <= t[0]).
        age: (S,) seconds from that sample's stamp to the frame time, >= 0; 0 where invalid.
        t: (S,) the sample's time, seconds since t0 (telemetry clock); frame time where invalid.
        index: (S,) int32 index into ``dataset.streams[name]``; -1 where invalid.
        count: (S,) int32 samples that arrived in the interval (only the latest is carried).
    """

    values: dict[str, np.ndarray]
    valid: np.ndarray
    age: np.ndarray
    t: np.ndarray
    index: np.ndarray
    count: np.ndarray


def _pad_axis0(x: Any, n: int) -> Any:
    x = np.asarray(x)
    if x.shape[0] >= n:
        return x
    if x.shape[0] == 0:
        return np.zeros((n,) + x.shape[1:], x.dtype)
    reps = np.repeat(x[-1:], n - x.shape[0], axis=0)
    return np.concatenate([x, reps], axis=0)


class ReplaySteps(eqx.Module):
    """One step per camera frame, fixed shapes, step axis first (S steps, K IMU slots).

    A PyTree: ``jax.tree.map(jnp.asarray, steps)`` converts it and ``jax.lax.scan(f, carry,
    steps)`` scans over frames. Times are seconds since ``info.t0_ns`` on the telemetry clock.

    IMU integration model: IMU sample i is held constant on its segment ``[a_i, b_i)``, the
    interval it stands for under ``info.imu_stamp`` (:data:`IMU_STAMPS`; for ``"start"``
    ``[s_i, min(s_{i+1}, s_i + imu_max_hold_s))`` with ``s_i`` its stamp). Step k covers
    ``[t[k-1], t[k])`` and carries every sample whose hold segment overlaps it, with ``imu_dt``
    the overlap length: the sample straddling ``t[k-1]`` comes first with a partial dt (a
    *continuation*, ``imu_t_start < t[k-1]``), the one straddling ``t[k]`` last with its dt cut
    at the frame time, so ``sum(imu_dt[k]) == dt_frame[k]`` unless the step has an IMU gap.
    Step 0 is the initialisation step: ``dt_frame = 0``, no IMU samples.

    Attributes:
        frame_index: (S,) int32 index into ``dataset.images[info.camera]``.
        t: (S,) frame time on the telemetry clock, ``t_cam + t_offset_cam_to_imu``.
        t_cam: (S,) frame stamp, camera clock, seconds since t0.
        dt_frame: (S,) ``t[k] - t[k-1]``; 0 for step 0.
        step_valid: (S,) bool, False only for padding steps added by ``pad_to``.
        imu_accel: (S, K, 3) m/s^2 specific force, body FRD; 0 in padded slots.
        imu_gyro: (S, K, 3) rad/s, body FRD; 0 in padded slots.
        imu_dt: (S, K) seconds each slot is integrated over; 0 in padded slots.
        imu_mask: (S, K) bool, True for real slots (a prefix of each row).
        imu_t_start: (S, K) start ``a_i`` of the sample's hold segment (its stamp for
            ``imu_stamp="start"``); ``imu_t_end``: (S, K) its end ``b_i``. With these,
            :func:`imu_dt_at_offset` / :func:`steps_at_offset` recompute ``imu_dt`` for a traced
            offset (differentiable time offset).
        imu_index: (S, K) int32 index into ``dataset.streams["imu"]``; -1 in padded slots.
        imu_count: (S,) int32 real slots per step.
        imu_gap: (S,) bool, the IMU does not cover the whole frame interval.
        aux: stream name -> :class:`AuxSamples`.
        info: static :class:`ReplayInfo`.
    """

    frame_index: np.ndarray
    t: np.ndarray
    t_cam: np.ndarray
    dt_frame: np.ndarray
    step_valid: np.ndarray
    imu_accel: np.ndarray
    imu_gyro: np.ndarray
    imu_dt: np.ndarray
    imu_mask: np.ndarray
    imu_t_start: np.ndarray
    imu_t_end: np.ndarray
    imu_index: np.ndarray
    imu_count: np.ndarray
    imu_gap: np.ndarray
    aux: dict[str, AuxSamples]
    info: ReplayInfo = eqx.field(static=True)

    def __len__(self) -> int:
        return int(np.shape(self.t)[0])

    @property
    def num_steps(self) -> int:
        return len(self)

    def slice(self, start: int, stop: int) -> ReplaySteps:
        """Steps ``start:stop`` (numpy or jax leaves alike)."""
        import jax

        return jax.tree.map(lambda x: x[start:stop], self)

    def pad_to(self, n: int) -> ReplaySteps:
        """Append padding steps up to length ``n``: values repeat the last step (finite, safe),
        ``step_valid``, ``imu_mask`` and aux ``valid`` are False, dts and counts 0."""
        import jax

        s = len(self)
        if n <= s:
            return self
        p = jax.tree.map(lambda x: _pad_axis0(x, n), self)
        pad = np.arange(n) >= s

        def zero(x: np.ndarray) -> np.ndarray:
            x = np.array(x)
            x[pad] = 0
            return x

        aux = {
            k: a._replace(
                valid=a.valid & ~pad,
                age=zero(a.age),
                index=np.where(pad, -1, a.index),
                count=zero(a.count),
            )
            for k, a in p.aux.items()
        }
        return eqx.tree_at(
            lambda z: (
                z.step_valid,
                z.imu_mask,
                z.imu_dt,
                z.imu_count,
                z.imu_gap,
                z.dt_frame,
                z.imu_index,
                z.aux,
            ),
            p,
            (
                p.step_valid & ~pad,
                p.imu_mask & ~pad[:, None],
                zero(p.imu_dt),
                zero(p.imu_count),
                p.imu_gap & ~pad,
                zero(p.dt_frame),
                np.where(pad[:, None], -1, p.imu_index),
                aux,
            ),
        )


def _moved_frame_times(steps: ReplaySteps, t_offset_cam_to_imu: Any) -> tuple[Any, Any]:
    """(t_k, t_prev) at another camera offset: ``t_cam + offset`` and ``t_k - dt_frame``.

    ``t_prev`` comes from the step's own ``dt_frame`` (not from the previous element), so a
    slice or chunk of the steps gives the same values as the full replay."""
    import jax.numpy as jnp

    t_cam = jnp.asarray(steps.t_cam)
    off = jnp.asarray(t_offset_cam_to_imu, dtype=t_cam.dtype)
    t_k = t_cam + off
    return t_k, t_k - jnp.asarray(steps.dt_frame)


def imu_dt_at_offset(steps: ReplaySteps, t_offset_cam_to_imu: Any) -> Any:
    """``imu_dt`` recomputed for another camera offset (jnp, differentiable in the offset).

    The frame times move to ``t_cam + offset`` and each slot's dt becomes the overlap of its hold
    segment ``[imu_t_start, imu_t_end)`` with the new ``[t[k] - dt_frame[k], t[k])``:
    ``clip(min(end, t_k) - max(start, t_k - dt_frame), 0)``. This is continuous and piecewise
    linear in the offset (only the first and last slot of a step change) and equals
    ``steps.imu_dt`` at the offset the steps were built with. It stays exact while the offset
    moves by less than the distance from each frame time to the nearest IMU segment boundary
    (a few ms at 200 Hz); beyond that, rebuild the steps at the new offset outside jit. Works on
    any slice or chunk of the steps (each step carries its own ``dt_frame``). See
    :func:`steps_at_offset` for the whole steps (frame times and aux sample ages too).
    """
    import jax.numpy as jnp

    t_k, t_prev = _moved_frame_times(steps, t_offset_cam_to_imu)
    end = jnp.minimum(jnp.asarray(steps.imu_t_end), t_k[:, None])
    start = jnp.maximum(jnp.asarray(steps.imu_t_start), t_prev[:, None])
    dt = jnp.clip(end - start, 0.0)
    return jnp.where(jnp.asarray(steps.imu_mask), dt, 0.0)


def steps_at_offset(steps: ReplaySteps, t_offset_cam_to_imu: Any) -> ReplaySteps:
    """The steps at another camera offset (jnp leaves, differentiable in a traced offset).

    Moves what depends on the offset and keeps the rest: frame times ``t = t_cam + offset``,
    ``imu_dt`` as in :func:`imu_dt_at_offset`, and each auxiliary sample's ``age`` (``t - aux.t``
    where valid, 0 elsewhere; ``aux.t`` of invalid slots is the frame time, so it moves too).
    ``dt_frame`` does not change (every frame moves by the same amount). The *assignment* of
    samples to steps (``imu_mask``, aux ``valid``/``index``) is that of the offset the steps were
    built with (``info.t_offset_cam_to_imu``, which is kept), so the result equals a rebuild only
    while no IMU segment boundary or aux sample crosses a frame time; an aux age can then become
    slightly negative (the sample would belong to the next step). Idempotent: everything is
    recomputed from ``t_cam`` and the stored segments, so applying it twice equals applying it
    once with the second offset. Works on slices and chunks (padding steps stay inert).
    """
    import jax.numpy as jnp

    t_k, _ = _moved_frame_times(steps, t_offset_cam_to_imu)
    imu_dt = imu_dt_at_offset(steps, t_offset_cam_to_imu)
    aux = {}
    for name, a in steps.aux.items():
        valid = jnp.asarray(a.valid)
        t_s = jnp.where(valid, jnp.asarray(a.t), t_k)
        aux[name] = a._replace(t=t_s, age=jnp.where(valid, t_k - t_s, 0.0))
    return eqx.tree_at(lambda z: (z.t, z.imu_dt, z.aux), steps, (t_k, imu_dt, aux))


def imu_stamp_of(dataset: Dataset) -> str:
    """The IMU stamp convention a dataset declares (``metadata[IMU_STAMP_KEY]``), else
    ``"start"``. DatasetError (naming the file) for a value not in :data:`IMU_STAMPS`."""
    v = dataset.metadata.get(IMU_STAMP_KEY)
    if v is None:
        return "start"
    v = str(v).strip()
    if v not in _IMU_STAMP_FRACTION:
        raise DatasetError(
            f"{dataset.source or 'dataset'}: metadata {IMU_STAMP_KEY!r} = {v!r} is not one of "
            f"{IMU_STAMPS}"
        )
    return v


def _rel_s(t_ns: np.ndarray, t0_ns: int) -> np.ndarray:
    return (np.asarray(t_ns, np.int64) - np.int64(t0_ns)).astype(np.float64) * 1e-9


def _check_sorted(t_ns: np.ndarray, what: str) -> None:
    if t_ns.shape[0] > 1 and np.any(np.diff(t_ns) < 0):
        bad = int(np.flatnonzero(np.diff(t_ns) < 0)[0]) + 1
        raise DatasetError(f"{what}: timestamps go backwards at sample {bad}")


def _field_dtype(v: np.ndarray) -> np.ndarray:
    if v.dtype == np.bool_:
        return v
    if np.issubdtype(v.dtype, np.integer):
        return v.astype(np.int32)
    return v.astype(np.float64)


def _latest(
    u: np.ndarray, t_prev: np.ndarray, t_k: np.ndarray, first_step_any: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index of the latest sample in (t_prev, t_k] (step 0: <= t_k), validity, count."""
    hi = np.searchsorted(u, t_k, side="right")
    lo = np.searchsorted(u, t_prev, side="right")
    if first_step_any and hi.shape[0]:
        lo[0] = 0
    valid = hi > lo
    return hi - 1, valid, (hi - lo).astype(np.int32)


def _aux_samples(
    dataset: Dataset, streams: Sequence[str], t0: int, t_prev: np.ndarray, t_k: np.ndarray
) -> tuple[dict[str, AuxSamples], list[str]]:
    """The latest new sample of each auxiliary stream per step, and the streams missing."""
    aux: dict[str, AuxSamples] = {}
    missing: list[str] = []
    for name in dict.fromkeys(streams):
        if name == "imu":
            continue
        st_ = dataset.streams.get(name)
        if st_ is None or len(st_) == 0:
            missing.append(name)
            continue
        _check_sorted(st_.t_ns, name)
        u = _rel_s(st_.t_ns, t0)
        last, valid, count = _latest(u, t_prev, t_k)
        # Slots without a new sample hold the most recent earlier one (or sample 0): finite.
        src_idx = np.clip(last, 0, len(st_) - 1)
        values = {f: _field_dtype(v)[src_idx] for f, v in st_.fields.items()}
        t_s = np.where(valid, u[src_idx], t_k)
        aux[name] = AuxSamples(
            values=values,
            valid=valid,
            age=np.where(valid, t_k - t_s, 0.0),
            t=t_s,
            index=np.where(valid, src_idx, -1).astype(np.int32),
            count=count,
        )
    return aux, missing


def _in_window(
    t_all: np.ndarray, t0: int, window_ns: tuple[int | None, int | None] | None
) -> np.ndarray:
    """Frames (telemetry-clock times ``t_all``, s since ``t0``) inside ``start <= t < stop``."""
    keep = np.ones(t_all.shape, bool)
    if window_ns is not None:
        w0, w1 = window_ns
        if w0 is not None:
            keep &= t_all >= (int(w0) - t0) * 1e-9
        if w1 is not None:
            keep &= t_all < (int(w1) - t0) * 1e-9
    return keep


def _steps_without_imu(
    dataset: Dataset,
    off: float,
    streams: Sequence[str],
    camera: str,
    t0_ns: int | None,
    window_ns: tuple[int | None, int | None] | None,
) -> ReplaySteps:
    """:func:`build_replay_steps` for a flight without an IMU: one empty IMU slot per step
    (``imu_mask`` False, ``imu_dt`` 0, ``imu_gap`` True where the frame interval is > 0), time
    origin the first frame on the telemetry clock; ``dt_frame`` is what a motion model without
    inputs (constant velocity) propagates over."""
    cam = dataset.images[camera]
    _check_sorted(cam.t_ns, camera)
    src = dataset.source or "dataset"
    if len(cam) == 0:
        raise DatasetError(f"{src}: image stream {camera!r} has no frames")
    t0 = int(cam.t_ns[0] + round(off * 1e9)) if t0_ns is None else int(t0_ns)
    t_cam_all = _rel_s(cam.t_ns, t0)
    t_all = t_cam_all + off
    keep = _in_window(t_all, t0, window_ns)
    frame_index = np.flatnonzero(keep)
    n = frame_index.shape[0]
    if n == 0:
        raise DatasetError(f"{src}: no frames inside the window")
    t_k = t_all[frame_index]
    t_prev = np.concatenate([t_k[:1], t_k[:-1]])
    dt_frame = t_k - t_prev
    aux, missing = _aux_samples(dataset, streams, t0, t_prev, t_k)
    info = ReplayInfo(
        t0_ns=t0,
        t_offset_cam_to_imu=off,
        camera=camera,
        max_imu_per_step=1,
        k_computed=True,
        aux_streams=tuple(aux),
        n_frames_total=len(cam),
        missing_streams=tuple(missing) + ("imu",),
        warnings=("no IMU stream: every step's IMU slot is empty",),
    )
    z3 = np.zeros((n, 1, 3))
    return ReplaySteps(
        frame_index=frame_index.astype(np.int32),
        t=t_k,
        t_cam=t_cam_all[frame_index],
        dt_frame=dt_frame,
        step_valid=np.ones(n, bool),
        imu_accel=z3,
        imu_gyro=z3.copy(),
        imu_dt=np.zeros((n, 1)),
        imu_mask=np.zeros((n, 1), bool),
        imu_t_start=t_k[:, None].copy(),
        imu_t_end=t_k[:, None].copy(),
        imu_index=np.full((n, 1), -1, np.int32),
        imu_count=np.zeros(n, np.int32),
        imu_gap=dt_frame > 0,
        aux=aux,
        info=info,
    )


def build_replay_steps(
    dataset: Dataset,
    t_offset_cam_to_imu: float = 0.0,
    max_imu_per_step: int | None = None,
    streams: Sequence[str] = AUX_STREAMS,
    *,
    camera: str = "camera",
    t0_ns: int | None = None,
    imu_max_hold_s: float | None = None,
    window_ns: tuple[int | None, int | None] | None = None,
    imu_stamp: str | None = None,
    require_imu: bool = True,
) -> ReplaySteps:
    """Fixed-shape per-frame steps for jit-compiled filters (see :class:`ReplaySteps`).

    Args:
        dataset: needs ``streams["imu"]`` (accel, gyro) and ``images[camera]``.
        require_imu: False lets a dataset without an ``imu`` stream through: every step then
            has one empty IMU slot (for motion models without inputs, e.g. the SLAM's
            constant-velocity robot); the time origin is the first frame.
        t_offset_cam_to_imu: seconds, ``t_imu = t_cam + t_offset_cam_to_imu``.
        max_imu_per_step: K; None computes it from the data (the largest step). If given and a
            step needs more slots, DatasetError names the step.
        streams: auxiliary streams to carry (the latest new sample per step); names absent from
            the dataset are skipped and listed in ``info.missing_streams``.
        camera: key of the image stream.
        t0_ns: time origin (telemetry clock); default the first IMU stamp.
        imu_max_hold_s: longest interval one IMU sample is held; default 4x the median IMU
            interval. Longer gaps leave part of a frame interval uncovered (``imu_gap``).
        window_ns: optional (start, stop) on the telemetry clock: keep frames in
            ``start <= t < stop``.
        imu_stamp: what interval an IMU stamp stands for, ``"start"``, ``"center"`` or
            ``"end"`` (:data:`IMU_STAMPS`); None: the file's own convention
            (:func:`imu_stamp_of`, e.g. ``"center"`` for jvslam-simulated flights), else
            ``"start"``. A wrong convention shifts the IMU by half a sample interval (2.5 ms at
            200 Hz) against the frames: a systematic bias of any time-offset estimate.

    Frames before the first IMU stamp or after the end of IMU coverage are dropped; the counts
    are in ``info`` and a ``UserWarning`` is issued.
    """
    if require_imu or "imu" in dataset.streams:
        dataset.require("imu")
    if camera not in dataset.images:
        raise DatasetError(
            f"{dataset.source or 'dataset'}: no image stream {camera!r} "
            f"(have: {sorted(dataset.images)})"
        )
    if "imu" not in dataset.streams:
        return _steps_without_imu(
            dataset, float(t_offset_cam_to_imu), streams, camera, t0_ns, window_ns
        )
    imu = dataset.streams["imu"]
    for f in ("accel", "gyro"):
        if f not in imu.fields:
            raise DatasetError(f"{dataset.source or 'dataset'}: imu stream has no field {f!r}")
    _check_sorted(imu.t_ns, "imu")
    cam = dataset.images[camera]
    _check_sorted(cam.t_ns, camera)
    t0 = int(imu.t_ns[0]) if t0_ns is None else int(t0_ns)
    off = float(t_offset_cam_to_imu)

    s = _rel_s(imu.t_ns, t0)
    m = s.shape[0]
    med = float(np.median(np.diff(s))) if m > 1 else 0.005
    if med <= 0:
        med = 0.005
    hold = 4.0 * med if imu_max_hold_s is None else float(imu_max_hold_s)
    stamp = imu_stamp_of(dataset) if imu_stamp is None else imu_stamp
    if stamp not in _IMU_STAMP_FRACTION:
        raise ValueError(f"imu_stamp must be one of {IMU_STAMPS}, got {stamp!r}")
    # Hold segment [a_i, b_i) of sample i: a fraction alpha of the (hold-limited) interval to
    # the previous stamp before it and the rest of the interval to the next stamp after it.
    alpha = _IMU_STAMP_FRACTION[stamp]
    edge = min(med, hold)
    gaps = np.minimum(np.diff(s), hold)
    g_prev = np.concatenate([[edge], gaps])
    g_next = np.concatenate([gaps, [edge]])
    start = s - alpha * g_prev
    end = s + (1.0 - alpha) * g_next

    # Frames on the telemetry clock; keep those inside IMU coverage [s_0, end_last].
    t_cam_all = _rel_s(cam.t_ns, t0)
    t_all = t_cam_all + off
    keep = _in_window(t_all, t0, window_ns)
    before = keep & (t_all < start[0])
    after = keep & (t_all > end[-1])
    keep &= ~before & ~after
    n_before, n_after = int(before.sum()), int(after.sum())
    msgs = []
    if n_before:
        msgs.append(f"{n_before} frame(s) before the first IMU sample dropped")
    if n_after:
        msgs.append(f"{n_after} frame(s) after the end of IMU coverage dropped")
    for w in msgs:
        warnings.warn(f"build_replay_steps: {w}", UserWarning, stacklevel=2)
    frame_index = np.flatnonzero(keep)
    n = frame_index.shape[0]
    if n == 0:
        raise DatasetError(f"{dataset.source or 'dataset'}: no frames inside the IMU coverage")
    t_k = t_all[frame_index]
    t_prev = np.concatenate([t_k[:1], t_k[:-1]])

    # IMU slots: samples whose hold segment [s_i, end_i) overlaps [t_prev, t_k).
    lo = np.searchsorted(start, t_prev, side="right") - 1
    lo = np.maximum(lo, 0)
    lo = np.where(end[lo] <= t_prev, lo + 1, lo)
    hi = np.searchsorted(start, t_k, side="left")
    zero_len = t_k <= t_prev
    cnt = np.where(zero_len, 0, np.maximum(hi - lo, 0))
    k_needed = int(cnt.max()) if n else 0
    if max_imu_per_step is None:
        K = max(k_needed, 1)
        k_computed = True
    else:
        K = int(max_imu_per_step)
        k_computed = False
        if k_needed > K:
            bad = int(np.argmax(cnt > K))
            raise DatasetError(
                f"{dataset.source or 'dataset'}: step {bad} (frame {int(frame_index[bad])}, "
                f"t = {t_k[bad]:.6f} s) has {int(cnt[bad])} IMU samples > "
                f"max_imu_per_step = {K}"
            )
    j = np.arange(K)
    idx = lo[:, None] + j[None, :]
    mask = j[None, :] < cnt[:, None]
    idx_c = np.clip(idx, 0, m - 1)
    st = np.where(mask, start[idx_c], 0.0)
    en = np.where(mask, end[idx_c], 0.0)
    dt = np.where(mask, np.minimum(en, t_k[:, None]) - np.maximum(st, t_prev[:, None]), 0.0)
    dt = np.maximum(dt, 0.0)
    accel = np.where(mask[..., None], np.asarray(imu["accel"], np.float64)[idx_c], 0.0)
    gyro = np.where(mask[..., None], np.asarray(imu["gyro"], np.float64)[idx_c], 0.0)
    dt_frame = t_k - t_prev
    covered = dt.sum(axis=1)
    gap = covered < dt_frame - 1e-9
    # Where a row is padded, put st/en at the frame time so imu_dt_at_offset stays 0 there.
    st = np.where(mask, st, t_k[:, None])
    en = np.where(mask, en, t_k[:, None])

    aux, missing = _aux_samples(dataset, streams, t0, t_prev, t_k)
    n_imu_before = int(np.searchsorted(start, t_k[0], side="left"))
    info = ReplayInfo(
        t0_ns=t0,
        t_offset_cam_to_imu=off,
        camera=camera,
        max_imu_per_step=K,
        k_computed=k_computed,
        aux_streams=tuple(aux),
        imu_max_hold_s=hold,
        imu_stamp=stamp,
        n_frames_total=len(cam),
        n_dropped_before_imu=n_before,
        n_dropped_after_imu=n_after,
        n_imu_before_first_frame=n_imu_before,
        missing_streams=tuple(missing),
        warnings=tuple(msgs),
    )
    return ReplaySteps(
        frame_index=frame_index.astype(np.int32),
        t=t_k,
        t_cam=t_cam_all[frame_index],
        dt_frame=dt_frame,
        step_valid=np.ones(n, bool),
        imu_accel=accel,
        imu_gyro=gyro,
        imu_dt=dt,
        imu_mask=mask,
        imu_t_start=st,
        imu_t_end=en,
        imu_index=np.where(mask, idx_c, -1).astype(np.int32),
        imu_count=cnt.astype(np.int32),
        imu_gap=gap,
        aux=aux,
        info=info,
    )


# --------------------------------------------------------------------------------------------
# Event-level form
# --------------------------------------------------------------------------------------------


class ReplayEvents(eqx.Module):
    """All measurements as one time-sorted event array (E events), fixed payload width P.

    Attributes:
        t: (E,) seconds since ``info.t0_ns``, telemetry clock (camera events:
            ``t_cam + t_offset_cam_to_imu``).
        dt: (E,) seconds since the previous event (0 for the first).
        type: (E,) int32, index into ``info.event_types``.
        index: (E,) int32 sample index in its stream (camera: frame index).
        payload: (E, P) float64: the event's fields flattened and concatenated in the order of
            ``info.event_layout[type]`` ((field, offset, shape, dtype), ...); zeros after them
            and for camera events. Integer fields (e.g. gps ``fix``) are stored exactly as floats.
        valid: (E,) bool, False only for padding added by ``pad_to``.
        info: static :class:`ReplayInfo` (``event_types``, ``event_layout``).
    """

    t: np.ndarray
    dt: np.ndarray
    type: np.ndarray
    index: np.ndarray
    payload: np.ndarray
    valid: np.ndarray
    info: ReplayInfo = eqx.field(static=True)

    def __len__(self) -> int:
        return int(np.shape(self.t)[0])

    def type_code(self, stream: str) -> int:
        return self.info.event_types.index(stream)

    def unpack(self, stream: str, payload: Any) -> dict[str, Any]:
        """Field dict of ``stream`` from a (..., P) payload (numpy or jax)."""
        layout = self.info.event_layout[self.type_code(stream)]
        lead = payload.shape[:-1]
        return {
            f: payload[..., o : o + int(np.prod(sh, dtype=int))].reshape(lead + tuple(sh))
            for f, o, sh, _ in layout
        }

    def slice(self, start: int, stop: int) -> ReplayEvents:
        import jax

        return jax.tree.map(lambda x: x[start:stop], self)

    def pad_to(self, n: int) -> ReplayEvents:
        """Append invalid padding events (last values repeated, ``dt`` 0) up to length ``n``."""
        import jax

        e = len(self)
        if n <= e:
            return self
        p = jax.tree.map(lambda x: _pad_axis0(x, n), self)
        pad = np.arange(n) >= e
        return eqx.tree_at(lambda z: (z.valid, z.dt), p, (p.valid & ~pad, np.where(pad, 0.0, p.dt)))


def build_replay_events(
    dataset: Dataset,
    t_offset_cam_to_imu: float = 0.0,
    streams: Sequence[str] | None = None,
    *,
    camera: str | None = "camera",
    t0_ns: int | None = None,
    window_ns: tuple[int | None, int | None] | None = None,
) -> ReplayEvents:
    """Event-level fixed-shape form: every sample of ``streams`` (default: all telemetry
    streams) and every frame of ``camera`` (None: no frames) in replay order, ties broken by
    :data:`STREAM_PRIORITY`.

    ``t0_ns`` defaults to the first IMU stamp (or the first selected sample if there is no IMU);
    ``window_ns`` = (start, stop) on the telemetry clock.
    """
    names = list(dataset.streams) if streams is None else list(streams)
    if camera is not None:
        if camera not in dataset.images:
            raise DatasetError(f"{dataset.source or 'dataset'}: no image stream {camera!r}")
        names.append(camera)
    off_ns = int(round(float(t_offset_cam_to_imu) * 1e9))
    w0, w1 = window_ns if window_ns is not None else (None, None)
    order = merge_order(
        dataset, names, w0, w1, {camera: off_ns} if camera is not None and off_ns else None
    )
    src = _sources(dataset)
    if t0_ns is None:
        if "imu" in dataset.streams and len(dataset.streams["imu"]):
            t0_ns = int(dataset.streams["imu"].t_ns[0])
        elif len(order):
            t0_ns = int(order.t_ns[0])
        else:
            t0_ns = 0
    layouts = []
    for n in order.names:
        sc = src[n]
        lay: list[tuple[str, int, tuple[int, ...], str]] = []
        o = 0
        if isinstance(sc, Stream):
            for f, v in sc.fields.items():
                sh = tuple(int(d) for d in v.shape[1:])
                lay.append((f, o, sh, str(v.dtype)))
                o += int(np.prod(sh, dtype=int))
        layouts.append(tuple(lay))
    width = max([sum(int(np.prod(sh, dtype=int)) for _, _, sh, _ in lay) for lay in layouts] + [1])
    e = len(order)
    payload = np.zeros((e, width), np.float64)
    t = np.zeros(e, np.float64)
    for c, n in enumerate(order.names):
        sel = np.flatnonzero(order.code == c)
        ii = order.index[sel]
        sc = src[n]
        if isinstance(sc, ImageStream):
            t[sel] = _rel_s(sc.t_ns[ii], t0_ns) + float(t_offset_cam_to_imu)
            continue
        t[sel] = _rel_s(sc.t_ns[ii], t0_ns)
        for f, o, sh, _ in layouts[c]:
            w = int(np.prod(sh, dtype=int))
            payload[sel, o : o + w] = np.asarray(sc.fields[f][ii], np.float64).reshape(-1, w)
    dt = np.diff(t, prepend=t[:1]) if e else t.copy()
    info = ReplayInfo(
        t0_ns=int(t0_ns),
        t_offset_cam_to_imu=float(t_offset_cam_to_imu),
        camera=camera or "",
        event_types=order.names,
        event_layout=tuple(layouts),
    )
    return ReplayEvents(
        t=t,
        dt=np.maximum(dt, 0.0),
        type=order.code.astype(np.int32),
        index=order.index.astype(np.int32),
        payload=payload,
        valid=np.ones(e, bool),
        info=info,
    )


# --------------------------------------------------------------------------------------------
# Chunks and frames
# --------------------------------------------------------------------------------------------


class ReplayChunk(NamedTuple):
    """``steps[start:start+n_valid]``, padded to the chunk length (``step_valid``/``valid``
    False in the padding) so every chunk has the same shapes."""

    start: int
    n_valid: int
    steps: Any


def iter_replay_chunks(
    steps: ReplaySteps | ReplayEvents, chunk: int = 256, pad_last: bool = True
) -> Iterator[ReplayChunk]:
    """Consecutive chunks of ``chunk`` steps (or events) for long flights; with ``pad_last`` the
    last chunk is padded to full length so a jitted scan compiles once."""
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    n = len(steps)
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        part = steps.slice(start, stop)
        if pad_last and stop - start < chunk:
            part = part.pad_to(chunk)
        yield ReplayChunk(start, stop - start, part)


def load_frames(
    dataset: Dataset,
    steps: ReplaySteps,
    camera: str | None = None,
    out: np.ndarray | None = None,
    workers: int = 1,
) -> np.ndarray:
    """The frames of ``steps`` (e.g. one chunk) as a (S, H, W, 3) uint8 batch.

    Padding steps (``step_valid`` False) get black frames. ``out`` reuses a buffer;
    ``workers > 1`` decodes in threads (decoders such as OpenCV release the GIL).
    """
    cam = dataset.images[camera or steps.info.camera]
    fi = np.asarray(steps.frame_index)
    ok = np.asarray(steps.step_valid)
    shape = (fi.shape[0], cam.height, cam.width, 3)
    if out is None:
        out = np.empty(shape, np.uint8)
    elif out.shape != shape or out.dtype != np.uint8:
        raise ValueError(f"out must be {shape} uint8, got {out.shape} {out.dtype}")

    def one(k: int) -> None:
        if ok[k]:
            out[k] = cam[int(fi[k])]
        else:
            out[k] = 0

    if workers > 1:
        with ThreadPoolExecutor(workers) as ex:
            list(ex.map(one, range(shape[0])))
    else:
        for k in range(shape[0]):
            one(k)
    return out


# --------------------------------------------------------------------------------------------
# Synthetic timing dataset (tests and benchmarks)
# --------------------------------------------------------------------------------------------


def _timing_dataset(
    duration_s: float = 25.0,
    seed: int = 0,
    t_start_ns: int = 1_700_000_000_000_000_000,
    cam_clock_offset_s: float = 0.0,
    image_size: tuple[int, int] = (48, 64),
    imu_hz: float = 200.0,
) -> Dataset:
    """A dataset with realistic *timing* for replay tests and benchmarks (values are smooth
    plausible signals, not a physical simulation; use ``jvslam.sim`` for that).

    IMU 200 Hz (+-2% jitter), camera ~18.3 fps with 30-100 ms intervals, GPS + gps_vel 10 Hz,
    baro / mag / fc_attitude 50 Hz, fc_position 10 Hz, each with its own phase and jitter.
    Camera stamps are on the camera clock: ``t_cam = t_imu - cam_clock_offset_s``.
    """
    rng = np.random.default_rng(seed)
    dur_ns = int(duration_s * 1e9)

    def regular(hz: float, jitter: float) -> np.ndarray:
        per = 1e9 / hz
        n = int(duration_s * hz)
        t = np.arange(n) * per + rng.uniform(0, per) + rng.normal(0, jitter * per, n)
        t = np.sort(np.clip(t, 0, dur_ns - 1)).astype(np.int64)
        return t_start_ns + t

    t_imu = regular(imu_hz, 0.02)
    tt = _rel_s(t_imu, t_start_ns)
    gyro = np.stack([0.3 * np.sin(1.1 * tt), 0.2 * np.cos(0.7 * tt), 0.1 * np.sin(0.3 * tt)], 1)
    gyro += rng.normal(0, 0.01, gyro.shape)
    accel = np.stack([0.5 * np.sin(0.5 * tt), 0.3 * np.cos(0.9 * tt), -9.81 + 0 * tt], 1)
    accel += rng.normal(0, 0.05, accel.shape)
    streams: dict[str, Stream] = {
        "imu": Stream("imu", t_imu, {"accel": accel, "gyro": gyro}, "/imu")
    }
    for name, hz in (
        ("mag", 50.0),
        ("baro", 50.0),
        ("fc_attitude", 50.0),
        ("gps", 10.0),
        ("gps_vel", 10.0),
        ("fc_position", 10.0),
    ):
        t = regular(hz, 0.05)
        u = _rel_s(t, t_start_ns)
        k = len(t)
        if name == "mag":
            f = {"field": np.tile([2e-5, 1e-6, 4.5e-5], (k, 1)) + rng.normal(0, 1e-7, (k, 3))}
        elif name == "baro":
            f = {
                "pressure": 101325.0 - 12.0 * u + rng.normal(0, 2.0, k),
                "temperature": np.full(k, 293.15),
            }
        elif name == "fc_attitude":
            yaw = 0.1 * u
            f = {"q_ned_from_body": np.stack([np.cos(yaw / 2), 0 * u, 0 * u, np.sin(yaw / 2)], 1)}
        elif name == "gps":
            f = {
                "lat": np.full(k, 0.8) + 1e-7 * u,
                "lon": np.full(k, 0.1) + 1e-7 * u,
                "h": 100.0 + u,
                "geoid_sep": np.full(k, 47.0),
                "pos_cov": np.tile(np.diag([1.0, 1.0, 4.0]), (k, 1, 1)),
                "fix": np.zeros(k, np.int64),
            }
        elif name == "gps_vel":
            f = {"v_ned": np.stack([5 + 0 * u, 0 * u, -1 + 0 * u], 1)}
        else:
            f = {"p_ned": np.stack([5 * u, 0 * u, -u], 1)}
        streams[name] = Stream(name, t, f, f"/{name}")
    # Camera: 30-100 ms intervals, mean ~54.6 ms (18.3 fps).
    n_est = int(duration_s / 0.03) + 2
    iv = np.where(
        rng.uniform(size=n_est) < 0.1,
        rng.uniform(0.07, 0.1, n_est),
        np.clip(rng.normal(0.051, 0.008, n_est), 0.03, 0.1),
    )
    t_rel = 0.02 + np.cumsum(iv)
    t_rel = t_rel[t_rel < duration_s]
    t_cam = t_start_ns + (t_rel * 1e9).astype(np.int64) - int(round(cam_clock_offset_s * 1e9))
    h, w = image_size

    def loader(i: int) -> np.ndarray:
        img = np.empty((h, w, 3), np.uint8)
        img[...] = np.uint8(i % 256)
        img[0, 0] = (i // 256) % 256
        return img

    images = {"camera": ImageStream(t_cam, loader, w, h, "rgb8", "/camera/image")}
    return Dataset(
        streams=streams, images=images, source="synthetic-timing", reference_lla=(0.8, 0.1, 100.0)
    )
