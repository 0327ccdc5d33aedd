"""EKF-SLAM building blocks: block Jacobians vs finite differences, block products vs the dense
H, stacked telemetry = sequential on a linear model, the +-180 deg attitude wrap, the depth
prior, the configuration file and the camera calibration from the simulator truth."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam.filters import (
    INS_LAYOUT,
    AttitudeUpdater,
    CameraCalibration,
    Gaussian,
    GpsPositionUpdater,
    GpsVelocityUpdater,
    InsInputs,
    InsNoise,
    SlamConfig,
    apply_robot_updates,
    ekf_update,
    slam_layout,
    visual_block_products,
)
from jvslam.filters._ins import apply_robot_updates_stacked
from jvslam.filters._slam import (
    _POSE,
    _depth_prior,
    _fej_points,
    _init_landmark,
    _predict_all,
    _project_slot,
    _Static,
    pose_indices,
)
from jvslam.models import euler_to_quat, idp_to_euclidean, quat_to_euler


def _calib() -> CameraCalibration:
    return CameraCalibration(
        640, 480, 522.4, 521.7, 323.8, 236.1, "radtan", (-0.112, 0.031, 0.0007, -0.0004, -0.003)
    )


def _geo(calib: CameraCalibration) -> _Static:
    # a forward camera pitched 10 deg down
    c, s = np.cos(np.radians(10)), np.sin(np.radians(10))
    R_body_from_camfwd = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    Ry = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])  # pitch down
    R_cam_from_body = (Ry @ R_body_from_camfwd).T
    return _Static(
        calib.camera(), jnp.asarray(R_cam_from_body), jnp.asarray([0.12, 0.01, 0.04])
    )


def _pose() -> jnp.ndarray:
    q = euler_to_quat(jnp.asarray([0.05, -0.03, 0.7]))
    return jnp.concatenate([jnp.asarray([10.0, -5.0, -60.0]), q])


def _fd_jacobian(f, x, eps=1e-6):
    """Central differences, all columns in one jitted vmap."""
    E = eps * jnp.eye(x.shape[0], dtype=x.dtype)
    g = jax.jit(jax.vmap(lambda e: (f(x + e) - f(x - e)) / (2 * eps)))
    return jnp.moveaxis(g(E), 0, -1)


def test_per_block_jacobians_match_finite_differences():
    geo = _geo(_calib())
    pose = _pose()
    # inverse depth landmarks ahead of the camera, and one Euclidean
    uv = jnp.asarray([[150.0, 300.0], [320.0, 240.0], [480.0, 350.0]])
    lms = jnp.stack([_init_landmark(pose, q, r, geo) for q, r in zip(uv, [0.02, 0.005, 0.05], strict=True)])
    lms = lms.at[:, 3:5].add(0.01).at[:, 0:3].add(jnp.asarray([-1.0, 0.5, 0.3]))
    p_e = lms[0, 0:3] + 30.0 * jnp.asarray([np.cos(0.7), np.sin(0.7), 0.3])
    lms = jnp.concatenate([lms, jnp.concatenate([p_e, jnp.zeros(3)])[None]], 0)
    euclid = jnp.asarray([False, False, False, True])
    x = jnp.zeros(INS_LAYOUT.robot_dim).at[_POSE].set(pose)
    _, valid, _, J_r, J_l = jax.jit(lambda x_, l_: _predict_all(x_, l_, euclid, geo, 6.0))(x, lms)
    assert bool(jnp.all(valid))
    for k in range(lms.shape[0]):
        f_r = lambda pp, k=k: _project_slot(pp, lms[k], euclid[k], geo, 6.0)[0]  # noqa: E731
        f_l = lambda ll, k=k: _project_slot(pose, ll, euclid[k], geo, 6.0)[0]  # noqa: E731
        np.testing.assert_allclose(J_r[k], _fd_jacobian(f_r, pose), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(J_l[k], _fd_jacobian(f_l, lms[k]), rtol=1e-5, atol=1e-4)
    # the Euclidean slot's unused states have zero Jacobian columns
    np.testing.assert_array_equal(np.asarray(J_l[3, :, 3:]), 0.0)
    # the initialisation Jacobians too (anchor = camera, direction from the pixel)
    q0, r0 = uv[1], jnp.asarray(0.01)
    G_r = jax.jacfwd(lambda pp: _init_landmark(pp, q0, r0, geo))(pose)
    fd = _fd_jacobian(lambda pp: _init_landmark(pp, q0, r0, geo), pose)
    np.testing.assert_allclose(G_r, fd, rtol=1e-5, atol=1e-6)
    # a new landmark projects back to its pixel, at every inverse depth incl. infinity
    for rho in (0.0, 0.01, 0.1):
        lm = _init_landmark(pose, q0, jnp.asarray(rho), geo)
        back, ok = _project_slot(pose, lm, False, geo, 0.0)[0], True
        np.testing.assert_allclose(back, q0, atol=1e-6)
        assert ok


def test_mount_and_focal_blocks_match_finite_differences_and_opencv():
    """The camera vector with the mount correction d, the log focal scale s and the k1
    correction dk ([p, q, d, s, dk]): zero corrections give the plain pose's pixels; (d, s, dk)
    equals projecting with the rotated mount R_cb Exp(d), fx, fy times exp(s) and k1 + dk
    through OpenCV; the Jacobian columns match central differences; the landmark
    initialisation Jacobian covers the corrections too."""
    import cv2

    geo = _geo(_calib())
    pose = _pose()
    d = jnp.asarray([0.004, -0.007, 0.002])  # ~0.5 deg
    uv = jnp.asarray([[150.0, 300.0], [320.0, 240.0], [480.0, 350.0]])
    lms = jnp.stack([_init_landmark(pose, q, 0.01, geo) for q in uv])
    euclid = jnp.asarray([False, False, False])
    assert pose_indices(slam_layout(SlamConfig(map_capacity=4))).shape == (11,)  # default
    layout = slam_layout(SlamConfig(map_capacity=4, k1_error_state=True))
    pidx = pose_indices(layout)
    assert pidx.shape == (12,)
    x = jnp.zeros(layout.robot_dim).at[_POSE].set(pose)
    pred = jax.jit(lambda x_: _predict_all(x_, lms, euclid, geo, 6.0, pidx))
    uv0, _, _, _, _ = pred(x)
    np.testing.assert_allclose(uv0, uv, atol=1e-6)  # d = 0: back to the pixels
    f_scale = 1.02
    dk = 0.01
    x_d = x.at[pidx[7:10]].set(d).at[pidx[10]].set(np.log(f_scale)).at[pidx[11]].set(dk)
    uv_d, valid, _, J_r, _ = pred(x_d)
    assert bool(jnp.all(valid)) and J_r.shape == (3, 2, 12)
    # OpenCV with the rotated mount: R_cam_from_ned = R_cb Exp(d) R_body_from_ned
    from jvslam.models import quat_to_rotmat
    from jvslam.models._rotation import quat_exp

    R_cb = np.asarray(geo.R_cam_from_body) @ np.asarray(quat_to_rotmat(quat_exp(d)))
    R_nb = np.asarray(quat_to_rotmat(pose[3:7]))
    p_cam = np.asarray(pose[0:3]) + R_nb @ np.asarray(geo.p_cam_in_body)
    R_cn = R_cb @ R_nb.T
    c = _calib()
    K = np.array([[c.fx * f_scale, 0, c.cx], [0, c.fy * f_scale, c.cy], [0, 0, 1.0]])
    pts = np.stack([np.asarray(idp_to_euclidean(lm)) for lm in lms])
    rvec, _ = cv2.Rodrigues(R_cn)
    tvec = -R_cn @ p_cam
    dist = np.asarray(c.distortion, float).copy()
    dist[0] += dk
    ref, _ = cv2.projectPoints(pts, rvec, tvec, K, dist)
    np.testing.assert_allclose(np.asarray(uv_d), ref[:, 0, :], atol=1e-6)
    pose10 = x_d[pidx]
    for k in range(3):
        f = lambda pp, k=k: _project_slot(pp, lms[k], euclid[k], geo, 6.0)[0]  # noqa: E731
        np.testing.assert_allclose(J_r[k], _fd_jacobian(f, pose10), rtol=1e-5, atol=1e-4)
    g = lambda pp: _init_landmark(pp, uv[1], jnp.asarray(0.01), geo)  # noqa: E731
    np.testing.assert_allclose(jax.jacfwd(g)(pose10), _fd_jacobian(g, pose10), atol=1e-6)


def test_block_products_equal_dense_jacobian():
    cfg = SlamConfig(map_capacity=7, max_search=4, persistent_capacity=8)
    lay = slam_layout(cfg)
    n = lay.dim
    rng = np.random.default_rng(0)
    A = rng.normal(size=(n, n))
    P = jnp.asarray(A @ A.T / n + np.eye(n))
    K = 4
    H_r = jnp.asarray(rng.normal(size=(K, 2, 7)))
    H_l = jnp.asarray(rng.normal(size=(K, 2, 6)))
    slots = jnp.asarray([5, 1, 3, 6])
    lm_idx = lay.landmark_indices(slots)
    H = np.zeros((2 * K, n))
    for k in range(K):
        H[2 * k : 2 * k + 2, _POSE] = H_r[k]
        H[2 * k : 2 * k + 2, np.asarray(lm_idx[k])] = H_l[k]
    HP, HPHt = visual_block_products(P, H_r, H_l, lm_idx)
    np.testing.assert_allclose(HP, H @ np.asarray(P), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(HPHt, H @ np.asarray(P) @ H.T, rtol=1e-12, atol=1e-11)
    # and the factored update from the blocks equals the dense EKF update
    from jvslam.filters import ekf_update_factored

    b = Gaussian(jnp.asarray(rng.normal(size=n)), P)
    r = jnp.asarray(rng.normal(size=2 * K))
    R = 0.5 * jnp.eye(2 * K)
    dense, i_d = ekf_update(b, jnp.asarray(H), r, R)
    blk, i_b = ekf_update_factored(b, HP.T, HPHt, r, R)
    np.testing.assert_allclose(blk.mean, dense.mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(blk.cov, dense.cov, rtol=1e-9, atol=1e-11)
    assert float(i_b.log_likelihood) == pytest.approx(float(i_d.log_likelihood), rel=1e-10)


def _step_inputs(gps, vel, q_att, valid=(True, True, True)):
    k = 4
    return InsInputs(
        jnp.zeros((k, 3)), jnp.zeros((k, 3)), jnp.zeros(k), jnp.zeros(k, bool), jnp.asarray(True),
        jnp.asarray(gps), jnp.asarray(valid[0]), jnp.asarray(0.0),
        jnp.asarray(vel), jnp.asarray(valid[1]),
        jnp.asarray(q_att), jnp.asarray(valid[2]), jnp.asarray(0.0),
        jnp.asarray(0.0), jnp.asarray(False), jnp.asarray(0.0), jnp.asarray(0.0),
    )  # fmt: skip


def _robot_belief(seed=0, yaw=0.3):
    rng = np.random.default_rng(seed)
    r = INS_LAYOUT.robot_dim
    x = np.zeros(r)
    x[0:3] = rng.normal(size=3)
    x[3:7] = np.asarray(euler_to_quat(jnp.asarray([0.02, -0.01, yaw])))
    x[7:10] = rng.normal(size=3)
    A = rng.normal(size=(r, r)) * 0.1
    P = A @ A.T + 0.05 * np.eye(r)
    return Gaussian(jnp.asarray(x), jnp.asarray(P))


def test_stacked_linear_updates_equal_sequential_kalman():
    """GPS position and velocity are linear in the state: one stacked update must equal the
    two sequential ones (the exact Kalman filter), incl. the log-likelihood."""
    b = _robot_belief()
    # no attitude uncertainty: the quaternion normalisation between sequential updates is then
    # a no-op and the model is exactly linear
    b = Gaussian(b.mean, b.cov.at[3:7, :].set(0.0).at[:, 3:7].set(0.0))
    noise = InsNoise()
    ups = (GpsPositionUpdater(), GpsVelocityUpdater())
    inp = _step_inputs([1.0, 2.0, -0.5], [0.3, -0.2, 0.1], [1.0, 0, 0, 0])
    seq, st_s, nis_s, ll_s = jax.jit(
        lambda b_, i_: apply_robot_updates(noise, b_, INS_LAYOUT, ups, i_)
    )(b, inp)
    stk, st_k, nis_k, ll_k = jax.jit(
        lambda b_, i_: apply_robot_updates_stacked(noise, b_, INS_LAYOUT, ups, i_)
    )(b, inp)
    np.testing.assert_array_equal(np.asarray(st_s), 0)
    np.testing.assert_array_equal(np.asarray(st_k), 0)
    np.testing.assert_allclose(stk.mean, seq.mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(stk.cov, seq.cov, rtol=1e-9, atol=1e-12)
    assert float(ll_k) == pytest.approx(float(ll_s), rel=1e-10)
    assert float(nis_k[0]) == pytest.approx(float(nis_s[0]), rel=1e-10)  # first: same prior


def test_yaw_innovation_wraps_at_180_deg():
    """RT-SLAM's UAV failure: a yaw of -179 vs +179 deg was a 358 deg innovation."""
    b = _robot_belief(yaw=np.radians(179.0))
    b = Gaussian(b.mean, b.cov.at[3:7, :].set(0.0).at[:, 3:7].set(0.0))
    b = Gaussian(b.mean, b.cov.at[3:7, 3:7].set(1e-4 * jnp.eye(4)))
    q_meas = euler_to_quat(jnp.asarray([0.02, -0.01, np.radians(-179.0)]))
    inp = _step_inputs(np.zeros(3), np.zeros(3), q_meas, valid=(False, False, True))
    r = AttitudeUpdater().residual(b.mean, inp, INS_LAYOUT)
    assert np.degrees(float(jnp.linalg.norm(r))) == pytest.approx(2.0, abs=0.05)
    for stacked in (False, True):
        f = apply_robot_updates_stacked if stacked else apply_robot_updates
        post, st, nis, _ = jax.jit(
            lambda b_, i_, f=f: f(InsNoise(gate_scale=4.0), b_, INS_LAYOUT, (AttitudeUpdater(),), i_)
        )(b, inp)
        assert int(st[0]) == 0  # not gated: a 2 deg innovation
        yaw = np.degrees(float(quat_to_euler(post.mean[3:7])[2]))
        # moved across the wrap towards -179 (i.e. beyond +179 or below -179), by < 2 deg
        assert abs(yaw) > 179.0 - 1e-6, yaw
        assert np.all(np.isfinite(np.asarray(post.cov)))


