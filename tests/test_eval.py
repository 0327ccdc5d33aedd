"""jvslam.eval against evo (the reference implementation of ATE / APE / RPE), scipy and exact
constructions."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from jvslam import eval as je
from jvslam._quaternion_np import quat_multiply_np

evo_traj = pytest.importorskip("evo.core.trajectory")
from evo.core import metrics, sync  # noqa: E402
from evo.tools import file_interface  # noqa: E402

RTOL = 1e-9
TUM = "trajectories/tum-fr1-xyz"


# ----------------------------------------------------------------------------- helpers
def _close_stats(ours: dict, ref: dict, rtol: float = RTOL, atol: float = 1e-12) -> None:
    for k in je.STAT_NAMES:
        assert ours[k] == pytest.approx(float(ref[k]), rel=rtol, abs=atol), (k, ours[k], ref[k])


def _evo_align(traj_est, traj_ref, method: str):
    e = copy.deepcopy(traj_est)
    if method == "se3":
        e.align(traj_ref)
    elif method == "sim3":
        e.align(traj_ref, correct_scale=True)
    elif method == "scale":
        e.align(traj_ref, correct_only_scale=True)
    elif method == "origin":
        e.align_origin(traj_ref)
    return e


def _evo_ape(ref, est, relation) -> dict:
    m = metrics.APE(relation)
    m.process_data((ref, est))
    return m.get_all_statistics(), m.error


def _evo_rpe(ref, est, relation, delta, unit, all_pairs=False) -> dict:
    m = metrics.RPE(relation, delta, unit, all_pairs=all_pairs)
    m.process_data((ref, est))
    return m.get_all_statistics(), m.error


def _synthetic_pair(n: int = 600, seed: int = 0):
    """A smooth 3-D flight (20 Hz) and an estimate: the truth moved by a known Sim(3), with
    position / attitude noise, on its own (jittered, offset) clock."""
    rng = np.random.default_rng(seed)
    t = 100.0 + np.arange(n) * 0.05
    s = t - t[0]
    p = np.stack([20 * np.sin(0.2 * s), 15 * np.sin(0.13 * s + 1), -10 - 3 * np.cos(0.3 * s)], 1)
    rpy = np.stack([0.3 * np.sin(0.5 * s), 0.2 * np.cos(0.4 * s), 0.25 * s], 1)
    q = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_quat(scalar_first=True)
    gt = je.Trajectory(t, p, q, "gt")
    R = Rotation.from_rotvec([0.1, -0.2, 0.7]).as_matrix()
    tr = je.Sim3(R, np.array([3.0, -1.0, 2.0]), 1.3)
    inv = je.Sim3(R.T, -R.T @ tr.t / tr.s, 1.0 / tr.s)
    est = inv.apply(gt)
    dq = Rotation.from_rotvec(rng.normal(0, 0.01, (n, 3))).as_quat(scalar_first=True)
    est = je.Trajectory(
        est.t + rng.uniform(-0.003, 0.003, n),
        est.p + rng.normal(0, 0.05, (n, 3)),
        quat_multiply_np(est.q, dq),
        "est",
    )
    return est, gt, tr


@pytest.fixture(scope="module")
def tum_files(shared_data):
    d = shared_data / TUM
    if not d.is_dir():
        pytest.skip(f"{d} is absent")
    return d / "freiburg1_xyz-rgbdslam.txt", d / "freiburg1_xyz-groundtruth.txt"


@pytest.fixture(scope="module")
def synthetic_files(tmp_path_factory):
    est, gt, tr = _synthetic_pair()
    d = tmp_path_factory.mktemp("synth")
    return je.write_tum(d / "est.txt", est), je.write_tum(d / "gt.txt", gt), tr


_CACHE: dict = {}


def _both(est_path, gt_path):
    """(ours est, ours gt), (evo est, evo gt) associated with the same defaults (cached: evo's
    per-pose Python objects are the slow part of these tests)."""
    key = (str(est_path), str(gt_path))
    if key not in _CACHE:
        est, gt = je.read_tum(est_path), je.read_tum(gt_path)
        ref_e = file_interface.read_tum_trajectory_file(str(gt_path))
        est_e = file_interface.read_tum_trajectory_file(str(est_path))
        ref_e, est_e = sync.associate_trajectories(ref_e, est_e, max_diff=0.01)
        est_m, gt_m = je.associate(est, gt)
        np.testing.assert_array_equal(est_m.t, est_e.timestamps)
        np.testing.assert_array_equal(gt_m.t, ref_e.timestamps)
        _CACHE[key] = (est_m, gt_m), (est_e, ref_e), {}
    return _CACHE[key]


def _aligned(est_path, gt_path, method):
    (est, gt), (est_e, ref_e), aligned = _both(est_path, gt_path)
    if method not in aligned:
        aligned[method] = (je.align(est, gt, method)[0], _evo_align(est_e, ref_e, method))
    return gt, ref_e, aligned[method]


# ----------------------------------------------------------------------------- vs evo
@pytest.mark.parametrize(
    "source,method",
    [("tum", m) for m in ("none", "se3", "sim3", "scale", "origin")]
    + [("synthetic", "se3"), ("synthetic", "sim3")],
)
def test_ape_equals_evo(source, method, request):
    files = request.getfixturevalue("tum_files" if source == "tum" else "synthetic_files")
    gt, ref_e, (est_a, est_ea) = _aligned(files[0], files[1], method)
    ref, err = _evo_ape(ref_e, est_ea, metrics.PoseRelation.translation_part)
    ours = je.ate(est_a, gt)
    _close_stats(ours.stats, ref)
    np.testing.assert_allclose(ours.values, err, rtol=RTOL, atol=1e-12)
    ref, err = _evo_ape(ref_e, est_ea, metrics.PoseRelation.rotation_angle_deg)
    ours = je.ape_rotation(est_a, gt)
    _close_stats(ours.stats, ref, atol=1e-10)  # 'origin': the first error is ~1e-15 deg
    np.testing.assert_allclose(ours.values, err, rtol=RTOL, atol=1e-10)


@pytest.mark.parametrize(
    "source,delta,unit,all_pairs,method",
    [
        ("tum", 1, "f", False, "se3"),
        ("tum", 1, "f", False, "sim3"),
        ("tum", 10, "f", True, "se3"),
        ("tum", 0.1, "m", False, "se3"),
        ("tum", 0.5, "m", True, "sim3"),
        ("tum", 2.0, "m", False, "sim3"),
        ("synthetic", 1, "f", False, "se3"),
        ("synthetic", 5.0, "m", True, "sim3"),
    ],
)
def test_rpe_equals_evo(source, delta, unit, all_pairs, method, request):
    files = request.getfixturevalue("tum_files" if source == "tum" else "synthetic_files")
    gt, ref_e, (est_a, est_ea) = _aligned(files[0], files[1], method)
    ev_unit = metrics.Unit.frames if unit == "f" else metrics.Unit.meters
    ours = je.rpe(est_a, gt, delta, unit, all_pairs=all_pairs)
    for series, rel in (
        (ours.trans, metrics.PoseRelation.translation_part),
        (ours.rot, metrics.PoseRelation.rotation_angle_deg),
    ):
        ref, err = _evo_rpe(ref_e, est_ea, rel, delta, ev_unit, all_pairs)
        assert series.values.shape == err.shape
        _close_stats(series.stats, ref)
        np.testing.assert_allclose(series.values, err, rtol=1e-8, atol=1e-12)


def test_rpe_seconds_is_the_metre_rule_on_time(synthetic_files):
    """evo has no time-based delta; ours applies evo's path rule to the elapsed time. Check it
    with evo's own pair filter on a path whose length *is* the time."""
    from evo.core import filters

    est = je.read_tum(synthetic_files[0])
    fake = [np.eye(4) for _ in range(len(est))]
    for m, tk in zip(fake, est.t - est.t[0], strict=True):
        m[0, 3] = tk
    for all_pairs in (False, True):
        ref = filters.filter_pairs_by_path(fake, 1.5, 0.15, all_pairs=all_pairs)
        ours = je.rpe_pairs(est, 1.5, "s", all_pairs=all_pairs)
        assert [tuple(p) for p in ours.tolist()] == ref


