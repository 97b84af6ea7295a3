"""The fit's objective in z-space: the weighted residuals of every row at a point and their
mean-square loss."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from viscoimpact_jax._numerics import reverse_via_forward

from .._solver.trust_region import sum_of_squares
from .optimum import _residuals_and_report


def _residuals_at(z, base, data, observables, method, param):
    """Weighted residuals at the free slots z (a tuple: one array per observable, then the priors');
    only the residuals of ``_residuals_and_report``."""
    return _residuals_and_report(z, base, data, observables, method, param)[0]


def _loss_fn(z, base, data, observables, method, param):
    r = _residuals_at(z, base, data, observables, method, param)
    n = jnp.maximum(jnp.sum(data["mask"]), 1)
    return 0.5 * sum_of_squares(r) / n


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _loss_jit(z, base, data, *, observables, method, param):
    """The loss as its own jitted function: traced once however often the optimizer calls it."""
    if not method.reverse_mode:
        # the integrator's while_loop differentiates in forward mode: gradient = J^T r over the <= 5
        # slots
        def f(zz, b, d):
            return _loss_fn(zz, b, d, observables, method, param)[None]

        return reverse_via_forward(f)(z, base, data)[0]
    return _loss_fn(z, base, data, observables, method, param)
