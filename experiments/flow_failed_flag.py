"""How well does ``FlowResult.failed`` flag the windows with a large error (issue 14)?

Full-frame ``hierarchical_flow`` (defaults; 5 levels on the 584x388 Middlebury pair) on the
pairs with exact ground truth that need no simulator rendering: Middlebury RubberWhale, the
GoPro photo warp (normal and 20 % contrast + noise) and the procedural low-contrast texture.
Prints, per pair, the fraction of windows flagged and their mean EPE, and, pooled, the ROC AUC
for EPE > 1 px of ``failed``, of a candidate definition (``~determinable | median_residual >
2``) and of the quality measures (score = minus the quality; 0.5 = no information).

    nice -n 10 .venv/bin/python experiments/flow_failed_flag.py
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault(
    "JVSLAM_SHARED_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data")
)

import numpy as np  # noqa: E402


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Mann-Whitney ROC AUC (ties averaged); NaN without positives or negatives."""
    from scipy.stats import rankdata

    p = np.asarray(positive, bool)
    if p.all() or not p.any():
        return float("nan")
    r = rankdata(np.asarray(score, float))
    return float((r[p].sum() - p.sum() * (p.sum() + 1) / 2) / (p.sum() * (~p).sum()))


def main() -> int:
    import jvslam.flow as F
    from jvslam.flow._flo import sample_dense, sample_valid
    from jvslam.sim import _footage as syn

    warp = syn.real_warp_pair("gopro", 60)
    pairs = [syn.middlebury_pair(), warp]
    if warp is not None:
        pairs.append(syn.low_contrast(warp, 0.2, 2.0, seed=1))
    pairs.append(syn.low_contrast(syn.procedural_pair(0), 0.2, 2.0, seed=2))
    pooled = {k: [] for k in ("epe", "failed", "det", "r", "q")}
    print("| pair | windows with GT | failed | mean EPE failed | mean EPE others |")
    print("|---|---|---|---|---|")
    for p in [q for q in pairs if q is not None]:
        cfg = F.FlowConfig(n_levels=5) if p.img0.shape[0] < 480 else F.FlowConfig()
        r = F.hierarchical_flow(p.img0, p.img1, cfg)
        c = np.asarray(r.centers)
        v = sample_valid(p.valid, c)
        e = np.linalg.norm(np.asarray(r.flow) - sample_dense(p.flow, c), axis=1)[v]
        f = np.asarray(r.failed)[v]
        for k, a in (
            ("epe", e),
            ("failed", f),
            ("det", np.asarray(r.determinable)[v]),
            ("r", np.asarray(r.median_residual)[v]),
            ("q", np.asarray(r.quality)[v]),
        ):
            pooled[k].append(a)  # fmt: skip
        ef = f"{e[f].mean():.3f}" if f.any() else "-"
        print(f"| {p.name} | {v.sum()} | {f.mean():.3f} | {ef} | {e[~f].mean():.3f} |")
    a = {k: np.concatenate(v) for k, v in pooled.items()}
    pos = a["epe"] > 1.0
    cand = ~a["det"] | (a["r"] > 2.0)
    comb = np.asarray(F.combined_quality(a["q"], a["r"]))
    print(f"\npooled: {len(pos)} windows, {pos.sum()} with EPE > 1 px\n")
    print("| measure | flagged | ROC AUC (EPE > 1 px) |")
    print("|---|---|---|")
    print(f"| failed (last LM step > gn_fail_step) | {a['failed'].mean():.3f} | "
          f"{roc_auc(a['failed'], pos):.3f} |")  # fmt: skip
    print(f"| ~determinable or median test r > 2 | {cand.mean():.3f} | {roc_auc(cand, pos):.3f} |")
    print(f"| quality (Hessian) | | {roc_auc(-a['q'], pos):.3f} |")
    print(f"| median test | | {roc_auc(a['r'], pos):.3f} |")
    print(f"| combined_quality | | {roc_auc(-comb, pos):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
