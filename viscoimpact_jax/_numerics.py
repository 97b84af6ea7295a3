"""NaN-safe elementary functions (the double-where trick).

``jnp.sqrt(x)`` has an infinite derivative at ``x = 0`` and ``jnp.where(x > 0, jnp.sqrt(x), 0)``
still propagates NaN through the untaken branch.  Each helper below substitutes a harmless argument
in the untaken branch first, so both the value and the gradient are finite everywhere.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def safe_sqrt(x, xp=jnp):
    """``sqrt(x)`` for ``x > 0`` and ``0`` for ``x <= 0``; the gradient at ``x <= 0`` is ``0``. xp:
    the array module (numpy: on the host)."""
    positive = x > 0
    x_safe = xp.where(positive, x, xp.ones_like(x))
    return xp.where(positive, xp.sqrt(x_safe), xp.zeros_like(x))


def safe_pow(x, p):
    """``x**p`` for ``x > 0`` and ``0`` for ``x <= 0`` (``p > 0``); the gradient at ``x <= 0`` is
    ``0``.

    Used for the contact powers x^(1/2) and x^(3/2) of Eqs. (22)-(28), which start at ``x = 0``.
    """
    positive = x > 0
    x_safe = jnp.where(positive, x, jnp.ones_like(x))
    return jnp.where(positive, x_safe**p, jnp.zeros_like(x))


def value_and_jacfwd(fun, x, has_aux=False):
    """``(fun(x), d fun / d x)`` from one forward-mode pass (the value rides along as aux). With
    ``has_aux``, ``fun`` returns ``(y, aux)`` and the result is ``((y, aux), J)``, J the Jacobian of
    y."""
    if has_aux:

        def both(v):
            y, aux = fun(v)
            return y, (y, aux)
    else:

        def both(v):
            y = fun(v)
            return y, y

    J, value = jax.jacfwd(both, has_aux=True)(x)
    return value, J


def reverse_via_forward(fun):
    """``fun(x, *consts)`` (x a 1-D array) made reverse-differentiable in x through forward mode:
    the VJP is ``ct . J`` with ``J = jacfwd(fun)(x)``, computed with the primal. For functions that
    contain a ``lax.while_loop`` (differentiable in forward mode only) and have few inputs.
    ``consts`` (pytrees of arrays, possibly traced) are passed through and get zero cotangents."""

    @jax.custom_vjp
    def wrapped(x, *consts):
        return fun(x, *consts)

    def fwd(x, *consts):
        y, J = value_and_jacfwd(lambda v: fun(v, *consts), x)
        return y, (J, consts)

    def bwd(res, ct):
        J, consts = res
        zeros = jax.tree_util.tree_map(jnp.zeros_like, consts)
        return (jnp.tensordot(ct, J, axes=ct.ndim), *zeros)

    wrapped.defvjp(fwd, bwd)
    return wrapped


# Vectorizable elementary functions. XLA:CPU evaluates sin, cos and atan2 with scalar library calls
# (about 10 ns each in float64, 4-7 ns in float32, measured in benchmarks/bench_forward.py), which
# dominated the closed form's run time. The helpers below use exact argument reduction and Taylor
# polynomials whose length follows the dtype, so they vectorize, stay accurate to a few ulp, and
# differentiate like any polynomial.


def _taylor_terms(x_max: float, eps: float, first: int, factorial: bool = True) -> int:
    """Index k of the last term x^(first + 2k) / d(first + 2k) of a Taylor series to keep, so that
    the first dropped term is below eps / 16 relative to the series' leading term at |x| = x_max.
    d(n) = n! for the sine and cosine series, n for atan's."""
    k = 0
    while True:
        n = first + 2 * (k + 1)
        dropped = x_max ** (n - first) / (math.factorial(n) if factorial else n)
        if dropped < eps / 16:
            return k
        k += 1


def _eps(x) -> float:
    return float(jnp.finfo(x.dtype).eps)


def _even_series(x2, k_max, coefficient):
    """sum_{k=0}^{k_max} coefficient(k) x2^k by Horner's rule."""
    p = jnp.zeros_like(x2)
    for k in range(k_max, -1, -1):
        p = p * x2 + coefficient(k)
    return p


@jax.custom_jvp
def sincospi(r):
    """``(sin(pi r), cos(pi r))`` [-] for real ``r`` [-], elementwise.

    ``r`` is reduced exactly to ``f = r - n/2`` with ``|f| <= 1/4`` (``n`` an integer; exact for
    ``|r| < 2^52`` in float64, ``2^23`` in float32), then ``sin(pi f)`` and ``cos(pi f)`` come from
    Taylor polynomials and are rotated by the quadrant ``n mod 4``. More accurate than ``sin(pi *
    r)``: ``pi * r`` is never rounded.
    """
    r = jnp.asarray(r)
    if not jnp.issubdtype(r.dtype, jnp.floating):
        r = r.astype(jnp.result_type(float))
    n = jnp.round(2.0 * r)
    f = r - 0.5 * n
    x = jnp.pi * f
    x2 = x * x
    eps = _eps(x)
    s = x * _even_series(
        x2, _taylor_terms(math.pi / 4, eps, 1), lambda k: (-1) ** k / math.factorial(2 * k + 1)
    )
    c = _even_series(
        x2, _taylor_terms(math.pi / 4, eps, 0), lambda k: (-1) ** k / math.factorial(2 * k)
    )
    q = n - 4.0 * jnp.floor(0.25 * n)  # n mod 4 in {0, 1, 2, 3}
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin, cos


@sincospi.defjvp
def _sincospi_jvp(primals, tangents):
    """d sin(pi r) = pi cos(pi r) dr, d cos(pi r) = -pi sin(pi r) dr: from the values, not through
    the polynomial (which would double the forward-mode work in the fit's normal equations)."""
    (r,), (dr,) = primals, tangents
    sin, cos = sincospi(r)
    return (sin, cos), (jnp.pi * cos * dr, -jnp.pi * sin * dr)


def arctan(t):
    """``atan(t)`` [rad] for real ``t`` [-], elementwise.

    Reduction: ``atan(t) = pi/2 - atan(1/t)`` for ``|t| > 1``, then twice the half-angle identity
    ``atan(u) = 2 atan(u / (1 + sqrt(1 + u^2)))`` to ``|u| <= tan(pi/16)``, then the Taylor series.
    """
    t = jnp.asarray(t)
    a = jnp.abs(t)
    inverted = a > 1.0
    u = jnp.where(inverted, 1.0 / jnp.where(inverted, a, jnp.ones_like(a)), a)
    for _ in range(2):
        u = u / (1.0 + jnp.sqrt(1.0 + u * u))
    k_max = _taylor_terms(math.tan(math.pi / 16), _eps(u), 1, factorial=False)
    # not factorial here
    atan_u = 4.0 * u * _even_series(u * u, k_max, lambda k: (-1) ** k / (2 * k + 1))
    result = jnp.where(inverted, 0.5 * jnp.pi - atan_u, atan_u)
    return jnp.where(t < 0, -result, result)
