"""Does the INS EKF beat GPS alone? Position and attitude RMSE over several simulated flights.

The demo reports one flight (seed 7, 30 s). This runs the demo's own scoring
(``jvslam.cli._demo_cmd._run_ins``: the GPS / attitude / baro aided INS over the whole flight,
3-D position RMSE = ATE without alignment after a 5 s settling time, attitude RMSE as evo's
APE rotation angle, via jvslam.eval) on flights of other seeds and durations, next to GPS
alone and the flight controller's own attitude on the same flights. Frames are never rendered
(the INS does not use them: ``simulate_flight`` renders lazily), so a flight costs seconds.

    nice -n 10 python experiments/ins_seeds.py --seeds 0 1 2 3 4 --duration 30 60
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--duration", type=float, nargs="+", default=[30.0, 60.0])
    ap.add_argument("--profile", default="fixed-wing", choices=("fixed-wing", "quadcopter"))
    a = ap.parse_args()

    from jvslam import enable_compilation_cache
    from jvslam.cli._demo_cmd import _run_ins
    from jvslam.io import build_replay_steps
    from jvslam.sim import SimConfig, simulate_flight

    enable_compilation_cache()
    rows = []
    for dur in a.duration:
        for seed in a.seeds:
            t0 = time.perf_counter()
            ds = simulate_flight(SimConfig(duration_s=dur, seed=seed, profile=a.profile))
            steps = build_replay_steps(ds)
            res, _ = _run_ins(ds, steps, quiet=True)
            r = {
                "seed": seed,
                "duration_s": dur,
                "ins_m": res["position_rmse_m"]["ins"],
                "gps_m": res["position_rmse_m"]["gps"],
                "ins_axis": res["position_rmse_axis_m"]["ins_ned"],
                "gps_axis": res["position_rmse_axis_m"]["gps_ned"],
                "ins_deg": res["attitude_rmse_deg"]["ins"],
                "fc_deg": res["attitude_rmse_deg"]["flight_controller"],
                "in3s": res["position_within_3sigma"],
                "wall_s": time.perf_counter() - t0,
            }
            rows.append(r)
            print(
                f"seed {seed} {dur:g} s: INS {r['ins_m']:.2f} m vs GPS {r['gps_m']:.2f} m, "
                f"attitude {r['ins_deg']:.2f} vs FC {r['fc_deg']:.2f} deg ({r['wall_s']:.0f} s)",
                flush=True,
            )

    print(f"\nprofile {a.profile}; position RMSE = ATE (3-D, no alignment, after 5 s)")
    print(
        "| seed | flight s | INS m | GPS m | INS / GPS | INS N/E/D m | GPS N/E/D m | "
        "INS att deg | FC att deg | INS / FC | in 3 sigma |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ia = "/".join(f"{v:.2f}" for v in r["ins_axis"])
        ga = "/".join(f"{v:.2f}" for v in r["gps_axis"])
        print(
            f"| {r['seed']} | {r['duration_s']:g} | {r['ins_m']:.2f} | {r['gps_m']:.2f} | "
            f"{r['ins_m'] / r['gps_m']:.2f} | {ia} | {ga} | {r['ins_deg']:.2f} | "
            f"{r['fc_deg']:.2f} | {r['ins_deg'] / r['fc_deg']:.2f} | {100 * r['in3s']:.0f} % |"
        )
    for dur in a.duration:
        sel = [r for r in rows if r["duration_s"] == dur]
        ratio = np.array([r["ins_m"] / r["gps_m"] for r in sel])
        att = np.array([r["ins_deg"] / r["fc_deg"] for r in sel])
        print(
            f"{dur:g} s flights: INS better than GPS on {int((ratio < 1).sum())} of {len(sel)} "
            f"seeds (INS/GPS median {np.median(ratio):.2f}, range {ratio.min():.2f}-"
            f"{ratio.max():.2f}); attitude better than the FC on {int((att < 1).sum())} of "
            f"{len(sel)} (median ratio {np.median(att):.2f})"
        )


if __name__ == "__main__":
    main()
