"""The fit's report at its optimum: the material, the context for advice, the rows and the result
object."""

from __future__ import annotations

import math

import jax
import numpy as np

import viscoimpact_jax as vi

from .._compile.objective import _loss_jit
from .._compile.optimum import _at_optimum
from .._compile.variants import for_derivatives
from .._problem.priors import prior_arrays
from .._problem.reach import row_issues as _row_issues
from .._problem.transforms import PARAMETERS
from .._report import goodness as _goodness
from .._report.advice import Context
from .._report.result import FitResult
from .._solver.solvers import RESULTS
from .._uncertainty import covariance as _covariance
from .._uncertainty.determined import determined
from .problem import _fitted_scenes, _without_friction
from .status import _at_bound, _at_noise_floor, _k_p_warnings, _left_out, _status_text


def _cell_weights(problem, at, n_fitted) -> np.ndarray:
    """The inverse noise variance of every cell (n_obs * n_rows,), 0 where not observed or invalid
    at the optimum: 1 with sigma columns, else the observable's own residual variance over its
    degrees of freedom with the n_fitted parameters (``_covariance``)."""
    n_obs = len(problem.observables)
    state = np.rint(at["status"]).astype(int)
    cells = np.asarray(problem.data["mask"]) & (state == 0)[None, :]
    r = np.where(cells, np.asarray(at["r"]).reshape(n_obs, -1), np.nan)
    s2 = _covariance.observable_variances(r, cells, _sigma_given(problem), n_fitted)
    return np.repeat(1.0 / s2, r.shape[1]) * cells.reshape(-1)


def _sigma_given(problem) -> np.ndarray:
    """Per observable of the fit, whether the data give its sigma column (bool, (n_obs,))."""
    return np.array([problem.impacts.sigma.get(o) is not None for o in problem.observables])


def _optimum(problem, run, method):
    """The report arrays at the best start (``_at_optimum``), recomputed at that start's initial
    candidate when no start reached a finite loss; and the index of the best start and its loss."""
    loss = np.array(run["loss"])
    best = int(np.argmin(loss))
    at = run["report"]
    if not np.isfinite(loss[best]):
        pr = problem
        z_best = run["first_candidates"][best]
        loss[best] = float(
            _loss_jit(
                z_best, pr.base, pr.data, observables=pr.observables, method=method, param=pr.param
            )
        )
        at = jax.device_get(
            _at_optimum(
                z_best,
                run["z"],
                pr.base,
                pr.data,
                observables=pr.observables,
                method=method,
                param=pr.param,
            )
        )
    return at, best, loss


def _report(
    problem,
    run,
    impacts,
    kept,
    unreachable,
    user_method,
    optimizer,
    dropped,
    g,
    tol,
    max_steps,
    held=None,
) -> FitResult:
    """Covariance, identifiability and goodness of fit at the optimum, as a ``FitResult``."""
    pr, held = problem, dict(held or {})
    at, best, loss = _optimum(pr, run, for_derivatives(user_method, pr.impacts.n_rows))
    state = np.rint(at["status"]).astype(int)
    invalid = _row_issues(impacts, kept, state)
    left_out = _left_out(pr, {n: float(v) for n, v in zip(PARAMETERS, at["parameters"])})
    n_fitted = len(pr.param.free) - len(left_out)
    weights = _cell_weights(pr, at, n_fitted)
    noise_floor = _at_noise_floor(pr, at, weights, user_method)
    result, status = _status_text(
        run, best, tol, max_steps, g.runaway, invalid, len(kept), noise_floor
    )
    est = _estimates(pr, at, run, best, g, state, weights, held, left_out)
    n_obs = len(pr.observables)
    cells = np.asarray(pr.data["mask"]) & (state == 0)[None, :]
    r = np.where(cells, at["r"].reshape(n_obs, -1), np.nan)
    residuals_ = {o: r[j] for j, o in enumerate(pr.observables)}
    sigma_given = dict(zip(pr.observables, _sigma_given(pr).tolist()))
    goodness = _goodness.assess(
        residuals_,
        sigma_given,
        n_fitted,
        _goodness.covariates(pr.impacts),
        approximate_method=user_method.approximate,
        unreachable=() if dropped else unreachable,
        invalid_rows=invalid,
        noise=user_method.relative_noise,
        context=_context(pr, user_method, held),
    )
    values, std = est["values"], est["std"]
    h = run["hist"][best]
    return FitResult(
        material=_material(pr, at),
        parameters=values,
        std_errors=std,
        correlation=est["corr"],
        residuals={o: _all_rows(v, kept, impacts.n_rows) for o, v in residuals_.items()},
        predictions={
            o: _all_rows(at["pred"][j], kept, impacts.n_rows) for j, o in enumerate(pr.observables)
        },
        loss_history=h[~np.isnan(h)],
        loss=float(loss[best]),
        converged=result.converged,
        status=status,
        identifiability=est["ident"],
        fixed=est["fixed"],
        n_rows=impacts.n_rows,
        n_steps=int(run["steps"][best]),
        starts={
            "loss": loss,
            "converged": RESULTS.converged(np.asarray(run["result"])) & np.isfinite(loss),
            "parameters": {n: v for n, v in zip(PARAMETERS, at["starts"]) if n in values},
        },
        goodness=goodness,
        result=result,
        invalid_rows=invalid,
        unreachable_rows=unreachable,
        dropped_unreachable=dropped,
        method=user_method,
        optimizer=optimizer,
        observables=pr.observables,
        scenes=_fitted_scenes(pr),
        linearization=_linearization(pr, at, kept),
        log_covariance=est["log_covariance"],
        constraints=pr.constraints,
        held={n: dict(h, value=values[n]) for n, h in held.items()},
        sources=est["sources"],
        at_bound=est["at_bound"],
    )


