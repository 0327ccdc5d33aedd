# ruff: noqa: E402, I001
"""Where the flight calibration's stage-1 time goes (docs/calibration.md, "Runtime").

Per frame pair of one flight window: JPEG decode, pyramid build, the flow
(``hierarchical_flow_pyr``, blocked), the host transfer, then the pair fits (``fit_pairs``);
for several flow settings (window levels, LM iterations), each after one warm-up pair, and the
flow of B pairs in one vmapped call.

    nice -n 10 python experiments/calibration_budget/profile_flow.py FLIGHT.mcap --window 20:26
"""
import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("flight")
    ap.add_argument("--window", default="20:26")
    ap.add_argument("--configs", default="5:6,6,5,4,4,4;5:6,6,5,4,2,1;4:6,6,5,4,4,4;5:3,3,3,2,2,2")
    ap.add_argument("--batch", type=int, default=8)
    a = ap.parse_args()
    import jax
    import jax.numpy as jnp

    from jvslam.calibration._flight import _default_camera, fit_pairs
    from jvslam.flow import FlowConfig, build_pyramid, hierarchical_flow_pyr
    from jvslam.io import read_mcap

    ds = read_mcap(a.flight)
    images = ds.images["camera"]
    rel = (images.t_ns - images.t_ns[0]) * 1e-9
    w0, w1 = (float(x) for x in a.window.split(":"))
    idx = np.flatnonzero((rel >= w0) & (rel <= w1))
    t = time.perf_counter()
    imgs = [images[int(i)] for i in idx]
    t_dec = (time.perf_counter() - t) / len(idx)
    print(f"{len(idx)} frames; decode {t_dec * 1e3:.1f} ms/frame")
    cam = _default_camera(ds, "camera")
    for spec in a.configs.split(";"):
        nl, its = spec.split(":")
        nl = int(nl)
        its = tuple(int(x) for x in its.split(","))
        cfg = FlowConfig(n_levels=nl, gn_iters=its[-nl:])
        bp = jax.jit(lambda x: build_pyramid(x, nl))  # noqa: B023
        pyrs = [bp(jnp.asarray(imgs[0])), bp(jnp.asarray(imgs[1]))]
        jax.block_until_ready(pyrs)
        t = time.perf_counter()
        pyrs = [bp(jnp.asarray(im)) for im in imgs]
        jax.block_until_ready(pyrs)
        t_pyr = (time.perf_counter() - t) / len(imgs)
        init = jnp.zeros(3, jnp.float32)
        r = hierarchical_flow_pyr(pyrs[0], pyrs[1], cfg, None, init)
        jax.block_until_ready(r.flow)
        t = time.perf_counter()
        res = []
        for j in range(1, len(pyrs)):
            r = hierarchical_flow_pyr(pyrs[j - 1], pyrs[j], cfg, None, init)
            jax.block_until_ready(r.flow)
            res.append(r)
        t_flow = (time.perf_counter() - t) / (len(pyrs) - 1)
        t = time.perf_counter()
        fl = np.stack([np.asarray(x.flow, np.float64) for x in res])
        ok = np.stack([np.asarray(x.determinable) & ~np.asarray(getattr(x, "not_converged", x.failed))
                       for x in res])  # fmt: skip
        t_host = (time.perf_counter() - t) / len(res)
        w = ok.astype(float)
        c = np.asarray(res[0].centers, np.float64)
        fit_pairs(cam, c, fl[:2], w[:2])
        t = time.perf_counter()
        fit_pairs(cam, c, fl, w)
        t_fit = (time.perf_counter() - t) / len(res)
        # B pairs in one vmapped call
        B = a.batch
        st = [jnp.stack(z) for z in zip(*pyrs[: B + 1], strict=True)]
        vf = jax.jit(jax.vmap(lambda p0, p1, c=cfg, i=init: hierarchical_flow_pyr(p0, p1, c, None, i).flow))
        p0 = tuple(x[:B] for x in st)
        p1 = tuple(x[1 : B + 1] for x in st)
        jax.block_until_ready(vf(p0, p1))
        t = time.perf_counter()
        for _ in range(3):
            jax.block_until_ready(vf(p0, p1))
        t_vm = (time.perf_counter() - t) / (3 * B)
        print(f"levels {nl} iters {cfg.gn_iters}: pyramid {t_pyr * 1e3:.1f} ms/frame, flow "
              f"{t_flow * 1e3:.1f} ms/pair (vmapped x{B}: {t_vm * 1e3:.1f}), host "
              f"{t_host * 1e3:.2f}, fit {t_fit * 1e3:.1f} ms/pair, usable windows "
              f"{ok.mean():.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
