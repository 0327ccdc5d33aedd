"""``jvslam flow``: hierarchical RGB template-matching flow between two images, or over the
consecutive frames of a sequence (a folder of frames, a video file, or a flight's camera topic)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from jvslam.cli import _common
from jvslam.cli._common import CliError

#: Strategies of jvslam.flow.FlowConfig (checked again by FlowConfig itself).
_STRATEGIES = ("gauss_newton", "descent", "particles")


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "flow",
        help="optical flow between two images or over a sequence (folder, video, flight)",
        description=(
            "Optical flow from image A to image B with jvslam's hierarchical RGB template "
            "matching (translation + rotation per window). Writes a dense Middlebury .flo "
            "(bilinear over the window centres) or a per-window .npz, optional plots, and "
            "with --gt the end-point error against a ground-truth .flo. "
            "With one INPUT (a folder of frames, a video file, or a flight .mcap / rosbag2 "
            "folder / .bag with --camera), computes the flow of every consecutive pair in one "
            "process (frames decoded on a thread while the previous pair computes), writes "
            "per-pair files to --out DIR or one .npz for the run, and optionally an MP4 of the "
            "arrows (--video). The compiled flow is cached (see 'jvslam cache'): a second call "
            "on images of the same size starts in about a second."
        ),
    )
    p.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="two images A B (PNG/JPEG, RGB, same size), or one sequence: a folder of frames "
        "(sorted by name), a video file, or a flight (.mcap, rosbag2 folder, .bag)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="pair: .flo (dense, Middlebury) or .npz (per-window); sequence: a folder (one "
        "file per pair, see --per-pair) or one .npz for the whole run",
    )
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="DIR",
        help="write flow-field, relative-depth and error-surface PNGs to DIR (pairs only)",
    )
    p.add_argument(
        "--strategy",
        default="gauss_newton",
        metavar="S",
        help="window search strategy: gauss_newton (default), descent (the original "
        "finite-difference descent) or particles; see jvslam.flow.FlowConfig",
    )
    p.add_argument(
        "--levels",
        type=int,
        default=None,
        metavar="N",
        help="window levels (default 6: 32x32 windows of 20x15 px on 640x480; "
        "use fewer for small images)",
    )
    p.add_argument(
        "--fine-window",
        default=None,
        metavar="WxH",
        help="template size on the finest level, e.g. 26x19 (default: the 20x15 window; "
        "larger overlapping templates lower the error on low-contrast footage, ~1.8x time)",
    )
    p.add_argument(
        "--zncc",
        action="store_true",
        help="also compute the ZNCC at the optimum (stored in the .npz; off by default)",
    )
    p.add_argument(
        "--gt",
        type=Path,
        default=None,
        metavar="FILE.flo",
        help="ground-truth flow (.flo) for end-point-error statistics (pairs only)",
    )
    g = p.add_argument_group("sequences")
    g.add_argument(
        "--camera",
        default=None,
        metavar="TOPIC",
        help="image topic (or stream name) of a flight; default: its only camera",
    )
    g.add_argument(
        "--topics",
        metavar="FILE",
        default=None,
        help="topic map of the flight (TOML or JSON: canonical stream name = topic)",
    )
    g.add_argument(
        "--every",
        type=int,
        default=1,
        metavar="N",
        help="use every N-th frame (pairs are consecutive used frames; default 1)",
    )
    g.add_argument(
        "--range",
        default=None,
        metavar="A:B",
        help="frame indices A (included) to B (excluded) of the sequence, e.g. 100:400 or 50:",
    )
    g.add_argument(
        "--per-pair",
        choices=("npz", "flo"),
        default="npz",
        help="file type written per pair when --out is a folder (default npz, per-window)",
    )
    g.add_argument(
        "--video",
        type=Path,
        default=None,
        metavar="OUT.mp4",
        help="write an MP4 of the flow arrows over the frames",
    )
    g.add_argument(
        "--arrow-scale",
        type=float,
        default=3.0,
        metavar="K",
        help="arrows drawn K x the flow in --video (default 3)",
    )
    _common.add_common_flags(p)
    p.set_defaults(func=run)
    return p


def _parse_size(text: str) -> tuple[int, int]:
    """'26x19' -> (26, 19)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CliError(f"--fine-window must look like 26x19, got {text!r}") from None
    if min(w, h) < 2:
        raise CliError(f"--fine-window must be at least 2x2 px, got {text!r}")
    return w, h