def test_association_equals_evo_with_offset_and_interpolation(tum_files):
    est, gt = je.read_tum(tum_files[0]), je.read_tum(tum_files[1])
    ref_e = file_interface.read_tum_trajectory_file(str(tum_files[1]))
    est_e = file_interface.read_tum_trajectory_file(str(tum_files[0]))
    from evo.core.sync_method import SyncMethod

    for max_diff, offset in ((0.01, 0.0), (0.02, 0.013), (0.005, -0.2)):
        r, e = sync.associate_trajectories(ref_e, est_e, max_diff=max_diff, offset_2=offset)
        em, gm = je.associate(est, gt, max_diff, offset)
        np.testing.assert_array_equal(em.t, e.timestamps)
        np.testing.assert_array_equal(gm.t, r.timestamps)
        np.testing.assert_array_equal(gm.p, r.positions_xyz)
    r, e = sync.associate_trajectories(
        ref_e, est_e, max_diff=0.01, sync_method=SyncMethod.interpolation
    )
    em, gm = je.associate(est, gt, method="interpolate")
    np.testing.assert_array_equal(em.t, e.timestamps)
    np.testing.assert_allclose(gm.t, r.timestamps, rtol=0, atol=0)
    np.testing.assert_allclose(gm.p, r.positions_xyz, rtol=0, atol=1e-12)
    q_e = r.orientations_quat_wxyz / np.linalg.norm(r.orientations_quat_wxyz, axis=1)[:, None]
    np.testing.assert_allclose(np.abs(np.sum(gm.q * q_e, 1)), 1.0, atol=1e-12)


