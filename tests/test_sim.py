"""Simulator: determinism, exact IMU, renderer vs the camera model (and OpenCV), calibration
truth and clocks, colour vs grey contrast, sensor error statistics, MCAP round trip."""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
from helpers import small_sim_config

from jvslam.sim import (
    R_BODY_FROM_CAM_FORWARD,
    SimConfig,
    Simulation,
    ground_truth_flow,
    render_frame,
    terrain_height,
    write_simulated_flight,
)
from jvslam.sim._sensors import gauss_markov
from jvslam.sim._trajectory import (
    euler_zyx_to_rotmat_np,
    quat_exp_np,
    quat_log_np,
    quat_multiply_np,
    quat_to_rotmat_np,
)

G_NED = np.array([0.0, 0.0, 9.80665])


small = small_sim_config


@pytest.fixture(scope="module")
def sim_small() -> Simulation:
    return Simulation(small(duration_s=24.0))


def test_determinism_and_finite():
    a = Simulation(small(duration_s=3.0)).dataset()
    b = Simulation(small(duration_s=3.0)).dataset()
    c = Simulation(small(duration_s=3.0, seed=1)).dataset()
    assert a.streams.keys() == b.streams.keys()
    for name, s in a.streams.items():
        assert len(s) > 0, name
        np.testing.assert_array_equal(s.t_ns, b.streams[name].t_ns)
        for k, v in s.fields.items():
            assert np.all(np.isfinite(v)), (name, k)
            np.testing.assert_array_equal(v, b.streams[name].fields[k])
    assert not np.array_equal(a.streams["imu"]["gyro"], c.streams["imu"]["gyro"])
    assert not np.array_equal(a.streams["gps"]["lat"], c.streams["gps"]["lat"])
    fa, fb, fc = a.images["camera"][10], b.images["camera"][10], c.images["camera"][10]
    np.testing.assert_array_equal(fa, fb)
    assert np.mean(np.abs(fa.astype(int) - fc.astype(int))) > 1.0


def _integrate(t, gyro, accel, q0, v0, p0):
    """Trapezoidal strapdown integration (independent of the simulator's code paths)."""
    q, v, p = q0.copy(), v0.copy(), p0.copy()
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        w = 0.5 * (gyro[k] + gyro[k + 1])
        # second-order (coning) correction for the rate change over the step
        dw = np.cross(gyro[k], gyro[k + 1]) * dt * dt / 12.0
        R0 = quat_to_rotmat_np(q)
        q = quat_multiply_np(q, quat_exp_np(w * dt + dw))
        R1 = quat_to_rotmat_np(q)
        a0 = R0 @ accel[k] + G_NED
        a1 = R1 @ accel[k + 1] + G_NED
        v_new = v + 0.5 * (a0 + a1) * dt
        p = p + 0.5 * (v + v_new) * dt + (a0 - a1) * dt * dt / 12.0
        v = v_new
    return q, v, p


@pytest.mark.parametrize("profile", ["fixed-wing", "quadcopter"])
def test_imu_integrates_to_ground_truth_noise_free(profile):
    cfg = dataclasses.replace(
        small(duration_s=30.0, profile=profile).noise_free(),
        imu_log_rate_hz=1000.0,
        gt_rate_hz=1000.0,
    )
    ds = Simulation(cfg).dataset()
    imu, gt, gv = ds.streams["imu"], ds.streams["gt_pose"], ds.streams["gt_velocity"]
    np.testing.assert_array_equal(imu.t_ns[:10], gt.t_ns[:10])
    t = (imu.t_ns - imu.t_ns[0]) * 1e-9
    ta = 16.0 if profile == "fixed-wing" else 24.0  # turn entry while climbing / mid-leg
    k0, k1 = int(np.searchsorted(t, ta)), int(np.searchsorted(t, ta + 4.0))
    q, v, p = _integrate(
        t[k0 : k1 + 1],
        imu["gyro"][k0 : k1 + 1],
        imu["accel"][k0 : k1 + 1],
        gt["q_ned_from_body"][k0],
        gv["v_ned"][k0],
        gt["p_ned"][k0],
    )
    dq = quat_multiply_np(gt["q_ned_from_body"][k1] * np.array([1, -1, -1, -1]), q)
    assert np.degrees(np.linalg.norm(quat_log_np(dq))) < 0.01
    assert np.linalg.norm(p - gt["p_ned"][k1]) < 0.01
    travelled = np.linalg.norm(gt["p_ned"][k1] - gt["p_ned"][k0])
    assert travelled > 15.0  # it really moved


