"""Compiled programs at one point of the fit: the residuals and their report, the Jacobian's parts,
the structural-dependence check, the optimum's arrays and the parameters of a batch of points."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .._problem.loss import hertz_excess, prior_residuals, statuses, weighted
from .._problem.transforms import PARAMETERS
from .._solver.trust_region import value_and_tangents
from .quick import quick_compile_jit
from .stored import serialized


def _residuals_and_report(z, base, data, observables, method, param):
    """The weighted residuals at z (one (n_rows,) array per observable, then the priors'
    (n_priors,): ``prior_residuals``) and, as aux, what the report needs besides them: the
    predictions (a tuple, one (n_rows,) array per observable) and the rows' Status codes (as
    floats). Rows beyond base["max_deformation"] (x_m / R; inf: no limit) are invalid, behind a
    graded wall (``fitting._problem.loss.weighted``)."""
    material = param.material(z, base, dtype=data["obs"].dtype)
    limit = base["max_deformation"]
    pred, status, ratio = statuses(material, data, observables, method, limit)
    r = weighted(pred, status == 0, data, hertz_excess(material, data, limit))
    return r + (prior_residuals(_log_params(z, base, param), base),), (
        pred,
        status.astype(z.dtype),
        ratio,
    )


def _report_zeros(k, data, observables, xp=jnp, per_row=2, n_priors=None):
    """Zeros shaped as (residuals, their tangents J^T, (predictions, status)) of
    ``_residuals_and_report`` (``n_priors``: the priors' residuals after the observables',
    PRIOR_NAMES by default; 0: none, the rate fit's); ``per_row`` > 1 adds more (n_rows,) arrays
    after the status (the rate fit's omega*)."""
    n, dt = data["obs"].shape[1], data["obs"].dtype
    n_p = len(PARAMETERS) if n_priors is None else n_priors
    rows = tuple(xp.zeros(n, dt) for _ in observables)
    r = rows + ((xp.zeros(n_p, dt),) if n_p else ())
    T = tuple(xp.zeros((k, n), dt) for _ in observables) + (
        (xp.zeros((k, n_p), dt),) if n_p else ()
    )
    return r, T, (rows, *(xp.zeros(n, dt) for _ in range(per_row)))


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _jacobian_parts(z, base, data, *, observables, method, param):
    """J^T of the weighted residuals w.r.t. the free slots, observable by observable (a tuple of (k,
    n_rows) arrays; forward mode, the k tangents batched on the leading axis), with the residuals
    and the predictions at z (tuples of (n_rows,) arrays)."""

    def f(zz):
        return _residuals_and_report(zz, base, data, observables, method, param)

    (r, (pred, status, ratio)), (T, _) = value_and_tangents(f, z)
    return T, r, pred, status, ratio


def _log_params(z, base, param):
    """log of the five parameters at z; a loss modulus fixed at 0 (an elastic pair) gives log 1 = 0,
    a constant."""
    p = jnp.stack(
        [jnp.asarray(v, dtype=z.dtype) for v in (param.parameters(z, base)[n] for n in PARAMETERS)]
    )
    return jnp.log(jnp.where(p > 0, p, 1.0))


@quick_compile_jit(static_argnames=("observables", "method", "param", "rows"))
def _slot_dependence(z, base, data, *, observables, method, param, rows=None):
    """Whether each free slot moves any weighted residual at z, (k,) bool (structural dependence),
    and whether any row is valid there; on the first ``rows`` rows only when given (a slot that
    moves those moves the whole set)."""
    if rows is not None:
        data = jax.tree_util.tree_map(lambda a: a[..., :rows], data)
    T, _, _, status, _ = _jacobian_parts(
        z, base, data, observables=observables, method=method, param=param
    )
    return jnp.any(jnp.stack([jnp.any(t != 0, axis=1) for t in T]), axis=0), jnp.any(status == 0)


@functools.partial(jax.jit, static_argnames=("observables", "method", "param"))
def _at_optimum(z, Z, base, data, *, observables, method, param):
    """Everything the report needs at the optimum z, in one call and few arrays (each transferred
    array costs ~20 us): J^T (k, n_obs * n_rows), the residuals (n_obs * n_rows,) and predictions
    (n_obs, n_rows), observable by observable; the rows' Status codes (n_rows,, as floats); d
    log(parameter) / d z (5, k); the parameters in PARAMETERS order at z (5,) and at every point of
    Z (5, ...)."""
    T, r, pred, status, ratio = _jacobian_parts(
        z, base, data, observables=observables, method=method, param=param
    )
    return _report_arrays(z, Z, base, param, T, r, pred, status, ratio)


def _report_arrays(z, Z, base, param, T, r, pred, status, ratio):
    """``_at_optimum``'s dict from J^T, the residuals (the observables', then the priors'),
    predictions and Status codes at z: "JT" and "r" over the observed cells, "JT_prior" and
    "r_prior" of the priors."""
    at_z, starts = (_parameters_jit(zz, base, param=param) for zz in (z, Z))
    return {
        "JT": jnp.concatenate(T[:-1], axis=1),
        "r": jnp.concatenate(r[:-1]),
        "JT_prior": T[-1],
        "r_prior": r[-1],
        "pred": jnp.stack(pred),
        "status": status,
        "deformation_ratio": ratio,
        "dlogp_dz": jax.jacfwd(_log_params)(z, base, param),
        "parameters": jnp.stack([at_z[n] for n in PARAMETERS]),
        "starts": jnp.stack([starts[n] for n in PARAMETERS]),
    }


@quick_compile_jit(static_argnames=("param",))
def _parameters_jit(Z, base, *, param):
    """The five parameters at every point of Z (..., k), each an array (...) of Z's dtype."""
    flat = Z.reshape(-1, Z.shape[-1])
    out = jax.vmap(
        lambda zz: {n: jnp.asarray(v, zz.dtype) for n, v in param.parameters(zz, base).items()}
    )(flat)
    return {n: v.reshape(Z.shape[:-1]) for n, v in out.items()}


_slot_dependence = serialized(_slot_dependence, ("observables", "method", "param", "rows"))


_parameters_jit = serialized(_parameters_jit, ("param",))