def test_ground_plane_depth_prior_brackets_the_ground():
    """Rays below the horizon: the prior interval (2 sigma) contains the inverse distance to
    the flat ground for heights 20..150 m and is much narrower than the single guess from
    60 m up;
    rays above the horizon fall back to the single guess [0, 1/d_min]."""
    calib = _calib()
    geo = _geo(calib)
    cfg = SlamConfig()
    single = SlamConfig(depth_prior="single")
    prior = jax.jit(lambda p_, q_, g_: _depth_prior(p_, q_, g_, geo, cfg))
    prior_s = jax.jit(lambda p_, q_, g_: _depth_prior(p_, q_, g_, geo, single))
    for h in (20.0, 60.0, 150.0):
        pose = _pose().at[2].set(-h)
        ground = jnp.asarray(0.0)
        for v in (300.0, 400.0, 470.0):
            q = jnp.asarray([320.0, v])
            rho0, sig = prior(pose, q, ground)
            ray, _ = geo.camera.unproject(q, check_image=False)
            from jvslam.models import camera_pose_in_ned

            p_cam, R_cn = camera_pose_in_ned(
                pose[0:3], pose[3:7], geo.R_cam_from_body, geo.p_cam_in_body
            )
            m = np.asarray(R_cn.T @ ray)
            if m[2] <= 0.02:
                continue
            d = (0.0 - float(p_cam[2])) / m[2]  # distance along the ray to z = 0
            assert abs(1.0 / d - float(rho0)) <= 2.0 * float(sig) + 1e-9, (h, v)
            rho_s, sig_s = prior_s(pose, q, ground)
            if h >= 60.0:  # well above the terrain's +-2 sigma
                assert float(sig) < 0.5 * float(sig_s)
    # above the horizon
    q_up = jnp.asarray([320.0, 20.0])
    pose = _pose().at[2].set(-60.0).at[3:7].set(euler_to_quat(jnp.asarray([0.0, 0.35, 0.0])))
    rho0, sig = _depth_prior(pose, q_up, jnp.asarray(0.0), geo, cfg)
    assert float(rho0) == pytest.approx(0.5 / cfg.d_min_m)
    assert float(sig) == pytest.approx(0.25 / cfg.d_min_m)


