"""Replay: log-time merge, offsets, fixed-shape steps/events (vs brute-force loops), pacing."""

from __future__ import annotations

import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st_

from jvslam.io import (
    STREAM_PRIORITY,
    Dataset,
    DatasetError,
    ImageStream,
    PacedReplayer,
    Stream,
    build_replay_events,
    build_replay_steps,
    imu_dt_at_offset,
    iter_messages,
    iter_replay_chunks,
    load_frames,
    merge_order,
    steps_at_offset,
)
from jvslam.io._replay import _timing_dataset

OFFSET_S = 0.037


@pytest.fixture(scope="module")
def ds() -> Dataset:
    return _timing_dataset(6.0, seed=3, cam_clock_offset_s=OFFSET_S)


@pytest.fixture(scope="module")
def steps(ds):
    return build_replay_steps(ds, OFFSET_S)


def _rel(t_ns, t0_ns):
    return (np.asarray(t_ns, np.int64) - np.int64(t0_ns)) * 1e-9


# ------------------------------------------------------------------ merge


def test_merged_order_sorted_and_complete(ds):
    msgs = list(iter_messages(ds))
    t = np.array([m.t_ns for m in msgs])
    assert np.all(np.diff(t) >= 0)
    total = sum(len(s) for s in ds.streams.values()) + len(ds.images["camera"])
    assert len(msgs) == total
    seen = {(m.stream, m.index) for m in msgs}
    assert len(seen) == total
    for name, s in ds.streams.items():
        got = [m.index for m in msgs if m.stream == name]
        assert got == list(range(len(s)))  # each stream in its own order, nothing missing
    m = next(m for m in msgs if m.stream == "gps")
    np.testing.assert_array_equal(m.sample["pos_cov"], ds.streams["gps"]["pos_cov"][m.index])
    c = next(m for m in msgs if m.stream == "camera")
    np.testing.assert_array_equal(c.sample, ds.images["camera"][c.index])
    assert c.is_image and not m.is_image


def test_ties_broken_by_priority_and_deterministic():
    t = np.array([0, 10, 10, 20, 20, 20], np.int64) * 1_000_000
    mk = lambda name, f: Stream(name, t, {f: np.zeros((len(t), 3))})  # noqa: E731
    images = {"camera": ImageStream(t[[1, 3]], lambda i: np.zeros((2, 2, 3), np.uint8), 2, 2)}
    d = Dataset(
        streams={
            "gps_vel": mk("gps_vel", "v_ned"),
            "imu": mk("imu", "gyro"),
            "zzz_extra": mk("zzz_extra", "x"),
            "mag": mk("mag", "field"),
        },
        images=images,
    )
    a = [(m.t_ns, m.stream, m.index) for m in iter_messages(d)]
    b = [(m.t_ns, m.stream, m.index) for m in iter_messages(d)]
    assert a == b
    prio = {n: i for i, n in enumerate(STREAM_PRIORITY)}

    def rank(n):
        if n == "camera":
            return (2, 0)
        return (0, prio[n]) if n in prio else (1, 0)

    ref = sorted(a, key=lambda x: (x[0], rank(x[1]), x[2]))
    assert a == ref
    # At t = 10 ms: imu (both samples) before mag, gps_vel, the unknown stream, then camera.
    at10 = [s for tt, s, _ in a if tt == 10_000_000]
    assert at10 == [
        "imu",
        "imu",
        "mag",
        "mag",
        "gps_vel",
        "gps_vel",
        "zzz_extra",
        "zzz_extra",
        "camera",
    ]


def test_offset_shifts_only_the_chosen_stream(ds):
    off = 12_345_678
    base = list(iter_messages(ds))
    shifted = list(iter_messages(ds, offsets_ns={"camera": off}))
    cam0 = {m.index: m.t_ns for m in base if m.stream == "camera"}
    cam1 = {m.index: (m.t_ns, m.t_stamp_ns) for m in shifted if m.stream == "camera"}
    for i, t in cam0.items():
        assert cam1[i] == (t + off, t)
    other0 = [(m.t_ns, m.stream, m.index) for m in base if m.stream != "camera"]
    other1 = [(m.t_ns, m.stream, m.index) for m in shifted if m.stream != "camera"]
    assert other0 == other1
    assert np.all(np.diff([m.t_ns for m in shifted]) >= 0)
    with pytest.raises(DatasetError):
        merge_order(ds, offsets_ns={"nope": 1})


def test_stream_selection_and_window(ds):
    t_imu = ds.streams["imu"].t_ns
    t0, t1 = int(t_imu[100]), int(t_imu[400])
    msgs = list(iter_messages(ds, streams=["imu", "gps"], t0_ns=t0, t1_ns=t1))
    assert {m.stream for m in msgs} == {"imu", "gps"}
    assert all(t0 <= m.t_ns < t1 for m in msgs)
    t_gps = ds.streams["gps"].t_ns
    assert len(msgs) == 300 + int(np.sum((t_gps >= t0) & (t_gps < t1)))
    with pytest.raises(DatasetError, match="nope"):
        merge_order(ds, streams=["nope"])