def _read_rgb(path: Path):  # noqa: ANN202 - numpy array
    import cv2

    if not path.exists():
        raise CliError(f"image not found: {path}")
    if not path.is_file():
        raise CliError(f"not a file: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise CliError(f"cannot read image (unknown format or corrupt): {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def validate_flow_args(args: argparse.Namespace) -> dict:
    """Check the flow settings without importing JAX; returns FlowConfig keyword arguments."""
    if args.strategy not in _STRATEGIES:
        raise CliError(f"--strategy must be one of {', '.join(_STRATEGIES)}, got {args.strategy!r}")
    kw: dict = {"strategy": args.strategy, "zncc": bool(args.zncc)}
    if args.levels is not None:
        if args.levels < 1:
            raise CliError(f"--levels must be >= 1, got {args.levels}")
        kw["n_levels"] = int(args.levels)
    if args.fine_window is not None:
        kw["fine_window"] = _parse_size(args.fine_window)
    return kw


def make_config(kw: dict):  # noqa: ANN201 - FlowConfig
    """FlowConfig(**kw), its ValueError as a CliError (imports JAX)."""
    from jvslam.flow import FlowConfig

    try:
        return FlowConfig(**kw)
    except ValueError as e:
        raise CliError(str(e)) from None


def check_image_size(hw: tuple[int, int], cfg, what: str = "image") -> None:  # noqa: ANN001
    """CliError when (H, W) is too small for ``cfg.n_levels`` (coarsest pyramid level < 2 px),
    naming the largest usable --levels; checked before any compilation."""
    from jvslam.flow import pyramid_shapes

    def coarse(n: int) -> tuple[int, int]:
        return tuple(pyramid_shapes(hw, n)[-1])

    if min(coarse(cfg.n_levels)) >= 2:
        return
    best = 1
    while best < cfg.n_levels and min(coarse(best + 1)) >= 2:
        best += 1
    c = coarse(cfg.n_levels)
    raise CliError(
        f"{what} {hw[1]}x{hw[0]} px is too small for n_levels={cfg.n_levels} (the coarsest "
        f"pyramid level would be {c[1]}x{c[0]} px); use n_levels <= {best} (--levels {best})"
    )


def compiled_flow(cfg, hw: tuple[int, int], quiet: bool = False):  # noqa: ANN001, ANN201
    """The hierarchical flow for (H, W, 3) uint8 pairs, compiled once per machine and image size
    (:func:`jvslam._cache.compile_cached`); one stderr line before compiling and one after."""
    import numpy as np

    from jvslam import compile_cached
    from jvslam.flow import hierarchical_flow

    def flow_fn(img0, img1):  # noqa: ANN001, ANN202
        return hierarchical_flow(img0, img1, cfg)

    example = np.zeros((*hw, 3), np.uint8)
    try:
        return compile_cached(
            "flow",
            flow_fn,
            (example, example),
            static=cfg,
            label=f"flow for {hw[1]}x{hw[0]}",
            log=None if quiet else _common.info,
            packages=("flow",),
        )
    except ValueError as e:  # a static misuse found while tracing
        raise CliError(str(e)) from None


def run(args: argparse.Namespace) -> int:
    kw = validate_flow_args(args)
    if len(args.inputs) == 1:
        from jvslam.cli._flow_sequence import run_sequence

        return run_sequence(args, kw)
    if len(args.inputs) != 2:
        raise CliError(
            f"give two images (A B) or one sequence (folder, video, flight), got "
            f"{len(args.inputs)} inputs"
        )
    for flag in ("camera", "range", "video"):
        if getattr(args, flag) is not None:
            raise CliError(f"--{flag} is for sequences (one INPUT), not for an image pair")
    args.image_a, args.image_b = (Path(p) for p in args.inputs)
    return _run_pair(args, kw)


def _run_pair(args: argparse.Namespace, kw: dict) -> int:
    import numpy as np

    if args.out is not None and args.out.suffix.lower() not in (".flo", ".npz"):
        raise CliError(f"--out must end in .flo or .npz, got {args.out}")
    img0 = _read_rgb(args.image_a)
    img1 = _read_rgb(args.image_b)
    if img0.shape != img1.shape:
        raise CliError(
            f"image sizes differ: {args.image_a} is {img0.shape[1]}x{img0.shape[0]}, "
            f"{args.image_b} is {img1.shape[1]}x{img1.shape[0]}"
        )
    gt = None
    if args.gt is not None:
        from jvslam.flow import read_flo

        if not args.gt.is_file():
            raise CliError(f"ground-truth file not found: {args.gt}")
        try:
            gt = read_flo(args.gt)
        except ValueError as e:
            raise CliError(str(e)) from None
        if gt[0].shape[:2] != img0.shape[:2]:
            raise CliError(
                f"ground truth is {gt[0].shape[1]}x{gt[0].shape[0]}, images are "
                f"{img0.shape[1]}x{img0.shape[0]}"
            )

    import jax

    cfg = make_config(kw)
    check_image_size(img0.shape[:2], cfg, f"image {args.image_a}:")
    flow_fn = compiled_flow(cfg, img0.shape[:2], quiet=args.quiet)
    t0 = time.perf_counter()
    res = flow_fn(img0, img1)
    jax.block_until_ready(res.flow)
    t_first = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    res = flow_fn(img0, img1)
    jax.block_until_ready(res.flow)
    t_run = (time.perf_counter() - t0) * 1e3

    centers = np.asarray(res.centers)
    flow = np.asarray(res.flow)
    failed = np.asarray(res.failed, bool)
    quality = np.asarray(res.quality)
    summary: dict = {
        "image_a": str(args.image_a),
        "image_b": str(args.image_b),
        "size": [int(img0.shape[1]), int(img0.shape[0])],
        "strategy": args.strategy,
        "fine_window": list(cfg.finest().window),
        "n_windows": int(len(centers)),
        "n_failed": int(failed.sum()),
        "n_determinable": int(np.asarray(res.determinable, bool).sum()),
        "mean_quality": float(quality.mean()),
        "n_median_test_outliers": int((np.asarray(res.median_residual) > 2.0).sum()),
        "mean_flow_px": [float(v) for v in flow.mean(0)],
        "compile_ms": flow_fn.seconds * 1e3,
        "compile_source": flow_fn.source,
        "first_call_ms": t_first,
        "run_ms": t_run,
    }
    if cfg.zncc:
        summary["median_zncc"] = float(np.median(np.asarray(res.zncc)))
    if gt is not None:
        from jvslam.flow import sample_dense, sample_valid

        gflow, gvalid = gt
        ok = sample_valid(gvalid, centers)
        err = np.linalg.norm(flow - sample_dense(gflow, centers), axis=1)[ok]
        summary["epe"] = {
            "n_points": int(ok.sum()),
            "mean": float(err.mean()) if err.size else None,
            "median": float(np.median(err)) if err.size else None,
            "p90": float(np.percentile(err, 90)) if err.size else None,
            "frac_gt1": float((err > 1).mean()) if err.size else None,
            "mean_not_failed": float(err[~failed[ok]].mean()) if (~failed[ok]).any() else None,
        }
    if args.out is not None:
        from jvslam.flow import densify_grid, save_flow_npz, write_flo

        args.out.parent.mkdir(parents=True, exist_ok=True)
        if args.out.suffix.lower() == ".flo":
            dense = densify_grid(centers, flow, img0.shape[:2], mask=~failed)
            write_flo(args.out, dense)
        else:
            save_flow_npz(args.out, res, image_size=np.array(img0.shape[1::-1]))
        summary["out"] = str(args.out)
    if args.plot is not None:
        summary["plots"] = [str(p) for p in _plots(args.plot, img0, img1, res, cfg)]

    if args.json:
        _common.emit_json(summary)
    else:
        print(
            f"{summary['n_windows']} windows, {summary['n_failed']} failed, "
            f"{summary['n_median_test_outliers']} inconsistent with their neighbours, mean "
            f"quality {summary['mean_quality']:.3f}, run {t_run:.1f} ms "
            f"({'cache load' if flow_fn.source == 'cache' else 'compile'} "
            f"{summary['compile_ms']:.0f} ms)"
        )
        if "epe" in summary and summary["epe"]["mean"] is not None:
            e = summary["epe"]
            print(
                f"EPE mean {e['mean']:.3f} px, median {e['median']:.3f}, "
                f"> 1 px {100 * e['frac_gt1']:.1f} % ({e['n_points']} points)"
            )
        for k in ("out", "plots"):
            if k in summary:
                print(f"{k}: {summary[k]}")
    return 0


def _plots(out_dir: Path, img0, img1, res, cfg) -> list[Path]:  # noqa: ANN001
    """Flow field, relative depth and the error surface of the median-quality window."""
    import jax.numpy as jnp
    import numpy as np

    from jvslam.flow import combined_quality, relative_depth
    from jvslam.viz import plot_depth, plot_error_surface, plot_flow_field

    out_dir.mkdir(parents=True, exist_ok=True)
    centers = np.asarray(res.centers)
    failed = np.asarray(res.failed, bool)
    paths = [
        plot_flow_field(
            out_dir / "flow_field.png",
            img0,
            centers,
            np.asarray(res.flow),
            np.asarray(combined_quality(res.quality, res.median_residual)),
            failed,
            title="flow x3, colour: combined quality (Hessian and median test)",
        )
    ]
    rel, ok = relative_depth(jnp.asarray(res.flow), jnp.asarray(~failed))
    gs = tuple(res.grid_shape)
    if gs[0] * gs[1] == len(centers) and min(gs) > 1:
        paths.append(
            plot_depth(
                out_dir / "relative_depth.png",
                np.asarray(rel),
                gs,
                np.asarray(ok),
                img0,
                centers,
                label="relative depth (1/|flow|)",
            )
        )
    surf = _surface_for_plot(img0, img1, res, cfg)
    if surf is not None:
        tx, ty, ssd, path_xy, title = surf
        paths.append(
            plot_error_surface(out_dir / "error_surface.png", tx, ty, ssd, path_xy, title=title)
        )
    return paths


def _surface_for_plot(img0, img1, res, cfg):  # noqa: ANN001, ANN202
    """(tx, ty, ssd, path, title) of the median-quality window at level 0, or None if the flow
    core has no error_surface."""
    import numpy as np

    from jvslam.viz import window_surface

    q = np.asarray(res.quality)
    i = int(np.argsort(q)[len(q) // 2])
    return window_surface(img0, img1, res, cfg, i)