def test_imu_noise_within_sigma(sim_small):
    ds = sim_small.dataset()
    imu = ds.streams["imu"]
    bias = ds.streams["gt_imu_bias"]
    cfg = sim_small.cfg
    t = imu.t_ns * 1e-9 - cfg.telemetry_start_s
    k0, k1 = int(np.searchsorted(t, 16.0)), int(np.searchsorted(t, 18.0))
    # remove the (known) true biases, then only white noise + walk remain
    bi = np.searchsorted(bias.t_ns, imu.t_ns[k0])
    gyro = imu["gyro"][k0 : k1 + 1] - bias["gyro_bias"][bi]
    accel = imu["accel"][k0 : k1 + 1] - bias["accel_bias"][bi]
    p_gt, v_gt, q_gt = sim_small.trajectory.state_at(t[[k0, k1]])
    q, v, p = _integrate(t[k0 : k1 + 1], gyro, accel, q_gt[0], v_gt[0], p_gt[0])
    T = t[k1] - t[k0]
    dq = quat_multiply_np(q_gt[1] * np.array([1, -1, -1, -1]), q)
    sig_att = cfg.gyro_noise_density * math.sqrt(T) + cfg.gyro_bias_walk * T**1.5
    assert np.linalg.norm(quat_log_np(dq)) < 5 * math.sqrt(3) * sig_att
    sig_p = cfg.accel_noise_density * T**1.5 + 9.81 * sig_att * T**2
    assert np.linalg.norm(p - p_gt[1]) < 5 * math.sqrt(3) * sig_p
    # and the noise is really there: per-sample gyro residual std matches density*sqrt(rate)
    gt_rate = np.diff(imu["gyro"][k0:k1], axis=0)
    expect = cfg.gyro_noise_density * math.sqrt(cfg.imu_log_rate_hz) * math.sqrt(2)
    assert 0.5 * expect < np.std(gt_rate) < 3.0 * expect


def test_trajectory_shape():
    cfg = SimConfig(duration_s=60.0, turbulence_deg=0.0)
    sim = Simulation(cfg)
    tr = sim.trajectory
    dw = np.abs(np.diff(tr.omega_body, axis=0)).max()
    assert dw < 0.01  # rad/s per ms: no jumps in angular rate
    speed = np.linalg.norm(tr.v_ned, axis=1)
    air = tr.t > 40.0
    assert np.all(np.abs(speed[air] - cfg.cruise_speed_mps) < 1.0)
    # coordinated turn: bank = atan(v^2 / (R g)) in the steady part of the first circle
    R = quat_to_rotmat_np(tr.q_ned_from_body)
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    v, a = tr.v_ned, tr.a_ned
    kappa = np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / np.maximum(
        np.linalg.norm(v[:, :2], axis=1) ** 3, 1e-6
    )
    # steady level part of the first circle (after the climb)
    steady = (tr.t > 36) & (np.abs(kappa * cfg.turn_radius_m - 1.0) < 0.01) & (np.abs(v[:, 2]) < 1)
    assert steady.sum() > 1000
    vh = np.linalg.norm(tr.v_ned[steady, :2], axis=1)
    bank = np.arctan(vh**2 / (cfg.turn_radius_m * 9.80665))
    np.testing.assert_allclose(np.abs(roll[steady]), bank, atol=np.radians(1.5))
    assert np.abs(tr.f_body[:, 1]).max() < 1e-6  # no side force without turbulence
    # height above the terrain after the climb
    h = terrain_height(sim.scene, tr.p_ned[:, 0], tr.p_ned[:, 1])
    agl = -tr.p_ned[:, 2] - h
    assert np.all(agl[tr.t > 35] > 30.0) and np.all(agl < 150.0)