# ------------------------------------------------------------------ steps


def test_steps_imu_partition_exact(ds, steps):
    imu = ds.streams["imu"]
    t0 = steps.info.t0_ns
    s = _rel(imu.t_ns, t0)
    hold = steps.info.imu_max_hold_s
    med = np.median(np.diff(s))
    end = np.minimum(np.append(s[1:], s[-1] + min(med, hold)), s + hold)
    t_first, t_last = steps.t[0], steps.t[-1]
    # Per step: dt sums to the frame interval (the synthetic IMU has no gaps).
    np.testing.assert_allclose(steps.imu_dt.sum(1), steps.dt_frame, atol=1e-12)
    assert not steps.imu_gap.any()
    assert np.all(steps.imu_dt[~steps.imu_mask] == 0)
    assert np.all(steps.imu_dt[steps.imu_mask] > 0)
    # Per IMU sample: dt over all its slots == overlap of its hold segment with the covered span.
    per_sample = np.zeros(len(imu))
    np.add.at(per_sample, steps.imu_index[steps.imu_mask], steps.imu_dt[steps.imu_mask])
    overlap = np.clip(np.minimum(end, t_last) - np.maximum(s, t_first), 0, None)
    np.testing.assert_allclose(per_sample, overlap, atol=1e-12)
    # Every sample stamped in [t_first, t_last) starts (non-continuation slot) in exactly one step,
    # the one whose interval [t[k-1], t[k]) contains its stamp.
    t_prev = np.concatenate([steps.t[:1], steps.t[:-1]])
    own = steps.imu_mask & (steps.imu_t_start >= t_prev[:, None])
    owners = steps.imu_index[own]
    inside = np.flatnonzero((s >= t_first) & (s < t_last))
    np.testing.assert_array_equal(np.sort(owners), inside)
    for k, i in zip(*np.nonzero(own), strict=True):
        assert t_prev[k] <= s[steps.imu_index[k, i]] < steps.t[k]
    # Values come from the right sample; the mask is a prefix; counts and K are consistent.
    np.testing.assert_array_equal(
        steps.imu_gyro[steps.imu_mask], imu["gyro"][steps.imu_index[steps.imu_mask]]
    )
    assert np.all(
        steps.imu_mask == (np.arange(steps.info.max_imu_per_step) < steps.imu_count[:, None])
    )
    assert steps.info.k_computed and steps.info.max_imu_per_step == steps.imu_count.max()
    assert steps.imu_count[0] == 0 and steps.dt_frame[0] == 0
    # The last slot of a step ends exactly at the frame time (partial dt).
    k = 5
    last = steps.imu_count[k] - 1
    assert steps.imu_t_start[k, last] + steps.imu_dt[k, last] == pytest.approx(
        steps.t[k], abs=1e-12
    )


def test_steps_frame_times_and_offset(ds, steps):
    cam = ds.images["camera"]
    fi = steps.frame_index
    np.testing.assert_allclose(steps.t_cam, _rel(cam.t_ns[fi], steps.info.t0_ns), atol=1e-12)
    np.testing.assert_allclose(steps.t, steps.t_cam + OFFSET_S, atol=1e-12)
    # Frames on the telemetry clock land where the synthetic truth put them (t_imu = t_cam + off).
    assert np.all(np.diff(steps.t) > 0)


def test_steps_aux_match_bruteforce(ds, steps):
    t0 = steps.info.t0_ns
    assert set(steps.aux) == {"gps", "gps_vel", "fc_attitude", "baro", "mag", "fc_position"}
    for name, aux in steps.aux.items():
        st = ds.streams[name]
        u = _rel(st.t_ns, t0)
        for k in range(len(steps)):
            tk = steps.t[k]
            tp = steps.t[k - 1] if k else -np.inf
            new = [j for j in range(len(st)) if tp < u[j] <= tk]
            assert aux.count[k] == len(new)
            if new:
                j = new[-1]
                assert aux.valid[k] and aux.index[k] == j
                assert aux.age[k] == pytest.approx(tk - u[j], abs=1e-12)
                assert aux.age[k] >= 0
                for f, v in st.fields.items():
                    np.testing.assert_array_equal(aux.values[f][k], v[j])
            else:
                assert not aux.valid[k] and aux.index[k] == -1 and aux.age[k] == 0
                # Held value: most recent earlier sample (finite, e.g. a unit quaternion).
                before = [j for j in range(len(st)) if u[j] <= tk]
                j = before[-1] if before else 0
                for f, v in st.fields.items():
                    np.testing.assert_array_equal(aux.values[f][k], v[j])
    q = steps.aux["fc_attitude"].values["q_ned_from_body"]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)


