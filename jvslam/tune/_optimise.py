"""The tuning loop: optax Adam on the unconstrained parameters with a reduce-on-plateau step,
early stopping on held-out flights, the tuned configuration as a SlamConfig TOML; and random
search as the baseline.

Each iteration is one jit-compiled value-and-gradient over the whole (padded, stacked,
device-sharded) batch of flights. The step is guarded twice: ``optax.apply_if_finite`` skips
updates whose gradient is not finite, and a clip bounds every unconstrained coordinate's move
per step (``max_step``; 0.5 in log space = a factor 1.65); after the update the vector is
projected onto the bounds (:meth:`ParamSet.project`).

Step schedule: after ``patience`` iterations without a new best the loop goes back to the best
iterate, multiplies the step by ``lr_decay`` and restarts Adam's moments; after ``max_decays``
such reductions the next plateau ends the run (``"converged"``). A constant step oscillates
around a minimum in a narrow valley (the INS's flat IMU-noise directions) and a plain patience
stop would end there; ``max_decays=0`` is that plain rule (``"patience"``).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jvslam.tune._data import stack_flights
from jvslam.tune._model import InsModel
from jvslam.tune._objective import Loss, make_objective, put_batch
from jvslam.tune._params import ParamSet, slam_config_from_values

__all__ = ["TuneResult", "tune", "random_search", "evaluate", "write_tuned_toml"]


@dataclasses.dataclass
class TuneResult:
    """What :func:`tune` / :func:`random_search` found.

    Attributes:
        values: name -> natural value of every parameter at the best iterate.
        initial: the same at the start.
        u: the best unconstrained vector.
        best_iteration: iteration of the best (validation, else training) objective.
        history: per iteration: loss, validation loss, metrics, gradient norm, skipped, wall s.
        stopped: why the loop ended: ``"converged"`` (a plateau at the smallest step, after
            ``max_decays`` reductions), ``"patience"`` (a plateau with ``max_decays=0``),
            ``"max_iterations"``, ``"time_budget"``.
        history rows also hold ``learning_rate`` (the step in force) and ``restart`` (True on
        the first iteration after a reduction, which starts from the best iterate).
        train_metrics, validation_metrics: metrics at the best iterate (and at the start:
            ``initial_train_metrics`` / ``initial_validation_metrics``).
        wall_s: total time including compilation; compile_s: the first iteration's time.
    """

    values: dict[str, Any]
    initial: dict[str, Any]
    u: np.ndarray
    best_iteration: int
    history: list[dict[str, Any]]
    stopped: str
    train_metrics: dict[str, float]
    validation_metrics: dict[str, float] | None
    initial_train_metrics: dict[str, float]
    initial_validation_metrics: dict[str, float] | None
    wall_s: float
    compile_s: float

    def summary(self) -> dict[str, Any]:
        return {
            "values": self.values,
            "initial": self.initial,
            "best_iteration": self.best_iteration,
            "iterations": len(self.history),
            "stopped": self.stopped,
            "train": {"initial": self.initial_train_metrics, "tuned": self.train_metrics},
            "validation": None
            if self.validation_metrics is None
            else {"initial": self.initial_validation_metrics, "tuned": self.validation_metrics},
            "wall_s": self.wall_s,
            "compile_s": self.compile_s,
        }


def _floats(m: dict) -> dict[str, float]:
    return {k: float(np.asarray(v)) for k, v in m.items()}


def write_tuned_toml(result: TuneResult, path: str | Path, base=None, comment: str = "") -> Path:
    """Write the tuned values as a SlamConfig TOML (``[slam]`` with every field, ``ins_*`` tuned)
    plus a ``[calibration]`` table for tuned calibration values. Readable by
    ``SlamConfig.from_toml`` (which reads the ``[slam]`` table)."""
    p = Path(path)
    ins = {k: v for k, v in result.values.items() if not k.startswith(("t_offset", "R_", "focal"))}
    try:
        cfg = slam_config_from_values(ins, base)
        fields = cfg.to_dict()
    except ImportError:  # SlamConfig not available: the ins_* keys alone
        fields = {f"ins_{k}": float(v) for k, v in ins.items()}
    lines = ["# jvslam tune: tuned configuration (jvslam tune --help; docs/tuning.md)"]
    if comment:
        lines += [f"# {c}" for c in comment.splitlines()]
    lines.append("[slam]")
    lines += [f"{k} = {json.dumps(v)}" for k, v in fields.items()]
    calib = {k: v for k, v in result.values.items() if k not in ins}
    if calib:
        lines.append("\n[calibration]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in calib.items()]
    p.write_text("\n".join(lines) + "\n")
    return p


class _Evaluator:
    """Compiled objective / gradient for one training batch and an optional validation batch."""

    def __init__(self, model, pset, loss, flights, validate, devices, dtype, objective=None,
                 gradient_mode="auto"):
        chunk = int(getattr(model, "chunk", 0))
        n_dev = len(jax.devices() if devices is None else devices)
        self.batch = put_batch(stack_flights(list(flights), chunk, n_dev), devices, dtype)
        self.vbatch = None
        if validate:
            self.vbatch = put_batch(stack_flights(list(validate), chunk, n_dev), devices, dtype)
        if objective is None:
            objective = make_objective(model, pset, loss, gradient_mode)
        self.value, self.vg = objective
        self.dtype = dtype

    def val(self, u):
        if self.vbatch is None:
            return None, None
        v, m = self.value(jnp.asarray(u, self.dtype), self.vbatch)
        return float(v), _floats(m)


def check_schedule(patience: int, lr_decay: float, max_decays: int) -> None:
    """ValueError unless the step schedule of :func:`tune` is valid (the CLI calls this before
    loading any flight)."""
    if not 0.0 < lr_decay < 1.0:
        raise ValueError(f"lr_decay must lie in (0, 1), got {lr_decay}")
    if max_decays < 0:
        raise ValueError(f"max_decays must be >= 0, got {max_decays}")
    if patience < 1:
        raise ValueError(f"patience must be >= 1, got {patience}")


def tune(
    flights: Sequence[Any],
    pset: ParamSet,
    model: Any = None,
    loss: Loss | str = "nll",
    validate: Sequence[Any] = (),
    max_iterations: int = 200,
    learning_rate: float = 0.1,
    max_step: float = 0.5,
    patience: int = 15,
    lr_decay: float = 0.5,
    max_decays: int = 3,
    min_rel_improvement: float = 1e-5,
    time_budget_s: float | None = None,
    devices: Any = None,
    progress: bool | Callable[[dict], None] = True,
    objective: tuple | None = None,
    gradient_mode: str = "auto",
) -> TuneResult:
    """Tune ``pset``'s free parameters by gradient descent through whole-flight replays.

    Args:
        flights: training flights (:class:`InsFlight` from :func:`prepare_ins_flight`, or the
            model's own flight type), batched with ``vmap`` in one compiled call.
        pset: the parameters (:func:`ins_param_set`); frozen ones stay at their initial value.
        model: the tunable filter (default :class:`InsModel`).
        loss: a :class:`Loss` or its name (``nll``, ``ate``, ``nees``, ``ate+nees``).
        validate: held-out flights: early stopping and the best iterate use their objective.
        max_iterations, learning_rate (Adam's initial step, in unconstrained units), max_step
            (clip per coordinate and step), patience (iterations without a new best before
            the step is reduced or, with no reductions left, the run stops), lr_decay (factor
            per reduction, in (0, 1)), max_decays (reductions before a plateau stops the run;
            0: stop at the first plateau), min_rel_improvement (what counts as a new best),
            time_budget_s (wall clock, compilation included).
        devices: devices to shard the flight axis over (default all: ``jax.devices()``).
        progress: True for a tqdm bar on stderr, or a callback receiving each history row.
        objective: ``make_objective(model, pset, loss)`` to reuse (its compiled code is
            shared with other calls on batches of the same shape).
        gradient_mode: ``"auto"`` / ``"reverse"`` / ``"forward"`` (:func:`make_objective`;
            auto: forward mode for a model that prefers it with <= 16 free coordinates).

    Runs in float64 (the caller's x64 setting is restored afterwards).
    """
    import optax

    check_schedule(patience, lr_decay, max_decays)
    model = InsModel() if model is None else model
    loss = Loss.named(loss) if isinstance(loss, str) else loss
    t_start = time.perf_counter()
    with jax.enable_x64(True):
        ev = _Evaluator(model, pset, loss, flights, validate, devices, jnp.float64, objective,
                        gradient_mode)
        u = jnp.asarray(pset.to_unconstrained(), jnp.float64)
        # Adam's direction (apply_if_finite: zeros for a non-finite gradient), times the step
        # in force (a traced argument: a reduction does not recompile), then the clip
        opt = optax.apply_if_finite(optax.scale_by_adam(), max_consecutive_errors=5)
        state = opt.init(u)

        @jax.jit
        def update(u, g, state, lr):
            d, state = opt.update(g, state, u)
            step = jnp.clip(-lr * d, -max_step, max_step)
            return pset.project(u + step), state

        bar = None
        if progress is True:
            from tqdm.auto import tqdm

            bar = tqdm(total=max_iterations, desc="tune (compiling)", file=sys.stderr,
                       dynamic_ncols=True, leave=False)
        history: list[dict[str, Any]] = []
        best = (np.inf, 0, np.asarray(u), None)
        first_metrics = first_val = None
        stopped = "max_iterations"
        compile_s = 0.0
        since_best = 0
        lr, decays, restart = float(learning_rate), 0, False
        for it in range(max_iterations):
            v, metrics, g, ok = ev.vg(u, ev.batch)
            v = float(v)
            vv, vm = ev.val(u)
            if it == 0:
                compile_s = time.perf_counter() - t_start
                first_metrics, first_val = _floats(metrics), vm
            row = {
                "iteration": it,
                "loss": v,
                "validation_loss": vv,
                "metrics": _floats(metrics),
                "validation_metrics": vm,
                "grad_norm": float(jnp.linalg.norm(g)),
                "skipped": not bool(ok),
                "values": pset.natural(np.asarray(u)),
                "learning_rate": lr,
                "restart": restart,
                "wall_s": time.perf_counter() - t_start,
            }
            restart = False
            history.append(row)
            score = vv if vv is not None else v
            if bar is not None:
                bar.set_description(f"tune loss {v:.4g}" + ("" if vv is None else f" val {vv:.4g}"))
                bar.update(1)
            elif callable(progress):
                progress(row)
            improved = not np.isfinite(best[0]) or (
                score < best[0] - min_rel_improvement * max(abs(best[0]), 1e-12)
            )
            if improved:
                best, since_best = (score, it, np.asarray(u), g), 0
            else:
                since_best += 1
            if since_best >= patience:
                if decays >= max_decays:
                    stopped = "converged" if max_decays else "patience"
                    break
                # plateau: back to the best iterate with a smaller step and fresh moments
                decays, since_best, restart = decays + 1, 0, True
                lr *= lr_decay
                u, g = jnp.asarray(best[2], jnp.float64), best[3]
                state = opt.init(u)
            if time_budget_s is not None and time.perf_counter() - t_start > time_budget_s:
                stopped = "time_budget"
                break
            if it + 1 < max_iterations:
                u, state = update(u, g, state, lr)
        if bar is not None:
            bar.close()
        u_best = best[2]
        _, tm = ev.value(jnp.asarray(u_best), ev.batch)
        _, vm = ev.val(u_best)
    return TuneResult(
        values=pset.natural(u_best),
        initial=pset.natural(pset.to_unconstrained()),
        u=np.asarray(u_best),
        best_iteration=int(best[1]),
        history=history,
        stopped=stopped,
        train_metrics=_floats(tm),
        validation_metrics=vm,
        initial_train_metrics=first_metrics,
        initial_validation_metrics=first_val,
        wall_s=time.perf_counter() - t_start,
        compile_s=compile_s,
    )


def evaluate(
    flights: Sequence[Any],
    pset: ParamSet,
    values: dict[str, Any] | None = None,
    model: Any = None,
    loss: Loss | str = "nll",
    devices: Any = None,
    objective: tuple | None = None,
) -> tuple[float, dict[str, float]]:
    """(objective, metrics) of ``flights`` at ``values`` (default: the set's initial values)."""
    model = InsModel() if model is None else model
    loss = Loss.named(loss) if isinstance(loss, str) else loss
    with jax.enable_x64(True):
        ev = _Evaluator(model, pset, loss, flights, (), devices, jnp.float64, objective)
        u = jnp.asarray(pset.to_unconstrained(values), jnp.float64)
        v, m = ev.value(u, ev.batch)
        return float(v), _floats(m)


def random_search(
    flights: Sequence[Any],
    pset: ParamSet,
    model: Any = None,
    loss: Loss | str = "nll",
    validate: Sequence[Any] = (),
    time_budget_s: float = 60.0,
    radius: float = float(np.log(30.0)),
    seed: int = 0,
    devices: Any = None,
    max_evaluations: int = 100_000,
    objective: tuple | None = None,
    count_compile: bool = True,
) -> TuneResult:
    """The baseline: uniform samples of ``u`` in a box of half-width ``radius`` around the
    initial vector (log-uniform within a factor 30 by default), clipped to the bounds; the best
    by validation (else training) objective within ``time_budget_s`` (compilation included,
    like :func:`tune`, unless ``count_compile`` is False: then the clock starts after the first
    evaluation)."""
    model = InsModel() if model is None else model
    loss = Loss.named(loss) if isinstance(loss, str) else loss
    rng = np.random.default_rng(seed)
    t_start = time.perf_counter()
    with jax.enable_x64(True):
        ev = _Evaluator(model, pset, loss, flights, validate, devices, jnp.float64, objective)
        u0 = pset.to_unconstrained()
        lo, hi = pset.bounds()
        best = (np.inf, 0, u0)
        history = []
        first = first_val = None
        compile_s = 0.0
        for it in range(max_evaluations):
            u = u0 if it == 0 else np.clip(u0 + rng.uniform(-radius, radius, u0.shape), lo, hi)
            v, m = ev.value(jnp.asarray(u), ev.batch)
            v = float(v)
            vv, vm = ev.val(u)
            if it == 0:
                compile_s = time.perf_counter() - t_start
                first, first_val = _floats(m), vm
                t_clock = t_start if count_compile else time.perf_counter()
            score = vv if vv is not None else v
            history.append({"iteration": it, "loss": v, "validation_loss": vv,
                            "wall_s": time.perf_counter() - t_start})
            if score < best[0]:
                best = (score, it, u)
            if time.perf_counter() - t_clock > time_budget_s:
                break
        _, tm = ev.value(jnp.asarray(best[2]), ev.batch)
        _, vm = ev.val(best[2])
    return TuneResult(
        values=pset.natural(best[2]),
        initial=pset.natural(u0),
        u=np.asarray(best[2]),
        best_iteration=int(best[1]),
        history=history,
        stopped="time_budget",
        train_metrics=_floats(tm),
        validation_metrics=vm,
        initial_train_metrics=first,
        initial_validation_metrics=first_val,
        wall_s=time.perf_counter() - t_start,
        compile_s=compile_s,
    )