def test_ground_prior_centred_on_the_plane():
    """``ground_prior_centre = "plane"``: the prior's point lies on the plane up to the
    second-order mean shift ``(s / h)^2`` at every height; the interval's midpoint (before
    session 12) puts it at less than half the plane distance 20 m above the plane."""
    from jvslam.models import camera_pose_in_ned

    geo = _geo(_calib())
    s = SlamConfig().ground_sigma_m
    cfgs = {c: SlamConfig(ground_prior_centre=c) for c in ("interval", "plane")}
    for h in (20.0, 60.0, 150.0):
        pose = _pose().at[2].set(-h)
        q = jnp.asarray([320.0, 470.0])
        ray, _ = geo.camera.unproject(q, check_image=False)
        p_cam, R_cn = camera_pose_in_ned(pose[0:3], pose[3:7], geo.R_cam_from_body, geo.p_cam_in_body)
        m = np.asarray(R_cn.T @ ray)
        d_plane = -float(p_cam[2]) / m[2]
        hc = -float(p_cam[2])
        rho_i, sig_i = _depth_prior(pose, q, jnp.asarray(0.0), geo, cfgs["interval"])
        rho_p, sig_p = _depth_prior(pose, q, jnp.asarray(0.0), geo, cfgs["plane"])
        assert float(sig_p) == pytest.approx(float(sig_i))
        assert abs(1.0 / float(rho_p) / d_plane - 1.0 / (1.0 + (s / hc) ** 2)) < 1e-9
        if h == 20.0:
            assert 1.0 / float(rho_i) < 0.5 * d_plane