def test_steps_without_imu(ds, steps):
    """No IMU: an error by default; with ``require_imu=False`` one empty IMU slot per step,
    the frame intervals in ``dt_frame`` and the same auxiliary samples at the same times."""
    import dataclasses

    no_imu = dataclasses.replace(ds, streams={k: v for k, v in ds.streams.items() if k != "imu"})
    with pytest.raises(DatasetError, match="imu"):
        build_replay_steps(no_imu, OFFSET_S)
    s = build_replay_steps(no_imu, OFFSET_S, require_imu=False)
    cam = ds.images["camera"]
    assert len(s) == len(cam) and s.info.max_imu_per_step == 1 and "imu" in s.info.missing_streams
    assert s.imu_mask.shape == (len(s), 1) and not s.imu_mask.any() and np.all(s.imu_dt == 0)
    t_tel = _rel(cam.t_ns, s.info.t0_ns) + OFFSET_S
    np.testing.assert_allclose(s.t, t_tel, atol=1e-9)
    assert s.t[0] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(s.dt_frame[1:], np.diff(t_tel), atol=1e-9)
    assert s.dt_frame[0] == 0 and np.all(s.imu_gap[1:]) and not s.imu_gap[0]
    # the frames the IMU replay kept see the same aux samples at the same telemetry times
    k = np.searchsorted(s.frame_index, steps.frame_index)
    for name in steps.aux:
        a, b = steps.aux[name], s.aux[name]
        t_a = steps.info.t0_ns + np.round(a.t * 1e9)
        t_b = s.info.t0_ns + np.round(b.t[k] * 1e9)
        same = a.valid[1:] & b.valid[k][1:]
        assert np.mean(same) > 0.9 * np.mean(a.valid[1:])
        np.testing.assert_allclose(t_a[1:][same], t_b[1:][same], atol=2.0)
    # with an IMU stream present the flag changes nothing
    s2 = build_replay_steps(ds, OFFSET_S, require_imu=False)
    np.testing.assert_array_equal(s2.imu_dt, steps.imu_dt)


def test_steps_static_shapes_and_k(ds, steps):
    K = steps.info.max_imu_per_step
    big = build_replay_steps(ds, OFFSET_S, max_imu_per_step=K + 7)
    assert big.imu_accel.shape == (len(steps), K + 7, 3) and not big.info.k_computed
    np.testing.assert_array_equal(big.imu_dt[:, :K], steps.imu_dt)
    assert np.all(big.imu_dt[:, K:] == 0) and not big.imu_mask[:, K:].any()
    bad = int(np.argmax(steps.imu_count == K))
    with pytest.raises(DatasetError, match=f"step {bad} "):
        build_replay_steps(ds, OFFSET_S, max_imu_per_step=K - 1)
    for leaf in jax.tree.leaves(steps):
        assert leaf.shape[0] == len(steps)


def test_steps_imu_gap_and_dropped_frames(ds):
    imu = ds.streams["imu"]
    s = _rel(imu.t_ns, imu.t_ns[0])
    keep = ~((s > 2.0) & (s < 2.6)) & (s > 0.5)
    d = Dataset(streams={**ds.streams, "imu": imu.select(keep)}, images=ds.images)
    with pytest.warns(UserWarning, match="before the first IMU sample"):
        st = build_replay_steps(d, OFFSET_S)
    t_cam = _rel(ds.images["camera"].t_ns, imu.t_ns[keep][0]) + OFFSET_S
    assert st.info.n_dropped_before_imu == int(np.sum(t_cam < 0)) > 0
    assert (
        st.info.n_frames_total
        == len(st) + st.info.n_dropped_before_imu + st.info.n_dropped_after_imu
    )
    # Reference: the uncovered span is [last stamp before the gap + hold, first stamp after).
    u = _rel(imu.t_ns[keep], st.info.t0_ns)
    i = int(np.argmax(np.diff(u)))
    g0, g1 = u[i] + st.info.imu_max_hold_s, u[i + 1]
    assert g1 - g0 > 0.5
    t_prev = np.concatenate([st.t[:1], st.t[:-1]])
    overlap = np.minimum(st.t, g1) - np.maximum(t_prev, g0)
    assert np.array_equal(st.imu_gap, overlap > 1e-9)
    inside = (t_prev >= g0) & (st.t <= g1) & (st.t > t_prev)
    assert inside.sum() >= 5
    assert np.all(st.imu_count[inside] == 0) and not st.imu_mask[inside].any()
    assert np.all(st.imu_dt[inside] == 0)
    assert np.all(st.imu_count[~inside & (st.dt_frame > 0)] > 0)
    np.testing.assert_allclose(
        st.imu_dt.sum(1), st.dt_frame - np.clip(overlap, 0, None), atol=1e-12
    )
    ok = ~st.imu_gap
    np.testing.assert_allclose(st.imu_dt.sum(1)[ok], st.dt_frame[ok], atol=1e-12)


