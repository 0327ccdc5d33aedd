# ruff: noqa: E402, I001
"""How rough is a real flight controller's attitude at short lags? (docs/calibration.md,
"Attitude-only telemetry against a real FC's attitude noise (session 10)").

The structure function of the FC attitude error: for lags L (30 ms .. 2 s), the rms of
``Log(R_gyro(t, t+L)^T R_fc(t, t+L))`` (body frame at t+L, rad) over all FC sample pairs
``(t_i, t_j)`` with ``t_j - t_i`` within 15 % of L, where ``R_fc(t_i, t_j) = q_i^-1 q_j`` and
``R_gyro`` is the gyro (``imu`` stream, bias removed) integrated over the same interval. The
gyro bias (and the FC-to-gyro time shift, which multiplies the change of the body rate once
the log moves) is fitted first: the shift by a grid search (1 ms steps, +-25 ms) minimising
the summed mean square over the lags 30-250 ms, the bias as a constant per axis by Gauss-
Newton so that the 2 s differences have zero mean (i.e. the mean gyro rate minus the FC
attitude's mean rate over the log; it also absorbs the Earth rate, which the NED attitude
does not see). Per axis, ``D^2(L) = a + b L + c L^2`` is fitted by non-negative least squares
over the lags <= 1 s: white part ``sqrt(a / 2)`` per sample, random-walk density ``sqrt(b)``
(rad/sqrt(s)), smooth part ``sqrt(c)`` (rad/s: a rate error, i.e. a drift).

Sources, all read with jvslam's own readers: the PX4 ULogs in ../shared/data/px4-ulog
(``import_px4_ulog``: ``vehicle_attitude`` -> ``fc_attitude``, ``sensor_combined`` -> ``imu``),
a rendered simulator flight (``read_mcap``; the same pipeline against its own gyro), and the
simulator's FC attitude error models generated with ``jvslam.sim`` (``fc_attitude_error``)
on a 60 s grid at 30 ms, against the truth (no gyro), many realisations, plus the closed forms.

    python experiments/calibration_budget/fc_attitude_noise.py [--sim-flight /tmp/h5/seed01.mcap]

``--acceptance /tmp/h5/seed{01..20}.mcap --rotations /tmp/att9``: the attitude-only
calibration (``calibrate_from_rotations`` on the saved pair rotations of
``acceptance_seeds.py --attitude-only --save-rotations``, i.e. stages 2-5 of
``calibrate_flight``; stage 1, the flow, does not depend on the body stream) with the flight's
FC attitude as recorded (the default model) and regenerated from the flight's ground truth
with the low-pass model (``--model``, ``--override`` JSON SimConfig fields), per seed;
``--end-to-end``: also ``calibrate_flight`` on the regenerated flight (flow included).
"""

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

LAGS_S = (0.03, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0)
ULOGS = ("sample.ulg", "sample_appended_multiple.ulg")


def _conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _qops():  # noqa: ANN202
    from jvslam.calibration._body_rotation import _qexp_np, _qlog_np, _qmul_np

    return _qexp_np, _qlog_np, _qmul_np


