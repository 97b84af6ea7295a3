"""Fitting rate-dependent material models (``viscoimpact_jax._rate``) to impacts, and comparing
them.

``fit_rate_model`` composes: a constant-modulus fit (``fitting.fit``) for the start and the
frequencies the impacts probe; starts of the model that reproduce that fit's moduli at the median
frequency, over a grid of omega tau; one vmapped Levenberg-Marquardt solve from all starts
(``fitting._solver.solvers``); and the report: Gauss-Newton errors in the model's own parameters,
identifiability against the probed frequency range, the goodness of fit
(``fitting._report.goodness``) and AIC/BIC. ``compare_models`` fits several and picks one.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

import viscoimpact_jax as vi

from .._compile import chunks
from .._compile.programs import solve_on_host
from .._compile.stored import serialized
from .._problem.loss import (
    TANGENTIAL_OBSERVABLES,
    base_fields,
    host_data,
    predictions,
    simulated,
    weighted,
)
from .._problem.priors import Constraints
from .._solver.solvers import RESULTS, LevenbergMarquardt
from .._solver.trust_region import evaluate
from .params import RateParameterization
from .report import _report
from .result import RateFitResult

OMEGA_TAU_STARTS = (0.1, 0.3, 1.0, 3.0, 10.0)  # omega_med * tau of the Zener-type starts
ALPHA_START = 0.6  # the fractional order of the FractionalZener starts


# --- the jitted solve
# ---------------------------------------------------------------------------------


def _rate_residuals(z, data, *, param, method, observables):
    """Weighted residuals, predictions, statuses and omega* of the model at z; a row whose
    max_compression / radius exceeds data["max_deformation"] is invalid
    (``Status.LARGE_DEFORMATION``)."""
    r = simulated(param.model_at(z, data["fixed"]), data, observables, method)
    pred = predictions({f: getattr(r, f) for f in base_fields(observables)}, observables, data)
    status = jnp.where(
        (r.status == 0) & (r.deformation_ratio > data["max_deformation"]),
        int(vi.Status.LARGE_DEFORMATION),
        r.status,
    )
    return weighted(pred, status == 0, data), pred, status, r.omega_eval


SHARED = ("fixed", "max_deformation")  # data that every chunk of rows and every resample shares


def _residuals_and_report(z, data, *, param, method, observables):
    """The weighted residuals at z and, as aux, what the report needs besides them: predictions,
    statuses (as floats) and omega* per row."""
    r, pred, status, omega = _rate_residuals(
        z, data, param=param, method=method, observables=observables
    )
    return r, (pred, status.astype(z.dtype), omega)


@functools.partial(jax.jit, static_argnames=("param", "method", "observables"))
def _evaluate_starts(Z, data, *, param, method, observables):
    """One Levenberg-Marquardt evaluation at every row of Z (S, k), for ``_solve``'s host loop: ((H,
    g, cost), (r, J^T, (predictions, status, omega*))) per row
    (``fitting._solver.trust_region.evaluate``)."""

    def fn(z):
        return _residuals_and_report(z, data, param=param, method=method, observables=observables)

    return jax.vmap(lambda z: evaluate(fn, z, True))(Z)


def _solve(Z0, data, tol, *, param, method, observables, optimizer, max_steps):
    """The LM fit from every row of Z0 (S, k), its iterations on the host around one compiled
    evaluation of the model at every start (``LevenbergMarquardt.minimize_starts_on_host``, as the
    constant-moduli fit), over the rows in chunks (``fitting._compile.chunks``). The Solution's
    at_end holds each start's last evaluation, which the report reads (``_at_optimum``)."""
    static = dict(param=param, method=method, observables=observables)
    pieces, n = chunks.row_chunks(data, chunks.CHUNK_ROWS, SHARED)
    evaluate_at = chunks.summed(lambda Z, d: _evaluate_starts(Z, d, **static), pieces, n)

    return solve_on_host(
        evaluate_at,
        Z0,
        data,
        tol,
        observables=observables,
        optimizer=optimizer,
        max_steps=max_steps,
        per_row=2,
        n_priors=0,
    )


@functools.partial(jax.jit, static_argnames=("param",))
def _parameter_map(z, fixed, *, param):
    """The free parameters' values at z and their Jacobian d values / dz (k, k)."""

    def flat(zz):
        return param.flat_values(zz, fixed)

    return flat(z), jax.jacfwd(flat)(z)


def _at_optimum(z, end, data, param):
    """What the report needs at z from the solver's last evaluation there, ``end`` = (r, J^T,
    (predictions, status, omega*)): residuals (n_obs * n_rows,), predictions (n_obs, n_rows),
    statuses, omega*, the Jacobian of the residuals (n_obs * n_rows, k), d(parameter values)/dz (k,
    k) and the values. No forward pass of its own: the report's pass compiled in about 13 s for a
    zener fit."""
    r, T, (pred, status, omega) = end
    values, D = jax.device_get(_parameter_map(np.asarray(z), data["fixed"], param=param))
    return {
        "r": np.concatenate(r),
        "pred": np.stack(pred),
        "status": np.rint(status).astype(int),
        "omega": omega,
        "J": np.concatenate(T, axis=1).T,
        "D": D,
        "values": values,
    }


# stored and reloaded across processes where the CLI enables it (fitting._compile.stored): a warm
# rate-model fit traced its solve again otherwise
_evaluate_starts = serialized(_evaluate_starts, ("param", "method", "observables"))
_parameter_map = serialized(_parameter_map, ("param",))


# called eagerly, impact_frequency's fixed-point loop was traced and compiled again in every fit
impact_frequencies = jax.jit(vi.impact_frequency)


# --- starts
# -------------------------------------------------------------------------------------------


