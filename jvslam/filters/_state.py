"""State layout: named robot blocks plus a fixed-capacity landmark map, and block operations.

A filter state is one flat mean ``x`` (n,) and covariance ``P`` (n, n) with

    x = [robot blocks (robot_dim) | landmark slot 0 (landmark_dim) | ... | slot L-1]

:class:`StateLayout` names the robot blocks (``layout["p"]`` is a slice) and computes the
indices of landmark slots, so no code uses magic numbers. The block operations here never
form a state-sized matrix: propagation with a robot Jacobian ``F`` (r, r) updates
``P_rr <- F P_rr F^T + Q`` and ``P_rm <- F P_rm`` only (O(r^2 n) rather than O(n^3)), and the
quaternion normalisation maps the 4 quaternion rows and columns only.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jvslam._numerics import symmetrize
from jvslam.filters._ekf import Gaussian

Array = jax.Array

__all__ = [
    "StateLayout",
    "INS_LAYOUT",
    "propagate_robot_block",
    "normalise_quaternion_block",
]


class StateLayout(eqx.Module):
    """Static description of the state vector: named robot blocks and landmark slots.

    Attributes:
        blocks: ``((name, size), ...)`` robot blocks in order (they start at index 0).
        n_landmarks: number L of landmark slots after the robot part (0 for the INS).
        landmark_dim: length of each slot (6 for inverse depth).
        quaternions: names of the robot blocks that are unit quaternions.
    """

    blocks: tuple[tuple[str, int], ...] = eqx.field(static=True)
    n_landmarks: int = eqx.field(static=True, default=0)
    landmark_dim: int = eqx.field(static=True, default=6)
    quaternions: tuple[str, ...] = eqx.field(static=True, default=("q",))

    def __check_init__(self) -> None:
        names = [b[0] for b in self.blocks]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate block names in {names}")
        for q in self.quaternions:
            if q not in names or dict(self.blocks)[q] != 4:
                raise ValueError(f"quaternion block {q!r} must be a block of size 4")

    @property
    def robot_dim(self) -> int:
        return int(sum(s for _, s in self.blocks))

    @property
    def dim(self) -> int:
        """Total state dimension n = robot_dim + L * landmark_dim."""
        return self.robot_dim + self.n_landmarks * self.landmark_dim

    def __getitem__(self, name: str) -> slice:
        start = 0
        for b, s in self.blocks:
            if b == name:
                return slice(start, start + s)
            start += s
        raise KeyError(f"no block {name!r} in {[b for b, _ in self.blocks]}")

    def indices(self, *names: str) -> np.ndarray:
        """int32 indices of the named robot blocks, concatenated in the given order."""
        return np.concatenate([np.arange(self[n].start, self[n].stop) for n in names]).astype(
            np.int32
        )

    @property
    def robot(self) -> slice:
        return slice(0, self.robot_dim)

    def landmark_start(self, slot: Array | int) -> Array:
        """Index of the first state of landmark ``slot`` (traced ints allowed)."""
        return self.robot_dim + jnp.asarray(slot, jnp.int32) * self.landmark_dim

    def landmark_indices(self, slot: Array | int) -> Array:
        """(..., landmark_dim) int32 state indices of landmark ``slot`` (traced, batched)."""
        return self.landmark_start(slot)[..., None] + jnp.arange(self.landmark_dim, dtype=jnp.int32)

    def landmarks(self, x: Array) -> Array:
        """(L, landmark_dim) landmark part of a mean vector."""
        return x[self.robot_dim :].reshape(self.n_landmarks, self.landmark_dim)

    def with_landmarks(self, n_landmarks: int, landmark_dim: int = 6) -> StateLayout:
        return StateLayout(self.blocks, n_landmarks, landmark_dim, self.quaternions)


#: The aided INS robot state (23): strapdown 19 + baro bias + GPS Gauss-Markov error.
INS_LAYOUT = StateLayout(
    (
        ("p", 3),
        ("q", 4),
        ("v", 3),
        ("ba", 3),
        ("bg", 3),
        ("g", 3),
        ("baro_bias", 1),
        ("gps_error", 3),
    )
)


def propagate_robot_block(
    belief: Gaussian, layout: StateLayout, x_robot_new: Array, F: Array, Q: Array
) -> Gaussian:
    """Propagate the robot part: ``x_r <- f(x_r)``, ``P_rr <- F P_rr F^T + Q``, ``P_rm <- F P_rm``.

    Args:
        belief: the full state (n,), (n, n).
        x_robot_new: (r,) propagated robot mean; F, Q: (r, r) robot Jacobian and process noise.
    """
    x, P = belief
    r = layout.robot_dim
    x = x.at[:r].set(x_robot_new)
    P_rr = symmetrize(F @ P[:r, :r] @ F.T + Q)
    if P.shape[0] == r:
        return Gaussian(x, P_rr)
    rows = jnp.concatenate([P_rr, F @ P[:r, r:]], axis=1)  # (r, n): [P_rr, P_rm]
    P = jax.lax.dynamic_update_slice(P, rows, (0, 0))
    P = jax.lax.dynamic_update_slice(P, rows.T, (0, 0))  # P_rr is exactly symmetric
    return Gaussian(x, P)


def normalise_quaternion_block(belief: Gaussian, layout: StateLayout, name: str = "q") -> Gaussian:
    """Renormalise a quaternion block, mapping P through ``J = d(q/|q|)/dq`` on its 4 rows and
    columns only (RT-SLAM); the rest of P is untouched."""
    x, P = belief
    s = layout[name]
    q = x[s]
    nq = jnp.sqrt(jnp.maximum(jnp.sum(q * q), 1e-30))
    qn = q / nq
    J = (jnp.eye(4, dtype=x.dtype) - jnp.outer(qn, qn)) / nq
    rows = J @ P[s, :]  # (4, n): J P_q.
    qq = symmetrize(rows[:, s] @ J.T)  # J P_qq J^T
    rows = rows.at[:, s].set(qq)
    # explicit dynamic-update-slices: XLA writes them in place (the scatter form of the column
    # write became a loop over all of P: 0.15-0.17 ms per call at n = 630)
    P = jax.lax.dynamic_update_slice(P, rows, (s.start, 0))
    P = jax.lax.dynamic_update_slice(P, rows.T, (0, s.start))
    return Gaussian(x.at[s].set(qn), P)
