"""EKF-SLAM on a flight with its IMU stream removed: the constant-velocity robot (issue 11).

Reads each flight (e.g. ``jvslam simulate --duration 300 --seed 102 --out seed102-300s.mcap``),
drops the ``imu`` stream, and runs :func:`jvslam.pipeline.run_flight` (what ``jvslam run``
does; ``motion_model = "auto"`` picks the constant-velocity robot) once per configuration
variant, printing one JSON line per run: attitude RMSE against the truth and the FC's,
SE(3)-aligned ATE against GPS alone's, NEES in band, lost frames, median step time.

    nice -n 10 .venv/bin/python experiments/slam_without_imu.py seed102-300s.mcap \\
        [--calibration truth] [--variants '{"default": {}, "slow": {"cv_sigma_alpha": 0.5}}']
"""

from __future__ import annotations

import argparse
import dataclasses
import json


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("flights", nargs="+")
    ap.add_argument("--calibration", default="truth",
                    help="'truth', a calibration YAML, or 'flight' (estimated from the flight)")
    ap.add_argument("--variants", default='{"default": {}}',
                    help="JSON: name -> SlamConfig keyword overrides")
    a = ap.parse_args(argv)

    from jvslam.filters import SlamConfig
    from jvslam.io import read_mcap
    from jvslam.pipeline import run_flight

    variants = json.loads(a.variants)
    for path in a.flights:
        ds = read_mcap(path)
        ds = dataclasses.replace(ds, streams={k: v for k, v in ds.streams.items() if k != "imu"})
        for name, kw in variants.items():
            s = run_flight(
                ds,
                calibration=None if a.calibration == "flight" else a.calibration,
                config=SlamConfig(**kw),
                progress=False,
                log=lambda m: None,
            )
            m = s["metrics"]
            print(json.dumps({
                "flight": path,
                "variant": name,
                "motion_model": s["motion_model"],
                "attitude_deg": m["slam"].get("attitude_rmse_deg"),
                "fc_attitude_deg": m.get("flight_controller", {}).get("attitude_rmse_deg"),
                "ate_se3_m": m["slam"]["ate_se3"]["rmse"],
                "gps_ate_se3_m": m.get("gps", {}).get("ate_se3", {}).get("rmse"),
                "nees_in_band": {k: v["inside_band_frac"] for k, v in s["consistency"].items()},
                "lost": s["status"].get("lost"),
                "step_ms_median": s["timings"]["step_ms_median"],
            }), flush=True)


if __name__ == "__main__":
    main()