def test_association_of_unsorted_stamps_equals_evo():
    est, gt, _ = _synthetic_pair(200)
    perm = np.random.default_rng(1).permutation(len(gt))
    gt_u = gt.subset(perm)
    est_s = est.subset(slice(0, 150))
    t_ref = evo_traj.PoseTrajectory3D(gt_u.p, gt_u.q, gt_u.t)
    t_est = evo_traj.PoseTrajectory3D(est_s.p, est_s.q, est_s.t)
    r, e = sync.associate_trajectories(t_ref, t_est, max_diff=0.004)
    em, gm = je.associate(est_s, gt_u, max_diff=0.004)
    np.testing.assert_array_equal(em.t, e.timestamps)
    np.testing.assert_array_equal(gm.t, r.timestamps)


def test_no_overlap_raises_clear_error():
    est, gt, _ = _synthetic_pair(50)
    late = je.Trajectory(est.t + 1000.0, est.p, est.q, "est.txt")
    with pytest.raises(je.EvalError, match="no matching time stamps between est.txt"):
        je.associate(late, gt)


def test_evaluate_recovers_the_known_transform(synthetic_files):
    est, gt = je.read_tum(synthetic_files[0]), je.read_tum(synthetic_files[1])
    tr = synthetic_files[2]
    s = je.evaluate(est, gt, align="sim3")
    assert s["matches"] > 0.9 * len(est)
    assert s["align"]["scale"] == pytest.approx(tr.s, rel=2e-3)
    np.testing.assert_allclose(s["align"]["rotation"], tr.R, atol=2e-3)
    # noise 0.05 m per axis and the ground truth's motion over the +-3 ms stamp jitter
    assert 0.05 * np.sqrt(3) * 0.9 < s["ate_m"]["rmse"] < 0.05 * np.sqrt(3) * 1.3
    # attitude noise 0.01 rad per axis: E|angle| = 0.01 * sqrt(8 / pi)
    assert s["ape_rot_deg"]["mean"] == pytest.approx(np.degrees(0.01 * np.sqrt(8 / np.pi)), rel=0.1)
    json.dumps(s)  # JSON-ready