def test_render_matches_camera_model_and_opencv(sim_small):
    sim = sim_small
    cam = sim.camera
    p, q = sim.frame_pose(200)
    rgb, depth = render_frame(sim.scene, cam, p, q)
    assert rgb.shape == (cam.height, cam.width, 3) and np.isfinite(depth).mean() > 0.3
    R = quat_to_rotmat_np(q)
    # (1) every depth pixel unprojects to a point on the terrain
    rng = np.random.default_rng(0)
    vv, uu = np.nonzero(np.isfinite(depth))
    pick = rng.choice(len(uu), 300, replace=False)
    uv = np.stack([uu[pick], vv[pick]], -1).astype(np.float64)
    K, dist = cam.to_opencv()
    K, dist = np.asarray(K, np.float64), np.asarray(dist, np.float64)
    # OpenCV's undistortPoints (5 fixed-point steps), refined against cv2.projectPoints
    xy = cv2.undistortPoints(uv[:, None], K, dist)[:, 0].astype(np.float64)
    for _ in range(20):
        pr, _ = cv2.projectPoints(
            np.concatenate([xy, np.ones((len(xy), 1))], 1), np.zeros(3), np.zeros(3), K, dist
        )
        xy = xy + (uv - pr[:, 0]) / np.array([K[0, 0], K[1, 1]])
    z = depth[vv[pick], uu[pick]].astype(np.float64)
    p_cam = np.concatenate([xy, np.ones((len(z), 1))], 1) * z[:, None]
    X = p_cam @ R.T + p
    h = terrain_height(sim.scene, X[:, 0], X[:, 1])
    assert np.median(np.abs(-X[:, 2] - h)) < 0.05
    assert np.mean(np.abs(-X[:, 2] - h) < 0.2) > 0.97
    # (2) terrain points project (OpenCV) to pixels whose rendered depth matches
    back, _ = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(back[:, 0], uv, atol=2e-3)
    north = p[0] + rng.uniform(50, 300, 400) * R[0, 2]
    east = p[1] + rng.uniform(50, 300, 400) * R[1, 2] + rng.uniform(-40, 40, 400)
    Xt = np.stack([north, east, -terrain_height(sim.scene, north, east)], -1)
    pc = (Xt - p) @ R
    uvt, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), K, dist)
    uvt = uvt[:, 0]
    inside = (
        (uvt[:, 0] > 1)
        & (uvt[:, 0] < cam.width - 2)
        & (uvt[:, 1] > 1)
        & (uvt[:, 1] < cam.height - 2)
        & (pc[:, 2] > 0)
    )
    assert inside.sum() > 50
    d_img = cv2.remap(
        np.where(np.isfinite(depth), depth, 0).astype(np.float32),
        uvt[inside, :1].astype(np.float32),
        uvt[inside, 1:].astype(np.float32),
        cv2.INTER_LINEAR,
    )[:, 0]
    rel = np.abs(d_img - pc[inside, 2]) / pc[inside, 2]
    assert np.median(rel) < 1e-3
    assert np.mean(rel < 0.01) > 0.8  # some are occluded by hills / trees


def test_truth_metadata_and_clocks():
    cfg = SimConfig(duration_s=60.0)
    sim = Simulation(cfg)
    ds = sim.dataset()
    truth = json.loads(ds.metadata["jvslam.sim.truth"])
    assert truth["t_offset_cam_to_imu"] == cfg.t_offset_cam_to_imu
    assert truth["mount_rpy_deg"] == list(cfg.mount_rpy_deg)
    R = euler_zyx_to_rotmat_np(np.radians(cfg.mount_rpy_deg)) @ R_BODY_FROM_CAM_FORWARD
    np.testing.assert_allclose(np.array(truth["R_body_from_cam"]), R, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat_np(np.array(truth["q_body_from_cam"])), R, atol=1e-12)
    # the camera looks forward and down
    z_cam_in_body = R[:, 2]
    assert z_cam_in_body[0] > 0.95 and z_cam_in_body[2] > 0.2
    assert SimConfig.from_dict(json.loads(ds.metadata["jvslam.sim.config"])) == cfg
    assert truth["intrinsics"]["fx"] == cfg.fx
    # camera stamps: t_cam = t_imu - offset (exposure times on the telemetry clock)
    cam = ds.images["camera"]
    t_exp_ns = np.round((cfg.telemetry_start_s + sim.t_frames) * 1e9).astype(np.int64)
    np.testing.assert_allclose((t_exp_ns - cam.t_ns) * 1e-9, cfg.t_offset_cam_to_imu, atol=2e-9)
    iv = cam.intervals_s()
    assert iv.min() >= 0.030 and iv.max() <= 0.100
    assert abs(cam.rate_hz - 18.3) < 0.4 and len(cam) > 1000
    assert np.std(iv) > 0.005  # jittered
    # camera_info is the nominal calibration, not the truth
    info = ds.camera_info["camera"]
    assert abs(info.K[0, 0] / cfg.fx - cfg.nominal_focal_scale) < 0.01
    assert info.D[0] != cfg.distortion[0]


