"""Where ``track_point_templates``' time goes: ablations of one call on the bench_points pair.

Same pair, points, predictions and PyrLK reference as ``experiments/bench_points.py``
(GoPro warp 1.5 deg + (3.2, -1.7) px, prediction = truth + U(-1, 1) px); each variant
changes one thing (levels via the search sigma, the rotated/gathered path via
``point_rectify_deg``, rounds, LM iterations) and is timed standalone (level 0 given, coarser
levels built inside) interleaved with PyrLK; medians of ``--repeats`` rounds, ratio to
PyrLK's median in the same rounds, EPE against the exact flow.

    nice -n 10 .venv/bin/python experiments/points_profile.py [--points 1 64 256] [--repeats 30]

``--floor``: instead, the fixed costs any jitted point tracker pays on this CPU next to
PyrLK's own pieces (one jitted call with a host uint8 frame, uint8 -> float, 1-3-level RGB
pyramids, one ``pyr_down``, cv2 grey conversion and grey pyramid, 1-level LK), medians / minima.

``--trace``: instead, an XLA profiler trace (``jax.profiler.trace``) of ``--repeats`` calls of
``flow_at_points(..., search_cov=sigma^2 I)`` on the uint8 frames (the bench's standalone
row) per N, and the thunks (fusions, dots, conditionals) by self time per call, summed over
XLA's threads (the tracing itself slows small thunks; read the shares, not the sums):

    nice -n 10 .venv/bin/python experiments/points_profile.py --trace --points 64 [--sigma 0.58]
        [--set point_colour=project] [--hlo FILE]

(``--set KEY=VALUE``: FlowConfig replacements, values as Python literals or strings;
``--hlo``: also write the compiled HLO of the traced call.)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault(
    "JVSLAM_SHARED_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data")
)

import numpy as np  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, nargs="+", default=[1, 64, 256])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--floor", action="store_true", help="time the fixed costs only")
    ap.add_argument("--trace", action="store_true", help="XLA profile of the search_cov call")
    ap.add_argument("--sigma", type=float, default=0.58, help="--trace: search std, px")
    ap.add_argument("--top", type=int, default=25, help="--trace: thunks listed")
    ap.add_argument("--set", nargs="*", default=[], help="--trace: FlowConfig KEY=VALUE")
    ap.add_argument("--hlo", type=Path, default=None, help="--trace: write the compiled HLO")
    args = ap.parse_args(argv)
    if args.floor:
        return floor(args.points, args.repeats)
    if args.trace:
        return trace(args.points, args.repeats, args.sigma, args.top, args.set, args.hlo)

    import cv2
    import jax

    import jvslam.flow as F

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_points import load_pair, sample_points

    pair = load_pair()
    img0, img1 = pair.img0, pair.img1
    base = F.FlowConfig()
    variants = {
        "default (sigma 1: 2 levels, rectify 1 deg)": (base, 1.0),
        "1 level (sigma 0.6)": (base, 0.6),
        "no rotated path (rectify 90 deg)": (F.FlowConfig(point_rectify_deg=90.0), 1.0),
        "1 level, no rotated path": (F.FlowConfig(point_rectify_deg=90.0), 0.6),
        "1 round per level": (F.FlowConfig(point_rounds=1), 1.0),
        "1 LM iteration per level": (F.FlowConfig(point_track_iters=(1, 1, 1)), 1.0),
    }
    pyr0 = F.build_pyramid(img0, base.point_levels)
    print(f"pair {pair.name}; load {os.getloadavg()[0]:.1f}", file=sys.stderr)
    out = []
    for n in args.points:
        pts, gt, pred = sample_points(pair, n, 1.0)
        fns = {}
        for name, (cfg, sig) in variants.items():
            tpl = F.extract_point_templates(pyr0, pts, cfg)
            cov = np.tile(np.eye(2, dtype=np.float32) * sig**2, (n, 1, 1))
            f = jax.jit(lambda im, t, p, c, cfg=cfg: F.track_point_templates(
                (F.to_float_image(im),), t, p, c, cfg))  # fmt: skip
            fns[name] = (f, (img1, tpl, pred, cov))
            t0 = time.perf_counter()
            jax.block_until_ready(f(img1, tpl, pred, cov))
            print(f"  N={n} {name}: compiled {time.perf_counter() - t0:.1f} s", file=sys.stderr)

        def lk(pts=pts, pred=pred):  # noqa: ANN202
            g0 = cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY)
            g1 = cv2.cvtColor(img1, cv2.COLOR_RGB2GRAY)
            return cv2.calcOpticalFlowPyrLK(g0, g1, pts[:, None], pred[:, None].copy(),
                                            winSize=(21, 21), maxLevel=2,
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)  # fmt: skip

        times = {k: [] for k in ["PyrLK", *fns]}
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            lk()
            times["PyrLK"].append(time.perf_counter() - t0)
            for k, (f, a) in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(*a))
                times[k].append(time.perf_counter() - t0)
        ref = float(np.median(times["PyrLK"]))
        epe = {"PyrLK": np.linalg.norm(lk()[0][:, 0] - gt, axis=1)}
        for k, (f, a) in fns.items():
            epe[k] = np.linalg.norm(np.asarray(f(*a).xy) - gt, axis=1)
        for k, v in times.items():
            out.append((n, k, 1e3 * float(np.median(v)), 1e3 * float(np.min(v)),
                        float(np.median(v)) / ref, float(np.median(epe[k])),
                        float(np.mean(epe[k]))))  # fmt: skip
    print(f"\nload average {os.getloadavg()[0]:.1f} / {os.cpu_count()} cpus; {args.repeats} "
          f"interleaved rounds; jax {jax.__version__}, OpenCV {cv2.__version__}\n")  # fmt: skip
    print("| points | variant | ms median | ms min | ratio to PyrLK | EPE median | EPE mean |")
    print("|---|---|---|---|---|---|---|")
    for r in out:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.2f} | {r[4]:.2f} | {r[5]:.3f} | "
              f"{r[6]:.3f} |")  # fmt: skip
    return 0


def floor(points: list[int], repeats: int) -> int:
    """Fixed costs of a jitted tracker vs PyrLK's pieces on the bench pair (see the module doc)."""
    import cv2
    import jax
    import jax.numpy as jnp

    import jvslam.flow as F
    from jvslam.flow._pyramid import pyr_down

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_points import load_pair, sample_points

    pair = load_pair()
    img0, img1 = pair.img0, pair.img1
    fl = F.to_float_image(jnp.asarray(img1))
    one = jax.jit(lambda x: x[0, 0])
    tofl = jax.jit(F.to_float_image)
    pyrs = {k: jax.jit(lambda x, k=k: F.build_pyramid(x, k)) for k in (1, 2, 3)}
    down = jax.jit(pyr_down)
    g0, g1 = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (img0, img1))
    fns = {
        "jitted call, host uint8 frame in": lambda: one(img1),
        "uint8 -> float32 RGB (one jitted call)": lambda: tofl(img1),
        **{f"RGB float pyramid, {k} level(s)": (lambda f=f: f(img1)) for k, f in pyrs.items()},
        "one pyr_down, 640x480 RGB float": lambda: down(fl),
        "cv2 RGB -> grey, both frames": lambda: [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)
                                                 for x in (img0, img1)],
        "cv2 grey pyramid (buildOpticalFlowPyramid, 3 levels)": lambda: (
            cv2.buildOpticalFlowPyramid(g1, (21, 21), 2)),
    }  # fmt: skip
    for n in points:
        pts, _, pred = sample_points(pair, n, 1.0)
        for lv in (2, 0):
            fns[f"cv2 LK on grey frames, {n} points, maxLevel {lv}"] = (
                lambda pts=pts, pred=pred, lv=lv: cv2.calcOpticalFlowPyrLK(
                    g0, g1, pts[:, None], pred[:, None].copy(), winSize=(21, 21), maxLevel=lv,
                    flags=cv2.OPTFLOW_USE_INITIAL_FLOW))  # fmt: skip
    for f in fns.values():
        jax.block_until_ready(f())
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(1e3 * (time.perf_counter() - t0))
    print(f"\nload average {os.getloadavg()[0]:.1f} / {os.cpu_count()} cpus; {repeats} "
          f"interleaved rounds; jax {jax.__version__}, OpenCV {cv2.__version__}\n")  # fmt: skip
    print("| piece | ms median | ms min |\n|---|---|---|")
    for k, v in times.items():
        print(f"| {k} | {np.median(v):.3f} | {np.min(v):.3f} |")
    return 0


