"""Numerically safe building blocks shared by models, flow and filters.

Every function here is pure, jit/vmap-able, dtype-preserving, and has finite values *and*
finite reverse-mode gradients at its singular points (the "double where" trick: the unsafe
branch is evaluated on a dummy argument where it would be singular, so its NaN gradient is
never propagated; see jaxlie's SO3 implementation and JAX FAQ "gradients contain NaN where
using where").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def eps_for(x: Array) -> float:
    """A small positive number suited to the dtype of ``x`` (sqrt of machine epsilon)."""
    import numpy as np

    dt = x.dtype if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) else jnp.float32
    return float(np.sqrt(np.finfo(dt).eps))


def safe_norm(x: Array, axis: int = -1, keepdims: bool = False) -> Array:
    """Euclidean norm with a zero (not NaN) gradient at x == 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    is_zero = sq <= 0.0
    safe_sq = jnp.where(is_zero, jnp.ones_like(sq), sq)
    n = jnp.where(is_zero, jnp.zeros_like(sq), jnp.sqrt(safe_sq))
    return n if keepdims else jnp.squeeze(n, axis=axis)


def safe_sqrt(x: Array) -> Array:
    """``sqrt(max(x, 0))``: 0 at and below 0, with gradient 0 there (not +inf / NaN).

    The one safe square root in jvslam. Above 0 it is ``jnp.sqrt`` exactly (values and
    gradients); at ``x <= 0`` (rounding below zero of a quantity that is >= 0 in exact
    arithmetic, or an unused ``where`` branch) it returns 0 and a zero gradient.
    """
    pos = x > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, jnp.ones_like(x))), jnp.zeros_like(x))


def safe_div(num: Array, den: Array, eps: float | None = None) -> Array:
    """``num / den`` with ``|den|`` clamped to at least ``eps`` (sign kept; 0 counts as +).

    The one safe division in jvslam. ``eps`` defaults to sqrt(machine epsilon) of ``den``'s
    floating dtype (1.5e-8 float64, 3.5e-4 float32; integer ``den``: float32's); pass the
    scale-appropriate clamp for quantities of unknown size. Where ``|den| >= eps`` it is the
    plain quotient (values and gradients); inside the clamp the value is ``num / (+-eps)``,
    finite, with gradient ``1 / (+-eps)`` w.r.t. ``num`` and 0 w.r.t. ``den``.
    """
    e = eps_for(den) if eps is None else eps
    sign = jnp.where(den < 0.0, -1.0, 1.0).astype(jnp.result_type(den))
    den_safe = jnp.where(jnp.abs(den) < e, sign * e, den)
    return num / den_safe


def safe_normalize(x: Array, axis: int = -1, fallback: Array | None = None) -> Array:
    """x / |x| along ``axis``; where |x| == 0 returns ``fallback`` (default: first basis vector)."""
    n = safe_norm(x, axis=axis, keepdims=True)
    is_zero = n <= 0.0
    y = x / jnp.where(is_zero, jnp.ones_like(n), n)
    if fallback is None:
        fallback = jnp.zeros(x.shape[axis], dtype=x.dtype).at[0].set(1.0)
        fallback = jnp.moveaxis(
            jnp.broadcast_to(fallback, jnp.moveaxis(x, axis, -1).shape), -1, axis
        )
    return jnp.where(is_zero, fallback, y)


def wrap_angle(angle: Array) -> Array:
    """Wrap angles (rad) to the half-open interval (-pi, pi].

    Smooth (gradient 1) everywhere except at the wrap point itself.
    """
    angle = jnp.asarray(angle)
    if not jnp.issubdtype(angle.dtype, jnp.floating):
        angle = angle.astype(jnp.result_type(float))
    pi = jnp.asarray(jnp.pi, dtype=angle.dtype)
    wrapped = pi - jnp.mod(pi - angle, 2.0 * pi)
    return wrapped


def skew(v: Array) -> Array:
    """3x3 cross-product matrix: skew(a) @ b == cross(a, b)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def symmetrize(P: Array) -> Array:
    """(P + P^T) / 2 over the last two axes."""
    return 0.5 * (P + jnp.swapaxes(P, -1, -2))


def psd_solve(S: Array, B: Array, jitter: float = 0.0) -> Array:
    """Solve S X = B for symmetric positive definite S by Cholesky (never inverts S).

    ``jitter`` is added to the diagonal (relative to the mean diagonal) for robustness.
    """
    S = symmetrize(S)
    if jitter:
        d = jnp.mean(jnp.diagonal(S, axis1=-2, axis2=-1), axis=-1)[..., None, None]
        S = S + jitter * d * jnp.eye(S.shape[-1], dtype=S.dtype)
    L = jnp.linalg.cholesky(S)
    return jax.scipy.linalg.cho_solve((L, True), B)


def joseph_update(P: Array, K: Array, H: Array, R: Array) -> Array:
    """Joseph-form covariance update (I - K H) P (I - K H)^T + K R K^T, symmetrised.

    Computed in the factored form P - K H P - (K H P)^T + K (H P H^T + R) K^T so that the
    n x n matrix (I - K H) is never formed (O(n^2 m) rather than O(n^3)).
    """
    HP = H @ P
    KHP = K @ HP
    S = HP @ H.T + R
    return symmetrize(P - KHP - KHP.T + K @ S @ K.T)


def all_finite(*xs: Array) -> Array:
    """Scalar bool: every element of every array is finite."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in xs]))
