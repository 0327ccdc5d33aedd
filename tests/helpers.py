"""Shared test helpers: finite-difference Jacobians in float64, a small simulator config."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np


def fd_jacobian(f: Callable, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian of f at x (float64). Shape f(x).shape + x.shape."""
    x = np.asarray(x, dtype=np.float64)
    y0 = np.asarray(f(jnp.asarray(x)))
    J = np.zeros(y0.shape + x.shape)
    for idx in np.ndindex(x.shape):
        dx = np.zeros_like(x)
        dx[idx] = eps
        yp = np.asarray(f(jnp.asarray(x + dx)))
        ym = np.asarray(f(jnp.asarray(x - dx)))
        J[(...,) + idx] = (yp - ym) / (2 * eps)
    return J


def assert_jacobian_matches_fd(
    f: Callable, x: np.ndarray, rtol: float = 1e-6, atol: float = 1e-7, eps: float = 1e-6
) -> None:
    """jax.jacfwd and jax.jacrev of f at x both agree with central differences."""
    x = jnp.asarray(x, dtype=jnp.float64)
    J_fd = fd_jacobian(f, np.asarray(x), eps=eps)
    J_fwd = np.asarray(jax.jacfwd(f)(x))
    J_rev = np.asarray(jax.jacrev(f)(x))
    assert np.all(np.isfinite(J_fwd)) and np.all(np.isfinite(J_rev)), "non-finite Jacobian"
    np.testing.assert_allclose(J_fwd, J_fd, rtol=rtol, atol=atol)
    np.testing.assert_allclose(J_rev, J_fwd, rtol=1e-9, atol=1e-12)


def small_sim_config(**kw):
    """Simulator config with a low-resolution camera (160x120, the default field of view) and a
    1 km terrain tile: quick renders for tests. ``kw`` overrides any ``SimConfig`` field."""
    from jvslam.sim import SimConfig

    base = dict(
        terrain_size_m=1024.0,
        width=160,
        height=120,
        fx=522.4 / 4,
        fy=521.7 / 4,
        cx=(323.8 + 0.5) / 4 - 0.5,
        cy=(236.1 + 0.5) / 4 - 0.5,
    )
    base.update(kw)
    return SimConfig(**base)
