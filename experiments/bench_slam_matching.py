"""Active-search speed: the batched host matcher against the per-landmark cv2 loop.

The EKF-SLAM's active search (:func:`jvslam.filters._matching.match_patches_host`) matches K
stored 11x11 RGB patches inside their 3-sigma ellipses. This times, on the procedural aerial
pair (patches cut from frame 0 at Shi-Tomasi corners, predictions in frame 1 = exact flow +
noise of the ellipse's size), for K = 16, 64, 100 landmarks and three search-ellipse mixes:

- ``small``: S = (1.5 px)^2 I (fine search only, +-5 px);
- ``large``: S = (4 px)^2 I (coarse search at half resolution, then +-2 px);
- ``mixed``: sigma drawn from 0.8, 1.5, 2.5, 4, 7 px, correlated axes, one in ten inactive
  (a realistic SLAM mix, some coarse searches, some boxes clipped to the 24 px radius);

the reference loop (:func:`_match_patches_loop`, one ``cv2.matchTemplate`` per search) and the
batched matcher, interleaved round by round in the same process (medians), OpenCV single-
threaded as inside the SLAM's callback. ``jit cb`` is :func:`match_patches` (the
``jax.pure_callback`` wrapper the scan calls) under ``jax.jit`` on device arrays: the batched
matcher plus the callback's argument transfer (the whole frame) and overhead. ``batched min``:
the fastest round (the machine is shared: the floor under load). The outputs are compared on
every case (``matches``: loop scores >= 0.8; largest |dxy|, |dscore|; same integer matches,
same searched flags).

Usage::

    python experiments/bench_slam_matching.py [--rounds 30]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np


def make_case(k: int, mix: str, seed: int = 0) -> dict:
    """Frame 1, the patches of frame 0 and predictions / S for ``k`` landmarks."""
    import cv2
    import jax.numpy as jnp

    from jvslam.filters._matching import extract_patches, half_resolution_patches
    from jvslam.sim import _footage as syn

    pair = syn.procedural_pair(seed)
    img0, img1 = pair.img0, pair.img1
    h, w = img0.shape[:2]
    g = cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY)
    c = cv2.goodFeaturesToTrack(g, 400, 0.005, 9, blockSize=5)[:, 0]
    keep = (c[:, 0] > 30) & (c[:, 0] < w - 31) & (c[:, 1] > 90) & (c[:, 1] < h - 31)
    c = np.round(c[keep])
    if len(c) < k:
        raise SystemExit(f"only {len(c)} corners for K = {k}")
    c = c[:k]
    rng = np.random.default_rng(seed + 1)
    ix, iy = c.astype(int).T
    gt = c + pair.flow[iy, ix]
    if mix == "small":
        sig, rho, asp = np.full(k, 1.5), np.zeros(k), 1.0
    elif mix == "large":
        sig, rho, asp = np.full(k, 4.0), np.zeros(k), 1.0
    else:
        sig = rng.choice([0.8, 1.5, 2.5, 4.0, 7.0], k, p=[0.2, 0.35, 0.25, 0.12, 0.08])
        rho, asp = rng.uniform(-0.5, 0.5, k), 1.3
    pred = gt + rng.normal(size=(k, 2)) * sig[:, None] * 0.7
    sxy = rho * sig * sig * asp
    S = np.stack([np.stack([sig**2, sxy], -1), np.stack([sxy, (asp * sig) ** 2], -1)], -2)
    act = np.ones(k, bool)
    if mix == "mixed":
        act[::10] = False
    cc = jnp.asarray(c)
    p0 = np.asarray(extract_patches(jnp.asarray(img0), cc, 11))
    p1 = np.asarray(half_resolution_patches(jnp.asarray(img0), cc, 11))
    return dict(frame=img1, p0=p0, p1=p1, pred=pred, S=S, act=act)


def _args(case: dict) -> tuple:
    return case["frame"], case["p0"], case["p1"], case["pred"], case["S"], case["act"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--ks", default="16,64,100")
    args = ap.parse_args(argv)

    import cv2
    import jax
    import jax.numpy as jnp

    from jvslam.filters._matching import _match_patches_loop, match_patches, match_patches_host

    cv2.setNumThreads(1)  # as inside the SLAM's callback
    load0 = os.getloadavg()
    ks = [int(v) for v in args.ks.split(",")]
    mixes = ("small", "large", "mixed")
    cases = {(k, m): make_case(k, m) for k in ks for m in mixes}
    jitted = jax.jit(match_patches)
    dev = {key: tuple(jnp.asarray(v) for v in _args(c)) for key, c in cases.items()}
    checks = {}
    for key, c in cases.items():
        a = _args(c)
        xo, so, eo = _match_patches_loop(*a)
        xn, sn, en = match_patches_host(*a)
        xj, sj, ej = (np.asarray(v) for v in jax.block_until_ready(jitted(*dev[key])))
        same_int = np.array_equal(np.round(xo), np.round(xn))
        checks[key] = (
            float(np.max(np.abs(xo - xn))), float(np.max(np.abs(so - sn))), same_int,
            bool(np.array_equal(eo, en) and np.array_equal(ej, en)),
            int(np.sum(so >= 0.8)), float(np.max(np.abs(xj - xn))),
        )  # fmt: skip

    fns = {
        "loop": lambda key: _match_patches_loop(*_args(cases[key])),
        "batched": lambda key: match_patches_host(*_args(cases[key])),
        "jit cb": lambda key: jax.block_until_ready(jitted(*dev[key])),
    }
    times: dict = {(key, f): [] for key in cases for f in fns}
    for _ in range(args.rounds):
        for key in cases:
            for f, fn in fns.items():
                t = time.perf_counter()
                fn(key)
                times[(key, f)].append(time.perf_counter() - t)
    load1 = os.getloadavg()

    print(f"Active search: batched host matcher vs per-landmark cv2 loop (median of "
          f"{args.rounds} interleaved rounds; OpenCV 1 thread; load avg {load0[0]:.1f} -> "
          f"{load1[0]:.1f} on {os.cpu_count()} cores)")  # fmt: skip
    print(f"{'K':>4s} {'S':>6s} {'loop ms':>8s} {'batched ms':>10s} {'ratio':>6s} "
          f"{'batched min ms':>14s} {'jit cb ms':>9s} {'matches':>7s} {'max|dxy| px':>11s} "
          f"{'max|dscore|':>11s} {'same int':>8s} {'searched':>8s}")  # fmt: skip
    for key in cases:
        k, m = key
        lo = 1e3 * np.median(times[(key, "loop")])
        ba = 1e3 * np.median(times[(key, "batched")])
        bmin = 1e3 * np.min(times[(key, "batched")])
        jc = 1e3 * np.median(times[(key, "jit cb")])
        dxy, dsc, same, srch, nm, _ = checks[key]
        print(f"{k:4d} {m:>6s} {lo:8.2f} {ba:10.2f} {lo / ba:6.1f} {bmin:14.2f} {jc:9.2f} "
              f"{nm:7d} {dxy:11.1e} {dsc:11.1e} {str(same):>8s} {str(srch):>8s}")  # fmt: skip
    worst = max(v[5] for v in checks.values())
    print(f"jit cb vs batched host: max |dxy| {worst:.1e} px (float32 outputs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
