# ruff: noqa: E402, I001
"""What limits attitude-only calibration (docs/calibration.md, "Attitude-only telemetry (session 9)").

Per flight (a rendered simulator file; its truth in the metadata) and its saved pair rotations
(``acceptance_seeds.py --attitude-only --save-rotations DIR``):

1. The FC attitude error ``e_i = Log(q_true_i^-1 q_fc_i)`` (body frame, rad) at the FC stamps:
   std per axis, std of its 30 ms increments, lag-1 correlation of the increments (white?),
   the correlation time it implies, a latency fit (``e ~ -w lag``) and the quantisation step.
2. The Cramer-Rao bound of (time offset, mount rotation) from the pairs' camera rotations and
   the attitude stream, with the attitude error modelled as what the simulator makes (first-
   order Gauss-Markov per body axis, std ``s``, correlation time ``tau``: the parameters
   measured in 1, not the config), linearised at the truth: pair residual noise
   ``n_k = Jr^-1(phi_k) (e(t1_k) - R_k^T e(t0_k))`` (correlated between all pairs) plus the
   camera pair covariance. Also the bound with only the increments ``e(t1) - e(t0)`` (white
   between pairs), i.e. if the slowly varying part of the attitude error were known.
3. The estimator on exact camera rotations (``phi_cam`` from the simulator's truth): what the
   attitude stream alone leaves, measured; and the information-weighted mean attitude error
   over the flight, which a constant mount cannot tell from the mount.

    python experiments/calibration_budget/attitude_bound.py /tmp/h5/seed01.mcap --rotations /tmp/att9
"""

