"""Visual checks of a calibration: the artificial horizon and the NED ground grid drawn over
the frames (the original work's two manual checks, now automatic).

For a frame stamped ``t_cam`` the attitude ``q_ned_from_body`` and position ``p_ned`` are
interpolated at ``t = t_cam + t_offset_cam_to_imu`` (slerp / linear); a world direction or
point goes to the camera by ``R_cam_from_body R_ned_from_body^T`` and is projected through the
lens model. The horizon is the set of horizontal directions (NED z = 0, points at infinity; the
Earth's curvature dip, ~0.3 deg at 100 m, is ignored); the grid lies on the plane
``z_ned = ground_z`` (m, down). A wrong time offset makes the horizon lag the video in turns, a
wrong mount rotation tilts / shifts it; a wrong focal length scales the grid.
"""

from __future__ import annotations

import numpy as np


def _slerp_np(t: np.ndarray, q: np.ndarray, tq: float) -> np.ndarray:
    i = int(np.clip(np.searchsorted(t, tq) - 1, 0, len(t) - 2))
    a, b = q[i], q[i + 1]
    if np.dot(a, b) < 0:
        b = -b
    s = float(np.clip((tq - t[i]) / max(t[i + 1] - t[i], 1e-12), 0.0, 1.0))
    d = np.clip(np.dot(a, b), -1.0, 1.0)
    th = np.arccos(d)
    if th < 1e-9:
        out = a + s * (b - a)
    else:
        out = (np.sin((1 - s) * th) * a + np.sin(s * th) * b) / np.sin(th)
    return out / np.linalg.norm(out)


def _rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _project(camera, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    uv, ok = camera.project(np.asarray(p_cam, np.float32), check_image=False)
    uv = np.asarray(uv, np.float64)
    ok = np.asarray(ok) & (np.abs(uv) < 1e4).all(-1)
    return uv, ok


def _polyline(img: np.ndarray, uv: np.ndarray, ok: np.ndarray, color, thick: int) -> None:  # noqa: ANN001
    import cv2

    pts = []
    for p, good in zip(uv, ok, strict=True):
        if good:
            pts.append(p)
        elif len(pts) > 1:
            cv2.polylines(img, [np.round(np.array(pts)).astype(np.int32)], False, color, thick,
                          cv2.LINE_AA)  # fmt: skip
            pts = []
        else:
            pts = []
    if len(pts) > 1:
        cv2.polylines(img, [np.round(np.array(pts)).astype(np.int32)], False, color, thick,
                      cv2.LINE_AA)  # fmt: skip


def draw_overlay(
    rgb: np.ndarray,
    camera,  # noqa: ANN001 - jvslam.models.Camera
    R_cam_from_body: np.ndarray,
    q_ned_from_body: np.ndarray,
    p_cam_in_ned: np.ndarray | None,
    ground_z: float = 0.0,
    grid_step_m: float = 25.0,
    grid_extent_m: float = 600.0,
    label: str = "",
) -> np.ndarray:
    """A copy of ``rgb`` (H, W, 3 uint8) with the horizon (yellow), the ground grid (cyan)
    and ``label``."""
    import cv2

    img = np.ascontiguousarray(rgb.copy())
    R_cn = np.asarray(R_cam_from_body) @ _rotmat(np.asarray(q_ned_from_body, np.float64)).T
    az = np.linspace(-np.pi, np.pi, 721)
    d = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], -1)
    uv, ok = _project(camera, d @ R_cn.T)
    if p_cam_in_ned is not None:
        p0 = np.asarray(p_cam_in_ned, np.float64)
        h = ground_z - p0[2]  # > 0: ground below the camera
        if h > 0.5:
            c0 = np.round(p0[:2] / grid_step_m) * grid_step_m
            ticks = np.arange(-grid_extent_m, grid_extent_m + 1e-9, grid_step_m)
            s = np.linspace(-grid_extent_m, grid_extent_m, 241)
            gz = np.full_like(s, ground_z)
            for k in ticks:
                kk = np.full_like(s, k)
                for line in (
                    np.stack([c0[0] + kk, c0[1] + s, gz], -1),
                    np.stack([c0[0] + s, c0[1] + kk, gz], -1),
                ):
                    pc = (line - p0) @ R_cn.T
                    u, o = _project(camera, pc)
                    _polyline(img, u, o & (pc[:, 2] > 1.0), (0, 220, 255), 1)
    _polyline(img, uv, ok, (255, 230, 0), 2)
    if label:
        cv2.putText(img, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2,
                    cv2.LINE_AA)  # fmt: skip
    return img


class PoseSource:
    """Attitude / position of the body on the telemetry clock from a Dataset (``fc_attitude``
    + ``fc_position``, else ``gt_pose``), times in ns."""

    def __init__(self, ds) -> None:  # noqa: ANN001
        from ._file import CalibrationError

        if "fc_attitude" in ds.streams and len(ds.streams["fc_attitude"]) > 1:
            a = ds.streams["fc_attitude"]
            self.t_att, self.q = a.t_ns.astype(np.float64), np.asarray(a["q_ned_from_body"])
            self.att_name = "fc_attitude"
        elif "gt_pose" in ds.streams and len(ds.streams["gt_pose"]) > 1:
            a = ds.streams["gt_pose"]
            self.t_att, self.q = a.t_ns.astype(np.float64), np.asarray(a["q_ned_from_body"])
            self.att_name = "gt_pose"
        else:
            raise CalibrationError(
                f"{ds.source or 'dataset'}: no attitude stream (fc_attitude or gt_pose)"
            )
        pos = ds.streams.get("fc_position") or ds.streams.get("gt_pose")
        if pos is not None and len(pos) > 1:
            self.t_pos, self.p = pos.t_ns.astype(np.float64), np.asarray(pos["p_ned"])
        else:
            self.t_pos, self.p = None, None

    def attitude(self, t_ns: float) -> np.ndarray | None:
        if t_ns < self.t_att[0] or t_ns > self.t_att[-1]:
            return None
        return _slerp_np(self.t_att, self.q, t_ns)

    def position(self, t_ns: float) -> np.ndarray | None:
        if self.t_pos is None or t_ns < self.t_pos[0] or t_ns > self.t_pos[-1]:
            return None
        return np.array([np.interp(t_ns, self.t_pos, self.p[:, k]) for k in range(3)])
