"""Filters as tunable functions ``(values, flight) -> StepOutputs``, scanned with remat.

A *tunable model* is any object with ``param_names`` (the values it reads) and
``__call__(values, flight) -> StepOutputs`` where ``values`` maps names to natural values
(jnp scalars / matrices, traced) and ``flight`` is one flight's arrays (a PyTree, step axis
first). The losses, the optimiser and the batching (:mod:`jvslam.tune._objective`) only see
that contract, so the INS here, the 1-D reference filter and the EKF-SLAM (once it exposes a
pure step) plug in the same way.

Memory: :func:`scan_checkpointed` runs the step scan as an outer scan over chunks of ``chunk``
steps whose body (an inner scan) is wrapped in ``jax.checkpoint``: reverse mode stores only the
filter state at chunk boundaries and recomputes one chunk at a time, so the gradient's memory
is ``O(S / chunk + chunk)`` filter states instead of ``O(S)`` step residuals (each INS step's
residuals include its IMU sub-scan: ~0.2 MB per step, 2 GB for a 10-minute flight without it).

Discrete decisions: the chi-square gates of the INS updates are evaluated on the current
parameters in the same pass (a gated update contributes nothing and has zero gradient); the
gradient is that of the piecewise-smooth function with the gate decisions held at their
current values (exact wherever no NIS sits exactly on a gate threshold).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from jvslam.filters import (
    INS_LAYOUT,
    INS_UPDATERS,
    Gaussian,
    InsInputs,
    apply_robot_updates,
    ins_process,
    propagate_robot_block,
)
from jvslam.tune._params import _INS_NAMES, noise_from_values

Array = jax.Array

__all__ = [
    "StepOutputs",
    "InsFlight",
    "InsModel",
    "RandomWalkFlight",
    "RandomWalkModel",
    "scan_checkpointed",
    "ins_initial_cov",
]


class StepOutputs(NamedTuple):
    """Per-step outputs every loss reads (step axis first, S steps).

    Attributes:
        log_likelihood: (S,) sum of the step's measurement log-likelihoods (gated ones under
            the heavy tail of ``jvslam.filters.gated_exponent``).
        p: (S, d) estimated position (NED m for the INS; d = 1 for the 1-D filter).
        P_p: (S, d, d) its covariance.
        q: (S, 4) estimated ``q_ned_from_body`` (identity quaternions for models without).
        step_valid: (S,) bool, False for padding steps.
    """

    log_likelihood: Array
    p: Array
    P_p: Array
    q: Array
    step_valid: Array


class InsFlight(NamedTuple):
    """One flight prepared for tuning the INS (arrays, step axis first; see ``prepare``).

    Attributes:
        inputs: :class:`jvslam.filters.InsInputs` at the offset the replay was built with.
        x0: (23,) initial INS state (:func:`jvslam.filters.initial_ins_belief`'s mean).
        t_cam: (S,) frame stamps, camera clock (s since t0); dt_frame: (S,) s.
        imu_t_start, imu_t_end: (S, K) IMU hold segments (s, telemetry clock).
        gps_t, att_t, gps_vel_t, baro_t: (S,) time of the step's GPS position / attitude /
            GPS velocity / baro sample (s, telemetry clock; frame time if none).
        offset0: () the camera offset the replay was built with (s).
        p_gt, v_gt: (S, 3) ground-truth position (m) and velocity (m/s) at the frame times.
        q_gt: (S, 4) ground-truth ``q_ned_from_body``.
        gt_valid: (S,) bool, ground truth present (and past the settling time).
        weight: () 1 for a real flight, 0 for a padding flight (sharding).
    """

    inputs: InsInputs
    x0: Array
    t_cam: Array
    dt_frame: Array
    imu_t_start: Array
    imu_t_end: Array
    gps_t: Array
    att_t: Array
    gps_vel_t: Array
    baro_t: Array
    offset0: Array
    p_gt: Array
    v_gt: Array
    q_gt: Array
    gt_valid: Array
    weight: Array


def scan_checkpointed(step, carry: Any, xs: Any, chunk: int) -> tuple[Any, Any]:
    """``lax.scan(step, carry, xs)`` as a scan over chunks with a rematerialised body.

    The step count S must be a multiple of ``chunk`` (pad with inert steps); ``chunk >= S``
    or ``chunk <= 0`` is one plain scan with the whole flight checkpointed as one block.
    """
    S = jax.tree.leaves(xs)[0].shape[0]
    if chunk <= 0 or chunk >= S:
        return jax.checkpoint(lambda c, x: jax.lax.scan(step, c, x))(carry, xs)
    if S % chunk:
        raise ValueError(f"scan_checkpointed: {S} steps is not a multiple of chunk {chunk}")
    n = S // chunk
    xs_c = jax.tree.map(lambda a: a.reshape((n, chunk) + a.shape[1:]), xs)

    @jax.checkpoint
    def body(c, x):
        return jax.lax.scan(step, c, x)

    carry, ys = jax.lax.scan(body, carry, xs_c)
    return carry, jax.tree.map(lambda a: a.reshape((S,) + a.shape[2:]), ys)


def ins_initial_cov(noise, dtype) -> Array:
    """(23, 23) initial covariance of :func:`jvslam.filters.initial_ins_belief`, traced in the
    GPS noise levels (so the initial position / GPS-error uncertainty follows the tuning)."""
    sb2 = jnp.exp(
        2.0 * jnp.stack([noise.log_sigma_gps_bias_h] * 2 + [noise.log_sigma_gps_bias_v])
    ).astype(dtype)
    sw2 = jnp.exp(2.0 * jnp.stack([noise.log_sigma_gps_h] * 2 + [noise.log_sigma_gps_v])).astype(
        dtype
    )
    var = jnp.concatenate(
        [
            sb2 + sw2,
            jnp.full(4, 0.05**2, dtype),
            jnp.full(3, 1.0, dtype),
            jnp.full(3, 0.2**2, dtype),
            jnp.full(3, jnp.deg2rad(0.5) ** 2, dtype),
            jnp.full(3, 1e-6, dtype),
            jnp.full(1, 25.0, dtype),
            sb2,
        ]
    )
    P = jnp.diag(var)
    i = jnp.arange(3)
    P = P.at[i, 20 + i].set(-sb2).at[20 + i, i].set(-sb2)
    return P


AIDING_AGES = (
    ("gps_age", "gps_valid", "gps_t"),
    ("attitude_age", "attitude_valid", "att_t"),
    ("gps_vel_age", "gps_vel_valid", "gps_vel_t"),
    ("baro_age", "baro_valid", "baro_t"),
)
"""(``InsInputs`` age, its ``InsInputs`` valid flag, the ``InsFlight`` sample time) per aiding
sensor: ages are re-cut from the sample times at another camera offset, zero where invalid."""


def _inputs_at_offset(flight: InsFlight, offset: Array) -> InsInputs:
    """The INS inputs at another camera offset (see :func:`jvslam.io.steps_at_offset`): IMU
    slot dts re-cut at the moved frame times, aiding sample ages ``t_k - t_sample``; the
    assignment of samples to steps is held (exact while no sample crosses a frame time)."""
    inp = flight.inputs
    dtype = inp.dt.dtype
    t_k = flight.t_cam + offset.astype(dtype)
    t_prev = t_k - flight.dt_frame
    end = jnp.minimum(flight.imu_t_end, t_k[:, None])
    start = jnp.maximum(flight.imu_t_start, t_prev[:, None])
    dt = jnp.where(inp.mask, jnp.clip(end - start, 0.0), 0.0)
    ages = {
        age: jnp.where(getattr(inp, valid), t_k - getattr(flight, t), 0.0)
        for age, valid, t in AIDING_AGES
    }
    return inp._replace(dt=dt, **ages)


class InsModel(eqx.Module):
    """The GPS / attitude / baro aided INS (:func:`jvslam.filters.run_ins`'s step, built from
    the public ``ins_process`` / ``propagate_robot_block`` / ``apply_robot_updates``) as a
    tunable model. Reads every INS noise value and, when present, ``t_offset_cam_to_imu``.

    Attributes:
        chunk: steps per rematerialised chunk (:func:`scan_checkpointed`).
        gate_scale: the INS chi-square gate factor (static, as in InsNoise).
    """

    chunk: int = eqx.field(static=True, default=128)
    gate_scale: float = eqx.field(static=True, default=4.0)

    param_names = (
        "sigma_accel",
        "sigma_gyro",
        "sigma_accel_bias",
        "sigma_gyro_bias",
        "sigma_gps_h",
        "sigma_gps_v",
        "sigma_gps_bias_h",
        "sigma_gps_bias_v",
        "tau_gps_bias",
        "sigma_gps_vel",
        "sigma_gps_vel_v",
        "sigma_attitude",
        "sigma_baro",
        "sigma_baro_bias",
        "t_offset_cam_to_imu",
    )

    def __call__(self, values: dict[str, Array], flight: InsFlight) -> StepOutputs:
        return self.replay(values, flight)

    def replay(self, values: dict[str, Array], flight: InsFlight, with_prior: bool = False):
        """The scan; ``with_prior`` also returns the predicted (pre-update) attitude (S, 4)
        at each step: ``(StepOutputs, q_prior)``."""
        dtype = flight.x0.dtype
        logs = {k: jnp.log(v) for k, v in values.items() if k in _INS_NAMES}
        noise = noise_from_values(logs, self.gate_scale)
        noise = jax.tree.map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, noise)
        inputs = flight.inputs
        if "t_offset_cam_to_imu" in values:
            inputs = _inputs_at_offset(flight, values["t_offset_cam_to_imu"])
        belief0 = Gaussian(flight.x0, ins_initial_cov(noise, dtype))
        layout = INS_LAYOUT

        def step(belief, inp):
            x_new, F, Q = ins_process(noise, belief.mean[: layout.robot_dim], inp, layout)
            belief = propagate_robot_block(belief, layout, x_new, F, Q)
            extra = (belief.mean[3:7],) if with_prior else ()  # the predicted attitude
            belief, _, _, ll = apply_robot_updates(noise, belief, layout, INS_UPDATERS, inp)
            ll = jnp.where(inp.step_valid & jnp.isfinite(ll), ll, 0.0)
            out = (ll, belief.mean[0:3], belief.cov[0:3, 0:3], belief.mean[3:7])
            return belief, out + extra

        _, ys = scan_checkpointed(step, belief0, inputs, self.chunk)
        out = StepOutputs(*ys[:4], inputs.step_valid)
        return (out, ys[4]) if with_prior else out

    def ground_truth(self, values: dict[str, Array], flight: InsFlight):
        """(p_gt (S, 3), q_gt (S, 4), valid (S,)) at the (possibly moved) frame times: the
        position moves to first order with the true velocity, ``p + v (offset - offset0)``."""
        p = flight.p_gt
        if "t_offset_cam_to_imu" in values:
            d = (values["t_offset_cam_to_imu"] - flight.offset0).astype(p.dtype)
            p = p + flight.v_gt * d
        return p, flight.q_gt, flight.gt_valid & flight.inputs.step_valid


class RandomWalkFlight(NamedTuple):
    """A 1-D random walk ``x_k = x_{k-1} + w``, ``z_k = x_k + v`` (step axis first).

    Attributes: z (S,) measurements; dt (S,) s; valid (S,) bool measurement present;
    x_true (S,) the true state (ground truth); x0 (), P0 () initial mean / variance;
    step_valid (S,) bool; weight () 1 real / 0 padding flight.
    """

    z: Array
    dt: Array
    valid: Array
    x_true: Array
    x0: Array
    P0: Array
    step_valid: Array
    weight: Array


class RandomWalkModel(eqx.Module):
    """Exact Kalman filter of :class:`RandomWalkFlight` (the reference for the tuner's tests):
    reads ``sigma_process`` (units/sqrt(s)) and ``sigma_measurement`` (units)."""

    chunk: int = eqx.field(static=True, default=64)
    param_names = ("sigma_process", "sigma_measurement")

    def __call__(self, values: dict[str, Array], flight: RandomWalkFlight) -> StepOutputs:
        q = values["sigma_process"] ** 2
        r = values["sigma_measurement"] ** 2

        def step(c, inp):
            x, P = c
            z, dt, valid, sv = inp
            P = P + jnp.where(sv, q * dt, 0.0)
            S = P + r
            use = valid & sv & jnp.isfinite(z)
            innov = jnp.where(use, z - x, 0.0)
            K = P / S
            x = jnp.where(use, x + K * innov, x)
            P = jnp.where(use, (1 - K) ** 2 * P + K**2 * r, P)  # Joseph form
            ll = jnp.where(use, -0.5 * (innov**2 / S + jnp.log(2 * jnp.pi * S)), 0.0)
            return (x, P), (ll, x[None], P[None, None])

        xs = (flight.z, flight.dt, flight.valid, flight.step_valid)
        _, (ll, p, P) = scan_checkpointed(step, (flight.x0, flight.P0), xs, self.chunk)
        S = ll.shape[0]
        qid = jnp.zeros((S, 4), ll.dtype).at[:, 0].set(1.0)
        return StepOutputs(ll, p, P, qid, flight.step_valid)

    def ground_truth(self, values, flight: RandomWalkFlight):
        S = flight.z.shape[0]
        qid = jnp.zeros((S, 4), flight.z.dtype).at[:, 0].set(1.0)
        return flight.x_true[:, None], qid, flight.step_valid
