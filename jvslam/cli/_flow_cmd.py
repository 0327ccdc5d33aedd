"""``jvslam flow A.png B.png``: hierarchical RGB template-matching flow between two images."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from jvslam.cli import _common
from jvslam.cli._common import CliError


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "flow",
        help="optical flow between two images (hierarchical RGB template matching)",
        description=(
            "Optical flow from image A to image B with jvslam's hierarchical RGB template "
            "matching (translation + rotation per window). Writes a dense Middlebury .flo "
            "(bilinear over the window centres) or a per-window .npz, optional plots, and "
            "with --gt the end-point error against a ground-truth .flo."
        ),
    )
    p.add_argument("image_a", type=Path, help="first image (PNG/JPEG, RGB)")
    p.add_argument("image_b", type=Path, help="second image, same size")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output file: .flo (dense, Middlebury) or .npz (per-window)",
    )
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="DIR",
        help="write flow-field, relative-depth and error-surface PNGs to DIR",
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
        help="ground-truth flow (.flo) for end-point-error statistics",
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


def run(args: argparse.Namespace) -> int:
    import numpy as np

    img0 = _read_rgb(args.image_a)
    img1 = _read_rgb(args.image_b)
    if img0.shape != img1.shape:
        raise CliError(
            f"image sizes differ: {args.image_a} is {img0.shape[1]}x{img0.shape[0]}, "
            f"{args.image_b} is {img1.shape[1]}x{img1.shape[0]}"
        )
    if args.out is not None and args.out.suffix.lower() not in (".flo", ".npz"):
        raise CliError(f"--out must end in .flo or .npz, got {args.out}")
    gt = None
    if args.gt is not None:
        from jvslam.flow._flo import read_flo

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

    from jvslam.flow import FlowConfig, hierarchical_flow

    try:
        kw: dict = {} if args.levels is None else {"n_levels": args.levels}
        if args.fine_window is not None:
            kw["fine_window"] = _parse_size(args.fine_window)
        cfg = FlowConfig(strategy=args.strategy, zncc=bool(args.zncc), **kw)
    except ValueError as e:
        raise CliError(str(e)) from None
    t0 = time.perf_counter()
    try:
        res = hierarchical_flow(img0, img1, cfg)
    except ValueError as e:  # e.g. an image too small for the window levels
        raise CliError(str(e)) from None
    jax.block_until_ready(res.flow)
    t_first = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    res = hierarchical_flow(img0, img1, cfg)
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
        "compile_ms": max(t_first - t_run, 0.0),
        "first_call_ms": t_first,
        "run_ms": t_run,
    }
    if cfg.zncc:
        summary["median_zncc"] = float(np.median(np.asarray(res.zncc)))
    if gt is not None:
        from jvslam.flow._flo import sample_dense, sample_valid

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
        from jvslam.flow._flo import densify_grid, save_flow_npz, write_flo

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
            f"(compile {summary['compile_ms']:.0f} ms)"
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

    from jvslam.flow._depth import relative_depth
    from jvslam.flow._flo import grid_shape
    from jvslam.flow._plots import plot_depth, plot_error_surface, plot_flow_field
    from jvslam.flow._quality import combined_quality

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
    try:
        gs = grid_shape(centers)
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
    except ValueError:
        pass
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

    from jvslam.flow._plots import window_surface

    q = np.asarray(res.quality)
    i = int(np.argsort(q)[len(q) // 2])
    return window_surface(img0, img1, res, cfg, i)
