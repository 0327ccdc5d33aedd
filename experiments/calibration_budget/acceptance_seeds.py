# ruff: noqa: E402, I001
"""Issue 12 acceptance on the rendered 60 s flights (docs/calibration.md, "Ten-seed acceptance run").

Per flight: ``calibrate_flight`` end to end with the simulator's TRUE lens (current defaults,
focal fixed; this row's time is the acceptance compute time), then, on the same flow (the flow
does not depend on the lens; the pair fits are redone per lens): the true lens with its focal
scaled to the nominal camera_info's (+2.4 %) and ``refine_focal`` (the focal acceptance: the
only wrong parameter is the one refined), the flight's nominal camera_info, and the nominal
camera_info with ``refine_focal``. Errors against the truth in the file's metadata.

    nice -n 19 python experiments/calibration_budget/acceptance_seeds.py /tmp/h5/seed0{1..9}.mcap /tmp/h5/seed10.mcap

``--attitude-only``: the same end-to-end run with the FC attitude stream (30 ms) instead of
the gyro, true lens only (docs/calibration.md, "Attitude-only telemetry (session 9)").
"""

import argparse
import dataclasses
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("flights", nargs="+", type=Path)
    ap.add_argument("--json", type=Path, default=None, help="append one JSON line per row")
    ap.add_argument("--wait", type=float, default=0.0, help="wait up to S s for a missing flight")
    ap.add_argument("--attitude-only", action="store_true",
                    help="the FC attitude stream instead of the gyro (body='fc_attitude'), true "
                    "lens only: the attitude-only acceptance row")  # fmt: skip
    ap.add_argument("--save-rotations", type=Path, default=None,
                    help="pickle the pair rotations per flight into DIR (attitude_bound.py "
                    "re-runs stages 2-5 on them)")  # fmt: skip
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    from jvslam._cache import enable_compilation_cache

    enable_compilation_cache()  # as `jvslam calibrate flight`

    from jvslam.calibration import calibrate_flight, rotation_error_deg
    from jvslam.calibration._camera_rotation import scaled_camera
    from jvslam.calibration._flight import (
        _body_samples,
        _default_camera,
        calibrate_from_rotations,
        fit_pairs,
    )
    from jvslam.io import read_mcap
    from jvslam.sim import SimConfig, make_camera

    print("| flight | lens | refine focal | pairs used | truth offset ms | offset err ms | "
          "offset std ms | mount err deg | mount std deg | focal err % | flow+pairs s | "
          "estimate s | total s | load |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for path in a.flights:
        t_w = time.time()
        while not path.exists() and time.time() - t_w < a.wait:  # being rendered
            time.sleep(5)
        if not path.exists():
            print(f"{path}: missing", file=sys.stderr)
            continue
        ds = read_mcap(path)
        truth = json.loads(ds.metadata["jvslam.sim.truth"])
        cam_t = make_camera(SimConfig.from_dict(json.loads(ds.metadata["jvslam.sim.config"])))
        cam_n = _default_camera(ds, "camera")
        R_true = np.asarray(truth["R_body_from_cam"]).T
        off_true = truth["t_offset_cam_to_imu"]
        f_true = 0.5 * (truth["intrinsics"]["fx"] + truth["intrinsics"]["fy"])
        f_nom = 0.5 * float(cam_n.intrinsics.fx + cam_n.intrinsics.fy)

        def row(lens: str, focal: bool, r, f0: float, t_flow: float, t_est: float,  # noqa: ANN001
                t_tot: float, path=path, f_true=f_true, off_true=off_true,  # noqa: ANN001
                R_true=R_true) -> None:  # noqa: ANN001  # fmt: skip
            f_err = 100 * (f0 * r.focal_scale / f_true - 1) if focal else float("nan")
            d = {
                "flight": path.stem, "lens": lens, "refine_focal": focal,
                "pairs": f"{r.n_used}/{r.n_pairs}", "offset_true_ms": off_true * 1e3,
                "offset_err_ms": (r.t_offset_cam_to_imu - off_true) * 1e3,
                "offset_std_ms": r.t_offset_std * 1e3,
                "mount_err_deg": rotation_error_deg(r.R_cam_from_body, R_true),
                "mount_std_deg": float(np.degrees(np.max(r.rotation_std))),
                "focal_err_pct": f_err, "flow_s": t_flow, "estimate_s": t_est,
                "total_s": t_tot, "load1": os.getloadavg()[0],
            }  # fmt: skip
            fe = f"{f_err:+.2f}" if focal else "(fixed)"
            fs = f"{t_flow:.1f}" if t_flow == t_flow else ""
            print(f"| {path.stem} | {lens} | {'yes' if focal else 'no'} | {d['pairs']} | "
                  f"{d['offset_true_ms']:+.2f} | {d['offset_err_ms']:+.3f} | "
                  f"{d['offset_std_ms']:.3f} | {d['mount_err_deg']:.3f} | "
                  f"{d['mount_std_deg']:.3f} | {fe} | {fs} | {t_est:.1f} | {t_tot:.1f} | "
                  f"{d['load1']:.1f} |", flush=True)  # fmt: skip
            if a.json is not None:
                with open(a.json, "a") as fh:
                    fh.write(json.dumps(d) + "\n")

        # 1. end to end, true lens, defaults (the acceptance compute time)
        body = "fc_attitude" if a.attitude_only else "gyro"
        t0 = time.perf_counter()
        r = calibrate_flight(ds, camera=cam_t, body=body, keep_rotations=True)
        t_tot = time.perf_counter() - t0
        ts = r.timings_s
        row("true" + (", FC attitude" if a.attitude_only else ""), False, r, f_true,
            ts.get("flow_and_pairs", float("nan")), ts.get("estimate", float("nan")), t_tot)  # fmt: skip
        if a.save_rotations is not None:
            import pickle

            a.save_rotations.mkdir(parents=True, exist_ok=True)
            name = f"{path.stem}_rot.pkl" if a.attitude_only else f"{path.stem}_gyro_rot.pkl"
            with open(a.save_rotations / name, "wb") as fh:
                pickle.dump({"rot": r.rotations, "truth": truth, "offset_err_s":
                             r.t_offset_cam_to_imu - off_true, "t_ref_ns":
                             int(ds.streams["fc_attitude" if a.attitude_only else "imu"].t_ns[0])},
                            fh)  # fmt: skip
        if a.attitude_only:
            continue
        rot = r.rotations
        t_ref = int(ds.streams["imu"].t_ns[0])
        kind, tb, wb = _body_samples(ds, "gyro", t_ref)
        # 2-4. the same flow, other lenses (pair fits redone; their time is "flow+pairs")
        cam_ts = scaled_camera(cam_t, f_nom / f_true)
        for lens, cam, f0, focal in (("true, focal +2.4 %", cam_ts, f_nom, True),
                                     ("nominal", cam_n, f_nom, False),
                                     ("nominal", cam_n, f_nom, True)):  # fmt: skip
            t1 = time.perf_counter()
            fp = fit_pairs(cam, rot.centers, rot.flow, rot.weight, 1.0, None, focal)
            rot_k = dataclasses.replace(rot, phi=fp["phi"], cov=fp["cov"],
                                        dphi_dscale=fp["dphi"] if focal else None,
                                        focal_scale=1.0)  # fmt: skip
            t_fit = time.perf_counter() - t1
            t2 = time.perf_counter()
            rk = calibrate_from_rotations(rot_k, tb, wb, kind, camera=cam, refine_focal=focal)
            t_est = time.perf_counter() - t2
            row(lens, focal, rk, f0, float("nan"), t_est, t_fit + t_est)
            # (pair re-fit time t_fit is inside "total s" for these rows, flow excluded)


if __name__ == "__main__":
    main()
