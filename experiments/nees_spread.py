"""How often does a perfectly consistent filter miss "NEES in its 95 % band >= 80 % of the time"
on ONE flight? (issue 11)

The EKF-SLAM acceptance reads the pose NEES per flight. On these flights the position error is
the GPS receiver's slow Gauss-Markov error (simulator: 2.5 m horizontal / 4.5 m vertical, 90 s
correlation), so a 5-minute flight holds only ~3 independent draws of it and the in-band
fraction of a single flight is itself a noisy number. This measures its spread for a filter
that is consistent *by construction*: the oracle of ``experiments/position_bound.py`` (a linear
Kalman filter with the simulator's own error models that knows the flown shape exactly and
fuses the same GPS fixes and barometer), whose position errors are exactly what its covariance
says. For each simulated flight (frames not rendered; seeds never used for tuning) it reports
the share of steps (after 5 s) with the 3-dof position NEES inside the two-sided 95 % band
(``jvslam.eval.nees_band``), and the aided INS's (``jvslam.filters.run_ins``, defaults, with
its diagonal position covariance) next to it; then the share of flights below 80 % and the pooled fraction.

    nice -n 10 .venv/bin/python experiments/nees_spread.py --seeds $(seq 201 240)
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def in_band(e: np.ndarray, P: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-step NEES of errors ``e`` (N, d) with covariances ``P`` (N, d, d) and whether each
    lies in ``[lo, hi]``."""
    nees = np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])
    return nees, (nees >= lo) & (nees <= hi)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(201, 221)))
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--settle", type=float, default=5.0)
    ap.add_argument("--json", action="store_true", help="print the rows as JSON too")
    a = ap.parse_args()

    from position_bound import oracle_mmse, sim_flight

    from jvslam import enable_compilation_cache
    from jvslam.eval import nees_band
    from jvslam.filters import run_ins

    enable_compilation_cache()
    lo, hi = (float(v) for v in nees_band(3))
    rows = []
    for seed in a.seeds:
        t_wall = time.perf_counter()
        cfg, steps, meas, t, gt, gps_ok, t_fix, p_fix = sim_flight(seed, a.duration)
        sl = t >= t[0] + a.settle
        p_or, P_or = oracle_mmse(
            t, gt.p - gt.p[0], np.asarray(meas.gps_ned, float), gps_ok, p_fix - gt.p[0],
            np.asarray(meas.baro_alt, float), np.asarray(meas.baro_valid, bool), cfg,
            return_cov=True,
        )  # fmt: skip
        n_or, ok_or = in_band(p_or[sl] - gt.p[sl], P_or[sl], lo, hi)
        out = run_ins(steps, meas)
        p_ins = np.asarray(out.mean)[:, 0:3]
        # run_ins returns the posterior variances: the INS's NEES uses the diagonal position
        # covariance (its N / E / D cross terms are small next to the GPS error's variances)
        P_ins = np.eye(3) * np.asarray(out.cov_diag)[:, None, 0:3]
        n_ins, ok_ins = in_band(p_ins[sl] - gt.p[sl], P_ins[sl], lo, hi)
        r = {
            "seed": seed,
            "oracle_in_band": float(np.mean(ok_or)),
            "oracle_below": float(np.mean(n_or < lo)),
            "oracle_above": float(np.mean(n_or > hi)),
            "oracle_mean_nees": float(np.mean(n_or)),
            "ins_in_band": float(np.mean(ok_ins)),
            "ins_below": float(np.mean(n_ins < lo)),
            "ins_above": float(np.mean(n_ins > hi)),
            "ins_mean_nees": float(np.mean(n_ins)),
            "steps": int(np.sum(sl)),
            "wall_s": time.perf_counter() - t_wall,
        }
        rows.append(r)
        print(
            f"seed {seed}: oracle {100 * r['oracle_in_band']:.0f} % in band (mean NEES "
            f"{r['oracle_mean_nees']:.2f}), INS {100 * r['ins_in_band']:.0f} % "
            f"({r['ins_mean_nees']:.2f})  ({r['wall_s']:.0f} s)",
            flush=True,
        )

    print(f"\nPosition NEES (3 dof) in its 95 % band [{lo:.3f}, {hi:.3f}] per flight, "
          f"{a.duration:g} s simulated flights, after {a.settle:g} s")  # fmt: skip
    print("| seed | oracle in band | below | above | mean | INS in band | below | above | mean |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['seed']} | {100 * r['oracle_in_band']:.1f} % | {100 * r['oracle_below']:.1f} % "
            f"| {100 * r['oracle_above']:.1f} % | {r['oracle_mean_nees']:.2f} "
            f"| {100 * r['ins_in_band']:.1f} % | {100 * r['ins_below']:.1f} % "
            f"| {100 * r['ins_above']:.1f} % | {r['ins_mean_nees']:.2f} |"
        )
    for name in ("oracle", "ins"):
        f = np.array([r[f"{name}_in_band"] for r in rows])
        w = np.array([r["steps"] for r in rows])
        print(
            f"{name}: flights below 80 % in band: {int(np.sum(f < 0.8))} of {len(f)} "
            f"({100 * np.mean(f < 0.8):.0f} %); pooled in band {100 * np.sum(f * w) / w.sum():.1f} %; "
            f"per-flight min {100 * f.min():.1f} %, median {100 * np.median(f):.1f} %"
        )
    if a.json:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
