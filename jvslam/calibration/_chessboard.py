"""Intrinsics and distortion from chessboard images, solved with optimistix.

Corners come from OpenCV (``findChessboardCorners`` + ``cornerSubPix``, as OpenCV's own
calibration sample does). The initial intrinsics come from ``cv2.initCameraMatrix2D``
(Zhang's homography closed form) and the initial board poses from ``cv2.solvePnP``; then one
Levenberg-Marquardt problem (optimistix) refines fx, fy, cx, cy, the lens model's
coefficients and every board pose (rotation vector + translation) on the pixel reprojection
error, through ``jvslam.models.Camera.project``. Standard deviations are
``sqrt(diag(sigma^2 (J^T J)^-1))`` with ``sigma^2 = RSS / (2 N - p)`` (what OpenCV reports as
``stdDeviationsIntrinsics``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._file import Calibration, CalibrationError

_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


@dataclass
class BoardObservations:
    """Detected chessboard corners: ``names`` (M,), ``corners`` (M, N, 2) px,
    ``object_points`` (N, 3) m (z = 0), image ``size`` (W, H), ``rejected`` [(name, why)]."""

    names: list[str]
    corners: np.ndarray
    object_points: np.ndarray
    size: tuple[int, int]
    rejected: list[tuple[str, str]] = field(default_factory=list)


def board_points(board: tuple[int, int], square_m: float) -> np.ndarray:
    """(cols * rows, 3) inner-corner coordinates in the board frame (m), OpenCV order."""
    cols, rows = board
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2).astype(np.float64)
    return np.concatenate([g * square_m, np.zeros((g.shape[0], 1))], axis=1)


def find_board_corners(
    image_dir: str | Path, board: tuple[int, int] = (9, 6), square_m: float = 0.025,
    progress=None,  # noqa: ANN001
) -> BoardObservations:  # fmt: skip
    """OpenCV chessboard corners (sub-pixel) of every image in ``image_dir``."""
    import cv2

    d = Path(image_dir)
    if not d.is_dir():
        raise CalibrationError(f"image directory not found: {d}")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in _EXT)
    if not files:
        raise CalibrationError(f"{d}: no images ({', '.join(_EXT)})")
    names, corners, rejected = [], [], []
    size = None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    for k, f in enumerate(files):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            rejected.append((f.name, "unreadable"))
            continue
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif size != (img.shape[1], img.shape[0]):
            rejected.append((f.name, f"size {img.shape[1]}x{img.shape[0]} != {size[0]}x{size[1]}"))
            continue
        ok, c = cv2.findChessboardCorners(img, board)
        if not ok:
            rejected.append((f.name, "board not found"))
        else:
            c = cv2.cornerSubPix(img, c, (11, 11), (-1, -1), crit)
            names.append(f.name)
            corners.append(c.reshape(-1, 2).astype(np.float64))
        if progress is not None:
            progress("corners", k + 1, len(files))
    if not names:
        raise CalibrationError(
            f"{d}: the {board[0]}x{board[1]} chessboard was found in none of {len(files)} "
            "images (check --board: inner corners, columns x rows)"
        )
    return BoardObservations(
        names, np.stack(corners), board_points(board, square_m), size, rejected
    )


@dataclass
class CameraCalibrationResult:
    """Result of :func:`calibrate_camera` (pixels, metres, radians)."""

    width: int
    height: int
    model: str
    K: np.ndarray
    distortion: np.ndarray
    std: dict[str, Any]
    rms_px: float
    per_image_rms_px: dict[str, float]
    used: list[str]
    rejected: list[tuple[str, str]]
    camera: Any
    rvecs: np.ndarray
    tvecs: np.ndarray
    solver: dict[str, Any]
    timings_s: dict[str, float]
    conversion: dict[str, Any] | None = None
    correction: np.ndarray | None = None

    fx = property(lambda self: float(self.K[0, 0]))
    fy = property(lambda self: float(self.K[1, 1]))
    cx = property(lambda self: float(self.K[0, 2]))
    cy = property(lambda self: float(self.K[1, 2]))

    def to_calibration(self, camera_name: str = "camera") -> Calibration:
        std = {k: self.std[k] for k in ("fx", "fy", "cx", "cy")}
        std["distortion"] = np.asarray(self.std["distortion"])
        return Calibration(
            self.width, self.height, self.K, self.model, self.distortion, self.correction,
            std=std, camera_name=camera_name,
            info={"rms_px": self.rms_px, "n_images": len(self.used),
                  "method": "jvslam calibrate camera (chessboard, optimistix LM)"},
        )  # fmt: skip

    def summary(self) -> dict[str, Any]:
        s = {
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "fx_std": self.std["fx"], "fy_std": self.std["fy"],
            "cx_std": self.std["cx"], "cy_std": self.std["cy"],
            "distortion_model": self.model, "distortion": self.distortion.tolist(),
            "distortion_std": np.asarray(self.std["distortion"]).tolist(),
            "rms_px": self.rms_px, "per_image_rms_px": self.per_image_rms_px,
            "used": self.used, "rejected": [{"image": a, "why": b} for a, b in self.rejected],
            "solver": self.solver, "timings_s": self.timings_s,
        }  # fmt: skip
        if self.correction is not None:
            s["correction"] = self.correction.tolist()
        if self.conversion is not None:
            s["radtan_to_radial"] = self.conversion
        return s


def _make_camera(model: str, intr, coeffs):  # noqa: ANN001, ANN202
    from ..models import Camera, Equidistant, RadialPolynomial, RadTan

    if model == "radtan":
        return Camera(intr, RadTan(coeffs))
    if model == "fisheye":
        return Camera(intr, Equidistant(coeffs))
    return Camera(intr, RadialPolynomial(coeffs))


_SOLVE: dict = {}


def _solver(model: str, n_dist: int, width: int, height: int):  # noqa: ANN202
    key = (model, n_dist, width, height)
    if key in _SOLVE:
        return _SOLVE[key]
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    from ..models import Pinhole, so3_exp

    def residuals(theta, args):  # noqa: ANN001, ANN202
        obj, uv, mask, f0 = args
        fx, fy = f0 * (1.0 + theta[0]), f0 * (1.0 + theta[1])
        cx, cy = theta[2] * f0, theta[3] * f0
        cam = _make_camera(model, Pinhole(fx, fy, cx, cy, width, height), theta[4 : 4 + n_dist])
        poses = theta[4 + n_dist :].reshape(-1, 6)

        def one(pose, uv_i, m_i):  # noqa: ANN001, ANN202
            p = obj @ so3_exp(pose[:3]).T + pose[3:]
            pred, _ = cam.project(p, check_image=False)
            return (pred - uv_i) * m_i[:, None]

        return jax.vmap(one)(poses, uv, mask).reshape(-1)

    @eqx.filter_jit
    def solve(theta0, args):  # noqa: ANN001, ANN202
        sol = optx.least_squares(
            residuals, optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12), theta0, args=args,
            max_steps=300, throw=False,
        )  # fmt: skip
        J = jax.jacfwd(residuals)(sol.value, args)
        return sol, residuals(sol.value, args), J

    _SOLVE[key] = (solve, residuals)
    del jnp
    return _SOLVE[key]


def calibrate_camera(
    image_dir: str | Path | None = None,
    *,
    board: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    model: str = "radtan",
    radial_terms: int = 3,
    correction_order: int | None = None,
    observations: BoardObservations | None = None,
    reject_factor: float = 5.0,
    reject_min_px: float = 3.0,
    progress=None,  # noqa: ANN001
) -> CameraCalibrationResult:
    """Chessboard calibration of intrinsics, distortion and board poses (optimistix LM).

    Args:
        image_dir: directory of images (or pass ``observations`` from
            :func:`find_board_corners`).
        board: inner corners (columns, rows); square_m: square size (m).
        model: "radtan" (OpenCV k1 k2 p1 p2 k3), "radial" (RT-SLAM, ``radial_terms``
            coefficients) or "fisheye" (OpenCV fisheye k1..k4).
        correction_order: radial model: also fit the RT-SLAM correction polynomial.
        reject_factor, reject_min_px: an image whose RMS exceeds both ``reject_factor`` x the
            median image RMS and ``reject_min_px`` is rejected and the problem solved again.

    Raises ``CalibrationError`` when the board is never found, fewer than 3 views remain, or
    the solver fails.
    """
    import cv2
    import jax
    import optimistix as optx

    t0 = time.perf_counter()
    if model not in ("radtan", "radial", "fisheye"):
        raise CalibrationError(f"unknown model {model!r} (radtan, radial, fisheye)")
    obs = observations or find_board_corners(image_dir, board, square_m, progress)
    t_corners = time.perf_counter() - t0
    names = list(obs.names)
    corners = obs.corners.copy()
    rejected = list(obs.rejected)
    W, H = obs.size
    n_dist = {"radtan": 5, "fisheye": 4, "radial": int(radial_terms)}[model]
    obj = obs.object_points
    while True:
        if len(names) < 3:
            raise CalibrationError(f"only {len(names)} usable chessboard views; need >= 3")
        K0 = cv2.initCameraMatrix2D(
            [obj.astype(np.float32)] * len(names), [c.astype(np.float32) for c in corners],
            (W, H),
        )  # fmt: skip
        f0 = 0.5 * (K0[0, 0] + K0[1, 1])
        poses = []
        for c in corners:
            ok, rv, tv = cv2.solvePnP(obj, c, K0, np.zeros(5))
            poses.append(np.concatenate([rv.ravel(), tv.ravel()]))
        theta0 = np.concatenate(
            [[K0[0, 0] / f0 - 1.0, K0[1, 1] / f0 - 1.0, K0[0, 2] / f0, K0[1, 2] / f0],
             np.zeros(n_dist), np.concatenate(poses)]
        )  # fmt: skip
        solve, _res = _solver(model, n_dist, W, H)
        with jax.enable_x64(True):
            import jax.numpy as jnp

            args = (jnp.asarray(obj), jnp.asarray(corners), jnp.ones(corners.shape[:2]),
                    jnp.asarray(f0))  # fmt: skip
            t1 = time.perf_counter()
            sol, r, J = solve(jnp.asarray(theta0), args)
            r = np.asarray(r)
            J = np.asarray(J)
            theta = np.asarray(sol.value)
            t_solve = time.perf_counter() - t1
        if sol.result != optx.RESULTS.successful:
            msg = optx.RESULTS[sol.result]
            if sol.result != optx.RESULTS.max_steps_reached:
                raise CalibrationError(f"chessboard solve failed: {msg}")
        per = np.sqrt(np.mean(np.sum(r.reshape(len(names), -1, 2) ** 2, -1), -1))
        med = float(np.median(per))
        bad = (per > reject_factor * med) & (per > reject_min_px)
        if not bad.any():
            break
        for i in np.flatnonzero(bad)[::-1]:
            rejected.append((names[i], f"rms {per[i]:.2f} px > {reject_factor:g} x median"))
            del names[i]
        corners = np.delete(corners, np.flatnonzero(bad), axis=0)
    n_obs = r.size
    p = theta.size
    rss = float(r @ r)
    sigma2 = rss / max(n_obs - p, 1)
    try:
        cov = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        cov = np.full((p, p), np.inf)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    fx, fy = f0 * (1 + theta[0]), f0 * (1 + theta[1])
    cx, cy = theta[2] * f0, theta[3] * f0
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    dist = theta[4 : 4 + n_dist]
    std = {"fx": f0 * sd[0], "fy": f0 * sd[1], "cx": f0 * sd[2], "cy": f0 * sd[3],
           "distortion": sd[4 : 4 + n_dist]}  # fmt: skip
    from ..models import Pinhole

    with jax.enable_x64(True):
        import jax.numpy as jnp

        cam = _make_camera(model, Pinhole(jnp.asarray(fx), jnp.asarray(fy), jnp.asarray(cx),
                                          jnp.asarray(cy), W, H), jnp.asarray(dist))  # fmt: skip
        conversion = None
        correction = None
        if model == "radtan":
            from ..models import radtan_to_radial

            _cam_r, rep = radtan_to_radial(cam, 3, refit_intrinsics=True, correction_order=5)
            conversion = {
                "k": rep["k"],
                "fx": float(_cam_r.intrinsics.fx), "fy": float(_cam_r.intrinsics.fy),
                "cx": float(_cam_r.intrinsics.cx), "cy": float(_cam_r.intrinsics.cy),
                "max_px": rep["max_px"], "rms_px": rep["rms_px"], "p95_px": rep["p95_px"],
                "dropped_tangential_max_px": rep["dropped_tangential"]["max_px"],
                "correction_order": 5,
                "correction": [float(x) for x in np.asarray(_cam_r.distortion.correction)],
                "correction_max_px": rep["correction"]["max_px"],
                "correction_rms_px": rep["correction"]["rms_px"],
            }  # fmt: skip
        if model == "radial" and correction_order:
            from ..models import fit_correction

            d2 = fit_correction(cam.distortion, cam.intrinsics, int(correction_order))
            correction = np.asarray(d2.correction, np.float64)
            cam = type(cam)(cam.intrinsics, d2)
    return CameraCalibrationResult(
        width=W, height=H, model=model, K=K, distortion=np.asarray(dist, np.float64), std=std,
        rms_px=float(np.sqrt(rss / (n_obs / 2))),
        per_image_rms_px={n: float(v) for n, v in zip(names, per, strict=True)},
        used=names, rejected=rejected, camera=cam,
        rvecs=theta[4 + n_dist :].reshape(-1, 6)[:, :3],
        tvecs=theta[4 + n_dist :].reshape(-1, 6)[:, 3:],
        solver={"result": optx.RESULTS[sol.result], "steps": int(sol.stats["num_steps"])},
        timings_s={"corners": t_corners, "solve": t_solve,
                   "total": time.perf_counter() - t0},
        conversion=conversion, correction=correction,
    )  # fmt: skip
