"""Gradient tuning of the INS noise levels vs random search, on simulated flights with known noise.

Flights are simulated (``jvslam.sim.SimConfig``, frames never rendered: the INS does not use
them) with the noise levels the INS models exactly where the simulator allows it: white FC
attitude error (``fc_att_tau_s`` tiny, 1 deg per axis). Every tuned parameter starts 10x wrong
(alternately too large / too small); ``jvslam.tune.tune`` (``--loss``, NLL by default; optax
Adam) and random search (log-uniform within 30x of the start, same wall-clock budget, same
loss, same compiled objective) run on the training seeds; the tuned values are scored on
held-out seeds (position RMSE vs ground truth at the frame times after 5 s, NLL per step, NEES
per dof; with several held-out seeds also the position RMSE per flight and the paired
gradient - random search difference). Then the cost part: time and
compiled peak memory (XLA buffer assignment, ``memory_analysis``) of one gradient vs one
forward replay for 1, 4 and 16 flights batched, and of a 10-minute flight's gradient with and
without the remat chunks.

    nice -n 10 python experiments/bench_tune.py --part recovery
    nice -n 10 python experiments/bench_tune.py --part recovery --loss ate --test 10 11 12 13
    nice -n 10 python experiments/bench_tune.py --part cost
    nice -n 10 python experiments/bench_tune.py --part cost --devices 2   # sharded path
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

# tuned by default: the measurement noises (identifiable from the innovations) and the IMU
# white noises and bias walks; the GPS Gauss-Markov and baro-bias terms are frozen at their
# true value unless --params all
DEFAULT_PARAMS = (
    "sigma_gps_h",
    "sigma_gps_v",
    "sigma_gps_vel",
    "sigma_gps_vel_v",
    "sigma_attitude",
    "sigma_baro",
    "sigma_accel",
    "sigma_gyro",
    "sigma_accel_bias",
    "sigma_gyro_bias",
)


def sim_config(seed: int, duration: float):
    from jvslam.sim import SimConfig

    return SimConfig(
        seed=seed,
        duration_s=duration,
        fc_att_sigma_deg=(1.0, 1.0, 1.0),
        fc_att_tau_s=1e-3,  # white at the 50 Hz FC rate (phi = exp(-20))
    )


def true_values(cfg) -> dict[str, float]:
    """The INS parameters that correspond to the simulator's noise (docs/tuning.md)."""
    import jax

    from jvslam.models import altitude_to_pressure, pressure_to_altitude

    with jax.enable_x64(True):  # the filter's altitude per Pa at the mid-flight pressure
        h = cfg.ref_h_msl_m + cfg.cruise_alt_m / 2
        p = altitude_to_pressure(h, cfg.baro_qnh_pa, cfg.baro_temperature_k)
        m_per_pa = abs(float(jax.grad(pressure_to_altitude)(p)))
    return {
        "sigma_accel": cfg.accel_noise_density,
        "sigma_gyro": cfg.gyro_noise_density,
        "sigma_accel_bias": cfg.accel_bias_walk,
        "sigma_gyro_bias": cfg.gyro_bias_walk,
        "sigma_gps_h": cfg.gps_white_m,
        "sigma_gps_v": cfg.gps_white_m,
        "sigma_gps_bias_h": cfg.gps_sigma_h_m,
        "sigma_gps_bias_v": cfg.gps_sigma_v_m,
        "tau_gps_bias": cfg.gps_tau_s,
        "sigma_gps_vel": cfg.gps_vel_noise_mps,
        "sigma_gps_vel_v": cfg.gps_vel_noise_mps * cfg.gps_vel_vertical_factor,
        "sigma_attitude": math.radians(cfg.fc_att_sigma_deg[0]),
        "sigma_baro": cfg.baro_noise_pa * m_per_pa,
        # weather Gauss-Markov (sigma, tau) ~ random walk of density sigma sqrt(2 / tau) over
        # a flight much shorter than tau
        "sigma_baro_bias": cfg.baro_weather_sigma_pa * m_per_pa * math.sqrt(2 / cfg.baro_weather_tau_s),
    }


