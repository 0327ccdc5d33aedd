"""``jvslam tune FLIGHT...``: tune noise levels and calibration values by gradient through
whole INS or EKF-SLAM replays."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from jvslam.cli._common import CliError, add_common_flags, add_topics_flag, emit_json, info

_INS = (
    "sigma_accel sigma_gyro sigma_accel_bias sigma_gyro_bias sigma_gps_h sigma_gps_v "
    "sigma_gps_bias_h sigma_gps_bias_v tau_gps_bias sigma_gps_vel sigma_gps_vel_v "
    "sigma_attitude sigma_baro sigma_baro_bias"
).split()
_SLAM_EXTRA = ["sigma_pixel", "t_offset_cam_to_imu", "R_cam_from_body"]


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "tune",
        help="tune filter noise levels by gradient through whole flight replays",
        description=(
            "Tune the GPS / attitude / baro aided INS's noise levels (and the camera time "
            "offset) -- or, with --filter slam, the EKF-SLAM's (plus the pixel noise and the "
            "camera mount) -- by gradient descent (optax Adam) through the whole replay of "
            "every FLIGHT, batched in one compiled call and sharded over every JAX device. "
            "The SLAM's discrete decisions (search, gates, RANSAC, births, deletions) are "
            "held at their values in each evaluation. Loss: "
            "innovation negative log-likelihood (nll, needs no ground truth), position error "
            "against ground truth (ate), NEES consistency (nees) or ate+nees. Early stopping "
            "on the --validate flights (held out). Writes the tuned values as a SlamConfig "
            "TOML ([slam] ins_* fields). See docs/tuning.md."
        ),
    )
    p.add_argument("flights", nargs="+", type=Path, help="training flights (MCAP / bag)")
    p.add_argument("--out", type=Path, required=True, help="tuned configuration (TOML)")
    p.add_argument("--loss", choices=("nll", "ate", "nees", "ate+nees"), default="nll",
                   help="objective (default nll; the others need ground truth gt_pose)")
    p.add_argument(
        "--params",
        default="all",
        metavar="A,B",
        help="comma-separated parameters to tune (default all INS noise levels; "
        f"known: {', '.join(_INS)}, t_offset_cam_to_imu; with --filter slam also "
        "sigma_pixel, R_cam_from_body, and not sigma_attitude while the FC attitude error is "
        "a state)",
    )
    p.add_argument("--filter", choices=("ins", "slam"), default="ins",
                   help="the filter replayed (default ins; slam decodes every frame: ~0.5 GB "
                   "per 30 s of 640x480 video, and its gradient costs minutes per flight)")
    p.add_argument("--calibration", default=None, metavar="CALIB.yaml|truth",
                   help="--filter slam: the camera calibration (a YAML from jvslam calibrate, "
                   "or 'truth' for simulated files); default: estimated from each flight")
    p.add_argument("--config", type=Path, default=None, metavar="SLAM.toml",
                   help="--filter slam: the SlamConfig TOML (capacities, gates; default: "
                   "defaults); its ins_* values and pixel_sigma are the starting values")
    p.add_argument("--validate", nargs="+", type=Path, default=[], metavar="FLIGHT",
                   help="held-out flights for early stopping and the reported scores")
    p.add_argument("--init", type=Path, default=None, metavar="TOML",
                   help="start from this SlamConfig TOML's ins_* values (default: defaults)")
    p.add_argument("--iterations", type=int, default=150, help="most iterations (default 150)")
    p.add_argument("--lr", type=float, default=0.1,
                   help="Adam learning rate in log units (default 0.1)")
    p.add_argument("--patience", type=int, default=20,
                   help="iterations without a new best before the step is reduced (default "
                   "20); with no reductions left the run stops")
    p.add_argument("--lr-decay", type=float, default=0.5,
                   help="factor on the step at each plateau; the run restarts from the best "
                   "iterate (default 0.5)")
    p.add_argument("--max-decays", type=int, default=3,
                   help="step reductions before a plateau ends the run (default 3; 0: stop at "
                   "the first plateau)")
    p.add_argument("--time-budget", type=float, default=None, metavar="S",
                   help="stop after S seconds of wall clock (compilation included)")
    p.add_argument("--chunk", type=int, default=128,
                   help="steps per rematerialised chunk of the gradient (memory, default 128)")
    p.add_argument("--gradient-mode", choices=("auto", "reverse", "forward"), default="auto",
                   help="how the gradient is computed (default auto: forward mode for the "
                   "SLAM with <= 16 free coordinates, reverse mode otherwise; docs/tuning.md)")
    p.add_argument("--settle", type=float, default=5.0, metavar="S",
                   help="seconds at the start excluded from the ground-truth losses")
    add_topics_flag(p)
    add_common_flags(p)
    p.set_defaults(func=run)
    return p


def _load_flight(path: Path, topics, settle: float, slam=None):
    """(flight, dataset); ``slam`` = (SlamConfig, calibration spec) prepares a SlamFlight."""
    import warnings

    from jvslam.io import DatasetError, read_mcap
    from jvslam.tune import prepare_ins_flight

    if not path.exists():
        raise CliError(f"file not found: {path}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = read_mcap(str(path), topics)
        if slam is None:
            return prepare_ins_flight(ds, settle_s=settle), ds
        from jvslam.pipeline import RunError, resolve_calibration
        from jvslam.tune import prepare_slam_flight

        cfg, spec = slam
        try:
            calib, _ = resolve_calibration(ds, spec, info)
        except RunError as e:
            raise CliError(str(e)) from None
        return prepare_slam_flight(ds, calib, cfg, settle_s=settle), ds
    except (DatasetError, ValueError, KeyError) as e:
        raise CliError(f"{path}: {e}") from None


def run(args: argparse.Namespace) -> int:
    if args.iterations < 1:
        raise CliError(f"--iterations must be >= 1, got {args.iterations}")
    if not args.lr > 0:
        raise CliError(f"--lr must be > 0, got {args.lr}")
    from jvslam.tune._optimise import check_schedule

    try:
        check_schedule(args.patience, args.lr_decay, args.max_decays)
    except ValueError as e:  # the flag names: --lr-decay, --max-decays, --patience
        raise CliError("--" + str(e).replace("_", "-")) from None
    slam = args.filter == "slam"
    if not slam and (args.calibration is not None or args.config is not None):
        raise CliError("--calibration and --config are for --filter slam")
    cfg = None
    if slam:
        from jvslam.filters import SlamConfig

        if args.config is not None and not args.config.exists():
            raise CliError(f"--config: no such file {args.config}")
        try:
            cfg = SlamConfig.from_toml(args.config) if args.config else SlamConfig()
        except (ValueError, TypeError, OSError) as e:
            raise CliError(f"--config {args.config}: {e}") from None
        if args.calibration not in (None, "truth") and not Path(args.calibration).exists():
            raise CliError(f"--calibration: no such file {args.calibration}")
    if slam:
        from jvslam.tune._params import slam_noise_names

        known = list(slam_noise_names(cfg)) + _SLAM_EXTRA
        default = list(slam_noise_names(cfg))
    else:
        known, default = _INS + ["t_offset_cam_to_imu"], _INS
    names = default if args.params == "all" else [s.strip() for s in args.params.split(",") if s]
    bad = [n for n in names if n not in known]
    if bad:
        raise CliError(f"--params: unknown {bad} for --filter {args.filter}; known: {known}")
    if not args.out.parent.exists():
        raise CliError(f"--out: folder {args.out.parent} does not exist")
    initial = {}
    if args.init is not None:
        import tomllib

        try:
            data = tomllib.loads(args.init.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise CliError(f"--init {args.init}: {e}") from None
        data = data.get("slam", data)
        initial = {
            k[4:]: float(v) for k, v in data.items() if k.startswith("ins_") and k[4:] in _INS
        }
        if slam:
            initial = {k: v for k, v in initial.items() if k in slam_noise_names(cfg)}
            if "pixel_sigma" in data:
                initial["sigma_pixel"] = float(data["pixel_sigma"])

    from jvslam import enable_compilation_cache
    from jvslam.tune import (
        InsModel,
        Loss,
        SlamModel,
        ins_param_set,
        slam_param_set,
        tune,
        write_tuned_toml,
    )

    enable_compilation_cache()
    quiet = args.quiet or args.json
    if not quiet:
        info(f"reading {len(args.flights) + len(args.validate)} flight(s)...")
    spec = (cfg, args.calibration) if slam else None
    train = [_load_flight(f, args.topics, args.settle, spec)[0] for f in args.flights]
    val = [_load_flight(f, args.topics, args.settle, spec)[0] for f in args.validate]
    ins_parts = [fl.ins if slam else fl for fl in train + val]
    loss = Loss.named(args.loss)
    if loss.needs_ground_truth:
        for f, fl in zip(args.flights + args.validate, ins_parts, strict=True):
            if not bool(fl.gt_valid.any()):
                raise CliError(f"{f}: --loss {args.loss} needs ground truth (gt_pose); none here")
    calib = {}
    if "t_offset_cam_to_imu" in names:
        calib["t_offset_cam_to_imu"] = float(ins_parts[0].offset0)
    if "R_cam_from_body" in names:
        import numpy as np

        calib["R_cam_from_body"] = np.asarray(train[0].R_cam_from_body, np.float64)
    try:
        if slam:
            pset = slam_param_set(cfg, initial, tune=names, calibration=calib)
        else:
            pset = ins_param_set(initial, tune=names, calibration=calib)
    except ValueError as e:
        raise CliError(str(e)) from None
    if not quiet:
        import jax

        info(
            f"tuning {len(pset.free)} parameter(s) on {len(train)} flight(s) "
            f"({sum(len(f.t_cam) for f in ins_parts[: len(train)])} steps) over "
            f"{len(jax.devices())} device(s); the first iteration compiles the gradient "
            "(minutes)..."
        )
    model = SlamModel(cfg, chunk=min(args.chunk, 32)) if slam else InsModel(chunk=args.chunk)
    if not quiet:
        from jvslam.tune import gradient_mode_for

        info(f"gradient by {gradient_mode_for(model, pset, args.gradient_mode)} mode")
    res = tune(
        train,
        pset,
        model=model,
        loss=loss,
        validate=val,
        max_iterations=args.iterations,
        learning_rate=args.lr,
        patience=args.patience,
        lr_decay=args.lr_decay,
        max_decays=args.max_decays,
        time_budget_s=args.time_budget,
        progress=not quiet,
        gradient_mode=args.gradient_mode,
    )
    comment = (
        f"loss {args.loss}, {len(train)} training / {len(val)} validation flight(s), "
        f"best iteration {res.best_iteration} of {len(res.history)} ({res.stopped})"
    )
    write_tuned_toml(res, args.out, base=cfg, comment=comment)
    summary = res.summary() | {"out": str(args.out), "loss": args.loss}
    summary.pop("initial", None)
    summary["initial_values"] = res.initial
    if args.json:
        emit_json(summary)
    else:
        key = "validation" if res.validation_metrics is not None else "train"
        m0 = res.initial_validation_metrics if key == "validation" else res.initial_train_metrics
        m1 = res.validation_metrics if key == "validation" else res.train_metrics
        print(f"tuned {len(pset.free)} parameter(s) in {res.wall_s:.0f} s "
              f"({len(res.history)} iterations, {res.stopped}); wrote {args.out}")
        print(f"{'parameter':22s} {'initial':>12s} {'tuned':>12s}")
        for p in pset.free:
            a, b = res.initial[p.name], res.values[p.name]
            if p.transform == "so3":  # a rotation: how far it moved
                import numpy as np

                R = np.asarray(a, np.float64).T @ np.asarray(b, np.float64)
                ang = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
                print(f"{p.name:22s} {'R0':>12s} {f'R0 + {ang:.3f} deg':>12s}")
            else:
                print(f"{p.name:22s} {a:12.4g} {b:12.4g}")
        print(f"{key}: NLL/step {m0['nll_per_step']:.4f} -> {m1['nll_per_step']:.4f}", end="")
        if m1["n_gt"] > 0:
            print(f", position RMSE {m0['position_rmse_m']:.3f} -> {m1['position_rmse_m']:.3f} m"
                  f", NEES/dof {m0['nees_per_dof']:.2f} -> {m1['nees_per_dof']:.2f}", end="")
        print()
        sys.stdout.flush()
    return 0
