"""A camera term on the INS replay: per-frame-pair camera rotations against the INS attitude.

The aided INS itself never sees the camera: its likelihood depends on the camera time offset
only through where the frame grid cuts the telemetry (to first order not at all: every sample
is used at its own time, the aiding ages compensated) and not on the mount rotation at all.
:class:`InsCameraModel` adds, per step ``k >= 1``, the log-likelihood of a measured camera
rotation between frames ``k-1`` and ``k`` (camera axes, ``phi_k = Log(R_c(k-1)_from_c(k))``,
e.g. :func:`jvslam.calibration.camera_rotations` from the flow) given the INS posterior
attitudes at the moved frame times ``t_cam + offset`` (the posterior at ``k-1`` and the
prediction at ``k``, i.e. the gyro integral over the frame interval with the INS's bias):

    phi_pred_k = R_cam_from_body Log(R_ned_from_body(k-1)^T R_ned_from_body^-(k)),
    r_k = phi_k - phi_pred_k,  ll_k = -0.5 r^T C^-1 r - 0.5 log det(2 pi C).

It is open loop (the INS does not update from it) and treats the INS relative attitude as
exact (``C`` is the pair's covariance plus ``sigma_floor^2 I``). The offset enters through the
INS replay (re-cut IMU slots and aiding ages, :func:`jvslam.io.steps_at_offset` semantics: the
assignment of samples to steps is that of the offset the flight was built with, so the loss is
exact near that offset and an optimiser moving it by more than a few ms rebuilds the flight
at the new offset), the mount through the conjugation. Same tunable-model contract as
:class:`~jvslam.tune.InsModel`: the losses, parameter sets and batching are unchanged.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jvslam.models import quat_conjugate, quat_log, quat_multiply
from jvslam.tune._data import pad_flight
from jvslam.tune._model import InsFlight, InsModel, StepOutputs

Array = jax.Array

__all__ = ["InsCameraFlight", "InsCameraModel", "camera_pairs_for_steps", "stack_camera_flights"]


class InsCameraFlight(NamedTuple):
    """An :class:`InsFlight` with one camera rotation per step (step axis first, S steps).

    Attributes:
        ins: the INS flight (its ``weight`` is the flight's weight).
        phi: (S, 3) ``Log(R_c(k-1)_from_c(k))`` rad, camera axes (row 0 unused).
        info: (S, 3, 3) inverse covariance of ``phi`` (rad^-2); ignored where not valid.
        pair_valid: (S,) bool, a measured pair ends at step k.
        weight: () 1 real / 0 padding flight (= ``ins.weight``).
    """

    ins: InsFlight
    phi: Array
    info: Array
    pair_valid: Array
    weight: Array


def camera_pairs_for_steps(
    frame_index: np.ndarray, pair_end_index: np.ndarray, phi: np.ndarray, cov: np.ndarray,
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step ``(phi (S, 3), cov (S, 3, 3), pair_valid (S,))`` from pairs given by the frame
    index each ends at (``pair_end_index`` (P,), consecutive frames): step k gets the pair that
    ends at its frame when step k-1 holds the frame before it."""
    fi = np.asarray(frame_index, np.int64)
    S = fi.shape[0]
    out_phi, out_cov = np.zeros((S, 3)), np.tile(np.eye(3), (S, 1, 1))
    ok = np.zeros(S, bool)
    where = {int(f): i for i, f in enumerate(np.asarray(pair_end_index, np.int64))}
    valid = np.ones(len(where), bool) if valid is None else np.asarray(valid, bool)
    for k in range(1, S):
        j = where.get(int(fi[k]))
        if j is not None and fi[k - 1] == fi[k] - 1 and valid[j]:
            out_phi[k], out_cov[k], ok[k] = phi[j], cov[j], True
    return out_phi, out_cov, ok


class InsCameraModel(eqx.Module):
    """:class:`InsModel` plus the camera rotation term (module docstring). Reads every INS
    value, ``t_offset_cam_to_imu`` and ``R_cam_from_body`` (required: the camera term's mount).

    Attributes:
        chunk, gate_scale: as :class:`InsModel`.
        sigma_floor: rad, added in quadrature to each pair's std (the INS's relative attitude
            error and unmodelled pair errors).
        ins_weight: weight of the INS's own log-likelihood (1: the joint NLL; 0: camera term
            only, with the INS as the attitude interpolator).
    """

    chunk: int = eqx.field(static=True, default=128)
    gate_scale: float = eqx.field(static=True, default=4.0)
    sigma_floor: float = eqx.field(static=True, default=0.0)
    ins_weight: float = eqx.field(static=True, default=1.0)

    param_names = InsModel.param_names + ("R_cam_from_body",)

    def __call__(self, values: dict[str, Array], flight: InsCameraFlight) -> StepOutputs:
        ins = InsModel(chunk=self.chunk, gate_scale=self.gate_scale)
        out, q_prior = ins.replay(values, flight.ins, with_prior=True)
        ll = out.log_likelihood * self.ins_weight
        dtype = out.q.dtype
        # body(k-1) from body(k): posterior at k-1 to the prediction at k (the gyro integral
        # with the estimated bias, free of step k's aiding corrections)
        q_rel = quat_multiply(quat_conjugate(out.q[:-1]), q_prior[1:])
        phi_body = quat_log(q_rel)
        R_cb = jnp.asarray(values["R_cam_from_body"], dtype)
        phi_pred = phi_body @ R_cb.T  # Log(R A R^T) = R Log(A)
        r = flight.phi[1:].astype(dtype) - phi_pred
        W = flight.info[1:].astype(dtype)
        if self.sigma_floor:
            C = jnp.linalg.inv(W) + self.sigma_floor**2 * jnp.eye(3, dtype=dtype)
            W = jnp.linalg.inv(C)
        ok = flight.pair_valid[1:] & out.step_valid[1:] & out.step_valid[:-1]
        W = jnp.where(ok[:, None, None], W, jnp.eye(3, dtype=dtype))
        r = jnp.where(ok[:, None], r, 0.0)
        maha = jnp.einsum("si,sij,sj->s", r, W, r)
        _, logdet_w = jnp.linalg.slogdet(W)
        ll_cam = -0.5 * maha + 0.5 * logdet_w - 1.5 * jnp.log(2.0 * jnp.pi)
        ll_cam = jnp.where(ok & jnp.isfinite(ll_cam), ll_cam, 0.0)
        ll = ll.at[1:].add(ll_cam)
        return out._replace(log_likelihood=ll)

    def ground_truth(self, values: dict[str, Array], flight: InsCameraFlight):
        return InsModel.ground_truth(self, values, flight.ins)


def stack_camera_flights(
    flights: list[InsCameraFlight], chunk: int, n_imu: int | None = None, n_steps: int | None = None
) -> InsCameraFlight:
    """Stack :class:`InsCameraFlight` objects on a leading axis, padded with inert steps to a common
    step count (a multiple of ``chunk``, at least ``n_steps``) and IMU width (at least
    ``n_imu``; fixed sizes keep one compilation across rebuilds). Numpy leaves."""
    S = max([int(f.phi.shape[0]) for f in flights] + [n_steps or 0])
    if chunk > 0:
        S = -(-S // chunk) * chunk
    K = max([int(f.ins.inputs.mask.shape[1]) for f in flights] + [n_imu or 0])
    out = []
    for f in flights:
        n = int(f.phi.shape[0])
        pad = S - n
        ok = np.concatenate([np.asarray(f.pair_valid, bool), np.zeros(pad, bool)])
        phi = np.concatenate([np.asarray(f.phi), np.zeros((pad, 3))])
        info = np.concatenate([np.asarray(f.info), np.tile(np.eye(3), (pad, 1, 1))])
        out.append(InsCameraFlight(pad_flight(f.ins, S, K), phi, info, ok, np.asarray(f.weight)))
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *out)