def test_first_estimate_jacobians_and_relinearisation():
    """``landmark_jacobian``: the prediction is the current estimate's, the Jacobians are
    central differences at the frozen point; ``"converged"`` freezes Euclidean slots only;
    a frozen point predicting more than ``fej_relinearise_px`` off the current prediction
    (or behind the camera) is replaced by the current estimate."""
    from jvslam.filters._slam import LandmarkSlots

    geo = _geo(_calib())
    pose = _pose()
    uv = jnp.asarray([[150.0, 300.0], [320.0, 240.0], [480.0, 350.0]])
    cur = jnp.stack([_init_landmark(pose, q, r, geo) for q, r in zip(uv, [0.02, 0.005, 0.05], strict=True)])
    p_e = cur[1, 0:3] + 40.0 * jnp.asarray([np.cos(0.7), np.sin(0.7), 0.3])
    cur = jnp.concatenate([cur, jnp.concatenate([p_e, jnp.zeros(3)])[None]], 0)
    euclid = jnp.asarray([False, False, False, True])
    # frozen points: slot 0 a depth 2x off on the same ray (same pixel from this pose),
    # slot 1 a small shift (< 5 px), slot 2 a large angular shift (> 5 px), slot 3 a point
    # 0.1 m off (~1-2 px at 40 m)
    lin = cur.at[0, 5].mul(2.0).at[1, 3].add(0.004).at[2, 3].add(0.05).at[3, 0:3].add(0.1)
    x = jnp.zeros(INS_LAYOUT.robot_dim).at[_POSE].set(pose)
    L = cur.shape[0]
    slots = LandmarkSlots(
        jnp.ones((L,), bool), euclid, jnp.arange(L), jnp.full((L,), -1), None, None,
        jnp.zeros((L,), jnp.int32), jnp.zeros((L,), jnp.int32), jnp.zeros((L,), jnp.int32), lin,
    )
    cfg = SlamConfig(landmark_jacobian="first")
    lms_lin, relin = _fej_points(cfg, x, cur, slots, geo, 6.0, _POSE)
    np.testing.assert_array_equal(np.asarray(relin), [False, False, True, False])
    np.testing.assert_array_equal(np.asarray(lms_lin[2]), np.asarray(cur[2]))
    np.testing.assert_array_equal(np.asarray(lms_lin)[[0, 1, 3]], np.asarray(lin)[[0, 1, 3]])
    uv_p, valid, _, J_r, J_l = _predict_all(x, cur, euclid, geo, 6.0, _POSE, lms_lin)
    uv_c, _, _, J_rc, _ = _predict_all(x, cur, euclid, geo, 6.0, _POSE)
    np.testing.assert_allclose(uv_p, uv_c, atol=1e-9)  # prediction: the current estimate
    assert bool(jnp.all(valid))
    for k in range(L):
        f_r = lambda pp, k=k: _project_slot(pp, lms_lin[k], euclid[k], geo, 6.0)[0]  # noqa: E731
        f_l = lambda ll, k=k: _project_slot(pose, ll, euclid[k], geo, 6.0)[0]  # noqa: E731
        np.testing.assert_allclose(J_r[k], _fd_jacobian(f_r, pose), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(J_l[k], _fd_jacobian(f_l, lms_lin[k]), rtol=1e-5, atol=1e-4)
    # the doubled inverse depth changes the position columns (parallax), not the pixel
    assert float(jnp.max(jnp.abs(J_r[0, :, 0:3] - J_rc[0, :, 0:3]))) > 1e-3
    # "converged": inverse-depth slots at the current estimate, Euclidean ones frozen
    lms_c, relin_c = _fej_points(
        SlamConfig(landmark_jacobian="converged"), x, cur, slots, geo, 6.0, _POSE
    )
    np.testing.assert_array_equal(np.asarray(lms_c[:3]), np.asarray(cur[:3]))
    np.testing.assert_array_equal(np.asarray(lms_c[3]), np.asarray(lin[3]))
    assert not bool(jnp.any(relin_c))
    # no guard: every frozen point is kept; the classic EKF has none
    lms_n, relin_n = _fej_points(
        SlamConfig(landmark_jacobian="first", fej_relinearise_px=0.0), x, cur, slots, geo, 6.0,
        _POSE,
    )
    np.testing.assert_array_equal(np.asarray(lms_n), np.asarray(lin))
    assert not bool(jnp.any(relin_n))
    assert _fej_points(SlamConfig(), x, cur, slots, geo, 6.0, _POSE)[0] is None
    with pytest.raises(ValueError, match="landmark_jacobian"):
        SlamConfig(landmark_jacobian="fej")
    with pytest.raises(ValueError, match="fej_relinearise_px"):
        SlamConfig(fej_relinearise_px=-1.0)


def test_config_toml_round_trip_and_errors(tmp_path):
    cfg = SlamConfig(map_capacity=40, pixel_sigma=0.7, depth_prior="single", use_gps=False)
    p = cfg.to_toml(tmp_path / "slam.toml")
    back = SlamConfig.from_toml(p)
    assert back == cfg
    assert back.to_dict()["map_capacity"] == 40
    (tmp_path / "bad.toml").write_text("[slam]\nmap_capacty = 3\n")
    with pytest.raises(ValueError, match="unknown SLAM config keys"):
        SlamConfig.from_toml(tmp_path / "bad.toml")
    with pytest.raises(ValueError, match="depth_prior"):
        SlamConfig(depth_prior="guess")
    with pytest.raises(ValueError, match="ground_prior_centre"):
        SlamConfig(ground_prior_centre="middle")
    with pytest.raises(ValueError, match="ground_prior_jacobian"):
        SlamConfig(ground_prior_jacobian="all")
    with pytest.raises(ValueError, match="ground_walk_m_per_sqrt_km"):
        SlamConfig(ground_walk_m_per_sqrt_km=float("nan"))
    # sequences given as lists (JSON, numpy) become tuples: the config is a jit cache key
    lst = SlamConfig(map_att_sigma_deg=[0.2, 0.2, 0.3], fc_att_error_sigma_deg=np.ones(3))
    assert lst == SlamConfig(map_att_sigma_deg=(0.2, 0.2, 0.3), fc_att_error_sigma_deg=(1.0,) * 3)
    assert hash(lst) == hash(SlamConfig(map_att_sigma_deg=(0.2, 0.2, 0.3),
                                        fc_att_error_sigma_deg=(1.0, 1.0, 1.0)))


def test_calibration_from_simulator_truth():
    from jvslam.sim import SimConfig, Simulation

    sim = Simulation(SimConfig(duration_s=1.0, seed=2))
    ds = sim.dataset()
    cal = CameraCalibration.from_dataset_truth(ds)
    np.testing.assert_allclose(cal.R_cam_from_body, np.asarray(sim.R_body_from_cam).T)
    np.testing.assert_allclose(cal.p_cam_in_body, np.asarray(sim.p_cam_in_body))
    assert cal.t_offset_cam_to_imu == pytest.approx(sim.cfg.t_offset_cam_to_imu)
    assert (cal.width, cal.height) == (640, 480)
    ci = CameraCalibration.from_camera_info(ds.camera_info["camera"])
    assert ci.fx == pytest.approx(float(ds.camera_info["camera"].K[0, 0]))


def test_relative_reentry_covariance_is_the_linear_map_and_carries_no_absolute_position():
    """Re-entry ``l = p + n``: the covariance equals A P A^T + B C B^T built explicitly, stays
    PSD, and a measurement of ``l - p`` (what the landmark tells about the robot's position
    relative to it) leaves the robot's absolute position untouched."""
    from jvslam.filters._slam import reentry_covariance

    rng = np.random.default_rng(3)
    r, L = 23, 3
    n = r + 6 * L
    A0 = rng.standard_normal((n, n))
    P = A0 @ A0.T / n + 0.1 * np.eye(n)
    re_slots = [1, 2]
    idx = np.array([[r + 6 * k + j for j in range(6)] for k in re_slots])
    P[idx.reshape(-1), :] = 0.0
    P[:, idx.reshape(-1)] = 0.0
    C = []
    for _ in re_slots:
        a = rng.standard_normal((3, 3))
        C.append(a @ a.T + 0.5 * np.eye(3))
    blk = np.zeros((2, 6, 6))
    blk[:, :3, :3] = np.stack(C)
    p_idx = np.arange(3)
    with jax.enable_x64(True):
        got = np.asarray(
            reentry_covariance(jnp.asarray(P), jnp.asarray(idx), jnp.asarray(p_idx),
                               jnp.asarray(blk), True)
        )
        ind = np.asarray(
            reentry_covariance(jnp.asarray(P), jnp.asarray(idx), jnp.asarray(p_idx),
                               jnp.asarray(blk), False)
        )
    # explicit: x_new = A x_old + B [n_1; n_2]
    A = np.eye(n)
    B = np.zeros((n, 6))
    for k, li in enumerate(idx):
        A[li[:3], :] = 0.0
        A[np.ix_(li[:3], p_idx)] = np.eye(3)
        B[np.ix_(li[:3], np.arange(3 * k, 3 * k + 3))] = np.eye(3)
    Cn = np.zeros((6, 6))
    Cn[:3, :3], Cn[3:, 3:] = C[0], C[1]
    want = A @ P @ A.T + B @ Cn @ B.T
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert np.min(np.linalg.eigvalsh(0.5 * (got + got.T))) > -1e-10
    # a measurement of l - p: innovation covariance C, zero gain on the robot's position
    H = np.zeros((3, n))
    H[:, p_idx] = -np.eye(3)
    H[:, idx[0, :3]] = np.eye(3)
    S = H @ got @ H.T
    np.testing.assert_allclose(S, C[0], atol=1e-12)
    gain_p = (got @ H.T @ np.linalg.inv(S))[p_idx]
    np.testing.assert_allclose(gain_p, 0.0, atol=1e-12)
    # the independent form: the stored block, no cross-covariance
    np.testing.assert_allclose(ind[np.ix_(idx[0], idx[0])], blk[0], atol=0)
    assert np.all(ind[idx[0][:3]][:, :r] == 0.0)


def test_map_frame_reentry_keeps_the_common_attitude_error_and_is_a_schmidt_update():
    """``reentry = "map_frame"``: K landmarks re-entering with tiny stored marginals share the
    map's attitude error m, so the yaw they imply together about the robot is no better known
    than m (independent marginals, ``"relative"``, average it away as 1/K); the re-entry rows
    are the linear map ``l = p + m x (l_s - p) + n`` (PSD). After an update that does not
    observe m, ``_consider_reset`` equals the Schmidt-Kalman (Joseph, zero gain on m) update."""
    from jvslam._numerics import skew
    from jvslam.filters._slam import _consider_reset, reentry_covariance

    cfg = SlamConfig(reentry="map_frame", map_capacity=24)
    layout = slam_layout(cfg)
    n = layout.dim
    ip = np.asarray(layout.indices("p"))
    im = np.asarray(layout.indices("map_att"))
    rng = np.random.default_rng(7)
    A0 = rng.standard_normal((layout.robot_dim, layout.robot_dim))
    Pr = A0 @ A0.T / layout.robot_dim + 0.1 * np.eye(layout.robot_dim)
    sig_m = np.radians(np.asarray(cfg.map_att_sigma_deg))
    Pr[im, :] = 0.0
    Pr[:, im] = 0.0
    Pr[np.ix_(im, im)] = np.diag(sig_m**2)
    P = np.zeros((n, n))
    P[: layout.robot_dim, : layout.robot_dim] = Pr
    K = 20
    idx = np.asarray(layout.landmark_indices(jnp.arange(K)))
    ang = np.linspace(-0.5, 0.5, K)
    lev = np.stack([200 * np.cos(ang), 200 * np.sin(ang), np.full(K, 80.0)], 1)  # l_s - p
    blk = np.zeros((K, 6, 6))
    blk[:, :3, :3] = 0.01**2 * np.eye(3)  # 1 cm stored marginals
    ir = np.concatenate([ip, im])
    J = np.concatenate([np.broadcast_to(np.eye(3), (K, 3, 3)),
                        -np.asarray(skew(jnp.asarray(lev)))], 2)
    with jax.enable_x64(True):
        got = np.asarray(reentry_covariance(jnp.asarray(P), jnp.asarray(idx), jnp.asarray(ir),
                                            jnp.asarray(blk), True, jnp.asarray(J)))
        rel = np.asarray(reentry_covariance(jnp.asarray(P), jnp.asarray(idx), jnp.asarray(ip),
                                            jnp.asarray(blk), True))
    assert np.min(np.linalg.eigvalsh(0.5 * (got + got.T))) > -1e-9
    # explicit linear map
    A = np.eye(n)
    B = np.zeros((n, 3 * K))
    for k, li in enumerate(idx):
        A[li[:3], :] = 0.0
        A[np.ix_(li[:3], ir)] = J[k]
        B[np.ix_(li[:3], np.arange(3 * k, 3 * k + 3))] = np.eye(3)
    want = A @ P @ A.T + B @ np.kron(np.eye(K), blk[0, :3, :3]) @ B.T
    np.testing.assert_allclose(got, want, atol=1e-12)
    # the yaw of the re-entered set about the robot: mean over k of (e_z x lev_k).(l_k - p)
    # / |lev_k,xy|^2; its std against m's yaw std
    g = np.zeros(n)
    for k, li in enumerate(idx):
        t = np.cross([0.0, 0.0, 1.0], lev[k]) / (lev[k, 0] ** 2 + lev[k, 1] ** 2)
        g[li[:3]] += t / K
        g[ip] -= t / K
    sd_map, sd_rel = np.sqrt(g @ got @ g), np.sqrt(g @ rel @ g)
    assert sd_map >= 0.99 * sig_m[2]
    assert sd_rel < 0.01 * sig_m[2]
    # Schmidt: an update observing robot states and one landmark, not m
    Pg = got
    x = rng.standard_normal(n)
    x[im] = 0.0
    H = np.zeros((2, n))
    H[:, ir[:3]] = rng.standard_normal((2, 3))
    H[:, idx[0, :3]] = rng.standard_normal((2, 3))
    R = 0.5 * np.eye(2)
    r = rng.standard_normal(2)
    S = H @ Pg @ H.T + R
    Kg = Pg @ H.T @ np.linalg.inv(S)
    opt = Gaussian(jnp.asarray(x + Kg @ r), jnp.asarray(Pg - Kg @ S @ Kg.T))
    Ks = Kg.copy()
    Ks[im] = 0.0
    I_KH = np.eye(n) - Ks @ H
    joseph = I_KH @ Pg @ I_KH.T + Ks @ R @ Ks.T
    with jax.enable_x64(True):
        res = _consider_reset(opt, layout, Gaussian(jnp.asarray(x), jnp.asarray(Pg)))
    np.testing.assert_allclose(np.asarray(res.cov), joseph, atol=1e-10)
    np.testing.assert_allclose(np.asarray(res.mean), x + Ks @ r, atol=1e-12)
    with pytest.raises(ValueError, match="map_att_sigma_deg"):
        SlamConfig(map_att_sigma_deg=(0.3, 0.3))


def test_pose_relative_reentry_carries_no_absolute_pose():
    """Re-entry ``l = p + R(q) u`` (``reentry = "relative_pose"``, u fixed in the body frame):
    the covariance equals A P A^T + B C B^T with A's landmark rows the Jacobian of that map
    (by central differences), stays PSD, and a measurement of the landmark in the body frame
    ``R(q)^T (l - p)`` (a pixel is a function of it) has innovation covariance R^T C R and
    leaves the robot's absolute position and attitude untouched (zero gain on p and q)."""
    from jvslam.filters._slam import reentry_covariance
    from jvslam.models import quat_to_rotmat

    rng = np.random.default_rng(4)
    r, L = 23, 3
    n = r + 6 * L
    A0 = rng.standard_normal((n, n))
    P = A0 @ A0.T / n + 0.1 * np.eye(n)
    x = np.zeros(n)
    x[0:3] = [10.0, -5.0, -80.0]
    x[3:7] = np.asarray(euler_to_quat(jnp.asarray([0.1, -0.05, 0.8])))
    re_slots = [0, 2]
    idx = np.array([[r + 6 * k + j for j in range(6)] for k in re_slots])
    P[idx.reshape(-1), :] = 0.0
    P[:, idx.reshape(-1)] = 0.0
    l_hat = np.array([[120.0, 30.0, 5.0], [60.0, -90.0, 2.0]])
    C = [np.diag([4.0, 2.0, 9.0]), np.diag([1.0, 3.0, 2.0])]
    blk = np.zeros((2, 6, 6))
    blk[:, :3, :3] = np.stack(C)
    ir = np.arange(7)

    def lever(xr, u):
        q = xr[3:7] / jnp.linalg.norm(xr[3:7])
        return xr[0:3] + quat_to_rotmat(q) @ u

    with jax.enable_x64(True):
        R_hat = np.asarray(quat_to_rotmat(jnp.asarray(x[3:7])))
        u_b = (l_hat - x[0:3]) @ R_hat
        J = np.stack([np.asarray(jax.jacfwd(lever)(jnp.asarray(x[:7]), jnp.asarray(u)))
                      for u in u_b])  # fmt: skip
        eps = 1e-6  # the Jacobian itself vs central differences
        fd = np.stack([(np.asarray(lever(jnp.asarray(x[:7] + eps * e), jnp.asarray(u_b[0])))
                        - np.asarray(lever(jnp.asarray(x[:7] - eps * e), jnp.asarray(u_b[0]))))
                       / (2 * eps) for e in np.eye(7)], 1)  # fmt: skip
        np.testing.assert_allclose(J[0], fd, atol=1e-6)
        got = np.asarray(reentry_covariance(jnp.asarray(P), jnp.asarray(idx), jnp.asarray(ir),
                                            jnp.asarray(blk), True, jnp.asarray(J)))  # fmt: skip
    A = np.eye(n)
    B = np.zeros((n, 6))
    for k, li in enumerate(idx):
        A[li, :] = 0.0
        A[np.ix_(li[:3], ir)] = J[k]
        B[np.ix_(li[:3], np.arange(3 * k, 3 * k + 3))] = np.eye(3)
    Cn = np.zeros((6, 6))
    Cn[:3, :3], Cn[3:, 3:] = C[0], C[1]
    np.testing.assert_allclose(got, A @ P @ A.T + B @ Cn @ B.T, atol=1e-10)
    assert np.min(np.linalg.eigvalsh(0.5 * (got + got.T))) > -1e-9

    def body_vec(z):  # R(q)^T (l_0 - p) of the full state
        q = z[3:7] / jnp.linalg.norm(z[3:7])
        return quat_to_rotmat(q).T @ (z[idx[0, :3]] - z[0:3])

    with jax.enable_x64(True):
        xz = x.copy()
        xz[idx[0, :3]] = l_hat[0]
        H = np.asarray(jax.jacfwd(body_vec)(jnp.asarray(xz)))
    S = H @ got @ H.T
    np.testing.assert_allclose(S, R_hat.T @ C[0] @ R_hat, atol=1e-9)
    gain = (got @ H.T @ np.linalg.inv(S))[:7]
    np.testing.assert_allclose(gain, 0.0, atol=1e-9)


def test_row_writes_synced_once_equal_the_dense_covariance_maps():
    """The step's covariance writes (rows only, columns synced once per frame): converting
    slots to Euclidean equals ``T P T^T`` with the dense block-diagonal T; re-entry rows, new
    rows written later, and zeroed slots give the same matrix as the sequential row-and-column
    writes; the camera-pose rows are current between writes."""
    from jvslam.filters._slam import (
        _convert_rows,
        _state_mask,
        _sync_columns,
        _write_rows,
        reentry_covariance,
        reentry_rows,
    )
    from jvslam.filters._state import StateLayout

    rng = np.random.default_rng(5)
    r, L = 23, 5
    layout = StateLayout(INS_LAYOUT.blocks, n_landmarks=L, landmark_dim=6)
    n = r + 6 * L
    A0 = rng.standard_normal((n, n))
    P0 = A0 @ A0.T / n + 0.1 * np.eye(n)
    x0 = rng.standard_normal(n)
    for k in range(L):  # inverse-depth landmarks with a positive inverse depth
        x0[r + 6 * k + 5] = 0.05 + 0.1 * k
    pidx = np.arange(7)
    convert = np.array([False, True, False, True, False])
    with jax.enable_x64(True):
        P, x, order, conv, ok = _convert_rows(
            jnp.asarray(P0), jnp.asarray(x0), jnp.zeros((n,), jnp.int8), layout,
            jnp.asarray(convert), 4, pidx,
        )
        # pose rows are current before the sync
        T = np.eye(n)
        for k in np.flatnonzero(convert):
            s = slice(r + 6 * k, r + 6 * k + 6)
            J = np.asarray(jax.jacfwd(idp_to_euclidean)(jnp.asarray(x0[s])))
            T[s, s] = np.vstack([J, np.zeros((3, 6))])
        want = T @ P0 @ T.T
        np.testing.assert_allclose(np.asarray(P)[pidx], want[pidx], rtol=1e-12, atol=1e-12)
        # re-entry into slot 0 (relative), a new landmark in slot 2, slot 4 removed
        re_idx = jnp.asarray((r + np.arange(6))[None, :])
        blk = np.zeros((1, 6, 6))
        blk[0, :3, :3] = 0.3 * np.eye(3)
        rows_re = reentry_rows(P, re_idx, jnp.arange(3), jnp.asarray(blk), True)
        P, order = _write_rows(P, order, re_idx.reshape(-1), rows_re, 2, pidx)
        new_idx = jnp.asarray(r + 12 + np.arange(6))
        G = rng.standard_normal((6, 7))
        rows_nw = jnp.asarray(G) @ P[pidx, :]
        rows_nw = rows_nw.at[:, new_idx].set(jnp.asarray(G) @ P[pidx][:, pidx] @ G.T + np.eye(6))
        P, order = _write_rows(P, order, new_idx, rows_nw, 3, None)
        keep = ~_state_mask(layout, jnp.asarray([False, False, False, False, True]))
        got = np.asarray(_sync_columns(P, order, keep, jnp.asarray(True), jnp.asarray(P0)))
        # sequential full writes on the dense matrix
        D = want.copy()
        ri = r + np.arange(6)
        D[ri, :] = 0.0
        D[:, ri] = 0.0
        D = np.array(reentry_covariance(jnp.asarray(D), re_idx, jnp.arange(3),
                                          jnp.asarray(blk), True))  # fmt: skip
        ni = np.asarray(new_idx)
        rows = G @ D[pidx, :]
        rows[:, ni] = G @ D[np.ix_(pidx, pidx)] @ G.T + np.eye(6)
        D[ni, :] = rows
        D[:, ni] = rows.T
        gi = r + 24 + np.arange(6)
        D[gi, :] = 0.0
        D[:, gi] = 0.0
        rejected = np.asarray(_sync_columns(P, order, keep, jnp.asarray(False), jnp.asarray(P0)))
    assert bool(ok) and np.array_equal(np.asarray(conv), convert)
    np.testing.assert_allclose(got, D, rtol=1e-11, atol=1e-12)
    assert np.array_equal(got, got.T)
    assert np.array_equal(rejected, P0)


def test_small_top_k_equals_lax_top_k_with_ties():
    from jvslam.filters._slam import _top_k_small

    v = jnp.asarray([3.0, -jnp.inf, 5.0, 3.0, 5.0, 1.0, 3.0, -jnp.inf])
    for k in (1, 3, 4, 6):
        want_v, want_i = jax.lax.top_k(v, k)
        got_v, got_i = _top_k_small(v, k)
        np.testing.assert_array_equal(np.asarray(got_v), np.asarray(want_v))
        fin = np.isfinite(np.asarray(want_v))
        np.testing.assert_array_equal(np.asarray(got_i)[fin], np.asarray(want_i)[fin])


def test_initial_baro_bias_shares_the_first_fix_altitude_error():
    """The baro bias starts as the first baro altitude plus the first GPS fix's down
    position, so its error is that fix's altitude error (plus baro noise). Monte Carlo over
    the filter's own noise model: with ``baro_bias_from_fix`` the sample covariance of the
    initial errors of [p_down, baro_bias, gps_error_down] equals P0's block and the first baro
    update adds no information on the absolute altitude (the down variance is unchanged); the
    independent 5 m bias prior (``baro_bias_from_fix=False``, before session 11) misses the
    correlation (whitened error covariance off by ~1) and its first baro update halves that
    variance."""
    from jvslam.filters import BaroUpdater, initial_ins_belief
    from jvslam.filters._ins import InsMeasurements

    noise = SlamConfig().ins_noise()
    ex = lambda a: float(np.exp(np.asarray(a)))  # noqa: E731
    sb = np.array([ex(noise.log_sigma_gps_bias_h)] * 2 + [ex(noise.log_sigma_gps_bias_v)])
    sw = np.array([ex(noise.log_sigma_gps_h)] * 2 + [ex(noise.log_sigma_gps_v)])
    s_baro = ex(noise.log_sigma_baro)
    rng = np.random.default_rng(11)
    N, idx = 3000, [2, 19, 22]  # p_down, baro_bias, gps_error_down
    errs, P0, P0_old = np.zeros((N, 3)), None, None
    one = np.ones(1, bool)
    for i in range(N):
        p, b, w = rng.normal(0, 50, 3), rng.normal(0, sb), rng.normal(0, sw)
        beta = rng.normal(0, 30)  # true baro bias: any value
        baro = -p[2] + beta + rng.normal(0, s_baro)
        m = InsMeasurements(
            (p + b + w)[None], one, np.zeros(1), np.zeros((1, 3)), one,
            np.array([[1.0, 0.0, 0.0, 0.0]]), one, np.zeros(1), np.array([baro]), one, np.zeros(1), np.zeros(1),
        )  # fmt: skip
        b0 = initial_ins_belief(m, noise, baro_bias_from_fix=True)
        x0 = np.asarray(b0.mean)
        errs[i] = [x0[2] - p[2], x0[19] - beta, x0[22] - b[2]]
        P0 = np.asarray(b0.cov)
        P0_old = np.asarray(initial_ins_belief(m, noise, baro_bias_from_fix=False).cov)
    S = np.cov(errs.T)

    def whitened(P):  # L^-1 S L^-T: the identity if P is the errors' covariance
        L = np.linalg.cholesky(P[np.ix_(idx, idx)])
        return np.linalg.solve(L, np.linalg.solve(L, S).T)

    np.testing.assert_allclose(whitened(P0), np.eye(3), atol=0.12)  # ~4.6 sigma at N = 3000
    assert np.max(np.abs(whitened(P0_old) - np.eye(3))) > 0.5
    # the first baro update: no information on the absolute altitude
    inp = _step_inputs(np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), (False,) * 3)
    inp = inp._replace(baro_alt=jnp.asarray(float(x0[19] - x0[2])), baro_valid=jnp.asarray(True))
    var_d = {}
    with jax.enable_x64(True):
        for name, P in (("from fix", P0), ("independent", P0_old)):
            bel = Gaussian(jnp.asarray(x0), jnp.asarray(P))
            post = apply_robot_updates(noise, bel, INS_LAYOUT, (BaroUpdater(),), inp)[0]
            var_d[name] = float(post.cov[2, 2]) / P[2, 2]
    np.testing.assert_allclose(var_d["from fix"], 1.0, rtol=1e-9)
    assert var_d["independent"] < 0.6
    # the tuner's traced copy of P0 is the default (independent) one
    from jvslam.tune import ins_initial_cov

    P_tune = np.asarray(ins_initial_cov(noise, jnp.float64))
    np.testing.assert_allclose(P_tune, P0_old, atol=1e-12)