# ----------------------------------------------------------------------------- I/O
def test_tum_round_trip_and_evo_reads_our_file(tmp_path):
    est, _, _ = _synthetic_pair(100)
    path = je.write_tum(tmp_path / "a.txt", est, header="written by jvslam\nsecond line")
    back = je.read_tum(path)
    np.testing.assert_array_equal(back.t, est.t)
    np.testing.assert_array_equal(back.p, est.p)
    np.testing.assert_array_equal(back.q, est.q)
    ev = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_array_equal(ev.timestamps, est.t)
    np.testing.assert_array_equal(ev.orientations_quat_wxyz, est.q)  # w first after evo's roll
    # and ours reads evo's writer
    file_interface.write_tum_trajectory_file(str(tmp_path / "b.txt"), ev)
    b = je.read_tum(tmp_path / "b.txt")
    np.testing.assert_allclose(b.q, est.q, rtol=0, atol=1e-15)


def test_tum_file_order_is_xyzw(tmp_path):
    f = tmp_path / "one.txt"
    # 90 deg about z: x y z w = 0 0 sin45 cos45
    f.write_text("# t tx ty tz qx qy qz qw\n1.5 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n")
    tr = je.read_tum(f)
    np.testing.assert_allclose(tr.q[0], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    np.testing.assert_allclose(tr.rotmats[0] @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_euroc_round_trip_and_evo(tmp_path):
    est, _, _ = _synthetic_pair(100)
    est = je.Trajectory(1403636579.0 + (est.t - est.t[0]), est.p, est.q)
    d = tmp_path / "state_groundtruth_estimate0"
    path = je.write_euroc(d / "data.csv", est)
    back = je.read_euroc(path)
    ev = file_interface.read_euroc_csv_trajectory(str(path))
    np.testing.assert_array_equal(back.t, ev.timestamps)
    np.testing.assert_array_equal(back.p, ev.positions_xyz)
    np.testing.assert_allclose(back.q, ev.orientations_quat_wxyz, rtol=0, atol=1e-16)
    np.testing.assert_allclose(back.t, est.t, rtol=0, atol=1e-6)  # ns stamps, float64 seconds
    np.testing.assert_array_equal(back.p, est.p)
    assert je.detect_format(path) == "euroc" and back.name.endswith("data.csv")
    # the real layout: 17 columns with velocity and biases
    rows = ["#timestamp, p_RS_R_x [m], ..."]
    rows += [
        f"{1403636579758555392 + 5000000 * i}," + ",".join(["0.5"] * 3) + ",1,0,0,0" + ",0.1" * 9
        for i in range(3)
    ]
    (tmp_path / "real.csv").write_text("\n".join(rows) + "\n")
    r = je.read_trajectory(tmp_path / "real.csv")
    np.testing.assert_allclose(np.diff(r.t), 0.005, atol=1e-6)


@pytest.mark.parametrize(
    "text,msg",
    [
        ("1 2 3 4 5\n", r"bad.txt:1: expected 8 values"),
        ("# c\n\n1 2 3 4 0 0 0 1\n1 2 x 4 0 0 0 1\n", r"bad.txt:4: not a number: 'x'"),
        ("1 2 3 4 0 0 0 0\n", r"bad.txt:1: zero quaternion"),
        ("1 2 3 nan 0 0 0 1\n", r"bad.txt:1: non-finite"),
        ("# only a comment\n", r"bad.txt: no poses"),
    ],
)
def test_bad_tum_lines_name_file_and_line(tmp_path, text, msg):
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(je.EvalError, match=msg):
        je.read_tum(f)


def test_missing_file(tmp_path):
    with pytest.raises(je.EvalError, match="no such file"):
        je.read_trajectory(tmp_path / "nope.txt")


# ----------------------------------------------------------------------------- alignment
def test_umeyama_recovers_a_known_sim3_exactly():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 3)) * [5, 3, 1]
    R = Rotation.from_rotvec([0.4, -1.1, 2.5]).as_matrix()
    t, s = np.array([1.0, -2.0, 0.5]), 0.37
    y = s * x @ R.T + t
    R_hat, t_hat, s_hat = je.align_umeyama(x, y, with_scale=True)
    np.testing.assert_allclose(R_hat, R, atol=1e-13)
    np.testing.assert_allclose(t_hat, t, atol=1e-13)
    assert s_hat == pytest.approx(s, rel=1e-13)
    R_hat, t_hat, s_hat = je.align_umeyama(x, x @ R.T + t)
    np.testing.assert_allclose(R_hat, R, atol=1e-13)
    assert s_hat == 1.0
    # a reflection is never returned
    assert np.linalg.det(je.align_umeyama(x, x * [1, 1, -1])[0]) == pytest.approx(1.0)


