"""EKF-SLAM: the aided INS robot plus a fixed-capacity inverse-depth landmark map, one scan.

State (:class:`StateLayout`): the 23 INS states (``jvslam.filters._ins``) followed by L
landmark slots of 6 states. A slot holds an inverse-depth point ``[anchor (3) m, az, el (rad),
rho (1/m)]`` (``jvslam.models._landmark``, anchored at the camera centre of its first
observation) or, after reparametrisation by the linearity index, a Euclidean point
``[p_ned (3), 0, 0, 0]`` whose last three states have zero covariance. Empty slots have zero
mean and zero rows and columns in P.

One step per camera frame (:func:`slam_step`):

1. propagate the robot block through the IMU samples (``P_rr``, ``P_rm`` only);
2. fuse the telemetry that arrived (GPS position / velocity, FC attitude, baro, magnetometer;
   each optional);
3. image checks (black / flat, frozen); predict every slot's pixel with its Jacobians by
   ``jax.jacfwd`` per block (robot pose 7 + the landmark's own 6, vmapped over slots) and its
   2x2 innovation covariance; active search of the most uncertain visible landmarks
   (:mod:`jvslam.filters._matching`), Mahalanobis gate, 1-point RANSAC (Civera et al. 2010)
   and one EKF update of the inliers built from the Jacobian blocks;
4. map management: reparametrisation, deletion (failure ratio, unbounded search area, behind
   the camera, negative inverse depth), landmarks out of view for long leave for the
   persistent map, persistent landmarks predicted visible re-enter, and new landmarks from
   the host's corners in empty grid cells (evicting the stalest when the map is full).

No NaN reaches the state: inputs are sanitised, every update is guarded (``ekf_update``), and
a step whose result is not finite keeps the propagated state and says so in its status.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jvslam._numerics import skew, symmetrize
from jvslam._status import Status
from jvslam.filters._blas import single_threaded_blas
from jvslam.filters._ekf import Gaussian, UpdateInfo, ekf_update_factored
from jvslam.filters._ins import (
    AttitudeUpdater,
    BaroUpdater,
    GpsPositionUpdater,
    GpsVelocityUpdater,
    InsInputs,
    InsMeasurements,
    InsNoise,
    MagnetometerCalibration,
    MagnetometerUpdater,
    apply_robot_updates_stacked,
    initial_ins_belief,
    ins_inputs,
    ins_process,
    telemetry_error_transition,
    with_mag_columns,
)
from jvslam.filters._matching import (
    extract_patches,
    half_resolution_patches,
    match_patches,
    match_patches_xla,
)
from jvslam.filters._slam_config import CameraCalibration, SlamConfig
from jvslam.filters._state import (
    INS_LAYOUT,
    StateLayout,
    normalise_quaternion_block,
    propagate_robot_block,
)
from jvslam.models._camera import Camera, Pinhole
from jvslam.models._landmark import (
    idp_to_euclidean,
    inverse_depth_from_ray,
    landmark_to_cam_direction,
    linearity_index,
)
from jvslam.models._measurement import attitude_quat_innovation, camera_pose_in_ned
from jvslam.models._motion import ConstantVelocityModel, quat_tangent_jacobian
from jvslam.models._rotation import quat_exp, quat_multiply, quat_to_rotmat

Array = jax.Array

__all__ = [
    "LandmarkSlots",
    "PersistentMap",
    "SlamState",
    "SlamStepInputs",
    "SlamOutput",
    "SENSOR_NAMES",
    "mag_in_use",
    "mag_wanted",
    "resolve_motion_model",
    "slam_layout",
    "initial_slam_state",
    "slam_step",
    "visual_block_products",
    "run_slam",
    "detect_corners",
    "describe_slam_status",
]

LANDMARK_DIM = 6
#: columns of ``SlamOutput.sensor_status``
SENSOR_NAMES = ("gps", "gps_vel", "attitude", "baro", "mag", "vision")
_TELEMETRY = SENSOR_NAMES[:-1]
_POSE = np.concatenate([np.arange(0, 3), np.arange(3, 7)]).astype(np.int32)  # p, q


class LandmarkSlots(NamedTuple):
    """Bookkeeping of the L EKF landmark slots (the estimates live in the belief)."""

    active: Array  # (L,) bool
    euclidean: Array  # (L,) bool: reparametrised to [p_ned, 0, 0, 0]
    id: Array  # (L,) int32 persistent id, -1 empty
    pm_index: Array  # (L,) int32 entry in the persistent map, -1 none yet
    patch0: Array  # (L, p, p, 3) uint8 full-resolution patch of the first observation
    patch1: Array  # (L, p, p, 3) uint8 half-resolution patch
    n_search: Array  # (L,) int32 times searched
    n_match: Array  # (L,) int32 times matched and used (RANSAC inlier)
    n_unseen: Array  # (L,) int32 consecutive frames not predicted visible
    lin: Array | None = None  # (L, 6) linearisation point (``landmark_jacobian``), else None


class PersistentMap(NamedTuple):
    """Landmarks outside the covariance (M entries, ring buffer)."""

    xyz: Array  # (M, 3) NED m
    cov: Array  # (M, 3, 3) marginal covariance when it left the EKF
    patch0: Array  # (M, p, p, 3) uint8
    patch1: Array  # (M, p, p, 3) uint8
    id: Array  # (M,) int32, -1 empty
    valid: Array  # (M,) bool
    in_ekf: Array  # (M,) bool: currently active in the EKF (not a candidate)
    n_match: Array  # (M,) int32
    ptr: Array  # () int32 next ring position


class SlamState(NamedTuple):
    """The scan carry: belief, slots, persistent map and a few scalars."""

    belief: Gaussian
    slots: LandmarkSlots
    pmap: PersistentMap
    next_id: Array  # () int32
    ground_down: Array  # () NED down of the ground plane (m)
    prev_thumb: Array  # (h, w, 3) float32 thumbnail of the previous frame (frozen test)


class SlamStepInputs(NamedTuple):
    """One step's inputs: the INS inputs row, the frame and the host's corner candidates."""

    ins: InsInputs
    frame: Array  # (H, W, 3) uint8
    corners: Array  # (C, 2) px
    corner_valid: Array  # (C,) bool


class SlamOutput(NamedTuple):
    """Per-step results (numpy, step axis first) and the persistent map at the end.

    Attributes:
        t: (S,) frame time on the telemetry clock (s since ``steps.info.t0_ns``).
        robot_mean, robot_cov_diag: (S, 23) INS-layout robot state and variances.
        pose_cov: (S, 6, 6) covariance of [position NED (m), attitude error rotation vector
            (rad, body-side perturbation ``q = q_hat exp(dtheta)``)].
        lm_xyz: (S, L, 3) NED Euclidean point of every slot (inverse depth converted with
            rho clamped at 1e-4 /m; 0 for empty slots).
        lm_active, lm_euclidean: (S, L) bool; lm_id: (S, L) int32 persistent id (-1 empty).
        lm_pixel_pred: (S, L, 2) predicted pixel; lm_search_cov: (S, L, 2, 2) innovation
            covariance (px^2) at the prediction; lm_visible: (S, L) predicted in the image.
        lm_matched: (S, L) matched by the active search; lm_inlier: (S, L) used in the update.
        lm_innovation: (S, L, 2) matched pixel minus prediction (px; 0 when not matched).
        step_status: (S,) int32 ``jvslam._status.Status`` bits of the step.
        sensor_status: (S, 6) int32 status bits of gps, gps_vel, attitude, baro, mag,
            vision (``SENSOR_NAMES``).
        nis: (S, 6) normalised innovation squared of those updates (0 when none).
        log_likelihood: (S,) sum of the step's innovation log-likelihoods (telemetry and
            visual updates; gated telemetry under the heavy tail of
            ``jvslam.filters.gated_exponent``; 0 for a step that was not kept).
        n_active, n_new, n_matched, n_inliers, n_deleted, n_reobserved, n_searched,
            n_visible, n_to_persistent: (S,) int32 counts.
        mount_error, mount_error_std: (S, 3) the online mount correction ``d`` (rad, body
            side: ``R_cam_from_body Exp(d)``) and its std; zeros without ``mount_error_state``.
        focal_scale, focal_scale_std: (S,) the online focal scale on fx, fy and its std (1, 0
            without ``focal_error_state``); k1_correction, k1_correction_std: (S,) the
            correction added to the first distortion coefficient (0 without
            ``k1_error_state``).
        pm_xyz (M, 3), pm_cov (M, 3, 3), pm_id (M,), pm_valid (M,): the persistent map at
            the end (landmarks still in the EKF included, with their final estimate).
        timings: {"compile_s", "step_ms" (S,) per-step wall time (chunk time / steps),
            "total_s", "frames_s" (decoding + corners)}.
    """

    t: np.ndarray
    robot_mean: np.ndarray
    robot_cov_diag: np.ndarray
    pose_cov: np.ndarray
    lm_xyz: np.ndarray
    lm_active: np.ndarray
    lm_euclidean: np.ndarray
    lm_id: np.ndarray
    lm_pixel_pred: np.ndarray
    lm_search_cov: np.ndarray
    lm_visible: np.ndarray
    lm_matched: np.ndarray
    lm_inlier: np.ndarray
    lm_innovation: np.ndarray
    step_status: np.ndarray
    sensor_status: np.ndarray
    nis: np.ndarray
    log_likelihood: np.ndarray
    n_active: np.ndarray
    n_new: np.ndarray
    n_matched: np.ndarray
    n_inliers: np.ndarray
    n_deleted: np.ndarray
    n_reobserved: np.ndarray
    n_searched: np.ndarray
    n_visible: np.ndarray
    n_to_persistent: np.ndarray
    mount_error: np.ndarray
    mount_error_std: np.ndarray
    focal_scale: np.ndarray
    focal_scale_std: np.ndarray
    k1_correction: np.ndarray
    k1_correction_std: np.ndarray
    pm_xyz: np.ndarray
    pm_cov: np.ndarray
    pm_id: np.ndarray
    pm_valid: np.ndarray
    timings: dict


def slam_layout(config: SlamConfig) -> StateLayout:
    """The INS robot blocks (plus the body angular rate ``w`` for the constant-velocity robot,
    the FC attitude error when ``fc_attitude_error_state``, ...) and ``config.map_capacity``
    inverse-depth slots."""
    blocks = INS_LAYOUT.blocks
    if config.motion_model == "constant_velocity":
        blocks = blocks + (("w", 3),)
    if config.fc_attitude_error_state:
        blocks = blocks + (("att_error", 3),)
    if config.mount_error_state:
        blocks = blocks + (("mount_error", 3),)
    if config.focal_error_state:
        blocks = blocks + (("focal_error", 1),)
        if config.k1_error_state:
            blocks = blocks + (("k1_error", 1),)
    if config.ground_plane_state:
        blocks = blocks + (("ground", 1),)
    if config.reentry == "map_frame":
        blocks = blocks + (("map_att", 3),)
    return StateLayout(blocks, config.map_capacity, LANDMARK_DIM, INS_LAYOUT.quaternions)


def pose_indices(layout: StateLayout) -> np.ndarray:
    """State indices of the camera part the pixel measurements depend on: body position (3),
    attitude quaternion (4) and, when the layout has them, the mount correction (3), the log
    focal scale (1) and the first distortion coefficient's correction (1), in that order (see
    :func:`_cam_pose`, :func:`_camera`)."""
    names = dict(layout.blocks)
    blocks = ("mount_error", "focal_error", "k1_error")
    parts = [_POSE] + [np.asarray(layout.indices(b)) for b in blocks if b in names]
    return np.concatenate(parts).astype(np.int32)


class AttitudeErrorUpdater(AttitudeUpdater):
    """Flight-controller attitude with a slowly wandering error state ``b`` (body side, as the
    FC's own EKF errs): ``q_fc = q(t - age) exp(b) exp(w)``, ``b`` first-order Gauss-Markov
    (``fc_att_error_sigma_deg``, ``fc_att_error_tau_s``), ``w`` white
    (``fc_att_white_sigma``)."""

    columns: ClassVar[tuple[str, ...]] = ("q", "bg", "att_error")
    white_sigma: float = 0.005

    def noise_cov(self, noise, dtype):
        return (self.white_sigma**2) * jnp.eye(3, dtype=dtype)

    def residual(self, x, inp, layout):
        q_then = self.attitude_then(x, inp, layout)
        q_fc_pred = quat_multiply(q_then, quat_exp(x[layout["att_error"]]))
        return attitude_quat_innovation(inp.q_attitude, q_fc_pred)


def _updaters(config: SlamConfig, mag: MagnetometerCalibration | None = None):
    u = []
    att = (
        AttitudeErrorUpdater(white_sigma=float(config.fc_att_white_sigma))
        if config.fc_attitude_error_state
        else AttitudeUpdater()
    )
    for use, upd in (
        (config.use_gps, GpsPositionUpdater()),
        (config.use_gps_vel, GpsVelocityUpdater()),
        (config.use_attitude, att),
        (config.use_baro, BaroUpdater()),
    ):
        if use:
            u.append(upd)
    if config.use_mag and mag is not None:
        u.append(MagnetometerUpdater(mag))
    return tuple(u)


class _Static(NamedTuple):
    """Camera and geometry passed as traced arrays (no recompilation on a new calibration).

    ``pixel_sigma`` (px, traced) overrides ``SlamConfig.pixel_sigma`` when given (the tuner
    differentiates through it); None uses the configuration's value."""

    camera: object  # jvslam.models.Camera
    R_cam_from_body: Array
    p_cam_in_body: Array
    pixel_sigma: Array | None = None
    mag_field_ned: Array | None = None  # (3,) uT, with ``config.use_mag``
    mag_hard_iron: Array | None = None  # (3,) uT


def _pixel_var(config: SlamConfig, geo: _Static, dtype) -> Array:
    """Pixel noise variance (px^2) of a matched landmark: ``geo.pixel_sigma`` or the config's."""
    s = config.pixel_sigma if geo.pixel_sigma is None else geo.pixel_sigma
    return jnp.square(jnp.asarray(s, dtype))


# ---------------------------------------------------------------------------------------------
# Geometry per slot


def _ground_down(x: Array, state: SlamState, layout: StateLayout) -> Array:
    """NED down of the ground plane (m): the ``ground`` state when the layout has one, else
    the carried running estimate."""
    if "ground" in dict(layout.blocks):
        return x[layout["ground"].start]
    return state.ground_down


def _split_pose(pose: Array) -> tuple[Array, Array, Array | None, Array | None, Array | None]:
    """``(p (3), q (4), d (3) | None, s | None, dk | None)`` of a camera pose vector laid out
    as :func:`pose_indices`: position, attitude, then the mount correction, the log focal scale
    and the k1 correction when the layout has them (the length tells which: k1 only with s)."""
    mount, focal, k1 = {
        7: (False, False, False), 8: (False, True, False), 9: (False, True, True),
        10: (True, False, False), 11: (True, True, False), 12: (True, True, True),
    }[pose.shape[0]]  # fmt: skip
    d = pose[7:10] if mount else None
    i = 10 if mount else 7
    s = pose[i] if focal else None
    dk = pose[i + 1] if k1 else None
    return pose[0:3], pose[3:7], d, s, dk


def _cam_pose(pose: Array, geo: _Static) -> tuple[Array, Array]:
    """Camera centre in NED and ``R_cam_from_ned`` of a pose vector (:func:`_split_pose`); a
    mount correction ``d`` makes the mount ``R_cam_from_body Exp(d)``."""
    p, q, d, _, _ = _split_pose(pose)
    R_cb = geo.R_cam_from_body
    if d is not None:
        R_cb = R_cb @ quat_to_rotmat(quat_exp(d))
    return camera_pose_in_ned(p, q, R_cb, geo.p_cam_in_body)


def _camera(pose: Array, geo: _Static):
    """The camera of a pose vector (:func:`_split_pose`): ``geo.camera`` with fx, fy times
    ``exp(s)`` and ``dk`` added to the first distortion coefficient (radtan, radial and fisheye
    k1; nothing for a lens without distortion) when the vector carries them."""
    _, _, _, s, dk = _split_pose(pose)
    cam = geo.camera
    if s is None:
        return cam
    f = jnp.exp(s)
    i = cam.intrinsics
    intr = Pinhole(i.fx * f, i.fy * f, i.cx, i.cy, i.width, i.height)
    dist = cam.distortion
    name = "coeffs" if hasattr(dist, "coeffs") else "k" if hasattr(dist, "k") else None
    if dk is not None and name is not None:
        c = jnp.asarray(getattr(dist, name), pose.dtype)
        dist = eqx.tree_at(lambda t: getattr(t, name), dist, c.at[0].add(dk))
    return Camera(intr, dist, cam.z_min_rel, cam.max_radius)


def _cam_vector(pose: Array, lm: Array, euclid: Array, geo: _Static) -> Array:
    """Homogeneous camera-frame vector of one slot (IDP or Euclidean)."""
    p_cam, R_cn = _cam_pose(pose, geo)
    h_idp = landmark_to_cam_direction(lm, p_cam, R_cn)
    h_euc = R_cn @ (lm[0:3] - p_cam)
    return jnp.where(euclid, h_euc, h_idp)


def _project_slot(pose, lm, euclid, geo: _Static, margin):
    h = _cam_vector(pose, lm, euclid, geo)
    uv, valid = _camera(pose, geo).project(h, check_image=True, margin=margin)
    return uv, (valid, h)


def _predict_all(x, lms, euclid, geo: _Static, margin, pose_idx: np.ndarray = _POSE,
                 lms_lin: Array | None = None):
    """Pixels, validity, camera vectors and per-block Jacobians of all L slots (vmapped);
    ``J_r`` is with respect to ``x[pose_idx]`` (:func:`pose_indices`). With ``lms_lin``
    (L, 6) the Jacobians are taken with the landmarks there (first-estimate Jacobians), the
    prediction at ``lms``."""
    pose = x[pose_idx]

    def one(lm, e):
        def f(pp, ll):
            uv, aux = _project_slot(pp, ll, e, geo, margin)
            return uv, (uv, aux)

        (J_r, J_l), (uv, (valid, h)) = jax.jacfwd(f, argnums=(0, 1), has_aux=True)(pose, lm)
        return uv, valid, h, J_r, J_l

    def one_lin(lm, e, ll):
        uv, (valid, h) = _project_slot(pose, lm, e, geo, margin)
        J_r, J_l = jax.jacfwd(lambda pp, l_: _project_slot(pp, l_, e, geo, margin)[0],
                              argnums=(0, 1))(pose, ll)
        return uv, valid, h, J_r, J_l

    if lms_lin is None:
        return jax.vmap(one)(lms, euclid)
    return jax.vmap(one_lin)(lms, euclid, lms_lin)


def _fej_points(config: SlamConfig, x: Array, lms: Array, slots: LandmarkSlots, geo: _Static,
                margin: float, pose_idx: np.ndarray) -> tuple[Array | None, Array]:
    """The landmark linearisation points of this step (``landmark_jacobian``) and the slots
    re-linearised at the current estimate because the frozen point predicts more than
    ``fej_relinearise_px`` away from it (or not in front of the camera). ``(None, none)`` for
    the classic EKF."""
    L = lms.shape[0]
    if config.landmark_jacobian == "current":
        return None, jnp.zeros((L,), bool)
    lin = slots.lin
    if config.landmark_jacobian == "converged":
        lin = jnp.where(slots.euclidean[:, None], lin, lms)
    relin = jnp.zeros((L,), bool)
    if config.fej_relinearise_px > 0:
        pose = x[pose_idx]

        def px(ll, e):
            uv, (ok, _) = _project_slot(pose, ll, e, geo, margin)
            return uv, ok

        uv_c, ok_c = jax.vmap(px)(lms, slots.euclidean)
        uv_l, ok_l = jax.vmap(px)(lin, slots.euclidean)
        far = jnp.sum(jnp.square(uv_l - uv_c), -1) > config.fej_relinearise_px**2
        relin = slots.active & ok_c & (far | ~ok_l | ~jnp.all(jnp.isfinite(uv_l), -1))
        lin = jnp.where(relin[:, None], lms, lin)
    return lin, relin


def _lm_euclidean_point(lm: Array, euclid: Array) -> Array:
    l_safe = lm.at[5].set(jnp.maximum(lm[5], 1e-4))
    return jnp.where(euclid, lm[0:3], idp_to_euclidean(l_safe))


def _init_landmark(pose, uv, rho, geo: _Static):
    ray, _ = _camera(pose, geo).unproject(uv, check_image=False)
    p_cam, R_cn = _cam_pose(pose, geo)
    return inverse_depth_from_ray(ray, p_cam, R_cn, rho)


def _prior_rho_of(pose_g: Array, uv: Array, rho: Array, ground_down: Array, geo: _Static,
                  config: SlamConfig) -> Array:
    """The depth prior's inverse depth as a function of ``pose_g`` (the camera pose vector,
    plus the plane height last with ``ground_plane_state``), for the initialisation's
    Jacobian; its value is ``rho`` (the prior's, computed at the estimate) in every mode."""
    if config.depth_prior != "ground":
        return rho
    if config.ground_plane_state:
        return _depth_prior(pose_g[:-1], uv, pose_g[-1], geo, config)[0]
    if config.ground_prior_jacobian == "none":
        return rho
    if config.ground_prior_jacobian == "attitude":
        pose_g = pose_g.at[0:3].set(jax.lax.stop_gradient(pose_g[0:3]))
    return _depth_prior(pose_g, uv, ground_down, geo, config)[0]


def _landmark_init(pose_g: Array, uv: Array, rho: Array, ground_down: Array, geo: _Static,
                   config: SlamConfig) -> tuple[Array, Array, Array]:
    """A new inverse-depth landmark (6,) at pixel ``uv`` with prior inverse depth ``rho``, its
    Jacobian ``G`` (6, len(pose_g)) with respect to ``pose_g`` (the camera pose vector of
    :func:`pose_indices`, plus the plane height with ``ground_plane_state``; the prior's
    dependence on them as :func:`_prior_rho_of`) and ``G_z`` (6, 3) with respect to (u, v,
    rho)."""
    npose = pose_g.shape[0] - (1 if config.ground_plane_state else 0)
    pose = pose_g[:npose]
    lm = _init_landmark(pose, uv, rho, geo)
    G = jax.jacfwd(
        lambda pg: _init_landmark(pg[:npose], uv, _prior_rho_of(pg, uv, rho, ground_down, geo,
                                                                config), geo)  # fmt: skip
    )(pose_g)
    Gz = jax.jacfwd(lambda zz: _init_landmark(pose, zz[0:2], zz[2], geo))(
        jnp.concatenate([uv, rho[None]])
    )
    return lm, G, Gz


def _depth_prior(pose, uv, ground_down, geo: _Static, config: SlamConfig):
    """(rho0, sigma_rho) for a new ray: ground plane below the horizon, else the single guess."""
    ray, _ = _camera(pose, geo).unproject(uv, check_image=False)
    p_cam, R_cn = _cam_pose(pose, geo)
    m = R_cn.T @ ray
    rho_hi_max = 1.0 / config.d_min_m
    rho_single, sig_single = 0.5 * rho_hi_max, 0.25 * rho_hi_max
    if config.depth_prior == "single":
        return jnp.asarray(rho_single, pose.dtype), jnp.asarray(sig_single, pose.dtype)
    h = ground_down - p_cam[2]  # camera height above the plane (m)
    dn = m[2] / jnp.maximum(jnp.linalg.norm(m), 1e-12)  # downward component of the unit ray
    sg = config.ground_sigma_m
    lo = dn / jnp.maximum(h + 2.0 * sg, 1.0)
    hi = jnp.minimum(dn / jnp.maximum(h - 2.0 * sg, 1.0), rho_hi_max)
    use = (dn > 0.02) & (h > 0.0) & (hi > lo)
    if config.ground_prior_centre == "plane":
        # the mean of dn / (h + e), e ~ N(0, sg^2), to second order: on the plane, not at
        # the interval's midpoint (which is dn h / (h^2 - 4 sg^2): far too near when low)
        hc = jnp.maximum(h, 1.0)
        mid = jnp.clip(dn / hc * (1.0 + jnp.square(sg / hc)), lo, hi)
    else:
        mid = 0.5 * (lo + hi)
    rho0 = jnp.where(use, mid, rho_single)
    sig = jnp.where(use, jnp.maximum(0.25 * (hi - lo), 1e-3), sig_single)
    return rho0, sig


def _inv2(S: Array) -> Array:
    """Inverse of a batch of SPD 2x2 matrices (..., 2, 2) in closed form (0 if singular)."""
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    ok = det > 0
    inv_det = jnp.where(ok, 1.0 / jnp.where(ok, det, 1.0), 0.0)
    adj = jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-c, a], -1)], -2)
    return adj * inv_det[..., None, None]


