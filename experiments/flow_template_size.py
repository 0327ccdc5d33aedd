"""Template size against accuracy and time: ``FlowConfig.window`` / ``fine_window``.

Runs ``hierarchical_flow`` with the default 20x15 templates and with larger, overlapping
templates on the finest level only (``fine_window``) or on every level (``window``), on the
pairs of ``bench_flow.py`` (plus, with ``--held-out``, the 12 held-out simulator pairs of
seeds 1-3), with PyrLK and DIS MEDIUM on the same frames in the same run, and prints mean EPE
per pair, the EPE pooled per pair kind, the ratio to the best OpenCV method on the
low-contrast kinds, and the median ms per pair (relative to the default in the same run).

    /work/venv/bin/python experiments/flow_template_size.py [--runs N] [--held-out] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

VARIANTS: dict[str, dict] = {
    "default (20x15)": {},
    "fine_window (24, 17)": {"fine_window": (24, 17)},
    "fine_window (26, 19)": {"fine_window": (26, 19)},
    "fine_window (28, 21)": {"fine_window": (28, 21)},
    "window (24, 17)": {"window": (24, 17)},
}
OPENCV = ("cv2 PyrLK (win 21, 3 lv)", "cv2 DIS MEDIUM")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="timed runs per variant and pair")
    ap.add_argument("--held-out", action="store_true", help="add the held-out simulator pairs")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead")
    args = ap.parse_args(argv)

    from bench_flow import load_pairs, opencv_methods, run_config

    from jvslam.flow import FlowConfig
    from jvslam.flow._flo import sample_dense, sample_valid
    from jvslam.sim import _footage as syn

    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    pairs, notes = load_pairs(quick=True)
    if args.held_out:
        for seed in (1, 2, 3):
            more, why = syn.simulator_pairs(n_pairs=2, seed=seed)
            pairs += [p for p in more]
            if not more:
                notes.append(f"held-out simulator pairs left out: {why}")
    cvm = {k: v for k, v in opencv_methods().items() if k in OPENCV}
    errs: dict[str, dict[str, list[np.ndarray]]] = {}
    times: dict[str, dict[str, list[float]]] = {}
    for pair in pairs:
        pts = None
        for name, kw in VARIANTS.items():
            res, e, ok, ts = run_config(pair, FlowConfig(**kw), args.runs)
            pts = np.asarray(res.centers, np.float64)
            errs.setdefault(name, {}).setdefault(pair.name, []).append(e[ok])
            times.setdefault(name, {}).setdefault(pair.name, []).append(float(np.median(ts)))
        ok = sample_valid(pair.valid, pts)
        for name, fn in cvm.items():
            f = np.asarray(fn(pair.img0, pair.img1, pts.astype(np.float32)), np.float64)
            e = np.linalg.norm(f - sample_dense(pair.flow, pts), axis=1)
            errs.setdefault(name, {}).setdefault(pair.name, []).append(e[ok])
        log(
            f"{pair.name:16s} "
            + "  ".join(
                f"{n.split(' (')[0][:11]} {errs[n][pair.name][-1].mean():.3f}" for n in errs
            )
        )
    kinds = list(errs[next(iter(VARIANTS))].keys())
    pooled = {n: {k: float(np.concatenate(by[k]).mean()) for k in kinds} for n, by in errs.items()}
    base_ms = {k: np.median(times["default (20x15)"][k]) for k in kinds}
    rel_ms = {
        n: float(np.median([np.median(times[n][k]) / base_ms[k] for k in kinds])) for n in VARIANTS
    }
    ms = {n: float(np.median([np.median(times[n][k]) for k in kinds])) for n in VARIANTS}
    if args.json:
        out = {"pooled_epe": pooled, "ms_median": ms, "time_vs_default": rel_ms, "notes": notes}
        json.dump(out, sys.stdout, indent=2)
        print()
        return 0
    low = [k for k in kinds if k.endswith("lowc")]
    print("\nMean EPE (px) pooled per pair kind; last columns: worst ratio to the best OpenCV")
    print("method on the low-contrast kinds, and time per pair relative to the default.\n")
    print("| variant | " + " | ".join(kinds) + " | low-contrast ratio | time |")
    print("|---|" + "---|" * (len(kinds) + 2))
    for n in errs:
        ratio = max(pooled[n][k] / min(pooled[c][k] for c in OPENCV) for k in low) if low else 0
        t = f"x{rel_ms[n]:.2f} ({ms[n]:.1f} ms)" if n in VARIANTS else ""
        cells = " | ".join(f"{pooled[n][k]:.3f}" for k in kinds)
        print(f"| {n} | {cells} | {ratio:.2f} | {t} |")
    if notes:
        print("\nNotes: " + "; ".join(notes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
