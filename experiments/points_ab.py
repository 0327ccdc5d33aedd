"""Same-run A/B of ``flow_at_points(..., search_cov)`` variants against cv2 PyrLK.

Timing on the ``bench_points`` pair (GoPro warp 1.5 deg + (3.2, -1.7) px, 640x480, the same
points and predictions as ``experiments/bench_points.py``: truth + U(-offset, offset) px, search
covariance ``sigma^2 I``), every variant and PyrLK interleaved round-robin, medians and minima
of ``--repeats`` rounds, ratio = median / PyrLK's median in the same rounds. Two calls per
variant: ``standalone`` (both 64-byte-aligned uint8 host frames as level 0 in one jitted call)
and ``in step`` (frame 0 already on the device, as a step's state). Accuracy (EPE against the
exact flow) of each variant and of PyrLK on the bench pair and, with ``--pairs``, on the
low-contrast pairs of ``experiments/bench_flow.py`` (GoPro warp and procedural aerial texture
at RMS contrast 0.2 + noise sigma 2) and the Middlebury RubberWhale pair (real flow, valid
pixels only).

Variants (``--variants``, names from ``VARIANTS``): FlowConfig replacements, e.g. ``rgb``
(default), ``project`` (``point_colour="project"``), iteration counts.

    nice -n 10 .venv/bin/python experiments/points_ab.py [--points 16 64 128 256]
        [--variants rgb project] [--repeats 20] [--sigma 0.58] [--pairs] [--json-out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from functools import partial
from pathlib import Path

os.environ.setdefault(
    "JVSLAM_SHARED_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data")
)

import numpy as np  # noqa: E402

#: FlowConfig field replacements per variant name.
VARIANTS: dict[str, dict] = {
    "rgb": {},
    "project": {"point_colour": "project"},
    "grey": {"point_colour": "grey"},
    "project p3r1": {"point_colour": "project", "point_rot_iters": 1},
    "project p2r2": {"point_colour": "project", "point_track_iters": (2, 2, 2)},
    "project p2r1": {
        "point_colour": "project",
        "point_track_iters": (2, 2, 2),
        "point_rot_iters": 1,
    },
    "project 1 round": {"point_colour": "project", "point_rounds": 1},
}


def accuracy_pairs():  # noqa: ANN201 - list[FlowPair]
    """The low-contrast pairs of bench_flow.py and the Middlebury pair (where available)."""
    from jvslam.sim import _footage as syn

    out = []
    rw = syn.real_warp_pair("gopro", 60)
    if rw is not None:
        out.append(syn.low_contrast(rw, 0.2, 2.0, seed=1))
    out.append(syn.low_contrast(syn.procedural_pair(0), 0.2, 2.0, seed=2))
    mb = syn.middlebury_pair()
    if mb is not None:
        out.append(mb)
    return out


def valid_points(pair, n: int, offset: float, seed: int):  # noqa: ANN001, ANN201
    """``n`` points 20 px inside the frame with valid ground truth whose true position is 20 px
    inside too: ``(pts, gt, pred)`` float32 (n, 2)."""
    h, w = pair.img0.shape[:2]
    rng = np.random.default_rng(seed)
    pts = np.stack([rng.uniform(20, w - 21, 8 * n), rng.uniform(20, h - 21, 8 * n)], 1)
    iy, ix = np.round(pts[:, 1]).astype(int), np.round(pts[:, 0]).astype(int)
    gt = pts + pair.flow[iy, ix]
    ok = pair.valid[iy, ix] & np.all(np.isfinite(gt), 1)
    ok &= (gt[:, 0] > 20) & (gt[:, 0] < w - 21) & (gt[:, 1] > 20) & (gt[:, 1] < h - 21)
    pts, gt = pts[ok][:n].astype(np.float32), gt[ok][:n].astype(np.float32)
    pred = (gt + rng.uniform(-offset, offset, gt.shape)).astype(np.float32)
    return pts, gt, pred


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, nargs="+", default=[16, 64, 128, 256])
    ap.add_argument("--variants", nargs="+", default=["rgb", "project"], choices=list(VARIANTS))
    ap.add_argument("--sigma", type=float, default=0.58, help="search std, px")
    ap.add_argument("--offset", type=float, default=1.0, help="prediction error U(-a, a) px")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--pairs", action="store_true", help="also EPE on the low-contrast pairs")
    ap.add_argument("--no-step", action="store_true", help="time the standalone call only")
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args(argv)

    import cv2
    import jax

    import jvslam.flow as F

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_points import aligned_frame, load_pair, sample_points

    pair = load_pair()
    img0, img1 = aligned_frame(pair.img0), aligned_frame(pair.img1)
    dev0 = jax.device_put(img0)

    def make(v: str):  # noqa: ANN202
        cfg = dataclasses.replace(F.FlowConfig(), **VARIANTS[v])

        def f(a, b, x, i, c):  # noqa: ANN001, ANN202
            return F.flow_at_points((a,), (b,), x, i, cfg, search_cov=c)

        return jax.jit(f)

    fns = {v: make(v) for v in args.variants}

    def lk(a, b, pts, pred):  # noqa: ANN001, ANN202
        g0 = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY)
        return cv2.calcOpticalFlowPyrLK(
            g0, g1, pts[:, None], pred[:, None].copy(), winSize=(21, 21), maxLevel=2,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )[0][:, 0]  # fmt: skip

    def run(fn, a, b, pts, pred, cov):  # noqa: ANN001, ANN202
        init = np.concatenate([pred - pts, np.zeros((len(pts), 1), np.float32)], 1)
        return pts + np.asarray(fn(a, b, pts, init, cov).flow)

    rows = []
    acc_pairs = accuracy_pairs() if args.pairs else []
    for n in args.points:
        pts, gt, pred = sample_points(pair, n, args.offset)
        cov = np.tile(np.eye(2, dtype=np.float32) * args.sigma**2, (n, 1, 1))
        init = np.concatenate([pred - pts, np.zeros((n, 1), np.float32)], 1)
        methods = {"cv2 PyrLK (21x21, 3 levels)": partial(lk, img0, img1, pts, pred)}
        for v, fn in fns.items():
            methods[f"{v} standalone"] = partial(fn, img0, img1, pts, init, cov)
            if not args.no_step:
                methods[f"{v} in step"] = partial(fn, dev0, img1, pts, init, cov)
        first = {}
        for name, fn in methods.items():
            t = time.perf_counter()
            jax.block_until_ready(fn())
            first[name] = time.perf_counter() - t
        times = {k: [] for k in methods}
        for _ in range(args.repeats):
            for name, fn in methods.items():
                t = time.perf_counter()
                jax.block_until_ready(fn())
                times[name].append(1e3 * (time.perf_counter() - t))
        epe = {"cv2 PyrLK (21x21, 3 levels)": {pair.name: lk(img0, img1, pts, pred) - gt}}
        for v, fn in fns.items():
            epe[v] = {pair.name: run(fn, img0, img1, pts, pred, cov) - gt}
        for k, p in enumerate(acc_pairs):
            a, b = aligned_frame(p.img0), aligned_frame(p.img1)
            q_pts, q_gt, q_pred = valid_points(p, n, args.offset, 1000 + n + k)
            q_cov = np.tile(np.eye(2, dtype=np.float32) * args.sigma**2, (len(q_pts), 1, 1))
            epe["cv2 PyrLK (21x21, 3 levels)"][p.name] = lk(a, b, q_pts, q_pred) - q_gt
            for v, fn in fns.items():
                epe[v][p.name] = run(fn, a, b, q_pts, q_pred, q_cov) - q_gt
        ref = float(np.median(times["cv2 PyrLK (21x21, 3 levels)"]))
        for name in methods:
            key = (
                name if name.startswith("cv2") else name.rsplit(" ", 2 if "step" in name else 1)[0]
            )
            e = {k: np.linalg.norm(d, axis=1) for k, d in epe[key].items()}
            rows.append(dict(
                n=n, method=name, ms_median=float(np.median(times[name])),
                ms_min=float(np.min(times[name])), ratio=float(np.median(times[name])) / ref,
                first_call_s=first[name],
                epe={k: (float(np.median(x)), float(np.mean(x))) for k, x in e.items()},
            ))  # fmt: skip
    load = os.getloadavg()
    names = [pair.name] + [p.name for p in acc_pairs]
    print(f"\npair {pair.name}; sigma {args.sigma} px, prediction truth + U(-{args.offset}, "
          f"{args.offset}) px; {args.repeats} interleaved rounds; load average "
          f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} on {os.cpu_count()} cpus\n")  # fmt: skip
    head = " | ".join(f"EPE med / mean {k}" for k in names)
    print(f"| points | method | ms median | ms min | ratio to PyrLK | {head} |")
    print("|---|---|---|---|---|" + "---|" * len(names))
    for r in rows:
        es = " | ".join(f"{r['epe'][k][0]:.3f} / {r['epe'][k][1]:.3f}" for k in names)
        print(f"| {r['n']} | {r['method']} | {r['ms_median']:.2f} | {r['ms_min']:.2f} | "
              f"{r['ratio']:.2f} | {es} |")  # fmt: skip
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(dict(rows=rows, load=load), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