def test_ground_plane_state_shares_the_altitude_error_and_enters_new_landmarks():
    """``ground_plane_state``: the plane starts ``initial_agl_m`` below the body with the
    initial altitude's error, so a GPS fix that moves the altitude moves the plane by the
    same amount; a new landmark's initialisation Jacobian with respect to (camera pose,
    plane) equals central differences of the initialisation through the depth prior: a
    ground ray depends on the plane (a lower plane puts the point farther along its ray),
    a ray above the horizon does not."""
    from jvslam.filters import initial_ins_belief
    from jvslam.filters._ins import InsMeasurements
    from jvslam.filters._slam import _landmark_init, slam_initial_belief

    # (the plane as the last robot block: without the map-frame consider state)
    cfg = SlamConfig(ground_plane_state=True, map_capacity=1, reentry="relative")
    noise = cfg.ins_noise()
    one = np.ones(1, bool)
    m = InsMeasurements(
        np.array([[3.0, -2.0, -1.0]]), one, np.zeros(1), np.zeros((1, 3)), one,
        np.array([[1.0, 0.0, 0.0, 0.0]]), one, np.zeros(1), np.array([1.2]), one, np.zeros(1), np.zeros(1),
    )  # fmt: skip
    with jax.enable_x64(True):
        b0 = slam_initial_belief(None, m, noise, cfg)
        layout = slam_layout(cfg)
        ig = layout["ground"].start
        assert b0.mean.shape[0] == layout.robot_dim == ig + 1
        x0, P0 = np.asarray(b0.mean), np.asarray(b0.cov)
        ref = np.asarray(initial_ins_belief(m, noise).cov)
        np.testing.assert_allclose(P0[:23, :23], ref, atol=1e-12)
        assert x0[ig] == pytest.approx(x0[2] + cfg.initial_agl_m)
        np.testing.assert_allclose(P0[ig, :ig], P0[2, :ig], atol=1e-12)
        assert P0[ig, ig] == pytest.approx(P0[2, 2] + cfg.initial_agl_sigma_m**2)
        # a GPS fix 4 m lower: the plane moves with the altitude, its offset keeps its std
        n = layout.dim
        bel = Gaussian(
            jnp.zeros(n).at[: ig + 1].set(b0.mean),
            jnp.zeros((n, n)).at[: ig + 1, : ig + 1].set(b0.cov),
        )
        z = x0[0:3] + x0[20:23] + np.array([0.0, 0.0, 4.0])
        inp = _step_inputs(z, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), (True, False, False))
        post = apply_robot_updates(noise, bel, layout, (GpsPositionUpdater(),), inp)[0]
        xp, Pp = np.asarray(post.mean), np.asarray(post.cov)
        assert xp[2] - x0[2] > 0.5
        assert xp[ig] - x0[ig] == pytest.approx(xp[2] - x0[2], rel=1e-9)
        assert Pp[ig, ig] - 2 * Pp[ig, 2] + Pp[2, 2] == pytest.approx(cfg.initial_agl_sigma_m**2)

        # the initialisation Jacobian through the prior, against central differences
        geo = _geo(_calib())
        pose = _pose().at[2].set(-80.0)
        g = jnp.asarray(-2.0)
        pose_g = jnp.concatenate([pose, g[None]])

        def init(pg, uv):
            rho = _depth_prior(pg[:-1], uv, pg[-1], geo, cfg)[0]
            return _init_landmark(pg[:-1], uv, rho, geo)

        for v, below in ((420.0, True), (20.0, False)):
            uv = jnp.asarray([300.0, v])
            rho = _depth_prior(pose, uv, g, geo, cfg)[0]
            lm, G, Gz = _landmark_init(pose_g, uv, rho, g, geo, cfg)
            np.testing.assert_allclose(lm, init(pose_g, uv), rtol=1e-12, atol=1e-12)
            G_fd = _fd_jacobian(lambda pg, uv=uv: init(pg, uv), pose_g)
            np.testing.assert_allclose(G, G_fd, rtol=1e-5, atol=1e-7)
            # d rho / d plane, and d rho / d attitude (the prior's dn): only a ground ray
            assert (abs(float(G[5, -1])) > 1e-6) == below
            assert (float(jnp.max(jnp.abs(G[5, 3:7]))) > 1e-6) == below
            if below:
                assert float(G[5, -1]) < 0.0  # plane lower (down larger): point farther


