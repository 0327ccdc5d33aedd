"""Simulator speed: ms per 640x480 frame split into render / JPEG encode / MCAP write.

    /work/venv/bin/python experiments/bench_sim.py [--frames 120] [--duration 10]
        [--baseline-rev HEAD [--repeats 3] [--e2e-baseline 15]]

Prints a markdown table. Reference in the same run: one ``cv2.remap`` of a 640x480 RGB image
and one 640x480x3 float32 multiply-add (numpy), so numbers from a loaded machine can be
compared by ratio. "end-to-end" runs ``write_simulated_flight`` (2 render threads) on a
``--duration`` s flight and reports frames per second of wall time, and the projection for the
default 60 s flight (~1100 frames). ``--baseline-rev REV`` also loads the renderer
``jvslam/sim/_scene.py`` as of git revision REV (``git show``, read-only) and times it against
the working tree's on the same poses, interleaved, in the same run (before/after table; the
per-frame minimum over ``--repeats`` renders is the number least disturbed by other jobs).
``--e2e-baseline S`` instead times the ``jvslam simulate`` path end to end on an S-second flight
with both renderers, alternating.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

_CPU: dict[int, float] = {}


def _median_ms(fn, n: int) -> float:
    """Median wall ms per call; the mean process CPU ms per call goes to _CPU[id(fn)]."""
    ts = []
    c0 = time.process_time()
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        ts.append(time.perf_counter() - t0)
    _CPU[id(fn)] = 1e3 * (time.process_time() - c0) / n
    return 1e3 * float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120, help="frames timed per stage")
    ap.add_argument("--duration", type=float, default=10.0, help="end-to-end flight length (s)")
    ap.add_argument(
        "--figures",
        metavar="DIR",
        default=None,
        help="only write sim_frame.png and sim_trajectory.png into DIR and exit",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="renders per frame and renderer in the baseline comparison (min CPU is reported)",
    )
    ap.add_argument(
        "--baseline-rev",
        metavar="REV",
        default=None,
        help="also time the renderer of git revision REV against the working tree's",
    )
    ap.add_argument(
        "--e2e-baseline",
        type=float,
        metavar="S",
        default=None,
        help="with --baseline-rev: also time the CLI path (Simulation, dataset, write_mcap) on "
        "an S-second flight with both renderers, alternating twice, and exit",
    )
    args = ap.parse_args()
    if args.figures:
        figures(Path(args.figures))
        return
    if args.baseline_rev and args.e2e_baseline:
        compare_e2e(args.baseline_rev, args.e2e_baseline)
        return
    if args.baseline_rev:
        compare_baseline(args.baseline_rev, args.frames, args.repeats)

    from jvslam.io._dataset import Dataset, ImageStream
    from jvslam.io._mcap import write_mcap
    from jvslam.io._ros2 import encode_image
    from jvslam.sim import SimConfig, Simulation, camera_rays, write_simulated_flight

    rng = np.random.default_rng(0)
    ref_img = (rng.random((480, 640, 3)) * 255).astype(np.uint8)
    u, v = np.meshgrid(np.arange(640, dtype=np.float32), np.arange(480, dtype=np.float32))
    mx, my = u * 0.93 + 11.3, v * 0.91 + 7.7
    ref_remap = _median_ms(lambda i: cv2.remap(ref_img, mx, my, cv2.INTER_LINEAR), 30)
    a = rng.random((480 * 640, 3)).astype(np.float32)
    ref_np = _median_ms(lambda i: a * 1.7 + a, 30)

    t0 = time.perf_counter()
    sim = Simulation(SimConfig())
    t_traj = time.perf_counter() - t0
    t0 = time.perf_counter()
    _ = sim.scene
    t_scene = time.perf_counter() - t0
    t0 = time.perf_counter()
    camera_rays(sim.camera)
    t_rays = time.perf_counter() - t0
    n_total = len(sim.t_frames)
    idx = np.linspace(0, n_total - 1, args.frames).astype(int)
    sim.render(int(idx[0]))
    frames: list[np.ndarray] = []

    def render(i: int) -> None:
        frames.append(sim.render(int(idx[i]))[0])

    ms_render = _median_ms(render, args.frames)
    cpu_render = _CPU[id(render)]

    def jpeg(i: int) -> None:
        encode_image(frames[i], "jpeg", 85)

    ms_jpeg = _median_ms(jpeg, args.frames)
    cpu_jpeg = _CPU[id(jpeg)]
    jpeg_bytes = float(np.mean([len(encode_image(f, "jpeg", 85)) for f in frames[:20]]))

    ds = Dataset(
        images={
            "camera": ImageStream(
                sim.dataset().images["camera"].t_ns[: len(frames)],
                lambda i: frames[i],
                640,
                480,
                "rgb8",
            )
        }
    )
    with tempfile.TemporaryDirectory() as td:
        t0, c0 = time.perf_counter(), time.process_time()
        write_mcap(ds, Path(td) / "frames.mcap", image_format="jpeg", jpeg_quality=85)
        ms_write_total = 1e3 * (time.perf_counter() - t0) / len(frames)
        cpu_write_total = 1e3 * (time.process_time() - c0) / len(frames)
        ms_mcap = max(ms_write_total - ms_jpeg, 0.0)
        cpu_mcap = max(cpu_write_total - cpu_jpeg, 0.0)
        cfg = SimConfig(duration_s=args.duration)
        Simulation(cfg)  # trajectory outside the timing below is not needed; warm caches
        t0, c0 = time.perf_counter(), time.process_time()
        out = write_simulated_flight(cfg, Path(td) / "e2e.mcap")
        e2e = time.perf_counter() - t0
        cpu_e2e = time.process_time() - c0
        n_e2e = len(Simulation(cfg).t_frames)
        size = os.path.getsize(out)
    fps_e2e = n_e2e / e2e
    per_frame = ms_render + ms_jpeg + ms_mcap
    print(f"machine load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores\n")
    print("| stage | wall ms per frame | CPU ms per frame | share (wall) |")
    print("|---|---|---|---|")
    for name, ms, cpu in (
        ("render (ray cast + textures + noise)", ms_render, cpu_render),
        ("JPEG encode (q85)", ms_jpeg, cpu_jpeg),
        ("MCAP write (zstd, excl. JPEG)", ms_mcap, cpu_mcap),
    ):
        print(f"| {name} | {ms:.1f} | {cpu:.1f} | {ms / per_frame:.0%} |")
    cpu_total = cpu_render + cpu_jpeg + cpu_mcap
    print(f"| **sequential total** | **{per_frame:.1f}** | {cpu_total:.1f} | |")
    print(
        f"| end-to-end `write_simulated_flight` ({args.duration:g} s, {n_e2e} frames, 2 "
        f"threads) | {1e3 / fps_e2e:.1f} | {1e3 * cpu_e2e / n_e2e:.1f} | |"
    )
    print()
    print(
        f"Projected default 60 s flight ({n_total} frames): "
        f"{n_total / fps_e2e + t_traj + t_scene:.0f} s wall end-to-end at this load; "
        f"from CPU time on 2 idle cores (2 threads): "
        f"{n_total * cpu_e2e / n_e2e / 2 + t_traj + t_scene:.0f} s"
    )
    print(
        f"One-off: trajectory + sensors {t_traj:.1f} s, scene {t_scene:.1f} s, "
        f"ray grid {t_rays:.1f} s; JPEG {jpeg_bytes / 1e3:.0f} kB/frame, "
        f"e2e file {size / 1e6:.1f} MB"
    )
    print(
        f"Reference in this run: cv2.remap 640x480 RGB {ref_remap:.2f} ms, numpy 640x480x3 "
        f"multiply-add {ref_np:.2f} ms; render = {ms_render / ref_remap:.0f} remaps"
    )
    sim.close()


def _load_rev(rev: str):
    """jvslam/sim/_scene.py of git revision ``rev`` as module jvslam.sim._scene_baseline."""
    root = Path(__file__).resolve().parents[1]
    src = subprocess.run(
        ["git", "show", f"{rev}:jvslam/sim/_scene.py"],
        cwd=root,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    name = "jvslam.sim._scene_baseline"
    with tempfile.TemporaryDirectory() as td:
        path = Path(td) / "_scene_baseline.py"
        path.write_text(src)
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return mod


def compare_e2e(rev: str, duration: float) -> None:
    """Wall / CPU time of the ``jvslam simulate`` path (Simulation -> dataset -> write_mcap,
    JPEG q85, zstd) with the working tree's renderer and with revision ``rev``'s patched into
    jvslam.sim._flight, alternating twice (scenes built beforehand for both)."""
    import jvslam.sim._flight as flight
    import jvslam.sim._scene as new_mod
    from jvslam.io._mcap import write_mcap
    from jvslam.sim import SimConfig, Simulation

    old_mod = _load_rev(rev)
    cur = (flight.render_exposure, flight.make_scene, flight.prepare_renderer)
    base = (old_mod.render_exposure, old_mod.make_scene, lambda s, c: old_mod.camera_rays(c))
    res: dict[str, list[tuple[float, float, float]]] = {"working tree": [], f"`{rev}`": []}
    cfg = SimConfig(duration_s=duration)
    n = len(Simulation(cfg).t_frames)
    with tempfile.TemporaryDirectory() as td:
        for _ in range(2):
            for key, mod, fns in (("working tree", new_mod, cur), (f"`{rev}`", old_mod, base)):
                flight.render_exposure, flight.make_scene, flight.prepare_renderer = fns
                mod.make_scene(cfg)
                t0, c0 = time.perf_counter(), time.process_time()
                sim = Simulation(cfg)
                write_mcap(
                    sim.dataset(),
                    Path(td) / "e2e.mcap",
                    compression="zstd",
                    image_format="jpeg",
                    jpeg_quality=85,
                )
                sim.close()
                res[key].append(
                    (time.perf_counter() - t0, time.process_time() - c0, os.getloadavg()[0])
                )
    flight.render_exposure, flight.make_scene, flight.prepare_renderer = cur
    print(
        f"| CLI path, {duration:g} s flight ({n} frames) | wall s (2 runs) | CPU ms per frame "
        "| load average |"
    )
    print("|---|---|---|---|")
    for key, v in res.items():
        walls = ", ".join(f"{w:.1f}" for w, _, _ in v)
        cpu = 1e3 * np.mean([c for _, c, _ in v]) / n
        loads = ", ".join(f"{ld:.1f}" for _, _, ld in v)
        print(f"| {key} | {walls} | {cpu:.1f} | {loads} |")
    w = {k: np.mean([x[0] for x in v]) for k, v in res.items()}
    c = {k: np.mean([x[1] for x in v]) for k, v in res.items()}
    print(
        f"| speed-up | {w[f'`{rev}`'] / w['working tree']:.2f} x | "
        f"{c[f'`{rev}`'] / c['working tree']:.2f} x | |"
    )
    del sys.modules["jvslam.sim._scene_baseline"]


def compare_baseline(rev: str, n_frames: int, repeats: int = 3) -> None:
    """Print wall / CPU ms per ``render_frame`` of revision ``rev`` vs the working tree (same
    poses, alternating, ``repeats`` renders of each frame by each: the mean over frames of the
    per-frame minimum CPU time is robust on a shared machine), and the pixel / depth
    differences between the two (hit/miss flips, relative depth change of common hits)."""
    import jvslam.sim._scene as new_mod
    from jvslam.sim import SimConfig, Simulation

    old_mod = _load_rev(rev)
    name = "jvslam.sim._scene_baseline"
    sim = Simulation(SimConfig())
    scenes = {"baseline": old_mod.make_scene(sim.cfg), "working tree": sim.scene}
    mods = {"baseline": old_mod, "working tree": new_mod}
    idx = np.linspace(0, len(sim.t_frames) - 1, n_frames).astype(int)
    poses = [sim.frame_pose(int(i)) for i in idx]
    out: dict[str, list] = {k: [] for k in mods}
    wall: dict[str, list[float]] = {k: [] for k in mods}
    cpu: dict[str, float] = {k: 0.0 for k in mods}
    cpu_min: dict[str, float] = {k: 0.0 for k in mods}
    for k in mods:  # warm-up (ray grid, caches)
        p0, q0 = poses[0]  # by name: older revisions took (q, p)
        mods[k].render_frame(scenes[k], sim.camera, q_ned_from_cam=q0, p_cam_in_ned=p0)
    for j, (p, q) in enumerate(poses):
        best = {k: np.inf for k in mods}
        last: dict[str, tuple] = {}
        for _ in range(max(1, repeats)):
            for k in mods:
                c0, t0 = time.process_time(), time.perf_counter()
                last[k] = mods[k].render_frame(
                    scenes[k], sim.camera, q_ned_from_cam=q, p_cam_in_ned=p
                )
                wall[k].append(time.perf_counter() - t0)
                dc = time.process_time() - c0
                cpu[k] += dc
                best[k] = min(best[k], dc)
        for k in mods:
            cpu_min[k] += best[k]
            if j < 12:
                out[k].append(last[k])
    nr = len(poses) * max(1, repeats)
    print(f"machine load average: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores\n")
    print(
        f"| renderer (`render_frame`, {n_frames} frames x {repeats}) | wall ms per frame "
        "(median) | CPU ms per frame (mean) | CPU ms per frame (min of repeats) |"
    )
    print("|---|---|---|---|")
    for k in mods:
        label = f"baseline `{rev}`" if k == "baseline" else k
        print(
            f"| {label} | {1e3 * np.median(wall[k]):.1f} | {1e3 * cpu[k] / nr:.1f} "
            f"| {1e3 * cpu_min[k] / len(poses):.1f} |"
        )
    ratio = np.median(wall["baseline"]) / np.median(wall["working tree"])
    print(
        f"| speed-up | {ratio:.2f} x | {cpu['baseline'] / cpu['working tree']:.2f} x "
        f"| {cpu_min['baseline'] / cpu_min['working tree']:.2f} x |"
    )
    pairs = list(zip(out["baseline"], out["working tree"], strict=True))
    d_rgb = np.stack([np.abs(a[0].astype(int) - b[0]) for a, b in pairs])
    fin = [np.isfinite(a[1]) != np.isfinite(b[1]) for a, b in pairs]
    both = [np.isfinite(a[1]) & np.isfinite(b[1]) for a, b in pairs]
    rel = np.concatenate(
        [np.abs(a[1][m] - b[1][m]) / a[1][m] for (a, b), m in zip(pairs, both, strict=True)]
    )
    print(
        f"\nDifferences over {len(d_rgb)} frames: max {d_rgb.max()} DN, values > 1 DN "
        f"{int((d_rgb > 1).sum())} of {d_rgb.size}, values != {int((d_rgb > 0).sum())}, mean "
        f"{d_rgb.mean():.2e} DN; depth hit/miss flips {int(np.sum(fin))} pixels; relative depth "
        f"change of common hits: median {np.median(rel):.1e}, 99.99 % "
        f"{np.quantile(rel, 0.9999):.1e}, max {rel.max():.1e}\n"
    )
    del sys.modules[name]


def figures(out: Path) -> None:
    """docs/img/sim_frame.png (a frame in the first circle) and sim_trajectory.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jvslam.sim import SimConfig, Simulation, terrain_height

    out.mkdir(parents=True, exist_ok=True)
    sim = Simulation(SimConfig())
    i = int(np.searchsorted(sim.t_frames, 38.0))
    rgb, _ = sim.render(i)
    png = out / "sim_frame.png"
    img = rgb
    while True:
        cv2.imwrite(
            str(png), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]
        )
        if png.stat().st_size < 300_000 or img.shape[1] < 200:
            break
        img = cv2.resize(
            img, (img.shape[1] * 3 // 4, img.shape[0] * 3 // 4), interpolation=cv2.INTER_AREA
        )
    tr = sim.trajectory
    keep = tr.t <= sim.cfg.duration_s
    p = tr.p_ned[keep]
    t = tr.t[keep]
    h = terrain_height(sim.scene, p[:, 0], p[:, 1])
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": [1.1, 1]})
    sc = ax[0].scatter(p[::50, 1], p[::50, 0], c=t[::50], s=3, cmap="viridis")
    pf, qf = sim.frame_pose(i)
    ax[0].plot(pf[1], pf[0], "r*", ms=12, label=f"sample frame (t = {sim.t_frames[i]:.1f} s)")
    ax[0].set_xlabel("east (m)")
    ax[0].set_ylabel("north (m)")
    ax[0].set_aspect("equal")
    ax[0].legend(loc="lower right", fontsize=8)
    fig.colorbar(sc, ax=ax[0], label="t (s)")
    ax[0].set_title("fixed-wing flight, top view (NED)")
    ax[1].plot(t, -p[:, 2], label="altitude above take-off (m)")
    ax[1].plot(t, -p[:, 2] - h, label="height above terrain (m)")
    ax[1].plot(t, h, label="terrain height (m)")
    ax[1].plot(t, np.linalg.norm(tr.v_ned[keep], axis=1) * 5, "--", label="speed x5 (m/s)")
    R = quat_to_rotmat(tr.q_ned_from_body[keep])
    ax[1].plot(t, np.degrees(np.arctan2(R[:, 2, 1], R[:, 2, 2])), ":", label="roll (deg)")
    ax[1].set_xlabel("t (s)")
    ax[1].legend(fontsize=8)
    ax[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "sim_trajectory.png", dpi=90)
    print(f"wrote {png} ({png.stat().st_size / 1e3:.0f} kB) and {out / 'sim_trajectory.png'}")


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    from jvslam.sim._trajectory import quat_to_rotmat_np

    return quat_to_rotmat_np(q)


if __name__ == "__main__":
    main()