def _starts(param, material, omega_med) -> np.ndarray:
    """z of every start: the constant fit's moduli at omega_med, over OMEGA_TAU_STARTS for the Zener
    types."""
    cls = param.model
    fixed = dict(param.fixed)
    taus = fixed.get("taus")
    xs = OMEGA_TAU_STARTS if cls.relaxation_time else (1.0,)
    pairs = ("E",) if param.tie_poisson is not None else ("E", "G")
    out = []
    for x in xs:
        p = {"k_p": float(material.k_p)}
        for pair in pairs:
            S = float(getattr(material, f"{pair}_storage"))
            L = max(float(getattr(material, f"{pair}_loss")), 1e-3 * S)
            p.update(
                {
                    k.format(pair): v
                    for k, v in cls.matching(
                        S, L, omega_med, omega_tau=x, alpha=ALPHA_START, taus=taus
                    ).items()
                }
            )
        p.update({k: v for k, v in fixed.items() if k != "taus"})
        out.append(param.z_from(p))
    return np.stack(out)


# --- the fit
# ------------------------------------------------------------------------------------------


def constant_fix(fix) -> dict:
    """The part of a rate model's fix that a constant-modulus fit shares: k_p and k_h."""
    return {k: v for k, v in dict(fix or {}).items() if k in ("k_p", "k_h")}


def fit_from_constant(
    impacts,
    model,
    base,
    *,
    method=None,
    fix=None,
    tie_poisson=None,
    init=None,
    n_taus=None,
    max_steps=200,
    tol=1e-10,
    constraints=None,
) -> RateFitResult:
    """Fit a rate model (``fitting.fit_rate_model`` documents the arguments) from the
    constant-modulus fit ``base`` (a ``FitResult`` with the same method, ``constant_fix(fix)`` and
    tie_poisson), within the k_p bounds and the deformation limit of ``constraints``
    (``fitting.Constraints``; the defaults where None)."""
    method = vi.Similarity() if method is None else method
    constraints = Constraints() if constraints is None else constraints
    fix = dict(fix or {})
    material = base.material
    scenes = vi.Scene(
        impacts.radius, impacts.mass, impacts.v_normal, impacts.v_tangential, impacts.spin
    )
    omega_c = np.asarray(impact_frequencies(material, scenes))
    omega_med = float(np.median(omega_c))
    if model is vi.Prony and "taus" not in fix:
        n = int(n_taus or 3)
        fix["taus"] = np.geomspace(0.1 / omega_c.max(), 10.0 / omega_c.min(), n)
    observables = tuple(o for o in impacts.observables if np.any(~np.isnan(impacts.observed[o])))
    unused = _unused_shear(model, material, omega_med, fix, tie_poisson, observables)
    param = RateParameterization.build(
        model, {**fix, **unused}, tie_poisson, constraints.k_p_bounds
    )
    # fixed values as data: other values run the same compiled programs
    programs, fixed = param.split()
    data = _device_data(impacts, observables, fixed, constraints)
    Z0 = _starts(param, material, omega_med)
    if init:
        Z0 = np.concatenate([param.z_from({**_start_params(param, Z0[0]), **init})[None], Z0])
    Z0 = np.asarray(Z0, data["obs"].dtype)
    sol = _solve(
        Z0,
        data,
        tol,
        param=programs,
        method=method,
        observables=observables,
        optimizer=LevenbergMarquardt(),
        max_steps=max_steps,
    )
    loss = np.where(np.isfinite(np.asarray(sol.loss)), np.asarray(sol.loss), np.inf)
    best = int(np.argmin(loss))
    at = _at_optimum(
        sol.z[best], jax.tree_util.tree_map(lambda a: a[best], sol.at_end), data, programs
    )
    code = RESULTS(int(sol.result[best]))
    if code == RESULTS.MAX_STEPS_REACHED and int(sol.steps[best]) < max_steps:
        # stopped early: no trial step lowered the cost (``fitting._fit._status_text``)
        code = RESULTS.STALLED
    res = _report(
        impacts,
        param,
        method,
        observables,
        data,
        at,
        code,
        int(sol.steps[best]),
        sol.z[best],
        constraints,
    )
    res = dataclasses.replace(
        res,
        refit={
            "param": programs,
            "data": data,
            "observables": observables,
            "z": np.asarray(sol.z[best]),
        },
    )
    if unused:
        res = dataclasses.replace(
            res,
            notes=res.notes
            + (
                f"{', '.join(unused)}: no observed column depends on them (no tangential "
                "observations); held at "
                "values matching the constant fit",
            ),
        )
    return res


def _device_data(impacts, observables, fixed, constraints) -> dict:
    """The packed observations on the device, with the fixed values and the deformation limit as
    data of the same dtype."""
    host = host_data(impacts, observables)
    dtype = host["obs"].dtype
    return jax.device_put(
        {
            **host,
            "fixed": {n: np.asarray(v, dtype) for n, v in fixed.items()},
            "max_deformation": np.asarray(constraints.deformation_limit, dtype),
        }
    )


def _unused_shear(model, material, omega_med, fix, tie_poisson, observables) -> dict:
    """Values for the shear parameters when no observed column depends on them (no tangential
    observable and no Poisson tie): those that give the constant fit's G', G'' at omega_med, to be
    held fixed."""
    if tie_poisson is not None or any(o in TANGENTIAL_OBSERVABLES for o in observables):
        return {}
    S = float(material.G_storage)
    L = max(float(material.G_loss), 1e-3 * S)
    pair = model.matching(S, L, omega_med, alpha=ALPHA_START, taus=fix.get("taus"))
    return {k.format("G"): v for k, v in pair.items() if k.format("G") not in fix}


def _start_params(param, z) -> dict:
    v = param.values(jnp.asarray(z))
    return {k: np.asarray(x) for k, x in v.items()}
