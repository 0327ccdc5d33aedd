"""EKF-SLAM acceptance on simulated flights: SLAM next to INS-only, GPS alone and the FC.

For each flight (rendered by ``jvslam simulate``, seeds not used for tuning), runs
:func:`jvslam.pipeline.run_flight` with the recorded calibration (``--calibration truth``) or
with ``--calibration estimate`` (jvslam.calibration) and prints one row per flight:

- ATE after SE(3) alignment (m) of SLAM, INS-only and GPS-only, and the ratios SLAM/GPS and
  SLAM/INS (acceptance: <= 0.5 each);
- attitude RMSE (deg) of SLAM and of the flight controller, ratio (acceptance <= 0.5);
- the fraction of frames whose pose NEES lies inside its 95 % band (acceptance >= 0.8);
- landmarks re-observed from the persistent map (acceptance > 0 on flights with a full circle);
- NaN / divergence status counts, median step time.

Usage::

    python experiments/bench_slam.py FLIGHT.mcap [FLIGHT.mcap ...] [--json out.json]
    python experiments/bench_slam.py --simulate 101,102,103 --duration 300 --dir /tmp/flights
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _simulate(seeds: list[int], duration: float, folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in seeds:
        p = folder / f"seed{s}-{duration:g}s.mcap"
        if not p.exists():
            print(f"simulating seed {s} ({duration:g} s) -> {p}", file=sys.stderr)
            subprocess.run(
                [
                    "jvslam",
                    "simulate",
                    "--duration",
                    str(duration),
                    "--seed",
                    str(s),
                    "--out",
                    str(p),
                ],
                check=True,
            )
        paths.append(p)
    return paths


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("flights", nargs="*", type=Path)
    ap.add_argument("--simulate", default=None, help="comma-separated seeds to render first")
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--dir", type=Path, default=Path("/tmp/jvslam-bench-flights"))
    ap.add_argument("--calibration", default="truth")
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None, help="write each run's outputs under here")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from jvslam.pipeline._run import run_flight

    flights = list(args.flights)
    if args.simulate:
        flights += _simulate([int(s) for s in args.simulate.split(",")], args.duration, args.dir)
    if not flights:
        ap.error("no flights (give files or --simulate)")
    rows = []

    def g(m, name, key):
        return m.get(name, {}).get(key, {}).get("rmse", float("nan"))

    for f in flights:
        t = time.perf_counter()
        s = run_flight(
            f,
            calibration=None if args.calibration == "estimate" else args.calibration,
            config=args.config,
            out_dir=None if args.out is None else args.out / f.stem,
            foxglove=False,
            plots=args.out is not None,
            progress=False,
        )
        m, r = s["metrics"], s["ratios"]
        rows.append(
            {
                "flight": f.name,
                "frames": s["frames"],
                "slam_ate_se3": g(m, "slam", "ate_se3"),
                "ins_ate_se3": g(m, "ins", "ate_se3"),
                "gps_ate_se3": g(m, "gps", "ate_se3"),
                "slam_ate": g(m, "slam", "ate_none"),
                "slam_over_gps": r.get("ate_se3_slam_over_gps"),
                "slam_over_ins": r.get("ate_se3_slam_over_ins"),
                "att_slam": m.get("slam", {}).get("attitude_rmse_deg"),
                "att_fc": m.get("flight_controller", {}).get("attitude_rmse_deg"),
                "att_ratio": r.get("attitude_slam_over_fc"),
                "nees_in_band": s.get("consistency", {}).get("pose", {}).get("inside_band_frac"),
                "reobserved": s["map"].get("n_reobserved"),
                "active_median": s["map"].get("active_median"),
                "nonfinite": s["status"].get("nonfinite_state", 0),
                "step_ms": s["timings"].get("step_ms_median"),
                "wall_s": time.perf_counter() - t,
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr)
    hdr = (
        f"{'flight':28s} {'frames':>6s} {'SLAM':>6s} {'INS':>6s} {'GPS':>6s} {'S/GPS':>6s} "
        f"{'S/INS':>6s} {'attS':>6s} {'attFC':>6s} {'ratio':>6s} {'NEES%':>6s} {'reobs':>6s} "
        f"{'active':>6s} {'ms':>6s}"
    )
    print("ATE after SE(3) alignment (m), attitude RMSE (deg), pose NEES inside 95% band")
    print(hdr)

    def f(v, w=6, p=2):
        return (
            f"{v:{w}.{p}f}"
            if isinstance(v, int | float) and v is not None and np.isfinite(v)
            else " " * (w - 1) + "-"
        )

    for r in rows:
        print(
            f"{r['flight']:28s} {r['frames']:6d} {f(r['slam_ate_se3'])} {f(r['ins_ate_se3'])} "
            f"{f(r['gps_ate_se3'])} {f(r['slam_over_gps'])} {f(r['slam_over_ins'])} "
            f"{f(r['att_slam'])} {f(r['att_fc'])} {f(r['att_ratio'])} "
            f"{f(None if r['nees_in_band'] is None else 100 * r['nees_in_band'], 6, 0)} "
            f"{r['reobserved'] if r['reobserved'] is not None else '-':>6} "
            f"{f(r['active_median'], 6, 0)} {f(r['step_ms'], 6, 1)}"
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
