"""Magnetometer calibration from a flight: the local Earth field in NED and the hard-iron offset.

A magnetometer on a UAV reads ``z = R_ned_from_body^T m_ned + b + e`` (body FRD): the Earth
field ``m_ned`` seen in the body frame plus a constant offset ``b`` of the airframe's own
magnetised parts (hard iron) and noise. Given an attitude reference ``R`` at the samples'
times (the flight controller's attitude, or an INS solution), the model is *linear* in the six
unknowns ``(m_ned, b)``, so a weighted least-squares solve gives both; a few rounds drop
samples whose residual is above ``clip`` robust standard deviations (motor-current spikes).

What makes the six separable is the attitude's variation: turns through all headings separate
the horizontal field (it rotates in the body frame) from ``b_x, b_y``; only bank and pitch
separate the vertical field from ``b_z`` (in level flight the sum ``m_down + b_z`` is all that
is observed, and all the filter needs). A zero-mean Gaussian prior on ``b`` (std
``hard_iron_prior_ut``) keeps the solve well posed either way. Soft iron (a scale / shear of
the field) is not modelled; it goes into the residual, which the filter's ``sigma_mag`` must
cover.

Pure numpy on arrays already in memory (a :class:`jvslam.io.Dataset`); no file I/O.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jvslam._quaternion_np import quat_to_rotmat_np
from jvslam.calibration._file import CalibrationError

__all__ = ["MagnetometerFit", "fit_magnetometer", "calibrate_magnetometer"]


@dataclasses.dataclass(frozen=True)
class MagnetometerFit:
    """Result of :func:`fit_magnetometer` (all fields uT unless named otherwise).

    Attributes:
        field_ned_ut: (3,) Earth field in NED; hard_iron_ut: (3,) offset in body FRD.
        field_ned_std_ut, hard_iron_std_ut: (3,) their standard deviations (from the normal
            equations scaled by the residual variance).
        residual_rms_ut: RMS of the residual over the samples kept.
        n_used, n_total: samples kept after the outlier rounds / given.
        heading_span_deg: the largest gap-free arc of headings the reference covered (360 for
            full circles); below ~120 deg the horizontal field and offset are poorly separated.
        tilt_std_deg: std of the reference's roll and pitch (bank in turns) that separates the
            vertical field from the offset's z part.
        source: where the attitude reference came from.
    """

    field_ned_ut: np.ndarray
    hard_iron_ut: np.ndarray
    field_ned_std_ut: np.ndarray
    hard_iron_std_ut: np.ndarray
    residual_rms_ut: float
    n_used: int
    n_total: int
    heading_span_deg: float
    tilt_std_deg: float
    source: str = "attitude reference"

    @property
    def strength_ut(self) -> float:
        return float(np.linalg.norm(self.field_ned_ut))

    @property
    def declination_deg(self) -> float:
        """Field direction east of true north (deg)."""
        return float(np.degrees(np.arctan2(self.field_ned_ut[1], self.field_ned_ut[0])))

    @property
    def inclination_deg(self) -> float:
        """Dip below the horizontal (deg, positive down)."""
        m = self.field_ned_ut
        return float(np.degrees(np.arctan2(m[2], np.hypot(m[0], m[1]))))

    def calibration(self):
        """The filter's :class:`jvslam.filters.MagnetometerCalibration`."""
        from jvslam.filters import MagnetometerCalibration

        return MagnetometerCalibration(
            np.asarray(self.field_ned_ut, float), np.asarray(self.hard_iron_ut, float)
        )

    def to_dict(self) -> dict:
        return {
            "field_ned_ut": [float(v) for v in self.field_ned_ut],
            "hard_iron_ut": [float(v) for v in self.hard_iron_ut],
            "field_ned_std_ut": [float(v) for v in self.field_ned_std_ut],
            "hard_iron_std_ut": [float(v) for v in self.hard_iron_std_ut],
            "strength_ut": self.strength_ut,
            "declination_deg": self.declination_deg,
            "inclination_deg": self.inclination_deg,
            "residual_rms_ut": float(self.residual_rms_ut),
            "n_used": int(self.n_used),
            "n_total": int(self.n_total),
            "heading_span_deg": float(self.heading_span_deg),
            "tilt_std_deg": float(self.tilt_std_deg),
            "source": self.source,
        }