def test_colour_contrast_exceeds_grey():
    cfg = SimConfig(width=320, height=240, fx=261.2, fy=260.85, cx=161.65, cy=117.8)
    sim = Simulation(cfg)
    stats = []
    for i in (250, 600, 900):
        rgb, depth = render_frame(sim.scene, sim.camera, *sim.frame_pose(i))
        m = np.isfinite(depth)
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)[m]
        g = grey.std() / grey.mean()
        c = np.mean([rgb[..., k][m].std() / rgb[..., k][m].mean() for k in range(3)])
        stats.append((g, c))
    g, c = np.mean(stats, axis=0)
    print(f"RMS contrast (ground pixels): grey {g:.3f}, colour channels {c:.3f}")
    assert c > 1.4 * g
    assert 0.03 < g < 0.3


def test_gauss_markov_statistics():
    rng = np.random.default_rng(5)
    x = gauss_markov(rng, 200_000, 0.1, 90.0, 3.0)[:, 0]
    assert abs(x.std() / 3.0 - 1.0) < 0.15
    lag = 100  # 10 s
    r = np.mean(x[:-lag] * x[lag:]) / np.mean(x * x)
    assert abs(r - math.exp(-10.0 / 90.0)) < 0.05


def test_fc_attitude_lowpass_model_statistics():
    """fc_att_model="lowpass": the default's slow amplitude, short-lag increments as the closed
    form (8-10x below the default at 30 ms); the default model is the plain Gauss-Markov draw."""
    from jvslam.sim._sensors import fc_attitude_error, fc_attitude_increment_rms

    dt, t = 0.03, np.arange(0.0, 600.0, 0.03)
    cfg = SimConfig(fc_att_model="lowpass")
    es = [fc_attitude_error(np.random.default_rng(k), cfg, t) for k in range(20)]
    sig = np.radians(np.asarray(cfg.fc_att_sigma_deg))
    # amplitude: the slow part carries it (fast + white add < 1e-3 relative)
    np.testing.assert_allclose(np.concatenate(es).std(0), sig, rtol=0.15)
    for lag in (0.03, 0.3, 1.0):
        k = int(round(lag / dt))
        d = np.concatenate([e[k:] - e[:-k] for e in es])
        np.testing.assert_allclose(
            np.sqrt(np.mean(d**2, 0)), fc_attitude_increment_rms(cfg, lag), rtol=0.05
        )
    dflt = SimConfig()
    assert np.all(
        fc_attitude_increment_rms(cfg, 0.03) < 0.2 * fc_attitude_increment_rms(dflt, 0.03)
    )
    # the default model is unchanged: the same draws as gauss_markov on the same generator
    a = fc_attitude_error(np.random.default_rng(3), dflt, t[:500])
    b = gauss_markov(np.random.default_rng(3), 500, dt, dflt.fc_att_tau_s, sig, dim=3)
    np.testing.assert_array_equal(a, b)
    assert not np.any(fc_attitude_error(np.random.default_rng(0), cfg.noise_free(), t[:100]))
    with pytest.raises(ValueError, match="fc_att_model"):
        SimConfig(fc_att_model="ekf")


