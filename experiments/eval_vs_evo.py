"""jvslam.eval against evo on the TUM fr1/xyz pair: largest relative difference of each statistic
(rmse, mean, median, std, min, max, sse), as a markdown table.

    python experiments/eval_vs_evo.py [--data ../shared/data/trajectories/tum-fr1-xyz]
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import numpy as np
from evo.core import metrics, sync
from evo.tools import file_interface

from jvslam import eval as je

ROOT = Path(__file__).resolve().parents[1]


def rel_diff(ours: dict, ref: dict) -> float:
    out = 0.0
    for k in je.STAT_NAMES:
        a, b = float(ours[k]), float(ref[k])
        if abs(b) < 1e-12:  # e.g. the min after origin alignment (exactly 0 up to rounding)
            out = max(out, abs(a - b) / 1e-12) if abs(a - b) > 1e-12 else out
            continue
        out = max(out, abs(a - b) / abs(b))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--data", type=Path, default=ROOT.parent / "shared/data/trajectories/tum-fr1-xyz"
    )
    args = ap.parse_args()
    est_f = args.data / "freiburg1_xyz-rgbdslam.txt"
    gt_f = args.data / "freiburg1_xyz-groundtruth.txt"

    ref_e = file_interface.read_tum_trajectory_file(str(gt_f))
    est_e = file_interface.read_tum_trajectory_file(str(est_f))
    ref_e, est_e = sync.associate_trajectories(ref_e, est_e, max_diff=0.01)
    est, gt = je.read_tum(est_f), je.read_tum(gt_f)
    est_m, gt_m = je.associate(est, gt)
    assert np.array_equal(est_m.t, est_e.timestamps) and np.array_equal(gt_m.t, ref_e.timestamps)
    print(
        f"{len(est)} estimated, {len(gt)} ground-truth poses, {len(est_m)} matched "
        "(max_diff 0.01 s), the same pairs as evo\n"
    )

    rows = []
    T = metrics.PoseRelation.translation_part
    A = metrics.PoseRelation.rotation_angle_deg
    for method in ("none", "se3", "sim3", "origin"):
        ee = copy.deepcopy(est_e)
        if method == "se3":
            ee.align(ref_e)
        elif method == "sim3":
            ee.align(ref_e, correct_scale=True)
        elif method == "origin":
            ee.align_origin(ref_e)
        ea, _ = je.align(est_m, gt_m, method)
        cases = [
            ("ATE (APE trans.)", lambda e=ea: je.ate(e, gt_m), lambda: metrics.APE(T)),
            ("APE rotation", lambda e=ea: je.ape_rotation(e, gt_m), lambda: metrics.APE(A)),
        ]
        for delta, unit, ev_unit, allp in (
            (1, "f", metrics.Unit.frames, False),
            (10, "f", metrics.Unit.frames, True),
            (0.1, "m", metrics.Unit.meters, False),
            (0.5, "m", metrics.Unit.meters, True),
        ):
            tag = f"RPE {delta:g} {unit}{' all pairs' if allp else ''}"
            for part, rel in (("trans", T), ("rot", A)):
                cases.append(
                    (
                        f"{tag} {part}",
                        lambda d=delta, u=unit, a=allp, p=part, e=ea: getattr(
                            je.rpe(e, gt_m, d, u, all_pairs=a), p
                        ),
                        lambda d=delta, u=ev_unit, a=allp, r=rel: metrics.RPE(r, d, u, all_pairs=a),
                    )
                )
        for name, ours_f, evo_f in cases:
            ours = ours_f()
            m = evo_f()
            m.process_data((ref_e, ee))
            ref = m.get_all_statistics()
            rows.append(
                (
                    method,
                    name,
                    len(ours.values),
                    len(m.error),
                    ours.stats["rmse"],
                    float(ref["rmse"]),
                    rel_diff(ours.stats, ref),
                )
            )
    print("| align | metric | n (jvslam / evo) | rmse jvslam | rmse evo | max rel. diff, 7 stats |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} / {r[3]} | {r[4]:.9g} | {r[5]:.9g} | {r[6]:.1e} |")
    print(f"\nlargest relative difference over all rows: {max(r[6] for r in rows):.1e}")


if __name__ == "__main__":
    main()
