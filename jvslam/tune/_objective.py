"""Losses over a batch of flights, the guarded objective and its gradient, sharded over devices.

Loss terms (each over every real step of every flight in the batch, flights weighted by their
step counts, i.e. the batch is one long flight):

- ``nll``: innovation negative log-likelihood per step, ``-sum log N(r; 0, S) / n_steps``
  (needs no ground truth; the maximum-likelihood noise levels minimise it);
- ``position``: mean squared 3-D position error against ground truth (m^2; its square root is
  the ATE RMSE without alignment: both are in the same NED frame);
- ``attitude``: mean squared attitude error, chordal ``4 (1 - <q, q_gt>^2) = 4 sin^2(theta/2)``
  (rad^2, = theta^2 to fourth order; smooth at theta = 0 where theta itself has no gradient);
- ``nees``: ``log(mean position NEES / 3)^2`` (0 for a consistent filter; the mean NEES
  ``e^T P^-1 e`` over the ground-truth steps, 3 dof).

The objective is ``sum_k w_k term_k + prior(u) / n_steps``. Guards: every term is computed
with ``jnp.where`` on finite values (a non-finite step contributes 0), the objective is
replaced by a large finite constant if still non-finite, and the returned gradient has every
non-finite entry zeroed (with ``ok`` False so the optimiser skips the step): neither the
parameters nor the reported gradients ever hold NaN / Inf.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jvslam.tune._model import StepOutputs
from jvslam.tune._params import ParamSet

Array = jax.Array

__all__ = [
    "Loss", "LOSSES", "GRADIENT_MODES", "gradient_mode_for", "make_objective",
    "flight_sharding", "batch_metrics",
]  # fmt: skip

_BAD = 1e12  # objective value standing for "non-finite" (finite, so comparisons work)


@dataclasses.dataclass(frozen=True)
class Loss:
    """Weights of the loss terms (module docstring); ``Loss.named("nll" | "ate" | "nees")``."""

    nll: float = 0.0
    position: float = 0.0
    attitude: float = 0.0
    nees: float = 0.0

    @classmethod
    def named(cls, name: str, attitude_weight: float = 0.0) -> Loss:
        if name not in LOSSES:
            raise ValueError(f"unknown loss {name!r}; choose one of {sorted(LOSSES)}")
        return dataclasses.replace(LOSSES[name], attitude=LOSSES[name].attitude + attitude_weight)

    @property
    def needs_ground_truth(self) -> bool:
        return bool(self.position or self.attitude or self.nees)


LOSSES = {
    "nll": Loss(nll=1.0),
    "ate": Loss(position=1.0),
    "nees": Loss(nees=1.0),
    "ate+nees": Loss(position=1.0, nees=1.0),
}


def _per_flight_sums(model, values: dict[str, Array], flight: Any) -> dict[str, Array]:
    """Sums over one flight's steps (so batches add up exactly)."""
    out: StepOutputs = model(values, flight)
    sv = out.step_valid
    w = flight.weight
    ll = jnp.where(sv & jnp.isfinite(out.log_likelihood), out.log_likelihood, 0.0)
    p_gt, q_gt, gt_ok = model.ground_truth(values, flight)
    e = out.p - p_gt.astype(out.p.dtype)
    e_ok = gt_ok & jnp.all(jnp.isfinite(e), axis=-1)
    e = jnp.where(e_ok[:, None], e, 0.0)
    sq = jnp.sum(e * e, axis=-1)
    e_ok = e_ok & jnp.isfinite(sq)
    sq = jnp.where(e_ok, sq, 0.0)
    dot = jnp.sum(out.q * q_gt.astype(out.q.dtype), axis=-1)
    att = 4.0 * (1.0 - jnp.clip(dot * dot, 0.0, 1.0))
    att = jnp.where(e_ok & jnp.isfinite(att), att, 0.0)
    d = out.p.shape[-1]
    P = out.P_p + 1e-12 * jnp.eye(d, dtype=out.P_p.dtype)
    P_ok = e_ok & jnp.all(jnp.isfinite(P), axis=(-2, -1))
    P = jnp.where(P_ok[:, None, None], P, jnp.eye(d, dtype=P.dtype))
    L = jnp.linalg.cholesky(P)
    L_ok = jnp.all(jnp.isfinite(L), axis=(-2, -1))
    L = jnp.where(L_ok[:, None, None], L, jnp.eye(d, dtype=P.dtype))
    wv = jax.vmap(lambda Li, ei: jax.scipy.linalg.solve_triangular(Li, ei, lower=True))(L, e)
    nees = jnp.sum(wv * wv, -1)
    nees = jnp.where(P_ok & L_ok & jnp.isfinite(nees), nees, 0.0)
    n_gt = jnp.sum(e_ok)
    return {
        "nll_sum": -w * jnp.sum(ll),
        "n_steps": w * jnp.sum(sv),
        "sq_sum": w * jnp.sum(sq),
        "att_sum": w * jnp.sum(att),
        "nees_sum": w * jnp.sum(nees),
        "n_gt": w * n_gt,
        "dof": jnp.asarray(d, ll.dtype),
    }


