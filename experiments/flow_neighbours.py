"""What the neighbour candidates of the flow hierarchy do, on every benchmark pair.

Runs ``hierarchical_flow`` with the defaults and with the ablations (own parent only:
``neighbour_levels=0``; finest level only: ``1``; plain minimum: ``neighbour_margin=1``; the
former ``gn_iters=(..., 3, 1)``) on the pairs of ``bench_flow.py``, in one process, and prints
mean EPE / fraction > 1 px / median ms per pair. ``--plot DIR`` writes per-window EPE maps
(own parent only vs default) of every pair as ``DIR/neighbour_epe_maps.png``.

    /work/venv/bin/python experiments/flow_neighbours.py [--runs N] [--plot DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

VARIANTS = {
    "default": {},
    "own parent only (neighbour_levels=0)": {"neighbour_levels": 0},
    "finest level only (neighbour_levels=1)": {"neighbour_levels": 1},
    "plain minimum (neighbour_margin=1)": {"neighbour_margin": 1.0},
    "gn_iters (6, 6, 5, 4, 3, 1)": {"gn_iters": (6, 6, 5, 4, 3, 1)},
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5, help="timed runs per variant and pair")
    ap.add_argument("--plot", type=Path, default=None, help="write EPE maps into this folder")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead")
    args = ap.parse_args(argv)

    from bench_flow import load_pairs, run_config

    from jvslam.flow import FlowConfig

    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    pairs, notes = load_pairs(quick=True)
    rows: list[dict] = []
    maps: dict[str, dict[str, np.ndarray]] = {}
    for pair in pairs:
        for name, kw in VARIANTS.items():
            res, err, ok, ts = run_config(pair, FlowConfig(**kw), args.runs)
            rows.append(
                {
                    "pair": pair.name,
                    "variant": name,
                    "epe_mean": float(err[ok].mean()),
                    "frac_epe_gt1": float((err[ok] > 1).mean()),
                    "ms_med": float(np.median(ts)),
                }
            )
            emap = np.where(ok, err, np.nan).reshape(res.grid_shape)
            maps.setdefault(pair.name, {})[name] = emap
            r = rows[-1]
            log(
                f"{pair.name:16s} {name:40s} EPE {r['epe_mean']:.3f}  >1px "
                f"{r['frac_epe_gt1']:.3f}  {r['ms_med']:6.1f} ms"
            )
    if args.plot:
        args.plot.mkdir(parents=True, exist_ok=True)
        _plot_maps(maps, args.plot / "neighbour_epe_maps.png")
        log(f"wrote {args.plot / 'neighbour_epe_maps.png'}")
    if args.json:
        json.dump({"rows": rows, "notes": notes}, sys.stdout, indent=2)
        print()
        return 0
    print("\n| pair | variant | mean EPE (px) | EPE > 1 px | ms median |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['pair']} | {r['variant']} | {r['epe_mean']:.3f} | {r['frac_epe_gt1']:.3f} | "
            f"{r['ms_med']:.1f} |"
        )
    if notes:
        print("\nNotes: " + "; ".join(notes))
    return 0


def _plot_maps(maps: dict[str, dict[str, np.ndarray]], path: Path) -> None:
    """EPE per window (log colour scale, 0.01-10 px), own parent only vs default, per pair."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

    names = ("own parent only (neighbour_levels=0)", "default")
    fig = Figure(figsize=(2.0 * len(maps) + 1.0, 4.6), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(maps), squeeze=False)
    norm = LogNorm(0.01, 10.0)
    im = None
    for j, (pair, by) in enumerate(maps.items()):
        for i, name in enumerate(names):
            e = by[name]
            ax = axes[i, j]
            im = ax.imshow(np.clip(e, 0.01, 10.0), norm=norm, cmap="magma")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(
                f"{pair}\n{'own parent' if i == 0 else 'neighbours'}: {np.nanmean(e):.3f} px",
                fontsize=8,
            )
    fig.colorbar(im, ax=axes, shrink=0.8, label="EPE per window (px)")
    fig.savefig(path)


if __name__ == "__main__":
    sys.exit(main())
