"""NaN-safe elementary functions (the double-where trick).

``jnp.sqrt(x)`` has an infinite derivative at ``x = 0`` and ``jnp.where(x > 0, jnp.sqrt(x), 0)`` still
propagates NaN through the untaken branch.  Each helper below substitutes a harmless argument in the
untaken branch first, so both the value and the gradient are finite everywhere.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def safe_sqrt(x):
    """``sqrt(x)`` for ``x > 0`` and ``0`` for ``x <= 0``; the gradient at ``x <= 0`` is ``0``."""
    positive = x > 0
    x_safe = jnp.where(positive, x, jnp.ones_like(x))
    return jnp.where(positive, jnp.sqrt(x_safe), jnp.zeros_like(x))


def safe_pow(x, p):
    """``x**p`` for ``x > 0`` and ``0`` for ``x <= 0`` (``p > 0``); the gradient at ``x <= 0`` is ``0``.

    Used for the contact powers x^(1/2) and x^(3/2) of Eqs. (22)-(28), which start at ``x = 0``.
    """
    positive = x > 0
    x_safe = jnp.where(positive, x, jnp.ones_like(x))
    return jnp.where(positive, x_safe**p, jnp.zeros_like(x))


def safe_div(num, den, fill=0.0):
    """``num / den`` where ``den != 0``, ``fill`` elsewhere; no NaN in the value or the gradient."""
    nonzero = den != 0
    den_safe = jnp.where(nonzero, den, jnp.ones_like(den))
    return jnp.where(nonzero, num / den_safe, fill)


def select(mask, x, filler):
    """``jnp.where(mask, x, filler)`` with ``filler`` cast to ``x``'s dtype (no promotion)."""
    x = jnp.asarray(x)
    return jnp.where(mask, x, jnp.asarray(filler, dtype=x.dtype))


def reverse_via_forward(fun):
    """``fun(x, *consts)`` (x a 1-D array) made reverse-differentiable in x through forward mode: the VJP
    is ``ct . J`` with ``J = jacfwd(fun)(x)``, computed with the primal. For functions that contain a
    ``lax.while_loop`` (differentiable in forward mode only) and have few inputs. ``consts`` (pytrees of
    arrays, possibly traced) are passed through and get zero cotangents."""

    @jax.custom_vjp
    def wrapped(x, *consts):
        return fun(x, *consts)

    def fwd(x, *consts):
        def both(v):
            y = fun(v, *consts)
            return y, y

        J, y = jax.jacfwd(both, has_aux=True)(x)
        return y, (J, consts)

    def bwd(res, ct):
        J, consts = res
        zeros = jax.tree_util.tree_map(jnp.zeros_like, consts)
        return (jnp.tensordot(ct, J, axes=ct.ndim), *zeros)

    wrapped.defvjp(fwd, bwd)
    return wrapped
