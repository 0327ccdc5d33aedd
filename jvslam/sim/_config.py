"""Every parameter of the simulated flight, with defaults (SI units unless a name says ``_deg``).

``SimConfig`` is a frozen dataclass; ``dataclasses.replace(cfg, seed=3)`` makes variants, and
``to_dict`` / ``from_dict`` round-trip it through JSON (``Dataset.metadata["jvslam.sim.config"]``).
Angles in degrees only where the name says so (they are parameters a user types).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["SimConfig"]


@dataclass(frozen=True)
class SimConfig:
    """Simulated UAV flight: trajectory, scene, camera, telemetry sensors, clocks.

    Frames and clocks follow docs/conventions.md; see docs/simulator.md for a table of every
    field. Telemetry time ``t`` (s) starts at 0 at the beginning of the flight; telemetry
    stamps are ``telemetry_start_s + t`` and camera stamps ``t_cam = t_imu - t_offset_cam_to_imu``.
    """

    # --- global
    seed: int = 0
    duration_s: float = 60.0
    profile: Literal["fixed-wing", "quadcopter"] = "fixed-wing"
    truth_rate_hz: float = 1000.0
    gt_rate_hz: float = 200.0
    """Rate of the logged gt_pose / gt_velocity streams (the 1 kHz truth is interpolated)."""
    telemetry_start_s: float = 20.0
    """Telemetry clock value at t = 0 (the flight controller booted earlier)."""

    # --- reference point (a farm strip south-west of Toulouse, France)
    ref_lat_deg: float = 43.45123
    ref_lon_deg: float = 1.30934
    ref_h_msl_m: float = 187.4
    geoid_sep_m: float = 49.6
    """N at the reference point (EGM96 ~49.6 m there); h = h_msl + N."""

    # --- fixed-wing trajectory
    cruise_speed_mps: float = 15.0
    takeoff_accel_time_s: float = 6.0
    """Ground roll: speed ramps from 0 to cruise speed over this time (septic smoothstep)."""
    liftoff_time_s: float = 4.2
    climb_rate_mps: float = 3.5
    cruise_alt_m: float = 95.0
    """Cruise height above the take-off point (terrain varies around it)."""
    turn_radius_m: float = 70.0
    turn_transition_m: float = 30.0
    """Arc length over which the curvature changes (septic smoothstep: no jumps in angular rate)."""
    climbout_leg_m: float = 160.0
    leg_m: float = 220.0
    initial_heading_deg: float = 32.0
    angle_of_attack_deg: float = 3.5
    alt_wave_mps: float = 0.8
    """Amplitude of a slow vertical-speed oscillation in cruise (period ``alt_wave_period_s``)."""
    alt_wave_period_s: float = 27.0
    turbulence_deg: float = 0.8
    """RMS of smooth random roll/pitch/yaw wobble (sum of sinusoids 0.2-1.6 Hz) in the air."""

    # --- quadcopter trajectory
    quad_alt_m: float = 40.0
    quad_leg_m: float = 60.0
    quad_speed_mps: float = 5.0
    quad_hover_s: float = 3.0

    # --- scene
    terrain_size_m: float = 4096.0
    """Side of the periodic square terrain tile (m); textures and heights wrap around."""
    texel_m: float = 4.0
    """Macro texture resolution (field patchwork, roads, trees), m per texel (0.125 * 2^k)."""
    height_spacing_m: float = 4.0
    hill_sigma_m: float = 9.0
    hill_scale_m: float = 180.0
    tree_height_m: float = 4.0
    field_size_m: float = 110.0
    runway_flat_radius_m: float = 140.0
    visibility_m: float = 3500.0
    """Haze: a fraction ``1 - exp(-range / visibility)`` of the colour is the haze colour."""
    max_range_m: float = 9000.0

    # --- camera (truth)
    width: int = 640
    height: int = 480
    fx: float = 522.4
    fy: float = 521.7
    cx: float = 323.8
    cy: float = 236.1
    distortion_model: Literal["radtan", "radial"] = "radtan"
    distortion: tuple[float, ...] = (-0.112, 0.031, 0.0007, -0.0004, -0.003)
    """radtan: OpenCV [k1, k2, p1, p2, k3]; radial: RT-SLAM k1..kn."""
    mount_rpy_deg: tuple[float, float, float] = (2.3, -12.7, 0.8)
    """Camera mount attitude relative to the body, ZYX Euler (roll, pitch, yaw) in degrees:
    R_body_from_cam = Rz(yaw) Ry(pitch) Rx(roll) @ R_body_from_camforward; negative pitch looks
    down."""
    p_cam_in_body: tuple[float, float, float] = (0.12, 0.01, 0.04)
    t_offset_cam_to_imu: float = 0.2371
    """t_imu = t_cam + offset (s)."""
    fps_mean: float = 18.3
    frame_interval_min_s: float = 0.030
    frame_interval_max_s: float = 0.100
    exposure_s: float = 0.004
    motion_blur_subframes: int = 1
    """1 = no motion blur; n > 1 averages n renders over ``exposure_s``."""
    supersample: int = 1
    """Rays per pixel side (odd): each pixel averages ``supersample**2`` rays, which removes
    the far-field aliasing near the horizon (every flow method erred there by ~0.5 px with
    one ray per pixel, docs/simulator.md); ~``supersample**2`` x the render time."""
    gain_drift: float = 0.06
    """Amplitude of the slow exposure/gain drift (relative)."""
    pixel_noise: float = 1.2
    """Gaussian sensor noise (DN, 0..255) added before quantisation."""
    jpeg_quality: int = 85

    # --- nominal calibration a user would start from (written to camera_info)
    nominal_focal_scale: float = 1.025
    nominal_distortion: tuple[float, ...] = (-0.08, 0.0, 0.0, 0.0, 0.0)

    # --- IMU (1 kHz internally, averaged to the log rate)
    imu_rate_hz: float = 1000.0
    imu_log_rate_hz: float = 200.0
    """Logged rate; each logged sample is the mean of the 1 kHz samples of its interval
    (e.g. 33.333 for a sample every 30 ms). Must divide imu_rate_hz into whole samples."""
    gyro_noise_density: float = 2.0e-4
    """rad/s/sqrt(Hz)."""
    accel_noise_density: float = 3.0e-3
    """m/s^2/sqrt(Hz)."""
    gyro_bias_sigma: float = 0.006
    """rad/s, initial bias drawn per axis."""
    accel_bias_sigma: float = 0.08
    """m/s^2."""
    gyro_bias_walk: float = 2.0e-5
    """rad/s^2/sqrt(Hz)."""
    accel_bias_walk: float = 4.0e-4
    """m/s^3/sqrt(Hz)."""

    # --- magnetometer
    mag_rate_hz: float = 50.0
    mag_field_ned_t: tuple[float, float, float] = (23.9e-6, 0.63e-6, 39.9e-6)
    """Earth field (T) in NED near the reference point (WMM: 46.5 uT, inclination 59 deg)."""
    mag_noise_t: float = 0.3e-6
    mag_hard_iron_sigma_t: float = 1.5e-6

    # --- barometer
    baro_rate_hz: float = 25.0
    baro_qnh_pa: float = 101780.0
    """Sea-level pressure of the day (Pa)."""
    baro_weather_sigma_pa: float = 25.0
    baro_weather_tau_s: float = 300.0
    baro_noise_pa: float = 3.0
    baro_temperature_k: float = 291.0

    # --- GPS
    gps_rate_hz: float = 10.0
    gps_sigma_h_m: float = 2.5
    gps_sigma_v_m: float = 4.5
    gps_tau_s: float = 90.0
    gps_white_m: float = 0.25
    gps_vel_noise_mps: float = 0.08
    gps_vel_vertical_factor: float = 1.8
    """The down axis' GPS velocity noise is ``gps_vel_noise_mps`` times this (VDOP > HDOP)."""
    gps_time_of_week_s: float = 389_213.6
    """Receiver GPS time of week at t = 0 (the receiver reports whole seconds)."""

    # --- flight controller EKF outputs
    fc_rate_hz: float = 50.0
    fc_att_sigma_deg: tuple[float, float, float] = (0.8, 0.8, 1.8)
    fc_att_tau_s: float = 20.0
    fc_att_model: str = "gauss_markov"
    """FC attitude error model (``jvslam.sim._sensors.fc_attitude_error``): "gauss_markov"
    (default: first-order Gauss-Markov, std ``fc_att_sigma_deg``, ``fc_att_tau_s``; locally a
    random walk of ``sigma sqrt(2 / tau)``) or "lowpass" (the same slow amplitude, smooth at
    short lags as a real FC's gyro-propagated estimate: the Gauss-Markov process low-passed by
    ``fc_att_lowpass_s`` + a fast random-walk part + white; measured on PX4 logs,
    docs/calibration.md "Attitude-only telemetry against a real FC's attitude noise")."""
    fc_att_lowpass_s: float = 20.0
    """"lowpass" model: time constant (s) of the first-order low-pass on the slow part."""
    fc_att_walk_rad_per_sqrt_s: tuple[float, float, float] = (3.0e-4, 3.0e-4, 7.0e-4)
    """"lowpass" model: fast part, a random walk (rad/sqrt(s)) below ``fc_att_walk_tau_s``."""
    fc_att_walk_tau_s: float = 1.0
    """"lowpass" model: correlation time (s) of the fast part (the FC's correction time)."""
    fc_att_white_rad: tuple[float, float, float] = (7.0e-5, 7.0e-5, 7.0e-5)
    """"lowpass" model: white error per FC sample (rad)."""
    fc_pos_smooth_s: float = 2.0
    fc_pos_noise_m: float = 0.05
    fc_vel_sigma_mps: float = 0.12
    fc_vel_tau_s: float = 3.0

    def __post_init__(self) -> None:
        if self.duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if self.profile not in ("fixed-wing", "quadcopter"):
            raise ValueError(f"profile must be 'fixed-wing' or 'quadcopter', got {self.profile!r}")
        if self.distortion_model not in ("radtan", "radial"):
            raise ValueError(
                f"distortion_model must be radtan or radial: {self.distortion_model!r}"
            )
        if self.distortion_model == "radtan" and len(self.distortion) != 5:
            raise ValueError("radtan distortion needs 5 coefficients [k1, k2, p1, p2, k3]")
        ratio = self.imu_rate_hz / self.imu_log_rate_hz
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(
                f"imu_rate_hz / imu_log_rate_hz must be a whole number, got {ratio:.4f}"
            )
        if self.truth_rate_hz != self.imu_rate_hz:
            raise ValueError("truth_rate_hz must equal imu_rate_hz (IMU samples the truth grid)")
        if not 0 < self.frame_interval_min_s < 1.0 / self.fps_mean < self.frame_interval_max_s:
            raise ValueError("need frame_interval_min_s < 1/fps_mean < frame_interval_max_s")
        k = math.log2(self.texel_m / 0.125) if self.texel_m > 0 else -1.0
        if k < 0 or abs(k - round(k)) > 1e-9:
            raise ValueError(
                f"texel_m must be 0.125 * 2^k m (0.125, 0.25, ..., 4, 8), got {self.texel_m}"
            )
        if self.motion_blur_subframes < 1:
            raise ValueError("motion_blur_subframes must be >= 1")
        if self.supersample < 1 or self.supersample % 2 == 0:
            raise ValueError(f"supersample must be an odd number >= 1, got {self.supersample}")
        if self.fc_att_model not in ("gauss_markov", "lowpass"):
            raise ValueError(
                f"fc_att_model must be 'gauss_markov' or 'lowpass', got {self.fc_att_model!r}"
            )
        if self.fc_att_lowpass_s <= 0 or self.fc_att_walk_tau_s <= 0:
            raise ValueError("fc_att_lowpass_s and fc_att_walk_tau_s must be > 0")

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible dict (tuples become lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SimConfig:
        """Inverse of ``to_dict``; unknown keys raise ValueError."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(names)
        if unknown:
            raise ValueError(f"unknown SimConfig fields: {sorted(unknown)}")
        kw = {}
        for k, v in d.items():
            kw[k] = tuple(v) if isinstance(v, list) else v
        return cls(**kw)

    def noise_free(self) -> SimConfig:
        """The same flight with every sensor noise, bias, drift and error set to zero."""
        return dataclasses.replace(
            self,
            gain_drift=0.0,
            pixel_noise=0.0,
            gyro_noise_density=0.0,
            accel_noise_density=0.0,
            gyro_bias_sigma=0.0,
            accel_bias_sigma=0.0,
            gyro_bias_walk=0.0,
            accel_bias_walk=0.0,
            mag_noise_t=0.0,
            mag_hard_iron_sigma_t=0.0,
            baro_weather_sigma_pa=0.0,
            baro_noise_pa=0.0,
            gps_sigma_h_m=0.0,
            gps_sigma_v_m=0.0,
            gps_white_m=0.0,
            gps_vel_noise_mps=0.0,
            fc_att_sigma_deg=(0.0, 0.0, 0.0),
            fc_att_walk_rad_per_sqrt_s=(0.0, 0.0, 0.0),
            fc_att_white_rad=(0.0, 0.0, 0.0),
            fc_pos_noise_m=0.0,
            fc_vel_sigma_mps=0.0,
        )