def _heading_span_deg(R: np.ndarray) -> float:
    """The arc of headings covered (deg): 360 minus the largest empty gap between them."""
    yaw = np.sort(np.degrees(np.arctan2(R[:, 1, 0], R[:, 0, 0])) % 360.0)
    if yaw.size < 2:
        return 0.0
    gaps = np.diff(np.concatenate([yaw, yaw[:1] + 360.0]))
    return float(360.0 - gaps.max())


def fit_magnetometer(
    q_ned_from_body: np.ndarray,
    field_body_ut: np.ndarray,
    *,
    hard_iron_prior_ut: float = 20.0,
    clip: float = 4.0,
    rounds: int = 3,
    min_samples: int = 50,
    source: str = "attitude reference",
) -> MagnetometerFit:
    """Weighted linear least squares for ``(m_ned, b)`` in ``z = R^T m_ned + b`` (see the
    module docstring).

    Args:
        q_ned_from_body: (N, 4) attitude reference [w, x, y, z] at the samples' times.
        field_body_ut: (N, 3) magnetometer samples (uT, body FRD).
        hard_iron_prior_ut: std of the zero-mean prior on each offset component (uT).
        clip: samples whose residual norm exceeds ``clip`` robust stds (per axis, from the
            median absolute deviation) are dropped in the next round.
        rounds: solve / drop rounds.
        min_samples: fewer finite samples raise :class:`CalibrationError`.
    """
    q = np.asarray(q_ned_from_body, np.float64)
    z = np.asarray(field_body_ut, np.float64)
    if q.ndim != 2 or q.shape[1] != 4 or z.shape != (q.shape[0], 3):
        raise CalibrationError(
            f"fit_magnetometer: need (N, 4) attitudes and (N, 3) fields, got {q.shape} and "
            f"{z.shape}"
        )
    ok = np.all(np.isfinite(q), 1) & np.all(np.isfinite(z), 1)
    ok &= np.linalg.norm(q, axis=1) > 0.5
    n_total = int(q.shape[0])
    if int(ok.sum()) < min_samples:
        raise CalibrationError(
            f"fit_magnetometer: {int(ok.sum())} finite attitude / field pairs of {n_total}; "
            f"need at least {min_samples}"
        )
    q, z = q[ok], z[ok]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_rotmat_np(q)  # (N, 3, 3) ned_from_body
    n = q.shape[0]
    A = np.zeros((n, 3, 6))
    A[:, :, :3] = np.swapaxes(R, 1, 2)  # R^T m
    A[:, :, 3:] = np.eye(3)
    A = A.reshape(3 * n, 6)
    y = z.reshape(3 * n)
    use = np.ones(n, bool)
    sigma = 1.0
    theta = np.zeros(6)
    for _ in range(max(int(rounds), 1)):
        rows = np.repeat(use, 3)
        Au, yu = A[rows], y[rows]
        # prior on b in units of the current noise level: (sigma / sigma_b)^2 on the diagonal
        lam = np.zeros(6)
        lam[3:] = (sigma / float(hard_iron_prior_ut)) ** 2
        N = Au.T @ Au + np.diag(lam)
        theta = np.linalg.solve(N, Au.T @ yu)
        r = (y - A @ theta).reshape(n, 3)
        mad = np.median(np.abs(r[use] - np.median(r[use], 0)), 0)
        robust = np.maximum(1.4826 * mad, 1e-6)
        sigma = float(np.sqrt(np.mean(r[use] ** 2)))
        use_new = np.all(np.abs(r) <= clip * robust, 1)
        if use_new.sum() < min_samples:
            break
        use = use_new
    rows = np.repeat(use, 3)
    Au = A[rows]
    r = (y - A @ theta).reshape(n, 3)[use]
    sigma2 = float(np.mean(r**2))
    lam = np.zeros(6)
    lam[3:] = sigma2 / float(hard_iron_prior_ut) ** 2
    cov = sigma2 * np.linalg.inv(Au.T @ Au + np.diag(lam))
    std = np.sqrt(np.maximum(np.diagonal(cov), 0.0))
    Ru = R[use]
    roll = np.degrees(np.arctan2(Ru[:, 2, 1], Ru[:, 2, 2]))
    pitch = np.degrees(-np.arcsin(np.clip(Ru[:, 2, 0], -1.0, 1.0)))
    return MagnetometerFit(
        field_ned_ut=theta[:3],
        hard_iron_ut=theta[3:],
        field_ned_std_ut=std[:3],
        hard_iron_std_ut=std[3:],
        residual_rms_ut=float(np.sqrt(sigma2)),
        n_used=int(use.sum()),
        n_total=n_total,
        heading_span_deg=_heading_span_deg(Ru),
        tilt_std_deg=float(np.sqrt(0.5 * (np.var(roll) + np.var(pitch)))),
        source=source,
    )