def _reference_gyro_integral(ds, t0_ns, t_frames):
    """Brute force: integral of the zero-order-held gyro from t_frames[0] to each frame, each
    sample held until the next one but at most 4 median intervals (the documented default)."""
    imu = ds.streams["imu"]
    s = _rel(imu.t_ns, t0_ns)
    g = imu["gyro"]
    med = float(np.median(np.diff(s)))
    hold = 4 * med
    out = np.zeros((len(t_frames), 3))
    for k, tk in enumerate(t_frames):
        acc = np.zeros(3)
        for i in range(len(s)):
            seg_end = min(s[i + 1] if i + 1 < len(s) else s[i] + med, s[i] + hold)
            ov = min(seg_end, tk) - max(s[i], t_frames[0])
            if ov > 0:
                acc += g[i] * ov
        out[k] = acc
    return out


def test_scan_over_jnp_steps_matches_numpy_reference(ds, steps):
    jsteps = jax.tree.map(jnp.asarray, steps)

    def step_fn(theta, st):
        w = jnp.where(st.imu_mask[:, None], st.imu_gyro * st.imu_dt[:, None], 0.0)
        theta = theta + jnp.sum(w, axis=0)
        return theta, theta

    _, thetas = jax.jit(lambda s: jax.lax.scan(step_fn, jnp.zeros(3), s))(jsteps)
    ref = _reference_gyro_integral(ds, steps.info.t0_ns, steps.t[:40])
    np.testing.assert_allclose(np.asarray(thetas)[:40], ref, atol=1e-12)


def test_imu_dt_at_offset_is_exact_and_differentiable(ds, steps):
    np.testing.assert_allclose(
        np.asarray(imu_dt_at_offset(steps, OFFSET_S)), steps.imu_dt, atol=1e-12
    )
    # Move the frames by d: on every step whose two frame times do not cross an IMU stamp, the
    # recomputed dt equals a rebuild at the new offset, slot by slot.
    d = 3e-4
    s = _rel(ds.streams["imu"].t_ns, steps.info.t0_ns)
    crosses = np.any((s[None, :] >= steps.t[:, None]) & (s[None, :] < steps.t[:, None] + d), axis=1)
    ok = ~crosses & ~np.concatenate([[False], crosses[:-1]])
    assert ok.mean() > 0.6
    other = build_replay_steps(ds, OFFSET_S + d, max_imu_per_step=steps.info.max_imu_per_step)
    got = np.asarray(imu_dt_at_offset(steps, OFFSET_S + d))
    np.testing.assert_allclose(got[ok], other.imu_dt[ok], atol=1e-12)
    np.testing.assert_allclose(got.sum(1)[ok], other.dt_frame[ok], atol=1e-12)
    assert np.all(np.abs(got - steps.imu_dt) <= d + 1e-12)  # continuous, Lipschitz in the offset
    jsteps = jax.tree.map(jnp.asarray, steps)

    def total(off):
        return jnp.sum(imu_dt_at_offset(jsteps, off) * jsteps.imu_gyro[..., 0])

    g = jax.grad(total)(jnp.asarray(OFFSET_S))
    assert np.isfinite(g)
    fd = (total(OFFSET_S + 1e-6) - total(OFFSET_S - 1e-6)) / 2e-6
    assert float(g) == pytest.approx(float(fd), rel=1e-5, abs=1e-9)


def _crossings(ds, steps, d):
    """Steps whose frame interval keeps the same IMU samples and aux samples when every frame
    moves by d (no IMU stamp / aux stamp between t and t + d at either end)."""
    t0 = steps.info.t0_ns
    stamps = [_rel(ds.streams["imu"].t_ns, t0)] + [_rel(ds.streams[n].t_ns, t0) for n in steps.aux]
    s = np.sort(np.concatenate(stamps))
    lo, hi = (steps.t, steps.t + d) if d > 0 else (steps.t + d, steps.t)
    crosses = np.searchsorted(s, hi, side="right") > np.searchsorted(s, lo, side="left")
    return ~crosses & ~np.concatenate([[False], crosses[:-1]])


def test_imu_dt_at_offset_first_step_of_slice(ds, steps):
    # Regression: t_prev was the previous element of the *slice*, so the first step of any slice
    # or chunk got imu_dt = 0 in every slot. Each step now uses its own dt_frame.
    full = np.asarray(imu_dt_at_offset(steps, OFFSET_S + 2e-4))
    for start in (1, 5, 37):
        part = steps.slice(start, start + 20)
        np.testing.assert_allclose(
            np.asarray(imu_dt_at_offset(part, OFFSET_S)),
            steps.imu_dt[start : start + 20],
            atol=1e-12,
        )
        got = np.asarray(imu_dt_at_offset(part, OFFSET_S + 2e-4))
        np.testing.assert_allclose(got, full[start : start + 20], atol=1e-12)
        assert got[0].sum() == pytest.approx(steps.dt_frame[start], abs=1e-12)
    for c in iter_replay_chunks(steps, chunk=32):
        got = np.asarray(imu_dt_at_offset(c.steps, OFFSET_S + 2e-4))
        np.testing.assert_allclose(
            got[: c.n_valid], full[c.start : c.start + c.n_valid], atol=1e-12
        )
        assert np.all(got[c.n_valid :] == 0)  # padding steps stay inert