import argparse
import dataclasses
import json
import pickle
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def _conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def slerp_at(t_s: np.ndarray, q_s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(K, 4) attitude at times t by slerp between samples (t_s, q_s)."""
    from jvslam.calibration._body_rotation import _qexp_np, _qlog_np, _qmul_np

    i = np.clip(np.searchsorted(t_s, t, side="right") - 1, 0, len(t_s) - 2)
    u = ((t - t_s[i]) / (t_s[i + 1] - t_s[i]))[:, None]
    d = _qlog_np(_qmul_np(_conj(q_s[i]), q_s[i + 1]))
    return _qmul_np(q_s[i], _qexp_np(u * d))


def rel(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    from jvslam.calibration._body_rotation import _qlog_np, _qmul_np

    return _qlog_np(_qmul_np(_conj(qa), qb))


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def jr_inv(phi: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(phi)
    K = skew(phi)
    if a < 1e-8:
        return np.eye(3) + 0.5 * K
    return np.eye(3) + 0.5 * K + (1 / a**2 - (1 + np.cos(a)) / (2 * a * np.sin(a))) * K @ K


def expm_so3(v: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(v)
    K = skew(v)
    if a < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(a) / a * K + (1 - np.cos(a)) / a**2 * K @ K


def error_model(ds) -> dict:  # noqa: ANN001
    """Part 1: the FC attitude error against the truth at the FC stamps."""
    fc = ds.streams["fc_attitude"]
    gt = ds.streams["gt_pose"]
    t_fc = fc.t_ns * 1e-9
    t_gt = gt.t_ns * 1e-9
    q_fc = np.asarray(fc["q_ned_from_body"], np.float64)
    q_gt = np.asarray(gt["q_ned_from_body"], np.float64)
    q_t = slerp_at(t_gt, q_gt, t_fc)  # (the FC stamps are on the 5 ms truth grid)
    e = rel(q_t, q_fc)
    de = np.diff(e, axis=0)
    dt = float(np.median(np.diff(t_fc)))
    r1 = np.array([np.corrcoef(de[:-1, k], de[1:, k])[0, 1] for k in range(3)])
    s = e.std(0)
    s_inc = de.std(0)
    tau = 2 * dt * s**2 / s_inc**2  # GM: var(increment) = 2 s^2 (1 - exp(-dt/tau))
    # latency: the shift L of the truth that makes the FC increments least noisy
    # (Log(q_true(t - L)^-1 q_fc(t)) increments; a lagging EKF output would give L > 0)
    lags = np.arange(-10, 10.5, 0.5) * 1e-3
    v = [np.diff(rel(slerp_at(t_gt, q_gt, t_fc - L), q_fc), axis=0).var(0).sum() for L in lags]
    lag = float(lags[int(np.argmin(v))])
    # continuous-camera bound of the offset: perfect camera rotation at every FC stamp and a
    # known mount leave  F = sum_j dw_j^T V^-1 dw_j  (dw_j: change of the true body rate over
    # the FC interval j, V: the increment variance per axis)
    w = rel(q_t[:-1], q_t[1:]) / dt  # mean rate per FC interval
    dw = np.diff(w, axis=0)  # rate change between interval centres (rad/s)
    F_cont = float(np.sum(dw**2 / s_inc**2))
    # quantisation: smallest non-zero step of the components
    dq = np.abs(np.diff(q_fc, axis=0)).ravel()
    dq = dq[dq > 0]
    return {"dt": dt, "std": s, "inc_std": s_inc, "inc_lag1_corr": r1, "tau": tau,
            "lag_s": lag, "min_step": float(dq.min()), "e": e, "t_fc": t_fc,
            "offset_std_cont_ms": 1e3 / np.sqrt(F_cont),
            "mean_err_deg": float(np.degrees(np.linalg.norm(e.mean(0))))}  # fmt: skip


def bounds(rot, R_cb: np.ndarray, off: float, t_ref_s: float, ds, em: dict,  # noqa: ANN001
           cam_factor: float = 1.0, cov=None) -> dict:  # noqa: ANN001  # fmt: skip
    """Part 2: CRB of (offset, mount) with the correlated attitude error, and with its
    increments only (white between pairs). ``cov(a, dt)``: the error's covariance on body
    axis ``a`` at time differences ``dt`` (array, s; rad^2); default the Gauss-Markov
    ``proc_std^2 exp(-|dt| / proc_tau)`` (fc_attitude_noise.py passes the "lowpass" model's)."""
    if cov is None:

        def cov(a: int, d: np.ndarray) -> np.ndarray:
            return em["proc_std"][a] ** 2 * np.exp(-np.abs(d) / em["proc_tau"][a])

    gt = ds.streams["gt_pose"]
    t_gt = gt.t_ns * 1e-9 - t_ref_s
    q_gt = np.asarray(gt["q_ned_from_body"], np.float64)
    use = ~rot.low_texture & np.all(np.isfinite(rot.phi), axis=1)
    t0 = rot.t0_cam[use] + off
    t1 = rot.t1_cam[use] + off
    P = t0.shape[0]
    h = 5e-4

    def phib(d: float) -> np.ndarray:
        return rel(slerp_at(t_gt, q_gt, t0 + d), slerp_at(t_gt, q_gt, t1 + d))

    pb = phib(0.0)
    dpb = (phib(h) - phib(-h)) / (2 * h)
    J = np.zeros((3 * P, 4))
    for k in range(P):
        J[3 * k : 3 * k + 3, 0] = R_cb @ dpb[k]
        J[3 * k : 3 * k + 3, 1:] = -skew(R_cb @ pb[k])
    cov_cam = np.nan_to_num(rot.cov[use]) * cam_factor
    # the process (the simulator's config), not one 60 s sample
    # attitude error at the 2P end times (shared ends appear twice: the covariance handles it)
    times = np.concatenate([t0, t1])
    dmat = times[:, None] - times[None, :]
    A0 = np.zeros((3 * P, 3))
    A1 = np.zeros((3 * P, 3))
    out = {}
    for name, white in (("correlated", False), ("increments only", True)):
        S = np.zeros((3 * P, 3 * P))
        blocks = []
        for k in range(P):
            Rk = expm_so3(pb[k])
            Ji = jr_inv(pb[k])
            a1 = R_cb @ Ji
            a0 = -R_cb @ Ji @ (np.eye(3) if white else Rk.T)
            blocks.append((a0, a1))
            A0[3 * k : 3 * k + 3] = a0
            A1[3 * k : 3 * k + 3] = a1
        # S = sum over error axes a of  [A0_a A1_a] C_a [A0_a A1_a]^T
        for a in range(3):
            B = np.zeros((3 * P, 2 * P))
            for k in range(P):
                B[3 * k : 3 * k + 3, k] = A0[3 * k : 3 * k + 3, a]
                B[3 * k : 3 * k + 3, P + k] = A1[3 * k : 3 * k + 3, a]
            C = cov(a, dmat)
            if white:  # only the increment over each pair: var 2 (c(0) - c(dt)), independent
                C = np.zeros((2 * P, 2 * P))
                dtp = t1 - t0
                v = cov(a, np.zeros(1))[0] - cov(a, dtp)
                idx = np.arange(P)
                C[idx, idx] = v
                C[P + idx, P + idx] = v

            S += B @ C @ B.T
        for k in range(P):
            S[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] += cov_cam[k]
        F = J.T @ np.linalg.solve(S, J)
        crb = np.linalg.inv(F)
        sd = np.sqrt(np.diag(crb))
        # expected mount angle error: sqrt(trace) of the rotation block
        out[name] = {"offset_std_ms": sd[0] * 1e3, "mount_std_deg": np.degrees(sd[1:]),
                     "mount_rms_deg": float(np.degrees(np.sqrt(np.trace(crb[1:, 1:]))))}  # fmt: skip
        if white:
            continue
        # the actual spread of weighted least squares with block weights W (sandwich):
        # the weighting of the session-8 code (isotropic 5e-4 rad/sqrt(s) + the median camera
        # noise) and per-body-axis attitude noise (the increment variance, as the new code)
        sig_cam = np.sqrt(np.trace(cov_cam, axis1=1, axis2=2) / 3.0)
        noise = np.median(sig_cam)
        dtp = t1 - t0
        Qb = np.diag(em["inc_std"] ** 2 / em["dt"])
        blk_old = cov_cam + (25e-8 * dtp + noise**2)[:, None, None] * np.eye(3)
        blk_new = cov_cam + dtp[:, None, None] * (R_cb @ Qb @ R_cb.T)[None]
        for wname, blk in (("old weights", blk_old), ("body-axis weights", blk_new)):
            W = np.zeros((3 * P, 3 * P))
            for k in range(P):
                W[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = np.linalg.inv(blk[k])
            H = np.linalg.inv(J.T @ W @ J)
            V = H @ J.T @ W @ S @ W @ J @ H
            out[wname] = {"offset_std_ms": float(np.sqrt(V[0, 0])) * 1e3,
                          "mount_rms_deg": float(np.degrees(np.sqrt(np.trace(V[1:, 1:]))))}  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("flights", nargs="+", type=Path)
    ap.add_argument("--rotations", type=Path, required=True, help="dir of *_rot.pkl")
    ap.add_argument("--estimator", action="store_true",
                    help="also run the estimator on exact camera rotations (part 3)")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    from jvslam.calibration import rotation_error_deg
    from jvslam.calibration._flight import _body_samples, calibrate_from_rotations
    from jvslam.io import read_mcap

    print("| flight | att err std deg (x, y, z) | 30 ms increment std mrad | increment lag-1 corr "
          "| tau s | latency ms | mean att err deg | CRB offset ms: pairs (correlated / "
          "increments only), continuous camera | CRB mount rms deg (correlated / "
          "increments only) | WLS offset std ms (old weights / body-axis) | WLS mount rms deg "
          "(old / body-axis) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for path in a.flights:
        ds = read_mcap(path)
        d = pickle.load(open(a.rotations / f"{path.stem}_rot.pkl", "rb"))
        truth = d["truth"]
        R_cb = np.asarray(truth["R_body_from_cam"]).T
        off = truth["t_offset_cam_to_imu"]
        em = error_model(ds)
        cfg = json.loads(ds.metadata["jvslam.sim.config"])
        em["proc_std"] = np.radians(np.asarray(cfg["fc_att_sigma_deg"], np.float64))
        em["proc_tau"] = np.full(3, float(cfg["fc_att_tau_s"]))
        b = bounds(d["rot"], R_cb, off, d["t_ref_ns"] * 1e-9, ds, em)
        c, w = b["correlated"], b["increments only"]
        print(f"| {path.stem} | {', '.join(f'{np.degrees(x):.2f}' for x in em['std'])} | "
              f"{', '.join(f'{1e3 * x:.3f}' for x in em['inc_std'])} | "
              f"{', '.join(f'{x:+.2f}' for x in em['inc_lag1_corr'])} | "
              f"{', '.join(f'{x:.0f}' for x in em['tau'])} | {1e3 * em['lag_s']:+.1f} | "
              f"{em['mean_err_deg']:.2f} | "
              f"{c['offset_std_ms']:.3f} / {w['offset_std_ms']:.3f}, "
              f"{em['offset_std_cont_ms']:.3f} | "
              f"{c['mount_rms_deg']:.3f} / {w['mount_rms_deg']:.3f} | "
              f"{b['old weights']['offset_std_ms']:.3f} / "
              f"{b['body-axis weights']['offset_std_ms']:.3f} | "
              f"{b['old weights']['mount_rms_deg']:.3f} / "
              f"{b['body-axis weights']['mount_rms_deg']:.3f} |", flush=True)  # fmt: skip
        if a.estimator:
            rot = d["rot"]
            t_ref_s = d["t_ref_ns"] * 1e-9
            gt = ds.streams["gt_pose"]
            t_gt = gt.t_ns * 1e-9 - t_ref_s
            q_gt = np.asarray(gt["q_ned_from_body"], np.float64)
            pb = rel(slerp_at(t_gt, q_gt, rot.t0_cam + off), slerp_at(t_gt, q_gt, rot.t1_cam + off))
            phi_true = pb @ R_cb.T
            rot_t = dataclasses.replace(rot, phi=phi_true)
            kind, tb, wb = _body_samples(ds, "fc_attitude", d["t_ref_ns"])
            # the FC's body frame: R_ned_from_fcbody = R_ned_from_body Exp(e), so the mount
            # that a constant-mount fit can find is R_cb Exp(e) with e averaged over the flight
            R_fc = R_cb @ expm_so3(em["e"].mean(0))
            for lab, r_in in (("flow", rot), ("exact camera rotations", rot_t)):
                r = calibrate_from_rotations(r_in, tb, wb, kind)
                print(f"  {path.stem} {lab}: offset err {(r.t_offset_cam_to_imu - off) * 1e3:+.3f} "
                      f"ms (std {r.t_offset_std * 1e3:.3f}), mount err "
                      f"{rotation_error_deg(r.R_cam_from_body, R_cb):.3f} deg (std "
                      f"{np.degrees(np.max(r.rotation_std)):.3f}), vs R_cb Exp(mean e) "
                      f"{rotation_error_deg(r.R_cam_from_body, R_fc):.3f} deg, body noise "
                      f"{np.round(np.asarray(r.solver.get('body_noise_rad_per_sqrt_s', [np.nan] * 3)) * 1e3, 2)} "
                      "mrad/sqrt(s)", flush=True)  # fmt: skip
        print(json.dumps({"flight": path.stem, "lag_ms": em["lag_s"] * 1e3,
                          "min_step": em["min_step"]}), file=sys.stderr)  # fmt: skip


if __name__ == "__main__":
    main()