def test_constant_velocity_robot_transition_matches_finite_differences():
    """The IMU-free robot (``motion_model = "constant_velocity"``): its transition Jacobian
    equals central differences of the transition itself, Q is symmetric PSD, the position
    moves by v dt and the attitude by w dt, and the GPS error decays as with the IMU."""
    import types

    from jvslam.filters._slam import cv_process
    from jvslam.models._rotation import quat_exp, quat_multiply

    cfg = SlamConfig(motion_model="constant_velocity", map_capacity=4, max_search=4)
    layout = slam_layout(cfg)
    assert "w" in dict(layout.blocks)
    noise = cfg.ins_noise()
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.normal(size=layout.robot_dim))
        q = jnp.asarray([0.9, 0.1, -0.2, 0.3])
        x = x.at[3:7].set(q / jnp.linalg.norm(q))
        inp = types.SimpleNamespace(step_valid=jnp.asarray(True), frame_dt=jnp.asarray(0.055))

        def f(xx):
            return cv_process(cfg, noise, xx, inp, layout)[0]

        x_new, F, Q, dt = cv_process(cfg, noise, x, inp, layout)
        assert float(dt) == pytest.approx(0.055)
        h = 1e-6
        fd = np.stack(
            [(np.asarray(f(x.at[k].add(h))) - np.asarray(f(x.at[k].add(-h)))) / (2 * h)
             for k in range(layout.robot_dim)], -1,
        )
        np.testing.assert_allclose(np.asarray(F), fd, atol=1e-6)
        Qn = np.asarray(Q)
        np.testing.assert_allclose(Qn, Qn.T, atol=1e-15)
        assert np.linalg.eigvalsh(Qn).min() > -1e-12
        iw = np.asarray(layout.indices("w"))
        np.testing.assert_allclose(x_new[0:3], x[0:3] + 0.055 * x[7:10], atol=1e-12)
        q_exp = quat_multiply(x[3:7], quat_exp(0.055 * x[iw]))
        np.testing.assert_allclose(x_new[3:7], q_exp / jnp.linalg.norm(q_exp), atol=1e-12)
        ig = np.asarray(layout.indices("gps_error"))
        assert np.all(np.abs(np.asarray(x_new)[ig]) < np.abs(np.asarray(x)[ig]))
        # a padding step does not move
        x_pad = cv_process(cfg, noise, x, types.SimpleNamespace(
            step_valid=jnp.asarray(False), frame_dt=jnp.asarray(0.055)), layout)[0]
        np.testing.assert_allclose(x_pad, x, atol=1e-12)


