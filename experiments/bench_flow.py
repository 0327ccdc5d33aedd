"""Benchmark: jvslam hierarchical RGB template-matching flow vs OpenCV, same frames, same run.

Methods: jvslam ``hierarchical_flow`` (each strategy), ``cv2.calcOpticalFlowPyrLK`` (the window
centres, win 21, 3 levels, greyscale), ``cv2.calcOpticalFlowFarneback`` (0.5, 3, 15, 3, 5, 1.2,
0) and ``cv2.DISOpticalFlow`` ULTRAFAST / FAST / MEDIUM (dense, sampled bilinearly at the window
centres). Every method is evaluated at the same points: the centres of jvslam's finest windows
(1024 on 640x480).

Inputs (those available): Middlebury RubberWhale with dense GT; simulator pairs (normal and
low contrast) if ``jvslam.sim`` provides a renderer; a real GoPro frame warped by 1.5 deg +
(3.2, -1.7) px (normal and 20 % RMS contrast + noise sigma 2); the procedural low-contrast
aerial texture with the same motion.

Reports mean EPE (px), fraction of points with EPE > 1 px, ms per pair (min / median / max over
the timed runs after warm-up; jit compile time separately), a 64-point ``flow_at_points``
timing, ROC AUC of the quality measures for predicting EPE > 1 px, and the targets.

    /work/venv/bin/python experiments/bench_flow.py [--quick] [--json] [--runs N]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")
# the shared data of this checkout (jvslam.sim._footage reads $JVSLAM_SHARED_DATA only)
os.environ.setdefault(
    "JVSLAM_SHARED_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data")
)

import numpy as np  # noqa: E402

C_ORIGINAL_MS = (115.0, 150.0)  # 2012 C++ original, 1 core, full depth (PERF-NOTES)
C_ORIGINAL_EPE = (3.1, 5.6)


@dataclass
class MethodResult:
    name: str
    pair: str
    epe_mean: float
    frac_gt1: float
    n_points: int
    times_ms: list[float]
    compile_ms: float | None = None
    extra: dict = field(default_factory=dict)

    @property
    def t_min(self) -> float:
        return float(np.min(self.times_ms))

    @property
    def t_med(self) -> float:
        return float(np.median(self.times_ms))

    @property
    def t_max(self) -> float:
        return float(np.max(self.times_ms))


def _time(
    fn: Callable[[], object], runs: int, warmup: int = 2, budget_s: float = 30.0
) -> tuple[list[float], object]:
    """Times (ms) of ``runs`` calls after ``warmup`` calls; a method slower than ``budget_s``
    per ``runs`` calls gets fewer runs (at least 3) and one warm-up."""
    out = None
    t_start = time.perf_counter()
    for i in range(warmup):
        out = fn()
        if i == 0 and time.perf_counter() - t_start > budget_s / max(runs, 1):
            break
    ts: list[float] = []
    t_start = time.perf_counter()
    for _ in range(runs):
        t0 = time.perf_counter()
        out = fn()
        ts.append((time.perf_counter() - t0) * 1e3)
        if len(ts) >= 3 and time.perf_counter() - t_start > budget_s:
            break
    return ts, out


def _grey(img: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def opencv_methods() -> dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]]:
    """name -> f(img0_rgb, img1_rgb, points (N, 2) float32) -> flow (N, 2) at the points.
    Greyscale conversion is part of each timed call."""
    import cv2

    from jvslam.flow._flo import sample_dense

    lk_params = dict(
        winSize=(21, 21),
        maxLevel=2,  # 3 pyramid levels
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
    )

    def lk(a: np.ndarray, b: np.ndarray, pts: np.ndarray) -> np.ndarray:
        p0 = pts.reshape(-1, 1, 2).astype(np.float32)
        p1, st, _err = cv2.calcOpticalFlowPyrLK(_grey(a), _grey(b), p0, None, **lk_params)
        return (p1 - p0).reshape(-1, 2)

    def farneback(a: np.ndarray, b: np.ndarray, pts: np.ndarray) -> np.ndarray:
        f = cv2.calcOpticalFlowFarneback(_grey(a), _grey(b), None, 0.5, 3, 15, 3, 5, 1.2, 0)
        return sample_dense(f, pts)

    def dis(preset: int) -> Callable:
        inst = cv2.DISOpticalFlow_create(preset)

        def f(a: np.ndarray, b: np.ndarray, pts: np.ndarray) -> np.ndarray:
            return sample_dense(inst.calc(_grey(a), _grey(b), None), pts)

        return f

    return {
        "cv2 PyrLK (win 21, 3 lv)": lk,
        "cv2 Farneback": farneback,
        "cv2 DIS ULTRAFAST": dis(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST),
        "cv2 DIS FAST": dis(cv2.DISOPTICAL_FLOW_PRESET_FAST),
        "cv2 DIS MEDIUM": dis(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM),
    }


def run_config(pair, cfg, runs: int) -> tuple[object, np.ndarray, np.ndarray, list[float]]:  # noqa: ANN001
    """``hierarchical_flow`` with ``cfg`` on ``pair``: (result, EPE per window, ground truth
    there?, ms of ``runs`` timed calls after one warm-up/compile call)."""
    import jax

    from jvslam.flow import hierarchical_flow
    from jvslam.flow._flo import sample_dense, sample_valid

    res = hierarchical_flow(pair.img0, pair.img1, cfg)
    jax.block_until_ready(res.flow)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(hierarchical_flow(pair.img0, pair.img1, cfg).flow)
        ts.append((time.perf_counter() - t0) * 1e3)
    c = np.asarray(res.centers, np.float64)
    ok = sample_valid(pair.valid, c)
    err = np.linalg.norm(np.asarray(res.flow, np.float64) - sample_dense(pair.flow, c), axis=1)
    return res, err, ok, ts


def load_pairs(quick: bool) -> tuple[list, list[str]]:
    """The benchmark pairs that are available, and notes on the ones that are not."""
    from jvslam.sim import _footage as syn

    pairs, notes = [], []
    mb = syn.middlebury_pair()
    if mb is not None:
        pairs.append(mb)
    else:
        notes.append("Middlebury pair absent (no ../shared/data)")
    sim_pairs, why = syn.simulator_pairs()
    if sim_pairs:
        pairs.extend(sim_pairs)
    else:
        notes.append(f"simulator pairs left out: {why}")
    rw = syn.real_warp_pair("gopro", 60)
    if rw is not None:
        pairs.append(rw)
        pairs.append(syn.low_contrast(rw, 0.2, 2.0, seed=1))
    else:
        notes.append("real-photo warp pairs absent (no ../shared/data)")
    pairs.append(syn.low_contrast(syn.procedural_pair(0), 0.2, 2.0, seed=2))
    return pairs, notes


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """ROC AUC of ``score`` for the positive class ``label`` (Mann-Whitney U, ties averaged)."""
    score = np.asarray(score, np.float64)
    label = np.asarray(label, bool)
    n1, n0 = int(label.sum()), int((~label).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(len(score))
    s = score[order]
    i = 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[i]:
            j += 1
        ranks[order[i : j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return float((ranks[label].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer timed runs (3 instead of 10)")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead")
    ap.add_argument("--json-out", type=Path, default=None, help="also write the JSON to FILE")
    ap.add_argument("--runs", type=int, default=None, help="timed runs per method (default 10)")
    ap.add_argument(
        "--strategies", default=None, help="comma-separated (default: all FlowConfig strategies)"
    )
    ap.add_argument(
        "--sim-seeds",
        default="1,2,3",
        help="simulator seeds for the held-out pooled comparison, 2 pairs each ('' = skip)",
    )
    args = ap.parse_args(argv)
    runs = args.runs or (3 if args.quick else 10)

    import cv2
    import jax

    from jvslam.flow import (
        FlowConfig,
        build_pyramid,
        combined_quality,
        flow_at_points,
        hierarchical_flow,
    )
    from jvslam.flow._flo import sample_dense, sample_valid

    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    pairs, notes = load_pairs(args.quick)
    from jvslam.flow._config import STRATEGIES

    strategies = [s for s in (args.strategies or ",".join(STRATEGIES)).split(",") if s]
    cvm = opencv_methods()
    results: list[MethodResult] = []
    quality_rows: list[dict] = []
    compiled: set[tuple[str, tuple[int, ...]]] = set()
    for pair in pairs:
        log(f"# pair {pair.name} {pair.img0.shape[1]}x{pair.img0.shape[0]}")
        for strat in strategies:
            cfg = FlowConfig(strategy=strat)
            t0 = time.perf_counter()
            res = hierarchical_flow(pair.img0, pair.img1, cfg)
            jax.block_until_ready(res.flow)
            first_ms = (time.perf_counter() - t0) * 1e3
            new_shape = (strat, pair.img0.shape) not in compiled
            compiled.add((strat, pair.img0.shape))

            def run(cfg: FlowConfig = cfg, pair=pair) -> object:  # noqa: ANN001
                r = hierarchical_flow(pair.img0, pair.img1, cfg)
                jax.block_until_ready(r.flow)
                return r

            ts, res = _time(run, runs)
            centers = np.asarray(res.centers, np.float64)
            gt = sample_dense(pair.flow, centers)
            ok = sample_valid(pair.valid, centers)
            err = np.linalg.norm(np.asarray(res.flow, np.float64) - gt, axis=1)
            failed = np.asarray(res.failed, bool)
            mr = MethodResult(
                f"jvslam {strat}",
                pair.name,
                float(err[ok].mean()),
                float((err[ok] > 1).mean()),
                int(ok.sum()),
                ts,
                compile_ms=max(first_ms - float(np.median(ts)), 0.0) if new_shape else None,
                extra={
                    "failed_frac": float(failed.mean()),
                    "epe_not_failed": float(err[ok & ~failed].mean())
                    if (ok & ~failed).any()
                    else float("nan"),
                },
            )
            results.append(mr)
            # The ZNCC is off by default (FlowConfig.zncc): an untimed run computes it.
            res_z = hierarchical_flow(pair.img0, pair.img1, dataclasses.replace(cfg, zncc=True))
            measures = {
                "quality (Hessian)": res.quality,
                "Q2": res.q2,
                "ZNCC": res_z.zncc,
                "median test (neighbours)": -res.median_residual,
                "combined (Hessian, median test)": combined_quality(
                    res.quality, res.median_residual
                ),
            }
            for name, score in measures.items():
                quality_rows.append(
                    {
                        "strategy": strat,
                        "pair": pair.name,
                        "measure": name,
                        "score": np.asarray(score)[ok],
                        "err": err[ok],
                    }
                )
            log(
                f"  {mr.name:28s} EPE {mr.epe_mean:6.3f}  >1px {mr.frac_gt1:6.3f}  "
                f"{mr.t_med:7.2f} ms  (compile {mr.compile_ms or 0:.0f} ms)"
            )
        pts = centers.astype(np.float32)
        for name, fn in cvm.items():
            ts, flow = _time(lambda fn=fn, pair=pair, pts=pts: fn(pair.img0, pair.img1, pts), runs)
            err = np.linalg.norm(np.asarray(flow, np.float64) - gt, axis=1)
            mr = MethodResult(
                name,
                pair.name,
                float(err[ok].mean()),
                float((err[ok] > 1).mean()),
                int(ok.sum()),
                ts,
            )
            results.append(mr)
            log(
                f"  {mr.name:28s} EPE {mr.epe_mean:6.3f}  >1px {mr.frac_gt1:6.3f}  {mr.t_med:7.2f} ms"
            )

    # 64-point flow_at_points on the last pair (pyramids built once, as a tracker would).
    pair = pairs[-1]
    cfg = FlowConfig()
    rng = np.random.default_rng(0)
    h, w = pair.img0.shape[:2]
    pts64 = rng.uniform([40, 40], [w - 40, h - 40], (64, 2)).astype(np.float32)
    gt64 = sample_dense(pair.flow, pts64)
    ok64 = sample_valid(pair.valid, pts64)
    build = jax.jit(
        lambda a, b: (
            build_pyramid(a, cfg.n_levels),
            build_pyramid(b, cfg.n_levels),
        )
    )
    pyr0, pyr1 = jax.block_until_ready(build(pair.img0, pair.img1))
    ts_pyr, _ = _time(lambda: jax.block_until_ready(build(pair.img0, pair.img1)), runs)
    pts_rows = []
    inits = {
        "zero (flow up to ~10 px)": np.zeros((64, 3), np.float32),
        "prediction: truth + U(-2, 2) px": np.concatenate(
            [gt64 + rng.uniform(-2.0, 2.0, gt64.shape), np.zeros((64, 1))], axis=1
        ).astype(np.float32),
    }
    for init_name, init in inits.items():
        t0 = time.perf_counter()
        jax.block_until_ready(flow_at_points(pyr0, pyr1, pts64, init, cfg).flow)
        pts_compile = (time.perf_counter() - t0) * 1e3
        ts_pts, rp = _time(
            lambda init=init: jax.block_until_ready(
                flow_at_points(pyr0, pyr1, pts64, init, cfg).flow
            ),
            max(runs, 10) * 3,
        )
        err64 = np.linalg.norm(np.asarray(rp, np.float64) - gt64, axis=1)[ok64]
        pts_rows.append(
            {
                "init": init_name,
                "ms_min": float(np.min(ts_pts)),
                "ms_med": float(np.median(ts_pts)),
                "ms_max": float(np.max(ts_pts)),
                "compile_ms": max(pts_compile - float(np.median(ts_pts)), 0.0),
                "pyramids_ms_med": float(np.median(ts_pyr)),
                "epe": float(err64.mean()),
                "pair": pair.name,
            }
        )
    pts_row = pts_rows[-1]

    held = held_out_simulator([int(x) for x in args.sim_seeds.split(",") if x.strip()], cvm, log)

    # Quality measures: ROC AUC of (1 - measure) for EPE > 1 px, pooled over pairs, per strategy.
    auc_rows = []
    for strat in strategies:
        for meas in dict.fromkeys(r["measure"] for r in quality_rows):
            rows = [r for r in quality_rows if r["strategy"] == strat and r["measure"] == meas]
            if not rows:
                continue
            s = np.concatenate([r["score"] for r in rows])
            e = np.concatenate([r["err"] for r in rows])
            auc_rows.append(
                {
                    "strategy": strat,
                    "measure": meas,
                    "auc_epe_gt1": auc(-s, e > 1.0),
                    "auc_epe_gt05": auc(-s, e > 0.5),
                    "n": int(len(e)),
                    "n_pos": int((e > 1).sum()),
                }
            )

    targets = evaluate_targets(results, pts_row, strategies, held)
    if args.json or args.json_out:
        doc = {
            "device": "cpu" if jax.default_backend() == "cpu" else jax.default_backend(),
            "opencv": cv2.__version__,
            "jax": jax.__version__,
            "runs": runs,
            "notes": notes,
            "results": [
                dict(
                    method=r.name,
                    pair=r.pair,
                    epe_mean=r.epe_mean,
                    frac_epe_gt1=r.frac_gt1,
                    n_points=r.n_points,
                    ms_min=r.t_min,
                    n_runs=len(r.times_ms),
                    ms_med=r.t_med,
                    ms_max=r.t_max,
                    compile_ms=r.compile_ms,
                    **r.extra,
                )
                for r in results
            ],
            "flow_at_points_64": pts_rows,
            "held_out_simulator": held,
            "quality_auc": auc_rows,
            "targets": targets,
        }
        doc = _finite(doc)
        if args.json_out:
            args.json_out.write_text(json.dumps(doc, indent=2, allow_nan=False))
        if args.json:
            json.dump(doc, sys.stdout, indent=2, allow_nan=False)
            print()
            return 0
    print_tables(results, pts_rows, auc_rows, targets, notes, runs, held)
    return 0


def held_out_simulator(seeds: list[int], cvm: dict, log: Callable) -> dict:
    """``jvslam gauss_newton`` (defaults) and the OpenCV methods on simulator pairs other than
    the benchmark's (2 consecutive pairs per seed, normal and low contrast), EPE pooled over
    the pairs and per pair: one pair decides little (windows near the horizon dominate)."""
    if not seeds:
        return {}
    import jax

    from jvslam.flow import FlowConfig, hierarchical_flow
    from jvslam.flow._flo import sample_dense, sample_valid
    from jvslam.sim import _footage as syn

    errs: dict[str, dict[str, list[np.ndarray]]] = {}
    for seed in seeds:
        pairs, why = syn.simulator_pairs(n_pairs=2, seed=seed)
        if not pairs:
            return {"skipped": why}
        for pair in pairs:
            res = hierarchical_flow(pair.img0, pair.img1, FlowConfig())
            jax.block_until_ready(res.flow)
            c = np.asarray(res.centers, np.float64)
            gt = sample_dense(pair.flow, c)
            ok = sample_valid(pair.valid, c)
            flows = {"jvslam gauss_newton": np.asarray(res.flow, np.float64)}
            for name, fn in cvm.items():
                flows[name] = np.asarray(fn(pair.img0, pair.img1, c.astype(np.float32)))
            for name, f in flows.items():
                e = np.linalg.norm(f - gt, axis=1)[ok]
                errs.setdefault(pair.name, {}).setdefault(name, []).append(e)
            log(
                f"  held-out simulator seed {seed} {pair.name}: jvslam EPE "
                f"{errs[pair.name]['jvslam gauss_newton'][-1].mean():.3f}"
            )
    pooled = {
        kind: {
            name: {
                "epe_mean": float(np.concatenate(es).mean()),
                "frac_epe_gt1": float((np.concatenate(es) > 1).mean()),
                "per_pair": [float(e.mean()) for e in es],
            }
            for name, es in by.items()
        }
        for kind, by in errs.items()
    }
    return {"seeds": seeds, "pairs_per_kind": 2 * len(seeds), "pooled": pooled}


def _finite(x: object) -> object:
    """JSON-safe copy: numpy scalars -> Python, NaN/inf -> None."""
    if isinstance(x, dict):
        return {str(k): _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def evaluate_targets(
    results: list[MethodResult], pts_row: dict, strategies: list[str], held: dict | None = None
) -> list[dict]:
    """The stated targets, each met / missed with the numbers behind it."""
    out = []
    by = {(r.name, r.pair): r for r in results}
    pairs = list(dict.fromkeys(r.pair for r in results))
    lowc = [p for p in pairs if "lowc" in p]
    cv_names = [r.name for r in results if r.name.startswith("cv2")]
    cv_names = list(dict.fromkeys(cv_names))
    for strat in strategies:
        jn = f"jvslam {strat}"
        for p in lowc:
            r = by.get((jn, p))
            if r is None:
                continue
            best_cv = min(by[(c, p)].epe_mean for c in cv_names)
            ratio_ok = all(r.epe_mean <= 0.75 * by[(c, p)].epe_mean for c in cv_names)
            out.append(
                {
                    "target": f"{jn} on {p}: EPE <= 0.5 px and <= 0.75x every OpenCV EPE",
                    "met": bool(r.epe_mean <= 0.5 and ratio_ok),
                    "detail": f"EPE {r.epe_mean:.3f}; best OpenCV {best_cv:.3f} "
                    f"(ratio {r.epe_mean / best_cv:.2f})",
                }
            )
        meds = [by[(jn, p)].t_med for p in pairs if (jn, p) in by and "middlebury" not in p]
        dis = [
            by[("cv2 DIS MEDIUM", p)].t_med
            for p in pairs
            if ("cv2 DIS MEDIUM", p) in by and "middlebury" not in p
        ]
        if meds and dis:
            m, d = float(np.median(meds)), float(np.median(dis))
            out.append(
                {
                    "target": f"{jn} full frame no slower than DIS MEDIUM (640x480)",
                    "met": bool(m <= d),
                    "detail": f"{m:.1f} ms vs {d:.1f} ms ({m / d:.2f}x)",
                }
            )
            out.append(
                {
                    "target": f"{jn} >= 10x faster than the 2012 C++ (115-150 ms)",
                    "met": bool(m <= C_ORIGINAL_MS[0] / 10),
                    "detail": f"{m:.1f} ms: {C_ORIGINAL_MS[0] / m:.1f}-{C_ORIGINAL_MS[1] / m:.1f}x",
                }
            )
    for kind, rows in (held or {}).get("pooled", {}).items():
        if "lowc" not in kind:
            continue
        j = rows["jvslam gauss_newton"]["epe_mean"]
        cvs = {k: v["epe_mean"] for k, v in rows.items() if k.startswith("cv2")}
        worst = max(j / v for v in cvs.values())
        out.append(
            {
                "target": f"jvslam gauss_newton on held-out {kind} (pooled): EPE <= 0.5 px "
                "and <= 0.75x every OpenCV EPE",
                "met": bool(j <= 0.5 and worst <= 0.75),
                "detail": f"EPE {j:.3f}; highest ratio to an OpenCV method {worst:.2f}",
            }
        )
    out.append(
        {
            "target": "64 points flow_at_points < 2 ms",
            "met": bool(pts_row["ms_med"] < 2.0),
            "detail": f"init {pts_row['init']}: median {pts_row['ms_med']:.2f} ms "
            f"(min {pts_row['ms_min']:.2f})",
        }
    )
    return out


def print_tables(
    results: list[MethodResult],
    pts_rows: list[dict],
    auc_rows: list[dict],
    targets: list[dict],
    notes: list[str],
    runs: int,
    held: dict | None = None,
) -> None:
    import platform

    import cv2
    import jax

    print(
        f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"jax {jax.__version__} ({jax.default_backend()}), OpenCV {cv2.__version__}; "
        f"{runs} timed runs after 2 warm-up runs\n"
    )
    for p in dict.fromkeys(r.pair for r in results):
        rows = [r for r in results if r.pair == p]
        print(f"### {p} ({rows[0].n_points} points with ground truth)\n")
        print(
            "| method | mean EPE (px) | EPE > 1 px | ms min | ms median | ms max | runs | "
            "compile ms | failed |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            comp = "" if r.compile_ms is None else f"{r.compile_ms:.0f}"
            comp = comp if comp or not r.name.startswith("jvslam") else "(cached)"
            fail = f"{100 * r.extra['failed_frac']:.1f} %" if "failed_frac" in r.extra else ""
            print(
                f"| {r.name} | {r.epe_mean:.3f} | {r.frac_gt1:.3f} | {r.t_min:.1f} | "
                f"{r.t_med:.1f} | {r.t_max:.1f} | {len(r.times_ms)} | {comp} | {fail} |"
            )
        print()
    print("### flow_at_points, 64 points (pyramids prebuilt)\n")
    print(
        "| initial hypotheses | ms min | ms median | ms max | compile ms | 2 pyramids ms | EPE | pair |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in pts_rows:
        print(
            f"| {r['init']} | {r['ms_min']:.2f} | {r['ms_med']:.2f} | {r['ms_max']:.2f} | "
            f"{r['compile_ms']:.0f} | {r['pyramids_ms_med']:.2f} | {r['epe']:.3f} | {r['pair']} |"
        )
    print()
    if held and "pooled" in held:
        n = held["pairs_per_kind"]
        print(f"### Held-out simulator pairs (seeds {held['seeds']}, {n} pairs per kind)\n")
        print("| pairs | method | mean EPE pooled (px) | EPE > 1 px | mean EPE per pair |")
        print("|---|---|---|---|---|")
        for kind, rows in held["pooled"].items():
            for name, r in rows.items():
                per = " ".join(f"{x:.3f}" for x in r["per_pair"])
                print(
                    f"| {kind} | {name} | {r['epe_mean']:.3f} | {r['frac_epe_gt1']:.3f} | {per} |"
                )
        print()
    elif held:
        print(f"Held-out simulator pairs skipped: {held.get('skipped')}\n")
    if auc_rows:
        print("### Quality measures: ROC AUC for predicting large errors (pooled over pairs)\n")
        print(
            "| strategy | measure | AUC (EPE > 1 px) | AUC (EPE > 0.5 px) | points | EPE > 1 px |"
        )
        print("|---|---|---|---|---|---|")
        for a in auc_rows:
            print(
                f"| {a['strategy']} | {a['measure']} | {a['auc_epe_gt1']:.3f} | "
                f"{a['auc_epe_gt05']:.3f} | {a['n']} | {a['n_pos']} |"
            )
        print()
    print("### Targets\n")
    print("| target | met | numbers |")
    print("|---|---|---|")
    for t in targets:
        print(f"| {t['target']} | {'met' if t['met'] else 'MISSED'} | {t['detail']} |")
    if notes:
        print("\nNotes: " + "; ".join(notes))


if __name__ == "__main__":
    sys.exit(main())
