"""The NaN-safe helpers at their singular points."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from viscoimpact_jax._numerics import arctan, safe_pow, safe_sqrt, sincospi


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_safe_sqrt_and_pow_gradients_at_zero(dtype):
    x0 = jnp.asarray(0.0, dtype)
    # the pitfall the helpers avoid: d sqrt / dx = inf at 0
    assert np.isinf(float(jax.grad(jnp.sqrt)(x0)))
    for f in (safe_sqrt, lambda x: safe_pow(x, 0.5), lambda x: safe_pow(x, 1.5)):
        assert float(f(x0)) == 0.0
        assert np.isfinite(float(jax.grad(f)(x0)))
        assert np.isfinite(float(jax.grad(jax.grad(f))(x0)))
    assert float(jax.grad(lambda x: safe_pow(x, 1.5))(x0)) == 0.0  # the true derivative
    # away from zero they are the plain functions
    x = jnp.asarray(2.5, dtype)
    assert float(safe_sqrt(x)) == pytest.approx(float(jnp.sqrt(x)))
    assert float(jax.grad(lambda v: safe_pow(v, 1.5))(x)) == pytest.approx(1.5 * 2.5**0.5, rel=1e-6)


# Independent reference: numpy's long double (80-bit on x86-64, 64-bit mantissa) libm.
_LD = np.longdouble
_PI_LD = _LD("3.14159265358979323846264338327950288")


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_sincospi_against_long_double(dtype):
    rng = np.random.default_rng(0)
    r = np.concatenate(
        [rng.uniform(-9, 9, 4000), np.arange(-20, 21) / 4, rng.uniform(-1e-7, 1e-7, 50), [0.0]]
    )
    r = r.astype(dtype)
    s, c = jax.jit(sincospi)(r)
    assert s.dtype == dtype and c.dtype == dtype
    eps = float(jnp.finfo(dtype).eps)
    x = _PI_LD * r.astype(_LD)
    assert float(np.max(np.abs(np.asarray(s).astype(_LD) - np.sin(x)))) < 2 * eps
    assert float(np.max(np.abs(np.asarray(c).astype(_LD) - np.cos(x)))) < 2 * eps
    # exact at the quadrant points, where sin(np.pi * r) is not
    k = np.arange(-8, 9, dtype=dtype)
    np.testing.assert_array_equal(np.asarray(sincospi(k)[0]), np.zeros_like(k))
    np.testing.assert_array_equal(np.asarray(sincospi(k + 0.5)[1]), np.zeros_like(k))


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_arctan_against_long_double(dtype):
    rng = np.random.default_rng(1)
    t = np.concatenate(
        [rng.uniform(-3, 3, 3000), 10 ** rng.uniform(-9, 9, 3000), -(10 ** rng.uniform(-9, 9, 300))]
    )
    t = np.concatenate([t, [0.0, 1.0, -1.0, np.tan(np.pi / 8), np.tan(np.pi / 16)]]).astype(dtype)
    a = jax.jit(arctan)(t)
    assert a.dtype == dtype
    ref = np.arctan(t.astype(_LD))
    rel = np.abs(np.asarray(a).astype(_LD) - ref) / np.maximum(np.abs(ref), _LD(1e-300))
    assert float(rel.max()) < 4 * float(jnp.finfo(dtype).eps)


def test_sincospi_and_arctan_derivatives():
    r = jnp.array([0.0, 0.1, 0.25, 0.5, 0.75, 1.0, 1.3, -2.6, 7.9])
    ds = jax.vmap(jax.grad(lambda v: sincospi(v)[0]))(r)
    dc = jax.vmap(jax.grad(lambda v: sincospi(v)[1]))(r)
    np.testing.assert_allclose(ds, np.pi * np.cos(np.pi * np.asarray(r)), rtol=0, atol=1e-14)
    np.testing.assert_allclose(dc, -np.pi * np.sin(np.pi * np.asarray(r)), rtol=0, atol=1e-14)
    t = jnp.array([0.0, 0.3, 0.41, 0.42, 1.0, 1.0 + 1e-9, 2.0, -5.0, 1e6])
    da = jax.vmap(jax.grad(arctan))(t)
    np.testing.assert_allclose(da, 1.0 / (1.0 + np.asarray(t) ** 2), rtol=1e-14)