def calibrate_magnetometer(
    ds,
    attitude: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    skip_s: float = 0.0,
    max_gap_s: float = 0.2,
    **kw,
) -> MagnetometerFit:
    """:func:`fit_magnetometer` on a flight's ``mag`` stream, with the attitude reference
    interpolated (slerp) to the magnetometer's sample times.

    Args:
        ds: :class:`jvslam.io.Dataset` with a ``mag`` stream (``field``, T, body FRD).
        attitude: ``(t_ns (K,), q_ned_from_body (K, 4))`` on the telemetry clock; None uses
            the flight controller's ``fc_attitude`` stream.
        skip_s: leave out the first seconds of the reference (e.g. an INS's yaw converging).
        max_gap_s: magnetometer samples farther than this from a reference sample are not
            used (dropouts in the reference).
        **kw: passed to :func:`fit_magnetometer`.

    Raises:
        CalibrationError: no ``mag`` stream, no attitude reference, too few samples.
    """
    from scipy.spatial.transform import Rotation, Slerp

    src = getattr(ds, "source", "dataset")
    mag = ds.streams.get("mag")
    if mag is None:
        raise CalibrationError(f"{src}: no 'mag' stream to calibrate")
    if attitude is None:
        fc = ds.streams.get("fc_attitude")
        if fc is None:
            raise CalibrationError(
                f"{src}: no flight-controller attitude ('fc_attitude') to calibrate the "
                "magnetometer against; pass an attitude reference (e.g. an INS solution)"
            )
        t_ref, q_ref = np.asarray(fc.t_ns, np.int64), np.asarray(fc["q_ned_from_body"], float)
        source = "flight-controller attitude"
    else:
        t_ref, q_ref = np.asarray(attitude[0], np.int64), np.asarray(attitude[1], float)
        source = kw.pop("source", "attitude reference")
    good = np.all(np.isfinite(q_ref), 1) & (np.linalg.norm(q_ref, axis=1) > 0.5)
    t_ref, q_ref = t_ref[good], q_ref[good]
    if skip_s > 0 and t_ref.size:
        keep = t_ref >= t_ref[0] + int(skip_s * 1e9)
        t_ref, q_ref = t_ref[keep], q_ref[keep]
    order = np.argsort(t_ref, kind="stable")
    t_ref, q_ref = t_ref[order], q_ref[order]
    t_ref, first = np.unique(t_ref, return_index=True)
    q_ref = q_ref[first]
    if t_ref.size < 2:
        raise CalibrationError(f"{src}: fewer than two attitude reference samples")
    t_mag = np.asarray(mag.t_ns, np.int64)
    field = 1e6 * np.asarray(mag["field"], np.float64)
    inside = (t_mag >= t_ref[0]) & (t_mag <= t_ref[-1])
    j = np.clip(np.searchsorted(t_ref, t_mag), 1, t_ref.size - 1)
    gap = np.minimum(np.abs(t_mag - t_ref[j - 1]), np.abs(t_ref[j] - t_mag)) * 1e-9
    inside &= gap <= max_gap_s
    if not np.any(inside):
        raise CalibrationError(f"{src}: no magnetometer sample inside the attitude reference")
    x = (t_ref - t_ref[0]) * 1e-9
    qn = q_ref / np.linalg.norm(q_ref, axis=1, keepdims=True)
    slerp = Slerp(x, Rotation.from_quat(qn[:, [1, 2, 3, 0]]))
    xyzw = slerp((t_mag[inside] - t_ref[0]) * 1e-9).as_quat()
    q_at = xyzw[:, [3, 0, 1, 2]]
    return fit_magnetometer(q_at, field[inside], source=source, **kw)
