"""Throughput of ``jvslam flow`` over a video (pairs/s) next to OpenCV DIS MEDIUM, same frames,
same run.

Rows:
- ``jvslam flow VIDEO`` through the CLI code in this process (decoding on a thread overlapped
  with the flow, the .npz of the run written; compilation excluded: it is loaded or compiled
  before the clock starts, as the CLI reports it);
- the compiled jvslam flow alone on frames decoded beforehand;
- DIS MEDIUM (``cv2.DISOpticalFlow_create(PRESET_MEDIUM)``, dense, greyscale) decoding frame by
  frame in one loop, and alone on the same decoded frames;
- decoding alone.

    nice -n 10 python experiments/bench_flow_sequence.py [--video FILE] [--pairs 60]

Default input: the GoPro clip of ../shared/data (real 848x480 H.264 footage).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GOPRO = ROOT.parent / "shared" / "data" / "video-imu" / "gopro-max-heromode" / "max-heromode.mp4"


def _decode(path: Path, n: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while len(out) < n:
        ok, bgr = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cap.release()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--video", type=Path, default=GOPRO)
    ap.add_argument("--pairs", type=int, default=60)
    a = ap.parse_args()
    if not a.video.is_file():
        raise SystemExit(f"no video at {a.video} (pass --video FILE)")
    n = a.pairs + 1
    load0 = os.getloadavg()[0]

    # decoding alone (also the frames for the "alone" rows)
    t = time.perf_counter()
    frames = _decode(a.video, n)
    t_dec = time.perf_counter() - t
    n = len(frames)
    pairs = n - 1
    h, w = frames[0].shape[:2]

    # jvslam through the CLI: compiled or loaded first (not timed, as the CLI reports it)
    from jvslam.cli import main as cli

    tmp = Path(tempfile.mkdtemp(prefix="jvslam-seq-"))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli(
            ["flow", str(a.video), "--range", f"0:{n}", "--out", str(tmp / "run.npz"),
             "--json", "--quiet"]
        )  # fmt: skip
    if rc != 0:
        raise SystemExit(f"jvslam flow exited {rc}")
    s = json.loads(buf.getvalue())

    # jvslam compiled flow alone on decoded frames
    import jax

    from jvslam.cli._flow_cmd import compiled_flow
    from jvslam.flow import FlowConfig

    fn = compiled_flow(FlowConfig(), (h, w), quiet=True)
    jax.block_until_ready(fn(frames[0], frames[1]).flow)
    t = time.perf_counter()
    for k in range(pairs):
        jax.block_until_ready(fn(frames[k], frames[k + 1]).flow)
    t_j_alone = time.perf_counter() - t

    # DIS MEDIUM, decoding in the same loop, then alone
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    cap = cv2.VideoCapture(str(a.video))
    t = time.perf_counter()
    prev = None
    done = 0
    while done < pairs:
        ok, bgr = cap.read()
        if not ok:
            break
        g = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        if prev is not None:
            dis.calc(prev, g, None)
            done += 1
        prev = g
    t_dis_loop = time.perf_counter() - t
    cap.release()
    grey = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    t = time.perf_counter()
    for k in range(pairs):
        dis.calc(grey[k], grey[k + 1], None)
    t_dis_alone = time.perf_counter() - t
    load1 = os.getloadavg()[0]

    rows = [
        ("jvslam flow VIDEO (CLI, decoding on a thread, .npz written)", s["pairs"], s["wall_s"]),
        ("jvslam compiled flow alone (frames decoded beforehand)", pairs, t_j_alone),
        ("DIS MEDIUM, decoding in the same loop", done, t_dis_loop),
        ("DIS MEDIUM alone (frames decoded beforehand)", pairs, t_dis_alone),
        ("decoding alone (frames)", n, t_dec),
    ]
    print(
        f"{a.video.name}: {w}x{h}, {pairs} pairs; jvslam {s['windows_per_pair']} windows per "
        f"pair (compiled flow {s['compile_source']} in {s['compile_s']:.1f} s), DIS dense; "
        f"load {load0:.1f} -> {load1:.1f} on {os.cpu_count()} cores"
    )
    print("| what | pairs | s | pairs/s | vs DIS MEDIUM (same loop) |")
    print("|---|---|---|---|---|")
    ref = done / t_dis_loop
    for name, k, sec in rows:
        rate = k / sec
        print(f"| {name} | {k} | {sec:.2f} | {rate:.1f} | {rate / ref:.2f} |")


if __name__ == "__main__":
    main()