def test_reentry_after_a_conversion_in_the_same_step_equals_the_dense_sequence():
    """A landmark converted to Euclidean and a persistent landmark re-entering (map frame) in
    one step: the row-write scheme gives exactly the dense sequence T P T^T, then the
    re-entry's linear map plus its own block, and stays positive semi-definite. Until session
    17 the map_att rows were not kept current after the conversion, so the re-entry read the
    converted slot's old coordinates (P indefinite after 290 s on a flight without IMU)."""
    from jvslam._numerics import skew
    from jvslam.filters._slam import (
        _convert_rows,
        _sync_columns,
        _write_rows,
        pose_indices,
        reentry_rows,
    )
    from jvslam.models import idp_to_euclidean

    cfg = SlamConfig(map_capacity=4, max_search=4)
    layout = slam_layout(cfg)
    assert "map_att" in dict(layout.blocks)
    n = layout.dim
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        A = rng.normal(size=(n, n)) * 0.3
        P = A @ A.T + 0.1 * np.eye(n)
        s2 = np.asarray(layout.landmark_indices(2))
        P[s2, :] = 0.0
        P[:, s2] = 0.0  # the re-entering slot is empty
        x = rng.normal(size=n)
        x[3:7] = [1.0, 0.0, 0.0, 0.0]
        s0 = np.asarray(layout.landmark_indices(0))
        x[s0] = [10.0, -5.0, -40.0, 0.3, -0.2, 0.02]  # inverse depth, 50 m
        x[s2] = 0.0
        P, x = jnp.asarray(P), jnp.asarray(x)
        pidx = pose_indices(layout)
        read = np.unique(np.concatenate([pidx, layout.indices("map_att")])).astype(np.int32)
        order = jnp.zeros((n,), jnp.int8)
        convert = jnp.asarray([True, False, False, False])
        P1, x1, order, conv, ok = _convert_rows(P, x, order, layout, convert, 2, read)
        assert bool(conv[0]) and bool(ok)
        ir = jnp.asarray(layout.indices("p", "map_att"))
        pm_pt = jnp.asarray([[300.0, 40.0, 5.0]])
        lev = pm_pt - x1[0:3]
        J_re = jnp.concatenate([jnp.eye(3)[None], -skew(lev)], axis=2)  # (1, 3, 6)
        blk = jnp.zeros((1, 6, 6)).at[0, 0:3, 0:3].set(jnp.diag(jnp.asarray([4.0, 5.0, 6.0])))
        re_idx = jnp.asarray(s2)[None, :]
        rows = reentry_rows(P1, re_idx, ir, blk, True, J_re)
        P2, order = _write_rows(P1, order, re_idx.reshape(-1), rows, 2, read)
        keep = jnp.ones((n,), bool)
        Ps = np.asarray(_sync_columns(P2, order, keep, jnp.asarray(True), P))

        # dense reference
        T = np.eye(n)
        Jc = np.asarray(jax.jacfwd(idp_to_euclidean)(x[s0]))
        T[np.ix_(s0, s0)] = 0.0
        T[np.ix_(s0[:3], s0)] = Jc
        Pc = T @ np.asarray(P) @ T.T
        M = np.eye(n)
        M[s2, :] = 0.0
        M[np.ix_(s2[:3], np.asarray(ir))] = np.asarray(J_re[0])
        Pref = M @ Pc @ M.T
        Pref[np.ix_(s2, s2)] += np.asarray(blk[0])
        np.testing.assert_allclose(Ps, Pref, atol=1e-9 * np.abs(Pref).max())
        assert np.linalg.eigvalsh(Ps).min() > -1e-9
        # with only the camera pose rows kept current (the session-16 scheme) it differs
        order = jnp.zeros((n,), jnp.int8)
        P1o, _, order, _, _ = _convert_rows(P, x, order, layout, convert, 2, pidx)
        rows_o = reentry_rows(P1o, re_idx, ir, blk, True, J_re)
        P2o, order = _write_rows(P1o, order, re_idx.reshape(-1), rows_o, 2, pidx)
        Pso = np.asarray(_sync_columns(P2o, order, keep, jnp.asarray(True), P))
        assert np.abs(Pso - Pref).max() > 1e-3 * np.abs(Pref).max()
