"""Association, interpolation, alignment and trajectory error metrics (ATE / APE / RPE).

The definitions follow evo (github.com/MichaelGrupp/evo) so that the numbers are the same as
``evo_ape`` / ``evo_rpe`` on the same files (checked in ``tests/test_eval.py``):

* association: :func:`associate` is ``evo.core.sync.associate_trajectories`` (nearest stamp
  within ``max_diff``, starting from the trajectory with fewer poses; or interpolation);
* alignment: Umeyama (1991) least squares ``gt ~ s R est + t`` on the associated positions;
* APE: per pose ``E = est^-1 gt``; translation part ``|p_est - p_gt|`` (the ATE), rotation part
  ``|log(R_est^T R_gt)|``;
* RPE: ``E_ij = (gt_i^-1 gt_j)^-1 (est_i^-1 est_j)`` over pairs ``(i, j)`` chosen on the estimate.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from jvslam._quaternion_np import quat_multiply_np, quat_to_rotmat_np
from jvslam.eval._trajectory import EvalError, Trajectory

STAT_NAMES = ("rmse", "mean", "median", "std", "min", "max", "sse")

AlignMethod = Literal["none", "se3", "sim3", "scale", "origin"]
DeltaUnit = Literal["f", "m", "s"]


# ------------------------------------------------------------------------------- helpers
def _conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) of unit quaternions (..., 4), accurate near 0 and pi."""
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def error_stats(errors: np.ndarray) -> dict[str, float]:
    """evo's statistics of an error array: rmse, mean, median, std (population), min, max, sse."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        return {k: float("nan") for k in STAT_NAMES}
    sq = np.square(e)
    return {
        "rmse": float(np.sqrt(np.mean(sq))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "std": float(np.std(e)),
        "min": float(np.min(e)),
        "max": float(np.max(e)),
        "sse": float(np.sum(sq)),
    }


@dataclasses.dataclass(frozen=True)
class ErrorSeries:
    """One error value per pose (APE) or per pose pair (RPE).

    Attributes:
        t: (M,) time stamps (s) of the poses (RPE: of the second pose of each pair, like evo).
        values: (M,) errors in ``unit``.
        unit: ``'m'`` or ``'deg'``.
    """

    t: np.ndarray
    values: np.ndarray
    unit: str

    @property
    def stats(self) -> dict[str, float]:
        """:func:`error_stats` of ``values``."""
        return error_stats(self.values)


# ------------------------------------------------------------------------------- association
def match_timestamps(
    stamps_1: np.ndarray, stamps_2: np.ndarray, max_diff: float = 0.01, offset_2: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(i1, i2)`` pairing each stamp of ``stamps_1`` with the nearest of
    ``stamps_2 + offset_2`` when that is within ``max_diff`` (s); stamps without a partner are
    dropped. Equal to ``evo.core.sync.matching_time_indices`` (ties go to the earlier stamp;
    one stamp of ``stamps_2`` may serve several of ``stamps_1``)."""
    s1 = np.asarray(stamps_1, dtype=np.float64)
    s2 = np.array(stamps_2, dtype=np.float64) + offset_2
    if s1.size == 0 or s2.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if not np.all(np.diff(s2) >= 0):  # unsorted: nearest by brute force, first minimum
        i1, i2 = [], []
        for k, s in enumerate(s1):
            d = np.abs(s2 - s)
            j = int(np.argmin(d))
            if d[j] <= max_diff:
                i1.append(k)
                i2.append(j)
        return np.asarray(i1, np.int64), np.asarray(i2, np.int64)
    inside = (s1 >= s2[0] - max_diff) & (s1 <= s2[-1] + max_diff)
    idx = np.minimum(np.searchsorted(s2, s1, side="right"), s2.size - 1)
    diff_ub = s2[idx] - s1
    diff_lb = np.where(idx > 0, s1 - s2[np.maximum(idx - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = inside & (take_ub | take_lb)
    best = np.where(take_ub, idx, idx - 1)
    return np.flatnonzero(ok).astype(np.int64), best[ok].astype(np.int64)


def associate(
    est: Trajectory,
    gt: Trajectory,
    max_diff: float = 0.01,
    offset: float = 0.0,
    method: Literal["nearest", "interpolate"] = "nearest",
) -> tuple[Trajectory, Trajectory]:
    """Pair the poses of ``est`` and ``gt`` by time stamp (``evo.core.sync.
    associate_trajectories(gt, est, max_diff=..., offset_2=offset)``).

    Args:
        est, gt: trajectories (time stamps in s).
        max_diff: largest accepted stamp difference (s), default 0.01 as evo.
        offset: added to the estimate's stamps for the matching only (s).
        method: ``'nearest'`` keeps the nearest poses; ``'interpolate'`` matches as 'nearest'
            and then interpolates the denser trajectory at the sparser one's stamps
            (:func:`interpolate`).

    Returns:
        ``(est_matched, gt_matched)`` of equal length; each keeps its own stamps.

    Raises:
        EvalError: when no stamps match.
    """
    if method not in ("nearest", "interpolate"):
        raise EvalError(f"unknown association method {method!r} (nearest or interpolate)")
    # evo: traj_1 = reference, traj_2 = estimate; start from the one with fewer poses.
    second_longer = len(est) > len(gt)
    short, long_ = (gt, est) if second_longer else (est, gt)
    off = offset if second_longer else -offset
    i_s, i_l = match_timestamps(short.t, long_.t, max_diff, off)
    if i_s.size == 0:
        raise EvalError(
            f"no matching time stamps between {est.name or 'estimate'} "
            f"({_span(est)}) and {gt.name or 'ground truth'} ({_span(gt)}) with max_diff "
            f"{max_diff:g} s and offset {offset:g} s"
        )
    short_m = short.subset(i_s)
    if method == "interpolate":
        long_m = interpolate(long_, short_m.t - off)
    else:
        long_m = long_.subset(i_l)
    return (long_m, short_m) if second_longer else (short_m, long_m)


def _span(tr: Trajectory) -> str:
    if len(tr) == 0:
        return "no poses"
    return f"{len(tr)} poses, t {tr.t.min():.3f}..{tr.t.max():.3f} s"


# ------------------------------------------------------------------------------- interpolation
def slerp(q0: np.ndarray, q1: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (..., 4) at ``frac`` (...,),
    the short way round (``q1`` is flipped when ``q0 . q1 < 0``); unit results."""
    q0 = np.asarray(q0, np.float64)
    q1 = np.asarray(q1, np.float64)
    f = np.asarray(frac, np.float64)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0.0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    small = theta < 1e-8
    st = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - f, np.sin((1.0 - f) * theta) / st)
    w1 = np.where(small, f, np.sin(f * theta) / st)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate(traj: Trajectory, t: np.ndarray, extrapolate: bool = False) -> Trajectory:
    """The pose of ``traj`` at times ``t`` (s): linear in position, slerp in attitude between
    the two neighbouring poses (``traj`` must be sorted by time, >= 2 poses).

    Outside the time range the first / last pose is held (``extrapolate=False``, as evo's
    ``PoseTrajectory3D.interpolate``) or the first / last segment is extended. Repeated stamps
    take the earlier pose.
    """
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    n = len(traj)
    if n < 2:
        raise EvalError(f"{traj.name or 'trajectory'}: need >= 2 poses to interpolate, got {n}")
    if not np.all(np.diff(traj.t) >= 0):
        raise EvalError(f"{traj.name or 'trajectory'}: time stamps must be sorted to interpolate")
    idx = np.clip(np.searchsorted(traj.t, t, side="left"), 1, n - 1)
    t0, t1 = traj.t[idx - 1], traj.t[idx]
    dt = t1 - t0
    frac = np.where(dt > 0.0, (t - t0) / np.where(dt > 0.0, dt, 1.0), 0.0)
    if not extrapolate:
        frac = np.clip(frac, 0.0, 1.0)
    p = traj.p[idx - 1] + frac[:, None] * (traj.p[idx] - traj.p[idx - 1])
    q = slerp(traj.q[idx - 1], traj.q[idx], frac)
    return Trajectory(t, p, q, traj.name)


# ------------------------------------------------------------------------------- alignment
@dataclasses.dataclass(frozen=True)
class Sim3:
    """``x -> s R x + t`` (rotation (3, 3), translation (3,) m, scale s); applied to a
    trajectory it maps poses ``world_est_from_body`` to ``world_gt_from_body``."""

    R: np.ndarray
    t: np.ndarray
    s: float = 1.0

    @staticmethod
    def identity() -> Sim3:
        return Sim3(np.eye(3), np.zeros(3), 1.0)

    def apply(self, traj: Trajectory) -> Trajectory:
        """The trajectory with positions ``s R p + t`` and attitudes ``R R_i``."""
        from jvslam._quaternion_np import quat_from_rotmat_np

        q_a = quat_from_rotmat_np(self.R)
        p = self.s * traj.p @ self.R.T + self.t
        return Trajectory(traj.t, p, quat_multiply_np(q_a[None], traj.q), traj.name)

    def as_dict(self) -> dict:
        return {"rotation": self.R.tolist(), "translation_m": self.t.tolist(), "scale": self.s}


def align_umeyama(
    x: np.ndarray, y: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity ``y ~ s R x + t`` between matched points x, y (N, 3)
    (Umeyama, IEEE PAMI 1991, eqs. 34-43; ``s = 1`` unless ``with_scale``).

    Returns ``(R (3, 3), t (3,), s)``. Raises :class:`EvalError` for degenerate input
    (fewer than 3 points, or all on a line: the rotation is not determined).
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise EvalError(f"align_umeyama: need two (N, 3) arrays, got {x.shape} and {y.shape}")
    n = x.shape[0]
    if n < 3:
        raise EvalError(f"alignment needs at least 3 matched poses, got {n}")
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    sigma_x = np.sum(xc * xc) / n
    cov = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov)
    if not d[0] > 0.0 or d[1] <= 1e-12 * d[0]:  # evo: absolute eps; relative is scale-free
        raise EvalError(
            "degenerate alignment: the matched positions lie on a line or a point "
            "(the rotation is not determined)"
        )
    S = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        S[2, 2] = -1.0
    R = u @ S @ vt
    if with_scale:
        if sigma_x <= 0.0:
            raise EvalError("degenerate alignment: the estimate does not move (zero spread)")
        s = float(np.sum(d * np.diag(S)) / sigma_x)
    else:
        s = 1.0
    t = my - s * R @ mx
    return R, t, s


def align(
    est: Trajectory, gt: Trajectory, method: AlignMethod = "se3", n: int = -1
) -> tuple[Trajectory, Sim3]:
    """Align an associated estimate to the ground truth.

    Args:
        est, gt: associated trajectories (same length, pose i of one matches pose i of the other).
        method: ``'none'``; ``'se3'`` rigid Umeyama; ``'sim3'`` Umeyama with scale; ``'scale'``
            scale only (evo's ``--correct_scale`` without ``--align``); ``'origin'`` the first
            estimated pose onto the first ground-truth pose (evo's ``--align_origin``).
        n: use only the first ``n`` pose pairs for the fit (-1: all), as evo's ``--n_to_align``.

    Returns:
        ``(aligned estimate, transform)``.
    """
    _check_same_length(est, gt)
    if method == "none":
        return est, Sim3.identity()
    if method == "origin":
        R0_gt, R0_est = quat_to_rotmat_np(gt.q[0]), quat_to_rotmat_np(est.q[0])
        R = R0_gt @ R0_est.T
        tr = Sim3(R, gt.p[0] - R @ est.p[0], 1.0)
        return tr.apply(est), tr
    if method not in ("se3", "sim3", "scale"):
        raise EvalError(f"unknown alignment {method!r} (none, se3, sim3, scale or origin)")
    sl = slice(None) if n == -1 else slice(0, n)
    R, t, s = align_umeyama(est.p[sl], gt.p[sl], with_scale=method != "se3")
    tr = Sim3(np.eye(3), np.zeros(3), s) if method == "scale" else Sim3(R, t, s)
    return tr.apply(est), tr


_align = align  # `compare` / `evaluate` take an argument named `align`


def _check_same_length(est: Trajectory, gt: Trajectory) -> None:
    if len(est) != len(gt):
        raise EvalError(
            f"trajectories are not associated: {len(est)} estimated vs {len(gt)} ground-truth "
            "poses (use jvslam.eval.associate first)"
        )
    if len(est) == 0:
        raise EvalError("empty trajectories")


# ------------------------------------------------------------------------------- APE
def ate(est: Trajectory, gt: Trajectory) -> ErrorSeries:
    """Absolute trajectory error: ``|p_est - p_gt|`` (m) per associated pose (evo APE,
    translation part). Align first for an ATE in the usual sense."""
    _check_same_length(est, gt)
    return ErrorSeries(gt.t, np.linalg.norm(est.p - gt.p, axis=1), "m")


def ape_rotation(est: Trajectory, gt: Trajectory) -> ErrorSeries:
    """Absolute rotation error: angle of ``q_est^-1 q_gt`` (deg) per associated pose (evo APE,
    ``rotation_angle_deg``)."""
    _check_same_length(est, gt)
    q_err = quat_multiply_np(_conj(est.q), gt.q)
    return ErrorSeries(gt.t, np.degrees(quat_angle(q_err)), "deg")


# ------------------------------------------------------------------------------- RPE
def _pairs_accumulated(inc: np.ndarray, delta: float, tol: float, all_pairs: bool) -> np.ndarray:
    """Pairs over an accumulated quantity (path length or time) with increments inc (N-1,),
    as ``evo.core.filters.filter_pairs_by_path``."""
    n = inc.size + 1
    if not all_pairs:
        ids = [0]
        acc = 0.0
        for i in range(1, n):
            acc += float(inc[i - 1])
            if acc >= delta:
                ids.append(i)
                acc = 0.0
        return np.asarray(list(zip(ids[:-1], ids[1:], strict=True)), np.int64).reshape(-1, 2)
    D = np.concatenate(([0.0], np.cumsum(inc)))
    out = []
    # evo: for each i the j > i minimising |(D[j] - D[i]) - delta| (first minimum), kept when
    # within tol. D is non-decreasing, so the minimum is next to the insertion point of
    # D[i] + delta; plateaus resolve to their first index.
    k0 = np.searchsorted(D, D[:-1] + delta, side="left")
    for i in range(n - 1):
        cand = np.arange(k0[i] - 2, k0[i] + 2)
        cand = cand[(cand > i) & (cand < n)]
        if cand.size == 0:
            cand = np.array([n - 1])
        cand = np.maximum(np.searchsorted(D, D[cand], side="left"), i + 1)
        err = np.abs((D[cand] - D[i]) - delta)
        j = int(cand[np.lexsort((cand, err))[0]])
        if abs((D[j] - D[i]) - delta) <= tol:
            out.append((i, j))
    return np.asarray(out, np.int64).reshape(-1, 2)


def rpe_pairs(
    traj: Trajectory,
    delta: float = 1,
    unit: DeltaUnit = "f",
    all_pairs: bool = False,
    rel_tol: float = 0.1,
) -> np.ndarray:
    """Index pairs (M, 2) ``(i, j)`` of poses ``delta`` apart on ``traj``.

    ``unit``: ``'f'`` frames (j = i + delta), ``'m'`` travelled path length (m), ``'s'`` elapsed
    time (s). Consecutive mode (default) chains non-overlapping pairs, each ending where the
    accumulated quantity first reaches ``delta``; ``all_pairs`` starts a pair at every pose and
    keeps it when the closest match is within ``rel_tol * delta``. Frames and metres are
    ``evo.core.metrics.id_pairs_from_delta``; seconds use the metre rule on time.
    """
    n = len(traj)
    if delta <= 0:
        raise EvalError(f"RPE delta must be positive, got {delta:g}")
    if unit == "f":
        if float(delta) != int(delta):
            raise EvalError(f"RPE delta in frames must be an integer, got {delta:g}")
        d = int(delta)
        i = np.arange(0, n - d) if all_pairs else np.arange(0, n, d)[:-1]
        i = i[i + d < n]
        pairs = np.stack([i, i + d], axis=1).astype(np.int64)
    elif unit == "m":
        inc = np.linalg.norm(np.diff(traj.p, axis=0), axis=1)
        pairs = _pairs_accumulated(inc, float(delta), float(delta) * rel_tol, all_pairs)
    elif unit == "s":
        pairs = _pairs_accumulated(np.diff(traj.t), float(delta), float(delta) * rel_tol, all_pairs)
    else:
        raise EvalError(f"unknown RPE delta unit {unit!r} (f, m or s)")
    if pairs.shape[0] == 0:
        raise EvalError(
            f"RPE delta {delta:g} ({unit}) gives no pose pairs on {n} poses "
            f"(path {traj.path_length:.3f} m, {traj.duration:.3f} s): use a smaller delta"
        )
    return pairs


@dataclasses.dataclass(frozen=True)
class RpeResult:
    """Relative pose error over pose pairs.

    Attributes:
        pairs: (M, 2) indices ``(i, j)`` into the associated trajectories.
        trans: translation part ``|t(E_ij)|`` (m).
        rot: rotation angle ``|log R(E_ij)|`` (deg).
        delta, unit: the window (``'f'`` frames, ``'m'`` metres, ``'s'`` seconds).
    """

    pairs: np.ndarray
    trans: ErrorSeries
    rot: ErrorSeries
    delta: float
    unit: str


def rpe(
    est: Trajectory,
    gt: Trajectory,
    delta: float = 1,
    unit: DeltaUnit = "f",
    all_pairs: bool = False,
    rel_tol: float = 0.1,
    pairs_from_gt: bool = False,
) -> RpeResult:
    """Relative pose error (evo ``rpe``): for pairs ``(i, j)`` ``delta`` apart (chosen on the
    estimate, or on the ground truth with ``pairs_from_gt``),
    ``E_ij = (gt_i^-1 gt_j)^-1 (est_i^-1 est_j)``; reports ``|t(E)|`` (m) and the angle of
    ``R(E)`` (deg). See :func:`rpe_pairs` for the window rules."""
    _check_same_length(est, gt)
    pairs = rpe_pairs(gt if pairs_from_gt else est, delta, unit, all_pairs, rel_tol)
    i, j = pairs[:, 0], pairs[:, 1]

    def rel(tr: Trajectory) -> tuple[np.ndarray, np.ndarray]:
        Ri = quat_to_rotmat_np(tr.q[i])
        dp = np.einsum("nki,nk->ni", Ri, tr.p[j] - tr.p[i])  # R_i^T (p_j - p_i)
        return quat_multiply_np(_conj(tr.q[i]), tr.q[j]), dp

    qg, tg = rel(gt)
    qe, te = rel(est)
    Rg = quat_to_rotmat_np(qg)
    t_err = np.einsum("nki,nk->ni", Rg, te - tg)  # R_g^T (t_e - t_g)
    q_err = quat_multiply_np(_conj(qg), qe)
    t = est.t[j]
    return RpeResult(
        pairs,
        ErrorSeries(t, np.linalg.norm(t_err, axis=1), "m"),
        ErrorSeries(t, np.degrees(quat_angle(q_err)), "deg"),
        float(delta),
        unit,
    )


# ------------------------------------------------------------------------------- attitude
def quat_to_euler_zyx(q: np.ndarray) -> np.ndarray:
    """(..., 4) ``q_world_from_body`` -> (..., 3) roll, pitch, yaw (rad), intrinsic Z-Y-X
    (``R = Rz(yaw) Ry(pitch) Rx(roll)``, docs/conventions.md); pitch clipped at +-90 deg."""
    w, x, y, z = np.moveaxis(np.asarray(q, np.float64), -1, 0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Angles (deg) wrapped to (-180, 180]."""
    return 180.0 - np.mod(180.0 - np.asarray(a, np.float64), 360.0)


@dataclasses.dataclass(frozen=True)
class AttitudeError:
    """Attitude error time series of associated trajectories.

    Attributes:
        t: (N,) time stamps of the ground truth (s).
        angle_deg: (N,) angle of ``q_est^-1 q_gt`` (deg, in [0, 180]).
        rpy_deg: (N, 3) roll, pitch, yaw of the estimate minus those of the ground truth
            (Z-Y-X Euler angles, each difference wrapped to (-180, 180] deg). Near pitch +-90 deg
            roll and yaw are not separable and their differences are meaningless.
    """

    t: np.ndarray
    angle_deg: np.ndarray
    rpy_deg: np.ndarray

    @property
    def stats(self) -> dict[str, dict[str, float]]:
        """:func:`error_stats` of the angle and of ``|roll|``, ``|pitch|``, ``|yaw|`` errors."""
        out = {"angle": error_stats(self.angle_deg)}
        for k, name in enumerate(("roll", "pitch", "yaw")):
            out[name] = error_stats(np.abs(self.rpy_deg[:, k]))
        return out


def attitude_error(est: Trajectory, gt: Trajectory) -> AttitudeError:
    """Attitude error of an associated estimate: total angle and per-axis roll / pitch / yaw."""
    _check_same_length(est, gt)
    ang = ape_rotation(est, gt).values
    d = np.degrees(quat_to_euler_zyx(est.q) - quat_to_euler_zyx(gt.q))
    return AttitudeError(gt.t, ang, wrap_deg(d))


# ------------------------------------------------------------------------------- pipeline
@dataclasses.dataclass(frozen=True)
class Comparison:
    """Everything :func:`compare` computed: associated and aligned trajectories and errors."""

    est: Trajectory  # associated, aligned estimate
    gt: Trajectory  # associated ground truth
    est_raw: Trajectory
    gt_raw: Trajectory
    transform: Sim3
    align: str
    ate: ErrorSeries
    ape_rot: ErrorSeries
    rpe: RpeResult | None
    attitude: AttitudeError
    max_diff: float
    offset: float

    def summary(self) -> dict:
        """A JSON-ready summary (floats, lists, strings)."""
        out = {
            "estimate": self.est_raw.name,
            "ground_truth": self.gt_raw.name,
            "poses": {"estimate": len(self.est_raw), "ground_truth": len(self.gt_raw)},
            "matches": len(self.gt),
            "max_diff_s": self.max_diff,
            "offset_s": self.offset,
            "duration_s": self.gt.duration,
            "gt_path_length_m": self.gt.path_length,
            "align": {"method": self.align, **self.transform.as_dict()},
            "ate_m": self.ate.stats,
            "ape_rot_deg": self.ape_rot.stats,
            "attitude_deg": self.attitude.stats,
            "rpe": None,
        }
        if self.rpe is not None:
            out["rpe"] = {
                "delta": self.rpe.delta,
                "unit": self.rpe.unit,
                "pairs": int(self.rpe.pairs.shape[0]),
                "trans_m": self.rpe.trans.stats,
                "rot_deg": self.rpe.rot.stats,
            }
        return out


def compare(
    est: Trajectory,
    gt: Trajectory,
    align: AlignMethod = "se3",
    max_diff: float = 0.01,
    offset: float = 0.0,
    rpe_delta: float | None = 1,
    rpe_unit: DeltaUnit = "f",
    all_pairs: bool = False,
    sync: Literal["nearest", "interpolate"] = "nearest",
    n_align: int = -1,
) -> Comparison:
    """Associate, align and score ``est`` against ``gt`` (see :func:`evaluate`)."""
    est_m, gt_m = associate(est, gt, max_diff, offset, sync)
    if len(gt_m) < 2:
        raise EvalError(
            f"too few matched poses ({len(gt_m)}) between {est.name or 'estimate'} and "
            f"{gt.name or 'ground truth'} (max_diff {max_diff:g} s)"
        )
    est_a, tr = _align(est_m, gt_m, align, n_align)
    rpe_res = None
    if rpe_delta is not None:
        rpe_res = rpe(est_a, gt_m, rpe_delta, rpe_unit, all_pairs)
    return Comparison(
        est=est_a,
        gt=gt_m,
        est_raw=est,
        gt_raw=gt,
        transform=tr,
        align=align,
        ate=ate(est_a, gt_m),
        ape_rot=ape_rotation(est_a, gt_m),
        rpe=rpe_res,
        attitude=attitude_error(est_a, gt_m),
        max_diff=max_diff,
        offset=offset,
    )


def evaluate(
    est: Trajectory,
    gt: Trajectory,
    align: AlignMethod = "se3",
    max_diff: float = 0.01,
    offset: float = 0.0,
    rpe_delta: float | None = 1,
    rpe_unit: DeltaUnit = "f",
    all_pairs: bool = False,
    sync: Literal["nearest", "interpolate"] = "nearest",
    n_align: int = -1,
) -> dict:
    """Score an estimated trajectory against ground truth, as ``evo_ape`` / ``evo_rpe``.

    Associates by time stamp (:func:`associate`), aligns (:func:`align`: ``'se3'`` default,
    ``'sim3'``, ``'scale'``, ``'origin'`` or ``'none'``), then computes the ATE (m), the APE
    rotation angle (deg), the attitude error (deg; total and roll / pitch / yaw) and the RPE
    (translation m, rotation deg) over ``rpe_delta`` in ``rpe_unit`` (``'f'`` frames, ``'m'``
    metres, ``'s'`` seconds; ``None`` skips it).

    Returns:
        A JSON-ready dict: ``matches``, ``align`` (method, rotation, translation_m, scale),
        ``ate_m``, ``ape_rot_deg``, ``attitude_deg``, ``rpe`` (``trans_m``, ``rot_deg``), each
        a dict of rmse / mean / median / std / min / max / sse; see :meth:`Comparison.summary`.

    Raises:
        EvalError: no matching stamps, fewer than 2 matches, degenerate alignment, an RPE delta
            that yields no pairs.
    """
    return compare(
        est, gt, align, max_diff, offset, rpe_delta, rpe_unit, all_pairs, sync, n_align
    ).summary()
