"""Does ``FlowResult.failed`` flag the windows with a large error (issue 14)?

Full-frame ``hierarchical_flow`` (defaults) on pairs with exact ground truth, split in two:

- **choice** (the threshold is chosen here): the benchmark pairs of ``experiments/bench_flow.py``
  -- Middlebury RubberWhale (6 levels, 1002 windows with GT), the simulator pair of seed 0
  (normal and low contrast), the GoPro photo warp (normal and 20 % contrast + noise), the
  procedural low-contrast texture;
- **check** (never used to choose): the held-out simulator pairs of ``bench_flow.py`` (seeds 1,
  2, 3, 2 pairs each, normal and low contrast) and Middlebury at 5 levels (256 larger-context
  windows, the pair of ``tests/test_flow_core.py``).

For each window: ``combined_quality`` (Hessian quality and the neighbours' median test),
``determinable`` and ``not_converged`` (the former ``failed``: last LM step > ``gn_fail_step``).
``failed = ~determinable | combined_quality < t``; ``t`` is chosen on the choice pairs as the
value that maximises the flag's ROC AUC for EPE > 1 px (for a binary flag, (TPR + TNR) / 2,
i.e. Youden's J), among the thresholds that flag at most ``--max-flagged`` of the windows.
Prints the choice curve, and per pair and pooled (choice, check): fraction flagged, the AUC of
the flag for EPE > 1 px and > 0.5 px, the former flag's and the continuous ``combined_quality``'s.

    nice -n 10 .venv/bin/python experiments/flow_failed_flag.py [--cache /tmp/jvslam_flow_pairs]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

os.environ.setdefault(
    "JVSLAM_SHARED_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data")
)

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Mann-Whitney ROC AUC (ties averaged); NaN without positives or negatives."""
    from scipy.stats import rankdata

    p = np.asarray(positive, bool)
    if p.all() or not p.any():
        return float("nan")
    r = rankdata(np.asarray(score, float))
    return float((r[p].sum() - p.sum() * (p.sum() + 1) / 2) / (p.sum() * (~p).sum()))


def windows(pair, cfg) -> dict[str, np.ndarray]:  # noqa: ANN001
    """Per-window measures of ``hierarchical_flow`` on ``pair`` (windows with GT only)."""
    import jvslam.flow as F
    from jvslam.flow._flo import sample_dense, sample_valid

    r = F.hierarchical_flow(pair.img0, pair.img1, cfg)
    c = np.asarray(r.centers)
    v = sample_valid(pair.valid, c)
    e = np.linalg.norm(np.asarray(r.flow) - sample_dense(pair.flow, c), axis=1)
    return {
        "epe": e[v],
        "det": np.asarray(r.determinable)[v],
        "comb": np.asarray(F.combined_quality(r.quality, r.median_residual))[v],
        "q": np.asarray(r.quality)[v],
        "r": np.asarray(r.median_residual)[v],
        "sig": np.sqrt(np.linalg.eigvalsh(np.asarray(r.cov, np.float64))[:, 1])[v],
        "nc": np.asarray(r.not_converged)[v],
        "failed": np.asarray(r.failed)[v],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, default=Path("/tmp/jvslam_flow_pairs"))
    ap.add_argument("--max-flagged", type=float, default=0.1)
    ap.add_argument("--dump", type=Path, default=None, help="save the per-window data (npz)")
    args = ap.parse_args(argv)

    from flow_precision import load_pairs

    import jvslam.flow as F
    from jvslam.sim import _footage as syn

    aerial = load_pairs(args.cache, True)
    mb = syn.middlebury_pair()
    choice = [(mb, F.FlowConfig())] + [(p, F.FlowConfig()) for p in aerial
                                        if not p.name.startswith("held")]  # fmt: skip
    check = [(p, F.FlowConfig()) for p in aerial if p.name.startswith("held")]
    check.append((dataclasses.replace(mb, name="middlebury-5-levels"), F.FlowConfig(n_levels=5)))
    data = {}
    for p, cfg in choice + check:
        print(f"# {p.name}", file=sys.stderr, flush=True)
        data[p.name] = windows(p, cfg)
    if args.dump:
        np.savez(args.dump, **{f"{n}|{k}": v for n, d in data.items() for k, v in d.items()})
    names_choice = [p.name for p, _ in choice]
    names_check = [p.name for p, _ in check]

    def pool(names: list[str]) -> dict[str, np.ndarray]:
        return {k: np.concatenate([data[n][k] for n in names]) for k in data[names[0]]}

    a = pool(names_choice)
    pos = a["epe"] > 1.0
    print(f"choice pairs: {len(pos)} windows, {pos.sum()} with EPE > 1 px\n")
    print("| t | flagged | AUC (EPE > 1 px) | TPR | FPR |")
    print("|---|---|---|---|---|")
    best = (-1.0, None)
    for t in np.round(np.arange(0.05, 0.971, 0.01), 3):
        flag = ~a["det"] | (a["comb"] < t)
        au = roc_auc(flag, pos)
        if round(t * 100) % 5 == 0:
            print(
                f"| {t:.2f} | {flag.mean():.3f} | {au:.3f} | {flag[pos].mean():.3f} | "
                f"{flag[~pos].mean():.3f} |"
            )
        if flag.mean() <= args.max_flagged and au > best[0]:
            best = (au, float(t))
    print(
        f"\nchosen t = {best[1]} (AUC {best[0]:.3f} on the choice pairs); "
        f"FlowConfig.fail_quality = {F.FlowConfig().fail_quality}\n"
    )
    t = F.FlowConfig().fail_quality
    print("| set | pair | windows | EPE > 1 px | flagged (failed) | AUC failed, EPE > 1 | "
          "AUC failed, EPE > 0.5 | AUC former flag (not_converged) | flagged former | "
          "AUC combined_quality (continuous) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = [("choice", n, [n]) for n in names_choice] + [("choice", "pooled", names_choice)]
    rows += [("check", n, [n]) for n in names_check] + [("check", "pooled", names_check)]
    rows += [("all", "pooled", names_choice + names_check)]
    for s, label, names in rows:
        d = pool(names)
        flag = d["failed"]
        assert np.array_equal(flag, ~d["det"] | (d["comb"] < t))
        p1, p05 = d["epe"] > 1.0, d["epe"] > 0.5
        print(f"| {s} | {label} | {len(p1)} | {p1.sum()} | {flag.mean():.3f} | "
              f"{roc_auc(flag, p1):.3f} | {roc_auc(flag, p05):.3f} | {roc_auc(d['nc'], p1):.3f} | "
              f"{d['nc'].mean():.3f} | {roc_auc(-d['comb'], p1):.3f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
