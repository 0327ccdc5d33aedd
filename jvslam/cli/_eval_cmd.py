"""``jvslam eval EST GT``: trajectory errors of an estimate against ground truth (as evo)."""

from __future__ import annotations

import argparse
from pathlib import Path

from jvslam.cli._common import CliError, add_common_flags, emit_json, info


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "eval",
        help="trajectory errors (ATE, APE rotation, RPE) of an estimate against ground truth",
        description=(
            "Associate an estimated trajectory with ground truth by time stamp, align it "
            "(Umeyama SE(3) by default) and report the ATE, the rotation error and the RPE, with "
            "the same definitions and numbers as evo's evo_ape / evo_rpe. Files: TUM "
            "('t tx ty tz qx qy qz qw', seconds) or EuRoC CSV (ns, p, q w x y z). "
            "See docs/eval.md."
        ),
    )
    p.add_argument("est", type=Path, help="estimated trajectory (TUM .txt or EuRoC .csv)")
    p.add_argument("gt", type=Path, help="ground-truth trajectory (TUM .txt or EuRoC .csv)")
    p.add_argument(
        "--format",
        choices=("auto", "tum", "euroc"),
        default="auto",
        help="file format of both files (default auto: .csv or commas -> euroc, else tum)",
    )
    p.add_argument(
        "--align",
        choices=("se3", "sim3", "scale", "origin", "none"),
        default="se3",
        help="alignment of the estimate to the ground truth: se3 (rigid Umeyama, default), "
        "sim3 (with scale, for monocular estimates), scale (scale only), origin (first pose "
        "onto first pose) or none",
    )
    p.add_argument(
        "--n-align",
        type=int,
        default=-1,
        metavar="N",
        help="fit the alignment on the first N matched poses only (default: all)",
    )
    p.add_argument(
        "--max-diff",
        type=float,
        default=0.01,
        metavar="S",
        help="largest time-stamp difference accepted when matching poses (s, default 0.01)",
    )
    p.add_argument(
        "--offset",
        type=float,
        default=0.0,
        metavar="S",
        help="time offset added to the estimate's stamps for matching (s, default 0)",
    )
    p.add_argument(
        "--sync",
        choices=("nearest", "interpolate"),
        default="nearest",
        help="nearest poses (default, as evo) or interpolate the denser trajectory at the "
        "sparser one's stamps (linear position, slerp attitude)",
    )
    p.add_argument(
        "--rpe-delta",
        type=float,
        default=1.0,
        metavar="D",
        help="RPE window (default 1; in --rpe-unit)",
    )
    p.add_argument(
        "--rpe-unit",
        choices=("f", "m", "s"),
        default="f",
        help="RPE window unit: f frames (default), m metres travelled, s seconds",
    )
    p.add_argument(
        "--all-pairs",
        action="store_true",
        help="RPE over all pairs delta apart (overlapping) instead of consecutive pairs",
    )
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="DIR",
        help="write trajectory.png (top view), ape.png (error over time), rpe.png to DIR",
    )
    p.add_argument(
        "--plane",
        choices=("xy", "xz", "yz"),
        default="xy",
        help="plane of the trajectory plot (default xy: north-east for NED files)",
    )
    add_common_flags(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from jvslam import eval as je

    if args.max_diff < 0:
        raise CliError(f"--max-diff must be >= 0, got {args.max_diff:g}")
    if args.rpe_delta <= 0:
        raise CliError(f"--rpe-delta must be positive, got {args.rpe_delta:g}")
    if args.rpe_unit == "f" and args.rpe_delta != int(args.rpe_delta):
        raise CliError(f"--rpe-delta in frames must be an integer, got {args.rpe_delta:g}")
    try:
        est = je.read_trajectory(args.est, args.format)
        gt = je.read_trajectory(args.gt, args.format)
        res = je.compare(
            est,
            gt,
            align=args.align,
            max_diff=args.max_diff,
            offset=args.offset,
            rpe_delta=args.rpe_delta,
            rpe_unit=args.rpe_unit,
            all_pairs=args.all_pairs,
            sync=args.sync,
            n_align=args.n_align,
        )
    except je.EvalError as e:
        raise CliError(str(e)) from None
    summary = res.summary()
    summary["estimate"], summary["ground_truth"] = str(args.est), str(args.gt)
    plots: list[str] = []
    if args.plot is not None:
        plots = _plots(args.plot, res, args.plane)
        if not args.json:
            info(f"plots: {', '.join(plots)}")
    summary["plots"] = plots
    if args.json:
        emit_json(summary)
    else:
        print(format_table(summary))
    return 0


def format_table(s: dict) -> str:
    """The human summary printed by ``jvslam eval``."""
    cols = ("rmse", "mean", "median", "std", "min", "max")
    lines = [f"jvslam eval: {s['estimate']} vs {s['ground_truth']}"]
    lines.append(
        f"  matched {s['matches']} of {s['poses']['estimate']} estimated poses "
        f"({s['poses']['ground_truth']} ground truth; max diff {s['max_diff_s']:g} s, "
        f"offset {s['offset_s']:g} s): {s['duration_s']:.2f} s, "
        f"{s['gt_path_length_m']:.2f} m of ground truth"
    )
    a = s["align"]
    if a["method"] != "none":
        import numpy as np

        R = np.asarray(a["rotation"])
        ang = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        t = ", ".join(f"{v:.4g}" for v in a["translation_m"])
        lines.append(
            f"  alignment {a['method']}: rotation {ang:.3f} deg, translation [{t}] m, "
            f"scale {a['scale']:.6g}"
        )
    else:
        lines.append("  alignment: none")
    head = f"  {'':<22}" + "".join(f"{c:>11}" for c in cols)
    lines.append(head)

    def row(name: str, st: dict) -> str:
        return f"  {name:<22}" + "".join(f"{st[c]:>11.5g}" for c in cols)

    lines.append(row("ATE (m)", s["ate_m"]))
    lines.append(row("APE rotation (deg)", s["ape_rot_deg"]))
    att = s["attitude_deg"]
    for k in ("roll", "pitch", "yaw"):
        lines.append(row(f"  |{k}| error (deg)", att[k]))
    r = s.get("rpe")
    if r:
        unit = {"f": "frame" if r["delta"] == 1 else "frames", "m": "m", "s": "s"}[r["unit"]]
        lines.append(f"  RPE over {r['delta']:g} {unit}, {r['pairs']} pairs:")
        lines.append(row("  translation (m)", r["trans_m"]))
        lines.append(row("  rotation (deg)", r["rot_deg"]))
    return "\n".join(lines)


def _plots(out: Path, res, plane: str) -> list[str]:  # noqa: ANN001 - jvslam.eval.Comparison
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CliError(f"cannot create plot folder {out}: {e.strerror}") from None
    ax_i = {"x": 0, "y": 1, "z": 2}
    i0, i1 = ax_i[plane[0]], ax_i[plane[1]]
    t0 = res.gt.t[0]
    written = []

    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(res.gt_raw.p[:, i0], res.gt_raw.p[:, i1], "k-", lw=1.5, label="ground truth")
    ax.plot(
        res.est.p[:, i0],
        res.est.p[:, i1],
        "-",
        lw=1,
        color="tab:blue",
        label=f"estimate ({res.align} aligned)" if res.align != "none" else "estimate",
    )
    ax.plot(res.gt.p[0, i0], res.gt.p[0, i1], "go", ms=6, label="start")
    ax.set_xlabel(f"{plane[0]} (m)")
    ax.set_ylabel(f"{plane[1]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title(f"trajectory ({plane} plane)")
    fig.tight_layout()
    written.append(_save(fig, out / "trajectory.png", plt))

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    axes[0].plot(res.ate.t - t0, res.ate.values, lw=1)
    axes[0].axhline(
        res.ate.stats["rmse"],
        color="tab:red",
        ls="--",
        lw=1,
        label=f"rmse {res.ate.stats['rmse']:.4g} m",
    )
    axes[0].set_ylabel("ATE (m)")
    axes[0].legend(fontsize=8)
    for k, (name, col) in enumerate(
        zip(("roll", "pitch", "yaw"), ("tab:red", "tab:green", "tab:blue"), strict=True)
    ):
        axes[1].plot(
            res.attitude.t - t0,
            res.attitude.rpy_deg[:, k],
            lw=0.8,
            color=col,
            label=f"{name} error",
        )
    axes[1].plot(res.ape_rot.t - t0, res.ape_rot.values, "k-", lw=1, label="angle")
    axes[1].set_ylabel("attitude error (deg)")
    axes[1].set_xlabel("t (s)")
    axes[1].legend(fontsize=8, ncol=4)
    axes[0].set_title("absolute errors over time")
    fig.tight_layout()
    written.append(_save(fig, out / "ape.png", plt))

    if res.rpe is not None:
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        axes[0].plot(res.rpe.trans.t - t0, res.rpe.trans.values, ".-", lw=0.8, ms=2)
        axes[0].set_ylabel("RPE translation (m)")
        axes[1].plot(res.rpe.rot.t - t0, res.rpe.rot.values, ".-", lw=0.8, ms=2, color="tab:orange")
        axes[1].set_ylabel("RPE rotation (deg)")
        axes[1].set_xlabel("t (s)")
        unit = {"f": "frames", "m": "m", "s": "s"}[res.rpe.unit]
        axes[0].set_title(f"relative pose error over {res.rpe.delta:g} {unit}")
        fig.tight_layout()
        written.append(_save(fig, out / "rpe.png", plt))
    return written


def _save(fig, path: Path, plt) -> str:  # noqa: ANN001
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