def _consider_reset(b: Gaussian, layout: StateLayout, prior: Gaussian) -> Gaussian:
    """The ``map_att`` consider state back at its prior mean and covariance block (the rest,
    cross-covariances included, as updated)."""
    im = jnp.asarray(layout.indices("map_att"))
    x = b.mean.at[im].set(prior.mean[im])
    P = b.cov.at[im[:, None], im[None, :]].set(prior.cov[im[:, None], im[None, :]])
    return Gaussian(x, P)


def _pose_cov(x: Array, P: Array) -> Array:
    G = 4.0 * quat_tangent_jacobian(x[3:7]).T  # (3, 4): dtheta = 4 J^T dq for unit q
    T = jnp.zeros((6, 7), x.dtype).at[0:3, 0:3].set(jnp.eye(3, dtype=x.dtype))
    T = T.at[3:6, 3:7].set(G)
    Pp = P[_POSE][:, _POSE]
    return T @ Pp @ T.T


def visual_block_products(
    P: Array, H_r: Array, H_l: Array, lm_idx: Array, pose_idx: np.ndarray = _POSE
) -> tuple[Array, Array]:
    """``H P`` (2K, n) and ``H P H^T`` (2K, 2K) of K pixel measurements from the blocks.

    Measurement k depends on the robot's camera-pose states ``pose_idx`` (p, q and the mount
    correction if estimated: Jacobian ``H_r[k]`` (2, len(pose_idx))) and on its landmark's 6
    states ``lm_idx[k]`` (``H_l[k]`` (2, 6)): ``H = [H_r, 0.., H_l, 0..]`` without forming it
    (O(K n) instead of O(K n^2)). Rows of P are gathered (P symmetric).
    """
    K = H_r.shape[0]
    n = P.shape[0]
    HP = jnp.einsum("kia,an->kin", H_r, P[pose_idx, :]) + jnp.einsum(
        "kib,kbn->kin", H_l, P[lm_idx, :]
    )
    HP = HP.reshape(2 * K, n)
    HPHt = jnp.einsum("kia,ma->kim", H_r, HP[:, pose_idx]) + jnp.einsum(
        "kib,mkb->kim", H_l, HP[:, lm_idx]
    )
    HPHt = HPHt.reshape(2 * K, 2 * K)
    return HP, 0.5 * (HPHt + HPHt.T)


