"""Which INS noise levels the innovation NLL can identify: observed Fisher information at the truth.

On the recovery benchmark's training flights (``bench_tune.py``: simulated 30 s fixed-wing
flights, white 1-deg FC attitude error, the 9 tuned noise levels), at the *true* noise levels:

- the gradient of the total NLL (nats, summed over every step of every flight) in ``u = log
  sigma``;
- the observed information ``H = d^2 NLL_total / du^2`` (central differences of the exact
  gradient, step ``--h`` in ``u``), its inverse = the Cramer-Rao bound on ``log sigma`` (joint,
  every other level also estimated) and ``1 / sqrt(H_ii)`` (the others known);
- the Newton step ``-H^-1 g`` from the truth: where the quadratic model puts these flights'
  maximum-likelihood estimate (how far the data alone pull each level);
- the NLL profile along chosen levels (others at the truth): total NLL - NLL at the truth.

A level is identifiable within 25 % when its bound on ``log sigma`` is well below
``log 1.25 = 0.22``.

    nice -n 10 python experiments/tune_identifiability.py
    nice -n 10 python experiments/tune_identifiability.py --fc-att-deg 0.1   # better attitude
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_tune  # noqa: E402  (same flights, truth and parameter list)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--fc-att-deg", type=float, default=1.0, help="white FC attitude std per axis")
    ap.add_argument("--h", type=float, default=0.05, help="finite-difference step in log sigma")
    ap.add_argument("--profile", default="sigma_gyro,sigma_gyro_bias")
    ap.add_argument("--factors", type=float, nargs="+", default=[0.1, 0.3, 0.7, 1.5, 3, 10, 100])
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--subset", default="", help="Hessian rows for these names only (comma list; "
                    "the bound is then with every other level known)")
    a = ap.parse_args()

    import dataclasses

    import jax
    import jax.numpy as jnp

    from jvslam import enable_compilation_cache
    from jvslam.sim import simulate_flight
    from jvslam.tune import (
        InsModel,
        Loss,
        ins_param_set,
        make_objective,
        prepare_ins_flight,
        put_batch,
        stack_flights,
    )

    enable_compilation_cache()

    def cfg_of(seed):
        c = bench_tune.sim_config(seed, a.duration)
        return dataclasses.replace(c, fc_att_sigma_deg=(a.fc_att_deg,) * 3)

    truth = bench_tune.true_values(cfg_of(a.seeds[0]))
    names = list(bench_tune.DEFAULT_PARAMS)
    fl = []
    for s in a.seeds:
        t = time.perf_counter()
        fl.append(prepare_ins_flight(simulate_flight(cfg_of(s)), settle_s=5.0))
        print(f"  seed {s}: {len(fl[-1].t_cam)} steps ({time.perf_counter() - t:.0f} s)", flush=True)
    # the recovery benchmark's parameter set (10x wrong start), evaluated at the truth: the
    # same compiled objective as bench_tune.py --part recovery (persistent compilation cache)
    start = dict(truth)
    for i, nm in enumerate(names):
        start[nm] = truth[nm] * (10.0 if i % 2 == 0 else 0.1)
    pset = ins_param_set(start, tune=names)
    names = [p.name for p in pset.free]  # the order of u (the set's, not DEFAULT_PARAMS')
    with jax.enable_x64(True):
        _, vg = make_objective(InsModel(chunk=a.chunk), pset, Loss.named("nll"))
        batch = put_batch(stack_flights(fl, a.chunk))
        u0 = np.asarray(pset.to_unconstrained(truth))
        t = time.perf_counter()
        v0, m0, g0, _ = vg(jnp.asarray(u0), batch)
        n = float(m0["n_steps"])
        print(f"gradient at the truth: {time.perf_counter() - t:.0f} s (compiling); {n:.0f} steps",
              flush=True)
        g_tot = np.asarray(g0) * n
        rows = [names.index(x) for x in a.subset.split(",")] if a.subset else range(len(u0))
        rows = list(rows)
        k = len(rows)
        H = np.zeros((k, k))
        t = time.perf_counter()
        for j, i in enumerate(rows):
            du = np.zeros(len(u0))
            du[i] = a.h
            gp = np.asarray(vg(jnp.asarray(u0 + du), batch)[2])
            gm = np.asarray(vg(jnp.asarray(u0 - du), batch)[2])
            H[j] = ((gp - gm) / (2 * a.h) * n)[rows]
        H = 0.5 * (H + H.T)
        print(f"Hessian: {2 * k} gradients in {time.perf_counter() - t:.0f} s", flush=True)
        g_tot = g_tot[rows]
        u_names = names
        names = [names[i] for i in rows]
        ev = np.linalg.eigvalsh(H)
        cov = np.linalg.inv(H) if ev.min() > 0 else np.linalg.pinv(H)
        newton = -cov @ g_tot
        print(f"\n{len(a.seeds)} flights (seeds {a.seeds}), {a.duration:g} s each, {n:.0f} steps; "
              f"FC attitude {a.fc_att_deg:g} deg white; total NLL at the truth {v0 * n:.1f} nats; "
              f"H eigenvalues {ev.min():.3g} .. {ev.max():.3g}")
        print("| parameter | true | dNLL/dlog sigma (nats) | H_ii (nats) | std log sigma, others "
              "known | CRLB std log sigma (joint) | 2-sigma factor | Newton step: ML / true |")
        print("|---|---|---|---|---|---|---|---|")
        for i, nm in enumerate(names):
            s_known = 1 / math.sqrt(H[i, i]) if H[i, i] > 0 else float("inf")
            s_joint = math.sqrt(cov[i, i]) if cov[i, i] > 0 else float("inf")
            print(f"| {nm} | {truth[nm]:.3g} | {g_tot[i]:+.3g} | {H[i, i]:.3g} | {s_known:.3g} | "
                  f"{s_joint:.3g} | {math.exp(2 * s_joint):.3g}x | {math.exp(newton[i]):.3g} |")
        for nm in [p for p in a.profile.split(",") if p]:
            i = u_names.index(nm)
            print(f"\nNLL profile along {nm} (others at the truth): total NLL - NLL(truth), nats")
            print("| factor on true | " + " | ".join(f"{f:g}" for f in a.factors) + " |")
            print("|---|" + "---|" * len(a.factors))
            row = []
            for f in a.factors:
                u = u0.copy()
                u[i] += math.log(f)
                row.append((float(vg(jnp.asarray(u), batch)[0]) - float(v0)) * n)
            print("| dNLL | " + " | ".join(f"{r:+.2f}" for r in row) + " |", flush=True)


if __name__ == "__main__":
    main()