def test_steps_at_offset_moves_aux_ages_and_frame_times(ds, steps):
    # Regression: the aux sample ages stayed at the build offset when the offset moved.
    same = steps_at_offset(steps, OFFSET_S)
    for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(steps), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-12)
    for d in (3e-4, -3e-4):
        moved = steps_at_offset(steps, OFFSET_S + d)
        other = build_replay_steps(ds, OFFSET_S + d)
        K = min(other.info.max_imu_per_step, steps.info.max_imu_per_step)
        ok = _crossings(ds, steps, d)
        np.testing.assert_array_equal(other.imu_dt[ok, K:], 0.0)
        assert ok.mean() > 0.4
        np.testing.assert_allclose(np.asarray(moved.t), other.t, atol=1e-12)
        np.testing.assert_allclose(
            np.asarray(moved.imu_dt)[ok, :K], other.imu_dt[ok, :K], atol=1e-12
        )
        for name, a in moved.aux.items():
            b = other.aux[name]
            np.testing.assert_array_equal(np.asarray(a.valid)[ok], b.valid[ok])
            np.testing.assert_allclose(np.asarray(a.age)[ok], b.age[ok], atol=1e-12)
            np.testing.assert_allclose(np.asarray(a.t)[ok], b.t[ok], atol=1e-12)
            v = steps.aux[name].valid
            np.testing.assert_allclose(np.asarray(a.age)[v], steps.aux[name].age[v] + d, atol=1e-12)
        # idempotent: from the moved steps to another offset == straight from the original
        twice = steps_at_offset(moved, OFFSET_S - d)
        once = steps_at_offset(steps, OFFSET_S - d)
        for a, b in zip(jax.tree.leaves(twice), jax.tree.leaves(once), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-12)
    # a chunk gives the same as the full replay
    full = steps_at_offset(steps, OFFSET_S + 3e-4)
    part = steps_at_offset(steps.slice(40, 70), OFFSET_S + 3e-4)
    for a, b in zip(jax.tree.leaves(part), jax.tree.leaves(full.slice(40, 70)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-12)


def test_steps_at_offset_gradient_matches_finite_differences(steps):
    chunk = jax.tree.map(jnp.asarray, next(iter(iter_replay_chunks(steps.slice(30, 90), 64))).steps)

    def loss(off):
        s = steps_at_offset(chunk, off)
        w = jnp.sum(s.imu_dt * s.imu_gyro[..., 0] ** 2)
        a = sum(jnp.sum(jnp.sin(3.0 * x.age) * x.valid) for x in s.aux.values())
        return w + a + jnp.sum(jnp.cos(s.t))

    x0 = OFFSET_S + 1e-4
    g = jax.jit(jax.grad(loss))(jnp.asarray(x0))
    fd = (loss(x0 + 1e-7) - loss(x0 - 1e-7)) / 2e-7
    assert np.isfinite(float(g)) and abs(float(g)) > 1e-3
    assert float(g) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("stamp", ["start", "center", "end"])
def test_imu_stamp_conventions_partition_and_segments(ds, stamp):
    st = build_replay_steps(ds, OFFSET_S, imu_stamp=stamp)
    assert st.info.imu_stamp == stamp
    np.testing.assert_allclose(st.imu_dt.sum(1), st.dt_frame, atol=1e-12)
    s = _rel(ds.streams["imu"].t_ns, st.info.t0_ns)
    hold = st.info.imu_max_hold_s
    med = np.median(np.diff(s))
    g = np.minimum(np.diff(s), hold)
    g_prev, g_next = np.r_[min(med, hold), g], np.r_[g, min(med, hold)]
    alpha = {"start": 0.0, "center": 0.5, "end": 1.0}[stamp]
    i = st.imu_index[st.imu_mask]
    np.testing.assert_allclose(st.imu_t_start[st.imu_mask], s[i] - alpha * g_prev[i], atol=1e-12)
    np.testing.assert_allclose(
        st.imu_t_end[st.imu_mask], s[i] + (1 - alpha) * g_next[i], atol=1e-12
    )
    with pytest.raises(ValueError, match="imu_stamp"):
        build_replay_steps(ds, OFFSET_S, imu_stamp="middle")


def test_imu_stamp_center_gyro_integration_matches_truth():
    # Regression: the simulator stamps each averaged IMU sample at the centre of its window but
    # the replay held it from its stamp forward (2.5 ms late at 200 Hz). The simulator now
    # declares its convention and the replay uses it by default.
    import json

    from helpers import small_sim_config

    from jvslam._quaternion_np import quat_exp_np, quat_log_np, quat_multiply_np
    from jvslam.io import IMU_STAMP_KEY, imu_stamp_of
    from jvslam.sim import Simulation
    from jvslam.sim._flight import TRUTH_KEY

    cfg = small_sim_config(duration_s=6.0).noise_free()
    sim = Simulation(cfg)
    sds = sim.dataset()
    assert sds.metadata[IMU_STAMP_KEY] == "center" == imu_stamp_of(sds)
    assert json.loads(sds.metadata[TRUTH_KEY])["imu_stamp"] == "center"

    def max_error_deg(st):
        t_sim = (st.info.t0_ns - round(cfg.telemetry_start_s * 1e9)) * 1e-9 + st.t
        _, _, q_gt = sim.trajectory.state_at(t_sim)
        q, err = q_gt[0], []
        for k in range(1, len(st)):
            for j in range(int(st.imu_count[k])):
                q = quat_multiply_np(q, quat_exp_np(st.imu_gyro[k, j] * st.imu_dt[k, j]))
            dq = quat_multiply_np(q_gt[k] * np.array([1, -1, -1, -1]), q)
            err.append(np.degrees(np.linalg.norm(quat_log_np(dq))))
        return max(err)

    default = build_replay_steps(sds, cfg.t_offset_cam_to_imu)
    assert default.info.imu_stamp == "center"
    e_center = max_error_deg(default)
    e_start = max_error_deg(build_replay_steps(sds, cfg.t_offset_cam_to_imu, imu_stamp="start"))
    assert e_center < 1e-3  # measured 1.1e-4 deg over this 6 s flight
    assert e_start > 20 * e_center  # measured 0.026 deg: the 2.5 ms lag


def test_chunks_and_frames(ds, steps):
    chunks = list(iter_replay_chunks(steps, chunk=32))
    assert all(len(c.steps) == 32 for c in chunks)
    assert sum(c.n_valid for c in chunks) == len(steps)
    cat = jax.tree.map(
        lambda *xs: np.concatenate(xs), *[c.steps.slice(0, c.n_valid) for c in chunks]
    )
    for a, b in zip(jax.tree.leaves(cat), jax.tree.leaves(steps), strict=True):
        np.testing.assert_array_equal(a, b)
    last = chunks[-1]
    pad = ~last.steps.step_valid
    assert pad.sum() == 32 - last.n_valid > 0
    assert not last.steps.imu_mask[pad].any() and np.all(last.steps.imu_dt[pad] == 0)
    assert not any(a.valid[pad].any() for a in last.steps.aux.values())
    for leaf in jax.tree.leaves(last.steps):
        assert np.all(np.isfinite(leaf))
    frames = load_frames(ds, last.steps, workers=2)
    assert frames.shape == (32, ds.images["camera"].height, ds.images["camera"].width, 3)
    assert frames.dtype == np.uint8
    for k in range(last.n_valid):
        np.testing.assert_array_equal(
            frames[k], ds.images["camera"][int(last.steps.frame_index[k])]
        )
    assert np.all(frames[pad] == 0)


def test_events_form(ds):
    ev = build_replay_events(ds, OFFSET_S)
    order = merge_order(ds, offsets_ns={"camera": round(OFFSET_S * 1e9)})
    assert len(ev) == len(order)
    assert np.all(np.diff(ev.t) >= -1e-12) and np.all(ev.dt >= 0)
    np.testing.assert_array_equal(ev.index, order.index)
    for name, st in ds.streams.items():
        sel = ev.type == ev.type_code(name)
        vals = ev.unpack(name, ev.payload[sel])
        for f, v in st.fields.items():
            np.testing.assert_array_equal(vals[f], np.asarray(v, np.float64)[ev.index[sel]])
        np.testing.assert_allclose(ev.t[sel], _rel(st.t_ns, ev.info.t0_ns)[ev.index[sel]])
    cam = ev.type == ev.type_code("camera")
    np.testing.assert_allclose(ev.t[cam], _rel(ds.images["camera"].t_ns, ev.info.t0_ns) + OFFSET_S)
    jev = jax.tree.map(jnp.asarray, ev.pad_to(len(ev) + 3))
    n_imu = jax.lax.scan(lambda c, e: (c + (e.valid & (e.type == 0)), None), 0, jev)[0]
    assert int(n_imu) == len(ds.streams["imu"])


@settings(max_examples=30, deadline=None)
@given(
    seed=st_.integers(0, 2**31 - 1),
    offset=st_.floats(-0.08, 0.08),
    gap=st_.booleans(),
)
def test_steps_partition_property(seed, offset, gap):
    """Random irregular IMU (jitter, duplicate-free, optional gap) and camera timing: every
    step's slots equal a brute-force overlap of the documented hold segments."""
    rng = np.random.default_rng(seed)
    s_ns = np.cumsum(rng.integers(3_000_000, 7_000_000, 150)).astype(np.int64)
    if gap:
        s_ns[80:] += 60_000_000
    f_ns = np.cumsum(rng.integers(1_000_000, 100_000_000, 16)).astype(np.int64)
    imu = Stream(
        "imu", s_ns, {"accel": rng.normal(size=(150, 3)), "gyro": rng.normal(size=(150, 3))}
    )
    cam = ImageStream(f_ns, lambda i: np.zeros((2, 2, 3), np.uint8), 2, 2)
    d = Dataset(streams={"imu": imu}, images={"camera": cam})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            st = build_replay_steps(d, offset)
        except DatasetError:
            return  # no frame inside the IMU coverage
    s = _rel(s_ns, s_ns[0])
    med = np.median(np.diff(s))
    hold = 4 * med
    ends = [
        min(s[i + 1], s[i] + hold) if i + 1 < len(s) else s[i] + min(med, hold)
        for i in range(len(s))
    ]
    assert (
        st.info.n_frames_total
        == len(st) + st.info.n_dropped_before_imu + st.info.n_dropped_after_imu
    )
    for k in range(len(st)):
        a = st.t[k - 1] if k else st.t[0]
        b = st.t[k]
        ref = {i: min(ends[i], b) - max(s[i], a) for i in range(len(s))}
        ref = {i: v for i, v in ref.items() if v > 0}
        n = st.imu_count[k]
        assert sorted(ref) == list(st.imu_index[k, :n])
        np.testing.assert_allclose(
            st.imu_dt[k, :n], [ref[i] for i in st.imu_index[k, :n]], atol=1e-12
        )
        assert st.imu_gap[k] == (sum(ref.values()) < (b - a) - 1e-9)
        np.testing.assert_array_equal(st.imu_gyro[k, :n], imu["gyro"][st.imu_index[k, :n]])


def test_steps_on_real_euroc_micro(shared_data):
    """EuRoC camera and IMU are hardware-synchronised (frames on 5 ms IMU stamps, 20 Hz): with no
    offset every step holds exactly 10 whole IMU intervals; with +2.5 ms each step gains a
    2.5 ms continuation and a 2.5 ms final partial slot."""
    euroc = pytest.importorskip("jvslam.io.importers._euroc")
    d = euroc.import_euroc(shared_data / "euroc-v101-micro")
    st = build_replay_steps(d)
    assert len(st) == len(d.images["camera"]) == 40
    assert np.all(st.imu_count[1:] == 10) and st.info.max_imu_per_step == 10
    np.testing.assert_allclose(st.imu_dt.sum(1), st.dt_frame, atol=1e-12)
    np.testing.assert_allclose(st.imu_dt[1:], 0.005, atol=2e-6)
    st2 = build_replay_steps(d, 0.0025)
    assert np.all(st2.imu_count[1:] == 11)
    np.testing.assert_allclose(st2.imu_dt[1:, 0], 0.0025, atol=2e-6)
    np.testing.assert_allclose(st2.imu_dt[1:, 10], 0.0025, atol=2e-6)
    np.testing.assert_allclose(st2.imu_dt.sum(1), st2.dt_frame, atol=1e-12)
    frames = load_frames(d, st.slice(0, 4))
    assert frames.shape == (4, 480, 752, 3)
    np.testing.assert_array_equal(frames[2], d.images["camera"][int(st.frame_index[2])])


# ------------------------------------------------------------------ paced


def test_paced_order_skip_and_wall_duration(ds):
    rate, skip, dur = 20.0, 1.0, 4.0
    r = PacedReplayer(ds, rate=rate, skip_s=skip, duration_s=dur)
    got: list = []
    t_wall = time.perf_counter()
    stats = r.run(got.append)
    wall = time.perf_counter() - t_wall
    first = merge_order(ds).t_ns[0]
    ref = merge_order(ds, t0_ns=first + int(skip * 1e9), t1_ns=first + int((skip + dur) * 1e9))
    assert [(m.t_ns, m.index) for m in got] == list(
        zip(ref.t_ns.tolist(), ref.index.tolist(), strict=True)
    )
    assert stats.n_delivered == len(ref) == stats.n_scheduled
    span = (ref.t_ns[-1] - ref.t_ns[0]) * 1e-9 / rate
    # Never early (strict lower bound). The upper bounds only catch a wrong rate (e.g. a
    # replay 20x too slow): on a loaded 2-core CI machine a compiling neighbour delayed the
    # wake-ups by 0.5 s once (wall 0.71 s for a 0.20 s span), so no tight timing here.
    assert span - 0.002 <= wall <= 3.0 * span + 1.0
    assert span - 0.002 <= stats.wall_duration_s <= min(wall + 1e-3, 3.0 * span + 1.0)
    assert stats.counts["imu"] == sum(m.stream == "imu" for m in got)
    assert np.median(stats.lateness_ns) < 2e7  # roughly on time (machine may be loaded)


def test_paced_start_offset_and_iteration(ds):
    t_start = (ds.streams["imu"].t_ns[0] + 2_500_000_000) * 1e-9
    r = PacedReplayer(
        ds, rate=50.0, start_offset_s=t_start, duration_s=1.0, offsets_ns={"camera": 5_000_000}
    )
    msgs = list(r)
    assert msgs and msgs[0].t_ns >= round(t_start * 1e9) - 1000
    assert np.all(np.diff([m.t_ns for m in msgs]) >= 0)
    cams = [m for m in msgs if m.stream == "camera"]
    assert cams and all(m.t_ns == m.t_stamp_ns + 5_000_000 for m in cams)
    assert r.stats.n_delivered == len(msgs)


def test_paced_slow_consumer_does_not_drift(ds):
    r = PacedReplayer(ds, rate=10.0, duration_s=2.0)

    def cb(m):
        if m.index == 10 and m.stream == "imu":
            time.sleep(0.05)  # 0.5 s of log time at 10x

    stats = r.run(cb)
    t = (r.order.t_ns - r.order.t_ns[0]) / 10.0 * 1e-9
    late = stats.lateness_ns * 1e-9
    k10 = int(np.flatnonzero((r.order.code == 0) & (r.order.index == 10))[0])
    assert late[k10 + 1] > 0.03  # the overdue ones are delivered late...
    after = t > t[k10] + 0.1
    # ...and then it is back on schedule: a drifting replayer would stay >= 50 ms late (the
    # bound is loose because this machine may be loaded by other jobs).
    assert np.median(late[after]) < 0.03
    assert stats.n_late >= 1
    assert t[-1] - 0.002 <= stats.wall_duration_s <= t[-1] + 1.0


def test_paced_stop_and_ctrl_c(ds):
    r = PacedReplayer(ds, rate=20.0, duration_s=2.0)
    n = [0]

    def cb(m):
        n[0] += 1
        if n[0] == 10:
            r.stop()

    st = r.run(cb)
    assert st.interrupted and st.n_delivered == 10

    def ctrl_c(m):
        if m.index == 5 and m.stream == "imu":
            raise KeyboardInterrupt

    st = PacedReplayer(ds, rate=20.0, duration_s=2.0).run(ctrl_c)
    assert st.interrupted and 0 < st.n_delivered < st.n_scheduled
    assert st.lateness_ns.shape == (st.n_delivered,)


@pytest.mark.skipif(not hasattr(__import__("os"), "sched_setscheduler"), reason="Linux only")
def test_paced_realtime_switches_and_restores_policy(ds):
    import os
    import warnings

    before = os.sched_getscheduler(0)
    seen = set()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        st = PacedReplayer(ds, rate=20.0, duration_s=1.0, realtime=True).run(
            lambda m: seen.add(os.sched_getscheduler(0))
        )
    assert st.n_delivered == st.n_scheduled > 0
    assert os.sched_getscheduler(0) == before
    if not any("SCHED_FIFO" in str(x.message) for x in w):  # permitted (root / CAP_SYS_NICE)
        assert seen == {os.SCHED_FIFO}


# ------------------------------------------------------------------ CLI


def test_cli_replay_fast_and_paced(tmp_path, capsys):
    import json

    from jvslam.cli import main

    try:
        from jvslam.io._mcap import write_mcap
    except ImportError:
        pytest.skip("MCAP writer not available")
    d = _timing_dataset(2.0, seed=5, image_size=(16, 24))
    path = write_mcap(d, tmp_path / "flight.mcap", image_format="png")
    assert main(["replay", str(path), "--fast", "--decode", "--json"]) == 0
    fast = json.loads(capsys.readouterr().out)
    assert fast["n_delivered"] == fast["n_messages"] > 0
    assert fast["counts"]["imu"] == len(d.streams["imu"])
    assert fast["counts"]["camera"] == len(d.images["camera"])
    rc = main(
        [
            "replay",
            str(path),
            "--rate",
            "20",
            "--skip",
            "0.5",
            "--offset-camera",
            "0.01",
            "--steps",
            "--json",
        ]
    )
    assert rc == 0
    paced = json.loads(capsys.readouterr().out)
    assert paced["n_delivered"] == paced["n_scheduled"] < fast["n_messages"]
    assert set(paced["lateness"]) >= {"p50_ms", "p90_ms", "p99_ms", "max_ms"}
    assert paced["steps"]["n_steps"] > 0
    assert main(["replay", str(tmp_path / "missing.mcap"), "--fast"]) == 2