# ---------------------------------------------------------------------------------------------
# Initial state


def reentry_rows(
    P: Array, re_idx: Array, p_idx: Array, blk: Array, relative: bool, J: Array | None = None
) -> Array:
    """The rows (6 K, n) of the covariance at landmarks re-entering from the persistent map
    (see :func:`reentry_covariance`; the columns are their transpose). ``P``'s entries at the
    re-entering rows and columns are not read."""
    K = re_idx.shape[0]
    n = P.shape[0]
    flat = re_idx.reshape(-1)
    rows = jnp.zeros((K, 6, n), P.dtype)
    if relative and J is None:  # l = p + n
        rp = P[p_idx, :].at[:, flat].set(0.0, mode="drop")  # (3, n): Cov(p, x) outside
        rows = rows.at[:, 0:3, :].set(jnp.broadcast_to(rp, (K, 3, n)))
        P_pp = P[p_idx[:, None], p_idx[None, :]]
        re3 = re_idx[:, 0:3].reshape(-1)  # Cov(l_i, l_k) = P_pp
        rows = rows.at[:, 0:3, re3].set(jnp.tile(P_pp, (1, K))[None], mode="drop")
    elif relative:  # l = f(x_robot) + n, J = df/dx_robot on p_idx
        rp = P[p_idx, :].at[:, flat].set(0.0, mode="drop")  # (m, n): Cov(robot, x) outside
        rows = rows.at[:, 0:3, :].set(jnp.einsum("kam,mn->kan", J, rp))
        P_rr = P[p_idx[:, None], p_idx[None, :]]
        cross = jnp.einsum("iam,mq,kbq->iakb", J, P_rr, J)  # Cov(l_i, l_k) = J_i P_rr J_k^T
        re3 = re_idx[:, 0:3].reshape(-1)
        rows = rows.at[:, 0:3, re3].set(cross.reshape(K, 3, 3 * K), mode="drop")
    # each slot's own block
    own = jnp.where(re_idx < n, re_idx, n)
    add = jnp.zeros((K, 6, n), P.dtype)
    add = jax.vmap(lambda a, o, b: a.at[:, o].set(b, mode="drop"))(add, own, blk)
    return (rows + add).reshape(K * 6, n)


def reentry_covariance(
    P: Array, re_idx: Array, p_idx: Array, blk: Array, relative: bool, J: Array | None = None
) -> Array:
    """Covariance with landmarks re-entering from the persistent map.

    ``re_idx`` (K, 6) state indices of the re-entering slots (``n`` = out of range, dropped),
    whose rows and columns of ``P`` are zero; ``blk`` (K, 6, 6) their own covariance (the
    inflated stored 3x3 marginal in the position block); ``p_idx`` (3,) the robot position.
    ``relative=False``: ``blk`` with no cross-covariance. ``relative=True``: ``l = p + n``,
    ``n ~ N(0, blk)`` independent of the state, so ``Cov(l) = P_pp + blk``, ``Cov(l, x) =
    P_px`` and ``Cov(l_i, l_k) = P_pp``: a linear map of the old covariance plus an independent
    block, positive semi-definite by construction. With ``J`` (K, 3, m), ``p_idx`` (m,) are
    robot states and the landmark's error is ``J_k dx_robot + n_k`` (``reentry =
    "relative_pose"``: ``l = p + R(q) u_k``, ``u_k`` fixed in the body frame): ``Cov(l_k, x)
    = J_k P_rx``, ``Cov(l_i, l_k) = J_i P_rr J_k^T``, again a linear map plus an independent
    block. (The step writes :func:`reentry_rows` and syncs the columns once per frame.)"""
    flat = re_idx.reshape(-1)
    rows = reentry_rows(P, re_idx, p_idx, blk, relative, J)
    P = P.at[flat, :].set(rows, mode="drop")
    return P.at[:, flat].set(rows.T, mode="drop")


def initial_slam_state(
    belief_robot: Gaussian, config: SlamConfig, image_hw: tuple[int, int]
) -> SlamState:
    """Robot belief (23) extended by empty landmark slots; empty persistent map."""
    layout = slam_layout(config)
    n, r = layout.dim, layout.robot_dim
    dt = belief_robot.mean.dtype
    x = jnp.zeros((n,), dt).at[:r].set(belief_robot.mean)
    P = jnp.zeros((n, n), dt).at[:r, :r].set(belief_robot.cov)
    L, M, p = config.map_capacity, config.persistent_capacity, config.patch_size
    zi = lambda k: jnp.zeros((k,), jnp.int32)  # noqa: E731
    slots = LandmarkSlots(
        jnp.zeros((L,), bool),
        jnp.zeros((L,), bool),
        jnp.full((L,), -1, jnp.int32),
        jnp.full((L,), -1, jnp.int32),
        jnp.zeros((L, p, p, 3), jnp.uint8),
        jnp.zeros((L, p, p, 3), jnp.uint8),
        zi(L),
        zi(L),
        zi(L),
        jnp.zeros((L, 6), dt) if config.landmark_jacobian != "current" else None,
    )
    pmap = PersistentMap(
        jnp.zeros((M, 3), dt),
        jnp.zeros((M, 3, 3), dt),
        jnp.zeros((M, p, p, 3), jnp.uint8),
        jnp.zeros((M, p, p, 3), jnp.uint8),
        jnp.full((M,), -1, jnp.int32),
        jnp.zeros((M,), bool),
        jnp.zeros((M,), bool),
        zi(M),
        jnp.zeros((), jnp.int32),
    )
    ground = belief_robot.mean[2] + config.initial_agl_m
    th = _thumb_shape(image_hw)
    return SlamState(
        Gaussian(x, P),
        slots,
        pmap,
        jnp.zeros((), jnp.int32),
        jnp.asarray(ground, dt),
        jnp.full(th + (3,), -1.0, jnp.float32),
    )


