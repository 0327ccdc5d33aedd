"""Convergence of the original finite-difference descent: steps to reach a stop threshold.

Reproduces the table of the 2012 work (3000 frames of flight footage): mean number of descent
steps per finest window to reach a step length below 1/4, 1/8 and 1/16 px, over all windows and
without the failed descents (those that hit ``max_steps``):

    1/4 px: 8.97 / 9.58    1/8 px: 13.44 / 14.21    1/16 px: 17.59 / 18.70

Input: consecutive simulator frames (:class:`jvslam.sim._footage.SimulatorFootage`: forward
camera over fields, 15 m/s, roll/pitch/yaw rates, every other pair at 20 % contrast + noise)
when ``jvslam.sim`` has a renderer, else a sequence of synthetic pairs
with exact ground truth: GoPro video frames (real photos) and procedural aerial textures, each
warped by a random similarity (rotation up to 2 deg, shift up to 4 px, scale 1 %), half of them
at 20 % RMS contrast + noise sigma 2. Uses as many pairs as fit in ``--budget`` seconds of run
time (default 120 s, compile excluded) unless ``--pairs N`` is given. Writes histograms of the
step counts as PNG (``--out-dir``, default out/flow_convergence, git-ignored).

    /work/venv/bin/python experiments/flow_convergence.py [--pairs N] [--budget S] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
# the shared data of this checkout (jvslam.sim._footage reads $JVSLAM_SHARED_DATA only)
os.environ.setdefault(
    "JVSLAM_SHARED_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data")
)

import numpy as np  # noqa: E402

ORIGINAL = {"1/4": (8.97, 9.58), "1/8": (13.44, 14.21), "1/16": (17.59, 18.70)}
THRESHOLDS = {"1/4": 0.25, "1/8": 0.125, "1/16": 0.0625}


def pair_sequence(seed: int = 0):  # noqa: ANN201 - generator of FlowPair
    """Endless sequence of synthetic pairs with exact ground truth (see module docstring)."""
    from jvslam.sim import _footage as syn

    rng = np.random.default_rng(seed)
    try:
        footage = syn.SimulatorFootage(seed)
    except Exception as e:  # noqa: BLE001 - no simulator: fall back to warped images
        print(f"simulator not used: {type(e).__name__}: {e}", file=sys.stderr)
        footage = None
    k = 0
    while footage is not None:
        try:
            pair = footage.next_pair("sim")
        except Exception as e:  # noqa: BLE001
            print(f"simulator failed: {type(e).__name__}: {e}", file=sys.stderr)
            break
        if k % 2 == 1:
            pair = syn.low_contrast(pair, 0.2, 2.0, seed=k)
        k += 1
        yield pair
    have_real = syn.load_real_image("gopro", 0) is not None
    k = 0
    while True:
        h = syn.random_motion(rng)
        if have_real and k % 2 == 0:
            img = syn.load_real_image("gopro", int(rng.integers(0, 300)))
            pair = syn.warp_pair(img, h, (480, 640), np.eye(3), name="gopro-warp")
        else:
            pair = syn.procedural_pair(int(rng.integers(0, 10_000)), h_01=h)
        if k % 4 >= 2:
            pair = syn.low_contrast(pair, 0.2, 2.0, seed=int(rng.integers(0, 1 << 30)))
        k += 1
        yield pair


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--pairs", type=int, default=None, help="number of frame pairs (default: budget)"
    )
    ap.add_argument("--budget", type=float, default=120.0, help="run-time budget, s (default 120)")
    ap.add_argument("--max-steps", type=int, default=50, help="descent max_steps (default 50)")
    ap.add_argument(
        "--neighbour-levels",
        type=int,
        default=None,
        help="FlowConfig.neighbour_levels (default: FlowConfig's; 0 = own parent only)",
    )
    ap.add_argument("--out-dir", type=Path, default=Path("out/flow_convergence"))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import jax

    from jvslam.flow import FlowConfig, hierarchical_flow
    from jvslam.flow._flo import sample_dense, sample_valid
    from jvslam.viz import plot_histograms

    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    extra = {} if args.neighbour_levels is None else {"neighbour_levels": args.neighbour_levels}
    cfgs = {
        k: FlowConfig(strategy="descent", stop_step=v, max_steps=args.max_steps, **extra)
        for k, v in THRESHOLDS.items()
    }
    # Compile every configuration once on a throw-away pair (compile time is reported apart).
    gen = pair_sequence(0)
    first = next(gen)
    compile_s = {}
    for k, cfg in cfgs.items():
        t0 = time.perf_counter()
        jax.block_until_ready(hierarchical_flow(first.img0, first.img1, cfg).flow)
        compile_s[k] = time.perf_counter() - t0
    steps = {k: [] for k in cfgs}
    failed = {k: [] for k in cfgs}
    epe = {k: [] for k in cfgs}
    names: list[str] = []
    t_run = 0.0
    pairs = [first]
    while True:
        n_done = len(names)
        if args.pairs is not None and n_done >= args.pairs:
            break
        if args.pairs is None and n_done > 0 and t_run * (n_done + 1) / n_done > args.budget:
            break
        pair = pairs.pop() if pairs else next(gen)
        t0 = time.perf_counter()
        for k, cfg in cfgs.items():
            res = hierarchical_flow(pair.img0, pair.img1, cfg)
            jax.block_until_ready(res.flow)
            c = np.asarray(res.centers, np.float64)
            ok = sample_valid(pair.valid, c)
            e = np.linalg.norm(np.asarray(res.flow) - sample_dense(pair.flow, c), axis=1)
            steps[k].append(np.asarray(res.n_steps)[ok])
            failed[k].append(np.asarray(res.failed, bool)[ok])
            epe[k].append(e[ok])
        t_run += time.perf_counter() - t0
        names.append(pair.name)
        log(f"pair {len(names):3d} {pair.name:18s} {t_run:6.1f} s")

    rows = []
    for k in cfgs:
        s = np.concatenate(steps[k]).astype(np.float64)
        f = np.concatenate(failed[k])
        e = np.concatenate(epe[k])
        rows.append(
            {
                "threshold": k,
                "mean_steps_all": float(s.mean()),
                "mean_steps_not_failed": float(s[~f].mean()) if (~f).any() else float("nan"),
                "failed_frac": float(f.mean()),
                "epe_mean": float(e.mean()),
                "epe_not_failed": float(e[~f].mean()) if (~f).any() else float("nan"),
                "original": ORIGINAL[k],
                "n_windows": int(len(s)),
                "compile_s": compile_s[k],
            }
        )
    args.out_dir.mkdir(parents=True, exist_ok=True)
    bins = np.arange(0, args.max_steps + 2) - 0.5
    hist_all = plot_histograms(
        args.out_dir / "descent_steps_all.png",
        {f"stop {k} px": np.concatenate(steps[k]) for k in cfgs},
        "descent steps (finest level)",
        bins,
        title=f"descent steps per window, all windows ({len(names)} pairs)",
    )
    hist_ok = plot_histograms(
        args.out_dir / "descent_steps_not_failed.png",
        {f"stop {k} px": np.concatenate(steps[k])[~np.concatenate(failed[k])] for k in cfgs},
        "descent steps (finest level)",
        bins,
        title=f"descent steps per window, failed descents excluded ({len(names)} pairs)",
    )
    kinds = sorted(set(names))
    summary = {
        "n_pairs": len(names),
        "pair_kinds": {n: names.count(n) for n in kinds},
        "run_s": t_run,
        "rows": rows,
        "histograms": [str(hist_all), str(hist_ok)],
        "backend": jax.default_backend(),
    }
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
        return 0
    print(
        f"\n{len(names)} pairs ({', '.join(f'{n} x{names.count(n)}' for n in kinds)}), "
        f"{t_run:.0f} s run time, max_steps {args.max_steps}; steps counted at the finest level\n"
    )
    print(
        "| stop threshold | mean steps, all windows | mean steps, failed excluded | failed | "
        "EPE all (px) | EPE not failed | original (3000 frames) |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        o = r["original"]
        print(
            f"| {r['threshold']} px | {r['mean_steps_all']:.2f} | {r['mean_steps_not_failed']:.2f} | "
            f"{100 * r['failed_frac']:.1f} % | {r['epe_mean']:.3f} | {r['epe_not_failed']:.3f} | "
            f"{o[0]:.2f} / {o[1]:.2f} |"
        )
    print(f"\nhistograms: {hist_all}, {hist_ok}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
