"""How rough is the EKF-SLAM replay's NLL in the noise levels? Held-out scores near the truth.

Renders simulated flights (as ``experiments/bench_tune_slam.py``: 32 map slots, truth
calibration) and evaluates the tuning objective (``jvslam.tune.SlamModel``, NLL per step,
attitude / position RMSE after ``--settle`` s) per flight at the simulator's true telemetry
noise levels, at all of them scaled by each ``--scales`` factor, at ``--draws`` random scalings
``U(1 - jitter, 1 + jitter)`` per level, and optionally at ``--values`` (e.g. a tuner's result).
One compilation (the same compiled forward pass for every value set). Prints one table row per
value set; the spread of the truth's neighbourhood says which NLL differences between value
sets are a ranking and which are the replay's chaos (docs/tuning.md, session 15).

    python experiments/slam_nll_roughness.py --seeds 10 11
    python experiments/slam_nll_roughness.py --values 0.224,0.269,0.0827,0.159,0.239
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_tune_slam import PARAMS  # noqa: E402 - the levels that benchmark tunes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[10, 11])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--settle", type=float, default=5.0)
    ap.add_argument("--capacity", type=int, default=32)
    ap.add_argument("--scales", type=float, nargs="*", default=[0.97, 1 / 0.97, 0.9, 1 / 0.9])
    ap.add_argument("--draws", type=int, default=3)
    ap.add_argument("--jitter", type=float, default=0.05)
    ap.add_argument("--values", default=None,
                    help=f"comma list of {', '.join(PARAMS)} to score too")
    a = ap.parse_args()

    import jax
    from bench_tune import true_values
    from bench_tune_slam import flights

    from jvslam._cache import enable_compilation_cache
    from jvslam.filters import SlamConfig
    from jvslam.sim import SimConfig
    from jvslam.tune import Loss, SlamModel, evaluate, make_objective, slam_param_set

    enable_compilation_cache()
    cfg = SlamConfig(map_capacity=a.capacity)
    truth_all = true_values(SimConfig(seed=0, duration_s=a.duration))
    truth = {k: truth_all[k] for k in PARAMS}
    init = {k: v for k, v in truth_all.items() if k in slam_param_set(cfg).names}
    pset = slam_param_set(cfg, initial=init, tune=list(PARAMS))
    model = SlamModel(cfg, chunk=32)
    loss = Loss.named("nll")
    with jax.enable_x64(True):
        obj = make_objective(model, pset, loss)
    print(f"rendering {len(a.seeds)} flights of {a.duration:g} s", flush=True)
    fls = flights(a.seeds, a, cfg)

    sets = {"truth": truth}
    for f in a.scales:
        sets[f"truth x {f:.3f}"] = {k: v * f for k, v in truth.items()}
    rng = np.random.default_rng(0)
    for i in range(a.draws):
        sets[f"truth x U({1 - a.jitter:g}, {1 + a.jitter:g}) #{i}"] = {
            k: v * rng.uniform(1 - a.jitter, 1 + a.jitter) for k, v in truth.items()
        }
    if a.values:
        sets["--values"] = dict(zip(PARAMS, (float(x) for x in a.values.split(",")), strict=True))

    cols = " | ".join(f"seed {s} NLL/step, att deg, pos m" for s in a.seeds)
    print(f"\n| values | {cols} |")
    print("|---|" + "---|" * len(a.seeds))
    nll = {}
    for name, vals in sets.items():
        cells = []
        for s, fl in zip(a.seeds, fls, strict=True):
            v, m = evaluate([fl], pset, vals, model=model, loss=loss, objective=obj)
            if name != "--values":
                nll.setdefault(s, []).append(v)
            cells.append(f"{v:.3f}, {m['attitude_rmse_deg']:.3f}, {m['position_rmse_m']:.3f}")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    for s in a.seeds:
        x = np.asarray(nll[s])
        print(f"seed {s}: NLL/step over the truth's neighbourhood {x.min():.3f} .. {x.max():.3f} "
              f"(spread {x.max() - x.min():.3f})")


if __name__ == "__main__":
    main()