def _thumb_shape(hw):
    return ((hw[0] + 7) // 8, (hw[1] + 7) // 8)


def _thumb(frame: Array) -> Array:
    """Every 8th pixel in x and y, in [0, 1] (black / flat and frozen-frame tests)."""
    return frame[::8, ::8].astype(jnp.float32) / 255.0


# ---------------------------------------------------------------------------------------------
# Covariance helpers on landmark slots


def _normalised_transition(
    x_r: Array, F: Array, Q: Array, layout: StateLayout
) -> tuple[Array, Array, Array]:
    """The robot transition followed by the quaternion renormalisation of
    :func:`normalise_quaternion_block`, as one transition: ``q <- q / |q|`` and ``F, Q``
    mapped through ``J = d(q/|q|)/dq`` on the quaternion rows (r x r work instead of a pass
    over the n x n covariance's quaternion columns)."""
    s = layout["q"]
    q = x_r[s]
    nq = jnp.sqrt(jnp.maximum(jnp.sum(q * q), 1e-30))
    qn = q / nq
    J4 = (jnp.eye(4, dtype=x_r.dtype) - jnp.outer(qn, qn)) / nq
    Jr = jnp.eye(x_r.shape[0], dtype=x_r.dtype).at[s, s].set(J4)
    return x_r.at[s].set(qn), Jr @ F, symmetrize(Jr @ Q @ Jr.T)


def _update_buckets(u_max: int) -> tuple[int, ...]:
    """Static sizes of the visual update (number of inliers): 8, 16, ... up to ``u_max`` (at
    most three compiled sizes). The branches return the covariance increment, never the
    covariance itself: a branch returning its operand makes XLA copy the n x n covariance
    into the conditional (11 ms at 300 slots)."""
    step = max(8, -(-u_max // 3))
    return (*range(step, u_max, step), u_max) if u_max > 0 else (0,)


def _match_buckets(k_max: int) -> tuple[int, ...]:
    """Static sizes of the visual block products (number of matches): quarters of
    ``k_max`` (at least 8), e.g. 16, 32, 48, 64."""
    step = max(8, -(-k_max // 4))
    return (*range(step, k_max, step), k_max)


def _top_k_small(v: Array, k: int) -> tuple[Array, Array]:
    """``jax.lax.top_k`` for small ``k`` (same values and indices, ties to the lower index)
    by ``k`` argmax passes: XLA:CPU sorts the whole vector for ``top_k`` (0.4 ms for 2048)."""
    vals, idx = [], []
    for _ in range(k):
        i = jnp.argmax(v)
        vals.append(v[i])
        idx.append(i)
        v = v.at[i].set(-jnp.inf)
    return jnp.stack(vals), jnp.stack(idx).astype(jnp.int32)


def _state_mask(layout: StateLayout, slot_mask: Array) -> Array:
    """(n,) bool: True at the 6 states of every slot with ``slot_mask`` (L,), False on the
    robot."""
    return jnp.concatenate(
        [jnp.zeros((layout.robot_dim,), bool), jnp.repeat(slot_mask, layout.landmark_dim)]
    )


def _write_rows(
    P: Array, order: Array, idx: Array, rows: Array, level: int, pose_idx: np.ndarray | None
) -> tuple[Array, Array]:
    """Write full rows ``rows`` (k, n) of P at state indices ``idx`` (k,) (``n``: dropped)
    with write order ``level`` (their columns are synced by :func:`_sync_columns`). With
    ``pose_idx`` those rows' entries in these columns are updated too: the rows that later
    blocks of the step are built from (camera pose, map_att, ground plane), which must see
    every earlier write of the step (until session 17 the map_att and ground rows did not:
    a re-entry after a conversion in the same step mixed the converted slot's old and new
    coordinates in its cross-covariance, and P could become indefinite)."""
    P = P.at[idx, :].set(rows, mode="drop")
    order = order.at[idx].set(level, mode="drop")
    if pose_idx is not None:
        P = P.at[jnp.asarray(pose_idx)[:, None], idx[None, :]].set(
            rows[:, pose_idx].T, mode="drop"
        )
    return P, order


def _sync_columns(P: Array, order: Array, keep: Array, accept: Array, P_prev: Array) -> Array:
    """One pass over P: entry (i, j) from the row written last this step (``order``, see
    :func:`_write_rows`; the mean of (i, j) and (j, i) when written together or not at all,
    which also symmetrises), zero outside ``keep`` (n,) x ``keep``, and ``P_prev`` where
    ``accept`` is False."""
    oi, oj = order[:, None], order[None, :]
    Pt = P.T
    Ps = jnp.where(oi > oj, P, jnp.where(oi < oj, Pt, 0.5 * (P + Pt)))
    Ps = jnp.where(keep[:, None] & keep[None, :], Ps, 0.0)
    return jnp.where(accept, Ps, P_prev)


def _convert_rows(
    P: Array, x: Array, order: Array, layout: StateLayout, convert: Array, k_max: int,
    pose_idx: np.ndarray,
) -> tuple[Array, Array, Array, Array, Array]:
    """Inverse-depth -> Euclidean for at most ``k_max`` slots with ``convert`` (L,) (the
    others wait for the next frame): ``P <- T P T^T`` with ``T`` the identity except the
    6x6 block ``[dp/dl; 0]`` per converted slot, written as rows (write order 1).

    Returns ``(P, x, order, converted (L,), finite)``; a slot whose Jacobian is not finite
    is not converted."""
    r, L = layout.robot_dim, layout.n_landmarks
    n = P.shape[0]
    sel = jnp.nonzero(convert, size=k_max, fill_value=L)[0]
    ok = sel < L
    sc = jnp.clip(sel, 0, L - 1)
    lm = layout.landmarks(x)[sc]  # (k, 6)
    J = jax.vmap(jax.jacfwd(idp_to_euclidean))(lm)  # (k, 3, 6)
    pe = jax.vmap(idp_to_euclidean)(lm)
    ok = ok & jnp.all(jnp.isfinite(J), (1, 2)) & jnp.all(jnp.isfinite(pe), 1)
    T = jnp.zeros((k_max, 6, 6), x.dtype).at[:, 0:3, :].set(J)
    T = jnp.where(ok[:, None, None], T, jnp.eye(6, dtype=x.dtype))
    li = r + 6 * sc[:, None] + jnp.arange(6)[None, :]  # (k, 6)
    li_w = jnp.where(ok[:, None], li, n).reshape(-1)
    rows = jnp.einsum("kij,kjn->kin", T, P[li.reshape(-1), :].reshape(k_max, 6, n))
    rows = rows.reshape(6 * k_max, n)
    # the converted columns of these rows: (T P T^T)_kj = T_k P_kj T_j^T
    sub = rows[:, li.reshape(-1)].reshape(6 * k_max, k_max, 6)
    sub = jnp.einsum("mkj,kij->mki", sub, T).reshape(6 * k_max, 6 * k_max)
    rows = rows.at[:, li_w].set(sub, mode="drop")
    x = x.at[li_w].set(jnp.concatenate([pe, jnp.zeros_like(pe)], 1).reshape(-1), mode="drop")
    P, order = _write_rows(P, order, li_w, rows, 1, pose_idx)
    converted = jnp.zeros((L,), bool).at[jnp.where(ok, sel, L)].set(True, mode="drop")
    return P, x, order, converted, jnp.all(jnp.isfinite(rows))


# ---------------------------------------------------------------------------------------------
# The step


def cv_process(
    config: SlamConfig, noise: InsNoise, x_robot: Array, inp: InsInputs, layout: StateLayout
) -> tuple[Array, Array, Array, Array]:
    """Robot transition without an IMU (``motion_model = "constant_velocity"``): MonoSLAM's
    constant linear and angular velocity (:class:`jvslam.models.ConstantVelocityModel`) on
    ``[p, q, v, w]`` over the frame interval, white linear acceleration ``cv_sigma_accel``
    (NED) and angular acceleration ``cv_sigma_alpha`` (body); the telemetry error states as
    with the IMU; the IMU bias and gravity states stay (unobserved, unchanged). Returns
    ``(x_new, F, Q, dt)`` (robot_dim)."""
    x = x_robot
    dt = jnp.where(inp.step_valid, jnp.maximum(inp.frame_dt, 0.0), 0.0).astype(x.dtype)
    model = ConstantVelocityModel(config.cv_sigma_accel, config.cv_sigma_alpha)
    sub = jnp.asarray(np.concatenate([np.arange(0, 10), np.asarray(layout.indices("w"))]))
    xs = x[sub]
    xs_new = model.propagate(xs, None, dt)
    Fs, G = model.jacobians(xs, None, dt)
    Qs = G @ model.noise_cov(dt, x.dtype) @ G.T
    n = layout.robot_dim
    F = jnp.eye(n, dtype=x.dtype).at[sub[:, None], sub[None, :]].set(Fs)
    Q = jnp.zeros((n, n), x.dtype).at[sub[:, None], sub[None, :]].set(symmetrize(Qs))
    x_new, F, Q = telemetry_error_transition(noise, x.at[sub].set(xs_new), F, Q, dt, layout)
    return x_new, F, Q, dt


def _sanitize_imu(inp: InsInputs) -> tuple[InsInputs, Array]:
    """Non-finite IMU samples are replaced by the mean of the step's finite ones (or masked
    out when none is finite). Returns the inputs and whether anything was replaced."""
    ok = jnp.all(jnp.isfinite(inp.accel), -1) & jnp.all(jnp.isfinite(inp.gyro), -1)
    ok = ok & jnp.isfinite(inp.dt)
    bad = inp.mask & ~ok
    good = inp.mask & ok
    ng = jnp.maximum(jnp.sum(good), 1)
    mean_a = jnp.sum(jnp.where(good[:, None], inp.accel, 0.0), 0) / ng
    mean_w = jnp.sum(jnp.where(good[:, None], inp.gyro, 0.0), 0) / ng
    accel = jnp.where(ok[:, None], inp.accel, mean_a)
    gyro = jnp.where(ok[:, None], inp.gyro, mean_w)
    dt = jnp.where(jnp.isfinite(inp.dt), inp.dt, 0.0)
    mask = inp.mask & (ok | jnp.any(good))
    return inp._replace(accel=accel, gyro=gyro, dt=dt, mask=mask), jnp.any(bad)


def slam_step(
    config: SlamConfig,
    noise: InsNoise,
    geo: _Static,
    state: SlamState,
    inp: SlamStepInputs,
    stop_after: str | None = None,
) -> tuple[SlamState, dict]:
    """One frame of EKF-SLAM (pure; see the module docstring). Returns the new state and the
    per-step outputs (a dict of arrays).

    ``stop_after`` (static; benchmarks only) returns early after ``"propagate"`` (robot
    propagation and telemetry), ``"predict"`` (landmark predictions and innovation
    covariances), ``"search"`` (active search) or ``"update"`` (RANSAC and the visual update),
    with the intermediate results as outputs, so each phase can be timed.
    """
    layout = slam_layout(config)
    r_dim, L = layout.robot_dim, layout.n_landmarks
    K = max(config.max_search, 1)
    vision_on = config.max_search > 0
    ps = config.patch_size
    half = ps // 2
    cam = geo.camera
    W, H = cam.width, cam.height
    st_step = jnp.asarray(0, jnp.int32)
    valid_step = inp.ins.step_valid
    state0 = state

    # 1. propagation ----------------------------------------------------------------------
    ins, imu_bad = _sanitize_imu(inp.ins)
    st_step = st_step | jnp.where(imu_bad, int(Status.NONFINITE_INPUT), 0)
    belief = state.belief
    if config.motion_model == "constant_velocity":
        x_r, F, Q, dt_cv = cv_process(config, noise, belief.mean[:r_dim], ins, layout)
    else:
        x_r, F, Q = ins_process(noise, belief.mean[:r_dim], ins, layout)
    prop_ok = jnp.all(jnp.isfinite(x_r)) & jnp.all(jnp.isfinite(F)) & jnp.all(jnp.isfinite(Q))
    x_r = jnp.where(prop_ok, x_r, belief.mean[:r_dim])
    F = jnp.where(prop_ok, F, jnp.eye(r_dim, dtype=F.dtype))
    Q = jnp.where(prop_ok, Q, 0.0)
    st_step = st_step | jnp.where(prop_ok, 0, int(Status.NONFINITE_INPUT))
    dt_tot = jnp.sum(jnp.where(ins.mask & ins.step_valid, ins.dt, 0.0))  # step length (s)
    if config.motion_model == "constant_velocity":
        dt_tot = dt_cv
    if config.fc_attitude_error_state:
        # Gauss-Markov FC attitude error: exact first-order discretisation over the step
        ia = jnp.asarray(layout.indices("att_error"))
        phi_a = jnp.exp(-dt_tot / config.fc_att_error_tau_s)
        var_a = jnp.square(jnp.radians(jnp.asarray(config.fc_att_error_sigma_deg, F.dtype)))
        x_r = x_r.at[ia].set(phi_a * x_r[ia])
        F = F.at[ia, ia].set(phi_a)
        Q = Q.at[ia, ia].set(var_a * (1.0 - phi_a**2))
    if config.ground_plane_state:
        # the terrain under the camera's view changes as the UAV flies: a random walk of the
        # plane height in the horizontal distance flown
        ig = layout["ground"].start
        dist_km = jnp.linalg.norm(x_r[7:9]) * dt_tot * 1e-3
        Q = Q.at[ig, ig].add(jnp.square(config.ground_walk_m_per_sqrt_km) * dist_km)
    x_r, F, Q = _normalised_transition(x_r, F, Q, layout)
    belief = propagate_robot_block(belief, layout, x_r, F, Q)

    # 2. telemetry ----------------------------------------------------------------------
    mag = None
    if geo.mag_field_ned is not None:
        mag = MagnetometerCalibration(geo.mag_field_ned, geo.mag_hard_iron)
    ups = _updaters(config, mag)
    full_st = jnp.zeros((len(_TELEMETRY),), jnp.int32)
    full_nis = jnp.zeros((len(_TELEMETRY),), belief.mean.dtype)
    ll_tel = jnp.zeros((), belief.mean.dtype)
    if ups:
        belief, st_tel, nis_tel, ll_tel = apply_robot_updates_stacked(
            noise, belief, layout, ups, ins, symmetrize_result=False
        )
    for i, u in enumerate(ups):
        full_st = full_st.at[_TELEMETRY.index(u.name)].set(st_tel[i])
        full_nis = full_nis.at[_TELEMETRY.index(u.name)].set(nis_tel[i])
    st_step = st_step | jnp.where(
        jnp.any((full_st & int(Status.NONFINITE_INPUT)) != 0), int(Status.NONFINITE_INPUT), 0
    )

    if stop_after == "propagate":
        return state._replace(belief=belief), {"st": full_st}

    # 3. vision -------------------------------------------------------------------------
    frame = inp.frame
    thumb = _thumb(frame)
    img_std = jnp.std(thumb)
    unusable = img_std < config.min_image_std
    frozen = jnp.mean(jnp.abs(thumb - state.prev_thumb)) < config.frozen_threshold
    use_img = valid_step & ~unusable & ~frozen
    if config.min_vision_agl_m > 0:
        # camera height above the ground plane from the propagated, telemetry-updated mean
        p_c, _ = camera_pose_in_ned(
            belief.mean[0:3], belief.mean[3:7], geo.R_cam_from_body, geo.p_cam_in_body
        )
        low = (_ground_down(belief.mean, state, layout) - p_c[2]) < config.min_vision_agl_m
        st_step = st_step | jnp.where(valid_step & low, int(Status.LOW_ALTITUDE), 0)
        use_img = use_img & ~low
    st_step = st_step | jnp.where(valid_step & unusable, int(Status.IMAGE_UNUSABLE), 0)
    st_step = st_step | jnp.where(valid_step & frozen & ~unusable, int(Status.FROZEN_IMAGE), 0)

    slots = state.slots
    x, P = belief
    lms = layout.landmarks(x)
    margin = float(half + 1)
    pidx = pose_indices(layout)
    npose = int(pidx.shape[0])
    lms_lin, relin = _fej_points(config, x, lms, slots, geo, margin, pidx)
    uv, proj_ok, hcam, J_r, J_l = _predict_all(
        x, lms, slots.euclidean, geo, margin, pidx, lms_lin
    )
    lm_idx = layout.landmark_indices(jnp.arange(L))  # (L, 6)
    idx13 = jnp.concatenate([jnp.broadcast_to(jnp.asarray(pidx), (L, npose)), lm_idx], axis=1)
    Pb = P[idx13[:, :, None], idx13[:, None, :]]  # (L, 13, 13)
    Hb = jnp.concatenate([J_r, J_l], axis=2)  # (L, 2, 13)
    px_var = _pixel_var(config, geo, x.dtype)
    R_px = px_var * jnp.eye(2, dtype=x.dtype)
    S = jnp.einsum("lia,lab,ljb->lij", Hb, Pb, Hb) + R_px
    S = 0.5 * (S + jnp.swapaxes(S, 1, 2))
    finite_pred = jnp.all(jnp.isfinite(uv), -1) & jnp.all(jnp.isfinite(S), (-1, -2))
    visible = slots.active & proj_ok & finite_pred
    # search-region size: n_sigma times the largest std of S
    tr = S[:, 0, 0] + S[:, 1, 1]
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] ** 2
    lam_max = 0.5 * tr + jnp.sqrt(jnp.maximum(0.25 * tr * tr - det, 0.0))
    search_px = config.n_sigma * jnp.sqrt(jnp.maximum(lam_max, 0.0))
    too_big = visible & (search_px > config.kill_search_px)
    searchable = visible & ~too_big & use_img & vision_on
    score_sel = jnp.where(searchable, tr, -jnp.inf)
    _, sel = jax.lax.top_k(score_sel, K)  # most uncertain first
    sel_ok = searchable[sel]
    if stop_after == "predict":
        return state._replace(belief=belief), {"S": S[sel], "uv": uv[sel], "ok": sel_ok}
    matcher = match_patches_xla if config.matcher == "xla" else match_patches  # host
    # the matched pixels are data: no derivative flows into the search (the tuner's
    # decisions-held semantics; forward values unchanged)
    z, zncc, searched = matcher(
        frame, slots.patch0[sel], slots.patch1[sel], jax.lax.stop_gradient(uv[sel]),
        jax.lax.stop_gradient(S[sel]), sel_ok, config.n_sigma, config.search_radius_px,
    )
    z = jax.lax.stop_gradient(z)
    searched = searched & sel_ok
    if stop_after == "search":
        return state._replace(belief=belief), {"z": z, "score": zncc, "S": S[sel]}
    r_px = z - uv[sel]  # (K, 2)
    S_sel = S[sel]
    S_inv = _inv2(S_sel)
    d2 = jnp.einsum("ki,kij,kj->k", r_px, S_inv, r_px)
    matched = searched & (zncc >= config.min_zncc) & (d2 <= config.gate_chi2)
    matched = matched & jnp.all(jnp.isfinite(r_px), -1)
    r_px = jnp.where(matched[:, None], r_px, 0.0)
    # the matched landmarks first, in search order (a stable permutation of the K searched:
    # every per-landmark result goes back through sel, RANSAC and the update keep their
    # order), so that the block products below are sized to the number of matches
    n_m = jnp.sum(matched)
    pos = jnp.where(matched, jnp.cumsum(matched) - 1, n_m + jnp.cumsum(~matched) - 1)
    perm = jnp.zeros((K,), jnp.int32).at[pos].set(jnp.arange(K, dtype=jnp.int32))
    sel, z, searched, matched, r_px, S_inv = (
        a[perm] for a in (sel, z, searched, matched, r_px, S_inv)
    )

    # block products H P (2K, n) (row gathers of the symmetric P: column gathers are slow
    # on CPU) and H P H^T (2K, 2K), of the first b (>= n_m) landmarks only (static buckets,
    # lax.switch; the rows of the others are zero)
    Hr_s, Hl_s, li_s = J_r[sel], J_l[sel], lm_idx[sel]
    Hr_s = jnp.where(matched[:, None, None], Hr_s, 0.0)
    Hl_s = jnp.where(matched[:, None, None], Hl_s, 0.0)
    n = P.shape[0]

    def block_products(b: int):  # noqa: ANN202
        def f():  # noqa: ANN202
            HP_b, HPHt_b = visual_block_products(P, Hr_s[:b], Hl_s[:b], li_s[:b], pidx)
            if b == K:
                return HP_b, HPHt_b
            HP_p = jnp.concatenate([HP_b, jnp.zeros((2 * (K - b), n), P.dtype)], 0)
            HPHt_p = jnp.zeros((2 * K, 2 * K), P.dtype).at[: 2 * b, : 2 * b].set(HPHt_b)
            return HP_p, HPHt_p

        return f

    m_buckets = _match_buckets(K)
    m_idx = sum((n_m > b).astype(jnp.int32) for b in m_buckets[:-1])
    HP, HPHt = jax.lax.switch(m_idx, [block_products(b) for b in m_buckets])
    # 1-point RANSAC, linearised: hypothesis i moves every prediction by HPHt[:, i] S_ii^-1 r_i
    w = jnp.einsum("kij,kj->ki", S_inv, r_px)  # (K, 2)
    D = jnp.einsum("mki,ki->mk", HPHt.reshape(2 * K, K, 2), w)  # (2K, K): change per hyp
    res_after = r_px.reshape(2 * K)[:, None] - D  # (2K, K)
    res_after = res_after.reshape(K, 2, K)
    err = jnp.sqrt(jnp.sum(res_after**2, axis=1))  # (K match, K hyp)
    inl = (err < config.ransac_threshold_px) & matched[:, None] & matched[None, :]
    support = jnp.sum(inl, axis=0)
    best = jnp.argmax(support)
    inlier = inl[:, best] & (support[best] >= config.min_ransac_support)
    # the update uses at most max_update inliers (the most uncertain first: sel is ordered)
    U = min(config.max_update, K)
    u_sel = jnp.nonzero(inlier, size=U, fill_value=K)[0]
    u_ok = u_sel < K
    u_c = jnp.clip(u_sel, 0, K - 1)
    inlier = jnp.zeros((K,), bool).at[u_sel].set(u_ok, mode="drop")
    rows = (2 * u_c[:, None] + jnp.arange(2)[None, :]).reshape(-1)
    mask_rows = jnp.repeat(u_ok, 2)
    R_all = px_var * jnp.eye(2 * U, dtype=x.dtype)

    def visual_update(ub: int):  # noqa: ANN202
        # the first ub of the selected inliers (all of them: ub >= their count); masked rows
        # are removed exactly, so every bucket gives the same update (O(n^2 ub) each). The
        # branches return the covariance increment (n x n), not P (see _update_buckets).
        def f():  # noqa: ANN202
            if ub == 0:  # no inlier: a zero increment, no n x n product
                return Gaussian(x, jnp.zeros_like(P)), UpdateInfo(
                    jnp.asarray(0, jnp.int32), jnp.zeros((), x.dtype), jnp.zeros((), x.dtype)
                )
            rb = rows[: 2 * ub]
            return ekf_update_factored(
                Gaussian(x, P), HP[rb].T, HPHt[rb][:, rb], r_px[u_c[:ub]].reshape(-1),
                R_all[: 2 * ub, : 2 * ub], None, mask_rows[: 2 * ub], True, False,
                increment=True,
            )

        return f

    # the update's size follows the number of inliers (static buckets, lax.switch; branch 0:
    # no inlier, e.g. a lost frame, where every bucket's update returns the prior exactly)
    buckets = _update_buckets(U)
    n_u = jnp.sum(u_ok)
    b_idx = (n_u > 0).astype(jnp.int32) + sum((n_u > b).astype(jnp.int32) for b in buckets[:-1])
    branches = [visual_update(0)] + [visual_update(b) for b in buckets]
    post, vinfo = jax.lax.switch(b_idx, branches)
    post = Gaussian(post.mean, P + post.cov)
    v_status_1 = jnp.where(jnp.any(inlier), vinfo.status, 0)
    v_ll = jnp.where(jnp.any(inlier), vinfo.log_likelihood, 0.0)
    if config.rescue_chi2 > 0:
        # Civera et al. 2010, second stage: rescue the high-innovation matches the 1-point
        # hypothesis did not explain, re-tested (linearised) against the partial posterior
        x1, P1 = post
        dx = x1 - x
        Jr_s, Jl_s = J_r[sel], J_l[sel]
        dh = jnp.einsum("kia,a->ki", Jr_s, dx[pidx]) + jnp.einsum("kib,kb->ki", Jl_s, dx[li_s])
        r2 = jnp.where(matched[:, None], z - uv[sel] - dh, 0.0)
        i13 = idx13[sel]
        Hb_s = jnp.concatenate([Jr_s, Jl_s], axis=2)
        S1 = jnp.einsum("kia,kab,kjb->kij", Hb_s, P1[i13[:, :, None], i13[:, None, :]], Hb_s)
        S1 = S1 + R_px
        d2_1 = jnp.einsum("ki,kij,kj->k", r2, _inv2(S1), r2)
        cand = matched & ~inlier & (d2_1 <= config.rescue_chi2)
        c_sel = jnp.nonzero(cand, size=U, fill_value=K)[0]
        c_ok = c_sel < K
        c_c = jnp.clip(c_sel, 0, K - 1)
        Hr2 = jnp.where(c_ok[:, None, None], Jr_s[c_c], 0.0)
        Hl2 = jnp.where(c_ok[:, None, None], Jl_s[c_c], 0.0)
        HP2, HPHt2 = visual_block_products(P1, Hr2, Hl2, li_s[c_c], pidx)
        post, vinfo2 = ekf_update_factored(
            post, HP2.T, HPHt2, r2[c_c].reshape(-1), R_all, None, jnp.repeat(c_ok, 2), True,
            False,
        )
        rescued = jnp.zeros((K,), bool).at[c_sel].set(c_ok, mode="drop")
        v_status_1 = v_status_1 | jnp.where(jnp.any(rescued), vinfo2.status, 0)
        v_ll = v_ll + jnp.where(jnp.any(rescued), vinfo2.log_likelihood, 0.0)
        inlier = inlier | rescued
    any_inl = jnp.any(inlier)
    v_status = v_status_1
    v_nis = jnp.where(any_inl, vinfo.mahalanobis, 0.0)
    # without a usable image no row is searched, so both updates are masked out entirely
    # and return the prior exactly (no select over P needed)
    belief = normalise_quaternion_block(post, layout)
    if config.reentry == "map_frame":
        # consider (Schmidt) state: the updates keep its zero mean and its own covariance
        # block (no measurement depends on it directly, so this is exactly the Schmidt-
        # Kalman update of the step; PSD: the optimal update plus K_m S K_m^T >= 0)
        belief = _consider_reset(belief, layout, state.belief)
    if stop_after == "update":
        return state._replace(belief=belief), {"inlier": inlier}
    n_visible = jnp.sum(visible)
    st_step = st_step | jnp.where(
        use_img & (n_visible > 0) & ~any_inl & (jnp.sum(slots.active) > 0), int(Status.LOST), 0
    )

    # per-slot results of this frame
    matched_L = jnp.zeros((L,), bool).at[sel].set(matched & use_img)
    inlier_L = jnp.zeros((L,), bool).at[sel].set(inlier & use_img)
    searched_L = jnp.zeros((L,), bool).at[sel].set(searched & use_img)
    innov_L = jnp.zeros((L, 2), x.dtype).at[sel].set(jnp.where(matched[:, None], r_px, 0.0))
    n_search = slots.n_search + searched_L.astype(jnp.int32)
    n_match = slots.n_match + inlier_L.astype(jnp.int32)
    n_unseen = jnp.where(visible | ~slots.active, 0, slots.n_unseen + 1)

    # 4. map management -----------------------------------------------------------------
    x, P = belief
    lms = layout.landmarks(x)
    p_cam, R_cn = _cam_pose(x[pidx], geo)
    cam_now = _camera(x[pidx], geo)
    euclid = slots.euclidean
    # reparametrisation by the linearity index
    sig_rho = jnp.sqrt(jnp.maximum(P[lm_idx[:, 5], lm_idx[:, 5]], 0.0))
    lin = jax.vmap(lambda l_, s_: linearity_index(l_, s_, p_cam))(lms, sig_rho)
    convert = slots.active & ~euclid & (lin < config.reparam_threshold) & (lms[:, 5] > 0)
    # Covariance writes below are row writes: each block rewritten this step (conversions,
    # re-entries, new landmarks) writes its full rows with a write order; the columns are
    # synced once at the end (_sync_columns, fused with the symmetrisation and the zeroing
    # of removed slots). Between writes the only other rows read are the camera pose, the
    # map_att and the ground-plane rows, which are kept current explicitly (read_rows).
    order = jnp.zeros((n,), jnp.int8)
    # rows read after the writes below (re-entry: p and map_att; new landmarks: the camera
    # pose and the ground plane) are kept current through every write of this step
    names_l = dict(layout.blocks)
    read_rows = np.unique(np.concatenate(
        [pidx] + [np.asarray(layout.indices(b)) for b in ("map_att", "ground") if b in names_l]
    )).astype(np.int32)
    P, x, order, convert, pieces_ok = _convert_rows(
        P, x, order, layout, convert, 2 * config.max_new_per_step, read_rows
    )
    euclid = euclid | convert
    lms = layout.landmarks(x)

    # deletion and leaving
    behind = slots.active & (hcam[:, 2] <= 0.0)
    neg_rho = slots.active & ~euclid & (lms[:, 5] < 0.0)
    bad_ratio = (
        slots.active
        & (n_search >= config.kill_min_searches)
        & (n_match.astype(jnp.float32) < config.kill_ratio * n_search.astype(jnp.float32))
    )
    good = n_match >= config.persist_min_matches
    out_long = slots.active & (n_unseen >= config.out_of_view_steps)
    # a slot whose own variances went negative or non-finite (rounding in a badly conditioned
    # P) is removed: marginalising it out is exact for the rest of the state
    d_lm = jnp.diagonal(P)[lm_idx]  # (L, 6)
    degenerate = slots.active & (
        jnp.any(~jnp.isfinite(d_lm), 1)
        | jnp.any(d_lm < -1e-9 * (1.0 + jnp.abs(d_lm).max(1, keepdims=True)), 1)
    )
    delete = (
        too_big | neg_rho | bad_ratio | degenerate | ((behind | out_long) & ~good)
    ) & slots.active
    leave = slots.active & ~delete & (behind | out_long) & good

    # persistent-map candidates for re-entry (predicted visible, not in the EKF)
    pm = state.pmap
    R_ = R_cn

    def proj_pm(pt):
        uvp, ok = cam_now.project(R_ @ (pt - p_cam), check_image=True, margin=margin + 4.0)
        return uvp, ok

    uv_pm, ok_pm = jax.vmap(proj_pm)(pm.xyz)
    dist_pm = jnp.linalg.norm(pm.xyz - p_cam, axis=1)
    cand_pm = pm.valid & ~pm.in_ekf & ok_pm & use_img & (dist_pm > config.d_min_m)

    # grid occupancy from visible landmarks that stay
    gc, gr = config.grid_cols, config.grid_rows

    def cell_of(q):
        cx = jnp.clip(jnp.floor(q[..., 0] / W * gc), 0, gc - 1).astype(jnp.int32)
        cy = jnp.clip(jnp.floor(q[..., 1] / H * gr), 0, gr - 1).astype(jnp.int32)
        return cy * gc + cx

    stays_vis = visible & ~delete & ~leave
    occ = jnp.zeros((gc * gr,), bool).at[cell_of(uv)].max(stays_vis)
    # re-entry: one per free cell, most matched first
    Kr = config.max_reactivate_per_step
    pm_score = jnp.where(cand_pm & ~occ[cell_of(uv_pm)], pm.n_match.astype(x.dtype), -jnp.inf)
    pm_score_top, pm_sel = _top_k_small(pm_score, Kr)
    pm_sel_ok = jnp.isfinite(pm_score_top)
    # avoid two re-entries in one cell
    cells_re = cell_of(uv_pm[pm_sel])
    dup = jnp.any(
        (cells_re[:, None] == cells_re[None, :]) & jnp.tril(jnp.ones((Kr, Kr), bool), -1)
        & pm_sel_ok[None, :],
        axis=1,
    )
    pm_sel_ok = pm_sel_ok & ~dup
    occ = occ.at[cells_re].max(pm_sel_ok)

    # new-landmark candidates from the corners
    C = inp.corners.shape[0]
    cxy = jnp.round(inp.corners)  # the stored patch is centred on a pixel
    im = config.init_margin_px
    in_img = (
        (cxy[:, 0] >= im)
        & (cxy[:, 0] <= W - 1 - im)
        & (cxy[:, 1] >= im)
        & (cxy[:, 1] <= H - 1 - im)
    )
    ccell = cell_of(cxy)
    pts_taken = jnp.concatenate([uv, uv_pm[pm_sel]], 0)
    taken_ok = jnp.concatenate([stays_vis, pm_sel_ok], 0)
    dd = cxy[:, None, :] - pts_taken[None, :, :]
    d2min = jnp.min(
        jnp.where(taken_ok[None, :], dd[..., 0] * dd[..., 0] + dd[..., 1] * dd[..., 1], jnp.inf),
        axis=1,
    )
    c_ok = (
        inp.corner_valid & in_img & ~occ[ccell] & (d2min >= config.min_separation_px**2)
        & use_img & jnp.all(jnp.isfinite(cxy), -1)
    )
    # the first candidate (corner order) of each free cell
    ar_c = jnp.arange(C, dtype=jnp.int32)
    first_in = jnp.full((gc * gr,), C, jnp.int32).at[ccell].min(jnp.where(c_ok, ar_c, C))
    c_sel_mask = c_ok & (first_in[ccell] == ar_c)
    Kn = config.max_new_per_step
    c_sel = jnp.nonzero(c_sel_mask, size=Kn, fill_value=0)[0]
    c_sel_ok = jnp.arange(Kn) < jnp.sum(c_sel_mask)

    # make room: evict the stalest landmarks when the map is full
    free0 = ~slots.active | delete | leave
    want = jnp.sum(pm_sel_ok) + jnp.sum(c_sel_ok)
    need = jnp.maximum(want - jnp.sum(free0), 0)
    map_full = need > 0
    st_step = st_step | jnp.where(map_full, int(Status.MAP_FULL), 0)
    ev_score = jnp.where(
        slots.active & ~free0 & ~inlier_L,
        (~visible).astype(x.dtype) * 1e6
        + n_unseen.astype(x.dtype) * 1e3
        + (n_search - n_match).astype(x.dtype),
        -jnp.inf,
    )
    Ke = Kr + Kn
    ev_top, ev_sel = jax.lax.top_k(ev_score, Ke)
    ev_ok = (jnp.arange(Ke) < need) & jnp.isfinite(ev_top)
    evict = jnp.zeros((L,), bool).at[ev_sel].max(ev_ok)
    leave = leave | (evict & good)
    delete = delete | (evict & ~good)

    # write leaving landmarks to the persistent map
    M = config.persistent_capacity
    pe_all = jax.vmap(_lm_euclidean_point)(lms, euclid)
    Jl = jax.vmap(lambda l_, e_: jax.jacfwd(_lm_euclidean_point)(l_, e_))(lms, euclid)  # (L,3,6)
    Pll = P[lm_idx[:, :, None], lm_idx[:, None, :]]
    cov_all = jnp.einsum("lia,lab,ljb->lij", Jl, Pll, Jl)
    new_pm = leave & (slots.pm_index < 0)
    rank = jnp.cumsum(new_pm) - 1
    tgt_new = (pm.ptr + rank) % M
    tgt = jnp.where(slots.pm_index >= 0, slots.pm_index, tgt_new).astype(jnp.int32)
    tgt_w = jnp.where(leave, tgt, M)  # M = dropped
    # The large arrays (estimate, covariance, patches) are written once at the end of the
    # step, only when it is kept (one in-place scatter of <= L rows, no select over the M
    # rows: 0.7 ms per step at M = 2048); reads of the written map (re-entry, below) go
    # through _pm_written. Leaving slots have distinct targets.
    pm_writes = (pe_all, cov_all, slots.patch0, slots.patch1)
    pm_id = pm.id.at[tgt_w].set(slots.id, mode="drop")
    pm_valid = pm.valid.at[tgt_w].set(True, mode="drop")
    pm_nm = pm.n_match.at[tgt_w].set(n_match, mode="drop")
    # a deleted landmark that had a persistent entry frees it from "in EKF" too (kept there)
    rel = jnp.where((leave | delete) & (slots.pm_index >= 0), slots.pm_index, M)
    pm_in = pm.in_ekf.at[rel].set(False, mode="drop")
    # a deleted re-entered landmark is not offered again
    pm_valid = pm_valid.at[jnp.where(delete & (slots.pm_index >= 0), slots.pm_index, M)].set(
        False, mode="drop"
    )
    pm_in = pm_in.at[tgt_w].set(False, mode="drop")
    # a ring slot overwritten by a new entry that was in the EKF: detach that slot
    overwritten = jnp.where(leave & (slots.pm_index < 0), tgt_new, M)
    ptr = ((pm.ptr + jnp.sum(new_pm)) % M).astype(jnp.int32)

    gone = delete | leave
    # the mean now; the covariance rows and columns at the end (unless the slot is refilled)
    x = jnp.where(_state_mask(layout, gone), 0.0, x)
    active = slots.active & ~gone
    pm_index = jnp.where(gone, -1, slots.pm_index)
    # slots pointing at an overwritten ring entry lose their link
    hit = jnp.any(pm_index[:, None] == jnp.where(overwritten < M, overwritten, -2)[None, :], 1)
    pm_index = jnp.where(hit, -1, pm_index)
    n_search = jnp.where(gone, 0, n_search)
    n_match = jnp.where(gone, 0, n_match)
    n_unseen = jnp.where(gone, 0, n_unseen)
    euclid = euclid & ~gone
    ids = jnp.where(gone, -1, slots.id)

    # free slots for re-entries then new landmarks
    free = ~active
    free_idx = jnp.nonzero(free, size=Ke, fill_value=L)[0]
    n_free = jnp.sum(free)
    # re-entries take the first free slots
    re_rank = jnp.cumsum(pm_sel_ok) - 1
    re_slot = jnp.where(pm_sel_ok & (re_rank < n_free), free_idx[jnp.clip(re_rank, 0, Ke - 1)], L)
    re_ok = re_slot < L
    n_re = jnp.sum(re_ok)
    nw_rank = jnp.cumsum(c_sel_ok) - 1 + n_re
    nw_slot = jnp.where(c_sel_ok & (nw_rank < n_free), free_idx[jnp.clip(nw_rank, 0, Ke - 1)], L)
    nw_ok = nw_slot < L

    # re-entry: Euclidean with the stored (inflated) marginal; no cross-correlations
    # ("independent") or the robot position's ("relative")
    re_idx = jnp.where(re_ok[:, None], layout.landmark_indices(jnp.clip(re_slot, 0, L - 1)), n)
    # the re-entering rows, read before the write at the end
    pm_read = tuple(a[pm_sel] for a in (pm.xyz, pm.cov, pm.patch0, pm.patch1))
    hit = tgt_w[None, :] == pm_sel[:, None]  # (Kr, L)
    j_hit, any_hit = jnp.argmax(hit, axis=1), jnp.any(hit, axis=1)

    def _pm_written(k: int, new_rows: Array) -> Array:
        # (pm.xyz, pm.cov, pm.patch0, pm.patch1)[k].at[tgt_w].set(new_rows)[pm_sel], unwritten
        old = pm_read[k]
        return jnp.where(any_hit.reshape((-1,) + (1,) * (old.ndim - 1)), new_rows[j_hit], old)

    pm_pts = _pm_written(0, pe_all)
    re_mean = jnp.concatenate([pm_pts, jnp.zeros_like(pm_pts)], 1)
    x = x.at[re_idx].set(re_mean, mode="drop")
    blk = jnp.zeros((Kr, 6, 6), x.dtype).at[:, 0:3, 0:3].set(
        config.reentry_inflation * _pm_written(1, cov_all)
    )
    if config.reentry == "map_frame":
        # l = p + Exp(m) (l_s - p_hat) + n: the robot's current position (as "relative") and
        # the stored map's common attitude error m, shared by every re-entered landmark
        ir = jnp.asarray(layout.indices("p", "map_att"))
        lev = pm_pts - x[jnp.asarray(layout.indices("p"))]  # (Kr, 3)
        eye = jnp.broadcast_to(jnp.eye(3, dtype=x.dtype), (Kr, 3, 3))
        J_re = jnp.concatenate([eye, -skew(lev)], axis=2)  # (Kr, 3, 6)
        rows_re = reentry_rows(P, re_idx, ir, blk, True, J_re)
    elif config.reentry == "relative_pose":
        # l = p + R(q) u with u = R(q_hat)^T (l_hat - p_hat) fixed in the body frame: the
        # landmark's absolute error is the robot's current pose error through its lever
        # (plus the independent part): no absolute attitude comes back from the stored map
        ir = jnp.asarray(layout.indices("p", "q"))
        xr = x[ir]
        R_hat = quat_to_rotmat(xr[3:7] / jnp.linalg.norm(xr[3:7]))
        u_b = (pm_pts - xr[0:3]) @ R_hat  # (Kr, 3): R_hat^T (l - p) per row

        def lever(xr_, u):
            q = xr_[3:7] / jnp.linalg.norm(xr_[3:7])
            return xr_[0:3] + quat_to_rotmat(q) @ u

        J_re = jax.vmap(lambda u: jax.jacfwd(lever)(xr, u))(u_b)  # (Kr, 3, 7)
        rows_re = reentry_rows(P, re_idx, ir, blk, True, J_re)
    else:
        rows_re = reentry_rows(
            P, re_idx, jnp.asarray(layout.indices("p")), blk, config.reentry == "relative"
        )
    pieces_ok = pieces_ok & jnp.all(jnp.isfinite(rows_re))
    P, order = _write_rows(P, order, re_idx.reshape(-1), rows_re, 2, read_rows)
    re_w = jnp.where(re_ok, re_slot, L)
    active = active.at[re_w].set(True, mode="drop")
    euclid = euclid.at[re_w].set(True, mode="drop")
    ids = ids.at[re_w].set(pm_id[pm_sel], mode="drop")
    pm_index = pm_index.at[re_w].set(pm_sel.astype(jnp.int32), mode="drop")
    patch0 = slots.patch0.at[re_w].set(_pm_written(2, slots.patch0), mode="drop")
    patch1 = slots.patch1.at[re_w].set(_pm_written(3, slots.patch1), mode="drop")
    n_match = n_match.at[re_w].set(pm_nm[pm_sel], mode="drop")
    n_search = n_search.at[re_w].set(pm_nm[pm_sel], mode="drop")
    pm_in = pm_in.at[jnp.where(re_ok, pm_sel, M)].set(True, mode="drop")

    # new landmarks: inverse depth with the depth prior; covariance from the Jacobian blocks
    pose = x[pidx]
    uv_new = cxy[c_sel]
    g_state = config.ground_plane_state
    g_down = _ground_down(x, state, layout)
    rho0, sig_rho0 = jax.vmap(lambda q: _depth_prior(pose, q, g_down, geo, config))(uv_new)
    # with a ground-plane state the initialisation is a function of (camera pose, plane
    # height): its Jacobian (and the new rows of P) take both
    gidx = (
        np.concatenate([pidx, [layout["ground"].start]]).astype(np.int32) if g_state else pidx
    )
    pose_g = x[gidx]

    lm_new, Gr, Gz = jax.vmap(
        lambda q, r: _landmark_init(pose_g, q, r, g_down, geo, config)
    )(uv_new, rho0)
    Sz = jax.vmap(
        lambda s: jnp.diag(jnp.stack([px_var, px_var, s * s]))
    )(sig_rho0)
    nw_idx = jnp.where(nw_ok[:, None], layout.landmark_indices(jnp.clip(nw_slot, 0, L - 1)), n)
    A = jnp.einsum("kia,an->kin", Gr, P[gidx, :])  # (Kn, 6, n)
    Ppp = P[gidx][:, gidx]
    B = jnp.einsum("kia,ab,ljb->kilj", Gr, Ppp, Gr)  # (Kn, 6, Kn, 6)
    B = B + jnp.einsum("kia,kab,kjb->kij", Gz, Sz, Gz)[:, :, None, :] * jnp.eye(
        Kn, dtype=x.dtype
    )[:, None, :, None]
    flat = nw_idx.reshape(-1)
    x = x.at[flat].set(lm_new.reshape(-1), mode="drop")
    rows_nw = A.reshape(Kn * 6, n).at[:, flat].set(B.reshape(Kn * 6, Kn * 6), mode="drop")
    pieces_ok = pieces_ok & jnp.all(jnp.isfinite(rows_nw))
    P, order = _write_rows(P, order, flat, rows_nw, 3, None)
    nw_w = jnp.where(nw_ok, nw_slot, L)
    new_ids = (state.next_id + jnp.cumsum(nw_ok) - 1).astype(jnp.int32)
    active = active.at[nw_w].set(True, mode="drop")
    euclid = euclid.at[nw_w].set(False, mode="drop")
    ids = ids.at[nw_w].set(new_ids, mode="drop")
    pm_index = pm_index.at[nw_w].set(-1, mode="drop")
    patch0 = patch0.at[nw_w].set(extract_patches(frame, uv_new, ps), mode="drop")
    patch1 = patch1.at[nw_w].set(half_resolution_patches(frame, uv_new, ps), mode="drop")
    n_search = n_search.at[nw_w].set(0, mode="drop")
    n_match = n_match.at[nw_w].set(0, mode="drop")
    n_unseen = n_unseen.at[nw_w].set(0, mode="drop")
    next_id = (state.next_id + jnp.sum(nw_ok)).astype(jnp.int32)

    if g_state:  # the EKF's own plane (updated through the landmarks' correlations)
        ground = x[layout["ground"].start]
    else:  # ground plane from converged landmarks below the camera
        lms = layout.landmarks(x)
        var_d = P[lm_idx[:, 2], lm_idx[:, 2]]
        below = active & euclid & (lms[:, 2] > x[2] + 2.0) & (var_d < 4.0)
        nb = jnp.sum(below)
        mean_d = jnp.sum(jnp.where(below, lms[:, 2], 0.0)) / jnp.maximum(nb, 1)
        ground = jnp.where(nb >= 3, 0.95 * state.ground_down + 0.05 * mean_d, state.ground_down)

    # guards: a non-finite result keeps the previous state; divergence is flagged. Every
    # write into P this step was tested finite (propagation, the updates' factors, the
    # conversion / re-entry / new-landmark rows), so the n x n result is not scanned again.
    finite = jnp.all(jnp.isfinite(x)) & pieces_ok & jnp.all(jnp.isfinite(jnp.diagonal(P)))
    keep = finite & valid_step
    refilled = jnp.zeros((L,), bool).at[re_w].set(True, mode="drop")
    refilled = refilled.at[nw_w].set(True, mode="drop")
    P = _sync_columns(
        P, order, ~_state_mask(layout, gone & ~refilled), keep, state.belief.cov
    )
    st_step = st_step | jnp.where(finite, 0, int(Status.NONFINITE_STATE))
    var_p = jnp.diagonal(P)[0:3]
    diverged = jnp.any(var_p > 1e6) | jnp.any(jnp.diagonal(P)[:r_dim] < -1e-9)
    st_step = st_step | jnp.where(diverged, int(Status.DIVERGED), 0)
    st_step = st_step | jnp.where(v_status != 0, int(Status.GATED) & v_status, 0)

    lin_next = None
    if config.landmark_jacobian != "current":
        # linearisation points for the next frames: a new or re-entered landmark's first
        # estimate; a converted one's Euclidean point (of its first estimate with "first",
        # of the current estimate with "converted"); a re-linearised one's current estimate
        lms_now = layout.landmarks(x)
        lin_next = slots.lin
        if config.landmark_jacobian == "first":
            pt = jax.vmap(_lm_euclidean_point)(slots.lin, jnp.zeros((L,), bool))
            conv_lin = jnp.concatenate([pt, jnp.zeros_like(pt)], 1)
        else:
            conv_lin = lms_now
        lin_next = jnp.where(convert[:, None], conv_lin, lin_next)
        lin_next = jnp.where((relin | gone | refilled)[:, None], lms_now, lin_next)
    new_slots = LandmarkSlots(
        active, euclid, ids, pm_index, patch0, patch1, n_search, n_match, n_unseen, lin_next
    )
    new_pm = PersistentMap(None, None, None, None, pm_id, pm_valid, pm_in, pm_nm, ptr)
    new_state = SlamState(
        Gaussian(x, P), new_slots, new_pm, next_id, ground,
        jnp.where(use_img | unusable, thumb, state.prev_thumb),
    )
    # (P already holds the previous covariance when the step is not kept)
    fallback = state0._replace(
        belief=Gaussian(jnp.where(jnp.isfinite(state.belief.mean), state.belief.mean, 0.0), P)
    )
    # (the persistent map's large arrays are written below, only when the step is kept)
    big = ("xyz", "cov", "patch0", "patch1")
    fallback = fallback._replace(pmap=fallback.pmap._replace(**{k: None for k in big}))
    new_state = jax.tree.map(lambda a, b: jnp.where(keep, a, b), new_state, fallback)
    # (the write's indices depend on the patch reads too (an always-true test): XLA then
    # orders those reads before the in-place write instead of copying the carried arrays)
    read_done = jnp.sum(pm_read[2], dtype=jnp.int32) + jnp.sum(pm_read[3], dtype=jnp.int32) >= 0
    tgt_k = jnp.where(keep & read_done, tgt_w, M)
    pm_big = {
        k: getattr(pm, k).at[tgt_k].set(v, mode="drop")
        for k, v in zip(big, pm_writes, strict=True)
    }
    new_state = new_state._replace(pmap=new_state.pmap._replace(**pm_big))

    # outputs
    x, P = new_state.belief
    lms = layout.landmarks(x)
    sensor_st = jnp.concatenate([full_st, v_status[None]]).astype(jnp.int32)
    nis = jnp.concatenate([full_nis, v_nis[None]])
    out = dict(
        robot_mean=x[: INS_LAYOUT.robot_dim],
        robot_cov_diag=jnp.diagonal(P)[: INS_LAYOUT.robot_dim],
        pose_cov=_pose_cov(x, P),
        lm_xyz=jnp.where(
            new_state.slots.active[:, None],
            jax.vmap(_lm_euclidean_point)(lms, new_state.slots.euclidean),
            0.0,
        ),
        lm_active=new_state.slots.active,
        lm_euclidean=new_state.slots.euclidean,
        lm_id=new_state.slots.id,
        lm_pixel_pred=uv,
        lm_search_cov=S,
        lm_visible=visible,
        lm_matched=matched_L,
        lm_inlier=inlier_L,
        lm_innovation=innov_L,
        step_status=st_step,
        sensor_status=sensor_st,
        log_likelihood=jnp.where(keep & jnp.isfinite(ll_tel + v_ll), ll_tel + v_ll, 0.0),
        nis=nis,
        n_active=jnp.sum(new_state.slots.active).astype(jnp.int32),
        n_new=jnp.sum(nw_ok).astype(jnp.int32),
        n_matched=jnp.sum(matched_L).astype(jnp.int32),
        n_inliers=jnp.sum(inlier_L).astype(jnp.int32),
        n_deleted=jnp.sum(delete).astype(jnp.int32),
        n_reobserved=jnp.sum(re_ok).astype(jnp.int32),
        n_searched=jnp.sum(searched_L).astype(jnp.int32),
        n_visible=n_visible.astype(jnp.int32),
        n_to_persistent=jnp.sum(leave).astype(jnp.int32),
    )
    if config.mount_error_state:
        im = np.asarray(layout.indices("mount_error"))
        out["mount_error"] = x[im]
        out["mount_error_std"] = jnp.sqrt(jnp.maximum(jnp.diagonal(P)[im], 0.0))
    else:
        out["mount_error"] = jnp.zeros((3,), x.dtype)
        out["mount_error_std"] = jnp.zeros((3,), x.dtype)
    if config.focal_error_state:
        i_f = layout["focal_error"].start
        out["focal_scale"] = jnp.exp(x[i_f])
        out["focal_scale_std"] = jnp.exp(x[i_f]) * jnp.sqrt(jnp.maximum(P[i_f, i_f], 0.0))
    else:
        out["focal_scale"] = jnp.ones((), x.dtype)
        out["focal_scale_std"] = jnp.zeros((), x.dtype)
    if config.focal_error_state and config.k1_error_state:
        i_k = layout["k1_error"].start
        out["k1_correction"] = x[i_k]
        out["k1_correction_std"] = jnp.sqrt(jnp.maximum(P[i_k, i_k], 0.0))
    else:
        out["k1_correction"] = jnp.zeros((), x.dtype)
        out["k1_correction_std"] = jnp.zeros((), x.dtype)
    return new_state, out


# ---------------------------------------------------------------------------------------------
# Host side: corners, chunks, run


def detect_corners(frames: np.ndarray, n: int, min_distance: float = 10.0):
    """Shi-Tomasi corners per frame (``cv2.goodFeaturesToTrack``), strongest first, as fixed
    shapes: ``(corners (S, n, 2) float64 px, valid (S, n) bool)``."""
    import cv2

    s = frames.shape[0]
    out = np.zeros((s, n, 2))
    valid = np.zeros((s, n), bool)
    for k in range(s):
        g = cv2.cvtColor(np.ascontiguousarray(frames[k]), cv2.COLOR_RGB2GRAY)
        c = cv2.goodFeaturesToTrack(g, n, 0.01, min_distance, blockSize=7)
        if c is None:
            continue
        c = c.reshape(-1, 2)[:n]
        out[k, : len(c)] = c
        valid[k, : len(c)] = True
    return out, valid


def _robot_only_measurements(meas: InsMeasurements, config: SlamConfig) -> InsMeasurements:
    """Unused sensors are marked invalid (also for the initial belief)."""
    m = with_mag_columns(meas)
    if not config.use_gps:
        m = m._replace(gps_valid=np.zeros_like(m.gps_valid))
    if not config.use_gps_vel:
        m = m._replace(gps_vel_valid=np.zeros_like(m.gps_vel_valid))
    if not config.use_attitude:
        m = m._replace(attitude_valid=np.zeros_like(m.attitude_valid))
    if not config.use_baro:
        m = m._replace(baro_valid=np.zeros_like(m.baro_valid))
    if not config.use_mag:
        m = m._replace(mag_valid=np.zeros_like(m.mag_valid))
    return m


def resolve_motion_model(config: SlamConfig, steps) -> SlamConfig:
    """``config`` with ``motion_model = "auto"`` resolved: ``"inertial"`` when the replay has
    IMU samples, else ``"constant_velocity"``. An inertial model on a replay without IMU
    samples raises ValueError."""
    has_imu = bool(np.any(np.asarray(steps.imu_mask)))
    mm = config.motion_model
    if mm == "auto":
        mm = "inertial" if has_imu else "constant_velocity"
    if mm == "inertial" and not has_imu:
        raise ValueError(
            "run_slam: the replay has no IMU samples; use motion_model = 'constant_velocity' "
            "(or 'auto')"
        )
    return config if mm == config.motion_model else config.replace(motion_model=mm)


def mag_wanted(config: SlamConfig, meas: InsMeasurements) -> bool:
    """Whether the magnetometer is to be fused, given a calibration: ``config.use_mag``, at
    least one valid sample, and no FC attitude fused (its own estimate already contains the
    flight controller's magnetometer: fusing both counts that twice) unless
    ``config.mag_with_attitude``."""
    meas = with_mag_columns(meas)
    if not config.use_mag or not np.any(meas.mag_valid):
        return False
    attitude_fused = config.use_attitude and bool(np.any(meas.attitude_valid))
    return bool(config.mag_with_attitude or not attitude_fused)


def mag_in_use(
    config: SlamConfig, meas: InsMeasurements, magnetometer: MagnetometerCalibration | None
) -> bool:
    """Whether :func:`run_slam` fuses the magnetometer: :func:`mag_wanted` and a
    calibration."""
    return magnetometer is not None and mag_wanted(config, meas)


def _level_attitude(steps) -> np.ndarray | None:
    """Roll and pitch from the mean specific force of the first steps (yaw 0), for flights
    without an attitude sensor."""
    a = np.asarray(steps.imu_accel)[: min(len(steps), 10)]
    m = np.asarray(steps.imu_mask)[: min(len(steps), 10)]
    if not np.any(m):
        return None
    f = a[m].mean(0)  # ~ -R^T g: [0, 0, -g] level
    g = -f / max(np.linalg.norm(f), 1e-9)
    roll = np.arctan2(g[1], g[2])
    pitch = -np.arcsin(np.clip(g[0], -1, 1))
    cr, sr, cp, sp = np.cos(roll / 2), np.sin(roll / 2), np.cos(pitch / 2), np.sin(pitch / 2)
    return np.array([cr * cp, sr * cp, cr * sp, -sr * sp])


def _mag_yaw(q_level: np.ndarray, meas, mag: MagnetometerCalibration) -> float | None:
    """Heading (rad) from the first valid magnetometer sample, tilt-compensated with the
    level attitude ``q_level`` (roll, pitch; yaw 0): ``R_rp (z - b) = Rz(yaw)^T m_ned``."""
    meas = with_mag_columns(meas)
    ok = np.flatnonzero(np.asarray(meas.mag_valid))
    if ok.size == 0:
        return None
    from jvslam._quaternion_np import quat_to_rotmat_np

    u = quat_to_rotmat_np(q_level) @ (
        np.asarray(meas.mag_body)[ok[0]] - np.asarray(mag.hard_iron_ut, float)
    )
    m = np.asarray(mag.field_ned_ut, float)
    if np.hypot(u[0], u[1]) < 1e-6 or np.hypot(m[0], m[1]) < 1e-6:
        return None
    return float(np.arctan2(m[1], m[0]) - np.arctan2(u[1], u[0]))


def _initial_without_attitude(
    b0: Gaussian, steps, meas, config: SlamConfig, mag: MagnetometerCalibration | None = None
) -> Gaussian:
    """Initial attitude without an attitude sensor: roll and pitch from the accelerometer, yaw
    from the magnetometer when one is fused (``mag``; 6 deg std), else from the first GPS
    velocity above 3 m/s (else 0). With GPS the course gives yaw a 35 deg std; in
    visual-inertial mode (no GPS, no magnetometer) yaw and position are the gauge (0, with
    0.01 rad / 0.01 m)."""
    q = _level_attitude(steps)
    level_sd = 0.05
    if q is None:  # no IMU: level, 0.1 rad std in roll and pitch
        q, level_sd = np.array([1.0, 0.0, 0.0, 0.0]), 0.1
    yaw = 0.0
    yaw_mag = None if mag is None else _mag_yaw(q, meas, mag)
    v = np.asarray(meas.gps_vel_ned)[np.asarray(meas.gps_vel_valid)]
    fast = v[np.linalg.norm(v[:, :2], axis=1) > 3.0] if v.size else v
    if yaw_mag is not None:
        yaw = yaw_mag
    elif len(fast):
        yaw = float(np.arctan2(fast[0, 1], fast[0, 0]))
    qy = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    w1, x1, y1, z1 = qy
    w2, x2, y2, z2 = q
    q = np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])  # yaw first (ZYX: q = q_yaw q_roll_pitch)
    has_gps = bool(np.any(np.asarray(meas.gps_valid)))
    yaw_sd = 0.1 if yaw_mag is not None else (0.6 if has_gps else 0.01)
    sd = np.array([level_sd, level_sd, yaw_sd])  # roll, pitch, yaw (rad)
    J = np.asarray(quat_tangent_jacobian(jnp.asarray(q)))
    P = np.array(b0.cov)
    P[3:7, :] = 0.0
    P[:, 3:7] = 0.0
    # body-side perturbation: the yaw std is about the body z axis (level flight at start)
    P[3:7, 3:7] = J @ np.diag(sd**2) @ J.T
    x = np.array(b0.mean)
    x[3:7] = q
    if not has_gps:
        P[0:3, :] = 0.0
        P[:, 0:3] = 0.0
        P[0:3, 0:3] = 1e-4 * np.eye(3)
    return Gaussian(jnp.asarray(x), jnp.asarray(P))


_CHUNK_CACHE: dict = {}


def slam_initial_belief(
    steps,
    meas_used: InsMeasurements,
    noise: InsNoise,
    config: SlamConfig,
    magnetometer: MagnetometerCalibration | None = None,
):
    """Initial robot belief: the INS's (attitude from the accelerometer and the magnetometer
    or GPS course when no attitude sensor is used), plus the FC attitude error block at its
    stationary variance when ``fc_attitude_error_state`` and the zero mount correction at
    ``mount_error_sigma_deg`` when ``mount_error_state``."""
    b0 = initial_ins_belief(meas_used, noise, baro_bias_from_fix=config.baro_bias_from_fix)
    if not config.use_attitude or not np.any(meas_used.attitude_valid):
        mag = magnetometer if config.use_mag else None
        b0 = _initial_without_attitude(b0, steps, meas_used, config, mag)
    extra = []  # zero-mean blocks after the INS's, in slam_layout's order
    if config.motion_model == "constant_velocity":
        extra.append(np.full(3, np.radians(config.cv_rate_sigma_dps) ** 2))
    if config.fc_attitude_error_state:
        extra.append(np.radians(np.asarray(config.fc_att_error_sigma_deg, np.float64)) ** 2)
    if config.mount_error_state:
        extra.append(np.full(3, np.radians(config.mount_error_sigma_deg) ** 2))
    if config.focal_error_state:
        extra.append(np.full(1, np.log1p(config.focal_error_sigma) ** 2))
        if config.k1_error_state:
            extra.append(np.full(1, config.k1_error_sigma**2))
    for var in extra:
        ra, k = b0.mean.shape[0], var.shape[0]
        x_e = jnp.concatenate([b0.mean, jnp.zeros(k)])
        P_e = jnp.zeros((ra + k, ra + k)).at[:ra, :ra].set(b0.cov)
        b0 = Gaussian(x_e, P_e.at[ra:, ra:].set(jnp.diag(jnp.asarray(var))))
    if config.ground_plane_state:
        # the plane initial_agl_m below the body at the first step
        ra = b0.mean.shape[0]
        g0 = b0.mean[2] + config.initial_agl_m
        x_e = jnp.concatenate([b0.mean, g0[None]])
        P_e = jnp.zeros((ra + 1, ra + 1)).at[:ra, :ra].set(b0.cov)
        b0 = Gaussian(x_e, ground_block_from_altitude(P_e, ra, config))
    if config.reentry == "map_frame":  # the stored map's common attitude error (consider)
        ra = b0.mean.shape[0]
        var = jnp.square(jnp.radians(jnp.asarray(config.map_att_sigma_deg, b0.mean.dtype)))
        P_e = jnp.zeros((ra + 3, ra + 3), b0.cov.dtype).at[:ra, :ra].set(b0.cov)
        b0 = Gaussian(jnp.concatenate([b0.mean, jnp.zeros(3, b0.mean.dtype)]),
                      P_e.at[ra:, ra:].set(jnp.diag(var)))
    return b0


def ground_block_from_altitude(P: Array, ig: int, config: SlamConfig) -> Array:
    """The initial covariance ``P`` (robot part) with the ground-plane row ``ig`` set as the
    plane ``initial_agl_m`` below the body: it shares the initial altitude's error (every
    later fix that moves the altitude moves the plane too), plus ``initial_agl_sigma_m``."""
    row = P[2].at[ig].set(P[2, 2] + config.initial_agl_sigma_m**2)
    return P.at[ig, :].set(row).at[:, ig].set(row)


def _compiled_chunk(config: SlamConfig, state, xs, noise, geo):
    """The compiled scan over one chunk, cached per configuration and input shapes."""

    def sig(tree):
        return tuple((a.shape, str(a.dtype)) for a in jax.tree.leaves(tree))

    key = (config, sig((state, xs, noise, geo)), jax.tree.structure((state, xs, noise, geo)))
    hit = key in _CHUNK_CACHE
    if not hit:

        def run_chunk(state, xs, noise, geo):
            return jax.lax.scan(lambda s, i: slam_step(config, noise, geo, s, i), state, xs)

        _CHUNK_CACHE[key] = jax.jit(run_chunk).lower(state, xs, noise, geo).compile()
    return _CHUNK_CACHE[key], hit


N_CORNERS = 200


def run_slam(
    steps,
    load_frames: Callable[[np.ndarray], np.ndarray],
    meas: InsMeasurements,
    calib: CameraCalibration,
    config: SlamConfig = SlamConfig(),
    progress: Callable[[int, int], None] | None = None,
    chunk: int = 64,
    return_state: bool = False,
    magnetometer: MagnetometerCalibration | None = None,
) -> SlamOutput:
    """Run the EKF-SLAM over a whole flight: chunks of ``chunk`` frames, each one jitted
    ``lax.scan`` carrying the state (one compilation per configuration and chunk length).

    Args:
        steps: :class:`jvslam.io.ReplaySteps`, built at the calibration's time offset.
        load_frames: frame indices (n,) -> (n, H, W, 3) uint8 RGB (e.g. ``lambda idx:
            np.stack([ds.images["camera"][int(i)] for i in idx])``).
        meas: :func:`jvslam.filters.prepare_ins_measurements` of the same steps.
        calib: :class:`CameraCalibration`; config: :class:`SlamConfig`.
        progress: called with ``(steps_done, steps_total)`` after each chunk.
        return_state: also return the final :class:`SlamState` (``(output, state)``).
        magnetometer: field and hard-iron offset
            (:func:`jvslam.calibration.calibrate_magnetometer`); fused as
            :func:`mag_in_use` says (``config.use_mag`` is switched off otherwise).

    Runs in float64 (the caller's x64 setting is restored afterwards).
    """
    from jvslam.io._replay import iter_replay_chunks

    S_total = len(steps)
    if S_total == 0:
        raise ValueError("run_slam: the replay has no steps")
    config = resolve_motion_model(config, steps)
    meas = with_mag_columns(meas)
    use_mag = mag_in_use(config, meas, magnetometer)
    if config.use_mag != use_mag:
        config = config.replace(use_mag=use_mag)
    if not use_mag:
        magnetometer = None
    meas_used = _robot_only_measurements(meas, config)
    t_start = time.perf_counter()
    frames_s = 0.0
    with jax.enable_x64(True), single_threaded_blas():
        noise = config.ins_noise()
        noise = jax.tree.map(
            lambda a: jnp.asarray(a, jnp.float64) if isinstance(a, jax.Array) else a, noise
        )
        b0 = slam_initial_belief(steps, meas_used, noise, config, magnetometer)
        geo = _Static(
            calib.camera(),
            jnp.asarray(calib.R_cam_from_body, jnp.float64),
            jnp.asarray(calib.p_cam_in_body, jnp.float64),
            mag_field_ned=None if magnetometer is None
            else jnp.asarray(magnetometer.field_ned_ut, jnp.float64),
            mag_hard_iron=None if magnetometer is None
            else jnp.asarray(magnetometer.hard_iron_ut, jnp.float64),
        )
        state = initial_slam_state(b0, config, (calib.height, calib.width))
        outs = []
        compile_s = 0.0
        step_ms = []
        done = 0
        meas_arr = jax.tree.map(np.asarray, meas_used)
        for ch in iter_replay_chunks(steps, chunk):
            sl = slice(ch.start, ch.start + ch.n_valid)
            m_chunk = InsMeasurements(*(_pad(np.asarray(a)[sl], chunk) for a in meas_arr))
            tf = time.perf_counter()
            fi = np.asarray(ch.steps.frame_index)[: ch.n_valid]
            frames = np.zeros((chunk, calib.height, calib.width, 3), np.uint8)
            got = np.asarray(load_frames(fi))
            if got.shape != (ch.n_valid, calib.height, calib.width, 3):
                raise ValueError(
                    f"load_frames returned {got.shape} for {ch.n_valid} frames; expected "
                    f"({ch.n_valid}, {calib.height}, {calib.width}, 3) uint8 RGB"
                )
            frames[: ch.n_valid] = got
            corners, cvalid = detect_corners(frames[: ch.n_valid], N_CORNERS)
            corners = _pad(corners, chunk)
            cvalid = _pad(cvalid, chunk) & (np.arange(chunk) < ch.n_valid)[:, None]
            frames_s += time.perf_counter() - tf
            xs = SlamStepInputs(
                ins_inputs(ch.steps, m_chunk, jnp.float64),
                jnp.asarray(frames),
                jnp.asarray(corners),
                jnp.asarray(cvalid),
            )
            if not outs:
                tc = time.perf_counter()
                compiled, _ = _compiled_chunk(config, state, xs, noise, geo)
                compile_s = time.perf_counter() - tc
            t0 = time.perf_counter()
            state, out = compiled(state, xs, noise, geo)
            out = jax.tree.map(np.asarray, out)
            dt = time.perf_counter() - t0
            step_ms.extend([1e3 * dt / chunk] * ch.n_valid)
            nv = ch.n_valid
            outs.append({k: v[:nv] for k, v in out.items()})
            done += ch.n_valid
            if progress is not None:
                progress(done, S_total)
        res = {k: np.concatenate([o[k] for o in outs], 0) for k in outs[0]}
        pm = state.pmap
        # the persistent map at the end includes the landmarks still in the EKF
        pm_xyz, pm_cov = np.array(pm.xyz), np.array(pm.cov)
        pm_id, pm_valid = np.array(pm.id), np.array(pm.valid)
        act = np.asarray(state.slots.active)
        if np.any(act):
            M = config.persistent_capacity
            extra_xyz = res["lm_xyz"][-1][act]
            layout = slam_layout(config)
            P = np.asarray(state.belief.cov)
            xx = np.asarray(state.belief.mean)
            lm_idx = np.asarray(layout.landmark_indices(jnp.arange(layout.n_landmarks)))[act]
            eu = np.asarray(state.slots.euclidean)[act]
            covs = []
            for k, li in enumerate(lm_idx):
                lm = jnp.asarray(xx[li])
                J = np.asarray(jax.jacfwd(_lm_euclidean_point)(lm, jnp.asarray(eu[k])))
                covs.append(J @ P[np.ix_(li, li)] @ J.T)
            idx_pm = np.asarray(state.slots.pm_index)[act]
            ptr = int(pm.ptr)
            for k in range(len(extra_xyz)):
                j = idx_pm[k]
                if j < 0:
                    j = ptr % M
                    ptr += 1
                pm_xyz[j], pm_cov[j] = extra_xyz[k], covs[k]
                pm_id[j], pm_valid[j] = np.asarray(state.slots.id)[act][k], True
    t = np.asarray(steps.t)
    timings = {
        "compile_s": compile_s,
        "step_ms": np.asarray(step_ms),
        "total_s": time.perf_counter() - t_start,
        "frames_s": frames_s,
    }
    result = SlamOutput(
        t=t,
        pm_xyz=pm_xyz,
        pm_cov=pm_cov,
        pm_id=pm_id,
        pm_valid=pm_valid,
        timings=timings,
        **res,
    )
    return (result, state) if return_state else result


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(a)
    if a.shape[0] >= n:
        return a[:n]
    pad = np.repeat(a[-1:], n - a.shape[0], axis=0) if a.shape[0] else np.zeros((n,) + a.shape[1:])
    if a.dtype == bool:
        pad = np.zeros_like(pad)
    return np.concatenate([a, pad.astype(a.dtype)], 0)


def describe_slam_status(out: SlamOutput) -> dict:
    """Counts of each status bit over a run: the step status and each sensor column."""
    res = {"step": {}}
    for m in Status:
        if m:
            res["step"][m.name.lower()] = int(np.sum((out.step_status & int(m)) != 0))
    for k, name in enumerate(SENSOR_NAMES):
        col = out.sensor_status[:, k]
        res[name] = {m.name.lower(): int(np.sum((col & int(m)) != 0)) for m in Status if m}
    return res