def _combine(sums: dict[str, Array], loss: Loss) -> tuple[Array, dict[str, Array]]:
    tot = {k: jnp.sum(v) for k, v in sums.items() if k != "dof"}
    dof = sums["dof"].reshape(-1)[0]
    n = jnp.maximum(tot["n_steps"], 1.0)
    n_gt = jnp.maximum(tot["n_gt"], 1.0)
    nll = tot["nll_sum"] / n
    pos = tot["sq_sum"] / n_gt
    att = tot["att_sum"] / n_gt
    nees_mean = tot["nees_sum"] / (n_gt * dof)
    nees_pen = jnp.log(jnp.maximum(nees_mean, 1e-12)) ** 2
    value = jnp.zeros((), nll.dtype)
    for wgt, term in ((loss.nll, nll), (loss.position, pos), (loss.attitude, att)):
        if wgt:
            value = value + wgt * term
    if loss.nees:
        value = value + loss.nees * nees_pen
    metrics = {
        "nll_per_step": nll,
        "position_rmse_m": jnp.sqrt(jnp.maximum(pos, 0.0)),
        "attitude_rmse_deg": jnp.degrees(jnp.sqrt(jnp.maximum(att, 0.0))),
        "nees_per_dof": nees_mean,
        "n_steps": tot["n_steps"],
        "n_gt": tot["n_gt"],
    }
    return value, metrics


def batch_metrics(model, values: dict[str, Array], batch: Any, loss: Loss):
    """(loss value, metrics) of a batch (leading flight axis) at natural ``values``.

    The flights are ``vmap``ped, or replayed one after the other (``lax.map``) for a model
    with ``map_flights = True`` (:class:`~jvslam.tune.SlamModel`: its host matcher callback
    then runs unbatched, and the working memory is one flight's)."""
    one = lambda f: _per_flight_sums(model, values, f)  # noqa: E731
    sums = jax.lax.map(one, batch) if getattr(model, "map_flights", False) else jax.vmap(one)(batch)
    return _combine(sums, loss)


GRADIENT_MODES = ("auto", "reverse", "forward")
FORWARD_MODE_MAX_PARAMS = 16


def gradient_mode_for(model, pset: ParamSet, mode: str = "auto") -> str:
    """The differentiation mode ``make_objective`` uses: ``mode`` itself, or for ``"auto"``
    forward mode when the model prefers it (``model.gradient_mode == "forward"``, e.g.
    :class:`~jvslam.tune.SlamModel`) and ``pset`` has at most ``FORWARD_MODE_MAX_PARAMS``
    free unconstrained coordinates, reverse mode otherwise."""
    if mode not in GRADIENT_MODES:
        raise ValueError(f"gradient mode {mode!r}: choose one of {GRADIENT_MODES}")
    if mode != "auto":
        return mode
    prefers = getattr(model, "gradient_mode", "reverse")
    return "forward" if prefers == "forward" and pset.size <= FORWARD_MODE_MAX_PARAMS else "reverse"


