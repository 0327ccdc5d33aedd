# ruff: noqa: E402, I001
"""Stage-1 settings of the flight calibration against its accuracy (docs/calibration.md,
"Runtime"): frame step (pairs k frames apart), flow window levels, flow LM iterations.

Per flight and variant: the flow and pair rotations (true lens, and the flight's nominal
camera_info lens on the same flow), then stages 2-5 (``calibrate_from_rotations``, gyro):
time offset and mount rotation errors against the simulator's truth, and the stage-1 time.
The first variant listed also pays the compilation: list the reference first and twice to
compare warm timings. Rotations are cached under ``--out`` (default the jvslam cache).

    nice -n 10 python experiments/calibration_budget/speed_variants.py /tmp/h5/seed01.mcap \\
        --variants "1:5:6,6,5,4,4,4" "2:5:6,6,5,4,4,4" "1:4:6,6,5,4,4,4"
"""
import argparse
import json
import pickle
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scratch import load_sim_flight  # noqa: E402


def main() -> None:
    from jvslam._cache import cache_dir

    ap = argparse.ArgumentParser()
    ap.add_argument("flights", nargs="+", type=Path)
    ap.add_argument("--variants", nargs="+", default=["1:5:6,6,5,4,4,4", "2:5:6,6,5,4,4,4"],
                    help="STEP:LEVELS:ITERS (ITERS coarsest first)")  # fmt: skip
    ap.add_argument("--window", default=None, metavar="T0:T1")
    ap.add_argument("--focal", action="store_true", help="also nominal lens + --refine-focal")
    ap.add_argument("--out", type=Path, default=cache_dir() / "calibration_budget")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    warnings.simplefilter("ignore")
    from jvslam.calibration import rotation_error_deg
    from jvslam.calibration._flight import (
        _body_samples,
        calibrate_from_rotations,
        camera_rotations,
        fit_pairs,
    )

    rows = []
    for path in a.flights:
        ds, cam_true, cam_nom, R_true, _, t_ref = load_sim_flight(path)
        truth = json.loads(ds.metadata["jvslam.sim.truth"])
        images = ds.images["camera"]
        idx = np.arange(len(images))
        if a.window:
            w0, w1 = (float(x) for x in a.window.split(":"))
            rel = (images.t_ns - images.t_ns[0]) * 1e-9
            idx = idx[(rel >= w0) & (rel <= w1)]
        kind, tb, wb = _body_samples(ds, "gyro", t_ref)
        for v in a.variants:
            step, levels, its = v.split(":")
            step, levels = int(step), int(levels)
            its = tuple(int(x) for x in its.split(","))
            t = time.perf_counter()
            rot = camera_rotations(images, cam_true, t_ref, idx[::step], levels, gn_iters=its,
                                   focal_derivative=False)  # fmt: skip
            t_flow = time.perf_counter() - t
            t = time.perf_counter()
            nom = fit_pairs(cam_nom, rot.centers, rot.flow, rot.weight, derivative=False)
            t_fit = time.perf_counter() - t
            rot_nom = type(rot)(**{**rot.__dict__, "phi": nom["phi"], "cov": nom["cov"]})
            tag = f"{path.stem}_{v.replace(':', '_').replace(',', '')}_{a.window or 'all'}"
            with open(a.out / f"{tag}.pkl", "wb") as f:
                pickle.dump({"rot": rot, "nom": nom}, f)
            cases = [("true", rot, False), ("nominal", rot_nom, False)]
            if a.focal:
                cases.append(("nominal+focal", rot_nom, True))
            for lens, r_in, focal in cases:
                t = time.perf_counter()
                try:
                    r = calibrate_from_rotations(r_in, tb, wb, kind, camera=cam_nom,
                                                 refine_focal=focal)  # fmt: skip
                except Exception as e:  # noqa: BLE001 - reported
                    print(path.stem, v, lens, "error", e, flush=True)
                    continue
                rows.append({
                    "flight": path.stem, "variant": v, "lens": lens,
                    "pairs": f"{r.n_used}/{r.n_pairs}",
                    "offset_err_ms": (r.t_offset_cam_to_imu - truth["t_offset_cam_to_imu"]) * 1e3,
                    "offset_std_ms": r.t_offset_std * 1e3,
                    "mount_err_deg": rotation_error_deg(r.R_cam_from_body, R_true),
                    "mount_std_deg": float(np.degrees(np.max(r.rotation_std))),
                    "focal_err_pct": 100 * (float(cam_nom.intrinsics.fx) * r.focal_scale
                                            / float(cam_true.intrinsics.fx) - 1),
                    "flow_and_fit_s": t_flow, "nominal_refit_s": t_fit,
                    "estimate_s": time.perf_counter() - t,
                })  # fmt: skip
                print(json.dumps(rows[-1], default=float), flush=True)
    keys = list(rows[0]) if rows else []
    print("| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k])
                                for k in keys) + " |")  # fmt: skip


if __name__ == "__main__":
    main()
