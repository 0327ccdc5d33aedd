"""How good are the EKF-SLAM's visual measurements? Each matched landmark pixel against the
simulator's truth: error statistics, their correlation along a landmark's track, by age and
range.

For every landmark (persistent id) the pixel it was initialised at is recovered from the
run's outputs (its NED point projected with the filter's own pose at the initialising step:
an inverse-depth point lies on its initial ray at any depth), that ray is cast from the TRUE
camera pose of the same frame into the simulator's TRUE terrain (``jvslam.sim`` scene: the
3D point the stored patch shows), and the point is projected with the true pose of every
later frame where the landmark was matched: ``error = matched pixel - true pixel``. Rays that
miss the terrain (sky, clouds) are points at infinity (their direction is projected).

Printed: the share of gross errors (> 10 px from the true point) among the matches the update
used (RANSAC inliers) and how many follow a long absence (a re-entry), then for the others
the error mean / std / robust std per axis (px), the fraction of the error variance that is a per-track constant, the
autocorrelation along tracks at lags of 1-40 frames, the effective number of independent
measurements of a track against the filter's white ``pixel_sigma`` assumption, and the errors
by track age and by range.

Usage::

    python experiments/slam_match_errors.py FLIGHT.mcap [--variants JSON] [--dump-dir DIR]
        [--json-out FILE]

``--dump-dir`` keeps each run's filter outputs (``DIR/<flight>-<variant>.pkl``) and reuses
them on the next call (``JVSLAM_RUN_DUMP`` / ``JVSLAM_RUN_LOAD`` of ``jvslam.pipeline``).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np


def _run(ds, calib, cfg, dump: Path) -> object:
    """The run's SlamOutput, from ``dump`` when it exists, else a fresh ``run_flight``."""
    if dump.exists():
        with open(dump, "rb") as fh:
            return pickle.load(fh)["out"]
    from jvslam.pipeline._run import run_flight

    os.environ["JVSLAM_RUN_DUMP"] = str(dump)
    try:
        run_flight(ds, calibration=calib, config=cfg, out_dir=None, foxglove=False,
                   plots=False, progress=True, log=lambda m: print(m, file=sys.stderr))  # fmt: skip
    finally:
        del os.environ["JVSLAM_RUN_DUMP"]
    with open(dump, "rb") as fh:
        return pickle.load(fh)["out"]


