"""Point tracking for the EKF's active search: jvslam vs cv2.calcOpticalFlowPyrLK, same points.

Pair: a real GoPro MAX photo (../shared/data) warped by 1.5 deg + (3.2, -1.7) px
(``jvslam.sim._footage.real_warp_pair``), 640x480, exact ground truth at every pixel; without
the shared data the procedural aerial texture with the same motion. N points uniform in the
frame (20 px from the border); prediction = truth + U(-1, 1) px per axis; search covariance
``sigma^2 I``.

Methods, every one timed with its pyramid (the frames arrive as uint8 RGB):

- ``cv2 PyrLK``: RGB -> grey of both frames, ``calcOpticalFlowPyrLK`` (21x21, 3 levels, from
  the prediction: ``OPTFLOW_USE_INITIAL_FLOW``; builds both pyramids itself);
- ``track_point_templates standalone``: one jitted call on the uint8 frame (float level 0;
  coarser levels built inside, only when a search ellipse needs them); the templates were
  stored from frame 0 beforehand (as the EKF stores them when a landmark is first seen);
- ``track_point_templates in step``: a jitted step that builds the current frame's 3-level
  pyramid once (as the EKF step would, for new landmarks too) and tracks;
- ``flow_at_points standalone``: both 3-level pyramids and ``flow_at_points`` (default: the
  per-window path, all 3 levels) in one jit;
- ``flow_at_points in step``: the previous frame's pyramid carried, the current one built;
- ``flow_at_points search_cov standalone``: ``search_cov`` (the block-slice path,
  ``jvslam.flow._points.point_flow``; levels per point from the search ellipse, as the
  tracker): both uint8 host frames given as level 0 (``(img,)``; only the blocks read are
  converted to float, coarser levels built inside only when a point needs them);
- ``flow_at_points search_cov in step``: the same in a jitted step whose state is the previous
  uint8 frame (a device array), the current one arriving from the host;
- ``flow_at_points search_cov in step, float pyramids``: as sessions before 9: the previous
  frame's float 3-level pyramid carried, the current one built in the step (``build_pyramid``:
  the whole frame converted to float; levels no point uses dropped by XLA);
- ``... unaligned host frames``: the standalone call on frames that are not 64-byte aligned
  (the default frames are: JAX's CPU client then uses the host buffer without a copy;
  otherwise entering the call copies each frame, ~0.25 ms for 640x480 RGB);
- ``flow_at_points search_cov project standalone`` / ``in step``: the same two calls with
  ``FlowConfig(point_colour="project")`` (each point's template and samples projected on its
  own colour direction, one channel matched; session 13);
- ``--slices-all``: also the block-slice path at all 3 levels (``point_slices=True``).

Timing: all methods of one N interleaved round-robin (``--repeats`` rounds after warm-up),
median and min per method, ratio = median / PyrLK's median in the same rounds.

    nice -n 10 .venv/bin/python experiments/bench_points.py [--points 16 64 128 256]
        [--sigma 1.0] [--offset 1.0] [--repeats 40] [--capture-px 2] [--slices-all]
        [--json-out FILE]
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


def load_pair():  # noqa: ANN201 - FlowPair
    from jvslam.sim import _footage as syn

    pair = syn.real_warp_pair("gopro", 60)
    return pair if pair is not None else syn.procedural_pair(0)


def aligned_frame(img: np.ndarray, align: int = 64) -> np.ndarray:
    """A copy of ``img`` whose buffer starts on an ``align``-byte boundary."""
    buf = np.empty(img.nbytes + align, np.uint8)
    off = (-buf.ctypes.data) % align
    out = buf[off : off + img.nbytes].view(img.dtype).reshape(img.shape)
    out[...] = img
    return out


def unaligned_frame(img: np.ndarray) -> np.ndarray:
    """A copy of ``img`` whose buffer starts 16 bytes after a 64-byte boundary."""
    buf = np.empty(img.nbytes + 128, np.uint8)
    off = (-buf.ctypes.data) % 64 + 16
    out = buf[off : off + img.nbytes].view(img.dtype).reshape(img.shape)
    out[...] = img
    return out


def sample_points(pair, n: int, offset: float):  # noqa: ANN001, ANN201
    """``n`` points 20 px inside ``pair.img0`` (seeded by n), their true positions in img1 and
    predictions off by U(-offset, offset) px: ``(pts, gt, pred)`` float32 (n, 2) each."""
    h, w = pair.img0.shape[:2]
    rng = np.random.default_rng(n)
    pts = np.stack([rng.uniform(20, w - 21, n), rng.uniform(20, h - 21, n)], 1)
    pts = pts.astype(np.float32)
    iy, ix = np.round(pts[:, 1]).astype(int), np.round(pts[:, 0]).astype(int)
    gt = pts + pair.flow[iy, ix]
    pred = (gt + rng.uniform(-offset, offset, gt.shape)).astype(np.float32)
    return pts, gt, pred


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, nargs="+", default=[16, 64, 128, 256])
    ap.add_argument("--sigma", type=float, default=1.0, help="search std, px (default 1)")
    ap.add_argument("--offset", type=float, default=1.0, help="prediction error U(-a, a) px")
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--rectify-deg", type=float, default=None,
                    help="FlowConfig.point_rectify_deg (default: FlowConfig's)")  # fmt: skip
    ap.add_argument(
        "--capture-px",
        type=float,
        default=None,
        help="FlowConfig.point_capture_px (default: FlowConfig's)",
    )
    ap.add_argument(
        "--slices-all",
        action="store_true",
        help="also time flow_at_points' block-slice path at all levels (point_slices=True)",
    )
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args(argv)

    import cv2
    import jax

    import jvslam.flow as F
    from jvslam._status import Status

    pair = load_pair()
    # 64-byte-aligned host frames (as a decoder writing into a preallocated buffer gives):
    # JAX's CPU client reads them in place; unaligned ones are copied on every call
    img0, img1 = aligned_frame(pair.img0), aligned_frame(pair.img1)
    un0, un1 = unaligned_frame(pair.img0), unaligned_frame(pair.img1)
    h, w = img0.shape[:2]
    cfg = F.FlowConfig()
    if args.rectify_deg is not None:
        cfg = dataclasses.replace(cfg, point_rectify_deg=args.rectify_deg)
    if args.capture_px is not None:
        cfg = dataclasses.replace(cfg, point_capture_px=args.capture_px)
    cfg_p = dataclasses.replace(cfg, point_colour="project")
    build = jax.jit(lambda x: F.build_pyramid(x, cfg.point_levels))
    pyr0 = build(img0)
    rows = []
    for n in args.points:
        pts, gt, pred = sample_points(pair, n, args.offset)
        cov = np.tile(np.eye(2, dtype=np.float32) * args.sigma**2, (n, 1, 1))
        init = np.concatenate([pred - pts, np.zeros((n, 1), np.float32)], 1)
        tpl = F.extract_point_templates(pyr0, pts, cfg)

        t_alone = jax.jit(
            lambda im, t, p, c: F.track_point_templates((F.to_float_image(im),), t, p, c, cfg)
        )
        t_step = jax.jit(lambda im, t, p, c: F.track_point_templates(build(im), t, p, c, cfg))
        f_alone = jax.jit(lambda a, b, x, i: F.flow_at_points(build(a), build(b), x, i, cfg))
        f_step = jax.jit(lambda p0, b, x, i: F.flow_at_points(p0, build(b), x, i, cfg))
        # levels from the search ellipse (coarser levels built inside only when needed); the
        # uint8 frames as level 0 (only the blocks read are converted)
        c_alone = jax.jit(lambda a, b, x, i, c: F.flow_at_points(
            (a,), (b,), x, i, cfg, search_cov=c))  # fmt: skip
        c_pyr = jax.jit(lambda p0, b, x, i, c: F.flow_at_points(
            p0, build(b), x, i, cfg, search_cov=c))  # fmt: skip
        dev0 = jax.device_put(img0)  # the step's state: the previous frame, on the device
        p_alone = jax.jit(lambda a, b, x, i, c: F.flow_at_points(
            (a,), (b,), x, i, cfg_p, search_cov=c))  # fmt: skip

        def lk(pts=pts, pred=pred):  # noqa: ANN001, ANN202
            g0 = cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY)
            g1 = cv2.cvtColor(img1, cv2.COLOR_RGB2GRAY)
            return cv2.calcOpticalFlowPyrLK(
                g0, g1, pts[:, None], pred[:, None].copy(), winSize=(21, 21), maxLevel=2,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            )  # fmt: skip

        methods = {
            "cv2 PyrLK (21x21, 3 levels)": lk,
            "track_point_templates standalone": partial(t_alone, img1, tpl, pred, cov),
            "track_point_templates in step": partial(t_step, img1, tpl, pred, cov),
            "flow_at_points standalone": partial(f_alone, img0, img1, pts, init),
            "flow_at_points in step": partial(f_step, pyr0, img1, pts, init),
            "flow_at_points search_cov standalone": partial(c_alone, img0, img1, pts, init, cov),
            "flow_at_points search_cov in step": partial(c_alone, dev0, img1, pts, init, cov),
            "flow_at_points search_cov in step, float pyramids": partial(
                c_pyr, pyr0, img1, pts, init, cov),
            "flow_at_points search_cov standalone, unaligned host frames": partial(
                c_alone, un0, un1, pts, init, cov),
            "flow_at_points search_cov project standalone": partial(
                p_alone, img0, img1, pts, init, cov),
            "flow_at_points search_cov project in step": partial(
                p_alone, dev0, img1, pts, init, cov),
        }  # fmt: skip
        if args.slices_all:  # the block-slice path at all point_levels (no search_cov)
            w_step = jax.jit(lambda p0, b, x, i, w=dataclasses.replace(cfg, point_slices=True):
                             F.flow_at_points(p0, build(b), x, i, w))  # fmt: skip
            methods["flow_at_points point_slices, all levels, in step"] = partial(
                w_step, pyr0, img1, pts, init)  # fmt: skip
        compile_s = {}
        for name, fn in methods.items():
            t = time.perf_counter()
            jax.block_until_ready(fn())
            compile_s[name] = time.perf_counter() - t
            print(f"  N={n} {name}: first call {compile_s[name]:.1f} s", file=sys.stderr)
        times = {k: [] for k in methods}
        for _ in range(args.repeats):
            for name, fn in methods.items():
                t = time.perf_counter()
                jax.block_until_ready(fn())
                times[name].append(1e3 * (time.perf_counter() - t))
        p1 = lk()[0][:, 0]
        tr = t_alone(img1, tpl, pred, cov)
        fa = f_alone(img0, img1, pts, init)
        fc = c_alone(img0, img1, pts, init, cov)
        epe = {
            "cv2 PyrLK (21x21, 3 levels)": np.linalg.norm(p1 - gt, axis=1),
            "track_point_templates standalone": np.linalg.norm(np.asarray(tr.xy) - gt, axis=1),
            "flow_at_points standalone": np.linalg.norm(pts + np.asarray(fa.flow) - gt, axis=1),
        }
        epe["track_point_templates in step"] = epe["track_point_templates standalone"]
        epe["flow_at_points in step"] = epe["flow_at_points standalone"]
        epe["flow_at_points search_cov standalone"] = np.linalg.norm(
            pts + np.asarray(fc.flow) - gt, axis=1)  # fmt: skip
        for k in ("in step", "in step, float pyramids", "standalone, unaligned host frames"):
            epe[f"flow_at_points search_cov {k}"] = epe["flow_at_points search_cov standalone"]
        fpj = p_alone(img0, img1, pts, init, cov)
        for k in ("standalone", "in step"):
            epe[f"flow_at_points search_cov project {k}"] = np.linalg.norm(
                pts + np.asarray(fpj.flow) - gt, axis=1)  # fmt: skip
        fp = c_pyr(pyr0, img1, pts, init, cov)  # float frames: the same flow to float rounding
        assert np.allclose(np.asarray(fp.flow), np.asarray(fc.flow), atol=1e-3)
        if args.slices_all:
            fw = w_step(pyr0, img1, pts, init)
            epe["flow_at_points point_slices, all levels, in step"] = np.linalg.norm(
                pts + np.asarray(fw.flow) - gt, axis=1)  # fmt: skip
        ok = np.asarray(tr.status) == int(Status.OK)
        ref = float(np.median(times["cv2 PyrLK (21x21, 3 levels)"]))
        for name in methods:
            med = float(np.median(times[name]))
            rows.append(
                dict(
                    n=n, method=name, ms_median=med, ms_min=float(np.min(times[name])),
                    ratio=med / ref, epe_median=float(np.median(epe[name])),
                    epe_mean=float(np.mean(epe[name])),
                    first_call_s=compile_s[name] if name.startswith(("track", "flow")) else None,
                    ok_fraction=float(ok.mean()) if name.startswith("track") else None,
                    levels=(np.bincount(np.asarray(tr.n_levels), minlength=4).tolist()
                            if name.startswith("track") else None),
                )
            )  # fmt: skip
    load = os.getloadavg()
    print(
        f"\npair {pair.name} {w}x{h}; prediction truth + U(-{args.offset}, {args.offset}) px, "
        f"search sigma {args.sigma} px; point_rectify_deg {cfg.point_rectify_deg}, "
        f"point_capture_px {cfg.point_capture_px}; "
        f"{args.repeats} interleaved rounds; "
        f"load average {load[0]:.1f} / {os.cpu_count()} cpus; jax {jax.__version__}, "
        f"OpenCV {cv2.__version__}\n"
    )
    print("| points | method | ms median | ms min | ratio to PyrLK | EPE median px | "
          "EPE mean px | first call s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        fc = "" if r["first_call_s"] is None else f"{r['first_call_s']:.1f}"
        print(
            f"| {r['n']} | {r['method']} | {r['ms_median']:.2f} | {r['ms_min']:.2f} | "
            f"{r['ratio']:.2f} | {r['epe_median']:.3f} | {r['epe_mean']:.3f} | {fc} |"
        )
    lv = [r for r in rows if r["method"] == "track_point_templates standalone"]
    print("\nlevels used per point (1, 2, 3):", {r["n"]: r["levels"][1:] for r in lv},
          "; status OK:", {r["n"]: round(r["ok_fraction"], 3) for r in lv})  # fmt: skip
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(dict(rows=rows, load=load), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
