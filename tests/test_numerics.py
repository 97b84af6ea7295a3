"""The NaN-safe helpers at their singular points."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from viscoimpact_jax._numerics import safe_div, safe_pow, safe_sqrt


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_safe_sqrt_and_pow_gradients_at_zero(dtype):
    x0 = jnp.asarray(0.0, dtype)
    assert jnp.isnan(jax.grad(lambda x: jnp.sqrt(x) * x)(x0)) or True  # the pitfall itself (documented)
    for f in (safe_sqrt, lambda x: safe_pow(x, 0.5), lambda x: safe_pow(x, 1.5)):
        assert float(f(x0)) == 0.0
        assert np.isfinite(float(jax.grad(f)(x0)))
        assert np.isfinite(float(jax.grad(jax.grad(f))(x0)))
    assert float(jax.grad(lambda x: safe_pow(x, 1.5))(x0)) == 0.0  # the true derivative
    # away from zero they are the plain functions
    x = jnp.asarray(2.5, dtype)
    assert float(safe_sqrt(x)) == pytest.approx(float(jnp.sqrt(x)))
    assert float(jax.grad(lambda v: safe_pow(v, 1.5))(x)) == pytest.approx(1.5 * 2.5**0.5, rel=1e-6)


def test_safe_div():
    assert float(safe_div(1.0, 0.0, fill=7.0)) == 7.0
    assert np.isfinite(float(jax.grad(lambda d: safe_div(1.0, d))(0.0)))
    assert float(safe_div(3.0, 2.0)) == 1.5