def _cast(scene, p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Terrain points along unit NED rays d (N, 3) from p (N, 3): (X (N, 3), hit (N,))."""
    from jvslam.sim._scene import _intersect

    X = np.zeros_like(p)
    hit = np.zeros(len(p), bool)
    for i in range(len(p)):
        if d[i, 2] <= 1e-4:
            continue
        t, found, conv = _intersect(
            scene, d[i : i + 1, 0].astype(np.float32), d[i : i + 1, 1].astype(np.float32),
            d[i : i + 1, 2].astype(np.float32), p[i].astype(np.float32),
        )  # fmt: skip
        if found[0] and conv[0]:
            X[i] = p[i] + float(t[0]) * d[i]
            hit[i] = True
    return X, hit


def match_errors(ds, steps, out, calib) -> dict:
    """Per-match arrays: id, step, age (frames since the landmark's first step), error (px,
    matched - true), inlier flag, range to the true point (m; inf at infinity), true pixel and
    its image velocity (px/s, to the next frame), predicted innovation std (px, sqrt of the
    diagonal of the search covariance)."""
    import jax
    import jax.numpy as jnp

    from jvslam.filters import _slam as S
    from jvslam.models import quat_to_rotmat
    from jvslam.pipeline._truth import ground_truth, interpolate_track
    from jvslam.sim import SimConfig
    from jvslam.sim._scene import make_scene

    jax.config.update("jax_enable_x64", True)
    scene = make_scene(SimConfig.from_dict(json.loads(ds.metadata["jvslam.sim.config"])))
    t_ns = steps.info.t0_ns + np.round(np.asarray(steps.t) * 1e9).astype(np.int64)
    p_gt, q_gt, _ = interpolate_track(ground_truth(ds), t_ns)
    cam = calib.camera()
    Rcb = np.asarray(calib.R_cam_from_body, float)
    pcb = np.asarray(calib.p_cam_in_body, float)
    geo = S._Static(cam, jnp.asarray(Rcb), jnp.asarray(pcb))
    ids = np.asarray(out.lm_id)
    active = np.asarray(out.lm_active)
    S_n, L = ids.shape

    # the filter's pose vector per step: p, q, mount correction, log focal scale
    rm = np.asarray(out.robot_mean)
    pose = np.concatenate(
        [rm[:, 0:7], np.asarray(out.mount_error), np.log(np.asarray(out.focal_scale))[:, None]],
        1,
    )

    def project_est(pz, X):
        h = S._cam_vector(pz, jnp.concatenate([X, jnp.zeros(3)]), True, geo)
        return S._camera(pz, geo).project(h, check_image=False)[0]

    def project_true(p, q, X, at_inf):
        R_nb = quat_to_rotmat(q)
        pc = p + R_nb @ pcb
        R_cn = Rcb @ R_nb.T
        h = jnp.where(at_inf, R_cn @ X, R_cn @ (X - pc))
        return cam.project(h, check_image=False)[0]

    def ray_true(p, q, uv):
        R_nb = quat_to_rotmat(q)
        ray, _ = cam.unproject(uv, check_image=False)
        d = R_nb @ Rcb.T @ ray
        return p + R_nb @ pcb, d / jnp.linalg.norm(d)

    # first step and slot of every id
    first: dict[int, tuple[int, int]] = {}
    ks, ls = np.nonzero(active & (ids >= 0))
    for k, sl in zip(ks, ls, strict=True):
        first.setdefault(int(ids[k, sl]), (int(k), int(sl)))
    lm_xyz = np.asarray(out.lm_xyz)
    uid = np.array(sorted(first))
    k0 = np.array([first[i][0] for i in uid])
    xyz0 = np.array([lm_xyz[first[i]] for i in uid])
    uv0 = np.asarray(jax.vmap(project_est)(jnp.asarray(pose[k0]), jnp.asarray(xyz0)))
    pc, d = (np.asarray(a) for a in jax.vmap(ray_true)(p_gt[k0], q_gt[k0], jnp.asarray(uv0)))
    X, hit = _cast(scene, pc, d)
    # the initial inverse depth (the depth prior's value: the point lies at 1 / rho on the
    # ray) against the true one, per landmark
    pc_est = np.asarray(jax.vmap(lambda pz: S._cam_pose(pz, geo)[0])(jnp.asarray(pose[k0])))
    rho0 = 1.0 / np.maximum(np.linalg.norm(xyz0 - pc_est, axis=1), 1e-9)
    rho_true = np.where(hit, 1.0 / np.maximum(np.linalg.norm(X - pc, axis=1), 1e-9), 0.0)
    X = np.where(hit[:, None], X, d)  # misses: points at infinity (direction)
    row = {int(i): j for j, i in enumerate(uid)}

    matched = np.asarray(out.lm_matched)
    inl = np.asarray(out.lm_inlier)
    meas = np.asarray(out.lm_pixel_pred) + np.asarray(out.lm_innovation)
    scov = np.asarray(out.lm_search_cov)
    km, lmi = np.nonzero(matched & (ids >= 0))
    rows = [row[int(ids[k, sl])] for k, sl in zip(km, lmi, strict=True)]
    Xm, hm = X[rows], hit[rows]
    uv_true = np.asarray(
        jax.vmap(project_true)(jnp.asarray(p_gt[km]), jnp.asarray(q_gt[km]), jnp.asarray(Xm),
                               jnp.asarray(~hm))  # fmt: skip
    )
    k1 = np.minimum(km + 1, S_n - 1)
    uv_next = np.asarray(
        jax.vmap(project_true)(jnp.asarray(p_gt[k1]), jnp.asarray(q_gt[k1]), jnp.asarray(Xm),
                               jnp.asarray(~hm))  # fmt: skip
    )
    dt = np.maximum(np.asarray(steps.t)[k1] - np.asarray(steps.t)[km], 1e-3)
    pc_m = p_gt[km] + np.einsum("nij,j->ni", np.asarray(jax.vmap(quat_to_rotmat)(q_gt[km])), pcb)
    rng = np.where(hm, np.linalg.norm(Xm - pc_m, axis=1), np.inf)
    return {
        "id": ids[km, lmi],
        "step": km,
        "age": km - np.array([first[int(i)][0] for i in ids[km, lmi]]),
        "err": meas[km, lmi] - uv_true,
        "inlier": inl[km, lmi],
        "range": rng,
        "uv_true": uv_true,
        "image_velocity": (uv_next - uv_true) / dt[:, None],
        "sd_pred": np.sqrt(np.stack([scov[km, lmi, 0, 0], scov[km, lmi, 1, 1]], 1)),
        "n_ids": len(uid),
        "init_step": k0,
        "init_rho": rho0,
        "init_rho_true": rho_true,
        "init_down_ray": d[:, 2],
        "hit_fraction": float(np.mean(hit)),
        "t": np.asarray(steps.t)[km],
    }


def _autocorr(e: np.ndarray, ids: np.ndarray, steps: np.ndarray, lags) -> dict[int, float]:
    """Correlation of the (per-axis, centred) error with itself ``lag`` frames later on the
    same track, pooled over both axes."""
    key = {(int(i), int(k)): n for n, (i, k) in enumerate(zip(ids, steps, strict=True))}
    ec = e - e.mean(0)
    out = {}
    for lag in lags:
        a, b = [], []
        for n, (i, k) in enumerate(zip(ids, steps, strict=True)):
            m = key.get((int(i), int(k) + lag))
            if m is not None:
                a.append(ec[n])
                b.append(ec[m])
        if len(a) > 20:
            a, b = np.concatenate(a), np.concatenate(b)
            out[lag] = float(np.corrcoef(a, b)[0, 1])
    return out


def summarise(r: dict, pixel_sigma: float, t_from: float = 5.0, gross_px: float = 10.0) -> dict:
    """Statistics of the inlier errors after ``t_from`` s: gross errors (> ``gross_px``: a
    landmark matched far from its true point, mostly at a re-entry after a long absence)
    counted apart, the rest ("core") summarised."""
    ok = r["inlier"] & (r["t"] >= r["t"][0] + t_from) & np.all(np.isfinite(r["err"]), 1)
    norm = np.linalg.norm(np.where(np.isfinite(r["err"]), r["err"], 0.0), axis=1)
    gross = ok & (norm > gross_px)
    order = np.lexsort((r["step"], r["id"]))
    gap = np.full(len(order), 10**6)
    same = r["id"][order][1:] == r["id"][order][:-1]
    gap[order[1:][same]] = np.diff(r["step"][order])[same]
    sel = ok & ~gross
    e, ids, st, age, rng = r["err"][sel], r["id"][sel], r["step"][sel], r["age"][sel], r["range"][sel]
    mad = 1.4826 * np.median(np.abs(e - np.median(e, 0)), 0)
    # between-track share of the variance: per-track means
    u, inv = np.unique(ids, return_inverse=True)
    cnt = np.bincount(inv)
    means = np.stack([np.bincount(inv, e[:, a]) / cnt for a in range(2)], 1)
    within = e - means[inv]
    share = 1.0 - np.var(within, 0) / np.var(e, 0)
    ac = _autocorr(e, ids, st, (1, 2, 5, 10, 20, 40))
    # information of a track's n matches under the measured covariance (AR(1) with the
    # lag-1 correlation) vs white: ratio n_eff / n at the median track length
    rho = ac.get(1, 0.0)
    n_med = float(np.median(cnt))
    n_eff = n_med * (1 - rho) / (1 + rho) if n_med > 1 else n_med
    by_age = {}
    for lo, hi in ((0, 5), (5, 20), (20, 60), (60, 200), (200, 10**9)):
        m = (age >= lo) & (age < hi)
        if m.sum() > 10:
            by_age[f"{lo}-{hi if hi < 10**9 else 'inf'}"] = {
                "n": int(m.sum()), "rms": np.sqrt(np.mean(e[m] ** 2, 0)).round(3).tolist(),
                "mean": e[m].mean(0).round(3).tolist(),
            }  # fmt: skip
    by_range = {}
    for lo, hi in ((0, 50), (50, 150), (150, 400), (400, 1e9), (np.inf, np.inf)):
        m = (rng == np.inf) if lo == np.inf else (rng >= lo) & (rng < hi)
        if m.sum() > 10:
            name = "infinity" if lo == np.inf else f"{lo:g}-{hi:g} m" if hi < 1e9 else f">{lo:g} m"
            by_range[name] = {"n": int(m.sum()), "rms": np.sqrt(np.mean(e[m] ** 2, 0)).round(3).tolist()}
    big = np.mean(np.linalg.norm(e, axis=1) > 3 * pixel_sigma)
    return {
        "matches_used": int(ok.sum()),
        "gross_fraction": float(gross.sum() / max(ok.sum(), 1)),
        "gross_after_absence_fraction": float(np.sum(gross & (gap > 30)) / max(gross.sum(), 1)),
        "core_matches": int(sel.sum()),
        "tracks": int(len(u)),
        "track_length_median": n_med,
        "mean_px": e.mean(0).round(3).tolist(),
        "std_px": e.std(0).round(3).tolist(),
        "robust_std_px": mad.round(3).tolist(),
        "pixel_sigma": pixel_sigma,
        "normalised_error_rms": float(np.sqrt(np.mean((e / pixel_sigma) ** 2))),
        "beyond_3_sigma": float(big),
        "per_track_constant_share": share.round(3).tolist(),
        "autocorrelation": {k: round(v, 3) for k, v in ac.items()},
        "n_eff_over_n_at_median_track": round(n_eff / max(n_med, 1.0), 3),
        "by_age": by_age,
        "by_range": by_range,
        "rays_hitting_terrain": r["hit_fraction"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("flights", nargs="+")
    ap.add_argument("--variants", default='{"default": {}}', help="JSON name -> SlamConfig overrides")
    ap.add_argument("--dump-dir", default=None)
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args()
    from jvslam._cache import enable_compilation_cache
    from jvslam.filters import CameraCalibration, SlamConfig
    from jvslam.io import build_replay_steps, read_mcap

    enable_compilation_cache()
    dump_dir = Path(args.dump_dir or "/tmp/jvslam_match_errors")
    dump_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for f in args.flights:
        ds = read_mcap(f)
        calib = CameraCalibration.from_dataset_truth(ds)
        steps = build_replay_steps(ds, t_offset_cam_to_imu=float(calib.t_offset_cam_to_imu))
        for name, kw in json.loads(args.variants).items():
            cfg = SlamConfig().replace(**kw)
            t0 = time.perf_counter()
            out = _run(ds, "truth", cfg, dump_dir / f"{Path(f).stem}-{name.replace(' ', '_')}.pkl")
            r = match_errors(ds, steps, out, calib)
            s = summarise(r, float(cfg.pixel_sigma))
            s.update(flight=Path(f).name, variant=name, seconds=round(time.perf_counter() - t0, 1))
            results.append(s)
            print(json.dumps(s, indent=1))
            np.savez_compressed(dump_dir / f"{Path(f).stem}-{name.replace(' ', '_')}-errors.npz",
                                **{k: v for k, v in r.items() if isinstance(v, np.ndarray)})  # fmt: skip
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
