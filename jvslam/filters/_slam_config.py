"""Configuration of the EKF-SLAM (:class:`SlamConfig`) and the camera calibration it uses.

Every field has a unit and a sentence; the defaults are for a small UAV outdoors (640x480
forward camera at ~18 fps, 10-100 m above fields). ``SlamConfig.to_toml`` / ``from_toml``
give the file form (what RT-SLAM's estimation.cfg / setup.cfg held).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["SlamConfig", "CameraCalibration", "DEPTH_PRIORS"]

DEPTH_PRIORS = ("ground", "single")
MOTION_MODELS = ("auto", "inertial", "constant_velocity")
MATCHERS = ("host", "xla")
LANDMARK_JACOBIANS = ("current", "first", "converged")


@dataclasses.dataclass(frozen=True)
class SlamConfig:
    """EKF-SLAM settings (static: a change recompiles; one compilation per configuration).

    Map:
        map_capacity: landmark slots L in the EKF state (6 states each; n = 23 + 6 L).
        persistent_capacity: size M of the persistent map outside the covariance
            (Euclidean estimate, 3x3 marginal, patch); a ring buffer, oldest overwritten.
        max_new_per_step: at most this many new landmarks are initialised per frame.
        max_reactivate_per_step: at most this many persistent landmarks re-enter per frame.
        grid_cols, grid_rows: image grid for initialisation; a new landmark only in a cell
            without a visible landmark.
        init_margin_px: new landmarks at least this far from the image border (px).
        min_separation_px: new landmarks at least this far from every predicted landmark (px).
    Measurement and search:
        pixel_sigma: std of a matched pixel (px) in the EKF measurement noise. The matcher's
            error against the simulator's truth is 0.2-1 px median, 2-3 px at the 90th
            percentile; 2 px gave the better position and attitude on the 30 s flight
            (1 px: ATE 0.46 m, attitude worse than the INS; 2 px: 0.38 m, 2.08 deg).
        patch_size: side of the stored RGB patch (px, odd), matched by ZNCC.
        max_search: at most this many visible landmarks are searched per frame (the most
            uncertain first, MonoSLAM's information order); 0 switches the visual update off
            (prediction and map management still run: an ablation).
        max_update: at most this many RANSAC inliers enter the EKF update per frame (the
            most uncertain first); the update costs O(n^2 max_update).
        n_sigma: search region = the n_sigma ellipse of the 2x2 innovation covariance.
        search_radius_px: the search box is clipped to this half-size (px); a landmark whose
            ``n_sigma`` ellipse exceeds ``kill_search_px`` is deleted (unbounded search area).
        kill_search_px: see above (px).
        min_zncc: a match needs a ZNCC score of at least this (-1..1).
        matcher: active-search implementation, ``"host"`` (``cv2.matchTemplate`` through a
            host callback) or ``"xla"`` (the same search inside the compiled step,
            ``match_patches_xla``); same matches (docs/slam.md, "In-scan matcher").
        gate_chi2: per-match Mahalanobis gate on the pixel innovation (2 dof; 13.8 = 0.999).
        ransac_threshold_px: 1-point RANSAC inlier threshold on the residual after the
            hypothesis' update (px, Civera et al. 2010).
        rescue_chi2: second RANSAC stage (Civera et al. 2010): matches outside the consensus
            whose innovation, re-predicted after the inlier update, passes this 2-dof
            Mahalanobis gate enter a second update (e.g. 9.21 = 0.99); 0 (default) disables it:
            on the 30 s default flight it admitted inconsistent matches (NIS of the GPS velocity
            x30).
        min_ransac_support: a RANSAC hypothesis must explain at least this many matches,
            otherwise no visual update is made in the frame. 5: on the 30 s flight a
            consensus of 2-3 among 10-20 matches (new landmarks during the climb) pulled the
            pitch 1 deg off at 0.3 deg std; with 5 the attitude error fell from 1.06 to 0.94
            deg and the pose NEES was inside its 95 % band 100 % of the time (58 % with 2).
    Landmarks:
        depth_prior: ``"ground"`` (rays below the horizon: inverse depth from the camera
            height over a ground plane, with ``ground_sigma_m``; above: the single guess) or
            ``"single"`` (Civera's one guess for every ray: rho in [0, 1/d_min] at 2 sigma).
        d_min_m: nearest landmark distance considered at initialisation (m).
        ground_sigma_m: std of the ground height around the plane (hills, trees) (m).
        ground_prior_centre: where the ground prior's inverse depth is centred:
            ``"interval"`` the midpoint of ``[dn / (h + 2 s), dn / (h - 2 s)]`` (before session
            12; ``dn h / (h^2 - 4 s^2)``, i.e. the ground far too near while the UAV is low:
            a third of the true distance at 20 m above the runway); ``"plane"`` the mean of
            ``dn / (h + e)``, ``e ~ N(0, s^2)``, to second order, ``dn / h (1 + s^2 / h^2)``,
            clipped to the interval. The width (``sigma_rho``, a quarter of the interval) is
            the same in both.
        ground_prior_jacobian: what a new landmark's covariance knows of the ground-plane
            prior's dependence on the camera pose (the prior's inverse depth is ``dn / h``,
            ``dn`` the downward component of the ray as the estimated attitude sees it, ``h``
            the camera height above the plane): ``"none"`` the inverse depth is independent
            of the pose error (before session 12); ``"attitude"`` its dependence on the
            attitude, mount and focal states enters the initialisation Jacobian (the height
            above the plane stays independent of the absolute altitude error: the plane
            follows the landmarks); ``"pose"`` the position too (the plane fixed in NED).
        ground_plane_state: the plane's height is a filter state (NED down, m) instead of a
            running mean of converged landmarks: it starts ``initial_agl_m`` below the body
            sharing the initial altitude's error (std ``initial_agl_sigma_m`` besides),
            follows a random walk of ``ground_walk_m_per_sqrt_km`` (m per sqrt(km) flown
            horizontally: the terrain changes under the view), and each new landmark's
            initialisation Jacobian takes the plane and the whole pose (ground_prior_jacobian
            is then ignored), so the landmarks' observations correct the plane and a plane
            error is one error shared by every landmark it placed, not a fresh one each.
        initial_agl_m: height of the body above the ground plane at the first step (m;
            0.5 for a take-off from the ground; set it for a log that starts in the air);
            the plane follows the converged landmarks.
        min_vision_agl_m: vision (search, update, new landmarks) only while the camera is at
            least this high above the ground plane (m); below, the step sets
            ``LOW_ALTITUDE``. On the take-off roll the ground 1-5 m ahead breaks the
            landmark model (``d_min_m``, the depth prior): on the 30 s flight, vision from
            the first frame turned a +4.5 deg initial yaw error into -3.0 deg at 0.7 deg
            std during the roll. 0 = always (indoor flights, EuRoC).
        landmark_jacobian: where the visual measurement Jacobians take a landmark's
            coordinates (the prediction always uses the current estimate): ``"current"`` the
            current estimate (the classic EKF, before session 13); ``"first"`` its first
            estimate (first-estimate Jacobians, Huang, Mourikis & Roumeliotis 2008: every
            observation of a landmark is linearised at the same point, so the stacked
            Jacobians do not gain information along directions no single observation sees,
            e.g. the global yaw); ``"converged"`` the current estimate while the landmark is
            an inverse-depth point (its first depth is the prior's), frozen at the Euclidean
            point it is converted to (and at its stored point on re-entry). The robot part
            is the propagated estimate in all modes.
        fej_relinearise_px: with ``landmark_jacobian != "current"``, a landmark whose
            prediction at the frozen point is more than this far (px) from its prediction at
            the current estimate is linearised at the current estimate from then on (the
            frozen point has become a bad linearisation); 0 never re-linearises.
        reparam_threshold: inverse depth -> Euclidean when the linearity index is below this
            (Civera et al. 2008: 0.1).
            A landmark whose own variances turn negative or non-finite (rounding in a badly
            conditioned covariance) is deleted.
        kill_ratio: delete after ``kill_min_searches`` searches when matched/searched < this.
        kill_min_searches: see above.
        out_of_view_steps: a landmark not predicted visible for this many frames leaves the
            EKF (to the persistent map if matched >= ``persist_min_matches`` times).
        persist_min_matches: see above.
        reentry_inflation: factor on the stored 3x3 marginal covariance at re-entry
            (cross-correlations with the robot are lost there; > 1 compensates).
        reentry: ``"independent"`` (the stored marginal, no cross-covariance: the landmark
            re-enters as independent absolute information) or ``"relative"`` (the landmark
            shares the robot's current absolute position error: ``l = p + n``, ``n`` of the
            inflated stored marginal, so it informs the pose relative to the map only).
            ``"relative"`` instead of ``"independent"``: on a 5-minute flight (seed 101) the
            position NEES mean fell from 2336 to 9.3 and the aligned position error from 1.68
            to 1.32 m.
            ``"relative_pose"``: the landmark shares the robot's current pose error
            (``l = p + R(q) u``, ``u`` fixed in the body frame, plus the same ``n``), so it
            informs neither the absolute position nor the absolute attitude; measured worse
            than ``"relative"`` (seed 101: attitude 0.39 -> 0.67 deg). See docs/slam.md, "Map
            beyond the covariance" and "Pose NEES on 5-minute flights (session 11)".
            ``"map_frame"`` (default since session 13): as ``"relative"``, plus one attitude
            error ``m`` (3, body-free
            NED rotation vector) shared by every landmark that re-enters (``l = p + Exp(m)
            (l_s - p_hat) + n``): the stored map's common attitude error, which independent
            marginals average away (20 re-entered landmarks then claim the stored yaw 4.5x
            better than any one of them knew it). ``m`` is a consider (Schmidt) state: zero
            mean, covariance ``map_att_sigma_deg`` never reduced by the updates (its
            cross-covariances are), so re-entries inform the attitude relative to the stored
            map, and the absolute attitude no better than ``map_att_sigma_deg``. On eight
            5-minute flights the pose NEES was inside its 95 % band 69-100 % of the time
            (``"relative"``: 22-100 %; seeds 104 / 107 / 101: 22 -> 86, 64 -> 89, 43 -> 69 %).
        map_att_sigma_deg: std (deg; roll, pitch, yaw about NED) of the stored map's common
            attitude error with ``reentry = "map_frame"``. 0.2 / 0.2 / 0.3: about the attitude
            the filter holds when the landmarks are mapped (its own claimed std 0.1-0.2 deg,
            a measured error of 0.2-0.5 deg); 0.5 deg of yaw let seed 106's yaw wander
            (pose NEES in band 76 %, 91 % at 0.3 deg).
    Image checks:
        min_image_std: frames whose RGB std (0..1) is below this are unusable (black, flat).
        frozen_threshold: frames whose mean absolute change from the previous frame is below
            this (0..1) are frozen (a repeated frame) and not used.
    Robot motion:
        motion_model: ``"inertial"`` (strapdown through the IMU samples), ``"constant_velocity"``
            (MonoSLAM's constant linear and angular velocity, for flights without an IMU: the
            state gains the body angular rate ``w``; GPS velocity, FC attitude, magnetometer
            and the camera observe it) or ``"auto"`` (inertial when the replay has IMU
            samples, else constant velocity; ``run_slam`` resolves it).
        cv_sigma_accel: constant-velocity model's white linear acceleration (m/s^2/sqrt(Hz),
            NED): a small UAV's turns and gusts.
        cv_sigma_alpha: its white angular acceleration (rad/s^2/sqrt(Hz), body).
        cv_rate_sigma_dps: initial std of the angular rate (deg/s per axis).
    Telemetry (each optional: all False = visual-inertial mode):
        use_gps, use_gps_vel, use_attitude, use_baro: fuse that sensor.
        use_mag: fuse the three-axis magnetometer (``mag`` stream) with a field and hard-iron
            calibration (``jvslam run`` fits both on the flight:
            :func:`jvslam.calibration.calibrate_magnetometer`), but only where no FC attitude
            is fused: the flight controller's attitude already contains its own
            magnetometer, and fusing both counts that information twice.
        mag_with_attitude: fuse the magnetometer next to the FC attitude anyway.
        fc_attitude_error_state: model the flight controller's attitude error as a robot
            state (3, body side) following a first-order Gauss-Markov process of std
            ``fc_att_error_sigma_deg`` (roll, pitch, yaw; deg) and correlation time
            ``fc_att_error_tau_s`` (s), plus white noise ``fc_att_white_sigma`` (rad), instead
            of white noise ``ins_sigma_attitude`` (the INS's model). On by default: fusing
            a slowly wandering attitude as white noise at the telemetry rate made the
            attitude std 0.2 deg for a 1.5 deg error (telemetry only, 5-minute flight;
            with the state 0.45 deg error at a consistent std), see docs/slam.md.
        baro_bias_from_fix: the initial barometer bias (first baro altitude + the first GPS
            fix's down position) shares that fix's altitude error in the initial covariance
            (:func:`jvslam.filters.initial_ins_belief`; the INS-only comparison of
            ``jvslam run`` uses the same). False (default): an independent 5 m std, with
            which the first baro update counts the fix's altitude twice and the absolute
            altitude stays over-confident; True makes the position NEES consistent but cost
            aligned position error and attitude on 5 of 6 simulated flights (docs/slam.md,
            "Pose NEES on 5-minute flights (session 11)").
        ins_*: noise levels of :class:`jvslam.filters.InsNoise` (same names and units).
    Camera mount:
        mount_error_state: estimate a small correction ``d`` (3, rad, body side) of the
            camera mount rotation online: ``v_cam = R_cam_from_body Exp(d) v_body``, a
            constant state with prior std ``mount_error_sigma_deg`` (0.5) per axis, observed by
            the pixel measurements through its own Jacobian block (as OpenVINS refines
            camera extrinsics). A calibrated mount is only known to a fraction of a degree
            (flight calibration: 0.3-0.7 deg on held-out seeds) and an unmodelled 0.5 deg
            makes the attitude over-confident; see docs/slam.md, "Online mount refinement".
        focal_error_state: estimate the log of a scale ``s`` on fx, fy online (constant
            state, prior std ``log1p(focal_error_sigma)``): a nominal lens is often a few
            percent off (the simulator's camera_info: 2.5 %), 8 px at the image edge.
        k1_error_state: with ``focal_error_state``, also a correction of the first
            distortion coefficient (radtan / radial / fisheye k1; prior std
            ``k1_error_sigma``). Off by default: on the 30 s flight with the simulator's
            nominal lens (focal 2.5 % long, k1 -0.08 for -0.112 and k2 0) it found an
            effective k1 (-0.040 +- 0.002 for a -0.032 k1 error, absorbing the missing k2)
            but the attitude error did not fall (0.92 -> 0.98 deg; docs/slam.md).
    """

    map_capacity: int = 100
    persistent_capacity: int = 2048
    max_new_per_step: int = 6
    max_reactivate_per_step: int = 4
    grid_cols: int = 8
    grid_rows: int = 6
    init_margin_px: float = 20.0
    min_separation_px: float = 20.0
    pixel_sigma: float = 2.0
    patch_size: int = 11
    max_search: int = 64
    max_update: int = 24
    n_sigma: float = 3.0
    search_radius_px: int = 24
    kill_search_px: float = 80.0
    min_zncc: float = 0.8
    matcher: str = "host"
    gate_chi2: float = 13.8
    ransac_threshold_px: float = 2.5
    min_ransac_support: int = 5
    rescue_chi2: float = 0.0
    depth_prior: str = "ground"
    d_min_m: float = 5.0
    ground_sigma_m: float = 8.0
    ground_prior_jacobian: str = "none"
    ground_prior_centre: str = "interval"
    ground_plane_state: bool = False
    ground_walk_m_per_sqrt_km: float = 5.0
    initial_agl_sigma_m: float = 0.5
    initial_agl_m: float = 0.5
    min_vision_agl_m: float = 5.0
    reparam_threshold: float = 0.1
    landmark_jacobian: str = "current"
    fej_relinearise_px: float = 5.0
    kill_ratio: float = 0.5
    kill_min_searches: int = 10
    out_of_view_steps: int = 10
    persist_min_matches: int = 5
    reentry_inflation: float = 2.0
    reentry: str = "map_frame"
    map_att_sigma_deg: tuple[float, ...] = (0.2, 0.2, 0.3)
    min_image_std: float = 0.01
    frozen_threshold: float = 1e-4
    motion_model: str = "auto"
    cv_sigma_accel: float = 5.0
    cv_sigma_alpha: float = 2.0
    cv_rate_sigma_dps: float = 10.0
    use_gps: bool = True
    use_gps_vel: bool = True
    use_attitude: bool = True
    use_baro: bool = True
    use_mag: bool = True
    mag_with_attitude: bool = False
    baro_bias_from_fix: bool = False
    fc_attitude_error_state: bool = True
    fc_att_error_sigma_deg: tuple[float, ...] = (0.8, 0.8, 1.8)
    fc_att_error_tau_s: float = 20.0
    fc_att_white_sigma: float = 0.005
    mount_error_state: bool = True
    mount_error_sigma_deg: float = 0.5
    focal_error_state: bool = True
    focal_error_sigma: float = 0.03
    k1_error_state: bool = False
    k1_error_sigma: float = 0.05
    ins_sigma_accel: float = 2e-2
    ins_sigma_gyro: float = 2e-3
    ins_sigma_accel_bias: float = 1e-3
    ins_sigma_gyro_bias: float = 1e-5
    ins_sigma_gps_h: float = 0.7
    ins_sigma_gps_v: float = 1.0
    ins_sigma_gps_bias_h: float = 3.0
    ins_sigma_gps_bias_v: float = 5.0
    ins_tau_gps_bias: float = 100.0
    ins_sigma_gps_vel: float = 0.3
    ins_sigma_gps_vel_v: float = 0.3
    ins_sigma_attitude: float = 0.03
    ins_sigma_baro: float = 0.5
    ins_sigma_baro_bias: float = 0.05
    ins_sigma_mag: float = 3.0
    ins_gate_scale: float = 4.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # sequences as tuples: the config is a jit key
            v = getattr(self, f.name)
            if isinstance(f.default, tuple) and isinstance(v, (list, np.ndarray)):
                object.__setattr__(self, f.name, tuple(float(e) for e in v))
        if self.depth_prior not in DEPTH_PRIORS:
            raise ValueError(f"depth_prior must be one of {DEPTH_PRIORS}, got {self.depth_prior!r}")
        if self.ground_prior_centre not in ("interval", "plane"):
            raise ValueError(
                "ground_prior_centre must be 'interval' or 'plane', got "
                f"{self.ground_prior_centre!r}"
            )
        for name in ("ground_walk_m_per_sqrt_km", "initial_agl_sigma_m"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite value >= 0 (m), got {v}")
        if self.ground_prior_jacobian not in ("none", "attitude", "pose"):
            raise ValueError(
                "ground_prior_jacobian must be 'none', 'attitude' or 'pose', got "
                f"{self.ground_prior_jacobian!r}"
            )
        if self.landmark_jacobian not in LANDMARK_JACOBIANS:
            raise ValueError(
                f"landmark_jacobian must be one of {LANDMARK_JACOBIANS}, got "
                f"{self.landmark_jacobian!r}"
            )
        v = float(self.fej_relinearise_px)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"fej_relinearise_px must be a finite value >= 0 (px), got {v}")
        if self.reentry not in ("independent", "relative", "relative_pose", "map_frame"):
            raise ValueError(
                "reentry must be 'independent', 'relative', 'relative_pose' or 'map_frame', got "
                f"{self.reentry!r}"
            )
        m = np.asarray(self.map_att_sigma_deg, float)
        if m.shape != (3,) or not np.all(np.isfinite(m) & (m > 0)):
            raise ValueError(
                "map_att_sigma_deg must be three finite values > 0 (deg; roll, pitch, yaw), got "
                f"{self.map_att_sigma_deg!r}"
            )
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(
                f"motion_model must be one of {MOTION_MODELS}, got {self.motion_model!r}"
            )
        for name in ("cv_sigma_accel", "cv_sigma_alpha", "cv_rate_sigma_dps"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite value > 0, got {v}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher must be one of {MATCHERS}, got {self.matcher!r}")
        if self.patch_size < 5 or self.patch_size % 2 == 0:
            raise ValueError(f"patch_size must be odd and >= 5, got {self.patch_size}")
        for name in ("map_capacity", "persistent_capacity", "max_new_per_step", "max_update"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_search < 0:
            msg = f"max_search must be >= 0 (0: no visual update), got {self.max_search}"
            raise ValueError(msg)
        if self.max_search > self.map_capacity:
            object.__setattr__(self, "max_search", int(self.map_capacity))
        if not (np.isfinite(self.focal_error_sigma) and 0 < self.focal_error_sigma < 1):
            msg = f"focal_error_sigma must be in (0, 1) (relative), got {self.focal_error_sigma}"
            raise ValueError(msg)
        if not (np.isfinite(self.k1_error_sigma) and self.k1_error_sigma > 0):
            raise ValueError(f"k1_error_sigma must be > 0, got {self.k1_error_sigma}")
        if not (np.isfinite(self.mount_error_sigma_deg) and self.mount_error_sigma_deg > 0):
            msg = f"mount_error_sigma_deg must be > 0 deg, got {self.mount_error_sigma_deg}"
            raise ValueError(msg)

    def ins_noise(self):
        """The :class:`jvslam.filters.InsNoise` of these settings."""
        from jvslam.filters._ins import InsNoise
        from jvslam.models._motion import InertialModel

        return InsNoise(
            InertialModel(
                self.ins_sigma_accel,
                self.ins_sigma_gyro,
                self.ins_sigma_accel_bias,
                self.ins_sigma_gyro_bias,
            ),
            sigma_gps_h=self.ins_sigma_gps_h,
            sigma_gps_v=self.ins_sigma_gps_v,
            sigma_gps_bias_h=self.ins_sigma_gps_bias_h,
            sigma_gps_bias_v=self.ins_sigma_gps_bias_v,
            tau_gps_bias=self.ins_tau_gps_bias,
            sigma_gps_vel=self.ins_sigma_gps_vel,
            sigma_gps_vel_v=self.ins_sigma_gps_vel_v,
            sigma_attitude=self.ins_sigma_attitude,
            sigma_baro=self.ins_sigma_baro,
            sigma_baro_bias=self.ins_sigma_baro_bias,
            sigma_mag=self.ins_sigma_mag,
            gate_scale=self.ins_gate_scale,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **kw: Any) -> SlamConfig:
        return dataclasses.replace(self, **kw)

    def to_toml(self, path: str | Path) -> Path:
        """Write a flat ``[slam]`` table (every field, with its value)."""
        lines = ["# jvslam EKF-SLAM configuration (see docs/slam.md for each field)", "[slam]"]
        for k, v in self.to_dict().items():
            lines.append(f"{k} = {json.dumps(v)}")
        p = Path(path)
        p.write_text("\n".join(lines) + "\n")
        return p

    @classmethod
    def from_toml(cls, path: str | Path) -> SlamConfig:
        """Read a TOML file with a ``[slam]`` table (or top-level keys); unknown keys raise."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"{p}: cannot read SLAM config: {e}") from None
        data = data.get("slam", data)
        return cls.from_dict(data, source=str(p))

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> SlamConfig:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ValueError(f"{source}: unknown SLAM config keys {unknown}")
        kw = {}
        for k, v in data.items():
            default = fields[k].default
            try:
                if isinstance(default, tuple):
                    kw[k] = tuple(float(e) for e in v)
                    continue
                kw[k] = type(default)(v) if not isinstance(default, bool) else bool(v)
            except (TypeError, ValueError):
                msg = f"{source}: {k} = {v!r} is not a {type(default).__name__}"
                raise ValueError(msg) from None
        return cls(**kw)


@dataclasses.dataclass(frozen=True, eq=False)
class CameraCalibration:
    """Camera intrinsics, lens, mount and clock offset (all the SLAM needs of the camera).

    Attributes:
        width, height: image size (px).
        fx, fy, cx, cy: pinhole intrinsics (px; OpenCV pixel-centre convention).
        distortion_model: ``"radtan"`` (OpenCV k1 k2 p1 p2 k3), ``"fisheye"``, ``"radial"``
            or ``"none"`` (``jvslam.models.Camera.from_opencv``).
        distortion: the coefficients.
        R_cam_from_body: (3, 3) rotation body FRD -> camera (x right, y down, z forward).
        p_cam_in_body: (3,) camera centre in the body frame (m).
        t_offset_cam_to_imu: t_imu = t_cam + offset (s); used when building the replay.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "radtan"
    distortion: tuple[float, ...] = ()
    R_cam_from_body: np.ndarray = dataclasses.field(
        default_factory=lambda: np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    )
    p_cam_in_body: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    t_offset_cam_to_imu: float = 0.0

    def __post_init__(self) -> None:
        R = np.asarray(self.R_cam_from_body, np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise ValueError(f"R_cam_from_body must be a 3x3 rotation, got {R.tolist()}")
        object.__setattr__(self, "R_cam_from_body", R)
        p = np.asarray(self.p_cam_in_body, np.float64).reshape(3)
        object.__setattr__(self, "p_cam_in_body", p)
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))

    def camera(self):
        """The :class:`jvslam.models.Camera` (intrinsics + distortion), float64 parameters."""
        import jax.numpy as jnp

        from jvslam.models import Camera

        K = np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])
        cam = Camera.from_opencv(
            K, np.asarray(self.distortion, np.float64), self.width, self.height,
            self.distortion_model,
        )
        import jax

        return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), cam)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["R_cam_from_body"] = np.asarray(self.R_cam_from_body).tolist()
        d["p_cam_in_body"] = np.asarray(self.p_cam_in_body).tolist()
        return d

    @classmethod
    def from_dataset_truth(cls, ds) -> CameraCalibration:
        """The true calibration recorded in a simulated flight's metadata (ablations only)."""
        from jvslam.sim._flight import TRUTH_KEY

        raw = (getattr(ds, "metadata", None) or {}).get(TRUTH_KEY)
        if raw is None:
            raise ValueError(
                f"{getattr(ds, 'source', 'dataset')}: no simulator truth ({TRUTH_KEY}) in the "
                "metadata; pass a calibration file instead"
            )
        t = json.loads(raw) if isinstance(raw, str | bytes) else dict(raw)
        intr = t["intrinsics"]
        return cls(
            width=int(intr["width"]),
            height=int(intr["height"]),
            fx=float(intr["fx"]),
            fy=float(intr["fy"]),
            cx=float(intr["cx"]),
            cy=float(intr["cy"]),
            distortion_model=str(t.get("distortion_model", "radtan")),
            distortion=tuple(t.get("distortion", ())),
            R_cam_from_body=np.asarray(t["R_body_from_cam"], np.float64).T,
            p_cam_in_body=np.asarray(t["p_cam_in_body"], np.float64),
            t_offset_cam_to_imu=float(t["t_offset_cam_to_imu"]),
        )

    @classmethod
    def from_camera_info(
        cls,
        info,
        R_cam_from_body: np.ndarray | None = None,
        p_cam_in_body: np.ndarray | None = None,
        t_offset_cam_to_imu: float = 0.0,
    ) -> CameraCalibration:
        """From a :class:`jvslam.io.CameraInfo` (K, distortion) plus the mount and offset
        (default: forward camera, x_body = z_cam, no offset)."""
        K = np.asarray(info.K, np.float64)
        model = {
            "plumb_bob": "radtan",
            "rational_polynomial": "radtan",
            "equidistant": "fisheye",
            "radial": "radial",
        }
        dm = str(getattr(info, "distortion_model", "plumb_bob") or "plumb_bob")
        d = np.asarray(getattr(info, "D", getattr(info, "distortion", ())), np.float64).ravel()
        kw = {}
        if R_cam_from_body is not None:
            kw["R_cam_from_body"] = R_cam_from_body
        if p_cam_in_body is not None:
            kw["p_cam_in_body"] = p_cam_in_body
        return cls(
            width=int(info.width),
            height=int(info.height),
            fx=float(K[0, 0]),
            fy=float(K[1, 1]),
            cx=float(K[0, 2]),
            cy=float(K[1, 2]),
            distortion_model=model.get(dm, "radtan") if d.size else "none",
            distortion=tuple(d.tolist()),
            t_offset_cam_to_imu=float(t_offset_cam_to_imu),
            **kw,
        )
