"""Acceptance benchmark of jvslam.calibration (docs/calibration.md).

1. Simulated flights (``SimConfig`` per seed with a non-round time offset of either sign and a
   random mount, FC attitude every 30 ms), rendered once into ``--flights`` (default /tmp/h5):
   time offset, mount rotation and focal errors against the truth in the file's metadata, with
   gyro and with attitude-only telemetry, and the compute time per flight. The flow and pair
   rotations are computed once per flight and shared by the gyro / attitude / focal rows.
2. The OpenCV chessboard set: jvslam (optimistix) vs ``cv2.calibrateCamera`` on the same
   detected corners, next to OpenCV's stored ``left_intrinsics.yml``; timings of both.

    nice -n 10 python experiments/bench_calibration.py --seeds 1 2 3 --window 10:40
    nice -n 10 python experiments/bench_calibration.py --chessboard-only
    nice -n 10 python experiments/bench_calibration.py --seeds 2 3 4 --no-chessboard --before 1e31b6c
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT / ".." / "shared" / "data"


def sim_config(seed: int, duration: float = 60.0, supersample: int = 1):
    """The benchmark flight of ``seed``: offset in +-[0.05, 0.8] s (sign alternates with the
    seed, rounded to 10 us so it is not a round number of frames or IMU periods), mount roll
    +-6 deg, pitch -16..-6 deg, yaw +-4 deg, FC attitude at 30 ms."""
    from jvslam.sim import SimConfig

    rng = np.random.default_rng([seed, 777])
    off = float(np.round(rng.uniform(0.05, 0.8) * (1 if seed % 2 == 0 else -1), 5))
    mount = (
        float(np.round(rng.uniform(-6, 6), 3)),
        float(np.round(rng.uniform(-16, -6), 3)),
        float(np.round(rng.uniform(-4, 4), 3)),
    )
    return dataclasses.replace(
        SimConfig(), seed=seed, duration_s=duration, t_offset_cam_to_imu=off,
        mount_rpy_deg=mount, fc_rate_hz=100.0 / 3.0, supersample=supersample,
    )  # fmt: skip


def ensure_flight(
    seed: int, out_dir: Path, render: bool, supersample: int = 1, duration: float = 60.0
) -> Path | None:
    tag = (f"seed{seed:02d}" + (f"_ss{supersample}" if supersample > 1 else "")
           + (f"_{duration:g}s" if duration != 60.0 else ""))  # fmt: skip
    p = out_dir / f"{tag}.mcap"
    if p.exists():
        return p
    if not render:
        return None
    from jvslam.sim import write_simulated_flight

    t = time.perf_counter()
    write_simulated_flight(sim_config(seed, duration, supersample), str(p) + ".part")
    Path(str(p) + ".part").rename(p)
    print(f"rendered {p} in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    return p


def bench_flight(path: Path, window: tuple[float, float] | None) -> list[dict]:
    from jvslam.calibration import rotation_error_deg
    from jvslam.calibration._flight import (
        PAIR_INTERVAL_S,
        _body_samples,
        _default_camera,
        calibrate_from_rotations,
        camera_rotations,
        frame_step,
    )
    from jvslam.io import read_mcap

    ds = read_mcap(path)
    truth = json.loads(ds.metadata["jvslam.sim.truth"])
    R_true = np.asarray(truth["R_body_from_cam"]).T
    f_true = 0.5 * (truth["intrinsics"]["fx"] + truth["intrinsics"]["fy"])
    cam = _default_camera(ds, "camera")
    f_nom = 0.5 * float(cam.intrinsics.fx + cam.intrinsics.fy)
    t_ref = int(ds.streams["imu"].t_ns[0])
    images = ds.images["camera"]
    idx = np.arange(len(images))
    if window is not None:
        rel = (images.t_ns - images.t_ns[0]) * 1e-9
        idx = idx[(rel >= window[0]) & (rel <= window[1])]
    idx = idx[:: frame_step((images.t_ns[idx] - t_ref) * 1e-9, PAIR_INTERVAL_S)]  # as calibrate_flight
    t0 = time.perf_counter()
    rot = camera_rotations(images, cam, t_ref, idx)  # with the focal derivative (gyro+focal row)
    t_flow = time.perf_counter() - t0
    rows = []
    for label, body, focal in (("gyro", "gyro", False), ("gyro+focal", "gyro", True),
                               ("attitude 30 ms", "fc_attitude", False)):  # fmt: skip
        kind, tb, wb = _body_samples(ds, body, t_ref)
        rot_k = dataclasses.replace(rot)
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                r = calibrate_from_rotations(rot_k, tb, wb, kind, camera=cam, refine_focal=focal)
            except Exception as e:  # noqa: BLE001 - reported in the table
                rows.append({"flight": path.name, "telemetry": label, "error": str(e)})
                continue
        t_est = time.perf_counter() - t1
        f_est = f_nom * r.focal_scale
        rows.append({
            "flight": path.name, "telemetry": label, "pairs": f"{r.n_used}/{r.n_pairs}",
            "offset_true_ms": truth["t_offset_cam_to_imu"] * 1e3,
            "offset_err_ms": (r.t_offset_cam_to_imu - truth["t_offset_cam_to_imu"]) * 1e3,
            "offset_std_ms": r.t_offset_std * 1e3,
            "rot_err_deg": rotation_error_deg(r.R_cam_from_body, R_true),
            "rot_std_deg": float(np.degrees(np.max(r.rotation_std))),
            "focal_err_pct": 100 * (f_est / f_true - 1) if focal else float("nan"),
            "flow_s": t_flow, "estimate_s": t_est, "warnings": len(r.warnings),
        })  # fmt: skip
    return rows


def load_before(commit: str):  # noqa: ANN201
    """``jvslam.calibration._flight`` as of ``commit`` (git show), importable next to today's
    (same package, so its relative imports resolve), to time both in the same process. The
    flow is today's in both; where it has ``FlowResult.not_converged`` the old code's
    ``res.failed`` reads it (what ``failed`` meant when that code was measured)."""
    import importlib.util
    import subprocess
    import tempfile

    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:jvslam/calibration/_flight.py"],
                         check=True, capture_output=True, text=True).stdout  # fmt: skip
    src = src.replace("np.asarray(res.failed)", "np.asarray(getattr(res, 'not_converged', res.failed))")
    f = Path(tempfile.mkdtemp()) / "_flight_before.py"
    f.write_text(src)
    spec = importlib.util.spec_from_file_location("jvslam.calibration._flight_before", f)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def bench_before_after(paths: list[Path], commit: str, window: tuple[float, float] | None) -> list[dict]:
    """``calibrate_flight`` end to end (flight's nominal camera_info, gyro, defaults), the code
    of ``commit`` and today's, alternately on each flight; both warmed up first on 3 s of the
    first flight (compilation), so the times are per flight on warm processes, except for
    what a code recompiles per call."""
    import jvslam.calibration._flight as new
    from jvslam.calibration import rotation_error_deg
    from jvslam.io import read_mcap

    old = load_before(commit)
    rows = []
    ds0 = read_mcap(paths[0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for mod in (old, new):
            t = time.perf_counter()
            mod.calibrate_flight(ds0, window_s=(20.0, 23.0))
            print(f"warm-up {mod.__name__}: {time.perf_counter() - t:.0f} s", file=sys.stderr)
        for p in paths:
            ds = read_mcap(p)
            truth = json.loads(ds.metadata["jvslam.sim.truth"])
            R_true = np.asarray(truth["R_body_from_cam"]).T
            for label, mod in ((f"before ({commit[:7]})", old), ("after", new)):
                t = time.perf_counter()
                try:
                    r = mod.calibrate_flight(ds, window_s=window)
                except Exception as e:  # noqa: BLE001 - reported in the table
                    rows.append({"flight": p.stem, "code": label, "error": str(e)})
                    continue
                tt = time.perf_counter() - t
                rows.append({
                    "flight": p.stem, "code": label, "pairs": f"{r.n_used}/{r.n_pairs}",
                    "offset_err_ms": (r.t_offset_cam_to_imu - truth["t_offset_cam_to_imu"]) * 1e3,
                    "offset_std_ms": r.t_offset_std * 1e3,
                    "mount_err_deg": rotation_error_deg(r.R_cam_from_body, R_true),
                    "mount_std_deg": float(np.degrees(np.max(r.rotation_std))),
                    "flow_s": r.timings_s.get("flow_and_pairs", float("nan")),
                    "estimate_s": r.timings_s.get("estimate", float("nan")), "total_s": tt,
                })  # fmt: skip
                print(json.dumps(rows[-1], default=float), file=sys.stderr, flush=True)
            new_t, old_t = rows[-1].get("total_s"), rows[-2].get("total_s")
            if new_t and old_t:
                rows.append({"flight": p.stem, "code": "after / before", "total_s": new_t / old_t,
                             "flow_s": rows[-1]["flow_s"] / rows[-2]["flow_s"]})  # fmt: skip
    return rows


def bench_chessboard() -> list[dict]:
    import cv2

    from jvslam.calibration import calibrate_camera, find_board_corners, read_calibration

    d = DATA / "calibration" / "opencv-chessboard-left"
    if not d.is_dir():
        return []
    obs = find_board_corners(d, (9, 6), 0.025)
    calibrate_camera(observations=obs)  # compile
    t = time.perf_counter()
    ours = calibrate_camera(observations=obs)
    t_ours = time.perf_counter() - t
    objp = [obs.object_points.astype(np.float32)] * len(obs.names)
    imgp = [c.astype(np.float32) for c in obs.corners]
    t = time.perf_counter()
    rms, K, D, _, _ = cv2.calibrateCamera(objp, imgp, obs.size, None, None)
    t_cv = time.perf_counter() - t
    ref = read_calibration(d / "left_intrinsics.yml")
    rows = []
    for name, fx, fy, cx, cy, r, tt in (
        ("jvslam (optimistix LM)", ours.fx, ours.fy, ours.cx, ours.cy, ours.rms_px,
         ours.timings_s["solve"]),
        ("cv2.calibrateCamera", K[0, 0], K[1, 1], K[0, 2], K[1, 2], rms, t_cv),
        ("OpenCV left_intrinsics.yml (fixed aspect)", ref.fx, ref.fy, ref.cx, ref.cy,
         float(ref.info.get("avg_reprojection_error", float("nan"))), float("nan")),
    ):  # fmt: skip
        rows.append({"method": name, "fx": fx, "fy": fy, "cx": cx, "cy": cy, "rms_px": r,
                     "time_s": tt})  # fmt: skip
    ratio = np.array([ours.fx, ours.fy, ours.cx, ours.cy]) / np.array(
        [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    )
    rows.append({"method": "jvslam / cv2 - 1 (%)", **dict(zip(
        ("fx", "fy", "cx", "cy"), 100 * (ratio - 1), strict=True)),
        "rms_px": 100 * (ours.rms_px / rms - 1), "time_s": t_ours / t_cv})  # fmt: skip
    print(f"(jvslam total incl. radtan->radial conversion {t_ours:.2f} s)", file=sys.stderr)
    if ours.conversion:
        c = ours.conversion
        print(f"radtan -> RT-SLAM radial (3 terms, refit K): max {c['max_px']:.3f} px, "
              f"RMS {c['rms_px']:.3f} px (dropping p1 p2 only: max "
              f"{c['dropped_tangential_max_px']:.3f} px); correction order 5: max "
              f"{c['correction_max_px']:.3f} px, RMS {c['correction_rms_px']:.3f} px")
    return rows


def _cori_rotations(ds, rot):  # noqa: ANN001, ANN202
    """CameraRotations whose 'camera' is GoPro's CORI orientation, on the frame times of rot."""
    from jvslam.calibration._body_rotation import (
        make_body_rates,
        rates_from_attitude,
        relative_rotation,
    )

    s = ds.streams["camera_orientation"]
    t_ref = int(ds.streams["imu"].t_ns[0])
    tm, w = rates_from_attitude((s.t_ns - t_ref) * 1e-9, s["q_ref_from_body"])
    import jax
    import jax.numpy as jnp

    rates = make_body_rates(tm, w)
    with jax.enable_x64(True):
        ok = (rot.t0_cam >= tm[0]) & (rot.t1_cam <= tm[-1])
        phi = np.asarray(relative_rotation(rates, jnp.asarray(rot.t0_cam),
                                           jnp.asarray(rot.t1_cam)))  # fmt: skip
    r2 = dataclasses.replace(rot, phi=phi, cov=np.tile(1e-8 * np.eye(3), (len(phi), 1, 1)),
                             low_texture=~ok, flow=None)  # fmt: skip
    return r2, tm, w


def _stepped(images, t_ref: int) -> np.ndarray:  # noqa: ANN001
    """All frame indices at ``calibrate_flight``'s default frame step."""
    from jvslam.calibration._flight import PAIR_INTERVAL_S, frame_step

    t = (images.t_ns - t_ref) * 1e-9
    return np.arange(len(images))[:: frame_step(t, PAIR_INTERVAL_S)]


def bench_real() -> list[dict]:
    """GoPro Max (gyro vs video, checked against CORI) and EuRoC V1_01 micro (vs T_BS)."""
    import jax.numpy as jnp

    from jvslam.calibration import rotation_error_deg
    from jvslam.calibration._flight import (
        _body_samples,
        _default_camera,
        calibrate_from_rotations,
        camera_rotations,
    )
    from jvslam.io.importers import import_euroc, import_gopro
    from jvslam.models import Camera, Equidistant, Pinhole

    rows = []
    e_dir = DATA / "euroc-v101-micro"
    if e_dir.is_dir():
        ds = import_euroc(e_dir)
        ext = json.loads(ds.metadata["jvslam.euroc.extrinsics"])
        R_true = np.asarray(ext["R_cam_from_body"])
        cam = _default_camera(ds, "camera")
        t_ref = int(ds.streams["imu"].t_ns[0])
        t = time.perf_counter()
        im = ds.images["camera"]
        rot = camera_rotations(im, cam, t_ref, _stepped(im, t_ref))
        kind, tb, wb = _body_samples(ds, "gyro", t_ref)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for rng_s in (0.5, 0.2):
                try:
                    r = calibrate_from_rotations(rot, tb, wb, kind, camera=cam,
                                                 offset_range=(-rng_s, rng_s), offset_step=0.001)
                    rows.append({"data": f"EuRoC V1_01 micro (2 s), range +-{rng_s} s",
                                 "offset_ms": r.t_offset_cam_to_imu * 1e3,
                                 "offset_std_ms": r.t_offset_std * 1e3,
                                 "rot_err_deg (vs T_BS)": rotation_error_deg(r.R_cam_from_body, R_true),
                                 "rot_std_deg": float(np.degrees(np.max(r.rotation_std))),
                                 "pairs": f"{r.n_used}/{r.n_pairs}", "time_s": time.perf_counter() - t,
                                 "warnings": "; ".join(r.warnings)[:200]})
                except Exception as ex:  # noqa: BLE001
                    rows.append({"data": f"EuRoC micro, range +-{rng_s} s", "error": str(ex)})
    g = DATA / "video-imu" / "gopro-max-heromode" / "max-heromode.mp4"
    if g.is_file():
        ds = import_gopro(g)
        W, H = ds.images["camera"].width, ds.images["camera"].height
        # no published intrinsics: an equidistant guess (HFOV ~118 deg), focal refined
        cam = Camera(Pinhole(jnp.asarray(412.0), jnp.asarray(412.0), jnp.asarray((W - 1) / 2),
                             jnp.asarray((H - 1) / 2), W, H), Equidistant(jnp.zeros(4)))
        t_ref = int(ds.streams["imu"].t_ns[0])
        t = time.perf_counter()
        im = ds.images["camera"]
        rot = camera_rotations(im, cam, t_ref, _stepped(im, t_ref))
        kind, tb, wb = _body_samples(ds, "gyro", t_ref)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = {}
            try:
                res["video-gyro"] = calibrate_from_rotations(
                    dataclasses.replace(rot), tb, wb, kind, camera=cam, refine_focal=True)
                rc, tm, w = _cori_rotations(ds, rot)
                res["CORI-gyro"] = calibrate_from_rotations(rc, tb, wb, kind, refine_bias=True)
                res["video-CORI"] = calibrate_from_rotations(
                    dataclasses.replace(rot), tm, w, "fc_attitude", camera=cam, refine_focal=True)
            except Exception as ex:  # noqa: BLE001
                rows.append({"data": "GoPro Max", "error": str(ex)})
            for k, r in res.items():
                rows.append({"data": f"GoPro Max 10.5 s: {k}",
                             "offset_ms": r.t_offset_cam_to_imu * 1e3,
                             "offset_std_ms": r.t_offset_std * 1e3,
                             "rot_std_deg": float(np.degrees(np.max(r.rotation_std))),
                             "focal_scale": r.focal_scale,
                             "pairs": f"{r.n_used}/{r.n_pairs}", "time_s": time.perf_counter() - t,
                             "warnings": "; ".join(r.warnings)[:200]})
            if len(res) == 3:
                R_chain = res["video-CORI"].R_cam_from_body @ res["CORI-gyro"].R_cam_from_body
                rows.append({"data": "GoPro: R_cam_from_imu (video-gyro) vs video-CORI o CORI-gyro",
                             "rot_err_deg (vs T_BS)": rotation_error_deg(
                                 res["video-gyro"].R_cam_from_body, R_chain),
                             "offset_ms": (res["video-CORI"].t_offset_cam_to_imu
                                           + res["CORI-gyro"].t_offset_cam_to_imu) * 1e3})
    return rows


def _table(rows: list[dict]) -> None:
    if not rows:
        return
    keys = list(dict.fromkeys(k for r in rows for k in r))
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        cells = []
        for k in keys:
            v = r.get(k, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) else str(v))
        print("| " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="*", default=list(range(1, 11)))
    ap.add_argument("--flights", type=Path, default=Path("/tmp/h5"))
    ap.add_argument("--render", action="store_true", help="render missing flights")
    ap.add_argument("--window", default=None, metavar="T0:T1", help="frames used, s")
    ap.add_argument("--chessboard-only", action="store_true")
    ap.add_argument("--no-chessboard", action="store_true")
    ap.add_argument("--real-only", action="store_true", help="only the GoPro / EuRoC data")
    ap.add_argument("--before", default=None, metavar="COMMIT",
                    help="time calibrate_flight of COMMIT against today's on the same flights")
    a = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    if not a.no_chessboard:
        print("## chessboard (OpenCV left set, same detected corners)")
        _table(bench_chessboard())
    if a.chessboard_only:
        return
    if a.real_only:
        print("## real video + IMU")
        _table(bench_real())
        return
    window = tuple(float(x) for x in a.window.split(":")) if a.window else None
    if a.before:
        paths = [p for s in a.seeds if (p := ensure_flight(s, a.flights, a.render))]
        print(f"## calibrate_flight before ({a.before}) / after (window {a.window or 'all'})")
        _table(bench_before_after(paths, a.before, window))
        return
    rows = []
    a.flights.mkdir(parents=True, exist_ok=True)
    for s in a.seeds:
        p = ensure_flight(s, a.flights, a.render)
        if p is None:
            print(f"seed {s}: {a.flights}/seed{s:02d}.mcap missing (use --render)",
                  file=sys.stderr)  # fmt: skip
            continue
        rows += bench_flight(p, window)
        print(json.dumps(rows[-3:], default=float), file=sys.stderr)
    print(f"## simulated flights (window {a.window or 'all'})")
    _table(rows)


if __name__ == "__main__":
    main()