def test_umeyama_degenerate_raises():
    x = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(je.EvalError, match="degenerate"):
        je.align_umeyama(x, x + 1.0)
    with pytest.raises(je.EvalError, match="at least 3"):
        je.align_umeyama(x[:2], x[:2])


def test_sim3_alignment_makes_a_scaled_copy_exact():
    _, gt, tr = _synthetic_pair(300)
    inv = je.Sim3(tr.R.T, -tr.R.T @ tr.t / tr.s, 1.0 / tr.s)
    est = inv.apply(gt)
    s = je.evaluate(est, gt, align="sim3")
    assert s["ate_m"]["max"] < 1e-10 and s["ape_rot_deg"]["max"] < 1e-6
    assert s["rpe"]["trans_m"]["max"] < 1e-10
    assert je.evaluate(est, gt, align="se3")["ate_m"]["rmse"] > 1.0


# ----------------------------------------------------------------------------- interpolation
def test_interpolation_equals_scipy_slerp_and_linear():
    est, gt, _ = _synthetic_pair(200)
    tq = np.sort(np.random.default_rng(2).uniform(gt.t[0], gt.t[-1], 500))
    tq[:3] = gt.t[[0, 5, -1]]  # exact sample times too
    out = je.interpolate(gt, tq)
    ref = Slerp(gt.t, Rotation.from_quat(gt.q, scalar_first=True))(tq)
    dq = quat_multiply_np(out.q * [1, -1, -1, -1], ref.as_quat(scalar_first=True))
    assert np.degrees(2 * np.arcsin(np.linalg.norm(dq[:, 1:], axis=1))).max() < 1e-9
    for k in range(3):
        np.testing.assert_allclose(out.p[:, k], np.interp(tq, gt.t, gt.p[:, k]), atol=1e-12)
    # held outside the range (evo), or extended
    out = je.interpolate(gt, [gt.t[0] - 1.0, gt.t[-1] + 1.0])
    np.testing.assert_array_equal(out.p, gt.p[[0, -1]])
    ext = je.interpolate(gt, [gt.t[-1] + 0.05], extrapolate=True)
    np.testing.assert_allclose(ext.p[0], 2 * gt.p[-1] - gt.p[-2], atol=1e-12)


def test_interpolation_equals_evo():
    _, gt, _ = _synthetic_pair(200)
    tq = np.linspace(gt.t[0] - 0.1, gt.t[-1] + 0.1, 333)
    ref = evo_traj.PoseTrajectory3D(gt.p, gt.q, gt.t).interpolate(tq)
    out = je.interpolate(gt, tq)
    np.testing.assert_allclose(out.p, ref.positions_xyz, atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(out.q * ref.orientations_quat_wxyz, 1)), 1, atol=1e-13)


def test_slerp_takes_the_short_way():
    q0 = np.array([1.0, 0, 0, 0])
    q1 = -Rotation.from_rotvec([0, 0, 0.2]).as_quat(scalar_first=True)  # same rotation, -q
    mid = je.slerp(q0, q1, 0.5)
    assert np.degrees(2 * np.arccos(abs(mid[0]))) == pytest.approx(np.degrees(0.1), rel=1e-12)


