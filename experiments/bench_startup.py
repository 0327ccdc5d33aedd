"""Start-up time of the jvslam command line: first call (empty cache) vs second call.

Every command runs in a fresh process with ``JVSLAM_CACHE_DIR`` pointing at a new, empty
folder, so the first call compiles and the second loads from the cache. ``python -c "import
jax"`` in the same run is the reference (what any JAX program pays before doing anything).
Reports wall time and the child's CPU time (user + sys): on a loaded machine the wall time
grows with the load while the CPU time stays close to what an idle machine would need as wall
time (the start-up work is mostly single-threaded).

    nice -n 10 python experiments/bench_startup.py            # flow pair, replay, help
    nice -n 10 python experiments/bench_startup.py --demo     # also jvslam demo (minutes)

Frames: two pairs of 640x480 crops of the GoPro clip in ../shared/data (real footage, the
second pair different images of the same size); synthetic texture when the data is absent.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GOPRO = ROOT.parent / "shared" / "data" / "video-imu" / "gopro-max-heromode" / "max-heromode.mp4"
JVSLAM = [sys.executable, "-m", "jvslam"]


def _frames(out: Path) -> list[Path]:
    """Four 640x480 PNGs: frames 0, 1 (first pair) and 100, 101 (second pair)."""
    import cv2

    want = (0, 1, 100, 101)
    imgs = {}
    if GOPRO.is_file():
        cap = cv2.VideoCapture(str(GOPRO))
        k = 0
        while len(imgs) < len(want):
            ok, bgr = cap.read()
            if not ok:
                break
            if k in want:
                h, w = bgr.shape[:2]
                y0, x0 = (h - 480) // 2, (w - 640) // 2
                imgs[k] = bgr[y0 : y0 + 480, x0 : x0 + 640]
            k += 1
        cap.release()
    if len(imgs) < len(want):  # synthetic fallback: a texture shifting 2 px per frame
        rng = np.random.default_rng(0)
        big = cv2.GaussianBlur(rng.uniform(0, 255, (600, 900, 3)).astype(np.float32), (0, 0), 2)
        big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        imgs = {k: big[40 : 520, 2 * k : 2 * k + 640] for k in want}
    paths = []
    for k in want:
        p = out / f"frame{k:03d}.png"
        cv2.imwrite(str(p), imgs[k])
        paths.append(p)
    return paths


def _run(cmd: list[str], env: dict) -> tuple[float, float, int, str]:
    """(wall s, child CPU s, exit code, last stderr line) of one fresh process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT
    )
    err = proc.stderr.read() if proc.stderr else ""
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    last = [ln for ln in err.strip().splitlines() if ln.strip()]
    return wall, ru.ru_utime + ru.ru_stime, proc.returncode, (last[-1] if last else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demo", action="store_true", help="also time jvslam demo (minutes)")
    ap.add_argument("--flight", type=Path, default=None, help="flight for replay / demo")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each cached call")
    ap.add_argument("--demo-only", action="store_true", help="only the reference and the demo")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="jvslam-startup-"))
    env = dict(os.environ, JVSLAM_CACHE_DIR=str(tmp / "cache"))
    env.pop("JVSLAM_NO_COMPILE_CACHE", None)
    f = _frames(tmp)
    flight = a.flight
    rows: list[tuple[str, str, float, float, int, str]] = []

    def measure(name: str, which: str, cmd: list[str], n: int = 1) -> None:
        for _ in range(n):
            wall, cpu, rc, last = _run(cmd, env)
            rows.append((name, which, wall, cpu, rc, last))
            print(f"  {name:<34} {which:<14} {wall:7.2f} s wall {cpu:7.2f} s CPU", flush=True)

    load0 = os.getloadavg()
    print(f"load average {load0[0]:.1f} at start; cache {tmp / 'cache'}", flush=True)
    measure('python -c "import jax"', "reference", [sys.executable, "-c", "import jax"], a.repeat)
    if not a.demo_only:
        measure("jvslam --help", "-", [*JVSLAM, "--help"], a.repeat)
        flow = [*JVSLAM, "flow", str(f[0]), str(f[1])]
        measure("jvslam flow A B (640x480)", "first (empty)", flow)
        measure("jvslam flow A B (640x480)", "second", flow, a.repeat)
        measure("jvslam flow C D (new images)", "second", [*JVSLAM, "flow", str(f[2]), str(f[3])])
    if flight is not None and flight.exists() and not a.demo_only:
        rep = [*JVSLAM, "replay", str(flight), "--fast"]
        measure("jvslam replay --fast", "first (empty)", rep)
        measure("jvslam replay --fast", "second", rep, a.repeat)
    if a.demo or a.demo_only:
        demo = [*JVSLAM, "demo", "--out", str(tmp / "demo"), "--quiet"]
        if flight is not None:
            demo += ["--flight", str(flight)]
        measure("jvslam demo", "first (empty)", demo)
        measure("jvslam demo", "second", demo)
    load1 = os.getloadavg()
    ref = np.median([r[2] for r in rows if r[1] == "reference"])
    ref_cpu = np.median([r[3] for r in rows if r[1] == "reference"])
    print()
    print(f"load average {load0[0]:.1f} -> {load1[0]:.1f} on {os.cpu_count()} cores")
    print("| command | call | wall s (median) | CPU s (median) | wall / import jax |")
    print("|---|---|---|---|---|")
    seen: dict[tuple[str, str], list] = {}
    for r in rows:
        seen.setdefault((r[0], r[1]), []).append(r)
    for (name, which), rs in seen.items():
        wall = float(np.median([r[2] for r in rs]))
        cpu = float(np.median([r[3] for r in rs]))
        bad = [r for r in rs if r[4] != 0]
        note = f" (exit {bad[0][4]}: {bad[0][5]})" if bad else ""
        print(f"| `{name}` | {which} | {wall:.2f} | {cpu:.2f} | {wall / ref:.2f}{note} |")
    print(f"\nreference: import jax {ref:.2f} s wall, {ref_cpu:.2f} s CPU")


if __name__ == "__main__":
    main()