def flights(seeds, duration, settle):
    from jvslam.sim import simulate_flight
    from jvslam.tune import prepare_ins_flight

    out = []
    for s in seeds:
        t = time.perf_counter()
        out.append(prepare_ins_flight(simulate_flight(sim_config(s, duration)), settle_s=settle))
        print(f"  seed {s}: {len(out[-1].t_cam)} steps ({time.perf_counter() - t:.0f} s)", flush=True)
    return out


def recovery(a) -> None:
    from jvslam.tune import InsModel, ins_param_set

    truth = true_values(sim_config(0, a.duration))
    names = list(truth) if a.params == "all" else a.params.split(",")
    start = dict(truth)
    for i, n in enumerate(names):
        start[n] = truth[n] * (10.0 if i % 2 == 0 else 0.1)
    print(f"simulating {len(a.train)} training + {len(a.test)} held-out flights of {a.duration:g} s")
    train = flights(a.train, a.duration, a.settle)
    test = flights(a.test, a.duration, a.settle)
    model = InsModel(chunk=a.chunk)
    pset = ins_param_set(start, tune=names)
    compare_with_random_search(
        train, test, pset, model, truth, start, names, a,
        f"{len(train)} training seeds {a.train}, {len(test)} held-out seeds {a.test}, "
        f"{a.duration:g} s flights, loss {a.loss}; position RMSE after {a.settle:g} s",
    )  # fmt: skip


