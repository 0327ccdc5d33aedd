"""Sub-pixel precision of the full-frame flow on aerial pairs with exact ground truth (issue 14).

Median and mean EPE at jvslam's finest window centres for jvslam ``hierarchical_flow``
(defaults and the variants named by ``--variants``), ``cv2`` PyrLK (21x21, 3 levels) and DIS
MEDIUM / FAST, per pair and pooled, with ratios to PyrLK and DIS MEDIUM in the same run; and the
diagnostic for the interpolation bias: the signed x/y error of each method binned by the
fractional part of the true flow (a bias that depends on it is the "pixel locking" of matching
on an interpolated image).

Pairs: the benchmark's aerial ones (``sim``, ``sim-lowc`` of seed 0, ``gopro-warp``,
``gopro-warp-lowc``, ``procedural-lowc``) and the held-out simulator pairs of
``experiments/bench_flow.py`` (seeds 1, 2, 3, 2 pairs each, normal and low contrast). Rendered
pairs are cached in ``--cache`` (npz) because the simulator takes minutes at load.

    nice -n 10 .venv/bin/python experiments/flow_precision.py [--variants default,iters2]
        [--cache /tmp/jvslam_flow_pairs] [--supersample 1] [--bias]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault(
    "JVSLAM_SHARED_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data")
)

import numpy as np  # noqa: E402

#: variant name -> FlowConfig keyword overrides
VARIANTS: dict[str, dict] = {
    "default": {},
    "lock": {"lock_correction": True},
    "iters2": {"gn_iters": (6, 6, 5, 4, 2, 2)},
    "iters3": {"gn_iters": (6, 6, 5, 4, 2, 3)},
    "iters5": {"gn_iters": (6, 6, 5, 4, 3, 5)},
    "nofinal": {"gn_final_step": False},
    "nofinal-iters3": {"gn_final_step": False, "gn_iters": (6, 6, 5, 4, 2, 3)},
    "fa": {"gn_variant": "forward_additive"},
    "fa-iters3": {"gn_variant": "forward_additive", "gn_iters": (6, 6, 5, 4, 2, 3)},
    "fw26": {"fine_window": (26, 19)},
    "tol0": {"gn_tol": 1e-6, "gn_iters": (6, 6, 5, 4, 2, 3)},
}


def load_pairs(cache: Path, held_out: bool, supersample: int = 3) -> list:
    """The aerial pairs (cached as npz under ``cache``); simulator frames rendered
    ``supersample`` x ``supersample`` (3: the benchmark's; 1: one ray per pixel, as in the
    flight files of ``jvslam simulate`` and the demo)."""
    from jvslam.sim import _footage as syn

    cache.mkdir(parents=True, exist_ok=True)

    def cached(tag: str, make):  # noqa: ANN001, ANN202
        f = cache / f"{tag}.npz"
        if f.exists():
            z = np.load(f, allow_pickle=False)
            return [
                syn.FlowPair(
                    z[f"img0_{i}"],
                    z[f"img1_{i}"],
                    z[f"flow_{i}"],
                    z[f"valid_{i}"],
                    str(z[f"name_{i}"]),
                )  # fmt: skip
                for i in range(int(z["n"]))
            ]
        ps = make()
        np.savez_compressed(
            f,
            n=len(ps),
            **{
                f"{k}_{i}": getattr(p, k)
                for i, p in enumerate(ps)
                for k in ("img0", "img1", "flow", "valid", "name")
            },  # fmt: skip
        )
        return ps

    ss = "" if supersample == 3 else f"_ss{supersample}"
    out = []
    for p in cached(f"sim_seed0{ss}", lambda: syn.simulator_pairs(supersample=supersample)[0]):
        out.append(dataclasses.replace(p, name=p.name))
    warp = syn.real_warp_pair("gopro", 60)
    if warp is not None:
        out += [warp, syn.low_contrast(warp, 0.2, 2.0, seed=1)]
    out.append(syn.low_contrast(syn.procedural_pair(0), 0.2, 2.0, seed=2))
    if held_out:
        for seed in (1, 2, 3):
            ps = cached(
                f"sim_seed{seed}{ss}",
                lambda s=seed: syn.simulator_pairs(n_pairs=2, seed=s, supersample=supersample)[0],
            )
            for i, p in enumerate(ps):
                out.append(dataclasses.replace(p, name=f"held-{p.name}-s{seed}-{i // 2}"))
    return out


def opencv(pair, pts: np.ndarray) -> dict[str, np.ndarray]:  # noqa: ANN001
    import cv2

    from jvslam.flow._flo import sample_dense

    g0 = cv2.cvtColor(pair.img0, cv2.COLOR_RGB2GRAY)
    g1 = cv2.cvtColor(pair.img1, cv2.COLOR_RGB2GRAY)
    p0 = pts.reshape(-1, 1, 2).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p1, _, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, winSize=(21, 21), maxLevel=2,
                                        criteria=crit)  # fmt: skip
    out = {"cv2 PyrLK": (p1 - p0).reshape(-1, 2).astype(np.float64)}
    for name, preset in (("cv2 DIS MEDIUM", cv2.DISOPTICAL_FLOW_PRESET_MEDIUM),
                         ("cv2 DIS FAST", cv2.DISOPTICAL_FLOW_PRESET_FAST)):  # fmt: skip
        f = cv2.DISOpticalFlow_create(preset).calc(g0, g1, None)
        out[name] = sample_dense(f, pts).astype(np.float64)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", default="default")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/jvslam_flow_pairs"))
    ap.add_argument("--no-held-out", action="store_true")
    ap.add_argument("--supersample", type=int, default=3, help="simulator rendering (1 = flights)")
    ap.add_argument("--bias", action="store_true", help="print the error vs frac(true flow)")
    ap.add_argument(
        "--time", type=int, default=0, help="also time the variants on gopro-warp (N rounds)"
    )
    args = ap.parse_args(argv)

    import jax

    from jvslam.flow import FlowConfig, hierarchical_flow
    from jvslam.flow._flo import sample_dense, sample_valid

    pairs = load_pairs(args.cache, not args.no_held_out, args.supersample)
    variants = [v for v in args.variants.split(",") if v]
    errs: dict[str, dict[str, np.ndarray]] = {}  # method -> pair -> (n, 2) signed error
    gts: dict[str, np.ndarray] = {}
    for pair in pairs:
        print(f"# {pair.name}", file=sys.stderr, flush=True)
        centres = None
        for v in variants:
            res = hierarchical_flow(pair.img0, pair.img1, FlowConfig(**VARIANTS[v]))
            jax.block_until_ready(res.flow)
            centres = np.asarray(res.centers, np.float64)
            gt = sample_dense(pair.flow, centres)
            ok = sample_valid(pair.valid, centres)
            flow = np.asarray(res.flow, np.float64)
            errs.setdefault(f"jvslam {v}", {})[pair.name] = (flow - gt)[ok]
        for name, f in opencv(pair, centres.astype(np.float32)).items():
            errs.setdefault(name, {})[pair.name] = (f - gt)[ok]
        gts[pair.name] = gt[ok]

    names = [p.name for p in pairs]
    methods = list(errs)
    if args.time:
        import time

        pair = next(p for p in pairs if p.name == "gopro-warp")
        ts: dict[str, list[float]] = {v: [] for v in variants}
        for _ in range(args.time):  # interleaved rounds
            for v in variants:
                cfg = FlowConfig(**VARIANTS[v])
                t0 = time.perf_counter()
                jax.block_until_ready(hierarchical_flow(pair.img0, pair.img1, cfg).flow)
                ts[v].append((time.perf_counter() - t0) * 1e3)
        base = float(np.median(ts[variants[0]]))
        print(f"time on {pair.name}, {args.time} interleaved rounds (ms median / min, ratio to "
              f"{variants[0]}):")  # fmt: skip
        for v in variants:
            md = float(np.median(ts[v]))
            print(f"  {v}: {md:.1f} / {min(ts[v]):.1f}  {md / base:.3f}")
        print()

    def stat(m: str, ps: list[str]) -> tuple[float, float]:
        e = np.linalg.norm(np.concatenate([errs[m][p] for p in ps]), axis=1)
        return float(np.median(e)), float(e.mean())

    groups = {"benchmark aerial (5 pairs)": [n for n in names if not n.startswith("held")]}
    if any(n.startswith("held") for n in names):
        groups["held-out simulator (12 pairs)"] = [n for n in names if n.startswith("held")]
    groups["all aerial pooled"] = names
    print("| pairs | method | median EPE px | mean EPE px | median / PyrLK | median / DIS MEDIUM "
          "| mean / PyrLK | mean / DIS MEDIUM |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for g, ps in groups.items():
        lk, dm = stat("cv2 PyrLK", ps), stat("cv2 DIS MEDIUM", ps)
        for m in methods:
            md, mn = stat(m, ps)
            print(f"| {g} | {m} | {md:.4f} | {mn:.4f} | {md / lk[0]:.2f} | {md / dm[0]:.2f} | "
                  f"{mn / lk[1]:.2f} | {mn / dm[1]:.2f} |")  # fmt: skip
    print("\nper pair: median / mean EPE px\n")
    print("| pair | " + " | ".join(methods) + " |")
    print("|---|" + "---|" * len(methods))
    for p in names:
        cells = [f"{stat(m, [p])[0]:.3f} / {stat(m, [p])[1]:.3f}" for m in methods]
        print(f"| {p} | " + " | ".join(cells) + " |")
    if args.bias:
        edges = np.linspace(0.0, 1.0, 9)
        print("\nsigned error (px, mean over windows of all pairs) vs frac(true flow), x and y "
              "pooled (err_x binned by frac(gt_x), err_y by frac(gt_y))\n")  # fmt: skip
        print("| method | " + " | ".join(f"{a:.3f}-{b:.3f}" for a, b in zip(edges[:-1], edges[1:],
                                                                          strict=True)) +
              " | amplitude |")  # fmt: skip
        print("|---|" + "---|" * (len(edges) - 1) + "---|")
        fr = np.concatenate([gts[p] for p in names]).ravel() % 1.0
        for m in methods:
            e = np.concatenate([errs[m][p] for p in names]).ravel()
            b = np.digitize(fr, edges[1:-1])
            means = [e[b == k].mean() for k in range(len(edges) - 1)]
            print(f"| {m} | " + " | ".join(f"{x:+.4f}" for x in means) +
                  f" | {(max(means) - min(means)) / 2:.4f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