def test_gps_and_baro_errors(sim_small):
    import jax
    import jax.numpy as jnp

    from jvslam.models._geodesy import geodetic_to_ned, pressure_to_altitude

    ds = sim_small.dataset()
    cfg = sim_small.cfg
    gps = ds.streams["gps"]
    t = (gps.t_ns * 1e-9) - cfg.telemetry_start_s
    p_true, _, _ = sim_small.trajectory.state_at(t)
    with jax.enable_x64(True):
        lla = jnp.stack([gps["lat"], gps["lon"], gps["h"]], -1)
        ref = jnp.asarray(ds.reference_lla)
        p_gps = np.asarray(jax.vmap(lambda x: geodetic_to_ned(x, ref))(lla))
    err = p_gps - p_true
    assert np.all(np.abs(err[:, :2]) < 5 * cfg.gps_sigma_h_m)
    assert np.std(err[:, :2]) > 0.1 * cfg.gps_sigma_h_m
    lag = 100  # 10 s at 10 Hz
    e = err[:, :2]
    r = np.sum(e[:-lag] * e[lag:]) / np.sum(e * e)
    assert r > 0.5
    tow = ds.streams["gps_time"]["tow_s"]
    assert np.all(tow == np.round(tow))
    # baro altitude (ISA with the day's QNH) tracks the true MSL height within the weather drift
    baro = ds.streams["baro"]
    tb = baro.t_ns * 1e-9 - cfg.telemetry_start_s
    pb, _, _ = sim_small.trajectory.state_at(tb)
    alt = np.asarray(pressure_to_altitude(jnp.asarray(baro["pressure"]), cfg.baro_qnh_pa))
    true_msl = cfg.ref_h_msl_m - pb[:, 2]
    dz = alt - true_msl
    assert np.all(np.abs(dz) < 3 * cfg.baro_weather_sigma_pa * 0.09 + 1.0)
    assert np.std(np.diff(dz)) < 1.0  # noise, not jumps


def test_ground_truth_flow_warps_frame1_onto_frame0(sim_small):
    sim = sim_small
    cfg = sim.cfg
    pose0, pose1 = sim.frame_pose(300), sim.frame_pose(301)
    img0, depth0 = render_frame(sim.scene, sim.camera, *pose0)
    img1, _ = render_frame(sim.scene, sim.camera, *pose1)
    flow, valid = ground_truth_flow(sim.scene, sim.camera, pose0, pose1, depth0)
    assert valid.mean() > 0.25 and np.abs(flow[valid]).max() > 0.5
    v, u = np.mgrid[0 : cfg.height, 0 : cfg.width].astype(np.float32)
    warped = cv2.remap(img1, u + flow[..., 0], v + flow[..., 1], cv2.INTER_LINEAR)
    m = valid.copy()
    m[:3], m[-3:], m[:, :3], m[:, -3:] = False, False, False, False
    err_flow = np.abs(warped.astype(float) - img0.astype(float))[m].mean()
    err_none = np.abs(img1.astype(float) - img0.astype(float))[m].mean()
    assert err_flow < 0.5 * err_none


