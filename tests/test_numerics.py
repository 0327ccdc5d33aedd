"""The shared numerics (jvslam._numerics): documented values and finite gradients at the
singular points, in float32 and float64."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam._numerics import eps_for, safe_div, safe_sqrt


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_safe_sqrt_value_and_gradient_at_and_below_zero(dtype):
    x = jnp.asarray([-1.0, -1e-30, 0.0, 1e-30, 0.25, 4.0], dtype)
    y = safe_sqrt(x)
    assert y.dtype == dtype
    np.testing.assert_array_equal(np.asarray(y)[:3], 0.0)
    np.testing.assert_allclose(np.asarray(y)[3:], np.sqrt(np.asarray(x, np.float64)[3:]), rtol=1e-6)
    g = jax.vmap(jax.grad(safe_sqrt))(x)
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_array_equal(np.asarray(g)[:3], 0.0)  # documented: zero gradient at <= 0
    np.testing.assert_allclose(np.asarray(g)[4:], 0.5 / np.sqrt(np.asarray(x)[4:]), rtol=1e-6)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_safe_div_value_and_gradient_at_zero(dtype):
    e = eps_for(jnp.zeros((), dtype))
    assert e == pytest.approx(np.sqrt(np.finfo(dtype).eps))
    num = jnp.asarray(3.0, dtype)
    for den, expect in ((0.0, 3.0 / e), (-0.0, 3.0 / e), (e / 2, 3.0 / e), (-e / 2, -3.0 / e)):
        d = jnp.asarray(den, dtype)
        v = safe_div(num, d)
        assert v.dtype == dtype and float(v) == pytest.approx(expect, rel=1e-6)
        gn, gd = jax.grad(safe_div, argnums=(0, 1))(num, d)
        assert np.isfinite(float(gn)) and np.isfinite(float(gd))
        assert float(gd) == 0.0 and float(gn) == pytest.approx(expect / 3.0, rel=1e-6)
    # outside the clamp: the plain quotient and its gradient
    d = jnp.asarray(0.5, dtype)
    assert float(safe_div(num, d)) == pytest.approx(6.0)
    gn, gd = jax.grad(safe_div, argnums=(0, 1))(num, d)
    assert float(gn) == pytest.approx(2.0) and float(gd) == pytest.approx(-12.0)
    # an explicit clamp for quantities of unknown scale
    assert float(safe_div(num, jnp.asarray(1e-20, dtype), 1e-30)) == pytest.approx(3e20, rel=1e-6)


def test_one_safe_div_and_safe_sqrt_in_the_package():
    """No private re-implementations: the distortion models use the shared safe_div."""
    from jvslam.models import _distortion

    assert _distortion.safe_div is safe_div