def make_objective(
    model, pset: ParamSet, loss: Loss, mode: str = "auto"
) -> tuple[Callable[[Array, Any], tuple[Array, dict]], Callable[[Array, Any], tuple]]:
    """``(objective, value_and_grad)`` of the unconstrained vector ``u`` over a batch.

    ``objective(u, batch) -> (value, metrics)``; ``value_and_grad(u, batch) -> (value,
    metrics, grad, ok)`` with the gradient sanitised (non-finite entries 0) and ``ok`` False
    when the value or any gradient entry was non-finite. Both jit-compiled, one compilation
    per batch shape.

    ``mode`` (:func:`gradient_mode_for`): ``"reverse"`` (``jax.value_and_grad``: one backward
    pass through the rematerialised replay, cost independent of the parameter count) or
    ``"forward"`` (one ``jax.jvp`` per free coordinate, vmapped so the primal replay runs
    once: no residuals stored, no rematerialisation, cheaper to compile; for a few
    parameters through a replay of many small operations -- the EKF-SLAM: 4 noise levels
    3.7x faster than reverse mode at equal values, docs/tuning.md). Both give the same
    gradient to rounding.
    """
    unknown = sorted(set(pset.names) - set(model.param_names))
    if unknown:
        raise ValueError(
            f"{type(model).__name__} does not use {unknown}; its parameters: "
            f"{list(model.param_names)}"
        )
    mode = gradient_mode_for(model, pset, mode)

    def value(u: Array, batch: Any) -> tuple[Array, dict]:
        u = pset.project(u)
        values = pset.from_unconstrained(u)
        v, metrics = batch_metrics(model, values, batch, loss)
        n = jnp.maximum(metrics["n_steps"], 1.0)
        v = v + pset.prior_penalty(u) / n
        v = jnp.where(jnp.isfinite(v), v, _BAD)
        return v, metrics

    def value_and_grad(u: Array, batch: Any):
        if mode == "reverse":
            return jax.value_and_grad(value, has_aux=True)(u, batch)

        def along(t: Array):
            (v, metrics), (dv, _) = jax.jvp(lambda w: value(w, batch), (u,), (t,))
            return v, metrics, dv

        basis = jnp.eye(u.shape[0], dtype=u.dtype)
        v, metrics, g = jax.vmap(along, out_axes=(None, None, 0))(basis)
        return (v, metrics), g

    def vg(u: Array, batch: Any):
        (v, metrics), g = value_and_grad(u, batch)
        ok = (v < _BAD) & jnp.all(jnp.isfinite(g))
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        return v, metrics, g, ok

    return jax.jit(value), jax.jit(vg)


def flight_sharding(n_flights: int, devices: Any = None):
    """A ``NamedSharding`` over a 1-D ``'flights'`` mesh of ``devices`` (default: all), or None
    for one device. The flight count must be a multiple of the device count
    (:func:`jvslam.tune.stack_flights` pads with zero-weight flights)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devs = list(jax.devices() if devices is None else devices)
    if len(devs) <= 1:
        return None
    if n_flights % len(devs):
        raise ValueError(f"{n_flights} flights do not split over {len(devs)} devices")
    mesh = Mesh(np.asarray(devs), ("flights",))
    return NamedSharding(mesh, PartitionSpec("flights"))


def put_batch(batch: Any, devices: Any = None, dtype=jnp.float64) -> Any:
    """The stacked batch as jnp arrays (floats in ``dtype``), sharded over the flight axis."""
    n = int(jax.tree.leaves(batch)[0].shape[0])
    sh = flight_sharding(n, devices)

    def conv(a):
        a = np.asarray(a)
        if np.issubdtype(a.dtype, np.floating):
            a = a.astype(dtype)
        return jnp.asarray(a) if sh is None else jax.device_put(a, sh)

    return jax.tree.map(conv, batch)