def test_supersampled_render_same_geometry_less_far_field_aliasing(sim_small):
    """``supersample=3``: the depth of each pixel's centre ray is the 1x render's (but where
    the march's coarse-to-fine shortcut resolves a pixel differently: measured 3.4 % of the
    pixels of this frame off by > 1e-4 relative); the near field lines up with the 1x image
    better than a half-pixel-shifted copy does (no sub-pixel offset); the far field (the
    farthest 20 % of ground pixels) carries less high-frequency energy (aliasing): measured
    mean |Laplacian| 13.6 -> 10.5 DN."""
    from jvslam.sim import render_exposure

    sim = sim_small
    pose = sim.frame_pose(300)
    i1, d1 = render_exposure(sim.scene, sim.camera, *pose)
    i3, d3 = render_exposure(sim.scene, sim.camera, *pose, supersample=3)
    assert i3.shape == i1.shape and i3.dtype == np.uint8 and d3.shape == d1.shape
    fin = np.isfinite(d1)
    assert np.mean(fin != np.isfinite(d3)) < 0.01
    both = fin & np.isfinite(d3)
    assert np.mean(np.abs(d3[both] - d1[both]) <= 1e-4 * d1[both]) > 0.95
    h, w = d1.shape
    dist = np.where(fin, d1, np.nan)
    near = np.zeros_like(fin)
    near[2 * h // 3 : -2, 2:-2] = True
    near &= fin & (d1 < np.nanpercentile(dist, 30))
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    shifted = cv2.remap(i3, u + 0.5, v, cv2.INTER_LINEAR)

    def mad(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.abs(a.astype(float) - b.astype(float))[near].mean())

    assert mad(i1, i3) < 0.9 * mad(i1, shifted)
    far = fin & (d1 > np.nanpercentile(dist, 80))

    def lap(im: np.ndarray) -> np.ndarray:
        g = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY).astype(np.float32)
        return np.abs(cv2.Laplacian(g, cv2.CV_32F))

    assert lap(i3)[far].mean() < 0.9 * lap(i1)[far].mean()
    with pytest.raises(ValueError, match="odd"):
        render_exposure(sim.scene, sim.camera, *pose, supersample=2)


@pytest.mark.parametrize("t_s", [2.5, 20.0])  # ground roll (camera 0.21 m up), climbing turn
def test_ground_truth_flow_matches_opencv_reprojection(sim_small, t_s):
    """Independent flow: unproject each frame-0 pixel with its rendered depth (OpenCV's
    undistortPoints, iterated to 1e-12), move it into frame 1 with the two frame poses
    (rotation matrices from the quaternions) and project with cv2.projectPoints. Validity vs
    a ray cast from camera 1 towards each 3-D point (visible = first terrain hit at the point)."""
    from jvslam.sim._scene import _intersect

    sim = sim_small
    i = int(np.searchsorted(sim.t_frames, t_s))
    if t_s > 10.0:  # really in a turn: banked by more than 10 deg
        R_b = quat_to_rotmat_np(sim.trajectory.state_at(sim.t_frames[i])[2])
        assert abs(math.degrees(math.atan2(R_b[2, 1], R_b[2, 2]))) > 10.0
    else:  # really on the ground
        assert -sim.frame_pose(i)[0][2] < 0.3
    K, dist = (np.asarray(a, np.float64) for a in sim.camera.to_opencv())
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for j in (i + 1, i + 3):
        pose0, pose1 = sim.frame_pose(i), sim.frame_pose(j)
        _, depth0 = render_frame(sim.scene, sim.camera, *pose0)
        flow, valid = ground_truth_flow(sim.scene, sim.camera, pose0, pose1, depth0)
        v, u = np.nonzero(np.isfinite(depth0))
        uv0 = np.stack([u, v], -1).astype(np.float64)
        xy = cv2.undistortPoints(uv0[:, None], K, dist, None, None, None, crit)[:, 0]
        z = depth0[v, u].astype(np.float64)
        p_cam0 = np.concatenate([xy, np.ones((len(z), 1))], 1) * z[:, None]
        R0, R1 = quat_to_rotmat_np(pose0[1]), quat_to_rotmat_np(pose1[1])
        X = p_cam0 @ R0.T + pose0[0]
        p_cam1 = (X - pose1[0]) @ R1
        uv1, _ = cv2.projectPoints(p_cam1, np.zeros(3), np.zeros(3), K, dist)
        ref = uv1[:, 0] - uv0
        ok = valid[v, u]
        assert ok.sum() > 0.1 * valid.size
        err = np.linalg.norm(flow[v, u][ok] - ref[ok], axis=1)
        assert np.median(np.linalg.norm(ref[ok], axis=1)) > 0.3  # the camera moved
        assert np.median(err) < 1e-3 and err.max() < 0.02, (np.median(err), err.max())
        # visibility reference: in front, inside frame 1 and the first hit along the ray
        d = X - pose1[0]
        rng_ = np.linalg.norm(d, axis=1)
        inside = (
            (p_cam1[:, 2] > 0.05)
            & (uv1[:, 0, 0] >= 0)
            & (uv1[:, 0, 0] <= sim.cfg.width - 1)
            & (uv1[:, 0, 1] >= 0)
            & (uv1[:, 0, 1] <= sim.cfg.height - 1)
        )
        dn = (d / rng_[:, None]).astype(np.float32)
        t_hit, found, _ = _intersect(
            sim.scene, dn[:, 0], dn[:, 1], dn[:, 2], np.asarray(pose1[0], np.float32)
        )
        seen = inside & found & (t_hit > 0.97 * rng_ - 0.05)
        hidden = inside & found & (t_hit < 0.9 * rng_ - 0.2)
        assert np.sum(ok & hidden) <= 1e-3 * ok.sum()
        # conservative only where frame 1 is ambiguous (far hill crests, < 10 %)
        assert np.sum(seen & ~ok) < 0.1 * seen.sum(), (np.sum(seen & ~ok), seen.sum())


