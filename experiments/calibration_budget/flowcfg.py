# ruff: noqa: E702, E402, E701, UP031, I001
# Diagnostics of the flight calibration error budget (docs/calibration.md); scratch files in _scratch.SCRATCH
# ($JVSLAM_CALIB_SCRATCH, default <jvslam cache>/calibration_budget), flights given as arguments.
"""Flow configs vs exact flow on a window of a cached flight: flow error and pair-rotation error."""
import sys as _sys
from pathlib import Path

_sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scratch import SCRATCH  # noqa: E402

import pickle
import sys
import time
import warnings

import numpy as np

warnings.simplefilter("ignore")
import jax.numpy as jnp

from jvslam.calibration._flight import fit_pairs
from jvslam.flow import FlowConfig, build_pyramid, hierarchical_flow_pyr
from jvslam.io import read_mcap

mcap, cache, exact = sys.argv[1:4]
which = sys.argv[4:]
d = pickle.load(open(cache, "rb")); x = pickle.load(open(exact, "rb"))
ks = x["ks"]; ex = x["exact"]; pt = d["phi_true"][ks]
ds = read_mcap(mcap); images = ds.images["camera"]
CFGS = {
    "cur": dict(n_levels=5, gn_iters=(6, 5, 4, 2, 1)),
    "iters": dict(n_levels=5, gn_iters=(6, 5, 4, 4, 4)),
    "fa": dict(n_levels=5, gn_iters=(6, 5, 4, 2, 2), gn_variant="forward_additive"),
    "l6": dict(n_levels=6, gn_iters=(6, 6, 5, 4, 2, 1)),
    "fine26": dict(n_levels=5, gn_iters=(6, 5, 4, 2, 1), fine_window=(26, 19)),
    "tol": dict(n_levels=5, gn_iters=(6, 5, 4, 4, 8), gn_tol=1e-5, gn_final_step=True),
}
imgs = {}
for name in which:
    cfg = FlowConfig(**CFGS[name])
    t = time.perf_counter()
    F, W, Cs = [], [], None
    for j, k in enumerate(ks):
        for kk in (k, k + 1):
            if kk not in imgs:
                imgs[kk] = build_pyramid(jnp.asarray(images[int(kk)]), 6)
        p0, p1 = imgs[k][: cfg.n_levels], imgs[k + 1][: cfg.n_levels]
        med = np.nanmedian(ex[j], 0) if np.isfinite(ex[j]).any() else np.zeros(2)
        res = hierarchical_flow_pyr(p0, p1, cfg, None, jnp.asarray([med[0], med[1], 0.0], jnp.float32))
        fl = np.asarray(res.flow, np.float64)
        ok = np.asarray(res.determinable) & ~np.asarray(res.failed) & (np.asarray(res.median_residual) < 3.0)
        F.append(fl); W.append(np.where(ok, np.clip(np.asarray(res.quality, np.float64), 0.05, 1), 0.0))
        Cs = np.asarray(res.centers, np.float64)
        for kk in list(imgs):
            if kk < k: del imgs[kk]
    tt = time.perf_counter() - t
    F, W = np.stack(F), np.stack(W)
    # exact flow at these centres (only if same centres as the cache)
    if Cs.shape == d["rot"].centers.shape and np.allclose(Cs, d["rot"].centers):
        use = (W > 0) & np.isfinite(ex).all(-1)
        e = (F - ex)[use]; exu = ex[use]
        rows = np.broadcast_to(Cs[None, :, 1], use.shape)[use]
        sc = [np.sum(F[use][:, k] * exu[:, k]) / np.sum(exu[:, k] ** 2) for k in range(2)]
        far = rows < 300
        scf = [np.sum(F[use][far][:, k] * exu[far][:, k]) / np.sum(exu[far][:, k] ** 2) for k in range(2)]
        print(f"[{name}] flow err mean {e.mean(0).round(4)} rms {np.sqrt((e**2).mean(0)).round(4)} scale {np.round(sc,4)} far-scale {np.round(scf,4)}")
    r = fit_pairs(d["cam_true"], Cs, F, W)
    ok = r["n_used"] >= 0.25 * W.shape[1]
    ee = r["phi"] - pt
    s = [np.sum(r["phi"][ok, k] * pt[ok, k]) / np.sum(pt[ok, k] ** 2) for k in range(3)]
    print(f"[{name}] {tt:.0f}s windows/pair used {np.mean((W>0).sum(1)):.0f}/{W.shape[1]}, pairs ok {ok.sum()}/{len(ks)}; rot err mean mrad {np.round(1e3*ee[ok].mean(0),3)} std {np.round(1e3*ee[ok].std(0),3)} scale {np.round(s,4)}", flush=True)
    pickle.dump(dict(F=F, W=W, C=Cs, r=r), open(SCRATCH / f"flowcfg_{name}.pkl", "wb"))