def gyro_attitude(t_imu: np.ndarray, w: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """(N, 4) attitude from integrating ``w - bias``: sample k covers (t_{k-1}, t_k] (an
    integrating logger's interval mean); the first sample's attitude is the identity."""
    qexp, _, qmul = _qops()
    dt = np.diff(t_imu)
    dq = qexp((w[1:] - bias) * dt[:, None])
    q = np.empty((len(t_imu), 4))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    w0, x0, y0, z0 = 1.0, 0.0, 0.0, 0.0
    for k, (w1, x1, y1, z1) in enumerate(dq.tolist()):  # sequential Hamilton product
        w0, x0, y0, z0 = (w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
                          w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                          w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
                          w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1)  # fmt: skip
        q[k + 1] = (w0, x0, y0, z0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def slerp_at(t_s: np.ndarray, q_s: np.ndarray, t: np.ndarray) -> np.ndarray:
    qexp, qlog, qmul = _qops()
    i = np.clip(np.searchsorted(t_s, t, side="right") - 1, 0, len(t_s) - 2)
    u = np.clip((t - t_s[i]) / (t_s[i + 1] - t_s[i]), 0.0, 1.0)[:, None]
    d = qlog(qmul(_conj(q_s[i]), q_s[i + 1]))
    return qmul(q_s[i], qexp(u * d))


def pairs_at(t: np.ndarray, lag: float, tol: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) of samples with ``t_j - t_i`` closest to ``lag``, within ``tol``."""
    j = np.clip(np.searchsorted(t, t + lag), 1, len(t) - 1)
    j = np.where(np.abs(t[j - 1] - t - lag) < np.abs(t[j] - t - lag), j - 1, j)
    i = np.arange(len(t))
    ok = (np.abs(t[j] - t - lag) <= tol * lag) & (j > i)
    return i[ok], j[ok]


def differences(t_fc, q_fc, t_imu, qg, lag, shift, max_gap=0.012):  # noqa: ANN001, ANN201
    """(P, 3) rad: Log(R_gyro^T R_fc) over the FC pairs at ``lag``, ``qg`` the gyro attitude
    (:func:`gyro_attitude`); the gyro interval is the FC one moved by ``-shift`` (FC stamps
    late by ``shift``). Pairs across an IMU gap > max_gap s are dropped."""
    _, qlog, qmul = _qops()
    i, j = pairs_at(t_fc, lag)
    ta, tb = t_fc[i] - shift, t_fc[j] - shift
    inside = (ta >= t_imu[0]) & (tb <= t_imu[-1])
    gap_t = t_imu[1:][np.diff(t_imu) > max_gap]
    if gap_t.size:
        k0 = np.searchsorted(gap_t, ta)
        k1 = np.searchsorted(gap_t, tb)
        inside &= k0 == k1
    i, j, ta, tb = i[inside], j[inside], ta[inside], tb[inside]
    r_fc = qmul(_conj(q_fc[i]), q_fc[j])
    r_g = qmul(_conj(slerp_at(t_imu, qg, ta)), slerp_at(t_imu, qg, tb))
    return qlog(qmul(_conj(r_g), r_fc))


def fit_bias_shift(t_fc, q_fc, t_imu, w_imu) -> tuple[np.ndarray, float]:  # noqa: ANN001
    """Constant gyro bias (rad/s) and FC time shift (s): see the module docstring."""
    bias = np.zeros(3)
    shift = 0.0
    for _ in range(2):
        for _ in range(3):  # bias: zero-mean 2 s differences (err ~ +bias L)
            qg = gyro_attitude(t_imu, w_imu, bias)
            e = differences(t_fc, q_fc, t_imu, qg, 2.0, shift)
            bias = bias - e.mean(0) / 2.0
        qg = gyro_attitude(t_imu, w_imu, bias)
        cand = np.arange(-0.025, 0.0251, 0.001)
        lags = [L for L in (0.03, 0.05, 0.1, 0.25) if len(pairs_at(t_fc, L)[0]) > 10]
        cost = [sum(np.mean(differences(t_fc, q_fc, t_imu, qg, L, s) ** 2) for L in lags)
                for s in cand]  # fmt: skip
        shift = float(cand[int(np.argmin(cost))])
    return bias, shift


def structure(t_fc, q_fc, t_imu, w_imu, lags=LAGS_S) -> dict:  # noqa: ANN001
    """Per lag: rms per axis (rad) and pair count, with the fitted bias and shift."""
    bias, shift = fit_bias_shift(t_fc, q_fc, t_imu, w_imu)
    qg = gyro_attitude(t_imu, w_imu, bias)
    rms, n = [], []
    for L in lags:
        e = differences(t_fc, q_fc, t_imu, qg, L, shift)
        rms.append(np.sqrt(np.mean(e**2, axis=0)) if len(e) else np.full(3, np.nan))
        n.append(len(e))
    return {"rms": np.array(rms), "n": n, "bias": bias, "shift": shift}


def fit_parts(lags, rms, lmax: float = 1.0) -> np.ndarray:  # noqa: ANN001
    """(3 axes, 3) non-negative fit of D^2 = a + b L + c L^2 over lags <= lmax: rows
    (white std per sample sqrt(a/2) rad, random walk sqrt(b) rad/sqrt(s), drift sqrt(c) rad/s)."""
    from scipy.optimize import nnls

    L = np.asarray(lags)
    m = (L <= lmax) & np.all(np.isfinite(rms), axis=1)
    A = np.stack([np.ones(m.sum()), L[m], L[m] ** 2], 1)
    out = []
    for k in range(3):
        y = rms[m, k] ** 2
        w = 1.0 / np.maximum(y, 1e-18)  # relative errors: each lag counts alike
        x, _ = nnls(A * w[:, None] ** 0.5, y * w**0.5)
        out.append([np.sqrt(x[0] / 2), np.sqrt(x[1]), np.sqrt(x[2])])
    return np.array(out)


def real_log(name: str) -> dict:
    from jvslam.io.importers import import_px4_ulog

    ds = import_px4_ulog(Path(__file__).resolve().parents[3] / "shared/data/px4-ulog" / name)
    fc, imu = ds.streams["fc_attitude"], ds.streams["imu"]
    t0 = fc.t_ns[0]
    t_fc = (fc.t_ns - t0) * 1e-9
    t_imu = (imu.t_ns - t0) * 1e-9
    w = np.asarray(imu["gyro"], np.float64)
    out = structure(t_fc, np.asarray(fc["q_ned_from_body"], np.float64), t_imu, w)
    out.update({"span_s": float(t_fc[-1] - t_fc[0]), "fc_dt_ms": 1e3 * float(np.median(np.diff(t_fc))),
                "gyro_std": w.std(0), "imu_dt_ms": 1e3 * float(np.median(np.diff(t_imu)))})  # fmt: skip
    return out


def sim_flight(path: Path, model: str | None = None) -> dict:
    """The pipeline on a rendered flight against its own gyro: its recorded FC attitude
    (``model=None``: the default model) or one regenerated from its truth with ``model``."""
    from jvslam.io import read_mcap

    ds = read_mcap(path)
    fc, imu = ds.streams["fc_attitude"], ds.streams["imu"]
    t0 = fc.t_ns[0]
    t_fc = (fc.t_ns - t0) * 1e-9
    t_imu = (imu.t_ns - t0) * 1e-9
    w = np.asarray(imu["gyro"], np.float64)
    q = np.asarray(fc["q_ned_from_body"], np.float64)
    if model is not None:
        q = _regenerated_stream(ds, model, 7)
    out = structure(t_fc, q, t_imu, w)
    out["gyro_std"] = w.std(0)
    return out


def sim_model(model: str, n_real: int = 40, seed: int = 0, lags=LAGS_S) -> dict:  # noqa: ANN001
    """The simulator's FC attitude error (``jvslam.sim.fc_attitude_error``, default config but
    the error model) over 60 s, against the truth: rms of Log(Exp(e_i)^-1 R^T ...)
    ~ e_j - e_i over n_real realisations (the relative rotation of the truth cancels up to
    second order; the exact rotation difference with R = identity is the same to 1e-6)."""
    from jvslam.sim import SimConfig
    from jvslam.sim._sensors import fc_attitude_error

    _, qlog, qmul = _qops()
    qexp = _qops()[0]
    cfg = SimConfig(fc_att_model=model)
    dt = 0.01  # (the same processes as at the 30 ms FC rate, sampled finer for the 50 ms lag)
    t = np.arange(0.0, 60.0, dt)
    rng = np.random.default_rng(seed)
    acc = {L: [] for L in lags}
    for _ in range(n_real):
        e = fc_attitude_error(rng, cfg, t)
        q = qexp(e)  # truth = identity
        for L in lags:
            k = int(round(L / dt))
            acc[L].append(qlog(qmul(_conj(q[:-k]), q[k:])))
    rms = np.array([np.sqrt(np.mean(np.concatenate(acc[L]) ** 2, axis=0)) for L in lags])
    return {"rms": rms}


def print_structure(a: argparse.Namespace) -> dict:
    from jvslam.sim import SimConfig
    from jvslam.sim._sensors import fc_attitude_increment_rms

    cols: dict[str, dict] = {}
    t0 = time.perf_counter()
    for name in ULOGS:
        cols[name] = real_log(name)
        r = cols[name]
        print(f"{name}: {r['span_s']:.1f} s, FC dt median {r['fc_dt_ms']:.1f} ms, IMU dt "
              f"{r['imu_dt_ms']:.1f} ms, gyro std {np.round(r['gyro_std'], 3)} rad/s, fitted bias "
              f"{np.round(r['bias'] * 1e3, 3)} mrad/s, FC time shift "
              f"{r['shift'] * 1e3:+.0f} ms", flush=True)  # fmt: skip
    if a.sim_flight is not None:
        for m in (None, "lowpass"):
            k = f"sim flight {m or 'default'}"
            cols[k] = r = sim_flight(a.sim_flight, m)
            print(f"{a.sim_flight.name} ({m or 'default'} FC attitude, against its own 200 Hz "
                  f"gyro): bias {np.round(r['bias'] * 1e3, 3)} mrad/s, shift "
                  f"{r['shift'] * 1e3:+.0f} ms")  # fmt: skip
    for m in ("gauss_markov", "lowpass"):
        cols[f"sim {m}"] = sim_model(m)
    print(f"(measured in {time.perf_counter() - t0:.1f} s)\n")
    names = list(cols)
    print("Structure function of the FC attitude error: rms over pairs of |Log(R_gyro^T R_fc)| "
          "per axis x, y, z (mrad); 'sim flight': the same pipeline on a rendered flight (its "
          "motion rotates the absolute error: e_j - R^T e_i); 'sim <model>': the simulator's "
          "error against the truth, no motion (40 x 60 s); 'formula': the closed form\n")  # fmt: skip
    print("| lag s | " + " | ".join(names) + " | formula gauss_markov | formula lowpass |")
    print("|---" * (len(names) + 3) + "|")
    cfg_g, cfg_l = SimConfig(), SimConfig(fc_att_model="lowpass")
    for li, L in enumerate(LAGS_S):
        cells = []
        for n in names:
            v = cols[n]["rms"][li] * 1e3
            cells.append(", ".join(f"{x:.3f}" for x in v) if np.all(np.isfinite(v)) else "-")
        fg = fc_attitude_increment_rms(cfg_g, L) * 1e3
        fl = fc_attitude_increment_rms(cfg_l, L) * 1e3
        print(f"| {L:.2f} | " + " | ".join(cells) + f" | {', '.join(f'{x:.3f}' for x in fg)} | "
              f"{', '.join(f'{x:.3f}' for x in fl)} |")  # fmt: skip
    print("\nRatio simulator default (formula) / real, per axis, at 30 ms, 100 ms, 1 s:")
    for n in ULOGS:
        for L in (0.03, 0.1, 1.0):
            li = LAGS_S.index(L)
            ratio = fc_attitude_increment_rms(cfg_g, L) / cols[n]["rms"][li]
            print(f"  {n} {L:.2f} s: {', '.join(f'{x:.1f}' for x in ratio)}")
    print(
        "\nFit D^2 = a + b L + c L^2 (lags <= 1 s, NNLS, relative weights): per axis "
        "white sqrt(a/2) mrad | random walk sqrt(b) mrad/sqrt(s) | drift sqrt(c) mrad/s\n"
    )
    print("| source | white mrad (x, y, z) | random walk mrad/sqrt(s) | drift mrad/s |")
    print("|---|---|---|---|")
    for n in names:
        p = fit_parts(LAGS_S, cols[n]["rms"]) * 1e3
        print(f"| {n} | " + " | ".join(", ".join(f"{x:.3f}" for x in p[:, c]) for c in range(3))
              + " |")  # fmt: skip
    return cols


def _regenerated_stream(ds, model: str, seed: int, return_error: bool = False, override=None):  # noqa: ANN001, ANN202
    """(K, 4): the flight's FC attitude regenerated at its stamps from its ground truth
    (``gt_pose``, slerp; the FC stamps lie on the truth grid) with the error model ``model``
    and the flight's config otherwise (``override``: SimConfig fields on top); with
    ``return_error`` also the error e (K, 3) rad."""
    from jvslam.sim import SimConfig
    from jvslam.sim._sensors import fc_attitude_error

    qexp, _, qmul = _qops()
    d = json.loads(ds.metadata["jvslam.sim.config"])
    cfg = SimConfig.from_dict({**d, "fc_att_model": model, **(override or {})})
    fc, gt = ds.streams["fc_attitude"], ds.streams["gt_pose"]
    t = (fc.t_ns - fc.t_ns[0]) * 1e-9
    q_t = slerp_at(gt.t_ns * 1e-9, np.asarray(gt["q_ned_from_body"], np.float64), fc.t_ns * 1e-9)
    e = fc_attitude_error(np.random.default_rng(seed), cfg, t)
    q = qmul(q_t, qexp(e))
    q = np.where(q[:, :1] < 0, -q, q)
    return (q, e) if return_error else q


def model_cov(cfg):  # noqa: ANN001, ANN201
    """``cov(a, dt)`` (rad^2) of :func:`jvslam.sim._sensors.fc_attitude_error`'s model, for
    ``attitude_bound.bounds``: slow part ``s^2 rho(dt)`` (Gauss-Markov, or the low-passed one
    ``(tau e^-|d|/tau - T e^-|d|/T) / (tau - T)``), fast part, white at dt == 0."""
    s = np.radians(np.asarray(cfg.fc_att_sigma_deg, np.float64))
    tau = float(cfg.fc_att_tau_s)
    T = float(cfg.fc_att_lowpass_s)
    q = np.asarray(cfg.fc_att_walk_rad_per_sqrt_s, np.float64)
    tf = float(cfg.fc_att_walk_tau_s)
    w = np.asarray(cfg.fc_att_white_rad, np.float64)

    def cov(a: int, d: np.ndarray) -> np.ndarray:
        d = np.abs(d)
        if cfg.fc_att_model == "gauss_markov":
            return s[a] ** 2 * np.exp(-d / tau)
        if abs(tau - T) < 1e-9 * tau:
            rho = (1 + d / tau) * np.exp(-d / tau)
        else:
            rho = (tau * np.exp(-d / tau) - T * np.exp(-d / T)) / (tau - T)
        return s[a] ** 2 * rho + 0.5 * q[a] ** 2 * tf * np.exp(-d / tf) + w[a] ** 2 * (d == 0)

    return cov


def acceptance(a: argparse.Namespace) -> None:
    import dataclasses
    import pickle

    import attitude_bound as ab

    from jvslam.calibration import rotation_error_deg
    from jvslam.calibration._flight import _body_samples, calibrate_from_rotations
    from jvslam.io import Stream, read_mcap
    from jvslam.sim import SimConfig

    models = ("default", a.model)
    print("\nPer flight and FC attitude model: offset error ms (reported std), mount error deg "
          "(reported std), mount error against the FC's own body frame R_cb Exp(mean e) deg, "
          "CRB offset ms (0.25 s pairs, correlated error) / CRB mount rms deg\n")  # fmt: skip
    hdr = " | ".join(f"{m}: offset err ms (std) | mount err deg (std) | vs FC frame deg | CRB "
                     "offset ms / mount deg" for m in models)  # fmt: skip
    print(f"| seed | truth offset ms | {hdr} | s |")
    print("|---|---|" + "---|" * 8 + "---|")
    rows = []
    for path in a.acceptance:
        t_w = time.perf_counter()
        ds = read_mcap(path)
        d = pickle.load(open(a.rotations / f"{path.stem}_rot.pkl", "rb"))
        truth = d["truth"]
        R_cb = np.asarray(truth["R_body_from_cam"]).T
        off = truth["t_offset_cam_to_imu"]
        t_ref = d["t_ref_ns"]
        fc = ds.streams["fc_attitude"]
        assert t_ref == int(fc.t_ns[0]), "rotations saved with another time origin"
        cfg0 = SimConfig.from_dict(json.loads(ds.metadata["jvslam.sim.config"]))
        seed = 1000 + int(cfg0.seed)  # a new draw per flight, reproducible
        q_new = _regenerated_stream(ds, a.model, seed, override=a.override)
        ds_new = dataclasses.replace(ds, streams=dict(ds.streams))
        ds_new.streams["fc_attitude"] = Stream(
            "fc_attitude", fc.t_ns, {"q_ned_from_body": q_new}, fc.topic, fc.frame_id
        )  # fmt: skip
        row = {"flight": path.stem, "offset_true_ms": off * 1e3}
        cells = []
        for m, dsm in zip(models, (ds, ds_new), strict=True):
            kind, tb, wb = _body_samples(dsm, "fc_attitude", t_ref)
            r = calibrate_from_rotations(d["rot"], tb, wb, kind)
            em = ab.error_model(dsm)
            cfg = dataclasses.replace(cfg0, fc_att_model="gauss_markov")
            if m != "default":
                cfg = SimConfig.from_dict({**cfg.to_dict(), "fc_att_model": m, **a.override})
            em["proc_std"] = np.radians(np.asarray(cfg.fc_att_sigma_deg, np.float64))
            em["proc_tau"] = np.full(3, float(cfg.fc_att_tau_s))
            b = ab.bounds(d["rot"], R_cb, off, t_ref * 1e-9, dsm, em, cov=model_cov(cfg))
            R_fc = R_cb @ ab.expm_so3(em["e"].mean(0))
            v = {"offset_err_ms": (r.t_offset_cam_to_imu - off) * 1e3,
                 "offset_std_ms": r.t_offset_std * 1e3,
                 "mount_err_deg": rotation_error_deg(r.R_cam_from_body, R_cb),
                 "mount_std_deg": float(np.degrees(np.max(r.rotation_std))),
                 "mount_err_fc_frame_deg": rotation_error_deg(r.R_cam_from_body, R_fc),
                 "crb_offset_ms": b["correlated"]["offset_std_ms"],
                 "crb_mount_deg": b["correlated"]["mount_rms_deg"],
                 "crb_offset_increments_ms": b["increments only"]["offset_std_ms"],
                 "crb_mount_increments_deg": b["increments only"]["mount_rms_deg"]}  # fmt: skip
            row[m] = v
            cells.append(f"{v['offset_err_ms']:+.3f} ({v['offset_std_ms']:.2f}) | "
                         f"{v['mount_err_deg']:.3f} ({v['mount_std_deg']:.2f}) | "
                         f"{v['mount_err_fc_frame_deg']:.3f} | {v['crb_offset_ms']:.3f} / "
                         f"{v['crb_mount_deg']:.2f}")  # fmt: skip
        if a.end_to_end:  # the check that stage 1 does not depend on the body stream
            from jvslam.calibration import calibrate_flight
            from jvslam.sim import make_camera

            t_e = time.perf_counter()
            r = calibrate_flight(ds_new, camera=make_camera(cfg0), body="fc_attitude")
            oe = (r.t_offset_cam_to_imu - off) * 1e3
            me = rotation_error_deg(r.R_cam_from_body, R_cb)
            row["end_to_end"] = {"offset_err_ms": oe, "mount_err_deg": me}
            print(f"  {path.stem} end to end ({a.model}): offset err {oe:+.3f} ms, mount err "
                  f"{me:.3f} deg (saved rotations: {row[a.model]['offset_err_ms']:+.3f}, "
                  f"{row[a.model]['mount_err_deg']:.3f}), {time.perf_counter() - t_e:.1f} s")  # fmt: skip
        rows.append(row)
        print(f"| {path.stem} | {off * 1e3:+.2f} | " + " | ".join(cells)
              + f" | {time.perf_counter() - t_w:.1f} |", flush=True)  # fmt: skip
        if a.json is not None:
            with open(a.json, "a") as fh:
                fh.write(json.dumps(row) + "\n")
    held = [r for r in rows if r["flight"] != "seed01"]
    if not held:
        return
    print(f"\nHeld out ({len(held)} flights, all but seed01, the tuning seed):")
    for m in models:
        oe = np.abs([r[m]["offset_err_ms"] for r in held])
        me = np.array([r[m]["mount_err_deg"] for r in held])
        mf = np.array([r[m]["mount_err_fc_frame_deg"] for r in held])
        z = np.array([r[m]["offset_err_ms"] / r[m]["offset_std_ms"] for r in held])
        cr = np.array([r[m]["crb_offset_ms"] for r in held])
        print(f"  {m}: offset |err| max {oe.max():.3f} median {np.median(oe):.3f} rms "
              f"{np.sqrt(np.mean(oe**2)):.3f} ms, <= 0.5 ms on {int((oe <= 0.5).sum())}/"
              f"{len(oe)} (rms err/std {np.sqrt(np.mean(z**2)):.2f}; CRB {cr.min():.3f}-"
              f"{cr.max():.3f} ms); mount err max {me.max():.3f} median {np.median(me):.3f} "
              f"deg, <= 0.1 deg on {int((me <= 0.1).sum())}/{len(me)}; against the FC frame "
              f"max {mf.max():.3f} median {np.median(mf):.3f} deg")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--sim-flight",
        type=Path,
        default=None,
        help="a rendered simulator flight: the same pipeline against its gyro",
    )
    ap.add_argument("--acceptance", type=Path, nargs="*", default=None)
    ap.add_argument("--rotations", type=Path, default=Path("/tmp/att9"))
    ap.add_argument("--model", default="lowpass")
    ap.add_argument(
        "--override",
        type=json.loads,
        default={},
        help='SimConfig fields for the regenerated model, JSON, e.g. \'{"fc_att_white_rad": '
        "[2e-4, 2e-4, 2e-4]}'",
    )
    ap.add_argument("--no-structure", action="store_true")
    ap.add_argument(
        "--end-to-end",
        action="store_true",
        help="also run calibrate_flight (flow included) on the regenerated flight",
    )
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    if not a.no_structure:
        print_structure(a)
    if a.acceptance:
        acceptance(a)


if __name__ == "__main__":
    main()