def test_camera_pose_order_matches_models_camera_pose_in_ned():
    # Regression: Simulation.camera_pose returned (q, p) where models.camera_pose_in_ned returns
    # (p, R). One order everywhere: position first.
    import jax.numpy as jnp

    from jvslam.models import camera_pose_in_ned

    sim = Simulation(small(duration_s=3.0))
    t = np.array([0.7, 1.9, 2.6])
    p_c, q_c = sim.camera_pose(t)
    assert p_c.shape == (3, 3) and q_c.shape == (3, 4)
    p_b, _, q_b = sim.trajectory.state_at(t)
    for k in range(3):
        p_ref, R_cam_from_ned = camera_pose_in_ned(
            jnp.asarray(p_b[k]),
            jnp.asarray(q_b[k]),
            jnp.asarray(sim.R_body_from_cam.T),
            jnp.asarray(sim.p_cam_in_body),
        )
        np.testing.assert_allclose(p_c[k], np.asarray(p_ref), atol=1e-12)
        np.testing.assert_allclose(
            quat_to_rotmat_np(q_c[k]), np.asarray(R_cam_from_ned).T, atol=1e-12
        )
    p_f, q_f = sim.frame_pose(4)
    np.testing.assert_array_equal(p_f, sim.camera_pose(sim.t_frames[4])[0])
    np.testing.assert_array_equal(q_f, sim.camera_pose(sim.t_frames[4])[1])
    p_j, q_j, _, _ = sim._job(4)  # the render job carries the same order
    assert p_j.shape[-1] == 3 and q_j.shape[-1] == 4


def test_mcap_roundtrip(tmp_path):
    from jvslam.io._mcap import read_mcap

    cfg = small(duration_s=2.0)
    sim = Simulation(cfg)
    ds = sim.dataset()
    path = write_simulated_flight(cfg, tmp_path / "sim.mcap")
    back = read_mcap(path)
    for name, s in ds.streams.items():
        assert len(back.streams[name]) == len(s), name
    assert len(back.images["camera"]) == len(ds.images["camera"])
    np.testing.assert_array_equal(back.images["camera"].t_ns, ds.images["camera"].t_ns)
    assert json.loads(back.metadata["jvslam.sim.truth"]) == json.loads(
        ds.metadata["jvslam.sim.truth"]
    )
    f_back = back.images["camera"][5].astype(float)
    f_orig = ds.images["camera"][5].astype(float)
    assert np.abs(f_back - f_orig).mean() < 4.0  # JPEG q85
    np.testing.assert_allclose(back.streams["imu"]["gyro"], ds.streams["imu"]["gyro"], atol=1e-9)
    # the IMU stamp convention survives the file, so the replay of the file uses it too
    from jvslam.io import build_replay_steps, imu_stamp_of

    assert imu_stamp_of(back) == "center"
    assert build_replay_steps(back, cfg.t_offset_cam_to_imu).info.imu_stamp == "center"
    sim.close()


def test_cli_simulate(tmp_path, capsys):
    from jvslam.cli import main

    out = tmp_path / "f.mcap"
    rc = main(["simulate", "--duration", "0.6", "--seed", "2", "--out", str(out), "--json"])
    assert rc == 0 and out.exists()
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] >= 3 and summary["streams"]["imu"] == 120