def trace(points: list[int], repeats: int, sigma: float, top: int, sets: list[str] = (),
          hlo: Path | None = None) -> int:  # fmt: skip
    """Per-thunk self times of the search_cov call from an XLA profiler trace (module doc)."""
    import ast
    import collections
    import dataclasses
    import tempfile

    import jax

    import jvslam.flow as F

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_points import aligned_frame, load_pair, sample_points

    pair = load_pair()
    img0, img1 = aligned_frame(pair.img0), aligned_frame(pair.img1)
    repl = {}
    for kv in sets:
        k, v = kv.split("=", 1)
        try:
            repl[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            repl[k] = v
    cfg = dataclasses.replace(F.FlowConfig(), **repl)
    f = jax.jit(lambda a, b, x, i, c: F.flow_at_points((a,), (b,), x, i, cfg, search_cov=c))
    for n in points:
        pts, _, pred = sample_points(pair, n, 1.0)
        cov = np.tile(np.eye(2, dtype=np.float32) * sigma**2, (n, 1, 1))
        init = np.concatenate([pred - pts, np.zeros((n, 1), np.float32)], 1)
        args = (img0, img1, pts, init, cov)
        if hlo is not None:
            hlo.write_text(f.lower(*args).compile().as_text())
        for _ in range(3):
            jax.block_until_ready(f(*args))
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d):
                for _ in range(repeats):
                    jax.block_until_ready(f(*args))
            fn = next(Path(d).rglob("*.xplane.pb"))
            prof = jax.profiler.ProfileData.from_file(str(fn))
        self_ns: collections.Counter = collections.Counter()
        count: collections.Counter = collections.Counter()
        for plane in prof.planes:
            for line in plane.lines:
                if line.name == "python":
                    continue
                evs = sorted(((e.start_ns, e.start_ns + e.duration_ns, e.name)
                              for e in line.events), key=lambda t: (t[0], -t[1]))  # fmt: skip
                stack: list[list] = []  # [end, name, children's time, duration]
                for s0, e0, name in evs:
                    while stack and stack[-1][0] <= s0:
                        _end, nm, ch, dur = stack.pop()
                        self_ns[nm] += dur - ch
                    if stack:
                        stack[-1][2] += e0 - s0
                    stack.append([e0, name, 0, e0 - s0])
                    count[name] += 1
                for _end, nm, ch, dur in stack:
                    self_ns[nm] += dur - ch
        thunks = {k: v for k, v in self_ns.items() if not k.startswith(("ThunkExecutor", "end:",
                                                                          "Threadpool"))}  # fmt: skip
        total = sum(thunks.values())
        print(f"\nN={n}, sigma {sigma} px, {repeats} traced calls, load {os.getloadavg()[0]:.1f}; "
              f"{sum(count[k] for k in thunks) / repeats:.0f} thunks per call, their self time "
              f"{total / repeats / 1e3:.0f} us per call; executor self time "
              f"{self_ns['ThunkExecutor::Execute'] / repeats / 1e3:.0f} us\n")  # fmt: skip
        print("| thunk | us per call (self) | share of thunks | per call |\n|---|---|---|---|")
        for k, v in sorted(thunks.items(), key=lambda kv: -kv[1])[:top]:
            print(f"| {k} | {v / repeats / 1e3:.1f} | {v / total:.3f} | "
                  f"{count[k] / repeats:.1f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
