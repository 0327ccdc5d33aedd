"""Speed and accuracy of the jvslam.flow core vs OpenCV in the same run.

640x480 pair: the Middlebury RubberWhale frame resized, warped by cv2.warpAffine (rotation
1.5 deg about the image centre + translation (3.2, -1.7) px); "low contrast" maps it to ~20 %
RMS contrast green/brown and adds noise sigma 2/255. EPE at the 1024 finest window centres.
Prints a markdown table. Usage: ``python experiments/flow_core_timing.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

import jvslam.flow as F

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "flow" / "middlebury-rubberwhale"


def make_pair(low: bool, seed: int = 0):
    src = cv2.cvtColor(cv2.imread(str(DATA / "rubberwhale1.png")), cv2.COLOR_BGR2RGB)
    img0 = cv2.resize(src, (640, 480), interpolation=cv2.INTER_AREA)
    c = (319.5, 239.5)
    m = cv2.getRotationMatrix2D(c, -1.5, 1.0)
    m[:, 2] += (3.2, -1.7)
    img1 = cv2.warpAffine(
        img0, m, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    if low:
        rng = np.random.default_rng(seed)
        green = np.array([90.0, 130.0, 60.0])
        brown = np.array([130.0, 100.0, 70.0])

        def lc(x):
            g = x.astype(np.float64).mean(2, keepdims=True) / 255.0
            g = (g - 0.45) / 0.25
            t = np.clip(0.5 + 0.5 * g, 0, 1)
            y = green * (1 - t) + brown * t
            y = y.mean() + (y - y.mean()) * 1.0
            y = y.mean() * (1 + 0.2 * (y - y.mean()) / (y.std() + 1e-9))
            return np.clip(y + rng.normal(0, 2, y.shape), 0, 255).astype(np.uint8)

        img0, img1 = lc(img0), lc(img1)
    return img0, img1, m


def timeit(f, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3), float(np.min(ts) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    cfg = F.FlowConfig()
    rows = []
    for low in (False, True):
        a, b, m = make_pair(low)
        t0 = time.perf_counter()
        r = F.hierarchical_flow(a, b, cfg)
        jax.block_until_ready(r)
        t_compile = time.perf_counter() - t0
        c = np.asarray(r.centers)
        gt = c @ m[:, :2].T + m[:, 2] - c
        epe = np.linalg.norm(np.asarray(r.flow) - gt, axis=1).mean()
        t_ours = timeit(lambda a=a, b=b: F.hierarchical_flow(a, b, cfg), args.repeats)
        ga, gb = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), cv2.cvtColor(b, cv2.COLOR_RGB2GRAY)
        p0 = c.reshape(-1, 1, 2).astype(np.float32)

        def lk(ga=ga, gb=gb, p0=p0):
            return cv2.calcOpticalFlowPyrLK(ga, gb, p0, None, winSize=(21, 21), maxLevel=3)

        p1 = lk()[0]
        epe_lk = np.linalg.norm((p1 - p0).reshape(-1, 2) - gt, axis=1).mean()
        t_lk = timeit(lk, args.repeats)
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        fl = dis.calc(ga, gb, None)
        ix, iy = np.round(c[:, 0]).astype(int), np.round(c[:, 1]).astype(int)
        epe_dis = np.linalg.norm(fl[iy, ix] - gt, axis=1).mean()
        t_dis = timeit(lambda ga=ga, gb=gb, dis=dis: dis.calc(ga, gb, None), args.repeats)
        name = "low contrast" if low else "normal"
        rows.append((name, "jvslam hierarchical_flow (1024 windows)", t_ours, epe, t_compile))
        rows.append((name, "cv2 LK 1024 pts win 21, 3 levels", t_lk, epe_lk, None))
        rows.append((name, "cv2 DIS MEDIUM", t_dis, epe_dis, None))
        if not low:
            pyr = jax.jit(lambda x: F.build_pyramid(x, 6))
            jax.block_until_ready(pyr(a))
            rows.append(
                (
                    name,
                    "build_pyramid (one frame, 6 levels)",
                    timeit(lambda pyr=pyr, a=a: pyr(a), args.repeats),
                    float("nan"),
                    None,
                )
            )
            mk = jax.jit(lambda x: F.build_pyramid(x, 2))
            pyr0, pyr1 = mk(a), mk(b)
            idx = np.arange(0, 1024, 16)
            # init as an EKF prediction would give it: truth + uniform +-1 px, alpha 1.5 deg
            noise = np.random.default_rng(1).uniform(-1.0, 1.0, (64, 2))
            init = np.concatenate([gt[idx] + noise, np.full((64, 1), np.radians(1.5))], 1)
            init = jnp.asarray(init, jnp.float32)
            pts = r.centers[idx]
            t0 = time.perf_counter()
            rp = F.flow_at_points(pyr0, pyr1, pts, init, cfg)
            jax.block_until_ready(rp)
            tc = time.perf_counter() - t0
            e = np.linalg.norm(np.asarray(rp.flow) - gt[idx], axis=1).mean()
            rows.append(
                (
                    name,
                    "flow_at_points 64 pts (init +-1 px)",
                    timeit(
                        lambda p0=pyr0, p1=pyr1, q=pts, i=init: F.flow_at_points(p0, p1, q, i, cfg),
                        args.repeats,
                    ),
                    e,
                    tc,
                )
            )
    print("| pair | method | ms median (min) | ratio to DIS MEDIUM | EPE px | compile s |")
    print("|---|---|---|---|---|---|")
    dis_ms = {r[0]: r[2][0] for r in rows if r[1] == "cv2 DIS MEDIUM"}
    for name, meth, (med, mn), epe, tc in rows:
        ratio = med / dis_ms[name]
        tcs = f"{tc:.1f}" if tc is not None else ""
        print(f"| {name} | {meth} | {med:.1f} ({mn:.1f}) | {ratio:.2f} | {epe:.3f} | {tcs} |")


if __name__ == "__main__":
    main()