def _linearization(pr, at, kept) -> dict:
    """The residuals and J^T at the optimum, for the bootstrap's Gauss-Newton starts."""
    return {
        "free": pr.param.free,
        "observables": pr.observables,
        "rows": kept,
        "r": np.asarray(at["r"]).reshape(-1),
        "JT": np.asarray(at["JT"]),
    }


def _estimates(pr, at, run, best, g, state, weights, held, left_out) -> dict:
    """The parameters at the optimum and what the data determine of them: "values", "std" and "corr"
    (standard errors and correlations of the determined ones), "ident" (``Identifiability``),
    "fixed" (as listed: a friction only where the user fixed it), "at_bound", "log_covariance" and
    "sources". left_out: the free slots not estimated (``_left_out``)."""
    names = [PARAMETERS[i] for i in _covariance.slot_parameters(at["dlogp_dz"], pr.param.free)]
    values = {n: float(v) for n, v in zip(PARAMETERS, at["parameters"])}
    moved = pr.param.moved(pr.base)
    fixed = tuple(
        p for p in PARAMETERS if p not in moved and p not in pr.structural_zero and p not in held
    )
    limit = pr.constraints.deformation_limit
    at_bound = _at_bound(values, pr.param, names, at["deformation_ratio"], state == 0, limit)
    det = determined(
        at,
        pr.param.free,
        weights,
        prior_arrays(pr.priors)["weight"],
        left_out,
        fixed + tuple(held) + tuple(n for n in at_bound if n == "k_p"),
        pr.structural_zero,
    )
    ident = det.identifiability
    ident.warnings.extend(_k_p_warnings(run, best, values, "k_p" in names, g, pr.param.k_p_bounds))
    undetermined = {
        n
        for n in PARAMETERS
        if n in pr.structural_zero or (n not in fixed and n not in held and not ident.determined[n])
    }
    unknown_noise = _unknown_noise(pr, weights, len(pr.param.free) - len(left_out), ident.warnings)
    no_bars = set(PARAMETERS) - set(fixed) if unknown_noise else set()
    std, corr = _covariance.standard_errors(
        det.log_covariance, values, undetermined | set(held) | no_bars, fixed
    )
    # the default friction (inf, no slip) is fixed internally, but only a friction the user fixed
    # is listed
    fixed_all = tuple(p for p in fixed if p != "friction") + tuple(
        k for k in ("k_h", "friction") if k in pr.param.fixed_dict
    )
    # the no-slip default: not a parameter of this fit
    if "friction" not in fixed_all and "friction" not in names:
        values, std = _without_friction(values), _without_friction(std)
    return dict(
        values=values,
        std=std,
        corr=corr,
        ident=ident,
        fixed=fixed_all,
        at_bound=at_bound,
        log_covariance=det.log_covariance,
        sources=det.sources,
    )


def _unknown_noise(pr, weights, n_fitted, warnings) -> bool:
    """Whether no std error can be estimated (``_covariance.unknown_noise``); adds the warning that
    says why."""
    why = _covariance.unknown_noise(
        pr.observables, _sigma_given(pr), int(np.count_nonzero(weights)), n_fitted
    )
    warnings.extend([f"std errors: not estimated: {why}."] if why else [])
    return why is not None


def _context(problem, method, held) -> Context:
    """What the fit had, for the advice (``fitting._report.advice``)."""
    fixed = problem.param.fixed_dict
    friction = (
        "fitted"
        if "log_friction" in problem.param.free
        else "fixed"
        if fixed.get("friction", math.inf) != math.inf
        else "no-slip"
    )
    return Context(
        problem.observables,
        tuple(fixed),
        tuple(held),
        method.approximate,
        method.stick_slip,
        friction,
    )


def _material(problem, at) -> vi.Material:
    """The fitted ``Material`` at the optimum, in the data's dtype (friction None: the no-slip
    path)."""
    dtype = problem.data["obs"].dtype
    k_h = float(problem.param.fixed_values(problem.base).get("k_h", 1.0))
    mu = float(at["parameters"][5])
    return vi.Material(
        *(np.asarray(v, dtype) for v in at["parameters"][:5]),
        np.asarray(k_h, dtype),
        None if mu == math.inf else mu,
    )


def _all_rows(values, kept, n_rows) -> np.ndarray:
    """Per-row values of the fitted rows, at their places among all n_rows rows (NaN where a row was
    dropped)."""
    if kept.size == n_rows:
        return values
    out = np.full(n_rows, np.nan, dtype=np.result_type(values, np.float32))
    out[kept] = values
    return out