# ----------------------------------------------------------------------------- attitude
def test_attitude_error_per_axis_and_wrap():
    n = 50
    rpy_gt = np.stack([np.full(n, 0.1), np.full(n, -0.2), np.linspace(-3.1, 3.1, n)], 1)
    rpy_est = rpy_gt + [0.01, -0.02, 0.05]
    q = lambda rpy: Rotation.from_euler("ZYX", rpy[:, ::-1]).as_quat(scalar_first=True)  # noqa: E731
    t = np.arange(n, dtype=float)
    gt = je.Trajectory(t, np.zeros((n, 3)), q(rpy_gt))
    est = je.Trajectory(t, np.zeros((n, 3)), q(rpy_est))
    a = je.attitude_error(est, gt)
    # yaw error 0.05 rad everywhere, also where yaw_est wraps past +180 deg
    np.testing.assert_allclose(a.rpy_deg, np.degrees([[0.01, -0.02, 0.05]] * n), atol=1e-10)
    np.testing.assert_allclose(
        a.angle_deg,
        Rotation.from_quat(est.q, scalar_first=True)
        .inv()
        .__mul__(Rotation.from_quat(gt.q, scalar_first=True))
        .magnitude()
        * 180
        / np.pi,
        atol=1e-10,
    )
    np.testing.assert_allclose(
        je.quat_to_euler_zyx(gt.q)[:, ::-1],
        Rotation.from_quat(gt.q, scalar_first=True).as_euler("ZYX"),
        atol=1e-12,
    )
    w = je.wrap_deg(np.array([180.0, -180.0, 190.0, -190.0, 540.0, 0.0]))
    np.testing.assert_allclose(w, [180.0, 180.0, -170.0, 170.0, 180.0, 0.0])


# ----------------------------------------------------------------------------- NEES / NIS
def test_nees_of_samples_from_the_covariance_is_chi2():
    rng = np.random.default_rng(4)
    n, k = 4000, 6
    A = rng.normal(size=(n, k, k))
    P = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(k)
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(P), rng.normal(size=(n, k)))
    v = je.nees(e, P)
    ref = np.einsum("ni,ni->n", e, np.linalg.solve(P, e[:, :, None])[:, :, 0])
    np.testing.assert_allclose(v, ref, rtol=1e-9)
    summ = je.nees_summary(v, k)
    assert abs(summ["fraction_inside"] - 0.95) < 0.015  # binomial sd 0.0034
    assert summ["mean_band"][0] < summ["mean"] < summ["mean_band"][1]
    lo, hi = je.nees_band(k)
    from scipy.stats import chi2

    assert (lo, hi) == pytest.approx((chi2.ppf(0.025, k), chi2.ppf(0.975, k)))
    lo10, hi10 = je.nees_band(k, n_runs=10)
    assert lo < lo10 < k < hi10 < hi
    # an over-confident filter (covariance 4x too small) falls out of the band
    assert je.nees_summary(je.nees(e, P / 4), k)["fraction_inside"] < 0.5


def test_nis_with_mask_equals_the_reduced_problem():
    rng = np.random.default_rng(5)
    n, m = 300, 4
    A = rng.normal(size=(n, m, m))
    S = A @ np.swapaxes(A, 1, 2) + np.eye(m)
    r = rng.normal(size=(n, m))
    mask = rng.uniform(size=(n, m)) < 0.6
    r_bad = np.where(mask, r, np.nan)  # NaN in masked slots must not leak
    v = je.nis(r_bad, S, mask)
    for i in range(n):
        idx = np.flatnonzero(mask[i])
        if idx.size == 0:
            assert np.isnan(v[i])
            continue
        Si = S[i][np.ix_(idx, idx)]
        assert v[i] == pytest.approx(r[i, idx] @ np.linalg.solve(Si, r[i, idx]), rel=1e-10)
    lo, hi = je.nees_band(je.nees_dof(m, mask))
    assert lo.shape == (n,) and np.isnan(lo[~mask.any(1)]).all()


def test_nees_not_positive_definite_names_the_step():
    P = np.stack([np.eye(2), np.diag([1.0, -1.0])])
    with pytest.raises(je.EvalError, match="step 1"):
        je.nees(np.ones((2, 2)), P)


