"""Does the camera chain agree with the simulator's rendering? On a simulated flight: pyramidal
LK matches (forward-backward checked) between replay steps k and k + GAP, and their epipolar
error with the TRUE body poses (gt_pose interpolated at the step time, i.e. through
build_replay_steps' time offset), the TRUE mount and the filter's camera / lens model.
Per pair, the small camera rotation at k + GAP that minimises the epipolar errors is fitted:
a sign or convention error in the time offset, the mount or the lens shows up as a non-zero
mean or as a fix correlated with the rotation between the frames.

Usage: python experiments/sim_vision_geometry.py FLIGHT.mcap [GAP] [EXTRA_DT_S]
(EXTRA_DT_S shifts the pose times, to see what a timing error would look like).
Measured (30 s default flight, GAP 5): median |epipolar error| 0.13 px, rotation fix
mean (0.000, -0.007, -0.009) deg, std (0.010, 0.025, 0.043) deg over 46 pairs."""

import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jvslam.filters import CameraCalibration
from jvslam.io import build_replay_steps, load_frames, read_mcap
from jvslam.models import quat_to_rotmat
from jvslam.pipeline._truth import ground_truth, interpolate_track

jax.config.update("jax_enable_x64", True)

ds = read_mcap(sys.argv[1])
gap = int(sys.argv[2]) if len(sys.argv) > 2 else 5
dt_extra = float(sys.argv[3]) if len(sys.argv) > 3 else 0.0
cal = CameraCalibration.from_dataset_truth(ds)
steps = build_replay_steps(ds, t_offset_cam_to_imu=float(cal.t_offset_cam_to_imu))
t_ns = steps.info.t0_ns + np.round((np.asarray(steps.t) + dt_extra) * 1e9).astype(np.int64)
p_gt, q_gt, inside = interpolate_track(ground_truth(ds), t_ns)
cam = cal.camera()
Rcb = np.asarray(cal.R_cam_from_body)
pcb = np.asarray(cal.p_cam_in_body)
unp = jax.jit(lambda uv: cam.unproject(uv, check_image=False))
n = len(steps)
rows = []
for k in range(100, n - gap, max(1, n // 60)):
    fr = load_frames(ds, steps.slice(k, k + gap + 1))
    g1 = cv2.cvtColor(fr[0], cv2.COLOR_RGB2GRAY)
    g2 = cv2.cvtColor(fr[gap], cv2.COLOR_RGB2GRAY)
    c = cv2.goodFeaturesToTrack(g1, 300, 0.01, 15)
    if c is None:
        continue
    c2, st, _ = cv2.calcOpticalFlowPyrLK(g1, g2, c, None, winSize=(21, 21), maxLevel=3)
    cb, _, _ = cv2.calcOpticalFlowPyrLK(g2, g1, c2, None, winSize=(21, 21), maxLevel=3)
    ok = (st[:, 0] == 1) & (np.linalg.norm(cb - c, axis=2)[:, 0] < 0.3)
    a, b = c[ok, 0].astype(float), c2[ok, 0].astype(float)
    if len(a) < 20:
        continue
    r1 = np.asarray(unp(jnp.asarray(a))[0])
    r2 = np.asarray(unp(jnp.asarray(b))[0])

    def pose(i):
        Rnb = np.asarray(quat_to_rotmat(jnp.asarray(q_gt[i])))
        return p_gt[i] + Rnb @ pcb, Rnb @ Rcb.T  # p_cam, R_ned_from_cam

    c1, Rn1 = pose(k)
    c2p, Rn2 = pose(k + gap)
    bl = c2p - c1
    if np.linalg.norm(bl) < 1.0:
        continue
    d1 = r1 @ Rn1.T  # NED rays
    nrm = np.cross(bl, d1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    d2 = r2 @ Rn2.T
    e = np.sum(nrm * d2, 1)  # sin of out-of-plane angle
    # small rotation w (cam2 frame) : d2' = Rn2 (I + [w]x) r2 ; de/dw = nrm^T Rn2 [.]x r2 => -(nrm Rn2) x r2
    m = nrm @ Rn2  # (N, 3) in cam2: d e / d w = m . (w x r2) = w . (r2 x m)
    J = np.cross(r2, m)
    # robust LS (Huber-ish via trimming)
    w = np.linalg.lstsq(J, -e, rcond=None)[0]
    res = e + J @ w
    keep = np.abs(res) < 3 * np.median(np.abs(res)) + 1e-9
    w = np.linalg.lstsq(J[keep], -e[keep], rcond=None)[0]
    omega = np.degrees(
        np.linalg.norm(
            np.asarray(quat_to_rotmat(jnp.asarray(q_gt[k]))).T
            @ np.asarray(quat_to_rotmat(jnp.asarray(q_gt[k + gap])))
            - np.eye(3)
        )
    )
    rows.append((k, np.median(np.abs(e)) * cal.fx, *(np.degrees(w)), len(a), omega))
rows = np.array(rows)
print(
    f"gap {gap} dt_extra {dt_extra * 1e3:.0f} ms: pairs {len(rows)}, median |epi| {np.median(rows[:, 1]):.2f} px"
)
print(
    "rotation fix at frame k+gap (cam x right, y down, z fwd) deg: mean",
    rows[:, 2:5].mean(0).round(3),
    "std",
    rows[:, 2:5].std(0).round(3),
)
print(
    "corr(|fix|, rotation between frames):",
    np.corrcoef(np.linalg.norm(rows[:, 2:5], axis=1), rows[:, 6])[0, 1].round(2),
)
for r in rows[::6]:
    print(
        f"  k {int(r[0]):5d} |epi| {r[1]:.2f}px fix {r[2]:+.3f} {r[3]:+.3f} {r[4]:+.3f} n {int(r[5])} rot {r[6]:.2f}"
    )