def compare_with_random_search(train, test, pset, model, truth, start, names, a, title):
    """Gradient tuning vs random search with the same post-compilation wall clock and the same
    loss (``a.loss``, default NLL), on ``train``; both scored on ``train`` and the held-out
    ``test`` flights next to the bad start and the true values, and per held-out flight (the
    position RMSE of each, and the gradient's paired difference to random search); prints the
    tables (``a``: loss, iterations, lr, patience). Returns ``(tune result, random-search
    result)``."""
    import jax

    from jvslam.tune import Loss, evaluate, make_objective, random_search, tune

    loss = Loss.named(getattr(a, "loss", "nll"))
    with jax.enable_x64(True):
        obj = make_objective(model, pset, loss)
    t0 = time.perf_counter()
    res = tune(train, pset, model=model, loss=loss, max_iterations=a.iterations,
               learning_rate=a.lr, patience=a.patience, max_decays=a.max_decays, objective=obj,
               progress=True)
    t_grad = time.perf_counter() - t0
    print(f"gradient tuning: {len(res.history)} iterations in {t_grad:.0f} s "
          f"(first, compiling: {res.compile_s:.0f} s), stopped: {res.stopped}", flush=True)
    # same wall clock as the gradient iterations, compilation excluded on both sides (the
    # gradient's compiled code may come from the persistent cache, the forward's not)
    budget = t_grad - res.compile_s
    rs = random_search(train, pset, model=model, loss=loss, time_budget_s=budget, seed=0,
                       objective=obj, count_compile=False)
    print(f"random search: {len(rs.history)} evaluations in {rs.wall_s - rs.compile_s:.0f} s "
          f"after its compilation ({rs.compile_s:.0f} s); gradient iterations "
          f"{budget:.0f} s", flush=True)

    def score(values, fl):
        return evaluate(fl, pset, values, model=model, loss=loss, objective=obj)

    rows, per_flight = {}, {}
    for label, vals in (("bad defaults (10x)", start), ("true noise", truth),
                        ("gradient tuned", res.values), ("random search", rs.values)):
        tr, trm = score(vals, train)
        te, tem = score(vals, test)
        rows[label] = (tr, trm, te, tem)
        per_flight[label] = [score(vals, [f])[1]["position_rmse_m"] for f in test]

    lname = "NLL" if loss == Loss.named("nll") else "loss"
    print(f"\n{title}")
    print(f"| values | train {lname}/step | held-out {lname}/step | held-out position RMSE m | "
          "held-out NEES/dof | held-out attitude RMSE deg |")
    print("|---|---|---|---|---|---|")
    for label, (tr, _, te, tem) in rows.items():
        print(f"| {label} | {tr:.4f} | {te:.4f} | {tem['position_rmse_m']:.3f} | "
              f"{tem['nees_per_dof']:.2f} | {tem['attitude_rmse_deg']:.3f} |")
    if len(test) > 1:
        print("\nheld-out position RMSE per flight (m)")
        print("| values | " + " | ".join(f"seed {s}" for s in getattr(a, "test", [])) + " |")
        print("|---|" + "---|" * len(test))
        for label, v in per_flight.items():
            print(f"| {label} | " + " | ".join(f"{x:.3f}" for x in v) + " |")
        d = np.asarray(per_flight["gradient tuned"]) - np.asarray(per_flight["random search"])
        se = float(np.std(d, ddof=1) / np.sqrt(len(d)))
        print(f"gradient - random search per flight: mean {d.mean():+.3f} m (standard error "
              f"{se:.3f} m), gradient lower on {int(np.sum(d < 0))} of {len(d)} flights")
    bad, good = rows["bad defaults (10x)"][3], rows["gradient tuned"][3]
    red = 1 - good["position_rmse_m"] / bad["position_rmse_m"]
    print(f"\nposition error reduction vs bad defaults (held out): {100 * red:.0f} % "
          f"(random search: {100 * (1 - rows['random search'][3]['position_rmse_m'] / bad['position_rmse_m']):.0f} %)")
    print("\n| parameter | true | start | gradient | ratio | within 25 % | random search | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for n in names:
        g, r = res.values[n], rs.values[n]
        ok = "yes" if abs(g / truth[n] - 1) <= 0.25 else "no"
        print(f"| {n} | {truth[n]:.3g} | {start[n]:.3g} | {g:.3g} | {g / truth[n]:.2f} | {ok} | "
              f"{r:.3g} | {r / truth[n]:.2f} |")
    return res, rs


def _memory(compiled) -> float:
    """Compiled peak (XLA buffer assignment): temporaries + arguments + outputs, MiB."""
    ma = compiled.memory_analysis()
    if ma is None:
        return float("nan")
    return (ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes) / 2**20


def _truncate(fl, S: int):
    """The flight's first S steps (every leaf with the step axis first)."""
    import jax

    n = len(fl.t_cam)
    return jax.tree.map(lambda x: np.asarray(x)[:S] if np.ndim(x) and np.shape(x)[0] == n else x, fl)


def cost(a) -> None:
    """One gradient vs one forward replay (the same objective, value only) for batches of
    1 / 4 / 16 copies of a short flight, on every device JAX sees (``--devices 2`` forces two
    host devices, the batch sharded over them)."""
    import jax
    import jax.numpy as jnp

    from jvslam.pipeline._run import peak_rss_mb
    from jvslam.tune import (
        INS_PARAMS,
        InsModel,
        Loss,
        ins_param_set,
        make_objective,
        put_batch,
        stack_flights,
    )

    print(f"simulating one {a.duration:g} s flight for the cost part", flush=True)
    (fl,) = flights([a.train[0]], a.duration, a.settle)
    S = min(a.cost_steps, len(fl.t_cam))
    sub = _truncate(fl, S)
    span = float(sub.t_cam[-1] - sub.t_cam[0])
    n_imu = int(np.sum(sub.inputs.mask))
    pset = ins_param_set(tune=[p.name for p in INS_PARAMS])
    loss = Loss(nll=1.0, position=1.0)
    devs = jax.devices()
    with jax.enable_x64(True):
        u = jnp.asarray(pset.to_unconstrained())
        model = InsModel(chunk=a.chunk)
        val, vg = make_objective(model, pset, loss)

        def timed(fn, batch, reps):
            t = time.perf_counter()
            c = jax.jit(fn).lower(u, batch).compile()
            t_compile = time.perf_counter() - t
            jax.block_until_ready(c(u, batch))  # warm-up
            ts = []
            for _ in range(reps):
                t = time.perf_counter()
                jax.block_until_ready(c(u, batch))
                ts.append(time.perf_counter() - t)
            return float(np.median(ts)), _memory(c), t_compile

        print(f"\none gradient (value_and_grad of NLL + position, {pset.size} noise levels) vs one "
              f"forward replay (the same objective's value), float64, {len(devs)} "
              f"{devs[0].platform} device(s); each flight {S} steps = {span:.1f} s "
              f"(seed {a.train[0]}, {n_imu} IMU samples), remat chunk {a.chunk}, median of "
              f"{a.reps} after a warm-up; memory: compiled peak (XLA temporaries + arguments + "
              f"outputs); machine load {os.getloadavg()[0]:.1f}")
        print("| devices | flights | forward s | gradient s | gradient / forward | "
              "forward MiB | gradient MiB | memory ratio | compile fwd / grad s |")
        print("|---|---|---|---|---|---|---|---|---|")
        for nb in a.batches:
            batch = put_batch(stack_flights([sub] * nb, a.chunk, len(devs)))
            tf, mf, cf = timed(lambda u, b: val(u, b)[0], batch, a.reps)
            tg, mg, cg = timed(lambda u, b: vg(u, b)[2], batch, a.reps)
            print(f"| {len(devs)} | {nb} | {tf:.3f} | {tg:.3f} | {tg / tf:.2f} | {mf:.1f} | "
                  f"{mg:.1f} | {mg / mf:.2f} | {cf:.0f} / {cg:.0f} |", flush=True)
        print(f"process max RSS {peak_rss_mb():.0f} MiB (compilation included)")
        if not a.long:
            return
        # a 10-minute flight: the flight tiled to 10800 steps (200 Hz IMU, 18 fps)
        from jvslam.tune import pad_flight

        n = len(fl.t_cam)
        n10 = a.long_steps
        reps = -(-n10 // n)
        long = jax.tree.map(
            lambda x: np.concatenate([np.asarray(x)] * reps)[:n10]
            if np.ndim(x) and np.shape(x)[0] == n else x, fl)
        batch = put_batch(stack_flights([pad_flight(long, n10)], a.chunk))
        print(f"\n{n10}-step flight (10 min at 18 fps): compiled peak memory of the gradient")
        print("| remat | gradient MiB | forward MiB |")
        print("|---|---|---|")
        for chunk in (a.chunk, 0):
            m = InsModel(chunk=chunk)
            val, vg = make_objective(m, pset, loss)
            cg = jax.jit(lambda u, b, vg=vg: vg(u, b)[2]).lower(u, batch).compile()
            cf = jax.jit(lambda u, b, val=val: val(u, b)[0]).lower(u, batch).compile()
            label = f"chunks of {chunk}" if chunk else "none (whole flight one block)"
            print(f"| {label} | {_memory(cg):.0f} | {_memory(cf):.0f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", choices=("recovery", "cost", "all"), default="all")
    ap.add_argument("--train", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--test", type=int, nargs="+", default=[10, 11])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--settle", type=float, default=5.0)
    ap.add_argument("--params", default=",".join(DEFAULT_PARAMS), help="comma list or 'all'")
    ap.add_argument("--loss", default="nll", choices=("nll", "ate", "nees", "ate+nees"),
                    help="the loss of both the gradient tuning and the random search")
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--lr", type=float, default=0.15)
    ap.add_argument("--max-decays", type=int, default=3,
                    help="step halvings on plateaus before stopping (0: the plain patience rule)")
    ap.add_argument("--patience", type=int, default=15)
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--cost-steps", type=int, default=256)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--reps", type=int, default=3, help="timed calls per row (median)")
    ap.add_argument("--devices", type=int, default=0,
                    help="force this many host (CPU) devices (XLA_FLAGS) and shard the batch")
    ap.add_argument("--long", action="store_true",
                    help="cost: also compile the 10-minute flight's gradient with / without remat")
    ap.add_argument("--long-steps", type=int, default=10800)
    a = ap.parse_args()
    if a.devices:  # before JAX initialises its backend
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   f" --xla_force_host_platform_device_count={a.devices}")

    from jvslam import enable_compilation_cache

    enable_compilation_cache()
    if a.part in ("recovery", "all"):
        recovery(a)
    if a.part in ("cost", "all"):
        cost(a)


if __name__ == "__main__":
    main()