# ----------------------------------------------------------------------------- CLI
def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "jvslam", "eval", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_json_equals_api_and_plots(tum_files, tmp_path):
    from jvslam.cli import main

    est, gt = tum_files
    api = je.evaluate(je.read_tum(est), je.read_tum(gt), align="sim3", rpe_delta=0.1, rpe_unit="m")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(
            [
                "eval",
                str(est),
                str(gt),
                "--align",
                "sim3",
                "--rpe-delta",
                "0.1",
                "--rpe-unit",
                "m",
                "--json",
                "--plot",
                str(tmp_path / "plots"),
            ]
        )
    assert rc == 0
    out = json.loads(buf.getvalue())
    for key in ("ate_m", "ape_rot_deg"):
        assert out[key] == api[key]
    assert out["rpe"]["trans_m"] == api["rpe"]["trans_m"] and out["matches"] == api["matches"]
    assert len(out["plots"]) == 3 and all(
        (tmp_path / "plots" / p).is_file() for p in ("trajectory.png", "ape.png", "rpe.png")
    )


def test_cli_table_and_errors(tum_files, tmp_path, capsys):
    from jvslam.cli import main

    est, gt = tum_files

    def cli(*args):
        rc = main(["eval", *map(str, args)])
        out, err = capsys.readouterr()
        return rc, out, err

    rc, out, err = cli(est, gt)
    assert rc == 0, err
    assert "ATE" in out and "RPE" in out and "rmse" in out
    # a missing file: one line, exit 2, no traceback (as a user would run it)
    r = _cli(tmp_path / "missing.txt", gt)
    assert r.returncode == 2 and "missing.txt: no such file" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3 4 0 0 0 1\n1 2 3\n")
    rc, _, err = cli(bad, gt)
    assert rc == 2 and "bad.txt:2:" in err
    shifted = tmp_path / "shifted.txt"
    tr = je.read_tum(est)
    je.write_tum(shifted, je.Trajectory(tr.t + 500.0, tr.p, tr.q))
    rc, _, err = cli(shifted, gt)
    assert rc == 2 and "no matching time stamps" in err
    few = tmp_path / "few.txt"
    je.write_tum(few, tr.subset(slice(0, 2)))
    rc, _, err = cli(few, gt)
    assert rc == 2 and "at least 3" in err
    rc, _, err = cli(est, gt, "--rpe-delta", "1.5")
    assert rc == 2 and "integer" in err


# ----------------------------------------------------------------------------- demo defect
def test_demo_ground_truth_attitude_is_interpolated_not_next_sample():
    """Regression: the demo took the attitude of the *next* ground-truth sample (up to one
    sample period late); it must be the slerp between the neighbours, like the position."""
    from jvslam.cli._demo_cmd import _interp_gt

    class Stream:  # the two fields the demo reads from ds.streams["gt_pose"]
        def __init__(self, t_ns, p, q):
            self.t_ns, self._d = t_ns, {"p_ned": p, "q_ned_from_body": q}

        def __getitem__(self, k):
            return self._d[k]

        def __len__(self):
            return len(self.t_ns)

    t0_ns = 1_700_000_000_000_000_000
    t_ns = t0_ns + np.arange(0, 1_000_000_000, 5_000_000)  # 200 Hz
    yaw = np.linspace(0.0, 2.0, t_ns.size)  # 2 rad/s
    q = Rotation.from_euler("z", yaw[:, None]).as_quat(scalar_first=True)
    p = np.stack([yaw, -yaw, 0 * yaw], 1)
    t = np.array([0.0025, 0.5011, 0.9874])  # between samples (s after t0_ns)
    gt = _interp_gt(Stream(t_ns, p, q), t0_ns, t)
    yaw_true = np.interp(t, (t_ns - t0_ns) * 1e-9, yaw)
    np.testing.assert_allclose(je.quat_to_euler_zyx(gt.q)[:, 2], yaw_true, atol=1e-12)
    np.testing.assert_allclose(gt.p[:, 0], yaw_true, atol=1e-12)
