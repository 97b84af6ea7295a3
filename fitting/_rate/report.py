"""The report of a rate-dependent fit at its optimum: the determined directions, standard errors,
information criteria, notes and the result object."""

from __future__ import annotations

import math

import numpy as np

from .._problem.reach import row_issues as _row_issues
from .._report import advice as _advice
from .._report import goodness as _goodness
from .._report.advice import Context
from .._solver.solvers import RESULTS
from .._uncertainty import covariance as _covariance
from .._uncertainty.identifiability import NULL_RTOL
from .params import model_name
from .result import RateFitResult


def determined_directions(lam) -> np.ndarray:
    """Which eigenvalues of J^T W J lie above NULL_RTOL of the largest: the directions the data
    determine."""
    lam = np.asarray(lam)
    return lam > NULL_RTOL * lam.max() if lam.size and lam.max() > 0 else np.zeros(lam.shape, bool)


def effective_parameters(lam) -> int:
    """The number of parameter combinations the data determine (the numerical rank of J^T W J, from
    its eigenvalues lam): the parameter count of the information criteria."""
    return int(np.sum(determined_directions(lam)))


def _gauss_newton(JTJ):
    """From one eigendecomposition of J^T W J: the covariance of z (the pseudo-inverse over the
    determined directions), the rank, and per slot whether an undetermined direction moves it (its
    parameter is then not determined, whatever the pseudo-inverse says)."""
    lam, vec = np.linalg.eigh(JTJ)
    keep = determined_directions(lam)
    cov = (vec[:, keep] / lam[keep]) @ vec[:, keep].T
    return cov, int(keep.sum()), np.any(np.abs(vec[:, ~keep]) > 1e-4, axis=1)


def _report(
    impacts, param, method, observables, data, at, code, steps, z, constraints=None
) -> RateFitResult:
    n_obs = len(observables)
    ok = np.asarray(at["status"]) == 0
    invalid = _row_issues(impacts, np.arange(impacts.n_rows), np.asarray(at["status"]))
    cells = np.asarray(data["mask"]) & ok[None, :]
    r = np.where(cells, at["r"].reshape(n_obs, -1), np.nan)
    sigma_given = np.array([impacts.sigma.get(o) is not None for o in observables])
    k = len(param.slots)
    s2 = _covariance.observable_variances(r, cells, sigma_given, k)
    weights = np.repeat(1.0 / s2, r.shape[1]) * cells.reshape(-1)
    J = np.asarray(at["J"])
    cov_z, rank, lost = _gauss_newton(J.T @ (weights[:, None] * J))
    D = np.asarray(at["D"])
    sd = np.sqrt(np.clip(np.diag(D @ cov_z @ D.T), 0, None))
    values = dict(zip(param.free, np.asarray(at["values"], dtype=np.float64)))
    omega = np.where(ok, np.asarray(at["omega"]), np.nan)
    why_no_bars = _covariance.unknown_noise(observables, sigma_given, int(cells.sum()), rank)
    std = {
        n: float(s) if np.isfinite(s) and not u and not why_no_bars else math.nan
        for n, s, u in zip(param.free, sd, lost)
    }
    residuals = {o: r[j] for j, o in enumerate(observables)}
    fixed = dict(param.fixed)
    ctx = Context(
        observables,
        tuple(n for n in fixed if n != "k_h" or fixed[n] != 1.0),
        (),
        method.approximate,
        method.stick_slip,
        "no-slip",
        rate_dependent=True,
        shear_free=any(n.startswith(("G_", "eta_G", "tau_G", "alpha_G")) for n in param.free),
    )
    goodness = _goodness.assess(
        residuals,
        dict(zip(observables, sigma_given)),
        rank,
        _goodness.covariates(impacts),
        approximate_method=method.approximate,
        invalid_rows=invalid,
        noise=method.relative_noise,
        context=ctx,
    )
    aic, bic = information_criteria(residuals, dict(zip(observables, sigma_given)), rank)
    at_bound = {}
    if "k_p" in values and param.k_p_bounds is not None:
        at_bound = {
            "k_p": f"its bound {b:g}"
            for b in param.k_p_bounds
            if abs(values["k_p"] - b) <= 1e-3 * b
        }
    converged = bool(RESULTS.converged(code)) and not invalid
    status = (
        f"not a fit: {len(invalid)} of {impacts.n_rows} rows invalid at the end point "
        f"({', '.join(sorted({i.status for i in invalid}))}) after {steps} steps"
        if invalid
        else f"{code.name} after {steps} steps"
    )
    return RateFitResult(
        model=param.model_at(z),
        model_name=model_name(param.model),
        parameters=values,
        std_errors=std,
        fixed=fixed,
        omega=omega,
        goodness=goodness,
        aic=aic,
        bic=bic,
        n_params=rank,
        notes=_notes(values, std, omega, rank, ctx, at_bound, why_no_bars),
        converged=converged,
        status=status,
        residuals=residuals,
        predictions={o: np.asarray(at["pred"][j]) for j, o in enumerate(observables)},
        method=method,
        tie_poisson=param.tie_poisson,
        invalid_rows=invalid,
        at_bound=at_bound,
        constraints=constraints,
    )


def _notes(values, std, omega, rank, ctx, at_bound, why_no_bars) -> tuple:
    """Identifiability in words: how many combinations are determined, what would determine the rest
    (checked against the data and the fixed parameters: ``fitting._report.advice``), a parameter at
    its bound, and each parameter whose error bar is as large as itself (or undefined); or, where
    no error bar can be estimated, why (``why_no_bars``)."""
    w = omega[np.isfinite(omega)]
    span = f"{w.min() / 1e3:.3g}-{w.max() / 1e3:.3g} krad/s" if w.size else "no valid row"
    out = [
        f"{n} = {values[n]:.4g} sits at {b}: not a result; the fit is at that bound"
        for n, b in at_bound.items()
    ]
    if rank < len(values):
        out.append(
            f"the data determine only {rank} combination(s) of the {len(values)} free parameters; "
            "to "
            f"determine the rest, {_advice.add_or_fix(ctx, [n for n in values if n != 'k_h'])}"
        )
    out += [f"std errors: not estimated: {why_no_bars}"] if why_no_bars else []
    for n, s in std.items():
        if not s < abs(values[n]) and not why_no_bars:
            why = (
                f"the data span omega = {span} only"
                if n.startswith(("tau", "alpha", "eta")) or "weights" in n
                else "the data do not fix it"
            )
            out.append(f"{n} is not determined: {why}")
    return tuple(out)


def information_criteria(residuals: dict, sigma_given: dict, k: int) -> tuple[float, float]:
    """AIC = -2 ln L + 2 k', BIC = -2 ln L + k' ln n, with -2 ln L = chi^2 for an observable with
    sigmas and n_j ln(RSS_j / n_j) (its noise variance at its maximum-likelihood value, which adds
    one parameter to k') for one without; constants that do not depend on the model are left out, so
    only differences between models fitted to the same data mean anything."""
    m2lnL, k_total, n = 0.0, k, 0
    for o, r in residuals.items():
        rr = r[~np.isnan(r)]
        n += rr.size
        if sigma_given[o]:
            m2lnL += float(np.sum(rr**2))
        else:
            m2lnL += rr.size * math.log(max(float(np.mean(rr**2)), 1e-300))
            k_total += 1
    return m2lnL + 2 * k_total, m2lnL + k_total * math.log(max(n, 1))
