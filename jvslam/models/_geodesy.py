"""WGS84 geodesy: geodetic <-> ECEF <-> local NED, geoid separation, ISA barometric altitude,
normal gravity.

Geodetic coordinates are ``lla = [lat (rad), lon (rad), h (m above the WGS84 ellipsoid)]``
(docs/conventions.md). All functions are single-example, pure, jit/vmap-able, differentiable and
follow the input dtype.

Precision: ECEF coordinates are ~6.4e6 m, so float32 resolves them only to ~0.5 m and float32
latitudes to ~0.4 m. Convert GNSS fixes to NED in float64 at the I/O edge (numpy or jax with x64)
when centimetres matter; inside float32 filters work in NED.

Heights (where receivers disagree): ROS ``sensor_msgs/NavSatFix.altitude`` is height above the
WGS84 *ellipsoid*; NMEA GGA field 9 is altitude above *mean sea level* (geoid) with the geoid
separation N in field 11, so ``h = h_msl + N``; MAVLink ``GPS_RAW_INT.alt`` is MSL and
``alt_ellipsoid`` is ellipsoidal. Use :func:`ellipsoid_from_msl` / :func:`msl_from_ellipsoid`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jvslam._numerics import safe_norm

Array = jax.Array

__all__ = [
    "WGS84_A",
    "WGS84_F",
    "WGS84_B",
    "WGS84_E2",
    "WGS84_EP2",
    "WGS84_GM",
    "WGS84_OMEGA",
    "STANDARD_GRAVITY",
    "ISA_LAPSE_K_PER_M",
    "geodetic_to_ecef",
    "ecef_to_geodetic",
    "R_ned_from_ecef",
    "ecef_to_ned",
    "ned_to_ecef",
    "geodetic_to_ned",
    "ned_to_geodetic",
    "msl_from_ellipsoid",
    "ellipsoid_from_msl",
    "pressure_to_altitude",
    "altitude_to_pressure",
    "normal_gravity",
    "gravity_ned",
]

WGS84_A = 6378137.0  #: semi-major axis (m)
WGS84_F = 1.0 / 298.257223563  #: flattening
WGS84_B = WGS84_A * (1.0 - WGS84_F)  #: semi-minor axis (m), 6356752.314245...
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  #: first eccentricity squared
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  #: second eccentricity squared
WGS84_GM = 3.986004418e14  #: Earth's gravitational constant (m^3/s^2)
WGS84_OMEGA = 7.292115e-5  #: Earth rotation rate (rad/s)
STANDARD_GRAVITY = 9.80665  #: g0 (m/s^2), used by the ISA atmosphere

# Somigliana normal gravity (NIMA TR8350.2, 3rd ed., eq. 4-1 and 4-3)
_GAMMA_E = 9.7803253359  # normal gravity at the equator (m/s^2)
_SOMIGLIANA_K = 0.00193185265241
_WGS84_M = 0.00344978650684  # omega^2 a^2 b / GM

# ISA troposphere (ICAO Doc 7488, valid below 11 km)
_ISA_LAPSE = 0.0065  # K/m
ISA_LAPSE_K_PER_M = _ISA_LAPSE  #: ISA temperature lapse rate (K/m), troposphere
_ISA_R = 8.31432  # J/(mol K), the value the ISA / US Standard Atmosphere 1976 tables use
_ISA_M = 0.0289644  # kg/mol
_ISA_EXP = _ISA_R * _ISA_LAPSE / (STANDARD_GRAVITY * _ISA_M)  # 0.190263...


def _ftype(x: Array):
    """Floating dtype of x (weakly typed float64 stays float64; ints become float32)."""
    dt = jnp.asarray(x).dtype
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.dtype(jnp.float32)


def _c(x: Array, value: float) -> Array:
    return jnp.asarray(value, dtype=_ftype(x))


def geodetic_to_ecef(lla: Array) -> Array:
    """ECEF position (m) of ``lla = [lat rad, lon rad, h m above ellipsoid]`` (closed form)."""
    lat, lon, h = lla[..., 0], lla[..., 1], lla[..., 2]
    sl, cl = jnp.sin(lat), jnp.cos(lat)
    n = _c(lat, WGS84_A) / jnp.sqrt(1.0 - _c(lat, WGS84_E2) * sl * sl)
    return jnp.stack(
        [
            (n + h) * cl * jnp.cos(lon),
            (n + h) * cl * jnp.sin(lon),
            (n * (1.0 - _c(lat, WGS84_E2)) + h) * sl,
        ],
        axis=-1,
    )


def ecef_to_geodetic(p_ecef: Array, iterations: int = 3) -> Array:
    """``[lat rad, lon rad, h m]`` of an ECEF point (m).

    Bowring's method (Bowring 1976, "Transformation from spatial to geographical coordinates")
    iterated a fixed number of times on the parametric latitude: one iteration is < 0.1 mm for
    |h| < 10 km, three are exact to float64 rounding up to ~1000 km. Height from
    ``h = p cos(lat) + z sin(lat) - a sqrt(1 - e2 sin^2 lat)``, which is well conditioned at the
    poles. Finite values and gradients at the poles (longitude 0 on the axis) and on the equator.
    """
    x, y, z = p_ecef[..., 0], p_ecef[..., 1], p_ecef[..., 2]
    a, b = _c(x, WGS84_A), _c(x, WGS84_B)
    e2, ep2 = _c(x, WGS84_E2), _c(x, WGS84_EP2)
    p = safe_norm(p_ecef[..., :2])
    on_axis = p <= 0.0
    lon = jnp.arctan2(jnp.where(on_axis, 0.0, y), jnp.where(on_axis, 1.0, x))
    # atan2(z, (1-f) p) is singular only at the Earth's centre (not a valid input); guard it anyway
    centre = on_axis & (z == 0.0)
    zs = jnp.where(centre, 1.0, z)
    beta = jnp.arctan2(zs, (b / a) * p)
    lat = beta
    for _ in range(iterations):
        sb, cb = jnp.sin(beta), jnp.cos(beta)
        lat = jnp.arctan2(zs + ep2 * b * sb**3, p - e2 * a * cb**3)
        beta = jnp.arctan2((b / a) * jnp.sin(lat), jnp.cos(lat))
    sl, cl = jnp.sin(lat), jnp.cos(lat)
    h = p * cl + z * sl - a * jnp.sqrt(1.0 - e2 * sl * sl)
    return jnp.stack([jnp.where(centre, 0.0, lat), lon, h], axis=-1)


def R_ned_from_ecef(lat: Array, lon: Array) -> Array:
    """Rotation (3, 3) mapping ECEF vectors into the local NED frame at (lat, lon) (rad)."""
    sl, cl, so, co = jnp.sin(lat), jnp.cos(lat), jnp.sin(lon), jnp.cos(lon)
    zero = jnp.zeros_like(sl)
    return jnp.stack(
        [
            jnp.stack([-sl * co, -sl * so, cl], -1),
            jnp.stack([-so, co, zero], -1),
            jnp.stack([-cl * co, -cl * so, -sl], -1),
        ],
        axis=-2,
    )


def ecef_to_ned(p_ecef: Array, ref_lla: Array) -> Array:
    """Point (m, ECEF) in the NED frame whose origin is the geodetic point ``ref_lla``."""
    p0 = geodetic_to_ecef(ref_lla)
    return R_ned_from_ecef(ref_lla[..., 0], ref_lla[..., 1]) @ (p_ecef - p0)


def ned_to_ecef(p_ned: Array, ref_lla: Array) -> Array:
    """Inverse of :func:`ecef_to_ned`."""
    p0 = geodetic_to_ecef(ref_lla)
    R = R_ned_from_ecef(ref_lla[..., 0], ref_lla[..., 1])
    return p0 + jnp.swapaxes(R, -1, -2) @ p_ned


def geodetic_to_ned(lla: Array, ref_lla: Array) -> Array:
    """``lla`` (rad, rad, m above ellipsoid) as a point in the NED frame at ``ref_lla`` (m).

    Exact (not a flat-Earth approximation): a point 1 km due north on the ellipsoid is
    ~(1000, 0, +0.078) m because the tangent plane leaves the curved surface.
    """
    return ecef_to_ned(geodetic_to_ecef(lla), ref_lla)


def ned_to_geodetic(p_ned: Array, ref_lla: Array) -> Array:
    """Inverse of :func:`geodetic_to_ned`: ``[lat rad, lon rad, h m]``."""
    return ecef_to_geodetic(ned_to_ecef(p_ned, ref_lla))


def msl_from_ellipsoid(h: Array, geoid_sep: Array) -> Array:
    """Height above mean sea level from height above the ellipsoid: ``h_msl = h - N``.

    ``geoid_sep`` N (m) is the geoid height above the ellipsoid (NMEA GGA field 11). NavSatFix
    altitude is ellipsoidal ``h``; GGA altitude (field 9) is already ``h_msl``.
    """
    return h - geoid_sep


def ellipsoid_from_msl(h_msl: Array, geoid_sep: Array) -> Array:
    """Height above the WGS84 ellipsoid from MSL altitude: ``h = h_msl + N`` (NMEA GGA -> h)."""
    return h_msl + geoid_sep


def pressure_to_altitude(
    p_pa: Array, p0: float | Array = 101325.0, T0: float | Array = 288.15
) -> Array:
    """ISA pressure altitude (m) from static pressure ``p_pa`` (Pa), troposphere (< 11 km).

    ``h = T0 / L * (1 - (p / p0) ** (R L / (g0 M)))`` with L = 6.5 K/km (ICAO standard
    atmosphere). ``p0`` (Pa) and ``T0`` (K) are the pressure and temperature at h = 0: the
    defaults give standard pressure altitude; use the QNH or the take-off pressure for height
    above sea level or above take-off. Pressures <= 0 are clamped (finite result).

    The only ISA formula in jvslam: the simulator's barometer (``jvslam.sim``) uses
    :func:`altitude_to_pressure`, so a simulated pressure converts back to its height exactly.
    """
    p = jnp.asarray(p_pa)
    ratio = jnp.maximum(p / p0, 1e-6)
    return (T0 / _ISA_LAPSE) * (1.0 - ratio**_ISA_EXP)


def altitude_to_pressure(
    h: Array, p0: float | Array = 101325.0, T0: float | Array = 288.15
) -> Array:
    """Inverse of :func:`pressure_to_altitude`: ISA static pressure (Pa) at altitude ``h`` (m)."""
    h = jnp.asarray(h)
    base = jnp.maximum(1.0 - _ISA_LAPSE * h / T0, 1e-6)
    return p0 * base ** (1.0 / _ISA_EXP)


def normal_gravity(lat: Array, h: Array) -> Array:
    """WGS84 normal gravity magnitude (m/s^2) at geodetic latitude ``lat`` (rad), height ``h`` (m).

    Somigliana's closed formula on the ellipsoid with the second-order free-air height
    correction (NIMA TR8350.2, 3rd ed., eqs. 4-1 and 4-3). Includes the centrifugal part, i.e.
    it is what a static accelerometer measures (magnitude), along the ellipsoid normal (down).
    """
    s2 = jnp.sin(lat) ** 2
    g0 = _c(lat, _GAMMA_E) * (1.0 + _SOMIGLIANA_K * s2) / jnp.sqrt(1.0 - _c(lat, WGS84_E2) * s2)
    a, f, m = WGS84_A, WGS84_F, _WGS84_M
    return g0 * (1.0 - 2.0 / a * (1.0 + f + m - 2.0 * f * s2) * h + 3.0 / (a * a) * h * h)


def gravity_ned(lat: Array, h: Array) -> Array:
    """Normal gravity vector in the local NED frame: ``[0, 0, normal_gravity(lat, h)]``."""
    g = normal_gravity(lat, h)
    z = jnp.zeros_like(g)
    return jnp.stack([z, z, g], axis=-1)
