"""Geodesy tests: WGS84 reference values, independent formulas, round trips, Jacobians."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jvslam import models as M
from tests.test_motion import check_jacobian

A, B = 6378137.0, 6356752.314245
F = 1 / 298.257223563
E2 = F * (2 - F)

geodetic_to_ecef = jax.jit(M.geodetic_to_ecef)
ecef_to_geodetic = jax.jit(M.ecef_to_geodetic)
geodetic_to_ned = jax.jit(M.geodetic_to_ned)
ned_to_geodetic = jax.jit(M.ned_to_geodetic)
ecef_to_ned = jax.jit(M.ecef_to_ned)
ned_to_ecef = jax.jit(M.ned_to_ecef)


def ecef_reference(lat, lon, h):
    """Independent algebraic form: N = a^2 / sqrt(a^2 cos^2 + b^2 sin^2)."""
    d = np.sqrt(A**2 * np.cos(lat) ** 2 + B**2 * np.sin(lat) ** 2)
    return np.array(
        [
            (A**2 / d + h) * np.cos(lat) * np.cos(lon),
            (A**2 / d + h) * np.cos(lat) * np.sin(lon),
            (B**2 / d + h) * np.sin(lat),
        ]
    )


def geodetic_reference(p):
    """Plain fixed-point iteration on latitude (100 iterations, float64)."""
    x, y, z = p
    lon = np.arctan2(y, x)
    r = np.hypot(x, y)
    lat = np.arctan2(z, r * (1 - E2))
    for _ in range(100):
        n = A / np.sqrt(1 - E2 * np.sin(lat) ** 2)
        h = r / np.cos(lat) - n
        lat = np.arctan2(z, r * (1 - E2 * n / (n + h)))
    n = A / np.sqrt(1 - E2 * np.sin(lat) ** 2)
    return np.array([lat, lon, r / np.cos(lat) - n])


def test_wgs84_reference_points():
    np.testing.assert_allclose(
        np.asarray(geodetic_to_ecef(jnp.array([0.0, 0.0, 0.0]))), [A, 0, 0], atol=1e-9
    )
    np.testing.assert_allclose(
        np.asarray(geodetic_to_ecef(jnp.array([np.pi / 2, 0.0, 0.0]))), [0, 0, B], atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(geodetic_to_ecef(jnp.array([-np.pi / 2, 1.0, 0.0]))), [0, 0, -B], atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(geodetic_to_ecef(jnp.array([0.0, np.pi / 2, 100.0]))), [0, A + 100, 0], atol=1e-6
    )
    assert abs(M.WGS84_B - B) < 1e-6
    # standard check point lat 45 deg, lon 45 deg, h 1000 m
    lla = np.array([np.pi / 4, np.pi / 4, 1000.0])
    p = np.asarray(geodetic_to_ecef(jnp.asarray(lla)))
    np.testing.assert_allclose(p, ecef_reference(*lla), atol=1e-6)
    np.testing.assert_allclose(p, [3194919.145, 3194919.145, 4488055.516], atol=1e-3)
    np.testing.assert_allclose(
        np.asarray(ecef_to_geodetic(jnp.asarray(p))), lla, atol=1e-12, rtol=1e-12
    )


@settings(max_examples=40, deadline=None)
@given(
    st.one_of(
        st.floats(-np.pi / 2, np.pi / 2),
        st.sampled_from([np.pi / 2, -np.pi / 2, 0.0, np.pi / 2 - 1e-9]),
    ),
    st.floats(-np.pi, np.pi),
    st.floats(-500.0, 20000.0),
)
def test_lla_ecef_round_trip(lat, lon, h):
    lla = np.array([lat, lon, h])
    p = geodetic_to_ecef(jnp.asarray(lla))
    np.testing.assert_allclose(np.asarray(p), ecef_reference(lat, lon, h), atol=1e-6)
    back = np.asarray(ecef_to_geodetic(p))
    assert abs(back[0] - lat) < 1e-11
    assert abs(back[2] - h) < 1e-3
    # longitude is undefined on the axis; elsewhere compare the horizontal position
    assert abs(np.cos(lat)) * A * abs(np.angle(np.exp(1j * (back[1] - lon)))) < 1e-3
    p_back = np.asarray(geodetic_to_ecef(jnp.asarray(back)))
    assert np.linalg.norm(p_back - np.asarray(p)) < 1e-3


@pytest.mark.parametrize(
    "p", [[1e5, 2e5, 6.3e6], [-4e6, 3e6, -3.2e6], [6.4e6, 10.0, 1.0], [1e3, -1e3, 6.5e6]]
)
def test_ecef_to_geodetic_matches_reference_iteration(p):
    p = np.array(p)
    np.testing.assert_allclose(
        np.asarray(ecef_to_geodetic(jnp.asarray(p))), geodetic_reference(p), atol=1e-9
    )


def test_one_km_north_in_ned():
    lat0 = np.deg2rad(47.0)
    ref = jnp.array([lat0, np.deg2rad(8.0), 400.0])
    Mrad = A * (1 - E2) / (1 - E2 * np.sin(lat0) ** 2) ** 1.5  # meridian radius of curvature
    lat1 = lat0 + 1000.0 / (Mrad + 400.0)
    ned = np.asarray(geodetic_to_ned(jnp.array([lat1, np.deg2rad(8.0), 400.0]), ref))
    assert abs(ned[0] - 1000.0) < 1e-3
    assert abs(ned[1]) < 1e-6
    np.testing.assert_allclose(ned[2], 1000.0**2 / (2 * (Mrad + 400.0)), atol=1e-4)
    assert 0.077 < ned[2] < 0.080
    # up is -down
    ned_up = np.asarray(geodetic_to_ned(ref + jnp.array([0.0, 0.0, 12.5]), ref))
    np.testing.assert_allclose(ned_up, [0, 0, -12.5], atol=1e-7)
    # east: along the parallel
    ned_e = np.asarray(geodetic_to_ned(ref + jnp.array([0.0, 1e-5, 0.0]), ref))
    N = A / np.sqrt(1 - E2 * np.sin(lat0) ** 2)
    np.testing.assert_allclose(ned_e[1], (N + 400.0) * np.cos(lat0) * 1e-5, rtol=1e-8)


@settings(max_examples=25, deadline=None)
@given(
    st.floats(-1.5, 1.5),
    st.floats(-np.pi, np.pi),
    st.tuples(*[st.floats(-5e4, 5e4)] * 2),
    st.floats(-3000, 500),
)
def test_ned_round_trips(lat, lon, ne, d):
    ref = jnp.array([lat, lon, 100.0])
    p_ned = jnp.array([ne[0], ne[1], d])
    lla = ned_to_geodetic(p_ned, ref)
    np.testing.assert_allclose(np.asarray(geodetic_to_ned(lla, ref)), np.asarray(p_ned), atol=1e-6)
    p_ecef = ned_to_ecef(p_ned, ref)
    np.testing.assert_allclose(np.asarray(ecef_to_ned(p_ecef, ref)), np.asarray(p_ned), atol=1e-6)


def test_R_ned_from_ecef_axes():
    R = np.asarray(M.R_ned_from_ecef(jnp.asarray(0.0), jnp.asarray(0.0)))
    np.testing.assert_allclose(R, [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-15)
    R = np.asarray(M.R_ned_from_ecef(jnp.asarray(0.7), jnp.asarray(-2.0)))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert abs(np.linalg.det(R) - 1.0) < 1e-14


def test_geoid_separation_helpers():
    # NMEA GGA: MSL altitude 480.3 m, geoid separation 47.9 m -> 528.2 m above the ellipsoid
    h = M.ellipsoid_from_msl(480.3, 47.9)
    np.testing.assert_allclose(float(h), 528.2, atol=1e-9)
    np.testing.assert_allclose(float(M.msl_from_ellipsoid(h, 47.9)), 480.3, atol=1e-9)


def test_isa_pressure_altitude_table():
    # ICAO standard atmosphere table values (Pa)
    for h, p in [(0.0, 101325.0), (1000.0, 89874.6), (5000.0, 54019.9), (11000.0, 22632.1)]:
        np.testing.assert_allclose(float(M.altitude_to_pressure(jnp.asarray(h))), p, rtol=2e-5)
        np.testing.assert_allclose(float(M.pressure_to_altitude(jnp.asarray(p))), h, atol=1.0)
    hs = jnp.linspace(-500.0, 10000.0, 11)
    back = jax.vmap(M.pressure_to_altitude)(jax.vmap(M.altitude_to_pressure)(hs))
    np.testing.assert_allclose(np.asarray(back), np.asarray(hs), atol=1e-6)
    # relative to a take-off pressure: 0 m at p0
    assert abs(float(M.pressure_to_altitude(jnp.asarray(95000.0), p0=95000.0))) < 1e-9
    assert np.isfinite(float(M.pressure_to_altitude(jnp.asarray(0.0))))
    g = jax.grad(M.pressure_to_altitude)(jnp.asarray(100000.0))
    # dh/dp = -1 / (rho g) ~ -0.0843 m/Pa at sea level (rho = 1.209 kg/m^3 at 100 kPa, ISA)
    assert -0.09 < float(g) < -0.08


def test_normal_gravity_reference_values():
    # WGS84 (NIMA TR8350.2): equator 9.7803253359, pole 9.8321849378
    np.testing.assert_allclose(
        float(M.normal_gravity(jnp.asarray(0.0), 0.0)), 9.7803253359, atol=1e-9
    )
    np.testing.assert_allclose(
        float(M.normal_gravity(jnp.asarray(np.pi / 2), 0.0)), 9.8321849378, atol=1e-8
    )
    # Somigliana's original form from the equator and pole values (independent of the k form)
    lat = 0.7
    gp, ge = 9.8321849378, 9.7803253359
    c2, s2 = np.cos(lat) ** 2, np.sin(lat) ** 2
    ref = (A * ge * c2 + B * gp * s2) / np.sqrt(A**2 * c2 + B**2 * s2)
    np.testing.assert_allclose(float(M.normal_gravity(jnp.asarray(lat), 0.0)), ref, atol=1e-9)
    # free-air gradient ~ -3.086e-6 s^-2
    dg = float(M.normal_gravity(jnp.asarray(0.8), 1000.0) - M.normal_gravity(jnp.asarray(0.8), 0.0))
    np.testing.assert_allclose(dg, -3.086e-3, rtol=5e-3)
    np.testing.assert_allclose(
        np.asarray(M.gravity_ned(jnp.asarray(0.0), 0.0)), [0, 0, 9.7803253359], atol=1e-9
    )


def test_geodesy_jacobians_match_fd():
    lla = np.array([0.8, 0.15, 350.0])
    ref = jnp.array([0.799, 0.151, 300.0])
    scale = jnp.array([1.0, 1.0, 1e4])  # h in 10 km units so one eps suits all inputs
    check_jacobian(
        lambda x: geodetic_to_ecef(x * scale),
        lla / scale,
        rtol=1e-6,
        atol=1e-3,
        eps=1e-7,
        rev=False,
    )
    p = np.asarray(geodetic_to_ecef(jnp.asarray(lla)))
    check_jacobian(ecef_to_geodetic, p, rtol=1e-5, atol=1e-10, eps=1e-2)
    check_jacobian(
        lambda x: geodetic_to_ned(x * scale, ref),
        lla / scale,
        rtol=1e-6,
        atol=1e-3,
        eps=1e-5,
        rev=False,
    )
    check_jacobian(
        lambda x: ned_to_geodetic(x, ref),
        np.array([10.0, -30.0, 5.0]),
        rtol=1e-5,
        atol=1e-9,
        eps=1.0,
    )


def test_gradients_finite_at_poles():
    for lla in ([np.pi / 2, 0.0, 0.0], [-np.pi / 2, 0.3, 100.0]):
        p = geodetic_to_ecef(jnp.asarray(lla))
        p = p.at[:2].set(0.0)  # exactly on the axis
        J = jax.jit(jax.jacrev(M.ecef_to_geodetic))(p)
        assert np.all(np.isfinite(np.asarray(J)))
        np.testing.assert_allclose(
            np.asarray(M.ecef_to_geodetic(p))[[0, 2]], [lla[0], lla[2]], atol=1e-6
        )


def test_vmap_jit_float32():
    rng = np.random.default_rng(1)
    lla = np.stack(
        [rng.uniform(-1.5, 1.5, 8), rng.uniform(-3, 3, 8), rng.uniform(-500, 2e4, 8)], -1
    )

    @jax.jit
    def run(lla, lla32):
        batch = jax.vmap(M.geodetic_to_ecef)(lla)
        single = jnp.stack([M.geodetic_to_ecef(lla[i]) for i in range(3)])
        p32 = M.geodetic_to_ecef(lla32)
        return (
            batch,
            single,
            jax.vmap(M.ecef_to_geodetic)(batch),
            p32,
            M.ecef_to_geodetic(p32),
            M.geodetic_to_ned(lla32, lla32),
        )

    batch, single, back, p32, lla_back32, ned32 = run(
        jnp.asarray(lla), jnp.asarray(lla[0], jnp.float32)
    )
    np.testing.assert_allclose(np.asarray(batch[:3]), np.asarray(single), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(back), lla, atol=1e-6)
    assert p32.dtype == lla_back32.dtype == ned32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(p32), np.asarray(batch[0]), rtol=1e-6)


def test_pressure_altitude_sim_filter_round_trip_exact():
    # Regression: the simulator's barometer had its own ISA formula (R = 8.314462618, vs the
    # 8.31432 of jvslam.models), 3 mm off at 187 m and 5 cm at 3 km. One formula now: a
    # simulated pressure converts back to the true MSL height to rounding.
    import dataclasses

    from helpers import small_sim_config

    from jvslam.filters import prepare_ins_measurements
    from jvslam.io import build_replay_steps
    from jvslam.sim import Simulation
    from jvslam.sim._sensors import baro_samples

    cfg = small_sim_config(duration_s=3.0).noise_free()
    h = np.linspace(-300.0, 4000.0, 200)
    t = np.arange(h.shape[0]) * 0.02
    p, _, w = baro_samples(cfg, np.random.default_rng(0), t, h)
    assert np.all(w == 0.0)
    back = np.asarray(M.pressure_to_altitude(jnp.asarray(p), cfg.baro_qnh_pa))
    np.testing.assert_allclose(back, h, rtol=0, atol=1e-9)

    # End to end: simulated flight -> replay -> the INS baro measurement (standard pressure
    # altitude, p0 = 101325 Pa, so fly in a standard atmosphere) == true MSL height.
    cfg = dataclasses.replace(cfg, baro_qnh_pa=101325.0)
    sim = Simulation(cfg)
    ds = sim.dataset()
    steps = build_replay_steps(ds, cfg.t_offset_cam_to_imu, streams=("baro",))
    meas = prepare_ins_measurements(steps, ds.reference_lla)
    ok = np.asarray(meas.baro_valid)
    assert ok.sum() > 10
    t_b = ds.streams["baro"].t_ns[np.asarray(steps.aux["baro"].index)[ok]] * 1e-9
    p_ned, _, _ = sim.trajectory.state_at(t_b - cfg.telemetry_start_s)
    lla = jax.vmap(M.ned_to_geodetic, (0, None))(jnp.asarray(p_ned), jnp.asarray(ds.reference_lla))
    h_msl = np.asarray(lla)[:, 2] - cfg.geoid_sep_m
    np.testing.assert_allclose(np.asarray(meas.baro_alt)[ok], h_msl, rtol=0, atol=1e-6)
